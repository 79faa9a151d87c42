//! A stage killed with SIGKILL and restarted reattaches to its services (no stale-resource
//! errors), and a subscriber that joins late receives history.

mod support;

use ipc_types::Ping64Topic;
use runtime::ipc::TopicSubscriber;
use std::time::{Duration, Instant};

/// (seq, stamp_ns) of the pings received.
fn receive_some(sub: &mut TopicSubscriber<Ping64Topic>, n: usize, timeout: Duration) -> Vec<(u64, u64)> {
    let deadline = Instant::now() + timeout;
    let mut seen = Vec::new();
    while seen.len() < n && Instant::now() < deadline {
        sub.wait(Duration::from_millis(50));
        sub.drain(|m| seen.push((m.header.seq, m.header.stamp_ns)));
    }
    seen
}

#[test]
fn sigkill_restart_reattaches_and_late_subscriber_gets_history() {
    let prefix = runtime::iox::unique_prefix("rs");
    let node = runtime::ipc::tool_node("restart_test", Some(&prefix)).unwrap();
    let mut sub = TopicSubscriber::<Ping64Topic>::new(&node, 1).unwrap();
    let mut source = support::spawn_stage("source", &prefix, &[]);
    let before = receive_some(&mut sub, 5, Duration::from_secs(10));
    assert!(before.len() >= 5, "no pings before the kill: {before:?}");

    unsafe { libc::kill(source.id() as i32, libc::SIGKILL) };
    let _ = source.wait(); // reap: an unreaped child still looks alive to iceoryx2

    // A shared mission epoch lets this test compare the stage's stamps with its own clock.
    let origin = runtime::monotonic_ns();
    let origin_arg = origin.to_string();
    let mut restarted = support::spawn_stage("source", &prefix, &["--epoch-origin-ns", &origin_arg]);
    let after = receive_some(&mut sub, 5, Duration::from_secs(10));
    assert!(after.len() >= 5, "restarted stage did not reattach: {after:?}");
    assert_eq!(after[0].0, 1, "restarted stage starts a new sequence");
    assert!(restarted.try_wait().unwrap().is_none(), "restarted stage exited");

    let late_node = runtime::ipc::tool_node("late_subscriber", Some(&prefix)).unwrap();
    let joined_ns = runtime::monotonic_ns() - origin;
    let mut late = TopicSubscriber::<Ping64Topic>::new(&late_node, 1).unwrap();
    let history = receive_some(&mut late, 2, Duration::from_secs(10));
    assert!(!history.is_empty(), "late subscriber received nothing");
    assert!(
        history[0].1 < joined_ns,
        "late subscriber got only samples stamped after it joined: no history ({history:?}, joined {joined_ns})"
    );
    assert_eq!(support::terminate(&mut restarted), Some(0));
}
