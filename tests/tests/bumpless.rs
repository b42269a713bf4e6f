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
    // Every outage was flown by the fallback and handed back.
    let engaged = events.lines().filter(|l| l.contains("LQR hold engaged")).count();
    let released = events.lines().filter(|l| l.contains(",release,")).count();
    assert!(engaged >= 6, "{name}: {engaged} engagements for 6 outages: {events}");
    assert!(released >= 6, "{name}: {released} hand-backs: {events}");
    for target in ["estimator", "mpc-outer", "mpc-inner"] {
        let ups = events.lines().filter(|l| l.contains(",up,") && l.contains(target)).count();
        assert!(ups >= 2, "{name}: {target} restarted after its stop and its kill: {events}");
    }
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
