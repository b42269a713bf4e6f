//! Wind: mean wind, a step gust, and Dryden turbulence on u, v, w, p, q, r.
//!
//! Dryden, MIL-F-8785C continuous forms, low altitude (h in ft, 10 ≤ h ≤ 1000):
//! L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2, σ_w = 0.1 W20, σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4,
//! ```text
//! H_u = σ_u √(2L_u/(πV)) / (1 + (L_u/V) s)
//! H_v = σ_v √(L_v/(πV)) (1 + (√3 L_v/V) s) / (1 + (L_v/V) s)²        (H_w likewise with L_w, σ_w)
//! H_p = σ_w √(0.8/V) (π/(4b))^(1/6) / (L_w^(1/3) (1 + (4b/(πV)) s))
//! H_q = (s/V) / (1 + (4b/(πV)) s) · H_w     H_r = (s/V) / (1 + (3b/(πV)) s) · H_v
//! ```
//! driven by unit white noise, so that |H(jω)|² is the one-sided PSD over ω in rad/s.
//! The shaping filters (8 states, 4 noises; q shares w's noise, r shares v's) are discretised
//! exactly by Van Loan's method, so the stationary variance is right at any step.
#![allow(non_snake_case)]

use std::f64::consts::PI;

use nalgebra::{SMatrix, SVector, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::state::Wind;

const FT: f64 = 0.3048;
const KT: f64 = 0.514_444;
/// Two-sided intensity of the driving noise that makes |H(jω)|² the one-sided PSD in rad/s.
const NOISE_INTENSITY: f64 = PI;
const NS: usize = 8;
const NW: usize = 4;

/// Dryden settings `[A]` (defaults: light turbulence).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DrydenParams {
    /// [kt] wind speed at 20 ft, W20 (15 kt = light).
    pub w20_kt: f64,
    /// [m] wing span b of the angular-gust forms: the duct outer diameter.
    pub span_m: f64,
    /// [m/s] floor on the airspeed in the frozen-field forms, which need V ≫ σ.
    pub min_airspeed_m_s: f64,
}

impl Default for DrydenParams {
    fn default() -> Self {
        Self { w20_kt: 15.0, span_m: 0.36, min_airspeed_m_s: 5.0 }
    }
}

/// Scales and intensities at one altitude and airspeed, SI units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DrydenScales {
    /// [m/s] airspeed used (floored).
    pub airspeed_m_s: f64,
    /// [m] L_u = L_v.
    pub l_uv_m: f64,
    /// [m] L_w.
    pub l_w_m: f64,
    /// [m/s] σ_u = σ_v.
    pub sigma_uv_m_s: f64,
    /// [m/s] σ_w.
    pub sigma_w_m_s: f64,
    /// [m] span b.
    pub span_m: f64,
}

impl DrydenParams {
    /// The MIL-F-8785C low-altitude scales at `altitude_m` (clamped to 10-1000 ft) and `airspeed_m_s`.
    pub fn scales(&self, altitude_m: f64, airspeed_m_s: f64) -> DrydenScales {
        let h_ft = (altitude_m / FT).clamp(10.0, 1000.0);
        let k = 0.177 + 0.000_823 * h_ft;
        let sigma_w = 0.1 * self.w20_kt * KT;
        let v = if airspeed_m_s.is_finite() { airspeed_m_s.max(self.min_airspeed_m_s) } else { self.min_airspeed_m_s };
        DrydenScales {
            airspeed_m_s: v,
            l_uv_m: h_ft / k.powf(1.2) * FT,
            l_w_m: h_ft * FT,
            sigma_uv_m_s: sigma_w / k.powf(0.4),
            sigma_w_m_s: sigma_w,
            span_m: self.span_m,
        }
    }

    /// Checks the settings, naming the field.
    pub fn validate(&self) -> Result<(), String> {
        let bad = |f: &str, v: f64, r: &str| Err(format!("`dryden.{f}` = {v} is invalid: must be {r}"));
        if !(0.0..=100.0).contains(&self.w20_kt) {
            return bad("w20_kt", self.w20_kt, "finite and in [0, 100] kt");
        }
        if !(self.span_m > 0.0 && self.span_m <= 100.0) {
            return bad("span_m", self.span_m, "finite and in (0, 100] m");
        }
        if !(self.min_airspeed_m_s > 0.0 && self.min_airspeed_m_s <= 100.0) {
            return bad("min_airspeed_m_s", self.min_airspeed_m_s, "finite and in (0, 100] m/s");
        }
        Ok(())
    }
}

/// The six turbulence components.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Component {
    /// Longitudinal gust u_g [m/s].
    U,
    /// Lateral gust v_g [m/s].
    V,
    /// Vertical gust w_g [m/s].
    W,
    /// Roll gust p_g [rad/s].
    P,
    /// Pitch gust q_g [rad/s].
    Q,
    /// Yaw gust r_g [rad/s].
    R,
}

impl Component {
    /// All six, in output order.
    pub const ALL: [Component; 6] =
        [Component::U, Component::V, Component::W, Component::P, Component::Q, Component::R];
}

impl DrydenScales {
    /// |H(jω)|² of one component: the one-sided PSD over ω [rad/s] (units²/(rad/s)).
    pub fn psd_rad_s(&self, c: Component, omega: f64) -> f64 {
        let v = self.airspeed_m_s;
        let first = |k2: f64, tau: f64| k2 / (1.0 + (tau * omega).powi(2));
        let second = |sigma: f64, l: f64| {
            let tau = l / v;
            sigma * sigma * l / (PI * v) * (1.0 + 3.0 * (tau * omega).powi(2)) / (1.0 + (tau * omega).powi(2)).powi(2)
        };
        let rate = |tau: f64| (omega / v).powi(2) / (1.0 + (tau * omega).powi(2));
        let b = self.span_m;
        match c {
            Component::U => first(self.sigma_uv_m_s.powi(2) * 2.0 * self.l_uv_m / (PI * v), self.l_uv_m / v),
            Component::V => second(self.sigma_uv_m_s, self.l_uv_m),
            Component::W => second(self.sigma_w_m_s, self.l_w_m),
            Component::P => {
                let k =
                    self.sigma_w_m_s * (0.8 / v).sqrt() * (PI / (4.0 * b)).powf(1.0 / 6.0) / self.l_w_m.powf(1.0 / 3.0);
                first(k * k, 4.0 * b / (PI * v))
            }
            Component::Q => rate(4.0 * b / (PI * v)) * second(self.sigma_w_m_s, self.l_w_m),
            Component::R => rate(3.0 * b / (PI * v)) * second(self.sigma_uv_m_s, self.l_uv_m),
        }
    }

    /// Continuous shaping filters: (A, G, C) with ẋ = A x + G n, y = C x, y = [u, v, w, p, q, r].
    ///
    /// The realisation is normalised: every lag is a state a with τ ȧ = -a + √τ n (or driven by
    /// the previous lag), whose stationary variance, alone or in a cascade of two, does not depend
    /// on τ, and the intensities σ are in C only. The scales move with altitude and airspeed during
    /// a flight while the state is carried over, so this way the gusts keep the σ and the spectrum
    /// that MIL-F-8785C gives at the current altitude and airspeed at every instant. (The
    /// controllable canonical form of H_v and H_w used before has a state variance ∝ τ³ read
    /// through a gain ∝ τ^-3/2: carried down the autonomous mission's descent from 30 m, it gave
    /// σ_v 5.3 times the specified value at 3.4 m.)
    fn filters(&self) -> (SMatrix<f64, NS, NS>, SMatrix<f64, NS, NW>, SMatrix<f64, 6, NS>) {
        let v = self.airspeed_m_s;
        let b = self.span_m;
        let mut A = SMatrix::<f64, NS, NS>::zeros();
        let mut G = SMatrix::<f64, NS, NW>::zeros();
        let mut C = SMatrix::<f64, 6, NS>::zeros();
        // u = σ_u √(2/π) a, a = √τ/(1 + τ s) n: H_u = σ_u √(2τ/π)/(1 + τ s), τ = L_u/V. State 0.
        let tau = self.l_uv_m / v;
        A[(0, 0)] = -1.0 / tau;
        G[(0, 0)] = 1.0 / tau.sqrt();
        C[(0, 0)] = self.sigma_uv_m_s * (2.0 / PI).sqrt();
        // v and w: a = √τ/(1 + τ s) n, b = a/(1 + τ s), y = σ/√π (√3 a + (1 - √3) b)
        // = σ √(τ/π) (1 + √3 τ s)/(1 + τ s)²; then the rate filters r = (y - z)/(V τ_r) with
        // ż = (y - z)/τ_r, i.e. (s/V)/(1 + τ_r s) applied to y.
        let mut second = |i0: usize, noise: usize, out: usize, rate_out: usize, sigma: f64, l: f64, tau_r: f64| {
            let tau = l / v;
            A[(i0, i0)] = -1.0 / tau;
            G[(i0, noise)] = 1.0 / tau.sqrt();
            A[(i0 + 1, i0)] = 1.0 / tau;
            A[(i0 + 1, i0 + 1)] = -1.0 / tau;
            let ca = sigma / PI.sqrt() * 3f64.sqrt();
            let cb = sigma / PI.sqrt() * (1.0 - 3f64.sqrt());
            C[(out, i0)] = ca;
            C[(out, i0 + 1)] = cb;
            let z = i0 + 2;
            A[(z, i0)] = ca / tau_r;
            A[(z, i0 + 1)] = cb / tau_r;
            A[(z, z)] = -1.0 / tau_r;
            let g = 1.0 / (v * tau_r);
            C[(rate_out, i0)] = ca * g;
            C[(rate_out, i0 + 1)] = cb * g;
            C[(rate_out, z)] = -g;
        };
        second(1, 1, 1, 5, self.sigma_uv_m_s, self.l_uv_m, 3.0 * b / (PI * v));
        second(4, 2, 2, 4, self.sigma_w_m_s, self.l_w_m, 4.0 * b / (PI * v));
        // p = K/√τ_p a, a = √τ_p/(1 + τ_p s) n: H_p = K/(1 + τ_p s). State 7.
        let tau_p = 4.0 * b / (PI * v);
        let kp = self.sigma_w_m_s * (0.8 / v).sqrt() * (PI / (4.0 * b)).powf(1.0 / 6.0) / self.l_w_m.powf(1.0 / 3.0);
        A[(7, 7)] = -1.0 / tau_p;
        G[(7, 3)] = 1.0 / tau_p.sqrt();
        C[(3, 7)] = kp / tau_p.sqrt();
        (A, G, C)
    }
}

/// Exact discretisation (Van Loan): x⁺ = Φ x + L ξ, ξ ~ N(0, I), L Lᵀ = Q_d.
fn discretise(
    A: &SMatrix<f64, NS, NS>,
    G: &SMatrix<f64, NS, NW>,
    dt: f64,
) -> (SMatrix<f64, NS, NS>, SMatrix<f64, NS, NS>) {
    // Fixed size (2·NS = 16): no heap allocation when the plant rediscretises mid-flight.
    let mut F = SMatrix::<f64, { 2 * NS }, { 2 * NS }>::zeros();
    let gqg = G * G.transpose() * NOISE_INTENSITY;
    F.fixed_view_mut::<NS, NS>(0, 0).copy_from(&(-A * dt));
    F.fixed_view_mut::<NS, NS>(0, NS).copy_from(&(gqg * dt));
    F.fixed_view_mut::<NS, NS>(NS, NS).copy_from(&(A.transpose() * dt));
    let E = F.exp();
    let phi: SMatrix<f64, NS, NS> = E.fixed_view::<NS, NS>(NS, NS).transpose();
    let e12: SMatrix<f64, NS, NS> = E.fixed_view::<NS, NS>(0, NS).into_owned();
    let q = phi * e12;
    let q = (q + q.transpose()) * 0.5;
    // Symmetric square root: robust where Q_d is nearly singular (tiny dt).
    let eig = q.symmetric_eigen();
    let sqrt_d = SMatrix::<f64, NS, NS>::from_diagonal(&eig.eigenvalues.map(|l| l.max(0.0).sqrt()));
    (phi, eig.eigenvectors * sqrt_d)
}

/// Seeded Dryden turbulence generator.
#[derive(Debug, Clone)]
pub struct Dryden {
    params: DrydenParams,
    rng: ChaCha8Rng,
    x: SVector<f64, NS>,
    phi: SMatrix<f64, NS, NS>,
    chol: SMatrix<f64, NS, NS>,
    C: SMatrix<f64, 6, NS>,
    key: (f64, f64, f64),
}

impl Dryden {
    /// A generator in its stationary zero state; `seed` fixes the sequence.
    pub fn new(params: DrydenParams, seed: u64) -> Self {
        Self {
            params,
            rng: ChaCha8Rng::seed_from_u64(seed),
            x: SVector::zeros(),
            phi: SMatrix::zeros(),
            chol: SMatrix::zeros(),
            C: SMatrix::zeros(),
            key: (f64::NAN, f64::NAN, f64::NAN),
        }
    }

    /// The settings.
    pub fn params(&self) -> &DrydenParams {
        &self.params
    }

    /// Advances by `dt` at the given altitude and airspeed; returns (linear [m/s], angular [rad/s])
    /// gusts in body axes. The discretisation is recomputed when altitude or airspeed move by more
    /// than 0.1 % (or dt changes).
    pub fn sample(&mut self, altitude_m: f64, airspeed_m_s: f64, dt: f64) -> (Vector3<f64>, Vector3<f64>) {
        let sc = self.params.scales(altitude_m, airspeed_m_s);
        let (kv, kl, kdt) = self.key;
        let moved = |a: f64, b: f64| {
            // NaN (the initial key) counts as moved.
            let close = (a - b).abs() <= 1e-3 * b.abs();
            !close
        };
        if moved(sc.airspeed_m_s, kv) || moved(sc.l_w_m, kl) || kdt != dt {
            let (A, G, C) = sc.filters();
            let (phi, chol) = discretise(&A, &G, dt);
            self.phi = phi;
            self.chol = chol;
            self.C = C;
            self.key = (sc.airspeed_m_s, sc.l_w_m, dt);
        }
        let xi = SVector::<f64, NS>::from_fn(|_, _| StandardNormal.sample(&mut self.rng));
        self.x = self.phi * self.x + self.chol * xi;
        let y = self.C * self.x;
        (Vector3::new(y[0], y[1], y[2]), Vector3::new(y[3], y[4], y[5]))
    }
}

/// The wind a scenario flies in `[A]` (all zero = calm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct WindParams {
    /// [m/s] [NED] mean wind (velocity of the air).
    pub mean_ned_m_s: [f64; 3],
    /// [s] time at which the step gust starts (paper: about 1 s).
    pub gust_start_s: f64,
    /// [m/s] [NED] step gust amplitude, added to the mean wind from `gust_start_s` on.
    pub gust_ned_m_s: [f64; 3],
    /// Dryden turbulence; absent = none.
    pub dryden: Option<DrydenParams>,
}

/// Wind field of a run: deterministic parts plus a seeded Dryden generator.
#[derive(Debug, Clone)]
pub struct WindField {
    params: WindParams,
    dryden: Option<Dryden>,
}

impl WindField {
    /// A wind field; `seed` seeds the turbulence.
    pub fn new(params: WindParams, seed: u64) -> Self {
        let dryden = params.dryden.clone().map(|d| Dryden::new(d, seed));
        Self { params, dryden }
    }

    /// The wind at time `t_s` for a vehicle at `altitude_m` with airspeed `airspeed_m_s`, advancing
    /// the turbulence by `dt`.
    pub fn sample(&mut self, t_s: f64, altitude_m: f64, airspeed_m_s: f64, dt: f64) -> Wind {
        let mut wind_ned = Vector3::from(self.params.mean_ned_m_s);
        if t_s >= self.params.gust_start_s {
            wind_ned += Vector3::from(self.params.gust_ned_m_s);
        }
        let (lin, ang) = match &mut self.dryden {
            Some(d) => d.sample(altitude_m, airspeed_m_s, dt),
            None => (Vector3::zeros(), Vector3::zeros()),
        };
        Wind { wind_ned_m_s: wind_ned, gust_body_m_s: lin, gust_rate_body_rad_s: ang }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_gives_the_same_sequence_and_another_seed_does_not() {
        let run = |seed| {
            let mut d = Dryden::new(DrydenParams::default(), seed);
            (0..500).map(|_| d.sample(40.0, 8.0, 1e-3)).collect::<Vec<_>>()
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn discrete_stationary_covariance_matches_the_continuous_variances() {
        // Φ P Φᵀ + Q_d = P has the continuous stationary covariance for any step: check it
        // against the integral of the analytic PSD, for several steps.
        let sc = DrydenParams::default().scales(30.0, 12.0);
        let (A, G, C) = sc.filters();
        for dt in [1e-3, 1e-2, 0.1] {
            let (phi, l) = discretise(&A, &G, dt);
            let q = l * l.transpose();
            let mut p = SMatrix::<f64, NS, NS>::zeros();
            for _ in 0..200_000 {
                let pn = phi * p * phi.transpose() + q;
                if (pn - p).norm() < 1e-16 {
                    break;
                }
                p = pn;
            }
            let var = C * p * C.transpose();
            for (i, c) in Component::ALL.into_iter().enumerate() {
                // ∫₀^∞ |H|² dω on a log grid (trapezoid).
                let mut acc = 0.0;
                let (mut w0, mut s0) = (1e-6, sc.psd_rad_s(c, 1e-6));
                for k in 1..=40_000 {
                    let w1 = 1e-6 * 10f64.powf(k as f64 * 12.0 / 40_000.0);
                    let s1 = sc.psd_rad_s(c, w1);
                    acc += 0.5 * (s0 + s1) * (w1 - w0);
                    (w0, s0) = (w1, s1);
                }
                let rel = (var[(i, i)] - acc).abs() / acc;
                assert!(rel < 2e-3, "{c:?} dt {dt}: discrete {} vs analytic {acc}", var[(i, i)]);
            }
        }
    }

    #[test]
    fn wind_field_adds_the_step_gust_at_its_start_time() {
        let p = WindParams {
            mean_ned_m_s: [2.0, 0.0, 0.0],
            gust_start_s: 1.0,
            gust_ned_m_s: [1.5, 1.5, 1.5],
            dryden: None,
        };
        let mut w = WindField::new(p, 0);
        assert_eq!(w.sample(0.999, 40.0, 0.0, 1e-3).wind_ned_m_s, Vector3::new(2.0, 0.0, 0.0));
        assert_eq!(w.sample(1.0, 40.0, 0.0, 1e-3).wind_ned_m_s, Vector3::new(3.5, 1.5, 1.5));
    }

    /// Φ P Φᵀ + Q_d = P by iteration.
    fn stationary(phi: &SMatrix<f64, NS, NS>, l: &SMatrix<f64, NS, NS>) -> SMatrix<f64, NS, NS> {
        let q = l * l.transpose();
        let mut p = SMatrix::<f64, NS, NS>::zeros();
        for _ in 0..400_000 {
            let pn = phi * p * phi.transpose() + q;
            if (pn - p).norm() <= 1e-14 * pn.norm() {
                return pn;
            }
            p = pn;
        }
        p
    }

    #[test]
    fn the_gusts_keep_the_specified_intensities_while_the_scales_move() {
        // The covariance of the generator's state carried through the rediscretisations along
        // (altitude, airspeed) profiles, against the stationary one at each instant: the
        // autonomous mission's descent 30 → 1 m in hover (V floored at 5 m/s), its climb from the
        // ground, and an acceleration 5 → 15 m/s at 40 m. MIL-F-8785C gives σ and L at the current
        // altitude; a realisation whose state variance depends on the scales breaks this (the
        // controllable canonical form: σ_v ×5.3 at 3.4 m in the descent).
        let d = DrydenParams::default();
        let dt = 1e-2;
        let smooth = |x: f64| crate::trajectory::smooth_step(x).0;
        /// (altitude [m], airspeed [m/s]) at a time [s].
        type Profile<'a> = &'a dyn Fn(f64) -> (f64, f64);
        let profiles: [(&str, f64, Profile); 3] = [
            ("descent", 13.0, &|t| (30.0 - 29.0 * smooth(t / 13.0), 5.0)),
            ("climb", 12.0, &|t| (30.0 * smooth(t / 12.0), 5.0)),
            ("acceleration", 12.0, &|t| (40.0, 5.0 + 10.0 * smooth(t / 12.0))),
        ];
        for (name, dur, at) in profiles {
            let (h0, v0) = at(0.0);
            let (a, g, _) = d.scales(h0, v0).filters();
            let (phi, l) = discretise(&a, &g, dt);
            let mut p = stationary(&phi, &l);
            for k in 1..=(dur / dt).round() as usize {
                let (h, v) = at(k as f64 * dt);
                let (a, g, c) = d.scales(h, v).filters();
                let (phi, l) = discretise(&a, &g, dt);
                p = phi * p * phi.transpose() + l * l.transpose();
                if k % 50 == 0 {
                    let (var, want) = (c * p * c.transpose(), c * stationary(&phi, &l) * c.transpose());
                    for (i, comp) in Component::ALL.into_iter().enumerate() {
                        let ratio = (var[(i, i)] / want[(i, i)]).sqrt();
                        assert!(
                            (ratio - 1.0).abs() < 0.02,
                            "{name} at {:.1} s ({h:.2} m, {v:.2} m/s): σ of {comp:?} {ratio:.3} × the specified",
                            k as f64 * dt
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn invalid_turbulence_settings_name_the_field() {
        let d = DrydenParams { w20_kt: f64::NAN, ..Default::default() };
        assert!(d.validate().unwrap_err().contains("dryden.w20_kt"));
    }
}
