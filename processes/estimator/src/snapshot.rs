//! Restart without loss: everything needed to resume a filter bit-identically, in fixed-size
//! arrays (`#[repr(C)]`, no pointers, no padding) so it can travel in a zero-copy message.

use gas_model::SOURCE_TERM_COUNT;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::Config;
use crate::filter::{Counters, ParticleFilter, SourceState};
use crate::likelihood::{LagTerm, PreparedObservation};
use crate::observation::{self, Observation, SensorKind};
use crate::{MAX_AGENTS, MAX_EVIDENCE_OBSERVATIONS, MAX_PARTICLES, MAX_QUEUED_OBSERVATIONS, SOURCE_COUNT};

/// Layout version of `FilterSnapshot`.
pub const SNAPSHOT_VERSION: u64 = 2;

/// An `Observation` in fixed layout.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[repr(C)]
pub struct ObservationRecord {
    /// Agent id.
    pub agent_id: u32,
    /// `SensorKind` index.
    pub sensor: u32,
    /// Sequence number.
    pub seq: u64,
    /// Stamp (ns).
    pub stamp_ns: u64,
    /// Position (m).
    pub position_m: [f64; 3],
    /// Compensated value.
    pub compensated_value: f64,
    /// Raw value.
    pub raw_value: f64,
    /// f_s (Hz).
    pub sample_rate_hz: f64,
}

/// A `PreparedObservation` of the evidence window in fixed layout (every field as computed when
/// it was folded, so a rebuild after a restart uses the same bits).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[repr(C)]
pub struct EvidenceRecord {
    /// Sensor position (m).
    pub position_m: [f64; 3],
    /// ⌈z⌉.
    pub count: u64,
    /// ln ⌈z⌉!.
    pub ln_count_factorial: f64,
    /// 1 / f_s (s).
    pub sample_period_s: f64,
    /// ln(1 / f_s).
    pub ln_sample_period: f64,
    /// 1 if the eq 11 lag term below applies.
    pub lag_valid: u64,
    /// z_{k−1} of eq 11.
    pub lag_previous_output: f64,
    /// e^{−Δ/ε_rise}.
    pub lag_decay_rise: f64,
    /// e^{−Δ/ε_rec}.
    pub lag_decay_recovery: f64,
}

impl EvidenceRecord {
    /// The record of one prepared observation.
    pub fn from_prepared(p: &PreparedObservation) -> Self {
        let (lag_valid, lag) = p.lag.map_or((0, LagTerm { previous_output: 0.0, decay_rise: 0.0, decay_recovery: 0.0 }), |l| (1, l));
        Self {
            position_m: p.position_m,
            count: p.count,
            ln_count_factorial: p.ln_count_factorial,
            sample_period_s: p.sample_period_s,
            ln_sample_period: p.ln_sample_period,
            lag_valid,
            lag_previous_output: lag.previous_output,
            lag_decay_rise: lag.decay_rise,
            lag_decay_recovery: lag.decay_recovery,
        }
    }

    /// The prepared observation back, if every field is in range (the record may come from
    /// another process's memory).
    pub fn to_prepared(&self) -> Option<PreparedObservation> {
        let finite = self.position_m.iter().all(|v| v.is_finite())
            && self.ln_count_factorial.is_finite()
            && self.sample_period_s.is_finite()
            && self.sample_period_s > 0.0
            && self.ln_sample_period.is_finite();
        let lag = match self.lag_valid {
            0 => None,
            1 => {
                let decay_ok = |d: f64| (0.0..=1.0).contains(&d);
                if !(self.lag_previous_output.is_finite() && decay_ok(self.lag_decay_rise) && decay_ok(self.lag_decay_recovery)) {
                    return None;
                }
                Some(LagTerm {
                    previous_output: self.lag_previous_output,
                    decay_rise: self.lag_decay_rise,
                    decay_recovery: self.lag_decay_recovery,
                })
            }
            _ => return None,
        };
        finite.then_some(PreparedObservation {
            position_m: self.position_m,
            count: self.count,
            ln_count_factorial: self.ln_count_factorial,
            sample_period_s: self.sample_period_s,
            ln_sample_period: self.ln_sample_period,
            lag,
        })
    }
}

/// The complete filter state. About 1.5 MB at `MAX_PARTICLES`: allocate it on the heap
/// (`FilterSnapshot::boxed_zeroed`) or write into a loaned message (`ParticleFilter::snapshot_into`).
#[derive(Debug, Clone, Copy)]
#[repr(C)]
pub struct FilterSnapshot {
    /// `SNAPSHOT_VERSION`.
    pub version: u64,
    /// `Config::fingerprint` of the configuration the state belongs to.
    pub config_fingerprint: u64,
    /// n_p: the valid prefix of `particles` and `weights`.
    pub particle_count: u64,
    /// Particles α^i.
    pub particles: [[f64; SOURCE_TERM_COUNT]; MAX_PARTICLES],
    /// Normalized weights.
    pub weights: [f64; MAX_PARTICLES],
    /// ChaCha8 key.
    pub rng_seed: [u8; 32],
    /// ChaCha8 stream.
    pub rng_stream: u64,
    /// ChaCha8 word position (u128 as [low, high]).
    pub rng_word_pos: [u64; 2],
    /// 1 if a maximum observation exists.
    pub max_observation_valid: u64,
    /// Its value (encounters per sample).
    pub max_observation_value: f64,
    /// Its location χ (m).
    pub max_observation_position_m: [f64; 3],
    /// 1 if the weights carry a χ factor (`LocationTermMode::Single`).
    pub location_term_valid: u64,
    /// The χ the weights carry.
    pub location_term_position_m: [f64; 3],
    /// Per-(agent, sensor) dedup windows and eq 11 predecessors.
    pub sources: [SourceState; SOURCE_COUNT],
    /// Observations queued but not yet folded.
    pub queue_len: u64,
    /// The queue.
    pub queue: [ObservationRecord; MAX_QUEUED_OBSERVATIONS],
    /// Counters.
    pub counters: Counters,
    /// 1 if an update happened.
    pub last_update_valid: u64,
    /// Its `now_ns`.
    pub last_update_stamp_ns: u64,
    /// 1 if an MLE share was sent.
    pub last_share_valid: u64,
    /// When (ns).
    pub last_share_sent_ns: u64,
    /// 1 if an MLE exists.
    pub last_mle_valid: u64,
    /// The last update's MLE.
    pub last_mle: [f64; SOURCE_TERM_COUNT],
    /// Number of valid LLE indices.
    pub lle_count: u64,
    /// LLE particle indices (eq 6), slot j for agent j.
    pub lle_indices: [u64; MAX_AGENTS],
    /// Per-particle log-likelihood of the last update (LLE tie-break).
    pub last_log_likelihood: [f64; MAX_PARTICLES],
    /// Observations in the evidence window.
    pub evidence_len: u64,
    /// The evidence window, oldest first.
    pub evidence: [EvidenceRecord; MAX_EVIDENCE_OBSERVATIONS],
}

// No padding: the size is the sum of the field sizes.
const _: () = {
    use std::mem::size_of;
    let fields = 8 * 3
        + size_of::<[[f64; SOURCE_TERM_COUNT]; MAX_PARTICLES]>()
        + 8 * MAX_PARTICLES
        + 32
        + 8 * 3
        + 8 * 2
        + 8 * 3
        + 8
        + 8 * 3
        + size_of::<[SourceState; SOURCE_COUNT]>()
        + 8
        + size_of::<[ObservationRecord; MAX_QUEUED_OBSERVATIONS]>()
        + size_of::<Counters>()
        + 8 * 5
        + 8 * SOURCE_TERM_COUNT
        + 8
        + 8 * MAX_AGENTS
        + 8 * MAX_PARTICLES
        + 8
        + size_of::<[EvidenceRecord; MAX_EVIDENCE_OBSERVATIONS]>();
    assert!(size_of::<FilterSnapshot>() == fields);
    assert!(size_of::<EvidenceRecord>() == 88);
    assert!(size_of::<ObservationRecord>() == 72);
    assert!(size_of::<SourceState>() == 64);
    assert!(size_of::<Counters>() == 8 * (REJECTS + 8));
};
const REJECTS: usize = observation::REJECT_REASON_COUNT;

impl FilterSnapshot {
    /// An all-zero snapshot on the heap (never on the stack: it is about 1.5 MB).
    pub fn boxed_zeroed() -> Box<Self> {
        let layout = std::alloc::Layout::new::<Self>();
        // SAFETY: every field is an integer, a float or an array of them, or a struct of those
        // (`SourceState`, `Counters`, `ObservationRecord`, all `repr(C)`), for which all-zero
        // bytes are a valid value; the pointer comes from the global allocator with this
        // type's layout, which is what `Box::from_raw` requires.
        unsafe {
            let ptr = std::alloc::alloc_zeroed(layout) as *mut Self;
            if ptr.is_null() {
                std::alloc::handle_alloc_error(layout);
            }
            Box::from_raw(ptr)
        }
    }
}

/// Why a snapshot cannot be restored.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RestoreError {
    /// Unknown layout version.
    #[error("snapshot version {0} is not {SNAPSHOT_VERSION}")]
    Version(u64),
    /// The snapshot was taken under another configuration.
    #[error("snapshot belongs to another configuration")]
    ConfigMismatch,
    /// The configuration itself is invalid.
    #[error("invalid configuration: {0}")]
    Config(#[from] crate::config::ConfigError),
    /// A count or index is out of range.
    #[error("snapshot field {0} out of range")]
    OutOfRange(&'static str),
    /// Particles or weights are non-finite, negative or do not sum to 1.
    #[error("snapshot belief is not a distribution")]
    InvalidBelief,
}

impl ParticleFilter {
    /// Writes the complete state into `out` (e.g. a loaned message), in place.
    pub fn snapshot_into(&self, out: &mut FilterSnapshot) {
        let n = self.particles.len();
        out.version = SNAPSHOT_VERSION;
        out.config_fingerprint = self.config.fingerprint();
        out.particle_count = n as u64;
        out.particles[..n].copy_from_slice(&self.particles);
        out.particles[n..].fill([0.0; SOURCE_TERM_COUNT]);
        out.weights[..n].copy_from_slice(&self.weights);
        out.weights[n..].fill(0.0);
        out.last_log_likelihood[..n].copy_from_slice(&self.last_log_likelihood);
        out.last_log_likelihood[n..].fill(0.0);
        out.rng_seed = self.rng.get_seed();
        out.rng_stream = self.rng.get_stream();
        let pos = self.rng.get_word_pos();
        out.rng_word_pos = [pos as u64, (pos >> 64) as u64];
        (out.max_observation_valid, out.max_observation_value, out.max_observation_position_m) = match self.max_observation {
            Some((v, p)) => (1, v, p),
            None => (0, 0.0, [0.0; 3]),
        };
        (out.location_term_valid, out.location_term_position_m) = match self.location_term_applied {
            Some(p) => (1, p),
            None => (0, [0.0; 3]),
        };
        out.sources = self.sources;
        out.queue_len = self.queue.len() as u64;
        for (slot, obs) in out.queue.iter_mut().zip(self.queue.iter().map(Some).chain(std::iter::repeat(None))) {
            *slot = match obs {
                Some(o) => ObservationRecord {
                    agent_id: o.agent_id,
                    sensor: o.sensor.index() as u32,
                    seq: o.seq,
                    stamp_ns: o.stamp_ns,
                    position_m: o.position_m,
                    compensated_value: o.compensated_value,
                    raw_value: o.raw_value,
                    sample_rate_hz: o.sample_rate_hz,
                },
                None => ObservationRecord::default(),
            };
        }
        out.counters = self.counters;
        (out.last_update_valid, out.last_update_stamp_ns) = self.last_update_stamp_ns.map_or((0, 0), |s| (1, s));
        (out.last_share_valid, out.last_share_sent_ns) = self.last_share_sent_ns.map_or((0, 0), |s| (1, s));
        (out.last_mle_valid, out.last_mle) = self.last_mle.map_or((0, [0.0; SOURCE_TERM_COUNT]), |m| (1, m));
        out.lle_count = self.lle_indices.len() as u64;
        out.lle_indices = [0; MAX_AGENTS];
        for (slot, &i) in out.lle_indices.iter_mut().zip(&self.lle_indices) {
            *slot = i as u64;
        }
        out.evidence_len = self.evidence.len() as u64;
        for (slot, p) in out.evidence.iter_mut().zip(self.evidence.iter().map(Some).chain(std::iter::repeat(None))) {
            *slot = p.map_or_else(EvidenceRecord::default, EvidenceRecord::from_prepared);
        }
    }

    /// The complete state, on the heap.
    pub fn snapshot(&self) -> Box<FilterSnapshot> {
        let mut s = FilterSnapshot::boxed_zeroed();
        self.snapshot_into(&mut s);
        s
    }

    /// Resumes a filter from a snapshot taken under the same configuration. Everything in it is
    /// checked (it may come from another process's memory).
    pub fn from_snapshot(config: Config, snapshot: &FilterSnapshot) -> Result<Self, RestoreError> {
        config.validate()?;
        if snapshot.version != SNAPSHOT_VERSION {
            return Err(RestoreError::Version(snapshot.version));
        }
        if snapshot.config_fingerprint != config.fingerprint() {
            return Err(RestoreError::ConfigMismatch);
        }
        let n = usize::try_from(snapshot.particle_count).map_err(|_| RestoreError::OutOfRange("particle_count"))?;
        if n != config.particle_count {
            return Err(RestoreError::OutOfRange("particle_count"));
        }
        let particles = snapshot.particles[..n].to_vec();
        let weights = snapshot.weights[..n].to_vec();
        let total: f64 = weights.iter().sum();
        if particles.iter().any(|p| !config.prior.contains(p))
            || weights.iter().any(|w| !(w.is_finite() && *w >= 0.0))
            || (total - 1.0).abs() > 1e-6
            || snapshot.last_log_likelihood[..n].iter().any(|l| l.is_nan())
        {
            return Err(RestoreError::InvalidBelief);
        }
        let mut rng = ChaCha8Rng::from_seed(snapshot.rng_seed);
        rng.set_stream(snapshot.rng_stream);
        rng.set_word_pos(u128::from(snapshot.rng_word_pos[0]) | (u128::from(snapshot.rng_word_pos[1]) << 64));
        let queue_len = usize::try_from(snapshot.queue_len).unwrap_or(usize::MAX);
        if queue_len > MAX_QUEUED_OBSERVATIONS {
            return Err(RestoreError::OutOfRange("queue_len"));
        }
        let mut queue = Vec::with_capacity(MAX_QUEUED_OBSERVATIONS);
        for r in &snapshot.queue[..queue_len] {
            let sensor = SensorKind::from_index(r.sensor as usize).ok_or(RestoreError::OutOfRange("queue.sensor"))?;
            let obs = Observation {
                agent_id: r.agent_id,
                sensor,
                seq: r.seq,
                stamp_ns: r.stamp_ns,
                position_m: r.position_m,
                compensated_value: r.compensated_value,
                raw_value: r.raw_value,
                sample_rate_hz: r.sample_rate_hz,
            };
            observation::validate(&obs, &config).map_err(|_| RestoreError::OutOfRange("queue"))?;
            queue.push(obs);
        }
        let lle_count = usize::try_from(snapshot.lle_count).unwrap_or(usize::MAX);
        if lle_count > MAX_AGENTS.min(n) {
            return Err(RestoreError::OutOfRange("lle_count"));
        }
        let mut lle_indices = Vec::with_capacity(lle_count);
        for &i in &snapshot.lle_indices[..lle_count] {
            let i = usize::try_from(i).unwrap_or(usize::MAX);
            if i >= n {
                return Err(RestoreError::OutOfRange("lle_indices"));
            }
            lle_indices.push(i);
        }
        let evidence_len = usize::try_from(snapshot.evidence_len).unwrap_or(usize::MAX);
        if evidence_len > config.recovery.window_observations {
            return Err(RestoreError::OutOfRange("evidence_len"));
        }
        let evidence = snapshot.evidence[..evidence_len]
            .iter()
            .map(|r| r.to_prepared().ok_or(RestoreError::OutOfRange("evidence")))
            .collect::<Result<_, _>>()?;
        let finite3 = |p: &[f64; 3]| p.iter().all(|v| v.is_finite());
        if !finite3(&snapshot.max_observation_position_m)
            || !snapshot.max_observation_value.is_finite()
            || !finite3(&snapshot.location_term_position_m)
        {
            return Err(RestoreError::OutOfRange("max_observation"));
        }
        Ok(Self {
            config,
            rng,
            particles,
            weights,
            last_log_likelihood: snapshot.last_log_likelihood[..n].to_vec(),
            max_observation: (snapshot.max_observation_valid != 0)
                .then_some((snapshot.max_observation_value, snapshot.max_observation_position_m)),
            location_term_applied: (snapshot.location_term_valid != 0).then_some(snapshot.location_term_position_m),
            sources: snapshot.sources,
            queue,
            counters: snapshot.counters,
            last_update_stamp_ns: (snapshot.last_update_valid != 0).then_some(snapshot.last_update_stamp_ns),
            last_share_sent_ns: (snapshot.last_share_valid != 0).then_some(snapshot.last_share_sent_ns),
            last_mle: (snapshot.last_mle_valid != 0).then_some(snapshot.last_mle),
            lle_indices,
            trig: Vec::new(), // recomputed by the next update
            evidence,
        })
    }
}
