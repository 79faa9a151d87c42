//! Closed-form minimum-snap solve for degree 9 in the endpoint-derivative parameterisation
//! (Richter, Bry & Roy 2016, "unconstrained" form), used inside the time allocation.
//!
//! A degree-9 segment has 10 coefficients and is fixed exactly by its derivatives 0–4 at both
//! ends. With e_i the physical (scaled) end derivatives of segment i, its coefficients in
//! normalised time are a_i = M⁻¹ diag(s_i^r) e_i, so its snap cost is
//! e_iᵀ Q_i(s_i) e_i with Q_i[u][v] = s_i^(r_u + r_v − 7) · C[u][v], C = M⁻ᵀ H M⁻¹ (H the
//! unit-interval snap Hessian, r_u the derivative order of entry u). The knots share their
//! derivatives between neighbouring segments, so eq 28 holds by construction; what is fixed
//! (start state, waypoint positions, the rest end) is moved to the right-hand side, and the
//! free derivatives U solve the small SPD system Q_UU U = −Q_UF F (Cholesky, one per axis
//! sharing the factor). It is the same QP as [`crate::qp`] (same minimiser, same Ĵ), in
//! 4·(segments − 1) unknowns per axis instead of a 3·10·segments-variable interior point solve:
//! about 100× cheaper, which is what the ~20–40 evaluations of SLSQP need.
//!
//! ∂Ĵ/∂s_i follows from the envelope theorem: F does not depend on s, so
//! ∂Ĵ/∂s_i = Σ_axes e_iᵀ (∂Q_i/∂s_i) e_i at the optimum, with
//! ∂Q_i/∂s_i [u][v] = (r_u + r_v − 7) s_i^(r_u + r_v − 8) C[u][v] (analytic, no multipliers).
//!
//! The published trajectory is still solved by clarabel ([`crate::qp::solve`]) at the times
//! chosen here; this module only steers the time allocation and the stretch search.

use crate::poly;
use crate::qp::{QpError, ScaledProblem, ScaledSolution, CONTINUITY_ORDER};
use crate::EndCondition;
use nalgebra::{DMatrix, SMatrix};

/// The only degree this parameterisation covers: 10 coefficients = 10 end conditions.
pub(crate) const DEGREE: usize = 9;
const COEFFICIENTS: usize = DEGREE + 1;
/// Derivatives 0..=4 at a knot.
const PER_KNOT: usize = CONTINUITY_ORDER + 1;

type Square = SMatrix<f64, COEFFICIENTS, COEFFICIENTS>;

/// Constant matrices of the parameterisation (computed once per planner).
#[derive(Debug, Clone)]
pub(crate) struct EndpointForm {
    /// C = M⁻ᵀ H M⁻¹.
    cost: Square,
    /// M⁻¹: end derivatives in normalised time → coefficients.
    inverse_map: Square,
}

/// Where a knot derivative comes from.
#[derive(Clone, Copy)]
enum Slot {
    /// Known value per axis.
    Fixed([f64; 3]),
    /// Index into the unknowns.
    Free(usize),
}

impl EndpointForm {
    /// Builds M (rows: derivatives 0..=4 at τ = 0, then at τ = 1) and C.
    pub(crate) fn new() -> Result<Self, QpError> {
        let mut map = Square::zeros();
        for r in 0..PER_KNOT {
            for (k, (at0, at1)) in poly::derivative_row(DEGREE, r, 0.0).into_iter().zip(poly::derivative_row(DEGREE, r, 1.0)).enumerate() {
                map[(r, k)] = at0;
                map[(PER_KNOT + r, k)] = at1;
            }
        }
        let inverse_map = map.try_inverse().ok_or(QpError::RankDeficient)?;
        let h = poly::snap_hessian_unit(DEGREE);
        let hessian = Square::from_fn(|j, k| h[j][k]);
        let mut cost = inverse_map.transpose() * hessian * inverse_map;
        // exact symmetry (rounding of the products)
        cost = (cost + cost.transpose()) * 0.5;
        Ok(Self { cost, inverse_map })
    }

    /// Solves the QP of `problem` (degree 9) at dimensionless times `s`: coefficients, Ĵ and
    /// ∂Ĵ/∂s. The residual is 0 by construction (constraints are eliminated, not imposed).
    pub(crate) fn solve(&self, problem: &ScaledProblem, s: &[f64]) -> Result<ScaledSolution, QpError> {
        let m = problem.segment_count();
        if problem.degree != DEGREE || s.len() != m || m == 0 {
            return Err(QpError::Setup(format!("endpoint form needs degree {DEGREE} and {m} times")));
        }
        if s.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(QpError::NonFinite);
        }
        // knot slots: knot 0 = start, knot k ends segment k − 1
        let mut slots = vec![[Slot::Fixed([0.0; 3]); PER_KNOT]; m + 1];
        let mut free = 0;
        let mut next_free = || {
            free += 1;
            Slot::Free(free - 1)
        };
        for (r, slot) in slots[0].iter_mut().enumerate() {
            *slot = Slot::Fixed(problem.start[r]);
        }
        let offset = usize::from(problem.transition);
        for (k, knot) in slots.iter_mut().enumerate().skip(1) {
            if problem.transition && k == 1 {
                // free position and velocity; acceleration, jerk and snap 0
                knot[0] = next_free();
                knot[1] = next_free();
                continue;
            }
            let waypoint = problem.waypoints.get(k - 1 - offset).copied().ok_or(QpError::NonFinite)?;
            knot[0] = Slot::Fixed(waypoint);
            let last = k == m;
            for slot in knot.iter_mut().skip(1) {
                *slot = if last && problem.end_condition == EndCondition::Rest { Slot::Fixed([0.0; 3]) } else { next_free() };
            }
        }
        let unknowns = free;

        // per-segment Q_i and the assembly of Q_UU and −Q_UF F
        let segment_q = |duration: f64, derivative_power: i32| -> Square {
            Square::from_fn(|u, v| {
                let power = (u % PER_KNOT + v % PER_KNOT) as i32 - 7;
                let factor = if derivative_power == 0 { duration.powi(power) } else { power as f64 * duration.powi(power - 1) };
                factor * self.cost[(u, v)]
            })
        };
        let mut quu = DMatrix::<f64>::zeros(unknowns, unknowns);
        let mut rhs = DMatrix::<f64>::zeros(unknowns, 3);
        for (i, &duration) in s.iter().enumerate() {
            let q = segment_q(duration, 0);
            let slot = |u: usize| slots[i + u / PER_KNOT][u % PER_KNOT];
            for u in 0..COEFFICIENTS {
                let Slot::Free(row) = slot(u) else { continue };
                for v in 0..COEFFICIENTS {
                    match slot(v) {
                        Slot::Free(col) => quu[(row, col)] += q[(u, v)],
                        Slot::Fixed(value) => {
                            for axis in 0..3 {
                                rhs[(row, axis)] -= q[(u, v)] * value[axis];
                            }
                        }
                    }
                }
            }
        }
        let solution = if unknowns > 0 {
            let cholesky = quu.cholesky().ok_or(QpError::RankDeficient)?;
            cholesky.solve(&rhs)
        } else {
            rhs
        };
        if solution.iter().any(|v| !v.is_finite()) {
            return Err(QpError::NonFinite);
        }

        let mut coefficients = Vec::with_capacity(m);
        let mut cost = 0.0;
        let mut gradient = vec![0.0; m];
        for (i, &duration) in s.iter().enumerate() {
            let q = segment_q(duration, 0);
            let dq = segment_q(duration, 1);
            let mut axes: [Vec<f64>; 3] = Default::default();
            for (axis, out) in axes.iter_mut().enumerate() {
                let e = nalgebra::SVector::<f64, COEFFICIENTS>::from_fn(|u, _| match slots[i + u / PER_KNOT][u % PER_KNOT] {
                    Slot::Fixed(value) => value[axis],
                    Slot::Free(index) => solution[(index, axis)],
                });
                cost += (q * e).dot(&e);
                gradient[i] += (dq * e).dot(&e);
                // normalised-time derivatives s^r e_r, then the coefficients
                let scaled = nalgebra::SVector::<f64, COEFFICIENTS>::from_fn(|u, _| e[u] * duration.powi((u % PER_KNOT) as i32));
                *out = (self.inverse_map * scaled).iter().copied().collect();
            }
            coefficients.push(axes);
        }
        if !cost.is_finite() || gradient.iter().any(|g| !g.is_finite()) {
            return Err(QpError::NonFinite);
        }
        Ok(ScaledSolution { coefficients, cost, gradient, residual: 0.0 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qp;

    fn problem(end: EndCondition, transition: bool) -> ScaledProblem {
        ScaledProblem {
            degree: 9,
            end_condition: end,
            start: [[0.0; 3], [0.3, -0.2, 0.1], [0.05, 0.0, -0.1], [0.2, -0.1, 0.0], [-0.3, 0.1, 0.2]],
            waypoints: vec![[1.0, 0.2, 0.0], [1.5, 1.0, 0.3], [0.7, 1.4, 0.2], [0.0, 1.0, -0.3]],
            transition,
        }
    }

    /// Same minimiser, cost and gradient as the clarabel QP (an independent solve of the same
    /// problem: interior point on the coefficient form with multipliers for the gradient).
    #[test]
    fn matches_clarabel_qp() {
        let form = EndpointForm::new().unwrap();
        for end in [EndCondition::Rest, EndCondition::Free] {
            for transition in [false, true] {
                let p = problem(end, transition);
                let s: Vec<f64> = [0.3, 0.8, 1.1, 0.9, 1.3][usize::from(!transition)..].to_vec();
                let fast = form.solve(&p, &s).unwrap();
                let reference = qp::solve(&p, &s).unwrap();
                assert!(
                    (fast.cost - reference.cost).abs() <= 1e-8 * reference.cost,
                    "{end:?} {transition}: {} vs {}",
                    fast.cost,
                    reference.cost
                );
                let scale = reference.gradient.iter().fold(0.0_f64, |m, g| m.max(g.abs()));
                for (a, b) in fast.gradient.iter().zip(&reference.gradient) {
                    assert!((a - b).abs() <= 1e-6 * scale, "{end:?} {transition}: gradient {a} vs {b}");
                }
                for (fa, ra) in fast.coefficients.iter().zip(&reference.coefficients) {
                    for axis in 0..3 {
                        for (x, y) in fa[axis].iter().zip(&ra[axis]) {
                            assert!((x - y).abs() <= 1e-6 * (1.0 + y.abs()), "{end:?} {transition}: coefficient {x} vs {y}");
                        }
                    }
                }
            }
        }
    }

    /// ∂Ĵ/∂s against central finite differences of the closed form itself.
    #[test]
    fn gradient_matches_finite_differences() {
        let form = EndpointForm::new().unwrap();
        for end in [EndCondition::Rest, EndCondition::Free] {
            let p = problem(end, true);
            let s = [0.4, 0.8, 1.1, 0.9, 1.3];
            let sol = form.solve(&p, &s).unwrap();
            for i in 0..s.len() {
                let h = 1e-6;
                let (mut plus, mut minus) = (s, s);
                plus[i] += h;
                minus[i] -= h;
                let fd = (form.solve(&p, &plus).unwrap().cost - form.solve(&p, &minus).unwrap().cost) / (2.0 * h);
                assert!((sol.gradient[i] - fd).abs() <= 1e-6 * fd.abs().max(sol.cost), "{end:?} {i}: {} vs {fd}", sol.gradient[i]);
            }
        }
    }

    /// The coefficients honour every constraint of the coefficient-form QP.
    #[test]
    fn coefficients_meet_boundary_and_continuity_conditions() {
        let form = EndpointForm::new().unwrap();
        let p = problem(EndCondition::Rest, true);
        let s = [0.4, 0.8, 1.1, 0.9, 1.3];
        let sol = form.solve(&p, &s).unwrap();
        let derivative = |seg: usize, axis: usize, r: usize, tau: f64| -> f64 {
            poly::derivative_row(DEGREE, r, tau).iter().zip(&sol.coefficients[seg][axis]).map(|(a, b)| a * b).sum::<f64>()
                / s[seg].powi(r as i32)
        };
        for axis in 0..3 {
            for r in 0..PER_KNOT {
                assert!((derivative(0, axis, r, 0.0) - p.start[r][axis]).abs() < 1e-9);
                for seg in 0..s.len() - 1 {
                    assert!((derivative(seg, axis, r, 1.0) - derivative(seg + 1, axis, r, 0.0)).abs() < 1e-9, "seg {seg} r {r}");
                }
            }
            for (w, waypoint) in p.waypoints.iter().enumerate() {
                assert!((derivative(w + 1, axis, 0, 1.0) - waypoint[axis]).abs() < 1e-9);
            }
        }
    }
}
