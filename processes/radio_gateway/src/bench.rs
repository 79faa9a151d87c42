//! Measured figures: frames per second through encode + authenticate + XBee framing and back,
//! and (from `sensor_ingest`) the compensation filter's cost per sample.

use crate::wire::{decode_frame, encode_frame, Authenticator, MeasurementRecord, MleRecord, Record, StateRecord};
use crate::xbee::{encode_transmit_request, XbeeDecoder, XbeeFrame};
use sensor_ingest::SensorKind;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// A representative full frame: state + MLE + 2 measurements (219 bytes; a third would exceed
/// the 256-byte MTU since wire version 2).
pub fn sample_records() -> Vec<Record> {
    let mut r = vec![
        Record::State(StateRecord { stamp_ns: 1_000_000_000, position_m: [12.5, -3.25, 4.0], velocity_m_s: [1.5, 0.25, 0.0] }),
        Record::Mle(MleRecord { stamp_ns: 999_000_000, source_terms: [25.0, 25.0, 2.5, 500.0, 2.0, 4.71, 0.35, 0.75] }),
    ];
    for k in 0..2u64 {
        r.push(Record::Measurement(MeasurementRecord {
            seq: 90 + k * 50,
            stamp_ns: 900_000_000 + k * 500_000_000,
            flags: crate::wire::FLAG_COMPENSATED,
            sample_rate_hz: 2.0,
            sensor_kind: SensorKind::Mox,
            value: 3.5 + k as f64,
            raw_value: 2.0,
            position_m: [12.0, -3.0, 4.0],
        }));
    }
    r
}

/// Median frames/s of encode + HMAC + XBee escape/frame (`frames` per run).
pub fn encode_frames_per_s(records: &[Record], frames: usize, repetitions: usize) -> f64 {
    let auth = Authenticator::new(&[7u8; 32]);
    let mut wire = Vec::with_capacity(256);
    let mut serial = Vec::with_capacity(600);
    let mut runs = Vec::new();
    for _ in 0..repetitions {
        let start = Instant::now();
        for k in 0..frames {
            let _ = encode_frame(&auth, 1, k as u64, std::hint::black_box(records), 256, &mut wire);
            serial.clear();
            let _ = encode_transmit_request(1, &wire, &mut serial);
            std::hint::black_box(&serial);
        }
        runs.push(frames as f64 / start.elapsed().as_secs_f64());
    }
    median(runs)
}

/// Median frames/s of XBee deframe + HMAC verify + decode.
pub fn decode_frames_per_s(records: &[Record], frames: usize, repetitions: usize) -> f64 {
    let auth = Authenticator::new(&[7u8; 32]);
    let mut wire = Vec::new();
    let mut stream = Vec::new();
    for k in 0..frames {
        let _ = encode_frame(&auth, 1, k as u64, records, 256, &mut wire);
        let _ = encode_transmit_request(1, &wire, &mut stream);
    }
    let mut runs = Vec::new();
    let mut out: Vec<XbeeFrame> = Vec::with_capacity(frames);
    for _ in 0..repetitions {
        let mut d = XbeeDecoder::new(300, u64::MAX);
        out.clear();
        let start = Instant::now();
        d.push(std::hint::black_box(&stream), 0, &mut out);
        let mut ok = 0usize;
        for f in &out {
            if let XbeeFrame::TransmitRequest { rf_data, .. } = f {
                ok += usize::from(decode_frame(&auth, rf_data, 256).is_ok());
            }
        }
        std::hint::black_box(ok);
        runs.push(frames as f64 / start.elapsed().as_secs_f64());
    }
    median(runs)
}

/// The figures as JSON (`quick`: fewer repetitions).
pub fn bench_json(quick: bool) -> serde_json::Value {
    let (frames, reps) = if quick { (20_000, 5) } else { (200_000, 11) };
    let full = sample_records();
    let small = vec![full[0]];
    serde_json::json!({
        "encode_auth_frame.full_219B.median_frames_per_s": encode_frames_per_s(&full, frames, reps),
        "deframe_verify_decode.full_219B.median_frames_per_s": decode_frames_per_s(&full, frames, reps),
        "encode_auth_frame.state_60B.median_frames_per_s": encode_frames_per_s(&small, frames, reps),
        "deframe_verify_decode.state_60B.median_frames_per_s": decode_frames_per_s(&small, frames, reps),
        "compensation.median_ns_per_sample": sensor_ingest::bench::compensation_ns_per_sample(100_000, reps),
        "sensor_line_decode.median_ns_per_line": sensor_ingest::bench::line_decode_ns_per_line(20_000, reps),
        "conditions": "one thread, std::time::Instant, median over repetitions; HMAC-SHA-256 via sha2 (SHA-NI when the CPU has it)",
    })
}
