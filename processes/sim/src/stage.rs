//! The simulator as a runtime [`Stage`]: the lockstep master's own stage, moving bytes and
//! samples between the [`World`] and the rest of the system.
//!
//! # Links
//! Each agent has one MAVLink link (its controller ↔ its emulated autopilot) and one radio link
//! (its radio gateway ↔ the shared radio channel), both [`DatagramLink`]s: UDP sockets in the
//! simulator process (see the port convention in the crate docs of `main.rs` / [`udp_port`]),
//! in-memory pairs ([`runtime::link::memory_pair`]) in-process.
//!
//! # One activation at `now = ctx.now_ns()`, in this fixed order
//! 1. every datagram waiting on each agent's MAVLink link (agent order) → `World::feed_mavlink`;
//! 2. every datagram waiting on each radio link (agent order) → `World::radio_send` (a broadcast
//!    from that agent's gateway);
//! 3. `World::step_to(now)`;
//! 4. each agent's autopilot output stamped ≤ now → that agent's MAVLink link, one datagram per
//!    MAVLink frame (as PX4 SITL sends);
//! 5. radio copies arriving ≤ now → the receiving agent's radio link, one datagram per frame;
//! 6. the sensor samples taken → one `RawSensorSample` each on `raw_sensor` of that agent
//!    (`header.agent` = the agent, `seq` = 1, 2, … per agent, `stamp_ns` = `origin_ns` = the
//!    sample time);
//! 7. `GroundTruth` (agent 0) when due: at t = 0 and every [`GROUND_TRUTH_PERIOD_NS`], and once
//!    more at the end of the run.
//!
//! Datagrams a peer sent while handling tick `t` are read at the next activation after `t`, in
//! either host, so one seed gives one mission.
//!
//! # Reading units (rate plume)
//! `raw_value` is, with the default identity calibration, the eq 10-lagged encounter *count* per
//! sample window (MOX 0.5 s, MPS 2 s) plus a small white noise: sensor ingest's
//! `Calibration { gain 1, offset 0, exponent 1 }` maps it unchanged and its eq 10 inverse
//! recovers the count, which is what the estimator's eq 12 `Poisson(⌈z⌉; ẑ / f_s)` expects (see
//! [`crate::sensors`] and [`crate::plume`]).

use ipc_types::{GroundTruthTopic, RawSensorSample, RawSensorTopic, StageKind, MAX_AGENTS};
use runtime::link::DatagramLink;
use runtime::{Context, Output, PortDeclarations, Stage, StageError};

use crate::sensors::RawSample;
use crate::world::{Scenario, ScenarioError, World};

/// Ground truth period (ns): 1 Hz, enough for the mission report's tracks and the error
/// timeline (10 s resolution); it is never read by a stage.
pub const GROUND_TRUTH_PERIOD_NS: u64 = 1_000_000_000;

/// The UDP port of one end of a per-agent link: the simulator binds `base + 2·agent`, the
/// agent's controller (MAVLink) or radio gateway (radio) binds `base + 2·agent + 1`.
/// `None` if the port would exceed 65535.
pub fn udp_port(base: u16, agent: usize, peer_side: bool) -> Option<u16> {
    let port = u32::from(base) + 2 * u32::try_from(agent).ok()? + u32::from(peer_side);
    u16::try_from(port).ok()
}

/// Why a participant list did not parse.
#[derive(Debug, thiserror::Error)]
pub enum ParticipantsError {
    /// An entry is not `AGENT:STAGE`.
    #[error("participant {0:?}: expected AGENT:STAGE, e.g. 0:estimator or *:controller")]
    Syntax(String),
    /// The agent is not a number below the agent count (or `*`).
    #[error("participant {entry:?}: agent must be `*` or 0..{agents}")]
    Agent {
        /// The entry.
        entry: String,
        /// Agents in the mission.
        agents: usize,
    },
    /// The stage name is unknown.
    #[error("participant {0:?}: unknown stage (sensor_ingest, estimator, waypoint_optimizer, trajectory_planner, controller, radio_gateway, test)")]
    Stage(String),
}

/// Every robot stage of every agent: what a full mission's master waits for.
pub fn all_participants(agents: usize) -> Vec<(u32, StageKind)> {
    (0..agents as u32).flat_map(|a| StageKind::ROBOT_STAGES.map(|k| (a, k))).collect()
}

/// Parse a participant list `"0:sensor_ingest,0:estimator,*:controller"` (`*` = every agent of
/// `agents`; an empty or blank list = no participants). Duplicates are removed; order is
/// agent, then stage code.
pub fn parse_participants(text: &str, agents: usize) -> Result<Vec<(u32, StageKind)>, ParticipantsError> {
    let kinds = StageKind::ROBOT_STAGES.into_iter().chain([StageKind::Test]);
    let kinds: Vec<StageKind> = kinds.collect();
    let mut out = std::collections::BTreeSet::new();
    for entry in text.split(',').map(str::trim).filter(|e| !e.is_empty()) {
        let (agent, stage) = entry.split_once(':').ok_or_else(|| ParticipantsError::Syntax(entry.to_string()))?;
        let kind = kinds.iter().copied().find(|k| k.name() == stage.trim()).ok_or_else(|| ParticipantsError::Stage(entry.to_string()))?;
        let agent = agent.trim();
        let chosen: Vec<u32> = if agent == "*" {
            (0..agents as u32).collect()
        } else {
            match agent.parse::<u32>() {
                Ok(a) if (a as usize) < agents => vec![a],
                _ => return Err(ParticipantsError::Agent { entry: entry.to_string(), agents }),
            }
        };
        for a in chosen {
            out.insert((a, kind.code()));
        }
    }
    Ok(out.into_iter().filter_map(|(a, code)| StageKind::from_code(code).map(|k| (a, k))).collect())
}

/// Why the simulator stage could not be built.
#[derive(Debug, thiserror::Error)]
pub enum SimStageError {
    /// The scenario is invalid.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// The number of links does not match the number of agents.
    #[error("{what}: {got} links for {expected} agents")]
    LinkCount {
        /// Which links.
        what: &'static str,
        /// Agents in the scenario.
        expected: usize,
        /// Links given.
        got: usize,
    },
}

/// Counters of the simulator stage (also in its Health message).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SimCounters {
    /// Raw sensor samples published.
    pub raw_samples_published: u64,
    /// Ground truth messages published.
    pub ground_truth_published: u64,
    /// Datagrams received from the controllers.
    pub mavlink_datagrams_in: u64,
    /// Datagrams sent to the controllers.
    pub mavlink_datagrams_out: u64,
    /// Frames received from the radio gateways.
    pub radio_frames_in: u64,
    /// Frame copies delivered to the radio gateways.
    pub radio_frames_out: u64,
    /// Link receive or send errors (the datagram is lost; the run goes on).
    pub link_errors: u64,
    /// Publishes that failed.
    pub publish_failures: u64,
}

/// The simulator stage (kind [`StageKind::Simulator`], agent 0).
pub struct SimStage {
    world: World,
    mavlink: Vec<Box<dyn DatagramLink>>,
    radio: Vec<Box<dyn DatagramLink>>,
    raw_out: Vec<Output<RawSensorTopic>>,
    truth_out: Output<GroundTruthTopic>,
    raw_seq: Vec<u64>,
    truth_seq: u64,
    next_truth_ns: u64,
    last_truth_ns: Option<u64>,
    duration_ns: u64,
    last_now_ns: Option<u64>,
    counters: SimCounters,
    /// Participants whose link the last step wrote to (see `Stage::link_writes`).
    links_written: Vec<(u32, StageKind)>,
}

impl core::fmt::Debug for SimStage {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SimStage")
            .field("world", &self.world)
            .field("duration_ns", &self.duration_ns)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

/// Split a byte stream of MAVLink frames into one slice per frame (v2: 0xFD, 12 + len bytes, 13
/// more if signed; v1: 0xFE, 8 + len). Anything that does not parse goes out as one final chunk,
/// so no byte is ever dropped.
pub fn mavlink_frames(bytes: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    let mut rest = bytes;
    while !rest.is_empty() {
        let length = match (rest.first(), rest.get(1), rest.get(2)) {
            (Some(0xFD), Some(&len), Some(&flags)) => 12 + len as usize + if flags & 1 != 0 { 13 } else { 0 },
            (Some(0xFE), Some(&len), _) => 8 + len as usize,
            _ => rest.len(),
        };
        let length = length.min(rest.len());
        let (frame, tail) = rest.split_at(length);
        out.push(frame);
        rest = tail;
    }
    out
}

/// Write one world sample into a `RawSensorSample` message.
pub fn fill_raw_sample(message: &mut RawSensorSample, sample: &RawSample, seq: u64) {
    message.header.agent = u32::try_from(sample.agent).unwrap_or(u32::MAX);
    message.header.seq = seq;
    message.header.stamp_ns = sample.stamp_ns;
    message.header.origin_ns = sample.stamp_ns;
    message.sensor_kind = sample.sensor_kind_code;
    message.sensor_id = u32::from(sample.sensor_id);
    message.sensor_clock_ns = sample.sensor_clock_ns;
    message.raw_value = sample.raw_value;
    message.status = sample.status;
    message.reserved = 0;
}

/// Write the world's ground truth into a `GroundTruth` message.
pub fn fill_ground_truth(message: &mut ipc_types::GroundTruth, truth: &crate::world::GroundTruth, seq: u64) {
    message.header.agent = 0;
    message.header.seq = seq;
    message.header.stamp_ns = truth.time_ns;
    message.header.origin_ns = truth.time_ns;
    message.agent_count = truth.agents.len().min(MAX_AGENTS) as u32;
    message.reserved = 0;
    message.source = truth.alpha;
    message.positions_m = [[0.0; 3]; MAX_AGENTS];
    message.velocities_m_s = [[0.0; 3]; MAX_AGENTS];
    for (i, agent) in truth.agents.iter().take(MAX_AGENTS).enumerate() {
        message.positions_m[i] = agent.position_m;
        message.velocities_m_s[i] = agent.velocity_m_s;
    }
}

/// The ports of the simulator, in the order [`SimStage::new`] declares them.
struct Ports {
    raw_out: Vec<Output<RawSensorTopic>>,
    truth_out: Output<GroundTruthTopic>,
}

impl Ports {
    fn declare(agents: usize, ports: &mut PortDeclarations) -> Self {
        // agents ≤ MAX_AGENTS (validated), so the casts are exact.
        let raw_out = (0..agents).map(|a| ports.output::<RawSensorTopic>(a as u32)).collect();
        let truth_out = ports.output::<GroundTruthTopic>(0);
        Self { raw_out, truth_out }
    }
}

impl SimStage {
    /// Declares into `ports` the ports the simulator of a team of `agents` robots has, as
    /// [`new`](Self::new) does, without building the world or its links: for tools that check a
    /// launch's stage graph.
    pub fn declare_ports(agents: usize, ports: &mut PortDeclarations) {
        Ports::declare(agents, ports);
    }

    /// The world of `scenario` with randomness from `seed`, one MAVLink and one radio link per
    /// agent (in agent order). Declares `raw_sensor` of every agent and the team's ground truth.
    /// The run lasts `scenario.duration_s`.
    pub fn new(
        scenario: Scenario,
        seed: u64,
        ports: &mut PortDeclarations,
        mavlink_links: Vec<Box<dyn DatagramLink>>,
        radio_links: Vec<Box<dyn DatagramLink>>,
    ) -> Result<Self, SimStageError> {
        let duration_ns = (scenario.duration_s * 1e9).round() as u64;
        let world = World::new(scenario, seed)?;
        let n = world.agent_count();
        if mavlink_links.len() != n {
            return Err(SimStageError::LinkCount { what: "mavlink", expected: n, got: mavlink_links.len() });
        }
        if radio_links.len() != n {
            return Err(SimStageError::LinkCount { what: "radio", expected: n, got: radio_links.len() });
        }
        let Ports { raw_out, truth_out } = Ports::declare(n, ports);
        Ok(Self {
            world,
            mavlink: mavlink_links,
            radio: radio_links,
            raw_out,
            truth_out,
            raw_seq: vec![0; n],
            truth_seq: 0,
            next_truth_ns: 0,
            last_truth_ns: None,
            duration_ns,
            last_now_ns: None,
            counters: SimCounters::default(),
            links_written: Vec::new(),
        })
    }

    /// The world (tests, reports).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The world, mutable (e.g. a test switching the radio to blackout mid-run).
    pub fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }

    /// The run's length (ns).
    pub fn duration_ns(&self) -> u64 {
        self.duration_ns
    }

    /// The counters.
    pub fn sim_counters(&self) -> SimCounters {
        self.counters
    }

    fn read_links(&mut self, now: u64) {
        for agent in 0..self.mavlink.len() {
            loop {
                match self.mavlink[agent].try_recv() {
                    Ok(Some(datagram)) => {
                        self.counters.mavlink_datagrams_in += 1;
                        self.world.feed_mavlink(agent, &datagram, now);
                    }
                    Ok(None) => break,
                    Err(error) => {
                        self.counters.link_errors += 1;
                        tracing::debug!(agent, %error, "mavlink receive failed");
                        break;
                    }
                }
            }
        }
        for agent in 0..self.radio.len() {
            loop {
                match self.radio[agent].try_recv() {
                    Ok(Some(datagram)) => {
                        self.counters.radio_frames_in += 1;
                        self.world.radio_send(agent, &datagram, now);
                    }
                    Ok(None) => break,
                    Err(error) => {
                        self.counters.link_errors += 1;
                        tracing::debug!(agent, %error, "radio receive failed");
                        break;
                    }
                }
            }
        }
    }

    fn write_links(&mut self, now: u64) {
        self.links_written.clear();
        for agent in 0..self.mavlink.len() {
            let bytes = self.world.poll_mavlink(agent, now);
            if !bytes.is_empty() {
                // agent < MAX_AGENTS (validated), so the cast is exact
                self.links_written.push((agent as u32, StageKind::Controller));
            }
            for frame in mavlink_frames(&bytes) {
                match self.mavlink[agent].send(frame) {
                    Ok(()) => self.counters.mavlink_datagrams_out += 1,
                    Err(error) => {
                        self.counters.link_errors += 1;
                        tracing::trace!(agent, %error, "mavlink send failed");
                    }
                }
            }
        }
        for frame in self.world.radio_deliver(now) {
            let Some(link) = self.radio.get_mut(frame.to) else { continue };
            let written = (frame.to as u32, StageKind::RadioGateway);
            if !self.links_written.contains(&written) {
                self.links_written.push(written);
            }
            match link.send(&frame.bytes) {
                Ok(()) => self.counters.radio_frames_out += 1,
                Err(error) => {
                    self.counters.link_errors += 1;
                    tracing::trace!(to = frame.to, %error, "radio send failed");
                }
            }
        }
    }

    fn publish_samples(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let mut first_error = None;
        for agent in 0..self.raw_out.len() {
            for sample in self.world.take_sensor_samples(agent) {
                self.raw_seq[agent] += 1;
                let seq = self.raw_seq[agent];
                match ctx.publish(self.raw_out[agent], |m| fill_raw_sample(m, &sample, seq)) {
                    Ok(()) => self.counters.raw_samples_published += 1,
                    Err(error) => {
                        self.counters.publish_failures += 1;
                        first_error.get_or_insert(error);
                    }
                }
            }
        }
        first_error.map_or(Ok(()), |e| Err(e.into()))
    }

    fn publish_truth(&mut self, ctx: &mut dyn Context, now: u64) -> Result<(), StageError> {
        let due = now >= self.next_truth_ns || (now >= self.duration_ns && self.last_truth_ns != Some(now));
        if !due {
            return Ok(());
        }
        while self.next_truth_ns <= now {
            self.next_truth_ns = self.next_truth_ns.saturating_add(GROUND_TRUTH_PERIOD_NS);
        }
        self.last_truth_ns = Some(now);
        self.truth_seq += 1;
        let truth = self.world.ground_truth();
        let seq = self.truth_seq;
        match ctx.publish(self.truth_out, |m| fill_ground_truth(m, &truth, seq)) {
            Ok(()) => {
                self.counters.ground_truth_published += 1;
                Ok(())
            }
            Err(error) => {
                self.counters.publish_failures += 1;
                Err(error.into())
            }
        }
    }
}

impl Stage for SimStage {
    fn kind(&self) -> StageKind {
        StageKind::Simulator
    }

    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        self.last_now_ns = Some(self.last_now_ns.map_or(now, |t| t.max(now)));
        self.read_links(now);
        self.world.step_to(now);
        self.write_links(now);
        // Publish both even if one fails (the host counts and logs the error).
        let samples = self.publish_samples(ctx);
        let truth = self.publish_truth(ctx, now);
        samples.and(truth)
    }

    fn next_wakeup_ns(&self) -> Option<u64> {
        if self.finished() {
            return None;
        }
        let sensor = self.world.next_step_at_or_after(self.world.next_sensor_sample_ns());
        let radio = self.world.next_radio_delivery_ns().unwrap_or(u64::MAX);
        let next = self.world.next_telemetry_ns().min(sensor).min(radio).min(self.next_truth_ns).min(self.duration_ns);
        Some(next)
    }

    fn wake_descriptors(&self) -> Vec<i32> {
        self.mavlink.iter().chain(self.radio.iter()).filter_map(|l| l.raw_fd()).collect()
    }

    fn link_peers(&self, out: &mut dyn FnMut(u32, StageKind)) {
        for agent in 0..self.mavlink.len() {
            // agent < MAX_AGENTS (validated), so the cast is exact
            out(agent as u32, StageKind::Controller);
            out(agent as u32, StageKind::RadioGateway);
        }
    }

    fn link_writes(&self, out: &mut dyn FnMut(u32, StageKind)) {
        for &(agent, kind) in &self.links_written {
            out(agent, kind);
        }
    }

    fn counters(&self, out: &mut dyn FnMut(&'static str, u64)) {
        let c = self.counters;
        out("raw_samples_published", c.raw_samples_published);
        out("ground_truth_published", c.ground_truth_published);
        out("mavlink_datagrams_in", c.mavlink_datagrams_in);
        out("mavlink_datagrams_out", c.mavlink_datagrams_out);
        out("radio_frames_in", c.radio_frames_in);
        out("radio_frames_out", c.radio_frames_out);
        out("link_errors", c.link_errors);
        out("unpublished_messages", c.publish_failures);
        let r = self.world.radio_counters();
        out("radio_copies_lost", r.copies_lost_range + r.copies_lost_blackout);
        out("radio_frames_dropped", r.frames_dropped_congestion + r.frames_dropped_oversized + r.frames_rejected_sender);
        let (mut failsafes, mut rejected) = (0, 0);
        for agent in 0..self.world.agent_count() {
            if let Some(ap) = self.world.autopilot(agent) {
                failsafes += ap.counters().offboard_loss_failsafes;
                rejected += ap.counters().parse_errors + ap.counters().messages_rejected;
            }
        }
        out("offboard_failsafes", failsafes);
        out("autopilot_rejected", rejected);
    }

    fn finished(&self) -> bool {
        self.last_now_ns.is_some_and(|t| t >= self.duration_ns)
    }
}

#[cfg(test)]
mod tests;
