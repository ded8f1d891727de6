//! Radiance RGBE (`.hdr`) decoding with a properly parsed resolution line.
//! The `image` crate decodes the (RLE or flat) pixel stream but accepts only
//! the standard `-Y H +X W` orientation, so the line is parsed here, the
//! stream is decoded as "major-axis count" scanlines, and pixels are placed
//! by the orientation. Header `EXPOSURE`/`COLORCORR` lines are not applied
//! (values are the stored radiances).

use super::FormatError;
use crate::image::Image;
use std::io::Cursor;

/// Placement of pixels of a non-standard resolution line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum HdrOrientation {
    /// Honour the resolution line literally (Radiance semantics: `+Y` is
    /// up, the first axis is the scanline order). `+X 256 -Y 256` then
    /// stores columns, and the image comes out transposed relative to
    /// btf-extractor's reading.
    #[default]
    Header,
    /// Match btf-extractor on ATRIUM files (bonn-btf.md §11): read the
    /// stream as top-down rows of the second count's length whatever the
    /// line says, then mirror the rows vertically when the line is not the
    /// standard `-Y H +X W`.
    BtfExtractor,
}

struct Axis {
    is_x: bool,
    plus: bool,
    n: usize,
}

fn parse_axis(sign_axis: &str, n: &str) -> Option<Axis> {
    let mut ch = sign_axis.chars();
    let plus = match ch.next()? {
        '+' => true,
        '-' => false,
        _ => return None,
    };
    let is_x = match ch.next()? {
        'X' => true,
        'Y' => false,
        _ => return None,
    };
    if ch.next().is_some() {
        return None;
    }
    let n: usize = n.parse().ok()?;
    (n > 0).then_some(Axis { is_x, plus, n })
}

/// Decodes a Radiance file into a 3-channel linear RGB image. Files whose
/// resolution line claims more than [`super::image_io::MAX_IMAGE_BYTES`] of
/// f32 samples are refused before decoding.
pub fn decode_hdr(bytes: &[u8], orientation: HdrOrientation) -> Result<Image, FormatError> {
    decode_hdr_within(bytes, orientation, super::image_io::MAX_IMAGE_BYTES)
}

/// [`decode_hdr`] with a limit on the decoded f32 bytes.
pub(crate) fn decode_hdr_within(bytes: &[u8], orientation: HdrOrientation, limit: u64) -> Result<Image, FormatError> {
    let bad = |r: &str| FormatError::image("Radiance HDR", r);
    if !bytes.starts_with(b"#?") {
        return Err(bad("missing #? signature"));
    }
    // header lines end at the first empty line; the resolution line follows
    let mut pos = 0;
    let header_end = loop {
        let nl = bytes[pos..].iter().position(|&b| b == b'\n').ok_or_else(|| bad("truncated header"))? + pos;
        if nl == pos {
            break nl + 1;
        }
        pos = nl + 1;
    };
    let res_len = bytes[header_end..].iter().position(|&b| b == b'\n').ok_or_else(|| bad("no resolution line"))?;
    let line = String::from_utf8_lossy(&bytes[header_end..header_end + res_len]).into_owned();
    let t: Vec<&str> = line.split_whitespace().collect();
    let axes = (t.len() == 4)
        .then(|| Some((parse_axis(t[0], t[1])?, parse_axis(t[2], t[3])?)))
        .flatten()
        .filter(|(a, b)| a.is_x != b.is_x)
        .ok_or_else(|| bad(&format!("bad resolution line {line:?}")))?;
    let (major, minor) = axes;
    // a corrupt line must not make the decoder allocate absurd amounts
    super::image_io::check_image_size("Radiance HDR", minor.n as u64, major.n as u64, 3, limit)?;
    let mut fixed = Vec::with_capacity(bytes.len() + 16);
    fixed.extend_from_slice(&bytes[..header_end]);
    fixed.extend_from_slice(format!("-Y {} +X {}\n", major.n, minor.n).as_bytes());
    fixed.extend_from_slice(&bytes[header_end + res_len + 1..]);
    let dec = image::codecs::hdr::HdrDecoder::new(Cursor::new(fixed)).map_err(|e| bad(&e.to_string()))?;
    let stream = image::DynamicImage::from_decoder(dec).map_err(|e| bad(&e.to_string()))?.into_rgb32f();
    let px = stream.as_raw();
    let standard = !major.is_x && !major.plus && minor.is_x && minor.plus;
    let (w, h) = match orientation {
        HdrOrientation::BtfExtractor => (minor.n, major.n),
        HdrOrientation::Header if major.is_x => (major.n, minor.n),
        HdrOrientation::Header => (minor.n, major.n),
    };
    let mut out = vec![0f32; w * h * 3];
    for i in 0..major.n {
        for m in 0..minor.n {
            let (x, y) = match orientation {
                _ if standard => (m, i),
                HdrOrientation::BtfExtractor => (m, major.n - 1 - i),
                HdrOrientation::Header => {
                    let place = |a: &Axis, idx: usize| match (a.is_x, a.plus) {
                        (true, true) | (false, false) => idx,
                        _ => a.n - 1 - idx,
                    };
                    let (p1, p2) = (place(&major, i), place(&minor, m));
                    if major.is_x {
                        (p1, p2)
                    } else {
                        (p2, p1)
                    }
                }
            };
            let s = (i * minor.n + m) * 3;
            out[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&px[s..s + 3]);
        }
    }
    Ok(Image::from_data(w, h, 3, out))
}

/// A flat (non-RLE) RGBE file with an arbitrary resolution line, for tests.
#[cfg(test)]
pub(crate) fn flat_rgbe(line: &str, pixels: &[[u8; 4]]) -> Vec<u8> {
    let mut b = b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n".to_vec();
    b.extend_from_slice(line.as_bytes());
    b.push(b'\n');
    for p in pixels {
        b.extend_from_slice(p);
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    /// RGBE pixel with mantissa `v` and exponent 128 + 1: value v / 128.
    fn px(v: u8) -> [u8; 4] {
        [v, v, v, 129]
    }

    #[test]
    fn orientations_place_pixels_as_the_resolution_line_says() {
        // 3 x 2 image with distinct values, stream order per orientation
        let vals: Vec<[u8; 4]> = (1..=6).map(|v| px(v * 20)).collect();
        let std = decode_hdr(&flat_rgbe("-Y 2 +X 3", &vals), HdrOrientation::Header).unwrap();
        assert_eq!((std.width(), std.height()), (3, 2));
        let at = |img: &Image, x: usize, y: usize| img.get(x, y, 0);
        // monotone in the mantissa, so ranks identify pixels
        let rank = |img: &Image, x: usize, y: usize| {
            let v = at(img, x, y);
            (0..6).find(|&k| (at(&std, k % 3, k / 3) - v).abs() < 1e-6).unwrap()
        };
        for k in 0..6 {
            assert_eq!(rank(&std, k % 3, k / 3), k);
        }
        // +X 3 -Y 2: scanlines are columns left to right, each top to bottom
        let col = decode_hdr(&flat_rgbe("+X 3 -Y 2", &vals), HdrOrientation::Header).unwrap();
        assert_eq!((col.width(), col.height()), (3, 2));
        for x in 0..3 {
            for y in 0..2 {
                assert_eq!(rank(&col, x, y), x * 2 + y);
            }
        }
        // btf-extractor: rows of the second count, mirrored
        let be = decode_hdr(&flat_rgbe("+X 2 -Y 3", &vals), HdrOrientation::BtfExtractor).unwrap();
        assert_eq!((be.width(), be.height()), (3, 2));
        for x in 0..3 {
            for y in 0..2 {
                assert_eq!(rank(&be, x, y), (1 - y) * 3 + x);
            }
        }
        // -Y +X is unaffected by the btf-extractor option; +Y flips rows literally
        let up = decode_hdr(&flat_rgbe("+Y 2 +X 3", &vals), HdrOrientation::Header).unwrap();
        for k in 0..6 {
            assert_eq!(rank(&up, k % 3, 1 - k / 3), k);
        }
        assert!(decode_hdr(&flat_rgbe("-Y 2 -Y 3", &vals), HdrOrientation::Header).is_err());
        assert!(decode_hdr(&flat_rgbe("-Y 2 +X 3", &vals[..5]), HdrOrientation::Header).is_err());
    }
}
