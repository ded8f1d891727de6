//! Height maps and derived features for BTF editing (dissertation 8.2.2,
//! node `Height`): the meso-structure recovered from a BTF by photometric
//! stereo [RTG97] and normal integration [FC89], plus the features derived
//! from it that make analogy matching respect shading: per-texel mesh
//! normals and view-dependent occlusion as spherical harmonics.
//!
//! Pipeline ([`height_features`]): [`photometric_stereo`] over the top view's
//! images (normals, albedo, used-sample counts) -> gradients -> [`integrate`]
//! (central or trapezoid least squares with free borders, or Frankot-Chellappa) -> [`derived_features`] of the height
//! field. Heights are in texel widths times `height_scale`.
//!
//! Frames (the same as `synth`'s): the surface frame has +x along image
//! columns, +y *up* the image (towards row 0) and +z the macro normal,
//! right-handed, with directions `(sin t cos p, sin t sin p, cos t)`; all
//! normals and the occlusion SH are in this frame. Integration works in grid
//! coordinates (u = column, v = row), where the gradient of a normal `n` is
//! `(dz/du, dz/dv) = (-nx / nz, +ny / nz)`.

// Grid kernels index several arrays by (x, y) at once; range loops read best.
#![allow(clippy::needless_range_loop)]

mod integrate;
mod mesh;
mod occlusion;
mod photometric;
mod sh;

#[cfg(test)]
mod tests;

pub use integrate::{
    curl_rms, gradient_residual_rms, integrate, integrate_central, integrate_frankot_chellappa, integrate_poisson,
    Integrated, Integration,
};
pub use mesh::mesh_normals;
pub use occlusion::{occlusion_sh, OcclusionSpec};
pub use photometric::{photometric_stereo, top_view, NormalMap};

use meso_engine::Metrics;
use serde::{Deserialize, Serialize};

use crate::btf::Btf;
use crate::image::Image;

/// Parameters of node `Height`, as written in RON recipes. Every field has a
/// default (`#[serde(default)]`), so `Height()` is a valid recipe entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HeightParams {
    /// View indices whose images enter photometric stereo (their samples are
    /// stacked: same texel grid, same lights). Default: empty = the view
    /// nearest theta 0.
    pub views: Vec<usize>,
    /// Fraction of each texel's darkest samples left out of the first fit
    /// (shadows). Range [0, 0.9). Default 0.2.
    pub drop_dark: f64,
    /// Fraction of the brightest samples left out of the first fit
    /// (highlights). Range [0, 0.9), `drop_dark + drop_bright < 0.95`. Default 0.1.
    pub drop_bright: f64,
    /// Samples darker than this times the upper trimmed level count as
    /// shadowed in the first fit. Range [0, 1). Default 0.05.
    pub shadow_ratio: f64,
    /// Re-fits on the inliers of the current model. Range 0..=20. Default 3.
    pub refine_iterations: usize,
    /// Inlier band: |I - albedo n.l| <= this x albedo. Range (0, 10]. Default 0.1.
    pub inlier_tolerance: f64,
    /// A sample counts as predicted lit when n.l exceeds this. Range [0, 1). Default 0.05.
    pub min_cos: f64,
    /// Largest |dz/dx|, |dz/dy| taken from a normal (grazing normals are
    /// clamped to it). Range (0, 1000]. Default 20.
    pub max_slope: f64,
    /// Integrator. Default `Central` (free borders, central differences);
    /// `CentralPeriodic` (tileable, central differences), `Poisson` (free
    /// borders, trapezoid rule), `FrankotChellappa` (tileable, spectral). The
    /// periodic ones also make the derived features wrap.
    pub integration: Integration,
    /// Factor on the output height channel (texel widths -> your unit). Range
    /// finite, non-zero. Default 1. Derived features always use the true
    /// (unscaled) geometry.
    pub height_scale: f64,
    /// SH order of the occlusion feature (order^2 channels), 0 = none, at most 5. Default 4.
    pub sh_order: usize,
    /// Azimuths x elevation bands of the occlusion directions. Defaults 25 x 20 (500 directions).
    pub occlusion_azimuths: usize,
    pub occlusion_elevations: usize,
    /// Occlusion march length in texel widths. Range (0, 10000]. Default 32.
    pub occlusion_radius: f64,
}

impl Default for HeightParams {
    fn default() -> Self {
        Self {
            views: Vec::new(),
            drop_dark: 0.2,
            drop_bright: 0.1,
            shadow_ratio: 0.05,
            refine_iterations: 3,
            inlier_tolerance: 0.1,
            min_cos: 0.05,
            max_slope: 20.0,
            integration: Integration::Central,
            height_scale: 1.0,
            sh_order: 4,
            occlusion_azimuths: 25,
            occlusion_elevations: 20,
            occlusion_radius: 32.0,
        }
    }
}

impl HeightParams {
    /// Checks every range documented on the fields.
    pub fn validate(&self) -> Result<(), HeightError> {
        let check = |name: &'static str, value: f64, ok: bool, range: &'static str| {
            if ok {
                Ok(())
            } else {
                Err(HeightError::Param { name, value, range })
            }
        };
        check("drop_dark", self.drop_dark, (0.0..0.9).contains(&self.drop_dark), "[0, 0.9)")?;
        check("drop_bright", self.drop_bright, (0.0..0.9).contains(&self.drop_bright), "[0, 0.9)")?;
        let both = self.drop_dark + self.drop_bright;
        check("drop_dark + drop_bright", both, both < 0.95, "< 0.95")?;
        check("shadow_ratio", self.shadow_ratio, (0.0..1.0).contains(&self.shadow_ratio), "[0, 1)")?;
        let it = self.refine_iterations as f64;
        check("refine_iterations", it, self.refine_iterations <= 20, "0..=20")?;
        let tol = self.inlier_tolerance;
        check("inlier_tolerance", tol, tol > 0.0 && tol <= 10.0, "(0, 10]")?;
        check("min_cos", self.min_cos, (0.0..1.0).contains(&self.min_cos), "[0, 1)")?;
        check("max_slope", self.max_slope, self.max_slope > 0.0 && self.max_slope <= 1000.0, "(0, 1000]")?;
        let s = self.height_scale;
        check("height_scale", s, s.is_finite() && s != 0.0, "finite, non-zero")?;
        check("sh_order", self.sh_order as f64, self.sh_order <= sh::MAX_ORDER, "0..=5")?;
        if self.sh_order > 0 {
            let (a, e) = (self.occlusion_azimuths, self.occlusion_elevations);
            check("occlusion_azimuths", a as f64, (1..=4096).contains(&a), "1..=4096")?;
            check("occlusion_elevations", e as f64, (1..=4096).contains(&e), "1..=4096")?;
            let r = self.occlusion_radius;
            check("occlusion_radius", r, r > 0.0 && r <= 10000.0, "(0, 10000]")?;
        }
        Ok(())
    }

    fn occlusion_spec(&self) -> OcclusionSpec {
        OcclusionSpec {
            azimuths: self.occlusion_azimuths,
            elevations: self.occlusion_elevations,
            radius: self.occlusion_radius,
            step: 0.5,
            order: self.sh_order,
            periodic: self.integration.is_periodic(),
        }
    }
}

/// Problems of the height pipeline; every variant carries the numbers.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum HeightError {
    #[error("height parameter `{name}` = {value} is outside {range}")]
    Param { name: &'static str, value: f64, range: &'static str },
    #[error("non-finite BTF sample (NaN or Inf) at channel {channel}, texel ({x}, {y}), view {view}, light {light}")]
    NonFinite { channel: usize, x: usize, y: usize, view: usize, light: usize },
    #[error("non-finite {what} at texel ({x}, {y})")]
    NonFiniteInput { what: &'static str, x: usize, y: usize },
    #[error("view index {view} is out of range: the BTF has {views} views")]
    ViewOutOfRange { view: usize, views: usize },
    #[error("photometric stereo needs at least 3 lights above the horizon, the BTF has {lights}")]
    TooFewLights { lights: usize },
    #[error("height field of {got} samples does not match {width}x{height} texels")]
    SizeMismatch { width: usize, height: usize, got: usize },
}

/// Everything node `Height` produces.
#[derive(Clone, Debug, PartialEq)]
pub struct HeightFeatures {
    /// Channels `height`, `nx`, `ny`, `nz` (mesh normals of the height field)
    /// and `occ_sh0 .. occ_sh{order^2 - 1}` (SH index l^2 + l + m). Finite.
    pub features: Image,
    /// The photometric-stereo normals as an image: `ps_nx ps_ny ps_nz`, the
    /// per-channel albedo `albedo_<c>` and `used` (samples in the final fit).
    pub photometric: Image,
    /// Summary figures, see [`height_features`].
    pub metrics: Metrics,
}

/// The whole pipeline on one BTF. Metrics: `texels`, `samples_per_texel`,
/// `texels_unreliable` (fewer than 3 usable samples: normal +z), `used_mean`,
/// `used_min`, `used_max`, `curl_rms`, `gradient_residual_rms`,
/// `height_min`, `height_max` (scaled), `occlusion_mean_visibility` (when
/// `sh_order > 0`).
pub fn height_features(btf: &Btf, p: &HeightParams) -> Result<HeightFeatures, HeightError> {
    p.validate()?;
    let ps = photometric_stereo(btf, p)?;
    let (w, h) = (ps.width, ps.height);
    let (gx, gy) = ps.gradients(p.max_slope);
    let int = integrate(&gx, &gy, w, h, p.integration);
    let (features, mut metrics) = derived_features(&int.height, w, h, p)?;
    metrics.set("curl_rms", int.curl_rms);
    metrics.set("gradient_residual_rms", int.gradient_residual_rms);
    let n = (w * h) as f64;
    metrics.set("texels", n);
    metrics.set("samples_per_texel", ps.available as f64);
    metrics.set("texels_unreliable", (w * h - ps.reliable()) as f64);
    metrics.set("used_mean", ps.used.iter().map(|&u| u as f64).sum::<f64>() / n);
    metrics.set("used_min", ps.used.iter().copied().min().unwrap_or(0) as f64);
    metrics.set("used_max", ps.used.iter().copied().max().unwrap_or(0) as f64);
    Ok(HeightFeatures { features, photometric: normal_map_image(&ps), metrics })
}

/// The features of a given height field (texel widths, row-major): the
/// `height` channel (times `height_scale`), mesh normals and occlusion SH.
/// Errors on a size mismatch or non-finite heights. Metrics: `height_min`,
/// `height_max`, `occlusion_mean_visibility`.
pub fn derived_features(
    z: &[f64],
    width: usize,
    height: usize,
    p: &HeightParams,
) -> Result<(Image, Metrics), HeightError> {
    p.validate()?;
    if z.len() != width * height {
        return Err(HeightError::SizeMismatch { width, height, got: z.len() });
    }
    if let Some(i) = z.iter().position(|v| !v.is_finite()) {
        return Err(HeightError::NonFiniteInput { what: "height", x: i % width, y: i / width });
    }
    let periodic = p.integration.is_periodic();
    let normals = mesh_normals(z, width, height, periodic);
    let nc = p.sh_order * p.sh_order;
    let mut metrics = Metrics::new();
    let occ = if nc > 0 {
        let (c, mean) = occlusion_sh(z, width, height, &p.occlusion_spec());
        metrics.set("occlusion_mean_visibility", mean);
        c
    } else {
        Vec::new()
    };
    let ch = 4 + nc;
    let mut data = Vec::with_capacity(width * height * ch);
    for (i, (&zi, n)) in z.iter().zip(&normals).enumerate() {
        data.push((zi * p.height_scale) as f32);
        data.extend(n.iter().map(|&v| v as f32));
        data.extend_from_slice(&occ[i * nc..(i + 1) * nc]);
    }
    let mut names: Vec<String> = ["height", "nx", "ny", "nz"].map(String::from).to_vec();
    names.extend((0..nc).map(|k| format!("occ_sh{k}")));
    let img = Image::from_data(width, height, ch, data).with_names(names);
    let (lo, hi) = img.channel(0).range();
    metrics.set("height_min", lo as f64);
    metrics.set("height_max", hi as f64);
    Ok((img, metrics))
}

/// The photometric-stereo result as an image (`ps_nx ps_ny ps_nz albedo_* used`).
pub fn normal_map_image(ps: &NormalMap) -> Image {
    let ch = 3 + ps.channels + 1;
    let mut data = Vec::with_capacity(ps.width * ps.height * ch);
    for (j, n) in ps.normals.iter().enumerate() {
        data.extend_from_slice(n);
        data.extend_from_slice(&ps.albedo[j * ps.channels..(j + 1) * ps.channels]);
        data.push(ps.used[j] as f32);
    }
    let colour = |c: usize| match (ps.channels, c) {
        (3, 0) => "albedo_r".to_string(),
        (3, 1) => "albedo_g".to_string(),
        (3, 2) => "albedo_b".to_string(),
        (1, _) => "albedo".to_string(),
        _ => format!("albedo_{c}"),
    };
    let mut names: Vec<String> = ["ps_nx", "ps_ny", "ps_nz"].map(String::from).to_vec();
    names.extend((0..ps.channels).map(colour));
    names.push("used".into());
    Image::from_data(ps.width, ps.height, ch, data).with_names(names)
}
