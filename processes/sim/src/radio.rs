//! The inter-agent radio channel: XBee-like broadcast with range-dependent loss, delay,
//! a shared bandwidth and configurable blackouts.
//!
//! Model:
//! * Broadcast: a frame sent by one agent is offered to every other agent.
//! * One shared RF channel (XBee 900 MHz modules on one network take turns): a frame occupies it
//!   for `(bytes + overhead) · 8 / bit_rate` seconds; frames queue FIFO behind each other. A frame
//!   that would wait longer than `max_queue_delay_s` is dropped (congestion).
//! * Delivery time = start of transmission + airtime + `base_delay_s`.
//! * Loss per receiver, decided at send time from the positions then:
//!   `p(d) = base_loss + (1 − base_loss) / (1 + exp(−(d − d_50) / width))`, and `p = 1` during a
//!   blackout window or with `blackout = true`.

use std::collections::BTreeMap;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Radio channel settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RadioConfig {
    /// Loss probability at zero range (interference, collisions). 0.02: a few percent of XBee
    /// frames are lost even at close range without acknowledged retries.
    pub base_loss_probability: f64,
    /// Distance at which half the frames are lost (m). 150 m: a 900 MHz XBee with the small
    /// antennas of a drone, close to the ground, through multipath; a 50 m area (≤ 71 m
    /// diagonal) then loses ≈ 4 %, a 150 m area up to ~ 75 % at the far corners.
    pub loss_midpoint_m: f64,
    /// Width of the logistic loss edge (m). 20 m.
    pub loss_width_m: f64,
    /// Fixed latency (s): serial link to the module + processing. 10 ms.
    pub base_delay_s: f64,
    /// Effective shared bit rate (bit/s). 20 000: the XBee-PRO 900HP at its 200 kbit/s RF rate
    /// delivers tens of kbit/s after API framing, CSMA and the 9600-115200 baud serial link.
    pub bit_rate_bps: f64,
    /// Per-frame overhead on the air (B): API frame + MAC header + CRC. 20 B.
    pub overhead_bytes: usize,
    /// Largest payload (B); larger frames are dropped. 256 B, the XBee 900HP's maximum RF
    /// payload; the gateway must fragment above it.
    pub max_frame_bytes: usize,
    /// Longest a frame may wait for the channel before it is dropped (s). 2 s.
    pub max_queue_delay_s: f64,
    /// Total blackout: nothing is delivered.
    pub blackout: bool,
    /// Blackout windows `[start_s, end_s)` in mission time (s).
    pub blackout_windows_s: Vec<[f64; 2]>,
}

impl Default for RadioConfig {
    fn default() -> Self {
        Self {
            base_loss_probability: 0.02,
            loss_midpoint_m: 150.0,
            loss_width_m: 20.0,
            base_delay_s: 0.01,
            bit_rate_bps: 20_000.0,
            overhead_bytes: 20,
            max_frame_bytes: 256,
            max_queue_delay_s: 2.0,
            blackout: false,
            blackout_windows_s: Vec::new(),
        }
    }
}

impl RadioConfig {
    /// Loss probability at range `distance_m` outside blackouts.
    pub fn loss_probability(&self, distance_m: f64) -> f64 {
        let base = self.base_loss_probability.clamp(0.0, 1.0);
        let width = self.loss_width_m.max(1e-6);
        let edge = 1.0 / (1.0 + (-(distance_m - self.loss_midpoint_m) / width).exp());
        (base + (1.0 - base) * edge).clamp(0.0, 1.0)
    }

    fn in_blackout(&self, now_ns: u64) -> bool {
        let t = now_ns as f64 / 1e9;
        self.blackout || self.blackout_windows_s.iter().any(|w| t >= w[0] && t < w[1])
    }
}

/// A frame delivered to an agent.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RadioFrame {
    /// Sending agent.
    pub from: usize,
    /// Receiving agent.
    pub to: usize,
    /// The payload, unchanged.
    pub bytes: Vec<u8>,
    /// When it was handed to the sender's radio (ns).
    pub sent_ns: u64,
    /// When it arrives (ns).
    pub delivered_ns: u64,
}

/// Channel counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RadioCounters {
    /// Frames handed to the channel.
    pub frames_sent: u64,
    /// Per-receiver copies delivered.
    pub copies_delivered: u64,
    /// Per-receiver copies lost to range / interference.
    pub copies_lost_range: u64,
    /// Per-receiver copies lost to a blackout.
    pub copies_lost_blackout: u64,
    /// Frames dropped because the channel was congested.
    pub frames_dropped_congestion: u64,
    /// Frames dropped because they were larger than `max_frame_bytes`.
    pub frames_dropped_oversized: u64,
    /// Frames from an agent index that does not exist.
    pub frames_rejected_sender: u64,
}

/// The channel.
#[derive(Debug, Clone)]
pub struct Radio {
    config: RadioConfig,
    positions_m: Vec<[f64; 3]>,
    rng: ChaCha8Rng,
    channel_free_ns: u64,
    /// In flight, keyed by (delivery time, sequence, receiver) for a deterministic order.
    in_flight: BTreeMap<(u64, u64, usize), RadioFrame>,
    sequence: u64,
    counters: RadioCounters,
}

fn seconds_to_ns(s: f64) -> u64 {
    if s.is_finite() && s > 0.0 {
        (s * 1e9).round() as u64
    } else {
        0
    }
}

impl Radio {
    /// A channel between `agent_count` agents (all at the origin until positions are set).
    pub fn new(config: RadioConfig, agent_count: usize, rng: ChaCha8Rng) -> Self {
        Self {
            config,
            positions_m: vec![[0.0; 3]; agent_count],
            rng,
            channel_free_ns: 0,
            in_flight: BTreeMap::new(),
            sequence: 0,
            counters: RadioCounters::default(),
        }
    }

    /// Update the agents' antenna positions (ENU, m); extra entries are ignored.
    pub fn set_positions(&mut self, positions_m: &[[f64; 3]]) {
        for (dst, src) in self.positions_m.iter_mut().zip(positions_m) {
            *dst = *src;
        }
    }

    /// The settings.
    pub fn config(&self) -> &RadioConfig {
        &self.config
    }

    /// Change the settings (e.g. a test switching on a blackout).
    pub fn set_config(&mut self, config: RadioConfig) {
        self.config = config;
    }

    /// The counters.
    pub fn counters(&self) -> &RadioCounters {
        &self.counters
    }

    /// Broadcast `bytes` from agent `from` at `now_ns`.
    pub fn send(&mut self, from: usize, bytes: &[u8], now_ns: u64) {
        if from >= self.positions_m.len() {
            self.counters.frames_rejected_sender += 1;
            return;
        }
        self.counters.frames_sent += 1;
        if bytes.len() > self.config.max_frame_bytes {
            self.counters.frames_dropped_oversized += 1;
            return;
        }
        let start = now_ns.max(self.channel_free_ns);
        if start - now_ns > seconds_to_ns(self.config.max_queue_delay_s) {
            self.counters.frames_dropped_congestion += 1;
            return;
        }
        let bits = ((bytes.len() + self.config.overhead_bytes) * 8) as f64;
        let airtime_ns = seconds_to_ns(bits / self.config.bit_rate_bps.max(1.0));
        self.channel_free_ns = start + airtime_ns;
        let delivered_ns = start + airtime_ns + seconds_to_ns(self.config.base_delay_s);
        let blackout = self.config.in_blackout(now_ns);
        let sender = self.positions_m[from];
        let sequence = self.sequence;
        self.sequence += 1;
        for to in 0..self.positions_m.len() {
            if to == from {
                continue;
            }
            // Draw for every receiver, even in a blackout, so that the random stream (and so the
            // rest of the mission) does not depend on the blackout setting.
            let u: f64 = self.rng.gen();
            if blackout {
                self.counters.copies_lost_blackout += 1;
                continue;
            }
            let p = self.positions_m[to];
            let d = ((p[0] - sender[0]).powi(2) + (p[1] - sender[1]).powi(2) + (p[2] - sender[2]).powi(2)).sqrt();
            if u < self.config.loss_probability(d) {
                self.counters.copies_lost_range += 1;
                continue;
            }
            self.in_flight
                .insert((delivered_ns, sequence, to), RadioFrame { from, to, bytes: bytes.to_vec(), sent_ns: now_ns, delivered_ns });
        }
    }

    /// Frames arriving at or before `now_ns`, in arrival order.
    pub fn deliver(&mut self, now_ns: u64) -> Vec<RadioFrame> {
        let later = self.in_flight.split_off(&(now_ns.saturating_add(1), 0, 0));
        let due = std::mem::replace(&mut self.in_flight, later);
        self.counters.copies_delivered += due.len() as u64;
        due.into_values().collect()
    }

    /// When the next frame arrives, if any is in flight.
    pub fn next_delivery_ns(&self) -> Option<u64> {
        self.in_flight.keys().next().map(|k| k.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn radio(config: RadioConfig) -> Radio {
        Radio::new(config, 3, ChaCha8Rng::seed_from_u64(5))
    }

    #[test]
    fn loss_rate_matches_logistic_at_range() {
        for d in [0.0, 140.0, 150.0, 170.0] {
            let mut r = radio(RadioConfig { max_queue_delay_s: 1e9, ..Default::default() });
            r.set_positions(&[[0.0; 3], [d, 0.0, 0.0], [0.0, d, 0.0]]);
            let n = 10_000u64;
            for i in 0..n {
                r.send(0, &[1, 2, 3], i * 1_000_000_000);
            }
            let p = r.config().loss_probability(d);
            let lost = r.counters().copies_lost_range as f64 / (2 * n) as f64;
            let se = (p * (1.0 - p) / (2 * n) as f64).sqrt();
            assert!((lost - p).abs() < 4.0 * se + 1e-9, "d {d}: lost {lost} vs {p}");
        }
        let c = RadioConfig::default();
        assert!((c.loss_probability(150.0) - (0.02 + 0.98 * 0.5)).abs() < 1e-12);
    }

    #[test]
    fn delay_is_base_plus_airtime_and_bandwidth_queues() {
        let mut r = radio(RadioConfig { base_loss_probability: 0.0, ..Default::default() });
        r.set_positions(&[[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]);
        // 80 + 20 B = 800 bit at 20 kbit/s = 40 ms, + 10 ms.
        r.send(0, &[0u8; 80], 0);
        r.send(1, &[0u8; 80], 0);
        assert!(r.deliver(49_999_999).is_empty());
        let first = r.deliver(50_000_000);
        assert_eq!(first.len(), 2);
        assert!(first.iter().all(|f| f.from == 0 && f.delivered_ns == 50_000_000));
        // The second frame waited for the first: arrives 40 ms later.
        let second = r.deliver(90_000_000);
        assert_eq!(second.len(), 2);
        assert!(second.iter().all(|f| f.from == 1 && f.delivered_ns == 90_000_000));
        assert_eq!(second.iter().map(|f| f.to).collect::<Vec<_>>(), vec![0, 2]);
    }

    #[test]
    fn congestion_oversize_and_blackout() {
        let mut r = radio(RadioConfig { base_loss_probability: 0.0, ..Default::default() });
        // 256 + 20 B = 110.4 ms each: after ~19 frames the queue exceeds 2 s.
        for _ in 0..40 {
            r.send(0, &[0u8; 256], 0);
        }
        assert!(r.counters().frames_dropped_congestion > 15);
        r.send(0, &[0u8; 257], 0);
        assert_eq!(r.counters().frames_dropped_oversized, 1);
        let mut b = radio(RadioConfig { blackout_windows_s: vec![[1.0, 2.0]], ..Default::default() });
        b.send(0, &[1], 1_500_000_000);
        assert_eq!(b.counters().copies_lost_blackout, 2);
        assert!(b.deliver(u64::MAX).is_empty());
        b.send(0, &[1], 2_500_000_000);
        assert!(!b.deliver(u64::MAX).is_empty());
    }
}
