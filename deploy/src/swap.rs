//! Live hot swap in a mission (`demait mission --swap-at T:STAGE=BIN`): at simulated time `T`
//! the supervisor replaces one robot's stage by another binary speaking the same services,
//! make-before-break, or break-before-make for a stage that owns a device (see
//! [`crate::launch::Supervisor::swap`]), and the mission measures the gap
//! between the old instance's last output and the new instance's first one.

use anyhow::{anyhow, bail, Result};
use ipc_types::{
    EstimateTopic, MeasurementTopic, NeighborStateTopic, StageKind, Topic, TrajectoryTopic, VehicleStateTopic, WaypointsTopic,
};
use runtime::ipc::{HostError, TopicSubscriber};
use std::time::Instant;

/// One scheduled swap.
#[derive(Debug, Clone, PartialEq)]
pub struct SwapPlan {
    /// Simulated time of the swap (s).
    pub at_s: f64,
    /// Robot.
    pub agent: u32,
    /// Stage replaced.
    pub stage: StageKind,
    /// Binary of the replacement (a path, or a name looked up next to `demait`).
    pub binary: String,
}

/// Parses `T:STAGE=BIN` or `T:aN.STAGE=BIN` (robot 0 when `aN.` is left out), e.g.
/// `300:waypoint_optimizer=demait-raster-planner`.
pub fn parse_swap(text: &str) -> Result<SwapPlan> {
    let (at, rest) = text.split_once(':').ok_or_else(|| anyhow!("--swap-at {text:?}: expected T:STAGE=BIN"))?;
    let (target, binary) = rest.split_once('=').ok_or_else(|| anyhow!("--swap-at {text:?}: expected T:STAGE=BIN"))?;
    let at_s: f64 = at.trim().parse().map_err(|_| anyhow!("--swap-at {text:?}: {at:?} is not a time in seconds"))?;
    if !(at_s.is_finite() && at_s >= 0.0) {
        bail!("--swap-at {text:?}: the time must be ≥ 0 s");
    }
    let (agent, stage_name) = match target.split_once('.') {
        Some((a, s)) => {
            let n = a.strip_prefix('a').and_then(|n| n.parse().ok()).ok_or_else(|| anyhow!("--swap-at {text:?}: robot {a:?} is not aN"))?;
            (n, s)
        }
        None => (0, target),
    };
    let stage = crate::chaos::VICTIM_STAGES
        .into_iter()
        .find(|k| k.name() == stage_name)
        .ok_or_else(|| anyhow!("--swap-at {text:?}: unknown stage {stage_name:?} (one of sensor_ingest, estimator, waypoint_optimizer, trajectory_planner, controller, radio_gateway)"))?;
    if binary.trim().is_empty() {
        bail!("--swap-at {text:?}: empty binary");
    }
    Ok(SwapPlan { at_s, agent, stage, binary: binary.trim().to_string() })
}

/// The output a stage publishes, watched for its epochs.
enum OutputWatch {
    Measurement(TopicSubscriber<MeasurementTopic>),
    Estimate(TopicSubscriber<EstimateTopic>),
    Waypoints(TopicSubscriber<WaypointsTopic>),
    Trajectory(TopicSubscriber<TrajectoryTopic>),
    VehicleState(TopicSubscriber<VehicleStateTopic>),
    NeighborState(TopicSubscriber<NeighborStateTopic>),
}

fn drain<T: Topic>(s: &mut TopicSubscriber<T>, out: &mut Vec<(u32, u64)>) {
    s.drain(|m| {
        let h = ipc_types::Message::header(m);
        out.push((h.epoch, h.sent_ns));
    });
}

impl OutputWatch {
    fn open(node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>, agent: u32, stage: StageKind) -> Result<Self, HostError> {
        Ok(match stage {
            StageKind::SensorIngest => Self::Measurement(TopicSubscriber::new(node, agent)?),
            StageKind::Estimator => Self::Estimate(TopicSubscriber::new(node, agent)?),
            StageKind::TrajectoryPlanner => Self::Trajectory(TopicSubscriber::new(node, agent)?),
            StageKind::Controller => Self::VehicleState(TopicSubscriber::new(node, agent)?),
            StageKind::RadioGateway => Self::NeighborState(TopicSubscriber::new(node, agent)?),
            _ => Self::Waypoints(TopicSubscriber::new(node, agent)?),
        })
    }

    fn drain(&mut self) -> Vec<(u32, u64)> {
        let mut out = Vec::new();
        match self {
            Self::Measurement(s) => drain(s, &mut out),
            Self::Estimate(s) => drain(s, &mut out),
            Self::Waypoints(s) => drain(s, &mut out),
            Self::Trajectory(s) => drain(s, &mut out),
            Self::VehicleState(s) => drain(s, &mut out),
            Self::NeighborState(s) => drain(s, &mut out),
        }
        out
    }
}

/// What one swap did (`result.json` → `swaps`).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct SwapReport {
    /// `aN.stage=binary`.
    pub swap: String,
    /// Simulated time the swap began (s).
    pub started_s: f64,
    /// The epoch the new instance publishes with.
    pub epoch: u32,
    /// Whether the new instance took over (the old one stopped).
    pub completed: bool,
    /// Simulated time between the old instance's last output and the new one's first (ms).
    pub gap_sim_ms: Option<f64>,
    /// Wall time between the mission seeing those two outputs (ms).
    pub gap_wall_ms: Option<f64>,
    /// Wall time from the start of the swap to the new instance's first output (ms).
    pub first_output_wall_ms: Option<f64>,
}

/// A swap in progress or done.
struct Active {
    plan: SwapPlan,
    output: OutputWatch,
    started: Instant,
    epoch: u32,
    last_old: Option<(u64, Instant)>,
    report: SwapReport,
}

/// Runs the planned swaps of a mission.
pub struct Swapper {
    planned: Vec<SwapPlan>,
    /// The outputs of the planned swaps' stages, watched from the start (the old instance's last
    /// output may come long before the swap). Same order as `planned`.
    watches: Vec<Option<(OutputWatch, Option<(u64, Instant)>)>>,
    opened: bool,
    active: Vec<Active>,
}

impl std::fmt::Debug for Swapper {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Swapper").field("planned", &self.planned).field("active", &self.active.len()).finish()
    }
}

impl Swapper {
    /// A swapper for these plans (sorted by time).
    pub fn new(mut planned: Vec<SwapPlan>) -> Self {
        planned.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        planned.reverse();
        Self { watches: Vec::new(), opened: false, planned, active: Vec::new() }
    }

    /// Starts due swaps and watches outputs.
    pub fn poll(
        &mut self,
        node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        now_ns: u64,
        supervisor: &mut crate::launch::Supervisor,
    ) {
        if !self.opened {
            self.opened = true;
            self.watches = self
                .planned
                .iter()
                .map(|p| match OutputWatch::open(node, p.agent, p.stage) {
                    Ok(o) => Some((o, None)),
                    Err(e) => {
                        tracing::warn!(agent = p.agent, stage = p.stage.name(), error = %e, "cannot watch a swapped stage's output");
                        None
                    }
                })
                .collect();
        }
        for (output, last) in self.watches.iter_mut().flatten() {
            if let Some(&(_, sent_ns)) = output.drain().last() {
                *last = Some((sent_ns, Instant::now()));
            }
        }
        while self.planned.last().is_some_and(|p| p.at_s * 1e9 <= now_ns as f64) {
            let (Some(plan), Some(watch)) = (self.planned.pop(), self.watches.pop()) else { break };
            let name = format!("a{}_{}", plan.agent, plan.stage.name());
            let label = format!("a{}.{}={}", plan.agent, plan.stage.name(), plan.binary);
            let Some((output, last_old)) = watch else { continue };
            let config = match plan.stage {
                StageKind::WaypointOptimizer => crate::mission::swap_config(plan.agent, &plan.binary),
                _ => None,
            };
            match supervisor.swap(&name, Some(&plan.binary), config) {
                Ok(epoch) => {
                    tracing::info!(swap = %label, epoch, "swap started");
                    let report = SwapReport { swap: label, started_s: now_ns as f64 * 1e-9, epoch, ..SwapReport::default() };
                    self.active.push(Active { plan, output, started: Instant::now(), epoch, last_old, report });
                }
                Err(e) => tracing::warn!(swap = %label, error = %e, "swap refused"),
            }
        }
        for a in &mut self.active {
            for (epoch, sent_ns) in a.output.drain() {
                if epoch < a.epoch {
                    a.last_old = Some((sent_ns, Instant::now()));
                } else if a.report.gap_sim_ms.is_none() {
                    let now = Instant::now();
                    a.report.first_output_wall_ms = Some(now.duration_since(a.started).as_secs_f64() * 1e3);
                    if let Some((old_ns, old_at)) = a.last_old {
                        a.report.gap_sim_ms = Some(sent_ns.saturating_sub(old_ns) as f64 * 1e-6);
                        a.report.gap_wall_ms = Some(now.duration_since(old_at).as_secs_f64() * 1e3);
                    }
                }
            }
            let name = format!("a{}_{}", a.plan.agent, a.plan.stage.name());
            a.report.completed = supervisor.swap_completed(&name);
        }
    }

    /// The reports of every swap started.
    pub fn reports(&self) -> Vec<SwapReport> {
        self.active.iter().map(|a| a.report.clone()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_swap_specs() {
        let p = parse_swap("300:waypoint_optimizer=demait-raster-planner").expect("valid");
        assert_eq!(p, SwapPlan { at_s: 300.0, agent: 0, stage: StageKind::WaypointOptimizer, binary: "demait-raster-planner".into() });
        let p = parse_swap("12.5:a2.estimator=/opt/x/demait-estimator").expect("valid");
        assert_eq!((p.at_s, p.agent, p.stage), (12.5, 2, StageKind::Estimator));
        for bad in ["", "300", "300:foo=bar", "x:estimator=b", "-1:estimator=b", "3:estimator=", "3:b2.estimator=x"] {
            assert!(parse_swap(bad).is_err(), "{bad:?} must be refused");
        }
    }
}

/// `demait swap`: hot-swap one stage of one robot of a running supervisor.
#[derive(Debug, clap::Args)]
pub struct SwapArgs {
    /// The robot.
    #[arg(long)]
    pub agent: u32,
    /// The stage (sensor_ingest, estimator, waypoint_optimizer, trajectory_planner, controller,
    /// radio_gateway).
    #[arg(long)]
    pub stage: String,
    /// The replacement binary (default: the same binary, e.g. after an upgrade in place).
    #[arg(long = "bin")]
    pub binary: Option<String>,
    /// The replacement's config file (default: the replaced stage's; a different binary usually
    /// needs its own, since configs are strict).
    #[arg(long)]
    pub config: Option<String>,
    /// iceoryx2 prefix of the supervisor's launch file (else $DEMAIT_IOX_PREFIX, else the default).
    #[arg(long)]
    pub iox_prefix: Option<String>,
    /// How long to wait for the replacement to take over (s).
    #[arg(long, default_value_t = 10.0)]
    pub timeout_s: f64,
    /// Print the result as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `demait swap`: asks the supervisor to swap, then watches the stage's output until the
/// replacement is in charge and reports the gap between the old and the new instance's outputs.
pub fn swap_cli(args: SwapArgs) -> Result<()> {
    use crate::control::{call, command, fixed_text, ControlRequest, BINARY_BYTES};
    use std::time::Duration;
    let stage = crate::chaos::VICTIM_STAGES
        .into_iter()
        .find(|k| k.name() == args.stage)
        .ok_or_else(|| anyhow!("unknown stage {:?}", args.stage))?;
    let name = format!("a{}_{}", args.agent, stage.name());
    let prefix = args.iox_prefix.clone().or_else(|| std::env::var(runtime::iox::PREFIX_ENV).ok());
    let node = runtime::ipc::tool_node("demait_swap", prefix.as_deref())?;
    let mut output = OutputWatch::open(&node, args.agent, stage)?;
    let answer_timeout = Duration::from_secs(2);
    let before = call(prefix.as_deref(), crate::control::request(command::STATUS, ""), answer_timeout)?;
    let old_pid =
        before.processes.iter().find(|p| p.name == name).map(|p| p.pid).ok_or_else(|| anyhow!("the supervisor runs no {name:?}"))?;
    let binary = args.binary.clone().unwrap_or_default();
    if binary.len() > BINARY_BYTES {
        bail!("--bin is longer than {BINARY_BYTES} bytes");
    }
    let config = args.config.clone().unwrap_or_default();
    if config.len() > BINARY_BYTES {
        bail!("--config is longer than {BINARY_BYTES} bytes");
    }
    let request = ControlRequest {
        command: command::SWAP,
        reserved: 0,
        name: fixed_text(&name),
        binary: fixed_text(&binary),
        config: fixed_text(&config),
    };
    let started = Instant::now();
    let answer = call(prefix.as_deref(), request, answer_timeout)?;
    if answer.result != "ok" {
        bail!("swap {name}: {} ({})", answer.message, answer.result);
    }
    let epoch: u32 = answer.message.trim_end_matches(')').rsplit(' ').next().and_then(|e| e.parse().ok()).unwrap_or(1);
    let deadline = started + Duration::from_secs_f64(args.timeout_s.max(0.1));
    let mut report = SwapReport { swap: format!("a{}.{}={binary}", args.agent, stage.name()), epoch, ..SwapReport::default() };
    let mut last_old: Option<(u64, Instant)> = None;
    let mut new_pid = None;
    while Instant::now() < deadline {
        for (e, sent_ns) in output.drain() {
            if e < epoch {
                last_old = Some((sent_ns, Instant::now()));
            } else if report.first_output_wall_ms.is_none() {
                let now = Instant::now();
                report.first_output_wall_ms = Some(now.duration_since(started).as_secs_f64() * 1e3);
                if let Some((old_ns, old_at)) = last_old {
                    report.gap_sim_ms = Some(sent_ns.saturating_sub(old_ns) as f64 * 1e-6);
                    report.gap_wall_ms = Some(now.duration_since(old_at).as_secs_f64() * 1e3);
                }
            }
        }
        if new_pid.is_none() {
            let status = call(prefix.as_deref(), crate::control::request(command::STATUS, ""), answer_timeout)?;
            new_pid =
                status.processes.iter().find(|p| p.name == name && p.pid != old_pid && p.pid != 0 && p.state == "running").map(|p| p.pid);
        }
        if new_pid.is_some() && report.first_output_wall_ms.is_some() {
            report.completed = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "swap {name}: {} in {:.0} ms; epoch {epoch}; gap between outputs {} (wall {})",
            if report.completed { "done" } else { "NOT completed" },
            started.elapsed().as_secs_f64() * 1e3,
            report.gap_sim_ms.map_or("—".into(), |g| format!("{g:.1} ms")),
            report.gap_wall_ms.map_or("—".into(), |g| format!("{g:.1} ms")),
        );
    }
    if !report.completed {
        bail!("the replacement did not take over within {} s (see the supervisor's events)", args.timeout_s);
    }
    Ok(())
}
