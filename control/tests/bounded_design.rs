//! A tuning that leaves the LQTI's integrators unweighted (`q_int = [0, 0, 0]`) is refused at every
//! operating point of the position loop, in bounded time. Before the eigenvalue computations were
//! capped, the closed loop of the 7.59 m/s point (a triple eigenvalue at 1) sent nalgebra's
//! uncapped Schur iteration into an endless loop: `sim --controller lqti` ran for over 16 minutes.

use control::dare::DareError;
use control::lqti::{Lqti, LqtiProblem};
use nalgebra::{DMatrix, DVector};

#[test]
fn an_lqti_without_integral_weight_is_refused_at_every_operating_point() {
    let v = dfuav::Vehicle::nominal();
    let schedule = dfuav::schedule::Schedule::new(&v, dfuav::trim::FlightMode::Hover).unwrap();
    for trim in schedule.points() {
        let m = dfuav::loops::LoopModels::new(&v, &dfuav::linear::linearise(&v, trim), 0.01, 0.02);
        let mut h = DMatrix::<f64>::zeros(3, 6);
        h.view_mut((0, 0), (3, 3)).fill_with_identity();
        let p = LqtiProblem {
            A: m.outer.A.clone(),
            B: m.outer.B.clone(),
            H: h,
            Q: DMatrix::from_diagonal(&DVector::from_vec(vec![1.0, 1.0, 2.0, 0.5, 0.5, 0.5])),
            Q_int: DMatrix::zeros(3, 3),
            R: DMatrix::from_diagonal(&DVector::from_vec(vec![20.0, 400.0, 400.0])),
            ts: 0.02,
            du_max: DVector::from_element(3, 0.04),
        };
        let err = Lqti::design(&p).map(|_| ()).unwrap_err();
        println!("{} m/s: {err}", trim.speed_m_s);
        assert!(matches!(err, DareError::NotStabilising { .. } | DareError::Eigen(_)), "{err}");
        // With the integral weight the same point designs.
        let ok =
            Lqti::design(&LqtiProblem { Q_int: DMatrix::from_diagonal(&DVector::from_vec(vec![0.2, 0.2, 0.4])), ..p });
        assert!(ok.is_ok_and(|l| l.closed_loop_spectral_radius < 1.0));
    }
}
