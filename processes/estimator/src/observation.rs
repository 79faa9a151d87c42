//! Observations (the filter's untrusted input), their validation, and duplicate detection.

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::MAX_AGENTS;

/// Number of sensor kinds (MOX, MPS).
pub const SENSOR_KIND_COUNT: usize = 2;

/// Sequence numbers kept per source for duplicate detection: an observation more than this many
/// sequence numbers behind the newest one of its source can no longer be told from a replay and is
/// rejected as `TooOld`. 128: the sensor ingest numbers samples by their time in 10 ms units, so
/// this is 1.28 s of reordering per source (not 128 samples): enough for in-order radio delivery,
/// short for a teammate's measurement that arrives later than that (it is rejected and counted;
/// widening the window changes the snapshot layout that travels in the belief).
pub const DEDUP_WINDOW: u64 = 128;

/// The two gas sensors of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum SensorKind {
    /// Metal-oxide sensor: slow, hysteretic.
    Mox = 0,
    /// NevadaNano Molecular Property Spectrometer: one reading every 2 s.
    Mps = 1,
}

impl SensorKind {
    /// Index 0 (MOX) or 1 (MPS).
    pub fn index(self) -> usize {
        self as usize
    }

    /// Inverse of `index`.
    pub fn from_index(index: usize) -> Option<Self> {
        match index {
            0 => Some(Self::Mox),
            1 => Some(Self::Mps),
            _ => None,
        }
    }
}

/// One gas observation, own or received from a teammate.
///
/// Values are in encounters per sample (the unit of eq 12's Poisson count: ⌈z⌉ is compared with
/// ẑ / f_s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Observation {
    /// Robot that made the observation (0..MAX_AGENTS).
    pub agent_id: u32,
    /// Sensor that made it.
    pub sensor: SensorKind,
    /// Per-(agent, sensor) sequence number: (agent, sensor, seq) identifies the observation.
    pub seq: u64,
    /// When the sample was taken (ns since mission epoch).
    pub stamp_ns: u64,
    /// Sensor position in the local ENU frame (m).
    pub position_m: [f64; 3],
    /// Lag-compensated value (encounters per sample), used when `sensor_dynamics` is off.
    pub compensated_value: f64,
    /// Raw sensor value (encounters per sample), used with eq 11 when `sensor_dynamics` is on.
    pub raw_value: f64,
    /// The sensor's sample rate f_s (Hz); 0 = unknown, use the configured one.
    pub sample_rate_hz: f64,
}

/// Why an observation was not folded into the belief.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, thiserror::Error)]
#[repr(u8)]
pub enum RejectReason {
    /// Agent id ≥ MAX_AGENTS.
    #[error("agent id out of range")]
    UnknownAgent = 0,
    /// A value is NaN or infinite.
    #[error("value is not finite")]
    NonFiniteValue = 1,
    /// A value is ≤ −1 (⌈z⌉ < 0) or above `max_value`.
    #[error("value out of range")]
    ValueOutOfRange = 2,
    /// A position coordinate is NaN or infinite.
    #[error("position is not finite")]
    NonFinitePosition = 3,
    /// The position is outside the accepted region.
    #[error("position out of range")]
    PositionOutOfRange = 4,
    /// f_s is negative, non-finite or above 1 kHz.
    #[error("sample rate invalid")]
    InvalidSampleRate = 5,
    /// The same (agent, sensor, seq) was already accepted.
    #[error("duplicate observation")]
    Duplicate = 6,
    /// More than `DEDUP_WINDOW` sequence numbers behind its source's newest.
    #[error("observation too old to deduplicate")]
    TooOld = 7,
    /// Stamped more than `future_tolerance_s` after the update time.
    #[error("observation stamped in the future")]
    FromFuture = 8,
    /// The queue between two updates is full.
    #[error("observation queue full")]
    QueueFull = 9,
}

/// Number of `RejectReason` variants.
pub const REJECT_REASON_COUNT: usize = 10;

impl RejectReason {
    /// All variants, in discriminant order.
    pub const ALL: [RejectReason; REJECT_REASON_COUNT] = [
        RejectReason::UnknownAgent,
        RejectReason::NonFiniteValue,
        RejectReason::ValueOutOfRange,
        RejectReason::NonFinitePosition,
        RejectReason::PositionOutOfRange,
        RejectReason::InvalidSampleRate,
        RejectReason::Duplicate,
        RejectReason::TooOld,
        RejectReason::FromFuture,
        RejectReason::QueueFull,
    ];
}

/// Largest accepted sample rate (Hz): no gas sensor samples faster.
pub const MAX_SAMPLE_RATE_HZ: f64 = 1000.0;

/// Checks an observation's fields against the configuration (not duplicates).
pub fn validate(obs: &Observation, config: &Config) -> Result<(), RejectReason> {
    if obs.agent_id as usize >= MAX_AGENTS {
        return Err(RejectReason::UnknownAgent);
    }
    if !obs.compensated_value.is_finite() || !obs.raw_value.is_finite() {
        return Err(RejectReason::NonFiniteValue);
    }
    // ⌈z⌉ must be ≥ 0: values in (−1, 0] (compensation noise) count as 0 encounters.
    for v in [obs.compensated_value, obs.raw_value] {
        if v <= -1.0 || v > config.max_value {
            return Err(RejectReason::ValueOutOfRange);
        }
    }
    if obs.position_m.iter().any(|p| !p.is_finite()) {
        return Err(RejectReason::NonFinitePosition);
    }
    let m = config.position_margin_m;
    let p = &config.prior;
    let [x, y, z] = obs.position_m;
    if x < p.lower[0] - m
        || x > p.upper[0] + m
        || y < p.lower[1] - m
        || y > p.upper[1] + m
        || z < config.height_range_m[0]
        || z > config.height_range_m[1]
    {
        return Err(RejectReason::PositionOutOfRange);
    }
    if !obs.sample_rate_hz.is_finite() || obs.sample_rate_hz < 0.0 || obs.sample_rate_hz > MAX_SAMPLE_RATE_HZ {
        return Err(RejectReason::InvalidSampleRate);
    }
    Ok(())
}

/// Duplicate detection for one (agent, sensor) source: the newest sequence number seen and a
/// bitmap of the `DEDUP_WINDOW` sequence numbers at and below it. Fixed size (travels in snapshots).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(C)]
pub struct SeqWindow {
    /// 1 once any observation of this source was accepted.
    pub any: u64,
    /// Newest accepted sequence number.
    pub newest: u64,
    /// Bit i set ⇔ `newest − i` was accepted.
    pub bits: [u64; 2],
}

impl SeqWindow {
    fn bit(&self, i: u64) -> bool {
        (self.bits[(i / 64) as usize] >> (i % 64)) & 1 == 1
    }

    fn set(&mut self, i: u64) {
        self.bits[(i / 64) as usize] |= 1 << (i % 64);
    }

    fn shift(&mut self, by: u64) {
        if by >= DEDUP_WINDOW {
            self.bits = [0, 0];
        } else if by >= 64 {
            self.bits = [0, self.bits[0] << (by - 64)];
        } else if by > 0 {
            self.bits = [self.bits[0] << by, (self.bits[1] << by) | (self.bits[0] >> (64 - by))];
        }
    }

    /// Whether `seq` would be accepted (not a duplicate, not too old), without recording it.
    pub fn check(&self, seq: u64) -> Result<(), RejectReason> {
        if self.any == 0 || seq > self.newest {
            return Ok(());
        }
        let behind = self.newest - seq;
        if behind >= DEDUP_WINDOW {
            return Err(RejectReason::TooOld);
        }
        if self.bit(behind) {
            return Err(RejectReason::Duplicate);
        }
        Ok(())
    }

    /// Records `seq` if accepted.
    pub fn accept(&mut self, seq: u64) -> Result<(), RejectReason> {
        self.check(seq)?;
        if self.any == 0 {
            self.any = 1;
            self.newest = seq;
            self.bits = [1, 0];
        } else if seq > self.newest {
            self.shift(seq - self.newest);
            self.newest = seq;
            self.set(0);
        } else {
            self.set(self.newest - seq);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// Against a reference set: every seq within the window is accepted exactly once in any order.
        #[test]
        fn window_accepts_each_seq_once(seqs in proptest::collection::vec(0u64..300, 1..200)) {
            let mut w = SeqWindow::default();
            let mut seen = std::collections::BTreeSet::new();
            let mut newest: Option<u64> = None;
            for s in seqs {
                let r = w.accept(s);
                let too_old = newest.is_some_and(|n| s + DEDUP_WINDOW <= n);
                if too_old {
                    prop_assert_eq!(r, Err(RejectReason::TooOld));
                } else if seen.contains(&s) {
                    prop_assert_eq!(r, Err(RejectReason::Duplicate));
                } else {
                    prop_assert_eq!(r, Ok(()));
                    seen.insert(s);
                    newest = Some(newest.map_or(s, |n| n.max(s)));
                }
            }
        }
    }

    #[test]
    fn validation_reasons() {
        let c = Config::default();
        let ok = Observation {
            agent_id: 1,
            sensor: SensorKind::Mox,
            seq: 0,
            stamp_ns: 0,
            position_m: [10.0, 10.0, 2.0],
            compensated_value: 3.0,
            raw_value: 2.0,
            sample_rate_hz: 2.0,
        };
        assert_eq!(validate(&ok, &c), Ok(()));
        let cases: [(fn(&mut Observation), RejectReason); 8] = [
            (|o| o.agent_id = MAX_AGENTS as u32, RejectReason::UnknownAgent),
            (|o| o.compensated_value = f64::NAN, RejectReason::NonFiniteValue),
            (|o| o.raw_value = f64::INFINITY, RejectReason::NonFiniteValue),
            (|o| o.compensated_value = -1.0, RejectReason::ValueOutOfRange),
            (|o| o.raw_value = 1e7, RejectReason::ValueOutOfRange),
            (|o| o.position_m[2] = f64::NAN, RejectReason::NonFinitePosition),
            (|o| o.position_m[0] = 1e4, RejectReason::PositionOutOfRange),
            (|o| o.sample_rate_hz = -2.0, RejectReason::InvalidSampleRate),
        ];
        for (mutate, reason) in cases {
            let mut o = ok;
            mutate(&mut o);
            assert_eq!(validate(&o, &c), Err(reason));
        }
        // compensation noise just below zero is a zero count, not an error
        let mut o = ok;
        o.compensated_value = -0.4;
        assert_eq!(validate(&o, &c), Ok(()));
    }
}
