//! Nodes `Render` (a preview of any BTF on a plane or sphere) and
//! `Compare` (reference | result | magnified difference, with the error).

use super::budget;
use super::common::{source, BTF_TYPES};
use crate::render::{compare_images, render, RenderParams};
use crate::Image;
use meso_engine::{Ctx, Metrics, Node, NodeError, ParamError, Port};
use serde::{Deserialize, Serialize};

pub struct Render;

impl Node for Render {
    const KIND: &'static str = "Render";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Preview render of any BTF (dense, compressed, file-backed) on a plane or a sphere";
    const INPUTS: &'static [Port] = &[Port::new("btf", BTF_TYPES, "what to render")];
    const OUTPUTS: &'static [Port] = &[Port::new("image", &["Image"], "linear RGB render")];
    const FILE_BACKED_INPUTS: &'static [&'static str] = &["btf"];
    type Params = RenderParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        p.validate().map_err(|e| ParamError::whole(e.to_string()))?;
        if render_bytes(p).is_none_or(|n| n > MAX_RENDER_BYTES) {
            return Err(ParamError::whole(format!(
                "a {} x {} render is larger than any preview ({} at most)",
                p.width,
                p.height,
                budget::bytes(MAX_RENDER_BYTES)
            )));
        }
        Ok(())
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let what = format!("a {} x {} render", p.width, p.height);
        budget::check(Self::KIND, &what, render_bytes(p), ctx.memory_budget())?;
        let src = source(ctx, "btf")?;
        let img = render(src, p)?;
        if src.storage() == crate::btf::Storage::File && img.data().iter().any(|x| x.is_nan()) {
            // a file-backed source decodes a failed read as NaN
            return Err(NodeError::new(format!("{}: reading the BTF file failed during the render", ctx.node_name())));
        }
        ctx.output("image", img);
        Ok(())
    }
}

/// No preview needs more than this (16 GiB: 32768 x 32768 RGB in f32).
const MAX_RENDER_BYTES: u64 = 16 << 30;

/// The render's RGB f32 pixels.
fn render_bytes(p: &crate::render::RenderParams) -> Option<u64> {
    budget::product(&[p.width as u64, p.height as u64, 3, 4])
}

/// PSNR in dB of an error `rmse` against `peak`: infinite for identical
/// images (`rmse` 0), and `None` (the metric is left out) when the
/// reference is black everywhere (`peak` 0), where no ratio is defined.
pub fn psnr_db(peak: f64, rmse: f64) -> Option<f64> {
    if peak <= 0.0 || !peak.is_finite() || !rmse.is_finite() {
        None
    } else if rmse == 0.0 {
        Some(f64::INFINITY)
    } else {
        Some(20.0 * (peak / rmse).log10())
    }
}

pub struct Compare;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompareParams {
    /// Magnification of the absolute difference panel. Default 10.
    #[serde(default = "ten")]
    pub scale: f32,
}

fn ten() -> f32 {
    10.0
}

impl Node for Compare {
    const KIND: &'static str = "Compare";
    const VERSION: u32 = 2;
    const DOC: &'static str =
        "Side-by-side reference | result | magnified difference of two images, with RMSE and PSNR";
    const INPUTS: &'static [Port] =
        &[Port::new("reference", &["Image"], "the reference"), Port::new("result", &["Image"], "the result")];
    const OUTPUTS: &'static [Port] = &[
        Port::new("image", &["Image"], "the three panels side by side"),
        Port::new(
            "metrics",
            &["Metrics"],
            "rmse, psnr_db (peak = reference maximum; inf for identical images, absent for a black reference)",
        ),
    ];
    type Params = CompareParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        if p.scale.is_finite() && p.scale > 0.0 {
            Ok(())
        } else {
            Err(ParamError::field("scale", format!("must be finite and > 0, got {}", p.scale)))
        }
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let (a, b) = (ctx.input::<Image>("reference")?, ctx.input::<Image>("result")?);
        let need = budget::product(&[3, a.width() as u64, a.height() as u64, a.channels() as u64, 4]);
        let what = format!("the {} x {} panels", a.width() as u64 * 3, a.height());
        budget::check(Self::KIND, &what, need, ctx.memory_budget())?;
        let panels = compare_images(a, b, p.scale)?;
        let mut m = Metrics::new();
        let n = a.data().len().max(1) as f64;
        let se: f64 = a.data().iter().zip(b.data()).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum();
        let rmse = (se / n).sqrt();
        m.set("rmse", rmse);
        if let Some(psnr) = psnr_db(a.range().1 as f64, rmse) {
            m.set("psnr_db", psnr);
        }
        ctx.output("image", panels);
        ctx.output("metrics", m);
        Ok(())
    }
}
