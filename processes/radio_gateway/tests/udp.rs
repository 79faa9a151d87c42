//! Two gateways over UDP on 127.0.0.1, without and with 50 % random loss.

use radio_gateway::link::{Link, UdpLink};
use radio_gateway::wire::{MeasurementRecord, MleRecord, StateRecord};
use radio_gateway::{Config, Gateway};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sensor_ingest::SensorKind;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

const KEY: &[u8] = b"team key for the loopback test!!";
const S: u64 = 1_000_000_000;

struct Totals {
    sent_frames: u64,
    lost_frames: u64,
    delivered_frames: u64,
    states: u64,
    measurements: u64,
    mle: u64,
}

fn run(loss: f64, seed: u64) -> (Totals, Gateway, Gateway) {
    let any: SocketAddr = "127.0.0.1:0".parse().unwrap();
    let mut a = UdpLink::unicast(any, vec![]).unwrap();
    let mut b = UdpLink::unicast(any, vec![]).unwrap();
    let (pa, pb) = (a.local_addr().unwrap(), b.local_addr().unwrap());
    a = {
        drop(a);
        UdpLink::unicast(pa, vec![pb]).unwrap()
    };
    b = {
        drop(b);
        UdpLink::unicast(pb, vec![pa]).unwrap()
    };
    let mut ga = Gateway::new(Config { agent_id: 1, ..Config::default() }, KEY);
    let mut gb = Gateway::new(Config { agent_id: 2, ..Config::default() }, KEY);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut t = Totals { sent_frames: 0, lost_frames: 0, delivered_frames: 0, states: 0, measurements: 0, mle: 0 };
    // 20 simulated seconds in 50 ms steps with irregular jitter: no fixed rate anywhere
    let mut now = 10 * S;
    for k in 0..400u64 {
        now += 50_000_000 + rng.gen_range(0..20_000_000);
        for (id, g) in [(1u8, &mut ga), (2u8, &mut gb)] {
            let x = k as f64 * 0.1 + f64::from(id);
            g.push_own_state(StateRecord { stamp_ns: now, position_m: [x, 0.0, 5.0], velocity_m_s: [2.0, 0.0, 0.0] }).unwrap();
            if k % 5 == 0 {
                let m = MeasurementRecord {
                    seq: now / 10_000_000,
                    stamp_ns: now,
                    flags: 1,
                    sample_rate_hz: 2.0,
                    sensor_kind: SensorKind::Mox,
                    value: x,
                    raw_value: x,
                    position_m: [x, 0.0, 5.0],
                };
                g.push_own_measurement(m).unwrap();
            }
            if k % 20 == 0 {
                g.push_own_mle(MleRecord { stamp_ns: now, source_terms: [25.0, 25.0, 2.5, 500.0, 2.0, 4.7, 0.35, f64::from(id)] }).unwrap();
            }
        }
        for (g, link) in [(&mut ga, &mut a), (&mut gb, &mut b)] {
            for f in g.poll_transmit(now) {
                t.sent_frames += 1;
                if rng.gen_bool(loss) {
                    t.lost_frames += 1;
                } else {
                    link.send(&f).unwrap();
                }
            }
        }
        // let the kernel deliver, then drain both sockets
        let deadline = Instant::now() + Duration::from_millis(20);
        let expected = t.sent_frames - t.lost_frames;
        while t.delivered_frames < expected && Instant::now() < deadline {
            for (g, link, peer) in [(&mut ga, &mut a, 2u8), (&mut gb, &mut b, 1u8)] {
                while let Some(d) = link.try_receive(now).unwrap() {
                    let r = g.on_frame(&d, now).expect("a genuine frame is accepted");
                    t.delivered_frames += 1;
                    assert!(r.states.iter().all(|s| s.agent == peer));
                    assert!(r.mle_shares.iter().all(|m| m.mle.source_terms[7] == f64::from(peer)));
                    t.states += r.states.len() as u64;
                    t.measurements += r.measurements.len() as u64;
                    t.mle += r.mle_shares.len() as u64;
                }
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    (t, ga, gb)
}

#[test]
fn loopback_exchange_without_loss() {
    let (t, ga, gb) = run(0.0, 1);
    let (ca, cb) = (ga.counters(), gb.counters());
    assert_eq!(t.delivered_frames, t.sent_frames);
    assert_eq!(ca.frames_accepted, cb.frames_sent);
    assert_eq!(cb.frames_accepted, ca.frames_sent);
    // every measurement pushed (80 each) arrives; states at the 5 Hz limit (~20 s · 5 = 100 each)
    assert_eq!(t.measurements, ca.measurements_sent + cb.measurements_sent);
    assert!(ca.measurements_sent >= 79 && cb.measurements_sent >= 79);
    assert!(t.states >= 2 * 90, "{} states", t.states);
    assert_eq!(t.mle, 40);
    assert_eq!(ca.frames_rejected() + cb.frames_rejected(), 0);
}

#[test]
fn half_the_frames_lost_nothing_breaks_counters_add_up() {
    let (t, ga, gb) = run(0.5, 2);
    let (ca, cb) = (ga.counters(), gb.counters());
    assert_eq!(t.sent_frames, ca.frames_sent + cb.frames_sent);
    assert_eq!(t.delivered_frames + t.lost_frames, t.sent_frames);
    assert_eq!(ca.frames_accepted + cb.frames_accepted, t.delivered_frames);
    assert_eq!(ca.frames_rejected() + cb.frames_rejected(), 0, "loss is not a rejection");
    let lost_share = t.lost_frames as f64 / t.sent_frames as f64;
    assert!((0.4..0.6).contains(&lost_share), "{lost_share}");
    assert_eq!(t.states, ca.states_received + cb.states_received);
    assert_eq!(t.measurements, ca.measurements_received + cb.measurements_received);
    assert!(t.states > 50 && t.measurements > 30 && t.mle > 5);
}
