//! Flight outcomes and design-time refusals through the command line: a flight into the ground
//! fails (exit 1, the reason named); a bad `[outcome]` section or a tuning that no design can use
//! is refused before anything flies (exit 2, the key named), in bounded time.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const EXE: &str = env!("CARGO_BIN_EXE_dfuav-stack-it");

/// Generous: a refusal takes well under a second; a hang (the design loop this guards against ran
/// for over 16 minutes) shows as this deadline passing.
const DEADLINE: Duration = Duration::from_secs(120);

/// Runs the binary with `args`; kills it and fails the test if it has not ended by [`DEADLINE`].
fn run_bounded(args: &[&str]) -> Output {
    let mut child = Command::new(EXE)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting dfuav-stack");
    let start = Instant::now();
    while child.try_wait().expect("waiting").is_none() {
        if start.elapsed() > DEADLINE {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{args:?} did not end within {DEADLINE:?}: a design iterates without a cap");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().expect("collecting the output")
}

fn run_file(dir: &Path, name: &str, body: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, body).unwrap();
    p.to_str().unwrap().to_owned()
}

fn scratch(name: &str) -> std::path::PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_flight_into_the_ground_fails_with_its_reason_and_exit_1() {
    let dir = scratch("outcome-crash");
    // Hover at 20 m with a throttle ceiling below the hover trim (0.59): the vehicle sinks into
    // the ground while its reference stays at 20 m.
    let cfg = run_file(
        &dir,
        "crash.toml",
        "scenario = \"hover\"\ncontroller = \"mpc\"\ndisturbance = \"none\"\n[cascade.outer]\nthrottle_max = 0.4\n",
    );
    let out = dir.join("run");
    let o = run_bounded(&["sim", "--config", &cfg, "--out", out.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("outcome criteria") && err.contains("crash at"), "{err}");
    let s = flight::summary::Summary::read(&out.join("summary.json")).unwrap();
    assert!(!s.diverged, "the old test alone would have passed it");
    assert!(!s.outcome.passed);
    let reasons: Vec<&str> = s.outcome.failures.iter().map(|f| f.reason.name()).collect();
    assert!(reasons.contains(&"crash") && reasons.contains(&"position_error"), "{reasons:?}");
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(md.contains("outcome: FAILED") && md.contains("crash at"), "{md}");
}

#[test]
fn a_bad_outcome_section_exits_2_naming_the_key() {
    let dir = scratch("outcome-bad");
    let out = dir.join("run");
    let out = out.to_str().unwrap();
    for (name, body, expect) in [
        ("negative.toml", "[outcome]\nmax_position_error_m = -1.0\n", &["outcome.max_position_error_m", "-1"][..]),
        ("nan.toml", "[outcome]\nmax_ground_tilt_deg = nan\n", &["outcome.max_ground_tilt_deg", "NaN"]),
        ("fraction.toml", "[outcome]\nmax_saturated_fraction = 1.5\n", &["outcome.max_saturated_fraction", "1.5"]),
        ("unknown.toml", "[outcome]\nmax_speed = 3.0\n", &["max_speed"]),
    ] {
        let cfg = run_file(&dir, name, &format!("scenario = \"hover\"\n{body}"));
        for cmd in ["sim", "run"] {
            let o = run_bounded(&[cmd, "--config", &cfg, "--out", out]);
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(2), "{cmd} {name}: {err}");
            for e in expect {
                assert!(err.contains(e), "{cmd} {name}: `{e}` not in: {err}");
            }
        }
    }
    assert!(!Path::new(out).join("logs").exists(), "no stack was started");
}

/// Every tuning key that can make a design fail (a DARE without a stabilising solution, a rank
/// test or a target on a non-finite model, an empty horizon, a singular noise model) is refused
/// at start, exit 2, naming the key.
#[test]
fn every_tuning_that_no_design_can_use_is_refused_naming_its_key() {
    let dir = scratch("bad-tuning");
    let out = dir.join("run");
    let out = out.to_str().unwrap();
    let cases: &[(&str, &str, &str)] = &[
        // The reported hang: LQTI with unweighted integrators (outer, inner, one axis).
        ("lqti", "[cascade.outer]\nq_int = [0.0, 0.0, 0.0]", "cascade.outer.q_int"),
        ("lqti", "[cascade.inner]\nq_int = [0.0, 0.0, 0.0]", "cascade.inner.q_int"),
        ("lqti", "[cascade.outer]\nq_int = [0.2, 0.0, 0.4]", "cascade.outer.q_int"),
        ("lqti", "[cascade.outer]\nq_int = [-1.0, 0.2, 0.4]", "cascade.outer.q_int"),
        ("lqti", "[cascade.outer]\nq_int = [nan, 0.2, 0.4]", "cascade.outer.q_int"),
        ("mpc", "[cascade.outer]\nr = [0.0, 400.0, 400.0]", "cascade.outer.r"),
        ("lqti", "[cascade.inner]\nr = [-5.0, 5.0, 5.0]", "cascade.inner.r"),
        ("mpc", "[cascade.inner]\nq = [nan, 100.0, 50.0, 1.0, 1.0, 0.5]", "cascade.inner.q"),
        ("mpc", "[cascade.outer]\nq = [-1.0, 1.0, 2.0, 0.5, 0.5, 0.5]", "cascade.outer.q"),
        ("mpc", "[cascade.inner]\nr_delta = [-5.0, 5.0, 5.0]", "cascade.inner.r_delta"),
        ("mpc", "[cascade.outer]\nq_tilt = nan", "cascade.outer.q_tilt"),
        ("mpc", "[cascade.outer]\nvane_authority = 1.5", "cascade.outer.vane_authority"),
        ("mpc", "[cascade.outer]\nvane_bias_tau_s = -1.0", "cascade.outer.vane_bias_tau_s"),
        // Valid entries, no stabilising terminal LQR: caught by the design, which names its keys.
        ("mpc", "[cascade.inner]\nq = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]", "cascade.inner.q"),
        ("mpc", "[cascade.outer]\nhorizon = 0", "cascade.outer.horizon"),
        ("mpc", "[cascade.inner]\nhorizon = 0", "cascade.inner.horizon"),
        ("mpc", "[cascade.outer]\nmove_block = 0", "cascade.outer.move_block"),
        ("mpc", "[cascade.inner]\nts_s = nan", "cascade.inner.ts_s"),
        ("mpc", "[cascade.inner]\nts_s = 0.0", "cascade.inner.ts_s"),
        ("mpc", "[cascade.outer]\nts_s = -0.02", "cascade.outer.ts_s"),
        ("mpc", "[cascade.estimator]\nforce_walk_m_s2 = 0.0", "cascade.estimator.force_walk_m_s2"),
        ("mpc", "[cascade.estimator]\ntorque_walk_rad_s2 = 0.0", "cascade.estimator.torque_walk_rad_s2"),
        ("mpc", "[cascade.estimator]\nmeas_pos_m = 0.0", "cascade.estimator.meas_pos_m"),
        ("mpc", "[cascade.estimator]\nvel_var_m2_s2 = nan", "cascade.estimator.vel_var_m2_s2"),
        ("mpc", "[cascade.estimator]\npos_var_m2 = -1.0", "cascade.estimator.pos_var_m2"),
        // The mass adaptation with an MPC without integral action (the default's) in a loop.
        ("mpc", "[cascade.estimator]\nmass_adaptation = true", "cascade.estimator.mass_adaptation"),
        ("mpc", "[cascade.outer]\nthrottle_max = 0.1", "cascade.outer.throttle_max"),
        ("mpc", "[cascade.outer]\ntilt_rate_max_deg_s = 0.0", "cascade.outer.tilt_rate_max_deg_s"),
        ("mpc", "[cascade.outer]\ntilt_max_deg = 0.0", "cascade.outer.tilt_max_deg"),
        ("mpc", "[cascade.solver]\nmax_iter = 0", "cascade.solver.max_iter"),
        ("mpc", "[cascade.solver]\ntol_gap = 0.0", "cascade.solver.tol_gap"),
        ("mpc", "[cascade.solver]\ntol_feas = nan", "cascade.solver.tol_feas"),
        // Per-point multipliers of the shared weights (`tune`'s step 3).
        ("mpc", "[cascade.points.hover]\nposition_weight = 0.0", "cascade.points.hover.position_weight"),
        ("lqti", "[cascade.points.transition]\ninput_weight = nan", "cascade.points.transition.input_weight"),
        ("mpc", "[cascade.points.cruise]\ninput_weight = 1e9", "cascade.points.cruise.input_weight"),
        ("mpc", "[cascade.points.hover]\ninput_wieght = 2.0", "input_wieght"),
        // The grid of level points: a spacing within the switch hysteresis, or beyond the branch.
        ("mpc", "[cascade.points]\nlevel_spacing_m_s = 0.5", "cascade.points.level_spacing_m_s"),
        ("lqti", "[cascade.points]\nlevel_spacing_m_s = 20.0", "cascade.points.level_spacing_m_s"),
        ("mpc", "[cascade.points]\nlevel_spacing_m_s = nan", "cascade.points.level_spacing_m_s"),
    ];
    for (i, (law, body, key)) in cases.iter().enumerate() {
        let cfg =
            run_file(&dir, &format!("case{i}.toml"), &format!("scenario = \"fb\"\ncontroller = \"{law}\"\n{body}\n"));
        let o = run_bounded(&["sim", "--config", &cfg, "--out", out]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{law} {body:?}: {err}");
        assert!(err.contains(key), "{law} {body:?}: `{key}` not in: {err}");
    }
    // `run` refuses it too, before a process starts (every stage designs in its check).
    let cfg = run_file(
        &dir,
        "run.toml",
        "scenario = \"fb\"\ncontroller = \"lqti\"\n[cascade.outer]\nq_int = [0.0, 0.0, 0.0]\n",
    );
    let o = run_bounded(&["run", "--config", &cfg, "--out", out]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "run: {err}");
    assert!(err.contains("cascade.outer.q_int"), "run: {err}");
    assert!(!Path::new(out).join("logs").exists(), "no stack was started");
}
