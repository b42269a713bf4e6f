//! `[inject]`: delays and stalls a run injects, with typed keys: a transport delay is keyed by a
//! [`Topic`], a stall names its stage as a [`Role`]. The TOML is the one `node::inject::Inject`
//! reads (the same key names and values); [`Inject::runtime`] hands the processes that type.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{Result, anyhow};
use node::inject::MAX_US;
use node::role::Role;
use serde::{Deserialize, Deserializer, Serialize};

/// A topic whose publisher can be held back (`inject.transport_delay_us.<topic>`). Declared in
/// the order of the names, so a map keyed by it is written in the order a map keyed by the name
/// was.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Topic {
    /// mpc-inner's actuator command.
    ActuatorCmd,
    /// mpc-outer's attitude setpoint.
    AttitudeSetpoint,
    /// The plant's true state.
    GroundTruth,
    /// The plant's sensor data.
    Measurement,
    /// The supervisor's reference of each cycle.
    Reference,
    /// The estimator's state estimate.
    StateEstimate,
}

impl Topic {
    /// Every topic a delay can be injected on.
    pub const ALL: [Topic; 6] = [
        Topic::ActuatorCmd,
        Topic::AttitudeSetpoint,
        Topic::GroundTruth,
        Topic::Measurement,
        Topic::Reference,
        Topic::StateEstimate,
    ];

    /// Its name on the bus (`bus::topic`).
    pub fn name(self) -> &'static str {
        match self {
            Topic::ActuatorCmd => bus::topic::ACTUATOR_CMD.name,
            Topic::AttitudeSetpoint => bus::topic::ATTITUDE_SETPOINT.name,
            Topic::GroundTruth => bus::topic::GROUND_TRUTH.name,
            Topic::Measurement => bus::topic::MEASUREMENT.name,
            Topic::Reference => bus::topic::REFERENCE.name,
            Topic::StateEstimate => bus::topic::STATE_ESTIMATE.name,
        }
    }
}

impl std::str::FromStr for Topic {
    type Err = String;

    /// The topic named `s`; another name is refused with the choices.
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL.into_iter().find(|t| t.name() == s).ok_or_else(|| {
            format!(
                "`{s}` is not a topic a delay can be injected on: use one of {}",
                Self::ALL.map(Topic::name).join(", ")
            )
        })
    }
}

/// The stages a stall can hit.
pub const STAGES: [Role; 3] = [Role::Estimator, Role::MpcOuter, Role::MpcInner];

/// A compute stall: the stage sleeps `us` before its step, in cycles [from_cycle, from_cycle + cycles).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stall {
    /// estimator, mpc-outer or mpc-inner.
    #[serde(with = "crate::role::stage")]
    pub stage: Role,
    /// [µs] the stall.
    pub us: u64,
    /// First stalled cycle.
    pub from_cycle: u64,
    /// Stalled cycles.
    #[serde(default = "one")]
    pub cycles: u64,
    /// The stage burns the stall on its CPU (a solver overrun: the deadline-miss attribution
    /// calls it *compute*) instead of sleeping it (an injected stall: *fault*).
    #[serde(default)]
    pub busy: bool,
}

fn one() -> u64 {
    1
}

impl Stall {
    /// The stall of a `--inject-stall` (`node::inject::Inject::parse_stall`), its stage typed.
    pub fn from_runtime(s: &node::inject::Stall) -> Result<Self> {
        let stage = Role::from_name(&s.stage).filter(|r| STAGES.contains(r)).ok_or_else(|| {
            anyhow!("--inject-stall: stage `{}` is invalid: use one of {}", s.stage, STAGES.map(Role::name).join(", "))
        })?;
        Ok(Self { stage, us: s.us, from_cycle: s.from_cycle, cycles: s.cycles, busy: s.busy })
    }
}

/// What a run injects (`[inject]`).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Inject {
    /// Input delay h_s [cycles] of the plant, replacing the disturbance set's.
    pub input_delay_cycles: Option<usize>,
    /// State delay s_u [cycles] of the plant, replacing the disturbance set's.
    pub state_delay_cycles: Option<usize>,
    /// [µs] per topic: the publisher waits this long before each send.
    #[serde(deserialize_with = "delays")]
    pub transport_delay_us: BTreeMap<Topic, u64>,
    /// Compute stalls.
    #[serde(deserialize_with = "stalls")]
    pub stall: Vec<Stall>,
}

impl Inject {
    /// Every value out of range, each naming the key, the value and the fix.
    pub fn problems(&self) -> Vec<String> {
        let mut errs = Vec::new();
        for (k, v) in [
            ("inject.input_delay_cycles", self.input_delay_cycles),
            ("inject.state_delay_cycles", self.state_delay_cycles),
        ] {
            if let Some(v) = v.filter(|v| *v > 100) {
                errs.push(format!("`{k}` = {v} is invalid: use 0 to 100 cycles"));
            }
        }
        for (t, us) in &self.transport_delay_us {
            if *us > MAX_US {
                errs.push(format!("`inject.transport_delay_us.{}` = {us} is invalid: use 0 to {MAX_US} µs", t.name()));
            }
        }
        for (i, s) in self.stall.iter().enumerate() {
            if !STAGES.contains(&s.stage) {
                errs.push(format!(
                    "`inject.stall[{i}].stage` = `{}` is invalid: use one of {}",
                    s.stage.name(),
                    STAGES.map(Role::name).join(", ")
                ));
            }
            if s.us > MAX_US {
                errs.push(format!("`inject.stall[{i}].us` = {} is invalid: use 0 to {MAX_US} µs", s.us));
            }
        }
        errs
    }

    /// Refuses values that do not exist, naming every key, its value and the fix.
    pub fn validate(&self) -> Result<()> {
        crate::role::all_or_none(self.problems())
    }

    /// The transport delay of `topic`, if any.
    pub fn transport_delay(&self, topic: Topic) -> Option<Duration> {
        self.transport_delay_us.get(&topic).filter(|us| **us > 0).map(|us| Duration::from_micros(*us))
    }

    /// The injection as the processes' runtime takes it (`node::inject::Inject`).
    pub fn runtime(&self) -> node::inject::Inject {
        node::inject::Inject {
            input_delay_cycles: self.input_delay_cycles,
            state_delay_cycles: self.state_delay_cycles,
            transport_delay_us: self.transport_delay_us.iter().map(|(t, us)| (t.name().to_owned(), *us)).collect(),
            stall: self
                .stall
                .iter()
                .map(|s| node::inject::Stall {
                    stage: s.stage.name().to_owned(),
                    us: s.us,
                    from_cycle: s.from_cycle,
                    cycles: s.cycles,
                    busy: s.busy,
                })
                .collect(),
        }
    }
}

/// `transport_delay_us`, an unknown topic named with its key and the choices.
fn delays<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<Topic, u64>, D::Error> {
    use serde::de::Error as _;
    BTreeMap::<String, u64>::deserialize(d)?
        .into_iter()
        .map(|(k, us)| {
            k.parse::<Topic>()
                .map(|t| (t, us))
                .map_err(|e| D::Error::custom(format_args!("`inject.transport_delay_us.{k}` is invalid: {e}")))
        })
        .collect()
}

/// `[[inject.stall]]`, an error in entry `i` named `inject.stall[i]`.
fn stalls<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Stall>, D::Error> {
    crate::role::indexed(d, "inject.stall")
}
