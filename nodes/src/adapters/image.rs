//! `LoadImage` and `SaveImage`: images in and out of a graph. PNG (8 or 16
//! bits per channel, read as values in [0, 1]) through `image`, OpenEXR (f32,
//! any named channels) through `exr`. Also [`describe_file`] for
//! `meso inspect`.

use crate::Image;
use meso_engine::{Ctx, FileInput, FileOutput, Metrics, Node, NodeError, ParamError, Port};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors reading or writing image files.
#[derive(Debug, thiserror::Error)]
pub enum ImageFileError {
    #[error("{path}: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("{path}: unsupported extension (use .png or .exr)")]
    Extension { path: PathBuf },
    #[error("cannot save {channels} channels as PNG (1 to 4 channels; use .exr)")]
    PngChannels { channels: usize },
    #[error("cannot encode {path}: {reason}")]
    Encode { path: PathBuf, reason: String },
    #[error("the image has a non-finite value at x {x}, y {y}, channel {c}")]
    NonFinite { x: usize, y: usize, c: usize },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Format {
    Png,
    Exr,
}

fn format_of(path: &Path) -> Option<Format> {
    match path.extension()?.to_str()?.to_ascii_lowercase().as_str() {
        "png" => Some(Format::Png),
        "exr" => Some(Format::Exr),
        _ => None,
    }
}

/// Reads a PNG or EXR file. PNG samples are scaled to [0, 1]; EXR samples are
/// kept as stored. EXR channels R, G, B, (A) become `r g b (a)` in that order,
/// Y becomes `gray`; other channels keep their names, sorted.
pub fn read_image(path: &Path) -> Result<Image, ImageFileError> {
    let err = |reason: String| ImageFileError::Read { path: path.to_path_buf(), reason };
    let limit = crate::formats::MAX_IMAGE_BYTES;
    crate::formats::check_image_file(path, limit).map_err(|e| err(e.to_string()))?;
    match format_of(path) {
        Some(Format::Png) => {
            let img = ::image::ImageReader::open(path)
                .map_err(|e| err(e.to_string()))?
                .with_guessed_format()
                .map_err(|e| err(e.to_string()))?
                .decode()
                .map_err(|e| err(e.to_string()))?;
            let (w, h) = (img.width() as usize, img.height() as usize);
            Ok(match img.color().channel_count() {
                1 => Image::from_data(w, h, 1, img.to_luma32f().into_raw()),
                2 => Image::from_data(w, h, 2, img.to_luma_alpha32f().into_raw()).with_names(["gray", "a"]),
                3 => Image::from_data(w, h, 3, img.to_rgb32f().into_raw()),
                _ => Image::from_data(w, h, 4, img.to_rgba32f().into_raw()),
            })
        }
        Some(Format::Exr) => {
            use exr::prelude::*;
            let exr = read()
                .no_deep_data()
                .largest_resolution_level()
                .all_channels()
                .first_valid_layer()
                .all_attributes()
                .from_file(path)
                .map_err(|e| err(e.to_string()))?;
            let layer = exr.layer_data;
            let (w, h) = (layer.size.width(), layer.size.height());
            let list = &layer.channel_data.list;
            let names: Vec<String> = list.iter().map(|c| c.name.to_string()).collect();
            // Present the usual channel sets in the usual order.
            let order: Vec<(usize, String)> = {
                let find = |n: &str| names.iter().position(|x| x == n);
                let rgb = [find("R"), find("G"), find("B")];
                if let [Some(r), Some(g), Some(b)] = rgb {
                    let mut o = vec![(r, "r".to_string()), (g, "g".into()), (b, "b".into())];
                    if let Some(a) = find("A") {
                        o.push((a, "a".into()));
                    }
                    let taken: Vec<usize> = o.iter().map(|(j, _)| *j).collect();
                    o.extend(names.iter().enumerate().filter(|(i, _)| !taken.contains(i)).map(|(i, n)| (i, n.clone())));
                    o
                } else {
                    names
                        .iter()
                        .enumerate()
                        .map(|(i, n)| (i, if n == "Y" { "gray".into() } else { n.clone() }))
                        .collect()
                }
            };
            let c = order.len();
            let mut data = vec![0f32; w * h * c];
            for (k, (i, _)) in order.iter().enumerate() {
                for (j, v) in list[*i].sample_data.values_as_f32().enumerate() {
                    data[j * c + k] = v;
                }
            }
            Ok(crate::Image::from_data(w, h, c, data).with_names(order.into_iter().map(|(_, n)| n)))
        }
        None => Err(ImageFileError::Extension { path: path.to_path_buf() }),
    }
}

/// Encodes an image as PNG (8 bits, values clamped to [0, 1]; 1-4 channels)
/// or EXR (f32, every channel by name), chosen by `path`'s extension.
pub fn encode_image(img: &Image, path: &Path) -> Result<Vec<u8>, ImageFileError> {
    if let Some((x, y, c)) = img.find_non_finite() {
        return Err(ImageFileError::NonFinite { x, y, c });
    }
    let enc = |e: String| ImageFileError::Encode { path: path.to_path_buf(), reason: e };
    let (w, h, c) = (img.width(), img.height(), img.channels());
    match format_of(path) {
        Some(Format::Png) => {
            let color = match c {
                1 => ::image::ExtendedColorType::L8,
                2 => ::image::ExtendedColorType::La8,
                3 => ::image::ExtendedColorType::Rgb8,
                4 => ::image::ExtendedColorType::Rgba8,
                _ => return Err(ImageFileError::PngChannels { channels: c }),
            };
            let bytes: Vec<u8> = img.data().iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
            let mut out = Vec::new();
            ::image::ImageEncoder::write_image(
                ::image::codecs::png::PngEncoder::new(&mut out),
                &bytes,
                w as u32,
                h as u32,
                color,
            )
            .map_err(|e| enc(e.to_string()))?;
            Ok(out)
        }
        Some(Format::Exr) => {
            use exr::prelude::*;
            let exr_name = |n: &str| match n {
                "r" => "R".to_string(),
                "g" => "G".into(),
                "b" => "B".into(),
                "a" => "A".into(),
                "gray" => "Y".into(),
                other => other.to_string(),
            };
            let channels: SmallVec<[AnyChannel<FlatSamples>; 4]> = (0..c)
                .map(|k| {
                    let samples: Vec<f32> = img.data().iter().skip(k).step_by(c).copied().collect();
                    AnyChannel::new(exr_name(&img.names()[k]).as_str(), FlatSamples::F32(samples))
                })
                .collect();
            let layer =
                Layer::new((w, h), LayerAttributes::default(), Encoding::SMALL_LOSSLESS, AnyChannels::sort(channels));
            let mut cursor = std::io::Cursor::new(Vec::new());
            exr::prelude::Image::from_layer(layer).write().to_buffered(&mut cursor).map_err(|e| enc(e.to_string()))?;
            Ok(cursor.into_inner())
        }
        None => Err(ImageFileError::Extension { path: path.to_path_buf() }),
    }
}

/// Reads a PNG (8/16 bit) or EXR file into an `Image`.
pub struct LoadImage;

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadImageParams {
    /// Relative to the recipe's directory; `.png` or `.exr`.
    pub path: PathBuf,
}

impl Node for LoadImage {
    const KIND: &'static str = "LoadImage";
    const VERSION: u32 = 1;
    const DOC: &'static str = "reads a PNG (8/16-bit, scaled to [0,1]) or EXR (f32) image";
    const INPUTS: &'static [Port] = &[];
    const OUTPUTS: &'static [Port] = &[Port::new("image", &["Image"], "the pixels, channels named r g b a / gray")];
    type Params = LoadImageParams;

    fn check(p: &LoadImageParams) -> Result<(), ParamError> {
        match format_of(&p.path) {
            Some(_) => Ok(()),
            None => Err(ParamError::field("path", "must end in .png or .exr")),
        }
    }
    fn files(p: &LoadImageParams) -> Vec<FileInput> {
        vec![FileInput { field: "path".into(), path: p.path.clone() }]
    }
    fn run(p: &LoadImageParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let img = read_image(&ctx.input_path(&p.path))?;
        ctx.output("image", img);
        Ok(())
    }
}

/// Writes an `Image` as PNG or EXR under the output directory.
pub struct SaveImage;

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SaveImageParams {
    /// Relative to the output directory; `.png` (8-bit, clamped to [0,1]) or `.exr` (f32).
    pub path: PathBuf,
}

impl Node for SaveImage {
    const KIND: &'static str = "SaveImage";
    const VERSION: u32 = 1;
    const DOC: &'static str = "writes an image as PNG (8-bit, clamped to [0,1]) or EXR (f32)";
    const INPUTS: &'static [Port] = &[Port::new("image", &["Image"], "the image to write")];
    const OUTPUTS: &'static [Port] =
        &[Port::new("metrics", &["Metrics"], "width, height, channels, bytes of the file written")];
    type Params = SaveImageParams;

    fn check(p: &SaveImageParams) -> Result<(), ParamError> {
        match format_of(&p.path) {
            Some(_) => Ok(()),
            None => Err(ParamError::field("path", "must end in .png or .exr")),
        }
    }
    fn output_files(p: &SaveImageParams) -> Vec<FileOutput> {
        vec![FileOutput::new("path", &p.path)]
    }
    fn run(p: &SaveImageParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let img = ctx.input::<Image>("image")?;
        let bytes = encode_image(img, &p.path)?;
        let mut m = Metrics::new();
        m.set("width", img.width() as f64)
            .set("height", img.height() as f64)
            .set("channels", img.channels() as f64)
            .set("bytes", bytes.len() as f64);
        ctx.write_file(&p.path, &bytes)?;
        ctx.output("metrics", m);
        Ok(())
    }
}

/// One paragraph about a data file for `meso inspect`: images (size,
/// channels, bit depth) and Meso cache entries.
pub fn describe_file(path: &Path) -> Result<String, String> {
    // Bonn containers, zips, directories and stacks: the format module reads their headers only.
    if format_of(path).is_none() {
        if let Ok(d) = crate::formats::describe(path) {
            // The CLI names the file itself.
            let name = format!("{}: ", path.display());
            return Ok(d.strip_prefix(&name).map(str::to_string).unwrap_or(d));
        }
    }
    let bytes =
        crate::formats::read_file_within(path, crate::formats::MAX_IMAGE_FILE_BYTES).map_err(|e| e.to_string())?;
    if format_of(path).is_some() {
        crate::formats::check_image_file(path, crate::formats::MAX_IMAGE_BYTES).map_err(|e| e.to_string())?;
    }
    if let Some(d) = meso_engine::cache::describe_entry(&bytes) {
        return Ok(d);
    }
    match format_of(path) {
        Some(Format::Png) => {
            let img = ::image::ImageReader::new(std::io::Cursor::new(&bytes))
                .with_guessed_format()
                .map_err(|e| e.to_string())?
                .decode()
                .map_err(|e| format!("{}: {e}", path.display()))?;
            let color = img.color();
            let bits = color.bits_per_pixel() / color.channel_count() as u16;
            Ok(format!(
                "PNG image {} x {}, {} channel(s) ({color:?}), {bits} bits per channel",
                img.width(),
                img.height(),
                color.channel_count()
            ))
        }
        Some(Format::Exr) => {
            let img = read_image(path).map_err(|e| e.to_string())?;
            let (lo, hi) = img.range();
            Ok(format!(
                "OpenEXR image {} x {}, {} channel(s) [{}], read as 32-bit float, values in [{lo}, {hi}]",
                img.width(),
                img.height(),
                img.channels(),
                img.names().join(", ")
            ))
        }
        None => Err(format!("{}: not a file meso knows (PNG, EXR, meso cache entry)", path.display())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_bonn_fixtures_are_described() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/formats");
        for (f, model) in [("dfmf_rgb.btf", "colour model 0"), ("dfmf_model11.btf", "colour model 11")] {
            let d = describe_file(&dir.join(f)).unwrap();
            assert!(d.contains("16 x 12 texels") && d.contains(model), "{f}: {d}");
        }
    }

    fn gradient(w: usize, h: usize, c: usize) -> Image {
        let data = (0..w * h * c).map(|i| (i % 256) as f32 / 255.0).collect();
        Image::from_data(w, h, c, data)
    }

    #[test]
    fn png_and_exr_round_trip_through_the_nodes() {
        let dir = tempfile::tempdir().unwrap();
        for (c, ext) in [(1, "png"), (3, "png"), (4, "png"), (3, "exr"), (5, "exr"), (1, "exr")] {
            let img = gradient(7, 3, c);
            let name = format!("img{c}.{ext}");
            let mut ctx = Ctx::standalone(dir.path(), dir.path()).with_input("image", std::sync::Arc::new(img.clone()));
            SaveImage::run(&SaveImageParams { path: name.clone().into() }, &mut ctx).unwrap();
            let m = ctx.take_output("metrics").unwrap();
            let m = m.as_any().downcast_ref::<Metrics>().unwrap();
            assert_eq!(m.get("bytes"), Some(std::fs::metadata(dir.path().join(&name)).unwrap().len() as f64));
            let mut ctx = Ctx::standalone(dir.path(), dir.path());
            LoadImage::run(&LoadImageParams { path: name.clone().into() }, &mut ctx).unwrap();
            let back = ctx.take_output("image").unwrap();
            let back = back.as_any().downcast_ref::<Image>().unwrap();
            assert_eq!((back.width(), back.height(), back.channels()), (7, 3, c), "{name}");
            assert_eq!(back.names(), img.names(), "{name}");
            // PNG quantizes to 1/255 (the gradient is on that grid); EXR f32 is exact.
            for (a, b) in back.data().iter().zip(img.data()) {
                assert!((a - b).abs() <= 1e-6, "{name}: {a} vs {b}");
            }
            assert!(describe_file(&dir.path().join(&name)).unwrap().contains("7 x 3"));
        }
    }

    #[test]
    fn sixteen_bit_png_is_read_at_full_precision_and_values_are_clamped_on_save() {
        let dir = tempfile::tempdir().unwrap();
        let raw: Vec<u16> = vec![0, 1, 32768, 65535];
        let buf = ::image::ImageBuffer::<::image::Luma<u16>, _>::from_raw(2, 2, raw.clone()).unwrap();
        let p = dir.path().join("h.png");
        buf.save(&p).unwrap();
        let img = read_image(&p).unwrap();
        for (v, r) in img.data().iter().zip(&raw) {
            assert!((v - *r as f32 / 65535.0).abs() < 1e-7);
        }
        assert!(describe_file(&p).unwrap().contains("16 bits"));
        let bytes = encode_image(&Image::from_data(2, 1, 1, vec![-3.0, 7.0]), Path::new("x.png")).unwrap();
        let back = ::image::load_from_memory(&bytes).unwrap().to_luma8();
        assert_eq!(back.into_raw(), vec![0, 255]);
        assert!(matches!(
            encode_image(&Image::from_data(1, 1, 1, vec![f32::NAN]), Path::new("x.exr")),
            Err(ImageFileError::NonFinite { x: 0, y: 0, c: 0 })
        ));
        assert!(matches!(
            encode_image(&gradient(1, 1, 5), Path::new("x.png")),
            Err(ImageFileError::PngChannels { .. })
        ));
    }
}
