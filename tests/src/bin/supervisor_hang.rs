//! `demait-test-hang`: a stage-like process that sends heartbeats and then hangs, for the
//! supervisor's heartbeat-deadline tests.
//!
//! `demait-test-hang --record FILE --agent A --iox-prefix P [--beat-ms B] [--beats N]`
//!
//! Appends `start <CLOCK_MONOTONIC ns> <pid>` to FILE, then publishes an `ipc_types::Health`
//! (with its own pid) on `demait/A/health` every B ms (default 50). After N heartbeats (default
//! 0: never) it stops publishing but stays alive — a hung stage. SIGTERM ends it (exit 0) in either
//! phase, so only the heartbeat deadline tells the two apart.

use ipc_types::{health_state, HealthTopic, StageKind};
use std::io::Write as _;
use std::process::ExitCode;
use std::time::Duration;

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned()
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let (Some(record), Some(prefix)) = (arg(&args, "--record"), arg(&args, "--iox-prefix")) else {
        eprintln!("demait-test-hang: --record FILE and --iox-prefix P are required");
        return ExitCode::from(2);
    };
    let agent: u32 = arg(&args, "--agent").and_then(|v| v.parse().ok()).unwrap_or(0);
    let beat = Duration::from_millis(arg(&args, "--beat-ms").and_then(|v| v.parse().ok()).unwrap_or(50));
    let beats: u64 = arg(&args, "--beats").and_then(|v| v.parse().ok()).unwrap_or(0);
    let appended = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&record)
        .and_then(|mut f| writeln!(f, "start {} {}", runtime::monotonic_ns(), std::process::id()));
    if let Err(e) = appended {
        eprintln!("demait-test-hang: cannot append to {record}: {e}");
        return ExitCode::from(2);
    }
    let node = match runtime::ipc::tool_node("test_hang", Some(&prefix)) {
        Ok(n) => n,
        Err(e) => {
            eprintln!("demait-test-hang: {e}");
            return ExitCode::FAILURE;
        }
    };
    let mut health = match runtime::ipc::TopicPublisher::<HealthTopic>::new(&node, agent) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("demait-test-hang: {e}");
            return ExitCode::FAILURE;
        }
    };
    let mut sent = 0u64;
    // node.wait returns an error on SIGTERM/SIGINT (iceoryx2 handles termination requests).
    while node.wait(beat).is_ok() {
        if beats != 0 && sent >= beats {
            continue; // hung: alive, attached, silent
        }
        sent += 1;
        let now = runtime::monotonic_ns();
        let result = health.publish(now, 0, |h| {
            h.header.agent = agent;
            h.header.seq = sent;
            h.header.stamp_ns = now;
            h.stage = StageKind::Test.code();
            h.state = health_state::READY;
            h.process_id = std::process::id();
        });
        if let Err(e) = result {
            eprintln!("demait-test-hang: health publish failed: {e}");
        }
    }
    ExitCode::SUCCESS
}
