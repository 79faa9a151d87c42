//! The filter's state inside an `ipc_types::Belief` message, for restart without loss.
//!
//! A `FilterSnapshot` (see [`crate::snapshot`]) maps onto a `Belief` as follows:
//! * `particles`, `weights` → the message's `particles`, `weights` (first `particle_count` valid);
//! * everything else but the per-particle log-likelihoods → `filter_state` bytes, in the
//!   versioned little-endian layout below (`FILTER_STATE_LAYOUT`);
//! * the per-particle log-likelihoods of the last update are **not** carried (160 kB at
//!   `MAX_PARTICLES`, more than `BELIEF_STATE_BYTES`): the filter overwrites them at the start of
//!   every update before reading them (they only break LLE ties at the end of an update), so a
//!   restored filter continues bit-identically with zeros there (tested).
//!
//! Layout v2 of `filter_state` (all integers u64 LE, floats f64 LE, offsets in bytes):
//! ```text
//!   0  magic "DMEF" (4 bytes), layout version u32 = 1
//!   8  snapshot version, config fingerprint
//!  24  rng key [u8; 32], rng stream, rng word position low, high
//!  80  max observation: valid, value, position[3]
//! 120  location term: valid, position[3]
//! 152  counters: accepted, folded, rejected[REJECT_REASON_COUNT], updates, resamples, resets,
//!      shares_applied, shares_rejected, shares_sent
//! +    last update: valid, stamp;  last share: valid, stamp;  last MLE: valid, α[8]
//! +    LLEs: count, index[MAX_AGENTS]
//! +    sources[SOURCE_COUNT]: window any, newest, bits[2], has_last, last_seq, last_stamp_ns,
//!      last_raw_value
//! +    queue: length, then per observation agent (u32), sensor (u32), seq, stamp_ns,
//!      position[3], compensated, raw, sample rate
//! +    evidence window: length, then per observation position[3], count, ln count!,
//!      sample period, ln sample period, lag valid, lag previous output, lag decays (rise,
//!      recovery)
//! ```
//! The message is large and the host does not zero it: only the valid prefixes are written.

use ipc_types::{Belief, BELIEF_STATE_BYTES};

use crate::config::Config;
use crate::filter::{Counters, ParticleFilter, SourceState};
use crate::observation::{SeqWindow, REJECT_REASON_COUNT};
use crate::snapshot::{EvidenceRecord, FilterSnapshot, ObservationRecord, RestoreError};
use crate::{MAX_AGENTS, MAX_EVIDENCE_OBSERVATIONS, MAX_PARTICLES, SOURCE_COUNT};

/// Magic of the `filter_state` bytes.
pub const FILTER_STATE_MAGIC: [u8; 4] = *b"DMEF";
/// Layout version of the `filter_state` bytes.
pub const FILTER_STATE_LAYOUT: u32 = 2;
/// Bytes of the fixed part of the layout (everything before the queued observations).
pub const FIXED_STATE_BYTES: usize =
    8 + 16 + 32 + 24 + 40 + 32 + 8 * (REJECT_REASON_COUNT + 8) + 32 + 72 + 8 * (1 + MAX_AGENTS) + 64 * SOURCE_COUNT + 8;
/// Bytes per queued observation.
pub const QUEUED_OBSERVATION_BYTES: usize = 72;
/// Bytes per observation of the evidence window.
pub const EVIDENCE_OBSERVATION_BYTES: usize = 88;
/// Bytes of a full evidence window with its length.
const EVIDENCE_BYTES: usize = 8 + EVIDENCE_OBSERVATION_BYTES * MAX_EVIDENCE_OBSERVATIONS;
/// Queued observations that fit next to the fixed part and a full evidence window (the stage
/// publishes right after an update, when the queue is empty).
pub const MAX_QUEUE_IN_BELIEF: usize = (BELIEF_STATE_BYTES - FIXED_STATE_BYTES - EVIDENCE_BYTES) / QUEUED_OBSERVATION_BYTES;

/// Why the filter could not be written into a `Belief`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// More observations are queued than fit in `filter_state`.
    #[error("{0} queued observations do not fit the belief's state bytes (at most {MAX_QUEUE_IN_BELIEF})")]
    QueueTooLong(usize),
}

/// Why a `Belief` could not be turned back into a filter.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// Wrong magic or layout version, or lengths out of range.
    #[error("belief state bytes: {0}")]
    Layout(&'static str),
    /// The decoded snapshot was refused by the filter.
    #[error(transparent)]
    Restore(#[from] RestoreError),
}

struct Writer<'a> {
    out: &'a mut [u8],
    at: usize,
}

impl Writer<'_> {
    fn bytes(&mut self, b: &[u8]) {
        // Callers check the total size first; `get_mut` keeps a bug from panicking.
        if let Some(slot) = self.out.get_mut(self.at..self.at + b.len()) {
            slot.copy_from_slice(b);
        }
        self.at += b.len();
    }
    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.bytes(&v.to_le_bytes());
    }
    fn f64s(&mut self, v: &[f64]) {
        for x in v {
            self.f64(*x);
        }
    }
}

struct Reader<'a> {
    input: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn bytes<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let slice = self.input.get(self.at..self.at + N).ok_or(DecodeError::Layout("truncated"))?;
        self.at += N;
        let mut out = [0; N];
        out.copy_from_slice(slice);
        Ok(out)
    }
    fn u64(&mut self) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.bytes()?))
    }
    fn u32(&mut self) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.bytes()?))
    }
    fn f64(&mut self) -> Result<f64, DecodeError> {
        Ok(f64::from_le_bytes(self.bytes()?))
    }
    fn f64s<const N: usize>(&mut self) -> Result<[f64; N], DecodeError> {
        let mut out = [0.0; N];
        for x in &mut out {
            *x = self.f64()?;
        }
        Ok(out)
    }
}

fn option_pair<T: Copy>(v: Option<T>, none: T) -> (u64, T) {
    v.map_or((0, none), |x| (1, x))
}

/// Writes the filter's belief and state into a (loaned, not zeroed) `Belief`, in place: the
/// particle and weight prefixes, `particle_count`, `filter_state_len` and the state bytes. The
/// header is the caller's.
pub fn write_belief(filter: &ParticleFilter, belief: &mut Belief) -> Result<(), EncodeError> {
    let queue = &filter.queue;
    if queue.len() > MAX_QUEUE_IN_BELIEF {
        return Err(EncodeError::QueueTooLong(queue.len()));
    }
    let n = filter.particles.len().min(MAX_PARTICLES);
    belief.particle_count = n as u32;
    belief.particles[..n].copy_from_slice(&filter.particles[..n]);
    belief.weights[..n].copy_from_slice(&filter.weights[..n]);

    let mut w = Writer { out: &mut belief.filter_state, at: 0 };
    w.bytes(&FILTER_STATE_MAGIC);
    w.bytes(&FILTER_STATE_LAYOUT.to_le_bytes());
    w.u64(crate::snapshot::SNAPSHOT_VERSION);
    w.u64(filter.config.fingerprint());
    w.bytes(&filter.rng.get_seed());
    w.u64(filter.rng.get_stream());
    let pos = filter.rng.get_word_pos();
    w.u64(pos as u64);
    w.u64((pos >> 64) as u64);
    let (valid, (value, position)) = option_pair(filter.max_observation, (0.0, [0.0; 3]));
    w.u64(valid);
    w.f64(value);
    w.f64s(&position);
    let (valid, position) = option_pair(filter.location_term_applied, [0.0; 3]);
    w.u64(valid);
    w.f64s(&position);
    let c = &filter.counters;
    w.u64(c.accepted);
    w.u64(c.folded);
    for r in c.rejected {
        w.u64(r);
    }
    for v in [c.updates, c.resamples, c.resets, c.shares_applied, c.shares_rejected, c.shares_sent] {
        w.u64(v);
    }
    let (valid, stamp) = option_pair(filter.last_update_stamp_ns, 0);
    w.u64(valid);
    w.u64(stamp);
    let (valid, stamp) = option_pair(filter.last_share_sent_ns, 0);
    w.u64(valid);
    w.u64(stamp);
    let (valid, mle) = option_pair(filter.last_mle, [0.0; 8]);
    w.u64(valid);
    w.f64s(&mle);
    w.u64(filter.lle_indices.len() as u64);
    for slot in 0..MAX_AGENTS {
        w.u64(filter.lle_indices.get(slot).map_or(0, |&i| i as u64));
    }
    for s in &filter.sources {
        w.u64(s.window.any);
        w.u64(s.window.newest);
        w.u64(s.window.bits[0]);
        w.u64(s.window.bits[1]);
        w.u64(s.has_last);
        w.u64(s.last_seq);
        w.u64(s.last_stamp_ns);
        w.f64(s.last_raw_value);
    }
    w.u64(queue.len() as u64);
    for o in queue {
        w.bytes(&o.agent_id.to_le_bytes());
        w.bytes(&(o.sensor.index() as u32).to_le_bytes());
        w.u64(o.seq);
        w.u64(o.stamp_ns);
        w.f64s(&o.position_m);
        w.f64(o.compensated_value);
        w.f64(o.raw_value);
        w.f64(o.sample_rate_hz);
    }
    w.u64(filter.evidence.len() as u64);
    for p in &filter.evidence {
        let r = EvidenceRecord::from_prepared(p);
        w.f64s(&r.position_m);
        w.u64(r.count);
        w.f64s(&[r.ln_count_factorial, r.sample_period_s, r.ln_sample_period]);
        w.u64(r.lag_valid);
        w.f64s(&[r.lag_previous_output, r.lag_decay_rise, r.lag_decay_recovery]);
    }
    belief.filter_state_len = w.at as u32;
    Ok(())
}

/// Rebuilds a filter from a `Belief` written by [`write_belief`] under the same configuration.
/// Every field is checked (the message comes from shared memory): bad bytes give an error.
pub fn restore_from_belief(config: Config, belief: &Belief) -> Result<ParticleFilter, DecodeError> {
    let n = belief.particle_count as usize;
    if n == 0 || n > MAX_PARTICLES {
        return Err(DecodeError::Layout("particle_count"));
    }
    let len = belief.filter_state_len as usize;
    let bytes = belief.filter_state.get(..len).ok_or(DecodeError::Layout("filter_state_len"))?;
    let mut r = Reader { input: bytes, at: 0 };
    if r.bytes::<4>()? != FILTER_STATE_MAGIC {
        return Err(DecodeError::Layout("magic"));
    }
    if r.u32()? != FILTER_STATE_LAYOUT {
        return Err(DecodeError::Layout("layout version"));
    }
    let mut s = FilterSnapshot::boxed_zeroed();
    s.version = r.u64()?;
    s.config_fingerprint = r.u64()?;
    s.particle_count = n as u64;
    s.particles[..n].copy_from_slice(&belief.particles[..n]);
    s.weights[..n].copy_from_slice(&belief.weights[..n]);
    s.rng_seed = r.bytes()?;
    s.rng_stream = r.u64()?;
    s.rng_word_pos = [r.u64()?, r.u64()?];
    s.max_observation_valid = r.u64()?;
    s.max_observation_value = r.f64()?;
    s.max_observation_position_m = r.f64s()?;
    s.location_term_valid = r.u64()?;
    s.location_term_position_m = r.f64s()?;
    let mut c = Counters { accepted: r.u64()?, folded: r.u64()?, ..Counters::default() };
    for slot in &mut c.rejected {
        *slot = r.u64()?;
    }
    c.updates = r.u64()?;
    c.resamples = r.u64()?;
    c.resets = r.u64()?;
    c.shares_applied = r.u64()?;
    c.shares_rejected = r.u64()?;
    c.shares_sent = r.u64()?;
    s.counters = c;
    s.last_update_valid = r.u64()?;
    s.last_update_stamp_ns = r.u64()?;
    s.last_share_valid = r.u64()?;
    s.last_share_sent_ns = r.u64()?;
    s.last_mle_valid = r.u64()?;
    s.last_mle = r.f64s()?;
    s.lle_count = r.u64()?;
    for slot in &mut s.lle_indices {
        *slot = r.u64()?;
    }
    for source in &mut s.sources {
        *source = SourceState {
            window: SeqWindow { any: r.u64()?, newest: r.u64()?, bits: [r.u64()?, r.u64()?] },
            has_last: r.u64()?,
            last_seq: r.u64()?,
            last_stamp_ns: r.u64()?,
            last_raw_value: r.f64()?,
        };
    }
    let queue_len = r.u64()?;
    if queue_len > MAX_QUEUE_IN_BELIEF as u64 {
        return Err(DecodeError::Layout("queue length"));
    }
    s.queue_len = queue_len;
    for slot in s.queue.iter_mut().take(queue_len as usize) {
        *slot = ObservationRecord {
            agent_id: r.u32()?,
            sensor: r.u32()?,
            seq: r.u64()?,
            stamp_ns: r.u64()?,
            position_m: r.f64s()?,
            compensated_value: r.f64()?,
            raw_value: r.f64()?,
            sample_rate_hz: r.f64()?,
        };
    }
    let evidence_len = r.u64()?;
    if evidence_len > MAX_EVIDENCE_OBSERVATIONS as u64 {
        return Err(DecodeError::Layout("evidence length"));
    }
    s.evidence_len = evidence_len;
    for slot in s.evidence.iter_mut().take(evidence_len as usize) {
        *slot = EvidenceRecord {
            position_m: r.f64s()?,
            count: r.u64()?,
            ln_count_factorial: r.f64()?,
            sample_period_s: r.f64()?,
            ln_sample_period: r.f64()?,
            lag_valid: r.u64()?,
            lag_previous_output: r.f64()?,
            lag_decay_rise: r.f64()?,
            lag_decay_recovery: r.f64()?,
        };
    }
    if r.at != len {
        return Err(DecodeError::Layout("trailing bytes"));
    }
    // Never read before an update overwrites them (see the module docs).
    s.last_log_likelihood[..n].fill(0.0);
    Ok(ParticleFilter::from_snapshot(config, &s)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::{self, PAPER_TRUTH};
    use proptest::prelude::*;

    fn filter_after(steps: usize) -> (ParticleFilter, Vec<Vec<crate::Observation>>) {
        let config = Config { particle_count: 600, ..Config::default() };
        let mut f = ParticleFilter::new(config, 11).unwrap();
        let sensors = scenario::ring([25.0, 25.0], 4.0, 2.5, 12);
        let batches = scenario::ring_observations(&PAPER_TRUTH, &config.plume, &sensors, steps * 2, 2.0, None, 4);
        for (k, b) in batches[..steps].iter().enumerate() {
            for o in b {
                f.push_observation(*o).unwrap();
            }
            f.update((k as u64 + 1) * 500_000_000);
        }
        (f, batches)
    }

    #[test]
    fn fixed_size_matches_what_is_written() {
        let (f, _) = filter_after(3);
        let mut b = ipc_types::boxed_zeroed::<Belief>();
        write_belief(&f, &mut b).unwrap();
        let evidence = f.evidence().len();
        assert!(evidence > 0);
        assert_eq!(b.filter_state_len as usize, FIXED_STATE_BYTES + 8 + EVIDENCE_OBSERVATION_BYTES * evidence);
        assert_eq!(std::mem::size_of::<EvidenceRecord>(), EVIDENCE_OBSERVATION_BYTES);
        const { assert!(MAX_QUEUE_IN_BELIEF >= 64) };
    }

    /// Against the library's own snapshot: the restored filter continues bit-identically with
    /// the uninterrupted one (same particles, weights, estimates and queue), including a
    /// non-empty queue and stale bytes past the prefixes.
    #[test]
    fn restored_filter_continues_bit_identically() {
        let (mut f, batches) = filter_after(6);
        // a queued observation travels too
        f.push_observation(batches[6][0]).unwrap();
        let mut b = ipc_types::boxed_zeroed::<Belief>();
        b.particles.fill([7.0; 8]);
        b.filter_state.fill(0xAB);
        write_belief(&f, &mut b).unwrap();
        let mut g = restore_from_belief(*f.config(), &b).unwrap();
        assert_eq!(g.counters(), f.counters());
        assert_eq!(g.queued(), 1);
        for (k, batch) in batches[6..10].iter().enumerate() {
            for o in batch.iter().skip(usize::from(k == 0)) {
                f.push_observation(*o).unwrap();
                g.push_observation(*o).unwrap();
            }
            let now = (k as u64 + 7) * 500_000_000;
            let (a, c) = (f.update(now).unwrap(), g.update(now).unwrap());
            assert_eq!(a, c);
        }
        assert_eq!(f.particles(), g.particles());
        assert_eq!(f.weights(), g.weights());
        assert_eq!(f.lle_indices(), g.lle_indices());
        assert_eq!(f.clustered_belief(), g.clustered_belief());
        // replayed observations are duplicates for both
        assert!(g.push_observation(batches[2][0]).is_err());
    }

    fn copy_of(b: &Belief) -> Box<Belief> {
        let mut c = ipc_types::boxed_zeroed::<Belief>();
        (*c).clone_from(b);
        c
    }

    #[test]
    fn wrong_config_and_bad_layout_are_refused() {
        let (f, _) = filter_after(2);
        let mut b = ipc_types::boxed_zeroed::<Belief>();
        write_belief(&f, &mut b).unwrap();
        let other = Config { agent_id: 3, ..*f.config() };
        assert!(matches!(restore_from_belief(other, &b), Err(DecodeError::Restore(RestoreError::ConfigMismatch))));
        let mut bad = copy_of(&b);
        bad.filter_state[4] = 9;
        assert_eq!(restore_from_belief(*f.config(), &bad).err(), Some(DecodeError::Layout("layout version")));
        let mut bad = copy_of(&b);
        bad.filter_state_len = BELIEF_STATE_BYTES as u32 + 1;
        assert!(restore_from_belief(*f.config(), &bad).is_err());
        let mut bad = copy_of(&b);
        bad.weights[0] = f64::NAN;
        assert!(restore_from_belief(*f.config(), &bad).is_err());
        let mut bad = copy_of(&b);
        bad.particle_count = 0;
        assert!(restore_from_belief(*f.config(), &bad).is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
        /// Hostile bytes: any corruption of the state bytes is refused or restores a valid
        /// filter, never panics.
        #[test]
        fn corrupted_state_never_panics(at in 0usize..BELIEF_STATE_BYTES, byte in any::<u8>(), len in 0u32..(BELIEF_STATE_BYTES as u32 + 10)) {
            let (f, _) = filter_after(1);
            let mut b = ipc_types::boxed_zeroed::<Belief>();
            write_belief(&f, &mut b).unwrap();
            // anywhere in what was written: the fixed part, the queue and the evidence window
            b.filter_state[at % b.filter_state_len as usize] = byte;
            if len % 3 == 0 { b.filter_state_len = len; }
            if let Ok(g) = restore_from_belief(*f.config(), &b) {
                prop_assert!(g.weights().iter().all(|w| w.is_finite()));
            }
        }
    }
}
