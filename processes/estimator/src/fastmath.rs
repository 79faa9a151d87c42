//! Branch-free `exp` and `ln` for the likelihood's inner loop, written so the compiler vectorizes
//! them (no calls, no tables): Cody–Waite range reduction and polynomials evaluated with
//! `mul_add`. Every operation is a correctly rounded IEEE operation (`mul_add` included, with or
//! without hardware FMA), so the results are the same on every x86-64 machine and thread count.
//! Accuracy: within a few units in the last place of `f64::exp` / `f64::ln` (tested), far below
//! what the particle weights can resolve.

/// Defines `$name`, which runs `$generic` compiled for AVX2 + FMA when the CPU has them
/// (chosen at run time) and as it is otherwise. Without it, a `mul_add` outside such a function
/// is a call to the C library's `fma` (the crate is built for baseline x86-64); both paths are
/// correctly rounded, so they give the same bits.
macro_rules! fma_dispatch {
    ($(#[$meta:meta])* $vis:vis fn $name:ident via $fast:ident = $generic:ident ($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)?) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn $fast($($arg: $ty),*) $(-> $ret)? {
            $generic($($arg),*)
        }
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports the features the function was compiled for.
                    return unsafe { $fast($($arg),*) };
                }
            }
            $generic($($arg),*)
        }
    };
}
pub(crate) use fma_dispatch;

const LOG2_E: f64 = std::f64::consts::LOG2_E;
/// ln 2 split for the reduction: the nearest double and the remainder.
const LN_2: f64 = std::f64::consts::LN_2;
const LN_2_LOW: f64 = 2.319_046_813_846_299_6e-17;
/// 1.5 · 2^52: adding it rounds to an integer held in the low mantissa bits.
const ROUND_SHIFT: f64 = 6_755_399_441_055_744.0;

/// e^x for x in [−708, 708] (clamped there: e^−708 ≈ 3e−308 stands in for anything smaller,
/// e^708 for anything larger). NaN gives NaN.
#[inline(always)]
pub fn exp(x: f64) -> f64 {
    let x = x.clamp(-708.0, 708.0);
    let shifted = x.mul_add(LOG2_E, ROUND_SHIFT);
    let k = shifted - ROUND_SHIFT;
    let r = (-k).mul_add(LN_2, x);
    let r = (-k).mul_add(LN_2_LOW, r);
    // Taylor series to degree 13 on |r| ≤ ln2/2 (truncation < 1e-17 relative)
    let mut p: f64 = 1.0 / 6_227_020_800.0;
    p = p.mul_add(r, 1.0 / 479_001_600.0);
    p = p.mul_add(r, 1.0 / 39_916_800.0);
    p = p.mul_add(r, 1.0 / 3_628_800.0);
    p = p.mul_add(r, 1.0 / 362_880.0);
    p = p.mul_add(r, 1.0 / 40_320.0);
    p = p.mul_add(r, 1.0 / 5_040.0);
    p = p.mul_add(r, 1.0 / 720.0);
    p = p.mul_add(r, 1.0 / 120.0);
    p = p.mul_add(r, 1.0 / 24.0);
    p = p.mul_add(r, 1.0 / 6.0);
    p = p.mul_add(r, 0.5);
    p = p.mul_add(r, 1.0);
    p = p.mul_add(r, 1.0);
    // 2^k from the integer in the low bits of `shifted` (k in [−1022, 1022])
    let scale = f64::from_bits(shifted.to_bits().wrapping_add(1023) << 52);
    p * scale
}

/// ln x for positive normal x (the likelihood's r² ≥ a² and μ ≥ its floor). Other inputs give
/// unspecified finite or non-finite values (callers select them away).
#[inline(always)]
pub fn ln(x: f64) -> f64 {
    let bits = x.to_bits();
    let exponent_bits = bits >> 52;
    let mantissa = f64::from_bits((bits & 0x000F_FFFF_FFFF_FFFF) | 0x3FF0_0000_0000_0000);
    let big = mantissa > std::f64::consts::SQRT_2;
    let m = if big { mantissa * 0.5 } else { mantissa };
    // exponent as f64 without an integer conversion instruction
    let e = f64::from_bits(0x4330_0000_0000_0000 | exponent_bits) - (4_503_599_627_370_496.0 + 1023.0)
        + if big { 1.0 } else { 0.0 };
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let z = s * s;
    // ln m = 2 atanh s = 2s (1 + z/3 + z²/5 + …), |s| ≤ 0.1716, z ≤ 0.0295: terms to z^10
    let mut p: f64 = 1.0 / 21.0;
    p = p.mul_add(z, 1.0 / 19.0);
    p = p.mul_add(z, 1.0 / 17.0);
    p = p.mul_add(z, 1.0 / 15.0);
    p = p.mul_add(z, 1.0 / 13.0);
    p = p.mul_add(z, 1.0 / 11.0);
    p = p.mul_add(z, 1.0 / 9.0);
    p = p.mul_add(z, 1.0 / 7.0);
    p = p.mul_add(z, 1.0 / 5.0);
    p = p.mul_add(z, 1.0 / 3.0);
    // 2s + 2s·z·p: the leading term kept exact
    let two_s = 2.0 * s;
    let ln_m = (two_s * z).mul_add(p, two_s);
    e.mul_add(LN_2, e.mul_add(LN_2_LOW, ln_m))
}

/// 2/π, and π/2 as a sum of three doubles for the reduction of [`sin_cos`] (with fused
/// multiply-adds, x − k·π/2 is then accurate to well under an ulp of the result for |k| < 2^17).
const FRAC_2_PI: f64 = std::f64::consts::FRAC_2_PI;
const PI_2_HIGH: f64 = 1.570_796_326_794_896_6;
const PI_2_MID: f64 = 6.123_233_995_736_766e-17;
const PI_2_LOW: f64 = -1.497_384_904_859_169_8e-33;

/// (sin x, cos x) for |x| ≤ 1e5 (the filter's angles are within a few turns of 0); larger
/// arguments fall back to `f64::sin_cos`. Branch-free for the usual range: x = kπ/2 + r with
/// |r| ≤ π/4, then the minimax polynomials of fdlibm's kernel sin/cos (degree 13 / 14) on r and
/// the quadrant's swap and signs. Accuracy: within a few units in the last place (tested).
#[inline(always)]
pub fn sin_cos(x: f64) -> (f64, f64) {
    if !(x.abs() <= 1e5) {
        return x.sin_cos();
    }
    let shifted = x.mul_add(FRAC_2_PI, ROUND_SHIFT);
    let k = shifted - ROUND_SHIFT;
    let quadrant = shifted.to_bits() & 3;
    let r = (-k).mul_add(PI_2_HIGH, x);
    let r = (-k).mul_add(PI_2_MID, r);
    let r = (-k).mul_add(PI_2_LOW, r);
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
    match quadrant {
        0 => (sin, cos),
        1 => (cos, -sin),
        2 => (-sin, -cos),
        _ => (-cos, sin),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn relative(a: f64, b: f64) -> f64 {
        if a == b {
            0.0
        } else {
            (a - b).abs() / b.abs()
        }
    }

    #[test]
    fn exp_matches_std() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut worst: f64 = 0.0;
        for i in 0..200_000 {
            let x = if i % 2 == 0 { rng.gen_range(-708.0..708.0) } else { rng.gen_range(-40.0..5.0) };
            worst = worst.max(relative(exp(x), x.exp()));
        }
        for x in [0.0, -0.0, 1.0, -1.0, 0.5 * LN_2, -0.5 * LN_2, 1e-300, -1e-20, 700.0, -707.9] {
            worst = worst.max(relative(exp(x), x.exp()));
        }
        assert!(worst < 1e-15, "worst relative error {worst:e}");
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-1000.0), exp(-708.0));
        assert!(exp(f64::NAN).is_nan());
    }

    #[test]
    fn ln_matches_std() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut worst_abs: f64 = 0.0;
        for i in 0..200_000 {
            let x: f64 = match i % 3 {
                0 => rng.gen_range(1e-12..1e6),
                1 => rng.gen_range(0.5..2.0),
                _ => 10f64.powf(rng.gen_range(-300.0..300.0)),
            };
            // absolute error relative to max(1, |ln x|): near x = 1 ln x → 0
            let e = (ln(x) - x.ln()).abs() / x.ln().abs().max(1.0);
            worst_abs = worst_abs.max(e);
        }
        assert!(worst_abs < 1e-15, "worst error {worst_abs:e}");
        assert_eq!(ln(1.0), 0.0);
        assert!((ln(std::f64::consts::E) - 1.0).abs() < 1e-15);
        assert!((ln(2.0) - LN_2).abs() < 1e-16);
    }

    #[test]
    fn sin_cos_matches_std() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut worst: f64 = 0.0;
        for i in 0..200_000 {
            let x: f64 = match i % 3 {
                0 => rng.gen_range(0.0..std::f64::consts::TAU),
                1 => rng.gen_range(-20.0..20.0),
                _ => rng.gen_range(-1e5..1e5),
            };
            let (s, c) = sin_cos(x);
            let (s0, c0) = x.sin_cos();
            worst = worst.max((s - s0).abs()).max((c - c0).abs());
        }
        assert!(worst < 1e-15, "worst absolute error {worst:e}");
        for x in [0.0, std::f64::consts::FRAC_PI_4, std::f64::consts::FRAC_PI_2, std::f64::consts::PI, 1e6, -3e7] {
            let (s, c) = sin_cos(x);
            let (s0, c0) = x.sin_cos();
            assert!((s - s0).abs() < 1e-15 && (c - c0).abs() < 1e-15, "{x}");
        }
        assert_eq!(sin_cos(0.0), (0.0, 1.0));
        assert!(sin_cos(f64::NAN).0.is_nan());
    }
}
