//! Nodes `Height` (photometric stereo, integration, derived features) and
//! `Align` (data-driven local frames, dissertation ch. 5).

use crate::align::{align_btf, reparameterize, AlignParams};
use crate::height::{height_features, HeightParams};
use crate::Btf;
use meso_engine::{Ctx, Metrics, Node, NodeError, ParamError, Port};

pub struct Height;

impl Node for Height {
    const KIND: &'static str = "Height";
    const VERSION: u32 = 1;
    const DOC: &'static str =
        "Height map, mesh normals and occlusion SH of a BTF by photometric stereo and integration";
    const INPUTS: &'static [Port] = &[Port::new("btf", &["Btf"], "a dense BTF")];
    const OUTPUTS: &'static [Port] = &[
        Port::new("features", &["Image"], "channels height nx ny nz occ_sh*"),
        Port::new("photometric", &["Image"], "photometric-stereo normals, albedo and samples used"),
        Port::new("metrics", &["Metrics"], "samples used, integrability residual, height range"),
    ];
    type Params = HeightParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        p.validate().map_err(|e| ParamError::whole(e.to_string()))
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let f = height_features(ctx.input::<Btf>("btf")?, p)?;
        ctx.output("features", f.features);
        ctx.output("photometric", f.photometric);
        ctx.output("metrics", f.metrics);
        Ok(())
    }
}

pub struct Align;

impl Node for Align {
    const KIND: &'static str = "Align";
    // 2: sample-domain polishing pass, 3 LM iterations by default (frames change).
    const VERSION: u32 = 2;
    const DOC: &'static str = "Per-texel local frames by spherical correlation, and the BTF reparameterized into them";
    const INPUTS: &'static [Port] = &[Port::new("btf", &["Btf"], "a dense BTF")];
    const OUTPUTS: &'static [Port] = &[
        Port::new("frames", &["Frames"], "per-texel rotations"),
        Port::new("aligned", &["Btf"], "the BTF resampled into the local frames"),
        Port::new("metrics", &["Metrics"], "mean correlation, iterations, clusters"),
    ];
    type Params = AlignParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        p.validate().map_err(|e| ParamError::whole(e.to_string()))
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let btf = ctx.input::<Btf>("btf")?;
        let (frames, a) = align_btf(btf, p)?;
        let aligned = reparameterize(btf, &frames)?;
        let mut m = Metrics::new();
        let n = a.correlations.len().max(1) as f64;
        m.set("mean_correlation", a.correlations.iter().sum::<f64>() / n);
        m.set("iterations", a.history.iter().map(Vec::len).max().unwrap_or(0) as f64);
        m.set("clusters", a.references.len() as f64);
        ctx.output("frames", frames);
        ctx.output("aligned", aligned);
        ctx.output("metrics", m);
        Ok(())
    }
}
