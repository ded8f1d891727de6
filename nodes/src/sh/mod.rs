//! Real spherical harmonics (SH) for the alignment of reflectance functions
//! (dissertation ch. 5.1.1): evaluation up to band `L` by stable recurrences,
//! projection of functions sampled on a direction set, quadrature rules, and
//! (in [`wigner`]) rotation of SH coefficients by real Wigner-D matrices.
//!
//! Conventions, fixed once here and relied upon everywhere:
//! - Coefficient `(l, m)`, `|m| <= l`, sits at index `l^2 + l + m` ([`sh_index`]);
//!   a band-`L` vector has `(L+1)^2` entries ([`sh_len`]).
//! - `Y_l0 = N P_l^0(cos t)`, `Y_lm = sqrt 2 N P_l^m(cos t) cos(m p)` for `m > 0`,
//!   `Y_l,-m = sqrt 2 N P_l^m(cos t) sin(m p)`, with `N P_l^m` the orthonormal
//!   associated Legendre function *without* the Condon-Shortley phase. This is
//!   the real basis of the complex `Y_l^m` with that phase (see [`wigner`]).
//! - Directions are unit vectors, `+z` the surface normal (as in [`crate::Sampling`]).
//!
//! The BTF's directions cover only the upper hemisphere. Projection
//! ([`Projector::for_sampling`]) treats the lower hemisphere as **zero**: a
//! reflectance function is zero for directions below the surface. Zero (not
//! mirrored) keeps rotations honest: tilting a function moves part of it below
//! the horizon, where it is not measured, and the correlation (eq. 5.7) then
//! drops, as the dissertation's model of the data implies.

pub mod wigner;

use crate::Sampling;

/// Number of coefficients of a band-`l_max` expansion: `(l_max + 1)^2`.
pub fn sh_len(l_max: usize) -> usize {
    (l_max + 1) * (l_max + 1)
}

/// Index of coefficient `(l, m)`.
pub fn sh_index(l: usize, m: i64) -> usize {
    debug_assert!(m.unsigned_abs() as usize <= l);
    ((l * l + l) as i64 + m) as usize
}

/// How a function measured on the upper hemisphere continues below it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Hemisphere {
    /// Zero below the horizon (the default; see the module docs).
    #[default]
    Zero,
    /// Mirrored at the horizon: continuous, so its SH expansion rings less.
    Mirror,
}

/// Errors of SH projection.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ShError {
    #[error("sample {index} of the function to project is not finite ({value})")]
    NonFinite { index: usize, value: f64 },
    #[error("function has {got} samples, the direction set has {expected}")]
    Length { expected: usize, got: usize },
}

/// Orthonormal associated Legendre functions `N_l^m P_l^m(x)` (no
/// Condon-Shortley phase) for all `0 <= m <= l <= l_max`, written to
/// `out[l (l+1) / 2 + m]`. Uses the standard three-term recurrence in `l` with
/// the normalisation folded into its coefficients, so no factorials appear and
/// it is stable to high bands (relative error ~1e-15 at `l = 16`).
pub fn legendre_normalized(l_max: usize, x: f64, out: &mut [f64]) {
    let n = (l_max + 1) * (l_max + 2) / 2;
    assert!(out.len() >= n);
    let s = (1.0 - x * x).max(0.0).sqrt();
    let tri = |l: usize, m: usize| l * (l + 1) / 2 + m;
    let mut pmm = (0.25 / std::f64::consts::PI).sqrt();
    for m in 0..=l_max {
        if m > 0 {
            pmm *= ((2 * m + 1) as f64 / (2 * m) as f64).sqrt() * s;
        }
        out[tri(m, m)] = pmm;
        if m < l_max {
            out[tri(m + 1, m)] = ((2 * m + 3) as f64).sqrt() * x * pmm;
        }
        for l in (m + 2)..=l_max {
            let (lf, mf) = (l as f64, m as f64);
            let a = ((4.0 * lf * lf - 1.0) / (lf * lf - mf * mf)).sqrt();
            let b = (((lf - 1.0) * (lf - 1.0) - mf * mf) / (4.0 * (lf - 1.0) * (lf - 1.0) - 1.0)).sqrt();
            out[tri(l, m)] = a * (x * out[tri(l - 1, m)] - b * out[tri(l - 2, m)]);
        }
    }
}

/// All real SH `Y_lm(v)` for `l <= l_max` at unit vector `v`, into `out`
/// (length [`sh_len`]). `v` need not be exactly unit: it is normalised.
pub fn eval_basis(l_max: usize, v: [f64; 3], out: &mut [f64]) {
    assert!(out.len() >= sh_len(l_max));
    let r = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let (x, y, z) = if r > 0.0 { (v[0] / r, v[1] / r, v[2] / r) } else { (0.0, 0.0, 1.0) };
    let mut p = vec![0.0; (l_max + 1) * (l_max + 2) / 2];
    legendre_normalized(l_max, z, &mut p);
    let phi = y.atan2(x);
    let sqrt2 = std::f64::consts::SQRT_2;
    for l in 0..=l_max {
        let base = l * l + l;
        let t = l * (l + 1) / 2;
        out[base] = p[t];
        for m in 1..=l {
            let (sm, cm) = (m as f64 * phi).sin_cos();
            out[base + m] = sqrt2 * p[t + m] * cm;
            out[base - m] = sqrt2 * p[t + m] * sm;
        }
    }
}

/// Value of the expansion `coeffs` (band `l_max`) at `v`.
pub fn evaluate(l_max: usize, coeffs: &[f64], v: [f64; 3]) -> f64 {
    let mut y = vec![0.0; sh_len(l_max)];
    eval_basis(l_max, v, &mut y);
    y.iter().zip(coeffs).map(|(a, b)| a * b).sum()
}

/// A quadrature rule on the sphere: directions and weights (solid angles).
#[derive(Clone, Debug)]
pub struct Quadrature {
    pub dirs: Vec<[f64; 3]>,
    pub weights: Vec<f64>,
}

/// Gauss-Legendre nodes and weights on `[-1, 1]` (Newton on `P_n`, ~1e-15).
pub fn gauss_legendre(n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut x = vec![0.0; n];
    let mut w = vec![0.0; n];
    for i in 0..n {
        let mut z = (std::f64::consts::PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, z);
            for k in 2..=n {
                let p2 = ((2 * k - 1) as f64 * z * p1 - (k - 1) as f64 * p0) / k as f64;
                p0 = p1;
                p1 = p2;
            }
            if n == 1 {
                p0 = 1.0;
            }
            dp = n as f64 * (z * p1 - p0) / (z * z - 1.0);
            let dz = p1 / dp;
            z -= dz;
            if dz.abs() < 1e-16 {
                break;
            }
        }
        x[i] = z;
        w[i] = 2.0 / ((1.0 - z * z) * dp * dp);
    }
    (x, w)
}

impl Quadrature {
    /// Gauss-Legendre in `cos t` times uniform `p`: exact for polynomials on
    /// the sphere of degree `<= min(2 n_theta - 1, n_phi - 1)`, so for products
    /// of two band-`L` SH with `n_theta >= L + 1` and `n_phi >= 2 L + 1`.
    pub fn gauss_sphere(n_theta: usize, n_phi: usize) -> Self {
        let (x, w) = gauss_legendre(n_theta);
        let mut dirs = Vec::with_capacity(n_theta * n_phi);
        let mut weights = Vec::with_capacity(n_theta * n_phi);
        for (xi, wi) in x.iter().zip(&w) {
            let s = (1.0 - xi * xi).max(0.0).sqrt();
            for k in 0..n_phi {
                let p = std::f64::consts::TAU * k as f64 / n_phi as f64;
                dirs.push([s * p.cos(), s * p.sin(), *xi]);
                weights.push(wi * std::f64::consts::TAU / n_phi as f64);
            }
        }
        Self { dirs, weights }
    }

    /// Gauss-Legendre in `cos t` over `(0, 1)` times uniform `p`: the upper
    /// hemisphere only (for functions that are zero below it).
    pub fn gauss_hemisphere(n_theta: usize, n_phi: usize) -> Self {
        let mut q = Self::gauss_sphere(n_theta, n_phi);
        for (d, w) in q.dirs.iter_mut().zip(q.weights.iter_mut()) {
            // x in (-1, 1) -> z = (x + 1) / 2, dz = dx / 2.
            let z = 0.5 * (d[2] + 1.0);
            let s_old = (1.0 - d[2] * d[2]).max(0.0).sqrt();
            let s_new = (1.0 - z * z).max(0.0).sqrt();
            let f = if s_old > 0.0 { s_new / s_old } else { 0.0 };
            *d = [d[0] * f, d[1] * f, z];
            *w *= 0.5;
        }
        q
    }

    /// A BTF direction set with its solid angles (`Sampling::solid_angles`,
    /// summing to 2 pi): the quadrature of a function that is zero on the
    /// lower hemisphere.
    pub fn for_sampling(s: &Sampling) -> Self {
        Self { dirs: s.vectors().to_vec(), weights: s.solid_angles() }
    }
}

/// Projection of functions sampled on a fixed direction set: the matrix
/// `P[(l,m)][s] = w_s Y_lm(d_s)`, so `coeffs = P f`. Built once per set.
#[derive(Clone, Debug)]
pub struct Projector {
    pub l_max: usize,
    /// Row-major `sh_len x samples`.
    pub matrix: Vec<f64>,
    pub samples: usize,
}

impl Projector {
    pub fn new(l_max: usize, q: &Quadrature) -> Self {
        let n = q.dirs.len();
        let nc = sh_len(l_max);
        let mut matrix = vec![0.0; nc * n];
        let mut y = vec![0.0; nc];
        for (s, (d, w)) in q.dirs.iter().zip(&q.weights).enumerate() {
            eval_basis(l_max, *d, &mut y);
            for c in 0..nc {
                matrix[c * n + s] = w * y[c];
            }
        }
        Self { l_max, matrix, samples: n }
    }

    /// Projector of a BTF direction set, lower hemisphere zero (module docs).
    pub fn for_sampling(l_max: usize, s: &Sampling) -> Self {
        Self::new(l_max, &Quadrature::for_sampling(s))
    }

    /// Projector of a BTF direction set through interpolation: the sampled
    /// function is interpolated ([`Sampling::interpolate`]) onto a
    /// Gauss-Legendre hemisphere rule of `(2L+2) x (4L+4)` nodes, which is
    /// then integrated. Still one `sh_len x samples` matrix, but far less
    /// aliased than integrating the samples with their solid angles: a sparse
    /// sampling (a few rings) integrated directly is not rotation
    /// equivariant (a rotated function's coefficients differ from the rotated
    /// coefficients by much more than at the nodes of the fine rule), and
    /// equivariance is what the alignment relies on.
    pub fn for_sampling_interpolated(l_max: usize, s: &Sampling, hemisphere: Hemisphere) -> Self {
        let q = Quadrature::gauss_hemisphere(2 * l_max + 2, 4 * l_max + 4);
        let fine = Self::new(l_max, &q);
        let nc = sh_len(l_max);
        let ns = s.len();
        let mut matrix = vec![0.0; nc * ns];
        for (g, d) in q.dirs.iter().enumerate() {
            for (i, w) in s.interpolate(*d) {
                for c in 0..nc {
                    matrix[c * ns + i] += w * fine.matrix[c * q.dirs.len() + g];
                }
            }
        }
        let p = Self { l_max, matrix, samples: ns };
        match hemisphere {
            Hemisphere::Zero => p,
            Hemisphere::Mirror => p.mirrored(),
        }
    }

    /// Projector of a BTF direction set with the lower hemisphere treated as
    /// chosen: zero, or the mirror image `f(x, y, -z) = f(x, y, z)` (then
    /// `Y_lm(x, y, -z) = (-1)^(l+m) Y_lm(x, y, z)` doubles the coefficients with
    /// even `l + m` and cancels the others).
    pub fn for_sampling_with(l_max: usize, s: &Sampling, hemisphere: Hemisphere) -> Self {
        let p = Self::for_sampling(l_max, s);
        match hemisphere {
            Hemisphere::Zero => p,
            Hemisphere::Mirror => p.mirrored(),
        }
    }

    /// This projector (of upper-hemisphere samples) applied to the mirror
    /// extension of the sampled function.
    pub fn mirrored(mut self) -> Self {
        for l in 0..=self.l_max {
            for m in -(l as i64)..=(l as i64) {
                let f = if (l as i64 + m).rem_euclid(2) == 0 { 2.0 } else { 0.0 };
                let c = sh_index(l, m);
                self.matrix[c * self.samples..(c + 1) * self.samples].iter_mut().for_each(|x| *x *= f);
            }
        }
        self
    }

    /// SH coefficients of samples `f` (one per direction), checked finite.
    pub fn project(&self, f: &[f64]) -> Result<Vec<f64>, ShError> {
        if f.len() != self.samples {
            return Err(ShError::Length { expected: self.samples, got: f.len() });
        }
        if let Some((index, &value)) = f.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ShError::NonFinite { index, value });
        }
        let mut out = vec![0.0; sh_len(self.l_max)];
        self.project_into(f, &mut out);
        Ok(out)
    }

    /// Unchecked projection into `out` (hot loops; the caller checked `f`).
    pub fn project_into(&self, f: &[f64], out: &mut [f64]) {
        assert_eq!(f.len(), self.samples);
        for (c, o) in out.iter_mut().enumerate().take(sh_len(self.l_max)) {
            let row = &self.matrix[c * self.samples..(c + 1) * self.samples];
            *o = row.iter().zip(f).map(|(a, b)| a * b).sum();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn gauss_legendre_integrates_polynomials_exactly() {
        let (x, w) = gauss_legendre(9);
        for k in 0..18 {
            let q: f64 = x.iter().zip(&w).map(|(x, w)| w * x.powi(k)).sum();
            let exact = if k % 2 == 1 { 0.0 } else { 2.0 / (k as f64 + 1.0) };
            assert!((q - exact).abs() < 1e-14, "k={k}: {q} vs {exact}");
        }
    }

    #[test]
    fn real_sh_are_orthonormal_to_band_16() {
        let l = 16;
        let q = Quadrature::gauss_sphere(l + 2, 2 * l + 3);
        let nc = sh_len(l);
        let mut gram = vec![0.0; nc * nc];
        let mut y = vec![0.0; nc];
        for (d, w) in q.dirs.iter().zip(&q.weights) {
            eval_basis(l, *d, &mut y);
            for i in 0..nc {
                for j in 0..nc {
                    gram[i * nc + j] += w * y[i] * y[j];
                }
            }
        }
        let mut worst = 0.0f64;
        for i in 0..nc {
            for j in 0..nc {
                let e = if i == j { 1.0 } else { 0.0 };
                worst = worst.max((gram[i * nc + j] - e).abs());
            }
        }
        assert!(worst < 1e-12, "max deviation from identity {worst}");
    }

    #[test]
    fn low_bands_match_closed_forms() {
        // Independent closed forms of the first real SH.
        let v = [0.3f64, -0.5, 0.81];
        let r = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let (x, y, z) = (v[0] / r, v[1] / r, v[2] / r);
        let pi = std::f64::consts::PI;
        let mut out = vec![0.0; sh_len(2)];
        eval_basis(2, v, &mut out);
        let c1 = (3.0 / (4.0 * pi)).sqrt();
        let expect = [
            0.5 / pi.sqrt(),
            c1 * y,
            c1 * z,
            c1 * x,
            0.5 * (15.0 / pi).sqrt() * x * y,
            0.5 * (15.0 / pi).sqrt() * y * z,
            0.25 * (5.0 / pi).sqrt() * (3.0 * z * z - 1.0),
            0.5 * (15.0 / pi).sqrt() * x * z,
            0.25 * (15.0 / pi).sqrt() * (x * x - y * y),
        ];
        for (i, (a, b)) in out.iter().zip(expect).enumerate() {
            assert!((a - b).abs() < 1e-14, "coefficient {i}: {a} vs {b}");
        }
    }

    #[test]
    fn projection_recovers_band_limited_coefficients() {
        let l = 12;
        let mut rng = Rng::new(3);
        let c: Vec<f64> = (0..sh_len(l)).map(|_| rng.normal()).collect();
        let q = Quadrature::gauss_sphere(l + 1, 2 * l + 1);
        let p = Projector::new(l, &q);
        let f: Vec<f64> = q.dirs.iter().map(|d| evaluate(l, &c, *d)).collect();
        let back = p.project(&f).unwrap();
        let worst = back.iter().zip(&c).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-11, "{worst}");
    }

    #[test]
    fn projection_refuses_non_finite_samples() {
        let s = Sampling::rings(2, 60.0);
        let p = Projector::for_sampling(4, &s);
        let mut f = vec![1.0; s.len()];
        f[5] = f64::NAN;
        assert!(matches!(p.project(&f), Err(ShError::NonFinite { index: 5, .. })));
        assert!(matches!(p.project(&f[..3]), Err(ShError::Length { .. })));
    }

    #[test]
    fn mirrored_projection_is_the_projection_of_the_even_extension() {
        // f = z^2 + x on the upper hemisphere; its mirror image is z^2 + x on
        // the whole sphere, a band-2 polynomial the Gauss rule projects exactly.
        let l = 4;
        let q = Quadrature::gauss_sphere(l + 2, 2 * l + 1); // even: no node on the horizon
        let full = Projector::new(l, &q);
        let f = |d: &[f64; 3]| d[2] * d[2] + d[0];
        let exact = full.project(&q.dirs.iter().map(f).collect::<Vec<_>>()).unwrap();
        // Upper half of the same rule (Gauss nodes are symmetric in z).
        let upper: Vec<usize> = (0..q.dirs.len()).filter(|&i| q.dirs[i][2] > 0.0).collect();
        let dirs: Vec<[f64; 3]> = upper.iter().map(|&i| q.dirs[i]).collect();
        let weights = upper.iter().map(|&i| q.weights[i]).collect();
        let p = Projector::new(l, &Quadrature { dirs: dirs.clone(), weights }).mirrored();
        let got = p.project(&dirs.iter().map(f).collect::<Vec<_>>()).unwrap();
        let e = got.iter().zip(&exact).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(e < 1e-12, "{e}");
    }

    #[test]
    fn constant_on_the_hemisphere_projects_to_its_zero_extension() {
        // f = 1 on the upper hemisphere, 0 below: a_00 = 2 pi Y_00 and
        // a_10 = pi sqrt(3 / (4 pi)) (integral of cos t over the hemisphere).
        let s = Sampling::dome151();
        let p = Projector::for_sampling(1, &s);
        let a = p.project(&vec![1.0; s.len()]).unwrap();
        let pi = std::f64::consts::PI;
        assert!((a[0] - 2.0 * pi * 0.5 / pi.sqrt()).abs() < 1e-9);
        // The nearest-neighbour solid angles extend the 75-degree ring to the
        // unmeasured horizon, where cos t is smaller: the estimate of the cos t
        // integral is high, by less than 10 percent on the dome.
        let exact = pi * (3.0 / (4.0 * pi)).sqrt();
        assert!(a[2] > exact && a[2] < 1.1 * exact, "{} vs {exact}", a[2]);
    }
}
