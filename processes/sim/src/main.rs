//! `demait-sim`: the simulator process. It owns the simulated world and the lockstep clock:
//! it hosts [`sim::stage::SimStage`] as the lockstep master ([`runtime::ipc::IpcHost::run_master`])
//! over iceoryx2, and talks to the robots' controllers and radio gateways over UDP on 127.0.0.1.
//!
//! ```text
//! demait-sim [--scenario FILE.toml] [--seed N] [--duration-s S] [--agents N]
//!            [--iox-prefix P] [--mavlink-base-port B] [--radio-base-port R]
//!            [--participants "0:sensor_ingest,0:estimator,*:controller"]
//!            [--max-step-s 0.1] [--stall-timeout-s 30]
//! ```
//!
//! # UDP port convention (127.0.0.1)
//! For agent `a` (0-based):
//! * MAVLink: the simulator's emulated autopilot binds `B + 2a`; agent `a`'s controller binds
//!   `B + 2a + 1`. Each side sends to the other's port (one MAVLink 2 frame per datagram from
//!   the simulator; the controller may send several per datagram). Default `B` = 14580, so agent
//!   0's autopilot sits where PX4 SITL instance 0's onboard link does.
//! * Radio: the simulated radio channel binds `R + 2a`; agent `a`'s radio gateway binds
//!   `R + 2a + 1`. A datagram the gateway sends is one radio frame broadcast to the team; every
//!   copy that survives the channel arrives at the receiving gateway's port as one datagram.
//!   Default `R` = 14900.
//!
//! # Participants
//! The master waits every tick for the acknowledgement of every participant. Default: the six
//! robot stages of every agent. `--participants ""` runs with none (the world alone, as fast as
//! the machine goes); `*` as the agent means every agent; stage names as in
//! `ipc_types::StageKind::name` (`test` for test stages).
//!
//! # Outputs and exit
//! `raw_sensor` of every agent and `sim/ground_truth` (1 Hz and at the end). The run ends at the
//! duration (the scenario's `duration_s`, or `--duration-s`; default 900 s): a shutdown tick
//! stops every participant and the process exits 0. SIGTERM / SIGINT end it early the same way
//! (exit 0). Bad arguments or scenario: exit 2; a stalled participant or an IPC failure: exit 1.

use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use runtime::ipc::{HostOptions, IpcHost, MasterOptions, TimeSource};
use runtime::link::{DatagramLink, UdpLink};
use runtime::PortDeclarations;
use sim::stage::{all_participants, parse_participants, udp_port, SimStage};
use sim::Scenario;

/// Exit code for bad arguments or an invalid scenario (the same as a stage's config error).
const USAGE_EXIT_CODE: u8 = runtime::CONFIG_EXIT_CODE as u8;

/// The simulator process (see the crate docs).
#[derive(Debug, Parser)]
#[command(name = "demait-sim", about = "DeMAIT simulated world and lockstep master")]
struct Args {
    /// Scenario TOML file (default: the paper's case (a)).
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// World seed (default: the scenario's `seed`).
    #[arg(long)]
    seed: Option<u64>,
    /// Simulated mission length in seconds (default: the scenario's `duration_s`, 900 s).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Number of agents (replaces the scenario's agents by N in the lower-left corner).
    #[arg(long)]
    agents: Option<usize>,
    /// iceoryx2 resource prefix of the mission (else $DEMAIT_IOX_PREFIX, else the default).
    #[arg(long)]
    iox_prefix: Option<String>,
    /// MAVLink base port B: the autopilot of agent a binds B + 2a, its controller B + 2a + 1.
    #[arg(long, default_value_t = 14580)]
    mavlink_base_port: u16,
    /// Radio base port R: the channel binds R + 2a for agent a, its gateway R + 2a + 1.
    #[arg(long, default_value_t = 14900)]
    radio_base_port: u16,
    /// Lockstep participants "AGENT:STAGE,..." (`*` = every agent; "" = none). Default: the six
    /// robot stages of every agent.
    #[arg(long)]
    participants: Option<String>,
    /// Largest simulated step between ticks (s).
    #[arg(long, default_value_t = 0.1)]
    max_step_s: f64,
    /// How long to wait for a participant's acknowledgement before giving up (s).
    #[arg(long, default_value_t = 30.0)]
    stall_timeout_s: f64,
    /// Write one line per tick of where the wall time went to this file
    /// (`runtime::lockstep::TickTrace`; `demait mission --tick-trace` summarizes it).
    #[arg(long)]
    tick_trace: Option<PathBuf>,
}

fn loopback(port: u16) -> SocketAddr {
    SocketAddr::V4(SocketAddrV4::new(Ipv4Addr::LOCALHOST, port))
}

/// One UDP link per agent: bind `base + 2a`, peer `base + 2a + 1`.
fn udp_links(base: u16, agents: usize, what: &str) -> Result<Vec<Box<dyn DatagramLink>>, String> {
    (0..agents)
        .map(|a| {
            let (Some(local), Some(peer)) = (udp_port(base, a, false), udp_port(base, a, true)) else {
                return Err(format!("{what} base port {base}: agent {a}'s ports exceed 65535"));
            };
            UdpLink::bind(loopback(local), Some(loopback(peer)))
                .map(|l| Box::new(l) as Box<dyn DatagramLink>)
                .map_err(|e| format!("cannot bind {what} port {local} for agent {a}: {e}"))
        })
        .collect()
}

fn seconds(s: f64, what: &str) -> Result<Duration, String> {
    if s.is_finite() && s > 0.0 {
        Ok(Duration::from_secs_f64(s))
    } else {
        Err(format!("{what} must be a positive number of seconds, got {s}"))
    }
}

fn main() -> ExitCode {
    runtime::logging::init("demait-sim");
    let args = Args::parse();
    let prepared = (|| -> Result<_, String> {
        let mut scenario = match &args.scenario {
            Some(path) => sim::scenario_from_file(path).map_err(|e| e.to_string())?,
            None => Scenario::paper_case_a(),
        };
        if let Some(n) = args.agents {
            scenario = scenario.with_agent_count(n);
        }
        if let Some(d) = args.duration_s {
            scenario.duration_s = d;
        }
        scenario.validate().map_err(|e| e.to_string())?;
        let seed = args.seed.unwrap_or(scenario.seed);
        let agents = scenario.agents.len();
        let participants = match &args.participants {
            Some(text) => parse_participants(text, agents).map_err(|e| e.to_string())?,
            None => all_participants(agents),
        };
        let max_step = seconds(args.max_step_s, "--max-step-s")?;
        let stall_timeout = seconds(args.stall_timeout_s, "--stall-timeout-s")?;
        Ok((scenario, seed, participants, max_step, stall_timeout))
    })();
    let (scenario, seed, participants, max_step, stall_timeout) = match prepared {
        Ok(p) => p,
        Err(e) => {
            eprintln!("demait-sim: {e}");
            return ExitCode::from(USAGE_EXIT_CODE);
        }
    };
    let agents = scenario.agents.len();
    let links =
        udp_links(args.mavlink_base_port, agents, "mavlink").and_then(|m| udp_links(args.radio_base_port, agents, "radio").map(|r| (m, r)));
    let (mavlink_links, radio_links) = match links {
        Ok(l) => l,
        Err(e) => {
            eprintln!("demait-sim: {e}");
            return ExitCode::FAILURE;
        }
    };
    let name = scenario.name.clone();
    let mut ports = PortDeclarations::new();
    let stage = match SimStage::new(scenario, seed, &mut ports, mavlink_links, radio_links) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("demait-sim: {e}");
            return ExitCode::from(USAGE_EXIT_CODE);
        }
    };
    let end_ns = stage.duration_ns();
    tracing::info!(scenario = %name, seed, agents, participants = participants.len(), end_s = end_ns as f64 / 1e9, "simulator starting");
    let options = HostOptions {
        agent: 0,
        epoch: 0,
        iox_prefix: args.iox_prefix.clone(),
        time: TimeSource::Lockstep,
        health_period_ns: 1_000_000_000,
    };
    let host = match IpcHost::new(Box::new(stage), ports, options) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("demait-sim: {e}");
            return ExitCode::FAILURE;
        }
    };
    let master =
        MasterOptions { participants, end_ns, max_step_ns: max_step.as_nanos() as u64, stall_timeout, tick_trace: args.tick_trace.clone() };
    match host.run_master(master) {
        Ok(report) => {
            tracing::info!(
                ticks = report.ticks,
                end_s = report.end_ns as f64 / 1e9,
                slow_ticks = report.slow_ticks,
                terminated = report.terminated,
                "simulation over"
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!(error = %e, "simulation failed");
            eprintln!("demait-sim: {e}");
            ExitCode::FAILURE
        }
    }
}
