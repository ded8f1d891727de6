//! Meso's domain: BTF data and its file formats, synthetic ground truth,
//! compression, local frames, height maps, analogies, interpolation and
//! procedural crack patterns. Each module holds its algorithms as plain
//! functions on plain types; node adapters for the engine are thin.

pub mod analogy;
pub mod btf;
pub mod image;
pub mod render;
pub mod rng;
pub mod synth;

pub use btf::{Btf, BtfError, BtfSource, Direction, Sampling};
pub use image::Image;
pub mod values;
