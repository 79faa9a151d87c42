//! Offline tool `demait tool minsnap`: minimum-snap trajectory through waypoints from JSON.

use crate::{Config, PlanError, Planned, TrajectoryPlanner};
use serde_json::{json, Value};

/// Errors of [`minsnap_json`].
#[derive(Debug, thiserror::Error)]
pub enum ToolError {
    /// The waypoints JSON could not be parsed.
    #[error("waypoints JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// The JSON parsed but does not describe waypoints.
    #[error("waypoints JSON: {0}")]
    Format(String),
    /// Planning failed.
    #[error(transparent)]
    Plan(#[from] PlanError),
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Input {
    /// Start state: position only (at rest), or up to 5 rows position..snap.
    start: Vec<Value>,
    waypoints: Vec<[f64; 3]>,
}

fn point(value: &Value) -> Result<[f64; 3], ToolError> {
    serde_json::from_value::<[f64; 3]>(value.clone()).map_err(ToolError::from)
}

/// Parses `[[x,y,z], ...]` (first point = start at rest) or
/// `{"start": [x,y,z] | [[pos],[vel],[acc],[jerk],[snap]], "waypoints": [[x,y,z], ...]}`.
fn parse(waypoints_json: &str) -> Result<([[f64; 3]; 5], Vec<[f64; 3]>), ToolError> {
    let value: Value = serde_json::from_str(waypoints_json)?;
    let mut start = [[0.0; 3]; 5];
    if value.is_array() {
        let points: Vec<[f64; 3]> = serde_json::from_value(value)?;
        let (first, rest) = points.split_first().ok_or_else(|| ToolError::Format("need a start point and at least one waypoint".into()))?;
        start[0] = *first;
        return Ok((start, rest.to_vec()));
    }
    let input: Input = serde_json::from_value(value)?;
    if input.start.len() == 3 && input.start.iter().all(Value::is_number) {
        start[0] = point(&Value::Array(input.start))?;
    } else {
        if input.start.is_empty() || input.start.len() > 5 {
            return Err(ToolError::Format("start must be [x,y,z] or 1..=5 rows of [x,y,z]".into()));
        }
        for (row, v) in start.iter_mut().zip(&input.start) {
            *row = point(v)?;
        }
    }
    Ok((start, input.waypoints))
}

/// Plans (or solves for fixed `times`) and returns coefficients, segment times, cost and
/// samples of position, velocity and acceleration at `sample_times` (s from the start; default
/// 21 evenly spaced). With `times` given the trajectory is the raw QP at those times (feasibility
/// reported, not enforced); without, it is [`TrajectoryPlanner::plan`] with the default config.
pub fn minsnap_json(
    waypoints_json: &str,
    times: Option<Vec<f64>>,
    degree: Option<usize>,
    sample_times: Option<Vec<f64>>,
) -> Result<Value, ToolError> {
    let (start, waypoints) = parse(waypoints_json)?;
    let mut config = Config::default();
    if let Some(degree) = degree {
        config.degree = degree;
    }
    let planner = TrajectoryPlanner::new(config.clone())?;
    let planned: Planned = match &times {
        Some(times) => planner.solve_fixed_times(start, &waypoints, times, 0)?,
        None => planner.plan(start, &waypoints, 0)?,
    };
    let duration = planned.trajectory.duration_s();
    let samples_at = sample_times.unwrap_or_else(|| (0..=20).map(|i| duration * i as f64 / 20.0).collect());
    let samples: Vec<Value> = samples_at
        .iter()
        .map(|&t| {
            json!({
                "t_s": t,
                "position_m": planned.trajectory.evaluate(t, 0),
                "velocity_m_s": planned.trajectory.evaluate(t, 1),
                "acceleration_m_s2": planned.trajectory.evaluate(t, 2),
            })
        })
        .collect();
    let feasible = crate::within_planned_limits(&config, &planned.extrema);
    Ok(json!({
        "degree": config.degree,
        "coefficient_order": "ascending powers of t in s from each segment start, per axis x, y, z",
        "segments": planned.trajectory.segments.iter().map(|s| json!({
            "duration_s": s.duration_s,
            "coefficients": s.coefficients.iter().map(|axis| axis[..=config.degree].to_vec()).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
        "segment_times_s": planned.segment_times_s,
        "snap_cost_m2_s7": planned.snap_cost,
        "total_cost": planned.total_cost,
        "time_weight_m2_s8": config.time_weight,
        "iterations": planned.iterations,
        "stretch_rounds": planned.stretch_rounds,
        "max_speed_m_s": planned.extrema.max_speed_m_s,
        "max_thrust_m_s2": planned.extrema.max_thrust_m_s2,
        "feasible": feasible,
        "samples": samples,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_times_rest_to_rest_reports_analytic_midpoint() {
        // smoothstep9(½) = ½ and its derivative 315/128 · Δ/T at the midpoint
        let out = minsnap_json("[[0,0,0],[4,0,0]]", Some(vec![2.0]), None, Some(vec![1.0])).unwrap();
        let sample = &out["samples"][0];
        assert!((sample["position_m"][0].as_f64().unwrap() - 2.0).abs() < 1e-9);
        assert!((sample["velocity_m_s"][0].as_f64().unwrap() - 315.0 / 128.0 * 2.0).abs() < 1e-9);
        assert_eq!(out["segments"][0]["coefficients"][0].as_array().unwrap().len(), 10);
    }

    #[test]
    fn object_form_with_moving_start_and_allocation() {
        let input = r#"{"start": [[0,0,1],[1,0,0]], "waypoints": [[5,0,1],[5,5,1]]}"#;
        let out = minsnap_json(input, None, Some(10), None).unwrap();
        assert_eq!(out["feasible"], true);
        assert_eq!(out["samples"].as_array().unwrap().len(), 21);
        assert!((out["samples"][0]["velocity_m_s"][0].as_f64().unwrap() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn bad_inputs_are_errors() {
        assert!(matches!(minsnap_json("[]", None, None, None), Err(ToolError::Format(_))));
        assert!(matches!(minsnap_json("[[0,0,0]]", None, None, None), Err(ToolError::Plan(PlanError::NoWaypoints))));
        assert!(matches!(minsnap_json("{", None, None, None), Err(ToolError::Json(_))));
        assert!(matches!(minsnap_json("[[0,0,0],[1,0,0]]", None, Some(4), None), Err(ToolError::Plan(_))));
    }
}
