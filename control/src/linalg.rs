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
///
/// The eigenvalues of a matrix are those of its independent diagonal blocks (index sets that no
/// entry couples, in either direction), so each block is decomposed alone. A matrix whose channels
/// do not couple has repeated eigenvalues when two channels are alike (the position loop's north
/// and east axes with equal weights: each eigenvalue twice), and on those the QR sweeps of the
/// whole matrix can stall where each block's converge at once. A block whose sweeps still do not
/// settle is tried once more transposed (the same eigenvalues, another sequence of sweeps).
pub fn spectral_radius(m: &DMatrix<f64>) -> Result<f64, LinalgError> {
    const WHAT: &str = "eigenvalues";
    finite(m, WHAT)?;
    if m.is_empty() {
        return Ok(0.0);
    }
    let cap = cap_of(m);
    let not_converged = LinalgError::NotConverged { what: WHAT, cap, rows: m.nrows(), cols: m.ncols() };
    let mut radius = 0.0_f64;
    for block in independent_blocks(m) {
        let b = m.select_rows(&block).select_columns(&block);
        let schur = nalgebra::linalg::Schur::try_new(b.clone(), f64::EPSILON, cap)
            .or_else(|| nalgebra::linalg::Schur::try_new(b.transpose(), f64::EPSILON, cap))
            .ok_or_else(|| not_converged.clone())?;
        radius = schur.complex_eigenvalues().iter().map(|c| c.norm()).fold(radius, f64::max);
    }
    Ok(radius)
}

/// The index sets of a square matrix's independent diagonal blocks: `i` and `j` share a block
/// when an entry (i, j) or (j, i) is not zero (connected components, union-find). Each set is in
/// increasing order, the sets by their smallest index; one set when everything couples.
fn independent_blocks(m: &DMatrix<f64>) -> Vec<Vec<usize>> {
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let n = m.nrows();
    let mut parent: Vec<usize> = (0..n).collect();
    for i in 0..n {
        for j in 0..n {
            if i != j && m[(i, j)] != 0.0 {
                let (a, b) = (root(&mut parent, i), root(&mut parent, j));
                parent[a.max(b)] = a.min(b);
            }
        }
    }
    let mut blocks: Vec<Vec<usize>> = Vec::new();
    let mut block_of = vec![usize::MAX; n];
    for i in 0..n {
        let r = root(&mut parent, i);
        if block_of[r] == usize::MAX {
            block_of[r] = blocks.len();
            blocks.push(Vec::new());
        }
        blocks[block_of[r]].push(i);
    }
    blocks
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

    /// The closed loop of the LQTI's position loop at a vertical operating point (9 states: the
    /// position, velocity and integral of each axis; north and east alike) with `q_int` x0.0625 of
    /// the default and the position weight x4: the sweeps of the whole matrix do not converge
    /// within the cap (`tune` stopped on it). Decomposed by axis, each 3 x 3 block does.
    fn decoupled_closed_loop() -> DMatrix<f64> {
        let (p, v, i) = (
            [0.9934203117817959, 0.9934203117817959, 0.9979434168239079],
            [0.9659758593277761, 0.9659758593277761, 0.89649520729628],
            [1.0, 1.0, 1.0],
        );
        let (pv, vp) = (
            [0.015682247513527724, 0.015682247513527724, 0.018964936291134042],
            [-0.020617718805198092, -0.020617718805198092, -0.20565518133920224],
        );
        let (pi, vi) = (
            [3.429424316117968e-4, 3.429424316117968e-4, 1.1171497091831517e-4],
            [1.0746239619349037e-3, 1.0746239619349037e-3, 1.117132672755088e-2],
        );
        let mut a = DMatrix::<f64>::zeros(9, 9);
        for k in 0..3 {
            a[(k, k)] = p[k];
            a[(k, 3 + k)] = pv[k];
            a[(k, 6 + k)] = pi[k];
            a[(3 + k, k)] = vp[k];
            a[(3 + k, 3 + k)] = v[k];
            a[(3 + k, 6 + k)] = vi[k];
            a[(6 + k, k)] = -0.02;
            a[(6 + k, 6 + k)] = i[k];
        }
        a
    }

    #[test]
    fn a_matrix_of_alike_uncoupled_channels_is_decomposed_block_by_block() {
        let a = decoupled_closed_loop();
        assert!(
            nalgebra::linalg::Schur::try_new(a.clone(), f64::EPSILON, cap_of(&a)).is_none(),
            "the whole matrix's sweeps stall"
        );
        assert_eq!(independent_blocks(&a), vec![vec![0, 3, 6], vec![1, 4, 7], vec![2, 5, 8]]);
        let rho = spectral_radius(&a).unwrap();
        // Each block alone (the same value whichever way it is reached).
        let block =
            |k: usize| spectral_radius(&a.select_rows(&[k, 3 + k, 6 + k]).select_columns(&[k, 3 + k, 6 + k])).unwrap();
        assert_eq!(rho, block(0).max(block(1)).max(block(2)));
        // LAPACK (numpy.linalg.eigvals) on the same matrix: 0.9988824817871075.
        assert!((rho - 0.9988824817871075).abs() < 1e-12, "{rho}");
        // A coupled matrix is one block.
        let full = DMatrix::from_row_slice(3, 3, &[1.1, 0.2, 0.0, 0.0, 0.95, 0.3, 0.1, 0.0, 1.3]);
        assert_eq!(independent_blocks(&full), vec![vec![0, 1, 2]]);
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
