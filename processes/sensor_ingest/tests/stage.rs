//! The stage end to end: serial lines in, measurements out; warm-up, decimation, rejections.

use sensor_ingest::protocol::{encode_line, LineDecoder, SensorLine, STATUS_FAULT};
use sensor_ingest::{Config, SampleRejected, SensorIngest, SensorKind};

const S: u64 = 1_000_000_000;

fn stage() -> SensorIngest {
    // a history long enough to cover the whole test
    let mut s = SensorIngest::new(&Config { pose_history_capacity: 30_000, ..Config::default() }).unwrap();
    // robot flying east at 2 m/s, states at 50 Hz for 400 s
    for k in 0..=20_000u64 {
        let t = k as f64 * 0.02;
        let _ = s.push_vehicle_state(k * 20_000_000, [2.0 * t, 5.0, 3.0], [2.0, 0.0, 0.0]);
    }
    s
}

#[test]
fn mox_waits_for_warm_up_then_publishes_at_2_hz_with_position() {
    let mut s = SensorIngest::new(&Config::default()).unwrap();
    let mut published = Vec::new();
    let mut decoder = LineDecoder::new();
    let mut lines = Vec::new();
    // sensor powered up at mission t = 0 (clock 0), emits at 10 Hz; received 5 ms later
    for k in 0..4000u64 {
        let host = k * 100_000_000 + 5_000_000;
        let t = host as f64 * 1e-9;
        let _ = s.push_vehicle_state(host, [2.0 * t, 0.0, 0.0], [2.0, 0.0, 0.0]);
        let line = SensorLine { sensor_id: 1, sensor_clock_ms: k * 100, raw_value: 0.5, status: 0 };
        lines.clear();
        decoder.push(encode_line(&line).as_bytes(), &mut lines);
        for l in &lines {
            if let Ok(m) = s.on_line(l, host) {
                published.push(m);
            }
        }
    }
    let first = published.first().unwrap();
    assert!(first.stamp_ns >= 300 * S, "nothing before the 5-minute warm-up");
    assert!(first.stamp_ns < 300 * S + S);
    assert_eq!(first.sensor_kind, SensorKind::Mox);
    assert!((first.position_m[0] - 2.0 * first.stamp_ns as f64 * 1e-9).abs() < 1e-6);
    // 100 s after warm-up at 2 Hz
    let n = published.len();
    assert!((195..=201).contains(&n), "{n} published");
    let c = s.counters();
    assert_eq!(c.warming_up, 3000);
    assert_eq!(c.published as usize, n);
    assert_eq!(c.published + c.decimated + c.warming_up, 4000);
}

#[test]
fn bad_samples_are_counted_never_published() {
    let mut s = stage();
    let good = |clock| SensorLine { sensor_id: 2, sensor_clock_ms: clock, raw_value: 1.0, status: 0 };
    assert!(s.on_line(&good(100_000), 100 * S).is_ok());
    assert_eq!(s.on_line(&SensorLine { sensor_id: 9, ..good(102_000) }, 102 * S), Err(SampleRejected::UnknownSensor));
    assert_eq!(s.on_line(&SensorLine { status: STATUS_FAULT, ..good(102_000) }, 102 * S), Err(SampleRejected::SensorFault));
    assert_eq!(s.on_line(&SensorLine { raw_value: 5e6, ..good(102_000) }, 102 * S), Err(SampleRejected::OutOfRange));
    assert_eq!(s.on_raw_sample(SensorKind::Mps, 103 * S, f64::NAN), Err(SampleRejected::NonFinite));
    assert_eq!(s.on_raw_sample(SensorKind::Mps, 50 * S, 1.0), Err(SampleRejected::OutOfOrder));
    // beyond the pose history (extrapolation limit 0.2 s after the last state at 400 s)
    assert_eq!(s.on_raw_sample(SensorKind::Mps, 401 * S, 1.0), Err(SampleRejected::NoPosition));
    let c = s.counters();
    assert_eq!(
        (c.published, c.unknown_sensor, c.sensor_fault, c.out_of_range, c.non_finite, c.out_of_order, c.no_position),
        (1, 1, 1, 1, 1, 1, 1)
    );
}

/// The calibration's physical range: a reading far below clean air (−5 encounters per sample,
/// 100 noise σ) is a fault and rejected; the compensation's undershoot below zero after a fast
/// fall is zero concentration, published as 0 and counted.
#[test]
fn a_reading_far_below_zero_is_rejected_and_an_undershoot_is_published_as_zero() {
    let mut s = stage();
    assert_eq!(s.on_stamped_sample(SensorKind::Mps, 100 * S, 1000 * S, -5.0, 0), Err(SampleRejected::OutOfRange));
    assert_eq!(s.counters().out_of_range, 1);
    assert_eq!(s.counters().published, 0);
    // MOX past its warm-up: 3 encounters per sample for 20 s, then a drop to 0 faster than the
    // sensor's 30 s recovery allows
    let mut published = Vec::new();
    for k in 0..120u64 {
        let stamp = 150 * S + k * S / 2;
        let reading = if k < 40 { 3.0 } else { 0.0 };
        if let Ok(m) = s.on_stamped_sample(SensorKind::Mox, stamp, 1000 * S + k * S / 2, reading, 0) {
            published.push(m);
        }
    }
    assert_eq!(published.len(), 120);
    assert!(published.iter().all(|m| m.concentration >= 0.0 && m.concentration_uncompensated >= 0.0));
    let clamped = published.iter().filter(|m| m.concentration == 0.0).count() as u64;
    assert!(clamped > 0, "the undershoot after the fall reaches zero");
    assert_eq!(s.counters().clamped_to_zero, clamped);
}

#[test]
fn sensor_restart_restarts_warm_up() {
    let mut s = stage();
    let line = |clock| SensorLine { sensor_id: 1, sensor_clock_ms: clock, raw_value: 1.0, status: 0 };
    assert!(s.on_line(&line(310_000), 10 * S).is_ok());
    // the sensor rebooted: its clock starts again from 1 s
    assert_eq!(s.on_line(&line(1_000), 20 * S), Err(SampleRejected::WarmingUp));
    assert_eq!(s.counters().sensor_restarts, 1);
    assert!(s.on_line(&line(301_000), 320 * S).is_ok());
}

#[test]
fn config_round_trips_through_toml_and_rejects_unknown_fields() {
    let text = toml::to_string(&Config::default()).unwrap();
    let back: Config = toml::from_str(&text).unwrap();
    assert_eq!(back, Config::default());
    assert!(toml::from_str::<Config>("bogus = 1").is_err());
    let partial: Config = toml::from_str("[mox]\nsample_rate_hz = 4.0").unwrap();
    assert_eq!(partial.mox.sample_rate_hz, 4.0);
    assert_eq!(partial.mox.warm_up_s, 300.0);
    let bad =
        Config { mps: sensor_ingest::SensorConfig { sample_rate_hz: 0.0, ..sensor_ingest::SensorConfig::mps() }, ..Config::default() };
    assert!(SensorIngest::new(&bad).is_err());
}
