//! Per-stage counters and latency histograms, summarised into [`ipc_types::Health`].

use hdrhistogram::Histogram;
use ipc_types::{fixed_name, Health, LatencySummary, NamedCounter, HEALTH_COUNTERS, HEALTH_LATENCIES};

/// Latency histograms (ns, 3 significant digits, up to 1000 s) keyed by hop name, in first-use
/// order so the health message is stable.
#[derive(Debug, Default)]
pub struct HealthRecorder {
    latencies: Vec<(&'static str, Histogram<u64>)>,
    host_counters: Vec<(&'static str, u64)>,
}

impl HealthRecorder {
    /// Records one latency sample.
    pub fn record(&mut self, hop: &'static str, latency_ns: u64) {
        let position = match self.latencies.iter().position(|(name, _)| *name == hop) {
            Some(p) => p,
            None => {
                let Ok(histogram) = Histogram::new_with_bounds(1, 1_000_000_000_000, 3) else {
                    return;
                };
                self.latencies.push((hop, histogram));
                self.latencies.len() - 1
            }
        };
        let histogram = &mut self.latencies[position].1;
        let _ = histogram.record(latency_ns.clamp(1, 1_000_000_000_000));
    }

    /// Adds to a host-side counter (received, rejected, publish failures, …).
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

    /// The histogram of a hop, if any sample was recorded.
    pub fn histogram(&self, hop: &str) -> Option<&Histogram<u64>> {
        self.latencies.iter().find(|(n, _)| *n == hop).map(|(_, h)| h)
    }

    /// Writes counters (host's, then the stage's) and latency summaries into `health`.
    pub fn fill(&self, health: &mut Health, stage_counters: &[(&'static str, u64)]) {
        let mut counters = [NamedCounter::default(); HEALTH_COUNTERS];
        let all = self.host_counters.iter().chain(stage_counters.iter());
        let mut n = 0;
        for ((name, value), slot) in all.zip(counters.iter_mut()) {
            *slot = NamedCounter { name: fixed_name(name), value: *value };
            n += 1;
        }
        health.counters = counters;
        health.counter_count = n as u32;
        let mut latencies = [LatencySummary::default(); HEALTH_LATENCIES];
        let mut m = 0;
        for ((name, h), slot) in self.latencies.iter().zip(latencies.iter_mut()) {
            *slot = LatencySummary {
                name: fixed_name(name),
                count: h.len(),
                p50_ns: h.value_at_quantile(0.5),
                p99_ns: h.value_at_quantile(0.99),
                max_ns: h.max(),
            };
            m += 1;
        }
        health.latencies = latencies;
        health.latency_count = m as u32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        assert!((49_000..=51_000).contains(&s.p50_ns), "{}", s.p50_ns);
        assert!(s.max_ns >= 100_000 && s.max_ns < 100_100);
    }
}
