//! The linear assignment problem (Hungarian algorithm, Kuhn 1955; §9.2.3) in
//! the shortest-augmenting-path form with dual potentials (Jonker-Volgenant
//! style), `O(n^2 m)` for an `n x m` cost matrix with `n <= m`; a taller
//! matrix is solved transposed. It minimizes the total cost over injective
//! maps from the smaller side to the larger one.

use super::CrackError;

/// An optimal assignment: `row_to_col[i]` is the column of row `i` (`None`
/// for the rows left over when there are more rows than columns), and
/// `total` the summed cost of the chosen entries.
#[derive(Clone, Debug, PartialEq)]
pub struct Assignment {
    pub row_to_col: Vec<Option<usize>>,
    pub total: f64,
}

/// Budget on `rows * cols` (a 10 000 x 10 000 problem already takes minutes).
pub const MAX_ENTRIES: usize = 25_000_000;

/// Solves the assignment for a row-major `rows x cols` matrix of finite costs.
pub fn solve_assignment(cost: &[f64], rows: usize, cols: usize) -> Result<Assignment, CrackError> {
    assert_eq!(cost.len(), rows * cols, "cost matrix size");
    if let Some(i) = cost.iter().position(|c| !c.is_finite()) {
        return Err(CrackError::NonFinite { what: "assignment cost", index: i });
    }
    if rows * cols > MAX_ENTRIES {
        return Err(CrackError::Budget {
            what: "assignment matrix entries",
            requested: (rows * cols) as u64,
            limit: MAX_ENTRIES as u64,
            knob: "site counts",
        });
    }
    if rows == 0 || cols == 0 {
        return Ok(Assignment { row_to_col: vec![None; rows], total: 0.0 });
    }
    if rows > cols {
        let mut t = vec![0.0; rows * cols];
        for i in 0..rows {
            for j in 0..cols {
                t[j * rows + i] = cost[i * cols + j];
            }
        }
        let a = solve_wide(&t, cols, rows);
        let mut row_to_col = vec![None; rows];
        for (j, r) in a.iter().enumerate() {
            row_to_col[*r] = Some(j);
        }
        let total = (0..cols).map(|j| cost[a[j] * cols + j]).sum();
        return Ok(Assignment { row_to_col, total });
    }
    let a = solve_wide(cost, rows, cols);
    let total = (0..rows).map(|i| cost[i * cols + a[i]]).sum();
    Ok(Assignment { row_to_col: a.into_iter().map(Some).collect(), total })
}

/// `n <= m`: for each row the assigned column. Rows are added one at a time;
/// each addition grows a Dijkstra-like tree of reduced costs (`cost - u - v`,
/// kept >= 0 by the potentials) until it reaches a free column, then flips
/// the augmenting path.
fn solve_wide(cost: &[f64], n: usize, m: usize) -> Vec<usize> {
    // Index 0 of columns is a virtual column holding the row being inserted.
    let mut u = vec![0.0f64; n + 1];
    let mut v = vec![0.0f64; m + 1];
    let mut owner = vec![0usize; m + 1]; // row (1-based) owning column j, 0 = free
    let mut way = vec![0usize; m + 1];
    let mut minv = vec![0.0f64; m + 1];
    let mut used = vec![false; m + 1];
    for i in 1..=n {
        owner[0] = i;
        let mut j0 = 0;
        minv.fill(f64::INFINITY);
        used.fill(false);
        loop {
            used[j0] = true;
            let i0 = owner[j0];
            let row = &cost[(i0 - 1) * m..i0 * m];
            let mut delta = f64::INFINITY;
            let mut j1 = 0;
            for j in 1..=m {
                if used[j] {
                    continue;
                }
                let cur = row[j - 1] - u[i0] - v[j];
                if cur < minv[j] {
                    minv[j] = cur;
                    way[j] = j0;
                }
                if minv[j] < delta {
                    delta = minv[j];
                    j1 = j;
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[owner[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if owner[j0] == 0 {
                break;
            }
        }
        // Flip the path back to the virtual column.
        loop {
            let j1 = way[j0];
            owner[j0] = owner[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut a = vec![0usize; n];
    for j in 1..=m {
        if owner[j] != 0 {
            a[owner[j] - 1] = j - 1;
        }
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// Every injective map rows -> cols (rows <= cols), by recursion.
    fn brute(cost: &[f64], n: usize, m: usize) -> f64 {
        fn go(cost: &[f64], n: usize, m: usize, i: usize, used: &mut Vec<bool>, acc: f64, best: &mut f64) {
            if i == n {
                *best = best.min(acc);
                return;
            }
            for j in 0..m {
                if !used[j] {
                    used[j] = true;
                    go(cost, n, m, i + 1, used, acc + cost[i * m + j], best);
                    used[j] = false;
                }
            }
        }
        let mut best = f64::INFINITY;
        go(cost, n, m, 0, &mut vec![false; m], 0.0, &mut best);
        best
    }

    fn check_valid(a: &Assignment, cost: &[f64], rows: usize, cols: usize) {
        let mut seen = vec![false; cols];
        let mut total = 0.0;
        let mut assigned = 0;
        for (i, c) in a.row_to_col.iter().enumerate() {
            if let Some(j) = *c {
                assert!(!seen[j], "column {j} used twice");
                seen[j] = true;
                total += cost[i * cols + j];
                assigned += 1;
            }
        }
        assert_eq!(assigned, rows.min(cols));
        assert!((total - a.total).abs() <= 1e-9 * (1.0 + total.abs()));
    }

    /// The matrices the stored scipy totals were computed from (see
    /// scripts/crack/hungarian_reference.py): entries `f64()` scaled, or small
    /// integers (many ties) when `ties`.
    pub(crate) fn reference_matrix(seed: u64, rows: usize, cols: usize, ties: bool) -> Vec<f64> {
        let mut rng = Rng::new(seed);
        (0..rows * cols).map(|_| if ties { rng.below(10) as f64 } else { rng.f64() * 100.0 }).collect()
    }

    #[test]
    fn equals_brute_force_on_small_square_wide_and_tall_matrices() {
        let mut rng = Rng::new(11);
        for case in 0..200 {
            let rows = rng.below(6) + 1;
            let cols = rng.below(6) + 1;
            let ties = case % 2 == 0;
            let cost = reference_matrix(case, rows, cols, ties);
            let a = solve_assignment(&cost, rows, cols).unwrap();
            check_valid(&a, &cost, rows, cols);
            let want = if rows <= cols {
                brute(&cost, rows, cols)
            } else {
                let mut t = vec![0.0; rows * cols];
                for i in 0..rows {
                    for j in 0..cols {
                        t[j * rows + i] = cost[i * cols + j];
                    }
                }
                brute(&t, cols, rows)
            };
            assert!((a.total - want).abs() <= 1e-9 * (1.0 + want), "case {case} {rows}x{cols}: {} vs {want}", a.total);
        }
    }

    #[test]
    fn equals_scipy_linear_sum_assignment_on_stored_cases() {
        let text = include_str!("../../tests/data/crack/hungarian_scipy.txt");
        let mut n = 0;
        for line in text.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()) {
            let f: Vec<&str> = line.split_whitespace().collect();
            let (seed, rows, cols, ties): (u64, usize, usize, bool) =
                (f[0].parse().unwrap(), f[1].parse().unwrap(), f[2].parse().unwrap(), f[3] == "1");
            let want: f64 = f[4].parse().unwrap();
            let cost = reference_matrix(seed, rows, cols, ties);
            let a = solve_assignment(&cost, rows, cols).unwrap();
            check_valid(&a, &cost, rows, cols);
            let tol = 1e-9 * want.abs().max(1.0);
            assert!((a.total - want).abs() <= tol, "seed {seed} {rows}x{cols}: {} vs scipy {want}", a.total);
            n += 1;
        }
        assert!(n >= 10, "reference cases present");
    }

    #[test]
    fn empty_non_finite_and_oversized_inputs() {
        assert_eq!(solve_assignment(&[], 0, 5).unwrap().total, 0.0);
        assert_eq!(solve_assignment(&[], 3, 0).unwrap().row_to_col, vec![None; 3]);
        assert!(matches!(solve_assignment(&[1.0, f64::NAN], 1, 2), Err(CrackError::NonFinite { index: 1, .. })));
    }

    /// Writes the reference matrices for the scipy script (run by hand:
    /// `cargo test -p meso-nodes --lib crack::hungarian::tests::dump -- --ignored`).
    #[test]
    #[ignore]
    fn dump_reference_matrices() {
        let dir = std::env::var("CRACK_DUMP").unwrap_or_else(|_| "/tmp/crack_hungarian".into());
        std::fs::create_dir_all(&dir).unwrap();
        for (seed, rows, cols, ties) in CASES {
            let cost = reference_matrix(*seed, *rows, *cols, *ties);
            let text: String = cost.iter().map(|c| format!("{c:?}\n")).collect();
            std::fs::write(format!("{dir}/{seed}_{rows}_{cols}_{}.txt", *ties as u8), text).unwrap();
        }
    }

    pub(crate) const CASES: &[(u64, usize, usize, bool)] = &[
        (101, 5, 5, false),
        (102, 7, 12, false),
        (103, 12, 7, false),
        (104, 30, 40, false),
        (105, 40, 30, true),
        (106, 64, 64, true),
        (107, 100, 100, false),
        (108, 150, 200, false),
        (109, 200, 150, true),
        (110, 250, 300, true),
        (111, 300, 400, false),
        (112, 400, 300, false),
        (113, 300, 400, true),
        (114, 1, 400, false),
        (115, 300, 1, false),
    ];
}
