//! Offline tool `demait tool orca`: steps an ORCA-only simulation from a JSON scenario.
//!
//! Scenario: `{ "dt_s": 0.1, "agents": [ { "position": [x,y,z], "velocity": [..],
//! "preferred_velocity": [..], "radius_m": 2.5, "max_speed_m_s": 3.5, "time_horizon_s": 5.0 } ] }`
//! (`dt_s` optional, default 0.1 s). Each step every agent picks its ORCA velocity for its constant
//! preferred velocity (all from the same previous state), then all positions advance by v·dt.
//! Output: `{ "dt_s", "steps": [ { "step", "time_s", "velocities": [[..]], "positions": [[..]] } ],
//! "min_distance_m" }`.

use crate::orca::{Agent, OrcaSolver};
use serde::Deserialize;

/// Errors of the ORCA tool.
#[derive(Debug, thiserror::Error)]
pub enum ToolError {
    /// The scenario is not valid JSON of the expected shape.
    #[error("scenario: {0}")]
    Parse(#[from] serde_json::Error),
    /// A value is out of range.
    #[error("scenario: {0}")]
    Invalid(String),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioAgent {
    position: [f64; 3],
    #[serde(default)]
    velocity: [f64; 3],
    preferred_velocity: [f64; 3],
    radius_m: f64,
    max_speed_m_s: f64,
    time_horizon_s: f64,
}

fn default_dt() -> f64 {
    0.1
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Scenario {
    #[serde(default = "default_dt")]
    dt_s: f64,
    agents: Vec<ScenarioAgent>,
}

/// Largest number of steps the tool will run (bounds the output size).
pub const MAX_TOOL_STEPS: usize = 100_000;
/// Largest number of agents in a scenario.
pub const MAX_TOOL_AGENTS: usize = 1000;

/// Runs `steps` ORCA steps of `scenario_json` and returns each step's velocities (see module docs).
pub fn orca_json(scenario_json: &str, steps: usize) -> Result<serde_json::Value, ToolError> {
    let scenario: Scenario = serde_json::from_str(scenario_json)?;
    if !(scenario.dt_s.is_finite() && scenario.dt_s > 0.0) {
        return Err(ToolError::Invalid("dt_s must be finite and > 0".into()));
    }
    if steps > MAX_TOOL_STEPS || scenario.agents.len() > MAX_TOOL_AGENTS {
        return Err(ToolError::Invalid(format!("at most {MAX_TOOL_STEPS} steps and {MAX_TOOL_AGENTS} agents")));
    }
    for (i, a) in scenario.agents.iter().enumerate() {
        let finite = a.position.iter().chain(&a.velocity).chain(&a.preferred_velocity).all(|v| v.is_finite());
        let valid = finite
            && a.radius_m >= 0.0
            && a.radius_m.is_finite()
            && a.max_speed_m_s > 0.0
            && a.max_speed_m_s.is_finite()
            && a.time_horizon_s > 0.0
            && a.time_horizon_s.is_finite();
        if !valid {
            return Err(ToolError::Invalid(format!("agent {i}: non-finite or non-positive value")));
        }
    }
    let mut agents: Vec<Agent> = scenario
        .agents
        .iter()
        .map(|a| Agent { position: a.position, velocity: a.velocity, radius_m: a.radius_m, max_speed_m_s: a.max_speed_m_s })
        .collect();
    let mut solver = OrcaSolver::with_capacity(agents.len());
    let mut others = Vec::with_capacity(agents.len());
    let mut out_steps = Vec::with_capacity(steps);
    let mut min_distance = f64::INFINITY;
    for step in 0..steps {
        let mut velocities = Vec::with_capacity(agents.len());
        for (i, agent) in agents.iter().enumerate() {
            others.clear();
            others.extend(agents.iter().enumerate().filter(|(j, _)| *j != i).map(|(_, a)| *a));
            let spec = &scenario.agents[i];
            velocities.push(solver.velocity(agent, &others, spec.preferred_velocity, spec.time_horizon_s, scenario.dt_s));
        }
        for (agent, velocity) in agents.iter_mut().zip(&velocities) {
            agent.velocity = *velocity;
            for (p, v) in agent.position.iter_mut().zip(velocity) {
                *p += v * scenario.dt_s;
            }
        }
        for i in 0..agents.len() {
            for j in (i + 1)..agents.len() {
                let d: f64 = (0..3).map(|k| (agents[i].position[k] - agents[j].position[k]).powi(2)).sum::<f64>().sqrt();
                min_distance = min_distance.min(d);
            }
        }
        out_steps.push(serde_json::json!({
            "step": step,
            "time_s": (step + 1) as f64 * scenario.dt_s,
            "velocities": velocities,
            "positions": agents.iter().map(|a| a.position).collect::<Vec<_>>(),
        }));
    }
    Ok(serde_json::json!({
        "dt_s": scenario.dt_s,
        "steps": out_steps,
        "min_distance_m": if min_distance.is_finite() { serde_json::json!(min_distance) } else { serde_json::Value::Null },
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn head_on_scenario_keeps_distance() {
        let scenario = r#"{ "dt_s": 0.05, "agents": [
            { "position": [-10, 0, 5], "preferred_velocity": [2, 0, 0], "radius_m": 2.5, "max_speed_m_s": 3.5, "time_horizon_s": 5 },
            { "position": [10, 0, 5], "preferred_velocity": [-2, 0, 0], "radius_m": 2.5, "max_speed_m_s": 3.5, "time_horizon_s": 5 } ] }"#;
        let out = orca_json(scenario, 200).unwrap();
        assert_eq!(out["steps"].as_array().unwrap().len(), 200);
        assert_eq!(out["steps"][0]["velocities"].as_array().unwrap().len(), 2);
        assert!(out["min_distance_m"].as_f64().unwrap() > 4.95);
    }

    #[test]
    fn bad_scenarios_are_errors() {
        assert!(orca_json("not json", 1).is_err());
        assert!(orca_json(r#"{"agents": [], "extra": 1}"#, 1).is_err());
        let bad = r#"{ "agents": [ { "position": [0,0,0], "preferred_velocity": [1,0,0], "radius_m": 1, "max_speed_m_s": 0, "time_horizon_s": 5 } ] }"#;
        assert!(matches!(orca_json(bad, 1), Err(ToolError::Invalid(_))));
        assert!(orca_json(r#"{"agents": []}"#, MAX_TOOL_STEPS + 1).is_err());
    }
}
