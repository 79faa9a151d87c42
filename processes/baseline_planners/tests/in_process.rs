//! Both baseline stages in the in-process host, closed in a loop with a fake vehicle that flies
//! at constant speed toward the first waypoint of the newest `Waypoints` and publishes its
//! `VehicleState` every 100 ms; for the clustering stage a fake estimator/radio publishes a
//! known clustered belief, the wind estimate, a teammate and measurements.

use baseline_planners::stage::{ClusteringStage, RasterStage};
use baseline_planners::{clustering, raster};
use ipc_types::{
    ClusteredBeliefTopic, EstimateTopic, MeasurementTopic, NeighborStateTopic, StageKind, VehicleStateTopic, Waypoints, WaypointsTopic,
};
use runtime::memory::InProcess;
use runtime::{Context, Input, Output, PortDeclarations, Stage, StageError};

const MS: u64 = 1_000_000;
const S: u64 = 1_000 * MS;
const TICK_NS: u64 = 100 * MS;
const SPEED_M_S: f64 = 3.0;

/// Flies toward the first waypoint of its robot's row.
struct FakeVehicle {
    agent: u32,
    position: [f64; 3],
    target: Option<[f64; 3]>,
    waypoints_in: Input<WaypointsTopic>,
    state_out: Output<VehicleStateTopic>,
    next_ns: u64,
    seq: u64,
}

impl FakeVehicle {
    fn new(agent: u32, position: [f64; 3], ports: &mut PortDeclarations) -> Self {
        Self {
            agent,
            position,
            target: None,
            waypoints_in: ports.input::<WaypointsTopic>(agent),
            state_out: ports.output::<VehicleStateTopic>(agent),
            next_ns: 0,
            seq: 0,
        }
    }
}

fn own_row(m: &Waypoints, agent: u32) -> Option<Vec<[f64; 3]>> {
    let rows = m.agent_count as usize;
    let row = m.agents.iter().take(rows).position(|&a| a == agent)?;
    Some(m.positions_m[row].iter().take(m.horizon as usize).copied().collect())
}

impl Stage for FakeVehicle {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let (agent, target) = (self.agent, &mut self.target);
        ctx.take(self.waypoints_in, |m| {
            if let Some(row) = own_row(m, agent) {
                *target = row.first().copied();
            }
        });
        while self.next_ns <= ctx.now_ns() {
            if let Some(t) = self.target {
                let d = [t[0] - self.position[0], t[1] - self.position[1], t[2] - self.position[2]];
                let length = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                let step = (SPEED_M_S * TICK_NS as f64 * 1e-9).min(length);
                if length > 0.0 {
                    for (p, d) in self.position.iter_mut().zip(d) {
                        *p += d / length * step;
                    }
                }
            }
            self.seq += 1;
            let (seq, t, position) = (self.seq, self.next_ns, self.position);
            ctx.publish(self.state_out, |m| {
                m.header.agent = agent;
                m.header.seq = seq;
                m.header.stamp_ns = t;
                m.header.origin_ns = t;
                m.position_m = position;
                m.attitude_wxyz = [1.0, 0.0, 0.0, 0.0];
            })?;
            self.next_ns += TICK_NS;
        }
        Ok(())
    }
    fn next_wakeup_ns(&self) -> Option<u64> {
        Some(self.next_ns)
    }
}

fn run(host: &mut InProcess, end_ns: u64, mut each: impl FnMut(&mut InProcess, u64)) {
    let mut t = 0;
    while t <= end_ns {
        host.tick(t).unwrap();
        each(host, t);
        t += TICK_NS;
    }
}

#[test]
fn raster_robot_scans_its_strip_lane_by_lane() {
    let agent = 1;
    let config = raster::Config { team_size: 2, robot_index: 1, ..raster::Config::default() };
    let lanes = config.lanes(1);
    let (sw, ne) = config.strip(1);
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let vehicle = FakeVehicle::new(agent, [26.0, 2.0, 0.0], &mut ports);
    host.add(Box::new(vehicle), ports, 0);
    let mut ports = PortDeclarations::new();
    let stage = RasterStage::new(config.clone(), agent, &mut ports).unwrap();
    host.add(Box::new(stage), ports, 0);
    let mut states = host.probe::<VehicleStateTopic>(agent);
    let mut plans = host.probe::<WaypointsTopic>(agent);
    let mut track = Vec::new();
    let mut messages = Vec::new();
    run(&mut host, 250 * S, |_, _| {
        states.drain(|m| track.push(m.position_m));
        plans.drain(|m| messages.push(*m));
    });
    // one message a second, own row only, 5 waypoints at the altitude
    assert!((249..=251).contains(&messages.len()), "{}", messages.len());
    for (i, m) in messages.iter().enumerate() {
        assert_eq!(m.header.seq, i as u64 + 1);
        assert_eq!((m.agent_count, m.agents[0], m.horizon, m.compute_time_ns), (1, agent, 5, 0));
        // the first vehicle state (t = 0) is seen at the next tick
        assert_eq!(m.header.stamp_ns, 100 * MS + i as u64 * S);
    }
    // after reaching the first lane the robot stays in its strip and on the lanes' altitude
    let first = track.iter().position(|p| (p[0] - lanes[0].0[0]).abs() < 0.1 && (p[2] - 2.0).abs() < 1e-6).unwrap();
    for p in &track[first..] {
        assert!(p[0] >= sw[0] - 1e-9 && p[0] <= ne[0] + 1e-9, "{p:?} outside the strip {sw:?}..{ne:?}");
        assert!((p[2] - 2.0).abs() < 1e-6);
    }
    // 8 passes × 48 m + turns ≈ 406 m at 3 m/s: the whole strip is scanned within 250 s, each
    // lane flown from end to end
    for (a, b) in &lanes {
        let on_lane: Vec<&[f64; 3]> = track.iter().filter(|p| (p[0] - a[0]).abs() < 0.3).collect();
        let (lo, hi) = on_lane.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p[1]), hi.max(p[1])));
        assert!(lo <= a[1].min(b[1]) + 1.5 && hi >= a[1].max(b[1]) - 1.5, "lane x = {}: y {lo}..{hi}", a[0]);
    }
    let counters = collect_counters(&host, 1);
    assert!(counters["vertices_reached"] >= 16, "{counters:?}");
}

fn collect_counters(host: &InProcess, index: usize) -> std::collections::BTreeMap<&'static str, u64> {
    let mut out = std::collections::BTreeMap::new();
    if let Some(stage) = host.stages().nth(index) {
        stage.counters(&mut |name, value| {
            out.insert(name, value);
        });
    }
    out
}

/// The fake estimator and radio: a two-blob clustered belief every second, the wind estimate
/// (θ = −90°, blowing south), teammate 4's position near the north-east blob, and own
/// measurements: clean air except a detection burst between 40 s and 44 s.
struct FakeWorld {
    agent: u32,
    belief_out: Output<ClusteredBeliefTopic>,
    estimate_out: Output<EstimateTopic>,
    neighbor_out: Output<NeighborStateTopic>,
    measurement_out: Output<MeasurementTopic>,
    vehicle_in: Input<VehicleStateTopic>,
    position: [f64; 3],
    next_ns: u64,
    seq: u64,
}

impl Stage for FakeWorld {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        if let Some(v) = ctx.take_latest(self.vehicle_in) {
            self.position = v.position_m;
        }
        while self.next_ns <= ctx.now_ns() {
            let (t, agent, position) = (self.next_ns, self.agent, self.position);
            self.seq += 1;
            let seq = self.seq;
            if t % S == 0 {
                ctx.publish(self.belief_out, |m| {
                    m.header.agent = agent;
                    m.header.seq = seq;
                    m.header.stamp_ns = t;
                    m.header.origin_ns = t.saturating_sub(50 * MS);
                    m.cluster_count = 20;
                    for i in 0..10 {
                        m.centroids[2 * i] = [10.0 + 0.1 * i as f64, 10.0, 2.0, 100.0, 2.0, 0.0, 1.0, 1.0];
                        m.weights[2 * i] = 0.06;
                        m.centroids[2 * i + 1] = [40.0, 40.0 + 0.1 * i as f64, 2.0, 100.0, 2.0, 0.0, 1.0, 1.0];
                        m.weights[2 * i + 1] = 0.04;
                    }
                })?;
                ctx.publish(self.estimate_out, |m| {
                    m.header.agent = agent;
                    m.header.seq = seq;
                    m.header.stamp_ns = t;
                    m.mean[5] = -std::f64::consts::FRAC_PI_2;
                })?;
                ctx.publish(self.neighbor_out, |m| {
                    m.header.agent = 4;
                    m.header.seq = seq;
                    m.header.stamp_ns = t;
                    m.position_m = [38.0, 36.0, 2.0];
                })?;
            }
            if t % (500 * MS) == 0 {
                let value = if (40 * S..=44 * S).contains(&t) { 3.0 } else { 0.1 };
                ctx.publish(self.measurement_out, |m| {
                    m.header.agent = agent;
                    m.header.seq = seq;
                    m.header.stamp_ns = t;
                    m.position_m = position;
                    m.value = value;
                    m.raw_value = value;
                    m.sample_rate_hz = 2.0;
                })?;
            }
            self.next_ns += TICK_NS;
        }
        Ok(())
    }
    fn next_wakeup_ns(&self) -> Option<u64> {
        Some(self.next_ns)
    }
}

#[test]
fn clustering_robot_goes_to_its_cluster_searches_surges_upwind_and_casts() {
    let agent = 1;
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let world = FakeWorld {
        agent,
        belief_out: ports.output::<ClusteredBeliefTopic>(agent),
        estimate_out: ports.output::<EstimateTopic>(agent),
        neighbor_out: ports.output::<NeighborStateTopic>(agent),
        measurement_out: ports.output::<MeasurementTopic>(agent),
        vehicle_in: ports.input::<VehicleStateTopic>(agent),
        position: [0.0; 3],
        next_ns: 0,
        seq: 0,
    };
    host.add(Box::new(world), ports, 0);
    let mut ports = PortDeclarations::new();
    host.add(Box::new(FakeVehicle::new(agent, [30.0, 30.0, 0.0], &mut ports)), ports, 0);
    let mut ports = PortDeclarations::new();
    let stage = ClusteringStage::new(clustering::Config::default(), agent, &mut ports).unwrap();
    host.add(Box::new(stage), ports, 0);
    let mut states = host.probe::<VehicleStateTopic>(agent);
    let mut plans = host.probe::<WaypointsTopic>(agent);
    let mut track: Vec<(u64, [f64; 3])> = Vec::new();
    let mut messages = Vec::new();
    run(&mut host, 70 * S, |_, _| {
        states.drain(|m| track.push((m.header.stamp_ns, m.position_m)));
        plans.drain(|m| messages.push(*m));
    });
    let at = |t: u64| track.iter().find(|(s, _)| *s == t).map(|(_, p)| *p).unwrap();
    // robot 1 starts nearer the north-east blob, but teammate 4 is nearer still: the total
    // distance is least with robot 1 on the south-west blob (≈ 10.45, 10)
    let p = at(38 * S);
    assert!(((p[0] - 10.45).powi(2) + (p[1] - 10.0).powi(2)).sqrt() < 22.0, "{p:?}");
    let p20 = at(12 * S);
    assert!(p20[0] < 26.0 && p20[1] < 26.0, "heading south-west: {p20:?}");
    let c = collect_counters(&host, 2);
    assert!(c["searches"] >= 1, "{c:?}");
    // the detections from 40 s: a surge upwind (north, +y) from where it was
    let (y40, y45) = (at(40 * S)[1], at(45 * S)[1]);
    assert!(y45 - y40 > 8.0, "surge north: {y40} → {y45}");
    assert!((at(45 * S)[0] - at(40 * S)[0]).abs() < 1.0);
    // lost after 44 + 5 s: back to where it was last detected, then a crosswind cast (east-west)
    let anchor = at(44 * S);
    let casting: Vec<[f64; 3]> = track.iter().filter(|(t, _)| (58 * S..=70 * S).contains(t)).map(|(_, p)| *p).collect();
    let (west, east) = casting.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p[0]), hi.max(p[0])));
    assert!(east - west > 6.0, "cast x {west}..{east}");
    assert!(casting.iter().all(|p| (p[1] - anchor[1]).abs() < 2.0), "cast about y = {}", anchor[1]);
    assert_eq!((c["surges"], c["casts"]), (1, 1), "{c:?}");
    assert_eq!(c["detections"], 9, "{c:?}");
    assert!(c["reassignments"] >= 7, "every 10 s: {c:?}");
    // origin stamps come from the clustered belief
    let last = messages.last().unwrap();
    assert_eq!(last.header.origin_ns % S, 950 * MS);
    assert_eq!(last.agent_count, 1);
}

#[test]
fn same_inputs_same_waypoints() {
    let run_once = || {
        let mut host = InProcess::new();
        let mut ports = PortDeclarations::new();
        host.add(Box::new(FakeVehicle::new(0, [2.0, 2.0, 0.0], &mut ports)), ports, 0);
        let mut ports = PortDeclarations::new();
        host.add(Box::new(RasterStage::new(raster::Config::default(), 0, &mut ports).unwrap()), ports, 0);
        let mut plans = host.probe::<WaypointsTopic>(0);
        let mut out = Vec::new();
        run(&mut host, 30 * S, |_, _| plans.drain(|m| out.push(m.positions_m[0])));
        out
    };
    assert_eq!(run_once(), run_once());
}
