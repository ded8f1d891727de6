//! BDIF, the raw (uncompressed) Bonn BTF (bonn-btf.md §8): f16 apparent BRDFs
//! per texel in chunks of scan lines. Read into a dense [`Btf`] (compression
//! 0 "full" and 2 "sparse"; unstored texels of a sparse file are zero) and
//! written as compression 0 with an all-ones mask, the unambiguous variant.
//! Values are plain linear channel values; the cosine flag is divided out on
//! reading, so a read [`Btf`] never carries it.

use super::bin::{Bin, Out};
use super::bonn::{self, BtfMeta, Signature};
use super::FormatError;
use crate::btf::{Btf, BtfSource};
use half::f16;
use std::io::{Read, Write};
use std::path::Path;

/// Scan lines per chunk written (btflib's value).
const SCAN_LINES: usize = 4;

/// The parts of a BDIF file before the texel data.
pub(crate) struct Header {
    pub common: bonn::Common,
    pub scan: usize,
    pub compression: u8,
    pub mask: Vec<u8>,
}

impl Header {
    /// Texels in stored order (x + W y): all, or the masked ones of a sparse file.
    pub fn stored(&self) -> Vec<usize> {
        let n = self.common.width * self.common.height;
        if self.compression == 0 {
            (0..n).collect()
        } else {
            (0..n).filter(|&j| self.mask[j] != 0).collect()
        }
    }
}

pub(crate) fn read_header<R: Read>(r: &mut Bin<R>, prefix: &[u8]) -> Result<Header, FormatError> {
    let common = bonn::read_common(r, prefix)?;
    if common.sig != Signature::Bdif {
        return Err(FormatError::WrongKind { expected: "BDIF", found: common.sig.tag().into() });
    }
    let (w, h) = (common.width, common.height);
    let scan = r.u32("scan lines per chunk")? as usize;
    if scan == 0 {
        return Err(FormatError::invalid("BDIF", "zero scan lines per chunk"));
    }
    let compression = r.u8("compression")?;
    if compression != 0 && compression != 2 {
        return Err(FormatError::Compression(compression));
    }
    let texels = w as u64 * h as u64;
    r.check_count("mask", texels, 1)?;
    let mask = r.bytes("mask", texels)?;
    let _rotations = bonn::read_rotations(r)?;
    Ok(Header { common, scan, compression, mask })
}

fn read_from<R: Read>(r: &mut Bin<R>, prefix: &[u8], budget_bytes: u64) -> Result<(Btf, BtfMeta), FormatError> {
    let header = read_header(r, prefix)?;
    let stored = header.stored();
    let (common, scan) = (header.common, header.scan);
    let (w, h) = (common.width, common.height);
    let views = bonn::sampling(&common.views);
    let lights = bonn::sampling(&common.lights);
    let c = common.meta.channels();
    let per = (c * views.len() * lights.len()) as u64;
    r.check_count("stored texels", stored.len() as u64, per * 2)?;
    let mut btf = Btf::zeros(w, h, c, views, lights, budget_bytes)?;
    let (nv, nl, t) = (btf.views().len(), btf.lights().len(), btf.texels());
    let cos: Vec<f32> = bonn::light_cosines(btf.lights());
    bonn::check_flag_cosines(common.meta.cosine, &cos)?;
    let per_chunk = w * scan;
    for (ci, chunk) in stored.chunks(per_chunk).enumerate() {
        let size = r.u32("chunk size")? as u64;
        let expected = chunk.len() as u64 * per * 2;
        if size != expected {
            return Err(FormatError::Mismatch {
                what: format!("BDIF chunk {ci} payload bytes"),
                expected,
                found: size,
            });
        }
        for &j in chunk {
            let vals = r.f16s_as_f32("BDIF chunk", per)?;
            let data = btf.data_mut();
            for v in 0..nv {
                for l in 0..nl {
                    for ch in 0..c {
                        let x = vals[ch + c * (l + nl * v)];
                        let x = if common.meta.cosine { x / cos[l] } else { x };
                        data[((ch * t + j) * nv + v) * nl + l] = x;
                    }
                }
            }
        }
    }
    r.finish()?;
    if let Some((ch, x, y, v, l)) = btf.find_non_finite() {
        return Err(FormatError::invalid(
            "BDIF values",
            format!("non-finite value at channel {ch}, texel ({x}, {y}), view {v}, light {l}"),
        ));
    }
    let mut meta = common.meta;
    meta.cosine = false;
    Ok((btf, meta))
}

/// Reads a BDIF file into a dense BTF, refusing it if the BTF would exceed
/// `budget_bytes`. The returned meta has the cosine flag cleared (it has
/// been applied).
pub fn read_bdif(path: &Path, budget_bytes: u64) -> Result<(Btf, BtfMeta), FormatError> {
    let (prefix, mut r) = bonn::open(path)?;
    read_from(&mut r, &prefix, budget_bytes)
}

/// [`read_bdif`] from bytes in memory.
pub fn read_bdif_bytes(bytes: &[u8], budget_bytes: u64) -> Result<(Btf, BtfMeta), FormatError> {
    let mut r = Bin::new(bytes, bytes.len() as u64);
    read_from(&mut r, &bytes[..bytes.len().min(16)], budget_bytes)
}

/// Writes a BDIF file: compression 0, all-ones mask, no rotations, values
/// rounded to f16 (the format's only precision; values beyond the f16 range
/// are an error, not infinities). `meta` supplies the texts; its channel
/// names must match the BTF's channel count and its cosine flag must be off
/// (the BTF holds values without the cosine factor).
pub fn write_bdif(w: &mut impl Write, btf: &Btf, meta: &BtfMeta) -> Result<(), FormatError> {
    write_bdif_source(w, btf, meta)
}

/// [`write_bdif`] of any source, read in chunks of [`SCAN_LINES`] scan
/// lines: memory is one chunk (W x 4 texels) whatever the BTF's size.
pub fn write_bdif_source(w: &mut impl Write, src: &dyn BtfSource, meta: &BtfMeta) -> Result<(), FormatError> {
    let c = src.channels();
    if meta.channels() != c {
        return Err(FormatError::Mismatch {
            what: "BDIF meta channel names vs BTF channels".into(),
            expected: c as u64,
            found: meta.channels() as u64,
        });
    }
    if meta.cosine {
        return Err(FormatError::invalid("BDIF meta", "the cosine flag must be off when writing a dense BTF"));
    }
    let max = f16::MAX.to_f32();
    let mut o = Out { w };
    let (width, height) = (src.width(), src.height());
    bonn::write_common(&mut o, Signature::Bdif, meta, src.views(), src.lights(), width, height)?;
    o.count("scan lines", SCAN_LINES)?;
    o.u8(0)?;
    o.bytes(&vec![1u8; width * height])?;
    bonn::write_rotations(&mut o, &[])?;
    let (nv, nl) = (src.views().len(), src.lights().len());
    let m = nv * nl;
    let per = c * m;
    let n = width * height;
    let chunk = width * SCAN_LINES;
    let mut vals = vec![0f32; chunk * per];
    let mut buf = Vec::with_capacity(chunk * per * 2);
    for start in (0..n).step_by(chunk) {
        let count = chunk.min(n - start);
        src.read_texels(start, count, &mut vals[..count * per])?;
        o.count("chunk size", count * per * 2)?;
        buf.clear();
        for t in 0..count {
            for r in 0..m {
                for ch in 0..c {
                    let x = vals[(t * c + ch) * m + r];
                    if !x.is_finite() || x.abs() > max {
                        let j = start + t;
                        return Err(FormatError::invalid(
                            "BDIF values",
                            format!(
                                "sample {x} at channel {ch}, texel ({}, {}), view {}, light {} is not representable as f16",
                                j % width,
                                j / width,
                                r / nl,
                                r % nl
                            ),
                        ));
                    }
                    buf.extend_from_slice(&f16::from_f32(x).to_le_bytes());
                }
            }
        }
        o.bytes(&buf)?;
    }
    Ok(())
}

/// [`write_bdif`] into a byte vector.
pub fn encode_bdif(btf: &Btf, meta: &BtfMeta) -> Result<Vec<u8>, FormatError> {
    let mut out = Vec::new();
    write_bdif(&mut out, btf, meta)?;
    Ok(out)
}
