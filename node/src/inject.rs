//! Delay injection (`[inject]` in a run file, `--inject-*` on the command line): the plant's input
//! and state delays in cycles, a transport delay on any topic, a compute stall in any stage.
//! Delays in cycles change the flight (and `sim` flies them too); transport delays and stalls only
//! cost time, so lockstep flights keep their result and realtime ones meet their deadlines or not.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// [µs] the longest delay or stall accepted.
pub const MAX_US: u64 = 10_000_000;

/// A compute stall: the stage sleeps `us` before its step, in cycles [from_cycle, from_cycle + cycles).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stall {
    /// estimator, mpc-outer or mpc-inner.
    pub stage: String,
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

/// What a run injects.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Inject {
    /// Input delay h_s [cycles] of the plant, replacing the disturbance set's.
    pub input_delay_cycles: Option<usize>,
    /// State delay s_u [cycles] of the plant, replacing the disturbance set's.
    pub state_delay_cycles: Option<usize>,
    /// [µs] per topic: the publisher waits this long before each send.
    pub transport_delay_us: BTreeMap<String, u64>,
    /// Compute stalls.
    pub stall: Vec<Stall>,
}

const STAGES: [&str; 3] = ["estimator", "mpc-outer", "mpc-inner"];

impl Inject {
    /// Refuses names and values that do not exist, naming the key, the value and the fix.
    pub fn validate(&self) -> Result<()> {
        for (k, v) in [
            ("inject.input_delay_cycles", self.input_delay_cycles),
            ("inject.state_delay_cycles", self.state_delay_cycles),
        ] {
            if let Some(v) = v.filter(|v| *v > 100) {
                bail!("`{k}` = {v} is invalid: use 0 to 100 cycles");
            }
        }
        for (t, us) in &self.transport_delay_us {
            bus::topic::check_name(t).map_err(|e| anyhow::anyhow!("`inject.transport_delay_us`: {e}"))?;
            if *us > MAX_US {
                bail!("`inject.transport_delay_us.{t}` = {us} is invalid: use 0 to {MAX_US} µs");
            }
        }
        for s in &self.stall {
            if !STAGES.contains(&s.stage.as_str()) {
                bail!("`inject.stall.stage` = `{}` is invalid: use one of {}", s.stage, STAGES.join(", "));
            }
            if s.us > MAX_US {
                bail!("`inject.stall.us` = {} is invalid: use 0 to {MAX_US} µs", s.us);
            }
        }
        Ok(())
    }

    /// The transport delay of `topic`, if any.
    pub fn transport_delay(&self, topic: &str) -> Option<Duration> {
        self.transport_delay_us.get(topic).filter(|us| **us > 0).map(|us| Duration::from_micros(*us))
    }

    /// The stall of `stage` in cycle `k`, if any (the sleeping ones; [`Inject::busy_stall`] the others).
    pub fn stall(&self, stage: &str, k: u64) -> Option<Duration> {
        self.stalls(stage, k, false)
    }

    /// The busy stall of `stage` in cycle `k`, if any: CPU time the stage burns.
    pub fn busy_stall(&self, stage: &str, k: u64) -> Option<Duration> {
        self.stalls(stage, k, true)
    }

    fn stalls(&self, stage: &str, k: u64, busy: bool) -> Option<Duration> {
        self.stall
            .iter()
            .filter(|s| {
                s.busy == busy && s.stage == stage && (s.from_cycle..s.from_cycle.saturating_add(s.cycles)).contains(&k)
            })
            .map(|s| Duration::from_micros(s.us))
            .max()
    }

    /// Parses `TOPIC=US` (`--inject-delay`).
    pub fn parse_delay(s: &str) -> Result<(String, u64)> {
        let (t, us) = s.split_once('=').ok_or_else(|| {
            anyhow::anyhow!("--inject-delay `{s}` is invalid: write TOPIC=MICROSECONDS, e.g. actuator_cmd=500")
        })?;
        let us = us.parse().map_err(|_| anyhow::anyhow!("--inject-delay `{s}`: `{us}` is not a whole number of µs"))?;
        Ok((t.to_owned(), us))
    }

    /// Parses `STAGE=US@CYCLE[+N][:busy]` (`--inject-stall`).
    pub fn parse_stall(s: &str) -> Result<Stall> {
        let bad = || {
            anyhow::anyhow!(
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
        Ok(Stall {
            stage: stage.to_owned(),
            us: us.parse().map_err(|_| bad())?,
            from_cycle: from.parse().map_err(|_| bad())?,
            cycles: n.parse().map_err(|_| bad())?,
            busy,
        })
    }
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
        assert_eq!((s.stage.as_str(), s.us, s.from_cycle, s.cycles), ("mpc-inner", 30000, 200, 3));
        let i = Inject { stall: vec![s], ..Default::default() };
        assert_eq!(i.stall("mpc-inner", 202), Some(Duration::from_millis(30)));
        assert_eq!(i.stall("mpc-inner", 203), None);
        assert_eq!(i.busy_stall("mpc-inner", 202), None, "a sleeping stall is not a busy one");
        let b = Inject::parse_stall("mpc-outer=500@10:busy").unwrap();
        assert!(b.busy && b.us == 500 && b.cycles == 1);
        let i = Inject { stall: vec![b], ..Default::default() };
        assert_eq!((i.busy_stall("mpc-outer", 10), i.stall("mpc-outer", 10)), (Some(Duration::from_micros(500)), None));
        assert!(Inject::parse_stall("mpc-inner=30000").unwrap_err().to_string().contains("STAGE=MICROSECONDS@CYCLE"));
        assert_eq!(Inject::parse_delay("actuator_cmd=500").unwrap(), ("actuator_cmd".into(), 500));
        let bad = Inject { transport_delay_us: [("thrust".to_owned(), 5)].into(), ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("thrust"));
        let bad = Inject {
            stall: vec![Stall { stage: "gps".into(), us: 1, from_cycle: 0, cycles: 1, busy: false }],
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("`gps`"));
    }
}
