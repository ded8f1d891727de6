//! Nodes `LoadBtf`, `LoadDfmf` and `SaveBtf`: BTF containers and image
//! archives in and out (the formats themselves live in `crate::formats`).

use super::common::{as_source, unwrap_any, AnyBtf, BTF_TYPES};
use crate::factorize::Factorized;
use crate::formats::{
    encode_dfmf, read_angle_archive, read_dfmf, read_image_stack, write_bdif_source, ArchiveOptions, BdifFile, BtfMeta,
    ColorModel, Dfmf, DfmfChannel, DfmfParts, Factors, Scalar, Signature,
};
use meso_engine::{Ctx, FileInput, FileOutput, Metrics, Node, NodeError, ParamError, Port};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub struct LoadBtf;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadBtfParams {
    /// A raw Bonn `.btf` (BDIF), a UBO2003/ATRIUM `.zip` of angle-named
    /// images, or an image-stack manifest `.ron`.
    pub path: PathBuf,
    /// sRGB-decode 8-bit images. Default true (camera JPEG/PNG).
    #[serde(default = "yes")]
    pub srgb: bool,
}

fn yes() -> bool {
    true
}

fn extension(p: &Path) -> String {
    p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default()
}

impl Node for LoadBtf {
    const KIND: &'static str = "LoadBtf";
    // 2: a BDIF file is read on demand (file-backed, not densified) and a
    //    DFMF file loads factorized; the output is an `AnyBtf`.
    const VERSION: u32 = 2;
    const DOC: &'static str = "Load a BTF: Bonn BDIF .btf read on demand, DFMF .btf factorized, \
                               UBO2003/ATRIUM .zip or image-stack manifest .ron densified within the memory budget";
    const INPUTS: &'static [Port] = &[];
    const OUTPUTS: &'static [Port] =
        &[Port::new("btf", &["AnyBtf"], "the BTF: file-backed (BDIF), factorized (DFMF) or dense (images)")];
    type Params = LoadBtfParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        match extension(&p.path).as_str() {
            "btf" | "zip" | "ron" => Ok(()),
            other => Err(ParamError::field("path", format!("expected a .btf, .zip or .ron file, got `.{other}`"))),
        }
    }

    fn files(p: &Self::Params) -> Vec<FileInput> {
        vec![FileInput { field: "path".into(), path: p.path.clone() }]
    }

    /// The images of a stack manifest are read too, so they are in the key.
    fn file_members(p: &Self::Params, _file: &FileInput, resolved: &Path) -> Result<Vec<PathBuf>, String> {
        match extension(&p.path).as_str() {
            "ron" => crate::formats::stack_members(resolved).map_err(|e| e.to_string()),
            _ => Ok(Vec::new()),
        }
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let path = ctx.input_path(&p.path);
        let mut opts = ArchiveOptions { budget_bytes: ctx.memory_budget(), ..ArchiveOptions::default() };
        opts.read.srgb_8bit = p.srgb;
        let btf = match extension(&path).as_str() {
            "btf" => match bonn_signature(&path)? {
                Signature::Dfmf => AnyBtf::new(read_dfmf(&path)?),
                _ => AnyBtf::new(BdifFile::open(&path)?),
            },
            "zip" => AnyBtf::new(read_angle_archive(&path, &opts)?),
            _ => AnyBtf::new(read_image_stack(&path, &opts)?),
        };
        ctx.output("btf", btf);
        Ok(())
    }
}

/// The container kind of a Bonn `.btf` from its first bytes.
fn bonn_signature(path: &Path) -> Result<Signature, NodeError> {
    use std::io::Read;
    let mut prefix = Vec::with_capacity(16);
    std::fs::File::open(path)
        .and_then(|f| f.take(16).read_to_end(&mut prefix))
        .map_err(|e| NodeError::new(format!("{}: {e}", path.display())))?;
    Ok(Signature::parse(&prefix).map_err(|e| NodeError::new(format!("{}: {e}", path.display())))?.0)
}

pub struct LoadDfmf;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadDfmfParams {
    /// A factorized Bonn `.btf` (DFMF), kept factorized.
    pub path: PathBuf,
}

impl Node for LoadDfmf {
    const KIND: &'static str = "LoadDfmf";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Load a factorized Bonn DFMF .btf without densifying it";
    const INPUTS: &'static [Port] = &[];
    const OUTPUTS: &'static [Port] = &[Port::new("btf", &["Dfmf"], "the factorized BTF")];
    type Params = LoadDfmfParams;

    fn files(p: &Self::Params) -> Vec<FileInput> {
        vec![FileInput { field: "path".into(), path: p.path.clone() }]
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let d = read_dfmf(&ctx.input_path(&p.path))?;
        ctx.output("btf", d);
        Ok(())
    }
}

pub struct SaveBtf;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SaveBtfParams {
    /// A `.btf` under the output directory: BDIF for a dense BTF, DFMF for a
    /// global factorization.
    pub path: PathBuf,
}

impl Node for SaveBtf {
    const KIND: &'static str = "SaveBtf";
    // 2: saves any BTF source: DFMF for global factorizations and DFMF
    //    inputs (edited or not), BDIF for the rest, written chunk by chunk.
    const VERSION: u32 = 2;
    const DOC: &'static str =
        "Save any BTF as a Bonn .btf: a global factorization or DFMF as DFMF, anything else as BDIF";
    const INPUTS: &'static [Port] = &[Port::new("btf", BTF_TYPES, "what to save")];
    const OUTPUTS: &'static [Port] = &[Port::new("metrics", &["Metrics"], "bytes written, dfmf (1) or bdif (0)")];
    type Params = SaveBtfParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        if extension(&p.path) == "btf" {
            Ok(())
        } else {
            Err(ParamError::field("path", "must end in .btf"))
        }
    }

    fn output_files(p: &Self::Params) -> Vec<FileOutput> {
        vec![FileOutput::new("path", &p.path)]
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let v = unwrap_any(ctx.value("btf").ok_or_else(|| NodeError::new("input `btf` is not connected"))?).clone();
        let any = v.as_any();
        let dfmf = if let Some(d) = any.downcast_ref::<Dfmf>() {
            Some(encode_dfmf(d.parts())?)
        } else if let Some(f) = any.downcast_ref::<Factorized>() {
            dfmf_parts(f).map(|parts| encode_dfmf(&parts)).transpose()?
        } else {
            None
        };
        let is_dfmf = dfmf.is_some();
        let bytes = match dfmf {
            Some(written) => {
                ctx.write_file(&p.path, &written)?;
                written.len() as u64
            }
            None => {
                let src =
                    as_source(&v).ok_or_else(|| NodeError::new(format!("cannot save a {} as a BTF", v.type_name())))?;
                let meta = match any.downcast_ref::<BdifFile>() {
                    Some(f) => f.meta().clone(),
                    None if src.channels() == 3 => BtfMeta::rgb(),
                    None => {
                        let names: Vec<String> = (0..src.channels()).map(|c| format!("c{c}")).collect();
                        BtfMeta::with_channels(&names.iter().map(String::as_str).collect::<Vec<_>>())
                    }
                };
                let size = 2 * (src.texel_count() * src.channels() * src.angular_count()) as u64;
                if size <= ctx.memory_budget() / 2 {
                    let mut written = Vec::with_capacity(size as usize + (1 << 16));
                    write_bdif_source(&mut written, src, &meta)?;
                    ctx.write_file(&p.path, &written)?;
                    written.len() as u64
                } else {
                    write_streamed(ctx, &p.path, |w| write_bdif_source(w, src, &meta))?
                }
            }
        };
        let mut m = Metrics::new();
        m.set("bytes", bytes as f64).set("dfmf", if is_dfmf { 1.0 } else { 0.0 });
        ctx.output("metrics", m);
        Ok(())
    }
}

/// Writes an output file through `write` into a temporary file beside it,
/// renamed into place when complete (a reader never sees half a file), for
/// files larger than half the memory budget; memory is whatever `write` buffers.
fn write_streamed(
    ctx: &Ctx,
    rel: &Path,
    write: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> Result<(), crate::formats::FormatError>,
) -> Result<u64, NodeError> {
    use std::io::Write;
    let path = ctx.output_path(rel)?;
    let fail = |e: &dyn std::fmt::Display| NodeError::new(format!("cannot write {}: {e}", path.display()));
    let dir = path.parent().ok_or_else(|| fail(&"no parent directory"))?;
    std::fs::create_dir_all(dir).map_err(|e| fail(&e))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        path.file_name().map(|n| n.to_string_lossy()).unwrap_or_default(),
        std::process::id()
    ));
    let result = (|| {
        let f = std::fs::File::create(&tmp).map_err(|e| fail(&e))?;
        let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
        write(&mut w).map_err(|e| fail(&e))?;
        w.flush().map_err(|e| fail(&e))?;
        let f = w.into_inner().map_err(|e| fail(&e.error().to_string()))?;
        f.sync_all().map_err(|e| fail(&e))?;
        let len = f.metadata().map_err(|e| fail(&e))?.len();
        std::fs::rename(&tmp, &path).map_err(|e| fail(&e))?;
        Ok(len)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    // not in `Ctx::written` (the engine has no call to record a file it did
    // not write itself), so the run report does not list it
    result
}

/// The DFMF form of a global factorization: half-float factors, the colour
/// transform as DFMF's colour model (the mean is one of the components).
pub fn dfmf_parts(f: &Factorized) -> Option<DfmfParts> {
    let channels = f
        .dfmf_factors()?
        .into_iter()
        .map(|(u, sv, k)| DfmfChannel {
            scalar: Scalar::F16,
            k,
            singular: vec![0.0; k],
            u: Factors::F32(u),
            sv: Factors::F32(sv),
        })
        .collect();
    let t = &f.transform;
    let mut parts = DfmfParts::new(f.width, f.height, f.views.clone(), f.lights.clone(), channels);
    parts.color_model = ColorModel::from_code(t.model.dfmf_code());
    parts.color_mean = t.mean;
    parts.color_matrix = [
        t.matrix[0][0],
        t.matrix[0][1],
        t.matrix[0][2],
        t.matrix[1][0],
        t.matrix[1][1],
        t.matrix[1][2],
        t.matrix[2][0],
        t.matrix[2][1],
        t.matrix[2][2],
    ];
    Some(parts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decorrelate::{decorrelate, ColourModel};
    use crate::factorize::{factorize, FactorizeParams, Method, Rank};
    use crate::formats::read_dfmf_bytes;
    use crate::{Btf, BtfSource, Sampling};

    /// The exported DFMF decodes to what the factorization decodes, in every
    /// colour model DFMF can express, to half-float precision.
    #[test]
    fn a_global_factorization_exported_as_dfmf_decodes_the_same() {
        let (views, lights) = (Sampling::rings(1, 40.0), Sampling::rings(2, 60.0));
        let mut btf = Btf::zeros(5, 4, 3, views, lights, 1 << 24).unwrap();
        for (i, x) in btf.data_mut().iter_mut().enumerate() {
            *x = 0.2 + 0.15 * ((i as f32) * 0.013).sin() + 0.05 * ((i % 7) as f32);
        }
        for model in [ColourModel::Rgb, ColourModel::Yuv, ColourModel::Pca, ColourModel::LogLumaChroma] {
            let d = decorrelate(&btf, model).unwrap();
            let params = FactorizeParams {
                method: Method::Global { rank: Rank::Fixed(3) },
                solver: Default::default(),
                seed: 0,
            };
            let f = factorize(&d, &params).unwrap();
            let dfmf = read_dfmf_bytes(&encode_dfmf(&dfmf_parts(&f).unwrap()).unwrap()).unwrap();
            let (mut a, mut b) = (vec![0f32; 3], vec![0f32; 3]);
            let mut worst = 0f32;
            for v in 0..btf.views().len() {
                for l in 0..btf.lights().len() {
                    for (x, y) in [(0, 0), (4, 3), (2, 1)] {
                        f.decode(v, l, x, y, &mut a);
                        dfmf.decode(v, l, x, y, &mut b);
                        for c in 0..3 {
                            worst = worst.max((a[c] - b[c]).abs() / (1.0 + a[c].abs()));
                        }
                    }
                }
            }
            assert!(worst < 4e-3, "{model:?}: worst relative difference {worst}");
        }
    }

    /// An analogy edit of a factorized BTF stays factorized; written as DFMF
    /// and loaded back it decodes as the in-memory edit does (to half
    /// precision for a `Factorized`, exactly for a `Dfmf`).
    #[test]
    fn an_edited_factorization_round_trips_through_dfmf() {
        use crate::analogy::{apply_to_dfmf, apply_to_factorized, CoordMap};
        let b = crate::factorize::tests::synthetic(6, 5, 3, 9);
        let d = decorrelate(&b, ColourModel::Pca).unwrap();
        let params =
            FactorizeParams { method: Method::Global { rank: Rank::Fixed(4) }, solver: Default::default(), seed: 0 };
        let f = factorize(&d, &params).unwrap();
        // a 4 x 3 target whose texels come from scattered source texels
        let coords: Vec<u32> = (0..12).flat_map(|j| [((j * 5) % 6) as u32, ((j * 7) % 5) as u32]).collect();
        let map = CoordMap::new(4, 3, 6, 5, coords);
        let edited = apply_to_factorized(&map, &f).unwrap().unwrap();
        assert_eq!((edited.width, edited.height), (4, 3));
        let back = read_dfmf_bytes(&encode_dfmf(&dfmf_parts(&edited).unwrap()).unwrap()).unwrap();
        let (m, row) = (edited.angular(), 3 * edited.angular());
        let (mut a, mut c) = (vec![0f32; 12 * row], vec![0f32; 12 * row]);
        edited.read_texels(0, 12, &mut a).unwrap();
        back.read_texels(0, 12, &mut c).unwrap();
        for (i, (x, y)) in a.iter().zip(&c).enumerate() {
            assert!((x - y).abs() < 4e-3 * (1.0 + x.abs()), "value {i} (texel {}): {x} vs {y}", i / row);
        }
        // and the edit is the gather: texel j of the edit is texel src(j) of the original
        let mut orig = vec![0f32; row];
        f.read_texels(map.source_index(7), 1, &mut orig).unwrap();
        assert!(orig.iter().zip(&a[7 * row..8 * row]).all(|(x, y)| (x - y).abs() < 1e-5 * (1.0 + x.abs())), "{m}");
        // a Dfmf edit round-trips bit for bit
        let orig = read_dfmf_bytes(&encode_dfmf(&dfmf_parts(&f).unwrap()).unwrap()).unwrap();
        let dedit = apply_to_dfmf(&map, &orig).unwrap();
        let again = read_dfmf_bytes(&encode_dfmf(dedit.parts()).unwrap()).unwrap();
        assert_eq!(again, dedit);
    }
}
