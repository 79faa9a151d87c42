//! Cross-check of the MAVLink link against pymavlink (an implementation we did not write).
//! Requires `python3` with pymavlink; FAILS (does not skip) when it is missing.

use controller::frames::{ned_euler_to_enu_quaternion, Geodetic, LocalFrame};
use controller::mavlink_link::{LinkConfig, MavlinkLink, OffboardPhase, Setpoint, SetpointMode};
use std::process::Command;

const MS: u64 = 1_000_000;

#[test]
fn pymavlink_decodes_our_stream_and_we_decode_its_telemetry() {
    let probe = Command::new("python3").args(["-c", "import pymavlink"]).output();
    match probe {
        Ok(out) if out.status.success() => {}
        Ok(out) => {
            panic!("pymavlink is not installed for python3: run `pip install pymavlink` ({})", String::from_utf8_lossy(&out.stderr).trim())
        }
        Err(error) => panic!("python3 not found ({error}); install Python 3 and `pip install pymavlink`"),
    }

    // 2 s of rate set-points at 50 Hz: 2 heartbeats, 100 set-points, one DO_SET_MODE after 1.5 s.
    let config = LinkConfig::default();
    let mut link = MavlinkLink::new(config.clone(), 0).unwrap();
    let setpoint = Setpoint::RateThrust { body_rates_rad_s: [0.25, 0.5, -0.75], thrust_normalized: 0.625, attitude: [1.0, 0.0, 0.0, 0.0] };
    let mut bytes = Vec::new();
    for step in 0..100u64 {
        link.set_setpoint(Some(setpoint));
        bytes.extend(link.poll_outgoing(step * 20 * MS));
    }
    assert_eq!(link.phase(), OffboardPhase::RequestingOffboard);
    // One position target from a second link in the configured position mode (no heartbeat yet
    // sent by it is avoided by polling it once first and discarding).
    let mut position_link = MavlinkLink::new(LinkConfig { setpoint_mode: SetpointMode::PositionTarget, ..config.clone() }, 0).unwrap();
    position_link.set_setpoint(Some(Setpoint::Position {
        position: [1.5, 2.5, 10.0],
        velocity: [0.5, -0.25, 1.0],
        acceleration: [0.125, 0.0, -0.5],
        yaw_rad: 0.0,
    }));
    let position_bytes = position_link.poll_outgoing(0);
    // Drop its heartbeat (first frame: 10 + 9 + 2 bytes) so the heartbeat count stays that of `link`.
    let heartbeat_length = 10 + usize::from(position_bytes[1]) + 2;
    bytes.extend(&position_bytes[heartbeat_length..]);

    let directory = std::env::temp_dir().join(format!("controller-pymavlink-{}", std::process::id()));
    std::fs::create_dir_all(&directory).unwrap();
    let controller_path = directory.join("controller.bin");
    let expected_path = directory.join("expected.json");
    let telemetry_path = directory.join("telemetry.bin");
    std::fs::write(&controller_path, &bytes).unwrap();
    let telemetry = serde_json::json!({
        "attitude_rpy": [0.1, -0.2, 1.0],
        "rates_frd": [0.01, 0.02, 0.03],
        "lat_e7": 407_658_000, "lon_e7": -1_118_409_000, "alt_mm": 1_410_000,
        "velocity_ned_cm_s": [100, 200, -50],
    });
    let expected = serde_json::json!({
        "system_id": 1, "component_id": 191,
        "heartbeats": 2, "attitude_targets": 100,
        // FLU → FRD: y and z rates flip.
        "attitude_target": { "body_roll_rate": 0.25, "body_pitch_rate": -0.5, "body_yaw_rate": 0.75, "thrust": 0.625 },
        // ENU → NED.
        "position_target": { "x": 2.5, "y": 1.5, "z": -10.0, "vx": -0.25, "vy": 0.5, "vz": -1.0, "afx": 0.0, "afy": 0.125, "afz": 0.5 },
        "telemetry": telemetry,
    });
    std::fs::write(&expected_path, serde_json::to_vec(&expected).unwrap()).unwrap();

    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/pymavlink_check.py");
    let output = Command::new("python3").arg(script).arg(&controller_path).arg(&expected_path).arg(&telemetry_path).output().unwrap();
    assert!(
        output.status.success(),
        "pymavlink check failed (if pymavlink is missing: pip install pymavlink):\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );

    // Our decoder reads pymavlink's telemetry, skipping garbage, a corrupt frame and a bad enum.
    let telemetry_bytes = std::fs::read(&telemetry_path).unwrap();
    let reply = link.feed(2000 * MS, &telemetry_bytes);
    let counters = link.counters();
    assert_eq!(counters.parse_errors, 1, "{counters:?}");
    assert!(counters.crc_errors >= 1, "{counters:?}");
    let state = link.vehicle_state().expect("position and attitude decoded");
    let frame = LocalFrame::new(&config.origin);
    let enu = frame.geodetic_to_enu(&Geodetic { latitude_deg: 40.7658, longitude_deg: -111.8409, height_m: 1410.0 });
    for k in 0..3 {
        assert!((state.position_m[k] - enu[k]).abs() < 1e-6, "{:?} vs {enu:?}", state.position_m);
    }
    assert_eq!(state.velocity_m_s, [2.0, 1.0, 0.5]);
    let q = ned_euler_to_enu_quaternion(0.1f32 as f64, -0.2f32 as f64, 1.0f32 as f64);
    let dot: f64 = (0..4).map(|k| q[k] * state.attitude[k]).sum();
    assert!((dot.abs() - 1.0).abs() < 1e-9);
    assert!((state.body_rates_rad_s[1] + 0.02).abs() < 1e-6);
    assert!(state.armed && state.offboard);
    // The OFFBOARD ack moved the sequence on: the arm command goes out at once.
    assert_eq!(link.phase(), OffboardPhase::Arming);
    assert!(!reply.is_empty());
    std::fs::remove_dir_all(&directory).ok();
}
