//! Image collections that make up a dense BTF: the UBO2003/ATRIUM zip
//! archives and the UTIA layout, whose file names carry the angles
//! (`tl045 pl120 tv000 pv000.jpg`, `tl000_pl000_tv000_pv000.exr`;
//! bonn-btf.md §11), and image stacks described by a RON manifest.
//!
//! Directions are collected from the names: views and lights are each a
//! [`Sampling`] ordered ring by ring, by theta then phi, so the order never
//! depends on the archive's entry order. Every (view, light) combination must
//! be present exactly once. The BTF's size is checked against the memory
//! budget before it is allocated.

use super::image_io::{decode_image_bytes_within, encode_exr, encode_png, PngOptions, ReadOptions, MAX_IMAGE_BYTES};
use super::{FormatError, HdrOrientation};
use crate::btf::{Btf, Direction, Sampling};
use crate::image::Image;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Options for archive, directory and stack readers.
#[derive(Clone, Debug, PartialEq)]
pub struct ArchiveOptions {
    /// Image decoding; alpha is always dropped. The default decodes 8-bit
    /// images as sRGB and orients ATRIUM HDR files as btf-extractor does.
    pub read: ReadOptions,
    /// Refuse BTFs whose dense f32 storage would exceed this.
    pub budget_bytes: u64,
}

impl Default for ArchiveOptions {
    fn default() -> Self {
        Self {
            read: ReadOptions { hdr_orientation: HdrOrientation::BtfExtractor, ..ReadOptions::default() },
            budget_bytes: crate::btf::DEFAULT_MEMORY_BUDGET,
        }
    }
}

/// Image extensions the archive readers decode; other entries are ignored.
const IMAGE_EXTS: [&str; 5] = ["jpg", "jpeg", "png", "hdr", "exr"];

/// Integer angles in degrees, `[theta_l, phi_l, theta_v, phi_v]`.
type Angles = [u32; 4];

/// The angles of an image entry name, parsed from its end; `None` for
/// entries that are not images. The stem must end in
/// `tlDDD?plDDD?tvDDD?pvDDD` with `?` a space or underscore; anything
/// before it (folders, running numbers) is allowed.
pub(crate) fn parse_name(name: &str) -> Option<Result<Angles, FormatError>> {
    let (stem, ext) = name.rsplit_once('.')?;
    if !IMAGE_EXTS.contains(&ext.to_ascii_lowercase().as_str()) {
        return None;
    }
    let bad = || FormatError::invalid(format!("entry {name:?}"), "name does not end in tlDDD plDDD tvDDD pvDDD");
    let b = stem.as_bytes();
    if b.len() < 23 {
        return Some(Err(bad()));
    }
    let tail = &b[b.len() - 23..];
    let mut out = [0u32; 4];
    for (i, prefix) in [b"tl", b"pl", b"tv", b"pv"].iter().enumerate() {
        let f = &tail[6 * i..6 * i + 5];
        if &f[..2] != *prefix
            || !f[2..].iter().all(u8::is_ascii_digit)
            || (i < 3 && !matches!(tail[6 * i + 5], b' ' | b'_'))
        {
            return Some(Err(bad()));
        }
        out[i] = f[2..].iter().fold(0, |a, &d| a * 10 + (d - b'0') as u32);
    }
    if out[0] > 90 || out[2] > 90 || out[1] >= 360 || out[3] >= 360 {
        return Some(Err(FormatError::invalid(
            format!("entry {name:?}"),
            "angles out of range (theta from 0 to 90, phi from 0 to 359 degrees)",
        )));
    }
    Some(Ok(out))
}

/// Directions sorted ring by ring (theta, then phi).
fn sorted_sampling(name: &str, dirs: Vec<Direction>) -> Sampling {
    let mut dirs: Vec<Direction> = dirs.iter().map(|d| Direction::new(d.theta_deg + 0.0, d.phi_deg + 0.0)).collect();
    dirs.sort_by(|a, b| a.theta_deg.total_cmp(&b.theta_deg).then(a.phi_deg.total_cmp(&b.phi_deg)));
    dirs.dedup_by_key(|d| angle_key(d));
    Sampling::custom(name, dirs)
}

/// Exact identity of a direction's angles, with -0 and +0 the same (the
/// fuzzer found a manifest with `phi_deg: -.0` beside `0.0`, which `==`
/// merged but bit patterns told apart).
fn angle_key(d: &Direction) -> (u64, u64) {
    ((d.theta_deg + 0.0).to_bits(), (d.phi_deg + 0.0).to_bits())
}

/// Where the image bytes come from.
enum Source {
    Zip(zip::ZipArchive<std::io::BufReader<std::fs::File>>),
    Files(Vec<PathBuf>),
}

impl Source {
    /// The bytes of one image, refusing entries longer than `cap`: a zip
    /// entry's sizes are claims, and a small archive may inflate to
    /// gigabytes, so at most `cap + 1` bytes are ever read.
    fn bytes(&mut self, index: usize, name: &str, cap: u64) -> Result<Vec<u8>, FormatError> {
        let too_long = || {
            FormatError::invalid(
                format!("entry {name:?}"),
                format!("longer than {cap} bytes, more than any image of the budgeted BTF can take"),
            )
        };
        let mut b = Vec::new();
        match self {
            Source::Zip(z) => {
                let e = z.by_index(index).map_err(|e| FormatError::Zip(e.to_string()))?;
                if e.size() > cap {
                    return Err(too_long());
                }
                b.reserve(e.size() as usize);
                e.take(cap + 1).read_to_end(&mut b).map_err(|e| FormatError::Zip(e.to_string()))?;
            }
            Source::Files(p) => {
                super::regular_len(&p[index])?;
                let f = std::fs::File::open(&p[index]).map_err(|e| FormatError::io(&p[index], e))?;
                f.take(cap + 1).read_to_end(&mut b).map_err(|e| FormatError::io(&p[index], e))?;
            }
        }
        if b.len() as u64 > cap {
            return Err(too_long());
        }
        Ok(b)
    }
}

/// One image to place: source index, display name, view and light.
struct Item {
    index: usize,
    name: String,
    view: Direction,
    light: Direction,
}

/// Images decoded in parallel per batch, then scattered into the BTF.
const BATCH: usize = 32;

fn assemble(mut src: Source, items: Vec<Item>, what: &str, opts: &ArchiveOptions) -> Result<Btf, FormatError> {
    if items.is_empty() {
        return Err(FormatError::invalid(what, "no images with angle names"));
    }
    if let Some(it) = items.iter().find(|it| {
        ![it.view.theta_deg, it.view.phi_deg, it.light.theta_deg, it.light.phi_deg].iter().all(|a| a.is_finite())
    }) {
        return Err(FormatError::invalid(format!("{what}: {}", it.name), "non-finite (NaN or Inf) angle"));
    }
    if let Some(it) = items.iter().find(|it| !(valid_direction(&it.view) && valid_direction(&it.light))) {
        return Err(FormatError::invalid(
            format!("{what}: {}", it.name),
            "angle out of range (theta from 0 to 90, phi from -360 to 360 degrees)",
        ));
    }
    let views = sorted_sampling("archive-views", items.iter().map(|i| i.view).collect());
    let lights = sorted_sampling("archive-lights", items.iter().map(|i| i.light).collect());
    let key = angle_key;
    let vi: BTreeMap<_, usize> = views.directions().iter().enumerate().map(|(i, d)| (key(d), i)).collect();
    let li: BTreeMap<_, usize> = lights.directions().iter().enumerate().map(|(i, d)| (key(d), i)).collect();
    let (nv, nl) = (views.len(), lights.len());
    // image index by row (view * nl + light); a map, not a vector of nv * nl
    // slots, since a few thousand names with distinct angles would make that
    // vector gigabytes before the missing combinations are found
    let mut slot: BTreeMap<usize, usize> = BTreeMap::new();
    for (k, it) in items.iter().enumerate() {
        let r = vi[&key(&it.view)] * nl + li[&key(&it.light)];
        if let Some(&prev) = slot.get(&r) {
            return Err(FormatError::Duplicate {
                what: what.into(),
                first: items[prev].name.clone(),
                second: it.name.clone(),
            });
        }
        slot.insert(r, k);
    }
    // rows are 0..nv*nl; the first one absent from the map is missing
    if let Some(r) = (0..nv * nl)
        .zip(slot.keys())
        .find(|(want, &have)| *want != have)
        .map(|(r, _)| r)
        .or_else(|| (slot.len() < nv * nl).then_some(slot.len()))
    {
        let (v, l) = (views.direction(r / nl), lights.direction(r % nl));
        return Err(FormatError::Missing {
            what: what.into(),
            view_theta: v.theta_deg,
            view_phi: v.phi_deg,
            light_theta: l.theta_deg,
            light_phi: l.phi_deg,
        });
    }
    let read = ReadOptions { keep_alpha: false, ..opts.read.clone() };
    let order: Vec<(usize, usize)> = slot.into_iter().collect();
    // every image is one (view, light) slice of the BTF, so none may take
    // more than the budget's share; the first image fixes the shape and the
    // BTF is allocated (budget checked) before the others are decoded
    let share = opts.budget_bytes / (nv * nl) as u64;
    let first = &items[order[0].1];
    // no reader decodes more than MAX_IMAGE_BYTES, so reading more is waste
    let first_cap = share.min(MAX_IMAGE_BYTES) + (1 << 20);
    let first_img =
        decode_image_bytes_within(&src.bytes(first.index, &first.name, first_cap)?, &first.name, &read, share)
            .map_err(|e| match e {
                FormatError::ImageTooLarge { needed, .. } => FormatError::Btf(crate::btf::BtfError::OverBudget {
                    needed: needed.saturating_mul((nv * nl) as u64),
                    budget: opts.budget_bytes,
                }),
                other => other,
            })?;
    let shape = (first_img.width(), first_img.height(), first_img.channels());
    let mut btf = Btf::zeros(shape.0, shape.1, shape.2, views.clone(), lights.clone(), opts.budget_bytes)?;
    let image_bytes = (shape.0 * shape.1 * shape.2 * 4) as u64;
    // an encoded image is never much longer than its f32 samples
    let cap = image_bytes.saturating_mul(2) + (1 << 20);
    let mut pending = Some((order[0].0, first_img));
    for batch in order.chunks(BATCH) {
        let raw: Vec<(usize, &Item, Vec<u8>)> = batch
            .iter()
            .filter(|&&(r, _)| pending.as_ref().is_none_or(|(p, _)| *p != r))
            .map(|&(r, k)| Ok((r, &items[k], src.bytes(items[k].index, &items[k].name, cap)?)))
            .collect::<Result<_, FormatError>>()?;
        let mut imgs: Vec<(usize, Image)> = raw
            .par_iter()
            .map(|(r, it, b)| {
                // an image larger than the first cannot belong to the BTF
                let img = decode_image_bytes_within(b, &it.name, &read, image_bytes).map_err(|e| match e {
                    FormatError::ImageTooLarge { width, height, channels, .. } => FormatError::invalid(
                        format!("{what}: {}", it.name),
                        format!(
                            "{width} x {height} x {channels} differs from the first image's {} x {} x {}",
                            shape.0, shape.1, shape.2
                        ),
                    ),
                    other => other,
                })?;
                Ok((*r, img))
            })
            .collect::<Result<_, FormatError>>()?;
        imgs.extend(pending.take());
        let names: Vec<&str> = raw.iter().map(|(_, it, _)| it.name.as_str()).chain([first.name.as_str()]).collect();
        for ((_, img), name) in imgs.iter().zip(&names) {
            if (img.width(), img.height(), img.channels()) != shape {
                return Err(FormatError::invalid(
                    format!("{what}: {name}"),
                    format!(
                        "{} x {} x {} differs from the first image's {} x {} x {}",
                        img.width(),
                        img.height(),
                        img.channels(),
                        shape.0,
                        shape.1,
                        shape.2
                    ),
                ));
            }
        }
        let (t, c, a) = (btf.texels(), shape.2, nv * nl);
        btf.data_mut().par_chunks_mut(a).enumerate().for_each(|(ct, row)| {
            let (ch, j) = (ct / t, ct % t);
            for (r, img) in &imgs {
                row[*r] = img.data()[j * c + ch];
            }
        });
    }
    Ok(btf)
}

/// A measured direction: on or above the horizon, phi within one turn either way.
fn valid_direction(d: &Direction) -> bool {
    (0.0..=90.0).contains(&d.theta_deg) && (-360.0..=360.0).contains(&d.phi_deg)
}

fn named_items(names: &[String], what: &str) -> Result<Vec<Item>, FormatError> {
    let mut items = Vec::new();
    for (index, name) in names.iter().enumerate() {
        if let Some(a) = parse_name(name) {
            let a = a.map_err(|e| FormatError::invalid(what, e.to_string()))?;
            items.push(Item {
                index,
                name: name.clone(),
                light: Direction::new(a[0] as f64, a[1] as f64),
                view: Direction::new(a[2] as f64, a[3] as f64),
            });
        }
    }
    Ok(items)
}

fn open_zip(path: &Path) -> Result<zip::ZipArchive<std::io::BufReader<std::fs::File>>, FormatError> {
    super::regular_len(path)?;
    let f = std::fs::File::open(path).map_err(|e| FormatError::io(path, e))?;
    let z = zip::ZipArchive::new(std::io::BufReader::new(f))
        .map_err(|e| FormatError::Zip(format!("{}: {e}", path.display())))?;
    // the zip reader keys entries by name, so of two entries with one name
    // only the last is seen: count the central directory's records instead
    if let Some(records) = central_directory_records(path) {
        if records != z.len() as u64 {
            return Err(FormatError::Zip(format!(
                "{}: {records} entries in the central directory but {} distinct names: an entry name appears more than once",
                path.display(),
                z.len()
            )));
        }
    }
    Ok(z)
}

/// The entry count of a zip's end-of-central-directory record (zip64 too),
/// `None` if it cannot be found (the zip reader then reports the damage).
fn central_directory_records(path: &Path) -> Option<u64> {
    use std::io::{Seek, SeekFrom};
    let mut f = std::fs::File::open(path).ok()?;
    let len = f.metadata().ok()?.len();
    let tail_len = len.min(22 + 65535);
    f.seek(SeekFrom::Start(len - tail_len)).ok()?;
    let mut tail = vec![0u8; tail_len as usize];
    f.read_exact(&mut tail).ok()?;
    let at = (0..tail.len().saturating_sub(21)).rev().find(|&i| tail[i..i + 4] == [0x50, 0x4b, 0x05, 0x06])?;
    let u16_at = |b: &[u8], i: usize| u16::from_le_bytes([b[i], b[i + 1]]);
    let count = u16_at(&tail, at + 10);
    if count != 0xffff {
        return Some(count as u64);
    }
    // zip64: the locator is the 20 bytes before the record
    let loc = at.checked_sub(20)?;
    if tail[loc..loc + 4] != [0x50, 0x4b, 0x06, 0x07] {
        return None;
    }
    let offset = u64::from_le_bytes(tail[loc + 8..loc + 16].try_into().ok()?);
    f.seek(SeekFrom::Start(offset)).ok()?;
    let mut rec = [0u8; 56];
    f.read_exact(&mut rec).ok()?;
    if rec[..4] != [0x50, 0x4b, 0x06, 0x06] {
        return None;
    }
    Some(u64::from_le_bytes(rec[32..40].try_into().ok()?))
}

/// Names of a zip archive's entries (directories excluded), in entry order.
pub(crate) fn zip_names(path: &Path) -> Result<Vec<String>, FormatError> {
    let z = open_zip(path)?;
    Ok(z.file_names().map(String::from).collect::<Vec<_>>()).map(|mut v| {
        // file_names() is in hash order; sort for determinism of errors
        v.sort();
        v
    })
}

/// Reads a UBO2003/ATRIUM (JPEG/PNG/HDR) or UTIA (PNG/EXR) zip archive.
pub fn read_angle_archive(path: &Path, opts: &ArchiveOptions) -> Result<Btf, FormatError> {
    let what = path.display().to_string();
    let mut z = open_zip(path)?;
    let mut names = Vec::with_capacity(z.len());
    for i in 0..z.len() {
        let e = z.by_index_raw(i).map_err(|e| FormatError::Zip(e.to_string()))?;
        names.push(if e.is_dir() { String::new() } else { e.name().to_string() });
    }
    let items = named_items(&names, &what)?;
    assemble(Source::Zip(z), items, &what, opts)
}

/// Image files of a directory (not recursive), sorted by name.
pub(crate) fn dir_files(dir: &Path) -> Result<Vec<PathBuf>, FormatError> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| FormatError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    Ok(files)
}

/// Reads a directory laid out like the UTIA database (or an unpacked UBO
/// archive): image files named by their angles.
pub fn read_angle_dir(dir: &Path, opts: &ArchiveOptions) -> Result<Btf, FormatError> {
    let files = dir_files(dir)?;
    let names: Vec<String> =
        files.iter().map(|p| p.file_name().unwrap_or_default().to_string_lossy().into_owned()).collect();
    let what = dir.display().to_string();
    let items = named_items(&names, &what)?;
    assemble(Source::Files(files), items, &what, opts)
}

/// One image of a stack: a file (relative to the manifest) and its directions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StackEntry {
    pub file: String,
    pub view: Direction,
    pub light: Direction,
}

/// The manifest of an image stack (a RON file beside the images):
///
/// ```ron
/// (
///     // optional: override ArchiveOptions' sRGB decoding of 8-bit images
///     srgb_8bit: Some(false),
///     images: [
///         (file: "v000_l000.exr", view: (theta_deg: 0.0, phi_deg: 0.0), light: (theta_deg: 0.0, phi_deg: 0.0)),
///         (file: "v000_l001.exr", view: (theta_deg: 0.0, phi_deg: 0.0), light: (theta_deg: 15.0, phi_deg: 60.0)),
///     ],
/// )
/// ```
///
/// Views and lights are the distinct directions of the entries, ordered
/// ring by ring (theta, then phi); every combination must appear once.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StackManifest {
    #[serde(default)]
    pub srgb_8bit: Option<bool>,
    pub images: Vec<StackEntry>,
}

/// Reads an image stack from its manifest.
pub fn read_image_stack(manifest: &Path, opts: &ArchiveOptions) -> Result<Btf, FormatError> {
    let m = read_manifest(manifest)?;
    let base = manifest.parent().unwrap_or(Path::new("."));
    let mut opts = opts.clone();
    if let Some(s) = m.srgb_8bit {
        opts.read.srgb_8bit = s;
    }
    let files: Vec<PathBuf> = m.images.iter().map(|e| base.join(&e.file)).collect();
    let items = m
        .images
        .iter()
        .enumerate()
        .map(|(index, e)| Item { index, name: e.file.clone(), view: e.view, light: e.light })
        .collect();
    assemble(Source::Files(files), items, &manifest.display().to_string(), &opts)
}

/// Manifests longer than this are refused (a million entries take ~100 MB).
const MAX_MANIFEST_BYTES: u64 = 256 << 20;

fn read_manifest(manifest: &Path) -> Result<StackManifest, FormatError> {
    let bytes = super::read_file_within(manifest, MAX_MANIFEST_BYTES)?;
    let text =
        String::from_utf8(bytes).map_err(|_| FormatError::invalid(manifest.display().to_string(), "not UTF-8 text"))?;
    ron::from_str(&text).map_err(|e| FormatError::invalid(manifest.display().to_string(), e.to_string()))
}

/// The image files an image-stack manifest names, resolved against its
/// directory, in manifest order: what a node reading the stack depends on.
pub fn stack_members(manifest: &Path) -> Result<Vec<PathBuf>, FormatError> {
    let m = read_manifest(manifest)?;
    let base = manifest.parent().unwrap_or(Path::new("."));
    Ok(m.images.iter().map(|e| base.join(&e.file)).collect())
}

/// File format of written stacks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StackFormat {
    /// f32 EXR: exact.
    Exr,
    /// 16-bit linear PNG: values clamped to [0, 1], quantised to 1/65535.
    Png16,
    /// 8-bit sRGB PNG: clamped, sRGB-encoded, quantised (previews only).
    Png8,
}

/// Writes every image of `btf` into `dir` as `v{view}_l{light}` files plus
/// `manifest.ron`, and returns the manifest path. Each image is encoded into
/// memory first; nothing is written if an encoding fails.
pub fn write_image_stack(dir: &Path, btf: &Btf, format: StackFormat) -> Result<PathBuf, FormatError> {
    let (ext, png) = match format {
        StackFormat::Exr => ("exr", None),
        StackFormat::Png16 => ("png", Some(PngOptions::linear16())),
        StackFormat::Png8 => ("png", Some(PngOptions::default())),
    };
    let mut files = Vec::new();
    let mut images = Vec::new();
    for v in 0..btf.views().len() {
        for l in 0..btf.lights().len() {
            let file = format!("v{v:03}_l{l:03}.{ext}");
            let img = btf.image(v, l);
            let bytes = match &png {
                None => encode_exr(&img)?,
                Some(o) => encode_png(&img, o)?,
            };
            images.push(StackEntry {
                file: file.clone(),
                view: btf.views().direction(v),
                light: btf.lights().direction(l),
            });
            files.push((file, bytes));
        }
    }
    let manifest = StackManifest { srgb_8bit: Some(format == StackFormat::Png8), images };
    let text = ron::ser::to_string_pretty(&manifest, ron::ser::PrettyConfig::default())
        .map_err(|e| FormatError::invalid("stack manifest", e.to_string()))?;
    std::fs::create_dir_all(dir).map_err(|e| FormatError::io(dir, e))?;
    for (f, b) in files {
        super::write_file(&dir.join(f), &b)?;
    }
    let path = dir.join("manifest.ron");
    super::write_file(&path, text.as_bytes())?;
    Ok(path)
}
