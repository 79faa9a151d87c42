//! Launch files and the process supervisor.
//!
//! A launch file (TOML, strict: an unknown key is an error naming its line) lists the processes of
//! one robot — or, for a simulated mission, of the whole team and the simulator:
//!
//! ```toml
//! [supervisor]
//! stop_grace_s = 3.0          # SIGTERM, then SIGKILL after this long (per process: stop_timeout_ms)
//! primary = "sim"             # the run ends when this process exits (omit: run until SIGTERM)
//! iox_prefix = "demait_"      # iceoryx2 prefix of the processes (also given to them as $DEMAIT_IOX_PREFIX)
//! agents = [0]                # robots whose services are pre-created (omit: every `--agent N` in args)
//! event_log = "events.jsonl"  # every event as a JSON line (relative to the launch file)
//! mission_epoch = "2025-06-01T00:00:00Z"  # flight: the team's time base (below)
//!
//! [[process]]
//! name = "a0_estimator"       # unique
//! binary = "demait-estimator" # next to `demait`, or a path, or on PATH
//! args = ["--agent", "0"]
//! config = "config/a0_estimator.toml"   # passed as --config (relative to the launch file)
//! restart = "on-failure"      # never | on-failure | always
//! backoff_ms = 200            # first restart delay ...
//! backoff_multiplier = 2.0    # ... times this per restart already inside the window ...
//! backoff_max_ms = 10000      # ... at most this
//! max_restarts = 5            # within restart_window_s, then the process stays down ("gave up")
//! restart_window_s = 60.0
//! heartbeat_deadline_ms = 3000  # no Health from its pid for this long: hung, SIGKILL, restart per policy
//! env = { RUST_LOG = "info" }
//! ```
//!
//! The [`Supervisor`] starts the processes in order, reaps every child (`waitpid`: an unreaped
//! child still looks alive to iceoryx2), restarts them per policy with back-off, kills a hung one
//! (no heartbeat within its deadline) with SIGKILL, stops with SIGTERM then SIGKILL, and logs every
//! event with its cause (tracing, and the optional event log). With `ipc = true` (the default) it
//! also owns an iceoryx2 node that pre-creates every service of its robots (so services outlive
//! stage restarts), watches the `health` services, removes dead nodes' iceoryx2 resources after
//! every reaped child and periodically, and serves the control service ([`crate::control`]).
//!
//! **Time base.** With `mission_epoch` (RFC 3339 UTC, the same in every robot's launch file) every
//! child is given it as `$DEMAIT_MISSION_EPOCH` and counts mission time on the real-time clock
//! from it, so robots and processes started at different times share stamps (the clocks must be
//! on GPS time: README, "Flying it"); the supervisor refuses to start on a clock that reads before
//! the epoch. Without it the children are given the supervisor's start on `CLOCK_MONOTONIC`
//! (`$DEMAIT_EPOCH_ORIGIN_NS`): one time base on this host across restarts, none across robots.
//! A child's own `--mission-epoch` / `--epoch-origin-ns` argument wins.

use crate::control::{self, ControlRequest, ControlResponse, ProcessStatus};
use iceoryx2::node::NodeView;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use ipc_types::{Health, Topic};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// When a process is restarted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Never.
    Never,
    /// When it exits non-zero, is killed by a signal, or is killed as hung.
    #[default]
    OnFailure,
    /// Whenever it exits (also with code 0).
    Always,
}

/// Supervisor settings of a launch file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorSection {
    /// Seconds between SIGTERM and SIGKILL when stopping a process without its own
    /// `stop_timeout_ms`. 3 s: a stage's clean exit (drop ports, flush logs) takes milliseconds;
    /// the rest is margin for a loaded machine.
    pub stop_grace_s: f64,
    /// The process whose exit ends the run (a simulated mission's simulator); `None`: run until
    /// SIGTERM/SIGINT.
    pub primary: Option<String>,
    /// Attach to iceoryx2 (pre-create services, watch heartbeats, clean dead nodes, serve the
    /// control service). true; false only for launch files of processes that do not use iceoryx2.
    pub ipc: bool,
    /// iceoryx2 resource prefix of the supervised processes, given to every child as
    /// `$DEMAIT_IOX_PREFIX` (a child's own `--iox-prefix` argument wins, so it must agree). `None`:
    /// the supervisor's own `$DEMAIT_IOX_PREFIX`, else iceoryx2's default.
    pub iox_prefix: Option<String>,
    /// Robots whose services are pre-created and whose `health` is watched. Empty: every robot
    /// named by an `--agent N` argument of a process.
    pub agents: Vec<u32>,
    /// Supervisor loop period (ms): reaping, deadlines, back-off, control requests. 10 ms: back-off
    /// and heartbeat deadlines resolve to well under their 100 ms scale at negligible CPU.
    pub poll_period_ms: u64,
    /// Period of the scan for dead iceoryx2 nodes (ms), besides the scan after every reaped child.
    /// 1000 ms: catches nodes of processes this supervisor did not start, at ~0.1 ms per scan.
    pub dead_node_scan_ms: u64,
    /// File every event is appended to as a JSON line (relative to the launch file); `None`: the
    /// tracing log only.
    pub event_log: Option<PathBuf>,
    /// The team's mission epoch (RFC 3339 UTC, e.g. `"2025-06-01T00:00:00Z"`, the same for every
    /// robot): the children's mission time is the real-time clock minus it. `None`: the
    /// supervisor's start on this host's monotonic clock (not shared with other robots).
    pub mission_epoch: Option<MissionEpoch>,
}

/// A mission epoch as written in a launch file, checked when the file is read (a malformed one is
/// a config error naming its line).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct MissionEpoch {
    text: String,
    unix_ns: u64,
}

impl MissionEpoch {
    /// The epoch as written (what the children are given).
    pub fn as_str(&self) -> &str {
        &self.text
    }

    /// Nanoseconds since the Unix epoch.
    pub fn unix_ns(&self) -> u64 {
        self.unix_ns
    }
}

impl TryFrom<String> for MissionEpoch {
    type Error = runtime::EpochError;
    fn try_from(text: String) -> Result<Self, Self::Error> {
        let unix_ns = runtime::parse_mission_epoch(&text)?;
        Ok(Self { text, unix_ns })
    }
}

impl From<MissionEpoch> for String {
    fn from(epoch: MissionEpoch) -> Self {
        epoch.text
    }
}

impl Default for SupervisorSection {
    fn default() -> Self {
        Self {
            stop_grace_s: 3.0,
            primary: None,
            ipc: true,
            iox_prefix: None,
            agents: Vec::new(),
            poll_period_ms: 10,
            dead_node_scan_ms: 1000,
            event_log: None,
            mission_epoch: None,
        }
    }
}

/// One supervised process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessSpec {
    /// Unique name (logs, `demait ctl`, `demait swap`); at most 47 bytes.
    pub name: String,
    /// Binary: a path, or a name looked up next to `demait` and then on PATH.
    pub binary: String,
    /// Arguments, before the `--config` the supervisor appends.
    #[serde(default)]
    pub args: Vec<String>,
    /// Config file passed as `--config` (relative paths are relative to the launch file).
    #[serde(default)]
    pub config: Option<PathBuf>,
    /// Restart policy. Default `on-failure`: a stage that ends cleanly was asked to.
    #[serde(default)]
    pub restart: RestartPolicy,
    /// First restart delay (ms). Default 200 ms: a crash loop costs at most a few starts per second.
    #[serde(default = "default_backoff_ms")]
    pub backoff_ms: u64,
    /// Factor applied to the delay for each restart already inside the window (≥ 1). Default 2:
    /// exponential back-off, a flapping stage quickly stops hogging the CPU.
    #[serde(default = "default_backoff_multiplier")]
    pub backoff_multiplier: f64,
    /// Largest restart delay (ms). Default 10 000 ms: a stage that recovers is back within 10 s.
    #[serde(default = "default_backoff_max_ms")]
    pub backoff_max_ms: u64,
    /// Restarts allowed inside the window; one more failure and the process stays down ("gave
    /// up") until `demait ctl start`. Default 5.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// The restart-counting window (s): restarts older than this are forgotten. Default 60 s.
    #[serde(default = "default_window_s")]
    pub restart_window_s: f64,
    /// Heartbeat deadline (ms): with no `ipc_types::Health` from this process's pid on its robot's
    /// `health` service for this long, it is hung: SIGKILL, then restart per policy. `None`: not
    /// watched (lockstep stages only beat on simulator ticks; processes without iceoryx2).
    #[serde(default)]
    pub heartbeat_deadline_ms: Option<u64>,
    /// Time allowed for the first heartbeat after a start (ms). `None`: the heartbeat deadline.
    #[serde(default)]
    pub heartbeat_startup_ms: Option<u64>,
    /// SIGTERM → SIGKILL delay for this process (ms). `None`: `[supervisor] stop_grace_s`.
    #[serde(default)]
    pub stop_timeout_ms: Option<u64>,
    /// Extra environment.
    #[serde(default)]
    pub env: BTreeMap<String, String>,
    /// How a hot swap replaces this process (see [`SwapMode`]).
    #[serde(default)]
    pub swap_mode: SwapMode,
}

/// How [`Supervisor::swap`] replaces a process.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SwapMode {
    /// Start the replacement, stop the old instance once the new one is ready: no gap in its
    /// outputs. For stages that own nothing but their iceoryx2 ports.
    #[default]
    MakeBeforeBreak,
    /// Stop the old instance, then start the replacement: for a stage that owns a device (a UDP
    /// port, a serial line) that two instances cannot hold at once (controller, radio gateway,
    /// a sensor ingest on a serial port). Under the lockstep clock the gap costs no simulated
    /// time (the clock waits for the replacement, as after a crash); in flight it is the
    /// replacement's start-up time.
    BreakBeforeMake,
}

fn default_backoff_ms() -> u64 {
    200
}
fn default_backoff_multiplier() -> f64 {
    2.0
}
fn default_backoff_max_ms() -> u64 {
    10_000
}
fn default_max_restarts() -> u32 {
    5
}
fn default_window_s() -> f64 {
    60.0
}

impl ProcessSpec {
    /// A spec with the defaults of a launch file (for code that writes launch files).
    pub fn new(name: impl Into<String>, binary: impl Into<String>) -> Self {
        Self {
            name: name.into(),
            binary: binary.into(),
            args: Vec::new(),
            config: None,
            restart: RestartPolicy::default(),
            backoff_ms: default_backoff_ms(),
            backoff_multiplier: default_backoff_multiplier(),
            backoff_max_ms: default_backoff_max_ms(),
            max_restarts: default_max_restarts(),
            restart_window_s: default_window_s(),
            heartbeat_deadline_ms: None,
            heartbeat_startup_ms: None,
            stop_timeout_ms: None,
            env: BTreeMap::new(),
            swap_mode: SwapMode::default(),
        }
    }

    /// The delay before the restart that follows `restarts_in_window` earlier ones.
    pub fn backoff(&self, restarts_in_window: usize) -> Duration {
        let factor = self.backoff_multiplier.max(1.0).powi(restarts_in_window.min(64) as i32);
        let ms = (self.backoff_ms as f64 * factor).min(self.backoff_max_ms as f64);
        Duration::from_millis(ms.max(0.0) as u64)
    }

    /// The robot named by an `--agent N` argument.
    pub fn agent(&self) -> Option<u32> {
        self.args.windows(2).find(|w| w[0] == "--agent").and_then(|w| w[1].parse().ok())
    }
}

/// A launch file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct LaunchFile {
    /// Supervisor settings.
    #[serde(default)]
    pub supervisor: SupervisorSection,
    /// The processes, started in this order.
    #[serde(default, rename = "process")]
    pub processes: Vec<ProcessSpec>,
}

/// Why a launch file cannot be run.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// Two processes share a name.
    #[error("launch file: process name {0:?} is used twice")]
    DuplicateName(String),
    /// A name is empty or longer than the control service carries.
    #[error("launch file: process name {0:?} must be 1 to {max} bytes", max = control::NAME_BYTES - 1)]
    BadName(String),
    /// More processes than one status answer describes.
    #[error("launch file: {0} processes, at most {max}", max = control::MAX_PROCESSES)]
    TooMany(usize),
    /// `primary` names no process.
    #[error("launch file: primary {0:?} is not a process")]
    UnknownPrimary(String),
    /// A value out of range.
    #[error("launch file: process {process:?}: {what}")]
    Invalid {
        /// The process.
        process: String,
        /// What is wrong.
        what: String,
    },
}

impl LaunchFile {
    /// Reads a launch file strictly (unknown keys are errors naming line and key).
    pub fn load(path: &Path) -> Result<Self, runtime::ConfigError> {
        runtime::load_config(path)
    }

    /// Checks what the types cannot: unique names, the primary, ranges.
    pub fn validate(&self) -> Result<(), LaunchError> {
        if self.processes.len() > control::MAX_PROCESSES {
            return Err(LaunchError::TooMany(self.processes.len()));
        }
        let mut seen = std::collections::BTreeSet::new();
        for p in &self.processes {
            if p.name.is_empty() || p.name.len() >= control::NAME_BYTES {
                return Err(LaunchError::BadName(p.name.clone()));
            }
            if !seen.insert(p.name.as_str()) {
                return Err(LaunchError::DuplicateName(p.name.clone()));
            }
            let invalid = |what: &str| Err(LaunchError::Invalid { process: p.name.clone(), what: what.into() });
            if !(p.backoff_multiplier >= 1.0 && p.backoff_multiplier.is_finite()) {
                return invalid("backoff_multiplier must be a finite number ≥ 1");
            }
            if !(p.restart_window_s >= 0.0 && p.restart_window_s.is_finite()) {
                return invalid("restart_window_s must be a finite number ≥ 0");
            }
            if p.heartbeat_deadline_ms == Some(0) {
                return invalid("heartbeat_deadline_ms must be > 0 (omit it to not watch heartbeats)");
            }
            if p.heartbeat_deadline_ms.is_some() && !self.supervisor.ipc {
                return invalid("heartbeat_deadline_ms needs [supervisor] ipc = true");
            }
        }
        if let Some(primary) = &self.supervisor.primary {
            if !seen.contains(primary.as_str()) {
                return Err(LaunchError::UnknownPrimary(primary.clone()));
            }
        }
        Ok(())
    }

    /// The robots whose services the supervisor pre-creates and watches.
    pub fn agents(&self) -> Vec<u32> {
        let mut agents: Vec<u32> = if self.supervisor.agents.is_empty() {
            self.processes.iter().filter_map(ProcessSpec::agent).collect()
        } else {
            self.supervisor.agents.clone()
        };
        agents.sort_unstable();
        agents.dedup();
        agents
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
    /// Process name (`supervisor` for the supervisor's own events).
    pub process: String,
    /// `started`, `exited`, `restarting`, `gave_up`, `hung`, `stopping`, `killed`, `cleaned`,
    /// `control`, `error`.
    pub what: String,
    /// Exit code, signal or reason.
    pub cause: String,
}

/// Why the supervisor could not start.
/// Why a hot swap could not start.
#[derive(Debug, thiserror::Error)]
pub enum SwapError {
    /// No process of that name.
    #[error("no process {0:?}")]
    UnknownProcess(String),
    /// The process is not running (stopped, backing off, gave up, or being stopped).
    #[error("{0:?} is not running")]
    NotRunning(String),
    /// A swap of this process is still in progress.
    #[error("a swap of {0:?} is in progress")]
    InProgress(String),
    /// Swapping needs the supervisor attached to iceoryx2 (`[supervisor] ipc = true`) to see the
    /// replacement's health.
    #[error("hot swap needs [supervisor] ipc = true")]
    NoIpc,
    /// The replacement could not be started.
    #[error(transparent)]
    Spawn(SupervisorError),
}

#[derive(Debug, thiserror::Error)]
pub enum SupervisorError {
    /// The launch file is inconsistent.
    #[error(transparent)]
    Launch(#[from] LaunchError),
    /// iceoryx2 could not be attached.
    #[error("supervisor iceoryx2: {0}")]
    Ipc(String),
    /// A process could not be spawned.
    #[error("cannot start {process:?} ({binary}): {source}")]
    Spawn {
        /// The process.
        process: String,
        /// The resolved binary.
        binary: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The event log could not be opened.
    #[error("cannot open event log {path}: {source}")]
    EventLog {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The real-time clock reads before the launch file's mission epoch (not synchronised).
    #[error("launch file mission_epoch {epoch}: {source}")]
    Clock {
        /// The epoch as written.
        epoch: String,
        /// What the clock reads.
        source: runtime::EpochError,
    },
}

/// What to do once a process we signalled is gone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AfterExit {
    /// Apply the restart policy.
    Policy,
    /// Start it again at once (commanded restart).
    Restart,
    /// Keep it down (commanded stop, or the supervisor is shutting down).
    StayDown,
    /// Swapped out: the pending replacement takes its place.
    SwapIn,
    /// Swapped out break-before-make: start the replacement spec now.
    StartReplacement,
}

/// A make-before-break replacement waiting to take over (see [`Supervisor::swap`]).
struct PendingSwap {
    child: Child,
    spec: ProcessSpec,
    epoch: u32,
    ready: bool,
}

/// The `--epoch E` in a process's arguments (0 when absent).
fn epoch_of(args: &[String]) -> u32 {
    args.iter().position(|a| a == "--epoch").and_then(|i| args.get(i + 1)).and_then(|e| e.parse().ok()).unwrap_or(0)
}

/// `args` with `--epoch` set to `epoch`.
fn with_epoch(args: &[String], epoch: u32) -> Vec<String> {
    let mut out = Vec::with_capacity(args.len() + 2);
    let mut skip = false;
    for a in args {
        if skip {
            skip = false;
        } else if a == "--epoch" {
            skip = true;
        } else {
            out.push(a.clone());
        }
    }
    out.extend(["--epoch".to_string(), epoch.to_string()]);
    out
}

struct Managed {
    spec: ProcessSpec,
    child: Option<Child>,
    /// Pid of the current or last child (for dead-node log lines).
    last_pid: u32,
    state: u32,
    state_since: Instant,
    /// Policy restarts inside the window.
    window: Vec<Instant>,
    /// Restarts performed (policy and commanded).
    restarts: u32,
    restart_at: Option<Instant>,
    last_cause: String,
    started_at: Instant,
    last_heartbeat: Option<Instant>,
    /// Why we signalled the current child, appended to its exit cause.
    kill_reason: Option<String>,
    /// SIGTERM sent; SIGKILL at this instant.
    kill_at: Option<Instant>,
    after_exit: AfterExit,
    /// A replacement started by [`Supervisor::swap`], not yet in charge.
    swap: Option<PendingSwap>,
    /// A break-before-make replacement (spec, epoch), started once the old instance is gone.
    replacement: Option<(ProcessSpec, u32)>,
    /// Swaps completed.
    swaps: u32,
    /// CPU time and peak memory of every reaped incarnation (restarts and swaps included).
    usage: ResourceUsage,
}

impl Managed {
    fn new(spec: ProcessSpec) -> Self {
        let now = Instant::now();
        Self {
            spec,
            child: None,
            last_pid: 0,
            state: control::state::NOT_STARTED,
            state_since: now,
            window: Vec::new(),
            restarts: 0,
            restart_at: None,
            last_cause: String::new(),
            started_at: now,
            last_heartbeat: None,
            kill_reason: None,
            kill_at: None,
            after_exit: AfterExit::Policy,
            swap: None,
            replacement: None,
            swaps: 0,
            usage: ResourceUsage::default(),
        }
    }

    fn set_state(&mut self, state: u32) {
        if self.state != state {
            self.state = state;
            self.state_since = Instant::now();
        }
    }
}

/// The supervisor's iceoryx2 side.
struct IpcSide {
    node: Node<ipc::Service>,
    /// Pre-created services, held so they outlive stage restarts.
    _services: Vec<Box<dyn core::fmt::Debug>>,
    health: Vec<(u32, Subscriber<ipc::Service, Health, ()>)>,
    server: Server<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    _control: control::ControlService,
    last_scan: Instant,
}

fn ipc_error(what: &str, e: impl core::fmt::Debug) -> SupervisorError {
    SupervisorError::Ipc(format!("{what}: {e:?}"))
}

/// Opens every per-robot topic of `agent` (and, for a lockstep run, the team topics).
fn precreate(node: &Node<ipc::Service>, agent: u32, team: bool, out: &mut Vec<Box<dyn core::fmt::Debug>>) -> Result<(), SupervisorError> {
    macro_rules! open {
        ($($open:ident),*) => {
            $( out.push(Box::new(ipc_types::$open(node, agent).map_err(|e| ipc_error("pre-create", e))?)); )*
        };
    }
    open!(
        open_raw_sensor,
        open_measurement,
        open_team_measurement,
        open_vehicle_state,
        open_neighbor_state,
        open_belief,
        open_clustered_belief,
        open_estimate,
        open_mle_out,
        open_mle_in,
        open_waypoints,
        open_trajectory,
        open_health
    );
    if team {
        open!(open_clock_tick, open_tick_ack, open_ground_truth);
    }
    Ok(())
}

impl IpcSide {
    fn attach(launch: &LaunchFile) -> Result<Self, SupervisorError> {
        let config = runtime::iox::config(launch.supervisor.iox_prefix.as_deref()).map_err(|e| ipc_error("config", e))?;
        let node = NodeBuilder::new()
            .name(&NodeName::new("supervisor").map_err(|e| ipc_error("node name", e))?)
            .config(&config)
            // The supervisor handles SIGTERM/SIGINT itself (stop everything, then exit).
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| ipc_error("node", e))?;
        let lockstep = launch.processes.iter().any(|p| p.args.iter().any(|a| a == "--lockstep"));
        let mut services: Vec<Box<dyn core::fmt::Debug>> = Vec::new();
        let mut health = Vec::new();
        for (i, agent) in launch.agents().into_iter().enumerate() {
            precreate(&node, agent, lockstep && i == 0, &mut services)?;
            let service = ipc_types::open_health(&node, agent).map_err(|e| ipc_error("health", e))?;
            // A raw subscriber, not the runtime's epoch filter: during a hot swap the old instance
            // must keep counting as alive until it is stopped.
            let subscriber = service
                .data
                .subscriber_builder()
                .buffer_size(ipc_types::HealthTopic::QOS.buffer)
                .create()
                .map_err(|e| ipc_error("health subscriber", e))?;
            health.push((agent, subscriber));
            services.push(Box::new(service));
        }
        let control_service = control::open_control(&node).map_err(|e| ipc_error("control", e))?;
        let server = control_service.server_builder().create().map_err(|e| ipc_error("control server", e))?;
        Ok(Self { node, _services: services, health, server, _control: control_service, last_scan: Instant::now() })
    }
}

/// Starts, watches, reaps, restarts and stops the processes of a launch file.
pub struct Supervisor {
    base_dir: PathBuf,
    launch: LaunchFile,
    running: Vec<Managed>,
    started: Instant,
    ipc: Option<IpcSide>,
    event_log: Option<std::fs::File>,
    /// Every event so far.
    pub events: Vec<SupervisorEvent>,
    /// Total restarts performed.
    pub restarts: u64,
    /// When the children's peak memory was last sampled.
    memory_sampled: Option<Instant>,
    /// `CLOCK_MONOTONIC` at the supervisor's start (ns): the children's epoch without a mission epoch.
    origin_monotonic_ns: u64,
    /// Per supervised robot, the teammate clocks of its newest `Health` that carried any (the
    /// radio gateway's).
    teammate_clocks: BTreeMap<u32, Vec<ipc_types::TeammateClock>>,
}

/// How often [`Supervisor::poll`] reads the children's peak memory (`VmHWM`).
const MEMORY_SAMPLE_PERIOD: Duration = Duration::from_secs(1);

/// Peak resident memory of a live process (`VmHWM` in `/proc/<pid>/status`, bytes).
fn peak_rss_bytes(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.trim_start_matches("VmHWM:").trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib.saturating_mul(1024))
}

impl Supervisor {
    /// A supervisor for a launch file whose relative paths resolve against `base_dir`. Nothing
    /// runs until [`Supervisor::start_all`].
    pub fn new(launch: LaunchFile, base_dir: PathBuf) -> Self {
        let running = launch.processes.iter().cloned().map(Managed::new).collect();
        Self {
            base_dir,
            launch,
            running,
            started: Instant::now(),
            ipc: None,
            event_log: None,
            events: Vec::new(),
            restarts: 0,
            memory_sampled: None,
            origin_monotonic_ns: runtime::monotonic_ns(),
            teammate_clocks: BTreeMap::new(),
        }
    }

    fn log(&mut self, process: &str, what: &str, cause: String) {
        let t_s = self.started.elapsed().as_secs_f64();
        // Routine starts and clean exits are debug; anything a user must notice is a warning.
        let routine = what == "started" || what == "control" || (what == "exited" && cause == "exit code 0");
        if routine {
            tracing::debug!(process, what, cause = %cause, "supervisor");
        } else if process == "supervisor" && (what == "attached" || what == "stopping") {
            tracing::info!(process, what, cause = %cause, "supervisor");
        } else {
            tracing::warn!(process, what, cause = %cause, "supervisor");
        }
        let event = SupervisorEvent { t_s, process: process.to_string(), what: what.to_string(), cause };
        if let Some(file) = &mut self.event_log {
            if let Ok(line) = serde_json::to_string(&event) {
                let _ = writeln!(file, "{line}");
            }
        }
        self.events.push(event);
    }

    fn spawn(&self, index: usize) -> Result<Child, SupervisorError> {
        self.spawn_spec(&self.running[index].spec)
    }

    fn spawn_spec(&self, spec: &ProcessSpec) -> Result<Child, SupervisorError> {
        let binary = resolve_binary(&spec.binary);
        let mut cmd = Command::new(&binary);
        cmd.args(&spec.args);
        if let Some(config) = &spec.config {
            cmd.arg("--config").arg(self.base_dir.join(config));
        }
        if let Some(prefix) = &self.launch.supervisor.iox_prefix {
            cmd.env(runtime::iox::PREFIX_ENV, prefix);
        }
        match &self.launch.supervisor.mission_epoch {
            Some(epoch) => cmd.env(runtime::clock::MISSION_EPOCH_ENV, epoch.as_str()).env_remove(runtime::clock::EPOCH_ORIGIN_ENV),
            None => cmd
                .env(runtime::clock::EPOCH_ORIGIN_ENV, self.origin_monotonic_ns.to_string())
                .env_remove(runtime::clock::MISSION_EPOCH_ENV),
        };
        cmd.envs(&spec.env).stdin(Stdio::null());
        cmd.spawn().map_err(|source| SupervisorError::Spawn { process: spec.name.clone(), binary: binary.display().to_string(), source })
    }

    /// Validates the launch file, attaches iceoryx2 (pre-creating every service, before any stage
    /// exists), opens the event log, and starts every process in order.
    pub fn start_all(&mut self) -> Result<(), SupervisorError> {
        self.launch.validate()?;
        let time_base = match &self.launch.supervisor.mission_epoch {
            Some(epoch) => {
                let anchor = runtime::ClockReading::now();
                runtime::WallClock::from_mission_epoch(epoch.unix_ns(), anchor)
                    .map_err(|source| SupervisorError::Clock { epoch: epoch.as_str().to_string(), source })?;
                let mission_time_s = (anchor.realtime_unix_ns - epoch.unix_ns()) as f64 * 1e-9;
                format!("time base: CLOCK_REALTIME minus mission epoch {} (mission time {mission_time_s:.3} s)", epoch.as_str())
            }
            None => "time base: the supervisor's start on CLOCK_MONOTONIC (no mission_epoch: not shared with other robots)".to_string(),
        };
        if let Some(path) = &self.launch.supervisor.event_log {
            let path = self.base_dir.join(path);
            let file = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .map_err(|source| SupervisorError::EventLog { path: path.clone(), source })?;
            self.event_log = Some(file);
        }
        self.log("supervisor", "attached", time_base);
        if self.launch.supervisor.ipc && self.ipc.is_none() {
            let side = IpcSide::attach(&self.launch)?;
            let agents = self.launch.agents();
            self.log(
                "supervisor",
                "attached",
                format!("iceoryx2 services of robots {agents:?} pre-created; serving {}", control::CONTROL_SERVICE),
            );
            self.ipc = Some(side);
        }
        for i in 0..self.running.len() {
            self.start(i)?;
        }
        Ok(())
    }

    fn start(&mut self, index: usize) -> Result<(), SupervisorError> {
        let child = self.spawn(index)?;
        let pid = child.id();
        let entry = &mut self.running[index];
        entry.child = Some(child);
        entry.last_pid = pid;
        entry.started_at = Instant::now();
        entry.last_heartbeat = None;
        entry.kill_reason = None;
        entry.kill_at = None;
        entry.restart_at = None;
        entry.after_exit = AfterExit::Policy;
        entry.set_state(control::state::RUNNING);
        let name = entry.spec.name.clone();
        self.log(&name, "started", format!("pid {pid}"));
        Ok(())
    }

    /// Starts a process (after its back-off, or on command); a spawn failure gives up on it.
    fn start_or_give_up(&mut self, index: usize) {
        if let Err(e) = self.start(index) {
            let name = self.running[index].spec.name.clone();
            let cause = e.to_string();
            self.running[index].last_cause = cause.clone();
            self.running[index].set_state(control::state::GAVE_UP);
            self.log(&name, "gave_up", cause);
        }
    }

    /// The pid of a running process.
    pub fn pid(&self, name: &str) -> Option<u32> {
        self.running.iter().find(|r| r.spec.name == name).and_then(|r| r.child.as_ref().map(Child::id))
    }

    /// Reaps exited children and restarts them per policy, kills hung ones, escalates stops,
    /// cleans dead iceoryx2 nodes and answers control requests. Returns true when the primary
    /// exited. Call it every `poll_period_ms`.
    pub fn poll(&mut self) -> bool {
        if self.memory_sampled.is_none_or(|t| t.elapsed() >= MEMORY_SAMPLE_PERIOD) {
            self.sample_memory();
        }
        let mut primary_exited = false;
        let mut reaped = false;
        for i in 0..self.running.len() {
            let (status, usage) = match self.running[i].child.as_mut().and_then(try_reap) {
                Some(reaped) => reaped,
                None => continue,
            };
            reaped = true;
            self.running[i].usage.add(&usage);
            if self.handle_exit(i, status) {
                primary_exited = true;
            }
        }
        self.escalate_stops();
        self.watch_heartbeats();
        self.advance_swaps();
        let now = Instant::now();
        for i in 0..self.running.len() {
            if self.running[i].child.is_none() && self.running[i].restart_at.is_some_and(|t| now >= t) {
                self.running[i].restart_at = None;
                self.start_or_give_up(i);
            }
        }
        self.serve_control();
        self.scan_dead_nodes(reaped);
        primary_exited
    }

    /// Handles a reaped child. Returns true when it was the primary.
    fn handle_exit(&mut self, i: usize, status: std::process::ExitStatus) -> bool {
        let entry = &mut self.running[i];
        entry.child = None; // reaped: an unreaped child still looks alive to iceoryx2
        entry.kill_at = None;
        let mut cause = describe(status);
        // A clean exit stays exactly "exit code 0" (callers compare it); the reason a signalled
        // process was asked to stop is in its `stopping` event.
        if let Some(reason) = entry.kill_reason.take().filter(|_| !status.success()) {
            cause = format!("{cause} ({reason})");
        }
        entry.last_cause = cause.clone();
        let name = entry.spec.name.clone();
        let after = std::mem::replace(&mut entry.after_exit, AfterExit::Policy);
        self.log(&name, "exited", cause.clone());
        if self.launch.supervisor.primary.as_deref() == Some(name.as_str()) {
            self.running[i].set_state(control::state::EXITED);
            return true;
        }
        match after {
            AfterExit::StayDown => {
                self.running[i].set_state(control::state::STOPPED);
                return false;
            }
            AfterExit::Restart => {
                self.running[i].restarts += 1;
                self.restarts += 1;
                self.log(&name, "restarting", "now (commanded restart)".into());
                self.start_or_give_up(i);
                return false;
            }
            AfterExit::SwapIn => {
                if let Some(pending) = self.running[i].swap.take() {
                    let pid = pending.child.id();
                    let entry = &mut self.running[i];
                    entry.child = Some(pending.child);
                    entry.spec = pending.spec;
                    entry.last_pid = pid;
                    entry.started_at = Instant::now();
                    entry.last_heartbeat = Some(Instant::now());
                    entry.swaps += 1;
                    entry.set_state(control::state::RUNNING);
                    let binary = entry.spec.binary.clone();
                    self.log(&name, "swapped", format!("pid {pid} ({binary}, epoch {}) in charge", pending.epoch));
                    return false;
                }
            }
            AfterExit::StartReplacement => {
                if let Some((spec, epoch)) = self.running[i].replacement.take() {
                    self.running[i].spec = spec;
                    if self.start(i).is_ok() {
                        self.running[i].swaps += 1;
                        let pid = self.running[i].last_pid;
                        let binary = self.running[i].spec.binary.clone();
                        self.log(&name, "swapped", format!("pid {pid} ({binary}, epoch {epoch}) in charge (break-before-make)"));
                        return false;
                    }
                    // the replacement cannot even be spawned: the restart policy brings the
                    // process back (with the replacement's spec)
                    self.log(&name, "swap_failed", "the replacement could not be started".into());
                }
            }
            AfterExit::Policy => {}
        }
        let entry = &mut self.running[i];
        let wants = match entry.spec.restart {
            RestartPolicy::Never => false,
            RestartPolicy::OnFailure => !status.success(),
            RestartPolicy::Always => true,
        };
        if !wants {
            entry.set_state(control::state::EXITED);
            return false;
        }
        let now = Instant::now();
        let window = Duration::from_secs_f64(entry.spec.restart_window_s.max(0.0));
        entry.window.retain(|t| now.duration_since(*t) <= window);
        if entry.window.len() >= entry.spec.max_restarts as usize {
            let cause = format!("{} restarts within {} s; last: {cause}", entry.window.len(), entry.spec.restart_window_s);
            entry.last_cause = cause.clone();
            entry.set_state(control::state::GAVE_UP);
            self.log(&name, "gave_up", cause);
            return false;
        }
        let delay = entry.spec.backoff(entry.window.len());
        entry.window.push(now);
        entry.restarts += 1;
        entry.restart_at = Some(now + delay);
        entry.set_state(control::state::BACKING_OFF);
        self.restarts += 1;
        self.log(&name, "restarting", format!("in {} ms after {cause}", delay.as_millis()));
        false
    }

    fn stop_timeout(&self, i: usize) -> Duration {
        match self.running[i].spec.stop_timeout_ms {
            Some(ms) => Duration::from_millis(ms),
            None => Duration::from_secs_f64(self.launch.supervisor.stop_grace_s.max(0.0)),
        }
    }

    /// SIGTERM now, SIGKILL at the stop timeout (see [`Supervisor::poll`]).
    fn begin_stop(&mut self, i: usize, after: AfterExit, why: &str) {
        let timeout = self.stop_timeout(i);
        let entry = &mut self.running[i];
        entry.restart_at = None;
        entry.after_exit = after;
        let Some(child) = &entry.child else { return };
        // SAFETY: kill(2) on our own, not yet reaped child: the pid cannot have been reused.
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        if entry.kill_at.is_none() {
            entry.kill_at = Some(Instant::now() + timeout);
        }
        entry.kill_reason = Some(why.to_string());
        entry.set_state(control::state::STOPPING);
        let name = entry.spec.name.clone();
        self.log(&name, "stopping", format!("SIGTERM ({why}); SIGKILL in {} ms", timeout.as_millis()));
    }

    fn escalate_stops(&mut self) {
        let now = Instant::now();
        for i in 0..self.running.len() {
            let entry = &mut self.running[i];
            let (Some(at), Some(child)) = (entry.kill_at, &mut entry.child) else { continue };
            if now < at {
                continue;
            }
            let _ = child.kill(); // SIGKILL; the exit is reaped by the next poll
            entry.kill_at = None;
            let timeout = self.stop_timeout(i);
            let why = format!("did not stop within {} ms of SIGTERM", timeout.as_millis());
            let entry = &mut self.running[i];
            entry.kill_reason = Some(match entry.kill_reason.take() {
                Some(before) => format!("{before}; SIGKILL: {why}"),
                None => format!("SIGKILL: {why}"),
            });
            let name = entry.spec.name.clone();
            self.log(&name, "killed", why);
        }
    }

    fn watch_heartbeats(&mut self) {
        let Some(ipc) = &self.ipc else { return };
        let now = Instant::now();
        for (agent, subscriber) in &ipc.health {
            // Bounded: the buffer holds at most 64 samples, and a bad sample is skipped.
            for _ in 0..ipc_types::HealthTopic::QOS.buffer * 2 {
                match subscriber.receive() {
                    Ok(Some(sample)) => {
                        let health = sample.payload();
                        let clocks = (health.teammate_clock_count as usize).min(ipc_types::HEALTH_TEAMMATE_CLOCKS);
                        if clocks > 0 {
                            self.teammate_clocks.insert(*agent, health.teammate_clocks[..clocks].to_vec());
                        }
                        let pid = health.process_id;
                        if let Some(entry) = self.running.iter_mut().find(|r| r.child.as_ref().is_some_and(|c| c.id() == pid)) {
                            entry.last_heartbeat = Some(now);
                        } else if let Some(pending) = self.running.iter_mut().find_map(|r| r.swap.as_mut().filter(|p| p.child.id() == pid))
                        {
                            pending.ready = true;
                        }
                    }
                    Ok(None) | Err(_) => break,
                }
            }
        }
        for i in 0..self.running.len() {
            let entry = &mut self.running[i];
            let Some(deadline_ms) = entry.spec.heartbeat_deadline_ms else { continue };
            if entry.child.is_none() || entry.state != control::state::RUNNING {
                continue;
            }
            let (since, allowed_ms) = match entry.last_heartbeat {
                Some(t) => (t, deadline_ms),
                None => (entry.started_at, entry.spec.heartbeat_startup_ms.unwrap_or(deadline_ms)),
            };
            if now.duration_since(since) <= Duration::from_millis(allowed_ms) {
                continue;
            }
            let reason = match entry.last_heartbeat {
                Some(_) => format!("hung: no health within {allowed_ms} ms"),
                None => format!("hung: no first health within {allowed_ms} ms of start"),
            };
            if let Some(child) = &mut entry.child {
                let _ = child.kill(); // SIGKILL: a hung process cannot be trusted to handle SIGTERM
            }
            entry.kill_reason = Some(reason.clone());
            // Not RUNNING any more, so it is killed once; the next poll reaps it.
            entry.set_state(control::state::STOPPING);
            let name = entry.spec.name.clone();
            self.log(&name, "hung", format!("SIGKILL: {reason}"));
        }
    }

    /// Hot swap, make-before-break: starts a replacement of process `name` (its binary and config
    /// replaced by `binary` and `config` when given, its `--epoch` one higher), and once the replacement has published
    /// its first `Health` (it attached every service and handled its first activation), stops
    /// the old instance; consumers keep only samples of the newest epoch, so from the
    /// replacement's first output on the old one's are ignored. Returns the new epoch. The swap
    /// completes in later [`poll`](Self::poll)s; [`swap_completed`](Self::swap_completed) tells.
    /// A replacement that exits before it is ready is reaped and logged, and the old one stays.
    /// A process whose spec says [`SwapMode::BreakBeforeMake`] (it owns a device) is stopped
    /// first and the replacement started once it has exited.
    pub fn swap(&mut self, name: &str, binary: Option<&str>, config: Option<PathBuf>) -> Result<u32, SwapError> {
        if self.ipc.is_none() {
            return Err(SwapError::NoIpc);
        }
        let i = self.running.iter().position(|r| r.spec.name == name).ok_or_else(|| SwapError::UnknownProcess(name.to_string()))?;
        let entry = &self.running[i];
        if entry.child.is_none() || entry.state != control::state::RUNNING {
            return Err(SwapError::NotRunning(name.to_string()));
        }
        if entry.swap.is_some() || entry.replacement.is_some() {
            return Err(SwapError::InProgress(name.to_string()));
        }
        let epoch = epoch_of(&entry.spec.args).saturating_add(1);
        let mut spec = entry.spec.clone();
        if let Some(b) = binary {
            spec.binary = b.to_string();
        }
        if let Some(c) = config {
            spec.config = Some(c);
        }
        spec.args = with_epoch(&spec.args, epoch);
        if spec.swap_mode == SwapMode::BreakBeforeMake {
            // Checked before the old instance goes: a missing binary must not cost a restart.
            let binary = resolve_binary(&spec.binary);
            if binary.components().count() > 1 && !binary.is_file() {
                let source = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
                return Err(SwapError::Spawn(SupervisorError::Spawn {
                    process: name.to_string(),
                    binary: binary.display().to_string(),
                    source,
                }));
            }
            self.log(
                name,
                "swapping",
                format!("break-before-make: stopping the old instance, then starting {} (epoch {epoch})", spec.binary),
            );
            self.running[i].replacement = Some((spec, epoch));
            self.begin_stop(i, AfterExit::StartReplacement, "swapped out (break-before-make)");
            return Ok(epoch);
        }
        let child = self.spawn_spec(&spec).map_err(SwapError::Spawn)?;
        let pid = child.id();
        self.log(
            name,
            "swapping",
            format!("replacement pid {pid} ({}, epoch {epoch}) started; old one stops once it is ready", spec.binary),
        );
        self.running[i].swap = Some(PendingSwap { child, spec, epoch, ready: false });
        Ok(epoch)
    }

    /// Whether the last swap of `name` has completed (the replacement is in charge).
    pub fn swap_completed(&self, name: &str) -> bool {
        self.running.iter().find(|r| r.spec.name == name).is_some_and(|r| r.swap.is_none() && r.replacement.is_none() && r.swaps > 0)
    }

    /// Stops the old instance of every ready replacement; reaps replacements that died early.
    fn advance_swaps(&mut self) {
        for i in 0..self.running.len() {
            let Some(pending) = self.running[i].swap.as_mut() else { continue };
            if let Some((status, usage)) = try_reap(&mut pending.child) {
                self.running[i].usage.add(&usage);
                let name = self.running[i].spec.name.clone();
                self.running[i].swap = None;
                self.log(&name, "swap_failed", format!("the replacement exited before it was ready: {}", describe(status)));
                continue;
            }
            let ready = pending.ready;
            if ready && self.running[i].after_exit != AfterExit::SwapIn {
                self.begin_stop(i, AfterExit::SwapIn, "swapped out");
            }
        }
    }

    /// Folds every live child's `VmHWM` into its peak. Sampled rather than taken from `wait4`:
    /// a child's `ru_maxrss` includes the forked copy of this (larger) process before `exec`.
    fn sample_memory(&mut self) {
        self.memory_sampled = Some(Instant::now());
        for r in &mut self.running {
            let pids = r.child.iter().chain(r.swap.as_ref().map(|p| &p.child)).map(Child::id);
            for pid in pids.collect::<Vec<_>>() {
                if let Some(bytes) = peak_rss_bytes(pid) {
                    r.usage.peak_rss_bytes = r.usage.peak_rss_bytes.max(bytes);
                }
            }
        }
    }

    /// CPU time and peak resident memory of every process name, summed over its reaped
    /// incarnations (a process still running is not counted until it exits, so call this
    /// after [`stop_all`](Self::stop_all)), in launch order.
    pub fn resource_usage(&self) -> Vec<(String, ResourceUsage)> {
        self.running.iter().map(|r| (r.spec.name.clone(), r.usage)).collect()
    }

    /// Status of every process.
    pub fn status(&self) -> Vec<ProcessStatus> {
        let now = Instant::now();
        self.running
            .iter()
            .map(|r| ProcessStatus {
                name: control::fixed_text(&r.spec.name),
                last_cause: control::fixed_text(&r.last_cause),
                pid: r.child.as_ref().map_or(0, Child::id),
                state: r.state,
                restarts: r.restarts,
                heartbeat_age_ms: match (r.spec.heartbeat_deadline_ms, r.last_heartbeat, &r.child) {
                    (Some(_), Some(t), Some(_)) => now.duration_since(t).as_millis().min(u32::MAX as u128 - 1) as u32,
                    _ => u32::MAX,
                },
                state_age_ms: now.duration_since(r.state_since).as_millis() as u64,
            })
            .collect()
    }

    /// Executes a control command; returns a result code and a message.
    pub fn command(&mut self, command: u32, name: &str) -> (u32, String) {
        use control::{command as c, result as r, state as s};
        if command == c::STATUS {
            return (r::OK, format!("{} processes", self.running.len()));
        }
        if ![c::RESTART, c::STOP, c::START].contains(&command) {
            return (r::BAD_REQUEST, format!("unknown command code {command}"));
        }
        let Some(i) = self.running.iter().position(|p| p.spec.name == name) else {
            return (r::UNKNOWN_PROCESS, format!("no process {name:?}"));
        };
        let alive = self.running[i].child.is_some();
        let state = self.running[i].state;
        let outcome = match command {
            c::STOP if alive && state == s::STOPPING => (r::REFUSED, "already stopping".to_string()),
            c::STOP if alive => {
                self.begin_stop(i, AfterExit::StayDown, "stop requested");
                (r::OK, "stopping".to_string())
            }
            c::STOP => {
                self.running[i].restart_at = None;
                self.running[i].set_state(s::STOPPED);
                (r::OK, "was not running; stays down".to_string())
            }
            c::RESTART if alive => {
                self.begin_stop(i, AfterExit::Restart, "restart requested");
                (r::OK, "stopping, then starting".to_string())
            }
            c::START if alive => (r::REFUSED, "already running".to_string()),
            _ => {
                // START, or RESTART of a process that is down: start now, with a fresh window.
                self.running[i].window.clear();
                if command == c::RESTART {
                    self.running[i].restarts += 1;
                    self.restarts += 1;
                }
                self.start_or_give_up(i);
                if self.running[i].child.is_some() {
                    (r::OK, "started".to_string())
                } else {
                    (r::REFUSED, self.running[i].last_cause.clone())
                }
            }
        };
        self.log(name, "control", format!("command {command}: {}", outcome.1));
        outcome
    }

    fn serve_control(&mut self) {
        // Bounded per poll: at most the server's clients (8) requests.
        for _ in 0..8 {
            let Some(ipc) = &self.ipc else { return };
            let active = match ipc.server.receive() {
                Ok(Some(active)) => active,
                Ok(None) => return,
                Err(e) => {
                    tracing::warn!(error = ?e, "control receive failed");
                    return;
                }
            };
            let request = *active.payload();
            let name = control::text_of(&request.name);
            let (result, message) = if request.command == control::command::SWAP {
                let binary = control::text_of(&request.binary);
                let config = control::text_of(&request.config);
                match self.swap(&name, (!binary.is_empty()).then_some(binary.as_str()), (!config.is_empty()).then(|| PathBuf::from(config)))
                {
                    Ok(epoch) => (control::result::OK, format!("swapping (epoch {epoch})")),
                    Err(SwapError::UnknownProcess(_)) => (control::result::UNKNOWN_PROCESS, format!("no process {name:?}")),
                    Err(e) => (control::result::REFUSED, e.to_string()),
                }
            } else {
                self.command(request.command, &name)
            };
            let mut response = Box::<ControlResponse>::default();
            response.result = result;
            response.message = control::fixed_text(&message);
            let status = self.status();
            response.process_count = status.len().min(control::MAX_PROCESSES) as u32;
            for (slot, s) in response.processes.iter_mut().zip(status) {
                *slot = s;
            }
            let clocks = self.teammate_clocks.iter().flat_map(|(&observer, clocks)| clocks.iter().map(move |c| (observer, *c)));
            let mut count = 0;
            for ((observer_slot, clock_slot), (observer, clock)) in
                response.teammate_clock_observers.iter_mut().zip(response.teammate_clocks.iter_mut()).zip(clocks)
            {
                *observer_slot = observer;
                *clock_slot = clock;
                count += 1;
            }
            response.teammate_clock_count = count;
            if let Err(e) = active.send_copy(*response) {
                tracing::warn!(error = ?e, "control response failed");
            }
        }
    }

    /// Removes dead nodes' iceoryx2 resources: after a reaped child at once, else periodically.
    fn scan_dead_nodes(&mut self, reaped: bool) {
        let period = Duration::from_millis(self.launch.supervisor.dead_node_scan_ms);
        let Some(ipc) = &mut self.ipc else { return };
        if !reaped && ipc.last_scan.elapsed() < period {
            return;
        }
        ipc.last_scan = Instant::now();
        // Ok(true): we removed the resources; Ok(false): another process (any node's creation,
        // drop or service open cleans too) already did or is doing it.
        let mut found: Vec<(String, i32, Result<bool, String>)> = Vec::new();
        let listed = Node::<ipc::Service>::list(ipc.node.config(), |state| {
            if let NodeState::Dead(view) = state {
                let (name, pid) =
                    view.details().as_ref().map_or(("?".to_string(), -1), |d| (d.name().as_str().to_string(), d.process_id().value()));
                use iceoryx2::node::NodeCleanupFailure as F;
                let outcome = match view.try_remove_stale_resources() {
                    Ok(()) => Ok(true),
                    Err(F::ResourcesAlreadyCleanedUp | F::AnotherInstanceIsCleaningUpTheNode) => Ok(false),
                    Err(e) => Err(format!("{e:?}")),
                };
                found.push((name, pid, outcome));
            }
            CallbackProgression::Continue
        });
        if let Err(e) = listed {
            self.log("supervisor", "error", format!("cannot list iceoryx2 nodes: {e:?}"));
        }
        for (node_name, pid, outcome) in found {
            let process = self
                .running
                .iter()
                .find(|r| pid >= 0 && r.last_pid == pid as u32)
                .map_or_else(|| "supervisor".to_string(), |r| r.spec.name.clone());
            match outcome {
                Ok(true) => {
                    self.log(&process, "cleaned", format!("removed stale iceoryx2 resources of dead node {node_name:?} (pid {pid})"))
                }
                Ok(false) => self.log(&process, "cleaned", format!("dead node {node_name:?} (pid {pid}) cleaned by another process")),
                Err(e) => self.log(&process, "error", format!("cannot clean dead node {node_name:?} (pid {pid}): {e}")),
            }
        }
    }

    /// Sends a signal to a process by name.
    pub fn signal(&self, name: &str, signal: i32) -> bool {
        match self.pid(name) {
            // SAFETY: kill(2) on our own child, which is not reaped yet (pid not reused).
            Some(pid) => unsafe { libc::kill(pid as i32, signal) == 0 },
            None => false,
        }
    }

    /// SIGTERM to all, SIGKILL what is left at each process's stop timeout, reap everything, and
    /// clean the dead nodes left behind.
    pub fn stop_all(&mut self) {
        self.sample_memory();
        for i in 0..self.running.len() {
            if let Some(mut pending) = self.running[i].swap.take() {
                let timeout = self.stop_timeout(i);
                // SAFETY: kill(2) on our own, not yet reaped child.
                unsafe { libc::kill(pending.child.id() as i32, libc::SIGTERM) };
                let until = Instant::now() + timeout;
                while matches!(pending.child.try_wait(), Ok(None)) && Instant::now() < until {
                    std::thread::sleep(Duration::from_millis(5));
                }
                let _ = pending.child.kill();
                let _ = pending.child.wait();
                let name = self.running[i].spec.name.clone();
                self.log(&name, "swap_failed", "the supervisor stopped before the replacement took over".into());
            }
        }
        for i in 0..self.running.len() {
            self.running[i].restart_at = None;
            if self.running[i].child.is_some() {
                if self.running[i].state == control::state::STOPPING {
                    self.running[i].after_exit = AfterExit::StayDown;
                } else {
                    self.begin_stop(i, AfterExit::StayDown, "supervisor stopping");
                }
            } else if self.running[i].state == control::state::BACKING_OFF {
                self.running[i].set_state(control::state::STOPPED);
            }
        }
        let mut reaped = false;
        while self.running.iter().any(|r| r.child.is_some()) {
            for i in 0..self.running.len() {
                if let Some((status, usage)) = self.running[i].child.as_mut().and_then(try_reap) {
                    reaped = true;
                    self.running[i].usage.add(&usage);
                    self.handle_exit(i, status);
                }
            }
            self.escalate_stops();
            std::thread::sleep(Duration::from_millis(5));
        }
        if reaped {
            self.scan_dead_nodes(true);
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

/// What the kernel accounted to a process (`wait4`'s rusage), summed over incarnations.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ResourceUsage {
    /// User-mode CPU time (s).
    pub user_cpu_s: f64,
    /// Kernel-mode CPU time (s).
    pub system_cpu_s: f64,
    /// Largest peak resident set size (`VmHWM`) of any incarnation, sampled every second and
    /// before the stop (bytes).
    pub peak_rss_bytes: u64,
    /// Incarnations reaped.
    pub exits: u32,
}

impl ResourceUsage {
    fn add(&mut self, other: &Self) {
        self.user_cpu_s += other.user_cpu_s;
        self.system_cpu_s += other.system_cpu_s;
        self.peak_rss_bytes = self.peak_rss_bytes.max(other.peak_rss_bytes);
        self.exits += other.exits;
    }
}

/// Reaps `child` if it has exited, with its resource usage. `wait4` rather than
/// `Child::try_wait` because only the reaping call returns the child's rusage; the `Child` must
/// be dropped afterwards (std no longer knows it was reaped).
fn try_reap(child: &mut Child) -> Option<(std::process::ExitStatus, ResourceUsage)> {
    use std::os::unix::process::ExitStatusExt;
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value; wait4 only writes through the pointers.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: wait4 on our own child with valid out-pointers.
    let reaped = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut usage) };
    if reaped == pid {
        let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        let usage = ResourceUsage {
            user_cpu_s: seconds(usage.ru_utime),
            system_cpu_s: seconds(usage.ru_stime),
            peak_rss_bytes: 0, // ru_maxrss counts the pre-exec fork: see `sample_memory`
            exits: 1,
        };
        return Some((std::process::ExitStatus::from_raw(status), usage));
    }
    if reaped < 0 {
        // Reaped elsewhere (ECHILD): let std report what it knows, without usage.
        if let Ok(Some(status)) = child.try_wait() {
            return Some((status, ResourceUsage { exits: 1, ..ResourceUsage::default() }));
        }
    }
    None
}

fn describe(status: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit code {code}"),
        (None, Some(sig)) => format!("signal {sig}"),
        _ => "unknown".into(),
    }
}

/// Runs a launch file until SIGTERM/SIGINT (`stop` set) or until its primary process exits.
pub fn supervise(launch_path: &Path, stop: &std::sync::atomic::AtomicBool) -> anyhow::Result<()> {
    let launch = LaunchFile::load(launch_path)?;
    let base = launch_path.parent().map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."));
    let period = Duration::from_millis(launch.supervisor.poll_period_ms.clamp(1, 1000));
    let mut supervisor = Supervisor::new(launch, base);
    if let Err(e) = supervisor.start_all() {
        supervisor.stop_all();
        return Err(e.into());
    }
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        if supervisor.poll() {
            break;
        }
        std::thread::sleep(period);
    }
    supervisor.log("supervisor", "stopping", "SIGTERM/SIGINT or primary exited".into());
    supervisor.stop_all();
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn swap_epoch_is_set_once_and_incremented() {
        let args: Vec<String> = ["--agent", "1", "--epoch", "4", "--seed", "9"].iter().map(|s| s.to_string()).collect();
        assert_eq!(epoch_of(&args), 4);
        let next = with_epoch(&args, 5);
        assert_eq!(next, ["--agent", "1", "--seed", "9", "--epoch", "5"]);
        assert_eq!(epoch_of(&next), 5);
        assert_eq!(epoch_of(&["--agent".to_string(), "1".to_string()]), 0);
        assert_eq!(with_epoch(&[], 1), ["--epoch", "1"]);
    }

    use super::*;

    fn no_ipc() -> SupervisorSection {
        SupervisorSection { ipc: false, ..SupervisorSection::default() }
    }

    #[test]
    fn launch_file_is_strict() {
        let ok: LaunchFile =
            toml::from_str("[supervisor]\nprimary = \"sim\"\n[[process]]\nname = \"x\"\nbinary = \"true\"\nrestart = \"always\"\n")
                .unwrap();
        assert_eq!(ok.processes[0].restart, RestartPolicy::Always);
        assert_eq!(ok.processes[0], ProcessSpec { restart: RestartPolicy::Always, ..ProcessSpec::new("x", "true") });
        assert!(toml::from_str::<LaunchFile>("[[process]]\nname = \"x\"\nbinary = \"true\"\nbogus = 1\n").is_err());
        assert!(toml::from_str::<LaunchFile>("[supervisor]\nbogus = 1\n").is_err());
        assert!(matches!(ok.validate(), Err(LaunchError::UnknownPrimary(_))));
    }

    #[test]
    fn validation_catches_what_types_cannot() {
        let mut launch = LaunchFile { supervisor: no_ipc(), processes: vec![ProcessSpec::new("a", "true"), ProcessSpec::new("a", "true")] };
        assert!(matches!(launch.validate(), Err(LaunchError::DuplicateName(_))));
        launch.processes[1].name = "b".into();
        assert!(launch.validate().is_ok());
        launch.processes[1].heartbeat_deadline_ms = Some(100);
        assert!(matches!(launch.validate(), Err(LaunchError::Invalid { .. })), "heartbeats need ipc");
        launch.processes[1].heartbeat_deadline_ms = None;
        launch.processes[1].backoff_multiplier = 0.5;
        assert!(launch.validate().is_err());
    }

    #[test]
    fn backoff_grows_by_the_multiplier_up_to_the_cap() {
        let spec = ProcessSpec { backoff_ms: 100, backoff_multiplier: 3.0, backoff_max_ms: 1000, ..ProcessSpec::new("x", "y") };
        let ms: Vec<u128> = (0..5).map(|n| spec.backoff(n).as_millis()).collect();
        assert_eq!(ms, [100, 300, 900, 1000, 1000]);
    }

    #[test]
    fn agents_come_from_args_unless_listed() {
        let mut p = ProcessSpec::new("x", "y");
        p.args = vec!["--agent".into(), "3".into()];
        let mut launch = LaunchFile { supervisor: no_ipc(), processes: vec![p.clone(), p] };
        assert_eq!(launch.agents(), [3]);
        launch.supervisor.agents = vec![1, 0];
        assert_eq!(launch.agents(), [0, 1]);
    }

    #[test]
    fn restarts_on_failure_with_backoff_then_gives_up() {
        let spec = ProcessSpec { backoff_ms: 10, max_restarts: 3, ..ProcessSpec::new("crash", "false") };
        let mut sup = Supervisor::new(LaunchFile { supervisor: no_ipc(), processes: vec![spec] }, PathBuf::from("."));
        sup.start_all().unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline && sup.running[0].state != control::state::GAVE_UP {
            sup.poll();
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(sup.restarts, 3);
        assert_eq!(sup.running[0].state, control::state::GAVE_UP);
        let started = sup.events.iter().filter(|e| e.what == "started").count();
        assert_eq!(started, 4);
    }

    #[test]
    fn stop_all_terminates_and_reaps() {
        let spec = ProcessSpec { args: vec!["30".into()], restart: RestartPolicy::Always, ..ProcessSpec::new("sleeper", "sleep") };
        let section = SupervisorSection { stop_grace_s: 2.0, ..no_ipc() };
        let mut sup = Supervisor::new(LaunchFile { supervisor: section, processes: vec![spec] }, PathBuf::from("."));
        sup.start_all().unwrap();
        let t = Instant::now();
        sup.stop_all();
        assert!(t.elapsed() < Duration::from_secs(2));
        assert!(sup.pid("sleeper").is_none());
        assert!(sup.events.iter().any(|e| e.what == "exited" && e.cause.starts_with("signal 15")));
        assert_eq!(sup.running[0].state, control::state::STOPPED);
    }

    /// The mission epoch is checked when the launch file is read (a malformed one names its
    /// line, exit code 2) and every child is given it, or else the supervisor's monotonic start.
    #[test]
    fn children_get_the_time_base() {
        let launch: LaunchFile = toml::from_str("[supervisor]\nmission_epoch = \"2025-06-01T08:00:00Z\"\n").unwrap();
        let epoch = launch.supervisor.mission_epoch.as_ref().unwrap();
        assert_eq!(epoch.unix_ns(), 1_748_764_800_000_000_000);
        for bad in ["\"2025-06-01T08:00:00\"", "\"2025-06-01T08:00:00+02:00\"", "1748764800"] {
            let text = format!("[supervisor]\nipc = false\nmission_epoch = {bad}\n");
            let error = runtime::config::parse_config::<LaunchFile>(Path::new("drone.toml"), &text).unwrap_err();
            assert!(matches!(error, runtime::ConfigError::Invalid { line: 3, .. }), "{bad}: {error}");
        }

        let dir = std::env::temp_dir().join(format!("demait-time-base-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("env.txt");
        let print_env = |out: &Path| ProcessSpec {
            args: vec!["-c".into(), format!("echo \"$DEMAIT_MISSION_EPOCH|$DEMAIT_EPOCH_ORIGIN_NS\" > {}", out.display())],
            restart: RestartPolicy::Never,
            ..ProcessSpec::new("print_env", "sh")
        };
        let run = |section: SupervisorSection| {
            let _ = std::fs::remove_file(&out);
            let mut sup = Supervisor::new(LaunchFile { supervisor: section, processes: vec![print_env(&out)] }, dir.clone());
            sup.start_all().unwrap();
            let deadline = Instant::now() + Duration::from_secs(5);
            while Instant::now() < deadline && sup.pid("print_env").is_some() {
                sup.poll();
                std::thread::sleep(Duration::from_millis(5));
            }
            sup.stop_all();
            (std::fs::read_to_string(&out).unwrap(), sup.origin_monotonic_ns)
        };
        let (with_epoch, _) = run(SupervisorSection { mission_epoch: launch.supervisor.mission_epoch.clone(), ..no_ipc() });
        assert_eq!(with_epoch.trim(), "2025-06-01T08:00:00Z|");
        let (without, origin) = run(no_ipc());
        assert_eq!(without.trim(), format!("|{origin}"));

        let future = MissionEpoch::try_from("2500-01-01T00:00:00Z".to_string()).unwrap();
        let mut sup = Supervisor::new(
            LaunchFile { supervisor: SupervisorSection { mission_epoch: Some(future), ..no_ipc() }, processes: vec![] },
            dir.clone(),
        );
        assert!(matches!(sup.start_all(), Err(SupervisorError::Clock { .. })));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The real drone's launch file and every config it references stay valid (strict parse
    /// into each stage's own config type) and keep their real-hardware transports.
    #[test]
    fn drone_launch_file_and_configs_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("launch");
        let launch = LaunchFile::load(&dir.join("drone.toml")).unwrap();
        launch.validate().unwrap();
        assert_eq!(launch.agents(), [0]);
        assert!(launch.supervisor.ipc && launch.supervisor.primary.is_none());
        let mut binaries = Vec::new();
        for p in &launch.processes {
            assert!(p.heartbeat_deadline_ms.is_some(), "{}: every drone stage is watched", p.name);
            assert_eq!(p.agent(), Some(0), "{}", p.name);
            let config = dir.join(p.config.as_ref().unwrap());
            match p.binary.as_str() {
                "demait-sensor-ingest" => {
                    let c: sensor_ingest::Config = runtime::load_config(&config).unwrap();
                    assert_eq!(c.source, sensor_ingest::Source::Serial);
                    assert_eq!(
                        c.mox,
                        sensor_ingest::SensorConfig { serial_port: "/dev/demait-mox".into(), ..sensor_ingest::SensorConfig::mox() }
                    );
                    // a partial [mps] table would silently take MOX defaults: every key is written
                    assert_eq!(
                        c.mps,
                        sensor_ingest::SensorConfig { serial_port: "/dev/demait-mps".into(), ..sensor_ingest::SensorConfig::mps() }
                    );
                }
                "demait-estimator" => {
                    let c: estimator::stage::StageConfig = runtime::load_config(&config).unwrap();
                    assert_eq!(c, estimator::stage::StageConfig::default());
                }
                "demait-waypoint-optimizer" => {
                    let _: waypoint_optimizer::stage::StageConfig = runtime::load_config(&config).unwrap();
                }
                "demait-trajectory-planner" => {
                    let _: trajectory_planner::Config = runtime::load_config(&config).unwrap();
                }
                "demait-controller" => {
                    let c: controller::stage::StageConfig = runtime::load_config(&config).unwrap();
                    assert_eq!(c.transport.kind, controller::stage::TransportKind::Serial);
                    assert_eq!(c.transport.serial_path, "/dev/demait-px4");
                    assert!(!c.mavlink.arm, "arming is left to the pilot on hardware");
                }
                "demait-radio-gateway" => {
                    let c: radio_gateway::stage::StageConfig = runtime::load_config(&config).unwrap();
                    assert!(matches!(c.link, radio_gateway::stage::LinkConfig::Xbee { ref device, .. } if device == "/dev/demait-xbee"));
                }
                other => panic!("unexpected binary {other}"),
            }
            binaries.push(p.binary.clone());
        }
        assert_eq!(binaries.len(), 6, "{binaries:?}");
    }

    #[test]
    fn commands_stop_start_restart() {
        use control::{command as c, result as r, state as s};
        let spec = ProcessSpec { args: vec!["30".into()], ..ProcessSpec::new("sleeper", "sleep") };
        let mut sup = Supervisor::new(LaunchFile { supervisor: no_ipc(), processes: vec![spec] }, PathBuf::from("."));
        sup.start_all().unwrap();
        let first = sup.pid("sleeper").unwrap();
        assert_eq!(sup.command(c::START, "sleeper").0, r::REFUSED);
        assert_eq!(sup.command(c::RESTART, "nobody").0, r::UNKNOWN_PROCESS);
        assert_eq!(sup.command(99, "sleeper").0, r::BAD_REQUEST);
        assert_eq!(sup.command(c::RESTART, "sleeper").0, r::OK);
        let deadline = Instant::now() + Duration::from_secs(3);
        while Instant::now() < deadline && sup.pid("sleeper").is_none_or(|p| p == first) {
            sup.poll();
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_ne!(sup.pid("sleeper"), Some(first));
        assert_eq!(sup.status()[0].restarts, 1);
        assert_eq!(sup.command(c::STOP, "sleeper").0, r::OK);
        while Instant::now() < deadline && sup.pid("sleeper").is_some() {
            sup.poll();
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(sup.status()[0].state, s::STOPPED, "a commanded stop is not restarted by on-failure");
        assert_eq!(sup.command(c::START, "sleeper").0, r::OK);
        assert_eq!(sup.status()[0].state, s::RUNNING);
    }
}
