//! The loop models of the cascade, cut from the 12-state Jacobians of one operating point.
//!
//! Coordinates (deviations from the trim): x = [δξ (3), δV (3), e (3), δω (3)], where δξ is the
//! position relative to the reference in the path frame (NED turned by the reference heading),
//! δV the body velocity minus the trim's, e the attitude error vector relative to the trim attitude
//! turned to the reference heading. Because δξ is relative to a moving reference, its rate has a
//! known term k = V*_path - ṗ_ref,path (the trim velocity minus the reference velocity).
//!
//! - **estimator**: all 12 states, inputs u (4), 6 disturbances (body forces [N] into the velocity
//!   rows by 1/m, body torques [N·m] into the rate rows by J⁻¹), known rates k of all 12 coordinates
//!   (δξ's reference-velocity term, and the drift of an accelerated trim held over the step).
//! - **outer** (position): states (δξ, δV), inputs (δ_t, e_x, e_y), disturbance d_F, known input k, and
//!   a coupling input (δ_a, δ_e, δ_r, e_z): the side force of the vanes and the heading error.
//! - **inner** (attitude): states (e, δω), inputs (δ_a, δ_e, δ_r), disturbance d_M, and a coupling input
//!   (δV (3), δ_t): the ram moment of the velocity and the throttle's effect on the moments.
//!
//! All discretised by exact ZOH at the loop's sample time (inputs held over the step).
#![allow(non_snake_case)]

use nalgebra::{DMatrix, SVector, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::linear::{LinearModel, zoh};
use crate::params::Vehicle;
use crate::state::State;
use crate::trim::Trim;

/// Where the vehicle should be: the reference the loops track at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Reference {
    /// [m] [NED] reference position.
    pub pos_ned_m: Vector3<f64>,
    /// [m/s] [NED] reference velocity (its rate of change).
    pub vel_ned_m_s: Vector3<f64>,
    /// [rad] reference heading ψ_ref: the path frame is NED turned by it about the vertical.
    pub heading_rad: f64,
    /// [m/s] scheduling variable: the level-flight speed whose trim is the operating point.
    pub speed_m_s: f64,
}

impl Reference {
    /// NED → path frame rotation's inverse (path → NED): R_z(ψ_ref).
    pub fn ned_from_path(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.heading_rad)
    }

    /// The trim attitude turned to the reference heading.
    pub fn trim_attitude(&self, trim: &Trim) -> UnitQuaternion<f64> {
        self.ned_from_path() * trim.state.att_ned_from_body
    }
}

/// The 12 deviation coordinates of a (measured or true) state about `trim` and reference `r`.
pub fn deviation(s: &State, trim: &Trim, r: &Reference) -> SVector<f64, 12> {
    let path_from_ned = r.ned_from_path().inverse();
    let dxi = path_from_ned * (s.pos_ned_m - r.pos_ned_m);
    let dv = s.vel_body_m_s - trim.state.vel_body_m_s;
    let e = (r.trim_attitude(trim).inverse() * s.att_ned_from_body).scaled_axis();
    let dw = s.omega_body_rad_s - trim.state.omega_body_rad_s;
    let mut x = SVector::<f64, 12>::zeros();
    x.fixed_rows_mut::<3>(0).copy_from(&dxi);
    x.fixed_rows_mut::<3>(3).copy_from(&dv);
    x.fixed_rows_mut::<3>(6).copy_from(&e);
    x.fixed_rows_mut::<3>(9).copy_from(&dw);
    x
}

/// The known rate of δξ: trim velocity minus reference velocity, in the path frame.
pub fn known_rate(trim: &Trim, r: &Reference) -> Vector3<f64> {
    trim.state.vel_ned_m_s() - r.ned_from_path().inverse() * r.vel_ned_m_s
}

/// The attitude (body → NED) for an attitude error command `e` about the trim at the reference heading.
pub fn attitude_of(trim: &Trim, r: &Reference, e: &Vector3<f64>) -> UnitQuaternion<f64> {
    r.trim_attitude(trim) * UnitQuaternion::from_scaled_axis(*e)
}

/// A discrete loop model: x⁺ = A x + B u + Bd d + Bk k + Bc c.
#[derive(Debug, Clone, PartialEq)]
pub struct DiscreteLoop {
    /// Sample time [s].
    pub ts_s: f64,
    /// State transition.
    pub A: DMatrix<f64>,
    /// Control input.
    pub B: DMatrix<f64>,
    /// Unknown disturbance input.
    pub Bd: DMatrix<f64>,
    /// Known exogenous input (reference-velocity term); zero columns when absent.
    pub Bk: DMatrix<f64>,
    /// Coupling input from the other loop.
    pub Bc: DMatrix<f64>,
}

/// The three discrete loop models of one operating point.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopModels {
    /// Full 12-state model for the estimator (at the inner sample time).
    pub estimator: DiscreteLoop,
    /// Position loop.
    pub outer: DiscreteLoop,
    /// Attitude loop.
    pub inner: DiscreteLoop,
}

/// Discretises `A` with the column blocks `inputs` held over `ts`; returns the discrete blocks.
fn discretise(A: &DMatrix<f64>, inputs: &[DMatrix<f64>], ts: f64) -> (DMatrix<f64>, Vec<DMatrix<f64>>) {
    let n = A.nrows();
    let total: usize = inputs.iter().map(|b| b.ncols()).sum();
    let mut all = DMatrix::<f64>::zeros(n, total);
    let mut c = 0;
    for b in inputs {
        all.view_mut((0, c), (n, b.ncols())).copy_from(b);
        c += b.ncols();
    }
    let (ad, bd_all) = zoh(A, &all, ts);
    let mut out = Vec::with_capacity(inputs.len());
    let mut c = 0;
    for b in inputs {
        out.push(bd_all.columns(c, b.ncols()).into_owned());
        c += b.ncols();
    }
    (ad, out)
}

fn sub(m: &DMatrix<f64>, rows: std::ops::Range<usize>, cols: &[usize]) -> DMatrix<f64> {
    DMatrix::from_fn(rows.len(), cols.len(), |i, j| m[(rows.start + i, cols[j])])
}

impl LoopModels {
    /// Cuts and discretises the loop models of `model` (the Jacobians of one trim of `v`).
    pub fn new(v: &Vehicle, model: &LinearModel, ts_inner_s: f64, ts_outer_s: f64) -> Self {
        let a = model.a_dyn();
        let b = model.b_dyn();
        let p = v.params();
        // Disturbance inputs of the full model.
        let mut bd_c = DMatrix::<f64>::zeros(12, 6);
        for i in 0..3 {
            bd_c[(3 + i, i)] = 1.0 / p.mass_kg;
        }
        bd_c[(9, 3)] = 1.0 / p.ixx_kg_m2;
        bd_c[(10, 4)] = 1.0 / p.iyy_kg_m2;
        bd_c[(11, 5)] = 1.0 / p.izz_kg_m2;
        // Known rates of every coordinate (the estimator's: the reference-velocity term of δξ and
        // the drift of an accelerated trim held fixed over a step); the outer loop uses δξ's.
        let bk_c = DMatrix::<f64>::identity(12, 12);
        let (ae, blocks) = discretise(&a, &[b.clone(), bd_c.clone(), bk_c.clone()], ts_inner_s);
        let estimator = DiscreteLoop {
            ts_s: ts_inner_s,
            A: ae,
            B: blocks[0].clone(),
            Bd: blocks[1].clone(),
            Bk: blocks[2].clone(),
            Bc: DMatrix::zeros(12, 0),
        };

        // Outer: states 0..6, inputs throttle + attitude columns e_x, e_y.
        let s_out: Vec<usize> = (0..6).collect();
        let a_o = sub(&a, 0..6, &s_out);
        let mut b_o = DMatrix::<f64>::zeros(6, 3);
        b_o.set_column(0, &b.view((0, 0), (6, 1)).column(0));
        b_o.set_column(1, &a.view((0, 6), (6, 1)).column(0));
        b_o.set_column(2, &a.view((0, 7), (6, 1)).column(0));
        let bd_o = bd_c.view((0, 0), (6, 3)).into_owned();
        let bk_o = bk_c.view((0, 0), (6, 3)).into_owned();
        let mut bc_o = DMatrix::<f64>::zeros(6, 4);
        bc_o.view_mut((0, 0), (6, 3)).copy_from(&b.view((0, 1), (6, 3)));
        bc_o.set_column(3, &a.view((0, 8), (6, 1)).column(0));
        let (ao, blocks) = discretise(&a_o, &[b_o, bd_o, bk_o, bc_o], ts_outer_s);
        let outer = DiscreteLoop {
            ts_s: ts_outer_s,
            A: ao,
            B: blocks[0].clone(),
            Bd: blocks[1].clone(),
            Bk: blocks[2].clone(),
            Bc: blocks[3].clone(),
        };

        // Inner: states 6..12, inputs the vanes.
        let s_in: Vec<usize> = (6..12).collect();
        let a_i = sub(&a, 6..12, &s_in);
        let b_i = sub(&b, 6..12, &[1, 2, 3]);
        let bd_i = bd_c.view((6, 3), (6, 3)).into_owned();
        let mut bc_i = DMatrix::<f64>::zeros(6, 4);
        bc_i.view_mut((0, 0), (6, 3)).copy_from(&a.view((6, 3), (6, 3)));
        bc_i.set_column(3, &b.view((6, 0), (6, 1)).column(0));
        let (ai, blocks) = discretise(&a_i, &[b_i, bd_i, bc_i], ts_inner_s);
        let inner = DiscreteLoop {
            ts_s: ts_inner_s,
            A: ai,
            B: blocks[0].clone(),
            Bd: blocks[1].clone(),
            Bk: DMatrix::zeros(6, 0),
            Bc: blocks[2].clone(),
        };
        Self { estimator, outer, inner }
    }
}

/// The position loop's model with the attitude loop's response in it: states (δξ, δV, e_x, e_y),
/// inputs (δ_t, e_x command, e_y command), the tilt following its command as a first-order lag of
/// `lag_s` [s] per axis (the attitude loop's closed-loop response, see
/// `control::tracker::UnconstrainedTracker::step_lag`); disturbance, known and coupling inputs as
/// [`LoopModels`]' outer model. Exact ZOH at `ts_outer_s`.
pub fn outer_with_lag(v: &Vehicle, model: &LinearModel, ts_outer_s: f64, lag_s: [f64; 2]) -> DiscreteLoop {
    let a = model.a_dyn();
    let b = model.b_dyn();
    let p = v.params();
    let mut a8 = DMatrix::<f64>::zeros(8, 8);
    a8.view_mut((0, 0), (6, 8)).copy_from(&a.view((0, 0), (6, 8)));
    let mut b8 = DMatrix::<f64>::zeros(8, 3);
    b8.view_mut((0, 0), (6, 1)).copy_from(&b.view((0, 0), (6, 1)));
    for (i, tau) in lag_s.iter().enumerate() {
        a8[(6 + i, 6 + i)] = -1.0 / tau;
        b8[(6 + i, 1 + i)] = 1.0 / tau;
    }
    let mut bd = DMatrix::<f64>::zeros(8, 3);
    for i in 0..3 {
        bd[(3 + i, i)] = 1.0 / p.mass_kg;
    }
    let mut bk = DMatrix::<f64>::zeros(8, 3);
    bk.view_mut((0, 0), (3, 3)).fill_with_identity();
    let mut bc = DMatrix::<f64>::zeros(8, 4);
    bc.view_mut((0, 0), (6, 3)).copy_from(&b.view((0, 1), (6, 3)));
    bc.view_mut((0, 3), (6, 1)).copy_from(&a.view((0, 8), (6, 1)));
    let (ad, blocks) = discretise(&a8, &[b8, bd, bk, bc], ts_outer_s);
    DiscreteLoop {
        ts_s: ts_outer_s,
        A: ad,
        B: blocks[0].clone(),
        Bd: blocks[1].clone(),
        Bk: blocks[2].clone(),
        Bc: blocks[3].clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linear::linearise;

    #[test]
    fn the_trim_state_on_its_reference_has_zero_deviation() {
        let v = Vehicle::nominal();
        let t = trim_mode(&v, FlightMode::Cruise).unwrap();
        let r = Reference {
            pos_ned_m: t.state.pos_ned_m,
            vel_ned_m_s: t.state.vel_ned_m_s(),
            heading_rad: 0.0,
            speed_m_s: t.speed_m_s,
        };
        assert!(deviation(&t.state, &t, &r).norm() < 1e-12);
        assert!(known_rate(&t, &r).norm() < 1e-12);
        // Turned west, flying west: still zero.
        let west = Reference { heading_rad: -std::f64::consts::FRAC_PI_2, ..r };
        let q = west.trim_attitude(&t);
        let s = State { att_ned_from_body: q, ..t.state };
        let west = Reference { vel_ned_m_s: s.vel_ned_m_s(), ..west };
        assert!(deviation(&s, &t, &west).norm() < 1e-12);
        assert!(known_rate(&t, &west).norm() < 1e-12);
        assert!((attitude_of(&t, &west, &Vector3::zeros()).angle_to(&q)) < 1e-12);
    }
    use crate::trim::{FlightMode, trim_mode};

    #[test]
    fn the_loop_blocks_recombine_into_the_full_model_to_first_order() {
        // Over one short step, the outer and inner models agree with the full estimator model in
        // their rows when the coupling inputs carry the other loop's states.
        let v = Vehicle::nominal();
        let t = trim_mode(&v, FlightMode::Hover).unwrap();
        let lm = linearise(&v, &t);
        let ts = 1e-4;
        let m = LoopModels::new(&v, &lm, ts, ts);
        let x = nalgebra::DVector::from_fn(12, |i, _| 0.01 * (i as f64 + 1.0).sin());
        let u = nalgebra::DVector::from_fn(4, |i, _| 0.02 * (i as f64 + 2.0).cos());
        let full = &m.estimator.A * &x + &m.estimator.B * &u;
        let xo = x.rows(0, 6).into_owned();
        let uo = nalgebra::DVector::from_vec(vec![u[0], x[6], x[7]]);
        let co = nalgebra::DVector::from_vec(vec![u[1], u[2], u[3], x[8]]);
        let outer = &m.outer.A * &xo + &m.outer.B * &uo + &m.outer.Bc * &co;
        // The outer model omits the rate columns (by design): account for them.
        let rate_part = (lm.a_dyn().view((0, 9), (6, 3)) * x.rows(9, 3)) * ts;
        // Compare the increments over the step: equal to first order in ts.
        let inc_full = (&full - &x) / ts;
        let inc_outer = (outer + rate_part - &xo) / ts;
        let err = (&inc_outer - inc_full.rows(0, 6)).norm() / inc_full.rows(0, 6).norm();
        assert!(err < 1e-3, "outer increment error {err:.2e}");
        let xi = x.rows(6, 6).into_owned();
        let ui = u.rows(1, 3).into_owned();
        let ci = nalgebra::DVector::from_vec(vec![x[3], x[4], x[5], u[0]]);
        let inner = &m.inner.A * &xi + &m.inner.B * &ui + &m.inner.Bc * &ci;
        let pos_part = (lm.a_dyn().view((6, 0), (6, 3)) * x.rows(0, 3)) * ts;
        let inc_inner = (inner + pos_part - &xi) / ts;
        let err = (&inc_inner - inc_full.rows(6, 6)).norm() / inc_full.rows(6, 6).norm();
        assert!(err < 1e-3, "inner increment error {err:.2e}");
    }
}
