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
    let out = dir.to_str().unwrap();
    fails_with_2(&["run", "--scenario", "loop-the-loop", "--out", out], &["loop-the-loop", "autonomous"]);
    fails_with_2(&["run", "--config", "/nonexistent/run.toml", "--out", out], &["/nonexistent/run.toml"]);
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("horizon.toml");
    std::fs::write(&bad, "scenario = \"fb\"\n[cascade.outer]\nhorizon = 40\n").unwrap();
    fails_with_2(&["run", "--config", bad.to_str().unwrap(), "--out", out], &["cascade.outer.horizon", "40", "32"]);
    fails_with_2(&["run", "--pin", "999", "--out", out], &["--pin 999", "cores"]);
    fails_with_2(&["run", "--run-id", "a/b", "--out", out], &["run id", "a/b"]);
    fails_with_2(&["echo", "thrust", "--run-id", "nobody"], &["unknown topic `thrust`", "actuator_cmd"]);
    fails_with_2(&["hz", "thrust", "--run-id", "nobody"], &["unknown topic `thrust`"]);
    assert!(!dir.join("logs").exists(), "no stack was started");
}
