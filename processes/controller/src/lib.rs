//! DeMAIT controller stage (paper section 4.4): ORCA collision avoidance with the paper's
//! error-based preferred velocity (eq 29–31), the cascaded flight controller (eq 32–33), the PX4
//! offboard link over MAVLink 2, and the safety watchdog.
//!
//! Everything here is pure: time comes in as `now_ns`, bytes in and out as slices. The process
//! shell (`src/main.rs`) owns the transports and iceoryx2.
#![warn(missing_docs)]

pub mod bench;
pub mod flight;
pub mod frames;
pub mod guidance;
pub mod mavlink_link;
pub mod neighbours;
pub mod orca;
pub mod stage;
pub mod tool;
pub mod trajectory;
pub mod transport;
pub mod watchdog;

pub use guidance::DesiredState;
pub use mavlink_link::{MavlinkLink, SetpointMode, VehicleState};
pub use neighbours::NeighbourObservation;

use flight::FlightGains;
use guidance::{GuidanceGains, GuidanceOutput};
use orca::{Agent, OrcaSolver, VerticalLimit};
use serde::{Deserialize, Serialize};
use watchdog::{Decision, SafetyMode, WatchdogLimits, WatchdogState};

/// Controller configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Own agent id (skipped among neighbours). 0: overridden per robot by the launch file.
    pub agent_id: u32,
    /// K_p of eq 32, N/m. 3.0: with ρ⋆ = x + v⋆Δτ this term is K_p·Δτ·v⋆ = 0.3·v⋆ N, a small
    /// velocity feed-forward; position feedback comes from c_p (figure-eight closed loop: 0.074 m RMS).
    pub position_gain_k_p_n_m: f64,
    /// K_v of eq 32, N·s/m. 6.0 = m·4 s⁻¹: a 0.25 s velocity time constant, 5× slower than the
    /// attitude loop (τ_c 0.15 s + PX4 rate loop 0.05 s) so the cascade stays separated.
    pub velocity_gain_k_v_n_s_m: f64,
    /// c_p of eq 31, 1/s. 1.2: with K = K_pΔτ + K_v = 6.3 the position error obeys
    /// m ë + K_v ė + K c_p e = 0, ω_n = 2.25 rad/s, ζ = 0.89 (well damped).
    pub position_weight_c_p: f64,
    /// c_v of eq 31. 0.952 = K_v/(K_pΔτ + K_v): the value for which a constant-velocity ramp is
    /// tracked with zero steady lag (derived from the error equation above).
    pub velocity_weight_c_v: f64,
    /// Δτ of eq 30, s. 0.1: five control periods; large enough that ρ⋆ is a meaningful set-point
    /// for the position-target mode, small enough that K_pΔτ stays a minor term.
    pub set_point_step_s: f64,
    /// Vehicle mass m, kg. 1.5: the simulator's quadrotor (`sim::quadrotor::QuadrotorParams`).
    pub mass_kg: f64,
    /// Gravity g, m/s². 9.81, as in the simulator.
    pub gravity_m_s2: f64,
    /// Normalized thrust at hover. 0.5: thrust-to-weight 2 (simulator default; PX4 MPC_THR_HOVER).
    pub hover_thrust_normalized: f64,
    /// τ_c of eq 33, s. 0.15: three times the 0.05 s rate-loop time constant of the vehicle.
    pub attitude_time_constant_s: f64,
    /// Largest tilt of the thrust axis, rad. 0.6 (34°): ample for 3.5 m/s, below PX4 MPC_TILTMAX_AIR 45°.
    pub max_tilt_rad: f64,
    /// Largest commanded body rate, rad/s. 3.0: under PX4's 220 °/s (3.8 rad/s) rate limit.
    pub max_body_rate_rad_s: f64,
    /// Fixed yaw of the trajectory's fourth dimension, rad (ENU, CCW from east). 0: facing east.
    pub yaw_rad: f64,
    /// Avoidance radius of every robot, m. 2.5: the paper's value (section 5).
    pub radius_m: f64,
    /// Largest ORCA speed, m/s. 3.5: the paper's robots' maximum speed.
    pub max_speed_m_s: f64,
    /// ORCA time horizon η, s. 5.0: at a 7 m/s closing speed avoidance starts 35 m out, well
    /// before the 5 m diameter; the circle-swap tests pass with it for 2, 5 and 10 robots.
    pub orca_time_horizon_s: f64,
    /// Largest |v_z| ORCA commands while it avoids a neighbour, m/s. 1.5: well inside the
    /// 3.5 m/s speed sphere, a gentle climb or descent next to teammates (`orca::VerticalLimit`).
    pub orca_max_vertical_speed_m_s: f64,
    /// Largest change ORCA makes to the preferred v_z while it avoids, m/s. 0.5: the paper's team
    /// flies at one altitude, so avoidance is resolved horizontally, with a small vertical share
    /// left for encounters that are not planar.
    pub orca_max_vertical_deviation_m_s: f64,
    /// Neighbour states older than this are ignored, s. 2.0: about four missed radio updates at
    /// the gateway's 2 Hz; older states extrapolated at constant velocity drift by metres.
    pub neighbour_max_age_s: f64,
    /// Trajectory older than this → hold position, s. 6.0: three missed replans at f_p = 0.5 Hz.
    pub trajectory_max_age_s: f64,
    /// Own telemetry older than this → stop commanding, s. 0.5: PX4 streams attitude at ≥ 50 Hz,
    /// so this is > 25 lost messages; matches PX4's COM_OF_LOSS_T default.
    pub telemetry_max_age_s: f64,
    /// Control rate, Hz. 50: the minimum for offboard set-points (PX4 needs > 2 Hz).
    pub rate_hz: f64,
    /// Which set-point the autopilot receives.
    pub mode: SetpointMode,
    /// Search area lower corner, ENU m. Placeholder: the mission file sets the real area.
    pub area_min_m: [f64; 3],
    /// Search area upper corner, ENU m. Placeholder: the mission file sets the real area.
    pub area_max_m: [f64; 3],
    /// Allowed excursion beyond the area, m. 5.0: two avoidance radii, room to sidestep at the edge.
    pub area_margin_m: f64,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            agent_id: 0,
            position_gain_k_p_n_m: 3.0,
            velocity_gain_k_v_n_s_m: 6.0,
            position_weight_c_p: 1.2,
            velocity_weight_c_v: 6.0 / 6.3,
            set_point_step_s: 0.1,
            mass_kg: 1.5,
            gravity_m_s2: 9.81,
            hover_thrust_normalized: 0.5,
            attitude_time_constant_s: 0.15,
            max_tilt_rad: 0.6,
            max_body_rate_rad_s: 3.0,
            yaw_rad: 0.0,
            radius_m: 2.5,
            max_speed_m_s: 3.5,
            orca_time_horizon_s: 5.0,
            orca_max_vertical_speed_m_s: 1.5,
            orca_max_vertical_deviation_m_s: 0.5,
            neighbour_max_age_s: 2.0,
            trajectory_max_age_s: 6.0,
            telemetry_max_age_s: 0.5,
            rate_hz: 50.0,
            mode: SetpointMode::AttitudeRates,
            area_min_m: [-100.0, -100.0, 0.0],
            area_max_m: [100.0, 100.0, 30.0],
            area_margin_m: 5.0,
        }
    }
}

/// Invalid configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A value that must be finite and positive is not.
    #[error("{0} must be finite and > 0")]
    NotPositive(&'static str),
    /// The area's lower corner is not below its upper corner.
    #[error("area_min_m must be below area_max_m on every axis")]
    BadArea,
}

impl Config {
    /// Checks every value the control law divides by or relies on.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("mass_kg", self.mass_kg),
            ("gravity_m_s2", self.gravity_m_s2),
            ("hover_thrust_normalized", self.hover_thrust_normalized),
            ("attitude_time_constant_s", self.attitude_time_constant_s),
            ("max_tilt_rad", self.max_tilt_rad),
            ("max_body_rate_rad_s", self.max_body_rate_rad_s),
            ("radius_m", self.radius_m),
            ("max_speed_m_s", self.max_speed_m_s),
            ("orca_time_horizon_s", self.orca_time_horizon_s),
            ("orca_max_vertical_speed_m_s", self.orca_max_vertical_speed_m_s),
            ("orca_max_vertical_deviation_m_s", self.orca_max_vertical_deviation_m_s),
            ("neighbour_max_age_s", self.neighbour_max_age_s),
            ("trajectory_max_age_s", self.trajectory_max_age_s),
            ("telemetry_max_age_s", self.telemetry_max_age_s),
            ("rate_hz", self.rate_hz),
            ("set_point_step_s", self.set_point_step_s),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError::NotPositive(name));
            }
        }
        if self.hover_thrust_normalized > 1.0 || self.max_tilt_rad >= std::f64::consts::FRAC_PI_2 {
            return Err(ConfigError::NotPositive("hover_thrust_normalized ≤ 1 and max_tilt_rad < π/2"));
        }
        let gains = [
            self.position_gain_k_p_n_m,
            self.velocity_gain_k_v_n_s_m,
            self.position_weight_c_p,
            self.velocity_weight_c_v,
            self.area_margin_m,
            self.yaw_rad,
        ];
        if gains.iter().any(|g| !g.is_finite()) {
            return Err(ConfigError::NotPositive("gains"));
        }
        if (0..3).any(|k| !(self.area_min_m[k] < self.area_max_m[k])) {
            return Err(ConfigError::BadArea);
        }
        Ok(())
    }

    fn period_s(&self) -> f64 {
        1.0 / self.rate_hz
    }

    fn flight_gains(&self) -> FlightGains {
        FlightGains {
            position_gain_n_m: self.position_gain_k_p_n_m,
            velocity_gain_n_s_m: self.velocity_gain_k_v_n_s_m,
            mass_kg: self.mass_kg,
            gravity_m_s2: self.gravity_m_s2,
            attitude_time_constant_s: self.attitude_time_constant_s,
            max_tilt_rad: self.max_tilt_rad,
            max_body_rate_rad_s: self.max_body_rate_rad_s,
            hover_thrust_normalized: self.hover_thrust_normalized,
            yaw_rad: self.yaw_rad,
        }
    }

    fn guidance_gains(&self) -> GuidanceGains {
        GuidanceGains {
            position_weight_c_p: self.position_weight_c_p,
            velocity_weight_c_v: self.velocity_weight_c_v,
            set_point_step_s: self.set_point_step_s,
            time_horizon_s: self.orca_time_horizon_s,
            dt_s: self.period_s(),
        }
    }

    fn watchdog_limits(&self) -> WatchdogLimits {
        WatchdogLimits {
            trajectory_max_age_ns: seconds_to_ns(self.trajectory_max_age_s),
            telemetry_max_age_ns: seconds_to_ns(self.telemetry_max_age_s),
            area_min_m: self.area_min_m,
            area_max_m: self.area_max_m,
            area_margin_m: self.area_margin_m,
        }
    }
}

fn seconds_to_ns(seconds: f64) -> u64 {
    (seconds * 1e9).clamp(0.0, u64::MAX as f64) as u64
}

/// A set-point for the autopilot, already in ENU/FLU (the MAVLink link converts it to NED/FRD).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// Body rates (FLU) + normalized thrust (default mode), and the desired attitude.
    RateThrust {
        /// rad/s, FLU.
        body_rates_rad_s: [f64; 3],
        /// [0, 1].
        thrust_normalized: f64,
        /// Desired attitude, (w, x, y, z) ENU world_from_body.
        attitude: [f64; 4],
    },
    /// Position target (configured mode): ρ⋆, ρ̇⋆, ρ̈ in ENU.
    Position {
        /// m.
        position: [f64; 3],
        /// m/s.
        velocity: [f64; 3],
        /// m/s².
        acceleration: [f64; 3],
        /// rad, ENU (CCW from east).
        yaw_rad: f64,
    },
}

/// What to send to the autopilot this step: a set-point, or `None` — send nothing (telemetry
/// lost), so PX4's offboard-loss failsafe takes over.
pub type Command = Option<Setpoint>;

/// Monotonic controller counters (for the health message).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ControllerCounters {
    /// Steps run.
    pub steps: u64,
    /// Steps in which ORCA changed the preferred velocity (by > 1 mm/s).
    pub orca_adjusted_steps: u64,
    /// Neighbour states used.
    pub neighbours_used: u64,
    /// Neighbour states ignored as stale.
    pub neighbours_stale: u64,
    /// Neighbour states rejected (own id, non-finite, far future).
    pub neighbours_rejected: u64,
    /// Desired states rejected as non-finite (treated as no trajectory).
    pub desired_rejected: u64,
    /// Degraded modes (hold, telemetry lost, clamps).
    pub degraded: watchdog::DegradedCounters,
}

/// The controller stage's algorithm (see the crate docs).
pub struct Controller {
    config: Config,
    solver: OrcaSolver,
    watchdog: WatchdogState,
    neighbour_agents: Vec<Agent>,
    counters: ControllerCounters,
    last_guidance: Option<GuidanceOutput>,
}

impl Controller {
    /// A controller; fails on an invalid configuration.
    pub fn new(config: Config) -> Result<Self, ConfigError> {
        config.validate()?;
        let vertical = VerticalLimit {
            max_vertical_speed_m_s: config.orca_max_vertical_speed_m_s,
            max_vertical_deviation_m_s: config.orca_max_vertical_deviation_m_s,
        };
        Ok(Self {
            config,
            solver: OrcaSolver::with_capacity(16).with_vertical_limit(vertical),
            watchdog: WatchdogState::default(),
            neighbour_agents: Vec::with_capacity(16),
            counters: ControllerCounters::default(),
            last_guidance: None,
        })
    }

    /// Configuration in use.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// Counters so far.
    pub fn counters(&self) -> ControllerCounters {
        ControllerCounters { degraded: self.watchdog.counters, ..self.counters }
    }

    /// Current safety mode.
    pub fn mode(&self) -> SafetyMode {
        self.watchdog.mode
    }

    /// The guidance quantities (v̂, v⋆, ρ⋆) of the last step that commanded.
    pub fn last_guidance(&self) -> Option<GuidanceOutput> {
        self.last_guidance
    }

    /// One control step at `now_ns`: watchdog, neighbours, eq 29–31, eq 32–33.
    ///
    /// `own_state` is `None` before any telemetry; `desired` is `None` before any trajectory (or
    /// when the trajectory has ended).
    pub fn step(
        &mut self,
        now_ns: u64,
        own_state: Option<&VehicleState>,
        desired: Option<&DesiredState>,
        neighbours: &[NeighbourObservation],
    ) -> Command {
        self.counters.steps += 1;
        let desired = desired.filter(|d| {
            let ok = d.position.iter().chain(d.velocity.iter()).chain(d.acceleration.iter()).all(|v| v.is_finite());
            if !ok {
                self.counters.desired_rejected += 1;
            }
            ok
        });
        let state_ok = own_state.filter(|s| {
            s.position_m.iter().chain(s.velocity_m_s.iter()).chain(s.attitude.iter()).all(|v| v.is_finite())
                && s.attitude.iter().map(|c| c * c).sum::<f64>() > 0.5
        });
        let limits = self.config.watchdog_limits();
        let position = state_ok.map_or([f64::NAN; 3], |s| s.position_m);
        let decision =
            watchdog::evaluate(&limits, &mut self.watchdog, now_ns, desired.map(|d| d.stamp_ns), state_ok.map(|s| s.stamp_ns), position);
        let Some(state) = state_ok else {
            self.last_guidance = None;
            return None;
        };
        let target = match decision {
            Decision::StopCommanding => {
                self.last_guidance = None;
                return None;
            }
            Decision::Hold { position } => DesiredState { position, velocity: [0.0; 3], acceleration: [0.0; 3], stamp_ns: now_ns },
            Decision::Track => match desired {
                Some(d) => {
                    let position = watchdog::clamp_to_area(&limits, d.position, &mut self.watchdog.counters);
                    DesiredState { position, ..*d }
                }
                None => return None,
            },
        };

        self.neighbour_agents.clear();
        let counts = neighbours::predict_neighbours(
            neighbours,
            self.config.agent_id,
            now_ns,
            seconds_to_ns(self.config.neighbour_max_age_s),
            self.config.radius_m,
            self.config.max_speed_m_s,
            &mut self.neighbour_agents,
        );
        self.counters.neighbours_used += counts.used;
        self.counters.neighbours_stale += counts.stale;
        self.counters.neighbours_rejected += counts.rejected;

        let own = Agent {
            position: state.position_m,
            velocity: state.velocity_m_s,
            radius_m: self.config.radius_m,
            max_speed_m_s: self.config.max_speed_m_s,
        };
        let mut guidance = guidance::guide(&mut self.solver, &own, &self.neighbour_agents, &target, &self.config.guidance_gains());
        guidance.safe_position = watchdog::clamp_to_area(&limits, guidance.safe_position, &mut self.watchdog.counters);
        let adjustment: f64 = (0..3).map(|k| (guidance.safe_velocity[k] - guidance.preferred_velocity[k]).powi(2)).sum();
        if adjustment.sqrt() > 1e-3 && !self.neighbour_agents.is_empty() {
            self.counters.orca_adjusted_steps += 1;
        }
        self.last_guidance = Some(guidance);

        match self.config.mode {
            SetpointMode::AttitudeRates => {
                let c = flight::cascade(
                    &self.config.flight_gains(),
                    state.position_m,
                    state.velocity_m_s,
                    state.attitude,
                    guidance.safe_position,
                    guidance.safe_velocity,
                    target.acceleration,
                );
                Some(Setpoint::RateThrust {
                    body_rates_rad_s: c.body_rates_rad_s,
                    thrust_normalized: c.thrust_normalized,
                    attitude: c.attitude,
                })
            }
            SetpointMode::PositionTarget => Some(Setpoint::Position {
                position: guidance.safe_position,
                velocity: guidance.safe_velocity,
                acceleration: target.acceleration,
                yaw_rad: self.config.yaw_rad,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn state(position: [f64; 3], stamp_ns: u64) -> VehicleState {
        VehicleState {
            position_m: position,
            velocity_m_s: [0.0; 3],
            attitude: [1.0, 0.0, 0.0, 0.0],
            body_rates_rad_s: [0.0; 3],
            stamp_ns,
            armed: true,
            offboard: true,
        }
    }

    #[test]
    fn default_config_is_valid_and_round_trips() {
        Config::default().validate().unwrap();
        let text = serde_json::to_string(&Config::default()).unwrap();
        let back: Config = serde_json::from_str(&text).unwrap();
        assert_eq!(back, Config::default());
        assert!(serde_json::from_str::<Config>("{\"bogus\": 1}").is_err());
        assert!(Controller::new(Config { mass_kg: 0.0, ..Config::default() }).is_err());
    }

    #[test]
    fn hover_then_track_then_telemetry_loss() {
        let mut controller = Controller::new(Config::default()).unwrap();
        let now = 10_000 * MS;
        // No trajectory: hold where we are, hover thrust.
        let c = controller.step(now, Some(&state([1.0, 2.0, 5.0], now)), None, &[]);
        let Some(Setpoint::RateThrust { thrust_normalized, .. }) = c else { panic!("{c:?}") };
        assert!((thrust_normalized - 0.5).abs() < 1e-9);
        assert_eq!(controller.mode(), SafetyMode::HoldPosition);
        // A trajectory 1 m east: tracking, tilt towards east (positive pitch rate in FLU).
        let desired = DesiredState { position: [2.0, 2.0, 5.0], velocity: [0.0; 3], acceleration: [0.0; 3], stamp_ns: now };
        let c = controller.step(now + 20 * MS, Some(&state([1.0, 2.0, 5.0], now + 20 * MS)), Some(&desired), &[]);
        let Some(Setpoint::RateThrust { body_rates_rad_s, .. }) = c else { panic!("{c:?}") };
        assert!(body_rates_rad_s[1] > 0.0, "{body_rates_rad_s:?}");
        assert_eq!(controller.mode(), SafetyMode::Tracking);
        // Telemetry stale: nothing is commanded.
        let c = controller.step(now + 1000 * MS, Some(&state([1.0, 2.0, 5.0], now)), Some(&desired), &[]);
        assert_eq!(c, None);
        assert_eq!(controller.counters().degraded.telemetry_lost_entries, 1);
    }

    #[test]
    fn neighbour_ahead_changes_the_command_and_is_counted() {
        let config = Config { mode: SetpointMode::PositionTarget, ..Config::default() };
        let mut controller = Controller::new(config).unwrap();
        let now = 10_000 * MS;
        let desired = DesiredState { position: [0.0, 0.0, 10.0], velocity: [2.0, 0.0, 0.0], acceleration: [0.0; 3], stamp_ns: now };
        let mut own = state([0.0, 0.0, 10.0], now);
        own.velocity_m_s = [2.0, 0.0, 0.0];
        let neighbour = NeighbourObservation { agent_id: 3, position: [8.0, 0.0, 10.0], velocity: [-2.0, 0.0, 0.0], stamp_ns: now };
        let c = controller.step(now, Some(&own), Some(&desired), &[neighbour]);
        let Some(Setpoint::Position { velocity, .. }) = c else { panic!("{c:?}") };
        assert!(velocity[1].abs() + velocity[2].abs() > 0.1, "{velocity:?}");
        assert_eq!(controller.counters().orca_adjusted_steps, 1);
        assert_eq!(controller.counters().neighbours_used, 1);
    }
}
