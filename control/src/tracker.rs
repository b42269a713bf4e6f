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
use crate::mpc::{MpcError, MpcParams, MpcProblem, MpcQp, MpcSettings, MpcSolver, PlanSource};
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
        }
    }
}

/// [s] equivalent first-order lag of each tracked output of the unconstrained LQR tracker of
/// (A, B, Q, R) with target calculator on H: the area above its unit step response,
/// τ_i = Σ_k (1 − y_i(k)) · ts over `steps` samples (exactly τ for a first-order response; an
/// overshooting response counts its overshoot against its rise). What an outer loop sees of this one.
pub fn step_response_lag(
    A: &DMatrix<f64>,
    B: &DMatrix<f64>,
    H: &DMatrix<f64>,
    Q: &DMatrix<f64>,
    R: &DMatrix<f64>,
    ts_s: f64,
    steps: usize,
) -> Result<Vec<f64>, DareError> {
    let k = crate::dare::dare(A, B, Q, R)?.k;
    let mut target = TargetCalculator::new(A, B, H).map_err(DareError::Eigen)?;
    let n = A.nrows();
    let outputs = H.nrows();
    let w = vec![0.0; n];
    (0..outputs)
        .map(|i| {
            let mut r = vec![0.0; outputs];
            r[i] = 1.0;
            let (xt, ut) = target.targets(&w, &r);
            let (xt, ut) = (DVector::from_column_slice(xt), DVector::from_column_slice(ut));
            let mut x = DVector::<f64>::zeros(n);
            let mut area = 0.0;
            for _ in 0..steps {
                area += (1.0 - (H.row(i) * &x)[0]) * ts_s;
                let u = &ut - &k * (&x - &xt);
                x = A * &x + B * u;
            }
            Ok(area)
        })
        .collect()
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
        let law = match kind {
            ControllerKind::Mpc => {
                let qp = MpcQp::condense(&MpcProblem {
                    A: d.A.clone(),
                    B: d.B.clone(),
                    Q: d.Q.clone(),
                    R: d.R.clone(),
                    R_delta: d.R_delta.clone(),
                    horizon: d.horizon,
                    du_max: d.du_max.clone(),
                    state_bounds: None,
                    move_block: d.move_block,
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
            params: MpcParams::zeros(n, m, d.horizon, DVector::from_element(m, -1.0), DVector::from_element(m, 1.0)),
            u: DVector::zeros(m),
            u_target: DVector::zeros(m),
            x_target: DVector::zeros(n),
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

    /// LQTI anti-windup holds so far, when the loop runs the LQTI.
    pub fn lqti_windup_holds(&self) -> Option<u64> {
        match &self.law {
            Law::Mpc(_) => None,
            Law::Lqti(l) => Some(l.windup_holds),
        }
    }

    /// Forgets the MPC plan (after a switch of operating point); nothing for the LQTI.
    pub fn reset(&mut self) {
        match &mut self.law {
            Law::Mpc(m) => m.reset(),
            Law::Lqti(_) => {}
        }
    }

    /// The LQTI's integral term K_q q and its integrator state q (for the hand-over at a switch
    /// of operating point), when the loop runs the LQTI. Allocates nothing.
    pub fn lqti_integral(&mut self) -> Option<(&DVector<f64>, &DVector<f64>)> {
        match &mut self.law {
            Law::Mpc(_) => None,
            Law::Lqti(l) => Some(l.integral_term()),
        }
    }

    /// Takes over the LQTI integral of the loop this one replaces (bumpless: the integral term
    /// K_q q is kept, see [`Lqti::take_over_integral`]); nothing for the MPC.
    pub fn take_over_integral(&mut self, term: &DVector<f64>, q_prev: &DVector<f64>) {
        match &mut self.law {
            Law::Mpc(_) => {}
            Law::Lqti(l) => l.take_over_integral(term, q_prev),
        }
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
            p.w.rows_mut(k * n, n).copy_from_slice(wk);
            // x̄ of step k applies to the predicted state x_{k+1}.
            p.x_target.rows_mut(k * n, n).copy_from_slice(x_t);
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
                p.x0.copy_from(x0);
                p.u_prev.copy_from(u_prev);
                p.u_min.copy_from(u_min);
                p.u_max.copy_from(u_max);
                let out = mpc.solve(p)?;
                self.u.copy_from(mpc.u0());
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

    #[test]
    fn the_lag_of_a_first_order_closed_loop_is_its_time_constant() {
        // x+ = a x + b u under its LQR u = ū - k (x - x̄): the output steps as 1 - p^k with p = a - b k,
        // so the area above it is ts / (1 - p).
        let (a, b, ts) = (0.98, 0.05, 0.01);
        let m = |v: f64| DMatrix::from_element(1, 1, v);
        let lag = step_response_lag(&m(a), &m(b), &m(1.0), &m(3.0), &m(0.5), ts, 20_000).unwrap();
        let k = crate::dare::dare(&m(a), &m(b), &m(3.0), &m(0.5)).unwrap().k[(0, 0)];
        let p = a - b * k;
        assert!((lag[0] - ts / (1.0 - p)).abs() < 1e-9, "{} vs {}", lag[0], ts / (1.0 - p));
    }
}
