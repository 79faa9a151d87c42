//! Two gateway stages in the in-process host, joined by an in-memory link: each robot's own
//! measurements, states and MLEs arrive at the other as team messages, with the measuring
//! agent's id and sequence numbers, and the counters add up.

use ipc_types::{
    MeasurementTopic, MleInTopic, MleOutTopic, NeighborStateTopic, StageKind, TeamMeasurementTopic, VehicleStateTopic,
    MEASUREMENT_COMPENSATED,
};
use radio_gateway::stage::RadioGatewayStage;
use radio_gateway::Config;
use runtime::memory::InProcess;
use runtime::{Context, Output, PortDeclarations, Stage, StageError};

const MS: u64 = 1_000_000;
const S: u64 = 1_000_000_000;
const KEY: &[u8] = b"in-process test team key 32 byte";
const END_OF_INPUT_NS: u64 = 20 * S;

/// Publishes, for agents 0 and 1 until 20 s: states at 50 Hz, MOX measurements at 2 Hz, MPS at
/// 0.5 Hz (time-derived seq like sensor_ingest), MLEs at 1 Hz.
struct Robots {
    states: [Output<VehicleStateTopic>; 2],
    measurements: [Output<MeasurementTopic>; 2],
    mles: [Output<MleOutTopic>; 2],
    next_ns: u64,
}

impl Stage for Robots {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        while self.next_ns <= now && self.next_ns <= END_OF_INPUT_NS {
            let t = self.next_ns;
            for agent in 0..2u32 {
                let a = agent as usize;
                let x = t as f64 * 1e-9 + 10.0 * agent as f64;
                ctx.publish(self.states[a], |m| {
                    m.header.agent = agent;
                    m.header.seq = t / (20 * MS);
                    m.header.stamp_ns = t;
                    m.position_m = [x, 1.0, 2.0];
                    m.velocity_m_s = [1.0, 0.0, 0.0];
                })?;
                for (period, kind, rate) in [(500 * MS, 1u32, 2.0), (2 * S, 2, 0.5)] {
                    if t > 0 && t.is_multiple_of(period) {
                        ctx.publish(self.measurements[a], |m| {
                            m.header.agent = agent;
                            m.header.seq = t / (10 * MS) + u64::from(kind);
                            m.header.stamp_ns = t;
                            m.header.origin_ns = t;
                            m.sensor_kind = kind;
                            m.flags = MEASUREMENT_COMPENSATED;
                            m.position_m = [x, 1.0, 2.0];
                            m.value = x * 0.25;
                            m.raw_value = x * 0.125;
                            m.sample_rate_hz = rate;
                        })?;
                    }
                }
                if t > 0 && t.is_multiple_of(S) {
                    ctx.publish(self.mles[a], |m| {
                        m.header.agent = agent;
                        m.header.seq = t / S;
                        m.header.stamp_ns = t;
                        m.particle = [x, 2.0, 3.0, 4.0, 5.0, 0.5, 1.0, 100.0];
                    })?;
                }
            }
            self.next_ns += 20 * MS;
        }
        Ok(())
    }
    fn next_wakeup_ns(&self) -> Option<u64> {
        (self.next_ns <= END_OF_INPUT_NS).then_some(self.next_ns)
    }
}

fn robots(ports: &mut PortDeclarations) -> Robots {
    Robots {
        states: [ports.output::<VehicleStateTopic>(0), ports.output::<VehicleStateTopic>(1)],
        measurements: [ports.output::<MeasurementTopic>(0), ports.output::<MeasurementTopic>(1)],
        mles: [ports.output::<MleOutTopic>(0), ports.output::<MleOutTopic>(1)],
        next_ns: 0,
    }
}

#[test]
fn two_gateways_exchange_measurements_states_and_mles() {
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let producer = robots(&mut ports);
    host.add(Box::new(producer), ports, 0);
    let (link_a, link_b) = runtime::link::memory_pair();
    for (agent, link) in [(0u32, link_a), (1u32, link_b)] {
        let mut ports = PortDeclarations::new();
        let stage = RadioGatewayStage::new_with_link(Config::default(), agent, KEY, &mut ports, Box::new(link)).unwrap();
        host.add(Box::new(stage), ports, 0);
    }
    let mut team = [host.probe::<TeamMeasurementTopic>(0), host.probe::<TeamMeasurementTopic>(1)];
    let mut neighbours = [host.probe::<NeighborStateTopic>(0), host.probe::<NeighborStateTopic>(1)];
    let mut mle_in = [host.probe::<MleInTopic>(0), host.probe::<MleInTopic>(1)];
    let mut own = [host.probe::<MeasurementTopic>(0), host.probe::<MeasurementTopic>(1)];
    // 20 s of input, then 5 s for the queues to drain; time advances on the stages' timers
    let mut ticks = 0u64;
    host.run(0, 25 * S, 100 * MS, |_, _| {
        ticks += 1;
        true
    })
    .unwrap();

    for receiver in 0..2usize {
        let sender = 1 - receiver;
        let mut sent = Vec::new();
        own[sender].drain(|m| sent.push(*m));
        let mut got = Vec::new();
        team[receiver].drain(|m| got.push(*m));
        // 40 MOX + 10 MPS per robot, every one delivered once
        assert_eq!(sent.len(), 50);
        assert_eq!(got.len(), sent.len(), "receiver {receiver}");
        for (s, g) in sent.iter().zip(&got) {
            assert_eq!(g.header.agent, sender as u32, "the teammate that measured");
            assert_eq!(g.header.seq, s.header.seq, "the teammate's sequence number");
            assert_eq!(g.header.stamp_ns, s.header.stamp_ns);
            assert_eq!(g.header.origin_ns, s.header.stamp_ns);
            assert_eq!((g.sensor_kind, g.flags, g.sample_rate_hz), (s.sensor_kind, s.flags, s.sample_rate_hz));
            // f32 on the wire
            assert_eq!(g.value, f64::from(s.value as f32));
            assert_eq!(g.raw_value, f64::from(s.raw_value as f32));
            assert_eq!(g.position_m.map(|v| v as f32), s.position_m.map(|v| v as f32));
        }
        let mut states = Vec::new();
        neighbours[receiver].drain(|m| states.push(*m));
        // 5 Hz for 20 s (the first one at t = 0)
        assert!((95..=101).contains(&states.len()), "{} neighbour states", states.len());
        for w in states.windows(2) {
            assert!(w[1].header.seq > w[0].header.seq);
            assert!(w[1].header.stamp_ns - w[0].header.stamp_ns >= 200 * MS);
        }
        for s in &states {
            assert_eq!(s.header.agent, sender as u32);
            let x = s.header.stamp_ns as f64 * 1e-9 + 10.0 * sender as f64;
            assert_eq!(s.position_m[0], f64::from(x as f32));
            assert_eq!(s.velocity_m_s, [1.0, 0.0, 0.0]);
        }
        let mut mles = Vec::new();
        mle_in[receiver].drain(|m| mles.push(*m));
        assert_eq!(mles.len(), 20, "one MLE a second");
        assert!(mles.iter().all(|m| m.header.agent == sender as u32 && m.particle[7] == 100.0));
    }
    // nothing lost on a memory link: every frame sent was accepted by the other side
    let counters: Vec<(u64, u64, u64)> = host
        .stages()
        .skip(1)
        .map(|s| {
            let mut c = std::collections::BTreeMap::new();
            s.counters(&mut |n, v| {
                c.insert(n, v);
            });
            (c["frames_sent"], c["frames_accepted"], c["frames_rejected"])
        })
        .collect();
    assert_eq!(counters[0].0, counters[1].1);
    assert_eq!(counters[1].0, counters[0].1);
    assert_eq!((counters[0].2, counters[1].2), (0, 0));
    // the gateways' timers, not a fixed tick, drove time: far fewer ticks than 1 ms steps
    assert!(ticks < 25_000, "{ticks} ticks");
}

#[test]
fn a_wrong_team_key_delivers_nothing() {
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    host.add(Box::new(robots(&mut ports)), ports, 0);
    let (link_a, link_b) = runtime::link::memory_pair();
    for (agent, link, key) in [(0u32, link_a, KEY), (1u32, link_b, &b"another key, not the team's 32 b"[..])] {
        let mut ports = PortDeclarations::new();
        let stage = RadioGatewayStage::new_with_link(Config::default(), agent, key, &mut ports, Box::new(link)).unwrap();
        host.add(Box::new(stage), ports, 0);
    }
    let mut team = host.probe::<TeamMeasurementTopic>(1);
    let mut neighbours = host.probe::<NeighborStateTopic>(1);
    host.run(0, 5 * S, 100 * MS, |_, _| true).unwrap();
    let mut n = 0;
    team.drain(|_| n += 1);
    neighbours.drain(|_| n += 1);
    assert_eq!(n, 0);
    let mut rejected = 0;
    host.stages().nth(2).unwrap().counters(&mut |name, v| {
        if name == "rejected_bad_tag" {
            rejected = v;
        }
    });
    assert!(rejected > 20, "{rejected} frames rejected for their tag");
}
