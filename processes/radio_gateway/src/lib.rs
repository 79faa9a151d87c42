//! Radio gateway stage: shares own measurements, state and MLE with the team over an
//! authenticated, replay-protected, bandwidth-budgeted link (XBee API mode 2 or UDP), and
//! delivers the team's.
//!
//! # Wire format, version 2
//!
//! All integers little-endian; floats IEEE 754 little-endian.
//!
//! ```text
//! offset  size  field
//! 0       1     version = 2
//! 1       1     sender agent id
//! 2       8     counter (u64): mission time in 1024-ns units, +1 if two frames share a unit
//! 10      1     record count n
//! 11      …     n records, each starting with its type byte
//! end−16  16    tag = HMAC-SHA-256(team key, bytes 0 … end−17), first 16 bytes
//! ```
//!
//! | type | record | bytes | body after the type byte |
//! |---|---|---|---|
//! | 0x01 | measurement | 43 | sensor kind u8 (0 MOX, 1 MPS), flags u8 (bit 0 compensated), seq u64 (the measuring agent's measurement sequence), stamp u64 ns, value f32, raw value f32, f_s f32 Hz, position 3×f32 m |
//! | 0x02 | state | 33 | stamp u64 ns, position 3×f32 m, velocity 3×f32 m/s |
//! | 0x03 | MLE | 73 | stamp u64 ns, α = [x_s, y_s, z_s, Q, v, θ, D, τ] 8×f64 |
//!
//! A frame is 27 bytes plus its records and never exceeds the MTU (256 bytes by default, the
//! XBee-PRO 900HP's maximum RF payload): a full frame holds 5 measurements, or a state, an MLE
//! and 2 measurements. Positions and concentrations travel as f32 (0.1 mm at 1 km, 7 digits);
//! the MLE travels as f64 because the estimator resamples around it.
//!
//! A receiver rejects, counting each cause (`GatewayCounters::rejected_*`): frames longer than
//! the MTU, other versions, record lengths that do not add up (truncated or trailing bytes),
//! unknown record types or sensor kinds, a tag that does not verify (spoofed or tampered),
//! non-finite values, its own frames, counters already seen or left of the per-sender 64-frame
//! window (replayed), and counters more than `max_frame_age_s` from its mission time: stale
//! (this bounds replays to a receiver that restarted and lost its windows), or, when the sender's
//! clock is off, clock skew. Nothing from a rejected frame is delivered.
//!
//! # Clocks
//!
//! The counter is the sender's mission time, on the team's time base (the system clocks on GPS
//! time, minus the launch files' mission epoch: `runtime::clock`). Every authenticated frame not
//! replayed measures the sender's clock: send stamp − receive time. The largest over the
//! sender's last 32 frames is its offset estimate ([`Gateway::teammate_clocks`]; radio delays
//! only lower a sample). `max_frame_age_s` is the stack's clock tolerance: a frame further than
//! that from our time is dropped, counted as `rejected_clock_skew` (with a warning at most every
//! 10 s naming the teammate, its offset and the tolerance) when the sender's offset estimate is
//! beyond the tolerance too, after 4 frames, otherwise as `rejected_stale`. The offsets are in the
//! gateway's `Health` (`teammate_clocks`) and in `demait status`.
//!
//! # Modules
//!
//! [`wire`] (format), [`replay`] (window), [`budget`] (token bucket), [`xbee`] (API mode 2),
//! [`link`] (transports), [`Gateway`] (the algorithm), [`stage`] (the runtime adapter), [`bench`].
//!
//! Version 2 added to the measurement record the sender's sequence number (receivers deduplicate
//! team measurements on it), the compensation flag and f_s, so that a teammate's measurement
//! arrives as the same `ipc_types::Measurement` its own estimator saw.
#![warn(missing_docs)]

pub mod bench;
pub mod budget;
mod gateway;
pub mod link;
pub mod replay;
pub mod stage;
pub mod wire;
pub mod xbee;

pub use gateway::{DropPolicy, Gateway, GatewayCounters, MleShare, NeighborState, PushError, Received, TeamMeasurement, TeammateClock};

use serde::{Deserialize, Serialize};

/// Radio gateway configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// This agent's id on the wire (0–255; frames carrying it are our own).
    pub agent_id: u8,
    /// Largest frame (bytes). 256: the XBee-PRO 900HP's maximum RF payload (NP).
    pub mtu_bytes: usize,
    /// Link bytes added to every frame (bytes), charged to the budget. 18: an XBee Transmit
    /// Request's delimiter, length, 14-byte header and checksum (escaping adds ~3 % more).
    pub link_overhead_bytes: usize,
    /// This agent's share of the link (bit/s). 8000: the 900HP's 200 kbit/s RF rate yields a
    /// few tens of kbit/s of payload in practice; shared by up to 5 agents with margin. The
    /// default traffic (5 Hz state, 1 Hz MLE, 2.5 measurements/s) needs ~4.6 kbit/s (43-byte measurement records since wire version 2).
    pub bandwidth_bit_s: f64,
    /// Token bucket depth (bytes). 548 = two full frames with overhead: a state and an MLE can
    /// leave together after a quiet spell without letting bursts starve the channel.
    pub burst_bytes: usize,
    /// Shortest interval between two own states (s). 0.2 s = 5 Hz: at 5 m/s a neighbour's
    /// position is then at most ~1 m old for ORCA, and the controller's 50 Hz states are thinned.
    pub state_min_interval_s: f64,
    /// Own measurements waiting for air time. 64 = ~25 s of both sensors' output: a longer
    /// backlog is older than `max_measurement_age_s` anyway.
    pub measurement_queue_capacity: usize,
    /// What to drop when that queue is full. `Newest` (tail drop), as the issue asks: the
    /// estimator is recursive, older measurements are as informative as new ones.
    pub measurement_drop: DropPolicy,
    /// Own measurements older than this are not sent (s). 30 s: beyond that the receivers'
    /// beliefs have moved on and the air time is better spent on fresh data.
    pub max_measurement_age_s: f64,
    /// Per-sender replay window (frames, 1–64). 64: XBee broadcasts are not reordered by more
    /// than a few frames; UDP on one Wi-Fi hop neither.
    pub replay_window: u32,
    /// The clock tolerance (s): frames whose counter is further than this from our mission time
    /// are rejected, as clock skew when the sender's measured offset is beyond it too; 0
    /// disables. 30 s: GPS-disciplined clocks agree to well under 1 ms and radio delays (the
    /// simulated channel queues up to 2 s) stay far below it, while a replay to a receiver that
    /// lost its windows is confined to the last 30 s. The controller's `neighbour_max_age_s` (2 s)
    /// is the tighter requirement on the clocks: see the README's "Flying it".
    pub max_frame_age_s: f64,
    /// Most frames produced per `poll_transmit` call. 8 bounds the work of one call.
    pub max_frames_per_poll: usize,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            agent_id: 0,
            mtu_bytes: 256,
            link_overhead_bytes: xbee::TRANSMIT_REQUEST_OVERHEAD,
            bandwidth_bit_s: 8000.0,
            burst_bytes: 2 * (256 + xbee::TRANSMIT_REQUEST_OVERHEAD),
            state_min_interval_s: 0.2,
            measurement_queue_capacity: 64,
            measurement_drop: DropPolicy::Newest,
            max_measurement_age_s: 30.0,
            replay_window: 64,
            max_frame_age_s: 30.0,
            max_frames_per_poll: 8,
        }
    }
}
