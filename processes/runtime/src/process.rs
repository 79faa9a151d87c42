//! `main` for a stage process: common arguments, config loading, hosting, exit codes.

use crate::clock::WallClock;
use crate::config::{load_config, CONFIG_EXIT_CODE};
use crate::ipc::{HostOptions, IpcHost, TimeSource};
use crate::stage::{PortDeclarations, Stage};
use serde::de::DeserializeOwned;
use std::path::PathBuf;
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
}

/// Parses arguments, loads the config (exit 2 on any config error), builds the stage with
/// `build`, hosts it until SIGTERM or the simulation's end, and maps the outcome to an exit code.
pub fn run_stage<C, F>(process_name: &str, build: F) -> ExitCode
where
    C: DeserializeOwned + Default,
    F: FnOnce(&StageArgs, C, &mut PortDeclarations) -> Result<Box<dyn Stage>, Box<dyn std::error::Error>>,
{
    use clap::Parser;
    crate::logging::init(process_name);
    let args = StageArgs::parse();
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
