//! `latency.json`: the latency of a stack run, one typed document written and read back by the
//! same type ([`LatencyReport`]). Every key is required when it is read ([`LatencyReport::read`]):
//! a key renamed or left out is an error naming the file and the key. The keys a kind of run
//! adds come as a group: `misses` and `witness` under the realtime schedule, the bench's
//! `baseline`, `overhead_ratio`, `overhead_ratio_definition`, `recorder` and `machine` after
//! `dfuav-stack bench`; a group is there whole or not at all.
//!
//! A number that is not finite is written as `null` (JSON has no NaN) and read back as NaN.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use flight::latency::{Latencies, Metric, Percentiles};
use serde::{Deserialize, Deserializer, Serialize};

use crate::attribution::{MissReport, WitnessReport};

/// The `format` of the documents this module writes and reads.
pub const FORMAT: &str = "dfuav.latency.v1";

/// The `units` line of every latency.json.
pub const UNITS: &str = "µs; hops: publish → receipt by the process whose cycle it completes; e2e: Measurement publish → ActuatorCmd receipt by the plant";

/// What the bench's overhead ratio is (`overhead_ratio_definition`).
pub const OVERHEAD_RATIO_DEFINITION: &str =
    "e2e_transport p99 (e2e less the three stages' compute, per cycle) / (4 × raw one-way hop p99)";

/// `latency.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatencyReport {
    /// [`FORMAT`].
    pub format: String,
    /// [`UNITS`].
    pub units: String,
    /// `lockstep`, or `realtime at <rate> Hz`.
    pub schedule: String,
    /// [Hz] the cycle rate: the realtime rate, or the cycles per second lockstep flew.
    #[serde(deserialize_with = "nan_if_null")]
    pub rate_hz: f64,
    /// Cycles flown.
    pub cycles: u64,
    /// Commands that missed their deadline (realtime; 0 in lockstep).
    pub deadline_misses: u64,
    /// Cycles the supervisor closed without every message.
    pub stale_cycles: u64,
    /// Measurement publish → receipt of the ActuatorCmd answering it by the plant.
    pub e2e: Percentiles,
    /// [`LatencyReport::e2e`] less the three stages' compute.
    pub e2e_transport: Percentiles,
    /// The plant's wake-up lateness against its boundary.
    pub plant_lateness: Percentiles,
    /// Per topic (`actuator_cmd`, ...): publish → receipt by the process whose cycle it completes.
    pub hops: BTreeMap<String, Percentiles>,
    /// Per stage (`estimator`, `mpc-outer`, `mpc-inner`): its compute.
    pub stages: BTreeMap<String, Percentiles>,
    /// (realtime) the misses, attributed.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "present")]
    pub misses: Option<MissReport>,
    /// (realtime) what the witness threads saw (`null`: no witness ran).
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "present")]
    pub witness: Option<Option<WitnessReport>>,
    /// (bench) the raw iceoryx2 hop and the in-process flight.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "present")]
    pub baseline: Option<Baseline>,
    /// (bench) e2e_transport p99 / (4 × raw hop p99).
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "present_nan_if_null")]
    pub overhead_ratio: Option<f64>,
    /// (bench) [`OVERHEAD_RATIO_DEFINITION`].
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "present")]
    pub overhead_ratio_definition: Option<String>,
    /// (bench) the flight recorder and its cost (`null`: the stack ran without it).
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "present")]
    pub recorder: Option<Option<RecorderCost>>,
    /// (bench) the machine's noise: steal and the probes.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "present")]
    pub machine: Option<Machine>,
}

/// The bench's baselines (`baseline`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Baseline {
    /// The raw one-way iceoryx2 hop, ping-pong between two processes.
    pub raw_hop: Percentiles,
    /// The same flight in one process.
    pub in_process: InProcess,
}

/// The same flight in one process (`baseline.in_process`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InProcess {
    /// Cycles flown.
    pub cycles: u64,
    /// [µs] wall time per cycle, mean.
    #[serde(deserialize_with = "nan_if_null")]
    pub cycle_mean_us: f64,
}

/// The flight recorder of the bench's run and its cost (`recorder`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecorderCost {
    /// [B] flight.mcap.
    pub bytes: u64,
    /// Messages recorded.
    pub messages: u64,
    /// Records missing.
    pub lost: u64,
    /// [B] per cycle.
    #[serde(deserialize_with = "nan_if_null")]
    pub bytes_per_cycle: f64,
    /// The run with the recorder.
    pub with: RecorderRun,
    /// The same flight without it (`null`: not flown).
    #[serde(deserialize_with = "required")]
    pub without: Option<RecorderRun>,
}

/// One run of the recorder's comparison (`recorder.with`, `recorder.without`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecorderRun {
    /// [µs] e2e less compute, p99.
    #[serde(deserialize_with = "nan_if_null")]
    pub e2e_transport_p99_us: f64,
    /// [µs] e2e, p99.
    #[serde(deserialize_with = "nan_if_null")]
    pub e2e_p99_us: f64,
    /// Its overhead ratio.
    #[serde(deserialize_with = "nan_if_null")]
    pub overhead_ratio: f64,
    /// Its deadline misses.
    pub deadline_misses: u64,
}

/// The machine's noise around the bench's run (`machine`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Machine {
    /// CPU time the hypervisor took during the run (`null`: no /proc/stat).
    #[serde(deserialize_with = "required")]
    pub steal: Option<Steal>,
    /// The probes before and after the run.
    pub probe: Vec<Probe>,
}

impl LatencyReport {
    /// The report of a stack run from its histograms; the realtime and bench keys left out.
    pub fn of(
        lat: &Latencies,
        schedule: &str,
        rate_hz: f64,
        cycles: u64,
        deadline_misses: u64,
        stale_cycles: u64,
    ) -> Self {
        let group = |prefix: &str| -> BTreeMap<String, Percentiles> {
            lat.named()
                .into_iter()
                .filter_map(|(name, h)| name.strip_prefix(prefix).map(|t| (t.to_owned(), Percentiles::of(h))))
                .collect()
        };
        Self {
            format: FORMAT.to_owned(),
            units: UNITS.to_owned(),
            schedule: schedule.to_owned(),
            rate_hz,
            cycles,
            deadline_misses,
            stale_cycles,
            e2e: lat.percentiles(Metric::E2e),
            e2e_transport: lat.percentiles(Metric::E2eTransport),
            plant_lateness: lat.percentiles(Metric::PlantLateness),
            hops: group("hop."),
            stages: group("stage."),
            misses: None,
            witness: None,
            baseline: None,
            overhead_ratio: None,
            overhead_ratio_definition: None,
            recorder: None,
            machine: None,
        }
    }

    /// Reads `path`; a key that is missing, renamed or of the wrong type is an error naming the
    /// file and the key.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_json(&text).with_context(|| format!("{} is not a latency.json of format {FORMAT}", path.display()))
    }

    /// Parses the text of a `latency.json`.
    pub fn from_json(text: &str) -> Result<Self> {
        let r: Self = serde_json::from_str(text)?;
        if r.format != FORMAT {
            bail!("`format` = {:?}: this build reads {FORMAT:?}", r.format);
        }
        // `lockstep`, or `realtime at <rate> Hz`.
        let realtime = r.schedule.starts_with("realtime");
        for (key, there) in [("misses", r.misses.is_some()), ("witness", r.witness.is_some())] {
            if there != realtime {
                bail!(
                    "`{key}` is {} under `schedule` = {:?}: a realtime run writes it, a lockstep one does not",
                    if there { "present" } else { "missing" },
                    r.schedule
                );
            }
        }
        let bench = [
            ("baseline", r.baseline.is_some()),
            ("overhead_ratio", r.overhead_ratio.is_some()),
            ("overhead_ratio_definition", r.overhead_ratio_definition.is_some()),
            ("recorder", r.recorder.is_some()),
            ("machine", r.machine.is_some()),
        ];
        if bench.iter().any(|(_, there)| *there) {
            if let Some((key, _)) = bench.iter().find(|(_, there)| !*there) {
                bail!("missing field `{key}`: the bench writes all of its keys, or none");
            }
        }
        Ok(r)
    }

    /// The text of `latency.json`: its keys sorted at every level.
    pub fn to_json(&self) -> Result<String> {
        // Through a `Value`, whose objects sort their keys: the order the file has always had.
        Ok(serde_json::to_string_pretty(&serde_json::to_value(self)?)? + "\n")
    }

    /// Writes `dir/latency.json`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let p = dir.join("latency.json");
        std::fs::write(&p, self.to_json()?).with_context(|| format!("writing {}", p.display()))
    }
}

/// A key only some runs have: absent is `None`, present (`null` too, for an `Option` inside) is `Some`.
fn present<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<T>, D::Error> {
    T::deserialize(d).map(Some)
}

/// [`present`] for a number written `null` when not finite.
fn present_nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    nan_if_null(d).map(Some)
}

/// An `Option` key that must be present (`null` is `None`; a missing key is an error).
fn required<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<T, D::Error> {
    T::deserialize(d)
}

/// A number written `null` when it was not finite, read back as NaN.
fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// CPU time the hypervisor took from this VM (`steal` in /proc/stat) during a run: a CPU stolen for
/// tens of milliseconds is a wake-up that tens of milliseconds late, whatever the process's priority.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Steal {
    /// [ms] steal of each CPU over the run.
    pub per_cpu_ms: Vec<f64>,
    /// [ms] the largest steal of all CPUs together within one sampling window.
    pub worst_window_ms: f64,
    /// [ms] the sampling window.
    pub window_ms: u64,
    /// Windows in which some CPU was stolen.
    pub windows_with_steal: u64,
    /// Windows sampled.
    pub windows: u64,
}

/// What the machine-noise probe measured on one core: a SCHED_FIFO thread (when permitted) that
/// does nothing but sleep to absolute deadlines one period apart, as the plant does, with nothing
/// of the stack running. Its late wakes are the machine's, not the stack's.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Probe {
    /// The core it was pinned to.
    pub core: usize,
    /// `before` or `after` the stack run.
    pub when: String,
    /// [µs] the period slept to.
    pub period_us: f64,
    /// It ran SCHED_FIFO.
    pub fifo: bool,
    /// Wake-up lateness against each deadline.
    pub lateness: Percentiles,
    /// Wakes later than a whole period: where a plant would have missed its deadline.
    pub late_wakes: u64,
    /// Thread CPU time (`CLOCK_THREAD_CPUTIME_ID`) of each run of a fixed workload, run back to
    /// back for as long as the sleeper slept, the same instructions every time: its spread is what the machine adds to a thread's CPU clock
    /// (a kernel without `CONFIG_IRQ_TIME_ACCOUNTING`, as here, charges interrupt work to the
    /// thread it interrupted), the scale up to which a stage's own CPU time is weak evidence of
    /// compute.
    #[serde(default)]
    pub workload_cpu: Option<Percentiles>,
    /// Workload runs whose CPU time exceeded the workload's median by more than 100 µs.
    #[serde(default)]
    pub workload_inflated: u64,
    /// [s] the thread CPU time of all the workload's runs (`workload_inflated` per CPU-second is
    /// the rate at which a running stage's step is charged 100 µs or more that is not its own).
    #[serde(default)]
    pub workload_cpu_s: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lockstep() -> LatencyReport {
        let mut lat = Latencies::default();
        for ns in [10_000, 20_000, 30_000] {
            lat.record(Metric::E2e, ns);
            lat.record(Metric::HopActuatorCmd, ns / 10);
            lat.record(Metric::StageMpcInner, ns / 2);
        }
        LatencyReport::of(&lat, "lockstep", 812.5, 3, 0, 0)
    }

    #[test]
    fn a_report_reads_back_equal_and_its_keys_are_the_files() {
        let r = lockstep();
        let text = r.to_json().unwrap();
        assert_eq!(LatencyReport::from_json(&text).unwrap(), r);
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            [
                "cycles",
                "deadline_misses",
                "e2e",
                "e2e_transport",
                "format",
                "hops",
                "plant_lateness",
                "rate_hz",
                "schedule",
                "stages",
                "stale_cycles",
                "units"
            ]
        );
        assert_eq!(v["hops"]["actuator_cmd"]["count"], 3);
        assert_eq!(v["stages"]["mpc-inner"]["count"], 3);
        assert!(v["hops"].get("measurement").is_none(), "an empty histogram is left out");
    }

    #[test]
    fn a_missing_key_is_an_error_naming_the_file_and_the_key() {
        let text = lockstep().to_json().unwrap();
        let dir = std::env::temp_dir().join(format!("dfuav-latency-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for key in ["stale_cycles", "e2e_transport", "hops"] {
            let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
            v.as_object_mut().unwrap().remove(key);
            let p = dir.join("latency.json");
            std::fs::write(&p, v.to_string()).unwrap();
            let e = format!("{:#}", LatencyReport::read(&p).unwrap_err());
            assert!(e.contains(&p.display().to_string()) && e.contains(&format!("`{key}`")), "{key}: {e}");
        }
        // The realtime keys come with the realtime schedule, the bench's all together.
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["schedule"] = "realtime at 100 Hz".into();
        let e = LatencyReport::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(e.contains("`misses`"), "{e}");
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["overhead_ratio"] = serde_json::Value::Null;
        let e = LatencyReport::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(e.contains("`baseline`"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
