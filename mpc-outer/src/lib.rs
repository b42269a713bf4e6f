//! # mpc-outer: the position loop
//!
//! States (δξ, δV) of the operating point; inputs (δ_t, e_x, e_y): a throttle change and the tilt of
//! the attitude about the trim's body x and y axes. Tracks δξ = 0 (the position on its reference).
//! Its affine term per step is the force disturbance d̂_F, the known reference-velocity term and the
//! coupling of the inner loop's target vanes (their side force) and the heading error. The MPC also
//! keeps the attitude loop's steady vane need within its authority along the horizon
//! ([`OuterConfig::vane_authority`]; soft output bounds of its QP).
//!
//! `stage`: the gain-scheduled stage `sim` and the stack run; `process`: the mpc-outer process
//! (the stage in `node`'s stage loop). Used by `runfile` (the design), `flight` and the dispatcher.
#![warn(missing_docs)]

pub mod process;
pub mod stage;

use control::mpc::{MpcSettings, OutputBounds};
use control::target::TargetCalculator;
use control::tracker::{ControllerKind, LoopWeights, Tracker, TrackerDesign, TrackerError, TrackerOutput};
use dfuav::loops::DiscreteLoop;
use dfuav::trim::Trim;
use nalgebra::{DMatrix, DVector, Vector3};
use serde::{Deserialize, Serialize};

/// Tuning and limits of the position loop `[A]` (from the prototype's starting tuning: docs/control.md,
/// "Starting tuning").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OuterConfig {
    /// [s] sample time.
    pub ts_s: f64,
    /// MPC horizon (steps).
    pub horizon: usize,
    /// MPC move blocking: each decision held for this many steps (1 = none).
    pub move_block: usize,
    /// State weights (δξ 3, δV 3).
    pub q: [f64; 6],
    /// Input weights (δ_t, e_x, e_y).
    pub r: [f64; 3],
    /// Input-increment weights.
    pub r_delta: [f64; 3],
    /// LQTI integral weights on the position error.
    pub q_int: [f64; 3],
    /// The MPC with integral action: the LQTI's integrator, weighed by `q_int`, in its prediction
    /// model (`control::tracker::Integral`); off, its only offset-free mechanism is the
    /// estimator's disturbance.
    pub mpc_integral: bool,
    /// [deg] largest tilt command about the trim attitude.
    pub tilt_max_deg: f64,
    /// [deg/s] largest tilt-command rate.
    pub tilt_rate_max_deg_s: f64,
    /// [-] throttle floor in flight (vane authority needs slipstream); never above half the trim throttle.
    pub throttle_min: f64,
    /// [-] throttle ceiling.
    pub throttle_max: f64,
    /// [1/s] throttle-command rate limit.
    pub throttle_rate_max_per_s: f64,
    /// Model the attitude loop's response (a first-order lag per tilt axis, from its closed loop
    /// at each operating point) instead of taking the tilt command as the tilt.
    pub inner_lag: bool,
    /// [-] weight of the tilt states (e_x, e_y) when `inner_lag` is on (the tilt is also weighed
    /// through its command in `r`).
    pub q_tilt: f64,
    /// [-] the MPC's vane authority: over its horizon it keeps the attitude loop's steady vane
    /// need (that loop's target vanes, affine in this loop's velocity, throttle and tilt and in
    /// d̂_M) within this fraction of the vane limit, as soft bounds (one slack, weighed
    /// [`VANE_BOUND_PENALTY`]); 0 = none. What only a constrained law can do: the LQTI has no
    /// such rows and flies the same loop without them.
    pub vane_authority: f64,
    /// With the vane authority: add the vane need of the attitude loop's rotation to its steady
    /// need, the peak vane deviation of that loop (unconstrained) following a ramp of the tilt
    /// command, per unit rate, times the plan's mean tilt rate between bounded steps. Off: the
    /// steady need alone.
    pub vane_rotation: bool,
    /// [s] with the vane authority: the time constant of a low-pass filter on the attitude loop's
    /// vane command beyond its steady target (its integral action and persistent feedback: what
    /// the model's steady need misses on this vehicle in this air), whose output is added to the
    /// bounded need; 0 = none. The default is of the order of the attitude loop's lag, so the
    /// transient of each rotation (counted by `vane_rotation`) is mostly filtered out.
    pub vane_bias_tau_s: f64,
}

/// [rad⁻²] weight of the square of the vane bounds' slack in the position loop's cost: a vane
/// need 1° beyond its bound costs as much as 3 m of position error held over the 0.3 s horizon
/// (q = 2 m⁻²), so the loop breaks it only when it cannot be kept.
pub const VANE_BOUND_PENALTY: f64 = 1e6;

/// [s] default time constant of the vane need's measured bias ([`OuterConfig::vane_bias_tau_s`]):
/// the attitude loop's lag, 0.22-0.25 s over the operating points with the default weights.
pub const VANE_BIAS_TAU_S: f64 = 0.25;

/// The vane authority bounds every this many steps of the horizon (and its last step): the
/// steady vane need varies slowly along it, and the bounds of neighbouring steps are
/// near-dependent rows that slow the QP.
pub const VANE_BOUND_STRIDE: usize = 3;

impl Default for OuterConfig {
    fn default() -> Self {
        Self {
            ts_s: 0.02,
            horizon: 25,
            // Decisions held 2 steps: the 0.5 s preview and terminal cost stay, the QP halves
            // (outer p99 0.44 -> 0.19 of clarabel's default at equal tracking; solver benchmark).
            move_block: 2,
            q: [1.0, 1.0, 2.0, 0.5, 0.5, 0.5],
            r: [20.0, 400.0, 400.0],
            r_delta: [50.0, 50.0, 50.0],
            q_int: [0.2, 0.2, 0.4],
            mpc_integral: false,
            tilt_max_deg: 45.0,
            tilt_rate_max_deg_s: 90.0,
            throttle_min: 0.3,
            throttle_max: 1.0,
            throttle_rate_max_per_s: 2.0,
            // Measured (docs/control.md): with the default weights the lag model costs the LQTI
            // ltoh and the autonomous mission in wind; an option until a tuning earns it.
            inner_lag: false,
            q_tilt: 0.0,
            // What the feedforward may use of the vanes: the loop plans within the same margin.
            vane_authority: dfuav::feedforward::FEEDFORWARD_VANE_MARGIN,
            vane_rotation: true,
            vane_bias_tau_s: VANE_BIAS_TAU_S,
        }
    }
}

/// What the position loop asks of the attitude loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSetpoint {
    /// [-] throttle deviation from the trim.
    pub throttle_dev: f64,
    /// [rad] attitude error command about the trim attitude (x, y from this loop; z = 0: heading
    /// is in the reference).
    pub att_err_cmd_rad: Vector3<f64>,
}

/// The position loop of one operating point.
pub struct OuterLoop {
    tracker: Tracker,
    bd: DMatrix<f64>,
    bk: DMatrix<f64>,
    bc: DMatrix<f64>,
    u_min: DVector<f64>,
    u_max: DVector<f64>,
    u_prev: DVector<f64>,
    throttle_min: f64,
    throttle_max: f64,
    trim_throttle: f64,
    enforced_floor: f64,
    landing: bool,
    n: usize,
    x0: DVector<f64>,
    w: DVector<f64>,
    w_seq: DVector<f64>,
    r: DVector<f64>,
    d_f: DVector<f64>,
    c: DVector<f64>,
    k3: DVector<f64>,
    vanes: Option<VaneMap>,
}

/// The attitude loop's steady vane need as this loop sees it: ū = C x + D u + G d̂_M (deviations
/// from the trim vanes), and the bound on the absolute vanes.
struct VaneMap {
    steps: Vec<usize>,
    g_d: DMatrix<f64>,
    limit_rad: f64,
    d_m: DVector<f64>,
    offset: DVector<f64>,
    bias: Vector3<f64>,
}

impl VaneMap {
    /// The attitude loop's target map at one operating point: its target calculator (tracking
    /// the attitude, as `mpc-inner` builds it) probed with each coupling, disturbance and
    /// reference input. Returns the map and the output bounds' (C, D) on this loop's `n` states;
    /// with `rotation` (vanes × tilt axes, [rad per rad/s]: the rotation's vane need per unit
    /// tilt rate) also D_Δ, that need per tilt change of one step of `ts_s`.
    fn of_attitude_loop(
        inner: &DiscreteLoop,
        n: usize,
        horizon: usize,
        limit_rad: f64,
        rotation: Option<(&DMatrix<f64>, f64)>,
    ) -> Result<(Self, OutputBounds), TrackerError> {
        let mut h = DMatrix::<f64>::zeros(3, inner.A.nrows());
        h.view_mut((0, 0), (3, 3)).fill_with_identity();
        let mut tc = TargetCalculator::new(&inner.A, &inner.B, &h)?;
        let ni = inner.A.nrows();
        let mut target = |w: &DVector<f64>, r: &[f64; 3]| DVector::from_column_slice(tc.targets(w.as_slice(), r).1);
        let column = |b: &DMatrix<f64>, j: usize| b.column(j).into_owned();
        let mut c = DMatrix::<f64>::zeros(3, n);
        let mut d = DMatrix::<f64>::zeros(3, 3);
        let mut g_d = DMatrix::<f64>::zeros(3, 3);
        // Coupling (δV x, y, z, δ_t) into the velocity states 3..6 and the throttle input.
        for j in 0..3 {
            c.set_column(3 + j, &target(&column(&inner.Bc, j), &[0.0; 3]));
            g_d.set_column(j, &target(&column(&inner.Bd, j), &[0.0; 3]));
        }
        d.set_column(0, &target(&column(&inner.Bc, 3), &[0.0; 3]));
        // The tilt command is the attitude loop's reference (e_x, e_y; e_z = 0).
        for j in 0..2 {
            let mut r = [0.0; 3];
            r[j] = 1.0;
            d.set_column(1 + j, &target(&DVector::zeros(ni), &r));
        }
        // Every VANE_BOUND_STRIDE-th step and the last.
        let mut steps: Vec<usize> = (0..horizon).step_by(VANE_BOUND_STRIDE).collect();
        if steps.last() != Some(&(horizon - 1)) {
            steps.push(horizon - 1);
        }
        let mut d_delta = DMatrix::<f64>::zeros(3, 3);
        if let Some((need, ts_s)) = rotation {
            d_delta.view_mut((0, 1), (3, 2)).copy_from(&(need / ts_s));
        }
        let map = Self {
            steps: steps.clone(),
            g_d,
            limit_rad,
            d_m: DVector::zeros(3),
            offset: DVector::zeros(3),
            bias: Vector3::zeros(),
        };
        Ok((map, OutputBounds { C: c, D: d, D_delta: d_delta, penalty: VANE_BOUND_PENALTY, steps }))
    }
}

impl OuterLoop {
    /// Designs the loop for `kind` at `trim` from its loop models.
    pub fn new(
        kind: ControllerKind,
        trim: &Trim,
        m: &DiscreteLoop,
        cfg: &OuterConfig,
        settings: &MpcSettings,
    ) -> Result<Self, TrackerError> {
        Self::design(kind, trim, m, None, cfg, settings)
    }

    /// As [`OuterLoop::new`], with the MPC's vane authority (`cfg.vane_authority` > 0) taken from
    /// the attitude loop's model `inner` at the same operating point and the vane limit
    /// `vane_limit_rad`, and with `rotation` (3 × 2, [rad per rad/s]: the attitude loop's vane
    /// need per unit tilt rate, [`stage::AttitudeLoopDesign::ramp_vane_need`]) the need of its
    /// rotation too; the LQTI is the same loop as [`OuterLoop::new`]'s.
    #[allow(clippy::too_many_arguments)]
    pub fn with_vane_authority(
        kind: ControllerKind,
        trim: &Trim,
        m: &DiscreteLoop,
        inner: &DiscreteLoop,
        vane_limit_rad: f64,
        rotation: Option<&DMatrix<f64>>,
        cfg: &OuterConfig,
        settings: &MpcSettings,
    ) -> Result<Self, TrackerError> {
        Self::design(kind, trim, m, Some((inner, vane_limit_rad, rotation)), cfg, settings)
    }

    fn design(
        kind: ControllerKind,
        trim: &Trim,
        m: &DiscreteLoop,
        vanes: Option<(&DiscreteLoop, f64, Option<&DMatrix<f64>>)>,
        cfg: &OuterConfig,
        settings: &MpcSettings,
    ) -> Result<Self, TrackerError> {
        let n = m.A.nrows();
        let tilt_step = cfg.tilt_rate_max_deg_s.to_radians() * cfg.ts_s;
        // The tilt states of a model with the attitude loop's lag are weighed by q_tilt.
        let q: Vec<f64> = cfg.q.iter().copied().chain(std::iter::repeat_n(cfg.q_tilt, n - 6)).collect();
        let w = LoopWeights { q: &q, r: &cfg.r, r_delta: &cfg.r_delta, q_int: &cfg.q_int };
        let du_max = DVector::from_vec(vec![cfg.throttle_rate_max_per_s * cfg.ts_s, tilt_step, tilt_step]);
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
        let vanes = match vanes {
            Some((inner, limit, rotation)) if kind == ControllerKind::Mpc && cfg.vane_authority > 0.0 => {
                let rotation = rotation.filter(|_| cfg.vane_rotation).map(|r| (r, cfg.ts_s));
                let (map, bounds) =
                    VaneMap::of_attitude_loop(inner, n, cfg.horizon, limit * cfg.vane_authority, rotation)?;
                design.output_bounds = Some(bounds);
                Some(map)
            }
            _ => None,
        };
        let tilt = cfg.tilt_max_deg.to_radians();
        let mut me = Self {
            tracker: Tracker::new(kind, &design)?,
            bd: m.Bd.clone(),
            bk: m.Bk.clone(),
            bc: m.Bc.clone(),
            u_min: DVector::from_vec(vec![0.0, -tilt, -tilt]),
            u_max: DVector::from_vec(vec![0.0, tilt, tilt]),
            u_prev: DVector::zeros(3),
            throttle_min: cfg.throttle_min,
            throttle_max: cfg.throttle_max,
            trim_throttle: f64::NAN,
            enforced_floor: 0.0,
            landing: false,
            n,
            x0: DVector::zeros(n),
            w: DVector::zeros(n),
            w_seq: DVector::zeros(n * cfg.horizon.max(1)),
            r: DVector::zeros(3),
            d_f: DVector::zeros(3),
            c: DVector::zeros(4),
            k3: DVector::zeros(3),
            vanes,
        };
        me.set_trim(trim);
        Ok(me)
    }

    /// Moves the operating point's inputs to `trim` (the interpolated trim of the schedule): the
    /// throttle bounds follow it; the previous throttle command keeps its absolute value.
    pub fn set_trim(&mut self, trim: &Trim) {
        let thr = trim.inputs.throttle;
        if self.trim_throttle.is_finite() {
            self.u_prev[0] += self.trim_throttle - thr;
        }
        self.trim_throttle = thr;
        self.set_throttle_bounds();
    }

    /// The landing phase (or not): no throttle floor while landing, so that the loop may cut the
    /// thrust of a vehicle settling on its feet; the floor of `throttle_min` otherwise.
    pub fn set_landing(&mut self, landing: bool) {
        if landing != self.landing {
            self.landing = landing;
            self.set_throttle_bounds();
        }
    }

    fn set_throttle_bounds(&mut self) {
        let thr = self.trim_throttle;
        let floor = if self.landing { 0.0 } else { self.throttle_min.min(0.5 * thr) };
        self.u_min[0] = floor - thr;
        self.u_max[0] = self.throttle_max - thr;
    }

    /// [-] the absolute throttle floor the last solve enforced (it follows the scheduled trim).
    pub fn enforced_throttle_floor(&self) -> f64 {
        self.enforced_floor
    }

    /// The previous command (deviations), for bumpless transfer between operating points.
    pub fn u_prev(&self) -> &DVector<f64> {
        &self.u_prev
    }

    /// Takes over the previous command of the loop it replaces (same trim), and forgets the plan.
    pub fn take_over(&mut self, u_prev: &DVector<f64>) {
        self.u_prev.copy_from(u_prev);
        self.tracker.reset();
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

    /// The horizon: how many known terms `step` can use.
    pub fn horizon(&self) -> usize {
        self.tracker.horizon()
    }

    /// Whether the MPC keeps the attitude loop's steady vane need within its authority.
    pub fn has_vane_authority(&self) -> bool {
        self.vanes.is_some()
    }

    /// [rad] the attitude loop's vane command beyond its steady target, filtered: added to the
    /// bounded need from the next step on (no effect without the vane authority).
    pub fn set_vane_bias(&mut self, bias: &Vector3<f64>) {
        if let Some(v) = &mut self.vanes {
            v.bias = *bias;
        }
    }

    /// One tick from the estimate (x̂ 12, d̂ 6), the known terms k of the coming steps (reference
    /// preview; `known[0]` is now, the last one is held to the end of the horizon), the inner
    /// loop's target vanes and the trim vanes [rad] of the coming steps (absolute; the last one
    /// held; used by the vane authority only).
    pub fn step(
        &mut self,
        x_hat: &[f64; 12],
        d_hat: &[f64; 6],
        known: &[Vector3<f64>],
        vanes_target_dev: &Vector3<f64>,
        trim_vanes: &[Vector3<f64>],
    ) -> Result<(AttitudeSetpoint, TrackerOutput), TrackerError> {
        assert!(!known.is_empty(), "at least the current known term");
        if let Some(v) = &mut self.vanes {
            assert!(!trim_vanes.is_empty(), "at least the current trim vanes");
            // |trim_k + ū_k| ≤ L with ū_k = C x_k + D u_k + G d̂_M: bounds on C x_k + D u_k.
            v.d_m.copy_from_slice(&d_hat[3..6]);
            v.offset.gemv(1.0, &v.g_d, &v.d_m, 0.0);
            for i in 0..3 {
                v.offset[i] += v.bias[i];
            }
            let (lo, hi) = self.tracker.output_limits_mut();
            for (j, &k) in v.steps.iter().enumerate() {
                let t = trim_vanes[k.min(trim_vanes.len() - 1)];
                for i in 0..3 {
                    lo[3 * j + i] = -v.limit_rad - t[i] - v.offset[i];
                    hi[3 * j + i] = v.limit_rad - t[i] - v.offset[i];
                }
            }
        }
        // (δξ, δV) and, with the attitude loop's lag modelled, the tilt (e_x, e_y): x̂'s first n.
        let n = self.n;
        self.x0.copy_from_slice(&x_hat[0..n]);
        // Preallocated buffers: no heap allocation per cycle here.
        self.d_f.copy_from_slice(&d_hat[0..3]);
        self.c.copy_from_slice(&[vanes_target_dev.x, vanes_target_dev.y, vanes_target_dev.z, x_hat[8]]);
        // The part of w common to every step: disturbance and coupling.
        self.w.gemv(1.0, &self.bd, &self.d_f, 0.0);
        self.w.gemv(1.0, &self.bc, &self.c, 1.0);
        let steps = self.w_seq.len() / n;
        for k in 0..steps {
            let kk = known[k.min(known.len() - 1)];
            self.k3.copy_from_slice(kk.as_slice());
            let mut wk = self.w_seq.rows_mut(k * n, n);
            wk.copy_from(&self.w);
            wk.gemv(1.0, &self.bk, &self.k3, 1.0);
        }
        let out = self.tracker.step(&self.x0, &self.w_seq, &self.r, &self.u_prev, &self.u_min, &self.u_max)?;
        self.enforced_floor = self.u_min[0] + self.trim_throttle;
        let u = self.tracker.u();
        self.u_prev.copy_from(u);
        let sp = AttitudeSetpoint { throttle_dev: u[0], att_err_cmd_rad: Vector3::new(u[1], u[2], 0.0) };
        Ok((sp, out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dfuav::Vehicle;
    use dfuav::linear::linearise;
    use dfuav::loops::{LoopModels, outer_with_lag};
    use dfuav::trim::{FlightMode, trim_mode};

    fn hover_loop(kind: ControllerKind, lag: bool) -> OuterLoop {
        let v = Vehicle::nominal();
        let trim = trim_mode(&v, FlightMode::Hover).unwrap();
        let cfg = OuterConfig::default();
        let lin = linearise(&v, &trim);
        let m = if lag {
            outer_with_lag(&v, &lin, cfg.ts_s, [0.2, 0.2])
        } else {
            LoopModels::new(&v, &lin, 0.01, cfg.ts_s).outer
        };
        OuterLoop::new(kind, &trim, &m, &cfg, &MpcSettings::default()).unwrap()
    }

    #[test]
    fn the_mpc_moves_ahead_of_a_previewed_reference_change_and_the_lqti_does_not() {
        // On the reference, at rest; the reference will move north at 2 m/s in 0.2 s (the known
        // rate of δξ, trim velocity minus reference velocity, becomes -2 m/s from step 10).
        let mut known = vec![Vector3::zeros(); 10];
        known.extend(std::iter::repeat_n(Vector3::new(-2.0, 0.0, 0.0), 15));
        for lag in [false, true] {
            for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
                let mut lp = hover_loop(kind, lag);
                let (sp, _) = lp.step(&[0.0; 12], &[0.0; 6], &known, &Vector3::zeros(), &[Vector3::zeros()]).unwrap();
                let tilt = sp.att_err_cmd_rad.norm();
                match kind {
                    // The MPC tilts now to be moving when the reference does.
                    ControllerKind::Mpc => assert!(tilt > 1e-3, "lag {lag}: MPC tilt {tilt}"),
                    // The LQTI acts on the present only: nothing to do yet.
                    ControllerKind::Lqti => assert!(tilt < 1e-12 && sp.throttle_dev.abs() < 1e-12, "lag {lag}: {sp:?}"),
                }
            }
        }
    }

    #[test]
    fn the_landing_phase_lifts_the_throttle_floor() {
        let mut lp = hover_loop(ControllerKind::Mpc, false);
        // Well above the reference: the loop wants less thrust than the floor allows in flight.
        let mut x = [0.0; 12];
        x[2] = -5.0;
        lp.step(&x, &[0.0; 6], &[Vector3::zeros()], &Vector3::zeros(), &[Vector3::zeros()]).unwrap();
        let floor = lp.enforced_throttle_floor();
        assert!(floor > 0.2, "floor in flight {floor}");
        lp.set_landing(true);
        lp.step(&x, &[0.0; 6], &[Vector3::zeros()], &Vector3::zeros(), &[Vector3::zeros()]).unwrap();
        assert_eq!(lp.enforced_throttle_floor(), 0.0);
        lp.set_landing(false);
        lp.step(&x, &[0.0; 6], &[Vector3::zeros()], &Vector3::zeros(), &[Vector3::zeros()]).unwrap();
        assert_eq!(lp.enforced_throttle_floor(), floor);
    }
}
