//! Image files for feature maps, height maps, previews and BTF slices: PNG
//! (8/16-bit), JPEG, OpenEXR (f16/f32/u32) and Radiance HDR in, PNG and
//! f32 EXR out. Colour handling is explicit (see the `formats` module docs):
//! channels are RGB(A) or gray, 8-bit samples are sRGB-decoded by default,
//! 16-bit PNG is linear by default and keeps its precision (a 16-bit code k
//! reads as exactly `k / 65535`), float images are linear. Writers return
//! bytes so callers can write atomically.

use super::hdr::{decode_hdr_within, HdrOrientation};
use super::srgb::{linear_to_srgb, lut8, srgb_to_linear};
use super::FormatError;
use crate::image::Image;
use std::io::Cursor;
use std::path::Path;

/// What to do with negative samples of float sources (EXR, HDR, decoded BTFs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum NegativePolicy {
    /// Keep them (default): they are real data (noise, ringing, signed features).
    #[default]
    Keep,
    /// Replace them by 0.
    Clamp,
    /// Refuse the image, naming the first negative sample.
    Error,
}

/// How files are decoded into f32 images.
#[derive(Clone, Debug, PartialEq)]
pub struct ReadOptions {
    /// sRGB-decode 8-bit colour and gray samples (not alpha). Default true:
    /// JPEG/PNG photographs are sRGB-encoded. Use [`ReadOptions::linear`] for
    /// data images such as 8-bit height maps.
    pub srgb_8bit: bool,
    /// sRGB-decode 16-bit PNG samples. Default false (16-bit PNGs are data).
    pub srgb_16bit: bool,
    /// Keep an alpha channel present in the file. Default true. (EXR files
    /// are read channel by channel, so no alpha is ever invented.)
    pub keep_alpha: bool,
    pub negative: NegativePolicy,
    /// How Radiance files with a non-standard resolution line are oriented.
    pub hdr_orientation: HdrOrientation,
}

impl Default for ReadOptions {
    fn default() -> Self {
        Self {
            srgb_8bit: true,
            srgb_16bit: false,
            keep_alpha: true,
            negative: NegativePolicy::Keep,
            hdr_orientation: HdrOrientation::Header,
        }
    }
}

impl ReadOptions {
    /// No sRGB decoding at all: every integer code k reads as k / max.
    pub fn linear() -> Self {
        Self { srgb_8bit: false, ..Self::default() }
    }
}

/// File kinds, from magic bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageKind {
    Png,
    Jpeg,
    Exr,
    Hdr,
}

impl ImageKind {
    pub fn sniff(bytes: &[u8]) -> Option<Self> {
        if bytes.starts_with(b"\x89PNG") {
            Some(ImageKind::Png)
        } else if bytes.starts_with(&[0xff, 0xd8]) {
            Some(ImageKind::Jpeg)
        } else if bytes.starts_with(&[0x76, 0x2f, 0x31, 0x01]) {
            Some(ImageKind::Exr)
        } else if bytes.starts_with(b"#?") {
            Some(ImageKind::Hdr)
        } else {
            None
        }
    }
}

/// Reads an image file (kind from its content).
pub fn read_image(path: &Path, opts: &ReadOptions) -> Result<Image, FormatError> {
    let bytes = super::read_file_within(path, MAX_IMAGE_FILE_BYTES)?;
    decode_image_bytes(&bytes, &path.display().to_string(), opts)
}

fn names(channels: usize) -> Vec<&'static str> {
    match channels {
        1 => vec!["gray"],
        2 => vec!["gray", "a"],
        3 => vec!["r", "g", "b"],
        _ => vec!["r", "g", "b", "a"],
    }
}

/// The largest image the readers decode, in bytes of f32 samples (1 GiB:
/// 8192 x 8192 RGBA). Headers claiming more are refused before anything of
/// that size is allocated, however short the file; the `image` crate's own
/// allocation limit is set from it too.
pub const MAX_IMAGE_BYTES: u64 = 1 << 30;

/// The longest image file the readers open: no encoding of an image within
/// [`MAX_IMAGE_BYTES`] of f32 samples is longer than twice that.
pub const MAX_IMAGE_FILE_BYTES: u64 = 2 * MAX_IMAGE_BYTES + (1 << 20);

/// Checks an image file before anything decodes it: a regular file (not a
/// FIFO, device or directory) of at most [`MAX_IMAGE_FILE_BYTES`], whose
/// header (PNG, JPEG, EXR: every layer) claims at most `limit` bytes of f32
/// samples. Reads the header only, so a 300-byte file claiming 10^10 pixels
/// is refused without allocating them.
pub fn check_image_file(path: &Path, limit: u64) -> Result<(), FormatError> {
    use std::io::Read;
    let len = super::regular_len(path)?;
    let what = path.display().to_string();
    if len > MAX_IMAGE_FILE_BYTES {
        return Err(FormatError::invalid(&what, format!("{len} bytes, longer than any image meso reads")));
    }
    let mut prefix = Vec::new();
    let f = std::fs::File::open(path).map_err(|e| FormatError::io(path, e))?;
    f.take(16).read_to_end(&mut prefix).map_err(|e| FormatError::io(path, e))?;
    match ImageKind::sniff(&prefix) {
        Some(ImageKind::Exr) => {
            let meta = exr::meta::MetaData::read_from_file(path, false).map_err(|e| FormatError::image(&what, e))?;
            for h in &meta.headers {
                let (w, hh, c) = (h.layer_size.width(), h.layer_size.height(), h.channels.list.len());
                check_image_size(&what, w as u64, hh as u64, c as u64, limit)?;
            }
            Ok(())
        }
        Some(ImageKind::Png) | Some(ImageKind::Jpeg) => {
            use image::ImageDecoder;
            let decoder = image::ImageReader::open(path)
                .map_err(|e| FormatError::io(path, e))?
                .with_guessed_format()
                .map_err(|e| FormatError::io(path, e))?
                .into_decoder()
                .map_err(|e| FormatError::image(&what, e))?;
            let (w, h) = decoder.dimensions();
            check_image_size(&what, w as u64, h as u64, decoder.color_type().channel_count() as u64, limit)
        }
        // the readers that take these check their headers themselves
        _ => Ok(()),
    }
}

/// Decodes image bytes; `what` names the source in errors. Images whose f32
/// samples would exceed [`MAX_IMAGE_BYTES`] are an [`FormatError::ImageTooLarge`].
pub fn decode_image_bytes(bytes: &[u8], what: &str, opts: &ReadOptions) -> Result<Image, FormatError> {
    decode_image_bytes_within(bytes, what, opts, MAX_IMAGE_BYTES)
}

/// Errors unless a `w x h x c` f32 image fits in `limit` bytes.
pub(crate) fn check_image_size(what: &str, w: u64, h: u64, c: u64, limit: u64) -> Result<(), FormatError> {
    let needed = w.saturating_mul(h).saturating_mul(c).saturating_mul(4);
    if needed > limit {
        return Err(FormatError::ImageTooLarge { what: what.into(), width: w, height: h, channels: c, needed, limit });
    }
    Ok(())
}

/// [`decode_image_bytes`] with a smaller limit on the decoded f32 size (the
/// archive readers pass what one image of the budgeted BTF may take).
pub(crate) fn decode_image_bytes_within(
    bytes: &[u8],
    what: &str,
    opts: &ReadOptions,
    limit: u64,
) -> Result<Image, FormatError> {
    let limit = limit.min(MAX_IMAGE_BYTES);
    let img = match ImageKind::sniff(bytes) {
        Some(ImageKind::Png) => decode_ldr(bytes, image::ImageFormat::Png, what, opts, limit)?,
        Some(ImageKind::Jpeg) => decode_ldr(bytes, image::ImageFormat::Jpeg, what, opts, limit)?,
        Some(ImageKind::Exr) => decode_exr(bytes, what, opts, limit)?,
        Some(ImageKind::Hdr) => decode_hdr_within(bytes, opts.hdr_orientation, limit).map_err(|e| match e {
            FormatError::Image { reason, .. } => FormatError::image(what, reason),
            FormatError::ImageTooLarge { width, height, channels, needed, limit, .. } => {
                FormatError::ImageTooLarge { what: what.into(), width, height, channels, needed, limit }
            }
            other => other,
        })?,
        None => return Err(FormatError::image(what, "unknown image format (not PNG, JPEG, EXR or Radiance HDR)")),
    };
    apply_policy(img, what, opts.negative)
}

fn apply_policy(mut img: Image, what: &str, policy: NegativePolicy) -> Result<Image, FormatError> {
    if let Some((x, y, c)) = img.find_non_finite() {
        return Err(FormatError::NonFinite { what: what.into(), x, y, c });
    }
    match policy {
        NegativePolicy::Keep => {}
        NegativePolicy::Clamp => img.data_mut().iter_mut().for_each(|v| *v = v.max(0.0)),
        NegativePolicy::Error => {
            if let Some(i) = img.data().iter().position(|&v| v < 0.0) {
                let (ch, w) = (img.channels(), img.width());
                let p = i / ch;
                return Err(FormatError::Negative {
                    what: what.into(),
                    value: img.data()[i],
                    x: p % w,
                    y: p / w,
                    c: i % ch,
                });
            }
        }
    }
    Ok(img)
}

fn decode_ldr(
    bytes: &[u8],
    fmt: image::ImageFormat,
    what: &str,
    opts: &ReadOptions,
    limit: u64,
) -> Result<Image, FormatError> {
    use image::{DynamicImage as D, ImageDecoder};
    let mut reader = image::ImageReader::with_format(Cursor::new(bytes), fmt);
    // the crate's buffer holds at most 2 bytes per sample, ours 4; `limit`
    // itself is checked below from the header, with a clearer message
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(MAX_IMAGE_BYTES / 2);
    reader.limits(limits);
    let decoder = reader.into_decoder().map_err(|e| FormatError::image(what, e))?;
    let (w, h) = decoder.dimensions();
    check_image_size(what, w as u64, h as u64, decoder.color_type().channel_count() as u64, limit)?;
    let dynimg = D::from_decoder(decoder).map_err(|e| FormatError::image(what, e))?;
    let (w, h) = (dynimg.width() as usize, dynimg.height() as usize);
    let lut = lut8();
    let (channels, alpha, data): (usize, bool, Vec<f32>) = match &dynimg {
        D::ImageLuma8(_) | D::ImageLumaA8(_) | D::ImageRgb8(_) | D::ImageRgba8(_) => {
            let c = dynimg.color().channel_count() as usize;
            let alpha = dynimg.color().has_alpha();
            let raw = dynimg.as_bytes();
            let data = raw
                .iter()
                .enumerate()
                .map(|(i, &b)| {
                    let is_alpha = alpha && i % c == c - 1;
                    if opts.srgb_8bit && !is_alpha {
                        lut[b as usize]
                    } else {
                        b as f32 / 255.0
                    }
                })
                .collect();
            (c, alpha, data)
        }
        D::ImageLuma16(_) | D::ImageLumaA16(_) | D::ImageRgb16(_) | D::ImageRgba16(_) => {
            let c = dynimg.color().channel_count() as usize;
            let alpha = dynimg.color().has_alpha();
            let raw: &[u16] = match &dynimg {
                D::ImageLuma16(b) => b.as_raw(),
                D::ImageLumaA16(b) => b.as_raw(),
                D::ImageRgb16(b) => b.as_raw(),
                D::ImageRgba16(b) => b.as_raw(),
                _ => unreachable!(),
            };
            let data = raw
                .iter()
                .enumerate()
                .map(|(i, &s)| {
                    let v = s as f32 / 65535.0;
                    if opts.srgb_16bit && !(alpha && i % c == c - 1) {
                        srgb_to_linear(v)
                    } else {
                        v
                    }
                })
                .collect();
            (c, alpha, data)
        }
        other => return Err(FormatError::image(what, format!("unsupported colour type {:?}", other.color()))),
    };
    let img = Image::from_data(w, h, channels, data).with_names(names(channels));
    Ok(if alpha && !opts.keep_alpha { drop_last(&img) } else { img })
}

fn drop_last(img: &Image) -> Image {
    let c = img.channels();
    let data: Vec<f32> = img.data().chunks(c).flat_map(|p| p[..c - 1].iter().copied()).collect();
    Image::from_data(img.width(), img.height(), c - 1, data).with_names(names(c - 1))
}

fn decode_exr(bytes: &[u8], what: &str, opts: &ReadOptions, limit: u64) -> Result<Image, FormatError> {
    use exr::prelude::*;
    // the header first: the reader allocates every layer's samples up front
    let meta =
        exr::meta::MetaData::read_from_buffered(Cursor::new(bytes), false).map_err(|e| FormatError::image(what, e))?;
    for h in &meta.headers {
        let (w, hh, c) = (h.layer_size.width(), h.layer_size.height(), h.channels.list.len());
        check_image_size(what, w as u64, hh as u64, c as u64, limit)?;
    }
    let img = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| FormatError::image(what, e))?;
    let layer = &img.layer_data;
    let (w, h) = (layer.size.width(), layer.size.height());
    let list = &layer.channel_data.list;
    let name_of = |i: usize| list[i].name.to_string();
    let find = |n: &str| (0..list.len()).find(|&i| name_of(i) == n);
    // RGB(A) or Y(A) in that order, otherwise every channel in file order
    let (order, out_names): (Vec<usize>, Vec<String>) = match (find("R"), find("G"), find("B"), find("Y")) {
        (Some(r), Some(g), Some(b), _) => {
            let mut o = vec![r, g, b];
            let mut n: Vec<String> = ["r", "g", "b"].map(String::from).to_vec();
            if let Some(a) = find("A").filter(|_| opts.keep_alpha) {
                o.push(a);
                n.push("a".into());
            }
            (o, n)
        }
        (_, _, _, Some(y)) => {
            let mut o = vec![y];
            let mut n = vec!["gray".to_string()];
            if let Some(a) = find("A").filter(|_| opts.keep_alpha) {
                o.push(a);
                n.push("a".into());
            }
            (o, n)
        }
        _ => ((0..list.len()).collect(), (0..list.len()).map(name_of).collect()),
    };
    if order.is_empty() {
        return Err(FormatError::image(what, "EXR without channels"));
    }
    let c = order.len();
    let mut data = vec![0f32; w * h * c];
    for (k, &ci) in order.iter().enumerate() {
        let samples = &list[ci].sample_data;
        if samples.len() != w * h {
            return Err(FormatError::image(what, format!("channel {} is subsampled", name_of(ci))));
        }
        match samples {
            FlatSamples::F16(v) => v.iter().enumerate().for_each(|(p, x)| data[p * c + k] = x.to_f32()),
            FlatSamples::F32(v) => v.iter().enumerate().for_each(|(p, &x)| data[p * c + k] = x),
            FlatSamples::U32(v) => {
                for (p, &x) in v.iter().enumerate() {
                    if x > 1 << 24 {
                        return Err(FormatError::image(
                            what,
                            format!("u32 sample {x} of channel {} is not exactly representable as f32", name_of(ci)),
                        ));
                    }
                    data[p * c + k] = x as f32;
                }
            }
        }
    }
    Ok(crate::image::Image::from_data(w, h, c, data).with_names(out_names))
}

/// PNG writing options.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PngOptions {
    /// 8 or 16.
    pub bit_depth: u8,
    /// sRGB-encode colour/gray channels (not alpha) before quantising.
    /// Default true for 8-bit previews; use false to store data linearly.
    pub srgb: bool,
}

impl Default for PngOptions {
    fn default() -> Self {
        Self { bit_depth: 8, srgb: true }
    }
}

impl PngOptions {
    /// 16-bit linear: the lossless-as-possible choice for data images.
    pub fn linear16() -> Self {
        Self { bit_depth: 16, srgb: false }
    }
}

/// Encodes 1 (gray), 2 (gray + alpha), 3 (RGB) or 4 (RGBA) channels as PNG.
/// Each sample is (optionally) sRGB-encoded, then **clamped to [0, 1]** and
/// rounded to the nearest code; NaN/Inf is an error.
pub fn encode_png(img: &Image, opts: &PngOptions) -> Result<Vec<u8>, FormatError> {
    use image::{DynamicImage as D, ImageBuffer};
    let c = img.channels();
    if !(1..=4).contains(&c) {
        return Err(FormatError::Unsupported(format!("PNG holds 1 to 4 channels, the image has {c}")));
    }
    if opts.bit_depth != 8 && opts.bit_depth != 16 {
        return Err(FormatError::Unsupported(format!("PNG bit depth {} (use 8 or 16)", opts.bit_depth)));
    }
    if let Some((x, y, ch)) = img.find_non_finite() {
        return Err(FormatError::NonFinite { what: "PNG output".into(), x, y, c: ch });
    }
    let alpha = c == 2 || c == 4;
    let max = if opts.bit_depth == 8 { 255.0 } else { 65535.0 };
    let code = |i: usize, v: f32| -> f32 {
        let v = if opts.srgb && !(alpha && i % c == c - 1) { linear_to_srgb(v) } else { v };
        (v.clamp(0.0, 1.0) * max).round()
    };
    let (w, h) = (img.width() as u32, img.height() as u32);
    let bad = || FormatError::image("PNG output", "buffer size");
    let dynimg = if opts.bit_depth == 8 {
        let raw: Vec<u8> = img.data().iter().enumerate().map(|(i, &v)| code(i, v) as u8).collect();
        match c {
            1 => D::ImageLuma8(ImageBuffer::from_raw(w, h, raw).ok_or_else(bad)?),
            2 => D::ImageLumaA8(ImageBuffer::from_raw(w, h, raw).ok_or_else(bad)?),
            3 => D::ImageRgb8(ImageBuffer::from_raw(w, h, raw).ok_or_else(bad)?),
            _ => D::ImageRgba8(ImageBuffer::from_raw(w, h, raw).ok_or_else(bad)?),
        }
    } else {
        let raw: Vec<u16> = img.data().iter().enumerate().map(|(i, &v)| code(i, v) as u16).collect();
        match c {
            1 => D::ImageLuma16(ImageBuffer::from_raw(w, h, raw).ok_or_else(bad)?),
            2 => D::ImageLumaA16(ImageBuffer::from_raw(w, h, raw).ok_or_else(bad)?),
            3 => D::ImageRgb16(ImageBuffer::from_raw(w, h, raw).ok_or_else(bad)?),
            _ => D::ImageRgba16(ImageBuffer::from_raw(w, h, raw).ok_or_else(bad)?),
        }
    };
    let mut out = Cursor::new(Vec::new());
    dynimg.write_to(&mut out, image::ImageFormat::Png).map_err(|e| FormatError::image("PNG output", e))?;
    Ok(out.into_inner())
}

/// EXR channel name of an image channel: r/g/b/a/gray become R/G/B/A/Y.
fn exr_name(n: &str) -> String {
    match n {
        "r" => "R".into(),
        "g" => "G".into(),
        "b" => "B".into(),
        "a" => "A".into(),
        "gray" => "Y".into(),
        other => other.into(),
    }
}

/// Encodes all channels as f32 EXR (lossless ZIP compression): reading the
/// bytes back gives the image bit for bit, with its channel names.
pub fn encode_exr(img: &Image) -> Result<Vec<u8>, FormatError> {
    use exr::prelude::*;
    let (w, c) = (img.width(), img.channels());
    let mut seen = std::collections::BTreeSet::new();
    let mut chans = SmallVec::<[AnyChannel<FlatSamples>; 4]>::new();
    for (k, n) in img.names().iter().enumerate() {
        let name = exr_name(n);
        if !seen.insert(name.clone()) {
            return Err(FormatError::invalid("EXR output", format!("duplicate channel name {name}")));
        }
        let v: Vec<f32> = img.data().iter().skip(k).step_by(c).copied().collect();
        chans.push(AnyChannel::new(name.as_str(), FlatSamples::F32(v)));
    }
    if w == 0 || img.height() == 0 || c == 0 {
        return Err(FormatError::invalid("EXR output", "empty image"));
    }
    let layer =
        Layer::new((w, img.height()), LayerAttributes::default(), Encoding::SMALL_LOSSLESS, AnyChannels::sort(chans));
    let mut out = Cursor::new(Vec::new());
    exr::prelude::Image::from_layer(layer)
        .write()
        .to_buffered(&mut out)
        .map_err(|e| FormatError::image("EXR output", e))?;
    Ok(out.into_inner())
}

/// Writes a PNG file (non-atomic; adapters use [`encode_png`] with `Ctx::write_file`).
pub fn write_png(path: &Path, img: &Image, opts: &PngOptions) -> Result<(), FormatError> {
    super::write_file(path, &encode_png(img, opts)?)
}

/// Writes an f32 EXR file (non-atomic; adapters use [`encode_exr`]).
pub fn write_exr(path: &Path, img: &Image) -> Result<(), FormatError> {
    super::write_file(path, &encode_exr(img)?)
}
