//! The study's figures across cells: the found rate at the end of the trials against a swept
//! setting (team size, as the paper's Fig 7 and 10(b); side of the search area, Fig 8 and
//! 10(c)), one panel per plume (Fig 10 is the filament plume), one line per planner with 95 %
//! Wilson bars.

use super::PLUMES;
use crate::campaign::confidence::rate_interval_95;
use crate::campaign::pictures::{colour, plot_err};
use crate::campaign::PLANNERS;
use anyhow::Result;
use plotters::prelude::*;
use std::path::Path;

/// One planner's found rate in one cell.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepPoint {
    /// rate | filament.
    pub plume: &'static str,
    /// Planner.
    pub planner: String,
    /// The swept setting's value in this cell.
    pub x: f64,
    /// Found rate at the end of the trials.
    pub rate: f64,
    /// Trials behind the rate.
    pub trials: usize,
}

/// The axis of a sweep figure.
#[derive(Debug, Clone)]
pub struct SweepAxis<'a> {
    /// Label with unit.
    pub description: &'a str,
    /// The values the cells span.
    pub span: [f64; 2],
    /// Where the legend goes (where the lines are not expected).
    pub legend: SeriesLabelPosition,
}

/// Writes a figure of `points` against the swept setting, the rates read at `duration_s`;
/// panels without points still show their axes.
pub fn write_sweep(path: &Path, title: &str, axis: &SweepAxis<'_>, points: &[SweepPoint], duration_s: f64) -> Result<()> {
    let x_span = axis.span;
    let root = SVGBackend::new(path, (1100, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let root = root
        .titled(&format!("{title}: found rate at {duration_s:.0} s per planner, 95 % Wilson bars"), ("sans-serif", 20))
        .map_err(plot_err)?;
    let pad = (x_span[1] - x_span[0]) * 0.08;
    for (panel, plume) in root.split_evenly((1, PLUMES.len())).iter().zip(PLUMES) {
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("{plume} plume"), ("sans-serif", 16))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d((x_span[0] - pad)..(x_span[1] + pad), 0.0..1.05)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc(axis.description)
            .y_desc(format!("found rate at {duration_s:.0} s"))
            // team sizes and sides in metres are whole: no labels between them
            .x_label_formatter(&|x| if (x - x.round()).abs() < 1e-9 { format!("{x:.0}") } else { String::new() })
            .draw()
            .map_err(plot_err)?;
        let mut any = false;
        for (i, planner) in PLANNERS.iter().enumerate() {
            let mut own: Vec<&SweepPoint> = points.iter().filter(|p| p.plume == plume && p.planner == *planner).collect();
            if own.is_empty() {
                continue;
            }
            any = true;
            own.sort_by(|a, b| a.x.total_cmp(&b.x));
            let c = colour(planner, i);
            let trials = own.iter().map(|p| p.trials).max().unwrap_or(0);
            chart
                .draw_series(LineSeries::new(own.iter().map(|p| (p.x, p.rate)), c.stroke_width(2)))
                .map_err(plot_err)?
                .label(format!("{planner} ({trials} trials a cell)"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            chart.draw_series(own.iter().map(|p| Circle::new((p.x, p.rate), 4, c.filled()))).map_err(plot_err)?;
            // bars offset a little per planner so equal rates do not hide one another
            let offset = (i as f64 - 1.0) * pad * 0.1;
            let cap = pad * 0.08;
            for p in &own {
                let Some([low, high]) = rate_interval_95(p.rate, p.trials) else { continue };
                let x = p.x + offset;
                let bars = [vec![(x, low), (x, high)], vec![(x - cap, low), (x + cap, low)], vec![(x - cap, high), (x + cap, high)]];
                chart.draw_series(bars.into_iter().map(|l| PathElement::new(l, c.stroke_width(1)))).map_err(plot_err)?;
            }
        }
        if any {
            chart
                .configure_series_labels()
                .position(axis.legend.clone())
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(plot_err)?;
        }
    }
    root.present().map_err(plot_err)?;
    Ok(())
}
