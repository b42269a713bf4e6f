//! Delay injection (`[inject]` in a run file, `--inject-*` on the command line): the plant's input
//! and state delays in cycles, a transport delay on any topic, a compute stall in any stage.
//! Delays in cycles change the flight (and `sim` flies them too); transport delays and stalls only
//! cost time, so lockstep flights keep their result and realtime ones meet their deadlines or not.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{Result, anyhow};
use serde::{Deserialize, Deserializer, Serialize};

use crate::role::Role;

/// [µs] the longest delay or stall accepted.
pub const MAX_US: u64 = 10_000_000;

/// A topic whose publisher can be held back (`inject.transport_delay_us.<topic>`). Declared in
/// the order of the names, so a map keyed by it is written in the order of the names.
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

    /// The topic of the bus topic `t`, if a delay can be injected on it.
    pub fn of<T>(t: &bus::topic::Topic<T>) -> Option<Topic> {
        Self::ALL.into_iter().find(|x| x.name() == t.name)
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
    /// estimator, mpc-outer or mpc-inner (written as its name).
    #[serde(with = "crate::keys::stage")]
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
        crate::keys::all_or_none(self.problems())
    }

    /// The transport delay of `topic`, if any.
    pub fn transport_delay(&self, topic: Topic) -> Option<Duration> {
        self.transport_delay_us.get(&topic).filter(|us| **us > 0).map(|us| Duration::from_micros(*us))
    }

    /// The stall of `stage` in cycle `k`, if any (the sleeping ones; [`Inject::busy_stall`] the others).
    pub fn stall(&self, stage: Role, k: u64) -> Option<Duration> {
        self.stalls(stage, k, false)
    }

    /// The busy stall of `stage` in cycle `k`, if any: CPU time the stage burns.
    pub fn busy_stall(&self, stage: Role, k: u64) -> Option<Duration> {
        self.stalls(stage, k, true)
    }

    fn stalls(&self, stage: Role, k: u64, busy: bool) -> Option<Duration> {
        self.stall
            .iter()
            .filter(|s| {
                s.busy == busy && s.stage == stage && (s.from_cycle..s.from_cycle.saturating_add(s.cycles)).contains(&k)
            })
            .map(|s| Duration::from_micros(s.us))
            .max()
    }

    /// Parses `TOPIC=US` (`--inject-delay`).
    pub fn parse_delay(s: &str) -> Result<(Topic, u64)> {
        let (t, us) = s.split_once('=').ok_or_else(|| {
            anyhow!("--inject-delay `{s}` is invalid: write TOPIC=MICROSECONDS, e.g. actuator_cmd=500")
        })?;
        let us = us.parse().map_err(|_| anyhow!("--inject-delay `{s}`: `{us}` is not a whole number of µs"))?;
        let t = t.parse::<Topic>().map_err(|e| anyhow!("--inject-delay `{s}`: {e}"))?;
        Ok((t, us))
    }

    /// Parses `STAGE=US@CYCLE[+N][:busy]` (`--inject-stall`).
    pub fn parse_stall(s: &str) -> Result<Stall> {
        let bad = || {
            anyhow!(
                "--inject-stall `{s}` is invalid: write STAGE=MICROSECONDS@CYCLE[+CYCLES][:busy], e.g. mpc-inner=30000@200"
            )
        };
        let (spec, busy) = match s.strip_suffix(":busy") {
            Some(spec) => (spec, true),
            None => (s, false),
        };
        let (stage, rest) = spec.split_once('=').ok_or_else(bad)?;
        let (us, when) = rest.split_once('@').ok_or_else(bad)?;
        let (from, n) = when.split_once('+').unwrap_or((when, "1"));
        let (us, from_cycle, cycles) =
            (us.parse().map_err(|_| bad())?, from.parse().map_err(|_| bad())?, n.parse().map_err(|_| bad())?);
        let stage = Role::from_name(stage).filter(|r| STAGES.contains(r)).ok_or_else(|| {
            anyhow!("--inject-stall: stage `{stage}` is invalid: use one of {}", STAGES.map(Role::name).join(", "))
        })?;
        Ok(Stall { stage, us, from_cycle, cycles, busy })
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
    crate::keys::indexed(d, "inject.stall")
}

/// Sleeps `d` (an injected delay or stall), if any.
pub fn pause(d: Option<Duration>) {
    if let Some(d) = d {
        std::thread::sleep(d);
    }
}

/// Burns `d` on the CPU (a busy stall: a solver overrun), if any.
pub fn burn(d: Option<Duration>) {
    if let Some(d) = d {
        let end = std::time::Instant::now() + d;
        while std::time::Instant::now() < end {
            std::hint::spin_loop();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn injections_parse_and_bad_ones_are_named() {
        let s = Inject::parse_stall("mpc-inner=30000@200+3").unwrap();
        assert_eq!((s.stage, s.us, s.from_cycle, s.cycles), (Role::MpcInner, 30000, 200, 3));
        let i = Inject { stall: vec![s], ..Default::default() };
        assert_eq!(i.stall(Role::MpcInner, 202), Some(Duration::from_millis(30)));
        assert_eq!(i.stall(Role::MpcInner, 203), None);
        assert_eq!(i.busy_stall(Role::MpcInner, 202), None, "a sleeping stall is not a busy one");
        let b = Inject::parse_stall("mpc-outer=500@10:busy").unwrap();
        assert!(b.busy && b.us == 500 && b.cycles == 1);
        let i = Inject { stall: vec![b], ..Default::default() };
        assert_eq!(
            (i.busy_stall(Role::MpcOuter, 10), i.stall(Role::MpcOuter, 10)),
            (Some(Duration::from_micros(500)), None)
        );
        assert!(Inject::parse_stall("mpc-inner=30000").unwrap_err().to_string().contains("STAGE=MICROSECONDS@CYCLE"));
        assert!(Inject::parse_stall("gps=5@1").unwrap_err().to_string().contains("`gps`"));
        assert!(Inject::parse_stall("plant=5@1").unwrap_err().to_string().contains("`plant`"));
        assert_eq!(Inject::parse_delay("actuator_cmd=500").unwrap(), (Topic::ActuatorCmd, 500));
        assert!(Inject::parse_delay("thrust=5").unwrap_err().to_string().contains("`thrust`"));
        let bad = Inject {
            stall: vec![Stall { stage: Role::Plant, us: 1, from_cycle: 0, cycles: 1, busy: false }],
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("`plant`"));
    }

    #[test]
    fn every_delay_topic_is_a_bus_topic_of_its_name() {
        for t in Topic::ALL {
            assert_eq!(t.name().parse::<Topic>(), Ok(t));
            assert!(bus::topic::check_name(t.name()).is_ok(), "{t:?}");
        }
        assert_eq!(Topic::of(&bus::topic::ACTUATOR_CMD), Some(Topic::ActuatorCmd));
        assert_eq!(Topic::of(&bus::topic::STATUS), None);
    }
}
