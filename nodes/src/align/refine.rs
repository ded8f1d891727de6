//! Local refinement of a grid rotation (dissertation sec. 5.1.3): a
//! Levenberg-Marquardt-damped Newton ascent of the factorized correlation
//! (eq. 5.13) over rotations `R exp([w]x)`, parameterised by the body-frame
//! rotation vector `w`, not by Euler angles, so it is regular at the poles.
//! Gradient and Hessian are exact: with the SH generators `G_k`,
//! `D(R exp(w)) = D(R) exp(sum w_k G_k)`, so every 2D factor
//! `x(w) = (D(R)^T b)^T exp(sum w_k G_k) a` has derivatives `p^T G_k a` and
//! `p^T (G_k G_l + G_l G_k)/2 a` at `w = 0`, with the reference-side vectors
//! precomputed once per reference.

use super::correlate::{dot, ShFactors};
use super::window::{Local, SampleWindow, SampledFactors};
use crate::sh::sh_len;
use crate::sh::wigner::{exp_so3, generators, mat_mul, real_wigner, Mat3, ShBlocks};

/// The reference with its generator images, shared by all texels.
#[derive(Clone, Debug)]
pub struct RefineReference {
    pub l_max: usize,
    pub k: usize,
    /// Per component and side (view, light): 10 vectors `a, G_x a, G_y a,
    /// G_z a, H_xx a, H_xy a, H_xz a, H_yy a, H_yz a, H_zz a`.
    view: Vec<Vec<Vec<f64>>>,
    light: Vec<Vec<Vec<f64>>>,
}

const PAIRS: [(usize, usize); 6] = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];

fn images(gens: &[ShBlocks; 3], a: &[f64]) -> Vec<Vec<f64>> {
    let n = a.len();
    let mut g = vec![vec![0.0; n]; 3];
    for k in 0..3 {
        gens[k].apply(a, &mut g[k]);
    }
    let mut out = vec![a.to_vec(), g[0].clone(), g[1].clone(), g[2].clone()];
    for &(k, l) in &PAIRS {
        let (mut x, mut y) = (vec![0.0; n], vec![0.0; n]);
        gens[k].apply(&g[l], &mut x);
        gens[l].apply(&g[k], &mut y);
        out.push(x.iter().zip(&y).map(|(p, q)| 0.5 * (p + q)).collect());
    }
    out
}

impl RefineReference {
    pub fn new(a: &ShFactors) -> Self {
        let gens = generators(a.l_max);
        Self {
            l_max: a.l_max,
            k: a.k,
            view: (0..a.k).map(|i| images(&gens, a.view_comp(i))).collect(),
            light: (0..a.k).map(|i| images(&gens, a.light_comp(i))).collect(),
        }
    }

    /// Generator image `t` (0: the function, 1..4: `G_x, G_y, G_z` applied,
    /// 4..10: the symmetrised second products) of component `k` of side
    /// `side` (0 view, 1 light).
    pub fn image(&self, side: usize, k: usize, t: usize) -> &[f64] {
        if side == 0 {
            &self.view[k][t]
        } else {
            &self.light[k][t]
        }
    }

    /// Correlation, gradient and Hessian at `w = 0` for texel functions
    /// already rotated back by `D(R)^T`.
    fn local_model(&self, p: &ShFactors) -> (f64, [f64; 3], [[f64; 3]; 3]) {
        let mut f = 0.0;
        let mut g = [0.0; 3];
        let mut h = [[0.0; 3]; 3];
        let mut x = [0.0; 10];
        let mut y = [0.0; 10];
        for i in 0..self.k {
            for j in 0..p.k {
                let (pv, pl) = (p.view_comp(j), p.light_comp(j));
                for t in 0..10 {
                    x[t] = dot(pv, &self.view[i][t]);
                    y[t] = dot(pl, &self.light[i][t]);
                }
                f += x[0] * y[0];
                for k in 0..3 {
                    g[k] += x[1 + k] * y[0] + x[0] * y[1 + k];
                }
                for (t, &(k, l)) in PAIRS.iter().enumerate() {
                    let v = x[4 + t] * y[0] + x[1 + k] * y[1 + l] + x[1 + l] * y[1 + k] + x[0] * y[4 + t];
                    h[k][l] += v;
                    if k != l {
                        h[l][k] += v;
                    }
                }
            }
        }
        (f, g, h)
    }

    /// Correlation, gradient and Hessian of texel `b` at rotation `r`.
    pub fn evaluate(&self, b: &ShFactors, r: &Mat3) -> (f64, [f64; 3], [[f64; 3]; 3]) {
        let d = real_wigner(self.l_max, r);
        self.local_model(&b.rotated(&d, true))
    }
}

/// Solves the symmetric 3x3 system `m x = g` by Cholesky; `None` unless
/// `m` is positive definite.
pub(super) fn solve_spd(m: &[[f64; 3]; 3], g: [f64; 3]) -> Option<[f64; 3]> {
    let mut l = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..=i {
            let mut s = m[i][j];
            s -= (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                if s <= 0.0 || !s.is_finite() {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0; 3];
    for i in 0..3 {
        let mut s = g[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    let mut x = [0.0; 3];
    for i in (0..3).rev() {
        let mut s = y[i];
        for k in i + 1..3 {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    Some(x)
}

/// Outcome of [`refine_rotation`].
#[derive(Clone, Copy, Debug)]
pub struct Refined {
    pub rotation: Mat3,
    pub correlation: f64,
    pub iterations: usize,
}

/// Damped Newton (Levenberg-Marquardt) ascent of an objective over
/// rotations `R exp([w]x)`. `eval(R)` returns the objective with its
/// gradient and Hessian at `w = 0` and the correlation to report, or `None`
/// where the objective is undefined (then the step is rejected). Never
/// decreases the objective; the step is capped at 0.3 rad, so flat
/// directions (a free twist of an isotropic function) do not move the frame.
fn ascend(start: &Mat3, max_iterations: usize, eval: impl Fn(&Mat3) -> Option<(Local, f64)>) -> Option<Refined> {
    let mut r = *start;
    let ((mut f, mut g, mut h), mut c) = eval(&r)?;
    let scale = h.iter().flatten().map(|x| x.abs()).fold(0.0, f64::max).max(f64::MIN_POSITIVE);
    let mut lambda = 1e-3 * scale;
    let mut it = 0;
    while it < max_iterations {
        it += 1;
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = -h[i][j];
            }
            m[i][i] += lambda;
        }
        let Some(mut w) = solve_spd(&m, g) else {
            lambda = (lambda * 10.0).max(1e-12 * scale);
            if lambda > 1e12 * scale {
                break;
            }
            continue;
        };
        let norm = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        if !norm.is_finite() {
            break;
        }
        if norm > 0.3 {
            w.iter_mut().for_each(|x| *x *= 0.3 / norm);
        }
        let cand = mat_mul(&r, &exp_so3(w));
        match eval(&cand) {
            Some(((fc, gc, hc), cc)) if fc > f => {
                r = cand;
                (f, g, h, c) = (fc, gc, hc, cc);
                lambda = (lambda / 3.0).max(1e-9 * scale);
                if norm < 1e-8 {
                    break;
                }
            }
            _ => {
                lambda *= 10.0;
                if norm < 1e-10 || lambda > 1e12 * scale {
                    break;
                }
            }
        }
    }
    Some(Refined { rotation: r, correlation: c, iterations: it })
}

/// Refines `start` to a local maximum of the correlation of `b` with the
/// reference (eq. 5.13, unnormalised).
pub fn refine_rotation(reference: &RefineReference, b: &ShFactors, start: &Mat3, max_iterations: usize) -> Refined {
    assert_eq!(sh_len(reference.l_max), sh_len(b.l_max));
    ascend(start, max_iterations, |r| {
        let local = reference.evaluate(b, r);
        Some((local, local.0))
    })
    .expect("the unnormalised objective is always defined")
}

/// Log of the window-normalised correlation `C / sqrt(E_a E_b)` (see
/// [`super::window`]) with gradient and Hessian; `None` unless `C`, `E_a`
/// and `E_b` are positive.
pub fn log_ncc(
    reference: &RefineReference,
    a_s: &SampledFactors,
    b: &ShFactors,
    b_s: &SampledFactors,
    win: &SampleWindow,
    r: &Mat3,
) -> Option<(Local, f64)> {
    let (n, gn, hn) = reference.evaluate(b, r);
    let (ea, ga, ha) = win.reference_energy(a_s, r);
    let (eb, gb, hb) = win.texel_energy(b_s, r);
    if !(n > 0.0 && ea > 0.0 && eb > 0.0 && n.is_finite() && ea.is_finite() && eb.is_finite()) {
        return None;
    }
    let f = n.ln() - 0.5 * ea.ln() - 0.5 * eb.ln();
    let mut g = [0.0; 3];
    let mut h = [[0.0; 3]; 3];
    for i in 0..3 {
        g[i] = gn[i] / n - 0.5 * ga[i] / ea - 0.5 * gb[i] / eb;
        for j in 0..3 {
            h[i][j] = hn[i][j] / n
                - gn[i] * gn[j] / (n * n)
                - 0.5 * (ha[i][j] / ea - ga[i] * ga[j] / (ea * ea))
                - 0.5 * (hb[i][j] / eb - gb[i] * gb[j] / (eb * eb));
        }
    }
    Some(((f, g, h), n))
}

/// Refines `start` to a local maximum of the window-normalised correlation
/// ([`log_ncc`]); falls back to [`refine_rotation`] where it is undefined
/// (a correlation that is not positive at the start).
pub fn refine_rotation_windowed(
    reference: &RefineReference,
    a_s: &SampledFactors,
    b: &ShFactors,
    b_s: &SampledFactors,
    win: &SampleWindow,
    start: &Mat3,
    max_iterations: usize,
) -> Refined {
    ascend(start, max_iterations, |r| log_ncc(reference, a_s, b, b_s, win, r))
        .unwrap_or_else(|| refine_rotation(reference, b, start, max_iterations))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::sh::wigner::{rotation_angle, transpose};

    #[test]
    fn refinement_finds_the_true_rotation_from_a_nearby_start() {
        let l = 6;
        let n = sh_len(l);
        let mut rng = Rng::new(31);
        let a = ShFactors {
            l_max: l,
            k: 2,
            view: (0..2 * n).map(|_| rng.normal()).collect(),
            light: (0..2 * n).map(|_| rng.normal()).collect(),
        };
        let truth = exp_so3([0.2, 0.9, -0.4]);
        let b = a.rotated(&real_wigner(l, &truth), false);
        let reference = RefineReference::new(&a);
        let start = mat_mul(&truth, &exp_so3([0.08, -0.05, 0.06]));
        let out = refine_rotation(&reference, &b, &start, 30);
        let err = rotation_angle(&mat_mul(&transpose(&out.rotation), &truth));
        assert!(err < 1e-6, "angle error {err}");
        // Also through the pole: truth with zero tilt.
        let truth = exp_so3([0.0, 0.0, 0.7]);
        let b = a.rotated(&real_wigner(l, &truth), false);
        let out = refine_rotation(&reference, &b, &exp_so3([0.05, 0.05, 0.6]), 30);
        assert!(rotation_angle(&mat_mul(&transpose(&out.rotation), &truth)) < 1e-6);
    }

    #[test]
    fn analytic_gradient_matches_finite_differences() {
        let l = 4;
        let n = sh_len(l);
        let mut rng = Rng::new(32);
        let mk = |rng: &mut Rng| ShFactors {
            l_max: l,
            k: 2,
            view: (0..2 * n).map(|_| rng.normal()).collect(),
            light: (0..2 * n).map(|_| rng.normal()).collect(),
        };
        let (a, b) = (mk(&mut rng), mk(&mut rng));
        let reference = RefineReference::new(&a);
        let r = exp_so3([0.4, -0.3, 1.0]);
        let (_, g, h) = reference.evaluate(&b, &r);
        let eps = 1e-5;
        for k in 0..3 {
            let mut w = [0.0; 3];
            w[k] = eps;
            let (fp, gp, _) = reference.evaluate(&b, &mat_mul(&r, &exp_so3(w)));
            w[k] = -eps;
            let (fm, gm, _) = reference.evaluate(&b, &mat_mul(&r, &exp_so3(w)));
            let fd = (fp - fm) / (2.0 * eps);
            assert!((fd - g[k]).abs() < 1e-6 * (1.0 + g[k].abs()), "g[{k}] {fd} vs {}", g[k]);
            // The Hessian of f(R exp(w)) at 0 is symmetric; its rows are the
            // derivatives of the gradient up to the Lie bracket term, which
            // vanishes on the diagonal.
            let hd = (gp[k] - gm[k]) / (2.0 * eps);
            assert!((hd - h[k][k]).abs() < 1e-5 * (1.0 + h[k][k].abs()), "h[{k}][{k}] {hd} vs {}", h[k][k]);
        }
    }
}
