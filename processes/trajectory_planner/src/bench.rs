//! Self-timed benchmarks for `demait bench trajectory --json`.

use crate::{Config, TrajectoryPlanner};
use serde_json::{json, Value};
use std::time::Instant;

/// The benchmark problem: 5 segments of 6–12 m in a 20 m box from rest.
pub fn five_segment_waypoints() -> Vec<[f64; 3]> {
    vec![[8.0, 2.0, 1.0], [14.0, 9.0, 2.0], [9.0, 16.0, 1.5], [1.0, 13.0, 2.5], [-3.0, 5.0, 1.0]]
}

/// Fixed segment times used for the QP-only figure (s).
pub const FIVE_SEGMENT_TIMES_S: [f64; 5] = [4.0, 4.0, 4.0, 4.0, 4.0];

fn median_ms(mut samples: Vec<f64>) -> f64 {
    samples.sort_by(f64::total_cmp);
    samples.get(samples.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Measures the QP for 5 segments with fixed times (goal ≤ 2 ms) and the full plan with time
/// allocation and feasibility (goal ≤ 50 ms). `quick` uses fewer repetitions.
pub fn bench_json(quick: bool) -> Value {
    let planner = match TrajectoryPlanner::new(Config::default()) {
        Ok(p) => p,
        Err(e) => return json!({ "error": e.to_string() }),
    };
    let start = [[0.0; 3]; 5];
    let waypoints = five_segment_waypoints();
    let (qp_reps, plan_reps) = if quick { (30, 5) } else { (300, 40) };
    let mut qp = Vec::with_capacity(qp_reps);
    for _ in 0..qp_reps {
        let t = Instant::now();
        let ok = planner.solve_fixed_times(start, &waypoints, &FIVE_SEGMENT_TIMES_S, 0).is_ok();
        qp.push(t.elapsed().as_secs_f64() * 1e3);
        if !ok {
            return json!({ "error": "fixed-time QP failed" });
        }
    }
    let mut plan = Vec::with_capacity(plan_reps);
    let mut iterations = 0;
    let mut stretch_rounds = 0;
    for _ in 0..plan_reps {
        let t = Instant::now();
        let result = planner.plan(start, &waypoints, 0);
        plan.push(t.elapsed().as_secs_f64() * 1e3);
        match result {
            Ok(p) => {
                iterations = p.iterations;
                stretch_rounds = p.stretch_rounds;
            }
            Err(e) => return json!({ "error": e.to_string() }),
        }
    }
    json!({
        "qp_5_segments_fixed_times.median_ms": median_ms(qp),
        "qp_5_segments_fixed_times.goal_ms": 2.0,
        "plan_5_segments_time_allocation.median_ms": median_ms(plan),
        "plan_5_segments_time_allocation.goal_ms": 50.0,
        "plan_5_segments_time_allocation.qp_evaluations": iterations,
        "plan_5_segments_time_allocation.stretch_rounds": stretch_rounds,
        "repetitions": { "qp": qp_reps, "plan": plan_reps },
        "degree": planner.config().degree,
    })
}

#[cfg(test)]
mod tests {
    /// `cargo test -p trajectory_planner --lib bench -- --ignored --nocapture` prints the figures.
    #[test]
    #[ignore]
    fn print_bench_json() {
        eprintln!("{}", super::bench_json(false));
    }

    #[test]
    fn quick_bench_runs() {
        let out = super::bench_json(true);
        assert!(out["qp_5_segments_fixed_times.median_ms"].as_f64().unwrap() > 0.0, "{out}");
        assert!(out["plan_5_segments_time_allocation.median_ms"].as_f64().unwrap() > 0.0, "{out}");
    }
}
