//! The radio gateway as a runtime stage: the adapter between `ipc_types` messages, a
//! [`runtime::link::DatagramLink`] and the [`Gateway`].
//!
//! Each activation, in this order:
//! 1. every datagram waiting on the link → [`Gateway::on_frame`] → what it carried is published:
//!    team `Measurement`s (`header.agent` = the teammate that measured, `header.seq` = its own
//!    measurement sequence number from the wire, so the estimator deduplicates them),
//!    `NeighborState`s and incoming `MleShare`s (`header.agent` = the teammate, `header.seq` =
//!    the frame counter, strictly increasing per sender);
//! 2. the robot's own `Measurement`s, newest `VehicleState` and newest outgoing `MleShare` are
//!    queued in the gateway;
//! 3. [`Gateway::poll_transmit`] at `now` → each frame is sent on the link.
//!
//! # Activation
//! The stage is event-driven. Its own measurements and MLE shares wake it; the vehicle state
//! (50 Hz) does not: the newest one is read when the stage runs, which is all a state frame
//! needs. Until the state streams (none read within [`STATE_EXPECTED_WITHIN_NS`]), the stage
//! runs at every tick in lockstep, as a stage waiting for a sampled input does. Its timer is
//! the gateway's next transmit opportunity ([`Gateway::earliest_transmit_ns`]: state interval,
//! token bucket), a *soft* one ([`Stage::soft_wakeup_ns`]): in lockstep the frame goes out at the first simulator tick
//! from then on (the simulator ticks at its 50 Hz telemetry rate at least), and the gateway
//! adds no ticks of its own. Received datagrams wake the stage through the link's descriptor
//! in flight, and in lockstep at the ticks where the simulator wrote to its link
//! ([`Stage::polls_links`]). The token bucket's state changes only when bits are spent
//! ([`crate::budget`]), so the frames are the ones a gateway polled at every tick would send.
//!
//! # One transport abstraction
//! The stage holds a `Box<dyn DatagramLink>` (the runtime's trait, so the in-process host can
//! pass [`runtime::link::memory_pair`] ends). [`open_link`] builds it from [`LinkConfig`]: the
//! simulator's radio channel and point-to-point UDP use [`runtime::link::UdpLink`]; Wi-Fi
//! multicast, multi-peer UDP and the XBee use this crate's [`crate::link::Link`] transports
//! behind [`LinkAdapter`].
//!
//! # Team key
//! `team_key_hex` defaults to [`DEVELOPMENT_TEAM_KEY_HEX`], a **published** key for simulation
//! and tests. A real deployment must set its own random key (32 bytes,
//! `openssl rand -hex 32`) in every robot's config: with the default key anyone can inject
//! frames into the team. The stage logs a warning when it runs with it.

use crate::link::{open_serial_native, Link, LinkError, UdpLink as GatewayUdpLink, XbeeLink};
use crate::wire::{MeasurementRecord, MleRecord, StateRecord};
use crate::{Config, Gateway, Received};
use ipc_types::{MeasurementTopic, MleInTopic, MleOutTopic, NeighborStateTopic, StageKind, TeamMeasurementTopic, VehicleStateTopic};
use runtime::link::DatagramLink;
use runtime::{Context, Input, Output, PortDeclarations, Stage, StageError};
use serde::{Deserialize, Serialize};
use std::net::{Ipv4Addr, SocketAddr};

/// The published development key (simulation and tests only; see the module docs).
pub const DEVELOPMENT_TEAM_KEY_HEX: &str = "64656d6169742d646576656c6f706d656e742d6b65792d6368616e67652d6d65";

/// Most datagrams handled per activation: bounds one activation's work when a hostile sender
/// floods the link (the rest wait for the next one). 256 ≈ 1 s of a saturated 900HP.
pub const MAX_DATAGRAMS_PER_STEP: usize = 256;

/// A vehicle state this recent means the autopilot is streaming: the next one is expected
/// (and waited for, when a state frame is due). 1 s: 10 GPS periods; beyond it the gateway
/// stops waking for a state that does not come.
pub const STATE_EXPECTED_WITHIN_NS: u64 = 1_000_000_000;

/// The transport.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum LinkConfig {
    /// The simulator's radio channel on 127.0.0.1: the gateway of agent `a` binds
    /// `base_port + 2a + 1` and sends to the channel at `base_port + 2a` (`demait-sim`'s port
    /// convention).
    Simulator {
        /// The simulator's `--radio-base-port` (default 14900).
        base_port: u16,
    },
    /// Unicast UDP: bind `local`, send every frame to each of `peers` (`"host:port"`).
    Udp {
        /// Local address to bind, e.g. `"0.0.0.0:14950"`.
        local: String,
        /// Destinations of every frame.
        peers: Vec<String>,
    },
    /// IPv4 multicast UDP (Wi-Fi): join `group:port` on `interface` and send to the group.
    Multicast {
        /// Group address, e.g. `"239.255.42.1"`.
        group: String,
        /// UDP port.
        port: u16,
        /// Interface address (`"0.0.0.0"`: the default route's).
        interface: String,
    },
    /// An XBee in API mode 2 on a serial port.
    Xbee {
        /// Serial device, e.g. `"/dev/ttyUSB0"`.
        device: String,
        /// Baud rate (bit/s).
        baud_rate: u32,
        /// A frame whose bytes stop for this long is dropped (s).
        inter_byte_timeout_s: f64,
    },
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self::Simulator { base_port: 14900 }
    }
}

/// The radio gateway stage's configuration: the gateway's, the transport and the team key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageConfig {
    /// The gateway (budget, MTU, replay window…); `agent_id` is overridden by `--agent`.
    pub gateway: Config,
    /// The transport. Default: the simulator's radio channel at base port 14900, the default
    /// of `demait-sim --radio-base-port`.
    pub link: LinkConfig,
    /// Shared team key, hex (≥ 16 bytes). Default: [`DEVELOPMENT_TEAM_KEY_HEX`], published:
    /// **a real deployment must change it** (32 random bytes).
    pub team_key_hex: String,
}

impl Default for StageConfig {
    fn default() -> Self {
        Self { gateway: Config::default(), link: LinkConfig::default(), team_key_hex: DEVELOPMENT_TEAM_KEY_HEX.to_string() }
    }
}

/// Why the stage could not be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// The team key is not valid hex or too short.
    #[error("team_key_hex: {0}")]
    TeamKey(&'static str),
    /// The agent does not fit the wire's one-byte sender id.
    #[error("agent {0} does not fit the wire format's sender id (0-255)")]
    Agent(u32),
    /// An address in the link config does not parse.
    #[error("link address {0:?} is not valid")]
    Address(String),
    /// The transport could not be opened.
    #[error("cannot open the link: {0}")]
    Link(String),
}

/// Parses the hex team key (even length, ≥ 16 bytes: HMAC keys shorter than the 128-bit tag
/// weaken it).
pub fn parse_team_key(hex: &str) -> Result<Vec<u8>, BuildError> {
    let hex = hex.trim();
    if !hex.len().is_multiple_of(2) {
        return Err(BuildError::TeamKey("odd number of hex digits"));
    }
    let digit = |c: u8| -> Result<u8, BuildError> {
        match c {
            b'0'..=b'9' => Ok(c - b'0'),
            b'a'..=b'f' => Ok(c - b'a' + 10),
            b'A'..=b'F' => Ok(c - b'A' + 10),
            _ => Err(BuildError::TeamKey("not a hex digit")),
        }
    };
    let key = hex
        .as_bytes()
        .chunks(2)
        .map(|pair| match pair {
            [high, low] => Ok(digit(*high)? << 4 | digit(*low)?),
            _ => Err(BuildError::TeamKey("odd number of hex digits")),
        })
        .collect::<Result<Vec<u8>, BuildError>>()?;
    if key.len() < 16 {
        return Err(BuildError::TeamKey("shorter than 16 bytes"));
    }
    Ok(key)
}

/// One of this crate's [`Link`]s seen as a runtime [`DatagramLink`]. The XBee decoder's
/// inter-byte timeout needs a time: the link reads the monotonic clock itself (a transport
/// detail: only differences matter, and the gateway never sees it).
pub struct LinkAdapter<L: Link> {
    inner: L,
    fd: Option<i32>,
}

impl<L: Link> LinkAdapter<L> {
    /// Wraps `inner`, waking on `fd` when given.
    pub fn new(inner: L, fd: Option<i32>) -> Self {
        Self { inner, fd }
    }
}

fn to_io(e: LinkError) -> std::io::Error {
    match e {
        LinkError::Io(e) => e,
        other => std::io::Error::other(other.to_string()),
    }
}

impl<L: Link> DatagramLink for LinkAdapter<L> {
    fn send(&mut self, datagram: &[u8]) -> std::io::Result<()> {
        self.inner.send(datagram).map_err(to_io)
    }
    fn try_recv(&mut self) -> std::io::Result<Option<Vec<u8>>> {
        self.inner.try_receive(runtime::monotonic_ns()).map_err(to_io)
    }
    fn raw_fd(&self) -> Option<i32> {
        self.fd
    }
    fn take_send_failures(&mut self) -> runtime::link::SendFailures {
        self.inner.take_send_failures()
    }
    fn counters(&self, out: &mut dyn FnMut(&'static str, u64)) {
        self.inner.counters(out)
    }
}

fn address(text: &str) -> Result<SocketAddr, BuildError> {
    text.parse().map_err(|_| BuildError::Address(text.to_string()))
}

/// Opens the transport of `config` for robot `agent`. An XBee is asked for its settings first
/// ([`XbeeLink::check_module`]): a module that does not answer, is not in API mode 2, or sends
/// payloads smaller than `mtu_bytes` is refused with an error saying what to change.
pub fn open_link(config: &LinkConfig, agent: u32, mtu_bytes: usize) -> Result<Box<dyn DatagramLink>, BuildError> {
    Ok(match config {
        LinkConfig::Simulator { base_port } => {
            let channel = u32::from(*base_port) + 2 * agent;
            let (Ok(channel), Ok(local)) = (u16::try_from(channel), u16::try_from(channel + 1)) else {
                return Err(BuildError::Link(format!("radio base port {base_port}: agent {agent}'s ports exceed 65535")));
            };
            let loopback = |port| SocketAddr::from((Ipv4Addr::LOCALHOST, port));
            let link = runtime::link::UdpLink::bind(loopback(local), Some(loopback(channel)))
                .map_err(|e| BuildError::Link(format!("bind 127.0.0.1:{local}: {e}")))?;
            Box::new(link)
        }
        LinkConfig::Udp { local, peers } => {
            let peers = peers.iter().map(|p| address(p)).collect::<Result<Vec<_>, _>>()?;
            let link = GatewayUdpLink::unicast(address(local)?, peers).map_err(|e| BuildError::Link(e.to_string()))?;
            let fd = link.raw_fd();
            Box::new(LinkAdapter::new(link, Some(fd)))
        }
        LinkConfig::Multicast { group, port, interface } => {
            let parse = |t: &str| t.parse::<Ipv4Addr>().map_err(|_| BuildError::Address(t.to_string()));
            let link = GatewayUdpLink::multicast(parse(group)?, *port, parse(interface)?).map_err(|e| BuildError::Link(e.to_string()))?;
            let fd = link.raw_fd();
            Box::new(LinkAdapter::new(link, Some(fd)))
        }
        LinkConfig::Xbee { device, baud_rate, inter_byte_timeout_s } => {
            use std::os::fd::AsRawFd;
            let port = open_serial_native(device, *baud_rate).map_err(|e| BuildError::Link(e.to_string()))?;
            let fd = port.as_raw_fd();
            let timeout_ns =
                if inter_byte_timeout_s.is_finite() && *inter_byte_timeout_s > 0.0 { (inter_byte_timeout_s * 1e9) as u64 } else { 0 };
            let mut link = XbeeLink::new(port, mtu_bytes, timeout_ns);
            link.check_module(crate::link::AT_RESPONSE_TIMEOUT).map_err(|e| BuildError::Link(format!("{device}: {e}")))?;
            Box::new(LinkAdapter::new(link, Some(fd)))
        }
    })
}

/// Adapter counters (the gateway's are in [`Gateway::counters`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AdapterCounters {
    /// Link receive errors.
    pub link_receive_errors: u64,
    /// Link send errors (the frame is lost, as on a radio).
    pub link_send_errors: u64,
    /// Frames the gateway produced that were not sent: a send error, or the transport
    /// reported them failed afterwards (an XBee transmit status).
    pub frames_failed: u64,
    /// Bytes in them.
    pub bytes_failed: u64,
    /// Own measurements with an unknown sensor code.
    pub unknown_sensor_kind: u64,
    /// Own values the gateway refused (non-finite, queue full).
    pub own_rejected: u64,
    /// Team messages whose publish failed.
    pub publish_failures: u64,
    /// Own measurements from service history older than the restart re-send window.
    pub history_skipped: u64,
}

/// The radio gateway stage of one robot.
pub struct RadioGatewayStage {
    agent: u32,
    gateway: Gateway,
    link: Box<dyn DatagramLink>,
    own_measurement: Input<MeasurementTopic>,
    own_state: Input<VehicleStateTopic>,
    mle_out: Input<MleOutTopic>,
    team_measurement: Output<TeamMeasurementTopic>,
    neighbor_state: Output<NeighborStateTopic>,
    mle_in: Output<MleInTopic>,
    /// The next transmit opportunity (a soft timer, see the module docs).
    next_transmit_ns: Option<u64>,
    /// Stamp of the newest vehicle state read: while it is recent, another is expected.
    last_state_stamp_ns: Option<u64>,
    /// As of the last step: the vehicle state streams (a recent one was read).
    state_expected: bool,
    /// Time of the first step (a restarted gateway's start).
    first_step_ns: Option<u64>,
    counters: AdapterCounters,
}

/// A restarted gateway re-sends only the own measurements published in the last second before
/// its first step: what was published while it was down (the restart goal is 200 ms), not the
/// 512 samples of history the measurement service replays to a new subscriber. Those its
/// teammates already have, or lost on the radio long ago and would reject as too old; a
/// 512-sample burst would also congest the radio.
pub const RESTART_RESEND_WINDOW_NS: u64 = 1_000_000_000;

impl core::fmt::Debug for RadioGatewayStage {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("RadioGatewayStage").field("agent", &self.agent).field("gateway", &self.gateway).finish()
    }
}

/// A team measurement as the `ipc_types::Measurement` the teammate's own estimator saw.
pub fn fill_team_measurement(message: &mut ipc_types::Measurement, agent: u8, m: &MeasurementRecord) {
    message.header.agent = u32::from(agent);
    message.header.seq = m.seq;
    message.header.stamp_ns = m.stamp_ns;
    message.header.origin_ns = m.stamp_ns;
    message.sensor_kind = ipc_types::SensorKind::from(m.sensor_kind).code();
    message.flags = u32::from(m.flags);
    message.position_m = m.position_m;
    message.value = m.value;
    message.raw_value = m.raw_value;
    message.sample_rate_hz = m.sample_rate_hz;
}

/// An own `ipc_types::Measurement` as a wire record (`None`: unknown sensor code).
pub fn measurement_record(m: &ipc_types::Measurement) -> Option<MeasurementRecord> {
    let kind = ipc_types::SensorKind::from_code(m.sensor_kind)?;
    Some(MeasurementRecord {
        seq: m.header.seq,
        stamp_ns: m.header.stamp_ns,
        sensor_kind: kind.into(),
        // the wire carries the low 8 flag bits (only bit 0 is defined)
        flags: (m.flags & 0xff) as u8,
        sample_rate_hz: m.sample_rate_hz,
        value: m.value,
        raw_value: m.raw_value,
        position_m: m.position_m,
    })
}

/// The ports of the stage, in the order [`RadioGatewayStage::new_with_link`] declares them.
struct Ports {
    own_measurement: Input<MeasurementTopic>,
    own_state: Input<VehicleStateTopic>,
    mle_out: Input<MleOutTopic>,
    team_measurement: Output<TeamMeasurementTopic>,
    neighbor_state: Output<NeighborStateTopic>,
    mle_in: Output<MleInTopic>,
}

impl Ports {
    fn declare(agent: u32, ports: &mut PortDeclarations) -> Self {
        Self {
            own_measurement: ports.input::<MeasurementTopic>(agent),
            own_state: ports.sampled_input::<VehicleStateTopic>(agent),
            mle_out: ports.input::<MleOutTopic>(agent),
            team_measurement: ports.output::<TeamMeasurementTopic>(agent),
            neighbor_state: ports.output::<NeighborStateTopic>(agent),
            mle_in: ports.output::<MleInTopic>(agent),
        }
    }
}

impl RadioGatewayStage {
    /// Declares into `ports` the ports the stage of robot `agent` has, as [`new`](Self::new)
    /// does, without building the stage or opening its radio link: for tools that check a
    /// launch's stage graph.
    pub fn declare_ports(agent: u32, ports: &mut PortDeclarations) {
        Ports::declare(agent, ports);
    }

    /// The stage of robot `agent` on the transport of `config.link`.
    pub fn new(config: StageConfig, agent: u32, ports: &mut PortDeclarations) -> Result<Self, BuildError> {
        let link = open_link(&config.link, agent, config.gateway.mtu_bytes)?;
        let key = parse_team_key(&config.team_key_hex)?;
        if config.team_key_hex.trim().eq_ignore_ascii_case(DEVELOPMENT_TEAM_KEY_HEX) {
            tracing::warn!("radio gateway runs with the published development team key: set team_key_hex for a real deployment");
        }
        Self::new_with_link(config.gateway, agent, &key, ports, link)
    }

    /// The stage of robot `agent` on a given link (the in-process host passes a
    /// [`runtime::link::memory_pair`] end), under `team_key`.
    pub fn new_with_link(
        mut config: Config,
        agent: u32,
        team_key: &[u8],
        ports: &mut PortDeclarations,
        link: Box<dyn DatagramLink>,
    ) -> Result<Self, BuildError> {
        config.agent_id = u8::try_from(agent).map_err(|_| BuildError::Agent(agent))?;
        let gateway = Gateway::new(config, team_key);
        let Ports { own_measurement, own_state, mle_out, team_measurement, neighbor_state, mle_in } = Ports::declare(agent, ports);
        Ok(Self {
            agent,
            gateway,
            link,
            own_measurement,
            own_state,
            mle_out,
            team_measurement,
            neighbor_state,
            mle_in,
            next_transmit_ns: None,
            last_state_stamp_ns: None,
            state_expected: false,
            first_step_ns: None,
            counters: AdapterCounters::default(),
        })
    }

    /// The gateway (counters, for tests and reports).
    pub fn gateway(&self) -> &Gateway {
        &self.gateway
    }

    /// Adapter counters.
    pub fn adapter_counters(&self) -> AdapterCounters {
        self.counters
    }

    fn publish_received(&mut self, ctx: &mut dyn Context, rx: &Received) -> Result<(), StageError> {
        let mut result = Ok(());
        let mut note = |r: Result<(), runtime::PublishError>, failures: &mut u64| {
            if let Err(e) = r {
                *failures += 1;
                if result.is_ok() {
                    result = Err(e);
                }
            }
        };
        for t in &rx.measurements {
            let r = ctx.publish(self.team_measurement, |m| fill_team_measurement(m, t.agent, &t.measurement));
            note(r, &mut self.counters.publish_failures);
        }
        for s in &rx.states {
            let r = ctx.publish(self.neighbor_state, |m| {
                m.header.agent = u32::from(s.agent);
                m.header.seq = rx.counter;
                m.header.stamp_ns = s.state.stamp_ns;
                m.header.origin_ns = s.state.stamp_ns;
                m.position_m = s.state.position_m;
                m.velocity_m_s = s.state.velocity_m_s;
            });
            note(r, &mut self.counters.publish_failures);
        }
        for share in &rx.mle_shares {
            let r = ctx.publish(self.mle_in, |m| {
                m.header.agent = u32::from(share.agent);
                m.header.seq = rx.counter;
                m.header.stamp_ns = share.mle.stamp_ns;
                m.header.origin_ns = share.mle.stamp_ns;
                m.particle = share.mle.source_terms;
            });
            note(r, &mut self.counters.publish_failures);
        }
        result.map_err(StageError::from)
    }
}

impl Stage for RadioGatewayStage {
    fn kind(&self) -> StageKind {
        StageKind::RadioGateway
    }

    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        let mut publish_result = Ok(());
        let mut received = 0;
        while received < MAX_DATAGRAMS_PER_STEP {
            let datagram = match self.link.try_recv() {
                Ok(Some(d)) => d,
                Ok(None) => break,
                Err(error) => {
                    self.counters.link_receive_errors += 1;
                    tracing::warn!(%error, "radio link receive failed");
                    break;
                }
            };
            received += 1;
            if let Ok(rx) = self.gateway.on_frame(&datagram, now) {
                // keep receiving after a failed publish: the frame's counter is spent
                if let Err(e) = self.publish_received(ctx, &rx) {
                    publish_result = Err(e);
                }
            }
        }
        let mut own = Vec::new();
        let first_step_ns = *self.first_step_ns.get_or_insert(now);
        let resend_from_ns = first_step_ns.saturating_sub(RESTART_RESEND_WINDOW_NS);
        let mut skipped = 0;
        ctx.take(self.own_measurement, |m| {
            if m.header.sent_ns < resend_from_ns {
                skipped += 1;
            } else {
                own.push(measurement_record(m));
            }
        });
        self.counters.history_skipped += skipped;
        for record in own {
            let Some(record) = record else {
                self.counters.unknown_sensor_kind += 1;
                continue;
            };
            if self.gateway.push_own_measurement(record).is_err() {
                self.counters.own_rejected += 1;
            }
        }
        if let Some(s) = ctx.take_latest(self.own_state) {
            self.last_state_stamp_ns = Some(s.header.stamp_ns);
            let state = StateRecord { stamp_ns: s.header.stamp_ns, position_m: s.position_m, velocity_m_s: s.velocity_m_s };
            if self.gateway.push_own_state(state).is_err() {
                self.counters.own_rejected += 1;
            }
        }
        if let Some(m) = ctx.take_latest(self.mle_out) {
            if self.gateway.push_own_mle(MleRecord { stamp_ns: m.header.stamp_ns, source_terms: m.particle }).is_err() {
                self.counters.own_rejected += 1;
            }
        }
        for frame in self.gateway.poll_transmit(now) {
            if let Err(error) = self.link.send(&frame) {
                self.counters.link_send_errors += 1;
                self.counters.frames_failed += 1;
                self.counters.bytes_failed += frame.len() as u64;
                tracing::debug!(%error, "radio link send failed");
            }
        }
        let failed = self.link.take_send_failures();
        self.counters.frames_failed += failed.datagrams;
        self.counters.bytes_failed += failed.bytes;
        self.state_expected = self.last_state_stamp_ns.is_some_and(|t| now.saturating_sub(t) <= STATE_EXPECTED_WITHIN_NS);
        let transmit = self.gateway.earliest_transmit_ns(now, self.state_expected);
        // the datagram cap reached: more may wait on the link, run again at the next tick
        self.next_transmit_ns = if received == MAX_DATAGRAMS_PER_STEP { Some(now) } else { transmit };
        publish_result
    }

    fn needs_every_tick(&self) -> bool {
        // until the vehicle state streams, each tick may bring the first one (sampled input)
        !self.state_expected
    }

    fn polls_links(&self) -> bool {
        true
    }

    fn soft_wakeup_ns(&self) -> Option<u64> {
        self.next_transmit_ns
    }

    fn wake_descriptors(&self) -> Vec<i32> {
        self.link.raw_fd().into_iter().collect()
    }

    fn counters(&self, out: &mut dyn FnMut(&'static str, u64)) {
        let c = self.gateway.counters();
        // sent = produced and neither refused by the link nor reported failed by it
        out("frames_sent", c.frames_sent.saturating_sub(self.counters.frames_failed));
        out("bytes_sent", c.bytes_sent.saturating_sub(self.counters.bytes_failed));
        out("frames_failed", self.counters.frames_failed);
        out("frames_accepted", c.frames_accepted);
        out("frames_rejected", c.frames_rejected());
        out("rejected_bad_tag", c.rejected_bad_tag);
        out("rejected_replayed", c.rejected_replayed);
        out("rejected_stale", c.rejected_stale);
        out("rejected_clock_skew", c.rejected_clock_skew);
        out("measurements_sent", c.measurements_sent);
        out("measurements_received", c.measurements_received);
        out("states_received", c.states_received);
        out("mle_received", c.mle_received);
        out("measurements_dropped", c.measurements_dropped_full + c.measurements_dropped_stale);
        out("link_errors", self.counters.link_receive_errors + self.counters.link_send_errors);
        out("own_rejected", self.counters.own_rejected + self.counters.unknown_sensor_kind);
        out("history_skipped", self.counters.history_skipped);
        out("unpublished_team_records", self.counters.publish_failures);
        self.link.counters(out);
    }

    fn teammate_clocks(&self, out: &mut dyn FnMut(ipc_types::TeammateClock)) {
        for c in self.gateway.teammate_clocks() {
            out(ipc_types::TeammateClock {
                agent: u32::from(c.agent),
                beyond_tolerance: u32::from(c.beyond_tolerance),
                offset_ns: c.offset_ns,
                frames_measured: c.frames_measured,
                frames_dropped_clock_skew: c.frames_dropped_clock_skew,
            });
        }
    }
}
