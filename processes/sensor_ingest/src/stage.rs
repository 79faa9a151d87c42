//! The sensor ingest stage as a runtime stage: the adapter between `ipc_types` messages (or the
//! serial ports) and [`SensorIngest`].
//!
//! Each activation, in this order:
//! 1. every due `VehicleState` of the robot goes into the pose history (so that the samples of
//!    the same activation can be interpolated against it);
//! 2. samples: with `source = "simulator"` every due `RawSensorSample`
//!    ([`SensorIngest::on_stamped_sample`]: the simulator's stamp is the sample time, its sensor
//!    clock gives the uptime for the warm-up); with `source = "serial"` each port is serviced
//!    once ([`crate::serial::service_port`]) and its lines go to [`SensorIngest::on_line`];
//! 3. each accepted sample is published as one `Measurement` (see [`fill_measurement`]).
//!
//! # Sequence numbers
//!
//! `header.seq` is one sequence per robot *and sensor*, strictly increasing; with the sensor kind
//! it is the estimator's deduplication key (per agent and sensor, a 128-wide window). It is
//! `max(previous of this sensor + 1, stamp_ns / SEQ_QUANTUM_NS)`: normally the sample time in
//! 10 ms units, so a restarted ingest process gives a replayed sample the number it had before
//! (a plain counter would restart at 1 and the estimator would reject everything as too old;
//! one sequence shared by both sensors numbered a replay differently whenever the MOX and the
//! MPS sampled in the same 10 ms, which they do every 2 s), while bursts faster than 100 Hz
//! still get distinct numbers.

use crate::driver::{DriverCounters, PortDriver};
use crate::ingest::{Measurement, SensorIngest};
use crate::protocol::SensorLine;
use crate::serial::{service_port, SerialSource};
use crate::{Config, ConfigError, SensorKind, Source};
use ipc_types::{MeasurementTopic, RawSensorSample, RawSensorTopic, StageKind, VehicleStateTopic, MEASUREMENT_COMPENSATED};
use runtime::{Context, Input, Output, PortDeclarations, Stage, StageError};

/// Unit of the time-derived sequence numbers (ns): 10 ms.
pub const SEQ_QUANTUM_NS: u64 = 10_000_000;

/// Why the stage could not be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// One serial sensor port owned by the stage.
struct SerialChannel {
    kind: SensorKind,
    path: String,
    baud_rate: u32,
    driver: PortDriver,
    port: Option<SerialSource>,
}

enum SampleSource {
    Simulator(Input<RawSensorTopic>),
    Serial(Vec<SerialChannel>),
}

/// Adapter counters (the algorithm's are in [`SensorIngest::counters`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AdapterCounters {
    /// Raw samples with an unknown `sensor_kind` code.
    pub unknown_kind: u64,
    /// Measurements whose publish failed.
    pub publish_failures: u64,
}

/// The sensor ingest stage of one robot.
pub struct SensorIngestStage {
    agent: u32,
    ingest: SensorIngest,
    source: SampleSource,
    vehicle_state: Input<VehicleStateTopic>,
    measurement: Output<MeasurementTopic>,
    /// Last sequence number used, per sensor kind (index `SensorKind::code`).
    last_seq: [u64; 2],
    poll_interval_ns: u64,
    next_poll_ns: Option<u64>,
    /// Closed or replaced ports, kept open until the host no longer watches their descriptors.
    retired_ports: Vec<SerialSource>,
    counters: AdapterCounters,
}

impl core::fmt::Debug for SensorIngestStage {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SensorIngestStage").field("agent", &self.agent).field("last_seq", &self.last_seq).finish()
    }
}

/// Writes a measurement into the message: agent, seq, stamp = origin = sample time, the
/// compensated value with its flag, the uncompensated calibrated value, f_s and the position.
pub fn fill_measurement(message: &mut ipc_types::Measurement, agent: u32, seq: u64, m: &Measurement) {
    message.header.agent = agent;
    message.header.seq = seq;
    message.header.stamp_ns = m.stamp_ns;
    message.header.origin_ns = m.stamp_ns;
    message.sensor_kind = ipc_types::SensorKind::from(m.sensor_kind).code();
    message.flags = MEASUREMENT_COMPENSATED;
    message.position_m = m.position_m;
    message.value = m.concentration;
    message.raw_value = m.concentration_uncompensated;
    message.sample_rate_hz = m.sample_rate_hz;
}

/// The ports of the stage, in the order [`SensorIngestStage::new`] declares them.
struct Ports {
    vehicle_state: Input<VehicleStateTopic>,
    /// The simulator's samples; `None` with the serial source.
    raw_sensor: Option<Input<RawSensorTopic>>,
    measurement: Output<MeasurementTopic>,
}

impl Ports {
    fn declare(config: &Config, agent: u32, lockstep: bool, ports: &mut PortDeclarations) -> Self {
        // sampled: the poses are read, in order, when a sample arrives (2.5 Hz; the port buffers
        // 64 states, 1.3 s of 50 Hz telemetry)
        let vehicle_state = ports.sampled_input::<VehicleStateTopic>(agent);
        let raw_sensor = (lockstep || config.source == Source::Simulator).then(|| ports.input::<RawSensorTopic>(agent));
        let measurement = ports.output::<MeasurementTopic>(agent);
        Self { vehicle_state, raw_sensor, measurement }
    }
}

impl SensorIngestStage {
    /// Declares into `ports` the ports the stage of robot `agent` has, as [`new`](Self::new)
    /// does, without building the stage or opening a serial port: for tools that check a
    /// launch's stage graph. `raw_sensor` is an input only with the simulator source.
    pub fn declare_ports(config: &Config, agent: u32, lockstep: bool, ports: &mut PortDeclarations) {
        Ports::declare(config, agent, lockstep, ports);
    }

    /// The stage of robot `agent`. `lockstep` forces the simulator source (simulated time has
    /// no serial ports). With the serial source the ports are opened now (a failure is retried
    /// by the driver), so their descriptors can be watched from the start.
    pub fn new(config: Config, agent: u32, lockstep: bool, ports: &mut PortDeclarations) -> Result<Self, BuildError> {
        let ingest = SensorIngest::new(&config)?;
        let Ports { vehicle_state, raw_sensor, measurement } = Ports::declare(&config, agent, lockstep, ports);
        let source = if let Some(raw_sensor) = raw_sensor {
            SampleSource::Simulator(raw_sensor)
        } else {
            let mut channels = Vec::new();
            for kind in SensorKind::ALL {
                let c = config.sensor(kind);
                if !c.enabled {
                    continue;
                }
                if c.serial_port.is_empty() {
                    let name = format!("{kind:?}").to_lowercase();
                    return Err(
                        ConfigError::Invalid { field: format!("{name}.serial_port"), reason: "empty with source = \"serial\"" }.into()
                    );
                }
                channels.push(SerialChannel {
                    kind,
                    path: c.serial_port.clone(),
                    baud_rate: c.baud_rate,
                    driver: PortDriver::new(config.driver),
                    port: None,
                });
            }
            let mut lines = Vec::new();
            // nothing watches a descriptor yet: a port replaced here may close at once
            let mut retired = Vec::new();
            for ch in &mut channels {
                service_port(&mut ch.driver, &mut ch.port, &ch.path, ch.baud_rate, 0, &mut lines, &mut retired);
            }
            // lines read before the first activation have no mission time yet: dropped
            SampleSource::Serial(channels)
        };
        let poll_s = config.serial_poll_interval_s;
        let poll_interval_ns = if poll_s.is_finite() && poll_s > 0.0 { (poll_s * 1e9) as u64 } else { 50_000_000 };
        Ok(Self {
            agent,
            ingest,
            source,
            vehicle_state,
            measurement,
            last_seq: [0; 2],
            poll_interval_ns,
            next_poll_ns: None,
            retired_ports: Vec::new(),
            counters: AdapterCounters::default(),
        })
    }

    /// The algorithm (counters, for tests and reports).
    pub fn ingest(&self) -> &SensorIngest {
        &self.ingest
    }

    /// Adapter counters.
    pub fn adapter_counters(&self) -> AdapterCounters {
        self.counters
    }

    /// Driver counters of the serial ports (empty with the simulator source).
    pub fn driver_counters(&self) -> Vec<(SensorKind, DriverCounters)> {
        match &self.source {
            SampleSource::Simulator(_) => Vec::new(),
            SampleSource::Serial(channels) => channels.iter().map(|c| (c.kind, c.driver.counters())).collect(),
        }
    }

    fn next_seq(&mut self, stamp_ns: u64, sensor: crate::SensorKind) -> u64 {
        let last = &mut self.last_seq[usize::from(sensor.code() != 0)];
        let seq = (stamp_ns / SEQ_QUANTUM_NS).max(last.saturating_add(1));
        *last = seq;
        seq
    }

    fn publish(&mut self, ctx: &mut dyn Context, m: &Measurement) -> Result<(), StageError> {
        let seq = self.next_seq(m.stamp_ns, m.sensor_kind);
        let agent = self.agent;
        let result = ctx.publish(self.measurement, |message| fill_measurement(message, agent, seq, m));
        if result.is_err() {
            self.counters.publish_failures += 1;
        }
        result?;
        ctx.record_latency("sample_to_measurement", ctx.now_ns().saturating_sub(m.stamp_ns));
        Ok(())
    }
}

impl Stage for SensorIngestStage {
    fn kind(&self) -> StageKind {
        StageKind::SensorIngest
    }

    /// Fed by the simulator's samples, it runs when one arrives (the poses are sampled: a
    /// sample is placed with those received by then); a serial source is polled.
    fn needs_every_tick(&self) -> bool {
        !matches!(self.source, SampleSource::Simulator(_))
    }

    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        let mut states = Vec::new();
        ctx.take(self.vehicle_state, |s| states.push((s.header.stamp_ns, s.position_m, s.velocity_m_s)));
        for (stamp_ns, position_m, velocity_m_s) in states {
            if let Err(error) = self.ingest.push_vehicle_state(stamp_ns, position_m, velocity_m_s) {
                tracing::debug!(%error, stamp_ns, now_ns = now, "vehicle state rejected");
            }
        }
        let mut accepted = Vec::new();
        match &mut self.source {
            SampleSource::Simulator(input) => {
                let mut samples: Vec<RawSensorSample> = Vec::new();
                ctx.take(*input, |s| samples.push(*s));
                for s in samples {
                    let Some(kind) = ipc_types::SensorKind::from_code(s.sensor_kind) else {
                        self.counters.unknown_kind += 1;
                        continue;
                    };
                    match self.ingest.on_stamped_sample(kind.into(), s.header.stamp_ns, s.sensor_clock_ns, s.raw_value, s.status) {
                        Ok(m) => accepted.push(m),
                        Err(reason) => tracing::trace!(%reason, "sample not published"),
                    }
                }
            }
            SampleSource::Serial(channels) => {
                let mut lines: Vec<SensorLine> = Vec::new();
                for ch in channels.iter_mut() {
                    lines.clear();
                    if service_port(&mut ch.driver, &mut ch.port, &ch.path, ch.baud_rate, now, &mut lines, &mut self.retired_ports) {
                        self.ingest.on_port_reopened(ch.kind);
                    }
                    for line in &lines {
                        match self.ingest.on_line(line, now) {
                            Ok(m) => accepted.push(m),
                            Err(reason) => tracing::trace!(%reason, "line not published"),
                        }
                    }
                }
                self.next_poll_ns = Some(now.saturating_add(self.poll_interval_ns));
            }
        }
        for m in &accepted {
            self.publish(ctx, m)?;
        }
        Ok(())
    }

    fn next_wakeup_ns(&self) -> Option<u64> {
        match self.source {
            SampleSource::Simulator(_) => None,
            // poll at once on the first activation, then every poll interval
            SampleSource::Serial(_) => Some(self.next_poll_ns.unwrap_or(0)),
        }
    }

    fn wake_descriptors(&self) -> Vec<i32> {
        match &self.source {
            SampleSource::Simulator(_) => Vec::new(),
            SampleSource::Serial(channels) => channels.iter().filter_map(|c| c.port.as_ref().map(SerialSource::raw_fd)).collect(),
        }
    }

    fn release_descriptors(&mut self) {
        // the host no longer watches them: close
        self.retired_ports.clear();
    }

    fn counters(&self, out: &mut dyn FnMut(&'static str, u64)) {
        let c = self.ingest.counters();
        out("published", c.published);
        out("warming_up", c.warming_up);
        out("decimated", c.decimated);
        out("no_position", c.no_position);
        out("clamped_to_zero", c.clamped_to_zero);
        out("out_of_range", c.out_of_range);
        out(
            "rejected_samples",
            c.unknown_sensor + c.sensor_fault + c.out_of_range + c.non_finite + c.out_of_order + self.counters.unknown_kind,
        );
        out("vehicle_states_rejected", c.vehicle_states_rejected);
        out("sensor_restarts", c.sensor_restarts);
        out("compensator_restarts", c.compensator_restarts);
        out("unpublished_measurements", self.counters.publish_failures);
        if let SampleSource::Serial(channels) = &self.source {
            let (mut opens, mut lost, mut silences, mut bad_lines) = (0, 0, 0, 0);
            for ch in channels {
                let d = ch.driver.counters();
                opens += d.opens;
                lost += d.port_errors + d.open_failures;
                silences += d.silences;
                bad_lines += ch.driver.decode_counters().rejected();
            }
            out("port_opens", opens);
            out("port_failures", lost);
            out("sensor_silences", silences);
            out("bad_lines", bad_lines);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every counter, with both serial ports (the most counters), reaches `Health`.
    #[test]
    fn every_counter_fits_in_health() {
        let mut config = Config { source: Source::Serial, ..Config::default() };
        config.mox.serial_port = "/nonexistent/demait-mox".into();
        config.mps.serial_port = "/nonexistent/demait-mps".into();
        for lockstep in [false, true] {
            let mut ports = PortDeclarations::new();
            let stage = SensorIngestStage::new(config.clone(), 0, lockstep, &mut ports).expect("stage");
            let mut names = Vec::new();
            stage.counters(&mut |name, _| names.push(name));
            assert!(names.contains(&"clamped_to_zero") && names.contains(&"out_of_range"), "{names:?}");
            runtime::health::check_stage_counters(&stage).expect("counters fit");
        }
    }
}
