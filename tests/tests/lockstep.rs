//! Lockstep determinism: one small stage graph run twice as processes and once in-process gives
//! identical output sequences.

mod support;

use ipc_types::{PongTopic, StageKind};
use runtime::lockstep::LockstepMaster;
use runtime::memory::InProcess;
use runtime::PortDeclarations;
use std::time::Duration;

const END_NS: u64 = 3_000_000_000;
const MAX_STEP_NS: u64 = 50_000_000;

fn next_time(now: u64, wakeup: Option<u64>) -> u64 {
    wakeup.filter(|&w| w > now).unwrap_or(now + MAX_STEP_NS).min(now + MAX_STEP_NS)
}

fn run_in_process() -> Vec<[u64; 3]> {
    let config = demait_tests::TestStageConfig::default();
    let mut host = InProcess::new();
    for role in ["sink", "relay", "source"] {
        let mut ports = PortDeclarations::new();
        let stage = demait_tests::build(role, &config, &mut ports).unwrap();
        host.add(stage, ports, 0);
    }
    let mut probe = host.probe::<PongTopic>(3);
    let mut out = Vec::new();
    let mut now = 0;
    while now < END_NS {
        let outcome = host.tick(now).unwrap();
        probe.drain(|m| out.push(m.value));
        now = next_time(now, outcome.next_wakeup_ns);
    }
    out
}

fn run_processes() -> Vec<[u64; 3]> {
    let prefix = runtime::iox::unique_prefix("ls");
    let node = runtime::ipc::tool_node("lockstep_test", Some(&prefix)).unwrap();
    let participants = ["source", "relay", "sink"].map(|r| (demait_tests::role_agent(r), StageKind::Test));
    let mut master = LockstepMaster::new(&node, participants, Duration::from_secs(20)).unwrap();
    let mut pong = runtime::ipc::TopicSubscriber::<PongTopic>::new(&node, 3).unwrap();
    let mut children: Vec<_> = ["source", "relay", "sink"].iter().map(|r| support::spawn_stage(r, &prefix, &["--lockstep"])).collect();
    let mut out = Vec::new();
    master.tick(&node, 0, false).unwrap(); // start barrier
    let mut now = 0;
    while now < END_NS {
        let outcome = master.tick(&node, now, false).unwrap();
        pong.drain(|m| out.push(m.value));
        now = next_time(now, outcome.next_wakeup_ns);
    }
    master.tick(&node, now, true).unwrap();
    for c in &mut children {
        assert_eq!(support::wait_timeout(c, Duration::from_secs(5)), Some(0), "stage did not exit cleanly");
    }
    // the last pongs were sent during the final ticks
    std::thread::sleep(Duration::from_millis(20));
    pong.drain(|m| out.push(m.value));
    out
}

#[test]
fn same_outputs_multi_process_twice_and_in_process() {
    let reference = run_in_process();
    assert!(reference.len() > 50, "graph produced too little: {}", reference.len());
    let first = run_processes();
    let second = run_processes();
    // in-process drains after each tick the same way: compare the full sequences
    assert_eq!(first, second, "two multi-process runs differ");
    assert_eq!(first, reference, "multi-process differs from in-process");
}
