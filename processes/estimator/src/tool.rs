//! Offline tool: replay recorded measurements through the filter (`demait tool estimate`).
//!
//! # Input format
//! A JSON array of observations, each an object with exactly the fields of [`Observation`]:
//! ```json
//! [{"agent_id": 0, "sensor": "MOX", "seq": 0, "stamp_ns": 500000000,
//!   "position_m": [25.0, 21.0, 2.5], "compensated_value": 3.0, "raw_value": 2.1,
//!   "sample_rate_hz": 2.0}]
//! ```
//! (`sensor` is `"MOX"` or `"MPS"`; values in encounters per sample; `sample_rate_hz` 0 = use the
//! configured f_s). Observations are pushed in stamp order and folded once per
//! [`TOOL_UPDATE_PERIOD_NS`] window: the update for window `[t, t + 1 s)` runs at `now = t + 1 s`.
//! Malformed observations are rejected and counted, exactly as in flight.
//!
//! # Output
//! `{"mean": [8], "std": [8], "mle": [8], "effective_sample_size", "updates",
//! "observations_folded", "rejected": {reason: count}, "resets", "resamples"}`.

use serde_json::json;

use crate::config::{Config, ConfigError};
use crate::filter::{Estimate, ParticleFilter};
use crate::observation::{Observation, RejectReason};

/// Update period of the replay (1 s: fixed, so a replay does not depend on how its log was
/// chunked; the value itself is a choice, the paper gives none).
pub const TOOL_UPDATE_PERIOD_NS: u64 = 1_000_000_000;

/// Why the tool failed.
#[derive(Debug, thiserror::Error)]
pub enum ToolError {
    /// The measurements are not a JSON array of observations.
    #[error("measurements JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// The configuration is invalid.
    #[error("config: {0}")]
    Config(#[from] ConfigError),
    /// Nothing was folded (empty input or everything rejected).
    #[error("no valid observation in the input")]
    NoObservations,
}

/// Runs the filter (seed `config.seed`) over the measurements and returns the final estimate.
pub fn estimate_from_json(measurements_json: &str, config: Config) -> Result<serde_json::Value, ToolError> {
    let mut observations: Vec<Observation> = serde_json::from_str(measurements_json)?;
    observations.sort_by_key(|o| o.stamp_ns);
    let mut filter = ParticleFilter::new(config, config.seed)?;
    let mut last: Option<Estimate> = None;
    let mut window_end: Option<u64> = None;
    for obs in observations {
        let end = (obs.stamp_ns / TOOL_UPDATE_PERIOD_NS + 1).saturating_mul(TOOL_UPDATE_PERIOD_NS);
        if let Some(w) = window_end {
            if end > w {
                if let Some(out) = filter.update(w) {
                    last = Some(out.estimate);
                }
            }
        }
        window_end = Some(end);
        let _ = filter.push_observation(obs);
    }
    if let Some(w) = window_end {
        if let Some(out) = filter.update(w) {
            last = Some(out.estimate);
        }
    }
    let estimate = last.ok_or(ToolError::NoObservations)?;
    let counters = filter.counters();
    let rejected: serde_json::Map<String, serde_json::Value> =
        RejectReason::ALL.iter().map(|r| (format!("{r:?}"), json!(counters.rejected[*r as usize]))).collect();
    Ok(json!({
        "mean": estimate.mean,
        "std": estimate.std,
        "mle": estimate.mle,
        "effective_sample_size": estimate.effective_sample_size,
        "updates": counters.updates,
        "observations_folded": counters.folded,
        "rejected": rejected,
        "resets": counters.resets,
        "resamples": counters.resamples,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario;

    #[test]
    fn replays_a_recording_and_reports_rejections() {
        let config = Config { particle_count: 2000, ..Config::default() };
        let sensors = scenario::ring([25.0, 25.0], 4.0, 2.5, 16);
        let batches = scenario::ring_observations(&scenario::PAPER_TRUTH, &config.plume, &sensors, 6, 2.0, None, 3);
        let mut all: Vec<Observation> = batches.into_iter().flatten().collect();
        // one malformed observation (a negative count) and one duplicate
        all.push(Observation { seq: 999, compensated_value: -5.0, ..all[0] });
        all.push(all[1]);
        let json = serde_json::to_string(&all).unwrap();
        let out = estimate_from_json(&json, config).unwrap();
        assert_eq!(out["observations_folded"], 96);
        assert_eq!(out["rejected"]["ValueOutOfRange"], 1);
        assert_eq!(out["rejected"]["Duplicate"], 1);
        // stamps 0.5, 1.0, …, 3.0 s fall in the windows [0,1), [1,2), [2,3), [3,4)
        assert_eq!(out["updates"], 4);
        assert!(out["mean"][0].as_f64().unwrap().is_finite());
        assert!(matches!(estimate_from_json("{", config), Err(ToolError::Json(_))));
        assert!(matches!(estimate_from_json("[]", config), Err(ToolError::NoObservations)));
    }
}
