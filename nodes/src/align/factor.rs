//! Per-texel preprocessing for eq. 5.13: a rank-`K` factorization of the
//! `V x L` reflectance matrix of one texel (`b(v, l) ~ sum_j u_j(v) w_j(l)`)
//! and the SH projection of every view and light factor.
//!
//! The factorization is a blocked subspace iteration (two passes, block
//! `K + 2`, deterministic start) followed by a small SVD: it is a truncated
//! SVD up to the convergence of the iteration, costs `O(V L K)` per texel
//! instead of `O(V L min(V, L))`, and returns exact zeros for a zero matrix.

use super::correlate::ShFactors;
use super::window::SampledFactors;
use crate::rng::Rng;
use crate::sh::{sh_len, Projector};

/// Projectors and the fixed start block for one BTF's samplings.
#[derive(Clone, Debug)]
pub struct TexelProjector {
    pub l_max: usize,
    pub rank: usize,
    pub views: usize,
    pub lights: usize,
    view_proj: Projector,
    light_proj: Projector,
    start: Vec<f64>,
}

impl TexelProjector {
    pub fn new(l_max: usize, rank: usize, view_proj: Projector, light_proj: Projector) -> Self {
        let (views, lights) = (view_proj.samples, light_proj.samples);
        let p = (rank + 2).min(views.min(lights)).max(1);
        let mut rng = Rng::new(0x5eed_a119);
        let start = (0..lights * p).map(|_| rng.normal()).collect();
        Self { l_max, rank, views, lights, view_proj, light_proj, start }
    }

    fn block(&self) -> usize {
        (self.rank + 2).min(self.views.min(self.lights)).max(1)
    }

    /// Rank-`K` SH factors of the row-major `V x L` matrix `m` (finite).
    pub fn factorize(&self, m: &[f64]) -> ShFactors {
        self.factorize_sampled(m).0
    }

    /// As [`TexelProjector::factorize`], also returning the factors at the
    /// sample directions (for the window energies of [`super::window`]).
    pub fn factorize_sampled(&self, m: &[f64]) -> (ShFactors, SampledFactors) {
        let (nv, nl) = (self.views, self.lights);
        assert_eq!(m.len(), nv * nl);
        let p = self.block();
        // q: L x p (column j at q[j*nl..]), y: V x p.
        let mut q: Vec<f64> = self.start.clone();
        let mut y = vec![0.0; nv * p];
        for pass in 0..3 {
            for j in 0..p {
                let qj = &q[j * nl..(j + 1) * nl];
                for v in 0..nv {
                    let row = &m[v * nl..(v + 1) * nl];
                    y[j * nv + v] = row.iter().zip(qj).map(|(a, b)| a * b).sum();
                }
            }
            orthonormalize(&mut y, nv, p);
            if pass == 2 {
                break;
            }
            q.iter_mut().for_each(|x| *x = 0.0);
            for j in 0..p {
                let yj = &y[j * nv..(j + 1) * nv];
                let qj = &mut q[j * nl..(j + 1) * nl];
                for v in 0..nv {
                    let c = yj[v];
                    if c != 0.0 {
                        for (o, a) in qj.iter_mut().zip(&m[v * nl..(v + 1) * nl]) {
                            *o += c * a;
                        }
                    }
                }
            }
            orthonormalize(&mut q, nl, p);
        }
        // m ~ Y (Y^T m); B = Y^T m is p x L: its SVD gives the factors.
        let mut bt = vec![0.0; p * nl];
        for j in 0..p {
            let yj = &y[j * nv..(j + 1) * nv];
            for v in 0..nv {
                let c = yj[v];
                if c != 0.0 {
                    for (o, a) in bt[j * nl..(j + 1) * nl].iter_mut().zip(&m[v * nl..(v + 1) * nl]) {
                        *o += c * a;
                    }
                }
            }
        }
        let b = nalgebra::DMatrix::from_fn(p, nl, |i, l| bt[i * nl + l]);
        let svd = b.svd(true, true);
        let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
        let mut order: Vec<usize> = (0..svd.singular_values.len()).collect();
        order.sort_by(|&i, &j| svd.singular_values[j].total_cmp(&svd.singular_values[i]).then(i.cmp(&j)));
        let n = sh_len(self.l_max);
        let k = self.rank;
        let mut out = ShFactors::zeros(self.l_max, k);
        let mut sampled = SampledFactors::zeros(k, nv, nl);
        let mut uv = vec![0.0; nv];
        let mut wl = vec![0.0; nl];
        for (c, &s) in order.iter().take(k).enumerate() {
            let sigma = svd.singular_values[s];
            if sigma <= 0.0 || !sigma.is_finite() {
                continue;
            }
            // Left factor: Y u_s sigma; right factor: v_s.
            uv.iter_mut().for_each(|x| *x = 0.0);
            for j in 0..p {
                let cj = u[(j, s)] * sigma;
                for (o, a) in uv.iter_mut().zip(&y[j * nv..(j + 1) * nv]) {
                    *o += cj * a;
                }
            }
            for (l, o) in wl.iter_mut().enumerate() {
                *o = vt[(s, l)];
            }
            self.view_proj.project_into(&uv, &mut out.view[c * n..(c + 1) * n]);
            self.light_proj.project_into(&wl, &mut out.light[c * n..(c + 1) * n]);
            for (o, x) in sampled.view[c * nv..(c + 1) * nv].iter_mut().zip(&uv) {
                *o = *x as f32;
            }
            for (o, x) in sampled.light[c * nl..(c + 1) * nl].iter_mut().zip(&wl) {
                *o = *x as f32;
            }
        }
        (out, sampled)
    }
}

/// Modified Gram-Schmidt with one re-orthogonalization pass ("twice is
/// enough") on `p` columns of length `n` (column-major). A column whose
/// residual falls below `1e-12` of its norm lies in the span of the previous
/// ones (a rank-deficient matrix); it is set to zero rather than normalised,
/// since normalising rounding noise would break orthogonality.
fn orthonormalize(a: &mut [f64], n: usize, p: usize) {
    for j in 0..p {
        let before = a[j * n..(j + 1) * n].iter().map(|x| x * x).sum::<f64>().sqrt();
        for _ in 0..2 {
            for i in 0..j {
                let (head, tail) = a.split_at_mut(j * n);
                let ci = &head[i * n..(i + 1) * n];
                let cj = &mut tail[..n];
                let d: f64 = ci.iter().zip(cj.iter()).map(|(x, y)| x * y).sum();
                for (y, x) in cj.iter_mut().zip(ci) {
                    *y -= d * x;
                }
            }
        }
        let cj = &mut a[j * n..(j + 1) * n];
        let norm = cj.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm > 1e-12 * before && norm > 1e-300 {
            cj.iter_mut().for_each(|x| *x /= norm);
        } else {
            cj.iter_mut().for_each(|x| *x = 0.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sh::Quadrature;
    use crate::Sampling;

    #[test]
    fn factorization_is_exact_for_low_rank_matrices_and_zero_for_zero() {
        let s = Sampling::rings(3, 70.0);
        let n = s.len();
        let q = Quadrature::for_sampling(&s);
        let tp = TexelProjector::new(4, 3, Projector::new(4, &q), Projector::new(4, &q));
        let mut rng = Rng::new(41);
        // Exact rank 2 (singular values 3 and 1).
        let (u1, u2): (Vec<f64>, Vec<f64>) =
            ((0..n).map(|_| rng.normal()).collect(), (0..n).map(|_| rng.normal()).collect());
        let (w1, w2): (Vec<f64>, Vec<f64>) =
            ((0..n).map(|_| rng.normal()).collect(), (0..n).map(|_| rng.normal()).collect());
        let m: Vec<f64> = (0..n * n).map(|i| 3.0 * u1[i / n] * w1[i % n] + u2[i / n] * w2[i % n]).collect();
        let f = tp.factorize(&m);
        // Its SH tensor must equal the projection of the matrix on both sides.
        let nc = sh_len(4);
        let pv = Projector::new(4, &q);
        let mut full = vec![0.0; nc * nc];
        let mut tmp = vec![0.0; nc * n];
        for l in 0..n {
            let col: Vec<f64> = (0..n).map(|v| m[v * n + l]).collect();
            let c = pv.project(&col).unwrap();
            for p in 0..nc {
                tmp[p * n + l] = c[p];
            }
        }
        for p in 0..nc {
            let c = pv.project(&tmp[p * n..(p + 1) * n]).unwrap();
            full[p * nc..(p + 1) * nc].copy_from_slice(&c);
        }
        let mut got = vec![0.0; nc * nc];
        for c in 0..f.k {
            for p in 0..nc {
                for q2 in 0..nc {
                    got[p * nc + q2] += f.view_comp(c)[p] * f.light_comp(c)[q2];
                }
            }
        }
        let scale = full.iter().map(|x| x.abs()).fold(0.0, f64::max);
        let e = got.iter().zip(&full).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(e < 1e-10 * scale, "{e}");

        let z = tp.factorize(&vec![0.0; n * n]);
        assert!(z.view.iter().chain(&z.light).all(|&x| x == 0.0));
    }
}
