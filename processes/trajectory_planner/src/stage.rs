//! The trajectory planner as a runtime stage: `Waypoints` + own `VehicleState` in, `Trajectory`
//! out (the adapter between `ipc_types` messages and [`TrajectoryPlanner`]).
//!
//! On each new `Waypoints` (only the newest of an activation is planned: an older one would be
//! replaced at once) the stage takes this robot's row (the row whose `agents[i]` is the stage's
//! agent) and plans from the **take-over instant**
//! `t0 = waypoints.stamp_ns + waypoints.compute_time_ns` (paper 4.3.5: the previous trajectory is
//! projected forward by the planning time; the compute time is measured by the waypoint stage in
//! flight and modelled in lockstep, and this stage uses the message's value either way). If `t0`
//! is already past it is moved to now; if it lies before the start of the previous trajectory
//! (which has not begun yet) it is moved to that start.
//!
//! Start state: the previous trajectory's derivatives 0–4 at `t0`, so the new one joins it without
//! a jump. With no previous trajectory, or one that has ended by `t0`, the vehicle state's
//! position and velocity with zero higher derivatives (a pending `Waypoints` waits for the first
//! vehicle state). A moving-start plan can still be [`PlanError::Infeasible`] (about 10 % of
//! random replans, 1 of 600 in a 120 s scenario-e mission; the transition segment of
//! [`TrajectoryPlanner::plan`] is what keeps it that low): the stage then retries with jerk
//! and snap set to zero, keeping position, velocity and acceleration continuous (the commanded
//! attitude stays continuous; only its rate steps), and counts it. If that fails too the old
//! trajectory stays in force and the failure is counted. An infeasible or non-finite trajectory
//! is never published.
//!
//! The stage also reads its own `Trajectory` topic: after a restart the service's history gives
//! back the last published trajectory, so the first plan of the new process still joins it.

use crate::{Config, PlanError, Planned, Segment, Trajectory, TrajectoryPlanner, MAX_COEFFICIENTS, MAX_SEGMENTS};
use ipc_types::{StageKind, TrajectoryTopic, VehicleStateTopic, WaypointsTopic, MAX_AGENTS, MAX_HORIZON, MAX_POLY_COEFFS};
use runtime::{Context, Input, Output, PortDeclarations, Stage, StageError};
use serde::{Deserialize, Serialize};

const _: () = assert!(MAX_COEFFICIENTS == MAX_POLY_COEFFS && MAX_SEGMENTS == ipc_types::MAX_SEGMENTS);

/// Counters of the stage (also in its Health message).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlannerCounters {
    /// `Waypoints` messages received.
    pub waypoints_received: u64,
    /// `Waypoints` without a row for this agent (or with no waypoints in it): nothing planned.
    pub waypoints_no_row: u64,
    /// `Waypoints` replaced by a newer one before they were planned.
    pub waypoints_superseded: u64,
    /// Trajectories published.
    pub plans_published: u64,
    /// Of those, planned from the vehicle state (no previous trajectory, or it had ended).
    pub plans_from_vehicle: u64,
    /// Of those, planned after the moving start failed, with start jerk and snap set to zero
    /// (derivatives 0–2 continuous, 3–4 not).
    pub plans_jerk_snap_reset: u64,
    /// Plans that failed (also after the jerk/snap reset): the old trajectory stays in force.
    pub plans_failed: u64,
    /// Take-over instants already past at planning time, moved to now.
    pub takeover_moved_to_now: u64,
    /// Vehicle states rejected (non-finite position or velocity).
    pub vehicle_rejected: u64,
    /// Vehicle-state starts whose speed exceeded v_max and was scaled down to it (else no
    /// trajectory could start there).
    pub vehicle_speed_clamped: u64,
    /// Trajectories taken back from the own topic's history after a restart.
    pub trajectory_restored: u64,
    /// Trajectories on the own topic that could not be decoded (non-finite, bad counts).
    pub trajectory_rejected: u64,
}

/// Waypoints waiting to be planned.
#[derive(Debug, Clone, PartialEq)]
struct PendingWaypoints {
    positions_m: Vec<[f64; 3]>,
    /// `stamp_ns + compute_time_ns` of the message (before clamping to now).
    takeover_ns: u64,
    origin_ns: u64,
}

/// Latest accepted vehicle state.
#[derive(Debug, Clone, Copy, PartialEq)]
struct VehicleSample {
    position_m: [f64; 3],
    velocity_m_s: [f64; 3],
}

/// A trajectory ready to publish, with how it was obtained.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanOutcome {
    /// The trajectory (starts at the take-over instant).
    pub trajectory: Trajectory,
    /// The waypoints' origin stamp, propagated into `header.origin_ns`.
    pub origin_ns: u64,
    /// The start came from the vehicle state, not from a previous trajectory.
    pub from_vehicle: bool,
    /// The moving start failed and jerk and snap were set to zero.
    pub jerk_snap_reset: bool,
}

/// The trajectory planner stage of robot `agent`.
pub struct TrajectoryPlannerStage {
    agent: u32,
    planner: TrajectoryPlanner,
    waypoints_in: Input<WaypointsTopic>,
    vehicle_in: Input<VehicleStateTopic>,
    own_trajectory_in: Input<TrajectoryTopic>,
    trajectory_out: Output<TrajectoryTopic>,
    vehicle: Option<VehicleSample>,
    pending: Option<PendingWaypoints>,
    previous: Option<Trajectory>,
    seq: u64,
    counters: PlannerCounters,
}

impl core::fmt::Debug for TrajectoryPlannerStage {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("TrajectoryPlannerStage")
            .field("agent", &self.agent)
            .field("seq", &self.seq)
            .field("counters", &self.counters)
            .finish()
    }
}

fn finite3(v: [f64; 3]) -> bool {
    v.iter().all(|c| c.is_finite())
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// The ports of the stage, in the order [`TrajectoryPlannerStage::new`] declares them.
struct Ports {
    own_trajectory_in: Input<TrajectoryTopic>,
    vehicle_in: Input<VehicleStateTopic>,
    waypoints_in: Input<WaypointsTopic>,
    trajectory_out: Output<TrajectoryTopic>,
}

impl Ports {
    fn declare(agent: u32, ports: &mut PortDeclarations) -> Self {
        Self {
            // own trajectory first: after a restart it must be restored before the first plan
            own_trajectory_in: ports.input::<TrajectoryTopic>(agent),
            // sampled: the 50 Hz telemetry is read when waypoints arrive (a plan needs the
            // vehicle state only when no trajectory is running)
            vehicle_in: ports.sampled_input::<VehicleStateTopic>(agent),
            waypoints_in: ports.input::<WaypointsTopic>(agent),
            trajectory_out: ports.output::<TrajectoryTopic>(agent),
        }
    }
}

impl TrajectoryPlannerStage {
    /// Declares into `ports` the ports the stage of robot `agent` has, as [`new`](Self::new)
    /// does, without building the stage: for tools that check a launch's stage graph.
    pub fn declare_ports(agent: u32, ports: &mut PortDeclarations) {
        Ports::declare(agent, ports);
    }

    /// Validates `config` and declares the ports of robot `agent`: inputs `waypoints`,
    /// `vehicle_state` and its own `trajectory` (restart), output `trajectory`.
    pub fn new(config: Config, agent: u32, ports: &mut PortDeclarations) -> Result<Self, PlanError> {
        let planner = TrajectoryPlanner::new(config)?;
        let Ports { own_trajectory_in, vehicle_in, waypoints_in, trajectory_out } = Ports::declare(agent, ports);
        Ok(Self {
            agent,
            planner,
            own_trajectory_in,
            vehicle_in,
            waypoints_in,
            trajectory_out,
            vehicle: None,
            pending: None,
            previous: None,
            seq: 0,
            counters: PlannerCounters::default(),
        })
    }

    /// Counters so far.
    pub fn planner_counters(&self) -> PlannerCounters {
        self.counters
    }

    /// The trajectory in force (the last published or restored one).
    pub fn current_trajectory(&self) -> Option<&Trajectory> {
        self.previous.as_ref()
    }

    /// Decodes a `Trajectory` message (own topic history) into the library's type.
    fn decode(message: &ipc_types::Trajectory) -> Option<Trajectory> {
        let segments = message.segment_count as usize;
        let coefficients = message.coefficient_count as usize;
        if !(1..=MAX_SEGMENTS).contains(&segments) || !(1..=MAX_COEFFICIENTS).contains(&coefficients) {
            return None;
        }
        let mut out = Vec::with_capacity(segments);
        for (duration_s, source) in message.durations_s.iter().zip(&message.coefficients).take(segments) {
            if !(duration_s.is_finite() && *duration_s > 0.0) {
                return None;
            }
            let mut c = [[0.0; MAX_COEFFICIENTS]; 3];
            for (axis, row) in c.iter_mut().enumerate() {
                for (k, value) in row.iter_mut().enumerate().take(coefficients) {
                    *value = source.get(axis).and_then(|a| a.get(k)).copied().unwrap_or(f64::NAN);
                }
            }
            if c.iter().flatten().any(|v| !v.is_finite()) {
                return None;
            }
            out.push(Segment { duration_s: *duration_s, coefficients: c });
        }
        Some(Trajectory { segments: out, start_ns: message.start_ns })
    }

    /// This robot's row of a `Waypoints` message.
    fn own_row(&self, message: &ipc_types::Waypoints) -> Option<Vec<[f64; 3]>> {
        let rows = (message.agent_count as usize).min(MAX_AGENTS);
        let horizon = (message.horizon as usize).min(MAX_HORIZON);
        let row = message.agents.iter().take(rows).position(|&a| a == self.agent)?;
        let positions: Vec<[f64; 3]> = message.positions_m.get(row)?.iter().take(horizon).copied().collect();
        (!positions.is_empty()).then_some(positions)
    }

    /// Plans the pending waypoints at `now_ns`, if any (and if a start state is available).
    /// On success the result becomes the trajectory in force; on failure the old one stays.
    fn plan_pending(&mut self, now_ns: u64) -> Option<PlanOutcome> {
        let pending = self.pending.as_ref()?;
        let moved_to_now = pending.takeover_ns < now_ns;
        let mut takeover_ns = pending.takeover_ns.max(now_ns);
        if let Some(previous) = &self.previous {
            // a previous plan that has not begun yet is replaced from its own start
            takeover_ns = takeover_ns.max(previous.start_ns);
        }
        let running = self.previous.as_ref().filter(|p| {
            let since_start_s = (takeover_ns as i128 - p.start_ns as i128) as f64 * 1e-9;
            since_start_s < p.duration_s()
        });
        let (start, from_vehicle) = match running {
            Some(previous) => (previous.state_at_ns(takeover_ns), false),
            None => {
                // wait for a vehicle state; the waypoints stay pending
                let vehicle = self.vehicle?;
                let mut velocity = vehicle.velocity_m_s;
                let speed = norm(velocity);
                let limit = self.planner.config().max_speed_m_s;
                if speed > limit {
                    // a gust can push the robot past v_max: start at v_max in the same direction
                    // (the controller absorbs the difference) rather than never planning
                    let scale = limit / speed * (1.0 - 1e-9);
                    velocity = velocity.map(|v| v * scale);
                    self.counters.vehicle_speed_clamped += 1;
                }
                ([vehicle.position_m, velocity, [0.0; 3], [0.0; 3], [0.0; 3]], true)
            }
        };
        let pending = self.pending.take()?;
        self.counters.takeover_moved_to_now += u64::from(moved_to_now);
        let first = self.planner.plan(start, &pending.positions_m, takeover_ns);
        let moving = start[3..].iter().any(|d| norm(*d) != 0.0);
        let (result, jerk_snap_reset) = match first {
            Err(PlanError::Infeasible { .. }) if moving => {
                // Fallback: zero start jerk and snap. Position, velocity and acceleration stay
                // continuous with the previous trajectory at t0 (so do the commanded thrust and
                // attitude); only jerk and snap (attitude rate and its derivative) step.
                let mut relaxed = start;
                relaxed[3] = [0.0; 3];
                relaxed[4] = [0.0; 3];
                tracing::debug!(takeover_ns, "moving start infeasible; retrying with zero jerk and snap");
                (self.planner.plan(relaxed, &pending.positions_m, takeover_ns), true)
            }
            other => (other, false),
        };
        let planned = match result.and_then(|p| self.publishable(p)) {
            Ok(p) => p,
            Err(error) => {
                tracing::warn!(%error, takeover_ns, "no trajectory for these waypoints; the old one stays in force");
                self.counters.plans_failed += 1;
                return None;
            }
        };
        self.counters.plans_from_vehicle += u64::from(from_vehicle);
        self.counters.plans_jerk_snap_reset += u64::from(jerk_snap_reset);
        self.previous = Some(planned.trajectory.clone());
        Some(PlanOutcome { trajectory: planned.trajectory, origin_ns: pending.origin_ns, from_vehicle, jerk_snap_reset })
    }

    /// Last guard before publishing: finite, within the message's capacity, feasible.
    fn publishable(&self, planned: Planned) -> Result<Planned, PlanError> {
        let config = self.planner.config();
        let trajectory = &planned.trajectory;
        let finite = trajectory
            .segments
            .iter()
            .all(|s| s.duration_s.is_finite() && s.duration_s > 0.0 && s.coefficients.iter().flatten().all(|c| c.is_finite()));
        if !finite || trajectory.segments.is_empty() || trajectory.segments.len() > MAX_SEGMENTS {
            return Err(PlanError::Qp(crate::QpError::NonFinite));
        }
        // the planner's extrema were computed exactly on this trajectory (exact root
        // isolation, the planner's costliest step): checking them again here would repeat it
        let e = planned.extrema;
        if !crate::within_planned_limits(config, &e) {
            return Err(PlanError::Infeasible {
                rounds: planned.stretch_rounds,
                max_speed_m_s: e.max_speed_m_s,
                max_thrust_m_s2: e.max_thrust_m_s2,
            });
        }
        Ok(planned)
    }
}

impl Stage for TrajectoryPlannerStage {
    fn kind(&self) -> StageKind {
        StageKind::TrajectoryPlanner
    }

    /// Plans when waypoints arrive; an activation with none pending changes nothing. Waypoints
    /// left pending wait for a first vehicle state (sampled), so then it runs at each tick.
    fn needs_every_tick(&self) -> bool {
        self.pending.is_some()
    }

    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();

        // own trajectory topic: only used when this process has none (restart, hot swap);
        // otherwise these are our own publications coming back
        let mut restored: Option<(Trajectory, u64)> = None;
        let mut rejected = 0;
        let have_previous = self.previous.is_some();
        ctx.take(self.own_trajectory_in, |m| {
            if have_previous {
                return;
            }
            match Self::decode(m) {
                Some(t) => restored = Some((t, m.header.seq)),
                None => rejected += 1,
            }
        });
        self.counters.trajectory_rejected += rejected;
        if let Some((trajectory, seq)) = restored {
            tracing::info!(seq, start_ns = trajectory.start_ns, "restored the trajectory in force from the topic history");
            self.previous = Some(trajectory);
            self.seq = self.seq.max(seq);
            self.counters.trajectory_restored += 1;
        }

        let mut vehicle = self.vehicle;
        let mut vehicle_rejected = 0;
        ctx.take(self.vehicle_in, |m| {
            if finite3(m.position_m) && finite3(m.velocity_m_s) {
                vehicle = Some(VehicleSample { position_m: m.position_m, velocity_m_s: m.velocity_m_s });
            } else {
                vehicle_rejected += 1;
            }
        });
        self.vehicle = vehicle;
        self.counters.vehicle_rejected += vehicle_rejected;

        // only the newest waypoints are planned: each one replacing a pending one is counted
        let mut pending = self.pending.take();
        let (mut received, mut no_row, mut superseded) = (0, 0, 0);
        ctx.take(self.waypoints_in, |m| {
            received += 1;
            match self.own_row(m) {
                Some(positions_m) => {
                    let next = PendingWaypoints {
                        positions_m,
                        takeover_ns: m.header.stamp_ns.saturating_add(m.compute_time_ns),
                        origin_ns: m.header.origin_ns,
                    };
                    superseded += u64::from(pending.replace(next).is_some());
                }
                None => no_row += 1,
            }
        });
        self.pending = pending;
        self.counters.waypoints_received += received;
        self.counters.waypoints_no_row += no_row;
        self.counters.waypoints_superseded += superseded;

        let Some(outcome) = self.plan_pending(now) else {
            return Ok(());
        };
        self.seq += 1;
        let (agent, seq, degree) = (self.agent, self.seq, self.planner.config().degree);
        let coefficient_count = degree + 1;
        let trajectory = &outcome.trajectory;
        ctx.publish(self.trajectory_out, |m| {
            m.header.agent = agent;
            m.header.seq = seq;
            m.header.stamp_ns = trajectory.start_ns;
            m.header.origin_ns = outcome.origin_ns;
            m.start_ns = trajectory.start_ns;
            m.segment_count = trajectory.segments.len() as u32;
            m.coefficient_count = coefficient_count as u32;
            m.durations_s = [0.0; ipc_types::MAX_SEGMENTS];
            m.coefficients = [[[0.0; MAX_POLY_COEFFS]; 3]; ipc_types::MAX_SEGMENTS];
            for ((segment, duration), coefficients) in
                trajectory.segments.iter().zip(m.durations_s.iter_mut()).zip(m.coefficients.iter_mut())
            {
                *duration = segment.duration_s;
                for (axis, row) in coefficients.iter_mut().enumerate() {
                    for (k, value) in row.iter_mut().enumerate().take(coefficient_count) {
                        *value = segment.coefficients[axis][k];
                    }
                }
            }
        })?;
        self.counters.plans_published += 1;
        Ok(())
    }

    fn counters(&self, out: &mut dyn FnMut(&'static str, u64)) {
        let c = &self.counters;
        out("waypoints_received", c.waypoints_received);
        out("waypoints_no_row", c.waypoints_no_row);
        out("waypoints_superseded", c.waypoints_superseded);
        out("plans_published", c.plans_published);
        out("plans_from_vehicle", c.plans_from_vehicle);
        out("plans_jerk_snap_reset", c.plans_jerk_snap_reset);
        out("plans_failed", c.plans_failed);
        out("takeover_moved_to_now", c.takeover_moved_to_now);
        out("vehicle_rejected", c.vehicle_rejected);
        out("vehicle_speed_clamped", c.vehicle_speed_clamped);
        out("trajectory_restored", c.trajectory_restored);
        out("trajectory_rejected", c.trajectory_rejected);
    }
}
