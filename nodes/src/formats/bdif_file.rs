//! A BDIF file read on demand: the header is parsed and checked once, then
//! every request is a positioned read of exactly the bytes it needs. BDIF is
//! texel-major (each texel's whole apparent BRDF is contiguous, chunks of
//! scan lines follow each other), so:
//!
//! * a texel chunk (`read_texels`, `read_rows`) costs one read per scan-line
//!   chunk it touches, of `count C V L` halves: the cheap access;
//! * one sample (`decode`) is one read of C halves;
//! * one image (`read_image`) reads the whole file (a strided gather):
//!   O(file size) per image, so image-heavy nodes densify first or stream.
//!
//! Memory: the stored-texel index (4 bytes per texel) and one read buffer
//! per call. The cosine flag is divided out on reading, as by `read_bdif`.

use super::bdif::read_header;
use super::bonn::{self, BtfMeta};
use super::FormatError;
use crate::btf::{BtfError, BtfSource, Sampling, Storage};
use half::f16;
use std::fs::File;
use std::path::{Path, PathBuf};

/// What a cached reference checks against the file on reopening: its length
/// and a BLAKE3 hash of all its bytes (the content the cache key was made of).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FileIdentity {
    pub len: u64,
    pub hash: [u8; 32],
}

impl FileIdentity {
    /// Hashes the file in one sequential pass (about 1 s per GB).
    pub fn of(path: &Path) -> Result<Self, FormatError> {
        let mut f = File::open(path).map_err(|e| FormatError::io(path, e))?;
        let len = f.metadata().map_err(|e| FormatError::io(path, e))?.len();
        let mut h = blake3::Hasher::new();
        h.update_reader(&mut f).map_err(|e| FormatError::io(path, e))?;
        Ok(Self { len, hash: *h.finalize().as_bytes() })
    }
}

const UNSTORED: u32 = u32::MAX;

/// A BDIF file as a [`BtfSource`]; see the module docs for the costs.
#[derive(Debug)]
pub struct BdifFile {
    path: PathBuf,
    file: File,
    identity: FileIdentity,
    meta: BtfMeta,
    width: usize,
    height: usize,
    views: Sampling,
    lights: Sampling,
    /// cos(theta) per light when the file carries the cosine flag.
    cosine: Option<Vec<f32>>,
    /// Texels per scan-line chunk.
    chunk_texels: usize,
    data_start: u64,
    /// Texel j -> its index in stored order, or UNSTORED (sparse files).
    stored_index: Vec<u32>,
}

impl BdifFile {
    /// Opens and checks a BDIF file: header, every chunk size, the total
    /// length, and computes its identity. Reads no texel data.
    pub fn open(path: &Path) -> Result<Self, FormatError> {
        let (prefix, mut r) = bonn::open(path)?;
        let header = read_header(&mut r, &prefix)?;
        let data_start = r.pos();
        let len = r.pos() + r.left();
        drop(r);
        let stored = header.stored();
        let common = &header.common;
        let (w, h) = (common.width, common.height);
        let views = bonn::sampling(&common.views);
        let lights = bonn::sampling(&common.lights);
        let per = (common.meta.channels() * views.len() * lights.len()) as u64 * 2;
        let chunk_texels = w * header.scan;
        let chunks = stored.len().div_ceil(chunk_texels.max(1)) as u64;
        let expected = data_start + 4 * chunks + stored.len() as u64 * per;
        if len < expected {
            return Err(FormatError::Truncated {
                what: "BDIF texel data".into(),
                offset: data_start,
                needed: expected - data_start,
                left: len - data_start,
            });
        }
        if len > expected {
            return Err(FormatError::Trailing { count: len - expected, offset: expected });
        }
        let file = File::open(path).map_err(|e| FormatError::io(path, e))?;
        let mut stored_index = vec![UNSTORED; w * h];
        for (s, &j) in stored.iter().enumerate() {
            stored_index[j] = s as u32;
        }
        let mut me = Self {
            path: path.to_path_buf(),
            file,
            identity: FileIdentity { len, hash: [0; 32] },
            meta: common.meta.clone(),
            width: w,
            height: h,
            cosine: common.meta.cosine.then(|| bonn::light_cosines(&lights)),
            views,
            lights,
            chunk_texels,
            data_start,
            stored_index,
        };
        for ci in 0..chunks {
            let first = ci * chunk_texels as u64;
            let n = (stored.len() as u64 - first).min(chunk_texels as u64);
            let mut b = [0u8; 4];
            me.pread(me.chunk_offset(ci as usize), &mut b).map_err(|e| FormatError::invalid("BDIF", e.to_string()))?;
            let size = u32::from_le_bytes(b) as u64;
            if size != n * per {
                return Err(FormatError::Mismatch {
                    what: format!("BDIF chunk {ci} payload bytes"),
                    expected: n * per,
                    found: size,
                });
            }
        }
        me.identity = FileIdentity::of(path)?;
        me.meta.cosine = false;
        Ok(me)
    }

    /// Opens `path` and errors unless it is still the file `identity` describes.
    pub fn reopen(path: &Path, identity: &FileIdentity) -> Result<Self, FormatError> {
        let f = Self::open(path)?;
        if &f.identity != identity {
            return Err(FormatError::invalid(
                path.display().to_string(),
                "the file changed since it was loaded (size or content differ); run again to reload it",
            ));
        }
        Ok(f)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
    pub fn identity(&self) -> &FileIdentity {
        &self.identity
    }
    /// The file's texts, with the cosine flag cleared (it is applied on reading).
    pub fn meta(&self) -> &BtfMeta {
        &self.meta
    }

    fn per_texel(&self) -> usize {
        self.meta.channels() * self.views.len() * self.lights.len()
    }
    fn chunk_offset(&self, chunk: usize) -> u64 {
        let per = self.per_texel() as u64 * 2;
        self.data_start + chunk as u64 * (4 + self.chunk_texels as u64 * per)
    }
    /// Byte offset of stored texel `s`'s data.
    fn texel_offset(&self, s: usize) -> u64 {
        let per = self.per_texel() as u64 * 2;
        let ci = s / self.chunk_texels;
        self.chunk_offset(ci) + 4 + (s % self.chunk_texels) as u64 * per
    }

    fn pread(&self, offset: u64, buf: &mut [u8]) -> std::io::Result<()> {
        #[cfg(unix)]
        {
            std::os::unix::fs::FileExt::read_exact_at(&self.file, buf, offset)
        }
        #[cfg(not(unix))]
        {
            let mut done = 0;
            while done < buf.len() {
                let n = std::os::windows::fs::FileExt::seek_read(&self.file, &mut buf[done..], offset + done as u64)?;
                if n == 0 {
                    return Err(std::io::ErrorKind::UnexpectedEof.into());
                }
                done += n;
            }
            Ok(())
        }
    }

    fn read_error(&self, what: String, e: impl std::fmt::Display) -> BtfError {
        BtfError::Read { path: self.path.display().to_string(), reason: format!("{what}: {e}") }
    }

    /// Stored values of texels start..start+count, file layout
    /// `[t][v][l][c]` as f32, zeros for unstored texels.
    fn read_raw(&self, start: usize, count: usize, out: &mut [f32]) -> Result<(), BtfError> {
        let per = self.per_texel();
        let mut bytes = Vec::new();
        let mut t = 0;
        while t < count {
            let s0 = self.stored_index[start + t];
            if s0 == UNSTORED {
                out[t * per..(t + 1) * per].fill(0.0);
                t += 1;
                continue;
            }
            // a run of consecutive stored texels inside one chunk
            let s0 = s0 as usize;
            let mut n = 1;
            while t + n < count
                && self.stored_index[start + t + n] as usize == s0 + n
                && !(s0 + n).is_multiple_of(self.chunk_texels)
            {
                n += 1;
            }
            bytes.resize(n * per * 2, 0);
            self.pread(self.texel_offset(s0), &mut bytes)
                .map_err(|e| self.read_error(format!("texels {}..{}", start + t, start + t + n), e))?;
            for (o, b) in out[t * per..(t + n) * per].iter_mut().zip(bytes.chunks_exact(2)) {
                *o = f16::from_le_bytes([b[0], b[1]]).to_f32();
            }
            t += n;
        }
        Ok(())
    }

    fn non_finite(&self, j: usize, ch: usize, v: usize, l: usize) -> BtfError {
        self.read_error(
            "BDIF values".into(),
            format!(
                "non-finite value at channel {ch}, texel ({}, {}), view {v}, light {l}",
                j % self.width,
                j / self.width
            ),
        )
    }
}

impl BtfSource for BdifFile {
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
    /// One read of C halves; NaN on a read error.
    fn decode(&self, v: usize, l: usize, x: usize, y: usize, out: &mut [f32]) {
        let c = self.channels();
        let s = self.stored_index[y * self.width + x];
        if s == UNSTORED {
            out[..c].fill(0.0);
            return;
        }
        let mut b = vec![0u8; 2 * c];
        let at = self.texel_offset(s as usize) + ((v * self.lights.len() + l) * c * 2) as u64;
        if self.pread(at, &mut b).is_err() {
            out[..c].fill(f32::NAN);
            return;
        }
        let cos = self.cosine.as_ref().map_or(1.0, |cs| cs[l]);
        for (ch, o) in out.iter_mut().enumerate().take(c) {
            *o = f16::from_le_bytes([b[2 * ch], b[2 * ch + 1]]).to_f32() / cos;
        }
    }
    /// Reads the whole file; NaN on a read error.
    fn decode_image(&self, v: usize, l: usize, out: &mut [f32]) {
        if self.read_image(v, l, out).is_err() {
            out.fill(f32::NAN);
        }
    }
    fn storage(&self) -> Storage {
        Storage::File
    }
    fn resident_bytes(&self) -> u64 {
        self.stored_index.len() as u64 * 4
    }
    /// Reads the whole file in chunks of 16 MiB and keeps one sample per texel.
    fn read_image(&self, v: usize, l: usize, out: &mut [f32]) -> Result<(), BtfError> {
        let (c, per, n) = (self.channels(), self.per_texel(), self.width * self.height);
        let chunk = ((16usize << 20) / (per * 4)).max(1);
        let mut buf = vec![0f32; chunk * per];
        let r = v * self.lights.len() + l;
        for start in (0..n).step_by(chunk) {
            let count = chunk.min(n - start);
            self.read_texels(start, count, &mut buf[..count * per])?;
            for t in 0..count {
                for ch in 0..c {
                    out[(start + t) * c + ch] = buf[(t * c + ch) * (per / c) + r];
                }
            }
        }
        Ok(())
    }
    /// One read per scan-line chunk touched; checks every value is finite.
    fn read_texels(&self, start: usize, count: usize, out: &mut [f32]) -> Result<(), BtfError> {
        let (c, nl, per) = (self.channels(), self.lights.len(), self.per_texel());
        let m = per / c;
        let mut raw = vec![0f32; count * per];
        self.read_raw(start, count, &mut raw)?;
        for t in 0..count {
            let src = &raw[t * per..(t + 1) * per];
            let dst = &mut out[t * per..(t + 1) * per];
            for r in 0..m {
                let cos = self.cosine.as_ref().map_or(1.0, |cs| cs[r % nl]);
                for ch in 0..c {
                    let x = src[r * c + ch];
                    if !x.is_finite() {
                        return Err(self.non_finite(start + t, ch, r / nl, r % nl));
                    }
                    dst[ch * m + r] = x / cos;
                }
            }
        }
        Ok(())
    }
}

/// The cache holds a reference, not the samples: the file is an input whose
/// content is in the cache key, so the path, length and hash suffice, and
/// decoding reopens the file and checks it is unchanged.
impl meso_engine::Data for BdifFile {
    fn type_name(&self) -> &'static str {
        "BdifFile"
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let mut w = meso_engine::codec::Writer::new(out);
        w.str(&self.path.to_string_lossy());
        w.u64(self.identity.len);
        w.bytes(&self.identity.hash);
    }
    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}

impl BdifFile {
    /// Decoder registered with the engine for the disk cache.
    pub fn decode_value(bytes: &[u8]) -> Result<meso_engine::Value, meso_engine::CodecError> {
        let mut r = meso_engine::codec::Reader::new(bytes, "BdifFile");
        let path = PathBuf::from(r.string()?);
        let len = r.u64()?;
        let hash: [u8; 32] =
            r.bytes()?.try_into().map_err(|_| meso_engine::CodecError::new("BdifFile", "bad identity hash"))?;
        r.finish()?;
        let f = Self::reopen(&path, &FileIdentity { len, hash })
            .map_err(|e| meso_engine::CodecError::new("BdifFile", e.to_string()))?;
        Ok(std::sync::Arc::new(f))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::{encode_bdif, read_bdif};
    use crate::Btf;

    fn sample(w: usize, h: usize) -> Btf {
        let mut b = Btf::zeros(w, h, 3, Sampling::rings(1, 40.0), Sampling::rings(2, 60.0), 1 << 26).unwrap();
        for (i, x) in b.data_mut().iter_mut().enumerate() {
            *x = 0.1 + ((i as f32) * 0.071).sin().abs();
        }
        b
    }

    #[test]
    fn reads_what_the_dense_reader_reads_in_every_access() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.btf");
        std::fs::write(&path, encode_bdif(&sample(7, 9), &BtfMeta::rgb()).unwrap()).unwrap();
        let dense = read_bdif(&path, 1 << 26).unwrap().0;
        let f = BdifFile::open(&path).unwrap();
        assert_eq!(crate::btf::densify(&f, 1 << 26).unwrap(), dense);
        let (c, m) = (3, dense.angular());
        // a chunk across scan-line chunks (28 texels each)
        let mut got = vec![0f32; 30 * c * m];
        f.read_texels(20, 30, &mut got).unwrap();
        for t in 0..30 {
            for ch in 0..c {
                assert_eq!(&got[(t * c + ch) * m..][..m], dense.reflectance(ch, 20 + t));
            }
        }
        let mut rows = vec![0f32; 5 * m];
        f.read_rows(2, 40, 5, &mut rows).unwrap();
        assert_eq!(&rows[..], &dense.channel(2)[40 * m..45 * m]);
        let (mut a, mut b) = (vec![0f32; 63 * 3], vec![0f32; 63 * 3]);
        f.read_image(3, 5, &mut a).unwrap();
        dense.decode_image(3, 5, &mut b);
        assert_eq!(a, b);
        let mut px = [0f32; 3];
        f.decode(2, 4, 6, 8, &mut px);
        assert_eq!(px.to_vec(), (0..3).map(|ch| dense.get(ch, 6, 8, 2, 4)).collect::<Vec<_>>());
    }

    #[test]
    fn a_changed_or_cut_file_is_refused_with_its_path() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.btf");
        let bytes = encode_bdif(&sample(4, 4), &BtfMeta::rgb()).unwrap();
        std::fs::write(&path, &bytes).unwrap();
        let id = BdifFile::open(&path).unwrap().identity().clone();
        let mut changed = bytes.clone();
        let last = changed.len() - 2;
        changed[last] ^= 0x11;
        std::fs::write(&path, &changed).unwrap();
        let e = BdifFile::reopen(&path, &id).unwrap_err().to_string();
        assert!(e.contains("a.btf") && e.contains("changed"), "{e}");
        std::fs::write(&path, &bytes[..bytes.len() - 10]).unwrap();
        let e = BdifFile::open(&path).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
    }
}
