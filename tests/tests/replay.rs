//! The flight recorder and deterministic replay end to end (docs/stack.md "Flight recorder"):
//! `run` writes flight.mcap with one channel per topic and process whose counts match what the
//! supervisor received; `replay` feeds every stage its recorded inputs and finds each output bit
//! for bit, under lockstep and under the realtime schedule with a kill, a stop and restarts; a
//! changed gain is reported at the cycle and field where it first shows.

use std::path::Path;
use std::process::Command;

use flightrec::Recording;
use stack_tests::scratch_in;

const EXE: &str = env!("CARGO_BIN_EXE_dfuav-stack-it");

fn scratch(name: &str) -> std::path::PathBuf {
    scratch_in(Path::new(env!("CARGO_TARGET_TMPDIR")), name)
}

fn run(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(EXE).args(args).output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_lockstep_run_is_recorded_per_topic_and_process_and_replays_bit_for_bit_for_both_laws() {
    for law in ["mpc", "lqti"] {
        let dir = scratch(&format!("replay-lockstep-{law}"));
        let d = dir.to_str().unwrap();
        let (code, _, err) = run(&[
            "run",
            "--scenario",
            "fb",
            "--controller",
            law,
            "--disturbance",
            "wind",
            "--seed",
            "5",
            "--cycles",
            "300",
            "--out",
            d,
        ]);
        assert_eq!(code, 0, "{err}");
        let stack = supervisor::stack::StackReport::read(&dir.join("stack.json")).unwrap();
        let rec = Recording::read(&dir.join("flight.mcap")).unwrap();
        let counts = rec.counts();
        // One channel per topic and process, each with the count the supervisor saw on that topic.
        let received = |t: &str| stack.topics[t].received;
        for (channel, topic) in [
            ("/plant/out/measurement", "measurement"),
            ("/plant/out/ground_truth", "ground_truth"),
            ("/estimator/out/state_estimate", "state_estimate"),
            ("/mpc-outer/out/attitude_setpoint", "attitude_setpoint"),
            ("/mpc-inner/out/actuator_cmd", "actuator_cmd"),
        ] {
            assert_eq!(counts[&(channel.to_owned(), 0)], received(topic), "{law}: {channel}");
        }
        let statuses: u64 = counts.iter().filter(|((c, _), _)| c.ends_with("/out/status")).map(|(_, n)| n).sum();
        assert_eq!(
            statuses + 8,
            received("status"),
            "{law}: every status but the 4 start-up announcements and warm-up words"
        );
        assert_eq!(counts.len(), 18, "{law}: {counts:?}");
        assert_eq!(stack.recording.as_ref().unwrap().messages, rec.entries.len() as u64);
        assert_eq!(stack.recording.as_ref().unwrap().lost, 0);

        let (code, out, err) = run(&["replay", d, "--json", dir.join("replay.json").to_str().unwrap()]);
        assert_eq!(code, 0, "{out}{err}");
        let replays = json(&dir.join("replay.json"));
        let replays = replays.as_array().unwrap();
        assert_eq!(replays.len(), 3, "{out}");
        for r in replays {
            assert_eq!(r["diverged"], 0, "{law}: {r}");
            assert!(r["outputs"].as_u64().unwrap() >= 300, "{law}: {r}");
        }

        // The same inputs answered by a changed position gain: the position loop's first setpoint
        // differs (cycle 0), the estimator and the attitude loop, fed what they consumed, do not.
        let cfg = std::fs::read_to_string(dir.join("config.toml")).unwrap();
        let mut table: toml::Table = toml::from_str(&cfg).unwrap();
        let q = table["cascade"]["outer"]["q"].as_array_mut().unwrap();
        q[0] = toml::Value::Float(q[0].as_float().unwrap() * 2.0);
        let changed = dir.join("changed.toml");
        std::fs::write(&changed, toml::to_string(&table).unwrap()).unwrap();
        let (code, out, _) = run(&["replay", d, "--config", changed.to_str().unwrap()]);
        assert_eq!(code, 1, "{out}");
        assert!(out.contains("first divergence: cycle 0, /mpc-outer/out/attitude_setpoint"), "{law}: {out}");
        assert!(
            out.contains("estimator#0") && out.lines().filter(|l| l.ends_with("identical, bit for bit")).count() == 2
        );
    }
}

#[test]
fn a_realtime_run_with_a_kill_a_stop_and_restarts_replays_bit_for_bit_every_incarnation() {
    let dir = scratch("replay-realtime");
    let plan = dir.join("faults.toml");
    std::fs::write(
        &plan,
        "scenario = \"hover\"\ncontroller = \"mpc\"\ndisturbance = \"wind\"\nseed = 4\n\n\
         [[fault]]\nkind = \"kill\"\ntarget = \"mpc-inner\"\nat = 1.0\n\n\
         [[fault]]\nkind = \"stop\"\ntarget = \"estimator\"\nat = 2.0\nduration = 0.2\n",
    )
    .unwrap();
    let d = dir.join("run");
    let (_, out, err) = run(&[
        "run",
        "--schedule",
        "realtime",
        "--config",
        plan.to_str().unwrap(),
        "--cycles",
        "350",
        "--out",
        d.to_str().unwrap(),
    ]);
    // The flight may fail its outcome criteria (a fault is a fault); it must have been recorded.
    assert!(d.join("flight.mcap").exists(), "{out}{err}");
    let rec = Recording::read(&d.join("flight.mcap")).unwrap();
    let incarnations = |p: &str| rec.entries.iter().filter(|e| e.process == p).map(|e| e.incarnation).max();
    assert!(incarnations("mpc-inner") >= Some(1), "the killed attitude loop restarted");
    let (code, out, err) = run(&["replay", d.to_str().unwrap(), "--json", dir.join("replay.json").to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    let replays = json(&dir.join("replay.json"));
    let replays = replays.as_array().unwrap();
    assert!(replays.iter().any(|r| r["process"] == "mpc-inner" && r["incarnation"] == 1 && r["resumed"] == true));
    for r in replays {
        assert_eq!(r["diverged"], 0, "{r}");
        assert!(r["outputs"].as_u64().unwrap() > 0, "{r}");
    }
}

/// `bench`'s replay check (docs/stack.md "Deadline misses"): each compute miss of a recorded stage
/// is judged on the same solve replayed from the recording ([`judge_replayed`], unit-tested on its
/// own), against the solve the run recorded; a window whose replayed work is over its share stays
/// compute; latency.json keeps the verdicts and reads back with them.
#[test]
fn a_compute_miss_is_checked_against_its_work_replayed_from_the_recording() {
    use supervisor::attribution::{Attribution, Cause, MissReport, StageWork, judge_replayed};
    let dir = scratch("replay-check");
    let d = dir.to_str().unwrap();
    let (code, _, err) = run(&["run", "--scenario", "fb", "--seed", "5", "--cycles", "120", "--out", d]);
    assert_eq!(code, 0, "{err}");
    // The solve mpc-inner recorded at cycle 60.
    let rec = Recording::read(&dir.join("flight.mcap")).unwrap();
    let status = rec
        .entries
        .iter()
        .filter(|e| e.topic == "/mpc-inner/out/status")
        .map(|e| e.decode::<bus::msg::Status>().unwrap())
        .find(|s| s.header.cycle == 60)
        .unwrap();
    let recorded_us = status.compute_ns as f64 / 1e3;
    // A lockstep run misses nothing: give it two compute misses of mpc-inner's window of cycle 60
    // (and the keys a realtime run writes with them).
    let path = dir.join("latency.json");
    let mut lat = supervisor::latency::LatencyReport::read(&path).unwrap();
    lat.schedule = "realtime at 100 Hz".to_owned();
    lat.witness = Some(None);
    let miss = |cpu_us: f64, share_us: f64| Attribution {
        cycle: 60,
        deadline_ns: 0,
        cause: Cause::Compute,
        at: "mpc-inner".to_owned(),
        evidence: "set by the test".to_owned(),
        segments_us: [None; 9],
        work: Some(StageWork { stage: "mpc-inner".to_owned(), cycle: 60, cpu_us, share_us }),
    };
    lat.misses = Some(MissReport {
        count: 2,
        by_cause: [("compute".to_owned(), 2)].into_iter().collect(),
        stack_attributed: 2,
        // The window's CPU the recorded solve against a share of 1 s; then against 1 ns, which no
        // replay fits.
        list: vec![miss(recorded_us, 1e6), miss(recorded_us, 1e-3)],
        rule: String::new(),
        replay_check: None,
    });
    lat.write(&dir).unwrap();
    let c = dfuav_stack::replay::check_misses(&dir).unwrap().expect("two compute misses of a recorded stage");
    assert_eq!(c.checked.len(), 2);
    for w in &c.checked {
        assert_eq!(w.recorded_solve_us, recorded_us, "the run's solve, from its Status");
        assert!(w.replayed_solve_us > 0.0, "{w:?}");
        let (cause, work) = judge_replayed(w.work.cpu_us, w.recorded_solve_us, w.replayed_solve_us, w.work.share_us);
        assert_eq!((w.cause, w.work_us), (cause, work));
    }
    assert_eq!(c.checked[1].cause, Cause::Compute, "a share no replay fits");
    let machine = c.checked.iter().filter(|w| w.cause == Cause::Machine).count() as u64;
    assert_eq!(c.stack_attributed, 2 - machine);
    let back = supervisor::latency::LatencyReport::read(&path).unwrap();
    assert_eq!(back.misses.unwrap().replay_check, Some(c));
}
