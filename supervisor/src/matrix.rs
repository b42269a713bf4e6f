//! `dfuav-stack faults`: the fault matrix {kill, stop 200 ms, drop 10 %, corrupt, delay spike
//! 5 ms} × {plant, estimator, mpc-outer, mpc-inner}, each case one realtime stack flight with one
//! fault (flown `jobs` at a time); a table of detection and recovery times, tracking error, rejects
//! and the verdict.

use std::path::PathBuf;

use anyhow::{Context, Result};
use serde::Serialize;

use crate::recovery::FaultRecord;
use crate::stack::{StackOptions, TopicReport};
use node::faults::{Fault, FaultKind};
use node::role::Role;
use runfile::SimConfig;

/// [m] the hover position error a case must stay within.
pub const MAX_POSITION_ERROR_M: f64 = 2.0;

/// Options of a matrix run.
#[derive(Debug, Clone)]
pub struct MatrixOptions {
    /// The flight of every case (its fault plan is replaced).
    pub cfg: SimConfig,
    /// Cycles of each flight.
    pub cycles: u64,
    /// [s] flight time the fault starts.
    pub at_s: f64,
    /// [Hz] realtime rate.
    pub rate_hz: f64,
    /// Output directory (one run directory per case).
    pub out: PathBuf,
    /// This executable (the roles).
    pub exe: PathBuf,
    /// Ask for SCHED_FIFO.
    pub fifo: bool,
    /// Cases flown at a time (1: one after the other, each stack alone on the machine).
    pub jobs: usize,
}

/// One case's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct Case {
    /// The fault, as on the command line.
    pub fault: String,
    /// How the stack took it.
    pub record: FaultRecord,
    /// [m] the largest distance from the reference over the flight.
    pub max_position_error_m: f64,
    /// Cycles whose applied command had a non-finite or out-of-limit value (must be 0).
    pub bad_commands_applied: u64,
    /// The largest violation of the loops' box and rate bounds by the applied commands over the
    /// flight (summary.json's `max_constraint_violation`; above `outcome.max_constraint_violation`
    /// the case fails): the recovery must be bumpless.
    pub max_constraint_violation: f64,
    /// Messages refused by the supervisor's validators (non-finite or out of range), every topic.
    pub rejects: u64,
    /// Sequence gaps seen by the supervisor, every topic.
    pub gaps: u64,
    /// Deadline misses.
    pub deadline_misses: u64,
    /// Cycles flown by the fallback.
    pub fallback_cycles: u64,
    /// Processes restarted.
    pub restarts: u64,
    /// The case meets every criterion.
    pub pass: bool,
    /// Why not, when it does not.
    pub why: Vec<String>,
    /// Its run directory.
    pub dir: PathBuf,
}

/// The cases of the matrix, fault at `at_s`.
pub fn cases(at_s: f64) -> Vec<Fault> {
    let mut v = Vec::new();
    for (kind, duration, probability) in [
        (FaultKind::Kill, 0.0, 1.0),
        (FaultKind::Stop, 0.2, 1.0),
        (FaultKind::Drop, 1.0, 0.1),
        (FaultKind::Corrupt, 0.3, 1.0),
        (FaultKind::Delay, 0.005, 1.0),
    ] {
        for target in Role::ALL {
            v.push(Fault { kind, target, at: at_s, duration, probability });
        }
    }
    v
}

/// The command-line form of `f`.
pub fn spec(f: &Fault) -> String {
    let mut s = format!("{}:{}@{}s", f.kind.name(), f.target.name(), f.at);
    if f.duration > 0.0 {
        s += &format!("+{}ms", (f.duration * 1e3).round());
    }
    if f.probability < 1.0 {
        s += &format!(",p={}", f.probability);
    }
    s
}

/// Flies one case.
pub fn run_case(o: &MatrixOptions, f: &Fault, n: usize) -> Result<Case> {
    let mut cfg = o.cfg.clone();
    cfg.fault = vec![f.clone()];
    let dir = o.out.join(format!("{}-{}", f.kind.name(), f.target.name()));
    let opts = StackOptions {
        cfg,
        out: dir.clone(),
        run_id: format!("fm{}n{n}", std::process::id()),
        exe: o.exe.clone(),
        pin: node::pin::PinPlan::default(),
        realtime_hz: Some(o.rate_hz),
        max_cycles: Some(o.cycles),
        fifo: o.fifo,
        record: true,
        witness: true,
    };
    let (result, report) = crate::stack::run(&opts).with_context(|| format!("the case {}", spec(f)))?;
    let record: FaultRecord = result
        .summary
        .faults
        .as_ref()
        .and_then(|f| f.first())
        .cloned()
        .context("the summary of a realtime run holds no fault record")?;
    let v = dfuav::Vehicle::new(o.cfg.vehicle.clone())?;
    let lim = v.params().actuators.vane_limit_deg.to_radians() + 1e-9;
    let bad = result
        .rows
        .iter()
        .filter(|r| {
            let u = r.cmd.to_vector();
            !u.iter().all(|x| x.is_finite()) || !(0.0..=1.0).contains(&u[0]) || u.iter().skip(1).any(|x| x.abs() > lim)
        })
        .count() as u64;
    let max_err = result.rows.iter().map(|r| (r.pos_ned_m - r.ref_ned_m).norm()).fold(0.0, f64::max);
    let sum = |key: fn(&TopicReport) -> u64| -> u64 { report.topics.values().map(key).sum() };
    let recovery = result.summary.recovery.context("the summary of a realtime run holds no recovery counters")?;
    let mut why = Vec::new();
    if bad > 0 {
        why.push(format!("{bad} bad commands applied"));
    }
    let violation = result.summary.max_constraint_violation;
    if violation.is_nan() || violation > o.cfg.outcome.max_constraint_violation {
        why.push(format!(
            "box or rate bound broken by {violation:.3e} (> {:.1e}) at {} s",
            o.cfg.outcome.max_constraint_violation,
            flight::summary::json_number(result.summary.max_constraint_violation_at_s.unwrap_or(f64::NAN))
        ));
    }
    if max_err >= MAX_POSITION_ERROR_M {
        why.push(format!("position error {max_err:.2} m ≥ {MAX_POSITION_ERROR_M} m"));
    }
    if record.detected_after_ms.is_none() {
        why.push("not detected".into());
    }
    if record.recovered_after_ms.is_none() {
        why.push("not recovered".into());
    }
    let events = std::fs::read_to_string(dir.join("events.csv")).unwrap_or_default();
    if f.kind == FaultKind::Kill && !events.lines().any(|l| l.contains(",up,") && l.contains(f.target.name())) {
        why.push(format!("{} not back", f.target.name()));
    }
    Ok(Case {
        fault: spec(f),
        record,
        max_position_error_m: max_err,
        bad_commands_applied: bad,
        max_constraint_violation: violation,
        rejects: sum(|t| t.not_finite) + sum(|t| t.out_of_range),
        gaps: sum(|t| t.gaps),
        deadline_misses: recovery.deadline_misses,
        fallback_cycles: recovery.fallback_cycles,
        restarts: recovery.restarts,
        pass: why.is_empty(),
        why,
        dir,
    })
}

/// Flies every case, `o.jobs` at a time (taken in case order); writes faults.json and faults.md
/// into `o.out`. `progress(done, total, next)` is told as each case starts (the command line's
/// progress bar). A case that cannot be flown stops the taking of new ones, and the first such
/// case in case order is the error.
pub fn run(o: &MatrixOptions, progress: &(dyn Fn(usize, usize, &str) + Sync)) -> Result<(String, Vec<Case>)> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::sync::{Mutex, PoisonError};
    anyhow::ensure!(o.jobs >= 1, "jobs = {} is invalid: fly at least 1 case at a time", o.jobs);
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let all = cases(o.at_s);
    let (next, done, failed) = (AtomicUsize::new(0), AtomicUsize::new(0), AtomicBool::new(false));
    let slots: Vec<Mutex<Option<Result<Case>>>> = all.iter().map(|_| Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..o.jobs.min(all.len()) {
            s.spawn(|| {
                while !failed.load(Ordering::Relaxed) {
                    let n = next.fetch_add(1, Ordering::Relaxed);
                    let Some(f) = all.get(n) else { break };
                    progress(done.load(Ordering::Relaxed), all.len(), &spec(f));
                    let case = run_case(o, f, n);
                    failed.fetch_or(case.is_err(), Ordering::Relaxed);
                    *slots[n].lock().unwrap_or_else(PoisonError::into_inner) = Some(case);
                    done.fetch_add(1, Ordering::Relaxed);
                }
            });
        }
    });
    let mut out = Vec::with_capacity(all.len());
    for (slot, f) in slots.into_iter().zip(&all) {
        let case = slot.into_inner().unwrap_or_else(PoisonError::into_inner);
        out.push(case.with_context(|| format!("the case {} was not flown", spec(f)))??);
    }
    let ms = |v: Option<f64>| v.map_or("—".to_owned(), |v| format!("{v:.1}"));
    let mut md = String::from(
        "| fault | detected after [ms] | by | recovered after [ms] | max error [m] | rejects | gaps | misses | fallback cycles | restarts | bad cmds | max constraint violation | verdict |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for c in &out {
        md += &format!(
            "| {} | {} | {} | {} | {:.2} | {} | {} | {} | {} | {} | {} | {:.1e} | {} |\n",
            c.fault,
            ms(c.record.detected_after_ms),
            c.record.detected_by.as_deref().unwrap_or("—"),
            ms(c.record.recovered_after_ms),
            c.max_position_error_m,
            c.rejects,
            c.gaps,
            c.deadline_misses,
            c.fallback_cycles,
            c.restarts,
            c.bad_commands_applied,
            c.max_constraint_violation,
            if c.pass { "pass".to_owned() } else { format!("FAIL: {}", c.why.join("; ")) },
        );
    }
    let passed = out.iter().filter(|c| c.pass).count();
    md += &format!(
        "\n{passed} of {} cases pass ({} cycles at {} Hz each, fault at {} s, {} case(s) at a time; error < {MAX_POSITION_ERROR_M} m, no bad command applied, no box or rate bound broken, detected, recovered, a killed process back).\n",
        out.len(),
        o.cycles,
        o.rate_hz,
        o.at_s,
        o.jobs
    );
    std::fs::write(o.out.join("faults.md"), &md)?;
    std::fs::write(o.out.join("faults.json"), serde_json::to_string_pretty(&out)? + "\n")?;
    Ok((md, out))
}
