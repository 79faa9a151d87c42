//! Closed loop: the controller cascade (eq 29–33) flying the simulator's rigid-body quadrotor
//! (`sim::quadrotor`, first-order rate loop standing in for PX4) along a figure-eight.

use controller::{Config, Controller, DesiredState, Setpoint, VehicleState};
use sim::quadrotor::{Quadrotor, QuadrotorParams, RateThrustCommand};

const PERIOD_S: f64 = 30.0;
const AMPLITUDE_X_M: f64 = 10.0;
const AMPLITUDE_Y_M: f64 = 5.0;
const ALTITUDE_M: f64 = 10.0;

/// Figure-eight (Lissajous 1:2): peak speed ≈ 2.96 m/s, peak acceleration ≈ 0.97 m/s².
fn figure_eight(t: f64, stamp_ns: u64) -> DesiredState {
    let w = 2.0 * std::f64::consts::PI / PERIOD_S;
    let (s1, c1) = (w * t).sin_cos();
    let (s2, c2) = (2.0 * w * t).sin_cos();
    DesiredState {
        position: [AMPLITUDE_X_M * s1, AMPLITUDE_Y_M * s2, ALTITUDE_M],
        velocity: [AMPLITUDE_X_M * w * c1, 2.0 * AMPLITUDE_Y_M * w * c2, 0.0],
        acceleration: [-AMPLITUDE_X_M * w * w * s1, -4.0 * AMPLITUDE_Y_M * w * w * s2, 0.0],
        stamp_ns,
    }
}

fn fly(config: Config, duration_s: f64) -> (f64, f64) {
    let rate_hz = config.rate_hz;
    let mut controller = Controller::new(config).expect("valid config");
    let start = figure_eight(0.0, 0);
    let mut quadrotor = Quadrotor::new(QuadrotorParams::default(), start.position);
    let dt = 1.0 / rate_hz;
    let steps = (duration_s * rate_hz) as usize;
    let settle_steps = (5.0 * rate_hz) as usize;
    let (mut sum_sq, mut count, mut max_error) = (0.0, 0usize, 0.0f64);
    for step in 0..steps {
        let t = step as f64 * dt;
        let now_ns = (t * 1e9) as u64;
        let s = *quadrotor.state();
        let own = VehicleState {
            position_m: s.position_m,
            velocity_m_s: s.velocity_m_s,
            attitude: s.attitude,
            body_rates_rad_s: s.body_rates_rad_s,
            stamp_ns: now_ns,
            armed: true,
            offboard: true,
        };
        let desired = figure_eight(t, now_ns);
        let command = controller.step(now_ns, Some(&own), Some(&desired), &[]);
        let Some(Setpoint::RateThrust { body_rates_rad_s, thrust_normalized, .. }) = command else {
            panic!("expected rates, got {command:?}")
        };
        quadrotor.step(&RateThrustCommand { body_rates_rad_s, thrust_normalized }, dt);
        if step >= settle_steps {
            let p = quadrotor.state().position_m;
            let reference = figure_eight(t + dt, 0).position;
            let error_sq: f64 = (0..3).map(|k| (p[k] - reference[k]).powi(2)).sum();
            sum_sq += error_sq;
            max_error = max_error.max(error_sq.sqrt());
            count += 1;
        }
    }
    ((sum_sq / count as f64).sqrt(), max_error)
}

#[test]
fn figure_eight_rms_tracking_error_below_bound() {
    // Two laps (60 s) at 50 Hz with the default gains; error measured after 5 s.
    let (rms, max) = fly(Config::default(), 60.0);
    eprintln!("figure-eight: RMS {rms:.4} m, max {max:.4} m");
    // Measured 0.074 m RMS / 0.107 m max (noise-free model). Bound 0.15 m RMS / 0.25 m max: twice
    // the measured value, and far below the 2.5 m avoidance radius.
    assert!(rms < 0.15, "RMS tracking error {rms} m");
    assert!(max < 0.25, "max tracking error {max} m");
}

#[test]
fn without_feed_forward_velocity_weight_the_error_grows() {
    // Sanity check that the test can fail: c_v = 0 drops the velocity feed-forward of eq 31.
    let (rms, _) = fly(Config { velocity_weight_c_v: 0.0, ..Config::default() }, 30.0);
    assert!(rms > 0.5, "RMS {rms} m should be large without feed-forward");
}
