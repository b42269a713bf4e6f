//! # mpc-inner: the attitude loop
//!
//! States (e, δω) of the operating point; inputs the vane deflections (δ_a, δ_e, δ_r) about the trim.
//! Tracks e = the position loop's attitude command. Its affine term per step is the torque
//! disturbance d̂_M and the known coupling of the velocity (ram moment) and of the throttle command.
//!
//! `stage`: the gain-scheduled stage `sim` and the stack run; `process`: the mpc-inner process
//! (the stage in `node`'s stage loop). Used by `runfile` (the design), `flight` and the dispatcher.
#![warn(missing_docs)]

pub mod process;
pub mod stage;

use control::mpc::MpcSettings;
use control::tracker::{ControllerKind, LoopWeights, Tracker, TrackerDesign, TrackerError, TrackerOutput};
use dfuav::Vehicle;
use dfuav::loops::LoopModels;
use dfuav::trim::Trim;
use nalgebra::{DMatrix, DVector, Vector3};
use serde::{Deserialize, Serialize};

/// Tuning of the attitude loop `[A]` (from the prototype's starting tuning: docs/control.md, "Starting tuning").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InnerConfig {
    /// [s] sample time.
    pub ts_s: f64,
    /// MPC horizon (steps).
    pub horizon: usize,
    /// MPC move blocking: each decision held for this many steps (1 = none).
    pub move_block: usize,
    /// State weights (e 3, δω 3).
    pub q: [f64; 6],
    /// Input weights (δ_a, δ_e, δ_r).
    pub r: [f64; 3],
    /// Input-increment weights.
    pub r_delta: [f64; 3],
    /// LQTI integral weights on the attitude error.
    pub q_int: [f64; 3],
    /// The MPC with integral action: the LQTI's integrator, weighed by `q_int`, in its prediction
    /// model (`control::tracker::Integral`); off, its only offset-free mechanism is the
    /// estimator's disturbance.
    pub mpc_integral: bool,
}

impl Default for InnerConfig {
    fn default() -> Self {
        Self {
            ts_s: 0.01,
            // The starting tuning has N = 20 (docs/control.md, "Starting tuning"); N = 10 (0.1 s with
            // the LQR terminal cost) tracks as well in closed loop at a quarter of the QP time
            // (`cargo bench -p supervisor --bench solver`).
            horizon: 10,
            move_block: 1,
            q: [100.0, 100.0, 50.0, 1.0, 1.0, 0.5],
            r: [5.0, 5.0, 5.0],
            r_delta: [5.0, 5.0, 5.0],
            q_int: [50.0, 50.0, 20.0],
            mpc_integral: false,
        }
    }
}

/// The attitude loop of one operating point.
pub struct InnerLoop {
    tracker: Tracker,
    bd: DMatrix<f64>,
    bc: DMatrix<f64>,
    u_min: DVector<f64>,
    u_max: DVector<f64>,
    u_prev: DVector<f64>,
    lim: f64,
    trim_vanes: Vector3<f64>,
    x0: DVector<f64>,
    w: DVector<f64>,
    r: DVector<f64>,
    target: Vector3<f64>,
    d_m: DVector<f64>,
    c: DVector<f64>,
}

impl InnerLoop {
    /// Designs the loop for `kind` at `trim` from its loop models.
    pub fn new(
        kind: ControllerKind,
        v: &Vehicle,
        trim: &Trim,
        models: &LoopModels,
        cfg: &InnerConfig,
        settings: &MpcSettings,
    ) -> Result<Self, TrackerError> {
        let m = &models.inner;
        let step = v.vane_rate_limit_rad_s * cfg.ts_s;
        let w = LoopWeights { q: &cfg.q, r: &cfg.r, r_delta: &cfg.r_delta, q_int: &cfg.q_int };
        let du_max = DVector::from_element(3, step);
        let mut design = TrackerDesign::tracking_leading_states(
            &m.A,
            &m.B,
            w,
            cfg.horizon,
            cfg.move_block,
            du_max,
            cfg.ts_s,
            settings,
        );
        design.mpc_integral = cfg.mpc_integral;
        let lim = v.vane_limit_rad;
        let t = trim.inputs;
        let trim_vanes = Vector3::new(t.aileron_rad, t.elevator_rad, t.rudder_rad);
        Ok(Self {
            tracker: Tracker::new(kind, &design)?,
            bd: m.Bd.clone(),
            bc: m.Bc.clone(),
            u_min: DVector::from_fn(3, |i, _| -lim - trim_vanes[i]),
            u_max: DVector::from_fn(3, |i, _| lim - trim_vanes[i]),
            u_prev: DVector::zeros(3),
            lim,
            trim_vanes,
            x0: DVector::zeros(6),
            w: DVector::zeros(6),
            r: DVector::zeros(3),
            target: Vector3::zeros(),
            d_m: DVector::zeros(3),
            c: DVector::zeros(4),
        })
    }

    /// The law of this loop and its counters.
    pub fn tracker(&self) -> &Tracker {
        &self.tracker
    }

    /// The integrator's term and state (the LQTI's K_q q and q, the MPC's q with integral action),
    /// to hand over at a switch; `None` for an MPC without integrator.
    pub fn integral(&mut self) -> Option<(&DVector<f64>, &DVector<f64>)> {
        self.tracker.integral()
    }

    /// Takes over the integral of the loop this one replaces (bumpless; see
    /// [`Tracker::take_over_integral`]).
    pub fn take_over_integral(&mut self, term: &DVector<f64>, q_prev: &DVector<f64>) {
        self.tracker.take_over_integral(term, q_prev);
    }

    /// Moves the operating point's vanes to `trim`: the bounds follow, the previous command keeps
    /// its absolute value.
    pub fn set_trim(&mut self, trim: &Trim) {
        let t = trim.inputs;
        let new = Vector3::new(t.aileron_rad, t.elevator_rad, t.rudder_rad);
        for i in 0..3 {
            self.u_prev[i] += self.trim_vanes[i] - new[i];
            self.u_min[i] = -self.lim - new[i];
            self.u_max[i] = self.lim - new[i];
        }
        self.trim_vanes = new;
    }

    /// The previous command (deviations), for bumpless transfer between operating points.
    pub fn u_prev(&self) -> &DVector<f64> {
        &self.u_prev
    }

    /// Takes over the previous command and target of the loop it replaces (same trim), and forgets the plan.
    pub fn take_over(&mut self, u_prev: &DVector<f64>, target: &Vector3<f64>) {
        self.u_prev.copy_from(u_prev);
        self.target = *target;
        self.tracker.reset();
    }

    /// The last target vanes ū (deviation), which the position loop takes as a coupling input.
    pub fn target_vanes_dev(&self) -> Vector3<f64> {
        self.target
    }

    /// One tick: vane deviations from the estimate and the attitude setpoint's command.
    pub fn step(
        &mut self,
        x_hat: &[f64; 12],
        d_hat: &[f64; 6],
        throttle_dev: f64,
        att_err_cmd_rad: &Vector3<f64>,
    ) -> Result<(Vector3<f64>, TrackerOutput), TrackerError> {
        self.x0.copy_from_slice(&x_hat[6..12]);
        // Preallocated buffers: no heap allocation per cycle here.
        self.d_m.copy_from_slice(&d_hat[3..6]);
        self.w.gemv(1.0, &self.bd, &self.d_m, 0.0);
        self.c.copy_from_slice(&[x_hat[3], x_hat[4], x_hat[5], throttle_dev]);
        self.w.gemv(1.0, &self.bc, &self.c, 1.0);
        self.r.copy_from_slice(att_err_cmd_rad.as_slice());
        let out = self.tracker.step(&self.x0, &self.w, &self.r, &self.u_prev, &self.u_min, &self.u_max)?;
        let (u, u_target) = (self.tracker.u(), self.tracker.u_target());
        self.u_prev.copy_from(u);
        self.target = Vector3::new(u_target[0], u_target[1], u_target[2]);
        Ok((Vector3::new(u[0], u[1], u[2]), out))
    }
}
