//! Rigid-body quadrotor of eq 25 with a first-order body-rate loop standing in for PX4's rate
//! controller.
//!
//! # Model
//! World frame: local ENU (x east, y north, z up), gravity `g = [0, 0, −9.81]` m/s².
//! Body frame: FLU (x forward, y left, z up, thrust along +z_body).
//!
//! * translation (eq 25 plus linear drag): `ẍ = R(q) e_z f / m + g − (c_d / m) ẋ`
//! * attitude: `q̇ = ½ q ⊗ (0, ω)` with `q` = world_from_body, `ω` the body rates (FLU, rad/s)
//! * rate loop (PX4 rate controller + motors, lumped): `ω̇ = (ω_cmd − ω) / τ_rate`
//! * thrust: `f = f_max · clamp(thrust_normalized, 0, 1)` applied instantly (motor lag ≪ τ_rate).
//! * ground: a plane at z = 0; the vehicle cannot go below it, and while resting on it with
//!   less thrust than weight it stays put (no sliding, no bounce).
//!
//! # Integration
//! Classic fourth-order Runge–Kutta on the full state (p, v, q, ω) with the command held
//! constant over the step, split into sub-steps of at most
//! [`QuadrotorParams::max_substep_s`]; the quaternion is re-normalised after each sub-step.

use serde::{Deserialize, Serialize};

/// Standard gravity (m/s²), the paper's `g` of eq 25 (the paper writes 9.8).
pub const GRAVITY_M_S2: f64 = 9.81;

/// Physical constants of the simulated vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QuadrotorParams {
    /// Take-off mass (kg). 1.5 kg: a 450-550 mm class quadrotor carrying a companion computer,
    /// two gas sensors and a LiDAR, like the paper's custom robots (He et al. 2019).
    pub mass_kg: f64,
    /// Total thrust at full throttle (N). 2 × weight (29.43 N): a typical thrust-to-weight ratio
    /// of 2 for such a vehicle, which puts hover at normalized thrust 0.5.
    pub max_thrust_n: f64,
    /// Time constant of the lumped body-rate loop (s). 0.05 s ≈ a 3 Hz closed-loop rate bandwidth,
    /// slower than PX4's inner loop on a stiff frame but typical once motor lag is included.
    pub rate_time_constant_s: f64,
    /// Largest body rate the rate loop will track, each axis (rad/s). 3.8 rad/s ≈ PX4's default
    /// MC_ROLLRATE_MAX / MC_PITCHRATE_MAX of 220 °/s.
    pub max_body_rate_rad_s: f64,
    /// Linear translational drag coefficient c_d (N·s/m). 0.3: terminal horizontal speed of about
    /// 30 m/s at 45° tilt; small at the ≤ 2 m/s of the search so eq 25 is nearly exact.
    pub linear_drag_n_s_m: f64,
    /// Largest integration sub-step (s). 2 ms = τ_rate / 25, so RK4 is accurate to far below the
    /// GPS noise; five vehicles cost microseconds per simulated second.
    pub max_substep_s: f64,
}

impl Default for QuadrotorParams {
    fn default() -> Self {
        let mass_kg = 1.5;
        Self {
            mass_kg,
            max_thrust_n: 2.0 * mass_kg * GRAVITY_M_S2,
            rate_time_constant_s: 0.05,
            max_body_rate_rad_s: 3.8,
            linear_drag_n_s_m: 0.3,
            max_substep_s: 0.002,
        }
    }
}

impl QuadrotorParams {
    /// Normalized thrust that balances gravity exactly (`m g / f_max`).
    pub fn hover_thrust_normalized(&self) -> f64 {
        self.mass_kg * GRAVITY_M_S2 / self.max_thrust_n
    }
}

/// The command a PX4 rate controller accepts: body rates and collective thrust.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RateThrustCommand {
    /// Commanded body rates (FLU: roll, pitch, yaw about x forward, y left, z up) (rad/s).
    pub body_rates_rad_s: [f64; 3],
    /// Collective thrust as a fraction of `max_thrust_n`, clamped to [0, 1].
    pub thrust_normalized: f64,
}

/// Kinematic state of the vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RigidBodyState {
    /// Position in local ENU (m).
    pub position_m: [f64; 3],
    /// Velocity in local ENU (m/s).
    pub velocity_m_s: [f64; 3],
    /// Unit quaternion (w, x, y, z), world_from_body (ENU ← FLU).
    pub attitude: [f64; 4],
    /// Body rates (FLU) (rad/s).
    pub body_rates_rad_s: [f64; 3],
}

impl RigidBodyState {
    /// At rest, level, facing east, at `position_m`.
    pub fn at_rest(position_m: [f64; 3]) -> Self {
        Self { position_m, velocity_m_s: [0.0; 3], attitude: [1.0, 0.0, 0.0, 0.0], body_rates_rad_s: [0.0; 3] }
    }
}

/// A simulated quadrotor.
#[derive(Debug, Clone)]
pub struct Quadrotor {
    params: QuadrotorParams,
    state: RigidBodyState,
    last_acceleration_m_s2: [f64; 3],
}

/// Time derivative of the state, laid out like the state.
#[derive(Clone, Copy)]
struct Derivative {
    velocity: [f64; 3],
    acceleration: [f64; 3],
    attitude_rate: [f64; 4],
    angular_acceleration: [f64; 3],
}

impl Quadrotor {
    /// A vehicle at rest, level, at `position_m` (ENU, m). A z below the ground plane is raised
    /// to it.
    pub fn new(params: QuadrotorParams, position_m: [f64; 3]) -> Self {
        let mut p = position_m;
        p[2] = p[2].max(0.0);
        Self { params, state: RigidBodyState::at_rest(p), last_acceleration_m_s2: [0.0; 3] }
    }

    /// The vehicle's constants.
    pub fn params(&self) -> &QuadrotorParams {
        &self.params
    }

    /// The current state.
    pub fn state(&self) -> &RigidBodyState {
        &self.state
    }

    /// Replace the state (tests, scenario resets). The quaternion is re-normalised.
    pub fn set_state(&mut self, state: RigidBodyState) {
        self.state = state;
        self.state.attitude = normalize4(self.state.attitude);
    }

    /// Acceleration (ENU, m/s²) at the end of the last step: what an accelerometer in the
    /// world frame would see plus gravity.
    pub fn acceleration_m_s2(&self) -> [f64; 3] {
        self.last_acceleration_m_s2
    }

    /// Whether the vehicle rests on the ground plane.
    pub fn on_ground(&self) -> bool {
        self.state.position_m[2] <= 0.0 && self.state.velocity_m_s[2] <= 0.0
    }

    /// Advance by `dt_s` seconds with `cmd` held constant. Non-finite commands are treated as
    /// zero thrust / zero rates (the autopilot validates its inputs; this keeps the state finite).
    pub fn step(&mut self, cmd: &RateThrustCommand, dt_s: f64) {
        if !(dt_s > 0.0) || !dt_s.is_finite() {
            return;
        }
        let limit = self.params.max_body_rate_rad_s;
        let mut rates = [0.0; 3];
        for (r, c) in rates.iter_mut().zip(cmd.body_rates_rad_s) {
            *r = if c.is_finite() { c.clamp(-limit, limit) } else { 0.0 };
        }
        let thrust_fraction = if cmd.thrust_normalized.is_finite() { cmd.thrust_normalized.clamp(0.0, 1.0) } else { 0.0 };
        let thrust_n = thrust_fraction * self.params.max_thrust_n;
        let max_sub = self.params.max_substep_s.max(1e-5);
        let n = (dt_s / max_sub).ceil().max(1.0) as usize;
        let h = dt_s / n as f64;
        for _ in 0..n {
            self.rk4(rates, thrust_n, h);
            self.ground_contact();
        }
        self.last_acceleration_m_s2 = self.derivative(&self.state, rates, thrust_n).acceleration;
    }

    fn derivative(&self, s: &RigidBodyState, rates_cmd: [f64; 3], thrust_n: f64) -> Derivative {
        let p = &self.params;
        let q = s.attitude;
        let body_z = rotate(q, [0.0, 0.0, 1.0]);
        let a_thrust = thrust_n / p.mass_kg;
        let k = p.linear_drag_n_s_m / p.mass_kg;
        let acceleration = [
            body_z[0] * a_thrust - k * s.velocity_m_s[0],
            body_z[1] * a_thrust - k * s.velocity_m_s[1],
            body_z[2] * a_thrust - k * s.velocity_m_s[2] - GRAVITY_M_S2,
        ];
        let w = s.body_rates_rad_s;
        // q̇ = ½ q ⊗ (0, ω)
        let omega_q = [0.0, w[0], w[1], w[2]];
        let qd = quat_mul(q, omega_q);
        let attitude_rate = [0.5 * qd[0], 0.5 * qd[1], 0.5 * qd[2], 0.5 * qd[3]];
        let tau = p.rate_time_constant_s.max(1e-4);
        let angular_acceleration = [(rates_cmd[0] - w[0]) / tau, (rates_cmd[1] - w[1]) / tau, (rates_cmd[2] - w[2]) / tau];
        Derivative { velocity: s.velocity_m_s, acceleration, attitude_rate, angular_acceleration }
    }

    fn rk4(&mut self, rates: [f64; 3], thrust_n: f64, h: f64) {
        let s0 = self.state;
        let k1 = self.derivative(&s0, rates, thrust_n);
        let s1 = advance(&s0, &k1, 0.5 * h);
        let k2 = self.derivative(&s1, rates, thrust_n);
        let s2 = advance(&s0, &k2, 0.5 * h);
        let k3 = self.derivative(&s2, rates, thrust_n);
        let s3 = advance(&s0, &k3, h);
        let k4 = self.derivative(&s3, rates, thrust_n);
        let mut out = s0;
        let c = h / 6.0;
        for i in 0..3 {
            out.position_m[i] += c * (k1.velocity[i] + 2.0 * k2.velocity[i] + 2.0 * k3.velocity[i] + k4.velocity[i]);
            out.velocity_m_s[i] += c * (k1.acceleration[i] + 2.0 * k2.acceleration[i] + 2.0 * k3.acceleration[i] + k4.acceleration[i]);
            out.body_rates_rad_s[i] += c
                * (k1.angular_acceleration[i]
                    + 2.0 * k2.angular_acceleration[i]
                    + 2.0 * k3.angular_acceleration[i]
                    + k4.angular_acceleration[i]);
        }
        for i in 0..4 {
            out.attitude[i] += c * (k1.attitude_rate[i] + 2.0 * k2.attitude_rate[i] + 2.0 * k3.attitude_rate[i] + k4.attitude_rate[i]);
        }
        out.attitude = normalize4(out.attitude);
        self.state = out;
    }

    fn ground_contact(&mut self) {
        let s = &mut self.state;
        if s.position_m[2] < 0.0 {
            s.position_m[2] = 0.0;
            if s.velocity_m_s[2] < 0.0 {
                // A landing (or a fall) stops on the ground; friction stops the slide.
                s.velocity_m_s = [0.0; 3];
            }
        }
        if s.position_m[2] <= 0.0 && s.velocity_m_s[2] <= 0.0 {
            // Resting on the ground with less thrust than weight: no horizontal sliding either.
            s.velocity_m_s[0] = 0.0;
            s.velocity_m_s[1] = 0.0;
        }
    }
}

fn advance(s: &RigidBodyState, d: &Derivative, h: f64) -> RigidBodyState {
    let mut o = *s;
    for i in 0..3 {
        o.position_m[i] += h * d.velocity[i];
        o.velocity_m_s[i] += h * d.acceleration[i];
        o.body_rates_rad_s[i] += h * d.angular_acceleration[i];
    }
    for i in 0..4 {
        o.attitude[i] += h * d.attitude_rate[i];
    }
    o
}

/// Hamilton product `a ⊗ b` of (w, x, y, z) quaternions.
pub fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// Conjugate (= inverse for a unit quaternion).
pub fn quat_conj(q: [f64; 4]) -> [f64; 4] {
    [q[0], -q[1], -q[2], -q[3]]
}

/// Rotate vector `v` by unit quaternion `q` (`q v q*`).
pub fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let r = rotation_matrix(q);
    [
        r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
        r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
        r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2],
    ]
}

/// Rotation matrix (row-major) of the unit quaternion (w, x, y, z).
pub fn rotation_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let [w, x, y, z] = q;
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// Unit quaternion (w, x, y, z) of a row-major rotation matrix (Shepperd's method).
pub fn quat_from_matrix(m: [[f64; 3]; 3]) -> [f64; 4] {
    let trace = m[0][0] + m[1][1] + m[2][2];
    let q = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        [0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [(m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [(m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [(m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s]
    };
    let q = normalize4(q);
    // Canonical sign: w ≥ 0.
    if q[0] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    }
}

/// Normalise a quaternion; a degenerate one becomes the identity.
pub fn normalize4(q: [f64; 4]) -> [f64; 4] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if n > 1e-12 && n.is_finite() {
        [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
    } else {
        [1.0, 0.0, 0.0, 0.0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn hover_thrust_keeps_it_still() {
        let params = QuadrotorParams::default();
        let mut quad = Quadrotor::new(params, [1.0, 2.0, 3.0]);
        let cmd = RateThrustCommand { body_rates_rad_s: [0.0; 3], thrust_normalized: params.hover_thrust_normalized() };
        for _ in 0..(60 * 50) {
            quad.step(&cmd, 0.02);
        }
        let s = quad.state();
        for (p, p0) in s.position_m.iter().zip([1.0, 2.0, 3.0]) {
            assert!((p - p0).abs() < 1e-9, "drifted to {:?}", s.position_m);
        }
        assert!(s.velocity_m_s.iter().all(|v| v.abs() < 1e-9));
    }

    #[test]
    fn free_fall_matches_analytic_without_drag() {
        let params = QuadrotorParams { linear_drag_n_s_m: 0.0, ..Default::default() };
        let mut quad = Quadrotor::new(params, [0.0, 0.0, 100.0]);
        let cmd = RateThrustCommand::default();
        quad.step(&cmd, 2.0);
        // z = 100 − g t² / 2
        assert_relative_eq!(quad.state().position_m[2], 100.0 - 0.5 * GRAVITY_M_S2 * 4.0, max_relative = 1e-12);
        assert_relative_eq!(quad.state().velocity_m_s[2], -2.0 * GRAVITY_M_S2, max_relative = 1e-12);
    }

    #[test]
    fn falls_onto_ground_and_rests() {
        let mut quad = Quadrotor::new(QuadrotorParams::default(), [0.0, 0.0, 1.0]);
        for _ in 0..100 {
            quad.step(&RateThrustCommand::default(), 0.02);
        }
        assert_eq!(quad.state().position_m[2], 0.0);
        assert!(quad.on_ground());
    }

    #[test]
    fn rate_loop_is_first_order() {
        // ω(t) = ω_c (1 − e^{−t/τ}) for a step in commanded yaw rate.
        let params = QuadrotorParams::default();
        let mut quad = Quadrotor::new(params, [0.0, 0.0, 10.0]);
        let cmd = RateThrustCommand { body_rates_rad_s: [0.0, 0.0, 1.0], thrust_normalized: params.hover_thrust_normalized() };
        quad.step(&cmd, params.rate_time_constant_s);
        assert_relative_eq!(quad.state().body_rates_rad_s[2], 1.0 - (-1.0f64).exp(), max_relative = 1e-6);
        // Yaw does not tilt the thrust: still hovering.
        assert!(quad.state().velocity_m_s[2].abs() < 1e-9);
    }

    #[test]
    fn yaw_angle_integrates_rate() {
        // After the rate settles, heading advances at the commanded rate: compare the angle
        // with the analytic integral of ω(t) = ω_c (1 − e^{−t/τ}).
        let params = QuadrotorParams::default();
        let mut quad = Quadrotor::new(params, [0.0, 0.0, 10.0]);
        let cmd = RateThrustCommand { body_rates_rad_s: [0.0, 0.0, 0.5], thrust_normalized: params.hover_thrust_normalized() };
        let t = 1.0;
        quad.step(&cmd, t);
        let tau = params.rate_time_constant_s;
        let expected = 0.5 * (t - tau * (1.0 - (-t / tau).exp()));
        let q = quad.state().attitude;
        let yaw = 2.0 * q[3].atan2(q[0]);
        assert_relative_eq!(yaw, expected, max_relative = 1e-6);
    }

    #[test]
    fn tilted_thrust_accelerates_horizontally() {
        // Roll +x (FLU) by a small angle: body z tips toward −y (north negative).
        let params = QuadrotorParams { linear_drag_n_s_m: 0.0, ..Default::default() };
        let mut quad = Quadrotor::new(params, [0.0, 0.0, 10.0]);
        let angle: f64 = 0.1;
        let mut s = *quad.state();
        s.attitude = [(angle / 2.0).cos(), (angle / 2.0).sin(), 0.0, 0.0];
        quad.set_state(s);
        let thrust = params.hover_thrust_normalized() / angle.cos();
        quad.step(&RateThrustCommand { body_rates_rad_s: [0.0; 3], thrust_normalized: thrust }, 1.0);
        let a_expected = -GRAVITY_M_S2 * angle.tan();
        assert_relative_eq!(quad.state().velocity_m_s[1], a_expected, max_relative = 1e-9);
        assert!(quad.state().velocity_m_s[2].abs() < 1e-9);
    }

    #[test]
    fn matrix_quaternion_roundtrip() {
        let q = normalize4([0.3, -0.5, 0.7, 0.1]);
        let back = quat_from_matrix(rotation_matrix(q));
        for i in 0..4 {
            assert_relative_eq!(back[i], q[i], epsilon = 1e-12);
        }
    }
}
