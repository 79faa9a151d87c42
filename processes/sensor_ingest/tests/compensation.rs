//! The compensator against a simulated sensor with known rise/recovery constants.
//!
//! The sensor is `gas_model::SensorLag` stepped at 1 ms (a close approximation of the
//! continuous eq 10) and sampled at 2 Hz, the MOX default. References are the true input
//! and the analytic raw response `1 − e^{−t/ε}`; the compensator was not used to make them.

use gas_model::SensorLag;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use sensor_ingest::compensation::HysteresisCompensator;
use sensor_ingest::SensorConfig;

const FINE_S: f64 = 1e-3;

/// (t, true input, raw reading) at `rate_hz` for `duration_s`, input `u(t)`.
fn simulate(lag: SensorLag, rate_hz: f64, duration_s: f64, u: impl Fn(f64) -> f64) -> Vec<(f64, f64, f64)> {
    let per_sample = (1.0 / rate_hz / FINE_S).round() as usize;
    let steps = (duration_s / FINE_S) as usize;
    let mut z = u(0.0);
    let mut out = Vec::new();
    for k in 1..=steps {
        let t = k as f64 * FINE_S;
        z = lag.step(z, u(t), FINE_S);
        if k % per_sample == 0 {
            out.push((t, u(t), z));
        }
    }
    out
}

fn run(config: &SensorConfig, samples: &[(f64, f64, f64)], noise: &[f64]) -> Vec<f64> {
    let mut c = HysteresisCompensator::new(config.lag, config.filter_time_constant_s, config.max_gap_s);
    samples
        .iter()
        .zip(noise.iter().chain(std::iter::repeat(&0.0)))
        .map(|(&(t, _, z), n)| c.update((t * 1e9).round() as u64, z + n).unwrap().value)
        .collect()
}

/// First time after `from_s` from which |value − truth| ≤ 10 % of the step height holds for
/// every later sample until `until_s`.
fn settle_time(samples: &[(f64, f64, f64)], values: &[f64], from_s: f64, until_s: f64, truth: f64, height: f64) -> Option<f64> {
    let mut settled = None;
    for (&(t, _, _), &v) in samples.iter().zip(values) {
        if t <= from_s || t > until_s {
            continue;
        }
        if (v - truth).abs() <= 0.1 * height {
            settled.get_or_insert(t);
        } else {
            settled = None;
        }
    }
    settled.map(|t| t - from_s)
}

#[test]
fn step_is_recovered_within_10_percent_in_7_s_while_raw_lags() {
    let config = SensorConfig::mox(); // ε_rise 10 s, ε_rec 30 s, T 1.5 s, 2 Hz
    let step_at = 20.0;
    let samples = simulate(config.lag, config.sample_rate_hz, 120.0, |t| if t > step_at { 1.0 } else { 0.0 });
    let comp = run(&config, &samples, &[]);
    let raw: Vec<f64> = samples.iter().map(|s| s.2).collect();
    let t_comp = settle_time(&samples, &comp, step_at, 120.0, 1.0, 1.0).unwrap();
    let t_raw = settle_time(&samples, &raw, step_at, 120.0, 1.0, 1.0).unwrap();
    // theory: 3.89 T = 5.8 s for the compensated, 2.30 ε_rise = 23 s for the raw reading
    assert!(t_comp <= 7.0, "compensated settles in {t_comp} s");
    assert!((t_raw - 23.0).abs() < 0.6, "raw settles in {t_raw} s");
    // no overshoot beyond 10 %
    assert!(comp.iter().all(|&v| (-0.1..=1.1).contains(&v)));
}

#[test]
fn pulse_rise_and_recovery_use_their_own_constants() {
    let config = SensorConfig::mox();
    let (on, off) = (20.0, 60.0);
    let samples = simulate(config.lag, config.sample_rate_hz, 150.0, |t| if t > on && t <= off { 1.0 } else { 0.0 });
    let comp = run(&config, &samples, &[]);
    let raw: Vec<f64> = samples.iter().map(|s| s.2).collect();
    let t_rise = settle_time(&samples, &comp, on, off, 1.0, 1.0).unwrap();
    let t_fall = settle_time(&samples, &comp, off, 150.0, 0.0, 1.0).unwrap();
    assert!(t_rise <= 7.0, "rise {t_rise} s");
    assert!(t_fall <= 7.0, "recovery {t_fall} s");
    // the raw reading needs ε_rec ln(10 z_off) to fall below 0.1: still far above it 7 s after
    let at = |t: f64| samples.iter().position(|s| s.0 >= t).unwrap();
    let raw_7s_after_off = raw[at(off + 7.0)];
    let z_off = raw[at(off)];
    assert!((raw_7s_after_off - z_off * (-7.0f64 / 30.0).exp()).abs() < 0.01, "analytic recovery");
    assert!(raw_7s_after_off > 0.5);
}

#[test]
fn noise_is_amplified_boundedly() {
    let config = SensorConfig::mox();
    let samples = simulate(config.lag, config.sample_rate_hz, 400.0, |_| 1.0);
    let sigma = 0.01;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let normal = Normal::new(0.0, sigma).unwrap();
    let noise: Vec<f64> = (0..samples.len()).map(|_| normal.sample(&mut rng)).collect();
    let comp = run(&config, &samples, &noise);
    let tail = &comp[100..];
    let mean = tail.iter().sum::<f64>() / tail.len() as f64;
    let std = (tail.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / tail.len() as f64).sqrt();
    let worst = tail.iter().map(|v| (v - 1.0).abs()).fold(0.0, f64::max);
    eprintln!("pure sign switch: mean {mean:.5} std/σ {:.3} worst/σ {:.2}", std / sigma, worst / sigma);
    // a naive one-sample inverse (z_k − a z_{k−1})/(1 − a) amplifies by ~ε/Δ ≈ 40–120
    assert!(std < 4.0 * sigma, "std {std}");
    assert!(worst < 25.0 * sigma);
    // the ε switch on a noisy derivative biases the mean by −(ε_rec − ε_rise) E|d| / 2
    assert!((mean - 1.0).abs() < 3.0 * sigma, "bias {}", mean - 1.0);

    // with a switch deadband of 3× the derivative's noise, the bias goes away
    let mut c = HysteresisCompensator::new(config.lag, config.filter_time_constant_s, config.max_gap_s);
    let d: Vec<f64> =
        samples.iter().zip(&noise).map(|(&(t, _, z), n)| c.update((t * 1e9).round() as u64, z + n).unwrap().derivative_per_s).collect();
    let d_std = (d[100..].iter().map(|v| v * v).sum::<f64>() / (d.len() - 100) as f64).sqrt();
    let band = 3.0 * d_std;
    let mut c = HysteresisCompensator::new(config.lag, config.filter_time_constant_s, config.max_gap_s).with_switch_deadband(band);
    let banded: Vec<f64> =
        samples.iter().zip(&noise).map(|(&(t, _, z), n)| c.update((t * 1e9).round() as u64, z + n).unwrap().value).collect();
    let tail = &banded[100..];
    let mean_b = tail.iter().sum::<f64>() / tail.len() as f64;
    let std_b = (tail.iter().map(|v| (v - mean_b).powi(2)).sum::<f64>() / tail.len() as f64).sqrt();
    eprintln!("deadband {band:.5}/s (3× derivative std): mean {mean_b:.5} std/σ {:.3}", std_b / sigma);
    assert!((mean_b - 1.0).abs() < 0.5 * (mean - 1.0).abs(), "bias with band {}", mean_b - 1.0);
}

#[test]
fn mps_at_half_hertz_is_not_slower_than_raw() {
    let config = SensorConfig::mps();
    let step_at = 11.0;
    let samples = simulate(config.lag, config.sample_rate_hz, 60.0, |t| if t > step_at { 1.0 } else { 0.0 });
    let comp = run(&config, &samples, &[]);
    let raw: Vec<f64> = samples.iter().map(|s| s.2).collect();
    let t_comp = settle_time(&samples, &comp, step_at, 60.0, 1.0, 1.0).unwrap();
    let t_raw = settle_time(&samples, &raw, step_at, 60.0, 1.0, 1.0).unwrap();
    eprintln!("mps: compensated {t_comp} s, raw {t_raw} s");
    assert!(t_comp <= t_raw);
}
