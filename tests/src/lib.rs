//! Helpers of the end-to-end tests: fly a configuration through `sim` and through the stack, and
//! compare what they wrote.

use std::path::{Path, PathBuf};

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use flight::sim::SimResult;
use runfile::{Disturbance, SimConfig};
use supervisor::stack::{StackOptions, StackReport};

/// A run configuration with the default vehicle and tuning.
pub fn config(scenario: Scenario, controller: ControllerKind, disturbance: Disturbance, seed: u64) -> SimConfig {
    SimConfig::new(scenario, controller, disturbance, seed)
}

/// A fresh directory `name` under `base` (a test's `CARGO_TARGET_TMPDIR`).
pub fn scratch_in(base: &Path, name: &str) -> PathBuf {
    let d = base.join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch directory");
    d
}

/// Flies `cfg` through the multi-process stack in lockstep (this test process is the supervisor;
/// `exe` the role binary) into `out`.
pub fn fly_stack(cfg: &SimConfig, exe: &Path, run_id: &str, out: &Path) -> (SimResult, StackReport) {
    fly_stack_at(cfg, exe, run_id, out, None)
}

/// As [`fly_stack`], under the realtime schedule at `realtime_hz` when given.
pub fn fly_stack_at(
    cfg: &SimConfig,
    exe: &Path,
    run_id: &str,
    out: &Path,
    realtime_hz: Option<f64>,
) -> (SimResult, StackReport) {
    let opts = StackOptions {
        cfg: cfg.clone(),
        out: out.to_owned(),
        run_id: run_id.to_owned(),
        exe: exe.to_owned(),
        pin: node::pin::PinPlan::default(),
        realtime_hz,
        max_cycles: None,
        fifo: true,
        record: true,
        witness: true,
    };
    supervisor::stack::run(&opts).unwrap_or_else(|e| panic!("stack {run_id}: {e:#}"))
}

/// The summary without its wall-clock figures (compute-time percentiles), which no two runs share.
pub fn deterministic_summary(s: &flight::summary::Summary) -> flight::summary::Summary {
    let mut s = s.clone();
    for o in [&mut s.solver.inner, &mut s.solver.outer] {
        (o.p50_us, o.p99_us, o.p999_us, o.max_us) = (0.0, 0.0, 0.0, 0.0);
    }
    s
}

/// The scenarios the equivalence tests fly: a hover manoeuvre, a transition across the operating
/// points, and cruise.
pub const EQUIVALENCE_SCENARIOS: [Scenario; 3] = [Scenario::Arbitrary, Scenario::Htol, Scenario::Slf];
