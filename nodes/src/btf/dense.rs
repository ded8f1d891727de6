//! The dense BTF: f32 samples of W x H texels under V views and L lights in
//! C channels. Storage is the dissertation's matrix arrangement, one matrix
//! per channel: rows are texels (j = y W + x), columns are (view, light)
//! pairs (r = v L + l, light fastest). A channel matrix and a texel's
//! reflectance function are contiguous slices; an image is a strided gather.

use super::{BtfError, BtfSource, Sampling};
use crate::image::Image;

/// Default memory budget for one dense allocation: 8 GiB.
pub const DEFAULT_MEMORY_BUDGET: u64 = 8 << 30;

#[derive(Clone, Debug, PartialEq)]
pub struct Btf {
    width: usize,
    height: usize,
    channels: usize,
    views: Sampling,
    lights: Sampling,
    /// `[c][texel][v][l]`, see the module docs.
    data: Vec<f32>,
}

impl Btf {
    /// Bytes a dense f32 BTF of this shape needs (saturating, for error messages).
    pub fn bytes_needed(width: usize, height: usize, views: usize, lights: usize, channels: usize) -> u64 {
        [width, height, views, lights, channels, 4].iter().fold(1u64, |acc, &d| acc.saturating_mul(d as u64))
    }

    /// Every sample of `src` (a compressed BTF, say), refusing it if it
    /// exceeds `budget_bytes`: image by image for in-memory sources, in
    /// texel chunks ([`super::densify`]) for file-backed ones.
    pub fn from_source(src: &dyn super::BtfSource, budget_bytes: u64) -> Result<Self, BtfError> {
        if src.storage() == super::Storage::File {
            return super::densify(src, budget_bytes);
        }
        let (w, h, c) = (src.width(), src.height(), src.channels());
        let (nv, nl) = (src.views().len(), src.lights().len());
        let mut out = Self::zeros(w, h, c, src.views().clone(), src.lights().clone(), budget_bytes)?;
        let texels = w * h;
        let mut image = vec![0f32; texels * c];
        for v in 0..nv {
            for l in 0..nl {
                src.read_image(v, l, &mut image)?;
                for (j, px) in image.chunks_exact(c).enumerate() {
                    for (ch, &x) in px.iter().enumerate() {
                        out.data[(ch * texels + j) * nv * nl + v * nl + l] = x;
                    }
                }
            }
        }
        Ok(out)
    }

    /// A zero BTF, refusing shapes whose storage exceeds `budget_bytes`.
    pub fn zeros(
        width: usize,
        height: usize,
        channels: usize,
        views: Sampling,
        lights: Sampling,
        budget_bytes: u64,
    ) -> Result<Self, BtfError> {
        let needed = Self::bytes_needed(width, height, views.len(), lights.len(), channels);
        if width == 0 || height == 0 || channels == 0 || views.is_empty() || lights.is_empty() {
            return Err(BtfError::EmptyShape { width, height, views: views.len(), lights: lights.len(), channels });
        }
        if needed > budget_bytes {
            return Err(BtfError::OverBudget { needed, budget: budget_bytes });
        }
        let n = (needed / 4) as usize;
        Ok(Self { width, height, channels, views, lights, data: vec![0.0; n] })
    }

    /// Wraps existing samples laid out as documented on the module.
    pub fn from_data(
        width: usize,
        height: usize,
        channels: usize,
        views: Sampling,
        lights: Sampling,
        data: Vec<f32>,
    ) -> Result<Self, BtfError> {
        let expected = width * height * channels * views.len() * lights.len();
        if data.len() != expected {
            return Err(BtfError::DataLength { expected, got: data.len() });
        }
        Ok(Self { width, height, channels, views, lights, data })
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn texels(&self) -> usize {
        self.width * self.height
    }
    pub fn channels(&self) -> usize {
        self.channels
    }
    pub fn views(&self) -> &Sampling {
        &self.views
    }
    pub fn lights(&self) -> &Sampling {
        &self.lights
    }
    /// Columns of a channel matrix: V * L.
    pub fn angular(&self) -> usize {
        self.views.len() * self.lights.len()
    }
    /// Bytes of the f32 storage.
    pub fn bytes(&self) -> u64 {
        self.data.len() as u64 * 4
    }
    /// Bytes the raw data takes as half floats, the dissertation's baseline
    /// for compression ratios.
    pub fn half_float_bytes(&self) -> u64 {
        self.data.len() as u64 * 2
    }

    /// All samples, `[c][texel][v][l]`.
    pub fn data(&self) -> &[f32] {
        &self.data
    }
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// Channel `c` as a row-major texels x (V L) matrix.
    pub fn channel(&self, c: usize) -> &[f32] {
        let n = self.texels() * self.angular();
        &self.data[c * n..(c + 1) * n]
    }
    pub fn channel_mut(&mut self, c: usize) -> &mut [f32] {
        let n = self.texels() * self.angular();
        &mut self.data[c * n..(c + 1) * n]
    }

    /// The reflectance function (apparent BRDF) of texel `j` in channel `c`, indexed v L + l.
    pub fn reflectance(&self, c: usize, texel: usize) -> &[f32] {
        let a = self.angular();
        let off = (c * self.texels() + texel) * a;
        &self.data[off..off + a]
    }
    pub fn reflectance_mut(&mut self, c: usize, texel: usize) -> &mut [f32] {
        let a = self.angular();
        let off = (c * self.texels() + texel) * a;
        &mut self.data[off..off + a]
    }

    fn index(&self, c: usize, x: usize, y: usize, v: usize, l: usize) -> usize {
        ((c * self.texels() + y * self.width + x) * self.views.len() + v) * self.lights.len() + l
    }

    pub fn get(&self, c: usize, x: usize, y: usize, v: usize, l: usize) -> f32 {
        self.data[self.index(c, x, y, v, l)]
    }
    pub fn set(&mut self, c: usize, x: usize, y: usize, v: usize, l: usize, value: f32) {
        let i = self.index(c, x, y, v, l);
        self.data[i] = value;
    }

    /// The image under view `v` and light `l`.
    pub fn image(&self, v: usize, l: usize) -> Image {
        let mut img = Image::zeros(self.width, self.height, self.channels);
        self.decode_image(v, l, img.data_mut());
        img
    }

    /// First sample that is NaN or infinite, as (channel, x, y, view, light).
    pub fn find_non_finite(&self) -> Option<(usize, usize, usize, usize, usize)> {
        let i = self.data.iter().position(|x| !x.is_finite())?;
        let l = i % self.lights.len();
        let v = (i / self.lights.len()) % self.views.len();
        let j = (i / self.angular()) % self.texels();
        let c = i / (self.angular() * self.texels());
        Some((c, j % self.width, j / self.width, v, l))
    }

    /// Errors with the location of the first NaN/Inf sample.
    pub fn check_finite(&self) -> Result<(), BtfError> {
        match self.find_non_finite() {
            None => Ok(()),
            Some((channel, x, y, view, light)) => Err(BtfError::NonFinite { channel, x, y, view, light }),
        }
    }
}

impl BtfSource for Btf {
    fn width(&self) -> usize {
        self.width
    }
    fn height(&self) -> usize {
        self.height
    }
    fn channels(&self) -> usize {
        self.channels
    }
    fn views(&self) -> &Sampling {
        &self.views
    }
    fn lights(&self) -> &Sampling {
        &self.lights
    }
    fn decode(&self, v: usize, l: usize, x: usize, y: usize, out: &mut [f32]) {
        for (c, o) in out.iter_mut().enumerate().take(self.channels) {
            *o = self.get(c, x, y, v, l);
        }
    }
    fn decode_image(&self, v: usize, l: usize, out: &mut [f32]) {
        let (a, n, ch) = (self.angular(), self.texels(), self.channels);
        let r = v * self.lights.len() + l;
        for c in 0..ch {
            let plane = self.channel(c);
            for j in 0..n {
                out[j * ch + c] = plane[j * a + r];
            }
        }
    }
    fn resident_bytes(&self) -> u64 {
        self.bytes()
    }
    /// Copies of contiguous slices.
    fn read_texels(&self, start: usize, count: usize, out: &mut [f32]) -> Result<(), BtfError> {
        let (a, ch) = (self.angular(), self.channels);
        for t in 0..count {
            for c in 0..ch {
                out[(t * ch + c) * a..][..a].copy_from_slice(self.reflectance(c, start + t));
            }
        }
        Ok(())
    }
    /// One copy.
    fn read_rows(&self, channel: usize, start: usize, count: usize, out: &mut [f32]) -> Result<(), BtfError> {
        let m = self.angular();
        out.copy_from_slice(&self.channel(channel)[start * m..(start + count) * m]);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> Btf {
        let mut b = Btf::zeros(3, 2, 2, Sampling::rings(1, 30.0), Sampling::rings(1, 45.0), 1 << 20).unwrap();
        for (i, x) in b.data_mut().iter_mut().enumerate() {
            *x = i as f32;
        }
        b
    }

    #[test]
    fn layout_is_channel_then_texel_then_view_then_light() {
        let b = small();
        let (v, l) = (b.views().len(), b.lights().len());
        assert_eq!(b.get(1, 2, 1, 3, 4), (((6 + 5) * v + 3) * l + 4) as f32);
        assert_eq!(b.reflectance(1, 5)[3 * l + 4], b.get(1, 2, 1, 3, 4));
        assert_eq!(b.channel(1).len(), 6 * v * l);
    }

    #[test]
    fn image_gathers_one_view_and_light() {
        let b = small();
        let img = b.image(2, 5);
        for y in 0..2 {
            for x in 0..3 {
                for c in 0..2 {
                    assert_eq!(img.get(x, y, c), b.get(c, x, y, 2, 5));
                }
            }
        }
    }

    #[test]
    fn over_budget_allocation_is_refused_with_the_size() {
        let e = Btf::zeros(4096, 4096, 3, Sampling::bonn81(), Sampling::bonn81(), 1 << 30).unwrap_err();
        match e {
            BtfError::OverBudget { needed, .. } => assert_eq!(needed, 4096 * 4096 * 3 * 81 * 81 * 4),
            other => panic!("{other}"),
        }
        assert!(e.to_string().contains("GiB"), "{e}");
    }

    #[test]
    fn non_finite_samples_are_located() {
        let mut b = small();
        b.set(1, 0, 1, 2, 3, f32::NAN);
        assert_eq!(b.find_non_finite(), Some((1, 0, 1, 2, 3)));
    }
}
