//! The two baselines as runtime stages (kind `WaypointOptimizer`): each publishes `Waypoints`
//! on the robot's `waypoints` service exactly as the MI stage does, so the trajectory planner
//! follows whichever is launched.
//!
//! # Messages
//! Each `Waypoints` has one row, the own robot's (the trajectory planner reads only its own
//! row), `horizon` = the number of waypoints, header `agent` = the robot, `seq` counting plans
//! from 1, `stamp_ns` = now. `compute_time_ns` = 0: both planners take microseconds, so the
//! trajectory planner takes over at once. `objective` and `mutual_information` are 0 (no
//! objective is optimised).
//! * [`RasterStage`]: inputs `vehicle_state`; `origin_ns` = the stamp of the vehicle state
//!   the window was computed from.
//! * [`ClusteringStage`]: inputs `clustered_belief`, `vehicle_state`, `neighbor_state`,
//!   `measurement` (own), `estimate` (own); `origin_ns` = the clustered belief's `origin_ns`, as
//!   the MI stage.
//!
//! Both wake at their own publication rate once the first plan is out (before it only an input
//! can make a plan possible) and read no clock but `ctx.now_ns()`.

use crate::clustering::{self, ClusteringPlanner, Teammate};
use crate::raster::{self, RasterPlanner};
use ipc_types::{
    ClusteredBeliefTopic, EstimateTopic, MeasurementTopic, NeighborStateTopic, StageKind, VehicleStateTopic, WaypointsTopic, MAX_AGENTS,
    MAX_CLUSTERS, MAX_HORIZON,
};
use runtime::{Context, Input, Output, PortDeclarations, Stage, StageError};

fn finite3(p: [f64; 3]) -> bool {
    p.iter().all(|v| v.is_finite())
}

/// Publishes one own-row `Waypoints`.
fn publish_waypoints(
    ctx: &mut dyn Context,
    output: Output<WaypointsTopic>,
    agent: u32,
    seq: u64,
    origin_ns: u64,
    waypoints: &[[f64; 3]],
) -> Result<(), StageError> {
    let now = ctx.now_ns();
    let count = waypoints.len().min(MAX_HORIZON);
    ctx.publish(output, |m| {
        m.header.agent = agent;
        m.header.seq = seq;
        m.header.stamp_ns = now;
        m.header.origin_ns = origin_ns;
        m.agents = [0; MAX_AGENTS];
        m.positions_m = [[[0.0; 3]; MAX_HORIZON]; MAX_AGENTS];
        m.agents[0] = agent;
        for (out, wp) in m.positions_m[0].iter_mut().zip(waypoints.iter().take(count)) {
            *out = *wp;
        }
        m.agent_count = 1;
        m.horizon = count as u32;
        m.compute_time_ns = 0;
        m.objective = 0.0;
        m.mutual_information = 0.0;
    })?;
    Ok(())
}

/// The raster stage's counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RasterCounters {
    /// Waypoints messages published.
    pub plans_published: u64,
    /// Lane ends reached.
    pub vertices_reached: u64,
    /// Own vehicle states rejected (non-finite position).
    pub vehicle_states_rejected: u64,
}

/// The raster-scanning planner as a stage.
pub struct RasterStage {
    agent: u32,
    planner: RasterPlanner,
    vehicle_in: Input<VehicleStateTopic>,
    waypoints_out: Output<WaypointsTopic>,
    own: Option<(u64, [f64; 3])>,
    seq: u64,
    counters: RasterCounters,
}

impl core::fmt::Debug for RasterStage {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("RasterStage").field("agent", &self.agent).field("counters", &self.counters).finish()
    }
}

/// The ports of the raster stage, in the order [`RasterStage::new`] declares them.
struct RasterPorts {
    vehicle_in: Input<VehicleStateTopic>,
    waypoints_out: Output<WaypointsTopic>,
}

impl RasterPorts {
    fn declare(agent: u32, ports: &mut PortDeclarations) -> Self {
        Self { vehicle_in: ports.input::<VehicleStateTopic>(agent), waypoints_out: ports.output::<WaypointsTopic>(agent) }
    }
}

impl RasterStage {
    /// Declares into `ports` the ports the stage of robot `agent` has, as [`new`](Self::new)
    /// does, without building the stage: for tools that check a launch's stage graph.
    pub fn declare_ports(agent: u32, ports: &mut PortDeclarations) {
        RasterPorts::declare(agent, ports);
    }

    /// Builds the stage of robot `agent` (its strip is `config.robot_index`) and declares its ports.
    pub fn new(config: raster::Config, agent: u32, ports: &mut PortDeclarations) -> Result<Self, raster::ConfigError> {
        let planner = RasterPlanner::new(config)?;
        let RasterPorts { vehicle_in, waypoints_out } = RasterPorts::declare(agent, ports);
        Ok(Self { agent, planner, vehicle_in, waypoints_out, own: None, seq: 0, counters: RasterCounters::default() })
    }

    /// The planner (route, config).
    pub fn planner(&self) -> &RasterPlanner {
        &self.planner
    }

    /// The counters so far.
    pub fn stage_counters(&self) -> RasterCounters {
        self.counters
    }
}

impl Stage for RasterStage {
    fn kind(&self) -> StageKind {
        StageKind::WaypointOptimizer
    }

    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        let (own, counters, planner) = (&mut self.own, &mut self.counters, &mut self.planner);
        ctx.take(self.vehicle_in, |m| {
            if !finite3(m.position_m) {
                counters.vehicle_states_rejected += 1;
            } else if own.is_none_or(|(stamp, _)| m.header.stamp_ns >= stamp) {
                *own = Some((m.header.stamp_ns, m.position_m));
                // every state counts, so a lane end passed between two plans is not missed
                counters.vertices_reached += planner.advance(m.position_m) as u64;
            }
        });
        let Some((stamp_ns, position)) = self.own else {
            return Ok(());
        };
        if !self.planner.poll_replan(now) {
            return Ok(());
        }
        let waypoints = self.planner.waypoints(position);
        if waypoints.is_empty() {
            return Ok(());
        }
        self.seq += 1;
        publish_waypoints(ctx, self.waypoints_out, self.agent, self.seq, stamp_ns, &waypoints)?;
        self.counters.plans_published += 1;
        Ok(())
    }

    fn next_wakeup_ns(&self) -> Option<u64> {
        self.planner.next_replan_ns()
    }

    fn counters(&self, out: &mut dyn FnMut(&'static str, u64)) {
        let c = &self.counters;
        out("plans_published", c.plans_published);
        out("vertices_reached", c.vertices_reached);
        out("vehicle_states_rejected", c.vehicle_states_rejected);
    }
}

/// The clustering stage's counters (its planner's are reported beside them).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ClusteringCounters {
    /// Waypoints messages published.
    pub plans_published: u64,
    /// Clustered beliefs accepted.
    pub beliefs_received: u64,
    /// Clustered beliefs rejected (cluster count beyond `MAX_CLUSTERS`, or older than the kept one).
    pub beliefs_rejected: u64,
    /// Vehicle, neighbour or measurement messages rejected (non-finite, or a neighbour with the own id).
    pub inputs_rejected: u64,
}

/// Most teammates remembered; the least recently heard is forgotten beyond it.
const TEAMMATE_TABLE_CAPACITY: usize = 4 * MAX_AGENTS;

/// The clustering method as a stage.
pub struct ClusteringStage {
    agent: u32,
    planner: ClusteringPlanner,
    belief_in: Input<ClusteredBeliefTopic>,
    vehicle_in: Input<VehicleStateTopic>,
    neighbors_in: Input<NeighborStateTopic>,
    measurement_in: Input<MeasurementTopic>,
    estimate_in: Input<EstimateTopic>,
    waypoints_out: Output<WaypointsTopic>,
    belief_stamp: Option<(u64, u64)>,
    estimate_stamp_ns: Option<u64>,
    own: Option<(u64, [f64; 3])>,
    teammates: runtime::team::TeammateTable,
    seq: u64,
    counters: ClusteringCounters,
}

impl core::fmt::Debug for ClusteringStage {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("ClusteringStage").field("agent", &self.agent).field("counters", &self.counters).finish()
    }
}

/// The ports of the clustering stage, in the order [`ClusteringStage::new`] declares them.
struct ClusteringPorts {
    belief_in: Input<ClusteredBeliefTopic>,
    vehicle_in: Input<VehicleStateTopic>,
    neighbors_in: Input<NeighborStateTopic>,
    measurement_in: Input<MeasurementTopic>,
    estimate_in: Input<EstimateTopic>,
    waypoints_out: Output<WaypointsTopic>,
}

impl ClusteringPorts {
    fn declare(agent: u32, ports: &mut PortDeclarations) -> Self {
        Self {
            belief_in: ports.input::<ClusteredBeliefTopic>(agent),
            vehicle_in: ports.input::<VehicleStateTopic>(agent),
            neighbors_in: ports.input::<NeighborStateTopic>(agent),
            measurement_in: ports.input::<MeasurementTopic>(agent),
            estimate_in: ports.input::<EstimateTopic>(agent),
            waypoints_out: ports.output::<WaypointsTopic>(agent),
        }
    }
}

impl ClusteringStage {
    /// Declares into `ports` the ports the stage of robot `agent` has, as [`new`](Self::new)
    /// does, without building the stage: for tools that check a launch's stage graph.
    pub fn declare_ports(agent: u32, ports: &mut PortDeclarations) {
        ClusteringPorts::declare(agent, ports);
    }

    /// Builds the stage of robot `agent` and declares its ports.
    pub fn new(config: clustering::Config, agent: u32, ports: &mut PortDeclarations) -> Result<Self, clustering::ConfigError> {
        let planner = ClusteringPlanner::new(config)?;
        let ClusteringPorts { belief_in, vehicle_in, neighbors_in, measurement_in, estimate_in, waypoints_out } =
            ClusteringPorts::declare(agent, ports);
        Ok(Self {
            agent,
            planner,
            belief_in,
            vehicle_in,
            neighbors_in,
            measurement_in,
            estimate_in,
            waypoints_out,
            belief_stamp: None,
            estimate_stamp_ns: None,
            own: None,
            teammates: runtime::team::TeammateTable::new(agent, TEAMMATE_TABLE_CAPACITY),
            seq: 0,
            counters: ClusteringCounters::default(),
        })
    }

    /// The planner (behaviour, counters, last assignment).
    pub fn planner(&self) -> &ClusteringPlanner {
        &self.planner
    }

    /// The counters so far.
    pub fn stage_counters(&self) -> ClusteringCounters {
        self.counters
    }

    fn take_inputs(&mut self, ctx: &mut dyn Context) {
        if let Some(m) = ctx.take_latest(self.belief_in) {
            let newer = self.belief_stamp.is_none_or(|(stamp, _)| m.header.stamp_ns >= stamp);
            let count = usize::try_from(m.cluster_count).ok().filter(|&n| n <= MAX_CLUSTERS);
            match count.filter(|_| newer) {
                Some(n) => {
                    let points = m.centroids.iter().take(n).map(|c| [c[0], c[1]]).collect();
                    let weights = m.weights.iter().take(n).copied().collect();
                    self.planner.set_belief(points, weights);
                    self.belief_stamp = Some((m.header.stamp_ns, m.header.origin_ns));
                    self.counters.beliefs_received += 1;
                }
                None => {
                    self.counters.beliefs_rejected += 1;
                    tracing::warn!(count = m.cluster_count, stamp_ns = m.header.stamp_ns, "clustered belief rejected");
                }
            }
        }
        if let Some(e) = ctx.take_latest(self.estimate_in) {
            if self.estimate_stamp_ns.is_none_or(|s| e.header.stamp_ns >= s) {
                self.estimate_stamp_ns = Some(e.header.stamp_ns);
                self.planner.set_wind_direction(e.mean[5]);
            }
        }
        let (planner, counters) = (&mut self.planner, &mut self.counters);
        ctx.take(self.measurement_in, |m| {
            if m.value.is_finite() && finite3(m.position_m) {
                planner.observe(m.header.stamp_ns, m.position_m, m.value);
            } else {
                counters.inputs_rejected += 1;
            }
        });
        let own = &mut self.own;
        ctx.take(self.vehicle_in, |m| {
            if !finite3(m.position_m) {
                counters.inputs_rejected += 1;
            } else if own.is_none_or(|(stamp, _)| m.header.stamp_ns >= stamp) {
                *own = Some((m.header.stamp_ns, m.position_m));
            }
        });
        let teammates = &mut self.teammates;
        ctx.take(self.neighbors_in, |m| {
            if teammates.hear(m).is_err() {
                counters.inputs_rejected += 1;
            }
        });
    }
}

impl Stage for ClusteringStage {
    fn kind(&self) -> StageKind {
        StageKind::WaypointOptimizer
    }

    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        self.take_inputs(ctx);
        let (Some((_, origin_ns)), Some((_, position))) = (self.belief_stamp, self.own) else {
            return Ok(());
        };
        if !self.planner.poll_replan(now) {
            return Ok(());
        }
        let mut mates: Vec<Teammate> =
            self.teammates.heard().iter().map(|t| Teammate { agent: t.agent, position_m: t.position_m, heard_ns: t.heard_ns }).collect();
        // the team for the assignment: at most MAX_AGENTS, the most recently heard first
        mates.truncate(MAX_AGENTS.saturating_sub(1));
        let plan = self.planner.plan(now, (self.agent, position), &mates);
        if plan.waypoints.is_empty() {
            return Ok(());
        }
        self.seq += 1;
        publish_waypoints(ctx, self.waypoints_out, self.agent, self.seq, origin_ns, &plan.waypoints)?;
        self.counters.plans_published += 1;
        tracing::debug!(seq = self.seq, behaviour = ?plan.behaviour, target = ?plan.target_m, "waypoints published");
        Ok(())
    }

    fn next_wakeup_ns(&self) -> Option<u64> {
        self.planner.next_replan_ns()
    }

    fn counters(&self, out: &mut dyn FnMut(&'static str, u64)) {
        let c = &self.counters;
        let p = self.planner.counters();
        out("plans_published", c.plans_published);
        out("beliefs_received", c.beliefs_received);
        out("beliefs_rejected", c.beliefs_rejected);
        out("inputs_rejected", c.inputs_rejected);
        out("reassignments", p.reassignments);
        out("detections", p.detections);
        out("surges", p.surges);
        out("casts", p.casts);
        out("searches", p.searches);
        out("behaviour", self.planner.behaviour() as u64);
    }
}
