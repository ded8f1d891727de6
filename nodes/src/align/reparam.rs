//! Angular reparameterization of a BTF into per-texel local frames and back
//! (dissertation ch. 5: `B_Phi(wi, x, wo) = B(R_x^T wi, x, R_x^T wo)` for
//! the data expressed in the frame; here with `R_x` mapping the local frame
//! to the BTF's, the local-frame sample at direction `u` is the original at
//! `R_x u`).
//!
//! Decoding ([`restore`]) is what a renderer does: read the local-frame data
//! at `R_x^T w` for every measured direction `w`, by barycentric
//! interpolation ([`crate::btf::Triangulation`]) on the [`local_sampling`],
//! which adds one ring beyond the measured ones so that a texel tilted by up
//! to a ring spacing still interpolates rather than clamps. Encoding
//! ([`reparameterize`]) is the regularised inverse of that decode, per
//! texel: with `Q` the decode's interpolation and `P` the direct resampling
//! (local direction `u` reads the original at `R_x u`),
//! `A = argmin |Q A Q^T - B|^2 + lambda |A - P B P^T|^2`.
//! So `restore(reparameterize(b))` returns `b` up to `O(lambda)`, and the
//! error of a factorization of `A` reaches the original directions through
//! interpolation, which does not amplify it. The previous scheme (resample
//! forward, invert on decode) amplified the truncation error wherever the
//! forward resampling was ill-conditioned, and lost more to its
//! reparameterization round trip than a rank-8 factorization did.

use super::{AlignError, Frames};
use crate::btf::{Triangulation, DEFAULT_MEMORY_BUDGET};
use crate::sh::wigner::{mat_vec, transpose, Mat3};
use crate::{Btf, Direction, Sampling};
use nalgebra::DMatrix;
use rayon::prelude::*;

/// Weight of the direct resampling in [`reparameterize`]: it decides the
/// local samples that no measured direction reads (the extra ring, and
/// regions a large tilt rotates away) and damps the inverse where the decode
/// is ill-conditioned. Chosen on the synthetic and gravel BTFs of the truth
/// tests (0.002 and 0.05 both lose 10 to 15 points of compression gain at
/// rank 8).
pub const REPARAM_LAMBDA: f64 = 0.01;

/// The directions of the aligned BTF: `s` and one more ring, one ring
/// spacing beyond its outermost (at most 105 degrees), with as many
/// azimuths per unit of circumference as the outermost ring.
pub fn local_sampling(s: &Sampling) -> Sampling {
    let dirs = s.directions();
    let tmax = dirs.iter().map(|d| d.theta_deg).fold(0.0, f64::max);
    let outer: Vec<&Direction> = dirs.iter().filter(|d| d.theta_deg > tmax - 0.5).collect();
    let inner = dirs.iter().map(|d| d.theta_deg).filter(|&t| t <= tmax - 0.5).fold(f64::NEG_INFINITY, f64::max);
    let spacing = if inner.is_finite() { tmax - inner } else { tmax.max(15.0) };
    let theta = (tmax + spacing).min(105.0f64.max(tmax + 1.0));
    let scale = if tmax < 1.0 { 0.0 } else { theta.to_radians().sin() / tmax.to_radians().sin() };
    let count = ((outer.len() as f64 * scale).round() as usize).clamp(6, 720);
    let offset = outer.first().map_or(0.0, |d| d.phi_deg);
    let mut out = dirs.to_vec();
    out.extend((0..count).map(|k| Direction::new(theta, offset + k as f64 * 360.0 / count as f64)));
    Sampling::custom(&format!("{}+ring", s.name), out)
}

/// The sampling a [`local_sampling`] was made from: its outermost ring removed.
pub fn original_sampling(local: &Sampling) -> Option<Sampling> {
    let tmax = local.directions().iter().map(|d| d.theta_deg).fold(f64::NEG_INFINITY, f64::max);
    let dirs: Vec<Direction> = local.directions().iter().copied().filter(|d| d.theta_deg < tmax - 1e-9).collect();
    let name = local.name.strip_suffix("+ring").unwrap_or(&local.name);
    let s = Sampling::custom(name, dirs);
    (!s.is_empty() && local_sampling(&s).directions() == local.directions()).then_some(s)
}

pub(super) fn check(width: usize, height: usize, frames: &Frames) -> Result<(), AlignError> {
    if frames.width() != width || frames.height() != height {
        return Err(AlignError::FrameShape {
            frames_w: frames.width(),
            frames_h: frames.height(),
            btf_w: width,
            btf_h: height,
        });
    }
    if let Some(texel) = (0..frames.texels()).find(|&j| frames.raw(j).iter().any(|x| !x.is_finite())) {
        return Err(AlignError::BadFrame { texel });
    }
    Ok(())
}

/// Row-sparse interpolation: row `k` reads `tri` at `r points[k]`, a few
/// weighted samples (three inside a triangle).
#[derive(Clone, Debug)]
struct Interp {
    cols: usize,
    offsets: Vec<u32>,
    entries: Vec<(u32, f64)>,
}

impl Interp {
    fn new(tri: &Triangulation, points: &Sampling, r: &Mat3) -> Self {
        let mut offsets = vec![0u32];
        let mut entries = Vec::with_capacity(3 * points.len());
        for v in points.vectors() {
            entries.extend(tri.weights(mat_vec(r, *v)).into_iter().map(|(i, x)| (i as u32, x)));
            offsets.push(entries.len() as u32);
        }
        Interp { cols: tri.sampling().len(), offsets, entries }
    }

    fn rows(&self) -> usize {
        self.offsets.len() - 1
    }

    #[inline]
    fn row(&self, k: usize) -> &[(u32, f64)] {
        &self.entries[self.offsets[k] as usize..self.offsets[k + 1] as usize]
    }

    fn dense(&self) -> DMatrix<f64> {
        let mut m = DMatrix::zeros(self.rows(), self.cols);
        for k in 0..self.rows() {
            for &(i, x) in self.row(k) {
                m[(k, i as usize)] += x;
            }
        }
        m
    }
}

/// The decode of one texel with frame `R`: the local-frame data read at
/// `R^T w` for every measured view and light direction `w`, i.e.
/// `B = Q_v A Q_l^T`, applied sparsely (a few weights per row).
#[derive(Clone, Debug)]
pub(crate) struct TexelDecode {
    qv: Interp,
    ql: Interp,
}

impl TexelDecode {
    /// `local` triangulates the aligned samplings, `measured` are the
    /// directions decoded; lights share the views' rows when both agree.
    pub fn new(local: (&Triangulation, &Triangulation), measured: (&Sampling, &Sampling), r: &Mat3) -> Self {
        let rt = transpose(r);
        let qv = Interp::new(local.0, measured.0, &rt);
        let same = measured.0.directions() == measured.1.directions()
            && local.0.sampling().directions() == local.1.sampling().directions();
        let ql = if same { qv.clone() } else { Interp::new(local.1, measured.1, &rt) };
        TexelDecode { qv, ql }
    }

    /// Measured views and lights.
    pub fn measured(&self) -> (usize, usize) {
        (self.qv.rows(), self.ql.rows())
    }

    /// `out = Q_v s Q_l^T` (`s` is `mv x ml`, `tmp` `nv x ml`, `out` `nv x nl`).
    pub fn decode(&self, s: &[f64], tmp: &mut [f64], out: &mut [f64]) {
        let ((nv, nl), ml) = (self.measured(), self.ql.cols);
        for v in 0..nv {
            let t = &mut tmp[v * ml..(v + 1) * ml];
            t.fill(0.0);
            for &(i, w) in self.qv.row(v) {
                t.iter_mut().zip(&s[i as usize * ml..(i as usize + 1) * ml]).for_each(|(a, b)| *a += w * b);
            }
            for (l, x) in out[v * nl..(v + 1) * nl].iter_mut().enumerate() {
                *x = self.ql.row(l).iter().map(|&(i, w)| w * t[i as usize]).sum();
            }
        }
    }

    /// `out = Q_v^T r Q_l` (`r` is `nv x nl`, `tmp` `nv x ml`, `out` `mv x ml`).
    pub fn encode_t(&self, r: &[f64], tmp: &mut [f64], out: &mut [f64]) {
        let ((nv, nl), ml) = (self.measured(), self.ql.cols);
        out.fill(0.0);
        for v in 0..nv {
            let t = &mut tmp[v * ml..(v + 1) * ml];
            t.fill(0.0);
            for (l, &x) in r[v * nl..(v + 1) * nl].iter().enumerate() {
                for &(i, w) in self.ql.row(l) {
                    t[i as usize] += w * x;
                }
            }
            for &(i, w) in self.qv.row(v) {
                out[i as usize * ml..(i as usize + 1) * ml].iter_mut().zip(t.iter()).for_each(|(a, b)| *a += w * b);
            }
        }
    }

    /// The diagonal of `Q_v^T Q_v (x) Q_l^T Q_l`, as `mv x ml`.
    pub fn gram_diagonal(&self) -> Vec<f64> {
        let diag = |q: &Interp| {
            let mut d = vec![0.0; q.cols];
            for k in 0..q.rows() {
                for &(i, w) in q.row(k) {
                    d[i as usize] += w * w;
                }
            }
            d
        };
        let (dv, dl) = (diag(&self.qv), diag(&self.ql));
        dv.iter().flat_map(|a| dl.iter().map(move |b| a * b)).collect()
    }
}

/// `rows x cols` matrix whose row `k` interpolates `tri` at `r points[k]`.
fn interp_matrix(tri: &Triangulation, points: &Sampling, r: &Mat3) -> DMatrix<f64> {
    Interp::new(tri, points, r).dense()
}

/// Scatters per-texel `C x A` blocks into channel-major storage.
fn assemble(per: Vec<Vec<f32>>, texels: usize, channels: usize, a: usize) -> Vec<f32> {
    let mut data = vec![0.0f32; channels * texels * a];
    for (j, o) in per.iter().enumerate() {
        for c in 0..channels {
            data[(c * texels + j) * a..(c * texels + j + 1) * a].copy_from_slice(&o[c * a..(c + 1) * a]);
        }
    }
    data
}

/// Eigenvalues and eigenvectors of `q^T q` (faer's solver: nalgebra's
/// returned NaN on some of these Gram matrices).
fn gram_eigen(q: &DMatrix<f64>) -> Option<(Vec<f64>, DMatrix<f64>)> {
    let g = q.transpose() * q;
    let n = g.nrows();
    let (vals, vecs) = crate::linalg::sym_eigen(faer::Mat::from_fn(n, n, |i, k| g[(i, k)]).as_ref()).ok()?;
    let vecs = DMatrix::from_fn(n, n, |i, k| vecs[(i, k)]);
    (vals.iter().chain(vecs.iter()).all(|x| x.is_finite())).then_some((vals, vecs))
}

/// A row-major `V x L` reflectance function as a matrix, and back.
fn matrix(src: &[f32], rows: usize, cols: usize) -> DMatrix<f64> {
    DMatrix::from_fn(rows, cols, |v, l| src[v * cols + l] as f64)
}

fn put(m: &DMatrix<f64>, dst: &mut [f32]) {
    let cols = m.ncols();
    for (k, o) in dst.iter_mut().enumerate() {
        *o = m[(k / cols, k % cols)] as f32;
    }
}

/// The BTF expressed in the texels' local frames, on the
/// [`local_sampling`]s of its view and light samplings.
pub fn reparameterize(btf: &Btf, frames: &Frames) -> Result<Btf, AlignError> {
    reparameterize_within(btf, frames, REPARAM_LAMBDA, DEFAULT_MEMORY_BUDGET)
}

/// [`reparameterize`] with an explicit `lambda > 0`. Solved per texel in the
/// eigenbases of the decode's `Q_v^T Q_v` and `Q_l^T Q_l`:
/// `A = U_v [(U_v^T (Q_v^T B Q_l + lambda P_v B P_l^T) U_l) / (s_v s_l^T + lambda)] U_l^T`.
pub fn reparameterize_regularized(btf: &Btf, frames: &Frames, lambda: f64) -> Result<Btf, AlignError> {
    reparameterize_within(btf, frames, lambda, DEFAULT_MEMORY_BUDGET)
}

/// [`reparameterize_regularized`] refusing an output over `budget` bytes
/// before allocating it.
pub fn reparameterize_within(btf: &Btf, frames: &Frames, lambda: f64, budget: u64) -> Result<Btf, AlignError> {
    check(btf.width(), btf.height(), frames)?;
    let (views, lights) = (btf.views(), btf.lights());
    let (lv, ll) = (local_sampling(views), local_sampling(lights));
    let (to, from) =
        ((Triangulation::new(views), Triangulation::new(lights)), (Triangulation::new(&lv), Triangulation::new(&ll)));
    let (nv, nl, mv, ml) = (views.len(), lights.len(), lv.len(), ll.len());
    // Views and lights usually share a sampling: one decode matrix and eigenbasis then.
    let same = views.directions() == lights.directions();
    let (channels, texels) = (btf.channels(), btf.texels());
    let needed = Btf::bytes_needed(btf.width(), btf.height(), mv, ml, channels);
    if needed > budget {
        return Err(crate::BtfError::OverBudget { needed, budget }.into());
    }
    let per: Vec<Vec<f32>> = (0..texels)
        .into_par_iter()
        .map(|j| {
            let r = frames.rotation(j);
            let rt = transpose(&r);
            let (qv, pv) = (interp_matrix(&from.0, views, &rt), interp_matrix(&to.0, &lv, &r));
            let (ql, pl) = if same {
                (qv.clone(), pv.clone())
            } else {
                (interp_matrix(&from.1, lights, &rt), interp_matrix(&to.1, &ll, &r))
            };
            let mut out = vec![0.0f32; channels * mv * ml];
            let ev = gram_eigen(&qv);
            let el = if same { ev.clone() } else { gram_eigen(&ql) };
            let (Some(ev), Some(el)) = (ev, el) else {
                // No convergence: this texel keeps the direct resampling.
                for c in 0..channels {
                    let a = &pv * matrix(btf.reflectance(c, j), nv, nl) * pl.transpose();
                    put(&a, &mut out[c * mv * ml..(c + 1) * mv * ml]);
                }
                return out;
            };
            for c in 0..channels {
                let b = matrix(btf.reflectance(c, j), nv, nl);
                let rhs = qv.transpose() * &b * &ql + (&pv * &b * pl.transpose()) * lambda;
                let mut cm = ev.1.transpose() * rhs * &el.1;
                for v in 0..mv {
                    for l in 0..ml {
                        cm[(v, l)] /= ev.0[v].max(0.0) * el.0[l].max(0.0) + lambda;
                    }
                }
                put(&(&ev.1 * cm * el.1.transpose()), &mut out[c * mv * ml..(c + 1) * mv * ml]);
            }
            out
        })
        .collect();
    let data = assemble(per, texels, channels, mv * ml);
    Ok(Btf::from_data(btf.width(), btf.height(), channels, lv, ll, data)?)
}

/// Inverse of [`reparameterize`]: the aligned BTF (or a decoded
/// factorization of it) read at `R_x^T w` for every direction `w` of the
/// original samplings (the aligned ones without their extra ring).
pub fn restore(aligned: &Btf, frames: &Frames) -> Result<Btf, AlignError> {
    check(aligned.width(), aligned.height(), frames)?;
    let original = |s: &Sampling| original_sampling(s).ok_or(AlignError::LocalSampling { got: s.len() });
    let (views, lights) = (&original(aligned.views())?, &original(aligned.lights())?);
    let (from_v, from_l) = (Triangulation::new(aligned.views()), Triangulation::new(aligned.lights()));
    let (ml, nv, nl) = (aligned.lights().len(), views.len(), lights.len());
    let (channels, texels) = (aligned.channels(), aligned.texels());
    let per: Vec<Vec<f32>> = (0..texels)
        .into_par_iter()
        .map(|j| {
            let d = TexelDecode::new((&from_v, &from_l), (views, lights), &frames.rotation(j));
            let (mut tmp, mut b) = (vec![0.0; nv * ml], vec![0.0; nv * nl]);
            let mut out = vec![0.0f32; channels * nv * nl];
            for c in 0..channels {
                let a: Vec<f64> = aligned.reflectance(c, j).iter().map(|&x| x as f64).collect();
                d.decode(&a, &mut tmp, &mut b);
                out[c * nv * nl..(c + 1) * nv * nl].iter_mut().zip(&b).for_each(|(o, &x)| *o = x as f32);
            }
            out
        })
        .collect();
    let data = assemble(per, texels, channels, nv * nl);
    Ok(Btf::from_data(aligned.width(), aligned.height(), channels, views.clone(), lights.clone(), data)?)
}

/// Adds components kept in the measured frame (`FactorizeAligned`'s
/// `base`, decoded) to a [`restore`]d BTF of the same shape.
pub fn add_base(restored: &mut Btf, base: &Btf) -> Result<(), AlignError> {
    let shape = |b: &Btf| (b.width(), b.height(), b.channels(), b.views().len(), b.lights().len());
    if shape(restored) != shape(base) || restored.views() != base.views() || restored.lights() != base.lights() {
        let show = |b: &Btf| {
            format!(
                "{}x{} texels, {} channels, {} x {} directions",
                b.width(),
                b.height(),
                b.channels(),
                b.views().len(),
                b.lights().len()
            )
        };
        return Err(AlignError::BaseShape { base: show(base), restored: show(restored) });
    }
    restored.data_mut().iter_mut().zip(base.data()).for_each(|(x, y)| *x += y);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sh::wigner::{euler_zyz, IDENTITY};

    fn rms(a: &Btf, b: &Btf) -> f64 {
        let s: f64 = a.data().iter().zip(b.data()).map(|(p, q)| ((p - q) as f64).powi(2)).sum();
        (s / a.data().len() as f64).sqrt()
    }

    fn patterned(s: &Sampling, w: usize) -> Btf {
        let mut b = Btf::zeros(w, 1, 2, s.clone(), s.clone(), 1 << 26).unwrap();
        for (i, x) in b.data_mut().iter_mut().enumerate() {
            *x = 1.0 + (i as f32 * 0.37).sin();
        }
        b
    }

    #[test]
    fn the_local_sampling_adds_one_ring_beyond_the_outermost() {
        let s = Sampling::bonn81();
        let l = local_sampling(&s);
        assert_eq!(&l.directions()[..81], s.directions());
        let extra = &l.directions()[81..];
        assert_eq!(extra.len(), 25, "24 azimuths at 75 degrees, scaled by sin 90 / sin 75");
        assert!(extra.iter().all(|d| (d.theta_deg - 90.0).abs() < 1e-9));
        let one = Sampling::custom("one", vec![Direction::new(0.0, 0.0)]);
        assert_eq!(local_sampling(&one).len(), 7);
        for s in [s, one, Sampling::rings(5, 75.0), Sampling::dome151()] {
            assert_eq!(original_sampling(&local_sampling(&s)).unwrap(), s);
        }
        assert!(original_sampling(&Sampling::bonn81()).is_none(), "not a local sampling");
    }

    #[test]
    fn identity_frames_round_trip_exactly_and_shapes_are_checked() {
        let s = Sampling::rings(2, 60.0);
        let b = patterned(&s, 4);
        let f = Frames::from_rotations(4, 1, &[IDENTITY; 4]);
        let a = reparameterize(&b, &f).unwrap();
        assert_eq!(a.views().len(), local_sampling(&s).len());
        // The measured directions keep their values; the extra ring reads the outer one.
        for v in 0..s.len() {
            for l in 0..s.len() {
                assert!((a.get(1, 2, 0, v, l) - b.get(1, 2, 0, v, l)).abs() < 1e-5);
            }
        }
        assert!(rms(&restore(&a, &f).unwrap(), &b) < 1e-6);
        assert!(matches!(reparameterize(&b, &Frames::identity(3, 1)), Err(AlignError::FrameShape { .. })));
        assert!(matches!(restore(&b, &f), Err(AlignError::LocalSampling { .. })));
    }

    #[test]
    fn a_twist_by_a_sampling_symmetry_permutes_samples_exactly() {
        // rings(2, 60): 6 and 12 azimuths per ring, so a twist of 60 degrees maps
        // samples onto samples: the local sample at u is the original at R u.
        let s = Sampling::rings(2, 60.0);
        let b = patterned(&s, 1);
        let r = euler_zyz(std::f64::consts::FRAC_PI_3, 0.0, 0.0);
        let f = Frames::from_rotations(1, 1, &[r]);
        let a = reparameterize(&b, &f).unwrap();
        for v in 0..s.len() {
            let rv = s.nearest(mat_vec(&r, s.vector(v)));
            for l in 0..s.len() {
                let rl = s.nearest(mat_vec(&r, s.vector(l)));
                assert!((a.get(0, 0, 1, v, l) - b.get(0, 0, 1, rv, rl)).abs() < 1e-5);
            }
        }
        assert!(rms(&restore(&a, &f).unwrap(), &b) < 1e-5);
    }

    #[test]
    fn tilted_frames_round_trip_up_to_the_regularisation_and_errors_are_not_amplified() {
        // Tilts of 3 to 12 degrees stay inside the extra ring: the round trip is
        // exact up to O(lambda) (on this white-noise-like pattern in [0, 2], RMS 1.2:
        // measured 0.0053, 0.027 and 0.085 at lambda 1e-4, 1e-3, 1e-2); an error added to the aligned data reaches the original
        // directions through interpolation, so its RMS does not grow.
        let s = Sampling::rings(3, 60.0);
        let b = patterned(&s, 3);
        let rots = [
            euler_zyz(0.4, 3f64.to_radians(), -0.2),
            euler_zyz(2.0, 7f64.to_radians(), 0.5),
            euler_zyz(-1.0, 12f64.to_radians(), 0.0),
        ];
        let f = Frames::from_rotations(3, 1, &rots);
        let trip = |lambda| rms(&restore(&reparameterize_regularized(&b, &f, lambda).unwrap(), &f).unwrap(), &b);
        let (finer, fine, default) = (trip(1e-4), trip(1e-3), trip(REPARAM_LAMBDA));
        assert!(finer < 0.5 * fine && fine < 0.5 * default && default < 0.1, "{finer} {fine} {default}");
        let mut a = reparameterize(&b, &f).unwrap();
        let clean = restore(&a, &f).unwrap();
        let mut noise = 0.0f64;
        for (i, x) in a.data_mut().iter_mut().enumerate() {
            let e = 0.1 * ((i * 7919 % 1000) as f32 / 500.0 - 1.0);
            *x += e;
            noise += (e as f64).powi(2);
        }
        let noise = (noise / a.data().len() as f64).sqrt();
        let through = rms(&restore(&a, &f).unwrap(), &clean);
        assert!(through <= noise, "{through} > {noise}");
    }
}
