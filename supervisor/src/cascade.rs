//! The controllers of one operating point, wired as the cascade of the paper:
//! estimator → position loop (every `outer_every` cycles) → attitude loop.
//! The same code runs in the in-process simulation and (later) in the processes.

use control::mpc::MpcSettings;
use control::observer::ObserverError;
use control::tracker::{ControllerKind, TrackerError, TrackerOutput};
use dfuav::DelayLine;
use dfuav::linear::linearise;
use dfuav::loops::{LoopModels, Reference, deviation, known_rate};
use dfuav::trim::Trim;
use dfuav::{Inputs, Measurement, Vehicle};
use estimator::{Estimator, EstimatorConfig, StateEstimate};
use mpc_inner::{InnerConfig, InnerLoop};
use mpc_outer::{AttitudeSetpoint, OuterConfig, OuterLoop};
use nalgebra::{SMatrix, SVector, Vector3};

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
    /// QP solver settings of both MPCs.
    pub solver: MpcSettings,
    /// Input delay h_s the controllers know of, in cycles: the estimator predicts with the input
    /// actually applied, and the loops act on the state predicted over the commands in flight.
    /// Set by the run from its disturbance set (not a tuning key).
    #[serde(skip)]
    pub input_delay_cycles: usize,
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

/// A monotonic clock the cascade reads only to time its stages (never for its results).
pub trait Clock {
    /// Nanoseconds since an arbitrary origin.
    fn now_ns(&self) -> u64;
}

/// `CLOCK_MONOTONIC` through `std::time::Instant`.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock(std::time::Instant);

impl Default for MonotonicClock {
    fn default() -> Self {
        Self(std::time::Instant::now())
    }
}

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        self.0.elapsed().as_nanos() as u64
    }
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
    /// [ns] compute time of the position loop (0 when it did not run).
    pub outer_ns: u64,
    /// [ns] compute time of the attitude loop.
    pub inner_ns: u64,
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
    known_seq: Vec<Vector3<f64>>,
    outer_ts_s: f64,
    in_flight: DelayLine<SVector<f64, 4>>,
    model_a: SMatrix<f64, 12, 12>,
    model_b: SMatrix<f64, 12, 4>,
    model_bd: SMatrix<f64, 12, 6>,
    model_bk: SMatrix<f64, 12, 3>,
}

impl Cascade {
    /// Designs estimator and loops for `kind` at `trim` of the nominal vehicle `v`.
    pub fn new(
        kind: ControllerKind,
        v: &Vehicle,
        trim: &Trim,
        cfg: &CascadeConfig,
        what: &str,
    ) -> Result<Self, CascadeError> {
        let settings = &cfg.solver;
        let ratio = cfg.outer.ts_s / cfg.inner.ts_s;
        if !(ratio >= 1.0 && (ratio - ratio.round()).abs() < 1e-9) {
            return Err(CascadeError::Rates { outer_s: cfg.outer.ts_s, inner_s: cfg.inner.ts_s });
        }
        let models = LoopModels::new(v, &linearise(v, trim), cfg.inner.ts_s, cfg.outer.ts_s);
        let e = &models.estimator;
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
            known_seq: Vec::with_capacity(cfg.outer.horizon + 1),
            outer_ts_s: cfg.outer.ts_s,
            in_flight: DelayLine::new(cfg.input_delay_cycles, SVector::zeros()),
            model_a: SMatrix::from_column_slice(e.A.as_slice()),
            model_b: SMatrix::from_column_slice(e.B.as_slice()),
            model_bd: SMatrix::from_column_slice(e.Bd.as_slice()),
            model_bk: SMatrix::from_column_slice(e.Bk.as_slice()),
        })
    }

    /// The operating point.
    pub fn trim(&self) -> &Trim {
        &self.trim
    }

    /// Moves the trim (x*, u*) the deviations are taken from, keeping every absolute quantity:
    /// the estimate, the commands in flight and the loops' previous commands are re-expressed.
    pub fn move_trim(&mut self, new: &Trim) {
        let old = self.trim;
        let mut dx = SVector::<f64, 12>::zeros();
        let dv = old.state.vel_body_m_s - new.state.vel_body_m_s;
        dx.fixed_rows_mut::<3>(3).copy_from(&dv);
        let de = (new.state.att_ned_from_body.inverse() * old.state.att_ned_from_body).scaled_axis();
        dx.fixed_rows_mut::<3>(6).copy_from(&de);
        self.estimator.shift(&dx);
        let du = old.inputs.to_vector() - new.inputs.to_vector();
        self.u_prev_dev += du;
        self.in_flight.map_in_place(|u| *u += du);
        self.setpoint.throttle_dev += du[0];
        self.outer.set_trim(new);
        self.inner.set_trim(new);
        self.trim = *new;
    }

    /// Takes over from `prev` (another operating point's cascade at the same trim): estimate,
    /// commands in flight, previous commands and phase, so that the switch is bumpless.
    pub fn take_over(&mut self, prev: &Cascade, last: &StateEstimate) {
        if prev.trim != self.trim {
            self.move_trim(&prev.trim);
        }
        self.estimator.reset(&last.x, &last.d);
        self.u_prev_dev = prev.u_prev_dev;
        self.k_prev = prev.k_prev;
        self.in_flight = prev.in_flight.clone();
        self.setpoint = prev.setpoint;
        self.cycle = prev.cycle;
        self.outer.take_over(prev.outer.u_prev());
        self.inner.take_over(prev.inner.u_prev(), &prev.inner.target_vanes_dev());
    }

    /// Spectral radius of the observer's error dynamics.
    pub fn estimator_spectral_radius(&self) -> f64 {
        self.estimator.error_spectral_radius()
    }

    /// The position loop.
    pub fn outer(&self) -> &OuterLoop {
        &self.outer
    }

    /// The attitude loop.
    pub fn inner(&self) -> &InnerLoop {
        &self.inner
    }

    /// The position loop's sample time [s]: the spacing of the reference preview.
    pub fn outer_ts_s(&self) -> f64 {
        self.outer_ts_s
    }

    /// How many preview references the position loop uses.
    pub fn preview_len(&self) -> usize {
        self.outer.horizon()
    }

    /// One control cycle: measurement and reference in, actuator command out. `preview[j]` is the
    /// reference at t + j · [`Cascade::outer_ts_s`] (j = 0 is now; may be empty = the current one held).
    pub fn step(
        &mut self,
        meas: &Measurement,
        reference: &Reference,
        trim: &Trim,
        preview: &[Reference],
        clock: &dyn Clock,
    ) -> Result<CycleOutput, TrackerError> {
        if trim != &self.trim {
            self.move_trim(trim);
        }
        let y = deviation(&meas.state, &self.trim, reference);
        // The input applied over the last cycle is the command issued h_s cycles before it.
        let applied = self.in_flight.push(self.u_prev_dev);
        let est = self.estimator.step(&y, &applied, &self.k_prev);
        let known = known_rate(&self.trim, reference);
        // Predict over the commands still in flight (oldest first): the loops act at k + h_s.
        let mut x_pred = est.x;
        for u in self.in_flight.iter() {
            x_pred = self.model_a * x_pred + self.model_b * u + self.model_bd * est.d + self.model_bk * known;
        }
        let x: [f64; 12] = x_pred.into();
        let d: [f64; 6] = est.d.into();
        let mut outer = None;
        let mut outer_ns = 0;
        if self.cycle % self.outer_every == 0 {
            let t0 = clock.now_ns();
            self.known_seq.clear();
            self.known_seq.push(known);
            let path_from_ned = reference.ned_from_path().inverse();
            // The trim of a previewed reference flies at its scheduling speed along the path.
            self.known_seq.extend(
                preview.iter().skip(1).map(|r| Vector3::new(r.speed_m_s, 0.0, 0.0) - (path_from_ned * r.vel_ned_m_s)),
            );
            let (sp, out) = self.outer.step(&x, &d, &self.known_seq, &self.inner.target_vanes_dev())?;
            outer_ns = clock.now_ns().saturating_sub(t0);
            self.setpoint = sp;
            outer = Some(out);
        }
        let t0 = clock.now_ns();
        let (vanes, inner) = self.inner.step(&x, &d, self.setpoint.throttle_dev, &self.setpoint.att_err_cmd_rad)?;
        let inner_ns = clock.now_ns().saturating_sub(t0);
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
        Ok(CycleOutput { cmd, estimate: est, setpoint: self.setpoint, outer, inner, outer_ns, inner_ns })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dfuav::trim::{FlightMode, trim_mode};
    use dfuav::wind::WindParams;
    use plant::{Plant, PlantConfig};

    struct Hold {
        pos_err_m: f64,
        att_track_err_rad: f64,
    }

    /// Hovers at 40 m for `cycles`; returns the worst errors over the last second.
    fn hover_hold(kind: ControllerKind, cfg: PlantConfig, cycles: usize) -> Hold {
        let v = Vehicle::nominal();
        let trim = trim_mode(&v, FlightMode::Hover).unwrap();
        let mut c = Cascade::new(kind, &v, &trim, &CascadeConfig::default(), "hover").unwrap();
        let mut s0 = trim.state;
        s0.pos_ned_m = Vector3::new(0.0, 0.0, -40.0);
        let mut p = Plant::new(&cfg, s0, trim.inputs).unwrap();
        let r = Reference { pos_ned_m: s0.pos_ned_m, ..Reference::default() };
        let mut h = Hold { pos_err_m: 0.0, att_track_err_rad: 0.0 };
        for k in 0..cycles {
            let m = p.measure();
            let out = c.step(&m, &r, &trim, &[], &MonotonicClock::default()).unwrap();
            p.step(&out.cmd);
            if k + 100 >= cycles {
                let b = &p.state().body;
                h.pos_err_m = h.pos_err_m.max((b.pos_ned_m - r.pos_ned_m).norm());
                // Attitude error against the attitude the position loop commands.
                let want = dfuav::loops::attitude_of(&trim, &r, &out.setpoint.att_err_cmd_rad);
                h.att_track_err_rad = h.att_track_err_rad.max(want.angle_to(&b.att_ned_from_body));
            }
        }
        h
    }

    #[test]
    fn every_mode_has_a_detectable_observer_and_stable_loops_with_both_laws() {
        let v = Vehicle::nominal();
        for mode in FlightMode::ALL {
            let trim = trim_mode(&v, mode).unwrap();
            for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
                // Cascade::new refuses a mode whose augmented model fails the rank test.
                let c = Cascade::new(kind, &v, &trim, &CascadeConfig::default(), mode.name()).unwrap();
                let rho_e = c.estimator_spectral_radius();
                let rho_o = c.outer().tracker().closed_loop_spectral_radius;
                let rho_i = c.inner().tracker().closed_loop_spectral_radius;
                println!("{mode:?} {kind:?}: observer {rho_e:.5}, outer loop {rho_o:.5}, inner loop {rho_i:.5}");
                assert!(rho_e < 1.0 && rho_o < 1.0 && rho_i < 1.0, "{mode:?} {kind:?}: {rho_e} {rho_o} {rho_i}");
            }
        }
    }

    #[test]
    fn hover_holds_in_a_steady_wind_with_both_controllers() {
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let cfg = PlantConfig {
                wind: WindParams { mean_ned_m_s: [2.0, 1.0, 0.0], ..Default::default() },
                seed: 3,
                ..Default::default()
            };
            let h = hover_hold(kind, cfg, 3000);
            println!("{kind:?}: max position error {:.4} m over the last second, with sensor noise", h.pos_err_m);
            assert!(h.pos_err_m < 0.1, "{kind:?}: position error {}", h.pos_err_m);
        }
    }

    #[test]
    fn a_constant_unknown_force_and_torque_leave_no_steady_offset() {
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let cfg = PlantConfig {
                noise: plant::SensorNoise { pos_m: 0.0, vel_m_s: 0.0, att_deg: 0.0, rate_deg_s: 0.0 },
                external_force_body_n: [3.0, -2.0, 4.0],
                external_moment_body_n_m: [0.2, -0.15, 0.05],
                ..Default::default()
            };
            let h = hover_hold(kind, cfg, 6000);
            println!(
                "{kind:?}: steady position error {:.2e} m, attitude tracking error {:.2e} rad",
                h.pos_err_m, h.att_track_err_rad
            );
            assert!(h.pos_err_m < 1e-3, "{kind:?}: position error {} m", h.pos_err_m);
            assert!(h.att_track_err_rad < 1e-4, "{kind:?}: attitude error {} rad", h.att_track_err_rad);
        }
    }
}
