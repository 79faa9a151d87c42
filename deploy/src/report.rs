//! The mission's success metric (eq 34-35), timeline, digest and pictures.

use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::ops::Bound;

/// One robot's estimate at one instant (the parts the report needs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EstimatePoint {
    /// Robot.
    pub agent: u32,
    /// Estimate time (ns).
    pub stamp_ns: u64,
    /// Posterior mean source position (m).
    pub mean_m: [f64; 3],
    /// Posterior standard deviation of the source position (m).
    pub std_m: [f64; 3],
}

/// The team's error and spread at an instant, from each robot's newest estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TimelinePoint {
    /// Simulated time (s).
    pub t_s: f64,
    /// ‖team-average estimate − true source‖ (eq 34), m.
    pub error_m: f64,
    /// ‖team-average σ‖ (eq 35), m.
    pub std_m: f64,
}

/// Settings of the success criterion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SuccessCriterion {
    /// Error bound of eq 34 (m).
    pub error_bound_m: f64,
    /// Spread bound of eq 35 (m).
    pub std_bound_m: f64,
    /// How long both must hold without a break to count as found (s).
    pub confirmation_s: f64,
}

impl Default for SuccessCriterion {
    fn default() -> Self {
        Self { error_bound_m: 5.0, std_bound_m: 5.0, confirmation_s: 30.0 }
    }
}

/// Collects estimates and answers the success questions.
#[derive(Debug, Default, Clone)]
pub struct Recorder {
    /// Every estimate, per robot, in stamp order.
    pub estimates: BTreeMap<u32, Vec<EstimatePoint>>,
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

impl Recorder {
    /// Adds an estimate (kept sorted by stamp; a duplicate stamp replaces the older one).
    pub fn push(&mut self, point: EstimatePoint) {
        let series = self.estimates.entry(point.agent).or_default();
        match series.binary_search_by_key(&point.stamp_ns, |p| p.stamp_ns) {
            Ok(i) => series[i] = point,
            Err(i) => series.insert(i, point),
        }
    }

    /// Error and spread of the team average at `t_ns` (robots with no estimate yet are left out;
    /// `None` when nobody has one).
    pub fn team_at(&self, t_ns: u64, truth_m: [f64; 3]) -> Option<(f64, f64)> {
        let latest: Vec<&EstimatePoint> =
            self.estimates.values().filter_map(|s| s[..s.partition_point(|p| p.stamp_ns <= t_ns)].last()).collect();
        if latest.is_empty() {
            return None;
        }
        let n = latest.len() as f64;
        let mut mean = [0.0; 3];
        let mut std = [0.0; 3];
        for p in &latest {
            for k in 0..3 {
                mean[k] += p.mean_m[k] / n;
                std[k] += p.std_m[k] / n;
            }
        }
        let error = norm([mean[0] - truth_m[0], mean[1] - truth_m[1], mean[2] - truth_m[2]]);
        Some((error, norm(std)))
    }

    /// Every instant at which any estimate changed, in order.
    fn change_times(&self) -> Vec<u64> {
        let mut t: Vec<u64> = self.estimates.values().flatten().map(|p| p.stamp_ns).collect();
        t.sort_unstable();
        t.dedup();
        t
    }

    /// When the criterion first began to hold without a break for the confirmation window
    /// (s), judged up to `end_ns`; `None` if it never did.
    pub fn time_to_success_s(&self, truth_m: [f64; 3], criterion: SuccessCriterion, end_ns: u64) -> Option<f64> {
        let window_ns = window_ns(criterion);
        let mut holding_since: Option<u64> = None;
        for t in self.change_times().into_iter().filter(|&t| t <= end_ns) {
            holding_since = self.judge_instant(t, holding_since, truth_m, criterion);
            if let Some(since) = confirmed(t, holding_since, window_ns) {
                return Some(since as f64 * 1e-9);
            }
        }
        still_holding_at_end(end_ns, holding_since, window_ns)
    }

    /// One step of the success scan: `holding_since` after the change instant `t`.
    fn judge_instant(&self, t: u64, holding_since: Option<u64>, truth_m: [f64; 3], criterion: SuccessCriterion) -> Option<u64> {
        let holds = self.team_at(t, truth_m).is_some_and(|(e, s)| e < criterion.error_bound_m && s < criterion.std_bound_m);
        match (holds, holding_since) {
            (true, None) => Some(t),
            (false, Some(_)) => None,
            (_, since) => since,
        }
    }

    /// Timeline every `step_s` from 0 to `end_ns` (points before any estimate are left out).
    pub fn timeline(&self, truth_m: [f64; 3], end_ns: u64, step_s: f64) -> Vec<TimelinePoint> {
        let step_ns = (step_s * 1e9) as u64;
        (0..=end_ns / step_ns.max(1))
            .filter_map(|i| {
                let t = i * step_ns;
                self.team_at(t, truth_m).map(|(e, s)| TimelinePoint { t_s: t as f64 * 1e-9, error_m: e, std_m: s })
            })
            .collect()
    }

    /// FNV-1a over every robot's estimate series (agent, stamp, mean, std bits), in agent and
    /// stamp order: equal digests mean bit-identical estimate time series.
    pub fn digest(&self) -> String {
        use std::hash::Hasher;
        let mut hasher = fnv::FnvHasher::default();
        // little-endian bytes, so a digest is the same on every host
        let mut mix = |v: u64| hasher.write(&v.to_le_bytes());
        for (agent, series) in &self.estimates {
            for p in series {
                mix(u64::from(*agent));
                mix(p.stamp_ns);
                for k in 0..3 {
                    mix(p.mean_m[k].to_bits());
                    mix(p.std_m[k].to_bits());
                }
            }
        }
        format!("{:016x}", hasher.finish())
    }
}

fn window_ns(criterion: SuccessCriterion) -> u64 {
    (criterion.confirmation_s * 1e9) as u64
}

/// The start of the holding stretch if it has lasted the whole window at instant `t`.
fn confirmed(t: u64, holding_since: Option<u64>, window_ns: u64) -> Option<u64> {
    holding_since.filter(|&since| t.saturating_sub(since) >= window_ns)
}

/// Still holding at the end for the whole window.
fn still_holding_at_end(end_ns: u64, holding_since: Option<u64>, window_ns: u64) -> Option<f64> {
    confirmed(end_ns, holding_since, window_ns).map(|s| s as f64 * 1e-9)
}

/// [`Recorder::time_to_success_s`] kept up to date while estimates arrive, for a judgement every
/// simulated second of a mission. The scan over the change instants resumes where the last one
/// stopped and is rewound only to the earliest estimate pushed since (estimates arrive nearly in
/// stamp order), so a 15-minute mission's 900 judgements cost about one scan in all; judging
/// each from scratch cost O(n²) per judgement, 30 s of CPU by the end of the default mission.
/// Same answers as `Recorder::time_to_success_s` on the same estimates (tested).
#[derive(Debug, Default, Clone)]
pub struct SuccessTracker {
    recorder: Recorder,
    /// Every estimate stamp: the instants at which the team estimate can change.
    change_times: BTreeSet<u64>,
    /// The scan so far, in order: each change instant judged and `holding_since` after it.
    scanned: Vec<(u64, Option<u64>)>,
    /// The truth and criterion the scan was made with (another one starts it again).
    judged_with: Option<([f64; 3], SuccessCriterion)>,
}

impl SuccessTracker {
    /// Adds an estimate ([`Recorder::push`]); the scan from its stamp on is judged again.
    pub fn push(&mut self, point: EstimatePoint) {
        self.recorder.push(point);
        self.change_times.insert(point.stamp_ns);
        let keep = self.scanned.partition_point(|(t, _)| *t < point.stamp_ns);
        self.scanned.truncate(keep);
    }

    /// [`Recorder::time_to_success_s`] on the estimates pushed so far.
    pub fn time_to_success_s(&mut self, truth_m: [f64; 3], criterion: SuccessCriterion, end_ns: u64) -> Option<f64> {
        let window_ns = window_ns(criterion);
        if self.judged_with != Some((truth_m, criterion)) {
            self.scanned.clear();
            self.judged_with = Some((truth_m, criterion));
        }
        let keep = self.scanned.partition_point(|(t, _)| *t <= end_ns);
        self.scanned.truncate(keep);
        if let Some(&(t, since)) = self.scanned.last() {
            // the scan stops at the first confirmed instant, so only the last one can be
            if let Some(since) = confirmed(t, since, window_ns) {
                return Some(since as f64 * 1e-9);
            }
        }
        let mut holding_since = self.scanned.last().and_then(|(_, since)| *since);
        let from = self.scanned.last().map_or(Bound::Unbounded, |(t, _)| Bound::Excluded(*t));
        for &t in self.change_times.range((from, Bound::Included(end_ns))) {
            holding_since = self.recorder.judge_instant(t, holding_since, truth_m, criterion);
            self.scanned.push((t, holding_since));
            if let Some(since) = confirmed(t, holding_since, window_ns) {
                return Some(since as f64 * 1e-9);
            }
        }
        still_holding_at_end(end_ns, holding_since, window_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(agent: u32, t_s: f64, error: f64, std: f64) -> EstimatePoint {
        EstimatePoint { agent, stamp_ns: (t_s * 1e9) as u64, mean_m: [error, 0.0, 0.0], std_m: [std, 0.0, 0.0] }
    }

    const TRUTH: [f64; 3] = [0.0, 0.0, 0.0];

    proptest::proptest! {
        /// The tracker, judged after every push at a growing end, answers what a recorder of the
        /// same estimates answers from scratch, whatever the arrival order (late estimates too).
        #[test]
        fn tracker_agrees_with_the_recorder(
            arrivals in proptest::collection::vec((0u32..3, 0u32..60, 0.0f64..8.0, 0.0f64..8.0, 0u32..3), 1..120),
            confirmation_s in 0.0f64..8.0,
        ) {
            let criterion = SuccessCriterion { error_bound_m: 4.0, std_bound_m: 4.0, confirmation_s };
            let (mut tracker, mut recorder) = (SuccessTracker::default(), Recorder::default());
            let mut end_s = 0u32;
            for (agent, stamp_s, error, std, advance_s) in arrivals {
                let p = point(agent, f64::from(stamp_s.min(end_s + 2)), error, std);
                tracker.push(p);
                recorder.push(p);
                end_s += advance_s;
                let end_ns = u64::from(end_s) * 1_000_000_000;
                // the truth arrives after the first judgements (zeros until then)
                let truth = if end_s < 20 { [3.0, 0.0, 0.0] } else { TRUTH };
                let expected = recorder.time_to_success_s(truth, criterion, end_ns);
                proptest::prop_assert_eq!(tracker.time_to_success_s(truth, criterion, end_ns), expected);
            }
        }
    }

    #[test]
    fn success_needs_the_whole_window() {
        let mut r = Recorder::default();
        // wanders in at 100 s, out at 110 s, in again at 200 s and stays
        for (t, e) in [(0.0, 20.0), (100.0, 2.0), (110.0, 8.0), (200.0, 1.0), (240.0, 1.0)] {
            r.push(point(1, t, e, 1.0));
        }
        let c = SuccessCriterion::default();
        assert_eq!(r.time_to_success_s(TRUTH, c, 900_000_000_000), Some(200.0));
        // judged at 220 s the window is not complete yet
        assert_eq!(r.time_to_success_s(TRUTH, c, 220_000_000_000), None);
    }

    #[test]
    fn team_average_not_individual() {
        let mut r = Recorder::default();
        // one robot 8 m east, another 8 m west: the average is right, the spread small
        r.push(EstimatePoint { agent: 1, stamp_ns: 0, mean_m: [8.0, 0.0, 0.0], std_m: [1.0; 3] });
        r.push(EstimatePoint { agent: 2, stamp_ns: 0, mean_m: [-8.0, 0.0, 0.0], std_m: [1.0; 3] });
        let (e, s) = r.team_at(0, TRUTH).unwrap();
        assert!(e < 1e-12);
        assert!((s - 3f64.sqrt()).abs() < 1e-12);
        assert_eq!(r.time_to_success_s(TRUTH, SuccessCriterion::default(), 40_000_000_000), Some(0.0));
    }

    #[test]
    fn large_spread_is_not_success() {
        let mut r = Recorder::default();
        r.push(point(1, 0.0, 0.0, 6.0));
        assert_eq!(r.time_to_success_s(TRUTH, SuccessCriterion::default(), 900_000_000_000), None);
    }

    #[test]
    fn digest_changes_with_any_bit() {
        let mut a = Recorder::default();
        a.push(point(1, 1.0, 2.0, 3.0));
        let mut b = a.clone();
        assert_eq!(a.digest(), b.digest());
        b.push(point(1, 1.0, 2.0 + 1e-15, 3.0));
        assert_ne!(a.digest(), b.digest());
    }

    #[test]
    fn timeline_every_step() {
        let mut r = Recorder::default();
        r.push(point(1, 5.0, 3.0, 4.0));
        let t = r.timeline(TRUTH, 30_000_000_000, 10.0);
        assert_eq!(t.len(), 3); // 10, 20, 30 (0 has no estimate yet)
        assert_eq!(t[0].t_s, 10.0);
        assert!((t[0].error_m - 3.0).abs() < 1e-12);
    }
}
