//! Robot position at a sample's stamp, interpolated from a short history of vehicle states.
//!
//! Between two states the position is the cubic Hermite interpolant of their positions and
//! velocities (exact for constant acceleration); after the newest state it is extrapolated
//! with the newest velocity for at most `max_extrapolation`.

use std::collections::VecDeque;

/// One vehicle state (the fields of `VehicleState` the interpolator needs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSample {
    /// When the state is valid (ns).
    pub stamp_ns: u64,
    /// Position in the local ENU frame (m).
    pub position_m: [f64; 3],
    /// Velocity in the local ENU frame (m/s).
    pub velocity_m_s: [f64; 3],
}

/// Why no position is available.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PoseError {
    /// No vehicle state received yet.
    #[error("no vehicle state yet")]
    Empty,
    /// The stamp is older than the history.
    #[error("stamp older than the pose history")]
    TooOld,
    /// The stamp is further after the newest state than the extrapolation limit.
    #[error("stamp too far after the newest vehicle state")]
    TooNew,
}

/// Why a vehicle state was not stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PushError {
    /// A position or velocity component is NaN or infinite.
    #[error("non-finite vehicle state")]
    NonFinite,
    /// Not newer than the newest stored state.
    #[error("vehicle state out of order")]
    OutOfOrder,
}

/// Ring buffer of recent vehicle states.
#[derive(Debug, Clone)]
pub struct PoseHistory {
    samples: VecDeque<VehicleSample>,
    capacity: usize,
    max_extrapolation_ns: u64,
}

impl PoseHistory {
    /// A history of at most `capacity` states (≥ 2) extrapolating at most `max_extrapolation_s`.
    pub fn new(capacity: usize, max_extrapolation_s: f64) -> Self {
        let capacity = capacity.max(2);
        let max_extrapolation_ns =
            if max_extrapolation_s.is_finite() && max_extrapolation_s > 0.0 { (max_extrapolation_s * 1e9) as u64 } else { 0 };
        Self { samples: VecDeque::with_capacity(capacity), capacity, max_extrapolation_ns }
    }

    /// Number of stored states.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// No state stored.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Store a state (must be finite and newer than the newest; a repeat of the newest is
    /// accepted and stored once).
    pub fn push(&mut self, sample: VehicleSample) -> Result<(), PushError> {
        if !sample.position_m.iter().chain(&sample.velocity_m_s).all(|v| v.is_finite()) {
            return Err(PushError::NonFinite);
        }
        if let Some(last) = self.samples.back() {
            // VehicleState repeats its position at the attitude rate (50 Hz) between GPS fixes
            // (10 Hz), stamped with the fix: nothing new, not an error.
            if *last == sample {
                return Ok(());
            }
            if sample.stamp_ns <= last.stamp_ns {
                return Err(PushError::OutOfOrder);
            }
        }
        if self.samples.len() == self.capacity {
            self.samples.pop_front();
        }
        self.samples.push_back(sample);
        Ok(())
    }

    /// Position (m) at `stamp_ns`.
    pub fn position_at(&self, stamp_ns: u64) -> Result<[f64; 3], PoseError> {
        let (Some(first), Some(last)) = (self.samples.front(), self.samples.back()) else {
            return Err(PoseError::Empty);
        };
        if stamp_ns < first.stamp_ns {
            return Err(PoseError::TooOld);
        }
        if stamp_ns >= last.stamp_ns {
            let ahead_ns = stamp_ns - last.stamp_ns;
            if ahead_ns > self.max_extrapolation_ns {
                return Err(PoseError::TooNew);
            }
            let dt = ahead_ns as f64 * 1e-9;
            return Ok(std::array::from_fn(|i| last.position_m[i] + last.velocity_m_s[i] * dt));
        }
        // first index whose stamp is > stamp_ns; ≥ 1 because first.stamp_ns ≤ stamp_ns
        let upper = self.samples.partition_point(|s| s.stamp_ns <= stamp_ns);
        let (Some(a), Some(b)) = (self.samples.get(upper.wrapping_sub(1)), self.samples.get(upper)) else {
            return Err(PoseError::TooOld);
        };
        let h = (b.stamp_ns - a.stamp_ns) as f64 * 1e-9;
        let s = (stamp_ns - a.stamp_ns) as f64 * 1e-9 / h;
        let (s2, s3) = (s * s, s * s * s);
        let h00 = 2.0 * s3 - 3.0 * s2 + 1.0;
        let h10 = s3 - 2.0 * s2 + s;
        let h01 = -2.0 * s3 + 3.0 * s2;
        let h11 = s3 - s2;
        Ok(std::array::from_fn(|i| {
            h00 * a.position_m[i] + h10 * h * a.velocity_m_s[i] + h01 * b.position_m[i] + h11 * h * b.velocity_m_s[i]
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn ballistic(t: f64) -> VehicleSample {
        // p = p0 + v0 t + a t²/2 per axis
        let p0 = [1.0, -2.0, 3.0];
        let v0 = [0.5, 1.5, -0.2];
        let acc = [0.3, -0.1, 0.05];
        VehicleSample {
            stamp_ns: (t * 1e9) as u64,
            position_m: std::array::from_fn(|i| p0[i] + v0[i] * t + 0.5 * acc[i] * t * t),
            velocity_m_s: std::array::from_fn(|i| v0[i] + acc[i] * t),
        }
    }

    proptest! {
        #[test]
        fn hermite_is_exact_for_constant_acceleration(query in 0.0f64..9.0, gaps in proptest::collection::vec(0.02f64..1.5, 6..12)) {
            let mut h = PoseHistory::new(64, 0.5);
            let mut t = 0.0;
            let mut last = 0;
            for g in gaps {
                let s = ballistic(t);
                last = s.stamp_ns;
                h.push(s).unwrap();
                t += g;
            }
            let q = (query * 1e9) as u64;
            match h.position_at(q) {
                Ok(_) if q > last => {} // extrapolated: not exact by design
                Ok(p) => {
                    let truth = ballistic(q as f64 * 1e-9);
                    for i in 0..3 {
                        prop_assert!((p[i] - truth.position_m[i]).abs() < 1e-6);
                    }
                }
                Err(e) => prop_assert!(q > last, "{e}"),
            }
        }
    }

    #[test]
    fn limits() {
        let mut h = PoseHistory::new(3, 0.5);
        assert_eq!(h.position_at(0), Err(PoseError::Empty));
        for k in 1..=5 {
            h.push(ballistic(k as f64)).unwrap();
        }
        assert_eq!(h.len(), 3);
        assert_eq!(h.position_at(2_000_000_000), Err(PoseError::TooOld));
        assert_eq!(h.position_at(5_600_000_000), Err(PoseError::TooNew));
        let p = h.position_at(5_500_000_000).unwrap();
        let v = ballistic(5.0);
        assert_relative_eq!(p[0], v.position_m[0] + 0.5 * v.velocity_m_s[0]);
        assert_eq!(h.push(ballistic(4.0)), Err(PushError::OutOfOrder));
        // the newest state again (a repeat between fixes) is accepted and stored once
        let newest = *h.samples.back().unwrap();
        let stored = h.len();
        assert_eq!(h.push(newest), Ok(()));
        assert_eq!(h.len(), stored);
        // the same stamp with another position is still out of order
        assert_eq!(h.push(VehicleSample { position_m: [9.0; 3], ..newest }), Err(PushError::OutOfOrder));
        let mut bad = ballistic(9.0);
        bad.velocity_m_s[1] = f64::NAN;
        assert_eq!(h.push(bad), Err(PushError::NonFinite));
    }
}
