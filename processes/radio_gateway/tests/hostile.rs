//! Hostile input: a million random and mutated frames; spoofed, replayed, tampered frames.

use radio_gateway::wire::{encode_frame, Authenticator, FrameError, MeasurementRecord, Record, StateRecord};
use radio_gateway::xbee::XbeeDecoder;
use radio_gateway::{bench::sample_records, Config, Gateway};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sensor_ingest::SensorKind;

const KEY: &[u8] = b"shared team key, 32 bytes long!!";
const NOW: u64 = 10_000_000_000_000;

fn receiver() -> Gateway {
    Gateway::new(Config { agent_id: 9, ..Config::default() }, KEY)
}

fn frame(auth: &Authenticator, sender: u8, counter: u64, records: &[Record]) -> Vec<u8> {
    let mut out = Vec::new();
    encode_frame(auth, sender, counter, records, 256, &mut out).unwrap();
    out
}

#[test]
fn a_million_random_and_mutated_frames_never_panic_and_never_deliver() {
    let mut rng = ChaCha8Rng::seed_from_u64(0xDE_AA17);
    let auth = Authenticator::new(KEY);
    let mut gw = receiver();
    let mut xbee = XbeeDecoder::new(300, 1_000_000);
    let mut xbee_out = Vec::new();
    let base = frame(&auth, 3, NOW >> 10, &sample_records());
    let n = 1_000_000u64;
    let mut buf = Vec::with_capacity(512);
    let mut calls = 0u64;
    for i in 0..n {
        buf.clear();
        if i % 2 == 0 {
            // random bytes of random length, half of them with a valid version byte
            let len = rng.gen_range(0..300);
            buf.extend((0..len).map(|_| rng.gen::<u8>()));
            if let (true, Some(b)) = (rng.gen_bool(0.5), buf.first_mut()) {
                *b = radio_gateway::wire::VERSION;
            }
        } else {
            // a valid frame mutated: flips, truncation, extension, record-count change
            buf.extend_from_slice(&base);
            match rng.gen_range(0..4) {
                0 => {
                    for _ in 0..rng.gen_range(1..4) {
                        let j = rng.gen_range(0..buf.len());
                        buf[j] ^= rng.gen_range(1..=255u8);
                    }
                }
                1 => buf.truncate(rng.gen_range(0..base.len())),
                2 => buf.extend((0..rng.gen_range(1..40)).map(|_| rng.gen::<u8>())),
                _ => buf[10] = rng.gen(),
            }
            if buf == base {
                continue;
            }
        }
        calls += 1;
        let r = gw.on_frame(&buf, NOW);
        assert!(r.is_err(), "frame {i} accepted");
        xbee_out.clear();
        xbee.push(&buf, i, &mut xbee_out);
    }
    let c = gw.counters();
    assert_eq!(c.frames_accepted, 0);
    assert_eq!(c.measurements_received + c.states_received + c.mle_received, 0);
    assert!(calls >= n - 1000);
    assert_eq!(c.frames_received(), calls, "every frame counted: {c:?}");
    assert!(
        c.rejected_bad_tag > 0
            && c.rejected_truncated > 0
            && c.rejected_malformed > 0
            && c.rejected_wrong_version > 0
            && c.rejected_oversized > 0
    );
}

#[test]
fn spoofed_replayed_tampered_truncated_oversized_wrong_version_are_counted() {
    let auth = Authenticator::new(KEY);
    let mut gw = receiver();
    let state = Record::State(StateRecord { stamp_ns: NOW, position_m: [1.0, 2.0, 3.0], velocity_m_s: [0.5, 0.0, 0.0] });
    let counter = NOW >> 10;
    let good = frame(&auth, 3, counter, &[state]);
    let rx = gw.on_frame(&good, NOW).unwrap();
    assert_eq!(rx.states.len(), 1);
    assert_eq!(rx.states[0].agent, 3);
    assert_eq!(rx.states[0].state, StateRecord { stamp_ns: NOW, position_m: [1.0, 2.0, 3.0], velocity_m_s: [0.5, 0.0, 0.0] });

    assert_eq!(gw.on_frame(&good, NOW), Err(FrameError::Replayed));
    let spoofed = frame(&Authenticator::new(b"attacker"), 3, counter + 1, &[state]);
    assert_eq!(gw.on_frame(&spoofed, NOW), Err(FrameError::BadTag));
    let mut tampered = frame(&auth, 3, counter + 2, &[state]);
    tampered[20] ^= 0x40; // position x
    assert_eq!(gw.on_frame(&tampered, NOW), Err(FrameError::BadTag));
    let mut sender_changed = frame(&auth, 3, counter + 3, &[state]);
    sender_changed[1] = 4;
    assert_eq!(gw.on_frame(&sender_changed, NOW), Err(FrameError::BadTag));
    let cut = frame(&auth, 3, counter + 4, &[state]);
    assert_eq!(gw.on_frame(&cut[..cut.len() - 1], NOW), Err(FrameError::Truncated));
    assert_eq!(gw.on_frame(&cut[..5], NOW), Err(FrameError::Truncated));
    assert_eq!(gw.on_frame(&vec![1u8; 300], NOW), Err(FrameError::Oversized));
    let mut v2 = cut.clone();
    v2[0] = radio_gateway::wire::VERSION + 1;
    assert_eq!(gw.on_frame(&v2, NOW), Err(FrameError::WrongVersion));
    // own frame echoed back
    let own = frame(&auth, 9, counter + 5, &[state]);
    assert_eq!(gw.on_frame(&own, NOW), Err(FrameError::OwnEcho));
    // a valid frame from an hour ago
    let old = frame(&auth, 5, (NOW - 3_600_000_000_000) >> 10, &[state]);
    assert_eq!(gw.on_frame(&old, NOW), Err(FrameError::Stale));
    // a valid later frame, then an out-of-order one inside the window: both accepted, once
    let later = frame(&auth, 3, counter + 10, &[state]);
    let inside = frame(&auth, 3, counter + 7, &[state]);
    assert!(gw.on_frame(&later, NOW).is_ok());
    assert!(gw.on_frame(&inside, NOW).is_ok());
    assert_eq!(gw.on_frame(&inside, NOW), Err(FrameError::Replayed));
    // left of the 64-frame window
    let far = frame(&auth, 3, counter + 200, &[state]);
    assert!(gw.on_frame(&far, NOW).is_ok());
    assert_eq!(gw.on_frame(&frame(&auth, 3, counter + 100, &[state]), NOW), Err(FrameError::Replayed));

    let c = gw.counters();
    assert_eq!(c.frames_accepted, 4);
    assert_eq!(c.rejected_replayed, 3);
    assert_eq!(c.rejected_bad_tag, 3);
    assert_eq!(c.rejected_truncated, 2);
    assert_eq!((c.rejected_oversized, c.rejected_wrong_version, c.rejected_own_echo, c.rejected_stale), (1, 1, 1, 1));
    assert_eq!(c.frames_received(), 16);
}

#[test]
fn budget_priorities_and_newest_first_dropping() {
    // 4000 bit/s, one frame of burst: 5 Hz state takes 3120 bit/s, 20 measurements/s would
    // need 4800 more: saturated
    let config = Config { agent_id: 1, bandwidth_bit_s: 4000.0, burst_bytes: 274, measurement_queue_capacity: 16, ..Config::default() };
    let mut gw = Gateway::new(config, KEY);
    let mut rx = receiver();
    let s = 1_000_000_000u64;
    let mut delivered_states = 0;
    let mut delivered_mle = 0;
    let mut delivered_meas = Vec::new();
    for k in 0..200u64 {
        let now = 10 * s + k * s / 20; // every 50 ms for 10 s
        let m = MeasurementRecord {
            seq: k,
            stamp_ns: now,
            flags: 1,
            sample_rate_hz: 2.0,
            sensor_kind: SensorKind::Mox,
            value: k as f64,
            raw_value: 0.0,
            position_m: [0.0; 3],
        };
        let _ = gw.push_own_measurement(m);
        gw.push_own_state(StateRecord { stamp_ns: now, position_m: [k as f64, 0.0, 0.0], velocity_m_s: [0.0; 3] }).unwrap();
        if k % 20 == 0 {
            gw.push_own_mle(radio_gateway::wire::MleRecord { stamp_ns: now, source_terms: [1.0; 8] }).unwrap();
        }
        for f in gw.poll_transmit(now) {
            let r = rx.on_frame(&f, now).unwrap();
            delivered_states += r.states.len();
            delivered_mle += r.mle_shares.len();
            delivered_meas.extend(r.measurements.iter().map(|m| m.measurement.value as u64));
        }
    }
    let c = gw.counters();
    // the budget holds: bytes + overhead ≤ burst + rate·time
    let bits = (c.bytes_sent + 18 * c.frames_sent) as f64 * 8.0;
    assert!(bits <= 274.0 * 8.0 + 4000.0 * 9.95 + 1.0, "{bits} bits");
    // state goes at its 5 Hz limit whenever due; every MLE gets through
    assert!(delivered_states >= 45, "{delivered_states} states");
    eprintln!("states {delivered_states}, mle {delivered_mle}, measurements {}, {c:?}", delivered_meas.len());
    assert!(delivered_mle >= 9, "{delivered_mle} MLE");
    // measurements: the queue filled and new ones were dropped (drop-newest), the sent ones
    // are in order and counters add up
    assert!(c.measurements_dropped_full > 0);
    assert!(delivered_meas.windows(2).all(|w| w[0] < w[1]));
    assert_eq!(c.measurements_sent as usize, delivered_meas.len());
    assert_eq!(c.measurements_sent + c.measurements_dropped_full + c.measurements_dropped_stale + gw.queued_measurements() as u64, 200);
    // every state pushed was either sent, superseded, or is the one still pending
    assert!((199..=200).contains(&(c.states_sent + c.states_superseded)));
}
