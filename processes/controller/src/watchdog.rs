//! Safety watchdog: a pure function of the injected clock and the input stamps.
//!
//! - trajectory older than `trajectory_max_age_ns` (or none yet) → hold position (hover set-point
//!   at the position where the hold began); resume tracking as soon as a fresh one arrives;
//! - telemetry older than `telemetry_max_age_ns` → stop commanding (PX4's offboard-loss failsafe,
//!   COM_OF_LOSS_T, takes over), logged once per episode;
//! - every set-point clamped to the search area plus a margin.
//!
//! Each degraded mode is counted (entries and steps) for the health message.

use serde::{Deserialize, Serialize};

/// Watchdog limits (filled from the controller `Config`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WatchdogLimits {
    /// Trajectory older than this → hold, ns.
    pub trajectory_max_age_ns: u64,
    /// Telemetry older than this → stop commanding, ns.
    pub telemetry_max_age_ns: u64,
    /// Lower corner of the search area, ENU m.
    pub area_min_m: [f64; 3],
    /// Upper corner of the search area, ENU m.
    pub area_max_m: [f64; 3],
    /// Allowed excursion outside the area, m.
    pub area_margin_m: f64,
}

/// Which mode the controller is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SafetyMode {
    /// Following the (collision-corrected) trajectory.
    Tracking,
    /// Trajectory stale or missing: hovering at a latched position.
    HoldPosition,
    /// Own telemetry stale or missing: not commanding at all.
    TelemetryLost,
}

/// What the controller must do this step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    /// Follow the trajectory.
    Track,
    /// Hover at this (clamped) position.
    Hold {
        /// Hover set-point, ENU m.
        position: [f64; 3],
    },
    /// Send nothing.
    StopCommanding,
}

/// Counters of degraded modes (monotonic).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DegradedCounters {
    /// Times a hold began.
    pub hold_entries: u64,
    /// Steps spent holding.
    pub hold_steps: u64,
    /// Times telemetry was lost.
    pub telemetry_lost_entries: u64,
    /// Steps without telemetry.
    pub telemetry_lost_steps: u64,
    /// Set-points moved by the area clamp.
    pub clamped_set_points: u64,
    /// Times tracking resumed after a degraded mode.
    pub resumptions: u64,
}

/// The watchdog's memory between steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WatchdogState {
    /// Current mode.
    pub mode: SafetyMode,
    /// Where the current hold hovers (latched on entry).
    pub hold_position: Option<[f64; 3]>,
    /// Degraded-mode counters.
    pub counters: DegradedCounters,
}

impl Default for WatchdogState {
    fn default() -> Self {
        // Start in hold: nothing is tracked until a trajectory arrives.
        Self { mode: SafetyMode::HoldPosition, hold_position: None, counters: DegradedCounters::default() }
    }
}

fn fresh(now_ns: u64, stamp_ns: Option<u64>, max_age_ns: u64) -> bool {
    // A stamp from the future counts as fresh (age 0): clocks are the same mission clock.
    stamp_ns.is_some_and(|stamp| now_ns.saturating_sub(stamp) <= max_age_ns)
}

/// Clamps `point` to the area plus margin; counts a clamp when it moved.
pub fn clamp_to_area(limits: &WatchdogLimits, point: [f64; 3], counters: &mut DegradedCounters) -> [f64; 3] {
    let clamped: [f64; 3] = std::array::from_fn(|k| {
        let low = limits.area_min_m[k] - limits.area_margin_m;
        let high = limits.area_max_m[k] + limits.area_margin_m;
        if point[k].is_nan() {
            0.5 * (low + high)
        } else {
            point[k].clamp(low.min(high), high.max(low))
        }
    });
    if clamped != point {
        counters.clamped_set_points += 1;
    }
    clamped
}

/// One watchdog evaluation at `now_ns`. `position` is the measured own position (used to latch the
/// hold point).
pub fn evaluate(
    limits: &WatchdogLimits,
    state: &mut WatchdogState,
    now_ns: u64,
    trajectory_stamp_ns: Option<u64>,
    telemetry_stamp_ns: Option<u64>,
    position: [f64; 3],
) -> Decision {
    let previous = state.mode;
    let telemetry_ok = fresh(now_ns, telemetry_stamp_ns, limits.telemetry_max_age_ns) && position.iter().all(|v| v.is_finite());
    let trajectory_ok = fresh(now_ns, trajectory_stamp_ns, limits.trajectory_max_age_ns);
    let mode = if !telemetry_ok {
        SafetyMode::TelemetryLost
    } else if !trajectory_ok {
        SafetyMode::HoldPosition
    } else {
        SafetyMode::Tracking
    };
    if mode != previous || (mode == SafetyMode::HoldPosition && state.hold_position.is_none()) {
        match mode {
            SafetyMode::TelemetryLost => {
                state.counters.telemetry_lost_entries += 1;
                state.hold_position = None;
                tracing::warn!(now_ns, "telemetry lost: stop commanding, PX4 offboard-loss failsafe takes over");
            }
            SafetyMode::HoldPosition => {
                state.counters.hold_entries += 1;
                state.hold_position = Some(clamp_to_area(limits, position, &mut state.counters));
                tracing::warn!(now_ns, ?position, "trajectory stale: holding position");
            }
            SafetyMode::Tracking => {
                // The initial "nothing yet" state is not a degraded mode unless it was entered.
                if state.counters.hold_entries + state.counters.telemetry_lost_entries > 0 {
                    state.counters.resumptions += 1;
                }
                state.hold_position = None;
                tracing::info!(now_ns, "fresh trajectory: tracking resumed");
            }
        }
    }
    state.mode = mode;
    match mode {
        SafetyMode::TelemetryLost => {
            state.counters.telemetry_lost_steps += 1;
            Decision::StopCommanding
        }
        SafetyMode::HoldPosition => {
            state.counters.hold_steps += 1;
            Decision::Hold { position: state.hold_position.unwrap_or(position) }
        }
        SafetyMode::Tracking => Decision::Track,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn limits() -> WatchdogLimits {
        WatchdogLimits {
            trajectory_max_age_ns: 3000 * MS,
            telemetry_max_age_ns: 500 * MS,
            area_min_m: [0.0, 0.0, 0.0],
            area_max_m: [100.0, 100.0, 20.0],
            area_margin_m: 5.0,
        }
    }

    #[test]
    fn stale_trajectory_holds_within_200_ms_and_resumes() {
        let limits = limits();
        let mut state = WatchdogState::default();
        let trajectory_stamp = 1000 * MS;
        let mut hold_started = None;
        // 50 Hz with an injected clock; telemetry always fresh; the trajectory is never renewed.
        for step in 0..300u64 {
            let now = trajectory_stamp + step * 20 * MS;
            let position = [10.0 + step as f64 * 0.01, 20.0, 5.0];
            let decision = evaluate(&limits, &mut state, now, Some(trajectory_stamp), Some(now), position);
            if let Decision::Hold { position: hold } = decision {
                hold_started.get_or_insert((now, hold));
                // The hold point stays latched.
                assert_eq!(Some(hold), hold_started.map(|h| h.1));
            } else {
                assert_eq!(decision, Decision::Track);
                assert!(hold_started.is_none(), "resumed without a fresh trajectory");
            }
        }
        let (started, _) = hold_started.expect("never held");
        let became_stale = trajectory_stamp + limits.trajectory_max_age_ns;
        assert!(started > became_stale && started <= became_stale + 200 * MS, "hold at {started}");
        assert_eq!(state.counters.hold_entries, 1);
        // A fresh trajectory resumes tracking at once.
        let now = trajectory_stamp + 6000 * MS;
        assert_eq!(evaluate(&limits, &mut state, now, Some(now), Some(now), [0.0; 3]), Decision::Track);
        assert_eq!(state.counters.resumptions, 1);
    }

    #[test]
    fn telemetry_loss_stops_commanding_and_counts() {
        let limits = limits();
        let mut state = WatchdogState::default();
        let now = 10_000 * MS;
        assert_eq!(evaluate(&limits, &mut state, now, Some(now), Some(now), [1.0; 3]), Decision::Track);
        assert_eq!(evaluate(&limits, &mut state, now + 501 * MS, Some(now + 500 * MS), Some(now), [1.0; 3]), Decision::StopCommanding);
        assert_eq!(evaluate(&limits, &mut state, now + 520 * MS, Some(now + 500 * MS), Some(now), [1.0; 3]), Decision::StopCommanding);
        assert_eq!(evaluate(&limits, &mut state, now + 540 * MS, Some(now + 500 * MS), None, [1.0; 3]), Decision::StopCommanding);
        assert_eq!(state.counters.telemetry_lost_entries, 1);
        assert_eq!(state.counters.telemetry_lost_steps, 3);
        // Exactly at the limit is still fresh.
        assert_eq!(evaluate(&limits, &mut state, now + 1000 * MS, Some(now + 1000 * MS), Some(now + 500 * MS), [1.0; 3]), Decision::Track);
        // NaN position counts as lost telemetry.
        assert_eq!(
            evaluate(&limits, &mut state, now + 1000 * MS, Some(now + 1000 * MS), Some(now + 1000 * MS), [f64::NAN; 3]),
            Decision::StopCommanding
        );
    }

    #[test]
    fn no_trajectory_yet_holds_and_clamps() {
        let limits = limits();
        let mut state = WatchdogState::default();
        let d = evaluate(&limits, &mut state, 0, None, Some(0), [-20.0, 50.0, 30.0]);
        assert_eq!(d, Decision::Hold { position: [-5.0, 50.0, 25.0] });
        assert_eq!(state.counters.clamped_set_points, 1);
        let mut counters = DegradedCounters::default();
        assert_eq!(clamp_to_area(&limits, [50.0, 50.0, 10.0], &mut counters), [50.0, 50.0, 10.0]);
        assert_eq!(counters.clamped_set_points, 0);
        assert_eq!(clamp_to_area(&limits, [f64::NAN, 200.0, 10.0], &mut counters), [50.0, 105.0, 10.0]);
        assert_eq!(counters.clamped_set_points, 1);
    }
}
