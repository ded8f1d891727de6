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

use super::{truncated_svd, LinalgError, RowMat, Solver};
use faer::linalg::matmul::matmul;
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
        factors.push(leading_vectors(&unfold(x, dims, k), ranks[k], seed.wrapping_add(k as u64))?);
    }
    let mut fit = 0.0;
    let mut done = 0;
    for it in 0..iterations {
        for k in 0..dims.len() {
            let (y, yd) = project_except(x, dims, &factors, Some(k));
            factors[k] =
                leading_vectors(&unfold(&y, &yd, k), ranks[k], seed.wrapping_add((it * dims.len() + k) as u64))?;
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
