//! Multi-level image analogies (Hertzmann et al. 2001; dissertation Algorithms
//! 2 and 3) in appearance space, with k-coherence search (Tong et al. 2002)
//! and an exact kd-tree nearest-neighbour fallback weighed by the coherence
//! parameter kappa; a parallel PatchMatch-style search is the alternative.
//!
//! Distances (squared L2) compare, for target texel q and source texel p:
//! the full (2r+1)^2 neighbourhood of B around q with A around p (weight
//! `feature_weight`), the full (2rc+1)^2 neighbourhoods of B and B' one level
//! coarser with those of A and A', and the already synthesised part of B'
//! around q (the causal half for the scanline search, everything but q for
//! PatchMatch) with A' around p. B' is never stored: B'(q) = A'(S(q)).
//!
//! Determinism: the scanline search runs in horizontal strips of fixed
//! height, each strip sequentially and independently (a strip never reads
//! what another strip writes in the same pass); PatchMatch runs red-black
//! half passes reading only the previous half pass; every random choice comes
//! from `Rng::stream(seed, ..)` of the texel. The result is the same at any
//! thread count.

use super::appearance::{appearance_space, AppearanceParams, AppearanceProjection};
use super::coordmap::CoordMap;
use super::kdtree::{sq_dist, KdTree};
use super::pyramid;
use super::{check_image, AnalogyError};
use crate::image::Image;
use crate::rng::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Parameters of the precomputation ([`prepare_source`]), cached per source.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SourceParams {
    /// Appearance spaces of the source feature A and the source appearance A'.
    /// Default: 7x7 neighbourhoods, 12 components, Gaussian weights.
    pub space: AppearanceParams,
    /// Most pyramid levels. Default: 4. Range 1..=12.
    pub max_levels: usize,
    /// The coarsest level keeps at least this many texels on its shorter side. Default: 16.
    pub min_level_size: usize,
    /// k of the k-coherence sets: similar source texels stored per source texel. Default: 5. Range 0..=32.
    pub k_coherence: usize,
    /// kd-tree leaves (8 texels each) visited per k-coherence query, nearest
    /// bins first; more is closer to exact and slower. Default: 32. Range 1..
    pub coherence_leaves: usize,
}

impl Default for SourceParams {
    fn default() -> Self {
        Self {
            space: AppearanceParams::default(),
            max_levels: 4,
            min_level_size: 16,
            k_coherence: 5,
            coherence_leaves: 32,
        }
    }
}

/// How the per-level search runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum SearchMethod {
    /// Scanline order with causal neighbourhoods (Hertzmann) and k-coherence candidates (Tong).
    Coherence,
    /// Red-black PatchMatch passes with full neighbourhoods: propagation, k-coherence,
    /// nearest-neighbour and random-search candidates.
    PatchMatch,
}

/// Parameters of one analogy synthesis ([`synthesize`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnalogyParams {
    /// The precomputation, for callers that run [`prepare_source`] and
    /// [`synthesize`] together; [`synthesize`] itself uses the parameters the
    /// [`SourceIndex`] was built with. Not a recipe parameter: the `Analogy`
    /// node takes a prebuilt index (node `AnalogySource`).
    #[serde(skip)]
    pub source: SourceParams,
    /// Default: `Coherence`.
    pub method: SearchMethod,
    /// Neighbourhood radius at the current level (appearance-space texels). Default: 1. Range 0..=4.
    pub radius: usize,
    /// Neighbourhood radius one level coarser. Default: 1. Range 0..=4.
    pub coarse_radius: usize,
    /// Coherence weight kappa: a coherent candidate wins unless the nearest
    /// neighbour is closer by more than a factor (1 + 2^-level kappa) in
    /// distance (Hertzmann eq. in sec. 3.2; level 0 is the finest). Default: 1. Range 0..=100.
    pub kappa: f32,
    /// Weight of the feature terms (A vs B) relative to the appearance terms (A' vs B');
    /// both appearance spaces are normalised to unit mean square. Default: 4 (on the synthetic
    /// BTF scenarios 4 gives about 0.75 of the RMSE of 1). Range 0..=100.
    pub feature_weight: f32,
    /// Nearest neighbours of B(q) in A fetched from the kd-tree and ranked by the
    /// full feature distance. Default: 1 (more costs a full-row read each and changed
    /// neither the benchmark nor the scenario errors measurably). Range 1..=64.
    pub ann_candidates: usize,
    /// kd-tree leaves (8 texels each) visited per nearest-neighbour query,
    /// nearest bins first: the fallback is approximate, as in Tong et al. Default: 8. Range 1..
    pub ann_leaves: usize,
    /// Rows per independent strip of the scanline search. Default: 16. Range 1..
    pub strip_rows: usize,
    /// PatchMatch: red-black iterations per level. Default: 4. Range 1..=32.
    pub iterations: usize,
    /// Seed of the random search. Default: 0.
    pub seed: u64,
}

impl Default for AnalogyParams {
    fn default() -> Self {
        Self {
            source: SourceParams::default(),
            method: SearchMethod::Coherence,
            radius: 1,
            coarse_radius: 1,
            kappa: 1.0,
            feature_weight: 4.0,
            ann_candidates: 1,
            ann_leaves: 8,
            strip_rows: 16,
            iterations: 4,
            seed: 0,
        }
    }
}

fn range_err(name: &'static str, value: f64, range: &'static str) -> AnalogyError {
    AnalogyError::Param { name, value, range }
}

impl SourceParams {
    pub fn validate(&self) -> Result<(), AnalogyError> {
        self.space.validate()?;
        if !(1..=12).contains(&self.max_levels) {
            return Err(range_err("max_levels", self.max_levels as f64, "1..=12"));
        }
        if self.min_level_size == 0 {
            return Err(range_err("min_level_size", 0.0, ">= 1"));
        }
        if self.k_coherence > 32 {
            return Err(range_err("k_coherence", self.k_coherence as f64, "0..=32"));
        }
        if self.coherence_leaves == 0 {
            return Err(range_err("coherence_leaves", 0.0, ">= 1"));
        }
        Ok(())
    }
}

impl AnalogyParams {
    /// Checks the precomputation and the search parameters.
    pub fn validate(&self) -> Result<(), AnalogyError> {
        self.source.validate()?;
        self.validate_search()
    }

    /// Checks the parameters [`synthesize`] uses (all but `source`).
    pub fn validate_search(&self) -> Result<(), AnalogyError> {
        if self.radius > 4 {
            return Err(range_err("radius", self.radius as f64, "0..=4"));
        }
        if self.coarse_radius > 4 {
            return Err(range_err("coarse_radius", self.coarse_radius as f64, "0..=4"));
        }
        if !(0.0..=100.0).contains(&self.kappa) {
            return Err(range_err("kappa", self.kappa as f64, "0..=100"));
        }
        if !(0.0..=100.0).contains(&self.feature_weight) {
            return Err(range_err("feature_weight", self.feature_weight as f64, "0..=100"));
        }
        if !(1..=64).contains(&self.ann_candidates) {
            return Err(range_err("ann_candidates", self.ann_candidates as f64, "1..=64"));
        }
        if self.ann_leaves == 0 {
            return Err(range_err("ann_leaves", 0.0, ">= 1"));
        }
        if self.strip_rows == 0 {
            return Err(range_err("strip_rows", 0.0, ">= 1"));
        }
        if !(1..=32).contains(&self.iterations) {
            return Err(range_err("iterations", self.iterations as f64, "1..=32"));
        }
        Ok(())
    }
}

/// Everything about the source that does not depend on the target: the
/// appearance spaces and their pyramids, the kd-trees of the nearest-neighbour
/// fallback and the k-coherence sets. Build once per source, reuse per edit.
#[derive(Clone, Debug)]
pub struct SourceIndex {
    pub(super) params: SourceParams,
    pub(super) width: usize,
    pub(super) height: usize,
    /// Projection of raw feature images onto A's appearance space.
    pub(super) feature: AppearanceProjection,
    /// Appearance-space pyramids of A and A', finest first.
    pub(super) a: Vec<Image>,
    pub(super) ap: Vec<Image>,
    /// kd-tree over the texels of `a[l]`.
    pub(super) trees: Vec<KdTree>,
    /// Per level, `k_coherence` similar source texels per source texel.
    pub(super) kcoh: Vec<Vec<u32>>,
}

impl SourceIndex {
    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn levels(&self) -> usize {
        self.a.len()
    }
    pub fn params(&self) -> &SourceParams {
        &self.params
    }
    /// Channels a target feature image must have (those of the source feature).
    pub fn feature_channels(&self) -> usize {
        self.feature.channels
    }
    /// The appearance-space image of the source feature A (level 0).
    pub fn feature_appearance(&self) -> &Image {
        &self.a[0]
    }
    /// The appearance-space image of the source appearance A' (level 0).
    pub fn appearance(&self) -> &Image {
        &self.ap[0]
    }
    pub fn feature_projection(&self) -> &AppearanceProjection {
        &self.feature
    }
}

/// Precomputes the source side of Algorithm 3: `feature` is A (e.g. height
/// with normals, or one BTF image), `appearance` is A' (e.g. [`super::btf_features`]
/// of the BTF, or A itself for a pure feature-guided synthesis); both the
/// same size, any channel counts.
pub fn prepare_source(feature: &Image, appearance: &Image, p: &SourceParams) -> Result<SourceIndex, AnalogyError> {
    p.validate()?;
    check_image(feature, "source feature")?;
    check_image(appearance, "source appearance")?;
    let (w, h) = (feature.width(), feature.height());
    if (appearance.width(), appearance.height()) != (w, h) {
        return Err(AnalogyError::Size {
            what: "source appearance",
            want_w: w,
            want_h: h,
            got_w: appearance.width(),
            got_h: appearance.height(),
        });
    }
    let (fa, proj) = appearance_space(feature, &p.space)?;
    let (aa, _) = appearance_space(appearance, &p.space)?;
    let levels = pyramid::level_count(w, h, p.min_level_size, p.max_levels);
    let a = pyramid::build(&fa, levels);
    let ap = pyramid::build(&aa, levels);
    let trees: Vec<KdTree> = a.iter().map(|img| KdTree::build(img.data(), img.channels())).collect();
    let kcoh = a.iter().zip(&ap).map(|(ai, api)| coherence_sets(ai, api, p.k_coherence, p.coherence_leaves)).collect();
    Ok(SourceIndex { params: p.clone(), width: w, height: h, feature: proj, a, ap, trees, kcoh })
}

/// For every texel, the `k` texels most similar in (A, A') outside its
/// 3x3 neighbourhood; padded with the texel itself when the source is tiny.
fn coherence_sets(a: &Image, ap: &Image, k: usize, leaves: usize) -> Vec<u32> {
    let (w, n) = (a.width(), a.width() * a.height());
    if k == 0 {
        return Vec::new();
    }
    let key: Vec<f32> = a
        .data()
        .chunks(a.channels())
        .zip(ap.data().chunks(ap.channels()))
        .flat_map(|(x, y)| x.iter().chain(y).copied())
        .collect();
    let dim = a.channels() + ap.channels();
    let tree = KdTree::build(&key, dim);
    let rows: Vec<Vec<u32>> = (0..n)
        .into_par_iter()
        .map(|j| {
            let (x, y) = ((j % w) as isize, (j / w) as isize);
            let found = tree.nearest_within(&key[j * dim..(j + 1) * dim], k, leaves, |i| {
                let (ix, iy) = ((i as usize % w) as isize, (i as usize / w) as isize);
                (ix - x).abs() > 1 || (iy - y).abs() > 1
            });
            let mut row: Vec<u32> = found.iter().map(|e| e.1).collect();
            row.resize(k, j as u32);
            row
        })
        .collect();
    rows.concat()
}

/// Offsets of a square neighbourhood, row-major.
fn square(r: usize) -> Vec<(isize, isize)> {
    let r = r as isize;
    (-r..=r).flat_map(|dy| (-r..=r).map(move |dx| (dx, dy))).collect()
}

fn clamp_at(x: isize, y: isize, w: usize, h: usize) -> usize {
    y.clamp(0, h as isize - 1) as usize * w + x.clamp(0, w as isize - 1) as usize
}

/// Distance data of one level.
struct Level<'a> {
    /// Source A', for B'(q) = A'(S(q)).
    ap: &'a Image,
    sw: usize,
    sh: usize,
    tw: usize,
    th: usize,
    /// Source vectors, `sw sh x (nc + offsets.len() kp)`.
    src: Vec<f32>,
    /// Target non-causal vectors, `tw th x nc`.
    tgt: Vec<f32>,
    nc: usize,
    kp: usize,
    /// Offsets of the B' term.
    offsets: Vec<(isize, isize)>,
    /// Coarser-level source map upsampled (target texel -> source index), if any.
    up: Option<Vec<u32>>,
    /// Nearest-neighbour candidate per target texel.
    ann: Vec<u32>,
    kcoh: &'a [u32],
    k: usize,
    /// Squared-distance factor a non-coherent candidate must beat.
    coherence_factor: f32,
}

/// Squared distance of `t` and `s`, stopping early once above `bound`
/// (checked every 64 values; lanes of eight so it vectorizes).
#[inline]
fn dist_bounded(t: &[f32], s: &[f32], bound: f32) -> f32 {
    let mut acc = 0.0f32;
    for (tc, sc) in t.chunks(64).zip(s.chunks(64)) {
        acc += sq_dist(tc, sc);
        if acc > bound {
            return acc;
        }
    }
    acc
}

impl Level<'_> {
    fn row(&self) -> usize {
        self.nc + self.offsets.len() * self.kp
    }

    /// Full distance of target q (its B' values `bq`, valid where `mask`) to source p.
    fn dist(&self, q: usize, bq: &[f32], mask: u64, p: usize, bound: f32) -> f32 {
        let s = &self.src[p * self.row()..(p + 1) * self.row()];
        let mut d = dist_bounded(&self.tgt[q * self.nc..(q + 1) * self.nc], &s[..self.nc], bound);
        if d > bound {
            return d;
        }
        let kp = self.kp;
        for o in 0..self.offsets.len() {
            if mask & (1 << o) != 0 {
                d += dist_bounded(
                    &bq[o * kp..(o + 1) * kp],
                    &s[self.nc + o * kp..self.nc + (o + 1) * kp],
                    f32::INFINITY,
                );
            }
        }
        d
    }

    /// Source texel p shifted by -o, if inside.
    fn shifted(&self, p: u32, o: (isize, isize)) -> Option<u32> {
        let (x, y) = ((p as usize % self.sw) as isize - o.0, (p as usize / self.sw) as isize - o.1);
        (x >= 0 && y >= 0 && (x as usize) < self.sw && (y as usize) < self.sh)
            .then(|| (y as usize * self.sw + x as usize) as u32)
    }

    /// Gathers B'(q + o) = A'(S(q + o)) for the offsets where `s_of(x, y,
    /// inside)` (clamped coordinates, whether unclamped was inside) knows S;
    /// returns the validity mask.
    fn gather(&self, q: usize, s_of: impl Fn(usize, usize, bool) -> Option<u32>, bq: &mut [f32]) -> u64 {
        let (x, y) = ((q % self.tw) as isize, (q / self.tw) as isize);
        let mut mask = 0u64;
        for (o, &(dx, dy)) in self.offsets.iter().enumerate() {
            let (xx, yy) = (x + dx, y + dy);
            let inside = xx >= 0 && yy >= 0 && (xx as usize) < self.tw && (yy as usize) < self.th;
            let (xx, yy) = (xx.clamp(0, self.tw as isize - 1) as usize, yy.clamp(0, self.th as isize - 1) as usize);
            if let Some(s) = s_of(xx, yy, inside) {
                bq[o * self.kp..(o + 1) * self.kp]
                    .copy_from_slice(self.ap.pixel(s as usize % self.sw, s as usize / self.sw));
                mask |= 1 << o;
            }
        }
        mask
    }
}

/// Builds the level's source and target vectors and nearest-neighbour candidates.
#[allow(clippy::too_many_arguments)]
fn make_level<'a>(
    idx: &'a SourceIndex,
    l: usize,
    levels: usize,
    b: &[Image],
    coarse: Option<&[u32]>,
    offsets: Vec<(isize, isize)>,
    p: &AnalogyParams,
) -> Level<'a> {
    let (a, ap) = (&idx.a[l], &idx.ap[l]);
    let (sw, sh, k, kp) = (a.width(), a.height(), a.channels(), ap.channels());
    let bl = &b[l];
    let (tw, th) = (bl.width(), bl.height());
    let sqf = p.feature_weight.sqrt();
    let fine = square(p.radius);
    let coarse_off = square(p.coarse_radius);
    let has_coarse = coarse.is_some() && l + 1 < levels;
    let nc = fine.len() * k + if has_coarse { coarse_off.len() * (k + kp) } else { 0 };
    let row = nc + offsets.len() * kp;
    let (ac, apc) = if has_coarse { (Some(&idx.a[l + 1]), Some(&idx.ap[l + 1])) } else { (None, None) };

    // Contiguous rows filled in place (no per-texel allocations).
    let mut src = vec![0.0f32; sw * sh * row];
    src.par_chunks_mut(row).enumerate().for_each(|(j, v)| {
        let (x, y) = ((j % sw) as isize, (j / sw) as isize);
        let mut o = 0;
        let mut put = |vals: &[f32], scale: f32| {
            for (d, s) in v[o..o + vals.len()].iter_mut().zip(vals) {
                *d = s * scale;
            }
            o += vals.len();
        };
        for &(dx, dy) in &fine {
            put(&a.data()[clamp_at(x + dx, y + dy, sw, sh) * k..][..k], sqf);
        }
        if let (Some(ac), Some(apc)) = (ac, apc) {
            let (cw, ch) = (ac.width(), ac.height());
            for &(dx, dy) in &coarse_off {
                put(&ac.data()[clamp_at(x / 2 + dx, y / 2 + dy, cw, ch) * k..][..k], sqf);
            }
            for &(dx, dy) in &coarse_off {
                put(&apc.data()[clamp_at(x / 2 + dx, y / 2 + dy, cw, ch) * kp..][..kp], 1.0);
            }
        }
        for &(dx, dy) in &offsets {
            put(&ap.data()[clamp_at(x + dx, y + dy, sw, sh) * kp..][..kp], 1.0);
        }
    });

    let (bc, coarse_map) = if has_coarse { (Some(&b[l + 1]), coarse) } else { (None, None) };
    let mut tgt = vec![0.0f32; tw * th * nc];
    tgt.par_chunks_mut(nc.max(1)).enumerate().for_each(|(q, v)| {
        let (x, y) = ((q % tw) as isize, (q / tw) as isize);
        let mut o = 0;
        let mut put = |vals: &[f32], scale: f32| {
            for (d, s) in v[o..o + vals.len()].iter_mut().zip(vals) {
                *d = s * scale;
            }
            o += vals.len();
        };
        for &(dx, dy) in &fine {
            put(&bl.data()[clamp_at(x + dx, y + dy, tw, th) * k..][..k], sqf);
        }
        if let (Some(bc), Some(cm), Some(apc)) = (bc, coarse_map, apc) {
            let (cw, ch) = (bc.width(), bc.height());
            for &(dx, dy) in &coarse_off {
                put(&bc.data()[clamp_at(x / 2 + dx, y / 2 + dy, cw, ch) * k..][..k], sqf);
            }
            for &(dx, dy) in &coarse_off {
                let s = cm[clamp_at(x / 2 + dx, y / 2 + dy, cw, ch)] as usize;
                put(&apc.data()[s * kp..(s + 1) * kp], 1.0);
            }
        }
    });

    // Coarse map upsampled: child (x, y) of coarse texel (x/2, y/2) takes 2 S + (x%2, y%2).
    let up = if has_coarse {
        let cm = coarse.unwrap();
        let (cw, csw) = (b[l + 1].width(), idx.a[l + 1].width());
        Some(
            (0..tw * th)
                .map(|q| {
                    let (x, y) = (q % tw, q / tw);
                    let s = cm[(y / 2) * cw + x / 2] as usize;
                    let (sx, sy) = ((s % csw) * 2 + x % 2, (s / csw) * 2 + y % 2);
                    (sy.min(sh - 1) * sw + sx.min(sw - 1)) as u32
                })
                .collect::<Vec<u32>>(),
        )
    } else {
        None
    };

    let mut level = Level {
        ap,
        sw,
        sh,
        tw,
        th,
        src,
        tgt,
        nc,
        kp,
        offsets,
        up,
        ann: Vec::new(),
        kcoh: &idx.kcoh[l],
        k: idx.params.k_coherence,
        coherence_factor: (1.0 + p.kappa * 0.5f32.powi(l as i32)).powi(2),
    };
    let tree = &idx.trees[l];
    let m = p.ann_candidates;
    let lv = &level;
    let ann: Vec<u32> = (0..tw * th)
        .into_par_iter()
        .map(|q| {
            let cands = tree.nearest_within(&bl.data()[q * k..(q + 1) * k], m, p.ann_leaves, |_| true);
            let mut best = (f32::INFINITY, u32::MAX);
            for &(_, s) in &cands {
                let d = lv.dist(q, &[], 0, s as usize, best.0);
                if (d, s) < best {
                    best = (d, s);
                }
            }
            best.1
        })
        .collect();
    level.ann = ann;
    level
}

/// Causal offsets of radius r: the rows above and the texels to the left.
fn causal(r: usize) -> Vec<(isize, isize)> {
    square(r).into_iter().filter(|&(dx, dy)| dy < 0 || (dy == 0 && dx < 0)).collect()
}

/// Scanline k-coherence search of one level in fixed strips.
fn scanline(lv: &Level, strip_rows: usize) -> Vec<u32> {
    let (tw, th) = (lv.tw, lv.th);
    let mut s = vec![0u32; tw * th];
    s.par_chunks_mut(strip_rows * tw).enumerate().for_each(|(strip, out)| {
        let y0 = strip * strip_rows;
        let rows = out.len() / tw;
        let mut bq = vec![0.0f32; lv.offsets.len() * lv.kp];
        let mut cands: Vec<u32> = Vec::with_capacity(64);
        for yl in 0..rows {
            for x in 0..tw {
                let q = (y0 + yl) * tw + x;
                // Known texels: inside this strip and before q in scanline order.
                let mask = {
                    let known = |xx: usize, yy: usize, inside: bool| {
                        let done = inside && yy >= y0 && (yy < y0 + yl || (yy == y0 + yl && xx < x));
                        done.then(|| out[(yy - y0) * tw + xx])
                    };
                    lv.gather(q, known, &mut bq)
                };
                cands.clear();
                if let Some(up) = &lv.up {
                    cands.push(up[q]);
                }
                let (qx, qy) = ((q % tw) as isize, (q / tw) as isize);
                for (o, &off) in lv.offsets.iter().enumerate() {
                    if mask & (1 << o) == 0 {
                        continue;
                    }
                    let (nx, ny) = ((qx + off.0) as usize, (qy + off.1) as usize);
                    let sn = out[(ny - y0) * tw + nx];
                    let set = std::iter::once(sn)
                        .chain(lv.kcoh[sn as usize * lv.k..(sn as usize + 1) * lv.k].iter().copied());
                    for c in set {
                        if let Some(c) = lv.shifted(c, off) {
                            if !cands.contains(&c) {
                                cands.push(c);
                            }
                        }
                    }
                }
                let mut best = (f32::INFINITY, u32::MAX);
                for &c in &cands {
                    let d = lv.dist(q, &bq, mask, c as usize, best.0);
                    if (d, c) < best {
                        best = (d, c);
                    }
                }
                let a = lv.ann[q];
                let bound = if best.0.is_finite() { best.0 / lv.coherence_factor } else { f32::INFINITY };
                let da = lv.dist(q, &bq, mask, a as usize, bound);
                if best.1 == u32::MAX || da * lv.coherence_factor < best.0 {
                    best = (da, a);
                }
                out[yl * tw + x] = best.1;
            }
        }
    });
    s
}

/// PatchMatch on one level: red-black half passes over the full neighbourhood.
fn patchmatch(lv: &Level, init: Vec<u32>, l: usize, p: &AnalogyParams) -> Vec<u32> {
    let (tw, th) = (lv.tw, lv.th);
    let mut s = init;
    let n = tw * th;
    let prop: [(isize, isize); 4] = [(-1, 0), (1, 0), (0, -1), (0, 1)];
    for it in 0..p.iterations {
        for parity in 0..2usize {
            let prev = s.clone();
            let step = 1isize << (p.iterations - 1 - it).min(4);
            s.par_chunks_mut(tw).enumerate().for_each(|(y, out)| {
                let mut bq = vec![0.0f32; lv.offsets.len() * lv.kp];
                let mut cands: Vec<u32> = Vec::with_capacity(64);
                for x in ((y + parity) % 2..tw).step_by(2) {
                    let q = y * tw + x;
                    let mask = lv.gather(q, |xx, yy, _| Some(prev[yy * tw + xx]), &mut bq);
                    let cur = prev[q];
                    let mut best = (lv.dist(q, &bq, mask, cur as usize, f32::INFINITY), cur);
                    cands.clear();
                    if let Some(up) = &lv.up {
                        cands.push(up[q]);
                    }
                    for &(dx, dy) in &prop {
                        for st in [step, 1] {
                            let (nx, ny) = (x as isize + dx * st, y as isize + dy * st);
                            if nx < 0 || ny < 0 || nx as usize >= tw || ny as usize >= th {
                                continue;
                            }
                            let sn = prev[ny as usize * tw + nx as usize];
                            let set = std::iter::once(sn)
                                .chain(lv.kcoh[sn as usize * lv.k..(sn as usize + 1) * lv.k].iter().copied());
                            for c in set {
                                if let Some(c) = lv.shifted(c, (dx * st, dy * st)) {
                                    if !cands.contains(&c) {
                                        cands.push(c);
                                    }
                                }
                            }
                        }
                    }
                    for &c in &cands {
                        let d = lv.dist(q, &bq, mask, c as usize, best.0);
                        if (d, c) < best {
                            best = (d, c);
                        }
                    }
                    // Non-coherent candidates: nearest neighbour and random search.
                    let mut rng = Rng::stream(p.seed ^ ((l as u64) << 56), ((it * 2 + parity) * n + q) as u64);
                    let mut others = vec![lv.ann[q]];
                    let (cx, cy) = ((best.1 as usize % lv.sw) as isize, (best.1 as usize / lv.sw) as isize);
                    let mut radius = lv.sw.max(lv.sh) as isize;
                    while radius >= 1 {
                        let rx =
                            (cx + rng.below(2 * radius as usize + 1) as isize - radius).clamp(0, lv.sw as isize - 1);
                        let ry =
                            (cy + rng.below(2 * radius as usize + 1) as isize - radius).clamp(0, lv.sh as isize - 1);
                        others.push((ry as usize * lv.sw + rx as usize) as u32);
                        radius /= 2;
                    }
                    for c in others {
                        let d = lv.dist(q, &bq, mask, c as usize, best.0 / lv.coherence_factor);
                        if d * lv.coherence_factor < best.0 {
                            best = (d, c);
                        }
                    }
                    out[x] = best.1;
                }
            });
        }
    }
    s
}

/// Algorithm 3 given the precomputed source: projects the target feature `b`
/// (same channels as the source feature) onto A's appearance space and runs
/// the multi-level analogy. The map has `b`'s size; every coordinate lies
/// inside the source.
pub fn synthesize(idx: &SourceIndex, b: &Image, p: &AnalogyParams) -> Result<CoordMap, AnalogyError> {
    p.validate_search()?;
    check_image(b, "target feature")?;
    if b.channels() != idx.feature.channels {
        return Err(AnalogyError::Channels { what: "target feature", want: idx.feature.channels, got: b.channels() });
    }
    let bb = idx.feature.project(b)?;
    let levels =
        idx.levels().min(pyramid::level_count(b.width(), b.height(), idx.params.min_level_size, idx.params.max_levels));
    let bp = pyramid::build(&bb, levels);
    let mut coarse: Option<Vec<u32>> = None;
    for l in (0..levels).rev() {
        let offsets = match p.method {
            SearchMethod::Coherence => causal(p.radius.max(1)),
            SearchMethod::PatchMatch => square(p.radius.max(1)).into_iter().filter(|&o| o != (0, 0)).collect(),
        };
        let lv = make_level(idx, l, levels, &bp, coarse.as_deref(), offsets, p);
        let s = match p.method {
            SearchMethod::Coherence => scanline(&lv, p.strip_rows),
            SearchMethod::PatchMatch => {
                let init = lv.up.clone().unwrap_or_else(|| lv.ann.clone());
                patchmatch(&lv, init, l, p)
            }
        };
        coarse = Some(s);
    }
    let s = coarse.unwrap();
    let sw = idx.width;
    let coords = s.iter().flat_map(|&j| [j % sw as u32, j / sw as u32]).collect();
    Ok(CoordMap::new(b.width(), b.height(), idx.width, idx.height, coords))
}

/// Single-level plain nearest-neighbour texture transfer, the baseline the
/// analogy must beat: each target texel takes the source texel whose raw
/// (2r+1)^2 feature neighbourhood is nearest (exact kd-tree search, no
/// pyramid, no coherence).
pub fn nearest_neighbour_transfer(a: &Image, b: &Image, radius: usize) -> Result<CoordMap, AnalogyError> {
    check_image(a, "source feature")?;
    check_image(b, "target feature")?;
    if a.channels() != b.channels() {
        return Err(AnalogyError::Channels { what: "target feature", want: a.channels(), got: b.channels() });
    }
    let off = square(radius);
    let c = a.channels();
    let vecs = |img: &Image| -> Vec<f32> {
        let (w, h) = (img.width(), img.height());
        (0..w * h)
            .flat_map(|j| {
                let (x, y) = ((j % w) as isize, (j / w) as isize);
                off.iter().flat_map(move |&(dx, dy)| img.data()[clamp_at(x + dx, y + dy, w, h) * c..][..c].to_vec())
            })
            .collect()
    };
    let dim = off.len() * c;
    let (va, vb) = (vecs(a), vecs(b));
    let tree = KdTree::build(&va, dim);
    let aw = a.width() as u32;
    let coords: Vec<u32> = (0..b.width() * b.height())
        .into_par_iter()
        .flat_map_iter(|q| {
            let j = tree.nearest(&vb[q * dim..(q + 1) * dim], 1, |_| true)[0].1;
            [j % aw, j / aw]
        })
        .collect();
    Ok(CoordMap::new(b.width(), b.height(), a.width(), a.height(), coords))
}
