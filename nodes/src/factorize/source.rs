//! Factorizations of a BTF behind any [`BtfSource`], without a dense copy.
//!
//! * [`refactor_low_rank`]: the global factorization of a source that is
//!   already a low-rank product (a `Factorized` or `Dfmf` in a linear
//!   colour model) computed on its factors. Every decorrelated channel is
//!   `Z_e = A C_e^T` with the shared spatial factor `A = [S_0 .. S_s, 1]`
//!   (texels x K, K = sum k_s + 1) and an angular factor `C_e` (V L x K)
//!   that folds in the source's colour model, its cosine flag and the new
//!   colour transform. Centring subtracts a rank-one term; the thin SVD of
//!   `A' C_e^T` is that of the K x K core `R_A R_C^T` of the two factors'
//!   triangular parts, taken here through their Gram matrices. Exact up to
//!   f64 rounding, O((texels + directions) K^2) time, O((texels +
//!   directions) K) memory.
//! * [`source_errors`]: the dissertation's RMSE of a factorization against
//!   any source, reading both in texel chunks.

use super::{global_from_svd, FactorizeError, Factorized};
use crate::btf::{affine_map, LowRank};
use crate::decorrelate::{pca_from_sums, ColourModel, ColourTransform};
use crate::linalg::{sym_eigen, thin_svd, LinalgError, RowMat, Truncated};
use crate::BtfSource;
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use rayon::prelude::*;

/// Eigenvalues of a Gram matrix below this fraction of the largest are
/// dropped (singular values below about 3e-7 of the largest).
const GRAM_CUTOFF: f64 = 1e-13;

fn mul(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut out = Mat::zeros(a.nrows(), b.ncols());
    matmul(out.as_mut(), Accum::Replace, a, b, 1.0, Par::Seq);
    out
}

/// `R` with `G = R^T R` from the eigendecomposition `G = V L V^T`
/// (`R = L^1/2 V^T`), and `V L^-1/2` (maps the factor onto an orthonormal basis).
fn gram_root(g: MatRef<'_, f64>) -> Result<(Mat<f64>, Mat<f64>), LinalgError> {
    let (vals, vecs) = sym_eigen(g)?;
    let top = vals.first().copied().unwrap_or(0.0).max(0.0);
    let keep = vals.iter().take_while(|&&x| x > top * GRAM_CUTOFF && x > 0.0).count();
    let k = g.nrows();
    let r = Mat::from_fn(keep, k, |i, j| vals[i].sqrt() * vecs[(j, i)]);
    let inv = Mat::from_fn(k, keep, |i, j| vecs[(i, j)] / vals[j].sqrt());
    Ok((r, inv))
}

/// A low-rank source as `A` (texels x K: every stored component, then a
/// column of ones) and per output channel `B_c` (V L x K) with
/// `X_c = A B_c^T` in the output colour space, cosine flag included.
pub struct Product {
    pub a: Mat<f64>,
    pub b: Vec<Mat<f64>>,
}

impl Product {
    pub fn new(src: &dyn BtfSource, lr: &LowRank<'_>) -> Self {
        let (n, m, c, nl) = (src.texel_count(), src.angular_count(), src.channels(), src.lights().len());
        let ks: Vec<usize> = lr.channels.iter().map(|ch| ch.k).collect();
        let kk = ks.iter().sum::<usize>() + 1;
        // component i belongs to stored channel owner[i] at position i - offs[owner]
        let offs: Vec<usize> = ks.iter().scan(0, |o, &k| Some(std::mem::replace(o, *o + k))).collect();
        let owner: Vec<usize> = (0..kk - 1).map(|i| offs.iter().rposition(|&o| o <= i).unwrap_or(0)).collect();
        let a = Mat::from_fn(n, kk, |j, i| {
            if i == kk - 1 {
                1.0
            } else {
                let s = owner[i];
                lr.channels[s].spatial[j * ks[s] + i - offs[s]] as f64
            }
        });
        let b = (0..c)
            .map(|oc| {
                Mat::from_fn(m, kk, |r, i| {
                    let cos = lr.light_cos.as_ref().map_or(1.0, |cs| cs[r % nl] as f64);
                    let v = if i == kk - 1 {
                        let means: f64 = lr
                            .channels
                            .iter()
                            .enumerate()
                            .filter(|(_, ch)| !ch.mean.is_empty())
                            .map(|(s, ch)| lr.matrix[oc][s] * ch.mean[r] as f64)
                            .sum();
                        lr.offset[oc] + means
                    } else {
                        let s = owner[i];
                        lr.matrix[oc][s] * lr.channels[s].angular[r * ks[s] + i - offs[s]] as f64
                    };
                    v / cos
                })
            })
            .collect();
        Self { a, b }
    }

    /// Bytes [`Product::new`] and one [`Product::centred_svd`] hold.
    pub fn bytes(texels: usize, rows: usize, components: usize) -> u64 {
        ((texels + 3 * rows) * (components + 1) * 8) as u64
    }
}

/// `(left texels x r, s, right rows x r, column means)` of [`centred_svd`].
pub type CentredSvd = (Mat<f64>, Vec<f64>, Mat<f64>, Vec<f64>);

/// The thin SVD of the column-centred `A C^T`, truncated to `rank`
/// components above the f32 resolution: `(left texels x r, s, right rows x r,
/// column means)`. `gram` is `A^T A`.
pub fn centred_svd(
    a: MatRef<'_, f64>,
    gram: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    rank: usize,
) -> Result<CentredSvd, LinalgError> {
    let (n, kk, m) = (a.nrows(), a.ncols(), c.nrows());
    let abar: Vec<f64> = (0..kk).map(|i| (0..n).map(|j| a[(j, i)]).sum::<f64>() / n as f64).collect();
    // the centred spatial factor's Gram matrix: A'^T A' = A^T A - n abar abar^T
    let centred = Mat::from_fn(kk, kk, |i, k| gram[(i, k)] - n as f64 * abar[i] * abar[k]);
    let (ra, ra_inv) = gram_root(centred.as_ref())?;
    let mean: Vec<f64> = (0..m).map(|r| (0..kk).map(|i| abar[i] * c[(r, i)]).sum()).collect();
    let (rc, rc_inv) = gram_root(mul(c.transpose(), c).as_ref())?;
    let core = mul(ra.as_ref(), rc.transpose());
    let (u, s, w) = thin_svd(core.as_ref())?;
    let top = s.first().copied().unwrap_or(0.0);
    let r = s.iter().take(rank).take_while(|&&x| x > top * crate::linalg::RANK_CUTOFF && x > 0.0).count();
    // left vectors A' (V_A L^-1/2 U_r), right vectors C (V_C L^-1/2 W_r)
    let x = mul(ra_inv.as_ref(), u.as_ref().subcols(0, r));
    let shift: Vec<f64> = (0..r).map(|t| (0..kk).map(|i| abar[i] * x[(i, t)]).sum()).collect();
    let mut left = mul(a, x.as_ref());
    for j in 0..n {
        for t in 0..r {
            left[(j, t)] -= shift[t];
        }
    }
    let right = mul(c, mul(rc_inv.as_ref(), w.as_ref().subcols(0, r)).as_ref());
    Ok((left, s[..r].to_vec(), right, mean))
}

/// The rank-`rank` global factorization (plus mean) of `src`, which is the
/// low-rank product `lr`, in the colour model `model` (fitted on the
/// factors for PCA). `LogLumaChroma` is not linear: the caller streams instead.
pub fn refactor_low_rank(
    src: &dyn BtfSource,
    lr: &LowRank<'_>,
    model: ColourModel,
    rank: usize,
) -> Result<Factorized, FactorizeError> {
    let (n, m, c) = (src.texel_count(), src.angular_count(), src.channels());
    if model == ColourModel::LogLumaChroma {
        return Err(FactorizeError::Param {
            name: "colour",
            value: format!("{model:?}"),
            reason: "is not linear: a factorized input is re-factorized on its factors only in RGB, YUV or PCA",
        });
    }
    if model != ColourModel::Rgb && c != 3 {
        return Err(crate::decorrelate::DecorrelateError::NeedsRgb { model, channels: c }.into());
    }
    let Product { a, b } = Product::new(src, lr);
    let kk = a.ncols();
    let gram_a = mul(a.transpose(), a.as_ref());
    // the colour transform, fitted on the factors for PCA
    let mut transform = ColourTransform::identity(c);
    transform.model = model;
    if model == ColourModel::Pca {
        let a_sum: Vec<f64> = (0..kk).map(|i| (0..n).map(|j| a[(j, i)]).sum()).collect();
        let b_sum: Vec<Vec<f64>> =
            b.iter().map(|bc| (0..kk).map(|i| (0..m).map(|r| bc[(r, i)]).sum()).collect()).collect();
        let total = |x: usize| a_sum.iter().zip(&b_sum[x]).map(|(p, q)| p * q).sum::<f64>();
        // sum of X_x o X_y = sum((A^T A) o (B_x^T B_y))
        let cross = |x: usize, y: usize| {
            let g = mul(b[x].transpose(), b[y].as_ref());
            (0..kk).flat_map(|i| (0..kk).map(move |k| (i, k))).map(|(i, k)| gram_a[(i, k)] * g[(i, k)]).sum::<f64>()
        };
        let sums = [
            total(0),
            total(1),
            total(2),
            cross(0, 0),
            cross(0, 1),
            cross(0, 2),
            cross(1, 1),
            cross(1, 2),
            cross(2, 2),
        ];
        let (mean, matrix) = pca_from_sums(&sums, (n * m) as f64)?;
        transform.mean = mean;
        transform.matrix = matrix;
    }
    let (p, q) = affine_map(c, |x| {
        let mut px: Vec<f32> = x.iter().map(|v| *v as f32).collect();
        transform.forward(&mut px);
        x.iter_mut().zip(&px).for_each(|(o, v)| *o = *v as f64);
    });
    let mut chans = Vec::with_capacity(c);
    for e in 0..c {
        // Z_e = A C_e^T: the forward colour map folded into the angular factor
        let mut ce = Mat::from_fn(m, kk, |r, i| (0..c).map(|oc| p[e][oc] * b[oc][(r, i)]).sum::<f64>());
        for r in 0..m {
            ce[(r, kk - 1)] += q[e];
        }
        let (left, s, right, mean) = centred_svd(a.as_ref(), gram_a.as_ref(), ce.as_ref(), rank)?;
        let t = Truncated { u: RowMat::from_f64(left.as_ref()), s, w: RowMat::from_f64(right.as_ref()) };
        chans.push((t, mean));
    }
    let mut f =
        global_from_svd(src.width(), src.height(), src.views().clone(), src.lights().clone(), transform, &chans);
    f.method = format!("global factors rank={rank} (input components {kk})");
    Ok(f)
}

/// Squared errors per reflectance function of `f` against `original`, read
/// in fixed chunks of texels (thread-count independent), and the largest
/// |sample| of `original`: `(squares, peak)`.
pub fn source_squares(original: &dyn BtfSource, f: &Factorized) -> Result<(Vec<f64>, f64), crate::BtfError> {
    let (n, c, m) = (original.texel_count(), original.channels(), original.angular_count());
    let chunk = ((32usize << 20) / (8 * c * m).max(1)).clamp(1, n.max(1));
    let (mut a, mut b) = (vec![0f32; chunk * c * m], vec![0f32; chunk * c * m]);
    let mut sq = Vec::with_capacity(n * c);
    let mut peak = 0f32;
    for start in (0..n).step_by(chunk) {
        let count = chunk.min(n - start);
        let (a, b) = (&mut a[..count * c * m], &mut b[..count * c * m]);
        original.read_texels(start, count, a)?;
        f.read_texels(start, count, b)?;
        peak = a.iter().fold(peak, |p, x| p.max(x.abs()));
        let part: Vec<f64> = a
            .par_chunks(m)
            .zip(b.par_chunks(m))
            .map(|(x, y)| x.iter().zip(y).map(|(p, q)| (*p as f64 - *q as f64).powi(2)).sum())
            .collect();
        sq.extend(part);
    }
    Ok((sq, peak as f64))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decorrelate::decorrelate;
    use crate::factorize::{factorize, rmse, FactorizeParams, Method, Rank};
    use crate::formats::{read_dfmf_bytes, write_dfmf};
    use crate::linalg::Solver;

    fn exact(rank: usize) -> FactorizeParams {
        FactorizeParams { method: Method::Global { rank: Rank::Fixed(rank) }, solver: Solver::Exact, seed: 1 }
    }

    /// The factors path is the exact truncated SVD of the decoded BTF: the
    /// same error as the in-core exact SVD of a dense copy, in every linear
    /// colour model, for a `Factorized` and for a `Dfmf` (with the cosine flag).
    #[test]
    fn refactoring_on_the_factors_equals_the_in_core_fit_of_the_decode() {
        let b = crate::factorize::tests::synthetic(9, 8, 3, 5);
        let f0 = factorize(&decorrelate(&b, ColourModel::Yuv).unwrap(), &exact(7)).unwrap();
        let mut parts = crate::adapters::io::dfmf_parts(&f0).unwrap();
        parts.meta.cosine = true;
        let mut bytes = Vec::new();
        write_dfmf(&mut bytes, &parts).unwrap();
        let d = read_dfmf_bytes(&bytes).unwrap();
        for (src, name) in [(&f0 as &dyn BtfSource, "factorized"), (&d as &dyn BtfSource, "dfmf")] {
            let dense = crate::btf::densify(src, 1 << 28).unwrap();
            for model in [ColourModel::Rgb, ColourModel::Yuv, ColourModel::Pca] {
                let lr = src.low_rank().unwrap();
                let fast = refactor_low_rank(src, &lr, model, 3).unwrap();
                let slow = factorize(&decorrelate(&dense, model).unwrap(), &exact(3)).unwrap();
                let (ef, rf) = rmse(&dense, &fast);
                let (es, rs) = rmse(&dense, &slow);
                assert!(
                    (ef - es).abs() <= 2e-3 * es && (rf - rs).abs() <= 2e-3 * rs,
                    "{name} {model:?}: {ef} {rf} vs {es} {rs}"
                );
                assert!(fast.method.contains("factors"), "{}", fast.method);
            }
        }
    }
}
