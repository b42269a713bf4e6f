//! The supervisor's own part of every cycle, shared by `sim` and the multi-process `run`: the
//! mission (references with their preview, touchdown and disarm) and the recorder that turns the
//! cycle's messages into the flight log and the summary.

use anyhow::{Context, Result, bail};
use bus::msg::{self, MAX_PREVIEW, Source, Validate};
use dfuav::feedforward::FeedforwardTable;
use dfuav::loops::attitude_of;
use dfuav::schedule::Schedule;
use dfuav::trajectory::Scenario;
use dfuav::{Inputs, Vehicle};
use hdrhistogram::Histogram;
use nalgebra::Vector3;

use node::clock::sim_time_ns;

use crate::cascade::CycleMsgs;
use crate::result::{FlightEnd, SimResult, summarise};
use crate::row::{Control, FlightRow};
use crate::summary::{ScheduleSummary, SolverStats};
use runfile::SimConfig;

/// [m] touchdown: the lowest foot this close to the ground.
pub const TOUCHDOWN_HEIGHT_M: f64 = 0.002;

/// The reference trajectory and the mission logic.
#[derive(Debug, Clone)]
pub struct Mission {
    scenario: Scenario,
    speed: f64,
    ts_s: f64,
    outer_ts_s: f64,
    n_preview: usize,
    cycles: u64,
    airborne: bool,
    landed: bool,
    feedforward: Option<std::sync::Arc<FeedforwardTable>>,
    vehicle: Vehicle,
}

impl Mission {
    /// The mission of a run.
    pub fn new(cfg: &SimConfig, v: &Vehicle) -> Result<Self> {
        let ts_s = cfg.cascade.inner.ts_s;
        let n_preview = cfg.cascade.outer.horizon;
        if n_preview > MAX_PREVIEW {
            bail!(
                "`cascade.outer.horizon` = {n_preview} is invalid: the reference message previews {MAX_PREVIEW} points; use at most {MAX_PREVIEW}"
            );
        }
        Ok(Self {
            scenario: cfg.scenario,
            speed: cfg.cruise_speed(v)?,
            ts_s,
            outer_ts_s: cfg.cascade.outer.ts_s,
            n_preview,
            cycles: (cfg.flight_duration_s() / ts_s).round() as u64,
            airborne: false,
            landed: false,
            feedforward: cfg.feedforward_table(v, cfg.scenario.duration_s())?.map(std::sync::Arc::new),
            vehicle: v.clone(),
        })
    }

    /// Control cycles of the whole scenario.
    pub fn cycles(&self) -> u64 {
        self.cycles
    }

    /// Flies `n` cycles: the first `n` of the scenario, or (a benchmark's length) the whole scenario
    /// and then its last reference held, which a scenario ending at rest allows.
    pub fn set_cycles(&mut self, n: u64) -> Result<()> {
        let end = self.scenario.reference(self.scenario.duration_s(), self.speed);
        let at_rest = end.vel_ned_m_s.norm() < 1e-9;
        let most = if at_rest { 10_000_000 } else { self.cycles };
        if n == 0 || n > most {
            bail!(
                "--cycles {n} is invalid: the {} scenario has {} cycles{}; use 1 to {most}",
                self.scenario.name(),
                self.cycles,
                if at_rest { " and then holds its last reference" } else { " and does not end at rest" }
            );
        }
        self.cycles = n;
        Ok(())
    }

    /// The vehicle has touched down and is disarmed.
    pub fn landed(&self) -> bool {
        self.landed
    }

    fn header(&self, k: u64) -> msg::Header {
        let t = k as f64 * self.ts_s;
        let landing = self.scenario.landing_from_s().is_some_and(|t0| t >= t0);
        let flags = if self.landed { 0 } else { msg::flags::ARMED } | if landing { msg::flags::LANDING } else { 0 };
        msg::Header {
            cycle: k,
            sim_time_ns: sim_time_ns(k, self.ts_s),
            source: Source::Supervisor as u32,
            flags,
            ..Default::default()
        }
    }

    /// The tick that ends every process of the stack, after cycle `k`.
    pub fn shutdown_tick(&self, k: u64) -> msg::Tick {
        msg::Tick { header: self.header(k), shutdown: 1, _pad: 0 }
    }

    /// The reference of cycle `k` with its preview (disarmed once landed). A reference the bus would
    /// refuse is an error of the scenario, named here rather than lost on the way.
    pub fn reference(&self, k: u64) -> Result<msg::Reference> {
        let t = k as f64 * self.ts_s;
        let at = |s: f64| {
            let r = self.scenario.reference(s, self.speed);
            match &self.feedforward {
                Some(ff) => msg::PreviewPoint::with_feedforward(&r, ff.at(s)),
                None => msg::PreviewPoint::from_reference(&r),
            }
        };
        let mut r = msg::Reference {
            header: self.header(k),
            flight_mode: self.scenario.mode() as u32,
            preview_len: self.n_preview as u32,
            now: at(t),
            ..Default::default()
        };
        for (j, p) in r.preview.iter_mut().take(self.n_preview).enumerate() {
            *p = at(t + j as f64 * self.outer_ts_s);
        }
        r.check().map_err(|e| {
            anyhow::anyhow!("the {} reference at t = {t} s is not a valid message: {e}", self.scenario.name())
        })?;
        Ok(r)
    }

    /// Mission logic after cycle `r.header.cycle` with its measurement `meas`: a touchdown disarms
    /// the vehicle from the next cycle (idle throttle, centred vanes; the controllers are no longer
    /// stepped). In the landing phase the touchdown is the contact itself (a foot within
    /// [`TOUCHDOWN_HEIGHT_M`] of the ground, whatever the attitude): thrust that keeps pushing a
    /// vehicle standing on one foot only tips it. Otherwise a touchdown on a reference that is on
    /// the ground.
    pub fn observe(&mut self, meas: &msg::Measurement, r: &msg::Reference) {
        let s = meas.state();
        self.airborne |= s.pos_ned_m.z < -1.0;
        if !self.airborne || self.landed {
            return;
        }
        let contact = self.vehicle.foot_clearance_m(&s) < TOUCHDOWN_HEIGHT_M;
        let (rp, rv) = (Vector3::from(r.now.pos_ned_m), Vector3::from(r.now.vel_ned_m_s));
        self.landed = if r.header.landing() {
            contact
        } else {
            rp.z > -0.05 && rv.norm() < 0.05 && contact && s.vel_ned_m_s().z.abs() < 0.5
        };
    }
}

fn histogram(max: u64) -> Histogram<u64> {
    Histogram::<u64>::new_with_bounds(1, max, 3).expect("valid bounds")
}

/// Builds the flight log and the summary from the messages of each cycle.
pub struct Recorder {
    cfg: SimConfig,
    v: Vehicle,
    schedule: Schedule,
    speed: f64,
    ts_s: f64,
    rows: Vec<FlightRow>,
    h_outer: Histogram<u64>,
    h_inner: Histogram<u64>,
    it_outer: Histogram<u64>,
    it_inner: Histogram<u64>,
    failures: (u64, u64),
    diverged_at: Option<f64>,
    outcome: crate::outcome::Outcome,
}

impl Recorder {
    /// A recorder for a run.
    pub fn new(cfg: &SimConfig, v: &Vehicle) -> Result<Self> {
        let schedule = Schedule::on_grid(v, cfg.schedule_mode(), &cfg.cascade.points)
            .context("the operating points of the run")?;
        let cycles = (cfg.scenario.duration_s() / cfg.cascade.inner.ts_s).round() as usize;
        Ok(Self {
            cfg: cfg.clone(),
            v: v.clone(),
            schedule,
            speed: cfg.cruise_speed(v)?,
            ts_s: cfg.cascade.inner.ts_s,
            rows: Vec::with_capacity(cycles),
            h_outer: histogram(10_000_000_000),
            h_inner: histogram(10_000_000_000),
            it_outer: histogram(10_000),
            it_inner: histogram(10_000),
            failures: (0, 0),
            diverged_at: None,
            outcome: crate::outcome::Outcome::new(&cfg.outcome, cfg.cascade.inner.ts_s),
        })
    }

    /// Records cycle `r.header.cycle`: its reference, the stages' messages and the true state after
    /// the plant's step (`None`: not a valid state, the flight diverged). Returns false when the
    /// flight has diverged and the run must end.
    pub fn record(&mut self, r: &msg::Reference, c: &CycleMsgs, truth: Option<&msg::GroundTruth>) -> bool {
        let k = r.header.cycle;
        let t = k as f64 * self.ts_s;
        let Some(truth) = truth else {
            self.diverged_at = Some(t);
            return false;
        };
        let b = truth.state();
        let armed = r.header.armed();
        let mut row = FlightRow {
            cycle: k,
            t_s: t + self.ts_s,
            pos_ned_m: b.pos_ned_m,
            ref_ned_m: self.cfg.scenario.reference(t + self.ts_s, self.speed).pos_ned_m,
            vel_ned_m_s: b.vel_ned_m_s(),
            att_err_paper_rad: Vector3::zeros(),
            cmd: truth.applied_inputs(),
            effective: Inputs::from_vector(&nalgebra::Vector4::from(truth.effective)),
            control: Control::of_flags(truth.header.flags),
            d_hat: [0.0; 6],
            inner_source: 0,
            inner_iterations: 0,
            throttle_floor: 0.0,
            trim_speed_m_s: 0.0,
            armed,
        };
        if armed {
            let reference = r.now.reference();
            let (level, _) = self.schedule.select(&reference);
            let trim = r.now.trim(&level);
            let want = attitude_of(&trim, &reference, &Vector3::from(c.setpoint.att_err_cmd_rad));
            let e = (want.inverse() * b.att_ned_from_body).scaled_axis();
            // Paper axes: x_p = -z_b (duct axis, φ), y_p = y_b (θ), z_p = x_b (ψ).
            row.att_err_paper_rad = Vector3::new(-e.z, e.y, e.x);
            row.d_hat = c.estimate.d;
            row.inner_source = c.inner.plan_source as u8;
            row.inner_iterations = c.inner.solver_iterations as u32;
            row.throttle_floor = c.setpoint.throttle_floor;
            row.trim_speed_m_s = trim.speed_m_s;
            if c.outer.solved == 1 {
                // Saturating: a compute time from another process is bounded before use (a
                // value above the histogram's range must not take the supervisor down).
                self.h_outer.saturating_record(c.outer.compute_ns.max(1));
                self.it_outer.saturating_record(c.outer.solver_iterations.min(10_000));
            }
            self.h_inner.saturating_record(c.inner.compute_ns.max(1));
            self.it_inner.saturating_record(c.inner.solver_iterations.min(10_000));
            self.failures = (c.inner.solver_failures, c.outer.solver_failures);
        }
        let pos_err = (b.pos_ned_m - Vector3::from(r.now.pos_ned_m)).norm();
        let on_bound = armed.then(|| {
            // Box bounds of the command: the throttle floor the position loop enforced and its
            // ceiling, the vanes' travel.
            let u = row.cmd;
            let side = |x: f64, lo: f64, hi: f64| -> i8 {
                const TOL: f64 = 1e-6;
                if x >= hi - TOL {
                    1
                } else if x <= lo + TOL {
                    -1
                } else {
                    0
                }
            };
            let lim = self.v.vane_limit_rad;
            [
                side(u.throttle, row.throttle_floor, self.cfg.cascade.outer.throttle_max),
                side(u.aileron_rad, -lim, lim),
                side(u.elevator_rad, -lim, lim),
                side(u.rudder_rad, -lim, lim),
            ]
        });
        let duct_down = b.att_ned_from_body * Vector3::z();
        self.outcome.observe(&crate::outcome::CycleObservation {
            t_s: row.t_s,
            // The state after the step against the reference of the same instant (the flight
            // log's pair; the divergence check keeps comparing with the cycle's reference).
            position_error_m: (row.pos_ned_m - row.ref_ned_m).norm(),
            attitude_error_rad: armed.then(|| row.att_err_paper_rad.norm()),
            altitude_m: -b.pos_ned_m.z,
            reference_altitude_m: -r.now.pos_ned_m[2],
            ground_clearance_m: self.v.ground_clearance_m(&b),
            vel_down_m_s: row.vel_ned_m_s.z,
            tilt_rad: duct_down.z.clamp(-1.0, 1.0).acos(),
            speed_m_s: row.vel_ned_m_s.norm(),
            rate_rad_s: b.omega_body_rad_s.norm(),
            on_bound,
            solver_failures: self.failures.0 + self.failures.1,
        });
        self.rows.push(row);
        if pos_err > 200.0 {
            self.diverged_at = Some(t);
            return false;
        }
        true
    }

    /// Room for `cycles` rows in all, reserved now (a flight longer than its scenario, e.g. a
    /// benchmark's, would otherwise grow the log mid-flight).
    pub fn reserve(&mut self, cycles: u64) {
        self.rows.reserve((cycles as usize).saturating_sub(self.rows.len()));
    }

    /// Cycles recorded so far.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// No cycle recorded yet.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The run's result: rows and summary.
    pub fn finish(self) -> Result<SimResult> {
        let stats = |h: &Histogram<u64>, it: &Histogram<u64>, failures| SolverStats::of(h, it, failures);
        let solver = (
            stats(&self.h_inner, &self.it_inner, self.failures.0),
            stats(&self.h_outer, &self.it_outer, self.failures.1),
        );
        let perturbation = self.cfg.plant_config().true_vehicle().context("the perturbed vehicle")?.1;
        let end = FlightEnd {
            diverged_at: self.diverged_at,
            solver,
            perturbation: perturbation.as_ref(),
            outcome: self.outcome.summary(self.diverged_at),
            schedule: ScheduleSummary {
                operating_points_m_s: self.schedule.level_points().iter().map(|t| t.speed_m_s).collect(),
                switches: self.schedule.switches,
            },
        };
        let mut summary = summarise(&self.cfg, &self.v, &self.rows, end);
        summary.check_constraints(&self.cfg.outcome);
        Ok(SimResult { config: self.cfg, rows: self.rows, summary, loop_wall_s: 0.0 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use control::tracker::ControllerKind;
    use runfile::Disturbance;

    #[test]
    fn a_compute_time_beyond_the_histograms_range_is_saturated_not_a_panic() {
        let cfg = SimConfig::new(Scenario::Hover, ControllerKind::Mpc, Disturbance::None, 1);
        let v = Vehicle::new(cfg.vehicle.clone()).unwrap();
        let mut cascade = crate::cascade::Cascade::new(cfg.controller, &v, cfg.schedule_mode(), &cfg.tuning()).unwrap();
        let mut plant = cfg.plant(&v).unwrap();
        let mission = Mission::new(&cfg, &v).unwrap();
        let mut rec = Recorder::new(&cfg, &v).unwrap();
        let r = mission.reference(0).unwrap();
        let m = plant.measure_msg(&r.header);
        let mut c = cascade.step(&m, &r).unwrap();
        // What a rogue or broken process could put in its Status.
        c.inner.compute_ns = u64::MAX;
        c.outer.compute_ns = u64::MAX;
        c.outer.solved = 1;
        c.inner.solver_iterations = u32::MAX.into();
        let truth = plant.apply(&c.cmd);
        assert!(rec.record(&r, &c, Some(&truth)));
        let res = rec.finish().unwrap();
        let max_us = res.summary.solver.inner.max_us;
        assert!(max_us > 1e3, "the saturated value is recorded at the top of the range: {max_us} µs");
    }
}
