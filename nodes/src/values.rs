//! Engine value impls for the domain types: the port type names and the
//! cache encodings. Encodings are versioned by the engine's node versions,
//! lossless (f32 bits), and checked on decode.

use crate::{Btf, Image, Sampling};
use meso_engine::codec::{write_f32s, Reader, Writer};
use meso_engine::{CodecError, Data, ObjectFile, Value};
use std::any::Any;
use std::io::{self, Write};
use std::sync::Arc;

/// Cache encoding of a sampling, shared by every value that carries one.
pub(crate) fn put_sampling(w: &mut Writer, s: &Sampling) {
    w.str(&s.name);
    w.u64(s.len() as u64);
    for d in s.directions() {
        w.f64(d.theta_deg);
        w.f64(d.phi_deg);
    }
}

pub(crate) fn get_sampling(r: &mut Reader) -> Result<Sampling, CodecError> {
    let name = r.string()?;
    let n = r.len(16)?;
    let mut dirs = Vec::with_capacity(n);
    for _ in 0..n {
        let t = r.f64()?;
        let p = r.f64()?;
        dirs.push(crate::Direction::new(t, p));
    }
    Ok(Sampling::custom(&name, dirs))
}

impl Data for Image {
    fn type_name(&self) -> &'static str {
        "Image"
    }
    fn encode(&self, out: &mut Vec<u8>) {
        self.put_header(out);
        Writer::new(out).f32s(self.data());
    }
    fn encode_to(&self, w: &mut dyn Write) -> io::Result<()> {
        let mut head = Vec::new();
        self.put_header(&mut head);
        w.write_all(&head)?;
        write_f32s(w, self.data())
    }
    fn resident_bytes(&self) -> u64 {
        self.data().len() as u64 * 4 + 64
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

impl Image {
    fn put_header(&self, out: &mut Vec<u8>) {
        let mut w = Writer::new(out);
        w.u64(self.width() as u64);
        w.u64(self.height() as u64);
        w.u64(self.channels() as u64);
        for n in self.names() {
            w.str(n);
        }
    }

    /// Decoder registered with the engine for the disk cache.
    pub fn decode_value(bytes: &[u8]) -> Result<Value, CodecError> {
        let mut r = Reader::new(bytes, "Image");
        let w = r.u64()? as usize;
        let h = r.u64()? as usize;
        let c = r.len(8)?;
        let names = (0..c).map(|_| r.string()).collect::<Result<Vec<_>, _>>()?;
        let data = r.f32s()?;
        r.finish()?;
        if w.checked_mul(h).and_then(|p| p.checked_mul(c)) != Some(data.len()) {
            return Err(CodecError::new("Image", "size does not match the data"));
        }
        Ok(Arc::new(Image::from_data(w, h, c, data).with_names(names)))
    }
}

impl Data for Btf {
    fn type_name(&self) -> &'static str {
        "Btf"
    }
    fn encode(&self, out: &mut Vec<u8>) {
        put_btf_header(out, self.width(), self.height(), self.channels(), self.views(), self.lights());
        Writer::new(out).f32s(self.data());
    }
    fn encode_to(&self, w: &mut dyn Write) -> io::Result<()> {
        let mut head = Vec::new();
        put_btf_header(&mut head, self.width(), self.height(), self.channels(), self.views(), self.lights());
        w.write_all(&head)?;
        write_f32s(w, self.data())
    }
    fn resident_bytes(&self) -> u64 {
        self.bytes() + (self.views().len() + self.lights().len()) as u64 * 16
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// The cache encoding of a dense BTF up to its samples (which follow as a
/// length-prefixed f32 list): shape, then the two samplings.
pub(crate) fn put_btf_header(out: &mut Vec<u8>, w: usize, h: usize, c: usize, views: &Sampling, lights: &Sampling) {
    let mut wr = Writer::new(out);
    wr.u64(w as u64);
    wr.u64(h as u64);
    wr.u64(c as u64);
    put_sampling(&mut wr, views);
    put_sampling(&mut wr, lights);
}

impl Btf {
    /// Decoder registered with the engine for the disk cache.
    pub fn decode_value(bytes: &[u8]) -> Result<Value, CodecError> {
        let mut r = Reader::new(bytes, "Btf");
        let w = r.u64()? as usize;
        let h = r.u64()? as usize;
        let c = r.u64()? as usize;
        let views = get_sampling(&mut r)?;
        let lights = get_sampling(&mut r)?;
        let data = r.f32s()?;
        r.finish()?;
        Btf::from_data(w, h, c, views, lights, data)
            .map(|b| Arc::new(b) as Value)
            .map_err(|e| CodecError::new("Btf", e.to_string()))
    }

    /// Stream decoder registered with the engine: reads a cached BTF into
    /// memory from its object file in bounded chunks, so loading it holds
    /// one copy of the samples, not the payload bytes as well.
    pub fn decode_file(obj: ObjectFile) -> Result<Value, CodecError> {
        let (head, n) = crate::btf::cached::read_header(&obj)?;
        let err = |e: std::io::Error| CodecError::new("Btf", e.to_string());
        let mut data = Vec::new();
        data.try_reserve_exact(n).map_err(|e| CodecError::new("Btf", e.to_string()))?;
        let mut buf = vec![0u8; 1 << 20];
        let mut at = head.data_offset;
        let mut left = n * 4;
        while left > 0 {
            let k = left.min(buf.len());
            obj.read_at(at, &mut buf[..k]).map_err(err)?;
            data.extend(buf[..k].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())));
            at += k as u64;
            left -= k;
        }
        Btf::from_data(head.width, head.height, head.channels, head.views, head.lights, data)
            .map(|b| Arc::new(b) as Value)
            .map_err(|e| CodecError::new("Btf", e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn btf_and_image_survive_the_cache_encoding_bit_for_bit() {
        let mut b = Btf::zeros(2, 3, 3, Sampling::rings(1, 40.0), Sampling::bonn81(), 1 << 24).unwrap();
        for (i, x) in b.data_mut().iter_mut().enumerate() {
            *x = (i as f32 * 0.37).sin() * 1e-3;
        }
        let mut bytes = Vec::new();
        b.encode(&mut bytes);
        let back = Btf::decode_value(&bytes).unwrap();
        assert_eq!(back.as_any().downcast_ref::<Btf>().unwrap(), &b);
        bytes.truncate(bytes.len() - 1);
        assert!(Btf::decode_value(&bytes).is_err());

        let img = Image::from_data(2, 1, 2, vec![0.5, -0.0, f32::MAX, 1e-30]).with_names(["a", "b"]);
        let mut bytes = Vec::new();
        img.encode(&mut bytes);
        let back = Image::decode_value(&bytes).unwrap();
        assert_eq!(back.as_any().downcast_ref::<Image>().unwrap(), &img);
    }
}
