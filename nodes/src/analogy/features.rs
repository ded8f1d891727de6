//! Feature images for BTF analogies (dissertation sections 8.1 and 8.2):
//! the dimensionality-reduction heuristics that make a BTF small enough for
//! the appearance space (PCA of the texel reflectance vectors, frontal-view
//! images, a greedy choice of representative images), and the derived
//! features of a height map (normals and occlusion) that make the
//! neighbourhood search respect shading.

use super::pca::pca_rows;
use super::{check_image, AnalogyError};
use crate::btf::{Btf, BtfSource};
use crate::image::Image;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Which reduction [`btf_features`] applies.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum BtfFeatureMethod {
    /// PCA of each texel's reflectance functions in all channels (C V L
    /// values); keeps `components` (the dissertation keeps 64).
    Pca { components: usize },
    /// The images of the view nearest the surface normal under every light,
    /// PCA-reduced to `components` when there are more channels than that.
    Frontal { components: usize },
    /// `images` images chosen greedily: each next one is the image (all
    /// colour channels) worst explained by the span of those chosen so far.
    Greedy { images: usize },
}

impl Default for BtfFeatureMethod {
    fn default() -> Self {
        Self::Pca { components: 64 }
    }
}

fn check_btf(btf: &Btf) -> Result<(), AnalogyError> {
    btf.check_finite()?;
    Ok(())
}

fn count_param(name: &'static str, value: usize) -> Result<(), AnalogyError> {
    if !(1..=1024).contains(&value) {
        return Err(AnalogyError::Param { name, value: value as f64, range: "1..=1024" });
    }
    Ok(())
}

/// A multi-channel feature image of the BTF (its texels, its size): the
/// filtered source A' of the analogy before its appearance space.
pub fn btf_features(btf: &Btf, method: &BtfFeatureMethod, seed: u64) -> Result<Image, AnalogyError> {
    check_btf(btf)?;
    let (n, c, a, nl) = (btf.texels(), btf.channels(), btf.angular(), btf.lights().len());
    let scores = |d: usize, k: usize, fill: &(dyn Fn(usize, &mut [f64]) + Sync)| -> Result<Image, AnalogyError> {
        let pca = pca_rows(n, d, k, seed, fill)?;
        let kk = pca.components();
        let mut data = vec![0.0f32; n * kk];
        data.par_chunks_mut(kk).enumerate().for_each(|(j, out)| {
            let mut row = vec![0.0; d];
            let mut s = vec![0.0; kk];
            fill(j, &mut row);
            pca.project(&row, &mut s);
            for (o, v) in out.iter_mut().zip(&s) {
                *o = *v as f32;
            }
        });
        let names: Vec<String> = (0..kk).map(|i| format!("p{i}")).collect();
        Ok(Image::from_data(btf.width(), btf.height(), kk, data).with_names(names))
    };
    match *method {
        BtfFeatureMethod::Pca { components } => {
            count_param("components", components)?;
            scores(c * a, components, &|j, row: &mut [f64]| {
                for ch in 0..c {
                    for (o, v) in row[ch * a..(ch + 1) * a].iter_mut().zip(btf.reflectance(ch, j)) {
                        *o = *v as f64;
                    }
                }
            })
        }
        BtfFeatureMethod::Frontal { components } => {
            count_param("components", components)?;
            let v0 = btf.views().nearest([0.0, 0.0, 1.0]);
            let fill = |j: usize, row: &mut [f64]| {
                for ch in 0..c {
                    let r = &btf.reflectance(ch, j)[v0 * nl..(v0 + 1) * nl];
                    for (o, v) in row[ch * nl..(ch + 1) * nl].iter_mut().zip(r) {
                        *o = *v as f64;
                    }
                }
            };
            if c * nl <= components {
                let mut data = vec![0.0f32; n * c * nl];
                let mut row = vec![0.0; c * nl];
                for j in 0..n {
                    fill(j, &mut row);
                    for (o, v) in data[j * c * nl..(j + 1) * c * nl].iter_mut().zip(&row) {
                        *o = *v as f32;
                    }
                }
                let names: Vec<String> =
                    (0..c).flat_map(|ch| (0..nl).map(move |l| format!("v{v0}l{l}c{ch}"))).collect();
                Ok(Image::from_data(btf.width(), btf.height(), c * nl, data).with_names(names))
            } else {
                scores(c * nl, components, &fill)
            }
        }
        BtfFeatureMethod::Greedy { images } => {
            count_param("images", images)?;
            let chosen = greedy_images(btf, images);
            let mut data = Vec::with_capacity(n * chosen.len() * c);
            for j in 0..n {
                for &r in &chosen {
                    for ch in 0..c {
                        data.push(btf.reflectance(ch, j)[r]);
                    }
                }
            }
            let names: Vec<String> =
                chosen.iter().flat_map(|&r| (0..c).map(move |ch| format!("v{}l{}c{ch}", r / nl, r % nl))).collect();
            Ok(Image::from_data(btf.width(), btf.height(), chosen.len() * c, data).with_names(names))
        }
    }
}

/// [`btf_features`] of any source. A low-rank source (a global
/// factorization, a DFMF) takes `Pca` and `Frontal` on its factors: the
/// PCA of the texel rows `[X_0 .. X_C]` is the SVD of `A [B_0; ..; B_C]^T`
/// ([`crate::factorize::centred_svd`]), its scores the left vectors times the
/// singular values: O((texels + C V L) K^2), no sample decoded. Signs of
/// the components may differ from the dense path's (distances, and so
/// analogies, do not see them). `None` when the source is not low-rank,
/// the method is `Greedy` or the factors would exceed `budget`: then the
/// caller densifies.
pub fn btf_features_factors(
    src: &dyn BtfSource,
    method: &BtfFeatureMethod,
    budget: u64,
) -> Option<Result<Image, AnalogyError>> {
    let (n, c, m, nl) = (src.texel_count(), src.channels(), src.angular_count(), src.lights().len());
    if let (Some(lr), BtfFeatureMethod::Pca { components } | BtfFeatureMethod::Frontal { components }) =
        (src.low_rank(), method)
    {
        if let Err(e) = count_param("components", *components) {
            return Some(Err(e));
        }
        let rows: Vec<usize> = match method {
            BtfFeatureMethod::Pca { .. } => (0..c * m).collect(),
            _ => {
                let v0 = src.views().nearest([0.0, 0.0, 1.0]);
                (0..c).flat_map(|ch| (0..nl).map(move |l| ch * m + v0 * nl + l)).collect()
            }
        };
        let frontal_raw = matches!(method, BtfFeatureMethod::Frontal { .. }) && rows.len() <= *components;
        let kk = lr.channels.iter().map(|ch| ch.k).sum::<usize>() + 1;
        if !frontal_raw && crate::factorize::Product::bytes(n, rows.len(), kk) <= budget {
            let p = crate::factorize::Product::new(src, &lr);
            let cm = faer::Mat::from_fn(rows.len(), kk, |i, k| p.b[rows[i] / m][(rows[i] % m, k)]);
            let mut gram = faer::Mat::<f64>::zeros(kk, kk);
            faer::linalg::matmul::matmul(
                gram.as_mut(),
                faer::Accum::Replace,
                p.a.transpose(),
                p.a.as_ref(),
                1.0,
                faer::Par::Seq,
            );
            let svd = crate::factorize::centred_svd(p.a.as_ref(), gram.as_ref(), cm.as_ref(), *components);
            let Ok((left, s, _, _)) = svd else {
                return Some(Err(AnalogyError::NoConvergence { what: "feature PCA on the factors" }));
            };
            let kk = s.len();
            let mut data = vec![0f32; n * kk];
            for (j, row) in data.chunks_mut(kk.max(1)).enumerate() {
                for (t, o) in row.iter_mut().enumerate() {
                    *o = (left[(j, t)] * s[t]) as f32;
                }
            }
            let names: Vec<String> = (0..kk).map(|i| format!("p{i}")).collect();
            return Some(Ok(Image::from_data(src.width(), src.height(), kk, data).with_names(names)));
        }
    }
    None
}

/// Texels per parallel work item of the greedy selection (fixed, so sums are reproducible).
const GREEDY_CHUNK: usize = 1024;

/// Column indices (v L + l) of greedily chosen images. The image vector of
/// column r is (x[c][j][r] - mean_c,r) over texels j and channels c; its
/// residual energy after projecting out the chosen ones is
/// |x_r|^2 - sum_b (x_r . b)^2 over the orthonormal basis b built so far.
fn greedy_images(btf: &Btf, count: usize) -> Vec<usize> {
    let (n, c, a) = (btf.texels(), btf.channels(), btf.angular());
    let count = count.min(a);
    // Sums over texels of per-chunk partials, combined in chunk order.
    let reduce = |f: &(dyn Fn(usize, usize, &mut [f64]) + Sync)| -> Vec<f64> {
        let parts: Vec<Vec<f64>> = (0..n.div_ceil(GREEDY_CHUNK))
            .into_par_iter()
            .map(|k| {
                let mut acc = vec![0.0; c * a];
                for j in k * GREEDY_CHUNK..((k + 1) * GREEDY_CHUNK).min(n) {
                    for ch in 0..c {
                        f(ch, j, &mut acc[ch * a..(ch + 1) * a]);
                    }
                }
                acc
            })
            .collect();
        let mut total = vec![0.0; c * a];
        for p in parts {
            for (t, v) in total.iter_mut().zip(p) {
                *t += v;
            }
        }
        total
    };
    let sums = reduce(&|ch, j, acc| {
        for (s, v) in acc.iter_mut().zip(btf.reflectance(ch, j)) {
            *s += *v as f64;
        }
    });
    let mean: Vec<f64> = sums.iter().map(|s| s / n as f64).collect();
    let sq = reduce(&|ch, j, acc| {
        for ((s, v), m) in acc.iter_mut().zip(btf.reflectance(ch, j)).zip(&mean[ch * a..(ch + 1) * a]) {
            *s += (*v as f64 - m).powi(2);
        }
    });
    let mut energy: Vec<f64> = (0..a).map(|r| (0..c).map(|ch| sq[ch * a + r]).sum()).collect();
    // Residuals below this are f32 rounding of an image already in the span.
    let floor = 1e-10 * energy.iter().copied().fold(0.0, f64::max);
    // Orthonormal basis vectors over (texel, channel), texel-major.
    let mut basis: Vec<Vec<f64>> = Vec::new();
    let mut chosen = Vec::new();
    for _ in 0..count {
        let r = (0..a)
            .filter(|r| !chosen.contains(r))
            .fold(None, |best: Option<usize>, r| match best {
                Some(b) if energy[b] >= energy[r] => Some(b),
                _ => Some(r),
            })
            .unwrap();
        chosen.push(r);
        // New basis vector: image r minus its projection on the basis.
        let mut u: Vec<f64> =
            (0..n * c).map(|i| btf.reflectance(i % c, i / c)[r] as f64 - mean[(i % c) * a + r]).collect();
        for b in &basis {
            let dot: f64 = u.iter().zip(b).map(|(x, y)| x * y).sum();
            for (x, y) in u.iter_mut().zip(b) {
                *x -= dot * y;
            }
        }
        let norm = u.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm * norm <= floor {
            chosen.pop();
            break;
        }
        u.iter_mut().for_each(|x| *x /= norm);
        // Dots of every image with u: sum over texels and channels.
        let dots = reduce(&|ch, j, acc| {
            let w = u[j * c + ch];
            for ((s, v), m) in acc.iter_mut().zip(btf.reflectance(ch, j)).zip(&mean[ch * a..(ch + 1) * a]) {
                *s += w * (*v as f64 - m);
            }
        });
        for (r2, e) in energy.iter_mut().enumerate() {
            let d: f64 = (0..c).map(|ch| dots[ch * a + r2]).sum();
            *e -= d * d;
        }
        basis.push(u);
    }
    chosen
}

/// Height-map features (section 8.2.2): the height, its normal (triangle
/// normals averaged, here central differences, equivalent on a regular grid)
/// and an ambient occlusion from the horizon angles in 8 directions up to
/// 8 texels. `height_scale` is the height of one unit of the map in texels.
/// Channels: height, nx, ny, nz, occlusion (0 = open, 1 = closed).
pub fn height_features(height: &Image, height_scale: f32) -> Result<Image, AnalogyError> {
    check_image(height, "height map")?;
    if height.channels() != 1 {
        return Err(AnalogyError::Channels { what: "height map", want: 1, got: height.channels() });
    }
    if !height_scale.is_finite() {
        return Err(AnalogyError::Param { name: "height_scale", value: height_scale as f64, range: "finite" });
    }
    let (w, h) = (height.width(), height.height());
    let at = |x: isize, y: isize| height.data()[super::synthesis_clamp(x, y, w, h)] * height_scale;
    const DIRS: [(isize, isize); 8] = [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)];
    let data: Vec<f32> = (0..w * h)
        .into_par_iter()
        .flat_map_iter(|j| {
            let (x, y) = ((j % w) as isize, (j / w) as isize);
            let hx = (at(x + 1, y) - at(x - 1, y)) / 2.0;
            let hy = (at(x, y + 1) - at(x, y - 1)) / 2.0;
            let inv = 1.0 / (hx * hx + hy * hy + 1.0).sqrt();
            let h0 = at(x, y);
            let mut occ = 0.0f32;
            for &(dx, dy) in &DIRS {
                let len = ((dx * dx + dy * dy) as f32).sqrt();
                let mut horizon = 0.0f32;
                for t in 1..=8isize {
                    let slope = (at(x + t * dx, y + t * dy) - h0) / (t as f32 * len);
                    horizon = horizon.max(slope);
                }
                occ += horizon.atan().sin();
            }
            [height.data()[j], -hx * inv, -hy * inv, inv, occ / 8.0].into_iter()
        })
        .collect();
    Ok(Image::from_data(w, h, 5, data).with_names(["height", "nx", "ny", "nz", "occlusion"]))
}
