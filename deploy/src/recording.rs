//! `demait mission --record FILE.mcap`: every message of every service, in the MCAP format
//! Foxglove opens without plugins: one channel per service (`/demait/<robot>/<topic>`,
//! `/demait/sim/ground_truth`; the controllers' MAVLink set-points on `/demait/<robot>/setpoint`),
//! one JSON-schema schema per message type, JSON bodies, zstd
//! chunks, each message's log and publish time its send time on the simulated clock.
//!
//! The messages are `#[repr(C)]` structs without serde; their JSON forms are written here (the
//! algorithm crates know nothing of recordings). Arrays with a valid count (particles, clusters,
//! waypoint rows, trajectory segments, health entries) are cut to it. A full `Belief` (10,000
//! particles, about 1.8 MB of JSON) is kept at most once per `--record-belief-interval-s` per
//! robot, and without the estimator's opaque resume state (`filter_state`, its length is kept).
//!
//! For `demait replay` (deploy/src/replay.rs) the file also holds what a replay of a stage
//! needs beyond the messages, written when the recording finishes:
//! - the metadata record `demait.mission` ([`MISSION_METADATA`]): the recording's format
//!   version, scenario, seed, planner, team size, success criterion, belief interval, each
//!   replayable stage's seed (`a<N>.<stage>.seed`) and the services some stage or the mission
//!   read (`read_services`, one per line: a stage may skip an output no one reads);
//! - an attachment `config/a<N>/<stage>.toml` per replayable stage: the configuration it ran
//!   with (the estimator's and, under the MI planner, the waypoint optimizer's);
//! - the attachment `demait/ticks` ([`TICKS_ATTACHMENT`]): every lockstep tick's time, as
//!   unsigned LEB128 varints, the first tick's time (ns) then each tick's distance from the
//!   one before (the recorded clock: a stage runs only at ticks).
//!
//! JSON carries every finite f64 exactly (serde_json writes the shortest text that reads back
//! to the same value, and deploy parses with `float_roundtrip`); a non-finite one is written
//! as `null`, which a replay refuses as an input it cannot reproduce.

use anyhow::{anyhow, Context as _, Result};
use ipc_types::{
    Belief, ClusteredBelief, Estimate, GroundTruth, Header, Health, Measurement, MleShare, NeighborState, RawSensorSample, Trajectory,
    VehicleState, Waypoints,
};
use runtime::stage::AnyMessage;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// The MCAP writer of a recording, with its per-channel bookkeeping.
pub struct FlightRecorder {
    writer: Option<mcap::Writer<BufWriter<std::fs::File>>>,
    path: PathBuf,
    /// Schema ids by message type name.
    schemas: BTreeMap<&'static str, u16>,
    /// Channels by service name.
    channels: BTreeMap<String, ChannelState>,
    belief_interval_ns: u64,
    /// Beliefs published but not kept (within `belief_interval_ns` of the last kept one).
    beliefs_skipped: u64,
    /// Messages of a type this recorder has no JSON form for, per service.
    unknown: BTreeMap<String, u64>,
    /// The first write error; the recording stops there and [`FlightRecorder::finish`] reports it.
    error: Option<anyhow::Error>,
    /// CPU time of the calling thread spent in this recorder (ns).
    cpu_ns: u64,
    body: Vec<u8>,
    /// Every tick's time, in order ([`FlightRecorder::record_tick`]).
    ticks: Vec<u64>,
    /// Metadata records written at the end.
    metadata: Vec<mcap::records::Metadata>,
    /// Attachments written at the end: name, media type, bytes.
    attachments: Vec<(String, String, Vec<u8>)>,
}

/// The name of the metadata record that describes the mission (see the module docs).
pub const MISSION_METADATA: &str = "demait.mission";
/// The name of the attachment that holds the tick times (see the module docs).
pub const TICKS_ATTACHMENT: &str = "demait/ticks";
/// Its media type.
pub const TICKS_MEDIA_TYPE: &str = "application/x-demait-ticks-leb128-delta";
/// The version of what the replay reads from a recording (metadata, attachments, JSON forms).
pub const REPLAY_FORMAT_VERSION: &str = "1";

/// The attachment name of the config of robot `agent`'s `stage` (a [`ipc_types::StageKind`]
/// name).
pub fn config_attachment(agent: u32, stage: &str) -> String {
    format!("config/a{agent}/{stage}.toml")
}

/// `ticks` (ascending) as [`TICKS_ATTACHMENT`] bytes.
pub fn encode_ticks(ticks: &[u64]) -> Vec<u8> {
    let mut out = Vec::with_capacity(ticks.len() * 3);
    let mut last = 0u64;
    for &t in ticks {
        let mut v = t.wrapping_sub(last);
        last = t;
        loop {
            let byte = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                out.push(byte);
                break;
            }
            out.push(byte | 0x80);
        }
    }
    out
}

/// The tick times of [`TICKS_ATTACHMENT`] bytes; `None` when they are cut short or do not
/// ascend.
pub fn decode_ticks(bytes: &[u8]) -> Option<Vec<u64>> {
    let mut ticks = Vec::with_capacity(bytes.len() / 2);
    let (mut value, mut shift, mut last) = (0u64, 0u32, 0u64);
    for &byte in bytes {
        if shift >= 64 {
            return None;
        }
        value |= u64::from(byte & 0x7f).checked_shl(shift)?;
        if byte & 0x80 != 0 {
            shift += 7;
            continue;
        }
        let t = last.checked_add(value)?;
        if !ticks.is_empty() && t <= last {
            return None;
        }
        ticks.push(t);
        last = t;
        value = 0;
        shift = 0;
    }
    (shift == 0).then_some(ticks)
}

struct ChannelState {
    id: u16,
    messages: u64,
    body_bytes: u64,
    /// Send time of the last belief kept on this channel (beliefs only).
    last_kept_ns: Option<u64>,
}

/// What a finished recording holds, for `result.json`.
#[derive(Debug, Clone, Serialize)]
pub struct RecordingReport {
    /// The MCAP file.
    pub file: PathBuf,
    /// Its size (bytes).
    pub file_bytes: u64,
    /// Messages written, all channels.
    pub messages: u64,
    /// Messages per channel topic.
    pub channels: BTreeMap<String, u64>,
    /// JSON body bytes before compression, all channels.
    pub body_bytes: u64,
    /// Beliefs published but not recorded (`--record-belief-interval-s`).
    pub beliefs_skipped: u64,
    /// CPU time the recorder took on the mission's thread: JSON, compression, writing (s).
    pub recorder_cpu_s: f64,
}

/// The MCAP topic of a service name: `demait/0/measurement` → `/demait/0/measurement`, the
/// team's `demait/sim/ground_truth` → `/demait/sim/ground_truth`.
pub fn topic_of(service_name: &str) -> String {
    format!("/{service_name}")
}

impl FlightRecorder {
    /// Creates `path` (replacing a file there); beliefs are kept at most once per
    /// `belief_interval_s` per robot (0: every one).
    pub fn create(path: &Path, belief_interval_s: f64) -> Result<Self> {
        if !(belief_interval_s.is_finite() && belief_interval_s >= 0.0) {
            return Err(anyhow!("--record-belief-interval-s {belief_interval_s}: 0 or more seconds"));
        }
        let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("")
            .library(concat!("demait ", env!("CARGO_PKG_VERSION"), " (mcap crate)"))
            // compress on the mission's thread: its cost is the recorder's, measured as such
            .compression_threads(0)
            .create(BufWriter::new(file))
            .with_context(|| format!("cannot start the MCAP file {}", path.display()))?;
        Ok(Self {
            writer: Some(writer),
            path: path.to_path_buf(),
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            belief_interval_ns: (belief_interval_s * 1e9) as u64,
            beliefs_skipped: 0,
            unknown: BTreeMap::new(),
            error: None,
            cpu_ns: 0,
            body: Vec::with_capacity(1 << 16),
            ticks: Vec::new(),
            metadata: Vec::new(),
            attachments: Vec::new(),
        })
    }

    /// Records that a lockstep tick ran at `now_ns` (kept in memory, written at the end as
    /// [`TICKS_ATTACHMENT`]). Ticks come in ascending order; a repeated one is kept once.
    pub fn record_tick(&mut self, now_ns: u64) {
        if self.ticks.last().is_none_or(|&t| t < now_ns) {
            self.ticks.push(now_ns);
        }
    }

    /// Adds a metadata record `name` (written at the end).
    pub fn add_metadata(&mut self, name: &str, entries: BTreeMap<String, String>) {
        self.metadata.push(mcap::records::Metadata { name: name.to_string(), metadata: entries });
    }

    /// Adds an attachment `name` of `media_type` (written at the end).
    pub fn add_attachment(&mut self, name: &str, media_type: &str, data: Vec<u8>) {
        self.attachments.push((name.to_string(), media_type.to_string(), data));
    }

    /// Records one message published on `service_name` at its `header.sent_ns`.
    pub fn record(&mut self, service_name: &str, message: &dyn AnyMessage) {
        if self.error.is_some() {
            return;
        }
        let started = runtime::clock::thread_cpu_ns();
        if let Err(e) = self.record_inner(service_name, message) {
            tracing::error!(error = %e, file = %self.path.display(), "recording stopped");
            self.error = Some(e);
        }
        self.cpu_ns += runtime::clock::thread_cpu_ns().saturating_sub(started);
    }

    fn record_inner(&mut self, service_name: &str, message: &dyn AnyMessage) -> Result<()> {
        let sent_ns = message.header().sent_ns;
        let any = message.as_any();
        if let Some(b) = any.downcast_ref::<Belief>() {
            let last = self.channels.get(service_name).and_then(|c| c.last_kept_ns);
            if last.is_some_and(|l| sent_ns < l.saturating_add(self.belief_interval_ns)) {
                self.beliefs_skipped += 1;
                return Ok(());
            }
            self.write("demait.Belief", service_name, sent_ns, &BeliefJson::from(b))?;
            if let Some(c) = self.channels.get_mut(service_name) {
                c.last_kept_ns = Some(sent_ns);
            }
            return Ok(());
        }
        macro_rules! as_json {
            ($($type:ty => $schema:literal, $json:ident;)*) => {
                $(if let Some(m) = any.downcast_ref::<$type>() {
                    return self.write($schema, service_name, sent_ns, &$json::from(m));
                })*
            };
        }
        as_json! {
            Measurement => "demait.Measurement", MeasurementJson;
            RawSensorSample => "demait.RawSensorSample", RawSensorSampleJson;
            VehicleState => "demait.VehicleState", VehicleStateJson;
            NeighborState => "demait.NeighborState", NeighborStateJson;
            ClusteredBelief => "demait.ClusteredBelief", ClusteredBeliefJson;
            MleShare => "demait.MleShare", MleShareJson;
            Estimate => "demait.Estimate", EstimateJson;
            Waypoints => "demait.Waypoints", WaypointsJson;
            Trajectory => "demait.Trajectory", TrajectoryJson;
            Health => "demait.Health", HealthJson;
            GroundTruth => "demait.GroundTruth", GroundTruthJson;
        }
        *self.unknown.entry(service_name.to_string()).or_default() += 1;
        Ok(())
    }

    /// Writes `body` as JSON on the channel of `service_name`, adding its schema and channel
    /// at their first message.
    fn write<T: Serialize>(&mut self, schema_name: &'static str, service_name: &str, sent_ns: u64, body: &T) -> Result<()> {
        let writer = self.writer.as_mut().ok_or_else(|| anyhow!("the recording is finished"))?;
        if !self.channels.contains_key(service_name) {
            let schema_id = match self.schemas.get(schema_name) {
                Some(&id) => id,
                None => {
                    let value = serde_json::to_value(body)?;
                    let mut schema = json_schema_of(&value);
                    if let Some(object) = schema.as_object_mut() {
                        object.insert("$schema".into(), "https://json-schema.org/draft/2020-12/schema".into());
                        object.insert("title".into(), schema_name.into());
                    }
                    let id = writer.add_schema(schema_name, "jsonschema", &serde_json::to_vec(&schema)?)?;
                    self.schemas.insert(schema_name, id);
                    id
                }
            };
            let metadata = BTreeMap::from([("service".to_string(), service_name.to_string())]);
            let id = writer.add_channel(schema_id, &topic_of(service_name), "json", &metadata)?;
            self.channels.insert(service_name.to_string(), ChannelState { id, messages: 0, body_bytes: 0, last_kept_ns: None });
        }
        let channel = self.channels.get_mut(service_name).ok_or_else(|| anyhow!("channel {service_name} vanished"))?;
        self.body.clear();
        serde_json::to_writer(&mut self.body, body)?;
        let header = mcap::records::MessageHeader {
            channel_id: channel.id,
            // MCAP sequences are 32-bit; a 900 s mission's busiest channel has a few thousand
            sequence: channel.messages as u32,
            log_time: sent_ns,
            publish_time: sent_ns,
        };
        writer.write_to_known_channel(&header, &self.body)?;
        channel.messages += 1;
        channel.body_bytes += self.body.len() as u64;
        Ok(())
    }

    /// Records the set-points in the MAVLink frames robot `agent`'s controller sent to its
    /// autopilot at `sent_ns`, on the channel `/demait/<agent>/setpoint` (not a bus service: the
    /// controller writes them to its link). Other MAVLink messages (heartbeats, commands) are not
    /// recorded.
    pub fn record_setpoints(&mut self, agent: u32, sent_ns: u64, frames: &[u8]) {
        if self.error.is_some() {
            return;
        }
        let started = runtime::clock::thread_cpu_ns();
        let channel = format!("demait/{agent}/setpoint");
        let mut reader = mavlink::MavlinkReader::new(frames);
        while let Ok((_, message)) = reader.read_message::<mavlink::dialects::common::MavMessage>(mavlink::MavlinkVersion::V2) {
            let seq = self.channels.get(&channel).map_or(0, |c| c.messages);
            let header = HeaderJson { agent, epoch: 0, seq, stamp_ns: sent_ns, origin_ns: 0, sent_ns };
            let body = match message {
                mavlink::dialects::common::MavMessage::SET_POSITION_TARGET_LOCAL_NED(p) => SetpointJson {
                    header,
                    kind: "position",
                    time_boot_ms: p.time_boot_ms,
                    position_ned_m: Some([p.x, p.y, p.z].map(f64::from)),
                    velocity_ned_m_s: Some([p.vx, p.vy, p.vz].map(f64::from)),
                    acceleration_ned_m_s2: Some([p.afx, p.afy, p.afz].map(f64::from)),
                    yaw_ned_rad: Some(f64::from(p.yaw)),
                    attitude_ned_wxyz: None,
                    body_rates_frd_rad_s: None,
                    thrust_normalized: None,
                },
                mavlink::dialects::common::MavMessage::SET_ATTITUDE_TARGET(a) => SetpointJson {
                    header,
                    kind: "attitude_rates_thrust",
                    time_boot_ms: a.time_boot_ms,
                    position_ned_m: None,
                    velocity_ned_m_s: None,
                    acceleration_ned_m_s2: None,
                    yaw_ned_rad: None,
                    attitude_ned_wxyz: Some(a.q.map(f64::from)),
                    body_rates_frd_rad_s: Some([a.body_roll_rate, a.body_pitch_rate, a.body_yaw_rate].map(f64::from)),
                    thrust_normalized: Some(f64::from(a.thrust)),
                },
                _ => continue,
            };
            if let Err(e) = self.write("demait.Setpoint", &channel, sent_ns, &body) {
                tracing::error!(error = %e, file = %self.path.display(), "recording stopped");
                self.error = Some(e);
                break;
            }
        }
        self.cpu_ns += runtime::clock::thread_cpu_ns().saturating_sub(started);
    }

    /// Writes the summary and closes the file.
    pub fn finish(&mut self) -> Result<RecordingReport> {
        let started = runtime::clock::thread_cpu_ns();
        if let Some(e) = self.error.take() {
            return Err(e.context(format!("recording {}", self.path.display())));
        }
        if let Some(mut writer) = self.writer.take() {
            let end_ns = self.ticks.last().copied().unwrap_or(0);
            let mut attachments = std::mem::take(&mut self.attachments);
            if !self.ticks.is_empty() {
                attachments.push((TICKS_ATTACHMENT.to_string(), TICKS_MEDIA_TYPE.to_string(), encode_ticks(&self.ticks)));
            }
            for (name, media_type, data) in attachments {
                let attachment = mcap::Attachment { log_time: end_ns, create_time: end_ns, name, media_type, data: data.into() };
                writer.attach(&attachment).with_context(|| format!("cannot attach to {}", self.path.display()))?;
            }
            for metadata in std::mem::take(&mut self.metadata) {
                writer.write_metadata(&metadata).with_context(|| format!("cannot write metadata to {}", self.path.display()))?;
            }
            writer.finish().with_context(|| format!("cannot finish {}", self.path.display()))?;
            let mut file = writer.into_inner();
            std::io::Write::flush(&mut file).with_context(|| format!("cannot write {}", self.path.display()))?;
        }
        for (service, n) in &self.unknown {
            tracing::warn!(service = %service, messages = n, "no JSON form for this service's message type: not recorded");
        }
        self.cpu_ns += runtime::clock::thread_cpu_ns().saturating_sub(started);
        let file_bytes = std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0);
        Ok(RecordingReport {
            file: self.path.clone(),
            file_bytes,
            messages: self.channels.values().map(|c| c.messages).sum(),
            channels: self.channels.iter().map(|(s, c)| (topic_of(s), c.messages)).collect(),
            body_bytes: self.channels.values().map(|c| c.body_bytes).sum(),
            beliefs_skipped: self.beliefs_skipped,
            recorder_cpu_s: self.cpu_ns as f64 / 1e9,
        })
    }
}

/// A JSON schema for values shaped like `value`: its objects' properties and their types, the
/// items of its arrays after their first element (an empty array's items: any).
pub fn json_schema_of(value: &serde_json::Value) -> serde_json::Value {
    use serde_json::{json, Value};
    match value {
        Value::Null => json!({}),
        Value::Bool(_) => json!({ "type": "boolean" }),
        Value::Number(n) if n.is_f64() => json!({ "type": "number" }),
        Value::Number(_) => json!({ "type": "integer" }),
        Value::String(_) => json!({ "type": "string" }),
        Value::Array(items) => json!({ "type": "array", "items": items.first().map_or(json!({}), json_schema_of) }),
        Value::Object(fields) => {
            let properties: serde_json::Map<String, Value> = fields.iter().map(|(k, v)| (k.clone(), json_schema_of(v))).collect();
            json!({ "type": "object", "properties": properties })
        }
    }
}

/// A controller's link to its autopilot that records the set-points it sends, at the host's
/// tick time (in-process); receiving and sending are passed through unchanged.
pub struct SetpointRecordingLink {
    /// The link the controller would have had.
    pub inner: Box<dyn runtime::link::DatagramLink>,
    /// The controller's robot.
    pub agent: u32,
    /// The recording.
    pub recorder: std::rc::Rc<std::cell::RefCell<FlightRecorder>>,
    /// The host's tick time ([`runtime::memory::InProcess::tick_clock`]).
    pub clock: std::rc::Rc<std::cell::Cell<u64>>,
}

impl runtime::link::DatagramLink for SetpointRecordingLink {
    fn send(&mut self, datagram: &[u8]) -> std::io::Result<()> {
        self.recorder.borrow_mut().record_setpoints(self.agent, self.clock.get(), datagram);
        self.inner.send(datagram)
    }
    fn try_recv(&mut self) -> std::io::Result<Option<Vec<u8>>> {
        self.inner.try_recv()
    }
    fn raw_fd(&self) -> Option<i32> {
        self.inner.raw_fd()
    }
}

/// A set-point as the controller sent it to PX4 (MAVLink, NED frame, single precision):
/// `SET_POSITION_TARGET_LOCAL_NED` (`kind` position) or `SET_ATTITUDE_TARGET` (rates and thrust).
#[derive(Serialize)]
struct SetpointJson {
    header: HeaderJson,
    kind: &'static str,
    time_boot_ms: u32,
    position_ned_m: Option<[f64; 3]>,
    velocity_ned_m_s: Option<[f64; 3]>,
    acceleration_ned_m_s2: Option<[f64; 3]>,
    yaw_ned_rad: Option<f64>,
    attitude_ned_wxyz: Option<[f64; 4]>,
    body_rates_frd_rad_s: Option<[f64; 3]>,
    thrust_normalized: Option<f64>,
}

/// The JSON form of a message (recorded as such; read back by the replay).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct HeaderJson {
    pub(crate) agent: u32,
    pub(crate) epoch: u32,
    pub(crate) seq: u64,
    pub(crate) stamp_ns: u64,
    pub(crate) origin_ns: u64,
    pub(crate) sent_ns: u64,
}

impl From<&Header> for HeaderJson {
    fn from(h: &Header) -> Self {
        Self { agent: h.agent, epoch: h.epoch, seq: h.seq, stamp_ns: h.stamp_ns, origin_ns: h.origin_ns, sent_ns: h.sent_ns }
    }
}

impl From<&HeaderJson> for Header {
    fn from(h: &HeaderJson) -> Self {
        Self { agent: h.agent, epoch: h.epoch, seq: h.seq, stamp_ns: h.stamp_ns, origin_ns: h.origin_ns, sent_ns: h.sent_ns }
    }
}

/// The first `count` items of `items` (all of them when `count` is larger).
fn valid<T>(items: &[T], count: u32) -> &[T] {
    &items[..(count as usize).min(items.len())]
}

/// The JSON form of a message (recorded as such; read back by the replay).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct MeasurementJson {
    pub(crate) header: HeaderJson,
    pub(crate) sensor_kind: u32,
    pub(crate) flags: u32,
    pub(crate) position_m: [f64; 3],
    pub(crate) value: f64,
    pub(crate) raw_value: f64,
    pub(crate) sample_rate_hz: f64,
}

impl From<&Measurement> for MeasurementJson {
    fn from(m: &Measurement) -> Self {
        Self {
            header: (&m.header).into(),
            sensor_kind: m.sensor_kind,
            flags: m.flags,
            position_m: m.position_m,
            value: m.value,
            raw_value: m.raw_value,
            sample_rate_hz: m.sample_rate_hz,
        }
    }
}

#[derive(Serialize)]
struct RawSensorSampleJson {
    header: HeaderJson,
    sensor_kind: u32,
    sensor_id: u32,
    sensor_clock_ns: u64,
    raw_value: f64,
    status: u32,
}

impl From<&RawSensorSample> for RawSensorSampleJson {
    fn from(m: &RawSensorSample) -> Self {
        Self {
            header: (&m.header).into(),
            sensor_kind: m.sensor_kind,
            sensor_id: m.sensor_id,
            sensor_clock_ns: m.sensor_clock_ns,
            raw_value: m.raw_value,
            status: m.status,
        }
    }
}

/// The JSON form of a message (recorded as such; read back by the replay).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct VehicleStateJson {
    pub(crate) header: HeaderJson,
    pub(crate) position_m: [f64; 3],
    pub(crate) velocity_m_s: [f64; 3],
    pub(crate) attitude_wxyz: [f64; 4],
    pub(crate) body_rates_rad_s: [f64; 3],
    pub(crate) armed: u32,
    pub(crate) offboard: u32,
}

impl From<&VehicleState> for VehicleStateJson {
    fn from(m: &VehicleState) -> Self {
        Self {
            header: (&m.header).into(),
            position_m: m.position_m,
            velocity_m_s: m.velocity_m_s,
            attitude_wxyz: m.attitude_wxyz,
            body_rates_rad_s: m.body_rates_rad_s,
            armed: m.armed,
            offboard: m.offboard,
        }
    }
}

/// The JSON form of a message (recorded as such; read back by the replay).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct NeighborStateJson {
    pub(crate) header: HeaderJson,
    pub(crate) position_m: [f64; 3],
    pub(crate) velocity_m_s: [f64; 3],
}

impl From<&NeighborState> for NeighborStateJson {
    fn from(m: &NeighborState) -> Self {
        Self { header: (&m.header).into(), position_m: m.position_m, velocity_m_s: m.velocity_m_s }
    }
}

#[derive(Serialize)]
struct BeliefJson<'a> {
    header: HeaderJson,
    particle_count: u32,
    /// Source terms α per particle: x, y, z (m), release rate, wind speed (m/s), wind direction
    /// (rad), diffusivity (m²/s), lifetime (s).
    particles: &'a [[f64; ipc_types::SOURCE_TERMS]],
    weights: &'a [f64],
    filter_state_len: u32,
}

impl<'a> From<&'a Belief> for BeliefJson<'a> {
    fn from(m: &'a Belief) -> Self {
        Self {
            header: (&m.header).into(),
            particle_count: m.particle_count,
            particles: valid(&m.particles, m.particle_count),
            weights: valid(&m.weights, m.particle_count),
            filter_state_len: m.filter_state_len,
        }
    }
}

#[derive(Serialize)]
struct ClusteredBeliefJson<'a> {
    header: HeaderJson,
    cluster_count: u32,
    centroids: &'a [[f64; ipc_types::SOURCE_TERMS]],
    weights: &'a [f64],
}

impl<'a> From<&'a ClusteredBelief> for ClusteredBeliefJson<'a> {
    fn from(m: &'a ClusteredBelief) -> Self {
        Self {
            header: (&m.header).into(),
            cluster_count: m.cluster_count,
            centroids: valid(&m.centroids, m.cluster_count),
            weights: valid(&m.weights, m.cluster_count),
        }
    }
}

/// The JSON form of a message (recorded as such; read back by the replay).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct MleShareJson {
    pub(crate) header: HeaderJson,
    pub(crate) particle: [f64; ipc_types::SOURCE_TERMS],
}

impl From<&MleShare> for MleShareJson {
    fn from(m: &MleShare) -> Self {
        Self { header: (&m.header).into(), particle: m.particle }
    }
}

/// The JSON form of a message (recorded as such; read back by the replay).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct EstimateJson {
    pub(crate) header: HeaderJson,
    pub(crate) mean: [f64; ipc_types::SOURCE_TERMS],
    pub(crate) std: [f64; ipc_types::SOURCE_TERMS],
    pub(crate) mle: [f64; ipc_types::SOURCE_TERMS],
    pub(crate) effective_sample_size: f64,
    pub(crate) particle_count: u32,
    pub(crate) update_count: u32,
}

impl From<&Estimate> for EstimateJson {
    fn from(m: &Estimate) -> Self {
        Self {
            header: (&m.header).into(),
            mean: m.mean,
            std: m.std,
            mle: m.mle,
            effective_sample_size: m.effective_sample_size,
            particle_count: m.particle_count,
            update_count: m.update_count,
        }
    }
}

#[derive(Serialize)]
struct WaypointsJson<'a> {
    header: HeaderJson,
    agent_count: u32,
    horizon: u32,
    agents: &'a [u32],
    /// Per robot row, its `horizon` waypoints (ENU, m).
    positions_m: Vec<&'a [[f64; 3]]>,
    compute_time_ns: u64,
    objective: f64,
    mutual_information: f64,
}

impl<'a> From<&'a Waypoints> for WaypointsJson<'a> {
    fn from(m: &'a Waypoints) -> Self {
        Self {
            header: (&m.header).into(),
            agent_count: m.agent_count,
            horizon: m.horizon,
            agents: valid(&m.agents, m.agent_count),
            positions_m: valid(&m.positions_m, m.agent_count).iter().map(|row| valid(row, m.horizon)).collect(),
            compute_time_ns: m.compute_time_ns,
            objective: m.objective,
            mutual_information: m.mutual_information,
        }
    }
}

#[derive(Serialize)]
struct TrajectoryJson<'a> {
    header: HeaderJson,
    segment_count: u32,
    coefficient_count: u32,
    start_ns: u64,
    durations_s: &'a [f64],
    /// Per segment, per axis (x, y, z), the polynomial's coefficients c_0 … c_N in local time.
    coefficients: Vec<[&'a [f64]; 3]>,
}

impl<'a> From<&'a Trajectory> for TrajectoryJson<'a> {
    fn from(m: &'a Trajectory) -> Self {
        let coefficients = valid(&m.coefficients, m.segment_count)
            .iter()
            .map(|axes| [valid(&axes[0], m.coefficient_count), valid(&axes[1], m.coefficient_count), valid(&axes[2], m.coefficient_count)])
            .collect();
        Self {
            header: (&m.header).into(),
            segment_count: m.segment_count,
            coefficient_count: m.coefficient_count,
            start_ns: m.start_ns,
            durations_s: valid(&m.durations_s, m.segment_count),
            coefficients,
        }
    }
}

#[derive(Serialize)]
struct CounterJson<'a> {
    name: &'a str,
    value: u64,
}

#[derive(Serialize)]
struct LatencyJson<'a> {
    name: &'a str,
    kind: u32,
    clock: u32,
    count: u64,
    p50_ns: u64,
    p99_ns: u64,
    max_ns: u64,
}

#[derive(Serialize)]
struct HealthJson<'a> {
    header: HeaderJson,
    stage: &'static str,
    state: u32,
    process_id: u32,
    counters: Vec<CounterJson<'a>>,
    latencies: Vec<LatencyJson<'a>>,
}

impl<'a> From<&'a Health> for HealthJson<'a> {
    fn from(m: &'a Health) -> Self {
        Self {
            header: (&m.header).into(),
            stage: ipc_types::StageKind::from_code(m.stage).map_or("unknown", ipc_types::StageKind::name),
            state: m.state,
            process_id: m.process_id,
            counters: valid(&m.counters, m.counter_count)
                .iter()
                .map(|c| CounterJson { name: ipc_types::name_str(&c.name), value: c.value })
                .collect(),
            latencies: valid(&m.latencies, m.latency_count)
                .iter()
                .map(|l| LatencyJson {
                    name: ipc_types::name_str(&l.name),
                    kind: l.kind,
                    clock: l.clock,
                    count: l.count,
                    p50_ns: l.p50_ns,
                    p99_ns: l.p99_ns,
                    max_ns: l.max_ns,
                })
                .collect(),
        }
    }
}

#[derive(Serialize)]
struct GroundTruthJson<'a> {
    header: HeaderJson,
    agent_count: u32,
    source: [f64; ipc_types::SOURCE_TERMS],
    positions_m: &'a [[f64; 3]],
    velocities_m_s: &'a [[f64; 3]],
}

impl<'a> From<&'a GroundTruth> for GroundTruthJson<'a> {
    fn from(m: &'a GroundTruth) -> Self {
        Self {
            header: (&m.header).into(),
            agent_count: m.agent_count,
            source: m.source,
            positions_m: valid(&m.positions_m, m.agent_count),
            velocities_m_s: valid(&m.velocities_m_s, m.agent_count),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schemas_follow_the_value_shapes() {
        let value = serde_json::json!({ "a": 1, "b": [1.5, 2.0], "c": { "d": "x" }, "e": [] });
        let schema = json_schema_of(&value);
        assert_eq!(schema["properties"]["a"]["type"], "integer");
        assert_eq!(schema["properties"]["b"]["items"]["type"], "number");
        assert_eq!(schema["properties"]["c"]["properties"]["d"]["type"], "string");
        assert_eq!(schema["properties"]["e"]["items"], serde_json::json!({}));
    }
}
