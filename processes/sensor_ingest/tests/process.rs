//! `demait-sensor-ingest` as a process (wall clock): vehicle states and raw samples published
//! through iceoryx2 come back as measurements; SIGTERM ends it with exit code 0.

use ipc_types::{MeasurementTopic, RawSensorTopic, VehicleStateTopic};
use runtime::ipc::{tool_node, TopicPublisher, TopicSubscriber};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const MS: u64 = 1_000_000;
const AGENT: u32 = 4;

fn wait_exit(child: &mut Child, timeout: Duration) -> Option<i32> {
    let start = Instant::now();
    loop {
        if let Ok(Some(status)) = child.try_wait() {
            return status.code();
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn measurements_come_back_and_sigterm_exits_cleanly() {
    let prefix = runtime::iox::unique_prefix("si");
    let mut child = Command::new(env!("CARGO_BIN_EXE_demait-sensor-ingest"))
        .args(["--agent", &AGENT.to_string(), "--iox-prefix", &prefix])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn demait-sensor-ingest");
    let node = tool_node("sensor_ingest_test", Some(&prefix)).unwrap();
    let mut states = TopicPublisher::<VehicleStateTopic>::new(&node, AGENT).unwrap();
    let mut raw = TopicPublisher::<RawSensorTopic>::new(&node, AGENT).unwrap();
    let mut out = TopicSubscriber::<MeasurementTopic>::new(&node, AGENT).unwrap();

    // one MOX sample every 0.5 s of sample time, from a sensor powered up long ago, until the
    // process has connected and answered; each sample after the vehicle states around it
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut received = Vec::new();
    let mut k = 1u64;
    while received.len() < 3 && Instant::now() < deadline {
        let stamp = k * 500 * MS;
        for t in [stamp - 250 * MS, stamp + 10 * MS] {
            states
                .publish(t, 0, |m| {
                    m.header.agent = AGENT;
                    m.header.stamp_ns = t;
                    m.position_m = [t as f64 * 1e-9, 2.0, 3.0];
                    m.velocity_m_s = [1.0, 0.0, 0.0];
                })
                .unwrap();
        }
        std::thread::sleep(Duration::from_millis(30));
        raw.publish(stamp + 20 * MS, 0, |m| {
            m.header.agent = AGENT;
            m.header.stamp_ns = stamp;
            m.sensor_kind = ipc_types::SensorKind::Mox.code();
            m.sensor_id = 1;
            m.sensor_clock_ns = stamp + 3600 * 1_000_000_000;
            m.raw_value = 1.25;
        })
        .unwrap();
        out.wait(Duration::from_millis(70));
        out.drain(|m| received.push(*m));
        k += 1;
    }
    assert!(received.len() >= 3, "{} measurements from the process", received.len());
    for w in received.windows(2) {
        assert!(w[1].header.seq > w[0].header.seq);
    }
    for m in &received {
        assert_eq!(m.header.agent, AGENT);
        assert_eq!(m.sensor_kind, ipc_types::SensorKind::Mox.code());
        assert_eq!(m.header.stamp_ns % (500 * MS), 0);
        // linear motion: the interpolated position is exact
        assert!((m.position_m[0] - m.header.stamp_ns as f64 * 1e-9).abs() < 1e-9);
        assert_eq!(m.raw_value, 1.25);
        assert_eq!(m.sample_rate_hz, 2.0);
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    assert_eq!(wait_exit(&mut child, Duration::from_secs(5)), Some(0), "exit code on SIGTERM");
}

/// socat's pty pair ("N PTY is /dev/pts/X" twice on its stderr).
fn pty_pair() -> (Child, String, String) {
    use std::io::BufRead;
    let mut child = Command::new("socat")
        .args(["-d", "-d", "pty,raw,echo=0", "pty,raw,echo=0"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("this test needs socat (apt-get install socat): {e}"));
    let stderr = child.stderr.take().expect("piped stderr");
    let mut paths = Vec::new();
    for line in std::io::BufReader::new(stderr).lines() {
        if let Some(p) = line.expect("socat stderr").split("PTY is ").nth(1) {
            paths.push(p.trim().to_string());
        }
        if paths.len() == 2 {
            break;
        }
    }
    assert_eq!(paths.len(), 2, "socat did not report two ptys");
    let b = paths.pop().expect("two paths");
    let a = paths.pop().expect("two paths");
    (child, a, b)
}

/// A silent sensor port is closed and reopened again and again (silence timeout 0.3 s): the
/// host stops watching each old descriptor before the stage closes it, so iceoryx2 never fails
/// to detach one (`Failed to detach ... (ENOENT)`), and SIGTERM still ends the process cleanly.
#[test]
fn reopened_serial_ports_are_detached_from_the_waitset_before_they_close() {
    let (mut socat, stage_side, _sensor_side) = pty_pair();
    let dir = std::env::temp_dir().join(format!("si_reopen_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join("serial.toml");
    let text = format!(
        "source = \"serial\"\n[mox]\nserial_port = \"{stage_side}\"\nbaud_rate = 115200\n[mps]\nenabled = false\n\
         [driver]\nsilence_timeout_s = 0.3\ninitial_retry_s = 0.05\nmax_retry_s = 0.1\n"
    );
    std::fs::write(&config, text).unwrap();
    let prefix = runtime::iox::unique_prefix("sireopen");
    let child = Command::new(env!("CARGO_BIN_EXE_demait-sensor-ingest"))
        .args(["--agent", "5", "--config", config.to_str().unwrap(), "--iox-prefix", &prefix])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn demait-sensor-ingest");
    // about 6 silences and reopens
    std::thread::sleep(Duration::from_millis(2500));
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let output = child.wait_with_output().expect("the process output");
    let _ = socat.kill();
    let _ = socat.wait();
    let _ = std::fs::remove_dir_all(&dir);
    let log = format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    assert_eq!(output.status.code(), Some(0), "exit code on SIGTERM; log:\n{log}");
    assert!(log.matches("sensor silent: reopening port").count() >= 2, "the port was reopened; log:\n{log}");
    assert!(!log.contains("Failed to detach") && !log.contains("ENOENT"), "log:\n{log}");
}

#[test]
fn an_unknown_config_key_exits_with_code_2() {
    let dir = std::env::temp_dir().join(format!("si_cfg_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.toml");
    std::fs::write(&path, "source = \"simulator\"\nbogus = 1\n").unwrap();
    let status = Command::new(env!("CARGO_BIN_EXE_demait-sensor-ingest"))
        .args(["--config", path.to_str().unwrap(), "--iox-prefix", &runtime::iox::unique_prefix("sicfg")])
        .stdin(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert_eq!(status.code(), Some(2));
    let serial_without_port = dir.join("serial.toml");
    std::fs::write(&serial_without_port, "source = \"serial\"\n").unwrap();
    let status = Command::new(env!("CARGO_BIN_EXE_demait-sensor-ingest"))
        .args(["--config", serial_without_port.to_str().unwrap(), "--iox-prefix", &runtime::iox::unique_prefix("sicfg")])
        .stdin(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert_eq!(status.code(), Some(2), "serial source without device paths is a config error");
    let _ = std::fs::remove_dir_all(&dir);
}
