//! `summary.json`: what a flight produced, as one typed document written and read back by the
//! same types. Every key is required when a summary is read ([`Summary::read`]): a key renamed
//! or left out is an error naming the file and the key, never a silent default. Only `faults`
//! and `recovery`, which a stack run under the realtime schedule adds, may be absent.
//!
//! A number that is not finite is written as `null` (JSON has no NaN) and read back as NaN.

use std::path::Path;

use anyhow::{Context, Result, bail};
use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use dfuav::trim::FlightMode;
use runfile::Disturbance;
use runfile::outcome::OutcomeConfig;
use serde::{Deserialize, Deserializer, Serialize};

use crate::latency::Percentiles;

/// The `format` of the documents this module writes and reads.
pub const FORMAT: &str = "dfuav.sim-summary.v1";

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Summary {
    /// [`FORMAT`].
    pub format: String,
    /// The scenario flown.
    pub scenario: Scenario,
    /// The law in both loops.
    pub controller: ControllerKind,
    /// The disturbance set.
    pub disturbance: Disturbance,
    /// The seed of every random stream.
    pub seed: u64,
    /// The scenario's flight mode.
    pub mode: FlightMode,
    /// [s] simulated time (the last row's).
    #[serde(deserialize_with = "nan_if_null")]
    pub duration_s: f64,
    /// Cycles logged.
    pub cycles: usize,
    /// The flight diverged (invalid state, or more than 200 m from its reference).
    pub diverged: bool,
    /// [s] when it diverged.
    #[serde(deserialize_with = "required")]
    pub diverged_at_s: Option<f64>,
    /// [s] the first cycle disarmed (landed).
    #[serde(deserialize_with = "required")]
    pub landed_at_s: Option<f64>,
    /// Mean squared errors per axis (m², rad²).
    pub mse: Axes,
    /// Mean absolute errors per axis (m, rad).
    pub mae: Axes,
    /// The position error split by what the reference does at each cycle: where the error comes from.
    pub position_error_by_motion: ErrorByMotion,
    /// The units of `mse` and `mae`, in words.
    pub units: String,
    /// Largest violation of the commands' box and rate bounds (armed cycles).
    #[serde(deserialize_with = "nan_if_null")]
    pub max_constraint_violation: f64,
    /// [s] when it happened (`None`: never violated).
    #[serde(deserialize_with = "required")]
    pub max_constraint_violation_at_s: Option<f64>,
    /// Input total variation (throttle [-], aileron, elevator, rudder [rad]).
    #[serde(deserialize_with = "nan_if_null_array")]
    pub input_total_variation: [f64; 4],
    /// Compute time of each loop.
    pub solver: Solvers,
    /// The true vehicle's parameter factors (`None`: the nominal vehicle).
    #[serde(deserialize_with = "required")]
    pub perturbation: Option<Vec<Factor>>,
    /// The outcome criteria and the verdict.
    pub outcome: OutcomeSummary,
    /// The gain schedule of the run.
    pub schedule: ScheduleSummary,
    /// The fault plan and how the stack took it (realtime stack runs only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub faults: Option<Vec<FaultRecord>>,
    /// The recovery ladder's counters (realtime stack runs only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recovery: Option<RecoverySummary>,
}

/// A value per error axis: position (N, E, D) and attitude in the paper's axes (φ, θ, ψ).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axes {
    /// North.
    #[serde(deserialize_with = "nan_if_null")]
    pub n: f64,
    /// East.
    #[serde(deserialize_with = "nan_if_null")]
    pub e: f64,
    /// Down.
    #[serde(deserialize_with = "nan_if_null")]
    pub d: f64,
    /// φ, about the duct axis.
    #[serde(deserialize_with = "nan_if_null")]
    pub phi: f64,
    /// θ.
    #[serde(deserialize_with = "nan_if_null")]
    pub theta: f64,
    /// ψ.
    #[serde(deserialize_with = "nan_if_null")]
    pub psi: f64,
}

impl Axes {
    /// The axes' names in the order of [`Axes::to_array`].
    pub const NAMES: [&'static str; 6] = ["n", "e", "d", "phi", "theta", "psi"];

    /// From (N, E, D, φ, θ, ψ).
    pub fn from_array(a: [f64; 6]) -> Self {
        Self { n: a[0], e: a[1], d: a[2], phi: a[3], theta: a[4], psi: a[5] }
    }

    /// (N, E, D, φ, θ, ψ).
    pub fn to_array(&self) -> [f64; 6] {
        [self.n, self.e, self.d, self.phi, self.theta, self.psi]
    }

    /// The position axes' sum, N + E + D.
    pub fn position_sum(&self) -> f64 {
        self.n + self.e + self.d
    }
}

/// [m/s] below this reference speed a cycle counts as `hold` in [`ErrorByMotion`].
pub const HOLD_SPEED_M_S: f64 = 0.05;

/// The position error split by the reference's motion at each cycle (its velocity by central
/// differences of its positions): `hold` (speed below [`HOLD_SPEED_M_S`]), `vertical` (climbing or
/// descending at least as fast as it moves horizontally), `horizontal` (the rest).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ErrorByMotion {
    /// The reference at rest.
    pub hold: MotionError,
    /// Climbs and descents.
    pub vertical: MotionError,
    /// Horizontal motion (with or without a vertical component smaller than it).
    pub horizontal: MotionError,
}

/// One class of [`ErrorByMotion`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionError {
    /// [-] fraction of the flight's cycles in this class (0 when nothing was flown).
    pub time_fraction: f64,
    /// [m²] position MSE (N + E + D) over these cycles (`None` when there are none).
    #[serde(deserialize_with = "required")]
    pub position_mse_m2: Option<f64>,
    /// [-] these cycles' share of the flight's summed squared position error (`None` when it is 0).
    #[serde(deserialize_with = "required")]
    pub error_fraction: Option<f64>,
}

/// The class of a reference velocity (NED, m/s) in [`ErrorByMotion`]: 0 hold, 1 vertical, 2 horizontal.
fn motion_class(v: [f64; 3]) -> usize {
    let h = v[0].hypot(v[1]);
    let z = v[2].abs();
    if h.max(z) < HOLD_SPEED_M_S {
        0
    } else if z >= h {
        1
    } else {
        2
    }
}

impl ErrorByMotion {
    /// From each cycle's time [s], reference position and position error (NED, m), in time order.
    pub fn of(t_s: &[f64], ref_ned_m: &[[f64; 3]], err_ned_m: &[[f64; 3]]) -> Self {
        let n = t_s.len().min(ref_ned_m.len()).min(err_ned_m.len());
        let mut count = [0usize; 3];
        let mut sq = [0.0f64; 3];
        for (i, err) in err_ned_m.iter().take(n).enumerate() {
            let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
            let dt = t_s[b] - t_s[a];
            let v = if dt > 0.0 { [0, 1, 2].map(|k| (ref_ned_m[b][k] - ref_ned_m[a][k]) / dt) } else { [0.0; 3] };
            let c = motion_class(v);
            count[c] += 1;
            sq[c] += err.iter().map(|e| e * e).sum::<f64>();
        }
        let total: f64 = sq.iter().sum();
        let class = |c: usize| MotionError {
            time_fraction: if n > 0 { count[c] as f64 / n as f64 } else { 0.0 },
            position_mse_m2: (count[c] > 0).then(|| sq[c] / count[c] as f64),
            error_fraction: (total > 0.0).then(|| sq[c] / total),
        };
        Self { hold: class(0), vertical: class(1), horizontal: class(2) }
    }

    /// (name, class) in the order hold, vertical, horizontal.
    pub fn classes(&self) -> [(&'static str, &MotionError); 3] {
        [("hold", &self.hold), ("vertical", &self.vertical), ("horizontal", &self.horizontal)]
    }
}

/// Compute time of both loops.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Solvers {
    /// The attitude loop.
    pub inner: SolverStats,
    /// The position loop.
    pub outer: SolverStats,
}

/// Percentiles of one loop's compute time, with its iterations and failures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SolverStats {
    /// Samples.
    pub count: u64,
    /// [µs] median compute time.
    #[serde(deserialize_with = "nan_if_null")]
    pub p50_us: f64,
    /// [µs] 99th percentile.
    #[serde(deserialize_with = "nan_if_null")]
    pub p99_us: f64,
    /// [µs] 99.9th percentile.
    #[serde(deserialize_with = "nan_if_null")]
    pub p999_us: f64,
    /// [µs] worst.
    #[serde(deserialize_with = "nan_if_null")]
    pub max_us: f64,
    /// Median interior-point iterations (0 for LQTI, and for an MPC tick answered by its unconstrained optimum).
    pub iterations_p50: u64,
    /// QP solves that failed (fallback used).
    pub failures: u64,
}

impl SolverStats {
    /// The statistics of compute times `h` [ns] and iterations `iters`.
    pub fn of(h: &hdrhistogram::Histogram<u64>, iters: &hdrhistogram::Histogram<u64>, failures: u64) -> Self {
        let p = Percentiles::of(h);
        Self {
            count: p.count,
            p50_us: p.p50_us,
            p99_us: p.p99_us,
            p999_us: p.p999_us,
            max_us: p.max_us,
            iterations_p50: iters.value_at_quantile(0.5),
            failures,
        }
    }

    /// The compute-time percentiles alone.
    pub fn time(&self) -> Percentiles {
        Percentiles {
            count: self.count,
            p50_us: self.p50_us,
            p99_us: self.p99_us,
            p999_us: self.p999_us,
            max_us: self.max_us,
        }
    }
}

/// One parameter factor of the true vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Factor {
    /// The parameter's key.
    pub parameter: String,
    /// [-] its factor, 1 + ε.
    #[serde(deserialize_with = "nan_if_null")]
    pub factor: f64,
}

/// The gain schedule of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleSummary {
    /// [m/s] the scheduling speeds of the level operating points (the vertical points on the hover
    /// point, `dfuav::schedule::VERTICAL_SPEEDS_M_S`, are at 0 and not listed).
    pub operating_points_m_s: Vec<f64>,
    /// Switches of operating point during the flight.
    pub switches: u64,
}

/// Why a flight failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureReason {
    /// The state became invalid, or the vehicle left its reference by more than 200 m.
    Diverged,
    /// `outcome.max_position_error_m` exceeded.
    PositionError,
    /// `outcome.max_attitude_error_deg` exceeded.
    AttitudeError,
    /// Ground contact before the landing phase.
    Crash,
    /// Touchdown faster than `outcome.max_touchdown_speed_m_s`.
    HardTouchdown,
    /// At rest on the ground tilted beyond `outcome.max_ground_tilt_deg`.
    TipOver,
    /// An actuator on a bound too long (`outcome.max_saturated_fraction`).
    ActuatorSaturated,
    /// An actuator reversing between its bounds (`outcome.max_bound_reversals`).
    ActuatorLimitCycle,
    /// Too many failed QP solves (`outcome.max_solver_failures`).
    SolverFailures,
    /// The commands broke their box or rate bounds (`outcome.max_constraint_violation`).
    ConstraintViolated,
}

impl FailureReason {
    /// The name in `summary.json`, the campaign's records and the reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::Diverged => "diverged",
            Self::PositionError => "position_error",
            Self::AttitudeError => "attitude_error",
            Self::Crash => "crash",
            Self::HardTouchdown => "hard_touchdown",
            Self::TipOver => "tip_over",
            Self::ActuatorSaturated => "actuator_saturated",
            Self::ActuatorLimitCycle => "actuator_limit_cycle",
            Self::SolverFailures => "solver_failures",
            Self::ConstraintViolated => "constraint_violated",
        }
    }
}

/// One failed criterion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Failure {
    /// Which criterion.
    pub reason: FailureReason,
    /// [s] when it first failed (NaN: unknown).
    #[serde(deserialize_with = "nan_if_null")]
    pub at_s: f64,
    /// What happened, with the key of the criterion.
    pub detail: String,
}

/// The first ground contact after take-off.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TouchdownSummary {
    /// [s] when.
    #[serde(deserialize_with = "nan_if_null")]
    pub at_s: f64,
    /// [m/s] vertical speed, down positive.
    #[serde(deserialize_with = "nan_if_null")]
    pub vertical_speed_m_s: f64,
    /// [deg] the duct axis from vertical.
    #[serde(deserialize_with = "nan_if_null")]
    pub tilt_deg: f64,
}

/// A value per actuator, in the order of the command vector.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerActuator<T> {
    /// Throttle.
    pub throttle: T,
    /// Aileron vanes.
    pub aileron: T,
    /// Elevator vanes.
    pub elevator: T,
    /// Rudder vanes.
    pub rudder: T,
}

impl<T: Copy> PerActuator<T> {
    /// From (throttle, aileron, elevator, rudder).
    pub fn from_array(a: [T; 4]) -> Self {
        Self { throttle: a[0], aileron: a[1], elevator: a[2], rudder: a[3] }
    }

    /// (throttle, aileron, elevator, rudder).
    pub fn to_array(&self) -> [T; 4] {
        [self.throttle, self.aileron, self.elevator, self.rudder]
    }
}

/// `summary.json`'s `outcome`: the verdict, the failures and the quantities the criteria use.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutcomeSummary {
    /// Every criterion passed.
    pub passed: bool,
    /// The failed criteria, in time order.
    pub failures: Vec<Failure>,
    /// [m] largest distance from the reference.
    #[serde(deserialize_with = "nan_if_null")]
    pub max_position_error_m: f64,
    /// [s] when.
    #[serde(deserialize_with = "nan_if_null")]
    pub max_position_error_at_s: f64,
    /// [deg] largest attitude error while armed.
    #[serde(deserialize_with = "nan_if_null")]
    pub max_attitude_error_deg: f64,
    /// [s] when.
    #[serde(deserialize_with = "nan_if_null")]
    pub max_attitude_error_at_s: f64,
    /// The touchdown (`None`: none).
    #[serde(deserialize_with = "required")]
    pub touchdown: Option<TouchdownSummary>,
    /// [deg] largest tilt on the ground.
    #[serde(deserialize_with = "nan_if_null")]
    pub max_ground_tilt_deg: f64,
    /// [s] time each actuator spent on a box bound while armed.
    pub time_on_bounds_s: PerActuator<f64>,
    /// [-] the largest fraction of a window each actuator spent on a bound.
    pub worst_window_fraction_on_bounds: PerActuator<f64>,
    /// The most reversals between its bounds of each actuator in a window.
    pub worst_window_bound_reversals: PerActuator<u32>,
    /// Failed QP solves (both loops).
    pub solver_failures: u64,
    /// The criteria (`[outcome]` of the run file; every key required here, unlike in a run file).
    #[serde(deserialize_with = "every_key")]
    pub criteria: OutcomeConfig,
}

/// A fault of the plan and how the stack took it (summary.json `faults`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultRecord {
    /// kill, stop, drop, corrupt, delay, stall, mismatch.
    pub kind: String,
    /// The process it hit.
    pub target: String,
    /// [s] flight time it started.
    pub at_s: f64,
    /// [ms] wall clock from its start to its detection (`None`: not detected).
    #[serde(deserialize_with = "required")]
    pub detected_after_ms: Option<f64>,
    /// [ms] wall clock from its start until the stack flew its own loops again, in time (`None`:
    /// never within the flight).
    #[serde(deserialize_with = "required")]
    pub recovered_after_ms: Option<f64>,
    /// What detected it.
    #[serde(deserialize_with = "required")]
    pub detected_by: Option<String>,
}

/// summary.json `recovery`: what the recovery ladder did over a realtime stack run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecoverySummary {
    /// Times the fallback took over.
    pub fallback_engagements: u64,
    /// Cycles the fallback flew.
    pub fallback_cycles: u64,
    /// Processes restarted.
    pub restarts: u64,
    /// Cycles whose command came late.
    pub late_cycles: u64,
    /// Cycles lost (no ground truth recorded).
    pub lost_cycles: u64,
    /// Commands that missed their deadline.
    pub deadline_misses: u64,
}

impl Summary {
    /// Reads `path`; a key that is missing, renamed or of the wrong type is an error naming the
    /// file and the key.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_json(&text).with_context(|| format!("{} is not a summary.json of format {FORMAT}", path.display()))
    }

    /// Parses the text of a `summary.json`.
    pub fn from_json(text: &str) -> Result<Self> {
        let s: Self = serde_json::from_str(text)?;
        if s.format != FORMAT {
            bail!("`format` = {:?}: this build reads {FORMAT:?}", s.format);
        }
        Ok(s)
    }

    /// The text of `summary.json`.
    pub fn to_json(&self) -> Result<String> {
        Ok(serde_json::to_string_pretty(self)? + "\n")
    }

    /// [m²] position MSE, N + E + D.
    pub fn position_mse(&self) -> f64 {
        self.mse.position_sum()
    }

    /// Input total variation summed over the four inputs (a smoothness score per run).
    pub fn total_variation(&self) -> f64 {
        self.input_total_variation.iter().sum()
    }

    /// The verdict as one line: `passed`, or the reasons with their times.
    pub fn verdict(&self) -> String {
        if self.outcome.passed {
            return "passed".to_owned();
        }
        let reasons: Vec<String> =
            self.outcome.failures.iter().map(|f| format!("{} at {:.2} s", f.reason.name(), shown(f.at_s))).collect();
        format!("FAILED: {}", reasons.join(", "))
    }

    /// Adds the `constraint_violated` failure when the commands broke their bounds by more than
    /// `cfg` allows (the violation is measured over the whole log, after the flight).
    pub fn check_constraints(&mut self, cfg: &OutcomeConfig) {
        let v = self.max_constraint_violation;
        if v <= cfg.max_constraint_violation {
            return;
        }
        self.outcome.passed = false;
        let detail = format!(
            "the commands broke their box or rate bounds by {v:.3e} > {:.1e} (`outcome.max_constraint_violation`)",
            cfg.max_constraint_violation
        );
        self.outcome.failures.push(Failure {
            reason: FailureReason::ConstraintViolated,
            at_s: self.max_constraint_violation_at_s.unwrap_or(f64::NAN),
            detail,
        });
    }
}

/// A number as a report shows it: a value JSON cannot hold (±∞) is shown as NaN, as it reads back.
pub fn shown(x: f64) -> f64 {
    if x.is_finite() { x } else { f64::NAN }
}

/// A number as `serde_json` writes it (`2.0`, `0.25`, `null`), for reports that quote the file.
pub fn json_number(x: f64) -> String {
    serde_json::to_string(&x).unwrap_or_else(|_| "null".to_owned())
}

/// An `Option` field that must be present (`null` is `None`; a missing key is an error).
fn required<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<T, D::Error> {
    T::deserialize(d)
}

/// A section whose own type defaults its absent keys (a run file's), read with every key of its
/// default required: a summary states the criteria it was judged by, all of them.
fn every_key<'de, D: Deserializer<'de>, T: Serialize + serde::de::DeserializeOwned + Default>(
    d: D,
) -> Result<T, D::Error> {
    use serde::de::Error as _;
    let given = serde_json::Map::<String, serde_json::Value>::deserialize(d)?;
    if let Ok(serde_json::Value::Object(all)) = serde_json::to_value(T::default())
        && let Some(k) = all.keys().find(|k| !given.contains_key(*k))
    {
        return Err(D::Error::custom(format_args!("missing field `{k}`")));
    }
    serde_json::from_value(serde_json::Value::Object(given)).map_err(D::Error::custom)
}

/// A number, `null` read as NaN (what a non-finite number was written as).
fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Four numbers, `null` entries read as NaN.
fn nan_if_null_array<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 4], D::Error> {
    let v = <[Option<f64>; 4]>::deserialize(d)?;
    Ok(v.map(|x| x.unwrap_or(f64::NAN)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_error_is_split_by_what_the_reference_does() {
        // 1 s at rest, 1 s climbing at 1 m/s, 1 s flying north at 2 m/s while climbing at 1 m/s;
        // position errors 0.1, 0.3, 0.2 m in each (on N, D and E).
        let ts = 0.01;
        let (mut t, mut r, mut e) = (Vec::new(), Vec::new(), Vec::new());
        let mut p = [0.0, 0.0, -5.0];
        for i in 0..300 {
            let (v, err) = match i / 100 {
                0 => ([0.0, 0.0, 0.0], [0.1, 0.0, 0.0]),
                1 => ([0.0, 0.0, -1.0], [0.0, 0.0, 0.3]),
                _ => ([2.0, 0.0, -1.0], [0.0, 0.2, 0.0]),
            };
            t.push(i as f64 * ts);
            r.push(p);
            e.push(err);
            for k in 0..3 {
                p[k] += v[k] * ts;
            }
        }
        let m = ErrorByMotion::of(&t, &r, &e);
        // The two cycles at each change of motion see the mean of both sides' velocities.
        let expected = [(&m.hold, 0.01), (&m.vertical, 0.09), (&m.horizontal, 0.04)];
        for (c, mse) in expected {
            assert!((c.time_fraction - 1.0 / 3.0).abs() < 0.011, "{c:?}");
            assert!((c.position_mse_m2.unwrap() - mse).abs() < 0.003, "{c:?}");
        }
        let shares: f64 = m.classes().iter().map(|(_, c)| c.error_fraction.unwrap()).sum();
        assert!((shares - 1.0).abs() < 1e-12);
        assert!((m.vertical.error_fraction.unwrap() - 0.09 / 0.14).abs() < 0.02, "{:?}", m.vertical);
        // Nothing flown: empty classes, not a panic, and equal to itself (lockstep compares summaries).
        let none = ErrorByMotion::of(&[], &[], &[]);
        assert!(none.hold.time_fraction == 0.0 && none.vertical.position_mse_m2.is_none());
        assert_eq!(none, none);
        // Written and read back by the same type.
        for x in [m, none] {
            let back: ErrorByMotion = serde_json::from_str(&serde_json::to_string(&x).unwrap()).unwrap();
            assert_eq!(back, x);
        }
    }
}
