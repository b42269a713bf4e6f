//! The estimator stage: what the estimator process runs each cycle, and what the in-process
//! simulation runs in its place. Messages in, messages out (bus layouts), gain-scheduled.

use bus::msg::{self, Source};
use control::observer::ObserverError;
use dfuav::DelayLine;
use dfuav::Vehicle;
use dfuav::linear::linearise;
use dfuav::loops::{LoopModels, deviation, known_rate};
use dfuav::schedule::{PointsConfig, Schedule};
use dfuav::trim::{FlightMode, Trim, TrimError};
use nalgebra::{SMatrix, SVector, Vector3};

use crate::{Estimator, EstimatorConfig, StateEstimate};

/// [-] the masses, as factors of the nominal one, the stage designs its observers for (every
/// operating point at each): the ±30 % of the paper's uncertainty set, every 10 %.
pub const MASS_FACTORS: [f64; 7] = [0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3];

/// Index of the nominal mass in [`MASS_FACTORS`].
const NOMINAL_MASS: usize = 3;

/// [-] hysteresis of a switch of mass design, as a factor of the nominal mass: the design in force
/// is left only for one nearer the estimate by this much.
pub const MASS_HYSTERESIS: f64 = 0.02;

/// [s] time constant of the mass estimate's low-pass filter.
pub const MASS_TIME_CONSTANT_S: f64 = 1.5;

/// [m/s] the reference's speed (every NED component) below which the vehicle is taken to hover,
/// and the estimate of its mass updated.
pub const MASS_HOVER_SPEED_M_S: f64 = 0.5;

/// [m] the least ground clearance at which the mass estimate is updated (on the ground the
/// disturbance estimate holds the ground's reaction).
pub const MASS_MIN_CLEARANCE_M: f64 = 1.0;

/// Why the stage could not be built.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// A trim of the schedule failed.
    #[error(transparent)]
    Trim(#[from] TrimError),
    /// The observer design failed at an operating point.
    #[error(transparent)]
    Observer(#[from] ObserverError),
    /// The vehicle of one of the mass designs ([`MASS_FACTORS`]) is invalid.
    #[error("the estimator's design for {factor} × the nominal mass: {source}")]
    MassDesign {
        /// The factor of the nominal mass.
        factor: f64,
        /// What the vehicle's parameters broke.
        source: dfuav::params::ParamsError,
    },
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
    /// `variants[i][j]`: the observer of operating point j designed for mass `MASS_FACTORS[i]` ×
    /// the nominal one (only the nominal's when the mass is not adapted).
    variants: Vec<Vec<Point>>,
    /// Index of the mass design in force.
    mass_active: usize,
    /// [kg] the mass estimate.
    mass_kg: f64,
    mass_nominal_kg: f64,
    adapt_mass: bool,
    ts_s: f64,
    vehicle: Vehicle,
    trim: Trim,
    u_prev_dev: SVector<f64, 4>,
    k_prev: SVector<f64, 12>,
    in_flight: DelayLine<SVector<f64, 4>>,
    last: Option<StateEstimate>,
    seed: Option<SVector<f64, 6>>,
}

impl EstimatorStage {
    /// One observer per operating point of the nominal vehicle `v` for a `mode` run, the points
    /// on the grid of `grid` (its multipliers are the loops'); `input_delay_cycles` is the input delay h_s the stage compensates.
    pub fn new(
        v: &Vehicle,
        mode: FlightMode,
        cfg: &EstimatorConfig,
        rates: Rates,
        input_delay_cycles: usize,
        grid: &PointsConfig,
    ) -> Result<Self, StageError> {
        let schedule = Schedule::on_grid(v, mode, grid)?;
        let design = |v: &Vehicle, t: &Trim| -> Result<Point, StageError> {
            let models = LoopModels::new(v, &linearise(v, t), rates.inner_ts_s, rates.outer_ts_s);
            let what = format!("{} m/s operating point, mass {} kg", t.speed_m_s, v.params().mass_kg);
            let e = &models.estimator;
            Ok(Point {
                est: Estimator::new(v, &models, cfg, &what)?,
                a: SMatrix::from_column_slice(e.A.as_slice()),
                b: SMatrix::from_column_slice(e.B.as_slice()),
                bd: SMatrix::from_column_slice(e.Bd.as_slice()),
                bk: SMatrix::from_column_slice(e.Bk.as_slice()),
            })
        };
        let factors: &[f64] = if cfg.mass_adaptation { &MASS_FACTORS } else { &[1.0] };
        let mut variants = Vec::with_capacity(factors.len());
        for f in factors {
            let mut points = Vec::with_capacity(schedule.points().len());
            if *f == 1.0 {
                for t in schedule.points() {
                    points.push(design(v, t)?);
                }
            } else {
                // The same operating points (speed and climb rate) trimmed for the other mass; a
                // point its hover branch does not reach keeps the nominal mass's design.
                let mut p = v.params().clone();
                p.mass_kg *= f;
                let vm = Vehicle::new(p).map_err(|source| StageError::MassDesign { factor: *f, source })?;
                let sm = Schedule::on_grid(&vm, mode, grid)?;
                for (j, t) in schedule.points().iter().enumerate() {
                    let twin = (0..sm.points().len()).find(|&i| {
                        (sm.points()[i].speed_m_s - t.speed_m_s).abs() < 1e-9
                            && (sm.climb_rate(i) - schedule.climb_rate(j)).abs() < 1e-9
                    });
                    points.push(match twin {
                        Some(i) => design(&vm, &sm.points()[i])?,
                        None => design(v, t)?,
                    });
                }
            }
            variants.push(points);
        }
        let trim = schedule.points()[0];
        let mass_nominal_kg = v.params().mass_kg;
        Ok(Self {
            schedule,
            mass_active: if cfg.mass_adaptation { NOMINAL_MASS } else { 0 },
            variants,
            mass_kg: mass_nominal_kg,
            mass_nominal_kg,
            adapt_mass: cfg.mass_adaptation,
            ts_s: rates.inner_ts_s,
            vehicle: v.clone(),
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
        self.variants.iter().flatten().map(|p| p.est.error_spectral_radius()).collect()
    }

    /// [kg] the estimate of the vehicle's mass (the nominal mass until it is first updated, and
    /// throughout without `mass_adaptation`).
    pub fn mass_kg(&self) -> f64 {
        self.mass_kg
    }

    /// [kg] the mass the observer in force was designed for.
    pub fn design_mass_kg(&self) -> f64 {
        self.mass_nominal_kg * self.mass_factor()
    }

    fn mass_factor(&self) -> f64 {
        if self.adapt_mass { MASS_FACTORS[self.mass_active] } else { 1.0 }
    }

    /// A restarted estimator: the next step starts the filter at that measurement, with the
    /// disturbance estimate `d` [N, N·m] the estimator had before (the slow state of the filter),
    /// and with `mass` = [estimate, design mass] [kg] the mass it had ([`Self::resume_mass`]).
    pub fn resume(&mut self, d: &[f64; 6], mass: Option<[f64; 2]>) {
        self.seed = Some(SVector::from(*d));
        if let Some([m, design]) = mass {
            self.resume_mass(m, design);
        }
    }

    /// A restarted estimator with `mass_adaptation`: it goes on from the mass estimate `mass_kg`
    /// and the mass design `design_mass_kg` [kg] the estimator had before, instead of starting
    /// again at the nominal mass (which it could only leave in the next hover). Ignored without
    /// the adaptation, or when a value is not finite; the design is the one nearest
    /// `design_mass_kg`, the estimate clamped to the range the update keeps. A value that is not
    /// positive (a disarmed estimate carries none) is ignored too.
    pub fn resume_mass(&mut self, mass_kg: f64, design_mass_kg: f64) {
        let usable = |m: f64| m > 0.0 && m.is_finite();
        if !(self.adapt_mass && usable(mass_kg) && usable(design_mass_kg)) {
            return;
        }
        let m0 = self.mass_nominal_kg;
        self.mass_kg = mass_kg.clamp(0.6 * m0, 1.4 * m0);
        let x = design_mass_kg / m0;
        self.mass_active = (0..MASS_FACTORS.len())
            .min_by(|&i, &j| (MASS_FACTORS[i] - x).abs().total_cmp(&(MASS_FACTORS[j] - x).abs()))
            .unwrap_or(NOMINAL_MASS);
    }

    /// Updates the mass estimate from the disturbance estimate `d` when the vehicle hovers clear
    /// of the ground, and moves to the nearest mass design (with the hysteresis). In a steady
    /// hover the loops have moved the throttle to what the true weight needs, and the force the
    /// model does not explain is the weight's error: d_down = (m − m₀) g [N], whichever mass the
    /// observer in force was designed for (its d̂ is a force; only its dynamics are the mass's).
    /// So m̂ = m₀ + d_down / g, low-passed: what a flight stack's hover-thrust estimator gives
    /// (PX4's `mc_hover_thrust_estimator`), here in mass.
    fn adapt_mass(&mut self, meas: &msg::Measurement, r: &msg::Reference, est: &StateEstimate) {
        let hovering = !r.header.landing()
            && r.now.speed_m_s < MASS_HOVER_SPEED_M_S
            && r.now.vel_ned_m_s.iter().all(|v| v.abs() < MASS_HOVER_SPEED_M_S);
        if !hovering {
            return;
        }
        let s = meas.state();
        if self.vehicle.ground_clearance_m(&s) < MASS_MIN_CLEARANCE_M {
            return;
        }
        let g = self.vehicle.params().gravity_m_s2;
        let d_ned = s.att_ned_from_body * Vector3::new(est.d[0], est.d[1], est.d[2]);
        let m0 = self.mass_nominal_kg;
        let seen = (m0 + d_ned.z / g).clamp(0.6 * m0, 1.4 * m0);
        if !seen.is_finite() {
            return;
        }
        self.mass_kg += (self.ts_s / MASS_TIME_CONSTANT_S).min(1.0) * (seen - self.mass_kg);
        let x = self.mass_kg / m0;
        let cur = MASS_FACTORS[self.mass_active];
        let mut next = self.mass_active;
        for (i, f) in MASS_FACTORS.iter().enumerate() {
            if (f - x).abs() + MASS_HYSTERESIS < (MASS_FACTORS[next] - x).abs().min((cur - x).abs()) {
                next = i;
            }
        }
        if next != self.mass_active {
            self.variants[next][self.schedule.active()].est.reset(&est.x, &est.d);
            self.mass_active = next;
        }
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
        self.variants[self.mass_active][self.schedule.active()].est.shift(&dx);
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
            self.variants[self.mass_active][sw.to].est.reset(&last.x, &last.d);
        }
        if trim != self.trim {
            self.move_trim(&trim);
        }
        let p = &mut self.variants[self.mass_active][self.schedule.active()];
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
        if self.adapt_mass {
            self.adapt_mass(meas, r, &est);
        }
        self.last = Some(est);
        msg::StateEstimate {
            header,
            x: x_pred.into(),
            d: est.d.into(),
            cov_trace: est.cov_trace,
            mass_kg: self.mass_kg,
            design_mass_kg: self.design_mass_kg(),
        }
    }
}
