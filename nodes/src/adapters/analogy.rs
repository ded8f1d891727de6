//! Nodes `BtfFeatures` (a BTF reduced to a feature image), `AnalogySource`
//! (the cached precomputation of a source), `Analogy` (the coordinate map
//! that makes a source follow an edited feature image) and `ApplyMap` /
//! `ApplyMapImage` (gather a BTF or any per-texel map through it).

use super::common::{dense, over_budget, source, unwrap_any, AnyBtf, BTF_TYPES};
use crate::analogy::{apply_to_btf, apply_to_dfmf, apply_to_factorized, apply_to_image, apply_to_source};
use crate::analogy::{btf_features, btf_features_factors, prepare_source, synthesize, AnalogyParams};
use crate::analogy::{BtfFeatureMethod, CoordMap, SourceIndex, SourceParams};
use crate::factorize::Factorized;
use crate::formats::Dfmf;
use crate::{Btf, Image};
use meso_engine::{Ctx, Node, NodeError, ParamError, Port};
use serde::{Deserialize, Serialize};

pub struct BtfFeatures;

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BtfFeaturesParams {
    /// `Pca(components: 64)` (default), `Frontal(components: n)` or `Greedy(images: n)`.
    pub method: BtfFeatureMethod,
    pub seed: u64,
}

impl Node for BtfFeatures {
    const KIND: &'static str = "BtfFeatures";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Reduce a BTF to a multi-channel feature image (PCA, frontal view, greedy images)";
    const INPUTS: &'static [Port] = &[Port::new("btf", BTF_TYPES, "a BTF (any source)")];
    const OUTPUTS: &'static [Port] = &[Port::new("image", &["Image"], "per-texel feature vectors")];
    type Params = BtfFeaturesParams;

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let img = match btf_features_factors(source(ctx, "btf")?, &p.method, ctx.memory_budget()) {
            Some(img) => img?,
            None => btf_features(dense(ctx, "btf")?.as_ref(), &p.method, p.seed)?,
        };
        ctx.output("image", img);
        Ok(())
    }
}

pub struct AnalogySource;

impl Node for AnalogySource {
    const KIND: &'static str = "AnalogySource";
    const VERSION: u32 = 1;
    const DOC: &'static str =
        "Precompute an analogy source: appearance spaces, pyramids, kd-trees, k-coherence sets (cached)";
    const INPUTS: &'static [Port] = &[
        Port::new("feature", &["Image"], "source feature A (height + normals, one BTF image, ...)"),
        Port::new("appearance", &["Image"], "source appearance A' (e.g. BtfFeatures); default A").optional(),
    ];
    const OUTPUTS: &'static [Port] = &[Port::new("index", &["AnalogySource"], "the precomputed source")];
    type Params = SourceParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        p.validate().map_err(|e| ParamError::whole(e.to_string()))
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let a = ctx.input::<Image>("feature")?;
        let ap = ctx.input_opt::<Image>("appearance")?.unwrap_or(a);
        ctx.output("index", prepare_source(a, ap, p)?);
        Ok(())
    }
}

pub struct Analogy;

impl Node for Analogy {
    const KIND: &'static str = "Analogy";
    const VERSION: u32 = 2;
    const DOC: &'static str = "Multi-level image analogy: per target texel, the source texel to copy (a CoordMap)";
    const INPUTS: &'static [Port] = &[
        Port::new("source", &["AnalogySource"], "the precomputed source (node AnalogySource)"),
        Port::new("target", &["Image"], "edited target feature B, same channels as the source feature"),
    ];
    const OUTPUTS: &'static [Port] = &[Port::new("map", &["CoordMap"], "per target texel, a source texel")];
    type Params = AnalogyParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        p.validate_search().map_err(|e| ParamError::whole(e.to_string()))
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let idx = ctx.input::<SourceIndex>("source")?;
        let map = synthesize(idx, ctx.input::<Image>("target")?, p)?;
        ctx.output("map", map);
        Ok(())
    }
}

/// No parameters: the map says everything.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoParams {}

pub struct ApplyMap;

impl Node for ApplyMap {
    const KIND: &'static str = "ApplyMap";
    // 2: any source; a global factorization or DFMF stays factorized (its
    //    spatial coefficient rows are gathered); the output is an `AnyBtf`.
    const VERSION: u32 = 2;
    const DOC: &'static str = "Gather a BTF's reflectance functions through a CoordMap (the edited BTF, no refit; \
                               a factorized BTF stays factorized)";
    const INPUTS: &'static [Port] =
        &[Port::new("map", &["CoordMap"], "from Analogy"), Port::new("btf", BTF_TYPES, "the source BTF")];
    const OUTPUTS: &'static [Port] = &[Port::new(
        "btf",
        &["AnyBtf"],
        "the edited BTF at the map's size: factorized for a global factorization or DFMF, else dense",
    )];
    type Params = NoParams;

    fn run(_: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let map = ctx.input::<CoordMap>("map")?;
        let v = unwrap_any(ctx.value("btf").ok_or_else(|| NodeError::new("input `btf` is not connected"))?);
        let any = v.as_any();
        let out = if let Some(b) = any.downcast_ref::<Btf>() {
            AnyBtf::new(apply_to_btf(map, b)?)
        } else if let Some(d) = any.downcast_ref::<Dfmf>() {
            AnyBtf::new(apply_to_dfmf(map, d)?)
        } else if let Some(f) =
            any.downcast_ref::<Factorized>().map(|f| apply_to_factorized(map, f)).transpose()?.flatten()
        {
            AnyBtf::new(f)
        } else {
            let src = source(ctx, "btf")?;
            let needed =
                Btf::bytes_needed(map.width(), map.height(), src.views().len(), src.lights().len(), src.channels());
            if needed > ctx.memory_budget() {
                return Err(over_budget(ctx, "the gathered dense BTF", needed));
            }
            AnyBtf::new(apply_to_source(map, src, ctx.memory_budget())?)
        };
        ctx.output("btf", out);
        Ok(())
    }
}

pub struct ApplyMapImage;

impl Node for ApplyMapImage {
    const KIND: &'static str = "ApplyMapImage";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Gather any per-texel map (albedo, normals, height) through a CoordMap";
    const INPUTS: &'static [Port] =
        &[Port::new("map", &["CoordMap"], "from Analogy"), Port::new("image", &["Image"], "a map at the source size")];
    const OUTPUTS: &'static [Port] = &[Port::new("image", &["Image"], "the map at the target size")];
    type Params = NoParams;

    fn run(_: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let img = apply_to_image(ctx.input::<CoordMap>("map")?, ctx.input::<Image>("image")?)?;
        ctx.output("image", img);
        Ok(())
    }
}
