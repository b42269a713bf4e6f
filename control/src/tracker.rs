//! One offset-free tracking loop: target calculator plus the MPC or the LQTI baseline.
//!
//! Per tick: (x̄, ū) from the target calculator for the affine term w and the reference r, ū
//! clipped into the input box, then the MPC (or LQTI) move towards them from x̂ under the bounds.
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
    /// Largest |Δu| per step.
    pub du_max: DVector<f64>,
    /// Sample time [s].
    pub ts_s: f64,
    /// Solver settings (MPC).
    pub settings: MpcSettings,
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
}

/// Result of one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerOutput {
    /// Input to apply (deviation).
    pub u: DVector<f64>,
    /// Target input ū (clipped into the box).
    pub u_target: DVector<f64>,
    /// Where the input came from (LQTI always reports `Qp` = its own law).
    pub source: PlanSource,
    /// Solver status (MPC only).
    pub status: Option<SolverStatus>,
    /// Solver iterations (MPC only).
    pub iterations: u32,
}

/// A designed loop, built once.
pub struct Tracker {
    kind: ControllerKind,
    target: TargetCalculator,
    mpc: Option<MpcSolver>,
    lqti: Option<Lqti>,
    params: MpcParams,
    /// Ticks whose target input lay outside the box (clipped).
    pub target_clips: u64,
}

impl Tracker {
    /// Designs the loop for `kind`.
    pub fn new(kind: ControllerKind, d: &TrackerDesign) -> Result<Self, TrackerError> {
        let n = d.A.nrows();
        let m = d.B.ncols();
        let target = TargetCalculator::new(&d.A, &d.B, &d.H);
        let (mpc, lqti) = match kind {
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
                })?;
                (Some(MpcSolver::new(qp, &d.settings)?), None)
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
                (None, Some(l))
            }
        };
        Ok(Self {
            kind,
            target,
            mpc,
            lqti,
            params: MpcParams::zeros(n, m, DVector::from_element(m, -1.0), DVector::from_element(m, 1.0)),
            target_clips: 0,
        })
    }

    /// The law in this loop.
    pub fn kind(&self) -> ControllerKind {
        self.kind
    }

    /// The MPC's counters, when the loop runs the MPC.
    pub fn mpc_counters(&self) -> Option<crate::mpc::MpcCounters> {
        self.mpc.as_ref().map(|m| m.counters())
    }

    /// LQTI anti-windup holds so far, when the loop runs the LQTI.
    pub fn lqti_windup_holds(&self) -> Option<u64> {
        self.lqti.as_ref().map(|l| l.windup_holds)
    }

    /// One tick from state `x0`, affine term `w`, reference `r`, previous input and bounds.
    pub fn step(
        &mut self,
        x0: &DVector<f64>,
        w: &DVector<f64>,
        r: &DVector<f64>,
        u_prev: &DVector<f64>,
        u_min: &DVector<f64>,
        u_max: &DVector<f64>,
    ) -> Result<TrackerOutput, TrackerError> {
        let (x_target, mut u_target) = self.target.targets(w, r);
        let mut clipped = false;
        for i in 0..u_target.len() {
            let c = u_target[i].clamp(u_min[i], u_max[i]);
            clipped |= c != u_target[i];
            u_target[i] = c;
        }
        if clipped {
            self.target_clips += 1;
        }
        match (&mut self.mpc, &mut self.lqti) {
            (Some(mpc), _) => {
                let p = &mut self.params;
                p.x0.copy_from(x0);
                p.w.copy_from(w);
                p.x_target.copy_from(&x_target);
                p.u_target.copy_from(&u_target);
                p.u_prev.copy_from(u_prev);
                p.u_min.copy_from(u_min);
                p.u_max.copy_from(u_max);
                let out = mpc.solve(p)?;
                Ok(TrackerOutput {
                    u: out.u0,
                    u_target,
                    source: out.source,
                    status: Some(out.status),
                    iterations: out.iterations,
                })
            }
            (None, Some(lqti)) => {
                let u = lqti.step(x0, &x_target, &u_target, r, u_prev, u_min, u_max);
                Ok(TrackerOutput { u, u_target, source: PlanSource::Qp, status: None, iterations: 0 })
            }
            (None, None) => unreachable!("a tracker is built with one law"),
        }
    }
}
