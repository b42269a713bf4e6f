//! Plant state, actuator inputs and the air the vehicle flies in.

use nalgebra::{Quaternion, SVector, UnitQuaternion, Vector3, Vector4};
use serde::{Deserialize, Serialize};

/// Rigid-body state of the DFUAV (13 numbers with the quaternion).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// [m] [NED] position of the CG (altitude = -z).
    pub pos_ned_m: Vector3<f64>,
    /// [m/s] [body] inertial velocity of the CG in body axes (u, v, w).
    pub vel_body_m_s: Vector3<f64>,
    /// [-] attitude, rotation body → NED (`ned_from_body`).
    pub att_ned_from_body: UnitQuaternion<f64>,
    /// [rad/s] [body] angular velocity (p, q, r).
    pub omega_body_rad_s: Vector3<f64>,
}

impl Default for State {
    fn default() -> Self {
        Self {
            pos_ned_m: Vector3::zeros(),
            vel_body_m_s: Vector3::zeros(),
            att_ned_from_body: UnitQuaternion::identity(),
            omega_body_rad_s: Vector3::zeros(),
        }
    }
}

impl State {
    /// Packs as `[ξ (3), V (3), q (w, i, j, k), ω (3)]`.
    pub fn to_vector(&self) -> SVector<f64, 13> {
        let q = self.att_ned_from_body.quaternion();
        let mut x = SVector::<f64, 13>::zeros();
        x.fixed_rows_mut::<3>(0).copy_from(&self.pos_ned_m);
        x.fixed_rows_mut::<3>(3).copy_from(&self.vel_body_m_s);
        x[6] = q.w;
        x[7] = q.i;
        x[8] = q.j;
        x[9] = q.k;
        x.fixed_rows_mut::<3>(10).copy_from(&self.omega_body_rad_s);
        x
    }

    /// Unpacks [`State::to_vector`]; the quaternion is renormalised.
    pub fn from_vector(x: &SVector<f64, 13>) -> Self {
        Self {
            pos_ned_m: x.fixed_rows::<3>(0).into_owned(),
            vel_body_m_s: x.fixed_rows::<3>(3).into_owned(),
            att_ned_from_body: UnitQuaternion::from_quaternion(Quaternion::new(x[6], x[7], x[8], x[9])),
            omega_body_rad_s: x.fixed_rows::<3>(10).into_owned(),
        }
    }

    /// [m/s] [NED] inertial velocity.
    pub fn vel_ned_m_s(&self) -> Vector3<f64> {
        self.att_ned_from_body * self.vel_body_m_s
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.to_vector().iter().all(|v| v.is_finite())
    }
}

/// Actuator positions (or commands): throttle and the three vane groups.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Inputs {
    /// [-] [0, 1] throttle δ_t (thrust = T_max δ_t).
    pub throttle: f64,
    /// [rad] [±vane limit] aileron vanes δ_a (roll).
    pub aileron_rad: f64,
    /// [rad] [±vane limit] elevator vanes δ_e (pitch).
    pub elevator_rad: f64,
    /// [rad] [±vane limit] rudder vanes δ_r (yaw, differential).
    pub rudder_rad: f64,
}

impl Inputs {
    /// `[δ_t, δ_a, δ_e, δ_r]`.
    pub fn to_vector(&self) -> Vector4<f64> {
        Vector4::new(self.throttle, self.aileron_rad, self.elevator_rad, self.rudder_rad)
    }

    /// Inverse of [`Inputs::to_vector`].
    pub fn from_vector(u: &Vector4<f64>) -> Self {
        Self { throttle: u[0], aileron_rad: u[1], elevator_rad: u[2], rudder_rad: u[3] }
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.to_vector().iter().all(|v| v.is_finite())
    }
}

/// The air around the vehicle at one instant: mean wind plus turbulence.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Wind {
    /// [m/s] [NED] mean wind plus deterministic gusts (velocity *of the air*).
    pub wind_ned_m_s: Vector3<f64>,
    /// [m/s] [body] Dryden linear gust (u_g, v_g, w_g).
    pub gust_body_m_s: Vector3<f64>,
    /// [rad/s] [body] Dryden angular gust (p_g, q_g, r_g).
    pub gust_rate_body_rad_s: Vector3<f64>,
}

impl Wind {
    /// Still air.
    pub fn calm() -> Self {
        Self::default()
    }
}

/// What the sensors report at one control cycle: the full rigid-body state, with noise and delay.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    /// [s] simulated time of the sample (of the state it shows, after the state delay).
    pub t_s: f64,
    /// The measured state.
    pub state: State,
}
