//! The supervisor's policies, black box: `demait supervise` runs launch files written here over the
//! small misbehaving test binaries of the `demait-tests` crate (crash, hang, ignore SIGTERM), and
//! the test checks what it claims (its control service via `demait status` / `demait ctl`, its event
//! log) against what the children record themselves (each start's CLOCK_MONOTONIC time and pid).
//!
//! Needs the test binaries: `cargo build -p demait-tests --bins` (deploy/run-tests.sh builds every
//! binary first). The tests run one at a time, so timing is not disturbed by each other.

use serde_json::Value;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn demait() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_demait"))
}

fn test_binary(name: &str) -> PathBuf {
    let mut dir = std::env::current_exe().unwrap();
    dir.pop();
    if dir.ends_with("deps") {
        dir.pop();
    }
    let path = dir.join(name);
    assert!(path.exists(), "{} missing: build it with `cargo build -p demait-tests --bins`", path.display());
    path
}

/// One `demait supervise` run in its own directory and iceoryx2 prefix.
struct Run {
    dir: PathBuf,
    prefix: String,
    child: Option<Child>,
}

impl Run {
    /// Writes `launch.toml` (`[supervisor]` header filled in) and starts the supervisor.
    fn start(tag: &str, processes: &str) -> Self {
        let prefix = format!("dmsup{}_{tag}_", std::process::id());
        let dir = std::env::temp_dir().join(format!("demait_supervisor_test_{}_{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let launch = format!(
            "[supervisor]\nstop_grace_s = 2.0\niox_prefix = \"{prefix}\"\nagents = [0]\nevent_log = \"events.jsonl\"\n\n{processes}"
        );
        std::fs::write(dir.join("launch.toml"), launch).unwrap();
        let log = std::fs::File::create(dir.join("supervisor.log")).unwrap();
        let child = Command::new(demait())
            .arg("supervise")
            .arg(dir.join("launch.toml"))
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .expect("spawn demait supervise");
        Self { dir, prefix, child: Some(child) }
    }

    fn record(&self, name: &str) -> String {
        self.dir.join(format!("{name}.starts")).display().to_string()
    }

    /// (CLOCK_MONOTONIC ns, pid) of every start of process `name`.
    fn starts(&self, name: &str) -> Vec<(u64, u32)> {
        std::fs::read_to_string(self.record(name))
            .unwrap_or_default()
            .lines()
            .filter_map(|l| {
                let mut it = l.split_whitespace().skip(1);
                Some((it.next()?.parse().ok()?, it.next()?.parse().ok()?))
            })
            .collect()
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("supervisor.log")).unwrap_or_default()
    }

    fn events(&self) -> Vec<Value> {
        std::fs::read_to_string(self.dir.join("events.jsonl"))
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    fn events_of(&self, process: &str, what: &str) -> Vec<String> {
        self.events()
            .into_iter()
            .filter(|e| e["process"] == process && e["what"] == what)
            .map(|e| e["cause"].as_str().unwrap_or_default().to_string())
            .collect()
    }

    /// `demait status --json`, by process name.
    fn status(&self) -> serde_json::Map<String, Value> {
        let out =
            Command::new(demait()).args(["status", "--json", "--iox-prefix", &self.prefix]).env("RUST_LOG", "error").output().unwrap();
        assert!(out.status.success(), "demait status failed: {}\nsupervisor log:\n{}", String::from_utf8_lossy(&out.stderr), self.log());
        let report: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(report["result"], "ok");
        report["processes"].as_array().unwrap().iter().map(|p| (p["name"].as_str().unwrap().to_string(), p.clone())).collect()
    }

    /// `demait ctl ACTION NAME --json`: (exit success, answer).
    fn ctl(&self, action: &str, name: &str) -> (bool, Value) {
        let out = Command::new(demait())
            .args(["ctl", action, name, "--json", "--iox-prefix", &self.prefix])
            .env("RUST_LOG", "error")
            .output()
            .unwrap();
        (out.status.success(), serde_json::from_slice(&out.stdout).unwrap_or(Value::Null))
    }

    /// SIGTERM to the supervisor; returns how long it took to exit and its exit code.
    fn terminate(&mut self) -> (Duration, Option<i32>) {
        let mut child = self.child.take().unwrap();
        let t = Instant::now();
        // SAFETY: our own child, not yet reaped.
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        let deadline = t + Duration::from_secs(10);
        loop {
            if let Some(status) = child.try_wait().unwrap() {
                return (t.elapsed(), status.code());
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                let _ = child.wait();
                panic!("supervisor did not exit within 10 s of SIGTERM\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        if self.child.is_some() {
            let _ = self.terminate();
        }
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

fn wait_until(timeout: Duration, mut done: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if done() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    done()
}

/// iceoryx2 nodes under `prefix` whose process died without cleaning up.
fn dead_nodes(prefix: &str) -> usize {
    use iceoryx2::prelude::*;
    let config = runtime::iox::config(Some(prefix)).unwrap();
    let mut dead = 0;
    Node::<ipc::Service>::list(&config, |state| {
        if matches!(state, NodeState::Dead(_)) {
            dead += 1;
        }
        CallbackProgression::Continue
    })
    .unwrap();
    dead
}

fn gaps_ms(starts: &[(u64, u32)]) -> Vec<f64> {
    starts.windows(2).map(|w| (w[1].0 - w[0].0) as f64 * 1e-6).collect()
}

/// Tolerance above a delay: spawn, exec and the 10 ms poll period on a loaded 2-core machine.
const LATE_MS: f64 = 120.0;

#[test]
fn restart_policies_exact_counts_and_backoff() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let crash = test_binary("demait-test-crash");
    let c = crash.display();
    let processes = |run_dir: &str| {
        format!(
            r#"
[[process]]
name = "crash3"
binary = "{c}"
args = ["--record", "{run_dir}/crash3.starts", "--crashes", "3"]
restart = "on-failure"
backoff_ms = 100
backoff_multiplier = 2.0
backoff_max_ms = 300
max_restarts = 10

[[process]]
name = "never"
binary = "{c}"
args = ["--record", "{run_dir}/never.starts"]
restart = "never"

[[process]]
name = "clean"
binary = "{c}"
args = ["--record", "{run_dir}/clean.starts", "--crashes", "1", "--exit-code", "0"]
restart = "on-failure"
backoff_ms = 10

[[process]]
name = "always"
binary = "{c}"
args = ["--record", "{run_dir}/always.starts", "--crashes", "2", "--exit-code", "0"]
restart = "always"
backoff_ms = 50
backoff_multiplier = 1.0
"#
        )
    };
    let dir = std::env::temp_dir().join(format!("demait_supervisor_test_{}_policies", std::process::id()));
    let run = Run::start("policies", &processes(&dir.display().to_string()));
    assert!(
        wait_until(Duration::from_secs(5), || run.starts("crash3").len() >= 4 && run.starts("always").len() >= 3),
        "not all restarts happened: crash3 {:?} always {:?}\n{}",
        run.starts("crash3"),
        run.starts("always"),
        run.log()
    );
    std::thread::sleep(Duration::from_millis(400)); // nothing more may start
    let crash3 = run.starts("crash3");
    assert_eq!(crash3.len(), 4, "3 crashes, 3 restarts, then it stays up");
    assert_eq!(run.starts("never").len(), 1);
    assert_eq!(run.starts("clean").len(), 1, "on-failure does not restart a clean exit");
    assert_eq!(run.starts("always").len(), 3, "always restarts clean exits");
    // Back-off 100 ms × 2^n, capped at 300 ms, measured by the children's own start times.
    for (gap, want) in gaps_ms(&crash3).into_iter().zip([100.0, 200.0, 300.0]) {
        assert!(gap >= want - 2.0 && gap <= want + LATE_MS, "back-off {gap:.1} ms, want {want} ms: {crash3:?}");
    }
    for gap in gaps_ms(&run.starts("always")) {
        assert!((48.0..=50.0 + LATE_MS).contains(&gap), "multiplier 1: constant 50 ms, got {gap:.1}");
    }
    let s = run.status();
    assert_eq!(s["crash3"]["state"], "running");
    assert_eq!(s["crash3"]["restarts"], 3);
    assert_eq!(s["crash3"]["last_cause"], "exit code 1");
    assert_eq!(s["crash3"]["pid"], crash3[3].1, "the supervisor's pid is the child's own");
    assert_eq!(s["never"]["state"], "exited");
    assert_eq!(s["never"]["restarts"], 0);
    assert_eq!(s["never"]["last_cause"], "exit code 1");
    assert_eq!(s["clean"]["state"], "exited");
    assert_eq!(s["clean"]["last_cause"], "exit code 0");
    assert_eq!(s["always"]["state"], "running");
    assert_eq!(s["always"]["restarts"], 2);
    let restarting = run.events_of("crash3", "restarting");
    assert_eq!(restarting, ["in 100 ms after exit code 1", "in 200 ms after exit code 1", "in 300 ms after exit code 1"]);
}

#[test]
fn max_restarts_within_the_window_gives_up_and_the_window_slides() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let crash = test_binary("demait-test-crash");
    let c = crash.display();
    let dir = std::env::temp_dir().join(format!("demait_supervisor_test_{}_window", std::process::id()));
    let d = dir.display();
    let run = Run::start(
        "window",
        &format!(
            r#"
[[process]]
name = "flapping"
binary = "{c}"
args = ["--record", "{d}/flapping.starts"]
backoff_ms = 20
backoff_multiplier = 1.0
max_restarts = 3
restart_window_s = 10.0

[[process]]
name = "slow"
binary = "{c}"
args = ["--record", "{d}/slow.starts", "--after-ms", "300"]
backoff_ms = 20
backoff_multiplier = 1.0
max_restarts = 1
restart_window_s = 0.2
"#
        ),
    );
    assert!(
        wait_until(Duration::from_secs(5), || run.status()["flapping"]["state"] == "gave-up"),
        "flapping never gave up: {:?}\n{}",
        run.starts("flapping"),
        run.log()
    );
    assert!(wait_until(Duration::from_secs(5), || run.starts("slow").len() >= 4), "{}", run.log());
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(run.starts("flapping").len(), 4, "3 restarts allowed, the 4th failure gives up");
    let s = run.status();
    assert_eq!(s["flapping"]["restarts"], 3);
    assert!(s["flapping"]["last_cause"].as_str().unwrap().starts_with("3 restarts within 10 s"), "{}", s["flapping"]);
    assert_eq!(run.events_of("flapping", "gave_up").len(), 1);
    // One restart per 0.2 s window, but its crashes are 0.3 s apart: the window slides, no give-up.
    assert_ne!(s["slow"]["state"], "gave-up", "{}", s["slow"]);
    assert!(s["slow"]["restarts"].as_u64().unwrap() >= 3);
    // `start` brings a given-up process back.
    let (ok, answer) = run.ctl("start", "flapping");
    assert!(ok, "{answer}");
    assert!(wait_until(Duration::from_secs(2), || run.starts("flapping").len() >= 5), "{}", run.log());
}

#[test]
fn hung_stage_is_killed_at_its_heartbeat_deadline_and_restarted() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hang = test_binary("demait-test-hang");
    let crash = test_binary("demait-test-crash");
    let (h, c) = (hang.display(), crash.display());
    let dir = std::env::temp_dir().join(format!("demait_supervisor_test_{}_hang", std::process::id()));
    let d = dir.display();
    let prefix = format!("dmsup{}_hang_", std::process::id());
    let run = Run::start(
        "hang",
        &format!(
            r#"
[[process]]
name = "hang"
binary = "{h}"
args = ["--agent", "0", "--iox-prefix", "{prefix}", "--record", "{d}/hang.starts", "--beat-ms", "50", "--beats", "6"]
heartbeat_deadline_ms = 300
heartbeat_startup_ms = 2000
backoff_ms = 50
max_restarts = 1

[[process]]
name = "healthy"
binary = "{h}"
args = ["--agent", "0", "--iox-prefix", "{prefix}", "--record", "{d}/healthy.starts", "--beat-ms", "50"]
heartbeat_deadline_ms = 300
heartbeat_startup_ms = 2000

[[process]]
name = "silent"
binary = "{c}"
args = ["--record", "{d}/silent.starts", "--crashes", "0"]
restart = "never"
heartbeat_deadline_ms = 300
heartbeat_startup_ms = 400
"#
        ),
    );
    assert!(
        wait_until(Duration::from_secs(6), || run.status()["hang"]["state"] == "gave-up"),
        "hang: {:?}\n{}",
        run.starts("hang"),
        run.log()
    );
    let hang_starts = run.starts("hang");
    assert_eq!(hang_starts.len(), 2, "killed, restarted once, killed again, gave up");
    // 6 beats 50 ms apart (after attaching), then 300 ms of silence, then 50 ms back-off.
    let gap = gaps_ms(&hang_starts)[0];
    assert!((650.0..=650.0 + 150.0 + LATE_MS).contains(&gap), "kill-to-restart timing {gap:.1} ms");
    let hung = run.events_of("hang", "hung");
    assert_eq!(hung, ["SIGKILL: hung: no health within 300 ms", "SIGKILL: hung: no health within 300 ms"]);
    let exits = run.events_of("hang", "exited");
    assert_eq!(exits[0], "signal 9 (hung: no health within 300 ms)");
    // Its iceoryx2 node died with it; the stale resources are gone (removed by the supervisor,
    // or by another node that got there first: both are logged as `cleaned`), none failed.
    assert!(wait_until(Duration::from_secs(1), || dead_nodes(&prefix) == 0), "dead nodes left: {:?}", run.events());
    assert!(run.events_of("hang", "error").is_empty(), "{:?}", run.events());
    let s = run.status();
    assert_eq!(s["hang"]["restarts"], 1);
    assert_eq!(s["healthy"]["state"], "running");
    assert_eq!(s["healthy"]["restarts"], 0, "a beating stage is never killed");
    assert!(s["healthy"]["heartbeat_age_ms"].as_u64().unwrap() < 300, "{}", s["healthy"]);
    assert_eq!(run.starts("healthy").len(), 1);
    assert_eq!(s["silent"]["state"], "exited");
    assert_eq!(s["silent"]["last_cause"], "signal 9 (hung: no first health within 400 ms of start)");
}

#[test]
fn ignored_sigterm_escalates_to_sigkill_and_control_commands_work() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let stubborn = test_binary("demait-test-ignore-term");
    let crash = test_binary("demait-test-crash");
    let (st, c) = (stubborn.display(), crash.display());
    let dir = std::env::temp_dir().join(format!("demait_supervisor_test_{}_term", std::process::id()));
    let d = dir.display();
    let mut run = Run::start(
        "term",
        &format!(
            r#"
[[process]]
name = "stubborn"
binary = "{st}"
args = ["--record", "{d}/stubborn.starts"]
restart = "always"
stop_timeout_ms = 400

[[process]]
name = "polite"
binary = "{c}"
args = ["--record", "{d}/polite.starts", "--crashes", "0"]
restart = "always"
stop_timeout_ms = 400
"#
        ),
    );
    assert!(wait_until(Duration::from_secs(3), || run.starts("stubborn").len() == 1 && run.starts("polite").len() == 1), "{}", run.log());
    std::thread::sleep(Duration::from_millis(100)); // SIG_IGN is installed before the start is recorded

    let t = Instant::now();
    let (ok, answer) = run.ctl("stop", "stubborn");
    assert!(ok, "{answer}");
    assert!(wait_until(Duration::from_secs(3), || run.status()["stubborn"]["state"] == "stopped"), "{}", run.log());
    let took = t.elapsed().as_secs_f64() * 1e3;
    assert!((400.0..=400.0 + 300.0).contains(&took), "SIGTERM ignored: SIGKILL after 400 ms, stopped after {took:.0} ms");
    assert_eq!(run.events_of("stubborn", "killed"), ["did not stop within 400 ms of SIGTERM"]);
    let s = run.status();
    assert_eq!(s["stubborn"]["last_cause"], "signal 9 (stop requested; SIGKILL: did not stop within 400 ms of SIGTERM)");
    assert_eq!(s["stubborn"]["restarts"], 0, "a commanded stop is not restarted, even with `always`");

    let t = Instant::now();
    assert!(run.ctl("stop", "polite").0);
    assert!(wait_until(Duration::from_secs(3), || run.status()["polite"]["state"] == "stopped"));
    assert!(t.elapsed() < Duration::from_millis(350), "a process that honours SIGTERM is not waited for");
    assert_eq!(run.status()["polite"]["last_cause"], "signal 15 (stop requested)");

    // Unknown names and impossible commands are refused with a reason.
    let (ok, answer) = run.ctl("restart", "nobody");
    assert!(!ok);
    assert_eq!(answer["result"], "unknown-process");
    assert!(run.ctl("start", "stubborn").0);
    let (ok, answer) = run.ctl("start", "stubborn");
    assert!(!ok && answer["result"] == "refused", "{answer}");
    assert!(run.ctl("restart", "polite").0);
    assert!(wait_until(Duration::from_secs(2), || run.starts("stubborn").len() == 2 && run.starts("polite").len() == 2));
    let s = run.status();
    assert_eq!(s["polite"]["restarts"], 1);
    assert_eq!(s["stubborn"]["state"], "running");
    let stubborn_pid = s["stubborn"]["pid"].as_u64().unwrap() as i32;
    std::thread::sleep(Duration::from_millis(100));

    // The supervisor's own SIGTERM: it stops everything, escalating for the stubborn one.
    let (took, code) = run.terminate();
    assert_eq!(code, Some(0), "{}", run.log());
    assert!(took >= Duration::from_millis(400) && took < Duration::from_millis(2000), "supervisor exit took {took:?}");
    // SAFETY: signal 0 only checks existence.
    let alive = unsafe { libc::kill(stubborn_pid, 0) } == 0;
    assert!(!alive, "the SIGTERM-ignoring child outlived its supervisor");
}

#[test]
fn status_without_a_supervisor_fails_cleanly() {
    let out = Command::new(demait())
        .args(["status", "--iox-prefix", &format!("dmsupnone{}_", std::process::id()), "--timeout-s", "0.3"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no supervisor answered"), "{}", String::from_utf8_lossy(&out.stderr));
}
