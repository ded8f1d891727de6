//! Nodes `Decorrelate` (colour transform with energy per channel) and
//! `Factorize` (compression, with error against cost as metrics).

use super::common::{copy_bytes, dense, dense_bytes, over_budget, source, BTF_TYPES};
use crate::decorrelate::{decorrelate, fit_transform, ColourModel, Transformed};
use crate::factorize::stream::{factorize_stream, StreamParams};
use crate::factorize::{
    evaluate, evaluate_source, factorize, refactor_low_rank, EvalOptions, FactorizeParams, Factorized, Method,
    Partition, Rank,
};
use crate::linalg::{Solver, DEFAULT_OVERSAMPLE, DEFAULT_POWER_ITERS};
use crate::{Btf, BtfSource};
use meso_engine::{Ctx, Metrics, Node, NodeError, ParamError, Port};
use serde::{Deserialize, Serialize};
use std::time::Instant;

pub struct Decorrelate;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecorrelateParams {
    /// `Pca` (default, the dissertation's choice), `Yuv`, `LogLumaChroma` or `Rgb`.
    #[serde(default = "pca")]
    pub model: ColourModel,
}

pub(super) fn pca() -> ColourModel {
    ColourModel::Pca
}

impl Node for Decorrelate {
    const KIND: &'static str = "Decorrelate";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Colour decorrelation of a BTF (PCA, YUV, log-luminance + chroma), energy per channel";
    const INPUTS: &'static [Port] =
        &[Port::new("btf", BTF_TYPES, "an RGB BTF (any source, densified within the budget)")];
    const OUTPUTS: &'static [Port] = &[
        Port::new("btf", &["Btf"], "the BTF in the decorrelated space"),
        Port::new("metrics", &["Metrics"], "energy_c<i>: fraction of the total energy in channel i"),
    ];
    type Params = DecorrelateParams;

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        // the output, and a dense copy of a non-dense input
        let src = source(ctx, "btf")?;
        let needed = dense_bytes(src).saturating_add(copy_bytes(src));
        if needed > ctx.memory_budget() {
            return Err(over_budget(ctx, "the decorrelated BTF", needed));
        }
        let d = decorrelate(dense(ctx, "btf")?.as_ref(), p.model)?;
        let total: f64 = d.energy.iter().sum::<f64>().max(f64::MIN_POSITIVE);
        let mut m = Metrics::new();
        for (i, e) in d.energy.iter().enumerate() {
            m.set(&format!("energy_c{i}"), e / total);
        }
        ctx.output("btf", d.btf);
        ctx.output("metrics", m);
        Ok(())
    }
}

/// More ALS or clustering sweeps than this is a typo: they converge in tens.
const MAX_ITERATIONS: usize = 10_000;

pub struct Factorize;

/// Recipe parameters, e.g. `Factorize(btf: "b", method: Global(rank: Fixed(16)))`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FactorizeNodeParams {
    pub method: Method,
    /// Colour decorrelation applied first and undone on decode. Default `Pca`.
    #[serde(default = "pca")]
    pub colour: ColourModel,
    #[serde(default)]
    pub solver: Solver,
    #[serde(default)]
    pub seed: u64,
    /// How many random single samples and whole images the decode timing uses.
    #[serde(default)]
    pub timing: EvalOptions,
}

/// Which algorithm `Factorize` ran, the `path` metric.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FactorizePath {
    /// 0: on a dense copy in memory.
    InCore = 0,
    /// 1: global method on the factors of an already factorized input.
    Factors = 1,
    /// 2: global method streaming texel chunks (randomized SVD).
    Streamed = 2,
}

impl Node for Factorize {
    const KIND: &'static str = "Factorize";
    // 2: any BTF source; the path (in-core, factors, streamed) is chosen by
    //    the input's representation and the memory budget (metric `path`).
    const VERSION: u32 = 2;
    const DOC: &'static str = "Compress a BTF: global SVD, block-wise (regular/clustered) or Tucker factorization; \
                               global on the factors of a factorized input, streamed when a file does not fit the budget";
    const INPUTS: &'static [Port] = &[Port::new("btf", BTF_TYPES, "an RGB BTF: dense, factorized or file-backed")];
    const OUTPUTS: &'static [Port] = &[
        Port::new("factorized", &["Factorized"], "the compressed BTF (half-float factors)"),
        Port::new(
            "metrics",
            &["Metrics"],
            "rmse, psnr_db, compression_ratio, stored_bytes, fit and decode times, path (0 in-core, 1 factors, 2 streamed)",
        ),
    ];
    type Params = FactorizeNodeParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        let too_many = |what: &str, n: usize| {
            Err(ParamError::field("method", format!("{what} must be from 1 to {MAX_ITERATIONS}, got {n}")))
        };
        match &p.method {
            Method::Global { rank: Rank::Fixed(0) } => Err(ParamError::field("method", "rank must be at least 1")),
            Method::Blocks { rank: 0, .. } => Err(ParamError::field("method", "block rank must be at least 1")),
            Method::Tucker { ranks, .. } if ranks.contains(&0) => {
                Err(ParamError::field("method", "every Tucker rank must be at least 1"))
            }
            Method::Tucker { iterations, .. } if !(1..=MAX_ITERATIONS).contains(iterations) => {
                too_many("Tucker iterations", *iterations)
            }
            Method::Blocks { rows, cols, .. } => {
                for part in [rows, cols] {
                    if let Partition::KMeans { iterations, .. } | Partition::LocalPca { iterations, .. } = part {
                        if !(1..=MAX_ITERATIONS).contains(iterations) {
                            return too_many("clustering iterations", *iterations);
                        }
                    }
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let src = source(ctx, "btf")?;
        let started = Instant::now();
        let (f, path, held) = factorize_any(p, ctx, src)?;
        let fit_seconds = started.elapsed().as_secs_f64();
        let mut metrics = match &held {
            Some(btf) => evaluate(btf, &f, fit_seconds, &p.timing),
            None => evaluate_source(src, &f, fit_seconds, &p.timing)?,
        };
        metrics.set("path", path as u8 as f64);
        ctx.output("factorized", f);
        ctx.output("metrics", metrics);
        Ok(())
    }
}

/// Bytes the in-core path needs beyond the input: the decorrelated copy and
/// one channel matrix (plus the dense copy itself for a non-dense input).
fn in_core_bytes(src: &dyn BtfSource) -> u64 {
    let dense = dense_bytes(src);
    copy_bytes(src).saturating_add(dense).saturating_add(dense / src.channels().max(1) as u64)
}

/// Bytes of the factors path: the spatial factor and per channel two
/// angular ones, in f64, of all input components plus one.
fn factors_bytes(src: &dyn BtfSource, components: usize) -> u64 {
    ((src.texel_count() + 2 * (src.channels() + 1) * src.angular_count()) * (components + 1) * 8) as u64
}

/// The factorization by the path the input and the budget allow, and the
/// dense copy when one was made (for the error figures).
fn factorize_any<'a>(
    p: &FactorizeNodeParams,
    ctx: &'a Ctx,
    src: &'a dyn BtfSource,
) -> Result<(Factorized, FactorizePath, Option<std::borrow::Cow<'a, Btf>>), NodeError> {
    let budget = ctx.memory_budget();
    let global = match &p.method {
        Method::Global { rank: Rank::Fixed(k) } => Some(*k),
        _ => None,
    };
    if let (Some(k), Some(lr)) = (global, src.low_rank()) {
        let components: usize = lr.channels.iter().map(|c| c.k).sum();
        if p.colour != ColourModel::LogLumaChroma && factors_bytes(src, components) <= budget {
            return Ok((refactor_low_rank(src, &lr, p.colour, k)?, FactorizePath::Factors, None));
        }
    }
    let in_core = in_core_bytes(src);
    if in_core <= budget {
        let btf = dense(ctx, "btf")?;
        btf.check_finite()?;
        let d = decorrelate(&btf, p.colour)?;
        let params = FactorizeParams { method: p.method.clone(), solver: p.solver, seed: p.seed };
        let f = factorize(&d, &params)?;
        return Ok((f, FactorizePath::InCore, Some(btf)));
    }
    let Some(rank) = global else {
        return Err(over_budget(ctx, "the in-core factorization (only Global(rank: Fixed(n)) streams)", in_core));
    };
    let (oversample, power_iters) = match p.solver {
        Solver::Randomized { oversample, power_iters } => (oversample, power_iters),
        _ => (DEFAULT_OVERSAMPLE, DEFAULT_POWER_ITERS),
    };
    // a chunk of an eighth of the budget: the read buffer holds every
    // channel of it, the factors and the randomized basis come on top
    let dense = dense_bytes(src);
    let factors = ((src.texel_count() + src.angular_count()) * (rank + oversample) * 4 * 3) as u64;
    if factors >= budget / 2 {
        return Err(over_budget(ctx, "the streamed factorization's factors", factors * 2));
    }
    let memory_fraction = ((budget / 2 - factors) as f64 / 4.0 / dense.max(1) as f64).min(0.25);
    let transform = fit_transform(src, p.colour)?;
    let view = Transformed { inner: src, transform: &transform };
    let sp = StreamParams { rank, oversample, power_iters, chunk_rows: 0, memory_fraction, seed: p.seed };
    Ok((factorize_stream(&view, &transform, &sp)?, FactorizePath::Streamed, None))
}
