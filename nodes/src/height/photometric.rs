//! Photometric stereo [RTG97] (dissertation 8.2.2): per texel, the normal and
//! albedo that explain the texel's images under all lights of one view (or
//! several) as a Lambertian surface, robust to shadows and highlights.
//!
//! Convention: the BTF stores foreshortened radiance, BRDF x cos(theta_light),
//! so a Lambertian texel of albedo `a` reads `I = a max(0, n . l)` (the
//! synthetic renderer's "albedo x cos theta_l" on a flat surface). The
//! least-squares unknown is `b = a n`; the recovered albedo is `|b|` in that
//! unit. Colour: the normal comes from luminance (Rec. 709 weights for three
//! channels, the mean otherwise); the albedo of each channel is then fitted
//! with the shared normal.
//!
//! Robustness: samples darker than the `drop_dark` quantile or brighter than
//! the `1 - drop_bright` quantile, and samples darker than `shadow_ratio` times
//! the upper trimmed level, are left out of the first fit (ties are kept, so
//! constant data keeps all its samples). Then `refine_iterations` times the
//! fit is redone on the inliers of the current model: samples predicted lit
//! (`n . l > min_cos`) whose residual is within `inlier_tolerance x albedo`,
//! which drops cast shadows (much darker than predicted) and highlights (much
//! brighter). A texel with fewer than 3 usable samples or a degenerate light
//! configuration gets the normal +z, albedo 0 and a used count of 0.

use crate::vec3::dot;
use rayon::prelude::*;

use super::{HeightError, HeightParams};
use crate::btf::Btf;

/// Per-texel result of photometric stereo.
#[derive(Clone, Debug, PartialEq)]
pub struct NormalMap {
    pub width: usize,
    pub height: usize,
    /// Unit normals, row-major `y W + x` (y the row), in the surface frame
    /// (+x along columns, +y up the image, +z up; module docs of `height`).
    pub normals: Vec<[f32; 3]>,
    /// Albedo per texel and channel, `(y W + x) C + c`, in the unit of the
    /// convention above (`I = albedo n . l`).
    pub albedo: Vec<f32>,
    pub channels: usize,
    /// Samples used by the final fit of each texel (0: unreliable, normal +z).
    pub used: Vec<u16>,
    /// Samples available per texel (views x lights above the horizon).
    pub available: usize,
    /// View indices the samples came from.
    pub views: Vec<usize>,
}

impl NormalMap {
    /// Grid gradients (p, q) = (dz/du, dz/dv) = (-nx / nz, +ny / nz) of the
    /// surface the normals describe (u the column, v the row index, which
    /// runs against +y), with nz clamped from below so that |p|, |q| <= `max_slope`.
    pub fn gradients(&self, max_slope: f64) -> (Vec<f64>, Vec<f64>) {
        let min_nz = 1.0 / (1.0 + max_slope * max_slope).sqrt();
        self.normals
            .iter()
            .map(|n| {
                let nz = (n[2] as f64).max(min_nz);
                let p = (-(n[0] as f64) / nz).clamp(-max_slope, max_slope);
                let q = ((n[1] as f64) / nz).clamp(-max_slope, max_slope);
                (p, q)
            })
            .unzip()
    }

    /// Texels whose fit used at least 3 samples.
    pub fn reliable(&self) -> usize {
        self.used.iter().filter(|&&u| u >= 3).count()
    }
}

/// The view whose direction is closest to the surface normal (theta 0).
pub fn top_view(btf: &Btf) -> usize {
    btf.views().nearest([0.0, 0.0, 1.0])
}

/// Luminance weights for `channels` colour channels.
fn luminance_weights(channels: usize) -> Vec<f64> {
    if channels == 3 {
        vec![0.2126, 0.7152, 0.0722]
    } else {
        vec![1.0 / channels as f64; channels]
    }
}

/// Photometric stereo over the views `p.views` (empty: the top view) and all
/// lights above the horizon. Errors on non-finite samples in those views, bad
/// view indices and fewer than three lights; never returns NaN.
pub fn photometric_stereo(btf: &Btf, p: &HeightParams) -> Result<NormalMap, HeightError> {
    p.validate()?;
    let views = if p.views.is_empty() { vec![top_view(btf)] } else { p.views.clone() };
    for &v in &views {
        if v >= btf.views().len() {
            return Err(HeightError::ViewOutOfRange { view: v, views: btf.views().len() });
        }
    }
    let lights: Vec<(usize, [f64; 3])> =
        (0..btf.lights().len()).map(|l| (l, btf.lights().vector(l))).filter(|(_, d)| d[2] > 1e-6).collect();
    if lights.len() < 3 {
        return Err(HeightError::TooFewLights { lights: lights.len() });
    }
    let (w, h, ch) = (btf.width(), btf.height(), btf.channels());
    let weights = luminance_weights(ch);
    let nl = btf.lights().len();
    let rows: Vec<Result<Vec<TexelFit>, HeightError>> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut fitter = Fitter::new(views.len() * lights.len(), ch);
            (0..w)
                .map(|x| {
                    let j = y * w + x;
                    fitter.clear();
                    for &v in &views {
                        for &(l, d) in &lights {
                            let mut lum = 0.0;
                            for (c, wc) in weights.iter().enumerate() {
                                let s = btf.reflectance(c, j)[v * nl + l] as f64;
                                if !s.is_finite() {
                                    return Err(HeightError::NonFinite { channel: c, x, y, view: v, light: l });
                                }
                                lum += wc * s;
                                fitter.colour.push(s);
                            }
                            fitter.lum.push(lum);
                            fitter.dirs.push(d);
                        }
                    }
                    Ok(fitter.fit(p))
                })
                .collect()
        })
        .collect();
    let mut normals = Vec::with_capacity(w * h);
    let mut albedo = Vec::with_capacity(w * h * ch);
    let mut used = Vec::with_capacity(w * h);
    for row in rows {
        for t in row? {
            normals.push(t.normal);
            albedo.extend_from_slice(&t.albedo);
            used.push(t.used);
        }
    }
    Ok(NormalMap {
        width: w,
        height: h,
        normals,
        albedo,
        channels: ch,
        used,
        available: views.len() * lights.len(),
        views,
    })
}

struct TexelFit {
    normal: [f32; 3],
    albedo: Vec<f32>,
    used: u16,
}

/// Reusable per-row buffers for the per-texel fits.
struct Fitter {
    lum: Vec<f64>,
    dirs: Vec<[f64; 3]>,
    /// `k C + c`.
    colour: Vec<f64>,
    channels: usize,
    keep: Vec<bool>,
    sorted: Vec<f64>,
}

impl Fitter {
    fn new(samples: usize, channels: usize) -> Self {
        Self {
            lum: Vec::with_capacity(samples),
            dirs: Vec::with_capacity(samples),
            colour: Vec::with_capacity(samples * channels),
            channels,
            keep: Vec::with_capacity(samples),
            sorted: Vec::with_capacity(samples),
        }
    }

    fn clear(&mut self) {
        self.lum.clear();
        self.dirs.clear();
        self.colour.clear();
    }

    fn fit(&mut self, p: &HeightParams) -> TexelFit {
        let n = self.lum.len();
        self.sorted.clear();
        self.sorted.extend_from_slice(&self.lum);
        self.sorted.sort_by(f64::total_cmp);
        let k_dark = ((p.drop_dark * n as f64).floor() as usize).min(n - 1);
        let k_bright = ((p.drop_bright * n as f64).floor() as usize).min(n - 1 - k_dark);
        let lo = self.sorted[k_dark];
        let hi = self.sorted[n - 1 - k_bright];
        let shadow = p.shadow_ratio * hi;
        self.keep.clear();
        self.keep.extend(self.lum.iter().map(|&s| s >= lo && s <= hi && s > shadow && s > 0.0));
        let Some(mut b) = self.solve() else {
            return self.unreliable();
        };
        for _ in 0..p.refine_iterations {
            let a = norm(b);
            let nrm = [b[0] / a, b[1] / a, b[2] / a];
            let before = self.keep.clone();
            for k in 0..n {
                let cos = dot(nrm, self.dirs[k]);
                let pred = a * cos;
                self.keep[k] = cos > p.min_cos && (self.lum[k] - pred).abs() <= p.inlier_tolerance * a;
            }
            match self.solve() {
                Some(nb) => b = nb,
                None => {
                    self.keep = before;
                    break;
                }
            }
            if self.keep == before {
                break;
            }
        }
        let a = norm(b);
        let normal = [b[0] / a, b[1] / a, b[2] / a];
        // Per-channel albedo with the shared normal: least squares of I_c = a_c (n . l).
        let mut num = vec![0.0; self.channels];
        let mut den = 0.0;
        let mut used = 0u16;
        for k in 0..n {
            if !self.keep[k] {
                continue;
            }
            let s = dot(normal, self.dirs[k]).max(0.0);
            den += s * s;
            for (c, v) in num.iter_mut().enumerate() {
                *v += self.colour[k * self.channels + c] * s;
            }
            used = used.saturating_add(1);
        }
        let albedo = num.iter().map(|v| if den > 0.0 { (v / den) as f32 } else { 0.0 }).collect();
        TexelFit { normal: normal.map(|v| v as f32), albedo, used }
    }

    fn unreliable(&self) -> TexelFit {
        TexelFit { normal: [0.0, 0.0, 1.0], albedo: vec![0.0; self.channels], used: 0 }
    }

    /// Least squares `min sum (I_k - b . l_k)^2` over kept samples; `None`
    /// when fewer than 3 are kept, the lights are nearly coplanar (smallest
    /// eigenvalue of `sum l l^T` below 1e-4 of the largest), or `b` vanishes.
    fn solve(&self) -> Option<[f64; 3]> {
        let mut a = nalgebra::Matrix3::<f64>::zeros();
        let mut r = nalgebra::Vector3::<f64>::zeros();
        let mut count = 0;
        for (k, d) in self.dirs.iter().enumerate() {
            if !self.keep[k] {
                continue;
            }
            let l = nalgebra::Vector3::new(d[0], d[1], d[2]);
            a += l * l.transpose();
            r += l * self.lum[k];
            count += 1;
        }
        if count < 3 {
            return None;
        }
        let eig = a.symmetric_eigenvalues();
        let (lo, hi) = (eig.min(), eig.max());
        if lo.is_nan() || lo <= 1e-4 * hi {
            return None;
        }
        let b = a.cholesky()?.solve(&r);
        let b = [b[0], b[1], b[2]];
        let m = norm(b);
        (m.is_finite() && m > 0.0).then_some(b)
    }
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}
