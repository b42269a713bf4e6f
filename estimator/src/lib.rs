//! # estimator: the offset-free observer of the cascade
//!
//! A steady-state Kalman filter on the 12-state model of the operating point augmented with six
//! disturbances (body forces and torques), all states measured. Each cycle: predict with the input
//! applied over the last cycle and the known reference-velocity term, then update with the
//! measurement (deviation coordinates, [`dfuav::loops::deviation`]).
//!
//! `stage`: the gain-scheduled stage `sim` and the stack run; `process`: the estimator process
//! (the stage in `node`'s stage loop). Used by `runfile` (the design), `flight` and the dispatcher.
#![warn(missing_docs)]

pub mod process;
pub mod stage;

use control::observer::{AugmentedModel, KalmanObserver, ObserverError};
use dfuav::Vehicle;
use dfuav::loops::LoopModels;
use nalgebra::{DMatrix, DVector, SVector};
use serde::{Deserialize, Serialize};

/// Noise model of the filter `[A]` (per control step of the estimator).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    /// [m²] process noise variance of each position state per step.
    pub pos_var_m2: f64,
    /// [(m/s)²] of each velocity state.
    pub vel_var_m2_s2: f64,
    /// [rad²] of each attitude state.
    pub att_var_rad2: f64,
    /// [(rad/s)²] of each rate state.
    pub rate_var_rad2_s2: f64,
    /// [m/s²] random walk of the force disturbances per step, as an acceleration (force = m a).
    pub force_walk_m_s2: f64,
    /// [rad/s²] random walk of the torque disturbances per step, as an angular acceleration.
    pub torque_walk_rad_s2: f64,
    /// [m] measurement noise σ of position.
    pub meas_pos_m: f64,
    /// [m/s] of velocity.
    pub meas_vel_m_s: f64,
    /// [deg] of attitude.
    pub meas_att_deg: f64,
    /// [deg/s] of rates.
    pub meas_rate_deg_s: f64,
    /// Estimate the vehicle's mass in hover and filter with the design of the nearest of
    /// [`stage::MASS_FACTORS`] (the hover-thrust estimate of a flight stack, `stage`); false (the
    /// default) keeps the nominal mass's design throughout. The loops keep the nominal model, so
    /// a steady state under another mass's design is offset-free only with integral action in
    /// the loops (the LQTI's, or the MPC's `mpc_integral`; the run file refuses it otherwise).
    pub mass_adaptation: bool,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            pos_var_m2: 1e-6,
            vel_var_m2_s2: 1e-4,
            att_var_rad2: 1e-6,
            rate_var_rad2_s2: 1e-4,
            force_walk_m_s2: 0.02,
            torque_walk_rad_s2: 0.01,
            meas_pos_m: 0.02,
            meas_vel_m_s: 0.05,
            meas_att_deg: 0.2,
            meas_rate_deg_s: 0.5,
            mass_adaptation: false,
        }
    }
}

/// The estimate of one cycle, deviation coordinates of the operating point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateEstimate {
    /// x̂ = [δξ, δV, e, δω].
    pub x: SVector<f64, 12>,
    /// d̂ = [d_F (N, body), d_M (N·m, body)].
    pub d: SVector<f64, 6>,
    /// Trace of the steady prior covariance (a constant of the design, for monitoring).
    pub cov_trace: f64,
}

/// The observer of one operating point.
pub struct Estimator {
    obs: KalmanObserver,
    u: DVector<f64>,
    k: DVector<f64>,
    y: DVector<f64>,
    dx: DVector<f64>,
    d: DVector<f64>,
    initialised: bool,
}

impl Estimator {
    /// Designs the filter on the estimator model of `models`; `what` names the operating point in errors.
    pub fn new(v: &Vehicle, models: &LoopModels, cfg: &EstimatorConfig, what: &str) -> Result<Self, ObserverError> {
        let m = &models.estimator;
        let p = v.params();
        let mut w = Vec::with_capacity(18);
        w.extend([cfg.pos_var_m2; 3]);
        w.extend([cfg.vel_var_m2_s2; 3]);
        w.extend([cfg.att_var_rad2; 3]);
        w.extend([cfg.rate_var_rad2_s2; 3]);
        w.extend([(p.mass_kg * cfg.force_walk_m_s2).powi(2); 3]);
        w.push((p.ixx_kg_m2 * cfg.torque_walk_rad_s2).powi(2));
        w.push((p.iyy_kg_m2 * cfg.torque_walk_rad_s2).powi(2));
        w.push((p.izz_kg_m2 * cfg.torque_walk_rad_s2).powi(2));
        let mut vdiag = Vec::with_capacity(12);
        vdiag.extend([cfg.meas_pos_m.powi(2); 3]);
        vdiag.extend([cfg.meas_vel_m_s.powi(2); 3]);
        vdiag.extend([cfg.meas_att_deg.to_radians().powi(2); 3]);
        vdiag.extend([cfg.meas_rate_deg_s.to_radians().powi(2); 3]);
        let model = AugmentedModel {
            A: m.A.clone(),
            B: m.B.clone(),
            Bd: m.Bd.clone(),
            C: DMatrix::identity(12, 12),
            Cd: DMatrix::zeros(12, 6),
            Bk: m.Bk.clone(),
        };
        let obs = KalmanObserver::design(
            model,
            &DMatrix::from_diagonal(&DVector::from_vec(w)),
            &DMatrix::from_diagonal(&DVector::from_vec(vdiag)),
            what,
        )?;
        Ok(Self {
            obs,
            u: DVector::zeros(4),
            k: DVector::zeros(12),
            y: DVector::zeros(12),
            dx: DVector::zeros(12),
            d: DVector::zeros(6),
            initialised: false,
        })
    }

    /// Spectral radius of the observer's error dynamics.
    pub fn error_spectral_radius(&self) -> f64 {
        self.obs.error_spectral_radius
    }

    /// Starts (or restarts) the filter at state `x` with disturbance estimate `d`.
    pub fn reset(&mut self, x: &SVector<f64, 12>, d: &SVector<f64, 6>) {
        self.dx.copy_from_slice(x.as_slice());
        self.d.copy_from_slice(d.as_slice());
        self.obs.reset(&self.dx, &self.d);
        self.initialised = true;
    }

    /// Re-expresses the estimate after the operating point moved: adds `dx` (the old trim in the new
    /// point's coordinates) to the state part of the prior and posterior.
    pub fn shift(&mut self, dx: &SVector<f64, 12>) {
        self.dx.copy_from_slice(dx.as_slice());
        self.obs.shift_state(&self.dx);
    }

    /// One cycle: predict with the input applied over the last cycle `u_prev` (deviations) and the
    /// known rates `k_prev` of the 12 coordinates held over it, then update with the measurement `y`
    /// (deviations).
    /// The first call initialises the state from `y` and d̂ = 0.
    pub fn step(&mut self, y: &SVector<f64, 12>, u_prev: &SVector<f64, 4>, k_prev: &SVector<f64, 12>) -> StateEstimate {
        self.y.copy_from_slice(y.as_slice());
        if self.initialised {
            self.u.copy_from_slice(u_prev.as_slice());
            self.k.copy_from_slice(k_prev.as_slice());
            self.obs.predict_with_known(&self.u, &self.k);
        } else {
            self.reset(y, &SVector::zeros());
        }
        let z = self.obs.update(&self.y);
        StateEstimate {
            x: SVector::<f64, 12>::from_iterator(z.rows(0, 12).iter().copied()),
            d: SVector::<f64, 6>::from_iterator(z.rows(12, 6).iter().copied()),
            cov_trace: self.obs.p_prior.trace(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dfuav::linear::linearise;
    use dfuav::trim::{FlightMode, trim_mode};

    #[test]
    fn every_mode_passes_the_rank_test_and_has_a_stable_observer() {
        let v = Vehicle::nominal();
        for mode in FlightMode::ALL {
            let t = trim_mode(&v, mode).unwrap();
            let models = LoopModels::new(&v, &linearise(&v, &t), 0.01, 0.02);
            let e = Estimator::new(&v, &models, &EstimatorConfig::default(), mode.name()).unwrap();
            assert!(e.error_spectral_radius() < 1.0, "{mode:?}: {}", e.error_spectral_radius());
        }
    }

    #[test]
    fn a_constant_force_on_the_linear_model_is_estimated() {
        let v = Vehicle::nominal();
        let t = trim_mode(&v, FlightMode::Hover).unwrap();
        let models = LoopModels::new(&v, &linearise(&v, &t), 0.01, 0.02);
        let mut e = Estimator::new(&v, &models, &EstimatorConfig::default(), "hover").unwrap();
        let m = &models.estimator;
        let d = DVector::from_vec(vec![1.5, -0.5, 0.8, 0.02, -0.03, 0.01]);
        let mut x = DVector::<f64>::zeros(12);
        let u = SVector::<f64, 4>::zeros();
        let mut est = None;
        for _ in 0..3000 {
            let y = SVector::<f64, 12>::from_iterator(x.iter().copied());
            est = Some(e.step(&y, &u, &SVector::zeros()));
            x = &m.A * &x + &m.Bd * &d;
            if x.norm() > 1e3 {
                break; // open loop is unstable; the estimate converges long before
            }
        }
        let est = est.unwrap();
        for i in 0..6 {
            assert!((est.d[i] - d[i]).abs() < 1e-3 * (1.0 + d[i].abs()), "d[{i}] = {} vs {}", est.d[i], d[i]);
        }
    }
}
