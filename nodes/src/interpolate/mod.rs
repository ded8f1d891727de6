//! Analogy-driven BTF interpolation (dissertation ch. 9.1). Blending BTFs
//! texel by texel blurs their meso-structure, because the bumps and cracks
//! of the inputs sit in different places. Instead every BTF is first made
//! to follow one common feature map with a BTF analogy (its [`CoordMap`]),
//! and only the aligned reflectance is blended with the user's weights, so
//! the structure stays that of the common map while the micro-scale
//! reflectance becomes a mix ("a little more glossy, a little more red").
//!
//! * [`resolve_weights`]: weights given directly or from per-material trait
//!   scores and trait sliders; inputs below a threshold are skipped (the
//!   node adapter declares them unused, so the engine never computes them).
//! * [`blend_aligned`] gathers each contributing material through its map
//!   and sums; [`blend_naive`] is the per-texel blend, for comparison.
//! * [`MaterialDb`]: the shared compressed database of §9.1 (per-material
//!   SVD, inter-material spatial clustering, per-cluster factorization);
//!   its materials are [`BtfSource`]s like dense and factorized BTFs.
//!
//! Rendering is linear in the BRDF, so for BTFs synthesized with BRDFs f_i
//! the ideal result on the common height field H is `Synth(H, sum w_i f_i)`;
//! the tests hold the aligned blend to that truth. On three 64x64 synthetic
//! leathers (crack patterns 2 texels wide, 7x7 directions) the aligned blend
//! has 0.29 of the naive blend's RMSE, and its preview render keeps the
//! truth's gradient energy within 6 % (naive: 42 % below). Cracks much
//! finer than the analogy can place to the texel are averaged away by any
//! blend of several maps (see the ignored sweep in the tests).
//!
//! Inputs of different spatial sizes are fine in the aligned mode (each map
//! reads its own input); the naive mode refuses them, and both refuse
//! different channel counts or angular samplings rather than resample them.

mod blend;
mod db;
mod weights;

#[cfg(test)]
mod tests;

pub use blend::{blend_aligned, blend_naive, Aligned};
pub use db::{DbMaterial, DbParams, MaterialDb, StorageReport};
pub use weights::{resolve_weights, Contribution, WeightOptions, WeightSpec};

use crate::analogy::CoordMap;
use crate::{BtfError, BtfSource};

/// Why an interpolation refused its inputs. Variants carry the numbers.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum InterpolateError {
    #[error("nothing to interpolate: no input BTF")]
    NoInputs,
    #[error("{what}: {got} given for {want} BTFs (one per BTF)")]
    Count { what: &'static str, want: usize, got: usize },
    #[error("weight {index} is {value}: weights must be finite numbers")]
    NonFinite { index: usize, value: f64 },
    #[error("weight {index} is {value} < 0: negative weights extrapolate; set `allow_negative: true` to allow them")]
    Negative { index: usize, value: f64 },
    #[error("every weight is zero: nothing to interpolate")]
    AllZero,
    #[error("no BTF has a weight of at least {threshold} of the total |weight| {total}: all would be skipped")]
    AllSkipped { threshold: f64, total: f64 },
    #[error(
        "the kept weights sum to {sum} (sum of |w| {abs}): cannot normalise to 1; \
         set `normalize: false` to blend the weights as given"
    )]
    ZeroSum { sum: f64, abs: f64 },
    #[error("parameter `{name}` = {value} is out of range {range}")]
    Param { name: &'static str, value: f64, range: &'static str },
    #[error("trait scores of BTF {index} have {got} values, expected {want} (one per slider)")]
    Traits { index: usize, want: usize, got: usize },
    #[error(
        "BTF {index} has {what} {got}, BTF 0 has {want}: interpolation needs one angular sampling and \
         channel count (resample the inputs first; angular resampling is not done implicitly)"
    )]
    Mismatch { index: usize, what: &'static str, want: String, got: String },
    #[error(
        "BTF {index} is {got_w}x{got_h} texels, BTF 0 is {want_w}x{want_h}: naive per-texel interpolation \
         needs equal sizes (the aligned mode resamples spatially through its maps)"
    )]
    Size { index: usize, want_w: usize, want_h: usize, got_w: usize, got_h: usize },
    #[error("map {index} reads a {map_w}x{map_h} source but its BTF is {btf_w}x{btf_h} texels")]
    MapSource { index: usize, map_w: usize, map_h: usize, btf_w: usize, btf_h: usize },
    #[error("map {index} is {got_w}x{got_h} texels, map 0 is {want_w}x{want_h}: all maps must target one feature map")]
    MapTarget { index: usize, want_w: usize, want_h: usize, got_w: usize, got_h: usize },
    #[error("material {index} is not in the database ({count} materials)")]
    NoMaterial { index: usize, count: usize },
    #[error("material database: {0}")]
    Db(String),
    #[error(transparent)]
    Btf(#[from] BtfError),
}

/// The map of each input must read a source of the input's size.
fn check_map(index: usize, map: &CoordMap, m: &dyn BtfSource) -> Result<(), InterpolateError> {
    if (map.source_width(), map.source_height()) != (m.width(), m.height()) {
        return Err(InterpolateError::MapSource {
            index,
            map_w: map.source_width(),
            map_h: map.source_height(),
            btf_w: m.width(),
            btf_h: m.height(),
        });
    }
    Ok(())
}
