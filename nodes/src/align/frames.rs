//! Per-texel local frames, the output of the `Align` node: one rotation per
//! texel (row-major 3x3, f32), whose columns are the tangent, bitangent and
//! normal in the BTF's coordinate system (dissertation ch. 5,
//! `R_Phi = Rz(phi) Ry(theta) Rz(psi)`). Stored as matrices, not Euler
//! angles, so frames near the pole are as exact as any other.

use crate::sh::wigner::{nearest_rotation, Mat3};
use crate::Image;
use meso_engine::codec::{Reader, Writer};
use meso_engine::{CodecError, Data, Value};
use std::any::Any;
use std::sync::Arc;

#[derive(Clone, Debug, PartialEq)]
pub struct Frames {
    width: usize,
    height: usize,
    /// `[texel][row * 3 + col]`.
    rotations: Vec<[f32; 9]>,
}

impl Frames {
    pub fn identity(width: usize, height: usize) -> Self {
        Self { width, height, rotations: vec![[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]; width * height] }
    }

    /// Frames from texel-major rotations (`width * height` of them).
    pub fn from_rotations(width: usize, height: usize, rotations: &[Mat3]) -> Self {
        assert_eq!(rotations.len(), width * height);
        let rotations = rotations
            .iter()
            .map(|r| {
                let mut o = [0.0f32; 9];
                for i in 0..3 {
                    for j in 0..3 {
                        o[i * 3 + j] = r[i][j] as f32;
                    }
                }
                o
            })
            .collect();
        Self { width, height, rotations }
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn texels(&self) -> usize {
        self.rotations.len()
    }

    /// Stored f32 entries of texel `j`'s rotation.
    pub fn raw(&self, j: usize) -> &[f32; 9] {
        &self.rotations[j]
    }

    /// Rotation of texel `j` in f64, re-orthonormalised (f32 storage leaves
    /// ~1e-7 of non-orthogonality).
    pub fn rotation(&self, j: usize) -> Mat3 {
        let r = &self.rotations[j];
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for k in 0..3 {
                m[i][k] = r[i * 3 + k] as f64;
            }
        }
        nearest_rotation(&m)
    }

    /// Normal of texel `j` (third column).
    pub fn normal(&self, j: usize) -> [f64; 3] {
        let r = self.rotation(j);
        [r[0][2], r[1][2], r[2][2]]
    }

    /// Tangent of texel `j` (first column).
    pub fn tangent(&self, j: usize) -> [f64; 3] {
        let r = self.rotation(j);
        [r[0][0], r[1][0], r[2][0]]
    }

    fn map(&self, f: impl Fn(usize) -> [f64; 3], names: [&str; 3]) -> Image {
        let mut data = Vec::with_capacity(self.texels() * 3);
        for j in 0..self.texels() {
            data.extend(f(j).iter().map(|&x| x as f32));
        }
        Image::from_data(self.width, self.height, 3, data).with_names(names)
    }

    /// Normal map, components in `[-1, 1]` (an 8-bit PNG writer maps `(n + 1) / 2`).
    pub fn normal_map(&self) -> Image {
        self.map(|j| self.normal(j), ["nx", "ny", "nz"])
    }

    /// Tangent map, components in `[-1, 1]`.
    pub fn tangent_map(&self) -> Image {
        self.map(|j| self.tangent(j), ["tx", "ty", "tz"])
    }

    /// Decoder registered with the engine for the disk cache.
    pub fn decode_value(bytes: &[u8]) -> Result<Value, CodecError> {
        let mut r = Reader::new(bytes, "Frames");
        let w = r.u64()? as usize;
        let h = r.u64()? as usize;
        let flat = r.f32s()?;
        r.finish()?;
        if w.checked_mul(h).and_then(|t| t.checked_mul(9)) != Some(flat.len()) {
            return Err(CodecError::new("Frames", "size does not match the data"));
        }
        if flat.iter().any(|x| !x.is_finite()) {
            return Err(CodecError::new("Frames", "non-finite rotation entry"));
        }
        let rotations = flat.chunks_exact(9).map(|c| c.try_into().unwrap()).collect();
        Ok(Arc::new(Frames { width: w, height: h, rotations }))
    }
}

impl Data for Frames {
    fn type_name(&self) -> &'static str {
        "Frames"
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let mut w = Writer::new(out);
        w.u64(self.width as u64);
        w.u64(self.height as u64);
        w.f32s(self.rotations.as_flattened());
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sh::wigner::euler_zyz;

    #[test]
    fn frames_survive_the_cache_encoding_bit_for_bit_and_expose_their_axes() {
        let rots: Vec<Mat3> = (0..6).map(|i| euler_zyz(0.3 * i as f64, 0.1 * i as f64, -0.2 * i as f64)).collect();
        let f = Frames::from_rotations(3, 2, &rots);
        let mut bytes = Vec::new();
        f.encode(&mut bytes);
        let back = Frames::decode_value(&bytes).unwrap();
        assert_eq!(back.as_any().downcast_ref::<Frames>().unwrap(), &f);
        bytes.truncate(bytes.len() - 2);
        assert!(Frames::decode_value(&bytes).is_err());
        for (j, r) in rots.iter().enumerate() {
            let n = f.normal(j);
            let t = f.tangent(j);
            for i in 0..3 {
                assert!((n[i] - r[i][2]).abs() < 1e-6 && (t[i] - r[i][0]).abs() < 1e-6);
            }
        }
        let img = f.normal_map();
        assert_eq!((img.width(), img.height(), img.channels()), (3, 2, 3));
    }
}
