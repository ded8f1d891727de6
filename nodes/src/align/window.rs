//! Window-normalised correlation (the fix of the window bias of eq. 5.13).
//!
//! A BTF measures every texel only on the upper hemisphere `W` of its own
//! frame, and the reference is known only on the hemisphere of its frame.
//! The plain correlation `C(R) = <b, R a>` integrates over the overlap
//! `m_R = W . (R W)` of the two windows, and the overlap shrinks as `R`
//! tilts: its maximum drifts towards orientations that keep more of the
//! functions inside the window, even for exact rotated copies. Normalising
//! by the energies *inside the same overlap*,
//! `NCC(R) = C(R) / sqrt(E_a(R) E_b(R))`, `E_b = int m_R b^2`,
//! `E_a = int m_R (R a)^2`, restores Cauchy-Schwarz: `NCC <= 1` with
//! equality exactly where `b = R a` on the overlap (masked normalised cross
//! correlation, here on the rotation group).
//!
//! The energies are sums over the measured samples (solid-angle weights),
//! computed from each function's sampled rank-`K` factors, so they cost
//! `O((V + L) K^2)` per rotation and have exact derivatives. The window is
//! a smooth step across the horizon (half-width [`SampleWindow::half_width`]):
//! a hard cut would make the energies jump whenever a sample crosses the
//! horizon, and a sample near the horizon stands for a patch that straddles
//! it anyway.
//!
//! Measured (ignored tests in `truth_tests`, rings(5, 75) sampling, L = 8):
//! the numerator is the SH correlation while the energies are sample sums,
//! and the two approximations disagree by more than the window bias they
//! were meant to remove (the normalised correlation at the true rotation is
//! lower than at the found one), so frames came out worse (synthetic
//! normal median 11.5 deg against 3.6 deg plain). Hence off by default
//! (`AlignParams::window_normalized`); a consistent version needs the
//! numerator on the samples too.

use crate::sh::wigner::{mat_vec, Mat3};
use crate::sh::{eval_basis, sh_len, Quadrature};
use crate::Sampling;

/// A function's rank-`K` factors at the sample directions: `f(v, l) =
/// sum_j view[j * V + v] * light[j * L + l]` (the factors before SH projection).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SampledFactors {
    pub k: usize,
    pub view: Vec<f32>,
    pub light: Vec<f32>,
}

impl SampledFactors {
    pub fn zeros(k: usize, views: usize, lights: usize) -> Self {
        Self { k, view: vec![0.0; k * views], light: vec![0.0; k * lights] }
    }
}

/// Value, gradient and Hessian over the body-frame rotation vector.
pub type Local = (f64, [f64; 3], [[f64; 3]; 3]);

/// The sample directions and solid angles of a BTF's view and light
/// samplings, with their SH basis values (for evaluating SH tensors at the
/// samples), and the smooth horizon window.
#[derive(Clone, Debug)]
pub struct SampleWindow {
    pub l_max: usize,
    pub views: Quadrature,
    pub lights: Quadrature,
    /// Half-width of the smooth step across the horizon, in `cos theta`. Default 0.15 (~9 degrees).
    pub half_width: f64,
    /// `Y_lm` at the view directions, `V x sh_len`.
    yv: Vec<f64>,
    yl: Vec<f64>,
}

fn basis_matrix(l_max: usize, dirs: &[[f64; 3]]) -> Vec<f64> {
    let n = sh_len(l_max);
    let mut y = vec![0.0; dirs.len() * n];
    for (d, row) in dirs.iter().zip(y.chunks_exact_mut(n)) {
        eval_basis(l_max, *d, row);
    }
    y
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

const E: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
const PAIRS: [(usize, usize); 6] = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];

/// Smooth step `s(z)` from 0 (below `-h`) to 1 (above `h`) with its first
/// two derivatives.
fn step(z: f64, h: f64) -> (f64, f64, f64) {
    let t = (z + h) / (2.0 * h);
    if t <= 0.0 {
        (0.0, 0.0, 0.0)
    } else if t >= 1.0 {
        (1.0, 0.0, 0.0)
    } else {
        (t * t * (3.0 - 2.0 * t), 6.0 * t * (1.0 - t) / (2.0 * h), (6.0 - 12.0 * t) / (4.0 * h * h))
    }
}

impl SampleWindow {
    pub fn new(l_max: usize, views: &Sampling, lights: &Sampling) -> Self {
        let (views, lights) = (Quadrature::for_sampling(views), Quadrature::for_sampling(lights));
        let yv = basis_matrix(l_max, &views.dirs);
        let yl = basis_matrix(l_max, &lights.dirs);
        Self { l_max, views, lights, half_width: 0.15, yv, yl }
    }

    /// `Y_lm` at the view samples, row-major `V x sh_len`.
    pub fn basis_views(&self) -> &[f64] {
        &self.yv
    }

    /// `Y_lm` at the light samples, row-major `L x sh_len`.
    pub fn basis_lights(&self) -> &[f64] {
        &self.yl
    }

    /// Window values `s(w_i . n)` of one side with derivatives, for the
    /// direction `n(w) = M exp(sigma [w]x) u`: per sample 10 numbers
    /// (value, gradient, Hessian in [`PAIRS`] order).
    fn side_weights(&self, dirs: &[[f64; 3]], m: &Mat3, u: [f64; 3], sigma: f64, out: &mut Vec<[f64; 10]>) {
        let n0 = mat_vec(m, u);
        let d: [[f64; 3]; 3] = std::array::from_fn(|k| {
            let v = mat_vec(m, cross(E[k], u));
            [sigma * v[0], sigma * v[1], sigma * v[2]]
        });
        let hh: [[f64; 3]; 6] = std::array::from_fn(|t| {
            let (k, l) = PAIRS[t];
            let a = cross(E[k], cross(E[l], u));
            let b = cross(E[l], cross(E[k], u));
            mat_vec(m, [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), 0.5 * (a[2] + b[2])])
        });
        out.clear();
        for w in dirs {
            let (s, s1, s2) = step(dot3(*w, n0), self.half_width);
            let dz = [dot3(*w, d[0]), dot3(*w, d[1]), dot3(*w, d[2])];
            let mut o = [0.0; 10];
            o[0] = s;
            for k in 0..3 {
                o[1 + k] = s1 * dz[k];
            }
            for (t, &(k, l)) in PAIRS.iter().enumerate() {
                o[4 + t] = s2 * dz[k] * dz[l] + s1 * dot3(*w, hh[t]);
            }
            out.push(o);
        }
    }

    /// `E = sum_{v,l} w_v w_l f(v,l)^2 s(w_v . n) s(w_l . n)` with
    /// `n(w) = M exp(sigma [w]x) u`, and its derivatives at `w = 0`.
    fn energy(&self, f: &SampledFactors, m: &Mat3, u: [f64; 3], sigma: f64) -> Local {
        let (nv, nl) = (self.views.dirs.len(), self.lights.dirs.len());
        let mut sv = Vec::with_capacity(nv);
        let mut sl = Vec::with_capacity(nl);
        self.side_weights(&self.views.dirs, m, u, sigma, &mut sv);
        self.side_weights(&self.lights.dirs, m, u, sigma, &mut sl);
        let side = |vals: &[f32], n: usize, w: &[f64], s: &[[f64; 10]], i: usize, j: usize| {
            let (a, b) = (&vals[i * n..(i + 1) * n], &vals[j * n..(j + 1) * n]);
            let mut x = [0.0; 10];
            for t in 0..n {
                let c = w[t] * a[t] as f64 * b[t] as f64;
                for (xo, so) in x.iter_mut().zip(&s[t]) {
                    *xo += c * so;
                }
            }
            x
        };
        let (mut e, mut g, mut h) = (0.0, [0.0; 3], [[0.0; 3]; 3]);
        for i in 0..f.k {
            for j in i..f.k {
                let mult = if i == j { 1.0 } else { 2.0 };
                let x = side(&f.view, nv, &self.views.weights, &sv, i, j);
                let y = side(&f.light, nl, &self.lights.weights, &sl, i, j);
                e += mult * x[0] * y[0];
                for k in 0..3 {
                    g[k] += mult * (x[1 + k] * y[0] + x[0] * y[1 + k]);
                }
                for (t, &(k, l)) in PAIRS.iter().enumerate() {
                    let v = mult * (x[4 + t] * y[0] + x[1 + k] * y[1 + l] + x[1 + l] * y[1 + k] + x[0] * y[4 + t]);
                    h[k][l] += v;
                    if k != l {
                        h[l][k] += v;
                    }
                }
            }
        }
        (e, g, h)
    }

    /// `E_b(R exp(w))`: the texel's energy inside the rotated reference
    /// window (the samples `w` with `R^T w` above the reference's horizon).
    pub fn texel_energy(&self, b: &SampledFactors, r: &Mat3) -> Local {
        self.energy(b, r, [0.0, 0.0, 1.0], 1.0)
    }

    /// `E_a(R exp(w))`: the reference's energy inside the texel window seen
    /// from the reference frame (samples `u` with `R u` above the texel's
    /// horizon, i.e. `u . R^T e_z > 0`).
    pub fn reference_energy(&self, a: &SampledFactors, r: &Mat3) -> Local {
        let u = [r[2][0], r[2][1], r[2][2]];
        self.energy(a, &E, u, -1.0)
    }

    /// Coverage of the reference-frame samples by a texel with rotation `r`:
    /// `s(w . R^T e_z)` per view and per light sample (where the texel's
    /// function, rotated back, is measured).
    pub fn coverage(&self, r: &Mat3, view: &mut [f64], light: &mut [f64]) {
        let u = [r[2][0], r[2][1], r[2][2]];
        for (o, w) in view.iter_mut().zip(&self.views.dirs) {
            *o = step(dot3(*w, u), self.half_width).0;
        }
        for (o, w) in light.iter_mut().zip(&self.lights.dirs) {
            *o = step(dot3(*w, u), self.half_width).0;
        }
    }

    /// Values at the samples (`V x L`, row-major) of the 4D function with
    /// SH tensor `t` (`n x n`, view rows): `Y_v T Y_l^T`.
    pub fn evaluate_tensor(&self, t: &[f64]) -> Vec<f64> {
        let n = sh_len(self.l_max);
        let (nv, nl) = (self.views.dirs.len(), self.lights.dirs.len());
        assert_eq!(t.len(), n * n);
        // tmp = T Y_l^T: n x L.
        let mut tmp = vec![0.0; n * nl];
        for p in 0..n {
            let row = &t[p * n..(p + 1) * n];
            for l in 0..nl {
                tmp[p * nl + l] = row.iter().zip(&self.yl[l * n..(l + 1) * n]).map(|(a, b)| a * b).sum();
            }
        }
        let mut out = vec![0.0; nv * nl];
        for v in 0..nv {
            let yv = &self.yv[v * n..(v + 1) * n];
            let o = &mut out[v * nl..(v + 1) * nl];
            for (p, &c) in yv.iter().enumerate() {
                if c != 0.0 {
                    for (x, y) in o.iter_mut().zip(&tmp[p * nl..(p + 1) * nl]) {
                        *x += c * y;
                    }
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::sh::wigner::{exp_so3, mat_mul};

    fn random_sampled(rng: &mut Rng, k: usize, nv: usize, nl: usize) -> SampledFactors {
        SampledFactors {
            k,
            view: (0..k * nv).map(|_| rng.normal() as f32).collect(),
            light: (0..k * nl).map(|_| rng.normal() as f32).collect(),
        }
    }

    /// Brute-force energy from the full matrix, independent of the factor sums.
    fn brute(win: &SampleWindow, f: &SampledFactors, n: [f64; 3]) -> f64 {
        let (nv, nl) = (win.views.dirs.len(), win.lights.dirs.len());
        let mut e = 0.0;
        for v in 0..nv {
            for l in 0..nl {
                let x: f64 = (0..f.k).map(|j| f.view[j * nv + v] as f64 * f.light[j * nl + l] as f64).sum();
                let sv = step(dot3(win.views.dirs[v], n), win.half_width).0;
                let sl = step(dot3(win.lights.dirs[l], n), win.half_width).0;
                e += win.views.weights[v] * win.lights.weights[l] * x * x * sv * sl;
            }
        }
        e
    }

    #[test]
    fn window_energies_match_brute_force_and_their_derivatives_match_finite_differences() {
        let s = Sampling::rings(4, 80.0);
        let win = SampleWindow::new(4, &s, &s);
        let mut rng = Rng::new(61);
        let f = random_sampled(&mut rng, 3, s.len(), s.len());
        // Tilts of 50 degrees put many samples inside the smooth step.
        let r = exp_so3([0.6, -0.6, 0.4]);
        let (eb, gb, hb) = win.texel_energy(&f, &r);
        let nb = mat_vec(&r, [0.0, 0.0, 1.0]);
        assert!((eb - brute(&win, &f, nb)).abs() < 1e-9 * eb.abs().max(1.0));
        let (ea, ..) = win.reference_energy(&f, &r);
        assert!((ea - brute(&win, &f, [r[2][0], r[2][1], r[2][2]])).abs() < 1e-9 * ea.abs().max(1.0));
        let eps = 1e-5;
        for (which, g, h) in [(0, gb, hb), (1, win.reference_energy(&f, &r).1, win.reference_energy(&f, &r).2)] {
            let eval = |w: [f64; 3]| {
                let rr = mat_mul(&r, &exp_so3(w));
                if which == 0 {
                    win.texel_energy(&f, &rr)
                } else {
                    win.reference_energy(&f, &rr)
                }
            };
            for k in 0..3 {
                let mut w = [0.0; 3];
                w[k] = eps;
                let (fp, gp, _) = eval(w);
                w[k] = -eps;
                let (fm, gm, _) = eval(w);
                let fd = (fp - fm) / (2.0 * eps);
                assert!((fd - g[k]).abs() < 1e-5 * (1.0 + g[k].abs()), "side {which} g[{k}] {fd} vs {}", g[k]);
                let hd = (gp[k] - gm[k]) / (2.0 * eps);
                assert!(
                    (hd - h[k][k]).abs() < 1e-4 * (1.0 + h[k][k].abs()),
                    "side {which} h[{k}][{k}] {hd} vs {}",
                    h[k][k]
                );
            }
        }
    }

    #[test]
    fn evaluating_a_tensor_at_the_samples_matches_pointwise_sh_evaluation() {
        let s = Sampling::rings(2, 60.0);
        let l = 3;
        let win = SampleWindow::new(l, &s, &s);
        let n = sh_len(l);
        let mut rng = Rng::new(62);
        let t: Vec<f64> = (0..n * n).map(|_| rng.normal()).collect();
        let got = win.evaluate_tensor(&t);
        let (mut yv, mut yl) = (vec![0.0; n], vec![0.0; n]);
        for v in 0..s.len() {
            eval_basis(l, s.vector(v), &mut yv);
            for li in 0..s.len() {
                eval_basis(l, s.vector(li), &mut yl);
                let mut x = 0.0;
                for p in 0..n {
                    for q in 0..n {
                        x += yv[p] * t[p * n + q] * yl[q];
                    }
                }
                assert!((got[v * s.len() + li] - x).abs() < 1e-12 * (1.0 + x.abs()));
            }
        }
    }
}
