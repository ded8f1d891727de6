//! A dense BTF read from its disk-cache object on demand: the engine opens a
//! cached `Btf` file-backed for inputs that read it through [`BtfSource`]
//! (see `Node::FILE_BACKED_INPUTS`), so a re-run of a node downstream of a
//! multi-GB BTF neither decodes nor holds it. Samples are positioned reads
//! at their offset in the object's payload (the dense layout of
//! [`super::Btf`]: `[c][texel][v][l]`, little-endian f32).

use super::{BtfSource, Sampling};
use crate::values::{get_sampling, put_btf_header};
use meso_engine::codec::Reader;
use meso_engine::{CodecError, Data, ObjectFile, Value};
use std::any::Any;
use std::io::{self, Write};
use std::sync::Arc;

/// The shape part of a cached BTF encoding.
pub(crate) struct Header {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub views: Sampling,
    pub lights: Sampling,
    /// Payload offset of the first sample.
    pub data_offset: u64,
}

/// Largest header read (samplings of up to ~65k directions each).
const MAX_HEADER: u64 = 2 << 20;

/// Reads and checks the header of a cached BTF payload: the sample count
/// must match the shape and exactly fill the rest of the payload. Returns
/// the header and the number of samples.
pub(crate) fn read_header(obj: &ObjectFile) -> Result<(Header, usize), CodecError> {
    let bad = |m: &str| CodecError::new("Btf", m);
    let mut buf = vec![0u8; obj.len.min(MAX_HEADER) as usize];
    obj.read_at(0, &mut buf).map_err(|e| CodecError::new("Btf", e.to_string()))?;
    let mut r = Reader::new(&buf, "Btf");
    let width = r.u64()? as usize;
    let height = r.u64()? as usize;
    let channels = r.u64()? as usize;
    let views = get_sampling(&mut r)?;
    let lights = get_sampling(&mut r)?;
    let n = r.u64()?;
    let data_offset = r.position() as u64;
    let expected = [width, height, channels, views.len(), lights.len()]
        .iter()
        .try_fold(1u64, |a, &d| a.checked_mul(d as u64))
        .ok_or_else(|| bad("shape overflows"))?;
    if expected == 0 || n != expected {
        return Err(bad("sample count does not match the shape"));
    }
    if n.checked_mul(4).and_then(|b| b.checked_add(data_offset)) != Some(obj.len) {
        return Err(bad("samples do not fill the payload"));
    }
    Ok((Header { width, height, channels, views, lights, data_offset }, n as usize))
}

/// A dense BTF whose samples stay in the cache object.
#[derive(Debug)]
pub struct CachedBtf {
    head: Header,
    obj: ObjectFile,
}

impl std::fmt::Debug for Header {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}x{} {}x{}", self.width, self.height, self.channels, self.views.len(), self.lights.len())
    }
}

impl CachedBtf {
    /// File decoder registered with the engine for `Btf` values.
    pub fn open(obj: ObjectFile) -> Result<Value, CodecError> {
        let (head, _) = read_header(&obj)?;
        Ok(Arc::new(CachedBtf { head, obj }))
    }

    fn offset(&self, c: usize, x: usize, y: usize, v: usize, l: usize) -> u64 {
        let h = &self.head;
        let i = (((c * h.width * h.height + y * h.width + x) * h.views.len() + v) * h.lights.len() + l) as u64;
        h.data_offset + 4 * i
    }

    fn sample(&self, at: u64) -> f32 {
        let mut b = [0u8; 4];
        // The object was checked when opened; a failing read now means the
        // cache was changed under a running node, which the trait cannot report.
        match self.obj.read_at(at, &mut b) {
            Ok(()) => f32::from_le_bytes(b),
            Err(e) => panic!("cached BTF {} unreadable: {e}", self.obj.path.display()),
        }
    }
}

impl BtfSource for CachedBtf {
    fn width(&self) -> usize {
        self.head.width
    }
    fn height(&self) -> usize {
        self.head.height
    }
    fn channels(&self) -> usize {
        self.head.channels
    }
    fn views(&self) -> &Sampling {
        &self.head.views
    }
    fn lights(&self) -> &Sampling {
        &self.head.lights
    }
    fn decode(&self, v: usize, l: usize, x: usize, y: usize, out: &mut [f32]) {
        for (c, o) in out.iter_mut().enumerate().take(self.head.channels) {
            *o = self.sample(self.offset(c, x, y, v, l));
        }
    }
    fn decode_image(&self, v: usize, l: usize, out: &mut [f32]) {
        let (w, ch) = (self.head.width, self.head.channels);
        for y in 0..self.head.height {
            for x in 0..w {
                self.decode(v, l, x, y, &mut out[(y * w + x) * ch..(y * w + x + 1) * ch]);
            }
        }
    }
}

impl Data for CachedBtf {
    fn type_name(&self) -> &'static str {
        "Btf"
    }
    /// The same bytes as the dense BTF it stands for.
    fn encode(&self, out: &mut Vec<u8>) {
        self.encode_to(out).expect("cached BTF readable");
    }
    fn encode_to(&self, w: &mut dyn Write) -> io::Result<()> {
        let h = &self.head;
        let mut head = Vec::new();
        put_btf_header(&mut head, h.width, h.height, h.channels, &h.views, &h.lights);
        w.write_all(&head)?;
        let n = (self.obj.len - h.data_offset) / 4;
        w.write_all(&n.to_le_bytes())?;
        let mut buf = vec![0u8; 1 << 20];
        let mut at = h.data_offset;
        while at < self.obj.len {
            let k = (self.obj.len - at).min(buf.len() as u64) as usize;
            self.obj.read_at(at, &mut buf[..k])?;
            w.write_all(&buf[..k])?;
            at += k as u64;
        }
        Ok(())
    }
    fn resident_bytes(&self) -> u64 {
        (self.head.views.len() + self.head.lights.len()) as u64 * 16 + 256
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Btf;

    fn object_of(b: &Btf, dir: &std::path::Path) -> ObjectFile {
        let mut payload = Vec::new();
        b.encode_to(&mut payload).unwrap();
        let mut plain = Vec::new();
        b.encode(&mut plain);
        assert_eq!(payload, plain, "streamed and buffered encodings agree");
        // A prefix stands for the object header: reads are at an offset.
        let path = dir.join("obj");
        let mut file = vec![7u8; 13];
        file.extend_from_slice(&payload);
        std::fs::write(&path, &file).unwrap();
        ObjectFile { file: std::fs::File::open(&path).unwrap(), offset: 13, len: payload.len() as u64, path }
    }

    fn known() -> Btf {
        let mut b = Btf::zeros(5, 3, 3, Sampling::rings(1, 40.0), Sampling::rings(2, 50.0), 1 << 24).unwrap();
        for (i, x) in b.data_mut().iter_mut().enumerate() {
            *x = (i as f32 * 0.61).cos();
        }
        b
    }

    #[test]
    fn file_backed_samples_equal_the_dense_btf_and_its_encoding_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let b = known();
        let v = CachedBtf::open(object_of(&b, dir.path())).unwrap();
        let c = v.as_any().downcast_ref::<CachedBtf>().unwrap();
        assert_eq!((c.width(), c.height(), c.channels()), (5, 3, 3));
        let (mut want, mut got) = (vec![0f32; 3], vec![0f32; 3]);
        for vi in 0..b.views().len() {
            for l in 0..b.lights().len() {
                for (x, y) in [(0, 0), (4, 2), (2, 1)] {
                    BtfSource::decode(&b, vi, l, x, y, &mut want);
                    c.decode(vi, l, x, y, &mut got);
                    assert_eq!(want, got);
                }
                let (mut wi, mut gi) = (vec![0f32; 45], vec![0f32; 45]);
                b.decode_image(vi, l, &mut wi);
                c.decode_image(vi, l, &mut gi);
                assert_eq!(wi, gi);
            }
        }
        let mut bytes = Vec::new();
        c.encode(&mut bytes);
        assert_eq!(Btf::decode_value(&bytes).unwrap().as_any().downcast_ref::<Btf>(), Some(&b));
        assert!(BtfSource::resident_bytes(c) < BtfSource::resident_bytes(&b) / 4);
        // The stream decoder gives the dense BTF back.
        let dense = Btf::decode_file(object_of(&b, dir.path())).unwrap();
        assert_eq!(dense.as_any().downcast_ref::<Btf>(), Some(&b));
    }

    #[test]
    fn a_header_that_lies_about_the_shape_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut obj = object_of(&known(), dir.path());
        obj.len -= 4;
        assert!(CachedBtf::open(obj).is_err());
        let b = known();
        let mut payload = Vec::new();
        b.encode(&mut payload);
        payload[0] = 200; // width 200: the count no longer matches
        let path = dir.path().join("lie");
        std::fs::write(&path, &payload).unwrap();
        let obj = ObjectFile { file: std::fs::File::open(&path).unwrap(), offset: 0, len: payload.len() as u64, path };
        assert!(CachedBtf::open(obj).is_err());
    }
}
