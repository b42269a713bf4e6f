//! PNG figures of runs (plotters, bitmap backend): tracking, attitude error, inputs, 3-D path, and
//! MPC-vs-LQTI overlays for the comparison. Angles in degrees here: this is the user interface.

use std::path::Path;

use anyhow::{Context, Result, anyhow};
use plotters::prelude::*;

use flight::sim::FlightRow;

const W: u32 = 1200;
const H: u32 = 900;
const DEG: f64 = 180.0 / std::f64::consts::PI;

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    (lo - pad, hi + pad)
}

/// A named, coloured line of (t, value) points.
type Series = (String, RGBColor, Vec<(f64, f64)>);

/// One panel: several named series against time.
struct Panel<'a> {
    title: &'a str,
    y_label: &'a str,
    series: Vec<Series>,
}

/// The x axis of panels against time.
const X_TIME: &str = "t [s]";

fn draw_panels(path: &Path, caption: &str, panels: &[Panel]) -> Result<()> {
    draw_panels_x(path, caption, panels, X_TIME)
}

fn draw_panels_x(path: &Path, caption: &str, panels: &[Panel], x_label: &str) -> Result<()> {
    draw_panel_grid(path, caption, panels, x_label, 1)
}

/// Panels in a grid of `cols` columns.
fn draw_panel_grid(path: &Path, caption: &str, panels: &[Panel], x_label: &str, cols: usize) -> Result<()> {
    let root = BitMapBackend::new(path, (W, H)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let root = root.titled(caption, ("sans-serif", 22)).map_err(|e| anyhow!("{e}"))?;
    let cols = cols.max(1);
    let areas = root.split_evenly((panels.len().div_ceil(cols).max(1), cols));
    for (area, p) in areas.iter().zip(panels) {
        let (x0, x1) = range(p.series.iter().flat_map(|s| s.2.iter().map(|v| v.0)));
        let (y0, y1) = range(p.series.iter().flat_map(|s| s.2.iter().map(|v| v.1)));
        let mut chart = ChartBuilder::on(area)
            .caption(p.title, ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(28)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| anyhow!("{e}"))?;
        chart.configure_mesh().x_desc(x_label).y_desc(p.y_label).draw().map_err(|e| anyhow!("{e}"))?;
        for (name, color, pts) in &p.series {
            let c = *color;
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                .map_err(|e| anyhow!("{e}"))?
                .label(name.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

fn ts<F: Fn(&FlightRow) -> f64>(rows: &[FlightRow], f: F) -> Vec<(f64, f64)> {
    // At most ~3000 points per series: plenty for a 1200 px figure.
    let step = (rows.len() / 3000).max(1);
    rows.iter().step_by(step).map(|r| (r.t_s, f(r))).collect()
}

/// The figures of one run: tracking_ned.png, attitude_error.png, inputs.png, path_3d.png.
pub fn run_figures(dir: &Path, title: &str, rows: &[FlightRow]) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let ned = ["north", "east", "altitude"];
    let sign = [1.0, 1.0, -1.0];
    let panels: Vec<Panel> = (0..3)
        .map(|i| Panel {
            title: ned[i],
            y_label: "[m]",
            series: vec![
                ("reference".into(), BLACK, ts(rows, |r| sign[i] * r.ref_ned_m[i])),
                ("flown".into(), BLUE, ts(rows, |r| sign[i] * r.pos_ned_m[i])),
            ],
        })
        .collect();
    draw_panels(&dir.join("tracking_ned.png"), &format!("{title}: position"), &panels)?;
    let names = ["phi (about the duct axis)", "theta", "psi"];
    let panels: Vec<Panel> = (0..3)
        .map(|i| Panel {
            title: names[i],
            y_label: "[deg]",
            series: vec![("attitude error vs command".into(), RED, ts(rows, |r| r.att_err_paper_rad[i] * DEG))],
        })
        .collect();
    draw_panels(&dir.join("attitude_error.png"), &format!("{title}: attitude error (paper axes)"), &panels)?;
    let panels = vec![
        Panel {
            title: "throttle",
            y_label: "[-]",
            series: vec![("throttle".into(), BLUE, ts(rows, |r| r.cmd.throttle))],
        },
        Panel {
            title: "vanes",
            y_label: "[deg]",
            series: vec![
                ("aileron".into(), RED, ts(rows, |r| r.cmd.aileron_rad * DEG)),
                ("elevator".into(), BLUE, ts(rows, |r| r.cmd.elevator_rad * DEG)),
                ("rudder".into(), GREEN, ts(rows, |r| r.cmd.rudder_rad * DEG)),
            ],
        },
    ];
    draw_panels(&dir.join("inputs.png"), &format!("{title}: commands"), &panels)?;
    path_3d(&dir.join("path_3d.png"), title, rows)
}

fn path_3d(path: &Path, title: &str, rows: &[FlightRow]) -> Result<()> {
    let root = BitMapBackend::new(path, (900, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let (n0, n1) = range(rows.iter().flat_map(|r| [r.pos_ned_m.x, r.ref_ned_m.x]));
    let (e0, e1) = range(rows.iter().flat_map(|r| [r.pos_ned_m.y, r.ref_ned_m.y]));
    let (a0, a1) = range(rows.iter().flat_map(|r| [-r.pos_ned_m.z, -r.ref_ned_m.z]));
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{title}: 3-D path (east, altitude, north) [m]"), ("sans-serif", 20))
        .margin(20)
        .build_cartesian_3d(e0..e1, a0..a1, n0..n1)
        .map_err(|e| anyhow!("{e}"))?;
    chart.configure_axes().draw().map_err(|e| anyhow!("{e}"))?;
    let step = (rows.len() / 3000).max(1);
    chart
        .draw_series(LineSeries::new(
            rows.iter().step_by(step).map(|r| (r.ref_ned_m.y, -r.ref_ned_m.z, r.ref_ned_m.x)),
            BLACK,
        ))
        .map_err(|e| anyhow!("{e}"))?
        .label("reference")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], BLACK));
    chart
        .draw_series(LineSeries::new(
            rows.iter().step_by(step).map(|r| (r.pos_ned_m.y, -r.pos_ned_m.z, r.pos_ned_m.x)),
            BLUE.stroke_width(2),
        ))
        .map_err(|e| anyhow!("{e}"))?
        .label("flown")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], BLUE));
    chart.configure_series_labels().border_style(BLACK).draw().map_err(|e| anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// The laws compared on one scenario and disturbance set: position errors over time, one line per
/// named flight log (at most four).
pub fn comparison_figure(path: &Path, title: &str, flights: &[(&str, &[FlightRow])]) -> Result<()> {
    let axes = ["north error", "east error", "down error"];
    let colours = [BLUE, RED, GREEN, MAGENTA];
    let panels: Vec<Panel> = (0..3)
        .map(|i| Panel {
            title: axes[i],
            y_label: "[m]",
            series: flights
                .iter()
                .zip(colours)
                .map(|((name, rows), c)| ((*name).to_owned(), c, ts(rows, |r| r.pos_ned_m[i] - r.ref_ned_m[i])))
                .collect(),
        })
        .collect();
    draw_panels(path, title, &panels)
}

/// Each law's tracking error against its input activity over a sweep of its own knobs: one line
/// per law through its candidates (x: mean input total variation, y: geometric-mean position MSE).
pub fn pareto_figure(path: &Path, caption: &str, laws: &[(&str, Vec<(f64, f64)>)]) -> Result<()> {
    let colours = [BLUE, RED, GREEN, MAGENTA];
    let series = laws.iter().zip(colours).map(|((name, pts), c)| ((*name).to_owned(), c, pts.clone())).collect();
    let panel = Panel {
        title: "position MSE against input activity (lower left is better)",
        y_label: "geo. mean position MSE [m²]",
        series,
    };
    draw_panels_x(path, caption, std::slice::from_ref(&panel), "mean input total variation")
}

/// One panel of [`pareto_grid`]: its title and each law's (name, points).
pub type ParetoPanel<'a> = (String, Vec<(&'a str, Vec<(f64, f64)>)>);

/// The equal-effort view: one panel per scenario (`panels`: title and its laws' curves), each law a
/// line with a marker per candidate (x: mean input total variation, y: log10 of the mean position
/// MSE [m²]), in a grid of three columns.
pub fn pareto_grid(path: &Path, caption: &str, panels: &[ParetoPanel]) -> Result<()> {
    let colours = [BLUE, RED, GREEN, MAGENTA];
    let root = BitMapBackend::new(path, (W + 300, H + 300)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let root = root.titled(caption, ("sans-serif", 22)).map_err(|e| anyhow!("{e}"))?;
    let cols = 3;
    let areas = root.split_evenly((panels.len().div_ceil(cols).max(1), cols));
    for (area, (title, laws)) in areas.iter().zip(panels) {
        let (x0, x1) = range(laws.iter().flat_map(|s| s.1.iter().map(|v| v.0)));
        let (y0, y1) = range(laws.iter().flat_map(|s| s.1.iter().map(|v| v.1)));
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(28)
            .y_label_area_size(50)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| anyhow!("{e}"))?;
        chart
            .configure_mesh()
            .x_desc("input total variation")
            .y_desc("log10 position MSE [m²]")
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        for ((name, pts), c) in laws.iter().zip(colours) {
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                .map_err(|e| anyhow!("{e}"))?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled()))).map_err(|e| anyhow!("{e}"))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// Latency percentile distributions (HdrHistogram style: x = log10 of 1/(1 − percentile), so 1 = p90,
/// 2 = p99, 3 = p99.9), one line per histogram, values in µs, into `path`.
pub fn latency_figure(path: &Path, caption: &str, hists: &[(String, &hdrhistogram::Histogram<u64>)]) -> Result<()> {
    let colours = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK, RGBColor(255, 140, 0), RGBColor(128, 0, 128)];
    let mut series: Vec<Series> = Vec::new();
    for (i, (name, h)) in hists.iter().enumerate().filter(|(_, (_, h))| !h.is_empty()) {
        let pts: Vec<(f64, f64)> = h
            .iter_quantiles(5)
            .filter(|v| v.quantile_iterated_to() < 1.0)
            .map(|v| ((1.0 / (1.0 - v.quantile_iterated_to())).log10(), v.value_iterated_to() as f64 / 1000.0))
            .collect();
        series.push((name.clone(), colours[i % colours.len()], pts));
    }
    let panel =
        Panel { title: "latency by percentile (x: 1 = p90, 2 = p99, 3 = p99.9, 4 = p99.99)", y_label: "µs", series };
    draw_panels_x(path, caption, std::slice::from_ref(&panel), "log10 1/(1 - percentile)")
}

/// The figures of a campaign: `success.png` (success rate per scenario and law with its 95 %
/// interval), `cdf_<scenario>.png` (the position-MSE distribution of each law) and
/// `failures_vs_parameters.png` (failure rate per quartile of each drawn quantity, per law).
pub fn campaign_figures(
    dir: &Path,
    rep: &crate::campaign::report::CampaignReport,
    records: &[crate::campaign::SampleRecord],
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let colours = [BLUE, RED, GREEN, MAGENTA];
    let c = &rep.campaign;
    // Success rates: one group of bars per scenario, one bar per law, whiskers for the interval.
    {
        let path = dir.join("success.png");
        let root = BitMapBackend::new(&path, (W, H / 2 + 100)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
        let nl = c.controllers.len().max(1);
        let ns = c.scenarios.len();
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("campaign {}: success rate, 95 % Wilson interval", c.name), ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(60)
            .build_cartesian_2d(-0.5..(ns as f64 - 0.5), 0.0..1.05)
            .map_err(|e| anyhow!("{e}"))?;
        let names: Vec<&str> = c.scenarios.iter().map(|s| s.name()).collect();
        chart
            .configure_mesh()
            .x_labels(ns.max(1))
            .x_label_formatter(&|x| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    names.get(i as usize).copied().unwrap_or("").to_owned()
                } else {
                    String::new()
                }
            })
            .y_desc("success rate")
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        let w = 0.8 / nl as f64;
        for (li, law) in c.controllers.iter().enumerate() {
            let col = colours[li % colours.len()];
            let cells: Vec<_> = rep.cells.iter().filter(|x| x.law == *law).collect();
            let x0 = |si: usize| si as f64 - 0.4 + li as f64 * w;
            chart
                .draw_series(cells.iter().enumerate().map(|(si, x)| {
                    Rectangle::new([(x0(si), 0.0), (x0(si) + w * 0.9, x.success_rate.max(0.0))], col.mix(0.7).filled())
                }))
                .map_err(|e| anyhow!("{e}"))?
                .label(law.name())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], col.filled()));
            chart
                .draw_series(cells.iter().enumerate().map(|(si, x)| {
                    let xm = x0(si) + w * 0.45;
                    PathElement::new(vec![(xm, x.success_ci95.0), (xm, x.success_ci95.1)], BLACK.stroke_width(2))
                }))
                .map_err(|e| anyhow!("{e}"))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        root.present().map_err(|e| anyhow!("{e}"))?;
    }
    // Error CDFs.
    for sc in &c.scenarios {
        let series: Vec<Series> = c
            .controllers
            .iter()
            .zip(colours)
            .map(|(law, col)| {
                let mut v: Vec<f64> = records
                    .iter()
                    .filter(|r| r.scenario == *sc && r.law == *law)
                    .map(|r| r.pos_mse())
                    .filter(|x| x.is_finite() && *x > 0.0)
                    .map(f64::log10)
                    .collect();
                v.sort_by(f64::total_cmp);
                let n = records.iter().filter(|r| r.scenario == *sc && r.law == *law).count().max(1) as f64;
                let pts = v.iter().enumerate().map(|(i, x)| (*x, (i + 1) as f64 / n)).collect();
                (law.name().to_owned(), col, pts)
            })
            .collect();
        let panel = Panel { title: "fraction of samples with position MSE below x", y_label: "fraction", series };
        draw_panels_x(
            &dir.join(format!("cdf_{}.png", sc.name())),
            &format!("campaign {}: {} position MSE", c.name, sc.name()),
            std::slice::from_ref(&panel),
            "log10 position MSE [m²]",
        )?;
    }
    // Failures against the drawn quantities: a line per scenario and law.
    let mut names: Vec<&str> = Vec::new();
    for p in &rep.parameters {
        if !names.contains(&p.parameter.as_str()) {
            names.push(&p.parameter);
        }
    }
    let palette = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK, RGBColor(255, 140, 0), RGBColor(128, 0, 128)];
    if !names.is_empty() {
        let panels: Vec<Panel> = names
            .iter()
            .map(|n| Panel {
                title: n,
                y_label: "failure rate",
                series: rep
                    .parameters
                    .iter()
                    .filter(|p| p.parameter == *n)
                    .enumerate()
                    .map(|(i, p)| {
                        (
                            format!("{} {}", p.scenario.name(), p.law.name()),
                            palette[i % palette.len()],
                            p.bin_upper
                                .iter()
                                .copied()
                                .zip(p.failure_rate.iter().copied())
                                .filter(|(x, _)| x.is_finite())
                                .collect(),
                        )
                    })
                    .collect(),
            })
            .collect();
        draw_panel_grid(
            &dir.join("failures_vs_parameters.png"),
            &format!("campaign {}: failure rate per quartile of each drawn quantity", c.name),
            &panels,
            "quartile upper edge",
            4,
        )?;
    }
    Ok(())
}

/// The drawer of a run's own figures (`flight::figures`), installed by `cli::main`.
pub struct Plotters;

impl flight::figures::Draw for Plotters {
    fn flight(&self, dir: &Path, title: &str, rows: &[FlightRow]) -> Result<()> {
        run_figures(dir, title, rows)
    }

    fn latency(&self, path: &Path, caption: &str, hists: &[(String, &hdrhistogram::Histogram<u64>)]) -> Result<()> {
        latency_figure(path, caption, hists)
    }
}
