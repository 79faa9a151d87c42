//! The controller as a runtime stage: `Trajectory` and `NeighborState` in, `VehicleState` out, and
//! MAVLink to the autopilot through an injected [`DatagramLink`] (UDP, serial, or the runtime's
//! in-memory pair, as the simulator's stage uses).
//!
//! Each activation at `now` (the host's clock, the only one):
//! 1. takes the newest trajectory (validated, else the previous one stays) and every neighbour state;
//! 2. reads every byte waiting on the link and feeds the MAVLink decoder;
//! 3. publishes one `VehicleState` if the decoded telemetry changed since the last one
//!    (`stamp_ns` = telemetry time, the older of position and attitude);
//! 4. at the control instants (`rate_hz` grid, the stage's `next_wakeup_ns`) evaluates the
//!    trajectory at `now`, runs [`Controller::step`] (watchdog, ORCA, cascade) and sends the
//!    set-point with heartbeats and the offboard sequence through the link.
//!
//! Degraded modes (stale trajectory → hold, lost telemetry → set-points withheld) show in the
//! health counters ([`ControllerStage::counters`]) and in full in [`ControllerStage::diagnostics`].

use crate::mavlink_link::{LinkConfig, LinkCounters, LinkSetupError, MavlinkLink, OffboardPhase, VehicleState};
use crate::neighbours::NeighbourObservation;
use crate::trajectory::PolynomialTrajectory;
use crate::transport::{LinkError, SerialLink, StreamAsDatagrams};
use crate::watchdog::SafetyMode;
use crate::{Controller, ControllerCounters};
use ipc_types::{NeighborStateTopic, StageKind, TrajectoryTopic, VehicleStateTopic};
use runtime::link::{DatagramLink, UdpLink};
use runtime::{Context, Input, Output, PortDeclarations, Stage, StageError};
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;

/// Datagrams read per activation at most, so a flooding peer cannot starve the control loop:
/// the simulator and PX4 SITL send one MAVLink frame per datagram, ~4 per 20 ms period; 256 is
/// over a second of telemetry. The rest waits for the next activation (order kept).
const MAX_RECEIVES_PER_STEP: usize = 256;
/// Neighbour states kept at most (one per teammate; the id space is untrusted): 2 × MAX_AGENTS.
const MAX_NEIGHBOURS: usize = 2 * ipc_types::MAX_AGENTS;

/// Which byte transport carries MAVLink to the autopilot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TransportKind {
    /// UDP (PX4 SITL, our simulator, or a networked autopilot).
    #[default]
    Udp,
    /// A serial port (the autopilot's TELEM2, or a telemetry radio).
    Serial,
}

/// Transport settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransportConfig {
    /// Which transport. `udp`: PX4 SITL and the simulator speak UDP.
    pub kind: TransportKind,
    /// Local UDP address to bind. "0.0.0.0:14540": PX4 SITL's onboard (offboard-API) MAVLink
    /// instance sends to port 14540 (`mavlink start -u 14580 -o 14540`, the MAVSDK/MAVROS default).
    pub udp_local_address: String,
    /// Where the autopilot listens, "host:port". "127.0.0.1:14580": PX4 SITL instance 0's onboard
    /// link (instance n: 14580 + n). Empty: answer whoever sent the first datagram.
    pub udp_autopilot_address: String,
    /// Serial device. "/dev/ttyUSB0": a USB-UART cable to the flight controller's TELEM2 port.
    pub serial_path: String,
    /// Serial baud rate. 921600: PX4's TELEM2 companion default (SER_TEL2_BAUD); a 900 MHz
    /// telemetry radio needs 57600.
    pub serial_baud_rate: u32,
}

impl Default for TransportConfig {
    fn default() -> Self {
        Self {
            kind: TransportKind::Udp,
            udp_local_address: "0.0.0.0:14540".into(),
            udp_autopilot_address: "127.0.0.1:14580".into(),
            serial_path: "/dev/ttyUSB0".into(),
            serial_baud_rate: 921_600,
        }
    }
}

/// The controller process's configuration (`--config` TOML). The mission writes the search area
/// (`[control] area_min_m`, `area_max_m`) and the geodetic origin (`[mavlink.origin]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageConfig {
    /// Control law, watchdog ages, rate and search area (see [`crate::Config`]). `agent_id` is
    /// replaced by the process's `--agent`.
    pub control: crate::Config,
    /// MAVLink link: ids, offboard sequence timing, signing, position source, geodetic origin.
    /// `setpoint_mode` is replaced by `control.mode` so the two cannot disagree.
    pub mavlink: LinkConfig,
    /// Byte transport to the autopilot.
    pub transport: TransportConfig,
    /// Derive the MAVLink system id (ours and the autopilot's) from the agent: agent + 1. true:
    /// the simulator numbers its vehicles so, as does multi-vehicle PX4 SITL (MAV_SYS_ID =
    /// instance + 1); false: use `mavlink.system_id` / `mavlink.target_system` as written.
    pub system_id_from_agent: bool,
}

impl Default for StageConfig {
    fn default() -> Self {
        Self {
            control: crate::Config::default(),
            mavlink: LinkConfig::default(),
            transport: TransportConfig::default(),
            system_id_from_agent: true,
        }
    }
}

/// Why the stage could not be built.
#[derive(Debug, thiserror::Error)]
pub enum StageBuildError {
    /// The control configuration is invalid.
    #[error("controller config: {0}")]
    Config(#[from] crate::ConfigError),
    /// The MAVLink configuration is invalid.
    #[error("mavlink config: {0}")]
    Mavlink(#[from] LinkSetupError),
    /// The serial transport could not be opened.
    #[error("transport: {0}")]
    Transport(#[from] LinkError),
    /// The UDP socket could not be bound.
    #[error("cannot bind UDP {address}: {source}")]
    Bind {
        /// The local address.
        address: String,
        /// The cause.
        source: std::io::Error,
    },
    /// An address in the transport config does not parse.
    #[error("invalid address {address:?}: {reason}")]
    Address {
        /// The text.
        address: String,
        /// The parser's message.
        reason: String,
    },
    /// The agent id does not give a MAVLink system id (1..=255).
    #[error("agent {0} has no MAVLink system id (agent + 1 must be ≤ 255)")]
    SystemId(u32),
}

/// Counters of the stage itself (beyond the controller's and the link's).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StageCounters {
    /// `VehicleState` messages published.
    pub vehicle_states_published: u64,
    /// Trajectory messages accepted.
    pub trajectories_accepted: u64,
    /// Trajectory messages refused as invalid (the previous one stays).
    pub trajectories_rejected: u64,
    /// Neighbour states received.
    pub neighbour_states_received: u64,
    /// Control steps that sent a set-point.
    pub setpoints_sent: u64,
    /// Control steps that withheld the set-point (no telemetry yet, or telemetry lost).
    pub setpoints_withheld: u64,
    /// Bytes received from the link.
    pub link_bytes_received: u64,
    /// Bytes sent to the link.
    pub link_bytes_sent: u64,
    /// Link send failures (includes UDP with no peer known yet).
    pub link_send_errors: u64,
    /// Link receive failures.
    pub link_receive_errors: u64,
}

/// Everything the stage counts, for tests and reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Diagnostics {
    /// The control law's counters (degraded modes included).
    pub controller: ControllerCounters,
    /// The MAVLink link's counters.
    pub link: LinkCounters,
    /// The stage's own counters.
    pub stage: StageCounters,
    /// The watchdog's current mode.
    pub safety_mode: SafetyMode,
    /// Where the offboard sequence is.
    pub offboard_phase: OffboardPhase,
}

/// The controller stage (kind `Controller`, one per robot).
pub struct ControllerStage {
    agent: u32,
    trajectory_in: Input<TrajectoryTopic>,
    neighbours_in: Input<NeighborStateTopic>,
    vehicle_state_out: Output<VehicleStateTopic>,
    controller: Controller,
    mavlink: MavlinkLink,
    link: Box<dyn DatagramLink>,
    trajectory: Option<PolynomialTrajectory>,
    neighbours: Vec<NeighbourObservation>,
    last_published: Option<VehicleState>,
    vehicle_state_seq: u64,
    period_ns: u64,
    next_control_ns: u64,
    counters: StageCounters,
}

fn parse_address(text: &str) -> Result<SocketAddr, StageBuildError> {
    use std::net::ToSocketAddrs;
    let mut addresses = text.to_socket_addrs().map_err(|e| StageBuildError::Address { address: text.into(), reason: e.to_string() })?;
    addresses.next().ok_or_else(|| StageBuildError::Address { address: text.into(), reason: "resolves to nothing".into() })
}

/// Opens the configured transport.
pub fn open_transport(config: &TransportConfig) -> Result<Box<dyn DatagramLink>, StageBuildError> {
    Ok(match config.kind {
        TransportKind::Udp => {
            let peer =
                if config.udp_autopilot_address.trim().is_empty() { None } else { Some(parse_address(&config.udp_autopilot_address)?) };
            let local = parse_address(&config.udp_local_address)?;
            let link =
                UdpLink::bind(local, peer).map_err(|source| StageBuildError::Bind { address: config.udp_local_address.clone(), source })?;
            tracing::info!(local = ?link.local_addr().ok(), ?peer, "MAVLink over UDP");
            Box::new(link)
        }
        TransportKind::Serial => {
            tracing::info!(path = %config.serial_path, baud = config.serial_baud_rate, "MAVLink over serial");
            Box::new(StreamAsDatagrams(SerialLink::open(&config.serial_path, config.serial_baud_rate)?))
        }
    })
}

/// Everything built from a validated config before any transport is opened.
struct Validated {
    controller: Controller,
    mavlink: MavlinkLink,
    period_ns: u64,
}

/// Validates the whole config for robot `agent` (control law, MAVLink, system ids) without
/// opening anything.
fn validate(mut config: StageConfig, agent: u32) -> Result<Validated, StageBuildError> {
    if config.control.agent_id != 0 && config.control.agent_id != agent {
        tracing::warn!(config = config.control.agent_id, agent, "control.agent_id differs from --agent: using --agent");
    }
    config.control.agent_id = agent;
    config.mavlink.setpoint_mode = config.control.mode;
    if config.system_id_from_agent {
        let id = u8::try_from(agent.saturating_add(1)).map_err(|_| StageBuildError::SystemId(agent))?;
        config.mavlink.system_id = id;
        config.mavlink.target_system = id;
    }
    // saturates for a rate the controller's validation then refuses
    let period_ns = ((1e9 / config.control.rate_hz).round() as u64).max(1);
    let controller = Controller::new(config.control)?;
    let mavlink = MavlinkLink::new(config.mavlink, 0)?;
    Ok(Validated { controller, mavlink, period_ns })
}

/// Checks the transport's settings (addresses parse, a serial path is given) without opening it.
fn validate_transport(config: &TransportConfig) -> Result<(), StageBuildError> {
    match config.kind {
        TransportKind::Udp => {
            parse_address(&config.udp_local_address)?;
            if !config.udp_autopilot_address.trim().is_empty() {
                parse_address(&config.udp_autopilot_address)?;
            }
        }
        TransportKind::Serial => {
            if config.serial_path.trim().is_empty() {
                return Err(StageBuildError::Address { address: String::new(), reason: "transport.serial_path is empty".into() });
            }
        }
    }
    Ok(())
}

/// The ports of the stage, in the order [`ControllerStage::new`] declares them.
struct Ports {
    trajectory_in: Input<TrajectoryTopic>,
    neighbours_in: Input<NeighborStateTopic>,
    vehicle_state_out: Output<VehicleStateTopic>,
}

impl Ports {
    fn declare(agent: u32, ports: &mut PortDeclarations) -> Self {
        Self {
            trajectory_in: ports.input::<TrajectoryTopic>(agent),
            neighbours_in: ports.input::<NeighborStateTopic>(agent),
            vehicle_state_out: ports.output::<VehicleStateTopic>(agent),
        }
    }
}

impl ControllerStage {
    /// Declares into `ports` the ports the stage of robot `agent` has, as [`new`](Self::new)
    /// does, without building the stage or opening its MAVLink transport: for tools that check
    /// a launch's stage graph.
    pub fn declare_ports(agent: u32, ports: &mut PortDeclarations) {
        Ports::declare(agent, ports);
    }

    /// Builds the stage with the configured transport (UDP or serial). The whole config is
    /// validated first: a config error never leaves a port or socket opened (a serial port
    /// held open by a failing start would be busy for the next one).
    pub fn new(config: StageConfig, agent: u32, ports: &mut PortDeclarations) -> Result<Self, StageBuildError> {
        validate_transport(&config.transport)?;
        let transport = config.transport.clone();
        let validated = validate(config, agent)?;
        let link = open_transport(&transport)?;
        Ok(Self::assemble(validated, agent, ports, link))
    }

    /// Builds the stage over an injected link (an in-memory one in the in-process host and tests).
    pub fn new_with_link(
        config: StageConfig,
        agent: u32,
        ports: &mut PortDeclarations,
        link: Box<dyn DatagramLink>,
    ) -> Result<Self, StageBuildError> {
        let validated = validate(config, agent)?;
        Ok(Self::assemble(validated, agent, ports, link))
    }

    fn assemble(validated: Validated, agent: u32, ports: &mut PortDeclarations, link: Box<dyn DatagramLink>) -> Self {
        let Validated { controller, mavlink, period_ns } = validated;
        let Ports { trajectory_in, neighbours_in, vehicle_state_out } = Ports::declare(agent, ports);
        Self {
            agent,
            trajectory_in,
            neighbours_in,
            vehicle_state_out,
            controller,
            mavlink,
            link,
            trajectory: None,
            neighbours: Vec::with_capacity(MAX_NEIGHBOURS),
            last_published: None,
            vehicle_state_seq: 0,
            period_ns,
            next_control_ns: 0,
            counters: StageCounters::default(),
        }
    }

    /// Every counter, the safety mode and the offboard phase.
    pub fn diagnostics(&self) -> Diagnostics {
        Diagnostics {
            controller: self.controller.counters(),
            link: self.mavlink.counters(),
            stage: self.counters,
            safety_mode: self.controller.mode(),
            offboard_phase: self.mavlink.phase(),
        }
    }

    /// The vehicle state last decoded from telemetry.
    pub fn vehicle_state(&self) -> Option<VehicleState> {
        self.mavlink.vehicle_state()
    }

    /// The trajectory in force.
    pub fn trajectory(&self) -> Option<&PolynomialTrajectory> {
        self.trajectory.as_ref()
    }

    fn send(&mut self, bytes: &[u8]) {
        if bytes.is_empty() {
            return;
        }
        match self.link.send(bytes) {
            Ok(()) => self.counters.link_bytes_sent += bytes.len() as u64,
            Err(error) => {
                self.counters.link_send_errors += 1;
                tracing::debug!(%error, "link send failed");
            }
        }
    }

    fn take_inputs(&mut self, ctx: &mut dyn Context) {
        if let Some(message) = ctx.take_latest(self.trajectory_in) {
            match PolynomialTrajectory::from_message(&message) {
                Ok(trajectory) => {
                    self.counters.trajectories_accepted += 1;
                    self.trajectory = Some(trajectory);
                }
                Err(error) => {
                    self.counters.trajectories_rejected += 1;
                    tracing::warn!(%error, "trajectory refused; keeping the previous one");
                }
            }
        }
        let mut received = 0u64;
        let neighbours = &mut self.neighbours;
        ctx.take(self.neighbours_in, |m| {
            received += 1;
            let observation = NeighbourObservation {
                agent_id: m.header.agent,
                position: m.position_m,
                velocity: m.velocity_m_s,
                stamp_ns: m.header.stamp_ns,
            };
            if let Some(slot) = neighbours.iter_mut().find(|n| n.agent_id == observation.agent_id) {
                if slot.stamp_ns <= observation.stamp_ns {
                    *slot = observation;
                }
            } else if neighbours.len() < MAX_NEIGHBOURS {
                neighbours.push(observation);
            } else if let Some(oldest) = neighbours.iter_mut().min_by_key(|n| n.stamp_ns) {
                // Full (the id space is untrusted): the newest states win.
                if oldest.stamp_ns < observation.stamp_ns {
                    *oldest = observation;
                }
            }
        });
        self.counters.neighbour_states_received += received;
    }

    fn read_link(&mut self, now_ns: u64) {
        for _ in 0..MAX_RECEIVES_PER_STEP {
            let datagram = match self.link.try_recv() {
                Ok(Some(datagram)) => datagram,
                Ok(None) => break,
                Err(error) => {
                    self.counters.link_receive_errors += 1;
                    tracing::debug!(%error, "link receive failed");
                    break;
                }
            };
            self.counters.link_bytes_received += datagram.len() as u64;
            let reply = self.mavlink.feed(now_ns, &datagram);
            self.send(&reply);
        }
    }

    fn publish_vehicle_state(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let Some(state) = self.mavlink.vehicle_state() else { return Ok(()) };
        if self.last_published == Some(state) {
            return Ok(());
        }
        self.vehicle_state_seq += 1;
        let (agent, seq) = (self.agent, self.vehicle_state_seq);
        ctx.publish(self.vehicle_state_out, |m| {
            m.header.agent = agent;
            m.header.seq = seq;
            m.header.stamp_ns = state.stamp_ns;
            // Telemetry starts its own causal chain (VehicleState → planner → trajectory → here).
            m.header.origin_ns = state.stamp_ns;
            m.position_m = state.position_m;
            m.velocity_m_s = state.velocity_m_s;
            m.attitude_wxyz = state.attitude;
            m.body_rates_rad_s = state.body_rates_rad_s;
            m.armed = u32::from(state.armed);
            m.offboard = u32::from(state.offboard);
        })?;
        self.last_published = Some(state);
        self.counters.vehicle_states_published += 1;
        Ok(())
    }

    fn control(&mut self, ctx: &mut dyn Context, now_ns: u64) {
        let own = self.mavlink.vehicle_state();
        let desired = self.trajectory.as_ref().and_then(|t| t.evaluate(now_ns));
        let neighbour_max_age_ns = (self.controller.config().neighbour_max_age_s * 1e9) as u64;
        // Forget teammates long gone (the controller ignores them anyway).
        self.neighbours.retain(|n| now_ns.saturating_sub(n.stamp_ns) <= neighbour_max_age_ns.saturating_mul(4));
        let command = self.controller.step(now_ns, own.as_ref(), desired.as_ref(), &self.neighbours);
        if command.is_none() {
            self.counters.setpoints_withheld += 1;
        } else {
            self.counters.setpoints_sent += 1;
            if let Some(t) = &self.trajectory {
                if self.controller.mode() == SafetyMode::Tracking && t.origin_ns > 0 && t.origin_ns <= now_ns {
                    ctx.record_latency("origin_to_setpoint", now_ns - t.origin_ns);
                }
            }
        }
        self.mavlink.set_setpoint(command);
        let bytes = self.mavlink.poll_outgoing(now_ns);
        self.send(&bytes);
    }
}

fn safety_mode_code(mode: SafetyMode) -> u64 {
    match mode {
        SafetyMode::Tracking => 0,
        SafetyMode::HoldPosition => 1,
        SafetyMode::TelemetryLost => 2,
    }
}

fn offboard_phase_code(phase: OffboardPhase) -> u64 {
    match phase {
        OffboardPhase::Streaming => 0,
        OffboardPhase::RequestingOffboard => 1,
        OffboardPhase::Arming => 2,
        OffboardPhase::Active => 3,
    }
}

impl Stage for ControllerStage {
    fn kind(&self) -> StageKind {
        StageKind::Controller
    }

    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now_ns = ctx.now_ns();
        self.take_inputs(ctx);
        self.read_link(now_ns);
        self.publish_vehicle_state(ctx)?;
        if now_ns >= self.next_control_ns {
            self.control(ctx, now_ns);
            // On the grid in lockstep (now == the instant); after a late wake-up in flight, one
            // period from now rather than a burst of catch-up steps.
            self.next_control_ns = self.next_control_ns.saturating_add(self.period_ns);
            if self.next_control_ns <= now_ns {
                self.next_control_ns = now_ns.saturating_add(self.period_ns);
            }
        }
        Ok(())
    }

    /// Event-driven: a step with nothing to read and no control instant due changes nothing.
    fn needs_every_tick(&self) -> bool {
        false
    }

    /// Telemetry on the MAVLink link wakes it (the simulator reports its writes in lockstep).
    fn polls_links(&self) -> bool {
        true
    }

    fn next_wakeup_ns(&self) -> Option<u64> {
        Some(self.next_control_ns)
    }

    fn wake_descriptors(&self) -> Vec<i32> {
        self.link.raw_fd().into_iter().collect()
    }

    /// At most 16 counters fit a health message together with the host's, most important first:
    /// the degraded modes.
    fn counters(&self, out: &mut dyn FnMut(&'static str, u64)) {
        let d = self.diagnostics();
        let l = d.link;
        out("safety_mode", safety_mode_code(d.safety_mode));
        out("hold_entries", d.controller.degraded.hold_entries);
        out("hold_steps", d.controller.degraded.hold_steps);
        out("telemetry_lost_entries", d.controller.degraded.telemetry_lost_entries);
        out("telemetry_lost_steps", d.controller.degraded.telemetry_lost_steps);
        out("setpoints_withheld", d.stage.setpoints_withheld);
        out("clamped_set_points", d.controller.degraded.clamped_set_points);
        out("offboard_phase", offboard_phase_code(d.offboard_phase));
        out("orca_adjusted_steps", d.controller.orca_adjusted_steps);
        out("trajectories_rejected", d.stage.trajectories_rejected);
        out("mavlink_bad_frames", l.crc_errors + l.parse_errors + l.unknown_messages + l.signature_rejects + l.rejected_values);
        out("link_errors", d.stage.link_send_errors + d.stage.link_receive_errors + l.commands_timed_out);
        out("vehicle_states_sent", d.stage.vehicle_states_published);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use std::path::Path;

    #[test]
    fn toml_config_parses_strictly_with_defaults_for_missing_keys() {
        let text = "system_id_from_agent = false\n[control]\narea_min_m = [-50.0, -50.0, 0.0]\n[mavlink.origin]\nlatitude_deg = 47.0\nlongitude_deg = 8.0\nheight_m = 500.0\n[transport]\nkind = \"serial\"\n";
        let config: StageConfig = runtime::config::parse_config(Path::new("c.toml"), text).unwrap();
        assert_eq!(config.transport.kind, TransportKind::Serial);
        assert_eq!(config.transport.serial_baud_rate, 921_600);
        assert_eq!(config.control.area_min_m, [-50.0, -50.0, 0.0]);
        assert_eq!(config.control.area_max_m, crate::Config::default().area_max_m);
        assert_eq!(config.mavlink.origin.latitude_deg, 47.0);
        assert!(!config.system_id_from_agent);
        let error = runtime::config::parse_config::<StageConfig>(Path::new("c.toml"), "[transport]\nbogus = 1\n").unwrap_err();
        assert!(error.to_string().contains("line 2"), "{error}");
        assert_eq!(
            serde_json::from_str::<StageConfig>(&serde_json::to_string(&StageConfig::default()).unwrap()).unwrap(),
            StageConfig::default()
        );
    }

    #[test]
    fn system_ids_follow_the_agent_and_the_mode_follows_control() {
        let (link, _other) = crate::transport::memory_link_pair();
        let mut ports = PortDeclarations::new();
        let config = StageConfig {
            control: crate::Config { mode: crate::SetpointMode::PositionTarget, ..crate::Config::default() },
            ..StageConfig::default()
        };
        let stage = ControllerStage::new_with_link(config, 2, &mut ports, Box::new(link)).unwrap();
        assert_eq!(stage.mavlink.config().target_system, 3);
        assert_eq!(stage.mavlink.config().system_id, 3);
        assert_eq!(stage.mavlink.config().setpoint_mode, crate::SetpointMode::PositionTarget);
        assert_eq!(stage.controller.config().agent_id, 2);
        assert_eq!(ports.input_names(), vec!["demait/2/trajectory".to_string(), "demait/2/neighbor_state".to_string()]);
        assert!(stage.wake_descriptors().is_empty());
        let (link, _other) = crate::transport::memory_link_pair();
        assert!(matches!(
            ControllerStage::new_with_link(StageConfig::default(), 255, &mut PortDeclarations::new(), Box::new(link)),
            Err(StageBuildError::SystemId(255))
        ));
    }

    #[test]
    fn udp_transport_config_binds_and_exposes_its_descriptor() {
        let transport = TransportConfig { udp_local_address: "127.0.0.1:0".into(), ..TransportConfig::default() };
        let stage = ControllerStage::new(StageConfig { transport, ..StageConfig::default() }, 0, &mut PortDeclarations::new()).unwrap();
        assert_eq!(stage.wake_descriptors().len(), 1);
        let bad = TransportConfig {
            udp_local_address: "127.0.0.1:0".into(),
            udp_autopilot_address: "not an address".into(),
            ..TransportConfig::default()
        };
        assert!(matches!(
            ControllerStage::new(StageConfig { transport: bad, ..StageConfig::default() }, 0, &mut PortDeclarations::new()),
            Err(StageBuildError::Address { .. })
        ));
    }

    /// The whole config is checked before the transport is opened: an invalid control law on a
    /// serial port that does not exist is reported as the config error, not as a failed open
    /// (an open port would have been held, and a real one left busy, by a start that fails).
    #[test]
    fn the_config_is_validated_before_the_transport_is_opened() {
        let broken = crate::Config { rate_hz: 0.0, ..crate::Config::default() };
        let serial =
            TransportConfig { kind: TransportKind::Serial, serial_path: "/nonexistent/demait-px4".into(), ..TransportConfig::default() };
        let result = ControllerStage::new(
            StageConfig { control: broken, transport: serial.clone(), ..StageConfig::default() },
            0,
            &mut PortDeclarations::new(),
        );
        assert!(matches!(result, Err(StageBuildError::Config(_))), "{:?}", result.err());
        let bad_mavlink = StageConfig { transport: serial, system_id_from_agent: true, ..StageConfig::default() };
        let result = ControllerStage::new(bad_mavlink, 255, &mut PortDeclarations::new());
        assert!(matches!(result, Err(StageBuildError::SystemId(255))), "{:?}", result.err());
    }
}
