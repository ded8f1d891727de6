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

use super::reparam::Interp;
use super::{AlignError, Frames};
use crate::btf::Triangulation;
use crate::decorrelate::{decorrelate, ColourModel};
use crate::factorize::{factorize_btf, Block, ChannelBlocks, FactorizeParams, Factorized, Method, Rank, Repr};
use crate::linalg::Solver;
use crate::sh::wigner::transpose;
use crate::{Btf, Sampling};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Iteration counts of [`fit_through_decode`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DecodeFitParams {
    /// Alternations of the component and coefficient steps (0 = only the
    /// coefficients are refitted). Default: 6.
    pub iterations: usize,
    /// Conjugate-gradient steps per component step (>= 1). Default: 8.
    pub cg_iterations: usize,
}

impl Default for DecodeFitParams {
    fn default() -> Self {
        DecodeFitParams { iterations: 6, cg_iterations: 8 }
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
    pub rms: Vec<f64>,
}

/// Per texel, the decode's view and light interpolations.
struct Decodes {
    per: Vec<(Interp, Interp)>,
    nv: usize,
    nl: usize,
    mv: usize,
    ml: usize,
}

impl Decodes {
    fn new(frames: &Frames, views: &Sampling, lights: &Sampling, local: (&Sampling, &Sampling)) -> Self {
        let (tv, tl) = (Triangulation::new(local.0), Triangulation::new(local.1));
        let same = views.directions() == lights.directions() && local.0.directions() == local.1.directions();
        let per = (0..frames.texels())
            .into_par_iter()
            .map(|j| {
                let rt = transpose(&frames.rotation(j));
                let qv = Interp::new(&tv, views, &rt);
                let ql = if same { qv.clone() } else { Interp::new(&tl, lights, &rt) };
                (qv, ql)
            })
            .collect();
        Decodes { per, nv: views.len(), nl: lights.len(), mv: local.0.len(), ml: local.1.len() }
    }

    fn local(&self) -> usize {
        self.mv * self.ml
    }

    /// `out = Q_v s Q_l^T` for texel `j` (`s` is `mv x ml`, `out` is `nv x nl`).
    fn decode(&self, j: usize, s: &[f64], tmp: &mut [f64], out: &mut [f64]) {
        let (qv, ql) = &self.per[j];
        let ml = self.ml;
        for v in 0..self.nv {
            let t = &mut tmp[v * ml..(v + 1) * ml];
            t.fill(0.0);
            for &(i, w) in qv.row(v) {
                t.iter_mut().zip(&s[i as usize * ml..(i as usize + 1) * ml]).for_each(|(a, b)| *a += w * b);
            }
            let o = &mut out[v * self.nl..(v + 1) * self.nl];
            for (l, x) in o.iter_mut().enumerate() {
                *x = ql.row(l).iter().map(|&(i, w)| w * t[i as usize]).sum();
            }
        }
    }

    /// `out = Q_v^T r Q_l` for texel `j` (`r` is `nv x nl`, `out` is `mv x ml`).
    fn encode_t(&self, j: usize, r: &[f64], tmp: &mut [f64], out: &mut [f64]) {
        let (qv, ql) = &self.per[j];
        let ml = self.ml;
        out.fill(0.0);
        for v in 0..self.nv {
            let t = &mut tmp[v * ml..(v + 1) * ml];
            t.fill(0.0);
            for (l, &x) in r[v * self.nl..(v + 1) * self.nl].iter().enumerate() {
                for &(i, w) in ql.row(l) {
                    t[i as usize] += w * x;
                }
            }
            for &(i, w) in qv.row(v) {
                out[i as usize * ml..(i as usize + 1) * ml].iter_mut().zip(t.iter()).for_each(|(a, b)| *a += w * b);
            }
        }
    }

    /// The diagonal of `Q_v^T Q_v (x) Q_l^T Q_l` for texel `j`, as `mv x ml`.
    fn gram_diagonal(&self, j: usize) -> Vec<f64> {
        let (qv, ql) = &self.per[j];
        let diag = |q: &Interp, m: usize| {
            let mut d = vec![0.0; m];
            for k in 0..q.rows() {
                for &(i, w) in q.row(k) {
                    d[i as usize] += w * w;
                }
            }
            d
        };
        let (dv, dl) = (diag(qv, self.mv), diag(ql, self.ml));
        dv.iter().flat_map(|a| dl.iter().map(move |b| a * b)).collect()
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Sums per-texel contributions of length `len` over fixed chunks of texels
/// (independent of the thread count), then the chunks in order.
fn reduce<F>(texels: usize, len: usize, f: F) -> Vec<f64>
where
    F: Fn(usize, &mut [f64]) + Sync,
{
    let chunk = texels.div_ceil(32).max(1);
    let starts: Vec<usize> = (0..texels).step_by(chunk).collect();
    let parts: Vec<Vec<f64>> = starts
        .par_iter()
        .map(|&s| {
            let mut acc = vec![0.0; len];
            for j in s..(s + chunk).min(texels) {
                f(j, &mut acc);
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
    if frames.width() != measured.width() || frames.height() != measured.height() {
        return Err(AlignError::FrameShape {
            frames_w: frames.width(),
            frames_h: frames.height(),
            btf_w: measured.width(),
            btf_h: measured.height(),
        });
    }
    if let Some(texel) = (0..frames.texels()).find(|&j| frames.raw(j).iter().any(|x| !x.is_finite())) {
        return Err(AlignError::BadFrame { texel });
    }
    let d = Decodes::new(frames, measured.views(), measured.lights(), local);
    let n = measured.texels();
    for f in &init {
        assert_eq!(f.spatial.len(), n * f.k, "spatial factors are texels x k");
        assert_eq!(f.angular.len(), d.local() * f.k, "angular factors are local directions x k");
    }
    Ok(init.into_iter().enumerate().map(|(c, f)| fit_channel(measured.channel(c), &d, f, params)).collect())
}

fn fit_channel(b: &[f32], d: &Decodes, init: ChannelFactors, params: &DecodeFitParams) -> ChannelFit {
    let (k, m) = (init.k, d.local());
    // Components one after the other, each an `mv x ml` matrix.
    let mut comps: Vec<f64> =
        (0..k).flat_map(|t| (0..m).map(move |i| (t, i))).map(|(t, i)| init.angular[i * k + t]).collect();
    let mut u = init.spatial;
    let mut rms = vec![coefficients(b, d, &comps, k, &mut u)];
    for _ in 0..params.iterations {
        components(b, d, &u, k, params.cg_iterations.max(1), &mut comps);
        rms.push(coefficients(b, d, &comps, k, &mut u));
    }
    let angular = (0..m).flat_map(|i| (0..k).map(move |t| (t, i))).map(|(t, i)| comps[t * m + i]).collect();
    ChannelFit { factors: ChannelFactors { k, spatial: u, angular }, rms }
}

/// The coefficient step: per texel the least-squares `u_x` for the decoded
/// components. Returns the RMS error over the channel.
fn coefficients(b: &[f32], d: &Decodes, comps: &[f64], k: usize, u: &mut [f64]) -> f64 {
    let (m, a) = (d.local(), d.nv * d.nl);
    let errs: Vec<f64> = u
        .par_chunks_mut(k)
        .enumerate()
        .map(|(j, uj)| {
            let bj: Vec<f64> = b[j * a..(j + 1) * a].iter().map(|&x| x as f64).collect();
            let mut tmp = vec![0.0; d.nv * d.ml];
            let mut dec = vec![0.0; k * a];
            for t in 0..k {
                d.decode(j, &comps[t * m..(t + 1) * m], &mut tmp, &mut dec[t * a..(t + 1) * a]);
            }
            let col = |t: usize| &dec[t * a..(t + 1) * a];
            let g = nalgebra::DMatrix::from_fn(k, k, |p, q| dot(col(p), col(q)));
            let rhs = nalgebra::DVector::from_fn(k, |p, _| dot(col(p), &bj));
            // A tiny ridge keeps collinear decoded components (e.g. all in the null space) solvable.
            let ridge = 1e-12 * g.trace().max(f64::MIN_POSITIVE);
            if let Some(ch) = (g + nalgebra::DMatrix::identity(k, k) * ridge).cholesky() {
                let sol = ch.solve(&rhs);
                if sol.iter().all(|x| x.is_finite()) {
                    uj.copy_from_slice(sol.as_slice());
                }
            }
            let mut e = 0.0;
            for (i, &x) in bj.iter().enumerate() {
                let y: f64 = (0..k).map(|t| uj[t] * dec[t * a + i]).sum();
                e += (x - y) * (x - y);
            }
            e
        })
        .collect();
    (errs.iter().sum::<f64>() / b.len().max(1) as f64).sqrt()
}

/// The component step: Jacobi-preconditioned conjugate gradients on
/// `sum_x u_x (x) Q_x^T (Q_x A_x Q_x^T - B_x) Q_x = 0`, from the current components.
fn components(b: &[f32], d: &Decodes, u: &[f64], k: usize, steps: usize, comps: &mut [f64]) {
    let (m, a) = (d.local(), d.nv * d.nl);
    let n = u.len() / k;
    let len = k * m;
    // H(p) = sum_x u_x (x) Q^T Q (sum_t u_xt p_t) Q^T Q.
    let apply = |p: &[f64]| {
        reduce(n, len, |j, acc| {
            let uj = &u[j * k..(j + 1) * k];
            let mut s = vec![0.0; m];
            for (t, &c) in uj.iter().enumerate() {
                s.iter_mut().zip(&p[t * m..(t + 1) * m]).for_each(|(x, y)| *x += c * y);
            }
            let (mut tmp, mut dec, mut back) = (vec![0.0; d.nv * d.ml], vec![0.0; a], vec![0.0; m]);
            d.decode(j, &s, &mut tmp, &mut dec);
            d.encode_t(j, &dec, &mut tmp, &mut back);
            for (t, &c) in uj.iter().enumerate() {
                acc[t * m..(t + 1) * m].iter_mut().zip(&back).for_each(|(x, y)| *x += c * y);
            }
        })
    };
    let rhs = reduce(n, len, |j, acc| {
        let uj = &u[j * k..(j + 1) * k];
        let bj: Vec<f64> = b[j * a..(j + 1) * a].iter().map(|&x| x as f64).collect();
        let (mut tmp, mut back) = (vec![0.0; d.nv * d.ml], vec![0.0; m]);
        d.encode_t(j, &bj, &mut tmp, &mut back);
        for (t, &c) in uj.iter().enumerate() {
            acc[t * m..(t + 1) * m].iter_mut().zip(&back).for_each(|(x, y)| *x += c * y);
        }
    });
    let diag = reduce(n, len, |j, acc| {
        let g = d.gram_diagonal(j);
        for t in 0..k {
            let c = u[j * k + t] * u[j * k + t];
            acc[t * m..(t + 1) * m].iter_mut().zip(&g).for_each(|(x, y)| *x += c * y);
        }
    });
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
}

/// A global factorization of `measured` in the local `frames`, before and
/// after the refinement through the decode, and the refinement's history.
pub struct ThroughFrames {
    /// The truncated SVD of the reparameterized BTF (what `Factorize` gives).
    pub initial: Factorized,
    /// Its refinement: decodes (through `Unalign`) closer to `measured`.
    pub refined: Factorized,
    /// Per channel, RMS in the measured directions after each step (see [`ChannelFit`]).
    pub rms: Vec<Vec<f64>>,
}

/// Decorrelates `measured` (the colour transform is fitted on it),
/// reparameterizes it into `frames`, factorizes it globally with `rank`
/// components plus the mean, and refines all `rank + 1` components through
/// the decode. With a linear colour model (PCA, YUV, RGB) the refined
/// objective is exactly the error after `Unalign`; with the log model it is
/// that error in the decorrelated space.
pub fn factorize_through_frames(
    measured: &Btf,
    frames: &Frames,
    colour: ColourModel,
    rank: usize,
    solver: Solver,
    seed: u64,
    fit: &DecodeFitParams,
) -> Result<ThroughFrames, ThroughFramesError> {
    let d = decorrelate(measured, colour)?;
    let aligned = super::reparameterize(&d.btf, frames)?;
    let params = FactorizeParams { method: Method::Global { rank: Rank::Fixed(rank) }, solver, seed };
    let initial = factorize_btf(&aligned, &d.transform, &params)?;
    let Repr::Blocks(chans) = &initial.repr else { unreachable!("a global factorization is block-wise") };
    let init = chans
        .iter()
        .map(|c| {
            let b = &c.blocks[0];
            let k = b.rank;
            let spatial = (0..b.rows * k).map(|i| b.spatial[i] as f64 * b.scale[i % k] as f64).collect();
            ChannelFactors { k, spatial, angular: b.angular.iter().map(|&x| x as f64).collect() }
        })
        .collect();
    let fits = fit_through_decode(&d.btf, frames, (aligned.views(), aligned.lights()), init, fit)?;
    let (n, m) = (aligned.texels(), aligned.angular());
    let blocks = fits
        .iter()
        .map(|f| ChannelBlocks::whole(Block::from_factors(n, m, f.factors.k, &f.factors.spatial, &f.factors.angular)))
        .collect();
    let ranks: Vec<usize> = fits.iter().map(|f| f.factors.k).collect();
    let refined = Factorized {
        method: format!("global through frames, components={ranks:?}"),
        repr: Repr::Blocks(blocks),
        ..initial.clone()
    };
    Ok(ThroughFrames { initial, refined, rms: fits.into_iter().map(|f| f.rms).collect() })
}

#[cfg(test)]
mod tests {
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

    fn svd_init(aligned: &Btf, k: usize) -> Vec<ChannelFactors> {
        let (n, m) = (aligned.texels(), aligned.angular());
        let mat = nalgebra::DMatrix::from_fn(n, m, |i, j| aligned.channel(0)[i * m + j] as f64);
        let svd = mat.svd(true, true);
        let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
        // nalgebra sorts singular values in decreasing order.
        let spatial = (0..n * k).map(|i| u[(i / k, i % k)] * svd.singular_values[i % k]).collect();
        let angular = (0..m * k).map(|i| vt[(i % k, i / k)]).collect();
        vec![ChannelFactors { k, spatial, angular }]
    }

    fn fit(b: &Btf, f: &Frames, k: usize, iterations: usize) -> ChannelFit {
        let a = reparameterize(b, f).unwrap();
        let p = DecodeFitParams { iterations, cg_iterations: 8 };
        fit_through_decode(b, f, (a.views(), a.lights()), svd_init(&a, k), &p).unwrap().remove(0)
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
