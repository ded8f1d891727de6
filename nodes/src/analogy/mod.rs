//! BTF analogies (dissertation ch. 8): propagate an edit of a low-dimensional
//! feature image (a height map, one BTF image, any picture) to the whole BTF.
//!
//! The pipeline is Algorithm 3 of the dissertation: the source feature `A`
//! and the source appearance `A'` (a dimensionality-reduced BTF, section 8.1,
//! see [`btf_features`]) are turned into appearance-space images
//! (Lefebvre-Hoppe, [`appearance_space`]); the edited target feature `B` is
//! projected onto the appearance space of `A`; a multi-level image analogy
//! (Hertzmann et al., Algorithm 2, with k-coherence search after Tong et al.)
//! finds for every target texel a source texel. The result is a [`CoordMap`]:
//! coordinates, not colours, so the same map gathers a dense BTF, the
//! per-texel coefficients of a factorized BTF, and any albedo, roughness,
//! normal or height map, keeping them all in sync without any refit.
//!
//! Precomputation ([`prepare_source`] -> [`SourceIndex`]: appearance spaces,
//! pyramids, kd-trees, k-coherence sets) is separate from [`synthesize`]; the
//! node `AnalogySource` makes it an engine value of its own, cached, so a
//! watch-mode edit of `B` pays only for the synthesis.

mod appearance;
mod coordmap;
mod features;
mod index_codec;
mod kdtree;
mod pca;
mod pyramid;
mod synthesis;

#[cfg(test)]
mod scenario;
#[cfg(test)]
mod tests;

pub use appearance::{appearance_space, AppearanceParams, AppearanceProjection};
pub use coordmap::{
    apply_to_btf, apply_to_dfmf, apply_to_factorized, apply_to_image, apply_to_rows, apply_to_source, CoordMap,
};
pub use features::{btf_features, btf_features_factors, height_features, BtfFeatureMethod};
pub use pca::{pca_rows, Pca};
pub use synthesis::{
    nearest_neighbour_transfer, prepare_source, synthesize, AnalogyParams, SearchMethod, SourceIndex, SourceParams,
};

use crate::image::Image;

/// Why an analogy step refused its inputs. Variants carry the numbers.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum AnalogyError {
    #[error("{what} is empty ({width}x{height} texels, {channels} channels)")]
    Empty { what: &'static str, width: usize, height: usize, channels: usize },
    #[error("{what} has a non-finite value (NaN or Inf) at texel ({x}, {y}), channel {channel}")]
    NonFinite { what: &'static str, x: usize, y: usize, channel: usize },
    #[error("{what} is {got_w}x{got_h} texels, expected {want_w}x{want_h}")]
    Size { what: &'static str, want_w: usize, want_h: usize, got_w: usize, got_h: usize },
    #[error("{what} has {got} channels, expected {want}")]
    Channels { what: &'static str, want: usize, got: usize },
    #[error("{what} has {got} values, expected {want}")]
    Length { what: &'static str, want: usize, got: usize },
    #[error("parameter `{name}` = {value} is out of range {range}")]
    Param { name: &'static str, value: f64, range: &'static str },
    #[error("eigendecomposition did not converge ({what})")]
    NoConvergence { what: &'static str },
    #[error("BTF: {0}")]
    Btf(#[from] crate::btf::BtfError),
    #[error("{0}")]
    Format(String),
}

/// Row-major index of (x, y) clamped into a `w x h` raster.
pub(crate) fn synthesis_clamp(x: isize, y: isize, w: usize, h: usize) -> usize {
    y.clamp(0, h as isize - 1) as usize * w + x.clamp(0, w as isize - 1) as usize
}

/// Errors unless `img` is non-empty and finite everywhere.
pub(crate) fn check_image(img: &Image, what: &'static str) -> Result<(), AnalogyError> {
    if img.width() == 0 || img.height() == 0 || img.channels() == 0 {
        return Err(AnalogyError::Empty { what, width: img.width(), height: img.height(), channels: img.channels() });
    }
    if let Some((x, y, channel)) = img.find_non_finite() {
        return Err(AnalogyError::NonFinite { what, x, y, channel });
    }
    Ok(())
}
