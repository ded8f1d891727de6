//! Principal component analysis of implicitly given row vectors, used by the
//! appearance space (neighbourhood vectors, section 8.1) and the BTF
//! dimensionality reduction (texel reflectance vectors). Rows are produced by
//! a callback so the large data matrix is never built. Small dimensions use
//! the exact covariance eigendecomposition, large ones a randomized range
//! finder (Halko et al.) with power iterations. All sums are f64, over fixed
//! chunks combined in chunk order, and faer runs with `Par::Seq`, so the
//! result is bitwise identical whatever the rayon thread count.

use super::AnalogyError;
use crate::rng::Rng;
use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::evd::{self_adjoint_evd, self_adjoint_evd_scratch, ComputeEigenvectors};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use rayon::prelude::*;

/// Rows per inner block handed to faer.
const BLOCK: usize = 256;
/// Rows per parallel work item; fixed so the reduction order is fixed.
const SUPER: usize = 4096;
/// Largest dimension for the exact covariance path.
const EXACT_MAX_DIM: usize = 1024;
/// Extra columns of the randomized range finder.
const OVERSAMPLE: usize = 10;
const POWER_ITERATIONS: usize = 2;

/// A PCA basis: `scores = (x - mean) . basis[i]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Pca {
    pub dim: usize,
    pub mean: Vec<f64>,
    /// `components x dim`, row-major, orthonormal rows, sorted by decreasing variance.
    pub basis: Vec<f64>,
    /// Variance (eigenvalue of the covariance) of each component, nonincreasing.
    pub variances: Vec<f64>,
}

impl Pca {
    pub fn components(&self) -> usize {
        self.variances.len()
    }

    /// Scores of one row into `out` (`out.len() == components()`).
    pub fn project(&self, row: &[f64], out: &mut [f64]) {
        for (i, o) in out.iter_mut().enumerate() {
            let b = &self.basis[i * self.dim..(i + 1) * self.dim];
            *o = row.iter().zip(&self.mean).zip(b).map(|((x, m), b)| (x - m) * b).sum();
        }
    }
}

/// Fills rows `start..start + m.nrows()` into `m`.
fn fill_block<F: Fn(usize, &mut [f64]) + Sync>(fill: &F, start: usize, m: &mut Mat<f64>, row: &mut [f64]) {
    for i in 0..m.nrows() {
        fill(start + i, row);
        for (j, &v) in row.iter().enumerate() {
            m[(i, j)] = v;
        }
    }
}

/// Sum over rows of `f(block_rows, block_start)` as a `r x c` matrix: fixed
/// super-chunks in parallel, each summed sequentially, combined in order.
fn reduce_rows<F, G>(n: usize, d: usize, fill: &F, r: usize, c: usize, g: G) -> Mat<f64>
where
    F: Fn(usize, &mut [f64]) + Sync,
    G: Fn(MatRef<'_, f64>, usize, &mut Mat<f64>) + Sync,
{
    let supers = n.div_ceil(SUPER);
    let partials: Vec<Mat<f64>> = (0..supers)
        .into_par_iter()
        .map(|s| {
            let mut acc = Mat::<f64>::zeros(r, c);
            let mut row = vec![0.0; d];
            let end = ((s + 1) * SUPER).min(n);
            let mut start = s * SUPER;
            while start < end {
                let m = BLOCK.min(end - start);
                let mut blk = Mat::<f64>::zeros(m, d);
                fill_block(fill, start, &mut blk, &mut row);
                g(blk.as_ref(), start, &mut acc);
                start += m;
            }
            acc
        })
        .collect();
    let mut total = Mat::<f64>::zeros(r, c);
    for p in &partials {
        total += p;
    }
    total
}

/// `X_c M` for the centred data (`n x l`), rows computed independently.
fn times<F: Fn(usize, &mut [f64]) + Sync>(n: usize, d: usize, fill: &F, mean: &[f64], m: &Mat<f64>) -> Mat<f64> {
    let l = m.ncols();
    // mean^T M, subtracted from every row.
    let mut mm = vec![0.0; l];
    for (j, v) in mm.iter_mut().enumerate() {
        *v = (0..d).map(|i| mean[i] * m[(i, j)]).sum();
    }
    let blocks: Vec<Mat<f64>> = (0..n.div_ceil(BLOCK))
        .into_par_iter()
        .map(|b| {
            let start = b * BLOCK;
            let rows = BLOCK.min(n - start);
            let mut blk = Mat::<f64>::zeros(rows, d);
            let mut row = vec![0.0; d];
            fill_block(fill, start, &mut blk, &mut row);
            let mut out = Mat::<f64>::zeros(rows, l);
            matmul(out.as_mut(), Accum::Replace, blk.as_ref(), m.as_ref(), 1.0, Par::Seq);
            out
        })
        .collect();
    let mut y = Mat::<f64>::zeros(n, l);
    for (b, blk) in blocks.iter().enumerate() {
        for i in 0..blk.nrows() {
            for j in 0..l {
                y[(b * BLOCK + i, j)] = blk[(i, j)] - mm[j];
            }
        }
    }
    y
}

/// `X_c^T Q` (`d x l`).
fn times_transposed<F: Fn(usize, &mut [f64]) + Sync>(
    n: usize,
    d: usize,
    fill: &F,
    mean: &[f64],
    q: &Mat<f64>,
) -> Mat<f64> {
    let l = q.ncols();
    let mut z = reduce_rows(n, d, fill, d, l, |blk, start, acc| {
        let qb = q.as_ref().subrows(start, blk.nrows());
        matmul(acc.as_mut(), Accum::Add, blk.transpose(), qb, 1.0, Par::Seq);
    });
    for j in 0..l {
        let s: f64 = (0..n).map(|i| q[(i, j)]).sum();
        for i in 0..d {
            z[(i, j)] -= mean[i] * s;
        }
    }
    z
}

/// Orthonormalises the columns in place (modified Gram-Schmidt, twice);
/// columns that vanish are left zero.
fn orthonormalize(m: &mut Mat<f64>) {
    let (r, c) = (m.nrows(), m.ncols());
    for _pass in 0..2 {
        for j in 0..c {
            for k in 0..j {
                let dot: f64 = (0..r).map(|i| m[(i, j)] * m[(i, k)]).sum();
                for i in 0..r {
                    let v = m[(i, k)];
                    m[(i, j)] -= dot * v;
                }
            }
            let norm = (0..r).map(|i| m[(i, j)] * m[(i, j)]).sum::<f64>().sqrt();
            let inv = if norm > 1e-300 { 1.0 / norm } else { 0.0 };
            for i in 0..r {
                m[(i, j)] *= inv;
            }
        }
    }
}

/// Eigenpairs of a symmetric matrix, largest first (sequential, deterministic).
fn eigen_desc(a: &Mat<f64>, what: &'static str) -> Result<(Vec<f64>, Mat<f64>), AnalogyError> {
    let n = a.nrows();
    let mut s = Diag::<f64>::zeros(n);
    let mut u = Mat::<f64>::zeros(n, n);
    let mut buf =
        MemBuffer::new(self_adjoint_evd_scratch::<f64>(n, ComputeEigenvectors::Yes, Par::Seq, Default::default()));
    self_adjoint_evd(a.as_ref(), s.as_mut(), Some(u.as_mut()), Par::Seq, MemStack::new(&mut buf), Default::default())
        .map_err(|_| AnalogyError::NoConvergence { what })?;
    let vals: Vec<f64> = (0..n).rev().map(|i| s[i]).collect();
    let mut vecs = Mat::<f64>::zeros(n, n);
    for (jj, j) in (0..n).rev().enumerate() {
        for i in 0..n {
            vecs[(i, jj)] = u[(i, j)];
        }
    }
    Ok((vals, vecs))
}

/// PCA of `n` rows of dimension `d`, `fill(i, row)` writing row `i`. Keeps
/// `min(components, d)` components; each basis vector's largest-magnitude
/// entry is positive so the signs are reproducible. The randomized path is
/// seeded by `seed`; it is exact whenever `min(n, d) <= components + 10`.
pub fn pca_rows<F>(n: usize, d: usize, components: usize, seed: u64, fill: F) -> Result<Pca, AnalogyError>
where
    F: Fn(usize, &mut [f64]) + Sync,
{
    assert!(n > 0 && d > 0, "pca of an empty matrix");
    let k = components.min(d).max(1);
    let sum = reduce_rows(n, d, &fill, 1, d, |blk, _, acc| {
        for i in 0..blk.nrows() {
            for j in 0..d {
                acc[(0, j)] += blk[(i, j)];
            }
        }
    });
    let mean: Vec<f64> = (0..d).map(|j| sum[(0, j)] / n as f64).collect();
    let l = (k + OVERSAMPLE).min(d);
    let (vals, vecs) = if d <= EXACT_MAX_DIM || l == d {
        let mut cov = reduce_rows(n, d, &fill, d, d, |blk, _, acc| {
            matmul(acc.as_mut(), Accum::Add, blk.transpose(), blk, 1.0, Par::Seq);
        });
        for i in 0..d {
            for j in 0..d {
                cov[(i, j)] = cov[(i, j)] / n as f64 - mean[i] * mean[j];
            }
        }
        eigen_desc(&cov, "covariance")?
    } else {
        let mut rng = Rng::new(seed);
        let omega = Mat::<f64>::from_fn(d, l, |_, _| rng.normal());
        let mut y = times(n, d, &fill, &mean, &omega);
        orthonormalize(&mut y);
        for _ in 0..POWER_ITERATIONS {
            let mut z = times_transposed(n, d, &fill, &mean, &y);
            orthonormalize(&mut z);
            y = times(n, d, &fill, &mean, &z);
            orthonormalize(&mut y);
        }
        // B^T = X_c^T Q; B B^T = U S^2 U^T; right singular vectors V = B^T U / s.
        let bt = times_transposed(n, d, &fill, &mean, &y);
        let mut g = Mat::<f64>::zeros(l, l);
        matmul(g.as_mut(), Accum::Replace, bt.transpose(), bt.as_ref(), 1.0, Par::Seq);
        let (lam, u) = eigen_desc(&g, "randomized projection")?;
        let mut v = Mat::<f64>::zeros(d, l);
        matmul(v.as_mut(), Accum::Replace, bt.as_ref(), u.as_ref(), 1.0, Par::Seq);
        for j in 0..l {
            let s = lam[j].max(0.0).sqrt();
            let inv = if s > 1e-300 { 1.0 / s } else { 0.0 };
            for i in 0..d {
                v[(i, j)] *= inv;
            }
        }
        let vals = lam.iter().map(|x| x / n as f64).collect();
        (vals, v)
    };
    let mut basis = vec![0.0; k * d];
    for c in 0..k {
        let col: Vec<f64> = (0..d).map(|i| vecs[(i, c)]).collect();
        let big = col.iter().copied().fold(0.0f64, |a, x| if x.abs() > a.abs() { x } else { a });
        let sign = if big < 0.0 { -1.0 } else { 1.0 };
        for (i, x) in col.iter().enumerate() {
            basis[c * d + i] = sign * x;
        }
    }
    let variances = vals[..k].iter().map(|v| v.max(0.0)).collect();
    Ok(Pca { dim: d, mean, basis, variances })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rows of a known low-rank-plus-noise matrix.
    fn data(n: usize, d: usize, seed: u64) -> Vec<f64> {
        let mut rng = Rng::new(seed);
        let r = 3;
        let f: Vec<f64> = (0..r * d).map(|_| rng.normal()).collect();
        let mut x = vec![0.0; n * d];
        for i in 0..n {
            let w: Vec<f64> = (0..r).map(|c| rng.normal() * (4.0 - c as f64)).collect();
            for j in 0..d {
                x[i * d + j] = 1.5 + (0..r).map(|c| w[c] * f[c * d + j]).sum::<f64>() + 0.01 * rng.normal();
            }
        }
        x
    }

    /// Residual energy of the centred rows after projecting onto the basis.
    fn residual(x: &[f64], n: usize, d: usize, p: &Pca) -> f64 {
        let mut out = vec![0.0; p.components()];
        let mut e = 0.0;
        for i in 0..n {
            let row = &x[i * d..(i + 1) * d];
            p.project(row, &mut out);
            for (j, (&x, &m)) in row.iter().zip(&p.mean).enumerate() {
                let rec: f64 = (0..p.components()).map(|c| out[c] * p.basis[c * d + j]).sum();
                e += (x - m - rec).powi(2);
            }
        }
        e
    }

    #[test]
    fn exact_and_randomized_pca_reach_the_eckart_young_residual() {
        // Exact (d small) and randomized (d > EXACT_MAX_DIM) paths on rank-3 data:
        // total variance = sum of all eigenvalues; keeping 3 leaves only the noise.
        for &(n, d) in &[(500, 20), (300, EXACT_MAX_DIM + 50)] {
            let x = data(n, d, 5);
            let p = pca_rows(n, d, 3, 9, |i, row| row.copy_from_slice(&x[i * d..(i + 1) * d])).unwrap();
            // Orthonormal basis.
            for a in 0..3 {
                for b in 0..3 {
                    let dot: f64 = (0..d).map(|j| p.basis[a * d + j] * p.basis[b * d + j]).sum();
                    assert!((dot - if a == b { 1.0 } else { 0.0 }).abs() < 1e-9, "{a} {b} {dot}");
                }
            }
            assert!(p.variances.windows(2).all(|w| w[0] >= w[1]));
            let res = residual(&x, n, d, &p);
            // Noise energy is about n d 1e-4 (minus the three fitted directions).
            let noise = n as f64 * d as f64 * 1e-4;
            assert!(res < 1.2 * noise && res > 0.8 * noise * (1.0 - 3.0 / d as f64), "{res} vs {noise}");
            // Sum of kept variances + residual / n = total variance.
            let total: f64 = (0..d)
                .map(|j| {
                    let m = (0..n).map(|i| x[i * d + j]).sum::<f64>() / n as f64;
                    (0..n).map(|i| (x[i * d + j] - m).powi(2)).sum::<f64>() / n as f64
                })
                .sum();
            let kept: f64 = p.variances.iter().sum();
            assert!((kept + res / n as f64 - total).abs() < 1e-6 * total, "{kept} {res} {total}");
        }
    }

    #[test]
    fn pca_is_bitwise_identical_at_one_and_two_threads() {
        let (n, d) = (SUPER + 100, EXACT_MAX_DIM + 2);
        let x = data(n, d, 2);
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| pca_rows(n, d, 4, 1, |i, row| row.copy_from_slice(&x[i * d..(i + 1) * d])).unwrap())
        };
        let (a, b) = (run(1), run(2));
        assert_eq!(
            a.basis.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            b.basis.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(a.mean, b.mean);
    }
}
