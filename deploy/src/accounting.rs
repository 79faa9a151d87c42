//! Exact accounting of measurements through restarts: what was delivered to each estimator and
//! whether the estimator saw it.
//!
//! The mission listens, beside the estimators, to each robot's `measurement` (own sensors) and
//! `team_measurement` (teammates' relayed by the radio gateway) services and records every
//! distinct `(source agent, sensor, seq)` delivered there. An estimator's counters travel in its belief
//! and survive its restarts (`estimator::belief_state`), and its duplicate filter rejects the
//! history replayed to it after a restart, so at the end
//! `accepted + rejected − duplicates` is the number of distinct measurements it has handled.
//! `lost = delivered − handled`, where messages sent at or after the estimator's last activation
//! (in flight at the stop) are not counted as delivered.
//!
//! What this does not see: a radio frame that reaches a gateway while the gateway process is
//! dead is lost like a radio packet (the filter tolerates radio loss), and a raw sample the sensor
//! ingest consumed but had not published when it was killed is replayed from the simulator's raw
//! sample history.

use ipc_types::Measurement;
use std::collections::BTreeMap;

/// Distinct measurements delivered to each robot's estimator inputs.
#[derive(Debug, Default, Clone)]
pub struct Deliveries {
    /// Per receiving robot: (source agent, sensor kind, seq) → earliest `sent_ns` seen.
    per_robot: BTreeMap<u32, BTreeMap<(u32, u32, u64), u64>>,
}

impl Deliveries {
    /// Records that `measurement` was delivered to robot `to_agent`'s estimator inputs.
    pub fn record(&mut self, to_agent: u32, measurement: &Measurement) {
        let h = &measurement.header;
        let slot = self.per_robot.entry(to_agent).or_default().entry((h.agent, measurement.sensor_kind, h.seq)).or_insert(h.sent_ns);
        *slot = (*slot).min(h.sent_ns);
    }

    /// Distinct measurements of robot `agent`'s own sensors (published by its sensor ingest).
    pub fn own_published(&self, agent: u32) -> u64 {
        self.per_robot.get(&agent).map_or(0, |m| m.keys().filter(|(source, _, _)| *source == agent).count() as u64)
    }

    /// Distinct measurements delivered to `agent` that were sent before `before_ns`.
    pub fn delivered_before(&self, agent: u32, before_ns: u64) -> u64 {
        self.per_robot.get(&agent).map_or(0, |m| m.values().filter(|&&sent| sent < before_ns).count() as u64)
    }
}

/// Measurements delivered to robot `agent` before `before_ns` that its estimator never handled,
/// from the estimator's final counters (see the module docs).
pub fn lost(deliveries: &Deliveries, agent: u32, before_ns: u64, counters: &BTreeMap<String, u64>) -> u64 {
    let get = |name: &str| counters.get(&format!("a{agent}.estimator.{name}")).copied().unwrap_or(0);
    let handled = (get("observations_accepted") + get("observations_rejected")).saturating_sub(get("duplicates"));
    deliveries.delivered_before(agent, before_ns).saturating_sub(handled)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn measurement(agent: u32, seq: u64, sent_ns: u64) -> Measurement {
        let mut m = Measurement::default();
        m.header.agent = agent;
        m.header.seq = seq;
        m.header.sent_ns = sent_ns;
        m
    }

    #[test]
    fn replays_count_once_and_late_ones_are_in_flight() {
        let mut d = Deliveries::default();
        for seq in 0..10 {
            d.record(0, &measurement(0, seq, seq * 100));
        }
        // History replayed after a restart: same ids, later sent stamps.
        for seq in 5..10 {
            d.record(0, &measurement(0, seq, 5_000));
        }
        d.record(0, &measurement(1, 3, 200));
        assert_eq!(d.delivered_before(0, u64::MAX), 11);
        assert_eq!(d.delivered_before(0, 500), 6, "seq 0..4 of robot 0 and seq 3 of robot 1");
        let mut counters = BTreeMap::new();
        counters.insert("a0.estimator.observations_accepted".to_string(), 9);
        counters.insert("a0.estimator.observations_rejected".to_string(), 6);
        counters.insert("a0.estimator.duplicates".to_string(), 5);
        assert_eq!(lost(&d, 0, u64::MAX, &counters), 1);
        counters.insert("a0.estimator.observations_accepted".to_string(), 10);
        assert_eq!(lost(&d, 0, u64::MAX, &counters), 0);
    }
}
