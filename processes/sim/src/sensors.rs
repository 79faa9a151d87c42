//! Simulated gas sensors: a slow hysteretic MOX sensor (eq 10/11 via `gas_model::SensorLag`)
//! sampled at 2 Hz and an MPS giving one reading every 2 s, both with additive white noise and an
//! optional calibration so that the raw value is in the sensor's native unit.
//!
//! Each sample: the plume's ideal reading `u_k` at the true position over the sample window
//! (the sensor's sample period Δ) → the unity-gain lag
//! `z_k = e^{−Δ/ε} z_{k−1} + (1 − e^{−Δ/ε}) u_k` (ε_rise if `u_k > z_{k−1}`, else ε_rec) →
//! `+ N(0, noise_std²)` → native `raw = reading / calibration_gain + calibration_offset`, which
//! `sensor_ingest`'s `Calibration { gain, offset, exponent = 1 }` inverts.
//!
//! **The chain to the estimator (rate plume).** `u_k` is the encounter count in the window,
//! `Poisson(rate · Δ)` with Δ = 1/f_s (MOX 0.5 s, MPS 2 s). sensor_ingest computes
//! `gain · (raw − offset)` = `z_k` (+ noise) — with the default calibration (gain 1, offset 0 here
//! and there) the raw value *is* the lagged count — then undoes the eq 10 lag with the same ε, so
//! its output `value` ≈ `u_k`: the count per sample window that eq 12 evaluates as
//! `Poisson(⌈z⌉; ẑ / f_s)`. If a scenario sets another `calibration_gain` / `calibration_offset`,
//! sensor ingest's `Calibration` must be given the same gain and offset.

use gas_model::SensorLag;
use ipc_types::SensorKind;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::plume::Plume;

/// Settings of one simulated sensor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Whether the sensor is fitted.
    pub enabled: bool,
    /// Id the sensor reports (sensor_ingest's defaults: MOX 1, MPS 2).
    pub sensor_id: u8,
    /// Time between samples (s): MOX 0.5 s (2 Hz, the paper), MPS 2 s (the paper).
    pub sample_period_s: f64,
    /// Rise / recovery time constants of eq 10 (s). The same values as `sensor_ingest`'s
    /// defaults (MOX 10 s / 30 s, MPS 0.87 s both) so that its eq 10 inverse undoes exactly this
    /// lag; the paper gives no values (MOX constants "can reach up to 60 s").
    pub lag: SensorLag,
    /// Standard deviation of the additive white reading noise (reading unit: encounters per
    /// sample window for the rate plume, ppm for the filament plume). MOX 0.05, MPS 0.02: an
    /// electronics floor well below the Poisson shot noise of one encounter, so the plume
    /// statistics dominate.
    pub noise_std: f64,
    /// Reading units per native unit; `raw = reading / gain + offset`. 1 = identity, matching
    /// `sensor_ingest`'s default calibration.
    pub calibration_gain: f64,
    /// Native reading in clean air; see `calibration_gain`. 0 = identity.
    pub calibration_offset: f64,
    /// How long before the mission epoch the sensor was powered up (s): its clock reads this at
    /// t = 0. 600 s: past `sensor_ingest`'s 300 s MOX warm-up, as if warmed on the ground.
    pub powered_before_epoch_s: f64,
}

impl SensorConfig {
    /// MOX defaults.
    pub fn mox() -> Self {
        Self {
            enabled: true,
            sensor_id: 1,
            sample_period_s: 0.5,
            lag: SensorLag { rise_time_constant_s: 10.0, recovery_time_constant_s: 30.0 },
            noise_std: 0.05,
            calibration_gain: 1.0,
            calibration_offset: 0.0,
            powered_before_epoch_s: 600.0,
        }
    }

    /// MPS defaults.
    pub fn mps() -> Self {
        Self {
            enabled: true,
            sensor_id: 2,
            sample_period_s: 2.0,
            lag: SensorLag { rise_time_constant_s: 0.87, recovery_time_constant_s: 0.87 },
            noise_std: 0.02,
            calibration_gain: 1.0,
            calibration_offset: 0.0,
            powered_before_epoch_s: 600.0,
        }
    }
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self::mox()
    }
}

/// The sensors on each robot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorsConfig {
    /// The MOX sensor.
    pub mox: SensorConfig,
    /// The MPS sensor.
    pub mps: SensorConfig,
}

impl Default for SensorsConfig {
    fn default() -> Self {
        Self { mox: SensorConfig::mox(), mps: SensorConfig::mps() }
    }
}

/// One raw sensor sample, as a serial sensor would report it, plus the simulator's ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RawSample {
    /// Agent (robot index) carrying the sensor.
    pub agent: usize,
    /// Which sensor (code: MOX 1, MPS 2).
    pub sensor_kind_code: u32,
    /// Sensor id it reports.
    pub sensor_id: u8,
    /// Mission time of the sample (ns since epoch).
    pub stamp_ns: u64,
    /// The sensor's own clock (ns since it powered up).
    pub sensor_clock_ns: u64,
    /// Native reading (before calibration).
    pub raw_value: f64,
    /// Status word (0 = ok).
    pub status: u32,
    /// Ground truth: the lag-free, noise-free plume reading `u_k` at the true position.
    pub true_input: f64,
    /// Ground truth: the lagged reading before noise (reading unit).
    pub true_lagged: f64,
    /// Ground truth: true position of the sensor (ENU, m).
    pub true_position_m: [f64; 3],
}

impl RawSample {
    /// The sensor kind.
    pub fn sensor_kind(&self) -> Option<SensorKind> {
        SensorKind::from_code(self.sensor_kind_code)
    }
}

/// One simulated sensor.
#[derive(Debug, Clone)]
pub struct GasSensor {
    kind: SensorKind,
    config: SensorConfig,
    agent: usize,
    next_sample_ns: u64,
    lagged: f64,
    rng: ChaCha8Rng,
}

fn period_ns(s: f64) -> u64 {
    if s.is_finite() && s > 0.0 {
        ((s * 1e9).round() as u64).max(1)
    } else {
        u64::MAX
    }
}

impl GasSensor {
    /// A sensor of `kind` on `agent`, its first sample one period after the epoch.
    pub fn new(kind: SensorKind, config: SensorConfig, agent: usize, rng: ChaCha8Rng) -> Self {
        let first = if config.enabled { period_ns(config.sample_period_s) } else { u64::MAX };
        Self { kind, config, agent, next_sample_ns: first, lagged: 0.0, rng }
    }

    /// Time of the next sample (ns; `u64::MAX` if disabled).
    pub fn next_sample_ns(&self) -> u64 {
        self.next_sample_ns
    }

    /// The sensor's kind.
    pub fn kind(&self) -> SensorKind {
        self.kind
    }

    /// Take the sample due at `next_sample_ns()` with the sensor at `position_m`.
    pub fn sample(&mut self, plume: &dyn Plume, position_m: [f64; 3]) -> RawSample {
        let now_ns = self.next_sample_ns;
        let c = self.config;
        let reading = plume.sample(position_m, now_ns, c.sample_period_s, &mut self.rng);
        let u = reading.value;
        self.lagged = c.lag.step(self.lagged, u, c.sample_period_s);
        let xi: f64 = self.rng.sample(StandardNormal);
        let noisy = self.lagged + c.noise_std.max(0.0) * xi;
        let gain = if c.calibration_gain.is_finite() && c.calibration_gain != 0.0 { c.calibration_gain } else { 1.0 };
        let raw = noisy / gain + c.calibration_offset;
        self.next_sample_ns = now_ns.saturating_add(period_ns(c.sample_period_s));
        let powered_ns = (c.powered_before_epoch_s.max(0.0) * 1e9) as u64;
        RawSample {
            agent: self.agent,
            sensor_kind_code: self.kind.code(),
            sensor_id: c.sensor_id,
            stamp_ns: now_ns,
            sensor_clock_ns: now_ns.saturating_add(powered_ns),
            raw_value: raw,
            status: 0,
            true_input: u,
            true_lagged: self.lagged,
            true_position_m: position_m,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plume::PlumeReading;
    use rand::SeedableRng;

    /// A uniform plume: the same reading everywhere.
    struct Uniform(f64);
    impl Plume for Uniform {
        fn advance(&mut self, _now_ns: u64) {}
        fn sample(&self, _p: [f64; 3], _t: u64, _window_s: f64, _rng: &mut ChaCha8Rng) -> PlumeReading {
            PlumeReading { value: self.0, encounter_count: None, expected_value: self.0 }
        }
        fn expected(&self, _p: [f64; 3]) -> f64 {
            self.0
        }
    }

    #[test]
    fn mox_step_response_follows_rise_then_recovery() {
        let config = SensorConfig { noise_std: 0.0, ..SensorConfig::mox() };
        let mut s = GasSensor::new(SensorKind::Mox, config, 0, ChaCha8Rng::seed_from_u64(1));
        // 10 s of a unit step = one rise constant: 1 − 1/e.
        let mut last = None;
        for _ in 0..20 {
            last = Some(s.sample(&Uniform(1.0), [0.0; 3]));
        }
        let last = last.unwrap_or_else(|| unreachable!());
        assert!((last.raw_value - (1.0 - (-1.0f64).exp())).abs() < 1e-12);
        assert_eq!(last.stamp_ns, 10_000_000_000);
        assert_eq!(last.sensor_clock_ns, 610_000_000_000);
        // then 30 s of clean air = one recovery constant.
        let top = last.raw_value;
        let mut after = last;
        for _ in 0..60 {
            after = s.sample(&Uniform(0.0), [0.0; 3]);
        }
        assert!((after.raw_value - top * (-1.0f64).exp()).abs() < 1e-12);
    }

    /// Inverts the unity-gain eq 10 lag exactly (what sensor ingest's compensator approximates):
    /// `u_k = (z_k − a z_{k−1}) / (1 − a)`, with ε_rise when the reading rose (a convex
    /// combination rises only if the input is above the previous reading).
    fn invert_lag(lag: &gas_model::SensorLag, previous: f64, current: f64, dt_s: f64) -> f64 {
        let eps = if current > previous { lag.rise_time_constant_s } else { lag.recovery_time_constant_s };
        let a = (-dt_s / eps).exp();
        (current - a * previous) / (1.0 - a)
    }

    #[test]
    fn rate_plume_reading_is_the_eq12_count_per_sample_window() {
        use crate::plume::{RatePlume, RatePlumeConfig};
        use gas_model::PlumeModel;
        // The paper's case (a) source; a point 4 m downwind on the axis.
        let alpha = [25.0, 25.0, 2.5, 500.0, 2.0, 1.5 * std::f64::consts::PI, 0.35, 0.75];
        let plume = RatePlume::new(alpha, RatePlumeConfig::default());
        let p = [25.0, 21.0, 2.5];
        // The estimator's Poisson mean of eq 12: ẑ / f_s, from gas_model directly.
        let rate = PlumeModel::default().encounter_rate(p, &alpha);
        assert!(rate > 5.0, "{rate}");
        for (kind, config, f_s) in [(SensorKind::Mox, SensorConfig::mox(), 2.0), (SensorKind::Mps, SensorConfig::mps(), 0.5)] {
            let config = SensorConfig { noise_std: 0.0, ..config };
            let mut sensor = GasSensor::new(kind, config, 0, ChaCha8Rng::seed_from_u64(21));
            let n = 20_000;
            let (mut previous, mut sum) = (0.0, 0.0);
            for _ in 0..n {
                let s = sensor.sample(&plume, p);
                // identity calibration: the raw value is the lagged reading itself
                assert_eq!(s.raw_value, s.true_lagged);
                let recovered = invert_lag(&config.lag, previous, s.raw_value, config.sample_period_s);
                previous = s.raw_value;
                // the reading behind the lag is a whole number of encounters …
                assert!((recovered - s.true_input).abs() < 1e-6 * (1.0 + s.true_input), "{recovered} vs {}", s.true_input);
                assert_eq!(s.true_input.fract(), 0.0);
                sum += s.true_input;
            }
            // … whose mean is eq 12's ẑ / f_s (4 standard errors of a Poisson mean).
            let mean = sum / n as f64;
            let expected = rate / f_s;
            let se = (expected / n as f64).sqrt();
            assert!((mean - expected).abs() < 4.0 * se, "{kind:?}: mean count {mean} vs ẑ/f_s {expected}");
        }
    }

    #[test]
    fn calibration_and_noise() {
        let config = SensorConfig { calibration_gain: 2.0, calibration_offset: 0.5, ..SensorConfig::mps() };
        let mut s = GasSensor::new(SensorKind::Mps, config, 3, ChaCha8Rng::seed_from_u64(2));
        let samples: Vec<RawSample> = (0..4000).map(|_| s.sample(&Uniform(4.0), [0.0; 3])).collect();
        // After settling the reading is 4 ± noise; raw = reading / 2 + 0.5 = 2.5 on average.
        let tail = &samples[10..];
        let mean = tail.iter().map(|r| r.raw_value).sum::<f64>() / tail.len() as f64;
        let var = tail.iter().map(|r| (r.raw_value - mean).powi(2)).sum::<f64>() / (tail.len() - 1) as f64;
        assert!((mean - 2.5).abs() < 4.0 * 0.01 / (tail.len() as f64).sqrt(), "{mean}");
        // noise 0.02 in reading units → 0.01 in native units
        assert!((var.sqrt() - 0.01).abs() < 0.001, "{}", var.sqrt());
        assert_eq!(samples[0].agent, 3);
        assert_eq!(samples[1].stamp_ns - samples[0].stamp_ns, 2_000_000_000);
    }
}
