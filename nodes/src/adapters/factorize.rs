//! Nodes `Decorrelate` (colour transform with energy per channel) and
//! `Factorize` (compression, with error against cost as metrics).

use crate::decorrelate::{decorrelate, ColourModel};
use crate::factorize::{evaluate, factorize, EvalOptions, FactorizeParams, Method, Partition, Rank};
use crate::linalg::Solver;
use crate::Btf;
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
    const INPUTS: &'static [Port] = &[Port::new("btf", &["Btf"], "an RGB BTF")];
    const OUTPUTS: &'static [Port] = &[
        Port::new("btf", &["Btf"], "the BTF in the decorrelated space"),
        Port::new("metrics", &["Metrics"], "energy_c<i>: fraction of the total energy in channel i"),
    ];
    type Params = DecorrelateParams;

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let d = decorrelate(ctx.input::<Btf>("btf")?, p.model)?;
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

impl Node for Factorize {
    const KIND: &'static str = "Factorize";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Compress a BTF: global SVD, block-wise (regular/clustered) or Tucker factorization";
    const INPUTS: &'static [Port] = &[Port::new("btf", &["Btf"], "an RGB BTF")];
    const OUTPUTS: &'static [Port] = &[
        Port::new("factorized", &["Factorized"], "the compressed BTF (half-float factors)"),
        Port::new("metrics", &["Metrics"], "rmse, psnr_db, compression_ratio, stored_bytes, fit and decode times"),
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
        let btf = ctx.input::<Btf>("btf")?;
        btf.check_finite()?;
        let started = Instant::now();
        let d = decorrelate(btf, p.colour)?;
        let params = FactorizeParams { method: p.method.clone(), solver: p.solver, seed: p.seed };
        let f = factorize(&d, &params)?;
        drop(d);
        let fit_seconds = started.elapsed().as_secs_f64();
        let metrics = evaluate(btf, &f, fit_seconds, &p.timing);
        ctx.output("factorized", f);
        ctx.output("metrics", metrics);
        Ok(())
    }
}
