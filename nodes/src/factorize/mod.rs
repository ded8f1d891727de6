//! BTF compression by matrix and tensor factorization (dissertation ch. 4).
//! Every method works per decorrelated channel on the mean-centred matrix
//! B = texels x (view, light):
//!
//! * global truncated SVD, the rank given directly or by a storage budget
//!   split greedily over channels by the largest singular values (§4.4.1);
//! * block-wise SVD with per-block rank rb over regular or clustered row
//!   (spatial) and column (angular) partitions, or both (§4.4.2);
//! * Tucker/HOSVD-ALS on the 3-mode (texels, views, lights) or 4-mode
//!   (image rows, image columns, views, lights) tensor (§4.4.3);
//! * a streaming global method for BTFs that do not fit in memory, and the
//!   global method of an already factorized BTF on its factors ([`refactor_low_rank`]).
//!
//! The result is a [`Factorized`] whose factors are half floats, and
//! [`evaluate`] measures it as the dissertation does (RMSE per reflectance
//! function, compression ratio against raw half floats, decode cost).

mod factorized;
mod metrics;
mod source;
pub mod stream;
mod tensor;

pub use factorized::{local_indices, to_half, Block, ChannelBlocks, ChannelTucker, DfmfChannel, Factorized, Repr};
pub use metrics::{dense_errors, evaluate, evaluate_source, rmse, EvalOptions};
pub use source::{centred_svd, refactor_low_rank, source_squares, Product};
pub use tensor::{Arrangement, TUCKER_TOL};

use crate::decorrelate::{ColourTransform, Decorrelated};
use crate::linalg::cluster::{kmeans, local_pca};
use crate::linalg::{truncated_svd, LinalgError, RowMat, Solver};
use crate::rng::Rng;
use crate::{Btf, BtfError};
use rayon::prelude::*;

/// What `factorize` does.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FactorizeParams {
    pub method: Method,
    /// Truncated SVD algorithm of the global and block methods.
    #[serde(default)]
    pub solver: Solver,
    /// Seed of every random choice (range finder, k-means seeding).
    #[serde(default)]
    pub seed: u64,
}

/// How the rank of the global method is chosen.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Rank {
    /// The same number of components in every channel (plus the mean).
    Fixed(usize),
    /// At most this many stored bytes; components go to the channels with
    /// the largest singular values first (dissertation §4.4.1).
    Budget { bytes: u64 },
}

/// A partition of matrix rows (texels) or columns (view-light pairs).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Partition {
    /// One block.
    Whole,
    /// `count` contiguous ranges of equal size (texel order: bands of image
    /// rows; column order v L + l: groups of views).
    Regular { count: usize },
    /// k-means (L2) on the row or column vectors.
    KMeans { clusters: usize, iterations: usize },
    /// Local PCA (Kambhatla-Leen) with the block rank as subspace rank.
    LocalPca { clusters: usize, iterations: usize },
}

/// The factorization method.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Method {
    Global {
        rank: Rank,
    },
    /// Block-wise SVD; both partitions clustered is co-clustering by
    /// independent row and column clusterings (their product partition).
    Blocks {
        rows: Partition,
        cols: Partition,
        rank: usize,
    },
    /// Tucker-ALS with one rank per mode: 3 for `Texels`, 4 for `Image`
    /// (the last two are the view and light ranks; unequal ones are the
    /// dissertation's 'strategic' choice). At most `iterations` ALS sweeps.
    Tucker {
        arrangement: Arrangement,
        ranks: Vec<usize>,
        iterations: usize,
    },
}

/// Problems factorizing a BTF.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FactorizeError {
    #[error(transparent)]
    Btf(#[from] BtfError),
    #[error(transparent)]
    Linalg(#[from] LinalgError),
    #[error(transparent)]
    Decorrelate(#[from] crate::decorrelate::DecorrelateError),
    #[error("invalid parameter `{name}` = {value}: {reason}")]
    Param { name: &'static str, value: String, reason: &'static str },
    #[error("a storage budget of {budget} bytes is below the {minimum} bytes the channel means alone need")]
    BudgetTooSmall { budget: u64, minimum: u64 },
    #[error("the {what} needs {needed} bytes of memory, over the limit of {limit}")]
    Memory { what: &'static str, needed: u64, limit: u64 },
    #[error("reading rows {start}..{end} of channel {channel}: {reason}")]
    Source { channel: usize, start: usize, end: usize, reason: String },
}

fn param(name: &'static str, value: impl std::fmt::Debug, reason: &'static str) -> FactorizeError {
    FactorizeError::Param { name, value: format!("{value:?}"), reason }
}

/// Factorizes a decorrelated BTF; decoding applies `d.transform`'s inverse.
pub fn factorize(d: &Decorrelated, params: &FactorizeParams) -> Result<Factorized, FactorizeError> {
    factorize_btf(&d.btf, &d.transform, params)
}

/// Factorizes the channels of `btf` (already in the space of `transform`).
/// Refuses NaN/Inf samples, naming the first one.
pub fn factorize_btf(
    btf: &Btf,
    transform: &ColourTransform,
    params: &FactorizeParams,
) -> Result<Factorized, FactorizeError> {
    btf.check_finite()?;
    assert_eq!(transform.channels, btf.channels(), "transform and BTF channel counts");
    let (n, m) = (btf.texels(), btf.angular());
    let channel = |c: usize| RowMat::from_data(n, m, btf.channel(c).to_vec());
    let seed = params.seed;
    let (repr, method) = match &params.method {
        Method::Global { rank } => {
            let ranks = match rank {
                Rank::Fixed(k) => vec![*k; btf.channels()],
                Rank::Budget { bytes } => budget_ranks(btf, *bytes, params.solver, seed)?,
            };
            let chans = (0..btf.channels())
                .map(|c| {
                    factor_blocks(
                        &channel(c),
                        &Partition::Whole,
                        &Partition::Whole,
                        ranks[c],
                        params.solver,
                        Rng::stream(seed, c as u64).next_u64(),
                    )
                })
                .collect::<Result<Vec<_>, _>>()?;
            (Repr::Blocks(chans), format!("global ranks={ranks:?}"))
        }
        Method::Blocks { rows, cols, rank } => {
            check_partition("rows", rows)?;
            check_partition("cols", cols)?;
            let chans = (0..btf.channels())
                .map(|c| {
                    factor_blocks(&channel(c), rows, cols, *rank, params.solver, Rng::stream(seed, c as u64).next_u64())
                })
                .collect::<Result<Vec<_>, _>>()?;
            (Repr::Blocks(chans), format!("blocks rows={rows:?} cols={cols:?} rb={rank}"))
        }
        Method::Tucker { arrangement, ranks, iterations } => {
            let chans = (0..btf.channels())
                .map(|c| {
                    tensor::factor_tucker(
                        btf,
                        c,
                        *arrangement,
                        ranks,
                        *iterations,
                        Rng::stream(seed, c as u64).next_u64(),
                    )
                })
                .collect::<Result<Vec<_>, _>>()?;
            (Repr::Tucker(chans), format!("tucker {arrangement:?} ranks={ranks:?}"))
        }
    };
    Ok(Factorized {
        width: btf.width(),
        height: btf.height(),
        views: btf.views().clone(),
        lights: btf.lights().clone(),
        transform: transform.clone(),
        method,
        repr,
    })
}

/// A global factorization assembled from per-channel truncated SVDs of the
/// centred channel matrices and their column means (e.g. computed elsewhere).
pub fn global_from_svd(
    width: usize,
    height: usize,
    views: crate::Sampling,
    lights: crate::Sampling,
    transform: ColourTransform,
    channels: &[(crate::linalg::Truncated, Vec<f64>)],
) -> Factorized {
    let (n, m) = (width * height, views.len() * lights.len());
    let chans = channels.iter().map(|(t, mean)| ChannelBlocks::whole(block_from_svd(n, m, t, mean))).collect();
    Factorized { width, height, views, lights, transform, method: "global".into(), repr: Repr::Blocks(chans) }
}

fn check_partition(name: &'static str, p: &Partition) -> Result<(), FactorizeError> {
    let k = match p {
        Partition::Whole => 1,
        Partition::Regular { count } => *count,
        Partition::KMeans { clusters, .. } | Partition::LocalPca { clusters, .. } => *clusters,
    };
    if k == 0 {
        return Err(param(name, p, "needs at least one block"));
    }
    if k > 65535 {
        return Err(param(name, p, "at most 65535 blocks (labels are stored as u16)"));
    }
    Ok(())
}

/// Bytes one global component of a channel costs: a half per texel and per column, an f32 scale.
fn component_bytes(n: usize, m: usize) -> u64 {
    ((n + m) * 2 + 4) as u64
}

/// Per-channel ranks for a storage budget: every channel stores its mean
/// component, then components are added in order of decreasing singular
/// value over all channels (ties: lower channel first) while they fit.
pub fn budget_ranks(btf: &Btf, bytes: u64, solver: Solver, seed: u64) -> Result<Vec<usize>, FactorizeError> {
    let (n, m, ch) = (btf.texels(), btf.angular(), btf.channels());
    let cost = component_bytes(n, m);
    let fixed = ch as u64 * cost + 4 * 12 + 8;
    if bytes < fixed {
        return Err(FactorizeError::BudgetTooSmall { budget: bytes, minimum: fixed });
    }
    let total = ((bytes - fixed) / cost) as usize;
    let kmax = total.min(n.min(m));
    let mut sv: Vec<(f64, usize)> = Vec::new();
    for c in 0..ch {
        let a = centred(&RowMat::from_data(n, m, btf.channel(c).to_vec())).0;
        let t = truncated_svd(&a, kmax, solver, Rng::stream(seed, c as u64).next_u64())?;
        sv.extend(t.s.iter().map(|&s| (s, c)));
    }
    sv.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    let mut ranks = vec![0; ch];
    for &(_, c) in sv.iter().take(total) {
        ranks[c] += 1;
    }
    Ok(ranks)
}

/// Subtracts the column means (the mean reflectance over the rows).
fn centred(a: &RowMat) -> (RowMat, Vec<f64>) {
    let mut mean = vec![0f64; a.cols];
    for i in 0..a.rows {
        for (s, x) in mean.iter_mut().zip(a.row(i)) {
            *s += *x as f64;
        }
    }
    let inv = 1.0 / a.rows.max(1) as f64;
    mean.iter_mut().for_each(|x| *x *= inv);
    let mut c = a.clone();
    c.data.par_chunks_mut(a.cols.max(1)).for_each(|row| {
        for (x, mu) in row.iter_mut().zip(&mean) {
            *x = (*x as f64 - mu) as f32;
        }
    });
    (c, mean)
}

fn labels_for(a: &RowMat, p: &Partition, rank: usize, seed: u64) -> Result<(Vec<u32>, usize), FactorizeError> {
    let n = a.rows;
    Ok(match p {
        Partition::Whole => (vec![0; n], 1),
        Partition::Regular { count } => {
            let k = (*count).clamp(1, n.max(1));
            ((0..n).map(|j| (j * k / n) as u32).collect(), k)
        }
        Partition::KMeans { clusters, iterations } => {
            let cl = kmeans(a, *clusters, *iterations, seed);
            (cl.labels, cl.clusters)
        }
        Partition::LocalPca { clusters, iterations } => {
            let cl = local_pca(a, *clusters, rank, *iterations, seed)?;
            (cl.labels, cl.clusters)
        }
    })
}

fn transpose(a: &RowMat) -> RowMat {
    let mut t = RowMat::zeros(a.cols, a.rows);
    for i in 0..a.rows {
        for j in 0..a.cols {
            t.data[j * a.rows + i] = a.data[i * a.cols + j];
        }
    }
    t
}

/// Block-wise factorization of one channel matrix: partitions, then per
/// block the column mean plus a rank-`rank` truncated SVD of the centred
/// block, the mean stored as one more component (spatial factor 1).
fn factor_blocks(
    a: &RowMat,
    rows: &Partition,
    cols: &Partition,
    rank: usize,
    solver: Solver,
    seed: u64,
) -> Result<ChannelBlocks, FactorizeError> {
    let (row_label, rc) = labels_for(a, rows, rank, seed)?;
    let (col_label, cc) = if matches!(cols, Partition::Whole | Partition::Regular { .. }) {
        labels_for(&RowMat::zeros(a.cols, 0), cols, rank, seed ^ 1)?
    } else {
        labels_for(&transpose(a), cols, rank, seed ^ 1)?
    };
    let mut rmem = vec![Vec::new(); rc];
    for (j, &l) in row_label.iter().enumerate() {
        rmem[l as usize].push(j);
    }
    let mut cmem = vec![Vec::new(); cc];
    for (r, &l) in col_label.iter().enumerate() {
        cmem[l as usize].push(r);
    }
    let blocks = (0..rc * cc)
        .into_par_iter()
        .map(|ab| {
            let (ri, ci) = (&rmem[ab / cc], &cmem[ab % cc]);
            let mut sub = RowMat::zeros(ri.len(), ci.len());
            for (o, &j) in ri.iter().enumerate() {
                let row = a.row(j);
                for (p, &r) in ci.iter().enumerate() {
                    sub.data[o * ci.len() + p] = row[r];
                }
            }
            factor_block(&sub, rank, solver, Rng::stream(seed, ab as u64).next_u64())
        })
        .collect::<Result<Vec<_>, _>>()?;
    let row_local = local_indices(&row_label, rc);
    let col_local = local_indices(&col_label, cc);
    Ok(ChannelBlocks { row_clusters: rc, col_clusters: cc, row_label, row_local, col_label, col_local, blocks })
}

/// Mean plus rank-`rank` SVD of one block; components are `[svd..., mean]`.
pub(crate) fn factor_block(sub: &RowMat, rank: usize, solver: Solver, seed: u64) -> Result<Block, FactorizeError> {
    let (c, mean) = centred(sub);
    let t = truncated_svd(&c, rank, solver, seed)?;
    Ok(block_from_svd(sub.rows, sub.cols, &t, &mean))
}

pub(crate) fn block_from_svd(rows: usize, cols: usize, t: &crate::linalg::Truncated, mean: &[f64]) -> Block {
    let k = t.rank() + 1;
    let mut sp = vec![0f64; rows * k];
    let mut an = vec![0f64; cols * k];
    for i in 0..rows {
        for q in 0..t.rank() {
            sp[i * k + q] = t.u.row(i)[q] as f64 * t.s[q];
        }
        sp[i * k + k - 1] = 1.0;
    }
    for j in 0..cols {
        for q in 0..t.rank() {
            an[j * k + q] = t.w.row(j)[q] as f64;
        }
        an[j * k + k - 1] = mean[j];
    }
    Block::from_factors(rows, cols, k, &sp, &an)
}

#[cfg(test)]
pub(crate) mod tests;
