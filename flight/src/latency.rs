//! Latency histograms of a stack run, written as HdrHistogram percentile distributions (`.hgrm`,
//! the text `HistogramLogProcessor` and the HdrHistogram plotter read) and summarised in latency.json
//! (whose type is the supervisor's `latency::LatencyReport`: it holds the supervisor's keys too).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use hdrhistogram::Histogram;

/// Percentiles of a latency or compute-time histogram.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Percentiles {
    /// Samples.
    pub count: u64,
    /// [µs] median.
    pub p50_us: f64,
    /// [µs] 99th percentile.
    pub p99_us: f64,
    /// [µs] 99.9th percentile.
    pub p999_us: f64,
    /// [µs] worst.
    pub max_us: f64,
}

impl Percentiles {
    /// Of a histogram in ns.
    pub fn of(h: &Histogram<u64>) -> Self {
        let us = |v: u64| v as f64 / 1000.0;
        Self {
            count: h.len(),
            p50_us: us(h.value_at_quantile(0.5)),
            p99_us: us(h.value_at_quantile(0.99)),
            p999_us: us(h.value_at_quantile(0.999)),
            max_us: us(h.max()),
        }
    }
}

/// A histogram of nanoseconds, 1 ns to 60 s, 3 significant digits.
pub fn histogram_ns() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid bounds")
}

/// The percentile distribution of `h` (values in ns) in HdrHistogram's `.hgrm` text format, values in µs.
pub fn hgrm(h: &Histogram<u64>) -> String {
    let mut s = format!("{:>12} {:>14} {:>10} {:>14}\n\n", "Value", "Percentile", "TotalCount", "1/(1-Percentile)");
    let mut total = 0u64;
    for v in h.iter_quantiles(5) {
        total += v.count_since_last_iteration();
        let q = v.quantile_iterated_to();
        let us = v.value_iterated_to() as f64 / 1000.0;
        if q < 1.0 {
            let _ = writeln!(s, "{us:>12.3} {q:>14.12} {total:>10} {:>14.2}", 1.0 / (1.0 - q));
        } else {
            let _ = writeln!(s, "{us:>12.3} {q:>14.12} {total:>10}",);
        }
    }
    let us = |v: f64| v / 1000.0;
    let _ = writeln!(s, "#[Mean    = {:>12.3}, StdDeviation   = {:>12.3}]", us(h.mean()), us(h.stdev()));
    let _ = writeln!(s, "#[Max     = {:>12.3}, Total count    = {:>12}]", us(h.max() as f64), h.len());
    let _ = writeln!(s, "#[Buckets = {:>12}, SubBuckets     = {:>12}]", h.buckets(), h.distinct_values());
    s
}

/// Reads the total count back from a `.hgrm` text (its footer), for checks.
pub fn hgrm_total_count(text: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.contains("Total count"))?;
    line.rsplit('=').next()?.trim().trim_end_matches(']').trim().parse().ok()
}

/// What a latency histogram of a stack run measures: an index on the realtime path (no string
/// compared per record), its name in the files (`hop.<topic>`, `stage.<process>`, `e2e`, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Metric {
    /// Measurement publish (its origin) → receipt of the ActuatorCmd answering it by the plant.
    E2e,
    /// [`Metric::E2e`] less the three stages' compute.
    E2eTransport,
    /// ActuatorCmd: mpc-inner → the plant.
    HopActuatorCmd,
    /// AttitudeSetpoint: mpc-outer → mpc-inner.
    HopAttitudeSetpoint,
    /// GroundTruth: the plant → the supervisor.
    HopGroundTruth,
    /// Measurement: the plant → the estimator.
    HopMeasurement,
    /// StateEstimate: the estimator → mpc-outer.
    HopStateEstimate,
    /// The plant's wake-up lateness against its boundary.
    PlantLateness,
    /// The estimator's compute.
    StageEstimator,
    /// mpc-inner's compute.
    StageMpcInner,
    /// mpc-outer's compute (its solves).
    StageMpcOuter,
}

impl Metric {
    /// Every metric, in name order.
    pub const ALL: [Metric; 11] = [
        Metric::E2e,
        Metric::E2eTransport,
        Metric::HopActuatorCmd,
        Metric::HopAttitudeSetpoint,
        Metric::HopGroundTruth,
        Metric::HopMeasurement,
        Metric::HopStateEstimate,
        Metric::PlantLateness,
        Metric::StageEstimator,
        Metric::StageMpcInner,
        Metric::StageMpcOuter,
    ];

    /// Its name in the files (`latency/<name>.hgrm`).
    pub fn name(self) -> &'static str {
        match self {
            Metric::E2e => "e2e",
            Metric::E2eTransport => "e2e.transport",
            Metric::HopActuatorCmd => "hop.actuator_cmd",
            Metric::HopAttitudeSetpoint => "hop.attitude_setpoint",
            Metric::HopGroundTruth => "hop.ground_truth",
            Metric::HopMeasurement => "hop.measurement",
            Metric::HopStateEstimate => "hop.state_estimate",
            Metric::PlantLateness => "plant.lateness",
            Metric::StageEstimator => "stage.estimator",
            Metric::StageMpcInner => "stage.mpc-inner",
            Metric::StageMpcOuter => "stage.mpc-outer",
        }
    }
}

/// Every latency histogram of a run, one per [`Metric`], all built up front, so that recording
/// allocates nothing (a histogram is ~250 kB: built mid-flight, its pages fault in on the
/// realtime path). The empty ones are left out of the files.
pub struct Latencies {
    hist: Vec<Histogram<u64>>,
}

impl Default for Latencies {
    fn default() -> Self {
        Self { hist: Metric::ALL.iter().map(|_| histogram_ns()).collect() }
    }
}

impl Latencies {
    /// Records `ns` under `m` (clamped to [1 ns, 60 s]).
    pub fn record(&mut self, m: Metric, ns: u64) {
        let _ = self.hist[m as usize].record(ns.clamp(1, 60_000_000_000));
    }

    /// Replaces `m`'s histogram (one recorded elsewhere).
    pub fn set(&mut self, m: Metric, h: Histogram<u64>) {
        self.hist[m as usize] = h;
    }

    /// Percentiles of `m` (of an empty histogram when nothing was recorded).
    pub fn percentiles(&self, m: Metric) -> Percentiles {
        Percentiles::of(&self.hist[m as usize])
    }

    /// The histograms that recorded something, by name.
    pub fn named(&self) -> BTreeMap<&'static str, &Histogram<u64>> {
        Metric::ALL.iter().map(|m| (m.name(), &self.hist[*m as usize])).filter(|(_, h)| !h.is_empty()).collect()
    }

    /// Writes `latency/<name>.hgrm` for every histogram.
    pub fn write_hgrm(&self, dir: &Path) -> Result<()> {
        let ldir = dir.join("latency");
        std::fs::create_dir_all(&ldir).with_context(|| format!("creating {}", ldir.display()))?;
        for (name, h) in self.named() {
            let p = ldir.join(format!("{name}.hgrm"));
            std::fs::write(&p, hgrm(h)).with_context(|| format!("writing {}", p.display()))?;
        }
        Ok(())
    }

    /// Draws `latency/hops.png` and `latency/e2e_and_stages.png` (through the binary's figure hook).
    pub fn figures(&self, dir: &Path) -> Result<()> {
        let ldir = dir.join("latency");
        let named = self.named();
        // Figures: the hops, and end to end with the stages.
        let pick = |f: &dyn Fn(&str) -> bool| -> Vec<(String, &Histogram<u64>)> {
            named.iter().filter(|(n, _)| f(n)).map(|(n, h)| ((*n).to_owned(), *h)).collect()
        };
        crate::figures::latency(&ldir.join("hops.png"), "hops", &pick(&|n| n.starts_with("hop.")))?;
        crate::figures::latency(
            &ldir.join("e2e_and_stages.png"),
            "end to end and stage compute",
            &pick(&|n| !n.starts_with("hop.")),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_hgrm_file_carries_every_count_and_the_percentiles() {
        let mut h = histogram_ns();
        for v in 1..=10_000u64 {
            h.record(v * 100).unwrap();
        }
        let text = hgrm(&h);
        assert_eq!(hgrm_total_count(&text), Some(10_000));
        // The last data line has the whole count at percentile 1.
        let last = text.lines().rev().find(|l| !l.starts_with('#') && !l.trim().is_empty()).unwrap();
        let cols: Vec<&str> = last.split_whitespace().collect();
        assert_eq!(cols[2], "10000");
        assert!((cols[0].parse::<f64>().unwrap() - 1000.0).abs() < 1.0, "max 1000 µs: {last}");
    }
}
