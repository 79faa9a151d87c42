//! Synthetic observation streams (the paper's ground truth seen by a fixed ring of sensors), for
//! tests, benchmarks and the tool's examples. Counts are Poisson-sampled from `gas_model`'s eq 8.

use gas_model::{PlumeModel, SensorLag, SOURCE_TERM_COUNT};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson};

use crate::observation::{Observation, SensorKind};

/// The paper's ground truth α = [25, 25, 2.5, 500, 2, 270°, 0.35, 0.75] (Table 2(a)).
pub const PAPER_TRUTH: [f64; SOURCE_TERM_COUNT] = [25.0, 25.0, 2.5, 500.0, 2.0, 1.5 * std::f64::consts::PI, 0.35, 0.75];

/// A fixed ring of `count` sensors of radius `radius_m` around (x, y) at height `height_m`.
pub fn ring(center: [f64; 2], radius_m: f64, height_m: f64, count: usize) -> Vec<[f64; 3]> {
    (0..count)
        .map(|i| {
            let a = std::f64::consts::TAU * i as f64 / count as f64;
            [center[0] + radius_m * a.cos(), center[1] + radius_m * a.sin(), height_m]
        })
        .collect()
}

/// Poisson-sampled observations: each of `sensors` is one (agent, sensor kind) source: sensor i is
/// agent i mod 10, MOX for i < 10 and MPS for 10 ≤ i < 20 (at most 20 sensors; more would share a
/// source), all sampled at `rate_hz`, seq = the step
/// takes `steps` samples of the true plume. The raw value is the count passed through the sensor
/// lag (eq 11, unity gain) when `lag` is given, the compensated value is the count itself (a
/// perfect compensation). Returned per step.
pub fn ring_observations(
    truth: &[f64; SOURCE_TERM_COUNT],
    plume: &PlumeModel,
    sensors: &[[f64; 3]],
    steps: usize,
    rate_hz: f64,
    lag: Option<SensorLag>,
    seed: u64,
) -> Vec<Vec<Observation>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let period_ns = (1e9 / rate_hz) as u64;
    let mut raw = vec![0.0; sensors.len()];
    let mut out = Vec::with_capacity(steps);
    for step in 0..steps {
        let mut batch = Vec::with_capacity(sensors.len());
        for (i, p) in sensors.iter().enumerate() {
            let mean = plume.encounter_rate(*p, truth) / rate_hz;
            let count = if mean > 0.0 { Poisson::new(mean).map(|d| d.sample(&mut rng)).unwrap_or(0.0) } else { 0.0 };
            raw[i] = match lag {
                Some(l) if step > 0 => l.step(raw[i], count, 1.0 / rate_hz),
                _ => count,
            };
            batch.push(Observation {
                agent_id: (i % crate::MAX_AGENTS) as u32,
                sensor: if i < crate::MAX_AGENTS { SensorKind::Mox } else { SensorKind::Mps },
                seq: step as u64,
                stamp_ns: (step as u64 + 1) * period_ns,
                position_m: *p,
                compensated_value: count,
                raw_value: raw[i],
                sample_rate_hz: rate_hz,
            });
        }
        out.push(batch);
    }
    out
}
