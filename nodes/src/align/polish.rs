//! Sample-domain refinement: the window-consistent correlation of a
//! texel with the reference, evaluated where the texel was measured.
//!
//! The SH correlation of eq. 5.13 compares two band-limited projections,
//! each cut at its own horizon; the cuts are shared by all texels in the
//! BTF's frame, so its maximum is pulled towards "no tilt" (see
//! [`super::window`]). Here the texel is used only at its samples `w_v, w_l`
//! (no projection, no horizon of its own), the reference is evaluated at
//! `R^T w` from its SH factors, and only where `R^T w` lies inside the
//! reference's trusted cap (a smooth step on `cos theta`). The objective is
//! the normalised correlation over those samples,
//! `NCC(R) = N / sqrt(E_a E_b)`, `N = sum m b a_R`, `E_a = sum m a_R^2`,
//! `E_b = sum m b^2`, `m = w_v w_l s(R^T w_v) s(R^T w_l)`: numerator and
//! energies are sums over the same samples, so `NCC <= 1` with equality
//! exactly at `b = c a_R` (Cauchy-Schwarz), which the SH version lacked.
//!
//! It is maximised by variable-projection Gauss-Newton with
//! Levenberg-Marquardt damping on `min_c sum m (b - c a_R)^2` with the mask
//! frozen within a step; a step is kept only if the true `NCC` (with the
//! mask at the new rotation) grows. Everything is separable into view and
//! light sums over the rank-`K` factors, so one evaluation costs
//! `O(K L^3 + K n (V + L))`.

use super::refine::{solve_spd, RefineReference};
use super::window::{SampleWindow, SampledFactors};
use crate::sh::sh_len;
use crate::sh::wigner::{exp_so3, mat_mul, real_wigner, Mat3};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// Outcome of [`polish_rotation`].
#[derive(Clone, Copy, Debug)]
pub struct Polished {
    pub rotation: Mat3,
    /// Sample-domain normalised correlation at `rotation` (0 if undefined).
    pub ncc: f64,
    pub iterations: usize,
}

/// The reference as the polishing reads it: per side, for every component
/// `k`, its SH coefficients and their three generator images (`a, G_x a,
/// G_y a, G_z a`), stacked once so each evaluation rotates one block.
pub struct PolishReference {
    l_max: usize,
    k: usize,
    sides: [Vec<f64>; 2],
}

impl PolishReference {
    pub fn new(r: &RefineReference) -> Self {
        let stack =
            |side| (0..r.k).flat_map(|k| (0..4).flat_map(move |t| r.image(side, k, t).iter().copied())).collect();
        Self { l_max: r.l_max, k: r.k, sides: [stack(0), stack(1)] }
    }
}

/// Per-side scratch: the mask weights, the reference factors and their
/// three rotation derivatives at the samples, and the texel factors.
#[derive(Default)]
pub struct PolishWorkspace {
    wv: Vec<f64>,
    wl: Vec<f64>,
    rotated: Vec<f64>,
    view: Vec<f64>,
    light: Vec<f64>,
    gv: Vec<f64>,
    gl: Vec<f64>,
    scaled: Vec<f64>,
}

/// Smooth step from 0 (at `z <= c0 - h`) to 1 (at `z >= c0 + h`).
fn step(z: f64, c0: f64, h: f64) -> f64 {
    let t = ((z - c0 + h) / (2.0 * h)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// The sums of one evaluation.
struct Sums {
    n: f64,
    ea: f64,
    eb: f64,
    /// dN / dw.
    dn: [f64; 3],
    /// (1/2) dE_a / dw.
    u: [f64; 3],
    /// Gauss-Newton matrix `sum m (d a_R)(d a_R)^T`.
    m: [[f64; 3]; 3],
}

impl Sums {
    fn ncc(&self) -> f64 {
        if self.n > 0.0 && self.ea > 0.0 && self.eb > 0.0 {
            self.n / (self.ea * self.eb).sqrt()
        } else {
            0.0
        }
    }
}

/// Evaluates reference values and derivatives at the samples of one side:
/// `out[(4k + t) * S + s]`, `t = 0` the value, `t = 1..4` the derivative
/// along body-frame axis `t - 1`.
fn side_values(y: &[f64], n: usize, rotated: &[f64], vectors: usize, out: &mut Vec<f64>) {
    let s = y.len() / n;
    out.clear();
    out.resize(vectors * s, 0.0);
    let dst = MatMut::from_row_major_slice_mut(&mut out[..], vectors, s);
    let (c, yv) = (MatRef::from_row_major_slice(rotated, vectors, n), MatRef::from_row_major_slice(y, s, n));
    matmul(dst, Accum::Replace, c, yv.transpose(), 1.0, Par::Seq);
}

/// Weighted Gram matrix of `count` vectors of length `s` (row-major
/// `count x count`); `scratch` receives the vectors scaled by `sqrt(w)`.
fn gram(vectors: &[f64], count: usize, s: usize, w: &[f64], scratch: &mut Vec<f64>, out: &mut Vec<f64>) {
    scratch.clear();
    scratch.extend(vectors[..count * s].chunks_exact(s).flat_map(|v| v.iter().zip(w).map(|(x, ww)| x * ww.sqrt())));
    out.clear();
    out.resize(count * count, 0.0);
    let a = MatRef::from_row_major_slice(&scratch[..], count, s);
    matmul(
        MatMut::from_row_major_slice_mut(&mut out[..], count, count),
        Accum::Replace,
        a,
        a.transpose(),
        1.0,
        Par::Seq,
    );
}

/// Copies the `k` texel components of one side after the reference block.
fn append_texel(out: &mut Vec<f64>, texel: &[f32]) {
    out.extend(texel.iter().map(|&x| x as f64));
}

/// One evaluation at rotation `r` with the trusted cap `cos theta >= c0`.
fn evaluate(
    reference: &PolishReference,
    b: &SampledFactors,
    win: &SampleWindow,
    r: &Mat3,
    c0: f64,
    ws: &mut PolishWorkspace,
) -> Sums {
    let ka = reference.k;
    let kb = b.k;
    let n = sh_len(reference.l_max);
    let d = real_wigner(reference.l_max, r);
    let vectors = 4 * ka;
    let (nv, nl) = (win.views.dirs.len(), win.lights.dirs.len());
    // Column 2 of R: the reference's normal in the BTF frame.
    let normal = [r[0][2], r[1][2], r[2][2]];
    let h = 0.5 * win.half_width;
    let weights = |q: &crate::sh::Quadrature, out: &mut Vec<f64>| {
        out.clear();
        out.extend(
            q.dirs
                .iter()
                .zip(&q.weights)
                .map(|(w, a)| a * step(w[0] * normal[0] + w[1] * normal[1] + w[2] * normal[2], c0, h)),
        );
    };
    let count = vectors + kb;
    let PolishWorkspace { wv, wl, rotated, view, light, gv, gl, scaled } = ws;
    weights(&win.views, wv);
    weights(&win.lights, wl);
    for (side, (y, s, texel, values, g, w)) in [
        (0, (win.basis_views(), nv, &b.view, view, &mut *gv, &*wv)),
        (1, (win.basis_lights(), nl, &b.light, light, &mut *gl, &*wl)),
    ] {
        rotated.clear();
        rotated.resize(vectors * n, 0.0);
        for (src, dst) in reference.sides[side].chunks_exact(n).zip(rotated.chunks_exact_mut(n)) {
            d.apply(src, dst);
        }
        side_values(y, n, rotated, vectors, values);
        append_texel(values, &texel[..kb * s]);
        gram(values, count, s, w, scaled, g);
    }
    let (gv, gl) = (&*gv, &*gl);
    let at = |g: &[f64], i: usize, j: usize| g[i * count + j];
    let a = |k: usize| 4 * k;
    let da = |k: usize, i: usize| 4 * k + 1 + i;
    let p = |j: usize| vectors + j;
    let mut out = Sums { n: 0.0, ea: 0.0, eb: 0.0, dn: [0.0; 3], u: [0.0; 3], m: [[0.0; 3]; 3] };
    for j in 0..kb {
        for k in 0..ka {
            out.n += at(gv, p(j), a(k)) * at(gl, p(j), a(k));
            for i in 0..3 {
                out.dn[i] += at(gv, p(j), da(k, i)) * at(gl, p(j), a(k)) + at(gv, p(j), a(k)) * at(gl, p(j), da(k, i));
            }
        }
        for j2 in 0..kb {
            out.eb += at(gv, p(j), p(j2)) * at(gl, p(j), p(j2));
        }
    }
    for k in 0..ka {
        for k2 in 0..ka {
            let (vv, ll) = (at(gv, a(k), a(k2)), at(gl, a(k), a(k2)));
            out.ea += vv * ll;
            for i in 0..3 {
                out.u[i] += at(gv, da(k, i), a(k2)) * ll + vv * at(gl, da(k, i), a(k2));
                for jj in 0..3 {
                    out.m[i][jj] += at(gv, da(k, i), da(k2, jj)) * ll
                        + at(gv, da(k, i), a(k2)) * at(gl, a(k), da(k2, jj))
                        + at(gv, a(k), da(k2, jj)) * at(gl, da(k, i), a(k2))
                        + vv * at(gl, da(k, i), da(k2, jj));
                }
            }
        }
    }
    out
}

/// Solves `(h + lambda diag(h)) x = g` for a 3x3 symmetric `h`.
fn solve_damped(h: &[[f64; 3]; 3], g: [f64; 3], lambda: f64) -> Option<[f64; 3]> {
    let scale = (0..3).map(|i| h[i][i]).fold(0.0, f64::max).max(f64::MIN_POSITIVE);
    let mut m = *h;
    for (i, row) in m.iter_mut().enumerate() {
        row[i] += lambda * (h[i][i] + 1e-9 * scale);
    }
    solve_spd(&m, g)
}

/// Refines `start` to a local maximum of the sample-domain normalised
/// correlation of the texel `b` (factors at its samples) with the
/// reference, trusting the reference inside `cos theta >= cap_cos` of its
/// frame. Never lowers the objective; returns `start` with `ncc = 0` where
/// the objective is undefined (no overlap, zero functions).
pub fn polish_rotation(
    reference: &PolishReference,
    b: &SampledFactors,
    win: &SampleWindow,
    start: &Mat3,
    cap_cos: f64,
    max_iterations: usize,
    ws: &mut PolishWorkspace,
) -> Polished {
    let mut r = *start;
    let mut cur = evaluate(reference, b, win, &r, cap_cos, ws);
    let mut f = cur.ncc();
    if f <= 0.0 || !f.is_finite() {
        return Polished { rotation: r, ncc: 0.0, iterations: 0 };
    }
    let mut lambda = 1e-3;
    let mut it = 0;
    while it < max_iterations {
        it += 1;
        // Variable projection: c = N / E_a, reduced system
        // (M - u u^T / E_a) dw = dN / c - u.
        let c = cur.n / cur.ea;
        let h: [[f64; 3]; 3] =
            std::array::from_fn(|i| std::array::from_fn(|j| cur.m[i][j] - cur.u[i] * cur.u[j] / cur.ea));
        let g: [f64; 3] = std::array::from_fn(|i| cur.dn[i] / c - cur.u[i]);
        let Some(mut w) = solve_damped(&h, g, lambda) else {
            lambda *= 10.0;
            if lambda > 1e8 {
                break;
            }
            continue;
        };
        let norm = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        if !norm.is_finite() {
            break;
        }
        if norm > 0.2 {
            w.iter_mut().for_each(|x| *x *= 0.2 / norm);
        }
        let cand = mat_mul(&r, &exp_so3(w));
        let next = evaluate(reference, b, win, &cand, cap_cos, ws);
        let fc = next.ncc();
        if fc > f && fc.is_finite() {
            r = cand;
            f = fc;
            cur = next;
            lambda = (lambda / 4.0).max(1e-9);
            // 1e-4 rad is 0.006 degrees, far below what the samples resolve.
            if norm < 1e-4 {
                break;
            }
        } else {
            lambda *= 8.0;
            if norm < 1e-7 || lambda > 1e8 {
                break;
            }
        }
    }
    Polished { rotation: r, ncc: f, iterations: it }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::align::correlate::ShFactors;
    use crate::rng::Rng;
    use crate::sh::eval_basis;
    use crate::sh::wigner::{rotation_angle, transpose};
    use crate::Sampling;

    /// A smooth anisotropic band-limited 4D function, as SH factors.
    fn reference(l: usize, rng: &mut Rng) -> ShFactors {
        let n = sh_len(l);
        let mut f = ShFactors::zeros(l, 2);
        for i in 0..2 {
            for c in 0..n {
                let band = (c as f64).sqrt().floor();
                f.view[i * n + c] = rng.normal() / (1.0 + band * band);
                f.light[i * n + c] = rng.normal() / (1.0 + band * band);
            }
        }
        f
    }

    /// The texel `b = R a` known only at the samples (its exact values,
    /// factorized by sampling each factor).
    fn sampled(a: &ShFactors, r: &Mat3, s: &Sampling) -> SampledFactors {
        let n = sh_len(a.l_max);
        let rotated = a.rotated(&real_wigner(a.l_max, r), false);
        let mut y = vec![0.0; n];
        let mut out = SampledFactors::zeros(a.k, s.len(), s.len());
        for v in 0..s.len() {
            eval_basis(a.l_max, s.vector(v), &mut y);
            for k in 0..a.k {
                out.view[k * s.len() + v] = y.iter().zip(rotated.view_comp(k)).map(|(p, q)| p * q).sum::<f64>() as f32;
                out.light[k * s.len() + v] =
                    y.iter().zip(rotated.light_comp(k)).map(|(p, q)| p * q).sum::<f64>() as f32;
            }
        }
        out
    }

    #[test]
    fn polishing_recovers_an_exact_rotation_of_a_windowed_function() {
        let l = 6;
        let mut rng = Rng::new(71);
        let a = reference(l, &mut rng);
        let s = Sampling::rings(6, 75.0);
        let win = SampleWindow::new(l, &s, &s);
        let prep = PolishReference::new(&RefineReference::new(&a));
        let mut ws = PolishWorkspace::default();
        for (truth, start) in [
            (exp_so3([0.2, -0.15, 0.6]), exp_so3([0.3, -0.05, 0.5])),
            (exp_so3([0.0, 0.0, 0.0]), exp_so3([0.08, 0.05, -0.1])),
            (exp_so3([0.3, 0.1, -2.0]), exp_so3([0.22, 0.2, -1.9])),
        ] {
            let b = sampled(&a, &truth, &s);
            let out = polish_rotation(&prep, &b, &win, &start, 0.2, 40, &mut ws);
            let err = rotation_angle(&mat_mul(&transpose(&out.rotation), &truth)).to_degrees();
            assert!(err < 0.05, "error {err} deg, ncc {}", out.ncc);
            assert!(out.ncc > 0.999_99, "ncc {}", out.ncc);
        }
        // Zero texel: undefined, start returned.
        let zero = SampledFactors::zeros(2, s.len(), s.len());
        let out = polish_rotation(&prep, &zero, &win, &exp_so3([0.1, 0.0, 0.0]), 0.2, 10, &mut ws);
        assert_eq!(out.ncc, 0.0);
        assert_eq!(out.rotation, exp_so3([0.1, 0.0, 0.0]));
    }

    #[test]
    fn gauss_newton_sums_match_finite_differences() {
        let l = 4;
        let mut rng = Rng::new(72);
        let a = reference(l, &mut rng);
        let s = Sampling::rings(4, 75.0);
        let win = SampleWindow::new(l, &s, &s);
        let prep = PolishReference::new(&RefineReference::new(&a));
        let b = sampled(&reference(l, &mut rng), &exp_so3([0.1, 0.2, 0.3]), &s);
        let mut ws = PolishWorkspace::default();
        // No cap (c0 far below -1): the mask is constant, so N and E_a are
        // smooth and their derivatives must match central differences.
        let r = exp_so3([0.3, -0.2, 0.5]);
        let at = |r: &Mat3, ws: &mut PolishWorkspace| evaluate(&prep, &b, &win, r, -10.0, ws);
        let base = at(&r, &mut ws);
        let eps = 1e-6;
        for i in 0..3 {
            let mut w = [0.0; 3];
            w[i] = eps;
            let p = at(&mat_mul(&r, &exp_so3(w)), &mut ws);
            w[i] = -eps;
            let m = at(&mat_mul(&r, &exp_so3(w)), &mut ws);
            let dn = (p.n - m.n) / (2.0 * eps);
            let dea = (p.ea - m.ea) / (2.0 * eps);
            assert!((dn - base.dn[i]).abs() < 1e-6 * (1.0 + dn.abs()), "dN[{i}] {dn} vs {}", base.dn[i]);
            assert!((0.5 * dea - base.u[i]).abs() < 1e-6 * (1.0 + dea.abs()), "dEa[{i}] {dea} vs {}", base.u[i]);
        }
        // The Gauss-Newton matrix is the Gram of the derivatives: symmetric PSD.
        for i in 0..3 {
            assert!(base.m[i][i] >= 0.0);
            for j in 0..3 {
                assert!((base.m[i][j] - base.m[j][i]).abs() < 1e-9 * (1.0 + base.m[i][j].abs()));
            }
        }
    }
}
