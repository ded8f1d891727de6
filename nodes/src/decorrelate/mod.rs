//! Colour decorrelation before factorization (dissertation §4.3): an RGB BTF
//! is mapped to channels that are nearly uncorrelated, so each can be
//! factorized on its own with most energy in the first channel. The inverse
//! map travels with the result and is applied on decode.
//!
//! Model codes follow btflib's numbering of the Bonn DFMF colour models
//! (/work/shared/formats/bonn-btf.md §4.3) so a global factorization can be
//! exported as DFMF: 0 RGB, 1 YUV, 3 PCA, 11 Ylog U/Y V/Y.
#![allow(clippy::needless_range_loop)] // index arithmetic over several arrays at once

use crate::linalg::{sym_eigen, LinalgError};
use crate::{Btf, BtfError};
use faer::Mat;
use rayon::prelude::*;

/// btflib's epsilon for the logarithmic models.
pub const LOG_EPSILON: f32 = 1e-5;

/// Which colour transform to apply.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ColourModel {
    /// Identity (any channel count). DFMF code 0.
    Rgb,
    /// Analog YUV with btflib's constants (the YCbCr family without offsets). DFMF code 1.
    Yuv,
    /// Per-BTF PCA: the affine map fitted to all RGB triples, rows of the
    /// stored matrix are the principal axes. DFMF code 3.
    Pca,
    /// Log luminance plus luminance-normalised chroma: d0 = ln(Y + eps),
    /// d1 = U / (Y + eps), d2 = V / (Y + eps). DFMF code 11 (btflib's formula).
    LogLumaChroma,
}

impl ColourModel {
    /// btflib's colour model number.
    pub fn dfmf_code(self) -> i32 {
        match self {
            ColourModel::Rgb => 0,
            ColourModel::Yuv => 1,
            ColourModel::Pca => 3,
            ColourModel::LogLumaChroma => 11,
        }
    }
}

/// btflib's YUV -> RGB matrix, `rgb = YUV2RGB * yuv`.
const YUV2RGB: [[f64; 3]; 3] = [[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]];

fn inverse3(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let (a, b) = ((j + 1) % 3, (j + 2) % 3);
            let (c, d) = ((i + 1) % 3, (i + 2) % 3);
            r[i][j] = (m[a][c] * m[b][d] - m[a][d] * m[b][c]) / det;
        }
    }
    r
}

/// A fitted colour transform and its inverse (see [`ColourTransform::inverse`]).
/// For PCA, `d_i = sum_j (rgb_j - mean_j) M[i][j]` and the inverse is
/// DFMF's `rgb_j = sum_i d_i M[i][j] + mean_j`; other models ignore `matrix`
/// and `mean` (stored as identity and zero, as btflib writes them).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ColourTransform {
    pub model: ColourModel,
    pub matrix: [[f32; 3]; 3],
    pub mean: [f32; 3],
    pub channels: usize,
}

impl ColourTransform {
    pub fn identity(channels: usize) -> Self {
        Self { model: ColourModel::Rgb, matrix: IDENTITY, mean: [0.0; 3], channels }
    }

    /// Forward map of one colour, in place.
    pub fn forward(&self, c: &mut [f32]) {
        match self.model {
            ColourModel::Rgb => {}
            ColourModel::Pca => {
                let x = [c[0] - self.mean[0], c[1] - self.mean[1], c[2] - self.mean[2]];
                for (i, o) in c.iter_mut().enumerate().take(3) {
                    *o = (0..3).map(|j| x[j] as f64 * self.matrix[i][j] as f64).sum::<f64>() as f32;
                }
            }
            ColourModel::Yuv => yuv_forward(c),
            ColourModel::LogLumaChroma => {
                yuv_forward(c);
                let y = c[0].max(0.0) + LOG_EPSILON;
                c[0] = y.ln();
                c[1] /= y;
                c[2] /= y;
            }
        }
    }

    /// Inverse map of one colour, in place: what decode applies.
    pub fn inverse(&self, c: &mut [f32]) {
        match self.model {
            ColourModel::Rgb => {}
            ColourModel::Pca => {
                let d = [c[0], c[1], c[2]];
                for (j, o) in c.iter_mut().enumerate().take(3) {
                    *o = (0..3).map(|i| d[i] * self.matrix[i][j]).sum::<f32>() + self.mean[j];
                }
            }
            ColourModel::Yuv => yuv_inverse(c),
            ColourModel::LogLumaChroma => {
                let y = c[0].exp();
                c[0] = y - LOG_EPSILON;
                c[1] *= y;
                c[2] *= y;
                yuv_inverse(c);
            }
        }
    }
}

const IDENTITY: [[f32; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

fn yuv_forward(c: &mut [f32]) {
    let inv = inverse3(&YUV2RGB);
    let x = [c[0] as f64, c[1] as f64, c[2] as f64];
    for (i, o) in c.iter_mut().enumerate().take(3) {
        *o = (0..3).map(|j| inv[i][j] * x[j]).sum::<f64>() as f32;
    }
}

fn yuv_inverse(c: &mut [f32]) {
    let x = [c[0], c[1], c[2]];
    for (i, o) in c.iter_mut().enumerate().take(3) {
        *o = (0..3).map(|j| YUV2RGB[i][j] as f32 * x[j]).sum();
    }
}

/// Problems decorrelating a BTF.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DecorrelateError {
    #[error("colour model {model:?} needs 3 channels, the BTF has {channels}")]
    NeedsRgb { model: ColourModel, channels: usize },
    #[error(transparent)]
    Btf(#[from] BtfError),
    #[error(transparent)]
    Linalg(#[from] LinalgError),
}

/// A decorrelated BTF, its transform, and the energy share of each channel
/// (sum of squared deviations from the channel mean over all samples,
/// divided by the total; sums to 1 unless the BTF is constant).
#[derive(Clone, Debug)]
pub struct Decorrelated {
    pub btf: Btf,
    pub transform: ColourTransform,
    pub energy: Vec<f64>,
}

/// Fits (for PCA) and applies a colour transform to every sample.
/// The output keeps the input's shape; NaN/Inf input is refused with its location.
pub fn decorrelate(btf: &Btf, model: ColourModel) -> Result<Decorrelated, DecorrelateError> {
    btf.check_finite()?;
    let ch = btf.channels();
    if model != ColourModel::Rgb && ch != 3 {
        return Err(DecorrelateError::NeedsRgb { model, channels: ch });
    }
    let mut transform = ColourTransform::identity(ch);
    transform.model = model;
    if model == ColourModel::Pca {
        let (mean, matrix) = fit_pca(btf)?;
        transform.mean = mean;
        transform.matrix = matrix;
    }
    let mut out = btf.clone();
    if model != ColourModel::Rgb {
        let plane = btf.texels() * btf.angular();
        let data = out.data_mut();
        let (c0, rest) = data.split_at_mut(plane);
        let (c1, c2) = rest.split_at_mut(plane);
        c0.par_chunks_mut(4096).zip(c1.par_chunks_mut(4096)).zip(c2.par_chunks_mut(4096)).for_each(|((a, b), c)| {
            for i in 0..a.len() {
                let mut v = [a[i], b[i], c[i]];
                transform.forward(&mut v);
                a[i] = v[0];
                b[i] = v[1];
                c[i] = v[2];
            }
        });
    }
    let energy = channel_energy(&out);
    Ok(Decorrelated { btf: out, transform, energy })
}

/// Share of each channel in the total variance.
pub fn channel_energy(btf: &Btf) -> Vec<f64> {
    let e: Vec<f64> = (0..btf.channels())
        .map(|c| {
            let x = btf.channel(c);
            let mean = x.iter().map(|v| *v as f64).sum::<f64>() / x.len().max(1) as f64;
            x.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>()
        })
        .collect();
    let total: f64 = e.iter().sum();
    if total > 0.0 {
        e.iter().map(|v| v / total).collect()
    } else {
        vec![0.0; e.len()]
    }
}

/// Mean and principal axes (rows, by decreasing variance) of all RGB triples.
fn fit_pca(btf: &Btf) -> Result<([f32; 3], [[f32; 3]; 3]), LinalgError> {
    let (r, g, b) = (btf.channel(0), btf.channel(1), btf.channel(2));
    let n = r.len() as f64;
    // Fixed chunks, combined in order: thread-count independent.
    let sums: Vec<[f64; 9]> = (0..r.len().div_ceil(65536))
        .into_par_iter()
        .map(|k| {
            let mut s = [0f64; 9];
            for i in k * 65536..((k + 1) * 65536).min(r.len()) {
                let x = [r[i] as f64, g[i] as f64, b[i] as f64];
                s[0] += x[0];
                s[1] += x[1];
                s[2] += x[2];
                s[3] += x[0] * x[0];
                s[4] += x[0] * x[1];
                s[5] += x[0] * x[2];
                s[6] += x[1] * x[1];
                s[7] += x[1] * x[2];
                s[8] += x[2] * x[2];
            }
            s
        })
        .collect();
    let mut s = [0f64; 9];
    for part in &sums {
        for (a, b) in s.iter_mut().zip(part) {
            *a += b;
        }
    }
    pca_from_sums(&s, n)
}

/// Mean and principal axes from the sums of x, y, z and of their products
/// (`[x, y, z, xx, xy, xz, yy, yz, zz]`) over `n` RGB triples.
pub fn pca_from_sums(s: &[f64; 9], n: f64) -> Result<([f32; 3], [[f32; 3]; 3]), LinalgError> {
    let mean = [s[0] / n, s[1] / n, s[2] / n];
    let cov = |a: usize, b: usize, idx: usize| s[idx] / n - mean[a] * mean[b];
    let c = [
        [cov(0, 0, 3), cov(0, 1, 4), cov(0, 2, 5)],
        [cov(0, 1, 4), cov(1, 1, 6), cov(1, 2, 7)],
        [cov(0, 2, 5), cov(1, 2, 7), cov(2, 2, 8)],
    ];
    let (_, vecs) = sym_eigen(Mat::from_fn(3, 3, |i, j| c[i][j]).as_ref())?;
    let mut m = [[0f32; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        // Sign convention: the largest component of each axis is positive.
        let col: Vec<f64> = (0..3).map(|j| vecs[(j, i)]).collect();
        let big = col.iter().copied().fold(0.0f64, |a, b| if b.abs() > a.abs() { b } else { a });
        let sign = if big < 0.0 { -1.0 } else { 1.0 };
        for j in 0..3 {
            row[j] = (sign * col[j]) as f32;
        }
    }
    Ok(([mean[0] as f32, mean[1] as f32, mean[2] as f32], m))
}

/// The transform of `model` for a BTF behind any source: PCA sums over
/// fixed texel chunks (one pass, f64, thread-count independent), other
/// models need no pass. Refuses NaN/Inf samples with their location.
pub fn fit_transform(src: &dyn crate::BtfSource, model: ColourModel) -> Result<ColourTransform, DecorrelateError> {
    let ch = src.channels();
    if model != ColourModel::Rgb && ch != 3 {
        return Err(DecorrelateError::NeedsRgb { model, channels: ch });
    }
    let mut transform = ColourTransform::identity(ch);
    transform.model = model;
    if model != ColourModel::Pca {
        return Ok(transform);
    }
    let (n, m) = (src.texel_count(), src.angular_count());
    let chunk = ((16usize << 20) / (12 * m).max(1)).clamp(1, n.max(1));
    let mut buf = vec![0f32; chunk * 3 * m];
    let mut s = [0f64; 9];
    for start in (0..n).step_by(chunk) {
        let count = chunk.min(n - start);
        src.read_texels(start, count, &mut buf[..count * 3 * m])?;
        let (w, nl) = (src.width(), src.lights().len());
        let part: Vec<[f64; 9]> = buf[..count * 3 * m]
            .par_chunks(3 * m)
            .enumerate()
            .map(|(t, row)| {
                let mut p = [0f64; 9];
                for r in 0..m {
                    let x = [row[r] as f64, row[m + r] as f64, row[2 * m + r] as f64];
                    if let Some(channel) = x.iter().position(|v| !v.is_finite()) {
                        let j = start + t;
                        return Err(BtfError::NonFinite { channel, x: j % w, y: j / w, view: r / nl, light: r % nl });
                    }
                    p[0] += x[0];
                    p[1] += x[1];
                    p[2] += x[2];
                    p[3] += x[0] * x[0];
                    p[4] += x[0] * x[1];
                    p[5] += x[0] * x[2];
                    p[6] += x[1] * x[1];
                    p[7] += x[1] * x[2];
                    p[8] += x[2] * x[2];
                }
                Ok(p)
            })
            .collect::<Result<_, _>>()?;
        for p in &part {
            for (a, b) in s.iter_mut().zip(p) {
                *a += b;
            }
        }
    }
    let (mean, matrix) = pca_from_sums(&s, (n * m) as f64)?;
    transform.mean = mean;
    transform.matrix = matrix;
    Ok(transform)
}

/// A source seen through a colour transform's forward map (what the
/// streaming factorization reads): each read reads the inner texel chunk.
pub struct Transformed<'a> {
    pub inner: &'a dyn crate::BtfSource,
    pub transform: &'a ColourTransform,
}

impl crate::BtfSource for Transformed<'_> {
    fn width(&self) -> usize {
        self.inner.width()
    }
    fn height(&self) -> usize {
        self.inner.height()
    }
    fn channels(&self) -> usize {
        self.inner.channels()
    }
    fn views(&self) -> &crate::Sampling {
        self.inner.views()
    }
    fn lights(&self) -> &crate::Sampling {
        self.inner.lights()
    }
    fn decode(&self, v: usize, l: usize, x: usize, y: usize, out: &mut [f32]) {
        self.inner.decode(v, l, x, y, out);
        self.transform.forward(out);
    }
    fn decode_image(&self, v: usize, l: usize, out: &mut [f32]) {
        self.inner.decode_image(v, l, out);
        out.chunks_exact_mut(self.channels()).for_each(|px| self.transform.forward(px));
    }
    fn storage(&self) -> crate::btf::Storage {
        self.inner.storage()
    }
    fn read_texels(&self, start: usize, count: usize, out: &mut [f32]) -> Result<(), BtfError> {
        self.inner.read_texels(start, count, out)?;
        let (c, m) = (self.channels(), self.angular_count());
        if self.transform.model == ColourModel::Rgb {
            return Ok(());
        }
        out[..count * c * m].par_chunks_mut(c * m).for_each(|row| {
            let mut px = vec![0f32; c];
            for r in 0..m {
                for ch in 0..c {
                    px[ch] = row[ch * m + r];
                }
                self.transform.forward(&mut px);
                for ch in 0..c {
                    row[ch * m + r] = px[ch];
                }
            }
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::Sampling;

    fn correlated() -> Btf {
        let mut b = Btf::zeros(4, 3, 3, Sampling::rings(1, 30.0), Sampling::rings(1, 30.0), 1 << 24).unwrap();
        let mut r = Rng::new(2);
        let n = b.texels() * b.angular();
        for i in 0..n {
            let lum = 0.05 + r.f64() as f32;
            let d = b.data_mut();
            d[i] = 0.9 * lum + 0.01 * r.normal() as f32;
            d[n + i] = 0.7 * lum + 0.01 * r.normal() as f32;
            d[2 * n + i] = 0.4 * lum + 0.01 * r.normal() as f32;
        }
        b
    }

    #[test]
    fn every_model_round_trips_and_pca_concentrates_energy() {
        let b = correlated();
        for model in [ColourModel::Rgb, ColourModel::Yuv, ColourModel::Pca, ColourModel::LogLumaChroma] {
            let d = decorrelate(&b, model).unwrap();
            let n = b.texels() * b.angular();
            for i in 0..n {
                let mut c = [d.btf.data()[i], d.btf.data()[n + i], d.btf.data()[2 * n + i]];
                d.transform.inverse(&mut c);
                for (k, v) in c.iter().enumerate() {
                    let orig = b.data()[k * n + i];
                    assert!((v - orig).abs() < 1e-5 * (1.0 + orig.abs()), "{model:?} sample {i}: {v} vs {orig}");
                }
            }
            assert!((d.energy.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        }
        let pca = decorrelate(&b, ColourModel::Pca).unwrap();
        assert!(pca.energy[0] > 0.99, "{:?}", pca.energy);
        assert!(pca.energy[0] >= pca.energy[1] && pca.energy[1] >= pca.energy[2]);
        let raw = decorrelate(&b, ColourModel::Rgb).unwrap();
        assert!(raw.energy[0] < 0.7);
    }

    #[test]
    fn non_rgb_models_need_three_channels_and_finite_input() {
        let mut b = Btf::zeros(2, 2, 1, Sampling::rings(1, 30.0), Sampling::rings(1, 30.0), 1 << 20).unwrap();
        assert_eq!(
            decorrelate(&b, ColourModel::Pca).unwrap_err(),
            DecorrelateError::NeedsRgb { model: ColourModel::Pca, channels: 1 }
        );
        b.set(0, 1, 1, 0, 0, f32::INFINITY);
        assert!(matches!(
            decorrelate(&b, ColourModel::Rgb),
            Err(DecorrelateError::Btf(BtfError::NonFinite { x: 1, y: 1, .. }))
        ));
    }
}
