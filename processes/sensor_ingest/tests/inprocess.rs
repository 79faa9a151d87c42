//! The stage in the in-process host: a fake simulator publishes `RawSensorSample`s and
//! `VehicleState`s; the stage publishes `Measurement`s after the warm-up, at the sample times,
//! with positions interpolated between vehicle states.

use ipc_types::{MeasurementTopic, RawSensorTopic, StageKind, VehicleStateTopic, MEASUREMENT_COMPENSATED};
use runtime::memory::InProcess;
use runtime::{Context, Output, PortDeclarations, Stage, StageError};
use sensor_ingest::stage::SensorIngestStage;
use sensor_ingest::{Config, SensorConfig};

const MS: u64 = 1_000_000;
const S: u64 = 1_000_000_000;
const AGENT: u32 = 3;
/// Constant acceleration along x (m/s²): the cubic Hermite interpolation is exact for it.
const ACCEL: f64 = 0.4;
/// Samples fall between two 50 Hz vehicle states.
const SAMPLE_OFFSET_NS: u64 = 7 * MS;
/// Delay between a sample and its publication.
const LATENCY_NS: u64 = 30 * MS;

fn x_at(t_ns: u64) -> f64 {
    let t = t_ns as f64 * 1e-9;
    0.5 * ACCEL * t * t
}

/// Publishes vehicle states at 50 Hz, MOX samples at 2 Hz and MPS samples at 0.5 Hz (sensor
/// clocks start at the epoch: a cold sensor), each sample 7 ms after a state and published
/// 30 ms after it was taken.
struct FakeSim {
    states: Output<VehicleStateTopic>,
    raw: Output<RawSensorTopic>,
    next_state_ns: u64,
    next_mox_ns: u64,
    next_mps_ns: u64,
    seq: u64,
}

impl Stage for FakeSim {
    fn kind(&self) -> StageKind {
        StageKind::Simulator
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        while self.next_state_ns <= now {
            let t = self.next_state_ns;
            self.seq += 1;
            let seq = self.seq;
            ctx.publish(self.states, |m| {
                m.header.agent = AGENT;
                m.header.seq = seq;
                m.header.stamp_ns = t;
                m.header.origin_ns = t;
                m.position_m = [x_at(t), 5.0, 3.0];
                m.velocity_m_s = [ACCEL * t as f64 * 1e-9, 0.0, 0.0];
            })?;
            self.next_state_ns += 20 * MS;
        }
        for (next, kind, period, raw) in [(&mut self.next_mox_ns, 1u32, 500 * MS, 2.0), (&mut self.next_mps_ns, 2, 2 * S, 0.75)] {
            // the sample reaches the bus 30 ms after it was taken (serial latency), when the
            // states around it are known
            while *next + LATENCY_NS <= now {
                let t = *next;
                ctx.publish(self.raw, |m| {
                    m.header.agent = AGENT;
                    m.header.seq = t / MS;
                    m.header.stamp_ns = t;
                    m.header.origin_ns = t;
                    m.sensor_kind = kind;
                    m.sensor_id = kind;
                    m.sensor_clock_ns = t;
                    m.raw_value = raw;
                })?;
                *next += period;
            }
        }
        Ok(())
    }
    fn next_wakeup_ns(&self) -> Option<u64> {
        Some(self.next_state_ns.min(self.next_mox_ns + LATENCY_NS).min(self.next_mps_ns + LATENCY_NS))
    }
}

#[test]
fn publishes_after_warm_up_with_interpolated_positions() {
    let mut host = InProcess::new();
    let mut sim_ports = PortDeclarations::new();
    let sim = FakeSim {
        states: sim_ports.output::<VehicleStateTopic>(AGENT),
        raw: sim_ports.output::<RawSensorTopic>(AGENT),
        next_state_ns: 0,
        next_mox_ns: 500 * MS + SAMPLE_OFFSET_NS,
        next_mps_ns: 2 * S + SAMPLE_OFFSET_NS,
        seq: 0,
    };
    host.add(Box::new(sim), sim_ports, 0);
    // a 10 s MOX warm-up keeps the test short; the MPS has none
    let config = Config { mox: SensorConfig { warm_up_s: 10.0, ..SensorConfig::mox() }, ..Config::default() };
    let mut ports = PortDeclarations::new();
    let stage = SensorIngestStage::new(config, AGENT, false, &mut ports).unwrap();
    host.add(Box::new(stage), ports, 0);
    let mut probe = host.probe::<MeasurementTopic>(AGENT);
    host.run(0, 30 * S, 20 * MS, |_, _| true).unwrap();

    let mut got = Vec::new();
    probe.drain(|m| got.push(*m));
    let mox: Vec<_> = got.iter().filter(|m| m.sensor_kind == 1).collect();
    let mps: Vec<_> = got.iter().filter(|m| m.sensor_kind == 2).collect();
    // MOX: nothing before 10 s, then every 0.5 s up to the last sample seen before 30 s
    let first_mox = mox.first().expect("MOX measurements after warm-up");
    assert_eq!(first_mox.header.stamp_ns, 10 * S + SAMPLE_OFFSET_NS);
    assert_eq!(mox.len(), 40, "MOX samples from 10.007 s to 29.507 s (published at 29.537 s)");
    // MPS: no warm-up, every 2 s from 2.007 s to 28.007 s
    assert_eq!(mps.first().map(|m| m.header.stamp_ns), Some(2 * S + SAMPLE_OFFSET_NS));
    assert_eq!(mps.len(), 14);
    let mut last_seq = [0u64; 3];
    for m in &got {
        assert_eq!(m.header.agent, AGENT);
        let last = &mut last_seq[m.sensor_kind as usize % 3];
        assert!(m.header.seq > *last, "seq strictly increasing per sensor");
        *last = m.header.seq;
        assert_eq!(m.header.origin_ns, m.header.stamp_ns);
        assert_eq!(m.flags, MEASUREMENT_COMPENSATED);
        let t = m.header.stamp_ns;
        // Hermite interpolation between two states is exact under constant acceleration
        assert!((m.position_m[0] - x_at(t)).abs() < 1e-9, "x at {t}: {} vs {}", m.position_m[0], x_at(t));
        assert_eq!(&m.position_m[1..], &[5.0, 3.0]);
        // identity calibration: the calibrated uncompensated value is the raw reading
        let (raw, rate) = if m.sensor_kind == 1 { (2.0, 2.0) } else { (0.75, 0.5) };
        assert_eq!(m.raw_value, raw);
        assert_eq!(m.sample_rate_hz, rate);
        // a constant reading: the compensator's derivative is zero, the value is the reading
        assert!((m.value - raw).abs() < 1e-9, "value {}", m.value);
    }
    let ingest = host.stages().nth(1).map(|s| {
        let mut counters = Vec::new();
        s.counters(&mut |name, v| counters.push((name, v)));
        counters
    });
    let counters = ingest.unwrap();
    let get = |name: &str| counters.iter().find(|(n, _)| *n == name).map(|(_, v)| *v);
    assert_eq!(get("published"), Some(got.len() as u64));
    // MOX samples at 0.507 … 9.507 s were withheld
    assert_eq!(get("warming_up"), Some(19));
}

#[test]
fn a_simulated_sensor_powered_before_the_epoch_publishes_at_once() {
    // the simulator's default: sensor clocks read 600 s at the epoch, past the 300 s warm-up
    let mut host = InProcess::new();
    let mut sim_ports = PortDeclarations::new();
    struct Warm {
        states: Output<VehicleStateTopic>,
        raw: Output<RawSensorTopic>,
    }
    impl Stage for Warm {
        fn kind(&self) -> StageKind {
            StageKind::Simulator
        }
        fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
            let t = ctx.now_ns();
            ctx.publish(self.states, |m| {
                m.header.stamp_ns = t;
                m.position_m = [1.0, 2.0, 3.0];
            })?;
            if t > 0 && t.is_multiple_of(500 * MS) {
                ctx.publish(self.raw, |m| {
                    m.header.stamp_ns = t;
                    m.sensor_kind = 1;
                    m.sensor_id = 1;
                    m.sensor_clock_ns = t + 600 * S;
                    m.raw_value = 1.0;
                })?;
            }
            Ok(())
        }
    }
    let warm = Warm { states: sim_ports.output::<VehicleStateTopic>(0), raw: sim_ports.output::<RawSensorTopic>(0) };
    host.add(Box::new(warm), sim_ports, 0);
    let mut ports = PortDeclarations::new();
    host.add(Box::new(SensorIngestStage::new(Config::default(), 0, true, &mut ports).unwrap()), ports, 0);
    let mut probe = host.probe::<MeasurementTopic>(0);
    for k in 0..=150u64 {
        host.tick(k * 20 * MS).unwrap();
    }
    let mut stamps = Vec::new();
    probe.drain(|m| stamps.push(m.header.stamp_ns));
    assert_eq!(stamps, vec![500 * MS, 1000 * MS, 1500 * MS, 2000 * MS, 2500 * MS]);
}
