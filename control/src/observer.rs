//! Disturbance-augmented model and its steady-state Kalman observer (the offset-free observer).
//!
//! $x^+ = A x + B u + B_d d,\; d^+ = d,\; y = C x + C_d d$. The augmented pair is detectable iff
//! $\operatorname{rank}\begin{bmatrix} A - I & B_d \\ C & C_d \end{bmatrix} = n + n_d$ (and (A, C) detectable).
//! The gain comes from the filter DARE on $(A_a^T, C_a^T, W, V)$:
//! prior covariance P, filter gain $M = P C_a^T (C_a P C_a^T + V)^{-1}$,
//! update $\hat z_{k|k} = \hat z_{k|k-1} + M (y_k - C_a \hat z_{k|k-1})$, predict $\hat z_{k+1|k} = A_a \hat z_{k|k} + B_a u_k$.
#![allow(non_snake_case)]

use nalgebra::{DMatrix, DVector};

use crate::dare::{DareError, dare};
use crate::linalg::{LinalgError, spectral_radius};

/// A discrete linear model with additive disturbances.
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentedModel {
    /// State transition (n × n).
    pub A: DMatrix<f64>,
    /// Input matrix (n × m).
    pub B: DMatrix<f64>,
    /// Disturbance input (n × n_d).
    pub Bd: DMatrix<f64>,
    /// Output matrix (p × n).
    pub C: DMatrix<f64>,
    /// Output disturbance (p × n_d).
    pub Cd: DMatrix<f64>,
    /// Known exogenous input (n × n_k; n × 0 when there is none).
    pub Bk: DMatrix<f64>,
}

/// Why an observer could not be designed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ObserverError {
    /// The disturbance model is not detectable.
    #[error(
        "{what}: the disturbance-augmented model is not detectable: rank [[A - I, Bd], [C, Cd]] = {rank}, needs n + n_d = {needed}"
    )]
    NotDetectable {
        /// Which model (mode, loop).
        what: String,
        /// Rank found.
        rank: usize,
        /// Rank needed.
        needed: usize,
    },
    /// Shapes do not agree.
    #[error("{what}: inconsistent model dimensions ({detail})")]
    Shape {
        /// Which model.
        what: String,
        /// What does not fit.
        detail: String,
    },
    /// The filter Riccati equation failed.
    #[error("{what}: filter DARE: {source}")]
    Dare {
        /// Which model.
        what: String,
        /// The DARE failure.
        source: DareError,
    },
    /// A rank test or an eigenvalue computation gave no answer (non-finite model, no convergence).
    #[error("{what}: {source}")]
    Linalg {
        /// Which model.
        what: String,
        /// The failure.
        source: LinalgError,
    },
    /// The resulting error dynamics are not stable.
    #[error("{what}: observer error dynamics have spectral radius {rho:.6} >= 1")]
    Unstable {
        /// Which model.
        what: String,
        /// Spectral radius of A_a (I - M C_a).
        rho: f64,
    },
}

impl AugmentedModel {
    /// (n, m, n_d, p).
    pub fn dims(&self) -> (usize, usize, usize, usize) {
        (self.A.nrows(), self.B.ncols(), self.Bd.ncols(), self.C.nrows())
    }

    fn check(&self, what: &str) -> Result<(), ObserverError> {
        let (n, _, nd, p) = self.dims();
        let ok = self.A.ncols() == n
            && self.B.nrows() == n
            && self.Bd.nrows() == n
            && self.C.ncols() == n
            && self.Cd.shape() == (p, nd)
            && self.Bk.nrows() == n;
        if ok {
            Ok(())
        } else {
            Err(ObserverError::Shape {
                what: what.into(),
                detail: format!(
                    "A {:?}, B {:?}, Bd {:?}, C {:?}, Cd {:?}, Bk {:?}",
                    self.A.shape(),
                    self.B.shape(),
                    self.Bd.shape(),
                    self.C.shape(),
                    self.Cd.shape(),
                    self.Bk.shape()
                ),
            })
        }
    }

    /// rank [[A - I, B_d], [C, C_d]] (SVD, singular values above 1e-9 of the largest); an error
    /// when the model is not finite or the SVD does not converge within its cap.
    pub fn detectability_rank(&self) -> Result<usize, LinalgError> {
        let (n, _, nd, p) = self.dims();
        let mut m = DMatrix::<f64>::zeros(n + p, n + nd);
        m.view_mut((0, 0), (n, n)).copy_from(&(&self.A - DMatrix::identity(n, n)));
        m.view_mut((0, n), (n, nd)).copy_from(&self.Bd);
        m.view_mut((n, 0), (p, n)).copy_from(&self.C);
        m.view_mut((n, n), (p, nd)).copy_from(&self.Cd);
        crate::linalg::rank(&m, 1e-9)
    }

    /// The augmented matrices (A_a, B_a, C_a) on z = [x; d].
    pub fn augmented(&self) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
        let (n, m, nd, p) = self.dims();
        let mut aa = DMatrix::<f64>::identity(n + nd, n + nd);
        aa.view_mut((0, 0), (n, n)).copy_from(&self.A);
        aa.view_mut((0, n), (n, nd)).copy_from(&self.Bd);
        let mut ba = DMatrix::<f64>::zeros(n + nd, m);
        ba.view_mut((0, 0), (n, m)).copy_from(&self.B);
        let mut ca = DMatrix::<f64>::zeros(p, n + nd);
        ca.view_mut((0, 0), (p, n)).copy_from(&self.C);
        ca.view_mut((0, n), (p, nd)).copy_from(&self.Cd);
        (aa, ba, ca)
    }
}

/// Steady-state Kalman observer of an [`AugmentedModel`]; the gain is computed once.
#[derive(Debug, Clone)]
pub struct KalmanObserver {
    /// The model the observer runs.
    pub model: AugmentedModel,
    /// A_a, B_a, C_a.
    aa: DMatrix<f64>,
    ba: DMatrix<f64>,
    bka: DMatrix<f64>,
    ca: DMatrix<f64>,
    /// Steady prior covariance P.
    pub p_prior: DMatrix<f64>,
    /// Filter gain M.
    pub gain: DMatrix<f64>,
    /// Spectral radius of the error dynamics A_a (I - M C_a).
    pub error_spectral_radius: f64,
    z_prior: DVector<f64>,
    z_post: DVector<f64>,
    innovation: DVector<f64>,
}

impl KalmanObserver {
    /// Designs the gain for process covariance blkdiag(W_x, W_d) = `w` and measurement covariance `v`;
    /// refuses a model that fails the rank test, naming `what` and the rank found.
    pub fn design(
        model: AugmentedModel,
        w: &DMatrix<f64>,
        v: &DMatrix<f64>,
        what: &str,
    ) -> Result<Self, ObserverError> {
        model.check(what)?;
        let (n, _, nd, p) = model.dims();
        let linalg = |source| ObserverError::Linalg { what: what.into(), source };
        let rank = model.detectability_rank().map_err(linalg)?;
        if rank != n + nd {
            return Err(ObserverError::NotDetectable { what: what.into(), rank, needed: n + nd });
        }
        if w.shape() != (n + nd, n + nd) || v.shape() != (p, p) {
            return Err(ObserverError::Shape {
                what: what.into(),
                detail: format!("W {:?} (needs {}), V {:?} (needs {p})", w.shape(), n + nd, v.shape()),
            });
        }
        let (aa, ba, ca) = model.augmented();
        let sol = dare(&aa.transpose(), &ca.transpose(), w, v)
            .map_err(|source| ObserverError::Dare { what: what.into(), source })?;
        let p_prior = sol.x;
        let s = &ca * &p_prior * ca.transpose() + v;
        let gain = s.lu().solve(&(&ca * &p_prior)).map(|g| g.transpose()).ok_or_else(|| ObserverError::Shape {
            what: what.into(),
            detail: "singular innovation covariance".into(),
        })?;
        let eye = DMatrix::<f64>::identity(n + nd, n + nd);
        let rho = spectral_radius(&(&aa * (&eye - &gain * &ca))).map_err(linalg)?;
        if rho.is_nan() || rho >= 1.0 {
            return Err(ObserverError::Unstable { what: what.into(), rho });
        }
        let mut bka = DMatrix::<f64>::zeros(n + nd, model.Bk.ncols());
        bka.view_mut((0, 0), (n, model.Bk.ncols())).copy_from(&model.Bk);
        Ok(Self {
            model,
            aa,
            ba,
            bka,
            ca,
            p_prior,
            gain,
            error_spectral_radius: rho,
            z_prior: DVector::zeros(n + nd),
            z_post: DVector::zeros(n + nd),
            innovation: DVector::zeros(p),
        })
    }

    /// Sets the prior estimate (e.g. at start or after a mode switch, for bumpless transfer).
    pub fn reset(&mut self, x: &DVector<f64>, d: &DVector<f64>) {
        let n = self.model.A.nrows();
        self.z_prior.rows_mut(0, n).copy_from(x);
        self.z_prior.rows_mut(n, d.len()).copy_from(d);
        self.z_post.copy_from(&self.z_prior);
    }

    /// Measurement update with y; returns the posterior [x̂; d̂].
    pub fn update(&mut self, y: &DVector<f64>) -> &DVector<f64> {
        // innovation = y - C_a z_prior (in place, no allocation)
        self.innovation.copy_from(y);
        self.innovation.gemv(-1.0, &self.ca, &self.z_prior, 1.0);
        self.z_post.copy_from(&self.z_prior);
        self.z_post.gemv(1.0, &self.gain, &self.innovation, 1.0);
        &self.z_post
    }

    /// Time update with the input applied over the step.
    pub fn predict(&mut self, u: &DVector<f64>) {
        self.z_prior.gemv(1.0, &self.aa, &self.z_post, 0.0);
        self.z_prior.gemv(1.0, &self.ba, u, 1.0);
    }

    /// Time update with the input and the known exogenous input `k` (through B_k) over the step.
    pub fn predict_with_known(&mut self, u: &DVector<f64>, k: &DVector<f64>) {
        self.predict(u);
        self.z_prior.gemv(1.0, &self.bka, k, 1.0);
    }

    /// The prior [x̂; d̂] (prediction for the coming measurement).
    pub fn prior(&self) -> &DVector<f64> {
        &self.z_prior
    }

    /// Adds `dx` to the state part (first n entries) of the prior and the posterior.
    pub fn shift_state(&mut self, dx: &DVector<f64>) {
        let n = dx.len();
        let mut p = self.z_prior.rows_mut(0, n);
        p += dx;
        let mut q = self.z_post.rows_mut(0, n);
        q += dx;
    }

    /// The last posterior [x̂; d̂].
    pub fn posterior(&self) -> &DVector<f64> {
        &self.z_post
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn double_integrator(ts: f64) -> AugmentedModel {
        AugmentedModel {
            A: DMatrix::from_row_slice(2, 2, &[1.0, ts, 0.0, 1.0]),
            B: DMatrix::from_row_slice(2, 1, &[0.5 * ts * ts, ts]),
            Bd: DMatrix::from_row_slice(2, 1, &[0.5 * ts * ts, ts]),
            C: DMatrix::from_row_slice(1, 2, &[1.0, 0.0]),
            Cd: DMatrix::zeros(1, 1),
            Bk: DMatrix::zeros(2, 0),
        }
    }

    #[test]
    fn a_constant_input_disturbance_is_estimated_exactly() {
        let ts = 0.01;
        let m = double_integrator(ts);
        let w = DMatrix::from_diagonal(&DVector::from_vec(vec![1e-8, 1e-6, 1e-4]));
        let v = DMatrix::from_element(1, 1, 1e-4);
        let mut obs = KalmanObserver::design(m.clone(), &w, &v, "test").unwrap();
        assert!(obs.error_spectral_radius < 1.0);
        // True plant with d = 0.7 and a known input.
        let mut x = DVector::from_vec(vec![0.0, 0.0]);
        let d = DVector::from_vec(vec![0.7]);
        for k in 0..3000 {
            let u = DVector::from_vec(vec![(k as f64 * 0.01).sin()]);
            let y = &m.C * &x;
            obs.update(&y);
            obs.predict(&u);
            x = &m.A * &x + &m.B * &u + &m.Bd * &d;
        }
        let z = obs.posterior();
        assert!((z[2] - 0.7).abs() < 1e-6, "d_hat = {}", z[2]);
    }

    #[test]
    fn a_disturbance_the_outputs_cannot_see_is_refused_by_rank() {
        // Output disturbance identical to a state direction the output sees: [[A-I, Bd], [C, Cd]] drops rank.
        let mut m = double_integrator(0.01);
        m.Bd = DMatrix::zeros(2, 1);
        m.Cd = DMatrix::zeros(1, 1);
        let w = DMatrix::identity(3, 3);
        let v = DMatrix::identity(1, 1);
        let err = KalmanObserver::design(m, &w, &v, "hover outer").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("hover outer") && msg.contains("rank") && msg.contains("= 2"), "{msg}");
    }
}
