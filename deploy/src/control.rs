//! The supervisor's control service: iceoryx2 request-response on
//! [`CONTROL_SERVICE`] (under the launch file's iceoryx2 prefix), with small fixed-size types.
//!
//! A request names a [`command`] and, for `restart` / `stop` / `start`, a process; every response
//! carries the command's result and the status of every supervised process, so `status` is just a
//! request whose only effect is the answer.
//!
//! The types live here rather than in `ipc_types`: only `demait` speaks this service, and a change
//! to `ipc_types` rebuilds every stage.

use iceoryx2::prelude::*;
use serde::Serialize;
use std::time::Duration;

/// Service name of the control service (one per iceoryx2 prefix, i.e. per supervisor).
pub const CONTROL_SERVICE: &str = "demait/supervisor/control";
/// Bytes of a process name in the control types (NUL-padded ASCII/UTF-8).
pub const NAME_BYTES: usize = 48;
/// Bytes of a cause or message text (NUL-padded, cut at a character boundary).
pub const TEXT_BYTES: usize = 112;
/// Bytes of a binary path in a swap request (UTF-8, zero-padded).
pub const BINARY_BYTES: usize = 256;
/// Processes one status answer can describe; a launch file may not list more (61 are needed: 10
/// robots × 6 stages and the simulator).
pub const MAX_PROCESSES: usize = 64;

/// Command codes of [`ControlRequest::command`].
pub mod command {
    /// Report status only.
    pub const STATUS: u32 = 1;
    /// Stop the named process (SIGTERM, SIGKILL after its stop timeout), then start it again.
    pub const RESTART: u32 = 2;
    /// Stop the named process and keep it stopped (no policy restart).
    pub const STOP: u32 = 3;
    /// Start the named process if it is not running (also after the supervisor gave up on it).
    pub const START: u32 = 4;
    /// Hot-swap the named process, make-before-break, for `binary` (empty: the same binary) with
    /// the next epoch (`Supervisor::swap`).
    pub const SWAP: u32 = 5;
}

/// Result codes of [`ControlResponse::result`].
pub mod result {
    /// Done (or, for restart/stop, begun: the status shows progress).
    pub const OK: u32 = 0;
    /// No process of that name.
    pub const UNKNOWN_PROCESS: u32 = 1;
    /// Not possible in the process's state (e.g. start while running); the message says why.
    pub const REFUSED: u32 = 2;
    /// Unknown command code.
    pub const BAD_REQUEST: u32 = 3;
}

/// Process state codes of [`ProcessStatus::state`].
pub mod state {
    /// Not started yet.
    pub const NOT_STARTED: u32 = 0;
    /// Running (a live child).
    pub const RUNNING: u32 = 1;
    /// SIGTERM sent, waiting for it to exit (SIGKILL at the stop timeout).
    pub const STOPPING: u32 = 2;
    /// Exited; a policy restart is pending (back-off).
    pub const BACKING_OFF: u32 = 3;
    /// Stopped by a control command.
    pub const STOPPED: u32 = 4;
    /// Exited and not restarted (policy `never`, or `on-failure` after a clean exit).
    pub const EXITED: u32 = 5;
    /// Exited too often within the restart window; stays down until `start`.
    pub const GAVE_UP: u32 = 6;

    /// The state's name (as `demait status` prints it).
    pub fn name(code: u32) -> &'static str {
        match code {
            NOT_STARTED => "not-started",
            RUNNING => "running",
            STOPPING => "stopping",
            BACKING_OFF => "backing-off",
            STOPPED => "stopped",
            EXITED => "exited",
            GAVE_UP => "gave-up",
            _ => "unknown",
        }
    }
}

/// Writes `text` NUL-padded into a fixed buffer, cut at a character boundary.
pub fn fixed_text<const N: usize>(text: &str) -> [u8; N] {
    let mut out = [0u8; N];
    let mut end = text.len().min(N);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&text.as_bytes()[..end]);
    out
}

/// The text of a NUL-padded buffer (invalid UTF-8 is replaced, never trusted).
pub fn text_of(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

/// A control request.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("demait::ControlRequest::v2")]
pub struct ControlRequest {
    /// A [`command`] code.
    pub command: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// The process the command is about (unused by `status`).
    pub name: [u8; NAME_BYTES],
    /// The replacement binary of a `swap` (empty: the same one).
    pub binary: [u8; BINARY_BYTES],
    /// The replacement's config file of a `swap` (empty: the replaced stage's).
    pub config: [u8; BINARY_BYTES],
}

impl Default for ControlRequest {
    fn default() -> Self {
        Self { command: command::STATUS, reserved: 0, name: [0; NAME_BYTES], binary: [0; BINARY_BYTES], config: [0; BINARY_BYTES] }
    }
}

/// One supervised process in a status answer.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("demait::ProcessStatus::v1")]
pub struct ProcessStatus {
    /// The launch file's process name.
    pub name: [u8; NAME_BYTES],
    /// The last exit, kill or give-up cause ("" before any).
    pub last_cause: [u8; TEXT_BYTES],
    /// Process id of the running child (0: none).
    pub pid: u32,
    /// A [`state`] code.
    pub state: u32,
    /// Restarts performed so far (policy and commanded).
    pub restarts: u32,
    /// Milliseconds since the last heartbeat from this process's pid (`u32::MAX`: none seen or
    /// not watched).
    pub heartbeat_age_ms: u32,
    /// Milliseconds in the current state.
    pub state_age_ms: u64,
}

impl Default for ProcessStatus {
    fn default() -> Self {
        Self {
            name: [0; NAME_BYTES],
            last_cause: [0; TEXT_BYTES],
            pid: 0,
            state: state::NOT_STARTED,
            restarts: 0,
            heartbeat_age_ms: u32::MAX,
            state_age_ms: 0,
        }
    }
}

/// Teammate clocks one status answer carries: every robot's view of every other.
pub const MAX_TEAMMATE_CLOCKS: usize = ipc_types::MAX_AGENTS * ipc_types::HEALTH_TEAMMATE_CLOCKS;

/// The answer to every request.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("demait::ControlResponse::v2")]
pub struct ControlResponse {
    /// A [`result`] code.
    pub result: u32,
    /// Valid entries in `processes`.
    pub process_count: u32,
    /// What was done, or why not.
    pub message: [u8; TEXT_BYTES],
    /// Status of every process, in launch-file order.
    pub processes: [ProcessStatus; MAX_PROCESSES],
    /// Valid entries in `teammate_clocks` and `teammate_clock_observers`.
    pub teammate_clock_count: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// The robot whose radio gateway measured each entry of `teammate_clocks`.
    pub teammate_clock_observers: [u32; MAX_TEAMMATE_CLOCKS],
    /// The teammates' clocks from the newest radio gateway `Health` of each supervised robot.
    pub teammate_clocks: [ipc_types::TeammateClock; MAX_TEAMMATE_CLOCKS],
}

impl Default for ControlResponse {
    fn default() -> Self {
        Self {
            result: result::OK,
            process_count: 0,
            message: [0; TEXT_BYTES],
            processes: [ProcessStatus::default(); MAX_PROCESSES],
            teammate_clock_count: 0,
            reserved: 0,
            teammate_clock_observers: [0; MAX_TEAMMATE_CLOCKS],
            teammate_clocks: [ipc_types::TeammateClock::default(); MAX_TEAMMATE_CLOCKS],
        }
    }
}

/// A teammate's clock as one robot's radio gateway measures it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TeammateClockReport {
    /// The robot that measured.
    pub observer: u32,
    /// The teammate measured.
    pub teammate: u32,
    /// The teammate's mission time minus the observer's (ms), low by the radio delay.
    pub offset_ms: f64,
    /// Beyond the radio's tolerance (`max_frame_age_s`): its frames are dropped.
    pub beyond_tolerance: bool,
    /// Frames measured.
    pub frames_measured: u64,
    /// Frames dropped for clock skew.
    pub frames_dropped_clock_skew: u64,
}

/// The control service's port factory.
pub type ControlService =
    iceoryx2::service::port_factory::request_response::PortFactory<ipc::Service, ControlRequest, (), ControlResponse, ()>;

/// Opens (or creates) the control service with the QoS both sides use.
pub fn open_control(node: &Node<ipc::Service>) -> Result<ControlService, ControlError> {
    let name = ServiceName::new(CONTROL_SERVICE).map_err(|e| ControlError::Service(format!("{e:?}")))?;
    node.service_builder(&name)
        .request_response::<ControlRequest, ControlResponse>()
        // One server (the supervisor); a few CLI clients at once, one request each in flight.
        .max_servers(1)
        .max_clients(8)
        .max_active_requests_per_client(1)
        .max_response_buffer_size(1)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| ControlError::Service(format!("{e:?}")))
}

/// Why a control call failed.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// The iceoryx2 config or node could not be made.
    #[error("iceoryx2: {0}")]
    Node(String),
    /// The control service could not be opened.
    #[error("cannot open {CONTROL_SERVICE}: {0}")]
    Service(String),
    /// A port could not be created or the request not sent.
    #[error("control request failed: {0}")]
    Request(String),
    /// No supervisor answered in time.
    #[error("no supervisor answered on {CONTROL_SERVICE} within {0:?} (is `demait supervise` running with this --iox-prefix?)")]
    NoAnswer(Duration),
}

/// A status line of one process, for JSON output.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ProcessReport {
    /// Name.
    pub name: String,
    /// Pid (0: none).
    pub pid: u32,
    /// State name.
    pub state: String,
    /// Restarts so far.
    pub restarts: u32,
    /// Last cause.
    pub last_cause: String,
    /// Milliseconds since the last heartbeat (None: none seen or not watched).
    pub heartbeat_age_ms: Option<u32>,
    /// Milliseconds in the current state.
    pub state_age_ms: u64,
}

/// A response in plain Rust types.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Report {
    /// `ok`, `unknown-process`, `refused` or `bad-request`.
    pub result: String,
    /// What was done, or why not.
    pub message: String,
    /// Every process.
    pub processes: Vec<ProcessReport>,
    /// Every teammate clock the supervised radio gateways measure.
    pub teammate_clocks: Vec<TeammateClockReport>,
}

impl From<&ControlResponse> for Report {
    fn from(r: &ControlResponse) -> Self {
        let result = match r.result {
            result::OK => "ok",
            result::UNKNOWN_PROCESS => "unknown-process",
            result::REFUSED => "refused",
            result::BAD_REQUEST => "bad-request",
            _ => "unknown",
        };
        let n = (r.process_count as usize).min(MAX_PROCESSES);
        let processes = r.processes[..n]
            .iter()
            .map(|p| ProcessReport {
                name: text_of(&p.name),
                pid: p.pid,
                state: state::name(p.state).to_string(),
                restarts: p.restarts,
                last_cause: text_of(&p.last_cause),
                heartbeat_age_ms: (p.heartbeat_age_ms != u32::MAX).then_some(p.heartbeat_age_ms),
                state_age_ms: p.state_age_ms,
            })
            .collect();
        let m = (r.teammate_clock_count as usize).min(MAX_TEAMMATE_CLOCKS);
        let teammate_clocks = r.teammate_clock_observers[..m]
            .iter()
            .zip(&r.teammate_clocks[..m])
            .map(|(&observer, c)| TeammateClockReport {
                observer,
                teammate: c.agent,
                offset_ms: c.offset_ns as f64 * 1e-6,
                beyond_tolerance: c.beyond_tolerance != 0,
                frames_measured: c.frames_measured,
                frames_dropped_clock_skew: c.frames_dropped_clock_skew,
            })
            .collect();
        Self { result: result.to_string(), message: text_of(&r.message), processes, teammate_clocks }
    }
}

/// Sends one request to the supervisor under `iox_prefix` and waits up to `timeout` for its
/// answer (the client side of `demait status` / `demait ctl`).
pub fn call(iox_prefix: Option<&str>, request: ControlRequest, timeout: Duration) -> Result<Report, ControlError> {
    let config = runtime::iox::config(iox_prefix).map_err(|e| ControlError::Node(e.to_string()))?;
    let node = NodeBuilder::new()
        .name(&NodeName::new("demait_ctl").map_err(|e| ControlError::Node(format!("{e:?}")))?)
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| ControlError::Node(format!("{e:?}")))?;
    let service = open_control(&node)?;
    let client = service.client_builder().create().map_err(|e| ControlError::Request(format!("{e:?}")))?;
    let deadline = std::time::Instant::now() + timeout;
    // A request sent before the server is connected is lost: wait until one is there.
    let pending = loop {
        let pending = client.send_copy(request).map_err(|e| ControlError::Request(format!("{e:?}")))?;
        if pending.number_of_server_connections() > 0 {
            break pending;
        }
        if std::time::Instant::now() >= deadline {
            return Err(ControlError::NoAnswer(timeout));
        }
        drop(pending);
        std::thread::sleep(Duration::from_millis(20));
    };
    loop {
        match pending.receive() {
            Ok(Some(response)) => return Ok(Report::from(response.payload())),
            Ok(None) => {}
            Err(e) => return Err(ControlError::Request(format!("{e:?}"))),
        }
        if std::time::Instant::now() >= deadline || !pending.is_connected() {
            return Err(ControlError::NoAnswer(timeout));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// A request for `command` about process `name`.
pub fn request(command: u32, name: &str) -> ControlRequest {
    ControlRequest { command, reserved: 0, name: fixed_text(name), binary: [0; BINARY_BYTES], config: [0; BINARY_BYTES] }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_have_no_padding() {
        assert_eq!(core::mem::size_of::<ControlRequest>(), 8 + NAME_BYTES + 2 * BINARY_BYTES);
        assert_eq!(core::mem::size_of::<ProcessStatus>(), NAME_BYTES + TEXT_BYTES + 16 + 8);
        assert_eq!(
            core::mem::size_of::<ControlResponse>(),
            8 + TEXT_BYTES
                + MAX_PROCESSES * core::mem::size_of::<ProcessStatus>()
                + 8
                + MAX_TEAMMATE_CLOCKS * (4 + core::mem::size_of::<ipc_types::TeammateClock>())
        );
    }

    #[test]
    fn fixed_text_cuts_at_a_character_boundary() {
        let t: [u8; 4] = fixed_text("abé"); // é is 2 bytes: fits exactly
        assert_eq!(text_of(&t), "abé");
        let t: [u8; 3] = fixed_text("abé");
        assert_eq!(text_of(&t), "ab");
        assert_eq!(text_of(&[b'x', 0, b'y']), "x");
    }
}

/// `demait status`: ask a running supervisor for the status of its processes.
#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    /// iceoryx2 prefix of the supervisor's launch file (else $DEMAIT_IOX_PREFIX, else the default).
    #[arg(long)]
    pub iox_prefix: Option<String>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// How long to wait for the supervisor's answer (s).
    #[arg(long, default_value_t = 2.0)]
    pub timeout_s: f64,
}

/// `demait ctl`: send a command to a running supervisor.
#[derive(Debug, clap::Args)]
pub struct CtlArgs {
    /// restart | stop | start
    pub action: String,
    /// The process (its launch-file name).
    pub name: String,
    /// iceoryx2 prefix of the supervisor's launch file (else $DEMAIT_IOX_PREFIX, else the default).
    #[arg(long)]
    pub iox_prefix: Option<String>,
    /// Print the answer as JSON.
    #[arg(long)]
    pub json: bool,
    /// How long to wait for the supervisor's answer (s).
    #[arg(long, default_value_t = 2.0)]
    pub timeout_s: f64,
}

fn print_report(report: &Report, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
        return Ok(());
    }
    println!("{:<28} {:>8} {:<12} {:>8} {:>10}  last cause", "process", "pid", "state", "restarts", "beat_ms");
    for p in &report.processes {
        let beat = p.heartbeat_age_ms.map_or("-".to_string(), |ms| ms.to_string());
        println!("{:<28} {:>8} {:<12} {:>8} {:>10}  {}", p.name, p.pid, p.state, p.restarts, beat, p.last_cause);
    }
    if !report.teammate_clocks.is_empty() {
        println!();
        println!("teammate clocks (radio gateway: teammate's mission time minus ours, low by the radio delay)");
        println!("{:>8} {:>8} {:>14} {:>10} {:>14}  ", "robot", "teammate", "offset_ms", "frames", "dropped_skew");
        for c in &report.teammate_clocks {
            let flag = if c.beyond_tolerance { "BEYOND TOLERANCE: frames dropped" } else { "" };
            println!(
                "{:>8} {:>8} {:>14.3} {:>10} {:>14}  {flag}",
                c.observer, c.teammate, c.offset_ms, c.frames_measured, c.frames_dropped_clock_skew
            );
        }
    }
    Ok(())
}

/// Runs `demait status`.
pub fn status_cli(args: StatusArgs) -> anyhow::Result<()> {
    let report = call(args.iox_prefix.as_deref(), request(command::STATUS, ""), Duration::from_secs_f64(args.timeout_s.max(0.01)))?;
    print_report(&report, args.json)
}

/// Runs `demait ctl ACTION NAME`; fails unless the supervisor accepted the command.
pub fn ctl_cli(args: CtlArgs) -> anyhow::Result<()> {
    let code = match args.action.as_str() {
        "restart" => command::RESTART,
        "stop" => command::STOP,
        "start" => command::START,
        other => anyhow::bail!("unknown action {other:?} (restart, stop, start)"),
    };
    let report = call(args.iox_prefix.as_deref(), request(code, &args.name), Duration::from_secs_f64(args.timeout_s.max(0.01)))?;
    if args.json {
        print_report(&report, true)?;
    }
    if report.result != "ok" {
        anyhow::bail!("{} {}: {} ({})", args.action, args.name, report.message, report.result);
    }
    if !args.json {
        println!("{} {}: {}", args.action, args.name, report.message);
    }
    Ok(())
}
