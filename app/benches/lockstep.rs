//! Lockstep cycles per second of the multi-process stack against the in-process simulation of the
//! same run, measured in one invocation (the machine is shared and noisy: only same-run ratios
//! mean something), with the per-hop latency percentiles the supervisor recorded.
//!
//! Run: `cargo bench -p dfuav-stack --bench lockstep [-- SCENARIO [CONTROLLER]]` (default: autonomous mpc).

use std::path::PathBuf;

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use node::pin::{PinPlan, last_core};
use runfile::{Disturbance, SimConfig};
use supervisor::stack::StackOptions;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with('-')).collect();
    let scenario: Scenario =
        args.first().map(|s| s.parse().unwrap_or_else(|e| panic!("{e}"))).unwrap_or(Scenario::Autonomous);
    let controller = match args.get(1).map(String::as_str) {
        Some("lqti") => ControllerKind::Lqti,
        _ => ControllerKind::Mpc,
    };
    let cfg = SimConfig::new(scenario, controller, Disturbance::Wind, 1);
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_dfuav-stack"));
    let out = std::env::temp_dir().join(format!("dfuav-lockstep-bench-{}", std::process::id()));
    println!("{} {controller:?} wind seed 1, {} cycles", scenario.name(), (scenario.duration_s() / 0.01).round());
    let mut inproc = Vec::new();
    let mut rows = Vec::new();
    // Interleaved repetitions, so that a burst of load on the shared machine hits every variant.
    for rep in 0..3 {
        let r = flight::sim::run(&cfg).expect("sim flies");
        let ips = r.rows.len() as f64 / r.loop_wall_s;
        inproc.push(ips);
        println!("rep {rep}: in-process {ips:>7.0} cycles/s");
        let one = last_core().map(PinPlan::all).unwrap_or_default();
        for (name, pin) in [("stack, one core", one), ("stack, unpinned", PinPlan::default())] {
            let run_id = format!("bench-{}-{rep}", std::process::id());
            let opts = StackOptions {
                cfg: cfg.clone(),
                out: out.join(&run_id),
                run_id,
                exe: exe.clone(),
                pin,
                realtime_hz: None,
                max_cycles: None,
                fifo: false,
                record: false,
                witness: true,
            };
            let (res, rep_) = supervisor::stack::run(&opts).expect("the stack flies");
            assert!(res.rows == r.rows, "the stack's flight differs from sim's");
            println!(
                "rep {rep}: {name:<16} {:>7.0} cycles/s = {:.2} x in-process; e2e p50 {:.1} p99 {:.1} p99.9 {:.1} max {:.1} us",
                rep_.cycles_per_s,
                rep_.cycles_per_s / ips,
                rep_.e2e.p50_us,
                rep_.e2e.p99_us,
                rep_.e2e.p999_us,
                rep_.e2e.max_us
            );
            rows.push((name, rep_));
        }
    }
    let best_in = inproc.iter().cloned().fold(0.0, f64::max);
    println!(
        "\nper hop (publish -> receipt by the process whose cycle it completes), last repetition of each variant:"
    );
    for (name, r) in rows.iter().rev().take(2) {
        println!("  {name}:");
        for (topic, p) in &r.hops {
            println!(
                "    {topic:<18} n {:>6}  p50 {:>7.1}  p99 {:>7.1}  p99.9 {:>7.1}  max {:>8.1} us",
                p.count, p.p50_us, p.p99_us, p.p999_us, p.max_us
            );
        }
    }
    for name in ["stack, one core", "stack, unpinned"] {
        let best = rows.iter().filter(|(n, _)| *n == name).map(|(_, r)| r.cycles_per_s).fold(0.0, f64::max);
        println!(
            "best {name}: {best:.0} cycles/s against the best in-process {best_in:.0}: ratio {:.2}",
            best / best_in
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}
