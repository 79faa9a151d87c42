//! The waypoint stage in the in-process host, fed by a fake producer of `ClusteredBelief`,
//! `VehicleState` and `NeighborState` whose every message is a known function of time, so each
//! published `Waypoints` can be checked against the optimizer library called directly.

use ipc_types::{ClusteredBeliefTopic, NeighborStateTopic, StageKind, VehicleStateTopic, Waypoints, WaypointsTopic};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use runtime::memory::InProcess;
use runtime::{Context, Output, PortDeclarations, Stage, StageError};
use waypoint_optimizer::stage::{ComputeTimeModel, StageConfig, WaypointOptimizerStage};
use waypoint_optimizer::{ClusterBelief, Config, Teammate, WaypointOptimizer};

const MS: u64 = 1_000_000;
/// The producer's event period.
const PERIOD_NS: u64 = 100 * MS;
/// First clustered belief, and their period.
const BELIEF_START_NS: u64 = 300 * MS;
const BELIEF_PERIOD_NS: u64 = 500 * MS;
const OWN: u32 = 2;

#[derive(Clone)]
struct Scenario {
    /// Beliefs published at all.
    beliefs: bool,
    /// When the own vehicle state starts (None: never).
    own_start_ns: Option<u64>,
    /// Teammates and when each falls silent.
    mates: Vec<(u32, u64)>,
}

fn own_position(t_ns: u64) -> [f64; 3] {
    [5.0 + 0.5 * t_ns as f64 * 1e-9, 5.0, 2.0]
}

fn mate_position(agent: u32, t_ns: u64) -> [f64; 3] {
    [10.0 * agent as f64, 40.0 - 0.3 * t_ns as f64 * 1e-9, 2.5]
}

fn belief(index: u64) -> ClusterBelief {
    let mut rng = ChaCha8Rng::seed_from_u64(1000 + index);
    let n = 20;
    let centroids = (0..n)
        .map(|_| {
            [
                rng.gen_range(5.0..45.0),
                rng.gen_range(5.0..45.0),
                rng.gen_range(1.0..4.0),
                rng.gen_range(50.0..800.0),
                rng.gen_range(0.5..4.0),
                rng.gen_range(0.0..std::f64::consts::TAU),
                rng.gen_range(0.2..2.0),
                rng.gen_range(0.5..5.0),
            ]
        })
        .collect();
    let weights: Vec<f64> = (0..n).map(|_| rng.gen_range(0.05..1.0)).collect();
    let total: f64 = weights.iter().sum();
    ClusterBelief { centroids, weights: weights.iter().map(|w| w / total).collect() }
}

/// The belief index published at `t`, if any.
fn belief_at(t_ns: u64) -> Option<u64> {
    (t_ns >= BELIEF_START_NS && (t_ns - BELIEF_START_NS).is_multiple_of(BELIEF_PERIOD_NS))
        .then(|| (t_ns - BELIEF_START_NS) / BELIEF_PERIOD_NS)
}

fn belief_origin_ns(t_ns: u64) -> u64 {
    t_ns - 50 * MS
}

struct Producer {
    scenario: Scenario,
    belief_out: Output<ClusteredBeliefTopic>,
    vehicle_out: Output<VehicleStateTopic>,
    neighbor_out: Output<NeighborStateTopic>,
    next_ns: u64,
    seq: u64,
}

impl Stage for Producer {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        while self.next_ns <= ctx.now_ns() {
            let t = self.next_ns;
            self.seq += 1;
            let seq = self.seq;
            if self.scenario.own_start_ns.is_some_and(|s| t >= s) {
                ctx.publish(self.vehicle_out, |m| {
                    m.header.agent = OWN;
                    m.header.seq = seq;
                    m.header.stamp_ns = t;
                    m.header.origin_ns = t;
                    m.position_m = own_position(t);
                    m.attitude_wxyz = [1.0, 0.0, 0.0, 0.0];
                })?;
            }
            for &(agent, silent_ns) in &self.scenario.mates {
                if t <= silent_ns {
                    ctx.publish(self.neighbor_out, |m| {
                        m.header.agent = agent;
                        m.header.seq = seq;
                        m.header.stamp_ns = t;
                        m.header.origin_ns = t;
                        m.position_m = mate_position(agent, t);
                    })?;
                }
            }
            if let Some(k) = belief_at(t).filter(|_| self.scenario.beliefs) {
                let b = belief(k);
                ctx.publish(self.belief_out, |m| {
                    m.header.agent = OWN;
                    m.header.seq = k + 1;
                    m.header.stamp_ns = t;
                    m.header.origin_ns = belief_origin_ns(t);
                    m.cluster_count = b.len() as u32;
                    for (i, (c, w)) in b.centroids.iter().zip(&b.weights).enumerate() {
                        m.centroids[i] = *c;
                        m.weights[i] = *w;
                    }
                })?;
            }
            self.next_ns += PERIOD_NS;
        }
        Ok(())
    }
    fn next_wakeup_ns(&self) -> Option<u64> {
        Some(self.next_ns)
    }
}

/// The scenario's timings are written for f_p = 1 Hz (the default is 0.5 Hz): a plan each
/// second, and a teammate timeout of one period.
fn stage_config() -> StageConfig {
    StageConfig {
        optimizer: Config { teammate_timeout_s: 1.0, replanning_rate_hz: 1.0, ..Config::default() },
        compute_time_model: ComputeTimeModel::FixedS(0.05),
    }
}

struct Run {
    waypoints: Vec<Waypoints>,
    counters: Vec<(&'static str, u64)>,
    next_wakeup_ns: Option<u64>,
}

fn run(scenario: &Scenario, config: StageConfig, end_ns: u64) -> Run {
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let producer = Producer {
        scenario: scenario.clone(),
        belief_out: ports.output::<ClusteredBeliefTopic>(OWN),
        vehicle_out: ports.output::<VehicleStateTopic>(OWN),
        neighbor_out: ports.output::<NeighborStateTopic>(OWN),
        next_ns: PERIOD_NS,
        seq: 0,
    };
    host.add(Box::new(producer), ports, 0);
    let mut ports = PortDeclarations::new();
    let stage = WaypointOptimizerStage::new(config, OWN, &mut ports).unwrap();
    host.add(Box::new(stage), ports, 0);
    let mut probe = host.probe::<WaypointsTopic>(OWN);
    host.run(0, end_ns, 1_000 * MS, |_, _| true).unwrap();
    let mut waypoints = Vec::new();
    probe.drain(|m| waypoints.push(*m));
    let stage = host.stages().nth(1).unwrap();
    let mut counters = Vec::new();
    stage.counters(&mut |name, value| counters.push((name, value)));
    Run { waypoints, counters, next_wakeup_ns: stage.next_wakeup_ns() }
}

fn counter(run: &Run, name: &str) -> u64 {
    run.counters.iter().find(|(n, _)| *n == name).map_or(u64::MAX, |(_, v)| *v)
}

/// What the stage must have planned at `t_p`: every producer message of a tick is visible from
/// the next tick on (ticks fall on the producer's 100 ms grid), so the stage knows the messages
/// stamped up to `t_p − 100 ms`.
fn reference_plan(scenario: &Scenario, t_p: u64) -> (waypoint_optimizer::Plan, u64) {
    let seen = t_p - PERIOD_NS;
    let config = Config { max_time_s: 0.0, ..stage_config().optimizer };
    let optimizer = WaypointOptimizer::new(config).unwrap();
    let mates: Vec<Teammate> = scenario
        .mates
        .iter()
        .map(|&(agent, silent)| {
            let heard = seen.min(silent / PERIOD_NS * PERIOD_NS);
            Teammate { agent, position: mate_position(agent, heard), heard_ns: heard }
        })
        .collect();
    let team = optimizer.select_team((OWN, own_position(seen)), &mates, t_p);
    let last_belief_ns = BELIEF_START_NS + (seen - BELIEF_START_NS) / BELIEF_PERIOD_NS * BELIEF_PERIOD_NS;
    let plan = optimizer.plan(&belief(belief_at(last_belief_ns).unwrap()), &team, OWN).unwrap();
    (plan, belief_origin_ns(last_belief_ns))
}

fn full_scenario() -> Scenario {
    // teammate 3 falls silent at 2.0 s; with a 1 s timeout it leaves the team after 3.0 s
    Scenario { beliefs: true, own_start_ns: Some(1_200 * MS), mates: vec![(1, u64::MAX), (3, 2_000 * MS)] }
}

#[test]
fn waypoints_at_f_p_for_the_team_match_the_optimizer() {
    let scenario = full_scenario();
    let config = stage_config();
    let result = run(&scenario, config.clone(), 4_500 * MS);
    // no plan before the own position is known (visible from 1.3 s), then one per 1/f_p = 1 s
    let stamps: Vec<u64> = result.waypoints.iter().map(|w| w.header.stamp_ns).collect();
    assert_eq!(stamps, vec![1_300 * MS, 2_300 * MS, 3_300 * MS, 4_300 * MS]);
    assert_eq!(result.next_wakeup_ns, Some(5_300 * MS));
    assert_eq!(counter(&result, "plans_published"), 4);
    assert_eq!(counter(&result, "plan_failures"), 0);
    assert_eq!(counter(&result, "team_size"), 2);
    let (lo, hi) = (config.optimizer.area_min_m, config.optimizer.area_max_m);
    let expected_agents: [&[u32]; 4] = [&[1, 2, 3], &[1, 2, 3], &[1, 2], &[1, 2]];
    for (i, w) in result.waypoints.iter().enumerate() {
        let t_p = w.header.stamp_ns;
        assert_eq!(w.header.agent, OWN);
        assert_eq!(w.header.seq, i as u64 + 1);
        assert_eq!(w.compute_time_ns, 50 * MS);
        let rows = w.agent_count as usize;
        assert_eq!(&w.agents[..rows], expected_agents[i], "team at {t_p}");
        assert!(w.agents[rows..].iter().all(|&a| a == 0));
        assert_eq!(w.horizon as usize, config.optimizer.horizon_steps);
        for row in &w.positions_m[..rows] {
            for wp in &row[..w.horizon as usize] {
                assert!(wp[0] >= lo[0] && wp[0] <= hi[0] && wp[1] >= lo[1] && wp[1] <= hi[1], "{wp:?}");
                assert!(wp[2] >= config.optimizer.altitude_min_m && wp[2] <= config.optimizer.altitude_max_m);
            }
            assert!(row[w.horizon as usize..].iter().all(|wp| *wp == [0.0; 3]));
        }
        assert!(w.positions_m[rows..].iter().flatten().all(|wp| *wp == [0.0; 3]));
        // the adapter converts exactly: same rows as the library given the same inputs
        let (plan, origin_ns) = reference_plan(&scenario, t_p);
        assert_eq!(w.header.origin_ns, origin_ns, "origin at {t_p}");
        assert_eq!(plan.agents, &w.agents[..rows]);
        for (r, row) in plan.waypoints.iter().enumerate() {
            assert_eq!(row.as_slice(), &w.positions_m[r][..row.len()], "row {r} at {t_p}");
        }
        assert_eq!(w.objective, plan.objective);
        assert_eq!(w.mutual_information, plan.mutual_information_nats);
        assert!(w.mutual_information > 0.0 && w.objective.is_finite());
    }
}

#[test]
fn modelled_mode_is_deterministic_across_runs_and_thread_counts() {
    let scenario = full_scenario();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let bytes = |r: Run| r.waypoints.iter().map(|w| ipc_types::as_bytes(w).to_vec()).collect::<Vec<_>>();
    let a = one.install(|| bytes(run(&scenario, stage_config(), 3_500 * MS)));
    let b = two.install(|| bytes(run(&scenario, stage_config(), 3_500 * MS)));
    assert_eq!(a.len(), 3);
    assert!(a == b, "two runs differ");
}

#[test]
fn nothing_is_published_without_a_belief_or_an_own_position() {
    let no_belief = Scenario { beliefs: false, ..full_scenario() };
    let r = run(&no_belief, stage_config(), 3_000 * MS);
    assert!(r.waypoints.is_empty());
    assert_eq!(r.next_wakeup_ns, None);
    let no_position = Scenario { own_start_ns: None, ..full_scenario() };
    let r = run(&no_position, stage_config(), 3_000 * MS);
    assert!(r.waypoints.is_empty());
    assert_eq!(r.next_wakeup_ns, None);
    assert!(counter(&r, "beliefs_received") >= 5);
}

#[test]
fn measured_mode_reports_the_solve_duration() {
    let config = StageConfig { compute_time_model: ComputeTimeModel::Measured, ..stage_config() };
    let r = run(&full_scenario(), config, 2_500 * MS);
    assert_eq!(r.waypoints.len(), 2);
    for w in &r.waypoints {
        // a real duration: positive, and far below a replanning period on this problem
        assert!(w.compute_time_ns > 0 && w.compute_time_ns < 1_000 * MS, "{}", w.compute_time_ns);
    }
}
