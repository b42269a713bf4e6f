//! The realtime schedule and the latency files.

use std::path::Path;

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use flight::latency::hgrm_total_count;
use flight::sim;
use runfile::Disturbance;
use stack_tests::{config, fly_stack, fly_stack_at, scratch_in};
use supervisor::latency::LatencyReport;

const EXE: &str = env!("CARGO_BIN_EXE_dfuav-stack-it");

fn scratch(name: &str) -> std::path::PathBuf {
    scratch_in(Path::new(env!("CARGO_TARGET_TMPDIR")), name)
}

fn count(dir: &Path, name: &str) -> u64 {
    let p = dir.join("latency").join(format!("{name}.hgrm"));
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    hgrm_total_count(&text).unwrap_or_else(|| panic!("{}: no total count", p.display()))
}

#[test]
fn the_latency_files_parse_back_with_one_count_per_cycle() {
    let dir = scratch("hgrm");
    let cfg = config(Scenario::Arbitrary, ControllerKind::Mpc, Disturbance::Wind, 4);
    let (result, report) = fly_stack(&cfg, Path::new(EXE), "hgrm", &dir);
    let cycles = result.rows.len() as u64;
    for name in ["e2e", "hop.measurement", "hop.state_estimate", "hop.attitude_setpoint", "hop.actuator_cmd"] {
        assert_eq!(count(&dir, name), cycles, "{name}");
    }
    for name in ["hop.ground_truth", "stage.estimator", "stage.mpc-inner"] {
        assert_eq!(count(&dir, name), cycles, "{name}");
    }
    // The position loop solves every second cycle.
    assert_eq!(count(&dir, "stage.mpc-outer"), cycles.div_ceil(2));
    let j = LatencyReport::read(&dir.join("latency.json")).unwrap();
    assert_eq!(j.cycles, cycles);
    assert_eq!(j.deadline_misses, 0);
    assert_eq!(j.e2e.count, cycles);
    assert_eq!(j.hops["actuator_cmd"].count, cycles);
    assert!(j.stages["estimator"].p50_us > 1.0, "the estimator's compute time is measured");
    assert_eq!(report.deadline_misses, 0);
}

#[test]
fn realtime_equals_lockstep_up_to_the_first_deadline_miss_and_completes_the_flight() {
    let dir = scratch("realtime");
    let cfg = config(Scenario::Arbitrary, ControllerKind::Lqti, Disturbance::Wind, 6);
    let (result, report) = fly_stack_at(&cfg, Path::new(EXE), "realtime", &dir, Some(400.0));
    let inproc = sim::run(&cfg).unwrap();
    assert_eq!(result.rows.len(), inproc.rows.len(), "every cycle flown");
    assert!(!result.summary.diverged);
    let same = report.first_miss_cycle.map_or(result.rows.len(), |k| k as usize);
    assert!(result.rows[..same] == inproc.rows[..same], "realtime differs from lockstep before its first miss");
    // Paced: the plant sleeps to each cycle's boundary, so the flight never runs faster than the
    // requested rate (a stalled machine only makes it slower: no upper bound is asserted).
    assert!(
        report.wall_s >= 0.95 * result.rows.len() as f64 / 400.0,
        "{} cycles in {} s",
        result.rows.len(),
        report.wall_s
    );
    assert_eq!(count(&dir, "plant.lateness"), result.rows.len() as u64);
    println!(
        "realtime 400 Hz: {} misses (first at {:?}), {} stale cycles, e2e p99 {:.0} µs",
        report.deadline_misses, report.first_miss_cycle, report.stale_cycles, report.e2e.p99_us
    );
}

#[test]
fn bench_reports_the_stack_against_a_raw_ping_pong_of_the_same_run() {
    let dir = scratch("bench");
    let out = std::process::Command::new(EXE)
        .args(["bench", "--scenario", "arbitrary", "--controller", "lqti", "--rate", "400", "--cycles", "300"])
        .args(["--probe-s", "0.1"])
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}\n{}", String::from_utf8_lossy(&out.stderr));
    for want in [
        "e2e",
        "raw iceoryx2 hop",
        "overhead ratio",
        "deadline misses",
        "in-process",
        "machine-noise probe",
        "flight recorder on",
    ] {
        assert!(text.contains(want), "`{want}` not in: {text}");
    }
    // Read back by its type: every key there, the bench's too.
    let j = LatencyReport::read(&dir.join("latency.json")).unwrap();
    assert_eq!(j.rate_hz, 400.0);
    // The probe ran on every core before and after the stack, 40 wakes each (0.1 s at 400 Hz).
    let machine = j.machine.as_ref().expect("the bench's machine");
    let probes = &machine.probe;
    assert!(probes.len() >= 2 && probes.len() % 2 == 0, "{probes:?}");
    assert!(probes.iter().all(|p| p.lateness.count == 40), "{probes:?}");
    assert_eq!(probes.iter().filter(|p| p.when == "before").count(), probes.len() / 2);
    assert_eq!(j.cycles, 300);
    assert_eq!(j.baseline.as_ref().expect("the bench's baseline").raw_hop.count, 300, "one raw round trip per cycle");
    for t in ["measurement", "state_estimate", "attitude_setpoint", "actuator_cmd"] {
        assert!(j.hops[t].p99_us > 0.0, "hop {t}");
    }
    for st in ["estimator", "mpc-outer", "mpc-inner"] {
        assert!(j.stages[st].count > 0, "stage {st}");
    }
    assert!(j.overhead_ratio.is_some_and(f64::is_finite));
    // The machine's part: hypervisor steal sampled over the run, and each process's kernel counters.
    assert!(machine.steal.as_ref().is_some_and(|s| s.windows > 0), "{machine:?}");
    let stack = supervisor::stack::StackReport::read(&dir.join("stack.json")).unwrap();
    for p in ["supervisor", "plant", "estimator", "mpc-outer", "mpc-inner"] {
        assert!(stack.kernel.get(p).is_some_and(|k| k.voluntary_switches > 0), "{p}: {:?}", stack.kernel);
        assert!(stack.kernel.get(p).is_some_and(|k| k.resident_kib > 0), "{p}: {:?}", stack.kernel);
    }
    // The processes ran from the node executable beside the supervisor's (no CLI or plotting code).
    assert!(stack.process_exe.ends_with("dfuav-node-it"), "{}", stack.process_exe);
    // bench pins the chain on the last core and the supervisor on the first by default.
    let chain = node::pin::PinPlan::parse("chain").unwrap();
    assert_eq!(stack.pin, chain);
    assert!(chain.supervisor.is_some() && chain.roles.iter().all(|c| c.is_some() && *c == chain.roles[0]));
}

#[test]
fn a_compute_stall_of_five_periods_is_held_then_flown_by_the_fallback_and_the_stage_restarted() {
    let dir = scratch("stall");
    let mut cfg = config(Scenario::Arbitrary, ControllerKind::Lqti, Disturbance::Wind, 8);
    // 100 Hz: a 10 ms period; the attitude loop stalls 50 ms in cycle 300; the fallback after 2
    // misses at the latest; a stage that sits 20 ms on its input is restarted. (The supervisor
    // sees the sitting only on a wake between 20 ms and the stage's late answer: with a 30 ms
    // stall that window was one period, and a CI machine's late wake let the answer come first.)
    cfg.inject.stall.push(node::inject::Stall {
        stage: node::role::Role::MpcInner,
        us: 50_000,
        from_cycle: 300,
        cycles: 1,
        busy: false,
    });
    cfg.recovery.fallback_after_misses = 2;
    cfg.recovery.heartbeat_ms = 20;
    let (result, report) = fly_stack_at(&cfg, Path::new(EXE), "stall", &dir, Some(100.0));
    assert!(report.deadline_misses >= 2, "a 5-period stall misses at least 2 deadlines: {}", report.deadline_misses);
    // Nothing before the stall missed unless the machine did (then the first miss is earlier).
    assert!(report.first_miss_cycle.is_some_and(|k| k <= 300), "{:?}", report.first_miss_cycle);
    // The held cycles apply the last valid command: cycle 300 holds cycle 299's.
    if report.first_miss_cycle == Some(300) {
        assert_eq!(result.rows[300].cmd, result.rows[299].cmd, "the hold repeats the last valid command");
        assert_eq!(result.rows[300].control, flight::sim::Control::Held, "held");
    }
    // After 2 misses the supervisor's fallback flies, the stalled stage is restarted, and the
    // loop takes over again.
    let events = std::fs::read_to_string(dir.join("events.csv")).unwrap();
    // In this order (the machine may add an engagement of its own elsewhere in the flight):
    let lines: Vec<&str> = events.lines().collect();
    let next = |from: usize, what: &str| lines.iter().skip(from).position(|l| l.contains(what)).map(|p| p + from);
    // The fallback engages by the second miss: on the misses, or on the stalled stage's heartbeat.
    let fallback = lines.iter().position(|l| {
        l.contains("LQR hold engaged")
            && l.contains("mpc-inner")
            && l.split(',').nth(1).and_then(|c| c.parse::<u64>().ok()).is_some_and(|c| (300..=303).contains(&c))
    });
    let restart = fallback.and_then(|f| next(f, "restart,mpc-inner,\"restart 1 started"));
    let up = restart.and_then(|r| next(r, ",up,mpc-inner"));
    let release = up.and_then(|u| next(u, ",release,"));
    assert!(release.is_some(), "held, fallback, restart, up, release: {events}");
    assert!(
        result.rows.iter().any(|r| r.control == flight::sim::Control::Fallback),
        "cycles flown by the fallback are in the flight log"
    );
    assert!(result.rows.last().unwrap().control == flight::sim::Control::Loop, "the loop flies again at the end");
    assert_eq!(result.rows.len(), 1257, "the mission completes");
    assert!(!result.summary.diverged);
    // (A machine that starves another stage while the new process builds its models may get that
    // one restarted too: at least mpc-inner's restart.)
    assert!(result.summary.recovery.expect("a realtime run's recovery counters").restarts >= 1);
}
