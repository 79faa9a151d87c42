//! Team neighbours for ORCA: the latest received state of each other robot, extrapolated at constant
//! velocity to the control instant; states older than a configured age are ignored.

use crate::orca::Agent;

/// One received neighbour state (from the radio's `NeighborState`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeighbourObservation {
    /// Which robot this is.
    pub agent_id: u32,
    /// Position at `stamp_ns`, local ENU, m.
    pub position: [f64; 3],
    /// Velocity at `stamp_ns`, local ENU, m/s.
    pub velocity: [f64; 3],
    /// When the state was valid, ns since mission epoch.
    pub stamp_ns: u64,
}

/// Counts from one prediction pass.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NeighbourCounts {
    /// Neighbours handed to ORCA.
    pub used: u64,
    /// Ignored because older than the maximum age.
    pub stale: u64,
    /// Ignored because non-finite, stamped too far in the future, or our own id.
    pub rejected: u64,
}

/// Extrapolates `observations` to `now_ns` and appends them as ORCA agents to `out`.
///
/// A state is used when `now − stamp ≤ max_age_ns`; states stamped in the future by at most
/// `max_age_ns` (clock skew between robots) are extrapolated backwards, later ones are rejected.
/// `own_agent_id` is skipped (a robot must not avoid itself). Only the newest state per agent is
/// used when several are given.
pub fn predict_neighbours(
    observations: &[NeighbourObservation],
    own_agent_id: u32,
    now_ns: u64,
    max_age_ns: u64,
    radius_m: f64,
    max_speed_m_s: f64,
    out: &mut Vec<Agent>,
) -> NeighbourCounts {
    let mut counts = NeighbourCounts::default();
    for (index, observation) in observations.iter().enumerate() {
        // Keep only the newest state of each agent (later index wins on equal stamps).
        let superseded = observations.iter().enumerate().any(|(other_index, other)| {
            other.agent_id == observation.agent_id
                && other_index != index
                && (other.stamp_ns > observation.stamp_ns || (other.stamp_ns == observation.stamp_ns && other_index > index))
        });
        if superseded {
            continue;
        }
        let finite = observation.position.iter().chain(observation.velocity.iter()).all(|v| v.is_finite());
        if observation.agent_id == own_agent_id || !finite {
            counts.rejected += 1;
            continue;
        }
        let age_s = if now_ns >= observation.stamp_ns {
            let age_ns = now_ns - observation.stamp_ns;
            if age_ns > max_age_ns {
                counts.stale += 1;
                continue;
            }
            age_ns as f64 * 1e-9
        } else {
            let lead_ns = observation.stamp_ns - now_ns;
            if lead_ns > max_age_ns {
                counts.rejected += 1;
                continue;
            }
            -(lead_ns as f64) * 1e-9
        };
        let mut position = observation.position;
        for (p, v) in position.iter_mut().zip(observation.velocity.iter()) {
            *p += v * age_s;
        }
        out.push(Agent { position, velocity: observation.velocity, radius_m, max_speed_m_s });
        counts.used += 1;
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;

    fn observation(agent_id: u32, stamp_ns: u64) -> NeighbourObservation {
        NeighbourObservation { agent_id, position: [1.0, 2.0, 3.0], velocity: [2.0, 0.0, -1.0], stamp_ns }
    }

    #[test]
    fn extrapolates_by_velocity_and_drops_stale() {
        let mut out = Vec::new();
        let now = 10_000_000_000;
        let observations = [observation(2, now - 500_000_000), observation(3, now - 2_000_000_000)];
        let counts = predict_neighbours(&observations, 1, now, 1_000_000_000, 2.5, 3.5, &mut out);
        assert_eq!(counts, NeighbourCounts { used: 1, stale: 1, rejected: 0 });
        assert_eq!(out.len(), 1);
        // 0.5 s at (2, 0, −1) m/s.
        assert_eq!(out[0].position, [2.0, 2.0, 2.5]);
        assert_eq!(out[0].radius_m, 2.5);
    }

    #[test]
    fn rejects_self_nan_future_and_keeps_newest() {
        let mut out = Vec::new();
        let now = 10_000_000_000;
        let mut nan = observation(4, now);
        nan.velocity[1] = f64::NAN;
        let observations = [
            observation(1, now),
            nan,
            observation(5, now + 5_000_000_000),
            observation(6, now - 100_000_000),
            observation(6, now - 200_000_000),
        ];
        let counts = predict_neighbours(&observations, 1, now, 1_000_000_000, 2.5, 3.5, &mut out);
        assert_eq!(counts, NeighbourCounts { used: 1, stale: 0, rejected: 3 });
        assert!((out[0].position[0] - 1.2).abs() < 1e-12);
    }
}
