//! Measured figures of this crate: the compensation filter's cost per sample and the line
//! decoder's throughput.

use crate::compensation::HysteresisCompensator;
use crate::protocol::{encode_line, LineDecoder, SensorLine};
use gas_model::SensorLag;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Median ns per compensated sample over `repetitions` runs of `samples` samples.
pub fn compensation_ns_per_sample(samples: usize, repetitions: usize) -> f64 {
    let lag = SensorLag { rise_time_constant_s: 10.0, recovery_time_constant_s: 30.0 };
    let inputs: Vec<f64> = (0..samples).map(|k| ((k as f64) * 0.01).sin() + 1.0).collect();
    let mut runs = Vec::with_capacity(repetitions);
    let mut sink = 0.0;
    for _ in 0..repetitions {
        let mut c = HysteresisCompensator::new(lag, 1.5, 2.0);
        let start = Instant::now();
        for (k, &z) in inputs.iter().enumerate() {
            if let Ok(o) = c.update((k as u64 + 1) * 500_000_000, std::hint::black_box(z)) {
                sink += o.value;
            }
        }
        runs.push(start.elapsed().as_nanos() as f64 / samples.max(1) as f64);
    }
    std::hint::black_box(sink);
    median(runs)
}

/// Median ns per decoded line (streaming decoder, 30-byte lines).
pub fn line_decode_ns_per_line(lines: usize, repetitions: usize) -> f64 {
    let mut text = Vec::new();
    for k in 0..lines {
        let l = SensorLine { sensor_id: 1, sensor_clock_ms: 300_000 + k as u64 * 500, raw_value: 0.25 + k as f64 * 1e-3, status: 0 };
        text.extend_from_slice(encode_line(&l).as_bytes());
    }
    let mut runs = Vec::with_capacity(repetitions);
    let mut out = Vec::with_capacity(lines);
    for _ in 0..repetitions {
        let mut d = LineDecoder::new();
        out.clear();
        let start = Instant::now();
        d.push(std::hint::black_box(&text), &mut out);
        runs.push(start.elapsed().as_nanos() as f64 / lines.max(1) as f64);
    }
    std::hint::black_box(&out);
    median(runs)
}

/// The crate's figures as JSON (`quick`: fewer repetitions).
pub fn bench_json(quick: bool) -> serde_json::Value {
    let reps = if quick { 5 } else { 31 };
    serde_json::json!({
        "compensation.median_ns_per_sample": compensation_ns_per_sample(100_000, reps),
        "line_decode.median_ns_per_line": line_decode_ns_per_line(20_000, reps),
        "conditions": "one thread, std::time::Instant, median over repetitions",
    })
}
