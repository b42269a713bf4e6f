//! Reference trajectories of the paper's flight phases (definitions and reasons: docs/control.md, "Scenarios").
//!
//! Positions NED, altitude = -z; the paper's angles only at the interface. Each scenario starts on
//! its reference in trim (the autonomous mission on the ground). The reference also carries the
//! scheduling speed: the level-flight speed whose trim is the operating point (htol, ltoh and
//! autonomous cross the trim table's hover branch; slf flies the cruise trim).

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
    /// Hover to level flight at 40 m: 2 s hover, speed 0 → 15 m/s north over 12 s (smooth step), 6 s
    /// level; pitch follows the trim of the reference speed `[P; A: speeds, times]`.
    Htol,
    /// Level flight to hover: the reverse of htol `[P; A]`.
    Ltoh,
    /// ltoh climbing [`LTOH_CLIMB_M`] over its deceleration (a smooth step with the speed ramp),
    /// `[A]`: the level deceleration asks more of the elevator than the airframe has between 13
    /// and 9 m/s; climbing turns the relative wind up at the duct, as the wind set's 1.2 m/s
    /// downdraft does (docs/control.md, Scenarios).
    LtohClimb,
    /// Take off from NED (0, 0, 0), climb to 30 m, transition west to 6.25 m/s and back, hover,
    /// descend and land at NED (0, -50, 0), heading west throughout `[P: ends; A: path]`.
    Autonomous,
    /// Station keeping: hover at 20 m over the origin, 30 s (the fault-injection and latency flights).
    Hover,
}

impl Scenario {
    /// All scenarios.
    pub const ALL: [Scenario; 13] = [
        Scenario::Arbitrary,
        Scenario::Adh,
        Scenario::Fb,
        Scenario::Lr,
        Scenario::FbPaper,
        Scenario::LrPaper,
        Scenario::Pirouette,
        Scenario::Slf,
        Scenario::Htol,
        Scenario::Ltoh,
        Scenario::LtohClimb,
        Scenario::Autonomous,
        Scenario::Hover,
    ];

    /// The scenarios of the comparison tables (the stress cases excluded).
    pub const COMPARED: [Scenario; 9] = [
        Scenario::Arbitrary,
        Scenario::Adh,
        Scenario::Fb,
        Scenario::Lr,
        Scenario::Pirouette,
        Scenario::Slf,
        Scenario::Htol,
        Scenario::Ltoh,
        Scenario::Autonomous,
    ];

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
            Scenario::Htol => "htol",
            Scenario::Ltoh => "ltoh",
            Scenario::LtohClimb => "ltoh-climb",
            Scenario::Autonomous => "autonomous",
            Scenario::Hover => "hover",
        }
    }

    /// [s] duration `[A]`.
    pub fn duration_s(self) -> f64 {
        match self {
            Scenario::Arbitrary | Scenario::Pirouette => 4.0 * PI,
            Scenario::Fb | Scenario::Lr | Scenario::FbPaper | Scenario::LrPaper => 8.0 * PI,
            Scenario::Adh => 60.0,
            Scenario::Slf | Scenario::Hover => 30.0,
            Scenario::Htol | Scenario::Ltoh | Scenario::LtohClimb => 20.0,
            Scenario::Autonomous => AUTONOMOUS_END_S,
        }
    }

    /// The flight mode the scenario is reported under (its operating points: hover and transition
    /// scenarios are scheduled along the hover branch of the trims, slf flies the cruise trim).
    pub fn mode(self) -> FlightMode {
        match self {
            Scenario::Slf => FlightMode::Cruise,
            Scenario::Htol | Scenario::Ltoh | Scenario::LtohClimb => FlightMode::Transition,
            _ => FlightMode::Hover,
        }
    }

    /// [s] when the landing phase starts (the final descent to the ground), for scenarios that land.
    pub fn landing_from_s(self) -> Option<f64> {
        (self == Scenario::Autonomous).then_some(AUTONOMOUS_LANDING_FROM_S)
    }

    /// True when the vehicle starts standing on the ground (altitude 0, actuators idle).
    pub fn starts_on_ground(self) -> bool {
        self == Scenario::Autonomous
    }

    /// The reference at time `t_s`; `cruise_speed_m_s` is the trim speed of the cruise mode.
    pub fn reference(self, t_s: f64, cruise_speed_m_s: f64) -> Reference {
        let t = t_s.clamp(0.0, self.duration_s());
        let hover = |n: f64, e: f64, alt: f64, vn: f64, ve: f64, vup: f64| Reference {
            pos_ned_m: Vector3::new(n, e, -alt),
            vel_ned_m_s: Vector3::new(vn, ve, -vup),
            heading_rad: 0.0,
            speed_m_s: 0.0,
        };
        match self {
            Scenario::Hover => hover(0.0, 0.0, 20.0, 0.0, 0.0, 0.0),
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
            Scenario::Slf => Reference {
                speed_m_s: cruise_speed_m_s,
                ..hover(cruise_speed_m_s * t, 0.0, 100.0, cruise_speed_m_s, 0.0, 0.0)
            },
            Scenario::Htol | Scenario::Ltoh | Scenario::LtohClimb => {
                // Speed profile v(t) and its integral (distance north).
                let (v, d) = if self == Scenario::Htol {
                    speed_ramp(t, 2.0, TRANSITION_RAMP_S, 0.0, TRANSITION_TOP_SPEED_M_S)
                } else {
                    speed_ramp(t, 2.0, TRANSITION_RAMP_S, TRANSITION_TOP_SPEED_M_S, 0.0)
                };
                let (alt, rate) = match self {
                    Scenario::LtohClimb => {
                        let (s, ds) = smooth_step(((t - 2.0) / TRANSITION_RAMP_S).clamp(0.0, 1.0));
                        let inside = (2.0..2.0 + TRANSITION_RAMP_S).contains(&t);
                        (40.0 + LTOH_CLIMB_M * s, if inside { LTOH_CLIMB_M * ds / TRANSITION_RAMP_S } else { 0.0 })
                    }
                    _ => (40.0, 0.0),
                };
                Reference { speed_m_s: v, ..hover(d, 0.0, alt, v, 0.0, rate) }
            }
            Scenario::Autonomous => autonomous(t),
        }
    }
}

impl std::str::FromStr for Scenario {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Scenario::ALL.into_iter().find(|x| x.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Scenario::ALL.iter().map(|x| x.name()).collect();
            format!("unknown scenario `{s}`: expected one of {}", names.join(", "))
        })
    }
}

/// [m/s] top speed of htol and ltoh `[A]` (on the hover branch, below its fold at 19.75 m/s).
pub const TRANSITION_TOP_SPEED_M_S: f64 = 15.0;

/// [s] duration of the htol/ltoh speed ramp `[A]`: with 8 s the deceleration's pitch-up demand
/// saturated the elevator at the edge of the post-stall trims (trim elevator -21° of ±25°) for some
/// turbulence seeds; 12 s holds for the seeds tested (docs/control.md).
pub const TRANSITION_RAMP_S: f64 = 12.0;

/// [m] the climb of `ltoh-climb` over its deceleration `[A]`: a smooth step of 10 m with the speed
/// ramp climbs at 1.1-1.5 m/s while the speed falls from 12.6 to 9 m/s, where the level trims
/// already need 21-22.4° of the 25° elevator.
pub const LTOH_CLIMB_M: f64 = 10.0;

const AUTONOMOUS_END_S: f64 = 56.0;

/// Speed v0 until t0, a smooth step to v1 over `dur` seconds, then v1; returns (speed, distance).
fn speed_ramp(t: f64, t0: f64, dur: f64, v0: f64, v1: f64) -> (f64, f64) {
    if t <= t0 {
        return (v0, v0 * t);
    }
    let x = ((t - t0) / dur).min(1.0);
    let (s, _) = smooth_step(x);
    // ∫₀^x s dx = 2.5 x⁴ - 3 x⁵ + x⁶.
    let int = 2.5 * x.powi(4) - 3.0 * x.powi(5) + x.powi(6);
    let d_ramp = v0 * dur * x + (v1 - v0) * dur * int;
    let after = (t - t0 - dur).max(0.0) * v1;
    (v0 + (v1 - v0) * s, v0 * t0 + d_ramp + after)
}

/// [m] altitude of the autonomous mission's flare: the descent stops here before touchdown `[A]`.
pub const FLARE_ALTITUDE_M: f64 = 1.0;
/// [s] the autonomous mission's landing phase: from the flare hold to touchdown and standing `[A]`.
pub const AUTONOMOUS_LANDING_FROM_S: f64 = 48.0;

/// The autonomous mission: climb 0 → 30 m over 12 s, hover 3 s, west: accelerate to 6.25 m/s over
/// 8 s and decelerate over 8 s (50 m), hover 4 s, descend to the flare altitude (1 m) over 13 s,
/// hold it 2 s, touch down over 4 s (at most 0.47 m/s), stand 2 s.
fn autonomous(t: f64) -> Reference {
    let alt_top = 30.0;
    let flare = FLARE_ALTITUDE_M;
    let (alt, vup) = if t < 12.0 {
        let (s, ds) = smooth_step(t / 12.0);
        (alt_top * s, alt_top * ds / 12.0)
    } else if t < 35.0 {
        (alt_top, 0.0)
    } else if t < 50.0 {
        let (s, ds) = smooth_step((t - 35.0) / 13.0);
        (alt_top - (alt_top - flare) * s, -(alt_top - flare) * ds / 13.0)
    } else {
        let (s, ds) = smooth_step((t - 50.0) / 4.0);
        (flare * (1.0 - s), -flare * ds / 4.0)
    };
    let v_top = 6.25;
    let (mut v, mut west) = speed_ramp(t, 15.0, 8.0, 0.0, v_top);
    if t > 23.0 {
        let (v2, d2) = speed_ramp(t - 23.0, 0.0, 8.0, v_top, 0.0);
        let (_, d1) = speed_ramp(23.0, 15.0, 8.0, 0.0, v_top);
        v = v2;
        west = d1 + d2;
    }
    Reference {
        pos_ned_m: Vector3::new(0.0, -west, -alt),
        vel_ned_m_s: Vector3::new(0.0, -v, -vup),
        heading_rad: -std::f64::consts::FRAC_PI_2,
        speed_m_s: v,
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
        assert_eq!("htol".parse::<Scenario>().unwrap(), Scenario::Htol);
    }

    #[test]
    fn the_autonomous_mission_starts_at_the_origin_and_lands_50_m_west() {
        let a = Scenario::Autonomous;
        let r0 = a.reference(0.0, 0.0);
        assert!(r0.pos_ned_m.norm() < 1e-12 && r0.vel_ned_m_s.norm() < 1e-12);
        let r1 = a.reference(a.duration_s(), 0.0);
        assert!((r1.pos_ned_m - Vector3::new(0.0, -50.0, 0.0)).norm() < 1e-9, "{:?}", r1.pos_ned_m);
        assert!(r1.vel_ned_m_s.norm() < 1e-12);
        // The scheduling speed is the horizontal reference speed.
        for k in 0..100 {
            let r = a.reference(k as f64 * 0.56, 0.0);
            assert!((r.speed_m_s - r.vel_ned_m_s.xy().norm()).abs() < 1e-9);
        }
    }

    #[test]
    fn htol_reaches_its_top_speed_and_ltoh_comes_back_to_hover() {
        let h = Scenario::Htol.reference(20.0, 0.0);
        assert!((h.speed_m_s - TRANSITION_TOP_SPEED_M_S).abs() < 1e-12);
        assert_eq!(Scenario::Ltoh.reference(20.0, 0.0).speed_m_s, 0.0);
        assert_eq!(Scenario::Htol.reference(1.0, 0.0).speed_m_s, 0.0);
    }

    #[test]
    fn ltoh_climb_is_ltoh_with_a_smooth_climb_whose_rate_is_its_altitudes_derivative() {
        let (c, l) = (Scenario::LtohClimb, Scenario::Ltoh);
        for t in [0.0, 1.0, 2.0, 5.0, 8.0, 11.0, 14.0, 20.0] {
            let (rc, rl) = (c.reference(t, 0.0), l.reference(t, 0.0));
            assert_eq!(
                (rc.speed_m_s, rc.pos_ned_m.x, rc.vel_ned_m_s.x),
                (rl.speed_m_s, rl.pos_ned_m.x, rl.vel_ned_m_s.x)
            );
            let alt = |t: f64| -c.reference(t, 0.0).pos_ned_m.z;
            let h = 1e-5;
            let rate = (alt(t + h) - alt((t - h).max(0.0))) / (t + h - (t - h).max(0.0));
            assert!((-rc.vel_ned_m_s.z - rate).abs() < 1e-4, "t = {t}: {} vs {rate}", -rc.vel_ned_m_s.z);
        }
        let alt = |t: f64| -c.reference(t, 0.0).pos_ned_m.z;
        assert_eq!((alt(0.0), alt(20.0)), (40.0, 40.0 + LTOH_CLIMB_M));
        assert_eq!(c.mode(), l.mode());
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
