//! Offline tools: `demait tool mi` and `demait tool infomap` (the CLI reads the files).
//!
//! # JSON formats
//! * Belief: `{"centroids": [[x_s, y_s, z_s, Q, v, θ, D, τ], …], "weights": [w, …]}` (the serde
//!   form of [`ClusterBelief`]; SI units, θ in radians toward, CCW from east).
//! * Robots: `{"robots": [{"agent": 1, "waypoints": [[x, y, z], …]}, …]}`, one entry per robot
//!   with at least `horizon` waypoints (m, ENU); `agent` is optional (default: the index).
//! * `mi_json` output: `{"mutual_information_nats", "weight_entropy_nats", "usable_clusters",
//!   "horizon", "robots", "sensor", "gradient_nats_per_m": [{"agent", "waypoints": [[gx, gy, gz],
//!   …]}]}`: eq 17 for the first `horizon` waypoints of every robot, and eq 18 per waypoint.

use crate::likelihood::{GaussianBearing, GaussianRange, Likelihood, PoissonChemical, SensorModel};
use crate::mutual_information::{ClusterBelief, Workspace};
use plotters::prelude::*;
use serde::Deserialize;
use serde_json::json;

/// Why a tool could not run.
#[derive(Debug, thiserror::Error)]
pub enum ToolError {
    /// The input JSON does not parse into the documented format.
    #[error("bad JSON input ({what}): {message}")]
    Json {
        /// Which input.
        what: &'static str,
        /// The parser's message.
        message: String,
    },
    /// The input parses but cannot be used.
    #[error("bad input: {0}")]
    Input(String),
    /// Drawing the SVG failed.
    #[error("rendering failed: {0}")]
    Render(String),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RobotsFile {
    robots: Vec<RobotEntry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RobotEntry {
    #[serde(default)]
    agent: Option<u32>,
    waypoints: Vec<[f64; 3]>,
}

fn parse_belief(belief_json: &str) -> Result<ClusterBelief, ToolError> {
    let b: ClusterBelief = serde_json::from_str(belief_json).map_err(|e| ToolError::Json { what: "belief", message: e.to_string() })?;
    if b.centroids.len() != b.weights.len() {
        return Err(ToolError::Input(format!("{} centroids but {} weights", b.centroids.len(), b.weights.len())));
    }
    if b.usable().0.is_empty() {
        return Err(ToolError::Input("no cluster with finite source terms and positive weight".into()));
    }
    Ok(b)
}

/// `demait tool mi`: eq 17 and eq 18 for the robots' first `horizon` waypoints, chemical sensor
/// (eq 15, default [`PoissonChemical`]).
pub fn mi_json(belief_json: &str, robots_json: &str, horizon: usize) -> Result<serde_json::Value, ToolError> {
    mi_json_with(belief_json, robots_json, horizon, &SensorModel::default())
}

/// [`mi_json`] with any sensor model.
pub fn mi_json_with(belief_json: &str, robots_json: &str, horizon: usize, sensor: &SensorModel) -> Result<serde_json::Value, ToolError> {
    let belief = parse_belief(belief_json)?;
    let robots: RobotsFile = serde_json::from_str(robots_json).map_err(|e| ToolError::Json { what: "robots", message: e.to_string() })?;
    if horizon == 0 {
        return Err(ToolError::Input("horizon must be ≥ 1".into()));
    }
    let mut positions = Vec::new();
    for (r, robot) in robots.robots.iter().enumerate() {
        if robot.waypoints.len() < horizon {
            return Err(ToolError::Input(format!("robot {r} has {} waypoints, horizon is {horizon}", robot.waypoints.len())));
        }
        let wps = &robot.waypoints[..horizon];
        if !wps.iter().flatten().all(|v| v.is_finite()) {
            return Err(ToolError::Input(format!("robot {r} has a non-finite waypoint")));
        }
        positions.extend_from_slice(wps);
    }
    let mut gradient = vec![[0.0; 3]; positions.len()];
    let mi = Workspace::new().evaluate(&belief, &positions, sensor, Some(&mut gradient));
    let per_robot: Vec<_> = robots
        .robots
        .iter()
        .enumerate()
        .map(|(r, robot)| {
            json!({
                "agent": robot.agent.unwrap_or(r as u32),
                "waypoints": gradient[r * horizon..(r + 1) * horizon],
            })
        })
        .collect();
    Ok(json!({
        "mutual_information_nats": mi,
        "weight_entropy_nats": belief.weight_entropy(),
        "usable_clusters": belief.usable().0.len(),
        "horizon": horizon,
        "robots": robots.robots.len(),
        "sensor": sensor_name(sensor),
        "gradient_nats_per_m": per_robot,
    }))
}

fn sensor_name(sensor: &SensorModel) -> &'static str {
    match sensor {
        SensorModel::Chemical(_) => "chemical",
        SensorModel::Range(_) => "range",
        SensorModel::Bearing(_) => "bearing",
    }
}

/// The sensor of an info map, by CLI name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SensorKind {
    /// Chemical sensor, Poisson (eq 15), Fig 4 (c).
    Chemical,
    /// Range sensor, Gaussian (eq 21), Fig 4 (b).
    Range,
    /// Bearing sensor, Gaussian (eq 21), Fig 4 (a).
    Bearing,
}

impl std::str::FromStr for SensorKind {
    type Err = ToolError;
    fn from_str(s: &str) -> Result<Self, ToolError> {
        match s {
            "chemical" => Ok(Self::Chemical),
            "range" => Ok(Self::Range),
            "bearing" => Ok(Self::Bearing),
            other => Err(ToolError::Input(format!("sensor `{other}` is not chemical|range|bearing"))),
        }
    }
}

impl SensorKind {
    /// The sensor model with its default parameters.
    pub fn model(self) -> SensorModel {
        match self {
            Self::Chemical => SensorModel::Chemical(PoissonChemical::default()),
            Self::Range => SensorModel::Range(GaussianRange::default()),
            Self::Bearing => SensorModel::Bearing(GaussianBearing::default()),
        }
    }
}

/// Options of [`infomap_svg`].
#[derive(Debug, Clone, PartialEq)]
pub struct InfomapOptions {
    /// South-west corner of the map (m); `None`: the clusters' bounding box padded by 25 % (≥ 10 m).
    pub area_min_m: Option<[f64; 2]>,
    /// North-east corner (m); `None` as above.
    pub area_max_m: Option<[f64; 2]>,
    /// Sensor altitude (m); `None`: the weighted mean source height of the clusters.
    pub altitude_m: Option<f64>,
    /// Grid cells per side for the MI field (2..=400).
    pub cells: usize,
    /// Gradient arrows per side (0 = none, ≤ 100).
    pub arrows: usize,
    /// Image side (px).
    pub size_px: u32,
}

impl Default for InfomapOptions {
    fn default() -> Self {
        Self { area_min_m: None, area_max_m: None, altitude_m: None, cells: 80, arrows: 16, size_px: 640 }
    }
}

/// The area, altitude and the single-robot MI field of an info map (also used by the tests).
pub struct InfoField {
    /// South-west corner (m).
    pub min_m: [f64; 2],
    /// North-east corner (m).
    pub max_m: [f64; 2],
    /// Sensor altitude (m).
    pub altitude_m: f64,
    /// MI (nats) at cell centres, row-major from the south-west, `cells × cells`.
    pub values: Vec<f64>,
    /// Cells per side.
    pub cells: usize,
}

/// Eq 17 for one robot (T = R = 1) at the centre of every cell of a grid over the area.
pub fn info_field<L: Likelihood + ?Sized>(
    belief: &ClusterBelief,
    likelihood: &L,
    options: &InfomapOptions,
) -> Result<InfoField, ToolError> {
    let (idx, w) = belief.usable();
    if idx.is_empty() {
        return Err(ToolError::Input("no usable cluster".into()));
    }
    let cells = options.cells.clamp(2, 400);
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    let mut z = 0.0;
    for (&i, &wi) in idx.iter().zip(&w) {
        let a = &belief.centroids[i];
        for ax in 0..2 {
            lo[ax] = lo[ax].min(a[ax]);
            hi[ax] = hi[ax].max(a[ax]);
        }
        z += wi * a[2];
    }
    for ax in 0..2 {
        let pad = (0.25 * (hi[ax] - lo[ax])).max(10.0);
        lo[ax] -= pad;
        hi[ax] += pad;
    }
    let lo = options.area_min_m.unwrap_or(lo);
    let hi = options.area_max_m.unwrap_or(hi);
    let altitude = options.altitude_m.unwrap_or(z);
    if !(lo.iter().chain(&hi).all(|v| v.is_finite()) && lo[0] < hi[0] && lo[1] < hi[1] && altitude.is_finite()) {
        return Err(ToolError::Input("empty or non-finite map area / altitude".into()));
    }
    let mut ws = Workspace::new();
    let mut values = Vec::with_capacity(cells * cells);
    for row in 0..cells {
        for col in 0..cells {
            let p = cell_centre(lo, hi, cells, row, col, altitude);
            values.push(ws.evaluate(belief, &[p], likelihood, None));
        }
    }
    Ok(InfoField { min_m: lo, max_m: hi, altitude_m: altitude, values, cells })
}

fn cell_centre(lo: [f64; 2], hi: [f64; 2], cells: usize, row: usize, col: usize, z: f64) -> [f64; 3] {
    let fx = (col as f64 + 0.5) / cells as f64;
    let fy = (row as f64 + 0.5) / cells as f64;
    [lo[0] + fx * (hi[0] - lo[0]), lo[1] + fy * (hi[1] - lo[1]), z]
}

/// Blue (0) → cyan → yellow → red (1), the jet-like map of the paper's Fig 4.
fn colour(t: f64) -> RGBColor {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let ch = |c: f64| ((1.5 - (4.0 * t - c).abs()).clamp(0.0, 1.0) * 255.0) as u8;
    RGBColor(ch(3.0), ch(2.0), ch(1.0))
}

fn render_err<E: std::fmt::Debug>(e: E) -> ToolError {
    ToolError::Render(format!("{e:?}"))
}

/// The title line of an info map: the sensor model, its noise parameter and the altitude.
fn infomap_title(model: &SensorModel, altitude_m: f64) -> String {
    let sensor = match model {
        SensorModel::Chemical(c) => format!("Chemical sensor (Poisson, eq 15, f_s = {} Hz)", c.sample_rate_hz),
        SensorModel::Range(r) => format!("Range sensor (Gaussian, eq 21, σ = {} m)", r.sigma_m),
        SensorModel::Bearing(b) => format!("Bearing sensor (Gaussian, eq 21, σ = {} rad)", b.sigma_rad),
    };
    format!("{sensor}: MI at z = {altitude_m:.1} m")
}

/// `demait tool infomap`: the single-robot MI field over the area as an SVG, as in the paper's
/// Fig 4 (a)–(c): a title naming the sensor model, x/y axes with ticks in metres, the field in
/// colour (blue = 0 to red = the field's maximum) with a colour bar in nats, the eq 18 gradient
/// as black arrows (length ∝ |∇I|, the longest one arrow spacing; its value in the footer) and
/// the clusters' source positions as white dots (area ∝ weight). The plot area keeps the
/// map's aspect ratio (metres are square).
pub fn infomap_svg(belief_json: &str, sensor: SensorKind, options: &InfomapOptions) -> Result<String, ToolError> {
    let belief = parse_belief(belief_json)?;
    let model = sensor.model();
    let field = info_field(&belief, &model, options)?;
    let (lo, hi, cells) = (field.min_m, field.max_m, field.cells);
    let max_value = field.values.iter().fold(0.0f64, |m, &v| m.max(v));

    // gradient arrows on a coarser grid
    let arrows = options.arrows.min(100);
    let mut ws = Workspace::new();
    let mut arrow_list = Vec::new();
    let mut max_grad = 0.0f64;
    for row in 0..arrows {
        for col in 0..arrows {
            let p = cell_centre(lo, hi, arrows, row, col, field.altitude_m);
            let mut g = [[0.0; 3]];
            ws.evaluate(&belief, &[p], &model, Some(&mut g));
            let mag = g[0][0].hypot(g[0][1]);
            max_grad = max_grad.max(mag);
            arrow_list.push((p, g[0]));
        }
    }

    // layout (px): title, plot (aspect of the area), x labels, footer; y labels left, colour
    // bar right
    let side = f64::from(options.size_px.clamp(200, 4000));
    let (title_px, footer_px, x_label_px, y_label_px, bar_px, margin_px) = (34.0, 26.0, 44.0, 56.0, 120.0, 12.0);
    let plot = (side - x_label_px - title_px - footer_px - 2.0 * margin_px).max(50.0);
    let aspect = ((hi[0] - lo[0]) / (hi[1] - lo[1])).clamp(0.5, 2.0);
    let (plot_w, plot_h) = (plot * aspect, plot);
    let width = (y_label_px + plot_w + bar_px + 2.0 * margin_px).round() as u32;
    let height = (title_px + plot_h + x_label_px + footer_px + 2.0 * margin_px).round() as u32;
    let main_w = (y_label_px + plot_w + 2.0 * margin_px).round() as u32;
    let top = if max_value > 0.0 { max_value } else { 1.0 };
    let title = infomap_title(&model, field.altitude_m);
    let footer = if max_grad > 0.0 {
        format!("arrows: gradient of MI (eq 18), longest = {max_grad:.3} nats/m; dots: clusters (area ~ weight)")
    } else {
        "gradient of MI is zero everywhere; dots: clusters (area ~ weight)".to_string()
    };
    let (_, w) = belief.usable();
    let w_max = w.iter().fold(0.0f64, |m, &x| m.max(x));

    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(render_err)?;
        let root = root.titled(&title, ("sans-serif", 20)).map_err(render_err)?;
        let (body, foot) = root.split_vertically(height.saturating_sub(title_px as u32 + footer_px as u32));
        foot.draw(&Text::new(footer, (margin_px as i32, 4), ("sans-serif", 15))).map_err(render_err)?;
        let (main, bar) = body.split_horizontally(main_w);

        let mut chart = ChartBuilder::on(&main)
            .margin(margin_px as u32)
            .x_label_area_size(x_label_px as u32)
            .y_label_area_size(y_label_px as u32)
            .build_cartesian_2d(lo[0]..hi[0], lo[1]..hi[1])
            .map_err(render_err)?;
        let (dx, dy) = ((hi[0] - lo[0]) / cells as f64, (hi[1] - lo[1]) / cells as f64);
        chart
            .draw_series((0..cells * cells).map(|k| {
                let (row, col) = (k / cells, k % cells);
                let x0 = lo[0] + col as f64 * dx;
                let y0 = lo[1] + row as f64 * dy;
                let t = if max_value > 0.0 { field.values[k] / max_value } else { 0.0 };
                Rectangle::new([(x0, y0), (x0 + dx, y0 + dy)], colour(t).filled())
            }))
            .map_err(render_err)?;
        // axes after the field so that the ticks are on top
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(6)
            .y_labels(6)
            .x_desc("x (m, east)")
            .y_desc("y (m, north)")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .label_style(("sans-serif", 15))
            .axis_desc_style(("sans-serif", 17))
            .draw()
            .map_err(render_err)?;
        if arrows > 0 && max_grad > 0.0 {
            let spacing = ((hi[0] - lo[0]) / arrows as f64).min((hi[1] - lo[1]) / arrows as f64);
            let scale = 0.9 * spacing / max_grad;
            for (p, g) in &arrow_list {
                let (ux, uy) = (g[0] * scale, g[1] * scale);
                if ux.hypot(uy) < 0.05 * spacing {
                    continue;
                }
                let tip = (p[0] + ux, p[1] + uy);
                // arrow head: two short strokes at ±25° back from the tip
                let (len, ang) = (ux.hypot(uy), uy.atan2(ux));
                let head = 0.3 * len;
                let wing = |s: f64| (tip.0 - head * (ang + s).cos(), tip.1 - head * (ang + s).sin());
                let style = BLACK.stroke_width(1);
                chart
                    .draw_series([
                        PathElement::new(vec![(p[0], p[1]), tip], style),
                        PathElement::new(vec![wing(0.44), tip, wing(-0.44)], style),
                    ])
                    .map_err(render_err)?;
            }
        }
        let (idx, _) = belief.usable();
        let radius = |wi: f64| if w_max > 0.0 { (2.0 + 5.0 * (wi / w_max).sqrt()).round() as i32 } else { 3 };
        chart
            .draw_series(idx.iter().zip(&w).map(|(&i, &wi)| {
                let a = &belief.centroids[i];
                Circle::new((a[0], a[1]), radius(wi), WHITE.filled())
            }))
            .map_err(render_err)?;
        chart
            .draw_series(idx.iter().zip(&w).map(|(&i, &wi)| {
                let a = &belief.centroids[i];
                Circle::new((a[0], a[1]), radius(wi), BLACK.stroke_width(1))
            }))
            .map_err(render_err)?;

        // colour bar: the same map from 0 to the maximum, ticks in nats
        let mut bar_chart = ChartBuilder::on(&bar)
            .margin_top(margin_px as u32)
            .margin_bottom((margin_px + x_label_px) as u32)
            .margin_left(8)
            .margin_right(4)
            .set_label_area_size(LabelAreaPosition::Right, 64)
            .build_cartesian_2d(0.0..1.0, 0.0..top)
            .map_err(render_err)?;
        let steps = 128;
        bar_chart
            .draw_series((0..steps).map(|s| {
                let (a, b) = (s as f64 / steps as f64, (s + 1) as f64 / steps as f64);
                Rectangle::new([(0.0, a * top), (1.0, b * top)], colour(0.5 * (a + b)).filled())
            }))
            .map_err(render_err)?;
        bar_chart
            .configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .y_labels(6)
            .y_desc("MI (nats)")
            .y_label_formatter(&|v| format!("{v:.2}"))
            .label_style(("sans-serif", 15))
            .axis_desc_style(("sans-serif", 17))
            .draw()
            .map_err(render_err)?;
        root.present().map_err(render_err)?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    const TWO: &str =
        r#"{"centroids": [[30, 50, 2, 500, 2, 0, 0.35, 0.75], [70, 50, 2, 500, 2, 3.14159, 0.35, 0.75]], "weights": [0.5, 0.5]}"#;

    #[test]
    fn mi_json_reports_mi_and_gradient_per_robot() {
        let robots =
            r#"{"robots": [{"agent": 4, "waypoints": [[50, 40, 2], [50, 45, 2], [1, 1, 1]]}, {"waypoints": [[35, 50, 2], [60, 50, 2]]}]}"#;
        let v = mi_json_with(TWO, robots, 2, &SensorKind::Range.model()).unwrap();
        let mi = v["mutual_information_nats"].as_f64().unwrap();
        assert!(mi > 0.0 && mi <= 2f64.ln());
        assert_eq!(v["gradient_nats_per_m"][0]["agent"], 4);
        assert_eq!(v["gradient_nats_per_m"][1]["agent"], 1);
        assert_eq!(v["gradient_nats_per_m"][1]["waypoints"].as_array().unwrap().len(), 2);
        assert!(mi_json(TWO, robots, 3).is_err()); // second robot too short
        assert!(mi_json("{", robots, 1).is_err());
        assert!(mi_json(TWO, r#"{"robots": [{"waypoints": [[0, 0]]}]}"#, 1).is_err());
    }

    #[test]
    fn range_info_map_is_low_on_the_bisector() {
        // Fig 4 (b1): a range sensor cannot tell two sources apart from their perpendicular bisector
        let belief: ClusterBelief = serde_json::from_str(TWO).unwrap();
        let opts = InfomapOptions { area_min_m: Some([0.0, 0.0]), area_max_m: Some([100.0, 100.0]), cells: 20, ..Default::default() };
        let f = info_field(&belief, &SensorKind::Range.model(), &opts).unwrap();
        // cells 9/10 straddle x = 50 — use an exact bisector point instead
        let mut ws = Workspace::new();
        let on = ws.evaluate(&belief, &[[50.0, 20.0, 2.0]], &SensorKind::Range.model(), None);
        let off = ws.evaluate(&belief, &[[30.0, 20.0, 2.0]], &SensorKind::Range.model(), None);
        assert!(on < 1e-9 && off > 0.1, "{on} {off}");
        assert_eq!(f.values.len(), 400);
        // bearing: low along the line through both sources (both seen in the same direction)
        let b = SensorKind::Bearing.model();
        let along = ws.evaluate(&belief, &[[5.0, 50.0, 2.0]], &b, None);
        let across = ws.evaluate(&belief, &[[50.0, 30.0, 2.0]], &b, None);
        assert!(along < 1e-6 && across > 0.3, "{along} {across}");
    }

    #[test]
    fn infomap_renders_svg_for_every_sensor() {
        for s in ["chemical", "range", "bearing"] {
            let kind: SensorKind = s.parse().unwrap();
            let svg = infomap_svg(TWO, kind, &InfomapOptions { cells: 10, arrows: 5, size_px: 200, ..Default::default() }).unwrap();
            assert!(svg.starts_with("<svg") && svg.contains("<rect"), "{s}");
            // a title naming the sensor, axis titles in metres, the colour bar's unit
            assert!(svg.contains(&format!("{}{} sensor", s[..1].to_uppercase(), &s[1..])), "{s}: no title");
            assert!(svg.contains("x (m, east)") && svg.contains("y (m, north)") && svg.contains("MI (nats)"), "{s}");
            assert!(svg.contains("<circle"), "{s}: no clusters");
        }
        assert!("sonar".parse::<SensorKind>().is_err());
    }
}

#[cfg(test)]
mod pictures {
    /// Writes Fig 4 (a1)–(c1)-like maps for two particles to $INFOMAP_DIR (default: skipped).
    #[test]
    #[ignore]
    fn write_fig4_maps() {
        let Ok(dir) = std::env::var("INFOMAP_DIR") else { return };
        let two =
            r#"{"centroids": [[35, 60, 2, 500, 2, 4.712, 0.35, 0.75], [65, 40, 2, 500, 2, 4.712, 0.35, 0.75]], "weights": [0.5, 0.5]}"#;
        let opts = super::InfomapOptions { area_min_m: Some([0.0, 0.0]), area_max_m: Some([100.0, 100.0]), ..Default::default() };
        for s in ["bearing", "range", "chemical"] {
            let svg = super::infomap_svg(two, s.parse().unwrap(), &opts).unwrap();
            std::fs::write(format!("{dir}/infomap_{s}.svg"), svg).unwrap();
        }
    }
}
