//! The mission's pictures: `map.svg` (area, plume, tracks, estimates, truth) and `error.svg`
//! (error and σ over time, as the paper's Fig 13e).

use crate::mission::Outcome;
use anyhow::{anyhow, Result};
use plotters::prelude::*;
use std::path::Path;

fn plot_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("plot: {e:?}")
}

/// Writes both pictures into `out`.
pub fn write_pictures(out: &Path, scenario: &sim::world::Scenario, outcome: &Outcome, truth: [f64; 3]) -> Result<()> {
    let (lo, hi) = (scenario.area_min_m, scenario.area_max_m);
    let map_path = out.join("map.svg");
    {
        let root = SVGBackend::new(&map_path, (720, 720)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let mut chart = ChartBuilder::on(&root).margin(20).build_cartesian_2d(lo[0]..hi[0], lo[1]..hi[1]).map_err(plot_err)?;
        // plume: the rate model's expected encounters at the source height, log-shaded
        let model = gas_model::PlumeModel::default();
        let alpha = [
            scenario.source.x_m,
            scenario.source.y_m,
            scenario.source.z_m,
            scenario.source.release_rate,
            scenario.source.wind_speed_m_s,
            scenario.source.wind_direction_deg.to_radians(),
            scenario.source.diffusivity_m2_s,
            scenario.source.lifetime_s,
        ];
        let cells = 120;
        let (dx, dy) = ((hi[0] - lo[0]) / cells as f64, (hi[1] - lo[1]) / cells as f64);
        for i in 0..cells {
            for j in 0..cells {
                let (x, y) = (lo[0] + (i as f64 + 0.5) * dx, lo[1] + (j as f64 + 0.5) * dy);
                let rate = model.encounter_rate([x, y, scenario.source.z_m], &alpha);
                let level = ((rate.max(1e-3).log10() + 3.0) / 5.0).clamp(0.0, 1.0);
                if level > 0.05 {
                    let shade = RGBColor(255, (255.0 * (1.0 - 0.7 * level)) as u8, (255.0 * (1.0 - level)) as u8);
                    chart
                        .draw_series(std::iter::once(Rectangle::new([(x - dx / 2.0, y - dy / 2.0), (x + dx / 2.0, y + dy / 2.0)], shade.filled())))
                        .map_err(plot_err)?;
                }
            }
        }
        let agents = outcome.tracks.first().map_or(0, |(_, p)| p.len());
        for a in 0..agents {
            let colour = Palette99::pick(a).to_rgba();
            let track: Vec<(f64, f64)> = outcome.tracks.iter().filter_map(|(_, p)| p.get(a)).map(|p| (p[0], p[1])).collect();
            chart.draw_series(LineSeries::new(track, colour.stroke_width(2))).map_err(plot_err)?;
            if let Some(last) = outcome.recorder.estimates.get(&(a as u32)).and_then(|s| s.last()) {
                chart
                    .draw_series(std::iter::once(Circle::new((last.mean_m[0], last.mean_m[1]), 6, colour.filled())))
                    .map_err(plot_err)?;
            }
        }
        chart
            .draw_series(std::iter::once(TriangleMarker::new((truth[0], truth[1]), 10, BLACK.filled())))
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    let error_path = out.join("error.svg");
    {
        let timeline = outcome.recorder.timeline(truth, outcome.sim_end_ns, 1.0);
        let t_max = timeline.last().map_or(1.0, |p| p.t_s.max(1.0));
        let y_max = timeline.iter().map(|p| p.error_m.max(p.std_m)).fold(10.0f64, f64::max).min(200.0);
        let root = SVGBackend::new(&error_path, (900, 400)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let mut chart = ChartBuilder::on(&root).margin(20).build_cartesian_2d(0.0..t_max, 0.0..y_max).map_err(plot_err)?;
        chart.draw_series(LineSeries::new(timeline.iter().map(|p| (p.t_s, p.error_m)), BLUE.stroke_width(2))).map_err(plot_err)?;
        chart.draw_series(LineSeries::new(timeline.iter().map(|p| (p.t_s, p.std_m)), RED.stroke_width(2))).map_err(plot_err)?;
        chart.draw_series(LineSeries::new([(0.0, 5.0), (t_max, 5.0)], BLACK.stroke_width(1))).map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    Ok(())
}
