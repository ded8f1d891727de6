//! DFMF, the decorrelated full-matrix factorisation of the Bonn database
//! (bonn-btf.md §4): colours are transformed to a decorrelated space, and
//! each resulting channel's (V L) x (W H) matrix is stored as a truncated SVD
//! `U (S V^T)`. [`Dfmf`] keeps the factors as they are (never densified) and
//! decodes single samples or whole images from them, the dissertation's
//! "decoding from the compressed representation" (ch. 4).
//!
//! Storage precision: f16 and f32 factors are held as f32 (f16 widens
//! exactly), f64 factors stay f64. The channel's [`Scalar`] records the file
//! precision; constructing a [`Dfmf`] rounds the factors to it, so what
//! decodes in memory is exactly what the written file holds.

use super::bin::{Bin, Out};
use super::bonn::{self, BtfMeta, Signature};
use super::panels::{self, Isa, Lanes, Panels, LANES};
use super::FormatError;
use crate::btf::{BtfSource, Sampling};
use half::f16;
use meso_engine::codec::{Reader, Writer};
use meso_engine::{CodecError, Data, Value};
use rayon::prelude::*;
use std::any::Any;
use std::io::{Read, Write};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Scalar type of a channel's factors in the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scalar {
    F16,
    F32,
    F64,
}

impl Scalar {
    pub fn size(self) -> u8 {
        match self {
            Scalar::F16 => 2,
            Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
    pub fn from_size(s: u8) -> Result<Self, FormatError> {
        match s {
            2 => Ok(Scalar::F16),
            4 => Ok(Scalar::F32),
            8 => Ok(Scalar::F64),
            other => Err(FormatError::ScalarSize(other)),
        }
    }
}

/// Factor values: f32 (for f16 and f32 files) or f64.
#[derive(Clone, Debug, PartialEq)]
pub enum Factors {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl Factors {
    pub fn len(&self) -> usize {
        match self {
            Factors::F32(v) => v.len(),
            Factors::F64(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn get(&self, i: usize) -> f64 {
        match self {
            Factors::F32(v) => v[i] as f64,
            Factors::F64(v) => v[i],
        }
    }
    /// Values widened to f64 (for comparisons and exports).
    pub fn to_f64(&self) -> Vec<f64> {
        match self {
            Factors::F32(v) => v.iter().map(|&x| x as f64).collect(),
            Factors::F64(v) => v.clone(),
        }
    }
    /// Rounded to the precision of `s` and stored as documented on the module.
    fn rounded(&self, s: Scalar) -> Factors {
        match (s, self) {
            (Scalar::F16, Factors::F32(v)) => Factors::F32(v.iter().map(|&x| f16::from_f32(x).to_f32()).collect()),
            (Scalar::F16, Factors::F64(v)) => Factors::F32(v.iter().map(|&x| f16::from_f64(x).to_f32()).collect()),
            (Scalar::F32, Factors::F32(v)) => Factors::F32(v.clone()),
            (Scalar::F32, Factors::F64(v)) => Factors::F32(v.iter().map(|&x| x as f32).collect()),
            (Scalar::F64, Factors::F32(v)) => Factors::F64(v.iter().map(|&x| x as f64).collect()),
            (Scalar::F64, Factors::F64(v)) => Factors::F64(v.clone()),
        }
    }
    fn first_non_finite(&self) -> Option<usize> {
        match self {
            Factors::F32(v) => v.iter().position(|x| !x.is_finite()),
            Factors::F64(v) => v.iter().position(|x| !x.is_finite()),
        }
    }
    fn write<W: Write>(&self, o: &mut Out<W>, s: Scalar) -> Result<(), FormatError> {
        let mut buf = Vec::with_capacity(self.len().min(1 << 16) * s.size() as usize);
        for i in 0..self.len() {
            let x = self.get(i);
            match s {
                Scalar::F16 => buf.extend_from_slice(&f16::from_f64(x).to_le_bytes()),
                Scalar::F32 => buf.extend_from_slice(&(x as f32).to_le_bytes()),
                Scalar::F64 => buf.extend_from_slice(&x.to_le_bytes()),
            }
            if buf.len() >= 1 << 20 {
                o.bytes(&buf)?;
                buf.clear();
            }
        }
        o.bytes(&buf)
    }
}

/// Colour models (btflib's numbering, bonn-btf.md §4.3). The decodable ones
/// are listed first; `Lab`, the spectral models and unknown codes are kept
/// so that files can be described, but [`Dfmf`] refuses them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColorModel {
    /// 0: the stored channels are the output channels (any channel count).
    Rgb,
    /// 1: YUV, converted with btflib's YUV->RGB matrix.
    Yuv,
    /// 3: PCA, `rgb_j = sum_i d_i M[i][j] + mean_j`.
    Pca,
    /// 4: YCoCg.
    YCoCg,
    /// 9: `Y = exp(d0) - eps`, then YUV.
    YlogUv,
    /// 10: `Y = exp(d0) - eps`, `U, V = sign(d) eps exp(|d|)`, then YUV.
    YlogUlogVlog,
    /// 11: `Y = exp(d0) - eps`, `U = d1 (Y + eps)`, `V = d2 (Y + eps)`, then
    /// YUV: btflib's formula. btf.hh (and so btf-extractor) instead computes
    /// `U = d1 Y + eps`, `V = d2 Y + eps` and clamps RGB to [0, 1]; the two
    /// agree to about eps and wherever values stay inside [0, 1]. Meso
    /// follows btflib and does not clamp (HDR data exceeds 1).
    YlogUdivYVdivY,
    /// 12: each channel `exp(d) - eps` (any channel count).
    LogRgb,
    /// 2, not decodable (needs MATLAB's Lab->sRGB conversion).
    Lab,
    /// 5 and 6, not decodable.
    Spectral(i32),
    Other(i32),
}

/// btflib's default dynamic-range epsilon.
pub const DRR_EPS: f64 = 1e-5;

impl ColorModel {
    pub fn code(self) -> i32 {
        match self {
            ColorModel::Rgb => 0,
            ColorModel::Yuv => 1,
            ColorModel::Lab => 2,
            ColorModel::Pca => 3,
            ColorModel::YCoCg => 4,
            ColorModel::YlogUv => 9,
            ColorModel::YlogUlogVlog => 10,
            ColorModel::YlogUdivYVdivY => 11,
            ColorModel::LogRgb => 12,
            ColorModel::Spectral(c) | ColorModel::Other(c) => c,
        }
    }
    pub fn from_code(code: i32) -> Self {
        match code {
            0 => ColorModel::Rgb,
            1 => ColorModel::Yuv,
            2 => ColorModel::Lab,
            3 => ColorModel::Pca,
            4 => ColorModel::YCoCg,
            5 | 6 => ColorModel::Spectral(code),
            9 => ColorModel::YlogUv,
            10 => ColorModel::YlogUlogVlog,
            11 => ColorModel::YlogUdivYVdivY,
            12 => ColorModel::LogRgb,
            c => ColorModel::Other(c),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            ColorModel::Rgb => "RGB",
            ColorModel::Yuv => "YUV",
            ColorModel::Lab => "Lab",
            ColorModel::Pca => "PCA",
            ColorModel::YCoCg => "YCoCg",
            ColorModel::YlogUv => "Ylog UV",
            ColorModel::YlogUlogVlog => "Ylog Ulog Vlog",
            ColorModel::YlogUdivYVdivY => "Ylog U/Y V/Y",
            ColorModel::LogRgb => "log RGB",
            ColorModel::Spectral(_) => "spectral",
            ColorModel::Other(_) => "unknown",
        }
    }
    /// Errors unless this model can be decoded for `channels` channels.
    pub fn check(self, channels: usize) -> Result<(), FormatError> {
        match self {
            ColorModel::Lab | ColorModel::Spectral(_) | ColorModel::Other(_) => {
                Err(FormatError::ColorModel { code: self.code() })
            }
            ColorModel::Rgb | ColorModel::LogRgb => Ok(()),
            _ if channels == 3 => Ok(()),
            _ => Err(FormatError::ColorChannels { code: self.code(), channels }),
        }
    }

    /// Undoes the model in place on the stored channel values `d` (§4.3).
    pub fn apply(self, mean: &[f32; 3], m: &[f32; 9], d: &mut [f64]) {
        self.apply_lanes(mean, m, d.as_chunks_mut::<1>().0);
    }

    /// [`ColorModel::apply`] on `N` texels at once, `d[channel][texel]`:
    /// one branch per call and the same arithmetic per texel, so whole
    /// images and single texels decode to the same bits.
    pub(crate) fn apply_lanes<const N: usize>(self, mean: &[f32; 3], m: &[f32; 9], d: &mut [[f64; N]]) {
        fn yuv<const N: usize>(d0: &mut [f64; N], d1: &mut [f64; N], d2: &mut [f64; N]) {
            for i in 0..N {
                let (y, u, v) = (d0[i], d1[i], d2[i]);
                d0[i] = y + 1.13983 * v;
                d1[i] = y - 0.39465 * u - 0.5806 * v;
                d2[i] = y + 2.03211 * u;
            }
        }
        fn ylog<const N: usize>(d0: &mut [f64; N]) {
            for y in d0.iter_mut() {
                *y = y.exp() - DRR_EPS;
            }
        }
        if let ColorModel::Rgb = self {
            return;
        }
        if let ColorModel::LogRgb = self {
            for x in d.iter_mut().flatten() {
                *x = x.exp() - DRR_EPS;
            }
            return;
        }
        let [d0, d1, d2, ..] = d else { unreachable!("three-channel colour model checked on construction") };
        match self {
            ColorModel::Yuv => yuv(d0, d1, d2),
            ColorModel::Pca => {
                for i in 0..N {
                    let x = [d0[i], d1[i], d2[i]];
                    let mix = |j: usize| (0..3).map(|c| x[c] * m[3 * c + j] as f64).sum::<f64>() + mean[j] as f64;
                    (d0[i], d1[i], d2[i]) = (mix(0), mix(1), mix(2));
                }
            }
            ColorModel::YCoCg => {
                for i in 0..N {
                    let (y, co, cg) = (d0[i], d1[i], d2[i]);
                    d0[i] = y + co - cg;
                    d1[i] = y + cg;
                    d2[i] = y - co - cg;
                }
            }
            ColorModel::YlogUv => {
                ylog(d0);
                yuv(d0, d1, d2);
            }
            ColorModel::YlogUlogVlog => {
                ylog(d0);
                for x in d1.iter_mut().chain(d2.iter_mut()) {
                    *x = if *x == 0.0 { 0.0 } else { x.signum() * DRR_EPS * x.abs().exp() };
                }
                yuv(d0, d1, d2);
            }
            ColorModel::YlogUdivYVdivY => {
                ylog(d0);
                for i in 0..N {
                    d1[i] *= d0[i] + DRR_EPS;
                    d2[i] *= d0[i] + DRR_EPS;
                }
                yuv(d0, d1, d2);
            }
            ColorModel::Rgb | ColorModel::LogRgb | ColorModel::Lab | ColorModel::Spectral(_) | ColorModel::Other(_) => {
                unreachable!("colour model checked on construction")
            }
        }
    }
}

/// One stored channel: `U` is (V L) x K row-major (row r = v L + l), `SV` is
/// (W H) x K texel-major (S already multiplied in), `singular` informational.
#[derive(Clone, Debug, PartialEq)]
pub struct DfmfChannel {
    pub scalar: Scalar,
    pub k: usize,
    pub singular: Vec<f64>,
    pub u: Factors,
    pub sv: Factors,
}

/// Everything a DFMF file holds, as plain fields: what the compression code
/// fills in to export its factorisation, and what [`Dfmf`] wraps.
#[derive(Clone, Debug, PartialEq)]
pub struct DfmfParts {
    pub meta: BtfMeta,
    pub views: Sampling,
    pub lights: Sampling,
    pub width: usize,
    pub height: usize,
    pub rotations: Vec<[f32; 9]>,
    pub color_model: ColorModel,
    pub color_mean: [f32; 3],
    /// Row-major, `M[i][j]` at `3 i + j`.
    pub color_matrix: [f32; 9],
    /// One per meta channel name.
    pub channels: Vec<DfmfChannel>,
}

pub(crate) const IDENTITY: [f32; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

impl DfmfParts {
    /// Parts with RGB meta, colour model 0 and identity transform.
    pub fn new(width: usize, height: usize, views: Sampling, lights: Sampling, channels: Vec<DfmfChannel>) -> Self {
        let names: Vec<String> = match channels.len() {
            3 => ["R", "G", "B"].map(String::from).to_vec(),
            n => (0..n).map(|i| format!("C{i}")).collect(),
        };
        let mut meta = BtfMeta::rgb();
        meta.channel_names = names;
        Self {
            meta,
            views,
            lights,
            width,
            height,
            rotations: Vec::new(),
            color_model: ColorModel::Rgb,
            color_mean: [0.0; 3],
            color_matrix: IDENTITY,
            channels,
        }
    }

    fn rows(&self) -> usize {
        self.views.len() * self.lights.len()
    }
    fn cols(&self) -> usize {
        self.width * self.height
    }

    /// Shape checks shared by the writer and [`Dfmf::from_parts`].
    pub fn validate(&self) -> Result<(), FormatError> {
        let c = self.meta.channels();
        if self.channels.len() != c {
            return Err(FormatError::Mismatch {
                what: "DFMF channels (factor sets vs meta channel names)".into(),
                expected: c as u64,
                found: self.channels.len() as u64,
            });
        }
        if self.width == 0 || self.height == 0 || self.views.is_empty() || self.lights.is_empty() {
            return Err(FormatError::invalid(
                "DFMF shape",
                format!(
                    "{} x {} texels, {} views, {} lights",
                    self.width,
                    self.height,
                    self.views.len(),
                    self.lights.len()
                ),
            ));
        }
        for (i, ch) in self.channels.iter().enumerate() {
            for (what, got, want) in [
                ("U", ch.u.len(), self.rows() * ch.k),
                ("S V", ch.sv.len(), self.cols() * ch.k),
                ("singular values", ch.singular.len(), ch.k),
            ] {
                if got != want {
                    return Err(FormatError::Mismatch {
                        what: format!("channel {i} {what} values"),
                        expected: want as u64,
                        found: got as u64,
                    });
                }
            }
            for (what, f) in [("U", &ch.u), ("S V", &ch.sv)] {
                if let Some(p) = f.first_non_finite() {
                    return Err(FormatError::invalid(
                        format!("channel {i} {what}"),
                        format!("non-finite value at row {}, component {}", p / ch.k.max(1), p % ch.k.max(1)),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// A factorized BTF decoded on demand; see the module docs.
#[derive(Clone, Debug, PartialEq)]
pub struct Dfmf {
    parts: DfmfParts,
    /// cos(theta) per light, for the cosine flag.
    light_cos: Vec<f32>,
    /// Per channel, the spatial factor in decode panels (f16 and f32 channels).
    panels: Vec<Option<Panels>>,
}

impl Dfmf {
    /// Validates the parts, checks the colour model is decodable, and rounds
    /// the factors to each channel's scalar precision.
    pub fn from_parts(mut parts: DfmfParts) -> Result<Self, FormatError> {
        parts.validate()?;
        parts.color_model.check(parts.meta.channels())?;
        for ch in &mut parts.channels {
            ch.u = ch.u.rounded(ch.scalar);
            ch.sv = ch.sv.rounded(ch.scalar);
            ch.singular = Factors::F64(std::mem::take(&mut ch.singular)).rounded(ch.scalar).to_f64();
        }
        // f16 rounding can overflow to infinity
        parts.validate()?;
        let light_cos = bonn::light_cosines(&parts.lights);
        bonn::check_flag_cosines(parts.meta.cosine, &light_cos)?;
        let panels = parts
            .channels
            .iter()
            .map(|ch| match &ch.sv {
                Factors::F32(sv) => Some(Panels::new(sv, ch.k, ch.scalar == Scalar::F16)),
                Factors::F64(_) => None,
            })
            .collect();
        Ok(Self { parts, light_cos, panels })
    }

    pub fn parts(&self) -> &DfmfParts {
        &self.parts
    }
    pub fn into_parts(self) -> DfmfParts {
        self.parts
    }
    pub fn meta(&self) -> &BtfMeta {
        &self.parts.meta
    }
    pub fn color_model(&self) -> ColorModel {
        self.parts.color_model
    }
    /// Component count per channel.
    pub fn ranks(&self) -> Vec<usize> {
        self.parts.channels.iter().map(|c| c.k).collect()
    }
    /// Bytes the factors take in a file (the compressed size for ratios).
    pub fn file_factor_bytes(&self) -> u64 {
        let (r, c) = (self.parts.rows() as u64, self.parts.cols() as u64);
        self.parts.channels.iter().map(|ch| (r + c + 1) * ch.k as u64 * ch.scalar.size() as u64).sum()
    }
}

/// Texels per parallel task of a whole-image decode (fixed, so results
/// cannot depend on the split).
const GROUP: usize = 64 * LANES;

/// Texels per parallel task of a batch: small enough that the task's
/// widened panels stay in cache while every image is computed from them.
const BATCH_GROUP: usize = 16 * LANES;

/// Below this many multiply-adds an image is decoded on the calling thread:
/// waking the pool costs more than it saves.
pub(super) const PARALLEL_MACS: usize = 1 << 17;

impl Dfmf {
    /// The colour model and the cosine division for `n <= N` texels,
    /// `d[c][lane]` (channels `first..first + d.len()` of `stride`), into
    /// `out[lane * stride + first + c]`. f64 as in [`ColorModel::apply`];
    /// without the cosine flag nothing is divided (x / 1 is x).
    #[inline]
    fn finish<const N: usize>(
        &self,
        l: usize,
        d: &mut [[f64; N]],
        n: usize,
        out: &mut [f32],
        stride: usize,
        first: usize,
    ) {
        let p = &self.parts;
        p.color_model.apply_lanes(&p.color_mean, &p.color_matrix, d);
        let cos = p.meta.cosine.then(|| self.light_cos[l] as f64);
        for (c, dc) in d.iter().enumerate() {
            let out = out[first + c..].iter_mut().step_by(stride);
            match cos {
                Some(cos) => out.zip(&dc[..n]).for_each(|(o, &x)| *o = (x / cos) as f32),
                None => out.zip(&dc[..n]).for_each(|(o, &x)| *o = x as f32),
            }
        }
    }

    /// Accumulators `accs[ci * stride + slot]` of `m <= 16` texels into
    /// pixel-order `out`: a plain interleave for RGB files without the cosine
    /// flag, else the colour model channel by channel (RGB, log RGB) or on all
    /// three at once.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    fn emit(&self, isa: Isa, accs: &[Lanes], slot: usize, stride: usize, m: usize, l: usize, out: &mut [f32]) {
        let (p, c) = (&self.parts, self.channels());
        if p.color_model == ColorModel::Rgb && !p.meta.cosine {
            panels::interleave(isa, accs, slot, stride, c, m, out);
        } else if matches!(p.color_model, ColorModel::Rgb | ColorModel::LogRgb) {
            for ci in 0..c {
                let mut d = [accs[ci * stride + slot].map(|x| x as f64)];
                self.finish(l, &mut d, m, out, c, ci);
            }
        } else {
            let mut d = [0, 1, 2].map(|ci| accs[ci * stride + slot].map(|x| x as f64));
            self.finish(l, &mut d, m, out, c, 0);
        }
    }

    /// True when every channel has panels (f16 and f32 files): the fast paths.
    fn paneled(&self) -> bool {
        self.panels.iter().all(Option::is_some)
    }

    /// U row `r` of channel `c` in f32 (f16 and f32 channels).
    #[inline]
    fn u_narrow(&self, c: usize, r: usize) -> &[f32] {
        let ch = &self.parts.channels[c];
        match &ch.u {
            Factors::F32(v) => &v[r * ch.k..(r + 1) * ch.k],
            Factors::F64(_) => unreachable!("f64 channels have no panels"),
        }
    }

    /// Multiply-adds of one image, to decide on threads.
    pub(super) fn image_macs(&self) -> usize {
        self.parts.cols() * self.parts.channels.iter().map(|c| c.k.max(1)).sum::<usize>()
    }

    /// Texels `j0 .. j0 + out.len() / C` (j0 a multiple of 16) of the
    /// image of angular row `r` (light `l`), through the panel kernels, four
    /// panels (64 texels) at a time.
    fn decode_panels(&self, isa: Isa, r: usize, l: usize, j0: usize, out: &mut [f32]) {
        const Q: usize = 4;
        let c = self.channels();
        let n = out.len() / c;
        // accs[ci * Q + q]: channel ci of the q-th panel of a step
        let mut stack = [[0f32; LANES]; 4 * Q];
        let mut heap = Vec::new();
        let accs: &mut [Lanes] = if c <= 4 {
            &mut stack[..c * Q]
        } else {
            heap.resize(c * Q, [0f32; LANES]);
            &mut heap
        };
        for s0 in (0..n).step_by(Q * LANES) {
            let (first, texels) = ((j0 + s0) / LANES, (Q * LANES).min(n - s0));
            let q = texels.div_ceil(LANES);
            for (ci, (pn, acc)) in self.panels.iter().zip(accs.chunks_exact_mut(Q)).enumerate() {
                let (pn, u) = (pn.as_ref().expect("paneled"), self.u_narrow(ci, r));
                if q == Q {
                    pn.panels4(isa, first, u, acc.try_into().unwrap());
                } else {
                    for (qi, a) in acc[..q].iter_mut().enumerate() {
                        pn.panel(isa, first + qi, u, a);
                    }
                }
            }
            for qi in 0..q {
                let m = LANES.min(texels - qi * LANES);
                let t0 = s0 + qi * LANES;
                let out = &mut out[t0 * c..(t0 + m) * c];
                self.emit(isa, accs, qi, Q, m, l, out);
            }
        }
    }

    /// The per-texel path for files with f64 channels (summed in f64).
    fn decode_image_f64(&self, v: usize, l: usize, out: &mut [f32]) {
        let (c, w) = (self.channels(), self.parts.width);
        out.par_chunks_mut(c * w).enumerate().for_each(|(y, row)| {
            for (x, px) in row.chunks_exact_mut(c).enumerate() {
                self.decode(v, l, x, y, px);
            }
        });
    }

    /// Several whole images, `out[i * W H C + (y W + x) C + c]` for
    /// `pairs[i] = (view, light)`, e.g. all lights of one view. A
    /// matrix-matrix product: each task widens its 256 texels' panels once
    /// and multiplies them by the U rows of all images (eight at a time), so
    /// the spatial factors are read and widened once per batch, not once per
    /// image, and each image's output is written in runs of 256 texels.
    /// Equal bit for bit to [`BtfSource::decode_image`] of each pair.
    pub fn decode_images(&self, pairs: &[(usize, usize)], out: &mut [f32]) {
        let (texels, c, lights) = (self.parts.cols(), self.channels(), self.parts.lights.len());
        let img = texels * c;
        assert_eq!(out.len(), pairs.len() * img, "decode_images output length");
        if !self.paneled() || pairs.len() < 2 {
            for (&(v, l), o) in pairs.iter().zip(out.chunks_exact_mut(img)) {
                self.decode_image(v, l, o);
            }
            return;
        }
        let isa = Isa::detect();
        let rows: Vec<usize> = pairs.iter().map(|&(v, l)| v * lights + l).collect();
        // per channel, the U rows of all images
        let us: Vec<Vec<&[f32]>> = (0..c).map(|ci| rows.iter().map(|&r| self.u_narrow(ci, r)).collect()).collect();
        // per task, its texel range in every image
        let groups = texels.div_ceil(BATCH_GROUP);
        let mut tasks: Vec<Vec<&mut [f32]>> = (0..groups).map(|_| Vec::with_capacity(pairs.len())).collect();
        for image in out.chunks_exact_mut(img) {
            for (task, part) in tasks.iter_mut().zip(image.chunks_mut(BATCH_GROUP * c)) {
                task.push(part);
            }
        }
        let p = &self.parts;
        let ks: Vec<usize> = p.channels.iter().map(|ch| ch.k).collect();
        const B: usize = panels::BATCH;
        // per channel and block of B images, the transposed U rows
        let uts: Vec<Vec<Vec<[f32; B]>>> = us
            .iter()
            .zip(&ks)
            .map(|(u, &k)| u.chunks(B).map(|blk| panels::transpose_block(blk, k)).collect())
            .collect();
        tasks.into_par_iter().enumerate().for_each(|(g, mut parts)| {
            let n = parts[0].len() / c;
            let np = n.div_ceil(LANES);
            // the task's panels widened once, channel-major: reused by every image
            let offsets: Vec<usize> =
                ks.iter().scan(0, |o, &k| Some(std::mem::replace(o, *o + np * k * LANES))).collect();
            let mut widened = vec![0f32; np * ks.iter().sum::<usize>() * LANES];
            for (ci, pn) in self.panels.iter().enumerate() {
                let size = ks[ci] * LANES;
                for q in 0..np {
                    let at = offsets[ci] + q * size;
                    pn.as_ref().expect("paneled").widen(isa, g * BATCH_GROUP / LANES + q, &mut widened[at..at + size]);
                }
            }
            // accs[ci][i]: channel ci of image b0 + i
            let mut accs = vec![[[0f32; LANES]; B]; c];
            for b0 in (0..pairs.len()).step_by(B) {
                let bn = B.min(pairs.len() - b0);
                for q in 0..np {
                    for ci in 0..c {
                        let size = ks[ci] * LANES;
                        let rows = &widened[offsets[ci] + q * size..][..size];
                        panels::batch(isa, rows, &uts[ci][b0 / B], &mut accs[ci]);
                    }
                    let m = LANES.min(n - q * LANES);
                    let accs = accs.as_flattened();
                    for i in 0..bn {
                        let out = &mut parts[b0 + i][q * LANES * c..(q * LANES + m) * c];
                        let l = pairs[b0 + i].1;
                        self.emit(isa, accs, i, B, m, l, out);
                    }
                }
            }
        });
    }
}

impl BtfSource for Dfmf {
    fn width(&self) -> usize {
        self.parts.width
    }
    fn height(&self) -> usize {
        self.parts.height
    }
    fn channels(&self) -> usize {
        self.parts.channels.len()
    }
    fn views(&self) -> &Sampling {
        &self.parts.views
    }
    fn lights(&self) -> &Sampling {
        &self.parts.lights
    }

    /// `d_c = sum_k U_c[v L + l][k] SV_c[y W + x][k]` (§4.2), then the colour
    /// model and the cosine flag; sums in f32 lanes for f16/f32 factors (as
    /// btf.hh), in f64 for f64 factors.
    fn decode(&self, v: usize, l: usize, x: usize, y: usize, out: &mut [f32]) {
        let c = self.channels();
        let j = y * self.parts.width + x;
        let r = v * self.parts.lights.len() + l;
        let mut stack = [[0f64; 1]; 4];
        let mut heap;
        let d: &mut [[f64; 1]] = if c <= stack.len() {
            &mut stack[..c]
        } else {
            heap = vec![[0f64; 1]; c];
            &mut heap
        };
        for (dc, ch) in d.iter_mut().zip(&self.parts.channels) {
            let u = r * ch.k..(r + 1) * ch.k;
            let sv = j * ch.k..(j + 1) * ch.k;
            dc[0] = match (&ch.u, &ch.sv) {
                (Factors::F32(uv), Factors::F32(svv)) => panels::texel(&svv[sv], &uv[u]) as f64,
                (uf, svf) => (0..ch.k).map(|t| uf.get(r * ch.k + t) * svf.get(j * ch.k + t)).sum(),
            };
        }
        self.finish(l, d, 1, out, c, 0);
    }

    /// A matrix-vector product per channel over panels of 16 texels
    /// ([`panels`]), on the calling thread for small images and in fixed
    /// groups of panels in parallel for large ones, straight into `out`;
    /// every texel is computed on its own, so the result does not depend on
    /// the thread count, and equals [`BtfSource::decode`] bit for bit.
    fn decode_image(&self, v: usize, l: usize, out: &mut [f32]) {
        let (texels, c) = (self.parts.cols(), self.channels());
        assert_eq!(out.len(), texels * c, "decode_image output length");
        if !self.paneled() {
            return self.decode_image_f64(v, l, out);
        }
        let (isa, r) = (Isa::detect(), v * self.parts.lights.len() + l);
        let threads = rayon::current_num_threads();
        if self.image_macs() < PARALLEL_MACS || threads == 1 {
            self.decode_panels(isa, r, l, 0, out);
        } else if rayon::current_thread_index().is_none() {
            // called from outside the pool: a fixed share per pool thread,
            // so each thread decodes the same texels every call and keeps
            // its part of the factors in its own cache
            let share = texels.div_ceil(LANES).div_ceil(threads).div_ceil(4) * 4 * LANES;
            let parts: Vec<Mutex<&mut [f32]>> = out.chunks_mut(share * c).map(Mutex::new).collect();
            rayon::broadcast(|ctx| {
                if let Some(part) = parts.get(ctx.index()) {
                    let mut part = part.lock().unwrap_or_else(|e| e.into_inner());
                    self.decode_panels(isa, r, l, ctx.index() * share, &mut part);
                }
            });
        } else {
            out.par_chunks_mut(GROUP * c)
                .enumerate()
                .for_each(|(g, part)| self.decode_panels(isa, r, l, g * GROUP, part));
        }
    }

    fn storage(&self) -> crate::btf::Storage {
        crate::btf::Storage::Factorized
    }
    fn resident_bytes(&self) -> u64 {
        let (r, c) = (self.parts.rows() as u64, self.parts.cols() as u64);
        self.parts.channels.iter().map(|ch| (r + c) * ch.k as u64 * 8).sum()
    }
    /// One product per channel (O(count V L k)), then the colour model and
    /// the cosine division per sample. Sums in a different order from
    /// [`BtfSource::decode`], so values agree to f32 rounding, not bit for bit.
    fn read_texels(&self, start: usize, count: usize, out: &mut [f32]) -> Result<(), crate::BtfError> {
        let (c, m, nl) = (self.channels(), self.parts.rows(), self.parts.lights.len());
        let mut plane = vec![0f32; c * count * m];
        for ch in 0..c {
            self.stored_rows(ch, start, count, &mut plane[ch * count * m..(ch + 1) * count * m]);
        }
        let p = &self.parts;
        let mut d = vec![0f64; c];
        for t in 0..count {
            for r in 0..m {
                for ch in 0..c {
                    d[ch] = plane[(ch * count + t) * m + r] as f64;
                }
                p.color_model.apply(&p.color_mean, &p.color_matrix, &mut d);
                let cos = if p.meta.cosine { self.light_cos[r % nl] as f64 } else { 1.0 };
                for ch in 0..c {
                    out[(t * c + ch) * m + r] = (d[ch] / cos) as f32;
                }
            }
        }
        Ok(())
    }
    /// Files in a linear colour model (RGB, YUV, PCA, YCoCg): `SV` is the
    /// spatial factor and `U` the angular one.
    fn low_rank(&self) -> Option<crate::btf::LowRank<'_>> {
        use std::borrow::Cow;
        let p = &self.parts;
        if !matches!(p.color_model, ColorModel::Rgb | ColorModel::Yuv | ColorModel::Pca | ColorModel::YCoCg) {
            return None;
        }
        let (matrix, offset) =
            crate::btf::affine_map(self.channels(), |x| p.color_model.apply(&p.color_mean, &p.color_matrix, x));
        fn cow(f: &Factors) -> Cow<'_, [f32]> {
            match f {
                Factors::F32(v) => Cow::Borrowed(&v[..]),
                Factors::F64(v) => Cow::Owned(v.iter().map(|x| *x as f32).collect()),
            }
        }
        let channels = p
            .channels
            .iter()
            .map(|ch| crate::btf::LowRankChannel {
                k: ch.k,
                spatial: cow(&ch.sv),
                angular: cow(&ch.u),
                mean: Cow::Owned(Vec::new()),
            })
            .collect();
        Some(crate::btf::LowRank { channels, matrix, offset, light_cos: p.meta.cosine.then(|| self.light_cos.clone()) })
    }
}

impl Dfmf {
    /// Channel `ch` of texels `start..start + count` before the colour
    /// model, `out[t m + r]`: one product `SV_chunk U^T` (f32 for f16/f32
    /// factors, f64 for f64 factors).
    fn stored_rows(&self, ch: usize, start: usize, count: usize, out: &mut [f32]) {
        let c = &self.parts.channels[ch];
        let (m, k) = (self.parts.rows(), c.k);
        if k == 0 {
            out.fill(0.0);
            return;
        }
        match (&c.u, &c.sv) {
            (Factors::F32(u), Factors::F32(sv)) => {
                use faer::linalg::matmul::matmul;
                use faer::{Accum, MatMut, MatRef, Par};
                let a = MatRef::from_row_major_slice(&sv[start * k..(start + count) * k], count, k);
                let b = MatRef::from_row_major_slice(&u[..m * k], m, k);
                let o = MatMut::from_row_major_slice_mut(&mut out[..count * m], count, m);
                matmul(o, Accum::Replace, a, b.transpose(), 1.0f32, Par::rayon(0));
            }
            (uf, svf) => {
                for t in 0..count {
                    let j = start + t;
                    for r in 0..m {
                        out[t * m + r] = (0..k).map(|i| uf.get(r * k + i) * svf.get(j * k + i)).sum::<f64>() as f32;
                    }
                }
            }
        }
    }
}

/// Reads the DFMF body after the common part; with `load` false the factor
/// data is skipped (left empty) and the result is only for descriptions.
pub(crate) fn read_body<R: Read>(r: &mut Bin<R>, common: bonn::Common, load: bool) -> Result<DfmfParts, FormatError> {
    if common.sig != Signature::Dfmf {
        return Err(FormatError::WrongKind { expected: "DFMF", found: common.sig.tag().into() });
    }
    let views = bonn::sampling(&common.views);
    let lights = bonn::sampling(&common.lights);
    let (rows, cols) = (views.len() as u64 * lights.len() as u64, (common.width * common.height) as u64);
    let _k_max = r.u32("K max")?;
    let color_model = ColorModel::from_code(r.i32("colour model")?);
    let color_mean = [r.f32("colour mean")?, r.f32("colour mean")?, r.f32("colour mean")?];
    let m = r.f32s("colour matrix", 9)?;
    let color_matrix: [f32; 9] = m.try_into().unwrap();
    let c = common.meta.channels();
    let mut channels = Vec::with_capacity(c.min(64));
    for i in 0..c {
        let scalar = Scalar::from_size(r.u8("scalar size")?)?;
        let s = scalar.size() as u64;
        let k = r.u32("component count")? as u64;
        let frows = r.u32("U rows")? as u64;
        let fcols = r.u32("S V columns")? as u64;
        if frows == cols && fcols == rows && rows != cols {
            return Err(FormatError::Unsupported(format!(
                "channel {i}: transposed DFMF (U has W H = {frows} rows) is not supported"
            )));
        }
        if frows != rows {
            return Err(FormatError::Mismatch {
                what: format!("channel {i} U rows (V L)"),
                expected: rows,
                found: frows,
            });
        }
        if fcols != cols {
            return Err(FormatError::Mismatch {
                what: format!("channel {i} S V columns (W H)"),
                expected: cols,
                found: fcols,
            });
        }
        let what = format!("channel {i} factors");
        r.check_count(&what, k.saturating_mul(1 + rows + cols), s)?;
        let singular = r.scalars_f64("singular values", scalar.size(), k)?;
        let read = |r: &mut Bin<R>, n: u64| -> Result<Factors, FormatError> {
            if !load {
                r.skip(&what, n * s)?;
                return Ok(Factors::F32(Vec::new()));
            }
            Ok(match scalar {
                Scalar::F16 => Factors::F32(r.f16s_as_f32(&what, n)?),
                Scalar::F32 => Factors::F32(r.f32s(&what, n)?),
                Scalar::F64 => Factors::F64(r.f64s(&what, n)?),
            })
        };
        let u = read(r, rows * k)?;
        let sv = read(r, cols * k)?;
        channels.push(DfmfChannel { scalar, k: k as usize, singular, u, sv });
    }
    r.finish()?;
    Ok(DfmfParts {
        meta: common.meta,
        views,
        lights,
        width: common.width,
        height: common.height,
        rotations: common.rotations,
        color_model,
        color_mean,
        color_matrix,
        channels,
    })
}

/// Reads a DFMF file without densifying it.
pub fn read_dfmf(path: &Path) -> Result<Dfmf, FormatError> {
    let (prefix, mut r) = bonn::open(path)?;
    let common = bonn::read_common(&mut r, &prefix)?;
    Dfmf::from_parts(read_body(&mut r, common, true)?)
}

/// Reads a DFMF file held in memory.
pub fn read_dfmf_bytes(bytes: &[u8]) -> Result<Dfmf, FormatError> {
    let mut r = Bin::new(bytes, bytes.len() as u64);
    let common = bonn::read_common(&mut r, &bytes[..bytes.len().min(16)])?;
    Dfmf::from_parts(read_body(&mut r, common, true)?)
}

/// Writes a DFMF file from per-channel factors (signature with `R`, meta
/// version 4, `K_max` = largest K). Factors are rounded to each channel's
/// scalar size.
pub fn write_dfmf(w: &mut impl Write, parts: &DfmfParts) -> Result<(), FormatError> {
    parts.validate()?;
    let mut o = Out { w };
    bonn::write_common(&mut o, Signature::Dfmf, &parts.meta, &parts.views, &parts.lights, parts.width, parts.height)?;
    bonn::write_rotations(&mut o, &parts.rotations)?;
    let k_max = parts.channels.iter().map(|c| c.k).max().unwrap_or(0);
    o.count("K max", k_max)?;
    o.i32(parts.color_model.code())?;
    for x in parts.color_mean {
        o.f32(x)?;
    }
    for x in parts.color_matrix {
        o.f32(x)?;
    }
    for ch in &parts.channels {
        o.u8(ch.scalar.size())?;
        o.count("component count", ch.k)?;
        o.count("U rows", parts.rows())?;
        o.count("S V columns", parts.cols())?;
        Factors::F64(ch.singular.clone()).write(&mut o, ch.scalar)?;
        ch.u.write(&mut o, ch.scalar)?;
        ch.sv.write(&mut o, ch.scalar)?;
    }
    Ok(())
}

/// [`write_dfmf`] into a byte vector (for atomic writes through the engine).
pub fn encode_dfmf(parts: &DfmfParts) -> Result<Vec<u8>, FormatError> {
    let mut out = Vec::new();
    write_dfmf(&mut out, parts)?;
    Ok(out)
}

// ---- engine cache encoding -------------------------------------------------

use crate::values::{get_sampling, put_sampling};

fn put_factors(w: &mut Writer, f: &Factors) {
    match f {
        Factors::F32(v) => {
            w.u8(4);
            w.f32s(v);
        }
        Factors::F64(v) => {
            w.u8(8);
            w.u64(v.len() as u64);
            for &x in v {
                w.f64(x);
            }
        }
    }
}

fn get_factors(r: &mut Reader) -> Result<Factors, CodecError> {
    match r.u8()? {
        4 => Ok(Factors::F32(r.f32s()?)),
        8 => {
            let n = r.len(8)?;
            (0..n).map(|_| r.f64()).collect::<Result<Vec<_>, _>>().map(Factors::F64)
        }
        t => Err(CodecError::new("Dfmf", format!("unknown factor storage {t}"))),
    }
}

impl Data for Dfmf {
    fn type_name(&self) -> &'static str {
        "Dfmf"
    }
    /// Lossless: every field, factors as stored, samplings as f64 degrees.
    fn encode(&self, out: &mut Vec<u8>) {
        let p = &self.parts;
        let mut w = Writer::new(out);
        let m = &p.meta;
        w.u32(m.version);
        w.str(&m.setup);
        w.str(&m.sensor);
        w.str(&m.light_source);
        w.f32(m.ppmm);
        for x in m.rgb_scale {
            w.f32(x);
        }
        w.u8(m.cosine as u8);
        w.bytes(&m.xml);
        w.u64(m.channel_names.len() as u64);
        for n in &m.channel_names {
            w.str(n);
        }
        put_sampling(&mut w, &p.views);
        put_sampling(&mut w, &p.lights);
        w.u64(p.width as u64);
        w.u64(p.height as u64);
        w.f32s(&p.rotations.iter().flatten().copied().collect::<Vec<_>>());
        w.u32(p.color_model.code() as u32);
        for x in p.color_mean.iter().chain(&p.color_matrix) {
            w.f32(*x);
        }
        w.u64(p.channels.len() as u64);
        for ch in &p.channels {
            w.u8(ch.scalar.size());
            w.u64(ch.k as u64);
            put_factors(&mut w, &Factors::F64(ch.singular.clone()));
            put_factors(&mut w, &ch.u);
            put_factors(&mut w, &ch.sv);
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

impl Dfmf {
    /// Decoder registered with the engine for the disk cache.
    pub fn decode_value(bytes: &[u8]) -> Result<Value, CodecError> {
        let err = |e: FormatError| CodecError::new("Dfmf", e.to_string());
        let mut r = Reader::new(bytes, "Dfmf");
        let version = r.u32()?;
        let setup = r.string()?;
        let sensor = r.string()?;
        let light_source = r.string()?;
        let ppmm = r.f32()?;
        let rgb_scale = [r.f32()?, r.f32()?, r.f32()?];
        let cosine = r.u8()? != 0;
        let xml = r.bytes()?.to_vec();
        let n = r.len(8)?;
        let channel_names = (0..n).map(|_| r.string()).collect::<Result<Vec<_>, _>>()?;
        let meta = BtfMeta { version, setup, sensor, light_source, ppmm, rgb_scale, cosine, xml, channel_names };
        let views = get_sampling(&mut r)?;
        let lights = get_sampling(&mut r)?;
        let width = r.u64()? as usize;
        let height = r.u64()? as usize;
        let rot = r.f32s()?;
        if rot.len() % 9 != 0 {
            return Err(CodecError::new("Dfmf", "rotation table length"));
        }
        let rotations = rot.chunks_exact(9).map(|c| c.try_into().unwrap()).collect();
        let color_model = ColorModel::from_code(r.u32()? as i32);
        let mut f = [0f32; 12];
        for x in &mut f {
            *x = r.f32()?;
        }
        let color_mean = [f[0], f[1], f[2]];
        let color_matrix: [f32; 9] = f[3..].try_into().unwrap();
        let nc = r.len(8)?;
        let mut channels = Vec::with_capacity(nc);
        for _ in 0..nc {
            let scalar = Scalar::from_size(r.u8()?).map_err(err)?;
            let k = r.u64()? as usize;
            let singular = get_factors(&mut r)?.to_f64();
            let u = get_factors(&mut r)?;
            let sv = get_factors(&mut r)?;
            channels.push(DfmfChannel { scalar, k, singular, u, sv });
        }
        r.finish()?;
        let parts = DfmfParts {
            meta,
            views,
            lights,
            width,
            height,
            rotations,
            color_model,
            color_mean,
            color_matrix,
            channels,
        };
        Dfmf::from_parts(parts).map(|d| Arc::new(d) as Value).map_err(err)
    }
}
