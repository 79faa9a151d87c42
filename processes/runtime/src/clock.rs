//! Time for stages: the only place a stage's notion of "now" comes from.
//!
//! # The flight time base
//!
//! In flight every process of every robot counts nanoseconds since one **mission epoch**, an
//! instant in UTC agreed in the team's launch files (`[supervisor] mission_epoch`), on the
//! system's real-time clock (`CLOCK_REALTIME`), which the drones keep on GPS time (chrony with
//! gpsd, or PX4's GPS time; see the README's "Flying it"). Two robots, or two processes of one
//! robot, started at different times then stamp the same instant alike, to within the offset
//! between their real-time clocks.
//!
//! A process reads `CLOCK_REALTIME` once, at start, together with `CLOCK_MONOTONIC`, and from then
//! on counts on `CLOCK_MONOTONIC` from that anchor ([`WallClock::from_mission_epoch`]):
//! `CLOCK_MONOTONIC` follows the frequency corrections chrony applies to the real-time clock but
//! never steps, so a process's mission time never jumps or runs backwards, and timers computed
//! from it stay valid. A step of the real-time clock after a process started (a clock set only
//! after the supervisor) is not followed; [`WallClock::realtime_divergence_ns`] measures it.
//!
//! Without a mission epoch (a bench, a single host), the epoch is a `CLOCK_MONOTONIC` instant
//! shared by the processes (the supervisor's start, `--epoch-origin-ns`), else the process's own
//! start. Under lockstep it is simulated time 0 ([`LockstepClock`]).

/// Environment variable the supervisor sets for every child to the launch file's mission epoch
/// (RFC 3339 UTC): stages then run on the real-time base ([`WallClock::from_mission_epoch`]).
pub const MISSION_EPOCH_ENV: &str = "DEMAIT_MISSION_EPOCH";
/// Environment variable the supervisor sets for every child, when its launch file has no mission
/// epoch, to its own start on `CLOCK_MONOTONIC` (ns): the processes of one host then share an
/// epoch across restarts ([`WallClock::from_monotonic_origin`]).
pub const EPOCH_ORIGIN_ENV: &str = "DEMAIT_EPOCH_ORIGIN_NS";

/// A source of "now" in nanoseconds since the mission epoch.
pub trait Clock {
    /// Nanoseconds since the mission epoch.
    fn now_ns(&self) -> u64;
}

/// `CLOCK_MONOTONIC` in nanoseconds: shared by every process on one host, immune to wall-clock
/// jumps (iceoryx2 notes 1.5).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC is always available on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// `CLOCK_REALTIME` in nanoseconds since the Unix epoch (1970-01-01T00:00:00Z, UTC without leap
/// seconds); 0 for a clock set before 1970.
pub fn realtime_unix_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: valid pointer to a timespec; CLOCK_REALTIME is always available on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_REALTIME, &mut ts) };
    if ts.tv_sec < 0 {
        return 0;
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Both clocks read at (nearly) one instant: the anchor of a [`WallClock`] on the mission epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockReading {
    /// `CLOCK_MONOTONIC` (ns).
    pub monotonic_ns: u64,
    /// `CLOCK_REALTIME` (ns since the Unix epoch).
    pub realtime_unix_ns: u64,
}

impl ClockReading {
    /// Reads both clocks now: the real-time clock between two monotonic readings, taking the
    /// tightest of three tries so that a preemption between the reads does not skew the pair.
    pub fn now() -> Self {
        let mut best: Option<(u64, Self)> = None;
        for _ in 0..3 {
            let before = monotonic_ns();
            let realtime = realtime_unix_ns();
            let after = monotonic_ns();
            let spread = after.saturating_sub(before);
            let reading = Self { monotonic_ns: before + spread / 2, realtime_unix_ns: realtime };
            if best.is_none_or(|(s, _)| spread < s) {
                best = Some((spread, reading));
            }
        }
        best.map(|(_, r)| r).unwrap_or(Self { monotonic_ns: monotonic_ns(), realtime_unix_ns: realtime_unix_ns() })
    }
}

/// Why a mission epoch cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EpochError {
    /// Not an RFC 3339 UTC instant of the accepted form.
    #[error(
        "mission epoch {0:?} is not an RFC 3339 UTC instant such as \"2025-06-01T00:00:00Z\" (seconds, optional fraction, the Z suffix)"
    )]
    Malformed(String),
    /// The epoch is before 1970 or after 2554 (u64 nanoseconds since the Unix epoch).
    #[error("mission epoch {0:?} is outside 1970-01-01 … 2554-07-21")]
    OutOfRange(String),
    /// The real-time clock reads earlier than the mission epoch: it is not set (a computer
    /// without a battery-backed clock boots in the past), or the epoch is in the future.
    #[error(
        "the system clock reads {realtime_unix_ns} ns since 1970, {ahead_s:.3} s before the mission epoch ({epoch_unix_ns} ns): \
         synchronise the clock first (chronyc tracking; chronyc waitsync) or set an earlier mission_epoch"
    )]
    ClockBeforeEpoch {
        /// `CLOCK_REALTIME` read (ns since the Unix epoch).
        realtime_unix_ns: u64,
        /// The mission epoch (ns since the Unix epoch).
        epoch_unix_ns: u64,
        /// How far the epoch lies ahead of the clock (s).
        ahead_s: f64,
    },
}

/// Days from 1970-01-01 to the civil date `year-month-day` (proleptic Gregorian; H. Hinnant's
/// `days_from_civil`).
fn days_from_civil(year: i64, month: i64, day: i64) -> i64 {
    let y = if month <= 2 { year - 1 } else { year };
    let era = y.div_euclid(400);
    let year_of_era = y - era * 400;
    let month_index = (month + 9) % 12;
    let day_of_year = (153 * month_index + 2) / 5 + day - 1;
    let day_of_era = year_of_era * 365 + year_of_era / 4 - year_of_era / 100 + day_of_year;
    era * 146_097 + day_of_era - 719_468
}

/// Parses a mission epoch, `YYYY-MM-DDTHH:MM:SS[.fraction]Z` (RFC 3339 in UTC; `t`/`z` and a
/// space for `T` accepted, at most 9 fraction digits), into nanoseconds since the Unix epoch.
/// Leap seconds are not representable, as on the system clock.
pub fn parse_mission_epoch(text: &str) -> Result<u64, EpochError> {
    let malformed = || EpochError::Malformed(text.to_string());
    let bytes = text.as_bytes();
    if bytes.len() < 20 || !bytes.is_ascii() {
        return Err(malformed());
    }
    let digits = |range: std::ops::Range<usize>| -> Result<i64, EpochError> {
        let part = &text[range];
        if part.bytes().all(|b| b.is_ascii_digit()) {
            part.parse::<i64>().map_err(|_| malformed())
        } else {
            Err(malformed())
        }
    };
    let separators_ok = bytes[4] == b'-'
        && bytes[7] == b'-'
        && matches!(bytes[10], b'T' | b't' | b' ')
        && bytes[13] == b':'
        && bytes[16] == b':'
        && matches!(bytes[bytes.len() - 1], b'Z' | b'z');
    if !separators_ok {
        return Err(malformed());
    }
    let (year, month, day) = (digits(0..4)?, digits(5..7)?, digits(8..10)?);
    let (hour, minute, second) = (digits(11..13)?, digits(14..16)?, digits(17..19)?);
    let fraction = &text[19..text.len() - 1];
    let nanos = match fraction.strip_prefix('.') {
        None if fraction.is_empty() => 0,
        Some(f) if (1..=9).contains(&f.len()) && f.bytes().all(|b| b.is_ascii_digit()) => {
            f.parse::<i64>().map_err(|_| malformed())? * 10_i64.pow(9 - f.len() as u32)
        }
        _ => return Err(malformed()),
    };
    let leap = (year % 4 == 0 && year % 100 != 0) || year % 400 == 0;
    let month_days = [31, if leap { 29 } else { 28 }, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31];
    if !(1..=12).contains(&month) || day < 1 || day > month_days[(month - 1) as usize] || hour > 23 || minute > 59 || second > 59 {
        return Err(malformed());
    }
    let seconds = days_from_civil(year, month, day) * 86_400 + hour * 3600 + minute * 60 + second;
    let total = i128::from(seconds) * 1_000_000_000 + i128::from(nanos);
    u64::try_from(total).map_err(|_| EpochError::OutOfRange(text.to_string()))
}

/// CPU time of the calling thread (`CLOCK_THREAD_CPUTIME_ID`) in nanoseconds: what a piece of
/// work cost whatever else the machine runs. 0 if the clock cannot be read.
pub fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: valid pointer to a timespec; the clock id is a constant Linux supports.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc == 0 {
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    } else {
        0
    }
}

/// The flight clock: `CLOCK_MONOTONIC` shifted to the mission epoch, so that it never steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WallClock {
    /// Mission time minus `CLOCK_MONOTONIC` (ns): the shift fixed when the clock was made.
    monotonic_to_mission_ns: i128,
    /// The mission epoch on the real-time clock (ns since the Unix epoch), when the clock is on
    /// the real-time base.
    epoch_unix_ns: Option<u64>,
}

impl WallClock {
    /// A clock whose epoch is now (the process's start).
    pub fn starting_now() -> Self {
        Self::from_monotonic_origin(monotonic_ns())
    }

    /// A clock whose epoch is the `CLOCK_MONOTONIC` instant `origin_monotonic_ns`, shared by
    /// processes of one host that are given the same origin.
    pub fn from_monotonic_origin(origin_monotonic_ns: u64) -> Self {
        Self { monotonic_to_mission_ns: -i128::from(origin_monotonic_ns), epoch_unix_ns: None }
    }

    /// A clock on the real-time base: mission time is `CLOCK_REALTIME − epoch_unix_ns` at the
    /// `anchor` reading, and advances with `CLOCK_MONOTONIC` from there. Refused when the
    /// real-time clock reads before the epoch (an unset clock would give every process and robot
    /// time 0).
    pub fn from_mission_epoch(epoch_unix_ns: u64, anchor: ClockReading) -> Result<Self, EpochError> {
        if anchor.realtime_unix_ns < epoch_unix_ns {
            return Err(EpochError::ClockBeforeEpoch {
                realtime_unix_ns: anchor.realtime_unix_ns,
                epoch_unix_ns,
                ahead_s: (epoch_unix_ns - anchor.realtime_unix_ns) as f64 * 1e-9,
            });
        }
        let mission_at_anchor = i128::from(anchor.realtime_unix_ns - epoch_unix_ns);
        Ok(Self { monotonic_to_mission_ns: mission_at_anchor - i128::from(anchor.monotonic_ns), epoch_unix_ns: Some(epoch_unix_ns) })
    }

    /// The mission epoch (ns since the Unix epoch) when the clock is on the real-time base.
    pub fn mission_epoch_unix_ns(&self) -> Option<u64> {
        self.epoch_unix_ns
    }

    /// Mission time at the `CLOCK_MONOTONIC` reading `monotonic_ns` (0 before the epoch,
    /// saturated at `u64::MAX`).
    pub fn at_monotonic_ns(&self, monotonic_ns: u64) -> u64 {
        let t = i128::from(monotonic_ns) + self.monotonic_to_mission_ns;
        u64::try_from(t.max(0)).unwrap_or(u64::MAX)
    }

    /// On the real-time base: how far the real-time clock at `reading` has moved from this
    /// clock (ns, positive when it runs ahead), i.e. the steps it took since the clock was
    /// anchored; `None` on a monotonic base.
    pub fn realtime_divergence_ns(&self, reading: ClockReading) -> Option<i128> {
        let epoch = self.epoch_unix_ns?;
        let realtime_mission = i128::from(reading.realtime_unix_ns) - i128::from(epoch);
        Some(realtime_mission - (i128::from(reading.monotonic_ns) + self.monotonic_to_mission_ns))
    }
}

impl Clock for WallClock {
    fn now_ns(&self) -> u64 {
        self.at_monotonic_ns(monotonic_ns())
    }
}

/// The simulation clock: set by the lockstep master's ticks, never by a stage.
#[derive(Debug, Clone, Copy, Default)]
pub struct LockstepClock {
    now_ns: u64,
}

impl LockstepClock {
    /// Advances to a tick's time (time never goes backwards).
    pub fn advance_to(&mut self, now_ns: u64) {
        self.now_ns = self.now_ns.max(now_ns);
    }
}

impl Clock for LockstepClock {
    fn now_ns(&self) -> u64 {
        self.now_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    #[test]
    fn parses_rfc3339_utc() {
        assert_eq!(parse_mission_epoch("1970-01-01T00:00:00Z"), Ok(0));
        assert_eq!(parse_mission_epoch("2000-03-01T00:00:00Z"), Ok(951_868_800 * S));
        assert_eq!(parse_mission_epoch("2024-02-29T12:34:56.5Z"), Ok(1_709_210_096 * S + S / 2));
        assert_eq!(parse_mission_epoch("2025-06-01 08:00:00.000000001z"), Ok(1_748_764_800 * S + 1));
        for bad in [
            "2025-06-01T00:00:00",
            "2025-06-01T00:00:00+02:00",
            "2025-02-29T00:00:00Z",
            "2025-13-01T00:00:00Z",
            "2025-06-01T24:00:00Z",
            "2025-06-01T00:00:60Z",
            "2025-06-01T00:00:00.Z",
            "2025-06-01T00:00:00.1234567890Z",
            "+025-06-01T00:00:00Z",
            "2025-06-01T00:00:00Zé",
            "",
        ] {
            assert!(matches!(parse_mission_epoch(bad), Err(EpochError::Malformed(_))), "{bad}");
        }
        assert!(matches!(parse_mission_epoch("1969-12-31T23:59:59Z"), Err(EpochError::OutOfRange(_))));
    }

    /// Two processes of a team started 35 s apart (on one host or two whose real-time clocks
    /// agree) with one mission epoch read the same mission time at the same instant, whatever
    /// their monotonic clocks (each host's counts from its own boot).
    #[test]
    fn processes_started_apart_share_mission_time() {
        let epoch = parse_mission_epoch("2025-06-01T08:00:00Z").unwrap();
        let first_start = ClockReading { monotonic_ns: 100 * S, realtime_unix_ns: epoch + 600 * S };
        let second_start = ClockReading { monotonic_ns: 7_000 * S, realtime_unix_ns: epoch + 635 * S };
        let first = WallClock::from_mission_epoch(epoch, first_start).unwrap();
        let second = WallClock::from_mission_epoch(epoch, second_start).unwrap();
        // 40 s after the first started: 5 s after the second did.
        let (first_now, second_now) = (first.at_monotonic_ns(140 * S), second.at_monotonic_ns(7_005 * S));
        assert_eq!(first_now, 640 * S);
        assert_eq!(second_now, 640 * S);
        // Each process's own start as epoch, the behaviour without a mission epoch, disagrees by the 35 s.
        let own_start = |r: ClockReading| WallClock::from_monotonic_origin(r.monotonic_ns);
        assert_eq!(own_start(first_start).at_monotonic_ns(140 * S) - own_start(second_start).at_monotonic_ns(7_005 * S), 35 * S);
    }

    #[test]
    fn a_clock_before_the_epoch_is_refused_and_steps_are_measured() {
        let epoch = 1_000 * S;
        let early = ClockReading { monotonic_ns: 5 * S, realtime_unix_ns: 400 * S };
        assert!(matches!(WallClock::from_mission_epoch(epoch, early), Err(EpochError::ClockBeforeEpoch { .. })));
        let anchor = ClockReading { monotonic_ns: 5 * S, realtime_unix_ns: 1_010 * S };
        let clock = WallClock::from_mission_epoch(epoch, anchor).unwrap();
        assert_eq!(clock.mission_epoch_unix_ns(), Some(epoch));
        assert_eq!(clock.realtime_divergence_ns(ClockReading { monotonic_ns: 6 * S, realtime_unix_ns: 1_011 * S }), Some(0));
        // chrony stepped the clock 2 s forward after the process started: the process keeps counting.
        let stepped = ClockReading { monotonic_ns: 7 * S, realtime_unix_ns: 1_014 * S };
        assert_eq!(clock.realtime_divergence_ns(stepped), Some(2 * S as i128));
        assert_eq!(clock.at_monotonic_ns(7 * S), 12 * S);
        assert_eq!(WallClock::from_monotonic_origin(3).realtime_divergence_ns(stepped), None);
    }

    #[test]
    fn the_real_clocks_anchor_consistently() {
        let epoch = parse_mission_epoch("2020-01-01T00:00:00Z").unwrap();
        let clock = WallClock::from_mission_epoch(epoch, ClockReading::now()).unwrap();
        let divergence = clock.realtime_divergence_ns(ClockReading::now()).unwrap();
        assert!(divergence.abs() < 50_000_000, "{divergence} ns");
    }
}
