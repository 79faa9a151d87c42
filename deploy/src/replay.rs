//! `demait replay FILE.mcap --agent N --stage estimator|waypoint_optimizer`: runs one stage of
//! one robot again, offline, against a recording of `demait mission --in-process --record`.
//!
//! The stage's inputs are the services its port declarations read (`declare_ports`), less
//! those it publishes itself (the estimator's own `belief`, its restart snapshot, comes back from
//! the fresh instance as in the mission). Their recorded messages, decoded from the JSON
//! bodies, are published on an in-process host ([`runtime::memory::InProcess::inject`]) with
//! their recorded headers (send time, robot, sequence, epoch) in recorded order, each before the
//! first tick after its send time. The host ticks at the recording's ticks
//! ([`crate::recording::TICKS_ATTACHMENT`]) and at the stage's own timers, so the stage runs
//! at the instants it ran in the mission and sees what it saw then. The stage starts fresh at the
//! recording's start (the estimator's restart path finds no belief to resume from, as in the
//! mission); a stage whose output had no reader in the mission has none here (the recording's
//! `read_services`), so a stage that skips unread outputs skips the same ones.
//!
//! Its config is the one the mission ran it with (an attachment of the recording) unless
//! `--config` names another; the estimator's seed is the recorded one unless `--seed` gives
//! another. Its outputs are written to a new MCAP file with the recording's conventions
//! (deploy/src/recording.rs: the same channels, schemas, JSON forms and belief interval) and then
//! compared with the recorded outputs, message by message (send time and JSON body: JSON holds
//! every finite f64 exactly). For the estimator the report also gives when its estimate first
//! met the success criterion (eq 34-35 on this robot's own estimate, the recording's bounds and
//! confirmation window, the recorded ground truth), replayed and recorded.
//!
//! A replay is open loop: the recorded inputs do not react to the replayed outputs. Arrays the
//! recorder cut to their valid count (a clustered belief's centroids) are zero beyond it here;
//! the stages read only the valid part. The belief's opaque filter state is not recorded, and
//! needs not be: the estimator's belief is its own output, not an input fed from the recording.
//!
//! Limits: only the estimator and the MI waypoint optimizer; only recordings of in-process
//! missions (no multi-process recorder yet); the stage code is this binary's (another binary,
//! `--bin`, is not supported yet); an input with a non-finite number (written as JSON `null`)
//! is refused; a sampled input's buffer overflows (the oldest dropped) as in the mission except
//! in one case: a message published in the mission before the stage ran in the same tick was
//! already in the stage's hands, here it waits in the buffer (only a buffer overflowing within
//! one tick could tell them apart).

use crate::recording::{self, FlightRecorder};
use crate::report::{EstimatePoint, Recorder, SuccessCriterion};
use anyhow::Context as _;
use ipc_types::{ClusteredBelief, GroundTruthTopic, Measurement, MleShare, NeighborState, StageKind, VehicleState};
use runtime::stage::AnyMessage;
use runtime::{PortDeclarations, StageError};
use serde::{Deserialize, Serialize};
use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::Instant;

/// A stage `demait replay` can run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ReplayStage {
    /// The particle filter (`demait-estimator`).
    Estimator,
    /// The MI waypoint optimizer (`demait-waypoint-optimizer`).
    #[value(name = "waypoint_optimizer", alias = "waypoint-optimizer")]
    WaypointOptimizer,
}

impl ReplayStage {
    /// The stage's kind.
    pub fn kind(self) -> StageKind {
        match self {
            Self::Estimator => StageKind::Estimator,
            Self::WaypointOptimizer => StageKind::WaypointOptimizer,
        }
    }

    fn declare_ports(self, agent: u32, ports: &mut PortDeclarations) {
        match self {
            Self::Estimator => estimator::stage::EstimatorStage::declare_ports(agent, ports),
            Self::WaypointOptimizer => waypoint_optimizer::stage::WaypointOptimizerStage::declare_ports(agent, ports),
        }
    }
}

/// Arguments of `demait replay`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// The recording (`demait mission --in-process --record FILE.mcap`).
    pub file: PathBuf,
    /// The robot whose stage is replayed.
    #[arg(long)]
    pub agent: u32,
    /// The stage to replay.
    #[arg(long, value_enum)]
    pub stage: ReplayStage,
    /// The stage's config (strict TOML, as `--config` of its binary) instead of the one the
    /// mission ran it with.
    #[arg(long, value_name = "C")]
    pub config: Option<PathBuf>,
    /// The estimator's seed instead of the recorded one (its config's `filter.seed` is not used:
    /// a mission gives each estimator its own seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// The replayed stage's outputs (default: beside FILE, `<FILE>-a<N>-<stage>-replay.mcap`).
    #[arg(long, value_name = "OUT.mcap")]
    pub out: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Print the config the mission ran the stage with (TOML, a starting point for --config)
    /// and replay nothing.
    #[arg(long)]
    pub print_config: bool,
}

/// Why a replay could not run.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is no readable MCAP file (cut short, corrupt, not MCAP).
    #[error("{path} is not a readable MCAP file: {source}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: mcap::McapError,
    },
    /// The file has no mission description (not written by `demait mission --record`, or by a
    /// version that did not write one).
    #[error(
        "{path} has no `{}` metadata: not a recording `demait replay` can read (record it with `demait mission --in-process --record`)",
        recording::MISSION_METADATA
    )]
    NotReplayable {
        /// The file.
        path: PathBuf,
    },
    /// The recording's replay format is not the one this binary reads.
    #[error("the recording's replay format is {found:?}; this demait reads {}", recording::REPLAY_FORMAT_VERSION)]
    Format {
        /// The format found.
        found: String,
    },
    /// A metadata entry is missing or malformed.
    #[error("the recording's metadata `{key}` is missing or malformed")]
    Metadata {
        /// The entry.
        key: String,
    },
    /// The recording holds no config for this stage.
    #[error("the recording has no config of robot {agent}'s {stage} (team of {agents}, planner {planner}): nothing to replay")]
    NoStage {
        /// The robot.
        agent: u32,
        /// The stage.
        stage: &'static str,
        /// The team size recorded.
        agents: String,
        /// The planner recorded.
        planner: String,
    },
    /// The tick list is missing or corrupt.
    #[error("the recording's tick list (`{}`) is missing or corrupt", recording::TICKS_ATTACHMENT)]
    Ticks,
    /// A recorded message refers to a channel the file does not define.
    #[error("a message refers to channel {0}, which the file does not define")]
    UnknownChannel(u16),
    /// A recorded input message could not be decoded.
    #[error("message {index} on {topic} cannot be replayed: {source} (a non-finite number is recorded as null)")]
    Decode {
        /// The channel topic.
        topic: String,
        /// The message's index on its channel.
        index: usize,
        /// The cause.
        source: serde_json::Error,
    },
    /// The stage reads a topic this replay has no decoder for.
    #[error("the stage reads {0}, which a replay cannot feed")]
    UnsupportedInput(String),
    /// The config is invalid.
    #[error(transparent)]
    Config(#[from] runtime::ConfigError),
    /// The stage could not be built with that config.
    #[error("cannot build the {stage}: {reason}")]
    Build {
        /// The stage.
        stage: &'static str,
        /// The cause.
        reason: String,
    },
    /// The stage failed during the replay.
    #[error("the stage failed at {t_ns} ns: {source}")]
    Stage {
        /// The simulated time.
        t_ns: u64,
        /// The cause.
        source: StageError,
    },
    /// The output file is the recording itself.
    #[error("--out {0} is the recording itself: choose another file")]
    OutputIsInput(PathBuf),
    /// The output file could not be written.
    #[error("cannot write {path}: {source:#}")]
    Output {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: anyhow::Error,
    },
}

/// One recorded message: its channel's topic (an index into [`Recording::topics`]), log time
/// (its send time) and body.
#[derive(Debug, Clone)]
pub struct RecordedMessage {
    /// Index into [`Recording::topics`].
    pub topic: usize,
    /// Log time (ns on the simulated clock: the send time).
    pub log_time_ns: u64,
    /// The message body (JSON).
    pub data: Vec<u8>,
}

/// What a replay reads from an MCAP file.
#[derive(Debug, Default)]
pub struct Recording {
    /// The `demait.mission` metadata (empty when absent).
    pub mission: BTreeMap<String, String>,
    /// Every attachment by name.
    pub attachments: BTreeMap<String, Vec<u8>>,
    /// The topics of the messages kept.
    pub topics: Vec<String>,
    /// The messages of the topics asked for, in file order (the recording's publish order).
    pub messages: Vec<RecordedMessage>,
}

impl Recording {
    /// Reads `path`, keeping the messages of the topics for which `wanted` is true.
    pub fn read(path: &Path, wanted: &dyn Fn(&str) -> bool) -> Result<Self, ReplayError> {
        let bytes = std::fs::read(path).map_err(|source| ReplayError::Read { path: path.to_path_buf(), source })?;
        let mcap_error = |source| ReplayError::Mcap { path: path.to_path_buf(), source };
        let mut recording = Recording::default();
        // channel id → index into topics, or None for a channel not wanted
        let mut channels: BTreeMap<u16, Option<usize>> = BTreeMap::new();
        for record in mcap::read::ChunkFlattener::new(&bytes).map_err(mcap_error)? {
            match record.map_err(mcap_error)? {
                mcap::records::Record::Channel(channel) => {
                    let index = wanted(&channel.topic).then(|| match recording.topics.iter().position(|t| *t == channel.topic) {
                        Some(i) => i,
                        None => {
                            recording.topics.push(channel.topic.clone());
                            recording.topics.len() - 1
                        }
                    });
                    channels.insert(channel.id, index);
                }
                mcap::records::Record::Message { header, data } => match channels.get(&header.channel_id) {
                    Some(Some(topic)) => {
                        recording.messages.push(RecordedMessage { topic: *topic, log_time_ns: header.log_time, data: data.into_owned() })
                    }
                    Some(None) => {}
                    None => return Err(ReplayError::UnknownChannel(header.channel_id)),
                },
                mcap::records::Record::Attachment { header, data, .. } => {
                    recording.attachments.insert(header.name, data.into_owned());
                }
                mcap::records::Record::Metadata(metadata) if metadata.name == recording::MISSION_METADATA => {
                    recording.mission = metadata.metadata;
                }
                _ => {}
            }
        }
        Ok(recording)
    }

    /// The messages of `topic`, in file order.
    pub fn of_topic<'a>(&'a self, topic: &str) -> impl Iterator<Item = &'a RecordedMessage> + 'a {
        let index = self.topics.iter().position(|t| t == topic);
        self.messages.iter().filter(move |m| Some(m.topic) == index)
    }

    fn entry(&self, key: &str) -> Result<&str, ReplayError> {
        self.mission.get(key).map(String::as_str).ok_or_else(|| ReplayError::Metadata { key: key.to_string() })
    }

    fn parsed<T: std::str::FromStr>(&self, key: &str) -> Result<T, ReplayError> {
        self.entry(key)?.parse().map_err(|_| ReplayError::Metadata { key: key.to_string() })
    }
}

/// The owned JSON form of a clustered belief (the recorder writes a borrowed one).
#[derive(Deserialize)]
struct ClusteredBeliefIn {
    header: recording::HeaderJson,
    cluster_count: u32,
    centroids: Vec<[f64; ipc_types::SOURCE_TERMS]>,
    weights: Vec<f64>,
}

/// The part of the ground truth a replay reads.
#[derive(Deserialize)]
struct GroundTruthIn {
    source: [f64; ipc_types::SOURCE_TERMS],
}

/// The topics [`decode_input`] decodes: every input of the replayable stages.
const DECODED_TOPICS: &[&str] = &["measurement", "team_measurement", "mle_in", "vehicle_state", "neighbor_state", "clustered_belief"];

/// Decodes a recorded message of topic `topic_name` (a [`ipc_types::Topic::NAME`]) into the
/// message the stage read. `Ok(None)`: no decoder for that topic.
fn decode_input(topic_name: &str, data: &[u8]) -> Result<Option<Box<dyn AnyMessage>>, serde_json::Error> {
    Ok(Some(match topic_name {
        "measurement" | "team_measurement" => {
            let j: recording::MeasurementJson = serde_json::from_slice(data)?;
            let mut m = ipc_types::boxed_zeroed::<Measurement>();
            *m = Measurement {
                header: ipc_types::Header::from(&j.header),
                sensor_kind: j.sensor_kind,
                flags: j.flags,
                position_m: j.position_m,
                value: j.value,
                raw_value: j.raw_value,
                sample_rate_hz: j.sample_rate_hz,
            };
            m
        }
        "mle_in" => {
            let j: recording::MleShareJson = serde_json::from_slice(data)?;
            let mut m = ipc_types::boxed_zeroed::<MleShare>();
            *m = MleShare { header: ipc_types::Header::from(&j.header), particle: j.particle };
            m
        }
        "vehicle_state" => {
            let j: recording::VehicleStateJson = serde_json::from_slice(data)?;
            let mut m = ipc_types::boxed_zeroed::<VehicleState>();
            *m = VehicleState {
                header: ipc_types::Header::from(&j.header),
                position_m: j.position_m,
                velocity_m_s: j.velocity_m_s,
                attitude_wxyz: j.attitude_wxyz,
                body_rates_rad_s: j.body_rates_rad_s,
                armed: j.armed,
                offboard: j.offboard,
            };
            m
        }
        "neighbor_state" => {
            let j: recording::NeighborStateJson = serde_json::from_slice(data)?;
            let mut m = ipc_types::boxed_zeroed::<NeighborState>();
            *m = NeighborState { header: ipc_types::Header::from(&j.header), position_m: j.position_m, velocity_m_s: j.velocity_m_s };
            m
        }
        "clustered_belief" => {
            let j: ClusteredBeliefIn = serde_json::from_slice(data)?;
            let mut m = ipc_types::boxed_zeroed::<ClusteredBelief>();
            m.header = ipc_types::Header::from(&j.header);
            // the recorder cut the arrays to the count; a longer count than the arrays (or the
            // message) can hold keeps what fits, as the stage would see it
            m.cluster_count = j.cluster_count;
            for (slot, c) in m.centroids.iter_mut().zip(&j.centroids) {
                *slot = *c;
            }
            for (slot, w) in m.weights.iter_mut().zip(&j.weights) {
                *slot = *w;
            }
            m
        }
        _ => return Ok(None),
    }))
}

/// Per output service: the recorded messages against the replayed ones.
#[derive(Debug, Clone, Serialize)]
pub struct OutputComparison {
    /// The channel topic.
    pub topic: String,
    /// Messages recorded on it.
    pub recorded: usize,
    /// Messages the replay published on it (beliefs: kept at the recording's belief interval).
    pub replayed: usize,
    /// Every message equal (send time and body) and as many.
    pub identical: bool,
    /// The first message that differs (or exists on one side only).
    pub first_difference: Option<Difference>,
}

/// Where two message sequences first differ.
#[derive(Debug, Clone, Serialize)]
pub struct Difference {
    /// The message's index on its channel (from 0).
    pub index: usize,
    /// The recorded message's send time (s); `None` when the recording has fewer.
    pub recorded_time_s: Option<f64>,
    /// The replayed message's send time (s); `None` when the replay has fewer.
    pub replayed_time_s: Option<f64>,
}

/// When the estimator's own estimate first met the success criterion, replayed and recorded.
#[derive(Debug, Clone, Serialize)]
pub struct FoundComparison {
    /// The true source position (m), from the recorded ground truth.
    pub truth_m: [f64; 3],
    /// The recording's success criterion.
    pub criterion: SuccessCriterion,
    /// Start of the first confirmed window of the recorded estimates (s); `None`: never.
    pub recorded_found_s: Option<f64>,
    /// The same for the replayed estimates.
    pub replayed_found_s: Option<f64>,
}

/// What `demait replay` reports.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    /// The recording.
    pub recording: PathBuf,
    /// The replayed stage's outputs.
    pub output: PathBuf,
    /// The robot.
    pub agent: u32,
    /// The stage.
    pub stage: &'static str,
    /// `recorded`, or the `--config` file.
    pub config: String,
    /// The estimator's seed used (`None` for a stage without one).
    pub seed: Option<u64>,
    /// Recorded messages fed to the stage.
    pub inputs_fed: usize,
    /// Ticks run (the recording's, plus the stage's own timers between them).
    pub ticks: usize,
    /// The recording's last tick (s).
    pub simulated_s: f64,
    /// Wall time of the replay: reading, running, writing, comparing (s).
    pub wall_s: f64,
    /// Per output service, the comparison.
    pub outputs: Vec<OutputComparison>,
    /// Every output identical.
    pub identical: bool,
    /// The estimator's time to found, replayed and recorded; `None` for another stage or a
    /// recording without ground truth.
    pub found: Option<FoundComparison>,
}

/// The default output file of a replay of `stage` of robot `agent` from `file`.
pub fn default_output(file: &Path, agent: u32, stage: ReplayStage) -> PathBuf {
    let stem = file.file_stem().map_or_else(|| "recording".into(), |s| s.to_string_lossy().into_owned());
    file.with_file_name(format!("{stem}-a{agent}-{}-replay.mcap", stage.kind().name()))
}

/// The stage built from its config and the recorded (or given) seed.
fn build_stage(
    args: &ReplayArgs,
    recording: &Recording,
    ports: &mut PortDeclarations,
) -> Result<(Box<dyn runtime::Stage>, Option<u64>), ReplayError> {
    let stage_name = args.stage.kind().name();
    let attachment = recording::config_attachment(args.agent, stage_name);
    let text = match &args.config {
        Some(_) => None,
        None => {
            let bytes = recording.attachments.get(&attachment).ok_or_else(|| ReplayError::NoStage {
                agent: args.agent,
                stage: stage_name,
                agents: recording.mission.get("agents").cloned().unwrap_or_default(),
                planner: recording.mission.get("planner").cloned().unwrap_or_default(),
            })?;
            Some(String::from_utf8_lossy(bytes).into_owned())
        }
    };
    fn config<T: serde::de::DeserializeOwned>(args: &ReplayArgs, text: Option<&str>, attachment: &str) -> Result<T, runtime::ConfigError> {
        match (&args.config, text) {
            (Some(path), _) => runtime::load_config(path),
            (None, text) => runtime::config::parse_config(Path::new(attachment), text.unwrap_or_default()),
        }
    }
    let build = |reason: String| ReplayError::Build { stage: stage_name, reason };
    Ok(match args.stage {
        ReplayStage::Estimator => {
            let config: estimator::stage::StageConfig = config(args, text.as_deref(), &attachment)?;
            let key = format!("a{}.{stage_name}.seed", args.agent);
            let seed = match args.seed {
                Some(s) => s,
                None => recording.parsed(&key)?,
            };
            let stage = estimator::stage::EstimatorStage::new(config, args.agent, Some(seed), ports).map_err(|e| build(e.to_string()))?;
            (Box::new(stage), Some(seed))
        }
        ReplayStage::WaypointOptimizer => {
            if args.seed.is_some() {
                return Err(build("--seed: the waypoint optimizer draws no random numbers".to_string()));
            }
            let config: waypoint_optimizer::stage::StageConfig = config(args, text.as_deref(), &attachment)?;
            let stage =
                waypoint_optimizer::stage::WaypointOptimizerStage::new(config, args.agent, ports).map_err(|e| build(e.to_string()))?;
            (Box::new(stage), None)
        }
    })
}

/// A recorded input, decoded, waiting to be fed.
struct Fed {
    /// Its send time (ns).
    sent_ns: u64,
    /// Its input (an index into the replay's inputs).
    input: usize,
    /// The message; taken when it is fed.
    message: Option<Box<dyn AnyMessage>>,
}

/// Replays the stage `args` names and compares its outputs with the recorded ones.
pub fn replay(args: &ReplayArgs) -> Result<ReplayReport, ReplayError> {
    let started = Instant::now();
    let mut declared = PortDeclarations::new();
    args.stage.declare_ports(args.agent, &mut declared);
    let outputs: Vec<String> = declared.output_names();
    // (service, topic name) of every input the recording feeds: not the stage's own outputs
    let inputs: Vec<(String, &'static str)> = declared
        .inputs()
        .filter(|p| !outputs.iter().any(|o| o == p.service_name))
        .map(|p| (p.service_name.to_string(), p.topic_name))
        .collect();
    let truth_topic = recording::topic_of(&ipc_types::service_name::<GroundTruthTopic>(0));
    if let Some((service, _)) = inputs.iter().find(|(_, name)| !DECODED_TOPICS.contains(name)) {
        return Err(ReplayError::UnsupportedInput(recording::topic_of(service)));
    }
    let mut wanted: BTreeSet<String> = inputs.iter().map(|(s, _)| s).chain(&outputs).map(|s| recording::topic_of(s)).collect();
    wanted.insert(truth_topic.clone());
    let recording = Recording::read(&args.file, &|topic| wanted.contains(topic))?;
    if recording.mission.is_empty() {
        return Err(ReplayError::NotReplayable { path: args.file.clone() });
    }
    let format = recording.entry("format")?;
    if format != recording::REPLAY_FORMAT_VERSION {
        return Err(ReplayError::Format { found: format.to_string() });
    }
    let ticks = recording
        .attachments
        .get(recording::TICKS_ATTACHMENT)
        .and_then(|b| recording::decode_ticks(b))
        .filter(|t| !t.is_empty())
        .ok_or(ReplayError::Ticks)?;
    let belief_interval_s: f64 = recording.parsed("record_belief_interval_s")?;
    let read_services: BTreeSet<&str> = recording.entry("read_services")?.lines().collect();

    // the recorded inputs, decoded, in recorded order
    let mut fed: Vec<Fed> = Vec::new();
    let mut index_on_topic: BTreeMap<usize, usize> = BTreeMap::new();
    for message in &recording.messages {
        let topic = &recording.topics[message.topic];
        let Some(input) = inputs.iter().position(|(s, _)| recording::topic_of(s) == *topic) else { continue };
        let index = index_on_topic.entry(message.topic).or_default();
        let decoded = decode_input(inputs[input].1, &message.data).map_err(|source| ReplayError::Decode {
            topic: topic.clone(),
            index: *index,
            source,
        })?;
        *index += 1;
        let decoded = decoded.ok_or_else(|| ReplayError::UnsupportedInput(topic.clone()))?;
        fed.push(Fed { sent_ns: decoded.header().sent_ns, input, message: Some(decoded) });
    }

    // the host: the fresh stage, the readers its outputs had, a tap writing its outputs
    let out_path = args.out.clone().unwrap_or_else(|| default_output(&args.file, args.agent, args.stage));
    let same_file = |a: &Path, b: &Path| a.canonicalize().ok().zip(b.canonicalize().ok()).is_some_and(|(a, b)| a == b);
    if same_file(&out_path, &args.file) {
        return Err(ReplayError::OutputIsInput(out_path));
    }
    let output_error = |source: anyhow::Error| ReplayError::Output { path: out_path.clone(), source };
    let writer = Rc::new(RefCell::new(FlightRecorder::create(&out_path, belief_interval_s).map_err(output_error)?));
    let mut host = runtime::memory::InProcess::new();
    let tap = writer.clone();
    let output_set: BTreeSet<String> = outputs.iter().cloned().collect();
    host.set_tap(Box::new(move |service, message| {
        if output_set.contains(service) {
            tap.borrow_mut().record(service, message);
        }
    }));
    let mut ports = PortDeclarations::new();
    let (stage, seed) = build_stage(args, &recording, &mut ports)?;
    host.add(stage, ports, 0);
    for output in outputs.iter().filter(|o| read_services.contains(o.as_str())) {
        host.add_reader(output);
    }

    // the recorded clock: every recorded tick, and the stage's own timers between them
    let last_tick = ticks[ticks.len() - 1];
    let (mut next_fed, mut next_tick, mut ticks_run) = (0, 0, 0);
    let mut now = ticks[0];
    loop {
        while let Some(next) = fed.get_mut(next_fed) {
            if next.sent_ns >= now {
                break;
            }
            if let Some(message) = next.message.take() {
                host.inject(&inputs[next.input].0, message);
            }
            next_fed += 1;
        }
        let outcome = host.tick(now).map_err(|source| ReplayError::Stage { t_ns: now, source })?;
        ticks_run += 1;
        writer.borrow_mut().record_tick(now);
        while ticks.get(next_tick).is_some_and(|&t| t <= now) {
            next_tick += 1;
        }
        let Some(&recorded) = ticks.get(next_tick) else { break };
        now = outcome.next_wakeup_ns.filter(|&w| w > now).map_or(recorded, |w| w.min(recorded));
        debug_assert!(now <= last_tick);
    }
    tracing::debug!(ticks = ticks_run, fed = next_fed, "replay ran");

    let mut metadata = BTreeMap::from([
        ("source".to_string(), args.file.display().to_string()),
        ("agent".to_string(), args.agent.to_string()),
        ("stage".to_string(), args.stage.kind().name().to_string()),
        ("config".to_string(), args.config.as_ref().map_or_else(|| "recorded".to_string(), |p| p.display().to_string())),
    ]);
    if let Some(seed) = seed {
        metadata.insert("seed".to_string(), seed.to_string());
    }
    writer.borrow_mut().add_metadata("demait.replay", metadata);
    let written = writer.borrow_mut().finish().map_err(output_error)?;
    tracing::debug!(messages = written.messages, file = %out_path.display(), "replay written");

    // compare with the recording, read back from the file just written
    let output_topics: BTreeSet<String> = outputs.iter().map(|o| recording::topic_of(o)).collect();
    let replayed = Recording::read(&out_path, &|topic| output_topics.contains(topic))?;
    let mut comparisons = Vec::new();
    for topic in outputs.iter().map(|o| recording::topic_of(o)) {
        comparisons.push(compare(&topic, &recording, &replayed));
    }
    let found = match args.stage {
        ReplayStage::Estimator => found_times(&recording, &replayed, args.agent, &truth_topic, last_tick)?,
        ReplayStage::WaypointOptimizer => None,
    };
    Ok(ReplayReport {
        recording: args.file.clone(),
        output: out_path,
        agent: args.agent,
        stage: args.stage.kind().name(),
        config: args.config.as_ref().map_or_else(|| "recorded".to_string(), |p| p.display().to_string()),
        seed,
        inputs_fed: next_fed,
        ticks: ticks_run,
        simulated_s: last_tick as f64 / 1e9,
        wall_s: started.elapsed().as_secs_f64(),
        identical: comparisons.iter().all(|c| c.identical),
        outputs: comparisons,
        found,
    })
}

/// The recorded messages of `topic` against the replayed ones.
fn compare(topic: &str, recorded: &Recording, replayed: &Recording) -> OutputComparison {
    let a: Vec<&RecordedMessage> = recorded.of_topic(topic).collect();
    let b: Vec<&RecordedMessage> = replayed.of_topic(topic).collect();
    let same = |x: &RecordedMessage, y: &RecordedMessage| x.log_time_ns == y.log_time_ns && x.data == y.data;
    let first = (0..a.len().max(b.len())).find(|&i| !matches!((a.get(i), b.get(i)), (Some(x), Some(y)) if same(x, y)));
    OutputComparison {
        topic: topic.to_string(),
        recorded: a.len(),
        replayed: b.len(),
        identical: first.is_none(),
        first_difference: first.map(|index| Difference {
            index,
            recorded_time_s: a.get(index).map(|m| m.log_time_ns as f64 / 1e9),
            replayed_time_s: b.get(index).map(|m| m.log_time_ns as f64 / 1e9),
        }),
    }
}

/// The robot's estimates on `topic` as the success judge reads them.
fn estimates(recording: &Recording, topic: &str) -> Result<Recorder, ReplayError> {
    let mut r = Recorder::default();
    for (index, m) in recording.of_topic(topic).enumerate() {
        let e: recording::EstimateJson =
            serde_json::from_slice(&m.data).map_err(|source| ReplayError::Decode { topic: topic.to_string(), index, source })?;
        r.push(EstimatePoint {
            agent: e.header.agent,
            stamp_ns: e.header.stamp_ns,
            mean_m: [e.mean[0], e.mean[1], e.mean[2]],
            std_m: [e.std[0], e.std[1], e.std[2]],
        });
    }
    Ok(r)
}

fn found_times(
    recorded: &Recording,
    replayed: &Recording,
    agent: u32,
    truth_topic: &str,
    end_ns: u64,
) -> Result<Option<FoundComparison>, ReplayError> {
    let Some(truth) = recorded.of_topic(truth_topic).last() else {
        tracing::warn!("the recording has no ground truth: no time to found");
        return Ok(None);
    };
    let truth: GroundTruthIn =
        serde_json::from_slice(&truth.data).map_err(|source| ReplayError::Decode { topic: truth_topic.to_string(), index: 0, source })?;
    let criterion = SuccessCriterion {
        error_bound_m: recorded.parsed("error_bound_m")?,
        std_bound_m: recorded.parsed("std_bound_m")?,
        confirmation_s: recorded.parsed("confirm_s")?,
    };
    let topic = recording::topic_of(&ipc_types::service_name::<ipc_types::EstimateTopic>(agent));
    let truth_m = [truth.source[0], truth.source[1], truth.source[2]];
    Ok(Some(FoundComparison {
        truth_m,
        criterion,
        recorded_found_s: estimates(recorded, &topic)?.time_to_success_s(truth_m, criterion, end_ns),
        replayed_found_s: estimates(replayed, &topic)?.time_to_success_s(truth_m, criterion, end_ns),
    }))
}

fn seconds(t: Option<f64>) -> String {
    t.map_or_else(|| "never".to_string(), |t| format!("{t:.1} s"))
}

/// `demait replay`: runs the replay and prints its report (text, or JSON with `--json`). Fails
/// (non-zero exit) only when the replay cannot run; differing outputs are a report, not an error.
pub fn run(args: &ReplayArgs) -> anyhow::Result<()> {
    if args.print_config {
        let name = recording::config_attachment(args.agent, args.stage.kind().name());
        let recording = Recording::read(&args.file, &|_| false)?;
        let text = recording.attachments.get(&name).with_context(|| format!("{} holds no {name}", args.file.display()))?;
        print!("{}", String::from_utf8_lossy(text));
        return Ok(());
    }
    let report = match replay(args) {
        Ok(report) => report,
        // a bad --config exits with the config code (2), as a stage binary's does
        Err(ReplayError::Config(e)) => return Err(e.into()),
        Err(e) => {
            return Err(anyhow::Error::new(e).context(format!(
                "replaying robot {}'s {} from {}",
                args.agent,
                args.stage.kind().name(),
                args.file.display()
            )))
        }
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "replay of robot {}'s {} (config {}{}) over {:.1} s of {}: {} inputs, {} ticks, {:.2} s wall",
        report.agent,
        report.stage,
        report.config,
        report.seed.map_or_else(String::new, |s| format!(", seed {s}")),
        report.simulated_s,
        report.recording.display(),
        report.inputs_fed,
        report.ticks,
        report.wall_s
    );
    println!("outputs written to {}", report.output.display());
    for c in &report.outputs {
        let verdict = match &c.first_difference {
            None => "identical".to_string(),
            Some(d) => format!(
                "differ from message {} (recorded at {}, replayed at {})",
                d.index,
                d.recorded_time_s.map_or_else(|| "none".into(), |t| format!("{t:.3} s")),
                d.replayed_time_s.map_or_else(|| "none".into(), |t| format!("{t:.3} s"))
            ),
        };
        println!("  {:32} recorded {:6}  replayed {:6}  {verdict}", c.topic, c.recorded, c.replayed);
    }
    println!("identical: {}", if report.identical { "yes" } else { "no" });
    if let Some(f) = &report.found {
        println!(
            "found (this robot's estimate: error < {} m and σ < {} m for {} s): recorded {}, replayed {}",
            f.criterion.error_bound_m,
            f.criterion.std_bound_m,
            f.criterion.confirmation_s,
            seconds(f.recorded_found_s),
            seconds(f.replayed_found_s)
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_round_trips_every_finite_f64_exactly() {
        // a spread of bit patterns (every exponent, random mantissas) plus the awkward ones
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut values = vec![0.0, -0.0, f64::MIN_POSITIVE, f64::MAX, f64::MIN, f64::EPSILON, 5e-324, 0.1, 1.0 / 3.0];
        for _ in 0..200_000 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let v = f64::from_bits(state);
            if v.is_finite() {
                values.push(v);
            }
        }
        for v in values {
            let text = serde_json::to_string(&v).expect("finite");
            let back: f64 = serde_json::from_str(&text).expect("reads back");
            assert_eq!(back.to_bits(), v.to_bits(), "{v:e} → {text}");
        }
        // a non-finite one becomes null, which the replay's decoders refuse
        assert_eq!(serde_json::to_string(&f64::NAN).expect("nan"), "null");
        assert!(serde_json::from_str::<f64>("null").is_err());
    }

    #[test]
    fn ticks_round_trip_and_corrupt_ones_are_refused() {
        let ticks = vec![0, 4_000_000, 8_000_000, 20_000_000, 100_000_000_000, 900_000_000_000];
        let bytes = recording::encode_ticks(&ticks);
        assert_eq!(recording::decode_ticks(&bytes), Some(ticks));
        // cut in the middle of a varint
        assert_eq!(recording::decode_ticks(&bytes[..bytes.len() - 1]), None);
        // a repeated tick (delta 0) does not ascend
        assert_eq!(recording::decode_ticks(&[1, 0]), None);
        assert_eq!(recording::decode_ticks(&[0xff; 12]), None);
    }

    #[test]
    fn a_file_that_is_no_mcap_is_a_clear_error() {
        let dir = std::env::temp_dir().join(format!("demait_replay_unit_{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let file = dir.join("bad.mcap");
        std::fs::write(&file, b"\x89MCAP0\r\nnot really").expect("write");
        let err = Recording::read(&file, &|_| true).expect_err("corrupt");
        assert!(matches!(err, ReplayError::Mcap { .. }), "{err}");
        let err = Recording::read(&dir.join("absent.mcap"), &|_| true).expect_err("absent");
        assert!(matches!(err, ReplayError::Read { .. }), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn every_input_of_the_replayable_stages_has_a_decoder() {
        for stage in [ReplayStage::Estimator, ReplayStage::WaypointOptimizer] {
            let mut ports = PortDeclarations::new();
            stage.declare_ports(0, &mut ports);
            let outputs = ports.output_names();
            for p in ports.inputs().filter(|p| !outputs.iter().any(|o| o == p.service_name)) {
                assert!(DECODED_TOPICS.contains(&p.topic_name), "{:?}: {}", stage, p.topic_name);
                // an empty body is a decode error, not "no decoder"
                assert!(decode_input(p.topic_name, b"").is_err(), "{:?}: {}", stage, p.topic_name);
            }
        }
    }
}
