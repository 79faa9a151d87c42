//! The minimum-snap quadratic program (eq 24 snap term, eq 27–28 constraints) solved with clarabel.
//!
//! # Scaling
//! Everything is solved in dimensionless units so that the KKT system is well conditioned for a
//! 1 mm hop as for a 100 km one: positions are shifted to the start position and divided by a
//! length scale `L`, time is divided by a time scale `T_s`, and each segment uses its own
//! normalised time τ = t / T_i ∈ [0, 1]. With s_i = T_i / T_s the variables of segment i are the
//! coefficients a_{i,k} of p_i(τ) = Σ_k a_{i,k} τ^k (in units of L), so the r-th physical
//! derivative is L / (T_s s_i)^r · p_i⁽ʳ⁾(τ) and the snap cost is
//! J = L² / T_s⁷ · Σ_i s_i⁻⁷ a_iᵀ H a_i with H the unit-interval snap Hessian.
//!
//! The three axes share P and A (only the right-hand sides differ), so they form one
//! block-diagonal QP of 3·M·(degree+1) variables with only a zero cone.

use crate::poly;
use crate::EndCondition;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use nalgebra::{DMatrix, DVector};

/// Highest derivative order that is constrained at the start and kept continuous (snap).
pub(crate) const CONTINUITY_ORDER: usize = 4;

/// Errors of one QP solve.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum QpError {
    /// clarabel rejected the problem data (should not happen: dimensions are built here).
    #[error("clarabel setup failed: {0}")]
    Setup(String),
    /// clarabel did not reach a solution.
    #[error("clarabel stopped with status {0}")]
    NotSolved(String),
    /// The constraint matrix is rank deficient (degree too low for the boundary conditions).
    #[error("equality constraints are rank deficient")]
    RankDeficient,
    /// A non-finite number appeared in the solution.
    #[error("QP solution is not finite")]
    NonFinite,
}

/// A dimensionless minimum-snap problem (see the module docs for the scaling).
#[derive(Debug, Clone)]
pub(crate) struct ScaledProblem {
    /// Polynomial degree of every segment.
    pub degree: usize,
    /// What is imposed at the last waypoint.
    pub end_condition: EndCondition,
    /// Start derivatives 0..=4 per axis in units L / T_s^r (position is 0 by construction).
    pub start: [[f64; 3]; 5],
    /// Waypoints in units of L relative to the start position; one per segment end.
    pub waypoints: Vec<[f64; 3]>,
    /// A leading transition segment ends at a free knot (position and derivatives 1–4 free,
    /// continuous) before the first waypoint segment; see `TrajectoryPlanner::plan`.
    pub transition: bool,
}

impl ScaledProblem {
    /// Number of polynomial segments: one per waypoint plus the transition segment.
    pub fn segment_count(&self) -> usize {
        self.waypoints.len() + usize::from(self.transition)
    }
}

/// One linear equality row shared by the three axes.
struct Row {
    /// (segment, power k, coefficient) entries; the coefficient already contains s^(−r).
    entries: Vec<(usize, usize, f64)>,
    /// Derivative order r of the row (how the entries depend on s).
    order: usize,
    /// Right-hand side per axis.
    rhs: [f64; 3],
}

/// Solution of a scaled QP.
#[derive(Debug, Clone)]
pub(crate) struct ScaledSolution {
    /// Unit-interval coefficients [segment][axis][power] in units of L.
    pub coefficients: Vec<[Vec<f64>; 3]>,
    /// Ĵ = Σ_i s_i⁻⁷ Σ_axes a_iᵀ H a_i (physical J = L²/T_s⁷ · Ĵ).
    pub cost: f64,
    /// ∂Ĵ/∂s_i from the envelope theorem with clarabel's multipliers.
    pub gradient: Vec<f64>,
    /// Largest equality residual after the final projection (dimensionless).
    #[cfg_attr(not(test), allow(dead_code))]
    pub residual: f64,
}

fn build_rows(problem: &ScaledProblem, s: &[f64]) -> Vec<Row> {
    let n = problem.degree;
    let m = problem.segment_count();
    let offset = usize::from(problem.transition);
    let mut rows = Vec::with_capacity(6 * m + 4);
    let scaled = |row: Vec<f64>, seg: usize, r: usize, sign: f64| -> Vec<(usize, usize, f64)> {
        let factor = sign * s[seg].powi(-(r as i32));
        row.into_iter().enumerate().filter(|(_, v)| *v != 0.0).map(|(k, v)| (seg, k, v * factor)).collect()
    };
    // start state: derivatives 0..=4 of segment 0 at τ = 0 (the take-over state)
    for r in 0..=CONTINUITY_ORDER {
        rows.push(Row { entries: scaled(poly::derivative_row(n, r, 0.0), 0, r, 1.0), order: r, rhs: problem.start[r] });
    }
    if problem.transition {
        // the transition segment ends on a free knot: position and velocity free and
        // continuous, acceleration, jerk and snap 0 on both sides
        for r in 0..=1 {
            let mut entries = scaled(poly::derivative_row(n, r, 1.0), 0, r, 1.0);
            entries.extend(scaled(poly::derivative_row(n, r, 0.0), 1, r, -1.0));
            rows.push(Row { entries, order: r, rhs: [0.0; 3] });
        }
        for r in 2..=CONTINUITY_ORDER {
            for (seg, tau) in [(0, 1.0), (1, 0.0)] {
                rows.push(Row { entries: scaled(poly::derivative_row(n, r, tau), seg, r, 1.0), order: r, rhs: [0.0; 3] });
            }
        }
    }
    for (w, waypoint) in problem.waypoints.iter().enumerate() {
        // segment i ends on waypoint w
        let i = w + offset;
        rows.push(Row { entries: scaled(poly::derivative_row(n, 0, 1.0), i, 0, 1.0), order: 0, rhs: *waypoint });
        if i + 1 < m {
            // eq 28: the next segment starts on the same waypoint with equal derivatives 1..=4
            rows.push(Row { entries: scaled(poly::derivative_row(n, 0, 0.0), i + 1, 0, 1.0), order: 0, rhs: *waypoint });
            for r in 1..=CONTINUITY_ORDER {
                let mut entries = scaled(poly::derivative_row(n, r, 1.0), i, r, 1.0);
                entries.extend(scaled(poly::derivative_row(n, r, 0.0), i + 1, r, -1.0));
                rows.push(Row { entries, order: r, rhs: [0.0; 3] });
            }
        }
    }
    if problem.end_condition == EndCondition::Rest {
        for r in 1..=CONTINUITY_ORDER {
            rows.push(Row { entries: scaled(poly::derivative_row(n, r, 1.0), m - 1, r, 1.0), order: r, rhs: [0.0; 3] });
        }
    }
    rows
}

/// Solves the scaled QP for dimensionless segment durations `s` (all > 0).
pub(crate) fn solve(problem: &ScaledProblem, s: &[f64]) -> Result<ScaledSolution, QpError> {
    let n = problem.degree;
    let per_segment = n + 1;
    let m = problem.segment_count();
    if s.len() != m {
        return Err(QpError::Setup(format!("{} segment times for {m} segments", s.len())));
    }
    let vars_per_axis = m * per_segment;
    let rows = build_rows(problem, s);
    let rows_per_axis = rows.len();
    let hessian = poly::snap_hessian_unit(n);

    // Variables y = x / s_i^3.5 per segment: then P = blockdiag(2·H) whatever the times (the
    // s_i⁻⁷ weights span 1e11 when a 0.2 s transition segment meets 20 s hops, which stalls
    // the interior point method), and A's columns carry s_i^3.5.
    let variable_scale: Vec<f64> = s.iter().map(|d| d.powf(3.5)).collect();
    // P: upper triangle of blockdiag over axes and segments of 2·H (clarabel minimises ½yᵀPy)
    let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
    for axis in 0..3 {
        for seg in 0..m {
            let weight = 2.0;
            let base = axis * vars_per_axis + seg * per_segment;
            for j in 4..=n {
                for k in j..=n {
                    pi.push(base + j);
                    pj.push(base + k);
                    pv.push(weight * hessian[j][k]);
                }
            }
        }
    }
    let (mut ai, mut aj, mut av, mut b) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for axis in 0..3 {
        for (r, row) in rows.iter().enumerate() {
            for &(seg, k, value) in &row.entries {
                ai.push(axis * rows_per_axis + r);
                aj.push(axis * vars_per_axis + seg * per_segment + k);
                av.push(value * variable_scale[seg]);
            }
            b.push(row.rhs[axis]);
        }
    }
    let total_vars = 3 * vars_per_axis;
    let total_rows = 3 * rows_per_axis;
    let p_matrix = CscMatrix::new_from_triplets(total_vars, total_vars, pi, pj, pv);
    let a_matrix = CscMatrix::new_from_triplets(total_rows, total_vars, ai, aj, av);
    let q = vec![0.0; total_vars];
    let cones = [SupportedConeT::ZeroConeT(total_rows)];
    let settings = DefaultSettings {
        verbose: false,
        // equality-only QP: the interior point method converges in a couple of iterations, so
        // tight tolerances cost little and keep the time-allocation gradient accurate.
        tol_gap_abs: 1e-11,
        tol_gap_rel: 1e-11,
        tol_feas: 1e-11,
        max_iter: 50,
        ..DefaultSettings::default()
    };
    let mut solver = DefaultSolver::new(&p_matrix, &q, &a_matrix, &b, &cones, settings).map_err(|e| QpError::Setup(e.to_string()))?;
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => {}
        other => return Err(QpError::NotSolved(format!("{other:?}"))),
    }
    let mut x = solver.solution.x.clone();
    for (index, value) in x.iter_mut().enumerate() {
        *value *= variable_scale[(index % vars_per_axis) / per_segment];
    }
    let z = solver.solution.z.clone();
    if x.iter().chain(z.iter()).any(|v| !v.is_finite()) {
        return Err(QpError::NonFinite);
    }

    // Project each axis exactly onto {A x = b}: the interior point method meets the equalities
    // only to its tolerance, the continuity test asks for 1e-9 m.
    let mut dense = DMatrix::<f64>::zeros(rows_per_axis, vars_per_axis);
    for (r, row) in rows.iter().enumerate() {
        for &(seg, k, value) in &row.entries {
            dense[(r, seg * per_segment + k)] += value;
        }
    }
    let gram = &dense * dense.transpose();
    let cholesky = gram.cholesky().ok_or(QpError::RankDeficient)?;
    let mut residual = 0.0_f64;
    for axis in 0..3 {
        let range = axis * vars_per_axis..(axis + 1) * vars_per_axis;
        for _ in 0..2 {
            let xa = DVector::from_column_slice(&x[range.clone()]);
            let rhs = DVector::from_iterator(rows_per_axis, rows.iter().map(|row| row.rhs[axis]));
            let violation = &dense * &xa - &rhs;
            let correction = dense.transpose() * cholesky.solve(&violation);
            for (value, delta) in x[range.clone()].iter_mut().zip(correction.iter()) {
                *value -= delta;
            }
        }
        let xa = DVector::from_column_slice(&x[range.clone()]);
        let rhs = DVector::from_iterator(rows_per_axis, rows.iter().map(|row| row.rhs[axis]));
        residual = residual.max((&dense * &xa - &rhs).amax());
    }

    // cost and envelope-theorem gradient ∂Ĵ/∂s_i = ½xᵀ∂P x + zᵀ ∂A x (b does not depend on s)
    let mut coefficients = Vec::with_capacity(m);
    let mut cost = 0.0;
    let mut gradient = vec![0.0; m];
    for (seg, &duration) in s.iter().enumerate() {
        let mut axes: [Vec<f64>; 3] = Default::default();
        let mut quadratic = 0.0;
        for (axis, out) in axes.iter_mut().enumerate() {
            let base = axis * vars_per_axis + seg * per_segment;
            let a = &x[base..base + per_segment];
            for j in 4..=n {
                for k in 4..=n {
                    quadratic += a[j] * hessian[j][k] * a[k];
                }
            }
            *out = a.to_vec();
        }
        cost += duration.powi(-7) * quadratic;
        gradient[seg] += -7.0 * duration.powi(-8) * quadratic;
        coefficients.push(axes);
    }
    for axis in 0..3 {
        for (r, row) in rows.iter().enumerate() {
            let multiplier = z[axis * rows_per_axis + r];
            if row.order == 0 {
                continue;
            }
            for &(seg, k, value) in &row.entries {
                let xv = x[axis * vars_per_axis + seg * per_segment + k];
                gradient[seg] += multiplier * (-(row.order as f64) / s[seg]) * value * xv;
            }
        }
    }
    if !cost.is_finite() || gradient.iter().any(|g| !g.is_finite()) {
        return Err(QpError::NonFinite);
    }
    Ok(ScaledSolution { coefficients, cost, gradient, residual })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn problem(end: EndCondition) -> ScaledProblem {
        ScaledProblem {
            degree: 9,
            end_condition: end,
            start: [[0.0; 3], [0.3, -0.2, 0.1], [0.05, 0.0, -0.1], [0.0; 3], [0.0; 3]],
            waypoints: vec![[1.0, 0.2, 0.0], [1.5, 1.0, 0.3], [0.7, 1.4, 0.2], [0.0, 1.0, -0.3]],
            transition: false,
        }
    }

    /// The analytic gradient (envelope theorem with clarabel's duals) against central
    /// finite differences of the cost.
    #[test]
    fn gradient_matches_finite_differences() {
        for end in [EndCondition::Rest, EndCondition::Free] {
            let p = problem(end);
            let s = [0.8, 1.1, 0.9, 1.3];
            let sol = solve(&p, &s).unwrap();
            for i in 0..s.len() {
                let h = 1e-5;
                let mut plus = s;
                plus[i] += h;
                let mut minus = s;
                minus[i] -= h;
                let fd = (solve(&p, &plus).unwrap().cost - solve(&p, &minus).unwrap().cost) / (2.0 * h);
                let g = sol.gradient[i];
                assert!((g - fd).abs() <= 1e-5 * fd.abs().max(sol.cost), "{end:?} segment {i}: analytic {g} vs finite difference {fd}");
            }
            assert!(sol.residual < 1e-10, "residual {}", sol.residual);
        }
    }
}
