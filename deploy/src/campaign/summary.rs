//! Per-trial success records and the campaign summary computed from them.
//!
//! One function, [`summarize`], turns the per-trial records into the summary, so an unsharded
//! campaign and the merge of its shards give the same `summary.json`, byte for byte.
//!
//! Success by eq 34–35 is counted two ways:
//! - *found*: the criterion held without a break for the confirmation window, judged exactly as
//!   `demait mission` does ([`Recorder::time_to_success_s`]); the trial's success time is when
//!   that hold began, and the found curve at `t` counts the trials whose success time is ≤ `t`
//!   (cumulative: a trial once found stays found);
//! - *holding*: the criterion holds at that instant (the team's newest estimates at `t`).
//!
//! Trust is counted two ways too ([`ConfidentlyWrong`]): a robot *confidently wrong* for a whole
//! window after the belief has had time to form (its own σ small while its own error is large),
//! and the team's final answer confidently wrong (eq 35's spread small, eq 34's error large).

use crate::report::{EstimatePoint, Recorder, SuccessCriterion};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Step of the success curves (s): the paper's Fig 5 resolution is coarser; 10 s keeps a 900 s
/// curve at 91 points.
pub const CURVE_STEP_S: f64 = 10.0;

/// Times (s) of `success_rate_at_s` and `holding_rate_at_s` (5, 10 and 15 minutes).
pub const CHECKPOINTS_S: [u64; 3] = [300, 600, 900];

/// What counts as a confident wrong answer: σ below `std_below_m` while the error is above
/// `error_above_m`. A robot counts when that holds, by its own estimate, for `window_s` without a
/// break at or after `after_s`; the team counts when its final eq 34–35 state does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConfidentlyWrong {
    /// The spread under which an estimate is confident (m).
    pub std_below_m: f64,
    /// The error over which an estimate is wrong (m).
    pub error_above_m: f64,
    /// Windows start no earlier than this (s): before it the belief is still forming.
    pub after_s: f64,
    /// How long a robot must stay confidently wrong to count (s).
    pub window_s: f64,
}

impl Default for ConfidentlyWrong {
    fn default() -> Self {
        Self { std_below_m: 5.0, error_above_m: 10.0, after_s: 300.0, window_s: 30.0 }
    }
}

impl ConfidentlyWrong {
    /// Whether an (error, σ) pair is confidently wrong.
    pub fn holds(&self, error_m: f64, std_m: f64) -> bool {
        std_m < self.std_below_m && error_m > self.error_above_m
    }

    /// The longest time (s) any one robot was confidently wrong by its own estimate, counted from
    /// `after_s` to `end_ns` (each estimate stands until the robot's next one).
    pub fn longest_s(&self, recorder: &Recorder, truth_m: [f64; 3], end_ns: u64) -> f64 {
        let after_ns = (self.after_s * 1e9) as u64;
        let mut longest_ns = 0u64;
        for series in recorder.estimates.values() {
            let mut since: Option<u64> = None;
            let points: Vec<&EstimatePoint> = series.iter().filter(|p| p.stamp_ns <= end_ns).collect();
            for (k, p) in points.iter().enumerate() {
                let until_ns = points.get(k + 1).map_or(end_ns, |q| q.stamp_ns);
                let error = norm([p.mean_m[0] - truth_m[0], p.mean_m[1] - truth_m[1], p.mean_m[2] - truth_m[2]]);
                if self.holds(error, norm(p.std_m)) {
                    let start = *since.get_or_insert(p.stamp_ns.max(after_ns));
                    longest_ns = longest_ns.max(until_ns.saturating_sub(start));
                } else {
                    since = None;
                }
            }
        }
        longest_ns as f64 / 1e9
    }
}

/// What one trial produced (everything the summary needs; no wall times, so equal seeds give
/// equal records).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrialRecord {
    /// Trial index in the campaign (0-based).
    pub index: u64,
    /// The trial's seed, derived from (campaign seed, index) only.
    pub seed: u64,
    /// Planner: mi | raster | clustering.
    pub planner: String,
    /// Team size.
    pub agents: usize,
    /// The true source terms of this trial (drawn per trial for a randomized campaign).
    pub source: sim::world::SourceTerms,
    /// The criterion held for the whole confirmation window at some point.
    pub found: bool,
    /// When that hold began (s), as `demait mission` reports it; `None` if never found.
    pub time_to_success_s: Option<f64>,
    /// Team error (eq 34) at the end (m); `None` if no robot ever published an estimate.
    pub final_error_m: Option<f64>,
    /// Team spread (eq 35) at the end (m); `None` as above.
    pub final_std_m: Option<f64>,
    /// The longest time one robot was confidently wrong after `ConfidentlyWrong::after_s` (s).
    #[serde(default)]
    pub longest_confidently_wrong_s: f64,
    /// Belief resets of the team's estimators (no particle explained a batch), summed.
    #[serde(default)]
    pub belief_resets: u64,
    /// Intervals [start, end) in ns during which the criterion held; `end = None`: still holding
    /// at the end of the trial.
    pub holding_intervals_ns: Vec<(u64, Option<u64>)>,
    /// Simulated time reached (s).
    pub sim_time_s: f64,
    /// Digest of every robot's estimate series (see `Recorder::digest`).
    pub digest: String,
}

/// The success facts of one trial, from its estimates.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialMetrics {
    /// Start of the first confirmed hold (s), as [`Recorder::time_to_success_s`].
    pub time_to_success_s: Option<f64>,
    /// Intervals [start, end) in ns during which the criterion held (`None`: open at the end).
    pub holding_intervals_ns: Vec<(u64, Option<u64>)>,
    /// Team error and spread at `end_ns` (m), as [`Recorder::team_at`].
    pub final_error_std_m: Option<(f64, f64)>,
    /// [`ConfidentlyWrong::longest_s`] with the default bounds (s).
    pub longest_confidently_wrong_s: f64,
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Team error and spread from each robot's newest estimate, in agent order: the same
/// arithmetic as [`Recorder::team_at`] (bit for bit; a unit test checks it).
fn team(latest: &BTreeMap<u32, &EstimatePoint>, truth_m: [f64; 3]) -> Option<(f64, f64)> {
    if latest.is_empty() {
        return None;
    }
    let n = latest.len() as f64;
    let mut mean = [0.0; 3];
    let mut std = [0.0; 3];
    for p in latest.values() {
        for k in 0..3 {
            mean[k] += p.mean_m[k] / n;
            std[k] += p.std_m[k] / n;
        }
    }
    Some((norm([mean[0] - truth_m[0], mean[1] - truth_m[1], mean[2] - truth_m[2]]), norm(std)))
}

/// One sweep over every estimate up to `end_ns` in stamp order (linear in the number of
/// estimates; `Recorder::time_to_success_s` re-scans every series at each instant, which is
/// quadratic and too slow for a 900 s trial that is never found).
pub fn trial_metrics(recorder: &Recorder, truth_m: [f64; 3], criterion: SuccessCriterion, end_ns: u64) -> TrialMetrics {
    let window_ns = (criterion.confirmation_s * 1e9) as u64;
    let mut points: Vec<&EstimatePoint> = recorder.estimates.values().flatten().filter(|p| p.stamp_ns <= end_ns).collect();
    points.sort_by_key(|p| (p.stamp_ns, p.agent));
    let mut latest: BTreeMap<u32, &EstimatePoint> = BTreeMap::new();
    let mut intervals = Vec::new();
    let mut holding_since: Option<u64> = None;
    let mut success_ns: Option<u64> = None;
    let mut i = 0;
    while i < points.len() {
        let t = points[i].stamp_ns;
        while i < points.len() && points[i].stamp_ns == t {
            latest.insert(points[i].agent, points[i]);
            i += 1;
        }
        let holds = team(&latest, truth_m).is_some_and(|(e, s)| e < criterion.error_bound_m && s < criterion.std_bound_m);
        match (holds, holding_since) {
            (true, None) => holding_since = Some(t),
            (false, Some(since)) => {
                intervals.push((since, Some(t)));
                holding_since = None;
            }
            _ => {}
        }
        if success_ns.is_none() {
            success_ns = holding_since.filter(|&since| t.saturating_sub(since) >= window_ns);
        }
    }
    if let Some(since) = holding_since {
        intervals.push((since, None));
        if success_ns.is_none() && end_ns.saturating_sub(since) >= window_ns {
            success_ns = Some(since);
        }
    }
    TrialMetrics {
        time_to_success_s: success_ns.map(|s| s as f64 * 1e-9),
        holding_intervals_ns: intervals,
        final_error_std_m: team(&latest, truth_m),
        longest_confidently_wrong_s: ConfidentlyWrong::default().longest_s(recorder, truth_m, end_ns),
    }
}

/// Success statistics of one planner.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlannerSummary {
    /// Number of trials.
    pub trials: usize,
    /// Trials found within the duration.
    pub found: usize,
    /// Found rate (cumulative) at 300, 600 and 900 s; `null` past the campaign's duration.
    pub success_rate_at_s: BTreeMap<String, Option<f64>>,
    /// Fraction of trials whose criterion holds at that instant; `null` past the duration.
    pub holding_rate_at_s: BTreeMap<String, Option<f64>>,
    /// [[t_s, found rate]] every `CURVE_STEP_S` from 0 to the duration.
    pub success_curve: Vec<[f64; 2]>,
    /// [[t_s, holding rate]] every `CURVE_STEP_S` from 0 to the duration.
    pub holding_curve: Vec<[f64; 2]>,
    /// Median success time (s), trials never found counted as the duration; `null` for no trials.
    pub median_time_to_success_s: Option<f64>,
    /// First time (s) at which ≥ 80 % of the trials are found; `null` if never.
    pub time_to_80_percent_s: Option<f64>,
    /// Fraction of trials in which a robot was confidently wrong ([`ConfidentlyWrong`]) for a
    /// whole window after the belief formed.
    pub confidently_wrong_rate: f64,
    /// Fraction of trials whose final team estimate is confidently wrong.
    pub confidently_wrong_at_end_rate: f64,
    /// The trials, by index.
    pub results: Vec<TrialRecord>,
}

/// Quantile `q` of sorted values (linear interpolation between order statistics: R's type 7;
/// q = 0.5 is the usual median).
pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    let last = sorted.len().checked_sub(1)?;
    let h = q.clamp(0.0, 1.0) * last as f64;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(last);
    let (a, b) = (sorted.get(lo)?, sorted.get(hi)?);
    Some(a + (h - lo as f64) * (b - a))
}

/// Success times with never-found trials counted as `duration_s`, sorted.
pub fn times_or_duration(records: &[TrialRecord], duration_s: f64) -> Vec<f64> {
    let mut t: Vec<f64> = records.iter().map(|r| r.time_to_success_s.unwrap_or(duration_s)).collect();
    t.sort_by(f64::total_cmp);
    t
}

fn holds_at(record: &TrialRecord, t_ns: u64) -> bool {
    record.holding_intervals_ns.iter().any(|&(start, end)| start <= t_ns && end.is_none_or(|e| t_ns < e))
}

fn found_by(record: &TrialRecord, t_s: f64) -> bool {
    record.time_to_success_s.is_some_and(|s| s <= t_s)
}

/// The summary of one planner's trials (`records` in any order; they are sorted by index).
pub fn summarize(mut records: Vec<TrialRecord>, duration_s: f64) -> PlannerSummary {
    records.sort_by_key(|r| r.index);
    let n = records.len();
    let rate = |count: usize| if n == 0 { 0.0 } else { count as f64 / n as f64 };
    let step_ns = (CURVE_STEP_S * 1e9) as u64;
    let end_ns = (duration_s * 1e9) as u64;
    let mut success_curve = Vec::new();
    let mut holding_curve = Vec::new();
    for i in 0..=end_ns / step_ns {
        let t_ns = i * step_ns;
        // compare in the stamps' own conversion (ns → s) so the order is the stamps' order
        let t_s = t_ns as f64 * 1e-9;
        let label = i as f64 * CURVE_STEP_S;
        success_curve.push([label, rate(records.iter().filter(|r| found_by(r, t_s)).count())]);
        holding_curve.push([label, rate(records.iter().filter(|r| holds_at(r, t_ns)).count())]);
    }
    let mut success_rate_at_s = BTreeMap::new();
    let mut holding_rate_at_s = BTreeMap::new();
    for c in CHECKPOINTS_S {
        let t_ns = c * 1_000_000_000;
        let within = t_ns <= end_ns;
        let t_s = t_ns as f64 * 1e-9;
        success_rate_at_s.insert(c.to_string(), within.then(|| rate(records.iter().filter(|r| found_by(r, t_s)).count())));
        holding_rate_at_s.insert(c.to_string(), within.then(|| rate(records.iter().filter(|r| holds_at(r, t_ns)).count())));
    }
    let mut found_times: Vec<f64> = records.iter().filter_map(|r| r.time_to_success_s).collect();
    found_times.sort_by(f64::total_cmp);
    // the k-th smallest success time with k = ceil(0.8 n): from then on ≥ 80 % are found
    let needed = (4 * n).div_ceil(5);
    let time_to_80_percent_s = if n == 0 { None } else { needed.checked_sub(1).and_then(|k| found_times.get(k).copied()) };
    let wrong = ConfidentlyWrong::default();
    let wrong_window = records.iter().filter(|r| r.longest_confidently_wrong_s >= wrong.window_s).count();
    let wrong_at_end =
        records.iter().filter(|r| matches!((r.final_error_m, r.final_std_m), (Some(e), Some(s)) if wrong.holds(e, s))).count();
    PlannerSummary {
        trials: n,
        found: found_times.len(),
        success_rate_at_s,
        holding_rate_at_s,
        success_curve,
        holding_curve,
        median_time_to_success_s: quantile(&times_or_duration(&records, duration_s), 0.5),
        time_to_80_percent_s,
        confidently_wrong_rate: rate(wrong_window),
        confidently_wrong_at_end_rate: rate(wrong_at_end),
        results: records,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const TRUTH: [f64; 3] = [0.0, 0.0, 0.0];
    const S: u64 = 1_000_000_000;

    fn point(agent: u32, t_s: u64, error_m: f64, std_m: f64) -> EstimatePoint {
        EstimatePoint { agent, stamp_ns: t_s * S, mean_m: [error_m, 0.0, 0.0], std_m: [std_m, 0.0, 0.0] }
    }

    fn recorder(points: &[EstimatePoint]) -> Recorder {
        let mut r = Recorder::default();
        for p in points {
            r.push(*p);
        }
        r
    }

    fn record(index: u64, time_to_success_s: Option<f64>, holding: Vec<(u64, Option<u64>)>) -> TrialRecord {
        TrialRecord {
            index,
            seed: index,
            planner: "mi".into(),
            agents: 1,
            source: sim::world::SourceTerms::default(),
            found: time_to_success_s.is_some(),
            time_to_success_s,
            final_error_m: Some(1.0),
            final_std_m: Some(1.0),
            longest_confidently_wrong_s: 0.0,
            belief_resets: 0,
            holding_intervals_ns: holding,
            sim_time_s: 900.0,
            digest: String::new(),
        }
    }

    #[test]
    fn hand_made_timeline_found_and_holding() {
        // in at 100 s, out at 110 s (too short to be found), in at 200 s and stays
        let r = recorder(&[
            point(1, 0, 20.0, 1.0),
            point(1, 100, 2.0, 1.0),
            point(1, 110, 8.0, 1.0),
            point(1, 200, 1.0, 1.0),
            point(1, 240, 1.0, 1.0),
        ]);
        let m = trial_metrics(&r, TRUTH, SuccessCriterion::default(), 900 * S);
        assert_eq!(m.time_to_success_s, Some(200.0));
        assert_eq!(m.holding_intervals_ns, vec![(100 * S, Some(110 * S)), (200 * S, None)]);
        let rec = record(0, m.time_to_success_s, m.holding_intervals_ns);
        assert!(!holds_at(&rec, 99 * S) && holds_at(&rec, 100 * S) && holds_at(&rec, 109 * S));
        assert!(!holds_at(&rec, 110 * S) && !holds_at(&rec, 150 * S) && holds_at(&rec, 900 * S));
    }

    #[test]
    fn holding_without_being_found() {
        // holds from 880 s to the end of a 900 s trial: holding at 900 s, but the 30 s window
        // is not complete, so never found
        let r = recorder(&[point(1, 0, 20.0, 1.0), point(1, 880, 1.0, 1.0)]);
        let m = trial_metrics(&r, TRUTH, SuccessCriterion::default(), 900 * S);
        assert_eq!(m.time_to_success_s, None);
        let s = summarize(vec![record(0, m.time_to_success_s, m.holding_intervals_ns)], 900.0);
        assert_eq!(s.success_rate_at_s["900"], Some(0.0));
        assert_eq!(s.holding_rate_at_s["900"], Some(1.0));
        assert_eq!(s.holding_rate_at_s["600"], Some(0.0));
        assert_eq!(s.median_time_to_success_s, Some(900.0));
        assert_eq!(s.time_to_80_percent_s, None);
    }

    #[test]
    fn found_but_lost_later_stays_found() {
        let r = recorder(&[point(1, 10, 1.0, 1.0), point(1, 50, 1.0, 1.0), point(1, 400, 9.0, 1.0)]);
        let m = trial_metrics(&r, TRUTH, SuccessCriterion::default(), 900 * S);
        assert_eq!(m.time_to_success_s, Some(10.0));
        let s = summarize(vec![record(0, m.time_to_success_s, m.holding_intervals_ns)], 900.0);
        assert_eq!(s.success_rate_at_s["300"], Some(1.0));
        assert_eq!(s.success_rate_at_s["600"], Some(1.0));
        assert_eq!(s.holding_rate_at_s["300"], Some(1.0));
        assert_eq!(s.holding_rate_at_s["600"], Some(0.0));
        assert_eq!(m.final_error_std_m, Some((9.0, 1.0)));
    }

    #[test]
    fn rates_medians_and_80_percent_on_five_trials() {
        // success times 50, 120, 300, 610 s and one never found
        let records: Vec<TrialRecord> = [Some(50.0), Some(120.0), Some(300.0), Some(610.0), None]
            .iter()
            .enumerate()
            .rev() // any order in, sorted by index out
            .map(|(i, t)| record(i as u64, *t, vec![]))
            .collect();
        let s = summarize(records, 900.0);
        assert_eq!(s.trials, 5);
        assert_eq!(s.found, 4);
        assert_eq!(s.success_rate_at_s["300"], Some(0.6)); // 300 itself counts (≤)
        assert_eq!(s.success_rate_at_s["600"], Some(0.6));
        assert_eq!(s.success_rate_at_s["900"], Some(0.8));
        assert_eq!(s.median_time_to_success_s, Some(300.0));
        assert_eq!(s.time_to_80_percent_s, Some(610.0)); // 4 of 5 = 80 %
        assert_eq!(s.success_curve.len(), 91);
        assert_eq!(s.success_curve[5], [50.0, 0.2]);
        assert_eq!(s.success_curve[4], [40.0, 0.0]);
        assert_eq!(s.results.iter().map(|r| r.index).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn checkpoints_past_the_duration_are_null() {
        let s = summarize(vec![record(0, Some(10.0), vec![(0, None)])], 60.0);
        assert_eq!(s.success_rate_at_s["300"], None);
        assert_eq!(s.holding_rate_at_s["900"], None);
        assert_eq!(s.success_curve.last(), Some(&[60.0, 1.0]));
        assert_eq!(s.holding_curve.len(), 7);
    }

    #[test]
    fn confidently_wrong_counts_only_after_the_belief_formed_and_without_a_break() {
        let c = ConfidentlyWrong::default();
        let end = 900 * S;
        // wrong (σ 1 m, error 20 m) from 250 s to 340 s: 40 s of it after 300 s
        let r = recorder(&[point(0, 0, 20.0, 15.0), point(0, 250, 20.0, 1.0), point(0, 340, 1.0, 1.0)]);
        assert_eq!(c.longest_s(&r, TRUTH, end), 40.0);
        // the same until 320 s: 20 s, under the window
        let r = recorder(&[point(0, 250, 20.0, 1.0), point(0, 320, 1.0, 1.0)]);
        assert_eq!(c.longest_s(&r, TRUTH, end), 20.0);
        // broken at 320 s by one good estimate: two runs of 20 and 25 s, neither a window
        let r = recorder(&[point(0, 300, 20.0, 1.0), point(0, 320, 1.0, 1.0), point(0, 321, 20.0, 1.0), point(0, 346, 1.0, 1.0)]);
        assert_eq!(c.longest_s(&r, TRUTH, end), 25.0);
        // wide (σ 6 m) or near (error 9 m) is not confidently wrong
        let r = recorder(&[point(0, 300, 20.0, 6.0), point(0, 500, 9.0, 1.0)]);
        assert_eq!(c.longest_s(&r, TRUTH, end), 0.0);
        // one robot of two, wrong to the end of the trial: 600 s
        let r = recorder(&[point(0, 300, 1.0, 1.0), point(1, 200, 30.0, 2.0), point(0, 800, 1.0, 1.0)]);
        assert_eq!(c.longest_s(&r, TRUTH, end), 600.0);
        assert_eq!(c.longest_s(&r, TRUTH, 310 * S), 10.0);
        assert_eq!(trial_metrics(&r, TRUTH, SuccessCriterion::default(), end).longest_confidently_wrong_s, 600.0);
    }

    #[test]
    fn confidently_wrong_rates() {
        let mut records: Vec<TrialRecord> = (0..4).map(|i| record(i, None, vec![])).collect();
        records[0].longest_confidently_wrong_s = 30.0; // exactly the window counts
        records[1].longest_confidently_wrong_s = 29.9;
        (records[2].final_error_m, records[2].final_std_m) = (Some(12.0), Some(3.0));
        (records[3].final_error_m, records[3].final_std_m) = (Some(12.0), Some(5.0));
        let s = summarize(records, 900.0);
        assert_eq!((s.confidently_wrong_rate, s.confidently_wrong_at_end_rate), (0.25, 0.25));
    }

    #[test]
    fn median_of_even_count_and_quantiles() {
        assert_eq!(quantile(&[1.0, 2.0, 3.0, 4.0], 0.5), Some(2.5));
        assert_eq!(quantile(&[1.0, 2.0, 3.0, 4.0, 5.0], 0.25), Some(2.0));
        assert_eq!(quantile(&[], 0.5), None);
        assert_eq!(quantile(&[7.0], 0.75), Some(7.0));
    }

    proptest! {
        /// The sweep agrees with `Recorder` (the mission's own judgement) on random multi-robot
        /// timelines: same success time, same team error at every instant.
        #[test]
        fn sweep_matches_recorder(
            points in prop::collection::vec((0u32..3, 0u64..200, 0.0f64..10.0, 0.0f64..8.0), 1..60),
            end_s in 0u64..220,
        ) {
            let pts: Vec<EstimatePoint> = points.iter().map(|&(a, t, e, s)| point(a, t, e, s)).collect();
            let r = recorder(&pts);
            let c = SuccessCriterion { confirmation_s: 20.0, ..SuccessCriterion::default() };
            let m = trial_metrics(&r, TRUTH, c, end_s * S);
            prop_assert_eq!(m.time_to_success_s, r.time_to_success_s(TRUTH, c, end_s * S));
            prop_assert_eq!(m.final_error_std_m, r.team_at(end_s * S, TRUTH));
            let rec = record(0, m.time_to_success_s, m.holding_intervals_ns.clone());
            for t in 0..=end_s {
                let expected = r.team_at(t * S, TRUTH).is_some_and(|(e, s)| e < 5.0 && s < 5.0);
                prop_assert_eq!(holds_at(&rec, t * S), expected, "t = {} s", t);
            }
        }
    }
}
