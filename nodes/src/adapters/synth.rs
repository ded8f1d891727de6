//! Node `Synth`: a synthetic BTF rendered from a height field and a BRDF,
//! with its ground truth (the project's exact answers for every test).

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
        p.library(u64::MAX).validate().map_err(|e| ParamError::whole(e.to_string()))
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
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
        let out = synthesize(&inputs, &p.views.build(), &p.lights.build(), &p.library(ctx.memory_budget()))?;
        let truth = out.truth.height.stack(&out.truth.frames());
        ctx.output("btf", out.btf);
        ctx.output("truth", truth);
        Ok(())
    }
}
