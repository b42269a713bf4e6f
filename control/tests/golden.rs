//! DARE, Kalman gain and MPC optimum against independent values from scipy and quadprog
//! (`tests/golden/make_golden.py`, output committed; these tests need no Python).
#![allow(non_snake_case)]

use std::path::PathBuf;

use control::dare::dare;
use control::mpc::{MpcParams, MpcProblem, MpcQp, MpcSettings, MpcSolver, PlanSource};
use control::observer::{AugmentedModel, KalmanObserver};
use dfuav::Vehicle;
use dfuav::linear::{linearise, zoh};
use dfuav::trim::{FlightMode, trim_mode};
use nalgebra::{DMatrix, DVector};
use serde_json::Value;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

fn mat(v: &Value) -> DMatrix<f64> {
    let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
    DMatrix::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
}

fn diag(v: &Value) -> DMatrix<f64> {
    let d: Vec<f64> = serde_json::from_value(v.clone()).unwrap();
    DMatrix::from_diagonal(&DVector::from_vec(d))
}

fn golden() -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir().join("scipy_golden.json")).unwrap()).unwrap()
}

/// Our hover model discretised with the disturbance inputs (forces / m, torques / J).
fn hover_discrete() -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let v = Vehicle::nominal();
    let t = trim_mode(&v, FlightMode::Hover).unwrap();
    let lm = linearise(&v, &t);
    let p = v.params();
    let mut bc = DMatrix::<f64>::zeros(12, 10);
    bc.view_mut((0, 0), (12, 4)).copy_from(&lm.b_dyn());
    for i in 0..3 {
        bc[(3 + i, 4 + i)] = 1.0 / p.mass_kg;
    }
    bc[(9, 7)] = 1.0 / p.ixx_kg_m2;
    bc[(10, 8)] = 1.0 / p.iyy_kg_m2;
    bc[(11, 9)] = 1.0 / p.izz_kg_m2;
    let (ad, bd_all) = zoh(&lm.a_dyn(), &bc, 0.01);
    (ad, bd_all.columns(0, 4).into_owned(), bd_all.columns(4, 6).into_owned())
}

fn rel(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    (a - b).norm() / b.norm()
}

#[test]
fn zoh_of_the_hover_model_matches_scipy_expm() {
    let g = golden();
    let (ad, bd, bdd) = hover_discrete();
    assert!(rel(&ad, &mat(&g["Ad"])) < 1e-12, "Ad {:.2e}", rel(&ad, &mat(&g["Ad"])));
    assert!(rel(&bd, &mat(&g["Bd"])) < 1e-12);
    assert!(rel(&bdd, &mat(&g["Bdd"])) < 1e-12);
}

#[test]
fn lqr_dare_of_the_hover_model_matches_scipy() {
    let g = golden();
    let (ad, bd, _) = hover_discrete();
    let s = dare(&ad, &bd, &diag(&g["lqr_Q"]), &diag(&g["lqr_R"])).unwrap();
    let ex = rel(&s.x, &mat(&g["lqr_X"]));
    let ek = rel(&s.k, &mat(&g["lqr_K"]));
    println!(
        "DARE vs scipy: X {ex:.2e}, K {ek:.2e}, residual {:.2e}, {} doubling iterations",
        s.residual, s.iterations
    );
    assert!(ex < 1e-8 && ek < 1e-8, "X {ex:.2e}, K {ek:.2e} (residual {:.2e})", s.residual);
}

#[test]
fn kalman_gain_of_the_augmented_hover_model_matches_scipy() {
    let g = golden();
    let (ad, bd, bdd) = hover_discrete();
    let model = AugmentedModel {
        A: ad,
        B: bd,
        Bd: bdd,
        C: DMatrix::identity(12, 12),
        Cd: DMatrix::zeros(12, 6),
        Bk: DMatrix::zeros(12, 0),
    };
    assert_eq!(model.detectability_rank().unwrap(), 18);
    let obs = KalmanObserver::design(model, &diag(&g["kf_W"]), &diag(&g["kf_V"]), "hover").unwrap();
    let ep = rel(&obs.p_prior, &mat(&g["kf_P"]));
    let em = rel(&obs.gain, &mat(&g["kf_M"]));
    println!("Kalman vs scipy: P {ep:.2e}, M {em:.2e}, error spectral radius {:.6}", obs.error_spectral_radius);
    assert!(ep < 1e-8 && em < 1e-8, "P {ep:.2e}, M {em:.2e}");
    assert!(obs.error_spectral_radius < 1.0);
}

/// An MPC on the full hover model with the input and rate bounds active.
fn qp_case() -> (MpcSolver, MpcParams) {
    let g = golden();
    let (ad, bd, _) = hover_discrete();
    let prob = MpcProblem {
        A: ad,
        B: bd,
        Q: diag(&g["lqr_Q"]),
        R: diag(&g["lqr_R"]),
        R_delta: DMatrix::from_diagonal(&DVector::from_vec(vec![50.0, 5.0, 5.0, 5.0])),
        horizon: 10,
        du_max: DVector::from_vec(vec![0.02, 0.05, 0.05, 0.05]),
        state_bounds: None,
        move_block: 1,
        output_bounds: None,
    };
    let qp = MpcQp::condense(&prob).unwrap();
    let solver = MpcSolver::new(qp, &MpcSettings::default()).unwrap();
    let lim = 25f64.to_radians();
    let mut p = MpcParams::zeros(
        12,
        4,
        10,
        DVector::from_vec(vec![0.3 - 0.5886, -lim, -lim, -lim]),
        DVector::from_vec(vec![1.0 - 0.5886, lim, lim, lim]),
    );
    p.x0 = DVector::from_vec(vec![2.0, -1.0, 0.5, 0.2, 0.0, -0.3, 0.05, -0.08, 0.1, 0.2, -0.1, 0.3]);
    let w = DVector::from_vec(vec![0.0, 0.0, 0.0, 1e-3, -2e-3, 5e-4, 0.0, 0.0, 0.0, 1e-3, 0.0, -1e-3]);
    p.fill_constant(&w, &DVector::zeros(12), &DVector::zeros(4));
    p.u_prev = DVector::from_vec(vec![0.01, 0.02, -0.03, 0.0]);
    (solver, p)
}

#[test]
fn mpc_optimum_matches_an_independent_active_set_solution_of_the_same_qp() {
    let (mut s, p) = qp_case();
    let out = s.solve(&p).unwrap();
    assert_eq!(out.source, PlanSource::Qp);
    let (q, b) = s.qp_vectors();
    let qp = s.qp();
    if std::env::var_os("UPDATE_GOLDEN").is_some() {
        let rows =
            |m: &DMatrix<f64>| (0..m.nrows()).map(|i| m.row(i).iter().copied().collect::<Vec<_>>()).collect::<Vec<_>>();
        let inst = serde_json::json!({ "P": rows(&qp.hessian), "q": q, "A": rows(&qp.a_con), "b": b });
        std::fs::write(dir().join("qp_instance.json"), serde_json::to_string(&inst).unwrap() + "\n").unwrap();
        return;
    }
    // The committed instance is the QP we build now (otherwise regenerate the golden data).
    let inst: Value = serde_json::from_str(&std::fs::read_to_string(dir().join("qp_instance.json")).unwrap()).unwrap();
    let q_inst: Vec<f64> = serde_json::from_value(inst["q"].clone()).unwrap();
    let b_inst: Vec<f64> = serde_json::from_value(inst["b"].clone()).unwrap();
    assert!(q.iter().zip(&q_inst).all(|(x, y)| (x - y).abs() <= 1e-9 * (1.0 + y.abs())));
    assert!(b.iter().zip(&b_inst).all(|(x, y)| (x - y).abs() <= 1e-12 * (1.0 + y.abs())));
    assert!(rel(&qp.hessian, &mat(&inst["P"])) < 1e-12);
    let g = golden();
    let want = g["qp_objective"].as_f64().unwrap();
    let rel_cost = (out.objective - want).abs() / want.abs();
    println!(
        "QP objective {} vs quadprog {want}: {rel_cost:.2e} relative, {} iterations",
        out.objective, out.iterations
    );
    assert!(rel_cost < 1e-6, "objective {} vs quadprog {want} ({rel_cost:.2e})", out.objective);
    // Some bounds are active at the optimum, or this would not test constraint handling.
    let active = (0..qp.rows())
        .filter(|&i| {
            let row: f64 = (0..qp.a_con.ncols()).map(|j| qp.a_con[(i, j)] * s.plan()[j]).sum();
            (b[i] - row).abs() < 1e-6
        })
        .count();
    println!("{active} active constraints of {}", qp.rows());
    assert!(active > 0, "no active constraint");
}
