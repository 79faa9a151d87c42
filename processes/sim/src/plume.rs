//! Gas plumes of the paper's Fig 3: the rate model of eq 8–9 with i.i.d. Poisson encounters, and a
//! filament plume in the manner of GADEN (Monroy et al. 2017) / Farrell et al. 2002.
//!
//! Both implement [`Plume`]: `advance(now_ns)` moves the plume's own time forward (a no-op for the
//! stationary rate plume), `sample(position, now_ns, window_s, rng)` returns what an ideal,
//! lag-free sensor at `position` would read over one sample window (sensor lag and noise are added
//! by [`crate::sensors`]).
//!
//! **Reading units.** The rate plume's reading is the *encounter count* in the sample window,
//! `z ~ Poisson(rate · window)`, with the window = the sensor's sample period 1/f_s (MOX 0.5 s,
//! MPS 2 s). That is the quantity eq 12 evaluates, `Poisson(⌈z⌉; ẑ / f_s)`, so a sensor chain
//! with identity calibration (and the eq 10 lag undone by sensor ingest) delivers to the
//! estimator exactly the count it expects. The filament plume's reading is a concentration (ppm).

use gas_model::{term, PlumeModel, SOURCE_TERM_COUNT};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson, StandardNormal};
use serde::{Deserialize, Serialize};

/// Nanoseconds per second.
const NS_PER_S: f64 = 1e9;

/// One ideal reading of a plume at a point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlumeReading {
    /// The reading: for the rate plume the sampled number of encounters in the sample window (a
    /// count, stored as f64), for the filament plume the concentration (ppm).
    pub value: f64,
    /// The rate plume's sampled number of encounters in the window (`None` for the filament plume).
    pub encounter_count: Option<u64>,
    /// The expected value of `value` at this point and time (ground truth for tests and maps):
    /// eq 8's rate × window (the Poisson mean ẑ / f_s), or the filament plume's instantaneous
    /// concentration (equal to `value`).
    pub expected_value: f64,
}

/// A gas plume the sensors can sample.
pub trait Plume {
    /// Move the plume's own time forward to `now_ns` (ns since mission epoch). Earlier times are
    /// ignored: the plume never runs backwards.
    fn advance(&mut self, now_ns: u64);
    /// What an ideal sensor at `position` (ENU, m) reads over the sample window of `window_s`
    /// seconds ending at `now_ns` (the sensor's sample period); randomness from `rng`.
    fn sample(&self, position: [f64; 3], now_ns: u64, window_s: f64, rng: &mut ChaCha8Rng) -> PlumeReading;
    /// The expected signal at `position` without sampling noise (maps, tests): eq 8's encounter
    /// rate (1/s) for the rate plume, the concentration (ppm) for the filament plume.
    fn expected(&self, position: [f64; 3]) -> f64;
}

/// Settings of the rate plume.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RatePlumeConfig {
    /// Spherical sensor radius a of eq 8 (m). 1 m, `gas_model`'s default, so the world and the
    /// estimator evaluate the same eq 8. (The counting window of a sample is not set here: it is
    /// each sensor's own sample period, see the module docs.)
    pub sensor_radius_m: f64,
}

impl Default for RatePlumeConfig {
    fn default() -> Self {
        Self { sensor_radius_m: PlumeModel::default().sensor_radius_m }
    }
}

/// The rate plume: eq 8–9 (via `gas_model::PlumeModel`) with i.i.d. Poisson-sampled encounters.
#[derive(Debug, Clone)]
pub struct RatePlume {
    model: PlumeModel,
    alpha: [f64; SOURCE_TERM_COUNT],
    config: RatePlumeConfig,
}

impl RatePlume {
    /// The rate plume of source terms `alpha` (α = [x, y, z, Q, v, θ, D, τ]).
    pub fn new(alpha: [f64; SOURCE_TERM_COUNT], config: RatePlumeConfig) -> Self {
        Self { model: PlumeModel { sensor_radius_m: config.sensor_radius_m }, alpha, config }
    }

    /// The true source terms.
    pub fn alpha(&self) -> &[f64; SOURCE_TERM_COUNT] {
        &self.alpha
    }

    /// The settings.
    pub fn config(&self) -> &RatePlumeConfig {
        &self.config
    }
}

/// A Poisson draw that tolerates a zero, negative or non-finite mean (→ 0 encounters).
pub fn sample_poisson(mean: f64, rng: &mut ChaCha8Rng) -> u64 {
    if !(mean > 0.0) || !mean.is_finite() {
        return 0;
    }
    match Poisson::new(mean) {
        Ok(p) => {
            let k: f64 = p.sample(rng);
            if k.is_finite() && k >= 0.0 {
                k as u64
            } else {
                0
            }
        }
        Err(_) => 0,
    }
}

impl Plume for RatePlume {
    fn advance(&mut self, _now_ns: u64) {}

    fn sample(&self, position: [f64; 3], _now_ns: u64, window_s: f64, rng: &mut ChaCha8Rng) -> PlumeReading {
        let rate = self.model.encounter_rate(position, &self.alpha);
        let mean = rate * if window_s.is_finite() { window_s.max(0.0) } else { 0.0 };
        let count = sample_poisson(mean, rng);
        PlumeReading { value: count as f64, encounter_count: Some(count), expected_value: mean }
    }

    fn expected(&self, position: [f64; 3]) -> f64 {
        self.model.encounter_rate(position, &self.alpha)
    }
}

/// A spatially uniform wind whose direction and speed wander as Ornstein–Uhlenbeck processes
/// around the bulk values (the paper's flights saw fluctuating wind).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindConfig {
    /// Stationary standard deviation of the direction about the bulk θ (rad). 0.17 rad (10°): the
    /// plume meanders visibly but its mean still points along θ, like a steady outdoor breeze.
    pub direction_std_rad: f64,
    /// Correlation time of the direction (s). 30 s: slow compared with the 12 s a filament takes
    /// to cross 25 m at 2 m/s, so the plume bends rather than smears.
    pub direction_time_constant_s: f64,
    /// Stationary standard deviation of the speed about the bulk v (m/s). 0.3 m/s (15 % of 2 m/s).
    pub speed_std_m_s: f64,
    /// Correlation time of the speed (s). 20 s, gusts of tens of seconds.
    pub speed_time_constant_s: f64,
}

impl Default for WindConfig {
    fn default() -> Self {
        Self { direction_std_rad: 10f64.to_radians(), direction_time_constant_s: 30.0, speed_std_m_s: 0.3, speed_time_constant_s: 20.0 }
    }
}

/// The wandering wind, advanced in fixed steps.
#[derive(Debug, Clone)]
pub struct Wind {
    config: WindConfig,
    mean_speed_m_s: f64,
    mean_direction_rad: f64,
    speed_offset_m_s: f64,
    direction_offset_rad: f64,
}

impl Wind {
    /// A wind with bulk speed and direction (θ toward, CCW from east), starting at its mean.
    pub fn new(config: WindConfig, mean_speed_m_s: f64, mean_direction_rad: f64) -> Self {
        Self { config, mean_speed_m_s, mean_direction_rad, speed_offset_m_s: 0.0, direction_offset_rad: 0.0 }
    }

    /// Exact OU update over `dt_s`: `x ← x e^{−Δ/τ} + σ √(1 − e^{−2Δ/τ}) ξ`.
    pub fn step(&mut self, dt_s: f64, rng: &mut ChaCha8Rng) {
        fn ou(x: f64, std: f64, tau: f64, dt: f64, rng: &mut ChaCha8Rng) -> f64 {
            if !(tau > 0.0) || !(std > 0.0) {
                return 0.0;
            }
            let a = (-dt / tau).exp();
            let xi: f64 = rng.sample(StandardNormal);
            x * a + std * (1.0 - a * a).sqrt() * xi
        }
        let c = self.config;
        self.direction_offset_rad = ou(self.direction_offset_rad, c.direction_std_rad, c.direction_time_constant_s, dt_s, rng);
        self.speed_offset_m_s = ou(self.speed_offset_m_s, c.speed_std_m_s, c.speed_time_constant_s, dt_s, rng);
    }

    /// Current speed (m/s), never negative.
    pub fn speed_m_s(&self) -> f64 {
        (self.mean_speed_m_s + self.speed_offset_m_s).max(0.0)
    }

    /// Current direction (rad, toward, CCW from east).
    pub fn direction_rad(&self) -> f64 {
        self.mean_direction_rad + self.direction_offset_rad
    }

    /// Current wind vector (ENU, m/s), horizontal.
    pub fn velocity_m_s(&self) -> [f64; 3] {
        let (s, c) = self.direction_rad().sin_cos();
        let v = self.speed_m_s();
        [v * c, v * s, 0.0]
    }
}

/// Settings of the filament plume (Table 1 of the paper unless noted).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilamentPlumeConfig {
    /// Plume update step ΔT_g (s). Table 1: 0.5 s.
    pub update_step_s: f64,
    /// Filaments released per second F_s (1/s). Table 1: 20.
    pub filaments_per_s: f64,
    /// Concentration at a new filament's centre F_c (ppm). Table 1: 75 ppm.
    pub center_concentration_ppm: f64,
    /// Initial filament width F_σ (m, the σ of its 3-D Gaussian). Table 1: 5 cm.
    pub initial_sigma_m: f64,
    /// Growth γ_g of σ²: `σ²(t) = F_σ² + γ t` (m²/s). Table 1 gives "1 cm/s²"; we read it as GADEN's
    /// `filament_growth_gamma` in cm²/s, i.e. 1e-4 m²/s.
    pub growth_m2_s: f64,
    /// Standard deviation of each filament's random displacement per update step, each axis
    /// F_R (m). Table 1: 0.25 m (with ΔT_g = 0.5 s an eddy diffusivity of 0.0625 m²/s).
    pub noise_std_m: f64,
    /// Air temperature T_p (K). Table 1: 298 K. With the pressure it sets the molar density of
    /// air used to turn a filament's moles into ppm (it cancels while both are constant).
    pub temperature_k: f64,
    /// Air pressure P (Pa). Table 1: 1 atm = 101 325 Pa.
    pub pressure_pa: f64,
    /// Filaments further than this outside the search area (horizontally) leave the simulation
    /// (open outdoor boundary) (m). 10 m: beyond it no robot can sense them.
    pub boundary_margin_m: f64,
    /// Filaments above this height leave the simulation (m). 20 m, far above the 2–3 m flights.
    pub ceiling_m: f64,
    /// Hard cap on live filaments; the oldest go first when it is reached. 4000: 20/s live for
    /// ~35 s (60 m at 2 m/s with margins) gives ~700, so the cap only bites in a dead calm.
    pub max_filaments: usize,
    /// Filaments further than this many σ from a sample point are skipped (exp(−k²/2) below 4e-6
    /// of the centre value at k = 5).
    pub cutoff_sigmas: f64,
    /// Simulated time the plume runs before the mission epoch so it is developed at t = 0 (s).
    /// 60 s: two crossings of a 50 m area at 2 m/s.
    pub warmup_s: f64,
    /// The wandering wind that advects the filaments.
    pub wind: WindConfig,
}

impl Default for FilamentPlumeConfig {
    fn default() -> Self {
        Self {
            update_step_s: 0.5,
            filaments_per_s: 20.0,
            center_concentration_ppm: 75.0,
            initial_sigma_m: 0.05,
            growth_m2_s: 1e-4,
            noise_std_m: 0.25,
            temperature_k: 298.0,
            pressure_pa: 101_325.0,
            boundary_margin_m: 10.0,
            ceiling_m: 20.0,
            max_filaments: 4000,
            cutoff_sigmas: 5.0,
            warmup_s: 60.0,
            wind: WindConfig::default(),
        }
    }
}

/// Universal gas constant (J/(mol·K)).
const GAS_CONSTANT_J_MOL_K: f64 = 8.314_462_618;

/// One filament: a 3-D Gaussian puff of a fixed amount of gas.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Filament {
    /// Centre (ENU, m).
    pub position_m: [f64; 3],
    /// σ² of its Gaussian (m²).
    pub sigma2_m2: f64,
}

/// The filament plume: filaments released at the source, advected by the wandering wind, spread
/// by a random walk and by growth, dropped when they leave the area (+ margin).
#[derive(Debug, Clone)]
pub struct FilamentPlume {
    config: FilamentPlumeConfig,
    source_m: [f64; 3],
    area_min_m: [f64; 2],
    area_max_m: [f64; 2],
    wind: Wind,
    filaments: std::collections::VecDeque<Filament>,
    rng: ChaCha8Rng,
    /// Plume time, ns since the epoch, as a signed value because warm-up starts before 0.
    time_ns: i64,
    release_debt: f64,
    /// Moles of gas in one filament (mol).
    moles_per_filament: f64,
    /// Molar density of air (mol/m³).
    air_molar_density: f64,
    dropped_outside: u64,
    dropped_cap: u64,
}

impl FilamentPlume {
    /// A filament plume from `source_m` (ENU, m) in a bulk wind of `mean_speed_m_s` toward
    /// `mean_direction_rad`, in the search area `[area_min_m, area_max_m]` (x, y; m), seeded.
    /// It runs `config.warmup_s` of simulated time before returning.
    pub fn new(
        config: FilamentPlumeConfig,
        source_m: [f64; 3],
        mean_speed_m_s: f64,
        mean_direction_rad: f64,
        area_min_m: [f64; 2],
        area_max_m: [f64; 2],
        rng: ChaCha8Rng,
    ) -> Self {
        let air_molar_density = config.pressure_pa / (GAS_CONSTANT_J_MOL_K * config.temperature_k.max(1.0));
        let s0 = config.initial_sigma_m.max(1e-4);
        // Centre of a 3-D Gaussian of N moles: N / ((2π)^{3/2} σ³) mol/m³.
        let moles_per_filament =
            config.center_concentration_ppm * 1e-6 * air_molar_density * (2.0 * std::f64::consts::PI).powf(1.5) * s0 * s0 * s0;
        let warmup_ns = (config.warmup_s.max(0.0) * NS_PER_S) as i64;
        let mut plume = Self {
            config,
            source_m,
            area_min_m,
            area_max_m,
            wind: Wind::new(config.wind, mean_speed_m_s, mean_direction_rad),
            filaments: std::collections::VecDeque::new(),
            rng,
            time_ns: -warmup_ns,
            release_debt: 0.0,
            moles_per_filament,
            air_molar_density,
            dropped_outside: 0,
            dropped_cap: 0,
        };
        plume.advance_signed(0);
        plume
    }

    /// The live filaments (oldest first).
    pub fn filaments(&self) -> impl Iterator<Item = &Filament> {
        self.filaments.iter()
    }

    /// Number of live filaments.
    pub fn filament_count(&self) -> usize {
        self.filaments.len()
    }

    /// Filaments dropped at the open boundary, and because of the cap.
    pub fn dropped(&self) -> (u64, u64) {
        (self.dropped_outside, self.dropped_cap)
    }

    /// The current wind.
    pub fn wind(&self) -> &Wind {
        &self.wind
    }

    fn step_ns(&self) -> i64 {
        ((self.config.update_step_s.max(1e-3)) * NS_PER_S) as i64
    }

    fn advance_signed(&mut self, now_ns: i64) {
        let step_ns = self.step_ns();
        let dt = step_ns as f64 / NS_PER_S;
        while self.time_ns + step_ns <= now_ns {
            self.update(dt);
            self.time_ns += step_ns;
        }
    }

    fn update(&mut self, dt: f64) {
        let c = self.config;
        let wind = self.wind.velocity_m_s();
        let noise = c.noise_std_m.max(0.0);
        let min = self.area_min_m;
        let max = self.area_max_m;
        let margin = c.boundary_margin_m;
        let before = self.filaments.len();
        let rng = &mut self.rng;
        self.filaments.retain_mut(|f| {
            for (i, w) in wind.iter().enumerate() {
                let xi: f64 = rng.sample(StandardNormal);
                f.position_m[i] += w * dt + noise * xi;
            }
            // The ground reflects gas.
            if f.position_m[2] < 0.0 {
                f.position_m[2] = -f.position_m[2];
            }
            f.sigma2_m2 += c.growth_m2_s * dt;
            let p = f.position_m;
            p[0] >= min[0] - margin
                && p[0] <= max[0] + margin
                && p[1] >= min[1] - margin
                && p[1] <= max[1] + margin
                && p[2] <= c.ceiling_m
                && p.iter().all(|v| v.is_finite())
        });
        self.dropped_outside += (before - self.filaments.len()) as u64;
        // Release: spread the step's filaments over it so they do not sit on top of each other.
        self.release_debt += c.filaments_per_s.max(0.0) * dt;
        let n = self.release_debt.floor() as usize;
        self.release_debt -= n as f64;
        let s0 = c.initial_sigma_m.max(1e-4);
        for j in 0..n {
            let age = dt * (j as f64 + 0.5) / n as f64;
            let mut p = self.source_m;
            for (i, w) in wind.iter().enumerate() {
                p[i] += w * age;
            }
            self.filaments.push_back(Filament { position_m: p, sigma2_m2: s0 * s0 + c.growth_m2_s * age });
        }
        while self.filaments.len() > c.max_filaments {
            self.filaments.pop_front();
            self.dropped_cap += 1;
        }
        self.wind.step(dt, &mut self.rng);
    }

    /// Instantaneous concentration (ppm) at `position` (ENU, m): the sum of the filaments' Gaussians.
    pub fn concentration_ppm(&self, position: [f64; 3]) -> f64 {
        let k2 = self.config.cutoff_sigmas * self.config.cutoff_sigmas;
        let norm = (2.0 * std::f64::consts::PI).powf(1.5);
        let mut moles_per_m3 = 0.0;
        for f in &self.filaments {
            let dx = position[0] - f.position_m[0];
            let dy = position[1] - f.position_m[1];
            let dz = position[2] - f.position_m[2];
            let d2 = dx * dx + dy * dy + dz * dz;
            if d2 > k2 * f.sigma2_m2 {
                continue;
            }
            let sigma3 = f.sigma2_m2 * f.sigma2_m2.sqrt();
            moles_per_m3 += self.moles_per_filament / (norm * sigma3) * (-0.5 * d2 / f.sigma2_m2).exp();
        }
        moles_per_m3 / self.air_molar_density * 1e6
    }
}

impl Plume for FilamentPlume {
    fn advance(&mut self, now_ns: u64) {
        self.advance_signed(i64::try_from(now_ns).unwrap_or(i64::MAX));
    }

    fn sample(&self, position: [f64; 3], _now_ns: u64, _window_s: f64, _rng: &mut ChaCha8Rng) -> PlumeReading {
        let c = self.concentration_ppm(position);
        PlumeReading { value: c, encounter_count: None, expected_value: c }
    }

    fn expected(&self, position: [f64; 3]) -> f64 {
        self.concentration_ppm(position)
    }
}

/// Either plume, chosen by the scenario.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // one per world, built once: boxing would buy nothing
pub enum AnyPlume {
    /// Eq 8–9 with Poisson encounters.
    Rate(RatePlume),
    /// GADEN-like filaments.
    Filament(FilamentPlume),
}

impl Plume for AnyPlume {
    fn advance(&mut self, now_ns: u64) {
        match self {
            AnyPlume::Rate(p) => p.advance(now_ns),
            AnyPlume::Filament(p) => p.advance(now_ns),
        }
    }

    fn sample(&self, position: [f64; 3], now_ns: u64, window_s: f64, rng: &mut ChaCha8Rng) -> PlumeReading {
        match self {
            AnyPlume::Rate(p) => p.sample(position, now_ns, window_s, rng),
            AnyPlume::Filament(p) => p.sample(position, now_ns, window_s, rng),
        }
    }

    fn expected(&self, position: [f64; 3]) -> f64 {
        match self {
            AnyPlume::Rate(p) => p.expected(position),
            AnyPlume::Filament(p) => p.expected(position),
        }
    }
}

/// Source position of α as an array.
pub fn source_position(alpha: &[f64; SOURCE_TERM_COUNT]) -> [f64; 3] {
    [alpha[term::X], alpha[term::Y], alpha[term::Z]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    const TRUTH: [f64; 8] = [25.0, 25.0, 2.5, 500.0, 2.0, 1.5 * std::f64::consts::PI, 0.35, 0.75];

    #[test]
    fn rate_plume_sampled_mean_matches_eq8_within_poisson_error() {
        let plume = RatePlume::new(TRUTH, RatePlumeConfig::default());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // The MOX (f_s = 2 Hz) and MPS (0.5 Hz) windows; points from strong to weak: 2, 4, 6 m
        // downwind (wind toward −y) and 1 m crosswind.
        for (window, p) in [0.5, 2.0]
            .into_iter()
            .flat_map(|w| [[25.0, 23.0, 2.5], [25.0, 21.0, 2.5], [25.0, 19.0, 2.5], [26.0, 21.0, 2.5]].map(|p| (w, p)))
        {
            let rate = plume.expected(p);
            assert!(rate > 0.1, "test point too weak: {rate}");
            let n = 20_000;
            let mut sum_counts = 0u64;
            for _ in 0..n {
                let reading = plume.sample(p, 0, window, &mut rng);
                assert_eq!(reading.value, reading.encounter_count.unwrap_or(u64::MAX) as f64);
                sum_counts += reading.encounter_count.unwrap_or(0);
            }
            let mean_count = sum_counts as f64 / n as f64;
            let expected_count = rate * window;
            // Standard error of a Poisson mean: sqrt(μ / n); allow 4 σ.
            let se = (expected_count / n as f64).sqrt();
            assert!((mean_count - expected_count).abs() < 4.0 * se, "at {p:?}: mean {mean_count} vs {expected_count} (se {se})");
        }
    }

    #[test]
    fn rate_plume_variance_is_poisson() {
        let plume = RatePlume::new(TRUTH, RatePlumeConfig::default());
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let p = [25.0, 21.0, 2.5];
        let mu = plume.expected(p) * 0.5;
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| plume.sample(p, 0, 0.5, &mut rng).value).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n as f64 - 1.0);
        // Variance of the sample variance ≈ (μ + 2μ²)/n for Poisson.
        let se = ((mu + 2.0 * mu * mu) / n as f64).sqrt();
        assert!((var - mu).abs() < 5.0 * se, "var {var} vs μ {mu}");
    }

    fn filament_plume(seed: u64) -> FilamentPlume {
        // Steady wind (no meander) so that "downwind" and "crosswind" are fixed axes.
        let config = FilamentPlumeConfig {
            wind: WindConfig { direction_std_rad: 0.0, speed_std_m_s: 0.0, ..Default::default() },
            ..Default::default()
        };
        FilamentPlume::new(
            config,
            [25.0, 45.0, 2.5],
            2.0,
            1.5 * std::f64::consts::PI,
            [0.0, 0.0],
            [50.0, 50.0],
            ChaCha8Rng::seed_from_u64(seed),
        )
    }

    /// Time-averaged crosswind profile (x offsets) at `downwind_m` from the source, at source height.
    fn averaged_profile(plume: &mut FilamentPlume, downwind_m: f64, offsets: &[f64], steps: usize) -> Vec<f64> {
        let mut sums = vec![0.0; offsets.len()];
        let mut now = 0u64;
        for _ in 0..steps {
            now += 500_000_000;
            plume.advance(now);
            for (s, dx) in sums.iter_mut().zip(offsets) {
                // Average over a small vertical stencil too: filaments are only ~5-7 cm wide.
                for dz in [-0.3, -0.15, 0.0, 0.15, 0.3] {
                    *s += plume.concentration_ppm([25.0 + dx, 45.0 - downwind_m, 2.5 + dz]);
                }
            }
        }
        sums.iter().map(|s| s / (steps * 5) as f64).collect()
    }

    #[test]
    fn filament_plume_decays_downwind_and_widens_crosswind() {
        let offsets: Vec<f64> = (-80..=80).map(|i| i as f64 * 0.05).collect();
        let mut near_plume = filament_plume(3);
        let near = averaged_profile(&mut near_plume, 4.0, &offsets, 1200);
        let mut far_plume = filament_plume(3);
        let far = averaged_profile(&mut far_plume, 16.0, &offsets, 1200);
        let centre = |p: &[f64]| p[75..=85].iter().sum::<f64>() / 11.0;
        let (c_near, c_far) = (centre(&near), centre(&far));
        // Random-walk spread σ² ∝ t in y and z: the centreline mean falls ∝ 1/x (4× here).
        assert!(c_near > 3.0 * c_far && c_near < 5.5 * c_far, "centreline near {c_near} far {c_far}");
        let width = |p: &[f64]| {
            let m: f64 = p.iter().sum();
            (p.iter().zip(&offsets).map(|(c, x)| c * x * x).sum::<f64>() / m).sqrt()
        };
        let (w_near, w_far) = (width(&near), width(&far));
        eprintln!("centre near {c_near:.4} far {c_far:.4} ppm; width near {w_near:.3} far {w_far:.3} m");
        // Random walk: crosswind σ = 0.25 m × √(steps), steps = x / v / 0.5 s: 0.5 m at 4 m and
        // 1.0 m at 16 m downwind.
        assert!(w_far > 1.6 * w_near, "width near {w_near} far {w_far}");
        assert!((0.4..0.6).contains(&w_near), "near width {w_near}");
        assert!((0.85..1.15).contains(&w_far), "far width {w_far}");
    }

    #[test]
    fn filament_plume_is_deterministic_and_bounded() {
        let mut a = filament_plume(11);
        let mut b = filament_plume(11);
        a.advance(30_000_000_000);
        b.advance(30_000_000_000);
        assert_eq!(a.filament_count(), b.filament_count());
        assert_eq!(a.concentration_ppm([25.0, 40.0, 2.5]), b.concentration_ppm([25.0, 40.0, 2.5]));
        // Steady state: 20/s for the ~27 s it takes to reach the far edge + margin at 2 m/s.
        assert!((400..700).contains(&a.filament_count()), "{}", a.filament_count());
        assert!(a.dropped().0 > 0);
    }

    #[test]
    fn fresh_filament_has_table1_centre_concentration() {
        let config = FilamentPlumeConfig {
            wind: WindConfig { direction_std_rad: 0.0, speed_std_m_s: 0.0, ..Default::default() },
            warmup_s: 0.0,
            ..Default::default()
        };
        let plume = FilamentPlume::new(config, [25.0, 25.0, 2.5], 2.0, 0.0, [0.0, 0.0], [50.0, 50.0], ChaCha8Rng::seed_from_u64(1));
        assert_eq!(plume.filament_count(), 0);
        let mut single = plume.clone();
        single.filaments.push_back(Filament { position_m: [10.0, 10.0, 2.0], sigma2_m2: 0.05 * 0.05 });
        let c = single.concentration_ppm([10.0, 10.0, 2.0]);
        approx::assert_relative_eq!(c, 75.0, max_relative = 1e-9);
    }
}
