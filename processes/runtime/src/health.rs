//! Per-stage counters and latency histograms, summarised into [`ipc_types::Health`].
//!
//! The hosts record, for every stage, from the message header stamps:
//! * each **input hop** (`latency_kind::INPUT_HOP`, per input topic): receive time − `sent_ns`;
//! * the stage's **compute** time per activation (`latency_kind::COMPUTE`), always wall clock;
//! * each **output age** (`latency_kind::OUTPUT_AGE`, per output topic): publish time −
//!   `origin_ns`, the age of the information since the sensor sample that started the chain;
//! * whatever the stage records itself (`latency_kind::STAGE`, [`crate::Context::record_latency`]).
//!
//! Host-time quantities (hops, ages, stage figures) are in the host's clock: wall clock in
//! flight, **simulated time under lockstep** (there a hop is a multiple of the tick spacing, not
//! a transport delay). Each summary says which ([`ipc_types::latency_clock`]).

use hdrhistogram::Histogram;
use ipc_types::{fixed_name, latency_clock, latency_kind, Health, LatencySummary, NamedCounter, HEALTH_COUNTERS, HEALTH_LATENCIES};

/// Every counter a host keeps for a stage (in `Health` before the stage's own): iceoryx2 borrow
/// limit reached, samples of a superseded publisher epoch dropped, activations that failed to
/// publish, activations.
pub const HOST_COUNTERS: [&str; 4] = ["receive_deferred", "stale_epoch_dropped", "publish_failures", "activations"];

/// Counters a stage may export: what [`HEALTH_COUNTERS`] leaves after the host's.
pub const STAGE_COUNTER_CAPACITY: usize = HEALTH_COUNTERS - HOST_COUNTERS.len();

/// Name of the last `Health` slot when counters did not fit: how many were left out.
pub const COUNTERS_DROPPED: &str = "counters_dropped";

/// Why a stage's counters cannot all be exported in `Health`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CounterError {
    /// More counters than [`STAGE_COUNTER_CAPACITY`].
    #[error("the stage exports {count} counters; Health holds {capacity} besides the host's (raise ipc_types::HEALTH_COUNTERS)")]
    TooMany {
        /// Counters the stage exports.
        count: usize,
        /// [`STAGE_COUNTER_CAPACITY`].
        capacity: usize,
    },
    /// Two counters, or a counter and a host counter, share a name (one would hide the other).
    #[error("counter name {0:?} is used twice (the stage's or the host's)")]
    Duplicate(&'static str),
    /// A name longer than `ipc_types::NAME_BYTES` (it would be truncated).
    #[error("counter name {0:?} is longer than {max} bytes", max = ipc_types::NAME_BYTES)]
    NameTooLong(&'static str),
}

/// Checks that `stage_counters` (a stage's [`crate::Stage::counters`] as called now) fit in
/// `Health` next to [`HOST_COUNTERS`], with distinct names that are not truncated. The hosts run
/// it when a stage is added; each stage's tests run it on every configuration they build.
pub fn check_counters(stage_counters: &[(&'static str, u64)]) -> Result<(), CounterError> {
    if stage_counters.len() > STAGE_COUNTER_CAPACITY {
        return Err(CounterError::TooMany { count: stage_counters.len(), capacity: STAGE_COUNTER_CAPACITY });
    }
    for (i, &(name, _)) in stage_counters.iter().enumerate() {
        if name.len() > ipc_types::NAME_BYTES {
            return Err(CounterError::NameTooLong(name));
        }
        if HOST_COUNTERS.contains(&name) || stage_counters.iter().take(i).any(|&(earlier, _)| earlier == name) {
            return Err(CounterError::Duplicate(name));
        }
    }
    Ok(())
}

/// The counters `stage` exports now, checked with [`check_counters`].
pub fn check_stage_counters(stage: &dyn crate::Stage) -> Result<(), CounterError> {
    let mut counters = Vec::new();
    stage.counters(&mut |name, value| counters.push((name, value)));
    check_counters(&counters)
}

/// Largest latency a histogram tracks (ns): 1000 s; larger samples are clamped to it.
pub const MAX_TRACKED_NS: u64 = 1_000_000_000_000;
/// Significant decimal digits of every histogram: values are exact to 1 part in 1000.
pub const SIGNIFICANT_DIGITS: u8 = 3;

#[derive(Debug)]
struct Hop {
    kind: u32,
    clock: u32,
    name: &'static str,
    histogram: Histogram<u64>,
}

/// Latency histograms (ns, 3 significant digits, up to 1000 s) keyed by kind and name, in
/// first-use order so the health message is stable; and host-side counters.
#[derive(Debug)]
pub struct HealthRecorder {
    latencies: Vec<Hop>,
    host_counters: Vec<(&'static str, u64)>,
    host_clock: u32,
}

impl Default for HealthRecorder {
    fn default() -> Self {
        Self::new(latency_clock::WALL)
    }
}

impl HealthRecorder {
    /// A recorder whose host-time quantities are in `host_clock` (a [`latency_clock`] code).
    pub fn new(host_clock: u32) -> Self {
        Self { latencies: Vec::new(), host_counters: Vec::new(), host_clock }
    }

    /// Sets the clock of host-time quantities recorded from now on (a [`latency_clock`] code).
    pub fn set_host_clock(&mut self, host_clock: u32) {
        self.host_clock = host_clock;
    }

    /// The clock of host-time quantities (a [`latency_clock`] code).
    pub fn host_clock(&self) -> u32 {
        self.host_clock
    }

    fn record_kind(&mut self, kind: u32, clock: u32, name: &'static str, latency_ns: u64) {
        let position = match self.latencies.iter().position(|h| h.kind == kind && h.name == name) {
            Some(p) => p,
            None => {
                let Ok(histogram) = Histogram::new_with_bounds(1, MAX_TRACKED_NS, SIGNIFICANT_DIGITS) else {
                    return;
                };
                self.latencies.push(Hop { kind, clock, name, histogram });
                self.latencies.len() - 1
            }
        };
        if let Some(hop) = self.latencies.get_mut(position) {
            // Clamped into the tracked range, so recording cannot fail.
            let _ = hop.histogram.record(latency_ns.clamp(1, MAX_TRACKED_NS));
        }
    }

    /// Records a figure the stage measured itself (kind `STAGE`, host clock).
    pub fn record(&mut self, hop: &'static str, latency_ns: u64) {
        self.record_kind(latency_kind::STAGE, self.host_clock, hop, latency_ns);
    }

    /// Records an input hop of `topic`: receive time − `header.sent_ns` (host clock).
    pub fn record_input(&mut self, topic: &'static str, latency_ns: u64) {
        self.record_kind(latency_kind::INPUT_HOP, self.host_clock, topic, latency_ns);
    }

    /// Records the wall-clock duration of one activation of the stage.
    pub fn record_compute(&mut self, duration_ns: u64) {
        self.record_kind(latency_kind::COMPUTE, latency_clock::WALL, "compute", duration_ns);
    }

    /// Records the age of an output on `topic`: publish time − `header.origin_ns` (host clock).
    pub fn record_output_age(&mut self, topic: &'static str, age_ns: u64) {
        self.record_kind(latency_kind::OUTPUT_AGE, self.host_clock, topic, age_ns);
    }

    /// Adds to a host-side counter (one of [`HOST_COUNTERS`]).
    pub fn count(&mut self, name: &'static str, delta: u64) {
        match self.host_counters.iter_mut().find(|(n, _)| *n == name) {
            Some((_, value)) => *value += delta,
            None => self.host_counters.push((name, delta)),
        }
    }

    /// A host-side counter's value.
    pub fn counter(&self, name: &str) -> u64 {
        self.host_counters.iter().find(|(n, _)| *n == name).map_or(0, |(_, v)| *v)
    }

    /// The histogram of the first hop named `hop` (any kind), if any sample was recorded.
    pub fn histogram(&self, hop: &str) -> Option<&Histogram<u64>> {
        self.latencies.iter().find(|h| h.name == hop).map(|h| &h.histogram)
    }

    /// The histogram of `kind` (a [`latency_kind`] code) named `name`, if any sample was recorded.
    pub fn histogram_of(&self, kind: u32, name: &str) -> Option<&Histogram<u64>> {
        self.latencies.iter().find(|h| h.kind == kind && h.name == name).map(|h| &h.histogram)
    }

    /// Every histogram's summary, in first-recorded order (not truncated).
    pub fn summaries(&self) -> Vec<LatencySummary> {
        self.latencies
            .iter()
            .map(|h| LatencySummary {
                name: fixed_name(h.name),
                kind: h.kind,
                clock: h.clock,
                count: h.histogram.len(),
                p50_ns: h.histogram.value_at_quantile(0.5),
                p99_ns: h.histogram.value_at_quantile(0.99),
                max_ns: h.histogram.max(),
            })
            .collect()
    }

    /// Writes counters (host's, then the stage's) and latency summaries (the first
    /// [`HEALTH_LATENCIES`]) into `health`. Counters that do not fit (a stage that passed
    /// [`check_counters`] always fits) are never dropped silently: the last slot becomes
    /// [`COUNTERS_DROPPED`] with how many were left out, and that number is returned.
    pub fn fill(&self, health: &mut Health, stage_counters: &[(&'static str, u64)]) -> usize {
        let mut counters = [NamedCounter::default(); HEALTH_COUNTERS];
        let total = self.host_counters.len() + stage_counters.len();
        let (kept, dropped) = if total > HEALTH_COUNTERS { (HEALTH_COUNTERS - 1, total - (HEALTH_COUNTERS - 1)) } else { (total, 0) };
        let all = self.host_counters.iter().chain(stage_counters.iter()).take(kept);
        for ((name, value), slot) in all.zip(counters.iter_mut()) {
            *slot = NamedCounter { name: fixed_name(name), value: *value };
        }
        if dropped > 0 {
            counters[HEALTH_COUNTERS - 1] = NamedCounter { name: fixed_name(COUNTERS_DROPPED), value: dropped as u64 };
        }
        health.counters = counters;
        health.counter_count = (kept + usize::from(dropped > 0)) as u32;
        let mut latencies = [LatencySummary::default(); HEALTH_LATENCIES];
        let mut m = 0;
        for (summary, slot) in self.summaries().into_iter().zip(latencies.iter_mut()) {
            *slot = summary;
            m += 1;
        }
        health.latencies = latencies;
        health.latency_count = m as u32;
        dropped
    }
}

/// Writes a stage's teammate clocks ([`crate::Stage::teammate_clocks`]) into `health`: the first
/// [`ipc_types::HEALTH_TEAMMATE_CLOCKS`] (a team holds at most that many robots, so none is left
/// out in a valid team), the rest zeroed.
pub fn fill_teammate_clocks(health: &mut Health, clocks: &[ipc_types::TeammateClock]) {
    let mut slots = [ipc_types::TeammateClock::default(); ipc_types::HEALTH_TEAMMATE_CLOCKS];
    let kept = clocks.len().min(slots.len());
    slots[..kept].copy_from_slice(&clocks[..kept]);
    health.teammate_clocks = slots;
    health.teammate_clock_count = kept as u32;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn filled(r: &HealthRecorder) -> Health {
        let mut h: Health = *ipc_types::boxed_zeroed::<Health>();
        r.fill(&mut h, &[]);
        h
    }

    /// `reported` is `exact` within hdrhistogram's precision: it reports the highest value
    /// equivalent to the sample, at most 1 part in 1000 above it.
    fn within_precision(reported: u64, exact: u64) -> bool {
        reported >= exact && reported - exact <= exact / 1000
    }

    #[test]
    fn summaries_and_counters() {
        let mut r = HealthRecorder::default();
        for i in 1..=100u64 {
            r.record("measurement", i * 1000);
        }
        r.count("received", 3);
        r.count("received", 2);
        let mut h: Health = *ipc_types::boxed_zeroed::<Health>();
        r.fill(&mut h, &[("rejected", 7)]);
        assert_eq!(h.counter_count, 2);
        assert_eq!(ipc_types::name_str(&h.counters[0].name), "received");
        assert_eq!(h.counters[0].value, 5);
        assert_eq!(h.counters[1].value, 7);
        assert_eq!(h.latency_count, 1);
        let s = h.latencies[0];
        assert_eq!(s.count, 100);
        assert!(within_precision(s.p50_ns, 50_000), "{}", s.p50_ns);
        assert!(within_precision(s.max_ns, 100_000), "{}", s.max_ns);
    }

    /// Every counter reaches `Health`: 28 stage counters next to the 4 host counters fill it
    /// exactly; one more is refused by the check and, if filled anyway, reported in the last slot.
    #[test]
    fn every_counter_fits_or_the_overflow_is_reported() {
        const NAMES: [&str; STAGE_COUNTER_CAPACITY + 1] = [
            "c00", "c01", "c02", "c03", "c04", "c05", "c06", "c07", "c08", "c09", "c10", "c11", "c12", "c13", "c14", "c15", "c16", "c17",
            "c18", "c19", "c20", "c21", "c22", "c23", "c24", "c25", "c26", "c27", "c28",
        ];
        let mut r = HealthRecorder::default();
        for (i, name) in HOST_COUNTERS.iter().enumerate() {
            r.count(name, i as u64 + 1);
        }
        let stage: Vec<(&'static str, u64)> = NAMES.iter().enumerate().map(|(i, n)| (*n, 100 + i as u64)).collect();
        let fitting = &stage[..STAGE_COUNTER_CAPACITY];
        assert_eq!(check_counters(fitting), Ok(()));
        let mut h: Health = *ipc_types::boxed_zeroed::<Health>();
        assert_eq!(r.fill(&mut h, fitting), 0);
        assert_eq!(h.counter_count as usize, HEALTH_COUNTERS);
        let last = h.counters[HEALTH_COUNTERS - 1];
        assert_eq!((ipc_types::name_str(&last.name), last.value), ("c27", 127));
        // a gateway's publish_failures was the 17th counter with 16 slots: it must now arrive
        assert!(HEALTH_COUNTERS >= HOST_COUNTERS.len() + 25);
        assert_eq!(
            check_counters(&stage),
            Err(CounterError::TooMany { count: STAGE_COUNTER_CAPACITY + 1, capacity: STAGE_COUNTER_CAPACITY })
        );
        assert_eq!(r.fill(&mut h, &stage), 2);
        let last = h.counters[HEALTH_COUNTERS - 1];
        assert_eq!((ipc_types::name_str(&last.name), last.value), (COUNTERS_DROPPED, 2));
        assert_eq!(check_counters(&[("publish_failures", 0)]), Err(CounterError::Duplicate("publish_failures")));
        assert_eq!(check_counters(&[("a", 0), ("a", 1)]), Err(CounterError::Duplicate("a")));
    }

    #[test]
    fn uniform_samples_give_exact_quantiles_within_precision() {
        // 1000 samples 1 µs … 1000 µs: the median is the 500th (500 µs), p99 the 990th (990 µs).
        let mut r = HealthRecorder::default();
        for i in (1..=1000u64).rev() {
            r.record_input("measurement", i * 1_000);
        }
        let s = filled(&r).latencies[0];
        assert_eq!(s.count, 1000);
        assert!(within_precision(s.p50_ns, 500_000), "p50 {}", s.p50_ns);
        assert!(within_precision(s.p99_ns, 990_000), "p99 {}", s.p99_ns);
        assert!(within_precision(s.max_ns, 1_000_000), "max {}", s.max_ns);
    }

    #[test]
    fn tail_decides_p99_by_rank() {
        // 995 × 1 ms and 5 × 2 s: the 990th sample is 1 ms, so p99 = 1 ms, max = 2 s.
        let mut r = HealthRecorder::default();
        for _ in 0..995 {
            r.record_input("belief", 1_000_000);
        }
        for _ in 0..5 {
            r.record_input("belief", 2_000_000_000);
        }
        let s = filled(&r).latencies[0];
        assert!(within_precision(s.p50_ns, 1_000_000) && within_precision(s.p99_ns, 1_000_000), "{s:?}");
        assert!(within_precision(s.max_ns, 2_000_000_000), "{s:?}");
        // 980 × 1 ms and 20 × 2 s: the 990th is in the tail, so p99 = 2 s.
        let mut r = HealthRecorder::default();
        for _ in 0..980 {
            r.record_input("belief", 1_000_000);
        }
        for _ in 0..20 {
            r.record_input("belief", 2_000_000_000);
        }
        let s = filled(&r).latencies[0];
        assert!(within_precision(s.p50_ns, 1_000_000), "{s:?}");
        assert!(within_precision(s.p99_ns, 2_000_000_000), "{s:?}");
    }

    #[test]
    fn kinds_and_clocks_are_labelled() {
        let mut r = HealthRecorder::new(latency_clock::SIMULATED);
        r.record_input("measurement", 100_000_000);
        r.record_compute(2_500);
        r.record_output_age("estimate", 300_000_000);
        r.record("measurement_to_estimate", 300_000_000);
        // an input hop and an output age of the same topic name stay apart
        r.record_output_age("measurement", 7);
        let h = filled(&r);
        assert_eq!(h.latency_count, 5);
        let got: Vec<(&str, u32, u32, u64)> =
            h.latencies[..5].iter().map(|s| (ipc_types::name_str(&s.name), s.kind, s.clock, s.count)).collect();
        use latency_clock::{SIMULATED, WALL};
        use latency_kind::*;
        assert_eq!(
            got,
            vec![
                ("measurement", INPUT_HOP, SIMULATED, 1),
                ("compute", COMPUTE, WALL, 1),
                ("estimate", OUTPUT_AGE, SIMULATED, 1),
                ("measurement_to_estimate", STAGE, SIMULATED, 1),
                ("measurement", OUTPUT_AGE, SIMULATED, 1),
            ]
        );
        assert!(within_precision(h.latencies[0].p50_ns, 100_000_000));
        assert!(within_precision(h.latencies[1].max_ns, 2_500));
    }

    #[test]
    fn out_of_range_samples_are_clamped_and_extra_hops_left_out() {
        let mut r = HealthRecorder::default();
        r.record_input("zero", 0);
        r.record_input("huge", u64::MAX);
        let s = filled(&r);
        assert_eq!(s.latencies[0].max_ns, 1);
        assert!(within_precision(s.latencies[1].max_ns, MAX_TRACKED_NS));
        const NAMES: [&str; HEALTH_LATENCIES + 2] = [
            "h00", "h01", "h02", "h03", "h04", "h05", "h06", "h07", "h08", "h09", "h10", "h11", "h12", "h13", "h14", "h15", "h16", "h17",
            "h18", "h19", "h20", "h21", "h22", "h23", "h24", "h25",
        ];
        let mut r = HealthRecorder::default();
        for name in NAMES {
            r.record(name, 1);
        }
        assert_eq!(r.summaries().len(), HEALTH_LATENCIES + 2);
        let h = filled(&r);
        assert_eq!(h.latency_count as usize, HEALTH_LATENCIES);
        assert_eq!(ipc_types::name_str(&h.latencies[HEALTH_LATENCIES - 1].name), NAMES[HEALTH_LATENCIES - 1]);
    }
}
