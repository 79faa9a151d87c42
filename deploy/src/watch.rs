//! What a multi-process mission watches beside the estimates: the clock, every measurement
//! delivered to an estimator (for [`crate::accounting`]), the belief keeper, and the chaos monkey.

use crate::accounting::Deliveries;
use crate::chaos::ChaosMonkey;
use crate::keeper::BeliefKeeper;
use crate::mission::{MissionArgs, Outcome};
use ipc_types::{ClockTickTopic, MeasurementTopic, TeamMeasurementTopic};
use runtime::ipc::{HostError, TopicSubscriber};

/// The mission's passive listeners and its two active helpers (keeper, chaos).
pub struct PipelineWatch {
    ticks: TopicSubscriber<ClockTickTopic>,
    own: Vec<TopicSubscriber<MeasurementTopic>>,
    team: Vec<TopicSubscriber<TeamMeasurementTopic>>,
    keeper: BeliefKeeper,
    chaos: Option<ChaosMonkey>,
    swaps: crate::swap::Swapper,
    /// Simulated time of the newest tick (ns).
    now_ns: u64,
    /// The newest tick that activated the stages (not the start barrier, not the shutdown).
    last_active_tick_ns: Option<u64>,
    deliveries: Deliveries,
}

impl std::fmt::Debug for PipelineWatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PipelineWatch").field("now_ns", &self.now_ns).field("keeper", &self.keeper).finish()
    }
}

impl PipelineWatch {
    /// Opens the listeners of `agents` robots on `node`.
    pub fn new(
        node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        agents: u32,
        args: &MissionArgs,
    ) -> Result<Self, HostError> {
        Ok(Self {
            ticks: TopicSubscriber::new(node, 0)?,
            own: (0..agents).map(|a| TopicSubscriber::new(node, a)).collect::<Result<_, _>>()?,
            team: (0..agents).map(|a| TopicSubscriber::new(node, a)).collect::<Result<_, _>>()?,
            keeper: BeliefKeeper::new(node, agents)?,
            chaos: args.chaos_kill_every.map(|s| ChaosMonkey::new(s, agents, args.seed)),
            // parsed (and refused with a message) by `mission::run` already
            swaps: crate::swap::Swapper::new(args.swap_at.iter().filter_map(|s| crate::swap::parse_swap(s).ok()).collect()),
            now_ns: 0,
            last_active_tick_ns: None,
            deliveries: Deliveries::default(),
        })
    }

    /// Feeds a health message (process identities for the chaos monkey).
    pub fn health(&mut self, h: &ipc_types::Health) {
        if let Some(chaos) = &mut self.chaos {
            chaos.health(h.header.agent, h.stage, h.process_id);
        }
    }

    /// Drains the listeners, keeps beliefs, and kills a stage when chaos is due.
    pub fn poll(&mut self, node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>, supervisor: &mut crate::launch::Supervisor) {
        let (mut now, mut active) = (self.now_ns, self.last_active_tick_ns);
        self.ticks.drain(|t| {
            now = now.max(t.header.stamp_ns);
            if t.header.seq > 0 && t.shutdown == 0 {
                active = Some(active.map_or(t.header.stamp_ns, |a| a.max(t.header.stamp_ns)));
            }
        });
        (self.now_ns, self.last_active_tick_ns) = (now, active);
        for (agent, s) in (0u32..).zip(&mut self.own) {
            let d = &mut self.deliveries;
            s.drain(|m| d.record(agent, m));
        }
        for (agent, s) in (0u32..).zip(&mut self.team) {
            let d = &mut self.deliveries;
            s.drain(|m| d.record(agent, m));
        }
        self.keeper.poll();
        self.swaps.poll(node, now, supervisor);
        if let Some(chaos) = &mut self.chaos {
            if let Some((agent, stage)) = chaos.due(now) {
                let name = format!("a{agent}_{}", stage.name());
                if supervisor.signal(&name, libc::SIGKILL) {
                    tracing::warn!(process = %name, sim_s = now as f64 * 1e-9, "chaos: SIGKILL");
                    chaos.killed(agent, stage, now);
                }
            }
        }
    }

    /// Moves what was watched into the outcome.
    pub fn finish(&mut self, outcome: &mut Outcome) {
        outcome.deliveries = std::mem::take(&mut self.deliveries);
        outcome.last_active_tick_ns = self.last_active_tick_ns;
        outcome.chaos = self.chaos.as_ref().map(ChaosMonkey::report);
        outcome.beliefs_kept = self.keeper.republished;
        outcome.swaps = self.swaps.reports();
    }
}
