//! Jacobian linearisation about a trim, exact ZOH discretisation, controllability.
//!
//! The 12-state linear model uses x = [ξ (3), V (3), e (3), ω (3)] and u = [δ_t, δ_a, δ_e, δ_r], where
//! e is the body-frame rotation vector of the attitude relative to the trim attitude,
//! q = q* ⊗ Exp(e). It is free of the Euler singularity (cruise sits at body pitch -85°), and at
//! the hover trim it coincides to first order with the roll, pitch, yaw of ZYX Euler angles.
#![allow(non_snake_case)]

use nalgebra::{Complex, DMatrix, Matrix3, SMatrix, SVector, Vector3};
use serde::Serialize;

use crate::dynamics::quat_exp;
use crate::params::Vehicle;
use crate::state::{Inputs, State, Wind};
use crate::trim::Trim;

/// Number of states of the linear model.
pub const NX: usize = 12;
/// Number of inputs.
pub const NU: usize = 4;

/// State names with units, in the order of the linear model.
pub const STATE_NAMES: [&str; NX] = [
    "pos_n_m",
    "pos_e_m",
    "pos_d_m",
    "vel_u_m_s",
    "vel_v_m_s",
    "vel_w_m_s",
    "att_err_x_rad",
    "att_err_y_rad",
    "att_err_z_rad",
    "rate_p_rad_s",
    "rate_q_rad_s",
    "rate_r_rad_s",
];
/// Input names with units.
pub const INPUT_NAMES: [&str; NU] = ["throttle", "aileron_rad", "elevator_rad", "rudder_rad"];

/// Continuous linear model about a trim: ẋ = A x + B u (deviations).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LinearModel {
    /// ∂f/∂x.
    pub A: SMatrix<f64, NX, NX>,
    /// ∂f/∂u.
    pub B: SMatrix<f64, NX, NU>,
}

/// SO(3) right-Jacobian inverse: ė = J_r⁻¹(e) ω for q = q* ⊗ Exp(e).
fn right_jacobian_inv(e: &Vector3<f64>) -> Matrix3<f64> {
    let th = e.norm();
    let k = e.cross_matrix();
    let c = if th < 1e-4 {
        1.0 / 12.0 + th * th / 720.0
    } else {
        1.0 / (th * th) - (1.0 + th.cos()) / (2.0 * th * th.sin())
    };
    Matrix3::identity() + k * 0.5 + k * k * c
}

/// The 12-state vector field about `trim`: deviations in, derivatives out (position rows are the
/// full ξ̇, which equals the trim velocity at x = 0).
pub fn error_dynamics(v: &Vehicle, trim: &Trim, x: &SVector<f64, NX>, u: &SVector<f64, NU>) -> SVector<f64, NX> {
    let e: Vector3<f64> = x.fixed_rows::<3>(6).into_owned();
    let s = State {
        pos_ned_m: trim.state.pos_ned_m + x.fixed_rows::<3>(0),
        vel_body_m_s: trim.state.vel_body_m_s + x.fixed_rows::<3>(3),
        att_ned_from_body: trim.state.att_ned_from_body * quat_exp(&e),
        omega_body_rad_s: trim.state.omega_body_rad_s + x.fixed_rows::<3>(9),
    };
    let inp = Inputs::from_vector(&(trim.inputs.to_vector() + u));
    let d = v.state_derivative(&s, &inp, &Wind::calm());
    let mut f = SVector::<f64, NX>::zeros();
    f.fixed_rows_mut::<3>(0).copy_from(&d.fixed_rows::<3>(0));
    f.fixed_rows_mut::<3>(3).copy_from(&d.fixed_rows::<3>(3));
    f.fixed_rows_mut::<3>(6).copy_from(&(right_jacobian_inv(&e) * s.omega_body_rad_s));
    f.fixed_rows_mut::<3>(9).copy_from(&d.fixed_rows::<3>(10));
    f
}

/// Jacobians by central differences, step 1e-6 (1 + |x_i|) (x_i = 0 for deviations, so 1e-6;
/// for the throttle 1e-6 (1 + δ_t*)).
pub fn linearise(v: &Vehicle, trim: &Trim) -> LinearModel {
    let x0 = SVector::<f64, NX>::zeros();
    let u0 = SVector::<f64, NU>::zeros();
    let mut A = SMatrix::<f64, NX, NX>::zeros();
    let mut B = SMatrix::<f64, NX, NU>::zeros();
    for j in 0..NX {
        let h = 1e-6;
        let mut xp = x0;
        let mut xm = x0;
        xp[j] += h;
        xm[j] -= h;
        A.set_column(j, &((error_dynamics(v, trim, &xp, &u0) - error_dynamics(v, trim, &xm, &u0)) / (2.0 * h)));
    }
    let u_trim = trim.inputs.to_vector();
    for j in 0..NU {
        let h = 1e-6 * (1.0 + u_trim[j].abs());
        let mut up = u0;
        let mut um = u0;
        up[j] += h;
        um[j] -= h;
        B.set_column(j, &((error_dynamics(v, trim, &x0, &up) - error_dynamics(v, trim, &x0, &um)) / (2.0 * h)));
    }
    LinearModel { A, B }
}

/// Exact zero-order-hold discretisation: exp([[A, B], [0, 0]] T) = [[A_d, B_d], [0, I]].
pub fn zoh(A: &DMatrix<f64>, B: &DMatrix<f64>, ts: f64) -> (DMatrix<f64>, DMatrix<f64>) {
    let (n, m) = (A.nrows(), B.ncols());
    let mut M = DMatrix::<f64>::zeros(n + m, n + m);
    M.view_mut((0, 0), (n, n)).copy_from(&(A * ts));
    M.view_mut((0, n), (n, m)).copy_from(&(B * ts));
    let E = M.exp();
    (E.view((0, 0), (n, n)).into_owned(), E.view((0, n), (n, m)).into_owned())
}

/// Controllability figures of a pair (A, B).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Controllability {
    /// Numerical rank of the Kalman matrix [B, AB, …, Aⁿ⁻¹B] (each block scaled to unit norm,
    /// singular values below 1e-10 of the largest counted as zero).
    pub rank: usize,
    /// State dimension n; controllable when `rank == n`.
    pub n: usize,
    /// Smallest singular value of [A - λI, B] over the eigenvalues λ of A (PBH test), relative to ‖[A, B]‖.
    pub pbh_min_sigma_rel: f64,
}

impl Controllability {
    /// Computes both tests.
    pub fn of(A: &DMatrix<f64>, B: &DMatrix<f64>) -> Self {
        let (n, m) = (A.nrows(), B.ncols());
        let mut K = DMatrix::<f64>::zeros(n, n * m);
        let mut blk = B.clone();
        for k in 0..n {
            let nrm = blk.norm();
            let scaled = if nrm > 0.0 { &blk / nrm } else { blk.clone() };
            K.view_mut((0, k * m), (n, m)).copy_from(&scaled);
            blk = A * &scaled;
        }
        let sv = K.svd(false, false).singular_values;
        let smax = sv.max();
        let rank = sv.iter().filter(|&&s| s > 1e-10 * smax).count();

        let scale = A.norm().max(B.norm()).max(1e-300);
        let mut pbh = f64::INFINITY;
        for lam in A.clone().complex_eigenvalues().iter() {
            let mut M = DMatrix::<Complex<f64>>::zeros(n, n + m);
            for i in 0..n {
                for j in 0..n {
                    M[(i, j)] = Complex::new(A[(i, j)], 0.0) - if i == j { *lam } else { Complex::new(0.0, 0.0) };
                }
                for j in 0..m {
                    M[(i, n + j)] = Complex::new(B[(i, j)], 0.0);
                }
            }
            let s = M.svd(false, false).singular_values.min();
            pbh = pbh.min(s / scale);
        }
        Self { rank, n, pbh_min_sigma_rel: pbh }
    }

    /// True when the Kalman rank is full.
    pub fn is_controllable(&self) -> bool {
        self.rank == self.n
    }
}

impl LinearModel {
    /// A as a dynamic matrix.
    pub fn a_dyn(&self) -> DMatrix<f64> {
        DMatrix::from_iterator(NX, NX, self.A.iter().copied())
    }

    /// B as a dynamic matrix.
    pub fn b_dyn(&self) -> DMatrix<f64> {
        DMatrix::from_iterator(NX, NU, self.B.iter().copied())
    }

    /// Controllability of (A, B).
    pub fn controllability(&self) -> Controllability {
        Controllability::of(&self.a_dyn(), &self.b_dyn())
    }

    /// Eigenvalues of A.
    pub fn eigenvalues(&self) -> Vec<Complex<f64>> {
        self.a_dyn().complex_eigenvalues().iter().copied().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trim::{FlightMode, trim_mode};

    #[test]
    fn jacobians_agree_with_directional_finite_differences_of_the_nonlinear_model() {
        let v = Vehicle::nominal();
        for mode in FlightMode::ALL {
            let t = trim_mode(&v, mode).unwrap();
            let lm = linearise(&v, &t);
            // Random-looking but fixed directions, a different step than the Jacobian's.
            for k in 0..5 {
                let dx = SVector::<f64, NX>::from_fn(|i, _| ((i * 7 + k * 13) % 11) as f64 / 11.0 - 0.5);
                let du = SVector::<f64, NU>::from_fn(|i, _| ((i * 5 + k * 3) % 7) as f64 / 7.0 - 0.5) * 0.1;
                let eps = 1e-4;
                let fd = (error_dynamics(&v, &t, &(dx * eps), &(du * eps))
                    - error_dynamics(&v, &t, &(-dx * eps), &(-du * eps)))
                    / (2.0 * eps);
                let lin = lm.A * dx + lm.B * du;
                let err = (fd - lin).norm() / (1.0 + lin.norm());
                assert!(err < 1e-6, "{mode:?} direction {k}: relative error {err:.2e}");
            }
        }
    }

    #[test]
    fn jacobian_entries_match_the_analytic_hover_derivatives() {
        let v = Vehicle::nominal();
        let p = v.params().clone();
        let t = trim_mode(&v, FlightMode::Hover).unwrap();
        let lm = linearise(&v, &t);
        let g = p.gravity_m_s2;
        // Gravity tilts with the attitude: u̇ = -g e_y, v̇ = +g e_x.
        assert!((lm.A[(3, 7)] + g).abs() < 1e-6, "{}", lm.A[(3, 7)]);
        assert!((lm.A[(4, 6)] - g).abs() < 1e-6);
        // ξ̇ = V at hover.
        assert!((lm.A[(0, 3)] - 1.0).abs() < 1e-9 && (lm.A[(2, 5)] - 1.0).abs() < 1e-9);
        // ė = ω.
        assert!((lm.A[(7, 10)] - 1.0).abs() < 1e-9);
        // Elevator: q̇ = l_e q_v S_e C_Lδ / Iyy, q_v = ½ ρ v_e², v_e² = T / (ρ S_duct) = m g / (ρ S_duct).
        let qv = 0.5 * v.weight_n() / p.duct_area_m2;
        let dq = p.elevator_arm_m * qv * p.elevator_area_m2 * p.vane_lift_slope_per_rad / p.iyy_kg_m2;
        assert!((lm.B[(10, 2)] - dq).abs() < 1e-6 * dq, "{} vs {dq}", lm.B[(10, 2)]);
        // Throttle: ẇ = -T_max / m.
        assert!((lm.B[(5, 0)] + p.max_thrust_n / p.mass_kg).abs() < 1e-6);
    }

    #[test]
    fn zoh_of_a_double_integrator_is_exact() {
        let A = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let B = DMatrix::from_row_slice(2, 1, &[0.0, 1.0]);
        let (Ad, Bd) = zoh(&A, &B, 0.1);
        let want_a = DMatrix::from_row_slice(2, 2, &[1.0, 0.1, 0.0, 1.0]);
        let want_b = DMatrix::from_row_slice(2, 1, &[0.005, 0.1]);
        assert!((Ad - want_a).norm() < 1e-14);
        assert!((Bd - want_b).norm() < 1e-14);
    }

    #[test]
    fn zoh_matches_the_nonlinear_step_for_small_deviations() {
        // The discrete model predicts a short nonlinear simulation from a small deviation.
        let v = Vehicle::nominal();
        let t = trim_mode(&v, FlightMode::Hover).unwrap();
        let lm = linearise(&v, &t);
        let (Ad, Bd) = zoh(&lm.a_dyn(), &lm.b_dyn(), 0.01);
        let dx = DMatrix::from_fn(NX, 1, |i, _| if i == 10 || i == 3 { 1e-4 } else { 0.0 });
        let du = DMatrix::from_fn(NU, 1, |i, _| if i == 1 { 1e-4 } else { 0.0 });
        let pred = &Ad * &dx + &Bd * &du;
        // Nonlinear: integrate the error dynamics with RK4 (no actuator lag here) for 10 ms.
        let mut x = SVector::<f64, NX>::from_iterator(dx.iter().copied());
        let u = SVector::<f64, NU>::from_iterator(du.iter().copied());
        let h = 1e-4;
        for _ in 0..100 {
            let f = |x: &SVector<f64, NX>| error_dynamics(&v, &t, x, &u);
            let k1 = f(&x);
            let k2 = f(&(x + k1 * (h / 2.0)));
            let k3 = f(&(x + k2 * (h / 2.0)));
            let k4 = f(&(x + k3 * h));
            x += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
        }
        let x = DMatrix::from_iterator(NX, 1, x.iter().copied());
        let err = (&x - &pred).norm();
        let moved = (&pred - &dx).norm();
        // Second-order terms of a 1e-4 deviation: ~1e-4 of the linear increment.
        assert!(err < 1e-3 * moved, "error {err:.3e} against an increment of {moved:.3e}");
    }

    #[test]
    fn every_mode_is_controllable() {
        let v = Vehicle::nominal();
        for mode in FlightMode::ALL {
            let t = trim_mode(&v, mode).unwrap();
            let c = linearise(&v, &t).controllability();
            assert_eq!(c.rank, NX, "{mode:?}: {c:?}");
            assert!(c.pbh_min_sigma_rel > 1e-8, "{mode:?}: {c:?}");
        }
    }

    #[test]
    fn a_pair_with_an_unreachable_state_is_reported_uncontrollable() {
        let A = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, 2.0]);
        let B = DMatrix::from_row_slice(2, 1, &[1.0, 0.0]);
        let c = Controllability::of(&A, &B);
        assert_eq!(c.rank, 1);
        assert!(c.pbh_min_sigma_rel < 1e-12);
    }
}
