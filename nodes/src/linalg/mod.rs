//! Dense linear algebra for BTF compression (dissertation ch. 4): truncated
//! SVD of tall channel matrices by a randomized range finder, by EM-PCA
//! (Roweis) and exactly; k-means and local PCA clustering; Tucker/HOSVD-ALS.
//!
//! All kernels run faer with `Par::Seq` inside fixed-size chunks that rayon
//! spreads over threads, so every result is bit-identical whatever the thread
//! count: each output element is computed by one sequential kernel over the
//! same chunk, and reductions across chunks combine in chunk order.

pub mod cluster;
mod dot;
mod gram;
pub mod tucker;

pub use dot::dot;
pub use gram::gram_svd;

use crate::rng::Rng;
use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::matmul::matmul;
use faer::linalg::svd::ComputeSvdVectors;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Rows per parallel chunk of a tall product. Fixed (never derived from the
/// thread count) so results do not depend on it.
pub const CHUNK_ROWS: usize = 256;

/// Numerical failures of the dense kernels.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LinalgError {
    #[error("SVD of a {rows}x{cols} matrix did not converge")]
    SvdNoConvergence { rows: usize, cols: usize },
    #[error("eigendecomposition of a {n}x{n} matrix did not converge")]
    EvdNoConvergence { n: usize },
    /// A streamed operand could not be read (see `factorize::stream`).
    #[error("reading rows {start}..{end} of channel {channel}: {reason}")]
    Source { channel: usize, start: usize, end: usize, reason: String },
}

/// A row-major f32 matrix, the storage of channel matrices and tall factors.
#[derive(Clone, Debug, PartialEq)]
pub struct RowMat {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f32>,
}

impl RowMat {
    pub fn zeros(rows: usize, cols: usize) -> Self {
        Self { rows, cols, data: vec![0.0; rows * cols] }
    }
    pub fn from_data(rows: usize, cols: usize, data: Vec<f32>) -> Self {
        assert_eq!(data.len(), rows * cols, "RowMat data length");
        Self { rows, cols, data }
    }
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }
    pub fn row_mut(&mut self, i: usize) -> &mut [f32] {
        &mut self.data[i * self.cols..(i + 1) * self.cols]
    }
    pub fn view(&self) -> MatRef<'_, f32> {
        MatRef::from_row_major_slice(&self.data, self.rows, self.cols)
    }
    pub fn to_f64(&self) -> Mat<f64> {
        Mat::from_fn(self.rows, self.cols, |i, j| self.data[i * self.cols + j] as f64)
    }
    pub fn from_f64(m: MatRef<'_, f64>) -> Self {
        let mut out = Self::zeros(m.nrows(), m.ncols());
        for i in 0..m.nrows() {
            for j in 0..m.ncols() {
                out.data[i * m.ncols() + j] = m[(i, j)] as f32;
            }
        }
        out
    }
}

/// `A X` for a row-major `a` (n x m) and `x` (m x k), parallel over fixed row chunks.
pub fn mul(a: &RowMat, x: MatRef<'_, f32>) -> RowMat {
    assert_eq!(a.cols, x.nrows(), "mul: inner dimensions");
    let k = x.ncols();
    let mut out = RowMat::zeros(a.rows, k);
    if k == 0 || a.rows == 0 || a.cols == 0 {
        return out;
    }
    out.data.par_chunks_mut(CHUNK_ROWS * k).zip(a.data.par_chunks(CHUNK_ROWS * a.cols)).for_each(|(o, ai)| {
        let r = ai.len() / a.cols.max(1);
        let av = MatRef::from_row_major_slice(ai, r, a.cols);
        let ov = MatMut::from_row_major_slice_mut(o, r, k);
        matmul(ov, Accum::Replace, av, x, 1.0f32, Par::Seq);
    });
    out
}

/// `A^T Y` for a row-major `a` (n x m) and `y` (n x k), parallel over fixed
/// chunks of A's columns: every output row is one sequential dot product
/// over all n rows, so no cross-thread reduction is needed.
pub fn mul_t(a: &RowMat, y: MatRef<'_, f32>) -> RowMat {
    assert_eq!(a.rows, y.nrows(), "mul_t: inner dimensions");
    let (n, m, k) = (a.rows, a.cols, y.ncols());
    let mut out = RowMat::zeros(m, k);
    if k == 0 || m == 0 || n == 0 {
        return out;
    }
    out.data.par_chunks_mut(CHUNK_ROWS * k).enumerate().for_each(|(ci, o)| {
        let c0 = ci * CHUNK_ROWS;
        let cw = o.len() / k;
        let av = MatRef::from_row_major_slice_with_stride(&a.data[c0..], n, cw, m);
        let ov = MatMut::from_row_major_slice_mut(o, cw, k);
        matmul(ov, Accum::Replace, av.transpose(), y, 1.0f32, Par::Seq);
    });
    out
}

/// Thin SVD in f64, sequential (deterministic). Singular values nonincreasing.
/// `(U, singular values, V)`.
pub type Svd = (Mat<f64>, Vec<f64>, Mat<f64>);

pub fn thin_svd(a: MatRef<'_, f64>) -> Result<Svd, LinalgError> {
    let (m, n) = a.shape();
    let size = m.min(n);
    let mut u = Mat::<f64>::zeros(m, size);
    let mut v = Mat::<f64>::zeros(n, size);
    let mut s = Diag::<f64>::zeros(size);
    if size == 0 {
        return Ok((u, vec![], v));
    }
    let scratch = faer::linalg::svd::svd_scratch::<f64>(
        m,
        n,
        ComputeSvdVectors::Thin,
        ComputeSvdVectors::Thin,
        Par::Seq,
        Default::default(),
    );
    let mut buf = MemBuffer::new(scratch);
    faer::linalg::svd::svd(
        a,
        s.as_mut(),
        Some(u.as_mut()),
        Some(v.as_mut()),
        Par::Seq,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .map_err(|_| LinalgError::SvdNoConvergence { rows: m, cols: n })?;
    let sv = (0..size).map(|i| s.column_vector()[i]).collect();
    Ok((u, sv, v))
}

/// Symmetric eigendecomposition in f64, sequential, eigenvalues nonincreasing.
pub fn sym_eigen(a: MatRef<'_, f64>) -> Result<(Vec<f64>, Mat<f64>), LinalgError> {
    let n = a.nrows();
    let mut u = Mat::<f64>::zeros(n, n);
    let mut s = Diag::<f64>::zeros(n);
    if n == 0 {
        return Ok((vec![], u));
    }
    let scratch = faer::linalg::evd::self_adjoint_evd_scratch::<f64>(
        n,
        faer::linalg::evd::ComputeEigenvectors::Yes,
        Par::Seq,
        Default::default(),
    );
    let mut buf = MemBuffer::new(scratch);
    faer::linalg::evd::self_adjoint_evd(
        a,
        s.as_mut(),
        Some(u.as_mut()),
        Par::Seq,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .map_err(|_| LinalgError::EvdNoConvergence { n })?;
    // faer returns ascending eigenvalues; reverse to nonincreasing.
    let vals: Vec<f64> = (0..n).rev().map(|i| s.column_vector()[i]).collect();
    let vecs = Mat::from_fn(n, n, |i, j| u[(i, n - 1 - j)]);
    Ok((vals, vecs))
}

/// An orthonormal basis (n x k', k' <= k) of the span of `y`'s columns,
/// dropping directions whose singular value is below `1e-6` of the largest
/// (f32 data cannot resolve them), so rank-deficient input is fine.
pub fn orthonormalize(y: &RowMat) -> Result<RowMat, LinalgError> {
    let (u, s, _) = thin_svd(y.to_f64().as_ref())?;
    let smax = s.first().copied().unwrap_or(0.0);
    let keep = s.iter().take_while(|&&x| x > smax * 1e-6 && x > 0.0).count();
    Ok(RowMat::from_f64(u.as_ref().subcols(0, keep)))
}

/// A truncated SVD `A ~ U diag(s) W^T`: `u` is n x k, `w` is m x k with
/// orthonormal columns, `s` nonincreasing and nonnegative.
#[derive(Clone, Debug, PartialEq)]
pub struct Truncated {
    pub u: RowMat,
    pub s: Vec<f64>,
    pub w: RowMat,
}

impl Truncated {
    pub fn rank(&self) -> usize {
        self.s.len()
    }
    /// Keeps the leading `k` components.
    pub fn truncate(mut self, k: usize) -> Self {
        let k = k.min(self.s.len());
        self.s.truncate(k);
        self.u = take_cols(&self.u, k);
        self.w = take_cols(&self.w, k);
        self
    }
}

fn take_cols(m: &RowMat, k: usize) -> RowMat {
    let mut out = RowMat::zeros(m.rows, k);
    for i in 0..m.rows {
        out.row_mut(i).copy_from_slice(&m.row(i)[..k]);
    }
    out
}

/// Which algorithm computes a truncated SVD.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Solver {
    /// Exact for small matrices: through the Gram matrix when the short
    /// side is at most [`GRAM_MAX_SIDE`], by full SVD when the rank is near
    /// the short side; randomized otherwise.
    #[default]
    Auto,
    /// Full SVD in f64, then truncated. O(n m min(n, m)).
    Exact,
    /// Halko-Martinsson-Tropp range finder: `oversample` extra columns and
    /// `power_iters` power iterations, re-orthonormalized after every product.
    Randomized { oversample: usize, power_iters: usize },
    /// Roweis' EM-PCA with zero observation noise, as the dissertation uses
    /// (§4.4.1). With the basis re-orthonormalized after each M-step its
    /// E/M steps span exactly the subspaces of orthogonal (subspace)
    /// iteration, so `iterations` plays the role of power iterations.
    EmPca { iterations: usize },
}

/// Singular values below this fraction of the largest are dropped: f32
/// data cannot resolve them (they are rounding noise of exact low rank).
pub const RANK_CUTOFF: f64 = 1e-6;

/// `Solver::Auto` takes [`gram_svd`] when the short side is at most this.
pub const GRAM_MAX_SIDE: usize = 1024;

/// Default randomized settings: enough for the 1%-of-optimal error bound on
/// BTF matrices, whose spectra decay quickly.
pub const DEFAULT_OVERSAMPLE: usize = 10;
pub const DEFAULT_POWER_ITERS: usize = 3;

/// Rank-`k` truncated SVD of `a` (k is clamped to min(n, m); fewer components
/// are returned when `a`'s numerical rank is lower). `seed` fixes the random
/// test matrix of the randomized solvers.
pub fn truncated_svd(a: &RowMat, k: usize, solver: Solver, seed: u64) -> Result<Truncated, LinalgError> {
    let min = a.rows.min(a.cols);
    let k = k.min(min);
    if k == 0 {
        return Ok(Truncated { u: RowMat::zeros(a.rows, 0), s: vec![], w: RowMat::zeros(a.cols, 0) });
    }
    let solver = match solver {
        Solver::Auto if min <= GRAM_MAX_SIDE => return gram_svd(a, k),
        Solver::Auto if k + DEFAULT_OVERSAMPLE >= min / 2 => Solver::Exact,
        Solver::Auto => Solver::Randomized { oversample: DEFAULT_OVERSAMPLE, power_iters: DEFAULT_POWER_ITERS },
        s => s,
    };
    match solver {
        Solver::Exact | Solver::Auto => exact_svd(a, k),
        Solver::Randomized { oversample, power_iters } => {
            let op = DenseOp(a);
            randomized_svd(&op, k, oversample, power_iters, seed)
        }
        Solver::EmPca { iterations } => {
            let op = DenseOp(a);
            randomized_svd(&op, k, 0, iterations, seed)
        }
    }
}

/// Full f64 SVD, truncated to `k` and to nonzero singular values.
pub fn exact_svd(a: &RowMat, k: usize) -> Result<Truncated, LinalgError> {
    let (u, s, v) = thin_svd(a.to_f64().as_ref())?;
    let smax = s.first().copied().unwrap_or(0.0);
    let k = s.iter().take(k).take_while(|&&x| x > smax * RANK_CUTOFF && x > 0.0).count();
    Ok(Truncated {
        u: RowMat::from_f64(u.as_ref().subcols(0, k)),
        s: s[..k].to_vec(),
        w: RowMat::from_f64(v.as_ref().subcols(0, k)),
    })
}

/// A matrix seen only through products, so randomized SVD runs the same on
/// a dense matrix in memory and on one streamed from disk in row chunks.
pub trait LinOp: Sync {
    fn nrows(&self) -> usize;
    fn ncols(&self) -> usize;
    /// `A X`, X is ncols x k.
    fn apply(&self, x: MatRef<'_, f32>) -> Result<RowMat, LinalgError>;
    /// `A^T Y`, Y is nrows x k.
    fn apply_t(&self, y: MatRef<'_, f32>) -> Result<RowMat, LinalgError>;
}

/// A dense in-memory matrix as a [`LinOp`].
pub struct DenseOp<'a>(pub &'a RowMat);

impl LinOp for DenseOp<'_> {
    fn nrows(&self) -> usize {
        self.0.rows
    }
    fn ncols(&self) -> usize {
        self.0.cols
    }
    fn apply(&self, x: MatRef<'_, f32>) -> Result<RowMat, LinalgError> {
        Ok(mul(self.0, x))
    }
    fn apply_t(&self, y: MatRef<'_, f32>) -> Result<RowMat, LinalgError> {
        Ok(mul_t(self.0, y))
    }
}

/// Randomized truncated SVD of a [`LinOp`] (Halko, Martinsson, Tropp 2011,
/// algorithm 4.4 with QR-style re-orthonormalization after each product).
/// `oversample = 0` and `power_iters = it` is EM-PCA/subspace iteration.
/// Passes over A: 2 (power_iters + 1).
pub fn randomized_svd(
    op: &dyn LinOp,
    k: usize,
    oversample: usize,
    power_iters: usize,
    seed: u64,
) -> Result<Truncated, LinalgError> {
    let (n, m) = (op.nrows(), op.ncols());
    let k = k.min(n.min(m));
    let l = (k + oversample).min(n.min(m));
    let mut rng = Rng::new(seed);
    let mut omega = RowMat::zeros(m, l);
    for x in omega.data.iter_mut() {
        *x = rng.normal() as f32;
    }
    let mut q = orthonormalize(&op.apply(omega.view())?)?;
    for _ in 0..power_iters {
        let z = orthonormalize(&op.apply_t(q.view())?)?;
        q = orthonormalize(&op.apply(z.view())?)?;
    }
    // B^T = A^T Q (m x l'); B^T = W S Vb^T, so A ~ (Q Vb) S W^T.
    let bt = op.apply_t(q.view())?;
    let (w, s, vb) = thin_svd(bt.to_f64().as_ref())?;
    let smax = s.first().copied().unwrap_or(0.0);
    let k = s.iter().take(k).take_while(|&&x| x > smax * RANK_CUTOFF && x > 0.0).count();
    let vb32 = RowMat::from_f64(vb.as_ref().subcols(0, k));
    let u = mul(&q, vb32.view());
    Ok(Truncated { u, s: s[..k].to_vec(), w: RowMat::from_f64(w.as_ref().subcols(0, k)) })
}

/// Singular values of `a` (all of them), f64, for optimal-error references.
pub fn singular_values(a: &RowMat) -> Result<Vec<f64>, LinalgError> {
    Ok(thin_svd(a.to_f64().as_ref())?.1)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn random(n: usize, m: usize, seed: u64) -> RowMat {
        let mut r = Rng::new(seed);
        RowMat::from_data(n, m, (0..n * m).map(|_| r.normal() as f32).collect())
    }

    /// A matrix with prescribed singular values: U diag(s) W^T.
    pub(crate) fn with_spectrum(n: usize, m: usize, s: &[f64], seed: u64) -> RowMat {
        let u = orthonormalize(&random(n, s.len(), seed)).unwrap();
        let w = orthonormalize(&random(m, s.len(), seed + 1)).unwrap();
        let mut a = RowMat::zeros(n, m);
        for i in 0..n {
            for j in 0..m {
                let v: f64 = (0..s.len()).map(|t| u.row(i)[t] as f64 * s[t] * w.row(j)[t] as f64).sum();
                a.data[i * m + j] = v as f32;
            }
        }
        a
    }

    fn residual(a: &RowMat, t: &Truncated) -> f64 {
        let mut e = 0.0;
        for i in 0..a.rows {
            for j in 0..a.cols {
                let r: f64 = (0..t.rank()).map(|c| t.u.row(i)[c] as f64 * t.s[c] * t.w.row(j)[c] as f64).sum();
                e += (a.data[i * a.cols + j] as f64 - r).powi(2);
            }
        }
        e.sqrt()
    }

    #[test]
    fn products_match_naive_and_do_not_depend_on_threads() {
        let a = random(600, 300, 1);
        let x = random(300, 7, 2);
        let y = random(600, 5, 3);
        let run = |t: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
                .install(|| (mul(&a, x.view()), mul_t(&a, y.view())))
        };
        let (p1, q1) = run(1);
        let (p2, q2) = run(2);
        assert_eq!(p1, p2);
        assert_eq!(q1, q2);
        let naive: f64 = (0..300).map(|j| a.row(599)[j] as f64 * x.row(j)[6] as f64).sum();
        assert!((p1.row(599)[6] as f64 - naive).abs() < 1e-4 * 300f64.sqrt());
        let naive_t: f64 = (0..600).map(|i| a.row(i)[299] as f64 * y.row(i)[4] as f64).sum();
        assert!((q1.row(299)[4] as f64 - naive_t).abs() < 1e-4 * 600f64.sqrt());
    }

    #[test]
    fn randomized_and_em_pca_reach_the_eckart_young_error() {
        let s: Vec<f64> = (0..60).map(|i| 100.0 * 0.85f64.powi(i)).collect();
        let a = with_spectrum(700, 520, &s, 5);
        let k = 12;
        let optimal = s[k..].iter().map(|x| x * x).sum::<f64>().sqrt();
        for solver in
            [Solver::Randomized { oversample: 10, power_iters: 3 }, Solver::EmPca { iterations: 30 }, Solver::Exact]
        {
            let t = truncated_svd(&a, k, solver, 9).unwrap();
            assert_eq!(t.rank(), k);
            let e = residual(&a, &t);
            assert!(e <= optimal * 1.01, "{solver:?}: {e} vs optimal {optimal}");
            for (i, (x, y)) in t.s.iter().zip(&s).enumerate() {
                assert!((x - y).abs() < 1e-3 * s[0], "{solver:?} sigma {i}: {x} vs {y}");
            }
        }
    }

    #[test]
    fn rank_deficient_input_returns_its_rank() {
        let a = with_spectrum(80, 50, &[3.0, 2.0, 1.0], 11);
        for solver in [Solver::Exact, Solver::Randomized { oversample: 5, power_iters: 2 }] {
            let t = truncated_svd(&a, 10, solver, 1).unwrap();
            assert_eq!(t.rank(), 3, "{solver:?}");
            assert!(residual(&a, &t) < 1e-4, "{solver:?}");
        }
        let z = RowMat::zeros(20, 10);
        assert_eq!(truncated_svd(&z, 4, Solver::Exact, 1).unwrap().rank(), 0);
        assert_eq!(truncated_svd(&z, 4, Solver::Randomized { oversample: 2, power_iters: 1 }, 1).unwrap().rank(), 0);
    }

    #[test]
    fn eigen_is_sorted_and_reconstructs() {
        let a = random(6, 6, 4).to_f64();
        let sym = Mat::from_fn(6, 6, |i, j| a[(i, j)] + a[(j, i)]);
        let (vals, vecs) = sym_eigen(sym.as_ref()).unwrap();
        assert!(vals.windows(2).all(|w| w[0] >= w[1]));
        for i in 0..6 {
            for j in 0..6 {
                let r: f64 = (0..6).map(|t| vecs[(i, t)] * vals[t] * vecs[(j, t)]).sum();
                assert!((r - sym[(i, j)]).abs() < 1e-10);
            }
        }
    }
}
