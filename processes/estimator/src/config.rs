//! The estimator's configuration (one `Config` for the stage).

use gas_model::{PlumeModel, SensorLag, SOURCE_TERM_COUNT};
use serde::{Deserialize, Serialize};

use crate::kmeans::ClusterFeatures;
use crate::likelihood::CountModel;
use crate::{MAX_CLUSTERS, MAX_PARTICLES};

/// Uniform prior over α = [x_s, y_s, z_s, Q, v, θ, D, τ]: per-term lower and upper bounds.
///
/// Defaults are Table 2(e) of the paper. The text extraction of that table reads
/// `{[0,100], [0,100], [13], [0,1,000], [0,10], [0,360], [0,252], [0,252]}`: we read `[13]` as
/// z ∈ [1, 3] m widened to the issue's [0, 3] m, `[0,1,000]` as Q ∈ [0, 1000], `[0,360]` as
/// θ ∈ [0°, 360°), and the two `[0,252]` as `[0, 2.5]` for D and τ (a lost decimal point, like the
/// lost comma of `[13]`; 2.5 contains the ground truth D = 0.35, τ = 0.75, while 252 m²/s would be
/// an absurd diffusivity). D and τ start at 0.01 instead of 0 because eq 9 is meaningless at
/// D = 0 or τ = 0. x, y default to the 50 m × 50 m search area of Table 2(a), (b).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PriorRanges {
    /// Lower bound of each term, in α order (m, m, m, encounters·m/s, m/s, rad, m²/s, s).
    pub lower: [f64; SOURCE_TERM_COUNT],
    /// Upper bound of each term, in α order (same units). A θ range at least 2π wide is treated
    /// as the full circle (wrapped, not reflected).
    pub upper: [f64; SOURCE_TERM_COUNT],
}

impl Default for PriorRanges {
    fn default() -> Self {
        Self { lower: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.01, 0.01], upper: [50.0, 50.0, 3.0, 1000.0, 10.0, std::f64::consts::TAU, 2.5, 2.5] }
    }
}

impl PriorRanges {
    /// Whether θ's range covers the whole circle (then θ is wrapped instead of reflected).
    pub fn wind_direction_is_circular(&self) -> bool {
        self.upper[5] - self.lower[5] >= std::f64::consts::TAU - 1e-12
    }

    /// Whether `alpha` lies inside the support (bounds inclusive; θ any angle when circular).
    pub fn contains(&self, alpha: &[f64; SOURCE_TERM_COUNT]) -> bool {
        let circular = self.wind_direction_is_circular();
        alpha.iter().enumerate().all(|(i, &v)| v.is_finite() && ((i == 5 && circular) || (v >= self.lower[i] && v <= self.upper[i])))
    }
}

/// Standard deviations of the eq 7 random walk applied at every update (prediction, eq 1).
///
/// Chosen small against the prior widths (≈1 % of each range or less) so that the walk keeps the
/// particle cloud diverse after systematic resampling without blurring a converged posterior:
/// measured on the ring-of-sensors test, these keep the posterior within 2 m while still letting
/// the cloud drift toward the truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomWalk {
    /// σ_xs of eq 7: along-wind standard deviation of the source position step (m).
    pub along_wind_m: f64,
    /// σ_ys of eq 7: cross-wind standard deviation of the source position step (m). Smaller
    /// than along-wind: the plume pins the cross-wind position far better than the along-wind one.
    pub cross_wind_m: f64,
    /// σ_zs: source height step (m).
    pub height_m: f64,
    /// σ_Q: emission rate step (encounters·m/s), 1 % of the default range.
    pub rate: f64,
    /// σ_v: wind speed step (m/s), 1 % of the default range.
    pub wind_speed_m_s: f64,
    /// σ_θ: wind direction step (rad), about 1.1°.
    pub wind_direction_rad: f64,
    /// σ_D: diffusivity step (m²/s), under 1 % of the default range.
    pub diffusivity_m2_s: f64,
    /// σ_τ: lifetime step (s), under 1 % of the default range.
    pub lifetime_s: f64,
    /// The interval (s) the σ above are per. 0: per update, whatever its interval (eq 7 as
    /// written). Above 0: an update Δt after the previous one steps by σ·√(Δt / this), a
    /// Brownian walk whose spread per second does not depend on how often the filter updates,
    /// so batched updates diffuse the particles as much per second as updates at every arrival.
    /// 0.15 s: the mean interval of every-arrival updates with a team's data (6–7 a second, the
    /// 900 s mission), at which the σ above were tuned; it holds with the stage's 0.5 s batches
    /// (paired campaign A/Bs, BENCHMARKS.md "Why this default: one estimator update per 0.5 s"
    /// and "Why this default: f_p = 0.5 Hz").
    pub per_interval_s: f64,
}

impl RandomWalk {
    /// Every σ multiplied by `factor` (`per_interval_s` kept).
    pub fn scaled(self, factor: f64) -> Self {
        Self {
            along_wind_m: self.along_wind_m * factor,
            cross_wind_m: self.cross_wind_m * factor,
            height_m: self.height_m * factor,
            rate: self.rate * factor,
            wind_speed_m_s: self.wind_speed_m_s * factor,
            wind_direction_rad: self.wind_direction_rad * factor,
            diffusivity_m2_s: self.diffusivity_m2_s * factor,
            lifetime_s: self.lifetime_s * factor,
            per_interval_s: self.per_interval_s,
        }
    }

    /// The σ factor for an update `elapsed_s` after the previous one (`None`: the first update):
    /// exactly 1 for a walk per update or a first update, else √(elapsed / `per_interval_s`).
    pub fn factor_for(&self, elapsed_s: Option<f64>) -> f64 {
        match elapsed_s {
            Some(dt) if self.per_interval_s > 0.0 && dt.is_finite() && dt >= 0.0 => (dt / self.per_interval_s).sqrt(),
            _ => 1.0,
        }
    }
}

impl Default for RandomWalk {
    fn default() -> Self {
        Self {
            along_wind_m: 0.2,
            cross_wind_m: 0.1,
            height_m: 0.03,
            rate: 10.0,
            wind_speed_m_s: 0.1,
            wind_direction_rad: 0.02,
            diffusivity_m2_s: 0.01,
            lifetime_s: 0.01,
            per_interval_s: 0.15,
        }
    }
}

/// Per-sensor-kind constants (f_s of eq 12, ε of eq 11).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// f_s (Hz) used when an observation carries no sample rate (f_s = 0).
    pub sample_rate_hz: f64,
    /// Rise / recovery time constants of eq 11 (used only when `sensor_dynamics` is on).
    pub lag: SensorLag,
}

/// The MOX sensor's defaults: sampled at 2 Hz (the sensor-ingest default, issue 7); rise 3 s and
/// recovery 15 s (the paper: MOX time constants "can reach up to 60 s", recovery slower than rise).
pub fn default_mox() -> SensorConfig {
    SensorConfig { sample_rate_hz: 2.0, lag: SensorLag { rise_time_constant_s: 3.0, recovery_time_constant_s: 15.0 } }
}

/// The MPS sensor's defaults: one reading every 2 s (0.5 Hz) with a 2 s response time (paper
/// 4.2.9), i.e. a 1 s first-order time constant both ways.
pub fn default_mps() -> SensorConfig {
    SensorConfig { sample_rate_hz: 0.5, lag: SensorLag { rise_time_constant_s: 1.0, recovery_time_constant_s: 1.0 } }
}

/// How the eq 12 Gaussian term on the maximum-observation location χ enters the weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LocationTermMode {
    /// Literal eq 12: the factor N(χ_k; x_s, diag γ) multiplies the weights at every update, so
    /// after K updates it has been applied K times (its effective width shrinks as γ/√K).
    EveryUpdate,
    /// The weights carry exactly one factor N(χ_k; x_s, diag γ) for the current χ_k: each update
    /// multiplies by N(χ_k)/N(χ_{k−1}). The location of the maximum is one piece of evidence,
    /// not a new one at every step; compounding it would drag the estimate onto the sensor that
    /// saw the maximum, which is downwind of the source, never at it.
    Single,
}

/// The estimator's configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Seed of the filter's ChaCha8 generator when the host does not supply one (the offline
    /// tool uses it). Any value; 1 by default.
    pub seed: u64,
    /// Agent id of this robot: MLE shares from it are ignored (eq 14 takes other robots' MLEs).
    pub agent_id: u32,
    /// n_p, the number of particles. 10,000 (the default): one update of 10 observations
    /// measures about 1–2 ms on one core (see BENCHMARKS.md). At most `MAX_PARTICLES`.
    pub particle_count: usize,
    /// The uniform prior (Table 2(e), see `PriorRanges`).
    pub prior: PriorRanges,
    /// Eq 7 random walk standard deviations.
    pub random_walk: RandomWalk,
    /// γ of eq 12 as standard deviations (m) of the Gaussian on the maximum-observation location,
    /// diag(γ) = std². 10 m: the maximum is seen downwind within about one plume length (~10 m
    /// for the default plume) of the source, so χ locates the source to about that.
    pub max_location_std_m: [f64; 3],
    /// How the γ term is applied (see `LocationTermMode`); `single` by default.
    pub location_term_mode: LocationTermMode,
    /// Resample when ESS ≤ this fraction of n_p. 0.5 is eq 13 (n_p / 2).
    pub ess_threshold_fraction: f64,
    /// n_cp, clusters for the planner. 100 (the default); at most `MAX_CLUSTERS`.
    pub cluster_count: usize,
    /// Maximum Lloyd passes after k-means++ seeding (each ≈ 0.7 ms at 10k → 100 on one core of
    /// the dev machine). 8, a bound only: `kmeans_tolerance` ends them first (about 4 passes on
    /// ring-of-sensors beliefs).
    pub kmeans_iterations: usize,
    /// Lloyd passes stop when one lowers the weighted within-cluster sum of squares by less than
    /// this fraction. 0.01: measured on ring-of-sensors beliefs (10k particles, 5 seeds, after 0
    /// to 40 updates; `examples/kmeans_quality.rs`) the result stays within 5.2 % (mean 1.0 %;
    /// one checkpoint in 30 above 2.5 %) of the double-precision reference with 8 passes; 0.005
    /// gets within 0.8 % for a third more
    /// time, 0.02 or a cap of 3 passes saves about a pass but loses up to 7.5 %. (Two k-means++
    /// draws differ by about ±5 % anyway.)
    pub kmeans_tolerance: f64,
    /// Minimum interval between two outgoing MLE shares (s). 1 s: one 64-byte share per second per
    /// robot is negligible next to the measurements the radio already carries.
    pub mle_share_min_interval_s: f64,
    /// The terms k-means clusters the particles over (section 4.2.8 leaves it open).
    /// `source_position`: each cluster is a region of the area carrying its particles' mean
    /// plume terms. Over all eight normalized terms, 100 clusters split each term about in two
    /// (100^(1/9) ≈ 1.7 per feature), so an uninformed belief's centroids sit in a few tight
    /// groups near the quadrant centres of the area and the planner's MI (computed on centroids
    /// only) peaks there, wherever the particles are.
    pub cluster_features: ClusterFeatures,
    /// MOX sensor constants.
    pub mox: SensorConfig,
    /// MPS sensor constants.
    pub mps: SensorConfig,
    /// Whether eq 11 (the sensor lag) is applied to the predicted mean, with the *raw* value as
    /// observation. Off by default: sensor ingest already compensates the lag (issue 7), so the
    /// compensated value is compared with the lag-free eq 8 rate.
    pub sensor_dynamics: bool,
    /// The plume model (sensor radius a of eq 8, also the lower bound on r).
    pub plume: PlumeModel,
    /// How an observed count is distributed about eq 8's mean (eq 12's 𝒫; see `CountModel`).
    /// The negative binomial of shape 1 (a geometric count, variance μ + μ²) by default instead
    /// of eq 12's Poisson: in paired campaign A/Bs (100 pairs over the filament plume on the
    /// areas of (a) and (b) and the rate plume's (a) and (e)) no trial ended confidently wrong
    /// against 11 with the Poisson, and as many leaks were found (68 against 66; BENCHMARKS.md,
    /// "Why this default: the negative-binomial count model"). A Poisson that sees a dense
    /// filament 20 m downwind, or a minute of clean air on the plume's axis, rules out the true
    /// source; the negative binomial does not.
    pub count_model: CountModel,
    /// Floor on the Poisson mean (encounters per sample): keeps ln P finite when a particle
    /// predicts nothing. 1e-12: a count of 1 then costs ln(1e-12) ≈ −28 per observation, strong
    /// evidence against that particle without −∞.
    pub min_expected_count: f64,
    /// Subtracted from an observation before eq 12's ceiling: the count is ⌈z − d⌉. 0.5 reads
    /// the nearest integer: the literal ⌈z⌉ (d = 0) turns sensor noise around 0 in clean air into
    /// a count of 1 about half the time (seen in simulation with MOX σ = 0.05 after
    /// compensation), which pulls the belief toward wide plumes; for exact integer counts both
    /// readings agree.
    pub count_dead_band: f64,
    /// Largest accepted observation value (encounters per sample). 1e6: the default plume peaks at
    /// Q ≤ 1000 /s (Q at r = a), 2000 per sample at 0.5 Hz; anything far above is a sensor fault.
    pub max_value: f64,
    /// Observations may lie this far (m) outside the prior's x/y box and still be accepted.
    /// 100 m: robots may fly outside the assumed search area; farther is a GPS/ENU error.
    pub position_margin_m: f64,
    /// Accepted observation height range (m): [min, max]. −10 m to 150 m (a drone below ground
    /// or above 150 m is a frame error).
    pub height_range_m: [f64; 2],
    /// Observations stamped more than this after `now_ns` at the update are rejected (s). 1 s:
    /// robot clocks agree to well under that (GNSS time).
    pub future_tolerance_s: f64,
    /// Belief collapse: if the best particle's log-likelihood per observation is below this, the
    /// batch is inconsistent with every particle and the belief is reset around the observations.
    /// −50 (likelihood < 2e−22 per observation for the *best* particle).
    pub collapse_log_likelihood_per_observation: f64,
    /// How a collapsed belief is rebuilt (see `Recovery`).
    pub recovery: Recovery,
}

/// How a collapsed belief is rebuilt: from the prior (source position around χ), brought to the
/// posterior of the newest `window_observations` observations by progressive correction
/// (likelihood tempering, Ristic et al.): each stage raises the likelihood's exponent φ as far as
/// keeps the effective sample size at half the particles, resamples, and moves every particle
/// with `moves_per_stage` random-walk Metropolis steps on the tempered posterior (resample-move,
/// as AutoSTE does). The window keeps the evidence a batch alone would forget; the tempering keeps
/// hundreds of observations from collapsing fresh particles onto one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Recovery {
    /// Observations kept for a rebuild (the newest, in fold order). 512: about 40 s of a
    /// five-robot team's MOX and MPS samples. At most `MAX_EVIDENCE_OBSERVATIONS`; they travel
    /// in the belief snapshot, so a restarted filter rebuilds from the same evidence.
    pub window_observations: usize,
    /// Metropolis steps per tempering stage. 2.
    pub moves_per_stage: usize,
    /// Most tempering stages; if φ has not reached 1 by then, the last stage jumps to it (and
    /// the weights, not the moves, carry the rest). 20.
    pub max_stages: usize,
}

impl Default for Recovery {
    fn default() -> Self {
        Self { window_observations: 512, moves_per_stage: 2, max_stages: 20 }
    }
}

impl Default for Config {
    fn default() -> Self {
        Self {
            seed: 1,
            agent_id: 0,
            particle_count: 10_000,
            prior: PriorRanges::default(),
            random_walk: RandomWalk::default(),
            max_location_std_m: [10.0, 10.0, 10.0],
            location_term_mode: LocationTermMode::Single,
            ess_threshold_fraction: 0.5,
            cluster_count: 100,
            kmeans_iterations: 8,
            kmeans_tolerance: 0.01,
            mle_share_min_interval_s: 1.0,
            cluster_features: ClusterFeatures::SourcePosition,
            mox: default_mox(),
            mps: default_mps(),
            sensor_dynamics: false,
            plume: PlumeModel::default(),
            count_model: CountModel::NegativeBinomial { shape: 1.0 },
            min_expected_count: 1e-12,
            count_dead_band: 0.5,
            max_value: 1e6,
            position_margin_m: 100.0,
            height_range_m: [-10.0, 150.0],
            future_tolerance_s: 1.0,
            collapse_log_likelihood_per_observation: -50.0,
            recovery: Recovery::default(),
        }
    }
}

/// Why a `Config` is unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// n_p is 0 or above `MAX_PARTICLES`.
    #[error("particle_count {0} must be in 1..={MAX_PARTICLES}")]
    ParticleCount(usize),
    /// n_cp is 0 or above `MAX_CLUSTERS`.
    #[error("cluster_count {0} must be in 1..={MAX_CLUSTERS}")]
    ClusterCount(usize),
    /// A prior bound is non-finite or lower > upper.
    #[error("prior range of term {0} is empty or non-finite")]
    PriorRange(usize),
    /// A standard deviation, rate, constant or threshold is negative or non-finite.
    #[error("parameter {0} must be finite and positive")]
    Parameter(&'static str),
}

impl Config {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.particle_count == 0 || self.particle_count > MAX_PARTICLES {
            return Err(ConfigError::ParticleCount(self.particle_count));
        }
        if self.cluster_count == 0 || self.cluster_count > MAX_CLUSTERS {
            return Err(ConfigError::ClusterCount(self.cluster_count));
        }
        for i in 0..SOURCE_TERM_COUNT {
            let (lo, hi) = (self.prior.lower[i], self.prior.upper[i]);
            if !lo.is_finite() || !hi.is_finite() || lo > hi {
                return Err(ConfigError::PriorRange(i));
            }
        }
        let rw = &self.random_walk;
        let non_negative = [
            ("count_dead_band", self.count_dead_band),
            ("random_walk.along_wind_m", rw.along_wind_m),
            ("random_walk.cross_wind_m", rw.cross_wind_m),
            ("random_walk.height_m", rw.height_m),
            ("random_walk.rate", rw.rate),
            ("random_walk.wind_speed_m_s", rw.wind_speed_m_s),
            ("random_walk.wind_direction_rad", rw.wind_direction_rad),
            ("random_walk.diffusivity_m2_s", rw.diffusivity_m2_s),
            ("random_walk.lifetime_s", rw.lifetime_s),
            ("random_walk.per_interval_s", rw.per_interval_s),
            ("mle_share_min_interval_s", self.mle_share_min_interval_s),
            ("mox.sample_rate_hz", self.mox.sample_rate_hz),
            ("mps.sample_rate_hz", self.mps.sample_rate_hz),
            ("mox.lag.rise_time_constant_s", self.mox.lag.rise_time_constant_s),
            ("mox.lag.recovery_time_constant_s", self.mox.lag.recovery_time_constant_s),
            ("mps.lag.rise_time_constant_s", self.mps.lag.rise_time_constant_s),
            ("mps.lag.recovery_time_constant_s", self.mps.lag.recovery_time_constant_s),
            ("position_margin_m", self.position_margin_m),
            ("future_tolerance_s", self.future_tolerance_s),
            ("kmeans_tolerance", self.kmeans_tolerance),
        ];
        for (name, v) in non_negative {
            if !v.is_finite() || v < 0.0 {
                return Err(ConfigError::Parameter(name));
            }
        }
        let positive = [
            ("max_location_std_m[0]", self.max_location_std_m[0]),
            ("max_location_std_m[1]", self.max_location_std_m[1]),
            ("max_location_std_m[2]", self.max_location_std_m[2]),
            ("mox.sample_rate_hz", self.mox.sample_rate_hz),
            ("mps.sample_rate_hz", self.mps.sample_rate_hz),
            ("plume.sensor_radius_m", self.plume.sensor_radius_m),
            ("min_expected_count", self.min_expected_count),
            ("max_value", self.max_value),
        ];
        for (name, v) in positive {
            if !v.is_finite() || v <= 0.0 {
                return Err(ConfigError::Parameter(name));
            }
        }
        if !(self.ess_threshold_fraction.is_finite() && (0.0..=1.0).contains(&self.ess_threshold_fraction)) {
            return Err(ConfigError::Parameter("ess_threshold_fraction"));
        }
        if !(self.height_range_m[0].is_finite() && self.height_range_m[1].is_finite() && self.height_range_m[0] <= self.height_range_m[1]) {
            return Err(ConfigError::Parameter("height_range_m"));
        }
        if let CountModel::NegativeBinomial { shape } = self.count_model {
            if !(shape.is_finite() && shape > 0.0) {
                return Err(ConfigError::Parameter("count_model.shape"));
            }
        }
        if !self.collapse_log_likelihood_per_observation.is_finite() {
            return Err(ConfigError::Parameter("collapse_log_likelihood_per_observation"));
        }
        if self.recovery.window_observations > crate::MAX_EVIDENCE_OBSERVATIONS {
            return Err(ConfigError::Parameter("recovery.window_observations"));
        }
        if self.recovery.max_stages == 0 || self.recovery.max_stages > 1000 || self.recovery.moves_per_stage > 100 {
            return Err(ConfigError::Parameter("recovery"));
        }
        Ok(())
    }

    /// The constants of one sensor kind.
    pub fn sensor(&self, kind: crate::SensorKind) -> &SensorConfig {
        match kind {
            crate::SensorKind::Mox => &self.mox,
            crate::SensorKind::Mps => &self.mps,
        }
    }

    /// A 64-bit FNV-1a fingerprint of the configuration (its JSON form), stored in snapshots so
    /// that a belief is never restored under a different model.
    pub fn fingerprint(&self) -> u64 {
        let text = serde_json::to_string(self).unwrap_or_default();
        let mut hasher = fnv::FnvHasher::default();
        std::hash::Hasher::write(&mut hasher, text.as_bytes());
        std::hash::Hasher::finish(&hasher)
    }
}
