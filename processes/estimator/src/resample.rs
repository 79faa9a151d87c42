//! Effective sample size (eq 13) and systematic resampling (Arulampalam et al. 2002).

use rand::Rng;

/// Eq 13's effective sample size `1 / Σ w_i²` of normalized weights (summed in index order).
pub fn effective_sample_size(weights: &[f64]) -> f64 {
    let s: f64 = weights.iter().map(|w| w * w).sum();
    if s > 0.0 {
        1.0 / s
    } else {
        0.0
    }
}

/// Systematic resampling: one uniform offset u ~ U[0, 1/n), points u + i/n against the cumulative
/// weights. Writes the ancestor index of each of the `n = ancestors.len()` outputs (ascending).
/// Weights need not be normalized; all-zero weights give the identity.
pub fn systematic_resample<R: Rng>(weights: &[f64], ancestors: &mut [usize], rng: &mut R) {
    let n = ancestors.len();
    let total: f64 = weights.iter().sum();
    if n == 0 || weights.is_empty() {
        return;
    }
    if !(total > 0.0 && total.is_finite()) {
        for (i, a) in ancestors.iter_mut().enumerate() {
            *a = i.min(weights.len() - 1);
        }
        return;
    }
    let step = total / n as f64;
    let u0: f64 = rng.gen::<f64>() * step;
    let mut cumulative = weights[0];
    let mut j = 0;
    for (i, a) in ancestors.iter_mut().enumerate() {
        let point = u0 + i as f64 * step;
        while point >= cumulative && j + 1 < weights.len() {
            j += 1;
            cumulative += weights[j];
        }
        *a = j;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn ess_reference_values() {
        assert!((effective_sample_size(&[0.25; 4]) - 4.0).abs() < 1e-12);
        assert!((effective_sample_size(&[1.0, 0.0, 0.0]) - 1.0).abs() < 1e-12);
        // 1 / (0.5² + 0.25² + 0.25²) = 1 / 0.375
        assert!((effective_sample_size(&[0.5, 0.25, 0.25]) - 1.0 / 0.375).abs() < 1e-12);
    }

    /// Unbiased: the mean offspring count of particle i is n·w_i, and systematic resampling gives
    /// each count as ⌊n w_i⌋ or ⌈n w_i⌉ (its low-variance property).
    #[test]
    fn systematic_counts_are_unbiased() {
        let weights = [0.05, 0.3, 0.0, 0.125, 0.025, 0.5];
        let n = 10;
        let draws = 200_000;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut totals = [0u64; 6];
        let mut ancestors = vec![0; n];
        for _ in 0..draws {
            systematic_resample(&weights, &mut ancestors, &mut rng);
            let mut counts = [0u64; 6];
            for &a in &ancestors {
                counts[a] += 1;
            }
            for i in 0..6 {
                let expected = weights[i] * n as f64;
                assert!((counts[i] as f64 - expected).abs() < 1.0 + 1e-9, "count {i} = {}", counts[i]);
                totals[i] += counts[i];
            }
        }
        for i in 0..6 {
            let mean = totals[i] as f64 / draws as f64;
            let expected = weights[i] * n as f64;
            // the count is Bernoulli on top of ⌊n w⌋: std of the mean ≤ 0.5 / sqrt(draws) ≈ 0.0011
            assert!((mean - expected).abs() < 0.006, "particle {i}: mean {mean} vs {expected}");
        }
        assert_eq!(totals[2], 0, "a zero-weight particle is never drawn");
    }
}
