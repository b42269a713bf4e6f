//! The in-process closed loop (`dfuav-stack sim`): scenario → plant → cascade, one control cycle at
//! a time, logged every cycle, summarised with the paper's metrics. A pure function of the
//! configuration and the seed.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use bus::msg::Validate;
use control::tracker::ControllerKind;
use dfuav::uncertainty::Perturbation;
use dfuav::{Inputs, Vehicle};
use nalgebra::Vector3;
use runfile::{SimConfig, write_run_file};

use crate::cascade::Cascade;
use crate::mission::{Mission, Recorder};
use crate::summary::{Axes, Factor, OutcomeSummary, ScheduleSummary, SolverStats, Solvers, Summary};

/// One logged control cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightRow {
    /// Cycle index.
    pub cycle: u64,
    /// [s] time.
    pub t_s: f64,
    /// [m] [NED] true position.
    pub pos_ned_m: Vector3<f64>,
    /// [m] [NED] reference position.
    pub ref_ned_m: Vector3<f64>,
    /// [m/s] [NED] true velocity.
    pub vel_ned_m_s: Vector3<f64>,
    /// [rad] attitude error against the commanded attitude, in the paper's axes (φ about the duct axis, θ, ψ).
    pub att_err_paper_rad: Vector3<f64>,
    /// The command applied this cycle (the attitude loop's, or the one held on a missed deadline).
    pub cmd: Inputs,
    /// The command the actuators were given this cycle: `cmd` of h_s cycles before (input delay).
    pub effective: Inputs,
    /// Who commanded the cycle (the flight log's `control` column).
    pub control: Control,
    /// d̂ (N, N·m, body).
    pub d_hat: [f64; 6],
    /// Source of the attitude loop's move (0 QP/law, 1 shifted plan, 2 LQR).
    pub inner_source: u8,
    /// Solver iterations of the attitude loop.
    pub inner_iterations: u32,
    /// [-] the throttle floor the position loop enforced at its last solve (it follows the trim).
    pub throttle_floor: f64,
    /// [m/s] scheduling speed of the operating point in force.
    pub trim_speed_m_s: f64,
    /// False once the vehicle has landed and been disarmed (idle actuators).
    pub armed: bool,
}

/// Who commanded a cycle: the flight log's `control` column (`0` the loop, `1` held, `2` the
/// fallback).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// The attitude loop's command, in time.
    Loop,
    /// The last valid command held over the cycle (a missed deadline).
    Held,
    /// The supervisor's fallback (the LQR hold).
    Fallback,
}

impl Control {
    /// Who commanded the cycle whose ground truth carries header flags `flags` (the fallback's
    /// flag wins over the held one).
    pub fn of_flags(flags: u32) -> Self {
        if flags & bus::msg::flags::FALLBACK != 0 {
            Control::Fallback
        } else if flags & bus::msg::flags::HELD != 0 {
            Control::Held
        } else {
            Control::Loop
        }
    }

    /// The code in the flight log.
    pub fn code(self) -> u8 {
        match self {
            Control::Loop => 0,
            Control::Held => 1,
            Control::Fallback => 2,
        }
    }
}

/// What a run produced.
pub struct SimResult {
    /// The run's configuration.
    pub config: SimConfig,
    /// Every cycle.
    pub rows: Vec<FlightRow>,
    /// The summary document (summary.json).
    pub summary: Summary,
    /// [s] wall time of the cycles alone (design, start-up and writing excluded).
    pub loop_wall_s: f64,
}

/// Flies the scenario in-process: the same stages, mission and recorder as the multi-process
/// stack, called in the order the stack's lockstep schedule runs them.
pub fn run(cfg: &SimConfig) -> Result<SimResult> {
    cfg.validate()?;
    let v = Vehicle::new(cfg.vehicle.clone()).context("nominal vehicle")?;
    let mut cascade = Cascade::new(cfg.controller, &v, cfg.schedule_mode(), &cfg.tuning())
        .with_context(|| format!("designing the controllers of the {} scenario", cfg.scenario.name()))?;
    let mut plant = cfg.plant(&v)?;
    let mut mission = Mission::new(cfg, &v)?;
    let mut rec = Recorder::new(cfg, &v)?;
    let t0 = std::time::Instant::now();
    for k in 0..mission.cycles() {
        let r = mission.reference(k)?;
        let m = plant.measure_msg(&r.header);
        let c = cascade
            .step(&m, &r)
            .with_context(|| format!("control cycle {k} (t = {:.2} s)", k as f64 * plant.cycle_s()))?;
        let truth = plant.apply(&c.cmd);
        mission.observe(&m, &r);
        if !rec.record(&r, &c, truth.check().is_ok().then_some(&truth)) {
            break;
        }
    }
    let loop_wall_s = t0.elapsed().as_secs_f64();
    Ok(SimResult { loop_wall_s, ..rec.finish()? })
}

/// What the recorder knows of a flight besides its rows.
pub(crate) struct FlightEnd<'a> {
    pub(crate) diverged_at: Option<f64>,
    pub(crate) solver: (SolverStats, SolverStats),
    pub(crate) perturbation: Option<&'a Perturbation>,
    pub(crate) outcome: OutcomeSummary,
    pub(crate) schedule: ScheduleSummary,
}

pub(crate) fn summarise(cfg: &SimConfig, v: &Vehicle, rows: &[FlightRow], end: FlightEnd) -> Summary {
    let FlightEnd { diverged_at, solver, perturbation, outcome, schedule } = end;
    let n = rows.len().max(1) as f64;
    let mut se = [0.0f64; 6];
    let mut ae = [0.0f64; 6];
    for r in rows {
        let dp = r.pos_ned_m - r.ref_ned_m;
        let errs = [dp.x, dp.y, dp.z, r.att_err_paper_rad.x, r.att_err_paper_rad.y, r.att_err_paper_rad.z];
        for i in 0..6 {
            se[i] += errs[i] * errs[i];
            ae[i] += errs[i].abs();
        }
    }
    let obj = |a: &[f64; 6]| Axes::from_array(a.map(|v| v / n));
    // Constraint violation of the commands: box and rate bounds the loops enforce.
    let lim = v.vane_limit_rad;
    let vane_step = v.vane_rate_limit_rad_s * cfg.cascade.inner.ts_s;
    let thr_step = cfg.cascade.outer.throttle_rate_max_per_s * cfg.cascade.outer.ts_s;
    let mut viol = 0.0f64;
    let mut viol_at: Option<f64> = None;
    let mut tv = [0.0f64; 4];
    let mut prev: Option<Inputs> = None;
    for r in rows.iter().filter(|r| r.armed) {
        let u = r.cmd;
        let mut v = (r.throttle_floor - u.throttle).max(u.throttle - cfg.cascade.outer.throttle_max);
        for d in [u.aileron_rad, u.elevator_rad, u.rudder_rad] {
            v = v.max(d.abs() - lim);
        }
        if let Some(p) = prev {
            let du = u.to_vector() - p.to_vector();
            v = v.max(du[0].abs() - thr_step);
            for i in 1..4 {
                v = v.max(du[i].abs() - vane_step);
            }
            for i in 0..4 {
                tv[i] += du[i].abs();
            }
        }
        if v > viol {
            viol = v;
            viol_at = Some(r.t_s);
        }
        prev = Some(u);
    }
    Summary {
        format: crate::summary::FORMAT.to_owned(),
        scenario: cfg.scenario,
        controller: cfg.controller,
        disturbance: cfg.disturbance,
        seed: cfg.seed,
        mode: cfg.scenario.mode(),
        duration_s: rows.last().map_or(0.0, |r| r.t_s),
        cycles: rows.len(),
        diverged: diverged_at.is_some(),
        diverged_at_s: diverged_at,
        landed_at_s: rows.iter().find(|r| !r.armed).map(|r| r.t_s),
        mse: obj(&se),
        mae: obj(&ae),
        position_error_by_motion: {
            let t: Vec<f64> = rows.iter().map(|r| r.t_s).collect();
            let re: Vec<[f64; 3]> = rows.iter().map(|r| r.ref_ned_m.into()).collect();
            let er: Vec<[f64; 3]> = rows.iter().map(|r| (r.pos_ned_m - r.ref_ned_m).into()).collect();
            crate::summary::ErrorByMotion::of(&t, &re, &er)
        },
        units: "mse/mae: m², m and rad², rad; attitude errors against the commanded attitude, paper axes".to_owned(),
        max_constraint_violation: viol.max(0.0),
        max_constraint_violation_at_s: viol_at,
        input_total_variation: tv,
        solver: Solvers { inner: solver.0, outer: solver.1 },
        perturbation: perturbation
            .map(|p| p.factors.iter().map(|(k, f)| Factor { parameter: (*k).to_owned(), factor: *f }).collect()),
        outcome,
        schedule,
        faults: None,
        recovery: None,
    }
}

impl SimResult {
    /// The flight log as CSV (one row per control cycle, SI units, radians).
    pub fn flight_csv(&self) -> String {
        let mut s = String::with_capacity(self.rows.len() * 300);
        s.push_str("cycle,t_s,mode,pos_n_m,pos_e_m,pos_d_m,ref_n_m,ref_e_m,ref_d_m,vel_n_m_s,vel_e_m_s,vel_d_m_s,");
        s.push_str("att_err_phi_rad,att_err_theta_rad,att_err_psi_rad,throttle,aileron_rad,elevator_rad,rudder_rad,");
        s.push_str(
            "d_fx_n,d_fy_n,d_fz_n,d_mx_n_m,d_my_n_m,d_mz_n_m,inner_source,inner_iterations,trim_speed_m_s,armed,",
        );
        s.push_str("eff_throttle,eff_aileron_rad,eff_elevator_rad,eff_rudder_rad,control\n");
        let mode = self.config.scenario.mode().name();
        for r in &self.rows {
            let _ = write!(s, "{},{},{mode}", r.cycle, r.t_s);
            for v in r
                .pos_ned_m
                .iter()
                .chain(r.ref_ned_m.iter())
                .chain(r.vel_ned_m_s.iter())
                .chain(r.att_err_paper_rad.iter())
            {
                let _ = write!(s, ",{v}");
            }
            for v in r.cmd.to_vector().iter().chain(r.d_hat.iter()) {
                let _ = write!(s, ",{v}");
            }
            let _ = write!(s, ",{},{},{},{}", r.inner_source, r.inner_iterations, r.trim_speed_m_s, u8::from(r.armed));
            for v in r.effective.to_vector().iter() {
                let _ = write!(s, ",{v}");
            }
            let _ = write!(s, ",{}", r.control.code());
            s.push('\n');
        }
        s
    }

    /// summary.md: the run's tables for a reader.
    pub fn summary_md(&self) -> String {
        use crate::summary::{json_number, shown};
        let j = &self.summary;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# {} / {} / {} (seed {})\n",
            j.scenario.name(),
            law_name(j.controller),
            j.disturbance.name(),
            j.seed
        );
        let _ = writeln!(s, "{} cycles, {:.2} s simulated, diverged: {}\n", j.cycles, shown(j.duration_s), j.diverged);
        let o = &j.outcome;
        let _ = writeln!(s, "outcome: {}\n", j.verdict());
        for f in &o.failures {
            let _ = writeln!(s, "- {} at {:.2} s: {}", f.reason.name(), shown(f.at_s), f.detail);
        }
        let bounds = |a: &crate::summary::PerActuator<f64>| {
            crate::outcome::ACTUATORS
                .iter()
                .zip(a.to_array())
                .map(|(name, v)| format!("{name} {:.2}", shown(v)))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let touchdown = match &o.touchdown {
            Some(t) => format!(
                "at {:.2} s, {:.2} m/s down, tilt {:.1} deg",
                shown(t.at_s),
                shown(t.vertical_speed_m_s),
                shown(t.tilt_deg)
            ),
            None => "none".to_owned(),
        };
        let _ = writeln!(
            s,
            "{}max position error {:.3} m at {:.2} s, max attitude error {:.2} deg at {:.2} s; touchdown {touchdown}; max tilt on the ground {:.1} deg",
            if o.failures.is_empty() { "" } else { "\n" },
            shown(o.max_position_error_m),
            shown(o.max_position_error_at_s),
            shown(o.max_attitude_error_deg),
            shown(o.max_attitude_error_at_s),
            shown(o.max_ground_tilt_deg),
        );
        let _ = writeln!(s, "time on actuator bounds [s]: {}", bounds(&o.time_on_bounds_s));
        let _ = writeln!(
            s,
            "worst {} s window on bounds [-]: {}\n",
            json_number(o.criteria.actuator_window_s),
            bounds(&o.worst_window_fraction_on_bounds)
        );
        let _ = writeln!(
            s,
            "| metric | N [m] | E [m] | D [m] | φ [deg] | θ [deg] | ψ [deg] |\n|---|---|---|---|---|---|---|"
        );
        for (m, o) in [("mse", &j.mse), ("mae", &j.mae)] {
            let deg =
                if m == "mse" { 180.0f64.powi(2) / std::f64::consts::PI.powi(2) } else { 180.0 / std::f64::consts::PI };
            let _ = writeln!(
                s,
                "| {} | {:.4e} | {:.4e} | {:.4e} | {:.4e} | {:.4e} | {:.4e} |",
                m.to_uppercase(),
                shown(o.n),
                shown(o.e),
                shown(o.d),
                shown(o.phi) * deg,
                shown(o.theta) * deg,
                shown(o.psi) * deg
            );
        }
        let _ = writeln!(s, "\n(MSE of angles in deg², MAE in deg.)\n");
        let _ = writeln!(
            s,
            "| reference | share of time | position MSE [m²] | share of squared error |\n|---|---|---|---|"
        );
        for (name, c) in j.position_error_by_motion.classes() {
            let _ = writeln!(
                s,
                "| {name} | {:.1} % | {:.4e} | {:.1} % |",
                shown(c.time_fraction) * 100.0,
                c.position_mse_m2.unwrap_or(f64::NAN),
                c.error_fraction.unwrap_or(f64::NAN) * 100.0
            );
        }
        let _ = writeln!(s);
        let _ = writeln!(s, "max constraint violation: {:.3e}", shown(j.max_constraint_violation));
        for (lp, o) in [("inner", &j.solver.inner), ("outer", &j.solver.outer)] {
            let _ = writeln!(
                s,
                "{lp} loop: p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs, iterations p50 {}, failures {}",
                shown(o.p50_us),
                shown(o.p99_us),
                shown(o.max_us),
                o.iterations_p50,
                o.failures
            );
        }
        s
    }

    /// Writes config.toml, flight.csv, summary.json and summary.md into `dir`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating the run directory {}", dir.display()))?;
        let c = &self.config;
        write_run_file(c, &dir.join("config.toml"))?;
        let files = [
            ("flight.csv", self.flight_csv()),
            ("summary.json", self.summary.to_json()?),
            ("summary.md", self.summary_md()),
        ];
        for (name, text) in files {
            let p = dir.join(name);
            std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
        }
        let title = format!("{} {} {}", c.scenario.name(), law_name(c.controller).to_uppercase(), c.disturbance.name());
        crate::figures::flight(&dir.join("figures"), &title, &self.rows).context("drawing the figures")?;
        Ok(())
    }
}

/// A law's name in files and reports (`mpc`, `lqti`).
pub fn law_name(c: ControllerKind) -> &'static str {
    match c {
        ControllerKind::Mpc => "mpc",
        ControllerKind::Lqti => "lqti",
    }
}
