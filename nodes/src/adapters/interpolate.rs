//! Nodes `Interpolate` (analogy-driven or naive blend of several BTFs,
//! dissertation §9.1) and `MaterialDb` (the shared compressed database the
//! blend can decode from). Inputs whose weight falls below the threshold
//! are declared unused, so the engine never computes what only they need.

use super::common::{as_source, BTF_TYPES};
use crate::analogy::CoordMap;
use crate::interpolate::{
    blend_aligned, blend_naive, resolve_weights, Aligned, Contribution, DbParams, MaterialDb, WeightOptions, WeightSpec,
};
use crate::BtfSource;
use meso_engine::{Ctx, Metrics, Node, NodeError, ParamError, Port, Value};
use serde::{Deserialize, Serialize};

/// How the inputs are blended.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Mode {
    /// Each BTF gathered through its map onto the common feature map (default).
    #[default]
    Aligned,
    /// Texel by texel, for comparison (blurs the meso-structure); maps are not read.
    Naive,
}

/// Recipe parameters of `Interpolate`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InterpolateParams {
    /// `Weights([0.5, 0.3, 0.2])` or `Traits(scores: [[..], ..], sliders: [..], width: 0.5)`, one per material.
    pub weights: WeightSpec,
    /// Relative |weight| below which a material is skipped. Default 0.01; `[0, 1)`.
    #[serde(default = "threshold")]
    pub threshold: f64,
    /// Divide the kept weights by their sum. Default true.
    #[serde(default = "yes")]
    pub normalize: bool,
    /// Accept negative weights (extrapolation). Default false.
    #[serde(default)]
    pub allow_negative: bool,
    #[serde(default)]
    pub mode: Mode,
}

fn threshold() -> f64 {
    WeightOptions::default().threshold
}
fn yes() -> bool {
    true
}

impl InterpolateParams {
    fn options(&self) -> WeightOptions {
        WeightOptions { threshold: self.threshold, normalize: self.normalize, allow_negative: self.allow_negative }
    }
    fn count(&self) -> usize {
        match &self.weights {
            WeightSpec::Weights(w) => w.len(),
            WeightSpec::Traits { scores, .. } => scores.len(),
        }
    }
    fn contributions(&self) -> Result<Vec<Contribution>, String> {
        resolve_weights(&self.weights, &self.options(), self.count()).map_err(|e| e.to_string())
    }
}

pub struct Interpolate;

impl Node for Interpolate {
    const KIND: &'static str = "Interpolate";
    const VERSION: u32 = 1;
    const DOC: &'static str =
        "Blend several BTFs aligned to one feature map by their analogy maps (or naively); low weights are left out";
    const INPUTS: &'static [Port] = &[
        Port::new("btfs", BTF_TYPES, "the materials (dense or factorized), one per weight; or give `db`")
            .many()
            .optional(),
        Port::new("db", &["MaterialDb"], "a shared compressed database of the materials, instead of `btfs`").optional(),
        Port::new("maps", &["CoordMap"], "per material its Analogy map onto the common feature map (mode Aligned)")
            .many()
            .optional(),
    ];
    const OUTPUTS: &'static [Port] = &[
        Port::new("btf", &["Btf"], "the interpolated BTF (the maps' size; naive: the inputs' size)"),
        Port::new("metrics", &["Metrics"], "materials, contributing, skipped, weight_<i>"),
    ];
    type Params = InterpolateParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        p.contributions().map(|_| ()).map_err(|e| ParamError::field("weights", e))
    }

    fn unused_inputs(p: &Self::Params, port: &str, bound: usize) -> Result<Vec<usize>, String> {
        if port == "db" {
            return Ok(Vec::new());
        }
        if bound != p.count() {
            return Err(format!("{bound} references for {} weights (one per material)", p.count()));
        }
        if port == "maps" && p.mode == Mode::Naive {
            return Ok((0..bound).collect());
        }
        let kept = p.contributions()?;
        Ok((0..bound).filter(|i| !kept.iter().any(|c| c.index == *i)).collect())
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let kept = p.contributions().map_err(NodeError::new)?;
        let db = ctx.input_opt::<MaterialDb>("db")?;
        let btfs = ctx.values("btfs");
        let db_materials: Vec<_>;
        let materials: Vec<&dyn BtfSource> = match db {
            Some(_) if !btfs.is_empty() => return Err(NodeError::new("give either `btfs` or `db`, not both")),
            Some(db) => {
                if db.materials() != p.count() {
                    return Err(NodeError::new(format!(
                        "the database holds {} materials for {} weights",
                        db.materials(),
                        p.count()
                    )));
                }
                db_materials = kept.iter().map(|c| db.material(c.index)).collect::<Result<_, _>>()?;
                db_materials.iter().map(|m| m as &dyn BtfSource).collect()
            }
            None => {
                // The engine dropped the skipped ones: the rest are the kept materials, in order.
                expect_kept("btfs", btfs.len(), kept.len())?;
                btfs.iter().map(reflectance).collect::<Result<_, _>>()?
            }
        };
        let budget = ctx.memory_budget();
        if let Some(first) = materials.first() {
            let (w, h) = match p.mode {
                Mode::Naive => (first.width(), first.height()),
                Mode::Aligned => ctx
                    .values("maps")
                    .first()
                    .and_then(|v| v.as_any().downcast_ref::<CoordMap>())
                    .map_or((first.width(), first.height()), |m| (m.width(), m.height())),
            };
            let needed = crate::Btf::bytes_needed(w, h, first.views().len(), first.lights().len(), first.channels());
            if needed > budget {
                return Err(super::common::over_budget(ctx, "the blended dense BTF", needed));
            }
        }
        let btf = match p.mode {
            Mode::Naive => {
                let inputs: Vec<_> = materials.iter().zip(&kept).map(|(m, c)| (*m, c.weight)).collect();
                blend_naive(&inputs, budget)?
            }
            Mode::Aligned => {
                let maps = ctx.values("maps");
                expect_kept("maps", maps.len(), kept.len())?;
                let maps: Vec<&CoordMap> = maps
                    .iter()
                    .map(|v| {
                        v.as_any().downcast_ref::<CoordMap>().ok_or_else(|| NodeError::new("maps: not a CoordMap"))
                    })
                    .collect::<Result<_, _>>()?;
                let inputs: Vec<Aligned> = (0..kept.len())
                    .map(|i| Aligned { material: materials[i], map: maps[i], weight: kept[i].weight })
                    .collect();
                blend_aligned(&inputs, budget)?
            }
        };
        let mut m = Metrics::new();
        m.set("materials", p.count() as f64)
            .set("contributing", kept.len() as f64)
            .set("skipped", (p.count() - kept.len()) as f64);
        for c in &kept {
            m.set(&format!("weight_{}", c.index), c.weight);
        }
        ctx.output("btf", btf);
        ctx.output("metrics", m);
        Ok(())
    }
}

fn expect_kept(port: &str, got: usize, want: usize) -> Result<(), NodeError> {
    if got != want {
        return Err(NodeError::new(format!("input `{port}` holds {got} values for {want} contributing materials")));
    }
    Ok(())
}

fn reflectance(v: &Value) -> Result<&dyn BtfSource, NodeError> {
    as_source(v).ok_or_else(|| NodeError::new(format!("input `btfs` holds a {}, not a BTF", v.type_name())))
}

pub struct MaterialDbNode;

impl Node for MaterialDbNode {
    const KIND: &'static str = "MaterialDb";
    const VERSION: u32 = 1;
    const DOC: &'static str =
        "Shared compressed database of related BTFs (per-material SVD, inter-material clustering, per-cluster PCA)";
    const INPUTS: &'static [Port] =
        &[Port::new("btfs", BTF_TYPES, "the materials: same channels and samplings, any sizes").many()];
    const OUTPUTS: &'static [Port] = &[
        Port::new("db", &["MaterialDb"], "the database"),
        Port::new(
            "metrics",
            &["Metrics"],
            "shared_bytes, separate_bytes (each material alone), ratio, raw_bytes, shared_rmse, separate_rmse",
        ),
    ];
    type Params = DbParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        p.validate().map_err(|e| ParamError::whole(e.to_string()))
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let materials: Vec<&dyn BtfSource> = ctx.values("btfs").iter().map(reflectance).collect::<Result<_, _>>()?;
        // the build holds each material's texel rows as a dense matrix
        let needed = materials
            .iter()
            .map(|m| (m.texel_count() * m.channels() * m.angular_count()) as u64 * 4)
            .fold(0u64, u64::saturating_add);
        if needed > ctx.memory_budget() {
            return Err(super::common::over_budget(ctx, "the materials' texel rows", needed));
        }
        let (db, r) = MaterialDb::build_with_report(&materials, p)?;
        let mut m = Metrics::new();
        m.set("shared_bytes", r.shared_bytes as f64)
            .set("separate_bytes", r.separate_bytes as f64)
            .set("ratio", r.ratio())
            .set("raw_bytes", r.raw_bytes as f64)
            .set("shared_rmse", r.shared_rmse)
            .set("separate_rmse", r.separate_rmse)
            .set("clusters", db.clusters() as f64);
        ctx.output("db", db);
        ctx.output("metrics", m);
        Ok(())
    }
}
