//! QP solve time of both loops in closed loop, for clarabel setting variants, in one run.
//!
//! Each variant flies the same scenario with the same seed (fb, wind); the first variant (clarabel's
//! default tolerances with iterative refinement) is the baseline the others are compared with.
//! Prints p50/p99/p99.9/max from hdrhistogram, iterations, failures, the tracking error (a faster
//! setting must not buy its speed with accuracy) and the wall time of the whole run.
//! Run: `cargo bench -p flight --bench solver [-- SCENARIO]`.

use std::time::Instant;

use control::mpc::MpcSettings;
use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use flight::sim::run;
use runfile::cascade::CascadeConfig;
use runfile::{Disturbance, SimConfig};

fn main() {
    let scenario: Scenario = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .map(|s| s.parse().unwrap_or_else(|e| panic!("{e}")))
        .unwrap_or(Scenario::Fb);
    if let Some(core) = core_affinity_first() {
        println!("pinned to core {core}");
    }
    // Every variant but the last two calls clarabel on every tick; the last is the shipped setting.
    let off = MpcSettings { iterative_refinement: false, unconstrained_first: false, ..Default::default() };
    let on = MpcSettings { iterative_refinement: true, ..off.clone() };
    let loose = |r: bool| MpcSettings { tol_gap: 1e-6, tol_feas: 1e-6, iterative_refinement: r, ..off.clone() };
    // (name, settings, inner N, outer N, outer move block)
    let variants: [(&str, MpcSettings, usize, usize, usize); 11] = [
        ("clarabel default (1e-8, refinement)", on, 20, 25, 1),
        ("tol 1e-8, refinement off", off.clone(), 20, 25, 1),
        ("tol 1e-6, refinement on", loose(true), 20, 25, 1),
        ("tol 1e-6, refinement off", loose(false), 20, 25, 1),
        ("refinement off, inner N 10", off.clone(), 10, 25, 1),
        ("refinement off, inner N 10, outer N 15", off.clone(), 10, 15, 1),
        ("inner N 10, outer N 25 in blocks of 2", off.clone(), 10, 25, 2),
        ("inner N 10, outer N 25 in blocks of 3", off.clone(), 10, 25, 3),
        ("inner N 10, outer N 15 in blocks of 2", off.clone(), 10, 15, 2),
        ("same, unconstrained optimum first", MpcSettings { active_set_first: false, ..Default::default() }, 10, 15, 2),
        ("same, then the active-set passes", MpcSettings::default(), 10, 15, 2),
    ];
    println!("scenario {}, MPC, wind, seed 1", scenario.name());
    println!(
        "{:<36} {:>6} | {:>8} {:>8} {:>8} {:>8} {:>4} | {:>8} {:>8} {:>8} {:>8} {:>4} | {:>9} {:>7}",
        "variant",
        "loop",
        "p50 us",
        "p99 us",
        "p99.9",
        "max",
        "it",
        "p50 us",
        "p99 us",
        "p99.9",
        "max",
        "it",
        "pos MSE",
        "wall s"
    );
    let mut baseline = None;
    for (name, settings, n_inner, n_outer, block) in variants {
        let mut cascade = CascadeConfig { solver: settings, ..Default::default() };
        cascade.inner.horizon = n_inner;
        cascade.outer.horizon = n_outer;
        cascade.outer.move_block = block;
        let cfg = SimConfig { cascade, ..SimConfig::new(scenario, ControllerKind::Mpc, Disturbance::Wind, 1) };
        let t0 = Instant::now();
        let r = run(&cfg).expect("the run flies");
        let wall = t0.elapsed().as_secs_f64();
        let s = &r.summary;
        let (si, so) = (&s.solver.inner, &s.solver.outer);
        let mse = s.position_mse();
        println!(
            "{:<36} {:>6} | {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>4} | {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>4} | {:>9.4} {:>7.2}",
            name,
            "in/out",
            si.p50_us,
            si.p99_us,
            si.p999_us,
            si.max_us,
            si.iterations_p50,
            so.p50_us,
            so.p99_us,
            so.p999_us,
            so.max_us,
            so.iterations_p50,
            mse,
            wall
        );
        let p99 = (si.p99_us, so.p99_us);
        match baseline {
            None => baseline = Some(p99),
            Some((bi, bo)) => {
                println!("{:<36}   p99 against the baseline: inner {:.2}x, outer {:.2}x", "", p99.0 / bi, p99.1 / bo)
            }
        }
        let sim = s.duration_s;
        println!(
            "{:<36}   {:.1} s simulated: {:.1}x real time; failures inner {} outer {}",
            "",
            sim,
            sim / wall,
            si.failures,
            so.failures
        );
    }
}

/// Pins the benchmark to the first core the OS offers (less migration noise), if possible.
fn core_affinity_first() -> Option<usize> {
    let ids = core_affinity::get_core_ids()?;
    let id = *ids.first()?;
    core_affinity::set_for_current(id).then_some(id.id)
}
