//! The Hungarian (Kuhn–Munkres) assignment in O(n²m): rows (robots) to distinct columns
//! (clusters), minimising the summed cost. Shortest augmenting paths with row/column
//! potentials (Jonker–Volgenant style); exact for finite costs, deterministic (ties go to the
//! lowest column index met first).

/// Why an assignment could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AssignmentError {
    /// The rows are not all of the same length.
    #[error("row {row} has {len} columns, row 0 has {expected}")]
    Ragged {
        /// The offending row.
        row: usize,
        /// Its length.
        len: usize,
        /// The first row's length.
        expected: usize,
    },
    /// More rows than columns: not every row can get its own column.
    #[error("{rows} rows cannot be assigned to {columns} distinct columns")]
    TooFewColumns {
        /// Rows.
        rows: usize,
        /// Columns.
        columns: usize,
    },
    /// A cost is NaN or infinite.
    #[error("cost[{row}][{column}] = {value} is not finite")]
    NotFinite {
        /// Row.
        row: usize,
        /// Column.
        column: usize,
        /// The value.
        value: f64,
    },
}

/// The column of every row minimising Σ cost[row][column] over injective assignments
/// (`rows ≤ columns`). An empty matrix gives an empty assignment.
pub fn assign(cost: &[Vec<f64>]) -> Result<Vec<usize>, AssignmentError> {
    let n = cost.len();
    let m = cost.first().map_or(0, Vec::len);
    for (row, r) in cost.iter().enumerate() {
        if r.len() != m {
            return Err(AssignmentError::Ragged { row, len: r.len(), expected: m });
        }
        if let Some((column, &value)) = r.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(AssignmentError::NotFinite { row, column, value });
        }
    }
    if n > m {
        return Err(AssignmentError::TooFewColumns { rows: n, columns: m });
    }
    if n == 0 {
        return Ok(Vec::new());
    }
    // 1-based arrays; column 0 is the virtual start of every augmenting path
    let mut u = vec![0.0f64; n + 1];
    let mut v = vec![0.0f64; m + 1];
    let mut row_of = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        row_of[0] = i;
        let mut j0 = 0;
        let mut min_to = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = row_of[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0;
            for j in 1..=m {
                if used[j] {
                    continue;
                }
                let reduced = cost[i0 - 1][j - 1] - u[i0] - v[j];
                if reduced < min_to[j] {
                    min_to[j] = reduced;
                    way[j] = j0;
                }
                if min_to[j] < delta {
                    delta = min_to[j];
                    j1 = j;
                }
            }
            if j1 == 0 {
                // cannot happen with finite costs and n ≤ m; guard against an endless loop
                break;
            }
            for j in 0..=m {
                if used[j] {
                    u[row_of[j]] += delta;
                    v[j] -= delta;
                } else {
                    min_to[j] -= delta;
                }
            }
            j0 = j1;
            if row_of[j0] == 0 {
                break;
            }
        }
        // flip the augmenting path
        loop {
            let j1 = way[j0];
            row_of[j0] = row_of[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut column_of = vec![0usize; n];
    for (j, &row) in row_of.iter().enumerate().skip(1) {
        if let Some(slot) = row.checked_sub(1).and_then(|r| column_of.get_mut(r)) {
            *slot = j - 1;
        }
    }
    Ok(column_of)
}

/// Σ cost[row][assignment[row]].
pub fn total_cost(cost: &[Vec<f64>], assignment: &[usize]) -> f64 {
    cost.iter().zip(assignment).map(|(row, &c)| row.get(c).copied().unwrap_or(f64::INFINITY)).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The cheapest injective assignment by trying every one (rows ≤ columns).
    fn brute_force(cost: &[Vec<f64>]) -> f64 {
        fn go(cost: &[Vec<f64>], row: usize, used: &mut Vec<bool>, acc: f64, best: &mut f64) {
            if row == cost.len() {
                *best = best.min(acc);
                return;
            }
            for c in 0..used.len() {
                if !used[c] {
                    used[c] = true;
                    go(cost, row + 1, used, acc + cost[row][c], best);
                    used[c] = false;
                }
            }
        }
        let mut best = f64::INFINITY;
        let columns = cost.first().map_or(0, Vec::len);
        go(cost, 0, &mut vec![false; columns], 0.0, &mut best);
        best
    }

    fn matrix(rows: usize, columns: usize) -> impl Strategy<Value = Vec<Vec<f64>>> {
        proptest::collection::vec(proptest::collection::vec(0.0f64..100.0, columns), rows)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]
        #[test]
        fn square_matches_brute_force((n, cost) in (1usize..=7).prop_flat_map(|n| (Just(n), matrix(n, n)))) {
            let a = assign(&cost).unwrap();
            prop_assert_eq!(a.len(), n);
            let mut seen = a.clone();
            seen.sort_unstable();
            seen.dedup();
            prop_assert_eq!(seen.len(), n, "columns distinct");
            let best = brute_force(&cost);
            prop_assert!((total_cost(&cost, &a) - best).abs() <= 1e-9 * best.max(1.0));
        }

        #[test]
        fn rectangular_matches_brute_force(cost in (1usize..=5).prop_flat_map(|n| (Just(n), n..=7)).prop_flat_map(|(n, m)| matrix(n, m))) {
            let a = assign(&cost).unwrap();
            let best = brute_force(&cost);
            prop_assert!((total_cost(&cost, &a) - best).abs() <= 1e-9 * best.max(1.0));
        }

        /// Integer costs with many ties (robots on a grid): still optimal.
        #[test]
        fn ties_are_optimal(cost in (1usize..=6).prop_flat_map(|n| proptest::collection::vec(proptest::collection::vec((0u8..4).prop_map(f64::from), n), n))) {
            let a = assign(&cost).unwrap();
            prop_assert_eq!(total_cost(&cost, &a), brute_force(&cost));
        }
    }

    #[test]
    fn ten_by_ten_matches_brute_force() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(10);
        let cost: Vec<Vec<f64>> = (0..10).map(|_| (0..10).map(|_| rng.gen_range(0.0..50.0)).collect()).collect();
        let a = assign(&cost).unwrap();
        assert!((total_cost(&cost, &a) - brute_force(&cost)).abs() < 1e-9);
    }

    #[test]
    fn known_case_and_errors() {
        // the classic 3×3 example: optimum 1 + 2 + 2 = 5 (rows → columns 1, 0, 2)
        let cost = vec![vec![4.0, 1.0, 3.0], vec![2.0, 0.0, 5.0], vec![3.0, 2.0, 2.0]];
        assert_eq!(assign(&cost).unwrap(), vec![1, 0, 2]);
        assert_eq!(assign(&[]).unwrap(), Vec::<usize>::new());
        assert!(matches!(assign(&[vec![1.0], vec![2.0]]), Err(AssignmentError::TooFewColumns { .. })));
        assert!(matches!(assign(&[vec![1.0, 2.0], vec![2.0]]), Err(AssignmentError::Ragged { .. })));
        assert!(matches!(assign(&[vec![f64::NAN]]), Err(AssignmentError::NotFinite { .. })));
    }
}
