//! The attitude-loop stage: what the mpc-inner process runs each cycle, and what the in-process
//! simulation runs in its place. Its output is the actuator command.

use bus::msg::{self, Source};
use control::mpc::MpcSettings;
use control::tracker::{ControllerKind, TrackerError};
use dfuav::Vehicle;
use dfuav::linear::linearise;
use dfuav::loops::LoopModels;
use dfuav::schedule::Schedule;
use dfuav::trim::{FlightMode, Trim, TrimError};
use nalgebra::Vector3;

use crate::{InnerConfig, InnerLoop};

/// Why the stage could not be built or stepped.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// A trim of the schedule failed.
    #[error(transparent)]
    Trim(#[from] TrimError),
    /// A loop design or solve failed.
    #[error(transparent)]
    Loop(#[from] TrackerError),
}

/// The scheduled attitude loop.
pub struct InnerStage {
    schedule: Schedule,
    points: Vec<InnerLoop>,
    trim: Trim,
    stepped: bool,
    /// The previous command handed from one operating point's loop to the next (preallocated).
    handover: nalgebra::DVector<f64>,
}

impl InnerStage {
    /// One loop per operating point of the nominal vehicle `v` for a `mode` run.
    pub fn new(
        kind: ControllerKind,
        v: &Vehicle,
        mode: FlightMode,
        cfg: &InnerConfig,
        outer_ts_s: f64,
        settings: &MpcSettings,
    ) -> Result<Self, StageError> {
        let schedule = Schedule::new(v, mode)?;
        let mut points = Vec::with_capacity(schedule.points().len());
        for t in schedule.points() {
            let models = LoopModels::new(v, &linearise(v, t), cfg.ts_s, outer_ts_s);
            points.push(InnerLoop::new(kind, v, t, &models, cfg, settings)?);
        }
        let trim = schedule.points()[0];
        Ok(Self { schedule, points, trim, stepped: false, handover: nalgebra::DVector::zeros(3) })
    }

    /// The loop of each operating point.
    pub fn points(&self) -> &[InnerLoop] {
        &self.points
    }

    /// One cycle: the actuator command for estimate `est`, setpoint `sp` and reference `r`, and the
    /// stage's status. Disarmed: idle actuators (zero throttle, centred vanes), the loop not stepped.
    pub fn step(
        &mut self,
        est: &msg::StateEstimate,
        sp: &msg::AttitudeSetpoint,
        r: &msg::Reference,
    ) -> Result<(msg::ActuatorCmd, msg::Status), StageError> {
        let header = sp.header.answer(Source::MpcInner);
        let mut status = msg::Status { header, state: 1, ..Default::default() };
        if r.header.disarmed() {
            return Ok((msg::ActuatorCmd { header, ..Default::default() }, status));
        }
        let (level, switch) = self.schedule.select(&r.now.reference());
        let trim = r.now.trim(&level);
        if let Some(sw) = switch.filter(|_| self.stepped) {
            self.handover.copy_from(self.points[sw.from].u_prev());
            let target = self.points[sw.from].target_vanes_dev();
            let to = &mut self.points[sw.to];
            to.set_trim(&self.trim);
            to.take_over(&self.handover, &target);
        }
        let active = self.schedule.active();
        if trim != self.trim {
            self.points[active].set_trim(&trim);
            self.trim = trim;
        }
        let t0 = msg::monotonic_ns();
        let lp = &mut self.points[active];
        let (vanes, out) = lp.step(&est.x, &est.d, sp.throttle_dev, &Vector3::from(sp.att_err_cmd_rad))?;
        status.compute_ns = msg::monotonic_ns().saturating_sub(t0);
        status.solved = 1;
        status.solver_status = out.status_code();
        status.plan_source = out.source_code();
        status.solver_iterations = u64::from(out.iterations);
        let vanes_target_dev_rad = lp.target_vanes_dev().into();
        status.solver_failures = self.points.iter().map(|p| p.tracker().mpc_counters().map_or(0, |c| c.failures)).sum();
        self.stepped = true;
        let t = self.trim.inputs;
        let cmd = msg::ActuatorCmd {
            header,
            throttle: t.throttle + sp.throttle_dev,
            aileron_rad: t.aileron_rad + vanes.x,
            elevator_rad: t.elevator_rad + vanes.y,
            rudder_rad: t.rudder_rad + vanes.z,
            dev: [sp.throttle_dev, vanes.x, vanes.y, vanes.z],
            vanes_target_dev_rad,
        };
        Ok((cmd, status))
    }
}
