//! The team's time base over the radio: two robots whose processes start tens of seconds apart
//! share stamps through the mission epoch; a robot whose clock is off beyond the tolerance is
//! reported (counter, measured offset), not silently dropped.
//!
//! Each robot's clock is the one its stage process builds ([`runtime::WallClock`]) from a start
//! reading of its host's clocks; the hosts' monotonic clocks count from their own boots. Frames
//! go from one gateway to the other with a 5 ms radio delay.

use radio_gateway::wire::StateRecord;
use radio_gateway::{Config, Gateway};
use runtime::{parse_mission_epoch, ClockReading, WallClock};

const KEY: &[u8] = b"shared team key, 32 bytes long!!";
const S: u64 = 1_000_000_000;
const MS: u64 = 1_000_000;
const RADIO_DELAY_NS: u64 = 5 * MS;

/// One robot: its gateway, its host's monotonic clock at true time 0, and its stage's clock.
struct Robot {
    gateway: Gateway,
    monotonic_at_zero_ns: u64,
    clock: WallClock,
}

impl Robot {
    fn now_ns(&self, true_time_ns: u64) -> u64 {
        self.clock.at_monotonic_ns(self.monotonic_at_zero_ns + true_time_ns)
    }
}

/// A robot whose process started at true time `start_ns` (the true time is UTC minus
/// `utc_at_zero_ns`), on a host booted `boot_ns` before true time 0, its real-time clock
/// `clock_error_ns` ahead of UTC; `clock` builds the stage's clock from its start reading.
fn robot(
    agent: u8,
    start_ns: u64,
    boot_ns: u64,
    utc_at_zero_ns: u64,
    clock_error_ns: i64,
    clock: impl Fn(ClockReading) -> WallClock,
) -> Robot {
    let start = ClockReading {
        monotonic_ns: boot_ns + start_ns,
        realtime_unix_ns: (utc_at_zero_ns + start_ns).checked_add_signed(clock_error_ns).unwrap(),
    };
    Robot {
        gateway: Gateway::new(Config { agent_id: agent, ..Config::default() }, KEY),
        monotonic_at_zero_ns: boot_ns,
        clock: clock(start),
    }
}

/// Both robots share their state at 5 Hz for 20 s of true time from `from_ns`; returns the
/// frames each one sent.
fn exchange(a: &mut Robot, b: &mut Robot, from_ns: u64) -> (u64, u64) {
    let mut sent = (0, 0);
    fn send(sender: &mut Robot, receiver: &mut Robot, t: u64) -> u64 {
        let now = sender.now_ns(t);
        sender.gateway.push_own_state(StateRecord { stamp_ns: now, position_m: [1.0, 2.0, 3.0], velocity_m_s: [0.0; 3] }).unwrap();
        let frames = sender.gateway.poll_transmit(now);
        for frame in &frames {
            let _ = receiver.gateway.on_frame(frame, receiver.now_ns(t + RADIO_DELAY_NS));
        }
        frames.len() as u64
    }
    for step in 0..100u64 {
        let t = from_ns + step * 200 * MS;
        sent.0 += send(a, b, t);
        sent.1 += send(b, a, t);
    }
    sent
}

/// Robot 1 starts 35 s after robot 0 (as two drones booted by hand). With the launch file's
/// mission epoch both count from it and every frame is accepted, each offset measured within
/// the radio delay; with each process's own start as the epoch (what a stage without a mission
/// epoch does) every frame after the first few is dropped and reported as clock skew of 35 s.
#[test]
fn gateways_started_35_s_apart_share_the_mission_epoch() {
    let epoch = parse_mission_epoch("2025-06-01T08:00:00Z").unwrap();
    let utc_at_zero = epoch + 3_600 * S;
    let on_epoch = |r: ClockReading| WallClock::from_mission_epoch(epoch, r).unwrap();
    let mut a = robot(0, 0, 120 * S, utc_at_zero, 0, on_epoch);
    let mut b = robot(1, 35 * S, 4_000 * S, utc_at_zero, 0, on_epoch);
    let (sent_a, sent_b) = exchange(&mut a, &mut b, 40 * S);
    assert!(sent_a >= 90 && sent_b >= 90, "{sent_a} {sent_b}");
    for (receiver, sender, sent) in [(&a, 1u8, sent_b), (&b, 0u8, sent_a)] {
        let c = receiver.gateway.counters();
        assert_eq!((c.frames_accepted, c.frames_rejected()), (sent, 0), "{c:?}");
        let clocks = receiver.gateway.teammate_clocks();
        assert_eq!(clocks.len(), 1);
        let clock = clocks[0];
        assert_eq!((clock.agent, clock.frames_measured, clock.beyond_tolerance), (sender, sent, false));
        // the offset reads low by the radio delay, within the counter's 1.024 µs unit
        assert!((clock.offset_ns + RADIO_DELAY_NS as i64).abs() <= 2_048, "offset {} ns", clock.offset_ns);
    }

    let own_start = |r: ClockReading| WallClock::from_monotonic_origin(r.monotonic_ns);
    let mut a = robot(0, 0, 120 * S, utc_at_zero, 0, own_start);
    let mut b = robot(1, 35 * S, 4_000 * S, utc_at_zero, 0, own_start);
    let (sent_a, sent_b) = exchange(&mut a, &mut b, 40 * S);
    let (ca, cb) = (a.gateway.counters(), b.gateway.counters());
    assert_eq!((ca.frames_accepted, cb.frames_accepted), (0, 0), "100 % rejected on per-process epochs");
    assert_eq!((ca.rejected_stale, ca.rejected_clock_skew), (3, sent_b - 3));
    assert_eq!((cb.rejected_stale, cb.rejected_clock_skew), (3, sent_a - 3));
    let (of_b, of_a) = (a.gateway.teammate_clocks()[0], b.gateway.teammate_clocks()[0]);
    assert!(of_b.beyond_tolerance && of_a.beyond_tolerance);
    assert_eq!((of_b.frames_dropped_clock_skew, of_a.frames_dropped_clock_skew), (sent_b - 3, sent_a - 3));
    // robot 1's process started 35 s later: its clock reads 35 s behind robot 0's
    assert!((of_b.offset_ns + 35 * S as i64 + RADIO_DELAY_NS as i64).abs() <= 2_048, "{}", of_b.offset_ns);
    assert!((of_a.offset_ns - 35 * S as i64 + RADIO_DELAY_NS as i64).abs() <= 2_048, "{}", of_a.offset_ns);
}

/// On the mission epoch, a robot whose real-time clock is 40 s fast (not synchronised) is beyond
/// the 30 s tolerance: its frames are dropped as clock skew and its offset is reported; one 20 s
/// fast is within it, accepted, and its offset reported too.
#[test]
fn a_clock_beyond_the_tolerance_is_reported_not_silently_dropped() {
    let epoch = parse_mission_epoch("2025-06-01T08:00:00Z").unwrap();
    let utc_at_zero = epoch + 600 * S;
    let on_epoch = |r: ClockReading| WallClock::from_mission_epoch(epoch, r).unwrap();
    for (error_s, beyond) in [(40i64, true), (20, false)] {
        let mut a = robot(0, 0, 120 * S, utc_at_zero, 0, on_epoch);
        let mut b = robot(1, 10 * S, 900 * S, utc_at_zero, error_s * S as i64, on_epoch);
        let (_, sent_b) = exchange(&mut a, &mut b, 10 * S);
        let c = a.gateway.counters();
        let clock = a.gateway.teammate_clocks()[0];
        assert_eq!((clock.agent, clock.beyond_tolerance, clock.frames_measured), (1, beyond, sent_b));
        assert!((clock.offset_ns - error_s * S as i64 + RADIO_DELAY_NS as i64).abs() <= 2_048, "{}", clock.offset_ns);
        if beyond {
            assert_eq!((c.frames_accepted, c.rejected_stale, c.rejected_clock_skew), (0, 3, sent_b - 3));
            assert_eq!(clock.frames_dropped_clock_skew, sent_b - 3);
        } else {
            assert_eq!((c.frames_accepted, c.frames_rejected()), (sent_b, 0));
        }
    }
}
