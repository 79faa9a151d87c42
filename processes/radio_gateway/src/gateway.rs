//! The gateway: own data → budgeted, authenticated frames; received frames → team data.

use crate::budget::TokenBucket;
use crate::replay::ReplayWindow;
use crate::wire::{
    decode_frame, encode_frame, Authenticator, FrameError, MeasurementRecord, MleRecord, Record, StateRecord, MIN_FRAME_LEN,
};
use crate::Config;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};

/// A team member's measurement (maps onto `ipc_types::Measurement` with the sender's agent id).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeamMeasurement {
    /// Who measured.
    pub agent: u8,
    /// The measurement.
    pub measurement: MeasurementRecord,
}

/// A neighbour's state (maps onto `ipc_types::NeighborState`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeighborState {
    /// Which neighbour.
    pub agent: u8,
    /// Its state.
    pub state: StateRecord,
    /// When we received it (mission ns): the age the planner must account for.
    pub received_ns: u64,
}

/// A neighbour's MLE (maps onto an incoming `ipc_types::MleShare`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MleShare {
    /// Which neighbour.
    pub agent: u8,
    /// Its estimate.
    pub mle: MleRecord,
}

/// What one accepted frame carried.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Received {
    /// The frame's counter (per sender, strictly increasing: the sequence number of what it
    /// carried).
    pub counter: u64,
    /// Team measurements.
    pub measurements: Vec<TeamMeasurement>,
    /// Neighbour states.
    pub states: Vec<NeighborState>,
    /// MLE shares.
    pub mle_shares: Vec<MleShare>,
}

/// Why an own value was not queued.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PushError {
    /// A value is NaN, infinite or beyond f32.
    #[error("non-finite value")]
    NonFinite,
    /// The measurement queue is full (drop-newest policy).
    #[error("measurement queue full")]
    QueueFull,
}

/// What to drop when the measurement queue is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DropPolicy {
    /// Refuse the new measurement (tail drop): the queue keeps the older ones.
    Newest,
    /// Evict the oldest queued measurement to make room.
    Oldest,
}

/// Gateway counters. `frames_received() = frames_accepted + Σ rejected_*`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GatewayCounters {
    /// Frames produced by `poll_transmit`.
    pub frames_sent: u64,
    /// Bytes in them.
    pub bytes_sent: u64,
    /// Measurement records sent.
    pub measurements_sent: u64,
    /// State records sent.
    pub states_sent: u64,
    /// MLE records sent.
    pub mle_sent: u64,
    /// Own measurements dropped because the queue was full.
    pub measurements_dropped_full: u64,
    /// Own measurements dropped because they aged out while the link was saturated.
    pub measurements_dropped_stale: u64,
    /// Own states replaced by a newer one before being sent.
    pub states_superseded: u64,
    /// Own MLEs replaced by a newer one before being sent.
    pub mle_superseded: u64,
    /// Own values refused as non-finite.
    pub pushes_rejected: u64,
    /// Frames accepted.
    pub frames_accepted: u64,
    /// Team measurements delivered.
    pub measurements_received: u64,
    /// Neighbour states delivered.
    pub states_received: u64,
    /// MLE shares delivered.
    pub mle_received: u64,
    /// Rejected: truncated.
    pub rejected_truncated: u64,
    /// Rejected: oversized.
    pub rejected_oversized: u64,
    /// Rejected: wrong version.
    pub rejected_wrong_version: u64,
    /// Rejected: malformed.
    pub rejected_malformed: u64,
    /// Rejected: bad tag (spoofed or tampered).
    pub rejected_bad_tag: u64,
    /// Rejected: non-finite values.
    pub rejected_non_finite: u64,
    /// Rejected: replayed.
    pub rejected_replayed: u64,
    /// Rejected: counter too far from mission time, the sender's clock otherwise within the
    /// tolerance (an old frame).
    pub rejected_stale: u64,
    /// Rejected: counter too far from mission time because the sender's clock is beyond the
    /// tolerance (see [`Gateway::teammate_clocks`]).
    pub rejected_clock_skew: u64,
    /// Rejected: our own frame.
    pub rejected_own_echo: u64,
}

impl GatewayCounters {
    /// Frames rejected.
    pub fn frames_rejected(&self) -> u64 {
        self.rejected_truncated
            + self.rejected_oversized
            + self.rejected_wrong_version
            + self.rejected_malformed
            + self.rejected_bad_tag
            + self.rejected_non_finite
            + self.rejected_replayed
            + self.rejected_stale
            + self.rejected_clock_skew
            + self.rejected_own_echo
    }

    /// Frames given to `on_frame`.
    pub fn frames_received(&self) -> u64 {
        self.frames_accepted + self.frames_rejected()
    }

    fn count(&mut self, e: FrameError) {
        match e {
            FrameError::Truncated => self.rejected_truncated += 1,
            FrameError::Oversized => self.rejected_oversized += 1,
            FrameError::WrongVersion => self.rejected_wrong_version += 1,
            FrameError::Malformed => self.rejected_malformed += 1,
            FrameError::BadTag => self.rejected_bad_tag += 1,
            FrameError::NonFinite => self.rejected_non_finite += 1,
            FrameError::Replayed => self.rejected_replayed += 1,
            FrameError::Stale => self.rejected_stale += 1,
            FrameError::ClockSkew => self.rejected_clock_skew += 1,
            FrameError::OwnEcho => self.rejected_own_echo += 1,
        }
    }
}

/// Counter granularity: counters are mission time in units of 2^10 ns (≈ 1 µs), bumped by one
/// when two frames fall in the same unit. Time-derived counters stay monotonic across a restart
/// of the gateway without storing anything, and let a receiver reject stale frames.
const COUNTER_SHIFT: u32 = 10;

/// Send-stamp samples a teammate's clock offset is estimated over: 32 frames, ~6 s of its 5 Hz
/// states, so a step of its clock shows within seconds.
const CLOCK_SAMPLES: usize = 32;
/// Samples needed before frames beyond the tolerance are put down to the sender's clock rather
/// than to their age: one old frame from a sender not heard before is a stale (replayed) frame.
const MIN_CLOCK_SAMPLES_FOR_SKEW: u64 = 4;
/// Shortest interval between two warnings about one teammate's clock (ns of mission time): 10 s.
const CLOCK_WARN_INTERVAL_NS: u64 = 10_000_000_000;

/// One teammate's clock as measured from its authenticated, not replayed frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TeammateClock {
    /// The teammate.
    pub agent: u8,
    /// Its mission time minus ours (ns, positive when it is ahead): the largest send stamp −
    /// receive time of its last 32 frames. Radio and queueing delays only make a frame look
    /// older, so the largest is the least delayed; the estimate reads low by the shortest delay.
    pub offset_ns: i64,
    /// Whether `|offset_ns|` is beyond the tolerance (`Config::max_frame_age_s`).
    pub beyond_tolerance: bool,
    /// Frames measured.
    pub frames_measured: u64,
    /// Frames dropped for clock skew.
    pub frames_dropped_clock_skew: u64,
}

/// The running offset estimate of one teammate (a ring of recent samples).
#[derive(Debug, Clone)]
struct ClockEstimate {
    samples_ns: [i64; CLOCK_SAMPLES],
    next: usize,
    measured: u64,
    dropped_clock_skew: u64,
    last_warned_ns: Option<u64>,
}

impl ClockEstimate {
    fn new() -> Self {
        Self { samples_ns: [0; CLOCK_SAMPLES], next: 0, measured: 0, dropped_clock_skew: 0, last_warned_ns: None }
    }

    fn record(&mut self, sample_ns: i64) {
        self.samples_ns[self.next] = sample_ns;
        self.next = (self.next + 1) % CLOCK_SAMPLES;
        self.measured += 1;
    }

    fn offset_ns(&self) -> i64 {
        let valid = (self.measured as usize).min(CLOCK_SAMPLES);
        self.samples_ns[..valid].iter().copied().max().unwrap_or(0)
    }
}

/// The radio gateway (pure; time injected).
#[derive(Debug)]
pub struct Gateway {
    config: Config,
    auth: Authenticator,
    bucket: TokenBucket,
    pending_state: Option<StateRecord>,
    last_state_sent_ns: Option<u64>,
    pending_mle: Option<MleRecord>,
    measurements: VecDeque<MeasurementRecord>,
    last_counter: u64,
    windows: Vec<Option<ReplayWindow>>,
    clocks: BTreeMap<u8, ClockEstimate>,
    counters: GatewayCounters,
    encode_buffer: Vec<u8>,
}

fn finite_f32(values: &[f64]) -> bool {
    values.iter().all(|v| (*v as f32).is_finite())
}

impl Gateway {
    /// A gateway for `config` under the shared `team_key`.
    pub fn new(config: Config, team_key: &[u8]) -> Self {
        let bits_per_byte = 8.0;
        let burst_bits = config.burst_bytes as f64 * bits_per_byte;
        Self {
            auth: Authenticator::new(team_key),
            bucket: TokenBucket::new(config.bandwidth_bit_s, burst_bits),
            pending_state: None,
            last_state_sent_ns: None,
            pending_mle: None,
            measurements: VecDeque::with_capacity(config.measurement_queue_capacity),
            last_counter: 0,
            windows: vec![None; 256],
            clocks: BTreeMap::new(),
            counters: GatewayCounters::default(),
            encode_buffer: Vec::with_capacity(config.mtu_bytes),
            config,
        }
    }

    /// Counters so far.
    pub fn counters(&self) -> GatewayCounters {
        self.counters
    }

    /// The clock of every teammate heard from (authenticated frames), in agent order.
    pub fn teammate_clocks(&self) -> Vec<TeammateClock> {
        let tolerance_ns = self.tolerance_ns();
        self.clocks
            .iter()
            .map(|(&agent, e)| {
                let offset_ns = e.offset_ns();
                TeammateClock {
                    agent,
                    offset_ns,
                    beyond_tolerance: tolerance_ns.is_some_and(|t| i128::from(offset_ns).abs() > t),
                    frames_measured: e.measured,
                    frames_dropped_clock_skew: e.dropped_clock_skew,
                }
            })
            .collect()
    }

    /// The radio's clock tolerance (ns): `max_frame_age_s`, `None` when disabled.
    fn tolerance_ns(&self) -> Option<i128> {
        (self.config.max_frame_age_s > 0.0).then_some((self.config.max_frame_age_s * 1e9) as i128)
    }

    /// Measurements waiting to be sent.
    pub fn queued_measurements(&self) -> usize {
        self.measurements.len()
    }

    /// Queue an own measurement.
    pub fn push_own_measurement(&mut self, m: MeasurementRecord) -> Result<(), PushError> {
        let mut values = vec![m.value, m.raw_value];
        values.extend_from_slice(&m.position_m);
        if !finite_f32(&values) {
            self.counters.pushes_rejected += 1;
            return Err(PushError::NonFinite);
        }
        if self.measurements.len() >= self.config.measurement_queue_capacity.max(1) {
            self.counters.measurements_dropped_full += 1;
            match self.config.measurement_drop {
                DropPolicy::Newest => return Err(PushError::QueueFull),
                DropPolicy::Oldest => {
                    self.measurements.pop_front();
                }
            }
        }
        self.measurements.push_back(m);
        Ok(())
    }

    /// Set the own state to share (a newer one replaces an unsent older one).
    pub fn push_own_state(&mut self, s: StateRecord) -> Result<(), PushError> {
        let values: Vec<f64> = s.position_m.iter().chain(&s.velocity_m_s).copied().collect();
        if !finite_f32(&values) {
            self.counters.pushes_rejected += 1;
            return Err(PushError::NonFinite);
        }
        if self.pending_state.replace(s).is_some() {
            self.counters.states_superseded += 1;
        }
        Ok(())
    }

    /// Set the own MLE to share (a newer one replaces an unsent older one).
    pub fn push_own_mle(&mut self, m: MleRecord) -> Result<(), PushError> {
        if !m.source_terms.iter().all(|v| v.is_finite()) {
            self.counters.pushes_rejected += 1;
            return Err(PushError::NonFinite);
        }
        if self.pending_mle.replace(m).is_some() {
            self.counters.mle_superseded += 1;
        }
        Ok(())
    }

    fn next_counter(&mut self, now_ns: u64) -> u64 {
        let c = (now_ns >> COUNTER_SHIFT).max(self.last_counter.saturating_add(1));
        self.last_counter = c;
        c
    }

    /// Frames to send now, within the bandwidth budget. Each frame carries, in priority order,
    /// the pending state (if its minimum interval has passed), the pending MLE, then queued
    /// measurements oldest first, as many as fit the MTU and the bits available. A lower
    /// priority never goes out while a higher one is due and does not fit, and frames without
    /// a state keep one state frame's worth of bits in reserve.
    pub fn poll_transmit(&mut self, now_ns: u64) -> Vec<Vec<u8>> {
        self.bucket.refill(now_ns);
        // measurements older than the age limit are no longer worth the air time
        let max_age_ns = (self.config.max_measurement_age_s.max(0.0) * 1e9) as u64;
        let before = self.measurements.len();
        self.measurements.retain(|m| now_ns.saturating_sub(m.stamp_ns) <= max_age_ns);
        self.counters.measurements_dropped_stale += (before - self.measurements.len()) as u64;

        let overhead = self.config.link_overhead_bytes;
        let min_interval_ns = (self.config.state_min_interval_s.max(0.0) * 1e9) as u64;
        let mut frames = Vec::new();
        let mut records: Vec<Record> = Vec::new();
        for _ in 0..self.config.max_frames_per_poll {
            let affordable = (self.bucket.available_bits() / 8.0).floor() as usize;
            let budget = affordable.saturating_sub(overhead).min(self.config.mtu_bytes);
            let mut len = MIN_FRAME_LEN;
            records.clear();
            let state_due = self.last_state_sent_ns.is_none_or(|t| now_ns.saturating_sub(t) >= min_interval_ns);
            let (mut took_state, mut took_mle, mut took_meas) = (false, false, 0usize);
            if let (Some(s), true) = (self.pending_state, state_due) {
                let r = Record::State(s);
                if len + r.encoded_len() <= budget {
                    len += r.encoded_len();
                    records.push(r);
                    took_state = true;
                }
            }
            // strict priority: nothing lower goes out while a due state does not fit
            let state_blocked = self.pending_state.is_some() && state_due && !took_state;
            if let (Some(m), false) = (self.pending_mle, state_blocked) {
                let r = Record::Mle(m);
                if len + r.encoded_len() <= budget {
                    len += r.encoded_len();
                    records.push(r);
                    took_mle = true;
                }
            }
            let mle_blocked = self.pending_mle.is_some() && !took_mle;
            // a frame without a state leaves room in the bucket for the next state frame, so
            // that measurements sent between two states cannot starve the higher priority
            let reserve = if !took_state && (self.pending_state.is_some() || self.last_state_sent_ns.is_some()) {
                MIN_FRAME_LEN + crate::wire::STATE_RECORD_LEN + overhead
            } else {
                0
            };
            let measurement_budget = budget.min(affordable.saturating_sub(overhead + reserve));
            if !state_blocked && !mle_blocked {
                for m in &self.measurements {
                    let r = Record::Measurement(*m);
                    if len + r.encoded_len() > measurement_budget || records.len() == usize::from(u8::MAX) {
                        break;
                    }
                    len += r.encoded_len();
                    records.push(r);
                    took_meas += 1;
                }
            }
            if records.is_empty() {
                break;
            }
            let counter = self.next_counter(now_ns);
            let mut out = std::mem::take(&mut self.encode_buffer);
            match encode_frame(&self.auth, self.config.agent_id, counter, &records, self.config.mtu_bytes, &mut out) {
                Ok(()) => {
                    let cost_bits = ((out.len() + overhead) * 8) as f64;
                    if !self.bucket.try_consume(cost_bits) {
                        self.encode_buffer = out;
                        break;
                    }
                    self.counters.frames_sent += 1;
                    self.counters.bytes_sent += out.len() as u64;
                    if took_state {
                        self.pending_state = None;
                        self.last_state_sent_ns = Some(now_ns);
                        self.counters.states_sent += 1;
                    }
                    if took_mle {
                        self.pending_mle = None;
                        self.counters.mle_sent += 1;
                    }
                    self.measurements.drain(..took_meas);
                    self.counters.measurements_sent += took_meas as u64;
                    frames.push(out.clone());
                    self.encode_buffer = out;
                }
                Err(error) => {
                    // values were checked at push time; this only happens with an MTU below one record
                    tracing::warn!(%error, "frame encode failed; dropping its records");
                    if took_state {
                        self.pending_state = None;
                    }
                    if took_mle {
                        self.pending_mle = None;
                    }
                    self.measurements.drain(..took_meas);
                    self.encode_buffer = out;
                }
            }
        }
        frames
    }

    /// The earliest time (ns) at which `poll_transmit` can send something, given the state
    /// interval and the bits the bucket will have, counting a state as pending when
    /// `state_expected` even if none was pushed yet (for a caller that reads the newest state
    /// only when it runs); `None` when nothing is pending (or it can never fit). Never later
    /// than the first time `poll_transmit` would send, but it may be earlier (a rule it
    /// simplifies holds the frame back) or already past, so a caller's timer must not spin on
    /// it: the stage uses it as a soft timer, which in flight the host keeps ≥ 1 ms ahead.
    pub fn earliest_transmit_ns(&self, now_ns: u64, state_expected: bool) -> Option<u64> {
        let overhead = self.config.link_overhead_bytes;
        let base = self.bucket.last_refill_ns().unwrap_or(now_ns);
        let at_bits = |bytes: usize| self.bucket.time_until_ns((bytes * 8) as f64).map(|dt| base.saturating_add(dt));
        let mut earliest: Option<u64> = None;
        let mut consider = |t: Option<u64>| {
            if let Some(t) = t {
                earliest = Some(earliest.map_or(t, |e: u64| e.min(t)));
            }
        };
        let state_frame = MIN_FRAME_LEN + crate::wire::STATE_RECORD_LEN + overhead;
        if self.pending_state.is_some() || state_expected {
            let min_interval_ns = (self.config.state_min_interval_s.max(0.0) * 1e9) as u64;
            let due = self.last_state_sent_ns.map_or(now_ns, |t| t.saturating_add(min_interval_ns));
            consider(at_bits(state_frame).map(|t| t.max(due)));
        }
        if self.pending_mle.is_some() {
            consider(at_bits(MIN_FRAME_LEN + crate::wire::MLE_RECORD_LEN + overhead));
        }
        if !self.measurements.is_empty() {
            let reserve = if self.pending_state.is_some() || self.last_state_sent_ns.is_some() { state_frame } else { 0 };
            consider(at_bits(MIN_FRAME_LEN + crate::wire::MEASUREMENT_RECORD_LEN + overhead + reserve));
        }
        earliest
    }

    /// A frame from the link at `now_ns`: authenticated, replay-checked and decoded, or
    /// rejected and counted.
    pub fn on_frame(&mut self, bytes: &[u8], now_ns: u64) -> Result<Received, FrameError> {
        let r = self.accept(bytes, now_ns);
        match &r {
            Ok(rx) => {
                self.counters.frames_accepted += 1;
                self.counters.measurements_received += rx.measurements.len() as u64;
                self.counters.states_received += rx.states.len() as u64;
                self.counters.mle_received += rx.mle_shares.len() as u64;
            }
            Err(e) => {
                tracing::debug!(error = %e, "radio frame rejected");
                self.counters.count(*e);
            }
        }
        r
    }

    fn accept(&mut self, bytes: &[u8], now_ns: u64) -> Result<Received, FrameError> {
        let frame = decode_frame(&self.auth, bytes, self.config.mtu_bytes)?;
        if frame.sender == self.config.agent_id {
            return Err(FrameError::OwnEcho);
        }
        let slot = self.windows.get_mut(usize::from(frame.sender)).ok_or(FrameError::Malformed)?;
        if slot.as_ref().is_some_and(|w| !w.check(frame.counter)) {
            return Err(FrameError::Replayed);
        }
        // An authenticated frame not seen before: its send stamp measures the sender's clock.
        let sent_ns = i128::from(frame.counter) << COUNTER_SHIFT;
        let lead_ns = sent_ns - i128::from(now_ns);
        let estimate = self.clocks.entry(frame.sender).or_insert_with(ClockEstimate::new);
        estimate.record(i64::try_from(lead_ns).unwrap_or(if lead_ns < 0 { i64::MIN } else { i64::MAX }));
        let tolerance_ns = (self.config.max_frame_age_s > 0.0).then_some((self.config.max_frame_age_s * 1e9) as i128);
        if let Some(tolerance_ns) = tolerance_ns {
            if lead_ns.abs() > tolerance_ns {
                let offset_ns = estimate.offset_ns();
                if estimate.measured < MIN_CLOCK_SAMPLES_FOR_SKEW || i128::from(offset_ns).abs() <= tolerance_ns {
                    return Err(FrameError::Stale);
                }
                estimate.dropped_clock_skew += 1;
                if estimate.last_warned_ns.is_none_or(|t| now_ns.saturating_sub(t) >= CLOCK_WARN_INTERVAL_NS) {
                    estimate.last_warned_ns = Some(now_ns);
                    tracing::warn!(
                        teammate = frame.sender,
                        offset_s = offset_ns as f64 * 1e-9,
                        tolerance_s = self.config.max_frame_age_s,
                        dropped = estimate.dropped_clock_skew,
                        "dropping the teammate's radio frames: its clock is off by more than the tolerance \
                         (check both robots' chronyc tracking and the launch files' mission_epoch)"
                    );
                }
                return Err(FrameError::ClockSkew);
            }
        }
        match slot {
            Some(w) => w.accept(frame.counter),
            None => *slot = Some(ReplayWindow::new(frame.counter, self.config.replay_window)),
        }
        let agent = frame.sender;
        let mut rx = Received { counter: frame.counter, ..Received::default() };
        for r in frame.records {
            match r {
                Record::Measurement(measurement) => rx.measurements.push(TeamMeasurement { agent, measurement }),
                Record::State(state) => rx.states.push(NeighborState { agent, state, received_ns: now_ns }),
                Record::Mle(mle) => rx.mle_shares.push(MleShare { agent, mle }),
            }
        }
        Ok(rx)
    }
}
