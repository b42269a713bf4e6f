//! # runfile: the run file, one TOML document that configures every command and every process
//!
//! - [`RunConfig`] (alias [`SimConfig`]): scenario, law, disturbance set, seed, vehicle, and its
//!   sections: [`cascade::CascadeConfig`] (`[cascade]`, the tuning, and the stage designers),
//!   [`recovery::RecoveryConfig`] (`[recovery]`), [`outcome::OutcomeConfig`] (`[outcome]`),
//!   `node::inject::Inject` (`[inject]`: delays keyed by `node::inject::Topic`, stalls naming
//!   their stage as a `Role`), `node::faults::Fault` (`[[fault]]`, its target a `Role`), the types
//!   the processes take as they are, and [`PlantOverrides`] (`[plant]`); [`RunConfig::validate`],
//!   which reports every problem of the file at once; what a run derives from them (its plant,
//!   schedule, tuning, feedforward table); [`write_run_file`].
//! - Used by `flight` (the in-process loop), the processes of the stack, `supervisor` and the
//!   binary, which all read the same file (`config.toml` of a run, `sim --config`).
#![warn(missing_docs)]

pub mod cascade;
pub mod outcome;
pub mod recovery;

use std::path::Path;

use anyhow::{Context, Result};
use control::tracker::ControllerKind;
use dfuav::feedforward::FeedforwardTable;
use dfuav::schedule::Schedule;
use dfuav::trajectory::Scenario;
use dfuav::trim::{FlightMode, trim_mode};
use dfuav::uncertainty::Uncertainty;
use dfuav::wind::{DrydenParams, WindParams};
use dfuav::{State, Vehicle, VehicleParams};
use nalgebra::Vector3;
use plant::{Plant, PlantConfig};
use serde::{Deserialize, Serialize};

use crate::cascade::CascadeConfig;

/// The disturbance sets of the paper's comparisons.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Disturbance {
    /// Still air, nominal vehicle, no delays.
    None,
    /// Dryden turbulence (light) plus a step gust of 1.2 m/s on each NED component at 1 s.
    Wind,
    /// Wind plus 30 % parametric uncertainty, input delay 2 cycles, state delay 1 cycle.
    #[serde(rename = "wind+uncertainty")]
    WindUncertainty,
}

impl Disturbance {
    /// Every disturbance set, in the order of the command line's list.
    pub const ALL: [Disturbance; 3] = [Disturbance::None, Disturbance::Wind, Disturbance::WindUncertainty];

    /// What the set holds (the command line's help).
    pub fn describe(self) -> &'static str {
        match self {
            Disturbance::None => "Still air, nominal vehicle, no delays",
            Disturbance::Wind => "Dryden turbulence (light) plus a step gust of 1.2 m/s on each NED component at 1 s",
            Disturbance::WindUncertainty => {
                "Wind plus 30 % parametric uncertainty, input delay 2 cycles, state delay 1 cycle"
            }
        }
    }

    /// Name in files.
    pub fn name(self) -> &'static str {
        match self {
            Disturbance::None => "none",
            Disturbance::Wind => "wind",
            Disturbance::WindUncertainty => "wind+uncertainty",
        }
    }
}

impl std::str::FromStr for Disturbance {
    type Err = String;

    /// The set named `s` (`none`, `wind`, `wind+uncertainty`), ignoring case.
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|d| d.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| format!("disturbance `{s}` is invalid: use one of {}", Self::ALL.map(Self::name).join(", ")))
    }
}

/// Everything a simulated run depends on: also the run file (`sim --config`, and each run's
/// resolved `config.toml`). Unknown keys are refused; absent keys take the defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// The reference.
    pub scenario: Scenario,
    /// MPC or LQTI in both loops.
    #[serde(default = "default_controller")]
    pub controller: ControllerKind,
    /// Disturbance set.
    #[serde(default = "default_disturbance")]
    pub disturbance: Disturbance,
    /// Seed of every random stream of the run.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Tell the controllers the input delay of the disturbance set (prediction over the commands
    /// in flight), as the paper does.
    #[serde(default = "default_true")]
    pub delay_compensation: bool,
    /// Nominal vehicle.
    #[serde(default)]
    pub vehicle: VehicleParams,
    /// Controller tuning.
    #[serde(default)]
    pub cascade: CascadeConfig,
    /// Injected delays and stalls.
    #[serde(default)]
    pub inject: node::inject::Inject,
    /// Detection and recovery policy (realtime schedule).
    #[serde(default)]
    pub recovery: crate::recovery::RecoveryConfig,
    /// What counts as a failed flight (`[outcome]`).
    #[serde(default)]
    pub outcome: crate::outcome::OutcomeConfig,
    /// The fault plan (`[[fault]]`; realtime schedule only).
    #[serde(default, skip_serializing_if = "Vec::is_empty", deserialize_with = "node::faults::plan")]
    pub fault: Vec<node::faults::Fault>,
    /// [s] fly only the first `duration_s` of the scenario (absent: all of it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// The world of the plant where it departs from the disturbance set's (`[plant]`: a campaign
    /// sample's drawn vehicle, turbulence and initial offset).
    #[serde(default, skip_serializing_if = "PlantOverrides::is_default")]
    pub plant: PlantOverrides,
}

/// What a run file may state about the plant's world beyond its disturbance set (`[plant]`).
/// Every key is optional; an absent key leaves the disturbance set's choice.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantOverrides {
    /// The true vehicle's parameter factors (1 = nominal), replacing the disturbance set's seeded
    /// ±30 % draw (under any disturbance set).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle_factors: Option<dfuav::uncertainty::VehicleFactors>,
    /// [kt] Dryden wind speed at 20 ft, W20 (15 = light, 30 = moderate), replacing the wind set's
    /// 15 kt; only with a disturbance set that has wind.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turbulence_w20_kt: Option<f64>,
    /// [m/s] [NED] the step gust at 1 s, replacing the wind set's 1.2 m/s on each component; only
    /// with a disturbance set that has wind.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gust_ned_m_s: Option<[f64; 3]>,
    /// [m] [NED] the vehicle's position at t = 0 relative to the reference's; the down component
    /// must be 0 when the reference starts on the ground.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_offset_ned_m: Option<[f64; 3]>,
}

impl PlantOverrides {
    /// Nothing overridden (the section is then left out of written run files).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

fn default_controller() -> ControllerKind {
    ControllerKind::Mpc
}
fn default_disturbance() -> Disturbance {
    Disturbance::Wind
}
fn default_seed() -> u64 {
    1
}
fn default_true() -> bool {
    true
}

/// The run file under its first name: every command and test says `SimConfig`.
pub type SimConfig = RunConfig;

impl RunConfig {
    /// A run with the default vehicle and tuning.
    pub fn new(scenario: Scenario, controller: ControllerKind, disturbance: Disturbance, seed: u64) -> Self {
        Self {
            scenario,
            controller,
            disturbance,
            seed,
            delay_compensation: true,
            vehicle: VehicleParams::default(),
            cascade: CascadeConfig::default(),
            inject: node::inject::Inject::default(),
            recovery: crate::recovery::RecoveryConfig::default(),
            outcome: crate::outcome::OutcomeConfig::default(),
            fault: Vec::new(),
            duration_s: None,
            plant: PlantOverrides::default(),
        }
    }

    /// Every problem of the run file, each naming its key, the value and the fix: the vehicle,
    /// `[inject]`, `[[fault]]`, `[recovery]`, `[cascade]`, `[outcome]`, and the keys no section
    /// checks alone ([`RunConfig::validate_run`]).
    pub fn problems(&self) -> Vec<String> {
        let mut errs = Vec::new();
        if let Err(e) = self.vehicle.validate() {
            errs.push(e.to_string());
        }
        errs.extend(self.inject.problems());
        errs.extend(node::faults::problems(&self.fault));
        errs.extend(self.recovery.problems());
        if let Err(e) = self.cascade.validate() {
            errs.push(format!("{e:#}"));
        }
        errs.extend(self.outcome.problems());
        errs.extend(self.run_problems());
        let c = &self.cascade;
        if c.estimator.mass_adaptation
            && self.controller == ControllerKind::Mpc
            && !(c.outer.mpc_integral && c.inner.mpc_integral)
        {
            errs.push(format!(
                "`cascade.estimator.mass_adaptation` = true needs integral action in both loops of the MPC, and `cascade.outer.mpc_integral` = {}, `cascade.inner.mpc_integral` = {}: the loops fly the nominal mass's model, and only their integrators remove the steady offset a mass design leaves; set both to true, or mass_adaptation to false",
                c.outer.mpc_integral, c.inner.mpc_integral
            ));
        }
        errs
    }

    /// Checks the whole run file, reporting every problem at once (one a line).
    pub fn validate(&self) -> Result<()> {
        node::keys::all_or_none(self.problems())
    }

    /// Checks the keys no section checks alone: `duration_s` and `[plant]`, against the scenario
    /// and the disturbance set; every problem named with its key and the fix.
    pub fn validate_run(&self) -> Result<()> {
        node::keys::all_or_none(self.run_problems())
    }

    /// The problems [`RunConfig::validate_run`] reports.
    fn run_problems(&self) -> Vec<String> {
        let mut errs = Vec::new();
        if let Some(t) = self.duration_s {
            let full = self.scenario.duration_s();
            if !(t > 0.0 && t <= full) {
                errs.push(format!(
                    "`duration_s` = {t} is invalid: the {} scenario lasts {full:.2} s; use a time in (0, {full:.2}] or leave it out",
                    self.scenario.name()
                ));
            }
        }
        let p = &self.plant;
        if let Some(f) = &p.vehicle_factors
            && let Err(e) = f.apply(&self.vehicle)
        {
            errs.push(format!("`plant.vehicle_factors`: {e}"));
        }
        let windy = self.disturbance != Disturbance::None;
        if let Some(w) = p.turbulence_w20_kt {
            if !windy {
                errs.push(format!(
                    "`plant.turbulence_w20_kt` = {w} needs wind: set `disturbance` to \"wind\" or \"wind+uncertainty\", or leave the key out"
                ));
            } else if !(0.0..=100.0).contains(&w) {
                errs.push(format!("`plant.turbulence_w20_kt` = {w} is invalid: use a wind speed in [0, 100] kt (15 = light, 30 = moderate)"));
            }
        }
        if let Some(g) = p.gust_ned_m_s {
            if !windy {
                errs.push(format!(
                    "`plant.gust_ned_m_s` = {g:?} needs wind: set `disturbance` to \"wind\" or \"wind+uncertainty\", or leave the key out"
                ));
            } else if g.iter().any(|x| !x.is_finite() || x.abs() > 20.0) {
                errs.push(format!("`plant.gust_ned_m_s` = {g:?} is invalid: each component finite and within ±20 m/s"));
            }
        }
        if let Some(o) = p.initial_offset_ned_m {
            if o.iter().any(|x| !x.is_finite() || x.abs() > 50.0) {
                errs.push(format!(
                    "`plant.initial_offset_ned_m` = {o:?} is invalid: each component finite and within ±50 m"
                ));
            } else if o[2] != 0.0 && self.starts_on_ground() {
                errs.push(format!(
                    "`plant.initial_offset_ned_m` = {o:?} is invalid: the {} reference starts on the ground, so the down offset must be 0 (it would start the vehicle in or above the ground)",
                    self.scenario.name()
                ));
            }
        }
        errs
    }

    /// The reference starts on the ground (the vehicle stands on its feet at t = 0).
    pub fn starts_on_ground(&self) -> bool {
        self.scenario.reference(0.0, 0.0).pos_ned_m.z > -0.5
    }

    /// [s] how long the run flies.
    pub fn flight_duration_s(&self) -> f64 {
        self.duration_s.unwrap_or(self.scenario.duration_s())
    }

    /// Reads a run file and [validates](RunConfig::validate) it: every problem at once.
    pub fn from_toml_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading the run file {}", path.display()))?;
        let cfg: Self = toml::from_str(&text).with_context(|| format!("{} is not a valid run file", path.display()))?;
        let problems = cfg.problems();
        if !problems.is_empty() {
            anyhow::bail!(
                "{} is not a valid run file ({} problem{}):\n{}",
                path.display(),
                problems.len(),
                if problems.len() == 1 { "" } else { "s" },
                problems.join("\n")
            );
        }
        Ok(cfg)
    }

    /// The input delay h_s of the run [cycles]: the injected one, or the disturbance set's.
    pub fn input_delay(&self) -> usize {
        self.inject.input_delay_cycles.unwrap_or(Self::input_delay_of(self.disturbance))
    }

    /// The input delay of a disturbance set [cycles].
    pub fn input_delay_of(d: Disturbance) -> usize {
        if d == Disturbance::WindUncertainty { 2 } else { 0 }
    }

    /// The tuning the stages are built with: the run's, told the input delay when compensated.
    pub fn tuning(&self) -> CascadeConfig {
        let mut t = self.cascade.clone();
        t.input_delay_cycles = if self.delay_compensation { self.input_delay() } else { 0 };
        t
    }

    /// The schedule of the run: the cruise point alone, or the hover branch.
    pub fn schedule_mode(&self) -> FlightMode {
        if self.scenario.mode() == FlightMode::Cruise { FlightMode::Cruise } else { FlightMode::Hover }
    }

    /// [m/s] the cruise speed the scenario's references use.
    pub fn cruise_speed(&self, v: &Vehicle) -> Result<f64> {
        Ok(trim_mode(v, FlightMode::Cruise).context("trimming the cruise mode")?.speed_m_s)
    }

    /// The plant of the run, on the reference at t = 0: its position and velocity, the trim
    /// attitude at its heading, the actuators at the trim.
    pub fn plant(&self, v: &Vehicle) -> Result<Plant> {
        let schedule = Schedule::new(v, self.schedule_mode()).context("the operating points of the run")?;
        let r0 = self.scenario.reference(0.0, self.cruise_speed(v)?);
        // Trimmed on the reference at t = 0: its accelerated trim (velocity, acceleration, rates)
        // when the run feeds it forward, else the level trim of its scheduling speed.
        let level = schedule.trim_for(&r0);
        let (trim0, omega0) = match self.feedforward_table(v, 0.0)? {
            Some(tab) => {
                let ff = tab.at(0.0);
                (ff.trim(&r0), ff.omega_body_rad_s)
            }
            None => (level, Vector3::zeros()),
        };
        let att0 = r0.trim_attitude(&trim0);
        let s0 = State {
            pos_ned_m: match self.plant.initial_offset_ned_m {
                Some(o) => r0.pos_ned_m + Vector3::from(o),
                None => r0.pos_ned_m,
            },
            vel_body_m_s: att0.inverse() * r0.vel_ned_m_s,
            att_ned_from_body: att0,
            omega_body_rad_s: omega0,
        };
        Plant::new(&self.plant_config(), s0, trim0.inputs).context("building the plant")
    }

    /// The accelerated trims of the nominal vehicle along the run's reference over [0, `t_end_s`]
    /// (one per control cycle), when the run feeds them forward (`cascade.feedforward`).
    pub fn feedforward_table(&self, v: &Vehicle, t_end_s: f64) -> Result<Option<FeedforwardTable>> {
        if !self.cascade.feedforward {
            return Ok(None);
        }
        let schedule = Schedule::new(v, self.schedule_mode()).context("the operating points of the run")?;
        let speed = self.cruise_speed(v)?;
        let sc = self.scenario;
        let dt = self.cascade.inner.ts_s;
        FeedforwardTable::new(v, |t| sc.reference(t, speed), |r| schedule.trim_for(r), dt, t_end_s.max(dt))
            .map(Some)
            .with_context(|| {
                format!(
                    "the {} reference asks for more than the vehicle can fly (set `cascade.feedforward = false` to fly it without feedforward)",
                    sc.name()
                )
            })
    }

    /// The plant of this run.
    pub fn plant_config(&self) -> PlantConfig {
        let p = &self.plant;
        let wind = match self.disturbance {
            Disturbance::None => WindParams::default(),
            Disturbance::Wind | Disturbance::WindUncertainty => WindParams {
                mean_ned_m_s: [0.0; 3],
                gust_start_s: 1.0,
                gust_ned_m_s: p.gust_ned_m_s.unwrap_or([1.2, 1.2, 1.2]),
                dryden: Some(DrydenParams {
                    w20_kt: p.turbulence_w20_kt.unwrap_or(DrydenParams::default().w20_kt),
                    ..DrydenParams::default()
                }),
            },
        };
        let uncertain = self.disturbance == Disturbance::WindUncertainty;
        PlantConfig {
            vehicle: self.vehicle.clone(),
            uncertainty: uncertain.then_some(Uncertainty { max_relative: 0.3, seed: self.seed }),
            vehicle_factors: p.vehicle_factors,
            wind,
            input_delay_cycles: self.input_delay(),
            state_delay_cycles: self.inject.state_delay_cycles.unwrap_or(if uncertain { 1 } else { 0 }),
            seed: self.seed,
            ..PlantConfig::default()
        }
    }
}

/// Writes `cfg` as a fully resolved run file.
pub fn write_run_file(cfg: &SimConfig, path: &Path) -> Result<()> {
    let header = "# dfuav-stack run file, fully resolved: `dfuav-stack sim --config <this file>` repeats the run.\n";
    let text = format!("{header}{}", toml::to_string(cfg).context("encoding the resolved configuration")?);
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}
