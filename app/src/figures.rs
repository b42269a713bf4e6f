//! PNG figures of runs (plotters, bitmap backend): tracking, attitude error, inputs, 3-D path, and
//! MPC-vs-LQTI overlays for the comparison. Angles in degrees here: this is the user interface.

use std::path::Path;

use anyhow::{Context, Result, anyhow};
use plotters::prelude::*;

use flight::sim::FlightRow;

pub(crate) const W: u32 = 1200;
pub(crate) const H: u32 = 900;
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
pub(crate) type Series = (String, RGBColor, Vec<(f64, f64)>);

/// One panel: several named series against time.
pub(crate) struct Panel<'a> {
    pub(crate) title: &'a str,
    pub(crate) y_label: &'a str,
    pub(crate) series: Vec<Series>,
}

/// The x axis of panels against time.
const X_TIME: &str = "t [s]";

fn draw_panels(path: &Path, caption: &str, panels: &[Panel]) -> Result<()> {
    draw_panels_x(path, caption, panels, X_TIME)
}

pub(crate) fn draw_panels_x(path: &Path, caption: &str, panels: &[Panel], x_label: &str) -> Result<()> {
    draw_panel_grid(path, caption, panels, x_label, 1)
}

/// Panels in a grid of `cols` columns.
pub(crate) fn draw_panel_grid(path: &Path, caption: &str, panels: &[Panel], x_label: &str, cols: usize) -> Result<()> {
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
