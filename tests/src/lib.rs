//! Small test stages for the runtime's cross-process tests, and helpers to launch them.
//!
//! The graph: `source` (agent 1) publishes pings at seeded random intervals; `relay` (agent 2)
//! folds them into running sums; `sink` (agent 3) hashes everything it has seen from both and
//! publishes the hash; `sampling_sink` (agent 4) does the same but only samples the source's
//! pings, running when the relay's sums arrive. The sinks' output sequences depend on every
//! delivery and activation decision, so equal sequences across runs and hosts show the lockstep
//! semantics hold. Every test stage is event-driven: in lockstep it runs only for input or timer.
#![warn(missing_docs)]

use ipc_types::{Ping64Topic, PongTopic, StageKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use runtime::{Context, Input, Output, PortDeclarations, Stage, StageError};
use serde::Deserialize;

/// Config of the test stages (strict, like every stage's).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TestStageConfig {
    /// Seed of the source's interval draws.
    pub seed: u64,
    /// Largest interval between pings (ms).
    pub max_interval_ms: u64,
}

impl Default for TestStageConfig {
    fn default() -> Self {
        Self { seed: 7, max_interval_ms: 40 }
    }
}

/// Publishes a ping at random intervals.
pub struct Source {
    out: Output<Ping64Topic>,
    rng: ChaCha8Rng,
    next_ns: u64,
    seq: u64,
    max_interval_ns: u64,
}

impl Source {
    /// Declares its output on agent 1.
    pub fn new(config: &TestStageConfig, ports: &mut PortDeclarations) -> Self {
        Self {
            out: ports.output::<Ping64Topic>(1),
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            next_ns: 1_000_000,
            seq: 0,
            max_interval_ns: config.max_interval_ms.max(1) * 1_000_000,
        }
    }
}

impl Stage for Source {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        while self.next_ns <= now {
            self.seq += 1;
            let value = self.rng.gen::<u32>() as u64;
            let (seq, stamp) = (self.seq, self.next_ns);
            ctx.publish(self.out, |m| {
                m.header.agent = 1;
                m.header.seq = seq;
                m.header.stamp_ns = stamp;
                m.header.origin_ns = stamp;
                m.value = [value, seq, stamp];
            })?;
            self.next_ns += self.rng.gen_range(1_000_000..=self.max_interval_ns);
        }
        Ok(())
    }
    fn next_wakeup_ns(&self) -> Option<u64> {
        Some(self.next_ns)
    }
    fn needs_every_tick(&self) -> bool {
        false
    }
}

/// Folds pings into running sums.
pub struct Relay {
    input: Input<Ping64Topic>,
    out: Output<Ping64Topic>,
    sum: u64,
    seq: u64,
}

impl Relay {
    /// Declares input agent 1, output agent 2.
    pub fn new(ports: &mut PortDeclarations) -> Self {
        Self { input: ports.input::<Ping64Topic>(1), out: ports.output::<Ping64Topic>(2), sum: 0, seq: 0 }
    }
}

impl Stage for Relay {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let mut seen = Vec::new();
        ctx.take(self.input, |m| seen.push((m.value[0], m.header.origin_ns)));
        for (value, origin) in seen {
            self.sum = self.sum.wrapping_mul(31).wrapping_add(value);
            self.seq += 1;
            let (sum, seq, now) = (self.sum, self.seq, ctx.now_ns());
            ctx.publish(self.out, |m| {
                m.header.agent = 2;
                m.header.seq = seq;
                m.header.stamp_ns = now;
                m.header.origin_ns = origin;
                m.value = [sum, seq, now];
            })?;
        }
        Ok(())
    }
    fn needs_every_tick(&self) -> bool {
        false
    }
}

/// Hashes everything seen from source and relay; publishes the hash once per activation with input.
pub struct Sink {
    from_source: Input<Ping64Topic>,
    from_relay: Input<Ping64Topic>,
    out: Output<PongTopic>,
    agent: u32,
    hash: u64,
    seq: u64,
}

impl Sink {
    /// Declares inputs agents 1 and 2, output pong on agent 3.
    pub fn new(ports: &mut PortDeclarations) -> Self {
        let from_source = ports.input::<Ping64Topic>(1);
        Self::with_source(from_source, 3, ports)
    }

    /// As [`Sink::new`], but the source's pings are a sampled input (they do not wake it), and
    /// the pongs go to agent 4.
    pub fn sampling(ports: &mut PortDeclarations) -> Self {
        let from_source = ports.sampled_input::<Ping64Topic>(1);
        Self::with_source(from_source, 4, ports)
    }

    fn with_source(from_source: Input<Ping64Topic>, agent: u32, ports: &mut PortDeclarations) -> Self {
        Self {
            from_source,
            from_relay: ports.input::<Ping64Topic>(2),
            out: ports.output::<PongTopic>(agent),
            agent,
            hash: 0xcbf2_9ce4_8422_2325,
            seq: 0,
        }
    }
}

fn mix(hash: u64, v: u64) -> u64 {
    (hash ^ v).wrapping_mul(0x0000_0100_0000_01b3)
}

impl Stage for Sink {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        let mut n = 0;
        let mut h = self.hash;
        ctx.take(self.from_source, |m| {
            h = mix(mix(h, m.value[0]), m.header.sent_ns);
            n += 1;
        });
        ctx.take(self.from_relay, |m| {
            h = mix(mix(h, m.value[0]), m.header.sent_ns);
            n += 1;
        });
        self.hash = h;
        if n > 0 {
            self.seq += 1;
            let (seq, hash, agent) = (self.seq, self.hash, self.agent);
            ctx.publish(self.out, |m| {
                m.header.agent = agent;
                m.header.seq = seq;
                m.header.stamp_ns = now;
                m.value = [hash, n, now];
            })?;
        }
        Ok(())
    }
    fn needs_every_tick(&self) -> bool {
        false
    }
}

/// Builds a test stage by role name.
pub fn build(role: &str, config: &TestStageConfig, ports: &mut PortDeclarations) -> Option<Box<dyn Stage>> {
    Some(match role {
        "source" => Box::new(Source::new(config, ports)),
        "relay" => Box::new(Relay::new(ports)),
        "sink" => Box::new(Sink::new(ports)),
        "sampling_sink" => Box::new(Sink::sampling(ports)),
        "echo" => Box::new(Echo::new(ports)),
        _ => return None,
    })
}

/// The agent each role runs as (lockstep acks are keyed by agent and stage).
pub fn role_agent(role: &str) -> u32 {
    match role {
        "source" => 1,
        "relay" => 2,
        "sampling_sink" => 4,
        _ => 3,
    }
}

/// Path of a workspace binary built next to the test executable.
pub fn binary_path(name: &str) -> std::path::PathBuf {
    let mut dir = std::env::current_exe().unwrap_or_default();
    dir.pop();
    if dir.ends_with("deps") {
        dir.pop();
    }
    dir.join(name)
}

/// Echoes every message type from agent 1 to agent 2 unchanged (but for `sent_ns`), so a test
/// can check that each type crosses a process boundary bit-identically.
pub struct Echo {
    ports: Vec<Box<dyn FnMut(&mut dyn Context) -> Result<(), StageError>>>,
}

macro_rules! echo_topics {
    ($ports:expr, $list:expr, $($topic:ty),*) => {
        $(
            {
                let input = $ports.input::<$topic>(1);
                let output = $ports.output::<$topic>(2);
                $list.push(Box::new(move |ctx: &mut dyn Context| {
                    let mut seen = Vec::new();
                    ctx.take(input, |m| {
                        let mut b = ipc_types::boxed_zeroed::<<$topic as ipc_types::Topic>::Msg>();
                        *b = *m;
                        seen.push(b);
                    });
                    for m in seen {
                        ctx.publish(output, |out| *out = *m)?;
                    }
                    Ok(())
                }) as Box<dyn FnMut(&mut dyn Context) -> Result<(), StageError>>);
            }
        )*
    };
}

impl Echo {
    /// Declares every message type's topic on agents 1 (in) and 2 (out).
    pub fn new(ports: &mut PortDeclarations) -> Self {
        use ipc_types::*;
        let mut list: Vec<Box<dyn FnMut(&mut dyn Context) -> Result<(), StageError>>> = Vec::new();
        echo_topics!(
            ports,
            list,
            RawSensorTopic,
            MeasurementTopic,
            VehicleStateTopic,
            NeighborStateTopic,
            BeliefTopic,
            ClusteredBeliefTopic,
            EstimateTopic,
            MleOutTopic,
            WaypointsTopic,
            TrajectoryTopic,
            Ping64Topic
        );
        Self { ports: list }
    }
}

impl Stage for Echo {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        for port in &mut self.ports {
            port(ctx)?;
        }
        Ok(())
    }
}
