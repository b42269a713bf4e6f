//! A campaign's report: `samples.csv` (one row per flight, the deterministic columns),
//! `timing.csv`, `report.json` ([`CampaignReport`], read back by the same type), `report.md`, the
//! run files of the worst samples and the figures (error CDFs, success rates, failures against the
//! drawn parameters).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use dfuav::trajectory::Scenario;
use serde::{Deserialize, Serialize};

use super::{CampaignFile, DIMENSIONS, Draws, SampleRecord};
use crate::compare::{Law, Tunings};

/// z of the two-sided 95 % interval.
const Z95: f64 = 1.959_963_984_540_054;

/// The Wilson score interval of `k` successes in `n` trials at 95 % (Wilson 1927): it stays
/// inside [0, 1] and is not degenerate at 0 of n or n of n, where the normal interval is.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (n, p) = (n as f64, k as f64 / n as f64);
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = Z95 / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Two-sided exact sign test: the probability, under "each law equally likely to win a draw", of
/// a split at least as uneven as `wins` of `n` (ties left out before).
pub fn sign_test(wins: usize, n: usize) -> f64 {
    if n == 0 {
        return 1.0;
    }
    let k = wins.min(n - wins);
    // ln pmf(j) by recurrence from ln pmf(0) = −n ln 2: no overflow for large n.
    let mut ln_pmf = -(n as f64) * std::f64::consts::LN_2;
    let mut tail = 0.0;
    for j in 0..=k {
        tail += ln_pmf.exp();
        ln_pmf += ((n - j) as f64).ln() - ((j + 1) as f64).ln();
    }
    (2.0 * tail).min(1.0)
}

/// The nearest-rank percentile `q` in [0, 1] of `v` (NaN, a flight that never flew, counts as
/// the worst value).
pub fn percentile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s: Vec<f64> = v.iter().map(|x| if x.is_nan() { f64::INFINITY } else { *x }).collect();
    s.sort_by(f64::total_cmp);
    let rank = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len());
    s[rank - 1]
}

/// p50/p90/p99/max of a quantity over a cell's samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    /// Median.
    #[serde(with = "super::nonfinite")]
    pub p50: f64,
    /// 90th percentile.
    #[serde(with = "super::nonfinite")]
    pub p90: f64,
    /// 99th percentile.
    #[serde(with = "super::nonfinite")]
    pub p99: f64,
    /// Largest.
    #[serde(with = "super::nonfinite")]
    pub max: f64,
}

impl Spread {
    fn of(v: &[f64]) -> Self {
        Self { p50: percentile(v, 0.5), p90: percentile(v, 0.9), p99: percentile(v, 0.99), max: percentile(v, 1.0) }
    }
}

/// One scenario × law.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellReport {
    /// Scenario.
    pub scenario: Scenario,
    /// Law.
    pub law: Law,
    /// Samples flown.
    pub samples: usize,
    /// Samples that passed.
    pub passed: usize,
    /// Success rate.
    #[serde(with = "super::nonfinite")]
    pub success_rate: f64,
    /// 95 % Wilson interval of the success rate.
    pub success_ci95: (f64, f64),
    /// [m²] position MSE (N + E + D) over all samples.
    pub position_mse_m2: Spread,
    /// [m] largest position error over all samples.
    pub max_position_error_m: Spread,
    /// Failures by reason (a flight may fail for several).
    pub failures_by_reason: Vec<(String, usize)>,
    /// [µs] inner and outer compute p99, the largest over the samples (timing: varies run to run).
    pub worst_solver_p99_us: [f64; 2],
    /// Draws whose true vehicle has the vane authority for the reference's level trims
    /// (`trim_authority` ≤ 1).
    pub feasible: usize,
    /// Of those, the ones that passed.
    pub feasible_passed: usize,
    /// 95 % Wilson interval of the success rate among the feasible draws.
    pub feasible_success_ci95: (f64, f64),
}

/// The first law against another on the same draws.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedReport {
    /// Scenario.
    pub scenario: Scenario,
    /// The law compared (the campaign's first).
    pub law: Law,
    /// The law it is compared with.
    pub other: Law,
    /// Draws flown by both.
    pub pairs: usize,
    /// Draws on which `law` had the smaller position MSE.
    pub law_lower_mse: usize,
    /// Draws with equal MSE.
    pub ties: usize,
    /// Two-sided sign-test p-value of the split.
    pub sign_test_p: f64,
    /// Both passed.
    pub both_passed: usize,
    /// Only `law` passed.
    pub only_law_passed: usize,
    /// Only `other` passed.
    pub only_other_passed: usize,
    /// Neither passed.
    pub neither_passed: usize,
}

/// A worst sample, with the command that re-flies it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorstSample {
    /// Scenario.
    pub scenario: Scenario,
    /// Law.
    pub law: Law,
    /// Sample index.
    pub index: usize,
    /// Passed.
    pub passed: bool,
    /// Failure reasons.
    pub reasons: Vec<String>,
    /// [m²] position MSE.
    #[serde(with = "super::nonfinite")]
    pub position_mse_m2: f64,
    /// `dfuav-stack sim --config …`.
    pub command: String,
}

/// Failure rate of one law on one scenario against one drawn quantity (or the true vehicle's
/// `trim_authority`), in four equal-count bins (quartiles).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParameterEffect {
    /// Scenario.
    pub scenario: Scenario,
    /// Law.
    pub law: Law,
    /// The drawn quantity ([`DIMENSIONS`]).
    pub parameter: String,
    /// Upper edge of each bin.
    #[serde(with = "finite_or_text")]
    pub bin_upper: Vec<f64>,
    /// Failure rate in each bin.
    pub failure_rate: Vec<f64>,
    /// Largest minus smallest bin rate: how much the failures cluster on this quantity.
    pub spread: f64,
}

/// `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CampaignReport {
    /// Format tag.
    pub format: String,
    /// The campaign.
    pub campaign: CampaignFile,
    /// Flights recorded.
    pub flights: usize,
    /// Per scenario × law.
    pub cells: Vec<CellReport>,
    /// The first law against each other, on the same draws.
    pub paired: Vec<PairedReport>,
    /// Up to three worst samples per cell.
    pub worst: Vec<WorstSample>,
    /// Failures against each drawn quantity that varies.
    pub parameters: Vec<ParameterEffect>,
}

/// Serde for a list of numbers that may hold ±∞ (a trim authority where the true vehicle has no trim).
mod finite_or_text {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    struct One(#[serde(with = "super::super::nonfinite")] f64);

    pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
        v.iter().map(|x| One(*x)).collect::<Vec<_>>().serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        Ok(Vec::<One>::deserialize(d)?.into_iter().map(|o| o.0).collect())
    }
}

/// The value of drawn quantity `d` in a record (NaN where not drawn).
fn dim_value(r: &SampleRecord, d: usize) -> f64 {
    let w = &r.draw;
    match d {
        0..=8 => w.factors.map_or(f64::NAN, |f| f[d]),
        9 => w.w20_kt.unwrap_or(f64::NAN),
        10 => w.input_delay_cycles.map_or(f64::NAN, |x| x as f64),
        11 => w.state_delay_cycles.map_or(f64::NAN, |x| x as f64),
        _ => w.offset_ned_m[d - 12],
    }
}

fn opt(v: Option<f64>) -> String {
    v.map_or(String::new(), |x| format!("{x}"))
}

/// `samples.csv`: one row per flight, sorted; only what repeats bit for bit (no timing).
pub fn samples_csv(records: &[SampleRecord]) -> String {
    let mut s = String::from("scenario,law,index,seed");
    for d in DIMENSIONS {
        let _ = write!(s, ",{d}");
    }
    s.push_str(",passed,reasons,first_failure_s,position_mse_m2");
    for m in ["mse", "mae"] {
        for a in ["n", "e", "d", "phi", "theta", "psi"] {
            let _ = write!(s, ",{m}_{a}");
        }
    }
    s.push_str(",max_position_error_m,max_attitude_error_deg,touchdown_speed_m_s,touchdown_tilt_deg,max_ground_tilt_deg,max_constraint_violation");
    s.push_str(",tv_throttle,tv_aileron_rad,tv_elevator_rad,tv_rudder_rad,inner_iterations_p50,outer_iterations_p50,solver_failures,duration_s,trim_authority\n");
    for r in records {
        let _ = write!(s, "{},{},{},{}", r.scenario.name(), r.law.name(), r.draw.index, r.draw.seed);
        for d in 0..DIMENSIONS.len() {
            let v = dim_value(r, d);
            let _ = write!(s, ",{}", if v.is_nan() { String::new() } else { format!("{v}") });
        }
        let _ = write!(s, ",{},{},{},{}", r.passed, r.reasons.join(";"), opt(r.first_failure_s), r.pos_mse());
        for v in r.mse.iter().chain(&r.mae) {
            let _ = write!(s, ",{v}");
        }
        let _ = write!(
            s,
            ",{},{},{},{},{},{}",
            r.max_position_error_m,
            r.max_attitude_error_deg,
            opt(r.touchdown_speed_m_s),
            opt(r.touchdown_tilt_deg),
            r.max_ground_tilt_deg,
            r.max_constraint_violation
        );
        for v in r.input_total_variation {
            let _ = write!(s, ",{v}");
        }
        let _ = writeln!(
            s,
            ",{},{},{},{},{}",
            r.iterations_p50[0], r.iterations_p50[1], r.solver_failures, r.duration_s, r.trim_authority
        );
    }
    s
}

fn timing_csv(records: &[SampleRecord]) -> String {
    let mut s = String::from("scenario,law,index,inner_p99_us,outer_p99_us,wall_s\n");
    for r in records {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{}",
            r.scenario.name(),
            r.law.name(),
            r.draw.index,
            r.solver_p99_us[0],
            r.solver_p99_us[1],
            r.wall_s
        );
    }
    s
}

/// The report of sorted records.
pub fn build(c: &CampaignFile, records: &[SampleRecord], dir: &Path) -> CampaignReport {
    let mut cells = Vec::new();
    let mut worst = Vec::new();
    for sc in &c.scenarios {
        for law in &c.controllers {
            let rs: Vec<&SampleRecord> = records.iter().filter(|r| r.scenario == *sc && r.law == *law).collect();
            let n = rs.len();
            let passed = rs.iter().filter(|r| r.passed).count();
            let mut reasons: Vec<(String, usize)> = Vec::new();
            for r in &rs {
                for why in &r.reasons {
                    let key = why.split(':').next().unwrap_or(why).to_owned();
                    match reasons.iter_mut().find(|(k, _)| *k == key) {
                        Some(x) => x.1 += 1,
                        None => reasons.push((key, 1)),
                    }
                }
            }
            reasons.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
            let mse: Vec<f64> = rs.iter().map(|r| r.pos_mse()).collect();
            let maxe: Vec<f64> = rs.iter().map(|r| r.max_position_error_m).collect();
            let feasible = rs.iter().filter(|r| r.trim_authority <= 1.0).count();
            let feasible_passed = rs.iter().filter(|r| r.trim_authority <= 1.0 && r.passed).count();
            let worst_p99 =
                |i: usize| rs.iter().map(|r| r.solver_p99_us[i]).filter(|x| x.is_finite()).fold(0.0, f64::max);
            cells.push(CellReport {
                scenario: *sc,
                law: *law,
                samples: n,
                passed,
                success_rate: if n == 0 { f64::NAN } else { passed as f64 / n as f64 },
                success_ci95: wilson(passed, n),
                position_mse_m2: Spread::of(&mse),
                max_position_error_m: Spread::of(&maxe),
                failures_by_reason: reasons,
                worst_solver_p99_us: [worst_p99(0), worst_p99(1)],
                feasible,
                feasible_passed,
                feasible_success_ci95: wilson(feasible_passed, feasible),
            });
            let mut ranked = rs.clone();
            // Failed first, then by position MSE (NaN as the worst).
            let bad = |r: &SampleRecord| if r.pos_mse().is_nan() { f64::INFINITY } else { r.pos_mse() };
            ranked.sort_by(|a, b| {
                a.passed.cmp(&b.passed).then(bad(b).total_cmp(&bad(a))).then(a.draw.index.cmp(&b.draw.index))
            });
            for r in ranked.iter().take(3) {
                let file = dir.join("samples").join(sample_file_name(r.scenario, r.law, r.draw.index));
                worst.push(WorstSample {
                    scenario: *sc,
                    law: *law,
                    index: r.draw.index,
                    passed: r.passed,
                    reasons: r.reasons.clone(),
                    position_mse_m2: r.pos_mse(),
                    command: format!("dfuav-stack sim --config {}", file.display()),
                });
            }
        }
    }
    let mut paired = Vec::new();
    if let Some((first, others)) = c.controllers.split_first() {
        for sc in &c.scenarios {
            for other in others {
                let of = |law: Law| {
                    records.iter().filter(move |r| r.scenario == *sc && r.law == law).map(|r| (r.draw.index, r))
                };
                let b: std::collections::BTreeMap<usize, &SampleRecord> = of(*other).collect();
                let mut p = PairedReport {
                    scenario: *sc,
                    law: *first,
                    other: *other,
                    pairs: 0,
                    law_lower_mse: 0,
                    ties: 0,
                    sign_test_p: 1.0,
                    both_passed: 0,
                    only_law_passed: 0,
                    only_other_passed: 0,
                    neither_passed: 0,
                };
                for (i, x) in of(*first) {
                    let Some(y) = b.get(&i) else { continue };
                    p.pairs += 1;
                    let (ex, ey) = (x.pos_mse(), y.pos_mse());
                    let (ex, ey) =
                        (if ex.is_nan() { f64::INFINITY } else { ex }, if ey.is_nan() { f64::INFINITY } else { ey });
                    if ex < ey {
                        p.law_lower_mse += 1;
                    } else if ex == ey {
                        p.ties += 1;
                    }
                    match (x.passed, y.passed) {
                        (true, true) => p.both_passed += 1,
                        (true, false) => p.only_law_passed += 1,
                        (false, true) => p.only_other_passed += 1,
                        (false, false) => p.neither_passed += 1,
                    }
                }
                p.sign_test_p = sign_test(p.law_lower_mse, p.pairs - p.ties);
                paired.push(p);
            }
        }
    }
    let mut parameters = Vec::new();
    let dists = c.dists();
    for sc in &c.scenarios {
        for law in &c.controllers {
            let rs: Vec<&SampleRecord> = records.iter().filter(|r| r.scenario == *sc && r.law == *law).collect();
            if rs.is_empty() {
                continue;
            }
            let quantities = DIMENSIONS
                .iter()
                .enumerate()
                .filter(|(d, _)| dists[*d].is_some_and(|x| x.varies()))
                .map(|(d, n)| ((*n).to_owned(), rs.iter().map(|r| (dim_value(r, d), r.passed)).collect::<Vec<_>>()))
                .chain(std::iter::once((
                    "trim_authority".to_owned(),
                    rs.iter().map(|r| (r.trim_authority, r.passed)).collect(),
                )));
            for (name, mut v) in quantities {
                v.sort_by(|a, b| a.0.total_cmp(&b.0));
                let bins = 4usize.min(v.len());
                let (mut upper, mut rate) = (Vec::new(), Vec::new());
                for b in 0..bins {
                    let chunk = &v[b * v.len() / bins..(b + 1) * v.len() / bins];
                    upper.push(chunk.last().map_or(f64::NAN, |x| x.0));
                    rate.push(chunk.iter().filter(|x| !x.1).count() as f64 / chunk.len().max(1) as f64);
                }
                let hi = rate.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let lo = rate.iter().copied().fold(f64::INFINITY, f64::min);
                parameters.push(ParameterEffect {
                    scenario: *sc,
                    law: *law,
                    parameter: name,
                    bin_upper: upper,
                    failure_rate: rate,
                    spread: hi - lo,
                });
            }
        }
    }
    CampaignReport {
        format: "dfuav.campaign-report.v1".to_owned(),
        campaign: c.clone(),
        flights: records.len(),
        cells,
        paired,
        worst,
        parameters,
    }
}

/// The run file name of a sample.
pub fn sample_file_name(sc: Scenario, law: Law, index: usize) -> String {
    format!("{}-{}-{index:06}.toml", sc.name(), law.name())
}

fn pct(x: f64) -> String {
    format!("{:.1} %", 100.0 * x)
}

/// report.md.
pub fn markdown(rep: &CampaignReport) -> String {
    let c = &rep.campaign;
    let mut s = String::new();
    let _ = writeln!(s, "# Campaign `{}`\n", c.name);
    let _ = writeln!(
        s,
        "{} flights: {} samples ({}, seed {}) × {} scenarios × {} laws, disturbance set `{}`{}.\n",
        rep.flights,
        c.samples,
        c.sampling.name(),
        c.seed,
        c.scenarios.len(),
        c.controllers.len(),
        c.disturbance.name(),
        c.duration_s.map_or(String::new(), |t| format!(", first {t} s of each scenario"))
    );
    let drawn: Vec<String> =
        c.dists().iter().zip(DIMENSIONS).filter_map(|(d, n)| d.map(|d| format!("{n} {:?}", d.bounds()))).collect();
    let _ = writeln!(
        s,
        "Drawn: {}.\n",
        if drawn.is_empty() { "the turbulence and noise seed only".to_owned() } else { drawn.join(", ") }
    );
    let _ = writeln!(s, "## Success rate (95 % Wilson interval) and position error\n");
    let _ = writeln!(
        s,
        "| scenario | law | passed | success [95 % CI] | MSE p50 | p90 | p99 | max [m²] | max error p50 / p90 [m] | failures |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for x in &rep.cells {
        let why: Vec<String> = x.failures_by_reason.iter().map(|(k, n)| format!("{k} {n}")).collect();
        let _ = writeln!(
            s,
            "| {} | {} | {}/{} | {} [{}, {}] | {:.3} | {:.3} | {:.3} | {:.3} | {:.2} / {:.2} | {} |",
            x.scenario.name(),
            x.law.name(),
            x.passed,
            x.samples,
            pct(x.success_rate),
            pct(x.success_ci95.0),
            pct(x.success_ci95.1),
            x.position_mse_m2.p50,
            x.position_mse_m2.p90,
            x.position_mse_m2.p99,
            x.position_mse_m2.max,
            x.max_position_error_m.p50,
            x.max_position_error_m.p90,
            if why.is_empty() { "-".to_owned() } else { why.join(", ") }
        );
    }
    if c.controllers.len() > 1 {
        let _ = writeln!(s, "\n## Side by side\n");
        let head: Vec<String> = c.controllers.iter().map(|l| format!("{} success", l.name())).collect();
        let mse: Vec<String> = c.controllers.iter().map(|l| format!("{} MSE p50 / p90 [m²]", l.name())).collect();
        let _ = writeln!(s, "| scenario | {} | {} |", head.join(" | "), mse.join(" | "));
        let _ = writeln!(s, "|---|{}", "---|".repeat(2 * c.controllers.len()));
        for sc in &c.scenarios {
            let cells: Vec<&CellReport> = rep.cells.iter().filter(|x| x.scenario == *sc).collect();
            let succ: Vec<String> =
                cells.iter().map(|x| format!("{} ({}/{})", pct(x.success_rate), x.passed, x.samples)).collect();
            let err: Vec<String> =
                cells.iter().map(|x| format!("{:.3} / {:.3}", x.position_mse_m2.p50, x.position_mse_m2.p90)).collect();
            let _ = writeln!(s, "| {} | {} | {} |", sc.name(), succ.join(" | "), err.join(" | "));
        }
    }
    let _ = writeln!(s, "\n## Success among the draws the true vehicle can fly\n");
    let _ = writeln!(
        s,
        "A draw is feasible when its true vehicle's level trims along the reference need at most the vane limit \
         (`trim_authority` <= 1, a lower bound of what the flight needs): above it no law can fly the reference.\n"
    );
    let _ = writeln!(
        s,
        "| scenario | law | feasible draws | passed of those | success [95 % CI] | infeasible draws passed |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for x in &rep.cells {
        let rate = if x.feasible == 0 { f64::NAN } else { x.feasible_passed as f64 / x.feasible as f64 };
        let _ = writeln!(
            s,
            "| {} | {} | {}/{} | {} | {} [{}, {}] | {}/{} |",
            x.scenario.name(),
            x.law.name(),
            x.feasible,
            x.samples,
            x.feasible_passed,
            pct(rate),
            pct(x.feasible_success_ci95.0),
            pct(x.feasible_success_ci95.1),
            x.passed - x.feasible_passed,
            x.samples - x.feasible
        );
    }
    if !rep.paired.is_empty() {
        let _ = writeln!(s, "\n## Paired on the same draws\n");
        let _ = writeln!(
            s,
            "| scenario | law vs other | lower MSE on | sign test p | both pass | only law | only other | neither |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
        for p in &rep.paired {
            let _ = writeln!(
                s,
                "| {} | {} vs {} | {}/{} ({} ties) | {:.3} | {} | {} | {} | {} |",
                p.scenario.name(),
                p.law.name(),
                p.other.name(),
                p.law_lower_mse,
                p.pairs,
                p.ties,
                p.sign_test_p,
                p.both_passed,
                p.only_law_passed,
                p.only_other_passed,
                p.neither_passed
            );
        }
    }
    let clusters: Vec<&ParameterEffect> = {
        let mut v: Vec<&ParameterEffect> = rep.parameters.iter().filter(|p| p.spread > 0.0).collect();
        v.sort_by(|a, b| b.spread.total_cmp(&a.spread).then(a.parameter.cmp(&b.parameter)));
        v
    };
    let _ = writeln!(s, "\n## Where the failures cluster\n");
    if clusters.is_empty() {
        let _ = writeln!(s, "No drawn quantity changes the failure rate (no failures, or none varies).");
    } else {
        let _ = writeln!(
            s,
            "Failure rate per quartile of each drawn quantity and of the true vehicle's trim authority, per scenario and law, largest spread first (at most 16 rows; all in report.json).\n"
        );
        let _ =
            writeln!(s, "| scenario | law | quantity | quartile upper edges | failure rate per quartile | spread |");
        let _ = writeln!(s, "|---|---|---|---|---|---|");
        for p in clusters.iter().take(16) {
            let edges: Vec<String> = p.bin_upper.iter().map(|x| format!("{x:.3}")).collect();
            let rates: Vec<String> = p.failure_rate.iter().map(|x| pct(*x)).collect();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} |",
                p.scenario.name(),
                p.law.name(),
                p.parameter,
                edges.join(", "),
                rates.join(", "),
                pct(p.spread)
            );
        }
    }
    let _ = writeln!(s, "\n## Worst samples (re-fly each alone)\n");
    for w in &rep.worst {
        let _ = writeln!(
            s,
            "- {} {} #{}: {}, position MSE {:.3} m²: `{}`",
            w.scenario.name(),
            w.law.name(),
            w.index,
            if w.passed { "passed".to_owned() } else { format!("failed ({})", w.reasons.join(", ")) },
            w.position_mse_m2,
            w.command
        );
    }
    let _ = writeln!(
        s,
        "\nFigures: figures/success.png, figures/cdf_<scenario>.png, figures/failures_vs_parameters.png. Timing (solver p99, wall time per flight) in timing.csv."
    );
    s
}

/// Writes every report file into `dir`; returns report.md.
pub fn write(
    dir: &Path,
    c: &CampaignFile,
    draws: &Draws,
    tunings: &Tunings,
    records: Vec<SampleRecord>,
) -> Result<String> {
    let records = super::sorted(c, records)?;
    let rep = build(c, &records, dir);
    let md = markdown(&rep);
    let files = [
        ("samples.csv", samples_csv(&records)),
        ("timing.csv", timing_csv(&records)),
        ("report.json", serde_json::to_string_pretty(&rep)? + "\n"),
        ("report.md", md.clone()),
    ];
    for (name, text) in files {
        let p = dir.join(name);
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
    }
    let samples = dir.join("samples");
    std::fs::create_dir_all(&samples)?;
    for w in &rep.worst {
        let cfg = c.run_config(draws, w.scenario, w.law, w.index, tunings);
        runfile::write_run_file(&cfg, &samples.join(sample_file_name(w.scenario, w.law, w.index)))?;
    }
    super::figures::campaign_figures(&dir.join("figures"), &rep, &records).context("drawing the campaign figures")?;
    Ok(md)
}

/// Reads `report.json` back.
pub fn read(dir: &Path) -> Result<CampaignReport> {
    let p = dir.join("report.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not a campaign report", p.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_intervals() {
        // Reference values: Brown, Cai & DasGupta (2001) / any statistics package (z = 1.96).
        let close = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).abs() < 5e-4 && (a.1 - b.1).abs() < 5e-4;
        assert!(close(wilson(0, 20), (0.0, 0.1611)), "{:?}", wilson(0, 20));
        assert!(close(wilson(20, 20), (0.8389, 1.0)), "{:?}", wilson(20, 20));
        assert!(close(wilson(7, 10), (0.3968, 0.8922)), "{:?}", wilson(7, 10));
        assert!(close(wilson(190, 200), (0.9104, 0.9726)), "{:?}", wilson(190, 200));
    }

    #[test]
    fn sign_test_matches_the_binomial() {
        // 9 of 10: P(X <= 1) = 11/1024, two-sided 0.0215.
        assert!((sign_test(9, 10) - 22.0 / 1024.0).abs() < 1e-12);
        assert!((sign_test(5, 10) - 1.0).abs() < 1e-12);
        assert!(sign_test(0, 2000) < 1e-300 || sign_test(0, 2000) == 0.0);
        assert!((sign_test(1000, 2000) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn percentiles_are_nearest_rank_and_treat_nan_as_worst() {
        let v = [5.0, 1.0, 3.0, 2.0, 4.0];
        assert_eq!(percentile(&v, 0.5), 3.0);
        assert_eq!(percentile(&v, 0.9), 5.0);
        assert_eq!(percentile(&v, 1.0), 5.0);
        assert_eq!(percentile(&[1.0, f64::NAN], 1.0), f64::INFINITY);
    }
}
