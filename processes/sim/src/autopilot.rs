//! An emulated PX4 flight controller speaking MAVLink 2 (dialect `common`), driving a
//! [`Quadrotor`].
//!
//! What it emulates, as PX4 SITL would behave toward an offboard companion:
//! * HEARTBEAT at 1 Hz as `MAV_TYPE_QUADROTOR` / `MAV_AUTOPILOT_PX4`, with PX4's custom mode
//!   (`main_mode << 16 | sub_mode << 24`) and the armed flag.
//! * Set-points: SET_ATTITUDE_TARGET (body rates and normalized thrust, or an attitude quaternion
//!   and thrust) and SET_POSITION_TARGET_LOCAL_NED (position / velocity / acceleration feed-forward
//!   and yaw, in `MAV_FRAME_LOCAL_NED`) followed by its own position → velocity → attitude →
//!   rate cascade.
//! * COMMAND_LONG `MAV_CMD_DO_SET_MODE` (param2 = custom main mode: 6 OFFBOARD, 4 + param3 = 3
//!   AUTO.LOITER (hold), 3 POSCTL treated as hold) and `MAV_CMD_COMPONENT_ARM_DISARM`, each
//!   answered with COMMAND_ACK. OFFBOARD is refused (`TEMPORARILY_REJECTED`) unless set-points
//!   have streamed for more than `offboard_stream_required_s` without a gap (PX4's rule).
//! * Offboard-loss failsafe: no set-point for `offboard_loss_timeout_s` (PX4 `COM_OF_LOSS_T`,
//!   default 1 s) → AUTO.LOITER holding the current position. It does not go back to OFFBOARD by
//!   itself; the companion must ask again (as PX4).
//! * Telemetry: ATTITUDE and LOCAL_POSITION_NED (NED / FRD!) at 50 Hz, GLOBAL_POSITION_INT at
//!   10 Hz from the WGS-84 position of the ENU state about a geodetic origin.
//!
//! Navigation error: PX4's EKF estimate differs from the truth. Here one seeded Gauss–Markov
//! error (per axis) is added to the true position, and this *estimate* is what every telemetry
//! message reports and what the autopilot's own position loop flies on (so the true vehicle
//! sits off the reported one by that error, as in flight). Attitude and velocity are reported
//! exactly.
//!
//! Decoding is total: any byte string is accepted; frames with a bad CRC are skipped by the
//! `mavlink` reader, messages that do not parse or are not for us are counted.

use std::collections::VecDeque;
use std::io::Read;

use mavlink::dialects::common::{
    self, AttitudeTargetTypemask, MavAutopilot, MavCmd, MavFrame, MavMessage, MavModeFlag, MavResult, MavState, MavType,
    PositionTargetTypemask,
};
use mavlink::{MavHeader, MavlinkReader};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::geo::{enu_to_geodetic, Geodetic};
use crate::quadrotor::{quat_conj, quat_from_matrix, quat_mul, rotate, rotation_matrix, Quadrotor, RateThrustCommand, GRAVITY_M_S2};

/// PX4 custom main mode POSCTL.
pub const PX4_MAIN_MODE_POSCTL: u32 = 3;
/// PX4 custom main mode AUTO.
pub const PX4_MAIN_MODE_AUTO: u32 = 4;
/// PX4 custom main mode OFFBOARD.
pub const PX4_MAIN_MODE_OFFBOARD: u32 = 6;
/// PX4 AUTO sub mode LOITER (hold).
pub const PX4_SUB_MODE_AUTO_LOITER: u32 = 3;
/// The magic param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces (PX4: 21196).
pub const ARM_DISARM_FORCE_MAGIC: f32 = 21196.0;

const NS_PER_S: f64 = 1e9;

/// Settings of the emulated autopilot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AutopilotConfig {
    /// MAVLink system id of this vehicle (the world sets agent index + 1).
    pub system_id: u8,
    /// MAVLink component id (1 = MAV_COMP_ID_AUTOPILOT1, as PX4).
    pub component_id: u8,
    /// Offboard-loss timeout (s): PX4 `COM_OF_LOSS_T`, default 1 s.
    pub offboard_loss_timeout_s: f64,
    /// How long set-points must have streamed before OFFBOARD is accepted (s). PX4 needs a
    /// "proof of life" stream; 1 s as the issue specifies.
    pub offboard_stream_required_s: f64,
    /// Largest gap between set-points that still counts as one stream (s). 0.5 s: PX4 requires
    /// set-points at more than 2 Hz.
    pub setpoint_max_gap_s: f64,
    /// Autopilot control and physics step (s). 4 ms = PX4's 250 Hz attitude loop.
    pub control_step_s: f64,
    /// HEARTBEAT period (s). 1 s, as PX4.
    pub heartbeat_period_s: f64,
    /// ATTITUDE and LOCAL_POSITION_NED period (s). 20 ms (50 Hz), PX4's onboard-link rate.
    pub attitude_period_s: f64,
    /// GLOBAL_POSITION_INT period (s). 100 ms (10 Hz): the GPS rate of a typical receiver.
    pub global_position_period_s: f64,
    /// Geodetic origin of the local ENU frame (the mission's reference).
    pub origin: Geodetic,
    /// Stationary std of the horizontal navigation error, each axis (m). 0.3 m: an EKF fusing a
    /// consumer GNSS receiver (u-blox M8/M9) drifts by tens of centimetres over minutes.
    pub navigation_error_horizontal_std_m: f64,
    /// Stationary std of the vertical navigation error (m). 0.5 m: GNSS height is ~1.5× worse.
    pub navigation_error_vertical_std_m: f64,
    /// Correlation time of the navigation error (s). 30 s: GNSS error wanders slowly.
    pub navigation_error_time_constant_s: f64,
    /// Position gain (1/s), horizontal. PX4 `MPC_XY_P` default 0.95.
    pub position_gain_xy: f64,
    /// Position gain (1/s), vertical. PX4 `MPC_Z_P` default 1.0.
    pub position_gain_z: f64,
    /// Velocity gain (1/s), horizontal. PX4 `MPC_XY_VEL_P_ACC` default 1.8.
    pub velocity_gain_xy: f64,
    /// Velocity gain (1/s), vertical. PX4 `MPC_Z_VEL_P_ACC` default 4.0.
    pub velocity_gain_z: f64,
    /// Attitude gain roll/pitch (1/s). PX4 `MC_ROLL_P` default 6.5.
    pub attitude_gain: f64,
    /// Attitude gain yaw (1/s). PX4 `MC_YAW_P` default 2.8.
    pub yaw_gain: f64,
    /// Largest horizontal speed the position loop commands (m/s). PX4 `MPC_XY_VEL_MAX` 12; 5 m/s
    /// is plenty for a 50 m search and keeps position steps gentle.
    pub max_speed_xy_m_s: f64,
    /// Largest vertical speed (m/s). PX4 `MPC_Z_VEL_MAX_UP` 3 / `_DN` 1.5; 1.5 both ways.
    pub max_speed_z_m_s: f64,
    /// Largest tilt the position loop commands (rad). PX4 `MPC_TILTMAX_AIR` 45°; 35° here.
    pub max_tilt_rad: f64,
    /// Start armed, in AUTO.LOITER, hovering at the start position (tests, or scenarios that
    /// begin in the air). false: start disarmed on the ground, as a real vehicle.
    pub start_airborne: bool,
    /// Outgoing bytes kept when nobody polls (B); older messages are dropped and counted.
    pub max_outgoing_bytes: usize,
}

impl Default for AutopilotConfig {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: 1,
            offboard_loss_timeout_s: 1.0,
            offboard_stream_required_s: 1.0,
            setpoint_max_gap_s: 0.5,
            control_step_s: 0.004,
            heartbeat_period_s: 1.0,
            attitude_period_s: 0.02,
            global_position_period_s: 0.1,
            origin: Geodetic::default(),
            navigation_error_horizontal_std_m: 0.3,
            navigation_error_vertical_std_m: 0.5,
            navigation_error_time_constant_s: 30.0,
            position_gain_xy: 0.95,
            position_gain_z: 1.0,
            velocity_gain_xy: 1.8,
            velocity_gain_z: 4.0,
            attitude_gain: 6.5,
            yaw_gain: 2.8,
            max_speed_xy_m_s: 5.0,
            max_speed_z_m_s: 1.5,
            max_tilt_rad: 35f64.to_radians(),
            start_airborne: false,
            max_outgoing_bytes: 1 << 20,
        }
    }
}

/// Flight mode of the emulated autopilot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum FlightMode {
    /// AUTO.LOITER: hold the captured position and heading.
    Hold,
    /// OFFBOARD: follow the companion's set-points.
    Offboard,
}

/// The last set-point received, in the autopilot's internal ENU / FLU form.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Setpoint {
    /// Body rates (FLU, rad/s) and normalized thrust.
    Rates(RateThrustCommand),
    /// Attitude (world_from_body, ENU/FLU), normalized thrust.
    Attitude { attitude: [f64; 4], thrust_normalized: f64 },
    /// Position / velocity / acceleration (ENU; None = ignored) and yaw (ENU, rad).
    Local {
        position_m: [Option<f64>; 3],
        velocity_m_s: [Option<f64>; 3],
        acceleration_m_s2: [Option<f64>; 3],
        yaw_rad: Option<f64>,
        yaw_rate_rad_s: Option<f64>,
    },
}

/// Counters of the emulated autopilot.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct AutopilotCounters {
    /// Messages decoded.
    pub messages_received: u64,
    /// Frames that passed the CRC but did not parse (or I/O errors of the inbox).
    pub parse_errors: u64,
    /// Messages for another system, unsupported frames, or with non-finite values.
    pub messages_rejected: u64,
    /// Set-points accepted.
    pub setpoints_accepted: u64,
    /// Times the offboard-loss failsafe switched to hold.
    pub offboard_loss_failsafes: u64,
    /// OFFBOARD requests refused.
    pub offboard_refusals: u64,
    /// Messages sent.
    pub messages_sent: u64,
    /// Outgoing messages dropped because nobody polled.
    pub outgoing_dropped: u64,
}

/// A byte source for the `mavlink` reader: empty means "no more for now" (EOF), and the reader
/// keeps any partial frame for the next feed.
#[derive(Debug, Default)]
struct Inbox {
    bytes: VecDeque<u8>,
}

impl Read for Inbox {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = buf.len().min(self.bytes.len());
        for (dst, src) in buf.iter_mut().zip(self.bytes.drain(..n)) {
            *dst = src;
        }
        Ok(n)
    }
}

/// The emulated PX4 with its vehicle.
pub struct Autopilot {
    config: AutopilotConfig,
    quad: Quadrotor,
    rng: ChaCha8Rng,
    reader: MavlinkReader<Inbox>,
    time_ns: u64,
    armed: bool,
    mode: FlightMode,
    setpoint: Option<Setpoint>,
    last_setpoint_ns: Option<u64>,
    stream_start_ns: Option<u64>,
    hold_position_m: [f64; 3],
    hold_yaw_rad: f64,
    navigation_error_m: [f64; 3],
    next_heartbeat_ns: u64,
    next_attitude_ns: u64,
    next_global_ns: u64,
    sequence: u8,
    outgoing: VecDeque<(u64, Vec<u8>)>,
    outgoing_bytes: usize,
    counters: AutopilotCounters,
}

impl std::fmt::Debug for Autopilot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Autopilot")
            .field("config", &self.config)
            .field("time_ns", &self.time_ns)
            .field("armed", &self.armed)
            .field("mode", &self.mode)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

fn ns(seconds: f64) -> u64 {
    if seconds.is_finite() && seconds > 0.0 {
        (seconds * NS_PER_S).round() as u64
    } else {
        0
    }
}

/// The first multiple of `period_ns` strictly after `t_ns` (period 0 counts as 1 ns).
fn next_multiple(t_ns: u64, period_ns: u64) -> u64 {
    let period = period_ns.max(1);
    (t_ns / period).saturating_add(1).saturating_mul(period)
}

/// ENU ↔ NED swap (its own inverse): (x, y, z) → (y, x, −z).
pub fn enu_to_ned(v: [f64; 3]) -> [f64; 3] {
    [v[1], v[0], -v[2]]
}

/// Row-major ENU←FLU rotation to NED←FRD: `T R F` with T the ENU/NED swap and F = diag(1, −1, −1).
pub fn ned_frd_from_enu_flu(r: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    // T R: rows permuted (y, x, −z); then · F: columns 1, 2 negated.
    let tr = [r[1], r[0], [-r[2][0], -r[2][1], -r[2][2]]];
    let mut out = tr;
    for row in out.iter_mut() {
        row[1] = -row[1];
        row[2] = -row[2];
    }
    out
}

/// Euler angles (roll, pitch, yaw; ZYX) of a row-major rotation matrix.
pub fn euler_zyx(r: [[f64; 3]; 3]) -> [f64; 3] {
    [r[2][1].atan2(r[2][2]), -(r[2][0].clamp(-1.0, 1.0)).asin(), r[1][0].atan2(r[0][0])]
}

/// Heading (yaw about +z, from +x = east, CCW) of an ENU/FLU attitude.
pub fn yaw_enu(q: [f64; 4]) -> f64 {
    let r = rotation_matrix(q);
    r[1][0].atan2(r[0][0])
}

fn finite_or_none(v: f32, ignore: bool) -> Option<f64> {
    if ignore {
        None
    } else {
        Some(v as f64)
    }
}

impl Autopilot {
    /// An autopilot driving `quad`, its randomness (navigation error) from `rng`.
    pub fn new(config: AutopilotConfig, quad: Quadrotor, rng: ChaCha8Rng) -> Self {
        let p = quad.state().position_m;
        let yaw = yaw_enu(quad.state().attitude);
        let mut ap = Self {
            config,
            quad,
            rng,
            reader: MavlinkReader::new(Inbox::default()),
            time_ns: 0,
            armed: false,
            mode: FlightMode::Hold,
            setpoint: None,
            last_setpoint_ns: None,
            stream_start_ns: None,
            hold_position_m: p,
            hold_yaw_rad: yaw,
            navigation_error_m: [0.0; 3],
            // Telemetry on fixed grids (k · period, the first one period after the epoch), so
            // a lockstep run's wake-ups coincide with other 50 Hz timers instead of interleaving.
            next_heartbeat_ns: ns(config.heartbeat_period_s).max(1),
            next_attitude_ns: ns(config.attitude_period_s).max(1),
            next_global_ns: ns(config.global_position_period_s).max(1),
            sequence: 0,
            outgoing: VecDeque::new(),
            outgoing_bytes: 0,
            counters: AutopilotCounters::default(),
        };
        if config.start_airborne {
            ap.armed = true;
        }
        ap
    }

    /// The vehicle.
    pub fn quadrotor(&self) -> &Quadrotor {
        &self.quad
    }

    /// The settings.
    pub fn config(&self) -> &AutopilotConfig {
        &self.config
    }

    /// Whether the motors are armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// The flight mode.
    pub fn mode(&self) -> FlightMode {
        self.mode
    }

    /// The counters.
    pub fn counters(&self) -> &AutopilotCounters {
        &self.counters
    }

    /// The autopilot's time (ns since the epoch): how far physics has run.
    pub fn time_ns(&self) -> u64 {
        self.time_ns
    }

    /// The position the autopilot believes (truth + navigation error), ENU (m).
    pub fn estimated_position_m(&self) -> [f64; 3] {
        let p = self.quad.state().position_m;
        [p[0] + self.navigation_error_m[0], p[1] + self.navigation_error_m[1], p[2] + self.navigation_error_m[2]]
    }

    /// When the next telemetry message (HEARTBEAT, ATTITUDE / LOCAL_POSITION_NED or
    /// GLOBAL_POSITION_INT) is due (ns since the epoch). It is produced by the first control step
    /// at or after this time, so a lockstep host that wakes here finds it in `poll_outgoing`.
    pub fn next_telemetry_ns(&self) -> u64 {
        self.next_heartbeat_ns.min(self.next_attitude_ns).min(self.next_global_ns)
    }

    /// The position the hold mode keeps (ENU, m, in the estimate's frame).
    pub fn hold_position_m(&self) -> [f64; 3] {
        self.hold_position_m
    }

    /// Feed bytes received from the companion at `now_ns`. Total: never panics on any input.
    pub fn feed(&mut self, bytes: &[u8], now_ns: u64) {
        self.reader.get_mut().bytes.extend(bytes.iter().copied());
        loop {
            match self.reader.read_any_message::<MavMessage>() {
                Ok((header, msg)) => {
                    self.counters.messages_received += 1;
                    self.handle(header, msg, now_ns);
                }
                Err(mavlink::error::MessageReadError::Io(e)) if e.kind() == std::io::ErrorKind::UnexpectedEof => break,
                Err(mavlink::error::MessageReadError::Io(e)) => {
                    tracing::debug!(error = %e, "mavlink inbox read error");
                    self.counters.parse_errors += 1;
                    break;
                }
                Err(e) => {
                    tracing::debug!(error = %e, "mavlink parse error");
                    self.counters.parse_errors += 1;
                }
            }
        }
    }

    /// All telemetry and acknowledgements stamped at or before `now_ns`, as MAVLink 2 bytes.
    /// Telemetry is produced while physics runs (`step_to`), so poll after stepping.
    pub fn poll_outgoing(&mut self, now_ns: u64) -> Vec<u8> {
        let mut out = Vec::new();
        while let Some((stamp, _)) = self.outgoing.front() {
            if *stamp > now_ns {
                break;
            }
            if let Some((_, bytes)) = self.outgoing.pop_front() {
                self.outgoing_bytes -= bytes.len();
                out.extend_from_slice(&bytes);
            }
        }
        out
    }

    /// Run control and physics in fixed steps up to `now_ns`.
    pub fn step_to(&mut self, now_ns: u64) {
        let step = ns(self.config.control_step_s).max(1000);
        while self.time_ns + step <= now_ns {
            let t = self.time_ns + step;
            self.check_failsafe(t);
            let cmd = self.command();
            self.quad.step(&cmd, step as f64 / NS_PER_S);
            self.time_ns = t;
            self.telemetry(t);
        }
    }

    fn check_failsafe(&mut self, now_ns: u64) {
        if self.mode != FlightMode::Offboard {
            return;
        }
        let lost = match self.last_setpoint_ns {
            Some(t) => now_ns.saturating_sub(t) > ns(self.config.offboard_loss_timeout_s),
            None => true,
        };
        if lost {
            tracing::warn!(system = self.config.system_id, "offboard set-points lost: holding position");
            self.counters.offboard_loss_failsafes += 1;
            self.enter_hold();
        }
    }

    fn enter_hold(&mut self) {
        self.mode = FlightMode::Hold;
        self.hold_position_m = self.estimated_position_m();
        self.hold_yaw_rad = yaw_enu(self.quad.state().attitude);
    }

    fn stream_alive(&self, now_ns: u64) -> bool {
        match (self.stream_start_ns, self.last_setpoint_ns) {
            (Some(start), Some(last)) => {
                now_ns.saturating_sub(last) <= ns(self.config.setpoint_max_gap_s)
                    && now_ns.saturating_sub(start) > ns(self.config.offboard_stream_required_s)
            }
            _ => false,
        }
    }

    fn handle(&mut self, header: MavHeader, msg: MavMessage, now_ns: u64) {
        use mavlink::Message;
        if let Some(target) = msg.target_system_id() {
            if target != 0 && target != self.config.system_id {
                self.counters.messages_rejected += 1;
                return;
            }
        }
        match msg {
            MavMessage::SET_ATTITUDE_TARGET(d) => {
                let mask = d.type_mask;
                let thrust = d.thrust as f64;
                let sp = if mask.contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE) {
                    let rates_frd = [d.body_roll_rate as f64, d.body_pitch_rate as f64, d.body_yaw_rate as f64];
                    let ign = [
                        mask.contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE),
                        mask.contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE),
                        mask.contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE),
                    ];
                    let r = |i: usize| if ign[i] { 0.0 } else { rates_frd[i] };
                    // FRD → FLU: roll kept, pitch and yaw negated.
                    Setpoint::Rates(RateThrustCommand { body_rates_rad_s: [r(0), -r(1), -r(2)], thrust_normalized: thrust })
                } else {
                    let q = [d.q[0] as f64, d.q[1] as f64, d.q[2] as f64, d.q[3] as f64];
                    let n = (q.iter().map(|v| v * v).sum::<f64>()).sqrt();
                    if !(n > 0.5 && n < 1.5) {
                        self.counters.messages_rejected += 1;
                        return;
                    }
                    let q = [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
                    // NED←FRD → ENU←FLU with the same T·R·F sandwich.
                    let r = ned_frd_from_enu_flu(rotation_matrix(q));
                    Setpoint::Attitude { attitude: quat_from_matrix(r), thrust_normalized: thrust }
                };
                let finite = match sp {
                    Setpoint::Rates(c) => c.body_rates_rad_s.iter().all(|v| v.is_finite()) && thrust.is_finite(),
                    _ => thrust.is_finite(),
                };
                if !finite {
                    self.counters.messages_rejected += 1;
                    return;
                }
                self.accept_setpoint(sp, now_ns);
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => {
                if d.coordinate_frame != MavFrame::MAV_FRAME_LOCAL_NED {
                    self.counters.messages_rejected += 1;
                    return;
                }
                let m = d.type_mask;
                let has = |f: PositionTargetTypemask| m.contains(f);
                // NED → ENU: (north, east, down) → (east, north, up).
                let pos_ned = [
                    finite_or_none(d.x, has(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_X_IGNORE)),
                    finite_or_none(d.y, has(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Y_IGNORE)),
                    finite_or_none(d.z, has(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Z_IGNORE)),
                ];
                let vel_ned = [
                    finite_or_none(d.vx, has(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VX_IGNORE)),
                    finite_or_none(d.vy, has(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VY_IGNORE)),
                    finite_or_none(d.vz, has(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VZ_IGNORE)),
                ];
                let acc_ned = [
                    finite_or_none(d.afx, has(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AX_IGNORE)),
                    finite_or_none(d.afy, has(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AY_IGNORE)),
                    finite_or_none(d.afz, has(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AZ_IGNORE)),
                ];
                let to_enu = |v: [Option<f64>; 3]| [v[1], v[0], v[2].map(|z| -z)];
                let yaw = finite_or_none(d.yaw, has(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_IGNORE))
                    .map(|y| std::f64::consts::FRAC_PI_2 - y);
                let yaw_rate =
                    finite_or_none(d.yaw_rate, has(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)).map(|r| -r);
                let all = pos_ned.iter().chain(&vel_ned).chain(&acc_ned).chain([&yaw, &yaw_rate]);
                let finite = all.clone().all(|v| v.is_none_or(|x| x.is_finite()));
                if !finite {
                    self.counters.messages_rejected += 1;
                    return;
                }
                self.accept_setpoint(
                    Setpoint::Local {
                        position_m: to_enu(pos_ned),
                        velocity_m_s: to_enu(vel_ned),
                        acceleration_m_s2: to_enu(acc_ned),
                        yaw_rad: yaw,
                        yaw_rate_rad_s: yaw_rate,
                    },
                    now_ns,
                );
            }
            MavMessage::COMMAND_LONG(d) => self.handle_command(d, now_ns),
            MavMessage::HEARTBEAT(_) => {
                // The companion's heartbeat: nothing to do (PX4 uses it only for GCS-loss checks).
                let _ = header;
            }
            _ => {
                self.counters.messages_rejected += 1;
            }
        }
    }

    fn accept_setpoint(&mut self, sp: Setpoint, now_ns: u64) {
        let continuous = self.last_setpoint_ns.is_some_and(|t| now_ns.saturating_sub(t) <= ns(self.config.setpoint_max_gap_s));
        if !continuous {
            self.stream_start_ns = Some(now_ns);
        }
        self.last_setpoint_ns = Some(now_ns);
        self.setpoint = Some(sp);
        self.counters.setpoints_accepted += 1;
    }

    fn handle_command(&mut self, d: common::COMMAND_LONG_DATA, now_ns: u64) {
        let result = match d.command {
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let main_mode = d.param2;
                let sub_mode = d.param3;
                if !main_mode.is_finite() || !sub_mode.is_finite() {
                    MavResult::MAV_RESULT_DENIED
                } else {
                    let main = main_mode.round() as i64;
                    let sub = sub_mode.round() as i64;
                    if main == PX4_MAIN_MODE_OFFBOARD as i64 {
                        if self.mode == FlightMode::Offboard {
                            MavResult::MAV_RESULT_ACCEPTED
                        } else if self.stream_alive(now_ns) {
                            self.mode = FlightMode::Offboard;
                            tracing::info!(system = self.config.system_id, "OFFBOARD engaged");
                            MavResult::MAV_RESULT_ACCEPTED
                        } else {
                            self.counters.offboard_refusals += 1;
                            tracing::info!(system = self.config.system_id, "OFFBOARD refused: no set-point stream");
                            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
                        }
                    } else if (main == PX4_MAIN_MODE_AUTO as i64 && sub == PX4_SUB_MODE_AUTO_LOITER as i64)
                        || main == PX4_MAIN_MODE_POSCTL as i64
                    {
                        if self.mode != FlightMode::Hold {
                            self.enter_hold();
                        }
                        MavResult::MAV_RESULT_ACCEPTED
                    } else {
                        MavResult::MAV_RESULT_UNSUPPORTED
                    }
                }
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                let force = d.param2 == ARM_DISARM_FORCE_MAGIC;
                if d.param1 == 1.0 {
                    if !self.armed {
                        self.armed = true;
                        if self.mode == FlightMode::Hold {
                            self.enter_hold();
                        }
                        tracing::info!(system = self.config.system_id, "armed");
                    }
                    MavResult::MAV_RESULT_ACCEPTED
                } else if d.param1 == 0.0 {
                    if self.quad.on_ground() || force || !self.armed {
                        self.armed = false;
                        MavResult::MAV_RESULT_ACCEPTED
                    } else {
                        // PX4 refuses to disarm in flight without the force magic.
                        MavResult::MAV_RESULT_DENIED
                    }
                } else {
                    MavResult::MAV_RESULT_DENIED
                }
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        };
        let ack = MavMessage::COMMAND_ACK(common::COMMAND_ACK_DATA { command: d.command, result });
        self.send(now_ns, &ack);
    }

    fn send(&mut self, stamp_ns: u64, msg: &MavMessage) {
        let header = MavHeader { system_id: self.config.system_id as u32, component_id: self.config.component_id, sequence: self.sequence };
        self.sequence = self.sequence.wrapping_add(1);
        let mut bytes = Vec::with_capacity(64);
        match mavlink::write_v2_msg(&mut bytes, header, msg) {
            Ok(_) => {
                self.counters.messages_sent += 1;
                self.outgoing_bytes += bytes.len();
                self.outgoing.push_back((stamp_ns, bytes));
                while self.outgoing_bytes > self.config.max_outgoing_bytes {
                    match self.outgoing.pop_front() {
                        Some((_, b)) => {
                            self.outgoing_bytes -= b.len();
                            self.counters.outgoing_dropped += 1;
                        }
                        None => break,
                    }
                }
            }
            Err(e) => tracing::warn!(error = %e, "mavlink encode failed"),
        }
    }

    fn custom_mode(&self) -> u32 {
        match self.mode {
            FlightMode::Offboard => PX4_MAIN_MODE_OFFBOARD << 16,
            FlightMode::Hold => (PX4_MAIN_MODE_AUTO << 16) | (PX4_SUB_MODE_AUTO_LOITER << 24),
        }
    }

    fn telemetry(&mut self, t: u64) {
        let time_boot_ms = (t / 1_000_000) as u32;
        if t >= self.next_heartbeat_ns {
            self.next_heartbeat_ns = next_multiple(t, ns(self.config.heartbeat_period_s));
            let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
            if self.armed {
                base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
            }
            if self.mode == FlightMode::Offboard {
                base |= MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
            }
            let hb = MavMessage::HEARTBEAT(common::HEARTBEAT_DATA {
                custom_mode: self.custom_mode(),
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: base,
                system_status: if self.armed { MavState::MAV_STATE_ACTIVE } else { MavState::MAV_STATE_STANDBY },
                mavlink_version: 3,
            });
            self.send(t, &hb);
        }
        if t >= self.next_global_ns {
            let period = ns(self.config.global_position_period_s).max(1);
            self.next_global_ns = next_multiple(t, period);
            self.step_navigation_error(period as f64 / NS_PER_S);
            let s = *self.quad.state();
            let est = self.estimated_position_m();
            let g = enu_to_geodetic(est, &self.config.origin);
            let v_ned = enu_to_ned(s.velocity_m_s);
            let yaw_ned = std::f64::consts::FRAC_PI_2 - yaw_enu(s.attitude);
            let hdg = yaw_ned.to_degrees().rem_euclid(360.0);
            let clamp_i16 = |v: f64| (v * 100.0).round().clamp(i16::MIN as f64, i16::MAX as f64) as i16;
            let msg = MavMessage::GLOBAL_POSITION_INT(common::GLOBAL_POSITION_INT_DATA {
                time_boot_ms,
                lat: (g.latitude_deg * 1e7).round() as i32,
                lon: (g.longitude_deg * 1e7).round() as i32,
                alt: (g.height_m * 1000.0).round() as i32,
                relative_alt: ((g.height_m - self.config.origin.height_m) * 1000.0).round() as i32,
                vx: clamp_i16(v_ned[0]),
                vy: clamp_i16(v_ned[1]),
                vz: clamp_i16(v_ned[2]),
                hdg: ((hdg * 100.0).round() as u16) % 36000,
            });
            self.send(t, &msg);
        }
        if t >= self.next_attitude_ns {
            self.next_attitude_ns = next_multiple(t, ns(self.config.attitude_period_s));
            let s = *self.quad.state();
            let r = ned_frd_from_enu_flu(rotation_matrix(s.attitude));
            let [roll, pitch, yaw] = euler_zyx(r);
            let w = s.body_rates_rad_s;
            let att = MavMessage::ATTITUDE(common::ATTITUDE_DATA {
                time_boot_ms,
                roll: roll as f32,
                pitch: pitch as f32,
                yaw: yaw as f32,
                rollspeed: w[0] as f32,
                pitchspeed: -w[1] as f32,
                yawspeed: -w[2] as f32,
            });
            self.send(t, &att);
            let p = enu_to_ned(self.estimated_position_m());
            let v = enu_to_ned(s.velocity_m_s);
            let lp = MavMessage::LOCAL_POSITION_NED(common::LOCAL_POSITION_NED_DATA {
                time_boot_ms,
                x: p[0] as f32,
                y: p[1] as f32,
                z: p[2] as f32,
                vx: v[0] as f32,
                vy: v[1] as f32,
                vz: v[2] as f32,
            });
            self.send(t, &lp);
        }
    }

    fn step_navigation_error(&mut self, dt_s: f64) {
        let tau = self.config.navigation_error_time_constant_s;
        let stds = [
            self.config.navigation_error_horizontal_std_m,
            self.config.navigation_error_horizontal_std_m,
            self.config.navigation_error_vertical_std_m,
        ];
        let a = if tau > 0.0 { (-dt_s / tau).exp() } else { 0.0 };
        for (e, std) in self.navigation_error_m.iter_mut().zip(stds) {
            let xi: f64 = self.rng.sample(StandardNormal);
            *e = if std > 0.0 { *e * a + std * (1.0 - a * a).sqrt() * xi } else { 0.0 };
        }
    }

    /// The rate/thrust command for the current mode and set-point.
    fn command(&self) -> RateThrustCommand {
        if !self.armed {
            return RateThrustCommand::default();
        }
        match (self.mode, self.setpoint) {
            (FlightMode::Offboard, Some(Setpoint::Rates(c))) => c,
            (FlightMode::Offboard, Some(Setpoint::Attitude { attitude, thrust_normalized })) => {
                let mut c = self.attitude_control(attitude, 0.0);
                c.thrust_normalized = thrust_normalized;
                c
            }
            (FlightMode::Offboard, Some(Setpoint::Local { position_m, velocity_m_s, acceleration_m_s2, yaw_rad, yaw_rate_rad_s })) => {
                let yaw = yaw_rad.unwrap_or_else(|| yaw_enu(self.quad.state().attitude));
                self.position_control(position_m, velocity_m_s, acceleration_m_s2, yaw, yaw_rate_rad_s.unwrap_or(0.0))
            }
            _ => {
                let h = self.hold_position_m;
                self.position_control([Some(h[0]), Some(h[1]), Some(h[2])], [None; 3], [None; 3], self.hold_yaw_rad, 0.0)
            }
        }
    }

    /// PX4-like cascade: position P → velocity P → thrust vector → attitude → body rates.
    fn position_control(
        &self,
        position_m: [Option<f64>; 3],
        velocity_m_s: [Option<f64>; 3],
        acceleration_m_s2: [Option<f64>; 3],
        yaw_rad: f64,
        yaw_rate_rad_s: f64,
    ) -> RateThrustCommand {
        let c = &self.config;
        let s = self.quad.state();
        let p = self.estimated_position_m();
        let v = s.velocity_m_s;
        let kp = [c.position_gain_xy, c.position_gain_xy, c.position_gain_z];
        let kv = [c.velocity_gain_xy, c.velocity_gain_xy, c.velocity_gain_z];
        let mut v_cmd = [0.0; 3];
        for i in 0..3 {
            let ff = velocity_m_s[i].unwrap_or(0.0);
            v_cmd[i] = match position_m[i] {
                Some(target) => ff + kp[i] * (target - p[i]),
                // Neither position nor velocity: hold the current velocity on that axis at zero.
                None => ff,
            };
        }
        let h = (v_cmd[0] * v_cmd[0] + v_cmd[1] * v_cmd[1]).sqrt();
        if h > c.max_speed_xy_m_s && h > 0.0 {
            let k = c.max_speed_xy_m_s / h;
            v_cmd[0] *= k;
            v_cmd[1] *= k;
        }
        v_cmd[2] = v_cmd[2].clamp(-c.max_speed_z_m_s, c.max_speed_z_m_s);
        let params = self.quad.params();
        let drag = params.linear_drag_n_s_m / params.mass_kg;
        let mut t = [0.0; 3];
        for i in 0..3 {
            t[i] = acceleration_m_s2[i].unwrap_or(0.0) + kv[i] * (v_cmd[i] - v[i]) + drag * v[i];
        }
        t[2] += GRAVITY_M_S2;
        // Keep some upward thrust, then limit the tilt by shrinking the horizontal part.
        t[2] = t[2].max(0.1 * GRAVITY_M_S2);
        let th = (t[0] * t[0] + t[1] * t[1]).sqrt();
        let max_h = t[2] * c.max_tilt_rad.tan();
        if th > max_h && th > 0.0 {
            let k = max_h / th;
            t[0] *= k;
            t[1] *= k;
        }
        let norm = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
        let zb = [t[0] / norm, t[1] / norm, t[2] / norm];
        let (sy, cy) = yaw_rad.sin_cos();
        let xc = [cy, sy, 0.0];
        let yb = normalize3(cross(zb, xc));
        let xb = cross(yb, zb);
        // Columns x_b, y_b, z_b.
        let r_d = [[xb[0], yb[0], zb[0]], [xb[1], yb[1], zb[1]], [xb[2], yb[2], zb[2]]];
        let q_d = quat_from_matrix(r_d);
        let mut cmd = self.attitude_control(q_d, yaw_rate_rad_s);
        let body_z = rotate(s.attitude, [0.0, 0.0, 1.0]);
        let f = params.mass_kg * (t[0] * body_z[0] + t[1] * body_z[1] + t[2] * body_z[2]);
        cmd.thrust_normalized = (f / params.max_thrust_n).clamp(0.0, 1.0);
        cmd
    }

    /// Quaternion-error attitude P controller with yaw-rate feed-forward (FLU body rates).
    fn attitude_control(&self, q_d: [f64; 4], yaw_rate_ff_rad_s: f64) -> RateThrustCommand {
        let q = self.quad.state().attitude;
        let mut e = quat_mul(quat_conj(q), q_d);
        if e[0] < 0.0 {
            e = [-e[0], -e[1], -e[2], -e[3]];
        }
        let c = &self.config;
        RateThrustCommand {
            body_rates_rad_s: [2.0 * c.attitude_gain * e[1], 2.0 * c.attitude_gain * e[2], 2.0 * c.yaw_gain * e[3] + yaw_rate_ff_rad_s],
            thrust_normalized: 0.0,
        }
    }
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn normalize3(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if n > 1e-9 {
        [v[0] / n, v[1] / n, v[2] / n]
    } else {
        // z_b parallel to the heading vector: impossible under the tilt limit; pick +y.
        [0.0, 1.0, 0.0]
    }
}

/// Helpers to build the companion's side of the conversation (tests, benches, examples).
pub mod companion {
    use super::*;

    /// Encode one message as a MAVLink 2 frame from system 255 (a companion / GCS).
    pub fn encode(msg: &MavMessage, sequence: u8) -> Vec<u8> {
        let mut bytes = Vec::new();
        let header = MavHeader { system_id: 255, component_id: 191, sequence };
        if let Err(e) = mavlink::write_v2_msg(&mut bytes, header, msg) {
            tracing::warn!(error = %e, "encode failed");
        }
        bytes
    }

    /// SET_POSITION_TARGET_LOCAL_NED holding an ENU position (converted to NED here) and ENU yaw.
    pub fn position_target_enu(target_system: u8, position_enu_m: [f64; 3], yaw_enu_rad: f64) -> MavMessage {
        let n = enu_to_ned(position_enu_m);
        let ignore = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VX_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VY_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VZ_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AX_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AY_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE;
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(common::SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms: 0,
            x: n[0] as f32,
            y: n[1] as f32,
            z: n[2] as f32,
            yaw: (std::f64::consts::FRAC_PI_2 - yaw_enu_rad) as f32,
            type_mask: ignore,
            target_system,
            target_component: 1,
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            ..Default::default()
        })
    }

    /// SET_ATTITUDE_TARGET with FRD body rates and normalized thrust (attitude ignored).
    pub fn rates_target_frd(target_system: u8, body_rates_frd_rad_s: [f64; 3], thrust: f64) -> MavMessage {
        MavMessage::SET_ATTITUDE_TARGET(common::SET_ATTITUDE_TARGET_DATA {
            time_boot_ms: 0,
            q: [1.0, 0.0, 0.0, 0.0],
            body_roll_rate: body_rates_frd_rad_s[0] as f32,
            body_pitch_rate: body_rates_frd_rad_s[1] as f32,
            body_yaw_rate: body_rates_frd_rad_s[2] as f32,
            thrust: thrust as f32,
            target_system,
            target_component: 1,
            type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
        })
    }

    /// COMMAND_LONG `MAV_CMD_DO_SET_MODE` with a PX4 custom main / sub mode.
    pub fn set_mode(target_system: u8, main_mode: u32, sub_mode: u32) -> MavMessage {
        MavMessage::COMMAND_LONG(common::COMMAND_LONG_DATA {
            param1: 1.0, // MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            param2: main_mode as f32,
            param3: sub_mode as f32,
            command: MavCmd::MAV_CMD_DO_SET_MODE,
            target_system,
            target_component: 1,
            ..Default::default()
        })
    }

    /// COMMAND_LONG `MAV_CMD_COMPONENT_ARM_DISARM`.
    pub fn arm(target_system: u8, arm: bool) -> MavMessage {
        MavMessage::COMMAND_LONG(common::COMMAND_LONG_DATA {
            param1: if arm { 1.0 } else { 0.0 },
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system,
            target_component: 1,
            ..Default::default()
        })
    }

    /// Decode every message in `bytes` (the autopilot's output).
    pub fn decode_all(bytes: &[u8]) -> Vec<MavMessage> {
        let mut reader = MavlinkReader::new(bytes);
        let mut out = Vec::new();
        loop {
            match reader.read_any_message::<MavMessage>() {
                Ok((_, m)) => out.push(m),
                Err(mavlink::error::MessageReadError::Io(_)) => break,
                Err(_) => continue,
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::companion::*;
    use super::*;
    use crate::quadrotor::QuadrotorParams;
    use proptest::prelude::*;
    use rand::SeedableRng;

    const MS: u64 = 1_000_000;

    fn autopilot(start_airborne: bool, z: f64) -> Autopilot {
        let config = AutopilotConfig {
            start_airborne,
            navigation_error_horizontal_std_m: 0.0,
            navigation_error_vertical_std_m: 0.0,
            ..Default::default()
        };
        Autopilot::new(config, Quadrotor::new(QuadrotorParams::default(), [1.0, 1.0, z]), ChaCha8Rng::seed_from_u64(1))
    }

    fn acks(bytes: &[u8]) -> Vec<(MavCmd, MavResult)> {
        decode_all(bytes)
            .into_iter()
            .filter_map(|m| match m {
                MavMessage::COMMAND_ACK(a) => Some((a.command, a.result)),
                _ => None,
            })
            .collect()
    }

    /// Stream position set-points at 20 Hz from `from_ns` to `to_ns`, stepping the autopilot.
    fn stream(ap: &mut Autopilot, target: [f64; 3], from_ns: u64, to_ns: u64) -> Vec<u8> {
        let mut out = Vec::new();
        let mut t = from_ns;
        let mut seq = 0u8;
        while t < to_ns {
            ap.step_to(t);
            ap.feed(&encode(&position_target_enu(1, target, 0.0), seq), t);
            seq = seq.wrapping_add(1);
            out.extend(ap.poll_outgoing(t));
            t += 50 * MS;
        }
        ap.step_to(to_ns);
        out.extend(ap.poll_outgoing(to_ns));
        out
    }

    #[test]
    fn refuses_offboard_without_a_setpoint_stream() {
        let mut ap = autopilot(false, 0.0);
        ap.step_to(500 * MS);
        ap.feed(&encode(&set_mode(1, PX4_MAIN_MODE_OFFBOARD, 0), 0), 500 * MS);
        let out = ap.poll_outgoing(500 * MS);
        assert_eq!(acks(&out), vec![(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_TEMPORARILY_REJECTED)]);
        assert_eq!(ap.mode(), FlightMode::Hold);
        // A stream of only 0.6 s is still too short.
        stream(&mut ap, [1.0, 1.0, 2.0], 600 * MS, 1200 * MS);
        ap.feed(&encode(&set_mode(1, PX4_MAIN_MODE_OFFBOARD, 0), 1), 1200 * MS);
        assert_eq!(acks(&ap.poll_outgoing(1200 * MS)), vec![(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_TEMPORARILY_REJECTED)]);
        assert_eq!(ap.counters().offboard_refusals, 2);
    }

    #[test]
    fn takes_off_in_offboard_then_holds_when_setpoints_stop() {
        let mut ap = autopilot(false, 0.0);
        let target = [3.0, 4.0, 2.5];
        stream(&mut ap, target, 0, 1500 * MS);
        ap.feed(&encode(&set_mode(1, PX4_MAIN_MODE_OFFBOARD, 0), 0), 1500 * MS);
        ap.feed(&encode(&arm(1, true), 1), 1500 * MS);
        let out = ap.poll_outgoing(1500 * MS);
        assert_eq!(
            acks(&out),
            vec![
                (MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED),
                (MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, MavResult::MAV_RESULT_ACCEPTED)
            ]
        );
        assert_eq!(ap.mode(), FlightMode::Offboard);
        assert!(ap.armed());
        stream(&mut ap, target, 1500 * MS, 15_000 * MS);
        let p = ap.quadrotor().state().position_m;
        for i in 0..3 {
            assert!((p[i] - target[i]).abs() < 0.05, "did not reach target: {p:?}");
        }
        // Stop streaming: after COM_OF_LOSS_T = 1 s the autopilot holds where it is.
        ap.step_to(15_900 * MS);
        assert_eq!(ap.mode(), FlightMode::Offboard);
        ap.step_to(16_100 * MS);
        assert_eq!(ap.mode(), FlightMode::Hold);
        assert_eq!(ap.counters().offboard_loss_failsafes, 1);
        ap.step_to(30_000 * MS);
        let q = ap.quadrotor().state().position_m;
        for i in 0..3 {
            assert!((q[i] - target[i]).abs() < 0.05, "drifted in hold: {q:?}");
        }
        // The heartbeat reports AUTO.LOITER, armed, PX4.
        let hb = decode_all(&ap.poll_outgoing(30_000 * MS))
            .into_iter()
            .filter_map(|m| if let MavMessage::HEARTBEAT(h) = m { Some(h) } else { None })
            .next_back();
        let hb = hb.expect("heartbeat");
        assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_PX4);
        assert_eq!(hb.custom_mode, (4 << 16) | (3 << 24));
        assert!(hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
    }

    #[test]
    fn rate_setpoints_pass_through_with_frd_to_flu() {
        let mut ap = autopilot(true, 10.0);
        let hover = QuadrotorParams::default().hover_thrust_normalized();
        let mut t = 0;
        while t < 1200 * MS {
            ap.step_to(t);
            ap.feed(&encode(&rates_target_frd(1, [0.0, 0.0, 0.5], hover), 0), t);
            t += 20 * MS;
        }
        ap.feed(&encode(&set_mode(1, PX4_MAIN_MODE_OFFBOARD, 0), 0), t);
        assert_eq!(ap.mode(), FlightMode::Offboard);
        while t < 3000 * MS {
            ap.step_to(t);
            ap.feed(&encode(&rates_target_frd(1, [0.0, 0.0, 0.5], hover), 0), t);
            t += 20 * MS;
        }
        // FRD yaw rate +0.5 (clockwise seen from above) is FLU −0.5.
        let w = ap.quadrotor().state().body_rates_rad_s;
        assert!((w[2] + 0.5).abs() < 1e-6, "{w:?}");
    }

    #[test]
    fn telemetry_rates_and_ned_frames() {
        let mut ap = autopilot(true, 2.0);
        ap.step_to(2000 * MS);
        let msgs = decode_all(&ap.poll_outgoing(2000 * MS));
        let count = |f: &dyn Fn(&MavMessage) -> bool| msgs.iter().filter(|m| f(m)).count();
        assert_eq!(count(&|m| matches!(m, MavMessage::HEARTBEAT(_))), 2);
        assert_eq!(count(&|m| matches!(m, MavMessage::ATTITUDE(_))), 100);
        assert_eq!(count(&|m| matches!(m, MavMessage::GLOBAL_POSITION_INT(_))), 20);
        let lp = msgs.iter().rev().find_map(|m| if let MavMessage::LOCAL_POSITION_NED(l) = m { Some(l.clone()) } else { None });
        let lp = lp.expect("local position");
        // ENU (1, 1, 2) → NED (north 1, east 1, down −2).
        assert!((lp.x - 1.0).abs() < 1e-3 && (lp.y - 1.0).abs() < 1e-3 && (lp.z + 2.0).abs() < 1e-3, "{lp:?}");
        let gp = msgs.iter().rev().find_map(|m| if let MavMessage::GLOBAL_POSITION_INT(g) = m { Some(g.clone()) } else { None });
        let gp = gp.expect("global position");
        assert!((gp.relative_alt - 2000).abs() <= 2, "{}", gp.relative_alt);
        // Facing east (ENU yaw 0) is NED yaw +90°.
        let att = msgs.iter().rev().find_map(|m| if let MavMessage::ATTITUDE(a) = m { Some(a.clone()) } else { None });
        let att = att.expect("attitude");
        assert!((att.yaw as f64 - std::f64::consts::FRAC_PI_2).abs() < 1e-3, "{att:?}");
        assert_eq!(gp.hdg, 9000);
    }

    #[test]
    fn split_frames_and_garbage_are_handled() {
        let mut ap = autopilot(false, 0.0);
        let mut bytes = vec![0xFD, 0x00, 0x13, 0x37];
        bytes.extend(encode(&position_target_enu(1, [0.0, 0.0, 1.0], 0.0), 0));
        bytes.extend([0xFD; 7]);
        bytes.extend(encode(&position_target_enu(1, [0.0, 0.0, 1.0], 0.0), 1));
        for chunk in bytes.chunks(5) {
            ap.feed(chunk, 0);
        }
        assert_eq!(ap.counters().setpoints_accepted, 2);
        // Messages for another system are ignored.
        ap.feed(&encode(&position_target_enu(7, [0.0, 0.0, 1.0], 0.0), 2), 0);
        assert_eq!(ap.counters().setpoints_accepted, 2);
        assert_eq!(ap.counters().messages_rejected, 1);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn decoding_is_total(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
            let mut ap = autopilot(false, 0.0);
            ap.feed(&bytes, 0);
            ap.step_to(100 * MS);
            let _ = ap.poll_outgoing(100 * MS);
        }
    }
}
