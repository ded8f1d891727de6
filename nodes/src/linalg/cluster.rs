//! Clustering of matrix rows for adaptive block-wise factorization
//! (dissertation §3.1.2, §4.4.2): k-means with L2 error and local PCA
//! (Kambhatla and Leen), which clusters by the error of reconstructing a row
//! from each cluster's mean plus rank-rb subspace.
//!
//! Deterministic: seeding follows the seed, ties go to the lowest cluster
//! index, an empty cluster is re-seeded with the row that is currently worst
//! represented (lowest row index on ties), and sums run in f64 per cluster
//! in row order.
#![allow(clippy::needless_range_loop)] // index arithmetic over several arrays at once

use super::{truncated_svd, LinalgError, RowMat, Solver, CHUNK_ROWS};
use crate::rng::Rng;
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Result of a clustering: one label per row and the number of clusters
/// (every cluster in `0..clusters` has at least one row).
#[derive(Clone, Debug, PartialEq)]
pub struct Clustering {
    pub labels: Vec<u32>,
    pub clusters: usize,
}

fn dist2(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum()
}

/// Independent k-means++ starts; the clustering with the lowest total
/// squared error wins (ties: the earliest start), as scikit-learn's `n_init`.
pub const KMEANS_RESTARTS: usize = 10;

/// Best of [`KMEANS_RESTARTS`] runs of [`kmeans_once`].
pub fn kmeans(a: &RowMat, k: usize, iterations: usize, seed: u64) -> Clustering {
    let mut best: Option<(f64, Clustering)> = None;
    for r in 0..KMEANS_RESTARTS {
        let c = kmeans_once(a, k, iterations, Rng::stream(seed, r as u64).next_u64());
        let centres = means(a, &c.labels, c.clusters);
        let err: f64 = (0..a.rows).map(|i| dist2(a.row(i), centres.row(c.labels[i] as usize))).sum();
        if best.as_ref().is_none_or(|(e, _)| err < *e) {
            best = Some((err, c));
        }
    }
    best.map(|b| b.1).unwrap_or(Clustering { labels: vec![], clusters: 0 })
}

/// k-means++ seeding then `iterations` Lloyd steps on the rows of `a`.
/// `k` is clamped to the number of rows.
pub fn kmeans_once(a: &RowMat, k: usize, iterations: usize, seed: u64) -> Clustering {
    let n = a.rows;
    let k = k.clamp(1, n.max(1));
    if n == 0 {
        return Clustering { labels: vec![], clusters: 0 };
    }
    let mut rng = Rng::new(seed);
    let mut centres = RowMat::zeros(k, a.cols);
    centres.row_mut(0).copy_from_slice(a.row(rng.below(n)));
    let mut best: Vec<f64> = (0..n).into_par_iter().map(|i| dist2(a.row(i), centres.row(0))).collect();
    // Greedy k-means++ (as scikit-learn): 2 + ln k candidates per step by
    // D^2 sampling, keep the one that lowers the total potential most.
    let trials = 2 + (k as f64).ln() as usize;
    for c in 1..k {
        let total: f64 = best.iter().sum();
        let mut chosen: Option<(f64, usize, Vec<f64>)> = None;
        for _ in 0..trials {
            let pick = if total > 0.0 {
                let t = rng.f64() * total;
                let mut acc = 0.0;
                best.iter()
                    .position(|d| {
                        acc += d;
                        acc > t
                    })
                    .unwrap_or(n - 1)
            } else {
                rng.below(n)
            };
            let cand = a.row(pick);
            let nb: Vec<f64> = best.par_iter().enumerate().map(|(i, b)| b.min(dist2(a.row(i), cand))).collect();
            let pot: f64 = nb.iter().sum();
            if chosen.as_ref().is_none_or(|(p, _, _)| pot < *p) {
                chosen = Some((pot, pick, nb));
            }
        }
        let (_, pick, nb) = chosen.expect("at least one trial");
        centres.row_mut(c).copy_from_slice(a.row(pick));
        best = nb;
    }
    let mut labels = vec![0u32; n];
    for _ in 0..iterations.max(1) {
        let (new_labels, errors) = assign(a, &centres);
        let changed = new_labels != labels;
        labels = new_labels;
        reseed_empty(&mut labels, &errors, k);
        centres = means(a, &labels, k);
        if !changed {
            break;
        }
    }
    let (final_labels, errors) = assign(a, &centres);
    labels = final_labels;
    reseed_empty(&mut labels, &errors, k);
    Clustering { labels, clusters: k }
}

/// Nearest centre per row (lowest index on ties) and the squared distance.
fn assign(a: &RowMat, centres: &RowMat) -> (Vec<u32>, Vec<f64>) {
    (0..a.rows)
        .into_par_iter()
        .map(|i| {
            let mut bi = 0;
            let mut bd = f64::INFINITY;
            for c in 0..centres.rows {
                let d = dist2(a.row(i), centres.row(c));
                if d < bd {
                    bd = d;
                    bi = c;
                }
            }
            (bi as u32, bd)
        })
        .unzip()
}

/// Gives every empty cluster the worst-represented row of a cluster that
/// keeps at least one row (largest error, lowest index on ties).
fn reseed_empty(labels: &mut [u32], errors: &[f64], k: usize) {
    let mut counts = vec![0usize; k];
    for &l in labels.iter() {
        counts[l as usize] += 1;
    }
    let mut taken = vec![false; labels.len()];
    for c in 0..k {
        if counts[c] > 0 {
            continue;
        }
        let mut pick = None;
        let mut worst = -1.0;
        for (i, &e) in errors.iter().enumerate() {
            if !taken[i] && counts[labels[i] as usize] > 1 && e > worst {
                worst = e;
                pick = Some(i);
            }
        }
        if let Some(i) = pick {
            counts[labels[i] as usize] -= 1;
            labels[i] = c as u32;
            counts[c] = 1;
            taken[i] = true;
        }
    }
}

/// Cluster means (f64 sums in row order).
fn means(a: &RowMat, labels: &[u32], k: usize) -> RowMat {
    let mut sums = vec![0f64; k * a.cols];
    let mut counts = vec![0usize; k];
    for (i, &l) in labels.iter().enumerate() {
        let l = l as usize;
        counts[l] += 1;
        for (s, x) in sums[l * a.cols..(l + 1) * a.cols].iter_mut().zip(a.row(i)) {
            *s += *x as f64;
        }
    }
    let mut out = RowMat::zeros(k, a.cols);
    for c in 0..k {
        let inv = 1.0 / counts[c].max(1) as f64;
        for (o, s) in out.row_mut(c).iter_mut().zip(&sums[c * a.cols..(c + 1) * a.cols]) {
            *o = (*s * inv) as f32;
        }
    }
    out
}

/// One cluster's affine subspace: the mean and an orthonormal basis (d x r).
#[derive(Clone, Debug)]
pub struct Subspace {
    pub mean: Vec<f32>,
    pub basis: RowMat,
}

/// Mean and rank-`rank` principal subspace of the selected rows of `a`.
pub fn fit_subspace(a: &RowMat, rows: &[usize], rank: usize, seed: u64) -> Result<Subspace, LinalgError> {
    let d = a.cols;
    let mut mean = vec![0f64; d];
    for &i in rows {
        for (m, x) in mean.iter_mut().zip(a.row(i)) {
            *m += *x as f64;
        }
    }
    let inv = 1.0 / rows.len().max(1) as f64;
    let mean: Vec<f32> = mean.iter().map(|m| (m * inv) as f32).collect();
    let mut c = RowMat::zeros(rows.len(), d);
    for (r, &i) in rows.iter().enumerate() {
        for ((o, x), m) in c.row_mut(r).iter_mut().zip(a.row(i)).zip(&mean) {
            *o = x - m;
        }
    }
    let basis = truncated_svd(&c, rank, Solver::Auto, seed)?.w;
    Ok(Subspace { mean, basis })
}

/// Squared error of reconstructing each row `x` of `a` from `s`,
/// `|x - m|^2 - |W^T (x - m)|^2`: the projections as one product
/// per fixed chunk of rows (centred in f32, projected by an f32 product,
/// squared and summed in f64).
pub fn subspace_errors(a: &RowMat, s: &Subspace) -> Vec<f64> {
    let (d, r) = (a.cols, s.basis.cols);
    let mut out = vec![0f64; a.rows];
    out.par_chunks_mut(CHUNK_ROWS).enumerate().for_each(|(ci, errs)| {
        let r0 = ci * CHUNK_ROWS;
        let rows = errs.len();
        let mut c = vec![0f32; rows * d];
        for (i, row) in c.chunks_exact_mut(d).enumerate() {
            for ((o, x), m) in row.iter_mut().zip(a.row(r0 + i)).zip(&s.mean) {
                *o = x - m;
            }
        }
        let mut p = vec![0f32; rows * r];
        if r > 0 {
            matmul(
                MatMut::from_row_major_slice_mut(&mut p, rows, r),
                Accum::Replace,
                MatRef::from_row_major_slice(&c, rows, d),
                s.basis.view(),
                1.0f32,
                Par::Seq,
            );
        }
        for (i, e) in errs.iter_mut().enumerate() {
            let total: f64 = c[i * d..(i + 1) * d].iter().map(|v| (*v as f64) * (*v as f64)).sum();
            let proj: f64 = p[i * r..(i + 1) * r].iter().map(|v| (*v as f64) * (*v as f64)).sum();
            *e = (total - proj).max(0.0);
        }
    });
    out
}

/// Local PCA (Kambhatla and Leen 1997): starts from k-means, then
/// `iterations` Lloyd steps that fit a mean plus rank-`rank` subspace per
/// cluster and move each row to the cluster that reconstructs it best.
pub fn local_pca(a: &RowMat, k: usize, rank: usize, iterations: usize, seed: u64) -> Result<Clustering, LinalgError> {
    let mut cl = kmeans(a, k, 10, seed);
    for it in 0..iterations {
        let spaces = fit_all(a, &cl, rank, seed.wrapping_add(it as u64))?;
        let per_cluster: Vec<Vec<f64>> = spaces.iter().map(|s| subspace_errors(a, s)).collect();
        let mut labels = vec![0u32; a.rows];
        let mut errors = vec![f64::INFINITY; a.rows];
        // lowest cluster index on ties
        for (c, errs) in per_cluster.iter().enumerate() {
            for i in 0..a.rows {
                if errs[i] < errors[i] {
                    errors[i] = errs[i];
                    labels[i] = c as u32;
                }
            }
        }
        reseed_empty(&mut labels, &errors, cl.clusters);
        let changed = labels != cl.labels;
        cl.labels = labels;
        if !changed {
            break;
        }
    }
    Ok(cl)
}

/// Row indices of each cluster, in row order.
pub fn members(cl: &Clustering) -> Vec<Vec<usize>> {
    let mut m = vec![Vec::new(); cl.clusters];
    for (i, &l) in cl.labels.iter().enumerate() {
        m[l as usize].push(i);
    }
    m
}

fn fit_all(a: &RowMat, cl: &Clustering, rank: usize, seed: u64) -> Result<Vec<Subspace>, LinalgError> {
    members(cl)
        .par_iter()
        .enumerate()
        .map(|(c, rows)| fit_subspace(a, rows, rank, Rng::stream(seed, c as u64).next_u64()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blobs() -> RowMat {
        // three well-separated groups in 4-D
        let mut r = Rng::new(3);
        let centres = [[0.0, 0.0, 0.0, 0.0], [10.0, 0.0, 0.0, 0.0], [0.0, 10.0, 5.0, 0.0]];
        let mut a = RowMat::zeros(90, 4);
        for i in 0..90 {
            for j in 0..4 {
                a.data[i * 4 + j] = (centres[i % 3][j] + 0.1 * r.normal()) as f32;
            }
        }
        a
    }

    /// One row's error, computed directly in f64 (the reference).
    fn subspace_error(x: &[f32], s: &Subspace) -> f64 {
        let diff: Vec<f64> = x.iter().zip(&s.mean).map(|(a, b)| *a as f64 - *b as f64).collect();
        let total: f64 = diff.iter().map(|v| v * v).sum();
        let mut proj = 0.0;
        for t in 0..s.basis.cols {
            let p: f64 = (0..diff.len()).map(|j| diff[j] * s.basis.data[j * s.basis.cols + t] as f64).sum();
            proj += p * p;
        }
        (total - proj).max(0.0)
    }

    /// Rows with a decaying spectrum plus a rank-deficient tail.
    fn spectrum(n: usize, d: usize, seed: u64) -> RowMat {
        let mut r = Rng::new(seed);
        let basis: Vec<Vec<f64>> = (0..6).map(|_| (0..d).map(|_| r.normal()).collect()).collect();
        let mut a = RowMat::zeros(n, d);
        for i in 0..n {
            let coef: Vec<f64> = (0..6).map(|t| r.normal() * 0.5f64.powi(t)).collect();
            for j in 0..d {
                a.data[i * d + j] = (1.0 + (0..6).map(|t| coef[t] * basis[t][j]).sum::<f64>()) as f32;
            }
        }
        a
    }

    #[test]
    fn cluster_subspace_spans_the_exact_svd_subspace_for_wide_and_tall_clusters() {
        for (n, d) in [(40, 90), (90, 40)] {
            let a = spectrum(n, d, 5);
            let rows: Vec<usize> = (0..n).collect();
            let s = fit_subspace(&a, &rows, 4, 1).unwrap();
            let mut c = a.clone();
            for i in 0..n {
                for (o, m) in c.row_mut(i).iter_mut().zip(&s.mean) {
                    *o -= m;
                }
            }
            let exact = super::super::exact_svd(&c, 4).unwrap().w;
            assert_eq!(s.basis.cols, 4);
            for i in 0..d {
                for j in 0..d {
                    let p =
                        |m: &RowMat| (0..4).map(|t| m.data[i * 4 + t] as f64 * m.data[j * 4 + t] as f64).sum::<f64>();
                    assert!((p(&s.basis) - p(&exact)).abs() < 1e-4, "{n}x{d}: projectors differ at ({i},{j})");
                }
            }
        }
        // an exactly rank-1 cluster keeps one direction, not four
        let one =
            RowMat::from_data(3, 5, vec![1.0, 2.0, 3.0, 4.0, 5.0, 2.0, 4.0, 6.0, 8.0, 10.0, 3.0, 6.0, 9.0, 12.0, 15.0]);
        assert_eq!(fit_subspace(&one, &[0, 1, 2], 4, 1).unwrap().basis.cols, 1);
    }

    #[test]
    fn batched_subspace_errors_equal_the_per_row_errors() {
        let a = spectrum(300, 50, 9);
        let rows: Vec<usize> = (0..300).step_by(3).collect();
        let s = fit_subspace(&a, &rows, 3, 2).unwrap();
        let batch = subspace_errors(&a, &s);
        for i in 0..300 {
            let e = subspace_error(a.row(i), &s);
            assert!((batch[i] - e).abs() <= 1e-4 * (1.0 + e), "row {i}: {} vs {e}", batch[i]);
        }
    }

    #[test]
    fn kmeans_separates_blobs_and_is_thread_independent() {
        let a = blobs();
        let run =
            |t: usize| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap().install(|| kmeans(&a, 3, 20, 7));
        let c = run(1);
        assert_eq!(c, run(2));
        for i in 0..90 {
            assert_eq!(c.labels[i], c.labels[i % 3], "row {i}");
        }
        assert_eq!(members(&c).iter().filter(|m| !m.is_empty()).count(), 3);
    }

    #[test]
    fn more_clusters_than_distinct_rows_leaves_none_empty() {
        // 6 rows, only 2 distinct values, 5 clusters: duplicates re-seed the empties
        let a = RowMat::from_data(6, 1, vec![1.0, 1.0, 1.0, 2.0, 2.0, 2.0]);
        let c = kmeans(&a, 5, 10, 1);
        assert_eq!(c.clusters, 5);
        assert!(members(&c).iter().all(|m| !m.is_empty()));
        let c = kmeans(&a, 50, 10, 1);
        assert_eq!(c.clusters, 6);
        assert!(members(&c).iter().all(|m| m.len() == 1));
    }

    #[test]
    fn local_pca_separates_two_lines_kmeans_cannot() {
        // two crossing lines through the origin: same mean, different directions
        let mut a = RowMat::zeros(100, 2);
        for i in 0..100 {
            let t = (i / 2) as f32 - 25.0;
            let (x, y) = if i % 2 == 0 { (t, 0.5 * t) } else { (t, -2.0 * t) };
            a.data[i * 2] = x;
            a.data[i * 2 + 1] = y;
        }
        let c = local_pca(&a, 2, 1, 10, 5).unwrap();
        let spaces = fit_all(&a, &c, 1, 0).unwrap();
        let err: f64 = (0..100).map(|i| subspace_error(a.row(i), &spaces[c.labels[i] as usize])).sum();
        assert!(err < 1e-6 * 100.0 * 625.0, "local PCA residual {err}");
    }
}
