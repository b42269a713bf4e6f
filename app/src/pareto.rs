//! `dfuav-stack compare --pareto`: the equal-effort view of issue 12 (item 5).
//!
//! Each law's own knobs (MPC horizon and `r_delta`, LQTI `q_int`) move its input activity over
//! ranges that do not overlap, so a sweep of them cannot say which law tracks better *at equal
//! effort*. This sweep moves a knob the laws share, the same way for all three: a multiplier on
//! both loops' input weights (`cascade.outer.r` and `cascade.inner.r`, on top of the per-point
//! multipliers of `[cascade.points]`), each law otherwise flying its tuning as `compare` does (the
//! MPC and the LQTI with the same models, estimator and feedforward; the paper's LQTI with the
//! LQTI's tuning, without feedforward). Per scenario, on the held-out seeds, wind set: each law's
//! mean position MSE against its mean input total variation, one curve per law (`pareto.png`, one
//! panel per scenario), and a table (`pareto.md`, `pareto.csv`) that says which law has the
//! smaller error at equal effort: each curve through the law's points whose flights all passed
//! their outcome criteria, both curves interpolated (piecewise linear in ln MSE against
//! total variation, over the candidates sorted by total variation) on the overlap of their
//! effort ranges, at [`OVERLAP_SAMPLES`] evenly spaced efforts; "no overlap" when the ranges are
//! disjoint.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;

use crate::compare::{LAWS, Law, Tunings, fly_all, pos_mse};
use runfile::{Disturbance, SimConfig};

/// Multipliers of both loops' input weights swept by default.
pub const INPUT_WEIGHTS: [f64; 6] = [0.25, 0.5, 1.0, 2.0, 4.0, 8.0];
/// Efforts sampled on the overlap of two curves.
pub const OVERLAP_SAMPLES: usize = 9;

/// One point of a law's curve: the mean over the seeds at one multiplier.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Point {
    /// The input-weight multiplier.
    pub input_weight: f64,
    /// [m²] mean position MSE over the seeds.
    pub mse_m2: f64,
    /// Mean input total variation over the seeds (throttle and vanes in their own units, summed).
    pub total_variation: f64,
    /// Flights of this point that failed their outcome criteria.
    pub failed: usize,
}

/// The sweep: per scenario and law, its points in multiplier order.
pub struct Sweep {
    /// The seeds flown.
    pub seeds: Vec<u64>,
    /// The multipliers.
    pub input_weights: Vec<f64>,
    /// (scenario, law, points).
    pub curves: Vec<(Scenario, Law, Vec<Point>)>,
    /// Multipliers the design refused, per scenario and law, with the reason.
    pub refused: Vec<String>,
}

/// The cascade of `law` with both loops' input weights multiplied by `k`.
pub fn scaled(tunings: &Tunings, law: Law, k: f64) -> runfile::cascade::CascadeConfig {
    let mut c = tunings.of(law).clone();
    for r in c.outer.r.iter_mut().chain(c.inner.r.iter_mut()) {
        *r *= k;
    }
    c
}

/// Flies every compared scenario × law × multiplier × seed (wind set) on `jobs` workers.
pub fn sweep(seeds: &[u64], input_weights: &[f64], jobs: usize, tunings: &Tunings) -> Result<Sweep> {
    let mut keys = Vec::new();
    for sc in Scenario::COMPARED {
        for law in LAWS {
            for &k in input_weights {
                for &seed in seeds {
                    keys.push((sc, law, k, seed));
                }
            }
        }
    }
    let runs: Vec<(SimConfig, Option<std::path::PathBuf>)> = keys
        .iter()
        .map(|&(sc, law, k, seed)| {
            let mut base = SimConfig::new(sc, ControllerKind::Mpc, Disturbance::Wind, seed);
            base.cascade = scaled(tunings, law, k);
            (law.config(&base), None)
        })
        .collect();
    let mut flown = Vec::with_capacity(runs.len());
    let mut refused = Vec::new();
    for (r, &(sc, law, k, seed)) in fly_all(&runs, jobs).into_iter().zip(&keys) {
        // A multiplier the design refuses (no stabilising DARE at some operating point) is a point
        // the law cannot fly: left out of its curve and listed.
        let r = match r {
            Ok(r) => r,
            Err(e) => {
                if seed == seeds[0] {
                    refused.push(format!("{} {} input weight x{k}: {e:#}", sc.name(), law.name()));
                }
                flown.push((sc, law, k, f64::NAN, f64::NAN, true));
                continue;
            }
        };
        let tv = r.summary.total_variation();
        let failed = !r.summary.outcome.passed;
        flown.push((sc, law, k, pos_mse(&r.summary), tv, failed));
    }
    let mut curves = Vec::new();
    for sc in Scenario::COMPARED {
        for law in LAWS {
            let points = input_weights
                .iter()
                .map(|&k| {
                    let of: Vec<_> = flown.iter().filter(|f| f.0 == sc && f.1 == law && f.2 == k).collect();
                    let n = of.len() as f64;
                    Point {
                        input_weight: k,
                        mse_m2: of.iter().map(|f| f.3).sum::<f64>() / n,
                        total_variation: of.iter().map(|f| f.4).sum::<f64>() / n,
                        failed: of.iter().filter(|f| f.5).count(),
                    }
                })
                .collect();
            curves.push((sc, law, points));
        }
    }
    Ok(Sweep { seeds: seeds.to_vec(), input_weights: input_weights.to_vec(), curves, refused })
}

/// A curve as (total variation, ln MSE), sorted by total variation: the points whose flights all
/// passed their outcome criteria (a failed flight's error says how it failed, not how well it
/// tracked: its point is in the table, not on the curve).
fn curve(points: &[Point]) -> Vec<(f64, f64)> {
    let mut c: Vec<(f64, f64)> = points
        .iter()
        .filter(|p| p.failed == 0 && p.total_variation.is_finite() && p.mse_m2.is_finite() && p.mse_m2 > 0.0)
        .map(|p| (p.total_variation, p.mse_m2.ln()))
        .collect();
    c.sort_by(|a, b| a.0.total_cmp(&b.0));
    c
}

/// Piecewise-linear interpolation of a sorted curve at `x`, held at its ends outside its range
/// (an overlap's end computed a rounding past a curve's last point takes that point's value).
fn interpolate(c: &[(f64, f64)], x: f64) -> f64 {
    let (Some(first), Some(last)) = (c.first(), c.last()) else { return f64::NAN };
    if x <= first.0 {
        return first.1;
    }
    if x >= last.0 {
        return last.1;
    }
    for w in c.windows(2) {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        if x >= x0 && x <= x1 {
            return if x1 > x0 { y0 + (y1 - y0) * (x - x0) / (x1 - x0) } else { y0.min(y1) };
        }
    }
    last.1
}

/// Two laws at equal effort.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// The effort ranges do not overlap.
    NoOverlap,
    /// On the overlap [lo, hi]: at how many of the sampled efforts `a` had the smaller error, of
    /// how many, and the geometric mean of MSE(a) / MSE(b) over them.
    Overlap {
        /// Overlap start (total variation).
        lo: f64,
        /// Overlap end.
        hi: f64,
        /// Efforts at which the first law's error is the smaller.
        a_lower: usize,
        /// Efforts sampled.
        samples: usize,
        /// Geometric mean of the MSE ratio (first law over second).
        ratio: f64,
    },
}

/// The first law against the second at equal effort, on the overlap of their curves.
pub fn at_equal_effort(a: &[Point], b: &[Point]) -> Verdict {
    let (ca, cb) = (curve(a), curve(b));
    if ca.is_empty() || cb.is_empty() {
        return Verdict::NoOverlap;
    }
    let lo = ca[0].0.max(cb[0].0);
    let hi = ca[ca.len() - 1].0.min(cb[cb.len() - 1].0);
    if hi < lo || hi.is_nan() || lo.is_nan() {
        return Verdict::NoOverlap;
    }
    let n = if hi > lo { OVERLAP_SAMPLES } else { 1 };
    let (mut a_lower, mut log_ratio) = (0, 0.0);
    for i in 0..n {
        let x = if n == 1 || i == 0 {
            lo
        } else if i == n - 1 {
            hi
        } else {
            lo + (hi - lo) * i as f64 / (n - 1) as f64
        };
        let d = interpolate(&ca, x) - interpolate(&cb, x);
        a_lower += usize::from(d < 0.0);
        log_ratio += d;
    }
    Verdict::Overlap { lo, hi, a_lower, samples: n, ratio: (log_ratio / n as f64).exp() }
}

fn verdict_text(v: &Verdict, a: &str, b: &str) -> String {
    match v {
        Verdict::NoOverlap => "no overlap".to_owned(),
        Verdict::Overlap { lo, hi, a_lower, samples, ratio } => {
            let who = if *a_lower == *samples {
                format!("{a} lower")
            } else if *a_lower == 0 {
                format!("{b} lower")
            } else {
                format!("mixed ({a} lower at {a_lower}/{samples})")
            };
            format!("{who}; TV {lo:.1}-{hi:.1}, MSE ratio {ratio:.2}")
        }
    }
}

/// Writes `pareto.md`, `pareto.csv` and `pareto.png` into `out`; returns the Markdown.
pub fn write(out: &Path, s: &Sweep) -> Result<String> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let seeds: Vec<String> = s.seeds.iter().map(u64::to_string).collect();
    let ks: Vec<String> = s.input_weights.iter().map(|k| format!("x{k}")).collect();
    let of = |sc: Scenario, law: Law| -> &[Point] {
        s.curves.iter().find(|c| c.0 == sc && c.1 == law).map_or(&[][..], |c| c.2.as_slice())
    };
    let mut md = format!(
        "# Equal effort (dfuav-stack compare --pareto, held-out seeds {}, wind set)\n\n\
         Both loops' input weights (`cascade.outer.r`, `cascade.inner.r`) multiplied by {} for every law, each \
         law otherwise on its tuning. Per point: mean position MSE [m²] over the seeds / mean input total \
         variation (failed flights in brackets). At equal effort: each law's curve through its points with \
         no failed flight, both curves interpolated on the overlap of their total-variation ranges ({OVERLAP_SAMPLES} efforts, linear in ln MSE); the ratio is the geometric \
         mean of MSE(MPC) / MSE(other) there.\n\n",
        seeds.join(", "),
        ks.join(", ")
    );
    md.push_str("| scenario | MPC vs LQTI at equal effort | MPC vs LQTI paper at equal effort |\n|---|---|---|\n");
    let pair = |a: &[Point], b: &[Point], an: &str, bn: &str| -> String {
        for (pts, n) in [(a, an), (b, bn)] {
            if curve(pts).is_empty() {
                return format!("no overlap ({n}: no point with every flight passed)");
            }
        }
        verdict_text(&at_equal_effort(a, b), an, bn)
    };
    for sc in Scenario::COMPARED {
        let m = of(sc, Law::Mpc);
        let _ = writeln!(
            md,
            "| {} | {} | {} |",
            sc.name(),
            pair(m, of(sc, Law::Lqti), "MPC", "LQTI"),
            pair(m, of(sc, Law::LqtiPaper), "MPC", "LQTI paper"),
        );
    }
    let _ = writeln!(
        md,
        "\n## The curves\n\n| scenario | law | {} |\n|---|---|{}",
        ks.join(" | "),
        "---|".repeat(ks.len())
    );
    let mut csv = String::from("scenario,law,input_weight,mse_m2,total_variation,failed\n");
    for sc in Scenario::COMPARED {
        for law in LAWS {
            let pts = of(sc, law);
            let cells: Vec<String> = pts
                .iter()
                .map(|p| {
                    let f = if p.failed > 0 { format!(" ({})", p.failed) } else { String::new() };
                    format!("{:.3} / {:.1}{f}", p.mse_m2, p.total_variation)
                })
                .collect();
            let _ = writeln!(md, "| {} | {} | {} |", sc.name(), law.name(), cells.join(" | "));
            for p in pts {
                let _ = writeln!(
                    csv,
                    "{},{},{},{},{},{}",
                    sc.name(),
                    law.name(),
                    p.input_weight,
                    p.mse_m2,
                    p.total_variation,
                    p.failed
                );
            }
        }
    }
    let panels: Vec<crate::figures::ParetoPanel> = Scenario::COMPARED
        .iter()
        .map(|&sc| {
            let series = LAWS
                .iter()
                .map(|&law| {
                    let pts = curve(of(sc, law)).into_iter().map(|(x, y)| (x, y / std::f64::consts::LN_10)).collect();
                    (law.name(), pts)
                })
                .collect();
            (sc.name().to_owned(), series)
        })
        .collect();
    crate::figures::pareto_grid(
        &out.join("pareto.png"),
        &format!(
            "position MSE against input activity, input weights x{}..x{}, seeds {}",
            s.input_weights[0],
            s.input_weights[s.input_weights.len() - 1],
            seeds.join(", ")
        ),
        &panels,
    )?;
    if !s.refused.is_empty() {
        let _ = writeln!(md, "\nRefused by the design (left out of the curves):\n");
        for r in &s.refused {
            let _ = writeln!(md, "- {r}");
        }
    }
    for (name, text) in [("pareto.md", &md), ("pareto.csv", &csv)] {
        let p = out.join(name);
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pts(v: &[(f64, f64)]) -> Vec<Point> {
        v.iter().map(|&(tv, mse)| Point { input_weight: 1.0, mse_m2: mse, total_variation: tv, failed: 0 }).collect()
    }

    #[test]
    fn disjoint_effort_ranges_have_no_overlap() {
        let a = pts(&[(10.0, 1.0), (20.0, 0.5)]);
        let b = pts(&[(30.0, 0.4), (40.0, 0.2)]);
        assert_eq!(at_equal_effort(&a, &b), Verdict::NoOverlap);
    }

    #[test]
    fn the_lower_curve_on_the_overlap_wins_at_every_sampled_effort() {
        // a: MSE 1 at TV 10 to 0.25 at TV 30; b: 2 at TV 20 to 0.5 at TV 40. On [20, 30] a is lower.
        let a = pts(&[(10.0, 1.0), (30.0, 0.25)]);
        let b = pts(&[(20.0, 2.0), (40.0, 0.5)]);
        let Verdict::Overlap { lo, hi, a_lower, samples, ratio } = at_equal_effort(&a, &b) else {
            panic!("the ranges overlap")
        };
        assert_eq!((lo, hi, a_lower, samples), (20.0, 30.0, OVERLAP_SAMPLES, OVERLAP_SAMPLES));
        assert!(ratio < 1.0, "{ratio}");
        let Verdict::Overlap { a_lower, .. } = at_equal_effort(&b, &a) else { panic!() };
        assert_eq!(a_lower, 0);
    }

    #[test]
    fn a_point_with_a_failed_flight_is_not_on_the_curve() {
        let mut a = pts(&[(10.0, 1.0), (30.0, 0.25), (50.0, 500.0)]);
        a[2].failed = 1;
        let b = pts(&[(40.0, 0.2), (60.0, 0.1)]);
        assert_eq!(at_equal_effort(&a, &b), Verdict::NoOverlap, "a's curve ends at TV 30");
    }

    #[test]
    fn two_laws_on_one_curve_are_even_at_equal_effort() {
        // fb's MPC and LQTI curves of a sweep (2026-12-21), alike to four digits: the last effort
        // sampled fell a rounding past the MPC curve's end, and the interpolation then took the
        // curve's other end (ratio 1.16 reported for curves that are one).
        let a = pts(&[
            (117.21602303670578, 0.1369501845016523),
            (83.57361644145085, 0.18334776687610987),
            (61.227517225693475, 0.25550243818557977),
            (46.55350113951255, 0.3656056240229767),
            (36.65394040017804, 0.5372252869273322),
        ]);
        let b = pts(&[
            (117.23619573857873, 0.13696795405814344),
            (83.57215752105894, 0.183348403847644),
            (61.22615220769854, 0.2555026898887569),
            (46.55270038868053, 0.36560552221024084),
            (36.65337890146091, 0.537225313384031),
        ]);
        for (x, y) in [(&a, &b), (&b, &a)] {
            let Verdict::Overlap { ratio, .. } = at_equal_effort(x, y) else { panic!("they overlap") };
            assert!((ratio - 1.0).abs() < 1e-3, "{ratio}");
        }
        let c = curve(&a);
        assert_eq!(interpolate(&c, 1e9), c[c.len() - 1].1, "held at the last point");
        assert_eq!(interpolate(&c, -1.0), c[0].1, "held at the first point");
    }

    #[test]
    fn crossing_curves_are_mixed() {
        let a = pts(&[(10.0, 1.0), (30.0, 1.0)]);
        let b = pts(&[(10.0, 2.0), (30.0, 0.5)]);
        let Verdict::Overlap { a_lower, samples, .. } = at_equal_effort(&a, &b) else { panic!() };
        assert!(a_lower > 0 && a_lower < samples, "{a_lower}/{samples}");
    }

    #[test]
    fn the_sweep_scales_both_loops_input_weights_and_nothing_else() {
        let t = Tunings::default();
        let c = scaled(&t, Law::Lqti, 4.0);
        assert_eq!(c.outer.r.map(|r| r / 4.0), t.lqti.outer.r);
        assert_eq!(c.inner.r.map(|r| r / 4.0), t.lqti.inner.r);
        assert_eq!((c.outer.q, c.outer.q_int, c.inner.q), (t.lqti.outer.q, t.lqti.outer.q_int, t.lqti.inner.q));
    }
}
