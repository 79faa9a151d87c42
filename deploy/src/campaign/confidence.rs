//! Confidence intervals of a success rate: the Wilson score interval, which stays inside [0, 1]
//! and keeps its coverage near 0 and 1 successes in n, where the normal approximation fails.

/// The standard normal quantile of 0.975: the z of a two-sided 95 % interval.
pub const Z_95_PERCENT: f64 = 1.959_963_984_540_054;

/// Wilson score interval [lower, upper] of `successes` in `trials` at the two-sided level whose
/// normal quantile is `z`; `None` for no trials.
pub fn wilson_interval(successes: usize, trials: usize, z: f64) -> Option<[f64; 2]> {
    if trials == 0 {
        return None;
    }
    let n = trials as f64;
    let p = successes.min(trials) as f64 / n;
    let z2 = z * z;
    let denominator = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denominator;
    let half_width = z / denominator * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    // at 0 or n successes the bound is exactly 0 or 1; the arithmetic leaves it an ulp off
    let lower = if successes == 0 { 0.0 } else { (centre - half_width).max(0.0) };
    let upper = if successes >= trials { 1.0 } else { (centre + half_width).min(1.0) };
    Some([lower, upper])
}

/// The 95 % Wilson interval of a rate observed over `trials` (the rate times the trials is the
/// count of successes, rounded to undo the division's rounding).
pub fn rate_interval_95(rate: f64, trials: usize) -> Option<[f64; 2]> {
    let successes = (rate * trials as f64).round().max(0.0) as usize;
    wilson_interval(successes, trials, Z_95_PERCENT)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_published_values() {
        let close = |k: usize, n: usize, expected: [f64; 2]| {
            let [lo, hi] = wilson_interval(k, n, Z_95_PERCENT).unwrap();
            assert!((lo - expected[0]).abs() < 5e-4 && (hi - expected[1]).abs() < 5e-4, "{k}/{n}: [{lo}, {hi}]");
        };
        close(8, 10, [0.490, 0.943]);
        // Newcombe (1998), Statistics in Medicine 17:857, the score method's examples
        close(81, 263, [0.2553, 0.3662]);
        close(15, 148, [0.0624, 0.1605]);
        close(0, 20, [0.0, 0.1611]);
        close(1, 29, [0.0061, 0.1718]);
        assert_eq!(wilson_interval(10, 10, Z_95_PERCENT).map(|i| i[1]), Some(1.0));
        assert_eq!(wilson_interval(0, 0, Z_95_PERCENT), None);
    }

    #[test]
    fn rate_interval_counts_the_successes() {
        assert_eq!(rate_interval_95(0.8, 10), wilson_interval(8, 10, Z_95_PERCENT));
        // 1/3 of 3 trials is 0.333…: one success, not zero
        assert_eq!(rate_interval_95(1.0 / 3.0, 3), wilson_interval(1, 3, Z_95_PERCENT));
    }
}
