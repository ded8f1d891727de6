//! Appearance space (Lefebvre and Hoppe 2006; dissertation section 8.1): PCA
//! of the per-texel neighbourhood vectors of a multi-channel image. Each
//! texel of the result carries the first `k` PCA weights of its whole
//! neighbourhood, so tiny neighbourhoods (radius 1) suffice in the synthesis
//! and many-channel data (BTF features) costs no more than a few channels.

use super::pca::{pca_rows, Pca};
use super::{check_image, AnalogyError};
use crate::image::Image;
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// How an appearance space is built.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AppearanceParams {
    /// Neighbourhood radius r: (2r+1)^2 texels. Default: 3 (7x7, as in ch. 8). Range 0..=8.
    pub radius: usize,
    /// Kept PCA components k (channels of the result). Default: 12. Range 1..=64.
    pub components: usize,
    /// Weight neighbours by a Gaussian of sigma = r/2 + 0.5 texels (Lefebvre-Hoppe). Default: true.
    pub gaussian: bool,
    /// At most this many texels (an even stride) estimate the PCA. Default: 16384.
    pub max_samples: usize,
    /// Seed of the randomized PCA (used when the neighbourhood dimension exceeds 1024). Default: 0.
    pub seed: u64,
}

impl Default for AppearanceParams {
    fn default() -> Self {
        Self { radius: 3, components: 12, gaussian: true, max_samples: 16384, seed: 0 }
    }
}

impl AppearanceParams {
    pub fn validate(&self) -> Result<(), AnalogyError> {
        if self.radius > 8 {
            return Err(AnalogyError::Param { name: "radius", value: self.radius as f64, range: "0..=8" });
        }
        if !(1..=64).contains(&self.components) {
            return Err(AnalogyError::Param { name: "components", value: self.components as f64, range: "1..=64" });
        }
        if self.max_samples == 0 {
            return Err(AnalogyError::Param { name: "max_samples", value: 0.0, range: ">= 1" });
        }
        Ok(())
    }
}

/// The projection onto an appearance space: apply it to the image it was
/// built from or to any other image with the same channel count.
#[derive(Clone, Debug, PartialEq)]
pub struct AppearanceProjection {
    pub radius: usize,
    /// Channels of the images it projects.
    pub channels: usize,
    /// Per neighbourhood offset (row-major over dy, dx) weight.
    pub weights: Vec<f64>,
    pub pca: Pca,
    /// Scores are multiplied by this so the source's mean squared appearance
    /// vector norm is 1 (makes weights between spaces meaningful).
    pub scale: f64,
}

fn offset_weights(radius: usize, gaussian: bool) -> Vec<f64> {
    let r = radius as isize;
    let sigma = radius as f64 / 2.0 + 0.5;
    let mut w = Vec::new();
    for dy in -r..=r {
        for dx in -r..=r {
            w.push(if gaussian { (-((dx * dx + dy * dy) as f64) / (2.0 * sigma * sigma)).exp() } else { 1.0 });
        }
    }
    w
}

/// Neighbourhood vector of texel `j` (clamped at the borders).
fn neighbourhood(img: &Image, radius: usize, weights: &[f64], j: usize, out: &mut [f64]) {
    let (w, h, c) = (img.width() as isize, img.height() as isize, img.channels());
    let (x, y) = ((j % img.width()) as isize, (j / img.width()) as isize);
    let r = radius as isize;
    let data = img.data();
    let mut k = 0;
    let mut o = 0;
    for dy in -r..=r {
        let yy = (y + dy).clamp(0, h - 1);
        for dx in -r..=r {
            let xx = (x + dx).clamp(0, w - 1);
            let p = ((yy * w + xx) as usize) * c;
            let wt = weights[o];
            for ch in 0..c {
                out[k] = wt * data[p + ch] as f64;
                k += 1;
            }
            o += 1;
        }
    }
}

/// The appearance-space image of `img` and its projection. Output channels
/// are named `a0..`, ordered by decreasing variance; `k = min(components,
/// neighbourhood dimension)`.
pub fn appearance_space(img: &Image, p: &AppearanceParams) -> Result<(Image, AppearanceProjection), AnalogyError> {
    p.validate()?;
    check_image(img, "appearance-space input")?;
    let weights = offset_weights(p.radius, p.gaussian);
    let d = weights.len() * img.channels();
    let n = img.width() * img.height();
    let m = n.min(p.max_samples);
    let pca = pca_rows(m, d, p.components, p.seed, |i, row| {
        let j = ((i as u128 * n as u128) / m as u128) as usize;
        neighbourhood(img, p.radius, &weights, j, row);
    })?;
    let total: f64 = pca.variances.iter().sum();
    let scale = if total > 1e-30 { 1.0 / total.sqrt() } else { 1.0 };
    let proj = AppearanceProjection { radius: p.radius, channels: img.channels(), weights, pca, scale };
    let out = proj.project(img)?;
    Ok((out, proj))
}

impl AppearanceProjection {
    pub fn components(&self) -> usize {
        self.pca.components()
    }

    /// Projects `img` (same channel count as the source) onto this space.
    pub fn project(&self, img: &Image) -> Result<Image, AnalogyError> {
        check_image(img, "image to project")?;
        if img.channels() != self.channels {
            return Err(AnalogyError::Channels { what: "image to project", want: self.channels, got: img.channels() });
        }
        let (n, d, k) = (img.width() * img.height(), self.pca.dim, self.components());
        // basis^T scaled, d x k.
        let bt = Mat::<f64>::from_fn(d, k, |i, c| self.pca.basis[c * d + i] * self.scale);
        let offs: Vec<f64> = (0..k).map(|c| -(0..d).map(|i| self.pca.mean[i] * bt[(i, c)]).sum::<f64>()).collect();
        const B: usize = 256;
        let blocks: Vec<Vec<f32>> = (0..n.div_ceil(B))
            .into_par_iter()
            .map(|b| {
                let start = b * B;
                let rows = B.min(n - start);
                let mut x = Mat::<f64>::zeros(rows, d);
                let mut row = vec![0.0; d];
                for i in 0..rows {
                    neighbourhood(img, self.radius, &self.weights, start + i, &mut row);
                    for (jj, &v) in row.iter().enumerate() {
                        x[(i, jj)] = v;
                    }
                }
                let mut y = Mat::<f64>::zeros(rows, k);
                matmul(y.as_mut(), Accum::Replace, x.as_ref(), bt.as_ref(), 1.0, Par::Seq);
                let mut out = Vec::with_capacity(rows * k);
                for i in 0..rows {
                    for (c, o) in offs.iter().enumerate() {
                        out.push((y[(i, c)] + o) as f32);
                    }
                }
                out
            })
            .collect();
        let data: Vec<f32> = blocks.concat();
        let names: Vec<String> = (0..k).map(|c| format!("a{c}")).collect();
        Ok(Image::from_data(img.width(), img.height(), k, data).with_names(names))
    }
}
