//! The estimator stage: what the estimator process runs each cycle, and what the in-process
//! simulation runs in its place. Messages in, messages out (bus layouts), gain-scheduled.

use bus::msg::{self, Source};
use control::observer::ObserverError;
use dfuav::DelayLine;
use dfuav::Vehicle;
use dfuav::linear::linearise;
use dfuav::loops::{LoopModels, deviation, known_rate};
use dfuav::schedule::Schedule;
use dfuav::trim::{FlightMode, Trim, TrimError};
use nalgebra::{SMatrix, SVector};

use crate::{Estimator, EstimatorConfig, StateEstimate};

/// Why the stage could not be built.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// A trim of the schedule failed.
    #[error(transparent)]
    Trim(#[from] TrimError),
    /// The observer design failed at an operating point.
    #[error(transparent)]
    Observer(#[from] ObserverError),
}

struct Point {
    est: Estimator,
    a: SMatrix<f64, 12, 12>,
    b: SMatrix<f64, 12, 4>,
    bd: SMatrix<f64, 12, 6>,
    bk: SMatrix<f64, 12, 12>,
}

/// Timing of the cascade the stage serves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rates {
    /// [s] attitude-loop (and estimator) period.
    pub inner_ts_s: f64,
    /// [s] position-loop period.
    pub outer_ts_s: f64,
}

/// The scheduled estimator with the input-delay compensation of the cascade: it filters with the
/// input actually applied and predicts the state over the commands still in flight, so that the
/// loops act on the state at k + h_s.
pub struct EstimatorStage {
    schedule: Schedule,
    points: Vec<Point>,
    trim: Trim,
    u_prev_dev: SVector<f64, 4>,
    k_prev: SVector<f64, 12>,
    in_flight: DelayLine<SVector<f64, 4>>,
    last: Option<StateEstimate>,
    seed: Option<SVector<f64, 6>>,
}

impl EstimatorStage {
    /// One observer per operating point of the nominal vehicle `v` for a `mode` run;
    /// `input_delay_cycles` is the input delay h_s the stage compensates.
    pub fn new(
        v: &Vehicle,
        mode: FlightMode,
        cfg: &EstimatorConfig,
        rates: Rates,
        input_delay_cycles: usize,
    ) -> Result<Self, StageError> {
        let schedule = Schedule::new(v, mode)?;
        let mut points = Vec::with_capacity(schedule.points().len());
        for t in schedule.points() {
            let models = LoopModels::new(v, &linearise(v, t), rates.inner_ts_s, rates.outer_ts_s);
            let what = format!("{} m/s operating point", t.speed_m_s);
            let e = &models.estimator;
            points.push(Point {
                est: Estimator::new(v, &models, cfg, &what)?,
                a: SMatrix::from_column_slice(e.A.as_slice()),
                b: SMatrix::from_column_slice(e.B.as_slice()),
                bd: SMatrix::from_column_slice(e.Bd.as_slice()),
                bk: SMatrix::from_column_slice(e.Bk.as_slice()),
            });
        }
        let trim = schedule.points()[0];
        Ok(Self {
            schedule,
            points,
            trim,
            u_prev_dev: SVector::zeros(),
            k_prev: SVector::zeros(),
            in_flight: DelayLine::new(input_delay_cycles, SVector::zeros()),
            last: None,
            seed: None,
        })
    }

    /// Spectral radius of the observer error dynamics at each operating point.
    pub fn spectral_radii(&self) -> Vec<f64> {
        self.points.iter().map(|p| p.est.error_spectral_radius()).collect()
    }

    /// A restarted estimator: the next step starts the filter at that measurement, with the
    /// disturbance estimate `d` [N, N·m] the estimator had before (the slow state of the filter).
    pub fn resume(&mut self, d: &[f64; 6]) {
        self.seed = Some(SVector::from(*d));
    }

    /// The command the plant applied last cycle (its deviation from the trim is the input the
    /// filter predicts with).
    pub fn on_command(&mut self, cmd: &msg::ActuatorCmd) {
        self.u_prev_dev = SVector::from(cmd.dev);
    }

    fn move_trim(&mut self, new: &Trim) {
        let old = self.trim;
        let mut dx = SVector::<f64, 12>::zeros();
        let dv = old.state.vel_body_m_s - new.state.vel_body_m_s;
        dx.fixed_rows_mut::<3>(3).copy_from(&dv);
        let de = (new.state.att_ned_from_body.inverse() * old.state.att_ned_from_body).scaled_axis();
        dx.fixed_rows_mut::<3>(6).copy_from(&de);
        let dw = old.state.omega_body_rad_s - new.state.omega_body_rad_s;
        dx.fixed_rows_mut::<3>(9).copy_from(&dw);
        self.points[self.schedule.active()].est.shift(&dx);
        let du = old.inputs.to_vector() - new.inputs.to_vector();
        self.u_prev_dev += du;
        self.in_flight.map_in_place(|u| *u += du);
        self.trim = *new;
    }

    /// One cycle: the estimate for `meas` under reference `r` (x̂ predicted over the commands in
    /// flight, d̂). A disarmed reference passes through without stepping the filter.
    pub fn step(&mut self, meas: &msg::Measurement, r: &msg::Reference) -> msg::StateEstimate {
        let mut header = meas.header.answer(Source::Estimator);
        header.flags |= r.header.flags & msg::flags::ARMED;
        if !r.header.armed() {
            return msg::StateEstimate { header, ..Default::default() };
        }
        let reference = r.now.reference();
        let (level, switch) = self.schedule.select(&reference);
        let trim = r.now.trim(&level);
        if let (Some(sw), Some(last)) = (switch, self.last) {
            self.points[sw.to].est.reset(&last.x, &last.d);
        }
        if trim != self.trim {
            self.move_trim(&trim);
        }
        let p = &mut self.points[self.schedule.active()];
        let y = deviation(&meas.state(), &self.trim, &reference);
        if let Some(d) = self.seed.take() {
            p.est.reset(&y, &d);
        }
        // The input applied over the last cycle is the command issued h_s cycles before it.
        let applied = self.in_flight.push(self.u_prev_dev);
        let est = p.est.step(&y, &applied, &self.k_prev);
        // Known rates: δξ's reference-velocity term, and the drift of an accelerated trim.
        let mut known = r.now.feedforward().map_or_else(SVector::zeros, |ff| ff.drift(&reference));
        known.fixed_rows_mut::<3>(0).copy_from(&known_rate(&self.trim, &reference));
        // Predict over the commands still in flight (oldest first).
        let mut x_pred = est.x;
        for u in self.in_flight.iter() {
            x_pred = p.a * x_pred + p.b * u + p.bd * est.d + p.bk * known;
        }
        self.k_prev = known;
        self.last = Some(est);
        msg::StateEstimate { header, x: x_pred.into(), d: est.d.into(), cov_trace: est.cov_trace }
    }
}
