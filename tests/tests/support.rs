//! Shared helpers for the cross-process tests.
#![allow(dead_code)]

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Starts a test stage process.
pub fn spawn_stage(role: &str, prefix: &str, extra: &[&str]) -> Child {
    let agent = demait_tests::role_agent(role).to_string();
    let mut cmd = Command::new(demait_tests::binary_path("demait-test-stage"));
    cmd.env("DEMAIT_TEST_ROLE", role)
        .env("RUST_LOG", "warn")
        .args(["--agent", &agent, "--iox-prefix", prefix])
        .args(extra)
        .stdin(Stdio::null());
    cmd.spawn().expect("spawn demait-test-stage (build it with `cargo build -p demait-tests`)")
}

/// Sends SIGTERM and waits (up to 5 s) for a clean exit; returns the exit status code.
pub fn terminate(child: &mut Child) -> Option<i32> {
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    wait_timeout(child, Duration::from_secs(5))
}

/// Waits for a child up to `timeout`, killing it after.
pub fn wait_timeout(child: &mut Child, timeout: Duration) -> Option<i32> {
    let start = Instant::now();
    loop {
        if let Ok(Some(status)) = child.try_wait() {
            return status.code();
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}
