//! The tuning of the controller cascade (`[cascade]`): the estimator's noise model, the
//! position and attitude loops, and the designers that build each stage from it.

use control::mpc::MpcSettings;
use control::tracker::ControllerKind;
use dfuav::Vehicle;
use dfuav::schedule::{PointClass, PointsConfig};
use dfuav::trim::FlightMode;
use estimator::EstimatorConfig;
use estimator::stage::{EstimatorStage, Rates};
use mpc_inner::InnerConfig;
use mpc_inner::stage::InnerStage;
use mpc_outer::OuterConfig;
use mpc_outer::stage::OuterStage;

/// Tuning of the whole cascade.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CascadeConfig {
    /// Fly about the reference's accelerated trim (its acceleration, tilt, throttle and vanes on
    /// the nominal model, fed forward to every stage) rather than about the level trim of its
    /// scheduling speed; false is the paper's LQTI + KF baseline structure.
    pub feedforward: bool,
    /// Estimator noise model.
    pub estimator: EstimatorConfig,
    /// Position loop.
    pub outer: OuterConfig,
    /// Attitude loop.
    pub inner: InnerConfig,
    /// QP solver settings of both MPCs.
    pub solver: MpcSettings,
    /// The operating points: the spacing of the level points (absent: 2.5 m/s) and, per class of
    /// point (hover, transition, cruise), multipliers of the shared position and input weights,
    /// applied when each point's loops are designed (`tune`'s step 3; absent: 1, every point with
    /// the same weights).
    #[serde(skip_serializing_if = "PointsConfig::is_default")]
    pub points: PointsConfig,
    /// Input delay h_s the controllers know of, in cycles: the estimator predicts with the input
    /// actually applied, and the loops act on the state predicted over the commands in flight.
    /// Set by the run from its disturbance set (not a tuning key).
    #[serde(skip)]
    pub input_delay_cycles: usize,
}

impl Default for CascadeConfig {
    fn default() -> Self {
        Self {
            feedforward: true,
            estimator: EstimatorConfig::default(),
            outer: OuterConfig::default(),
            inner: InnerConfig::default(),
            solver: MpcSettings::default(),
            points: PointsConfig::default(),
            input_delay_cycles: 0,
        }
    }
}

/// Why the cascade could not be built or stepped.
#[derive(Debug, thiserror::Error)]
pub enum CascadeError {
    /// The estimator stage.
    #[error("estimator: {0}")]
    Estimator(#[from] estimator::stage::StageError),
    /// The position-loop stage.
    #[error("position loop: {0}")]
    Outer(#[from] mpc_outer::stage::StageError),
    /// The attitude-loop stage.
    #[error("attitude loop: {0}")]
    Inner(#[from] mpc_inner::stage::StageError),
    /// A stage could not be designed with this tuning: the design's own message, and the keys
    /// that shape it.
    #[error("{stage}: {cause}; this tuning cannot be designed: check {keys}")]
    Design {
        /// Which stage.
        stage: &'static str,
        /// The design's failure.
        cause: String,
        /// The tuning keys the design depends on.
        keys: String,
    },
}

/// The tuning keys a loop's design depends on, for `law`, as a list for a message.
fn design_keys(section: &str, kind: ControllerKind) -> String {
    let keys: &[&str] = match kind {
        ControllerKind::Mpc => &["q", "r", "r_delta", "horizon", "move_block", "ts_s", "mpc_integral", "q_int"],
        ControllerKind::Lqti => &["q_int", "q", "r", "ts_s"],
    };
    keys.iter().map(|k| format!("`cascade.{section}.{k}`")).collect::<Vec<_>>().join(", ")
}

/// Collects every invalid tuning key (each check is written so that NaN fails it).
struct Checks(Vec<String>);

impl Checks {
    fn scalar(&mut self, key: &str, v: f64, ok: bool, rule: &str) {
        if !ok || v.is_nan() {
            self.0.push(format!("`{key}` = {v} is invalid: {rule}"));
        }
    }
    fn positive(&mut self, key: &str, v: f64, hi: f64) {
        self.scalar(key, v, v > 0.0 && v <= hi, &format!("use a finite value in (0, {hi}]"));
    }
    fn weights(&mut self, key: &str, w: &[f64], zero_ok: bool, why: &str) {
        let ok = |x: f64| x.is_finite() && x <= 1e12 && if zero_ok { x >= 0.0 } else { x > 0.0 };
        if !w.iter().all(|&x| ok(x)) {
            let range = if zero_ok { "[0, 1e12]" } else { "(0, 1e12]" };
            self.0.push(format!("`{key}` = {w:?} is invalid: every entry must be finite and in {range} ({why})"));
        }
    }
    fn count(&mut self, key: &str, v: usize, lo: usize, hi: usize, why: &str) {
        if !(lo..=hi).contains(&v) {
            self.0.push(format!("`{key}` = {v} is invalid: use {lo} to {hi} ({why})"));
        }
    }
}

impl CascadeConfig {
    /// Checks every tuning key before anything is designed, so that a tuning no design can use
    /// is refused at start naming its key (rather than failing, or iterating, inside a design).
    /// Reports all problems at once.
    pub fn validate(&self) -> anyhow::Result<()> {
        let mut c = Checks(Vec::new());
        let e = &self.estimator;
        for (k, v) in [
            ("pos_var_m2", e.pos_var_m2),
            ("vel_var_m2_s2", e.vel_var_m2_s2),
            ("att_var_rad2", e.att_var_rad2),
            ("rate_var_rad2_s2", e.rate_var_rad2_s2),
        ] {
            c.scalar(
                &format!("cascade.estimator.{k}"),
                v,
                v.is_finite() && (0.0..=1e6).contains(&v),
                "use a finite variance in [0, 1e6]",
            );
        }
        // A disturbance without a random walk is a constant the filter cannot learn (its modes stay
        // at 1); a sensor without noise makes the innovation covariance singular.
        c.positive("cascade.estimator.force_walk_m_s2", e.force_walk_m_s2, 1e3);
        c.positive("cascade.estimator.torque_walk_rad_s2", e.torque_walk_rad_s2, 1e3);
        c.positive("cascade.estimator.meas_pos_m", e.meas_pos_m, 1e3);
        c.positive("cascade.estimator.meas_vel_m_s", e.meas_vel_m_s, 1e3);
        c.positive("cascade.estimator.meas_att_deg", e.meas_att_deg, 180.0);
        c.positive("cascade.estimator.meas_rate_deg_s", e.meas_rate_deg_s, 1e4);
        let i = &self.inner;
        c.scalar("cascade.inner.ts_s", i.ts_s, i.ts_s >= 1e-4 && i.ts_s <= 1.0, "use a period in [0.0001, 1] s");
        c.count("cascade.inner.horizon", i.horizon, 1, 500, "MPC steps");
        c.count("cascade.inner.move_block", i.move_block, 1, i.horizon.max(1), "at most the horizon");
        c.weights("cascade.inner.q", &i.q, true, "state weights");
        c.weights("cascade.inner.r", &i.r, false, "the input weight must be positive definite");
        c.weights("cascade.inner.r_delta", &i.r_delta, true, "input-increment weights");
        c.weights(
            "cascade.inner.q_int",
            &i.q_int,
            false,
            "an integrator without weight is a mode the LQTI cannot stabilise",
        );
        let o = &self.outer;
        c.scalar("cascade.outer.ts_s", o.ts_s, o.ts_s >= 1e-4 && o.ts_s <= 10.0, "use a period in [0.0001, 10] s");
        c.count(
            "cascade.outer.horizon",
            o.horizon,
            1,
            bus::msg::MAX_PREVIEW,
            "MPC steps; the reference message previews that many points",
        );
        c.count("cascade.outer.move_block", o.move_block, 1, o.horizon.max(1), "at most the horizon");
        c.weights("cascade.outer.q", &o.q, true, "state weights");
        c.weights("cascade.outer.r", &o.r, false, "the input weight must be positive definite");
        c.weights("cascade.outer.r_delta", &o.r_delta, true, "input-increment weights");
        c.scalar(
            "cascade.outer.q_tilt",
            o.q_tilt,
            o.q_tilt.is_finite() && (0.0..=1e6).contains(&o.q_tilt),
            "use a finite tilt-state weight in [0, 1e6] (used with inner_lag)",
        );
        c.scalar(
            "cascade.outer.vane_authority",
            o.vane_authority,
            (0.0..=1.0).contains(&o.vane_authority),
            "use a fraction of the vane limit in (0, 1], or 0 for none",
        );
        c.scalar(
            "cascade.outer.vane_bias_tau_s",
            o.vane_bias_tau_s,
            o.vane_bias_tau_s.is_finite() && (0.0..=100.0).contains(&o.vane_bias_tau_s),
            "use a filter time constant in (0, 100] s, or 0 for none",
        );
        c.weights(
            "cascade.outer.q_int",
            &o.q_int,
            false,
            "an integrator without weight is a mode the LQTI cannot stabilise",
        );
        c.scalar(
            "cascade.outer.tilt_max_deg",
            o.tilt_max_deg,
            o.tilt_max_deg > 0.0 && o.tilt_max_deg <= 90.0,
            "use (0, 90] deg",
        );
        c.positive("cascade.outer.tilt_rate_max_deg_s", o.tilt_rate_max_deg_s, 1e4);
        c.scalar(
            "cascade.outer.throttle_min",
            o.throttle_min,
            (0.0..1.0).contains(&o.throttle_min),
            "use a throttle in [0, 1)",
        );
        c.scalar(
            "cascade.outer.throttle_max",
            o.throttle_max,
            o.throttle_max > o.throttle_min && o.throttle_max <= 1.0,
            &format!("use a throttle above `cascade.outer.throttle_min` = {} and at most 1", o.throttle_min),
        );
        c.positive("cascade.outer.throttle_rate_max_per_s", o.throttle_rate_max_per_s, 1e4);
        if let Err(rule) = self.points.check_grid() {
            c.scalar("cascade.points.level_spacing_m_s", self.points.level_spacing_m_s, false, &rule);
        }
        for class in PointClass::ALL {
            let w = self.points.of(class);
            for (k, v) in [("position_weight", w.position_weight), ("input_weight", w.input_weight)] {
                c.scalar(
                    &format!("cascade.points.{}.{k}", class.key()),
                    v,
                    v > 0.0 && v <= 1e3,
                    "use a finite multiplier of the shared weight in (0, 1000] (1 leaves it as it is)",
                );
            }
        }
        let s = &self.solver;
        c.count("cascade.solver.max_iter", s.max_iter as usize, 1, 10_000, "interior-point iterations per solve");
        c.scalar(
            "cascade.solver.tol_gap",
            s.tol_gap,
            s.tol_gap >= 1e-14 && s.tol_gap <= 1e-2,
            "use a tolerance in [1e-14, 1e-2]",
        );
        c.scalar(
            "cascade.solver.tol_feas",
            s.tol_feas,
            s.tol_feas >= 1e-14 && s.tol_feas <= 1e-2,
            "use a tolerance in [1e-14, 1e-2]",
        );
        if let Some(t) = s.time_limit_s {
            c.scalar(
                "cascade.solver.time_limit_s",
                t,
                t > 0.0 && t <= 10.0,
                "use a budget in (0, 10] s, or leave it out",
            );
        }
        match c.0.len() {
            0 => Ok(()),
            1 => Err(anyhow::anyhow!("{}", c.0[0])),
            n => Err(anyhow::anyhow!("{n} invalid tuning keys:\n  {}", c.0.join("\n  "))),
        }
    }

    /// The keys a loop's design depends on, with the per-point multipliers when they are set.
    fn keys(&self, section: &str, kind: ControllerKind) -> String {
        let keys = design_keys(section, kind);
        if self.points.is_unit() { keys } else { format!("{keys} and the multipliers `cascade.points.*`") }
    }

    /// The estimator stage of this tuning.
    pub fn estimator_stage(&self, v: &Vehicle, mode: FlightMode) -> Result<EstimatorStage, CascadeError> {
        let rates = Rates { inner_ts_s: self.inner.ts_s, outer_ts_s: self.outer.ts_s };
        EstimatorStage::new(v, mode, &self.estimator, rates, self.input_delay_cycles, &self.points).map_err(|e| match e
        {
            estimator::stage::StageError::Observer(e) => CascadeError::Design {
                stage: "estimator",
                cause: e.to_string(),
                keys: "the noise model `cascade.estimator.*` and `cascade.inner.ts_s`".into(),
            },
            e => e.into(),
        })
    }

    /// The position-loop stage of this tuning.
    pub fn outer_stage(&self, kind: ControllerKind, v: &Vehicle, mode: FlightMode) -> Result<OuterStage, CascadeError> {
        let inner = mpc_outer::stage::AttitudeLoopDesign { ts_s: self.inner.ts_s, q: &self.inner.q, r: &self.inner.r };
        OuterStage::scheduled(kind, v, mode, &self.outer, &inner, &self.solver, &self.points).map_err(|e| match e {
            mpc_outer::stage::StageError::Loop(e) => {
                CascadeError::Design { stage: "position loop", cause: e.to_string(), keys: self.keys("outer", kind) }
            }
            e @ mpc_outer::stage::StageError::AttitudeResponse(_) => CascadeError::Design {
                stage: "position loop",
                cause: e.to_string(),
                keys: "the attitude loop's weights `cascade.inner.q`, `cascade.inner.r` and `cascade.inner.ts_s`"
                    .into(),
            },
            e => e.into(),
        })
    }

    /// The attitude-loop stage of this tuning.
    pub fn inner_stage(&self, kind: ControllerKind, v: &Vehicle, mode: FlightMode) -> Result<InnerStage, CascadeError> {
        InnerStage::scheduled(kind, v, mode, &self.inner, self.outer.ts_s, &self.solver, &self.points).map_err(|e| {
            match e {
                mpc_inner::stage::StageError::Loop(e) => CascadeError::Design {
                    stage: "attitude loop",
                    cause: e.to_string(),
                    keys: self.keys("inner", kind),
                },
                e => e.into(),
            }
        })
    }
}
