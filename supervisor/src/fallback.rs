//! The fallback controller: a precomputed LQR hold that the supervisor flies while a stage of
//! the cascade is down or missing its deadlines (docs/faults.md, "Detection and recovery").
//!
//! One full-state LQR per operating point of the run (the 12-state Jacobian model about each
//! trim, ZOH at the control period, Bryson weights), designed before the flight. When it engages,
//! it takes the operating point nearest the measured speed and holds what the vehicle was doing:
//! the position (hover) or the level flight at the point's speed (transition, cruise), with the
//! heading of that moment. It reads the plant's measurement directly, so it flies with the
//! estimator down too, and it is stateless between cycles (no filter to converge).
#![allow(non_snake_case)]

use anyhow::{Context, Result};
use bus::msg;
use control::dare::dare;
use dfuav::linear::{NU, NX, linearise, zoh};
use dfuav::trim::Trim;
use dfuav::{Inputs, State, Vehicle};
use nalgebra::{DMatrix, SMatrix, SVector, UnitQuaternion, Vector3};

/// Bryson's rule: the largest deviation accepted on each state, in the linear model's order
/// (position m, velocity m/s, attitude rad, rates rad/s).
const STATE_MAX: [f64; NX] = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.15, 0.15, 0.3, 0.5, 0.5, 0.5];
/// The largest input deviation accepted (throttle, vanes in rad).
const INPUT_MAX: [f64; NU] = [0.1, 0.2, 0.2, 0.2];

/// The gain of one operating point.
#[derive(Debug, Clone)]
struct Point {
    trim: Trim,
    k: SMatrix<f64, NU, NX>,
}

/// What the hold holds (fixed when it engages).
#[derive(Debug, Clone, Copy)]
struct Hold {
    point: usize,
    /// [rad] heading: the trim rotated about NED z by this.
    yaw: f64,
    pos0: Vector3<f64>,
    vel_ned: Vector3<f64>,
    t0_s: f64,
    att: UnitQuaternion<f64>,
}

/// The LQR hover / level hold.
#[derive(Debug, Clone)]
pub struct LqrHold {
    v: Vehicle,
    points: Vec<Point>,
    hold: Option<Hold>,
}

impl LqrHold {
    /// Designs a gain for each of `trims` at control period `ts_s`.
    pub fn design(v: &Vehicle, trims: &[Trim], ts_s: f64) -> Result<Self> {
        let q = DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(NX, STATE_MAX.iter().map(|m| 1.0 / (m * m))));
        let r = DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(NU, INPUT_MAX.iter().map(|m| 1.0 / (m * m))));
        let mut points = Vec::with_capacity(trims.len());
        for t in trims {
            let lin = linearise(v, t);
            let (a, b) = zoh(
                &DMatrix::from_column_slice(NX, NX, lin.A.as_slice()),
                &DMatrix::from_column_slice(NX, NU, lin.B.as_slice()),
                ts_s,
            );
            let d = dare(&a, &b, &q, &r).with_context(|| format!("the fallback LQR at {} m/s", t.speed_m_s))?;
            points.push(Point { trim: *t, k: SMatrix::from_column_slice(d.k.as_slice()) });
        }
        Ok(Self { v: v.clone(), points, hold: None })
    }

    /// True while engaged.
    pub fn engaged(&self) -> bool {
        self.hold.is_some()
    }

    /// Engages on measurement `m` at flight time `t_s`: holds the nearest operating point with the
    /// heading and position of now. A measurement that is not a valid state does not engage.
    pub fn engage(&mut self, m: &msg::Measurement, t_s: f64) -> bool {
        use bus::msg::Validate;
        if m.check().is_err() {
            return false;
        }
        let s = m.state();
        // The operating points are level flight: the horizontal speed picks one (a climb or a
        // descent is held as level flight, i.e. its vertical speed is brought to zero).
        let speed = (s.att_ned_from_body * s.vel_body_m_s).xy().norm();
        let point = (0..self.points.len())
            .min_by(|a, b| {
                let da = (self.points[*a].trim.speed_m_s - speed).abs();
                let db = (self.points[*b].trim.speed_m_s - speed).abs();
                da.total_cmp(&db)
            })
            .unwrap_or(0);
        let trim = &self.points[point].trim;
        let rel = s.att_ned_from_body * trim.state.att_ned_from_body.inverse();
        let yaw = rel.euler_angles().2;
        let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        let att = rz * trim.state.att_ned_from_body;
        let vel_ned = att * trim.state.vel_body_m_s;
        self.hold = Some(Hold { point, yaw, pos0: s.pos_ned_m, vel_ned, t0_s: t_s, att });
        true
    }

    /// Releases the hold (the cascade is back).
    pub fn release(&mut self) {
        self.hold = None;
    }

    /// The hold's command for measurement `m` at flight time `t_s` (`None` when not engaged or
    /// when `m` is not a valid state: the plant then holds its last command). With `follow` (the
    /// mission's reference of the cycle) it regulates to that position and velocity instead of
    /// the point of engagement, so that the loop takes over without a jump. Saturated to the
    /// actuator limits; finite by construction.
    pub fn command(
        &self,
        m: &msg::Measurement,
        t_s: f64,
        follow: Option<&msg::PreviewPoint>,
    ) -> Option<msg::ActuatorCmd> {
        use bus::msg::Validate;
        let h = self.hold?;
        if m.check().is_err() {
            return None;
        }
        let p = &self.points[h.point];
        let s: State = m.state();
        let rz_inv = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -h.yaw);
        let valid = follow.filter(|f| f.pos_ned_m.iter().chain(&f.vel_ned_m_s).all(|v| v.is_finite()));
        let (pos_ref, vel_ref_body) = match valid {
            Some(f) => (Vector3::from(f.pos_ned_m), h.att.inverse() * Vector3::from(f.vel_ned_m_s)),
            None => (h.pos0 + h.vel_ned * (t_s - h.t0_s), p.trim.state.vel_body_m_s),
        };
        let mut x = SVector::<f64, NX>::zeros();
        x.fixed_rows_mut::<3>(0).copy_from(&(rz_inv * (s.pos_ned_m - pos_ref)));
        x.fixed_rows_mut::<3>(3).copy_from(&(s.vel_body_m_s - vel_ref_body));
        x.fixed_rows_mut::<3>(6).copy_from(&(h.att.inverse() * s.att_ned_from_body).scaled_axis());
        x.fixed_rows_mut::<3>(9).copy_from(&(s.omega_body_rad_s - p.trim.state.omega_body_rad_s));
        let u = p.trim.inputs.to_vector() - p.k * x;
        let u = self.v.clamp_command(&Inputs::from_vector(&u));
        if !u.to_vector().iter().all(|v| v.is_finite()) {
            return None;
        }
        let dev = u.to_vector() - p.trim.inputs.to_vector();
        let mut header = m.header.answer(msg::Source::Supervisor);
        header.flags |= msg::flags::FALLBACK;
        Some(msg::ActuatorCmd {
            header,
            throttle: u.throttle,
            aileron_rad: u.aileron_rad,
            elevator_rad: u.elevator_rad,
            rudder_rad: u.rudder_rad,
            dev: dev.into(),
            vanes_target_dev_rad: [dev[1], dev[2], dev[3]],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dfuav::trim::{FlightMode, trim_mode};
    use plant::{Plant, PlantConfig};

    /// Flies the hold on the nonlinear plant from `s0` for `seconds`; returns the final state.
    fn fly(v: &Vehicle, trims: &[Trim], s0: State, u0: Inputs, seconds: f64) -> (State, Vector3<f64>) {
        let cfg = PlantConfig::default();
        let mut plant = Plant::new(&cfg, s0, u0).expect("plant");
        let mut hold = LqrHold::design(v, trims, 0.01).expect("design");
        let header = |k: u64| msg::Header { cycle: k, ..Default::default() };
        let m0 = plant.measure_msg(&header(0));
        assert!(hold.engage(&m0, 0.0));
        let target = m0.state().pos_ned_m;
        for k in 0..(seconds / 0.01) as u64 {
            let m = plant.measure_msg(&header(k));
            let c = hold.command(&m, k as f64 * 0.01, None).expect("a command");
            assert!(c.throttle.is_finite() && c.header.flags & msg::flags::FALLBACK != 0);
            plant.apply(&c);
        }
        (plant.state().body, target)
    }

    #[test]
    fn the_hover_hold_brings_a_tilted_drifting_vehicle_back_to_where_it_engaged() {
        let v = Vehicle::new(Default::default()).expect("vehicle");
        let hover = trim_mode(&v, FlightMode::Hover).expect("hover");
        let mut s0 = hover.state;
        s0.pos_ned_m = Vector3::new(3.0, -2.0, -30.0);
        s0.vel_body_m_s = Vector3::new(0.8, -0.5, 0.3);
        // Tilted 6° and yawed 40° (a heading the trim does not have).
        s0.att_ned_from_body = UnitQuaternion::from_euler_angles(0.0, 0.0, 40f64.to_radians())
            * hover.state.att_ned_from_body
            * UnitQuaternion::from_euler_angles(0.1, 0.0, 0.0);
        s0.omega_body_rad_s = Vector3::new(0.2, -0.1, 0.1);
        let (s, target) = fly(&v, &[hover], s0, hover.inputs, 8.0);
        // It stops the drift and comes back near where it engaged, level and still.
        let drift = (s.pos_ned_m - target).norm();
        assert!(drift < 1.0, "position error {drift} m after 8 s");
        assert!(s.vel_body_m_s.norm() < 0.1, "speed {} m/s", s.vel_body_m_s.norm());
        assert!(s.omega_body_rad_s.norm() < 0.05);
    }

    #[test]
    fn a_measurement_that_is_not_a_state_engages_nothing_and_commands_nothing() {
        let v = Vehicle::new(Default::default()).expect("vehicle");
        let hover = trim_mode(&v, FlightMode::Hover).expect("hover");
        let mut hold = LqrHold::design(&v, &[hover], 0.01).expect("design");
        let mut m = msg::Measurement::from_state(&hover.state);
        m.pos_ned_m[1] = f64::NAN;
        assert!(!hold.engage(&m, 0.0));
        assert!(hold.command(&m, 0.0, None).is_none());
        let good = msg::Measurement::from_state(&hover.state);
        assert!(hold.engage(&good, 0.0));
        assert!(hold.command(&m, 0.01, None).is_none(), "a corrupt measurement gets no command: the plant holds");
        assert!(hold.command(&good, 0.01, None).is_some());
    }
}
