//! The gas-dispersion and sensor equations of the paper, written once.
//!
//! The estimator (eq 12 likelihood), the waypoint planners (eq 15 planning likelihood) and the
//! simulator's rate plume all evaluate the *same* functions from this crate, so that a change to
//! the model cannot make the filter and the world disagree silently.
//!
//! # Conventions
//! * Positions in the local ENU frame, metres.
//! * Wind direction θ is the direction the wind blows **toward**, counter-clockwise from +x
//!   (east), in radians (the `ipc_types` convention). The paper's ground truth θ = 270° is a wind
//!   blowing toward −y (south).
//! * Eq 8 is written in the plume frame P, whose x axis points *upwind*: with
//!   `d = (x − x_s)·(cos θ, sin θ)` the downwind distance, the paper's `(x_k − x_s)` in P is `−d`,
//!   so the plume extends downwind: `ẑ = a Q / r · exp(−r/λ + d v / (2D))`.
//! * Eq 9 with σ = D (Vergassola et al. 2007, where the same λ is derived with σ the diffusivity).

use serde::{Deserialize, Serialize};

pub mod fastmath;

/// Number of source terms α = [x_s, y_s, z_s, Q, v, θ, D, τ].
pub const SOURCE_TERM_COUNT: usize = 8;

/// Index of each source term in the α vector.
pub mod term {
    /// Source east position x_s (m).
    pub const X: usize = 0;
    /// Source north position y_s (m).
    pub const Y: usize = 1;
    /// Source height z_s (m).
    pub const Z: usize = 2;
    /// Emission rate Q (encounters·m/s, scaled by the sensor radius a).
    pub const RATE: usize = 3;
    /// Bulk wind speed v (m/s).
    pub const WIND_SPEED: usize = 4;
    /// Bulk wind direction θ (rad, toward, CCW from east).
    pub const WIND_DIRECTION: usize = 5;
    /// Homogeneous diffusivity D (m²/s).
    pub const DIFFUSIVITY: usize = 6;
    /// Particulate lifetime τ (s).
    pub const LIFETIME: usize = 7;
}

/// Smallest diffusivity / lifetime used inside the model: eq 9 divides by D and a zero τ gives
/// λ = 0; both are physically meaningless, so the model is evaluated at this floor instead.
pub const MIN_POSITIVE_TERM: f64 = 1e-6;

/// The plume model's constants that are not estimated.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlumeModel {
    /// Spherical sensor radius a of eq 8 (m). It also bounds r from below: eq 8 is singular at
    /// the source (r → 0), and a sensor cannot be closer to the source than its own radius.
    /// Default 1 m: with the paper's ground truth this puts ~270 encounters/s at 1 m downwind and
    /// ~0.1/s at 10 m, a plume detectable about 10 m downwind, as in the paper's Fig 3(b).
    pub sensor_radius_m: f64,
}

impl Default for PlumeModel {
    fn default() -> Self {
        Self { sensor_radius_m: 1.0 }
    }
}

/// Eq 9 with σ = D: the plume's characteristic length λ (m).
#[inline]
pub fn plume_length_m(wind_speed_m_s: f64, diffusivity_m2_s: f64, lifetime_s: f64) -> f64 {
    let d = diffusivity_m2_s.max(MIN_POSITIVE_TERM);
    let tau = lifetime_s.max(MIN_POSITIVE_TERM);
    (d * tau / (1.0 + wind_speed_m_s * wind_speed_m_s * tau / (4.0 * d))).sqrt()
}

impl PlumeModel {
    /// Eq 8: the mean rate of encounters (1/s) at `position` for source terms `alpha`.
    ///
    /// Total: any finite input gives a finite, non-negative result (an underflow gives 0; a
    /// non-finite input gives NaN, which callers reject before it reaches here).
    #[inline]
    pub fn encounter_rate(&self, position: [f64; 3], alpha: &[f64; SOURCE_TERM_COUNT]) -> f64 {
        self.encounter_rate_and_gradient(position, alpha).0
    }

    /// Eq 8 and its gradient with respect to the sensor position (the `∂p/∂χ` of eq 20).
    ///
    /// Inside the sensor radius (r < a) the rate is held at its value on the sphere r = a along
    /// the same direction, so the gradient there is taken of that clamped expression.
    #[inline]
    pub fn encounter_rate_and_gradient(&self, position: [f64; 3], alpha: &[f64; SOURCE_TERM_COUNT]) -> (f64, [f64; 3]) {
        self.prepare(alpha).rate_and_gradient(position)
    }

    /// Eq 8's constants for one source (see [`PreparedPlume`]).
    #[inline]
    pub fn prepare(&self, alpha: &[f64; SOURCE_TERM_COUNT]) -> PreparedPlume {
        let v = alpha[term::WIND_SPEED];
        let diff = alpha[term::DIFFUSIVITY].max(MIN_POSITIVE_TERM);
        let (wind_sin, wind_cos) = alpha[term::WIND_DIRECTION].sin_cos();
        PreparedPlume {
            source_m: [alpha[term::X], alpha[term::Y], alpha[term::Z]],
            sensor_radius_m: self.sensor_radius_m,
            release_rate: alpha[term::RATE].max(0.0),
            plume_length_m: plume_length_m(v, diff, alpha[term::LIFETIME]),
            wind_sin,
            wind_cos,
            downwind_gain_per_m: v / (2.0 * diff),
        }
    }
}

/// Eq 8's per-source constants, computed once so that many positions can be evaluated against
/// one source without a sin_cos and a λ each (the MI optimizer evaluates every cluster at
/// every waypoint). [`PlumeModel::encounter_rate_and_gradient`] is `prepare` then
/// [`PreparedPlume::rate_and_gradient`], so both give the same bits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreparedPlume {
    /// Source position [x_s, y_s, z_s] (m).
    pub source_m: [f64; 3],
    /// Sensor radius a of eq 8 (m).
    pub sensor_radius_m: f64,
    /// Emission rate Q, clamped to ≥ 0.
    pub release_rate: f64,
    /// λ of eq 9 (m), with D and τ floored at [`MIN_POSITIVE_TERM`].
    pub plume_length_m: f64,
    /// sin θ of the wind direction.
    pub wind_sin: f64,
    /// cos θ of the wind direction.
    pub wind_cos: f64,
    /// v / 2D (1/m): the exponent's growth per metre downwind.
    pub downwind_gain_per_m: f64,
}

impl PreparedPlume {
    /// Eq 8 and its gradient with respect to the sensor position, as
    /// [`PlumeModel::encounter_rate_and_gradient`] (with its clamp inside the sensor radius).
    #[inline]
    pub fn rate_and_gradient(&self, position: [f64; 3]) -> (f64, [f64; 3]) {
        let a = self.sensor_radius_m;
        let dx = position[0] - self.source_m[0];
        let dy = position[1] - self.source_m[1];
        let dz = position[2] - self.source_m[2];
        let r_true = (dx * dx + dy * dy + dz * dz).sqrt();
        let (q, lambda, s, c, k) = (self.release_rate, self.plume_length_m, self.wind_sin, self.wind_cos, self.downwind_gain_per_m);
        if r_true >= a {
            let downwind = dx * c + dy * s;
            let rate = a * q / r_true * (-r_true / lambda + downwind * k).exp();
            // d rate / d pos = rate * (-(1/r + 1/λ) ∇r + k ∇d), ∇r = δ/r, ∇d = (c, s, 0)
            let radial = -(1.0 / r_true + 1.0 / lambda) / r_true;
            let grad = [rate * (radial * dx + k * c), rate * (radial * dy + k * s), rate * (radial * dz)];
            (rate, grad)
        } else {
            // Clamp r to a: the position is projected radially onto the sphere of radius a.
            // Exactly at the source there is no direction; the value is the downwind-neutral one.
            if r_true == 0.0 {
                return (q * (-a / lambda).exp(), [0.0; 3]);
            }
            let scale = a / r_true;
            let downwind = (dx * c + dy * s) * scale;
            let rate = q * (-a / lambda + downwind * k).exp();
            // d downwind/d pos for the projected point: a * (u·e - (u·e)(u)) / r with u = δ/r
            let u = [dx / r_true, dy / r_true, dz / r_true];
            let ue = u[0] * c + u[1] * s;
            let e = [c, s, 0.0];
            let mut grad = [0.0; 3];
            for i in 0..3 {
                grad[i] = rate * k * scale * (e[i] - ue * u[i]);
            }
            (rate, grad)
        }
    }
}

/// The first-order hysteretic sensor of eq 10, discretized (eq 11).
///
/// The paper's eq 10 has DC gain ε and eq 11 omits the `(1 − e^{−Δ/ε})` input factor, so read
/// literally a calibrated sensor would settle at ε/Δ times the true value. We use the unity-gain
/// form of the same first-order lag, `z_k = e^{−Δ/ε} z_{k−1} + (1 − e^{−Δ/ε}) u_k`, with
/// ε = ε_rise when the input is above the previous reading and ε_rec otherwise (eq 11's switch).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorLag {
    /// Rise time constant ε_rise (s).
    pub rise_time_constant_s: f64,
    /// Recovery time constant ε_rec (s).
    pub recovery_time_constant_s: f64,
}

impl SensorLag {
    /// The sensor output after `dt_s` seconds of input `input`, starting from `previous_output`.
    #[inline]
    pub fn step(&self, previous_output: f64, input: f64, dt_s: f64) -> f64 {
        let decay = self.decay(previous_output, input, dt_s);
        decay * previous_output + (1.0 - decay) * input
    }

    /// `e^{−Δ/ε}` with ε chosen by eq 11's switch (rise when `input > previous_output`).
    #[inline]
    pub fn decay(&self, previous_output: f64, input: f64, dt_s: f64) -> f64 {
        let eps = if input > previous_output { self.rise_time_constant_s } else { self.recovery_time_constant_s };
        if eps <= 0.0 {
            0.0
        } else {
            (-dt_s.max(0.0) / eps).exp()
        }
    }
}

/// `ln P(k; μ)` of the Poisson distribution, with `ln k!` from `ln_factorial`.
///
/// μ is floored at `min_mean` so that an observation where the model predicts nothing has a
/// finite (very small) likelihood instead of −∞; this is what keeps eq 12 from producing NaN
/// weights when every particle misses.
#[inline]
pub fn poisson_ln_pmf(k: u64, mean: f64, min_mean: f64) -> f64 {
    let mu = mean.max(min_mean);
    k as f64 * mu.ln() - mu - ln_factorial(k)
}

/// `ln k!`, exact by summation for small k and Stirling's series above.
#[inline]
pub fn ln_factorial(k: u64) -> f64 {
    if k < 32 {
        let mut s = 0.0;
        for i in 2..=k {
            s += (i as f64).ln();
        }
        s
    } else {
        let n = k as f64;
        n * n.ln() - n + 0.5 * (2.0 * std::f64::consts::PI * n).ln() + 1.0 / (12.0 * n) - 1.0 / (360.0 * n * n * n)
    }
}

/// `ln NB(k; μ, r)` of the negative binomial distribution with mean μ and shape r: the Poisson
/// of mean λ with λ itself Gamma-distributed (shape r, mean μ), so the variance is μ + μ²/r.
/// It tends to `poisson_ln_pmf` as r → ∞; a small r models a count whose rate fluctuates, as the
/// encounters of an intermittent (turbulent) plume do.
///
/// `ln NB = lnΓ(k + r) − lnΓ(r) − ln k! + r ln(r / (r + μ)) + k ln(μ / (r + μ))`, with μ floored
/// at `min_mean` as in [`poisson_ln_pmf`]. `shape` must be positive and finite.
#[inline]
pub fn negative_binomial_ln_pmf(k: u64, mean: f64, shape: f64, min_mean: f64) -> f64 {
    let mu = mean.max(min_mean);
    negative_binomial_ln_constant(k, shape) + shape * shape.ln() + k as f64 * mu.ln() - (k as f64 + shape) * (shape + mu).ln()
}

/// The part of [`negative_binomial_ln_pmf`] that does not depend on the mean:
/// `lnΓ(k + r) − lnΓ(r) − ln k!` (0 for k = 0).
#[inline]
pub fn negative_binomial_ln_constant(k: u64, shape: f64) -> f64 {
    if k == 0 {
        return 0.0;
    }
    libm::lgamma(k as f64 + shape) - libm::lgamma(shape) - ln_factorial(k)
}

/// Kullback–Leibler divergence between two Poisson distributions, `D(P(μ_i) ‖ P(μ_j))`.
#[inline]
pub fn poisson_kl(mean_i: f64, mean_j: f64) -> f64 {
    if mean_i <= 0.0 {
        return mean_j;
    }
    mean_i * (mean_i / mean_j).ln() + mean_j - mean_i
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    const TRUTH: [f64; 8] = [25.0, 25.0, 2.5, 500.0, 2.0, 1.5 * std::f64::consts::PI, 0.35, 0.75];

    #[test]
    fn negative_binomial_sums_to_one_with_its_mean_and_variance() {
        for (mean, shape) in [(0.3, 0.5), (4.0, 1.0), (20.0, 2.0), (7.5, 50.0)] {
            let (mut total, mut first, mut second) = (0.0, 0.0, 0.0);
            for k in 0..20_000u64 {
                let p = negative_binomial_ln_pmf(k, mean, shape, 1e-300).exp();
                total += p;
                first += k as f64 * p;
                second += (k as f64) * (k as f64) * p;
            }
            let variance = second - first * first;
            assert_relative_eq!(total, 1.0, max_relative = 1e-9);
            assert_relative_eq!(first, mean, max_relative = 1e-8);
            assert_relative_eq!(variance, mean + mean * mean / shape, max_relative = 1e-7);
        }
    }

    #[test]
    fn negative_binomial_tends_to_poisson_for_a_large_shape() {
        for k in [0u64, 1, 3, 10, 40] {
            let poisson = poisson_ln_pmf(k, 6.0, 1e-12);
            let nb = negative_binomial_ln_pmf(k, 6.0, 1e9, 1e-12);
            assert!((poisson - nb).abs() < 1e-6, "k {k}: {poisson} vs {nb}");
        }
    }

    #[test]
    fn negative_binomial_with_shape_one_is_geometric() {
        // r = 1: P(k) = (1/(1+μ)) (μ/(1+μ))^k
        let mu: f64 = 2.5;
        for k in 0..30u64 {
            let expected = -(1.0 + mu).ln() + k as f64 * (mu / (1.0 + mu)).ln();
            assert_relative_eq!(negative_binomial_ln_pmf(k, mu, 1.0, 1e-12), expected, epsilon = 1e-10);
        }
    }

    #[test]
    fn plume_length_matches_hand_computation() {
        // D τ = 0.2625; v²τ/(4D) = 3/1.4 = 2.142857; λ = sqrt(0.2625 / 3.142857) = 0.289003
        assert_relative_eq!(plume_length_m(2.0, 0.35, 0.75), 0.289_003_0, max_relative = 1e-6);
    }

    #[test]
    fn rate_matches_hand_computation_downwind() {
        let model = PlumeModel { sensor_radius_m: 1.0 };
        // 5 m downwind (wind toward −y): r = 5, d = 5.
        let rate = model.encounter_rate([25.0, 20.0, 2.5], &TRUTH);
        let lambda = 0.289_003_0_f64;
        let expected = 1.0 * 500.0 / 5.0 * (-5.0 / lambda + 5.0 * 2.0 / 0.7).exp();
        assert_relative_eq!(rate, expected, max_relative = 1e-6);
        // upwind the plume is far weaker than downwind
        assert!(model.encounter_rate([25.0, 30.0, 2.5], &TRUTH) < rate * 1e-6);
    }

    #[test]
    fn rate_is_bounded_at_the_source() {
        let model = PlumeModel::default();
        let at = model.encounter_rate([25.0, 25.0, 2.5], &TRUTH);
        assert!(at.is_finite() && at > 0.0);
        let near = model.encounter_rate([25.0, 25.0 - 1e-9, 2.5], &TRUTH);
        assert!(near.is_finite());
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let model = PlumeModel::default();
        for p in [[25.0, 21.0, 2.0], [26.3, 18.0, 2.9], [25.2, 24.7, 2.6], [30.0, 10.0, 1.0]] {
            let (_, g) = model.encounter_rate_and_gradient(p, &TRUTH);
            for i in 0..3 {
                let h = 1e-6;
                let mut a = p;
                let mut b = p;
                a[i] += h;
                b[i] -= h;
                let fd = (model.encounter_rate(a, &TRUTH) - model.encounter_rate(b, &TRUTH)) / (2.0 * h);
                assert_relative_eq!(g[i], fd, max_relative = 1e-5, epsilon = 1e-12);
            }
        }
    }

    #[test]
    fn sensor_lag_rise_and_recovery() {
        let lag = SensorLag { rise_time_constant_s: 2.0, recovery_time_constant_s: 10.0 };
        // one time constant of rise reaches 1 − 1/e of a unit step
        assert_relative_eq!(lag.step(0.0, 1.0, 2.0), 1.0 - (-1.0f64).exp(), max_relative = 1e-12);
        // recovery uses the slower constant
        assert_relative_eq!(lag.step(1.0, 0.0, 10.0), (-1.0f64).exp(), max_relative = 1e-12);
    }

    #[test]
    fn poisson_reference_values() {
        // P(3; 2) = 8 e^-2 / 6
        assert_relative_eq!(poisson_ln_pmf(3, 2.0, 1e-12).exp(), 8.0 * (-2.0f64).exp() / 6.0, max_relative = 1e-12);
        assert_relative_eq!(ln_factorial(40), (1..=40).map(|i| (i as f64).ln()).sum::<f64>(), max_relative = 1e-12);
        assert_relative_eq!(poisson_kl(2.0, 2.0), 0.0);
        assert!(poisson_kl(1.0, 3.0) > 0.0);
    }
}
