//! The campaign's pictures: `success.svg` (found and holding rate vs time per planner, as the
//! paper's Fig 5, 7, 8, 9, the found rate in its 95 % Wilson band) and `box.svg` (time to success
//! per planner, never-found trials at the duration; the mean marked ×).

use super::confidence::rate_interval_95;
use super::summary::{quantile, times_or_duration, PlannerSummary};
use anyhow::{anyhow, Result};
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// A plotters error as an anyhow error.
pub(crate) fn plot_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("plot: {e:?}")
}

/// The paper's colours: raster black, clustering blue, MI (DeMAIT) red.
pub(crate) fn colour(planner: &str, i: usize) -> RGBAColor {
    match planner {
        "raster" => BLACK.to_rgba(),
        "clustering" => BLUE.to_rgba(),
        "mi" => RED.to_rgba(),
        _ => Palette99::pick(i).to_rgba(),
    }
}

/// Writes `success.svg` and `box.svg` into `out`.
pub fn write_pictures(out: &Path, planners: &BTreeMap<String, PlannerSummary>, duration_s: f64, title: &str) -> Result<()> {
    let success_path = out.join("success.svg");
    {
        let root = SVGBackend::new(&success_path, (900, 500)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("{title}: success rate (solid: found, band: its 95 % interval, thin: holding)"), ("sans-serif", 18))
            .margin(20)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..duration_s.max(1.0), 0.0..1.0)
            .map_err(plot_err)?;
        chart.configure_mesh().x_desc("time (s)").y_desc("success rate").draw().map_err(plot_err)?;
        // every band before any line, so no band covers another planner's line
        for (i, (name, s)) in planners.iter().enumerate() {
            // the band's outline: upper bounds forward in time, lower bounds back
            let bounds: Vec<(f64, [f64; 2])> =
                s.success_curve.iter().filter_map(|p| rate_interval_95(p[1], s.trials).map(|b| (p[0], b))).collect();
            let outline: Vec<(f64, f64)> =
                bounds.iter().map(|(t, b)| (*t, b[1])).chain(bounds.iter().rev().map(|(t, b)| (*t, b[0]))).collect();
            if !outline.is_empty() {
                chart.draw_series(std::iter::once(Polygon::new(outline, colour(name, i).mix(0.1).filled()))).map_err(plot_err)?;
            }
        }
        for (i, (name, s)) in planners.iter().enumerate() {
            let c = colour(name, i);
            chart
                .draw_series(LineSeries::new(s.success_curve.iter().map(|p| (p[0], p[1])), c.stroke_width(3)))
                .map_err(plot_err)?
                .label(format!("{name} ({} trials)", s.trials))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
            chart
                .draw_series(LineSeries::new(s.holding_curve.iter().map(|p| (p[0], p[1])), c.mix(0.6).stroke_width(1)))
                .map_err(plot_err)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    let box_path = out.join("box.svg");
    {
        let root = SVGBackend::new(&box_path, (600, 500)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let n = planners.len().max(1);
        let names: Vec<&String> = planners.keys().collect();
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("{title}: time to success (s)"), ("sans-serif", 18))
            .margin(20)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(-0.5..(n as f64 - 0.5), 0.0..duration_s.max(1.0) * 1.05)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n)
            .x_label_formatter(&|x| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    names.get(i as usize).map_or(String::new(), |s| s.to_string())
                } else {
                    String::new()
                }
            })
            .y_desc("time to success (s); never found = duration")
            .draw()
            .map_err(plot_err)?;
        for (i, (name, s)) in planners.iter().enumerate() {
            let c = colour(name, i);
            let t = times_or_duration(&s.results, duration_s);
            let (Some(q1), Some(q2), Some(q3)) = (quantile(&t, 0.25), quantile(&t, 0.5), quantile(&t, 0.75)) else { continue };
            let x = i as f64;
            let iqr = q3 - q1;
            // whiskers: the furthest data within 1.5 IQR of the box (Tukey)
            let low = t.iter().copied().find(|&v| v >= q1 - 1.5 * iqr).unwrap_or(q1);
            let high = t.iter().rev().copied().find(|&v| v <= q3 + 1.5 * iqr).unwrap_or(q3);
            let w = 0.2;
            chart.draw_series(std::iter::once(Rectangle::new([(x - w, q1), (x + w, q3)], c.mix(0.2).filled()))).map_err(plot_err)?;
            chart.draw_series(std::iter::once(Rectangle::new([(x - w, q1), (x + w, q3)], c.stroke_width(2)))).map_err(plot_err)?;
            let lines = [
                vec![(x - w, q2), (x + w, q2)],
                vec![(x, q3), (x, high)],
                vec![(x, q1), (x, low)],
                vec![(x - w / 2.0, high), (x + w / 2.0, high)],
                vec![(x - w / 2.0, low), (x + w / 2.0, low)],
            ];
            chart.draw_series(lines.into_iter().map(|l| PathElement::new(l, c.stroke_width(2)))).map_err(plot_err)?;
            chart
                .draw_series(t.iter().filter(|&&v| v < low || v > high).map(|&v| Circle::new((x, v), 3, c.stroke_width(1))))
                .map_err(plot_err)?;
            let mean = t.iter().sum::<f64>() / t.len() as f64;
            chart.draw_series(std::iter::once(Cross::new((x, mean), 6, c.stroke_width(2)))).map_err(plot_err)?;
        }
        root.present().map_err(plot_err)?;
    }
    Ok(())
}
