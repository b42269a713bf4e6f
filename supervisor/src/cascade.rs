//! The controllers of one operating point, wired as the cascade of the paper:
//! estimator → position loop (every `outer_every` cycles) → attitude loop.
//! The same code runs in the in-process simulation and (later) in the processes.

use control::mpc::MpcSettings;
use control::observer::ObserverError;
use control::tracker::{ControllerKind, TrackerError, TrackerOutput};
use dfuav::linear::linearise;
use dfuav::loops::{LoopModels, Reference, deviation, known_rate};
use dfuav::trim::Trim;
use dfuav::{Inputs, Measurement, Vehicle};
use estimator::{Estimator, EstimatorConfig, StateEstimate};
use mpc_inner::{InnerConfig, InnerLoop};
use mpc_outer::{AttitudeSetpoint, OuterConfig, OuterLoop};
use nalgebra::{SVector, Vector3};

/// Tuning of the whole cascade.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CascadeConfig {
    /// Estimator noise model.
    pub estimator: EstimatorConfig,
    /// Position loop.
    pub outer: OuterConfig,
    /// Attitude loop.
    pub inner: InnerConfig,
}

/// Why the cascade could not be built.
#[derive(Debug, thiserror::Error)]
pub enum CascadeError {
    /// The observer design failed.
    #[error(transparent)]
    Observer(#[from] ObserverError),
    /// A loop design failed.
    #[error(transparent)]
    Loop(#[from] TrackerError),
    /// The sample times do not fit together.
    #[error("outer sample time {outer_s} s must be a whole multiple of the inner {inner_s} s")]
    Rates {
        /// Outer.
        outer_s: f64,
        /// Inner.
        inner_s: f64,
    },
}

/// Everything one cycle produced, for the log.
#[derive(Debug, Clone)]
pub struct CycleOutput {
    /// The command for the plant (absolute).
    pub cmd: Inputs,
    /// The estimate.
    pub estimate: StateEstimate,
    /// The attitude setpoint in force.
    pub setpoint: AttitudeSetpoint,
    /// The position loop's output, when it ran this cycle.
    pub outer: Option<TrackerOutput>,
    /// The attitude loop's output.
    pub inner: TrackerOutput,
}

/// The cascade at one operating point.
pub struct Cascade {
    trim: Trim,
    estimator: Estimator,
    outer: OuterLoop,
    inner: InnerLoop,
    outer_every: u64,
    cycle: u64,
    setpoint: AttitudeSetpoint,
    u_prev_dev: SVector<f64, 4>,
    k_prev: Vector3<f64>,
}

impl Cascade {
    /// Designs estimator and loops for `kind` at `trim` of the nominal vehicle `v`.
    pub fn new(
        kind: ControllerKind,
        v: &Vehicle,
        trim: &Trim,
        cfg: &CascadeConfig,
        settings: &MpcSettings,
        what: &str,
    ) -> Result<Self, CascadeError> {
        let ratio = cfg.outer.ts_s / cfg.inner.ts_s;
        if !(ratio >= 1.0 && (ratio - ratio.round()).abs() < 1e-9) {
            return Err(CascadeError::Rates { outer_s: cfg.outer.ts_s, inner_s: cfg.inner.ts_s });
        }
        let models = LoopModels::new(v, &linearise(v, trim), cfg.inner.ts_s, cfg.outer.ts_s);
        Ok(Self {
            trim: *trim,
            estimator: Estimator::new(v, &models, &cfg.estimator, what)?,
            outer: OuterLoop::new(kind, trim, &models, &cfg.outer, settings)?,
            inner: InnerLoop::new(kind, v, trim, &models, &cfg.inner, settings)?,
            outer_every: ratio.round() as u64,
            cycle: 0,
            setpoint: AttitudeSetpoint { throttle_dev: 0.0, att_err_cmd_rad: Vector3::zeros() },
            u_prev_dev: SVector::zeros(),
            k_prev: Vector3::zeros(),
        })
    }

    /// The operating point.
    pub fn trim(&self) -> &Trim {
        &self.trim
    }

    /// The position loop.
    pub fn outer(&self) -> &OuterLoop {
        &self.outer
    }

    /// The attitude loop.
    pub fn inner(&self) -> &InnerLoop {
        &self.inner
    }

    /// One control cycle: measurement and reference in, actuator command out.
    pub fn step(&mut self, meas: &Measurement, reference: &Reference) -> Result<CycleOutput, TrackerError> {
        let y = deviation(&meas.state, &self.trim, reference);
        let est = self.estimator.step(&y, &self.u_prev_dev, &self.k_prev);
        let known = known_rate(&self.trim, reference);
        let x: [f64; 12] = est.x.into();
        let d: [f64; 6] = est.d.into();
        let mut outer = None;
        if self.cycle % self.outer_every == 0 {
            let (sp, out) = self.outer.step(&x, &d, &known, &self.inner.target_vanes_dev())?;
            self.setpoint = sp;
            outer = Some(out);
        }
        let (vanes, inner) = self.inner.step(&x, &d, self.setpoint.throttle_dev, &self.setpoint.att_err_cmd_rad)?;
        let t = self.trim.inputs;
        let cmd = Inputs {
            throttle: t.throttle + self.setpoint.throttle_dev,
            aileron_rad: t.aileron_rad + vanes.x,
            elevator_rad: t.elevator_rad + vanes.y,
            rudder_rad: t.rudder_rad + vanes.z,
        };
        self.u_prev_dev = SVector::<f64, 4>::new(self.setpoint.throttle_dev, vanes.x, vanes.y, vanes.z);
        self.k_prev = known;
        self.cycle += 1;
        Ok(CycleOutput { cmd, estimate: est, setpoint: self.setpoint, outer, inner })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dfuav::trim::{FlightMode, trim_mode};
    use dfuav::wind::WindParams;
    use plant::{Plant, PlantConfig};

    fn hover_hold(kind: ControllerKind, wind: WindParams, force: Option<(Vector3<f64>, Vector3<f64>)>) -> (f64, f64) {
        let v = Vehicle::nominal();
        let trim = trim_mode(&v, FlightMode::Hover).unwrap();
        let mut c = Cascade::new(kind, &v, &trim, &CascadeConfig::default(), &MpcSettings::default(), "hover").unwrap();
        let mut s0 = trim.state;
        s0.pos_ned_m = Vector3::new(0.0, 0.0, -40.0);
        let cfg = PlantConfig { wind, seed: 3, ..Default::default() };
        let mut p = Plant::new(&cfg, s0, trim.inputs).unwrap();
        let r = Reference { pos_ned_m: s0.pos_ned_m, vel_ned_m_s: Vector3::zeros(), heading_rad: 0.0 };
        let _ = force;
        let (mut pos_err, mut att_err) = (0.0, 0.0);
        for k in 0..3000 {
            let m = p.measure();
            let out = c.step(&m, &r).unwrap();
            p.step(&out.cmd);
            if k >= 2500 {
                let b = &p.state().body;
                pos_err = f64::max(pos_err, (b.pos_ned_m - r.pos_ned_m).norm());
                att_err = f64::max(att_err, b.att_ned_from_body.angle());
            }
        }
        (pos_err, att_err)
    }

    #[test]
    fn hover_holds_in_a_steady_wind_with_both_controllers() {
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let wind = WindParams { mean_ned_m_s: [2.0, 1.0, 0.0], ..Default::default() };
            let (pos, att) = hover_hold(kind, wind, None);
            println!("{kind:?}: max position error {pos:.4} m, attitude {att:.4} rad over the last 5 s");
            assert!(pos < 0.1, "{kind:?}: position error {pos}");
        }
    }
}
