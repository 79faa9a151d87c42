//! Self-timed benchmarks for `demait bench controller --json`: ORCA with 10 neighbours (goal
//! ≤ 20 µs) and a full controller step with 9 neighbours (goal ≤ 50 µs).

use crate::guidance::DesiredState;
use crate::mavlink_link::VehicleState;
use crate::neighbours::NeighbourObservation;
use crate::orca::{Agent, OrcaSolver};
use crate::{Config, ConfigError, Controller};
use std::hint::black_box;
use std::time::Instant;

/// Ten neighbours on a ring around the own agent, all converging: every half-space is active.
pub fn ring_scenario(count: usize) -> (Agent, Vec<Agent>) {
    let own = Agent { position: [0.0, 0.0, 10.0], velocity: [1.0, 0.5, 0.0], radius_m: 2.5, max_speed_m_s: 3.5 };
    let neighbours = (0..count)
        .map(|i| {
            let angle = 2.0 * std::f64::consts::PI * i as f64 / count as f64;
            let (s, c) = angle.sin_cos();
            Agent {
                position: [12.0 * c, 12.0 * s, 10.0 + (i % 3) as f64],
                velocity: [-2.0 * c, -2.0 * s, 0.0],
                radius_m: 2.5,
                max_speed_m_s: 3.5,
            }
        })
        .collect();
    (own, neighbours)
}

/// A controller and inputs for one representative step (tracking, 9 neighbours).
pub fn controller_scenario() -> Result<(Controller, VehicleState, DesiredState, Vec<NeighbourObservation>), ConfigError> {
    let controller = Controller::new(Config::default())?;
    let now = 1_000_000_000;
    let state = VehicleState {
        position_m: [0.0, 0.0, 10.0],
        velocity_m_s: [1.0, 0.5, 0.0],
        attitude: [1.0, 0.0, 0.0, 0.0],
        body_rates_rad_s: [0.0; 3],
        stamp_ns: now,
        armed: true,
        offboard: true,
    };
    let desired = DesiredState { position: [0.5, 0.2, 10.0], velocity: [1.5, 0.5, 0.0], acceleration: [0.1, 0.0, 0.0], stamp_ns: now };
    let (_, agents) = ring_scenario(9);
    let neighbours = agents
        .iter()
        .enumerate()
        .map(|(i, a)| NeighbourObservation {
            agent_id: i as u32 + 1,
            position: a.position,
            velocity: a.velocity,
            stamp_ns: now - 100_000_000,
        })
        .collect();
    Ok((controller, state, desired, neighbours))
}

fn median(mut samples: Vec<f64>) -> f64 {
    samples.sort_by(|a, b| a.total_cmp(b));
    samples.get(samples.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Times `f` in batches of `batch` calls; returns (median, min) per call in µs over `batches`.
fn time_us(batches: usize, batch: usize, mut f: impl FnMut()) -> (f64, f64) {
    let mut samples = Vec::with_capacity(batches);
    for _ in 0..batches {
        let start = Instant::now();
        for _ in 0..batch {
            f();
        }
        samples.push(start.elapsed().as_secs_f64() * 1e6 / batch as f64);
    }
    let min = samples.iter().copied().fold(f64::INFINITY, f64::min);
    (median(samples), min)
}

/// Measures the figures; `quick` runs fewer repetitions (for CI smoke tests).
pub fn bench_json(quick: bool) -> serde_json::Value {
    let (batches, batch) = if quick { (11, 200) } else { (51, 2000) };
    let (own, neighbours) = ring_scenario(10);
    let mut solver = OrcaSolver::with_capacity(16);
    let (orca_median, orca_min) = time_us(batches, batch, || {
        black_box(solver.velocity(black_box(&own), black_box(&neighbours), [2.0, 1.0, 0.0], 5.0, 0.02));
    });
    let (mut controller, state, desired, observations) = match controller_scenario() {
        Ok(scenario) => scenario,
        Err(error) => return serde_json::json!({ "error": error.to_string() }),
    };
    let mut now = state.stamp_ns;
    let (step_median, step_min) = time_us(batches, batch, || {
        now += 1;
        let s = VehicleState { stamp_ns: now, ..state };
        black_box(controller.step(now, Some(&s), Some(&desired), black_box(&observations)));
    });
    serde_json::json!({
        "orca_10_neighbours.median_us": orca_median,
        "orca_10_neighbours.min_us": orca_min,
        "orca_10_neighbours.goal_us": 20.0,
        "controller_step_9_neighbours.median_us": step_median,
        "controller_step_9_neighbours.min_us": step_min,
        "controller_step_9_neighbours.goal_us": 50.0,
        "repetitions": batches * batch,
        "quick": quick,
    })
}

#[cfg(test)]
mod tests {
    /// `cargo test -p controller --lib print_bench_json -- --ignored --nocapture` (test profile,
    /// opt-level 2) prints the full measurement.
    #[test]
    #[ignore]
    fn print_bench_json() {
        eprintln!("{}", super::bench_json(false));
    }

    #[test]
    fn ring_scenario_is_constrained() {
        // The timed ORCA case must exercise the LP, not return the preferred velocity untouched.
        let (own, neighbours) = super::ring_scenario(10);
        let v = crate::orca::orca_velocity(&own, &neighbours, [2.0, 1.0, 0.0], 5.0, 0.02);
        assert!((v[0] - 2.0).abs() + (v[1] - 1.0).abs() + v[2].abs() > 0.1, "{v:?}");
    }

    #[test]
    fn bench_json_quick_has_keys() {
        let v = super::bench_json(true);
        assert!(v["orca_10_neighbours.median_us"].as_f64().unwrap() > 0.0);
        assert!(v["controller_step_9_neighbours.median_us"].as_f64().unwrap() > 0.0);
    }
}
