//! The parts shared by all Bonn `.btf` containers (bonn-btf.md §2-3): the
//! signature, the meta block, the direction table, the texture size and the
//! optional rotation table.

use super::bin::{Bin, Out};
use super::FormatError;
use crate::btf::{Direction, Sampling};
use std::io::{Read, Write};

/// The container kinds, told apart by their signature (§2).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Signature {
    /// `!DFMF08FC`: decorrelated full-matrix factorisation (§4).
    Dfmf,
    /// `!FMF06FC`: full-matrix factorisation (§5).
    Fmf,
    /// `!FMF12FCE`: FMF with an extension block (§5).
    FmfExtended,
    /// `!PVF06FC`: per-view factorisation (§6, recognised but not decoded).
    Pvf,
    /// `!BDIF06R2!`: raw bidirectional image file (§8).
    Bdif,
}

impl Signature {
    pub fn tag(self) -> &'static str {
        match self {
            Signature::Dfmf => "!DFMF08FC",
            Signature::Fmf => "!FMF06FC",
            Signature::FmfExtended => "!FMF12FCE",
            Signature::Pvf => "!PVF06FC",
            Signature::Bdif => "!BDIF06R2!",
        }
    }

    /// The signature at the start of `prefix` (at least 11 bytes, or the
    /// whole file if shorter): the kind, the tag length including an `R`
    /// flag byte, and whether the rotation flag was present.
    pub fn parse(prefix: &[u8]) -> Result<(Signature, usize, bool), FormatError> {
        for sig in [Signature::Bdif, Signature::Dfmf, Signature::FmfExtended, Signature::Fmf, Signature::Pvf] {
            let tag = sig.tag().as_bytes();
            if prefix.starts_with(tag) {
                if sig == Signature::Bdif {
                    return Ok((sig, tag.len(), true));
                }
                let r = prefix.get(tag.len()) == Some(&b'R');
                return Ok((sig, tag.len() + r as usize, r));
            }
        }
        let shown: String =
            prefix.iter().take(10).map(|&b| if b.is_ascii_graphic() { b as char } else { '?' }).collect();
        Err(FormatError::Signature { found: shown })
    }
}

/// The meta block (§3.1). Text fields are the NUL-trimmed 80-byte fields
/// (lossy UTF-8); the XML description is kept as raw bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct BtfMeta {
    /// Version as read; files are always written as version 4.
    pub version: u32,
    pub setup: String,
    pub sensor: String,
    pub light_source: String,
    /// Pixels per millimetre.
    pub ppmm: f32,
    /// Stored but applied by no reader (§3.1); kept for round trips.
    pub rgb_scale: [f32; 3],
    /// Stored values include the factor cos(theta_light); decoders divide it out.
    pub cosine: bool,
    pub xml: Vec<u8>,
    /// One name per channel ("R", "G", "B", or wavelengths).
    pub channel_names: Vec<String>,
}

impl Default for BtfMeta {
    fn default() -> Self {
        Self::rgb()
    }
}

impl BtfMeta {
    /// btflib's defaults for an RGB file.
    pub fn rgb() -> Self {
        Self::with_channels(&["R", "G", "B"])
    }

    pub fn with_channels(names: &[&str]) -> Self {
        Self {
            version: 4,
            setup: "Meso".into(),
            sensor: String::new(),
            light_source: String::new(),
            ppmm: 1.0,
            rgb_scale: [1.0; 3],
            cosine: false,
            xml: Vec::new(),
            channel_names: names.iter().map(|s| s.to_string()).collect(),
        }
    }

    pub fn channels(&self) -> usize {
        self.channel_names.len()
    }

    /// Bytes of the version-4 block this meta writes.
    fn written_size(&self) -> usize {
        4 + 4
            + 240
            + 4
            + 12
            + 4
            + 4
            + self.xml.len()
            + 4
            + self.channel_names.iter().map(|n| 4 + n.len()).sum::<usize>()
    }
}

/// Everything before the format-specific body.
pub(crate) struct Common {
    pub sig: Signature,
    pub meta: BtfMeta,
    /// (theta, phi) in radians as stored.
    pub views: Vec<[f32; 2]>,
    pub lights: Vec<[f32; 2]>,
    pub width: usize,
    pub height: usize,
    pub rotations: Vec<[f32; 9]>,
}

fn text80(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).into_owned()
}

pub(crate) fn read_meta<R: Read>(r: &mut Bin<R>) -> Result<BtfMeta, FormatError> {
    let start = r.pos();
    let size = r.u32("meta size")? as u64;
    r.need("meta block", size.saturating_sub(4))?;
    let version = r.u32("meta version")?;
    let setup = text80(&r.array::<80>("measurement setup")?);
    let sensor = text80(&r.array::<80>("image sensor")?);
    let light_source = text80(&r.array::<80>("light source")?);
    let ppmm = r.f32("ppmm")?;
    let rgb_scale = [r.f32("rgb scale")?, r.f32("rgb scale")?, r.f32("rgb scale")?];
    let cosine = if version > 1 { r.u32("cosine flag")? != 0 } else { false };
    let xml = if version > 2 {
        let n = r.u32("xml length")? as u64;
        r.check_count("xml length", n, 1)?;
        r.bytes("xml", n)?
    } else {
        Vec::new()
    };
    let channel_names = if version > 3 {
        let c = r.u32("channel count")? as u64;
        r.check_count("channel count", c, 4)?;
        let mut names = Vec::with_capacity(c as usize);
        for _ in 0..c {
            let m = r.u32("channel name length")? as u64;
            r.check_count("channel name length", m, 1)?;
            names.push(String::from_utf8_lossy(&r.bytes("channel name", m)?).into_owned());
        }
        names
    } else {
        vec!["R".into(), "G".into(), "B".into()]
    };
    let consumed = r.pos() - start;
    if consumed != size {
        return Err(FormatError::MetaSize { declared: size, consumed });
    }
    if channel_names.is_empty() {
        return Err(FormatError::invalid("meta block", "zero channels"));
    }
    Ok(BtfMeta { version, setup, sensor, light_source, ppmm, rgb_scale, cosine, xml, channel_names })
}

pub(crate) fn write_meta<W: Write>(o: &mut Out<W>, m: &BtfMeta) -> Result<(), FormatError> {
    o.count("meta size", m.written_size())?;
    o.u32(4)?;
    for text in [&m.setup, &m.sensor, &m.light_source] {
        let mut field = [0u8; 80];
        let b = text.as_bytes();
        let n = b.len().min(80);
        field[..n].copy_from_slice(&b[..n]);
        o.bytes(&field)?;
    }
    o.f32(m.ppmm)?;
    for s in m.rgb_scale {
        o.f32(s)?;
    }
    o.u32(m.cosine as u32)?;
    o.count("xml length", m.xml.len())?;
    o.bytes(&m.xml)?;
    o.count("channel count", m.channel_names.len())?;
    for n in &m.channel_names {
        o.count("channel name length", n.len())?;
        o.bytes(n.as_bytes())?;
    }
    Ok(())
}

/// (theta, phi) pairs in radians.
pub(crate) type Angles = Vec<[f32; 2]>;

/// The direction table (§3.2): per view its two angles, its light count and
/// its light list (interleaved, as btf.hh reads it); only the first view's
/// list is kept, the others must have the same length and are skipped.
pub(crate) fn read_directions<R: Read>(r: &mut Bin<R>) -> Result<(Angles, Angles), FormatError> {
    let v = r.u32("view count")? as u64;
    // each view needs at least its two angles and its light count
    r.check_count("view count", v, 12)?;
    if v == 0 {
        return Err(FormatError::invalid("direction table", "zero views"));
    }
    let mut views = Vec::with_capacity(v as usize);
    let mut lights = Vec::new();
    let mut first = 0;
    for i in 0..v as usize {
        views.push([r.f32("view theta")?, r.f32("view phi")?]);
        let l = r.u32("light count")? as u64;
        r.check_count("light count", l, 8)?;
        if i == 0 {
            if l == 0 {
                return Err(FormatError::invalid("direction table", "zero lights"));
            }
            first = l;
            lights.reserve(l as usize);
            for _ in 0..l {
                lights.push([r.f32("light theta")?, r.f32("light phi")?]);
            }
        } else if l != first {
            return Err(FormatError::LightCount { view: i, count: l, first });
        } else {
            r.skip("light list", l * 8)?;
        }
    }
    check_angles("view", &views)?;
    check_angles("light", &lights)?;
    Ok((views, lights))
}

/// Stored directions must be finite, on or above the horizon (theta in
/// [0, pi/2], with f32 slack) and phi within one turn either way.
fn check_angles(what: &str, angles: &[[f32; 2]]) -> Result<(), FormatError> {
    use std::f32::consts::{FRAC_PI_2, TAU};
    const SLACK: f32 = 1e-4;
    for (i, &[theta, phi]) in angles.iter().enumerate() {
        if !(theta.is_finite()
            && phi.is_finite()
            && (-SLACK..=FRAC_PI_2 + SLACK).contains(&theta)
            && phi.abs() <= TAU + SLACK)
        {
            return Err(FormatError::invalid(
                "direction table",
                format!("{what} {i} has theta {theta} and phi {phi} radians: theta must be in [0, pi/2], phi in [-2 pi, 2 pi]"),
            ));
        }
    }
    Ok(())
}

/// Lights more grazing than this cannot carry the cosine flag: dividing by
/// their cosine (about -4e-8 at 90 degrees in f32) would blow values up.
pub(crate) const MIN_FLAG_COSINE: f32 = 1e-3;

/// Errors if the cosine flag is set and a light is too grazing to divide by.
pub(crate) fn check_flag_cosines(cosine: bool, cos: &[f32]) -> Result<(), FormatError> {
    match cos.iter().position(|&c| c.is_nan() || c < MIN_FLAG_COSINE) {
        Some(l) if cosine => Err(FormatError::invalid(
            "direction table",
            format!(
                "light {l} has cos(theta) {}, too grazing for the cosine flag (at least {MIN_FLAG_COSINE})",
                cos[l]
            ),
        )),
        _ => Ok(()),
    }
}

pub(crate) fn write_directions<W: Write>(
    o: &mut Out<W>,
    views: &Sampling,
    lights: &Sampling,
) -> Result<(), FormatError> {
    o.count("view count", views.len())?;
    let light_bytes: Vec<u8> = lights
        .directions()
        .iter()
        .flat_map(|d| {
            let t = (d.theta_deg.to_radians() as f32).to_le_bytes();
            let p = (d.phi_deg.to_radians() as f32).to_le_bytes();
            t.into_iter().chain(p)
        })
        .collect();
    for d in views.directions() {
        o.f32(d.theta_deg.to_radians() as f32)?;
        o.f32(d.phi_deg.to_radians() as f32)?;
        o.count("light count", lights.len())?;
        o.bytes(&light_bytes)?;
    }
    Ok(())
}

pub(crate) fn read_size<R: Read>(r: &mut Bin<R>) -> Result<(usize, usize), FormatError> {
    let w = r.u32("width")? as usize;
    let h = r.u32("height")? as usize;
    if w == 0 || h == 0 {
        return Err(FormatError::invalid("texture size", format!("{w} x {h} texels")));
    }
    Ok((w, h))
}

pub(crate) fn read_rotations<R: Read>(r: &mut Bin<R>) -> Result<Vec<[f32; 9]>, FormatError> {
    let n = r.u32("rotation count")? as u64;
    r.check_count("rotation count", n, 36)?;
    let mut rot = Vec::with_capacity(n as usize);
    for _ in 0..n {
        let v = r.f32s("rotation", 9)?;
        rot.push(v.try_into().unwrap());
    }
    Ok(rot)
}

pub(crate) fn write_rotations<W: Write>(o: &mut Out<W>, rot: &[[f32; 9]]) -> Result<(), FormatError> {
    o.count("rotation count", rot.len())?;
    for m in rot {
        for &x in m {
            o.f32(x)?;
        }
    }
    Ok(())
}

/// Reads signature, meta, directions, size and (with the `R` flag) the
/// rotations, i.e. everything up to the body of DFMF, FMF and PVF. For BDIF
/// it stops after the size (its rotations follow the mask, §8).
pub(crate) fn read_common<R: Read>(r: &mut Bin<R>, prefix: &[u8]) -> Result<Common, FormatError> {
    let (sig, tag_len, rflag) = Signature::parse(prefix)?;
    r.skip("signature", tag_len as u64)?;
    let meta = read_meta(r)?;
    let (views, lights) = read_directions(r)?;
    let (width, height) = read_size(r)?;
    let rotations = if rflag && sig != Signature::Bdif { read_rotations(r)? } else { Vec::new() };
    Ok(Common { sig, meta, views, lights, width, height, rotations })
}

/// Writes signature (with `R`), meta, directions and size; the caller writes
/// the rotations where its format puts them.
pub(crate) fn write_common<W: Write>(
    o: &mut Out<W>,
    sig: Signature,
    meta: &BtfMeta,
    views: &Sampling,
    lights: &Sampling,
    width: usize,
    height: usize,
) -> Result<(), FormatError> {
    o.bytes(sig.tag().as_bytes())?;
    if sig != Signature::Bdif {
        o.bytes(b"R")?;
    }
    write_meta(o, meta)?;
    write_directions(o, views, lights)?;
    o.count("width", width)?;
    o.count("height", height)
}

/// Degrees from stored radians, snapped to the nearest 1/1000 degree when
/// within f32 rounding of it, so that a file written from 15 degrees reads
/// back as exactly 15 (not 15.0000004).
pub(crate) fn degrees(rad: f32) -> f64 {
    let d = (rad as f64).to_degrees();
    let snapped = (d * 1000.0).round() / 1000.0;
    if (d - snapped).abs() < 5e-5 {
        snapped
    } else {
        d
    }
}

/// A sampling from a stored angle table; named after a standard sampling
/// when it is one.
pub(crate) fn sampling(angles: &[[f32; 2]]) -> Sampling {
    let dirs: Vec<Direction> = angles.iter().map(|a| Direction::new(degrees(a[0]), degrees(a[1]))).collect();
    for std in [Sampling::bonn81(), Sampling::dome151()] {
        if std.len() == dirs.len()
            && std.directions().iter().zip(&dirs).all(|(a, b)| {
                let dp = (a.phi_deg - b.phi_deg).rem_euclid(360.0);
                (a.theta_deg - b.theta_deg).abs() < 1e-3 && !(1e-3..=360.0 - 1e-3).contains(&dp)
            })
        {
            return Sampling::custom(&std.name, dirs);
        }
    }
    Sampling::custom("file", dirs)
}

/// Opens a file for a container reader: the first bytes (for the signature),
/// a buffered reader positioned at the start, and the file length.
pub(crate) fn open(path: &std::path::Path) -> Result<(Vec<u8>, Bin<std::io::BufReader<std::fs::File>>), FormatError> {
    use std::io::{Seek, SeekFrom};
    super::regular_len(path)?;
    let mut f = std::fs::File::open(path).map_err(|e| FormatError::io(path, e))?;
    let len = f.metadata().map_err(|e| FormatError::io(path, e))?.len();
    let mut prefix = Vec::with_capacity(16);
    (&mut f).take(16).read_to_end(&mut prefix).map_err(|e| FormatError::io(path, e))?;
    f.seek(SeekFrom::Start(0)).map_err(|e| FormatError::io(path, e))?;
    Ok((prefix, Bin::new(std::io::BufReader::with_capacity(1 << 20, f), len)))
}

/// Light z components (cos theta) for the cosine flag.
pub(crate) fn light_cosines(lights: &Sampling) -> Vec<f32> {
    lights.vectors().iter().map(|v| v[2] as f32).collect()
}
