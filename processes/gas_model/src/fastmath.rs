//! Branch-free `exp`, `ln` and `sin_cos` for the inner loops of the estimator and the waypoint
//! optimizer, written so the compiler vectorizes them (no calls, no tables): Cody–Waite range
//! reduction and polynomials. Every operation is a correctly rounded IEEE operation, so the
//! results are the same bits on every x86-64 machine, SIMD width and thread count.
//!
//! Two families, kept as they were measured (changing either would change results):
//! * [`exp`], [`ln`], [`sin_cos`] (the estimator's likelihood, reweighting, prediction and
//!   k-means features): Horner polynomials with `mul_add`, which is one correctly rounded
//!   operation with or without hardware FMA. Outside an AVX2 + FMA function (see
//!   [`fma_dispatch!`](crate::fma_dispatch)) `mul_add` is a call to the C library's `fma`, so
//!   their loops should run inside one.
//! * [`exp_unfused`], [`ln_unfused`] (the waypoint optimizer's mutual-information and planning
//!   likelihood kernels): Estrin's scheme with plain `*` and `+` only (Rust never contracts
//!   `a*b + c`), so loops over slices auto-vectorize at the baseline x86-64 target too (glibc's
//!   scalar exp and log were a third of an MI + gradient evaluation). They differ from the fused
//!   ones in the last bits and below e^−708 (0 instead of e^−708).
//!
//! Accuracy: within a few units in the last place of `f64::exp` / `f64::ln` / `f64::sin_cos`
//! (tested below), far below what the particle weights can resolve.
// The polynomial and reduction constants are written as fdlibm publishes them.
#![allow(clippy::excessive_precision)]

/// Defines `$name`, which runs `$generic` compiled for AVX2 + FMA when the CPU has them
/// (chosen at run time) and as it is otherwise. Without it, a `mul_add` outside such a function
/// is a call to the C library's `fma` (the crates are built for baseline x86-64); both paths are
/// correctly rounded, so they give the same bits.
///
/// Forms (`$fast` is defined by the macro in the first, written by hand in the second):
/// * `fma_dispatch!(/// docs
///   pub fn name via name_fma = name_generic(a: A, b: B) -> R);` defines the AVX2 + FMA copy
///   `name_fma` of `name_generic` and the dispatcher `name`;
/// * `fma_dispatch!(fn name calls name_avx2 else name_generic(a: A) -> R);` only the dispatcher,
///   for a hand-written `unsafe fn name_avx2` with `#[target_feature(enable = "avx2,fma")]`
///   (and `#[cfg(target_arch = "x86_64")]`) that must give the same results as `name_generic`;
/// * either form prefixed with `avx2:` detects and enables AVX2 only (kernels without `mul_add`;
///   a hand-written `$fast` then has `#[target_feature(enable = "avx2")]`).
#[macro_export]
macro_rules! fma_dispatch {
    (avx2: $(#[$meta:meta])* $vis:vis fn $name:ident via $fast:ident = $generic:ident ($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)?) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        unsafe fn $fast($($arg: $ty),*) $(-> $ret)? {
            $generic($($arg),*)
        }
        $crate::fma_dispatch!(avx2: $(#[$meta])* $vis fn $name calls $fast else $generic($($arg: $ty),*) $(-> $ret)?);
    };
    (avx2: $(#[$meta:meta])* $vis:vis fn $name:ident calls $fast:ident else $generic:ident ($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)?) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                if ::std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU supports the feature the function was compiled for.
                    return unsafe { $fast($($arg),*) };
                }
            }
            $generic($($arg),*)
        }
    };
    ($(#[$meta:meta])* $vis:vis fn $name:ident via $fast:ident = $generic:ident ($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)?) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn $fast($($arg: $ty),*) $(-> $ret)? {
            $generic($($arg),*)
        }
        $crate::fma_dispatch!($(#[$meta])* $vis fn $name calls $fast else $generic($($arg: $ty),*) $(-> $ret)?);
    };
    ($(#[$meta:meta])* $vis:vis fn $name:ident calls $fast:ident else $generic:ident ($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)?) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                if ::std::arch::is_x86_feature_detected!("avx2") && ::std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports the features the function was compiled for.
                    return unsafe { $fast($($arg),*) };
                }
            }
            $generic($($arg),*)
        }
    };
}

/// log₂ e, the reduction factor of both exps.
const LOG2_E: f64 = std::f64::consts::LOG2_E;
/// ln 2 split for the reduction: the nearest double and the remainder.
const LN_2: f64 = std::f64::consts::LN_2;
const LN_2_LOW: f64 = 2.319_046_813_846_299_6e-17;
/// 1.5 · 2^52: adding (and subtracting) it rounds a |y| < 2^51 to the nearest integer, and leaves
/// that integer in the low mantissa bits.
const ROUND_SHIFT: f64 = 6_755_399_441_055_744.0;

/// ln 2 split so that n·LN_2_HIGH_FDLIBM is exact for |n| < 2¹¹ (fdlibm's constants; the
/// reduction of the unfused functions, which cannot use a fused multiply-add to keep the bits).
const LN_2_HIGH_FDLIBM: f64 = 6.931_471_803_691_238_164_9e-1;
const LN_2_LOW_FDLIBM: f64 = 1.908_214_929_270_587_700_02e-10;

/// Smallest argument of [`exp_unfused`]: below it the result would be subnormal and is 0 instead.
pub const EXP_UNFUSED_MIN_ARG: f64 = -708.0;
/// Largest argument of [`exp_unfused`] (clamped above).
pub const EXP_UNFUSED_MAX_ARG: f64 = 709.0;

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
    let e = f64::from_bits(0x4330_0000_0000_0000 | exponent_bits) - (4_503_599_627_370_496.0 + 1023.0) + if big { 1.0 } else { 0.0 };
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
const PI_2_HIGH: f64 = std::f64::consts::FRAC_PI_2;
const PI_2_MID: f64 = 6.123_233_995_736_766e-17;
const PI_2_LOW: f64 = -1.497_384_904_859_169_8e-33;

/// (sin x, cos x) for |x| ≤ 1e5 (the filter's angles are within a few turns of 0); larger
/// arguments fall back to `f64::sin_cos`. Branch-free for the usual range: see
/// [`sin_cos_in_range`]. Accuracy: within a few units in the last place (tested).
#[inline(always)]
#[allow(clippy::neg_cmp_op_on_partial_ord)] // the negated test also sends NaN to the fallback
pub fn sin_cos(x: f64) -> (f64, f64) {
    if !(x.abs() <= 1e5) {
        return x.sin_cos();
    }
    sin_cos_in_range(x)
}

/// [`sin_cos`] without its out-of-range branch, so a loop over it vectorizes: x = kπ/2 + r with
/// |r| ≤ π/4, the minimax polynomials of fdlibm's kernel sin/cos (degree 13 / 14) on r, and the
/// quadrant's swap and signs as selects and bit operations. For |x| ≤ 1e5; larger |x| give
/// unspecified values (the caller patches them with [`sin_cos`]).
#[inline(always)]
pub fn sin_cos_in_range(x: f64) -> (f64, f64) {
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
    // quadrant 0: (s, c), 1: (c, −s), 2: (−s, −c), 3: (−c, s)
    let swap = quadrant & 1 == 1;
    let (a, b) = if swap { (cos, sin) } else { (sin, cos) };
    let sin_sign = (quadrant & 2) << 62;
    let cos_sign = ((quadrant + 1) & 2) << 62;
    (f64::from_bits(a.to_bits() ^ sin_sign), f64::from_bits(b.to_bits() ^ cos_sign))
}

/// e^x without `mul_add`; 0 below [`EXP_UNFUSED_MIN_ARG`], e^[`EXP_UNFUSED_MAX_ARG`] above it;
/// NaN gives NaN.
/// Cody–Waite reduction x = n ln 2 + r, |r| ≤ ln2/2, then degree-13 Taylor (truncation
/// < 5e−18 relative) and the scale 2ⁿ built from the exponent bits.
#[inline(always)]
pub fn exp_unfused(x: f64) -> f64 {
    let underflow = x < EXP_UNFUSED_MIN_ARG;
    let x = if underflow { EXP_UNFUSED_MIN_ARG } else { x };
    let x = if x > EXP_UNFUSED_MAX_ARG { EXP_UNFUSED_MAX_ARG } else { x };
    let t = x * LOG2_E + ROUND_SHIFT;
    let n = t - ROUND_SHIFT;
    let r = (x - n * LN_2_HIGH_FDLIBM) - n * LN_2_LOW_FDLIBM;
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

/// ln x without `mul_add`, for positive normal x (the callers guarantee x ≥ a positive normal
/// floor).
/// musl's reduction x = 2ᵏ·m with m ∈ [√½, √2), then ln m = 2 atanh(s), s = (m−1)/(m+1),
/// |s| ≤ 0.1716, as the odd series to s²¹ (truncation < 3e−17 relative).
#[inline(always)]
pub fn ln_unfused(x: f64) -> f64 {
    let u = x.to_bits().wrapping_add(0x3ff0_0000_0000_0000 - 0x3fe6_a09e_0000_0000);
    // k = exponent of u − 1023 as a float, without an int → float conversion
    let k = f64::from_bits(0x4330_0000_0000_0000 | (u >> 52)) - (4_503_599_627_370_496.0 + 1023.0);
    let m = f64::from_bits((u & 0x000f_ffff_ffff_ffff) + 0x3fe6_a09e_0000_0000);
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let z = s * s;
    // Σ_{j=0}^{9} z^j/(2j+3) by Estrin's scheme (see exp_unfused)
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
    k * LN_2_HIGH_FDLIBM + (ln_m + k * LN_2_LOW_FDLIBM)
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

    fn ulps(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs() / f64::EPSILON
    }

    #[test]
    fn exp_unfused_matches_std_to_a_few_ulp() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let x: f64 = match i % 3 {
                0 => rng.gen_range(-1.0..1.0),
                1 => rng.gen_range(-50.0..5.0),
                _ => rng.gen_range(-707.0..708.0),
            };
            worst = worst.max(ulps(exp_unfused(x), x.exp()));
        }
        assert!(worst < 4.0, "worst {worst} ulp");
        assert_eq!(exp_unfused(0.0), 1.0);
        assert!(exp_unfused(f64::NAN).is_nan());
        assert_eq!(exp_unfused(-708.5), 0.0);
        assert!(exp_unfused(EXP_UNFUSED_MIN_ARG) > 0.0 && exp_unfused(EXP_UNFUSED_MIN_ARG) < 1e-307);
        assert!(exp_unfused(1e6).is_finite());
    }

    #[test]
    fn ln_unfused_matches_std_to_a_few_ulp() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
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
            let err = ((ln_unfused(x) - want) / want.abs().max(1e-3)).abs() / f64::EPSILON;
            worst = worst.max(err);
        }
        assert!(worst < 4.0, "worst {worst} ulp");
        assert_eq!(ln_unfused(1.0), 0.0);
        assert!(ulps(ln_unfused(f64::MIN_POSITIVE), f64::MIN_POSITIVE.ln()) < 2.0);
        assert!(ulps(ln_unfused(f64::MAX), f64::MAX.ln()) < 2.0);
    }

    /// FNV-1a over the output bits of `f` on a fixed pseudo-random sweep.
    fn sweep_hash(seed: u64, draw: impl Fn(&mut ChaCha8Rng, usize) -> f64, f: impl Fn(f64) -> Vec<f64>) -> u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for i in 0..100_000 {
            let x = draw(&mut rng, i);
            for y in f(x) {
                h = (h ^ y.to_bits()).wrapping_mul(0x0000_0100_0000_01b3);
            }
        }
        h
    }
    fn draw_exp(rng: &mut ChaCha8Rng, i: usize) -> f64 {
        match i % 3 {
            0 => rng.gen_range(-750.0..750.0),
            1 => rng.gen_range(-40.0..5.0),
            _ => rng.gen_range(-1.0..1.0),
        }
    }
    fn draw_ln(rng: &mut ChaCha8Rng, i: usize) -> f64 {
        match i % 3 {
            // any positive normal double (uniform in the bit pattern: no libm in the inputs)
            0 => f64::from_bits(rng.gen_range(f64::MIN_POSITIVE.to_bits()..=f64::MAX.to_bits())),
            1 => rng.gen_range(0.5..2.0),
            _ => rng.gen_range(1e-12..1e6),
        }
    }
    fn draw_angle(rng: &mut ChaCha8Rng, i: usize) -> f64 {
        match i % 3 {
            // within |x| ≤ 1e5: above it sin_cos is libm's, whose bits are not ours to pin
            0 => rng.gen_range(-20.0..20.0),
            1 => rng.gen_range(-1e5..1e5),
            _ => rng.gen_range(0.0..std::f64::consts::TAU),
        }
    }

    /// The exact bits of every function, pinned: hashes of their outputs on fixed sweeps (inputs
    /// drawn without libm): the bits the estimator and the waypoint optimizer compute with (taken
    /// from their own implementations of these functions and matched on 3 million further random
    /// inputs each). The filter's and the planner's results depend on these bits:
    /// a change to any function must be deliberate (and re-pin these values).
    #[test]
    fn results_are_the_bits_of_the_original_copies() {
        assert_eq!(sweep_hash(1, draw_exp, |x| vec![exp(x)]), 0xd8a6_e846_1b83_90b7);
        assert_eq!(sweep_hash(2, draw_ln, |x| vec![ln(x)]), 0x247a_16b5_0984_16dc);
        assert_eq!(
            sweep_hash(3, draw_angle, |x| {
                let (s, c) = sin_cos(x);
                vec![s, c]
            }),
            0xd52a_6034_0275_fcf2
        );
        assert_eq!(sweep_hash(1, draw_exp, |x| vec![exp_unfused(x)]), 0x32c8_cc47_1c66_ece9);
        assert_eq!(sweep_hash(2, draw_ln, |x| vec![ln_unfused(x)]), 0x8970_8082_4f7b_4138);
    }
}
