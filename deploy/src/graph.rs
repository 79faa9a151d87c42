//! `demait graph`: the stage graph of a launch file, built from the stages' own port
//! declarations and checked before anything runs.
//!
//! Each process of the launch file is mapped to its stage by the file name of its binary
//! ([`StageBinary`]); its `--agent`, `--lockstep` and config (strict, as the stage reads it) give
//! the ports the stage declares. The ports come from each stage's `declare_ports`, the function
//! its constructor declares them with, so the graph is the one the stages build; nothing is
//! opened (no iceoryx2 service, socket or serial port) and no stage is built.
//!
//! Validation (as a dataflow descriptor is checked before it runs):
//! * an input that no process of the launch publishes is an error
//!   ([`ValidationError::Unpublished`], naming each such process, topic and robot);
//! * an output that no process of the launch reads is a warning ([`UnmatchedPort`]): it may be
//!   read outside the launch (the mission reads every `estimate` and `sim/ground_truth`).
//!
//! [`StageGraph::mermaid`] draws it as a Mermaid `flowchart LR`, one node per process or per
//! stage kind, one edge per service from its publisher to each reader, labelled by the topic:
//! solid when an arrival wakes the reader, dotted for a sampled input (read when the reader runs
//! for another reason), and thick two-way edges for the links outside iceoryx2 that the
//! simulator serves (MAVLink 2 to each controller, radio frames to each radio gateway, over UDP).

use crate::launch::{LaunchError, LaunchFile, ProcessSpec};
use ipc_types::StageKind;
use runtime::{ConfigError, PortDeclarations};
use serde::de::DeserializeOwned;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Arguments of `demait graph`.
#[derive(Debug, Clone, clap::Args)]
pub struct GraphArgs {
    /// The launch file (TOML) whose graph to build. Default: the launch file `demait mission`
    /// writes for its defaults (the paper's case (a), 5 robots, MI planner), built in memory.
    #[arg(long, value_name = "FILE")]
    pub launch: Option<PathBuf>,
    /// One node per stage kind (robots merged; the default, as in docs/ARCHITECTURE.md) or one
    /// node per process.
    #[arg(long, value_enum, default_value_t = Nodes::Kind)]
    pub nodes: Nodes,
}

/// What one node of the drawn graph stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Nodes {
    /// Every process of one stage kind (the robots' stages of that kind merged).
    Kind,
    /// One process.
    Process,
}

/// A stage binary the graph knows the ports of, by the file name of a process's `binary`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageBinary {
    /// `demait-sensor-ingest`.
    SensorIngest,
    /// `demait-estimator`.
    Estimator,
    /// `demait-waypoint-optimizer` (the MI planner).
    WaypointOptimizer,
    /// `demait-raster-planner`.
    RasterPlanner,
    /// `demait-clustering-planner`.
    ClusteringPlanner,
    /// `demait-trajectory-planner`.
    TrajectoryPlanner,
    /// `demait-controller`.
    Controller,
    /// `demait-radio-gateway`.
    RadioGateway,
    /// `demait-sim`, the simulator and lockstep master.
    Simulator,
}

impl StageBinary {
    /// Every stage binary with its file name.
    pub const ALL: [(&'static str, StageBinary); 9] = [
        ("demait-sensor-ingest", StageBinary::SensorIngest),
        ("demait-estimator", StageBinary::Estimator),
        ("demait-waypoint-optimizer", StageBinary::WaypointOptimizer),
        ("demait-raster-planner", StageBinary::RasterPlanner),
        ("demait-clustering-planner", StageBinary::ClusteringPlanner),
        ("demait-trajectory-planner", StageBinary::TrajectoryPlanner),
        ("demait-controller", StageBinary::Controller),
        ("demait-radio-gateway", StageBinary::RadioGateway),
        ("demait-sim", StageBinary::Simulator),
    ];

    /// The stage binary of a launch file's `binary` (a name or a path), by its file name.
    pub fn from_binary(binary: &str) -> Option<Self> {
        let name = Path::new(binary).file_name()?.to_str()?;
        Self::ALL.iter().find(|(n, _)| *n == name).map(|(_, b)| *b)
    }

    /// The binary's file name.
    pub fn file_name(self) -> &'static str {
        Self::ALL.iter().find(|(_, b)| *b == self).map_or("", |(n, _)| n)
    }

    /// The stage kind it runs (the baselines are waypoint planners).
    pub fn kind(self) -> StageKind {
        match self {
            Self::SensorIngest => StageKind::SensorIngest,
            Self::Estimator => StageKind::Estimator,
            Self::WaypointOptimizer | Self::RasterPlanner | Self::ClusteringPlanner => StageKind::WaypointOptimizer,
            Self::TrajectoryPlanner => StageKind::TrajectoryPlanner,
            Self::Controller => StageKind::Controller,
            Self::RadioGateway => StageKind::RadioGateway,
            Self::Simulator => StageKind::Simulator,
        }
    }

    /// The link outside iceoryx2 the stage owns, which the simulator serves in simulation.
    fn link(self) -> Option<&'static str> {
        match self {
            Self::Controller => Some("MAVLink 2 (UDP)"),
            Self::RadioGateway => Some("radio frames (UDP)"),
            _ => None,
        }
    }
}

/// One declared port of a process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Port {
    /// The full service name.
    pub service: String,
    /// The topic part of the service name.
    pub topic: &'static str,
    /// The robot of a per-robot topic; `None` for a team-wide one.
    pub agent: Option<u32>,
    /// Whether an arrival wakes the stage (false: a sampled input).
    pub wakes: bool,
}

/// One process of the launch file with the ports its stage declares.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ProcessNode {
    /// The process name in the launch file.
    pub name: String,
    /// Its stage binary.
    pub binary: StageBinary,
    /// Its robot (`--agent`; the stages' default 0), `None` for the simulator.
    pub agent: Option<u32>,
    /// Inputs in declaration order.
    pub inputs: Vec<Port>,
    /// Outputs in declaration order.
    pub outputs: Vec<Port>,
}

/// One service from a publishing process to a reading process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Edge {
    /// Index of the publisher in [`StageGraph::processes`].
    pub publisher: usize,
    /// Index of the reader.
    pub reader: usize,
    /// The service name.
    pub service: String,
    /// The topic.
    pub topic: &'static str,
    /// Whether an arrival wakes the reader (false: the reader samples it).
    pub wakes: bool,
}

/// The processes of a launch file and the services between them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StageGraph {
    /// In launch-file order.
    pub processes: Vec<ProcessNode>,
    /// Publisher-major: publishers in launch-file order, their outputs in declaration order,
    /// then readers in launch-file order.
    pub edges: Vec<Edge>,
}

/// Why the graph of a launch file cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// The launch file is inconsistent (names, primary, ranges).
    #[error(transparent)]
    Launch(#[from] LaunchError),
    /// A process runs a binary whose ports the graph does not know.
    #[error("process {process:?}: binary {binary:?} is not a stage binary (known: {known})", known = StageBinary::ALL.map(|(n, _)| n).join(", "))]
    UnknownBinary {
        /// The process.
        process: String,
        /// Its binary.
        binary: String,
    },
    /// A process's config cannot be read or is not valid for its stage.
    #[error("process {process:?}: {error}")]
    Config {
        /// The process.
        process: String,
        /// The cause (file, line, key).
        error: ConfigError,
    },
    /// The simulator's scenario cannot be read or is invalid.
    #[error("process {process:?}: scenario {path}: {reason}")]
    Scenario {
        /// The process.
        process: String,
        /// The scenario file.
        path: PathBuf,
        /// The cause.
        reason: String,
    },
    /// An argument the ports depend on is malformed.
    #[error("process {process:?}: {what}")]
    Argument {
        /// The process.
        process: String,
        /// What is wrong.
        what: String,
    },
}

/// Which end of a connection a port is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PortDirection {
    /// The process reads the service.
    Input,
    /// The process publishes the service.
    Output,
}

/// A port with nothing at the other end in the launch: an input no process publishes (an
/// error) or an output no process reads (a warning: a reader may be outside the launch).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnmatchedPort {
    /// Whether the process reads or publishes the service.
    pub direction: PortDirection,
    /// The process.
    pub process: String,
    /// The topic.
    pub topic: &'static str,
    /// The robot of a per-robot topic.
    pub agent: Option<u32>,
    /// The service name.
    pub service: String,
}

impl std::fmt::Display for UnmatchedPort {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let verb = match self.direction {
            PortDirection::Input => "reads",
            PortDirection::Output => "publishes",
        };
        write!(f, "process {:?} {verb} {:?}", self.process, self.topic)?;
        match (self.agent, self.direction) {
            (Some(agent), _) => write!(f, " of robot {agent}")?,
            (None, PortDirection::Input) => write!(f, " (team-wide)")?,
            (None, PortDirection::Output) => {}
        }
        write!(f, " ({})", self.service)?;
        if self.direction == PortDirection::Output {
            write!(f, ", which no process of the launch file reads")?;
        }
        Ok(())
    }
}

/// Why a stage graph is not valid.
#[derive(Debug, thiserror::Error)]
pub enum ValidationError {
    /// Inputs that no process publishes: their stages would wait for them forever.
    #[error("{} input(s) that no process of the launch file publishes:{}", .0.len(), .0.iter().map(|u| format!("\n  {u}")).collect::<String>())]
    Unpublished(Vec<UnmatchedPort>),
}

/// Reads a file the launch file names (from disk, or from a launch built in memory).
pub type ReadFile<'a> = &'a dyn Fn(&Path) -> std::io::Result<String>;

/// The value of `--flag V` or `--flag=V` in `args` (the last one given, as clap takes it).
fn flag_value<'a>(args: &'a [String], flag: &str) -> Option<&'a str> {
    let mut value = None;
    let mut it = args.iter();
    while let Some(arg) = it.next() {
        if arg == flag {
            value = it.next().map(String::as_str);
        } else if let Some(v) = arg.strip_prefix(flag).and_then(|rest| rest.strip_prefix('=')) {
            value = Some(v);
        }
    }
    value
}

fn parse_flag<T: std::str::FromStr>(spec: &ProcessSpec, flag: &str) -> Result<Option<T>, BuildError> {
    flag_value(&spec.args, flag)
        .map(|v| v.parse().map_err(|_| BuildError::Argument { process: spec.name.clone(), what: format!("{flag} {v:?} is not a number") }))
        .transpose()
}

/// The stage config of `spec` (its file, strictly parsed, else the stage's defaults).
fn load<C: DeserializeOwned + Default>(spec: &ProcessSpec, base_dir: &Path, read: ReadFile<'_>) -> Result<C, BuildError> {
    let Some(config) = &spec.config else {
        return Ok(C::default());
    };
    let path = base_dir.join(config);
    let config_error = |error| BuildError::Config { process: spec.name.clone(), error };
    let text = read(&path).map_err(|source| config_error(ConfigError::Read { path: path.clone(), source }))?;
    runtime::config::parse_config(&path, &text).map_err(config_error)
}

/// The ports the stage of `spec` declares.
fn declare(
    spec: &ProcessSpec,
    binary: StageBinary,
    base_dir: &Path,
    read: ReadFile<'_>,
) -> Result<(Option<u32>, PortDeclarations), BuildError> {
    let mut ports = PortDeclarations::new();
    let agent = parse_flag::<u32>(spec, "--agent")?.unwrap_or(0);
    let lockstep = spec.args.iter().any(|a| a == "--lockstep");
    match binary {
        StageBinary::SensorIngest => {
            let config: sensor_ingest::Config = load(spec, base_dir, read)?;
            sensor_ingest::stage::SensorIngestStage::declare_ports(&config, agent, lockstep, &mut ports);
        }
        StageBinary::Estimator => {
            load::<estimator::stage::StageConfig>(spec, base_dir, read)?;
            estimator::stage::EstimatorStage::declare_ports(agent, &mut ports);
        }
        StageBinary::WaypointOptimizer => {
            load::<waypoint_optimizer::stage::StageConfig>(spec, base_dir, read)?;
            waypoint_optimizer::stage::WaypointOptimizerStage::declare_ports(agent, &mut ports);
        }
        StageBinary::RasterPlanner => {
            load::<baseline_planners::raster::Config>(spec, base_dir, read)?;
            baseline_planners::stage::RasterStage::declare_ports(agent, &mut ports);
        }
        StageBinary::ClusteringPlanner => {
            load::<baseline_planners::clustering::Config>(spec, base_dir, read)?;
            baseline_planners::stage::ClusteringStage::declare_ports(agent, &mut ports);
        }
        StageBinary::TrajectoryPlanner => {
            load::<trajectory_planner::Config>(spec, base_dir, read)?;
            trajectory_planner::stage::TrajectoryPlannerStage::declare_ports(agent, &mut ports);
        }
        StageBinary::Controller => {
            load::<controller::stage::StageConfig>(spec, base_dir, read)?;
            controller::stage::ControllerStage::declare_ports(agent, &mut ports);
        }
        StageBinary::RadioGateway => {
            load::<radio_gateway::stage::StageConfig>(spec, base_dir, read)?;
            radio_gateway::stage::RadioGatewayStage::declare_ports(agent, &mut ports);
        }
        StageBinary::Simulator => {
            if spec.config.is_some() {
                return Err(BuildError::Argument {
                    process: spec.name.clone(),
                    what: "demait-sim takes no --config (its world is --scenario)".into(),
                });
            }
            let mut scenario = match flag_value(&spec.args, "--scenario") {
                // relative to the supervisor's working directory, as the simulator reads it
                Some(path) => {
                    let path = PathBuf::from(path);
                    let scenario_error = |reason: String| BuildError::Scenario { process: spec.name.clone(), path: path.clone(), reason };
                    let text = read(&path).map_err(|e| scenario_error(e.to_string()))?;
                    sim::Scenario::from_toml_str(&text).map_err(|e| scenario_error(e.to_string()))?
                }
                None => sim::Scenario::paper_case_a(),
            };
            if let Some(n) = parse_flag::<usize>(spec, "--agents")? {
                scenario = scenario.with_agent_count(n);
            }
            scenario.validate().map_err(|e| BuildError::Scenario {
                process: spec.name.clone(),
                path: flag_value(&spec.args, "--scenario").unwrap_or("(built-in case a)").into(),
                reason: e.to_string(),
            })?;
            sim::stage::SimStage::declare_ports(scenario.agents.len(), &mut ports);
            return Ok((None, ports));
        }
    }
    Ok((Some(agent), ports))
}

fn port(info: runtime::PortInfo<'_>) -> Port {
    Port { service: info.service_name.to_string(), topic: info.topic_name, agent: info.agent, wakes: info.wakes }
}

impl StageGraph {
    /// The graph of `launch`, whose config paths are relative to `base_dir`; `read` reads the
    /// configs and the simulator's scenario. Checks the launch file first.
    pub fn from_launch(launch: &LaunchFile, base_dir: &Path, read: ReadFile<'_>) -> Result<Self, BuildError> {
        launch.validate()?;
        let mut processes = Vec::with_capacity(launch.processes.len());
        for spec in &launch.processes {
            let binary = StageBinary::from_binary(&spec.binary)
                .ok_or_else(|| BuildError::UnknownBinary { process: spec.name.clone(), binary: spec.binary.clone() })?;
            let (agent, ports) = declare(spec, binary, base_dir, read)?;
            let inputs = ports.inputs().map(port).collect();
            let outputs = ports.outputs().map(port).collect();
            processes.push(ProcessNode { name: spec.name.clone(), binary, agent, inputs, outputs });
        }
        let mut edges = Vec::new();
        for (publisher, p) in processes.iter().enumerate() {
            for output in &p.outputs {
                for (reader, r) in processes.iter().enumerate() {
                    for input in r.inputs.iter().filter(|i| i.service == output.service) {
                        edges.push(Edge { publisher, reader, service: output.service.clone(), topic: output.topic, wakes: input.wakes });
                    }
                }
            }
        }
        Ok(Self { processes, edges })
    }

    /// The graph of a launch file on disk (configs relative to its folder, as the supervisor
    /// resolves them).
    pub fn from_launch_file(path: &Path) -> Result<Self, LoadError> {
        let launch = LaunchFile::load(path)?;
        let base = path.parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf);
        Ok(Self::from_launch(&launch, &base, &|p: &Path| std::fs::read_to_string(p))?)
    }

    /// Checks that every input has a publisher in the launch; returns the outputs no process
    /// reads (each also logged as a warning).
    pub fn validate(&self) -> Result<Vec<UnmatchedPort>, ValidationError> {
        let unpublished = self.unmatched(PortDirection::Input);
        if !unpublished.is_empty() {
            return Err(ValidationError::Unpublished(unpublished));
        }
        let unread = self.unmatched(PortDirection::Output);
        for u in &unread {
            tracing::warn!(process = %u.process, topic = u.topic, agent = ?u.agent, service = %u.service, "output no process of the launch file reads");
        }
        Ok(unread)
    }

    /// The ports of `direction` whose service no process of the launch has at the other end.
    fn unmatched(&self, direction: PortDirection) -> Vec<UnmatchedPort> {
        let (ends, others): (fn(&ProcessNode) -> &[Port], fn(&ProcessNode) -> &[Port]) = match direction {
            PortDirection::Input => (|p| &p.inputs, |p| &p.outputs),
            PortDirection::Output => (|p| &p.outputs, |p| &p.inputs),
        };
        let matched = |service: &str| self.processes.iter().any(|p| others(p).iter().any(|o| o.service == service));
        self.processes
            .iter()
            .flat_map(|p| {
                ends(p).iter().filter(|port| !matched(&port.service)).map(|port| UnmatchedPort {
                    direction,
                    process: p.name.clone(),
                    topic: port.topic,
                    agent: port.agent,
                    service: port.service.clone(),
                })
            })
            .collect()
    }

    /// The graph as a Mermaid `flowchart LR` (see the module docs), ending in a newline.
    pub fn mermaid(&self, nodes: Nodes) -> String {
        // node id and label of each process
        let node_of = |p: &ProcessNode| match nodes {
            Nodes::Kind => p.binary.kind().name().to_string(),
            Nodes::Process => mermaid_id(&p.name),
        };
        let mut out = String::from("flowchart LR\n");
        let mut declared: Vec<String> = Vec::new();
        for p in &self.processes {
            let id = node_of(p);
            if declared.contains(&id) {
                continue;
            }
            let label = match nodes {
                Nodes::Process => format!("{}<br/>{}", p.name, p.binary.file_name()),
                Nodes::Kind => {
                    let same: Vec<&ProcessNode> = self.processes.iter().filter(|q| node_of(q) == id).collect();
                    let mut binaries: Vec<&str> = same.iter().map(|q| q.binary.file_name()).collect();
                    binaries.dedup();
                    let count = if same.len() > 1 { format!(" × {}", same.len()) } else { String::new() };
                    format!("{id}<br/>{}{count}", binaries.join(", "))
                }
            };
            let _ = writeln!(out, "    {id}[\"{label}\"]");
            declared.push(id);
        }
        let mut lines: Vec<String> = Vec::new();
        let mut push = |line: String| {
            if !lines.contains(&line) {
                lines.push(line);
            }
        };
        for e in &self.edges {
            let arrow = if e.wakes { "-->" } else { "-.->" };
            push(format!("    {} {arrow}|\"{}\"| {}", node_of(&self.processes[e.publisher]), e.topic, node_of(&self.processes[e.reader])));
        }
        // the links outside iceoryx2 that the launch's simulator serves
        if let Some(sim) = self.processes.iter().find(|p| p.binary == StageBinary::Simulator) {
            for p in &self.processes {
                if let Some(link) = p.binary.link() {
                    push(format!("    {} <==>|\"{link}\"| {}", node_of(sim), node_of(p)));
                }
            }
        }
        for line in lines {
            out.push_str(&line);
            out.push('\n');
        }
        out
    }
}

/// A Mermaid node id for a process name (letters, digits and `_`).
fn mermaid_id(name: &str) -> String {
    name.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' { c } else { '_' }).collect()
}

/// Why the graph of a launch file on disk cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The launch file cannot be read or parsed.
    #[error(transparent)]
    Launch(#[from] ConfigError),
    /// Its processes' ports cannot be obtained.
    #[error(transparent)]
    Build(#[from] BuildError),
}

/// The graph of the launch file `demait mission` writes for its defaults (the README's mission:
/// case (a), 5 robots, MI planner, seed 1), built in memory: nothing is written.
pub fn default_mission_graph() -> anyhow::Result<StageGraph> {
    use clap::Parser as _;
    #[derive(clap::Parser)]
    struct Defaults {
        #[command(flatten)]
        mission: crate::mission::MissionArgs,
    }
    let args = Defaults::try_parse_from(["mission"])?.mission;
    let scenario = crate::mission::load_scenario(&args)?;
    let plan = crate::mission::plan_launch(&args.out, &scenario, &args, "demait_graph_", crate::mission::Ports::for_this_process())?;
    let read =
        |path: &Path| {
            plan.files.iter().find(|(p, _)| p == path).map(|(_, text)| text.clone()).ok_or_else(|| {
                std::io::Error::new(std::io::ErrorKind::NotFound, format!("{} is not a file of the mission", path.display()))
            })
        };
    Ok(StageGraph::from_launch(&plan.launch, &args.out, &read)?)
}

/// `demait graph`: builds and checks the graph, prints its warnings to stderr and the Mermaid
/// to stdout; an input without a publisher is an error (non-zero exit).
pub fn run(args: &GraphArgs) -> anyhow::Result<()> {
    let graph = match &args.launch {
        // a launch file that does not parse is a config error (exit code 2), as for `supervise`
        Some(path) => match StageGraph::from_launch_file(path) {
            Err(LoadError::Launch(e)) => return Err(e.into()),
            result => result?,
        },
        None => default_mission_graph()?,
    };
    let unread = graph.validate()?;
    print!("{}", graph.mermaid(args.nodes));
    eprintln!(
        "demait graph: {} processes, {} service connections, every input published; {} output(s) read by no process of the launch (each logged as a warning)",
        graph.processes.len(),
        graph.edges.len(),
        unread.len(),
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn graph_of(launch: &LaunchFile) -> StageGraph {
        StageGraph::from_launch(launch, Path::new("."), &|p: &Path| {
            Err(std::io::Error::new(std::io::ErrorKind::NotFound, p.display().to_string()))
        })
        .expect("graph builds")
    }

    fn process(name: &str, binary: &str, agent: u32) -> ProcessSpec {
        ProcessSpec { args: vec!["--agent".into(), agent.to_string(), "--lockstep".into()], ..ProcessSpec::new(name, binary) }
    }

    #[test]
    fn an_input_without_publisher_is_an_error_naming_process_topic_and_robot() {
        // a trajectory planner and a controller of robot 3: no waypoint planner publishes its
        // waypoints, and nothing publishes the controller's neighbour states
        let launch = LaunchFile {
            supervisor: Default::default(),
            processes: vec![
                process("a3_trajectory_planner", "demait-trajectory-planner", 3),
                process("a3_controller", "/opt/demait/bin/demait-controller", 3),
            ],
        };
        let err = graph_of(&launch).validate().expect_err("unpublished inputs");
        let ValidationError::Unpublished(missing) = &err;
        let names: Vec<(&str, &str, Option<u32>)> = missing.iter().map(|m| (m.process.as_str(), m.topic, m.agent)).collect();
        assert_eq!(names, vec![("a3_trajectory_planner", "waypoints", Some(3)), ("a3_controller", "neighbor_state", Some(3))]);
        let text = err.to_string();
        assert!(text.contains("\"a3_trajectory_planner\" reads \"waypoints\" of robot 3 (demait/3/waypoints)"), "{text}");
    }

    #[test]
    fn an_unknown_binary_is_an_error() {
        let launch = LaunchFile { processes: vec![process("x", "demait-test-stage", 0)], ..Default::default() };
        let err = StageGraph::from_launch(&launch, Path::new("."), &|_: &Path| Ok(String::new())).expect_err("unknown binary");
        assert!(matches!(err, BuildError::UnknownBinary { .. }), "{err}");
    }

    #[test]
    fn flag_values_take_both_forms() {
        let args: Vec<String> = ["--agent", "2", "--scenario=s.toml"].map(String::from).to_vec();
        assert_eq!(flag_value(&args, "--agent"), Some("2"));
        assert_eq!(flag_value(&args, "--scenario"), Some("s.toml"));
        assert_eq!(flag_value(&args, "--agents"), None);
    }

    #[test]
    fn the_readme_mission_validates_with_only_external_readers_unread() {
        let graph = default_mission_graph().expect("default graph");
        assert_eq!(graph.processes.len(), 31);
        let unread = graph.validate().expect("every input has a publisher");
        let mut topics: Vec<&str> = unread.iter().map(|u| u.topic).collect();
        topics.dedup();
        // read by the mission process, outside the launch
        assert_eq!(topics, vec!["estimate", "sim/ground_truth"], "{unread:?}");
        // the per-robot loop: each sensor ingest reads its own robot's raw samples from the simulator
        let sim = graph.processes.iter().position(|p| p.binary == StageBinary::Simulator).expect("sim");
        let ingest_readers = graph.edges.iter().filter(|e| e.publisher == sim && e.topic == "raw_sensor").count();
        assert_eq!(ingest_readers, 5);
    }

    #[test]
    fn the_drone_launch_file_validates() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("launch/drone.toml");
        let graph = StageGraph::from_launch_file(&path).expect("drone graph");
        // serial sensors: no raw_sensor input, so no simulator needed
        assert!(graph.processes.iter().all(|p| p.inputs.iter().all(|i| i.topic != "raw_sensor")));
        graph.validate().expect("every input has a publisher");
    }

    /// docs/ARCHITECTURE.md shows the graph `demait graph` prints: the figure cannot drift from
    /// the code.
    #[test]
    fn the_architecture_figure_is_what_demait_graph_prints() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/ARCHITECTURE.md");
        let doc = std::fs::read_to_string(&path).expect("docs/ARCHITECTURE.md");
        let start = doc.find("```mermaid\n").expect("a mermaid block") + "```mermaid\n".len();
        let end = start + doc[start..].find("```").expect("the end of the mermaid block");
        let expected = default_mission_graph().expect("default graph").mermaid(Nodes::Kind);
        assert!(doc[start..end] == expected, "docs/ARCHITECTURE.md's figure differs from `demait graph`; replace it by:\n{expected}");
    }
}
