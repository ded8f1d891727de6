//! A global factorization of the aligned BTF fitted through the decode.
//!
//! The SVD of the aligned BTF minimises the error in the local frames, on
//! the local sampling, where every texel's data is the regularised inverse
//! of its own interpolation. What counts is the error after [`restore`]
//! (super::restore), in the measured directions. So this refines a rank-`k`
//! factorization `A_x = sum_t u_xt M_t` of the aligned BTF by alternating
//! least squares on `sum_x |Q_x A_x Q_x'^T - B_x|^2`, `Q_x` the decode's view
//! and light interpolation of texel `x`: the coefficients texel by texel
//! (a `k x k` system), the angular components `M_t` by preconditioned
//! conjugate gradients on their normal equations. Both steps lower the
//! objective, so the result is never worse than its initialisation.
//! Components no measured direction reads (most of the extra ring) keep
//! their initial values: they lie in the null space of the normal equations.

use super::reparam::TexelDecode;
use super::{AlignError, Frames};
use crate::btf::Triangulation;
use crate::decorrelate::{decorrelate, ColourModel};
use crate::factorize::{factorize_btf, Block, ChannelBlocks, FactorizeParams, Factorized, Method, Rank, Repr};
use crate::linalg::Solver;
use crate::{Btf, Sampling};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Iteration counts of [`fit_through_decode`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DecodeFitParams {
    /// Alternations of the component and coefficient steps (0 = only the
    /// coefficients are refitted). Default: 8.
    pub iterations: usize,
    /// Conjugate-gradient steps per component step (>= 1). Default: 8.
    pub cg_iterations: usize,
}

impl Default for DecodeFitParams {
    fn default() -> Self {
        DecodeFitParams { iterations: 8, cg_iterations: 8 }
    }
}

/// Factors of one channel: `spatial` is `texels x k`, `angular` is
/// `(local views * local lights) x k`, both row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelFactors {
    pub k: usize,
    pub spatial: Vec<f64>,
    pub angular: Vec<f64>,
}

/// A refined channel and its RMS error in the measured directions after the
/// initial coefficient fit and after each alternation.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelFit {
    pub factors: ChannelFactors,
    /// Components in the measured frame ([`fit_hybrid_through_decode`]; none otherwise).
    pub base: ChannelFactors,
    pub rms: Vec<f64>,
}

/// Per texel, the decode's view and light interpolations.
struct Decodes {
    per: Vec<TexelDecode>,
    nv: usize,
    nl: usize,
    mv: usize,
    ml: usize,
}

impl Decodes {
    fn new(frames: &Frames, measured: (&Sampling, &Sampling), local: (&Sampling, &Sampling)) -> Self {
        let tri = (Triangulation::new(local.0), Triangulation::new(local.1));
        let per = (0..frames.texels())
            .into_par_iter()
            .map(|j| TexelDecode::new((&tri.0, &tri.1), measured, &frames.rotation(j)))
            .collect();
        Decodes { per, nv: measured.0.len(), nl: measured.1.len(), mv: local.0.len(), ml: local.1.len() }
    }

    fn local(&self) -> usize {
        self.mv * self.ml
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Sums per-texel contributions of length `len` over fixed chunks of texels
/// (independent of the thread count), then the chunks in order.
/// `make` gives each chunk its scratch buffers.
fn reduce<S, M, F>(texels: usize, len: usize, make: M, f: F) -> Vec<f64>
where
    M: Fn() -> S + Sync,
    F: Fn(usize, &mut S, &mut [f64]) + Sync,
{
    let chunk = texels.div_ceil(32).max(1);
    let starts: Vec<usize> = (0..texels).step_by(chunk).collect();
    let parts: Vec<Vec<f64>> = starts
        .par_iter()
        .map(|&s| {
            let (mut acc, mut scratch) = (vec![0.0; len], make());
            for j in s..(s + chunk).min(texels) {
                f(j, &mut scratch, &mut acc);
            }
            acc
        })
        .collect();
    let mut out = vec![0.0; len];
    for p in parts {
        out.iter_mut().zip(p).for_each(|(a, b)| *a += b);
    }
    out
}

/// Refines the factors of every channel of an aligned BTF (`init`, e.g. its
/// truncated SVD) so that their decode through `frames` fits `measured`.
/// `local` are the aligned BTF's samplings ([`super::local_sampling`]).
pub fn fit_through_decode(
    measured: &Btf,
    frames: &Frames,
    local: (&Sampling, &Sampling),
    init: Vec<ChannelFactors>,
    params: &DecodeFitParams,
) -> Result<Vec<ChannelFit>, AlignError> {
    let none = init.iter().map(|_| ChannelFactors { k: 0, spatial: vec![], angular: vec![] }).collect();
    fit_hybrid_through_decode(measured, frames, local, init, none, params)
}

/// [`fit_through_decode`] with `base` components in the measured frame
/// besides the aligned ones: `B_x = sum_g a_xg G_g + Q_x A_x Q_x'^T`, both
/// kinds fitted jointly. `base` factors are `texels x k` and
/// `(views * lights) x k`; the fit returns them in [`ChannelFit::base`].
pub fn fit_hybrid_through_decode(
    measured: &Btf,
    frames: &Frames,
    local: (&Sampling, &Sampling),
    init: Vec<ChannelFactors>,
    base: Vec<ChannelFactors>,
    params: &DecodeFitParams,
) -> Result<Vec<ChannelFit>, AlignError> {
    super::reparam::check(measured.width(), measured.height(), frames)?;
    let d = Decodes::new(frames, (measured.views(), measured.lights()), local);
    let n = measured.texels();
    assert_eq!(init.len(), base.len(), "one aligned and one base set per channel");
    for (f, g) in init.iter().zip(&base) {
        assert_eq!(f.spatial.len(), n * f.k, "spatial factors are texels x k");
        assert_eq!(f.angular.len(), d.local() * f.k, "angular factors are local directions x k");
        assert_eq!(g.spatial.len(), n * g.k, "base spatial factors are texels x k");
        assert_eq!(g.angular.len(), measured.angular() * g.k, "base angular factors are directions x k");
    }
    Ok(init
        .into_iter()
        .zip(base)
        .enumerate()
        .map(|(c, (f, g))| fit_channel(measured.channel(c), &d, f, g, params))
        .collect())
}

/// Sizes of a hybrid model: `k` aligned components of `m` local samples,
/// `kb` base components of `a` measured samples.
#[derive(Clone, Copy)]
struct Shape {
    k: usize,
    kb: usize,
    m: usize,
    a: usize,
}

impl Shape {
    fn coefficients(self) -> usize {
        self.k + self.kb
    }
    fn components(self) -> usize {
        self.k * self.m + self.kb * self.a
    }
    /// Component `t` (aligned first, then base) in the concatenated vector.
    fn range(self, t: usize) -> std::ops::Range<usize> {
        if t < self.k {
            t * self.m..(t + 1) * self.m
        } else {
            let o = self.k * self.m + (t - self.k) * self.a;
            o..o + self.a
        }
    }
}

/// Column-major `rows x k` factors (component after component) from row-major ones, and back.
fn by_component(f: &[f64], k: usize, rows: usize) -> Vec<f64> {
    (0..k).flat_map(|t| (0..rows).map(move |i| i * k + t)).map(|i| f[i]).collect()
}

fn by_row(f: &[f64], k: usize, rows: usize) -> Vec<f64> {
    (0..rows).flat_map(|i| (0..k).map(move |t| t * rows + i)).map(|i| f[i]).collect()
}

fn fit_channel(
    b: &[f32],
    d: &Decodes,
    init: ChannelFactors,
    base: ChannelFactors,
    params: &DecodeFitParams,
) -> ChannelFit {
    let sh = Shape { k: init.k, kb: base.k, m: d.local(), a: d.nv * d.nl };
    let n = b.len() / sh.a.max(1);
    let mut comps = by_component(&init.angular, sh.k, sh.m);
    comps.extend(by_component(&base.angular, sh.kb, sh.a));
    let kc = sh.coefficients();
    let mut u: Vec<f64> = (0..n)
        .flat_map(|j| init.spatial[j * sh.k..(j + 1) * sh.k].iter().chain(&base.spatial[j * sh.kb..(j + 1) * sh.kb]))
        .copied()
        .collect();
    let mut rms = vec![coefficients(b, d, sh, &comps, &mut u)];
    for _ in 0..params.iterations {
        components(b, d, sh, &u, params.cg_iterations.max(1), &mut comps);
        rms.push(coefficients(b, d, sh, &comps, &mut u));
    }
    let split =
        |lo: usize, hi: usize| -> Vec<f64> { (0..n).flat_map(|j| u[j * kc + lo..j * kc + hi].to_vec()).collect() };
    let factors =
        ChannelFactors { k: sh.k, spatial: split(0, sh.k), angular: by_row(&comps[..sh.k * sh.m], sh.k, sh.m) };
    let base =
        ChannelFactors { k: sh.kb, spatial: split(sh.k, kc), angular: by_row(&comps[sh.k * sh.m..], sh.kb, sh.a) };
    ChannelFit { factors, base, rms }
}

/// A hybrid model's shape and decodes.
struct Model<'a> {
    d: &'a Decodes,
    sh: Shape,
}

impl Model<'_> {
    /// The model's prediction of texel `j` for components `p` (in the layout
    /// of [`Shape`]) and coefficients `uj`: `out = Q (sum_t uj_t p_t) Q^T + sum_g uj_g p_g`.
    fn predict(&self, j: usize, uj: &[f64], p: &[f64], tmp: &mut [f64], s: &mut [f64], out: &mut [f64]) {
        s.fill(0.0);
        for (t, &c) in uj[..self.sh.k].iter().enumerate() {
            s.iter_mut().zip(&p[self.sh.range(t)]).for_each(|(x, y)| *x += c * y);
        }
        self.d.per[j].decode(s, tmp, out);
        for (g, &c) in uj[self.sh.k..].iter().enumerate() {
            out.iter_mut().zip(&p[self.sh.range(self.sh.k + g)]).for_each(|(x, y)| *x += c * y);
        }
    }

    /// Adds `uj (x) [Q^T r Q, ..., r, ...]`, the gradient of texel `j`'s fit
    /// with residual-like `r`, to `acc`.
    fn back_project(&self, j: usize, uj: &[f64], r: &[f64], tmp: &mut [f64], back: &mut [f64], acc: &mut [f64]) {
        if self.sh.k > 0 {
            self.d.per[j].encode_t(r, tmp, back);
            for (t, &c) in uj[..self.sh.k].iter().enumerate() {
                acc[self.sh.range(t)].iter_mut().zip(back.iter()).for_each(|(x, y)| *x += c * y);
            }
        }
        for (g, &c) in uj[self.sh.k..].iter().enumerate() {
            acc[self.sh.range(self.sh.k + g)].iter_mut().zip(r).for_each(|(x, y)| *x += c * y);
        }
    }
}

/// The coefficient step: per texel the least-squares coefficients for the
/// decoded components. Returns the RMS error over the channel.
fn coefficients(b: &[f32], d: &Decodes, sh: Shape, comps: &[f64], u: &mut [f64]) -> f64 {
    let (kc, a) = (sh.coefficients(), sh.a);
    if kc == 0 {
        return (b.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / b.len().max(1) as f64).sqrt();
    }
    let errs: Vec<f64> = u
        .par_chunks_mut(kc)
        .enumerate()
        .map(|(j, uj)| {
            let bj: Vec<f64> = b[j * a..(j + 1) * a].iter().map(|&x| x as f64).collect();
            let mut tmp = vec![0.0; d.nv * d.ml];
            let mut dec = vec![0.0; kc * a];
            for t in 0..sh.k {
                d.per[j].decode(&comps[sh.range(t)], &mut tmp, &mut dec[t * a..(t + 1) * a]);
            }
            for t in sh.k..kc {
                dec[t * a..(t + 1) * a].copy_from_slice(&comps[sh.range(t)]);
            }
            let col = |t: usize| &dec[t * a..(t + 1) * a];
            let g = nalgebra::DMatrix::from_fn(kc, kc, |p, q| dot(col(p), col(q)));
            let rhs = nalgebra::DVector::from_fn(kc, |p, _| dot(col(p), &bj));
            // A tiny ridge keeps collinear decoded components (e.g. all in the null space) solvable.
            let ridge = 1e-12 * g.trace().max(f64::MIN_POSITIVE);
            if let Some(ch) = (g + nalgebra::DMatrix::identity(kc, kc) * ridge).cholesky() {
                let sol = ch.solve(&rhs);
                if sol.iter().all(|x| x.is_finite()) {
                    uj.copy_from_slice(sol.as_slice());
                }
            }
            let mut e = 0.0;
            for (i, &x) in bj.iter().enumerate() {
                let y: f64 = (0..kc).map(|t| uj[t] * dec[t * a + i]).sum();
                e += (x - y) * (x - y);
            }
            e
        })
        .collect();
    (errs.iter().sum::<f64>() / b.len().max(1) as f64).sqrt()
}

/// The component step: Jacobi-preconditioned conjugate gradients on the
/// normal equations of all components, from their current values.
fn components(b: &[f32], d: &Decodes, sh: Shape, u: &[f64], steps: usize, comps: &mut [f64]) {
    let (kc, m, a) = (sh.coefficients(), sh.m, sh.a);
    if kc == 0 {
        return;
    }
    let n = u.len() / kc;
    let len = sh.components();
    let scratch = || (vec![0.0; d.nv * d.ml], vec![0.0; m], vec![0.0; a], vec![0.0; m]);
    let model = Model { d, sh };
    // H(p) = sum_x gradient of |prediction(p)|^2 / 2.
    let apply = |p: &[f64]| {
        reduce(n, len, scratch, |j, (tmp, s, pred, back), acc| {
            let uj = &u[j * kc..(j + 1) * kc];
            model.predict(j, uj, p, tmp, s, pred);
            model.back_project(j, uj, pred, tmp, back, acc);
        })
    };
    let rhs = reduce(n, len, scratch, |j, (tmp, _, bj, back), acc| {
        let uj = &u[j * kc..(j + 1) * kc];
        bj.iter_mut().zip(&b[j * a..(j + 1) * a]).for_each(|(x, &y)| *x = y as f64);
        model.back_project(j, uj, bj, tmp, back, acc);
    });
    let diag = reduce(
        n,
        len,
        || (),
        |j, _, acc| {
            let g = if sh.k > 0 { d.per[j].gram_diagonal() } else { vec![] };
            for t in 0..kc {
                let c = u[j * kc + t] * u[j * kc + t];
                if t < sh.k {
                    acc[sh.range(t)].iter_mut().zip(&g).for_each(|(x, y)| *x += c * y);
                } else {
                    acc[sh.range(t)].iter_mut().for_each(|x| *x += c);
                }
            }
        },
    );
    let top = diag.iter().cloned().fold(0.0, f64::max);
    // Unread entries (null space) get no preconditioned step and so keep their values.
    let inv: Vec<f64> = diag.iter().map(|&x| if x > 1e-12 * top { 1.0 / x } else { 0.0 }).collect();
    let hx = apply(comps);
    let mut r: Vec<f64> = rhs.iter().zip(&hx).map(|(x, y)| x - y).collect();
    let mut z: Vec<f64> = r.iter().zip(&inv).map(|(x, w)| x * w).collect();
    let mut p = z.clone();
    let mut rz = dot(&r, &z);
    for _ in 0..steps {
        if rz.is_nan() || rz <= 0.0 {
            break;
        }
        let hp = apply(&p);
        let php = dot(&p, &hp);
        if php.is_nan() || php <= 0.0 {
            break;
        }
        let alpha = rz / php;
        comps.iter_mut().zip(&p).for_each(|(x, y)| *x += alpha * y);
        r.iter_mut().zip(&hp).for_each(|(x, y)| *x -= alpha * y);
        z = r.iter().zip(&inv).map(|(x, w)| x * w).collect();
        let next = dot(&r, &z);
        let beta = next / rz;
        rz = next;
        p.iter_mut().zip(&z).for_each(|(x, y)| *x = y + beta * *x);
    }
}

/// Why [`factorize_through_frames`] failed.
#[derive(Debug, thiserror::Error)]
pub enum ThroughFramesError {
    #[error(transparent)]
    Align(#[from] AlignError),
    #[error(transparent)]
    Decorrelate(#[from] crate::decorrelate::DecorrelateError),
    #[error(transparent)]
    Factorize(#[from] crate::factorize::FactorizeError),
    #[error(transparent)]
    Btf(#[from] crate::BtfError),
    #[error("measured_rank {measured} is more than rank {rank}: the mean is always an aligned component")]
    MeasuredRank { measured: usize, rank: usize },
    #[error("components in the measured frame add up only in a linear colour space (Pca, Yuv, Rgb), not {0:?}")]
    NonlinearColour(ColourModel),
}

/// A global factorization of `measured` in the local `frames`, before and
/// after the refinement through the decode, and the refinement's history.
pub struct ThroughFrames {
    /// The truncated SVDs (what `Factorize` gives): of the reparameterized
    /// rest for the aligned part, of the measured BTF for the base.
    pub initial: (Factorized, Factorized),
    /// The aligned part refined, on the local samplings (decode through `Unalign`).
    pub refined: Factorized,
    /// The components in the measured frame refined with it (none when
    /// `measured_rank` is 0). Their colour transform has no offset, so the
    /// decode is the sum of both parts.
    pub base: Factorized,
    /// Per channel, RMS in the measured directions after each step (see [`ChannelFit`]).
    pub rms: Vec<Vec<f64>>,
}

/// Factors of every channel of a global factorization (scale folded into
/// the spatial factors).
fn global_factors(f: &Factorized) -> Vec<ChannelFactors> {
    let Repr::Blocks(chans) = &f.repr else { unreachable!("a global factorization is block-wise") };
    chans
        .iter()
        .map(|c| {
            let b = &c.blocks[0];
            let k = b.rank;
            let spatial = (0..b.rows * k).map(|i| b.spatial[i] as f64 * b.scale[i % k] as f64).collect();
            ChannelFactors { k, spatial, angular: b.angular.iter().map(|&x| x as f64).collect() }
        })
        .collect()
}

/// A global factorization without components in the shape of `btf`: decodes to zero.
fn none_in(btf: &Btf) -> Factorized {
    let (n, m) = (btf.texels(), btf.angular());
    let chans = (0..btf.channels()).map(|_| ChannelBlocks::whole(Block::from_factors(n, m, 0, &[], &[])));
    Factorized {
        width: btf.width(),
        height: btf.height(),
        views: btf.views().clone(),
        lights: btf.lights().clone(),
        transform: crate::decorrelate::ColourTransform::identity(btf.channels()),
        method: "no components".into(),
        repr: Repr::Blocks(chans.collect()),
    }
}

/// `template` with the given per-channel factors, its method `label` and their ranks.
fn with_factors<'a>(
    template: &Factorized,
    factors: impl Iterator<Item = &'a ChannelFactors>,
    label: &str,
) -> Factorized {
    let (n, m) = (template.texels(), template.angular());
    let (mut blocks, mut ranks) = (Vec::new(), Vec::new());
    for f in factors {
        blocks.push(ChannelBlocks::whole(Block::from_factors(n, m, f.k, &f.spatial, &f.angular)));
        ranks.push(f.k);
    }
    Factorized { method: format!("{label}, components={ranks:?}"), repr: Repr::Blocks(blocks), ..template.clone() }
}

/// Decorrelates `measured` (the colour transform is fitted on it) and
/// factorizes it with `rank + 1` global components refined through the
/// decode: `measured_rank` of them in the measured frame (initialised by
/// the truncated SVD of the BTF), the others (the mean among them) in the
/// local frames (initialised by the SVD of the reparameterized rest). With
/// a linear colour model (PCA, YUV, RGB) the refined objective is exactly
/// the error after `Unalign`; with the log model it is that error in the
/// decorrelated space (and `measured_rank` must be 0).
#[allow(clippy::too_many_arguments)]
pub fn factorize_through_frames(
    measured: &Btf,
    frames: &Frames,
    colour: ColourModel,
    rank: usize,
    measured_rank: usize,
    solver: Solver,
    seed: u64,
    fit: &DecodeFitParams,
) -> Result<ThroughFrames, ThroughFramesError> {
    if measured_rank > rank {
        return Err(ThroughFramesError::MeasuredRank { measured: measured_rank, rank });
    }
    if measured_rank > 0 && colour == ColourModel::LogLumaChroma {
        return Err(ThroughFramesError::NonlinearColour(colour));
    }
    let d = decorrelate(measured, colour)?;
    let global = |k| FactorizeParams { method: Method::Global { rank: Rank::Fixed(k) }, solver, seed };
    // The base: mean + measured_rank - 1 components, in the decorrelated space.
    let plain = crate::decorrelate::ColourTransform::identity(d.btf.channels());
    let base = match measured_rank {
        0 => none_in(&d.btf),
        k => factorize_btf(&d.btf, &plain, &global(k - 1))?,
    };
    let mut rest = d.btf.clone();
    if measured_rank > 0 {
        let dec = Btf::from_source(&base, crate::btf::DEFAULT_MEMORY_BUDGET)?;
        rest.data_mut().iter_mut().zip(dec.data()).for_each(|(x, y)| *x -= y);
    }
    let aligned = super::reparameterize(&rest, frames)?;
    drop(rest);
    let initial = factorize_btf(&aligned, &d.transform, &global(rank - measured_rank))?;
    let local = (aligned.views(), aligned.lights());
    let fits = fit_hybrid_through_decode(&d.btf, frames, local, global_factors(&initial), global_factors(&base), fit)?;
    let refined = with_factors(&initial, fits.iter().map(|f| &f.factors), "global through frames");
    // The base decodes by the linear part of the transform, so both parts add up.
    let linear = crate::decorrelate::ColourTransform { mean: [0.0; 3], ..d.transform.clone() };
    let base = if measured_rank > 0 { Factorized { transform: linear, ..base } } else { base };
    let refined_base = with_factors(&base, fits.iter().map(|f| &f.base), "global in the measured frame");
    let rms = fits.into_iter().map(|f| f.rms).collect();
    Ok(ThroughFrames { initial: (initial, base), refined, base: refined_base, rms })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::align::{local_sampling, reparameterize, restore};
    use crate::sh::wigner::euler_zyz;

    /// Frames tilted by 4 to 14 degrees and a BTF that is exactly a rank-2
    /// model in them, decoded: `B_x = Q_x (u_x1 M_1 + u_x2 M_2) Q_x^T`.
    fn decoded_rank_two(texels: usize) -> (Btf, Frames) {
        let s = Sampling::rings(3, 60.0);
        let ls = local_sampling(&s);
        let rots: Vec<_> = (0..texels)
            .map(|j| euler_zyz(0.7 * j as f64, (4.0 + 10.0 * j as f64 / texels as f64).to_radians(), -0.3 * j as f64))
            .collect();
        let frames = Frames::from_rotations(texels, 1, &rots);
        let mut a = Btf::zeros(texels, 1, 1, ls.clone(), ls.clone(), 1 << 26).unwrap();
        let vecs = ls.vectors();
        for j in 0..texels {
            let (u1, u2) = (1.0 + 0.1 * j as f64, (j as f64 * 1.3).sin());
            let r = a.reflectance_mut(0, j);
            for (v, dv) in vecs.iter().enumerate() {
                for (l, dl) in vecs.iter().enumerate() {
                    let m1 = 0.5 + dv[2] * dl[2];
                    let m2 = (3.0 * dv[0] + dl[1]).sin() * 0.3;
                    r[v * vecs.len() + l] = (u1 * m1 + u2 * m2) as f32;
                }
            }
        }
        (restore(&a, &frames).unwrap(), frames)
    }

    /// Rank-`r` truncated SVD factors (`U S`, `V`) of every channel's texel x angular matrix.
    pub(crate) fn svd_factors(btf: &Btf, r: usize) -> Vec<ChannelFactors> {
        let (t, a) = (btf.texels(), btf.angular());
        (0..btf.channels())
            .map(|c| {
                let m = nalgebra::DMatrix::from_fn(t, a, |i, j| btf.channel(c)[i * a + j] as f64);
                let svd = m.svd(true, true);
                let (u, vt, sv) = (svd.u.unwrap(), svd.v_t.unwrap(), svd.singular_values);
                let mut order: Vec<usize> = (0..sv.len()).collect();
                order.sort_by(|&i, &j| sv[j].total_cmp(&sv[i]));
                order.truncate(r);
                let k = order.len();
                let spatial = (0..t * k).map(|i| u[(i / k, order[i % k])] * sv[order[i % k]]).collect();
                let angular = (0..a * k).map(|i| vt[(order[i % k], i / k)]).collect();
                ChannelFactors { k, spatial, angular }
            })
            .collect()
    }

    impl ChannelFactors {
        /// The `rows x cols` matrix `spatial angular^T`, row-major.
        pub(crate) fn product(&self, rows: usize, cols: usize) -> Vec<f32> {
            let k = self.k;
            (0..rows * cols)
                .map(|x| {
                    let (i, j) = (x / cols, x % cols);
                    (0..k).map(|t| self.spatial[i * k + t] * self.angular[j * k + t]).sum::<f64>() as f32
                })
                .collect()
        }
    }

    fn fit(b: &Btf, f: &Frames, k: usize, iterations: usize) -> ChannelFit {
        let a = reparameterize(b, f).unwrap();
        let p = DecodeFitParams { iterations, cg_iterations: 8 };
        fit_through_decode(b, f, (a.views(), a.lights()), svd_factors(&a, k), &p).unwrap().remove(0)
    }

    #[test]
    fn a_decoded_low_rank_model_is_recovered_far_better_than_by_the_svd_and_the_error_never_grows() {
        let (b, f) = decoded_rank_two(8);
        let out = fit(&b, &f, 2, 8);
        let rms = &out.rms;
        eprintln!("{rms:?}");
        assert!(rms.windows(2).all(|w| w[1] <= w[0] * (1.0 + 1e-9)), "{rms:?}");
        let last = *rms.last().unwrap();
        assert!(last < 0.02 * rms[0], "{rms:?}");
        // No refinement: only the coefficients are refitted (still no worse than the SVD).
        assert_eq!(fit(&b, &f, 2, 0).rms, rms[..1]);
    }

    #[test]
    fn a_component_shared_in_the_measured_frame_is_fitted_as_a_base_component() {
        // Texel-varying shadowing-like term in the measured frame on top of a
        // rank-2 model in the local frames: one base and two aligned
        // components fit it better than three aligned ones (measured 0.039
        // against 0.067 after 8 alternations; the alternation converges
        // slowly towards the exact fit, 0.032 after 30).
        let (mut b, f) = decoded_rank_two(8);
        let vecs = b.views().vectors().to_vec();
        let nl = vecs.len();
        for j in 0..8 {
            let w = 0.5 + 0.2 * (j as f64 * 0.9).cos();
            let r = b.reflectance_mut(0, j);
            for (v, dv) in vecs.iter().enumerate() {
                for (l, dl) in vecs.iter().enumerate() {
                    r[v * nl + l] += (w * (2.0 * dv[0] * dl[1]).tanh()) as f32;
                }
            }
        }
        let a = reparameterize(&b, &f).unwrap();
        let p = DecodeFitParams { iterations: 8, cg_iterations: 8 };
        let aligned = fit_through_decode(&b, &f, (a.views(), a.lights()), svd_factors(&a, 3), &p).unwrap().remove(0);
        // Base from the SVD of the measured BTF, aligned part from the SVD of the aligned rest.
        let base = svd_factors(&b, 1);
        let mut rest = b.clone();
        let (n, m) = (b.texels(), b.angular());
        rest.data_mut().iter_mut().zip(base[0].product(n, m)).for_each(|(x, y)| *x -= y);
        let ra = reparameterize(&rest, &f).unwrap();
        let hybrid = fit_hybrid_through_decode(&b, &f, (a.views(), a.lights()), svd_factors(&ra, 2), base, &p)
            .unwrap()
            .remove(0);
        let (e3, e21) = (*aligned.rms.last().unwrap(), *hybrid.rms.last().unwrap());
        eprintln!("3 aligned {:?}, 1 base + 2 aligned {:?}", aligned.rms, hybrid.rms);
        assert!(e21 < 0.7 * e3, "{e21} against {e3}");
        assert_eq!((hybrid.factors.k, hybrid.base.k), (2, 1));
        assert_eq!(hybrid.base.spatial.len(), n);
        assert!(hybrid.rms.windows(2).all(|w| w[1] <= w[0] * (1.0 + 1e-9)), "{:?}", hybrid.rms);
    }

    #[test]
    fn the_composite_fit_refuses_bad_splits_and_decodes_to_what_it_measured() {
        let (b, f) = decoded_rank_two(6);
        let mut rgb = Btf::zeros(6, 1, 3, b.views().clone(), b.lights().clone(), 1 << 26).unwrap();
        for c in 0..3 {
            for j in 0..6 {
                let src: Vec<f32> = b.reflectance(0, j).iter().map(|x| x * (1.0 + 0.2 * c as f32)).collect();
                rgb.reflectance_mut(c, j).copy_from_slice(&src);
            }
        }
        let p = DecodeFitParams { iterations: 2, cg_iterations: 4 };
        let run =
            |colour, rank, measured| factorize_through_frames(&rgb, &f, colour, rank, measured, Solver::Exact, 0, &p);
        assert!(matches!(run(ColourModel::Pca, 2, 3), Err(ThroughFramesError::MeasuredRank { measured: 3, rank: 2 })));
        assert!(matches!(run(ColourModel::LogLumaChroma, 2, 1), Err(ThroughFramesError::NonlinearColour(_))));
        let t = run(ColourModel::Pca, 2, 1).unwrap();
        // The two parts decode, summed, to the fitted error; the base decodes linearly.
        let mut back = restore(&Btf::from_source(&t.refined, 1 << 26).unwrap(), &f).unwrap();
        crate::align::add_base(&mut back, &Btf::from_source(&t.base, 1 << 26).unwrap()).unwrap();
        let (_, rms, _) = crate::factorize::dense_errors(&rgb, &back).unwrap();
        let fitted = (t.rms.iter().map(|r| r.last().unwrap().powi(2)).sum::<f64>() / 3.0).sqrt();
        assert!((rms - fitted).abs() < 0.05 * fitted + 1e-4, "decoded {rms}, fitted {fitted}");
        assert_eq!(t.base.transform.mean, [0.0; 3]);
        assert_eq!(t.base.ranks(), vec![1, 1, 1]);
        // Zero components in the measured frame decode to exactly zero.
        let none = run(ColourModel::Pca, 2, 0).unwrap();
        assert!(Btf::from_source(&none.base, 1 << 26).unwrap().data().iter().all(|&x| x == 0.0));
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let (b, f) = decoded_rank_two(40);
        let run = |threads| {
            rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(|| fit(&b, &f, 3, 2))
        };
        assert_eq!(run(1), run(2));
    }

    #[test]
    fn zero_data_and_bad_frames_are_handled() {
        let s = Sampling::rings(2, 60.0);
        let ls = local_sampling(&s);
        let b = Btf::zeros(3, 1, 1, s.clone(), s.clone(), 1 << 26).unwrap();
        let f = Frames::from_rotations(3, 1, &[euler_zyz(0.1, 0.2, 0.3); 3]);
        let m = ls.len() * ls.len();
        let init = vec![ChannelFactors { k: 2, spatial: vec![0.0; 6], angular: vec![0.0; 2 * m] }];
        let p = DecodeFitParams::default();
        let out = fit_through_decode(&b, &f, (&ls, &ls), init.clone(), &p).unwrap();
        assert!(out[0].rms.iter().all(|&x| x == 0.0));
        assert!(out[0].factors.spatial.iter().chain(&out[0].factors.angular).all(|x| x.is_finite()));
        let wrong = Frames::identity(2, 1);
        assert!(matches!(
            fit_through_decode(&b, &wrong, (&ls, &ls), init.clone(), &p),
            Err(AlignError::FrameShape { .. })
        ));
        let mut rots = [euler_zyz(0.1, 0.2, 0.3); 3];
        rots[1][1][1] = f64::NAN;
        let bad = Frames::from_rotations(3, 1, &rots);
        assert!(matches!(fit_through_decode(&b, &bad, (&ls, &ls), init, &p), Err(AlignError::BadFrame { texel: 1 })));
    }
}
