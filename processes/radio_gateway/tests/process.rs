//! `demait-radio-gateway` as a process (wall clock, UDP link on loopback): its own
//! measurements and state go out as authenticated frames that a teammate's gateway accepts,
//! a teammate's frames come back as team messages with the teammate's id and sequence numbers,
//! and SIGTERM ends it with exit code 0.

use ipc_types::{MeasurementTopic, NeighborStateTopic, TeamMeasurementTopic, VehicleStateTopic, MEASUREMENT_COMPENSATED};
use radio_gateway::stage::parse_team_key;
use radio_gateway::wire::{MeasurementRecord, StateRecord, FLAG_COMPENSATED};
use radio_gateway::{Config, Gateway};
use runtime::ipc::{tool_node, TopicPublisher, TopicSubscriber};
use sensor_ingest::SensorKind;
use std::net::UdpSocket;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const AGENT: u32 = 0;
const TEAMMATE: u8 = 1;
const KEY_HEX: &str = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";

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

fn free_udp_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn frames_flow_both_ways_and_sigterm_exits_cleanly() {
    let key = parse_team_key(KEY_HEX).unwrap();
    let teammate_socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    teammate_socket.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let teammate_addr = teammate_socket.local_addr().unwrap();
    let gateway_port = free_udp_port();
    let dir = std::env::temp_dir().join(format!("rg_proc_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join("radio.toml");
    std::fs::write(
        &config,
        format!(
            "team_key_hex = \"{KEY_HEX}\"\n[gateway]\nstate_min_interval_s = 0.1\n[link]\nkind = \"udp\"\nlocal = \"127.0.0.1:{gateway_port}\"\npeers = [\"{teammate_addr}\"]\n"
        ),
    )
    .unwrap();
    // one mission epoch for the process and this test, so frame counters agree in time
    let epoch = runtime::monotonic_ns();
    let now = || runtime::monotonic_ns() - epoch;
    let prefix = runtime::iox::unique_prefix("rg");
    let mut child = Command::new(env!("CARGO_BIN_EXE_demait-radio-gateway"))
        .args(["--agent", &AGENT.to_string(), "--iox-prefix", &prefix, "--config", config.to_str().unwrap()])
        .args(["--epoch-origin-ns", &epoch.to_string()])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn demait-radio-gateway");
    let node = tool_node("radio_gateway_test", Some(&prefix)).unwrap();
    let mut own_state = TopicPublisher::<VehicleStateTopic>::new(&node, AGENT).unwrap();
    let mut own_measurement = TopicPublisher::<MeasurementTopic>::new(&node, AGENT).unwrap();
    let mut team = TopicSubscriber::<TeamMeasurementTopic>::new(&node, AGENT).unwrap();
    let mut neighbours = TopicSubscriber::<NeighborStateTopic>::new(&node, AGENT).unwrap();
    let mut teammate = Gateway::new(Config { agent_id: TEAMMATE, ..Config::default() }, &key);

    let deadline = Instant::now() + Duration::from_secs(20);
    let (mut out_measurements, mut out_states) = (Vec::new(), 0usize);
    let (mut team_in, mut neighbours_in) = (Vec::new(), 0usize);
    let mut k = 0u64;
    let mut buffer = [0u8; 2048];
    while (out_measurements.len() < 3 || out_states < 3 || team_in.len() < 3 || neighbours_in < 3) && Instant::now() < deadline {
        k += 1;
        let t = now();
        own_state
            .publish(t, 0, |m| {
                m.header.agent = AGENT;
                m.header.stamp_ns = t;
                m.position_m = [1.0, 2.0, 3.0];
            })
            .unwrap();
        own_measurement
            .publish(t, 0, |m| {
                m.header.agent = AGENT;
                m.header.seq = 1000 + k;
                m.header.stamp_ns = t;
                m.sensor_kind = ipc_types::SensorKind::Mox.code();
                m.flags = MEASUREMENT_COMPENSATED;
                m.value = 0.5;
                m.raw_value = 0.25;
                m.sample_rate_hz = 2.0;
            })
            .unwrap();
        // the teammate's side: what the process sent, and a frame of its own
        while let Ok((n, _)) = teammate_socket.recv_from(&mut buffer) {
            if let Ok(rx) = teammate.on_frame(&buffer[..n], now()) {
                out_measurements.extend(rx.measurements.iter().map(|m| (m.agent, m.measurement.seq)));
                out_states += rx.states.len();
            }
        }
        let t = now();
        teammate.push_own_state(StateRecord { stamp_ns: t, position_m: [7.0, 8.0, 9.0], velocity_m_s: [0.5, 0.0, 0.0] }).unwrap();
        teammate
            .push_own_measurement(MeasurementRecord {
                seq: 5000 + k,
                stamp_ns: t,
                sensor_kind: SensorKind::Mps,
                flags: FLAG_COMPENSATED,
                sample_rate_hz: 0.5,
                value: 4.0,
                raw_value: 3.0,
                position_m: [7.0, 8.0, 9.0],
            })
            .unwrap();
        for frame in teammate.poll_transmit(t) {
            teammate_socket.send_to(&frame, ("127.0.0.1", gateway_port)).unwrap();
        }
        team.drain(|m| team_in.push(*m));
        neighbours.drain(|m| {
            assert_eq!(m.header.agent, u32::from(TEAMMATE));
            assert_eq!(m.position_m, [7.0, 8.0, 9.0]);
            neighbours_in += 1;
        });
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        out_measurements.len() >= 3 && out_states >= 3,
        "process → teammate: {} measurements, {out_states} states",
        out_measurements.len()
    );
    assert!(out_measurements.iter().all(|&(agent, seq)| agent == AGENT as u8 && seq > 1000), "sender id and own seq on the wire");
    assert!(team_in.len() >= 3 && neighbours_in >= 3, "teammate → process: {} measurements, {neighbours_in} states", team_in.len());
    for m in &team_in {
        assert_eq!(m.header.agent, u32::from(TEAMMATE));
        assert!(m.header.seq > 5000, "the teammate's seq");
        assert_eq!((m.sensor_kind, m.flags, m.value, m.raw_value, m.sample_rate_hz), (2, MEASUREMENT_COMPENSATED, 4.0, 3.0, 0.5));
    }
    // a frame under another key is rejected and delivers nothing
    let mut spoofer = Gateway::new(Config { agent_id: 2, ..Config::default() }, b"not the team key, 32 bytes long!");
    spoofer.push_own_state(StateRecord { stamp_ns: now(), position_m: [0.0; 3], velocity_m_s: [0.0; 3] }).unwrap();
    for frame in spoofer.poll_transmit(now()) {
        teammate_socket.send_to(&frame, ("127.0.0.1", gateway_port)).unwrap();
    }
    std::thread::sleep(Duration::from_millis(200));
    neighbours.drain(|m| assert_ne!(m.header.agent, 2, "spoofed state delivered"));

    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    assert_eq!(wait_exit(&mut child, Duration::from_secs(5)), Some(0), "exit code on SIGTERM");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_team_key_exits_with_code_2() {
    let dir = std::env::temp_dir().join(format!("rg_cfg_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.toml");
    std::fs::write(&path, "team_key_hex = \"abc\"\n[link]\nkind = \"udp\"\nlocal = \"127.0.0.1:0\"\npeers = []\n").unwrap();
    let status = Command::new(env!("CARGO_BIN_EXE_demait-radio-gateway"))
        .args(["--config", path.to_str().unwrap(), "--iox-prefix", &runtime::iox::unique_prefix("rgcfg")])
        .stdin(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert_eq!(status.code(), Some(2));
    let _ = std::fs::remove_dir_all(&dir);
}
