//! Every deadline miss attributed (issue 15, item 1): a busy stall in a stage is *compute*, a
//! sleeping injected stall *fault*, a SIGSTOP of a stage from outside the stack *machine* with the
//! stage named, never *transport*; latency.json's counts add up to the miss count.

use std::path::Path;
use std::time::{Duration, Instant};

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use node::inject::Stall;
use node::role::Role;
use runfile::Disturbance;
use stack_tests::{config, scratch_in};
use supervisor::attribution::{Attribution, Cause};
use supervisor::latency::LatencyReport;

const EXE: &str = env!("CARGO_BIN_EXE_dfuav-stack-it");

/// The pid of this process's child running `role`, once it is there.
fn child_pid(role: &str, run_id: &str, within: Duration) -> Option<i32> {
    let me = std::process::id().to_string();
    let t0 = Instant::now();
    while t0.elapsed() < within {
        for e in std::fs::read_dir("/proc").ok()?.flatten() {
            let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else { continue };
            let stat = std::fs::read_to_string(e.path().join("stat")).unwrap_or_default();
            let ppid = stat.rsplit(')').next().and_then(|r| r.split_whitespace().nth(1)).unwrap_or_default();
            let cmd = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
            let args: Vec<&[u8]> = cmd.split(|b| *b == 0).collect();
            let has = |s: &str| args.contains(&s.as_bytes());
            if ppid == me && has(role) && has(run_id) {
                return Some(pid);
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    None
}

#[test]
fn each_miss_has_its_cause_compute_fault_or_machine_and_the_counts_add_up() {
    let dir = scratch_in(Path::new(env!("CARGO_TARGET_TMPDIR")), "attribution");
    let run_id = "attribution";
    let mut cfg = config(Scenario::Hover, ControllerKind::Lqti, Disturbance::Wind, 5);
    // 100 Hz (a 10 ms period, a stage's share 3.3 ms). Cycle 100: mpc-outer burns 25 ms of CPU;
    // cycle 200: mpc-inner sleeps an injected 25 ms. The fallback after 3 misses; no restart
    // for a stage late by less than 1 s.
    cfg.inject.stall.push(Stall { stage: Role::MpcOuter, us: 25_000, from_cycle: 100, cycles: 1, busy: true });
    cfg.inject.stall.push(Stall { stage: Role::MpcInner, us: 25_000, from_cycle: 200, cycles: 1, busy: false });
    cfg.recovery.heartbeat_ms = 1000;
    let opts = supervisor::stack::StackOptions {
        cfg,
        out: dir.clone(),
        run_id: run_id.into(),
        exe: EXE.into(),
        pin: node::pin::PinPlan::default(),
        realtime_hz: Some(100.0),
        max_cycles: Some(900),
        fifo: true,
        record: false,
        witness: true,
    };
    // From outside the stack: SIGSTOP mpc-outer for 150 ms once it has waited for 400 inputs
    // since it announced itself ready (about 4 s of flight, one wait per cycle: the earlier stalls
    // are over, 5 s of flight left). Counted from its ready line, not from its start: waiting for
    // the other processes' ports at start-up takes voluntary switches too, and on a loaded machine
    // enough of them to stop it before the flight.
    let log = dir.join("logs/mpc-outer.log");
    let stopper = std::thread::spawn(move || {
        let pid = child_pid("mpc-outer", run_id, Duration::from_secs(30)).expect("mpc-outer started");
        let waits = || {
            let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
            s.lines()
                .find_map(|l| l.strip_prefix("voluntary_ctxt_switches:"))
                .and_then(|v| v.trim().parse::<u64>().ok())
                .unwrap_or(0)
        };
        let t0 = Instant::now();
        let ready = || std::fs::read_to_string(&log).is_ok_and(|l| l.contains("ready"));
        while !ready() && t0.elapsed() < Duration::from_secs(60) {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(ready(), "mpc-outer did not announce itself ready in 60 s");
        let base = waits();
        while waits() < base + 400 && t0.elapsed() < Duration::from_secs(60) {
            std::thread::sleep(Duration::from_millis(10));
        }
        let p = nix::unistd::Pid::from_raw(pid);
        let from = bus::msg::monotonic_ns();
        nix::sys::signal::kill(p, nix::sys::signal::Signal::SIGSTOP).unwrap();
        std::thread::sleep(Duration::from_millis(150));
        nix::sys::signal::kill(p, nix::sys::signal::Signal::SIGCONT).unwrap();
        (from, bus::msg::monotonic_ns())
    });
    let (_, report) = supervisor::stack::run(&opts).unwrap_or_else(|e| panic!("{e:#}"));
    let (stop_ns, cont_ns) = stopper.join().unwrap();
    let lat = LatencyReport::read(&dir.join("latency.json")).unwrap();
    let m = lat.misses.as_ref().expect("a realtime run's misses");
    // Every miss attributed once: the counts add up, in latency.json and stack.json.
    assert_eq!(m.count, report.deadline_misses, "{m:?}");
    let by: u64 = m.by_cause.values().sum();
    assert_eq!(by, report.deadline_misses, "{m:?}");
    assert_eq!(report.miss_causes.values().sum::<u64>(), report.deadline_misses);
    assert_eq!(
        report.stack_attributed_misses,
        report.miss_causes["compute"] + report.miss_causes["transport"],
        "{:?}",
        report.miss_causes
    );
    let list = &m.list;
    let in_cycles = |a: u64, b: u64| list.iter().filter(move |x| (a..=b).contains(&x.cycle));
    let show = |it: Vec<&Attribution>| serde_json::to_string_pretty(&it).unwrap();
    // The busy stall: its misses are mpc-outer's compute (the machine may add its own anywhere,
    // but not turn a 25 ms burn into anything else).
    let burn: Vec<_> = in_cycles(100, 102).collect();
    assert!(!burn.is_empty(), "a 25 ms burn at 100 Hz misses: {}", show(list.iter().collect()));
    // (A machine miss in those cycles, with its evidence, is the machine's own: a stall of the
    // VM that coincides with the burn; seen on these machines in about 1 run of 30.)
    assert!(burn.iter().any(|a| a.cause == Cause::Compute && a.at == "mpc-outer"), "{}", show(burn.clone()));
    assert!(
        burn.iter().all(|a| (a.cause == Cause::Compute && a.at == "mpc-outer") || a.cause == Cause::Machine),
        "{}",
        show(burn)
    );
    // The sleeping stall: the injection's.
    let slept: Vec<_> = in_cycles(200, 202).collect();
    assert!(!slept.is_empty(), "a 25 ms stall at 100 Hz misses: {}", show(list.iter().collect()));
    assert!(slept.iter().all(|a| a.cause == Cause::Fault), "{}", show(slept));
    // The outside SIGSTOP: mpc-outer did not run, machine (nothing of the stack's did it), never transport.
    let stopped: Vec<_> = list.iter().filter(|a| (stop_ns..=cont_ns + 20_000_000).contains(&a.deadline_ns)).collect();
    assert!(!stopped.is_empty(), "a 150 ms SIGSTOP at 100 Hz misses: {}", show(list.iter().collect()));
    assert!(stopped.iter().all(|a| a.cause != Cause::Transport), "{}", show(stopped.clone()));
    assert!(stopped.iter().any(|a| a.cause == Cause::Machine && a.at == "mpc-outer"), "{}", show(stopped));
    // The witness ran on every core.
    let w = lat.witness.flatten().expect("the witness ran");
    assert!(!w.cores.is_empty() && w.cores.iter().all(|c| c.wakes > 100), "{w:?}");
}

/// Realtime, references go out `REFERENCE_LOOKAHEAD` cycles ahead of the mission's decisions: a
/// supervisor stopped from outside for 3.5 periods (SIGSTOP, five times) leaves the chain with the
/// references it needs, and no command due then misses. (With the references sent one
/// cycle ahead, as before 2026-12-21, a reference could be up to about two periods late without a
/// miss, and each such stop cost one.)
#[test]
fn a_supervisor_stopped_for_three_and_a_half_periods_does_not_hold_up_the_chain() {
    use nix::sys::signal::{Signal, kill};
    let dir = scratch_in(Path::new(env!("CARGO_TARGET_TMPDIR")), "lookahead");
    let run_id = "lookahead";
    const { assert!(supervisor::stack::REFERENCE_LOOKAHEAD >= 3) };
    let sup = std::process::Command::new(EXE)
        .args(["run", "--schedule", "realtime", "--rate", "100", "--scenario", "hover", "--controller", "lqti"])
        .args(["--cycles", "700", "--no-record", "--run-id", run_id, "--out"])
        .arg(&dir)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let pid = nix::unistd::Pid::from_raw(sup.id() as i32);
    // Once the plant flies (its truth published), five stops of 35 ms, 0.6 s apart.
    let t0 = Instant::now();
    while !bus::port::list_live().unwrap().iter().any(|t| t.run_id == run_id && t.topic == "ground_truth") {
        assert!(t0.elapsed() < Duration::from_secs(60), "the stack did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(1000));
    let mut stops = Vec::new();
    for _ in 0..5 {
        let from = bus::msg::monotonic_ns();
        kill(pid, Signal::SIGSTOP).unwrap();
        std::thread::sleep(Duration::from_millis(35));
        kill(pid, Signal::SIGCONT).unwrap();
        stops.push((from, bus::msg::monotonic_ns()));
        std::thread::sleep(Duration::from_millis(600));
    }
    let out = sup.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lat = LatencyReport::read(&dir.join("latency.json")).unwrap();
    let m = lat.misses.as_ref().expect("a realtime run's misses");
    // No command due during a stop or within two periods after it missed.
    let in_stop: Vec<&Attribution> = m
        .list
        .iter()
        .filter(|a| stops.iter().any(|&(from, to)| (from..=to + 20_000_000).contains(&a.deadline_ns)))
        .collect();
    // (Except the machine's own, with its evidence, at a process other than the supervisor: a
    // stall of the VM during a stop, e.g. the plant woken 27 ms late with the witness on its core
    // kept off as long, seen in about 1 run of 30 here.)
    assert!(
        in_stop.iter().all(|a| a.cause == Cause::Machine && a.at != "supervisor"),
        "stops {stops:?}; misses: {}",
        serde_json::to_string_pretty(&in_stop).unwrap()
    );
    println!(
        "{} misses in all ({:?}), {} at the supervisor's stops (the machine's)",
        m.count,
        m.by_cause,
        in_stop.len()
    );
}
