//! The mission's pictures, each readable on its own: `map.svg` (the area in metres, the plume's
//! footprint, every robot's track from its marked start, each robot's final estimate, the team's
//! final estimate with its σ ellipse and the true source, with a legend and a title naming the
//! scenario, seed, planner and outcome) and `error.svg` (the team's error and σ against time, as
//! the paper's Fig 13e, with each robot's error, the 5 m bounds and the confirmation window of a
//! found leak shaded).

use crate::mission::Outcome;
use crate::report::SuccessCriterion;
use anyhow::{anyhow, Result};
use plotters::prelude::*;
use std::path::Path;

fn plot_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("plot: {e:?}")
}

/// What the pictures' titles say about the mission.
#[derive(Debug, Clone)]
pub struct Labels {
    /// Scenario name.
    pub scenario: String,
    /// Mission seed.
    pub seed: u64,
    /// Waypoint planner (mi, raster, clustering).
    pub planner: String,
    /// When the leak was found (s; the start of the confirmed window), `None` if it was not.
    pub time_to_success_s: Option<f64>,
    /// The success criterion the mission was judged by (bounds and confirmation window).
    pub criterion: SuccessCriterion,
}

impl Labels {
    fn title(&self, what: &str) -> String {
        let outcome = match self.time_to_success_s {
            Some(t) => format!("found at {t:.0} s"),
            None => "not found".to_string(),
        };
        format!("{what} · scenario {} · seed {} · planner {} · {outcome}", self.scenario, self.seed, self.planner)
    }
}

/// The colour of robot `agent`, the same in both pictures.
fn robot_colour(agent: usize) -> RGBAColor {
    Palette99::pick(agent).to_rgba()
}

/// Font of the titles.
const TITLE_FONT: (&str, u32) = ("sans-serif", 18);
/// Font of axis descriptions and legend entries.
const LABEL_FONT: (&str, u32) = ("sans-serif", 14);

/// Grid cells per side of the plume's footprint.
const PLUME_CELLS: usize = 120;
/// Shades of the footprint: cells of one shade next to each other in a row are drawn as one
/// rectangle, which keeps the file small.
const PLUME_SHADES: u32 = 12;
/// The lowest drawn rate, as log10 of expected encounters per second; the scale spans 5 decades.
const PLUME_LOG10_FLOOR: f64 = -3.0;
const PLUME_LOG10_DECADES: f64 = 5.0;

/// Track simplification tolerance as a fraction of the area's side: well under a pixel at the
/// map's size, so the drawn track looks the same with a small fraction of its points.
const TRACK_TOLERANCE_FRACTION: f64 = 1e-3;

/// Writes both pictures into `out`.
pub fn write_pictures(out: &Path, scenario: &sim::world::Scenario, outcome: &Outcome, truth: [f64; 3], labels: &Labels) -> Result<()> {
    write_map(&out.join("map.svg"), scenario, outcome, truth, labels)?;
    write_error(&out.join("error.svg"), outcome, truth, labels)
}

/// The footprint's shade level (1 ..= PLUME_SHADES, 0 = not drawn) at a rate.
fn plume_shade(rate: f64) -> u32 {
    let level = ((rate.max(1e-12).log10() - PLUME_LOG10_FLOOR) / PLUME_LOG10_DECADES).clamp(0.0, 1.0);
    if level <= 0.05 {
        0
    } else {
        ((level * f64::from(PLUME_SHADES)).ceil() as u32).clamp(1, PLUME_SHADES)
    }
}

fn plume_colour(shade: u32) -> RGBColor {
    let level = f64::from(shade) / f64::from(PLUME_SHADES);
    RGBColor(255, (255.0 * (1.0 - 0.7 * level)) as u8, (255.0 * (1.0 - level)) as u8)
}

/// The points of `track` that Ramer–Douglas–Peucker keeps at `tolerance` (same units): every
/// dropped point lies within `tolerance` of the kept polyline.
pub fn simplify_track(track: &[(f64, f64)], tolerance: f64) -> Vec<(f64, f64)> {
    if track.len() <= 2 {
        return track.to_vec();
    }
    let mut keep = vec![false; track.len()];
    keep[0] = true;
    keep[track.len() - 1] = true;
    let mut stack = vec![(0usize, track.len() - 1)];
    while let Some((first, last)) = stack.pop() {
        let (a, b) = (track[first], track[last]);
        // distance to the segment (not its line): a track that doubles back keeps its turn
        let distance = |p: (f64, f64)| segment_distance(p, a, b);
        let farthest = (first + 1..last).map(|i| (i, distance(track[i]))).max_by(|x, y| x.1.total_cmp(&y.1));
        if let Some((i, d)) = farthest {
            if d > tolerance {
                keep[i] = true;
                stack.push((first, i));
                stack.push((i, last));
            }
        }
    }
    track.iter().zip(keep).filter(|(_, k)| *k).map(|(p, _)| *p).collect()
}

/// The distance from `p` to the segment from `a` to `b`.
fn segment_distance(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let length2 = dx * dx + dy * dy;
    let t = if length2 < 1e-24 { 0.0 } else { (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / length2).clamp(0.0, 1.0) };
    ((p.0 - a.0 - t * dx).powi(2) + (p.1 - a.1 - t * dy).powi(2)).sqrt()
}

/// The team's final estimate: the average of each robot's newest mean and σ (as eq 34-35).
fn team_final(outcome: &Outcome) -> Option<([f64; 3], [f64; 3])> {
    let newest: Vec<_> = outcome.recorder.estimates.values().filter_map(|s| s.last()).collect();
    if newest.is_empty() {
        return None;
    }
    let n = newest.len() as f64;
    let (mut mean, mut std) = ([0.0; 3], [0.0; 3]);
    for p in newest {
        for k in 0..3 {
            mean[k] += p.mean_m[k] / n;
            std[k] += p.std_m[k] / n;
        }
    }
    Some((mean, std))
}

fn write_map(path: &Path, scenario: &sim::world::Scenario, outcome: &Outcome, truth: [f64; 3], labels: &Labels) -> Result<()> {
    let (lo, hi) = (scenario.area_min_m, scenario.area_max_m);
    let agents = outcome.tracks.first().map_or(0, |(_, p)| p.len());
    // a legend line each for the plume, every robot, the team's estimate and the truth
    let legend_px = LEGEND_LINE_PX as u32 * (3 + agents as u32) + 10;
    let root = SVGBackend::new(path, (MAP_WIDTH_PX, MAP_CHART_HEIGHT_PX + legend_px)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    // the legend goes in a strip below the map, where it hides no track
    let (top, bottom) = root.split_vertically(MAP_CHART_HEIGHT_PX);
    let mut legend = Vec::new();
    let mut chart = ChartBuilder::on(&top)
        .caption(labels.title("Map"), TITLE_FONT)
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(lo[0]..hi[0], lo[1]..hi[1])
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("x, east (m)")
        .y_desc("y, north (m)")
        .axis_desc_style(LABEL_FONT)
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(plot_err)?;

    // The plume's footprint: the rate model's expected encounters at the source height, log-shaded.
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
    let (dx, dy) = ((hi[0] - lo[0]) / PLUME_CELLS as f64, (hi[1] - lo[1]) / PLUME_CELLS as f64);
    let mut runs = Vec::new();
    for j in 0..PLUME_CELLS {
        let y = lo[1] + (j as f64 + 0.5) * dy;
        let mut run: Option<(usize, u32)> = None;
        for i in 0..=PLUME_CELLS {
            let shade = if i < PLUME_CELLS {
                let x = lo[0] + (i as f64 + 0.5) * dx;
                plume_shade(model.encounter_rate([x, y, scenario.source.z_m], &alpha))
            } else {
                0
            };
            match run {
                Some((_, s)) if s == shade => {}
                _ => {
                    if let Some((start, s)) = run.filter(|&(_, s)| s > 0) {
                        let x0 = lo[0] + start as f64 * dx;
                        let x1 = lo[0] + i as f64 * dx;
                        runs.push(Rectangle::new([(x0, y - dy / 2.0), (x1, y + dy / 2.0)], plume_colour(s).filled()));
                    }
                    run = Some((i, shade));
                }
            }
        }
    }
    chart.draw_series(runs).map_err(plot_err)?;
    legend.push((
        Mark::Area(plume_colour(PLUME_SHADES * 2 / 3).to_rgba()),
        "plume footprint: expected encounters/s at source height, log-shaded from 1e-3 to 1e2".to_string(),
    ));

    // Tracks, simplified (a 900 s mission has tens of thousands of samples per robot).
    let tolerance = TRACK_TOLERANCE_FRACTION * (hi[0] - lo[0]).max(hi[1] - lo[1]);
    for a in 0..agents {
        let colour = robot_colour(a);
        let track: Vec<(f64, f64)> = outcome.tracks.iter().filter_map(|(_, p)| p.get(a)).map(|p| (p[0], p[1])).collect();
        let track = simplify_track(&track, tolerance);
        let start = track.first().copied();
        chart.draw_series(LineSeries::new(track, colour.stroke_width(2))).map_err(plot_err)?;
        legend.push((Mark::Line(colour), format!("robot {a}: track (○ start, ● final estimate)")));
        if let Some(start) = start {
            chart.draw_series(std::iter::once(Circle::new(start, 7, colour.stroke_width(2)))).map_err(plot_err)?;
        }
        if let Some(last) = outcome.recorder.estimates.get(&(a as u32)).and_then(|s| s.last()) {
            chart.draw_series(std::iter::once(Circle::new((last.mean_m[0], last.mean_m[1]), 4, colour.filled()))).map_err(plot_err)?;
        }
    }

    // The team's final estimate with its 1σ ellipse (σ per axis, so axis-aligned).
    if let Some((mean, std)) = team_final(outcome) {
        let ellipse: Vec<(f64, f64)> = (0..=72)
            .map(|k| {
                let angle = f64::from(k) * std::f64::consts::TAU / 72.0;
                (mean[0] + std[0] * angle.cos(), mean[1] + std[1] * angle.sin())
            })
            .collect();
        chart.draw_series(std::iter::once(Polygon::new(ellipse.clone(), BLUE.mix(0.12).filled()))).map_err(plot_err)?;
        chart.draw_series(std::iter::once(PathElement::new(ellipse, BLUE.stroke_width(2)))).map_err(plot_err)?;
        let label = format!("team final estimate ({:.1}, {:.1}) m, 1σ ellipse ({:.1} × {:.1} m)", mean[0], mean[1], std[0], std[1]);
        legend.push((Mark::Ring(BLUE.to_rgba()), label));
        chart.draw_series(std::iter::once(Cross::new((mean[0], mean[1]), 7, BLUE.stroke_width(2)))).map_err(plot_err)?;
    }
    chart.draw_series(std::iter::once(TriangleMarker::new((truth[0], truth[1]), 10, BLACK.filled()))).map_err(plot_err)?;
    legend.push((Mark::Triangle(BLACK.to_rgba()), format!("true source ({:.1}, {:.1}) m", truth[0], truth[1])));
    draw_legend(&bottom, &legend)?;
    root.present().map_err(plot_err)
}

/// The map's width and its chart's height; the legend strip below it has a line per entry.
const MAP_WIDTH_PX: u32 = 820;
const MAP_CHART_HEIGHT_PX: u32 = 860;
const LEGEND_LINE_PX: i32 = 20;

/// The symbol of a legend entry.
#[derive(Debug, Clone, Copy)]
enum Mark {
    Line(RGBAColor),
    Area(RGBAColor),
    Ring(RGBAColor),
    Triangle(RGBAColor),
}

/// Draws `entries` one per line, symbol then text, from the top left of `area`.
fn draw_legend(area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>, entries: &[(Mark, String)]) -> Result<()> {
    const LEFT_PX: i32 = 70;
    for (row, (mark, text)) in (0i32..).zip(entries) {
        let y = LEGEND_LINE_PX / 2 + row * LEGEND_LINE_PX;
        match *mark {
            Mark::Line(c) => area.draw(&PathElement::new(vec![(LEFT_PX, y), (LEFT_PX + 20, y)], c.stroke_width(2))),
            Mark::Area(c) => area.draw(&Rectangle::new([(LEFT_PX, y - 6), (LEFT_PX + 20, y + 6)], c.filled())),
            Mark::Ring(c) => area.draw(&Circle::new((LEFT_PX + 10, y), 6, c.stroke_width(2))),
            Mark::Triangle(c) => area.draw(&TriangleMarker::new((LEFT_PX + 10, y), 7, c.filled())),
        }
        .map_err(plot_err)?;
        area.draw(&Text::new(text.clone(), (LEFT_PX + 30, y - 7), LABEL_FONT.into_font())).map_err(plot_err)?;
    }
    Ok(())
}

/// Each robot's error ‖mean − truth‖ (m) every second, from its newest estimate then.
fn robot_errors(outcome: &Outcome, truth: [f64; 3], end_ns: u64) -> Vec<(u32, Vec<(f64, f64)>)> {
    const STEP_NS: u64 = 1_000_000_000;
    outcome
        .recorder
        .estimates
        .iter()
        .map(|(&agent, series)| {
            let points = (0..=end_ns / STEP_NS)
                .filter_map(|i| {
                    let t = i * STEP_NS;
                    let newest = series[..series.partition_point(|p| p.stamp_ns <= t)].last()?;
                    let d: f64 = (0..3).map(|k| (newest.mean_m[k] - truth[k]).powi(2)).sum::<f64>().sqrt();
                    Some((t as f64 * 1e-9, d))
                })
                .collect();
            (agent, points)
        })
        .collect()
}

fn write_error(path: &Path, outcome: &Outcome, truth: [f64; 3], labels: &Labels) -> Result<()> {
    let timeline = outcome.recorder.timeline(truth, outcome.sim_end_ns, 1.0);
    let per_robot = robot_errors(outcome, truth, outcome.sim_end_ns);
    let t_max = (outcome.sim_end_ns as f64 * 1e-9).max(1.0);
    // the error axis is clipped at 60 m so the last minutes stay readable; the prior is wider
    let y_max = timeline.iter().map(|p| p.error_m.max(p.std_m)).fold(10.0f64, f64::max).min(60.0);
    let root = SVGBackend::new(path, (1000, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(labels.title("Error and σ"), TITLE_FONT)
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..t_max, 0.0..y_max)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("simulated time (s)")
        .y_desc("distance (m)")
        .axis_desc_style(LABEL_FONT)
        .light_line_style(BLACK.mix(0.05))
        .draw()
        .map_err(plot_err)?;
    if let Some(start) = labels.time_to_success_s {
        let end = (start + labels.criterion.confirmation_s).min(t_max);
        let shade = GREEN.mix(0.15);
        chart
            .draw_series(std::iter::once(Rectangle::new([(start, 0.0), (end, y_max)], shade.filled())))
            .map_err(plot_err)?
            .label(format!("found: both bounds held {:.0} s from {start:.0} s", labels.criterion.confirmation_s))
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], shade.filled()));
    }
    for (agent, points) in &per_robot {
        let colour = robot_colour(*agent as usize).mix(0.7);
        chart
            .draw_series(LineSeries::new(points.iter().map(|&(t, e)| (t, e.min(y_max))), colour.stroke_width(1)))
            .map_err(plot_err)?
            .label(format!("robot {agent}: error of its own estimate"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(1)));
    }
    chart
        .draw_series(LineSeries::new(timeline.iter().map(|p| (p.t_s, p.error_m.min(y_max))), BLUE.stroke_width(3)))
        .map_err(plot_err)?
        .label("team error ‖mean estimate − source‖ (eq 34)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(3)));
    chart
        .draw_series(LineSeries::new(timeline.iter().map(|p| (p.t_s, p.std_m.min(y_max))), RED.stroke_width(3)))
        .map_err(plot_err)?
        .label("team σ ‖mean σ‖ (eq 35)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(3)));
    let bound = labels.criterion.error_bound_m;
    chart
        .draw_series(DashedLineSeries::new([(0.0, bound), (t_max, bound)], 8, 5, BLACK.stroke_width(1)))
        .map_err(plot_err)?
        .label(format!("bounds: error < {bound:.0} m, σ < {:.0} m", labels.criterion.std_bound_m))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(1)));
    chart
        .configure_series_labels()
        .label_font(LABEL_FONT)
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)?;
    root.present().map_err(plot_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simplified_tracks_stay_within_the_tolerance_and_keep_the_ends() {
        // a dense arc out and back: RDP keeps far fewer points, each dropped one within tolerance
        let arc = (0..10_000).map(|i| f64::from(i) * 1e-4 * std::f64::consts::PI).map(|a| (10.0 * a.cos(), 10.0 * a.sin()));
        let track: Vec<(f64, f64)> = arc.clone().chain(arc.rev().map(|(x, y)| (x, y * 0.5))).collect();
        let kept = simplify_track(&track, 0.05);
        assert!(kept.len() < 400, "{}", kept.len());
        assert_eq!(kept.first(), track.first());
        assert_eq!(kept.last(), track.last());
        for p in &track {
            let d = kept.windows(2).map(|w| segment_distance(*p, w[0], w[1])).fold(f64::INFINITY, f64::min);
            assert!(d <= 0.05 + 1e-9, "{p:?} is {d} m off");
        }
    }
}
