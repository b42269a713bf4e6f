//! Fault injection end to end: the whole matrix {kill, stop 200 ms, drop 10 %, corrupt, delay
//! spike 5 ms} × {plant, estimator, mpc-outer, mpc-inner} through `dfuav-stack faults` (one
//! realtime stack flight per case, hover in wind), and the kinds outside the matrix.

use std::path::Path;

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use node::faults::{Fault, FaultKind};
use node::role::Role;
use runfile::Disturbance;
use stack_tests::{config, scratch_in};

const EXE: &str = env!("CARGO_BIN_EXE_dfuav-stack-it");

fn scratch(name: &str) -> std::path::PathBuf {
    scratch_in(Path::new(env!("CARGO_TARGET_TMPDIR")), name)
}

#[test]
fn every_fault_of_the_matrix_is_detected_and_recovered_with_no_bad_command_applied_and_the_hover_held() {
    let dir = scratch("fault-matrix");
    let out = std::process::Command::new(EXE)
        .args(["faults", "--cycles", "350", "--at", "1", "--jobs", "2", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let cases: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("faults.json"))
            .unwrap_or_else(|_| panic!("no faults.json: {text}\n{}", String::from_utf8_lossy(&out.stderr))),
    )
    .unwrap();
    let cases = cases.as_array().unwrap();
    assert_eq!(cases.len(), 20, "5 kinds × 4 targets");
    for c in cases {
        let name = c["fault"].as_str().unwrap();
        let r = &c["record"];
        assert_eq!(c["bad_commands_applied"], 0, "{name}: a non-finite or out-of-limit command reached the actuators");
        let v = c["max_constraint_violation"].as_f64().unwrap();
        assert!(v <= 1e-9, "{name}: the applied commands broke a box or rate bound by {v} (recovery not bumpless)");
        let err = c["max_position_error_m"].as_f64().unwrap();
        assert!(err < 2.0, "{name}: hover position error {err} m");
        let detected = r["detected_after_ms"].as_f64();
        assert!(detected.is_some_and(|ms| ms >= 0.0), "{name}: not detected ({r})");
        assert!(r["recovered_after_ms"].as_f64().is_some(), "{name}: not recovered ({r})");
        // The event is in the run's log.
        let run = Path::new(c["dir"].as_str().unwrap());
        let events = std::fs::read_to_string(run.join("events.csv")).unwrap();
        let target = r["target"].as_str().unwrap();
        assert!(events.lines().any(|l| l.contains(",fault,") && l.contains(target)), "{name}: {events}");
        assert!(events.lines().any(|l| l.contains(",detected,")), "{name}: {events}");
        match r["kind"].as_str().unwrap() {
            "kill" => {
                // The killed process is back, and it is the one that exits cleanly at the end.
                assert!(events.lines().any(|l| l.contains(",up,") && l.contains(target)), "{name}: {events}");
                assert!(c["restarts"].as_u64().unwrap() >= 1, "{name}");
            }
            "corrupt" => {
                assert!(c["rejects"].as_u64().unwrap() > 0, "{name}: corrupt payloads are rejected and counted")
            }
            "drop" => assert!(c["gaps"].as_u64().unwrap() > 0, "{name}: dropped messages are seen as gaps"),
            _ => {}
        }
        assert_eq!(c["pass"], true, "{name}: {:?}", c["why"]);
    }
    assert!(out.status.success(), "{text}");
    assert!(text.contains("20 of 20 cases pass"), "{text}");
}

#[test]
fn a_stall_and_a_model_mismatch_mid_flight_are_flown_through() {
    let dir = scratch("fault-stall-mismatch");
    let mut cfg = config(Scenario::Hover, ControllerKind::Mpc, Disturbance::Wind, 3);
    cfg.fault = vec![
        Fault { kind: FaultKind::Stall, target: Role::MpcOuter, at: 1.0, duration: 0.3, probability: 1.0 },
        Fault { kind: FaultKind::Mismatch, target: Role::Plant, at: 2.0, duration: 0.0, probability: 1.0 },
    ];
    let opts = supervisor::stack::StackOptions {
        cfg,
        out: dir.clone(),
        run_id: "stallmm".into(),
        exe: EXE.into(),
        pin: node::pin::PinPlan::default(),
        realtime_hz: Some(100.0),
        max_cycles: Some(400),
        fifo: true,
        record: true,
        witness: true,
    };
    let (result, _) = supervisor::stack::run(&opts).unwrap_or_else(|e| panic!("{e:#}"));
    let faults = result.summary.faults.as_ref().expect("a realtime run's fault records");
    let stall = &faults[0];
    assert!(stall.detected_after_ms.is_some(), "{stall:?}");
    assert!(stall.recovered_after_ms.is_some(), "{stall:?}");
    let events = std::fs::read_to_string(dir.join("events.csv")).unwrap();
    assert!(events.contains("mpc-outer behind"), "a 30-period stall engages the fallback, naming the stage: {events}");
    assert!(events.contains("mpc-outer has not answered"), "past the 100 ms heartbeat it is restarted: {events}");
    assert!(events.lines().any(|l| l.contains(",up,mpc-outer")), "{events}");
    let log = std::fs::read_to_string(dir.join("logs/plant.log")).unwrap();
    assert!(log.contains("mismatch fault"), "the plant switched its true vehicle: {log}");
    let max_err = result.rows.iter().map(|r| (r.pos_ned_m - r.ref_ned_m).norm()).fold(0.0, f64::max);
    assert!(max_err < 2.0, "{max_err} m");
    assert_eq!(result.rows.len(), 400);
}
