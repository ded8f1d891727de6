//! Values that flow between nodes. The engine treats them as opaque: it only
//! needs a type name (to check ports), a way to encode them for the disk
//! cache, and a registered decoder to bring them back.

use std::any::Any;
use std::collections::BTreeMap;
use std::fmt::Debug;
use std::sync::Arc;

/// A node output. Implemented by every domain value type.
pub trait Data: Any + Send + Sync + Debug {
    /// The port type name this value satisfies, e.g. `"Btf"`.
    fn type_name(&self) -> &'static str;
    /// Bytes for the disk cache; decoded by the [`Decoder`] registered under
    /// the same type name. Must be deterministic: same value, same bytes.
    fn encode(&self, out: &mut Vec<u8>);
    fn as_any(&self) -> &dyn Any;
}

/// A shared, immutable node output.
pub type Value = Arc<dyn Data>;

/// Turns cache bytes back into a value; an error means a corrupt or stale entry.
pub type Decoder = fn(&[u8]) -> Result<Value, CodecError>;

/// A cache entry that could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("cannot decode cached {type_name}: {reason}")]
pub struct CodecError {
    pub type_name: String,
    pub reason: String,
}

impl CodecError {
    pub fn new(type_name: &str, reason: impl Into<String>) -> Self {
        Self { type_name: type_name.to_string(), reason: reason.into() }
    }
}

/// Named figures a node reports: RMSE, ratios, seconds, counts. A `BTreeMap`
/// so that reports and hashes never depend on insertion order.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Metrics(pub BTreeMap<String, f64>);

impl Metrics {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn set(&mut self, name: &str, value: f64) -> &mut Self {
        self.0.insert(name.to_string(), value);
        self
    }
    pub fn get(&self, name: &str) -> Option<f64> {
        self.0.get(name).copied()
    }

    /// Whether a metric is a measured time, by the naming convention every
    /// node follows: `*_seconds`, `*_ms`, `*_ns` or `*_ns_per_*`. Times are
    /// noisy, so reports keep them apart from the exact figures and
    /// `meso run --check` and assertions ignore them unless asked.
    pub fn is_timing(name: &str) -> bool {
        name.ends_with("_seconds") || name.ends_with("_ms") || name.ends_with("_ns") || name.contains("_ns_per_")
    }

    /// The figures that are not timings (see [`Metrics::is_timing`]).
    pub fn exact(&self) -> impl Iterator<Item = (&str, f64)> {
        self.0.iter().filter(|(k, _)| !Self::is_timing(k)).map(|(k, v)| (k.as_str(), *v))
    }
}

impl Data for Metrics {
    fn type_name(&self) -> &'static str {
        "Metrics"
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let mut w = crate::codec::Writer::new(out);
        w.u64(self.0.len() as u64);
        for (k, v) in &self.0 {
            w.str(k);
            w.f64(*v);
        }
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

impl Metrics {
    pub fn decode(bytes: &[u8]) -> Result<Value, CodecError> {
        let mut r = crate::codec::Reader::new(bytes, "Metrics");
        let n = r.len(16)?;
        let mut m = BTreeMap::new();
        for _ in 0..n {
            let k = r.string()?;
            m.insert(k, r.f64()?);
        }
        r.finish()?;
        Ok(Arc::new(Metrics(m)))
    }
}
