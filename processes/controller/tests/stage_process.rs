//! `demait-controller` as a process in wall-clock mode: MAVLink over UDP on 127.0.0.1 to an
//! emulated PX4 (`sim::autopilot`) played by this test, a trajectory published over iceoryx2,
//! `VehicleState` received over iceoryx2, then SIGTERM → exit 0.

use ipc_types::{TrajectoryTopic, VehicleStateTopic};
use rand_chacha::rand_core::SeedableRng;
use runtime::ipc::{tool_node, TopicPublisher, TopicSubscriber};
use sim::autopilot::{Autopilot, AutopilotConfig, FlightMode};
use sim::quadrotor::{Quadrotor, QuadrotorParams};
use std::net::UdpSocket;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const AGENT: u32 = 1;
const TARGET_M: [f64; 3] = [1.0, -1.0, 3.0];

fn free_udp_port() -> u16 {
    let socket = UdpSocket::bind("127.0.0.1:0").expect("bind");
    socket.local_addr().expect("addr").port()
}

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

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

#[test]
fn process_flies_toward_the_published_target_over_udp_and_exits_cleanly_on_sigterm() {
    let origin_ns = runtime::monotonic_ns();
    let now_ns = || runtime::monotonic_ns().saturating_sub(origin_ns);

    // Our autopilot end of the UDP link, and the controller's port.
    let autopilot_socket = UdpSocket::bind("127.0.0.1:0").expect("bind autopilot socket");
    autopilot_socket.set_nonblocking(true).expect("nonblocking");
    let autopilot_address = autopilot_socket.local_addr().expect("addr");
    let controller_port = free_udp_port();
    let directory = std::env::temp_dir().join(format!("controller-stage-process-{}", std::process::id()));
    std::fs::create_dir_all(&directory).expect("temp dir");
    let config_path = directory.join("controller.toml");
    std::fs::write(
        &config_path,
        format!("[transport]\nkind = \"udp\"\nudp_local_address = \"127.0.0.1:{controller_port}\"\nudp_autopilot_address = \"{autopilot_address}\"\n"),
    )
    .expect("write config");

    let prefix = runtime::iox::unique_prefix("ctl");
    let mut child = Command::new(env!("CARGO_BIN_EXE_demait-controller"))
        .args(["--agent", &AGENT.to_string(), "--iox-prefix", &prefix, "--epoch-origin-ns", &origin_ns.to_string()])
        .arg("--config")
        .arg(&config_path)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn demait-controller");

    let node = tool_node("controller_process_test", Some(&prefix)).expect("node");
    let mut trajectory_out = TopicPublisher::<TrajectoryTopic>::new(&node, AGENT).expect("publisher");
    let mut vehicle_states = TopicSubscriber::<VehicleStateTopic>::new(&node, AGENT).expect("subscriber");

    let config = AutopilotConfig {
        system_id: (AGENT + 1) as u8,
        navigation_error_horizontal_std_m: 0.0,
        navigation_error_vertical_std_m: 0.0,
        ..AutopilotConfig::default()
    };
    let mut autopilot =
        Autopilot::new(config, Quadrotor::new(QuadrotorParams::default(), [0.0, 0.0, 0.0]), rand_chacha::ChaCha8Rng::seed_from_u64(1));
    let controller_address = format!("127.0.0.1:{controller_port}");
    let initial_distance = distance(autopilot.estimated_position_m(), TARGET_M);

    let mut buffer = [0u8; 2048];
    let mut next_trajectory_ns = 0;
    let mut seq = 0;
    let (mut states, mut last_state_position, mut last_state_stamp) = (0usize, [f64::NAN; 3], 0u64);
    let (mut armed_and_offboard_reported, mut min_distance) = (false, f64::INFINITY);
    let deadline = Instant::now() + Duration::from_secs(12);
    while Instant::now() < deadline {
        let t = now_ns();
        // Physics and telemetry up to now, out over UDP (errors before the controller binds are fine).
        autopilot.step_to(t);
        let telemetry = autopilot.poll_outgoing(t);
        if !telemetry.is_empty() {
            let _ = autopilot_socket.send_to(&telemetry, &controller_address);
        }
        while let Ok((n, _)) = autopilot_socket.recv_from(&mut buffer) {
            autopilot.feed(&buffer[..n], now_ns());
        }
        if t >= next_trajectory_ns {
            next_trajectory_ns = t + 500_000_000;
            seq += 1;
            trajectory_out
                .publish(t, 0, |m| {
                    m.header.agent = AGENT;
                    m.header.seq = seq;
                    m.header.stamp_ns = t;
                    m.header.origin_ns = t;
                    m.start_ns = 0;
                    m.segment_count = 1;
                    m.coefficient_count = 1;
                    m.durations_s[0] = 1.0;
                    for (axis, value) in TARGET_M.iter().enumerate() {
                        m.coefficients[0][axis][0] = *value;
                    }
                })
                .expect("publish trajectory");
        }
        vehicle_states.drain(|m| {
            states += 1;
            assert_eq!(m.header.agent, AGENT);
            assert!(m.header.stamp_ns >= last_state_stamp, "stamps go back");
            last_state_stamp = m.header.stamp_ns;
            last_state_position = m.position_m;
            armed_and_offboard_reported |= m.armed == 1 && m.offboard == 1;
        });
        min_distance = min_distance.min(distance(autopilot.estimated_position_m(), TARGET_M));
        if armed_and_offboard_reported && distance(autopilot.estimated_position_m(), TARGET_M) < 0.3 && states > 100 {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let position = autopilot.estimated_position_m();
    let final_distance = distance(position, TARGET_M);
    eprintln!(
        "{states} vehicle states; distance {initial_distance:.2} m → {final_distance:.3} m (min {min_distance:.3}); {:?}",
        autopilot.counters()
    );
    let exit = {
        // SAFETY: sending a signal to our own child.
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        wait_exit(&mut child, Duration::from_secs(5))
    };
    let _ = std::fs::remove_dir_all(&directory);

    assert_eq!(autopilot.mode(), FlightMode::Offboard, "the offboard sequence did not complete over UDP");
    assert!(autopilot.armed());
    assert!(armed_and_offboard_reported, "VehicleState never reported armed + offboard");
    assert!(states > 100, "only {states} VehicleState messages");
    // The last VehicleState is close to the autopilot's reported position (telemetry in flight
    // lags by at most one GPS period at ≤ 3.5 m/s).
    assert!(distance(last_state_position, position) < 0.5, "{last_state_position:?} vs {position:?}");
    // Moved toward the target: within 0.3 m of it (from 3.3 m) on a wall-clock loop.
    assert!(final_distance < 0.3, "final distance {final_distance} m (initial {initial_distance} m)");
    assert_eq!(exit, Some(0), "demait-controller did not exit 0 on SIGTERM");
}

#[test]
fn invalid_config_exits_with_code_2() {
    let directory = std::env::temp_dir().join(format!("controller-stage-badconfig-{}", std::process::id()));
    std::fs::create_dir_all(&directory).expect("temp dir");
    let cases = [
        ("unknown_key.toml", "[transport]\nbogus = 1\n".to_string()),
        ("bad_control.toml", "[control]\nmass_kg = 0.0\n[transport]\nudp_local_address = \"127.0.0.1:0\"\n".to_string()),
        ("bad_address.toml", "[transport]\nudp_local_address = \"127.0.0.1:0\"\nudp_autopilot_address = \"nowhere\"\n".to_string()),
    ];
    for (name, text) in cases {
        let path = directory.join(name);
        std::fs::write(&path, text).expect("write config");
        let prefix = runtime::iox::unique_prefix("ctlbad");
        let mut child = Command::new(env!("CARGO_BIN_EXE_demait-controller"))
            .args(["--iox-prefix", &prefix])
            .arg("--config")
            .arg(&path)
            .env("RUST_LOG", "off")
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn demait-controller");
        assert_eq!(wait_exit(&mut child, Duration::from_secs(5)), Some(2), "{name}");
    }
    let _ = std::fs::remove_dir_all(&directory);
}
