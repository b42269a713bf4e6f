//! The command line as a user meets it: outputs that parse, and bad input that fails clearly.

use std::process::{Command, Output};

fn dfuav_stack(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dfuav-stack")).args(args).output().expect("the binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn models_json_is_complete_and_exact_for_every_mode() {
    for mode in ["hover", "transition", "cruise"] {
        let o = dfuav_stack(&["models", "--mode", mode, "--format", "json", "--ts-s", "0.01"]);
        assert!(o.status.success(), "{mode}: {}", stderr(&o));
        let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(doc["mode"], mode);
        assert_eq!(doc["controllability"]["rank"], 12, "{mode}");
        assert_eq!(doc["A"].as_array().unwrap().len(), 12);
        assert_eq!(doc["B"][0].as_array().unwrap().len(), 4);
        assert_eq!(doc["state_names"].as_array().unwrap().len(), 12);
        assert_eq!(doc["input_names"][0], "throttle");
        assert!(doc["trim"]["residual"].as_f64().unwrap() < 1e-9);
        assert_eq!(doc["discrete_zoh"]["Ad"].as_array().unwrap().len(), 12);
        // Full precision: the JSON number is the f64 the library computed.
        let v = dfuav::Vehicle::nominal();
        let t = dfuav::trim::trim_mode(&v, mode.parse().unwrap()).unwrap();
        let m = dfuav::linear::linearise(&v, &t);
        assert_eq!(doc["A"][3][7].as_f64().unwrap().to_bits(), m.A[(3, 7)].to_bits());
        assert_eq!(doc["trim"]["inputs"]["throttle"].as_f64().unwrap().to_bits(), t.inputs.throttle.to_bits());
    }
}

#[test]
fn hover_trim_from_the_cli_has_thrust_equal_to_the_weight() {
    let o = dfuav_stack(&["models", "--mode", "hover", "--format", "json"]);
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let thr = doc["trim"]["inputs"]["throttle"].as_f64().unwrap();
    let p = &doc["vehicle"];
    let weight = p["mass_kg"].as_f64().unwrap() * p["gravity_m_s2"].as_f64().unwrap();
    assert!((thr * p["max_thrust_n"].as_f64().unwrap() - weight).abs() < 1e-9);
}

#[test]
fn a_vehicle_file_with_a_bad_value_fails_with_exit_2_naming_field_and_value() {
    let dir = std::env::temp_dir().join(format!("dfuav-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("bad.toml");
    std::fs::write(&f, "mass_kg = -1.0\n[actuators]\nvane_limit_deg = 90.0\n").unwrap();
    let o = dfuav_stack(&["models", "--vehicle", f.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(e.contains("`mass_kg` = -1") && e.contains("`actuators.vane_limit_deg` = 90"), "{e}");
    std::fs::write(&f, "mass = 4.8\n").unwrap();
    let o = dfuav_stack(&["models", "--vehicle", f.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("mass"), "{}", stderr(&o));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn unknown_mode_and_missing_file_fail_with_exit_2() {
    let o = dfuav_stack(&["models", "--mode", "glide"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("hover, transition, cruise"), "{}", stderr(&o));
    let o = dfuav_stack(&["models", "--vehicle", "/nonexistent/v.toml"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/nonexistent/v.toml"));
    let o = dfuav_stack(&["models", "--ts-s", "nan"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--ts-s"), "{}", stderr(&o));
}

#[test]
fn trims_table_reports_the_speed_folds() {
    let o = dfuav_stack(&["trims", "--format", "json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let folds = doc["speed_folds"].as_array().unwrap();
    assert_eq!(folds.len(), 2, "{folds:?}");
    assert!(folds[0]["speed_m_s"].as_f64().unwrap() > folds[1]["speed_m_s"].as_f64().unwrap());
    let pts = doc["points"].as_array().unwrap();
    assert_eq!(pts[0]["speed_m_s"], 0.0);
    assert!(pts.iter().all(|p| p["decel_max_m_s2"].as_f64().is_some_and(|a| a >= 0.0)));
    let quickest = &doc["quickest_level_transition_s"];
    assert!(quickest["slowing_down"].as_f64().unwrap() > quickest["speeding_up"].as_f64().unwrap());
}

#[test]
fn sim_with_an_unknown_scenario_or_a_missing_run_file_fails_with_exit_2() {
    let o = dfuav_stack(&["sim", "--scenario", "loop"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("autonomous"), "{}", stderr(&o));
    let o = dfuav_stack(&["sim", "--config", "/nonexistent/run.toml"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/nonexistent/run.toml"), "{}", stderr(&o));
}

#[test]
fn sim_writes_its_run_directory_and_says_where() {
    let dir = std::env::temp_dir().join(format!("dfuav-cli-sim-{}", std::process::id()));
    let o = dfuav_stack(&["sim", "--scenario", "pirouette", "--controller", "lqti", "--out", dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains(&format!("results in {}", dir.display())), "{out}");
    for f in
        ["config.toml", "flight.csv", "summary.json", "summary.md", "figures/tracking_ned.png", "figures/path_3d.png"]
    {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
