//! `demait-test-ignore-term`: a process that ignores SIGTERM, for the supervisor's stop
//! escalation test (SIGTERM, then SIGKILL after the stop timeout).
//!
//! `demait-test-ignore-term --record FILE`: appends `start <CLOCK_MONOTONIC ns> <pid>` to FILE,
//! ignores SIGTERM and sleeps until killed.

use std::io::Write as _;
use std::process::ExitCode;
use std::time::Duration;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let Some(record) = args.iter().position(|a| a == "--record").and_then(|i| args.get(i + 1)) else {
        eprintln!("demait-test-ignore-term: --record FILE is required");
        return ExitCode::from(2);
    };
    // SAFETY: installing SIG_IGN has no handler code to be async-signal-safe about.
    unsafe { libc::signal(libc::SIGTERM, libc::SIG_IGN) };
    let appended = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(record)
        .and_then(|mut f| writeln!(f, "start {} {}", runtime::monotonic_ns(), std::process::id()));
    if let Err(e) = appended {
        eprintln!("demait-test-ignore-term: cannot append to {record}: {e}");
        return ExitCode::from(2);
    }
    loop {
        std::thread::sleep(Duration::from_secs(1));
    }
}
