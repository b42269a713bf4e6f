//! Discrete algebraic Riccati equation by the structured doubling algorithm, with a residual check.
//!
//! Solves $X = A^T X A - A^T X B (R + B^T X B)^{-1} B^T X A + Q$, written
//! $X = A^T X (I + G X)^{-1} A + Q$ with $G = B R^{-1} B^T$, by doubling (Chu, Fan & Lin 2005):
//! ```text
//! W_k = I + G_k H_k
//! A_{k+1} = A_k W_k⁻¹ A_k,  G_{k+1} = G_k + A_k W_k⁻¹ G_k A_kᵀ,  H_{k+1} = H_k + A_kᵀ H_k W_k⁻¹ A_k
//! ```
//! H_k → X quadratically for a stabilisable (A, B) and detectable (Q^{1/2}, A).

use nalgebra::DMatrix;

use crate::linalg::{LinalgError, spectral_radius};

/// The stabilising solution and the gain that goes with it.
#[derive(Debug, Clone, PartialEq)]
pub struct Dare {
    /// Stabilising solution X (symmetric positive semi-definite).
    pub x: DMatrix<f64>,
    /// Optimal gain K = (R + BᵀXB)⁻¹ BᵀXA (u = -K x).
    pub k: DMatrix<f64>,
    /// Doubling iterations used.
    pub iterations: usize,
    /// Relative residual ‖Riccati(X)‖ / max(1, ‖X‖).
    pub residual: f64,
    /// Spectral radius of the closed loop A - B K (below 1: the solution is stabilising).
    pub closed_loop_spectral_radius: f64,
}

/// Why a DARE has no acceptable solution.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DareError {
    /// Shapes do not agree.
    #[error("DARE dimensions: A is {a:?}, B is {b:?}, Q is {q:?}, R is {r:?}")]
    Shape {
        /// A's shape.
        a: (usize, usize),
        /// B's shape.
        b: (usize, usize),
        /// Q's shape.
        q: (usize, usize),
        /// R's shape.
        r: (usize, usize),
    },
    /// R is singular or indefinite.
    #[error("DARE: R is not positive definite")]
    RNotPositiveDefinite,
    /// A doubling step met a singular matrix (typically an unstabilisable pair).
    #[error("DARE: I + G H became singular at iteration {iters} (is (A, B) stabilisable?)")]
    Singular {
        /// Iteration of the failure.
        iters: usize,
    },
    /// The solution does not stabilise the closed loop A - B K: no stabilising solution exists
    /// (a mode on or outside the unit circle that the weight Q does not see, or that B cannot move).
    #[error(
        "DARE: the closed loop A - B K has spectral radius {rho:.9} >= 1: no stabilising solution (is every marginal or unstable mode weighted in Q and reachable through B?)"
    )]
    NotStabilising {
        /// Spectral radius of A - B K.
        rho: f64,
    },
    /// The closed loop's eigenvalues could not be computed.
    #[error("DARE closed loop: {0}")]
    Eigen(LinalgError),
    /// The iteration did not settle or its residual is too large.
    #[error("DARE did not converge after {iters} iterations (residual {residual:.2e} > {tol:.1e})")]
    NotConverged {
        /// Iterations spent.
        iters: usize,
        /// Relative Riccati residual reached.
        residual: f64,
        /// Required tolerance.
        tol: f64,
    },
}

/// Largest accepted relative Riccati residual.
pub const DARE_TOL: f64 = 1e-9;

/// Relative residual of the DARE at X.
pub fn dare_residual(a: &DMatrix<f64>, b: &DMatrix<f64>, q: &DMatrix<f64>, r: &DMatrix<f64>, x: &DMatrix<f64>) -> f64 {
    let btx = b.transpose() * x;
    let s = r + &btx * b;
    let Some(s_inv) = s.clone().try_inverse() else { return f64::INFINITY };
    let atxa = a.transpose() * x * a;
    let atxb = a.transpose() * x * b;
    let res = atxa - x - &atxb * s_inv * atxb.transpose() + q;
    res.norm() / x.norm().max(1.0)
}

/// Solves the DARE for (A, B, Q, R).
pub fn dare(a: &DMatrix<f64>, b: &DMatrix<f64>, q: &DMatrix<f64>, r: &DMatrix<f64>) -> Result<Dare, DareError> {
    let n = a.nrows();
    let m = b.ncols();
    if a.ncols() != n || b.nrows() != n || q.shape() != (n, n) || r.shape() != (m, m) {
        return Err(DareError::Shape { a: a.shape(), b: b.shape(), q: q.shape(), r: r.shape() });
    }
    let r_sym = (r + r.transpose()) * 0.5;
    let r_inv = r_sym.clone().cholesky().ok_or(DareError::RNotPositiveDefinite)?.inverse();
    let mut ak = a.clone();
    let mut g = b * &r_inv * b.transpose();
    let mut h = (q + q.transpose()) * 0.5;
    let eye = DMatrix::<f64>::identity(n, n);
    let mut iters = 0;
    loop {
        iters += 1;
        let w = &eye + &g * &h;
        let lu = w.lu();
        let w_inv_a = lu.solve(&ak).ok_or(DareError::Singular { iters })?;
        let w_inv_g = lu.solve(&g).ok_or(DareError::Singular { iters })?;
        let a_next = &ak * &w_inv_a;
        let g_next = &g + &ak * &w_inv_g * ak.transpose();
        let h_next = &h + ak.transpose() * &h * &w_inv_a;
        let delta = (&h_next - &h).norm() / h_next.norm().max(1e-300);
        ak = a_next;
        g = (&g_next + g_next.transpose()) * 0.5;
        h = (&h_next + h_next.transpose()) * 0.5;
        if !h.iter().all(|v| v.is_finite()) {
            return Err(DareError::NotConverged { iters, residual: f64::INFINITY, tol: DARE_TOL });
        }
        if delta < 1e-15 || iters >= 60 {
            break;
        }
    }
    let residual = dare_residual(a, b, q, &r_sym, &h);
    if residual.is_nan() || residual > DARE_TOL {
        return Err(DareError::NotConverged { iters, residual, tol: DARE_TOL });
    }
    let btx = b.transpose() * &h;
    let s = &r_sym + &btx * b;
    let k = s.lu().solve(&(&btx * a)).ok_or(DareError::Singular { iters })?;
    // A solution of the equation need not be the stabilising one (a mode that Q does not see keeps
    // its eigenvalue): refuse it rather than hand on a gain that leaves the loop marginal.
    let rho = spectral_radius(&(a - b * &k)).map_err(DareError::Eigen)?;
    if rho.is_nan() || rho >= STABLE_RADIUS {
        return Err(DareError::NotStabilising { rho });
    }
    Ok(Dare { x: h, k, iterations: iters, residual, closed_loop_spectral_radius: rho })
}

/// The largest spectral radius of a closed loop the DARE accepts as stabilised.
pub const STABLE_RADIUS: f64 = 1.0 - 1e-9;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalar_dare_matches_the_closed_form() {
        // x = a² x - a² x² b² / (r + b² x) + q  →  b² x² + (r - a² r - q b²) x - q r = 0.
        let (a, b, q, r) = (1.2, 0.5, 2.0, 0.3);
        let s = dare(
            &DMatrix::from_element(1, 1, a),
            &DMatrix::from_element(1, 1, b),
            &DMatrix::from_element(1, 1, q),
            &DMatrix::from_element(1, 1, r),
        )
        .unwrap();
        let (qa, qb, qc) = (b * b, r - a * a * r - q * b * b, -q * r);
        let want = (-qb + (qb * qb - 4.0 * qa * qc).sqrt()) / (2.0 * qa);
        assert!((s.x[(0, 0)] - want).abs() < 1e-12 * want);
    }

    #[test]
    fn the_closed_loop_of_an_unstable_pair_is_stable() {
        let a = DMatrix::from_row_slice(3, 3, &[1.1, 0.2, 0.0, 0.0, 0.95, 0.3, 0.1, 0.0, 1.3]);
        let b = DMatrix::from_row_slice(3, 2, &[1.0, 0.0, 0.0, 0.1, 0.5, 1.0]);
        let q = DMatrix::identity(3, 3);
        let r = DMatrix::identity(2, 2) * 0.1;
        let s = dare(&a, &b, &q, &r).unwrap();
        assert!(s.residual < 1e-12, "{}", s.residual);
        assert!(spectral_radius(&(&a - &b * &s.k)).unwrap() < 1.0);
        assert_eq!(s.closed_loop_spectral_radius, spectral_radius(&(&a - &b * &s.k)).unwrap());
        // Symmetric positive definite.
        assert!((&s.x - s.x.transpose()).norm() < 1e-12);
        assert!(s.x.clone().cholesky().is_some());
    }

    #[test]
    fn an_unstabilisable_pair_is_refused() {
        let a = DMatrix::from_row_slice(2, 2, &[2.0, 0.0, 0.0, 0.5]);
        let b = DMatrix::from_row_slice(2, 1, &[0.0, 1.0]);
        let err = dare(&a, &b, &DMatrix::identity(2, 2), &DMatrix::identity(1, 1)).unwrap_err();
        assert!(matches!(err, DareError::NotConverged { .. } | DareError::Singular { .. }), "{err}");
    }

    #[test]
    fn an_unweighted_integrator_is_refused_in_bounded_time() {
        // LQTI of a double integrator with a zero integral weight: the integrator's eigenvalue 1
        // is invisible to Q, the equation has a solution but no stabilising one.
        let ts = 0.01;
        let a = DMatrix::from_row_slice(3, 3, &[1.0, ts, 0.0, 0.0, 1.0, 0.0, -ts, 0.0, 1.0]);
        let b = DMatrix::from_row_slice(3, 1, &[0.5 * ts * ts, ts, 0.0]);
        let q = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![1.0, 1.0, 0.0]));
        let err = dare(&a, &b, &q, &DMatrix::identity(1, 1)).unwrap_err();
        assert!(
            matches!(err, DareError::NotStabilising { .. } | DareError::NotConverged { .. } | DareError::Eigen(_)),
            "{err}"
        );
    }

    #[test]
    fn bad_shapes_and_indefinite_r_are_refused() {
        let a = DMatrix::identity(2, 2);
        let b = DMatrix::from_element(2, 1, 1.0);
        assert!(matches!(
            dare(&a, &b, &DMatrix::identity(3, 3), &DMatrix::identity(1, 1)),
            Err(DareError::Shape { .. })
        ));
        assert_eq!(
            dare(&a, &b, &DMatrix::identity(2, 2), &DMatrix::from_element(1, 1, -1.0)),
            Err(DareError::RNotPositiveDefinite)
        );
    }
}
