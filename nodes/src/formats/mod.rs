//! File formats: the Bonn `.btf` containers (DFMF factorized, BDIF raw, FMF
//! read), the image archives of the UBO2003/ATRIUM and UTIA databases, image
//! stacks with a RON manifest, and image files (PNG, JPEG, EXR, Radiance HDR)
//! for feature maps and previews. The layouts are specified in
//! `shared/formats/bonn-btf.md`; section numbers below refer to it.
//!
//! Conventions shared by every reader:
//! - **Channel order is RGB.** The Python peers (btf-extractor) return BGR;
//!   Meso never does.
//! - **Rows are in stored order**, row 0 first (btflib's convention, bonn-btf.md §4.4);
//!   btf.hh/btf-extractor mirror rows, Meso does not.
//! - **8-bit images are sRGB-decoded by default** (JPEG/PNG camera output),
//!   switchable with [`ReadOptions::srgb_8bit`]; 16-bit PNG is read linearly
//!   by default and keeps its 16-bit precision; float images (EXR, HDR) are
//!   linear as stored.
//! - **Negative values** (from float images or colour-model decoding) are kept
//!   by default; [`NegativePolicy`] can clamp them or make them an error.
//! - **No silent precision loss:** f16 sources widen exactly to f32; writing
//!   f16 (DFMF/BDIF scalars) or 8/16-bit PNG is an explicit choice of the caller.
//! - Readers check every count against the bytes left before allocating and
//!   report bad data as a [`FormatError`], never a panic.

mod archive;
mod bdif;
mod bdif_file;
mod bin;
mod bonn;
mod describe;
mod dfmf;
mod fmf;
mod hdr;
mod image_io;
mod panels;
mod srgb;

pub use archive::{
    read_angle_archive, read_angle_dir, read_image_stack, stack_members, write_image_stack, ArchiveOptions, StackEntry,
    StackFormat, StackManifest,
};
pub use bdif::{encode_bdif, read_bdif, read_bdif_bytes, write_bdif, write_bdif_source};
pub use bdif_file::{BdifFile, FileIdentity};
pub use bonn::{BtfMeta, Signature};
pub use describe::describe;
pub use dfmf::{
    encode_dfmf, read_dfmf, read_dfmf_bytes, write_dfmf, ColorModel, Dfmf, DfmfChannel, DfmfParts, Factors, Scalar,
};
pub use fmf::{read_fmf, read_fmf_bytes, Fmf};
pub use hdr::{decode_hdr, HdrOrientation};
pub use image_io::{
    check_image_file, decode_image_bytes, encode_exr, encode_png, read_image, write_exr, write_png, ImageKind,
    NegativePolicy, PngOptions, ReadOptions, MAX_IMAGE_BYTES, MAX_IMAGE_FILE_BYTES,
};
pub use srgb::{linear_to_srgb, srgb_to_linear};

use crate::btf::BtfError;

/// Everything that can go wrong reading or writing a file. Variants carry the
/// numbers so that messages say what was expected and what was found.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("i/o error: {0}")]
    Stream(#[from] std::io::Error),
    #[error("not a supported file: signature {found:?}")]
    Signature { found: String },
    #[error("expected a {expected} file, found signature {found}")]
    WrongKind { expected: &'static str, found: String },
    #[error("file truncated: {what} needs {needed} bytes at offset {offset}, only {left} left")]
    Truncated { what: String, offset: u64, needed: u64, left: u64 },
    #[error("{what}: count {count} needs {needed} bytes but only {left} bytes are left in the file")]
    TooLarge { what: String, count: u64, needed: u64, left: u64 },
    #[error("meta block declares {declared} bytes but {consumed} were read")]
    MetaSize { declared: u64, consumed: u64 },
    #[error("view {view} has {count} lights, view 0 has {first}; all views must have the same light count")]
    LightCount { view: usize, count: u64, first: u64 },
    #[error("{what}: expected {expected}, found {found}")]
    Mismatch { what: String, expected: u64, found: u64 },
    #[error("unsupported scalar size {0} (2 = f16, 4 = f32, 8 = f64)")]
    ScalarSize(u8),
    #[error("colour model {code} is not supported (supported: 0 RGB, 1 YUV, 3 PCA, 4 YCoCg, 9, 10, 11, 12)")]
    ColorModel { code: i32 },
    #[error("colour model {code} needs 3 channels, the file has {channels}")]
    ColorChannels { code: i32, channels: usize },
    #[error("{count} trailing bytes after the end of the data at offset {offset}")]
    Trailing { count: u64, offset: u64 },
    #[error("FMF extension version {0} is not supported (must be below 3)")]
    ExtensionVersion(u8),
    #[error("BDIF compression {0} is not supported (0 full and 2 sparse are)")]
    Compression(u8),
    #[error("{what}: {reason}")]
    Invalid { what: String, reason: String },
    #[error(
        "image {what}: {width} x {height} x {channels} f32 samples need {needed} bytes, more than the limit of {limit}"
    )]
    ImageTooLarge { what: String, width: u64, height: u64, channels: u64, needed: u64, limit: u64 },
    #[error("image {what}: {reason}")]
    Image { what: String, reason: String },
    #[error("zip archive: {0}")]
    Zip(String),
    #[error("{what}: {first} and {second} have the same angles")]
    Duplicate { what: String, first: String, second: String },
    #[error("{what}: no image for view (theta {view_theta}, phi {view_phi}) and light (theta {light_theta}, phi {light_phi})")]
    Missing { what: String, view_theta: f64, view_phi: f64, light_theta: f64, light_phi: f64 },
    #[error("{what}: non-finite value (NaN or Inf) at x {x}, y {y}, channel {c}")]
    NonFinite { what: String, x: usize, y: usize, c: usize },
    #[error("{what}: negative value {value} at x {x}, y {y}, channel {c}")]
    Negative { what: String, value: f32, x: usize, y: usize, c: usize },
    #[error("{0}")]
    Unsupported(String),
    #[error("{0}")]
    Btf(#[from] BtfError),
}

impl FormatError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        FormatError::Io { path: path.display().to_string(), source }
    }
    pub(crate) fn invalid(what: impl Into<String>, reason: impl Into<String>) -> Self {
        FormatError::Invalid { what: what.into(), reason: reason.into() }
    }
    pub(crate) fn image(what: impl Into<String>, reason: impl std::fmt::Display) -> Self {
        FormatError::Image { what: what.into(), reason: reason.to_string() }
    }
}

/// Reads a whole file, naming the path in the error.
pub(crate) fn read_file(path: &std::path::Path) -> Result<Vec<u8>, FormatError> {
    read_file_within(path, u64::MAX)
}

/// Reads a regular file of at most `limit` bytes. Directories, FIFOs and
/// devices are refused by type before opening (a FIFO blocks, `/dev/zero`
/// never ends), a longer file before reading it.
pub fn read_file_within(path: &std::path::Path, limit: u64) -> Result<Vec<u8>, FormatError> {
    use std::io::Read;
    let len = regular_len(path)?;
    if len > limit {
        return Err(FormatError::invalid(
            path.display().to_string(),
            format!("{len} bytes, more than the {limit} allowed"),
        ));
    }
    let f = std::fs::File::open(path).map_err(|e| FormatError::io(path, e))?;
    let mut b = Vec::with_capacity(len as usize);
    f.take(limit.saturating_add(1)).read_to_end(&mut b).map_err(|e| FormatError::io(path, e))?;
    if b.len() as u64 > limit {
        return Err(FormatError::invalid(path.display().to_string(), format!("grew past the {limit} bytes allowed")));
    }
    Ok(b)
}

/// The length of a regular file; an error naming what it is otherwise.
pub fn regular_len(path: &std::path::Path) -> Result<u64, FormatError> {
    let m = std::fs::metadata(path).map_err(|e| FormatError::io(path, e))?;
    match meso_engine::fsutil::not_regular(&m) {
        None => Ok(m.len()),
        Some(kind) => Err(FormatError::invalid(path.display().to_string(), format!("is {kind}, not a regular file"))),
    }
}

/// Writes bytes to a file, naming the path in the error. Node adapters should
/// prefer the engine's atomic `Ctx::write_file` with the `encode_*` functions.
pub(crate) fn write_file(path: &std::path::Path, bytes: &[u8]) -> Result<(), FormatError> {
    std::fs::write(path, bytes).map_err(|e| FormatError::io(path, e))
}

#[cfg(test)]
mod tests;
