//! The detection and recovery policy of the realtime stack (`[recovery]`).

use anyhow::Result;
use serde::{Deserialize, Serialize};

/// The recovery policy (`[recovery]` in a run file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecoveryConfig {
    /// Consecutive deadline misses that switch to the fallback...
    pub fallback_after_misses: u32,
    /// [ms] ...once the streak has also lasted this long in wall time: the fallback is for an
    /// outage, not for jitter (at a fast realtime rate a few misses in a row are a fraction of a
    /// millisecond, and switching controllers on them does more harm than the hold).
    pub fallback_min_outage_ms: f64,
    /// Consecutive cycles with the attitude loop's command in time before the fallback lets go.
    pub release_after_cycles: u32,
    /// Restarts allowed per process; past them the fallback flies the rest of the flight.
    pub max_restarts: u32,
    /// [ms] wait before the first restart of a process (doubled for each further one).
    pub backoff_ms: u64,
    /// [ms] a plant silent this long, or a stage sitting this long on a valid input without
    /// answering, is taken as failed and restarted.
    pub heartbeat_ms: u64,
    /// [-] a cycle whose command reaches the plant later than this fraction of the period after
    /// the measurement counts as late (detects delay and stall faults that do not miss).
    pub late_fraction: f64,
    /// [ms] a restarted process that has not announced itself this long after its start is
    /// taken as failed: killed and restarted again (counted against `max_restarts`).
    pub start_timeout_ms: u64,
}

impl Default for RecoveryConfig {
    fn default() -> Self {
        Self {
            fallback_after_misses: 3,
            fallback_min_outage_ms: 15.0,
            release_after_cycles: 20,
            max_restarts: 3,
            backoff_ms: 20,
            heartbeat_ms: 100,
            late_fraction: 0.25,
            start_timeout_ms: 10_000,
        }
    }
}

impl RecoveryConfig {
    /// Refuses a policy that cannot work, naming `recovery.<key>`, its value and the fix.
    pub fn validate(&self) -> Result<()> {
        node::keys::all_or_none(self.problems())
    }

    /// Every key out of range, each named with its value and the fix.
    pub fn problems(&self) -> Vec<String> {
        let mut errs = Vec::new();
        for (k, v, lo, hi) in [
            ("fallback_after_misses", u64::from(self.fallback_after_misses), 1, 1000),
            ("release_after_cycles", u64::from(self.release_after_cycles), 1, 100_000),
            ("max_restarts", u64::from(self.max_restarts), 0, 100),
            ("backoff_ms", self.backoff_ms, 0, 60_000),
            ("heartbeat_ms", self.heartbeat_ms, 10, 60_000),
            ("start_timeout_ms", self.start_timeout_ms, 100, 600_000),
        ] {
            if !(lo..=hi).contains(&v) {
                errs.push(format!("`recovery.{k}` = {v} is invalid: use {lo} to {hi}"));
            }
        }
        if !(self.fallback_min_outage_ms.is_finite() && (0.0..=60_000.0).contains(&self.fallback_min_outage_ms)) {
            errs.push(format!(
                "`recovery.fallback_min_outage_ms` = {} is invalid: use 0 to 60000 ms",
                self.fallback_min_outage_ms
            ));
        }
        if !(self.late_fraction.is_finite() && self.late_fraction > 0.0 && self.late_fraction <= 1.0) {
            errs.push(format!(
                "`recovery.late_fraction` = {} is invalid: use a fraction of the period in (0, 1]",
                self.late_fraction
            ));
        }
        errs
    }
}
