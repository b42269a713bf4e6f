//! The in-process closed loop: stability of every scenario under wind, bounds, determinism.

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use flight::sim::run;
use flight::summary::Summary;
use runfile::{Disturbance, SimConfig};

fn cfg(scenario: Scenario, controller: ControllerKind, disturbance: Disturbance, seed: u64) -> SimConfig {
    SimConfig::new(scenario, controller, disturbance, seed)
}

/// Stable and on its reference: no divergence, every axis within a few metres on average.
fn assert_stable(sc: Scenario, c: ControllerKind, seed: u64) {
    assert_stable_cfg(&cfg(sc, c, Disturbance::Wind, seed));
}

fn assert_stable_cfg(cfg: &SimConfig) {
    let (sc, c, seed) = (cfg.scenario, cfg.controller, cfg.seed);
    let r = run(cfg).unwrap();
    let s = &r.summary;
    assert!(!s.diverged, "{} {c:?} seed {seed} diverged at {:?}", sc.name(), s.diverged_at_s);
    assert_eq!(s.cycles as u64, (sc.duration_s() / 0.01).round() as u64);
    for (k, mae) in ["n", "e", "d"].into_iter().zip([s.mae.n, s.mae.e, s.mae.d]) {
        assert!(mae < 5.0, "{} {c:?} seed {seed}: MAE {k} = {mae} m", sc.name());
    }
    assert!(r.rows.iter().all(|r| r.cmd.is_finite() && r.pos_ned_m.iter().all(|v| v.is_finite())));
}

#[test]
fn every_scenario_stays_stable_under_wind_with_the_mpc() {
    for sc in Scenario::COMPARED {
        assert_stable(sc, ControllerKind::Mpc, 7);
    }
}

#[test]
fn every_scenario_but_ltoh_stays_stable_under_wind_with_the_lqti() {
    // The paper's LQTI (level trims, no feedforward) loses ltoh on 2 of 8 turbulence seeds (6 and
    // 7): it saturates the elevator during the deceleration at the post-stall trims, where the
    // MPC's constraint handling holds. With the reference feedforward the LQTI also loses the
    // autonomous mission's climb on seed 7 (throttle on its ceiling, elevator cycling between its
    // limits from t = 9 s). Reported in docs/control.md and the issue; not hidden behind a lucky seed.
    for sc in Scenario::COMPARED.into_iter().filter(|s| *s != Scenario::Ltoh) {
        let mut c = cfg(sc, ControllerKind::Lqti, Disturbance::Wind, 7);
        c.cascade.feedforward = false;
        assert_stable_cfg(&c);
        if sc != Scenario::Autonomous {
            assert_stable(sc, ControllerKind::Lqti, 7);
        }
    }
}

#[test]
fn the_mpc_never_violates_its_input_and_rate_bounds() {
    for sc in [Scenario::Fb, Scenario::Adh, Scenario::FbPaper, Scenario::Htol, Scenario::Ltoh] {
        let r = run(&cfg(sc, ControllerKind::Mpc, Disturbance::Wind, 3)).unwrap();
        let v = r.summary.max_constraint_violation;
        assert!(v <= 1e-9, "{}: violation {v}", sc.name());
        let s = &r.summary.solver;
        assert_eq!((s.inner.failures, s.outer.failures), (0, 0), "{}", sc.name());
        // fb-paper is a stress case: it need not track, but it must not crash or emit NaN.
        assert!(r.rows.iter().all(|r| r.cmd.is_finite()));
    }
}

#[test]
fn the_committed_mpc_with_its_integrators_keeps_its_bounds_across_the_switches() {
    // The committed tuning's MPC carries an integrator in both loops (since 2026-12-21; the position
    // loop's alone before), handed over at every switch of operating point: the applied moves keep
    // the box and rate bounds through htol's and ltoh's switches.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tuning/mpc.toml");
    let tuned = SimConfig::from_toml_file(&dir).unwrap();
    assert!(tuned.cascade.outer.mpc_integral && tuned.cascade.inner.mpc_integral);
    for sc in [Scenario::Htol, Scenario::Ltoh] {
        let mut c = cfg(sc, ControllerKind::Mpc, Disturbance::Wind, 3);
        c.cascade = tuned.cascade.clone();
        let r = run(&c).unwrap();
        let s = &r.summary;
        assert!(s.schedule.switches >= 5, "{}: {:?}", sc.name(), s.schedule);
        assert!(s.max_constraint_violation <= 1e-9, "{}: violation {}", sc.name(), s.max_constraint_violation);
        assert!(!s.diverged && r.rows.iter().all(|r| r.cmd.is_finite()), "{}", sc.name());
    }
}

#[test]
fn the_transition_scenarios_switch_operating_points_and_reach_level_flight() {
    for c in [ControllerKind::Mpc, ControllerKind::Lqti] {
        let r = run(&cfg(Scenario::Htol, c, Disturbance::Wind, 2)).unwrap();
        let s = &r.summary;
        assert!(s.schedule.switches >= 5, "{c:?}: {:?}", s.schedule);
        let last = r.rows.last().unwrap();
        assert!(last.trim_speed_m_s > 14.9, "{c:?}: ends at {} m/s", last.trim_speed_m_s);
        // At 15 m/s, still on the reference: within 3 m in the last second.
        for row in &r.rows[r.rows.len() - 100..] {
            let e = (row.pos_ned_m - row.ref_ned_m).norm();
            assert!(e < 3.0, "{c:?}: {e} m at t = {}", row.t_s);
        }
    }
}

#[test]
fn the_autonomous_mission_takes_off_reaches_the_landing_site_and_touches_down() {
    // Seed 1 is the shipped run file's. The MPC lands upright on all 64 wind seeds 1-64 (seed 1:
    // 1.1 m from the site); docs/control.md. The LQTI with the feedforward lost the climb on seed
    // 1 (vanes cycling between their limits from 7-10 s, a crash at 16.5 s) while the loops flew
    // the hover point's model in the climb; with the vertical points (docs/control.md, Gain
    // schedule) it flies and lands there too (1.5 m largest position error): asserted so that a
    // change in it shows.
    let r = run(&cfg(Scenario::Autonomous, ControllerKind::Mpc, Disturbance::Wind, 1)).unwrap();
    let first = r.rows.first().unwrap();
    let last = r.rows.last().unwrap();
    assert!(first.pos_ned_m.norm() < 0.05, "starts at {:?}", first.pos_ned_m);
    assert!(r.summary.landed_at_s.is_some(), "never touched down");
    assert!(r.rows.iter().any(|row| row.pos_ned_m.z < -25.0), "did not climb");
    let site = nalgebra::Vector3::new(0.0, -50.0, last.pos_ned_m.z);
    assert!((last.pos_ned_m - site).norm() < 3.0, "ends at {:?}", last.pos_ned_m);
    assert!(last.pos_ned_m.z.abs() < 0.02, "is not standing on the ground: z = {}", last.pos_ned_m.z);
    assert!(r.summary.outcome.passed, "{:?}", r.summary.outcome.failures);

    let r = run(&cfg(Scenario::Autonomous, ControllerKind::Lqti, Disturbance::Wind, 1)).unwrap();
    assert!(r.summary.landed_at_s.is_some(), "the LQTI never touched down");
    assert!(r.summary.outcome.passed, "the LQTI on seed 1: {:?}", r.summary.outcome.failures);
}

#[test]
fn in_still_air_the_autonomous_mission_lands_upright_on_its_site_with_both_laws() {
    for c in [ControllerKind::Mpc, ControllerKind::Lqti] {
        for seed in [1, 2] {
            let r = run(&cfg(Scenario::Autonomous, c, Disturbance::None, seed)).unwrap();
            let last = r.rows.last().unwrap();
            let site = nalgebra::Vector3::new(0.0, -50.0, 0.0);
            assert!((last.pos_ned_m - site).norm() < 0.1, "{c:?} seed {seed} ends at {:?}", last.pos_ned_m);
            assert!(!last.armed, "{c:?} seed {seed} did not disarm");
            // A nominal flight passes its outcome criteria, with the touchdown measured.
            let o = &r.summary.outcome;
            assert!(o.passed, "{c:?} seed {seed}: {:?}", o.failures);
            let td = o.touchdown.expect("a touchdown");
            assert!(td.vertical_speed_m_s.abs() < 0.5, "{c:?} seed {seed}: {o:?}");
            assert!(td.tilt_deg < 5.0, "{c:?} seed {seed}: {o:?}");
        }
    }
}

#[test]
fn the_vehicle_never_goes_through_the_ground() {
    // Whatever happens at touchdown, the contacts hold the CG above the ground plane.
    for seed in [2, 4] {
        let r = run(&cfg(Scenario::Autonomous, ControllerKind::Mpc, Disturbance::Wind, seed)).unwrap();
        let lowest = r.rows.iter().map(|row| row.pos_ned_m.z).fold(f64::NEG_INFINITY, f64::max);
        assert!(lowest < 0.4, "seed {seed}: CG at z = {lowest}, the ground plane is at 0.4");
    }
}

#[test]
fn the_same_seed_gives_an_identical_flight_log_and_another_seed_does_not() {
    let a = run(&cfg(Scenario::Pirouette, ControllerKind::Mpc, Disturbance::WindUncertainty, 42)).unwrap();
    let b = run(&cfg(Scenario::Pirouette, ControllerKind::Mpc, Disturbance::WindUncertainty, 42)).unwrap();
    assert_eq!(a.flight_csv(), b.flight_csv());
    assert_eq!(a.summary.mse, b.summary.mse);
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
    let o = &s["outcome"];
    assert_eq!(o["passed"], true, "{o}");
    assert!(o["failures"].as_array().unwrap().is_empty());
    for k in ["max_position_error_m", "max_attitude_error_deg", "max_ground_tilt_deg", "solver_failures"] {
        assert!(o[k].is_number(), "outcome.{k}");
    }
    for a in ["throttle", "aileron", "elevator", "rudder"] {
        assert!(o["time_on_bounds_s"][a].is_number(), "outcome.time_on_bounds_s.{a}");
    }
    assert!(o["touchdown"].is_null(), "slf does not land");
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
    // The file reads back into the type that wrote it, value for value.
    assert_eq!(Summary::read(&dir.join("summary.json")).unwrap(), r.summary);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_summary_with_a_key_missing_or_renamed_is_an_error_naming_the_file_and_the_key() {
    let dir = std::env::temp_dir().join(format!("dfuav-summary-keys-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut c = cfg(Scenario::Hover, ControllerKind::Lqti, Disturbance::None, 1);
    c.duration_s = Some(0.5);
    let r = run(&c).unwrap();
    let full: serde_json::Value = serde_json::from_str(&r.summary.to_json().unwrap()).unwrap();
    // Every key of the document, nested ones too (an `Option` key included: absent is not null).
    let mut paths: Vec<Vec<String>> = Vec::new();
    fn walk(v: &serde_json::Value, at: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
        if let Some(o) = v.as_object() {
            for (k, v) in o {
                at.push(k.clone());
                out.push(at.clone());
                walk(v, at, out);
                at.pop();
            }
        }
    }
    walk(&full, &mut Vec::new(), &mut paths);
    assert!(paths.len() > 60, "{} keys", paths.len());
    for path in &paths {
        for rename in [false, true] {
            let mut doc = full.clone();
            let (last, parents) = path.split_last().unwrap();
            let mut o = &mut doc;
            for p in parents {
                o = &mut o[p.as_str()];
            }
            let v = o.as_object_mut().unwrap().remove(last).unwrap();
            if rename {
                o.as_object_mut().unwrap().insert(format!("{last}_renamed"), v);
            }
            let file = dir.join("summary.json");
            std::fs::write(&file, serde_json::to_string_pretty(&doc).unwrap()).unwrap();
            let e = format!("{:#}", Summary::read(&file).unwrap_err());
            assert!(e.contains(&file.display().to_string()), "{path:?}: {e}");
            assert!(e.contains(&format!("`{last}`")), "{path:?} (renamed: {rename}): the error names the key: {e}");
        }
    }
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

#[test]
fn an_input_delay_of_h_cycles_separates_command_and_effect_by_exactly_h_rows() {
    for h in [0usize, 1, 3, 5] {
        let mut c = cfg(Scenario::Arbitrary, ControllerKind::Mpc, Disturbance::None, 2);
        c.inject.input_delay_cycles = Some(h);
        let r = run(&c).unwrap();
        assert!(!r.summary.diverged, "h = {h}");
        for k in h..r.rows.len() {
            assert_eq!(r.rows[k].effective, r.rows[k - h].cmd, "h = {h}: row {k}");
        }
        if h > 0 {
            // Before the first command arrives the actuators hold their initial (trim) input.
            assert_ne!(r.rows[h - 1].effective, r.rows[0].cmd, "h = {h}");
        }
        assert!(
            r.flight_csv()
                .lines()
                .next()
                .unwrap()
                .ends_with("eff_throttle,eff_aileron_rad,eff_elevator_rad,eff_rudder_rad,control")
        );
    }
}

/// `[cascade.points]` (issue 12, item 4): a class's multipliers change the flights that use its
/// points and no other; the transition points, retuned, still switch and reach level flight.
#[test]
fn per_point_multipliers_change_only_the_points_of_their_class() {
    use dfuav::schedule::WeightScale;
    let flown = |sc: Scenario, c: ControllerKind, w: Option<(&str, WeightScale)>| {
        let mut k = cfg(sc, c, Disturbance::Wind, 3);
        k.duration_s = Some(6.0);
        if let Some((class, w)) = w {
            match class {
                "hover" => k.cascade.points.hover = w,
                "transition" => k.cascade.points.transition = w,
                _ => k.cascade.points.cruise = w,
            }
        }
        run(&k).unwrap().rows
    };
    let double = WeightScale { position_weight: 2.0, input_weight: 0.5 };
    for c in [ControllerKind::Mpc, ControllerKind::Lqti] {
        // fb flies the hover point only; slf the cruise point only.
        let same = |a: &[flight::sim::FlightRow], b: &[flight::sim::FlightRow]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.cmd == y.cmd && x.pos_ned_m == y.pos_ned_m)
        };
        let fb = flown(Scenario::Fb, c, None);
        assert!(!same(&fb, &flown(Scenario::Fb, c, Some(("hover", double)))), "{c:?}: hover multipliers did nothing");
        assert!(same(&fb, &flown(Scenario::Fb, c, Some(("transition", double)))), "{c:?}: fb moved with transition");
        assert!(same(&fb, &flown(Scenario::Fb, c, Some(("cruise", double)))), "{c:?}: fb moved with cruise");
        let slf = flown(Scenario::Slf, c, None);
        assert!(same(&slf, &flown(Scenario::Slf, c, Some(("hover", double)))), "{c:?}: slf moved with hover");
        assert!(!same(&slf, &flown(Scenario::Slf, c, Some(("cruise", double)))), "{c:?}: cruise did nothing");
        // Unit multipliers written out are the default, bit for bit.
        assert!(same(&fb, &flown(Scenario::Fb, c, Some(("hover", WeightScale::default())))));
    }
    // The largest change of each command from one cycle to the next (throttle, aileron, elevator, rudder).
    let steps = |rows: &[flight::sim::FlightRow]| -> [f64; 4] {
        let mut m = [0.0f64; 4];
        for w in rows.windows(2) {
            let (a, b) = (w[0].cmd.to_vector(), w[1].cmd.to_vector());
            for i in 0..4 {
                m[i] = m[i].max((a[i] - b[i]).abs());
            }
        }
        m
    };
    for c in [ControllerKind::Mpc, ControllerKind::Lqti] {
        let shared = run(&cfg(Scenario::Htol, c, Disturbance::Wind, 2)).unwrap();
        let mut k = cfg(Scenario::Htol, c, Disturbance::Wind, 2);
        k.cascade.points.transition = double;
        let r = run(&k).unwrap();
        assert!(r.summary.schedule.switches >= 5, "{c:?}: {:?}", r.summary.schedule);
        // The switches between points designed with different weights stay bumpless: no command
        // steps more from one cycle to the next than with one set of weights (the trim moves the
        // commands too, so the bound is the shared-weights flight's own, with a margin).
        let (a, b) = (steps(&shared.rows), steps(&r.rows));
        for i in 0..4 {
            assert!(b[i] <= 1.5 * a[i] + 1e-3, "{c:?}: input {i} steps {} against {} with shared weights", b[i], a[i]);
        }
        for row in &r.rows[r.rows.len() - 100..] {
            let e = (row.pos_ned_m - row.ref_ned_m).norm();
            assert!(e < 3.0, "{c:?}: {e} m at t = {}", row.t_s);
        }
    }
}

/// `cascade.points.level_spacing_m_s`: the estimator, both loops and the recorder build their
/// points on the run's grid; a finer grid switches more often, stays bumpless and flies htol.
#[test]
fn the_operating_points_lie_on_the_runs_grid() {
    for c in [ControllerKind::Mpc, ControllerKind::Lqti] {
        let default = run(&cfg(Scenario::Htol, c, Disturbance::Wind, 2)).unwrap().summary;
        assert_eq!(default.schedule.operating_points_m_s.len(), 8, "{c:?}: {:?}", default.schedule);
        let mut k = cfg(Scenario::Htol, c, Disturbance::Wind, 2);
        k.cascade.points.level_spacing_m_s = 1.25;
        let fine = run(&k).unwrap().summary;
        assert_eq!(fine.schedule.operating_points_m_s.len(), 15, "{c:?}: {:?}", fine.schedule);
        assert!(fine.schedule.switches > default.schedule.switches, "{c:?}: {:?}", fine.schedule);
        assert!(fine.outcome.passed, "{c:?}: {:?}", fine.outcome.failures);
        assert!(fine.max_constraint_violation <= 1e-9, "{c:?}: {}", fine.max_constraint_violation);
    }
}

#[test]
fn the_mpc_keeps_its_attitude_through_the_level_deceleration_by_its_vane_authority() {
    // ltoh in still air asks more elevator than the vanes hold (docs/control.md, Scenarios). With
    // the attitude loop's steady vane need bounded along its horizon the MPC trades position for
    // authority (it climbs a few metres) and keeps its attitude; without the bounds it loses it,
    // and so does the LQTI, which has no such rows.
    let level = |c: ControllerKind, vane_authority: f64| {
        let mut k = cfg(Scenario::Ltoh, c, Disturbance::None, 1);
        k.cascade.outer.vane_authority = vane_authority;
        run(&k).unwrap().summary
    };
    let with = level(ControllerKind::Mpc, 0.95);
    assert!(with.outcome.max_attitude_error_deg < 30.0, "{}", with.outcome.max_attitude_error_deg);
    assert!(with.max_constraint_violation <= 1e-9, "violation {}", with.max_constraint_violation);
    for (c, va) in [(ControllerKind::Mpc, 0.0), (ControllerKind::Lqti, 0.95)] {
        let s = level(c, va);
        assert!(s.outcome.max_attitude_error_deg > 30.0, "{c:?} at {va}: {}", s.outcome.max_attitude_error_deg);
    }
}

#[test]
fn the_rotations_vane_need_in_the_mpcs_bounds_keeps_the_attitude_the_steady_need_alone_loses() {
    // Wind ltoh seed 22, default tuning (no measured bias): with the steady vane need alone bounded the MPC plans
    // tilt changes whose rotation the elevator cannot start, and the attitude error passes 30°;
    // with the rotation's need in the same rows it stays below 10°. In still air the rotation
    // halves the largest attitude error (15.3° → 6.5°).
    let fly = |d: Disturbance, seed: u64, rotation: bool| {
        let mut k = cfg(Scenario::Ltoh, ControllerKind::Mpc, d, seed);
        k.cascade.outer.vane_rotation = rotation;
        // The rotation alone: without the measured bias, which takes up part of what it misses.
        k.cascade.outer.vane_bias_tau_s = 0.0;
        run(&k).unwrap().summary
    };
    let (with, without) = (fly(Disturbance::Wind, 22, true), fly(Disturbance::Wind, 22, false));
    assert!(with.outcome.max_attitude_error_deg < 10.0, "with {}", with.outcome.max_attitude_error_deg);
    assert!(without.outcome.max_attitude_error_deg > 30.0, "without {}", without.outcome.max_attitude_error_deg);
    assert!(with.max_constraint_violation <= 1e-9, "violation {}", with.max_constraint_violation);
    let (with, without) = (fly(Disturbance::None, 1, true), fly(Disturbance::None, 1, false));
    assert!(
        with.outcome.max_attitude_error_deg < 0.5 * without.outcome.max_attitude_error_deg,
        "still air: {} with, {} without",
        with.outcome.max_attitude_error_deg,
        without.outcome.max_attitude_error_deg
    );
}

#[test]
fn the_vane_needs_measured_bias_turns_a_flight_on_the_elevators_bound_into_a_pass() {
    // Wind ltoh seed 22, default tuning: with the modelled need alone (steady and rotation) the
    // elevator rides its bound for more than 80 % of 2 s with the attitude held, and the flight
    // fails on it; with the attitude loop's command beyond its target (its integral share: what
    // the model misses in this air) filtered into the bounds, the plan leaves the margin and passes.
    let fly = |tau: f64| {
        let mut k = cfg(Scenario::Ltoh, ControllerKind::Mpc, Disturbance::Wind, 22);
        k.cascade.outer.vane_bias_tau_s = tau;
        run(&k).unwrap().summary
    };
    let without = fly(0.0);
    assert!(!without.outcome.passed, "without the bias the flight passed");
    assert!(
        without.outcome.failures.iter().all(|f| f.reason == flight::summary::FailureReason::ActuatorSaturated),
        "{:?}",
        without.outcome.failures
    );
    let with = fly(mpc_outer::VANE_BIAS_TAU_S);
    assert!(with.outcome.passed, "{:?}", with.outcome.failures);
    assert!(with.max_constraint_violation <= 1e-9, "violation {}", with.max_constraint_violation);
}

/// ltoh's level deceleration asks more of the elevator than the nominal airframe has between 13
/// and 9 m/s: in still air the LQTI and the MPC without its vane authority fail it (the elevator on
/// its bound; the LQTI's attitude error past the criterion). Climbing 10 m over the same
/// deceleration (`ltoh-climb`) turns the relative wind up at the duct, as the wind set's downdraft
/// does, and both laws fly it (docs/control.md, Scenarios). The MPC with its vane authority (the
/// default: steady need, rotation and measured bias within the margin) flies the level one too, by
/// planning within the elevator's margin and lagging the reference within the error bound.
#[test]
fn a_climbing_deceleration_is_flown_in_still_air_where_the_level_one_is_not() {
    for c in [ControllerKind::Mpc, ControllerKind::Lqti] {
        let mut level = cfg(Scenario::Ltoh, c, Disturbance::None, 1);
        level.cascade.outer.vane_authority = 0.0;
        let level = run(&level).unwrap().summary;
        assert!(!level.outcome.passed, "{c:?}: the level ltoh passed in still air");
        let climb = run(&cfg(Scenario::LtohClimb, c, Disturbance::None, 1)).unwrap().summary;
        assert!(climb.outcome.passed, "{c:?}: {:?}", climb.outcome.failures);
        assert!(climb.position_mse() < 0.1, "{c:?}: position MSE {} m²", climb.position_mse());
    }
    let level = run(&cfg(Scenario::Ltoh, ControllerKind::Mpc, Disturbance::None, 1)).unwrap().summary;
    assert!(level.outcome.passed, "the MPC with its vane authority: {:?}", level.outcome.failures);
    assert!(level.outcome.max_position_error_m > 1.0, "it lags: {} m", level.outcome.max_position_error_m);
}
