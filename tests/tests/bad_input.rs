//! Bad input to the stack's command line: a clear error naming the problem, exit code 2, nothing started.

use std::process::Command;

const EXE: &str = env!("CARGO_BIN_EXE_dfuav-stack-it");

fn fails_with_2(args: &[&str], expect: &[&str]) {
    let o = Command::new(EXE).args(args).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    for e in expect {
        assert!(err.contains(e), "{args:?}: `{e}` not in: {err}");
    }
}

#[test]
fn bad_input_to_run_echo_and_hz_exits_2_naming_the_problem() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("bad-input");
    // A run directory left by an earlier (failed) test run would fake a started stack.
    let _ = std::fs::remove_dir_all(&dir);
    let out = dir.to_str().unwrap();
    fails_with_2(&["run", "--scenario", "loop-the-loop", "--out", out], &["loop-the-loop", "autonomous"]);
    fails_with_2(&["run", "--config", "/nonexistent/run.toml", "--out", out], &["/nonexistent/run.toml"]);
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("horizon.toml");
    std::fs::write(&bad, "scenario = \"fb\"\n[cascade.outer]\nhorizon = 80\n").unwrap();
    fails_with_2(&["run", "--config", bad.to_str().unwrap(), "--out", out], &["cascade.outer.horizon", "80", "64"]);
    fails_with_2(&["run", "--pin", "999", "--out", out], &["--pin 999", "cores"]);
    fails_with_2(&["run", "--run-id", "a/b", "--out", out], &["run id", "a/b"]);
    fails_with_2(&["echo", "thrust", "--run-id", "nobody"], &["unknown topic `thrust`", "actuator_cmd"]);
    fails_with_2(&["hz", "thrust", "--run-id", "nobody"], &["unknown topic `thrust`"]);
    assert!(!dir.join("logs").exists(), "no stack was started");
}

/// A run file with `body` in `dir`.
fn run_file(dir: &std::path::Path, name: &str, body: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, body).unwrap();
    p.to_str().unwrap().to_owned()
}

#[test]
fn malformed_run_files_and_fault_plans_exit_2_naming_the_key_the_value_and_the_fix() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("bad-config");
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("out");
    let out = out.to_str().unwrap();
    let cases: [(&str, &str, &[&str]); 15] = [
        ("unknown-key.toml", "scenario = \"hover\"\nthrust = 3\n", &["thrust"]),
        ("bad-type.toml", "scenario = \"hover\"\nseed = \"abc\"\n", &["seed"]),
        ("mass.toml", "scenario = \"hover\"\n[vehicle]\nmass_kg = -4.8\n", &["mass_kg", "-4.8"]),
        (
            "kind.toml",
            "scenario = \"hover\"\n[[fault]]\nkind = \"explode\"\ntarget = \"plant\"\nat = 1.0\n",
            &["explode"],
        ),
        (
            "target.toml",
            "scenario = \"hover\"\n[[fault]]\nkind = \"kill\"\ntarget = \"autopilot\"\nat = 1.0\n",
            &["fault[0].target", "autopilot", "mpc-inner"],
        ),
        (
            "probability.toml",
            "scenario = \"hover\"\n[[fault]]\nkind = \"drop\"\ntarget = \"plant\"\nat = 1.0\nprobability = 1.5\n",
            &["fault[0].probability", "1.5", "(0, 1]"],
        ),
        (
            "duration.toml",
            "scenario = \"hover\"\n[[fault]]\nkind = \"stop\"\ntarget = \"estimator\"\nat = 1.0\n",
            &["fault[0].duration", "give how long"],
        ),
        (
            "at.toml",
            "scenario = \"hover\"\n[[fault]]\nkind = \"kill\"\ntarget = \"plant\"\nat = -3.0\n",
            &["fault[0].at", "-3"],
        ),
        (
            "mismatch.toml",
            "scenario = \"hover\"\n[[fault]]\nkind = \"mismatch\"\ntarget = \"estimator\"\nat = 1.0\n",
            &["mismatch", "only the plant"],
        ),
        (
            "recovery.toml",
            "scenario = \"hover\"\n[recovery]\nfallback_after_misses = 0\n",
            &["recovery.fallback_after_misses", "0", "1 to"],
        ),
        ("late.toml", "scenario = \"hover\"\n[recovery]\nlate_fraction = 2.0\n", &["recovery.late_fraction", "2"]),
        (
            "inject.toml",
            "scenario = \"hover\"\n[inject]\ninput_delay_cycles = 500\n",
            &["inject.input_delay_cycles", "500"],
        ),
        (
            "stall.toml",
            "scenario = \"hover\"\n[[inject.stall]]\nstage = \"plant\"\nus = 5\nfrom_cycle = 1\n",
            &["inject.stall[0].stage", "plant", "estimator, mpc-outer, mpc-inner"],
        ),
        (
            "topic.toml",
            "scenario = \"hover\"\n[inject.transport_delay_us]\nthrust = 5\n",
            &["inject.transport_delay_us.thrust", "actuator_cmd"],
        ),
        (
            "several.toml",
            "scenario = \"hover\"\n[[fault]]\nkind = \"drop\"\ntarget = \"plant\"\nat = 1.0\nprobability = 1.5\n[recovery]\nlate_fraction = 2.0\n[outcome]\nmax_ground_tilt_deg = -1.0\n",
            &["3 problems", "fault[0].probability", "recovery.late_fraction", "outcome.max_ground_tilt_deg"],
        ),
    ];
    for (name, body, expect) in cases {
        let f = run_file(&dir, name, body);
        fails_with_2(&["run", "--schedule", "realtime", "--config", &f, "--out", out], expect);
    }
    // Arguments.
    fails_with_2(
        &["run", "--schedule", "realtime", "--fault", "explode:plant@1s", "--out", out],
        &["explode", "kill, stop"],
    );
    fails_with_2(&["run", "--schedule", "realtime", "--fault", "kill:plant", "--out", out], &["no start time"]);
    fails_with_2(
        &["run", "--schedule", "realtime", "--fault", "stop:plant@1s+1h", "--out", out],
        &["1h", "not a time"],
    );
    fails_with_2(&["run", "--fault", "kill:mpc-inner@5s", "--out", out], &["--schedule realtime"]);
    fails_with_2(&["sim", "--fault", "kill:mpc-inner@5s", "--out", out], &["run --schedule realtime"]);
    fails_with_2(&["run", "--schedule", "realtime", "--rate", "0", "--out", out], &["--rate 0", "1 to 20000"]);
    fails_with_2(&["faults", "--cycles", "100", "--at", "5", "--out", out], &["--at 5", "1.5 s before the end"]);
    fails_with_2(&["run", "--inject-delay", "thrust=5", "--out", out], &["thrust"]);
    assert!(!std::path::Path::new(out).join("logs").exists(), "no stack was started");
    assert!(!std::path::Path::new(out).join("config.toml").exists(), "nothing was written");
}
