//! Cascaded flight control (eq 32–33): desired force with gravity compensation and feed-forward
//! acceleration, desired attitude by differential flatness at fixed yaw (Mellinger & Kumar 2011),
//! the quaternion attitude law Ω = (2/τ_c) sgn(q_e,0) q_e,1:3 (Brescianini et al. 2013), and the
//! collective thrust normalized to the autopilot's [0, 1] range. ENU world, FLU body.

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};

/// Parameters of the cascade (filled from the controller `Config`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightGains {
    /// K_p of eq 32, N/m.
    pub position_gain_n_m: f64,
    /// K_v of eq 32, N·s/m.
    pub velocity_gain_n_s_m: f64,
    /// Vehicle mass m, kg.
    pub mass_kg: f64,
    /// Gravity g, m/s².
    pub gravity_m_s2: f64,
    /// τ_c of eq 33, s.
    pub attitude_time_constant_s: f64,
    /// Largest tilt of the desired thrust axis from vertical, rad.
    pub max_tilt_rad: f64,
    /// Largest commanded body rate per axis, rad/s.
    pub max_body_rate_rad_s: f64,
    /// Normalized thrust that holds hover (m g / f_max).
    pub hover_thrust_normalized: f64,
    /// The fixed yaw of the trajectory's fourth dimension, rad (ENU, CCW from east).
    pub yaw_rad: f64,
}

/// Output of the cascade.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeRateCommand {
    /// Desired body rates (FLU), rad/s.
    pub body_rates_rad_s: [f64; 3],
    /// Collective thrust as a fraction of the maximum, [0, 1].
    pub thrust_normalized: f64,
    /// Desired attitude, quaternion (w, x, y, z), ENU world_from_body (FLU).
    pub attitude: [f64; 4],
    /// Desired force of eq 32 after the tilt limit, N (ENU).
    pub force_n: [f64; 3],
}

fn vec3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

/// F = −K_p (x − ρ⋆) − K_v (v − ρ̇⋆) + m g e_z + m ρ̈ (eq 32), before limits.
pub fn desired_force(
    gains: &FlightGains,
    position: [f64; 3],
    velocity: [f64; 3],
    safe_position: [f64; 3],
    safe_velocity: [f64; 3],
    acceleration: [f64; 3],
) -> [f64; 3] {
    std::array::from_fn(|k| {
        let gravity = if k == 2 { gains.mass_kg * gains.gravity_m_s2 } else { 0.0 };
        -gains.position_gain_n_m * (position[k] - safe_position[k]) - gains.velocity_gain_n_s_m * (velocity[k] - safe_velocity[k])
            + gravity
            + gains.mass_kg * acceleration[k]
    })
}

/// Limits the tilt of `force` to `max_tilt_rad`, keeping its vertical part (never below a tenth
/// of the weight, so the thrust axis is always defined and points up).
fn limit_tilt(gains: &FlightGains, force: Vector3<f64>) -> Vector3<f64> {
    let vertical = force.z.max(0.1 * gains.mass_kg * gains.gravity_m_s2);
    let horizontal = Vector3::new(force.x, force.y, 0.0);
    let max_horizontal = vertical * gains.max_tilt_rad.tan();
    let horizontal_norm = horizontal.norm();
    let horizontal = if horizontal_norm > max_horizontal && horizontal_norm > 0.0 {
        horizontal * (max_horizontal / horizontal_norm)
    } else {
        horizontal
    };
    Vector3::new(horizontal.x, horizontal.y, vertical)
}

/// Attitude whose body z is along `force` and whose heading is `yaw_rad` (differential flatness).
pub fn flat_attitude(force: [f64; 3], yaw_rad: f64) -> [f64; 4] {
    let z_body = vec3(force).normalize();
    let y_heading = Vector3::new(-yaw_rad.sin(), yaw_rad.cos(), 0.0);
    let x_cross = y_heading.cross(&z_body);
    // Unreachable with the tilt limit (< 90°): keep total anyway.
    let x_body = if x_cross.norm() > 1e-9 { x_cross.normalize() } else { Vector3::new(yaw_rad.cos(), yaw_rad.sin(), 0.0) };
    let y_body = z_body.cross(&x_body);
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x_body, y_body, z_body]));
    let q = UnitQuaternion::from_rotation_matrix(&rotation);
    [q.w, q.i, q.j, q.k]
}

/// Ω = (2/τ_c) sgn(q_e,0) q_e,1:3 with q_e = q⁻¹ ⊗ q_des (eq 33), body rates in the body frame.
pub fn attitude_rates(current: [f64; 4], desired: [f64; 4], time_constant_s: f64) -> [f64; 3] {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(current[0], current[1], current[2], current[3]));
    let q_des = UnitQuaternion::from_quaternion(Quaternion::new(desired[0], desired[1], desired[2], desired[3]));
    let error = q.inverse() * q_des;
    // sgn with sgn(0) = +1 so a half-turn error still produces a command.
    let sign = if error.w >= 0.0 { 1.0 } else { -1.0 };
    let gain = 2.0 / time_constant_s * sign;
    [gain * error.i, gain * error.j, gain * error.k]
}

/// The full cascade for one step. `attitude` is the measured world_from_body (w, x, y, z).
#[allow(clippy::too_many_arguments)]
pub fn cascade(
    gains: &FlightGains,
    position: [f64; 3],
    velocity: [f64; 3],
    attitude: [f64; 4],
    safe_position: [f64; 3],
    safe_velocity: [f64; 3],
    acceleration: [f64; 3],
) -> AttitudeRateCommand {
    let force = limit_tilt(gains, vec3(desired_force(gains, position, velocity, safe_position, safe_velocity, acceleration)));
    let desired_attitude = flat_attitude([force.x, force.y, force.z], gains.yaw_rad);
    let mut rates = attitude_rates(attitude, desired_attitude, gains.attitude_time_constant_s);
    for rate in rates.iter_mut() {
        *rate = rate.clamp(-gains.max_body_rate_rad_s, gains.max_body_rate_rad_s);
    }
    // Collective thrust: the part of F along the current body z (the only axis a quadrotor can push).
    let q = UnitQuaternion::from_quaternion(Quaternion::new(attitude[0], attitude[1], attitude[2], attitude[3]));
    let body_z = q * Vector3::z();
    let max_thrust_n = gains.mass_kg * gains.gravity_m_s2 / gains.hover_thrust_normalized;
    let thrust = (force.dot(&body_z) / max_thrust_n).clamp(0.0, 1.0);
    AttitudeRateCommand {
        body_rates_rad_s: rates,
        thrust_normalized: thrust,
        attitude: desired_attitude,
        force_n: [force.x, force.y, force.z],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;

    fn gains() -> FlightGains {
        FlightGains {
            position_gain_n_m: 3.0,
            velocity_gain_n_s_m: 6.0,
            mass_kg: 1.5,
            gravity_m_s2: 9.81,
            attitude_time_constant_s: 0.15,
            max_tilt_rad: 0.6,
            max_body_rate_rad_s: 3.0,
            hover_thrust_normalized: 0.5,
            yaw_rad: 0.0,
        }
    }

    #[test]
    fn hover_gives_hover_thrust_and_no_rates() {
        let level = [1.0, 0.0, 0.0, 0.0];
        let c = cascade(&gains(), [0.0; 3], [0.0; 3], level, [0.0; 3], [0.0; 3], [0.0; 3]);
        assert_abs_diff_eq!(c.thrust_normalized, 0.5, epsilon = 1e-12);
        for r in c.body_rates_rad_s {
            assert_abs_diff_eq!(r, 0.0, epsilon = 1e-12);
        }
    }

    #[test]
    fn force_by_hand() {
        // x − ρ⋆ = (−1, 0, 0) → +3 N east; v − v⋆ = (0, 0, 1) → −6 N up; weight 14.715 N; m ρ̈ = (0, 1.5, 0).
        let f = desired_force(&gains(), [0.0; 3], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0; 3], [0.0, 1.0, 0.0]);
        assert_abs_diff_eq!(f[0], 3.0, epsilon = 1e-12);
        assert_abs_diff_eq!(f[1], 1.5, epsilon = 1e-12);
        assert_abs_diff_eq!(f[2], 14.715 - 6.0, epsilon = 1e-12);
    }

    #[test]
    fn flatness_tilts_towards_force_with_fixed_yaw() {
        let q = flat_attitude([1.0, 0.0, 1.0], 0.0);
        let r = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
        let z = r * Vector3::z();
        assert_abs_diff_eq!(z.x, 0.5f64.sqrt(), epsilon = 1e-12);
        // Pitched about body y only: body y stays along world y (heading unchanged).
        let y = r * Vector3::y();
        assert_abs_diff_eq!(y.y, 1.0, epsilon = 1e-12);
    }

    #[test]
    fn attitude_law_small_angle_and_double_cover() {
        // Desired = 0.2 rad about x: q_e = (cos 0.1, sin 0.1, 0, 0) → Ω_x = 2/τ sin 0.1.
        let desired = [0.1f64.cos(), 0.1f64.sin(), 0.0, 0.0];
        let rates = attitude_rates([1.0, 0.0, 0.0, 0.0], desired, 0.15);
        assert_abs_diff_eq!(rates[0], 2.0 / 0.15 * 0.1f64.sin(), epsilon = 1e-12);
        // The same rotation as −q gives the same command (sgn handles the double cover).
        let negated = desired.map(|c| -c);
        let rates_negated = attitude_rates([1.0, 0.0, 0.0, 0.0], negated, 0.15);
        assert_abs_diff_eq!(rates_negated[0], rates[0], epsilon = 1e-12);
    }

    #[test]
    fn tilt_is_limited() {
        let c = cascade(&gains(), [0.0; 3], [0.0; 3], [1.0, 0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0; 3], [0.0; 3]);
        let horizontal = c.force_n[0].hypot(c.force_n[1]);
        assert_abs_diff_eq!(horizontal / c.force_n[2], 0.6f64.tan(), epsilon = 1e-12);
        assert!(c.body_rates_rad_s.iter().all(|r| r.abs() <= 3.0));
    }
}
