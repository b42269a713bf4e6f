//! Trim: steady level flight from hover to cruise, by damped Newton on (δ_t, pitch, δ_e).
//!
//! The vehicle flies north, wings (vanes) level, no sideslip: by symmetry the lateral equations
//! hold at δ_a = δ_r = 0, and three longitudinal equations V̇_x = V̇_z = ω̇_y = 0 remain.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::params::Vehicle;
use crate::state::{Inputs, State, Wind};

/// [m] altitude at which trims and linear models are computed: far from the ground contact.
pub const TRIM_ALTITUDE_M: f64 = 100.0;

/// Converged trim tolerance on the residual norm [m/s², rad/s²].
pub const TRIM_TOL: f64 = 1e-12;

/// The three flight modes and the operating point that defines each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FlightMode {
    /// Hover: zero airspeed.
    Hover,
    /// Transition: level flight at [`TRANSITION_SPEED_M_S`].
    Transition,
    /// Cruise: level flight at α = [`CRUISE_ALPHA_DEG`], speed from the trim.
    Cruise,
}

/// [m/s] speed that defines the transition trim `[A]`.
pub const TRANSITION_SPEED_M_S: f64 = 10.0;
/// [deg] duct angle of attack that defines the cruise trim `[P]` (paper pitch 5°).
pub const CRUISE_ALPHA_DEG: f64 = 5.0;

impl FlightMode {
    /// All modes, in flight order.
    pub const ALL: [FlightMode; 3] = [FlightMode::Hover, FlightMode::Transition, FlightMode::Cruise];

    /// Lower-case name used on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            FlightMode::Hover => "hover",
            FlightMode::Transition => "transition",
            FlightMode::Cruise => "cruise",
        }
    }
}

impl std::str::FromStr for FlightMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        FlightMode::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| format!("unknown flight mode `{s}`: expected one of hover, transition, cruise"))
    }
}

/// A converged operating point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Trim {
    /// [m/s] ground speed = airspeed (still air), flying north.
    pub speed_m_s: f64,
    /// Trim state (at [`TRIM_ALTITUDE_M`]).
    pub state: State,
    /// Trim actuator positions.
    pub inputs: Inputs,
    /// [rad] body pitch (paper pitch = this + 90°).
    pub body_pitch_rad: f64,
    /// [rad] duct angle of attack (π/2 in hover by convention).
    pub alpha_rad: f64,
    /// Norm of the dynamic residual (all state derivatives but position).
    pub residual: f64,
    /// Newton iterations used.
    pub iterations: usize,
}

/// Why a trim was not found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrimError {
    /// Newton stalled or hit its iteration cap.
    #[error("trim at {what} did not converge: residual {residual:.3e} after {iterations} iterations")]
    NotConverged {
        /// The operating point asked for.
        what: String,
        /// Final residual.
        residual: f64,
        /// Iterations spent.
        iterations: usize,
    },
    /// The Jacobian of the trim equations was singular.
    #[error("trim at {what}: singular trim Jacobian (the unknowns do not control the equations here)")]
    Singular {
        /// The operating point asked for.
        what: String,
    },
}

/// Unknowns of a trim problem: z = (δ_t, second, δ_e); `second` is pitch or speed.
#[derive(Clone, Copy)]
enum Kind {
    /// Level flight at a fixed speed; second unknown = body pitch.
    Level { speed: f64 },
    /// Level flight at a fixed α; second unknown = speed.
    Alpha { alpha: f64 },
}

fn level_state(speed: f64, pitch: f64) -> State {
    let att = UnitQuaternion::from_euler_angles(0.0, pitch, 0.0);
    State {
        pos_ned_m: Vector3::new(0.0, 0.0, -TRIM_ALTITUDE_M),
        vel_body_m_s: att.inverse() * Vector3::new(speed, 0.0, 0.0),
        att_ned_from_body: att,
        omega_body_rad_s: Vector3::zeros(),
    }
}

impl Kind {
    fn point(self, z: &Vector3<f64>) -> (f64, f64, State, Inputs) {
        let (speed, pitch) = match self {
            Kind::Level { speed } => (speed, z[1]),
            // Level flight north: α equals the nose elevation, nose = -z_b, so pitch = α - 90°.
            Kind::Alpha { alpha } => (z[1], alpha - std::f64::consts::FRAC_PI_2),
        };
        let u = Inputs { throttle: z[0], aileron_rad: 0.0, elevator_rad: z[2], rudder_rad: 0.0 };
        (speed, pitch, level_state(speed, pitch), u)
    }

    fn what(self) -> String {
        match self {
            Kind::Level { speed } => format!("level flight {speed} m/s"),
            Kind::Alpha { alpha } => format!("level flight at alpha {:.3} deg", alpha.to_degrees()),
        }
    }
}

/// All state derivatives but the position kinematics; zero at a trim.
pub fn dynamic_residual(v: &Vehicle, s: &State, u: &Inputs) -> f64 {
    let d = v.state_derivative(s, u, &Wind::calm());
    d.rows(3, 10).norm()
}

fn equations(v: &Vehicle, kind: Kind, z: &Vector3<f64>) -> Vector3<f64> {
    let (_, _, s, u) = kind.point(z);
    let d = v.state_derivative(&s, &u, &Wind::calm());
    Vector3::new(d[3], d[5], d[11])
}

fn solve(v: &Vehicle, kind: Kind, guess: Vector3<f64>) -> Result<Trim, TrimError> {
    let mut z = guess;
    let mut r = equations(v, kind, &z);
    let mut iterations = 0;
    while r.norm() > TRIM_TOL && iterations < 100 {
        iterations += 1;
        let mut jac = Matrix3::zeros();
        for j in 0..3 {
            let h = 1e-7 * (1.0 + z[j].abs());
            let mut zp = z;
            let mut zm = z;
            zp[j] += h;
            zm[j] -= h;
            jac.set_column(j, &((equations(v, kind, &zp) - equations(v, kind, &zm)) / (2.0 * h)));
        }
        let step = jac.lu().solve(&(-r)).ok_or_else(|| TrimError::Singular { what: kind.what() })?;
        // Backtracking: accept the first step fraction that lowers the residual.
        let mut t = 1.0;
        loop {
            let zn = z + step * t;
            let rn = equations(v, kind, &zn);
            if rn.norm() < r.norm() || t < 1e-6 {
                z = zn;
                r = rn;
                break;
            }
            t *= 0.5;
        }
    }
    let (speed, pitch, state, inputs) = kind.point(&z);
    let residual = dynamic_residual(v, &state, &inputs);
    if residual.is_nan() || residual > 1e-10 {
        return Err(TrimError::NotConverged { what: kind.what(), residual, iterations });
    }
    let alpha =
        if speed > 0.0 { v.loads(&state, &inputs, &Wind::calm()).alpha_rad } else { std::f64::consts::FRAC_PI_2 };
    Ok(Trim { speed_m_s: speed, state, inputs, body_pitch_rad: pitch, alpha_rad: alpha, residual, iterations })
}

/// Hover guess: thrust = weight, level, vanes centred.
fn hover_guess(v: &Vehicle) -> Vector3<f64> {
    Vector3::new(v.weight_n() / v.params().max_thrust_n, 0.0, 0.0)
}

/// Trim in level flight at `speed` m/s, continued from hover in steps of at most 0.25 m/s so the
/// Newton iteration follows the branch that starts at hover.
pub fn trim_level(v: &Vehicle, speed: f64) -> Result<Trim, TrimError> {
    let mut z = hover_guess(v);
    let steps = (speed.abs() / 0.25).ceil().max(1.0) as usize;
    let mut last = None;
    for i in 1..=steps {
        let s = speed * i as f64 / steps as f64;
        let t = solve(v, Kind::Level { speed: s }, z)?;
        z = Vector3::new(t.inputs.throttle, t.body_pitch_rad, t.inputs.elevator_rad);
        last = Some(t);
    }
    Ok(last.expect("at least one continuation step"))
}

/// Trim in level flight at duct angle of attack `alpha` (rad), the speed being an unknown.
///
/// Continued in α from the hover end (α = 90°) in steps of at most 0.5°: with the stall law the
/// level-flight curve folds in speed (see [`TrimTable`]), so α, not speed, is the parameter
/// along which the branch from hover to cruise is single-valued.
pub fn trim_alpha(v: &Vehicle, alpha: f64) -> Result<Trim, TrimError> {
    let table = TrimTable::compute_to(v, alpha, 0.5f64.to_radians())?;
    Ok(*table.points.last().expect("the table ends at the requested alpha"))
}

/// Level trim at a fixed α with speed unknown, from an explicit guess (throttle, speed, elevator).
pub fn trim_alpha_from(v: &Vehicle, alpha: f64, guess: Vector3<f64>) -> Result<Trim, TrimError> {
    solve(v, Kind::Alpha { alpha }, guess)
}

/// The trim that defines a flight mode.
pub fn trim_mode(v: &Vehicle, mode: FlightMode) -> Result<Trim, TrimError> {
    match mode {
        FlightMode::Hover => solve(v, Kind::Level { speed: 0.0 }, hover_guess(v)),
        FlightMode::Transition => trim_level(v, TRANSITION_SPEED_M_S),
        FlightMode::Cruise => trim_alpha(v, CRUISE_ALPHA_DEG.to_radians()),
    }
}

/// Level trims from hover (α = 90°) to cruise (α = 5°), continued in α.
///
/// With the stall law, speed is not monotonic along this branch: it rises to a local maximum
/// past the stall, dips, and rises again to cruise (a fold). [`TrimTable::speed_folds`] reports
/// where; a schedule on airspeed must pick a branch or use α.
#[derive(Debug, Clone, Serialize)]
pub struct TrimTable {
    /// Trims from hover to cruise, in decreasing α; the first is hover, the last cruise.
    pub points: Vec<Trim>,
}

impl TrimTable {
    /// Hover to cruise (α = 5°), every `alpha_step_rad` of α.
    pub fn compute(v: &Vehicle, alpha_step_rad: f64) -> Result<Self, TrimError> {
        Self::compute_to(v, CRUISE_ALPHA_DEG.to_radians(), alpha_step_rad)
    }

    /// Hover down to `alpha_end` (exclusive of the hover point's convention α = 90°).
    pub fn compute_to(v: &Vehicle, alpha_end: f64, alpha_step_rad: f64) -> Result<Self, TrimError> {
        let hover = trim_mode(v, FlightMode::Hover)?;
        let mut points = vec![hover];
        let span = std::f64::consts::FRAC_PI_2 - alpha_end;
        let n = (span / alpha_step_rad.min(0.5f64.to_radians())).ceil().max(1.0) as usize;
        // Start just off hover with a small speed guess.
        let mut z = Vector3::new(hover.inputs.throttle, 0.1, 0.0);
        for i in 1..=n {
            let alpha = std::f64::consts::FRAC_PI_2 - span * i as f64 / n as f64;
            let t = solve(v, Kind::Alpha { alpha }, z)?;
            z = Vector3::new(t.inputs.throttle, t.speed_m_s, t.inputs.elevator_rad);
            points.push(t);
        }
        // Keep only the requested grid (and always the last point).
        let every = (alpha_step_rad / (span / n as f64)).round().max(1.0) as usize;
        let last = points.len() - 1;
        let points =
            points.into_iter().enumerate().filter(|(i, _)| i % every == 0 || *i == last).map(|(_, t)| t).collect();
        Ok(Self { points })
    }

    /// The points whose trim has every actuator within its position limits.
    pub fn feasible<'a>(&'a self, v: &'a Vehicle) -> impl Iterator<Item = &'a Trim> + 'a {
        let lim = v.vane_limit_rad;
        self.points
            .iter()
            .filter(move |t| (0.0..=1.0).contains(&t.inputs.throttle) && t.inputs.elevator_rad.abs() <= lim)
    }

    /// Turning points of speed along the branch: (index, speed) where speed stops rising or falling.
    pub fn speed_folds(&self) -> Vec<(usize, f64)> {
        let s: Vec<f64> = self.points.iter().map(|t| t.speed_m_s).collect();
        (1..s.len().saturating_sub(1))
            .filter(|&i| (s[i] - s[i - 1]) * (s[i + 1] - s[i]) < 0.0)
            .map(|i| (i, s[i]))
            .collect()
    }
}

/// The level-flight branch from hover up to its first speed fold, interpolated in speed: the
/// operating point of a reference speed, continuous (the prototype lost the vehicle when it switched
/// among a few trims abruptly: docs/control.md, "What the prototype showed").
#[derive(Debug, Clone)]
pub struct TrimBranch {
    points: Vec<Trim>,
}

impl TrimBranch {
    /// The hover branch of `v`, from a table continued in α every `alpha_step_rad`, up to the fold.
    pub fn hover_branch(v: &Vehicle, alpha_step_rad: f64) -> Result<Self, TrimError> {
        let table = TrimTable::compute(v, alpha_step_rad)?;
        let mut points = Vec::new();
        for t in table.points {
            if points.last().is_some_and(|p: &Trim| t.speed_m_s <= p.speed_m_s) {
                break; // the first fold: beyond it the speed falls again
            }
            points.push(t);
        }
        Ok(Self { points })
    }

    /// [m/s] the highest speed on the branch.
    pub fn max_speed_m_s(&self) -> f64 {
        self.points.last().map_or(0.0, |t| t.speed_m_s)
    }

    /// The trims of the branch, in increasing speed.
    pub fn points(&self) -> &[Trim] {
        &self.points
    }

    /// The first trim at or above `speed` (a table point, for building linear models).
    pub fn point_at(&self, speed: f64) -> &Trim {
        self.points.iter().find(|t| t.speed_m_s >= speed).unwrap_or_else(|| self.points.last().expect("non-empty"))
    }

    /// The operating point at `speed` (clamped to the branch): pitch, throttle, elevator and body
    /// velocity interpolated linearly between the table's neighbours. Heading 0, flying north.
    pub fn at_speed(&self, speed: f64) -> Trim {
        let s = speed.clamp(0.0, self.max_speed_m_s());
        let i = self.points.partition_point(|t| t.speed_m_s < s).clamp(1, self.points.len() - 1);
        let (a, b) = (&self.points[i - 1], &self.points[i]);
        let w = if b.speed_m_s > a.speed_m_s { (s - a.speed_m_s) / (b.speed_m_s - a.speed_m_s) } else { 0.0 };
        let lerp = |x: f64, y: f64| x + (y - x) * w;
        let pitch = lerp(a.body_pitch_rad, b.body_pitch_rad);
        let att = UnitQuaternion::from_euler_angles(0.0, pitch, 0.0);
        let inputs = Inputs {
            throttle: lerp(a.inputs.throttle, b.inputs.throttle),
            aileron_rad: 0.0,
            elevator_rad: lerp(a.inputs.elevator_rad, b.inputs.elevator_rad),
            rudder_rad: 0.0,
        };
        let state = State {
            pos_ned_m: Vector3::new(0.0, 0.0, -TRIM_ALTITUDE_M),
            vel_body_m_s: att.inverse() * Vector3::new(s, 0.0, 0.0),
            att_ned_from_body: att,
            omega_body_rad_s: Vector3::zeros(),
        };
        Trim {
            speed_m_s: s,
            state,
            inputs,
            body_pitch_rad: pitch,
            alpha_rad: lerp(a.alpha_rad, b.alpha_rad),
            residual: f64::NAN, // an interpolation, not a solved trim
            iterations: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_mode_trims_with_a_residual_below_1e_9() {
        let v = Vehicle::nominal();
        for mode in FlightMode::ALL {
            let t = trim_mode(&v, mode).unwrap();
            assert!(t.residual < 1e-9, "{mode:?}: residual {}", t.residual);
        }
    }

    #[test]
    fn hover_trim_thrust_equals_the_weight() {
        let v = Vehicle::nominal();
        let t = trim_mode(&v, FlightMode::Hover).unwrap();
        let thrust = t.inputs.throttle * v.params().max_thrust_n;
        assert!((thrust - v.weight_n()).abs() < 1e-9, "T = {thrust}, m g = {}", v.weight_n());
        assert!(t.body_pitch_rad.abs() < 1e-12 && t.inputs.elevator_rad.abs() < 1e-12);
    }

    #[test]
    fn cruise_trim_is_at_alpha_5_degrees_and_level() {
        let v = Vehicle::nominal();
        let t = trim_mode(&v, FlightMode::Cruise).unwrap();
        assert!((t.alpha_rad.to_degrees() - 5.0).abs() < 1e-9, "alpha {}", t.alpha_rad.to_degrees());
        assert!((t.body_pitch_rad.to_degrees() + 85.0).abs() < 1e-9);
        let vel = t.state.vel_ned_m_s();
        assert!(vel.z.abs() < 1e-12 && vel.y.abs() < 1e-12, "velocity {vel:?}");
        // The speed is a result of the trim, not an input; it must be a plausible cruise speed.
        assert!(t.speed_m_s > 15.0 && t.speed_m_s < 35.0, "speed {}", t.speed_m_s);
    }

    #[test]
    fn trim_table_is_continuous_from_hover_to_cruise() {
        let v = Vehicle::nominal();
        let table = TrimTable::compute(&v, 1f64.to_radians()).unwrap();
        let cruise = trim_mode(&v, FlightMode::Cruise).unwrap();
        let last = table.points.last().unwrap();
        assert!((last.speed_m_s - cruise.speed_m_s).abs() < 1e-9);
        assert_eq!(table.points[0].speed_m_s, 0.0);
        for w in table.points.windows(2) {
            let dp = (w[1].body_pitch_rad - w[0].body_pitch_rad).abs();
            assert!(dp < 1.5f64.to_radians(), "pitch jumps {dp} between {} and {}", w[0].speed_m_s, w[1].speed_m_s);
            let de = (w[1].inputs.elevator_rad - w[0].inputs.elevator_rad).abs();
            assert!(de < 2f64.to_radians(), "elevator jumps {de}");
            assert!(w[1].residual < 1e-9);
        }
    }

    #[test]
    fn the_level_flight_branch_folds_in_speed_past_the_stall() {
        // With the stall law the speed along the branch peaks past the stall and dips before
        // cruise: two folds, between 10 and 22 m/s.
        let v = Vehicle::nominal();
        let table = TrimTable::compute(&v, 0.5f64.to_radians()).unwrap();
        let folds = table.speed_folds();
        assert_eq!(folds.len(), 2, "{folds:?}");
        assert!(folds[0].1 > folds[1].1 && folds[1].1 > 10.0 && folds[0].1 < 22.0, "{folds:?}");
    }

    #[test]
    fn the_interpolated_branch_is_continuous_and_nearly_trimmed_between_points() {
        let v = Vehicle::nominal();
        let b = TrimBranch::hover_branch(&v, 0.5f64.to_radians()).unwrap();
        assert!((b.max_speed_m_s() - 19.75).abs() < 0.05, "fold at {}", b.max_speed_m_s());
        let mut prev = b.at_speed(0.0);
        assert!(prev.body_pitch_rad.abs() < 1e-12);
        for k in 1..=150 {
            let t = b.at_speed(k as f64 * 0.1);
            assert!(
                (t.body_pitch_rad - prev.body_pitch_rad).abs() < 0.5f64.to_radians(),
                "pitch jumps at {}",
                t.speed_m_s
            );
            // Between table points the interpolated trim is close to a true trim.
            assert!(
                dynamic_residual(&v, &t.state, &t.inputs) < 0.05,
                "residual {} at {}",
                dynamic_residual(&v, &t.state, &t.inputs),
                t.speed_m_s
            );
            prev = t;
        }
        // At a table point the interpolation is the trim itself.
        let p = b.points()[10];
        assert!((b.at_speed(p.speed_m_s).body_pitch_rad - p.body_pitch_rad).abs() < 1e-12);
    }

    #[test]
    fn level_trim_by_speed_follows_the_hover_branch() {
        let v = Vehicle::nominal();
        let t = trim_level(&v, TRANSITION_SPEED_M_S).unwrap();
        assert!(t.residual < 1e-9);
        assert!(t.alpha_rad > 15f64.to_radians(), "the 10 m/s trim from hover is post-stall");
        assert!(t.inputs.elevator_rad.abs() <= v.vane_limit_rad);
    }
}
