//! Monte-Carlo campaigns (`dfuav-stack campaign`): scenarios × laws × samples, each sample a draw
//! of every uncertain quantity from the campaign file's distributions, flown in-process on every
//! core, recorded as it finishes, reported with success rates and their confidence intervals.
//!
//! - [`CampaignFile`]: the campaign (TOML), validated as a whole before anything flies.
//! - [`Draws`]: the samples. Sample `i` is a pure function of the file and `i`: its run file
//!   ([`CampaignFile::run_config`]) states the drawn vehicle, turbulence, delays and offset
//!   explicitly, so `sim --config` re-flies it without the sampler, bit for bit.
//! - [`run`]: flies a campaign (or one shard `K/N` of it) on a worker pool, appends each
//!   [`SampleRecord`] to `journal.jsonl` as it lands (so `--resume` loses nothing), then writes
//!   the report ([`report`]). [`merge`] combines shards into the report of the whole.
//!
//! Sampling is a Latin hypercube by default: every marginal is stratified into N equal bins with one
//! sample each, so "failure rate against the vane-lift factor" has the same coverage in every bin,
//! and for the success rate (a mean over the draws) its variance is never above simple Monte-Carlo's
//! for outcomes monotone in the parameters (McKay, Beckman & Conover 1979; Stein 1987), so the Wilson
//! intervals computed as for independent draws are conservative. `sampling = "monte-carlo"` gives
//! independent draws.

pub mod figures;
pub mod report;

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use control::tracker::ControllerKind;
use dfuav::VehicleParams;
use dfuav::trajectory::Scenario;
use dfuav::trim::{FlightMode, trim_mode};
use dfuav::uncertainty::VehicleFactors;
use flight::summary::Summary;
use rand::{Rng, SeedableRng, seq::SliceRandom};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::compare::{Law, Tunings};
use flight::sim;
use runfile::outcome::OutcomeConfig;
use runfile::{Disturbance, PlantOverrides, SimConfig};

/// A distribution of one drawn quantity (`{ dist = "uniform", min = 0.7, max = 1.3 }`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "dist", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Dist {
    /// Always `value`.
    Fixed {
        /// The value.
        value: f64,
    },
    /// Uniform on [min, max].
    Uniform {
        /// Lower bound.
        min: f64,
        /// Upper bound.
        max: f64,
    },
    /// A whole number, uniform on {min, …, max}.
    Integer {
        /// Smallest value.
        min: i64,
        /// Largest value.
        max: i64,
    },
}

impl Dist {
    /// The value at the unit coordinate `u` in [0, 1) (inverse CDF).
    pub fn at(&self, u: f64) -> f64 {
        match *self {
            Dist::Fixed { value } => value,
            Dist::Uniform { min, max } => min + u * (max - min),
            Dist::Integer { min, max } => {
                let n = (max - min + 1) as f64;
                (min as f64 + (u * n).floor()).min(max as f64)
            }
        }
    }

    /// The smallest and largest values it can draw.
    pub fn bounds(&self) -> (f64, f64) {
        match *self {
            Dist::Fixed { value } => (value, value),
            Dist::Uniform { min, max } => (min, max),
            Dist::Integer { min, max } => (min as f64, max as f64),
        }
    }

    /// It draws more than one value.
    pub fn varies(&self) -> bool {
        let (lo, hi) = self.bounds();
        hi > lo
    }

    fn check(&self, key: &str, lo: f64, hi: f64, unit: &str, errs: &mut Vec<String>) {
        let ok = match *self {
            Dist::Fixed { value } => value.is_finite(),
            Dist::Uniform { min, max } => min.is_finite() && max.is_finite() && min <= max,
            Dist::Integer { min, max } => min <= max,
        };
        if !ok {
            errs.push(format!("`{key}` = {self:?} is invalid: bounds must be finite with min <= max"));
            return;
        }
        let (a, b) = self.bounds();
        if a < lo || b > hi {
            errs.push(format!(
                "`{key}` draws [{a}, {b}]{unit}, beyond what the model supports: keep it within [{lo}, {hi}]{unit}"
            ));
        }
    }
}

/// How the samples are placed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Sampling {
    /// Latin hypercube: each marginal stratified into N bins, one sample per bin (the default).
    #[default]
    LatinHypercube,
    /// Independent uniform draws.
    MonteCarlo,
}

impl Sampling {
    /// Name in files.
    pub fn name(self) -> &'static str {
        match self {
            Sampling::LatinHypercube => "latin-hypercube",
            Sampling::MonteCarlo => "monte-carlo",
        }
    }
}

/// The true vehicle's parameter factors (1 = nominal). `band` gives every factor not listed
/// its uniform distribution on [1 − band, 1 + band]; a listed factor takes its own.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
// No `deny_unknown_fields` (serde cannot combine it with `flatten`): `validate` refuses a key that
// is not a factor, by name.
pub struct VehicleDists {
    /// [-] relative band of every factor not listed (0.3 = ±30 %, the paper's uncertainty).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub band: Option<f64>,
    /// Per-factor distributions, keyed as [`VehicleFactors::KEYS`] (mass, transverse_inertia, …).
    #[serde(flatten)]
    pub factors: BTreeMap<String, Dist>,
}

impl VehicleDists {
    /// The distribution of each factor, in [`VehicleFactors::KEYS`] order.
    pub fn dists(&self) -> [Dist; 9] {
        VehicleFactors::KEYS.map(|k| match (self.factors.get(k), self.band) {
            (Some(d), _) => *d,
            (None, Some(b)) => Dist::Uniform { min: 1.0 - b, max: 1.0 + b },
            (None, None) => Dist::Fixed { value: 1.0 },
        })
    }
}

/// Turbulence intensity (`[turbulence]`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TurbulenceDists {
    /// [kt] Dryden W20 (15 = light, 30 = moderate); absent: the wind set's 15 kt.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub w20_kt: Option<Dist>,
}

/// Plant delays (`[delays]`), in control cycles; absent: the disturbance set's. The controllers
/// are told the drawn input delay (the paper's delay compensation).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DelayDists {
    /// Input delay h_s [cycles].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_cycles: Option<Dist>,
    /// State delay s_u [cycles].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_cycles: Option<Dist>,
}

/// The vehicle's position at t = 0 relative to the reference (`[initial_offset]`) [m]. The down
/// component applies to the scenarios that start in the air; the ones that start on the ground
/// start on it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OffsetDists {
    /// [m] north.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_m: Option<Dist>,
    /// [m] east.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub e_m: Option<Dist>,
    /// [m] down.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub d_m: Option<Dist>,
}

/// A campaign file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CampaignFile {
    /// Name (the default output directory is `runs/campaign-<name>`).
    pub name: String,
    /// Seed of every draw of the campaign.
    pub seed: u64,
    /// Samples (draws); every scenario and law flies every draw (paired comparisons).
    pub samples: usize,
    /// Scenarios flown.
    pub scenarios: Vec<Scenario>,
    /// Laws flown: `mpc`, `lqti` (same structure as the MPC), `lqti-paper` (no feedforward).
    pub controllers: Vec<Law>,
    /// Placement of the samples.
    #[serde(default)]
    pub sampling: Sampling,
    /// The disturbance set every sample starts from (wind, sensor noise, delays of the set).
    pub disturbance: Disturbance,
    /// Tuned run files of the laws (`DIR/mpc.toml`, `DIR/lqti.toml`, from `tune`); absent: the
    /// default tuning.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tuning: Option<PathBuf>,
    /// [s] fly only the first `duration_s` of each scenario; absent: all of it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// True-vehicle factors; absent: the disturbance set's own (±30 % seeded draw under
    /// wind+uncertainty, nominal otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle: Option<VehicleDists>,
    /// Turbulence intensity.
    #[serde(default)]
    pub turbulence: TurbulenceDists,
    /// Plant delays.
    #[serde(default)]
    pub delays: DelayDists,
    /// Initial position offset.
    #[serde(default)]
    pub initial_offset: OffsetDists,
    /// Pass/fail criteria of every sample; absent: the run file defaults (`[outcome]`).
    #[serde(default)]
    pub outcome: OutcomeConfig,
}

/// The drawn quantities, in the order of the hypercube's dimensions: the vehicle factors
/// ([`VehicleFactors::KEYS`], checked by a test), then the turbulence, delays and offset.
pub const DIMENSIONS: [&str; 15] = [
    "mass",
    "transverse_inertia",
    "axial_inertia",
    "vane_lift_slope",
    "duct_lift_slope",
    "ram_drag",
    "cd_x",
    "cd_y",
    "cd_z",
    "w20_kt",
    "input_delay_cycles",
    "state_delay_cycles",
    "offset_n_m",
    "offset_e_m",
    "offset_d_m",
];

/// Largest sample count of a campaign.
pub const MAX_SAMPLES: usize = 1_000_000;
/// Largest drawn delay [cycles].
pub const MAX_DELAY_CYCLES: f64 = 20.0;

impl CampaignFile {
    /// Reads and validates a campaign file.
    pub fn from_toml_file(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading the campaign file {}", path.display()))?;
        let c: Self = toml::from_str(&text).with_context(|| {
            format!(
                "{} is not a valid campaign file (distributions: {{ dist = \"fixed\", value }}, {{ dist = \"uniform\", min, max }}, {{ dist = \"integer\", min, max }}; see scenarios/campaigns/)",
                path.display()
            )
        })?;
        c.validate().with_context(|| format!("in {}", path.display()))?;
        Ok(c)
    }

    /// The distribution of every dimension, in [`DIMENSIONS`] order (`None`: not drawn, the
    /// disturbance set's value).
    pub fn dists(&self) -> [Option<Dist>; 15] {
        let mut d = [None; 15];
        if let Some(v) = &self.vehicle {
            for (slot, x) in d.iter_mut().zip(v.dists()) {
                *slot = Some(x);
            }
        }
        d[9] = self.turbulence.w20_kt;
        d[10] = self.delays.input_cycles;
        d[11] = self.delays.state_cycles;
        d[12] = self.initial_offset.n_m;
        d[13] = self.initial_offset.e_m;
        d[14] = self.initial_offset.d_m;
        d
    }

    /// Checks the whole campaign, every problem named with its key and the fix, before anything
    /// flies: counts, distributions against what the model supports (each vehicle factor at
    /// either end of its band must still give a vehicle that validates and can hover), the
    /// scenarios' lengths, the tuning directory.
    pub fn validate(&self) -> Result<()> {
        let mut errs = Vec::new();
        if self.name.is_empty() || !self.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
            errs.push(format!(
                "`name` = {:?} is invalid: use letters, digits, '-' and '_' (it names the output directory)",
                self.name
            ));
        }
        if self.samples == 0 || self.samples > MAX_SAMPLES {
            errs.push(format!("`samples` = {} is invalid: use 1 to {MAX_SAMPLES}", self.samples));
        }
        if self.scenarios.is_empty() {
            errs.push("`scenarios` is empty: list at least one, e.g. [\"htol\", \"ltoh\"]".to_owned());
        }
        if self.controllers.is_empty() {
            errs.push("`controllers` is empty: list at least one of \"mpc\", \"lqti\", \"lqti-paper\"".to_owned());
        }
        for (key, n, uniq) in [
            ("scenarios", self.scenarios.len(), {
                let mut v: Vec<_> = self.scenarios.iter().map(|s| s.name()).collect();
                v.sort();
                v.dedup();
                v.len()
            }),
            ("controllers", self.controllers.len(), {
                let mut v = self.controllers.clone();
                v.sort();
                v.dedup();
                v.len()
            }),
        ] {
            if uniq != n {
                errs.push(format!("`{key}` lists an entry twice: list each once"));
            }
        }
        if let Some(v) = &self.vehicle {
            if let Some(b) = v.band
                && !(b > 0.0 && b <= 0.9)
            {
                errs.push(format!("`vehicle.band` = {b} is invalid: use a relative band in (0, 0.9] (0.3 = ±30 %)"));
            }
            for k in v.factors.keys() {
                if !VehicleFactors::KEYS.contains(&k.as_str()) {
                    errs.push(format!(
                        "`vehicle.{k}` is not a vehicle factor: use one of {}",
                        VehicleFactors::KEYS.join(", ")
                    ));
                }
            }
        }
        let dists = self.dists();
        for (i, d) in dists.iter().enumerate() {
            let Some(d) = d else { continue };
            let (key, lo, hi, unit) = match i {
                0..=8 => (format!("vehicle.{}", DIMENSIONS[i]), 0.1, 1.9, " (factor)"),
                9 => ("turbulence.w20_kt".to_owned(), 0.0, 100.0, " kt"),
                10 => ("delays.input_cycles".to_owned(), 0.0, MAX_DELAY_CYCLES, " cycles"),
                11 => ("delays.state_cycles".to_owned(), 0.0, MAX_DELAY_CYCLES, " cycles"),
                _ => (format!("initial_offset.{}", &DIMENSIONS[i]["offset_".len()..]), -50.0, 50.0, " m"),
            };
            if (10..=11).contains(&i) && !matches!(d, Dist::Integer { .. } | Dist::Fixed { .. }) {
                errs.push(format!("`{key}` counts cycles: use {{ dist = \"integer\", min, max }} or a fixed value"));
            }
            if let Dist::Fixed { value } = d
                && (10..=11).contains(&i)
                && value.fract() != 0.0
            {
                errs.push(format!("`{key}` = {value} is invalid: a delay is a whole number of cycles"));
            }
            d.check(&key, lo, hi, unit, &mut errs);
        }
        if self.vehicle.is_some() && errs.is_empty() {
            // What the model supports: each factor at either end of its band, the others nominal,
            // must give a vehicle that validates and has a hover trim.
            let nominal = VehicleParams::default();
            for (i, d) in dists[..9].iter().enumerate() {
                let Some(d) = d else { continue };
                let (lo, hi) = d.bounds();
                for x in [lo, hi] {
                    let mut f = [1.0; 9];
                    f[i] = x;
                    let check = VehicleFactors::from_array(f)
                        .vehicle(&nominal)
                        .map_err(anyhow::Error::from)
                        .and_then(|(v, _)| trim_mode(&v, FlightMode::Hover).map(|_| ()).map_err(anyhow::Error::from));
                    if let Err(e) = check {
                        errs.push(format!(
                            "`vehicle.{}` draws {x}, beyond what the model supports ({e:#}): narrow its band",
                            DIMENSIONS[i]
                        ));
                    }
                }
            }
        }
        let windy = self.disturbance != Disturbance::None;
        if self.turbulence.w20_kt.is_some() && !windy {
            errs.push(
                "`turbulence.w20_kt` needs wind: set `disturbance` to \"wind\" or \"wind+uncertainty\"".to_owned(),
            );
        }
        if let Some(t) = self.duration_s {
            for sc in &self.scenarios {
                if !(t > 0.0 && t <= sc.duration_s()) {
                    errs.push(format!(
                        "`duration_s` = {t} is invalid for {}: it lasts {:.2} s; use a time in (0, {:.2}] or leave the key out",
                        sc.name(),
                        sc.duration_s(),
                        sc.duration_s()
                    ));
                }
            }
        }
        if let Err(e) = self.outcome.validate() {
            errs.push(format!("{e:#}"));
        }
        if let Some(dir) = &self.tuning
            && let Err(e) = Tunings::from_dir(dir)
        {
            errs.push(format!("`tuning` = {}: {e:#}", dir.display()));
        }
        if errs.is_empty() { Ok(()) } else { bail!("{}", errs.join("\n")) }
    }

    /// The run file of sample `index` of `scenario` flown by `law` (what `sim --config` re-flies).
    pub fn run_config(
        &self,
        draws: &Draws,
        scenario: Scenario,
        law: Law,
        index: usize,
        tunings: &Tunings,
    ) -> SimConfig {
        let d = &draws.samples[index];
        let mut base = SimConfig::new(scenario, ControllerKind::Mpc, self.disturbance, d.seed);
        base.cascade = tunings.of(law).clone();
        let mut c = law.config(&base);
        c.duration_s = self.duration_s;
        c.outcome = self.outcome.clone();
        c.inject.input_delay_cycles = d.input_delay_cycles;
        c.inject.state_delay_cycles = d.state_delay_cycles;
        let mut offset = d.offset_ned_m;
        if c.starts_on_ground() {
            offset[2] = 0.0;
        }
        c.plant = PlantOverrides {
            vehicle_factors: d.factors.map(VehicleFactors::from_array),
            turbulence_w20_kt: d.w20_kt,
            gust_ned_m_s: None,
            initial_offset_ned_m: (offset != [0.0; 3]).then_some(offset),
        };
        c
    }

    /// The tunings the laws fly.
    pub fn tunings(&self) -> Result<Tunings> {
        match &self.tuning {
            Some(dir) => Tunings::from_dir(dir),
            None => Ok(Tunings::default()),
        }
    }
}

/// One draw: what sample `i` flies in (every scenario and law of the campaign flies it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Draw {
    /// Sample index.
    pub index: usize,
    /// Seed of the turbulence and the sensor noise (the run file's `seed`).
    pub seed: u64,
    /// True-vehicle factors in [`VehicleFactors::KEYS`] order, when the campaign draws them.
    pub factors: Option<[f64; 9]>,
    /// [kt] W20, when drawn.
    pub w20_kt: Option<f64>,
    /// Input delay [cycles], when drawn.
    pub input_delay_cycles: Option<usize>,
    /// State delay [cycles], when drawn.
    pub state_delay_cycles: Option<usize>,
    /// [m] initial offset (NED; zero where not drawn).
    pub offset_ned_m: [f64; 3],
}

/// Every draw of a campaign.
#[derive(Debug, Clone, PartialEq)]
pub struct Draws {
    /// Draw `i` at index `i`.
    pub samples: Vec<Draw>,
}

impl Draws {
    /// The campaign's draws: unit coordinates by Latin hypercube or independent draws (one
    /// ChaCha8 stream per use, all from the campaign seed), mapped through each distribution.
    pub fn new(c: &CampaignFile) -> Self {
        let n = c.samples;
        let dims = DIMENSIONS.len();
        let stream = |s: u64| {
            let mut r = ChaCha8Rng::seed_from_u64(c.seed);
            r.set_stream(s);
            r
        };
        let mut u = vec![[0.0f64; 15]; n];
        match c.sampling {
            Sampling::LatinHypercube => {
                for d in 0..dims {
                    let mut perm: Vec<usize> = (0..n).collect();
                    perm.shuffle(&mut stream(1 + d as u64));
                    let mut jitter = stream(100 + d as u64);
                    for (row, p) in u.iter_mut().zip(&perm) {
                        row[d] = (*p as f64 + jitter.random::<f64>()) / n as f64;
                    }
                }
            }
            Sampling::MonteCarlo => {
                let mut r = stream(1000);
                for row in &mut u {
                    for x in row.iter_mut() {
                        *x = r.random::<f64>();
                    }
                }
            }
        }
        let mut seeds = stream(2000);
        let dists = c.dists();
        let samples = u
            .iter()
            .enumerate()
            .map(|(index, row)| {
                let val = |d: usize| dists[d].map(|x| x.at(row[d]));
                let factors = c.vehicle.as_ref().map(|_| std::array::from_fn(|d| val(d).unwrap_or(1.0)));
                Draw {
                    index,
                    seed: seeds.random::<u64>() >> 1,
                    factors,
                    w20_kt: val(9),
                    input_delay_cycles: val(10).map(|x| x as usize),
                    state_delay_cycles: val(11).map(|x| x as usize),
                    offset_ned_m: [val(12).unwrap_or(0.0), val(13).unwrap_or(0.0), val(14).unwrap_or(0.0)],
                }
            })
            .collect();
        Self { samples }
    }
}

/// One slice of a campaign: samples `i` with `i mod count == index − 1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// K, in 1..=count.
    pub index: usize,
    /// N.
    pub count: usize,
}

impl Shard {
    /// The whole campaign.
    pub const ALL: Shard = Shard { index: 1, count: 1 };

    /// Parses `K/N`.
    pub fn parse(s: &str) -> Result<Self> {
        let bad = || anyhow::anyhow!("`--shard {s}` is invalid: use K/N with 1 <= K <= N, e.g. --shard 2/4");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) =
            (k.trim().parse::<usize>().map_err(|_| bad())?, n.trim().parse::<usize>().map_err(|_| bad())?);
        if index == 0 || count == 0 || index > count {
            return Err(bad());
        }
        Ok(Self { index, count })
    }

    /// Sample `i` belongs to this shard.
    pub fn holds(&self, i: usize) -> bool {
        i % self.count == self.index - 1
    }
}

/// One flown sample: its draw, its outcome and its metrics (`samples.csv` holds one row per
/// record, the timing columns apart).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleRecord {
    /// Scenario.
    pub scenario: Scenario,
    /// Law.
    pub law: Law,
    /// The draw flown.
    pub draw: Draw,
    /// Passed every criterion of `[outcome]`.
    pub passed: bool,
    /// The failure reasons, in time order (`diverged`, `position_error`, `tip_over`, …; `error`
    /// when the flight could not be set up).
    pub reasons: Vec<String>,
    /// [s] first failure.
    pub first_failure_s: Option<f64>,
    /// [m², m², m², rad², rad², rad²] MSE per axis (N, E, D, φ, θ, ψ).
    #[serde(with = "nonfinite::array")]
    pub mse: [f64; 6],
    /// [m, m, m, rad, rad, rad] MAE per axis.
    #[serde(with = "nonfinite::array")]
    pub mae: [f64; 6],
    /// [m] largest distance from the reference.
    #[serde(with = "nonfinite")]
    pub max_position_error_m: f64,
    /// [deg] largest attitude error while armed.
    #[serde(with = "nonfinite")]
    pub max_attitude_error_deg: f64,
    /// [m/s] vertical speed at touchdown.
    pub touchdown_speed_m_s: Option<f64>,
    /// [deg] tilt at touchdown.
    pub touchdown_tilt_deg: Option<f64>,
    /// [deg] largest tilt at rest on the ground.
    #[serde(with = "nonfinite")]
    pub max_ground_tilt_deg: f64,
    /// Largest violation of the commands' box and rate bounds.
    #[serde(with = "nonfinite")]
    pub max_constraint_violation: f64,
    /// Input total variation (throttle, aileron, elevator, rudder) [-, rad, rad, rad].
    #[serde(with = "nonfinite::array")]
    pub input_total_variation: [f64; 4],
    /// Median solver iterations (inner, outer).
    pub iterations_p50: [u64; 2],
    /// Failed QP solves (inner + outer).
    pub solver_failures: u64,
    /// [s] simulated.
    #[serde(with = "nonfinite")]
    pub duration_s: f64,
    /// [-] the largest vane deflection the *true* vehicle's level trims need along the reference,
    /// as a fraction of the vane limit ([`trim_authority`]): above 1 the drawn vehicle cannot fly
    /// the reference's speeds, whatever the law.
    #[serde(with = "nonfinite")]
    pub trim_authority: f64,
    /// [µs] compute p99 (inner, outer): timing, not in `samples.csv`.
    #[serde(with = "nonfinite::array")]
    pub solver_p99_us: [f64; 2],
    /// [s] wall time of the flight: timing, not in `samples.csv`.
    #[serde(with = "nonfinite")]
    pub wall_s: f64,
}

impl SampleRecord {
    /// [m²] position MSE, N + E + D.
    pub fn pos_mse(&self) -> f64 {
        self.mse[0] + self.mse[1] + self.mse[2]
    }

    /// The record of a flight's summary.
    pub fn of_summary(scenario: Scenario, law: Law, draw: Draw, s: &Summary, wall_s: f64) -> Self {
        let o = &s.outcome;
        // Numbers as they read back from summary.json: one JSON cannot hold (±∞) is NaN.
        let num = flight::summary::shown;
        Self {
            scenario,
            law,
            draw,
            passed: o.passed,
            reasons: {
                // Each reason once, in the order it first happened.
                let mut v: Vec<String> = Vec::new();
                for f in &o.failures {
                    let r = f.reason.name();
                    if !v.iter().any(|x| x == r) {
                        v.push(r.to_owned());
                    }
                }
                v
            },
            first_failure_s: o.failures.first().map(|f| f.at_s).filter(|t| t.is_finite()),
            mse: s.mse.to_array().map(num),
            mae: s.mae.to_array().map(num),
            max_position_error_m: num(o.max_position_error_m),
            max_attitude_error_deg: num(o.max_attitude_error_deg),
            touchdown_speed_m_s: o.touchdown.map(|t| t.vertical_speed_m_s).filter(|v| v.is_finite()),
            touchdown_tilt_deg: o.touchdown.map(|t| t.tilt_deg).filter(|v| v.is_finite()),
            max_ground_tilt_deg: num(o.max_ground_tilt_deg),
            max_constraint_violation: num(s.max_constraint_violation),
            input_total_variation: s.input_total_variation.map(num),
            iterations_p50: [s.solver.inner.iterations_p50, s.solver.outer.iterations_p50],
            solver_failures: s.solver.inner.failures + s.solver.outer.failures,
            duration_s: num(s.duration_s),
            trim_authority: f64::NAN,
            solver_p99_us: [num(s.solver.inner.p99_us), num(s.solver.outer.p99_us)],
            wall_s,
        }
    }

    /// The record of a flight that could not be set up (a failure named `error`).
    pub fn of_error(scenario: Scenario, law: Law, draw: Draw, e: &anyhow::Error) -> Self {
        let nan6 = [f64::NAN; 6];
        Self {
            scenario,
            law,
            draw,
            passed: false,
            reasons: vec![format!("error: {e:#}").replace([',', '\n', ';'], " ")],
            first_failure_s: Some(0.0),
            mse: nan6,
            mae: nan6,
            max_position_error_m: f64::NAN,
            max_attitude_error_deg: f64::NAN,
            touchdown_speed_m_s: None,
            touchdown_tilt_deg: None,
            max_ground_tilt_deg: f64::NAN,
            max_constraint_violation: f64::NAN,
            input_total_variation: [f64::NAN; 4],
            iterations_p50: [0; 2],
            solver_failures: 0,
            duration_s: 0.0,
            trim_authority: f64::NAN,
            solver_p99_us: [f64::NAN; 2],
            wall_s: 0.0,
        }
    }

    /// Sort key: scenario, law (in the campaign's order), sample.
    fn key(&self, c: &CampaignFile) -> (usize, usize, usize) {
        let s = c.scenarios.iter().position(|x| *x == self.scenario).unwrap_or(usize::MAX);
        let l = c.controllers.iter().position(|x| *x == self.law).unwrap_or(usize::MAX);
        (s, l, self.draw.index)
    }

    /// The same flight, timing aside (what must repeat bit for bit).
    pub fn same_flight(&self, other: &Self) -> bool {
        let strip = |r: &Self| Self { solver_p99_us: [0.0; 2], wall_s: 0.0, ..r.clone() };
        // Through the journal's text, so NaN compares equal to NaN.
        serde_json::to_string(&strip(self)).ok() == serde_json::to_string(&strip(other)).ok()
    }
}

/// Flies one sample.
pub fn fly(
    c: &CampaignFile,
    draws: &Draws,
    tunings: &Tunings,
    scenario: Scenario,
    law: Law,
    index: usize,
) -> SampleRecord {
    let cfg = c.run_config(draws, scenario, law, index, tunings);
    let draw = draws.samples[index].clone();
    let t0 = std::time::Instant::now();
    let mut rec = match sim::run(&cfg) {
        Ok(r) => SampleRecord::of_summary(scenario, law, draw, &r.summary, t0.elapsed().as_secs_f64()),
        Err(e) => SampleRecord::of_error(scenario, law, draw, &e),
    };
    rec.trim_authority = trim_authority(&cfg);
    rec
}

/// [-] The largest vane deflection the run's *true* vehicle needs in level trim at the reference's
/// speeds (every 0.05 s of the flight, on the true vehicle's own operating points), as a fraction of
/// its vane limit; ∞ when the true vehicle has no trim there. A lower bound of what the flight
/// needs (accelerating and turning need more): above 1 no law can fly the reference level.
pub fn trim_authority(cfg: &SimConfig) -> f64 {
    let run = || -> Result<f64> {
        let nominal = dfuav::Vehicle::new(cfg.vehicle.clone())?;
        let speed = cfg.cruise_speed(&nominal)?;
        let truth = cfg.plant_config().true_vehicle()?.0;
        let schedule = dfuav::schedule::Schedule::new(&truth, cfg.schedule_mode())?;
        let steps = (cfg.flight_duration_s() / 0.05).round() as usize;
        let mut worst = 0.0f64;
        for k in 0..=steps {
            let r = cfg.scenario.reference(k as f64 * 0.05, speed);
            let u = schedule.trim_for(&r).inputs;
            for d in [u.aileron_rad, u.elevator_rad, u.rudder_rad] {
                worst = worst.max(d.abs() / truth.vane_limit_rad);
            }
        }
        Ok(worst)
    };
    run().unwrap_or(f64::INFINITY)
}

/// How to run a campaign.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Output directory.
    pub out: PathBuf,
    /// Worker threads (one in-process flight each).
    pub workers: usize,
    /// Finish the campaign already in `out`.
    pub resume: bool,
    /// The slice to fly.
    pub shard: Shard,
    /// Show a progress bar.
    pub progress: bool,
}

/// Journal file of a campaign directory (one JSON record per line, appended as samples land).
pub const JOURNAL: &str = "journal.jsonl";

/// Reads a journal; a last line cut short by a kill is dropped (and cut from the file when
/// `repair`), any other unreadable line is an error.
pub fn read_journal(path: &Path, repair: bool) -> Result<Vec<SampleRecord>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let mut out = Vec::new();
    let mut good_len = 0usize;
    for (n, line) in text.split_inclusive('\n').enumerate() {
        let complete = line.ends_with('\n');
        match serde_json::from_str::<SampleRecord>(line.trim_end()) {
            Ok(r) if complete => {
                out.push(r);
                good_len += line.len();
            }
            _ if !complete => break,
            Err(e) => bail!(
                "{} line {} is not a sample record ({e}): the journal is damaged; move it away and run the campaign again",
                path.display(),
                n + 1
            ),
            Ok(_) => unreachable!("complete lines are handled above"),
        }
    }
    if repair && good_len < text.len() {
        let f = std::fs::OpenOptions::new().write(true).open(path)?;
        f.set_len(good_len as u64).with_context(|| format!("cutting the partial last line of {}", path.display()))?;
    }
    Ok(out)
}

/// The campaign state kept beside the journal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Stored {
    campaign: CampaignFile,
    shard: Shard,
}

fn store_path(dir: &Path) -> PathBuf {
    dir.join("campaign.json")
}

fn read_stored(dir: &Path) -> Result<Stored> {
    let p = store_path(dir);
    let text = std::fs::read_to_string(&p)
        .with_context(|| format!("{} is not a campaign directory (no campaign.json)", dir.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is damaged", p.display()))
}

/// Flies a campaign (or one shard), appending each sample to the journal as it lands, then writes
/// the report. Returns the report's text (report.md).
pub fn run(c: &CampaignFile, opts: &RunOptions) -> Result<String> {
    use rayon::prelude::*;
    c.validate()?;
    let tunings = c.tunings()?;
    let draws = Draws::new(c);
    let dir = &opts.out;
    let stored = Stored { campaign: c.clone(), shard: opts.shard };
    let journal = dir.join(JOURNAL);
    let mut done = Vec::new();
    if store_path(dir).exists() || journal.exists() {
        if !opts.resume {
            bail!(
                "{} holds a campaign already: pass --resume to finish it, or --out DIR to start another (nothing was changed)",
                dir.display()
            );
        }
        let old = read_stored(dir)?;
        if old != stored {
            bail!(
                "{} holds another campaign (or another shard) than the one asked for: resume with the same file and options, or use --out DIR (nothing was changed)",
                dir.display()
            );
        }
        done = read_journal(&journal, true)?;
    } else {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::write(store_path(dir), serde_json::to_string_pretty(&stored)? + "\n")?;
        std::fs::write(dir.join("campaign.toml"), toml::to_string(c).context("encoding the campaign")?)?;
    }
    let have: std::collections::BTreeSet<(usize, usize, usize)> = done.iter().map(|r| r.key(c)).collect();
    let mut jobs = Vec::new();
    for i in (0..c.samples).filter(|i| opts.shard.holds(*i)) {
        for (si, sc) in c.scenarios.iter().enumerate() {
            for (li, law) in c.controllers.iter().enumerate() {
                if !have.contains(&(si, li, i)) {
                    jobs.push((*sc, *law, i));
                }
            }
        }
    }
    let total = jobs.len() + done.len();
    let bar = if opts.progress { indicatif::ProgressBar::new(total as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} flights, {elapsed} elapsed, eta {eta} {msg}")
            .expect("valid template"),
    );
    bar.set_position(done.len() as u64);
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&journal)
        .with_context(|| format!("opening {}", journal.display()))?;
    let pool =
        rayon::ThreadPoolBuilder::new().num_threads(opts.workers.max(1)).build().context("starting the worker pool")?;
    let (tx, rx) = std::sync::mpsc::channel::<SampleRecord>();
    let t0 = std::time::Instant::now();
    let n_new = jobs.len();
    // [s] flight time simulated by this invocation.
    let mut simulated = 0.0f64;
    let written = std::thread::scope(|s| -> Result<usize> {
        let (c, draws, tunings, jobs) = (&c, &draws, &tunings, &jobs);
        s.spawn(move || {
            pool.install(|| {
                jobs.par_iter().with_max_len(1).for_each_with(tx, |tx, &(sc, law, i)| {
                    let _ = tx.send(fly(c, draws, tunings, sc, law, i));
                })
            })
        });
        let mut n = 0;
        for r in rx {
            let line = serde_json::to_string(&r)? + "\n";
            file.write_all(line.as_bytes()).with_context(|| format!("appending to {}", journal.display()))?;
            file.sync_data().with_context(|| format!("syncing {}", journal.display()))?;
            bar.set_message(format!(
                "{} {} #{}: {}",
                r.scenario.name(),
                r.law.name(),
                r.draw.index,
                if r.passed { "passed" } else { "FAILED" }
            ));
            bar.inc(1);
            if r.duration_s.is_finite() {
                simulated += r.duration_s;
            }
            done.push(r);
            n += 1;
        }
        Ok(n)
    })?;
    bar.finish_and_clear();
    anyhow::ensure!(written == n_new, "{} of {n_new} flights came back: a worker died", written);
    let wall = t0.elapsed().as_secs_f64();
    let text = report::write(dir, c, &draws, &tunings, done)?;
    if n_new > 0 {
        let rate = n_new as f64 / wall.max(1e-9);
        std::fs::write(
            dir.join("throughput.json"),
            serde_json::to_string_pretty(&serde_json::json!({
                "flights": n_new,
                "workers": opts.workers.max(1),
                "wall_s": wall,
                "flights_per_s": rate,
                "simulated_s_per_wall_s": simulated / wall.max(1e-9),
            }))? + "\n",
        )?;
    }
    Ok(text)
}

/// Combines the shard directories of one campaign into the report of the whole, in `out`: the
/// same `samples.csv` byte for byte as one machine flying every sample.
pub fn merge(dirs: &[PathBuf], out: &Path) -> Result<String> {
    anyhow::ensure!(!dirs.is_empty(), "`campaign merge` needs the shard directories: campaign merge DIR... --out DIR");
    let first = read_stored(&dirs[0])?;
    let c = first.campaign.clone();
    let mut shards = Vec::new();
    let mut records = Vec::new();
    for d in dirs {
        let s = read_stored(d)?;
        if s.campaign != c {
            bail!(
                "{} holds a different campaign than {} (their campaign.json differ): merge only the shards of one campaign",
                d.display(),
                dirs[0].display()
            );
        }
        if s.shard.count != first.shard.count {
            bail!(
                "{} is shard {}/{}, {} is of {}: merge shards of one split",
                d.display(),
                s.shard.index,
                s.shard.count,
                dirs[0].display(),
                first.shard.count
            );
        }
        if shards.contains(&s.shard.index) {
            bail!("shard {}/{} is given twice ({}): give each shard once", s.shard.index, s.shard.count, d.display());
        }
        shards.push(s.shard.index);
        records.extend(read_journal(&d.join(JOURNAL), false)?);
    }
    let missing: Vec<usize> = (1..=first.shard.count).filter(|k| !shards.contains(k)).collect();
    if !missing.is_empty() {
        bail!(
            "shards {missing:?} of {} are missing: run them (--shard K/{}) and give their directories",
            first.shard.count,
            first.shard.count
        );
    }
    let expected = c.samples * c.scenarios.len() * c.controllers.len();
    if records.len() != expected {
        bail!(
            "the shards hold {} of the campaign's {expected} flights: finish each shard (`campaign --resume` with its --shard and --out) first",
            records.len()
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(
        store_path(out),
        serde_json::to_string_pretty(&Stored { campaign: c.clone(), shard: Shard::ALL })? + "\n",
    )?;
    std::fs::write(out.join("campaign.toml"), toml::to_string(&c)?)?;
    let mut journal = String::new();
    for r in &records {
        journal.push_str(&(serde_json::to_string(r)? + "\n"));
    }
    std::fs::write(out.join(JOURNAL), journal)?;
    let tunings = c.tunings()?;
    report::write(out, &c, &Draws::new(&c), &tunings, records)
}

/// Sorts records into the report's order and checks there is exactly one per flight.
pub fn sorted(c: &CampaignFile, mut records: Vec<SampleRecord>) -> Result<Vec<SampleRecord>> {
    records.sort_by_key(|r| r.key(c));
    for w in records.windows(2) {
        if w[0].key(c) == w[1].key(c) {
            bail!(
                "sample {} of {} {} is recorded twice: the journal is damaged",
                w[0].draw.index,
                w[0].scenario.name(),
                w[0].law.name()
            );
        }
    }
    Ok(records)
}

/// The built-in campaign: the paper's robustness set (`scenarios/campaigns/robustness.toml`).
pub fn robustness() -> CampaignFile {
    CampaignFile {
        name: "robustness".to_owned(),
        seed: 2020,
        samples: 200,
        scenarios: vec![Scenario::Htol, Scenario::Ltoh],
        controllers: vec![Law::Mpc, Law::Lqti],
        sampling: Sampling::LatinHypercube,
        disturbance: Disturbance::WindUncertainty,
        tuning: None,
        duration_s: None,
        vehicle: Some(VehicleDists { band: Some(0.3), factors: BTreeMap::new() }),
        turbulence: TurbulenceDists::default(),
        delays: DelayDists::default(),
        initial_offset: OffsetDists::default(),
        outcome: OutcomeConfig::default(),
    }
}

/// Serde for `f64` that keeps NaN and ±∞ through JSON (as the strings `"NaN"`, `"inf"`, `"-inf"`;
/// plain JSON has no such numbers and serde_json would write `null` and refuse to read it back).
pub mod nonfinite {
    use serde::{Deserialize, Deserializer, Serializer};

    /// Writes `x` as a number, or as a string when it is not finite.
    pub fn serialize<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
        if x.is_finite() {
            s.serialize_f64(*x)
        } else if x.is_nan() {
            s.serialize_str("NaN")
        } else if *x > 0.0 {
            s.serialize_str("inf")
        } else {
            s.serialize_str("-inf")
        }
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Repr {
        Num(f64),
        Text(String),
    }

    fn from(r: Repr) -> Result<f64, String> {
        match r {
            Repr::Num(x) => Ok(x),
            Repr::Text(t) => match t.as_str() {
                "NaN" => Ok(f64::NAN),
                "inf" => Ok(f64::INFINITY),
                "-inf" => Ok(f64::NEG_INFINITY),
                _ => Err(format!("`{t}` is not a number (expected a number, \"NaN\", \"inf\" or \"-inf\")")),
            },
        }
    }

    /// Reads what [`serialize`] wrote.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        from(Repr::deserialize(d)?).map_err(serde::de::Error::custom)
    }

    /// The same for fixed-size arrays.
    pub mod array {
        use serde::ser::SerializeTuple;
        use serde::{Deserialize, Deserializer, Serializer};

        struct One(f64);
        impl serde::Serialize for One {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                super::serialize(&self.0, s)
            }
        }

        /// Writes every element as [`super::serialize`] does.
        pub fn serialize<S: Serializer, const N: usize>(a: &[f64; N], s: S) -> Result<S::Ok, S::Error> {
            let mut t = s.serialize_tuple(N)?;
            for x in a {
                t.serialize_element(&One(*x))?;
            }
            t.end()
        }

        /// Reads what [`serialize`] wrote.
        pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(d: D) -> Result<[f64; N], D::Error> {
            let v: Vec<super::Repr> = Vec::deserialize(d)?;
            if v.len() != N {
                return Err(serde::de::Error::custom(format!("expected {N} numbers, found {}", v.len())));
            }
            let mut out = [0.0; N];
            for (o, r) in out.iter_mut().zip(v) {
                *o = super::from(r).map_err(serde::de::Error::custom)?;
            }
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_dimensions_are_the_vehicle_factors() {
        assert_eq!(DIMENSIONS[..9], VehicleFactors::KEYS);
    }

    #[test]
    fn a_shard_holds_every_kth_sample_and_bad_shards_are_refused() {
        let s = Shard::parse("2/3").unwrap();
        assert_eq!((0..9).filter(|i| s.holds(*i)).collect::<Vec<_>>(), vec![1, 4, 7]);
        for bad in ["0/3", "4/3", "3", "a/b", "1/0"] {
            assert!(Shard::parse(bad).unwrap_err().to_string().contains("--shard"), "{bad}");
        }
    }

    #[test]
    fn non_finite_numbers_survive_the_journal() {
        #[derive(Serialize, Deserialize)]
        struct T {
            #[serde(with = "nonfinite")]
            x: f64,
            #[serde(with = "nonfinite::array")]
            a: [f64; 3],
        }
        let t = T { x: f64::NAN, a: [f64::INFINITY, -1.5, f64::NEG_INFINITY] };
        let text = serde_json::to_string(&t).unwrap();
        let back: T = serde_json::from_str(&text).unwrap();
        assert!(back.x.is_nan());
        assert_eq!(back.a, t.a);
    }
}
