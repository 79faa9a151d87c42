//! The paper's collision-aware guidance (eq 29–31): error-based preferred velocity, the ORCA
//! velocity closest to it, and the safe set-point.

use crate::orca::{Agent, OrcaSolver};

/// The trajectory's desired state at the control instant (local ENU).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DesiredState {
    /// Desired position ρ, m.
    pub position: [f64; 3],
    /// Desired velocity ρ̇, m/s.
    pub velocity: [f64; 3],
    /// Desired acceleration ρ̈ (feed-forward of eq 32), m/s².
    pub acceleration: [f64; 3],
    /// Stamp of the trajectory this sample comes from (when it was planned), ns since epoch.
    pub stamp_ns: u64,
}

/// Gains and horizons of the guidance law.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuidanceGains {
    /// c_p of eq 31, 1/s.
    pub position_weight_c_p: f64,
    /// c_v of eq 31, dimensionless.
    pub velocity_weight_c_v: f64,
    /// Δτ of eq 30, s.
    pub set_point_step_s: f64,
    /// ORCA time horizon η, s.
    pub time_horizon_s: f64,
    /// Control period (resolves overlaps within one period), s.
    pub dt_s: f64,
}

/// Result of one guidance step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuidanceOutput {
    /// v̂ of eq 31, m/s.
    pub preferred_velocity: [f64; 3],
    /// v⋆ = ρ̇⋆ of eq 29, m/s.
    pub safe_velocity: [f64; 3],
    /// ρ⋆ of eq 30, m.
    pub safe_position: [f64; 3],
}

/// v̂ = c_p (ρ − x) + c_v ρ̇ (eq 31).
pub fn preferred_velocity(desired_position: [f64; 3], desired_velocity: [f64; 3], position: [f64; 3], c_p: f64, c_v: f64) -> [f64; 3] {
    std::array::from_fn(|k| c_p * (desired_position[k] - position[k]) + c_v * desired_velocity[k])
}

/// ρ⋆ = x + v⋆ Δτ (eq 30).
pub fn safe_set_point(position: [f64; 3], safe_velocity: [f64; 3], step_s: f64) -> [f64; 3] {
    std::array::from_fn(|k| position[k] + safe_velocity[k] * step_s)
}

/// Eq 29–31 for one robot: `own` carries its measured position/velocity, radius and max speed.
pub fn guide(solver: &mut OrcaSolver, own: &Agent, neighbours: &[Agent], desired: &DesiredState, gains: &GuidanceGains) -> GuidanceOutput {
    let preferred =
        preferred_velocity(desired.position, desired.velocity, own.position, gains.position_weight_c_p, gains.velocity_weight_c_v);
    let safe_velocity = solver.velocity(own, neighbours, preferred, gains.time_horizon_s, gains.dt_s);
    GuidanceOutput {
        preferred_velocity: preferred,
        safe_velocity,
        safe_position: safe_set_point(own.position, safe_velocity, gains.set_point_step_s),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preferred_velocity_by_hand() {
        let v = preferred_velocity([1.0, 2.0, 3.0], [0.5, 0.0, -1.0], [0.0, 0.0, 0.0], 2.0, 0.5);
        assert_eq!(v, [2.25, 4.0, 5.5]);
        assert_eq!(safe_set_point([1.0, 1.0, 1.0], [1.0, -2.0, 0.0], 0.1), [1.1, 0.8, 1.0]);
    }

    #[test]
    fn no_neighbours_follows_preferred_and_neighbour_deflects() {
        let gains =
            GuidanceGains { position_weight_c_p: 1.0, velocity_weight_c_v: 1.0, set_point_step_s: 0.1, time_horizon_s: 5.0, dt_s: 0.02 };
        let own = Agent { position: [0.0; 3], velocity: [1.0, 0.0, 0.0], radius_m: 2.5, max_speed_m_s: 3.5 };
        let desired = DesiredState { position: [0.0; 3], velocity: [1.0, 0.0, 0.0], acceleration: [0.0; 3], stamp_ns: 0 };
        let mut solver = OrcaSolver::default();
        let out = guide(&mut solver, &own, &[], &desired, &gains);
        assert_eq!(out.safe_velocity, [1.0, 0.0, 0.0]);
        assert_eq!(out.safe_position, [0.1, 0.0, 0.0]);
        // A robot 8 m ahead flying towards us: the safe velocity must differ from the preferred one.
        let other = Agent { position: [8.0, 0.0, 0.0], velocity: [-1.0, 0.0, 0.0], radius_m: 2.5, max_speed_m_s: 3.5 };
        let out = guide(&mut solver, &own, &[other], &desired, &gains);
        assert!(out.safe_velocity[0] < 1.0 - 1e-3, "{:?}", out.safe_velocity);
    }
}
