//! Nonlinear 6-DOF dynamics: forces and moments, rigid body, actuator lag, ground, RK4.
//!
//! Body frame: z along the duct axis from inlet to exit (down in hover), thrust along -z.
//! Rigid body:
//! m (V̇ + ω × V) = ΣF,  J ω̇ + ω × J ω = ΣM,  ξ̇ = R V,  q̇ = ½ q ⊗ (0, ω).

use std::f64::consts::PI;

use nalgebra::{Quaternion, SVector, UnitQuaternion, Vector3, Vector4};

use crate::params::Vehicle;
use crate::state::{Inputs, State, Wind};

/// Plant period of the reference simulation [s] (1 kHz RK4).
pub const PLANT_DT_S: f64 = 1e-3;

/// Forces and moments on the vehicle and the aerodynamic quantities behind them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Loads {
    /// [N] [body] total force, gravity included.
    pub force_body_n: Vector3<f64>,
    /// [N·m] [body] total moment about the CG.
    pub moment_body_n_m: Vector3<f64>,
    /// [m/s] duct exit (slipstream) speed v_e.
    pub exit_speed_m_s: f64,
    /// [rad] angle between the duct axis (the nose, -z_b) and the airspeed, in [0, π]; 0 in still air.
    pub alpha_rad: f64,
    /// [m/s] [body] air-relative velocity at the CG.
    pub airspeed_body_m_s: Vector3<f64>,
}

/// An external force and moment on the vehicle that no model knows of (test and fault injection).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Wrench {
    /// [N] [body] force.
    pub force_body_n: Vector3<f64>,
    /// [N·m] [body] moment about the CG.
    pub moment_body_n_m: Vector3<f64>,
}

/// Actuators plus rigid body: what the plant integrates.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantState {
    /// The rigid body.
    pub body: State,
    /// Actual actuator positions (after lag and rate limits).
    pub actuators: Inputs,
}

impl Vehicle {
    /// Stall blend σ(α) of Beard & McLain: 0 below the stall angle, 1 above.
    pub fn stall_blend(&self, alpha: f64) -> f64 {
        let m = self.params().stall_sharpness;
        let a0 = self.stall_angle_rad;
        let a = (-m * (alpha - a0)).exp();
        let b = (m * (alpha + a0)).exp();
        (1.0 + a + b) / ((1.0 + a) * (1.0 + b))
    }

    /// Duct lift coefficient C_L(α), α in [0, π]: linear below the stall, flat plate above.
    pub fn duct_lift_coefficient(&self, alpha: f64) -> f64 {
        let s = self.stall_blend(alpha);
        let (sa, ca) = alpha.sin_cos();
        (1.0 - s) * self.params().duct_lift_slope_per_rad * alpha + s * 2.0 * sa * sa * ca
    }

    /// Forces and moments in body axes at state `s`, actuator positions `u`, in air `wind`.
    pub fn loads(&self, s: &State, u: &Inputs, wind: &Wind) -> Loads {
        let p = self.params();
        let rho = p.air_density_kg_m3;
        let r_bn = s.att_ned_from_body.inverse();

        // Air-relative velocity and rates.
        let va = s.vel_body_m_s - r_bn * wind.wind_ned_m_s - wind.gust_body_m_s;
        let omega_a = s.omega_body_rad_s - wind.gust_rate_body_rad_s;

        // Thrust, slipstream and rotor.
        let throttle = u.throttle.max(0.0);
        let thrust = p.max_thrust_n * throttle;
        let v_ax = -va.z;
        let exit_speed = 0.5 * (v_ax + (v_ax * v_ax + 4.0 * thrust / (rho * p.duct_area_m2)).sqrt());
        let mut force = Vector3::new(0.0, 0.0, -thrust);
        let mut moment = Vector3::zeros();

        // Ram drag: momentum flux times the in-plane air velocity at the ram point, k above the CG.
        let r_ram = Vector3::new(0.0, 0.0, -p.ram_arm_m);
        let v_ram = va + omega_a.cross(&r_ram);
        let mass_flow = rho * p.duct_area_m2 * exit_speed * p.ram_drag_gain;
        let f_ram = Vector3::new(-mass_flow * v_ram.x, -mass_flow * v_ram.y, 0.0);
        force += f_ram;
        moment += r_ram.cross(&f_ram);

        // Control vanes in the slipstream, l below the CG.
        let q_v = 0.5 * rho * exit_speed * exit_speed;
        let cl_d = p.vane_lift_slope_per_rad;
        let f_a = q_v * p.aileron_area_m2 * cl_d * u.aileron_rad;
        let f_e = q_v * p.elevator_area_m2 * cl_d * u.elevator_rad;
        let f_r = q_v * p.rudder_area_m2 * cl_d * u.rudder_rad;
        force += Vector3::new(f_e, -f_a, 0.0);
        moment += Vector3::new(p.aileron_arm_m * f_a, p.elevator_arm_m * f_e, p.rudder_arm_m * f_r);

        // Gyroscopic moment of the rotor (fan torque balanced by the stators).
        let h_r = f64::from(p.blade_count) * p.blade_inertia_kg_m2 * p.max_rotor_speed_rad_s * throttle.sqrt();
        moment -= s.omega_body_rad_s.cross(&Vector3::new(0.0, 0.0, h_r));

        // Body drag.
        let k_d = -0.5 * rho * p.body_drag_area_m2;
        force += Vector3::new(
            k_d * p.cd_x * va.x.abs() * va.x,
            k_d * p.cd_y * va.y.abs() * va.y,
            k_d * p.cd_z * va.z.abs() * va.z,
        );

        // Duct as an annular wing: lift normal to the airspeed towards the nose, induced drag.
        let speed = va.norm();
        let mut alpha = 0.0;
        if speed > 1e-9 {
            let cos_a = (-va.z / speed).clamp(-1.0, 1.0);
            alpha = cos_a.acos();
            let nose = Vector3::new(0.0, 0.0, -1.0);
            let n_perp = nose - va * (cos_a / speed);
            let sin_a = n_perp.norm();
            let cl = self.duct_lift_coefficient(alpha);
            let qs = 0.5 * rho * speed * speed * self.lift_area_m2;
            // C_L / sin α stays finite as α → 0 (slope C_Lα) and → π (flat plate, 0).
            let cl_over_sin = if sin_a > 1e-9 {
                cl / sin_a
            } else if alpha < 0.5 * PI {
                (1.0 - self.stall_blend(alpha)) * p.duct_lift_slope_per_rad
            } else {
                0.0
            };
            let cd = cl * cl / (PI * p.oswald_aspect_product);
            force += n_perp * (qs * cl_over_sin) - va * (qs * cd / speed);
        }

        // Gravity.
        force += r_bn * Vector3::new(0.0, 0.0, p.mass_kg * p.gravity_m_s2);

        // Ground contact on the duct lip.
        let (f_g, m_g) = self.ground_loads(s);
        force += f_g;
        moment += m_g;

        Loads {
            force_body_n: force,
            moment_body_n_m: moment,
            exit_speed_m_s: exit_speed,
            alpha_rad: alpha,
            airspeed_body_m_s: va,
        }
    }

    /// [m] [NED] z of the ground plane: the lip offset below z = 0, so that the CG of the vehicle
    /// standing upright on the ground is at NED z ≈ 0 (altitude 0).
    pub fn ground_plane_z_m(&self) -> f64 {
        self.params().ground.lip_offset_m
    }

    /// [m] height of the lowest foot above the ground plane (negative: pressed into it): the
    /// landing gear's clearance, zero at contact whatever the attitude.
    pub fn foot_clearance_m(&self, s: &State) -> f64 {
        self.contact_points()[..4]
            .iter()
            .map(|rb| self.ground_plane_z_m() - (s.pos_ned_m + s.att_ned_from_body * rb).z)
            .fold(f64::INFINITY, f64::min)
    }

    /// [m] [body] the ground contact points: four feet in the lip plane, and four points on the
    /// top lip of the duct (so that a vehicle that tipped over rests on its side instead of
    /// sinking through the ground).
    fn contact_points(&self) -> [Vector3<f64>; 8] {
        let g = &self.params().ground;
        let r = g.gear_radius_m;
        let top = -g.lip_offset_m;
        let rd = self.duct_radius_m;
        [
            Vector3::new(r, 0.0, g.lip_offset_m),
            Vector3::new(-r, 0.0, g.lip_offset_m),
            Vector3::new(0.0, r, g.lip_offset_m),
            Vector3::new(0.0, -r, g.lip_offset_m),
            Vector3::new(rd, 0.0, top),
            Vector3::new(-rd, 0.0, top),
            Vector3::new(0.0, rd, top),
            Vector3::new(0.0, -rd, top),
        ]
    }

    /// [m] height of the lowest contact point (foot or duct lip) above the ground plane: ≤ 0 when
    /// the vehicle touches the ground (the contacts are springs: a vehicle at rest sinks in a
    /// little). Allocates nothing.
    pub fn ground_clearance_m(&self, s: &State) -> f64 {
        let z_ground = self.ground_plane_z_m();
        self.contact_points()
            .iter()
            .map(|rb| z_ground - (s.pos_ned_m + s.att_ned_from_body * rb).z)
            .fold(f64::INFINITY, f64::min)
    }

    /// Spring-damper-friction forces of the ground contacts (feet and top lip), body axes.
    fn ground_loads(&self, s: &State) -> (Vector3<f64>, Vector3<f64>) {
        let g = &self.params().ground;
        let z_ground = self.ground_plane_z_m();
        let mut force = Vector3::zeros();
        let mut moment = Vector3::zeros();
        for rb in self.contact_points() {
            let p_ned = s.pos_ned_m + s.att_ned_from_body * rb;
            let depth = p_ned.z - z_ground;
            if depth <= 0.0 {
                continue;
            }
            let v_ned = s.att_ned_from_body * (s.vel_body_m_s + s.omega_body_rad_s.cross(&rb));
            let normal = (g.stiffness_n_m * depth + g.damping_n_s_m * v_ned.z).max(0.0);
            let v_h = Vector3::new(v_ned.x, v_ned.y, 0.0);
            let slip = (v_h.norm_squared() + g.friction_slip_speed_m_s.powi(2)).sqrt();
            let f_ned = Vector3::new(0.0, 0.0, -normal) - v_h * (g.friction_coefficient * normal / slip);
            let f_body = s.att_ned_from_body.inverse() * f_ned;
            force += f_body;
            moment += rb.cross(&f_body);
        }
        (force, moment)
    }

    /// Time derivative of the rigid-body state as `[ξ̇, V̇, q̇, ω̇]` (see [`State::to_vector`]).
    pub fn state_derivative(&self, s: &State, u: &Inputs, wind: &Wind) -> SVector<f64, 13> {
        self.state_derivative_with(s, u, wind, &Wrench::default())
    }

    /// [`Vehicle::state_derivative`] with an external wrench added to the loads.
    pub fn state_derivative_with(&self, s: &State, u: &Inputs, wind: &Wind, ext: &Wrench) -> SVector<f64, 13> {
        let loads = self.loads(s, u, wind);
        let m = self.params().mass_kg;
        let w = s.omega_body_rad_s;
        let v_dot = (loads.force_body_n + ext.force_body_n) / m - w.cross(&s.vel_body_m_s);
        let w_dot = self.inertia_inv * (loads.moment_body_n_m + ext.moment_body_n_m - w.cross(&(self.inertia * w)));
        let xi_dot = s.att_ned_from_body * s.vel_body_m_s;
        let q_dot = s.att_ned_from_body.quaternion() * Quaternion::from_imag(w) * 0.5;
        let mut d = SVector::<f64, 13>::zeros();
        d.fixed_rows_mut::<3>(0).copy_from(&xi_dot);
        d.fixed_rows_mut::<3>(3).copy_from(&v_dot);
        d[6] = q_dot.w;
        d[7] = q_dot.i;
        d[8] = q_dot.j;
        d[9] = q_dot.k;
        d.fixed_rows_mut::<3>(10).copy_from(&w_dot);
        d
    }

    /// A command clamped to the actuator's position limits (throttle [0, 1], vanes ±limit).
    /// Non-finite components are replaced by the limit-safe value 0 (vanes) or 0 (throttle).
    pub fn clamp_command(&self, cmd: &Inputs) -> Inputs {
        let lim = self.vane_limit_rad;
        let f = |v: f64, lo: f64, hi: f64| if v.is_finite() { v.clamp(lo, hi) } else { 0.0 };
        Inputs {
            throttle: f(cmd.throttle, 0.0, 1.0),
            aileron_rad: f(cmd.aileron_rad, -lim, lim),
            elevator_rad: f(cmd.elevator_rad, -lim, lim),
            rudder_rad: f(cmd.rudder_rad, -lim, lim),
        }
    }

    /// Actuator rates: first-order lag towards the clamped command, rate limited.
    fn actuator_rates(&self, act: &Vector4<f64>, cmd: &Vector4<f64>) -> Vector4<f64> {
        let a = &self.params().actuators;
        let tau = a.lag_time_constant_s;
        let limits = Vector4::new(
            a.throttle_rate_limit_per_s,
            self.vane_rate_limit_rad_s,
            self.vane_rate_limit_rad_s,
            self.vane_rate_limit_rad_s,
        );
        Vector4::from_fn(|i, _| ((cmd[i] - act[i]) / tau).clamp(-limits[i], limits[i]))
    }

    /// One fixed RK4 step of `dt` seconds of rigid body and actuators, command and wind held.
    pub fn step(&self, x: &PlantState, cmd: &Inputs, wind: &Wind, dt: f64) -> PlantState {
        self.step_with(x, cmd, wind, &Wrench::default(), dt)
    }

    /// [`Vehicle::step`] with an external wrench held over the step.
    pub fn step_with(&self, x: &PlantState, cmd: &Inputs, wind: &Wind, ext: &Wrench, dt: f64) -> PlantState {
        let cmd = self.clamp_command(cmd).to_vector();
        let f = |y: &SVector<f64, 17>| -> SVector<f64, 17> {
            let body = State::from_vector(&y.fixed_rows::<13>(0).into_owned());
            let act: Vector4<f64> = y.fixed_rows::<4>(13).into_owned();
            let mut d = SVector::<f64, 17>::zeros();
            d.fixed_rows_mut::<13>(0).copy_from(&self.state_derivative_with(
                &body,
                &Inputs::from_vector(&act),
                wind,
                ext,
            ));
            d.fixed_rows_mut::<4>(13).copy_from(&self.actuator_rates(&act, &cmd));
            d
        };
        let mut y = SVector::<f64, 17>::zeros();
        y.fixed_rows_mut::<13>(0).copy_from(&x.body.to_vector());
        y.fixed_rows_mut::<4>(13).copy_from(&x.actuators.to_vector());
        let k1 = f(&y);
        let k2 = f(&(y + k1 * (0.5 * dt)));
        let k3 = f(&(y + k2 * (0.5 * dt)));
        let k4 = f(&(y + k3 * dt));
        let y = y + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (dt / 6.0);
        let body = State::from_vector(&y.fixed_rows::<13>(0).into_owned());
        let actuators = self.clamp_command(&Inputs::from_vector(&y.fixed_rows::<4>(13).into_owned()));
        PlantState { body, actuators }
    }
}

/// Quaternion of a body-frame rotation vector e (`Exp` map), used for attitude errors.
pub fn quat_exp(e: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*e)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hover_at(alt_m: f64) -> State {
        State { pos_ned_m: Vector3::new(0.0, 0.0, -alt_m), ..State::default() }
    }

    #[test]
    fn free_fall_at_zero_throttle_accelerates_at_g() {
        let v = Vehicle::nominal();
        let mut x = PlantState { body: hover_at(500.0), actuators: Inputs::default() };
        let n = 100; // 0.1 s: drag negligible, the vehicle stays far above the ground
        for _ in 0..n {
            x = v.step(&x, &Inputs::default(), &Wind::calm(), PLANT_DT_S);
        }
        let t = n as f64 * PLANT_DT_S;
        let vz = x.body.vel_ned_m_s().z;
        let g = v.params().gravity_m_s2;
        // Drag at 1 m/s: ½ρ S Cd_z w² / m ≈ 8e-4 m/s², i.e. < 1e-4 m/s over 0.1 s.
        assert!((vz - g * t).abs() < 1e-4, "vz = {vz}, g t = {}", g * t);
        let dz = x.body.pos_ned_m.z + 500.0;
        assert!((dz - 0.5 * g * t * t).abs() < 1e-5, "dz = {dz}");
    }

    #[test]
    fn torque_free_spinning_body_keeps_its_angular_momentum() {
        // Zero gravity, no air, no thrust: only Euler's equations act.
        let mut p = crate::params::VehicleParams { gravity_m_s2: 1e-9, air_density_kg_m3: 1e-12, ..Default::default() };
        p.max_thrust_n = 1.0; // must exceed m g; throttle is zero anyway
        let v = Vehicle::new(p).unwrap();
        let body = State {
            pos_ned_m: Vector3::new(0.0, 0.0, -1000.0),
            omega_body_rad_s: Vector3::new(2.0, 0.3, 5.0),
            ..State::default()
        };
        let h0 = body.att_ned_from_body * (v.inertia * body.omega_body_rad_s);
        let e0 = body.omega_body_rad_s.dot(&(v.inertia * body.omega_body_rad_s));
        let mut x = PlantState { body, actuators: Inputs::default() };
        for _ in 0..10_000 {
            x = v.step(&x, &Inputs::default(), &Wind::calm(), PLANT_DT_S);
        }
        let h1 = x.body.att_ned_from_body * (v.inertia * x.body.omega_body_rad_s);
        let e1 = x.body.omega_body_rad_s.dot(&(v.inertia * x.body.omega_body_rad_s));
        // RK4 global error over 10 s at 1 ms for rates of a few rad/s: ~1e-10 relative.
        assert!((h1 - h0).norm() / h0.norm() < 1e-8, "|ΔH|/|H| = {}", (h1 - h0).norm() / h0.norm());
        assert!((e1 - e0).abs() / e0 < 1e-8);
        // The motion is not trivial: the body axes moved a lot.
        assert!(x.body.att_ned_from_body.angle() > 0.5);
    }

    #[test]
    fn actuators_follow_a_first_order_lag_and_respect_rate_and_position_limits() {
        let v = Vehicle::nominal();
        let mut x = PlantState { body: hover_at(100.0), actuators: Inputs::default() };
        let cmd = Inputs { throttle: 0.01, aileron_rad: 1.0, elevator_rad: -0.01, rudder_rad: 0.0 };
        let mut prev = x.actuators;
        let lim = v.vane_limit_rad;
        for _ in 0..2000 {
            x = v.step(&x, &cmd, &Wind::calm(), PLANT_DT_S);
            let rate = (x.actuators.aileron_rad - prev.aileron_rad) / PLANT_DT_S;
            assert!(rate <= v.vane_rate_limit_rad_s * (1.0 + 1e-12), "rate {rate}");
            assert!(x.actuators.aileron_rad <= lim);
            prev = x.actuators;
        }
        // Aileron commanded beyond the limit saturates at the limit.
        assert!((x.actuators.aileron_rad - lim).abs() < 1e-9);
        // Small elevator step: pure lag, after 20 ms (one τ) at 1 - e^-1 of the step.
        let mut y = PlantState { body: hover_at(100.0), actuators: Inputs::default() };
        for _ in 0..20 {
            y = v.step(&y, &cmd, &Wind::calm(), PLANT_DT_S);
        }
        let frac = y.actuators.elevator_rad / cmd.elevator_rad;
        assert!((frac - (1.0 - (-1.0f64).exp())).abs() < 1e-6, "fraction {frac}");
    }

    #[test]
    fn the_vehicle_rests_on_the_ground_at_altitude_zero() {
        let v = Vehicle::nominal();
        let mut x = PlantState { body: hover_at(0.05), actuators: Inputs::default() };
        for _ in 0..3000 {
            x = v.step(&x, &Inputs::default(), &Wind::calm(), PLANT_DT_S);
        }
        let z = x.body.pos_ned_m.z;
        // Static compression m g / (4 k) ≈ 1 mm; settled and at rest.
        assert!(z > 0.0 && z < 0.003, "z = {z}");
        assert!(x.body.vel_body_m_s.norm() < 1e-3);
    }

    #[test]
    fn nan_commands_are_clamped_to_safe_values() {
        let v = Vehicle::nominal();
        let c = v.clamp_command(&Inputs {
            throttle: f64::NAN,
            aileron_rad: f64::INFINITY,
            elevator_rad: 9.0,
            rudder_rad: -9.0,
        });
        assert_eq!(c.throttle, 0.0);
        assert_eq!(c.aileron_rad, 0.0);
        assert_eq!(c.elevator_rad, v.vane_limit_rad);
        assert_eq!(c.rudder_rad, -v.vane_limit_rad);
    }
}
