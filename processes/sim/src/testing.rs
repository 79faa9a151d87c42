//! A scripted stand-in for the controllers, for tests and examples of the simulator stage.
//!
//! [`ScriptedCompanion`] (kind [`StageKind::Test`]) holds the companion end of every agent's
//! MAVLink link. It streams a position set-point to a fixed target per agent every
//! [`ScriptedCompanion::SETPOINT_PERIOD_NS`] from its first activation, and once the stream has
//! run for [`ScriptedCompanion::ARM_AT_NS`] sends OFFBOARD and ARM (the autopilot accepts OFFBOARD
//! only after 1 s of set-points). It decodes the telemetry it receives, and can record the
//! simulator's `raw_sensor` and ground truth outputs it sees.

use std::sync::{Arc, Mutex, PoisonError};

use ipc_types::{GroundTruth, GroundTruthTopic, RawSensorSample, RawSensorTopic, StageKind};
use mavlink::dialects::common::MavMessage;
use runtime::link::DatagramLink;
use runtime::{Context, Input, PortDeclarations, Stage, StageError};

use crate::autopilot::companion::{arm, decode_all, encode, position_target_enu, set_mode};
use crate::autopilot::PX4_MAIN_MODE_OFFBOARD;

/// What the companion saw.
#[derive(Debug, Default, Clone)]
pub struct Recording {
    /// Telemetry messages decoded, per agent.
    pub telemetry_messages: Vec<u64>,
    /// ATTITUDE messages decoded, per agent.
    pub attitude_messages: Vec<u64>,
    /// Every raw sample received (all agents, in delivery order).
    pub raw_samples: Vec<RawSensorSample>,
    /// Every ground truth received.
    pub ground_truth: Vec<GroundTruth>,
    /// Activation times (ns).
    pub activations: Vec<u64>,
}

/// The scripted companion stage.
pub struct ScriptedCompanion {
    links: Vec<Box<dyn DatagramLink>>,
    targets_m: Vec<[f64; 3]>,
    raw_in: Vec<Input<RawSensorTopic>>,
    truth_in: Option<Input<GroundTruthTopic>>,
    next_setpoint_ns: u64,
    first_activation_ns: Option<u64>,
    armed_sent: bool,
    sequence: u8,
    recording: Arc<Mutex<Recording>>,
}

impl core::fmt::Debug for ScriptedCompanion {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("ScriptedCompanion").field("targets_m", &self.targets_m).finish_non_exhaustive()
    }
}

impl ScriptedCompanion {
    /// Set-point period (ns): 50 Hz, the controller's rate (on the telemetry grid).
    pub const SETPOINT_PERIOD_NS: u64 = 20_000_000;
    /// Stream time before OFFBOARD + ARM are sent (ns).
    pub const ARM_AT_NS: u64 = 1_500_000_000;

    /// A companion for `links.len()` agents (agent i ↔ `links[i]`, flying to `targets_m[i]`;
    /// missing targets hover 2.5 m above the origin). With `record`, it also declares the
    /// `raw_sensor` input of every agent and the ground truth input, and records them.
    pub fn new(links: Vec<Box<dyn DatagramLink>>, targets_m: Vec<[f64; 3]>, ports: &mut PortDeclarations, record: bool) -> Self {
        let n = links.len();
        let raw_in = if record { (0..n).map(|a| ports.input::<RawSensorTopic>(a as u32)).collect() } else { Vec::new() };
        let truth_in = record.then(|| ports.input::<GroundTruthTopic>(0));
        let recording = Recording { telemetry_messages: vec![0; n], attitude_messages: vec![0; n], ..Recording::default() };
        Self {
            links,
            targets_m,
            raw_in,
            truth_in,
            next_setpoint_ns: 0,
            first_activation_ns: None,
            armed_sent: false,
            sequence: 0,
            recording: Arc::new(Mutex::new(recording)),
        }
    }

    /// A handle on what the companion records (shared with the stage, also across threads).
    pub fn recording(&self) -> Arc<Mutex<Recording>> {
        self.recording.clone()
    }

    fn send(&mut self, agent: usize, message: &MavMessage) {
        self.sequence = self.sequence.wrapping_add(1);
        let bytes = encode(message, self.sequence);
        if let Some(link) = self.links.get_mut(agent) {
            if let Err(error) = link.send(&bytes) {
                tracing::debug!(agent, %error, "companion send failed");
            }
        }
    }
}

impl Stage for ScriptedCompanion {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }

    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        let start = *self.first_activation_ns.get_or_insert(now);
        let mut recording = self.recording.lock().unwrap_or_else(PoisonError::into_inner);
        recording.activations.push(now);
        for (agent, link) in self.links.iter_mut().enumerate() {
            while let Ok(Some(datagram)) = link.try_recv() {
                for message in decode_all(&datagram) {
                    if let Some(count) = recording.telemetry_messages.get_mut(agent) {
                        *count += 1;
                    }
                    if matches!(message, MavMessage::ATTITUDE(_)) {
                        if let Some(count) = recording.attitude_messages.get_mut(agent) {
                            *count += 1;
                        }
                    }
                }
            }
        }
        for input in &self.raw_in {
            ctx.take(*input, |m| recording.raw_samples.push(*m));
        }
        if let Some(input) = self.truth_in {
            ctx.take(input, |m| recording.ground_truth.push(*m));
        }
        drop(recording);
        if now >= self.next_setpoint_ns {
            for agent in 0..self.links.len() {
                let target = self.targets_m.get(agent).copied().unwrap_or([0.0, 0.0, 2.5]);
                let system = (agent + 1) as u8;
                self.send(agent, &position_target_enu(system, target, 0.0));
                if !self.armed_sent && now >= start + Self::ARM_AT_NS {
                    self.send(agent, &set_mode(system, PX4_MAIN_MODE_OFFBOARD, 0));
                    self.send(agent, &arm(system, true));
                }
            }
            if now >= start + Self::ARM_AT_NS {
                self.armed_sent = true;
            }
            while self.next_setpoint_ns <= now {
                self.next_setpoint_ns += Self::SETPOINT_PERIOD_NS;
            }
        }
        Ok(())
    }

    fn next_wakeup_ns(&self) -> Option<u64> {
        Some(self.next_setpoint_ns)
    }
}
