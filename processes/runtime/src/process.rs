//! `main` for a stage process: common arguments, config loading, hosting, exit codes.

use crate::clock::WallClock;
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
    /// CLOCK_MONOTONIC (ns) at the mission epoch; default: this process's start.
    #[arg(long)]
    pub epoch_origin_ns: Option<u64>,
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
    let (chrome, flush) = tracing_chrome::ChromeLayerBuilder::new()
        .writer(std::io::BufWriter::new(file))
        .include_args(true)
        .include_locations(false)
        .build();
    let env = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr).with_target(false).with_filter(env);
    let targets = tracing_subscriber::filter::Targets::new()
        .with_default(tracing::Level::INFO)
        .with_target("runtime", tracing::Level::DEBUG);
    let _ = tracing_subscriber::registry().with(fmt).with(chrome.with_filter(targets)).try_init();
    tracing::debug!(monotonic_ns = crate::clock::monotonic_ns(), process = process_name, "trace_clock");
    Ok(Some(TraceGuard { _flush: flush }))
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
        TimeSource::Wall(args.epoch_origin_ns.map_or_else(WallClock::starting_now, |o| WallClock { epoch_monotonic_ns: o }))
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
