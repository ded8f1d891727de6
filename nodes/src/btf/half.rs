//! Half-float BTF storage: the same layout as [`Btf`] (`[c][texel][v][l]`)
//! in IEEE binary16, half the memory. Converting to f32 is exact; converting
//! from f32 rounds to nearest (exact for values that are already f16, such as
//! BDIF data) and refuses values outside the f16 range instead of turning
//! them into infinities.

use super::{Btf, BtfError, BtfSource, Sampling};
use half::f16;

#[derive(Clone, Debug, PartialEq)]
pub struct HalfBtf {
    width: usize,
    height: usize,
    channels: usize,
    views: Sampling,
    lights: Sampling,
    data: Vec<f16>,
}

/// Why a dense BTF cannot be stored as half floats.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum HalfError {
    #[error(
        "sample {value} at channel {channel}, texel ({x}, {y}), view {view}, light {light} is outside the half-float range (|x| <= 65504) or not finite"
    )]
    OutOfRange { value: f32, channel: usize, x: usize, y: usize, view: usize, light: usize },
    #[error(transparent)]
    Btf(#[from] BtfError),
}

impl HalfBtf {
    /// Rounds every sample to the nearest f16.
    pub fn from_btf(btf: &Btf) -> Result<Self, HalfError> {
        let max = f16::MAX.to_f32();
        if let Some(i) = btf.data().iter().position(|x| x.is_nan() || x.abs() > max) {
            let (l, a, t) = (btf.lights().len(), btf.angular(), btf.texels());
            let j = (i / a) % t;
            return Err(HalfError::OutOfRange {
                value: btf.data()[i],
                channel: i / (a * t),
                x: j % btf.width(),
                y: j / btf.width(),
                view: (i / l) % btf.views().len(),
                light: i % l,
            });
        }
        Ok(Self {
            width: btf.width(),
            height: btf.height(),
            channels: btf.channels(),
            views: btf.views().clone(),
            lights: btf.lights().clone(),
            data: btf.data().iter().map(|&x| f16::from_f32(x)).collect(),
        })
    }

    /// Wraps half-float samples in the [`Btf`] layout.
    pub fn from_data(
        width: usize,
        height: usize,
        channels: usize,
        views: Sampling,
        lights: Sampling,
        data: Vec<f16>,
    ) -> Result<Self, BtfError> {
        let expected = width * height * channels * views.len() * lights.len();
        if data.len() != expected {
            return Err(BtfError::DataLength { expected, got: data.len() });
        }
        Ok(Self { width, height, channels, views, lights, data })
    }

    /// The exact f32 BTF, refusing it if it exceeds `budget_bytes`.
    pub fn to_btf(&self, budget_bytes: u64) -> Result<Btf, BtfError> {
        let needed = Btf::bytes_needed(self.width, self.height, self.views.len(), self.lights.len(), self.channels);
        if needed > budget_bytes {
            return Err(BtfError::OverBudget { needed, budget: budget_bytes });
        }
        let data = self.data.iter().map(|x| x.to_f32()).collect();
        Btf::from_data(self.width, self.height, self.channels, self.views.clone(), self.lights.clone(), data)
    }

    /// Whether every sample of `btf` is exactly representable, i.e. whether
    /// [`HalfBtf::from_btf`] would be lossless.
    pub fn is_exact(btf: &Btf) -> bool {
        btf.data().iter().all(|&x| f16::from_f32(x).to_f32() == x || (x.is_nan() && f16::from_f32(x).is_nan()))
    }

    pub fn data(&self) -> &[f16] {
        &self.data
    }
    pub fn bytes(&self) -> u64 {
        self.data.len() as u64 * 2
    }
    fn index(&self, c: usize, x: usize, y: usize, v: usize, l: usize) -> usize {
        ((c * self.width * self.height + y * self.width + x) * self.views.len() + v) * self.lights.len() + l
    }
    pub fn get(&self, c: usize, x: usize, y: usize, v: usize, l: usize) -> f32 {
        self.data[self.index(c, x, y, v, l)].to_f32()
    }
}

impl BtfSource for HalfBtf {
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
        let (n, ch) = (self.width * self.height, self.channels);
        let (a, r) = (self.views.len() * self.lights.len(), v * self.lights.len() + l);
        for c in 0..ch {
            for j in 0..n {
                out[j * ch + c] = self.data[(c * n + j) * a + r].to_f32();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Btf {
        let mut b = Btf::zeros(3, 2, 2, Sampling::rings(1, 30.0), Sampling::rings(1, 45.0), 1 << 20).unwrap();
        for (i, x) in b.data_mut().iter_mut().enumerate() {
            *x = ((i as f32) * 0.731).sin() * 3.0;
        }
        b
    }

    #[test]
    fn conversion_rounds_to_half_precision_and_back_exactly() {
        let b = sample();
        let h = HalfBtf::from_btf(&b).unwrap();
        let back = h.to_btf(1 << 20).unwrap();
        for (&x, &y) in b.data().iter().zip(back.data()) {
            // round to nearest: error at most half an f16 ulp (2^-11 relative) for normal values
            assert!((x - y).abs() <= x.abs() * 2f32.powi(-11) + 2f32.powi(-25), "{x} {y}");
        }
        assert!(HalfBtf::is_exact(&back));
        assert!(!HalfBtf::is_exact(&b));
        // f16-exact data survives untouched
        assert_eq!(HalfBtf::from_btf(&back).unwrap().to_btf(1 << 20).unwrap(), back);
        let mut img = vec![0.0; 6 * 2];
        h.decode_image(3, 4, &mut img);
        assert_eq!(img[(3 + 2) * 2 + 1], back.get(1, 2, 1, 3, 4));
    }

    #[test]
    fn out_of_range_samples_are_refused_with_their_place() {
        let mut b = sample();
        b.set(1, 2, 0, 3, 4, 70000.0);
        match HalfBtf::from_btf(&b).unwrap_err() {
            HalfError::OutOfRange { channel, x, y, view, light, .. } => {
                assert_eq!((channel, x, y, view, light), (1, 2, 0, 3, 4))
            }
            e => panic!("{e}"),
        }
        b.set(1, 2, 0, 3, 4, f32::NAN);
        assert!(matches!(HalfBtf::from_btf(&b), Err(HalfError::OutOfRange { .. })));
    }
}
