//! The flight's outcome: declared criteria (`[outcome]` in the run file) and the per-cycle
//! accumulators that decide whether a flight passed.
//!
//! A flight fails when it diverges (as before: the state is no longer valid, or the position error
//! exceeds 200 m), and also when it
//! - leaves its reference by more than `max_position_error_m`;
//! - is more than `max_attitude_error_deg` from the commanded attitude while armed;
//! - touches the ground after take-off while the reference is still above
//!   `crash_reference_altitude_m` (a crash: ground contact before the landing phase);
//! - touches down faster than `max_touchdown_speed_m_s` (vertical, at the first contact);
//! - comes to rest on the ground (speed below [`AT_REST_M_S`], body rates below
//!   [`AT_REST_RAD_S`], for [`AT_REST_HOLD_S`] or until the end of the flight) with its duct axis
//!   more than `max_ground_tilt_deg` from vertical (tipped over; a vehicle that touches down on
//!   one foot and settles on all four is not, nor one that passes through the top of a rock);
//! - keeps an actuator (throttle, aileron, elevator, rudder) on a box bound for more than
//!   `max_saturated_fraction` of a sliding window of `actuator_window_s`, or reverses it between
//!   its two bounds more than `max_bound_reversals` times in that window (a saturated limit cycle);
//! - has more than `max_solver_failures` failed QP solves (both loops).
//!
//! The accumulators are fixed-size (the sliding window is a ring allocated once, before the
//! flight), so recording a cycle allocates nothing.

use crate::summary::{Failure, FailureReason, OutcomeSummary, PerActuator, TouchdownSummary};
use runfile::outcome::OutcomeConfig;

/// The actuators in the order of the command vector.
pub const ACTUATORS: [&str; 4] = ["throttle", "aileron", "elevator", "rudder"];

/// [m/s] below this speed a vehicle on the ground is at rest (tip-over is judged at rest).
pub const AT_REST_M_S: f64 = 0.05;
/// [rad/s] below this body rate a vehicle on the ground is at rest.
pub const AT_REST_RAD_S: f64 = 0.05;
/// [s] how long a vehicle must stay below both rest thresholds to be at rest: a vehicle rocking
/// on one foot after a tilted touchdown stops for a few cycles at the top of each swing (the
/// autonomous mission, MPC, wind, seed 30: 25.6° for 2 cycles, then back on all four feet, at rest
/// upright from 1.7 s later), which is not rest.
pub const AT_REST_HOLD_S: f64 = 0.25;

/// What a cycle tells the outcome.
#[derive(Debug, Clone, Copy)]
pub struct CycleObservation {
    /// [s] time at the end of the cycle (the state after the plant's step).
    pub t_s: f64,
    /// [m] distance from the reference position.
    pub position_error_m: f64,
    /// [rad] attitude error against the commanded attitude (rotation angle); `None` when disarmed.
    pub attitude_error_rad: Option<f64>,
    /// [m] altitude of the CG.
    pub altitude_m: f64,
    /// [m] altitude of the reference.
    pub reference_altitude_m: f64,
    /// [m] lowest contact point above the ground (≤ 0: on the ground).
    pub ground_clearance_m: f64,
    /// [m/s] [NED] vertical velocity (down positive).
    pub vel_down_m_s: f64,
    /// [rad] angle of the duct axis from vertical.
    pub tilt_rad: f64,
    /// [m/s] speed (NED velocity norm).
    pub speed_m_s: f64,
    /// [rad/s] body rate norm.
    pub rate_rad_s: f64,
    /// Which actuators sit on their lower (-1) or upper (+1) bound (0: inside); `None` when disarmed.
    pub on_bound: Option<[i8; 4]>,
    /// Failed QP solves so far (both loops).
    pub solver_failures: u64,
}

/// A value beyond its bound (NaN is beyond every bound).
fn exceeds(v: f64, bound: f64) -> bool {
    v.is_nan() || v > bound
}

/// The first violation of one criterion: when, and the value then.
#[derive(Debug, Clone, Copy, Default)]
struct First {
    at_s: Option<f64>,
    value: f64,
}

impl First {
    fn mark(&mut self, t: f64, value: f64) {
        if self.at_s.is_none() {
            *self = First { at_s: Some(t), value };
        }
    }
}

/// The touchdown: the first ground contact after take-off.
#[derive(Debug, Clone, Copy)]
struct Touchdown {
    at_s: f64,
    vel_down_m_s: f64,
    tilt_rad: f64,
}

/// The per-cycle accumulators of the outcome criteria (fixed size: recording allocates nothing).
#[derive(Debug, Clone)]
pub struct Outcome {
    cfg: OutcomeConfig,
    ts_s: f64,
    max_pos: (f64, f64),
    max_att: (f64, f64),
    max_ground_tilt: f64,
    airborne: bool,
    touchdown: Option<Touchdown>,
    /// Since when the vehicle has been on the ground below the rest thresholds, and its largest
    /// tilt since then [deg].
    rest: Option<(f64, f64)>,
    window: Vec<u8>,
    head: usize,
    on: [u32; 4],
    reversals: [u32; 4],
    last_side: [i8; 4],
    on_total: [u64; 4],
    worst_on: [u32; 4],
    worst_reversals: [u32; 4],
    solver_failures: u64,
    position: First,
    attitude: First,
    crash: First,
    tip_over: First,
    saturated: [First; 4],
    cycling: [First; 4],
    solver: First,
}

impl Outcome {
    /// Accumulators for a run of control period `ts_s` (the window's ring is allocated here).
    pub fn new(cfg: &OutcomeConfig, ts_s: f64) -> Self {
        let n = ((cfg.actuator_window_s / ts_s).round() as usize).max(1);
        Self {
            cfg: cfg.clone(),
            ts_s,
            max_pos: (0.0, 0.0),
            max_att: (0.0, 0.0),
            max_ground_tilt: 0.0,
            airborne: false,
            touchdown: None,
            rest: None,
            window: vec![0; n],
            head: 0,
            on: [0; 4],
            reversals: [0; 4],
            last_side: [0; 4],
            on_total: [0; 4],
            worst_on: [0; 4],
            worst_reversals: [0; 4],
            solver_failures: 0,
            position: First::default(),
            attitude: First::default(),
            crash: First::default(),
            tip_over: First::default(),
            saturated: [First::default(); 4],
            cycling: [First::default(); 4],
            solver: First::default(),
        }
    }

    /// Accounts for one cycle (allocates nothing).
    pub fn observe(&mut self, o: &CycleObservation) {
        let c = &self.cfg;
        let t = o.t_s;
        if o.position_error_m > self.max_pos.0 || o.position_error_m.is_nan() {
            self.max_pos = (o.position_error_m, t);
        }
        if exceeds(o.position_error_m, c.max_position_error_m) {
            self.position.mark(t, o.position_error_m);
        }
        if let Some(e) = o.attitude_error_rad {
            let deg = e.to_degrees();
            if deg > self.max_att.0 || deg.is_nan() {
                self.max_att = (deg, t);
            }
            if exceeds(deg, c.max_attitude_error_deg) {
                self.attitude.mark(t, deg);
            }
        }
        // Ground: a crash is a contact after take-off while the reference is still airborne; the
        // first other contact after take-off is the touchdown.
        let contact = o.ground_clearance_m <= 0.0;
        if contact {
            let tilt = o.tilt_rad.to_degrees();
            self.max_ground_tilt = self.max_ground_tilt.max(tilt);
            let at_rest = o.speed_m_s < AT_REST_M_S && o.rate_rad_s < AT_REST_RAD_S;
            self.rest = match (at_rest, self.rest) {
                (false, _) => None,
                (true, None) => Some((t, tilt)),
                (true, Some((since, worst))) => Some((since, if tilt.is_nan() { tilt } else { worst.max(tilt) })),
            };
            if let Some((since, worst)) = self.rest
                && t - since >= AT_REST_HOLD_S - 1e-9
                && exceeds(worst, c.max_ground_tilt_deg)
            {
                self.tip_over.mark(since, worst);
            }
            if self.airborne {
                if o.reference_altitude_m > c.crash_reference_altitude_m {
                    self.crash.mark(t, o.vel_down_m_s);
                } else if self.touchdown.is_none() {
                    self.touchdown = Some(Touchdown { at_s: t, vel_down_m_s: o.vel_down_m_s, tilt_rad: o.tilt_rad });
                }
            }
        } else {
            self.rest = None;
        }
        self.airborne |= o.altitude_m > c.crash_reference_altitude_m;
        // Actuators: the sliding window's ring holds, per cycle, bit i (on a bound) and bit 4 + i
        // (reversed from the other bound) of actuator i.
        let old = self.window[self.head];
        let mut bits = 0u8;
        if let Some(sides) = o.on_bound {
            for (i, &side) in sides.iter().enumerate() {
                if side != 0 {
                    bits |= 1 << i;
                    if self.last_side[i] == -side {
                        bits |= 1 << (4 + i);
                    }
                    self.last_side[i] = side;
                }
            }
        }
        self.window[self.head] = bits;
        self.head = (self.head + 1) % self.window.len();
        let n = self.window.len() as f64;
        for i in 0..4 {
            let (was_on, was_rev) = (u32::from(old >> i & 1), u32::from(old >> (4 + i) & 1));
            let (is_on, is_rev) = (u32::from(bits >> i & 1), u32::from(bits >> (4 + i) & 1));
            self.on[i] = self.on[i] - was_on + is_on;
            self.reversals[i] = self.reversals[i] - was_rev + is_rev;
            self.on_total[i] += u64::from(is_on);
            self.worst_on[i] = self.worst_on[i].max(self.on[i]);
            self.worst_reversals[i] = self.worst_reversals[i].max(self.reversals[i]);
            let frac = f64::from(self.on[i]) / n;
            if frac > c.max_saturated_fraction {
                self.saturated[i].mark(t, frac);
            }
            if self.reversals[i] > c.max_bound_reversals {
                self.cycling[i].mark(t, f64::from(self.reversals[i]));
            }
        }
        self.solver_failures = o.solver_failures;
        if o.solver_failures > c.max_solver_failures {
            self.solver.mark(t, o.solver_failures as f64);
        }
    }

    /// The failures, in order of time: `(reason, at_s, detail)`.
    pub fn failures(&self, diverged_at_s: Option<f64>) -> Vec<(FailureReason, f64, String)> {
        let c = &self.cfg;
        let mut f = Vec::new();
        if let Some(t) = diverged_at_s {
            f.push((
                FailureReason::Diverged,
                t,
                "the state is no longer valid or the position error exceeds 200 m".to_owned(),
            ));
        }
        if let Some(t) = self.position.at_s {
            f.push((
                FailureReason::PositionError,
                t,
                format!(
                    "position error {:.2} m > {} m (`outcome.max_position_error_m`); largest {:.2} m at {:.2} s",
                    self.position.value, c.max_position_error_m, self.max_pos.0, self.max_pos.1
                ),
            ));
        }
        if let Some(t) = self.attitude.at_s {
            f.push((
                FailureReason::AttitudeError,
                t,
                format!(
                    "attitude error {:.1} deg > {} deg against the commanded attitude (`outcome.max_attitude_error_deg`); largest {:.1} deg at {:.2} s",
                    self.attitude.value, c.max_attitude_error_deg, self.max_att.0, self.max_att.1
                ),
            ));
        }
        if let Some(t) = self.crash.at_s {
            f.push((
                FailureReason::Crash,
                t,
                format!(
                    "ground contact at {:.2} m/s down while the reference is above {} m (`outcome.crash_reference_altitude_m`)",
                    self.crash.value, c.crash_reference_altitude_m
                ),
            ));
        }
        if let Some(td) = self.touchdown.filter(|td| exceeds(td.vel_down_m_s.abs(), c.max_touchdown_speed_m_s)) {
            f.push((
                FailureReason::HardTouchdown,
                td.at_s,
                format!(
                    "touchdown at {:.2} m/s vertical > {} m/s (`outcome.max_touchdown_speed_m_s`)",
                    td.vel_down_m_s.abs(),
                    c.max_touchdown_speed_m_s
                ),
            ));
        }
        // A rest shorter than AT_REST_HOLD_S counts when the flight ends in it.
        let tip_over = self
            .tip_over
            .at_s
            .map(|t| (t, self.tip_over.value))
            .or(self.rest.filter(|&(_, worst)| exceeds(worst, c.max_ground_tilt_deg)));
        if let Some((t, tilt)) = tip_over {
            f.push((
                FailureReason::TipOver,
                t,
                format!(
                    "at rest on the ground with the duct axis {tilt:.1} deg from vertical > {} deg (`outcome.max_ground_tilt_deg`); largest {:.1} deg",
                    c.max_ground_tilt_deg, self.max_ground_tilt
                ),
            ));
        }
        for (i, name) in ACTUATORS.iter().enumerate() {
            if let Some(t) = self.saturated[i].at_s {
                f.push((
                    FailureReason::ActuatorSaturated,
                    t,
                    format!(
                        "{} on a bound {:.1} % of {} s > {:.1} % (`outcome.max_saturated_fraction`)",
                        name,
                        100.0 * self.saturated[i].value,
                        c.actuator_window_s,
                        100.0 * c.max_saturated_fraction
                    ),
                ));
            }
            if let Some(t) = self.cycling[i].at_s {
                f.push((
                    FailureReason::ActuatorLimitCycle,
                    t,
                    format!(
                        "{} reversed between its bounds {} times in {} s > {} (`outcome.max_bound_reversals`)",
                        name, self.cycling[i].value, c.actuator_window_s, c.max_bound_reversals
                    ),
                ));
            }
        }
        if let Some(t) = self.solver.at_s {
            f.push((
                FailureReason::SolverFailures,
                t,
                format!(
                    "{} failed QP solves > {} (`outcome.max_solver_failures`); {} in all",
                    self.solver.value, c.max_solver_failures, self.solver_failures
                ),
            ));
        }
        f.sort_by(|a, b| a.1.total_cmp(&b.1));
        f
    }

    /// summary.json's `outcome`: the verdict, the failures and the quantities the criteria use.
    pub fn summary(&self, diverged_at_s: Option<f64>) -> OutcomeSummary {
        let failures: Vec<Failure> = self
            .failures(diverged_at_s)
            .into_iter()
            .map(|(reason, at_s, detail)| Failure { reason, at_s, detail })
            .collect();
        let n = self.window.len() as f64;
        OutcomeSummary {
            passed: failures.is_empty(),
            failures,
            max_position_error_m: self.max_pos.0,
            max_position_error_at_s: self.max_pos.1,
            max_attitude_error_deg: self.max_att.0,
            max_attitude_error_at_s: self.max_att.1,
            touchdown: self.touchdown.map(|td| TouchdownSummary {
                at_s: td.at_s,
                vertical_speed_m_s: td.vel_down_m_s,
                tilt_deg: td.tilt_rad.to_degrees(),
            }),
            max_ground_tilt_deg: self.max_ground_tilt,
            time_on_bounds_s: PerActuator::from_array(self.on_total.map(|v| v as f64 * self.ts_s)),
            worst_window_fraction_on_bounds: PerActuator::from_array(self.worst_on.map(|v| f64::from(v) * (1.0 / n))),
            worst_window_bound_reversals: PerActuator::from_array(self.worst_reversals),
            solver_failures: self.solver_failures,
            criteria: self.cfg.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A flight at 20 m that descends to the ground (reference following it down from `land_s`)
    /// and touches down at `vz` m/s with the duct axis `tilt_deg` from vertical.
    fn landing(vz: f64, tilt_deg: f64) -> Outcome {
        let mut o = Outcome::new(&OutcomeConfig::default(), 0.01);
        for k in 0..3000 {
            let t = k as f64 * 0.01;
            let alt = (20.0 - t).max(0.0);
            let contact = alt <= 0.0;
            o.observe(&CycleObservation {
                t_s: t,
                position_error_m: 0.1,
                attitude_error_rad: (!contact).then_some(0.02),
                altitude_m: alt,
                reference_altitude_m: alt,
                ground_clearance_m: if contact { -0.001 } else { alt },
                vel_down_m_s: if contact { vz } else { 1.0 },
                tilt_rad: if contact { tilt_deg.to_radians() } else { 0.01 },
                // At rest half a second after the contact.
                speed_m_s: if alt > 0.0 || t < 20.5 { 1.0 } else { 0.0 },
                rate_rad_s: 0.0,
                on_bound: (!contact).then_some([0; 4]),
                solver_failures: 0,
            });
        }
        o
    }

    fn reasons(o: &Outcome) -> Vec<&'static str> {
        o.failures(None).iter().map(|f| f.0.name()).collect()
    }

    #[test]
    fn an_upright_soft_landing_passes() {
        let o = landing(0.2, 1.0);
        assert!(reasons(&o).is_empty(), "{:?}", o.failures(None));
        let j = o.summary(None);
        assert!(j.passed);
        assert!((j.touchdown.unwrap().vertical_speed_m_s - 0.2).abs() < 1e-12);
    }

    #[test]
    fn a_tipped_over_landing_fails() {
        let o = landing(0.2, 80.0);
        assert_eq!(reasons(&o), ["tip_over"]);
        assert!(!o.summary(None).passed);
    }

    #[test]
    fn a_touchdown_on_one_foot_that_settles_upright_passes() {
        let mut o = Outcome::new(&OutcomeConfig::default(), 0.01);
        for k in 0..600 {
            let t = k as f64 * 0.01;
            let alt = (2.0 - t).max(0.0);
            let contact = alt <= 0.0;
            // 25° at the contact, upright and at rest from 3 s.
            let settled = t >= 3.0;
            o.observe(&CycleObservation {
                t_s: t,
                position_error_m: 0.1,
                attitude_error_rad: (!contact).then_some(0.02),
                altitude_m: alt,
                reference_altitude_m: alt,
                ground_clearance_m: if contact { -0.001 } else { alt },
                vel_down_m_s: if contact { 0.3 } else { 0.5 },
                tilt_rad: if settled { 0.01 } else { 25f64.to_radians() },
                speed_m_s: if settled { 0.0 } else { 0.5 },
                rate_rad_s: if settled { 0.0 } else { 1.0 },
                on_bound: (!contact).then_some([0; 4]),
                solver_failures: 0,
            });
        }
        assert!(reasons(&o).is_empty(), "{:?}", o.failures(None));
    }

    /// A touchdown at `tilt_deg` that rocks on one foot: it stops at the top of a swing for
    /// `apex_s` from 2.5 s, then settles upright (`settles`) or stays there to the end of the flight.
    fn rocking(apex_s: f64, settles: bool) -> Outcome {
        let mut o = Outcome::new(&OutcomeConfig::default(), 0.01);
        // Settling: upright and at rest 0.5 s after the apex; otherwise the flight ends at rest.
        let end_s = if settles { 5.0 + apex_s } else { 2.5 + apex_s - 0.01 };
        for k in 0..=(end_s / 0.01).round() as usize {
            let t = k as f64 * 0.01;
            let alt = (2.0 - t).max(0.0);
            let contact = alt <= 0.0;
            let apex = (2.5..2.5 + apex_s).contains(&t);
            let settled = settles && t >= 3.0 + apex_s;
            o.observe(&CycleObservation {
                t_s: t,
                position_error_m: 0.1,
                attitude_error_rad: (!contact).then_some(0.02),
                altitude_m: alt,
                reference_altitude_m: alt,
                ground_clearance_m: if contact { -0.001 } else { alt },
                vel_down_m_s: if contact { 0.3 } else { 0.5 },
                tilt_rad: if settled { 0.01 } else { 25f64.to_radians() },
                speed_m_s: if apex || settled { 0.0 } else { 0.5 },
                rate_rad_s: if apex || settled { 0.0 } else { 1.0 },
                on_bound: (!contact).then_some([0; 4]),
                solver_failures: 0,
            });
        }
        o
    }

    #[test]
    fn the_top_of_a_rock_is_not_rest_but_a_tilted_rest_to_the_end_of_the_flight_is() {
        assert!(reasons(&rocking(0.03, true)).is_empty(), "{:?}", rocking(0.03, true).failures(None));
        assert_eq!(reasons(&rocking(AT_REST_HOLD_S + 0.05, true)), ["tip_over"]);
        // The flight ends 0.1 s into a tilted rest: shorter than the hold, still a tip-over.
        assert_eq!(reasons(&rocking(0.1, false)), ["tip_over"]);
    }

    #[test]
    fn a_hard_touchdown_fails() {
        assert_eq!(reasons(&landing(2.5, 1.0)), ["hard_touchdown"]);
    }

    #[test]
    fn a_vane_banging_between_its_bounds_is_a_limit_cycle() {
        let mut o = Outcome::new(&OutcomeConfig::default(), 0.01);
        for k in 0..400 {
            // Aileron alternating between its bounds every 0.25 s, airborne.
            let side = if (k / 25) % 2 == 0 { 1 } else { -1 };
            o.observe(&CycleObservation {
                t_s: k as f64 * 0.01,
                position_error_m: 0.1,
                attitude_error_rad: Some(0.01),
                altitude_m: 20.0,
                reference_altitude_m: 20.0,
                ground_clearance_m: 19.6,
                vel_down_m_s: 0.0,
                tilt_rad: 0.0,
                speed_m_s: 0.0,
                rate_rad_s: 0.0,
                on_bound: Some([0, side, 0, 0]),
                solver_failures: 0,
            });
        }
        let r = reasons(&o);
        assert!(r.contains(&"actuator_limit_cycle") && r.contains(&"actuator_saturated"), "{r:?}");
        assert_eq!(o.summary(None).worst_window_fraction_on_bounds.aileron, 1.0);
    }

    #[test]
    fn the_criteria_are_validated_naming_the_key() {
        assert!(OutcomeConfig::default().validate().is_ok());
        let bad = OutcomeConfig { max_attitude_error_deg: f64::NAN, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("outcome.max_attitude_error_deg"));
        let bad = OutcomeConfig { actuator_window_s: 0.0, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("outcome.actuator_window_s"));
    }
}
