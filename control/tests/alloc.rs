//! Heap allocations of one tick of each control law, counted by a global allocator
//! (allocation-counter): none in our code. clarabel's interior-point solve allocates by itself (its
//! timers drop and rebuild a nested map each solve); that count is measured here on a bare clarabel
//! problem, and every MPC tick must allocate exactly as much as the solves it makes and no more.
#![allow(non_snake_case)]

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SupportedConeT};
use control::lqti::{Lqti, LqtiProblem};
use control::mpc::{MpcParams, MpcProblem, MpcQp, MpcSettings, MpcSolver, PlanSource};
use control::observer::{AugmentedModel, KalmanObserver};
use control::target::TargetCalculator;
use control::tracker::{ControllerKind, LoopWeights, Tracker, TrackerDesign};
use nalgebra::{DMatrix, DVector};

/// Heap allocations while `f` runs.
fn count<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let mut r = None;
    let info = allocation_counter::measure(|| r = Some(f()));
    (r.expect("ran"), info.count_total)
}

/// What one solve of a persistent clarabel solver allocates after `update_q`/`update_b` (steady
/// state, the tenth solve), on a 2-variable box QP.
pub fn clarabel_allocations_per_solve() -> u64 {
    let p = CscMatrix::from(&[[4.0, 1.0], [0.0, 2.0]]);
    let a = CscMatrix::from(&[[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]);
    let mut q = vec![1.0, 1.0];
    let b = vec![1.0; 4];
    let s = DefaultSettings::<f64> { verbose: false, presolve_enable: false, ..Default::default() };
    let cones = [SupportedConeT::NonnegativeConeT(4)];
    let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, s).expect("a valid QP");
    let mut last = 0;
    for k in 0..10 {
        q[0] = k as f64;
        solver.update_q(&q).expect("update allowed");
        solver.update_b(&b).expect("update allowed");
        last = count(|| solver.solve()).1;
    }
    last
}

#[test]
fn an_mpc_tick_allocates_what_its_clarabel_solve_does_and_nothing_more_on_every_path() {
    let per_solve = clarabel_allocations_per_solve();
    println!("clarabel 0.11 allocates {per_solve} time(s) per solve");
    // Measured with clarabel 0.11.1: once (SubTimersMap of "IP iteration" rebuilt after
    // `timers.reset_timer("solve")`). A ratchet: a clarabel that allocates more fails here.
    assert!(per_solve <= 1, "clarabel now allocates {per_solve} times per solve");

    let mut prob = MpcProblem::double_integrator(8);
    prob.state_bounds = Some((DVector::from_vec(vec![-1.0, -1.0]), DVector::from_vec(vec![1.0, 1.0])));
    let mut s = MpcSolver::new(MpcQp::condense(&prob).unwrap(), &MpcSettings::default()).unwrap();
    let mut p = MpcParams::zeros(2, 1, 8, DVector::from_element(1, -1.0), DVector::from_element(1, 1.0));
    let mut seen = Vec::new();
    for k in 0..40 {
        // Feasible ticks, then an infeasible state (shifted plan, then the LQR), then feasible again.
        let v = if (10..22).contains(&k) { 5.0 } else { 0.1 * (k as f64).sin() };
        p.x0[0] = 0.5 * (0.3 * k as f64).cos();
        p.x0[1] = v;
        let (out, n) = count(|| s.solve(&p).unwrap());
        // A tick whose unconstrained optimum meets the bounds does not call clarabel (0 iterations).
        let expect = if out.iterations == 0 { 0 } else { per_solve };
        assert_eq!(
            n, expect,
            "tick {k} ({:?}, {} iterations) allocates {n}, its solve {expect}",
            out.source, out.iterations
        );
        assert!(s.u0().iter().all(|u| u.is_finite()));
        seen.push((out.source, out.iterations > 0));
    }
    for src in
        [(PlanSource::Qp, false), (PlanSource::Qp, true), (PlanSource::ShiftedPlan, true), (PlanSource::Lqr, true)]
    {
        assert!(seen.contains(&src), "the ticks never took the {src:?} path (source, clarabel called): {seen:?}");
    }
}

#[test]
fn tracker_observer_and_target_ticks_allocate_nothing_but_the_solve() {
    let per_solve = clarabel_allocations_per_solve();
    let prob = MpcProblem::double_integrator(10);
    let settings = MpcSettings::default();
    let w = LoopWeights { q: &[1.0, 0.1], r: &[0.01], r_delta: &[0.1], q_int: &[5.0] };
    // The MPC with and without integral action, and the LQTI.
    for (kind, integral) in [(ControllerKind::Mpc, false), (ControllerKind::Mpc, true), (ControllerKind::Lqti, false)] {
        let mut d =
            TrackerDesign::tracking_leading_states(&prob.A, &prob.B, w, 10, 1, prob.du_max.clone(), 0.1, &settings);
        d.mpc_integral = integral;
        let mut t = Tracker::new(kind, &d).unwrap();
        let (x0, r) = (DVector::from_vec(vec![0.2, 0.0]), DVector::from_element(1, 1.0));
        // A previewed affine term: one per step, varying along the horizon.
        let wseq = DVector::from_fn(20, |i, _| 1e-3 * (i as f64).cos());
        let (lo, hi) = (DVector::from_element(1, -1.0), DVector::from_element(1, 1.0));
        let mut u = DVector::zeros(1);
        for k in 0..30 {
            let (out, n) = count(|| t.step(&x0, &wseq, &r, &u, &lo, &hi).unwrap());
            // An MPC tick whose unconstrained optimum meets the bounds does not call clarabel.
            let want = if kind == ControllerKind::Mpc && out.iterations > 0 { per_solve } else { 0 };
            u.copy_from(t.u());
            assert_eq!(n, want, "{kind:?} (integral {integral}) tick {k} ({:?}) allocates {n}", out.source);
        }
    }

    // The LQTI law, the Kalman observer and the target calculator on their own.
    let mut l = Lqti::design(&LqtiProblem {
        A: prob.A.clone(),
        B: prob.B.clone(),
        H: DMatrix::from_row_slice(1, 2, &[1.0, 0.0]),
        Q: prob.Q.clone(),
        Q_int: DMatrix::from_element(1, 1, 5.0),
        R: prob.R.clone(),
        ts: 0.1,
        du_max: prob.du_max.clone(),
    })
    .unwrap();
    let model = AugmentedModel {
        A: prob.A.clone(),
        B: prob.B.clone(),
        Bd: prob.B.clone(),
        C: DMatrix::identity(2, 2),
        Cd: DMatrix::zeros(2, 1),
        Bk: DMatrix::zeros(2, 0),
    };
    let wcov = DMatrix::from_diagonal(&DVector::from_vec(vec![1e-6, 1e-6, 1e-4]));
    let mut obs = KalmanObserver::design(model, &wcov, &DMatrix::identity(2, 2), "test").unwrap();
    let mut tc = TargetCalculator::new(&prob.A, &prob.B, &DMatrix::from_row_slice(1, 2, &[1.0, 0.0])).unwrap();
    let (x, xt, ut, r) = (DVector::from_vec(vec![0.3, 0.1]), DVector::zeros(2), DVector::zeros(1), DVector::zeros(1));
    let (lo, hi, u) = (DVector::from_element(1, -1.0), DVector::from_element(1, 1.0), DVector::zeros(1));
    let (y, kn) = (DVector::from_vec(vec![0.1, 0.0]), DVector::zeros(0));
    let wk = [0.0, 1e-3];
    let (_, n) = count(|| {
        for _ in 0..20 {
            l.step(&x, &xt, &ut, &r, &u, &lo, &hi);
            obs.update(&y);
            obs.predict_with_known(&u, &kn);
            obs.shift_state(&xt);
            tc.targets(&wk, &[1.0]);
        }
    });
    assert_eq!(n, 0, "LQTI, observer and target calculator allocate {n} times in 20 ticks");
}
