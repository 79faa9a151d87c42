//! Serial end to end: two gateways through XBee API-mode-2 framing over a pseudo-terminal pair
//! made by `socat -d -d pty,raw,echo=0 pty,raw,echo=0`.

mod common;
use common::pty_pair;
use radio_gateway::link::{open_serial, Link, XbeeLink};
use radio_gateway::wire::{MeasurementRecord, StateRecord};
use radio_gateway::{Config, Gateway};
use sensor_ingest::SensorKind;
use std::time::{Duration, Instant};

#[test]
fn two_gateways_over_a_pty_pair() {
    let (_socat, path_a, path_b) = pty_pair();
    let mut link_a = XbeeLink::new(open_serial(&path_a, 115_200).expect("open pty a"), 256, 50_000_000);
    let mut link_b = XbeeLink::new(open_serial(&path_b, 115_200).expect("open pty b"), 256, 50_000_000);
    let key = b"pty test key";
    let mut ga = Gateway::new(Config { agent_id: 1, ..Config::default() }, key);
    let mut gb = Gateway::new(Config { agent_id: 2, ..Config::default() }, key);
    let s = 1_000_000_000u64;
    let mut received = Vec::new();
    let start = Instant::now();
    let mut now = 5 * s;
    let mut sent = 0;
    for k in 0..20u64 {
        now += s / 4;
        // a position with bytes that need escaping in its f32 encoding
        ga.push_own_state(StateRecord {
            stamp_ns: now,
            position_m: [f64::from(f32::from_le_bytes([0x7E, 0x7D, 0x11, 0x13])), k as f64, 2.0],
            velocity_m_s: [0.0; 3],
        })
        .unwrap();
        ga.push_own_measurement(MeasurementRecord {
            seq: k,
            stamp_ns: now,
            flags: 1,
            sample_rate_hz: 0.5,
            sensor_kind: SensorKind::Mps,
            value: k as f64,
            raw_value: 1.0,
            position_m: [0.0; 3],
        })
        .unwrap();
        for f in ga.poll_transmit(now) {
            link_a.send(&f).unwrap();
            sent += 1;
        }
        let deadline = Instant::now() + Duration::from_millis(500);
        while received.len() < sent && Instant::now() < deadline {
            if let Some(d) = link_b.try_receive(now).unwrap() {
                received.push(gb.on_frame(&d, now).expect("frame accepted"));
            }
        }
    }
    assert!(start.elapsed() < Duration::from_secs(10));
    assert_eq!(received.len(), sent, "all frames crossed the pty");
    let states: Vec<_> = received.iter().flat_map(|r| r.states.iter()).collect();
    let meas: Vec<_> = received.iter().flat_map(|r| r.measurements.iter()).collect();
    assert_eq!(meas.len(), 20);
    assert!(states.len() >= 19);
    assert_eq!(states[0].state.position_m[0], f64::from(f32::from_le_bytes([0x7E, 0x7D, 0x11, 0x13])));
    assert_eq!(link_b.decoder_counters().checksum_errors, 0);
    assert_eq!(gb.counters().frames_rejected(), 0);
}
