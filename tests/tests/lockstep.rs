//! Lockstep determinism: one small stage graph run twice as processes and once in-process gives
//! identical output sequences, with every stage event-driven (run only for input or timer).

mod support;

use ipc_types::{PongTopic, StageKind};
use runtime::lockstep::LockstepMaster;
use runtime::memory::InProcess;
use runtime::PortDeclarations;
use std::time::Duration;

const END_NS: u64 = 3_000_000_000;
/// A tick at least every 5 ms while pings come every 1–40 ms: most ticks have nothing for
/// some stage, which an event-driven stage sits out.
const MAX_STEP_NS: u64 = 5_000_000;

fn next_time(now: u64, wakeup: Option<u64>) -> u64 {
    wakeup.filter(|&w| w > now).unwrap_or(now + MAX_STEP_NS).min(now + MAX_STEP_NS)
}

const ROLES: [&str; 4] = ["sink", "sampling_sink", "relay", "source"];

/// The pongs of both sinks, and the ticks and activations it took.
#[derive(Debug, PartialEq)]
struct Run {
    pongs: Vec<[u64; 3]>,
    sampled_pongs: Vec<[u64; 3]>,
    ticks: u64,
    activations: u64,
}

fn run_in_process() -> Run {
    let config = demait_tests::TestStageConfig::default();
    let mut host = InProcess::new();
    for role in ROLES {
        let mut ports = PortDeclarations::new();
        let stage = demait_tests::build(role, &config, &mut ports).unwrap();
        host.add(stage, ports, 0);
    }
    let mut probe = host.probe::<PongTopic>(3);
    let mut sampled = host.probe::<PongTopic>(4);
    let mut run = Run { pongs: Vec::new(), sampled_pongs: Vec::new(), ticks: 0, activations: 0 };
    let mut now = 0;
    while now < END_NS {
        let outcome = host.tick(now).unwrap();
        run.ticks += 1;
        probe.drain(|m| run.pongs.push(m.value));
        sampled.drain(|m| run.sampled_pongs.push(m.value));
        now = next_time(now, outcome.next_wakeup_ns);
    }
    run.activations = host.activations();
    run
}

fn run_processes() -> Run {
    let prefix = runtime::iox::unique_prefix("ls");
    let node = runtime::ipc::tool_node("lockstep_test", Some(&prefix)).unwrap();
    let participants = ROLES.map(|r| (demait_tests::role_agent(r), StageKind::Test));
    let mut master = LockstepMaster::new(&node, participants, Duration::from_secs(20)).unwrap();
    let mut pong = runtime::ipc::TopicSubscriber::<PongTopic>::new(&node, 3).unwrap();
    let mut sampled = runtime::ipc::TopicSubscriber::<PongTopic>::new(&node, 4).unwrap();
    let mut children: Vec<_> = ROLES.iter().map(|r| support::spawn_stage(r, &prefix, &["--lockstep"])).collect();
    let mut run = Run { pongs: Vec::new(), sampled_pongs: Vec::new(), ticks: 0, activations: 0 };
    master.tick(&node, 0, false, &[]).unwrap(); // start barrier
    let barrier_activations = master.activations;
    let mut now = 0;
    while now < END_NS {
        let outcome = master.tick(&node, now, false, &[]).unwrap();
        run.ticks += 1;
        pong.drain(|m| run.pongs.push(m.value));
        sampled.drain(|m| run.sampled_pongs.push(m.value));
        now = next_time(now, outcome.next_wakeup_ns);
    }
    run.activations = master.activations - barrier_activations;
    master.tick(&node, now, true, &[]).unwrap();
    for c in &mut children {
        assert_eq!(support::wait_timeout(c, Duration::from_secs(5)), Some(0), "stage did not exit cleanly");
    }
    // the last pongs were sent during the final ticks
    std::thread::sleep(Duration::from_millis(20));
    pong.drain(|m| run.pongs.push(m.value));
    sampled.drain(|m| run.sampled_pongs.push(m.value));
    run
}

#[test]
fn same_outputs_multi_process_twice_and_in_process() {
    let reference = run_in_process();
    assert!(reference.pongs.len() > 50, "graph produced too little: {}", reference.pongs.len());
    assert!(reference.sampled_pongs.len() > 50, "sampling sink produced too little: {}", reference.sampled_pongs.len());
    // the stages sit out ticks with nothing for them: well under 4 activations per tick
    assert!(
        reference.activations < 3 * reference.ticks,
        "{} activations over {} ticks: the stages run at every tick",
        reference.activations,
        reference.ticks
    );
    let first = run_processes();
    let second = run_processes();
    // in-process drains after each tick the same way: compare the full sequences
    assert_eq!(first, second, "two multi-process runs differ");
    assert_eq!(first, reference, "multi-process differs from in-process");
}
