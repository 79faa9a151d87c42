//! Standard normal draws in bulk for the eq 7 random walk: raw ChaCha8 words, then a
//! branch-free single-precision Box–Muller transform that the compiler vectorizes eight lanes
//! wide (no calls, no tables, no rejection), in place of one scalar ziggurat draw at a time.
//!
//! Each pair of normals takes two 32-bit words: the radius word gives u₁ ∈ (0, 1] at full 32-bit
//! resolution near 0 (so |z| ≤ √(2·32 ln 2) ≈ 6.66: the tail beyond has probability 3e−11), the
//! angle word u₂ ∈ [0, 1) at 24 bits; z₁ = r cos 2πu₂, z₂ = r sin 2πu₂ with r = √(−2 ln u₁).
//! Single precision (relative error ~1e−7 per draw, the polynomials truncated accordingly) is far
//! finer than a random walk can resolve, and it doubles the SIMD width: the double-precision
//! transform with full-accuracy `ln`/`sin_cos` was latency bound at ~10 ns per pair. Tested:
//! moments, Kolmogorov–Smirnov distance, tails over 2²⁰ draws.
//!
//! Only correctly rounded IEEE single-precision operations (no `mul_add`, which Rust never
//! contracts into), so the values are the same bits with or without AVX2 and on every thread.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// 2⁻³¹ and 2⁻²⁴: the scales of the radius and the angle uniforms.
const TWO_POW_MINUS_31: f32 = 1.0 / 2_147_483_648.0;
const TWO_POW_MINUS_24: f32 = 1.0 / 16_777_216.0;
/// 1.5 · 2²³: adding and subtracting it rounds |y| < 2²² to the nearest integer and leaves the
/// integer in the low mantissa bits.
const ROUND_SHIFT_F32: f32 = 12_582_912.0;

/// (sin 2πu, cos 2πu) in single precision for u ∈ [0, 1], branch-free: 4u = k + f with k the
/// nearest integer (quadrant k mod 4) and |f| ≤ ½ exact, r = f·π/2 with |r| ≤ π/4, Taylor
/// polynomials to r⁹ / r¹⁰ (truncation < 2e−9, below f32's 6e−8), then the quadrant's swap and
/// signs as bit operations. Accuracy: a few f32 ulp (tested against `f64::sin_cos`).
#[inline(always)]
pub fn sin_cos_turns_f32(u: f32) -> (f32, f32) {
    let y = 4.0 * u;
    let shifted = y + ROUND_SHIFT_F32;
    let k = shifted - ROUND_SHIFT_F32;
    let quadrant = shifted.to_bits() & 3;
    let r = (y - k) * std::f32::consts::FRAC_PI_2;
    let z = r * r;
    let sin = r + r * z * (-1.0 / 6.0 + z * (1.0 / 120.0 + z * (-1.0 / 5_040.0 + z * (1.0 / 362_880.0))));
    let cos = 1.0 - 0.5 * z + z * z * (1.0 / 24.0 + z * (-1.0 / 720.0 + z * (1.0 / 40_320.0 - z * (1.0 / 3_628_800.0))));
    // quadrant 0: (s, c), 1: (c, −s), 2: (−s, −c), 3: (−c, s)
    let swap = quadrant & 1 == 1;
    let (a, b) = if swap { (cos, sin) } else { (sin, cos) };
    let sin_sign = (quadrant & 2) << 30;
    let cos_sign = ((quadrant + 1) & 2) << 30;
    (f32::from_bits(a.to_bits() ^ sin_sign), f32::from_bits(b.to_bits() ^ cos_sign))
}

/// ln x in single precision for positive normal x (the radius uniforms, in [2⁻³², 1]),
/// branch-free: x = 2ᵉ·m with m ∈ [√½, √2), ln m = 2 atanh s, s = (m−1)/(m+1), |s| ≤ 0.1716, as
/// the odd series to s⁹ (truncation < 3e−9 relative). Accuracy: a few f32 ulp (tested).
#[inline(always)]
pub fn ln_f32(x: f32) -> f32 {
    let bits = x.to_bits();
    let mantissa = f32::from_bits((bits & 0x007F_FFFF) | 0x3F80_0000);
    let big = mantissa > std::f32::consts::SQRT_2;
    let m = if big { mantissa * 0.5 } else { mantissa };
    let e = ((bits >> 23) as i32 - 127 + i32::from(big)) as f32;
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let z = s * s;
    let ln_m = 2.0 * s + 2.0 * s * z * (1.0 / 3.0 + z * (1.0 / 5.0 + z * (1.0 / 7.0 + z * (1.0 / 9.0))));
    e * std::f32::consts::LN_2 + ln_m
}

/// Box–Muller on raw words: pair i from `radius_words[i]` and `angle_words[i]` goes to
/// `cosines[i]` (r cos 2πu₂) and `sines[i]` (r sin 2πu₂), in single precision (f32 outputs keep
/// the loop eight lanes wide; f64 ones made the compiler choose four). Extra slots of longer slices are left
/// alone.
#[inline(always)]
fn box_muller_generic(radius_words: &[u32], angle_words: &[u32], cosines: &mut [f32], sines: &mut [f32]) {
    for (((rw, aw), c), s) in radius_words.iter().zip(angle_words).zip(cosines.iter_mut()).zip(sines.iter_mut()) {
        // (⌊w/2⌋ + ½)·2⁻³¹ ∈ (0, 1]: exact near 0 (the tail), rounded to 24 bits near 1
        let radius_uniform = (((rw >> 1) as i32) as f32 + 0.5) * TWO_POW_MINUS_31;
        let angle_uniform = (((aw >> 8) as i32) as f32) * TWO_POW_MINUS_24;
        // ln u₁ ≤ 0 for u₁ ∈ (0, 1]; the select (not `max`, whose choice between −0 and +0 is
        // unspecified and differs between SSE and AVX code) keeps a −0 away from the square root
        let t = -2.0 * ln_f32(radius_uniform);
        let r = (if t > 0.0 { t } else { 0.0 }).sqrt();
        let (sin, cos) = sin_cos_turns_f32(angle_uniform);
        *c = r * cos;
        *s = r * sin;
    }
}

gas_model::fma_dispatch!(avx2:
    /// Box–Muller on raw ChaCha words (see the module docs): `cosines[i]`, `sines[i]` are the two
    /// independent standard normals of `radius_words[i]` and `angle_words[i]`. Compiled for AVX2
    /// when the CPU has it (same bits either way).
    pub fn box_muller via box_muller_avx2 = box_muller_generic(radius_words: &[u32], angle_words: &[u32], cosines: &mut [f32], sines: &mut [f32])
);

/// Pairs per block of [`fill_standard_normal`]: the words and both halves stay in L1.
const FILL_BLOCK: usize = 256;

/// Fills `out` with independent standard normals from `rng` (per block of up to 2·`FILL_BLOCK`
/// values: its radius words, then its angle words in one `fill`; values in the order cos, sin of
/// each pair; an odd last value uses a pair of its own).
pub fn fill_standard_normal(rng: &mut ChaCha8Rng, out: &mut [f64]) {
    let mut words = [0u32; 2 * FILL_BLOCK];
    let mut cosines = [0.0f32; FILL_BLOCK];
    let mut sines = [0.0f32; FILL_BLOCK];
    for block in out.chunks_mut(2 * FILL_BLOCK) {
        let pairs = block.len().div_ceil(2);
        let words = &mut words[..2 * pairs];
        rng.fill(&mut words[..]);
        let (radius, angle) = words.split_at(pairs);
        box_muller(radius, angle, &mut cosines[..pairs], &mut sines[..pairs]);
        for (i, o) in block.iter_mut().enumerate() {
            let pair = i / 2;
            *o = f64::from(if i % 2 == 0 { cosines[pair] } else { sines[pair] });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// erfc x (Numerical Recipes' `erfcc`, Chebyshev fit, fractional error < 1.2e−7 everywhere):
    /// the reference CDF of the tests, itself checked against tabulated values below.
    fn erfc(x: f64) -> f64 {
        let z = x.abs();
        let t = 1.0 / (1.0 + 0.5 * z);
        let poly = -z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07 + t * (-1.135_203_98 + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
        let ans = t * poly.exp();
        if x >= 0.0 {
            ans
        } else {
            2.0 - ans
        }
    }

    fn normal_cdf(x: f64) -> f64 {
        0.5 * erfc(-x / std::f64::consts::SQRT_2)
    }

    #[test]
    #[allow(clippy::excessive_precision)] // the table's values as published
    fn erfc_matches_tabulated_values() {
        // Abramowitz & Stegun table 7.1 / high-precision values
        let table = [
            (0.0, 1.0),
            (0.5, 0.479_500_122_186_953_5),
            (1.0, 0.157_299_207_050_285_13),
            (1.5, 0.033_894_853_524_689_27),
            (2.0, 0.004_677_734_981_047_266),
            (3.0, 2.209_049_699_858_544e-5),
            (-1.0, 1.842_700_792_949_714_9),
        ];
        for (x, want) in table {
            let got = erfc(x);
            assert!(((got - want) / want).abs() < 2e-7, "erfc({x}) = {got}, table {want}");
        }
        assert!((normal_cdf(1.0) - 0.841_344_746_068_542_9).abs() < 1e-7);
        assert!((normal_cdf(-2.0) - 0.022_750_131_948_179_2).abs() < 1e-8);
    }

    #[test]
    fn sin_cos_turns_f32_matches_std() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut worst: f64 = 0.0;
        for i in 0..200_000u32 {
            let u: f32 = if i % 2 == 0 { rng.gen() } else { (rng.gen::<u32>() >> 8) as f32 * TWO_POW_MINUS_24 };
            let (s, c) = sin_cos_turns_f32(u);
            let (s0, c0) = (std::f64::consts::TAU * f64::from(u)).sin_cos();
            worst = worst.max((f64::from(s) - s0).abs()).max((f64::from(c) - c0).abs());
        }
        // a few f32 ulp of 1 (6e−8)
        assert!(worst < 3e-7, "worst absolute error {worst:e}");
        for (u, s0, c0) in [(0.0f32, 0.0f32, 1.0f32), (0.25, 1.0, 0.0), (0.5, 0.0, -1.0), (0.75, -1.0, 0.0), (1.0, 0.0, 1.0)] {
            let (s, c) = sin_cos_turns_f32(u);
            assert!((s - s0).abs() < 1e-7 && (c - c0).abs() < 1e-7, "u = {u}: ({s}, {c})");
        }
        let (s, c) = sin_cos_turns_f32(0.125);
        assert!((s - std::f32::consts::FRAC_1_SQRT_2).abs() < 2e-7 && (c - std::f32::consts::FRAC_1_SQRT_2).abs() < 2e-7);
    }

    #[test]
    fn ln_f32_matches_std() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut worst: f64 = 0.0;
        for i in 0..200_000u32 {
            let x: f32 = match i % 3 {
                0 => rng.gen_range(0.5f32..2.0),
                1 => (((rng.gen::<u32>() >> 1) as f32) + 0.5) * TWO_POW_MINUS_31,
                _ => 2f32.powf(rng.gen_range(-32.0f32..0.0)),
            };
            let want = f64::from(x).ln();
            // relative to max(|ln x|, 1e−3): near x = 1 the radius √(−2 ln x) needs ln x only
            // to absolute accuracy
            let err = (f64::from(ln_f32(x)) - want).abs() / want.abs().max(1e-3);
            worst = worst.max(err);
        }
        assert!(worst < 5e-7, "worst error {worst:e}");
        assert_eq!(ln_f32(1.0), 0.0);
        assert!((ln_f32(TWO_POW_MINUS_31 * 0.5) - (-32.0 * std::f32::consts::LN_2)).abs() < 1e-5);
    }

    #[test]
    fn dispatched_and_generic_give_the_same_bits() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut words = vec![0u32; 8192];
        rng.fill(&mut words[..]);
        let (radius, angle) = words.split_at_mut(4096);
        radius[0] = 0;
        angle[0] = 0;
        radius[1] = u32::MAX;
        let (mut c1, mut s1, mut c2, mut s2) = (vec![0.0f32; 4096], vec![0.0f32; 4096], vec![0.0f32; 4096], vec![0.0f32; 4096]);
        box_muller(radius, angle, &mut c1, &mut s1);
        box_muller_generic(radius, angle, &mut c2, &mut s2);
        for i in 0..4096 {
            assert_eq!(c1[i].to_bits(), c2[i].to_bits());
            assert_eq!(s1[i].to_bits(), s2[i].to_bits());
        }
        // pair 0: u₁ = 2⁻³² (the largest radius, √(64 ln 2) ≈ 6.66), u₂ = 0 (angle 0)
        assert!((f64::from(c1[0]) - (64.0 * std::f64::consts::LN_2).sqrt()).abs() < 1e-5 && s1[0] == 0.0);
        // radius word all ones: u₁ = 1 (radius 0)
        assert_eq!(c1[1], 0.0);
    }

    /// 2²⁰ draws: moments, Kolmogorov–Smirnov distance to Φ, the tails, and the pairs uncorrelated.
    #[test]
    fn draws_are_standard_normal() {
        const N: usize = 1 << 20;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut z = vec![0.0; N];
        fill_standard_normal(&mut rng, &mut z);
        let n = N as f64;
        let mean = z.iter().sum::<f64>() / n;
        let m2 = z.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        let m3 = z.iter().map(|x| (x - mean).powi(3)).sum::<f64>() / n;
        let m4 = z.iter().map(|x| (x - mean).powi(4)).sum::<f64>() / n;
        let skew = m3 / m2.powf(1.5);
        let excess_kurtosis = m4 / (m2 * m2) - 3.0;
        // sampling standard errors: 1/√n, √(2/n), √(6/n), √(24/n); allow 4.5 of them
        assert!(mean.abs() < 4.5 / n.sqrt(), "mean {mean}");
        assert!((m2 - 1.0).abs() < 4.5 * (2.0 / n).sqrt(), "variance {m2}");
        assert!(skew.abs() < 4.5 * (6.0 / n).sqrt(), "skew {skew}");
        assert!(excess_kurtosis.abs() < 4.5 * (24.0 / n).sqrt(), "excess kurtosis {excess_kurtosis}");
        // consecutive values (cos and sin of one word) uncorrelated
        let pair_cov = z.chunks_exact(2).map(|p| p[0] * p[1]).sum::<f64>() / (n / 2.0);
        assert!(pair_cov.abs() < 4.5 / (n / 2.0).sqrt(), "pair covariance {pair_cov}");
        // tails against Poisson counting error
        for (threshold, p) in [(3.0, 2.699_796_063_260_186_6e-3), (4.0, 6.334_248_366_623_996e-5)] {
            let count = z.iter().filter(|x| x.abs() > threshold).count() as f64;
            let expected = n * p;
            assert!((count - expected).abs() < 4.5 * expected.sqrt(), "P(|z| > {threshold}): {count} vs {expected}");
        }
        assert!(z.iter().all(|x| x.abs() <= 6.67), "radius bound");
        // Kolmogorov–Smirnov: D_n against Φ; 1.95/√n is the 0.1 % critical value
        let mut sorted = z;
        sorted.sort_by(|a, b| a.total_cmp(b));
        let mut d: f64 = 0.0;
        for (i, x) in sorted.iter().enumerate() {
            let f = normal_cdf(*x);
            d = d.max((f - i as f64 / n).abs()).max(((i + 1) as f64 / n - f).abs());
        }
        assert!(d < 1.95 / n.sqrt(), "KS distance {d}");
    }

    /// The KS test can fail: a generator with a slightly wrong scale (σ = 1.02) is caught.
    #[test]
    fn kolmogorov_smirnov_detects_a_two_percent_scale_error() {
        const N: usize = 1 << 20;
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut z = vec![0.0; N];
        fill_standard_normal(&mut rng, &mut z);
        let mut sorted: Vec<f64> = z.iter().map(|x| 1.02 * x).collect();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let n = N as f64;
        let d = sorted.iter().enumerate().fold(0.0f64, |d, (i, x)| {
            let f = normal_cdf(*x);
            d.max((f - i as f64 / n).abs()).max(((i + 1) as f64 / n - f).abs())
        });
        assert!(d > 1.95 / n.sqrt(), "KS distance {d} missed a 2 % scale error");
    }
}
