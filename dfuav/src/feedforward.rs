//! Dynamically consistent references: the trim of the nominal vehicle along a reference.
//!
//! A reference gives position, velocity and heading over time. To *follow* it, the vehicle needs
//! the attitude, throttle and vanes that produce the reference's acceleration (and its heading's
//! rate and acceleration) on the nonlinear model: the **accelerated trim** of each instant. Fed to
//! both laws as their operating point, it makes the loops regulate deviations about the flight the
//! reference asks for, instead of about a steady level trim whose tilt the weights then fight.
//!
//! Each point solves six equations (body acceleration and angular acceleration as the reference
//! asks) in six unknowns: throttle, the three vanes, and the tilt (e_x, e_y) of the attitude about
//! a base attitude (the level trim of the reference's scheduling speed, turned to its heading).
//! Body rates come from the attitude trajectory itself (a second pass differentiates the first
//! pass's attitudes), so the trim's attitude moves at the rate it declares.

use nalgebra::{SMatrix, SVector, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::loops::Reference;
use crate::params::Vehicle;
use crate::state::{Inputs, State, Wind};
use crate::trim::{TRIM_ALTITUDE_M, Trim, TrimError};

/// [m/s², rad/s²] residual norm at which an accelerated trim is converged.
pub const FEEDFORWARD_TOL: f64 = 1e-9;
/// Newton iterations allowed per point.
pub const FEEDFORWARD_MAX_ITER: usize = 40;

/// The accelerated trim of one reference instant, in the path frame (NED turned by the heading).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Feedforward {
    /// [m/s²] [NED] the reference's acceleration.
    pub acc_ned_m_s2: Vector3<f64>,
    /// Trim attitude, body → path frame.
    pub att_path_from_body: UnitQuaternion<f64>,
    /// [rad/s] [body] trim body rates.
    pub omega_body_rad_s: Vector3<f64>,
    /// [rad/s²] [body] trim angular acceleration.
    pub omega_dot_body_rad_s2: Vector3<f64>,
    /// Trim actuator positions.
    pub inputs: Inputs,
}

impl Feedforward {
    /// The operating point this feedforward defines for reference `r` (scheduling speed and
    /// velocity from `r`), in the [`Trim`] form the loops use (path frame, heading 0).
    pub fn trim(&self, r: &Reference) -> Trim {
        let vel_path = r.ned_from_path().inverse() * r.vel_ned_m_s;
        let att = self.att_path_from_body;
        let (_, pitch, _) = att.euler_angles();
        Trim {
            speed_m_s: r.speed_m_s,
            state: State {
                pos_ned_m: Vector3::new(0.0, 0.0, -TRIM_ALTITUDE_M),
                vel_body_m_s: att.inverse() * vel_path,
                att_ned_from_body: att,
                omega_body_rad_s: self.omega_body_rad_s,
            },
            inputs: self.inputs,
            body_pitch_rad: pitch,
            alpha_rad: f64::NAN,
            residual: f64::NAN,
            iterations: 0,
        }
    }

    /// The rate of the 12 deviation coordinates of a vehicle riding this trim, about the trim held
    /// fixed: position rows from the reference (zero: the trim flies the reference velocity),
    /// body-velocity rows its body acceleration, attitude rows its body rates, rate rows its
    /// angular acceleration. What a frozen operating point drifts by while the trim moves on.
    pub fn drift(&self, r: &Reference) -> SVector<f64, 12> {
        let t = self.trim(r);
        let w = self.omega_body_rad_s;
        let path_from_ned = r.ned_from_path().inverse();
        let acc_body = self.att_path_from_body.inverse() * (path_from_ned * self.acc_ned_m_s2);
        let vdot = acc_body - w.cross(&t.state.vel_body_m_s);
        let mut k = SVector::<f64, 12>::zeros();
        k.fixed_rows_mut::<3>(3).copy_from(&vdot);
        k.fixed_rows_mut::<3>(6).copy_from(&w);
        k.fixed_rows_mut::<3>(9).copy_from(&self.omega_dot_body_rad_s2);
        k
    }
}

/// Unknowns z = (throttle, aileron, elevator, rudder, e_x, e_y).
type Z = SVector<f64, 6>;

struct Point<'a> {
    v: &'a Vehicle,
    base_ned: UnitQuaternion<f64>,
    vel_ned: Vector3<f64>,
    acc_ned: Vector3<f64>,
    omega: Vector3<f64>,
    omega_dot: Vector3<f64>,
}

/// Bisection steps on the fed-forward fraction of a point beyond the actuators' authority.
const FEEDFORWARD_BISECTIONS: usize = 12;
/// Fraction of the vanes' travel a feedforward may use (the rest is the loops' margin).
pub const FEEDFORWARD_VANE_MARGIN: f64 = 0.95;

/// [-] the largest throttle a feedforward may ask for (the rest is the loops' margin).
pub const FEEDFORWARD_THROTTLE_MAX: f64 = 0.9;

/// [1/s] how fast the fraction of a cut feedforward may change (`smooth_cut`): from 0 to all of
/// the reference's acceleration in 0.5 s at the fastest.
pub const FEEDFORWARD_SCALE_RATE_PER_S: f64 = 0.5;

fn scales_of(sol: &[Solved]) -> Vec<f64> {
    sol.iter().map(|p| p.scale).collect()
}

/// [s] half-width of the window that rounds the corners of a cut feedforward's fraction
/// (`smooth_cut`), so the attitude trajectory of pass 1 has no kink for pass 2 to differentiate.
pub const FEEDFORWARD_SCALE_WINDOW_S: f64 = 0.1;

/// Smooth fractions nowhere above `s`: first the largest that change by at most `step` per point
/// (min over j of s[j] + step |i − j|, a forward and a backward pass), then the mean over ±`h`
/// points of the minimum over ±`h` points (every minimum in point i's mean covers i, so it stays
/// below; it rounds the corners the first step leaves). Equal to `s` where `s` is constant.
fn smooth_cut(s: &[f64], step: f64, h: usize) -> Vec<f64> {
    let mut e = s.to_vec();
    for i in 1..e.len() {
        e[i] = e[i].min(e[i - 1] + step);
    }
    for i in (0..e.len().saturating_sub(1)).rev() {
        e[i] = e[i].min(e[i + 1] + step);
    }
    let n = e.len();
    let span = |i: usize| i.saturating_sub(h)..(i + h + 1).min(n);
    let m: Vec<f64> = (0..n).map(|i| e[span(i)].iter().copied().fold(f64::INFINITY, f64::min)).collect();
    (0..n).map(|i| (m[span(i)].iter().sum::<f64>() / span(i).len() as f64).min(s[i])).collect()
}

/// The trim inputs lie inside the throttle margin and within the vane margin.
fn within_authority(v: &Vehicle, z: &Z) -> bool {
    let vane = FEEDFORWARD_VANE_MARGIN * v.vane_limit_rad;
    (0.0..=FEEDFORWARD_THROTTLE_MAX).contains(&z[0]) && (1..4).all(|i| z[i].abs() <= vane)
}

/// One solved point: attitude, inputs, and the accelerations it balances (scaled).
struct Solved {
    att_ned: UnitQuaternion<f64>,
    inputs: Inputs,
    acc_ned: Vector3<f64>,
    omega: Vector3<f64>,
    omega_dot: Vector3<f64>,
    scale: f64,
}

impl<'a> Point<'a> {
    /// The same point asking for `k` times its accelerations, and its rates too unless they are
    /// `own` (pass 2's: the rates of the already cut attitude trajectory, not the reference's).
    fn scaled(&self, k: f64, own: bool) -> Point<'a> {
        let r = if own { 1.0 } else { k };
        Point {
            v: self.v,
            base_ned: self.base_ned,
            vel_ned: self.vel_ned,
            acc_ned: self.acc_ned * k,
            omega: self.omega * r,
            omega_dot: self.omega_dot * r,
        }
    }

    fn attitude(&self, z: &Z) -> UnitQuaternion<f64> {
        self.base_ned * UnitQuaternion::from_scaled_axis(Vector3::new(z[4], z[5], 0.0))
    }

    fn state(&self, z: &Z) -> (State, Inputs) {
        let att = self.attitude(z);
        let s = State {
            pos_ned_m: Vector3::new(0.0, 0.0, -TRIM_ALTITUDE_M),
            vel_body_m_s: att.inverse() * self.vel_ned,
            att_ned_from_body: att,
            omega_body_rad_s: self.omega,
        };
        let u = Inputs { throttle: z[0], aileron_rad: z[1], elevator_rad: z[2], rudder_rad: z[3] };
        (s, u)
    }

    fn residual(&self, z: &Z) -> Z {
        let (s, u) = self.state(z);
        let d = self.v.state_derivative(&s, &u, &Wind::calm());
        let want_v = s.att_ned_from_body.inverse() * self.acc_ned - self.omega.cross(&s.vel_body_m_s);
        Z::from_iterator((0..3).map(|i| d[3 + i] - want_v[i]).chain((0..3).map(|i| d[10 + i] - self.omega_dot[i])))
    }

    fn solve(&self, guess: Z, what: impl Fn() -> String) -> Result<Z, TrimError> {
        let mut z = guess;
        let mut r = self.residual(&z);
        let mut iterations = 0;
        while r.norm() > FEEDFORWARD_TOL {
            if iterations == FEEDFORWARD_MAX_ITER || !r.norm().is_finite() {
                return Err(TrimError::NotConverged { what: what(), residual: r.norm(), iterations });
            }
            iterations += 1;
            let mut jac = SMatrix::<f64, 6, 6>::zeros();
            for j in 0..6 {
                let h = 1e-7 * (1.0 + z[j].abs());
                let (mut zp, mut zm) = (z, z);
                zp[j] += h;
                zm[j] -= h;
                jac.set_column(j, &((self.residual(&zp) - self.residual(&zm)) / (2.0 * h)));
            }
            let step = jac.lu().solve(&(-r)).ok_or_else(|| TrimError::Singular { what: what() })?;
            let mut t = 1.0;
            loop {
                let zn = z + step * t;
                let rn = self.residual(&zn);
                if rn.norm() < r.norm() || t < 1e-6 {
                    z = zn;
                    r = rn;
                    break;
                }
                t *= 0.5;
            }
        }
        Ok(z)
    }
}

/// The steady trim of the nominal vehicle `v` flying the constant velocity `vel_ned_m_s` [NED] in
/// still air, heading 0: no acceleration, no rotation; the tilt (e_x, e_y) is about `base`'s attitude
/// and the Newton starts from `base`'s inputs. With a vertical velocity on the hover trim it is a
/// steady climb or descent: an operating point that has the axial speed in it (the ram drag and
/// the duct's lift depend on it). The scheduling speed is `base`'s.
pub fn steady_trim(v: &Vehicle, base: &Trim, vel_ned_m_s: Vector3<f64>) -> Result<Trim, TrimError> {
    let p = Point {
        v,
        base_ned: base.state.att_ned_from_body,
        vel_ned: vel_ned_m_s,
        acc_ned: Vector3::zeros(),
        omega: Vector3::zeros(),
        omega_dot: Vector3::zeros(),
    };
    let u = base.inputs;
    let z0 = Z::new(u.throttle, u.aileron_rad, u.elevator_rad, u.rudder_rad, 0.0, 0.0);
    let z = p.solve(z0, || format!("steady flight at {:?} m/s (NED)", vel_ned_m_s.as_slice()))?;
    let (state, inputs) = p.state(&z);
    let (_, pitch, _) = state.att_ned_from_body.euler_angles();
    Ok(Trim {
        speed_m_s: base.speed_m_s,
        state,
        inputs,
        body_pitch_rad: pitch,
        alpha_rad: base.alpha_rad,
        residual: p.residual(&z).norm(),
        iterations: 0,
    })
}

/// [m/s²] the upper end of [`level_acceleration_authority`]'s search.
pub const AUTHORITY_SEARCH_MAX_M_S2: f64 = 10.0;

/// [m/s²] The largest acceleration along the flight path (`speeding_up`) or deceleration (not)
/// that the nominal vehicle `v` can hold in level flight at `level`'s velocity, in still air and
/// without rotation, with its accelerated trim within the feedforward's margins
/// ([`FEEDFORWARD_VANE_MARGIN`] of the vane travel, throttle up to [`FEEDFORWARD_THROTTLE_MAX`]):
/// what a reference may ask of the vehicle there before its feedforward is cut. At hover (no
/// velocity) the path is north. Bisection on [0, [`AUTHORITY_SEARCH_MAX_M_S2`]] to 1e-3 m/s²,
/// each step's Newton warm-started from the last trim within the margins; a step whose trim does
/// not converge counts as beyond the authority; [`AUTHORITY_SEARCH_MAX_M_S2`] itself when no step
/// was beyond it (the authority is at least that). Errors only when `level` itself is not a trim.
pub fn level_acceleration_authority(v: &Vehicle, level: &Trim, speeding_up: bool) -> Result<f64, TrimError> {
    let vel_ned = level.state.vel_ned_m_s();
    let path = if vel_ned.norm() > 1e-9 { vel_ned.normalize() } else { Vector3::x() };
    let point = |a: f64| Point {
        v,
        base_ned: level.state.att_ned_from_body,
        vel_ned,
        acc_ned: path * if speeding_up { a } else { -a },
        omega: Vector3::zeros(),
        omega_dot: Vector3::zeros(),
    };
    let u = level.inputs;
    let what = || format!("level flight at {:.3} m/s", level.speed_m_s);
    let mut guess =
        point(0.0).solve(Z::new(u.throttle, u.aileron_rad, u.elevator_rad, u.rudder_rad, 0.0, 0.0), what)?;
    if !within_authority(v, &guess) {
        return Ok(0.0);
    }
    let (mut lo, mut hi) = (0.0, AUTHORITY_SEARCH_MAX_M_S2);
    // 14 halvings of 10 m/s² leave an interval below 1e-3 m/s².
    for _ in 0..14 {
        let mid = 0.5 * (lo + hi);
        match point(mid).solve(guess, what) {
            Ok(z) if within_authority(v, &z) => {
                lo = mid;
                guess = z;
            }
            _ => hi = mid,
        }
    }
    Ok(if hi == AUTHORITY_SEARCH_MAX_M_S2 { hi } else { lo })
}

/// The accelerated trims of a reference on a uniform time grid, built once before a flight.
#[derive(Debug, Clone)]
pub struct FeedforwardTable {
    dt_s: f64,
    points: Vec<Feedforward>,
    scales: Vec<f64>,
}

/// The heading difference b − a, wrapped to (−π, π].
fn heading_diff(b: f64, a: f64) -> f64 {
    let d = (b - a).rem_euclid(std::f64::consts::TAU);
    if d > std::f64::consts::PI { d - std::f64::consts::TAU } else { d }
}

impl FeedforwardTable {
    /// Trims of the nominal vehicle `v` along `reference` at t = 0, dt, …, ≤ `t_end_s`; `base`
    /// gives each reference's level trim (the attitude the tilt is measured from, the first guess).
    pub fn new(
        v: &Vehicle,
        reference: impl Fn(f64) -> Reference,
        base: impl Fn(&Reference) -> Trim,
        dt_s: f64,
        t_end_s: f64,
    ) -> Result<Self, TrimError> {
        // The grid stays inside the reference's span: past its end a scenario holds its position,
        // not its velocity, and differences across the end would ask for an infeasible jerk.
        let n = (t_end_s / dt_s + 1e-9).floor() as usize + 1;
        let t_of = |i: usize| i as f64 * dt_s;
        let refs: Vec<Reference> = (0..n).map(|i| reference(t_of(i))).collect();
        // Central differences on the grid (one-sided at its ends; zero on a one-point grid):
        // `d(a, b)` is the change from point a to point b.
        let rate = |d: &dyn Fn(usize, usize) -> Vector3<f64>| -> Vec<Vector3<f64>> {
            (0..n)
                .map(|i| {
                    let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
                    if a == b { Vector3::zeros() } else { d(a, b) / t_of(b - a) }
                })
                .collect()
        };
        let acc = rate(&|a, b| refs[b].vel_ned_m_s - refs[a].vel_ned_m_s);
        let heading_rate = rate(&|a, b| Vector3::new(0.0, 0.0, heading_diff(refs[b].heading_rad, refs[a].heading_rad)));
        let heading_acc = rate(&|a, b| heading_rate[b] - heading_rate[a]);
        let bases: Vec<(Trim, UnitQuaternion<f64>)> = refs
            .iter()
            .map(|r| {
                let t = base(r);
                (t, r.ned_from_path() * t.state.att_ned_from_body)
            })
            .collect();
        // Pass 1: body rates from the heading alone.
        let mut rates: Vec<(Vector3<f64>, Vector3<f64>)> = (0..n)
            .map(|i| {
                let q = bases[i].1.inverse();
                (q * heading_rate[i], q * heading_acc[i])
            })
            .collect();
        let step = FEEDFORWARD_SCALE_RATE_PER_S * dt_s;
        let window = (FEEDFORWARD_SCALE_WINDOW_S / dt_s).round() as usize;
        let mut sol = Self::solve_all(v, &refs, &acc, &bases, &rates, None, false)?;
        // A cut point's fraction, chosen alone, jumps from point to point (and back to 1 where
        // the authority returns): an acceleration fed forward in steps, and an attitude trajectory
        // whose differences (pass 2) spike. The cut is smoothed in time below every point's own.
        let mut caps = sol.iter().any(|p| p.scale < 1.0).then(|| smooth_cut(&scales_of(&sol), step, window));
        if let Some(c) = &caps {
            sol = Self::solve_all(v, &refs, &acc, &bases, &rates, Some(c), false)?;
        }
        // Pass 2: the rates of the pass-1 attitude trajectory.
        let atts: Vec<UnitQuaternion<f64>> = sol.iter().map(|p| p.att_ned).collect();
        let omega = rate(&|a, b| (atts[a].inverse() * atts[b]).scaled_axis());
        let omega_dot = rate(&|a, b| omega[b] - omega[a]);
        for i in 0..n {
            rates[i] = (omega[i], omega_dot[i]);
        }
        sol = Self::solve_all(v, &refs, &acc, &bases, &rates, caps.as_deref(), true)?;
        // The rates may cut a point further (or cut one for the first time): smoothed once more,
        // unless only the grid's two end points on either side are cut (their rates are one-sided
        // differences; smoothing would spread that over the approach to the end).
        let cap_of = |caps: &Option<Vec<f64>>, i: usize| caps.as_ref().map_or(1.0, |c| c[i]);
        if sol.iter().enumerate().any(|(i, p)| (2..n.saturating_sub(2)).contains(&i) && p.scale < cap_of(&caps, i)) {
            caps = Some(smooth_cut(&scales_of(&sol), step, window));
            sol = Self::solve_all(v, &refs, &acc, &bases, &rates, caps.as_deref(), true)?;
        }
        let points = (0..n)
            .map(|i| {
                let p = &sol[i];
                Feedforward {
                    acc_ned_m_s2: p.acc_ned,
                    att_path_from_body: refs[i].ned_from_path().inverse() * p.att_ned,
                    omega_body_rad_s: p.omega,
                    omega_dot_body_rad_s2: p.omega_dot,
                    inputs: p.inputs,
                }
            })
            .collect();
        let scales = sol.iter().map(|p| p.scale).collect();
        Ok(Self { dt_s, points, scales })
    }

    fn solve_all(
        v: &Vehicle,
        refs: &[Reference],
        acc: &[Vector3<f64>],
        bases: &[(Trim, UnitQuaternion<f64>)],
        rates: &[(Vector3<f64>, Vector3<f64>)],
        caps: Option<&[f64]>,
        own_rates: bool,
    ) -> Result<Vec<Solved>, TrimError> {
        let mut out = Vec::with_capacity(refs.len());
        let mut guess: Option<(Z, UnitQuaternion<f64>)> = None;
        for i in 0..refs.len() {
            let (base, base_ned) = &bases[i];
            let p = Point {
                v,
                base_ned: *base_ned,
                vel_ned: refs[i].vel_ned_m_s,
                acc_ned: acc[i],
                omega: rates[i].0,
                omega_dot: rates[i].1,
            };
            // Warm start from the previous point, its tilt re-expressed about this base.
            let z0 = match guess {
                Some((z, att)) => {
                    let e = (base_ned.inverse() * att).scaled_axis();
                    Z::new(z[0], z[1], z[2], z[3], e.x, e.y)
                }
                None => Z::new(
                    base.inputs.throttle,
                    base.inputs.aileron_rad,
                    base.inputs.elevator_rad,
                    base.inputs.rudder_rad,
                    0.0,
                    0.0,
                ),
            };
            let what = || {
                format!(
                    "reference point {i} (velocity {:?} m/s, acceleration {:?} m/s²)",
                    refs[i].vel_ned_m_s.as_slice(),
                    acc[i].as_slice()
                )
            };
            // A warm start that fails is retried from the level trim.
            let cold = || {
                let u = base.inputs;
                Z::new(u.throttle, u.aileron_rad, u.elevator_rad, u.rudder_rad, 0.0, 0.0)
            };
            // At most the point's cap of its accelerations (1 unless smoothed: `smooth_cut`). A
            // point that does not solve, or solves outside the authority, is cut back below.
            let cap = caps.map_or(1.0, |c| c[i]);
            let capped = p.scaled(cap, own_rates);
            let full = capped.solve(z0, what).or_else(|_| capped.solve(cold(), what)).ok();
            let mut z = full.unwrap_or(z0);
            let mut scale = cap;
            let mut own = own_rates;
            if full.is_none() || !within_authority(v, &z) {
                // Beyond the actuators' authority: feed forward the largest fraction of the
                // reference's accelerations that stays inside it (bisection; 0 is a level trim's
                // acceleration-free balance, inside by the branch's construction).
                let bisect = |own: bool| {
                    let (mut lo, mut hi) = (0.0, cap);
                    let mut best = None;
                    for _ in 0..FEEDFORWARD_BISECTIONS {
                        let mid = 0.5 * (lo + hi);
                        let q = p.scaled(mid, own);
                        match q.solve(z, what).or_else(|_| q.solve(cold(), what)) {
                            Ok(zq) if within_authority(v, &zq) => {
                                lo = mid;
                                best = Some(zq);
                            }
                            _ => hi = mid,
                        }
                    }
                    best.map(|zq| (lo, zq))
                };
                // Rates of the trajectory that no fraction holds (at the grid's ends, where they
                // are one-sided differences) are cut with the fraction, as the reference's are.
                let found = bisect(own_rates).or_else(|| {
                    own = false;
                    if own_rates { bisect(false) } else { None }
                });
                (scale, z) = match found {
                    Some(f) => f,
                    None => (0.0, p.scaled(0.0, false).solve(cold(), what)?),
                };
            }
            let p = p.scaled(scale, own);
            let (s, u) = p.state(&z);
            guess = Some((z, s.att_ned_from_body));
            out.push(Solved {
                att_ned: s.att_ned_from_body,
                inputs: u,
                acc_ned: p.acc_ned,
                omega: p.omega,
                omega_dot: p.omega_dot,
                scale,
            });
        }
        Ok(out)
    }

    /// Points whose feedforward was cut to the actuators' authority, and the smallest fraction of
    /// the reference's accelerations fed forward there.
    pub fn limited(&self) -> (usize, f64) {
        let n = self.scales.iter().filter(|s| **s < 1.0).count();
        (n, self.scales.iter().copied().fold(1.0, f64::min))
    }

    /// [s] grid step.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    /// The feedforward at `t_s` (the nearest grid point; held beyond the ends).
    pub fn at(&self, t_s: f64) -> &Feedforward {
        let i = (t_s / self.dt_s).round().max(0.0) as usize;
        &self.points[i.min(self.points.len() - 1)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schedule::Schedule;
    use crate::trajectory::Scenario;
    use crate::trim::{FlightMode, trim_mode};

    #[test]
    fn hover_at_rest_is_the_hover_trim() {
        let v = Vehicle::nominal();
        let hover = trim_mode(&v, FlightMode::Hover).unwrap();
        let r = Reference { pos_ned_m: Vector3::new(0.0, 0.0, -20.0), ..Reference::default() };
        let tab = FeedforwardTable::new(&v, |_| r, |_| hover, 0.01, 0.05).unwrap();
        let ff = tab.at(0.02);
        assert!(ff.att_path_from_body.angle_to(&hover.state.att_ned_from_body) < 1e-9);
        assert!((ff.inputs.to_vector() - hover.inputs.to_vector()).norm() < 1e-9);
        assert!(ff.drift(&r).norm() < 1e-9);
    }

    #[test]
    fn a_steady_climb_is_balanced_and_needs_more_throttle_than_a_descent() {
        let v = Vehicle::nominal();
        let hover = trim_mode(&v, FlightMode::Hover).unwrap();
        let at = |w: f64| steady_trim(&v, &hover, Vector3::new(0.0, 0.0, -w)).unwrap();
        let z = at(0.0);
        assert!((z.inputs.to_vector() - hover.inputs.to_vector()).norm() < 1e-6, "{:?}", z.inputs);
        let (up, down) = (at(4.0), at(-4.0));
        for (t, w) in [(&up, 4.0), (&down, -4.0)] {
            let d = v.state_derivative(&t.state, &t.inputs, &Wind::calm());
            let dyn_rows = d.fixed_rows::<3>(3).norm() + d.fixed_rows::<3>(10).norm();
            assert!(dyn_rows < 1e-8, "{w} m/s: residual {dyn_rows:.2e}");
            assert!((t.state.vel_ned_m_s().z + w).abs() < 1e-9, "{w} m/s: {:?}", t.state.vel_ned_m_s());
            println!(
                "{w} m/s: throttle {:.4}, elevator {:.4} rad, pitch {:.2} deg",
                t.inputs.throttle,
                t.inputs.elevator_rad,
                t.body_pitch_rad.to_degrees()
            );
        }
        assert!(up.inputs.throttle > hover.inputs.throttle, "{} vs {}", up.inputs.throttle, hover.inputs.throttle);
        assert!(down.inputs.throttle < hover.inputs.throttle, "{} vs {}", down.inputs.throttle, hover.inputs.throttle);
    }

    #[test]
    fn an_accelerating_reference_tilts_the_trim_and_raises_the_throttle() {
        // fb: north = 10 sin(t/2); near t = π (the grid point 3.14 s) the acceleration is −2.5 m/s²
        // (north), nearly at rest.
        let v = Vehicle::nominal();
        let sc = Scenario::Fb;
        let sched = Schedule::new(&v, FlightMode::Hover).unwrap();
        let tab = FeedforwardTable::new(&v, |t| sc.reference(t, 0.0), |r| sched.trim_for(r), 0.01, 8.0).unwrap();
        let t_grid = 314.0 * 0.01;
        let ff = tab.at(t_grid);
        assert!((ff.acc_ned_m_s2 - Vector3::new(-2.5, 0.0, 0.0)).norm() < 1e-3, "{:?}", ff.acc_ned_m_s2);
        // The thrust (body −z) must point back and up: tilt atan(2.5 / g) ≈ 14.3°.
        let thrust_dir = ff.att_path_from_body * Vector3::new(0.0, 0.0, -1.0);
        let tilt = thrust_dir.x.atan2(-thrust_dir.z).to_degrees();
        assert!((-16.0..-12.0).contains(&tilt), "tilt {tilt} deg");
        let hover = trim_mode(&v, FlightMode::Hover).unwrap();
        assert!(ff.inputs.throttle > hover.inputs.throttle, "{} vs {}", ff.inputs.throttle, hover.inputs.throttle);
        // The nonlinear model at the trim gives the reference's acceleration.
        let r = sc.reference(t_grid, 0.0);
        let t = ff.trim(&r);
        let d = v.state_derivative(&t.state, &t.inputs, &Wind::calm());
        let a_ned = t.state.att_ned_from_body
            * (Vector3::new(d[3], d[4], d[5]) + t.state.omega_body_rad_s.cross(&t.state.vel_body_m_s));
        assert!((a_ned - ff.acc_ned_m_s2).norm() < 1e-6, "{a_ned:?}");
    }

    #[test]
    fn the_level_authority_is_what_separates_htols_feedforward_from_ltohs_cut() {
        // htol speeds up within the authority at every point (its table is not cut); ltoh slows
        // down beyond it in the corridor where the level trims already use ~90 % of the elevator,
        // and its table is cut there (docs/control.md, Scenarios).
        let v = Vehicle::nominal();
        let speed = trim_mode(&v, FlightMode::Cruise).unwrap().speed_m_s;
        let sched = Schedule::new(&v, FlightMode::Hover).unwrap();
        let hover = trim_mode(&v, FlightMode::Hover).unwrap();
        let at_hover = [true, false].map(|up| level_acceleration_authority(&v, &hover, up).unwrap());
        assert!(at_hover.iter().all(|a| *a > 2.0), "hover tilts freely either way: {at_hover:?}");
        for sc in [Scenario::Htol, Scenario::Ltoh] {
            let tab =
                FeedforwardTable::new(&v, |t| sc.reference(t, speed), |r| sched.trim_for(r), 0.01, sc.duration_s())
                    .unwrap();
            let mut beyond = Vec::new();
            for i in 0..=48 {
                let t = 2.0 + 0.25 * i as f64;
                let r = sc.reference(t, speed);
                let h = 0.01;
                let demand = (sc.reference(t + h, speed).vel_ned_m_s - sc.reference(t - h, speed).vel_ned_m_s).norm()
                    / (2.0 * h);
                let auth = level_acceleration_authority(&v, &sched.trim_for(&r), sc == Scenario::Htol).unwrap();
                if demand > auth {
                    beyond.push((t, r.speed_m_s, demand, auth, tab.scales[(t / 0.01).round() as usize]));
                }
            }
            if sc == Scenario::Htol {
                assert_eq!(tab.limited().0, 0);
                assert!(beyond.is_empty(), "htol beyond its authority at {beyond:?}");
            } else {
                assert!(beyond.len() > 10, "ltoh asks beyond the authority at {beyond:?}");
                assert!(beyond.iter().all(|b| b.4 < 1.0), "ltoh's table is cut where it asks beyond: {beyond:?}");
            }
        }
    }

    #[test]
    fn a_cut_fraction_is_smoothed_below_every_point_and_a_constant_one_is_left_alone() {
        assert_eq!(smooth_cut(&[1.0; 50], 0.01, 5), vec![1.0; 50]);
        // A cut that jumps back to all of the acceleration (ltoh's shape before the smoothing).
        let s: Vec<f64> = (0..300).map(|i| if (100..140).contains(&i) { 0.3 } else { 1.0 }).collect();
        let e = smooth_cut(&s, 0.01, 5);
        assert!(e.iter().zip(&s).all(|(e, s)| e <= s), "never above a point's own");
        assert!(e.windows(2).all(|w| (w[1] - w[0]).abs() <= 0.01 + 1e-12), "at most one step per point");
        assert_eq!(e[0], 1.0);
        assert_eq!(e[299], 1.0);
        assert!((e[120] - 0.3).abs() < 1e-12, "the cut itself is kept: {}", e[120]);
    }

    #[test]
    fn ltohs_cut_feedforward_turns_the_trim_smoothly_within_the_margins() {
        // ltoh decelerates beyond the elevator (docs/control.md, Scenarios): the fraction fed
        // forward is cut, and used to jump between neighbouring points, so the trim attitude
        // stepped by 10° in 50 ms and the elevator from -5° to the margin.
        let v = Vehicle::nominal();
        let speed = trim_mode(&v, FlightMode::Cruise).unwrap().speed_m_s;
        let sched = Schedule::new(&v, FlightMode::Hover).unwrap();
        let sc = Scenario::Ltoh;
        let tab = FeedforwardTable::new(&v, |t| sc.reference(t, speed), |r| sched.trim_for(r), 0.01, sc.duration_s())
            .unwrap();
        let (cut, least) = tab.limited();
        assert!(cut > 100 && least < 0.5, "ltoh is beyond the authority: {cut} points, least {least}");
        let pitch: Vec<f64> = tab.points.iter().map(|p| p.att_path_from_body.euler_angles().1.to_degrees()).collect();
        let (at, step) = pitch
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .enumerate()
            .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
        // (The largest step, 1.0° at 8.70 s, is the duct's angle of attack crossing the stall at
        // 5.8 m/s, where the rates are smooth; it was 10° in 50 ms at 7.85 s before the smoothing.)
        assert!(step < 1.5, "the trim pitch moves {step:.2}° in cycle {at} (fraction {})", tab.scales[at]);
        let rate = tab.scales.windows(2).map(|w| (w[1] - w[0]).abs()).fold(0.0, f64::max);
        assert!(rate <= FEEDFORWARD_SCALE_RATE_PER_S * 0.01 + 1e-12, "the fraction moves {rate} in one cycle");
        let vane = FEEDFORWARD_VANE_MARGIN * v.vane_limit_rad + 1e-9;
        assert!(
            tab.points
                .iter()
                .all(|p| p.inputs.elevator_rad.abs() <= vane && p.inputs.throttle <= FEEDFORWARD_THROTTLE_MAX)
        );
    }
}
