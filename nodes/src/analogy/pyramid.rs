//! Gaussian pyramids for the multi-level analogy: each level is the finer one
//! blurred with the binomial filter [1 4 6 4 1]/16 (clamped borders) and
//! subsampled by two; level 0 is the input. Texel (x, y) of level l+1 sits
//! over texels (2x.., 2y..) of level l.

use crate::image::Image;

/// Half-size image (rounding up), every channel filtered separably.
pub fn downsample(img: &Image) -> Image {
    const K: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
    let (w, h, c) = (img.width(), img.height(), img.channels());
    let (nw, nh) = (w.div_ceil(2), h.div_ceil(2));
    // Horizontal pass at the subsampled columns.
    let mut tmp = vec![0.0f32; nw * h * c];
    for y in 0..h {
        for x in 0..nw {
            for (t, k) in K.iter().enumerate() {
                let xx = (2 * x as isize + t as isize - 2).clamp(0, w as isize - 1) as usize;
                let src = img.pixel(xx, y);
                let dst = &mut tmp[(y * nw + x) * c..(y * nw + x + 1) * c];
                for ch in 0..c {
                    dst[ch] += k * src[ch];
                }
            }
        }
    }
    let mut out = vec![0.0f32; nw * nh * c];
    for y in 0..nh {
        for (t, k) in K.iter().enumerate() {
            let yy = (2 * y as isize + t as isize - 2).clamp(0, h as isize - 1) as usize;
            for x in 0..nw {
                let src = &tmp[(yy * nw + x) * c..(yy * nw + x + 1) * c];
                let dst = &mut out[(y * nw + x) * c..(y * nw + x + 1) * c];
                for ch in 0..c {
                    dst[ch] += k * src[ch];
                }
            }
        }
    }
    Image::from_data(nw, nh, c, out).with_names(img.names().to_vec())
}

/// Number of levels so the coarsest keeps at least `min_size` texels on its
/// shorter side (at least one level), capped at `max_levels`.
pub fn level_count(width: usize, height: usize, min_size: usize, max_levels: usize) -> usize {
    let mut levels = 1;
    let (mut w, mut h) = (width, height);
    while levels < max_levels && w.div_ceil(2).min(h.div_ceil(2)) >= min_size && w.min(h) > 1 {
        w = w.div_ceil(2);
        h = h.div_ceil(2);
        levels += 1;
    }
    levels
}

/// `levels` images, finest first.
pub fn build(img: &Image, levels: usize) -> Vec<Image> {
    let mut out = vec![img.clone()];
    while out.len() < levels {
        let next = downsample(out.last().unwrap());
        out.push(next);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn downsampling_keeps_constants_and_linear_ramps() {
        // The binomial filter reproduces constants and (away from borders) linear
        // functions exactly; halving maps x' -> 2x'.
        let (w, h) = (13, 9);
        let data: Vec<f32> = (0..w * h).flat_map(|j| [3.0, (j % w) as f32 * 0.5]).collect();
        let d = downsample(&Image::from_data(w, h, 2, data));
        assert_eq!((d.width(), d.height()), (7, 5));
        for y in 0..5 {
            for x in 0..7 {
                assert!((d.get(x, y, 0) - 3.0).abs() < 1e-6);
                if (1..6).contains(&x) {
                    assert!((d.get(x, y, 1) - x as f32).abs() < 1e-5, "{x} {}", d.get(x, y, 1));
                }
            }
        }
        assert_eq!(level_count(256, 256, 16, 9), 5);
        assert_eq!(level_count(1, 1, 16, 9), 1);
    }
}
