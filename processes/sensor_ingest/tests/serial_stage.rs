//! The stage with `source = "serial"`: it owns the port (a pseudo-terminal pair made by
//! `socat`), exposes its descriptor, and publishes the lines written to the other end.

use ipc_types::{MeasurementTopic, StageKind, VehicleStateTopic};
use runtime::memory::InProcess;
use runtime::{Context, Output, PortDeclarations, Stage, StageError};
use sensor_ingest::protocol::{encode_line, SensorLine};
use sensor_ingest::stage::SensorIngestStage;
use sensor_ingest::{Config, SensorConfig, Source};
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

const MS: u64 = 1_000_000;

struct Socat(Child);
impl Drop for Socat {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn pty_pair() -> (Socat, String, String) {
    let child = Command::new("socat")
        .args(["-d", "-d", "pty,raw,echo=0", "pty,raw,echo=0"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("this test needs socat (apt-get install socat): {e}"));
    let mut socat = Socat(child);
    let stderr = socat.0.stderr.take().expect("piped stderr");
    let mut paths = Vec::new();
    for line in BufReader::new(stderr).lines() {
        if let Some(p) = line.expect("socat stderr").split("PTY is ").nth(1) {
            paths.push(p.trim().to_string());
        }
        if paths.len() == 2 {
            break;
        }
    }
    assert_eq!(paths.len(), 2, "socat did not report two ptys");
    let b = paths.pop().unwrap();
    let a = paths.pop().unwrap();
    (socat, a, b)
}

struct States {
    out: Output<VehicleStateTopic>,
}
impl Stage for States {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let t = ctx.now_ns();
        ctx.publish(self.out, |m| {
            m.header.stamp_ns = t;
            m.position_m = [4.0, 5.0, 6.0];
        })?;
        Ok(())
    }
}

#[test]
fn serial_lines_become_measurements() {
    let (_socat, stage_side, sensor_side) = pty_pair();
    let mut sensor = std::fs::OpenOptions::new().write(true).open(&sensor_side).unwrap();
    let config = Config {
        source: Source::Serial,
        mox: SensorConfig { serial_port: stage_side, baud_rate: 115_200, ..SensorConfig::mox() },
        mps: SensorConfig { enabled: false, ..SensorConfig::mps() },
        ..Config::default()
    };
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let states = States { out: ports.output::<VehicleStateTopic>(0) };
    host.add(Box::new(states), ports, 0);
    let mut ports = PortDeclarations::new();
    let stage = SensorIngestStage::new(config, 0, false, &mut ports).unwrap();
    assert_eq!(stage.wake_descriptors().len(), 1, "the open port's descriptor");
    assert_eq!(stage.next_wakeup_ns(), Some(0), "polls at once");
    host.add(Box::new(stage), ports, 0);
    let mut probe = host.probe::<MeasurementTopic>(0);
    // a warm sensor (clock 600 s) writing at 10 Hz, one line per 100 ms tick; some junk first
    sensor.write_all(b"\x00\xffgarbage\r\n$GAS,1,").unwrap();
    for k in 0..40u64 {
        let t = 100 * MS * (k + 1);
        let line = SensorLine { sensor_id: 1, sensor_clock_ms: 600_000 + k * 100, raw_value: 0.5 + 0.01 * k as f64, status: 0 };
        sensor.write_all(encode_line(&line).as_bytes()).unwrap();
        std::thread::sleep(Duration::from_millis(5));
        host.tick(t).unwrap();
    }
    let mut got = Vec::new();
    probe.drain(|m| got.push(*m));
    // 10 Hz lines decimated to 2 Hz over ~4 s
    assert!((6..=9).contains(&got.len()), "{} measurements", got.len());
    for w in got.windows(2) {
        assert!(w[1].header.seq > w[0].header.seq);
        let dt = w[1].header.stamp_ns - w[0].header.stamp_ns;
        assert!((400 * MS..=600 * MS).contains(&dt), "{dt} ns between published samples");
    }
    for m in &got {
        assert_eq!(m.position_m, [4.0, 5.0, 6.0]);
        assert!((0.5..0.91).contains(&m.raw_value), "{}", m.raw_value);
    }
    let mut bad_lines = None;
    host.stages().nth(1).unwrap().counters(&mut |n, v| {
        if n == "bad_lines" {
            bad_lines = Some(v);
        }
    });
    assert!(bad_lines.is_some_and(|b| b >= 1), "junk counted: {bad_lines:?}");
}
