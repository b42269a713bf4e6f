//! Target calculator: the steady state and input that put the tracked outputs on the reference.
//!
//! $\begin{bmatrix} A - I & B \\ H & 0 \end{bmatrix} \begin{bmatrix} \bar x \\ \bar u \end{bmatrix} =
//! \begin{bmatrix} -w \\ r \end{bmatrix}$, where w is the whole affine term of the model per step
//! (B_d d̂ plus known and coupling inputs) and H selects the tracked states (all states measured, C_d = 0). Square when m equals the number of tracked
//! outputs; factorised once. When the matrix is singular or not square, the minimum-norm least-squares
//! solution (SVD pseudo-inverse, computed once) is used instead.
#![allow(non_snake_case)]

use nalgebra::{DMatrix, DVector};

/// Steady-state target solver for one operating point.
#[derive(Debug, Clone)]
pub struct TargetCalculator {
    n: usize,
    solve: DMatrix<f64>,
    /// True when the system is square and non-singular (exact targets).
    pub exact: bool,
    rhs: DVector<f64>,
    sol: DVector<f64>,
}

impl TargetCalculator {
    /// Builds the solver for (A, B) and the tracked-state selection H (r × n); an error when the
    /// model is not finite or its pseudo-inverse does not converge within its cap.
    pub fn new(A: &DMatrix<f64>, B: &DMatrix<f64>, H: &DMatrix<f64>) -> Result<Self, crate::linalg::LinalgError> {
        let n = A.nrows();
        let m = B.ncols();
        let r = H.nrows();
        let mut k = DMatrix::<f64>::zeros(n + r, n + m);
        k.view_mut((0, 0), (n, n)).copy_from(&(A - DMatrix::identity(n, n)));
        k.view_mut((0, n), (n, m)).copy_from(B);
        k.view_mut((n, 0), (r, n)).copy_from(H);
        let square = r == m;
        let (solve, exact) = match (square, k.clone().try_inverse()) {
            (true, Some(inv)) => (inv, true),
            _ => (crate::linalg::pseudo_inverse(&k, 1e-10)?, false),
        };
        Ok(Self { n, solve, exact, rhs: DVector::zeros(n + r), sol: DVector::zeros(n + m) })
    }

    /// (x̄, ū) for the affine term `w` per step (n) and the reference `r` of the tracked states,
    /// in the calculator's own buffers (nothing allocated).
    pub fn targets(&mut self, w: &[f64], r: &[f64]) -> (&[f64], &[f64]) {
        let n = self.n;
        assert_eq!(w.len(), n, "the affine term has one entry per state");
        for (x, wi) in self.rhs.iter_mut().zip(w) {
            *x = -wi;
        }
        self.rhs.rows_mut(n, r.len()).copy_from_slice(r);
        self.sol.gemv(1.0, &self.solve, &self.rhs, 0.0);
        self.sol.as_slice().split_at(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn targets_put_the_output_on_the_reference_at_equilibrium() {
        let ts = 0.01;
        let a = DMatrix::from_row_slice(2, 2, &[1.0, ts, 0.0, 0.98]);
        let b = DMatrix::from_row_slice(2, 1, &[0.0, ts]);
        let bd = b.clone();
        let h = DMatrix::from_row_slice(1, 2, &[1.0, 0.0]);
        let mut t = TargetCalculator::new(&a, &b, &h).unwrap();
        assert!(t.exact);
        let d = DVector::from_element(1, 0.4);
        let r = DVector::from_element(1, 2.5);
        let (xb, ub) = t.targets((&bd * &d).as_slice(), r.as_slice());
        let (xb, ub) = (DVector::from_column_slice(xb), DVector::from_column_slice(ub));
        let next = &a * &xb + &b * &ub + &bd * &d;
        assert!((next - &xb).norm() < 1e-12);
        assert!((xb[0] - 2.5).abs() < 1e-12);
        assert!((ub[0] + 0.4).abs() < 1e-12);
    }
}
