//! Rotation of SH coefficients (dissertation eq. 5.8): Wigner small-d
//! matrices by the three-term recurrence in `l` (seeded by the one-term
//! closed form at `l = max(|m'|, |m|)`, so nothing cancels), the real/complex
//! change of basis, real Wigner-D matrices for zyz Euler angles or rotation
//! matrices, and the Lie-algebra generators used by local refinement.
//!
//! Conventions: a rotation `R` acts on functions by `(R f)(w) = f(R^T w)`; its
//! real Wigner-D matrix `D(R)` (block diagonal over bands) maps coefficients
//! `a` of `f` to `D(R) a`, the coefficients of `R f`. Then `D(R1 R2) =
//! D(R1) D(R2)` and `D(R^T) = D(R)^T`. Euler angles are zyz,
//! `R = Rz(alpha) Ry(beta) Rz(gamma)`, and the complex Wigner-D is
//! `D^l_{m'm} = e^{-i m' alpha} d^l_{m'm}(beta) e^{-i m gamma}`.

use rustfft::num_complex::Complex64;

/// A 3x3 rotation matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];

pub fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    c
}

pub fn transpose(a: &Mat3) -> Mat3 {
    let mut t = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            t[i][j] = a[j][i];
        }
    }
    t
}

pub fn mat_vec(a: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}

pub const IDENTITY: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

pub fn rot_z(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

pub fn rot_y(b: f64) -> Mat3 {
    let (s, c) = b.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}

/// `Rz(alpha) Ry(beta) Rz(gamma)`.
pub fn euler_zyz(alpha: f64, beta: f64, gamma: f64) -> Mat3 {
    mat_mul(&mat_mul(&rot_z(alpha), &rot_y(beta)), &rot_z(gamma))
}

/// zyz Euler angles of a rotation matrix, `beta` in `[0, pi]`. Robust at the
/// poles (gimbal lock): when the tilt axis is undefined (`sin beta ~ 0`),
/// `alpha = 0` and `gamma` carries the whole twist; in general `gamma` is
/// solved from `Rz(-alpha) R`, so any error in `alpha` is compensated and the
/// angles reproduce `R` to rounding, also for tiny `beta`.
pub fn to_euler_zyz(r: &Mat3) -> (f64, f64, f64) {
    let sb = r[0][2].hypot(r[1][2]);
    let beta = sb.atan2(r[2][2]);
    let alpha = if sb > 1e-12 { r[1][2].atan2(r[0][2]) } else { 0.0 };
    let m = mat_mul(&rot_z(-alpha), r);
    let gamma = m[1][0].atan2(m[1][1]);
    (alpha, beta, gamma)
}

/// Rotation `exp([w]x)` (Rodrigues), `w` the axis times the angle in radians.
pub fn exp_so3(w: [f64; 3]) -> Mat3 {
    let t = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    let k = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]];
    let (a, b) =
        if t < 1e-8 { (1.0 - t * t / 6.0, 0.5 - t * t / 24.0) } else { (t.sin() / t, (1.0 - t.cos()) / (t * t)) };
    let kk = mat_mul(&k, &k);
    let mut r = IDENTITY;
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] += a * k[i][j] + b * kk[i][j];
        }
    }
    r
}

/// Angle of a rotation in radians (`[0, pi]`), robust near 0 and pi.
pub fn rotation_angle(r: &Mat3) -> f64 {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let s = ((r[2][1] - r[1][2]).powi(2) + (r[0][2] - r[2][0]).powi(2) + (r[1][0] - r[0][1]).powi(2)).sqrt() * 0.5;
    s.atan2((tr - 1.0) * 0.5)
}

/// Nearest rotation to a 3x3 matrix (polar factor, by SVD), for averaging.
/// A degenerate input (all zero) gives the identity.
pub fn nearest_rotation(m: &Mat3) -> Mat3 {
    let a = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    if !a.iter().all(|x| x.is_finite()) || a.norm() < 1e-300 {
        return IDENTITY;
    }
    let svd = a.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = nalgebra::Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * vt;
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = r[(i, j)];
        }
    }
    out
}

/// Block-diagonal matrices over bands `0..=l_max`, block `l` of size
/// `(2l+1)^2`, row-major, rows and columns indexed by `m + l`.
#[derive(Clone, Debug, PartialEq)]
pub struct ShBlocks {
    pub l_max: usize,
    pub data: Vec<f64>,
}

/// Start of block `l` in [`ShBlocks::data`]: `sum_{k<l} (2k+1)^2`.
pub fn block_offset(l: usize) -> usize {
    if l == 0 {
        0
    } else {
        l * (4 * l * l - 1) / 3
    }
}

fn blocks_len(l_max: usize) -> usize {
    block_offset(l_max + 1)
}

impl ShBlocks {
    pub fn zeros(l_max: usize) -> Self {
        Self { l_max, data: vec![0.0; blocks_len(l_max)] }
    }

    pub fn identity(l_max: usize) -> Self {
        let mut b = Self::zeros(l_max);
        for l in 0..=l_max {
            let n = 2 * l + 1;
            let o = block_offset(l);
            for i in 0..n {
                b.data[o + i * n + i] = 1.0;
            }
        }
        b
    }

    pub fn block(&self, l: usize) -> &[f64] {
        let n = 2 * l + 1;
        &self.data[block_offset(l)..block_offset(l) + n * n]
    }

    pub fn block_mut(&mut self, l: usize) -> &mut [f64] {
        let n = 2 * l + 1;
        let o = block_offset(l);
        &mut self.data[o..o + n * n]
    }

    /// Entry `(m1, m2)` of block `l`.
    pub fn get(&self, l: usize, m1: i64, m2: i64) -> f64 {
        let n = 2 * l + 1;
        self.block(l)[(m1 + l as i64) as usize * n + (m2 + l as i64) as usize]
    }

    /// `out = self a` for SH coefficient vectors of band `l_max`.
    pub fn apply(&self, a: &[f64], out: &mut [f64]) {
        for l in 0..=self.l_max {
            let n = 2 * l + 1;
            let b = self.block(l);
            let s = l * l;
            for i in 0..n {
                let row = &b[i * n..(i + 1) * n];
                out[s + i] = row.iter().zip(&a[s..s + n]).map(|(x, y)| x * y).sum();
            }
        }
    }

    /// `out = self^T a` (for a rotation: the inverse rotation).
    pub fn apply_transpose(&self, a: &[f64], out: &mut [f64]) {
        for l in 0..=self.l_max {
            let n = 2 * l + 1;
            let b = self.block(l);
            let s = l * l;
            out[s..s + n].iter_mut().for_each(|x| *x = 0.0);
            for i in 0..n {
                let ai = a[s + i];
                for j in 0..n {
                    out[s + j] += b[i * n + j] * ai;
                }
            }
        }
    }

    /// Matrix product, block by block.
    pub fn mul(&self, other: &ShBlocks) -> ShBlocks {
        assert_eq!(self.l_max, other.l_max);
        let mut c = ShBlocks::zeros(self.l_max);
        for l in 0..=self.l_max {
            let n = 2 * l + 1;
            let (a, b) = (self.block(l), other.block(l));
            let cb = c.block_mut(l);
            for i in 0..n {
                for k in 0..n {
                    let aik = a[i * n + k];
                    for j in 0..n {
                        cb[i * n + j] += aik * b[k * n + j];
                    }
                }
            }
        }
        c
    }

    pub fn transpose(&self) -> ShBlocks {
        let mut t = ShBlocks::zeros(self.l_max);
        for l in 0..=self.l_max {
            let n = 2 * l + 1;
            let a = self.block(l).to_vec();
            let tb = t.block_mut(l);
            for i in 0..n {
                for j in 0..n {
                    tb[j * n + i] = a[i * n + j];
                }
            }
        }
        t
    }
}

fn log_factorials(n: usize) -> Vec<f64> {
    let mut f = vec![0.0; n + 1];
    for k in 1..=n {
        f[k] = f[k - 1] + (k as f64).ln();
    }
    f
}

/// Wigner small-d `d^j_{m'm}(beta)` by its closed-form sum (Wigner's
/// formula). Exact enough when few terms survive (`j = max(|m'|,|m|)`, one
/// term); cancellation makes it lose digits at high `j`, so it seeds the
/// recurrence and checks it in tests, nothing else.
pub fn small_d_explicit(j: usize, mp: i64, m: i64, beta: f64) -> f64 {
    small_d_sum(&log_factorials(2 * j + 1), j, mp, m, (beta * 0.5).cos(), (beta * 0.5).sin())
}

/// The sum of [`small_d_explicit`] with the log-factorial table (at least
/// `2 j + 2` entries) and `cos(beta/2)`, `sin(beta/2)` given, so callers
/// that need many values (the seeds of [`small_d`]) build them once.
fn small_d_sum(lf: &[f64], j: usize, mp: i64, m: i64, c: f64, s: f64) -> f64 {
    let ji = j as i64;
    if mp.abs() > ji || m.abs() > ji {
        return 0.0;
    }
    let f = |k: i64| lf[k as usize];
    let pre = 0.5 * (f(ji + mp) + f(ji - mp) + f(ji + m) + f(ji - m));
    let lo = 0.max(m - mp);
    let hi = (ji + m).min(ji - mp);
    let mut sum = 0.0;
    for k in lo..=hi {
        let mag = (pre - f(ji + m - k) - f(k) - f(mp - m + k) - f(ji - mp - k)).exp();
        let sign = if (mp - m + k).rem_euclid(2) == 0 { 1.0 } else { -1.0 };
        sum += sign * mag * c.powi((2 * ji + m - mp - 2 * k) as i32) * s.powi((mp - m + 2 * k) as i32);
    }
    sum
}

/// Largest band whose recurrence seeds are tabulated ([`seed`]).
const SEED_BAND: i64 = 32;

/// `d^{l0}_{m'm}(beta)` at `l0 = max(|m'|, |m|)`, where Wigner's sum has a
/// single term `c_{m'm} cos(beta/2)^p sin(beta/2)^q`. The coefficients do
/// not depend on `beta` and are tabulated once (the exponentials of their
/// log-factorial form dominated the cost of every rotation).
fn seed(mp: i64, m: i64, c: f64, s: f64) -> f64 {
    static TABLE: std::sync::OnceLock<Vec<(f64, i32, i32)>> = std::sync::OnceLock::new();
    let l0 = mp.abs().max(m.abs());
    if l0 > SEED_BAND {
        return small_d_sum(&log_factorials(2 * l0 as usize + 1), l0 as usize, mp, m, c, s);
    }
    let table = TABLE.get_or_init(|| {
        let lf = log_factorials(4 * SEED_BAND as usize + 2);
        let f = |k: i64| lf[k as usize];
        let side = 2 * SEED_BAND + 1;
        let mut t = Vec::with_capacity((side * side) as usize);
        for mp in -SEED_BAND..=SEED_BAND {
            for m in -SEED_BAND..=SEED_BAND {
                let j = mp.abs().max(m.abs());
                // The single k of the sum: lo = hi.
                let k = 0.max(m - mp);
                let pre = 0.5 * (f(j + mp) + f(j - mp) + f(j + m) + f(j - m));
                let mag = (pre - f(j + m - k) - f(k) - f(mp - m + k) - f(j - mp - k)).exp();
                let sign = if (mp - m + k).rem_euclid(2) == 0 { 1.0 } else { -1.0 };
                t.push((sign * mag, (2 * j + m - mp - 2 * k) as i32, (mp - m + 2 * k) as i32));
            }
        }
        t
    });
    let side = 2 * SEED_BAND + 1;
    let (coef, p, q) = table[((mp + SEED_BAND) * side + m + SEED_BAND) as usize];
    coef * c.powi(p) * s.powi(q)
}

/// All small-d matrices `d^l(beta)` for `l <= l_max` (complex basis, rows `m'`),
/// by the three-term recurrence in `l` (Kostelec & Rockmore), stable to
/// high bands: each `(m', m)` sequence starts from its one-term closed form.
pub fn small_d(l_max: usize, beta: f64) -> ShBlocks {
    let mut d = ShBlocks::zeros(l_max);
    let cb = beta.cos();
    let lmax = l_max as i64;
    let (ch, sh) = ((beta * 0.5).cos(), (beta * 0.5).sin());
    for mp in -lmax..=lmax {
        for m in -lmax..=lmax {
            let l0 = mp.unsigned_abs().max(m.unsigned_abs()) as usize;
            let mut prev = 0.0;
            let mut cur = seed(mp, m, ch, sh);
            set(&mut d, l0, mp, m, cur);
            for l in l0..l_max {
                let lf = l as f64;
                let (mpf, mf) = (mp as f64, m as f64);
                let l1 = lf + 1.0;
                let a = l1 * (2.0 * lf + 1.0) / ((l1 * l1 - mpf * mpf) * (l1 * l1 - mf * mf)).sqrt();
                let (c1, c2) = if l == 0 {
                    (cb, 0.0)
                } else {
                    (
                        cb - mpf * mf / (lf * l1),
                        ((lf * lf - mpf * mpf) * (lf * lf - mf * mf)).sqrt() / (lf * (2.0 * lf + 1.0)),
                    )
                };
                let next = a * (c1 * cur - c2 * prev);
                prev = cur;
                cur = next;
                set(&mut d, l + 1, mp, m, cur);
            }
        }
    }
    d
}

fn set(d: &mut ShBlocks, l: usize, m1: i64, m2: i64, v: f64) {
    let n = 2 * l + 1;
    d.block_mut(l)[(m1 + l as i64) as usize * n + (m2 + l as i64) as usize] = v;
}

/// Row `mu` of the unitary change of basis `U` with `Y^real_mu = sum_m U[mu][m] Y^complex_m`:
/// the (at most two) nonzero entries `(m, U[mu][m])`.
pub fn real_from_complex_row(mu: i64) -> [(i64, Complex64); 2] {
    let r = std::f64::consts::FRAC_1_SQRT_2;
    let sign = if mu.rem_euclid(2) == 0 { 1.0 } else { -1.0 };
    if mu == 0 {
        [(0, Complex64::new(1.0, 0.0)), (0, Complex64::new(0.0, 0.0))]
    } else if mu > 0 {
        [(-mu, Complex64::new(r, 0.0)), (mu, Complex64::new(sign * r, 0.0))]
    } else {
        let k = -mu;
        [(-k, Complex64::new(0.0, r)), (k, Complex64::new(0.0, -sign * r))]
    }
}

/// Complex SH coefficients `a^c = U^T a^r` of band `l` from real ones.
pub fn complex_coeffs(l: usize, real: &[f64], out: &mut [Complex64]) {
    let n = 2 * l + 1;
    out[..n].iter_mut().for_each(|x| *x = Complex64::new(0.0, 0.0));
    for mu in -(l as i64)..=(l as i64) {
        let a = real[(mu + l as i64) as usize];
        for (m, u) in real_from_complex_row(mu) {
            out[(m + l as i64) as usize] += u * a;
        }
    }
}

/// Real-basis matrix `conj(U) M U^T` of a complex-basis block `M` given by
/// `entry(m', m)`; real for rotations and their generators.
fn to_real_block(l: usize, entry: impl Fn(i64, i64) -> f64, out: &mut [f64]) {
    let li = l as i64;
    let n = 2 * l + 1;
    for nu in -li..=li {
        let rn = real_from_complex_row(nu);
        for mu in -li..=li {
            let rm = real_from_complex_row(mu);
            let mut acc = Complex64::new(0.0, 0.0);
            for (k, (mp, un)) in rn.iter().enumerate() {
                if nu == 0 && k == 1 {
                    continue;
                }
                for (q, (m, um)) in rm.iter().enumerate() {
                    if mu == 0 && q == 1 {
                        continue;
                    }
                    acc += un.conj() * entry(*mp, *m) * um;
                }
            }
            out[(nu + li) as usize * n + (mu + li) as usize] = acc.re;
        }
    }
}

/// Real Wigner-D of a rotation about `z` by `alpha`, applied in place to the
/// rows (`left = true`: `Z(alpha) M`) or columns (`M Z(alpha)`) of block `b`.
fn z_rotate_block(l: usize, alpha: f64, b: &mut [f64], left: bool) {
    let n = 2 * l + 1;
    for k in 1..=l {
        let (s, c) = (k as f64 * alpha).sin_cos();
        let (p, q) = (l + k, l - k); // cos index, sin index
        for t in 0..n {
            if left {
                let (x, y) = (b[p * n + t], b[q * n + t]);
                b[p * n + t] = c * x - s * y;
                b[q * n + t] = s * x + c * y;
            } else {
                let (x, y) = (b[t * n + p], b[t * n + q]);
                b[t * n + p] = x * c + y * s;
                b[t * n + q] = -x * s + y * c;
            }
        }
    }
}

/// Real rotation about `y` by `beta` from its small-d matrices.
pub fn real_y_rotation(d: &ShBlocks) -> ShBlocks {
    let mut r = ShBlocks::zeros(d.l_max);
    for l in 0..=d.l_max {
        let blk = d.block(l).to_vec();
        let n = 2 * l + 1;
        let li = l as i64;
        to_real_block(l, |a, b| blk[(a + li) as usize * n + (b + li) as usize], r.block_mut(l));
    }
    r
}

/// Real Wigner-D matrix of the zyz rotation `Rz(alpha) Ry(beta) Rz(gamma)`.
pub fn real_wigner_euler(l_max: usize, alpha: f64, beta: f64, gamma: f64) -> ShBlocks {
    let mut r = real_y_rotation(&small_d(l_max, beta));
    for l in 0..=l_max {
        let b = r.block_mut(l);
        z_rotate_block(l, alpha, b, true);
        z_rotate_block(l, gamma, b, false);
    }
    r
}

/// Real Wigner-D matrix of a rotation matrix (through robust Euler angles).
pub fn real_wigner(l_max: usize, r: &Mat3) -> ShBlocks {
    let (a, b, g) = to_euler_zyz(r);
    real_wigner_euler(l_max, a, b, g)
}

/// Generators `G_k = d/dt D(exp(t e_k))` at `t = 0` for `k = x, y, z`, so that
/// `D(R exp([w]x)) = D(R) exp(sum_k w_k G_k)`. Real antisymmetric.
pub fn generators(l_max: usize) -> [ShBlocks; 3] {
    let mut gz = ShBlocks::zeros(l_max);
    let mut gy = ShBlocks::zeros(l_max);
    for l in 0..=l_max {
        let n = 2 * l + 1;
        let li = l as i64;
        let lf = l as f64;
        let b = gz.block_mut(l);
        for k in 1..=l {
            b[(l + k) * n + (l - k)] = -(k as f64);
            b[(l - k) * n + (l + k)] = k as f64;
        }
        // d/dbeta d^l_{m'm}(0) = -i <m'|J_y|m> = -(J+ - J-)/2.
        let dd = |mp: i64, m: i64| -> f64 {
            let mf = m as f64;
            if mp == m + 1 && m < li {
                -0.5 * (lf * (lf + 1.0) - mf * (mf + 1.0)).sqrt()
            } else if mp == m - 1 && m > -li {
                0.5 * (lf * (lf + 1.0) - mf * (mf - 1.0)).sqrt()
            } else {
                0.0
            }
        };
        to_real_block(l, dd, gy.block_mut(l));
    }
    // Rx(t) = Rz(-pi/2) Ry(t) Rz(pi/2).
    let mut gx = gy.clone();
    for l in 0..=l_max {
        let b = gx.block_mut(l);
        z_rotate_block(l, -std::f64::consts::FRAC_PI_2, b, true);
        z_rotate_block(l, std::f64::consts::FRAC_PI_2, b, false);
    }
    [gx, gy, gz]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::sh::{evaluate, sh_len, Projector, Quadrature};

    fn random_rotation(rng: &mut Rng) -> Mat3 {
        let w = [rng.normal(), rng.normal(), rng.normal()];
        exp_so3(w)
    }

    fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
    }

    #[test]
    fn recurrence_matches_wigners_closed_form_at_low_bands() {
        for &beta in &[0.0, 0.3, 1.1, 2.0, std::f64::consts::PI] {
            let d = small_d(6, beta);
            for l in 0..=6usize {
                let li = l as i64;
                for mp in -li..=li {
                    for m in -li..=li {
                        let e = small_d_explicit(l, mp, m, beta);
                        assert!((d.get(l, mp, m) - e).abs() < 1e-12, "l={l} m'={mp} m={m} beta={beta}");
                    }
                }
            }
        }
        // d^1_{10}(b) = -sin(b)/sqrt 2 pins the sign convention.
        assert!((small_d(1, 0.7).get(1, 1, 0) + 0.7f64.sin() / 2f64.sqrt()).abs() < 1e-15);
    }

    #[test]
    fn wigner_d_matrices_are_orthogonal_to_band_16() {
        let mut rng = Rng::new(11);
        for _ in 0..3 {
            let d = real_wigner(16, &random_rotation(&mut rng));
            let p = d.mul(&d.transpose());
            assert!(max_abs_diff(&p.data, &ShBlocks::identity(16).data) < 1e-9);
        }
    }

    #[test]
    fn wigner_d_composes_like_rotations_to_band_16() {
        let mut rng = Rng::new(12);
        for _ in 0..3 {
            let (r1, r2) = (random_rotation(&mut rng), random_rotation(&mut rng));
            let d12 = real_wigner(16, &mat_mul(&r1, &r2));
            let prod = real_wigner(16, &r1).mul(&real_wigner(16, &r2));
            let e = max_abs_diff(&d12.data, &prod.data);
            assert!(e < 1e-9, "{e}");
        }
    }

    #[test]
    fn rotating_coefficients_equals_projecting_the_rotated_function() {
        let l = 16;
        let mut rng = Rng::new(13);
        let c: Vec<f64> = (0..sh_len(l)).map(|_| rng.normal() / (1.0 + rng.f64())).collect();
        let q = Quadrature::gauss_sphere(l + 1, 2 * l + 1);
        let p = Projector::new(l, &q);
        for r in [random_rotation(&mut rng), euler_zyz(0.4, 1e-9, -1.3), euler_zyz(2.0, std::f64::consts::PI, 0.5)] {
            let rt = transpose(&r);
            // (R f)(w) = f(R^T w), sampled and projected independently of D.
            let g: Vec<f64> = q.dirs.iter().map(|w| evaluate(l, &c, mat_vec(&rt, *w))).collect();
            let projected = p.project(&g).unwrap();
            let mut rotated = vec![0.0; c.len()];
            real_wigner(l, &r).apply(&c, &mut rotated);
            let e = max_abs_diff(&projected, &rotated);
            assert!(e < 1e-9, "{e}");
        }
    }

    #[test]
    fn euler_angles_reproduce_the_matrix_also_at_the_poles() {
        let mut rng = Rng::new(14);
        let mut cases: Vec<Mat3> = (0..20).map(|_| random_rotation(&mut rng)).collect();
        cases.push(euler_zyz(0.3, 0.0, 0.9));
        cases.push(euler_zyz(0.3, 1e-13, 0.9));
        cases.push(euler_zyz(-2.0, std::f64::consts::PI, 0.4));
        cases.push(euler_zyz(1.0, std::f64::consts::PI - 1e-14, 0.4));
        for r in cases {
            let (a, b, g) = to_euler_zyz(&r);
            let back = euler_zyz(a, b, g);
            let e = max_abs_diff(back.as_flattened(), r.as_flattened());
            assert!(e < 1e-12, "{e}");
        }
    }

    #[test]
    fn generators_are_the_derivatives_of_the_wigner_d() {
        let l = 6;
        let gens = generators(l);
        let h = 1e-5;
        for (k, g) in gens.iter().enumerate() {
            let mut w = [0.0; 3];
            w[k] = h;
            let plus = real_wigner(l, &exp_so3(w));
            w[k] = -h;
            let minus = real_wigner(l, &exp_so3(w));
            let fd: Vec<f64> = plus.data.iter().zip(&minus.data).map(|(a, b)| (a - b) / (2.0 * h)).collect();
            // Central differences: error ~ h^2 l^3.
            assert!(max_abs_diff(&fd, &g.data) < 1e-7, "axis {k}");
        }
    }

    #[test]
    fn complex_coefficients_give_the_same_function() {
        let l = 5;
        let mut rng = Rng::new(15);
        let c: Vec<f64> = (0..sh_len(l)).map(|_| rng.normal()).collect();
        let v: [f64; 3] = [0.2, 0.7, -0.4];
        let n: f64 = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let (x, y, z) = (v[0] / n, v[1] / n, v[2] / n);
        let phi = y.atan2(x);
        let mut total = Complex64::new(0.0, 0.0);
        let mut p = vec![0.0; (l + 1) * (l + 2) / 2];
        crate::sh::legendre_normalized(l, z, &mut p);
        for band in 0..=l {
            let mut cc = vec![Complex64::new(0.0, 0.0); 2 * band + 1];
            complex_coeffs(band, &c[band * band..band * band + 2 * band + 1], &mut cc);
            for m in -(band as i64)..=(band as i64) {
                let am = m.unsigned_abs() as usize;
                let q = p[band * (band + 1) / 2 + am];
                // Complex Y_l^m with the Condon-Shortley phase.
                let y = if m >= 0 {
                    let s = if am.is_multiple_of(2) { 1.0 } else { -1.0 };
                    Complex64::from_polar(s * q, m as f64 * phi)
                } else {
                    Complex64::from_polar(q, m as f64 * phi)
                };
                total += cc[(m + band as i64) as usize] * y;
            }
        }
        assert!((total.re - evaluate(l, &c, v)).abs() < 1e-12 && total.im.abs() < 1e-12);
    }
}
