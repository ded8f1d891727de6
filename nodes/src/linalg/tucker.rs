//! Tucker decomposition of a dense N-mode tensor by HOSVD initialisation
//! and alternating least squares (HOOI; De Lathauwer et al. 2000), as the
//! dissertation's tensor factorization uses (§3.1.3, §4.4.3):
//! `X ~ G x_0 U_0 x_1 U_1 ... x_{N-1} U_{N-1}` with orthonormal `U_k`
//! (dims[k] x ranks[k]) and core `G` (ranks).
//!
//! Tensors are row-major (last mode fastest). Mode products run as faer
//! products with `Par::Seq` over fixed slices, spread by rayon, so results
//! do not depend on the thread count.
#![allow(clippy::needless_range_loop)] // index arithmetic over several arrays at once

use super::{sym_eigen, truncated_svd, LinalgError, RowMat, Solver};
use faer::linalg::matmul::matmul;
use faer::Mat;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// A Tucker decomposition.
#[derive(Clone, Debug, PartialEq)]
pub struct Tucker {
    pub dims: Vec<usize>,
    pub ranks: Vec<usize>,
    /// Row-major over `ranks`.
    pub core: Vec<f32>,
    /// factors[k]: dims[k] x ranks[k], orthonormal columns.
    pub factors: Vec<RowMat>,
    /// Iterations run (after the HOSVD initialisation).
    pub iterations: usize,
}

/// `X x_k M^T`: mode k of size dims[k] becomes m.cols, where m is
/// dims[k] x r. Returns the new tensor (dims with dims[k] = r).
pub fn mode_product_t(x: &[f32], dims: &[usize], k: usize, m: &RowMat) -> Vec<f32> {
    assert_eq!(m.rows, dims[k], "mode product: factor rows");
    let a: usize = dims[..k].iter().product();
    let b: usize = dims[k + 1..].iter().product();
    let (d, r) = (dims[k], m.cols);
    let mut out = vec![0f32; a * r * b];
    if out.is_empty() {
        return out;
    }
    let mt = m.view().transpose();
    if a > 1 {
        out.par_chunks_mut(r * b).zip(x.par_chunks(d * b)).for_each(|(o, xi)| {
            let xv = MatRef::from_row_major_slice(xi, d, b);
            matmul(MatMut::from_row_major_slice_mut(o, r, b), Accum::Replace, mt, xv, 1.0f32, Par::Seq);
        });
    } else {
        // a == 1: split the fast dimension into fixed column chunks.
        const CB: usize = 1024;
        let chunks: Vec<Vec<f32>> = (0..b.div_ceil(CB))
            .into_par_iter()
            .map(|c| {
                let (c0, cw) = (c * CB, CB.min(b - c * CB));
                let xv = MatRef::from_row_major_slice_with_stride(&x[c0..], d, cw, b);
                let mut o = vec![0f32; r * cw];
                matmul(MatMut::from_row_major_slice_mut(&mut o, r, cw), Accum::Replace, mt, xv, 1.0f32, Par::Seq);
                o
            })
            .collect();
        for (c, o) in chunks.iter().enumerate() {
            let (c0, cw) = (c * CB, CB.min(b - c * CB));
            for i in 0..r {
                out[i * b + c0..i * b + c0 + cw].copy_from_slice(&o[i * cw..(i + 1) * cw]);
            }
        }
    }
    out
}

/// The mode-k unfolding: dims[k] x (product of the other dims), the other
/// modes in their original order.
pub fn unfold(x: &[f32], dims: &[usize], k: usize) -> RowMat {
    let a: usize = dims[..k].iter().product();
    let b: usize = dims[k + 1..].iter().product();
    let d = dims[k];
    let mut out = RowMat::zeros(d, a * b);
    out.data.par_chunks_mut((a * b).max(1)).enumerate().for_each(|(i, row)| {
        for ai in 0..a {
            row[ai * b..(ai + 1) * b].copy_from_slice(&x[(ai * d + i) * b..(ai * d + i + 1) * b]);
        }
    });
    out
}

/// Mode slices summed per parallel chunk of the Gram matrix. Fixed, so the
/// summation order (and the result) does not depend on the thread count.
const GRAM_SLICES: usize = 16;
/// Columns per chunk when the mode is the first one (a single slice).
const GRAM_COLS: usize = 4096;

/// Leading `r` left singular vectors of the mode-`k` unfolding of `y`,
/// without forming the unfolding. A short mode (the angular ones: 81 or 151
/// directions against millions of columns) takes the eigenvectors of its
/// `d x d` Gram matrix, accumulated in f64 from f32 products of fixed
/// slices; a long mode (texels) takes a randomized SVD of the unfolding.
fn mode_leading_vectors(y: &[f32], dims: &[usize], k: usize, r: usize, seed: u64) -> Result<RowMat, LinalgError> {
    let d = dims[k];
    let rest = y.len() / d.max(1);
    if d > 1024 || d * 8 > rest {
        return leading_vectors(&unfold(y, dims, k), r, seed);
    }
    let (_, vecs) = sym_eigen(mode_gram(y, dims, k).as_ref())?;
    let mut u = RowMat::zeros(d, r);
    for i in 0..d {
        for j in 0..r {
            u.data[i * r + j] = vecs[(i, j)] as f32;
        }
    }
    Ok(u)
}

/// `X_(k) X_(k)^T` of the mode-`k` unfolding, summed over the slices
/// `y[a, :, :]` (each a `d x b` row-major matrix).
fn mode_gram(y: &[f32], dims: &[usize], k: usize) -> Mat<f64> {
    let a: usize = dims[..k].iter().product();
    let b: usize = dims[k + 1..].iter().product();
    let d = dims[k];
    let gram_of = |g: &mut [f32], slice: &[f32], cols: usize, stride: usize| {
        let m = MatRef::from_row_major_slice_with_stride(slice, d, cols, stride);
        matmul(MatMut::from_row_major_slice_mut(g, d, d), Accum::Add, m, m.transpose(), 1.0f32, Par::Seq);
    };
    let parts: Vec<Vec<f32>> = if a > 1 {
        y.par_chunks(GRAM_SLICES * d * b)
            .map(|chunk| {
                let mut g = vec![0f32; d * d];
                for slice in chunk.chunks_exact(d * b) {
                    gram_of(&mut g, slice, b, b);
                }
                g
            })
            .collect()
    } else {
        (0..b.div_ceil(GRAM_COLS))
            .into_par_iter()
            .map(|c| {
                let (c0, cw) = (c * GRAM_COLS, GRAM_COLS.min(b - c * GRAM_COLS));
                let mut g = vec![0f32; d * d];
                gram_of(&mut g, &y[c0..], cw, b);
                g
            })
            .collect()
    };
    let mut g = Mat::<f64>::zeros(d, d);
    for part in &parts {
        for i in 0..d {
            for j in 0..d {
                g[(i, j)] += part[i * d + j] as f64;
            }
        }
    }
    // exactly symmetric for the eigensolver
    Mat::from_fn(d, d, |i, j| 0.5 * (g[(i, j)] + g[(j, i)]))
}

fn leading_vectors(y: &RowMat, r: usize, seed: u64) -> Result<RowMat, LinalgError> {
    let t = truncated_svd(y, r, Solver::Auto, seed)?;
    // Rank-deficient unfoldings give fewer vectors: complete the basis with
    // unit vectors orthogonalized against it, so every factor keeps r columns.
    let mut u = RowMat::zeros(y.rows, r);
    for i in 0..y.rows {
        u.row_mut(i)[..t.rank()].copy_from_slice(t.u.row(i));
    }
    let mut col = t.rank();
    let mut e = 0;
    while col < r && e < y.rows {
        let mut v = vec![0f64; y.rows];
        v[e] = 1.0;
        for _ in 0..2 {
            for c in 0..col {
                let dot: f64 = (0..y.rows).map(|i| u.data[i * r + c] as f64 * v[i]).sum();
                for (i, vi) in v.iter_mut().enumerate() {
                    *vi -= dot * u.data[i * r + c] as f64;
                }
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm > 1e-6 {
            for (i, vi) in v.iter().enumerate() {
                u.data[i * r + col] = (vi / norm) as f32;
            }
            col += 1;
        }
        e += 1;
    }
    Ok(u)
}

/// Projects every mode except `skip` onto its factor, smallest result first.
fn project_except(x: &[f32], dims: &[usize], factors: &[RowMat], skip: Option<usize>) -> (Vec<f32>, Vec<usize>) {
    let mut cur = x.to_vec();
    let mut d = dims.to_vec();
    // contract modes with the largest reduction first (fast modes last is not required)
    let mut order: Vec<usize> = (0..dims.len()).filter(|&k| Some(k) != skip).collect();
    order.sort_by(|&a, &b| (factors[a].cols * dims[b]).cmp(&(factors[b].cols * dims[a])).then(a.cmp(&b)));
    for k in order {
        cur = mode_product_t(&cur, &d, k, &factors[k]);
        d[k] = factors[k].cols;
    }
    (cur, d)
}

/// Tucker decomposition with HOSVD initialisation and up to `iterations`
/// ALS sweeps, stopping early when the core's energy (the fit) improves by
/// less than `tol` relative. Ranks are clamped to the mode sizes.
pub fn tucker_als(
    x: &[f32],
    dims: &[usize],
    ranks: &[usize],
    iterations: usize,
    tol: f64,
    seed: u64,
) -> Result<Tucker, LinalgError> {
    assert_eq!(x.len(), dims.iter().product::<usize>(), "tucker: tensor size");
    assert_eq!(dims.len(), ranks.len(), "tucker: one rank per mode");
    let ranks: Vec<usize> = ranks.iter().zip(dims).map(|(r, d)| (*r).clamp(1, *d)).collect();
    let mut factors = Vec::with_capacity(dims.len());
    for k in 0..dims.len() {
        factors.push(mode_leading_vectors(x, dims, k, ranks[k], seed.wrapping_add(k as u64))?);
    }
    let mut fit = 0.0;
    let mut done = 0;
    for it in 0..iterations {
        for k in 0..dims.len() {
            let (y, yd) = project_except(x, dims, &factors, Some(k));
            factors[k] = mode_leading_vectors(&y, &yd, k, ranks[k], seed.wrapping_add((it * dims.len() + k) as u64))?;
        }
        done = it + 1;
        let (g, _) = project_except(x, dims, &factors, None);
        let new_fit: f64 = g.iter().map(|v| (*v as f64).powi(2)).sum();
        let rel = (new_fit - fit).abs() / new_fit.max(f64::MIN_POSITIVE);
        fit = new_fit;
        if rel < tol {
            break;
        }
    }
    let (core, _) = project_except(x, dims, &factors, None);
    Ok(Tucker { dims: dims.to_vec(), ranks, core, factors, iterations: done })
}

/// The full tensor of a Tucker decomposition (for tests and references).
pub fn reconstruct(t: &Tucker) -> Vec<f32> {
    let mut cur = t.core.clone();
    let mut d = t.ranks.clone();
    for k in 0..t.dims.len() {
        let f = &t.factors[k];
        // x_k U: multiply by U (dims x r) = (U^T)^T; build U^T as r x dims
        let mut ut = RowMat::zeros(f.cols, f.rows);
        for i in 0..f.rows {
            for j in 0..f.cols {
                ut.data[j * f.rows + i] = f.data[i * f.cols + j];
            }
        }
        cur = mode_product_t(&cur, &d, k, &ut);
        d[k] = t.dims[k];
    }
    cur
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn exact_multilinear_rank_is_recovered() {
        let mut r = Rng::new(1);
        let dims = [9, 7, 6];
        let ranks = [3, 2, 2];
        let truth = Tucker {
            dims: dims.to_vec(),
            ranks: ranks.to_vec(),
            core: (0..12).map(|_| r.normal() as f32).collect(),
            factors: (0..3)
                .map(|k| {
                    let m = RowMat::from_data(
                        dims[k],
                        ranks[k],
                        (0..dims[k] * ranks[k]).map(|_| r.normal() as f32).collect(),
                    );
                    super::super::orthonormalize(&m).unwrap()
                })
                .collect(),
            iterations: 0,
        };
        let x = reconstruct(&truth);
        let t = tucker_als(&x, &dims, &ranks, 5, 1e-9, 2).unwrap();
        let y = reconstruct(&t);
        let err: f64 = x.iter().zip(&y).map(|(a, b)| (*a as f64 - *b as f64).powi(2)).sum::<f64>().sqrt();
        let norm: f64 = x.iter().map(|a| (*a as f64).powi(2)).sum::<f64>().sqrt();
        assert!(err < 1e-5 * norm, "{err} vs {norm}");
    }

    #[test]
    fn gram_eigenvectors_span_the_leading_subspace_of_the_unfolding() {
        let mut r = Rng::new(3);
        let dims = [7, 5, 300];
        let x: Vec<f32> = (0..dims.iter().product::<usize>())
            .map(|i| r.normal() as f32 * (1.0 + (i % 5) as f32) + ((i / 300) % 5) as f32)
            .collect();
        for (k, rank) in [(1, 2), (0, 3)] {
            let u = unfold(&x, &dims, k);
            let gram = mode_gram(&x, &dims, k);
            // the Gram matrix is X_(k) X_(k)^T
            for i in 0..dims[k] {
                for j in 0..dims[k] {
                    let e: f64 = (0..u.cols).map(|c| u.row(i)[c] as f64 * u.row(j)[c] as f64).sum();
                    assert!((gram[(i, j)] - e).abs() <= 1e-4 * e.abs().max(1.0), "mode {k} ({i},{j})");
                }
            }
            // both bases span the same leading subspace: equal projectors
            let a = mode_leading_vectors(&x, &dims, k, rank, 1).unwrap();
            let b = leading_vectors(&u, rank, 1).unwrap();
            let proj = |m: &RowMat, i: usize, j: usize| -> f64 {
                (0..rank).map(|c| m.data[i * rank + c] as f64 * m.data[j * rank + c] as f64).sum()
            };
            for i in 0..dims[k] {
                for j in 0..dims[k] {
                    assert!((proj(&a, i, j) - proj(&b, i, j)).abs() < 1e-3, "mode {k}: projectors differ at ({i},{j})");
                }
            }
        }
    }

    #[test]
    fn unfold_and_mode_product_agree_with_index_arithmetic() {
        let dims = [3, 4, 5];
        let x: Vec<f32> = (0..60).map(|i| i as f32).collect();
        let u = unfold(&x, &dims, 1);
        // element (a=2, i=3, b=4) is x[(2*4+3)*5+4]
        assert_eq!(u.row(3)[2 * 5 + 4], x[(2 * 4 + 3) * 5 + 4]);
        let m = RowMat::from_data(4, 2, vec![1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 2.0]);
        let y = mode_product_t(&x, &dims, 1, &m);
        // y[a, 0, b] = x[a,0,b] + x[a,2,b]; y[a,1,b] = x[a,1,b] + 2 x[a,3,b]
        let at = |a: usize, i: usize, b: usize| x[(a * 4 + i) * 5 + b];
        assert_eq!(y[2 * 5 + 3], at(1, 0, 3) + at(1, 2, 3));
        assert_eq!(y[3 * 5 + 3], at(1, 1, 3) + 2.0 * at(1, 3, 3));
        let y0 = mode_product_t(&x, &dims, 0, &RowMat::from_data(3, 1, vec![1.0, 1.0, 1.0]));
        assert_eq!(y0[7], at(0, 1, 2) + x[20 + 7] + x[40 + 7]);
    }
}
