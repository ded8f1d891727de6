//! The shared compressed material database of dissertation §9.1, for many
//! related BTFs: (1) per material a global SVD of its texels x (channels,
//! view, light) matrix keeps `eigen` eigen-images; (2) a joint basis of all
//! materials' eigen-spaces gives every texel of every material coordinates
//! in one space, where an inter-material spatial clustering (k-means) forms
//! `clusters` clusters; (3) the original rows of each cluster are factorized
//! as mean plus `rank` principal components. Texels of different materials
//! with similar reflectance share a cluster basis, which is what saves
//! storage over compressing each material alone ([`StorageReport`]).
//! Interpolation decodes each looked-up texel from this one database.
//!
//! Values are stored as f32 (4 bytes), labels as u32; both the shared
//! database and the per-material baseline are counted the same way.

use super::blend::check_compatible;
use super::InterpolateError;
use crate::linalg::cluster::{fit_subspace, kmeans_once, members, Clustering};
use crate::linalg::{mul, truncated_svd, RowMat, Solver};
use crate::rng::Rng;
use crate::values::{get_sampling, put_sampling};
use crate::BtfSource;
use crate::Sampling;
use meso_engine::codec::{Reader, Writer};
use meso_engine::{CodecError, Data, Value};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::any::Any;
use std::sync::Arc;

/// How the database is built. Defaults follow §9.1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DbParams {
    /// Eigen-images kept per material and in the joint basis. Default 150; `1..`.
    pub eigen: usize,
    /// Clusters over all texels of all materials. Default 250; `1..=65536`.
    pub clusters: usize,
    /// Principal components per cluster (besides its mean). Default 8; `0..`.
    pub rank: usize,
    /// Lloyd iterations of the k-means. Default 20.
    pub iterations: usize,
    /// Seed of the k-means seeding and randomized SVDs. Default 0.
    pub seed: u64,
}

impl Default for DbParams {
    fn default() -> Self {
        Self { eigen: 150, clusters: 250, rank: 8, iterations: 20, seed: 0 }
    }
}

impl DbParams {
    pub fn validate(&self) -> Result<(), InterpolateError> {
        let bad = |name, value: usize, range| Err(InterpolateError::Param { name, value: value as f64, range });
        if self.eigen == 0 {
            return bad("eigen", self.eigen, "1..");
        }
        if !(1..=65536).contains(&self.clusters) {
            return bad("clusters", self.clusters, "1..=65536");
        }
        Ok(())
    }
}

/// One cluster: `row = mean + basis c` with `basis` dim x rank (row-major).
#[derive(Clone, Debug, PartialEq)]
struct Cluster {
    rank: usize,
    mean: Vec<f32>,
    basis: Vec<f32>,
}

/// The database: per texel of every material a cluster label and `stride`
/// coefficients (zero beyond the cluster's rank). Implements [`Data`] ("MaterialDb").
#[derive(Clone, Debug, PartialEq)]
pub struct MaterialDb {
    sizes: Vec<(usize, usize)>,
    channels: usize,
    views: Sampling,
    lights: Sampling,
    /// `channels * views * lights`.
    dim: usize,
    stride: usize,
    clusters: Vec<Cluster>,
    /// Index of each material's first texel.
    offsets: Vec<usize>,
    labels: Vec<u32>,
    coeffs: Vec<f32>,
}

/// One material of a database, as a [`BtfSource`].
#[derive(Clone, Copy)]
pub struct DbMaterial<'a> {
    db: &'a MaterialDb,
    index: usize,
}

/// Storage and accuracy of the shared database against compressing every
/// material alone with the same parameters (the sum of per-material compression).
#[derive(Clone, Debug, PartialEq)]
pub struct StorageReport {
    pub materials: usize,
    pub texels: usize,
    pub shared_bytes: u64,
    pub separate_bytes: u64,
    /// Uncompressed f32 size of all materials.
    pub raw_bytes: u64,
    /// RMSE over all samples of all materials.
    pub shared_rmse: f64,
    pub separate_rmse: f64,
}

impl StorageReport {
    /// `shared_bytes / separate_bytes`.
    pub fn ratio(&self) -> f64 {
        self.shared_bytes as f64 / self.separate_bytes.max(1) as f64
    }
}

/// The texel rows of a material, row-major texels x dim.
fn rows_of(m: &dyn BtfSource, dim: usize) -> RowMat {
    let n = m.width() * m.height();
    let mut a = RowMat::zeros(n, dim);
    a.data.par_chunks_mut(dim).enumerate().for_each(|(j, r)| texel(m, j, r));
    a
}

fn column_mean(a: &RowMat) -> Vec<f64> {
    let mut mean = vec![0f64; a.cols];
    for i in 0..a.rows {
        mean.iter_mut().zip(a.row(i)).for_each(|(m, x)| *m += *x as f64);
    }
    mean.iter_mut().for_each(|m| *m /= a.rows.max(1) as f64);
    mean
}

impl MaterialDb {
    /// Builds the database from `materials` (same channels and samplings;
    /// sizes may differ). Refuses non-finite samples.
    pub fn build(materials: &[&dyn BtfSource], p: &DbParams) -> Result<Self, InterpolateError> {
        p.validate()?;
        check_compatible(materials)?;
        let first = materials[0];
        let dim = first.channels() * first.views().len() * first.lights().len();
        let all: Vec<RowMat> = materials.iter().map(|m| rows_of(*m, dim)).collect();
        for (index, a) in all.iter().enumerate() {
            if let Some(i) = a.data.iter().position(|v| !v.is_finite()) {
                return Err(InterpolateError::Db(format!(
                    "material {index} has a non-finite sample at texel {}, value {}",
                    i / dim,
                    i % dim
                )));
            }
        }
        let db_err = |e: crate::linalg::LinalgError| InterpolateError::Db(e.to_string());
        // (1) per-material SVD of the mean-centred rows: mean_m + W_m c.
        let mut parts = Vec::new();
        for (mi, a) in all.iter().enumerate() {
            let mean = column_mean(a);
            let mut c = a.clone();
            c.data.par_chunks_mut(dim).for_each(|r| r.iter_mut().zip(&mean).for_each(|(x, m)| *x -= *m as f32));
            let t =
                truncated_svd(&c, p.eigen, Solver::Auto, Rng::stream(p.seed, mi as u64).next_u64()).map_err(db_err)?;
            parts.push((mean, c, t));
        }
        // (2) joint basis Q of all eigen-spaces (rows s_t w_t^T and the means),
        // texel coordinates Q^T x, and the inter-material clustering on them.
        let mut stack = Vec::new();
        for (mean, _, t) in &parts {
            stack.extend(mean.iter().map(|&m| m as f32));
            for k in 0..t.rank() {
                stack.extend((0..dim).map(|j| (t.s[k] * t.w.row(j)[k] as f64) as f32));
            }
        }
        let stack = RowMat::from_data(stack.len() / dim, dim, stack);
        let q = truncated_svd(&stack, p.eigen, Solver::Auto, p.seed).map_err(db_err)?.w;
        let mut coords = Vec::new();
        for (mean, c, _) in &parts {
            let z = mul(c, q.view());
            let qm: Vec<f64> = (0..q.cols).map(|k| (0..dim).map(|j| q.row(j)[k] as f64 * mean[j]).sum()).collect();
            for i in 0..z.rows {
                coords.extend(z.row(i).iter().zip(&qm).map(|(a, b)| (*a as f64 + b) as f32));
            }
        }
        let offsets: Vec<usize> = all
            .iter()
            .scan(0, |acc, a| {
                let o = *acc;
                *acc += a.rows;
                Some(o)
            })
            .collect();
        let total = offsets.last().unwrap() + all.last().unwrap().rows;
        let z = RowMat::from_data(total, q.cols, coords);
        let cl: Clustering = kmeans_once(&z, p.clusters, p.iterations, p.seed);
        drop(z);
        // (3) per-cluster factorization of the original rows.
        let mut x = RowMat::zeros(total, dim);
        for (a, &o) in all.iter().zip(&offsets) {
            x.data[o * dim..(o + a.rows) * dim].copy_from_slice(&a.data);
        }
        drop(all);
        let groups = members(&cl);
        let fitted: Vec<_> = groups
            .par_iter()
            .enumerate()
            .map(|(k, rows)| fit_subspace(&x, rows, p.rank, Rng::stream(p.seed ^ 0x5eed, k as u64).next_u64()))
            .collect::<Result<_, _>>()
            .map_err(db_err)?;
        let stride = p.rank;
        let mut coeffs = vec![0f32; total * stride];
        let mut clusters = Vec::with_capacity(fitted.len());
        for (rows, s) in groups.iter().zip(fitted) {
            let r = s.basis.cols;
            for &i in rows {
                let xi = x.row(i);
                for t in 0..r {
                    let v: f64 = (0..dim).map(|j| (xi[j] - s.mean[j]) as f64 * s.basis.row(j)[t] as f64).sum();
                    coeffs[i * stride + t] = v as f32;
                }
            }
            clusters.push(Cluster { rank: r, mean: s.mean, basis: s.basis.data });
        }
        Ok(MaterialDb {
            sizes: materials.iter().map(|m| (m.width(), m.height())).collect(),
            channels: first.channels(),
            views: first.views().clone(),
            lights: first.lights().clone(),
            dim,
            stride,
            clusters,
            offsets,
            labels: cl.labels,
            coeffs,
        })
    }

    pub fn materials(&self) -> usize {
        self.sizes.len()
    }
    pub fn clusters(&self) -> usize {
        self.clusters.len()
    }
    pub fn texels(&self) -> usize {
        self.labels.len()
    }

    /// Material `index` as a reflectance source.
    pub fn material(&self, index: usize) -> Result<DbMaterial<'_>, InterpolateError> {
        if index >= self.materials() {
            return Err(InterpolateError::NoMaterial { index, count: self.materials() });
        }
        Ok(DbMaterial { db: self, index })
    }

    /// Bytes of stored data: cluster means and bases, per-texel coefficients
    /// (f32) and labels (u32).
    pub fn stored_bytes(&self) -> u64 {
        let bases: usize = self.clusters.iter().map(|c| (1 + c.rank) * self.dim).sum();
        4 * (bases + self.coeffs.len() + self.labels.len()) as u64
    }

    fn decode(&self, g: usize, out: &mut [f32]) {
        let c = &self.clusters[self.labels[g] as usize];
        let co = &self.coeffs[g * self.stride..][..c.rank];
        for (j, o) in out.iter_mut().enumerate().take(self.dim) {
            let b = &c.basis[j * c.rank..][..c.rank];
            let mut acc = c.mean[j];
            for t in 0..c.rank {
                acc += b[t] * co[t];
            }
            *o = acc;
        }
    }

    /// Builds the shared database and, for comparison, one database per
    /// material with the same parameters; reports storage and RMSE of both.
    pub fn build_with_report(
        materials: &[&dyn BtfSource],
        p: &DbParams,
    ) -> Result<(Self, StorageReport), InterpolateError> {
        let shared = Self::build(materials, p)?;
        let (mut separate_bytes, mut separate_se) = (0u64, 0f64);
        for m in materials {
            let alone = Self::build(&[*m], p)?;
            separate_bytes += alone.stored_bytes();
            separate_se += squared_error(&alone.material(0)?, *m);
        }
        let mut shared_se = 0.0;
        for (i, m) in materials.iter().enumerate() {
            shared_se += squared_error(&shared.material(i)?, *m);
        }
        let samples = (shared.texels() * shared.dim) as f64;
        let report = StorageReport {
            materials: materials.len(),
            texels: shared.texels(),
            shared_bytes: shared.stored_bytes(),
            separate_bytes,
            raw_bytes: 4 * (shared.texels() * shared.dim) as u64,
            shared_rmse: (shared_se / samples).sqrt(),
            separate_rmse: (separate_se / samples).sqrt(),
        };
        Ok((shared, report))
    }
}

/// Sum of squared differences of two sources of one shape (f64, texel order).
fn squared_error(a: &dyn BtfSource, b: &dyn BtfSource) -> f64 {
    let n = a.width() * a.height();
    let dim = a.channels() * a.views().len() * a.lights().len();
    (0..n)
        .into_par_iter()
        .with_min_len(256)
        .map(|j| {
            let (mut x, mut y) = (vec![0f32; dim], vec![0f32; dim]);
            texel(a, j, &mut x);
            texel(b, j, &mut y);
            x.iter().zip(&y).map(|(p, q)| (*p as f64 - *q as f64).powi(2)).sum::<f64>()
        })
        .collect::<Vec<f64>>()
        .iter()
        .sum()
}

/// Texel `j` of an in-memory source (database builds take dense or
/// factorized materials, which cannot fail to read; a file-backed one that
/// does fails the build's checks on the NaN it leaves).
fn texel(m: &dyn BtfSource, j: usize, out: &mut [f32]) {
    if m.read_texels(j, 1, out).is_err() {
        out.fill(f32::NAN);
    }
}

impl BtfSource for DbMaterial<'_> {
    fn width(&self) -> usize {
        self.db.sizes[self.index].0
    }
    fn height(&self) -> usize {
        self.db.sizes[self.index].1
    }
    fn channels(&self) -> usize {
        self.db.channels
    }
    fn views(&self) -> &Sampling {
        &self.db.views
    }
    fn lights(&self) -> &Sampling {
        &self.db.lights
    }
    /// Decodes the whole texel: O(C V L rank).
    fn decode(&self, v: usize, l: usize, x: usize, y: usize, out: &mut [f32]) {
        let (c, m) = (self.db.channels, self.db.views.len() * self.db.lights.len());
        let mut row = vec![0f32; c * m];
        self.db.decode(self.db.offsets[self.index] + y * self.width() + x, &mut row);
        let r = v * self.db.lights.len() + l;
        for (ch, o) in out.iter_mut().enumerate().take(c) {
            *o = row[ch * m + r];
        }
    }
    /// Decodes every texel: O(W H C V L rank) for one image.
    fn decode_image(&self, v: usize, l: usize, out: &mut [f32]) {
        let (c, m) = (self.db.channels, self.db.views.len() * self.db.lights.len());
        let r = v * self.db.lights.len() + l;
        let mut row = vec![0f32; c * m];
        for j in 0..self.width() * self.height() {
            self.db.decode(self.db.offsets[self.index] + j, &mut row);
            for ch in 0..c {
                out[j * c + ch] = row[ch * m + r];
            }
        }
    }
    fn storage(&self) -> crate::btf::Storage {
        crate::btf::Storage::Factorized
    }
    fn read_texels(&self, start: usize, count: usize, out: &mut [f32]) -> Result<(), crate::BtfError> {
        let row = self.db.channels * self.db.views.len() * self.db.lights.len();
        for t in 0..count {
            self.db.decode(self.db.offsets[self.index] + start + t, &mut out[t * row..][..row]);
        }
        Ok(())
    }
}

impl Data for MaterialDb {
    fn type_name(&self) -> &'static str {
        "MaterialDb"
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let mut w = Writer::new(out);
        w.u64(self.sizes.len() as u64);
        for &(a, b) in &self.sizes {
            w.u64(a as u64);
            w.u64(b as u64);
        }
        w.u64(self.channels as u64);
        put_sampling(&mut w, &self.views);
        put_sampling(&mut w, &self.lights);
        w.u64(self.stride as u64);
        w.u64(self.clusters.len() as u64);
        for c in &self.clusters {
            w.u64(c.rank as u64);
            w.f32s(&c.mean);
            w.f32s(&c.basis);
        }
        w.u32s(&self.labels);
        w.f32s(&self.coeffs);
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

impl MaterialDb {
    /// Decoder registered with the engine for the disk cache; checks every shape and label.
    pub fn decode_value(bytes: &[u8]) -> Result<Value, CodecError> {
        let bad = |why: &str| CodecError::new("MaterialDb", why);
        let mut r = Reader::new(bytes, "MaterialDb");
        let n = r.len(16)?;
        let sizes = (0..n).map(|_| Ok((r.u64()? as usize, r.u64()? as usize))).collect::<Result<Vec<_>, _>>()?;
        let channels = r.u64()? as usize;
        let views = get_sampling(&mut r)?;
        let lights = get_sampling(&mut r)?;
        let stride = r.u64()? as usize;
        let k = r.len(24)?;
        let dim = channels * views.len() * lights.len();
        let mut clusters = Vec::with_capacity(k);
        for _ in 0..k {
            let rank = r.u64()? as usize;
            let (mean, basis) = (r.f32s()?, r.f32s()?);
            if rank > stride || mean.len() != dim || Some(basis.len()) != dim.checked_mul(rank) {
                return Err(bad("cluster shape does not match"));
            }
            clusters.push(Cluster { rank, mean, basis });
        }
        let labels = r.u32s()?;
        let coeffs = r.f32s()?;
        r.finish()?;
        let total = sizes.iter().try_fold(0usize, |acc, &(a, b)| a.checked_mul(b).and_then(|t| acc.checked_add(t)));
        if total != Some(labels.len()) || labels.len().checked_mul(stride) != Some(coeffs.len()) {
            return Err(bad("texel count does not match the data"));
        }
        if labels.iter().any(|&l| l as usize >= k) {
            return Err(bad("cluster label out of range"));
        }
        let offsets = sizes
            .iter()
            .scan(0, |acc, &(a, b)| {
                let o = *acc;
                *acc += a * b;
                Some(o)
            })
            .collect();
        Ok(Arc::new(MaterialDb { sizes, channels, views, lights, dim, stride, clusters, offsets, labels, coeffs }))
    }
}
