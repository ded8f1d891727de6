//! Pieces several adapters share: direction samplings as recipes spell
//! them, and viewing any BTF-like value as a [`BtfSource`].

use crate::btf::{human_bytes, BtfSource, Direction, Sampling};
use meso_engine::{NodeError, ParamError, Value};
use serde::{Deserialize, Serialize};
use std::any::Any;
use std::borrow::Cow;

/// Port types that can be viewed as a [`BtfSource`]: every BTF-reading
/// port takes all of them. Kept in step with [`SOURCES`] (tested).
pub const BTF_TYPES: &[&str] = &["Btf", "Factorized", "Dfmf", "BdifFile", "AnyBtf"];

type View = fn(&dyn Any) -> Option<&dyn BtfSource>;

fn view<T: BtfSource + 'static>(a: &dyn Any) -> Option<&dyn BtfSource> {
    a.downcast_ref::<T>().map(|t| t as &dyn BtfSource)
}

/// Per port type name, how its values are seen as a source: one lookup by
/// the value's type name (the engine stays BTF-agnostic; a new source type
/// is one line here and one in [`BTF_TYPES`]).
const SOURCES: &[(&str, View)] = &[
    // A dense BTF is either in memory or read from its cache object.
    ("Btf", |a| view::<crate::Btf>(a).or_else(|| view::<crate::btf::CachedBtf>(a))),
    ("Factorized", view::<crate::factorize::Factorized>),
    ("Dfmf", view::<crate::formats::Dfmf>),
    ("BdifFile", view::<crate::formats::BdifFile>),
    ("AnyBtf", |a| a.downcast_ref::<AnyBtf>().and_then(|b| as_source(&b.0))),
];

/// Decoders of the value types an [`AnyBtf`] can hold.
const DECODERS: &[(&str, meso_engine::Decoder)] = &[
    ("Btf", crate::Btf::decode_value),
    ("Factorized", crate::factorize::Factorized::decode_value),
    ("Dfmf", crate::formats::Dfmf::decode_value),
    ("BdifFile", crate::formats::BdifFile::decode_value),
];

/// The output of nodes whose result keeps the representation of their
/// input (`LoadBtf`: a file-backed, factorized or dense BTF by the file;
/// `ApplyMap`: factorized stays factorized). The engine checks one type
/// per port; this is it, and every BTF port takes it.
#[derive(Debug, Clone)]
pub struct AnyBtf(pub Value);

impl AnyBtf {
    pub fn new(v: impl meso_engine::Data) -> Self {
        Self(std::sync::Arc::new(v))
    }
    /// Decoder registered with the engine for the disk cache.
    pub fn decode_value(bytes: &[u8]) -> Result<Value, meso_engine::CodecError> {
        let mut r = meso_engine::codec::Reader::new(bytes, "AnyBtf");
        let name = r.string()?;
        let inner = r.bytes()?;
        r.finish()?;
        let (_, decode) = DECODERS
            .iter()
            .find(|(n, _)| *n == name)
            .ok_or_else(|| meso_engine::CodecError::new("AnyBtf", format!("unknown inner type {name}")))?;
        Ok(std::sync::Arc::new(AnyBtf(decode(inner)?)))
    }
}

impl meso_engine::Data for AnyBtf {
    fn type_name(&self) -> &'static str {
        "AnyBtf"
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let mut inner = Vec::new();
        self.0.encode(&mut inner);
        let mut w = meso_engine::codec::Writer::new(out);
        w.str(self.0.type_name());
        w.bytes(&inner);
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// The value inside an [`AnyBtf`], or `v` itself.
pub fn unwrap_any(v: &Value) -> &Value {
    match v.as_any().downcast_ref::<AnyBtf>() {
        Some(a) => unwrap_any(&a.0),
        None => v,
    }
}

/// A direction sampling in a recipe: `Bonn81`, `Dome151`,
/// `Rings(rings: 3, max_theta_deg: 60.0)` or `Custom([(theta_deg: 0, phi_deg: 0), ...])`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub enum SamplingSpec {
    #[default]
    Bonn81,
    Dome151,
    Rings {
        rings: usize,
        max_theta_deg: f64,
    },
    Custom(Vec<Direction>),
}

impl SamplingSpec {
    pub fn build(&self) -> Sampling {
        match self {
            SamplingSpec::Bonn81 => Sampling::bonn81(),
            SamplingSpec::Dome151 => Sampling::dome151(),
            SamplingSpec::Rings { rings, max_theta_deg } => Sampling::rings(*rings, *max_theta_deg),
            SamplingSpec::Custom(d) => Sampling::custom("custom", d.clone()),
        }
    }

    /// Load-time check; `field` is the recipe field name.
    pub fn check(&self, field: &str) -> Result<(), ParamError> {
        let bad = |m: String| Err(ParamError::field(field, m));
        match self {
            SamplingSpec::Rings { rings, max_theta_deg } => {
                if *rings == 0 || *rings > 64 {
                    return bad(format!("rings must be in 1..=64, got {rings}"));
                }
                if !(max_theta_deg.is_finite() && *max_theta_deg > 0.0 && *max_theta_deg < 90.0) {
                    return bad(format!("max_theta_deg must be in (0, 90), got {max_theta_deg}"));
                }
                Ok(())
            }
            SamplingSpec::Custom(d) if d.is_empty() => bad("a custom sampling needs at least one direction".into()),
            SamplingSpec::Custom(d) => match d.iter().find(|d| !(d.theta_deg >= 0.0 && d.theta_deg < 90.0)) {
                Some(x) => bad(format!("theta_deg must be in [0, 90), got {}", x.theta_deg)),
                None => Ok(()),
            },
            _ => Ok(()),
        }
    }
}

/// Views a BTF-like value (dense, factorized, DFMF, file-backed) as a source.
pub fn as_source(v: &Value) -> Option<&dyn BtfSource> {
    let (_, view) = SOURCES.iter().find(|(name, _)| *name == v.type_name())?;
    view(v.as_any())
}

/// Input `port` as a sample source, or a node error naming the port.
pub fn source<'a>(ctx: &'a meso_engine::Ctx, port: &str) -> Result<&'a dyn BtfSource, NodeError> {
    let v = ctx.value(port).ok_or_else(|| NodeError::new(format!("input `{port}` is not connected")))?;
    as_source(v).ok_or_else(|| NodeError::new(format!("input `{port}` holds a {}, not a BTF", v.type_name())))
}

/// Input `port` as a dense BTF: borrowed when it is one, else every sample
/// read through the source within the context's memory budget, or one line
/// naming the node, the size it needed and the budget.
pub fn dense<'a>(ctx: &'a meso_engine::Ctx, port: &str) -> Result<Cow<'a, crate::Btf>, NodeError> {
    let src = source(ctx, port)?;
    if let Some(b) = ctx.value(port).and_then(|v| unwrap_any(v).as_any().downcast_ref::<crate::Btf>()) {
        return Ok(Cow::Borrowed(b));
    }
    densify_within(ctx, src, port).map(Cow::Owned)
}

/// [`dense`] of an optional port.
pub fn dense_opt<'a>(ctx: &'a meso_engine::Ctx, port: &str) -> Result<Option<Cow<'a, crate::Btf>>, NodeError> {
    if ctx.value(port).is_none() {
        return Ok(None);
    }
    dense(ctx, port).map(Some)
}

/// Bytes of `src` as a dense f32 BTF.
pub fn dense_bytes(src: &dyn BtfSource) -> u64 {
    crate::Btf::bytes_needed(src.width(), src.height(), src.views().len(), src.lights().len(), src.channels())
}

/// Bytes of the dense copy a node makes of `src` (none for a dense input).
pub fn copy_bytes(src: &dyn BtfSource) -> u64 {
    if src.storage() == crate::btf::Storage::Dense {
        0
    } else {
        dense_bytes(src)
    }
}

/// `src` densified within the context's budget, or the one-line refusal.
pub fn densify_within(ctx: &meso_engine::Ctx, src: &dyn BtfSource, what: &str) -> Result<crate::Btf, NodeError> {
    let needed =
        crate::Btf::bytes_needed(src.width(), src.height(), src.views().len(), src.lights().len(), src.channels());
    let budget = ctx.memory_budget();
    if needed > budget {
        return Err(over_budget(ctx, &format!("a dense copy of `{what}`"), needed));
    }
    crate::Btf::from_source(src, budget).map_err(|e| NodeError::new(format!("{}: {e}", ctx.node_name())))
}

/// The one-line budget refusal: node, what it needed, the budget.
pub fn over_budget(ctx: &meso_engine::Ctx, what: &str, needed: u64) -> NodeError {
    NodeError::new(format!(
        "{}: {what} needs {}, over the memory budget of {} (raise --memory-budget or use a streaming method)",
        ctx.node_name(),
        human_bytes(needed),
        human_bytes(ctx.memory_budget())
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_btf_port_type_has_a_source_view() {
        let names: Vec<&str> = SOURCES.iter().map(|(n, _)| *n).collect();
        assert_eq!(names, BTF_TYPES);
    }
}
