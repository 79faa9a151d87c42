//! The event-driven gateway sends what a gateway polled at every tick sends.
//!
//! In lockstep the stage runs only for its waking inputs (own measurements, MLE shares), at the
//! first tick from its soft timer ([`Gateway::earliest_transmit_ns`]) and, until the vehicle
//! state streams, at every tick; the vehicle state is read only when it runs. These tests drive
//! two [`Gateway`]s through one random schedule of ticks and arrivals, one polled at every
//! tick and one by those rules, and require the same frames at the same ticks, byte for byte.

use proptest::prelude::*;
use radio_gateway::stage::STATE_EXPECTED_WITHIN_NS;
use radio_gateway::wire::{MeasurementRecord, MleRecord, StateRecord};
use radio_gateway::{Config, Gateway};
use sensor_ingest::SensorKind;

const KEY: &[u8] = b"shared team key, 32 bytes long!!";
const MS: u64 = 1_000_000;

/// What arrives, with the time it was sent (seen at the first tick strictly after).
struct Schedule {
    ticks: Vec<u64>,
    states: Vec<u64>,
    measurements: Vec<u64>,
    mles: Vec<u64>,
}

fn state(at: u64) -> StateRecord {
    let x = at as f64 * 1e-9;
    StateRecord { stamp_ns: at, position_m: [x, 2.0 * x, 5.0], velocity_m_s: [1.0, 2.0, 0.0] }
}

fn measurement(seq: u64, at: u64) -> MeasurementRecord {
    let x = at as f64 * 1e-9;
    MeasurementRecord {
        seq,
        stamp_ns: at,
        sensor_kind: SensorKind::Mox,
        flags: 1,
        sample_rate_hz: 2.0,
        value: x.sin().abs() * 40.0,
        raw_value: x,
        position_m: [x, 1.0, 5.0],
    }
}

fn mle(at: u64) -> MleRecord {
    MleRecord { stamp_ns: at, source_terms: [25.0, 25.0, 2.0, 500.0, 2.0, 4.7, 0.35, at as f64 * 1e-9] }
}

/// Indices of the arrivals sent in [from, to).
fn arrived(times: &[u64], from: u64, to: u64) -> impl Iterator<Item = usize> + '_ {
    times.iter().enumerate().filter(move |(_, &t)| t >= from && t < to).map(|(i, _)| i)
}

type Sent = Vec<(u64, Vec<u8>)>;

fn polled_every_tick(config: &Config, s: &Schedule) -> Sent {
    let mut gateway = Gateway::new(config.clone(), KEY);
    let (mut sent, mut previous) = (Vec::new(), 0);
    for &now in &s.ticks {
        if let Some(i) = arrived(&s.states, previous, now).last() {
            gateway.push_own_state(state(s.states[i])).expect("finite");
        }
        for i in arrived(&s.measurements, previous, now) {
            let _ = gateway.push_own_measurement(measurement(i as u64, s.measurements[i]));
        }
        if let Some(i) = arrived(&s.mles, previous, now).last() {
            gateway.push_own_mle(mle(s.mles[i])).expect("finite");
        }
        sent.extend(gateway.poll_transmit(now).into_iter().map(|f| (now, f)));
        previous = now;
    }
    sent
}

fn event_driven(config: &Config, s: &Schedule) -> (Sent, usize) {
    let mut gateway = Gateway::new(config.clone(), KEY);
    let (mut sent, mut runs) = (Vec::new(), 0);
    // (time of the last run, newest state sent before it, soft timer, state expected)
    let mut last_run: Option<u64> = None;
    let (mut state_taken, mut soft, mut state_expected) = (0u64, None::<u64>, false);
    let mut last_state_stamp: Option<u64> = None;
    for &now in &s.ticks {
        let from = last_run.map_or(0, |t| t);
        let woken = last_run.is_none()
            || !state_expected
            || soft.is_some_and(|t| t <= now)
            || arrived(&s.measurements, from, now).next().is_some()
            || arrived(&s.mles, from, now).next().is_some();
        if !woken {
            continue;
        }
        runs += 1;
        // the sampled state: the newest sent before now, if not read yet
        if let Some(i) = arrived(&s.states, state_taken, now).last() {
            gateway.push_own_state(state(s.states[i])).expect("finite");
            last_state_stamp = Some(s.states[i]);
            state_taken = now;
        }
        for i in arrived(&s.measurements, from, now) {
            let _ = gateway.push_own_measurement(measurement(i as u64, s.measurements[i]));
        }
        if let Some(i) = arrived(&s.mles, from, now).last() {
            gateway.push_own_mle(mle(s.mles[i])).expect("finite");
        }
        sent.extend(gateway.poll_transmit(now).into_iter().map(|f| (now, f)));
        state_expected = last_state_stamp.is_some_and(|t| now.saturating_sub(t) <= STATE_EXPECTED_WITHIN_NS);
        soft = gateway.earliest_transmit_ns(now, state_expected);
        last_run = Some(now);
    }
    (sent, runs)
}

fn schedule(extra_ticks: Vec<u64>, measurements: Vec<u64>, mle_jitter_ms: Vec<u64>, state_gap: (u64, u64)) -> Schedule {
    let end = 30_000 * MS;
    // the simulator's 50 Hz ticks plus the instants other stages' timers add
    let mut ticks: Vec<u64> = (1..=end / (20 * MS)).map(|k| k * 20 * MS).chain(extra_ticks).collect();
    ticks.sort_unstable();
    ticks.dedup();
    // 50 Hz states, with a gap where the autopilot goes quiet
    let states = (0..end / (20 * MS)).map(|k| k * 20 * MS + 3 * MS).filter(|t| *t < state_gap.0 || *t >= state_gap.1).collect();
    let mut measurements = measurements;
    measurements.sort_unstable();
    let mles = mle_jitter_ms.iter().enumerate().map(|(k, j)| k as u64 * 1_000 * MS + j * MS).collect();
    Schedule { ticks, states, measurements, mles }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn an_event_driven_gateway_sends_the_frames_of_one_polled_at_every_tick(
        extra_ticks in proptest::collection::vec(1u64..30_000 * MS, 0..600),
        measurements in proptest::collection::vec(0u64..30_000 * MS, 0..120),
        mle_jitter_ms in proptest::collection::vec(0u64..900, 30),
        gap_start_ms in 0u64..30_000,
        gap_ms in 0u64..5_000,
        bandwidth_bit_s in 1_500.0f64..20_000.0,
        burst_bytes in 150usize..600,
    ) {
        let config = Config { bandwidth_bit_s, burst_bytes, ..Config::default() };
        let s = schedule(extra_ticks, measurements, mle_jitter_ms, (gap_start_ms * MS, (gap_start_ms + gap_ms) * MS));
        let dense = polled_every_tick(&config, &s);
        let (sparse, runs) = event_driven(&config, &s);
        prop_assert!(!dense.is_empty());
        prop_assert_eq!(dense.len(), sparse.len());
        for (d, e) in dense.iter().zip(&sparse) {
            prop_assert_eq!(d, e);
        }
        prop_assert!(runs < s.ticks.len());
    }
}

#[test]
fn the_default_traffic_needs_a_third_of_the_ticks() {
    let measurements = (0..60u64).map(|k| k * 500 * MS + 7 * MS).collect();
    let s = schedule((0..3000u64).map(|k| k * 10 * MS + 4 * MS).collect(), measurements, vec![11; 30], (0, 0));
    let config = Config::default();
    let dense = polled_every_tick(&config, &s);
    let (sparse, runs) = event_driven(&config, &s);
    assert_eq!(dense, sparse);
    // 5 Hz states, 2 Hz measurements and 1 Hz MLEs: about 8 runs a second against 150 ticks
    assert!(runs * 3 < s.ticks.len(), "{runs} runs at {} ticks", s.ticks.len());
}
