//! Dense univariate polynomial helpers in ascending-power form (`c[k]` multiplies `x^k`).
//!
//! Everything here works on normalised time τ ∈ [0, 1] so that the numbers stay O(1).

/// Falling factorial k·(k−1)···(k−r+1): the factor that the r-th derivative puts on τ^k.
pub(crate) fn falling_factorial(k: usize, r: usize) -> f64 {
    if r > k {
        return 0.0;
    }
    ((k - r + 1)..=k).fold(1.0, |acc, v| acc * v as f64)
}

/// Row of the r-th derivative of the monomial basis 1, τ, …, τ^degree evaluated at τ.
/// The "mapping matrix" rows of eq 27 in normalised time.
pub(crate) fn derivative_row(degree: usize, r: usize, tau: f64) -> Vec<f64> {
    (0..=degree).map(|k| if k < r { 0.0 } else { falling_factorial(k, r) * tau.powi((k - r) as i32) }).collect()
}

/// Hessian H of the snap cost on the unit interval: ∫₀¹ p⁽⁴⁾(τ)² dτ = aᵀ H a.
/// H_jk = j!/(j−4)! · k!/(k−4)! / (j+k−7) for j, k ≥ 4, else 0 (exact integral of monomials).
pub(crate) fn snap_hessian_unit(degree: usize) -> Vec<Vec<f64>> {
    let n = degree + 1;
    let mut h = vec![vec![0.0; n]; n];
    for (j, row) in h.iter_mut().enumerate() {
        for (k, value) in row.iter_mut().enumerate() {
            if j >= 4 && k >= 4 {
                *value = falling_factorial(j, 4) * falling_factorial(k, 4) / (j + k - 7) as f64;
            }
        }
    }
    h
}

/// Horner evaluation.
pub(crate) fn evaluate(coefficients: &[f64], x: f64) -> f64 {
    coefficients.iter().rev().fold(0.0, |acc, c| acc * x + c)
}

/// Coefficients of the derivative.
pub(crate) fn derivative(coefficients: &[f64]) -> Vec<f64> {
    coefficients.iter().enumerate().skip(1).map(|(k, c)| k as f64 * c).collect()
}

/// Product of two polynomials.
pub(crate) fn multiply(a: &[f64], b: &[f64]) -> Vec<f64> {
    if a.is_empty() || b.is_empty() {
        return Vec::new();
    }
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
}

/// Adds `b` into `a` (growing `a` if needed).
pub(crate) fn add_assign(a: &mut Vec<f64>, b: &[f64]) {
    if a.len() < b.len() {
        a.resize(b.len(), 0.0);
    }
    for (x, y) in a.iter_mut().zip(b) {
        *x += y;
    }
}

/// Drops leading (highest-power) coefficients that are zero up to rounding relative to the
/// largest one, so that the degree reflects the polynomial actually present.
fn trimmed(coefficients: &[f64]) -> &[f64] {
    let scale = coefficients.iter().fold(0.0_f64, |m, c| m.max(c.abs()));
    if scale == 0.0 {
        return &coefficients[..0];
    }
    let mut end = coefficients.len();
    while end > 0 && coefficients[end - 1].abs() <= 1e-15 * scale {
        end -= 1;
    }
    &coefficients[..end]
}

/// All real roots of `coefficients` in the closed interval [lo, hi], in increasing order.
///
/// Exact root isolation without sampling: the roots of p are separated by the roots of p′
/// (Rolle), so we find the critical points recursively, then p is monotone on every
/// sub-interval between consecutive critical points and has at most one root there, which a
/// bisection-safeguarded Newton iteration finds to machine precision. A root of even
/// multiplicity (p touches zero at a critical point) is reported as that critical point.
pub(crate) fn real_roots_in(coefficients: &[f64], lo: f64, hi: f64) -> Vec<f64> {
    let p = trimmed(coefficients);
    if p.len() <= 1 {
        // constant: no isolated roots (identically zero is treated as "no critical points")
        return Vec::new();
    }
    if p.len() == 2 {
        let root = -p[0] / p[1];
        return if root >= lo && root <= hi { vec![root] } else { Vec::new() };
    }
    let dp = derivative(p);
    let mut knots = vec![lo];
    knots.extend(real_roots_in(&dp, lo, hi));
    knots.push(hi);
    let scale = p.iter().fold(0.0_f64, |m, c| m.max(c.abs()));
    let mut roots: Vec<f64> = Vec::new();
    for window in knots.windows(2) {
        let (a, b) = (window[0], window[1]);
        let (fa, fb) = (evaluate(p, a), evaluate(p, b));
        if fa == 0.0 {
            push_unique(&mut roots, a);
            continue;
        }
        if fa.signum() == fb.signum() {
            // a touching (double) root sits on a critical point: accept it if p is zero there
            // up to rounding.
            if fb.abs() <= 1e-13 * scale {
                push_unique(&mut roots, b);
            }
            continue;
        }
        push_unique(&mut roots, monotone_root(p, &dp, a, b, fa));
    }
    if let Some(&last) = knots.last() {
        if evaluate(p, last) == 0.0 {
            push_unique(&mut roots, last);
        }
    }
    roots
}

fn push_unique(roots: &mut Vec<f64>, value: f64) {
    if roots.last().is_none_or(|&last| value > last) {
        roots.push(value);
    }
}

/// Root of p on [a, b] where p(a) and p(b) have opposite signs and p is monotone.
fn monotone_root(p: &[f64], dp: &[f64], mut a: f64, mut b: f64, fa: f64) -> f64 {
    let mut x = 0.5 * (a + b);
    for _ in 0..200 {
        let fx = evaluate(p, x);
        if fx == 0.0 {
            return x;
        }
        if fx.signum() == fa.signum() {
            a = x;
        } else {
            b = x;
        }
        let slope = evaluate(dp, x);
        let newton = x - fx / slope;
        let next = if slope != 0.0 && newton > a && newton < b { newton } else { 0.5 * (a + b) };
        if (next - x).abs() <= 4.0 * f64::EPSILON * x.abs().max(1.0) || b - a <= f64::EPSILON {
            return next;
        }
        x = next;
    }
    x
}

/// Maximum of a polynomial on [0, 1], exactly (endpoints and every critical point).
pub(crate) fn max_on_unit_interval(coefficients: &[f64]) -> (f64, f64) {
    let mut best = (evaluate(coefficients, 0.0), 0.0);
    let end = evaluate(coefficients, 1.0);
    if end > best.0 {
        best = (end, 1.0);
    }
    for tau in real_roots_in(&derivative(coefficients), 0.0, 1.0) {
        let value = evaluate(coefficients, tau);
        if value > best.0 {
            best = (value, tau);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roots_of_product_of_known_factors() {
        // (x-0.1)(x-0.35)(x-0.9)(x+2)(x-3)
        let mut p = vec![1.0];
        for r in [0.1, 0.35, 0.9, -2.0, 3.0] {
            p = multiply(&p, &[-r, 1.0]);
        }
        let roots = real_roots_in(&p, 0.0, 1.0);
        assert_eq!(roots.len(), 3, "{roots:?}");
        for (got, want) in roots.iter().zip([0.1, 0.35, 0.9]) {
            assert!((got - want).abs() < 1e-13, "{got} vs {want}");
        }
    }

    #[test]
    fn double_root_and_clustered_roots() {
        // (x-0.5)^2 (x-0.5000001)
        let p = multiply(&multiply(&[-0.5, 1.0], &[-0.5, 1.0]), &[-0.5000001, 1.0]);
        let roots = real_roots_in(&p, 0.0, 1.0);
        assert!(!roots.is_empty());
        assert!(roots.iter().all(|r| (r - 0.5).abs() < 2e-5), "{roots:?}");
    }

    #[test]
    fn maximum_matches_dense_evaluation() {
        // Wilkinson-like wiggly polynomial on [0,1]: the exact maximum must be >= every sample.
        let mut p = vec![1.0];
        for k in 1..=9 {
            p = multiply(&p, &[-(k as f64) / 10.0, 1.0]);
        }
        let (max, _) = max_on_unit_interval(&p);
        let sampled = (0..=100_000).map(|i| evaluate(&p, i as f64 / 100_000.0)).fold(f64::NEG_INFINITY, f64::max);
        assert!(max >= sampled - 1e-18, "{max} < {sampled}");
        assert!(max - sampled < 1e-9 * sampled.abs().max(1e-12));
    }

    #[test]
    fn hessian_matches_quadrature_of_monomials() {
        // ∫ (τ^5)'''' (τ^6)'''' = 120τ · 360τ² → 120·360/4
        let h = snap_hessian_unit(9);
        assert!((h[5][6] - 120.0 * 360.0 / 4.0).abs() < 1e-9);
        assert_eq!(h[3][9], 0.0);
    }
}
