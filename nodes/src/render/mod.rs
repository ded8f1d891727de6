//! Preview renders of a BTF — dense or compressed, through [`BtfSource`] —
//! on a plane or a sphere, with an orthographic camera and a few directional
//! lights, plus side-by-side comparison images and the reconstruction cost
//! measured as rendering time (the dissertation's chapter 4 evaluation: the
//! time of a render minus that of the same render without shading).
//!
//! Directions are in the surface frame of [`crate::synth`] (`x` along
//! columns, `y` towards row 0, `z` out of the surface). Per pixel the view
//! and light directions are expressed in the local frame of the shaded point
//! and looked up with [`Sampling::interpolate`] on both axes (up to 3 x 3
//! samples). The BTF values already contain the light's foreshortening
//! cosine, so a pixel is `sum_lights intensity * B(x, w_o', w_i')`, linear
//! RGB (or whatever channels the source has); lights below the local horizon
//! contribute nothing. Texels are looked up nearest-neighbour, tiled.
//!
//! * **Plane**: the reference plane `z = 0` with the identity frame; the
//!   image's top-left corner shows the plane origin (the corner of texel
//!   (0, 0)) and a pixel is `texels_per_pixel` texels wide in the image
//!   plane, so from the zenith at 1 texel per pixel pixel (x, y) shows texel
//!   (x mod W, y mod H). Camera right is the
//!   surface `x` axis made orthogonal to the view, camera up is
//!   `view x right`: from the zenith the texture appears as displayed (row 0
//!   on top).
//! * **Sphere**: the unit sphere with its pole on `+z`, filling the shorter
//!   image side; texture coordinates `column = longitude / a`,
//!   `row = colatitude / a` with `a = 2 pi / (tiles W)` (square texels,
//!   `tiles` repetitions around the equator); local frame `t` = east,
//!   `b = n x t` = north, `n` = outward normal (the texture is not mirrored).
//!   Pixels off the sphere are 0.

use crate::btf::BtfSource;
use crate::vec3::{cross, dot};
use crate::{Direction, Image, Sampling};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;
use std::time::Instant;

/// Problems with render parameters and inputs.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RenderError {
    #[error("render size {width}x{height} is empty")]
    EmptySize { width: usize, height: usize },
    #[error("parameter `{name}` is {value}, expected {expected}")]
    Parameter { name: &'static str, value: f64, expected: &'static str },
    #[error("the view (theta {theta_deg} deg) must see the plane's front: theta < 90 degrees")]
    ViewBelowPlane { theta_deg: f64 },
    #[error("the BTF is empty: {width}x{height} texels, {views} views, {lights} lights")]
    EmptySource { width: usize, height: usize, views: usize, lights: usize },
    #[error("image index (view {view}, light {light}) out of range for {views} views and {lights} lights")]
    Index { view: usize, light: usize, views: usize, lights: usize },
    #[error(
        "compared images differ in shape: {a_width}x{a_height}x{a_channels} and {b_width}x{b_height}x{b_channels}"
    )]
    ShapeMismatch {
        a_width: usize,
        a_height: usize,
        a_channels: usize,
        b_width: usize,
        b_height: usize,
        b_channels: usize,
    },
}

/// A directional light: where it comes from (surface frame) and its intensity.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Light {
    pub direction: Direction,
    /// Scales the BTF values; default 1.
    #[serde(default = "one")]
    pub intensity: f64,
}

fn one() -> f64 {
    1.0
}
fn default_tiles() -> f64 {
    4.0
}

/// What the BTF is rendered on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Shape {
    Plane,
    Sphere,
}

/// Parameters of [`render`], as a recipe writes them, e.g.
/// `(width: 256, height: 256, shape: Sphere, view: (theta_deg: 90, phi_deg: 270),
///   lights: [(direction: (theta_deg: 60, phi_deg: 200))])`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderParams {
    pub width: usize,
    pub height: usize,
    pub shape: Shape,
    /// Direction towards the camera (surface frame). Plane: theta < 90.
    pub view: Direction,
    pub lights: Vec<Light>,
    /// Plane only: texels per image pixel. Default 1. Range: finite, > 0.
    #[serde(default = "one")]
    pub texels_per_pixel: f64,
    /// Sphere only: texture repetitions around the equator. Default 4. Range: finite, > 0.
    #[serde(default = "default_tiles")]
    pub tiles: f64,
}

impl RenderParams {
    pub fn new(width: usize, height: usize, shape: Shape, view: Direction, lights: Vec<Light>) -> Self {
        Self { width, height, shape, view, lights, texels_per_pixel: 1.0, tiles: default_tiles() }
    }

    pub fn validate(&self) -> Result<(), RenderError> {
        if self.width == 0 || self.height == 0 {
            return Err(RenderError::EmptySize { width: self.width, height: self.height });
        }
        let mut checks = vec![
            ("texels_per_pixel", self.texels_per_pixel, self.texels_per_pixel > 0.0, "a finite value > 0"),
            ("tiles", self.tiles, self.tiles > 0.0, "a finite value > 0"),
            ("view.theta_deg", self.view.theta_deg, true, "a finite angle"),
            ("view.phi_deg", self.view.phi_deg, true, "a finite angle"),
        ];
        for l in &self.lights {
            checks.push(("lights.direction.theta_deg", l.direction.theta_deg, true, "a finite angle"));
            checks.push(("lights.direction.phi_deg", l.direction.phi_deg, true, "a finite angle"));
            checks.push(("lights.intensity", l.intensity, true, "a finite value"));
        }
        for (name, value, ok, expected) in checks {
            if !value.is_finite() || !ok {
                return Err(RenderError::Parameter { name, value, expected });
            }
        }
        if self.shape == Shape::Plane && self.view.vector()[2] <= 1e-9 {
            return Err(RenderError::ViewBelowPlane { theta_deg: self.view.theta_deg });
        }
        Ok(())
    }
}

fn normalized(v: [f64; 3]) -> [f64; 3] {
    let n = dot(v, v).sqrt();
    v.map(|x| x / n)
}

/// Camera right and up for view direction `w` (unit).
fn camera(w: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let k = w[0];
    let r = [1.0 - k * w[0], -k * w[1], -k * w[2]];
    let r = if dot(r, r) > 1e-12 {
        normalized(r)
    } else {
        // Looking along +-x: fall back to y made orthogonal.
        let k = w[1];
        normalized([-k * w[0], 1.0 - k * w[1], -k * w[2]])
    };
    (r, cross(w, r))
}

/// What one pixel sees: a texel and the local frame (t, b, n) there.
#[derive(Clone, Copy, Debug)]
struct Hit {
    col: usize,
    row: usize,
    t: [f64; 3],
    b: [f64; 3],
    n: [f64; 3],
}

impl Hit {
    fn local(&self, w: [f64; 3]) -> [f64; 3] {
        [dot(w, self.t), dot(w, self.b), dot(w, self.n)]
    }
}

struct Scene {
    shape: Shape,
    w: usize,
    h: usize,
    tex_w: usize,
    tex_h: usize,
    view: [f64; 3],
    right: [f64; 3],
    up: [f64; 3],
    tpp: f64,
    tiles: f64,
    lights: Vec<([f64; 3], f64)>,
}

fn wrap(x: f64, n: usize) -> usize {
    (x.floor() as i64).rem_euclid(n as i64) as usize
}

impl Scene {
    fn new(src: &dyn BtfSource, p: &RenderParams) -> Result<Self, RenderError> {
        p.validate()?;
        let (tex_w, tex_h) = (src.width(), src.height());
        if tex_w == 0 || tex_h == 0 || src.views().is_empty() || src.lights().is_empty() {
            return Err(RenderError::EmptySource {
                width: tex_w,
                height: tex_h,
                views: src.views().len(),
                lights: src.lights().len(),
            });
        }
        let view = p.view.vector();
        let (right, up) = camera(view);
        Ok(Self {
            shape: p.shape,
            w: p.width,
            h: p.height,
            tex_w,
            tex_h,
            view,
            right,
            up,
            tpp: p.texels_per_pixel,
            tiles: p.tiles,
            lights: p.lights.iter().map(|l| (l.direction.vector(), l.intensity)).collect(),
        })
    }

    fn hit(&self, px: usize, py: usize) -> Option<Hit> {
        match self.shape {
            Shape::Plane => {
                let (x, y) = ((px as f64 + 0.5) * self.tpp, -(py as f64 + 0.5) * self.tpp);
                let c = [0, 1, 2].map(|k| x * self.right[k] + y * self.up[k]);
                let s = -c[2] / self.view[2];
                let (px, py) = (c[0] + s * self.view[0], c[1] + s * self.view[1]);
                Some(Hit {
                    col: wrap(px, self.tex_w),
                    row: wrap(-py, self.tex_h),
                    t: [1.0, 0.0, 0.0],
                    b: [0.0, 1.0, 0.0],
                    n: [0.0, 0.0, 1.0],
                })
            }
            Shape::Sphere => {
                let (x, y) = (px as f64 + 0.5 - 0.5 * self.w as f64, 0.5 * self.h as f64 - py as f64 - 0.5);
                let r = 0.5 * self.w.min(self.h) as f64;
                let (x, y) = (x / r, y / r);
                let d2 = x * x + y * y;
                if d2 >= 1.0 {
                    return None;
                }
                let z = (1.0 - d2).sqrt();
                let n = normalized([0, 1, 2].map(|k| x * self.right[k] + y * self.up[k] + z * self.view[k]));
                let colat = n[2].clamp(-1.0, 1.0).acos();
                let lon = n[1].atan2(n[0]);
                let t = if colat.sin() > 1e-9 { [-lon.sin(), lon.cos(), 0.0] } else { [1.0, 0.0, 0.0] };
                let a = TAU / (self.tiles * self.tex_w as f64);
                Some(Hit {
                    col: wrap(lon.rem_euclid(TAU) / a, self.tex_w),
                    row: wrap(colat / a, self.tex_h),
                    t,
                    b: cross(n, t),
                    n,
                })
            }
        }
    }

    /// Renders into `out` (pixel-interleaved, `channels` per pixel); with
    /// `shade == false` only the geometry is computed (the cost baseline).
    fn run(&self, src: &dyn BtfSource, shade: bool) -> Image {
        let ch = src.channels();
        let mut img = Image::zeros(self.w, self.h, ch);
        let (views, lights) = (src.views(), src.lights());
        // On the plane every pixel shares the local directions and so the weights.
        let plane_weights =
            (self.shape == Shape::Plane && shade).then(|| self.weights(views, lights, self.view, |w| w));
        img.data_mut().par_chunks_mut(self.w * ch).enumerate().for_each(|(py, row)| {
            let mut buf = vec![0.0f32; ch];
            let mut acc = vec![0.0f64; ch];
            for px in 0..self.w {
                let Some(hit) = self.hit(px, py) else { continue };
                if !shade {
                    std::hint::black_box(&hit);
                    continue;
                }
                let computed;
                let weights = match &plane_weights {
                    Some(w) => w,
                    None => {
                        computed = self.weights(views, lights, self.view, |w| hit.local(w));
                        &computed
                    }
                };
                acc.iter_mut().for_each(|a| *a = 0.0);
                for (vw, lws) in weights {
                    for &(v, wv) in vw {
                        for &(l, wl, intensity) in lws {
                            src.decode(v, l, hit.col, hit.row, &mut buf);
                            for (a, &b) in acc.iter_mut().zip(&buf) {
                                *a += intensity * wv * wl * b as f64;
                            }
                        }
                    }
                }
                for (o, a) in row[px * ch..(px + 1) * ch].iter_mut().zip(&acc) {
                    *o = *a as f32;
                }
            }
        });
        img
    }

    /// Interpolation weights of the local view and of each light above the
    /// local horizon: `[(view weights, [(light, weight, intensity)])]` (one
    /// entry, or none if the view is below the horizon).
    #[allow(clippy::type_complexity)]
    fn weights(
        &self,
        views: &Sampling,
        lights: &Sampling,
        view: [f64; 3],
        local: impl Fn([f64; 3]) -> [f64; 3],
    ) -> Vec<(Vec<(usize, f64)>, Vec<(usize, f64, f64)>)> {
        let v = local(view);
        if v[2] <= 0.0 {
            return Vec::new();
        }
        let mut lw = Vec::new();
        for &(l, intensity) in &self.lights {
            let d = local(l);
            if d[2] > 0.0 {
                lw.extend(lights.interpolate(d).into_iter().map(|(i, w)| (i, w, intensity)));
            }
        }
        vec![(views.interpolate(v), lw)]
    }
}

/// Renders `src` as described in the module docs. Deterministic at any thread count.
pub fn render(src: &dyn BtfSource, params: &RenderParams) -> Result<Image, RenderError> {
    Ok(Scene::new(src, params)?.run(src, true))
}

/// The plain image of sampled view `v` and light `l`.
pub fn view_light_image(src: &dyn BtfSource, v: usize, l: usize) -> Result<Image, RenderError> {
    let (nv, nl) = (src.views().len(), src.lights().len());
    if v >= nv || l >= nl {
        return Err(RenderError::Index { view: v, light: l, views: nv, lights: nl });
    }
    let mut img = Image::zeros(src.width(), src.height(), src.channels());
    src.decode_image(v, l, img.data_mut());
    Ok(img)
}

/// Side by side: `reference | result | scale * |reference - result|`, three
/// times the width of the inputs (which must have equal shapes).
pub fn compare_images(reference: &Image, result: &Image, scale: f32) -> Result<Image, RenderError> {
    let (w, h, c) = (reference.width(), reference.height(), reference.channels());
    if (w, h, c) != (result.width(), result.height(), result.channels()) {
        return Err(RenderError::ShapeMismatch {
            a_width: w,
            a_height: h,
            a_channels: c,
            b_width: result.width(),
            b_height: result.height(),
            b_channels: result.channels(),
        });
    }
    if !scale.is_finite() {
        return Err(RenderError::Parameter { name: "scale", value: scale as f64, expected: "a finite value" });
    }
    let mut out = Image::zeros(3 * w, h, c).with_names(reference.names().to_vec());
    let (a, b) = (reference.data(), result.data());
    for y in 0..h {
        for x in 0..w {
            for k in 0..c {
                let i = (y * w + x) * c + k;
                out.set(x, y, k, a[i]);
                out.set(w + x, y, k, b[i]);
                out.set(2 * w + x, y, k, scale * (a[i] - b[i]).abs());
            }
        }
    }
    Ok(out)
}

/// Renders both sources with the same parameters and compares them.
pub fn compare_renders(
    reference: &dyn BtfSource,
    result: &dyn BtfSource,
    params: &RenderParams,
    scale: f32,
) -> Result<Image, RenderError> {
    compare_images(&render(reference, params)?, &render(result, params)?, scale)
}

/// The reconstruction cost as rendering time, in seconds per render: the
/// fastest of `repeats` full renders minus the fastest of `repeats` renders
/// of the same scene without shading (geometry only), clamped at 0. Shading
/// includes direction interpolation and decoding, as in the dissertation's
/// measurements (section 4.5). A wall-clock figure: not reproducible bit for bit.
pub fn reconstruction_cost(src: &dyn BtfSource, params: &RenderParams, repeats: usize) -> Result<f64, RenderError> {
    let scene = Scene::new(src, params)?;
    let time = |shade: bool| {
        (0..repeats.max(1))
            .map(|_| {
                let t = Instant::now();
                std::hint::black_box(scene.run(src, shade));
                t.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min)
    };
    let base = time(false);
    let full = time(true);
    Ok((full - base).max(0.0))
}

#[cfg(test)]
mod tests;
