//! PX4 over MAVLink 2 as a pure, byte-oriented state machine with an injected clock.
//!
//! Outgoing: heartbeats at 1 Hz as `MAV_TYPE_ONBOARD_CONTROLLER`; set-points streamed at the caller's
//! rate (`SET_ATTITUDE_TARGET` with body rates + thrust, or `SET_POSITION_TARGET_LOCAL_NED`);
//! after more than `pre_stream_s` of uninterrupted streaming, `MAV_CMD_DO_SET_MODE` to OFFBOARD (PX4
//! custom main mode 6) then `MAV_CMD_COMPONENT_ARM_DISARM`, each retried until a `COMMAND_ACK`
//! with `MAV_RESULT_ACCEPTED` arrives. Optional MAVLink 2 signing.
//!
//! Incoming (untrusted bytes): a resynchronising frame splitter with CRC check, then decoding of
//! `HEARTBEAT`, `ATTITUDE`, `LOCAL_POSITION_NED`, `GLOBAL_POSITION_INT`, `COMMAND_ACK`. rust-mavlink
//! 0.21 reports an unknown enum value as a parse error and drops the message: such frames are
//! skipped and counted and decoding goes on. Nothing here panics on any byte string.

use crate::frames::{enu_quaternion_to_ned, enu_to_ned, frd_to_flu, ned_euler_to_enu_quaternion, ned_to_enu, Geodetic, LocalFrame};
use mavlink::dialects::common::{
    AttitudeTargetTypemask, MavAutopilot, MavCmd, MavFrame, MavMessage, MavModeFlag, MavResult, MavState, MavType, PositionTargetTypemask,
    COMMAND_LONG_DATA, HEARTBEAT_DATA, SET_ATTITUDE_TARGET_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message, SigningConfig, SigningData};
use serde::{Deserialize, Serialize};

/// PX4 custom main mode OFFBOARD (px4_custom_mode.h).
pub const PX4_CUSTOM_MAIN_MODE_OFFBOARD: u32 = 6;
/// Heartbeat `custom_mode` value of PX4 in OFFBOARD (main mode in bits 16–23).
pub const PX4_OFFBOARD_CUSTOM_MODE: u32 = PX4_CUSTOM_MAIN_MODE_OFFBOARD << 16;
/// Longest byte backlog kept while waiting for the rest of a frame.
const MAX_BUFFER_BYTES: usize = 4096;
const V2_HEADER_BYTES: usize = 10;
const V1_HEADER_BYTES: usize = 6;
const CHECKSUM_BYTES: usize = 2;
const SIGNATURE_BYTES: usize = 13;

/// Which set-point message the link streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum SetpointMode {
    /// `SET_ATTITUDE_TARGET` with body rates and normalized thrust (the paper's cascade output).
    #[default]
    AttitudeRates,
    /// `SET_POSITION_TARGET_LOCAL_NED` with position, velocity and acceleration (PX4 does the rest).
    PositionTarget,
}

/// Where the own position comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum PositionSource {
    /// `GLOBAL_POSITION_INT` (GPS) converted GPS → ECEF → ENU about the mission origin (paper).
    #[default]
    Global,
    /// `LOCAL_POSITION_NED` (EKF local frame; assumes its origin is the mission origin).
    Local,
}

/// Link configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// Our MAVLink system id. 1: a companion shares the autopilot's system id (MAVLink convention).
    pub system_id: u8,
    /// Our component id. 191 = MAV_COMP_ID_ONBOARD_COMPUTER.
    pub component_id: u8,
    /// The autopilot's system id. 1: PX4 default MAV_SYS_ID.
    pub target_system: u8,
    /// The autopilot's component id. 1 = MAV_COMP_ID_AUTOPILOT1.
    pub target_component: u8,
    /// Heartbeat period, s. 1 s: MAVLink's standard rate; PX4 drops a peer after ~3 s silence.
    pub heartbeat_period_s: f64,
    /// Streaming needed before requesting OFFBOARD, s. 1.5 s: PX4 needs > 1 s of set-points (docs),
    /// half a second more absorbs jitter of the first frames.
    pub pre_stream_s: f64,
    /// A streaming gap longer than this restarts the pre-stream count, s. 0.5 s = PX4's default
    /// COM_OF_LOSS_T, after which PX4 considers offboard lost.
    pub stream_gap_s: f64,
    /// Wait for an ack before resending a command, s. 0.5 s: PX4 acks within a few ms on UDP and
    /// ~50 ms on a 57600-baud radio; 10× margin.
    pub command_retry_s: f64,
    /// Retries per command before giving up (counted, then starting over). 5: ~2.5 s of attempts.
    pub command_max_retries: u32,
    /// Arm after OFFBOARD is accepted. true: needed in SITL; on hardware set false to arm by hand.
    pub arm: bool,
    /// Which set-point message to stream.
    pub setpoint_mode: SetpointMode,
    /// Where own position comes from.
    pub position_source: PositionSource,
    /// Mission geodetic origin (for GPS → ENU). Default: the simulator's default origin
    /// (`sim::geo::Geodetic::default()`, University of Utah, 1430 m), so that an unconfigured
    /// controller and simulator agree; the mission file sets the real one.
    pub origin: Geodetic,
    /// MAVLink 2 signing key, 64 hex characters (32 bytes); `None` disables signing.
    pub signing_key_hex: Option<String>,
    /// Signing link id. 0: single link.
    pub signing_link_id: u8,
    /// Accept unsigned incoming frames while signing. false: signing is pointless otherwise.
    pub accept_unsigned: bool,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: 191,
            target_system: 1,
            target_component: 1,
            heartbeat_period_s: 1.0,
            pre_stream_s: 1.5,
            stream_gap_s: 0.5,
            command_retry_s: 0.5,
            command_max_retries: 5,
            arm: true,
            setpoint_mode: SetpointMode::AttitudeRates,
            position_source: PositionSource::Global,
            origin: Geodetic { latitude_deg: 40.7649, longitude_deg: -111.8421, height_m: 1430.0 },
            signing_key_hex: None,
            signing_link_id: 0,
            accept_unsigned: false,
        }
    }
}

/// Errors building a link.
#[derive(Debug, thiserror::Error)]
pub enum LinkSetupError {
    /// The signing key is not 64 hex characters.
    #[error("signing key must be 64 hex characters (32 bytes)")]
    BadSigningKey,
}

pub use crate::Setpoint;

/// Where the offboard sequence is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum OffboardPhase {
    /// Streaming set-points, not yet long enough to request OFFBOARD.
    Streaming,
    /// `MAV_CMD_DO_SET_MODE` sent, waiting for the ack.
    RequestingOffboard,
    /// `MAV_CMD_COMPONENT_ARM_DISARM` sent, waiting for the ack.
    Arming,
    /// OFFBOARD accepted (and armed, if configured).
    Active,
}

/// Monotonic link counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LinkCounters {
    /// Frames decoded and handled.
    pub frames_received: u64,
    /// Frames with a bad checksum (resynchronised).
    pub crc_errors: u64,
    /// Frames with a valid checksum that rust-mavlink could not parse (e.g. unknown enum value).
    pub parse_errors: u64,
    /// Frames whose message id is not in the common dialect (resynchronised).
    pub unknown_messages: u64,
    /// Frames rejected by signature checking.
    pub signature_rejects: u64,
    /// Bytes skipped while looking for a frame start.
    pub bytes_discarded: u64,
    /// Telemetry with non-finite or out-of-range values.
    pub rejected_values: u64,
    /// Frames sent.
    pub frames_sent: u64,
    /// Commands (re)sent.
    pub commands_sent: u64,
    /// Commands acknowledged with a result other than ACCEPTED.
    pub commands_rejected: u64,
    /// Commands abandoned after all retries.
    pub commands_timed_out: u64,
    /// Times the pre-stream restarted because of a gap.
    pub stream_restarts: u64,
}

/// The vehicle's state from telemetry, in the mission's ENU frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    /// Position, ENU m.
    pub position_m: [f64; 3],
    /// Velocity, ENU m/s.
    pub velocity_m_s: [f64; 3],
    /// Attitude quaternion (w, x, y, z), ENU world_from_body (FLU).
    pub attitude: [f64; 4],
    /// Body rates, FLU rad/s.
    pub body_rates_rad_s: [f64; 3],
    /// When the oldest of position and attitude was received, ns since mission epoch.
    pub stamp_ns: u64,
    /// Armed, per the last autopilot heartbeat.
    pub armed: bool,
    /// In OFFBOARD, per the last autopilot heartbeat.
    pub offboard: bool,
}

#[derive(Debug, Clone, Copy)]
struct PendingCommand {
    command: MavCmd,
    sent_ns: u64,
    attempts: u32,
}

/// The PX4 offboard link (see the module docs).
pub struct MavlinkLink {
    config: LinkConfig,
    frame: LocalFrame,
    signing: Option<SigningData>,
    buffer: Vec<u8>,
    sequence: u8,
    last_heartbeat_ns: Option<u64>,
    setpoint: Option<Setpoint>,
    setpoint_fresh: bool,
    streaming_since_ns: Option<u64>,
    last_setpoint_sent_ns: Option<u64>,
    phase: OffboardPhase,
    pending: Option<PendingCommand>,
    counters: LinkCounters,
    position: Option<([f64; 3], [f64; 3], u64)>,
    attitude: Option<([f64; 4], [f64; 3], u64)>,
    armed: bool,
    offboard: bool,
    autopilot_seen_ns: Option<u64>,
    boot_ns: u64,
}

fn parse_key(hex: &str) -> Result<[u8; 32], LinkSetupError> {
    let bytes = hex.as_bytes();
    if bytes.len() != 64 {
        return Err(LinkSetupError::BadSigningKey);
    }
    let mut key = [0u8; 32];
    for (k, pair) in key.iter_mut().zip(bytes.chunks(2)) {
        let text = std::str::from_utf8(pair).map_err(|_| LinkSetupError::BadSigningKey)?;
        *k = u8::from_str_radix(text, 16).map_err(|_| LinkSetupError::BadSigningKey)?;
    }
    Ok(key)
}

fn finite(values: &[f64]) -> bool {
    values.iter().all(|v| v.is_finite())
}

impl MavlinkLink {
    /// A link in phase `Streaming`, `boot_ns` is used as the zero of `time_boot_ms`.
    pub fn new(config: LinkConfig, boot_ns: u64) -> Result<Self, LinkSetupError> {
        let signing = match &config.signing_key_hex {
            Some(hex) => {
                Some(SigningData::from_config(SigningConfig::new(parse_key(hex)?, config.signing_link_id, true, config.accept_unsigned)))
            }
            None => None,
        };
        Ok(Self {
            frame: LocalFrame::new(&config.origin),
            config,
            signing,
            buffer: Vec::with_capacity(MAX_BUFFER_BYTES),
            sequence: 0,
            last_heartbeat_ns: None,
            setpoint: None,
            setpoint_fresh: false,
            streaming_since_ns: None,
            last_setpoint_sent_ns: None,
            phase: OffboardPhase::Streaming,
            pending: None,
            counters: LinkCounters::default(),
            position: None,
            attitude: None,
            armed: false,
            offboard: false,
            autopilot_seen_ns: None,
            boot_ns,
        })
    }

    /// Current phase of the offboard sequence.
    pub fn phase(&self) -> OffboardPhase {
        self.phase
    }

    /// Link counters.
    pub fn counters(&self) -> LinkCounters {
        self.counters
    }

    /// Configuration in use.
    pub fn config(&self) -> &LinkConfig {
        &self.config
    }

    /// When a heartbeat from the autopilot was last received.
    pub fn autopilot_seen_ns(&self) -> Option<u64> {
        self.autopilot_seen_ns
    }

    /// The set-point to stream at the next poll; `None` stops streaming (PX4 failsafe takes over).
    pub fn set_setpoint(&mut self, setpoint: Option<Setpoint>) {
        self.setpoint = setpoint;
        self.setpoint_fresh = setpoint.is_some();
    }

    /// Latest vehicle state, once both position and attitude were received.
    pub fn vehicle_state(&self) -> Option<VehicleState> {
        let (position_m, velocity_m_s, position_stamp) = self.position?;
        let (attitude, body_rates_rad_s, attitude_stamp) = self.attitude?;
        Some(VehicleState {
            position_m,
            velocity_m_s,
            attitude,
            body_rates_rad_s,
            stamp_ns: position_stamp.min(attitude_stamp),
            armed: self.armed,
            offboard: self.offboard,
        })
    }

    fn header(&mut self) -> MavHeader {
        let header =
            MavHeader { system_id: u32::from(self.config.system_id), component_id: self.config.component_id, sequence: self.sequence };
        self.sequence = self.sequence.wrapping_add(1);
        header
    }

    fn encode(&mut self, message: &MavMessage, out: &mut Vec<u8>) {
        let header = self.header();
        let mut raw = MAVLinkV2MessageRaw::new();
        match &self.signing {
            Some(signing) => {
                raw.serialize_message_for_signing(header, message);
                signing.sign_message(&mut raw);
            }
            None => raw.serialize_message(header, message),
        }
        out.extend_from_slice(raw.raw_bytes());
        self.counters.frames_sent += 1;
    }

    fn time_boot_ms(&self, now_ns: u64) -> u32 {
        (now_ns.saturating_sub(self.boot_ns) / 1_000_000) as u32
    }

    fn setpoint_message(&self, setpoint: &Setpoint, now_ns: u64) -> MavMessage {
        let time_boot_ms = self.time_boot_ms(now_ns);
        match *setpoint {
            Setpoint::RateThrust { body_rates_rad_s, thrust_normalized, attitude } => {
                let q = enu_quaternion_to_ned(attitude);
                let rates = frd_to_flu(body_rates_rad_s);
                MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
                    time_boot_ms,
                    q: q.map(|c| c as f32),
                    body_roll_rate: rates[0] as f32,
                    body_pitch_rate: rates[1] as f32,
                    body_yaw_rate: rates[2] as f32,
                    thrust: thrust_normalized.clamp(0.0, 1.0) as f32,
                    target_system: self.config.target_system,
                    target_component: self.config.target_component,
                    // Rates and thrust are commands; the attitude is informative only.
                    type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
                })
            }
            Setpoint::Position { position, velocity, acceleration, yaw_rad } => {
                let p = enu_to_ned(position);
                let v = enu_to_ned(velocity);
                let a = enu_to_ned(acceleration);
                // ENU yaw (CCW from east) → NED yaw (CW from north).
                let yaw_ned = std::f64::consts::FRAC_PI_2 - yaw_rad;
                MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
                    time_boot_ms,
                    x: p[0] as f32,
                    y: p[1] as f32,
                    z: p[2] as f32,
                    vx: v[0] as f32,
                    vy: v[1] as f32,
                    vz: v[2] as f32,
                    afx: a[0] as f32,
                    afy: a[1] as f32,
                    afz: a[2] as f32,
                    yaw: yaw_ned.sin().atan2(yaw_ned.cos()) as f32,
                    yaw_rate: 0.0,
                    type_mask: PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
                    target_system: self.config.target_system,
                    target_component: self.config.target_component,
                    coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
                })
            }
        }
    }

    fn command_message(&self, command: MavCmd, attempts: u32) -> MavMessage {
        let (param1, param2) = match command {
            MavCmd::MAV_CMD_DO_SET_MODE => {
                (f32::from(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits()), PX4_CUSTOM_MAIN_MODE_OFFBOARD as f32)
            }
            _ => (1.0, 0.0),
        };
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1,
            param2,
            param3: 0.0,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            param7: 0.0,
            command,
            target_system: self.config.target_system,
            target_component: self.config.target_component,
            confirmation: attempts.min(255) as u8,
        })
    }

    fn send_command(&mut self, command: MavCmd, attempts: u32, now_ns: u64, out: &mut Vec<u8>) {
        let message = self.command_message(command, attempts);
        self.encode(&message, out);
        self.counters.commands_sent += 1;
        self.pending = Some(PendingCommand { command, sent_ns: now_ns, attempts });
    }

    /// Everything due at `now_ns` as MAVLink 2 bytes: heartbeat, the set-point (if one was given since
    /// the last poll), and the next step of the offboard sequence.
    pub fn poll_outgoing(&mut self, now_ns: u64) -> Vec<u8> {
        let mut out = Vec::with_capacity(128);
        let heartbeat_period_ns = (self.config.heartbeat_period_s * 1e9) as u64;
        if self.last_heartbeat_ns.is_none_or(|last| now_ns.saturating_sub(last) >= heartbeat_period_ns) {
            let heartbeat = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            });
            self.encode(&heartbeat, &mut out);
            self.last_heartbeat_ns = Some(now_ns);
        }

        let gap_ns = (self.config.stream_gap_s * 1e9) as u64;
        if let (true, Some(setpoint)) = (self.setpoint_fresh, self.setpoint) {
            let message = self.setpoint_message(&setpoint, now_ns);
            self.encode(&message, &mut out);
            self.setpoint_fresh = false;
            let continued = self.last_setpoint_sent_ns.is_some_and(|last| now_ns.saturating_sub(last) <= gap_ns);
            if !continued {
                if self.streaming_since_ns.is_some() {
                    self.counters.stream_restarts += 1;
                }
                self.streaming_since_ns = Some(now_ns);
            }
            self.last_setpoint_sent_ns = Some(now_ns);
        } else if self.last_setpoint_sent_ns.is_some_and(|last| now_ns.saturating_sub(last) > gap_ns) {
            // Streaming stopped: PX4 leaves OFFBOARD on its own; we must start over.
            if self.phase != OffboardPhase::Streaming {
                tracing::warn!(now_ns, "set-point stream stopped: offboard sequence restarts");
            }
            self.streaming_since_ns = None;
            self.phase = OffboardPhase::Streaming;
            self.pending = None;
        }

        self.advance_sequence(now_ns, &mut out);
        out
    }

    fn advance_sequence(&mut self, now_ns: u64, out: &mut Vec<u8>) {
        let pre_stream_ns = (self.config.pre_stream_s * 1e9) as u64;
        let retry_ns = (self.config.command_retry_s * 1e9) as u64;
        match self.phase {
            OffboardPhase::Streaming => {
                let streamed_long_enough = self.streaming_since_ns.is_some_and(|since| now_ns.saturating_sub(since) > pre_stream_ns);
                if streamed_long_enough {
                    self.phase = OffboardPhase::RequestingOffboard;
                    self.send_command(MavCmd::MAV_CMD_DO_SET_MODE, 0, now_ns, out);
                }
            }
            OffboardPhase::RequestingOffboard | OffboardPhase::Arming => {
                if let Some(pending) = self.pending {
                    if now_ns.saturating_sub(pending.sent_ns) >= retry_ns {
                        if pending.attempts >= self.config.command_max_retries {
                            self.counters.commands_timed_out += 1;
                            tracing::warn!(?pending.command, "command not acknowledged: starting the sequence over");
                            self.pending = None;
                            self.phase = OffboardPhase::Streaming;
                            self.streaming_since_ns = Some(now_ns);
                        } else {
                            self.send_command(pending.command, pending.attempts + 1, now_ns, out);
                        }
                    }
                }
            }
            OffboardPhase::Active => {}
        }
    }

    fn handle_ack(&mut self, command: MavCmd, result: MavResult) {
        let Some(pending) = self.pending else { return };
        if pending.command != command {
            return;
        }
        if result == MavResult::MAV_RESULT_IN_PROGRESS {
            return;
        }
        if result != MavResult::MAV_RESULT_ACCEPTED {
            // Rejected: retry after the retry period (PX4 may need the stream or a GPS fix first).
            self.counters.commands_rejected += 1;
            tracing::warn!(?command, ?result, "command rejected");
            return;
        }
        self.pending = None;
        match (self.phase, command) {
            (OffboardPhase::RequestingOffboard, MavCmd::MAV_CMD_DO_SET_MODE) => {
                if self.config.arm {
                    self.phase = OffboardPhase::Arming;
                } else {
                    self.phase = OffboardPhase::Active;
                }
            }
            (OffboardPhase::Arming, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM) => self.phase = OffboardPhase::Active,
            _ => {}
        }
    }

    /// Queues the arm command right after the mode was accepted (called from `feed`).
    fn after_feed(&mut self, now_ns: u64, out: &mut Vec<u8>) {
        if self.phase == OffboardPhase::Arming && self.pending.is_none() {
            self.send_command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0, now_ns, out);
        }
    }

    /// Feeds received bytes at `now_ns`. Returns bytes to send at once (the arm command right after
    /// the OFFBOARD ack), usually empty.
    pub fn feed(&mut self, now_ns: u64, bytes: &[u8]) -> Vec<u8> {
        // Bound memory whatever arrives: keep only the newest bytes.
        self.buffer.extend_from_slice(bytes);
        if self.buffer.len() > MAX_BUFFER_BYTES {
            let excess = self.buffer.len() - MAX_BUFFER_BYTES;
            self.buffer.drain(..excess);
            self.counters.bytes_discarded += excess as u64;
        }
        let mut start = 0usize;
        while let Some(rest) = self.buffer.get(start..) {
            let Some(offset) = rest.iter().position(|b| *b == mavlink::MAV_STX_V2 || *b == mavlink::MAV_STX) else {
                self.counters.bytes_discarded += rest.len() as u64;
                start = self.buffer.len();
                break;
            };
            self.counters.bytes_discarded += offset as u64;
            start += offset;
            match self.try_frame(start, now_ns) {
                FrameOutcome::Incomplete => break,
                FrameOutcome::Consumed(length) => start += length,
                FrameOutcome::Resync => start += 1,
            }
        }
        self.buffer.drain(..start.min(self.buffer.len()));
        let mut out = Vec::new();
        self.after_feed(now_ns, &mut out);
        out
    }

    fn try_frame(&mut self, start: usize, now_ns: u64) -> FrameOutcome {
        let Some(frame) = self.buffer.get(start..) else { return FrameOutcome::Incomplete };
        let (Some(&stx), Some(&payload_length)) = (frame.first(), frame.get(1)) else { return FrameOutcome::Incomplete };
        let payload_length = usize::from(payload_length);
        if stx == mavlink::MAV_STX_V2 {
            let Some(&incompat) = frame.get(2) else { return FrameOutcome::Incomplete };
            if incompat & !0x01 != 0 {
                // Unknown incompatibility flag: not a frame we may parse.
                self.counters.crc_errors += 1;
                return FrameOutcome::Resync;
            }
            let signed = incompat & 0x01 != 0;
            let length = V2_HEADER_BYTES + payload_length + CHECKSUM_BYTES + if signed { SIGNATURE_BYTES } else { 0 };
            let Some(bytes) = frame.get(..length) else { return FrameOutcome::Incomplete };
            let (Some(&id0), Some(&id1), Some(&id2)) = (bytes.get(7), bytes.get(8), bytes.get(9)) else { return FrameOutcome::Incomplete };
            let message_id = u32::from_le_bytes([id0, id1, id2, 0]);
            if MavMessage::default_message_from_id(message_id).is_none() {
                self.counters.unknown_messages += 1;
                return FrameOutcome::Resync;
            }
            let mut raw = MAVLinkV2MessageRaw::new();
            let Some(target) = raw.as_mut_slice().get_mut(..length) else { return FrameOutcome::Resync };
            target.copy_from_slice(bytes);
            if !raw.has_valid_crc::<MavMessage>() {
                self.counters.crc_errors += 1;
                return FrameOutcome::Resync;
            }
            if let Some(signing) = &self.signing {
                if !signing.verify_signature(&raw) {
                    self.counters.signature_rejects += 1;
                    return FrameOutcome::Consumed(length);
                }
            }
            let header = MavHeader { system_id: raw.system_id(), component_id: raw.component_id(), sequence: raw.sequence() };
            match MavMessage::parse(MavlinkVersion::V2, message_id, raw.payload()) {
                Ok(message) => self.handle_message(&header, &message, now_ns),
                Err(error) => {
                    self.counters.parse_errors += 1;
                    tracing::debug!(%error, message_id, "MAVLink parse error skipped");
                }
            }
            FrameOutcome::Consumed(length)
        } else {
            let length = V1_HEADER_BYTES + payload_length + CHECKSUM_BYTES;
            let Some(bytes) = frame.get(..length) else { return FrameOutcome::Incomplete };
            let Some(&id) = bytes.get(5) else { return FrameOutcome::Incomplete };
            let message_id = u32::from(id);
            if MavMessage::default_message_from_id(message_id).is_none() {
                self.counters.unknown_messages += 1;
                return FrameOutcome::Resync;
            }
            // CRC over everything after STX up to the checksum, plus the message's CRC_EXTRA.
            let (Some(body), Some(&lo), Some(&hi)) = (bytes.get(1..length - CHECKSUM_BYTES), bytes.get(length - 2), bytes.get(length - 1))
            else {
                return FrameOutcome::Resync;
            };
            if mavlink::calculate_crc(body, MavMessage::extra_crc(message_id)) != u16::from_le_bytes([lo, hi]) {
                self.counters.crc_errors += 1;
                return FrameOutcome::Resync;
            }
            if self.signing.is_some() && !self.config.accept_unsigned {
                self.counters.signature_rejects += 1;
                return FrameOutcome::Consumed(length);
            }
            let (Some(&sequence), Some(&system), Some(&component), Some(payload)) =
                (bytes.get(2), bytes.get(3), bytes.get(4), bytes.get(V1_HEADER_BYTES..V1_HEADER_BYTES + payload_length))
            else {
                return FrameOutcome::Resync;
            };
            let header = MavHeader { system_id: u32::from(system), component_id: component, sequence };
            match MavMessage::parse(MavlinkVersion::V1, message_id, payload) {
                Ok(message) => self.handle_message(&header, &message, now_ns),
                Err(_) => self.counters.parse_errors += 1,
            }
            FrameOutcome::Consumed(length)
        }
    }

    fn handle_message(&mut self, header: &MavHeader, message: &MavMessage, now_ns: u64) {
        self.counters.frames_received += 1;
        if header.system_id != u32::from(self.config.target_system) {
            return;
        }
        match message {
            MavMessage::HEARTBEAT(heartbeat) => {
                if header.component_id != self.config.target_component {
                    return;
                }
                self.autopilot_seen_ns = Some(now_ns);
                self.armed = heartbeat.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.offboard = heartbeat.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
                    && (heartbeat.custom_mode & 0x00ff_0000) == PX4_OFFBOARD_CUSTOM_MODE;
            }
            MavMessage::ATTITUDE(attitude) => {
                let euler = [f64::from(attitude.roll), f64::from(attitude.pitch), f64::from(attitude.yaw)];
                let rates = [f64::from(attitude.rollspeed), f64::from(attitude.pitchspeed), f64::from(attitude.yawspeed)];
                if !finite(&euler) || !finite(&rates) {
                    self.counters.rejected_values += 1;
                    return;
                }
                self.attitude = Some((ned_euler_to_enu_quaternion(euler[0], euler[1], euler[2]), frd_to_flu(rates), now_ns));
            }
            MavMessage::LOCAL_POSITION_NED(local) => {
                if self.config.position_source != PositionSource::Local {
                    return;
                }
                let p = [f64::from(local.x), f64::from(local.y), f64::from(local.z)];
                let v = [f64::from(local.vx), f64::from(local.vy), f64::from(local.vz)];
                if !finite(&p) || !finite(&v) {
                    self.counters.rejected_values += 1;
                    return;
                }
                self.position = Some((ned_to_enu(p), ned_to_enu(v), now_ns));
            }
            MavMessage::GLOBAL_POSITION_INT(global) => {
                if self.config.position_source != PositionSource::Global {
                    return;
                }
                let latitude_deg = f64::from(global.lat) * 1e-7;
                let longitude_deg = f64::from(global.lon) * 1e-7;
                if latitude_deg.abs() > 90.0 || longitude_deg.abs() > 180.0 {
                    self.counters.rejected_values += 1;
                    return;
                }
                let fix = Geodetic { latitude_deg, longitude_deg, height_m: f64::from(global.alt) * 1e-3 };
                let position = self.frame.geodetic_to_enu(&fix);
                let velocity_ned = [f64::from(global.vx) * 0.01, f64::from(global.vy) * 0.01, f64::from(global.vz) * 0.01];
                self.position = Some((position, ned_to_enu(velocity_ned), now_ns));
            }
            MavMessage::COMMAND_ACK(ack) => self.handle_ack(ack.command, ack.result),
            _ => {}
        }
    }
}

enum FrameOutcome {
    Incomplete,
    Consumed(usize),
    Resync,
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{ATTITUDE_DATA, COMMAND_ACK_DATA, GLOBAL_POSITION_INT_DATA, LOCAL_POSITION_NED_DATA};
    use proptest::prelude::*;

    const MS: u64 = 1_000_000;

    fn autopilot_frame(message: &MavMessage, sequence: u8) -> Vec<u8> {
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(MavHeader { system_id: 1, component_id: 1, sequence }, message);
        raw.raw_bytes().to_vec()
    }

    fn decode_all(bytes: &[u8]) -> Vec<MavMessage> {
        let mut reader = mavlink::MavlinkReader::new(bytes);
        let mut out = Vec::new();
        while let Ok((_, message)) = reader.read_message::<MavMessage>(MavlinkVersion::V2) {
            out.push(message);
        }
        out
    }

    fn ack(command: MavCmd) -> MavMessage {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command, result: MavResult::MAV_RESULT_ACCEPTED })
    }

    fn rate_setpoint() -> Setpoint {
        Setpoint::RateThrust { body_rates_rad_s: [0.1, 0.2, 0.3], thrust_normalized: 0.5, attitude: [1.0, 0.0, 0.0, 0.0] }
    }

    #[test]
    fn offboard_sequence_with_heartbeats_stream_mode_and_arm() {
        let mut link = MavlinkLink::new(LinkConfig::default(), 0).unwrap();
        let mut heartbeats = 0;
        let mut mode_requests = Vec::new();
        let mut arm_requests = Vec::new();
        for step in 0..150u64 {
            let now = step * 20 * MS;
            link.set_setpoint(Some(rate_setpoint()));
            let mut bytes = link.poll_outgoing(now);
            // The autopilot acks the mode at once; the arm only on its second attempt.
            for message in decode_all(&bytes.clone()) {
                match message {
                    MavMessage::HEARTBEAT(h) => {
                        assert_eq!(h.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
                        heartbeats += 1;
                    }
                    MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MODE => {
                        assert_eq!((c.param1, c.param2), (1.0, 6.0));
                        mode_requests.push(now);
                        bytes = link.feed(now, &autopilot_frame(&ack(MavCmd::MAV_CMD_DO_SET_MODE), 0));
                        for m in decode_all(&bytes) {
                            if let MavMessage::COMMAND_LONG(c) = m {
                                assert_eq!(c.command, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM);
                                arm_requests.push(now);
                            }
                        }
                    }
                    MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                        assert_eq!(c.param1, 1.0);
                        arm_requests.push(now);
                        if arm_requests.len() == 2 {
                            link.feed(now, &autopilot_frame(&ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM), 1));
                        }
                    }
                    _ => {}
                }
            }
        }
        // 3 s at 1 Hz.
        assert_eq!(heartbeats, 3);
        assert_eq!(mode_requests.len(), 1);
        // Streaming must have lasted more than 1 s before the request.
        assert!(mode_requests[0] > 1000 * MS);
        assert_eq!(arm_requests.len(), 2, "{arm_requests:?}");
        assert_eq!(arm_requests[1] - arm_requests[0], 500 * MS);
        assert_eq!(link.phase(), OffboardPhase::Active);
        assert_eq!(link.counters().commands_sent, 3);
    }

    #[test]
    fn unacknowledged_commands_time_out_and_restart() {
        let mut link = MavlinkLink::new(LinkConfig::default(), 0).unwrap();
        for step in 0..300u64 {
            link.set_setpoint(Some(rate_setpoint()));
            link.poll_outgoing(step * 20 * MS);
        }
        // 1 + 5 retries, then start over.
        assert!(link.counters().commands_timed_out >= 1);
        assert!(link.counters().commands_sent >= 6);
        assert_ne!(link.phase(), OffboardPhase::Active);
    }

    #[test]
    fn stopping_the_stream_restarts_the_sequence() {
        let mut link = MavlinkLink::new(LinkConfig::default(), 0).unwrap();
        for step in 0..100u64 {
            link.set_setpoint(Some(rate_setpoint()));
            link.poll_outgoing(step * 20 * MS);
        }
        assert_eq!(link.phase(), OffboardPhase::RequestingOffboard);
        link.set_setpoint(None);
        link.poll_outgoing(2600 * MS);
        assert_eq!(link.phase(), OffboardPhase::Streaming);
    }

    #[test]
    fn telemetry_decoded_to_enu() {
        let mut config = LinkConfig { position_source: PositionSource::Local, ..LinkConfig::default() };
        config.arm = false;
        let mut link = MavlinkLink::new(config, 0).unwrap();
        let local = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            x: 1.0,
            y: 2.0,
            z: -3.0,
            vx: 0.5,
            vy: -0.5,
            vz: 0.25,
            ..Default::default()
        });
        let attitude =
            MavMessage::ATTITUDE(ATTITUDE_DATA { yaw: 0.0, rollspeed: 0.1, pitchspeed: 0.2, yawspeed: 0.3, ..Default::default() });
        let mut bytes = autopilot_frame(&local, 0);
        bytes.extend(autopilot_frame(&attitude, 1));
        link.feed(5 * MS, &bytes);
        let state = link.vehicle_state().unwrap();
        assert_eq!(state.position_m, [2.0, 1.0, 3.0]);
        assert_eq!(state.velocity_m_s, [-0.5, 0.5, -0.25]);
        assert!((state.body_rates_rad_s[1] + 0.2).abs() < 1e-7);
        assert_eq!(state.stamp_ns, 5 * MS);
    }

    #[test]
    fn global_position_goes_through_ecef_to_enu() {
        let origin = Geodetic { latitude_deg: 40.7649, longitude_deg: -111.8421, height_m: 1400.0 };
        let mut link = MavlinkLink::new(LinkConfig { origin, ..LinkConfig::default() }, 0).unwrap();
        // pyproj reference (see frames tests): (40.7658, -111.8409, 1410 m) → ENU (101.3411, 99.9673, 9.9984).
        let global = MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            lat: 407_658_000,
            lon: -1_118_409_000,
            alt: 1_410_000,
            vx: 100,
            vy: 200,
            vz: -50,
            ..Default::default()
        });
        let mut bytes = autopilot_frame(&global, 0);
        bytes.extend(autopilot_frame(&MavMessage::ATTITUDE(ATTITUDE_DATA::default()), 1));
        link.feed(0, &bytes);
        let state = link.vehicle_state().unwrap();
        let expected = [101.3411, 99.9673, 9.9984];
        for k in 0..3 {
            assert!((state.position_m[k] - expected[k]).abs() < 1e-3, "{:?}", state.position_m);
        }
        assert_eq!(state.velocity_m_s, [2.0, 1.0, 0.5]);
    }

    #[test]
    fn garbage_crc_errors_and_bad_enums_are_skipped() {
        let mut link = MavlinkLink::new(LinkConfig { position_source: PositionSource::Local, ..LinkConfig::default() }, 0).unwrap();
        let good = autopilot_frame(&MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA { x: 7.0, ..Default::default() }), 0);
        let mut corrupt = good.clone();
        if let Some(b) = corrupt.get_mut(12) {
            *b ^= 0xff;
        }
        // A COMMAND_ACK with result 200 (no such MavResult): valid CRC, parse error in 0.21.
        // (DENIED, so the result byte survives MAVLink 2 trailing-zero truncation.)
        let denied =
            MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command: MavCmd::MAV_CMD_DO_SET_MODE, result: MavResult::MAV_RESULT_DENIED });
        let mut bad_enum = autopilot_frame(&denied, 3);
        // Payload starts after the 10-byte header: command u16, then result u8 at offset 12.
        bad_enum[12] = 200;
        let payload_length = usize::from(bad_enum[1]);
        let crc = mavlink::calculate_crc(&bad_enum[1..10 + payload_length], MavMessage::extra_crc(77));
        let end = 10 + payload_length;
        bad_enum[end..end + 2].copy_from_slice(&crc.to_le_bytes());
        let mut stream = vec![0x00, 0xFD, 0x05, 0x11];
        stream.extend(&corrupt);
        stream.extend(&bad_enum);
        stream.extend(&good);
        // Split the stream at every byte to exercise partial frames.
        for chunk in stream.chunks(3) {
            link.feed(0, chunk);
        }
        let counters = link.counters();
        assert_eq!(counters.parse_errors, 1, "{counters:?}");
        assert!(counters.crc_errors >= 1, "{counters:?}");
        let attitude = autopilot_frame(&MavMessage::ATTITUDE(ATTITUDE_DATA::default()), 4);
        link.feed(0, &attitude);
        assert_eq!(link.vehicle_state().unwrap().position_m[1], 7.0);
    }

    #[test]
    fn signed_frames_verify_and_unsigned_rejected() {
        let key = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff".to_string();
        let config = LinkConfig { signing_key_hex: Some(key.clone()), position_source: PositionSource::Local, ..LinkConfig::default() };
        let mut sender = MavlinkLink::new(config.clone(), 0).unwrap();
        let bytes = sender.poll_outgoing(0);
        // Signed: incompatibility flag set, 13 signature bytes.
        assert_eq!(bytes[2] & 1, 1);
        let mut receiver = MavlinkLink::new(config, 0).unwrap();
        receiver.feed(0, &autopilot_frame(&MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA::default()), 0));
        assert_eq!(receiver.counters().signature_rejects, 1);
        assert!(MavlinkLink::new(LinkConfig { signing_key_hex: Some("zz".into()), ..LinkConfig::default() }, 0).is_err());
    }

    #[test]
    fn position_target_encoding() {
        let config = LinkConfig { setpoint_mode: SetpointMode::PositionTarget, ..LinkConfig::default() };
        let mut link = MavlinkLink::new(config, 0).unwrap();
        link.set_setpoint(Some(Setpoint::Position {
            position: [1.0, 2.0, 3.0],
            velocity: [0.1, 0.2, 0.3],
            acceleration: [0.0; 3],
            yaw_rad: std::f64::consts::FRAC_PI_2,
        }));
        let messages = decode_all(&link.poll_outgoing(0));
        let Some(MavMessage::SET_POSITION_TARGET_LOCAL_NED(p)) = messages.get(1) else { panic!("{messages:?}") };
        assert_eq!((p.x, p.y, p.z), (2.0, 1.0, -3.0));
        assert!(p.yaw.abs() < 1e-6);
    }

    proptest! {
        #[test]
        fn feed_never_panics(chunks in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..300), 0..20)) {
            let mut link = MavlinkLink::new(LinkConfig::default(), 0).unwrap();
            for chunk in &chunks {
                link.feed(0, chunk);
            }
        }

        #[test]
        fn feed_survives_frames_mixed_with_noise(noise in proptest::collection::vec(any::<u8>(), 0..64), split in 1usize..40) {
            let mut link = MavlinkLink::new(LinkConfig { position_source: PositionSource::Local, ..LinkConfig::default() }, 0).unwrap();
            let mut stream = noise.clone();
            stream.extend(autopilot_frame(&MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA { x: 3.0, ..Default::default() }), 0));
            stream.extend(autopilot_frame(&MavMessage::ATTITUDE(ATTITUDE_DATA::default()), 1));
            for chunk in stream.chunks(split) {
                link.feed(0, chunk);
            }
            // Noise posing as a frame header makes the splitter wait for that frame's length
            // (≤ 280 bytes); once it fails its CRC the buffered real frames are found again.
            // Telemetry keeps streaming, so a few more frames always complete the false one.
            let mut again = autopilot_frame(&MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA { x: 3.0, ..Default::default() }), 2);
            again.extend(autopilot_frame(&MavMessage::ATTITUDE(ATTITUDE_DATA::default()), 3));
            for _ in 0..10 {
                link.feed(0, &again);
            }
            prop_assert_eq!(link.vehicle_state().map(|s| s.position_m[1]), Some(3.0));
        }
    }
}
