//! Synthetic BTFs with exact ground truth: a height field, an optional
//! tangent map and albedo map and an analytic [`Brdf`] are rendered into a
//! [`Btf`] on given view and light samplings, together with the true
//! normals, tangents (local frames) and heights, and optionally the same BRDF
//! on a flat, aligned surface. Measured BTFs are not available to the
//! project, so every algorithm that recovers structure from a BTF (local
//! frames, ch. 5; heights; compression, ch. 4; analogies and interpolation,
//! ch. 8-9) is tested against these.
//!
//! # Conventions
//!
//! * **Surface frame.** `x` runs along image columns (increasing `x` texel
//!   index), `y` runs *up* the image (towards row 0, i.e. decreasing row
//!   index), `z` is the height / outward normal; right-handed, so the texture
//!   displayed with row 0 on top is the surface seen from above. A sampled
//!   direction `(theta, phi)` is the unit vector
//!   `(sin t cos p, sin t sin p, cos t)` in this frame ([`crate::Direction::vector`]):
//!   `phi = 0` points to increasing column, `phi = 90` towards row 0.
//! * **Heights** are in texel widths of the *output* grid:
//!   `h = depth * input_value` after resampling the input to the output size,
//!   minus its mean. The mean height is the reference plane `z = 0`: it is
//!   where a measured BTF's images are rectified, so the pixel of texel
//!   `(x, y)` under view `w_o` shows the first surface point hit by the ray
//!   that crosses the reference plane above the texel centre and travels
//!   along `-w_o` (parallax and masking). [`GroundTruth::height`] holds these
//!   heights. Heights at texel centres are interpolated bilinearly and the
//!   field wraps periodically in both axes (the output tiles seamlessly).
//! * **Normals** are central differences of the height at texel centres,
//!   `n = normalize(-dh/dx, -dh/dy, 1)` (so in row/column terms
//!   `(-(h[x+1]-h[x-1])/2, +(h[y+1]-h[y-1])/2, 1)` with `y` the row); between
//!   texel centres the normal is interpolated bilinearly and renormalised.
//! * **Tangents** come from the tangent map: one channel is an angle in
//!   radians from `+x` towards `+y` around the normal (the projection of
//!   `(cos a, sin a, 0)` onto the tangent plane), three channels a vector in
//!   the surface frame (projected likewise); absent, the angle is 0. Bitangent
//!   `b = n x t`. The BRDF sees directions in the local frame `(t, b, n)`.
//! * **Sample value** (the dissertation's eq. 2.1 integrand for a directional
//!   light, with the foreshortening the measurements have):
//!   `B(x, w_o, w_i) = exposure * pi * f_r(w_i', w_o') * max(0, cos theta_i') * V`, primes
//!   denoting the local frame at the visible point, `V` the self-shadowing
//!   visibility towards the light. The factor `pi` is the calibration of a
//!   measurement against a white Lambertian standard: a flat Lambertian of
//!   albedo `rho` reads `rho cos theta_i`. There is no view cosine (the camera
//!   measures radiance); views or lights below the local horizon give 0; no
//!   inter-reflections. One ray per texel (no spatial anti-aliasing).
//! * **Albedo map** (RGB, or one channel used for all three) multiplies the
//!   diffuse part of the BRDF only ([`BrdfValue::combine`]).
//! * **Self-shadowing** is exact for the bilinear surface: a point is lit when
//!   it lies above its shadow height ([`field::HeightField::shadow_height`]),
//!   tested from `SHADOW_OFFSET` above the point, by one exact shadow ray
//!   per visible point (points at texel centres share a per-light table).
//!   With `fast_shadows` a point off a texel centre instead takes the
//!   shared verdict of the texel centres when all 16 around its cell agree,
//!   and is ray-marched only otherwise; a shadow feature narrower than that
//!   4 x 4 neighbourhood (or a facet's own grazing self-shadow) can then be
//!   missed: about 1 to 2 samples in 10^4 on rough fields (a random field
//!   in the tests, the gravel photograph at 32 x 32 texels, depth 2).
//! * **Noise**, if `noise > 0`, is Gaussian with that standard deviation,
//!   added after exposure, not clamped, drawn from `Rng::stream(seed, texel)`
//!   in (view, light, channel) order: identical at any thread count.

use crate::vec3::{cross, dot};
mod brdf;
pub mod field;
pub mod procedural;

pub use brdf::{Brdf, BrdfValue, Rgb};
pub use field::HeightField;

use crate::btf::{BtfError, DEFAULT_MEMORY_BUDGET};
use crate::rng::Rng;
use crate::{Btf, Image, Sampling};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Height above the visible point from which shadow rays start, in texel widths.
pub const SHADOW_OFFSET: f64 = 1e-3;

/// Problems with synthesis inputs and parameters.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SynthError {
    #[error("the height map must have 1 channel, it has {channels}")]
    HeightChannels { channels: usize },
    #[error("the {map} map is {width}x{height}, the height map is {expected_width}x{expected_height}")]
    MapSize { map: &'static str, width: usize, height: usize, expected_width: usize, expected_height: usize },
    #[error("the {map} map has {channels} channels, expected {expected}")]
    MapChannels { map: &'static str, channels: usize, expected: &'static str },
    #[error("non-finite value (NaN or Inf) in the {map} map at ({x}, {y}), channel {channel}")]
    NonFinite { map: &'static str, x: usize, y: usize, channel: usize },
    #[error("parameter `{name}` is {value}, expected {expected}")]
    Parameter { name: &'static str, value: f64, expected: &'static str },
    #[error("output size {width}x{height} is empty")]
    EmptySize { width: usize, height: usize },
    #[error("{axis} direction {index} (theta {theta_deg} deg, phi {phi_deg} deg) is not usable: {why}")]
    Direction { axis: &'static str, index: usize, theta_deg: f64, phi_deg: f64, why: &'static str },
    #[error("the tangent map's vector at ({x}, {y}) is parallel to the normal")]
    DegenerateTangent { x: usize, y: usize },
    #[error(transparent)]
    Btf(#[from] BtfError),
}

fn one() -> f64 {
    1.0
}
fn yes() -> bool {
    true
}
fn default_budget() -> u64 {
    DEFAULT_MEMORY_BUDGET
}

/// Parameters of [`synthesize`], as a recipe writes them (RON), e.g.
/// `(width: 64, height: 64, depth: 4.0, brdf: Lambertian(albedo: (0.8, 0.8, 0.8)))`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthParams {
    /// Output width in texels; the input maps are resampled to it.
    pub width: usize,
    /// Output height in texels.
    pub height: usize,
    /// Multiplies the input height values to give heights in output texel
    /// widths. Default: 1. Range: finite, >= 0 (0 is a flat surface).
    #[serde(default = "one")]
    pub depth: f64,
    pub brdf: Brdf,
    /// Multiplies every sample. Default: 1. Range: finite, > 0.
    #[serde(default = "one")]
    pub exposure: f64,
    /// Standard deviation of additive Gaussian noise. Default: 0. Range: finite, >= 0.
    #[serde(default)]
    pub noise: f64,
    /// Seed of the noise. Default: 0.
    #[serde(default)]
    pub seed: u64,
    /// Also render the flat, aligned pure-BRDF BTF. Default: true.
    #[serde(default = "yes")]
    pub flat: bool,
    /// Decide self-shadowing of visible points off texel centres from the
    /// shared per-texel verdicts where all 16 neighbours agree (module docs),
    /// instead of an exact shadow ray for each. Faster; on very rough fields
    /// about 1-2 samples in 10^4 differ. Default: false (exact).
    #[serde(default)]
    pub fast_shadows: bool,
    /// Refuse outputs larger than this many bytes (each BTF). Default: 8 GiB.
    #[serde(default = "default_budget")]
    pub memory_budget: u64,
}

impl SynthParams {
    /// Parameters with the documented defaults.
    pub fn new(width: usize, height: usize, brdf: Brdf) -> Self {
        Self {
            width,
            height,
            depth: 1.0,
            brdf,
            exposure: 1.0,
            noise: 0.0,
            seed: 0,
            flat: true,
            fast_shadows: false,
            memory_budget: DEFAULT_MEMORY_BUDGET,
        }
    }

    pub fn validate(&self) -> Result<(), SynthError> {
        if self.width == 0 || self.height == 0 {
            return Err(SynthError::EmptySize { width: self.width, height: self.height });
        }
        let checks = [
            ("depth", self.depth, self.depth >= 0.0, "a finite value >= 0"),
            ("exposure", self.exposure, self.exposure > 0.0, "a finite value > 0"),
            ("noise", self.noise, self.noise >= 0.0, "a finite value >= 0"),
        ];
        for (name, value, ok, expected) in checks {
            if !value.is_finite() || !ok {
                return Err(SynthError::Parameter { name, value, expected });
            }
        }
        self.brdf.validate()
    }
}

/// The input maps; `tangents` and `albedo` must have the height map's size.
#[derive(Clone, Copy, Debug)]
pub struct SynthInputs<'a> {
    /// One channel; values are scaled by `depth`.
    pub height: &'a Image,
    /// One channel (angle, radians) or three (vector), see the module docs.
    pub tangents: Option<&'a Image>,
    /// Three channels (linear RGB) or one (grey).
    pub albedo: Option<&'a Image>,
}

/// The known answers for a synthetic BTF, all at the output size.
#[derive(Clone, Debug, PartialEq)]
pub struct GroundTruth {
    /// Heights in texel widths relative to the reference plane (mean 0), channel "h".
    pub height: Image,
    /// Unit normals in the surface frame, channels "nx ny nz".
    pub normals: Image,
    /// Unit tangents orthogonal to the normals, channels "tx ty tz".
    pub tangents: Image,
    /// The albedo map used (all ones without one), channels "r g b".
    pub albedo: Image,
}

impl GroundTruth {
    /// The local frames as one image with channels "nx ny nz tx ty tz" (the
    /// bitangent is `n x t`).
    pub fn frames(&self) -> Image {
        self.normals.stack(&self.tangents)
    }
}

/// What [`synthesize`] returns.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthOutput {
    pub btf: Btf,
    pub truth: GroundTruth,
    /// The same BRDF and albedo map on a flat surface with frame (x, y, z):
    /// no parallax, no shadows, no noise (exposure applied). `None` unless
    /// `params.flat`.
    pub flat: Option<Btf>,
}

/// A texel's local frame in the surface frame: tangent, bitangent, normal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    pub t: [f64; 3],
    pub b: [f64; 3],
    pub n: [f64; 3],
}

impl Frame {
    /// The aligned frame of a flat surface.
    pub const FLAT: Frame = Frame { t: [1.0, 0.0, 0.0], b: [0.0, 1.0, 0.0], n: [0.0, 0.0, 1.0] };

    /// Coordinates of surface-frame vector `w` in this frame.
    pub fn to_local(&self, w: [f64; 3]) -> [f64; 3] {
        [dot(w, self.t), dot(w, self.b), dot(w, self.n)]
    }
}

/// A visible surface point in grid coordinates: `u` column, `v` row
/// (fractional; texel centres at integers), `z` height (= the bilinear height there).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VisiblePoint {
    pub u: f64,
    pub v: f64,
    pub z: f64,
}

/// The surface at output resolution: heights, per-texel frames and albedo.
#[derive(Clone, Debug)]
pub struct Surface {
    field: HeightField,
    normals: Vec<[f64; 3]>,
    tangents: Vec<[f64; 3]>,
    albedo: Vec<Rgb>,
}

fn normalized(v: [f64; 3]) -> Option<[f64; 3]> {
    let n = dot(v, v).sqrt();
    (n > 1e-12).then(|| v.map(|x| x / n))
}

/// `d` made orthogonal to unit `n` and normalised (Gram-Schmidt).
fn orthogonal_to(d: [f64; 3], n: [f64; 3]) -> Option<[f64; 3]> {
    let k = dot(d, n);
    normalized([d[0] - k * n[0], d[1] - k * n[1], d[2] - k * n[2]])
}

/// Periodic 1-D resampling weights from `n_in` to `n_out` samples: box
/// (area) weights when shrinking, linear interpolation between sample
/// centres when enlarging, the identity at equal sizes.
fn axis_weights(n_in: usize, n_out: usize) -> Vec<Vec<(usize, f64)>> {
    let s = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|k| {
            if s >= 1.0 {
                let (lo, hi) = (k as f64 * s, (k + 1) as f64 * s);
                let mut w = Vec::new();
                let mut m = lo.floor();
                while m < hi {
                    let overlap = (m + 1.0).min(hi) - m.max(lo);
                    if overlap > 0.0 {
                        w.push(((m as i64).rem_euclid(n_in as i64) as usize, overlap / s));
                    }
                    m += 1.0;
                }
                w
            } else {
                let p = (k as f64 + 0.5) * s - 0.5;
                let m = p.floor();
                let f = p - m;
                let i0 = (m as i64).rem_euclid(n_in as i64) as usize;
                vec![(i0, 1.0 - f), ((i0 + 1) % n_in, f)]
            }
        })
        .collect()
}

/// Resamples an image periodically to `width x height` (separable; box when
/// shrinking, bilinear when enlarging), in f64.
pub fn resample(img: &Image, width: usize, height: usize) -> Image {
    let ch = img.channels();
    let src: Vec<f64> = img.data().iter().map(|&x| x as f64).collect();
    let out = resample_f64(&src, img.width(), img.height(), ch, width, height);
    Image::from_data(width, height, ch, out.into_iter().map(|x| x as f32).collect()).with_names(img.names().to_vec())
}

fn resample_f64(src: &[f64], w_in: usize, h_in: usize, ch: usize, w: usize, h: usize) -> Vec<f64> {
    let (wx, wy) = (axis_weights(w_in, w), axis_weights(h_in, h));
    let mut rows = vec![0.0; w * h_in * ch];
    for y in 0..h_in {
        for (x, weights) in wx.iter().enumerate() {
            for &(i, wt) in weights {
                for c in 0..ch {
                    rows[(y * w + x) * ch + c] += wt * src[(y * w_in + i) * ch + c];
                }
            }
        }
    }
    let mut out = vec![0.0; w * h * ch];
    for (y, weights) in wy.iter().enumerate() {
        for &(j, wt) in weights {
            for x in 0..w {
                for c in 0..ch {
                    out[(y * w + x) * ch + c] += wt * rows[(j * w + x) * ch + c];
                }
            }
        }
    }
    out
}

fn check_map(map: &'static str, img: &Image, like: &Image) -> Result<(), SynthError> {
    if (img.width(), img.height()) != (like.width(), like.height()) {
        return Err(SynthError::MapSize {
            map,
            width: img.width(),
            height: img.height(),
            expected_width: like.width(),
            expected_height: like.height(),
        });
    }
    if let Some((x, y, channel)) = img.find_non_finite() {
        return Err(SynthError::NonFinite { map, x, y, channel });
    }
    Ok(())
}

impl Surface {
    /// Resamples and scales the inputs to the output grid and derives the
    /// per-texel frames (module docs give the conventions).
    pub fn prepare(inputs: &SynthInputs, width: usize, height: usize, depth: f64) -> Result<Self, SynthError> {
        let hmap = inputs.height;
        if hmap.channels() != 1 {
            return Err(SynthError::HeightChannels { channels: hmap.channels() });
        }
        if width == 0 || height == 0 || hmap.width() == 0 || hmap.height() == 0 {
            return Err(SynthError::EmptySize { width, height });
        }
        check_map("height", hmap, hmap)?;
        let (w_in, h_in) = (hmap.width(), hmap.height());
        let src: Vec<f64> = hmap.data().iter().map(|&x| depth * x as f64).collect();
        let mut heights = resample_f64(&src, w_in, h_in, 1, width, height);
        let mean = heights.iter().sum::<f64>() / heights.len() as f64;
        heights.iter_mut().for_each(|h| *h -= mean);
        let field = HeightField::new(width, height, heights);

        let mut normals = Vec::with_capacity(width * height);
        for j in 0..height as i64 {
            for i in 0..width as i64 {
                let gu = 0.5 * (field.at(i + 1, j) - field.at(i - 1, j));
                let gv = 0.5 * (field.at(i, j + 1) - field.at(i, j - 1));
                normals.push(normalized([-gu, gv, 1.0]).expect("z component is 1"));
            }
        }

        let dirs: Vec<[f64; 3]> = match inputs.tangents {
            None => vec![[1.0, 0.0, 0.0]; width * height],
            Some(t) => {
                check_map("tangent", t, hmap)?;
                let vecs: Vec<f64> = match t.channels() {
                    1 => t.data().iter().flat_map(|&a| [(a as f64).cos(), (a as f64).sin(), 0.0]).collect(),
                    3 => t.data().iter().map(|&x| x as f64).collect(),
                    c => return Err(SynthError::MapChannels { map: "tangent", channels: c, expected: "1 or 3" }),
                };
                let r = resample_f64(&vecs, w_in, h_in, 3, width, height);
                r.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()
            }
        };
        let mut tangents = Vec::with_capacity(width * height);
        for (k, (d, n)) in dirs.iter().zip(&normals).enumerate() {
            let t = orthogonal_to(*d, *n).ok_or(SynthError::DegenerateTangent { x: k % width, y: k / width })?;
            tangents.push(t);
        }

        let albedo = match inputs.albedo {
            None => vec![[1.0; 3]; width * height],
            Some(a) => {
                check_map("albedo", a, hmap)?;
                let rgb: Vec<f64> = match a.channels() {
                    1 => a.data().iter().flat_map(|&g| [g as f64; 3]).collect(),
                    3 => a.data().iter().map(|&x| x as f64).collect(),
                    c => return Err(SynthError::MapChannels { map: "albedo", channels: c, expected: "1 or 3" }),
                };
                let r = resample_f64(&rgb, w_in, h_in, 3, width, height);
                r.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()
            }
        };
        Ok(Self { field, normals, tangents, albedo })
    }

    pub fn field(&self) -> &HeightField {
        &self.field
    }

    pub fn width(&self) -> usize {
        self.field.width()
    }

    pub fn height(&self) -> usize {
        self.field.height()
    }

    fn node(&self, i: i64, j: i64) -> usize {
        let (w, h) = (self.width() as i64, self.height() as i64);
        (j.rem_euclid(h) * w + i.rem_euclid(w)) as usize
    }

    /// The frame at texel centre (i, j).
    pub fn texel_frame(&self, i: usize, j: usize) -> Frame {
        let k = j * self.width() + i;
        let (n, t) = (self.normals[k], self.tangents[k]);
        Frame { t, b: cross(n, t), n }
    }

    /// Bilinear weights and node indices of grid point (u, v).
    fn corners(&self, u: f64, v: f64) -> [(usize, f64); 4] {
        let (cx, cy) = (u.floor(), v.floor());
        let (a, b) = (u - cx, v - cy);
        let (i, j) = (cx as i64, cy as i64);
        [
            (self.node(i, j), (1.0 - a) * (1.0 - b)),
            (self.node(i + 1, j), a * (1.0 - b)),
            (self.node(i, j + 1), (1.0 - a) * b),
            (self.node(i + 1, j + 1), a * b),
        ]
    }

    /// The frame and albedo at grid point (u, v): normals and tangents
    /// interpolated bilinearly, renormalised and re-orthogonalised.
    pub fn frame_at(&self, u: f64, v: f64) -> (Frame, Rgb) {
        let c = self.corners(u, v);
        let mut n = [0.0; 3];
        let mut t = [0.0; 3];
        let mut alb = [0.0; 3];
        for &(k, w) in &c {
            for d in 0..3 {
                n[d] += w * self.normals[k][d];
                t[d] += w * self.tangents[k][d];
                alb[d] += w * self.albedo[k][d];
            }
        }
        let n = normalized(n).unwrap_or(self.normals[c[0].0]);
        let t = orthogonal_to(t, n)
            .or_else(|| orthogonal_to(self.tangents[c[0].0], n))
            .or_else(|| orthogonal_to([1.0, 0.0, 0.0], n))
            .unwrap_or([0.0, 1.0, 0.0]);
        (Frame { t, b: cross(n, t), n }, alb)
    }

    /// The first surface point on the ray that crosses the reference plane
    /// above texel centre (i, j) and travels along `-view` (`view` a unit
    /// vector in the surface frame, `view[2] > 0`).
    pub fn visible_point(&self, i: usize, j: usize, view: [f64; 3]) -> VisiblePoint {
        let f = &self.field;
        let g = field::to_grid(view);
        let margin = 1e-6;
        let t_top = (f.max() + margin) / g[2];
        let o = [i as f64 + t_top * g[0], j as f64 + t_top * g[1], t_top * g[2]];
        let d = [-g[0], -g[1], -g[2]];
        let t_len = (f.max() - f.min() + 2.0 * margin) / g[2];
        // The ray ends below the lowest height, so it always meets the surface;
        // the fallback only guards against rounding at the very end.
        let t = f.first_hit(o, d, t_len).unwrap_or(t_len);
        let (u, v) = (o[0] + t * d[0], o[1] + t * d[1]);
        VisiblePoint { u, v, z: f.bilinear(u, v) }
    }

    pub fn truth(&self) -> GroundTruth {
        let (w, h) = (self.width(), self.height());
        let flat3 = |v: &[[f64; 3]]| v.iter().flat_map(|p| p.map(|x| x as f32)).collect::<Vec<f32>>();
        GroundTruth {
            height: Image::from_data(w, h, 1, self.field.data().iter().map(|&x| x as f32).collect()).with_names(["h"]),
            normals: Image::from_data(w, h, 3, flat3(&self.normals)).with_names(["nx", "ny", "nz"]),
            tangents: Image::from_data(w, h, 3, flat3(&self.tangents)).with_names(["tx", "ty", "tz"]),
            albedo: Image::from_data(w, h, 3, flat3(&self.albedo)),
        }
    }
}

/// Per-light self-shadowing verdicts, see the module docs.
struct ShadowTable {
    /// `None` for a light at the zenith (a height field cannot shadow it).
    ray: Option<([f64; 2], f64)>,
    /// Verdict at each texel centre.
    lit: Vec<bool>,
    /// Per cell (lower-left node): 0 all 16 neighbours lit, 1 all shadowed, 2 mixed.
    cell: Vec<u8>,
}

impl ShadowTable {
    fn new(field: &HeightField, light: [f64; 3]) -> Self {
        let (w, h) = (field.width(), field.height());
        let g = field::to_grid(light);
        let sin = (g[0] * g[0] + g[1] * g[1]).sqrt();
        if sin < 1e-12 {
            return Self { ray: None, lit: Vec::new(), cell: Vec::new() };
        }
        let dir = [g[0] / sin, g[1] / sin];
        let cot = g[2] / sin;
        let lit: Vec<bool> = (0..w * h)
            .map(|k| {
                let (i, j) = (k % w, k / w);
                let z = field.at(i as i64, j as i64) + SHADOW_OFFSET;
                field.shadow_height([i as f64, j as f64], dir, cot, z) < z
            })
            .collect();
        let at = |i: i64, j: i64| lit[(j.rem_euclid(h as i64) as usize) * w + i.rem_euclid(w as i64) as usize];
        let cell = (0..w * h)
            .map(|k| {
                let (i, j) = ((k % w) as i64, (k / w) as i64);
                let first = at(i, j);
                let same = (-1..3).all(|dj| (-1..3).all(|di| at(i + di, j + dj) == first));
                match (same, first) {
                    (true, true) => 0,
                    (true, false) => 1,
                    _ => 2,
                }
            })
            .collect();
        Self { ray: Some((dir, cot)), lit, cell }
    }

    /// Whether `p` sees the light; `shared` allows the per-cell shortcut.
    fn is_lit(&self, field: &HeightField, p: &VisiblePoint, shared: bool) -> bool {
        let Some((dir, cot)) = self.ray else { return true };
        let (w, h) = (field.width() as i64, field.height() as i64);
        let (cx, cy) = (p.u.floor(), p.v.floor());
        let k = ((cy as i64).rem_euclid(h) * w + (cx as i64).rem_euclid(w)) as usize;
        if p.u == cx && p.v == cy {
            return self.lit[k];
        }
        match (shared, self.cell[k]) {
            (true, 0) => true,
            (true, 1) => false,
            _ => {
                let z = p.z + SHADOW_OFFSET;
                field.shadow_height([p.u, p.v], dir, cot, z) < z
            }
        }
    }
}

fn check_directions(axis: &'static str, s: &Sampling, max_theta: f64) -> Result<(), SynthError> {
    for (index, d) in s.directions().iter().enumerate() {
        let why = if !d.theta_deg.is_finite() || !d.phi_deg.is_finite() {
            "not finite"
        } else if d.theta_deg < 0.0 || d.theta_deg >= max_theta {
            if axis == "view" {
                "views must have 0 <= theta < 89.9 degrees"
            } else {
                "lights must have 0 <= theta < 89.9 degrees"
            }
        } else {
            continue;
        };
        return Err(SynthError::Direction { axis, index, theta_deg: d.theta_deg, phi_deg: d.phi_deg, why });
    }
    Ok(())
}

/// One channel-plane row slice per channel, for texel row `y`.
fn row_slices(data: &mut [f32], channels: usize, row_len: usize) -> Vec<Vec<&mut [f32]>> {
    let plane = data.len() / channels;
    let rows = plane / row_len;
    let mut out: Vec<Vec<&mut [f32]>> = (0..rows).map(|_| Vec::with_capacity(channels)).collect();
    for p in data.chunks_mut(plane) {
        for (y, r) in p.chunks_mut(row_len).enumerate() {
            out[y].push(r);
        }
    }
    out
}

/// Renders the synthetic BTF (RGB, `params.width x params.height` texels,
/// `views x lights` directions) and its ground truth. Invariants: with
/// `noise = 0` every sample is finite and >= 0 for BRDFs whose mix weights
/// are >= 0; the samples are linear in the BRDF; results do not depend on
/// the number of threads.
pub fn synthesize(
    inputs: &SynthInputs,
    views: &Sampling,
    lights: &Sampling,
    params: &SynthParams,
) -> Result<SynthOutput, SynthError> {
    params.validate()?;
    check_directions("view", views, 89.9)?;
    check_directions("light", lights, 89.9)?;
    let surface = Surface::prepare(inputs, params.width, params.height, params.depth)?;
    let (w, h) = (params.width, params.height);
    let mut btf = Btf::zeros(w, h, 3, views.clone(), lights.clone(), params.memory_budget)?;
    let mut flat = if params.flat {
        Some(Btf::zeros(w, h, 3, views.clone(), lights.clone(), params.memory_budget)?)
    } else {
        None
    };
    let tables: Vec<ShadowTable> = lights.vectors().par_iter().map(|&l| ShadowTable::new(surface.field(), l)).collect();
    let (nv, nl) = (views.len(), lights.len());
    let scale = params.exposure * PI;
    let brdf = &params.brdf;

    let rows = row_slices(btf.data_mut(), 3, w * nv * nl);
    rows.into_par_iter().enumerate().for_each(|(j, mut planes)| {
        for i in 0..w {
            let texel = j * w + i;
            let mut rng = (params.noise > 0.0).then(|| Rng::stream(params.seed, texel as u64));
            for (vi, &wo) in views.vectors().iter().enumerate() {
                let p = surface.visible_point(i, j, wo);
                let (frame, albedo) = surface.frame_at(p.u, p.v);
                let wo_l = frame.to_local(wo);
                for (li, &wl) in lights.vectors().iter().enumerate() {
                    let wi_l = frame.to_local(wl);
                    let mut value = [0.0; 3];
                    if wo_l[2] > 0.0 && wi_l[2] > 0.0 && tables[li].is_lit(surface.field(), &p, params.fast_shadows) {
                        let f = brdf.eval(wi_l, wo_l).combine(albedo);
                        value = f.map(|x| scale * x * wi_l[2]);
                    }
                    let at = (i * nv + vi) * nl + li;
                    for (c, plane) in planes.iter_mut().enumerate() {
                        let noise = rng.as_mut().map_or(0.0, |r| params.noise * r.normal());
                        plane[at] = (value[c] + noise) as f32;
                    }
                }
            }
        }
    });

    if let Some(flat) = flat.as_mut() {
        let rows = row_slices(flat.data_mut(), 3, w * nv * nl);
        rows.into_par_iter().enumerate().for_each(|(j, mut planes)| {
            for i in 0..w {
                let albedo = surface.albedo[j * w + i];
                for (vi, &wo) in views.vectors().iter().enumerate() {
                    for (li, &wl) in lights.vectors().iter().enumerate() {
                        let f = brdf.eval(wl, wo).combine(albedo);
                        let at = (i * nv + vi) * nl + li;
                        for (c, plane) in planes.iter_mut().enumerate() {
                            plane[at] = (scale * f[c] * wl[2].max(0.0)) as f32;
                        }
                    }
                }
            }
        });
    }
    Ok(SynthOutput { btf, truth: surface.truth(), flat })
}

#[cfg(test)]
mod tests;
