//! One offset-free tracking loop: target calculator plus the MPC or the LQTI baseline.
//!
//! Per tick: (x̄_k, ū_k) from the target calculator for the affine term w_k of every step of the
//! horizon (reference preview) and the reference r, ū clipped into the input box, then the MPC move
//! towards them from x̂ under the bounds. The LQTI uses the step-0 target only.
#![allow(non_snake_case)]

use clarabel::solver::SolverStatus;
use nalgebra::{DMatrix, DVector};

use crate::dare::DareError;
use crate::lqti::{Lqti, LqtiProblem};
use crate::mpc::{MpcError, MpcParams, MpcProblem, MpcQp, MpcSettings, MpcSolver, OutputBounds, PlanSource};
use crate::target::TargetCalculator;

/// Which law runs in the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ControllerKind {
    /// Offset-free MPC on clarabel.
    Mpc,
    /// LQTI baseline.
    Lqti,
}

impl std::str::FromStr for ControllerKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "mpc" => Ok(Self::Mpc),
            "lqti" => Ok(Self::Lqti),
            _ => Err(format!("unknown controller `{s}`: expected mpc or lqti")),
        }
    }
}

/// Design data of a loop (deviation coordinates of one operating point).
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerDesign {
    /// Discrete A.
    pub A: DMatrix<f64>,
    /// Discrete B.
    pub B: DMatrix<f64>,
    /// Tracked-state selection (r × n), r = m.
    pub H: DMatrix<f64>,
    /// State weight.
    pub Q: DMatrix<f64>,
    /// Input weight.
    pub R: DMatrix<f64>,
    /// Input-increment weight (MPC).
    pub R_delta: DMatrix<f64>,
    /// Integral weight (LQTI).
    pub Q_int: DMatrix<f64>,
    /// MPC horizon.
    pub horizon: usize,
    /// MPC move blocking (steps each decision is held; 1 = none).
    pub move_block: usize,
    /// Largest |Δu| per step.
    pub du_max: DVector<f64>,
    /// Sample time [s].
    pub ts_s: f64,
    /// Solver settings (MPC).
    pub settings: MpcSettings,
    /// MPC with integral action: the LQTI's integrator q⁺ = q + T_s (r − H x), weighed by
    /// `Q_int`, as states of the MPC's prediction model (see [`Integral`]). Off: the MPC's only
    /// offset-free mechanism is the estimator's disturbance.
    pub mpc_integral: bool,
    /// Soft bounds on outputs y = C x + D u of the steps they list (MPC; C on this design's n states),
    /// their limits set each tick through [`Tracker::output_limits_mut`]. The LQTI has no such rows.
    pub output_bounds: Option<OutputBounds>,
}

/// Diagonal weights of a loop, one entry per state or input.
#[derive(Debug, Clone, Copy)]
pub struct LoopWeights<'a> {
    /// State weights.
    pub q: &'a [f64],
    /// Input weights.
    pub r: &'a [f64],
    /// Input-increment weights (MPC).
    pub r_delta: &'a [f64],
    /// Integral weights on the tracked states (LQTI).
    pub q_int: &'a [f64],
}

/// A diagonal matrix.
pub fn diag(v: &[f64]) -> DMatrix<f64> {
    DMatrix::from_diagonal(&DVector::from_column_slice(v))
}

impl TrackerDesign {
    /// A loop that tracks its first `w.q_int.len()` states, with diagonal weights.
    #[allow(clippy::too_many_arguments)]
    pub fn tracking_leading_states(
        A: &DMatrix<f64>,
        B: &DMatrix<f64>,
        w: LoopWeights,
        horizon: usize,
        move_block: usize,
        du_max: DVector<f64>,
        ts_s: f64,
        settings: &MpcSettings,
    ) -> Self {
        let tracked = w.q_int.len();
        let mut H = DMatrix::<f64>::zeros(tracked, A.nrows());
        H.view_mut((0, 0), (tracked, tracked)).fill_with_identity();
        Self {
            A: A.clone(),
            B: B.clone(),
            H,
            Q: diag(w.q),
            R: diag(w.r),
            R_delta: diag(w.r_delta),
            Q_int: diag(w.q_int),
            horizon,
            move_block,
            du_max,
            ts_s,
            settings: settings.clone(),
            mpc_integral: false,
            output_bounds: None,
        }
    }
}

/// The unconstrained LQR tracker of (A, B, Q, R) with target calculator on H (u = ū − K (x − x̄)),
/// designed once, and the responses an outer loop needs of it: its lag and the input need of
/// following a ramp.
pub struct UnconstrainedTracker<'a> {
    a: &'a DMatrix<f64>,
    b: &'a DMatrix<f64>,
    h: &'a DMatrix<f64>,
    k: DMatrix<f64>,
    target: TargetCalculator,
}

impl<'a> UnconstrainedTracker<'a> {
    /// Designs the tracker; fails when the DARE has no stabilising solution or the target
    /// calculator's system is singular.
    pub fn new(
        A: &'a DMatrix<f64>,
        B: &'a DMatrix<f64>,
        H: &'a DMatrix<f64>,
        Q: &DMatrix<f64>,
        R: &DMatrix<f64>,
    ) -> Result<Self, DareError> {
        let k = crate::dare::dare(A, B, Q, R)?.k;
        let target = TargetCalculator::new(A, B, H).map_err(DareError::Eigen)?;
        Ok(Self { a: A, b: B, h: H, k, target })
    }

    /// The targets (x̄, ū) of a unit reference on output `i`.
    fn unit_targets(&mut self, i: usize) -> (DVector<f64>, DVector<f64>) {
        let mut r = vec![0.0; self.h.nrows()];
        r[i] = 1.0;
        let w = vec![0.0; self.a.nrows()];
        let (xt, ut) = self.target.targets(&w, &r);
        (DVector::from_column_slice(xt), DVector::from_column_slice(ut))
    }

    /// [s] equivalent first-order lag of each tracked output: the area above its unit step
    /// response, τ_i = Σ_k (1 − y_i(k)) · ts over `steps` samples (exactly τ for a first-order
    /// response; an overshooting response counts its overshoot against its rise). What an outer
    /// loop sees of this one.
    pub fn step_lag(&mut self, ts_s: f64, steps: usize) -> Vec<f64> {
        (0..self.h.nrows())
            .map(|i| {
                let (xt, ut) = self.unit_targets(i);
                let mut x = DVector::<f64>::zeros(self.a.nrows());
                let mut area = 0.0;
                for _ in 0..steps {
                    area += (1.0 - (self.h.row(i) * &x)[0]) * ts_s;
                    let u = &ut - &self.k * (&x - &xt);
                    x = self.a * &x + self.b * u;
                }
                area
            })
            .collect()
    }

    /// The input need of following a ramp: a reference ramping at 1 unit per second on each of
    /// the first `outputs` tracked outputs, from rest; column j is the input's deviation from the
    /// steady input of the ramp's current value (ū of r(t)), each entry at its largest magnitude
    /// over `steps` samples of `ts_s`, with its sign. Linear in the rate: a ramp at ρ needs ρ
    /// times it.
    pub fn ramp_need(&mut self, ts_s: f64, steps: usize, outputs: usize) -> DMatrix<f64> {
        let mut need = DMatrix::<f64>::zeros(self.b.ncols(), outputs.min(self.h.nrows()));
        for j in 0..need.ncols() {
            // Targets are linear in r: those of r(t) = t e_j are t times those of e_j.
            let (xt, ut) = self.unit_targets(j);
            let mut x = DVector::<f64>::zeros(self.a.nrows());
            for i in 0..steps {
                let t = i as f64 * ts_s;
                let dev = -&self.k * (&x - &xt * t);
                for v in 0..need.nrows() {
                    if dev[v].abs() > need[(v, j)].abs() {
                        need[(v, j)] = dev[v];
                    }
                }
                x = self.a * &x + self.b * (&ut * t + dev);
            }
        }
        need
    }
}

/// Why a loop could not be designed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrackerError {
    /// The MPC could not be built.
    #[error(transparent)]
    Mpc(#[from] MpcError),
    /// The LQTI design failed.
    #[error("LQTI design: {0}")]
    Lqti(#[from] DareError),
    /// The target calculator could not be built.
    #[error("target calculator: {0}")]
    Target(#[from] crate::linalg::LinalgError),
}

/// Result of one tick. The input to apply and the target input are [`Tracker::u`] and
/// [`Tracker::u_target`], kept in the tracker so that a tick allocates nothing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerOutput {
    /// Where the input came from (LQTI always reports `Qp` = its own law).
    pub source: PlanSource,
    /// Solver status (MPC only).
    pub status: Option<SolverStatus>,
    /// Solver iterations (MPC only).
    pub iterations: u32,
}

impl TrackerOutput {
    /// Where the move came from, as a number for messages: 0 the QP (or the law), 1 the shifted
    /// plan, 2 the LQR.
    pub fn source_code(&self) -> u32 {
        match self.source {
            PlanSource::Qp => 0,
            PlanSource::ShiftedPlan => 1,
            PlanSource::Lqr => 2,
        }
    }

    /// The solver status as a number for messages: 0 solved (or no solver), 1 almost solved, 2 failed.
    pub fn status_code(&self) -> u32 {
        match self.status {
            None | Some(SolverStatus::Solved) => 0,
            Some(SolverStatus::AlmostSolved) => 1,
            Some(_) => 2,
        }
    }
}

/// The law of a loop with its own state: the MPC's solver (its QP, settings and plan) or the
/// LQTI's gains and integrator.
// The MPC variant is the larger by far; a tracker holds one law for its lifetime and never moves it
// on the per-tick path, so it stays inline (a box would add an allocation to every design).
#[allow(clippy::large_enum_variant)]
pub enum Law {
    /// Offset-free MPC on clarabel.
    Mpc(MpcSolver),
    /// LQTI baseline.
    Lqti(Lqti),
}

impl Law {
    /// Which law this is.
    pub fn kind(&self) -> ControllerKind {
        match self {
            Law::Mpc(_) => ControllerKind::Mpc,
            Law::Lqti(_) => ControllerKind::Lqti,
        }
    }
}

/// The integrator an MPC with integral action carries: the LQTI's q⁺ = q + T_s (r − H x) on
/// the tracked outputs, appended to the prediction model's state,
/// $z = [x; q]$, $A_I = \begin{bmatrix} A & 0 \\ -T_s H & I \end{bmatrix}$, $B_I = [B; 0]$, state
/// weight blkdiag(Q, Q_int), terminal cost the DARE of the augmented system. With no bound active
/// and R_Δ = 0 the MPC's first move is then the LQTI's; what it adds is the preview and the
/// constraints. The integrator holds while the applied move sits on a bound (anti-windup, as the
/// LQTI's).
#[derive(Debug, Clone)]
pub struct Integral {
    h: DMatrix<f64>,
    ts: f64,
    du_max: DVector<f64>,
    q: DVector<f64>,
    /// Ticks the integrator was held by anti-windup.
    pub windup_holds: u64,
}

impl Integral {
    /// The integrator state q (tracked-output units × s).
    pub fn state(&self) -> &DVector<f64> {
        &self.q
    }

    /// After a move `u` from `x`: q += T_s (r − H x), unless a component of `u` sits on its box
    /// or rate bound (then held, counted). Allocates nothing.
    fn advance(
        &mut self,
        x: &DVector<f64>,
        r: &DVector<f64>,
        u: &DVector<f64>,
        u_prev: &DVector<f64>,
        u_min: &DVector<f64>,
        u_max: &DVector<f64>,
    ) {
        const ON_BOUND: f64 = 1e-7;
        let on_bound = (0..u.len()).any(|i| {
            let lo = u_min[i].max(u_prev[i] - self.du_max[i]);
            let hi = u_max[i].min(u_prev[i] + self.du_max[i]);
            u[i] <= lo + ON_BOUND || u[i] >= hi - ON_BOUND
        });
        if on_bound {
            self.windup_holds += 1;
            return;
        }
        for j in 0..self.q.len() {
            let hx: f64 = (0..x.len()).map(|c| self.h[(j, c)] * x[c]).sum();
            self.q[j] += self.ts * (r[j] - hx);
        }
    }
}

/// The output limits a tracker starts with (no bound in effect until they are set).
const OUTPUT_WIDE: f64 = 1e6;

/// A designed loop, built once.
pub struct Tracker {
    n: usize,
    m: usize,
    horizon: usize,
    target: TargetCalculator,
    law: Law,
    params: MpcParams,
    u: DVector<f64>,
    u_target: DVector<f64>,
    x_target: DVector<f64>,
    /// The MPC's integrator, when it has integral action.
    integral: Option<Integral>,
    /// Ticks whose target input lay outside the box (clipped).
    pub target_clips: u64,
    /// Spectral radius of the unconstrained closed loop: A - B K_LQR for the MPC (its terminal law
    /// and last fallback), the augmented A_I - B_I K for the LQTI.
    pub closed_loop_spectral_radius: f64,
}

impl Tracker {
    /// Designs the loop for `kind`.
    pub fn new(kind: ControllerKind, d: &TrackerDesign) -> Result<Self, TrackerError> {
        let n = d.A.nrows();
        let m = d.B.ncols();
        let target = TargetCalculator::new(&d.A, &d.B, &d.H)?;
        let tracked = d.H.nrows();
        let integral = (kind == ControllerKind::Mpc && d.mpc_integral).then(|| Integral {
            h: d.H.clone(),
            ts: d.ts_s,
            du_max: d.du_max.clone(),
            q: DVector::zeros(tracked),
            windup_holds: 0,
        });
        // The prediction model's state: x, and q with integral action.
        let nz = n + integral.as_ref().map_or(0, |_| tracked);
        let (A, B, Q) = match &integral {
            Some(_) => {
                let mut a = DMatrix::<f64>::identity(nz, nz);
                a.view_mut((0, 0), (n, n)).copy_from(&d.A);
                a.view_mut((n, 0), (tracked, n)).copy_from(&(-&d.H * d.ts_s));
                let mut b = DMatrix::<f64>::zeros(nz, m);
                b.view_mut((0, 0), (n, m)).copy_from(&d.B);
                let mut q = DMatrix::<f64>::zeros(nz, nz);
                q.view_mut((0, 0), (n, n)).copy_from(&d.Q);
                q.view_mut((n, n), (tracked, tracked)).copy_from(&d.Q_int);
                (a, b, q)
            }
            None => (d.A.clone(), d.B.clone(), d.Q.clone()),
        };
        let law = match kind {
            ControllerKind::Mpc => {
                let qp = MpcQp::condense(&MpcProblem {
                    A,
                    B,
                    Q,
                    R: d.R.clone(),
                    R_delta: d.R_delta.clone(),
                    horizon: d.horizon,
                    du_max: d.du_max.clone(),
                    state_bounds: None,
                    move_block: d.move_block,
                    // The integrator's states do not enter the outputs.
                    output_bounds: d.output_bounds.as_ref().map(|o| {
                        let mut c = DMatrix::<f64>::zeros(o.C.nrows(), nz);
                        c.view_mut((0, 0), (o.C.nrows(), n)).copy_from(&o.C);
                        OutputBounds { C: c, ..o.clone() }
                    }),
                })?;
                Law::Mpc(MpcSolver::new(qp, &d.settings)?)
            }
            ControllerKind::Lqti => {
                let l = Lqti::design(&LqtiProblem {
                    A: d.A.clone(),
                    B: d.B.clone(),
                    H: d.H.clone(),
                    Q: d.Q.clone(),
                    Q_int: d.Q_int.clone(),
                    R: d.R.clone(),
                    ts: d.ts_s,
                    du_max: d.du_max.clone(),
                })?;
                Law::Lqti(l)
            }
        };
        let outputs = match &law {
            Law::Mpc(s) => s.qp().output_limits(),
            Law::Lqti(_) => 0,
        };
        let closed_loop_spectral_radius = match &law {
            Law::Mpc(s) => s.qp().lqr_spectral_radius,
            Law::Lqti(l) => l.closed_loop_spectral_radius,
        };
        Ok(Self {
            closed_loop_spectral_radius,
            n,
            m,
            horizon: d.horizon,
            target,
            law,
            params: MpcParams::zeros(nz, m, d.horizon, DVector::from_element(m, -1.0), DVector::from_element(m, 1.0))
                .with_outputs(outputs, OUTPUT_WIDE),
            u: DVector::zeros(m),
            u_target: DVector::zeros(m),
            x_target: DVector::zeros(n),
            integral,
            target_clips: 0,
        })
    }

    /// The input of the last tick (deviation).
    pub fn u(&self) -> &DVector<f64> {
        &self.u
    }

    /// The target input ū of the last tick's first step (deviation, clipped into the box).
    pub fn u_target(&self) -> &DVector<f64> {
        &self.u_target
    }

    /// The law in this loop.
    pub fn kind(&self) -> ControllerKind {
        self.law.kind()
    }

    /// The law with its state.
    pub fn law(&self) -> &Law {
        &self.law
    }

    /// The MPC's counters, when the loop runs the MPC.
    pub fn mpc_counters(&self) -> Option<crate::mpc::MpcCounters> {
        match &self.law {
            Law::Mpc(m) => Some(m.counters()),
            Law::Lqti(_) => None,
        }
    }

    /// Integrator anti-windup holds so far, when the loop has an integrator (the LQTI, or the
    /// MPC with integral action).
    pub fn windup_holds(&self) -> Option<u64> {
        match &self.law {
            Law::Mpc(_) => self.integral.as_ref().map(|i| i.windup_holds),
            Law::Lqti(l) => Some(l.windup_holds),
        }
    }

    /// The MPC's integrator, when it has integral action.
    pub fn mpc_integral(&self) -> Option<&Integral> {
        self.integral.as_ref()
    }

    /// Forgets the MPC plan (after a switch of operating point); nothing for the LQTI (nor for
    /// the MPC's integrator, which the switch hands over).
    pub fn reset(&mut self) {
        match &mut self.law {
            Law::Mpc(m) => m.reset(),
            Law::Lqti(_) => {}
        }
    }

    /// The integral term and the integrator state q (for the hand-over at a switch of operating
    /// point), when the loop has an integrator: the LQTI's K_q q, or the MPC's q itself (its
    /// share of the move is the QP's, not a gain's). Allocates nothing.
    pub fn integral(&mut self) -> Option<(&DVector<f64>, &DVector<f64>)> {
        match &mut self.law {
            Law::Mpc(_) => self.integral.as_ref().map(|i| (&i.q, &i.q)),
            Law::Lqti(l) => Some(l.integral_term()),
        }
    }

    /// Takes over the integral of the loop this one replaces (bumpless: the LQTI keeps the
    /// integral term K_q q, see [`Lqti::take_over_integral`]; the MPC's integrator takes q,
    /// and its rate bounds keep the move continuous); nothing for an MPC without integrator.
    pub fn take_over_integral(&mut self, term: &DVector<f64>, q_prev: &DVector<f64>) {
        match &mut self.law {
            Law::Mpc(_) => {
                if let Some(i) = &mut self.integral {
                    i.q.copy_from(q_prev);
                }
            }
            Law::Lqti(l) => l.take_over_integral(term, q_prev),
        }
    }

    /// The output bounds' limits of the bounded steps, (y_min, y_max), r per step in the order of
    /// [`OutputBounds::steps`] (empty without output bounds or for the LQTI): set them before
    /// [`Tracker::step`]. They start at ±1e6.
    pub fn output_limits_mut(&mut self) -> (&mut DVector<f64>, &mut DVector<f64>) {
        (&mut self.params.y_min, &mut self.params.y_max)
    }

    /// The horizon (number of affine terms `step` uses).
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// One tick from state `x0`, the affine terms `w` of the coming steps (stacked, n each: one
    /// term = constant over the horizon, fewer than the horizon = the last one held), the
    /// reference `r`, the previous input and the bounds. Allocates nothing itself (the MPC's solve
    /// is clarabel's, see [`MpcSolver::solve`]).
    pub fn step(
        &mut self,
        x0: &DVector<f64>,
        w: &DVector<f64>,
        r: &DVector<f64>,
        u_prev: &DVector<f64>,
        u_min: &DVector<f64>,
        u_max: &DVector<f64>,
    ) -> Result<TrackerOutput, TrackerError> {
        let (n, m) = (self.n, self.m);
        // The prediction model's state: n, and the integrator's r with integral action.
        let nz = n + self.integral.as_ref().map_or(0, |i| i.q.len());
        let given = (w.len() / n).max(1);
        let steps = match self.law {
            Law::Mpc(_) => self.horizon,
            Law::Lqti(_) => 1,
        };
        let mut clipped = false;
        for k in 0..steps {
            let from = k.min(given - 1) * n;
            let wk = &w.as_slice()[from..from + n];
            let (x_t, u_t) = self.target.targets(wk, r.as_slice());
            let p = &mut self.params;
            for i in 0..m {
                let c = u_t[i].clamp(u_min[i], u_max[i]);
                clipped |= c != u_t[i];
                p.u_target[k * m + i] = c;
            }
            p.w.rows_mut(k * nz, n).copy_from_slice(wk);
            // x̄ of step k applies to the predicted state x_{k+1}.
            p.x_target.rows_mut(k * nz, n).copy_from_slice(x_t);
            if let Some(int) = &self.integral {
                // q⁺ = q − T_s H x + T_s r; its target is 0 (H x̄ = r holds it still there).
                for (j, rj) in r.iter().enumerate() {
                    p.w[k * nz + n + j] = int.ts * rj;
                    p.x_target[k * nz + n + j] = 0.0;
                }
            }
            if k == 0 {
                self.u_target.copy_from(&p.u_target.rows(0, m));
                self.x_target.copy_from_slice(x_t);
            }
        }
        if clipped {
            self.target_clips += 1;
        }
        match &mut self.law {
            Law::Mpc(mpc) => {
                let p = &mut self.params;
                p.x0.rows_mut(0, n).copy_from(x0);
                if let Some(int) = &self.integral {
                    p.x0.rows_mut(n, int.q.len()).copy_from(&int.q);
                }
                p.u_prev.copy_from(u_prev);
                p.u_min.copy_from(u_min);
                p.u_max.copy_from(u_max);
                let out = mpc.solve(p)?;
                self.u.copy_from(mpc.u0());
                // An output bound that holds the plan back holds the integrator too (anti-windup).
                let held = mpc.output_bounds_state().0;
                if let Some(int) = &mut self.integral {
                    if held {
                        int.windup_holds += 1;
                    } else {
                        int.advance(x0, r, &self.u, u_prev, u_min, u_max);
                    }
                }
                Ok(TrackerOutput { source: out.source, status: Some(out.status), iterations: out.iterations })
            }
            Law::Lqti(lqti) => {
                let u = lqti.step(x0, &self.x_target, &self.u_target, r, u_prev, u_min, u_max);
                self.u.copy_from(u);
                Ok(TrackerOutput { source: PlanSource::Qp, status: None, iterations: 0 })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A double integrator (position, velocity; acceleration input) tracking its position, with
    /// the weights of both laws.
    fn double_integrator(mpc_integral: bool, r_delta: f64) -> TrackerDesign {
        let ts = 0.05;
        let A = DMatrix::from_row_slice(2, 2, &[1.0, ts, 0.0, 1.0]);
        let B = DMatrix::from_row_slice(2, 1, &[0.5 * ts * ts, ts]);
        let w = LoopWeights { q: &[10.0, 1.0], r: &[0.1], r_delta: &[r_delta], q_int: &[5.0] };
        let du = DVector::from_element(1, 100.0);
        let mut d = TrackerDesign::tracking_leading_states(&A, &B, w, 20, 1, du, ts, &MpcSettings::default());
        d.mpc_integral = mpc_integral;
        d
    }

    /// Flies `t` 200 steps towards position 1 with an unmodelled constant acceleration of -0.5
    /// (the loop's affine term knows nothing of it); the inputs and the last position.
    fn fly(t: &mut Tracker, d: &TrackerDesign) -> (Vec<f64>, f64) {
        let (mut x, mut u_prev) = (DVector::zeros(2), DVector::zeros(1));
        let (lo, hi) = (DVector::from_element(1, -50.0), DVector::from_element(1, 50.0));
        let (w, r) = (DVector::zeros(2), DVector::from_element(1, 1.0));
        let push = DVector::from_vec(vec![-0.5 * 0.5 * d.ts_s * d.ts_s, -0.5 * d.ts_s]);
        let mut us = Vec::new();
        for _ in 0..200 {
            t.step(&x, &w, &r, &u_prev, &lo, &hi).unwrap();
            let u = t.u().clone();
            x = &d.A * &x + &d.B * &u + &push;
            us.push(u[0]);
            u_prev = u;
        }
        (us, x[0])
    }

    #[test]
    fn the_mpc_with_integral_action_and_no_increment_weight_moves_as_the_lqti_and_removes_the_offset() {
        // The augmented MPC's terminal cost is the augmented DARE, so with no bound active and
        // R_Δ = 0 its first move is the LQTI's law, step for step.
        let d = double_integrator(true, 0.0);
        let (mpc, end_mpc) = fly(&mut Tracker::new(ControllerKind::Mpc, &d).unwrap(), &d);
        let (lqti, end_lqti) = fly(&mut Tracker::new(ControllerKind::Lqti, &d).unwrap(), &d);
        let worst = mpc.iter().zip(&lqti).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-7, "largest difference of the moves {worst}");
        assert!((end_mpc - 1.0).abs() < 1e-3 && (end_lqti - 1.0).abs() < 1e-3, "{end_mpc} {end_lqti}");
        // Without it the disturbance nobody estimated leaves an offset.
        let d = double_integrator(false, 0.0);
        let (_, end) = fly(&mut Tracker::new(ControllerKind::Mpc, &d).unwrap(), &d);
        assert!((end - 1.0).abs() > 0.01, "an MPC without integrator has an offset here: {end}");
    }

    #[test]
    fn the_mpc_integrator_holds_while_the_move_is_on_its_bound_and_hands_its_state_over() {
        let d = double_integrator(true, 1.0);
        let mut t = Tracker::new(ControllerKind::Mpc, &d).unwrap();
        let (x, w, r) = (DVector::zeros(2), DVector::zeros(2), DVector::from_element(1, 1.0));
        let (lo, hi, u_prev) = (DVector::from_element(1, -0.01), DVector::from_element(1, 0.01), DVector::zeros(1));
        t.step(&x, &w, &r, &u_prev, &lo, &hi).unwrap();
        assert!((t.u()[0] - 0.01).abs() < 1e-7, "on its bound: {}", t.u()[0]);
        assert_eq!(t.windup_holds(), Some(1));
        assert_eq!(t.mpc_integral().unwrap().state()[0], 0.0, "held");
        let wide = (DVector::from_element(1, -50.0), DVector::from_element(1, 50.0));
        t.step(&x, &w, &r, &u_prev, &wide.0, &wide.1).unwrap();
        let q = t.mpc_integral().unwrap().state()[0];
        assert!((q - d.ts_s).abs() < 1e-12, "q += T_s (r - H x) = {q}");
        let mut other = Tracker::new(ControllerKind::Mpc, &d).unwrap();
        let (term, q_prev) = t.integral().map(|(a, b)| (a.clone(), b.clone())).unwrap();
        other.take_over_integral(&term, &q_prev);
        assert_eq!(other.mpc_integral().unwrap().state()[0], q);
    }

    #[test]
    fn the_lag_of_a_first_order_closed_loop_is_its_time_constant() {
        // x+ = a x + b u under its LQR u = ū - k (x - x̄): the output steps as 1 - p^k with p = a - b k,
        // so the area above it is ts / (1 - p).
        let (a, b, ts) = (0.98, 0.05, 0.01);
        let m = |v: f64| DMatrix::from_element(1, 1, v);
        let (am, bm, hm) = (m(a), m(b), m(1.0));
        let lag = UnconstrainedTracker::new(&am, &bm, &hm, &m(3.0), &m(0.5)).unwrap().step_lag(ts, 20_000);
        let k = crate::dare::dare(&m(a), &m(b), &m(3.0), &m(0.5)).unwrap().k[(0, 0)];
        let p = a - b * k;
        assert!((lag[0] - ts / (1.0 - p)).abs() < 1e-9, "{} vs {}", lag[0], ts / (1.0 - p));
    }
}
