//! The paper's tail-sitter angles, for the user interface only.
//!
//! The paper's body frame has x along the duct axis towards the nose (up in hover), so its
//! Euler angles read θ = 90° in hover and θ = 5° in cruise. It is our body frame turned by +90°
//! about y: x_p = -z_b, y_p = y_b, z_p = x_b, i.e. R_ned_from_paper = R_ned_from_body R_y(90°).
//! Hence θ_paper = θ_body + 90° for a pure pitch, and the roll about the duct axis (the paper's φ,
//! the pirouette) is our yaw about z_b. At exactly θ_paper = 90° (hover) the paper's ZYX angles are
//! singular and only φ - ψ is defined: there, the whole rotation is reported as φ (ψ = 0).

use std::f64::consts::FRAC_PI_2;

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// ZYX Euler angles of the paper's tail-sitter frame [rad].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TailSitterAngles {
    /// [rad] roll φ about the duct axis.
    pub roll_rad: f64,
    /// [rad] pitch θ of the duct axis above the horizon (π/2 in hover).
    pub pitch_rad: f64,
    /// [rad] yaw ψ.
    pub yaw_rad: f64,
}

fn body_from_paper() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2)
}

impl TailSitterAngles {
    /// The paper's angles of an attitude (body → NED).
    pub fn from_attitude(att_ned_from_body: &UnitQuaternion<f64>) -> Self {
        let r = (att_ned_from_body * body_from_paper()).to_rotation_matrix();
        let m = r.matrix();
        let s_theta = (-m[(2, 0)]).clamp(-1.0, 1.0);
        let pitch = s_theta.atan2(m[(0, 0)].hypot(m[(1, 0)]));
        if m[(0, 0)].hypot(m[(1, 0)]) < 1e-12 {
            // Gimbal lock: put the whole rotation about the vertical into φ.
            let sign = s_theta.signum();
            let roll = (sign * m[(0, 1)]).atan2(m[(1, 1)]);
            return Self { roll_rad: roll, pitch_rad: pitch, yaw_rad: 0.0 };
        }
        Self { roll_rad: m[(2, 1)].atan2(m[(2, 2)]), pitch_rad: pitch, yaw_rad: m[(1, 0)].atan2(m[(0, 0)]) }
    }

    /// The attitude (body → NED) with these paper angles.
    pub fn to_attitude(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_euler_angles(self.roll_rad, self.pitch_rad, self.yaw_rad) * body_from_paper().inverse()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hover_is_paper_pitch_90_and_cruise_body_pitch_minus_85_is_paper_pitch_5() {
        let hover = TailSitterAngles::from_attitude(&UnitQuaternion::identity());
        assert!((hover.pitch_rad - FRAC_PI_2).abs() < 1e-9);
        let cruise = UnitQuaternion::from_euler_angles(0.0, (-85f64).to_radians(), 0.0);
        let a = TailSitterAngles::from_attitude(&cruise);
        assert!((a.pitch_rad.to_degrees() - 5.0).abs() < 1e-9, "{a:?}");
        assert!(a.roll_rad.abs() < 1e-12 && a.yaw_rad.abs() < 1e-12);
    }

    #[test]
    fn the_pirouette_is_body_yaw_reported_as_paper_roll() {
        let att = UnitQuaternion::from_euler_angles(0.0, 0.0, 10f64.to_radians());
        let a = TailSitterAngles::from_attitude(&att);
        assert!((a.pitch_rad - FRAC_PI_2).abs() < 1e-9);
        // Rotation about the nose, which points up (-z_ned): +10° body yaw is -10° about the nose.
        assert!((a.roll_rad.to_degrees().abs() - 10.0).abs() < 1e-6, "{a:?}");
        assert!((a.to_attitude().angle_to(&att)) < 1e-9);
    }

    #[test]
    fn conversion_round_trips_away_from_the_singularity() {
        for &(r, p, y) in &[(0.1, 0.3, -2.0), (-0.5, -1.2, 0.4), (1.0, 0.087, 3.0)] {
            let a = TailSitterAngles { roll_rad: r, pitch_rad: p, yaw_rad: y };
            let b = TailSitterAngles::from_attitude(&a.to_attitude());
            assert!(
                (a.roll_rad - b.roll_rad).abs() < 1e-9
                    && (a.pitch_rad - b.pitch_rad).abs() < 1e-9
                    && (a.yaw_rad - b.yaw_rad).abs() < 1e-9,
                "{a:?} vs {b:?}"
            );
        }
    }
}
