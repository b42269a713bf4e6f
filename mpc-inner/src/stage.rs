//! The attitude-loop stage: what the mpc-inner process runs each cycle, and what the in-process
//! simulation runs in its place. Its output is the actuator command.

use bus::msg::{self, Source};
use control::mpc::MpcSettings;
use control::tracker::{ControllerKind, TrackerError};
use dfuav::Vehicle;
use dfuav::linear::linearise;
use dfuav::loops::LoopModels;
use dfuav::schedule::{PointsConfig, Schedule};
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
    /// An input that is not finite: the stage does not step on it, and its state is untouched.
    #[error(transparent)]
    NotFinite(#[from] msg::NotFiniteInput),
}

/// The scheduled attitude loop.
pub struct InnerStage {
    schedule: Schedule,
    points: Vec<InnerLoop>,
    trim: Trim,
    stepped: bool,
    /// The previous command handed from one operating point's loop to the next (preallocated).
    handover: nalgebra::DVector<f64>,
    /// [rad] vanes the plant applied instead of this loop's command, to start the next step from.
    seed: Option<[f64; 3]>,
    /// The LQTI's integral term K_q q and integrator handed over at a switch (preallocated).
    int_term: nalgebra::DVector<f64>,
    int_q: nalgebra::DVector<f64>,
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
        Self::scheduled(kind, v, mode, cfg, outer_ts_s, settings, &PointsConfig::default())
    }

    /// As [`InnerStage::new`], the points on the grid of `points_cfg`, each point's loop designed
    /// with `cfg.r` scaled by the point's input-weight multiplier in `points_cfg`.
    pub fn scheduled(
        kind: ControllerKind,
        v: &Vehicle,
        mode: FlightMode,
        cfg: &InnerConfig,
        outer_ts_s: f64,
        settings: &MpcSettings,
        points_cfg: &PointsConfig,
    ) -> Result<Self, StageError> {
        let schedule = Schedule::on_grid(v, mode, points_cfg)?;
        let mut points = Vec::with_capacity(schedule.points().len());
        for (i, t) in schedule.points().iter().enumerate() {
            let mut point_cfg = cfg.clone();
            for r in &mut point_cfg.r {
                *r *= points_cfg.of(schedule.class(i)).input_weight;
            }
            let models = LoopModels::new(v, &linearise(v, t), cfg.ts_s, outer_ts_s);
            points.push(InnerLoop::new(kind, v, t, &models, &point_cfg, settings)?);
        }
        let trim = schedule.points()[0];
        Ok(Self {
            schedule,
            points,
            trim,
            stepped: false,
            handover: nalgebra::DVector::zeros(3),
            int_term: nalgebra::DVector::zeros(3),
            int_q: nalgebra::DVector::zeros(3),
            seed: None,
        })
    }

    /// The loop of each operating point.
    pub fn points(&self) -> &[InnerLoop] {
        &self.points
    }

    /// The command the plant applied over the cycle before (throttle, aileron, elevator, rudder
    /// [rad]), when it was not this loop's: the supervisor's fallback flew, or the plant held a
    /// command over a missed deadline. The next step starts from it (its previous command and
    /// rate bound from what was applied, the plan forgotten, the LQTI integrator kept), so that
    /// its first command is within one rate step of it: the hand-back is bumpless. A non-finite
    /// value is ignored.
    pub fn on_applied(&mut self, applied: &[f64; 4]) {
        if applied[1..].iter().all(|u| u.is_finite()) {
            self.seed = Some([applied[1], applied[2], applied[3]]);
        }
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
        let mut status = msg::Status::running(header);
        if !r.header.armed() {
            return Ok((msg::ActuatorCmd { header, ..Default::default() }, status));
        }
        msg::check_finite("estimate", "x", &est.x)?;
        msg::check_finite("estimate", "d", &est.d)?;
        msg::check_finite("setpoint", "throttle_dev", &[sp.throttle_dev])?;
        msg::check_finite("setpoint", "att_err_cmd_rad", &sp.att_err_cmd_rad)?;
        let (level, switch) = self.schedule.select(&r.now.reference());
        let trim = r.now.trim(&level);
        if let Some(sw) = switch.filter(|_| self.stepped) {
            self.handover.copy_from(self.points[sw.from].u_prev());
            let target = self.points[sw.from].target_vanes_dev();
            let integral = self.points[sw.from].integral().map(|(t, q)| {
                self.int_term.copy_from(t);
                self.int_q.copy_from(q);
            });
            let to = &mut self.points[sw.to];
            to.set_trim(&self.trim);
            to.take_over(&self.handover, &target);
            if integral.is_some() {
                to.take_over_integral(&self.int_term, &self.int_q);
            }
        }
        let active = self.schedule.active();
        if trim != self.trim {
            self.points[active].set_trim(&trim);
            self.trim = trim;
        }
        if let Some(a) = self.seed.take() {
            let t = self.trim.inputs;
            self.handover.copy_from_slice(&[a[0] - t.aileron_rad, a[1] - t.elevator_rad, a[2] - t.rudder_rad]);
            let lp = &mut self.points[active];
            let target = lp.target_vanes_dev();
            lp.take_over(&self.handover, &target);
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

#[cfg(test)]
mod tests {
    use super::*;
    use dfuav::loops::Reference;

    /// [s] the position loop's period in the default tuning (mpc-outer's `OuterConfig`).
    const OUTER_TS_S: f64 = 0.02;

    fn stage(kind: ControllerKind) -> (InnerStage, Vehicle) {
        let v = Vehicle::nominal();
        let s =
            InnerStage::new(kind, &v, FlightMode::Hover, &InnerConfig::default(), OUTER_TS_S, &MpcSettings::default())
                .expect("stage");
        (s, v)
    }

    fn hover(cycle: u64) -> msg::Reference {
        let now = msg::PreviewPoint::from_reference(&Reference {
            pos_ned_m: Vector3::new(0.0, 0.0, -20.0),
            vel_ned_m_s: Vector3::zeros(),
            heading_rad: 0.0,
            speed_m_s: 0.0,
        });
        let mut r = msg::Reference { now, ..Default::default() };
        r.header.cycle = cycle;
        r.header.flags = msg::flags::ARMED;
        r
    }

    fn header(cycle: u64) -> msg::Header {
        msg::Header { cycle, ..Default::default() }
    }

    #[test]
    fn on_the_hover_reference_the_stage_commands_the_trim_and_corrects_within_the_limits() {
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let (mut s, v) = stage(kind);
            let trim = s.trim.inputs;
            let est = msg::StateEstimate { header: header(0), ..Default::default() };
            let sp = msg::AttitudeSetpoint { header: header(0), ..Default::default() };
            let (cmd, st) = s.step(&est, &sp, &hover(0)).unwrap();
            assert_eq!((st.solved, st.header.source, cmd.header.cycle), (1, Source::MpcInner as u32, 0));
            let u = [cmd.throttle, cmd.aileron_rad, cmd.elevator_rad, cmd.rudder_rad];
            let t = [trim.throttle, trim.aileron_rad, trim.elevator_rad, trim.rudder_rad];
            assert!(u.iter().zip(t).all(|(u, t)| (u - t).abs() < 1e-6), "{kind:?}: {u:?} vs the trim {t:?}");
            // Rolled 0.1 rad and asked for more thrust: a finite command within the vane limits
            // that acts on the roll, and the throttle passed through.
            for k in 1..5 {
                let mut est = msg::StateEstimate { header: header(k), ..Default::default() };
                est.x[6] = 0.1;
                let sp = msg::AttitudeSetpoint { header: header(k), throttle_dev: 0.05, ..Default::default() };
                let (cmd, st) = s.step(&est, &sp, &hover(k)).unwrap();
                assert_eq!(st.solved, 1);
                let u = [cmd.throttle, cmd.aileron_rad, cmd.elevator_rad, cmd.rudder_rad];
                assert!(u.iter().chain(&cmd.dev).chain(&cmd.vanes_target_dev_rad).all(|x| x.is_finite()), "{cmd:?}");
                assert!((cmd.throttle - (trim.throttle + 0.05)).abs() < 1e-12);
                let lim = v.vane_limit_rad + 1e-9;
                assert!(u[1..].iter().all(|d| d.abs() <= lim), "{kind:?}: vanes {u:?} beyond {lim}");
                assert!(cmd.dev[1..].iter().any(|d| d.abs() > 1e-4), "{kind:?}: no correction {:?}", cmd.dev);
            }
        }
    }

    #[test]
    fn after_a_command_it_did_not_make_the_loop_starts_within_one_rate_step_of_it() {
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let (mut s, v) = stage(kind);
            let step = v.vane_rate_limit_rad_s * InnerConfig::default().ts_s;
            let trim = s.trim.inputs;
            // Rolled: the loop's own commands move at most one step a cycle.
            let mut est = msg::StateEstimate { header: header(0), ..Default::default() };
            est.x[6] = 0.2;
            let mut last = None;
            for k in 0..5 {
                est.header = header(k);
                let sp = msg::AttitudeSetpoint { header: header(k), ..Default::default() };
                let (cmd, _) = s.step(&est, &sp, &hover(k)).unwrap();
                last = Some(cmd);
            }
            let own = last.unwrap();
            // Something else was applied: the vanes at the far side of the loop's command.
            let applied = [trim.throttle, -own.aileron_rad, -own.elevator_rad, trim.rudder_rad - 0.3];
            s.on_applied(&applied);
            let sp = msg::AttitudeSetpoint { header: header(5), ..Default::default() };
            est.header = header(5);
            let (cmd, _) = s.step(&est, &sp, &hover(5)).unwrap();
            let u = [cmd.aileron_rad, cmd.elevator_rad, cmd.rudder_rad];
            for i in 0..3 {
                let d = (u[i] - applied[i + 1]).abs();
                assert!(d <= step + 1e-9, "{kind:?}: vane {i} steps {d} rad from the applied command (bound {step})");
            }
            // Without the seed the same step would have come from the loop's own command.
            assert!((u[0] - own.aileron_rad).abs() > step || (u[2] - own.rudder_rad).abs() > step, "{kind:?}");
        }
    }

    #[test]
    fn a_non_finite_input_is_refused_naming_it_and_the_next_valid_step_is_finite() {
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let (mut s, _) = stage(kind);
            let mut est = msg::StateEstimate { header: header(0), ..Default::default() };
            est.d[4] = f64::INFINITY;
            let sp = msg::AttitudeSetpoint { header: header(0), ..Default::default() };
            let e = s.step(&est, &sp, &hover(0)).expect_err("refused");
            assert!(
                matches!(e, StageError::NotFinite(msg::NotFiniteInput { input: "estimate", field: "d", .. })),
                "{kind:?}: {e}"
            );
            let est = msg::StateEstimate { header: header(0), ..Default::default() };
            let bad = msg::AttitudeSetpoint { header: header(0), throttle_dev: f64::NAN, ..Default::default() };
            let e = s.step(&est, &bad, &hover(0)).expect_err("refused");
            assert!(
                matches!(
                    e,
                    StageError::NotFinite(msg::NotFiniteInput { input: "setpoint", field: "throttle_dev", .. })
                ),
                "{e}"
            );
            let (cmd, st) = s.step(&est, &sp, &hover(1)).unwrap();
            assert_eq!(st.solved, 1);
            use bus::msg::Validate;
            assert!(cmd.check().is_ok(), "{kind:?}: {cmd:?}");
        }
    }

    #[test]
    fn a_disarmed_reference_idles_the_actuators_without_a_step() {
        let (mut s, _) = stage(ControllerKind::Mpc);
        let mut r = hover(0);
        r.header.flags &= !msg::flags::ARMED;
        let est = msg::StateEstimate { header: header(0), ..Default::default() };
        let sp = msg::AttitudeSetpoint { header: header(0), throttle_dev: 0.2, ..Default::default() };
        let (cmd, st) = s.step(&est, &sp, &r).unwrap();
        assert_eq!(st.solved, 0);
        assert_eq!([cmd.throttle, cmd.aileron_rad, cmd.elevator_rad, cmd.rudder_rad], [0.0; 4]);
        assert!(!s.stepped);
    }
}
