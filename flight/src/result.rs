//! What a flight produced (`SimResult`: its configuration, flight log and summary), the summary's
//! metrics computed from the log (`summarise`), and the files of a run (`SimResult::write`:
//! config.toml, flight.csv, summary.json, summary.md and the figures). The same for `sim` and the
//! stack: the `mission::Recorder` of either ends in it.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use control::tracker::ControllerKind;
use dfuav::uncertainty::Perturbation;
use dfuav::{Inputs, Vehicle};
use runfile::{SimConfig, write_run_file};

use crate::row::FlightRow;
use crate::summary::{Axes, Factor, OutcomeSummary, ScheduleSummary, SolverStats, Solvers, Summary};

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
