//! The stage in-process (`runtime::memory::InProcess`) against a scripted producer of
//! `VehicleState` and `Waypoints`: successive trajectories join without a jump, the fallback and
//! failures are counted, nothing infeasible or non-finite is published.
#![allow(clippy::needless_range_loop)] // index loops over axes read clearer here

use ipc_types::{StageKind, TrajectoryTopic, VehicleStateTopic, WaypointsTopic, MAX_AGENTS, MAX_HORIZON};
use runtime::memory::InProcess;
use runtime::{Context, Output, PortDeclarations, Stage, StageError};
use trajectory_planner::stage::TrajectoryPlannerStage;
use trajectory_planner::{Config, Segment, Trajectory};

const MS: u64 = 1_000_000;
const S: u64 = 1_000_000_000;
const AGENT: u32 = 3;

#[derive(Debug, Clone)]
enum Event {
    Vehicle {
        position_m: [f64; 3],
        velocity_m_s: [f64; 3],
    },
    /// Rows as (agent, waypoints); `stamp_ns` = planning start, plus its compute time.
    Waypoints {
        stamp_ns: u64,
        compute_time_ns: u64,
        rows: Vec<(u32, Vec<[f64; 3]>)>,
    },
    /// A trajectory message as found in the topic's history after a restart.
    Trajectory(Box<ipc_types::Trajectory>),
}

/// Publishes scripted events at their times.
struct Producer {
    script: Vec<(u64, Event)>,
    next: usize,
    vehicle_out: Output<VehicleStateTopic>,
    waypoints_out: Output<WaypointsTopic>,
    trajectory_out: Option<Output<TrajectoryTopic>>,
    seq: u64,
}

impl Producer {
    fn new(mut script: Vec<(u64, Event)>, ports: &mut PortDeclarations, with_trajectory: bool) -> Self {
        script.sort_by_key(|(t, _)| *t);
        Self {
            script,
            next: 0,
            vehicle_out: ports.output::<VehicleStateTopic>(AGENT),
            waypoints_out: ports.output::<WaypointsTopic>(AGENT),
            trajectory_out: with_trajectory.then(|| ports.output::<TrajectoryTopic>(AGENT)),
            seq: 0,
        }
    }
}

impl Stage for Producer {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        while let Some((t, event)) = self.script.get(self.next).cloned() {
            if t > now {
                break;
            }
            self.next += 1;
            self.seq += 1;
            let seq = self.seq;
            match event {
                Event::Vehicle { position_m, velocity_m_s } => ctx.publish(self.vehicle_out, |m| {
                    m.header.agent = AGENT;
                    m.header.seq = seq;
                    m.header.stamp_ns = t;
                    m.header.origin_ns = t;
                    m.position_m = position_m;
                    m.velocity_m_s = velocity_m_s;
                    m.attitude_wxyz = [1.0, 0.0, 0.0, 0.0];
                })?,
                Event::Waypoints { stamp_ns, compute_time_ns, rows } => ctx.publish(self.waypoints_out, |m| {
                    m.header.agent = AGENT;
                    m.header.seq = seq;
                    m.header.stamp_ns = stamp_ns;
                    m.header.origin_ns = stamp_ns / 2;
                    m.compute_time_ns = compute_time_ns;
                    m.agent_count = rows.len().min(MAX_AGENTS) as u32;
                    m.horizon = rows.first().map_or(0, |r| r.1.len().min(MAX_HORIZON)) as u32;
                    for (i, (agent, waypoints)) in rows.iter().enumerate().take(MAX_AGENTS) {
                        m.agents[i] = *agent;
                        for (k, w) in waypoints.iter().enumerate().take(MAX_HORIZON) {
                            m.positions_m[i][k] = *w;
                        }
                    }
                })?,
                Event::Trajectory(message) => {
                    if let Some(out) = self.trajectory_out {
                        ctx.publish(out, |m| *m = *message)?
                    }
                }
            }
        }
        Ok(())
    }
    fn next_wakeup_ns(&self) -> Option<u64> {
        self.script.get(self.next).map(|(t, _)| *t)
    }
}

/// The library trajectory of a message (as the controller will read it).
fn decode(m: &ipc_types::Trajectory) -> Trajectory {
    let n = m.coefficient_count as usize;
    let segments = (0..m.segment_count as usize)
        .map(|i| {
            let mut coefficients = [[0.0; 12]; 3];
            for axis in 0..3 {
                coefficients[axis][..n].copy_from_slice(&m.coefficients[i][axis][..n]);
            }
            Segment { duration_s: m.durations_s[i], coefficients }
        })
        .collect();
    Trajectory { segments, start_ns: m.start_ns }
}

fn counter(host: &InProcess, name: &str) -> u64 {
    let stage = host.stages().nth(1).expect("planner is the second stage");
    let mut value = None;
    stage.counters(&mut |n, v| {
        if n == name {
            value = Some(v)
        }
    });
    value.unwrap_or_else(|| panic!("no counter {name}"))
}

struct Run {
    /// (message, decoded, plans_jerk_snap_reset was incremented by this plan)
    published: Vec<(ipc_types::Trajectory, Trajectory, bool)>,
    host: InProcess,
}

fn run(script: Vec<(u64, Event)>, end_ns: u64, with_trajectory: bool) -> Run {
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let producer = Producer::new(script, &mut ports, with_trajectory);
    host.add(Box::new(producer), ports, 0);
    let mut ports = PortDeclarations::new();
    let planner = TrajectoryPlannerStage::new(Config::default(), AGENT, &mut ports).unwrap();
    host.add(Box::new(planner), ports, 0);
    let mut probe = host.probe::<TrajectoryTopic>(AGENT);
    let mut published = Vec::new();
    let mut resets_seen = 0;
    // the producer wakes the host at each event; 10 ms steps between (the controller's pace)
    host.run(0, end_ns, 10 * MS, |host, _now| {
        let resets = counter(host, "plans_jerk_snap_reset");
        let mut new = Vec::new();
        probe.drain(|m| new.push(*m));
        assert!(new.len() <= 1, "one plan per activation");
        for m in new {
            published.push((m, decode(&m), resets > resets_seen));
        }
        resets_seen = resets;
        true
    })
    .unwrap();
    Run { published, host }
}

/// Deterministic xorshift in [lo, hi).
fn uniform_source(mut seed: u64) -> impl FnMut(f64, f64) -> f64 {
    move |lo, hi| {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        lo + (hi - lo) * ((seed >> 11) as f64 / (1u64 << 53) as f64)
    }
}

/// Waypoints published when planning is done (`stamp + compute`), as in flight.
fn waypoints_event(stamp_ns: u64, compute_time_ns: u64, own: Vec<[f64; 3]>) -> (u64, Event) {
    waypoints_published_at(stamp_ns + compute_time_ns, stamp_ns, compute_time_ns, own)
}

fn waypoints_published_at(publish_ns: u64, stamp_ns: u64, compute_time_ns: u64, own: Vec<[f64; 3]>) -> (u64, Event) {
    // two other robots' rows around ours, so the row lookup matters
    let rows = vec![(1, vec![[99.0, 0.0, 0.0]; own.len()]), (AGENT, own.clone()), (7, vec![[-99.0, 0.0, 0.0]; own.len()])];
    (publish_ns, Event::Waypoints { stamp_ns, compute_time_ns, rows })
}

fn assert_feasible(t: &Trajectory, config: &Config) {
    let e = t.extrema(config.gravity_m_s2);
    assert!(trajectory_planner::within_planned_limits(config, &e), "{e:?}");
}

#[test]
fn successive_trajectories_join_without_a_jump() {
    let config = Config::default();
    let start = [2.0, -1.0, 3.0];
    let mut uniform = uniform_source(0x9E37_79B9_7F4A_7C15);
    let mut script = vec![(MS, Event::Vehicle { position_m: start, velocity_m_s: [0.0; 3] })];
    let replans = 14;
    let mut centre = start;
    let mut expected = Vec::new(); // (origin, stamp, compute, publish)
    for k in 0..replans {
        // a new plan every 2 s, published after a 0.25–0.6 s planning time (the waypoint
        // stage publishes when done: take-over = stamp + compute ≈ publish time)
        let stamp = 5 * MS + k * 2 * S;
        let compute = (uniform(0.25, 0.6) * 1e9) as u64;
        let own: Vec<[f64; 3]> = (0..3)
            .map(|_| {
                centre = [centre[0] + uniform(-8.0, 8.0), centre[1] + uniform(-8.0, 8.0), (centre[2] + uniform(-1.0, 1.0)).clamp(1.0, 6.0)];
                centre
            })
            .collect();
        // even plans are published when done (take-over already past: moved to now), odd ones
        // at once with a modelled compute time (take-over in the future: exactly stamp + compute)
        let publish = if k % 2 == 0 { stamp + compute } else { stamp + MS };
        expected.push((stamp / 2, stamp, compute, publish));
        script.push(waypoints_published_at(publish, stamp, compute, own));
    }
    let r = run(script, replans * 2 * S + 5 * S, false);
    let published = counter(&r.host, "plans_published");
    let failed = counter(&r.host, "plans_failed");
    let resets = counter(&r.host, "plans_jerk_snap_reset");
    eprintln!("published {published}, failed {failed}, jerk/snap resets {resets}");
    assert_eq!(published as usize, r.published.len());
    assert_eq!(published + failed, replans, "every waypoints message is planned or counted as failed");
    assert_eq!(counter(&r.host, "waypoints_received"), replans);
    assert_eq!(counter(&r.host, "plans_from_vehicle"), 1, "only the first plan starts from the vehicle");

    for (message, _, _) in &r.published {
        let &(_, stamp, compute, publish) = expected.iter().find(|e| e.0 == message.header.origin_ns).expect("origin propagated");
        assert_eq!(message.header.stamp_ns, message.start_ns);
        assert_eq!(message.header.agent, AGENT);
        if publish + 10 * MS < stamp + compute {
            assert_eq!(message.start_ns, stamp + compute, "take-over = stamp + compute time");
        } else {
            // seen on the first tick after publication, when stamp + compute is past
            assert!(message.start_ns > publish && message.start_ns <= publish + 10 * MS, "moved to now");
        }
    }
    let moved = expected.iter().filter(|e| e.3 >= e.1 + e.2).count() as u64;
    assert_eq!(counter(&r.host, "takeover_moved_to_now"), moved, "every plan published when done takes over now");
    let (first_message, first, _) = &r.published[0];
    assert_eq!(first_message.coefficient_count as usize, config.degree + 1);
    let p0 = first.evaluate(0.0, 0);
    assert!((0..3).all(|d| (p0[d] - start[d]).abs() < 1e-9), "{p0:?}");

    let mut checked_full = 0;
    for (i, pair) in r.published.windows(2).enumerate() {
        let ((_, old, _), (message, new, reset)) = (&pair[0], &pair[1]);
        assert_eq!(message.header.seq, i as u64 + 2);
        assert_feasible(new, &config);
        assert!(message.coefficients.iter().flatten().flatten().all(|c| c.is_finite()));
        let t0 = new.start_ns;
        assert!(t0 > old.start_ns && (t0 - old.start_ns) as f64 * 1e-9 < old.duration_s(), "replans take over a running trajectory");
        let orders = if *reset { 0..=2 } else { 0..=4 };
        for r in orders.clone() {
            let a = old.evaluate_at_ns(t0, r);
            let b = new.evaluate_at_ns(t0, r);
            for d in 0..3 {
                assert!((a[d] - b[d]).abs() < 1e-6, "plan {} derivative {r} axis {d}: {} vs {}", i + 1, a[d], b[d]);
            }
        }
        if *reset {
            // the fallback really dropped jerk/snap continuity (else it was not needed)
            let jerk = new.evaluate_at_ns(t0, 3);
            let snap = new.evaluate_at_ns(t0, 4);
            assert!(jerk.iter().chain(&snap).all(|v| v.abs() < 1e-6), "fallback starts with zero jerk and snap");
        } else {
            checked_full += 1;
        }
    }
    assert!(checked_full >= 3, "too few replans checked on all five derivatives");
    // without the transition segment that begins a moving-start replan this scenario would need
    // the jerk/snap fallback; with it every replan keeps derivatives 0–4 continuous (14 of 14)
    assert_eq!((resets, failed), (0, 0), "moving-start replans fell back or failed");
}

#[test]
fn waypoints_without_own_row_are_ignored_and_nan_never_published() {
    let vehicle = (MS, Event::Vehicle { position_m: [0.0, 0.0, 2.0], velocity_m_s: [0.0; 3] });
    let not_ours = (
        20 * MS,
        Event::Waypoints {
            stamp_ns: 10 * MS,
            compute_time_ns: 10 * MS,
            rows: vec![(1, vec![[5.0, 0.0, 2.0]]), (2, vec![[0.0, 5.0, 2.0]])],
        },
    );
    let nan = waypoints_event(100 * MS, 10 * MS, vec![[5.0, f64::NAN, 2.0]]);
    let r = run(vec![vehicle, not_ours, nan], S, false);
    assert!(r.published.is_empty());
    assert_eq!(counter(&r.host, "waypoints_received"), 2);
    assert_eq!(counter(&r.host, "waypoints_no_row"), 1);
    assert_eq!(counter(&r.host, "plans_failed"), 1);
}

#[test]
fn waypoints_wait_for_the_vehicle_state_and_a_past_takeover_moves_to_now() {
    // waypoints first (take-over 50 ms), vehicle state only at 300 ms: planned then, at now
    let wp = waypoints_event(40 * MS, 10 * MS, vec![[4.0, 3.0, 2.0], [8.0, 0.0, 2.0]]);
    let vehicle = (300 * MS, Event::Vehicle { position_m: [1.0, 1.0, 2.0], velocity_m_s: [0.0; 3] });
    let r = run(vec![wp, vehicle], S, false);
    assert_eq!(r.published.len(), 1);
    let (m, t, _) = &r.published[0];
    // the planner sees the vehicle state on the first tick after it was sent
    assert!(m.start_ns > 300 * MS && m.start_ns <= 310 * MS, "start {}", m.start_ns);
    assert_eq!(counter(&r.host, "takeover_moved_to_now"), 1);
    let p0 = t.evaluate(0.0, 0);
    assert!((0..3).all(|d| (p0[d] - [1.0, 1.0, 2.0][d]).abs() < 1e-9));
}

#[test]
fn a_restarted_planner_joins_the_trajectory_from_the_topic_history() {
    // first life: one plan
    let wp1 = waypoints_event(10 * MS, 200 * MS, vec![[6.0, 2.0, 2.0], [10.0, 8.0, 3.0]]);
    let vehicle = (MS, Event::Vehicle { position_m: [0.0, 0.0, 2.0], velocity_m_s: [0.0; 3] });
    let first_life = run(vec![vehicle.clone(), wp1], S, false);
    let (message, old, _) = first_life.published[0].clone();

    // second life: the history holds that trajectory; the vehicle state is stale (at the start
    // point) on purpose: the new plan must start from the trajectory, not from it
    let wp2 = waypoints_event(2 * S, 300 * MS, vec![[12.0, 0.0, 2.0]]);
    let history = (MS, Event::Trajectory(Box::new(message)));
    let second_life = run(vec![history, vehicle, wp2], 3 * S, true);
    assert_eq!(counter(&second_life.host, "trajectory_restored"), 1);
    // the probe sees the injected history message too, then the planner's
    assert_eq!(second_life.published.len(), 2);
    let (m2, new, reset) = &second_life.published[1];
    assert_eq!(m2.header.seq, message.header.seq + 1, "sequence continues");
    assert_eq!(counter(&second_life.host, "plans_from_vehicle"), 0);
    let t0 = new.start_ns;
    for r in if *reset { 0..=2 } else { 0..=4 } {
        let a = old.evaluate_at_ns(t0, r);
        let b = new.evaluate_at_ns(t0, r);
        assert!((0..3).all(|d| (a[d] - b[d]).abs() < 1e-6), "derivative {r}: {a:?} vs {b:?}");
    }
}
