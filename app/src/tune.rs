//! `dfuav-stack tune`: one documented, automatic tuning procedure for both laws, on training seeds.
//!
//! 0. **The attitude loop's rudder weight, for robustness.** The rudder turns the vehicle about
//!    its duct axis, whose inertia is 6.4 times smaller than the transverse ones: with one weight
//!    for all three vanes that axis gets by far the fastest loop, and on vehicles with more vane
//!    lift than nominal it falls into a rudder limit cycle at transition speeds. A multiplier on
//!    `cascade.inner.r`'s rudder entry is swept; each value is flown by both laws on a training
//!    campaign of uncertain vehicles (the robustness set's ±30 % draws, campaign seed = the first
//!    training seed, [`ROBUST_SAMPLES`] draws of htol, ltoh and fb), a flight that fails its
//!    outcome criteria counting as ln(1000); the value with the smallest sum of both laws'
//!    scores is kept for both.
//! 1. **Shared weights.** The position weight of the position loop (a multiplier on
//!    `cascade.outer.q`'s position entries) is swept; each value is flown by the MPC and the LQTI
//!    with their own knobs at their defaults, and the value with the smallest sum of both laws'
//!    scores is kept for both: the laws share Q and R.
//! 2. **Each law's own knobs**, by the same grid search at the shared weights: the MPC's horizon,
//!    move blocking and input-increment weight `r_delta` (down to ×0, so that the grid holds the
//!    LQR limit in which the MPC's unconstrained move is the LQTI's), then from the best of those its integral action
//!    (`mpc_integral`, the LQTI's integrator in its prediction model) over the `q_int` grid, in
//!    the position loop alone and in both loops; the LQTI's integral weights `q_int` over the
//!    same grid (both loops). Candidates within 0.005 of the best score are ties: each is
//!    rescored on [`TIE_SEEDS`] (seeds neither the training nor `compare` uses) and the best
//!    pooled score wins; a tie that survives goes to the first in grid order (the cheapest: the
//!    shortest horizon, the MPC without integrator). ([`settle`]; before, the first in grid order
//!    won every tie, which decided the LQTI's integral weight between ×0.03125 and ×0.125 at
//!    training scores −1.078 and −1.075 and with it the hover verdict of `compare`.)
//!
//! 3. **Per operating point**, the shared weights' multipliers (`[cascade.points]`: position
//!    weight, input weight of both loops), class by class, on the scenarios that live there: the
//!    hover point on the hover scenarios (arbitrary, adh, fb, lr, pirouette) and the autonomous
//!    mission (its climb, descent and landing fly the hover point), then the transition points on
//!    htol, ltoh and the mission (with the hover point's choice in force: all start and end in
//!    hover), then the cruise point on slf. (Without the mission the hover point took input
//!    weight ×0.5, which lost the mission's climb with both LQTIs on every held-out seed.) Each candidate of [`POINT_GRID`] is flown by both laws
//!    at their step-2 knobs and the one with the smallest sum of both laws' scores is kept for both
//!    (ties within [`TIE`] per law-sum are settled on the tie seeds in the same way).
//!
//! The estimator's mass adaptation (`cascade.estimator.mass_adaptation`) is set by rule, not
//! scored: every candidate of every step flies with it on where the candidate's law integrates in
//! both loops (the LQTI always, the MPC with `mpc_integral` in both; [`mass_adaptation_for`]), and
//! off otherwise, and the run files are written so. (Until 2026-12-21 every candidate flew with
//! it off and the tuned files got it by hand.)
//!
//! A score is the mean over every compared scenario × training seed × disturbance set of
//! [`SETS`] (wind, and wind + ±30 % uncertainty: the vehicle drawn per seed) of ln(position MSE
//! [m²]), a flight that fails its outcome criteria (diverged, crashed, tipped over, left its
//! reference, or in an actuator limit cycle: `[outcome]`) counting as ln(1000): a geometric mean,
//! so that no one scenario dominates and a failure costs more than any flight. (Steps 1 and 2
//! counted only a diverged flight as failed: a tuning whose flights crashed or limit-cycled
//! without diverging scored by their position MSE, and the LQTI's integral weight that loses the
//! autonomous mission's climb on a training seed was chosen.) The chosen tunings are written as run files
//! (`mpc.toml`, `lqti.toml`), with `report.md` (every candidate's score, geometric-mean MSE,
//! input total variation and failures) and `pareto.png` (each law's error against its input
//! activity over its own knobs). `compare --tuning DIR` flies them on other seeds.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;

use crate::compare::{Law, fly_all, pos_mse};
use dfuav::schedule::{PointClass, PointsConfig, WeightScale};
use flight::summary::Summary;
use runfile::cascade::CascadeConfig;
use runfile::{Disturbance, SimConfig};

/// [default training seeds] disjoint from `compare`'s default held-out seeds. Six since
/// 2026-12-21 (three before): a flight that fails its outcome counts as ln 1000, so on three seeds
/// (54 flights per law and step) one failed flight moved a score by about 0.15, more than the
/// differences the steps decide, and the choice of an integral weight followed one or two
/// training vehicles (docs/control.md, Tuning).
pub const TRAINING_SEEDS: [u64; 6] = [101, 102, 103, 104, 105, 106];

/// The disturbance sets of steps 1-3, both of `compare`'s: scored on the wind set alone, the
/// procedure took the largest weights the nominal vehicle flies (position x4, input x0.5 at hover)
/// and the MPC passed 18 of 36 held-out flights under uncertainty, against 27 at the previous tuning.
pub const SETS: [Disturbance; 2] = [Disturbance::Wind, Disturbance::WindUncertainty];

/// Rudder-weight multipliers of step 0.
const RUDDER_WEIGHT: [f64; 4] = [1.0, 2.0, 4.0, 8.0];
/// Draws of step 0's training campaign.
pub const ROBUST_SAMPLES: usize = 16;
/// Scenarios of step 0's training campaign.
const ROBUST_SCENARIOS: [Scenario; 3] = [Scenario::Htol, Scenario::Ltoh, Scenario::Fb];

/// Position-weight multipliers of step 1.
const POSITION_WEIGHT: [f64; 6] = [0.5, 1.0, 2.0, 4.0, 8.0, 16.0];
/// MPC horizons of step 2 [steps of the position loop].
const MPC_HORIZON: [usize; 3] = [15, 25, 40];
/// MPC `r_delta` multipliers of step 2. ×0 is the LQR limit (increments unweighted): until
/// 2026-12-21 the grid began at ×0.0625, the MPC chose that edge, and it could not reach the
/// configuration in which its unconstrained move is the LQTI's.
const MPC_R_DELTA: [f64; 5] = [0.0, 0.0625, 0.25, 1.0, 4.0];
/// MPC move blocking of step 2 (`cascade.outer.move_block`: decisions held that many steps), the
/// cheaper first. Fixed at 2 until 2026-12-21; 1 is the plan an LQR would choose.
const MPC_MOVE_BLOCK: [usize; 2] = [2, 1];
/// `q_int` multipliers of step 2: the LQTI's integral weight, and the MPC's when it takes
/// integral action (the same grid for both laws).
/// Geometric by 2 throughout (until 2026-12-20 it went by 4 above ×0.25, and the MPC's position-loop
/// integral chose ×0.25, next to the gap).
const Q_INT: [f64; 11] = [0.015625, 0.03125, 0.0625, 0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0];
/// Step 3's candidates per class of operating point: (position-weight, input-weight) multipliers,
/// the unchanged weights first.
pub const POINT_GRID: [(f64, f64); 9] =
    [(1.0, 1.0), (0.5, 1.0), (2.0, 1.0), (1.0, 0.5), (1.0, 2.0), (0.5, 0.5), (2.0, 2.0), (2.0, 0.5), (0.5, 2.0)];
/// The scenarios that live at each class of operating point (step 3).
fn point_scenarios(class: PointClass) -> &'static [Scenario] {
    match class {
        PointClass::Hover => {
            &[Scenario::Arbitrary, Scenario::Adh, Scenario::Fb, Scenario::Lr, Scenario::Pirouette, Scenario::Autonomous]
        }
        PointClass::Transition => &[Scenario::Htol, Scenario::Ltoh, Scenario::Autonomous],
        PointClass::Cruise => &[Scenario::Slf],
    }
}
/// [m²] the position MSE a failed flight counts as.
const FAILED_MSE: f64 = 1000.0;

/// What one candidate tuning scored.
#[derive(Debug, Clone)]
pub struct Score {
    /// The candidate, in words.
    pub what: String,
    /// Mean ln(position MSE) over scenarios × seeds (lower is better).
    pub score: f64,
    /// Mean input total variation (the effort the score was bought with).
    pub total_variation: f64,
    /// Flights that failed their outcome criteria.
    pub failures: usize,
    /// The tuning.
    pub cascade: CascadeConfig,
}

impl Score {
    /// exp(score): the geometric-mean position MSE [m²].
    pub fn geometric_mse(&self) -> f64 {
        self.score.exp()
    }
}

/// [`evaluate_on`] the compared scenarios; a tuning the design refuses scores as all its flights
/// failed ([`refused`]), as in every step of the procedure.
fn evaluate(law: Law, what: String, cascade: &CascadeConfig, seeds: &[u64], jobs: usize) -> Result<Score> {
    let flights = Scenario::COMPARED.len() * seeds.len() * SETS.len();
    or_refused(evaluate_on(&Scenario::COMPARED, law, what.clone(), cascade, seeds, jobs), what, cascade, flights)
}

/// [`evaluate`] on `scenarios` only (each on every seed and set of [`SETS`]).
fn evaluate_on(
    scenarios: &[Scenario],
    law: Law,
    what: String,
    cascade: &CascadeConfig,
    seeds: &[u64],
    jobs: usize,
) -> Result<Score> {
    let runs: Vec<(SimConfig, Option<std::path::PathBuf>)> = scenarios
        .iter()
        .flat_map(|&sc| seeds.iter().flat_map(move |&seed| SETS.map(|set| (sc, seed, set))))
        .map(|(sc, seed, set)| {
            let mut c = SimConfig::new(sc, ControllerKind::Mpc, set, seed);
            c.cascade = cascade.clone();
            c.cascade.estimator.mass_adaptation = mass_adaptation_for(law, cascade);
            (law.config(&c), None)
        })
        .collect();
    // A tuning the design refuses is an error here, named with its run (the callers score it).
    score_runs(what, cascade, &runs, jobs, failed_outcome)
}

/// The score of flown `runs`: mean ln(position MSE), a flight `failed` judges failed counting as
/// ln([`FAILED_MSE`]), with the mean input total variation.
fn score_runs(
    what: String,
    cascade: &CascadeConfig,
    runs: &[(SimConfig, Option<std::path::PathBuf>)],
    jobs: usize,
    failed: impl Fn(&Summary) -> bool,
) -> Result<Score> {
    let (mut sum, mut tv, mut failures) = (0.0, 0.0, 0);
    for (r, (cfg, _)) in fly_all(runs, jobs).into_iter().zip(runs) {
        let r = r.with_context(|| format!("{what}: {} seed {}", cfg.scenario.name(), cfg.seed))?;
        let fail = failed(&r.summary);
        let mse = if fail { FAILED_MSE } else { pos_mse(&r.summary).clamp(1e-6, FAILED_MSE) };
        failures += usize::from(fail);
        sum += mse.ln();
        tv += r.summary.total_variation();
    }
    let n = runs.len() as f64;
    Ok(Score { what, score: sum / n, total_variation: tv / n, failures, cascade: cascade.clone() })
}

/// A flight failed: its outcome criteria (`[outcome]`: diverged, crash, tip-over, position or
/// attitude error, saturation, limit cycle, solver failures) did not all pass.
fn failed_outcome(summary: &Summary) -> bool {
    !summary.outcome.passed
}

/// Step 0's score: both laws' flights of a training campaign of uncertain vehicles, a flight that
/// fails its outcome criteria counting as ln(1000).
fn evaluate_robust(law: Law, what: String, cascade: &CascadeConfig, seed: u64, jobs: usize) -> Result<Score> {
    let mut c = crate::campaign::robustness();
    c.seed = seed;
    c.samples = ROBUST_SAMPLES;
    c.scenarios = ROBUST_SCENARIOS.to_vec();
    let draws = crate::campaign::Draws::new(&c);
    let mut flown = cascade.clone();
    flown.estimator.mass_adaptation = mass_adaptation_for(law, cascade);
    let tunings = crate::compare::Tunings { mpc: flown.clone(), lqti: flown };
    let runs: Vec<(SimConfig, Option<std::path::PathBuf>)> = ROBUST_SCENARIOS
        .iter()
        .flat_map(|&sc| (0..ROBUST_SAMPLES).map(move |i| (sc, i)))
        .map(|(sc, i)| (c.run_config(&draws, sc, law, i, &tunings), None))
        .collect();
    let flights = ROBUST_SCENARIOS.len() * ROBUST_SAMPLES;
    or_refused(score_runs(what.clone(), cascade, &runs, jobs, failed_outcome), what, cascade, flights)
}

/// A candidate's score, or when the design refused it ([`refused`]) all its `flights` failed; any
/// other error stops the procedure.
fn or_refused(score: Result<Score>, what: String, cascade: &CascadeConfig, flights: usize) -> Result<Score> {
    match score {
        Err(e) if format!("{e:#}").contains(": designing") => Ok(refused(what, cascade, flights, &e)),
        score => score,
    }
}

/// The score of a candidate the design refuses (e.g. a DARE whose closed loop has no stabilising
/// solution at one operating point): every flight counted as failed, the refusal in its name. The
/// procedure goes on with the other candidates.
fn refused(what: String, cascade: &CascadeConfig, flights: usize, e: &anyhow::Error) -> Score {
    let cause = format!("{e:#}");
    let cause = cause.split(": designing").nth(1).unwrap_or(&cause).chars().take(160).collect::<String>();
    Score {
        what: format!("{what} (refused by the design: designing{cause})"),
        score: FAILED_MSE.ln(),
        total_variation: f64::NAN,
        failures: flights,
        cascade: cascade.clone(),
    }
}

/// Scores closer than this to the best are ties (0.5 % in geometric-mean position MSE).
const TIE: f64 = 0.005;

/// One candidate of a shared sweep: the multiplier, the MPC's score, the LQTI's score.
pub type SharedRow = (f64, Score, Score);

/// A sweep of a weight both laws share: each candidate flown by the MPC and the LQTI; the tuning of
/// the candidate with the smallest sum of the two scores.
fn shared_sweep(
    candidates: &[f64],
    make: impl Fn(f64) -> (String, CascadeConfig),
    eval: impl Fn(Law, String, &CascadeConfig) -> Result<Score>,
) -> Result<(Vec<SharedRow>, CascadeConfig)> {
    let mut rows = Vec::new();
    for &k in candidates {
        let (what, c) = make(k);
        let m = eval(Law::Mpc, what.clone(), &c)?;
        let l = eval(Law::Lqti, what, &c)?;
        rows.push((k, m, l));
    }
    let (_, m, _) = rows
        .iter()
        .min_by(|a, b| (a.1.score + a.2.score).total_cmp(&(b.1.score + b.2.score)))
        .expect("a non-empty grid");
    let chosen = m.cascade.clone();
    Ok((rows, chosen))
}

/// Seeds a tie is settled on ([`settle`]): disjoint from the training seeds and from `compare`'s
/// held-out seeds, so that the verdict is still decided on seeds no step looked at.
pub const TIE_SEEDS: [u64; 3] = [107, 108, 109];

/// A tie settled on the tie seeds: the candidates within [`TIE`] of the best training score, each
/// rescored on the tie seeds.
#[derive(Debug, Clone)]
pub struct TieBreak {
    /// The step and law, in words (e.g. "Step 2, LQTI").
    pub step: String,
    /// Per tied candidate, in grid order: (candidate, training score, tie-seed score, pooled score).
    pub rows: Vec<(String, f64, f64, f64)>,
    /// The candidate chosen.
    pub chosen: String,
}

/// The choice among scored candidates (in grid order) of one step: the best score, or, when other
/// candidates lie within [`TIE`] of it, the best pooled score (training and tie seeds, weighted by
/// their numbers of seeds) among those, each rescored on the tie seeds by `rescore(i)`. A tie
/// that survives pooling goes to the first in grid order. The grids run from the cheapest
/// candidate up (shorter MPC horizons first), so such a tie goes to the one that costs the least
/// compute: the horizon moves the score by less than 1e-3 and the mission's real-time factor from
/// 55× (15) to 40× (40). Returns the chosen index and the tie-break if there was one.
fn settle(
    step: &str,
    candidates: &[(String, f64)],
    seeds: (usize, usize),
    mut rescore: impl FnMut(usize) -> Result<f64>,
) -> Result<(usize, Option<TieBreak>)> {
    let min = candidates.iter().map(|c| c.1).fold(f64::INFINITY, f64::min);
    let band: Vec<usize> = (0..candidates.len()).filter(|&i| candidates[i].1 <= min + TIE).collect();
    let first = *band.first().context("a step with no candidate")?;
    if band.len() == 1 || seeds.1 == 0 {
        return Ok((first, None));
    }
    let (nt, nx) = (seeds.0 as f64, seeds.1 as f64);
    let mut rows = Vec::new();
    for &i in &band {
        let extra = rescore(i)?;
        let pooled = (candidates[i].1 * nt + extra * nx) / (nt + nx);
        rows.push((i, extra, pooled));
    }
    let min = rows.iter().map(|r| r.2).fold(f64::INFINITY, f64::min);
    let chosen = rows.iter().find(|r| r.2 <= min + TIE).map_or(first, |r| r.0);
    let tie = TieBreak {
        step: step.to_owned(),
        rows: rows.iter().map(|&(i, x, p)| (candidates[i].0.clone(), candidates[i].1, x, p)).collect(),
        chosen: candidates[chosen].0.clone(),
    };
    Ok((chosen, Some(tie)))
}

/// [`settle`] a step of one law's candidates, rescoring on `tie_seeds` with `law`.
fn settle_law(
    step: &str,
    law: Law,
    scores: &[Score],
    seeds: &[u64],
    tie_seeds: &[u64],
    jobs: usize,
    ties: &mut Vec<TieBreak>,
) -> Result<usize> {
    let candidates: Vec<(String, f64)> = scores.iter().map(|s| (s.what.clone(), s.score)).collect();
    let (i, tie) = settle(step, &candidates, (seeds.len(), tie_seeds.len()), |i| {
        Ok(evaluate(law, scores[i].what.clone(), &scores[i].cascade, tie_seeds, jobs)?.score)
    })?;
    ties.extend(tie);
    Ok(i)
}

/// The outcome of the procedure.
pub struct Tuned {
    /// Step 0: the shared rudder weight, per candidate: (MPC score, LQTI score) on the training
    /// campaign (failures: flights that failed their outcome criteria).
    pub rudder: Vec<SharedRow>,
    /// Step 1: the shared position weight, per candidate: (MPC score, LQTI score).
    pub shared: Vec<SharedRow>,
    /// Step 2: the MPC's candidates.
    pub mpc: Vec<Score>,
    /// Step 2: the LQTI's candidates.
    pub lqti: Vec<Score>,
    /// Step 2's choices: indices into `mpc` and `lqti`.
    pub chosen: (usize, usize),
    /// The ties of steps 2 and 3, settled on the tie seeds, in the order they arose.
    pub ties: Vec<TieBreak>,
    /// The seeds ties were settled on.
    pub tie_seeds: Vec<u64>,
    /// Step 3: per class of operating point, its candidates: ((position, input) multipliers,
    /// MPC score, LQTI score).
    pub points: Vec<PointRows>,
    /// Step 3's choice, in both laws' run files.
    pub chosen_points: PointsConfig,
    /// Steps 0-2 taken from a previous run (`--points-from`).
    pub previous: Option<Previous>,
}

/// Steps 0-2 of a previous run of the procedure: its report up to step 3, and each law's tuning
/// with its description.
pub struct Previous {
    /// The report's steps 0-2.
    pub report: String,
    /// The MPC's tuning and description.
    pub mpc: (CascadeConfig, String),
    /// The LQTI's tuning and description.
    pub lqti: (CascadeConfig, String),
}

/// One candidate of step 3: its (position-weight, input-weight) multipliers, the MPC's score, the
/// LQTI's score.
pub type PointRow = ((f64, f64), Score, Score);

/// Step 3's candidates of one class of operating point.
pub type PointRows = (PointClass, Vec<PointRow>);

/// Runs the procedure on `seeds` with `jobs` workers, from the default tuning; ties of steps 2 and
/// 3 are settled on `tie_seeds` ([`settle`]).
pub fn tune(seeds: &[u64], tie_seeds: &[u64], jobs: usize) -> Result<Tuned> {
    let mut ties = Vec::new();
    let (rudder, base) = shared_sweep(
        &RUDDER_WEIGHT,
        |k| {
            let mut c = CascadeConfig::default();
            c.inner.r[2] *= k;
            (format!("rudder weight x{k}"), c)
        },
        |law, what, c| evaluate_robust(law, what, c, seeds[0], jobs),
    )?;
    let (shared, chosen) = shared_sweep(
        &POSITION_WEIGHT,
        |k| {
            let mut c = base.clone();
            for q in &mut c.outer.q[0..3] {
                *q *= k;
            }
            (format!("position weight x{k}"), c)
        },
        |law, what, c| evaluate(law, what, c, seeds, jobs),
    )?;
    let mut mpc = Vec::new();
    for h in MPC_HORIZON {
        for b in MPC_MOVE_BLOCK {
            for k in MPC_R_DELTA {
                let mut c = chosen.clone();
                (c.outer.horizon, c.outer.move_block) = (h, b);
                for r in c.outer.r_delta.iter_mut().chain(c.inner.r_delta.iter_mut()) {
                    *r *= k;
                }
                mpc.push(evaluate(Law::Mpc, format!("horizon {h}, blocks of {b}, r_delta x{k}"), &c, seeds, jobs)?);
            }
        }
    }
    // Then, from the best of those, integral action (the LQTI's integrator in the MPC's model,
    // `mpc_integral`) over the LQTI's q_int grid, in the position loop alone first, then in both
    // loops; without it (the paper's offset-free MPC, the disturbance estimate alone) stays the
    // choice on a tie. In both loops also without the vane authority (`vane_authority = 0`: the
    // MPC's only rows the LQTI lacks, a knob of the MPC's own like its horizon).
    let first = settle_law("Step 2, MPC (horizon, r_delta)", Law::Mpc, &mpc, seeds, tie_seeds, jobs, &mut ties)?;
    let (base, what) = (mpc[first].cascade.clone(), mpc[first].what.clone());
    for (both, authority) in [(false, true), (true, true), (true, false)] {
        for k in Q_INT {
            let mut c = base.clone();
            (c.outer.mpc_integral, c.inner.mpc_integral) = (true, both);
            let what = if authority {
                what.clone()
            } else {
                c.outer.vane_authority = 0.0;
                format!("{what}, no vane authority")
            };
            for q in c.outer.q_int.iter_mut() {
                *q *= k;
            }
            if both {
                for q in c.inner.q_int.iter_mut() {
                    *q *= k;
                }
            }
            let loops = if both { "both loops" } else { "position loop" };
            mpc.push(evaluate(Law::Mpc, format!("{what}, integral ({loops}) q_int x{k}"), &c, seeds, jobs)?);
        }
    }
    let mut lqti = Vec::new();
    for k in Q_INT {
        let mut c = chosen.clone();
        for q in c.outer.q_int.iter_mut().chain(c.inner.q_int.iter_mut()) {
            *q *= k;
        }
        lqti.push(evaluate(Law::Lqti, format!("q_int x{k}"), &c, seeds, jobs)?);
    }
    let m = settle_law("Step 2, MPC (with integral action)", Law::Mpc, &mpc, seeds, tie_seeds, jobs, &mut ties)?;
    let l = settle_law("Step 2, LQTI", Law::Lqti, &lqti, seeds, tie_seeds, jobs, &mut ties)?;
    let (points, chosen_points) = tune_points(&mpc[m].cascade, &lqti[l].cascade, seeds, tie_seeds, jobs, &mut ties)?;
    Ok(Tuned {
        rudder,
        shared,
        mpc,
        lqti,
        chosen: (m, l),
        ties,
        tie_seeds: tie_seeds.to_vec(),
        points,
        chosen_points,
        previous: None,
    })
}

/// Step 3 alone, from the laws' tunings of a previous run of the procedure (`tune --points-from
/// DIR`: DIR/mpc.toml and DIR/lqti.toml, their `[cascade.points]` reset to 1); the report keeps
/// DIR/report.md's steps 0-2.
pub fn tune_points_from(dir: &Path, seeds: &[u64], tie_seeds: &[u64], jobs: usize) -> Result<Tuned> {
    let read = |name: &str| -> Result<(CascadeConfig, String)> {
        let p = dir.join(name);
        let mut c = SimConfig::from_toml_file(&p)?.cascade;
        c.points = PointsConfig::default();
        let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let what = text
            .lines()
            .next()
            .and_then(|l| l.split("): ").nth(1))
            .map(|w| w.trim_end_matches('.').split(", per-point").next().unwrap_or(w).to_owned())
            .unwrap_or_default();
        Ok((c, what))
    };
    let (mpc, mpc_what) = read("mpc.toml")?;
    let (lqti, lqti_what) = read("lqti.toml")?;
    let p = dir.join("report.md");
    let report = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let steps_0_to_2 = report.split("\n## Step 3").next().unwrap_or(&report).trim_end().to_owned();
    let mut ties = Vec::new();
    let (points, chosen_points) = tune_points(&mpc, &lqti, seeds, tie_seeds, jobs, &mut ties)?;
    let previous = Previous { report: steps_0_to_2, mpc: (mpc, mpc_what), lqti: (lqti, lqti_what) };
    Ok(Tuned {
        rudder: Vec::new(),
        shared: Vec::new(),
        mpc: Vec::new(),
        lqti: Vec::new(),
        chosen: (0, 0),
        ties,
        tie_seeds: tie_seeds.to_vec(),
        points,
        chosen_points,
        previous: Some(previous),
    })
}

/// Step 3 from the laws' tunings `mpc_tuned` and `lqti_tuned`.
fn tune_points(
    mpc_tuned: &CascadeConfig,
    lqti_tuned: &CascadeConfig,
    seeds: &[u64],
    tie_seeds: &[u64],
    jobs: usize,
    ties: &mut Vec<TieBreak>,
) -> Result<(Vec<PointRows>, PointsConfig)> {
    let mut chosen_points = PointsConfig::default();
    let mut points = Vec::new();
    for class in PointClass::ALL {
        let mut rows = Vec::new();
        for (p, i) in POINT_GRID {
            let what = format!("{}: position weight x{p}, input weight x{i}", class.key());
            let mut w = chosen_points;
            *w.of_mut(class) = WeightScale { position_weight: p, input_weight: i };
            let (mut cm, mut cl) = (mpc_tuned.clone(), lqti_tuned.clone());
            cm.points = w;
            cl.points = w;
            let sc = point_scenarios(class);
            let flights = sc.len() * seeds.len() * SETS.len();
            let m = or_refused(evaluate_on(sc, Law::Mpc, what.clone(), &cm, seeds, jobs), what.clone(), &cm, flights)?;
            let l = or_refused(evaluate_on(sc, Law::Lqti, what.clone(), &cl, seeds, jobs), what.clone(), &cl, flights)?;
            rows.push(((p, i), m, l));
        }
        let candidates: Vec<(String, f64)> = rows
            .iter()
            .map(|((p, i), m, l)| (format!("position weight x{p}, input weight x{i}"), m.score + l.score))
            .collect();
        let sc = point_scenarios(class);
        let step = format!("Step 3, the {} point(s), both laws' sum", class.key());
        let (k, tie) = settle(&step, &candidates, (seeds.len(), tie_seeds.len()), |k| {
            let (_, m, l) = &rows[k];
            let flights = sc.len() * tie_seeds.len() * SETS.len();
            let score = |law: Law, s: &Score| {
                let e = evaluate_on(sc, law, s.what.clone(), &s.cascade, tie_seeds, jobs);
                Ok::<f64, anyhow::Error>(or_refused(e, s.what.clone(), &s.cascade, flights)?.score)
            };
            Ok(score(Law::Mpc, m)? + score(Law::Lqti, l)?)
        })?;
        ties.extend(tie);
        let ((p, i), _, _) = rows[k];
        *chosen_points.of_mut(class) = WeightScale { position_weight: p, input_weight: i };
        points.push((class, rows));
    }
    Ok((points, chosen_points))
}

fn score_row(md: &mut String, s: &Score) {
    let _ = writeln!(
        md,
        "| {} | {:.3} | {:.4} | {:.1} | {} |",
        s.what,
        s.score,
        s.geometric_mse(),
        s.total_variation,
        s.failures
    );
}

/// Writes the run files, the report and the Pareto figure into `out`; returns the report.
pub fn write(out: &Path, t: &Tuned, seeds: &[u64]) -> Result<String> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let seed_list: Vec<String> = seeds.iter().map(u64::to_string).collect();
    if let Some(p) = &t.previous {
        let mut md = p.report.clone();
        md.push('\n');
        step3_report(&mut md, t);
        let (m, l) = (p.mpc.clone(), p.lqti.clone());
        write_run_files(
            out,
            t,
            seeds,
            [("mpc.toml", Law::Mpc, &m.0, m.1.as_str()), ("lqti.toml", Law::Lqti, &l.0, l.1.as_str())],
        )?;
        let path = out.join("report.md");
        std::fs::write(&path, &md).with_context(|| format!("writing {}", path.display()))?;
        return Ok(md);
    }
    let mut md = format!(
        "# Tuning (dfuav-stack tune, training seeds {}, wind and wind+uncertainty sets, every compared scenario)\n\n",
        seed_list.join(", ")
    );
    md.push_str("Score: mean ln(position MSE [m²]) over scenarios × seeds × sets (a flight that fails its outcome criteria counts as ln 1000); lower is better.\n\n");
    let _ = writeln!(
        md,
        "## Step 0: the shared rudder weight (both laws), on a training campaign\n\n{ROBUST_SAMPLES} uncertain vehicles (±30 %, Latin hypercube, campaign seed {}) × htol, ltoh, fb, wind + uncertainty; a flight that fails its outcome criteria counts as ln 1000.\n\n| candidate | MPC score | MPC failed | LQTI score | LQTI failed | sum |\n|---|---|---|---|---|---|",
        seeds[0]
    );
    for (_, m, l) in &t.rudder {
        let _ = writeln!(
            md,
            "| {} | {:.3} | {} | {:.3} | {} | {:.3} |",
            m.what,
            m.score,
            m.failures,
            l.score,
            l.failures,
            m.score + l.score
        );
    }
    md.push('\n');
    md.push_str("## Step 1: the shared position weight (both laws)\n\n| candidate | MPC score | MPC geo. MSE [m²] | LQTI score | LQTI geo. MSE [m²] | sum |\n|---|---|---|---|---|---|\n");
    for (_, m, l) in &t.shared {
        let _ = writeln!(
            md,
            "| {} | {:.3} | {:.4} | {:.3} | {:.4} | {:.3} |",
            m.what,
            m.score,
            m.geometric_mse(),
            l.score,
            l.geometric_mse(),
            m.score + l.score
        );
    }
    for (name, list, chosen, law) in [
        ("MPC (horizon, r_delta; then integral action, q_int)", &t.mpc, t.chosen.0, "MPC"),
        ("LQTI (q_int)", &t.lqti, t.chosen.1, "LQTI"),
    ] {
        let _ = writeln!(
            md,
            "\n## Step 2: {name}\n\n| candidate | score | geo. MSE [m²] | input total variation | failed |\n|---|---|---|---|---|"
        );
        for s in list {
            score_row(&mut md, s);
        }
        tie_report(&mut md, t, &format!("Step 2, {law}"));
        let _ = writeln!(md, "\nChosen: **{}**.", list[chosen].what);
    }
    step3_report(&mut md, t);
    let (bm, bl) = (&t.mpc[t.chosen.0], &t.lqti[t.chosen.1]);
    write_run_files(
        out,
        t,
        seeds,
        [
            ("mpc.toml", Law::Mpc, &bm.cascade, bm.what.as_str()),
            ("lqti.toml", Law::Lqti, &bl.cascade, bl.what.as_str()),
        ],
    )?;
    let pareto = |list: &[Score]| {
        // (A candidate the design refused flew nothing: no point.)
        let mut pts: Vec<(f64, f64)> = list
            .iter()
            .filter(|s| s.total_variation.is_finite())
            .map(|s| (s.total_variation, s.geometric_mse()))
            .collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        pts
    };
    crate::figures::pareto_figure(
        &out.join("pareto.png"),
        &format!("tracking error against input activity over each law's own knobs (seeds {})", seed_list.join(", ")),
        &[("MPC: horizon x blocks x r_delta", pareto(&t.mpc)), ("LQTI: q_int", pareto(&t.lqti))],
    )?;
    let p = out.join("report.md");
    std::fs::write(&p, &md).with_context(|| format!("writing {}", p.display()))?;
    Ok(md)
}

/// Step 3's sections of the report.
fn step3_report(md: &mut String, t: &Tuned) {
    for (class, rows) in &t.points {
        let _ = writeln!(
            md,
            "\n## Step 3: the {} point(s), on {}\n\n| candidate | MPC score | MPC failed | LQTI score | LQTI failed | sum |\n|---|---|---|---|---|---|",
            class.key(),
            point_scenarios(*class).iter().map(|s| s.name()).collect::<Vec<_>>().join(", ")
        );
        for (_, m, l) in rows {
            let base = m.what.split(" (refused").next().unwrap_or(&m.what);
            let mut what = base.to_owned();
            for (law, s) in [("MPC", m), ("LQTI", l)] {
                if let Some(cause) = s.what.split(" (refused by the design: ").nth(1) {
                    let _ = write!(what, " ({law} refused by the design: {}", cause.replace('|', "/"));
                }
            }
            let _ = writeln!(
                md,
                "| {} | {:.3} | {} | {:.3} | {} | {:.3} |",
                what,
                m.score,
                m.failures,
                l.score,
                l.failures,
                m.score + l.score
            );
        }
        tie_report(md, t, &format!("Step 3, the {} point", class.key()));
        let w = t.chosen_points.of(*class);
        let _ = writeln!(md, "\nChosen: **position weight x{}, input weight x{}**.", w.position_weight, w.input_weight);
    }
}

/// The ties of `t` whose step starts with `step`, each as a table of its candidates' training,
/// tie-seed and pooled scores.
fn tie_report(md: &mut String, t: &Tuned, step: &str) {
    let seeds: Vec<String> = t.tie_seeds.iter().map(u64::to_string).collect();
    for tie in t.ties.iter().filter(|x| x.step.starts_with(step)) {
        let _ = writeln!(
            md,
            "\n{}: {} candidates within {TIE} of the best training score, rescored on tie seeds {} (pooled: weighted by seeds; a tie that survives goes to the first).\n\n| candidate | training score | tie-seed score | pooled |\n|---|---|---|---|",
            tie.step,
            tie.rows.len(),
            seeds.join(", ")
        );
        for (what, train, extra, pooled) in &tie.rows {
            let _ = writeln!(md, "| {what} | {train:.3} | {extra:.3} | {pooled:.3} |");
        }
        let _ = writeln!(md, "\nSettled: **{}**.", tie.chosen);
    }
}

/// The estimator's mass adaptation of a law's run file (the procedure's rule, not a scored
/// step): on wherever the law integrates in both loops (the LQTI always; the MPC with
/// `mpc_integral` in both), because the loops keep the nominal model and only integral action
/// removes the offset a mass design leaves (`RunConfig::problems` refuses it otherwise).
pub fn mass_adaptation_for(law: Law, c: &CascadeConfig) -> bool {
    match law {
        Law::Mpc => c.outer.mpc_integral && c.inner.mpc_integral,
        Law::Lqti | Law::LqtiPaper => true,
    }
}

/// Writes each law's run file: its tuning with step 3's multipliers and the mass adaptation's
/// rule ([`mass_adaptation_for`]), as its candidates were flown.
fn write_run_files(out: &Path, t: &Tuned, seeds: &[u64], files: [(&str, Law, &CascadeConfig, &str); 2]) -> Result<()> {
    let seed_list: Vec<String> = seeds.iter().map(u64::to_string).collect();
    for (file, law, cascade, what) in files {
        let mut c = law.config(&SimConfig::new(Scenario::Autonomous, ControllerKind::Mpc, Disturbance::Wind, seeds[0]));
        c.cascade = cascade.clone();
        c.cascade.points = t.chosen_points;
        c.cascade.estimator.mass_adaptation = mass_adaptation_for(law, cascade);
        let text = format!(
            "# Written by `dfuav-stack tune` (training seeds {}): {}, per-point multipliers of step 3.\n# Fly any scenario with it: sim --config {} --scenario fb\n{}",
            seed_list.join(", "),
            what,
            out.join(file).display(),
            toml::to_string(&c).context("serialising the tuned run file")?
        );
        let p = out.join(file);
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::compare::Tunings;

    /// A clear best is chosen without a rescore; a tie is settled by the tie seeds alone among the
    /// tied candidates; a tie that survives pooling goes to the first in grid order.
    #[test]
    fn a_tie_is_settled_on_the_tie_seeds_and_only_a_tie() {
        let c = |v: &[f64]| v.iter().enumerate().map(|(i, &x)| (format!("c{i}"), x)).collect::<Vec<_>>();
        let mut asked = Vec::new();
        let (i, tie) = settle("s", &c(&[-1.0, -1.1, -0.5]), (3, 3), |i| {
            asked.push(i);
            Ok(0.0)
        })
        .unwrap();
        assert_eq!((i, tie.is_none(), asked.len()), (1, true, 0), "a clear best needs no rescore");
        // c1 and c3 tie (within 0.005) on training; c3 is better on the tie seeds, c0 is not in the band.
        let mut asked = Vec::new();
        let extra = [0.0, -1.0, 9.0, -1.2];
        let (i, tie) = settle("s", &c(&[-1.0, -1.100, -0.5, -1.098]), (3, 3), |i| {
            asked.push(i);
            Ok(extra[i])
        })
        .unwrap();
        let tie = tie.unwrap();
        assert_eq!((i, asked), (3, vec![1, 3]));
        assert_eq!(tie.chosen, "c3");
        assert!((tie.rows[1].3 - (-1.098 - 1.2) / 2.0).abs() < 1e-12, "pooled by seeds: {:?}", tie.rows);
        // Equal on the tie seeds too: the first in grid order.
        let (i, _) = settle("s", &c(&[-1.099, -1.1]), (3, 1), |_| Ok(-2.0)).unwrap();
        assert_eq!(i, 0);
        // No tie seeds: the first in the band, as before the tie-break.
        let (i, tie) = settle("s", &c(&[-1.099, -1.1]), (3, 0), |_| unreachable!()).unwrap();
        assert_eq!((i, tie.is_none()), (0, true));
    }

    #[test]
    fn a_flight_that_fails_its_outcome_counts_as_failed_even_when_it_did_not_diverge() {
        let mut c = SimConfig::new(Scenario::Hover, ControllerKind::Lqti, Disturbance::None, 1);
        c.duration_s = Some(0.2);
        let flown = flight::sim::run(&c).unwrap().summary;
        assert!(!flown.diverged && !failed_outcome(&flown));
        let mut crashed = flown.clone();
        crashed.outcome.passed = false;
        assert!(failed_outcome(&crashed), "not diverged, but failed its outcome");
    }

    /// The mass adaptation's rule: on where the law integrates in both loops, and the committed
    /// run files are what the rule writes for their knobs (so `tune` reproduces them).
    #[test]
    fn the_mass_adaptation_is_on_where_the_law_integrates_in_both_loops() {
        let mut c = CascadeConfig::default();
        assert!(!c.outer.mpc_integral && !c.inner.mpc_integral, "the default MPC has no integral action");
        assert!(!mass_adaptation_for(Law::Mpc, &c));
        assert!(mass_adaptation_for(Law::Lqti, &c));
        c.outer.mpc_integral = true;
        assert!(!mass_adaptation_for(Law::Mpc, &c), "the position loop alone is not enough");
        c.inner.mpc_integral = true;
        assert!(mass_adaptation_for(Law::Mpc, &c));
        let t = Tunings::from_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tuning")).unwrap();
        for law in [Law::Mpc, Law::Lqti] {
            let committed = t.of(law);
            assert_eq!(committed.estimator.mass_adaptation, mass_adaptation_for(law, committed), "{}", law.name());
        }
    }

    /// Issue 12's LQTI climb loss: with the integral weight step 2 chose while only a diverged
    /// flight counted as failed, the LQTI (and the paper's LQTI) lost the autonomous mission's
    /// climb on 22 of 64 wind seeds, seed 1 among them (limit cycle at the top of the climb,
    /// crash at 16.6 s). The committed tunings fly its first 20 s (climb, hover, start of the
    /// transition) and pass every outcome criterion, with both laws.
    #[test]
    fn the_committed_tunings_fly_the_autonomous_climb_in_wind_on_seed_1() {
        let t = Tunings::from_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tuning")).unwrap();
        for law in [Law::Mpc, Law::Lqti] {
            let mut base = SimConfig::new(Scenario::Autonomous, ControllerKind::Mpc, Disturbance::Wind, 1);
            base.cascade = t.of(law).clone();
            let mut c = law.config(&base);
            c.duration_s = Some(20.0);
            let r = flight::sim::run(&c).unwrap();
            let o = &r.summary.outcome;
            assert!(o.passed, "{}: {:?}", law.name(), o.failures);
        }
    }
}
