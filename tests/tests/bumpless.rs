//! Bumpless recovery (issue 15, item 4): engaging the supervisor's fallback and handing back to
//! the loops keeps the applied commands within the loops' box and rate bounds, under SIGSTOP and
//! SIGKILL of each stage, with both laws.

use std::path::Path;

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use node::faults::{Fault, FaultKind};
use node::role::Role;
use runfile::Disturbance;
use stack_tests::{config, scratch_in};

const EXE: &str = env!("CARGO_BIN_EXE_dfuav-stack-it");

/// One hover flight with a SIGSTOP (200 ms) and a SIGKILL of each stage, 1.5 s apart.
fn fly(kind: ControllerKind, name: &str) {
    let dir = scratch_in(Path::new(env!("CARGO_TARGET_TMPDIR")), name);
    let mut cfg = config(Scenario::Hover, kind, Disturbance::Wind, 5);
    let mut at = 1.0;
    for target in [Role::Estimator, Role::MpcOuter, Role::MpcInner] {
        for (k, duration) in [(FaultKind::Stop, 0.2), (FaultKind::Kill, 0.0)] {
            cfg.fault.push(Fault { kind: k, target, at, duration, probability: 1.0 });
            at += 1.5;
        }
    }
    let cycles = ((at + 1.5) / cfg.cascade.inner.ts_s).round() as u64;
    let opts = supervisor::stack::StackOptions {
        cfg: cfg.clone(),
        out: dir.clone(),
        run_id: name.into(),
        exe: EXE.into(),
        pin: node::pin::PinPlan::default(),
        realtime_hz: Some(100.0),
        max_cycles: Some(cycles),
        fifo: true,
        record: true,
        witness: true,
    };
    let (result, _) = supervisor::stack::run(&opts).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    let events = std::fs::read_to_string(dir.join("events.csv")).unwrap();
    // The flight completes (a cycle whose truth the supervisor did not get is a gap in the log,
    // counted as lost, not a failure of the recovery).
    assert_eq!(result.rows.last().unwrap().cycle + 1, cycles, "{name}: the flight completes");
    let lost = result.summary.recovery.expect("a realtime run's recovery counters").lost_cycles;
    assert_eq!(result.rows.len() as u64 + lost, cycles, "{name}");
    // Every outage was flown by the fallback and handed back. Outages can overlap: a restart that
    // takes seconds on a stalled machine leaves the fallback engaged when the next fault comes (a
    // stage stopped then, with no input to answer, is not even seen as late), so each fault is
    // checked against the hold's state rather than counted against engagements.
    let records = result.summary.faults.as_deref().expect("a run with faults has fault records");
    assert_eq!(records.len(), 6, "{name}: {records:?}");
    assert!(records.iter().all(|r| r.recovered_after_ms.is_some()), "{name}: every outage recovered: {records:?}");
    let rows: Vec<Vec<&str>> = events.lines().skip(1).map(|l| l.splitn(5, ',').collect()).collect();
    let at = |r: &Vec<&str>| r[0].parse::<f64>().unwrap();
    let engages = |r: &Vec<&str>| r[2] == "fallback" && r[4].starts_with("\"LQR hold engaged");
    let engaged_in = |from: f64, to: f64| {
        let before = rows.iter().filter(|r| at(r) <= from);
        let state = before.fold(false, |e, r| (e || engages(r)) && r[2] != "release");
        state || rows.iter().any(|r| engages(r) && (from..=to).contains(&at(r)))
    };
    let faults: Vec<&Vec<&str>> =
        rows.iter().filter(|r| r[2] == "fault" && matches!(r[4], "\"SIGSTOP sent\"" | "\"SIGKILL sent\"")).collect();
    assert_eq!(faults.len(), 6, "{name}: {events}");
    for f in &faults {
        let kind = if f[4].contains("SIGSTOP") { "stop" } else { "kill" };
        let recovered = rows
            .iter()
            .find(|r| r[2] == "recovered" && r[3] == f[3] && r[4].contains(&format!("{kind} fault")) && at(r) >= at(f))
            .unwrap_or_else(|| panic!("{name}: {kind} of {} recovered: {events}", f[3]));
        assert!(engaged_in(at(f), at(recovered)), "{name}: {kind} of {} flown by the fallback: {events}", f[3]);
        if kind == "kill" {
            let up = rows.iter().any(|r| r[2] == "up" && r[3] == f[3] && at(r) > at(f));
            assert!(up, "{name}: {} restarted after its kill: {events}", f[3]);
        }
    }
    let last_fault = faults.iter().map(|f| at(f)).fold(0.0, f64::max);
    assert!(
        rows.iter().any(|r| r[2] == "release" && at(r) > last_fault),
        "{name}: handed back after the last outage: {events}"
    );
    let engaged = rows.iter().filter(|r| engages(r)).count();
    let released = rows.iter().filter(|r| r[2] == "release").count();
    // No step of the applied command beyond the loops' rates, no command outside their box.
    let v = dfuav::Vehicle::new(cfg.vehicle.clone()).unwrap();
    let vane_step = v.vane_rate_limit_rad_s * cfg.cascade.inner.ts_s;
    let throttle_step = cfg.cascade.outer.throttle_rate_max_per_s * cfg.cascade.outer.ts_s;
    let mut largest = [0.0f64; 4];
    for w in result.rows.windows(2).filter(|w| w[0].armed && w[1].armed) {
        let du = w[1].cmd.to_vector() - w[0].cmd.to_vector();
        for i in 0..4 {
            largest[i] = largest[i].max(du[i].abs());
        }
    }
    println!(
        "{name}: {engaged} engagements, {released} releases, {lost} cycles lost, largest one-cycle steps {largest:?}"
    );
    assert!(largest[0] <= throttle_step + 1e-9, "{name}: throttle step {} > {throttle_step}", largest[0]);
    for (i, s) in largest.iter().enumerate().skip(1) {
        assert!(*s <= vane_step + 1e-9, "{name}: vane {i} step {s} rad > {vane_step} rad");
    }
    let violation = result.summary.max_constraint_violation;
    assert!(
        violation <= 1e-9,
        "{name}: max_constraint_violation {violation} at {:?}",
        result.summary.max_constraint_violation_at_s
    );
    let failures = &result.summary.outcome.failures;
    assert!(
        failures.iter().all(|f| f.reason != flight::summary::FailureReason::ConstraintViolated),
        "{name}: {failures:?}"
    );
}

#[test]
fn the_mpc_cascade_is_handed_over_and_back_within_its_bounds_through_a_stop_and_a_kill_of_each_stage() {
    fly(ControllerKind::Mpc, "bumpless-mpc");
}

#[test]
fn the_lqti_cascade_is_handed_over_and_back_within_its_bounds_through_a_stop_and_a_kill_of_each_stage() {
    fly(ControllerKind::Lqti, "bumpless-lqti");
}
