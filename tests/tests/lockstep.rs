//! The multi-process stack in lockstep: identical to `sim`, complete on every topic, isolated by run id.

use std::path::Path;

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use flight::sim;
use runfile::Disturbance;
use stack_tests::{EQUIVALENCE_SCENARIOS, config, deterministic_summary, fly_stack, scratch_in};

const EXE: &str = env!("CARGO_BIN_EXE_dfuav-stack-it");

fn scratch(name: &str) -> std::path::PathBuf {
    scratch_in(Path::new(env!("CARGO_TARGET_TMPDIR")), name)
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Nothing of stack `run_id` is left: no service, no node.
fn assert_gone(run_id: &str) {
    let left: Vec<_> = bus::port::list_live().unwrap().into_iter().filter(|t| t.run_id == run_id).collect();
    assert!(left.is_empty(), "services of {run_id} left after the run: {left:?}");
    assert_eq!(supervisor::stack::live_nodes(run_id).unwrap(), 0, "nodes of {run_id} left");
}

fn assert_equivalent(cfg: &runfile::SimConfig, run_id: &str) {
    let dir = scratch(run_id);
    let (stack, report) = fly_stack(cfg, Path::new(EXE), run_id, &dir.join("stack"));
    let inproc = sim::run(cfg).unwrap();
    inproc.write(&dir.join("sim")).unwrap();
    let what = format!("{} {:?} {}", cfg.scenario.name(), cfg.controller, cfg.disturbance.name());
    assert_eq!(report.cycles as usize, inproc.rows.len(), "{what}: cycles");
    assert!(stack.rows == inproc.rows, "{what}: the stack's rows differ from sim's");
    for f in ["flight.csv", "config.toml"] {
        assert!(read(&dir.join("stack").join(f)) == read(&dir.join("sim").join(f)), "{what}: {f} differs");
    }
    assert_eq!(deterministic_summary(&stack.summary), deterministic_summary(&inproc.summary), "{what}: summary");
    assert_gone(run_id);
    println!("{what}: {} cycles identical; stack {:.0} cycles/s", report.cycles, report.cycles_per_s);
}

#[test]
fn lockstep_reproduces_sim_bit_for_bit_with_both_laws() {
    for sc in EQUIVALENCE_SCENARIOS {
        for c in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let run_id = format!("eq-{}-{c:?}", sc.name());
            assert_equivalent(&config(sc, c, Disturbance::Wind, 3), &run_id);
        }
    }
}

#[test]
fn lockstep_reproduces_sim_with_delays_and_uncertainty() {
    // Input delay 2 cycles (compensated by prediction), state delay 1, ±30 % parameters.
    assert_equivalent(&config(Scenario::Arbitrary, ControllerKind::Mpc, Disturbance::WindUncertainty, 5), "eq-wu");
}

#[test]
fn lockstep_reproduces_sim_with_the_estimator_adapting_its_mass() {
    // Seed 2 of the uncertainty set draws a vehicle of 1.23 × the nominal mass: in hover the
    // estimator moves to its 1.2 design (the test of `flight::cascade`), in every process as in sim.
    let mut cfg = config(Scenario::Hover, ControllerKind::Lqti, Disturbance::WindUncertainty, 2);
    cfg.cascade.estimator.mass_adaptation = true;
    let (truth, _) = cfg.plant_config().true_vehicle().unwrap();
    assert!(truth.params().mass_kg > 1.15 * cfg.vehicle.mass_kg, "the draw is heavy enough to switch design");
    assert_equivalent(&cfg, "eq-mass");
}

#[test]
fn a_whole_mission_has_no_sequence_gap_on_any_topic_and_five_live_processes() {
    let run_id = "mission-gaps";
    let cfg = config(Scenario::Autonomous, ControllerKind::Mpc, Disturbance::Wind, 1);
    let (result, report) = fly_stack(&cfg, Path::new(EXE), run_id, &scratch(run_id));
    assert_eq!(report.processes, 5, "supervisor + 4 roles alive once connected");
    let cycles = report.cycles;
    assert_eq!(cycles as usize, result.rows.len());
    assert!(result.rows.iter().any(|r| !r.armed), "the mission ends landed and disarmed");
    for (topic, t) in &report.topics {
        for (k, v) in [
            ("gaps", t.gaps),
            ("not_finite", t.not_finite),
            ("out_of_range", t.out_of_range),
            ("out_of_sequence", t.out_of_sequence),
        ] {
            assert_eq!(v, 0, "{topic}: {k} = {v}");
        }
        // Three statuses per cycle (estimator, both loops) plus the four start-up announcements
        // and the four processes' word that they absorbed their warm-ups.
        let want = if topic == "status" { 3 * cycles + 8 } else { cycles };
        assert_eq!(t.received, want, "{topic}: received");
        // One warm-up per publisher: two on actuator_cmd (the attitude loop, the fallback).
        let warm_ups = match topic.as_str() {
            "status" => 0,
            "actuator_cmd" => 2,
            _ => 1,
        };
        assert_eq!(t.warm_ups, warm_ups, "{topic}: warm-ups absorbed");
    }
    for (role, exit) in &report.exits {
        assert_eq!(exit, "exit status: 0", "{role}");
    }
    assert_gone(run_id);
}

#[test]
fn two_stacks_at_once_do_not_see_each_other() {
    let a = config(Scenario::Arbitrary, ControllerKind::Mpc, Disturbance::Wind, 11);
    let b = config(Scenario::Arbitrary, ControllerKind::Lqti, Disturbance::Wind, 12);
    let (da, db) = (scratch("iso-a"), scratch("iso-b"));
    let (ra, rb) = std::thread::scope(|s| {
        let ha = s.spawn(|| fly_stack(&a, Path::new(EXE), "iso-a", &da));
        let hb = s.spawn(|| fly_stack(&b, Path::new(EXE), "iso-b", &db));
        (ha.join().unwrap(), hb.join().unwrap())
    });
    for ((result, report), cfg) in [(ra, &a), (rb, &b)] {
        // A message of the other stack would break the sequence, the cycle order or the flight.
        assert!(result.rows == sim::run(cfg).unwrap().rows, "{}: differs from its sim", report.run_id);
        for (topic, t) in &report.topics {
            assert_eq!(t.out_of_sequence, 0, "{}: {topic}", report.run_id);
            assert_eq!(t.gaps, 0, "{}: {topic}", report.run_id);
        }
    }
}
