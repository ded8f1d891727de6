//! The compressed BTF: per decorrelated channel a set of low-rank blocks
//! (global SVD is one block) or a Tucker core with mode factors, plus the
//! inverse colour transform. Factor values are rounded to IEEE half floats
//! (dissertation §4.4: "all data values will be stored as half precision")
//! and kept in memory as the f32 values of those halves, so decoding reads
//! f32 while the stored and encoded form is exactly the halves.
#![allow(clippy::needless_range_loop)] // index arithmetic over several arrays at once

use crate::decorrelate::{ColourModel, ColourTransform};
use crate::linalg::dot;
use crate::{BtfSource, Sampling};
use half::f16;
use meso_engine::codec::{Reader, Writer};
use meso_engine::{CodecError, Data, Value};
use rayon::prelude::*;
use std::any::Any;
use std::sync::Arc;

/// Rounds to the nearest half float, returned as f32.
pub fn to_half(x: f32) -> f32 {
    f16::from_f32(x).to_f32()
}

/// Texels per parallel chunk of image decoding (fixed, thread-independent).
const DECODE_CHUNK: usize = 1024;

/// One low-rank block: `value(i, j) = sum_k scale[k] spatial[i][k] angular[j][k]`
/// for local row i and local column j. Columns of `spatial` and `angular`
/// are normalised to max |.| = 1 before rounding to half, so HDR values far
/// beyond the half range survive; `scale` is stored as f32.
#[derive(Clone, Debug, PartialEq)]
pub struct Block {
    pub rows: usize,
    pub cols: usize,
    pub rank: usize,
    pub scale: Vec<f32>,
    /// rows x rank, row-major, half-representable.
    pub spatial: Vec<f32>,
    /// cols x rank, row-major, half-representable.
    pub angular: Vec<f32>,
}

impl Block {
    /// Builds a block from unnormalised factors `spatial` (rows x k) and
    /// `angular` (cols x k), dropping all-zero components.
    pub fn from_factors(rows: usize, cols: usize, k: usize, spatial: &[f64], angular: &[f64]) -> Self {
        let mut b = Block { rows, cols, rank: 0, scale: vec![], spatial: vec![], angular: vec![] };
        let mut keep = vec![];
        for t in 0..k {
            let ms = (0..rows).map(|i| spatial[i * k + t].abs()).fold(0.0, f64::max);
            let ma = (0..cols).map(|j| angular[j * k + t].abs()).fold(0.0, f64::max);
            if ms > 0.0 && ma > 0.0 && (ms * ma).is_finite() {
                keep.push((t, ms, ma));
            }
        }
        b.rank = keep.len();
        b.scale = keep.iter().map(|&(_, ms, ma)| (ms * ma) as f32).collect();
        b.spatial = vec![0.0; rows * b.rank];
        b.angular = vec![0.0; cols * b.rank];
        for (o, &(t, ms, ma)) in keep.iter().enumerate() {
            for i in 0..rows {
                b.spatial[i * b.rank + o] = to_half((spatial[i * k + t] / ms) as f32);
            }
            for j in 0..cols {
                b.angular[j * b.rank + o] = to_half((angular[j * k + t] / ma) as f32);
            }
        }
        b
    }

    fn stored_bytes(&self) -> u64 {
        ((self.rows + self.cols) * self.rank * 2 + self.rank * 4) as u64
    }
}

/// A channel factorized block-wise. Rows (texels) and columns (view, light
/// pairs) are each partitioned; block (a, b) holds the rows labelled a and
/// the columns labelled b. `row_local[j]` is texel j's index inside its row
/// cluster (rows in increasing texel order), so a sample decodes in O(rank).
/// The global method is the 1 x 1 partition.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelBlocks {
    pub row_clusters: usize,
    pub col_clusters: usize,
    pub row_label: Vec<u32>,
    pub row_local: Vec<u32>,
    pub col_label: Vec<u32>,
    pub col_local: Vec<u32>,
    /// Indexed `a * col_clusters + b`.
    pub blocks: Vec<Block>,
}

/// Local indices from labels: position of each item among its cluster's items.
pub fn local_indices(labels: &[u32], clusters: usize) -> Vec<u32> {
    let mut next = vec![0u32; clusters];
    labels
        .iter()
        .map(|&l| {
            let i = next[l as usize];
            next[l as usize] += 1;
            i
        })
        .collect()
}

impl ChannelBlocks {
    /// The 1 x 1 partition (a global factorization) holding `block`.
    pub fn whole(block: Block) -> Self {
        let (n, m) = (block.rows, block.cols);
        ChannelBlocks {
            row_clusters: 1,
            col_clusters: 1,
            row_label: vec![0; n],
            row_local: (0..n as u32).collect(),
            col_label: vec![0; m],
            col_local: (0..m as u32).collect(),
            blocks: vec![block],
        }
    }
    fn stored_bytes(&self) -> u64 {
        let idx = |clusters: usize, n: usize| if clusters > 1 { 2 * n as u64 } else { 0 };
        self.blocks.iter().map(Block::stored_bytes).sum::<u64>()
            + idx(self.row_clusters, self.row_label.len())
            + idx(self.col_clusters, self.col_label.len())
    }
    #[inline]
    fn sample(&self, j: usize, r: usize) -> f32 {
        let blk = &self.blocks[self.row_label[j] as usize * self.col_clusters + self.col_label[r] as usize];
        let k = blk.rank;
        let s = &blk.spatial[self.row_local[j] as usize * k..][..k];
        let a = &blk.angular[self.col_local[r] as usize * k..][..k];
        // same operations and order as the image path (s . (scale * a))
        let mut g = [0f32; 64];
        if k <= g.len() {
            for t in 0..k {
                g[t] = blk.scale[t] * a[t];
            }
            return dot(s, &g[..k]);
        }
        let g: Vec<f32> = (0..k).map(|t| blk.scale[t] * a[t]).collect();
        dot(s, &g)
    }
    /// Per row cluster, the scaled angular vector of column r.
    fn column_vectors(&self, r: usize) -> Vec<Vec<f32>> {
        let (b, lr) = (self.col_label[r] as usize, self.col_local[r] as usize);
        (0..self.row_clusters)
            .map(|a| {
                let blk = &self.blocks[a * self.col_clusters + b];
                (0..blk.rank).map(|t| blk.scale[t] * blk.angular[lr * blk.rank + t]).collect()
            })
            .collect()
    }
    /// Spatial row of texel j in the block of its row cluster and column cluster `b`.
    #[inline]
    fn spatial_row(&self, j: usize, b: usize) -> &[f32] {
        let blk = &self.blocks[self.row_label[j] as usize * self.col_clusters + b];
        &blk.spatial[self.row_local[j] as usize * blk.rank..][..blk.rank]
    }
}

/// A Tucker-factorized channel: core tensor (row-major over the mode ranks)
/// and one factor matrix per mode (mode size x rank, row-major), all
/// half-representable except `scale`, plus the mean reflectance function
/// (`mean[r]`, f32 so HDR means survive, added back on decode). Modes are (texels, views, lights) or
/// (image rows, image columns, views, lights).
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelTucker {
    pub dims: Vec<usize>,
    pub ranks: Vec<usize>,
    pub scale: f32,
    pub core: Vec<f32>,
    pub factors: Vec<Vec<f32>>,
    pub mean: Vec<f32>,
}

impl ChannelTucker {
    fn stored_bytes(&self) -> u64 {
        let f: usize = self.factors.iter().map(Vec::len).sum();
        ((self.core.len() + f) * 2 + self.mean.len() * 4 + 4) as u64
    }
    /// Contracts the core with the view and light factor rows, leaving the
    /// spatial modes: a vector of size prod(spatial ranks).
    fn contract_angular(&self, v: usize, l: usize) -> Vec<f32> {
        let nm = self.dims.len();
        let (rv, rl) = (self.ranks[nm - 2], self.ranks[nm - 1]);
        let fv = &self.factors[nm - 2][v * rv..][..rv];
        let fl = &self.factors[nm - 1][l * rl..][..rl];
        let sp: usize = self.ranks[..nm - 2].iter().product();
        let mut out = vec![0f32; sp];
        for (s, o) in out.iter_mut().enumerate() {
            let base = s * rv * rl;
            let mut acc = 0.0f32;
            for a in 0..rv {
                acc += fv[a] * dot(&self.core[base + a * rl..][..rl], fl);
            }
            *o = acc * self.scale;
        }
        out
    }
    /// Value of texel (x, y) = j given the contracted core `g`.
    #[inline]
    fn texel(&self, g: &[f32], j: usize, width: usize) -> f32 {
        if self.dims.len() == 3 {
            let r0 = self.ranks[0];
            let f = &self.factors[0][j * r0..][..r0];
            dot(f, g)
        } else {
            let (r0, r1) = (self.ranks[0], self.ranks[1]);
            let (x, y) = (j % width, j / width);
            let fy = &self.factors[0][y * r0..][..r0];
            let fx = &self.factors[1][x * r1..][..r1];
            let mut acc = 0.0f32;
            for a in 0..r0 {
                acc += fy[a] * dot(&g[a * r1..][..r1], fx);
            }
            acc
        }
    }
}

/// Factors of all channels, one representation for the whole BTF.
#[derive(Clone, Debug, PartialEq)]
pub enum Repr {
    Blocks(Vec<ChannelBlocks>),
    Tucker(Vec<ChannelTucker>),
}

/// A factorized BTF: implements [`BtfSource`] (decoded values are in the
/// original colour space) and the engine's [`Data`] ("Factorized").
#[derive(Clone, Debug, PartialEq)]
pub struct Factorized {
    pub width: usize,
    pub height: usize,
    pub views: Sampling,
    pub lights: Sampling,
    pub transform: ColourTransform,
    /// Short method description, e.g. "global r=32".
    pub method: String,
    pub repr: Repr,
}

impl Factorized {
    pub fn texels(&self) -> usize {
        self.width * self.height
    }
    pub fn angular(&self) -> usize {
        self.views.len() * self.lights.len()
    }
    /// Bytes of stored data: factors as halves (2 bytes), scales as f32,
    /// cluster labels as u16 where a partition has more than one cluster.
    pub fn stored_bytes(&self) -> u64 {
        let f: u64 = match &self.repr {
            Repr::Blocks(c) => c.iter().map(ChannelBlocks::stored_bytes).sum(),
            Repr::Tucker(c) => c.iter().map(ChannelTucker::stored_bytes).sum(),
        };
        f + 4 * 12 + 8
    }
    /// Raw half-float size of the BTF this encodes, the ratio's baseline.
    pub fn raw_half_bytes(&self) -> u64 {
        (self.texels() * self.angular() * self.transform.channels * 2) as u64
    }
    /// Number of stored components per channel (global method: including the mean).
    pub fn ranks(&self) -> Vec<usize> {
        match &self.repr {
            Repr::Blocks(c) => c.iter().map(|b| b.blocks.iter().map(|x| x.rank).max().unwrap_or(0)).collect(),
            Repr::Tucker(c) => c.iter().map(|t| t.ranks.iter().product()).collect(),
        }
    }

    /// Decorrelated-space value of channel c, texel j, column r.
    fn raw_sample(&self, c: usize, j: usize, r: usize) -> f32 {
        match &self.repr {
            Repr::Blocks(ch) => ch[c].sample(j, r),
            Repr::Tucker(ch) => {
                let t = &ch[c];
                let l = self.lights.len();
                let g = t.contract_angular(r / l, r % l);
                t.texel(&g, j, self.width) + t.mean[r]
            }
        }
    }

    /// The decoded reflectance functions of texel j, `out[c * (V L) + r]`.
    pub fn decode_reflectance(&self, j: usize, out: &mut [f32]) {
        let (m, ch) = (self.angular(), self.transform.channels);
        for c in 0..ch {
            for r in 0..m {
                out[c * m + r] = self.raw_sample(c, j, r);
            }
        }
        let mut px = vec![0f32; ch];
        for r in 0..m {
            for c in 0..ch {
                px[c] = out[c * m + r];
            }
            self.transform.inverse(&mut px);
            for c in 0..ch {
                out[c * m + r] = px[c];
            }
        }
    }

    /// Several images at once, `out[i * W H C + (y W + x) C + c]` for
    /// `pairs[i] = (view, light)`. Reads each texel's factors once for all
    /// images (the batched path: e.g. all lights of one view).
    pub fn decode_images(&self, pairs: &[(usize, usize)], out: &mut [f32]) {
        let (n, ch) = (self.texels(), self.transform.channels);
        let img = n * ch;
        assert_eq!(out.len(), pairs.len() * img, "decode_images: output size");
        let l = self.lights.len();
        match &self.repr {
            Repr::Blocks(chans) => {
                // per image, per channel: column cluster and per-row-cluster scaled angular vectors
                #[allow(clippy::type_complexity)]
                let cols: Vec<Vec<(usize, Vec<Vec<f32>>)>> = pairs
                    .iter()
                    .map(|&(v, li)| {
                        let r = v * l + li;
                        chans.iter().map(|cb| (cb.col_label[r] as usize, cb.column_vectors(r))).collect()
                    })
                    .collect();
                let chunks: Vec<(usize, usize)> = (0..n.div_ceil(DECODE_CHUNK))
                    .map(|i| (i * DECODE_CHUNK, ((i + 1) * DECODE_CHUNK).min(n)))
                    .collect();
                let parts: Vec<Vec<f32>> = chunks
                    .par_iter()
                    .map(|&(j0, j1)| {
                        let mut part = vec![0f32; pairs.len() * (j1 - j0) * ch];
                        let mut px = vec![0f32; ch];
                        for j in j0..j1 {
                            for (p, colv) in cols.iter().enumerate() {
                                for (c, cb) in chans.iter().enumerate() {
                                    let (b, ref vecs) = colv[c];
                                    let s = cb.spatial_row(j, b);
                                    px[c] = dot(s, &vecs[cb.row_label[j] as usize]);
                                }
                                self.transform.inverse(&mut px);
                                part[(p * (j1 - j0) + j - j0) * ch..][..ch].copy_from_slice(&px);
                            }
                        }
                        part
                    })
                    .collect();
                scatter(&chunks, &parts, pairs.len(), img, ch, out);
            }
            Repr::Tucker(chans) => {
                let gs: Vec<Vec<Vec<f32>>> =
                    pairs.iter().map(|&(v, li)| chans.iter().map(|t| t.contract_angular(v, li)).collect()).collect();
                let chunks: Vec<(usize, usize)> = (0..n.div_ceil(DECODE_CHUNK))
                    .map(|i| (i * DECODE_CHUNK, ((i + 1) * DECODE_CHUNK).min(n)))
                    .collect();
                let parts: Vec<Vec<f32>> = chunks
                    .par_iter()
                    .map(|&(j0, j1)| {
                        let mut part = vec![0f32; pairs.len() * (j1 - j0) * ch];
                        let mut px = vec![0f32; ch];
                        for (p, &(v, li)) in pairs.iter().enumerate() {
                            let r = v * l + li;
                            for j in j0..j1 {
                                for (c, t) in chans.iter().enumerate() {
                                    px[c] = t.texel(&gs[p][c], j, self.width) + t.mean[r];
                                }
                                self.transform.inverse(&mut px);
                                part[(p * (j1 - j0) + j - j0) * ch..][..ch].copy_from_slice(&px);
                            }
                        }
                        part
                    })
                    .collect();
                scatter(&chunks, &parts, pairs.len(), img, ch, out);
            }
        }
    }
}

fn scatter(chunks: &[(usize, usize)], parts: &[Vec<f32>], images: usize, img: usize, ch: usize, out: &mut [f32]) {
    for (&(j0, j1), part) in chunks.iter().zip(parts) {
        let w = (j1 - j0) * ch;
        for p in 0..images {
            out[p * img + j0 * ch..][..w].copy_from_slice(&part[p * w..][..w]);
        }
    }
}

impl BtfSource for Factorized {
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
    fn decode(&self, v: usize, l: usize, x: usize, y: usize, out: &mut [f32]) {
        let (j, r) = (y * self.width + x, v * self.lights.len() + l);
        for (c, o) in out.iter_mut().enumerate().take(self.transform.channels) {
            *o = self.raw_sample(c, j, r);
        }
        self.transform.inverse(&mut out[..self.transform.channels]);
    }
    fn decode_image(&self, v: usize, l: usize, out: &mut [f32]) {
        self.decode_images(&[(v, l)], out);
    }
    fn storage(&self) -> crate::btf::Storage {
        crate::btf::Storage::Factorized
    }
    fn resident_bytes(&self) -> u64 {
        // factors as f32 in memory: twice their stored halves
        2 * self.stored_bytes()
    }
    /// O(C V L rank) per texel: global factorizations in one product per
    /// channel and block of 256 texels, others texel by texel.
    fn read_texels(&self, start: usize, count: usize, out: &mut [f32]) -> Result<(), crate::BtfError> {
        let row = self.transform.channels * self.angular();
        match global_blocks(self) {
            Some(chans) => {
                out[..count * row].par_chunks_mut(256 * row.max(1)).enumerate().for_each(|(b, o)| {
                    let src: Vec<usize> = (0..o.len() / row).map(|t| start + b * 256 + t).collect();
                    let mut acc = vec![0f64; o.len()];
                    accumulate_global(self, chans, &src, 1.0, &mut acc);
                    o.iter_mut().zip(&acc).for_each(|(d, a)| *d = *a as f32);
                });
            }
            None => out[..count * row]
                .par_chunks_mut(row.max(1))
                .enumerate()
                .for_each(|(t, o)| self.decode_reflectance(start + t, o)),
        }
        Ok(())
    }
    fn accumulate(&self, src: &[usize], weight: f64, acc: &mut [f64]) -> Result<(), crate::BtfError> {
        match global_blocks(self) {
            Some(chans) => accumulate_global(self, chans, src, weight, acc),
            None => {
                let row = self.transform.channels * self.angular();
                let mut buf = vec![0f32; row];
                for (t, &s) in src.iter().enumerate() {
                    self.decode_reflectance(s, &mut buf);
                    acc[t * row..][..row].iter_mut().zip(&buf).for_each(|(a, b)| *a += weight * *b as f64);
                }
            }
        }
        Ok(())
    }
    /// Global factorizations in a linear colour model (RGB, YUV, PCA).
    fn low_rank(&self) -> Option<crate::btf::LowRank<'_>> {
        let chans = global_blocks(self)?;
        if self.transform.model == ColourModel::LogLumaChroma {
            return None;
        }
        let c = self.transform.channels;
        let (matrix, offset) = crate::btf::affine_map(c, |x| {
            let mut px: Vec<f32> = x.iter().map(|v| *v as f32).collect();
            self.transform.inverse(&mut px);
            x.iter_mut().zip(&px).for_each(|(o, p)| *o = *p as f64);
        });
        let channels = chans
            .iter()
            .map(|cb| {
                let b = &cb.blocks[0];
                let k = b.rank;
                let g: Vec<f32> = (0..b.cols * k).map(|i| b.scale[i % k] * b.angular[i]).collect();
                crate::btf::LowRankChannel {
                    k,
                    spatial: std::borrow::Cow::Borrowed(&b.spatial[..]),
                    angular: std::borrow::Cow::Owned(g),
                    mean: std::borrow::Cow::Owned(Vec::new()),
                }
            })
            .collect();
        Some(crate::btf::LowRank { channels, matrix, offset, light_cos: None })
    }
}

/// The global factorization of every channel (one block), if that is what `f` holds.
pub(crate) fn global_blocks(f: &Factorized) -> Option<&[ChannelBlocks]> {
    match &f.repr {
        Repr::Blocks(ch) if ch.iter().all(|c| c.row_clusters == 1 && c.col_clusters == 1) => Some(ch),
        _ => None,
    }
}

/// Decodes the texels `src` of a globally factorized BTF with one product
/// `S G^T` per channel (S: the gathered spatial rows, G: the scaled angular
/// factors), undoes the colour transform and adds `weight` times the result.
fn accumulate_global(f: &Factorized, chans: &[ChannelBlocks], src: &[usize], weight: f64, acc: &mut [f64]) {
    use faer::linalg::matmul::matmul;
    use faer::{Accum, MatMut, MatRef, Par};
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

/// One DFMF channel: `(U row-major (V L) x k, SV row-major texels x k, k)`.
pub type DfmfChannel = (Vec<f32>, Vec<f32>, usize);

// ---- engine value: lossless encoding (halves as u16 bits) ----

fn put_halves(w: &mut Writer, v: &[f32]) {
    let mut b = Vec::with_capacity(v.len() * 2);
    for x in v {
        b.extend_from_slice(&f16::from_f32(*x).to_bits().to_le_bytes());
    }
    w.bytes(&b);
}

fn get_halves(r: &mut Reader) -> Result<Vec<f32>, CodecError> {
    let b = r.bytes()?;
    if b.len() % 2 != 0 {
        return Err(CodecError::new("Factorized", "odd half-float byte count"));
    }
    Ok(b.chunks_exact(2).map(|c| f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32()).collect())
}

use crate::values::{get_sampling, put_sampling};

fn bad(reason: &str) -> CodecError {
    CodecError::new("Factorized", reason)
}

impl Data for Factorized {
    fn type_name(&self) -> &'static str {
        "Factorized"
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let mut w = Writer::new(out);
        w.u64(self.width as u64);
        w.u64(self.height as u64);
        put_sampling(&mut w, &self.views);
        put_sampling(&mut w, &self.lights);
        let t = &self.transform;
        w.u32(t.model.dfmf_code() as u32);
        w.u64(t.channels as u64);
        w.f32s(&t.matrix.iter().flatten().copied().chain(t.mean).collect::<Vec<_>>());
        w.str(&self.method);
        match &self.repr {
            Repr::Blocks(chans) => {
                w.u8(0);
                w.u64(chans.len() as u64);
                for cb in chans {
                    w.u64(cb.row_clusters as u64);
                    w.u64(cb.col_clusters as u64);
                    w.u32s(&cb.row_label);
                    w.u32s(&cb.col_label);
                    for b in &cb.blocks {
                        w.u64(b.rows as u64);
                        w.u64(b.cols as u64);
                        w.u64(b.rank as u64);
                        w.f32s(&b.scale);
                        put_halves(&mut w, &b.spatial);
                        put_halves(&mut w, &b.angular);
                    }
                }
            }
            Repr::Tucker(chans) => {
                w.u8(1);
                w.u64(chans.len() as u64);
                for t in chans {
                    w.u64(t.dims.len() as u64);
                    for (d, r) in t.dims.iter().zip(&t.ranks) {
                        w.u64(*d as u64);
                        w.u64(*r as u64);
                    }
                    w.f32(t.scale);
                    put_halves(&mut w, &t.core);
                    for f in &t.factors {
                        put_halves(&mut w, f);
                    }
                    w.f32s(&t.mean);
                }
            }
        }
    }
    /// Counted from the encoding (once per value: the engine keeps the figure).
    fn resident_bytes(&self) -> u64 {
        let mut bytes = Vec::new();
        self.encode(&mut bytes);
        bytes.len() as u64
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

impl Factorized {
    /// Decoder registered with the engine for the disk cache. Checks every
    /// size and index so a corrupt entry is an error, never a panic.
    pub fn decode_value(bytes: &[u8]) -> Result<Value, CodecError> {
        let mut r = Reader::new(bytes, "Factorized");
        let width = r.u64()? as usize;
        let height = r.u64()? as usize;
        let views = get_sampling(&mut r)?;
        let lights = get_sampling(&mut r)?;
        let model = match r.u32()? {
            0 => ColourModel::Rgb,
            1 => ColourModel::Yuv,
            3 => ColourModel::Pca,
            11 => ColourModel::LogLumaChroma,
            _ => return Err(bad("unknown colour model")),
        };
        let channels = r.len(1)?;
        let tm = r.f32s()?;
        if tm.len() != 12 {
            return Err(bad("colour transform size"));
        }
        let mut matrix = [[0f32; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                matrix[i][j] = tm[3 * i + j];
            }
        }
        let transform = ColourTransform { model, matrix, mean: [tm[9], tm[10], tm[11]], channels };
        let method = r.string()?;
        let n = width.checked_mul(height).ok_or_else(|| bad("size overflow"))?;
        let (nv, nl) = (views.len(), lights.len());
        let m = nv * nl;
        let repr = match r.u8()? {
            0 => {
                let nc = r.len(1)?;
                let mut chans = Vec::with_capacity(nc);
                for _ in 0..nc {
                    let rc = r.len(1)?;
                    let cc = r.len(1)?;
                    let row_label = r.u32s()?;
                    let col_label = r.u32s()?;
                    if row_label.len() != n || col_label.len() != m || rc == 0 || cc == 0 {
                        return Err(bad("partition sizes"));
                    }
                    if row_label.iter().any(|&x| x as usize >= rc) || col_label.iter().any(|&x| x as usize >= cc) {
                        return Err(bad("cluster label out of range"));
                    }
                    let mut rcount = vec![0usize; rc];
                    row_label.iter().for_each(|&x| rcount[x as usize] += 1);
                    let mut ccount = vec![0usize; cc];
                    col_label.iter().for_each(|&x| ccount[x as usize] += 1);
                    let mut blocks = Vec::with_capacity(rc * cc);
                    for a in 0..rc {
                        for b in 0..cc {
                            let rows = r.u64()? as usize;
                            let cols = r.u64()? as usize;
                            let rank = r.len(1)?;
                            let scale = r.f32s()?;
                            let spatial = get_halves(&mut r)?;
                            let angular = get_halves(&mut r)?;
                            if rows != rcount[a]
                                || cols != ccount[b]
                                || scale.len() != rank
                                || spatial.len() != rows * rank
                                || angular.len() != cols * rank
                            {
                                return Err(bad("block sizes"));
                            }
                            blocks.push(Block { rows, cols, rank, scale, spatial, angular });
                        }
                    }
                    let row_local = local_indices(&row_label, rc);
                    let col_local = local_indices(&col_label, cc);
                    chans.push(ChannelBlocks {
                        row_clusters: rc,
                        col_clusters: cc,
                        row_label,
                        row_local,
                        col_label,
                        col_local,
                        blocks,
                    });
                }
                Repr::Blocks(chans)
            }
            1 => {
                let nc = r.len(1)?;
                let mut chans = Vec::with_capacity(nc);
                for _ in 0..nc {
                    let nm = r.len(16)?;
                    let mut dims = vec![];
                    let mut ranks = vec![];
                    for _ in 0..nm {
                        dims.push(r.u64()? as usize);
                        ranks.push(r.u64()? as usize);
                    }
                    let expect: Vec<usize> = if nm == 3 { vec![n, nv, nl] } else { vec![height, width, nv, nl] };
                    if dims != expect || ranks.iter().zip(&dims).any(|(r, d)| r > d) {
                        return Err(bad("tucker dimensions"));
                    }
                    let scale = r.f32()?;
                    let core = get_halves(&mut r)?;
                    if core.len() != ranks.iter().product::<usize>() {
                        return Err(bad("core size"));
                    }
                    let mut factors = vec![];
                    for i in 0..nm {
                        let f = get_halves(&mut r)?;
                        if f.len() != dims[i] * ranks[i] {
                            return Err(bad("factor size"));
                        }
                        factors.push(f);
                    }
                    let mean = r.f32s()?;
                    if mean.len() != m {
                        return Err(bad("mean size"));
                    }
                    chans.push(ChannelTucker { dims, ranks, scale, core, factors, mean });
                }
                Repr::Tucker(chans)
            }
            _ => return Err(bad("unknown representation")),
        };
        r.finish()?;
        let nchan = match &repr {
            Repr::Blocks(c) => c.len(),
            Repr::Tucker(c) => c.len(),
        };
        if nchan != channels {
            return Err(bad("channel count"));
        }
        Ok(Arc::new(Factorized { width, height, views, lights, transform, method, repr }))
    }

    /// DFMF export of a global (1 x 1 block) factorization: per channel
    /// `(U, SV, k)` with U = (V L) x k angular factor and SV = texels x k
    /// spatial factor (the stored scale folded into SV), the mean already one
    /// of the k components (DFMF has no mean field). `None` for other methods.
    pub fn dfmf_factors(&self) -> Option<Vec<DfmfChannel>> {
        let Repr::Blocks(chans) = &self.repr else { return None };
        chans
            .iter()
            .map(|cb| {
                if cb.blocks.len() != 1 {
                    return None;
                }
                let b = &cb.blocks[0];
                let k = b.rank;
                let sv: Vec<f32> = (0..b.rows * k).map(|i| b.spatial[i] * b.scale[i % k]).collect();
                Some((b.angular.clone(), sv, k))
            })
            .collect()
    }
}
