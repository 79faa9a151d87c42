//! Time for stages: the only place a stage's notion of "now" comes from.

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

/// The flight clock: monotonic time since a mission epoch shared by all processes.
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    /// `CLOCK_MONOTONIC` value at the mission epoch.
    pub epoch_monotonic_ns: u64,
}

impl WallClock {
    /// A clock whose epoch is now.
    pub fn starting_now() -> Self {
        Self { epoch_monotonic_ns: monotonic_ns() }
    }
}

impl Clock for WallClock {
    fn now_ns(&self) -> u64 {
        monotonic_ns().saturating_sub(self.epoch_monotonic_ns)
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
