//! `dfuav-stack compare`: every scenario × {MPC, LQTI} × {wind, wind+uncertainty}, our versions of
//! the paper's Tables 2-4, and the paper's claims checked against the numbers.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use dfuav::trim::FlightMode;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::Value;

use crate::sim::{Disturbance, SimConfig, SimResult, run};

const AXES: [&str; 6] = ["n", "e", "d", "phi", "theta", "psi"];
const CONTROLLERS: [ControllerKind; 2] = [ControllerKind::Mpc, ControllerKind::Lqti];
const SETS: [Disturbance; 2] = [Disturbance::Wind, Disturbance::WindUncertainty];

/// One finished run of the matrix.
pub struct Cell {
    /// Scenario.
    pub scenario: Scenario,
    /// Law.
    pub controller: ControllerKind,
    /// Disturbance set.
    pub disturbance: Disturbance,
    /// Its summary.
    pub summary: Value,
    /// Its flight log.
    pub rows: Vec<crate::sim::FlightRow>,
}

fn cname(c: ControllerKind) -> &'static str {
    match c {
        ControllerKind::Mpc => "mpc",
        ControllerKind::Lqti => "lqti",
    }
}

/// Runs the whole matrix on `threads` workers; each run also writes its own run directory.
pub fn run_matrix(out: &Path, seed: u64, threads: usize) -> Result<Vec<Cell>> {
    let mut jobs = Vec::new();
    for sc in Scenario::COMPARED {
        for d in SETS {
            for c in CONTROLLERS {
                jobs.push((sc, c, d));
            }
        }
    }
    let bar = ProgressBar::new(jobs.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} runs, {elapsed} elapsed, eta {eta} {msg}")
            .expect("valid template"),
    );
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::<(usize, Result<SimResult>)>::new());
    std::thread::scope(|s| {
        for _ in 0..threads.max(1) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    let Some(&(scenario, controller, disturbance)) = jobs.get(i) else { break };
                    let cfg = SimConfig::new(scenario, controller, disturbance, seed);
                    let r = run(&cfg).and_then(|r| {
                        let dir = out.join("runs").join(format!(
                            "{}-{}-{}",
                            scenario.name(),
                            cname(controller),
                            disturbance.name()
                        ));
                        r.write(&dir)?;
                        Ok(r)
                    });
                    bar.set_message(format!("{} {} {}", scenario.name(), cname(controller), disturbance.name()));
                    bar.inc(1);
                    results.lock().expect("no worker panicked").push((i, r));
                }
            });
        }
    });
    bar.finish();
    let mut results = results.into_inner().expect("no worker panicked");
    results.sort_by_key(|(i, _)| *i);
    results
        .into_iter()
        .map(|(i, r)| {
            let (scenario, controller, disturbance) = jobs[i];
            let r = r.with_context(|| format!("{} {} {}", scenario.name(), cname(controller), disturbance.name()))?;
            Ok(Cell { scenario, controller, disturbance, summary: r.summary, rows: r.rows })
        })
        .collect()
}

fn get(cells: &[Cell], sc: Scenario, c: ControllerKind, d: Disturbance) -> &Value {
    &cells.iter().find(|x| x.scenario == sc && x.controller == c && x.disturbance == d).expect("every cell ran").summary
}

/// Angles to degrees (squared for MSE) for the tables.
fn shown(metric: &str, axis: &str, v: f64) -> f64 {
    let deg = 180.0 / std::f64::consts::PI;
    match (metric, axis) {
        (_, "n" | "e" | "d") => v,
        ("mse", _) => v * deg * deg,
        _ => v * deg,
    }
}

/// A table: rows scenario × axis, columns MPC and LQTI for each listed set.
fn table(cells: &[Cell], metric: &str, sets: &[Disturbance]) -> (String, String) {
    let mut md = String::new();
    let mut csv = String::from("scenario,axis");
    let _ = write!(md, "| scenario | axis |");
    for d in sets {
        for c in CONTROLLERS {
            let _ = write!(md, " {} {} |", cname(c).to_uppercase(), d.name());
            let _ = write!(csv, ",{}_{}", cname(c), d.name());
        }
    }
    csv.push('\n');
    let _ = writeln!(md, "\n|---|---|{}", "---|".repeat(sets.len() * 2));
    for sc in Scenario::COMPARED {
        for ax in AXES {
            let unit = match (metric, ax) {
                ("mse", "n" | "e" | "d") => "m²",
                ("mae", "n" | "e" | "d") => "m",
                ("mse", _) => "deg²",
                _ => "deg",
            };
            let _ = write!(md, "| {} | {ax} [{unit}] |", sc.name());
            let _ = write!(csv, "{},{ax}", sc.name());
            for d in sets {
                for c in CONTROLLERS {
                    let v = get(cells, sc, c, *d)[metric][ax].as_f64().unwrap_or(f64::NAN);
                    let _ = write!(md, " {:.4e} |", shown(metric, ax, v));
                    let _ = write!(csv, ",{v}");
                }
            }
            md.push('\n');
            csv.push('\n');
        }
    }
    (md, csv)
}

fn pos_mse(s: &Value) -> f64 {
    ["n", "e", "d"].iter().map(|k| s["mse"][*k].as_f64().unwrap_or(f64::INFINITY)).sum()
}

fn total_variation(s: &Value) -> f64 {
    // Throttle and vanes in their own units; the sum is a smoothness score per run.
    s["input_total_variation"].as_array().map_or(f64::INFINITY, |a| a.iter().filter_map(Value::as_f64).sum())
}

/// The paper's claims (spec/control.md, Metrics), each decided from the numbers.
fn claims(cells: &[Cell]) -> String {
    // The autonomous mission mixes phases: it is in the tables, not in the per-phase claims.
    let of_mode = |m: FlightMode| -> Vec<Scenario> {
        Scenario::COMPARED.into_iter().filter(|s| s.mode() == m && *s != Scenario::Autonomous).collect()
    };
    let (hover, transition, cruise) =
        (of_mode(FlightMode::Hover), of_mode(FlightMode::Transition), of_mode(FlightMode::Cruise));
    let mut s = String::from("| claim | verdict | evidence |\n|---|---|---|\n");
    let mut row = |claim: &str, holds: Option<bool>, evidence: String| {
        let verdict = match holds {
            Some(true) => "holds",
            Some(false) => "does not hold",
            None => "not tested",
        };
        let _ = writeln!(s, "| {claim} | {verdict} | {evidence} |");
    };
    for d in SETS {
        for (phase, list) in [("hover", &hover), ("transition", &transition)] {
            let mut ev = Vec::new();
            let mut all = true;
            for &sc in list {
                let (m, l) =
                    (pos_mse(get(cells, sc, ControllerKind::Mpc, d)), pos_mse(get(cells, sc, ControllerKind::Lqti, d)));
                all &= m <= l;
                ev.push(format!("{}: {m:.3} vs {l:.3}", sc.name()));
            }
            row(
                &format!("MPC position MSE <= LQTI in {phase}, {}", d.name()),
                Some(all),
                ev.join("; ") + " (m², MPC vs LQTI)",
            );
        }
        let mut ev = Vec::new();
        let mut all = true;
        for &sc in &cruise {
            let (m, l) =
                (pos_mse(get(cells, sc, ControllerKind::Mpc, d)), pos_mse(get(cells, sc, ControllerKind::Lqti, d)));
            let ratio = m / l;
            all &= (0.8..=1.25).contains(&ratio);
            ev.push(format!("{}: {m:.4} vs {l:.4} (ratio {ratio:.2})", sc.name()));
        }
        row(&format!("near-equal in cruise (ratio within 0.8-1.25), {}", d.name()), Some(all), ev.join("; "));
    }
    let mut ev = Vec::new();
    let mut all = true;
    for sc in Scenario::COMPARED {
        for d in SETS {
            let (m, l) = (
                total_variation(get(cells, sc, ControllerKind::Mpc, d)),
                total_variation(get(cells, sc, ControllerKind::Lqti, d)),
            );
            all &= m < l;
            ev.push(format!("{} {}: {m:.2} vs {l:.2}", sc.name(), d.name()));
        }
    }
    row("MPC inputs smoother (total variation of the commands)", Some(all), ev.join("; "));
    let mut ev = Vec::new();
    let mut all = true;
    for sc in [Scenario::Adh, Scenario::Slf] {
        for d in SETS {
            let (m, l) = (
                get(cells, sc, ControllerKind::Mpc, d)["mae"]["d"].as_f64().unwrap_or(f64::NAN),
                get(cells, sc, ControllerKind::Lqti, d)["mae"]["d"].as_f64().unwrap_or(f64::NAN),
            );
            all &= l > m;
            ev.push(format!("{} {}: {m:.3} vs {l:.3} m", sc.name(), d.name()));
        }
    }
    row("LQTI slower in ADH and SLF (altitude MAE as the measure: larger = slower)", Some(all), ev.join("; "));
    s
}

/// Writes the tables (Markdown + CSV), the claims and the index.
pub fn write(out: &Path, cells: &[Cell], seed: u64) -> Result<String> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (t2, c2) = table(cells, "mse", &[Disturbance::Wind]);
    let (t3, c3) = table(cells, "mse", &[Disturbance::WindUncertainty]);
    let (t4, c4) = table(cells, "mae", &SETS);
    let cl = claims(cells);
    let mut md = String::new();
    let _ = writeln!(md, "# MPC vs LQTI (seed {seed})\n");
    let _ =
        writeln!(md, "Errors: position against the reference; attitude against the commanded attitude, paper axes.\n");
    let _ = writeln!(md, "## Table 2: MSE with disturbances (wind)\n\n{t2}");
    let _ = writeln!(md, "## Table 3: MSE with disturbances and uncertainties\n\n{t3}");
    let _ = writeln!(md, "## Table 4: MAE\n\n{t4}");
    let _ = writeln!(md, "## The paper's claims\n\n{cl}");
    let mut diverged = Vec::new();
    for c in cells {
        if c.summary["diverged"].as_bool() == Some(true) {
            diverged.push(format!("{} {} {}", c.scenario.name(), cname(c.controller), c.disturbance.name()));
        }
    }
    let _ =
        writeln!(md, "Diverged runs: {}\n", if diverged.is_empty() { "none".to_owned() } else { diverged.join(", ") });
    let figs = out.join("figures");
    std::fs::create_dir_all(&figs).with_context(|| format!("creating {}", figs.display()))?;
    for sc in Scenario::COMPARED {
        for d in SETS {
            let find =
                |c| cells.iter().find(|x| x.scenario == sc && x.controller == c && x.disturbance == d).expect("ran");
            let name = format!("{}_{}.png", sc.name(), d.name().replace('+', "_"));
            crate::figures::comparison_figure(
                &figs.join(&name),
                &format!("{} {}: MPC vs LQTI", sc.name(), d.name()),
                &find(ControllerKind::Mpc).rows,
                &find(ControllerKind::Lqti).rows,
            )?;
        }
    }
    let _ = writeln!(
        md,
        "Figures: `figures/<scenario>_<set>.png` (position errors, MPC vs LQTI); each run's own figures under `runs/`.\n"
    );
    let files = [
        ("comparison.md", md.clone()),
        ("table2_mse_wind.csv", c2),
        ("table3_mse_wind_uncertainty.csv", c3),
        ("table4_mae.csv", c4),
        ("claims.md", cl),
    ];
    for (name, text) in files {
        let p = out.join(name);
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(md)
}
