//! Pieces several adapters share: direction samplings as recipes spell
//! them, and viewing any BTF-like value as a [`BtfSource`].

use crate::btf::{BtfSource, Direction, Sampling};
use meso_engine::{NodeError, ParamError, Value};
use serde::{Deserialize, Serialize};

/// Port types that can be viewed as a [`BtfSource`].
pub const BTF_TYPES: &[&str] = &["Btf", "Factorized", "Dfmf"];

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

/// Views a BTF-like value (dense, factorized, DFMF) as a sample source.
pub fn as_source(v: &Value) -> Option<&dyn BtfSource> {
    let any = v.as_any();
    if let Some(b) = any.downcast_ref::<crate::Btf>() {
        return Some(b);
    }
    if let Some(f) = any.downcast_ref::<crate::factorize::Factorized>() {
        return Some(f);
    }
    if let Some(d) = any.downcast_ref::<crate::formats::Dfmf>() {
        return Some(d);
    }
    if let Some(c) = any.downcast_ref::<crate::btf::CachedBtf>() {
        return Some(c);
    }
    None
}

/// Input `port` as a sample source, or a node error naming the port.
pub fn source<'a>(ctx: &'a meso_engine::Ctx, port: &str) -> Result<&'a dyn BtfSource, NodeError> {
    let v = ctx.value(port).ok_or_else(|| NodeError::new(format!("input `{port}` is not connected")))?;
    as_source(v).ok_or_else(|| NodeError::new(format!("input `{port}` holds a {}, not a BTF", v.type_name())))
}
