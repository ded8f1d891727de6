//! The [`SourceIndex`] as an engine value (type `AnalogySource`): the node
//! `AnalogySource` caches it, so an edit of the target feature re-runs only
//! the synthesis. The disk encoding holds the appearance projection, the
//! pyramids and the k-coherence sets; the kd-trees are rebuilt on decoding
//! (deterministic, a small part of the precomputation). The decoder checks
//! every size and index, so a corrupt entry is an error, never a panic.

use super::appearance::{AppearanceParams, AppearanceProjection};
use super::kdtree::KdTree;
use super::pca::Pca;
use super::synthesis::{SourceIndex, SourceParams};
use crate::image::Image;
use meso_engine::codec::{Reader, Writer};
use meso_engine::{CodecError, Data, Value};
use std::any::Any;
use std::sync::Arc;

const NAME: &str = "AnalogySource";
const FORMAT: u32 = 1;

fn f64s(w: &mut Writer, v: &[f64]) {
    w.u64(v.len() as u64);
    for &x in v {
        w.f64(x);
    }
}

fn read_f64s(r: &mut Reader) -> Result<Vec<f64>, CodecError> {
    let n = r.len(8)?;
    (0..n).map(|_| r.f64()).collect()
}

fn image(w: &mut Writer, img: &Image) {
    let mut bytes = Vec::new();
    img.encode(&mut bytes);
    w.bytes(&bytes);
}

fn read_image(r: &mut Reader) -> Result<Image, CodecError> {
    let v = Image::decode_value(r.bytes()?)?;
    Ok(v.as_any().downcast_ref::<Image>().expect("Image decoder gives an Image").clone())
}

fn bad(reason: &str) -> CodecError {
    CodecError::new(NAME, reason)
}

impl Data for SourceIndex {
    fn type_name(&self) -> &'static str {
        NAME
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let mut w = Writer::new(out);
        w.u32(FORMAT);
        let p = &self.params;
        for v in [p.space.radius, p.space.components, p.space.max_samples] {
            w.u64(v as u64);
        }
        w.u8(p.space.gaussian as u8);
        w.u64(p.space.seed);
        for v in [p.max_levels, p.min_level_size, p.k_coherence, p.coherence_leaves, self.width, self.height] {
            w.u64(v as u64);
        }
        let f = &self.feature;
        w.u64(f.radius as u64);
        w.u64(f.channels as u64);
        f64s(&mut w, &f.weights);
        w.u64(f.pca.dim as u64);
        f64s(&mut w, &f.pca.mean);
        f64s(&mut w, &f.pca.basis);
        f64s(&mut w, &f.pca.variances);
        w.f64(f.scale);
        w.u64(self.a.len() as u64);
        for ((a, ap), kcoh) in self.a.iter().zip(&self.ap).zip(&self.kcoh) {
            image(&mut w, a);
            image(&mut w, ap);
            w.u32s(kcoh);
        }
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

impl SourceIndex {
    /// Decoder registered with the engine for the disk cache.
    pub fn decode_value(bytes: &[u8]) -> Result<Value, CodecError> {
        let mut r = Reader::new(bytes, NAME);
        if r.u32()? != FORMAT {
            return Err(bad("unknown format"));
        }
        let (radius, components, max_samples) = (r.u64()? as usize, r.u64()? as usize, r.u64()? as usize);
        let gaussian = r.u8()? != 0;
        let seed = r.u64()?;
        let space = AppearanceParams { radius, components, gaussian, max_samples, seed };
        let mut next = || r.u64().map(|v| v as usize);
        let (max_levels, min_level_size, k_coherence, coherence_leaves) = (next()?, next()?, next()?, next()?);
        let (width, height) = (next()?, next()?);
        let params = SourceParams { space, max_levels, min_level_size, k_coherence, coherence_leaves };
        params.validate().map_err(|e| bad(&e.to_string()))?;
        let (fr, fc) = (r.u64()? as usize, r.u64()? as usize);
        let weights = read_f64s(&mut r)?;
        let dim = r.u64()? as usize;
        let (mean, basis, variances) = (read_f64s(&mut r)?, read_f64s(&mut r)?, read_f64s(&mut r)?);
        let scale = r.f64()?;
        let k = variances.len();
        if weights.len() != (2 * fr + 1).pow(2) || dim != weights.len() * fc || mean.len() != dim {
            return Err(bad("appearance projection sizes do not match"));
        }
        if k == 0 || basis.len() != k * dim {
            return Err(bad("appearance basis size does not match"));
        }
        let pca = Pca { dim, mean, basis, variances };
        let feature = AppearanceProjection { radius: fr, channels: fc, weights, pca, scale };
        let levels = r.len(1)?;
        if levels == 0 || levels > 12 {
            return Err(bad("level count out of range"));
        }
        let (mut a, mut ap, mut kcoh) = (Vec::new(), Vec::new(), Vec::new());
        let (mut lw, mut lh) = (width, height);
        for _ in 0..levels {
            let (ai, api, kc) = (read_image(&mut r)?, read_image(&mut r)?, r.u32s()?);
            let n = lw * lh;
            if (ai.width(), ai.height(), ai.channels()) != (lw, lh, k) || (api.width(), api.height()) != (lw, lh) {
                return Err(bad("pyramid level sizes do not match"));
            }
            if api.channels() == 0 || kc.len() != n * k_coherence || kc.iter().any(|&j| j as usize >= n) {
                return Err(bad("k-coherence sets do not match the level"));
            }
            a.push(ai);
            ap.push(api);
            kcoh.push(kc);
            (lw, lh) = (lw.div_ceil(2), lh.div_ceil(2));
        }
        r.finish()?;
        let trees = a.iter().map(|img| KdTree::build(img.data(), img.channels())).collect();
        Ok(Arc::new(SourceIndex { params, width, height, feature, a, ap, trees, kcoh }))
    }
}
