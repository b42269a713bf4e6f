//! Reference trajectories of the paper's flight phases (spec/control.md, Scenarios).
//!
//! Positions NED, altitude = -z; the paper's angles only at the interface. Each scenario starts on
//! its reference in trim. The scenarios that fly one operating point are here; the ones that cross
//! the trim table (htol, ltoh, autonomous) need the gain schedule and come with it.

use std::f64::consts::PI;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::loops::Reference;
use crate::trim::FlightMode;

/// A named reference trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scenario {
    /// Hover test along a smooth 3-D curve (x = 5 sin(t/2), y = 5 (1 - cos(t/2)), altitude 40 + t) `[A]`.
    Arbitrary,
    /// Ascend to 40 m, hover, descend to 20 m, hover, ascend to 40 m, smooth steps `[A]`.
    Adh,
    /// Forward-backward: hover at 40 m, north = 10 sin(t/2) `[A]`.
    Fb,
    /// Left-right: hover at 40 m, east = 10 sin(t/2) `[A]`.
    Lr,
    /// The paper's forward-backward, north = 10 sin t: a stress case beyond the vanes' authority.
    FbPaper,
    /// The paper's left-right, east = 10 sin t: a stress case.
    LrPaper,
    /// Hover at 40 m, belly north, rotation about the duct axis 10 sin t degrees `[P]`.
    Pirouette,
    /// Steady level flight at 100 m, α = 5° (paper pitch 5°), cruise speed from the trim `[P]`.
    Slf,
}

impl Scenario {
    /// All scenarios available now.
    pub const ALL: [Scenario; 8] = [
        Scenario::Arbitrary,
        Scenario::Adh,
        Scenario::Fb,
        Scenario::Lr,
        Scenario::FbPaper,
        Scenario::LrPaper,
        Scenario::Pirouette,
        Scenario::Slf,
    ];

    /// The scenarios of the comparison tables (the stress cases excluded).
    pub const COMPARED: [Scenario; 6] =
        [Scenario::Arbitrary, Scenario::Adh, Scenario::Fb, Scenario::Lr, Scenario::Pirouette, Scenario::Slf];

    /// Name on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::Arbitrary => "arbitrary",
            Scenario::Adh => "adh",
            Scenario::Fb => "fb",
            Scenario::Lr => "lr",
            Scenario::FbPaper => "fb-paper",
            Scenario::LrPaper => "lr-paper",
            Scenario::Pirouette => "pirouette",
            Scenario::Slf => "slf",
        }
    }

    /// [s] duration `[A]`.
    pub fn duration_s(self) -> f64 {
        match self {
            Scenario::Arbitrary | Scenario::Pirouette => 4.0 * PI,
            Scenario::Fb | Scenario::Lr | Scenario::FbPaper | Scenario::LrPaper => 8.0 * PI,
            Scenario::Adh => 60.0,
            Scenario::Slf => 30.0,
        }
    }

    /// The flight mode (operating point) the scenario flies.
    pub fn mode(self) -> FlightMode {
        match self {
            Scenario::Slf => FlightMode::Cruise,
            _ => FlightMode::Hover,
        }
    }

    /// The reference at time `t_s`; `cruise_speed_m_s` is the trim speed of the cruise mode.
    pub fn reference(self, t_s: f64, cruise_speed_m_s: f64) -> Reference {
        let t = t_s.clamp(0.0, self.duration_s());
        let hover = |n: f64, e: f64, alt: f64, vn: f64, ve: f64, vup: f64| Reference {
            pos_ned_m: Vector3::new(n, e, -alt),
            vel_ned_m_s: Vector3::new(vn, ve, -vup),
            heading_rad: 0.0,
        };
        match self {
            Scenario::Arbitrary => {
                let (s, c) = (t / 2.0).sin_cos();
                hover(5.0 * s, 5.0 * (1.0 - c), 40.0 + t, 2.5 * c, 2.5 * s, 1.0)
            }
            Scenario::Adh => {
                // (start time, from altitude, to altitude) of each 10 s smooth step.
                let steps = [(0.0, 20.0, 40.0), (20.0, 40.0, 20.0), (40.0, 20.0, 40.0)];
                let mut alt = 20.0;
                let mut rate = 0.0;
                for (t0, a0, a1) in steps {
                    if t >= t0 {
                        let (s, ds) = smooth_step((t - t0) / 10.0);
                        alt = a0 + (a1 - a0) * s;
                        rate = (a1 - a0) * ds / 10.0;
                    }
                }
                hover(0.0, 0.0, alt, 0.0, 0.0, rate)
            }
            Scenario::Fb => hover(10.0 * (t / 2.0).sin(), 0.0, 40.0, 5.0 * (t / 2.0).cos(), 0.0, 0.0),
            Scenario::Lr => hover(0.0, 10.0 * (t / 2.0).sin(), 40.0, 0.0, 5.0 * (t / 2.0).cos(), 0.0),
            Scenario::FbPaper => hover(10.0 * t.sin(), 0.0, 40.0, 10.0 * t.cos(), 0.0, 0.0),
            Scenario::LrPaper => hover(0.0, 10.0 * t.sin(), 40.0, 0.0, 10.0 * t.cos(), 0.0),
            Scenario::Pirouette => {
                // Rotation about the duct axis = our body yaw in hover (the paper's roll).
                Reference { heading_rad: 10f64.to_radians() * t.sin(), ..hover(0.0, 0.0, 40.0, 0.0, 0.0, 0.0) }
            }
            Scenario::Slf => hover(cruise_speed_m_s * t, 0.0, 100.0, cruise_speed_m_s, 0.0, 0.0),
        }
    }
}

impl std::str::FromStr for Scenario {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Scenario::ALL.into_iter().find(|x| x.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Scenario::ALL.iter().map(|x| x.name()).collect();
            let later = if matches!(s, "htol" | "ltoh" | "autonomous") {
                " (the transition scenarios need the gain schedule, not built yet)"
            } else {
                ""
            };
            format!("unknown scenario `{s}`{later}: expected one of {}", names.join(", "))
        })
    }
}

/// Quintic smooth step on [0, 1] and its derivative (zero velocity and acceleration at both ends).
pub fn smooth_step(x: f64) -> (f64, f64) {
    let x = x.clamp(0.0, 1.0);
    let s = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x);
    let ds = 30.0 * x * x * (1.0 - x) * (1.0 - x);
    (s, ds)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_velocities_are_the_derivatives_of_the_positions() {
        for sc in Scenario::ALL {
            for k in 1..50 {
                let t = sc.duration_s() * k as f64 / 50.0;
                let h = 1e-6;
                let fd = (sc.reference(t + h, 22.45).pos_ned_m - sc.reference(t - h, 22.45).pos_ned_m) / (2.0 * h);
                let v = sc.reference(t, 22.45).vel_ned_m_s;
                assert!((fd - v).norm() < 1e-5, "{} at {t}: {fd:?} vs {v:?}", sc.name());
            }
        }
    }

    #[test]
    fn names_round_trip_and_unknown_names_list_the_choices() {
        for sc in Scenario::ALL {
            assert_eq!(sc.name().parse::<Scenario>().unwrap(), sc);
        }
        let e = "loop".parse::<Scenario>().unwrap_err();
        assert!(e.contains("arbitrary") && e.contains("slf"), "{e}");
        assert!("htol".parse::<Scenario>().unwrap_err().contains("gain schedule"));
    }

    #[test]
    fn adh_ascends_descends_and_ascends() {
        let alt = |t: f64| -Scenario::Adh.reference(t, 0.0).pos_ned_m.z;
        assert_eq!(alt(0.0), 20.0);
        assert!((alt(15.0) - 40.0).abs() < 1e-12);
        assert!((alt(35.0) - 20.0).abs() < 1e-12);
        assert!((alt(55.0) - 40.0).abs() < 1e-12);
    }
}
