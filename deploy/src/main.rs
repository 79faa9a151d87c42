//! `demait`: the DeMAIT command — missions, campaigns, hot swap, latency, benchmarks, tools.

use anyhow::{bail, Context as _, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

mod accounting;
mod bench_ipc;
mod campaign;
mod chaos;
mod control;
mod graph;
mod keeper;
mod latency;
mod launch;
mod mission;
mod pictures;
mod recording;
mod replay;
mod report;
mod study;
mod swap;
mod watch;

#[derive(Parser)]
#[command(name = "demait", version, about = "Decentralized multi-agent information-theoretic gas-leak search")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a simulated mission through the real process pipeline.
    Mission(mission::MissionArgs),
    /// Run a launch file under the supervisor until SIGTERM (or its primary process exits).
    Supervise {
        /// The launch file (TOML).
        launch: PathBuf,
    },
    /// Status of every process of a running supervisor (its control service).
    Status(control::StatusArgs),
    /// Command a running supervisor: restart, stop or start one process.
    Ctl(control::CtlArgs),
    /// Monte Carlo campaign of in-process trials (Table 2 of the paper).
    Campaign(campaign::CampaignArgs),
    /// The paper's whole study: every cell of Table 2 for every planner, as campaigns in one run.
    Study(study::StudyArgs),
    /// Replace one running stage with another binary, make-before-break.
    Swap(swap::SwapArgs),
    /// Print per-hop latency of a running pipeline (p50 / p99 / max, from its stages' health).
    Latency(latency::LatencyArgs),
    /// Print the stage graph of a launch file as Mermaid, after checking it: every process's
    /// inputs and outputs from its stage's port declarations (nothing is started or opened); an
    /// input no process publishes is an error, an output no process reads a warning. Default
    /// launch: the one `demait mission` writes for its defaults (case (a), 5 robots).
    Graph(graph::GraphArgs),
    /// Replay one stage of one robot against a recording (`demait mission --in-process
    /// --record`): its recorded inputs, on the recorded clock, into a fresh instance with the
    /// recorded config (or --config); writes its outputs to a new MCAP file and reports how they
    /// differ from the recorded ones, and for the estimator when its estimate first met the
    /// success criterion, replayed and recorded. Stages: estimator and waypoint_optimizer (the
    /// MI planner); the stage starts fresh at the recording's start; open loop (the recorded
    /// inputs do not react to the replayed outputs); the stage code is this binary's
    /// (replaying another binary, `--bin`, is not supported yet).
    Replay(replay::ReplayArgs),
    /// Run a benchmark and print its figures.
    Bench {
        /// ipc | estimator | mi | trajectory | controller | radio | sensor | sim
        which: String,
        /// Print JSON (the default output is JSON too; the flag is kept for scripts).
        #[arg(long)]
        json: bool,
        /// Fewer repetitions (smoke run).
        #[arg(long)]
        quick: bool,
    },
    /// Offline tools on recorded or hand-made data.
    #[command(subcommand)]
    Tool(Tool),
}

#[derive(Subcommand)]
enum Tool {
    /// Run the particle filter over a JSON list of measurements; print the estimate.
    Estimate {
        /// JSON measurements (see `estimator::tool`).
        #[arg(long)]
        measurements: PathBuf,
        /// Estimator config (TOML).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Mutual information and its gradient for a belief and robot waypoints.
    Mi {
        /// Clustered belief JSON.
        #[arg(long)]
        belief: PathBuf,
        /// Robots and waypoints JSON.
        #[arg(long)]
        robots: PathBuf,
        /// Horizon T.
        #[arg(long)]
        horizon: usize,
    },
    /// Render the MI field and gradient over the area (the paper's Fig 4) as SVG.
    Infomap {
        /// Clustered belief JSON.
        #[arg(long)]
        belief: PathBuf,
        /// chemical | range | bearing
        #[arg(long, default_value = "chemical")]
        sensor: String,
        /// Output SVG.
        #[arg(long, default_value = "map.svg")]
        out: PathBuf,
    },
    /// Minimum-snap trajectory through waypoints.
    Minsnap {
        /// Waypoints JSON.
        #[arg(long)]
        waypoints: PathBuf,
        /// Fixed segment times (s), comma separated; default: time allocation.
        #[arg(long, value_delimiter = ',')]
        times: Option<Vec<f64>>,
        /// Polynomial degree.
        #[arg(long)]
        degree: Option<usize>,
        /// Sample times (s), comma separated.
        #[arg(long, value_delimiter = ',')]
        samples: Option<Vec<f64>>,
    },
    /// Step an ORCA-only simulation.
    Orca {
        /// Scenario JSON.
        #[arg(long)]
        scenario: PathBuf,
        /// Steps.
        #[arg(long, default_value_t = 100)]
        steps: usize,
    },
}

fn read(path: &PathBuf) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))
}

fn print_json(value: &serde_json::Value) -> Result<()> {
    println!("{}", serde_json::to_string_pretty(value)?);
    Ok(())
}

fn run_tool(tool: Tool) -> Result<()> {
    match tool {
        Tool::Estimate { measurements, config } => {
            let config: estimator::Config = match config {
                Some(p) => runtime::load_config(&p)?,
                None => estimator::Config::default(),
            };
            print_json(&estimator::tool::estimate_from_json(&read(&measurements)?, config)?)
        }
        Tool::Mi { belief, robots, horizon } => print_json(&waypoint_optimizer::tool::mi_json(&read(&belief)?, &read(&robots)?, horizon)?),
        Tool::Infomap { belief, sensor, out } => {
            let kind: waypoint_optimizer::tool::SensorKind = sensor.parse().map_err(|e| anyhow::anyhow!("--sensor {sensor:?}: {e:?}"))?;
            let svg = waypoint_optimizer::tool::infomap_svg(&read(&belief)?, kind, &Default::default())?;
            std::fs::write(&out, svg).with_context(|| format!("cannot write {}", out.display()))?;
            eprintln!("wrote {}", out.display());
            Ok(())
        }
        Tool::Minsnap { waypoints, times, degree, samples } => {
            print_json(&trajectory_planner::tool::minsnap_json(&read(&waypoints)?, times, degree, samples)?)
        }
        Tool::Orca { scenario, steps } => print_json(&controller::tool::orca_json(&read(&scenario)?, steps)?),
    }
}

fn run_bench(which: &str, quick: bool) -> Result<()> {
    let value = match which {
        "ipc" => bench_ipc::run(quick)?,
        "estimator" => estimator::bench::bench_json(quick),
        "mi" => waypoint_optimizer::bench::bench_json(quick),
        "trajectory" => trajectory_planner::bench::bench_json(quick),
        "controller" => controller::bench::bench_json(quick),
        "radio" => radio_gateway::bench::bench_json(quick),
        "sensor" => sensor_ingest::bench::bench_json(quick),
        "sim" => sim::bench::bench_json(quick),
        other => bail!("unknown benchmark {other:?} (ipc, estimator, mi, trajectory, controller, radio, sensor, sim)"),
    };
    print_json(&value)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // A campaign (or study) runs hundreds of trials in this process: every stage's routine info lines and
    // start-up warnings would be thousands of lines around the progress. Errors only, unless
    // RUST_LOG says otherwise. (Set before any thread exists.)
    if matches!(cli.command, Command::Campaign(_) | Command::Study(_)) && std::env::var_os("RUST_LOG").is_none() {
        std::env::set_var("RUST_LOG", "error");
    }
    // An in-process mission's stage spans are in this process: its --trace is written here.
    let own_trace = match &cli.command {
        Command::Mission(args) if args.in_process => args.trace.clone(),
        _ => None,
    };
    let _trace = match runtime::process::init_tracing("demait", own_trace.as_deref()) {
        Ok(guard) => guard,
        Err(e) => {
            eprintln!("demait: cannot write the trace {own_trace:?}: {e}");
            return ExitCode::from(runtime::CONFIG_EXIT_CODE as u8);
        }
    };
    let result = match cli.command {
        Command::Mission(args) => mission::run(args),
        Command::Supervise { launch } => mission::supervise(&launch),
        Command::Status(args) => control::status_cli(args),
        Command::Ctl(args) => control::ctl_cli(args),
        Command::Campaign(args) => campaign::run(args),
        Command::Study(args) => study::run(args),
        Command::Swap(args) => swap::swap_cli(args),
        Command::Graph(args) => graph::run(&args),
        Command::Latency(args) => latency::run(&args),
        Command::Replay(args) => replay::run(&args),
        Command::Bench { which, json: _, quick } => run_bench(&which, quick),
        Command::Tool(tool) => run_tool(tool),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if let Some(config) = e.downcast_ref::<runtime::ConfigError>() {
                eprintln!("demait: {config}");
                return ExitCode::from(runtime::CONFIG_EXIT_CODE as u8);
            }
            eprintln!("demait: {e:#}");
            ExitCode::FAILURE
        }
    }
}
