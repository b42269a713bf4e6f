//! The figures of a campaign (plotters, through the binary's `figures` helpers): success rates
//! with their intervals, the position-MSE distributions, failures against the drawn quantities.

use std::path::Path;

use anyhow::{Context, Result, anyhow};
use plotters::prelude::*;

use crate::figures::{H, Panel, Series, W, draw_panel_grid, draw_panels_x};

/// The figures of a campaign: `success.png` (success rate per scenario and law with its 95 %
/// interval), `cdf_<scenario>.png` (the position-MSE distribution of each law) and
/// `failures_vs_parameters.png` (failure rate per quartile of each drawn quantity, per law).
pub fn campaign_figures(
    dir: &Path,
    rep: &super::report::CampaignReport,
    records: &[super::SampleRecord],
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
