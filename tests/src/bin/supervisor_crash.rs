//! `demait-test-crash`: a process that crashes on purpose, for the supervisor tests.
//!
//! `demait-test-crash --record FILE [--crashes K] [--exit-code N] [--after-ms T]`
//!
//! Appends `start <CLOCK_MONOTONIC ns> <pid>` to FILE at every start. The first K starts (counted
//! from the lines already in FILE) sleep T ms and exit with code N (default: every start, code 1,
//! at once); later starts stay up until SIGTERM. The test reads FILE to check restart counts and
//! back-off times against the supervisor's own claims.

use std::io::Write as _;
use std::process::ExitCode;
use std::time::Duration;

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned()
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let Some(record) = arg(&args, "--record") else {
        eprintln!("demait-test-crash: --record FILE is required");
        return ExitCode::from(2);
    };
    let crashes: u64 = arg(&args, "--crashes").and_then(|v| v.parse().ok()).unwrap_or(u64::MAX);
    let exit_code: u8 = arg(&args, "--exit-code").and_then(|v| v.parse().ok()).unwrap_or(1);
    let after_ms: u64 = arg(&args, "--after-ms").and_then(|v| v.parse().ok()).unwrap_or(0);
    let previous_starts = std::fs::read_to_string(&record).map(|t| t.lines().count() as u64).unwrap_or(0);
    let appended = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&record)
        .and_then(|mut f| writeln!(f, "start {} {}", runtime::monotonic_ns(), std::process::id()));
    if let Err(e) = appended {
        eprintln!("demait-test-crash: cannot append to {record}: {e}");
        return ExitCode::from(2);
    }
    if previous_starts < crashes {
        std::thread::sleep(Duration::from_millis(after_ms));
        return ExitCode::from(exit_code);
    }
    loop {
        std::thread::sleep(Duration::from_secs(1)); // SIGTERM's default action ends us
    }
}
