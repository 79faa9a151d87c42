//! The serial sensor driver as a pure state machine (time injected), and its clock mapping.
//!
//! The process owns the port (see [`crate::serial`]) and asks the driver what to do:
//!
//! ```text
//!            poll: retry due → Open
//!  Closed ─────────────────────────────► (caller opens) ─ on_opened ─► Open
//!    ▲  ▲                                   │ on_open_failed (back-off ×2)        │
//!    │  └───────────────────────────────────┘                                     │
//!    │  on_port_error (port vanished)  /  poll: no valid line for silence_timeout → Close
//!    └────────────────────────────────────────────────────────────────────────────┘
//! ```
//!
//! A sensor that goes silent is closed and reopened (a hung USB-serial adapter usually needs
//! re-enumeration); a port that disappears is retried with exponential back-off until it returns.

use crate::protocol::{DecodeCounters, LineDecoder, SensorLine};
use serde::{Deserialize, Serialize};

/// Driver timing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriverConfig {
    /// No valid line for this long (s) means the sensor went silent: close and reopen. 5 s is
    /// 2.5 periods of the slowest sensor (MPS, 2 s) so one lost line is not a silence.
    pub silence_timeout_s: f64,
    /// First retry delay after a failed open or a lost port (s). 0.5 s: a USB adapter
    /// re-enumerates in ~0.2–1 s.
    pub initial_retry_s: f64,
    /// Back-off ceiling (s). 10 s bounds the time to notice a returned port and the log rate.
    pub max_retry_s: f64,
}

impl Default for DriverConfig {
    fn default() -> Self {
        Self { silence_timeout_s: 5.0, initial_retry_s: 0.5, max_retry_s: 10.0 }
    }
}

/// What the caller should do with the port now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PortAction {
    /// Nothing: keep reading (or keep waiting).
    None,
    /// Try to open the port, then call `on_opened` or `on_open_failed`.
    Open,
    /// Close the port (the sensor went silent); the driver is already `Closed`.
    Close,
}

/// Port state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PortState {
    /// Not open; next attempt at `retry_at_ns`.
    Closed {
        /// When to try opening again (ns).
        retry_at_ns: u64,
    },
    /// Open and being read.
    Open {
        /// When it was opened (ns).
        opened_ns: u64,
        /// Last valid line (or the open time if none yet) (ns).
        last_line_ns: u64,
    },
}

/// Driver event counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DriverCounters {
    /// Successful opens.
    pub opens: u64,
    /// Failed open attempts.
    pub open_failures: u64,
    /// Read errors (the port disappeared).
    pub port_errors: u64,
    /// Times the sensor went silent while the port was open.
    pub silences: u64,
}

/// One serial sensor's driver.
#[derive(Debug, Clone)]
pub struct PortDriver {
    config: DriverConfig,
    state: PortState,
    retry_ns: u64,
    decoder: LineDecoder,
    counters: DriverCounters,
}

fn seconds_to_ns(s: f64) -> u64 {
    if s.is_finite() && s > 0.0 {
        (s * 1e9).min(u64::MAX as f64) as u64
    } else {
        0
    }
}

impl PortDriver {
    /// A closed driver whose first open is due immediately.
    pub fn new(config: DriverConfig) -> Self {
        Self {
            config,
            state: PortState::Closed { retry_at_ns: 0 },
            retry_ns: seconds_to_ns(config.initial_retry_s),
            decoder: LineDecoder::new(),
            counters: DriverCounters::default(),
        }
    }

    /// Current state.
    pub fn state(&self) -> PortState {
        self.state
    }

    /// Driver counters.
    pub fn counters(&self) -> DriverCounters {
        self.counters
    }

    /// Line decoder counters.
    pub fn decode_counters(&self) -> DecodeCounters {
        self.decoder.counters()
    }

    /// What to do now.
    pub fn poll(&mut self, now_ns: u64) -> PortAction {
        match self.state {
            PortState::Closed { retry_at_ns } if now_ns >= retry_at_ns => PortAction::Open,
            PortState::Closed { .. } => PortAction::None,
            PortState::Open { last_line_ns, .. } => {
                if now_ns.saturating_sub(last_line_ns) > seconds_to_ns(self.config.silence_timeout_s) {
                    self.counters.silences += 1;
                    tracing::warn!(silent_s = (now_ns - last_line_ns) as f64 * 1e-9, "sensor silent: reopening port");
                    self.decoder.reset();
                    // reopen right away: silence is not a failure of the open itself
                    self.state = PortState::Closed { retry_at_ns: now_ns };
                    PortAction::Close
                } else {
                    PortAction::None
                }
            }
        }
    }

    /// The caller opened the port.
    pub fn on_opened(&mut self, now_ns: u64) {
        self.counters.opens += 1;
        self.decoder.reset();
        self.state = PortState::Open { opened_ns: now_ns, last_line_ns: now_ns };
    }

    /// The caller failed to open the port: retry later, backing off.
    pub fn on_open_failed(&mut self, now_ns: u64) {
        self.counters.open_failures += 1;
        self.schedule_retry(now_ns);
    }

    /// A read failed: the port is gone. The partial line is dropped (counted truncated).
    pub fn on_port_error(&mut self, now_ns: u64) {
        self.counters.port_errors += 1;
        tracing::warn!("sensor port lost");
        self.decoder.reset();
        self.schedule_retry(now_ns);
    }

    fn schedule_retry(&mut self, now_ns: u64) {
        self.state = PortState::Closed { retry_at_ns: now_ns.saturating_add(self.retry_ns) };
        let max = seconds_to_ns(self.config.max_retry_s);
        self.retry_ns = self.retry_ns.saturating_mul(2).min(max).max(1);
    }

    /// Bytes read from the port at `now_ns`; complete lines are appended to `out`.
    pub fn on_bytes(&mut self, bytes: &[u8], now_ns: u64, out: &mut Vec<SensorLine>) {
        let before = out.len();
        self.decoder.push(bytes, out);
        if out.len() > before {
            if let PortState::Open { last_line_ns, .. } = &mut self.state {
                *last_line_ns = now_ns.max(*last_line_ns);
            }
            // a valid line proves the port works: the next loss starts the back-off afresh
            self.retry_ns = seconds_to_ns(self.config.initial_retry_s);
        }
    }
}

/// Maps a sensor's own clock (ms since power-up) to mission time (ns).
///
/// The offset `host_receive − sensor_clock` is the transport latency plus the clock offset; the
/// smallest one seen is the best estimate (a min-latency filter). It is allowed to creep up at
/// `drift_allowance` (relative) so that a sensor clock running slow does not pin it, and reset
/// when the sensor clock runs backwards (the sensor restarted) or the mapped stamp would be more
/// than `max_latency_ns` older than its receipt.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorClock {
    /// `mission_ns − sensor_ns` estimate, and the host time and sensor clock of the last update.
    state: Option<(i128, u64, u64)>,
    drift_allowance: f64,
    max_latency_ns: u64,
    resets: u64,
}

impl SensorClock {
    /// A clock with `drift_allowance` (e.g. 1e-4 = 100 ppm) and `max_latency_ns`.
    pub fn new(drift_allowance: f64, max_latency_ns: u64) -> Self {
        Self { state: None, drift_allowance: drift_allowance.max(0.0), max_latency_ns, resets: 0 }
    }

    /// Times the mapping was reset after a sensor restart or a stale offset.
    pub fn resets(&self) -> u64 {
        self.resets
    }

    /// Forget the mapping (port reconnected).
    pub fn reset(&mut self) {
        self.state = None;
    }

    /// Mission time (ns) of a sample with `sensor_clock_ms` received at `host_now_ns`, and
    /// whether the sensor clock restarted (ran backwards) with this sample.
    pub fn map(&mut self, sensor_clock_ms: u64, host_now_ns: u64) -> (u64, bool) {
        let sensor_ns = u64::try_from(u128::from(sensor_clock_ms) * 1_000_000).unwrap_or(u64::MAX);
        let candidate = i128::from(host_now_ns) - i128::from(sensor_ns);
        let mut restarted = false;
        let offset = match self.state {
            None => candidate,
            Some((offset, last_host, last_sensor)) => {
                if sensor_ns < last_sensor {
                    restarted = true;
                    self.resets += 1;
                    candidate
                } else {
                    let elapsed = host_now_ns.saturating_sub(last_host) as f64;
                    let crept = offset + (elapsed * self.drift_allowance) as i128;
                    let best = crept.min(candidate);
                    if candidate - best > i128::from(self.max_latency_ns) {
                        self.resets += 1;
                        candidate
                    } else {
                        best
                    }
                }
            }
        };
        self.state = Some((offset, host_now_ns, sensor_ns));
        let stamp = (i128::from(sensor_ns) + offset).clamp(0, i128::from(host_now_ns));
        (stamp as u64, restarted)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::encode_line;

    const S: u64 = 1_000_000_000;

    fn line(clock_ms: u64) -> Vec<u8> {
        encode_line(&SensorLine { sensor_id: 1, sensor_clock_ms: clock_ms, raw_value: 1.0, status: 0 }).into_bytes()
    }

    #[test]
    fn silence_closes_and_reopens() {
        let mut d = PortDriver::new(DriverConfig::default());
        let mut out = Vec::new();
        assert_eq!(d.poll(0), PortAction::Open);
        d.on_opened(0);
        d.on_bytes(&line(0), S, &mut out);
        assert_eq!(d.poll(5 * S), PortAction::None);
        assert_eq!(d.poll(6 * S + 1), PortAction::Close);
        assert_eq!(d.counters().silences, 1);
        assert_eq!(d.poll(6 * S + 2), PortAction::Open);
    }

    #[test]
    fn lost_port_backs_off_then_recovers() {
        let mut d = PortDriver::new(DriverConfig::default());
        let mut out = Vec::new();
        d.on_opened(0);
        d.on_bytes(b"$DMS,1,2", 0, &mut out); // half a line when the port vanishes
        d.on_port_error(S);
        assert_eq!(d.decode_counters().truncated, 1);
        assert_eq!(d.poll(S + S / 4), PortAction::None);
        assert_eq!(d.poll(S + S / 2), PortAction::Open);
        d.on_open_failed(S + S / 2); // retry 1 s later
        assert_eq!(d.poll(2 * S + S / 2 - 1), PortAction::None);
        assert_eq!(d.poll(2 * S + S / 2), PortAction::Open);
        d.on_open_failed(2 * S + S / 2); // 2 s
        assert_eq!(d.poll(4 * S + S / 2), PortAction::Open);
        for k in 0..10 {
            d.on_open_failed(10 * S * k); // cap at 10 s
        }
        assert!(matches!(d.state(), PortState::Closed { retry_at_ns } if retry_at_ns == 100 * S));
        d.on_opened(100 * S);
        d.on_bytes(&line(5), 100 * S, &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(d.counters().opens, 2);
        assert_eq!(d.counters().port_errors, 1);
        // back-off reset by the valid line
        d.on_port_error(101 * S);
        assert!(matches!(d.state(), PortState::Closed { retry_at_ns } if retry_at_ns == 101 * S + S / 2));
    }

    #[test]
    fn clock_takes_min_latency_and_detects_restart() {
        let mut c = SensorClock::new(1e-4, S);
        // sensor clock 10 s at host 100 s + 30 ms latency
        let (t0, r0) = c.map(10_000, 100 * S + 30_000_000);
        assert!(!r0);
        assert_eq!(t0, 100 * S + 30_000_000);
        // next with 5 ms latency: the offset improves
        let (t1, _) = c.map(10_500, 100 * S + 505_000_000);
        assert_eq!(t1, 100 * S + 505_000_000);
        // a late one (80 ms) is stamped by the better offset
        let (t2, _) = c.map(11_000, 101 * S + 80_000_000);
        let expected = 101 * S + 5_000_000 + (575_000_000f64 * 1e-4) as u64;
        assert_eq!(t2, expected);
        // sensor restart: clock runs backwards
        let (t3, r3) = c.map(100, 102 * S);
        assert!(r3);
        assert_eq!(t3, 102 * S);
        assert_eq!(c.resets(), 1);
    }
}
