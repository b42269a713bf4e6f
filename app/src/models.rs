//! `dfuav-stack models` and `dfuav-stack trims`: the linear models and the trim table, exact f64.

use std::fmt::Write as _;

use anyhow::{Context, Result};
use dfuav::feedforward::{
    AUTHORITY_SEARCH_MAX_M_S2, FEEDFORWARD_THROTTLE_MAX, FEEDFORWARD_VANE_MARGIN, level_acceleration_authority,
};
use dfuav::linear::{INPUT_NAMES, LinearModel, NU, NX, STATE_NAMES, linearise, zoh};
use dfuav::trajectory::{TRANSITION_RAMP_S, TRANSITION_TOP_SPEED_M_S};
use dfuav::trim::{FlightMode, Trim, TrimError, TrimTable, trim_mode};
use dfuav::{TailSitterAngles, Vehicle};
use nalgebra::DMatrix;
use serde_json::{Value, json};

/// Output format of the model commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// Machine-readable, every number with full f64 precision (shortest round-trip form).
    Json,
    /// A readable summary.
    Text,
}

fn rows(m: &DMatrix<f64>) -> Value {
    json!((0..m.nrows()).map(|i| m.row(i).iter().copied().collect::<Vec<f64>>()).collect::<Vec<_>>())
}

fn trim_json(t: &Trim) -> Value {
    let q = t.state.att_ned_from_body.quaternion();
    let paper = TailSitterAngles::from_attitude(&t.state.att_ned_from_body);
    json!({
        "speed_m_s": t.speed_m_s,
        "alpha_rad": t.alpha_rad,
        "body_pitch_rad": t.body_pitch_rad,
        "paper_angles_rad": { "roll": paper.roll_rad, "pitch": paper.pitch_rad, "yaw": paper.yaw_rad },
        "state": {
            "pos_ned_m": t.state.pos_ned_m.as_slice(),
            "vel_body_m_s": t.state.vel_body_m_s.as_slice(),
            "att_ned_from_body_wxyz": [q.w, q.i, q.j, q.k],
            "omega_body_rad_s": t.state.omega_body_rad_s.as_slice(),
        },
        "inputs": {
            "throttle": t.inputs.throttle,
            "aileron_rad": t.inputs.aileron_rad,
            "elevator_rad": t.inputs.elevator_rad,
            "rudder_rad": t.inputs.rudder_rad,
        },
        "residual": t.residual,
        "newton_iterations": t.iterations,
    })
}

/// Everything `models` prints for one mode.
pub struct ModeReport {
    mode: FlightMode,
    trim: Trim,
    model: LinearModel,
    ts_s: Option<f64>,
}

impl ModeReport {
    /// Trims and linearises `mode`.
    pub fn compute(v: &Vehicle, mode: FlightMode, ts_s: Option<f64>) -> Result<Self> {
        if let Some(ts) = ts_s {
            anyhow::ensure!(ts > 0.0 && ts <= 1.0, "--ts-s = {ts} is invalid: the sample time must be in (0, 1] s");
        }
        let trim = trim_mode(v, mode).with_context(|| format!("trimming the {} mode", mode.name()))?;
        let model = linearise(v, &trim);
        Ok(Self { mode, trim, model, ts_s })
    }

    /// The JSON document.
    pub fn to_json(&self, v: &Vehicle) -> Value {
        let a = self.model.a_dyn();
        let b = self.model.b_dyn();
        let ctrb = self.model.controllability();
        let eig: Vec<[f64; 2]> = self.model.eigenvalues().iter().map(|c| [c.re, c.im]).collect();
        let mut doc = json!({
            "format": "dfuav.models.v1",
            "mode": self.mode.name(),
            "vehicle": v.params(),
            "trim": trim_json(&self.trim),
            "state_names": STATE_NAMES,
            "input_names": INPUT_NAMES,
            "state_convention": "x = [pos_ned - pos*, vel_body - vel*, e, omega_body - omega*], q = q* (x) Exp(e), e a body-frame rotation vector; u = inputs - inputs*",
            "A": rows(&a),
            "B": rows(&b),
            "eigenvalues": eig,
            "controllability": ctrb,
        });
        if let Some(ts) = self.ts_s {
            let (ad, bd) = zoh(&a, &b, ts);
            doc["discrete_zoh"] = json!({ "ts_s": ts, "Ad": rows(&ad), "Bd": rows(&bd) });
        }
        doc
    }

    /// A readable summary.
    pub fn to_text(&self) -> String {
        let t = &self.trim;
        let paper = TailSitterAngles::from_attitude(&t.state.att_ned_from_body);
        let mut s = String::new();
        let _ = writeln!(
            s,
            "mode {}: speed {:.4} m/s, alpha {:.3} deg",
            self.mode.name(),
            t.speed_m_s,
            t.alpha_rad.to_degrees()
        );
        let _ = writeln!(
            s,
            "  body pitch {:.3} deg (paper pitch {:.3} deg), throttle {:.5}, elevator {:.3} deg, residual {:.2e}",
            t.body_pitch_rad.to_degrees(),
            paper.pitch_rad.to_degrees(),
            t.inputs.throttle,
            t.inputs.elevator_rad.to_degrees(),
            t.residual
        );
        let c = self.model.controllability();
        let _ = writeln!(s, "  controllability rank {}/{} (PBH min sigma {:.3e})", c.rank, c.n, c.pbh_min_sigma_rel);
        let mut eig = self.model.eigenvalues();
        eig.sort_by(|a, b| a.re.total_cmp(&b.re).then(a.im.total_cmp(&b.im)));
        let e: Vec<String> = eig.iter().map(|c| format!("{:.3}{:+.3}i", c.re, c.im)).collect();
        let _ = writeln!(s, "  eigenvalues of A: {}", e.join(", "));
        let _ = writeln!(s, "  A ({NX}x{NX}), rows {}:", STATE_NAMES.join(" "));
        for (i, name) in STATE_NAMES.iter().enumerate() {
            let r: Vec<String> = (0..NX).map(|j| format!("{:9.4}", self.model.A[(i, j)])).collect();
            let _ = writeln!(s, "  {name:>14} {}", r.join(" "));
        }
        let _ = writeln!(s, "  B ({NX}x{NU}), columns {}:", INPUT_NAMES.join(" "));
        for (i, name) in STATE_NAMES.iter().enumerate() {
            let r: Vec<String> = (0..NU).map(|j| format!("{:10.4}", self.model.B[(i, j)])).collect();
            let _ = writeln!(s, "  {name:>14} {}", r.join(" "));
        }
        s
    }
}

/// [m/s²] What a reference may ask of the vehicle at each level trim of `points`: the level
/// (acceleration, deceleration) whose accelerated trims stay within the feedforward's margins.
fn level_authority(v: &Vehicle, points: &[Trim]) -> Result<Vec<(f64, f64)>, TrimError> {
    points
        .iter()
        .map(|t| Ok((level_acceleration_authority(v, t, true)?, level_acceleration_authority(v, t, false)?)))
        .collect()
}

/// [s] The quickest level speed change between hover and `top_m_s` that the authority allows: ∫
/// dv / a_max(v) by the trapezoid rule over the hover branch of `points` (from hover up to the
/// first speed fold, ordered as the trim table is) with `a_max` the acceleration
/// (`speeding_up`) or deceleration authority of each point (quasi-steady: without the
/// rotation the change of tilt takes); where the authority is at the search's cap
/// ([`AUTHORITY_SEARCH_MAX_M_S2`]) the time is an upper bound. `None` when the branch does not
/// reach `top_m_s` or the authority vanishes on it.
fn quickest_level_change_s(points: &[Trim], authority: &[(f64, f64)], top_m_s: f64, speeding_up: bool) -> Option<f64> {
    let pick = |a: &(f64, f64)| if speeding_up { a.0 } else { a.1 };
    let mut t = 0.0;
    for i in 1..points.len() {
        let (v0, v1) = (points[i - 1].speed_m_s, points[i].speed_m_s);
        if v1 <= v0 {
            return None;
        }
        let (a0, a1) = (pick(&authority[i - 1]), pick(&authority[i]));
        if a0 <= 0.0 || a1 <= 0.0 {
            return None;
        }
        // The last interval is cut at top_m_s (1/a interpolated linearly in speed).
        let v_end = v1.min(top_m_s);
        let w = (v_end - v0) / (v1 - v0);
        let inv_end = 1.0 / a0 + w * (1.0 / a1 - 1.0 / a0);
        t += 0.5 * (1.0 / a0 + inv_end) * (v_end - v0);
        if v1 >= top_m_s {
            return Some(t);
        }
    }
    None
}

/// The trim table from hover to cruise.
pub fn trims(v: &Vehicle, step_deg: f64, format: Format) -> Result<String> {
    anyhow::ensure!(
        step_deg > 0.0 && step_deg <= 10.0,
        "--step-deg = {step_deg} is invalid: the alpha step must be in (0, 10] degrees"
    );
    let table = TrimTable::compute(v, step_deg.to_radians()).context("computing the trim table")?;
    // Folds located on a fine grid whatever the printed step.
    let fine = TrimTable::compute(v, 0.25f64.to_radians()).context("computing the fine trim table")?;
    let folds: Vec<(f64, f64)> =
        fine.speed_folds().into_iter().map(|(i, sp)| (fine.points[i].alpha_rad.to_degrees(), sp)).collect();
    let feasible = table.feasible(v).count();
    let authority = level_authority(v, &table.points).context("computing the level acceleration authority")?;
    let top = TRANSITION_TOP_SPEED_M_S;
    let [up, down] = [true, false].map(|up| quickest_level_change_s(&table.points, &authority, top, up));
    Ok(match format {
        Format::Json => serde_json::to_string_pretty(&json!({
            "format": "dfuav.trims.v2",
            "points": table.points.iter().zip(&authority).map(|(t, (up, down))| {
                let mut p = trim_json(t);
                p["accel_max_m_s2"] = json!(up);
                p["decel_max_m_s2"] = json!(down);
                p
            }).collect::<Vec<_>>(),
            "speed_folds": folds.iter().map(|f| json!({ "alpha_deg": f.0, "speed_m_s": f.1 })).collect::<Vec<_>>(),
            "feasible_points": feasible,
            "quickest_level_transition_s": { "to_speed_m_s": top, "speeding_up": up, "slowing_down": down },
            "authority_search_max_m_s2": AUTHORITY_SEARCH_MAX_M_S2,
        }))?,
        Format::Text => {
            let mut s = String::new();
            let _ = writeln!(
                s,
                "{:>9} {:>9} {:>10} {:>11} {:>9} {:>10} {:>10} {:>10}",
                "alpha_deg", "speed_m_s", "pitch_deg", "paper_pitch", "throttle", "elev_deg", "accel_max", "decel_max"
            );
            let at_least = |a: f64| {
                if a >= AUTHORITY_SEARCH_MAX_M_S2 { format!(">={a:.0}") } else { format!("{a:.3}") }
            };
            for (t, (up, down)) in table.points.iter().zip(&authority) {
                let _ = writeln!(
                    s,
                    "{:9.2} {:9.3} {:10.3} {:11.3} {:9.4} {:10.3} {:>10} {:>10}",
                    t.alpha_rad.to_degrees(),
                    t.speed_m_s,
                    t.body_pitch_rad.to_degrees(),
                    t.body_pitch_rad.to_degrees() + 90.0,
                    t.inputs.throttle,
                    t.inputs.elevator_rad.to_degrees(),
                    at_least(*up),
                    at_least(*down)
                );
            }
            let _ = writeln!(
                s,
                "accel_max, decel_max [m/s²]: the level acceleration and deceleration along the path whose \
                 accelerated trim stays within {:.0} % of the vane travel and throttle {FEEDFORWARD_THROTTLE_MAX} \
                 (what a reference may ask before its feedforward is cut; searched up to {AUTHORITY_SEARCH_MAX_M_S2} m/s²)",
                100.0 * FEEDFORWARD_VANE_MARGIN
            );
            let _ = writeln!(s, "{feasible} of {} trims within the actuator limits", table.points.len());
            let secs = |t: Option<f64>| t.map_or("-".to_owned(), |t| format!("{t:.1} s"));
            let _ = writeln!(
                s,
                "quickest level transition between hover and {top} m/s within those margins (quasi-steady, no \
                 rotation): speeding up {}, slowing down {} (htol's and ltoh's speed ramp: {TRANSITION_RAMP_S} s)",
                secs(up),
                secs(down)
            );
            for (alpha_deg, sp) in folds {
                let _ = writeln!(s, "speed fold at alpha {alpha_deg:.2} deg: {sp:.3} m/s (0.25 deg grid)");
            }
            s
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ltohs_level_ramp_is_quicker_than_the_quickest_deceleration_the_elevator_allows() {
        // docs/control.md, Scenarios: why ltoh's goal is out of reach in still air.
        let v = Vehicle::nominal();
        let table = TrimTable::compute(&v, 1f64.to_radians()).unwrap();
        let authority = level_authority(&v, &table.points).unwrap();
        let top = TRANSITION_TOP_SPEED_M_S;
        let down = quickest_level_change_s(&table.points, &authority, top, false).unwrap();
        let up = quickest_level_change_s(&table.points, &authority, top, true).unwrap();
        assert!(down > TRANSITION_RAMP_S, "slowing down from {top} m/s takes at least {down:.2} s");
        assert!(up < TRANSITION_RAMP_S, "speeding up takes at least {up:.2} s: htol is within the authority");
        // The trapezoid rule on a constant authority is distance over rate.
        let flat = vec![(2.0, 0.5); table.points.len()];
        let t = quickest_level_change_s(&table.points, &flat, 5.0, false).unwrap();
        assert!((t - 10.0).abs() < 1e-9, "{t}");
    }
}
