//! The particle filter (paper section 4.2): state, update, belief sharing.

use gas_model::SOURCE_TERM_COUNT;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::{Config, ConfigError, LocationTermMode, PriorRanges};
use crate::kmeans::{self, ClusteredBelief};
use crate::likelihood::{self, LagTerm, PreparedObservation};
use crate::normal;
use crate::observation::{self, Observation, RejectReason, SeqWindow, REJECT_REASON_COUNT};
use crate::resample;
use crate::{MAX_AGENTS, MAX_QUEUED_OBSERVATIONS, SOURCE_COUNT};
use gas_model::fastmath;

/// Particles per rayon task: small enough to balance two cores, large enough that scheduling
/// costs nothing next to 512 × |W_k| rate evaluations.
const PARALLEL_CHUNK: usize = 512;

/// The filter's running counts (health message material). Fixed-size, travels in snapshots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[repr(C)]
pub struct Counters {
    /// Observations accepted into the queue.
    pub accepted: u64,
    /// Observations folded into the belief.
    pub folded: u64,
    /// Rejections per `RejectReason` (indexed by its discriminant).
    pub rejected: [u64; REJECT_REASON_COUNT],
    /// Updates that folded at least one observation.
    pub updates: u64,
    /// Systematic resamplings (eq 13 triggered).
    pub resamples: u64,
    /// Belief resets after every particle failed to explain a batch.
    pub resets: u64,
    /// MLE shares applied (eq 14).
    pub shares_applied: u64,
    /// MLE shares refused.
    pub shares_rejected: u64,
    /// MLE shares sent (`outgoing_mle` returned one).
    pub shares_sent: u64,
}

impl Counters {
    /// Total rejections.
    pub fn rejected_total(&self) -> u64 {
        self.rejected.iter().sum()
    }
}

/// The estimate published after an update.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// `now_ns` of the update.
    pub stamp_ns: u64,
    /// Posterior mean, eq 4 (θ: circular mean in [0, 2π) when the prior is the full circle).
    pub mean: [f64; SOURCE_TERM_COUNT],
    /// Posterior standard deviation per term (θ: circular std √(−2 ln R̄)).
    pub std: [f64; SOURCE_TERM_COUNT],
    /// Maximum-weight particle, eq 5 (ties: lowest index).
    pub mle: [f64; SOURCE_TERM_COUNT],
    /// Effective sample size 1/Σw² before resampling, eq 13.
    pub effective_sample_size: f64,
    /// Number of updates that folded observations, including this one.
    pub update_count: u64,
    /// Observations folded by this update (|W_k|).
    pub observation_count: u64,
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct UpdateOutput {
    /// The estimate (computed on the weighted posterior, before resampling).
    pub estimate: Estimate,
    /// Whether eq 13 triggered a systematic resampling.
    pub resampled: bool,
    /// Whether the belief was reset (no particle explained the batch).
    pub reset: bool,
    /// Observations rejected at the update (stamped in the future).
    pub rejected: u64,
}

/// Why an MLE share was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ShareError {
    /// The share comes from this robot.
    #[error("share from this robot's own agent id")]
    OwnAgent,
    /// Agent id ≥ MAX_AGENTS.
    #[error("agent id out of range")]
    UnknownAgent,
    /// A term is non-finite or outside the prior support.
    #[error("shared particle outside the prior support")]
    OutsidePrior,
    /// n_p is smaller than the slot index.
    #[error("no LLE slot for this agent")]
    NoSlot,
}

/// Per-(agent, sensor) state: deduplication window and the last folded observation (eq 11).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[repr(C)]
pub struct SourceState {
    /// Sequence numbers seen.
    pub window: SeqWindow,
    /// 1 once an observation of this source was folded.
    pub has_last: u64,
    /// Sequence number of the newest folded observation.
    pub last_seq: u64,
    /// Its stamp (ns).
    pub last_stamp_ns: u64,
    /// Its raw value (encounters per sample): z_{k−1} of eq 11.
    pub last_raw_value: f64,
}

/// The decentralized particle filter of one robot.
#[derive(Debug, Clone)]
pub struct ParticleFilter {
    pub(crate) config: Config,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) particles: Vec<[f64; SOURCE_TERM_COUNT]>,
    pub(crate) weights: Vec<f64>,
    /// This update's log-likelihood per particle (carried through resampling): breaks weight ties
    /// when choosing LLEs after a resampling made all weights equal.
    pub(crate) last_log_likelihood: Vec<f64>,
    /// Maximum observation so far that counts as a detection (⌈z − d⌉ ≥ 1): value and location χ.
    pub(crate) max_observation: Option<(f64, [f64; 3])>,
    /// χ whose Gaussian factor the weights currently carry (`LocationTermMode::Single`).
    pub(crate) location_term_applied: Option<[f64; 3]>,
    pub(crate) sources: [SourceState; SOURCE_COUNT],
    pub(crate) queue: Vec<Observation>,
    pub(crate) counters: Counters,
    pub(crate) last_update_stamp_ns: Option<u64>,
    pub(crate) last_share_sent_ns: Option<u64>,
    pub(crate) last_mle: Option<[f64; SOURCE_TERM_COUNT]>,
    pub(crate) lle_indices: Vec<usize>,
    /// (sin θ, cos θ) of every particle as it is now (derived state, not in snapshots): computed
    /// where θ changes (prediction, reset, share, restore) and used by the next update.
    pub(crate) trig: Vec<[f64; 2]>,
    /// The newest folded observations, oldest first (at most `Recovery::window_observations`):
    /// the evidence a collapsed belief is rebuilt from.
    pub(crate) evidence: std::collections::VecDeque<PreparedObservation>,
}

/// Particles per prediction RNG stream (fixed, so independent of the rayon split).
const PREDICT_CHUNK: usize = 512;

/// The ChaCha8 stream of prediction chunk `chunk` in update `update`: the top bit set, so it
/// never meets the filter's own stream (0) or the clustering streams (1 + update count).
fn prediction_stream(update: u64, chunk: usize) -> u64 {
    (1 << 63) | (update << 16) | chunk as u64
}

/// (sin θ, cos θ) of every particle.
fn sin_cos_theta(particles: &[[f64; SOURCE_TERM_COUNT]]) -> Vec<[f64; 2]> {
    let mut out = vec![[0.0; 2]; particles.len()];
    sin_cos_into(particles, &mut out);
    out
}

#[inline(always)]
fn sin_cos_into_generic(particles: &[[f64; SOURCE_TERM_COUNT]], out: &mut [[f64; 2]]) {
    for (a, o) in particles.iter().zip(out.iter_mut()) {
        let (s, c) = fastmath::sin_cos(a[5]);
        *o = [s, c];
    }
}

gas_model::fma_dispatch!(fn sin_cos_into via sin_cos_into_fma = sin_cos_into_generic(particles: &[[f64; SOURCE_TERM_COUNT]], out: &mut [[f64; 2]]));

/// Particles per block of the prediction: their 8 32-bit ChaCha words each and the 8 normals stay
/// in L1 (2 KB of words, 4 KB of normals) between the bulk draw and the step.
const PREDICT_BLOCK: usize = 64;

/// Eq 7 for one chunk of particles (see `ParticleFilter::predict`): per block of
/// `PREDICT_BLOCK` particles, the block's radius words then its angle words (4 + 4 32-bit words
/// per particle) in one ChaCha8 `fill`, then [`normal::box_muller`] (vectorized) gives each
/// particle 8 normals, then [`predict_step`] moves them.
fn predict_chunk(
    particles: &mut [[f64; SOURCE_TERM_COUNT]],
    trig: &mut [[f64; 2]],
    rng: &mut ChaCha8Rng,
    rw: &crate::config::RandomWalk,
    prior: &PriorRanges,
) {
    let mut words = [0u32; 8 * PREDICT_BLOCK];
    let mut cosines = [0.0f32; 4 * PREDICT_BLOCK];
    let mut sines = [0.0f32; 4 * PREDICT_BLOCK];
    for (particles, trig) in particles.chunks_mut(PREDICT_BLOCK).zip(trig.chunks_mut(PREDICT_BLOCK)) {
        let pairs = 4 * particles.len();
        let words = &mut words[..2 * pairs];
        rng.fill(&mut words[..]);
        let (radius, angle) = words.split_at(pairs);
        normal::box_muller(radius, angle, &mut cosines[..pairs], &mut sines[..pairs]);
        predict_step(particles, trig, &cosines[..pairs], &sines[..pairs], rw, prior);
    }
}

/// [`reflect`] out of line: the prediction's fold of a particle that left the support (rare).
#[cold]
#[inline(never)]
fn reflect_cold(v: f64, lo: f64, hi: f64) -> f64 {
    reflect(v, lo, hi)
}

/// [`wrap_angle`] without its `rem_euclid` (a libm `fmod` call) for v − lo in [0, 2π), where
/// `rem_euclid` is the identity: the same value for every input.
#[inline(always)]
fn wrap_angle_fast(v: f64, lo: f64) -> f64 {
    let d = v - lo;
    if (0.0..std::f64::consts::TAU).contains(&d) {
        lo + d
    } else {
        wrap_angle_cold(v, lo)
    }
}

#[cold]
#[inline(never)]
fn wrap_angle_cold(v: f64, lo: f64) -> f64 {
    wrap_angle(v, lo)
}

/// The eq 7 step of one block: particle i takes the normals (cos, sin) of pairs 4i … 4i+3 in the
/// order x-along, x-cross, z, Q, v, θ, D, τ; the position step is rotated by the particle's own
/// θ (sin/cos in `trig`, replaced by those of the new θ), every term folded back into the prior.
#[inline(always)]
fn predict_step_generic(
    particles: &mut [[f64; SOURCE_TERM_COUNT]],
    trig: &mut [[f64; 2]],
    cosines: &[f32],
    sines: &[f32],
    rw: &crate::config::RandomWalk,
    prior: &PriorRanges,
) {
    let mut theta = [0.0; PREDICT_BLOCK];
    let circular = prior.wind_direction_is_circular();
    let step = [0.0, 0.0, rw.height_m, rw.rate, rw.wind_speed_m_s, rw.wind_direction_rad, rw.diffusivity_m2_s, rw.lifetime_s];
    let (lower, upper) = (prior.lower, prior.upper);
    // θ on the full circle wraps instead (after the test): leave it out of the in-range test
    let (mut check_lower, mut check_upper) = (lower, upper);
    if circular {
        check_lower[5] = f64::NEG_INFINITY;
        check_upper[5] = f64::INFINITY;
    }
    for ((((a, sc), c4), s4), th) in
        particles.iter_mut().zip(trig.iter()).zip(cosines.chunks_exact(4)).zip(sines.chunks_exact(4)).zip(theta.iter_mut())
    {
        let z = [c4[0], s4[0], c4[1], s4[1], c4[2], s4[2], c4[3], s4[3]].map(f64::from);
        let [s, c] = *sc;
        let (da, dc) = (rw.along_wind_m * z[0], rw.cross_wind_m * z[1]);
        let mut v = [0.0; SOURCE_TERM_COUNT];
        v[0] = a[0] + c * da - s * dc;
        v[1] = a[1] + s * da + c * dc;
        for j in 2..SOURCE_TERM_COUNT {
            v[j] = a[j] + step[j] * z[j];
        }
        // one branch per particle: all terms inside the support (non-short-circuit `&`, so the
        // comparisons vectorize); the rare fold goes term by term through `reflect`, which is
        // the identity inside, so the result is `reflect` of every term either way
        let mut inside = true;
        for j in 0..SOURCE_TERM_COUNT {
            inside &= (v[j] >= check_lower[j]) & (v[j] <= check_upper[j]);
        }
        if inside {
            *a = v;
        } else {
            for j in 0..SOURCE_TERM_COUNT {
                a[j] = reflect_cold(v[j], lower[j], upper[j]);
            }
        }
        if circular {
            a[5] = wrap_angle_fast(v[5], lower[5]);
        }
        *th = a[5];
    }
    // sin/cos of the new θ in a separate, vectorizable pass (in the loop above it was scalar)
    let theta = &theta[..particles.len().min(PREDICT_BLOCK)];
    for (x, sc) in theta.iter().zip(trig.iter_mut()) {
        let (s, c) = fastmath::sin_cos_in_range(*x);
        *sc = [s, c];
    }
    for (x, sc) in theta.iter().zip(trig.iter_mut()) {
        if !(x.abs() <= 1e5) {
            let (s, c) = fastmath::sin_cos(*x);
            *sc = [s, c];
        }
    }
}

gas_model::fma_dispatch!(fn predict_step via predict_step_fma = predict_step_generic(
    particles: &mut [[f64; SOURCE_TERM_COUNT]],
    trig: &mut [[f64; 2]],
    cosines: &[f32],
    sines: &[f32],
    rw: &crate::config::RandomWalk,
    prior: &PriorRanges,
));

/// Eq 3's products for one chunk: w · e^{ll − shift}, exactly 0 below e^−708 (as `f64::exp`
/// would give; fastmath's exp clamps there).
#[inline(always)]
fn reweight_chunk_generic(new: &mut [f64], weights: &[f64], log_likelihood: &[f64], shift: f64) {
    for ((n, w), ll) in new.iter_mut().zip(weights).zip(log_likelihood) {
        let x = ll - shift;
        *n = if x < -708.0 { 0.0 } else { w * fastmath::exp(x) };
    }
}

gas_model::fma_dispatch!(fn reweight_chunk via reweight_chunk_fma = reweight_chunk_generic(new: &mut [f64], weights: &[f64], log_likelihood: &[f64], shift: f64));

/// Draws one particle from the uniform prior.
fn sample_prior(prior: &PriorRanges, rng: &mut ChaCha8Rng) -> [f64; SOURCE_TERM_COUNT] {
    let mut a = [0.0; SOURCE_TERM_COUNT];
    for i in 0..SOURCE_TERM_COUNT {
        let u: f64 = rng.gen();
        a[i] = prior.lower[i] + u * (prior.upper[i] - prior.lower[i]);
    }
    a
}

/// Folds `v` into [lo, hi] by reflection at the bounds (the uniform prior stays stationary under
/// a reflected random walk; clamping would pile particles onto the exact bound).
pub fn reflect(v: f64, lo: f64, hi: f64) -> f64 {
    let w = hi - lo;
    if !(w > 0.0) {
        return lo;
    }
    if v >= lo && v <= hi {
        return v;
    }
    let t = (v - lo).rem_euclid(2.0 * w);
    let folded = if t <= w { lo + t } else { lo + 2.0 * w - t };
    folded.clamp(lo, hi)
}

/// Wraps θ into [lo, lo + 2π).
fn wrap_angle(v: f64, lo: f64) -> f64 {
    let t = (v - lo).rem_euclid(std::f64::consts::TAU);
    lo + if t >= std::f64::consts::TAU { 0.0 } else { t }
}

/// NaN (a likelihood that could not be evaluated) counts as impossible.
fn finite_or_neg_infinity(v: f64) -> f64 {
    if v.is_nan() || v == f64::INFINITY {
        f64::NEG_INFINITY
    } else {
        v
    }
}

/// Normalized weights ∝ exp(step · ll) (shifted by the maximum); `None` if no particle has a
/// finite log-likelihood.
fn tempered_weights(ll: &[f64], step: f64) -> Option<Vec<f64>> {
    let best = ll.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !best.is_finite() {
        return None;
    }
    let mut w: Vec<f64> = ll.iter().map(|&l| if l == f64::NEG_INFINITY { 0.0 } else { (step * (l - best)).exp() }).collect();
    let total: f64 = w.iter().sum();
    if !(total.is_finite() && total > 0.0) {
        return None;
    }
    for x in &mut w {
        *x /= total;
    }
    Some(w)
}

/// The largest tempering increment δ ≤ `remaining` whose weights ∝ exp(δ · ll) keep an effective
/// sample size of at least `target_ess` (bisection, 50 halvings: δ to 10⁻¹⁵ of `remaining`).
fn tempering_step(ll: &[f64], remaining: f64, target_ess: f64) -> f64 {
    let ess = |step: f64| tempered_weights(ll, step).map_or(0.0, |w| resample::effective_sample_size(&w));
    if ess(remaining) >= target_ess {
        return remaining;
    }
    let (mut lo, mut hi) = (0.0, remaining);
    for _ in 0..50 {
        let mid = 0.5 * (lo + hi);
        if ess(mid) >= target_ess {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    // never stall: at least a small step, even when one particle dominates at any δ > 0
    lo.max(remaining * 1e-3)
}

impl ParticleFilter {
    /// A filter with n_p particles drawn from the uniform prior.
    pub fn new(config: Config, seed: u64) -> Result<Self, ConfigError> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = config.particle_count;
        let particles: Vec<_> = (0..n).map(|_| sample_prior(&config.prior, &mut rng)).collect();
        let mut filter = Self {
            config,
            rng,
            particles,
            weights: vec![1.0 / n as f64; n],
            last_log_likelihood: vec![0.0; n],
            max_observation: None,
            location_term_applied: None,
            sources: [SourceState::default(); SOURCE_COUNT],
            queue: Vec::with_capacity(MAX_QUEUED_OBSERVATIONS),
            counters: Counters::default(),
            last_update_stamp_ns: None,
            last_share_sent_ns: None,
            last_mle: None,
            lle_indices: Vec::new(),
            trig: Vec::new(),
            evidence: std::collections::VecDeque::new(),
        };
        filter.trig = sin_cos_theta(&filter.particles);
        filter.select_lles();
        Ok(filter)
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The particles α^i (n_p × 8).
    pub fn particles(&self) -> &[[f64; SOURCE_TERM_COUNT]] {
        &self.particles
    }

    /// The normalized weights w^i.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// The running counters.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// Observations waiting for the next update.
    pub fn queued(&self) -> usize {
        self.queue.len()
    }

    /// Indices of the LLE particles (eq 6): slot j is replaced by agent j's MLE (eq 14).
    pub fn lle_indices(&self) -> &[usize] {
        &self.lle_indices
    }

    /// The observations a collapsed belief would be rebuilt from, oldest first.
    pub fn evidence(&self) -> impl ExactSizeIterator<Item = &PreparedObservation> {
        self.evidence.iter()
    }

    /// Location χ and value of the maximum observation so far, among those that count at least one
    /// encounter (`value > count_dead_band`); `None` until the first detection.
    pub fn max_observation(&self) -> Option<(f64, [f64; 3])> {
        self.max_observation
    }

    /// `now_ns` of the last update that folded observations.
    pub fn last_update_stamp_ns(&self) -> Option<u64> {
        self.last_update_stamp_ns
    }

    fn reject(&mut self, reason: RejectReason) -> RejectReason {
        self.counters.rejected[reason as usize] += 1;
        tracing::debug!(?reason, "observation rejected");
        reason
    }

    /// Validates and queues an observation for the next update. Duplicates (same agent, sensor,
    /// seq: also out of order or replayed) are counted once; late ones (stamped before the last
    /// update) are accepted: the source is static, so the order of evidence does not matter.
    pub fn push_observation(&mut self, obs: Observation) -> Result<(), RejectReason> {
        if let Err(reason) = observation::validate(&obs, &self.config) {
            return Err(self.reject(reason));
        }
        let source = obs.agent_id as usize * observation::SENSOR_KIND_COUNT + obs.sensor.index();
        if let Err(reason) = self.sources[source].window.check(obs.seq) {
            return Err(self.reject(reason));
        }
        if self.queue.len() >= MAX_QUEUED_OBSERVATIONS {
            return Err(self.reject(RejectReason::QueueFull));
        }
        if let Err(reason) = self.sources[source].window.accept(obs.seq) {
            return Err(self.reject(reason));
        }
        self.queue.push(obs);
        self.counters.accepted += 1;
        Ok(())
    }

    /// The value compared with the count model: raw with eq 11, compensated without.
    fn observed_value(&self, obs: &Observation) -> f64 {
        if self.config.sensor_dynamics {
            obs.raw_value
        } else {
            obs.compensated_value
        }
    }

    /// Folds every queued observation as one batch (eq 12, 3, 13, 7). `None` when nothing was
    /// queued (or everything was rejected at the update). Runs inside the rayon pool
    /// (`rayon::scope`), so its parallel steps are not each handed over from the caller's thread.
    pub fn update(&mut self, now_ns: u64) -> Option<UpdateOutput> {
        rayon::scope(|_| self.update_in_pool(now_ns))
    }

    fn update_in_pool(&mut self, now_ns: u64) -> Option<UpdateOutput> {
        let mut batch = std::mem::take(&mut self.queue);
        self.queue = Vec::with_capacity(MAX_QUEUED_OBSERVATIONS);
        // Arrival order must not matter: fold in (agent, sensor, seq) order.
        batch.sort_by_key(|o| (o.agent_id, o.sensor.index(), o.seq));
        let future_limit = now_ns.saturating_add((self.config.future_tolerance_s * 1e9) as u64);
        let mut rejected = 0;
        batch.retain(|o| {
            let keep = o.stamp_ns <= future_limit;
            if !keep {
                rejected += 1;
            }
            keep
        });
        self.counters.rejected[RejectReason::FromFuture as usize] += rejected;
        if batch.is_empty() {
            return None;
        }

        let prepared = self.prepare_batch(&batch);
        self.remember(&prepared);
        self.counters.folded += batch.len() as u64;
        self.counters.updates += 1;

        let (chi_now, chi_previous) = match self.config.location_term_mode {
            LocationTermMode::EveryUpdate => (self.max_observation.map(|m| m.1), None),
            LocationTermMode::Single => (self.max_observation.map(|m| m.1), self.location_term_applied),
        };
        // sin/cos θ of every particle, once per update: the likelihood, the estimate and the
        // prediction all use the θ the particles hold now (resampling permutes them along).
        let mut trig = std::mem::take(&mut self.trig);
        if trig.len() != self.particles.len() {
            trig = sin_cos_theta(&self.particles);
        }
        let log_likelihood = self.log_likelihoods(&prepared, chi_now, chi_previous, &trig);
        let best = log_likelihood.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let collapsed = !best.is_finite() || best / (prepared.len() as f64) < self.config.collapse_log_likelihood_per_observation;
        let mut reset = false;
        if collapsed || !self.reweight(&log_likelihood) {
            trig = self.rebuild_from_evidence();
            reset = true;
        } else {
            self.last_log_likelihood = log_likelihood;
        }
        self.location_term_applied = chi_now;

        let estimate = self.estimate(now_ns, batch.len() as u64, &trig);
        self.last_mle = Some(estimate.mle);
        let resampled = estimate.effective_sample_size <= self.config.ess_threshold_fraction * self.particles.len() as f64;
        if resampled {
            self.resample(&mut trig);
        }
        self.predict(&mut trig, now_ns);
        self.trig = trig;
        self.select_lles();
        self.last_update_stamp_ns = Some(now_ns);
        Some(UpdateOutput { estimate, resampled, reset, rejected })
    }

    /// Prepares a sorted batch: χ, eq 11 predecessors, counts.
    fn prepare_batch(&mut self, batch: &[Observation]) -> Vec<PreparedObservation> {
        let mut prepared = Vec::with_capacity(batch.len());
        for obs in batch {
            let sensor = *self.config.sensor(obs.sensor);
            let sample_rate_hz = if obs.sample_rate_hz > 0.0 { obs.sample_rate_hz } else { sensor.sample_rate_hz };
            let value = self.observed_value(obs);
            // χ is where the largest *detection* was: a reading inside the dead band counts as 0
            // encounters, and its sign is sensor noise. Taking it would put χ wherever clean-air
            // noise first peaked (the start corner), and the γ term would pull the belief there.
            let detected = value - self.config.count_dead_band > 0.0;
            if detected && self.max_observation.is_none_or(|(max, _)| value > max) {
                tracing::debug!(value, position_m = ?obs.position_m, agent = obs.agent_id, stamp_ns = obs.stamp_ns, "new maximum observation χ");
                self.max_observation = Some((value, obs.position_m));
            }
            let source = &mut self.sources[obs.agent_id as usize * observation::SENSOR_KIND_COUNT + obs.sensor.index()];
            let in_sequence = source.has_last == 0 || obs.seq > source.last_seq;
            let p = if self.config.sensor_dynamics {
                if source.has_last == 1 && in_sequence {
                    let dt_s = obs.stamp_ns.saturating_sub(source.last_stamp_ns) as f64 * 1e-9;
                    let lag = LagTerm::new(&sensor.lag, source.last_raw_value, dt_s);
                    PreparedObservation::new(obs.position_m, obs.raw_value - self.config.count_dead_band, sample_rate_hz, Some(lag))
                } else {
                    // No known predecessor (first sample of the source, or one that arrived after
                    // a newer one): eq 11 cannot be applied, use the compensated value lag-free.
                    PreparedObservation::new(obs.position_m, obs.compensated_value - self.config.count_dead_band, sample_rate_hz, None)
                }
            } else {
                PreparedObservation::new(obs.position_m, obs.compensated_value - self.config.count_dead_band, sample_rate_hz, None)
            };
            if in_sequence {
                source.has_last = 1;
                source.last_seq = obs.seq;
                source.last_stamp_ns = obs.stamp_ns;
                source.last_raw_value = obs.raw_value;
            }
            prepared.push(p);
        }
        prepared
    }

    /// Appends a folded batch to the evidence window, dropping the oldest beyond its length.
    fn remember(&mut self, prepared: &[PreparedObservation]) {
        let keep = self.config.recovery.window_observations;
        self.evidence.extend(prepared.iter().copied());
        let excess = self.evidence.len().saturating_sub(keep);
        self.evidence.drain(..excess);
    }

    /// Eq 12 in log space for the filter's particles (see [`Self::log_likelihoods_of`]).
    fn log_likelihoods(
        &self,
        prepared: &[PreparedObservation],
        chi_now: Option<[f64; 3]>,
        chi_previous: Option<[f64; 3]>,
        trig: &[[f64; 2]],
    ) -> Vec<f64> {
        self.log_likelihoods_of(&self.particles, trig, prepared, chi_now, chi_previous)
    }

    /// Eq 12 in log space per particle, computed in parallel, one independent term per particle:
    /// the count terms of `prepared`, plus the Gaussian on `chi_now`, minus the one on
    /// `chi_previous`.
    fn log_likelihoods_of(
        &self,
        particles: &[[f64; SOURCE_TERM_COUNT]],
        trig: &[[f64; 2]],
        prepared: &[PreparedObservation],
        chi_now: Option<[f64; 3]>,
        chi_previous: Option<[f64; 3]>,
    ) -> Vec<f64> {
        let plume = self.config.plume;
        let count_model = self.config.count_model;
        let min = self.config.min_expected_count;
        let ln_min = min.ln();
        let std = self.config.max_location_std_m;
        let norm = likelihood::location_normalization(&std);
        let mut out = vec![0.0; particles.len()];
        out.par_chunks_mut(PARALLEL_CHUNK).zip(particles.par_chunks(PARALLEL_CHUNK).zip(trig.par_chunks(PARALLEL_CHUNK))).for_each(
            |(out, (particles, trig))| {
                let columns = likelihood::ParticleColumns::new(particles, trig);
                likelihood::count_log_likelihood_columns(&plume, &columns, prepared, count_model, min, ln_min, out);
                for (o, alpha) in out.iter_mut().zip(particles) {
                    let mut ll = *o;
                    if let Some(chi) = chi_now {
                        ll += likelihood::location_log_likelihood_normalized(&chi, alpha, &std, norm);
                    }
                    if let Some(chi) = chi_previous {
                        ll -= likelihood::location_log_likelihood_normalized(&chi, alpha, &std, norm);
                    }
                    *o = ll;
                }
            },
        );
        out
    }

    /// Eq 3: w ∝ w · exp(ll − max ll), normalized. Returns false (weights untouched) if the
    /// result is not a usable distribution.
    fn reweight(&mut self, log_likelihood: &[f64]) -> bool {
        // shift by the best log-likelihood among particles that still carry weight
        let mut shift = f64::NEG_INFINITY;
        for (w, ll) in self.weights.iter().zip(log_likelihood) {
            if *w > 0.0 && *ll > shift {
                shift = *ll;
            }
        }
        if !shift.is_finite() {
            return false;
        }
        let mut new = vec![0.0; self.weights.len()];
        new.par_chunks_mut(PARALLEL_CHUNK)
            .zip(self.weights.par_chunks(PARALLEL_CHUNK).zip(log_likelihood.par_chunks(PARALLEL_CHUNK)))
            .for_each(|(n, (w, ll))| reweight_chunk(n, w, ll, shift));
        let mut total: f64 = new.iter().sum();
        if !(total.is_finite() && total > 0.0 && total >= f64::MIN_POSITIVE) {
            // The weights and the likelihood disagree so much that the product underflows:
            // redo it in log space (ln w + ll, shifted by its maximum).
            let lw: Vec<f64> = self.weights.iter().zip(log_likelihood).map(|(w, ll)| w.ln() + ll).collect();
            let m = lw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            if !m.is_finite() {
                return false;
            }
            for (n, l) in new.iter_mut().zip(&lw) {
                *n = (l - m).exp();
            }
            total = new.iter().sum();
            if !(total.is_finite() && total > 0.0) {
                return false;
            }
        }
        let inv = 1.0 / total;
        for n in &mut new {
            *n *= inv;
        }
        self.weights = new;
        true
    }

    /// No particle explains the batch (finite support, or a wrong belief): start again from the
    /// prior, with the source position drawn around χ (the maximum observation so far) with
    /// std γ, reflected into the prior, and bring the particles to the posterior of the evidence
    /// window (which holds this batch) by progressive correction with resample-move
    /// (`config::Recovery`). The Gaussian on χ is the proposal, so it cancels in the importance
    /// weights of the first stage; the Metropolis moves target prior × N(χ) × likelihood^φ. If no
    /// particle gives a finite likelihood the weights stay uniform.
    /// Returns sin/cos θ of the new particles.
    fn rebuild_from_evidence(&mut self) -> Vec<[f64; 2]> {
        self.counters.resets += 1;
        let prior = self.config.prior;
        let std = self.config.max_location_std_m;
        let chi = self.max_observation.map(|m| m.1);
        let n = self.particles.len();
        for i in 0..n {
            let mut a = sample_prior(&prior, &mut self.rng);
            if let Some(chi) = chi {
                for j in 0..3 {
                    let z: f64 = self.rng.sample(StandardNormal);
                    a[j] = reflect(chi[j] + std[j] * z, prior.lower[j], prior.upper[j]);
                }
            }
            self.particles[i] = a;
        }
        let window: Vec<PreparedObservation> = self.evidence.iter().copied().collect();
        let mut trig = sin_cos_theta(&self.particles);
        let mut ll: Vec<f64> = self.log_likelihoods(&window, None, None, &trig).into_iter().map(finite_or_neg_infinity).collect();
        let recovery = self.config.recovery;
        let target_ess = 0.5 * n as f64;
        let mut phi = 0.0;
        let mut stages = 0;
        let mut scale = 0.5;
        let mut accepted_share = 0.0;
        loop {
            stages += 1;
            let last = stages >= recovery.max_stages;
            let step = if last { 1.0 - phi } else { tempering_step(&ll, 1.0 - phi, target_ess) };
            phi = if step >= 1.0 - phi { 1.0 } else { phi + step };
            let Some(weights) = tempered_weights(&ll, step) else {
                self.weights = vec![1.0 / n as f64; n];
                self.last_log_likelihood = vec![0.0; n];
                tracing::warn!(resets = self.counters.resets, "no particle explains the evidence window: belief reset to the prior");
                return trig;
            };
            self.weights = weights;
            if phi >= 1.0 {
                break;
            }
            let mut ancestors = vec![0; n];
            resample::systematic_resample(&self.weights, &mut ancestors, &mut self.rng);
            self.particles = ancestors.iter().map(|&a| self.particles[a]).collect();
            ll = ancestors.iter().map(|&a| ll[a]).collect();
            trig = ancestors.iter().map(|&a| trig[a]).collect();
            self.weights = vec![1.0 / n as f64; n];
            for _ in 0..recovery.moves_per_stage {
                accepted_share = self.metropolis_move(&window, chi, phi, scale, &mut ll, &mut trig);
                // keep the acceptance near the usual 0.2–0.5: smaller steps when few are taken
                if accepted_share < 0.15 {
                    scale *= 0.5;
                } else if accepted_share > 0.5 {
                    scale = (scale * 1.5).min(2.0);
                }
            }
        }
        tracing::warn!(
            resets = self.counters.resets,
            window = window.len(),
            stages,
            accepted_share,
            "no particle explained the observations: belief rebuilt from the evidence window"
        );
        self.last_log_likelihood = ll;
        trig
    }

    /// One random-walk Metropolis step of every particle on prior × N(χ) × likelihood^φ of
    /// `window`: a Gaussian step of `scale` times each term's spread over the particles (θ
    /// wraps on the full circle; a step outside the uniform prior is refused). The proposals
    /// and acceptance draws come in particle order from the filter's generator; the likelihoods
    /// are computed in parallel. Returns the share of steps taken.
    fn metropolis_move(
        &mut self,
        window: &[PreparedObservation],
        chi: Option<[f64; 3]>,
        phi: f64,
        scale: f64,
        ll: &mut [f64],
        trig: &mut [[f64; 2]],
    ) -> f64 {
        let prior = self.config.prior;
        let circular = prior.wind_direction_is_circular();
        let step = self.spread(trig).map(|s| scale * s);
        let mut proposals = self.particles.clone();
        for p in &mut proposals {
            for j in 0..SOURCE_TERM_COUNT {
                let z: f64 = self.rng.sample(StandardNormal);
                p[j] += step[j] * z;
            }
            if circular {
                p[5] = wrap_angle(p[5], prior.lower[5]);
            }
        }
        let proposal_trig = sin_cos_theta(&proposals);
        let proposal_ll = self.log_likelihoods_of(&proposals, &proposal_trig, window, None, None);
        let location_std = self.config.max_location_std_m;
        let norm = likelihood::location_normalization(&location_std);
        let location = |a: &[f64; SOURCE_TERM_COUNT]| {
            chi.map_or(0.0, |chi| likelihood::location_log_likelihood_normalized(&chi, a, &location_std, norm))
        };
        let mut accepted = 0usize;
        for i in 0..proposals.len() {
            let u: f64 = self.rng.gen();
            let candidate = finite_or_neg_infinity(proposal_ll[i]);
            if !prior.contains(&proposals[i]) || candidate == f64::NEG_INFINITY {
                continue;
            }
            let log_ratio = if ll[i] == f64::NEG_INFINITY {
                f64::INFINITY
            } else {
                phi * (candidate - ll[i]) + location(&proposals[i]) - location(&self.particles[i])
            };
            if u.ln() < log_ratio {
                self.particles[i] = proposals[i];
                trig[i] = proposal_trig[i];
                ll[i] = candidate;
                accepted += 1;
            }
        }
        accepted as f64 / proposals.len().max(1) as f64
    }

    /// Each term's spread over the (equally weighted) particles: the standard deviation, θ's
    /// circular one (√(−2 ln R̄), at most π) on the full circle; never below 10⁻⁶ of the prior's
    /// width, so a cloud of copies can still move.
    fn spread(&self, trig: &[[f64; 2]]) -> [f64; SOURCE_TERM_COUNT] {
        let prior = self.config.prior;
        let n = self.particles.len().max(1) as f64;
        let mut mean = [0.0; SOURCE_TERM_COUNT];
        for a in &self.particles {
            for j in 0..SOURCE_TERM_COUNT {
                mean[j] += a[j] / n;
            }
        }
        let mut var = [0.0; SOURCE_TERM_COUNT];
        for a in &self.particles {
            for j in 0..SOURCE_TERM_COUNT {
                let d = a[j] - mean[j];
                var[j] += d * d / n;
            }
        }
        let mut spread = var.map(f64::sqrt);
        if prior.wind_direction_is_circular() {
            let (s, c) = trig.iter().fold((0.0, 0.0), |(s, c), t| (s + t[0] / n, c + t[1] / n));
            let resultant = (s * s + c * c).sqrt().min(1.0);
            spread[5] =
                if resultant > 0.0 { (-2.0 * resultant.ln()).max(0.0).sqrt().min(std::f64::consts::PI) } else { std::f64::consts::PI };
        }
        for j in 0..SOURCE_TERM_COUNT {
            spread[j] = spread[j].max(1e-6 * (prior.upper[j] - prior.lower[j]));
        }
        spread
    }

    /// Eq 4 mean, per-term std, eq 5 MLE, eq 13 ESS, all summed in index order.
    fn estimate(&self, now_ns: u64, observation_count: u64, trig: &[[f64; 2]]) -> Estimate {
        let circular = self.config.prior.wind_direction_is_circular();
        let mut mean = [0.0; SOURCE_TERM_COUNT];
        let (mut sin_sum, mut cos_sum) = (0.0, 0.0);
        let mut best = 0;
        for (i, ((a, &w), &[s, c])) in self.particles.iter().zip(&self.weights).zip(trig).enumerate() {
            for j in 0..SOURCE_TERM_COUNT {
                mean[j] += w * a[j];
            }
            sin_sum += w * s;
            cos_sum += w * c;
            if w > self.weights[best] {
                best = i;
            }
        }
        let mut var = [0.0; SOURCE_TERM_COUNT];
        for (a, &w) in self.particles.iter().zip(&self.weights) {
            for j in 0..SOURCE_TERM_COUNT {
                let d = a[j] - mean[j];
                var[j] += w * d * d;
            }
        }
        let mut std = var.map(|v| v.max(0.0).sqrt());
        if circular {
            mean[5] = wrap_angle(sin_sum.atan2(cos_sum), self.config.prior.lower[5]);
            let resultant = (sin_sum * sin_sum + cos_sum * cos_sum).sqrt().min(1.0);
            std[5] = if resultant > 0.0 { (-2.0 * resultant.ln()).max(0.0).sqrt() } else { f64::INFINITY };
        }
        Estimate {
            stamp_ns: now_ns,
            mean,
            std,
            mle: self.particles[best],
            effective_sample_size: resample::effective_sample_size(&self.weights),
            update_count: self.counters.updates,
            observation_count,
        }
    }

    /// Systematic resampling; the weights become uniform (`trig` follows the particles).
    fn resample(&mut self, trig: &mut Vec<[f64; 2]>) {
        let n = self.particles.len();
        let mut ancestors = vec![0; n];
        resample::systematic_resample(&self.weights, &mut ancestors, &mut self.rng);
        self.particles = ancestors.iter().map(|&a| self.particles[a]).collect();
        self.last_log_likelihood = ancestors.iter().map(|&a| self.last_log_likelihood[a]).collect();
        *trig = ancestors.iter().map(|&a| trig[a]).collect();
        self.weights = vec![1.0 / n as f64; n];
        self.counters.resamples += 1;
    }

    /// Eq 7 prediction: a Gaussian random walk whose x/y covariance is rotated by each particle's
    /// own θ (along-wind σ_xs, cross-wind σ_ys), then folded back into the prior support
    /// (reflection; θ wraps when the prior is the full circle).
    /// `trig`: sin/cos of each particle's θ before the step, replaced by those after it.
    ///
    /// Runs in parallel over fixed chunks of `PREDICT_CHUNK` particles, each drawing from its own
    /// ChaCha8 stream of the filter's key ([`prediction_stream`]: the update count and the chunk
    /// index), so the draws do not depend on the number of threads, and a restored filter (same
    /// key, same update count) draws the same numbers. With a walk per interval the σ scale
    /// with the time since the previous update ([`crate::config::RandomWalk::factor_for`]).
    fn predict(&mut self, trig: &mut [[f64; 2]], now_ns: u64) {
        let elapsed_s = self.last_update_stamp_ns.map(|last| now_ns.saturating_sub(last) as f64 * 1e-9);
        let walk = self.config.random_walk;
        let rw = walk.scaled(walk.factor_for(elapsed_s));
        let prior = self.config.prior;
        let key = self.rng.get_seed();
        let update = self.counters.updates;
        self.particles.par_chunks_mut(PREDICT_CHUNK).zip(trig.par_chunks_mut(PREDICT_CHUNK)).enumerate().for_each(
            |(chunk, (particles, trig))| {
                let mut rng = ChaCha8Rng::from_seed(key);
                rng.set_stream(prediction_stream(update, chunk));
                predict_chunk(particles, trig, &mut rng, &rw, &prior);
            },
        );
    }

    /// Eq 6: the MAX_AGENTS lowest-weight particles, ties (e.g. after resampling) broken by the
    /// lowest log-likelihood of this update, then by index.
    fn select_lles(&mut self) {
        let count = MAX_AGENTS.min(self.particles.len());
        let key = |i: usize| (self.weights[i], self.last_log_likelihood[i], i);
        let less = |a: (f64, f64, usize), b: (f64, f64, usize)| a.0 < b.0 || (a.0 == b.0 && (a.1 < b.1 || (a.1 == b.1 && a.2 < b.2)));
        let mut chosen: Vec<usize> = Vec::with_capacity(count + 1);
        for i in 0..self.particles.len() {
            let k = key(i);
            if chosen.len() == count && !less(k, key(chosen[count - 1])) {
                continue;
            }
            let pos = chosen.iter().position(|&c| less(k, key(c))).unwrap_or(chosen.len());
            chosen.insert(pos, i);
            chosen.truncate(count);
        }
        self.lle_indices = chosen;
    }

    /// Eq 14: replaces the `from_agent`-th LLE by the MLE particle received from that robot.
    /// The shared particle takes weight 1/n_p (then all weights are renormalized): keeping the
    /// LLE's near-zero weight would make the share vanish at the next resampling.
    pub fn apply_mle_share(&mut self, from_agent: u32, particle: [f64; SOURCE_TERM_COUNT]) -> Result<(), ShareError> {
        let result = self.try_apply_share(from_agent, particle);
        match result {
            Ok(()) => self.counters.shares_applied += 1,
            Err(_) => self.counters.shares_rejected += 1,
        }
        result
    }

    fn try_apply_share(&mut self, from_agent: u32, particle: [f64; SOURCE_TERM_COUNT]) -> Result<(), ShareError> {
        if from_agent == self.config.agent_id {
            return Err(ShareError::OwnAgent);
        }
        if from_agent as usize >= MAX_AGENTS {
            return Err(ShareError::UnknownAgent);
        }
        if !self.config.prior.contains(&particle) {
            return Err(ShareError::OutsidePrior);
        }
        let slot = *self.lle_indices.get(from_agent as usize).ok_or(ShareError::NoSlot)?;
        let mut p = particle;
        if self.config.prior.wind_direction_is_circular() {
            p[5] = wrap_angle(p[5], self.config.prior.lower[5]);
        }
        self.particles[slot] = p;
        if let Some(sc) = self.trig.get_mut(slot) {
            let (s, c) = fastmath::sin_cos(p[5]);
            *sc = [s, c];
        }
        self.weights[slot] = 1.0 / self.particles.len() as f64;
        let total: f64 = self.weights.iter().sum();
        for w in &mut self.weights {
            *w /= total;
        }
        Ok(())
    }

    /// This robot's MLE (eq 5 of the last update) to publish, at most once per
    /// `mle_share_min_interval_s`; `None` before the first update or while rate-limited.
    pub fn outgoing_mle(&mut self, now_ns: u64) -> Option<[f64; SOURCE_TERM_COUNT]> {
        let mle = self.last_mle?;
        let interval_ns = (self.config.mle_share_min_interval_s * 1e9) as u64;
        if let Some(last) = self.last_share_sent_ns {
            if now_ns < last.saturating_add(interval_ns) {
                return None;
            }
        }
        self.last_share_sent_ns = Some(now_ns);
        self.counters.shares_sent += 1;
        Some(mle)
    }

    /// Weighted k-means++ compression n_p → n_cp for the planner
    /// ([`kmeans::weighted_kmeans_fast`]: single-precision distances, at most
    /// `kmeans_iterations` Lloyd passes, stopped early by `kmeans_tolerance`). Draws from the
    /// filter's ChaCha8 key on a stream of its own (1 + update count), so clustering is a pure
    /// function of the filter state and calling it (or not) never changes the belief.
    ///
    /// Runs inside the rayon pool (`rayon::scope`): called from a thread outside it (the
    /// stage's), each of the clustering's ~110 parallel steps would otherwise be handed to the
    /// pool and waited for separately.
    pub fn clustered_belief(&self) -> ClusteredBelief {
        rayon::scope(|_| {
            kmeans::weighted_kmeans_fast(
                &self.particles,
                &self.weights,
                self.config.cluster_count,
                self.config.kmeans_iterations,
                self.config.kmeans_tolerance,
                &self.config.prior,
                self.config.cluster_features,
                &mut self.clustering_rng(),
            )
        })
    }

    /// The reference clustering ([`kmeans::weighted_kmeans_reference`]: double precision, exact
    /// k-means++ inversion, `reference_iterations` Lloyd passes unless nothing changes) with the
    /// same RNG stream as [`clustered_belief`](Self::clustered_belief): the yardstick of its
    /// quality tests and benchmarks.
    pub fn clustered_belief_reference(&self, reference_iterations: usize) -> ClusteredBelief {
        kmeans::weighted_kmeans_reference(
            &self.particles,
            &self.weights,
            self.config.cluster_count,
            reference_iterations,
            &self.config.prior,
            self.config.cluster_features,
            &mut self.clustering_rng(),
        )
    }

    fn clustering_rng(&self) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::from_seed(self.rng.get_seed());
        rng.set_stream(1 + self.counters.updates);
        rng
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// The inlined fast path gives the bits of `wrap_angle`, in range and out.
        #[test]
        fn fast_wrap_is_the_reference_function(v in -20.0f64..25.0, lo in -5.0f64..5.0) {
            prop_assert_eq!(wrap_angle_fast(v, lo).to_bits(), wrap_angle(v, lo).to_bits());
        }
    }

    #[test]
    fn fast_wrap_edge_cases() {
        let tau = std::f64::consts::TAU;
        for (v, lo) in
            [(0.0, 0.0), (-0.0, 0.0), (tau, 0.0), (-1e-300, 0.0), (tau - 1e-16, 0.0), (-3.0, -std::f64::consts::PI), (f64::NAN, 0.0)]
        {
            assert_eq!(wrap_angle_fast(v, lo).to_bits(), wrap_angle(v, lo).to_bits(), "{v} {lo}");
        }
    }

    /// The step as documented, one term at a time: rotate, `reflect` / `wrap_angle`,
    /// `fastmath::sin_cos`.
    fn reference_step(
        particles: &mut [[f64; SOURCE_TERM_COUNT]],
        trig: &mut [[f64; 2]],
        cosines: &[f32],
        sines: &[f32],
        rw: &crate::config::RandomWalk,
        prior: &PriorRanges,
    ) {
        let sigma = [rw.height_m, rw.rate, rw.wind_speed_m_s, rw.wind_direction_rad, rw.diffusivity_m2_s, rw.lifetime_s];
        for (i, (a, sc)) in particles.iter_mut().zip(trig.iter_mut()).enumerate() {
            let z: Vec<f64> = (0..8).map(|k| f64::from(if k % 2 == 0 { cosines[4 * i + k / 2] } else { sines[4 * i + k / 2] })).collect();
            let [s, c] = *sc;
            let (da, dc) = (rw.along_wind_m * z[0], rw.cross_wind_m * z[1]);
            a[0] = reflect(a[0] + c * da - s * dc, prior.lower[0], prior.upper[0]);
            a[1] = reflect(a[1] + s * da + c * dc, prior.lower[1], prior.upper[1]);
            for (k, sd) in sigma.iter().enumerate() {
                let j = k + 2;
                let v = a[j] + sd * z[j];
                a[j] = if j == 5 && prior.wind_direction_is_circular() {
                    wrap_angle(v, prior.lower[5])
                } else {
                    reflect(v, prior.lower[j], prior.upper[j])
                };
            }
            let (s, c) = fastmath::sin_cos(a[5]);
            *sc = [s, c];
        }
    }

    /// The branch-light step gives the reference step's bits, with particles inside, near and
    /// on the bounds and normals large enough to fold many of them, for a circular and a
    /// bounded θ prior.
    #[test]
    fn step_is_the_reference_step_bit_for_bit() {
        use rand::Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        for circular in [true, false] {
            let mut prior = PriorRanges::default();
            if !circular {
                prior.lower[5] = 1.0;
                prior.upper[5] = 2.0;
            }
            let rw = crate::config::RandomWalk { along_wind_m: 3.0, rate: 100.0, wind_direction_rad: 0.5, ..Default::default() };
            let n = PREDICT_BLOCK;
            let particles: Vec<[f64; SOURCE_TERM_COUNT]> = (0..n)
                .map(|i| {
                    let mut a = sample_prior(&prior, &mut rng);
                    if i % 3 == 0 {
                        a[i % 8] = if i % 2 == 0 { prior.lower[i % 8] } else { prior.upper[i % 8] };
                    }
                    a
                })
                .collect();
            let trig: Vec<[f64; 2]> = particles
                .iter()
                .map(|a| {
                    let (s, c) = fastmath::sin_cos(a[5]);
                    [s, c]
                })
                .collect();
            let cosines: Vec<f32> = (0..4 * n).map(|_| rng.gen_range(-6.0f32..6.0)).collect();
            let sines: Vec<f32> = (0..4 * n).map(|_| rng.gen_range(-6.0f32..6.0)).collect();
            // the Q steps (normal 3 of each particle) that leave [0, 1000]: the fold is exercised
            let folded = (0..n)
                .filter(|&i| {
                    let v = particles[i][3] + rw.rate * f64::from(sines[4 * i + 1]);
                    v < prior.lower[3] || v > prior.upper[3]
                })
                .count();
            assert!(folded > 0);
            let (mut p1, mut t1, mut p2, mut t2) = (particles.clone(), trig.clone(), particles, trig);
            predict_step(&mut p1, &mut t1, &cosines, &sines, &rw, &prior);
            reference_step(&mut p2, &mut t2, &cosines, &sines, &rw, &prior);
            for i in 0..n {
                for j in 0..8 {
                    assert_eq!(p1[i][j].to_bits(), p2[i][j].to_bits(), "particle {i} term {j}");
                }
                assert_eq!(t1[i].map(f64::to_bits), t2[i].map(f64::to_bits));
                assert!(prior.contains(&p1[i]));
            }
        }
    }

    /// The vectorizable kernel is `fastmath::sin_cos`, bit for bit, wherever it is used.
    #[test]
    fn sin_cos_in_range_is_fastmath_sin_cos() {
        use rand::Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for i in 0..300_000 {
            let x: f64 = match i % 3 {
                0 => rng.gen_range(-20.0..20.0),
                1 => rng.gen_range(-1e5..1e5),
                _ => rng.gen_range(0.0..std::f64::consts::TAU),
            };
            let (s, c) = fastmath::sin_cos_in_range(x);
            let (s0, c0) = fastmath::sin_cos(x);
            assert_eq!((s.to_bits(), c.to_bits()), (s0.to_bits(), c0.to_bits()), "{x}");
        }
        for x in
            [0.0, -0.0, std::f64::consts::FRAC_PI_4, std::f64::consts::FRAC_PI_2, std::f64::consts::PI, -std::f64::consts::PI, 1e5, -1e5]
        {
            let (s, c) = fastmath::sin_cos_in_range(x);
            let (s0, c0) = fastmath::sin_cos(x);
            assert_eq!((s.to_bits(), c.to_bits()), (s0.to_bits(), c0.to_bits()), "{x}");
        }
    }

    /// Eq 7: the displacement of particles started far from every bound has mean 0 and the
    /// covariance blockdiag(R(θ) diag(σ_along², σ_cross²) R(θ)ᵀ, σ_z², σ_Q², σ_v², σ_θ², σ_D², σ_τ²),
    /// every entry within 5 sampling standard errors √((Σ_ii Σ_jj + Σ_ij²)/N).
    #[test]
    fn prediction_covariance_is_the_rotated_covariance_of_eq7() {
        check_prediction_covariance(0.0, Some(7.0), 1.0);
    }

    /// A walk per interval: an update 4 intervals after the previous one has 4× eq 7's
    /// covariance; the first update (no previous one) has eq 7's.
    #[test]
    fn a_walk_per_interval_grows_its_covariance_with_the_time_since_the_last_update() {
        check_prediction_covariance(0.25, Some(1.0), 4.0);
        check_prediction_covariance(0.25, None, 1.0);
        let walk = crate::config::RandomWalk { per_interval_s: 0.25, ..Default::default() };
        assert_eq!(walk.factor_for(Some(0.25)), 1.0);
        assert_eq!(walk.factor_for(Some(0.0)), 0.0);
        assert_eq!(walk.factor_for(Some(f64::NAN)), 1.0);
        let per_update = crate::config::RandomWalk { per_interval_s: 0.0, ..Default::default() };
        assert_eq!(per_update.factor_for(Some(9.0)), 1.0);
    }

    /// The prediction of particles started far from every bound, `elapsed_s` after the previous
    /// update, against eq 7's covariance times `variance_factor`.
    fn check_prediction_covariance(per_interval_s: f64, elapsed_s: Option<f64>, variance_factor: f64) {
        let n = crate::MAX_PARTICLES;
        let mut config = Config { particle_count: n, ..Config::default() };
        config.random_walk.per_interval_s = per_interval_s;
        let rw = config.random_walk.scaled(variance_factor.sqrt());
        let mut filter = ParticleFilter::new(config, 3).expect("valid config");
        let now_ns = 100_000_000_000u64;
        filter.last_update_stamp_ns = elapsed_s.map(|dt| now_ns - (dt * 1e9) as u64);
        let theta = 1.0f64;
        let start = [25.0, 25.0, 1.5, 500.0, 5.0, theta, 1.2, 1.2];
        let (s, c) = theta.sin_cos();
        let (va, vc) = (rw.along_wind_m.powi(2), rw.cross_wind_m.powi(2));
        let mut want = [[0.0; 8]; 8];
        want[0][0] = c * c * va + s * s * vc;
        want[1][1] = s * s * va + c * c * vc;
        want[0][1] = s * c * (va - vc);
        want[1][0] = want[0][1];
        for (j, sd) in
            [rw.height_m, rw.rate, rw.wind_speed_m_s, rw.wind_direction_rad, rw.diffusivity_m2_s, rw.lifetime_s].iter().enumerate()
        {
            want[j + 2][j + 2] = sd * sd;
        }
        let mut sum = [0.0; 8];
        let mut cross = [[0.0; 8]; 8];
        let repetitions = 10;
        for rep in 0..repetitions {
            filter.particles = vec![start; n];
            let mut trig = vec![[s, c]; n];
            filter.counters.updates = rep;
            filter.predict(&mut trig, now_ns);
            for (a, sc) in filter.particles.iter().zip(&trig) {
                let (s_new, c_new) = a[5].sin_cos();
                assert!((sc[0] - s_new).abs() < 1e-15 && (sc[1] - c_new).abs() < 1e-15, "trig follows θ");
                let d: Vec<f64> = a.iter().zip(&start).map(|(x, x0)| x - x0).collect();
                for i in 0..8 {
                    sum[i] += d[i];
                    for j in 0..8 {
                        cross[i][j] += d[i] * d[j];
                    }
                }
            }
        }
        let samples = (n * repetitions as usize) as f64;
        for i in 0..8 {
            let mean = sum[i] / samples;
            assert!(mean.abs() < 5.0 * (want[i][i] / samples).sqrt(), "mean of term {i}: {mean}");
            for j in 0..8 {
                let got = cross[i][j] / samples - (sum[i] / samples) * (sum[j] / samples);
                let se = ((want[i][i] * want[j][j] + want[i][j] * want[i][j]) / samples).sqrt();
                assert!((got - want[i][j]).abs() < 5.0 * se, "cov[{i}][{j}] = {got:e}, eq 7 {:e} (se {se:e})", want[i][j]);
            }
        }
        // the rotation is visible: the x–y covariance is many standard errors from 0
        let se_xy = ((want[0][0] * want[1][1]) / samples).sqrt();
        assert!(want[0][1] > 50.0 * se_xy);
    }
}
