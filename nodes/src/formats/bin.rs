//! Little-endian reading with a known total length, so that every count in a
//! header is checked against the bytes actually left before anything is
//! allocated (bonn-btf.md §7), and little-endian writing helpers.

use super::FormatError;
use half::f16;
use std::io::{Read, Write};

/// A reader that knows how many bytes the source holds and where it is.
pub(crate) struct Bin<R> {
    r: R,
    pos: u64,
    len: u64,
}

/// Items converted per block when reading large scalar arrays, so that only
/// one small byte buffer exists beside the result.
const BLOCK: usize = 1 << 16;

impl<R: Read> Bin<R> {
    pub fn new(r: R, len: u64) -> Self {
        Self { r, pos: 0, len }
    }

    pub fn pos(&self) -> u64 {
        self.pos
    }

    pub fn left(&self) -> u64 {
        self.len.saturating_sub(self.pos)
    }

    /// Errors unless `n` more bytes are available.
    pub fn need(&self, what: &str, n: u64) -> Result<(), FormatError> {
        if n > self.left() {
            return Err(FormatError::Truncated {
                what: what.to_string(),
                offset: self.pos,
                needed: n,
                left: self.left(),
            });
        }
        Ok(())
    }

    /// Errors unless `count` items of `item_bytes` fit in what is left.
    pub fn check_count(&self, what: &str, count: u64, item_bytes: u64) -> Result<(), FormatError> {
        let needed = count.saturating_mul(item_bytes);
        if needed > self.left() {
            return Err(FormatError::TooLarge { what: what.to_string(), count, needed, left: self.left() });
        }
        Ok(())
    }

    fn fill(&mut self, what: &str, buf: &mut [u8]) -> Result<(), FormatError> {
        self.need(what, buf.len() as u64)?;
        self.r.read_exact(buf).map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                FormatError::Truncated { what: what.to_string(), offset: self.pos, needed: buf.len() as u64, left: 0 }
            } else {
                FormatError::Stream(e)
            }
        })?;
        self.pos += buf.len() as u64;
        Ok(())
    }

    pub fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], FormatError> {
        let mut b = [0u8; N];
        self.fill(what, &mut b)?;
        Ok(b)
    }

    pub fn bytes(&mut self, what: &str, n: u64) -> Result<Vec<u8>, FormatError> {
        self.need(what, n)?;
        let mut b = vec![0u8; n as usize];
        self.fill(what, &mut b)?;
        Ok(b)
    }

    /// Reads and discards `n` bytes.
    pub fn skip(&mut self, what: &str, n: u64) -> Result<(), FormatError> {
        self.need(what, n)?;
        let mut buf = [0u8; 4096];
        let mut rest = n;
        while rest > 0 {
            let k = rest.min(buf.len() as u64) as usize;
            self.fill(what, &mut buf[..k])?;
            rest -= k as u64;
        }
        Ok(())
    }

    pub fn u8(&mut self, what: &str) -> Result<u8, FormatError> {
        Ok(self.array::<1>(what)?[0])
    }
    pub fn u32(&mut self, what: &str) -> Result<u32, FormatError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    pub fn i32(&mut self, what: &str) -> Result<i32, FormatError> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }
    pub fn f32(&mut self, what: &str) -> Result<f32, FormatError> {
        Ok(f32::from_le_bytes(self.array(what)?))
    }

    /// `n` scalars of `size` bytes (2 f16, 4 f32, 8 f64) as f64, for short
    /// informational arrays.
    pub fn scalars_f64(&mut self, what: &str, size: u8, n: u64) -> Result<Vec<f64>, FormatError> {
        self.check_count(what, n, size as u64)?;
        let b = self.bytes(what, n * size as u64)?;
        Ok(match size {
            2 => b.chunks_exact(2).map(|c| f16::from_le_bytes([c[0], c[1]]).to_f64()).collect(),
            4 => b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
            _ => b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
        })
    }

    /// `n` f16 values widened (exactly) to f32.
    pub fn f16s_as_f32(&mut self, what: &str, n: u64) -> Result<Vec<f32>, FormatError> {
        self.check_count(what, n, 2)?;
        let mut out = Vec::with_capacity(n as usize);
        let mut buf = vec![0u8; BLOCK * 2];
        let mut rest = n as usize;
        while rest > 0 {
            let k = rest.min(BLOCK);
            self.fill(what, &mut buf[..2 * k])?;
            out.extend(buf[..2 * k].chunks_exact(2).map(|c| f16::from_le_bytes([c[0], c[1]]).to_f32()));
            rest -= k;
        }
        Ok(out)
    }

    pub fn f32s(&mut self, what: &str, n: u64) -> Result<Vec<f32>, FormatError> {
        self.check_count(what, n, 4)?;
        let mut out = Vec::with_capacity(n as usize);
        let mut buf = vec![0u8; BLOCK * 4];
        let mut rest = n as usize;
        while rest > 0 {
            let k = rest.min(BLOCK);
            self.fill(what, &mut buf[..4 * k])?;
            out.extend(buf[..4 * k].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())));
            rest -= k;
        }
        Ok(out)
    }

    pub fn f64s(&mut self, what: &str, n: u64) -> Result<Vec<f64>, FormatError> {
        self.check_count(what, n, 8)?;
        let mut out = Vec::with_capacity(n as usize);
        let mut buf = vec![0u8; BLOCK * 8];
        let mut rest = n as usize;
        while rest > 0 {
            let k = rest.min(BLOCK);
            self.fill(what, &mut buf[..8 * k])?;
            out.extend(buf[..8 * k].chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())));
            rest -= k;
        }
        Ok(out)
    }

    /// Errors unless the whole source was consumed.
    pub fn finish(&self) -> Result<(), FormatError> {
        if self.left() > 0 {
            return Err(FormatError::Trailing { count: self.left(), offset: self.pos });
        }
        Ok(())
    }
}

/// Little-endian writing into any `Write`.
pub(crate) struct Out<'a, W: Write> {
    pub w: &'a mut W,
}

impl<W: Write> Out<'_, W> {
    pub fn bytes(&mut self, b: &[u8]) -> Result<(), FormatError> {
        self.w.write_all(b).map_err(FormatError::Stream)
    }
    pub fn u8(&mut self, v: u8) -> Result<(), FormatError> {
        self.bytes(&[v])
    }
    pub fn u32(&mut self, v: u32) -> Result<(), FormatError> {
        self.bytes(&v.to_le_bytes())
    }
    pub fn i32(&mut self, v: i32) -> Result<(), FormatError> {
        self.bytes(&v.to_le_bytes())
    }
    pub fn f32(&mut self, v: f32) -> Result<(), FormatError> {
        self.bytes(&v.to_le_bytes())
    }
    /// A count as the u32 the formats store, erroring if it does not fit.
    pub fn count(&mut self, what: &str, n: usize) -> Result<(), FormatError> {
        let v = u32::try_from(n).map_err(|_| FormatError::invalid(what, format!("{n} does not fit in 32 bits")))?;
        self.u32(v)
    }
}
