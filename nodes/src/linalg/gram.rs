//! Truncated SVD of a matrix with one short side through the eigenvectors
//! of its small Gram matrix: `min(n, m)^2 max(n, m)` operations in one
//! product plus a `min(n, m)`-sized eigenproblem, instead of a full
//! bidiagonalization. Block and cluster matrices of BTFs (a few hundred
//! texels by thousands of directions) take this path.
//!
//! Squaring costs precision only below `1e-8` of the largest singular
//! value (in f64), far under what f32 data resolves ([`RANK_CUTOFF`]).

use super::{sym_eigen, LinalgError, RowMat, Truncated, RANK_CUTOFF};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};

/// Rank-`k` SVD of `a` (fewer components when its numerical rank is lower),
/// sequential and deterministic.
pub fn gram_svd(a: &RowMat, k: usize) -> Result<Truncated, LinalgError> {
    let (n, m) = (a.rows, a.cols);
    let a64 = a.to_f64();
    let wide = n <= m;
    let side = n.min(m);
    let mut g = Mat::<f64>::zeros(side, side);
    if wide {
        matmul(g.as_mut(), Accum::Replace, a64.as_ref(), a64.as_ref().transpose(), 1.0, Par::Seq);
    } else {
        matmul(g.as_mut(), Accum::Replace, a64.as_ref().transpose(), a64.as_ref(), 1.0, Par::Seq);
    }
    let g = Mat::from_fn(side, side, |i, j| 0.5 * (g[(i, j)] + g[(j, i)]));
    let (vals, vecs) = sym_eigen(g.as_ref())?;
    let top = vals.first().copied().unwrap_or(0.0).max(0.0).sqrt();
    let s: Vec<f64> =
        vals.iter().take(k).map(|l| l.max(0.0).sqrt()).take_while(|&x| x > 0.0 && x > top * RANK_CUTOFF).collect();
    let r = s.len();
    let known = vecs.as_ref().subcols(0, r);
    // the other side's vectors: A^T u / s (wide) or A w / s (tall)
    let mut other = Mat::<f64>::zeros(if wide { m } else { n }, r);
    if wide {
        matmul(other.as_mut(), Accum::Replace, a64.as_ref().transpose(), known, 1.0, Par::Seq);
    } else {
        matmul(other.as_mut(), Accum::Replace, a64.as_ref(), known, 1.0, Par::Seq);
    }
    for (t, sv) in s.iter().enumerate() {
        for i in 0..other.nrows() {
            other[(i, t)] /= sv;
        }
    }
    let (u, w) = if wide { (known.to_owned(), other) } else { (other, known.to_owned()) };
    Ok(Truncated { u: RowMat::from_f64(u.as_ref()), s, w: RowMat::from_f64(w.as_ref()) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::exact_svd;
    use crate::rng::Rng;

    /// A matrix with singular values 2^-t (t < 6) plus a constant.
    fn decaying(n: usize, m: usize, seed: u64) -> RowMat {
        let mut r = Rng::new(seed);
        let left: Vec<Vec<f64>> = (0..6).map(|_| (0..n).map(|_| r.normal()).collect()).collect();
        let right: Vec<Vec<f64>> = (0..6).map(|_| (0..m).map(|_| r.normal()).collect()).collect();
        let data = (0..n * m)
            .map(|e| {
                let (i, j) = (e / m, e % m);
                (0.3 + (0..6).map(|t| 0.5f64.powi(t as i32) * left[t][i] * right[t][j]).sum::<f64>()) as f32
            })
            .collect();
        RowMat::from_data(n, m, data)
    }

    #[test]
    fn agrees_with_the_full_svd_for_wide_and_tall_matrices() {
        for (n, m) in [(30, 80), (80, 30)] {
            let a = decaying(n, m, 4);
            let g = gram_svd(&a, 4).unwrap();
            let e = exact_svd(&a, 4).unwrap();
            assert_eq!(g.rank(), 4);
            for (x, y) in g.s.iter().zip(&e.s) {
                assert!((x - y).abs() <= 1e-6 * y, "{n}x{m}: singular values {x} vs {y}");
            }
            // the same rank-4 approximation
            for i in 0..n {
                for j in 0..m {
                    let rec = |t: &Truncated| -> f64 {
                        (0..4).map(|q| t.u.row(i)[q] as f64 * t.s[q] * t.w.row(j)[q] as f64).sum()
                    };
                    assert!((rec(&g) - rec(&e)).abs() < 1e-4, "{n}x{m}: ({i},{j})");
                }
            }
            // orthonormal columns on both sides
            for f in [&g.u, &g.w] {
                for p in 0..4 {
                    for q in 0..4 {
                        let d: f64 = (0..f.rows).map(|i| f.row(i)[p] as f64 * f.row(i)[q] as f64).sum();
                        assert!((d - if p == q { 1.0 } else { 0.0 }).abs() < 1e-5);
                    }
                }
            }
        }
    }

    #[test]
    fn exact_low_rank_and_zero_matrices_keep_only_real_components() {
        let one = RowMat::from_data(3, 4, vec![1.0, 2.0, 3.0, 4.0, 2.0, 4.0, 6.0, 8.0, -1.0, -2.0, -3.0, -4.0]);
        let t = gram_svd(&one, 3).unwrap();
        assert_eq!(t.rank(), 1);
        assert!((t.s[0] - (30.0f64 * 6.0).sqrt()).abs() < 1e-5);
        assert_eq!(gram_svd(&RowMat::zeros(5, 7), 3).unwrap().rank(), 0);
    }
}
