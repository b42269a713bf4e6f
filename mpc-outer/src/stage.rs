//! The position-loop stage: what the mpc-outer process runs each cycle, and what the in-process
//! simulation runs in its place. Solves every M-th cycle and republishes its setpoint in between.

use bus::msg::{self, MAX_PREVIEW, Source};
use control::mpc::MpcSettings;
use control::tracker::{ControllerKind, TrackerError};
use dfuav::Vehicle;
use dfuav::linear::linearise;
use dfuav::loops::{LoopModels, known_rate, outer_with_lag};
use dfuav::schedule::Schedule;
use dfuav::trim::{FlightMode, Trim, TrimError};
use nalgebra::Vector3;

use crate::{AttitudeSetpoint, OuterConfig, OuterLoop};

/// Why the stage could not be built or stepped.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// A trim of the schedule failed.
    #[error(transparent)]
    Trim(#[from] TrimError),
    /// A loop design or solve failed.
    #[error(transparent)]
    Loop(#[from] TrackerError),
    /// A setting does not fit.
    #[error("`{field}` = {value} is invalid: {fix}")]
    Setting {
        /// The key.
        field: &'static str,
        /// Its value.
        value: String,
        /// What to do.
        fix: String,
    },
}

/// What the position loop knows of the attitude loop's design: its period and weights, from which
/// it computes the attitude loop's closed-loop response at each operating point.
#[derive(Debug, Clone, Copy)]
pub struct AttitudeLoopDesign<'a> {
    /// [s] the attitude loop's period.
    pub ts_s: f64,
    /// Its state weights (e 3, δω 3).
    pub q: &'a [f64; 6],
    /// Its input weights (vanes).
    pub r: &'a [f64; 3],
}

impl AttitudeLoopDesign<'_> {
    /// [s] the equivalent first-order lag of each attitude axis (x, y, z) at the operating point
    /// of `models`: the unconstrained LQR of the attitude loop's model and weights, stepped.
    pub fn lag(&self, models: &LoopModels) -> Result<Vec<f64>, TrackerError> {
        let m = &models.inner;
        let mut h = nalgebra::DMatrix::<f64>::zeros(3, 6);
        h.view_mut((0, 0), (3, 3)).fill_with_identity();
        let q = control::tracker::diag(self.q);
        let r = control::tracker::diag(self.r);
        Ok(control::tracker::step_response_lag(&m.A, &m.B, &h, &q, &r, self.ts_s, (3.0 / self.ts_s) as usize)?)
    }
}

/// The scheduled position loop.
pub struct OuterStage {
    schedule: Schedule,
    points: Vec<OuterLoop>,
    trim: Trim,
    setpoint: AttitudeSetpoint,
    throttle_floor: f64,
    cycle: u64,
    every: u64,
    known_seq: Vec<Vector3<f64>>,
    vanes_target: Vector3<f64>,
    failures: u64,
    /// The previous command handed from one operating point's loop to the next (preallocated).
    handover: nalgebra::DVector<f64>,
}

impl OuterStage {
    /// One loop per operating point of the nominal vehicle `v` for a `mode` run; the loop solves
    /// every `cfg.ts_s / inner_ts_s` cycles.
    pub fn new(
        kind: ControllerKind,
        v: &Vehicle,
        mode: FlightMode,
        cfg: &OuterConfig,
        inner: &AttitudeLoopDesign,
        settings: &MpcSettings,
    ) -> Result<Self, StageError> {
        let inner_ts_s = inner.ts_s;
        let ratio = cfg.ts_s / inner_ts_s;
        if !(ratio >= 1.0 && (ratio - ratio.round()).abs() < 1e-9) {
            return Err(StageError::Setting {
                field: "cascade.outer.ts_s",
                value: cfg.ts_s.to_string(),
                fix: format!("use a whole multiple of the attitude loop's period {inner_ts_s} s"),
            });
        }
        if cfg.horizon > MAX_PREVIEW {
            return Err(StageError::Setting {
                field: "cascade.outer.horizon",
                value: cfg.horizon.to_string(),
                fix: format!("the reference message previews {MAX_PREVIEW} points: use at most {MAX_PREVIEW}"),
            });
        }
        let schedule = Schedule::new(v, mode)?;
        let mut points = Vec::with_capacity(schedule.points().len());
        for t in schedule.points() {
            let lin = linearise(v, t);
            let models = LoopModels::new(v, &lin, inner_ts_s, cfg.ts_s);
            let outer = if cfg.inner_lag {
                let lag = inner.lag(&models)?;
                outer_with_lag(v, &lin, cfg.ts_s, [lag[0], lag[1]])
            } else {
                models.outer.clone()
            };
            points.push(OuterLoop::new(kind, t, &outer, cfg, settings)?);
        }
        let trim = schedule.points()[0];
        Ok(Self {
            schedule,
            points,
            trim,
            setpoint: AttitudeSetpoint { throttle_dev: 0.0, att_err_cmd_rad: Vector3::zeros() },
            throttle_floor: 0.0,
            cycle: 0,
            every: ratio.round() as u64,
            known_seq: Vec::with_capacity(cfg.horizon + 1),
            vanes_target: Vector3::zeros(),
            failures: 0,
            handover: nalgebra::DVector::zeros(3),
        })
    }

    /// The loop of each operating point.
    pub fn points(&self) -> &[OuterLoop] {
        &self.points
    }

    /// The attitude loop's last command: its steady-state vane target enters this loop's coupling term.
    pub fn on_command(&mut self, cmd: &msg::ActuatorCmd) {
        self.vanes_target = Vector3::from(cmd.vanes_target_dev_rad);
    }

    /// One cycle: the attitude setpoint for estimate `est` under reference `r`, and the stage's
    /// status. A disarmed reference passes through without stepping the loop.
    pub fn step(
        &mut self,
        est: &msg::StateEstimate,
        r: &msg::Reference,
    ) -> Result<(msg::AttitudeSetpoint, msg::Status), StageError> {
        let header = est.header.answer(Source::MpcOuter);
        let mut status = msg::Status { header, state: 1, ..Default::default() };
        if r.header.disarmed() {
            return Ok((msg::AttitudeSetpoint { header, ..Default::default() }, status));
        }
        let reference = r.now.reference();
        let (level, switch) = self.schedule.select(&reference);
        let trim = r.now.trim(&level);
        if let Some(sw) = switch.filter(|_| self.cycle > 0) {
            self.handover.copy_from(self.points[sw.from].u_prev());
            let to = &mut self.points[sw.to];
            to.set_trim(&self.trim);
            to.take_over(&self.handover);
        }
        let active = self.schedule.active();
        if trim != self.trim {
            // Keep the absolute throttle of the held setpoint.
            self.setpoint.throttle_dev += self.trim.inputs.throttle - trim.inputs.throttle;
            self.points[active].set_trim(&trim);
            self.trim = trim;
        }
        if self.cycle % self.every == 0 {
            let t0 = msg::monotonic_ns();
            let known = known_rate(&self.trim, &reference);
            self.known_seq.clear();
            self.known_seq.push(known);
            let path_from_ned = reference.ned_from_path().inverse();
            // The trim of a previewed reference flies the reference velocity (an accelerated trim)
            // or its scheduling speed along the path (a level trim).
            self.known_seq.extend(r.preview[..r.preview_len as usize].iter().skip(1).map(|p| {
                let ff = p.has_feedforward == 1;
                let p = p.reference();
                if ff {
                    Vector3::zeros()
                } else {
                    Vector3::new(p.speed_m_s, 0.0, 0.0) - (path_from_ned * p.vel_ned_m_s)
                }
            }));
            let lp = &mut self.points[active];
            lp.set_landing(r.header.landing());
            let (sp, out) = lp.step(&est.x, &est.d, &self.known_seq, &self.vanes_target)?;
            status.compute_ns = msg::monotonic_ns().saturating_sub(t0);
            self.setpoint = sp;
            self.throttle_floor = lp.enforced_throttle_floor();
            self.failures = self.points.iter().map(|p| p.tracker().mpc_counters().map_or(0, |c| c.failures)).sum();
            status.solved = 1;
            status.solver_status = out.status_code();
            status.plan_source = out.source_code();
            status.solver_iterations = u64::from(out.iterations);
        }
        status.solver_failures = self.failures;
        self.cycle += 1;
        let sp = msg::AttitudeSetpoint {
            header,
            throttle_dev: self.setpoint.throttle_dev,
            att_err_cmd_rad: self.setpoint.att_err_cmd_rad.into(),
            throttle_floor: self.throttle_floor,
        };
        Ok((sp, status))
    }
}
