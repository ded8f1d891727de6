//! Node `Synth`: a synthetic BTF rendered from a height field and a BRDF,
//! with its ground truth (the project's exact answers for every test).

use super::budget;
use super::common::SamplingSpec;
use crate::synth::{synthesize, Brdf, SynthInputs, SynthParams};
use crate::Image;
use meso_engine::{Ctx, Node, NodeError, ParamError, Port};
use serde::{Deserialize, Serialize};

pub struct Synth;

/// Recipe parameters; see [`SynthParams`] for the meaning of each.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthNodeParams {
    pub width: usize,
    pub height: usize,
    #[serde(default = "one")]
    pub depth: f64,
    pub brdf: Brdf,
    #[serde(default = "one")]
    pub exposure: f64,
    #[serde(default)]
    pub noise: f64,
    #[serde(default)]
    pub seed: u64,
    /// Shared per-texel shadow verdicts instead of one exact ray per sample
    /// (faster; differs in about 1-2 samples per 10^4). Default false.
    #[serde(default)]
    pub fast_shadows: bool,
    #[serde(default)]
    pub views: SamplingSpec,
    #[serde(default)]
    pub lights: SamplingSpec,
}

fn one() -> f64 {
    1.0
}

/// Bound on exposure, noise, depth and every BRDF factor: products of a few
/// such factors stay far inside f32 (a factor of 1e308 made samples infinite).
const MAX_SCALE: f64 = 1e6;

/// The BRDF's multiplicative parameters, by name.
fn brdf_scales(b: &Brdf) -> Vec<(&'static str, f64)> {
    let rgb = |name: &'static str, c: &[f64; 3]| c.iter().map(move |&x| (name, x)).collect::<Vec<_>>();
    match b {
        Brdf::Lambertian { albedo } => rgb("albedo", albedo),
        Brdf::BlinnPhong { specular, exponent } => [rgb("specular", specular), vec![("exponent", *exponent)]].concat(),
        Brdf::Ward { specular, alpha_x, alpha_y } => {
            [rgb("specular", specular), vec![("1 / alpha_x", 1.0 / *alpha_x), ("1 / alpha_y", 1.0 / *alpha_y)]].concat()
        }
        Brdf::AshikhminShirley { diffuse, specular, nu, nv } => {
            [rgb("diffuse", diffuse), rgb("specular", specular), vec![("nu", *nu), ("nv", *nv)]].concat()
        }
        Brdf::Ggx { specular, roughness } => {
            [rgb("specular", specular), vec![("1 / roughness", 1.0 / *roughness)]].concat()
        }
        Brdf::Mix(parts) => {
            parts.iter().flat_map(|(w, b)| [vec![("Mix weight", *w)], brdf_scales(b)].concat()).collect()
        }
    }
}

/// What synthesis holds at once: the BTF (RGB f32 per texel, view and
/// light), the surface (height, normal, tangent, albedo in f64: 80 bytes a
/// texel, with room for resampling) and the truth image (7 f32 channels,
/// built from two 1- and 6-channel images).
fn synth_bytes(p: &SynthNodeParams, views: usize, lights: usize) -> Option<u64> {
    let (w, h) = (p.width as u64, p.height as u64);
    budget::sum(&[
        budget::product(&[w, h, views as u64, lights as u64, 3, 4]),
        budget::product(&[w, h, 128]),
        budget::product(&[w, h, 14, 4]),
    ])
}

impl SynthNodeParams {
    fn library(&self, budget: u64) -> SynthParams {
        SynthParams {
            depth: self.depth,
            exposure: self.exposure,
            noise: self.noise,
            seed: self.seed,
            flat: false,
            fast_shadows: self.fast_shadows,
            memory_budget: budget,
            ..SynthParams::new(self.width, self.height, self.brdf.clone())
        }
    }
}

impl Node for Synth {
    const KIND: &'static str = "Synth";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Render a synthetic BTF from a height field and a BRDF, with its ground truth";
    const INPUTS: &'static [Port] = &[
        Port::new("heightmap", &["Image"], "height field (1 channel); none gives a flat surface").optional(),
        Port::new("tangents", &["Image"], "tangent angle (1 channel, radians) or vector (3) map").optional(),
        Port::new("albedo", &["Image"], "per-texel albedo (RGB or grey)").optional(),
    ];
    const OUTPUTS: &'static [Port] = &[
        Port::new("btf", &["Btf"], "the rendered BTF"),
        Port::new("truth", &["Image"], "ground truth: channels h nx ny nz tx ty tz"),
    ];
    type Params = SynthNodeParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        p.views.check("views")?;
        p.lights.check("lights")?;
        p.library(u64::MAX).validate().map_err(|e| ParamError::whole(e.to_string()))?;
        for (field, value) in [("exposure", p.exposure), ("noise", p.noise), ("depth", p.depth)] {
            if value.abs() > MAX_SCALE {
                return Err(ParamError::field(field, format!("must be at most {MAX_SCALE:e}, got {value:e}")));
            }
        }
        for (name, value) in brdf_scales(&p.brdf) {
            if value.is_nan() || value.abs() > MAX_SCALE {
                return Err(ParamError::field("brdf", format!("{name} must be at most {MAX_SCALE:e}, got {value:e}")));
            }
        }
        if synth_bytes(p, 1, 1).is_none() {
            return Err(ParamError::whole(format!("a {} x {} BTF cannot be counted in bytes", p.width, p.height)));
        }
        Ok(())
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let (views, lights) = (p.views.build(), p.lights.build());
        let samples = budget::product(&[p.width as u64, p.height as u64, views.len() as u64, lights.len() as u64, 12]);
        let what = format!(
            "a {} x {} x {} x {} BTF ({} for the samples, with surface and truth)",
            p.width,
            p.height,
            views.len(),
            lights.len(),
            samples.map_or("more than 16 EiB".into(), budget::bytes)
        );
        budget::check(Self::KIND, &what, synth_bytes(p, views.len(), lights.len()), ctx.memory_budget())?;
        let flat;
        let height = match ctx.input_opt::<Image>("heightmap")? {
            Some(h) => h,
            None => {
                flat = Image::zeros(p.width, p.height, 1);
                &flat
            }
        };
        let inputs = SynthInputs {
            height,
            tangents: ctx.input_opt::<Image>("tangents")?,
            albedo: ctx.input_opt::<Image>("albedo")?,
        };
        let out = synthesize(&inputs, &views, &lights, &p.library(ctx.memory_budget()))?;
        let truth = out.truth.height.stack(&out.truth.frames());
        ctx.output("btf", out.btf);
        ctx.output("truth", truth);
        Ok(())
    }
}
