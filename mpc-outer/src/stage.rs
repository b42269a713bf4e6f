//! The position-loop stage: what the mpc-outer process runs each cycle, and what the in-process
//! simulation runs in its place. Solves every M-th cycle and republishes its setpoint in between.

use bus::msg::{self, MAX_PREVIEW, Source};
use control::mpc::MpcSettings;
use control::tracker::{ControllerKind, TrackerError};
use dfuav::Vehicle;
use dfuav::linear::linearise;
use dfuav::loops::{LoopModels, known_rate, outer_with_lag};
use dfuav::schedule::{PointsConfig, Schedule};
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
    /// The attitude loop's response, which the position loop is designed from (its lag, the vane
    /// need of its rotation), cannot be computed from the attitude loop's weights.
    #[error("the attitude loop's response it is designed from: {0}")]
    AttitudeResponse(TrackerError),
    /// An input that is not finite: the stage does not step on it, and its state is untouched.
    #[error(transparent)]
    NotFinite(#[from] msg::NotFiniteInput),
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
        self.with_tracker(models, |t, ts, steps| t.step_lag(ts, steps))
    }

    /// [rad per rad/s] the vane need of the attitude loop's rotation at the operating point of
    /// `models` (vanes × tilt axes x, y): the unconstrained LQR of its model and weights follows a
    /// tilt command ramping at 1 rad/s from rest, and each entry is the vane's deviation from the
    /// steady need of the commanded attitude at its largest over 3 s (the start of the rotation,
    /// where the loop accelerates the body; the loop's own damping after).
    pub fn ramp_vane_need(&self, models: &LoopModels) -> Result<nalgebra::DMatrix<f64>, TrackerError> {
        self.with_tracker(models, |t, ts, steps| t.ramp_need(ts, steps, 2))
    }

    /// `f` of the attitude loop's unconstrained tracker (attitude tracked), its period and 3 s of
    /// its steps.
    fn with_tracker<T>(
        &self,
        models: &LoopModels,
        f: impl FnOnce(&mut control::tracker::UnconstrainedTracker, f64, usize) -> T,
    ) -> Result<T, TrackerError> {
        let m = &models.inner;
        let mut h = nalgebra::DMatrix::<f64>::zeros(3, 6);
        h.view_mut((0, 0), (3, 3)).fill_with_identity();
        let (q, r) = (control::tracker::diag(self.q), control::tracker::diag(self.r));
        let mut t = control::tracker::UnconstrainedTracker::new(&m.A, &m.B, &h, &q, &r)?;
        Ok(f(&mut t, self.ts_s, (3.0 / self.ts_s) as usize))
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
    /// [rad] the trim vanes of the coming steps (the vane authority's bounds; preallocated).
    trim_vanes_seq: Vec<Vector3<f64>>,
    vanes_target: Vector3<f64>,
    /// [rad] the attitude loop's last vane command beyond its target, and its filtered value.
    vanes_excess: Vector3<f64>,
    vane_bias: Vector3<f64>,
    /// [-] the filter's gain per position-loop tick (0: no bias).
    vane_bias_gain: f64,
    failures: u64,
    /// The previous command handed from one operating point's loop to the next (preallocated).
    handover: nalgebra::DVector<f64>,
    /// [-] throttle the plant applied instead of this loop's, to start the next step from.
    seed_throttle: Option<f64>,
    /// The LQTI's integral term K_q q and integrator handed over at a switch (preallocated).
    int_term: nalgebra::DVector<f64>,
    int_q: nalgebra::DVector<f64>,
}

impl OuterStage {
    /// One loop per operating point of the nominal vehicle `v` for a `mode` run; the loop solves
    /// every `cfg.ts_s / inner_ts_s` cycles. Every point has the weights of `cfg`.
    pub fn new(
        kind: ControllerKind,
        v: &Vehicle,
        mode: FlightMode,
        cfg: &OuterConfig,
        inner: &AttitudeLoopDesign,
        settings: &MpcSettings,
    ) -> Result<Self, StageError> {
        Self::scheduled(kind, v, mode, cfg, inner, settings, &PointsConfig::default())
    }

    /// As [`OuterStage::new`], the points on the grid of `points_cfg`, each point's loop designed
    /// with the weights of `cfg` scaled by the point's multipliers in `points_cfg` (position weight on `q`'s position entries, input weight on
    /// `r` and, for the attitude loop's response, on its `r`).
    pub fn scheduled(
        kind: ControllerKind,
        v: &Vehicle,
        mode: FlightMode,
        cfg: &OuterConfig,
        inner: &AttitudeLoopDesign,
        settings: &MpcSettings,
        points_cfg: &PointsConfig,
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
        let schedule = Schedule::on_grid(v, mode, points_cfg)?;
        let mut points = Vec::with_capacity(schedule.points().len());
        for (i, t) in schedule.points().iter().enumerate() {
            let scale = points_cfg.of(schedule.class(i));
            let mut point_cfg = cfg.clone();
            for q in &mut point_cfg.q[0..3] {
                *q *= scale.position_weight;
            }
            for r in &mut point_cfg.r {
                *r *= scale.input_weight;
            }
            let inner_r = inner.r.map(|r| r * scale.input_weight);
            let point_inner = AttitudeLoopDesign { r: &inner_r, ..*inner };
            let lin = linearise(v, t);
            let models = LoopModels::new(v, &lin, inner_ts_s, cfg.ts_s);
            let outer = if cfg.inner_lag {
                let lag = point_inner.lag(&models).map_err(StageError::AttitudeResponse)?;
                outer_with_lag(v, &lin, cfg.ts_s, [lag[0], lag[1]])
            } else {
                models.outer.clone()
            };
            let rotation = if kind == ControllerKind::Mpc && cfg.vane_authority > 0.0 && cfg.vane_rotation {
                Some(point_inner.ramp_vane_need(&models).map_err(StageError::AttitudeResponse)?)
            } else {
                None
            };
            points.push(OuterLoop::with_vane_authority(
                kind,
                t,
                &outer,
                &models.inner,
                v.vane_limit_rad,
                rotation.as_ref(),
                &point_cfg,
                settings,
            )?);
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
            trim_vanes_seq: Vec::with_capacity(cfg.horizon + 1),
            vanes_target: Vector3::zeros(),
            vanes_excess: Vector3::zeros(),
            vane_bias: Vector3::zeros(),
            vane_bias_gain: if cfg.vane_bias_tau_s > 0.0 { cfg.ts_s / (cfg.vane_bias_tau_s + cfg.ts_s) } else { 0.0 },
            failures: 0,
            handover: nalgebra::DVector::zeros(3),
            seed_throttle: None,
            int_term: nalgebra::DVector::zeros(3),
            int_q: nalgebra::DVector::zeros(3),
        })
    }

    /// The loop of each operating point.
    pub fn points(&self) -> &[OuterLoop] {
        &self.points
    }

    /// The attitude loop's last command: its steady-state vane target enters this loop's coupling
    /// term, and its vanes beyond that target the vane need's measured bias
    /// ([`OuterConfig::vane_bias_tau_s`]).
    pub fn on_command(&mut self, cmd: &msg::ActuatorCmd) {
        self.vanes_target = Vector3::from(cmd.vanes_target_dev_rad);
        let excess = Vector3::new(cmd.dev[1], cmd.dev[2], cmd.dev[3]) - self.vanes_target;
        if excess.iter().all(|x| x.is_finite()) {
            self.vanes_excess = excess;
        }
    }

    /// The command the plant applied over the cycle before (throttle, aileron, elevator, rudder
    /// [rad]), when it was not the cascade's: the supervisor's fallback flew, or the plant held a
    /// command over a missed deadline. The next step starts from its throttle (the previous
    /// throttle command and its rate bound from what was applied, the plan forgotten, the held
    /// setpoint's throttle too), so that the throttle moves from it at the loop's rate: the
    /// hand-back is bumpless. A non-finite value is ignored.
    pub fn on_applied(&mut self, applied: &[f64; 4]) {
        if applied[0].is_finite() {
            self.seed_throttle = Some(applied[0]);
        }
    }

    /// One cycle: the attitude setpoint for estimate `est` under reference `r`, and the stage's
    /// status. A disarmed reference passes through without stepping the loop.
    pub fn step(
        &mut self,
        est: &msg::StateEstimate,
        r: &msg::Reference,
    ) -> Result<(msg::AttitudeSetpoint, msg::Status), StageError> {
        let header = est.header.answer(Source::MpcOuter);
        let mut status = msg::Status::running(header);
        if !r.header.armed() {
            return Ok((msg::AttitudeSetpoint { header, ..Default::default() }, status));
        }
        msg::check_finite("estimate", "x", &est.x)?;
        msg::check_finite("estimate", "d", &est.d)?;
        let reference = r.now.reference();
        let (level, switch) = self.schedule.select(&reference);
        let trim = r.now.trim(&level);
        if let Some(sw) = switch.filter(|_| self.cycle > 0) {
            self.handover.copy_from(self.points[sw.from].u_prev());
            let integral = self.points[sw.from].integral().map(|(t, q)| {
                self.int_term.copy_from(t);
                self.int_q.copy_from(q);
            });
            let to = &mut self.points[sw.to];
            to.set_trim(&self.trim);
            to.take_over(&self.handover);
            if integral.is_some() {
                to.take_over_integral(&self.int_term, &self.int_q);
            }
        }
        let active = self.schedule.active();
        if trim != self.trim {
            // Keep the absolute throttle of the held setpoint.
            self.setpoint.throttle_dev += self.trim.inputs.throttle - trim.inputs.throttle;
            self.points[active].set_trim(&trim);
            self.trim = trim;
        }
        if let Some(a) = self.seed_throttle.take() {
            let dev = a - self.trim.inputs.throttle;
            let lp = &mut self.points[active];
            self.handover.copy_from(lp.u_prev());
            self.handover[0] = dev;
            lp.take_over(&self.handover);
            self.setpoint.throttle_dev = dev;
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
            let vanes_of = |t: &Trim| Vector3::new(t.inputs.aileron_rad, t.inputs.elevator_rad, t.inputs.rudder_rad);
            self.trim_vanes_seq.clear();
            self.trim_vanes_seq.push(vanes_of(&self.trim));
            if self.points[active].has_vane_authority() {
                self.trim_vanes_seq
                    .extend(r.preview[..r.preview_len as usize].iter().skip(1).map(|p| vanes_of(&p.trim(&level))));
            }
            let lp = &mut self.points[active];
            if self.vane_bias_gain > 0.0 && lp.has_vane_authority() {
                self.vane_bias += (self.vanes_excess - self.vane_bias) * self.vane_bias_gain;
                lp.set_vane_bias(&self.vane_bias);
            }
            lp.set_landing(r.header.landing());
            let (sp, out) = lp.step(&est.x, &est.d, &self.known_seq, &self.vanes_target, &self.trim_vanes_seq)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use dfuav::loops::Reference;
    use mpc_inner::InnerConfig;

    /// The stage of the default tuning (both loops' defaults) on the nominal vehicle's hover branch.
    fn stage(kind: ControllerKind, cfg: &OuterConfig) -> OuterStage {
        let v = Vehicle::nominal();
        let inner = InnerConfig::default();
        let design = AttitudeLoopDesign { ts_s: inner.ts_s, q: &inner.q, r: &inner.r };
        OuterStage::new(kind, &v, FlightMode::Hover, cfg, &design, &MpcSettings::default()).expect("stage")
    }

    /// Hover at 20 m, the same point previewed over the horizon.
    fn hover(cycle: u64, horizon: usize) -> msg::Reference {
        let now = msg::PreviewPoint::from_reference(&Reference {
            pos_ned_m: Vector3::new(0.0, 0.0, -20.0),
            vel_ned_m_s: Vector3::zeros(),
            heading_rad: 0.0,
            speed_m_s: 0.0,
        });
        let mut r = msg::Reference { now, preview_len: (horizon + 1) as u32, ..Default::default() };
        r.header.cycle = cycle;
        r.header.flags = msg::flags::ARMED;
        r.preview[..=horizon].fill(now);
        r
    }

    fn estimate(cycle: u64, x: [f64; 12]) -> msg::StateEstimate {
        msg::StateEstimate { header: msg::Header { cycle, ..Default::default() }, x, ..Default::default() }
    }

    #[test]
    fn on_the_hover_reference_the_stage_solves_every_mth_cycle_within_its_bounds() {
        let cfg = OuterConfig::default();
        let every = (cfg.ts_s / InnerConfig::default().ts_s).round() as u64;
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let mut s = stage(kind, &cfg);
            // On the reference: nothing to correct.
            let (sp, st) = s.step(&estimate(0, [0.0; 12]), &hover(0, cfg.horizon)).unwrap();
            assert_eq!((st.solved, st.state, st.header.source), (1, 1, Source::MpcOuter as u32));
            assert!(
                sp.throttle_dev.abs() < 1e-6 && sp.att_err_cmd_rad.iter().all(|a| a.abs() < 1e-6),
                "{kind:?}: {sp:?}"
            );
            // 2 m east and 1 m low: a finite command within the tilt and throttle limits, towards the point.
            let mut x = [0.0; 12];
            x[1] = 2.0;
            x[2] = 1.0;
            let trim = s.trim.inputs.throttle;
            for k in 1..=2 * every {
                let (sp, st) = s.step(&estimate(k, x), &hover(k, cfg.horizon)).unwrap();
                assert_eq!(st.solved == 1, k % every == 0, "{kind:?}: cycle {k} solved {}", st.solved);
                assert_eq!(sp.header.cycle, k);
                let all = [sp.throttle_dev, sp.throttle_floor].into_iter().chain(sp.att_err_cmd_rad);
                assert!(all.into_iter().all(f64::is_finite), "{kind:?}: {sp:?}");
                let throttle = trim + sp.throttle_dev;
                assert!(
                    (cfg.throttle_min - 1e-9..=cfg.throttle_max + 1e-9).contains(&throttle),
                    "{kind:?}: {throttle}"
                );
                let tilt = sp.att_err_cmd_rad[0].hypot(sp.att_err_cmd_rad[1]);
                assert!(tilt <= cfg.tilt_max_deg.to_radians() + 1e-9, "{kind:?}: tilt {tilt}");
                if k == every {
                    // Low: more thrust; east of the point: a tilt.
                    assert!(sp.throttle_dev > 0.0 && tilt > 1e-4, "{kind:?}: {sp:?}");
                }
            }
        }
    }

    #[test]
    fn after_a_throttle_it_did_not_command_the_loop_moves_from_it_at_its_rate() {
        let cfg = OuterConfig::default();
        let step = cfg.throttle_rate_max_per_s * cfg.ts_s;
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let mut s = stage(kind, &cfg);
            let mut x = [0.0; 12];
            x[2] = 3.0; // 3 m low: the loop wants more thrust
            let trim = s.trim.inputs.throttle;
            for k in 0..6 {
                s.step(&estimate(k, x), &hover(k, cfg.horizon)).unwrap();
            }
            // The fallback had applied a throttle well below.
            let applied = trim - 0.2;
            for k in 6..8 {
                s.on_applied(&[applied, 0.0, 0.0, 0.0]);
                let (sp, st) = s.step(&estimate(k, x), &hover(k, cfg.horizon)).unwrap();
                let d = (trim + sp.throttle_dev - applied).abs();
                // The held setpoint (no solve) is the applied throttle; the solve moves one step.
                let bound = if st.solved == 1 { step } else { 0.0 };
                assert!(d <= bound + 1e-9, "{kind:?}: cycle {k}: throttle {d} from the applied one (bound {bound})");
            }
        }
    }

    #[test]
    fn a_disarmed_reference_passes_through_without_a_solve() {
        let cfg = OuterConfig::default();
        let mut s = stage(ControllerKind::Mpc, &cfg);
        let mut r = hover(0, cfg.horizon);
        r.header.flags &= !msg::flags::ARMED;
        let (sp, st) = s.step(&estimate(0, [0.0; 12]), &r).unwrap();
        assert_eq!(st.solved, 0);
        assert_eq!((sp.throttle_dev, sp.att_err_cmd_rad), (0.0, [0.0; 3]));
    }

    #[test]
    fn a_non_finite_estimate_is_refused_by_the_stage_naming_the_field_and_the_loop_is_not_poisoned() {
        let cfg = OuterConfig::default();
        let every = (cfg.ts_s / InnerConfig::default().ts_s).round() as u64;
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let mut s = stage(kind, &cfg);
            let mut x = [0.0; 12];
            x[4] = f64::NAN;
            let e = s.step(&estimate(0, x), &hover(0, cfg.horizon)).expect_err("refused");
            assert!(
                matches!(e, StageError::NotFinite(msg::NotFiniteInput { input: "estimate", field: "x", .. })),
                "{kind:?}: {e}"
            );
            assert!(e.to_string().contains("`x` is not finite"), "{e}");
            for k in 0..=every {
                let (sp, st) = s.step(&estimate(k, [0.0; 12]), &hover(k, cfg.horizon)).unwrap();
                if st.solved == 1 {
                    use bus::msg::Validate;
                    assert!(sp.check().is_ok(), "{kind:?}: cycle {k}: {sp:?}");
                }
            }
        }
    }

    #[test]
    fn the_rotations_vane_need_is_what_the_attitude_loop_spends_to_start_turning() {
        // At every level point of the schedule: a tilt ramp about an axis needs that axis's vane
        // (elevator for pitch, aileron for roll) and little of the other; the need is that of
        // accelerating the body, of the order of the rate reached over the loop's lag times the
        // inverse of the vane's angular authority 1 / (τ b) (0.70 of it with the default weights:
        // the loop's response is not first order).
        let v = Vehicle::nominal();
        let inner = InnerConfig::default();
        let design = AttitudeLoopDesign { ts_s: inner.ts_s, q: &inner.q, r: &inner.r };
        let schedule = Schedule::on_grid(&v, FlightMode::Hover, &PointsConfig::default()).unwrap();
        for t in schedule.level_points() {
            let models = LoopModels::new(&v, &linearise(&v, t), inner.ts_s, 0.02);
            let need = design.ramp_vane_need(&models).unwrap();
            let lag = design.lag(&models).unwrap();
            for (axis, vane) in [(0, 0), (1, 1)] {
                // Rate row 3 + axis of the attitude model: the vane's angular acceleration per rad.
                let b = models.inner.B[(3 + axis, vane)] / inner.ts_s;
                let first_order = 1.0 / (lag[axis] * b);
                let ratio = need[(vane, axis)] / first_order;
                assert!((0.5..=1.0).contains(&ratio), "{} m/s, axis {axis}: {ratio}\n{need}", t.speed_m_s);
                let other = need[(1 - vane, axis)].abs();
                assert!(
                    other < 0.2 * need[(vane, axis)].abs(),
                    "{} m/s, axis {axis}: cross {other}\n{need}",
                    t.speed_m_s
                );
            }
        }
    }

    #[test]
    fn a_period_or_horizon_that_does_not_fit_is_refused_naming_the_key() {
        let v = Vehicle::nominal();
        let inner = InnerConfig::default();
        let design = AttitudeLoopDesign { ts_s: inner.ts_s, q: &inner.q, r: &inner.r };
        let build = |cfg: &OuterConfig| {
            OuterStage::new(ControllerKind::Mpc, &v, FlightMode::Hover, cfg, &design, &MpcSettings::default())
        };
        let e = build(&OuterConfig { ts_s: 0.015, ..Default::default() }).err().expect("refused").to_string();
        assert!(e.contains("cascade.outer.ts_s") && e.contains("whole multiple"), "{e}");
        let e =
            build(&OuterConfig { horizon: MAX_PREVIEW + 1, ..Default::default() }).err().expect("refused").to_string();
        assert!(e.contains("cascade.outer.horizon"), "{e}");
    }
}
