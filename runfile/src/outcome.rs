//! What counts as a failed flight (`[outcome]`): the bounds `flight::outcome` judges a flight by.

use anyhow::Result;
use serde::{Deserialize, Serialize};

/// The outcome criteria of a run (`[outcome]`): every bound a flight must keep to pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutcomeConfig {
    /// [m] largest distance from the reference position, at any time of the flight.
    pub max_position_error_m: f64,
    /// [deg] largest attitude error against the commanded attitude (rotation angle), while armed.
    pub max_attitude_error_deg: f64,
    /// [m] reference altitude above which a ground contact after take-off is a crash; the
    /// vehicle counts as having taken off once above it.
    pub crash_reference_altitude_m: f64,
    /// [m/s] largest vertical speed at touchdown (the first ground contact after take-off).
    pub max_touchdown_speed_m_s: f64,
    /// [deg] largest angle of the duct axis from vertical at rest on the ground (tip-over).
    pub max_ground_tilt_deg: f64,
    /// [s] sliding window of the actuator checks.
    pub actuator_window_s: f64,
    /// [-] largest fraction of the window an actuator may sit on one of its box bounds.
    pub max_saturated_fraction: f64,
    /// Largest number of reversals of one actuator between its two bounds within the window.
    pub max_bound_reversals: u32,
    /// Largest number of failed QP solves (attitude and position loops together).
    pub max_solver_failures: u64,
    /// [-] largest violation of the commands' box and rate bounds (rad, rad per cycle or throttle
    /// fraction: summary.json's `max_constraint_violation`); above it the flight fails
    /// `constraint_violated`. The default allows rounding only.
    pub max_constraint_violation: f64,
}

impl Default for OutcomeConfig {
    fn default() -> Self {
        Self {
            max_position_error_m: 5.0,
            max_attitude_error_deg: 30.0,
            crash_reference_altitude_m: 1.0,
            max_touchdown_speed_m_s: 1.0,
            max_ground_tilt_deg: 20.0,
            actuator_window_s: 2.0,
            max_saturated_fraction: 0.8,
            max_bound_reversals: 2,
            max_solver_failures: 10,
            max_constraint_violation: 1e-9,
        }
    }
}

impl OutcomeConfig {
    /// Checks every key, naming each one out of range.
    pub fn validate(&self) -> Result<()> {
        node::keys::all_or_none(self.problems())
    }

    /// Every key out of range, each named with its value and the fix.
    pub fn problems(&self) -> Vec<String> {
        let mut errs = Vec::new();
        for (k, v, lo, hi) in [
            ("max_position_error_m", self.max_position_error_m, 0.0, 1e4),
            ("max_attitude_error_deg", self.max_attitude_error_deg, 0.0, 180.0),
            ("crash_reference_altitude_m", self.crash_reference_altitude_m, 0.0, 1e4),
            ("max_touchdown_speed_m_s", self.max_touchdown_speed_m_s, 0.0, 1e3),
            ("max_ground_tilt_deg", self.max_ground_tilt_deg, 0.0, 180.0),
            ("actuator_window_s", self.actuator_window_s, 0.0, 600.0),
            ("max_saturated_fraction", self.max_saturated_fraction, 0.0, 1.0),
            ("max_constraint_violation", self.max_constraint_violation, 0.0, 1e3),
        ] {
            // `lo < v && v <= hi` is false for NaN.
            if !(v > lo && v <= hi) {
                errs.push(format!("`outcome.{k}` = {v} is invalid: use a finite value in ({lo}, {hi}]"));
            }
        }
        if self.max_bound_reversals > 100_000 {
            errs.push(format!(
                "`outcome.max_bound_reversals` = {} is invalid: use 0 to 100000",
                self.max_bound_reversals
            ));
        }
        errs
    }
}
