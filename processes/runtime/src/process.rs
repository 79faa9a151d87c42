//! `main` for a stage process: common arguments, config loading, hosting, exit codes.

use crate::clock::{parse_mission_epoch, Clock, ClockReading, EpochError, WallClock, EPOCH_ORIGIN_ENV, MISSION_EPOCH_ENV};
use crate::config::{load_config, CONFIG_EXIT_CODE};
use crate::ipc::{HostOptions, IpcHost, TimeSource};
use crate::stage::{PortDeclarations, Stage};
use serde::de::DeserializeOwned;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Arguments every stage process accepts (the supervisor passes them).
#[derive(Debug, Clone, clap::Parser)]
pub struct StageArgs {
    /// The robot this stage serves.
    #[arg(long, default_value_t = 0)]
    pub agent: u32,
    /// The stage's TOML config (defaults when absent).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run on the simulator's lockstep clock instead of the wall clock.
    #[arg(long)]
    pub lockstep: bool,
    /// iceoryx2 resource prefix of the mission (else $DEMAIT_IOX_PREFIX, else iceoryx2's default).
    #[arg(long)]
    pub iox_prefix: Option<String>,
    /// Hot-swap generation stamped on outputs.
    #[arg(long, default_value_t = 0)]
    pub epoch: u32,
    /// CLOCK_MONOTONIC (ns) at the mission epoch (one host, no real-time base); default:
    /// $DEMAIT_EPOCH_ORIGIN_NS, else this process's start. Not with a mission epoch.
    #[arg(long)]
    pub epoch_origin_ns: Option<u64>,
    /// The mission epoch, RFC 3339 UTC (e.g. 2025-06-01T00:00:00Z): mission time is
    /// CLOCK_REALTIME minus it, shared by every robot whose clock is on GPS time; default:
    /// $DEMAIT_MISSION_EPOCH (set by the supervisor from the launch file).
    #[arg(long)]
    pub mission_epoch: Option<String>,
    /// Health heartbeat period (s).
    #[arg(long, default_value_t = 1.0)]
    pub health_period_s: f64,
    /// Seed for the stage's RNG (overrides the config's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Write the tracing spans (one per stage step) to this file as Chrome-trace / Perfetto JSON.
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// Threads for the stage's parallel kernels (rayon), the stage's own thread counted as the
    /// first: with 1 they run inline, with no hand-off to a worker and no worker spinning after.
    /// 0: rayon's default (`RAYON_NUM_THREADS`, else one per core). Results do not depend on it.
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
}

/// Sizes the process's rayon pool: `threads` (≥ 1) threads with the calling thread as the first
/// worker, so kernels called from it run there; 0 leaves rayon's default. Call it once, from the
/// thread that runs the stage, before any parallel kernel.
pub fn configure_threads(threads: usize) -> Result<(), rayon::ThreadPoolBuildError> {
    if threads == 0 {
        return Ok(());
    }
    rayon::ThreadPoolBuilder::new().num_threads(threads).use_current_thread().build_global()
}

/// Keeps the Chrome-trace writer alive; dropping it writes the end of the JSON and closes the
/// file (a process killed before that leaves a file without its closing `]`).
pub struct TraceGuard {
    _flush: tracing_chrome::FlushGuard,
}

impl core::fmt::Debug for TraceGuard {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("TraceGuard")
    }
}

/// Name of the event each trace starts with: its `monotonic_ns` argument is `CLOCK_MONOTONIC`
/// at that event, so traces of several processes can be put on one time axis (their `ts` are
/// microseconds since each process's own trace start).
pub const TRACE_CLOCK_EVENT: &str = "trace_clock";

/// Installs logging (stderr, `RUST_LOG`, default `info`) and, with `trace`, a Chrome-trace
/// layer writing to that file: every `runtime` span and event at debug level and above (the
/// hosts' `step` spans with stage kind and agent) plus everything at info level and above.
pub fn init_tracing(process_name: &str, trace: Option<&Path>) -> Result<Option<TraceGuard>, std::io::Error> {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    use tracing_subscriber::Layer;
    let Some(path) = trace else {
        crate::logging::init(process_name);
        return Ok(None);
    };
    let file = std::fs::File::create(path)?;
    let (chrome, flush) =
        tracing_chrome::ChromeLayerBuilder::new().writer(std::io::BufWriter::new(file)).include_args(true).include_locations(false).build();
    let env = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr).with_target(false).with_filter(env);
    let targets =
        tracing_subscriber::filter::Targets::new().with_default(tracing::Level::INFO).with_target("runtime", tracing::Level::DEBUG);
    let _ = tracing_subscriber::registry().with(fmt).with(chrome.with_filter(targets)).try_init();
    tracing::debug!(monotonic_ns = crate::clock::monotonic_ns(), process = process_name, "trace_clock");
    Ok(Some(TraceGuard { _flush: flush }))
}

/// Why a stage's clock cannot be set up (exit code 2, like a config error).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ClockSetupError {
    /// Both a mission epoch and a monotonic origin were given.
    #[error("--mission-epoch and --epoch-origin-ns are two different time bases: give one")]
    TwoBases,
    /// The mission epoch is malformed, out of range or ahead of the clock.
    #[error("{source} (from {origin})")]
    Epoch {
        /// What is wrong with it.
        source: EpochError,
        /// Where it came from (the argument or the environment variable).
        origin: &'static str,
    },
    /// `$DEMAIT_EPOCH_ORIGIN_NS` is not a number of nanoseconds.
    #[error("${EPOCH_ORIGIN_ENV} = {0:?} is not a CLOCK_MONOTONIC reading in ns")]
    BadOrigin(String),
}

/// The flight clock of a stage started with `args` at `start`: the arguments first
/// (`--mission-epoch`, `--epoch-origin-ns`), then the supervisor's environment
/// ([`MISSION_EPOCH_ENV`], [`EPOCH_ORIGIN_ENV`], read through `environment`), else the process's
/// start on the monotonic clock.
pub fn wall_clock(
    args: &StageArgs,
    environment: impl Fn(&str) -> Option<String>,
    start: ClockReading,
) -> Result<WallClock, ClockSetupError> {
    let on_epoch = |text: &str, origin: &'static str| {
        parse_mission_epoch(text)
            .and_then(|epoch| WallClock::from_mission_epoch(epoch, start))
            .map_err(|source| ClockSetupError::Epoch { source, origin })
    };
    match (&args.mission_epoch, args.epoch_origin_ns) {
        (Some(_), Some(_)) => Err(ClockSetupError::TwoBases),
        (Some(epoch), None) => on_epoch(epoch, "--mission-epoch"),
        (None, Some(origin)) => Ok(WallClock::from_monotonic_origin(origin)),
        (None, None) => {
            if let Some(epoch) = environment(MISSION_EPOCH_ENV) {
                on_epoch(&epoch, "$DEMAIT_MISSION_EPOCH")
            } else if let Some(origin) = environment(EPOCH_ORIGIN_ENV) {
                origin.trim().parse().map(WallClock::from_monotonic_origin).map_err(|_| ClockSetupError::BadOrigin(origin))
            } else {
                Ok(WallClock::from_monotonic_origin(start.monotonic_ns))
            }
        }
    }
}

/// Parses arguments, loads the config (exit 2 on any config error), builds the stage with
/// `build`, hosts it until SIGTERM or the simulation's end, and maps the outcome to an exit code.
pub fn run_stage<C, F>(process_name: &str, build: F) -> ExitCode
where
    C: DeserializeOwned + Default,
    F: FnOnce(&StageArgs, C, &mut PortDeclarations) -> Result<Box<dyn Stage>, Box<dyn std::error::Error>>,
{
    use clap::Parser;
    let args = StageArgs::parse();
    let _trace = match init_tracing(process_name, args.trace.as_deref()) {
        Ok(guard) => guard,
        Err(e) => {
            eprintln!("{process_name}: cannot write the trace {:?}: {e}", args.trace);
            return ExitCode::from(CONFIG_EXIT_CODE as u8);
        }
    };
    if let Err(e) = configure_threads(args.threads) {
        eprintln!("{process_name}: cannot start {} threads: {e}", args.threads);
        return ExitCode::from(CONFIG_EXIT_CODE as u8);
    }
    let config: C = match &args.config {
        Some(path) => match load_config(path) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("{process_name}: {e}");
                return ExitCode::from(CONFIG_EXIT_CODE as u8);
            }
        },
        None => C::default(),
    };
    let mut ports = PortDeclarations::new();
    let stage = match build(&args, config, &mut ports) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("{process_name}: cannot build stage: {e}");
            return ExitCode::from(CONFIG_EXIT_CODE as u8);
        }
    };
    let time = if args.lockstep {
        TimeSource::Lockstep
    } else {
        let environment = |name: &str| std::env::var(name).ok().filter(|v| !v.is_empty());
        match wall_clock(&args, environment, ClockReading::now()) {
            Ok(clock) => {
                match clock.mission_epoch_unix_ns() {
                    Some(epoch_unix_ns) => {
                        tracing::info!(epoch_unix_ns, mission_time_ns = clock.now_ns(), "time base: CLOCK_REALTIME minus the mission epoch")
                    }
                    None => tracing::info!(
                        "time base: CLOCK_MONOTONIC from a host-local origin (no mission epoch: not shared with other robots)"
                    ),
                }
                TimeSource::Wall(clock)
            }
            Err(e) => {
                eprintln!("{process_name}: {e}");
                return ExitCode::from(CONFIG_EXIT_CODE as u8);
            }
        }
    };
    let options = HostOptions {
        agent: args.agent,
        epoch: args.epoch,
        iox_prefix: args.iox_prefix.clone(),
        time,
        health_period_ns: (args.health_period_s.max(0.001) * 1e9) as u64,
    };
    let result = IpcHost::new(stage, ports, options).and_then(IpcHost::run);
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = %e, "stage failed");
            eprintln!("{process_name}: {e}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    const S: u64 = 1_000_000_000;

    fn args(extra: &[&str]) -> StageArgs {
        StageArgs::try_parse_from(std::iter::once("stage").chain(extra.iter().copied())).unwrap()
    }

    /// The supervisor's environment puts stages started 35 s apart on one time base; the
    /// process's own start is the epoch only when nothing is given.
    #[test]
    fn the_supervisors_epoch_is_shared_by_processes_started_apart() {
        let epoch = parse_mission_epoch("2025-06-01T08:00:00Z").unwrap();
        let from_launch = |name: &str| (name == MISSION_EPOCH_ENV).then(|| "2025-06-01T08:00:00Z".to_string());
        let first = wall_clock(&args(&[]), from_launch, ClockReading { monotonic_ns: 10 * S, realtime_unix_ns: epoch + 100 * S }).unwrap();
        let second = wall_clock(&args(&[]), from_launch, ClockReading { monotonic_ns: 45 * S, realtime_unix_ns: epoch + 135 * S }).unwrap();
        assert_eq!(first.at_monotonic_ns(50 * S), 140 * S);
        assert_eq!(second.at_monotonic_ns(50 * S), 140 * S);

        let host_origin = |name: &str| (name == EPOCH_ORIGIN_ENV).then(|| (3 * S).to_string());
        let restarted = wall_clock(&args(&[]), host_origin, ClockReading { monotonic_ns: 45 * S, realtime_unix_ns: 0 }).unwrap();
        assert_eq!(restarted.at_monotonic_ns(50 * S), 47 * S);

        let alone = wall_clock(&args(&[]), |_| None, ClockReading { monotonic_ns: 45 * S, realtime_unix_ns: 0 }).unwrap();
        assert_eq!(alone.at_monotonic_ns(50 * S), 5 * S);
    }

    #[test]
    fn arguments_win_and_bad_epochs_are_refused() {
        let now = ClockReading { monotonic_ns: 10 * S, realtime_unix_ns: parse_mission_epoch("2025-06-01T08:00:10Z").unwrap() };
        let environment = |name: &str| (name == MISSION_EPOCH_ENV).then(|| "2025-06-01T08:00:00Z".to_string());
        let by_argument = wall_clock(&args(&["--mission-epoch", "2025-06-01T08:00:05Z"]), environment, now).unwrap();
        assert_eq!(by_argument.at_monotonic_ns(10 * S), 5 * S);
        let by_origin = wall_clock(&args(&["--epoch-origin-ns", "4000000000"]), environment, now).unwrap();
        assert_eq!(by_origin.at_monotonic_ns(10 * S), 6 * S);
        assert_eq!(
            wall_clock(&args(&["--mission-epoch", "2025-06-01T08:00:05Z", "--epoch-origin-ns", "1"]), |_| None, now),
            Err(ClockSetupError::TwoBases)
        );
        assert!(matches!(
            wall_clock(&args(&["--mission-epoch", "yesterday"]), |_| None, now),
            Err(ClockSetupError::Epoch { source: EpochError::Malformed(_), .. })
        ));
        assert!(matches!(
            wall_clock(&args(&["--mission-epoch", "2025-06-01T09:00:00Z"]), |_| None, now),
            Err(ClockSetupError::Epoch { source: EpochError::ClockBeforeEpoch { .. }, .. })
        ));
        let bad_origin = |name: &str| (name == EPOCH_ORIGIN_ENV).then(|| "soon".to_string());
        assert!(matches!(wall_clock(&args(&[]), bad_origin, now), Err(ClockSetupError::BadOrigin(_))));
    }
}
