//! `Image`: an n-channel f32 raster with named channels — height maps,
//! feature maps, appearance spaces, edited maps and BTF slices.

use serde::{Deserialize, Serialize};

/// Pixel-interleaved samples: `data[(y W + x) C + c]`, row 0 at the top.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Image {
    width: usize,
    height: usize,
    channels: usize,
    names: Vec<String>,
    data: Vec<f32>,
}

impl Image {
    /// Default channel names: "gray" for one, "r g b (a)" for 3-4, "c0.." otherwise.
    fn default_names(channels: usize) -> Vec<String> {
        match channels {
            1 => vec!["gray".into()],
            3 => ["r", "g", "b"].map(String::from).to_vec(),
            4 => ["r", "g", "b", "a"].map(String::from).to_vec(),
            n => (0..n).map(|i| format!("c{i}")).collect(),
        }
    }

    pub fn zeros(width: usize, height: usize, channels: usize) -> Self {
        Self {
            width,
            height,
            channels,
            names: Self::default_names(channels),
            data: vec![0.0; width * height * channels],
        }
    }

    /// Panics if `data.len() != width * height * channels` (a caller bug).
    pub fn from_data(width: usize, height: usize, channels: usize, data: Vec<f32>) -> Self {
        assert_eq!(data.len(), width * height * channels, "image data length");
        Self { width, height, channels, names: Self::default_names(channels), data }
    }

    /// Replaces the channel names (must be one per channel).
    pub fn with_names<S: Into<String>>(mut self, names: impl IntoIterator<Item = S>) -> Self {
        self.names = names.into_iter().map(Into::into).collect();
        assert_eq!(self.names.len(), self.channels, "one name per channel");
        self
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn channels(&self) -> usize {
        self.channels
    }
    pub fn names(&self) -> &[String] {
        &self.names
    }
    pub fn data(&self) -> &[f32] {
        &self.data
    }
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }
    pub fn get(&self, x: usize, y: usize, c: usize) -> f32 {
        self.data[(y * self.width + x) * self.channels + c]
    }
    pub fn set(&mut self, x: usize, y: usize, c: usize, v: f32) {
        self.data[(y * self.width + x) * self.channels + c] = v;
    }
    pub fn pixel(&self, x: usize, y: usize) -> &[f32] {
        let o = (y * self.width + x) * self.channels;
        &self.data[o..o + self.channels]
    }

    /// Index of a channel by name.
    pub fn channel_index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }

    /// One channel as a single-channel image.
    pub fn channel(&self, c: usize) -> Image {
        let data = self.data.iter().skip(c).step_by(self.channels).copied().collect();
        Image::from_data(self.width, self.height, 1, data).with_names([self.names[c].clone()])
    }

    /// Channels of `other` (same size) appended after these.
    pub fn stack(&self, other: &Image) -> Image {
        assert_eq!((self.width, self.height), (other.width, other.height), "stacked image sizes");
        let ch = self.channels + other.channels;
        let mut data = Vec::with_capacity(self.width * self.height * ch);
        for (a, b) in self.data.chunks(self.channels).zip(other.data.chunks(other.channels)) {
            data.extend_from_slice(a);
            data.extend_from_slice(b);
        }
        let names = self.names.iter().chain(&other.names).cloned();
        Image::from_data(self.width, self.height, ch, data).with_names(names)
    }

    /// Minimum and maximum over all samples (NaN ignored).
    pub fn range(&self) -> (f32, f32) {
        self.data
            .iter()
            .filter(|x| !x.is_nan())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &x| (lo.min(x), hi.max(x)))
    }

    /// First non-finite sample as (x, y, channel).
    pub fn find_non_finite(&self) -> Option<(usize, usize, usize)> {
        let i = self.data.iter().position(|x| !x.is_finite())?;
        let p = i / self.channels;
        Some((p % self.width, p / self.width, i % self.channels))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stack_and_channel_are_inverse() {
        let a = Image::from_data(2, 1, 1, vec![1.0, 2.0]).with_names(["h"]);
        let b = Image::from_data(2, 1, 2, vec![3.0, 4.0, 5.0, 6.0]).with_names(["nx", "ny"]);
        let s = a.stack(&b);
        assert_eq!(s.data(), &[1.0, 3.0, 4.0, 2.0, 5.0, 6.0]);
        assert_eq!(s.channel(2), Image::from_data(2, 1, 1, vec![4.0, 6.0]).with_names(["ny"]));
        assert_eq!(s.channel_index("nx"), Some(1));
    }
}
