//! Standard normal draws in bulk for the eq 7 random walk: raw ChaCha8 words, then a
//! branch-free Box–Muller transform that the compiler vectorizes (no calls, no tables, no
//! rejection), in place of one scalar ziggurat draw at a time.
//!
//! Each 64-bit word gives one pair: its high 32 bits the radius uniform u₁ ∈ (0, 1] (so
//! |z| ≤ √(2·32 ln 2) ≈ 6.66: the tail beyond has probability 3e−11, irrelevant to a random walk),
//! its low 32 bits the angle uniform u₂ ∈ [0, 1); z₁ = r cos 2πu₂, z₂ = r sin 2πu₂ with
//! r = √(−2 ln u₁). 32-bit angles and radii are far finer than the walk can resolve (tested:
//! moments, Kolmogorov–Smirnov distance and tails over 2²⁰ draws).
//!
//! Every operation is a correctly rounded IEEE operation (`ln` and the polynomials use
//! `mul_add`), so the values are the same bits with or without AVX2/FMA and on every thread.

use gas_model::fastmath;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// 2⁵²: `from_bits(0x4330… | n) − 2⁵²` is the integer n < 2³² as f64, exactly and without an
/// integer conversion instruction (AVX2 has none for unsigned 64-bit lanes).
const TWO_POW_52: f64 = 4_503_599_627_370_496.0;
/// 2⁻³².
const TWO_POW_MINUS_32: f64 = 1.0 / 4_294_967_296.0;
/// 1.5 · 2⁵²: adding and subtracting it rounds |y| < 2⁵¹ to the nearest integer and leaves the
/// integer in the low mantissa bits.
const ROUND_SHIFT: f64 = 6_755_399_441_055_744.0;

/// (sin 2πu, cos 2πu) for u ∈ [0, 1] (any |u| < 2²⁰ works), branch-free: 4u = k + f with k the
/// nearest integer (quadrant k mod 4) and |f| ≤ ½ exact, r = f·π/2 with |r| ≤ π/4, then fdlibm's
/// kernel sin/cos polynomials (as `fastmath::sin_cos`) and the quadrant's swap and signs as bit
/// operations. Accuracy: within a few units in the last place of `f64::sin_cos` (tested).
#[inline(always)]
pub fn sin_cos_turns(u: f64) -> (f64, f64) {
    let y = 4.0 * u;
    let shifted = y + ROUND_SHIFT;
    let k = shifted - ROUND_SHIFT;
    let quadrant = shifted.to_bits() & 3;
    let r = (y - k) * std::f64::consts::FRAC_PI_2;
    let z = r * r;
    let mut ps: f64 = 1.589_690_995_211_550_1e-10;
    ps = ps.mul_add(z, -2.505_076_025_340_686_3e-8);
    ps = ps.mul_add(z, 2.755_731_370_707_006_8e-6);
    ps = ps.mul_add(z, -1.984_126_982_985_795e-4);
    ps = ps.mul_add(z, 8.333_333_333_322_49e-3);
    ps = ps.mul_add(z, -1.666_666_666_666_663_2e-1);
    let sin = (r * z).mul_add(ps, r);
    let mut pc: f64 = -1.135_964_755_778_819_5e-11;
    pc = pc.mul_add(z, 2.087_572_321_298_175e-9);
    pc = pc.mul_add(z, -2.755_731_435_139_066_3e-7);
    pc = pc.mul_add(z, 2.480_158_728_947_673e-5);
    pc = pc.mul_add(z, -1.388_888_888_887_411e-3);
    pc = pc.mul_add(z, 4.166_666_666_666_66e-2);
    let cos = (z * z).mul_add(pc, (-0.5f64).mul_add(z, 1.0));
    // quadrant 0: (s, c), 1: (c, −s), 2: (−s, −c), 3: (−c, s)
    let swap = quadrant & 1 == 1;
    let (a, b) = if swap { (cos, sin) } else { (sin, cos) };
    let sin_sign = (quadrant & 2) << 62;
    let cos_sign = ((quadrant + 1) & 2) << 62;
    (f64::from_bits(a.to_bits() ^ sin_sign), f64::from_bits(b.to_bits() ^ cos_sign))
}

/// Box–Muller on raw words: pair i from `words[i]` goes to `cosines[i]` (r cos 2πu₂) and
/// `sines[i]` (r sin 2πu₂). Extra output slots (if a slice is longer) are left alone.
#[inline(always)]
fn box_muller_generic(words: &[u64], cosines: &mut [f64], sines: &mut [f64]) {
    for ((w, c), s) in words.iter().zip(cosines.iter_mut()).zip(sines.iter_mut()) {
        let high = w >> 32;
        let low = w & 0xFFFF_FFFF;
        let radius_uniform = (f64::from_bits(0x4330_0000_0000_0000 | high) - TWO_POW_52 + 1.0) * TWO_POW_MINUS_32;
        let angle_uniform = (f64::from_bits(0x4330_0000_0000_0000 | low) - TWO_POW_52) * TWO_POW_MINUS_32;
        // ln u₁ ≤ 0 for u₁ ∈ (0, 1]; the max keeps a −0 away from the square root
        let r = (-2.0 * fastmath::ln(radius_uniform)).max(0.0).sqrt();
        let (sin, cos) = sin_cos_turns(angle_uniform);
        *c = r * cos;
        *s = r * sin;
    }
}

gas_model::fma_dispatch!(
    /// Box–Muller on raw ChaCha words (see the module docs): `cosines[i]`, `sines[i]` are the two
    /// independent standard normals of `words[i]`. Compiled for AVX2 + FMA when the CPU has them
    /// (same bits either way).
    pub fn box_muller via box_muller_fma = box_muller_generic(words: &[u64], cosines: &mut [f64], sines: &mut [f64])
);

/// Pairs per block of [`fill_standard_normal`]: the words and both halves stay in L1.
const FILL_BLOCK: usize = 256;

/// Fills `out` with independent standard normals from `rng` (one 64-bit word per two values, in
/// the order cos, sin of each word; an odd last value uses a word of its own).
pub fn fill_standard_normal(rng: &mut ChaCha8Rng, out: &mut [f64]) {
    let mut words = [0u64; FILL_BLOCK];
    let mut cosines = [0.0; FILL_BLOCK];
    let mut sines = [0.0; FILL_BLOCK];
    for block in out.chunks_mut(2 * FILL_BLOCK) {
        let pairs = block.len().div_ceil(2);
        let words = &mut words[..pairs];
        rng.fill(words);
        box_muller(words, &mut cosines[..pairs], &mut sines[..pairs]);
        for (i, o) in block.iter_mut().enumerate() {
            let pair = i / 2;
            *o = if i % 2 == 0 { cosines[pair] } else { sines[pair] };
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
                            + t * (0.278_868_07
                                + t * (-1.135_203_98 + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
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
    fn sin_cos_turns_matches_std() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut worst: f64 = 0.0;
        for i in 0..200_000u32 {
            let u: f64 = if i % 2 == 0 { rng.gen() } else { f64::from(rng.gen::<u32>()) * TWO_POW_MINUS_32 };
            let (s, c) = sin_cos_turns(u);
            let (s0, c0) = (std::f64::consts::TAU * u).sin_cos();
            worst = worst.max((s - s0).abs()).max((c - c0).abs());
        }
        // 2πu itself is rounded once in the reference: a few ulp of 2π
        assert!(worst < 2e-15, "worst absolute error {worst:e}");
        for (u, s0, c0) in [(0.0, 0.0, 1.0), (0.25, 1.0, 0.0), (0.5, 0.0, -1.0), (0.75, -1.0, 0.0), (1.0, 0.0, 1.0)] {
            let (s, c) = sin_cos_turns(u);
            assert!((s - s0).abs() < 1e-16 && (c - c0).abs() < 1e-16, "u = {u}: ({s}, {c})");
        }
        let (s, c) = sin_cos_turns(0.125);
        assert!((s - std::f64::consts::FRAC_1_SQRT_2).abs() < 3e-16 && (c - std::f64::consts::FRAC_1_SQRT_2).abs() < 3e-16);
    }

    #[test]
    fn dispatched_and_generic_give_the_same_bits() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut words = vec![0u64; 4096];
        rng.fill(&mut words[..]);
        words[0] = 0;
        words[1] = u64::MAX;
        let (mut c1, mut s1, mut c2, mut s2) = (vec![0.0; 4096], vec![0.0; 4096], vec![0.0; 4096], vec![0.0; 4096]);
        box_muller(&words, &mut c1, &mut s1);
        box_muller_generic(&words, &mut c2, &mut s2);
        for i in 0..4096 {
            assert_eq!(c1[i].to_bits(), c2[i].to_bits());
            assert_eq!(s1[i].to_bits(), s2[i].to_bits());
        }
        // word 0: u₁ = 2⁻³² (the largest radius), u₂ = 0 (angle 0)
        assert!((c1[0] - (64.0 * std::f64::consts::LN_2).sqrt()).abs() < 1e-12 && s1[0] == 0.0);
        // all ones: u₁ = 1 (radius 0)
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
