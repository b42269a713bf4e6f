//! Long seeded Dryden runs: standard deviation and Welch PSD of all six components against the
//! MIL-F-8785C forms.

use std::f64::consts::PI;

use dfuav::wind::{Component, Dryden, DrydenParams};

const DT: f64 = 0.005; // 200 Hz; the discretisation is exact at any step
const ALTITUDE_M: f64 = 5.0;
const AIRSPEED_M_S: f64 = 20.0;
const SAMPLES: usize = 1 << 21; // ~10 500 s, ~5 800 correlation times L_u/V of u
const SEG: usize = 1 << 14; // Welch segment: 82 s, resolution 0.012 Hz

fn run(seed: u64) -> Vec<[f64; 6]> {
    let mut d = Dryden::new(DrydenParams::default(), seed);
    // Start from the stationary state's neighbourhood: discard 200 s.
    for _ in 0..40_000 {
        d.sample(ALTITUDE_M, AIRSPEED_M_S, DT);
    }
    (0..SAMPLES)
        .map(|_| {
            let (l, a) = d.sample(ALTITUDE_M, AIRSPEED_M_S, DT);
            [l.x, l.y, l.z, a.x, a.y, a.z]
        })
        .collect()
}

/// Variance from the analytic one-sided PSD, ∫₀^∞ |H(jω)|² dω (log-grid trapezoid).
fn analytic_variance(c: Component) -> f64 {
    let sc = DrydenParams::default().scales(ALTITUDE_M, AIRSPEED_M_S);
    let n = 60_000;
    let mut acc = 0.0;
    let (mut w0, mut s0) = (1e-7, sc.psd_rad_s(c, 1e-7));
    for k in 1..=n {
        let w1 = 1e-7 * 10f64.powf(k as f64 * 13.0 / n as f64);
        let s1 = sc.psd_rad_s(c, w1);
        acc += 0.5 * (s0 + s1) * (w1 - w0);
        (w0, s0) = (w1, s1);
    }
    acc
}

/// Welch estimate (Hann window, 50 % overlap) of the one-sided PSD in units²/Hz at bins `bins`.
fn welch(x: &[f64], bins: &[usize]) -> Vec<f64> {
    let window: Vec<f64> = (0..SEG).map(|n| 0.5 - 0.5 * (2.0 * PI * n as f64 / SEG as f64).cos()).collect();
    let w2: f64 = window.iter().map(|w| w * w).sum();
    let mut acc = vec![0.0; bins.len()];
    let mut segments = 0;
    let mut start = 0;
    while start + SEG <= x.len() {
        let seg = &x[start..start + SEG];
        let mean = seg.iter().sum::<f64>() / SEG as f64;
        for (a, &k) in acc.iter_mut().zip(bins) {
            // Direct DFT at bin k with a rotating phasor.
            let (s, c) = (-2.0 * PI * k as f64 / SEG as f64).sin_cos();
            let (mut re, mut im) = (0.0, 0.0);
            let (mut pr, mut pi) = (1.0, 0.0);
            for (v, w) in seg.iter().zip(&window) {
                let y = (v - mean) * w;
                re += y * pr;
                im += y * pi;
                (pr, pi) = (pr * c - pi * s, pr * s + pi * c);
            }
            *a += 2.0 * DT * (re * re + im * im) / w2;
        }
        segments += 1;
        start += SEG / 2;
    }
    acc.iter().map(|a| a / segments as f64).collect()
}

#[test]
fn all_six_components_have_the_specified_sigma_and_psd() {
    let data = run(2020);
    let sc = DrydenParams::default().scales(ALTITUDE_M, AIRSPEED_M_S);
    let df = 1.0 / (SEG as f64 * DT);
    // Mid band: 0.2 Hz to 4 Hz, in 8 log-spaced bands of 5 neighbouring bins each.
    let centres: Vec<usize> = (0..8).map(|i| (0.2 * 20f64.powf(i as f64 / 7.0) / df).round() as usize).collect();
    let bins: Vec<usize> = centres.iter().flat_map(|&c| (c - 2)..=(c + 2)).collect();
    let mut report = String::new();
    for (i, comp) in Component::ALL.into_iter().enumerate() {
        let x: Vec<f64> = data.iter().map(|s| s[i]).collect();
        let mean = x.iter().sum::<f64>() / x.len() as f64;
        let sigma = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / x.len() as f64).sqrt();
        let want = analytic_variance(comp).sqrt();
        let rel = sigma / want - 1.0;
        report.push_str(&format!("{comp:?}: sigma {sigma:.5} want {want:.5} ({:+.2} %)\n", 100.0 * rel));
        assert!(rel.abs() < 0.05, "{comp:?}: sigma {sigma} vs {want}\n{report}");
        let psd = welch(&x, &bins);
        for (b, &c) in centres.iter().enumerate() {
            let est: f64 = psd[b * 5..b * 5 + 5].iter().sum::<f64>() / 5.0;
            let ana: f64 =
                ((c - 2)..=(c + 2)).map(|k| 2.0 * PI * sc.psd_rad_s(comp, 2.0 * PI * k as f64 * df)).sum::<f64>() / 5.0;
            let db = 10.0 * (est / ana).log10();
            report.push_str(&format!("  {:.3} Hz: {db:+.2} dB\n", c as f64 * df));
            assert!(db.abs() < 1.0, "{comp:?} at {:.3} Hz: {db:+.2} dB\n{report}", c as f64 * df);
        }
    }
    println!("{report}");
}

fn short_run(seed: u64) -> Vec<[f64; 6]> {
    let mut d = Dryden::new(DrydenParams::default(), seed);
    (0..20_000)
        .map(|_| {
            let (l, r) = d.sample(50.0, 12.0, 1e-3);
            [l.x, l.y, l.z, r.x, r.y, r.z]
        })
        .collect()
}

#[test]
fn the_same_seed_reproduces_the_run_bit_for_bit() {
    let (a, b) = (short_run(99), short_run(99));
    assert!(a.iter().zip(&b).all(|(x, y)| x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits())));
    assert_ne!(short_run(99), short_run(100));
}
