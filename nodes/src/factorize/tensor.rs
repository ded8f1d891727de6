//! Tensor arrangements of a BTF channel for Tucker factorization
//! (dissertation §4.4.3): the mean reflectance function is removed, then
//! the channel is the 3-mode TensorTexture tensor (texels, views, lights) or
//! the 4-mode tensor (image rows, image columns, views, lights). Both are
//! the channel matrix's memory read with another shape, no copy of order.

use super::{ChannelTucker, FactorizeError};
use crate::linalg::tucker::tucker_als;
use crate::Btf;
use rayon::prelude::*;

/// How a channel is arranged as a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Arrangement {
    /// (texels, views, lights): Vasilescu and Terzopoulos' TensorTextures.
    Texels,
    /// (image rows, image columns, views, lights), as Wang et al.
    Image,
}

impl Arrangement {
    pub fn dims(self, btf: &Btf) -> Vec<usize> {
        match self {
            Arrangement::Texels => vec![btf.texels(), btf.views().len(), btf.lights().len()],
            Arrangement::Image => vec![btf.height(), btf.width(), btf.views().len(), btf.lights().len()],
        }
    }
}

/// Convergence tolerance of the ALS sweeps (relative change of the fit).
pub const TUCKER_TOL: f64 = 1e-6;

pub(crate) fn factor_tucker(
    btf: &Btf,
    c: usize,
    arrangement: Arrangement,
    ranks: &[usize],
    iterations: usize,
    seed: u64,
) -> Result<ChannelTucker, FactorizeError> {
    let dims = arrangement.dims(btf);
    if ranks.len() != dims.len() {
        return Err(FactorizeError::Param {
            name: "ranks",
            value: format!("{ranks:?}"),
            reason: "needs one rank per mode (3 for Texels, 4 for Image)",
        });
    }
    if ranks.contains(&0) {
        return Err(FactorizeError::Param {
            name: "ranks",
            value: format!("{ranks:?}"),
            reason: "ranks must be at least 1",
        });
    }
    let (n, m) = (btf.texels(), btf.angular());
    let a = btf.channel(c);
    let mean: Vec<f64> = (0..m).map(|r| (0..n).map(|j| a[j * m + r] as f64).sum::<f64>() / n as f64).collect();
    let mut x = a.to_vec();
    x.par_chunks_mut(m).for_each(|row| {
        for (v, mu) in row.iter_mut().zip(&mean) {
            *v = (*v as f64 - mu) as f32;
        }
    });
    let t = tucker_als(&x, &dims, ranks, iterations, TUCKER_TOL, seed)?;
    let scale = t.core.iter().fold(0f32, |a, v| a.max(v.abs()));
    let inv = if scale > 0.0 { 1.0 / scale } else { 0.0 };
    Ok(ChannelTucker {
        dims: t.dims,
        ranks: t.ranks,
        scale,
        core: t.core.iter().map(|v| super::to_half(v * inv)).collect(),
        factors: t.factors.iter().map(|f| f.data.iter().map(|v| super::to_half(*v)).collect()).collect(),
        mean: mean.iter().map(|v| *v as f32).collect(),
    })
}
