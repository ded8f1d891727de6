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
//!   its materials are [`Reflectance`] sources like dense and factorized BTFs.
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
use crate::factorize::{ChannelBlocks, Factorized, Repr};
use crate::{Btf, BtfError, Sampling};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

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

/// Per-texel reflectance of one material, all the blend reads: a dense
/// [`Btf`], a [`Factorized`] BTF or one material of a [`MaterialDb`].
pub trait Reflectance: Sync {
    fn width(&self) -> usize;
    fn height(&self) -> usize;
    fn channels(&self) -> usize;
    fn views(&self) -> &Sampling;
    fn lights(&self) -> &Sampling;
    /// All reflectance functions of texel `j` (row-major), `out[c * V L + v L + l]`.
    fn texel(&self, j: usize, out: &mut [f32]);

    /// Adds `weight` times the reflectance of source texel `src[t]` to row
    /// `t` of `acc` (rows of `C V L` values, layout of [`Reflectance::texel`]).
    /// The default decodes texel by texel; factorized BTFs of the global
    /// method override it with one matrix product per channel.
    fn accumulate(&self, src: &[usize], weight: f64, acc: &mut [f64]) {
        accumulate_by_texel(self, src, weight, acc);
    }
}

/// [`Reflectance::accumulate`] through [`Reflectance::texel`].
pub fn accumulate_by_texel<R: Reflectance + ?Sized>(m: &R, src: &[usize], weight: f64, acc: &mut [f64]) {
    let row = m.channels() * m.views().len() * m.lights().len();
    let mut buf = vec![0f32; row];
    for (t, &s) in src.iter().enumerate() {
        m.texel(s, &mut buf);
        acc[t * row..][..row].iter_mut().zip(&buf).for_each(|(a, b)| *a += weight * *b as f64);
    }
}

/// The global factorization of every channel (one block), if that is what `f` holds.
fn global_blocks(f: &Factorized) -> Option<&[ChannelBlocks]> {
    match &f.repr {
        Repr::Blocks(ch) if ch.iter().all(|c| c.row_clusters == 1 && c.col_clusters == 1) => Some(ch),
        _ => None,
    }
}

/// Decodes the texels `src` of a globally factorized BTF with one product
/// `S G^T` per channel (S: the gathered spatial rows, G: the scaled angular
/// factors), undoes the colour transform and adds `weight` times the result.
#[allow(clippy::needless_range_loop)] // index arithmetic over several arrays at once
fn accumulate_global(f: &Factorized, chans: &[ChannelBlocks], src: &[usize], weight: f64, acc: &mut [f64]) {
    let (m, c, n) = (f.angular(), f.transform.channels, src.len());
    let mut dec = vec![0f32; c * n * m];
    for (ci, cb) in chans.iter().enumerate() {
        let b = &cb.blocks[0];
        let k = b.rank;
        if k == 0 {
            continue;
        }
        let mut s = vec![0f32; n * k];
        for (t, &j) in src.iter().enumerate() {
            s[t * k..][..k].copy_from_slice(&b.spatial[cb.row_local[j] as usize * k..][..k]);
        }
        let g: Vec<f32> = (0..m * k).map(|i| b.scale[i % k] * b.angular[i]).collect();
        let out = MatMut::from_row_major_slice_mut(&mut dec[ci * n * m..][..n * m], n, m);
        let (sv, gv) = (MatRef::from_row_major_slice(&s, n, k), MatRef::from_row_major_slice(&g, m, k));
        matmul(out, Accum::Replace, sv, gv.transpose(), 1.0f32, Par::Seq);
    }
    let mut px = vec![0f32; c];
    for t in 0..n {
        let row = &mut acc[t * c * m..][..c * m];
        for r in 0..m {
            for ci in 0..c {
                px[ci] = dec[ci * n * m + t * m + r];
            }
            f.transform.inverse(&mut px);
            for ci in 0..c {
                row[ci * m + r] += weight * px[ci] as f64;
            }
        }
    }
}

impl Reflectance for Btf {
    fn width(&self) -> usize {
        Btf::width(self)
    }
    fn height(&self) -> usize {
        Btf::height(self)
    }
    fn channels(&self) -> usize {
        Btf::channels(self)
    }
    fn views(&self) -> &Sampling {
        Btf::views(self)
    }
    fn lights(&self) -> &Sampling {
        Btf::lights(self)
    }
    fn texel(&self, j: usize, out: &mut [f32]) {
        let m = self.angular();
        for c in 0..Btf::channels(self) {
            out[c * m..(c + 1) * m].copy_from_slice(self.reflectance(c, j));
        }
    }
}

impl Reflectance for Factorized {
    fn width(&self) -> usize {
        self.width
    }
    fn height(&self) -> usize {
        self.height
    }
    fn channels(&self) -> usize {
        self.transform.channels
    }
    fn views(&self) -> &Sampling {
        &self.views
    }
    fn lights(&self) -> &Sampling {
        &self.lights
    }
    fn texel(&self, j: usize, out: &mut [f32]) {
        self.decode_reflectance(j, out);
    }
    fn accumulate(&self, src: &[usize], weight: f64, acc: &mut [f64]) {
        match global_blocks(self) {
            Some(chans) => accumulate_global(self, chans, src, weight, acc),
            None => accumulate_by_texel(self, src, weight, acc),
        }
    }
}

/// The map of each input must read a source of the input's size.
fn check_map(index: usize, map: &CoordMap, m: &dyn Reflectance) -> Result<(), InterpolateError> {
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
