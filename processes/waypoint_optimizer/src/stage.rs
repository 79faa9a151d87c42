//! The waypoint optimizer as a runtime stage: `ClusteredBelief`, own `VehicleState` and the
//! teammates' `NeighborState` in, `Waypoints` (eq 23, T per robot of the team) out.
//!
//! # Activation
//! Every activation takes all due inputs: the newest clustered belief (by `stamp_ns`; an older
//! one, e.g. replayed history, is ignored), the newest finite own position, and each teammate's
//! newest finite position with its `stamp_ns` as the time it was heard. Then, if a belief and the
//! own position are both known and a replan is due at f_p ([`Config::replanning_rate_hz`]), it
//! solves eq 23 for the team (the own robot plus the teammates heard within
//! [`Config::teammate_timeout_s`], at most `MAX_AGENTS` in all: the most recently heard first)
//! and publishes one `Waypoints`: header `stamp_ns` = the planning start (now), `origin_ns` =
//! the clustered belief's `origin_ns`, `seq` counting the plans from 1.
//! [`Stage::next_wakeup_ns`] is the next replanning instant (none before the first plan: until
//! then only an input can make a plan possible).
//!
//! # Compute time
//! The solve is timed with the monotonic clock for health only (latency hop `compute_plan`).
//! What the message carries as `compute_time_ns` is [`ComputeTimeModel`]: the measured duration
//! in flight, a configured constant in simulation. In the modelled mode NLopt's wall-clock limit
//! ([`Config::max_time_s`]) is switched off as well (the evaluation cap ends every solve), so
//! no wall time can reach an output: one seed gives bit-identical waypoints on any machine load.

use crate::optimizer::{AgentId, Config, ConfigError, Plan, Teammate, WaypointOptimizer, MAX_AGENTS, MAX_CLUSTERS, MAX_HORIZON};
use crate::ClusterBelief;
use ipc_types::{ClusteredBelief, ClusteredBeliefTopic, NeighborStateTopic, StageKind, VehicleStateTopic, WaypointsTopic};
use runtime::{Context, Input, Output, PortDeclarations, Stage, StageError};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// What the published `compute_time_ns` is.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum ComputeTimeModel {
    /// The measured duration of the solve (flight). TOML: `compute_time_model = "measured"`.
    Measured,
    /// A modelled constant latency (s) (lockstep simulation; keeps outputs independent of wall
    /// time). TOML: `compute_time_model = { fixed_s = 0.05 }`.
    FixedS(f64),
}

/// The default modelled compute time (s). 0.05 s: the median solve for the default problem
/// (n_cp = 100, T = 5, R = 5, 30 MMA evaluations) takes 9-18 ms on one core of a 2 GHz Zen 1,
/// AMD EPYC family 23 (`cargo bench -p waypoint_optimizer`; 9.1 ms for 32 evaluations in
/// BENCHMARKS.md, "Stage kernels"); the paper's Odroid XU4 companion computer is roughly
/// 2–3× slower per core, so 50 ms is what a flight would report, and it stays a small fraction
/// of the 2 s replanning period.
pub const DEFAULT_MODELLED_COMPUTE_TIME_S: f64 = 0.05;

impl Default for ComputeTimeModel {
    fn default() -> Self {
        Self::FixedS(DEFAULT_MODELLED_COMPUTE_TIME_S)
    }
}

/// The stage's configuration: the optimizer's (TOML table `[optimizer]`) and the compute-time model.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageConfig {
    /// The optimizer (eq 23, f_p, bounds, teammate timeout); see [`Config`].
    pub optimizer: Config,
    /// What `compute_time_ns` of the output is. Default: modelled,
    /// [`DEFAULT_MODELLED_COMPUTE_TIME_S`]: campaigns and tests run on defaults and must be
    /// deterministic; flight launch files set `"measured"`.
    pub compute_time_model: ComputeTimeModel,
}

/// Why the stage could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StageBuildError {
    /// The optimizer configuration is invalid.
    #[error(transparent)]
    Optimizer(#[from] ConfigError),
    /// The modelled compute time is negative, not finite, or beyond u64 nanoseconds.
    #[error("compute_time_model.fixed_s = {0} must be finite, ≥ 0 and < 1.8e10 s")]
    ComputeTime(f64),
}

/// The stage's counters (health message).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageCounters {
    /// Waypoints messages published.
    pub plans_published: u64,
    /// Replans that failed (empty belief, too many clusters, …): nothing published.
    pub plan_failures: u64,
    /// Clustered beliefs accepted as the newest.
    pub beliefs_received: u64,
    /// Clustered beliefs rejected: cluster count beyond `MAX_CLUSTERS`, or older than the kept one.
    pub beliefs_rejected: u64,
    /// Own vehicle states rejected (non-finite position).
    pub vehicle_states_rejected: u64,
    /// Neighbor states rejected (non-finite position, or the own agent id).
    pub neighbor_states_rejected: u64,
    /// Robots (own included) in the last published plan.
    pub team_size: u64,
}

/// The newest clustered belief, converted.
#[derive(Debug, Clone)]
struct KeptBelief {
    belief: ClusterBelief,
    stamp_ns: u64,
    origin_ns: u64,
}

/// Most teammates remembered (any ids); the least recently heard is forgotten beyond it.
const TEAMMATE_TABLE_CAPACITY: usize = 4 * MAX_AGENTS;

/// The waypoint optimizer stage (kind `WaypointOptimizer`, one robot).
pub struct WaypointOptimizerStage {
    agent: AgentId,
    optimizer: WaypointOptimizer,
    compute_time_model: ComputeTimeModel,
    belief_in: Input<ClusteredBeliefTopic>,
    vehicle_in: Input<VehicleStateTopic>,
    neighbors_in: Input<NeighborStateTopic>,
    waypoints_out: Output<WaypointsTopic>,
    belief: Option<KeptBelief>,
    /// Own position and its stamp.
    own: Option<(u64, [f64; 3])>,
    teammates: runtime::team::TeammateTable,
    seq: u64,
    counters: StageCounters,
    last_plan: Option<Plan>,
}

impl core::fmt::Debug for WaypointOptimizerStage {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("WaypointOptimizerStage")
            .field("agent", &self.agent)
            .field("compute_time_model", &self.compute_time_model)
            .field("counters", &self.counters)
            .finish()
    }
}

/// Converts a `ClusteredBelief` message (the valid prefix); `None` if its count exceeds the capacity.
pub fn cluster_belief_from(message: &ClusteredBelief) -> Option<ClusterBelief> {
    let count = usize::try_from(message.cluster_count).ok().filter(|&n| n <= MAX_CLUSTERS)?;
    Some(ClusterBelief { centroids: message.centroids.get(..count)?.to_vec(), weights: message.weights.get(..count)?.to_vec() })
}

fn finite3(p: [f64; 3]) -> bool {
    p.iter().all(|v| v.is_finite())
}

/// The ports of the stage, in the order [`WaypointOptimizerStage::new`] declares them.
struct Ports {
    belief_in: Input<ClusteredBeliefTopic>,
    vehicle_in: Input<VehicleStateTopic>,
    neighbors_in: Input<NeighborStateTopic>,
    waypoints_out: Output<WaypointsTopic>,
}

impl Ports {
    fn declare(agent: AgentId, ports: &mut PortDeclarations) -> Self {
        Self {
            belief_in: ports.input::<ClusteredBeliefTopic>(agent),
            // sampled: the replan (f_p timer, or a new belief) reads the newest state of each
            vehicle_in: ports.sampled_input::<VehicleStateTopic>(agent),
            neighbors_in: ports.sampled_input::<NeighborStateTopic>(agent),
            waypoints_out: ports.output::<WaypointsTopic>(agent),
        }
    }
}

impl WaypointOptimizerStage {
    /// Declares into `ports` the ports the stage of robot `agent` has, as [`new`](Self::new)
    /// does, without building the stage: for tools that check a launch's stage graph.
    pub fn declare_ports(agent: AgentId, ports: &mut PortDeclarations) {
        Ports::declare(agent, ports);
    }

    /// Builds the stage for robot `agent` and declares its ports (all of robot `agent`).
    /// The optimizer is deterministic and draws no random numbers: it takes no seed.
    pub fn new(config: StageConfig, agent: AgentId, ports: &mut PortDeclarations) -> Result<Self, StageBuildError> {
        let mut optimizer_config = config.optimizer;
        if let ComputeTimeModel::FixedS(s) = config.compute_time_model {
            if !(s.is_finite() && s >= 0.0 && s * 1e9 < u64::MAX as f64) {
                return Err(StageBuildError::ComputeTime(s));
            }
            // NLopt's wall-clock stop would make the result depend on machine load.
            optimizer_config.max_time_s = 0.0;
        }
        let optimizer = WaypointOptimizer::new(optimizer_config)?;
        let Ports { belief_in, vehicle_in, neighbors_in, waypoints_out } = Ports::declare(agent, ports);
        Ok(Self {
            agent,
            optimizer,
            compute_time_model: config.compute_time_model,
            belief_in,
            vehicle_in,
            neighbors_in,
            waypoints_out,
            belief: None,
            own: None,
            teammates: runtime::team::TeammateTable::new(agent, TEAMMATE_TABLE_CAPACITY),
            seq: 0,
            counters: StageCounters::default(),
            last_plan: None,
        })
    }

    /// The counters so far.
    pub fn stage_counters(&self) -> StageCounters {
        self.counters
    }

    /// The last published plan (for tests and reports).
    pub fn last_plan(&self) -> Option<&Plan> {
        self.last_plan.as_ref()
    }

    /// The optimizer's configuration as used (`max_time_s` is 0 in the modelled mode).
    pub fn optimizer_config(&self) -> &Config {
        self.optimizer.config()
    }

    fn take_inputs(&mut self, ctx: &mut dyn Context) {
        if let Some(message) = ctx.take_latest(self.belief_in) {
            let newer = self.belief.as_ref().is_none_or(|b| message.header.stamp_ns >= b.stamp_ns);
            match cluster_belief_from(&message).filter(|_| newer) {
                Some(belief) => {
                    self.counters.beliefs_received += 1;
                    self.belief = Some(KeptBelief { belief, stamp_ns: message.header.stamp_ns, origin_ns: message.header.origin_ns });
                }
                None => {
                    self.counters.beliefs_rejected += 1;
                    tracing::warn!(count = message.cluster_count, stamp_ns = message.header.stamp_ns, "clustered belief rejected");
                }
            }
        }
        let (own, counters) = (&mut self.own, &mut self.counters);
        ctx.take(self.vehicle_in, |m| {
            if !finite3(m.position_m) {
                counters.vehicle_states_rejected += 1;
            } else if own.is_none_or(|(stamp, _)| m.header.stamp_ns >= stamp) {
                *own = Some((m.header.stamp_ns, m.position_m));
            }
        });
        let teammates = &mut self.teammates;
        ctx.take(self.neighbors_in, |m| {
            if teammates.hear(m).is_err() {
                counters.neighbor_states_rejected += 1;
            }
        });
    }

    fn compute_time_ns(&self, measured_ns: u64) -> u64 {
        match self.compute_time_model {
            ComputeTimeModel::Measured => measured_ns,
            ComputeTimeModel::FixedS(s) => (s * 1e9).round() as u64,
        }
    }
}

impl Stage for WaypointOptimizerStage {
    fn kind(&self) -> StageKind {
        StageKind::WaypointOptimizer
    }

    /// Replans at its f_p timer (`next_wakeup_ns`), or at once on the first belief; with a
    /// belief but no vehicle state yet (sampled) it runs at each tick until one is there.
    fn needs_every_tick(&self) -> bool {
        self.belief.is_some() && self.own.is_none()
    }

    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        self.take_inputs(ctx);
        let (Some(kept), Some((_, own_position))) = (self.belief.as_ref(), self.own) else {
            return Ok(());
        };
        if !self.optimizer.poll_replan(now) {
            return Ok(());
        }
        let heard: Vec<Teammate> =
            self.teammates.heard().iter().map(|t| Teammate { agent: t.agent, position: t.position_m, heard_ns: t.heard_ns }).collect();
        let mut team = self.optimizer.select_team((self.agent, own_position), &heard, now);
        team.truncate(MAX_AGENTS);
        let started = Instant::now();
        let result = self.optimizer.plan(&kept.belief, &team, self.agent);
        let measured_ns = u64::try_from(started.elapsed().as_nanos()).unwrap_or(u64::MAX);
        ctx.record_latency("compute_plan", measured_ns);
        let plan = match result {
            Ok(plan) => plan,
            Err(error) => {
                self.counters.plan_failures += 1;
                tracing::warn!(%error, now_ns = now, "replan failed; nothing published");
                return Ok(());
            }
        };
        self.seq += 1;
        let (agent, seq, origin_ns) = (self.agent, self.seq, kept.origin_ns);
        let compute_time_ns = self.compute_time_ns(measured_ns);
        let horizon = self.optimizer.config().horizon_steps.min(MAX_HORIZON);
        ctx.publish(self.waypoints_out, |m| {
            m.header.agent = agent;
            m.header.seq = seq;
            m.header.stamp_ns = now;
            m.header.origin_ns = origin_ns;
            m.agents = [0; MAX_AGENTS];
            m.positions_m = [[[0.0; 3]; MAX_HORIZON]; MAX_AGENTS];
            let mut rows = 0;
            for ((slot, row_out), (&id, row)) in
                m.agents.iter_mut().zip(m.positions_m.iter_mut()).zip(plan.agents.iter().zip(&plan.waypoints))
            {
                *slot = id;
                for (out, wp) in row_out.iter_mut().zip(row.iter().take(horizon)) {
                    *out = *wp;
                }
                rows += 1;
            }
            m.agent_count = rows;
            m.horizon = horizon as u32;
            m.compute_time_ns = compute_time_ns;
            m.objective = plan.objective;
            m.mutual_information = plan.mutual_information_nats;
        })?;
        self.counters.plans_published += 1;
        self.counters.team_size = plan.agents.len() as u64;
        tracing::debug!(seq, team = plan.agents.len(), objective = plan.objective, mi = plan.mutual_information_nats, status = %plan.status, "waypoints published");
        self.last_plan = Some(plan);
        Ok(())
    }

    fn next_wakeup_ns(&self) -> Option<u64> {
        self.optimizer.next_replan_ns()
    }

    fn counters(&self, out: &mut dyn FnMut(&'static str, u64)) {
        let c = &self.counters;
        out("plans_published", c.plans_published);
        out("plan_failures", c.plan_failures);
        out("beliefs_received", c.beliefs_received);
        out("beliefs_rejected", c.beliefs_rejected);
        out("vehicle_states_rejected", c.vehicle_states_rejected);
        out("neighbor_states_rejected", c.neighbor_states_rejected);
        out("team_size", c.team_size);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_toml_forms() {
        let c: StageConfig = toml::from_str("compute_time_model = \"measured\"\n[optimizer]\nhorizon_steps = 3\n").unwrap();
        assert_eq!(c.compute_time_model, ComputeTimeModel::Measured);
        assert_eq!(c.optimizer.horizon_steps, 3);
        let c: StageConfig = toml::from_str("compute_time_model = { fixed_s = 0.02 }\n").unwrap();
        assert_eq!(c.compute_time_model, ComputeTimeModel::FixedS(0.02));
        assert_eq!(StageConfig::default().compute_time_model, ComputeTimeModel::FixedS(0.05));
        assert!(toml::from_str::<StageConfig>("compute_time = \"measured\"\n").is_err());
        assert!(toml::from_str::<StageConfig>("compute_time_model = \"guessed\"\n").is_err());
    }

    #[test]
    fn modelled_mode_switches_off_the_wall_clock_limit() {
        let mut ports = PortDeclarations::new();
        let stage = WaypointOptimizerStage::new(StageConfig::default(), 1, &mut ports).unwrap();
        assert_eq!(stage.optimizer_config().max_time_s, 0.0);
        assert_eq!(stage.compute_time_ns(123), 50_000_000);
        let measured = StageConfig { compute_time_model: ComputeTimeModel::Measured, ..StageConfig::default() };
        let stage = WaypointOptimizerStage::new(measured, 1, &mut ports).unwrap();
        assert_eq!(stage.optimizer_config().max_time_s, Config::default().max_time_s);
        assert_eq!(stage.compute_time_ns(123), 123);
        for bad in [-1.0, f64::NAN, f64::INFINITY, 1e11] {
            let c = StageConfig { compute_time_model: ComputeTimeModel::FixedS(bad), ..StageConfig::default() };
            assert!(matches!(WaypointOptimizerStage::new(c, 1, &mut ports), Err(StageBuildError::ComputeTime(_))));
        }
        let c = StageConfig { optimizer: Config { horizon_steps: 0, ..Config::default() }, ..StageConfig::default() };
        assert!(matches!(WaypointOptimizerStage::new(c, 1, &mut ports), Err(StageBuildError::Optimizer(_))));
    }

    #[test]
    fn belief_conversion_takes_the_valid_prefix_and_rejects_overflow() {
        let mut m = ipc_types::boxed_zeroed::<ClusteredBelief>();
        m.cluster_count = 2;
        m.centroids[1][0] = 7.0;
        m.weights[1] = 0.5;
        let b = cluster_belief_from(&m).unwrap();
        assert_eq!(b.len(), 2);
        assert_eq!(b.centroids[1][0], 7.0);
        assert_eq!(b.weights[1], 0.5);
        m.cluster_count = MAX_CLUSTERS as u32 + 1;
        assert!(cluster_belief_from(&m).is_none());
        m.cluster_count = u32::MAX;
        assert!(cluster_belief_from(&m).is_none());
    }
}
