//! Nodes `LoadBtf`, `LoadDfmf` and `SaveBtf`: BTF containers and image
//! archives in and out (the formats themselves live in `crate::formats`).

use super::common::BTF_TYPES;
use crate::factorize::Factorized;
use crate::formats::{
    encode_bdif, encode_dfmf, read_angle_archive, read_bdif, read_dfmf, read_image_stack, ArchiveOptions, BtfMeta,
    ColorModel, DfmfChannel, DfmfParts, Factors, Scalar,
};
use crate::Btf;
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
    const VERSION: u32 = 1;
    const DOC: &'static str = "Load a dense BTF: Bonn BDIF .btf, UBO2003/ATRIUM .zip, or an image-stack manifest .ron";
    const INPUTS: &'static [Port] = &[];
    const OUTPUTS: &'static [Port] = &[Port::new("btf", &["Btf"], "the dense BTF")];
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
            "btf" => read_bdif(&path, ctx.memory_budget())?.0,
            "zip" => read_angle_archive(&path, &opts)?,
            _ => read_image_stack(&path, &opts)?,
        };
        ctx.output("btf", btf);
        Ok(())
    }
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
    const VERSION: u32 = 1;
    const DOC: &'static str = "Save a BTF as a Bonn .btf: dense as BDIF, a global factorization as DFMF";
    const INPUTS: &'static [Port] = &[Port::new("btf", BTF_TYPES, "what to save")];
    const OUTPUTS: &'static [Port] = &[Port::new("metrics", &["Metrics"], "bytes written")];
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
        let v = ctx.value("btf").ok_or_else(|| NodeError::new("input `btf` is not connected"))?.clone();
        let any = v.as_any();
        let bytes = if let Some(b) = any.downcast_ref::<Btf>() {
            let written = encode_bdif(b, &BtfMeta::rgb())?;
            ctx.write_file(&p.path, &written)?;
            written.len()
        } else if let Some(f) = any.downcast_ref::<Factorized>() {
            let parts = dfmf_parts(f).ok_or_else(|| {
                NodeError::new("only a global factorization can be saved as DFMF; save a dense BTF or choose Global")
            })?;
            let written = encode_dfmf(&parts)?;
            ctx.write_file(&p.path, &written)?;
            written.len()
        } else {
            return Err(NodeError::new(format!("cannot save a {} to `{}`", v.type_name(), p.path.display())));
        };
        let mut m = Metrics::new();
        m.set("bytes", bytes as f64);
        ctx.output("metrics", m);
        Ok(())
    }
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
    use crate::{BtfSource, Sampling};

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
}
