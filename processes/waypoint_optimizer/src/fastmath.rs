//! Branch-free `exp` and `ln` for the MI kernels: plain arithmetic and bit operations only (no
//! libm call, no table), so that loops over slices auto-vectorize (glibc's scalar exp and log
//! were a third of an MI + gradient evaluation). No `mul_add`: Rust never contracts `a*b + c`,
//! so the results are the same bits on every x86-64 whatever SIMD width the loop gets.
//!
//! Accuracy (tested against std below): a few ulp over the ranges the kernels use.

/// 1.5·2⁵²: adding and subtracting it rounds a |y| < 2⁵¹ to the nearest integer, and leaves that
/// integer in the low mantissa bits.
const SHIFT: f64 = 6_755_399_441_055_744.0;
const LOG2_E: f64 = std::f64::consts::LOG2_E;
/// ln 2 split so that n·LN2_HI is exact for |n| < 2¹¹ (fdlibm's constants).
const LN2_HI: f64 = 6.931_471_803_691_238_164_9e-1;
const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;

/// Smallest argument of [`exp`]: below it the result would be subnormal and is 0 instead.
pub const EXP_MIN_ARG: f64 = -708.0;
/// Largest argument of [`exp`] (clamped above).
pub const EXP_MAX_ARG: f64 = 709.0;

/// e^x; 0 below EXP_MIN_ARG, e^EXP_MAX_ARG above EXP_MAX_ARG; NaN gives NaN.
/// Cody–Waite reduction x = n ln 2 + r, |r| ≤ ln2/2, then degree-13 Taylor (truncation
/// < 5e−18 relative) and the scale 2ⁿ built from the exponent bits.
#[inline(always)]
pub fn exp(x: f64) -> f64 {
    let underflow = x < EXP_MIN_ARG;
    let x = if underflow { EXP_MIN_ARG } else { x };
    let x = if x > EXP_MAX_ARG { EXP_MAX_ARG } else { x };
    let t = x * LOG2_E + SHIFT;
    let n = t - SHIFT;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // Estrin's scheme (dependency depth 8 instead of Horner's 26: the loops are latency bound)
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let p01 = 1.0 + r;
    let p23 = 0.5 + r * (1.0 / 6.0);
    let p45 = 1.0 / 24.0 + r * (1.0 / 120.0);
    let p67 = 1.0 / 720.0 + r * (1.0 / 5_040.0);
    let p89 = 1.0 / 40_320.0 + r * (1.0 / 362_880.0);
    let p1011 = 1.0 / 3_628_800.0 + r * (1.0 / 39_916_800.0);
    let p1213 = 1.0 / 479_001_600.0 + r * (1.0 / 6_227_020_800.0);
    let q03 = p01 + p23 * r2;
    let q47 = p45 + p67 * r2;
    let q811 = p89 + p1011 * r2;
    let p = (q03 + q47 * r4) + (q811 + p1213 * r4) * r8;
    // t's low 12 bits hold n (two's complement); n + 1023 ∈ [2, 2046] after the clamp
    let scale = f64::from_bits(t.to_bits().wrapping_add(1023) << 52);
    // below e^−708 the result would be subnormal: 0 (as libm's underflow to 0 would give for
    // the products it feeds, e.g. a huge Q times an underflowed plume)
    if underflow {
        0.0
    } else {
        p * scale
    }
}

/// ln x for positive normal x (the callers guarantee x ≥ a positive normal floor).
/// musl's reduction x = 2ᵏ·m with m ∈ [√½, √2), then ln m = 2 atanh(s), s = (m−1)/(m+1),
/// |s| ≤ 0.1716, as the odd series to s²¹ (truncation < 3e−17 relative).
#[inline(always)]
pub fn ln(x: f64) -> f64 {
    let u = x.to_bits().wrapping_add(0x3ff0_0000_0000_0000 - 0x3fe6_a09e_0000_0000);
    // k = exponent of u − 1023 as a float, without an int → float conversion
    let k = f64::from_bits(0x4330_0000_0000_0000 | (u >> 52)) - (4_503_599_627_370_496.0 + 1023.0);
    let m = f64::from_bits((u & 0x000f_ffff_ffff_ffff) + 0x3fe6_a09e_0000_0000);
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let z = s * s;
    // Σ_{j=0}^{9} z^j/(2j+3) by Estrin's scheme (see exp)
    let z2 = z * z;
    let z4 = z2 * z2;
    let p01 = 1.0 / 3.0 + z * (1.0 / 5.0);
    let p23 = 1.0 / 7.0 + z * (1.0 / 9.0);
    let p45 = 1.0 / 11.0 + z * (1.0 / 13.0);
    let p67 = 1.0 / 15.0 + z * (1.0 / 17.0);
    let p89 = 1.0 / 19.0 + z * (1.0 / 21.0);
    let q = (p01 + p23 * z2) + ((p45 + p67 * z2) + p89 * z4) * z4;
    // ln m = 2s + 2s·z·q, summed as f − (f − 2s) would lose bits; 2s(1 + zq) keeps ~1 ulp
    let ln_m = 2.0 * s + 2.0 * s * (z * q);
    k * LN2_HI + (ln_m + k * LN2_LO)
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};

    fn ulps(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs() / f64::EPSILON
    }

    #[test]
    fn exp_matches_std_to_a_few_ulp() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let x: f64 = match i % 3 {
                0 => rng.gen_range(-1.0..1.0),
                1 => rng.gen_range(-50.0..5.0),
                _ => rng.gen_range(-707.0..708.0),
            };
            worst = worst.max(ulps(super::exp(x), x.exp()));
        }
        assert!(worst < 4.0, "worst {worst} ulp");
        assert_eq!(super::exp(0.0), 1.0);
        assert!(super::exp(f64::NAN).is_nan());
        assert_eq!(super::exp(-708.5), 0.0);
        assert!(super::exp(super::EXP_MIN_ARG) > 0.0 && super::exp(super::EXP_MIN_ARG) < 1e-307);
        assert!(super::exp(1e6).is_finite());
    }

    #[test]
    fn ln_matches_std_to_a_few_ulp() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let x: f64 = match i % 4 {
                0 => rng.gen_range(0.5..2.0),
                1 => rng.gen_range(1e-9..1.0),
                2 => 10f64.powf(rng.gen_range(-300.0..300.0)),
                _ => rng.gen_range(0.9..1.1),
            };
            let want = x.ln();
            // near x = 1 compare absolutely against ln's scale (relative error of a tiny ln x
            // is not what the kernels need, but check it is still small)
            let err = ((super::ln(x) - want) / want.abs().max(1e-3)).abs() / f64::EPSILON;
            worst = worst.max(err);
        }
        assert!(worst < 4.0, "worst {worst} ulp");
        assert_eq!(super::ln(1.0), 0.0);
        assert!(ulps(super::ln(f64::MIN_POSITIVE), f64::MIN_POSITIVE.ln()) < 2.0);
        assert!(ulps(super::ln(f64::MAX), f64::MAX.ln()) < 2.0);
    }
}
