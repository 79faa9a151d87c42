//! Launch files and the process supervisor.
//!
//! A launch file (TOML, strict) lists the processes of one robot — or, for a simulated mission,
//! of the whole team and the simulator:
//!
//! ```toml
//! [supervisor]
//! stop_grace_s = 3.0          # SIGTERM, then SIGKILL after this long
//! primary = "sim"             # the run ends when this process exits (omit: run until SIGTERM)
//!
//! [[process]]
//! name = "a0_estimator"       # unique
//! binary = "demait-estimator" # next to `demait`, or a path, or on PATH
//! args = ["--agent", "0"]
//! config = "config/a0_estimator.toml"   # passed as --config (relative to the launch file)
//! restart = "on-failure"      # never | on-failure | always
//! backoff_ms = 200            # first restart delay, doubled per restart in the window
//! max_restarts = 5            # within restart_window_s, then the process stays down
//! restart_window_s = 60.0
//! env = { RUST_LOG = "info" }
//! ```

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// When a process is restarted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Never.
    Never,
    /// When it exits non-zero or is killed by a signal.
    #[default]
    OnFailure,
    /// Whenever it exits.
    Always,
}

/// Supervisor settings of a launch file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorSection {
    /// Seconds between SIGTERM and SIGKILL when stopping.
    pub stop_grace_s: f64,
    /// The process whose exit ends the run (a simulated mission's simulator).
    pub primary: Option<String>,
}

impl Default for SupervisorSection {
    fn default() -> Self {
        Self { stop_grace_s: 3.0, primary: None }
    }
}

/// One supervised process.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessSpec {
    /// Unique name (logs, `demait swap`).
    pub name: String,
    /// Binary: a path, or a name looked up next to `demait` and then on PATH.
    pub binary: String,
    /// Arguments.
    #[serde(default)]
    pub args: Vec<String>,
    /// Config file passed as `--config` (relative paths are relative to the launch file).
    #[serde(default)]
    pub config: Option<PathBuf>,
    /// Restart policy.
    #[serde(default)]
    pub restart: RestartPolicy,
    /// First restart delay (ms), doubled for each restart inside the window.
    #[serde(default = "default_backoff_ms")]
    pub backoff_ms: u64,
    /// Restarts allowed inside the window before the process stays down.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// The restart-counting window (s).
    #[serde(default = "default_window_s")]
    pub restart_window_s: f64,
    /// Extra environment.
    #[serde(default)]
    pub env: BTreeMap<String, String>,
}

fn default_backoff_ms() -> u64 {
    200
}
fn default_max_restarts() -> u32 {
    5
}
fn default_window_s() -> f64 {
    60.0
}

/// A launch file.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct LaunchFile {
    /// Supervisor settings.
    #[serde(default)]
    pub supervisor: SupervisorSection,
    /// The processes, started in this order.
    #[serde(default, rename = "process")]
    pub processes: Vec<ProcessSpec>,
}

impl LaunchFile {
    /// Reads a launch file strictly (unknown keys are errors naming line and key).
    pub fn load(path: &Path) -> Result<Self, runtime::ConfigError> {
        runtime::load_config(path)
    }
}

/// Resolves a binary name: a path as is, else next to the running executable, else PATH.
pub fn resolve_binary(binary: &str) -> PathBuf {
    let as_path = Path::new(binary);
    if as_path.components().count() > 1 {
        return as_path.to_path_buf();
    }
    if let Ok(exe) = std::env::current_exe() {
        if let Some(dir) = exe.parent() {
            let candidate = dir.join(binary);
            if candidate.exists() {
                return candidate;
            }
        }
    }
    as_path.to_path_buf()
}

/// Something the supervisor did, for the log and the mission report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SupervisorEvent {
    /// Seconds since the supervisor started.
    pub t_s: f64,
    /// Process name.
    pub process: String,
    /// `started`, `exited`, `restarting`, `gave_up`, `stopping`, `killed`.
    pub what: String,
    /// Exit code, signal or reason.
    pub cause: String,
}

struct Running {
    spec: ProcessSpec,
    child: Option<Child>,
    restarts: Vec<Instant>,
    restart_at: Option<Instant>,
    gave_up: bool,
}

/// Starts, reaps, restarts and stops the processes of a launch file.
pub struct Supervisor {
    base_dir: PathBuf,
    section: SupervisorSection,
    running: Vec<Running>,
    started: Instant,
    /// Every event so far.
    pub events: Vec<SupervisorEvent>,
    /// Total restarts performed.
    pub restarts: u64,
}

impl Supervisor {
    /// A supervisor for a launch file whose relative paths resolve against `base_dir`.
    pub fn new(launch: LaunchFile, base_dir: PathBuf) -> Self {
        let running = launch
            .processes
            .into_iter()
            .map(|spec| Running { spec, child: None, restarts: Vec::new(), restart_at: None, gave_up: false })
            .collect();
        Self { base_dir, section: launch.supervisor, running, started: Instant::now(), events: Vec::new(), restarts: 0 }
    }

    fn log(&mut self, process: &str, what: &str, cause: String) {
        let t_s = self.started.elapsed().as_secs_f64();
        // Routine starts and clean exits are debug; anything a user must notice is a warning.
        let routine = what == "started" || (what == "exited" && cause == "exit code 0");
        if routine {
            tracing::debug!(process, what, cause = %cause, "supervisor");
        } else {
            tracing::warn!(process, what, cause = %cause, "supervisor");
        }
        self.events.push(SupervisorEvent { t_s, process: process.to_string(), what: what.to_string(), cause });
    }

    fn spawn(base_dir: &Path, spec: &ProcessSpec) -> std::io::Result<Child> {
        let mut cmd = Command::new(resolve_binary(&spec.binary));
        cmd.args(&spec.args);
        if let Some(config) = &spec.config {
            cmd.arg("--config").arg(base_dir.join(config));
        }
        cmd.envs(&spec.env).stdin(Stdio::null());
        cmd.spawn()
    }

    /// Starts every process in order.
    pub fn start_all(&mut self) -> std::io::Result<()> {
        for i in 0..self.running.len() {
            self.start(i)?;
        }
        Ok(())
    }

    fn start(&mut self, index: usize) -> std::io::Result<()> {
        let child = Self::spawn(&self.base_dir, &self.running[index].spec)?;
        let pid = child.id();
        self.running[index].child = Some(child);
        let name = self.running[index].spec.name.clone();
        self.log(&name, "started", format!("pid {pid}"));
        Ok(())
    }

    /// The pid of a running process.
    pub fn pid(&self, name: &str) -> Option<u32> {
        self.running.iter().find(|r| r.spec.name == name).and_then(|r| r.child.as_ref().map(Child::id))
    }

    /// Reaps exited children and restarts them per policy. Returns true when the primary exited.
    pub fn poll(&mut self) -> bool {
        let mut primary_exited = false;
        let now = Instant::now();
        for i in 0..self.running.len() {
            let status = match self.running[i].child.as_mut().map(|c| c.try_wait()) {
                Some(Ok(Some(status))) => status,
                _ => {
                    if self.running[i].restart_at.is_some_and(|t| now >= t) {
                        self.running[i].restart_at = None;
                        if let Err(e) = self.start(i) {
                            let name = self.running[i].spec.name.clone();
                            self.log(&name, "gave_up", format!("cannot start: {e}"));
                            self.running[i].gave_up = true;
                        }
                    }
                    continue;
                }
            };
            self.running[i].child = None; // reaped: an unreaped child still looks alive to iceoryx2
            let name = self.running[i].spec.name.clone();
            let cause = describe(status);
            self.log(&name, "exited", cause);
            if self.section.primary.as_deref() == Some(name.as_str()) {
                primary_exited = true;
                continue;
            }
            let failed = !status.success();
            let spec = &self.running[i].spec;
            let wants = match spec.restart {
                RestartPolicy::Never => false,
                RestartPolicy::OnFailure => failed,
                RestartPolicy::Always => true,
            };
            if !wants {
                continue;
            }
            let window = Duration::from_secs_f64(spec.restart_window_s.max(0.0));
            let (max, backoff) = (spec.max_restarts, spec.backoff_ms);
            let entry = &mut self.running[i];
            entry.restarts.retain(|t| now.duration_since(*t) <= window);
            if entry.restarts.len() as u32 >= max {
                entry.gave_up = true;
                self.log(&name, "gave_up", format!("{max} restarts within {window:?}"));
                continue;
            }
            let delay = Duration::from_millis(backoff.saturating_mul(1 << entry.restarts.len().min(16)));
            entry.restarts.push(now);
            entry.restart_at = Some(now + delay);
            self.restarts += 1;
            self.log(&name, "restarting", format!("in {} ms", delay.as_millis()));
        }
        primary_exited
    }

    /// Sends a signal to a process by name.
    pub fn signal(&self, name: &str, signal: i32) -> bool {
        match self.pid(name) {
            Some(pid) => unsafe { libc::kill(pid as i32, signal) == 0 },
            None => false,
        }
    }

    /// SIGTERM to all, wait up to the grace period, SIGKILL what is left, reap everything.
    pub fn stop_all(&mut self) {
        let grace = Duration::from_secs_f64(self.section.stop_grace_s.max(0.0));
        for r in &mut self.running {
            r.restart_at = None;
            if let Some(child) = &r.child {
                unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            }
        }
        let deadline = Instant::now() + grace;
        loop {
            let mut alive = 0;
            for i in 0..self.running.len() {
                if let Some(child) = self.running[i].child.as_mut() {
                    match child.try_wait() {
                        Ok(Some(status)) => {
                            self.running[i].child = None;
                            let name = self.running[i].spec.name.clone();
                            self.log(&name, "exited", describe(status));
                        }
                        _ => alive += 1,
                    }
                }
            }
            if alive == 0 {
                return;
            }
            if Instant::now() >= deadline {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        for i in 0..self.running.len() {
            if let Some(mut child) = self.running[i].child.take() {
                let _ = child.kill();
                let _ = child.wait();
                let name = self.running[i].spec.name.clone();
                self.log(&name, "killed", "did not stop within the grace period".into());
            }
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        if self.running.iter().any(|r| r.child.is_some()) {
            self.stop_all();
        }
    }
}

fn describe(status: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit code {code}"),
        (None, Some(sig)) => format!("signal {sig}"),
        _ => "unknown".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn launch_file_is_strict() {
        let ok: LaunchFile = toml::from_str(
            "[supervisor]\nprimary = \"sim\"\n[[process]]\nname = \"x\"\nbinary = \"true\"\nrestart = \"always\"\n",
        )
        .unwrap();
        assert_eq!(ok.processes[0].restart, RestartPolicy::Always);
        assert_eq!(ok.processes[0].backoff_ms, 200);
        assert!(toml::from_str::<LaunchFile>("[[process]]\nname = \"x\"\nbinary = \"true\"\nbogus = 1\n").is_err());
    }

    #[test]
    fn restarts_on_failure_with_backoff_then_gives_up() {
        let launch = LaunchFile {
            supervisor: SupervisorSection::default(),
            processes: vec![ProcessSpec {
                name: "crash".into(),
                binary: "false".into(),
                args: vec![],
                config: None,
                restart: RestartPolicy::OnFailure,
                backoff_ms: 10,
                max_restarts: 3,
                restart_window_s: 60.0,
                env: BTreeMap::new(),
            }],
        };
        let mut sup = Supervisor::new(launch, PathBuf::from("."));
        sup.start_all().unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline && !sup.running[0].gave_up {
            sup.poll();
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(sup.restarts, 3);
        assert!(sup.running[0].gave_up);
        let started = sup.events.iter().filter(|e| e.what == "started").count();
        assert_eq!(started, 4);
    }

    #[test]
    fn stop_all_terminates_and_reaps() {
        let launch = LaunchFile {
            supervisor: SupervisorSection { stop_grace_s: 2.0, primary: None },
            processes: vec![ProcessSpec {
                name: "sleeper".into(),
                binary: "sleep".into(),
                args: vec!["30".into()],
                config: None,
                restart: RestartPolicy::Always,
                backoff_ms: 10,
                max_restarts: 3,
                restart_window_s: 60.0,
                env: BTreeMap::new(),
            }],
        };
        let mut sup = Supervisor::new(launch, PathBuf::from("."));
        sup.start_all().unwrap();
        let t = Instant::now();
        sup.stop_all();
        assert!(t.elapsed() < Duration::from_secs(2));
        assert!(sup.pid("sleeper").is_none());
        assert!(sup.events.iter().any(|e| e.what == "exited" && e.cause == "signal 15"));
    }
}
