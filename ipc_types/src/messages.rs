//! The message structs. See the crate docs for units and conventions.

use iceoryx2::prelude::ZeroCopySend;
use iceoryx2_bb_derive_macros::{PlainOldDataWithoutPadding, Zeroable};
use iceoryx2_bb_elementary_traits::plain_old_data_without_padding::PlainOldDataWithoutPadding;
use iceoryx2_bb_elementary_traits::zeroable::Zeroable;

/// Number of source terms α = [x_s, y_s, z_s, Q, v, θ, D, τ].
pub const SOURCE_TERMS: usize = 8;
/// Largest particle count a [`Belief`] can carry.
pub const MAX_PARTICLES: usize = 20_000;
/// Largest cluster count (n_cp) a [`ClusteredBelief`] can carry.
pub const MAX_CLUSTERS: usize = 400;
/// Largest planning horizon T (waypoints per robot).
pub const MAX_HORIZON: usize = 10;
/// Largest team size.
pub const MAX_AGENTS: usize = 10;
/// Largest number of polynomial segments in a [`Trajectory`].
pub const MAX_SEGMENTS: usize = MAX_HORIZON;
/// Largest number of polynomial coefficients per segment and axis (degree ≤ 11).
pub const MAX_POLY_COEFFS: usize = 12;
/// Bytes reserved in a [`Belief`] for the estimator's own state (RNG, dedup tables, queued
/// observations and the window of evidence a collapsed belief is rebuilt from): 8 KiB plus
/// 1,024 evidence records of 88 bytes.
pub const BELIEF_STATE_BYTES: usize = 8192 + 1024 * 88;
/// Named counters in a [`Health`] message: the host's own (at most 4) and every counter of the
/// stage with the most (the radio gateway's 25 on an XBee), with room to spare. A host refuses
/// to run a stage whose counters do not fit (`runtime::health::check_counters`).
pub const HEALTH_COUNTERS: usize = 32;
/// Latency histograms summarised in a [`Health`] message: enough for the estimator's 4 input
/// hops, 4 output ages, its compute time and its own stage-recorded figures, with room to spare.
pub const HEALTH_LATENCIES: usize = 24;
/// Teammates whose clock offset a [`Health`] message reports (the radio gateway's): every other
/// robot of the largest team.
pub const HEALTH_TEAMMATE_CLOCKS: usize = MAX_AGENTS;
/// Bytes of a fixed-size ASCII name (counters, latency hops), NUL-padded.
pub const NAME_BYTES: usize = 24;
/// `next_wakeup_ns` value meaning "no timer pending".
pub const NO_WAKEUP: u64 = u64::MAX;

/// [`TickAck::every_tick`]: run the stage only for input or its timer.
pub const EVERY_TICK_NO: u32 = 0;
/// [`TickAck::every_tick`]: run the stage at every tick.
pub const EVERY_TICK_YES: u32 = 1;
/// [`TickAck::every_tick`]: at every tick, unless the master reports its writes to the stage's
/// external link (then as [`EVERY_TICK_NO`], plus the ticks where the master wrote to it).
pub const EVERY_TICK_UNLESS_LINK_REPORTED: u32 = 2;

/// Marker for every message type: plain old data, zero-copy, with a [`Header`] first.
pub trait Message: PlainOldDataWithoutPadding + core::fmt::Debug + Send + 'static {
    /// The common header.
    fn header(&self) -> &Header;
    /// The common header, mutable.
    fn header_mut(&mut self) -> &mut Header;
}

/// Returns a zero-initialised message on the heap (large messages would overflow the stack).
pub fn boxed_zeroed<T: Message>() -> Box<T> {
    let layout = std::alloc::Layout::new::<T>();
    // SAFETY: every `Message` is PlainOldDataWithoutPadding + Zeroable, so all-zero bytes are a
    // valid value; the layout is non-zero sized (a Header is always present).
    unsafe {
        let ptr = std::alloc::alloc_zeroed(layout) as *mut T;
        if ptr.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        Box::from_raw(ptr)
    }
}

/// The bytes of a message (for bit-identity checks and digests).
pub fn as_bytes<T: Message>(message: &T) -> &[u8] {
    // SAFETY: no padding (checked at compile time), so every byte is initialised.
    unsafe { core::slice::from_raw_parts(message as *const T as *const u8, core::mem::size_of::<T>()) }
}

macro_rules! message {
    ($ty:ident) => {
        impl Message for $ty {
            fn header(&self) -> &Header {
                &self.header
            }
            fn header_mut(&mut self) -> &mut Header {
                &mut self.header
            }
        }
    };
}

/// The header at the start of every message.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::Header::v1")]
pub struct Header {
    /// The robot the data is about (for relayed team data: the robot that measured it).
    pub agent: u32,
    /// Hot-swap generation of the publishing stage; consumers keep only the current epoch.
    pub epoch: u32,
    /// Sequence number of this data item from its origin (per agent and topic).
    pub seq: u64,
    /// When the data is valid (ns since mission epoch), e.g. a measurement's sample time.
    pub stamp_ns: u64,
    /// Stamp of the sensor sample that started this causal chain (for end-to-end latency).
    pub origin_ns: u64,
    /// When it was published (ns since mission epoch, from the stage's clock).
    pub sent_ns: u64,
}

/// Sensor kinds. Travels as a `u32` code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u32)]
pub enum SensorKind {
    /// Metal-oxide sensor: slow, hysteretic (eq 10), needs warm-up.
    Mox = 1,
    /// NevadaNano MPS: one reading every 2 s.
    Mps = 2,
}

impl SensorKind {
    /// The kind for a wire code, or `None` for an unknown code.
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Self::Mox),
            2 => Some(Self::Mps),
            _ => None,
        }
    }
    /// The wire code.
    pub fn code(self) -> u32 {
        self as u32
    }
}

/// A raw sensor sample (from the simulator, or recorded from a serial driver).
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::RawSensorSample::v1")]
pub struct RawSensorSample {
    /// Common header; `stamp_ns` is the sample time.
    pub header: Header,
    /// [`SensorKind`] code.
    pub sensor_kind: u32,
    /// Sensor instance id on this robot.
    pub sensor_id: u32,
    /// The sensor's own clock at the sample (ns), as reported by it.
    pub sensor_clock_ns: u64,
    /// Raw value in the sensor's units (before calibration).
    pub raw_value: f64,
    /// Sensor status word (0 = ok).
    pub status: u32,
    /// Reserved, zero.
    pub reserved: u32,
}
message!(RawSensorSample);

/// Measurement flag: `value` is hysteresis-compensated.
pub const MEASUREMENT_COMPENSATED: u32 = 1;

/// A gas measurement, own or received from a teammate.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::Measurement::v1")]
pub struct Measurement {
    /// Common header; `agent` measured it, `seq` is that agent's measurement sequence,
    /// `stamp_ns` is the sample time.
    pub header: Header,
    /// [`SensorKind`] code.
    pub sensor_kind: u32,
    /// `MEASUREMENT_*` flags.
    pub flags: u32,
    /// Sensor position at the sample time (ENU, m).
    pub position_m: [f64; 3],
    /// Calibrated value, compensated for sensor lag when `MEASUREMENT_COMPENSATED` is set.
    pub value: f64,
    /// Calibrated value before compensation.
    pub raw_value: f64,
    /// The sensor's sampling frequency f_s (Hz) used by eq 12.
    pub sample_rate_hz: f64,
}
message!(Measurement);

/// The robot's own state, from the autopilot's telemetry.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::VehicleState::v1")]
pub struct VehicleState {
    /// Common header; `stamp_ns` is the telemetry time.
    pub header: Header,
    /// Position (ENU, m).
    pub position_m: [f64; 3],
    /// Velocity (ENU, m/s).
    pub velocity_m_s: [f64; 3],
    /// Attitude quaternion `[w, x, y, z]`, world_from_body.
    pub attitude_wxyz: [f64; 4],
    /// Body rates (rad/s, body FLU).
    pub body_rates_rad_s: [f64; 3],
    /// 1 when armed.
    pub armed: u32,
    /// 1 when the autopilot is in OFFBOARD mode.
    pub offboard: u32,
}
message!(VehicleState);

/// A teammate's position and velocity, as received over the radio.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::NeighborState::v1")]
pub struct NeighborState {
    /// Common header; `agent` is the teammate, `stamp_ns` when its state was valid.
    pub header: Header,
    /// Position (ENU, m).
    pub position_m: [f64; 3],
    /// Velocity (ENU, m/s).
    pub velocity_m_s: [f64; 3],
}
message!(NeighborState);

/// The whole particle belief of one robot (eq 2), plus the estimator's state to resume from.
#[derive(Debug, Clone, Copy, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::Belief::v2")]
pub struct Belief {
    /// Common header; `stamp_ns` is the time of the last folded update.
    pub header: Header,
    /// Number of valid particles.
    pub particle_count: u32,
    /// Number of valid bytes in `filter_state`.
    pub filter_state_len: u32,
    /// Particles α^i (first `particle_count` valid).
    pub particles: [[f64; SOURCE_TERMS]; MAX_PARTICLES],
    /// Normalised weights w^i (first `particle_count` valid).
    pub weights: [f64; MAX_PARTICLES],
    /// The estimator's own versioned encoding of its remaining state (RNG, dedup tables, …).
    pub filter_state: [u8; BELIEF_STATE_BYTES],
}
message!(Belief);

/// The belief compressed by k-means to n_cp weighted clusters (section 4.2.8).
#[derive(Debug, Clone, Copy, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::ClusteredBelief::v1")]
pub struct ClusteredBelief {
    /// Common header.
    pub header: Header,
    /// Number of valid clusters.
    pub cluster_count: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Cluster centroids (first `cluster_count` valid).
    pub centroids: [[f64; SOURCE_TERMS]; MAX_CLUSTERS],
    /// Cluster weights, summing to 1.
    pub weights: [f64; MAX_CLUSTERS],
}
message!(ClusteredBelief);

/// One robot's MLE particle, shared with the team (eq 14).
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::MleShare::v1")]
pub struct MleShare {
    /// Common header; `agent` is the robot whose MLE this is.
    pub header: Header,
    /// The MLE particle α̅.
    pub particle: [f64; SOURCE_TERMS],
}
message!(MleShare);

/// The estimator's summary (eq 4-5 and the spread).
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::Estimate::v1")]
pub struct Estimate {
    /// Common header.
    pub header: Header,
    /// Posterior mean α̂ (eq 4).
    pub mean: [f64; SOURCE_TERMS],
    /// Posterior standard deviation per term.
    pub std: [f64; SOURCE_TERMS],
    /// Maximum-likelihood particle (eq 5).
    pub mle: [f64; SOURCE_TERMS],
    /// Effective sample size 1 / Σ w² (eq 13).
    pub effective_sample_size: f64,
    /// Number of particles.
    pub particle_count: u32,
    /// Number of filter updates so far.
    pub update_count: u32,
}
message!(Estimate);

/// Informative waypoints for the whole team (eq 23); each robot follows its own row.
#[derive(Debug, Clone, Copy, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::Waypoints::v1")]
pub struct Waypoints {
    /// Common header; `stamp_ns` is when planning started.
    pub header: Header,
    /// Number of valid rows (robots).
    pub agent_count: u32,
    /// Number of valid waypoints per row (T).
    pub horizon: u32,
    /// Agent id of each row.
    pub agents: [u32; MAX_AGENTS],
    /// Waypoints (ENU, m) per row and step.
    pub positions_m: [[[f64; 3]; MAX_HORIZON]; MAX_AGENTS],
    /// Planning compute time (ns): measured in flight, modelled in lockstep.
    pub compute_time_ns: u64,
    /// Objective value I − λD at the solution.
    pub objective: f64,
    /// Mutual information I at the solution (nats).
    pub mutual_information: f64,
}
message!(Waypoints);

/// A piecewise-polynomial trajectory in 3 axes (section 4.3.5).
#[derive(Debug, Clone, Copy, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::Trajectory::v1")]
pub struct Trajectory {
    /// Common header; `origin_ns` carries the waypoints' origin stamp.
    pub header: Header,
    /// Number of valid segments.
    pub segment_count: u32,
    /// Coefficients per segment and axis (degree + 1).
    pub coefficient_count: u32,
    /// When the first segment starts (ns since mission epoch).
    pub start_ns: u64,
    /// Segment durations (s).
    pub durations_s: [f64; MAX_SEGMENTS],
    /// Coefficients c_0..c_N per segment and axis, in the segment's local time t ∈ [0, T_i] (s).
    pub coefficients: [[[f64; MAX_POLY_COEFFS]; 3]; MAX_SEGMENTS],
}
message!(Trajectory);

/// Stage codes used in health messages, ticks and acks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u32)]
pub enum StageKind {
    /// Sensor ingest.
    SensorIngest = 1,
    /// Estimator.
    Estimator = 2,
    /// Waypoint optimizer (MI, or a baseline).
    WaypointOptimizer = 3,
    /// Trajectory planner.
    TrajectoryPlanner = 4,
    /// Controller.
    Controller = 5,
    /// Radio gateway.
    RadioGateway = 6,
    /// Simulator.
    Simulator = 7,
    /// Supervisor.
    Supervisor = 8,
    /// A test stage.
    Test = 99,
}

impl StageKind {
    /// Every stage kind that runs on a robot, in pipeline order.
    pub const ROBOT_STAGES: [StageKind; 6] = [
        StageKind::SensorIngest,
        StageKind::Estimator,
        StageKind::WaypointOptimizer,
        StageKind::TrajectoryPlanner,
        StageKind::Controller,
        StageKind::RadioGateway,
    ];
    /// The kind for a code.
    pub fn from_code(code: u32) -> Option<Self> {
        Some(match code {
            1 => Self::SensorIngest,
            2 => Self::Estimator,
            3 => Self::WaypointOptimizer,
            4 => Self::TrajectoryPlanner,
            5 => Self::Controller,
            6 => Self::RadioGateway,
            7 => Self::Simulator,
            8 => Self::Supervisor,
            99 => Self::Test,
            _ => return None,
        })
    }
    /// The code.
    pub fn code(self) -> u32 {
        self as u32
    }
    /// The stage's name, as used in file names, launch files and logs.
    pub fn name(self) -> &'static str {
        match self {
            Self::SensorIngest => "sensor_ingest",
            Self::Estimator => "estimator",
            Self::WaypointOptimizer => "waypoint_optimizer",
            Self::TrajectoryPlanner => "trajectory_planner",
            Self::Controller => "controller",
            Self::RadioGateway => "radio_gateway",
            Self::Simulator => "sim",
            Self::Supervisor => "supervisor",
            Self::Test => "test",
        }
    }
}

/// A fixed-size, NUL-padded ASCII name.
pub fn fixed_name(name: &str) -> [u8; NAME_BYTES] {
    let mut out = [0u8; NAME_BYTES];
    for (o, b) in out.iter_mut().zip(name.bytes().take(NAME_BYTES)) {
        *o = b;
    }
    out
}

/// The text of a fixed-size name (up to the first NUL; invalid UTF-8 gives `"?"`).
pub fn name_str(name: &[u8; NAME_BYTES]) -> &str {
    let end = name.iter().position(|&b| b == 0).unwrap_or(NAME_BYTES);
    core::str::from_utf8(&name[..end]).unwrap_or("?")
}

/// A named counter in a health message.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::NamedCounter::v1")]
pub struct NamedCounter {
    /// Counter name (see [`fixed_name`]).
    pub name: [u8; NAME_BYTES],
    /// Value.
    pub value: u64,
}

/// What a [`LatencySummary`] measures (`LatencySummary::kind`).
pub mod latency_kind {
    /// An input hop: receive time − `header.sent_ns`, per input topic (`name` = topic name).
    pub const INPUT_HOP: u32 = 1;
    /// The stage's own work: the duration of one activation (`name` = `compute`), always wall clock.
    pub const COMPUTE: u32 = 2;
    /// The age of the information an output carries: publish time − `header.origin_ns` (the
    /// sensor sample that started the causal chain), per output topic (`name` = topic name).
    pub const OUTPUT_AGE: u32 = 3;
    /// A figure the stage records itself (`Context::record_latency`), e.g. the controller's
    /// `origin_to_setpoint` (sensor sample → set-point sent to the autopilot).
    pub const STAGE: u32 = 4;
}

/// Which clock a [`LatencySummary`] is in (`LatencySummary::clock`).
pub mod latency_clock {
    /// Monotonic wall clock: real elapsed time.
    pub const WALL: u32 = 1;
    /// The simulator's lockstep clock: simulated time (hops are multiples of the tick spacing,
    /// not transport delays).
    pub const SIMULATED: u32 = 2;
}

/// Summary of one latency histogram in a health message.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::LatencySummary::v2")]
pub struct LatencySummary {
    /// Hop name: the topic name for input hops and output ages (e.g. `measurement`), `compute`,
    /// or the stage's own name for stage-recorded figures.
    pub name: [u8; NAME_BYTES],
    /// [`latency_kind`] code.
    pub kind: u32,
    /// [`latency_clock`] code.
    pub clock: u32,
    /// Samples recorded.
    pub count: u64,
    /// Median (ns), within the histogram's precision (3 significant digits).
    pub p50_ns: u64,
    /// 99th percentile (ns), within the histogram's precision.
    pub p99_ns: u64,
    /// Maximum (ns), within the histogram's precision.
    pub max_ns: u64,
}

/// A teammate's clock as the radio gateway measures it from the teammate's authenticated frames.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::TeammateClock::v1")]
pub struct TeammateClock {
    /// The teammate's agent id.
    pub agent: u32,
    /// 1 while the offset is beyond the radio's tolerance (`max_frame_age_s`): its frames are
    /// dropped for clock skew; 0 otherwise.
    pub beyond_tolerance: u32,
    /// The teammate's mission time minus ours (ns, positive when its clock is ahead): the
    /// largest send stamp − receive time over its recent frames, so radio and queueing delays,
    /// which only make frames look older, do not enter it (it reads a few ms low on the air).
    pub offset_ns: i64,
    /// Frames whose send stamp was measured (authenticated, not replayed).
    pub frames_measured: u64,
    /// Of those, frames dropped for clock skew.
    pub frames_dropped_clock_skew: u64,
}

/// Stage health state codes.
pub mod health_state {
    /// Starting, not yet ready.
    pub const STARTING: u32 = 0;
    /// Attached and working.
    pub const READY: u32 = 1;
    /// Working in a degraded mode (see counters).
    pub const DEGRADED: u32 = 2;
    /// Shutting down.
    pub const STOPPING: u32 = 3;
}

/// A stage's heartbeat with counters and latency summaries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::Health::v4")]
pub struct Health {
    /// Common header; `epoch` is the publishing instance's epoch.
    pub header: Header,
    /// [`StageKind`] code.
    pub stage: u32,
    /// `health_state::*` code.
    pub state: u32,
    /// Process id of the stage.
    pub process_id: u32,
    /// Valid entries in `counters`.
    pub counter_count: u32,
    /// Valid entries in `latencies`.
    pub latency_count: u32,
    /// Valid entries in `teammate_clocks`.
    pub teammate_clock_count: u32,
    /// Counters (received, rejected, dropped, restarts, degraded modes, …).
    pub counters: [NamedCounter; HEALTH_COUNTERS],
    /// Latency per input hop, own compute time, output ages and stage-recorded figures, in
    /// first-recorded order (at most [`HEALTH_LATENCIES`]; later hops are left out).
    pub latencies: [LatencySummary; HEALTH_LATENCIES],
    /// The teammates' clock offsets, in agent order (the radio gateway's; empty for other stages).
    pub teammate_clocks: [TeammateClock; HEALTH_TEAMMATE_CLOCKS],
}
message!(Health);

/// Stage-code slots per robot in a tick's wake set (stage codes 1–8 have their own; every code
/// from 15 on, such as test stages', shares the last: see [`wake_slot`]).
pub const WAKE_SLOTS_PER_AGENT: usize = 16;
/// 64-bit words of a tick's wake set: one bit per (robot, stage code) slot.
pub const WAKE_WORDS: usize = (MAX_AGENTS * WAKE_SLOTS_PER_AGENT).div_ceil(64);
/// Services an acknowledgement can list (published this tick; or subscribed to).
pub const ACK_SERVICES: usize = 16;

/// The bit of `(agent, stage code)` in a tick's wake set, if it has one. A participant without
/// one (an agent past [`MAX_AGENTS`]) runs at every tick. Participants of one lockstep run must
/// have distinct slots.
pub fn wake_slot(agent: u32, stage_code: u32) -> Option<usize> {
    let (agent, code) = (agent as usize, (stage_code as usize).min(WAKE_SLOTS_PER_AGENT - 1));
    (agent < MAX_AGENTS).then_some(agent * WAKE_SLOTS_PER_AGENT + code)
}

/// A stable 64-bit id of a service name (FNV-1a), as tick acknowledgements list services.
pub fn service_id(name: &str) -> u64 {
    let mut hasher = fnv::FnvHasher::default();
    std::hash::Hasher::write(&mut hasher, name.as_bytes());
    std::hash::Hasher::finish(&hasher)
}

/// The simulator's lockstep clock tick: "handle everything sent before `now_ns`, then ack", for
/// the participants in the wake set; the others sit this tick out.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::ClockTick::v2")]
pub struct ClockTick {
    /// Common header; `seq` is the tick number, `stamp_ns` the simulated time.
    pub header: Header,
    /// 1 when the simulation is over and stages should exit.
    pub shutdown: u32,
    /// 1: every participant runs this tick (the start barrier, the shutdown tick).
    pub wake_all: u32,
    /// Bit [`wake_slot`] set: that participant runs this tick and acknowledges it.
    pub wake: [u64; WAKE_WORDS],
}
message!(ClockTick);

impl ClockTick {
    /// Whether participant `(agent, stage code)` runs this tick.
    pub fn wakes(&self, agent: u32, stage_code: u32) -> bool {
        self.wake_all != 0 || wake_slot(agent, stage_code).is_none_or(|b| self.wake[b / 64] & (1 << (b % 64)) != 0)
    }
}

/// The `header.seq` of a [`TickAck`] that acknowledges no tick but announces a participant
/// that has just (re)started: it runs at the next tick, as every participant runs at its first.
pub const JOIN_SEQ: u64 = u64::MAX;

/// A stage's acknowledgement of a tick, with what the master needs to choose who runs at the
/// next one: the stage's timer, what it published, and what wakes it.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::TickAck::v4")]
pub struct TickAck {
    /// Common header; `agent` and `seq` = the acknowledged tick number.
    pub header: Header,
    /// [`StageKind`] code of the acknowledging stage.
    pub stage: u32,
    /// Messages the stage published while handling this tick.
    pub published: u32,
    /// The stage's next timer (ns), or [`NO_WAKEUP`].
    pub next_wakeup_ns: u64,
    /// From this time (ns) on, the stage runs at the next tick that happens anyway; it creates
    /// no tick of its own ([`NO_WAKEUP`]: none). For work that may wait for the next tick, such
    /// as a radio frame the token bucket allows from then on.
    pub soft_wakeup_ns: u64,
    /// [`EVERY_TICK_NO`], [`EVERY_TICK_YES`] (it is not event-driven, or its inputs did not fit
    /// `input_services`) or [`EVERY_TICK_UNLESS_LINK_REPORTED`] (it polls a link the bus cannot
    /// see: every tick, unless the master reports its writes to that link).
    pub every_tick: u32,
    /// 1: a waking input still holds messages (e.g. sent at this very tick): run it next tick.
    pub pending_input: u32,
    /// Valid entries of `published_services`; more than [`ACK_SERVICES`] means "treat every
    /// service as published" (every subscriber runs next tick).
    pub published_service_count: u32,
    /// Valid entries of `input_services`.
    pub input_service_count: u32,
    /// [`service_id`]s of the services published on while handling this tick.
    pub published_services: [u64; ACK_SERVICES],
    /// [`service_id`]s of the stage's waking inputs: a message on one runs it at the next tick.
    pub input_services: [u64; ACK_SERVICES],
}
message!(TickAck);

/// The simulator's ground truth. Read only by reports and tests, never by a stage.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::GroundTruth::v1")]
pub struct GroundTruth {
    /// Common header.
    pub header: Header,
    /// Number of valid agents.
    pub agent_count: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// True source terms α_true.
    pub source: [f64; SOURCE_TERMS],
    /// True positions (ENU, m).
    pub positions_m: [[f64; 3]; MAX_AGENTS],
    /// True velocities (ENU, m/s).
    pub velocities_m_s: [[f64; 3]; MAX_AGENTS],
}
message!(GroundTruth);

/// A small test message (64 bytes) for the runtime's tests and IPC benchmark.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[repr(C)]
#[type_name("demait::Ping64::v1")]
pub struct Ping64 {
    /// Common header.
    pub header: Header,
    /// Payload.
    pub value: [u64; 3],
}
message!(Ping64);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_are_as_documented() {
        assert_eq!(core::mem::size_of::<Header>(), 40);
        assert_eq!(core::mem::size_of::<Ping64>(), 64);
        assert!(core::mem::size_of::<Belief>() >= 700_000);
        assert_eq!(core::mem::align_of::<Belief>(), 8);
        assert_eq!(core::mem::size_of::<LatencySummary>(), 64);
        assert_eq!(core::mem::size_of::<NamedCounter>(), NAME_BYTES + 8);
        assert_eq!(core::mem::size_of::<TeammateClock>(), 32);
        assert_eq!(core::mem::size_of::<Health>(), 40 + 24 + HEALTH_COUNTERS * 32 + HEALTH_LATENCIES * 64 + HEALTH_TEAMMATE_CLOCKS * 32);
        assert_eq!(core::mem::size_of::<Health>(), 2944);
    }

    #[test]
    fn codes_round_trip() {
        for k in [SensorKind::Mox, SensorKind::Mps] {
            assert_eq!(SensorKind::from_code(k.code()), Some(k));
        }
        assert_eq!(SensorKind::from_code(0), None);
        for s in StageKind::ROBOT_STAGES {
            assert_eq!(StageKind::from_code(s.code()), Some(s));
        }
    }

    #[test]
    fn every_mission_participant_has_its_own_wake_slot() {
        let mut seen = std::collections::BTreeSet::new();
        for agent in 0..MAX_AGENTS as u32 {
            for stage in StageKind::ROBOT_STAGES.into_iter().chain([StageKind::Test]) {
                let slot = wake_slot(agent, stage.code()).expect("a slot");
                assert!(slot < WAKE_WORDS * 64);
                assert!(seen.insert(slot), "slot {slot} taken twice");
            }
        }
        assert_eq!(wake_slot(MAX_AGENTS as u32, StageKind::Estimator.code()), None);
    }

    #[test]
    fn a_tick_wakes_its_wake_set_only() {
        let slot = wake_slot(3, StageKind::Estimator.code()).unwrap();
        let mut tick = ClockTick::default();
        tick.wake[slot / 64] |= 1 << (slot % 64);
        assert!(tick.wakes(3, StageKind::Estimator.code()));
        assert!(!tick.wakes(3, StageKind::Controller.code()));
        assert!(!tick.wakes(2, StageKind::Estimator.code()));
        // a participant without a slot always runs; the barrier and shutdown wake everyone
        assert!(tick.wakes(MAX_AGENTS as u32, StageKind::Estimator.code()));
        tick.wake_all = 1;
        assert!(tick.wakes(2, StageKind::Estimator.code()));
    }

    #[test]
    fn service_ids_are_fnv1a() {
        // FNV-1a 64 reference values (the empty string is the offset basis)
        assert_eq!(service_id(""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(service_id("a"), 0xaf63_dc4c_8601_ec8c);
        assert_ne!(service_id("demait/1/measurement"), service_id("demait/2/measurement"));
    }

    #[test]
    fn names_truncate_and_read_back() {
        assert_eq!(name_str(&fixed_name("received")), "received");
        let long = "a_very_long_counter_name_that_exceeds";
        assert_eq!(name_str(&fixed_name(long)).len(), NAME_BYTES);
    }

    #[test]
    fn boxed_zeroed_is_zero() {
        let b = boxed_zeroed::<Belief>();
        assert_eq!(b.particle_count, 0);
        assert!(as_bytes(&*b).iter().all(|&x| x == 0));
    }
}
