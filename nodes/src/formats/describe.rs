//! One human-readable description of any supported file, for `meso inspect`.

use super::archive::{dir_files, parse_name, zip_names};
use super::bonn::{self, Signature};
use super::image_io::ImageKind;
use super::{dfmf, FormatError};
use crate::btf::human_bytes;
use std::fmt::Write as _;
use std::io::Read;
use std::path::Path;

/// Describes a Bonn `.btf` container (header only, data skipped), an image
/// (size, channels, bit depth), a zip archive or directory of angle-named
/// images (image count, directions), or an image-stack manifest.
pub fn describe(path: &Path) -> Result<String, FormatError> {
    if path.is_dir() {
        return describe_names(
            &path.display().to_string(),
            dir_files(path)?.iter().map(|p| p.file_name().unwrap_or_default().to_string_lossy().into_owned()),
        );
    }
    let mut prefix = Vec::new();
    let f = std::fs::File::open(path).map_err(|e| FormatError::io(path, e))?;
    let len = f.metadata().map_err(|e| FormatError::io(path, e))?.len();
    f.take(16).read_to_end(&mut prefix).map_err(|e| FormatError::io(path, e))?;
    let name = path.display().to_string();
    if prefix.starts_with(b"!") {
        return describe_btf(path, len);
    }
    if prefix.starts_with(b"PK") {
        return describe_names(&name, zip_names(path)?.into_iter());
    }
    match ImageKind::sniff(&prefix) {
        Some(ImageKind::Exr) => {
            let meta = exr::meta::MetaData::read_from_file(path, false).map_err(|e| FormatError::image(&name, e))?;
            let mut s = format!("{name}: OpenEXR, {} layer(s)", meta.headers.len());
            for h in meta.headers.iter() {
                let chans: Vec<String> =
                    h.channels.list.iter().map(|c| format!("{} {:?}", c.name, c.sample_type)).collect();
                let _ =
                    write!(s, "; {} x {}, channels {}", h.layer_size.width(), h.layer_size.height(), chans.join(", "));
            }
            Ok(s)
        }
        Some(ImageKind::Hdr) => {
            let img = super::decode_hdr(&super::read_file(path)?, super::HdrOrientation::Header)?;
            Ok(format!("{name}: Radiance HDR, {} x {}, RGB float", img.width(), img.height()))
        }
        Some(kind) => {
            let reader = image::ImageReader::open(path)
                .map_err(|e| FormatError::io(path, e))?
                .with_guessed_format()
                .map_err(|e| FormatError::io(path, e))?;
            let (w, h) = reader.into_dimensions().map_err(|e| FormatError::image(&name, e))?;
            let dec = image::ImageReader::open(path)
                .map_err(|e| FormatError::io(path, e))?
                .with_guessed_format()
                .map_err(|e| FormatError::io(path, e))?
                .into_decoder()
                .map_err(|e| FormatError::image(&name, e))?;
            use image::ImageDecoder;
            let ct = dec.color_type();
            let depth = ct.bits_per_pixel() / ct.channel_count() as u16;
            Ok(format!("{name}: {kind:?}, {w} x {h}, {} channel(s) ({ct:?}), {depth}-bit", ct.channel_count()))
        }
        None => {
            if path.extension().is_some_and(|e| e == "ron") {
                let text = std::fs::read_to_string(path).map_err(|e| FormatError::io(path, e))?;
                let m: super::StackManifest =
                    ron::from_str(&text).map_err(|e| FormatError::invalid(&name, e.to_string()))?;
                return Ok(format!("{name}: image stack manifest, {} images", m.images.len()));
            }
            Err(FormatError::Unsupported(format!("{name}: not a supported file")))
        }
    }
}

fn describe_btf(path: &Path, len: u64) -> Result<String, FormatError> {
    let (prefix, mut r) = bonn::open(path)?;
    let common = bonn::read_common(&mut r, &prefix)?;
    let (sig, w, h, v, l) = (common.sig, common.width, common.height, common.views.len(), common.lights.len());
    let meta = common.meta.clone();
    let mut s = format!(
        "{}: Bonn BTF {} ({}), {} x {} texels, {} views x {} lights, {} channels [{}], cosine flag {}, {}",
        path.display(),
        sig.tag(),
        match sig {
            Signature::Dfmf => "DFMF",
            Signature::Fmf | Signature::FmfExtended => "FMF",
            Signature::Pvf => "PVF",
            Signature::Bdif => "BDIF raw",
        },
        w,
        h,
        v,
        l,
        meta.channels(),
        meta.channel_names.join(" "),
        if meta.cosine { "set" } else { "off" },
        human_bytes(len)
    );
    if !meta.setup.is_empty() {
        let _ = write!(s, ", setup {:?}", meta.setup);
    }
    if sig == Signature::Dfmf {
        let parts = dfmf::read_body(&mut r, common, false)?;
        let ks: Vec<String> =
            parts.channels.iter().map(|c| format!("K={} f{}", c.k, c.scalar.size() as u32 * 8)).collect();
        let _ = write!(
            s,
            ", colour model {} ({}), per channel: {}",
            parts.color_model.code(),
            parts.color_model.name(),
            ks.join(", ")
        );
    } else if sig == Signature::Bdif {
        let scan = r.u32("scan lines")?;
        let comp = r.u8("compression")?;
        let _ = write!(s, ", compression {comp}, {scan} scan lines per chunk, f16 values");
    }
    Ok(s)
}

fn describe_names(what: &str, names: impl Iterator<Item = String>) -> Result<String, FormatError> {
    let mut images = 0;
    let mut other = 0;
    let mut views = std::collections::BTreeSet::new();
    let mut lights = std::collections::BTreeSet::new();
    let mut exts = std::collections::BTreeSet::new();
    for n in names {
        match parse_name(&n) {
            Some(Ok(a)) => {
                images += 1;
                lights.insert((a[0], a[1]));
                views.insert((a[2], a[3]));
                exts.insert(n.rsplit_once('.').map(|x| x.1.to_ascii_lowercase()).unwrap_or_default());
            }
            _ => other += 1,
        }
    }
    Ok(format!(
        "{what}: {images} angle-named images ({}), {} views x {} lights, {other} other entries",
        exts.into_iter().collect::<Vec<_>>().join("/"),
        views.len(),
        lights.len()
    ))
}
