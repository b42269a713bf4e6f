//! Condensed offset-free MPC on clarabel.
//!
//! $$\min_U \sum_{k=0}^{N-1} \|x_k - \bar x\|^2_Q + \|u_k - \bar u\|^2_R + \|\Delta u_k\|^2_{R_\Delta} + \|x_N - \bar x\|^2_P$$
//! s.t. $x_{k+1} = A x_k + B u_k + w_k$ ($w_k = B_d \hat d$ plus known terms, which may vary along the
//! horizon: reference preview), $x_0 = \hat x$, box and rate bounds on u, optional box bounds on x,
//! optional soft bounds on outputs $y_k = C x_k + D u_k$ whose limits may vary along the horizon
//! (one slack $s \ge 0$ for all of them, $\rho s^2$ in the cost: [`OutputBounds`]).
//! The targets $(\bar x_k, \bar u_k)$ may vary along the horizon too. States are eliminated,
//! $X = \Phi x_0 + \Gamma U + \Lambda W$, and the QP is $\min \tfrac12 U^T P U + q^T U$ s.t. $A_c U \le b$
//! with P and $A_c$ fixed (built once per operating point) and q, b affine in the parameters
//! $(x_0, W, \bar X, \bar U, u_{prev}, u_{min}, u_{max})$, so a tick is a few matrix-vector products,
//! `update_q`, `update_b` and `solve`; and a tick whose unconstrained optimum $-P^{-1} q$ meets every
//! bound (most of them in flight) is that optimum, without `solve`; a tick whose optimum has bounds
//! active is first tried by a few passes of a primal-dual active-set method on the same QP, warm
//! from the last tick's active rows, accepted only when the KKT conditions hold (then it, too, is
//! the optimum), and only otherwise handed to clarabel.
//! P (terminal) is the DARE solution of (A, B, Q, R).
#![allow(non_snake_case)]

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use nalgebra::{DMatrix, DVector};

use crate::dare::{DareError, dare};

/// The problem description: model, weights, horizon, constraints. Plain data.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcProblem {
    /// Discrete state transition (n × n), deviations from the operating point.
    pub A: DMatrix<f64>,
    /// Discrete input matrix (n × m).
    pub B: DMatrix<f64>,
    /// State weight (n × n, symmetric PSD).
    pub Q: DMatrix<f64>,
    /// Input weight (m × m, SPD).
    pub R: DMatrix<f64>,
    /// Input-increment weight (m × m, symmetric PSD).
    pub R_delta: DMatrix<f64>,
    /// Horizon N (steps).
    pub horizon: usize,
    /// Largest |Δu| per step (m), finite and positive.
    pub du_max: DVector<f64>,
    /// Optional box on the predicted states x_1..x_N (lower, upper), deviations, finite.
    pub state_bounds: Option<(DVector<f64>, DVector<f64>)>,
    /// Move blocking: each decision is held for this many steps (1 = none). The horizon (and so the
    /// preview and the terminal cost) stays N; the QP has ⌈N / block⌉ m variables.
    pub move_block: usize,
    /// Optional soft bounds on outputs of some steps (their limits are parameters of each tick:
    /// [`MpcParams::y_min`], [`MpcParams::y_max`]).
    pub output_bounds: Option<OutputBounds>,
}

/// Soft bounds on the outputs y_k = C x_k + D u_k + D_Δ (u_k − u_j) / (k − j) of the listed steps k
/// of 0..N−1 (x_0 the current state, x_k the predicted ones, u_k the planned inputs, j the bounded
/// step before k, or −1 for the first, u_{−1} the previous input: the D_Δ term is the mean input
/// change per step since the last bounded step): y_min,k − s ≤ y_k ≤ y_max,k + s with one slack
/// s ≥ 0 for every row, weighed `penalty` s² in the cost. A bound that holds the plan back is
/// broken by λ / (2 `penalty`), λ its multiplier (a quadratic penalty has no slope at 0): little
/// for a large penalty (1e-4 in the test below); out of reach, the QP stays feasible and breaks
/// the bounds by about the least it must, where hard rows would send the tick to the fallback.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputBounds {
    /// Output map of the state (r × n).
    pub C: DMatrix<f64>,
    /// Output map of the input (r × m).
    pub D: DMatrix<f64>,
    /// Output map of the input's change per step (r × m; zero: the outputs of x and u alone).
    pub D_delta: DMatrix<f64>,
    /// Weight of the slack's square, finite and positive (output units⁻²).
    pub penalty: f64,
    /// The steps that carry the bounds, increasing, each below N (outputs of neighbouring steps
    /// are near-dependent rows; a few spread steps bound a slowly varying output as well).
    pub steps: Vec<usize>,
}

impl MpcProblem {
    /// A small example: a double integrator (position, velocity; one acceleration input) at
    /// T_s = 0.1 s with horizon `horizon`, |Δu| ≤ 0.5 per step, no state bounds. For examples,
    /// tests and benchmarks of the solver.
    pub fn double_integrator(horizon: usize) -> Self {
        let ts = 0.1;
        Self {
            A: DMatrix::from_row_slice(2, 2, &[1.0, ts, 0.0, 1.0]),
            B: DMatrix::from_row_slice(2, 1, &[0.5 * ts * ts, ts]),
            Q: DMatrix::from_diagonal(&DVector::from_vec(vec![1.0, 0.1])),
            R: DMatrix::from_element(1, 1, 0.01),
            R_delta: DMatrix::from_element(1, 1, 0.1),
            horizon,
            du_max: DVector::from_element(1, 0.5),
            state_bounds: None,
            move_block: 1,
            output_bounds: None,
        }
    }
}

/// Why an MPC could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MpcError {
    /// Shapes or values do not fit.
    #[error("MPC problem: {0}")]
    Invalid(String),
    /// The terminal-cost DARE failed.
    #[error("MPC terminal cost: {0}")]
    Terminal(#[from] DareError),
    /// clarabel refused the problem data.
    #[error("clarabel setup: {0}")]
    Solver(String),
}

/// Condensed QP data, built once from an [`MpcProblem`].
#[derive(Debug, Clone)]
pub struct MpcQp {
    n: usize,
    m: usize,
    horizon: usize,
    block: usize,
    blocks: usize,
    /// Hessian P = 2 Tᵀ (Γᵀ Q̄ Γ + R̄ + Dᵀ R̄_Δ D) T (T the move-blocking map), dense.
    pub hessian: DMatrix<f64>,
    /// P⁻¹ (P is SPD: R is): the unconstrained optimum is U = -P⁻¹ q.
    hessian_inv: DMatrix<f64>,
    fx: DMatrix<f64>,
    fw: DMatrix<f64>,
    fxbar: DMatrix<f64>,
    fubar: DMatrix<f64>,
    fup: DMatrix<f64>,
    /// Constraint matrix A_c (rows × ⌈N / block⌉ m).
    pub a_con: DMatrix<f64>,
    /// A_c P⁻¹ (rows × ⌈N / block⌉ m): a row's pull on the optimum (active-set shortcut).
    con_hinv: DMatrix<f64>,
    /// A_c P⁻¹ A_cᵀ (rows × rows): the rows' coupling through P (active-set shortcut).
    con_gram: DMatrix<f64>,
    phi: DMatrix<f64>,
    lam: DMatrix<f64>,
    du_max: DVector<f64>,
    state_bounds: Option<(DVector<f64>, DVector<f64>)>,
    /// Outputs per bounded step (r, 0 without output bounds), their maps of x0 (steps r × n) and of W (steps r × N n)
    /// for the free response, and the first of their rows in A_c.
    outputs: usize,
    psi_x: DMatrix<f64>,
    psi_w: DMatrix<f64>,
    /// The outputs' map of the previous input (steps r × m; the first bounded step's D_Δ term).
    psi_up: DMatrix<f64>,
    output_row: usize,
    /// Terminal cost (DARE solution).
    pub terminal: DMatrix<f64>,
    /// LQR gain of (A, B, Q, R) (u = -K x), the last fallback.
    pub lqr_gain: DMatrix<f64>,
    /// Spectral radius of the LQR closed loop A - B K (below 1).
    pub lqr_spectral_radius: f64,
}

impl MpcQp {
    /// Eliminates the states and builds the parametric QP.
    pub fn condense(p: &MpcProblem) -> Result<Self, MpcError> {
        let n = p.A.nrows();
        let m = p.B.ncols();
        let nh = p.horizon;
        let bad = |s: String| Err(MpcError::Invalid(s));
        if p.A.ncols() != n || p.B.nrows() != n {
            return bad(format!("A is {:?} and B is {:?}", p.A.shape(), p.B.shape()));
        }
        if p.Q.shape() != (n, n) || p.R.shape() != (m, m) || p.R_delta.shape() != (m, m) || p.du_max.len() != m {
            return bad(format!(
                "weights Q {:?}, R {:?}, R_delta {:?}, du_max {} do not fit n = {n}, m = {m}",
                p.Q.shape(),
                p.R.shape(),
                p.R_delta.shape(),
                p.du_max.len()
            ));
        }
        if !(1..=500).contains(&nh) {
            return bad(format!("horizon = {nh} is invalid: must be in [1, 500]"));
        }
        if !(1..=nh).contains(&p.move_block) {
            return bad(format!("move_block = {} is invalid: must be in [1, horizon = {nh}]", p.move_block));
        }
        if let Some(i) = p.du_max.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
            return bad(format!("du_max[{i}] = {} is invalid: must be finite and > 0", p.du_max[i]));
        }
        if let Some((lo, hi)) = &p.state_bounds {
            if lo.len() != n || hi.len() != n {
                return bad(format!("state bounds have {} and {} entries, need {n}", lo.len(), hi.len()));
            }
            if let Some(i) = (0..n).find(|&i| !(lo[i].is_finite() && hi[i].is_finite() && lo[i] < hi[i])) {
                return bad(format!("state bound {i}: [{}, {}] must be finite with lower < upper", lo[i], hi[i]));
            }
        }
        if let Some(o) = &p.output_bounds {
            let r = o.C.nrows();
            if r == 0 || o.C.shape() != (r, n) || o.D.shape() != (r, m) || o.D_delta.shape() != (r, m) {
                return bad(format!(
                    "output bounds: C is {:?}, D is {:?} and D_delta is {:?}, need r × {n}, r × {m} and r × {m} with r ≥ 1",
                    o.C.shape(),
                    o.D.shape(),
                    o.D_delta.shape()
                ));
            }
            if !o.C.iter().chain(o.D.iter()).chain(o.D_delta.iter()).all(|v| v.is_finite()) {
                return bad("output bounds: C, D and D_delta must be finite".into());
            }
            if !(o.penalty.is_finite() && o.penalty > 0.0) {
                return bad(format!("output bounds: penalty = {} is invalid: must be finite and > 0", o.penalty));
            }
            if o.steps.is_empty() || o.steps.windows(2).any(|w| w[0] >= w[1]) || o.steps.iter().any(|&k| k >= nh) {
                return bad(format!("output bounds: steps {:?} must be increasing and below N = {nh}", o.steps));
            }
        }
        let lqr = dare(&p.A, &p.B, &p.Q, &p.R)?;
        let terminal = lqr.x.clone();

        // Prediction matrices: x_{k+1} = A^{k+1} x0 + Σ_j A^{k-j} (B u_j + w_j).
        let mut phi = DMatrix::<f64>::zeros(nh * n, n);
        let mut gamma = DMatrix::<f64>::zeros(nh * n, nh * m);
        let mut lam = DMatrix::<f64>::zeros(nh * n, nh * n);
        let mut a_pow = DMatrix::<f64>::identity(n, n); // A^k
        let mut a_pows = Vec::with_capacity(nh); // A^i
        let mut a_pow_b = Vec::with_capacity(nh); // A^i B
        for k in 0..nh {
            a_pow_b.push(&a_pow * &p.B);
            a_pows.push(a_pow.clone());
            a_pow = &p.A * &a_pow;
            phi.view_mut((k * n, 0), (n, n)).copy_from(&a_pow);
        }
        for k in 0..nh {
            for j in 0..=k {
                gamma.view_mut((k * n, j * m), (n, m)).copy_from(&a_pow_b[k - j]);
                lam.view_mut((k * n, j * n), (n, n)).copy_from(&a_pows[k - j]);
            }
        }
        // Weights.
        let mut qbar = DMatrix::<f64>::zeros(nh * n, nh * n);
        for k in 0..nh {
            let w = if k + 1 == nh { &terminal } else { &p.Q };
            qbar.view_mut((k * n, k * n), (n, n)).copy_from(w);
        }
        let mut rbar = DMatrix::<f64>::zeros(nh * m, nh * m);
        let mut rdbar = DMatrix::<f64>::zeros(nh * m, nh * m);
        let mut d = DMatrix::<f64>::identity(nh * m, nh * m);
        for k in 0..nh {
            rbar.view_mut((k * m, k * m), (m, m)).copy_from(&p.R);
            rdbar.view_mut((k * m, k * m), (m, m)).copy_from(&p.R_delta);
            if k > 0 {
                d.view_mut((k * m, (k - 1) * m), (m, m)).copy_from(&(-DMatrix::<f64>::identity(m, m)));
            }
        }
        let mut e = DMatrix::<f64>::zeros(nh * m, m);
        e.view_mut((0, 0), (m, m)).fill_with_identity();
        let gtq = gamma.transpose() * &qbar;
        let h = &gtq * &gamma + &rbar + d.transpose() * &rdbar * &d;
        let hessian = (&h + h.transpose()) * 1.0; // = 2 H, symmetrised
        let fx = &gtq * &phi;
        let fw = &gtq * &lam;
        let fxbar = -gtq.clone();
        let fubar = -rbar.clone();
        let fup = -(d.transpose() * &rdbar * &e);

        // Move blocking: U = T V, V the held decisions (nb blocks of m); with output bounds V ends
        // with their slack s.
        let block = p.move_block;
        let nb = nh.div_ceil(block);
        let nvu = nb * m;
        let slack = usize::from(p.output_bounds.is_some());
        let nv = nvu + slack;
        let mut t = DMatrix::<f64>::zeros(nh * m, nvu);
        for k in 0..nh {
            t.view_mut((k * m, (k / block) * m), (m, m)).fill_with_identity();
        }
        let tt = t.transpose();
        let mut h_v = DMatrix::<f64>::zeros(nv, nv);
        h_v.view_mut((0, 0), (nvu, nvu)).copy_from(&(&tt * hessian * &t));
        if let Some(o) = &p.output_bounds {
            // ½ sᵀ (2ρ) s = ρ s².
            h_v[(nvu, nvu)] = 2.0 * o.penalty;
        }
        let hessian = h_v;
        let Some(chol) = hessian.clone().cholesky() else {
            return bad("the condensed Hessian is not positive definite: R must be positive definite".into());
        };
        let hessian_inv = chol.inverse();
        // The slack has no linear term: its rows of F are zero.
        let pad = |f: DMatrix<f64>| {
            let mut g = DMatrix::<f64>::zeros(nv, f.ncols());
            g.view_mut((0, 0), (nvu, f.ncols())).copy_from(&(&tt * f));
            g
        };
        let (fx, fw, fxbar, fubar, fup) = (pad(fx), pad(fw), pad(fxbar), pad(fubar), pad(fup));
        // Constraints on V: V ≤ u_max, -V ≤ -u_min, D V ≤ du + E u_p, -D V ≤ du - E u_p (changes only
        // happen at block starts), [Γ T V ≤ …, -Γ T V ≤ …], [Ψ T V − s ≤ y_max − y_free,
        // −Ψ T V − s ≤ −y_min + y_free, −s ≤ 0].
        let mut db = DMatrix::<f64>::identity(nvu, nvu);
        for k in 1..nb {
            db.view_mut((k * m, (k - 1) * m), (m, m)).copy_from(&(-DMatrix::<f64>::identity(m, m)));
        }
        let state_rows = if p.state_bounds.is_some() { 2 * nh * n } else { 0 };
        let outputs = p.output_bounds.as_ref().map_or(0, |o| o.C.nrows());
        let output_row = 4 * nvu + state_rows;
        let output_rows = p.output_bounds.as_ref().map_or(0, |o| o.steps.len() * outputs);
        let rows = output_row + if outputs > 0 { 2 * output_rows + 1 } else { 0 };
        let mut a_con = DMatrix::<f64>::zeros(rows, nv);
        a_con.view_mut((0, 0), (nvu, nvu)).fill_with_identity();
        a_con.view_mut((nvu, 0), (nvu, nvu)).copy_from(&(-DMatrix::<f64>::identity(nvu, nvu)));
        a_con.view_mut((2 * nvu, 0), (nvu, nvu)).copy_from(&db);
        a_con.view_mut((3 * nvu, 0), (nvu, nvu)).copy_from(&(-&db));
        if p.state_bounds.is_some() {
            let gt = &gamma * &t;
            a_con.view_mut((4 * nvu, 0), (nh * n, nvu)).copy_from(&gt);
            a_con.view_mut((4 * nvu + nh * n, 0), (nh * n, nvu)).copy_from(&(-&gt));
        }
        let bounded = p.output_bounds.as_ref().map_or(0, |o| o.steps.len());
        let mut psi_x = DMatrix::<f64>::zeros(bounded * outputs, n);
        let mut psi_w = DMatrix::<f64>::zeros(bounded * outputs, nh * n);
        let mut psi_up = DMatrix::<f64>::zeros(bounded * outputs, m);
        if let Some(o) = &p.output_bounds {
            // y_k = C x_k + D u_k + D_Δ (u_k − u_j) / (k − j): x_0 itself at k = 0, row block k − 1
            // of Φ x0 + Γ U + Λ W after; u_{−1} the previous input, a parameter.
            let r = outputs;
            let mut psi_u = DMatrix::<f64>::zeros(bounded * r, nh * m);
            let mut before: Option<usize> = None;
            for (j, &k) in o.steps.iter().enumerate() {
                let span = (k as f64) - before.map_or(-1.0, |b| b as f64);
                let dd = &o.D_delta / span;
                psi_u.view_mut((j * r, k * m), (r, m)).copy_from(&(&o.D + &dd));
                match before {
                    Some(b) => psi_u.view_mut((j * r, b * m), (r, m)).copy_from(&(-&dd)),
                    None => psi_up.view_mut((j * r, 0), (r, m)).copy_from(&(-&dd)),
                }
                before = Some(k);
                if k == 0 {
                    psi_x.view_mut((0, 0), (r, n)).copy_from(&o.C);
                } else {
                    let rows_k = (k - 1) * n;
                    let cg = &o.C * gamma.view((rows_k, 0), (n, nh * m));
                    let mut blk = psi_u.view_mut((j * r, 0), (r, nh * m));
                    blk += cg;
                    psi_x.view_mut((j * r, 0), (r, n)).copy_from(&(&o.C * phi.view((rows_k, 0), (n, n))));
                    psi_w.view_mut((j * r, 0), (r, nh * n)).copy_from(&(&o.C * lam.view((rows_k, 0), (n, nh * n))));
                }
            }
            let pt = &psi_u * &t;
            let y = bounded * r;
            a_con.view_mut((output_row, 0), (y, nvu)).copy_from(&pt);
            a_con.view_mut((output_row + y, 0), (y, nvu)).copy_from(&(-&pt));
            a_con.view_mut((output_row, nvu), (2 * y + 1, 1)).fill(-1.0);
        }
        let con_hinv = &a_con * &hessian_inv;
        let con_gram = &con_hinv * a_con.transpose();
        Ok(Self {
            n,
            m,
            horizon: nh,
            block,
            blocks: nb,
            hessian,
            hessian_inv,
            fx,
            fw,
            fxbar,
            fubar,
            fup,
            a_con,
            con_hinv,
            con_gram,
            phi,
            lam,
            du_max: p.du_max.clone(),
            state_bounds: p.state_bounds.clone(),
            outputs,
            psi_x,
            psi_w,
            psi_up,
            output_row,
            terminal,
            lqr_gain: lqr.k,
            lqr_spectral_radius: lqr.closed_loop_spectral_radius,
        })
    }

    /// (n, m, N).
    pub fn dims(&self) -> (usize, usize, usize) {
        (self.n, self.m, self.horizon)
    }

    /// Number of constraint rows.
    pub fn rows(&self) -> usize {
        self.a_con.nrows()
    }

    /// Outputs per bounded step (0: no output bounds).
    pub fn outputs(&self) -> usize {
        self.outputs
    }

    /// Output limits per tick: outputs × bounded steps (the length of [`MpcParams::y_min`]).
    pub fn output_limits(&self) -> usize {
        self.psi_x.nrows()
    }

    /// Decisions of the QP that are inputs (⌈N / block⌉ m; a slack may follow them).
    fn input_decisions(&self) -> usize {
        self.blocks * self.m
    }
}

/// The parameters of one solve, deviations from the operating point. The sequences are stacked
/// over the horizon, step 0 first.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcParams {
    /// Current state estimate x̂ (n).
    pub x0: DVector<f64>,
    /// Affine terms w_0..w_{N-1} (N n): B_d d̂ plus known inputs of each step.
    pub w: DVector<f64>,
    /// Target states x̄_1..x̄_N (N n) for the predicted states x_1..x_N.
    pub x_target: DVector<f64>,
    /// Target inputs ū_0..ū_{N-1} (N m).
    pub u_target: DVector<f64>,
    /// Input applied in the previous step (m), for Δu_0.
    pub u_prev: DVector<f64>,
    /// Lower input bound (m), finite.
    pub u_min: DVector<f64>,
    /// Upper input bound (m), finite.
    pub u_max: DVector<f64>,
    /// Lower output bounds of the bounded steps, in their order (r each, finite; empty without
    /// output bounds).
    pub y_min: DVector<f64>,
    /// Upper output bounds (as `y_min`; finite, each above its lower bound).
    pub y_max: DVector<f64>,
}

impl MpcParams {
    /// Zero parameters for horizon `horizon` with the given bounds.
    pub fn zeros(n: usize, m: usize, horizon: usize, u_min: DVector<f64>, u_max: DVector<f64>) -> Self {
        Self {
            x0: DVector::zeros(n),
            w: DVector::zeros(horizon * n),
            x_target: DVector::zeros(horizon * n),
            u_target: DVector::zeros(horizon * m),
            u_prev: DVector::zeros(m),
            u_min,
            u_max,
            y_min: DVector::zeros(0),
            y_max: DVector::zeros(0),
        }
    }

    /// With `rows` output limits ([`MpcQp::output_limits`]), every bound ±`wide` to start with.
    pub fn with_outputs(mut self, rows: usize, wide: f64) -> Self {
        self.y_min = DVector::from_element(rows, -wide);
        self.y_max = DVector::from_element(rows, wide);
        self
    }

    /// Sets the same affine term and targets at every step of the horizon.
    pub fn fill_constant(&mut self, w: &DVector<f64>, x_target: &DVector<f64>, u_target: &DVector<f64>) {
        let (n, m) = (w.len(), u_target.len());
        for k in 0..self.w.len() / n {
            self.w.rows_mut(k * n, n).copy_from(w);
            self.x_target.rows_mut(k * n, n).copy_from(x_target);
            self.u_target.rows_mut(k * m, m).copy_from(u_target);
        }
    }
}

/// Where the applied input came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlanSource {
    /// The QP solved (`Solved` or `AlmostSolved`).
    Qp,
    /// The QP failed: the previous plan shifted by one step.
    ShiftedPlan,
    /// The QP failed and no plan was left: LQR clipped to the bounds.
    Lqr,
}

/// Settings of the solver (clarabel's, restricted to what the loops tune).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpcSettings {
    /// Interior-point iteration cap.
    pub max_iter: u32,
    /// Wall-time budget [s] (realtime schedule); `None` in lockstep, where results must not depend on timing.
    pub time_limit_s: Option<f64>,
    /// Absolute and relative gap tolerance.
    pub tol_gap: f64,
    /// Feasibility tolerance.
    pub tol_feas: f64,
    /// Iterative refinement of the KKT solves (clarabel's default is on; ours is off).
    pub iterative_refinement: bool,
    /// Try the unconstrained optimum U = -P⁻¹ q first and take it when it meets every bound (then
    /// it *is* the QP's optimum, to rounding: a convex QP whose unconstrained minimiser is feasible);
    /// clarabel solves only the ticks where a bound is active. Off: clarabel solves every tick.
    pub unconstrained_first: bool,
    /// On a tick whose unconstrained optimum breaks a bound, try a few passes of an active-set
    /// method first (warm from the last tick's active rows; each pass solves the QP with its working
    /// rows as equalities, drops a row whose multiplier is negative or adds the rows it breaks), and
    /// take its answer when the KKT conditions hold: then it is the QP's optimum, to rounding.
    /// clarabel solves only the ticks it does not settle. Needs `unconstrained_first`.
    pub active_set_first: bool,
}

impl Default for MpcSettings {
    fn default() -> Self {
        // Refinement off: half the solve time at the same closed-loop result on our loops
        // (measured by `cargo bench -p supervisor --bench solver`).
        Self {
            max_iter: 100,
            time_limit_s: None,
            tol_gap: 1e-8,
            tol_feas: 1e-8,
            iterative_refinement: false,
            unconstrained_first: true,
            active_set_first: true,
        }
    }
}

/// Counters of an MPC instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MpcCounters {
    /// Solves attempted (ticks).
    pub solves: u64,
    /// Ticks answered by the unconstrained optimum, which met every bound (clarabel not called; see
    /// [`MpcSettings::unconstrained_first`]).
    pub unconstrained: u64,
    /// Ticks with bounds active answered by the active-set shortcut (clarabel not called; see
    /// [`MpcSettings::active_set_first`]).
    pub active_set: u64,
    /// Solves that ended `AlmostSolved`.
    pub almost_solved: u64,
    /// Solves that failed (any other status).
    pub failures: u64,
    /// Times the shifted previous plan was used.
    pub shifted: u64,
    /// Times the clipped LQR law was used.
    pub lqr: u64,
    /// Ticks whose answer had an output bound active (with output bounds).
    pub output_bound_ticks: u64,
    /// Ticks whose answer broke an output bound (slack above 1e-9): out of reach.
    pub output_relaxed: u64,
}

/// Result of one tick; the input itself is [`MpcSolver::u0`] (kept in the solver, so that a tick
/// allocates nothing).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcOutput {
    /// Source of the input.
    pub source: PlanSource,
    /// clarabel's status.
    pub status: SolverStatus,
    /// clarabel's interior-point iterations (0: clarabel not called, the unconstrained optimum or
    /// the active-set shortcut answered).
    pub iterations: u32,
    /// Rows of A_c active at the answer of the active-set shortcut (0 otherwise).
    pub active_rows: u32,
    /// QP objective ½UᵀPU + qᵀU (without the constant).
    pub objective: f64,
}

/// A solver built once, updated each tick.
pub struct MpcSolver {
    qp: MpcQp,
    solver: DefaultSolver<f64>,
    q: Vec<f64>,
    b: Vec<f64>,
    f: DVector<f64>,
    free: DVector<f64>,
    plan: Vec<f64>,
    plan_age: usize,
    has_plan: bool,
    counters: MpcCounters,
    u0: DVector<f64>,
    dx: DVector<f64>,
    k_dx: DVector<f64>,
    unconstrained_first: bool,
    u_free: DVector<f64>,
    slack: DVector<f64>,
    active_set_first: bool,
    /// The active-set shortcut's working rows, a mask of them, the last answer's active rows, and
    /// its buffers (Cholesky factor, multipliers, A_c U of the pass): all preallocated.
    work: Vec<usize>,
    in_work: Vec<bool>,
    last_active: Vec<usize>,
    chol: Vec<f64>,
    mult: Vec<f64>,
    act: DVector<f64>,
    /// The dual active-set method's direction r (one entry per working row).
    dir: Vec<f64>,
    /// The outputs' free response (N r), and the slack of the last answer (0 without outputs).
    y_free: DVector<f64>,
    output_slack: f64,
    output_active: bool,
}

/// Whether the answer `v` (the QP's decisions) has an output row on its bound, and its slack
/// (false, 0 without output bounds). Uses `act`'s first rows; allocates nothing.
fn output_state(qp: &MpcQp, b: &[f64], v: &[f64], act: &mut DVector<f64>) -> (bool, f64) {
    if qp.outputs == 0 {
        return (false, 0.0);
    }
    let rows = 2 * qp.psi_x.nrows();
    let o = qp.output_row;
    let v = nalgebra::DVectorView::from_slice(v, v.len());
    act.rows_mut(0, rows).gemv(1.0, &qp.a_con.rows(o, rows), &v, 0.0);
    let active = (0..rows).any(|i| act[i] >= b[o + i] - 1e-9 * (1.0 + b[o + i].abs()));
    (active, v[v.len() - 1].max(0.0))
}

/// Most passes of the active-set shortcut before clarabel takes the tick.
const ACTIVE_SET_PASSES: usize = 12;
/// Most steps of the dual active-set method (output bounds only) before clarabel takes the tick.
const DUAL_ACTIVE_SET_STEPS: usize = 200;

/// In-place Cholesky factor L (S = L Lᵀ) of the k × k symmetric matrix in `a` (row-major; the lower
/// triangle is read and overwritten). False when a pivot is not clearly positive: S is singular,
/// the working rows are dependent. (Hand-written because nalgebra's factorisations own their
/// storage, and this runs on the loops' tick, which allocates nothing.)
fn cholesky_in_place(a: &mut [f64], k: usize) -> bool {
    for j in 0..k {
        let orig = a[j * k + j];
        let d = orig - (0..j).map(|p| a[j * k + p] * a[j * k + p]).sum::<f64>();
        if !d.is_finite() || d <= 1e-10 * orig.abs() {
            return false;
        }
        let l = d.sqrt();
        a[j * k + j] = l;
        for i in j + 1..k {
            let s = a[i * k + j] - (0..j).map(|p| a[i * k + p] * a[j * k + p]).sum::<f64>();
            a[i * k + j] = s / l;
        }
    }
    true
}

/// Solves L Lᵀ x = x in place with the factor of [`cholesky_in_place`].
fn cholesky_solve(l: &[f64], k: usize, x: &mut [f64]) {
    for i in 0..k {
        let s = x[i] - (0..i).map(|p| l[i * k + p] * x[p]).sum::<f64>();
        x[i] = s / l[i * k + i];
    }
    for i in (0..k).rev() {
        let s = x[i] - (i + 1..k).map(|p| l[p * k + i] * x[p]).sum::<f64>();
        x[i] = s / l[i * k + i];
    }
}

/// The plan over the horizon (`plan`, N m) from the held decisions `v` (one per block of `block` steps).
fn expand_plan(plan: &mut [f64], v: &[f64], m: usize, block: usize) {
    for (k, u) in plan.chunks_exact_mut(m).enumerate() {
        let src = (k / block) * m;
        u.copy_from_slice(&v[src..src + m]);
    }
}

fn dense_to_csc(m: &DMatrix<f64>, upper_only: bool) -> CscMatrix<f64> {
    let (mut ii, mut jj, mut vv) = (Vec::new(), Vec::new(), Vec::new());
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            if upper_only && i > j {
                continue;
            }
            let v = m[(i, j)];
            if v != 0.0 {
                ii.push(i);
                jj.push(j);
                vv.push(v);
            }
        }
    }
    CscMatrix::new_from_triplets(m.nrows(), m.ncols(), ii, jj, vv)
}

impl MpcSolver {
    /// Builds the clarabel solver once for `qp`.
    pub fn new(qp: MpcQp, settings: &MpcSettings) -> Result<Self, MpcError> {
        let s = DefaultSettings::<f64> {
            verbose: false,
            presolve_enable: false, // presolve would forbid the data updates
            max_iter: settings.max_iter,
            time_limit: settings.time_limit_s.unwrap_or(f64::INFINITY),
            tol_gap_abs: settings.tol_gap,
            tol_gap_rel: settings.tol_gap,
            tol_feas: settings.tol_feas,
            iterative_refinement_enable: settings.iterative_refinement,
            ..Default::default()
        };
        let p = dense_to_csc(&qp.hessian, true);
        let a = dense_to_csc(&qp.a_con, false);
        let nv = qp.hessian.nrows();
        let nu = qp.horizon * qp.m;
        let q = vec![0.0; nv];
        // A feasible placeholder b: unit input and rate bounds, wide state bounds.
        let mut b = vec![1.0; qp.rows()];
        for v in b.iter_mut().skip(4 * qp.input_decisions()) {
            *v = 1e6;
        }
        let cones = [SupportedConeT::NonnegativeConeT(qp.rows())];
        let mut solver =
            DefaultSolver::new(&p, &q, &a, &b, &cones, s).map_err(|e| MpcError::Solver(format!("{e:?}")))?;
        // One solve of the placeholder now: clarabel's first solve fills its timer maps (more
        // allocations, more time); after it every solve allocates the same (once, see
        // `control/tests/alloc.rs`), so a loop switched to mid-flight behaves as the others. The
        // solve starts from its own initial iterate every time, so this changes no later result.
        solver.solve();
        let n_rows = qp.rows();
        let nx = qp.horizon * qp.n;
        Ok(Self {
            solver,
            q,
            b: vec![0.0; n_rows],
            f: DVector::zeros(nv),
            free: DVector::zeros(nx),
            plan: vec![0.0; nu],
            plan_age: 0,
            has_plan: false,
            counters: MpcCounters::default(),
            u0: DVector::zeros(qp.m),
            dx: DVector::zeros(qp.n),
            k_dx: DVector::zeros(qp.m),
            unconstrained_first: settings.unconstrained_first,
            u_free: DVector::zeros(nv),
            slack: DVector::zeros(n_rows),
            active_set_first: settings.active_set_first && settings.unconstrained_first,
            work: Vec::with_capacity(nv),
            in_work: vec![false; n_rows],
            last_active: Vec::with_capacity(nv),
            chol: vec![0.0; nv * nv],
            mult: vec![0.0; nv],
            act: DVector::zeros(n_rows),
            dir: vec![0.0; nv],
            y_free: DVector::zeros(qp.psi_x.nrows()),
            output_slack: 0.0,
            output_active: false,
            qp,
        })
    }

    /// The QP data.
    pub fn qp(&self) -> &MpcQp {
        &self.qp
    }

    /// Counters so far.
    pub fn counters(&self) -> MpcCounters {
        self.counters
    }

    /// The current q and b (for independent checks of the same QP).
    pub fn qp_vectors(&self) -> (&[f64], &[f64]) {
        (&self.q, &self.b)
    }

    /// The input of the last tick (m), deviation from the operating point.
    pub fn u0(&self) -> &DVector<f64> {
        &self.u0
    }

    /// The last accepted plan U (N m), deviations.
    pub fn plan(&self) -> &[f64] {
        &self.plan
    }

    /// Whether the last tick's answer had an output bound active, and its slack (how far it broke
    /// them; 0 when they held). False and 0 without output bounds.
    pub fn output_bounds_state(&self) -> (bool, f64) {
        (self.output_active, self.output_slack)
    }

    fn note_outputs(&mut self, active: bool, slack: f64) {
        self.output_active = active;
        self.output_slack = slack;
        self.counters.output_bound_ticks += u64::from(active);
        self.counters.output_relaxed += u64::from(slack > 1e-9);
    }

    /// Forgets the plan (after a mode switch or re-initialisation).
    pub fn reset(&mut self) {
        self.has_plan = false;
        self.plan_age = 0;
    }

    fn assemble(&mut self, p: &MpcParams) {
        let qp = &self.qp;
        let (m, nh, nb) = (qp.m, qp.horizon, qp.blocks);
        let nu = nb * m;
        self.f.gemv(1.0, &qp.fx, &p.x0, 0.0);
        self.f.gemv(1.0, &qp.fw, &p.w, 1.0);
        self.f.gemv(1.0, &qp.fxbar, &p.x_target, 1.0);
        self.f.gemv(1.0, &qp.fubar, &p.u_target, 1.0);
        self.f.gemv(1.0, &qp.fup, &p.u_prev, 1.0);
        for (q, f) in self.q.iter_mut().zip(self.f.iter()) {
            *q = 2.0 * f;
        }
        for k in 0..nb {
            for i in 0..m {
                let r = k * m + i;
                self.b[r] = p.u_max[i];
                self.b[nu + r] = -p.u_min[i];
                let up = if k == 0 { p.u_prev[i] } else { 0.0 };
                self.b[2 * nu + r] = qp.du_max[i] + up;
                self.b[3 * nu + r] = qp.du_max[i] - up;
            }
        }
        if qp.outputs > 0 {
            // The free response of the outputs, then their rows and the slack's.
            let y = qp.psi_x.nrows();
            let rows = &mut self.y_free;
            rows.gemv(1.0, &qp.psi_x, &p.x0, 0.0);
            rows.gemv(1.0, &qp.psi_w, &p.w, 1.0);
            rows.gemv(1.0, &qp.psi_up, &p.u_prev, 1.0);
            let o = qp.output_row;
            for i in 0..y {
                self.b[o + i] = p.y_max[i] - rows[i];
                self.b[o + y + i] = -p.y_min[i] + rows[i];
            }
            self.b[o + 2 * y] = 0.0;
        }
        if let Some((lo, hi)) = &qp.state_bounds {
            let n = qp.n;
            self.free.gemv(1.0, &qp.phi, &p.x0, 0.0);
            self.free.gemv(1.0, &qp.lam, &p.w, 1.0);
            for k in 0..nh {
                for i in 0..n {
                    let r = k * n + i;
                    self.b[4 * nu + r] = hi[i] - self.free[r];
                    self.b[4 * nu + nh * n + r] = -lo[i] + self.free[r];
                }
            }
        }
    }

    /// Clips `u` (m) to the box and to the rate bound around `u_prev`.
    fn clip(qp: &MpcQp, u: &mut DVector<f64>, p: &MpcParams) {
        for i in 0..qp.m {
            let du = qp.du_max[i];
            let lo = p.u_min[i].max(p.u_prev[i] - du);
            let hi = p.u_max[i].min(p.u_prev[i] + du);
            u[i] = if lo <= hi { u[i].clamp(lo, hi) } else { u[i].clamp(p.u_min[i], p.u_max[i]) };
        }
    }

    /// The unconstrained optimum U = -P⁻¹ q; when it meets every row of A_c U ≤ b it is the QP's
    /// optimum and becomes the plan (true), else nothing changes (false). Allocates nothing.
    fn try_unconstrained(&mut self, p: &MpcParams) -> bool {
        for (f, q) in self.f.iter_mut().zip(&self.q) {
            *f = -q;
        }
        self.u_free.gemv(1.0, &self.qp.hessian_inv, &self.f, 0.0);
        self.slack.gemv(1.0, &self.qp.a_con, &self.u_free, 0.0);
        let feasible = self.slack.iter().zip(&self.b).all(|(a, b)| a <= b);
        if !feasible || !self.u_free.iter().all(|v| v.is_finite()) {
            return false;
        }
        expand_plan(&mut self.plan, self.u_free.as_slice(), self.qp.m, self.qp.block);
        self.plan_age = 0;
        self.has_plan = true;
        self.u0.copy_from_slice(&self.plan[..self.qp.m]);
        Self::clip(&self.qp, &mut self.u0, p);
        true
    }

    /// An active-set answer (decisions in `f`, working rows in `work`) becomes the plan, its first
    /// move (clipped) the input, and its rows the next tick's start.
    fn accept_settled(&mut self, p: &MpcParams) {
        expand_plan(&mut self.plan, self.f.as_slice(), self.qp.m, self.qp.block);
        self.plan_age = 0;
        self.has_plan = true;
        self.u0.copy_from_slice(&self.plan[..self.qp.m]);
        Self::clip(&self.qp, &mut self.u0, p);
        self.last_active.clear();
        self.last_active.extend_from_slice(&self.work);
    }

    /// The working rows start as the last answer's active rows (at most nv: more cannot be
    /// independent, and the factor's buffer holds nv × nv).
    fn start_from_last_active(&mut self, nv: usize) {
        self.in_work.fill(false);
        self.work.clear();
        for &r in self.last_active.iter().take(nv) {
            self.in_work[r] = true;
            self.work.push(r);
        }
    }

    /// The multipliers of the QP with the working rows W as equalities, from the unconstrained
    /// optimum: λ_W = (A_W P⁻¹ A_Wᵀ)⁻¹ (A_W u_free − b_W), in `mult` (and the factor in `chol`).
    /// False when the rows are dependent.
    fn working_multipliers(&mut self) -> bool {
        let k = self.work.len();
        for (i, &ri) in self.work.iter().enumerate() {
            for (j, &rj) in self.work.iter().enumerate().take(i + 1) {
                self.chol[i * k + j] = self.qp.con_gram[(ri, rj)];
            }
            self.mult[i] = self.slack[ri] - self.b[ri];
        }
        if !cholesky_in_place(&mut self.chol[..k * k], k) {
            return false;
        }
        cholesky_solve(&self.chol[..k * k], k, &mut self.mult[..k]);
        true
    }

    /// After [`Self::try_unconstrained`] failed on a finite `u_free` (its `slack` = A_c u_free): a
    /// primal-dual active-set method on the same QP, from the last answer's active rows. Each pass
    /// solves the QP with the working rows W as equalities, U = u_free − (A_W P⁻¹)ᵀ λ with
    /// (A_W P⁻¹ A_Wᵀ) λ = A_W u_free − b_W; a negative multiplier drops its row, broken rows join W.
    /// A pass that does neither has λ ≥ 0 and A_c U ≤ b: the KKT conditions of the convex QP hold
    /// and U is its optimum (true). Dependent rows, more rows than decisions, or no settlement within
    /// [`ACTIVE_SET_PASSES`]: nothing changes (false), clarabel solves. Allocates nothing.
    fn try_active_set(&mut self, p: &MpcParams) -> bool {
        if !self.u_free.iter().all(|v| v.is_finite()) {
            return false;
        }
        let (rows, nv) = (self.qp.rows(), self.u_free.len());
        let tol = |b: f64| 1e-9 * (1.0 + b.abs());
        self.start_from_last_active(nv);
        for _ in 0..ACTIVE_SET_PASSES {
            if !self.working_multipliers() {
                return false;
            }
            let qp = &self.qp;
            let k = self.work.len();
            let most_negative =
                (0..k).filter(|&i| self.mult[i] < -1e-12).min_by(|&a, &b| self.mult[a].total_cmp(&self.mult[b]));
            if let Some(i) = most_negative {
                self.in_work[self.work[i]] = false;
                self.work.remove(i);
                continue;
            }
            // A_c U for every row.
            for r in 0..rows {
                self.act[r] = self.slack[r]
                    - self.work.iter().zip(&self.mult).map(|(&ri, l)| qp.con_gram[(r, ri)] * l).sum::<f64>();
            }
            let mut added = false;
            for r in 0..rows {
                if self.in_work[r] || self.act[r] - self.b[r] <= tol(self.b[r]) {
                    continue;
                }
                if self.work.len() == nv {
                    return false;
                }
                self.in_work[r] = true;
                self.work.push(r);
                added = true;
            }
            if added {
                continue;
            }
            // Settled: U = u_free − Σ λ_i (A_c P⁻¹)_{w_i}.
            self.f.copy_from(&self.u_free);
            for (&ri, l) in self.work.iter().zip(&self.mult) {
                for j in 0..nv {
                    self.f[j] -= l * qp.con_hinv[(ri, j)];
                }
            }
            if !self.f.iter().all(|v| v.is_finite()) {
                return false;
            }
            self.accept_settled(p);
            return true;
        }
        false
    }

    /// With output bounds, in place of [`Self::try_active_set`] (whose passes cycle on the
    /// near-dependent rows the slack joins): the dual active-set method of Goldfarb and
    /// Idnani (1983) from the unconstrained optimum `u_free` (`slack` = A_c u_free), warm from
    /// the last answer's active rows (those whose multipliers stay ≥ 0 on this tick). Each step
    /// takes the most broken row p and raises its multiplier t, keeping the working rows W
    /// equalities: U −= t P⁻¹(a_pᵀ − A_Wᵀ r), λ_W −= t r, r = (A_W P⁻¹ A_Wᵀ)⁻¹ A_W P⁻¹ a_pᵀ,
    /// up to the full step that meets row p (p joins W) or the partial step at which a working
    /// multiplier reaches 0 (that row leaves). The multipliers stay ≥ 0 throughout, so when no
    /// row is broken the KKT conditions hold and U is the optimum (true). A broken row that no
    /// step can meet (infeasible), dependent rows, or no settlement within
    /// [`DUAL_ACTIVE_SET_STEPS`]: false, clarabel solves. Allocates nothing.
    fn try_dual_active_set(&mut self, p: &MpcParams) -> bool {
        if self.qp.outputs == 0 || !self.u_free.iter().all(|v| v.is_finite()) {
            return false;
        }
        let (rows, nv) = (self.qp.rows(), self.u_free.len());
        let tol = |b: f64| 1e-9 * (1.0 + b.abs());
        // Warm start: the last answer's active rows with their multipliers on this tick; a
        // negative one leaves, until all are ≥ 0 (a start the method may take: U the optimum on W,
        // its multipliers feasible).
        self.start_from_last_active(nv);
        loop {
            let k = self.work.len();
            if k == 0 {
                break;
            }
            if !self.working_multipliers() {
                // Dependent rows: start cold.
                for &r in &self.work {
                    self.in_work[r] = false;
                }
                self.work.clear();
                break;
            }
            match (0..k).filter(|&i| self.mult[i] < 0.0).min_by(|&a, &b| self.mult[a].total_cmp(&self.mult[b])) {
                Some(i) => {
                    self.in_work[self.work[i]] = false;
                    self.work.remove(i);
                }
                None => break,
            }
        }
        let qp = &self.qp;
        // U = u_free − Σ λ_i (A_c P⁻¹)_{w_i}, and A_c U for every row.
        self.f.copy_from(&self.u_free);
        self.act.copy_from(&self.slack);
        for (i, &ri) in self.work.iter().enumerate() {
            let l = self.mult[i];
            for j in 0..nv {
                self.f[j] -= l * qp.con_hinv[(ri, j)];
            }
            for r in 0..rows {
                self.act[r] -= l * qp.con_gram[(r, ri)];
            }
        }
        let mut entering: Option<(usize, f64)> = None;
        for _ in 0..DUAL_ACTIVE_SET_STEPS {
            let (pr, lam_p) = match entering {
                Some(e) => e,
                None => {
                    let worst = (0..rows)
                        .filter(|&r| !self.in_work[r] && self.act[r] - self.b[r] > tol(self.b[r]))
                        .max_by(|&a, &b| (self.act[a] - self.b[a]).total_cmp(&(self.act[b] - self.b[b])));
                    match worst {
                        Some(r) => (r, 0.0),
                        None => {
                            // Settled: check A_c U ≤ b afresh, then U is the plan.
                            self.act.gemv(1.0, &qp.a_con, &self.f, 0.0);
                            if (0..rows).any(|r| self.act[r] - self.b[r] > tol(self.b[r]))
                                || !self.f.iter().all(|v| v.is_finite())
                            {
                                return false;
                            }
                            self.accept_settled(p);
                            return true;
                        }
                    }
                }
            };
            // r = G_W⁻¹ g_Wp (in `dir`), with G_W = A_W P⁻¹ A_Wᵀ factored afresh.
            let k = self.work.len();
            for (i, &ri) in self.work.iter().enumerate() {
                for (j, &rj) in self.work.iter().enumerate().take(i + 1) {
                    self.chol[i * k + j] = qp.con_gram[(ri, rj)];
                }
                self.dir[i] = qp.con_gram[(ri, pr)];
            }
            if k > 0 {
                if !cholesky_in_place(&mut self.chol[..k * k], k) {
                    return false;
                }
                cholesky_solve(&self.chol[..k * k], k, &mut self.dir[..k]);
            }
            let gpp = qp.con_gram[(pr, pr)];
            let apz = gpp - (0..k).map(|i| self.dir[i] * qp.con_gram[(self.work[i], pr)]).sum::<f64>();
            let violation = self.act[pr] - self.b[pr];
            let t_full = if apz > 1e-12 * gpp.max(1e-300) { violation / apz } else { f64::INFINITY };
            let blocking = (0..k)
                .filter(|&i| self.dir[i] > 1e-14)
                .map(|i| (i, self.mult[i] / self.dir[i]))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let t_part = blocking.map_or(f64::INFINITY, |(_, t)| t);
            let t = t_full.min(t_part);
            if !t.is_finite() {
                return false;
            }
            for r in 0..rows {
                let d =
                    qp.con_gram[(r, pr)] - (0..k).map(|i| self.dir[i] * qp.con_gram[(r, self.work[i])]).sum::<f64>();
                self.act[r] -= t * d;
            }
            for j in 0..nv {
                let d =
                    qp.con_hinv[(pr, j)] - (0..k).map(|i| self.dir[i] * qp.con_hinv[(self.work[i], j)]).sum::<f64>();
                self.f[j] -= t * d;
            }
            for i in 0..k {
                self.mult[i] -= t * self.dir[i];
            }
            let lam_p = lam_p + t;
            if t_full <= t_part {
                if k == nv {
                    return false;
                }
                self.in_work[pr] = true;
                self.work.push(pr);
                self.mult[k] = lam_p;
                entering = None;
            } else {
                let (i, _) = blocking.expect("a partial step has a blocking row");
                self.in_work[self.work[i]] = false;
                self.work.remove(i);
                // Keep the multipliers aligned with the working rows.
                for j in i..k - 1 {
                    self.mult[j] = self.mult[j + 1];
                }
                entering = Some((pr, lam_p));
            }
        }
        false
    }

    /// One tick: updates q and b, solves, and falls back when the solve fails. Allocates nothing
    /// itself; clarabel's solve allocates once (its timers, see `control/tests/alloc.rs`).
    pub fn solve(&mut self, p: &MpcParams) -> Result<MpcOutput, MpcError> {
        self.assemble(p);
        if self.unconstrained_first && self.try_unconstrained(p) {
            self.counters.solves += 1;
            self.counters.unconstrained += 1;
            self.last_active.clear();
            let (active, slack) = output_state(&self.qp, &self.b, self.u_free.as_slice(), &mut self.act);
            self.note_outputs(active, slack);
            let objective = 0.5 * self.u_free.iter().zip(&self.q).map(|(u, q)| u * q).sum::<f64>();
            let (source, status) = (PlanSource::Qp, SolverStatus::Solved);
            return Ok(MpcOutput { source, status, iterations: 0, active_rows: 0, objective });
        }
        // With output bounds the primal-dual passes cycle on the rows the slack joins (measured on
        // ltoh: 20 of 1000 ticks unsettled after 60 passes); the dual method settles them all.
        let settled = self.active_set_first
            && if self.qp.outputs == 0 { self.try_active_set(p) } else { self.try_dual_active_set(p) };
        if settled {
            self.counters.solves += 1;
            self.counters.active_set += 1;
            let (active, slack) = output_state(&self.qp, &self.b, self.f.as_slice(), &mut self.act);
            self.note_outputs(active, slack);
            // ½UᵀPU + qᵀU of the plan's decisions (in `f`).
            self.u_free.gemv(1.0, &self.qp.hessian, &self.f, 0.0);
            let objective =
                self.f.iter().zip(self.u_free.iter().zip(&self.q)).map(|(u, (pu, q))| u * (0.5 * pu + q)).sum();
            let active_rows = self.work.len() as u32;
            let (source, status) = (PlanSource::Qp, SolverStatus::Solved);
            return Ok(MpcOutput { source, status, iterations: 0, active_rows, objective });
        }
        self.solver.update_q(&self.q).map_err(|e| MpcError::Solver(format!("update_q: {e:?}")))?;
        self.solver.update_b(&self.b).map_err(|e| MpcError::Solver(format!("update_b: {e:?}")))?;
        self.solver.solve();
        self.counters.solves += 1;
        let sol = &self.solver.solution;
        let status = sol.status;
        let iterations = sol.iterations;
        let accepted = match status {
            SolverStatus::Solved => true,
            SolverStatus::AlmostSolved => {
                self.counters.almost_solved += 1;
                true
            }
            SolverStatus::Unsolved
            | SolverStatus::PrimalInfeasible
            | SolverStatus::DualInfeasible
            | SolverStatus::AlmostPrimalInfeasible
            | SolverStatus::AlmostDualInfeasible
            | SolverStatus::MaxIterations
            | SolverStatus::MaxTime
            | SolverStatus::NumericalError
            | SolverStatus::InsufficientProgress
            | SolverStatus::CallbackTerminated => false,
        };
        let m = self.qp.m;
        let nh = self.qp.horizon;
        let u0 = &mut self.u0;
        let source;
        if accepted && sol.x.iter().all(|v| v.is_finite()) {
            expand_plan(&mut self.plan, &sol.x, m, self.qp.block);
            self.plan_age = 0;
            self.has_plan = true;
            u0.copy_from_slice(&self.plan[..m]);
            // An interior-point optimum meets the bounds to the feasibility tolerance (~1e-8):
            // project the applied move onto them so the actuators never see a violation.
            Self::clip(&self.qp, u0, p);
            source = PlanSource::Qp;
            let (active, slack) = output_state(&self.qp, &self.b, &sol.x, &mut self.act);
            self.output_active = active;
            self.output_slack = slack;
            self.counters.output_bound_ticks += u64::from(active);
            self.counters.output_relaxed += u64::from(slack > 1e-9);
            // Its rows with a clearly positive multiplier start the next tick's active-set passes.
            self.last_active.clear();
            let most = self.u_free.len();
            for (r, z) in sol.z.iter().enumerate() {
                if *z > 1e-6 && self.last_active.len() < most {
                    self.last_active.push(r);
                }
            }
        } else {
            self.counters.failures += 1;
            self.output_active = false;
            self.output_slack = 0.0;
            if self.has_plan && self.plan_age + 1 < nh {
                self.plan_age += 1;
                let k = self.plan_age;
                u0.copy_from_slice(&self.plan[k * m..(k + 1) * m]);
                self.counters.shifted += 1;
                source = PlanSource::ShiftedPlan;
            } else {
                self.has_plan = false;
                let n = self.qp.n;
                // u0 = ū_0 - K (x0 - x̄_0), in preallocated buffers.
                for i in 0..n {
                    self.dx[i] = p.x0[i] - p.x_target[i];
                }
                self.k_dx.gemv(1.0, &self.qp.lqr_gain, &self.dx, 0.0);
                for i in 0..m {
                    u0[i] = p.u_target[i] - self.k_dx[i];
                }
                self.counters.lqr += 1;
                source = PlanSource::Lqr;
            }
            Self::clip(&self.qp, u0, p);
        }
        Ok(MpcOutput { source, status, iterations, active_rows: 0, objective: self.solver.solution.obj_val })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kkt_residuals(s: &MpcSolver) -> (f64, f64, f64) {
        // Stationarity P U + q + A_cᵀ z = 0, primal A_c U ≤ b, complementarity z ∘ (b - A_c U) = 0.
        let sol = &s.solver.solution;
        let u = DVector::from_column_slice(&sol.x);
        let z = DVector::from_column_slice(&sol.z);
        let q = DVector::from_column_slice(&s.q);
        let b = DVector::from_column_slice(&s.b);
        let stat = (&s.qp.hessian * &u + &q + s.qp.a_con.transpose() * &z).norm();
        let slack = &b - &s.qp.a_con * &u;
        let primal = slack.iter().map(|v| (-v).max(0.0)).fold(0.0, f64::max);
        let comp = slack.iter().zip(z.iter()).map(|(s, z)| (s * z).abs()).fold(0.0, f64::max);
        (stat, primal, comp)
    }

    #[test]
    fn solution_satisfies_the_kkt_conditions_with_active_bounds() {
        let qp = MpcQp::condense(&MpcProblem::double_integrator(20)).unwrap();
        let mut s = MpcSolver::new(qp, &MpcSettings::default()).unwrap();
        let mut p = MpcParams::zeros(2, 1, 20, DVector::from_element(1, -1.0), DVector::from_element(1, 1.0));
        p.x0 = DVector::from_vec(vec![5.0, 0.0]); // far away: input and rate bounds active
        let out = s.solve(&p).unwrap();
        assert_eq!(out.source, PlanSource::Qp);
        assert!(s.u0()[0] <= -0.5 + 1e-7, "rate-limited first move, got {}", s.u0()[0]);
        let (stat, primal, comp) = kkt_residuals(&s);
        assert!(stat < 1e-6 && primal < 1e-9 && comp < 1e-6, "KKT {stat:.2e} {primal:.2e} {comp:.2e}");
        let plan = s.plan();
        for (k, u) in plan.iter().enumerate() {
            assert!(*u >= -1.0 - 1e-9 && *u <= 1.0 + 1e-9);
            let prev = if k == 0 { 0.0 } else { plan[k - 1] };
            assert!((u - prev).abs() <= 0.5 + 1e-9);
        }
    }

    #[test]
    fn the_unconstrained_shortcut_answers_exactly_the_ticks_it_can_and_as_clarabel_does() {
        // Same QPs, one solver taking the unconstrained optimum when it meets the bounds, one calling
        // clarabel every tick: the plans agree to clarabel's tolerance, and the shortcut is taken on
        // exactly the ticks where no bound is active at clarabel's optimum.
        let mut prob = MpcProblem::double_integrator(12);
        prob.state_bounds = Some((DVector::from_vec(vec![-3.0, -2.0]), DVector::from_vec(vec![3.0, 2.0])));
        prob.move_block = 2;
        let qp = MpcQp::condense(&prob).unwrap();
        let off = MpcSettings { unconstrained_first: false, ..Default::default() };
        let unconstrained_only = MpcSettings { active_set_first: false, ..Default::default() };
        let mut fast = MpcSolver::new(qp.clone(), &unconstrained_only).unwrap();
        let mut slow = MpcSolver::new(qp, &off).unwrap();
        let mut p = MpcParams::zeros(2, 1, 12, DVector::from_element(1, -1.0), DVector::from_element(1, 1.0));
        let (mut taken, mut solved) = (0, 0);
        for k in 0..60 {
            let t = k as f64;
            // Every third tick far out (bounds active), the others near the target.
            let amp = if k % 3 == 0 { 1.0 } else { 0.05 };
            p.x0 = DVector::from_vec(vec![2.0 * amp * (0.37 * t).sin(), amp * (0.23 * t).cos()]);
            p.u_prev[0] = 0.6 * amp * (0.51 * t).sin();
            p.x_target.fill(0.2 * (0.11 * t).cos());
            let a = fast.solve(&p).unwrap();
            let b = slow.solve(&p).unwrap();
            assert_eq!(a.source, b.source, "tick {k}");
            if b.source != PlanSource::Qp {
                continue; // infeasible: both fall back alike
            }
            let gap = fast.plan().iter().zip(slow.plan()).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
            assert!(gap < 1e-5, "tick {k}: plans differ by {gap:.2e}");
            assert!((a.objective - b.objective).abs() < 1e-6 * (1.0 + b.objective.abs()), "tick {k}: {a:?} {b:?}");
            // Active at clarabel's optimum: a row within 1e-6 of its bound.
            let u = DVector::from_column_slice(&slow.solver.solution.x);
            let slack = DVector::from_column_slice(&slow.b) - &slow.qp.a_con * &u;
            let active = slack.iter().any(|v| *v < 1e-6);
            if a.iterations == 0 {
                taken += 1;
                assert!(!active, "tick {k}: the shortcut was taken with a bound active");
            } else {
                solved += 1;
                assert!(active, "tick {k}: clarabel was called with no bound active");
            }
        }
        assert!(taken > 5 && solved > 5, "both paths ran: {taken} shortcuts, {solved} clarabel solves");
        assert_eq!(fast.counters().unconstrained, taken);
        assert_eq!((fast.counters().solves, slow.counters().unconstrained), (60, 0));
    }

    #[test]
    fn the_active_set_shortcut_settles_the_ticks_with_bounds_active_at_clarabels_optimum() {
        // The same QPs, with input, rate and state bounds active on many ticks and held for runs of
        // ticks (as a loop on an actuator's limit): one solver with both shortcuts, one calling
        // clarabel every tick. Where the shortcut answers, its plan is clarabel's optimum to
        // clarabel's tolerance and meets every bound; it answers most of the ticks with bounds active.
        for (horizon, block, state_bounds) in [(12, 1, false), (12, 2, true), (20, 1, true)] {
            let mut prob = MpcProblem::double_integrator(horizon);
            prob.move_block = block;
            if state_bounds {
                prob.state_bounds = Some((DVector::from_vec(vec![-3.0, -2.0]), DVector::from_vec(vec![3.0, 2.0])));
            }
            let qp = MpcQp::condense(&prob).unwrap();
            let off = MpcSettings { unconstrained_first: false, ..Default::default() };
            let mut fast = MpcSolver::new(qp.clone(), &MpcSettings::default()).unwrap();
            let mut slow = MpcSolver::new(qp, &off).unwrap();
            let mut p = MpcParams::zeros(2, 1, horizon, DVector::from_element(1, -1.0), DVector::from_element(1, 1.0));
            let (mut shortcut, mut active_ticks) = (0, 0);
            for k in 0..90 {
                let t = k as f64;
                // Runs of ten ticks far out (bounds active), then ten near the target.
                let amp = if (k / 10) % 2 == 0 { 1.0 } else { 0.05 };
                p.x0 = DVector::from_vec(vec![2.0 * amp * (0.07 * t).sin() + amp, 0.5 * amp * (0.05 * t).cos()]);
                p.u_prev[0] = fast.u0()[0];
                p.x_target.fill(0.2 * (0.11 * t).cos());
                let a = fast.solve(&p).unwrap();
                let b = slow.solve(&p).unwrap();
                assert_eq!(a.source, b.source, "tick {k}");
                if b.source != PlanSource::Qp {
                    continue;
                }
                let gap = fast.plan().iter().zip(slow.plan()).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                // (clarabel stops at its gap tolerance, 1e-8: where the objective is flat in some
                // direction its plan may sit 1e-5 from the exact optimum the shortcut computes.)
                assert!(gap < 1e-4, "N {horizon} tick {k}: plans differ by {gap:.2e} ({a:?})");
                assert!((a.objective - b.objective).abs() < 1e-6 * (1.0 + b.objective.abs()), "tick {k}: {a:?} {b:?}");
                let u = DVector::from_column_slice(&slow.solver.solution.x);
                let slack = DVector::from_column_slice(&slow.b) - &slow.qp.a_con * &u;
                if slack.iter().any(|v| *v < 1e-6) {
                    active_ticks += 1;
                    if a.active_rows > 0 {
                        shortcut += 1;
                        assert_eq!(a.iterations, 0, "tick {k}: the shortcut answered, clarabel was not called");
                        // The plan (not only the applied move) meets every bound.
                        let v = DVector::from_fn(fast.qp.blocks, |i, _| fast.plan()[i * block]);
                        let viol = (&fast.qp.a_con * &v - DVector::from_column_slice(&fast.b)).max();
                        assert!(viol < 1e-8, "tick {k}: the shortcut's plan breaks a bound by {viol:.2e}");
                    }
                }
            }
            let c = fast.counters();
            assert_eq!(c.active_set, shortcut, "N {horizon}");
            assert!(
                active_ticks > 20 && shortcut * 10 >= active_ticks * 7,
                "N {horizon}: {shortcut} of {active_ticks}"
            );
        }
        // A factor of dependent rows is refused: the shortcut leaves such a tick to clarabel.
        let mut s = vec![1.0, 1.0, 1.0, 1.0];
        assert!(!cholesky_in_place(&mut s, 2));
        let mut s = vec![4.0, 0.0, 2.0, 3.0];
        assert!(cholesky_in_place(&mut s, 2));
        let mut x = vec![2.0, 1.0];
        cholesky_solve(&s, 2, &mut x);
        assert!((4.0 * x[0] + 2.0 * x[1] - 2.0).abs() < 1e-12 && (2.0 * x[0] + 3.0 * x[1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn unconstrained_solution_equals_the_lqr_law_with_a_lqr_terminal_cost() {
        // With R_Δ = 0, no active bound and P = DARE, the first move of any horizon is the LQR move.
        let mut prob = MpcProblem::double_integrator(5);
        prob.R_delta = DMatrix::zeros(1, 1);
        prob.du_max = DVector::from_element(1, 100.0);
        let qp = MpcQp::condense(&prob).unwrap();
        let k = qp.lqr_gain.clone();
        let mut s = MpcSolver::new(qp, &MpcSettings::default()).unwrap();
        let mut p = MpcParams::zeros(2, 1, 5, DVector::from_element(1, -100.0), DVector::from_element(1, 100.0));
        p.x0 = DVector::from_vec(vec![0.3, -0.2]);
        s.solve(&p).unwrap();
        let lqr = -(&k * &p.x0)[0];
        assert!((s.u0()[0] - lqr).abs() < 1e-6, "MPC {} vs LQR {lqr}", s.u0()[0]);
    }

    #[test]
    fn an_infeasible_state_bound_falls_back_to_the_shifted_plan_then_lqr() {
        let mut prob = MpcProblem::double_integrator(4);
        prob.state_bounds = Some((DVector::from_vec(vec![-1.0, -1.0]), DVector::from_vec(vec![1.0, 1.0])));
        let qp = MpcQp::condense(&prob).unwrap();
        let mut s = MpcSolver::new(qp, &MpcSettings::default()).unwrap();
        let mut p = MpcParams::zeros(2, 1, 4, DVector::from_element(1, -1.0), DVector::from_element(1, 1.0));
        p.x0 = DVector::from_vec(vec![0.5, 0.0]);
        assert_eq!(s.solve(&p).unwrap().source, PlanSource::Qp);
        // Velocity far outside its bound: no input can bring x_1 back inside, the QP is infeasible.
        p.x0 = DVector::from_vec(vec![0.5, 5.0]);
        let sources: Vec<PlanSource> = (0..5).map(|_| s.solve(&p).unwrap().source).collect();
        assert_eq!(
            sources,
            vec![
                PlanSource::ShiftedPlan,
                PlanSource::ShiftedPlan,
                PlanSource::ShiftedPlan,
                PlanSource::Lqr,
                PlanSource::Lqr
            ]
        );
        let c = s.counters();
        assert_eq!((c.failures, c.shifted, c.lqr), (5, 3, 2));
        // The fallback respects the bounds too.
        s.solve(&p).unwrap();
        assert!(s.u0()[0].abs() <= 0.5 + 1e-12);
    }

    #[test]
    fn a_previewed_disturbance_moves_the_plan_before_it_arrives() {
        // A push w that starts at step 10: with preview the optimal plan already reacts at step 0.
        let prob = MpcProblem::double_integrator(20);
        let qp = MpcQp::condense(&prob).unwrap();
        // clarabel on every tick, so that its KKT residuals can be read; the shortcut must agree.
        let off = MpcSettings { unconstrained_first: false, ..Default::default() };
        let mut s = MpcSolver::new(qp.clone(), &off).unwrap();
        let mut fast = MpcSolver::new(qp, &MpcSettings::default()).unwrap();
        let mut p = MpcParams::zeros(2, 1, 20, DVector::from_element(1, -1.0), DVector::from_element(1, 1.0));
        s.solve(&p).unwrap();
        assert!(s.u0()[0].abs() < 1e-7);
        for k in 10..20 {
            p.w[2 * k + 1] = 0.01; // velocity push
        }
        s.solve(&p).unwrap();
        assert!(s.u0()[0].abs() > 1e-3, "the plan should react ahead of the push: {}", s.u0()[0]);
        assert_eq!(fast.solve(&p).unwrap().iterations, 0, "no bound is active: the shortcut answers");
        assert!((fast.u0()[0] - s.u0()[0]).abs() < 1e-7, "shortcut {} vs clarabel {}", fast.u0()[0], s.u0()[0]);
        // And it is the optimum of the previewed problem: the KKT conditions hold.
        let (stat, primal, comp) = kkt_residuals(&s);
        assert!(stat < 1e-6 && primal < 1e-9 && comp < 1e-6, "KKT {stat:.2e} {primal:.2e} {comp:.2e}");
    }

    #[test]
    fn move_blocking_holds_each_decision_and_keeps_the_bounds() {
        let mut prob = MpcProblem::double_integrator(20);
        prob.move_block = 3;
        let qp = MpcQp::condense(&prob).unwrap();
        assert_eq!(qp.hessian.nrows(), 7); // ⌈20 / 3⌉ blocks of one input
        let mut s = MpcSolver::new(qp, &MpcSettings::default()).unwrap();
        let mut p = MpcParams::zeros(2, 1, 20, DVector::from_element(1, -1.0), DVector::from_element(1, 1.0));
        p.x0 = DVector::from_vec(vec![5.0, 0.0]);
        assert_eq!(s.solve(&p).unwrap().source, PlanSource::Qp);
        let plan = s.plan().to_vec();
        for k in 0..20 {
            assert_eq!(plan[k], plan[(k / 3) * 3], "step {k} is not held");
            assert!(plan[k].abs() <= 1.0 + 1e-9);
        }
        let (stat, primal, comp) = kkt_residuals(&s);
        assert!(stat < 1e-6 && primal < 1e-9 && comp < 1e-6, "KKT {stat:.2e} {primal:.2e} {comp:.2e}");
    }

    #[test]
    fn an_output_of_the_inputs_change_bounds_the_mean_move_between_bounded_steps() {
        // y_k = 10 (u_k − u_j) / (k − j) on every third step, |y| ≤ 1: the plan moves at most 0.1
        // per step on average between bounded steps, from the previous input 0.2 on.
        let nh = 12;
        let mut prob = MpcProblem::double_integrator(nh);
        let steps: Vec<usize> = (0..nh).step_by(3).collect();
        prob.output_bounds = Some(OutputBounds {
            C: DMatrix::zeros(1, 2),
            D: DMatrix::zeros(1, 1),
            D_delta: DMatrix::from_element(1, 1, 10.0),
            penalty: 1e6,
            steps: steps.clone(),
        });
        let qp = MpcQp::condense(&prob).unwrap();
        let off = MpcSettings { unconstrained_first: false, ..Default::default() };
        for settings in [MpcSettings::default(), off] {
            let mut s = MpcSolver::new(qp.clone(), &settings).unwrap();
            let bounds = (DVector::from_element(1, -1.0), DVector::from_element(1, 1.0));
            let mut p = MpcParams::zeros(2, 1, nh, bounds.0, bounds.1).with_outputs(steps.len(), 1.0);
            p.x0 = DVector::from_vec(vec![5.0, 0.0]);
            p.u_prev[0] = 0.2;
            s.solve(&p).unwrap();
            let (active, slack) = s.output_bounds_state();
            assert!(active && slack < 1e-3, "active {active}, slack {slack}");
            let plan = s.plan();
            assert!((plan[0] - 0.2).abs() <= 0.1 + 1e-3, "first move {} from 0.2", plan[0]);
            assert!(plan[0] < 0.2 - 0.09, "the plan pushes back at its bound: {}", plan[0]);
            for w in steps.windows(2) {
                let mean = (plan[w[1]] - plan[w[0]]) / (w[1] - w[0]) as f64;
                assert!(mean.abs() <= 0.1 + 1e-3, "steps {w:?}: mean move {mean}");
            }
        }
    }

    #[test]
    fn output_bounds_hold_where_they_can_and_bend_by_the_least_where_they_cannot() {
        // Position 5 m out: the unconstrained plan comes back faster than the 0.3 m/s the
        // velocity output y = [0 1] x is bounded to at every step.
        let nh = 20;
        let mut prob = MpcProblem::double_integrator(nh);
        prob.output_bounds = Some(OutputBounds {
            C: DMatrix::from_row_slice(1, 2, &[0.0, 1.0]),
            D: DMatrix::zeros(1, 1),
            D_delta: DMatrix::zeros(1, 1),
            penalty: 1e6,
            steps: (0..nh).collect(),
        });
        let qp = MpcQp::condense(&prob).unwrap();
        assert_eq!(qp.output_limits(), nh);
        let mut fast = MpcSolver::new(qp.clone(), &MpcSettings::default()).unwrap();
        let off = MpcSettings { unconstrained_first: false, ..Default::default() };
        let mut slow = MpcSolver::new(qp, &off).unwrap();
        let bounds = (DVector::from_element(1, -1.0), DVector::from_element(1, 1.0));
        let mut p = MpcParams::zeros(2, 1, nh, bounds.0, bounds.1).with_outputs(nh, 0.3);
        p.x0 = DVector::from_vec(vec![5.0, 0.0]);
        let out = fast.solve(&p).unwrap();
        assert_eq!((out.source, out.iterations), (PlanSource::Qp, 0), "the dual active set answers");
        let (active, slack) = fast.output_bounds_state();
        assert!(active && slack < 1e-3, "active {active}, slack {slack}");
        assert!(slow.solve(&p).unwrap().iterations > 0);
        // x_1..x_{N−1} (the rows bound y_0..y_{N−1}; x_N is the terminal cost's).
        let velocities = |plan: &[f64], x0: &DVector<f64>| {
            let (mut x, mut v) = (x0.clone(), vec![]);
            for u in &plan[..plan.len() - 1] {
                x = &prob.A * &x + &prob.B * *u;
                v.push(x[1]);
            }
            v
        };
        for (k, v) in velocities(fast.plan(), &p.x0).iter().enumerate() {
            assert!(v.abs() <= 0.3 + slack + 1e-9, "step {k}: velocity {v}");
        }
        for (a, b) in fast.plan().iter().zip(slow.plan()) {
            assert!((a - b).abs() < 1e-5, "dual active set {a} vs clarabel {b}");
        }
        // Already at 2 m/s: step 0's output is x0's own velocity, out of reach of any input. The
        // QP stays feasible, breaks the bound by about that much and by no more later on.
        p.x0 = DVector::from_vec(vec![5.0, 2.0]);
        let out = fast.solve(&p).unwrap();
        assert_eq!(out.source, PlanSource::Qp);
        let (_, slack) = fast.output_bounds_state();
        assert!((slack - 1.7).abs() < 1e-3, "slack {slack}");
        for v in velocities(fast.plan(), &p.x0) {
            assert!(v.abs() <= 0.3 + slack + 1e-9, "velocity {v}");
        }
        let c = fast.counters();
        assert_eq!((c.failures, c.output_bound_ticks, c.output_relaxed), (0, 2, 2));
    }

    #[test]
    fn invalid_problems_are_refused_with_the_offending_value() {
        let mut prob = MpcProblem::double_integrator(10);
        prob.du_max = DVector::from_element(1, f64::NAN);
        let e = MpcQp::condense(&prob).unwrap_err().to_string();
        assert!(e.contains("du_max[0] = NaN"), "{e}");
        let mut prob = MpcProblem::double_integrator(0);
        prob.horizon = 0;
        assert!(MpcQp::condense(&prob).unwrap_err().to_string().contains("horizon = 0"));
    }
}
