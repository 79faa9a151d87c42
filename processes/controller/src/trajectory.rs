//! The planner's piecewise-polynomial trajectory (an `ipc_types::Trajectory` message), validated
//! once on arrival and evaluated at the control instant for the desired position, velocity and
//! acceleration (ρ, ρ̇, ρ̈ of eq 29–32).
//!
//! Segment `i` covers `[start + Σ_{j<i} T_j, start + Σ_{j≤i} T_j]`; on it
//! `ρ_d(t) = Σ_k c[i][d][k] · t^k` in the segment's local time `t ∈ [0, T_i]` (s), ascending powers
//! (the trajectory planner's convention). Before the start the vehicle is asked to wait at the
//! first point, after the end to hover at the last one (velocity and acceleration zero).

use crate::guidance::DesiredState;
use ipc_types::{MAX_POLY_COEFFS, MAX_SEGMENTS};

/// Why a trajectory message was refused (the previous trajectory stays in force).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    /// No segment at all.
    #[error("trajectory has no segment")]
    Empty,
    /// More segments than the message can hold.
    #[error("segment_count {0} exceeds {MAX_SEGMENTS}")]
    TooManySegments(u32),
    /// Zero coefficients, or more than the message can hold.
    #[error("coefficient_count {0} not in 1..={MAX_POLY_COEFFS}")]
    BadCoefficientCount(u32),
    /// A duration is not finite and positive.
    #[error("segment {0} has a non-finite or non-positive duration")]
    BadDuration(usize),
    /// A coefficient is not finite.
    #[error("segment {0} has a non-finite coefficient")]
    NonFiniteCoefficient(usize),
}

/// One validated segment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// T_i, s.
    pub duration_s: f64,
    /// Ascending-power coefficients per axis (ENU), only the first `coefficient_count` used.
    pub coefficients: [[f64; MAX_POLY_COEFFS]; 3],
}

/// A validated trajectory, ready to evaluate.
#[derive(Debug, Clone, PartialEq)]
pub struct PolynomialTrajectory {
    /// When it was planned (the message's `header.stamp_ns`): the watchdog's age reference.
    pub stamp_ns: u64,
    /// Origin stamp of the causal chain (the message's `header.origin_ns`).
    pub origin_ns: u64,
    /// When the first segment starts, ns since mission epoch.
    pub start_ns: u64,
    /// Coefficients per segment and axis in use.
    pub coefficient_count: usize,
    /// The segments, in time order.
    pub segments: Vec<Segment>,
}

/// Value, first and second derivative of `Σ_k c[k] t^k` at `t` (Horner, one pass).
pub fn polynomial_with_derivatives(coefficients: &[f64], t: f64) -> [f64; 3] {
    let (mut p, mut dp, mut ddp) = (0.0, 0.0, 0.0);
    for &c in coefficients.iter().rev() {
        ddp = ddp * t + 2.0 * dp;
        dp = dp * t + p;
        p = p * t + c;
    }
    [p, dp, ddp]
}

impl PolynomialTrajectory {
    /// Validates a message: counts in range, durations finite and positive, coefficients finite.
    pub fn from_message(message: &ipc_types::Trajectory) -> Result<Self, TrajectoryError> {
        let segment_count = message.segment_count;
        if segment_count == 0 {
            return Err(TrajectoryError::Empty);
        }
        if segment_count as usize > MAX_SEGMENTS {
            return Err(TrajectoryError::TooManySegments(segment_count));
        }
        let coefficient_count = message.coefficient_count as usize;
        if coefficient_count == 0 || coefficient_count > MAX_POLY_COEFFS {
            return Err(TrajectoryError::BadCoefficientCount(message.coefficient_count));
        }
        let mut segments = Vec::with_capacity(segment_count as usize);
        for (index, (&duration_s, coefficients)) in
            message.durations_s.iter().zip(message.coefficients.iter()).take(segment_count as usize).enumerate()
        {
            if !(duration_s.is_finite() && duration_s > 0.0) {
                return Err(TrajectoryError::BadDuration(index));
            }
            let mut used = [[0.0; MAX_POLY_COEFFS]; 3];
            for (axis_out, axis_in) in used.iter_mut().zip(coefficients.iter()) {
                for (o, &c) in axis_out.iter_mut().zip(axis_in.iter()).take(coefficient_count) {
                    if !c.is_finite() {
                        return Err(TrajectoryError::NonFiniteCoefficient(index));
                    }
                    *o = c;
                }
            }
            segments.push(Segment { duration_s, coefficients: used });
        }
        Ok(Self {
            stamp_ns: message.header.stamp_ns,
            origin_ns: message.header.origin_ns,
            start_ns: message.start_ns,
            coefficient_count,
            segments,
        })
    }

    /// Total duration, s.
    pub fn duration_s(&self) -> f64 {
        self.segments.iter().map(|s| s.duration_s).sum()
    }

    /// The desired state at `now_ns` (stamped with the trajectory's `stamp_ns`). Before the start:
    /// the first point at rest; after the end: the last point at rest.
    pub fn evaluate(&self, now_ns: u64) -> Option<DesiredState> {
        let first = self.segments.first()?;
        let last = self.segments.last()?;
        if now_ns < self.start_ns {
            return Some(self.sample(first, 0.0, false));
        }
        // Local time from the integer elapsed time keeps precision over long missions.
        let mut local_s = (now_ns - self.start_ns) as f64 * 1e-9;
        for segment in &self.segments {
            if local_s <= segment.duration_s {
                return Some(self.sample(segment, local_s, true));
            }
            local_s -= segment.duration_s;
        }
        Some(self.sample(last, last.duration_s, false))
    }

    fn sample(&self, segment: &Segment, t: f64, moving: bool) -> DesiredState {
        let mut state = DesiredState { position: [0.0; 3], velocity: [0.0; 3], acceleration: [0.0; 3], stamp_ns: self.stamp_ns };
        for (axis, coefficients) in segment.coefficients.iter().enumerate() {
            let used = coefficients.get(..self.coefficient_count).unwrap_or(coefficients);
            let [p, v, a] = polynomial_with_derivatives(used, t);
            state.position[axis] = p;
            if moving {
                state.velocity[axis] = v;
                state.acceleration[axis] = a;
            }
        }
        state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn message(segments: &[(f64, [[f64; 4]; 3])], start_ns: u64) -> Box<ipc_types::Trajectory> {
        let mut m = ipc_types::boxed_zeroed::<ipc_types::Trajectory>();
        m.header.stamp_ns = 7;
        m.start_ns = start_ns;
        m.segment_count = segments.len() as u32;
        m.coefficient_count = 4;
        for (i, (duration, axes)) in segments.iter().enumerate() {
            m.durations_s[i] = *duration;
            for (axis, c) in axes.iter().enumerate() {
                m.coefficients[i][axis][..4].copy_from_slice(c);
            }
        }
        m
    }

    #[test]
    fn horner_derivatives_match_a_hand_polynomial() {
        // p(t) = 1 − 2t + 3t² + 0.5t³: p(2) = 1 − 4 + 12 + 4 = 13, p'(2) = −2 + 12 + 6 = 16, p''(2) = 6 + 6 = 12.
        assert_eq!(polynomial_with_derivatives(&[1.0, -2.0, 3.0, 0.5], 2.0), [13.0, 16.0, 12.0]);
        assert_eq!(polynomial_with_derivatives(&[4.0], 9.0), [4.0, 0.0, 0.0]);
        assert_eq!(polynomial_with_derivatives(&[], 1.0), [0.0, 0.0, 0.0]);
    }

    #[test]
    fn evaluates_segments_in_local_time() {
        // Segment 0 (2 s): x = t², y = 1, z = 10 + t³. Segment 1 (1 s): x = 4 + 4t, y = 1 − t, z = 18.
        let m = message(
            &[
                (2.0, [[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [10.0, 0.0, 0.0, 1.0]]),
                (1.0, [[4.0, 4.0, 0.0, 0.0], [1.0, -1.0, 0.0, 0.0], [18.0, 0.0, 0.0, 0.0]]),
            ],
            5 * S,
        );
        let trajectory = PolynomialTrajectory::from_message(&m).unwrap();
        assert_eq!(trajectory.duration_s(), 3.0);
        // t = 1.5 s into segment 0.
        let d = trajectory.evaluate(5 * S + 1_500_000_000).unwrap();
        assert_eq!(d.position, [2.25, 1.0, 10.0 + 3.375]);
        assert_eq!(d.velocity, [3.0, 0.0, 3.0 * 2.25]);
        assert_eq!(d.acceleration, [2.0, 0.0, 6.0 * 1.5]);
        assert_eq!(d.stamp_ns, 7);
        // t = 0.25 s into segment 1.
        let d = trajectory.evaluate(5 * S + 2_250_000_000).unwrap();
        assert!((d.position[0] - 5.0).abs() < 1e-12 && (d.position[1] - 0.75).abs() < 1e-12, "{d:?}");
        assert!((d.velocity[0] - 4.0).abs() < 1e-12 && (d.velocity[1] + 1.0).abs() < 1e-12);
        // Before the start: the first point, at rest. After the end: the last point, at rest.
        let d = trajectory.evaluate(S).unwrap();
        assert_eq!((d.position, d.velocity, d.acceleration), ([0.0, 1.0, 10.0], [0.0; 3], [0.0; 3]));
        let d = trajectory.evaluate(100 * S).unwrap();
        assert_eq!((d.position, d.velocity), ([8.0, 0.0, 18.0], [0.0; 3]));
    }

    #[test]
    fn invalid_messages_are_refused() {
        let good = message(&[(1.0, [[0.0; 4]; 3])], 0);
        assert!(PolynomialTrajectory::from_message(&good).is_ok());
        let mut m = good.clone();
        m.segment_count = 0;
        assert_eq!(PolynomialTrajectory::from_message(&m), Err(TrajectoryError::Empty));
        m.segment_count = 11;
        assert_eq!(PolynomialTrajectory::from_message(&m), Err(TrajectoryError::TooManySegments(11)));
        let mut m = good.clone();
        m.coefficient_count = 13;
        assert!(matches!(PolynomialTrajectory::from_message(&m), Err(TrajectoryError::BadCoefficientCount(13))));
        let mut m = good.clone();
        m.durations_s[0] = f64::NAN;
        assert_eq!(PolynomialTrajectory::from_message(&m), Err(TrajectoryError::BadDuration(0)));
        let mut m = good.clone();
        m.coefficients[0][2][3] = f64::INFINITY;
        assert_eq!(PolynomialTrajectory::from_message(&m), Err(TrajectoryError::NonFiniteCoefficient(0)));
        // Garbage beyond coefficient_count is ignored.
        let mut m = good;
        m.coefficients[0][0][11] = f64::NAN;
        assert!(PolynomialTrajectory::from_message(&m).is_ok());
    }
}
