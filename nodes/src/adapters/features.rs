//! Nodes `Height` (photometric stereo, integration, derived features),
//! `Align` (data-driven local frames, dissertation ch. 5) and `Unalign`
//! (an aligned BTF, or its factorization, back in the measured directions),
//! `FactorizeAligned` (a global factorization in the local frames fitted
//! through that decode).

use super::analogy::NoParams;
use super::common::{copy_bytes, dense, dense_bytes, dense_opt, densify_within, over_budget, source, BTF_TYPES};
use super::factorize::pca;
use crate::align::decode_fit::{factorize_through_frames, DecodeFitParams};
use crate::align::{
    add_base, align_btf, local_sampling, reparameterize_within, restore, AlignParams, Frames, REPARAM_LAMBDA,
};
use crate::decorrelate::ColourModel;
use crate::factorize::dense_errors;
use crate::height::{height_features, HeightParams};
use crate::linalg::Solver;
use crate::Btf;
use meso_engine::{Ctx, Metrics, Node, NodeError, ParamError, Port};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// More refinement sweeps than this is a typo: the fit converges in tens.
const MAX_FIT_ITERATIONS: usize = 10_000;

pub struct Height;

impl Node for Height {
    const KIND: &'static str = "Height";
    const VERSION: u32 = 1;
    const DOC: &'static str =
        "Height map, mesh normals and occlusion SH of a BTF by photometric stereo and integration";
    const INPUTS: &'static [Port] = &[Port::new("btf", BTF_TYPES, "a BTF (any source, densified within the budget)")];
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
        let f = height_features(dense(ctx, "btf")?.as_ref(), p)?;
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
    // 3: the aligned BTF is the inverse of an interpolating decode, on the
    //    samplings with one more ring (`local_sampling`).
    const VERSION: u32 = 3;
    const DOC: &'static str = "Per-texel local frames by spherical correlation, and the BTF reparameterized into them";
    const INPUTS: &'static [Port] = &[Port::new("btf", BTF_TYPES, "a BTF (any source, densified within the budget)")];
    const OUTPUTS: &'static [Port] = &[
        Port::new("frames", &["Frames"], "per-texel rotations"),
        Port::new(
            "aligned",
            &["Btf"],
            "the BTF in the local frames, on its samplings plus one ring (for Factorize, then Unalign)",
        ),
        Port::new("metrics", &["Metrics"], "mean correlation, iterations, clusters, frames and reparameterize seconds"),
    ];
    type Params = AlignParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        p.validate().map_err(|e| ParamError::whole(e.to_string()))
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let src = source(ctx, "btf")?;
        let (lv, ll) = (local_sampling(src.views()).len(), local_sampling(src.lights()).len());
        let aligned_bytes = Btf::bytes_needed(src.width(), src.height(), lv, ll, src.channels());
        let input_bytes = copy_bytes(src);
        if aligned_bytes.saturating_add(input_bytes) > ctx.memory_budget() {
            return Err(over_budget(ctx, "the input and the aligned BTF", aligned_bytes.saturating_add(input_bytes)));
        }
        let btf = dense(ctx, "btf")?;
        let started = Instant::now();
        let (frames, a) = align_btf(&btf, p)?;
        let frames_seconds = started.elapsed().as_secs_f64();
        let aligned = reparameterize_within(&btf, &frames, REPARAM_LAMBDA, ctx.memory_budget() - input_bytes)?;
        let mut m = Metrics::new();
        m.set("frames_seconds", frames_seconds);
        m.set("reparameterize_seconds", started.elapsed().as_secs_f64() - frames_seconds);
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

pub struct Unalign;

impl Node for Unalign {
    const KIND: &'static str = "Unalign";
    const VERSION: u32 = 1;
    const DOC: &'static str =
        "An aligned BTF or its factorization read back in the measured directions through the frames";
    const INPUTS: &'static [Port] = &[
        Port::new("btf", BTF_TYPES, "Align's aligned BTF, or a factorization of it"),
        Port::new("frames", &["Frames"], "Align's frames"),
        Port::new("reference", BTF_TYPES, "the BTF that was aligned: adds the errors against it").optional(),
        Port::new("base", BTF_TYPES, "FactorizeAligned's components in the measured frame: added").optional(),
    ];
    const OUTPUTS: &'static [Port] = &[
        Port::new("btf", &["Btf"], "the BTF in the measured directions"),
        Port::new("metrics", &["Metrics"], "restore_seconds; with a reference rmse, rms_error, psnr_db"),
    ];
    type Params = NoParams;

    fn run(_: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let started = Instant::now();
        let frames = ctx.input::<Frames>("frames")?;
        // A dense input is read in place; any other is decoded once within the budget.
        let mut out = restore(dense(ctx, "btf")?.as_ref(), frames)?;
        if let Some(base) = dense_opt(ctx, "base")? {
            add_base(&mut out, &base)?;
        }
        let mut m = Metrics::new();
        m.set("restore_seconds", started.elapsed().as_secs_f64());
        if let Some(r) = dense_opt(ctx, "reference")? {
            let (rmse, rms, psnr) = dense_errors(&r, &out)?;
            m.set("rmse", rmse).set("rms_error", rms).set("psnr_db", psnr);
        }
        ctx.output("btf", out);
        ctx.output("metrics", m);
        Ok(())
    }
}

pub struct FactorizeAligned;

/// Recipe parameters, e.g. `FactorizeAligned(btf: "b", frames: "align.frames", rank: 8)`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FactorizeAlignedParams {
    /// Components besides the mean, as `Factorize`'s `Global(rank: Fixed(n))`.
    pub rank: usize,
    /// How many of the `rank + 1` components stay in the measured frame
    /// (output `base`, added back by `Unalign`). Default 0.
    #[serde(default)]
    pub measured_rank: usize,
    /// Colour decorrelation, fitted on the measured BTF. Default `Pca`.
    #[serde(default = "pca")]
    pub colour: ColourModel,
    /// Solver of the initial SVD.
    #[serde(default)]
    pub solver: Solver,
    #[serde(default)]
    pub seed: u64,
    /// Iterations of the refinement through the decode.
    #[serde(default)]
    pub fit: DecodeFitParams,
}

impl Node for FactorizeAligned {
    const KIND: &'static str = "FactorizeAligned";
    // 2: components in the measured frame (`measured_rank`, output `base`).
    // 3: 8 alternations by default (was 6).
    const VERSION: u32 = 3;
    const DOC: &'static str =
        "Global factorization of a BTF in its local frames, fitted so that its decode through Unalign is closest";
    const INPUTS: &'static [Port] = &[
        Port::new("btf", BTF_TYPES, "the measured BTF (the one Align aligned; densified within the budget)"),
        Port::new("frames", &["Frames"], "Align's frames"),
    ];
    const OUTPUTS: &'static [Port] = &[
        Port::new("factorized", &["Factorized"], "the factorization on the local samplings (decode with Unalign)"),
        Port::new("base", &["Factorized"], "the measured_rank components in the measured frame (Unalign's base)"),
        Port::new(
            "metrics",
            &["Metrics"],
            "rmse, rms_error, psnr_db in the measured directions (also *_svd before the refinement), stored_bytes, compression_ratio, fit and refine seconds",
        ),
    ];
    type Params = FactorizeAlignedParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        if p.measured_rank > p.rank {
            return Err(ParamError::field("measured_rank", "at most rank: the mean is always an aligned component"));
        }
        if p.fit.cg_iterations == 0 {
            return Err(ParamError::field("fit", "cg_iterations must be at least 1"));
        }
        for (name, n) in [("iterations", p.fit.iterations), ("cg_iterations", p.fit.cg_iterations)] {
            if n > MAX_FIT_ITERATIONS {
                return Err(ParamError::field("fit", format!("{name} must be at most {MAX_FIT_ITERATIONS}, got {n}")));
            }
        }
        if p.rank == 0 {
            return Err(ParamError::field("rank", "must be at least 1"));
        }
        Ok(())
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let src = source(ctx, "btf")?;
        let measured = dense_bytes(src);
        let (lv, ll) = (local_sampling(src.views()).len(), local_sampling(src.lights()).len());
        let aligned = Btf::bytes_needed(src.width(), src.height(), lv, ll, src.channels());
        // the measured BTF, its decorrelated copy and residual, the aligned residual
        let needed = measured.saturating_mul(3).saturating_add(aligned);
        if needed > ctx.memory_budget() {
            return Err(over_budget(ctx, "the fit through the decode", needed));
        }
        let btf = dense(ctx, "btf")?;
        let btf: &Btf = &btf;
        let frames = ctx.input::<Frames>("frames")?;
        let started = Instant::now();
        let t = factorize_through_frames(btf, frames, p.colour, p.rank, p.measured_rank, p.solver, p.seed, &p.fit)?;
        let fit_seconds = started.elapsed().as_secs_f64();
        let mut m = Metrics::new();
        for ((aligned, base), suffix) in [((&t.initial.0, &t.initial.1), "_svd"), ((&t.refined, &t.base), "")] {
            let mut back = restore(&densify_within(ctx, aligned, "factorized")?, frames)?;
            add_base(&mut back, &densify_within(ctx, base, "base")?)?;
            let (rmse, rms, psnr) = dense_errors(btf, &back)?;
            m.set(&format!("rmse{suffix}"), rmse).set(&format!("rms_error{suffix}"), rms);
            m.set(&format!("psnr_db{suffix}"), psnr);
        }
        let raw = (btf.texels() * btf.angular() * btf.channels() * 2) as f64;
        let stored = (t.refined.stored_bytes() + t.base.stored_bytes()) as f64;
        m.set("stored_bytes", stored).set("raw_half_bytes", raw).set("compression_ratio", raw / stored);
        m.set("fit_seconds", fit_seconds);
        ctx.output("factorized", t.refined);
        ctx.output("base", t.base);
        ctx.output("metrics", m);
        Ok(())
    }
}
