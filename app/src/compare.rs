//! `dfuav-stack compare`: every scenario × {MPC, LQTI, LQTI paper} × {wind, wind+uncertainty} ×
//! seeds, our versions of the paper's Tables 2-4, and the paper's claims checked against the numbers.
//!
//! The laws: the offset-free **MPC** and the **LQTI** fly the same structure (models, estimator,
//! Q/R, the reference's accelerated trim fed forward); the **LQTI paper** baseline is the paper's
//! LQTI + KF, flying about the level trims without reference feedforward. The MPC against the LQTI
//! says what the law contributes; the LQTI against its paper form what the structure does. Every
//! figure is the mean over the seeds; claims also count, seed by seed, how often the MPC wins.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use dfuav::trim::FlightMode;
use flight::summary::Summary;
use indicatif::{ProgressBar, ProgressStyle};
use statrs::distribution::{ContinuousCDF, StudentsT};

use flight::sim::{SimResult, run};
use runfile::{Disturbance, SimConfig};

const AXES: [&str; 6] = flight::summary::Axes::NAMES;
const SETS: [Disturbance; 2] = [Disturbance::Wind, Disturbance::WindUncertainty];

/// [default held-out seeds] the seeds `compare` flies unless told: none of them was used to choose
/// the default tuning (seed 1 was).
pub const DEFAULT_SEEDS: [u64; 4] = [11, 12, 13, 14];

/// A law as compared: the controller and the structure it flies in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Law {
    /// Offset-free MPC with the reference's accelerated trim fed forward.
    Mpc,
    /// LQTI + KF in the same structure as the MPC (same models, estimator, Q/R, feedforward).
    Lqti,
    /// The paper's LQTI + KF baseline: level trims, no reference feedforward.
    LqtiPaper,
}

/// The laws of the comparison, in table order.
pub const LAWS: [Law; 3] = [Law::Mpc, Law::Lqti, Law::LqtiPaper];

impl Law {
    /// Name in tables and run directories.
    pub fn name(self) -> &'static str {
        match self {
            Law::Mpc => "mpc",
            Law::Lqti => "lqti",
            Law::LqtiPaper => "lqti-paper",
        }
    }

    /// The run of this law: `base` with its controller and structure.
    pub fn config(self, base: &SimConfig) -> SimConfig {
        let mut c = base.clone();
        c.controller = if self == Law::Mpc { ControllerKind::Mpc } else { ControllerKind::Lqti };
        c.cascade.feedforward = self != Law::LqtiPaper;
        c
    }
}

/// One finished run of the matrix.
pub struct Cell {
    /// Scenario.
    pub scenario: Scenario,
    /// Law.
    pub law: Law,
    /// Disturbance set.
    pub disturbance: Disturbance,
    /// Seed.
    pub seed: u64,
    /// Its summary.
    pub summary: Summary,
    /// Its flight log (kept for the first seed only, for the figures).
    pub rows: Vec<flight::sim::FlightRow>,
}

/// Flies `runs` (run configuration, run directory or none) on `threads` workers with a progress
/// bar; the results in the order of `runs`.
pub fn fly_all(runs: &[(SimConfig, Option<std::path::PathBuf>)], threads: usize) -> Vec<Result<SimResult>> {
    let bar = ProgressBar::new(runs.len() as u64);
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
                    let Some((cfg, dir)) = runs.get(i) else { break };
                    let r = run(cfg).and_then(|r| {
                        if let Some(dir) = dir {
                            r.write(dir)?;
                        }
                        Ok(r)
                    });
                    bar.set_message(format!(
                        "{} {:?} {} s{}",
                        cfg.scenario.name(),
                        cfg.controller,
                        cfg.disturbance.name(),
                        cfg.seed
                    ));
                    bar.inc(1);
                    results.lock().expect("no worker panicked").push((i, r));
                }
            });
        }
    });
    bar.finish();
    let mut results = results.into_inner().expect("no worker panicked");
    results.sort_by_key(|(i, _)| *i);
    results.into_iter().map(|(_, r)| r).collect()
}

/// The tunings of the laws: the MPC's and the LQTI's run files (`[cascade]` taken from each; the
/// paper's LQTI flies the LQTI's with the feedforward off), or the defaults.
#[derive(Debug, Clone, Default)]
pub struct Tunings {
    /// The MPC's cascade.
    pub mpc: runfile::cascade::CascadeConfig,
    /// The LQTI's cascade.
    pub lqti: runfile::cascade::CascadeConfig,
}

impl Tunings {
    /// Reads `DIR/mpc.toml` and `DIR/lqti.toml` (as written by `dfuav-stack tune`).
    pub fn from_dir(dir: &Path) -> Result<Self> {
        let read = |name: &str| -> Result<runfile::cascade::CascadeConfig> {
            Ok(SimConfig::from_toml_file(&dir.join(name))?.cascade)
        };
        Ok(Self { mpc: read("mpc.toml")?, lqti: read("lqti.toml")? })
    }

    /// The cascade a law flies.
    pub fn of(&self, law: Law) -> &runfile::cascade::CascadeConfig {
        if law == Law::Mpc { &self.mpc } else { &self.lqti }
    }
}

/// Runs the whole matrix on `threads` workers; each run also writes its own run directory.
pub fn run_matrix(out: &Path, seeds: &[u64], threads: usize, tunings: &Tunings) -> Result<Vec<Cell>> {
    let mut jobs = Vec::new();
    for sc in Scenario::COMPARED {
        for d in SETS {
            for law in LAWS {
                for &seed in seeds {
                    jobs.push((sc, law, d, seed));
                }
            }
        }
    }
    let runs: Vec<(SimConfig, Option<std::path::PathBuf>)> = jobs
        .iter()
        .map(|&(sc, law, d, seed)| {
            let mut base = SimConfig::new(sc, ControllerKind::Mpc, d, seed);
            base.cascade = tunings.of(law).clone();
            let dir = out.join("runs").join(format!("{}-{}-{}-s{seed}", sc.name(), law.name(), d.name()));
            (law.config(&base), Some(dir))
        })
        .collect();
    fly_all(&runs, threads)
        .into_iter()
        .zip(jobs)
        .map(|(r, (scenario, law, disturbance, seed))| {
            let r =
                r.with_context(|| format!("{} {} {} seed {seed}", scenario.name(), law.name(), disturbance.name()))?;
            let rows = if seed == seeds[0] { r.rows } else { Vec::new() };
            Ok(Cell { scenario, law, disturbance, seed, summary: r.summary, rows })
        })
        .collect()
}

fn cells_of<'a>(cells: &'a [Cell], sc: Scenario, law: Law, d: Disturbance) -> impl Iterator<Item = &'a Cell> + 'a {
    cells.iter().filter(move |x| x.scenario == sc && x.law == law && x.disturbance == d)
}

/// Mean over the seeds of `f` of each run's summary (NaN when no run has the cell).
fn mean(cells: &[Cell], sc: Scenario, law: Law, d: Disturbance, f: impl Fn(&Summary) -> f64) -> f64 {
    let v: Vec<f64> = cells_of(cells, sc, law, d).map(|c| f(&c.summary)).collect();
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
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

/// The mean error `metric` (`mse` or `mae`) of a run on `axis` (an index into [`AXES`]).
fn metric_of(s: &Summary, metric: &str, axis: usize) -> f64 {
    let m = if metric == "mse" { &s.mse } else { &s.mae };
    m.to_array()[axis]
}

/// A table: rows scenario × axis, columns every law for each listed set (means over the seeds).
fn table(cells: &[Cell], metric: &str, sets: &[Disturbance]) -> (String, String) {
    let mut md = String::new();
    let mut csv = String::from("scenario,axis");
    let _ = write!(md, "| scenario | axis |");
    for d in sets {
        for law in LAWS {
            let _ = write!(md, " {} {} |", law.name().to_uppercase(), d.name());
            let _ = write!(csv, ",{}_{}", law.name(), d.name());
        }
    }
    csv.push('\n');
    let _ = writeln!(md, "\n|---|---|{}", "---|".repeat(sets.len() * LAWS.len()));
    for sc in Scenario::COMPARED {
        for (i, ax) in AXES.into_iter().enumerate() {
            let unit = match (metric, ax) {
                ("mse", "n" | "e" | "d") => "m²",
                ("mae", "n" | "e" | "d") => "m",
                ("mse", _) => "deg²",
                _ => "deg",
            };
            let _ = write!(md, "| {} | {ax} [{unit}] |", sc.name());
            let _ = write!(csv, "{},{ax}", sc.name());
            for d in sets {
                for law in LAWS {
                    let v = mean(cells, sc, law, *d, |s| metric_of(s, metric, i));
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

/// Where the position error comes from, per scenario and law (wind set, means over the seeds):
/// each class of the reference's motion with its share of the time, its position MSE and its
/// share of the squared error (`flight::summary::ErrorByMotion`).
fn by_motion(cells: &[Cell], d: Disturbance) -> String {
    let mut md = String::from(
        "| scenario | law | hold: time, MSE [m²], share | vertical: time, MSE [m²], share | horizontal: time, MSE [m²], share |\n|---|---|---|---|---|\n",
    );
    for sc in Scenario::COMPARED {
        for law in LAWS {
            let _ = write!(md, "| {} | {} |", sc.name(), law.name().to_uppercase());
            for k in 0..3 {
                let pick = |s: &Summary, f: fn(&flight::summary::MotionError) -> f64| {
                    f(s.position_error_by_motion.classes()[k].1)
                };
                let t = mean(cells, sc, law, d, |s| pick(s, |c| c.time_fraction));
                if t.is_nan() || t <= 0.0 {
                    let _ = write!(md, " — |");
                    continue;
                }
                let m = mean(cells, sc, law, d, |s| pick(s, |c| c.position_mse_m2.unwrap_or(f64::NAN)));
                let e = mean(cells, sc, law, d, |s| pick(s, |c| c.error_fraction.unwrap_or(f64::NAN)));
                let _ = write!(md, " {:.0} %, {:.3}, **{:.0} %** |", t * 100.0, m, e * 100.0);
            }
            md.push('\n');
        }
    }
    md
}

/// Position MSE [m²] of a run.
pub fn pos_mse(s: &Summary) -> f64 {
    s.position_mse()
}

fn total_variation(s: &Summary) -> f64 {
    // Throttle and vanes in their own units; the sum is a smoothness score per run.
    s.total_variation()
}

/// Seeds on which `a` has a smaller `f` than `b` (paired by seed), and the number of pairs.
fn wins(cells: &[Cell], sc: Scenario, d: Disturbance, a: Law, b: Law, f: impl Fn(&Summary) -> f64) -> (usize, usize) {
    let mut n = 0;
    let mut won = 0;
    for ca in cells_of(cells, sc, a, d) {
        if let Some(cb) = cells_of(cells, sc, b, d).find(|c| c.seed == ca.seed) {
            n += 1;
            won += usize::from(f(&ca.summary) < f(&cb.summary));
        }
    }
    (won, n)
}

/// The paired ratio of `f` between two laws over the seeds both flew: the mean of ln(f(a)/f(b))
/// and its 95 % confidence half-width (Student's t, n − 1 degrees of freedom). Seeds on which
/// either value is not finite and positive are left out.
#[derive(Debug, Clone, Copy, PartialEq)]
struct PairedRatio {
    /// Pairs used.
    n: usize,
    /// Mean of the log ratios.
    mean: f64,
    /// 95 % half-width of the mean (infinite with fewer than two pairs).
    half: f64,
}

impl PairedRatio {
    fn of(pairs: impl IntoIterator<Item = (f64, f64)>) -> Self {
        let logs: Vec<f64> = pairs
            .into_iter()
            .filter(|(a, b)| a.is_finite() && b.is_finite() && *a > 0.0 && *b > 0.0)
            .map(|(a, b)| (a / b).ln())
            .collect();
        let n = logs.len();
        let mean = if n == 0 { f64::NAN } else { logs.iter().sum::<f64>() / n as f64 };
        let half = if n < 2 {
            f64::INFINITY
        } else {
            let var = logs.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let t = StudentsT::new(0.0, 1.0, (n - 1) as f64).expect("n - 1 >= 1 degrees of freedom");
            t.inverse_cdf(0.975) * (var / n as f64).sqrt()
        };
        Self { n, mean, half }
    }

    /// Whether the seeds tell the two laws apart: the interval excludes a ratio of 1.
    fn resolved(&self) -> bool {
        self.mean.abs() > self.half
    }

    fn shown(&self) -> String {
        // Four decimals where the interval is narrower than 1 %: laws that fly alike differ there.
        let (lo, hi) = ((self.mean - self.half).exp(), (self.mean + self.half).exp());
        let d = if hi - lo < 0.01 { 4 } else { 3 };
        format!("ratio {:.d$}, 95 % CI {lo:.d$}-{hi:.d$} over {} seeds", self.mean.exp(), self.n)
    }
}

fn paired(cells: &[Cell], sc: Scenario, d: Disturbance, a: Law, b: Law, f: impl Fn(&Summary) -> f64) -> PairedRatio {
    PairedRatio::of(cells_of(cells, sc, a, d).filter_map(|ca| {
        cells_of(cells, sc, b, d).find(|c| c.seed == ca.seed).map(|cb| (f(&ca.summary), f(&cb.summary)))
    }))
}

/// The paper's claims (docs/control.md, Results), each decided from the numbers: the MPC against
/// the LQTI in the same structure, and against the paper's LQTI baseline. A position claim's
/// verdict is taken on the means; beside it, whether the seeds resolve it: per scenario the
/// paired MSE ratio's 95 % interval, and the scenarios on which it spans 1 (the laws are not told
/// apart by these seeds; more seeds, `--seeds`, may).
fn claims(cells: &[Cell]) -> String {
    // The autonomous mission mixes phases: it is in the tables, not in the per-phase claims.
    let of_mode = |m: FlightMode| -> Vec<Scenario> {
        Scenario::COMPARED.into_iter().filter(|s| s.mode() == m && *s != Scenario::Autonomous).collect()
    };
    let (hover, transition, cruise) =
        (of_mode(FlightMode::Hover), of_mode(FlightMode::Transition), of_mode(FlightMode::Cruise));
    let mut s = String::from("| claim | verdict | resolved by the seeds | evidence |\n|---|---|---|---|\n");
    let mut row = |claim: &str, holds: bool, resolved: String, evidence: String| {
        let verdict = if holds { "holds" } else { "does not hold" };
        let _ = writeln!(s, "| {claim} | {verdict} | {resolved} | {evidence} |");
    };
    let resolution = |unresolved: &[&str]| -> String {
        if unresolved.is_empty() {
            "yes".to_owned()
        } else {
            format!("no: {} (95 % CI of the paired ratio spans 1)", unresolved.join(", "))
        }
    };
    for baseline in [Law::Lqti, Law::LqtiPaper] {
        for d in SETS {
            for (phase, list) in [("hover", &hover), ("transition", &transition)] {
                let mut ev = Vec::new();
                let mut all = true;
                let mut unresolved = Vec::new();
                for &sc in list {
                    let m = mean(cells, sc, Law::Mpc, d, pos_mse);
                    let l = mean(cells, sc, baseline, d, pos_mse);
                    let (w, n) = wins(cells, sc, d, Law::Mpc, baseline, pos_mse);
                    let pr = paired(cells, sc, d, Law::Mpc, baseline, pos_mse);
                    all &= m <= l;
                    if !pr.resolved() {
                        unresolved.push(sc.name());
                    }
                    ev.push(format!("{}: {m:.3} vs {l:.3} (MPC ahead on {w}/{n} seeds; {})", sc.name(), pr.shown()));
                }
                row(
                    &format!("MPC position MSE <= {} in {phase}, {}", baseline.name().to_uppercase(), d.name()),
                    all,
                    resolution(&unresolved),
                    ev.join("; ") + " (m², mean over seeds)",
                );
            }
            let mut ev = Vec::new();
            let mut all = true;
            for &sc in &cruise {
                let m = mean(cells, sc, Law::Mpc, d, pos_mse);
                let l = mean(cells, sc, baseline, d, pos_mse);
                let ratio = m / l;
                all &= (0.8..=1.25).contains(&ratio);
                let pr = paired(cells, sc, d, Law::Mpc, baseline, pos_mse);
                ev.push(format!("{}: {m:.4} vs {l:.4} (ratio of means {ratio:.2}; paired {})", sc.name(), pr.shown()));
            }
            row(
                &format!(
                    "near-equal to {} in cruise (ratio within 0.8-1.25), {}",
                    baseline.name().to_uppercase(),
                    d.name()
                ),
                all,
                "-".to_owned(),
                ev.join("; "),
            );
        }
        let mut ev = Vec::new();
        let mut all = true;
        for sc in Scenario::COMPARED {
            for d in SETS {
                let m = mean(cells, sc, Law::Mpc, d, total_variation);
                let l = mean(cells, sc, baseline, d, total_variation);
                all &= m < l;
                ev.push(format!("{} {}: {m:.2} vs {l:.2}", sc.name(), d.name()));
            }
        }
        row(
            &format!("MPC inputs smoother than {} (total variation of the commands)", baseline.name().to_uppercase()),
            all,
            "-".to_owned(),
            ev.join("; "),
        );
        let mut ev = Vec::new();
        let mut all = true;
        for sc in [Scenario::Adh, Scenario::Slf] {
            for d in SETS {
                let m = mean(cells, sc, Law::Mpc, d, |s| s.mae.d);
                let l = mean(cells, sc, baseline, d, |s| s.mae.d);
                all &= l > m;
                ev.push(format!("{} {}: {m:.3} vs {l:.3} m", sc.name(), d.name()));
            }
        }
        row(
            &format!("{} slower in ADH and SLF (altitude MAE: larger = slower)", baseline.name().to_uppercase()),
            all,
            "-".to_owned(),
            ev.join("; "),
        );
    }
    s
}

fn seeds_of(cells: &[Cell]) -> Vec<u64> {
    let mut v: Vec<u64> = cells.iter().map(|c| c.seed).collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// Writes the tables (Markdown + CSV), the claims and the index.
pub fn write(out: &Path, cells: &[Cell]) -> Result<String> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let seeds = seeds_of(cells);
    let (t2, c2) = table(cells, "mse", &[Disturbance::Wind]);
    let (t3, c3) = table(cells, "mse", &[Disturbance::WindUncertainty]);
    let (t4, c4) = table(cells, "mae", &SETS);
    let cl = claims(cells);
    let mut md = String::new();
    let seed_list: Vec<String> = seeds.iter().map(u64::to_string).collect();
    let _ = writeln!(md, "# MPC vs LQTI (means over seeds {})\n", seed_list.join(", "));
    let _ = writeln!(
        md,
        "Laws: MPC and LQTI in the same structure (models, estimator, Q/R, reference feedforward); LQTI-PAPER \
         is the paper's LQTI + KF about the level trims, no feedforward.\n"
    );
    let _ =
        writeln!(md, "Errors: position against the reference; attitude against the commanded attitude, paper axes.\n");
    let _ = writeln!(md, "## Table 2: MSE with disturbances (wind)\n\n{t2}");
    let _ = writeln!(md, "## Table 3: MSE with disturbances and uncertainties\n\n{t3}");
    let _ = writeln!(md, "## Table 4: MAE\n\n{t4}");
    let _ = writeln!(
        md,
        "## Where the position error comes from (wind)\n\nEach cycle by what the reference does: hold (below {} m/s), \
         vertical (climbing or descending at least as fast as it moves horizontally), horizontal; share of the \
         flight's time, position MSE there, and share of the summed squared position error (means over the seeds).\n\n{}",
        flight::summary::HOLD_SPEED_M_S,
        by_motion(cells, Disturbance::Wind)
    );
    let _ = writeln!(md, "## The paper's claims\n\n{cl}");
    let mut diverged = Vec::new();
    for c in cells {
        if c.summary.diverged {
            diverged.push(format!("{} {} {} s{}", c.scenario.name(), c.law.name(), c.disturbance.name(), c.seed));
        }
    }
    let _ =
        writeln!(md, "Diverged runs: {}\n", if diverged.is_empty() { "none".to_owned() } else { diverged.join(", ") });
    let failed: Vec<String> = cells
        .iter()
        .filter(|c| !c.summary.outcome.passed)
        .map(|c| {
            format!(
                "- {} {} {} s{}: {}",
                c.scenario.name(),
                c.law.name(),
                c.disturbance.name(),
                c.seed,
                c.summary.verdict()
            )
        })
        .collect();
    if failed.is_empty() {
        let _ = writeln!(md, "Failed runs (outcome criteria): none\n");
    } else {
        let _ = writeln!(
            md,
            "Failed runs (outcome criteria), {} of {}:\n\n{}\n",
            failed.len(),
            cells.len(),
            failed.join("\n")
        );
    }
    let figs = out.join("figures");
    std::fs::create_dir_all(&figs).with_context(|| format!("creating {}", figs.display()))?;
    for sc in Scenario::COMPARED {
        for d in SETS {
            let flights: Vec<(&str, &[flight::sim::FlightRow])> = LAWS
                .iter()
                .filter_map(|law| {
                    cells_of(cells, sc, *law, d).find(|c| c.seed == seeds[0]).map(|c| (law.name(), c.rows.as_slice()))
                })
                .collect();
            let name = format!("{}_{}.png", sc.name(), d.name().replace('+', "_"));
            crate::figures::comparison_figure(
                &figs.join(&name),
                &format!("{} {} seed {}: MPC vs LQTI", sc.name(), d.name(), seeds[0]),
                &flights,
            )?;
        }
    }
    let _ = writeln!(
        md,
        "Figures: `figures/<scenario>_<set>.png` (position errors of every law, seed {}); each run's own figures under `runs/`.\n",
        seeds[0]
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paired_ratio_is_students_interval_on_the_log_ratios() {
        // ln ratios 0.1, 0.2, 0.3, 0.4: mean 0.25, s = 0.1291, t(0.975, 3) = 3.1824 (tables).
        let pr = PairedRatio::of([0.1f64, 0.2, 0.3, 0.4].map(|l| (l.exp(), 1.0)));
        assert_eq!(pr.n, 4);
        assert!((pr.mean - 0.25).abs() < 1e-12);
        let expected = 3.182_446 * (0.05f64 / 3.0).sqrt() / 2.0;
        assert!((pr.half - expected).abs() < 1e-5, "{} vs {expected}", pr.half);
        assert!(pr.resolved(), "0.25 ± 0.205 excludes 0");
        // Signs that disagree are not resolved; non-positive and non-finite pairs are left out.
        let pr = PairedRatio::of([(1.01, 1.0), (0.99, 1.0), (1.02, 1.0), (0.0, 1.0), (f64::NAN, 1.0)]);
        assert_eq!(pr.n, 3);
        assert!(!pr.resolved());
        // One pair: no interval.
        let pr = PairedRatio::of([(2.0, 1.0)]);
        assert!(pr.half.is_infinite() && !pr.resolved());
    }

    #[test]
    fn the_laws_differ_only_in_controller_and_feedforward_and_read_the_committed_tunings() {
        let t = Tunings::from_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tuning")).unwrap();
        let base = SimConfig::new(Scenario::Fb, ControllerKind::Mpc, Disturbance::Wind, 11);
        for law in LAWS {
            let mut b = base.clone();
            b.cascade = t.of(law).clone();
            let c = law.config(&b);
            assert_eq!(c.controller == ControllerKind::Mpc, law == Law::Mpc);
            assert_eq!(c.cascade.feedforward, law != Law::LqtiPaper);
            // Everything else is the law's tuning as read: the same Q and R for every law.
            assert_eq!(c.cascade.outer.q, t.mpc.outer.q, "{}", law.name());
            assert_eq!(c.cascade.outer.r, t.mpc.outer.r, "{}", law.name());
            assert_eq!((c.scenario, c.seed, c.disturbance), (Scenario::Fb, 11, Disturbance::Wind));
        }
        // The paper's LQTI flies the LQTI's own knobs.
        assert_eq!(t.of(Law::LqtiPaper).outer.q_int, t.lqti.outer.q_int);
    }
}
