//! Values that flow between nodes. The engine treats them as opaque: it only
//! needs a type name (to check ports), a way to encode them for the disk
//! cache, and a registered decoder to bring them back.

use std::any::Any;
use std::collections::BTreeMap;
use std::fmt::Debug;
use std::io::{self, Write};
use std::sync::Arc;

/// A node output. Implemented by every domain value type.
pub trait Data: Any + Send + Sync + Debug {
    /// The port type name this value satisfies, e.g. `"Btf"`.
    fn type_name(&self) -> &'static str;
    /// Bytes for the disk cache; decoded by the [`Decoder`] registered under
    /// the same type name. Must be deterministic: same value, same bytes.
    fn encode(&self, out: &mut Vec<u8>);
    fn as_any(&self) -> &dyn Any;

    /// Streams the same bytes as [`Data::encode`] into `w`. The engine hashes
    /// and stores values through this, so a large value that overrides it
    /// (writing in bounded chunks) is never copied whole. The default encodes
    /// into a buffer first.
    fn encode_to(&self, w: &mut dyn Write) -> io::Result<()> {
        let mut buf = Vec::new();
        self.encode(&mut buf);
        w.write_all(&buf)
    }

    /// The bytes of the content hash dependents see, when they are not the
    /// encoding: a value that carries noise (measured times) writes only the
    /// part that identifies it and returns `Some`, so a re-run that
    /// reproduces it exactly leaves its dependents' keys unchanged. `None`
    /// (the default): the content hash covers the encoding.
    fn identity_to(&self, _w: &mut dyn Write) -> Option<io::Result<()>> {
        None
    }

    /// Bytes the value holds in memory, for the bounded in-memory cache and
    /// the scheduler. The default (0) marks a small value; large value types
    /// must override it. A file-backed value counts what it keeps resident.
    fn resident_bytes(&self) -> u64 {
        0
    }
}

/// A shared, immutable node output.
pub type Value = Arc<dyn Data>;

/// Turns cache bytes back into a value; an error means a corrupt or stale entry.
pub type Decoder = fn(&[u8]) -> Result<Value, CodecError>;

/// An object of the disk cache opened for positioned reads: the payload is
/// the `len` bytes at `offset` of `file`, already checked against its
/// content hash. A [`FileDecoder`] keeps the file and reads on demand.
#[derive(Debug)]
pub struct ObjectFile {
    pub file: std::fs::File,
    pub offset: u64,
    pub len: u64,
    pub path: std::path::PathBuf,
}

impl ObjectFile {
    /// Reads exactly `buf.len()` payload bytes starting at payload offset `at`.
    pub fn read_at(&self, at: u64, buf: &mut [u8]) -> io::Result<()> {
        use std::os::unix::fs::FileExt;
        if at.checked_add(buf.len() as u64).is_none_or(|end| end > self.len) {
            return Err(io::Error::new(io::ErrorKind::UnexpectedEof, "read past the end of the cached payload"));
        }
        self.file.read_exact_at(buf, self.offset + at)
    }
}

/// Opens a cached value file-backed instead of decoding it into memory
/// (registered with [`crate::Registry::register_file_decoder`]).
pub type FileDecoder = fn(ObjectFile) -> Result<Value, CodecError>;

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
    /// Only the exact figures identify the metrics; timings stay in the
    /// value (reports show them) but out of the hash dependents are keyed on.
    fn identity_to(&self, w: &mut dyn Write) -> Option<io::Result<()>> {
        let exact: Vec<(&str, f64)> = self.exact().collect();
        let mut buf = Vec::new();
        let mut cw = crate::codec::Writer::new(&mut buf);
        cw.u64(exact.len() as u64);
        for (k, v) in exact {
            cw.str(k);
            cw.f64(v);
        }
        Some(w.write_all(&buf))
    }
    fn resident_bytes(&self) -> u64 {
        self.0.keys().map(|k| k.len() as u64 + 48).sum()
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
