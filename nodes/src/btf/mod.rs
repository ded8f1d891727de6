//! The BTF data model: dense samples, direction samplings, and the
//! [`BtfSource`] view that dense and factorized BTFs share, so renders,
//! analogies and metrics work on either without densifying.

pub(crate) mod cached;
mod dense;
mod half;
mod sampling;
mod triangulation;

pub use cached::CachedBtf;
pub use dense::{Btf, DEFAULT_MEMORY_BUDGET};
pub use half::{HalfBtf, HalfError};
pub use sampling::{Direction, Sampling};
pub use triangulation::{Triangulation, Weights};

/// Anything that can produce BTF samples: a dense [`Btf`] or a compressed one.
/// Decoded values are in the output colour space (colour models undone).
pub trait BtfSource: Send + Sync {
    fn width(&self) -> usize;
    fn height(&self) -> usize;
    fn channels(&self) -> usize;
    fn views(&self) -> &Sampling;
    fn lights(&self) -> &Sampling;
    /// The `channels()` values of texel (x, y) under view `v` and light `l`.
    fn decode(&self, v: usize, l: usize, x: usize, y: usize, out: &mut [f32]);
    /// The whole image of view `v`, light `l`, pixel-interleaved
    /// (`out[(y W + x) C + c]`), `out.len() == W H C`.
    fn decode_image(&self, v: usize, l: usize, out: &mut [f32]);
}

/// Problems with BTF shapes and contents.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum BtfError {
    #[error("a BTF of {} would exceed the memory budget of {}", human_bytes(*needed), human_bytes(*budget))]
    OverBudget { needed: u64, budget: u64 },
    #[error("empty BTF shape: {width}x{height} texels, {views} views, {lights} lights, {channels} channels")]
    EmptyShape { width: usize, height: usize, views: usize, lights: usize, channels: usize },
    #[error("BTF data has {got} samples, its shape needs {expected}")]
    DataLength { expected: usize, got: usize },
    #[error("non-finite sample (NaN or Inf) at channel {channel}, texel ({x}, {y}), view {view}, light {light}")]
    NonFinite { channel: usize, x: usize, y: usize, view: usize, light: usize },
}

/// Bytes as a short human figure ("2.50 GiB").
pub fn human_bytes(b: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = b as f64;
    let mut u = 0;
    while v >= 1024.0 && u < UNITS.len() - 1 {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{b} B")
    } else {
        format!("{v:.2} {}", UNITS[u])
    }
}
