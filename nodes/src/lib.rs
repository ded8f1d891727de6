//! Meso's domain: BTF data and its file formats, synthetic ground truth,
//! compression, local frames, height maps, analogies, interpolation and
//! procedural crack patterns. Each module holds its algorithms as plain
//! functions on plain types; node adapters for the engine are thin.

pub mod adapters;
pub mod align;
pub mod analogy;
pub mod btf;
pub mod crack;
pub mod decorrelate;
pub mod factorize;
pub mod formats;
pub mod height;
pub mod image;
pub mod interpolate;
pub mod linalg;
pub mod render;
pub mod report;
pub mod rng;
pub mod sh;
pub mod synth;
pub mod values;
pub(crate) mod vec3;

pub use adapters::register;
pub use btf::{Btf, BtfError, BtfSource, Direction, Sampling};
pub use image::Image;
