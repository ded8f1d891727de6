//! FMF, the full-matrix factorisation (bonn-btf.md §5): one truncated SVD of
//! the whole (C V L) x (W H) matrix, with channel-fastest rows, optional
//! dynamic-range reduction (stored logarithms) and an optional height map.
//! Read only; decoded on demand like [`super::Dfmf`].

use super::bin::Bin;
use super::bonn::{self, BtfMeta, Signature};
use super::dfmf::{Factors, Scalar, DRR_EPS};
use super::FormatError;
use crate::btf::{BtfSource, Sampling};
use rayon::prelude::*;
use std::io::Read;
use std::path::Path;

/// A factorized FMF BTF.
#[derive(Clone, Debug, PartialEq)]
pub struct Fmf {
    pub meta: BtfMeta,
    pub views: Sampling,
    pub lights: Sampling,
    pub width: usize,
    pub height: usize,
    /// Values were stored as logarithms: decoded value = exp(d) - eps.
    pub dynamic_range_reduction: bool,
    /// (width, height, row-major values) of the stored height map, if any.
    pub height_map: Option<(usize, usize, Vec<f32>)>,
    pub scalar: Scalar,
    pub k: usize,
    /// (C V L) x K, row (v L + l) C + c.
    pub u: Factors,
    /// (W H) x K, texel-major.
    pub sv: Factors,
    light_cos: Vec<f32>,
}

fn read_from<R: Read>(r: &mut Bin<R>, prefix: &[u8]) -> Result<Fmf, FormatError> {
    let common = bonn::read_common(r, prefix)?;
    let mut drr = false;
    let mut height_map = None;
    match common.sig {
        Signature::Fmf => {}
        Signature::FmfExtended => {
            let e = r.u8("extension version")?;
            if e >= 3 {
                return Err(FormatError::ExtensionVersion(e));
            }
            if e >= 1 {
                drr = r.u32("dynamic range reduction")? != 0;
            }
            if e >= 2 {
                let hw = r.u32("height map width")? as u64;
                let hh = r.u32("height map height")? as u64;
                if hw * hh > 0 {
                    let v = r.f16s_as_f32("height map", hw * hh)?;
                    height_map = Some((hw as usize, hh as usize, v));
                }
            }
        }
        other => return Err(FormatError::WrongKind { expected: "FMF", found: other.tag().into() }),
    }
    let views = bonn::sampling(&common.views);
    let lights = bonn::sampling(&common.lights);
    let c = common.meta.channels() as u64;
    let rows = c * views.len() as u64 * lights.len() as u64;
    let cols = (common.width * common.height) as u64;
    let k1 = r.u32("component count")? as u64;
    let scalar = Scalar::from_size(r.u8("scalar size")?)?;
    let k2 = r.u32("component count (again)")? as u64;
    if k1 != k2 || k1 == 0 {
        return Err(FormatError::Unsupported(format!("FMF with component counts {k1} and {k2}")));
    }
    let k = k1;
    let frows = r.u32("U rows")? as u64;
    let fcols = r.u32("S V columns")? as u64;
    if frows != rows {
        return Err(FormatError::Mismatch { what: "FMF U rows (C V L)".into(), expected: rows, found: frows });
    }
    if fcols != cols {
        return Err(FormatError::Mismatch { what: "FMF S V columns (W H)".into(), expected: cols, found: fcols });
    }
    let s = scalar.size() as u64;
    r.check_count("FMF factors", k.saturating_mul(1 + rows + cols), s)?;
    let _singular = r.scalars_f64("singular values", scalar.size(), k)?;
    let mut read = |n: u64| -> Result<Factors, FormatError> {
        Ok(match scalar {
            Scalar::F16 => Factors::F32(r.f16s_as_f32("FMF factors", n)?),
            Scalar::F32 => Factors::F32(r.f32s("FMF factors", n)?),
            Scalar::F64 => Factors::F64(r.f64s("FMF factors", n)?),
        })
    };
    let u = read(rows * k)?;
    let sv = read(cols * k)?;
    r.finish()?;
    for (what, f) in [("U", &u), ("S V", &sv)] {
        if (0..f.len()).any(|i| !f.get(i).is_finite()) {
            return Err(FormatError::invalid(format!("FMF {what}"), "non-finite factor value"));
        }
    }
    let light_cos = bonn::light_cosines(&lights);
    Ok(Fmf {
        meta: common.meta,
        views,
        lights,
        width: common.width,
        height: common.height,
        dynamic_range_reduction: drr,
        height_map,
        scalar,
        k: k as usize,
        u,
        sv,
        light_cos,
    })
}

/// Reads an FMF file (plain or extended) without densifying it.
pub fn read_fmf(path: &Path) -> Result<Fmf, FormatError> {
    let (prefix, mut r) = bonn::open(path)?;
    read_from(&mut r, &prefix)
}

/// [`read_fmf`] from bytes in memory.
pub fn read_fmf_bytes(bytes: &[u8]) -> Result<Fmf, FormatError> {
    let mut r = Bin::new(bytes, bytes.len() as u64);
    read_from(&mut r, &bytes[..bytes.len().min(16)])
}

impl Fmf {
    fn value(&self, row: usize, j: usize, l: usize) -> f32 {
        let k = self.k;
        let d: f64 = (0..k).map(|i| self.u.get(row * k + i) * self.sv.get(j * k + i)).sum();
        let d = if self.dynamic_range_reduction { d.exp() - DRR_EPS } else { d };
        let cos = if self.meta.cosine { self.light_cos[l] as f64 } else { 1.0 };
        (d / cos) as f32
    }
}

impl BtfSource for Fmf {
    fn width(&self) -> usize {
        self.width
    }
    fn height(&self) -> usize {
        self.height
    }
    fn channels(&self) -> usize {
        self.meta.channels()
    }
    fn views(&self) -> &Sampling {
        &self.views
    }
    fn lights(&self) -> &Sampling {
        &self.lights
    }
    fn decode(&self, v: usize, l: usize, x: usize, y: usize, out: &mut [f32]) {
        let c = self.channels();
        let r = v * self.lights.len() + l;
        for (ch, o) in out.iter_mut().enumerate().take(c) {
            *o = self.value(r * c + ch, y * self.width + x, l);
        }
    }
    fn decode_image(&self, v: usize, l: usize, out: &mut [f32]) {
        let (w, c) = (self.width, self.channels());
        assert_eq!(out.len(), w * self.height * c, "decode_image output length");
        let r = v * self.lights.len() + l;
        out.par_chunks_mut(w * c).enumerate().for_each(|(y, row)| {
            for x in 0..w {
                for ch in 0..c {
                    row[x * c + ch] = self.value(r * c + ch, y * w + x, l);
                }
            }
        });
    }
}
