//! Bounded eigenvalue and singular-value computations for design time.
//!
//! nalgebra's convenience calls (`complex_eigenvalues`, `svd`, `pseudo_inverse`) iterate until
//! they converge, without a cap: on a defective matrix (e.g. the closed loop of a tuning that
//! leaves an integrator unpenalised, a triple eigenvalue at 1) or on non-finite entries they can
//! loop for ever. These wrappers refuse non-finite input, cap the iterations and return an error
//! instead. With the same tolerances as nalgebra's defaults they give the same results whenever
//! those converge.

use nalgebra::{DMatrix, DVector};

/// Iteration cap of the QR sweeps of one decomposition: per row of the matrix (nalgebra counts
/// total sweeps; a well-conditioned n × n matrix needs a few per eigenvalue).
pub const SWEEPS_PER_ROW: usize = 200;

/// Why a decomposition gave no answer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LinalgError {
    /// The matrix has NaN or infinite entries.
    #[error("{what}: the {rows} × {cols} matrix has non-finite entries")]
    NonFinite {
        /// Which computation.
        what: &'static str,
        /// Rows.
        rows: usize,
        /// Columns.
        cols: usize,
    },
    /// The iteration did not settle within its cap.
    #[error("{what}: no convergence within {cap} iterations on the {rows} × {cols} matrix")]
    NotConverged {
        /// Which computation.
        what: &'static str,
        /// The cap.
        cap: usize,
        /// Rows.
        rows: usize,
        /// Columns.
        cols: usize,
    },
}

fn cap_of(m: &DMatrix<f64>) -> usize {
    SWEEPS_PER_ROW * m.nrows().max(m.ncols()).max(1)
}

fn finite(m: &DMatrix<f64>, what: &'static str) -> Result<(), LinalgError> {
    if m.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(LinalgError::NonFinite { what, rows: m.nrows(), cols: m.ncols() })
    }
}

/// Spectral radius of a square matrix (Schur form, nalgebra's default tolerance), bounded.
pub fn spectral_radius(m: &DMatrix<f64>) -> Result<f64, LinalgError> {
    const WHAT: &str = "eigenvalues";
    finite(m, WHAT)?;
    if m.is_empty() {
        return Ok(0.0);
    }
    let cap = cap_of(m);
    let schur = nalgebra::linalg::Schur::try_new(m.clone(), f64::EPSILON, cap).ok_or(LinalgError::NotConverged {
        what: WHAT,
        cap,
        rows: m.nrows(),
        cols: m.ncols(),
    })?;
    Ok(schur.complex_eigenvalues().iter().map(|c| c.norm()).fold(0.0, f64::max))
}

/// Singular values of a matrix in decreasing order (nalgebra's default tolerance), bounded.
pub fn singular_values(m: &DMatrix<f64>) -> Result<DVector<f64>, LinalgError> {
    const WHAT: &str = "singular values";
    finite(m, WHAT)?;
    let cap = cap_of(m);
    nalgebra::linalg::SVD::try_new(m.clone(), false, false, 5.0 * f64::EPSILON, cap)
        .map(|s| s.singular_values)
        .ok_or(LinalgError::NotConverged { what: WHAT, cap, rows: m.nrows(), cols: m.ncols() })
}

/// Numerical rank: singular values above `rel` times the largest.
pub fn rank(m: &DMatrix<f64>, rel: f64) -> Result<usize, LinalgError> {
    let sv = singular_values(m)?;
    let smax = sv.max();
    Ok(sv.iter().filter(|&&s| s > rel * smax).count())
}

/// Moore-Penrose pseudo-inverse, singular values below `eps` taken as 0 (as nalgebra's
/// `pseudo_inverse`), bounded.
pub fn pseudo_inverse(m: &DMatrix<f64>, eps: f64) -> Result<DMatrix<f64>, LinalgError> {
    const WHAT: &str = "pseudo-inverse";
    finite(m, WHAT)?;
    let cap = cap_of(m);
    let svd = nalgebra::linalg::SVD::try_new_unordered(m.clone(), true, true, 5.0 * f64::EPSILON, cap)
        .ok_or(LinalgError::NotConverged { what: WHAT, cap, rows: m.nrows(), cols: m.ncols() })?;
    svd.pseudo_inverse(eps.max(0.0)).map_err(|_| LinalgError::NotConverged {
        what: WHAT,
        cap,
        rows: m.nrows(),
        cols: m.ncols(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn agrees_with_nalgebra_where_nalgebra_converges() {
        let a = DMatrix::from_row_slice(3, 3, &[1.1, 0.2, 0.0, 0.0, 0.95, 0.3, 0.1, 0.0, 1.3]);
        let want = a.clone().complex_eigenvalues().iter().map(|c| c.norm()).fold(0.0, f64::max);
        assert_eq!(spectral_radius(&a).unwrap(), want);
        assert_eq!(singular_values(&a).unwrap(), a.clone().svd(false, false).singular_values);
        assert_eq!(pseudo_inverse(&a, 1e-10).unwrap(), a.clone().pseudo_inverse(1e-10).unwrap());
        assert_eq!(rank(&a, 1e-9).unwrap(), 3);
    }

    #[test]
    fn non_finite_input_is_refused_not_iterated() {
        let mut a = DMatrix::<f64>::identity(4, 4);
        a[(1, 2)] = f64::NAN;
        assert!(matches!(spectral_radius(&a), Err(LinalgError::NonFinite { .. })));
        assert!(matches!(singular_values(&a), Err(LinalgError::NonFinite { .. })));
        a[(1, 2)] = f64::INFINITY;
        assert!(matches!(pseudo_inverse(&a, 1e-10), Err(LinalgError::NonFinite { .. })));
    }
}
