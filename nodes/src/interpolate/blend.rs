//! The blend itself: per output texel, the weighted sum of the inputs'
//! reflectance functions, each read at the texel its map points to
//! (aligned) or at the same texel (naive). Sums run in f64 in input order;
//! texels are independent, so the result does not depend on the thread count.

use super::{check_map, InterpolateError};
use crate::analogy::CoordMap;
use crate::Btf;
use crate::BtfSource;
use rayon::prelude::*;

/// One contributing material of an aligned blend.
#[derive(Clone, Copy)]
pub struct Aligned<'a> {
    pub material: &'a dyn BtfSource,
    /// From the analogy of this material against the common feature map.
    pub map: &'a CoordMap,
    pub weight: f64,
}

/// Texels per parallel chunk (fixed, so work splits the same way at any thread count).
const CHUNK: usize = 256;

/// All inputs share channels and angular samplings with input 0.
pub(super) fn check_compatible(materials: &[&dyn BtfSource]) -> Result<(), InterpolateError> {
    let first = *materials.first().ok_or(InterpolateError::NoInputs)?;
    for (index, m) in materials.iter().enumerate().skip(1) {
        let mismatch = |what, want: String, got: String| Err(InterpolateError::Mismatch { index, what, want, got });
        if m.channels() != first.channels() {
            return mismatch("channels", first.channels().to_string(), m.channels().to_string());
        }
        for (what, a, b) in
            [("view sampling", first.views(), m.views()), ("light sampling", first.lights(), m.lights())]
        {
            if a != b {
                let show = |s: &crate::Sampling| format!("`{}` ({} directions)", s.name, s.len());
                return mismatch(what, show(a), show(b));
            }
        }
    }
    Ok(())
}

/// `sum_i w_i R_i(src_i(j))` for every output texel `j` of a `w x h` result.
fn blend_rows(
    inputs: &[(&dyn BtfSource, Option<&CoordMap>, f64)],
    w: usize,
    h: usize,
    budget: u64,
) -> Result<Btf, InterpolateError> {
    let first = inputs[0].0;
    let (c, views, lights) = (first.channels(), first.views().clone(), first.lights().clone());
    let mut out = Btf::zeros(w, h, c, views, lights, budget)?;
    let (n, m) = (w * h, out.angular());
    let row = c * m;
    // chunks in parallel, a bounded batch at a time (the result is the only
    // BTF-sized allocation), written in place in chunk order
    const BATCH: usize = 64;
    let chunks = n.div_ceil(CHUNK);
    for b0 in (0..chunks).step_by(BATCH) {
        let parts: Vec<Vec<f32>> = (b0..(b0 + BATCH).min(chunks))
            .into_par_iter()
            .map(|k| {
                let (j0, len) = (k * CHUNK, CHUNK.min(n - k * CHUNK));
                let mut acc = vec![0f64; len * row];
                let mut src = vec![0usize; len];
                for &(mat, map, wt) in inputs {
                    src.iter_mut().enumerate().for_each(|(t, s)| *s = map.map_or(j0 + t, |mp| mp.source_index(j0 + t)));
                    mat.accumulate(&src, wt, &mut acc)?;
                }
                Ok(acc.iter().map(|a| *a as f32).collect())
            })
            .collect::<Result<_, crate::BtfError>>()?;
        for (i, part) in parts.iter().enumerate() {
            let j0 = (b0 + i) * CHUNK;
            for (t, r) in part.chunks_exact(row).enumerate() {
                for ch in 0..c {
                    out.reflectance_mut(ch, j0 + t).copy_from_slice(&r[ch * m..(ch + 1) * m]);
                }
            }
        }
    }
    out.check_finite()?;
    Ok(out)
}

/// The analogy-driven interpolation (dissertation Fig. 9.1): every input
/// gathered through its map onto the common feature map, then blended.
/// The result has the maps' target size and the inputs' samplings; inputs
/// may differ in spatial size (each map reads its own input), but not in
/// channels or angular sampling. Weights are used as given (see
/// [`super::resolve_weights`]). Refuses a non-finite result, naming where.
pub fn blend_aligned(inputs: &[Aligned], budget: u64) -> Result<Btf, InterpolateError> {
    let mats: Vec<&dyn BtfSource> = inputs.iter().map(|a| a.material).collect();
    check_compatible(&mats)?;
    let (w, h) = (inputs[0].map.width(), inputs[0].map.height());
    for (index, a) in inputs.iter().enumerate() {
        check_map(index, a.map, a.material)?;
        if (a.map.width(), a.map.height()) != (w, h) {
            return Err(InterpolateError::MapTarget {
                index,
                want_w: w,
                want_h: h,
                got_w: a.map.width(),
                got_h: a.map.height(),
            });
        }
    }
    let rows: Vec<_> = inputs.iter().map(|a| (a.material, Some(a.map), a.weight)).collect();
    blend_rows(&rows, w, h, budget)
}

/// Naive interpolation: texel j of the result is the weighted sum of texel j
/// of every input (the blurred meso-structure of the dissertation's Fig.
/// 9.5, left). All inputs must have the same size, channels and samplings.
pub fn blend_naive(inputs: &[(&dyn BtfSource, f64)], budget: u64) -> Result<Btf, InterpolateError> {
    let mats: Vec<&dyn BtfSource> = inputs.iter().map(|a| a.0).collect();
    check_compatible(&mats)?;
    let (w, h) = (mats[0].width(), mats[0].height());
    for (index, m) in mats.iter().enumerate() {
        if (m.width(), m.height()) != (w, h) {
            return Err(InterpolateError::Size { index, want_w: w, want_h: h, got_w: m.width(), got_h: m.height() });
        }
    }
    let rows: Vec<_> = inputs.iter().map(|&(m, wt)| (m, None, wt)).collect();
    blend_rows(&rows, w, h, budget)
}
