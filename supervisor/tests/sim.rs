//! The in-process closed loop: stability of every scenario under wind, bounds, determinism.

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use supervisor::sim::{Disturbance, SimConfig, run};

fn cfg(scenario: Scenario, controller: ControllerKind, disturbance: Disturbance, seed: u64) -> SimConfig {
    SimConfig::new(scenario, controller, disturbance, seed)
}

#[test]
fn every_scenario_stays_stable_under_wind_with_both_controllers() {
    for sc in Scenario::COMPARED {
        for c in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let r = run(&cfg(sc, c, Disturbance::Wind, 7)).unwrap();
            let s = &r.summary;
            assert_eq!(s["diverged"], false, "{} {c:?} diverged at {}", sc.name(), s["diverged_at_s"]);
            assert_eq!(s["cycles"].as_u64().unwrap(), (sc.duration_s() / 0.01).round() as u64);
            // Stable and on its reference: the worst axis stays within a few metres on average.
            for k in ["n", "e", "d"] {
                let mae = s["mae"][k].as_f64().unwrap();
                assert!(mae < 5.0, "{} {c:?}: MAE {k} = {mae} m", sc.name());
            }
            for r in &r.rows {
                assert!(r.cmd.is_finite() && r.pos_ned_m.iter().all(|v| v.is_finite()));
            }
        }
    }
}

#[test]
fn the_mpc_never_violates_its_input_and_rate_bounds() {
    for sc in [Scenario::Fb, Scenario::Adh, Scenario::FbPaper] {
        let r = run(&cfg(sc, ControllerKind::Mpc, Disturbance::Wind, 3)).unwrap();
        let v = r.summary["max_constraint_violation"].as_f64().unwrap();
        assert!(v <= 1e-9, "{}: violation {v}", sc.name());
        // fb-paper is a stress case: it need not track, but it must not crash or emit NaN.
        assert!(r.rows.iter().all(|r| r.cmd.is_finite()));
    }
}

#[test]
fn the_same_seed_gives_an_identical_flight_log_and_another_seed_does_not() {
    let a = run(&cfg(Scenario::Pirouette, ControllerKind::Mpc, Disturbance::WindUncertainty, 42)).unwrap();
    let b = run(&cfg(Scenario::Pirouette, ControllerKind::Mpc, Disturbance::WindUncertainty, 42)).unwrap();
    assert_eq!(a.flight_csv(), b.flight_csv());
    assert_eq!(a.summary["mse"], b.summary["mse"]);
    let c = run(&cfg(Scenario::Pirouette, ControllerKind::Mpc, Disturbance::WindUncertainty, 43)).unwrap();
    assert_ne!(a.flight_csv(), c.flight_csv());
}

#[test]
fn the_run_directory_holds_the_documented_files_and_summary_keys() {
    let dir = std::env::temp_dir().join(format!("dfuav-sim-{}", std::process::id()));
    let r = run(&cfg(Scenario::Slf, ControllerKind::Lqti, Disturbance::None, 1)).unwrap();
    r.write(&dir).unwrap();
    for f in ["config.toml", "flight.csv", "summary.json", "summary.md"] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    for k in ["scenario", "controller", "disturbance", "seed", "duration_s", "cycles", "max_constraint_violation"] {
        assert!(!s[k].is_null(), "summary.json lacks {k}");
    }
    for k in ["n", "e", "d", "phi", "theta", "psi"] {
        assert!(s["mse"][k].is_number() && s["mae"][k].is_number(), "mse/mae lack {k}");
    }
    assert_eq!(s["input_total_variation"].as_array().unwrap().len(), 4);
    for lp in ["inner", "outer"] {
        for k in ["p50_us", "p99_us", "max_us", "iterations_p50", "failures"] {
            assert!(s["solver"][lp][k].is_number(), "solver.{lp}.{k}");
        }
    }
    // The resolved config parses back as TOML and names the run.
    let c: toml::Value = toml::from_str(&std::fs::read_to_string(dir.join("config.toml")).unwrap()).unwrap();
    assert_eq!(c["scenario"].as_str(), Some("slf"));
    let csv = std::fs::read_to_string(dir.join("flight.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + s["cycles"].as_u64().unwrap() as usize);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn every_shipped_run_file_parses_and_names_its_scenario() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().and_then(|x| x.to_str()) != Some("toml") {
            continue;
        }
        let c = SimConfig::from_toml_file(&p).unwrap_or_else(|e| panic!("{}: {e:#}", p.display()));
        assert_eq!(format!("{}.toml", c.scenario.name()), p.file_name().unwrap().to_str().unwrap());
        n += 1;
    }
    assert_eq!(n, Scenario::ALL.len(), "one run file per scenario");
}

#[test]
fn a_run_s_config_toml_repeats_the_run_bit_for_bit() {
    let dir = std::env::temp_dir().join(format!("dfuav-rerun-{}", std::process::id()));
    let a = run(&cfg(Scenario::Adh, ControllerKind::Lqti, Disturbance::WindUncertainty, 9)).unwrap();
    a.write(&dir).unwrap();
    let again = SimConfig::from_toml_file(&dir.join("config.toml")).unwrap();
    assert_eq!(again, a.config);
    let b = run(&again).unwrap();
    assert_eq!(a.flight_csv(), b.flight_csv());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_run_file_with_an_unknown_key_or_a_bad_value_is_refused_by_name() {
    let dir = std::env::temp_dir().join(format!("dfuav-badrun-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("bad.toml");
    std::fs::write(&f, "scenario = \"fb\"\nsead = 3\n").unwrap();
    let e = format!("{:#}", SimConfig::from_toml_file(&f).unwrap_err());
    assert!(e.contains("sead"), "{e}");
    std::fs::write(&f, "scenario = \"loop\"\n").unwrap();
    let e = format!("{:#}", SimConfig::from_toml_file(&f).unwrap_err());
    assert!(e.contains("loop"), "{e}");
    std::fs::write(&f, "scenario = \"fb\"\n[vehicle]\nmass_kg = -2.0\n").unwrap();
    let e = format!("{:#}", SimConfig::from_toml_file(&f).unwrap_err());
    assert!(e.contains("mass_kg") && e.contains("-2"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
