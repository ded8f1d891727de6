//! Spherical correlation over SO(3) (dissertation eqs. 5.7-5.13).
//!
//! For band-limited `a`, `b` the correlation `C(R) = int b(w) (R a)(w) dw`
//! is `sum_l b_l^T D_l(R) a_l` (eq. 5.10). In the complex basis,
//! `C(alpha, beta, gamma) = sum_{m',m} e^{-i m' alpha} e^{-i m gamma} S_{m'm}(beta)`
//! with `S_{m'm}(beta) = sum_l conj(b_{lm'}) a_{lm} d^l_{m'm}(beta)` (eq. 5.11:
//! the SO(3) Fourier coefficients are products of SH coefficients). On a grid
//! of `N = 2L+1` values of each Euler angle, every `beta` slice is one 2D FFT
//! of size `N x N` over the two azimuths ([`So3Grid`]). The 4D case uses the
//! factorized form `a = sum_i a1_i (x) a2_i` (eq. 5.13):
//! `C(R) = sum_{i,j} C_{a1_i,b1_j}(R) C_{a2_i,b2_j}(R)`; since every 2D
//! correlation is real, the view and light spectra of one pair share one
//! complex FFT (real part view, imaginary part light).

use crate::sh::sh_len;
use crate::sh::wigner::{complex_coeffs, euler_zyz, small_d, Mat3, ShBlocks};
use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;

/// A 4D reflectance function in the tensor-product SH basis, factorized
/// into `k` products of a view and a light function (eq. 5.13):
/// `f(wv, wl) = sum_i view_i(wv) light_i(wl)`. Component `i` of each side is
/// `view[i * n .. (i+1) * n]`, `n = sh_len(l_max)`.
#[derive(Clone, Debug, PartialEq)]
pub struct ShFactors {
    pub l_max: usize,
    pub k: usize,
    pub view: Vec<f64>,
    pub light: Vec<f64>,
}

impl ShFactors {
    pub fn zeros(l_max: usize, k: usize) -> Self {
        let n = sh_len(l_max);
        Self { l_max, k, view: vec![0.0; k * n], light: vec![0.0; k * n] }
    }

    pub fn view_comp(&self, i: usize) -> &[f64] {
        let n = sh_len(self.l_max);
        &self.view[i * n..(i + 1) * n]
    }

    pub fn light_comp(&self, i: usize) -> &[f64] {
        let n = sh_len(self.l_max);
        &self.light[i * n..(i + 1) * n]
    }

    /// Squared L2 norm of the 4D function: `sum_ij (v_i.v_j)(l_i.l_j)`.
    pub fn norm2(&self) -> f64 {
        let mut s = 0.0;
        for i in 0..self.k {
            for j in 0..self.k {
                s += dot(self.view_comp(i), self.view_comp(j)) * dot(self.light_comp(i), self.light_comp(j));
            }
        }
        s.max(0.0)
    }

    /// The function rotated by `d` (both view and light directions).
    pub fn rotated(&self, d: &ShBlocks, transpose: bool) -> ShFactors {
        let n = sh_len(self.l_max);
        let mut out = ShFactors::zeros(self.l_max, self.k);
        for i in 0..self.k {
            let (src, dst) = (&self.view[i * n..(i + 1) * n], &mut out.view[i * n..(i + 1) * n]);
            if transpose {
                d.apply_transpose(src, dst)
            } else {
                d.apply(src, dst)
            }
            let (src, dst) = (&self.light[i * n..(i + 1) * n], &mut out.light[i * n..(i + 1) * n]);
            if transpose {
                d.apply_transpose(src, dst)
            } else {
                d.apply(src, dst)
            }
        }
        out
    }
}

pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Direct evaluation of the 2D correlation (eq. 5.10) under rotation `d`:
/// `b^T D a`.
pub fn correlate2_direct(a: &[f64], b: &[f64], d: &ShBlocks) -> f64 {
    let mut ra = vec![0.0; a.len()];
    d.apply(a, &mut ra);
    dot(b, &ra)
}

/// Direct evaluation of the factorized 4D correlation (eq. 5.13) under
/// rotation `d`: `sum_ij (b1_j^T D a1_i)(b2_j^T D a2_i)`.
pub fn correlate4_direct(a: &ShFactors, b: &ShFactors, d: &ShBlocks) -> f64 {
    let ra = a.rotated(d, false);
    let mut s = 0.0;
    for i in 0..a.k {
        for j in 0..b.k {
            s += dot(b.view_comp(j), ra.view_comp(i)) * dot(b.light_comp(j), ra.light_comp(i));
        }
    }
    s
}

/// Direct evaluation of the full tensor-product correlation (eq. 5.12) of
/// two functions given by their `n x n` SH coefficient matrices
/// (`a[p * n + q]`, view index `p`, light index `q`): `sum (D A D^T) .* B`.
/// `O(L^5)` per rotation; for the timing comparison of Table 5.2.
pub fn correlate4_tensor_direct(l_max: usize, a: &[f64], b: &[f64], d: &ShBlocks) -> f64 {
    let n = sh_len(l_max);
    // t = A D^T: rows of A rotated.
    let mut t = vec![0.0; n * n];
    for p in 0..n {
        d.apply(&a[p * n..(p + 1) * n], &mut t[p * n..(p + 1) * n]);
    }
    let mut col = vec![0.0; n];
    let mut rcol = vec![0.0; n];
    let mut s = 0.0;
    for q in 0..n {
        for p in 0..n {
            col[p] = t[p * n + q];
        }
        d.apply(&col, &mut rcol);
        for p in 0..n {
            s += rcol[p] * b[p * n + q];
        }
    }
    s
}

/// The rotation grid and its precomputed tables: `N = 2L+1` values of
/// `alpha` and `gamma` (`2 pi j / N`) and `N` tilts `beta_i = beta_max (i + 1/2) / N`
/// (midpoints, so no grid point sits on the gimbal pole). Grid values are
/// stored `[beta][gamma][alpha]`: index `(bi * N + jg) * N + ja`.
pub struct So3Grid {
    pub l_max: usize,
    pub n: usize,
    pub betas: Vec<f64>,
    /// Per beta, per `(m', m)` (row-major over `m' + L`, `m + L`), the values
    /// `d^l_{m'm}(beta)` for `l = max(|m'|,|m|) ..= L`, concatenated.
    dtab: Vec<f64>,
    /// Start of each `(m', m)` run inside one beta's table.
    runs: Vec<(usize, usize)>,
    per_beta: usize,
    fft: Arc<dyn Fft<f64>>,
}

impl std::fmt::Debug for So3Grid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("So3Grid").field("l_max", &self.l_max).field("n", &self.n).finish()
    }
}

/// Complex SH coefficients of one function, reordered by `m`: for each
/// `m = -L..=L` the run `c_{l m}` for `l = |m| ..= L` (so the inner sums of
/// [`So3Grid`] read contiguous memory).
#[derive(Clone, Debug)]
pub struct ByM {
    data: Vec<Complex64>,
    start: Vec<usize>,
}

impl ByM {
    pub fn new(l_max: usize, real: &[f64]) -> Self {
        let mut per_l: Vec<Vec<Complex64>> = Vec::with_capacity(l_max + 1);
        for l in 0..=l_max {
            let mut c = vec![Complex64::new(0.0, 0.0); 2 * l + 1];
            complex_coeffs(l, &real[l * l..l * l + 2 * l + 1], &mut c);
            per_l.push(c);
        }
        let mut data = Vec::with_capacity(sh_len(l_max));
        let mut start = Vec::with_capacity(2 * l_max + 1);
        let li = l_max as i64;
        for m in -li..=li {
            start.push(data.len());
            let am = m.unsigned_abs() as usize;
            for (l, c) in per_l.iter().enumerate().skip(am) {
                data.push(c[(m + l as i64) as usize]);
            }
        }
        Self { data, start }
    }
}

impl So3Grid {
    /// Grid for band `l_max` covering tilts `beta` in `(0, beta_max)`.
    pub fn new(l_max: usize, beta_max: f64) -> Self {
        let n = 2 * l_max + 1;
        let li = l_max as i64;
        let betas: Vec<f64> = (0..n).map(|i| beta_max * (i as f64 + 0.5) / n as f64).collect();
        let mut runs = Vec::with_capacity(n * n);
        let mut per_beta = 0;
        for mp in -li..=li {
            for m in -li..=li {
                let l0 = mp.unsigned_abs().max(m.unsigned_abs()) as usize;
                runs.push((per_beta, l0));
                per_beta += l_max + 1 - l0;
            }
        }
        let mut dtab = vec![0.0; per_beta * n];
        for (bi, &b) in betas.iter().enumerate() {
            let d = small_d(l_max, b);
            let mut r = 0;
            for mp in -li..=li {
                for m in -li..=li {
                    let (off, l0) = runs[r];
                    for l in l0..=l_max {
                        dtab[bi * per_beta + off + l - l0] = d.get(l, mp, m);
                    }
                    r += 1;
                }
            }
        }
        let fft = FftPlanner::new().plan_fft_forward(n);
        Self { l_max, n, betas, dtab, runs, per_beta, fft }
    }

    pub fn len(&self) -> usize {
        self.n * self.n * self.n
    }

    pub fn is_empty(&self) -> bool {
        false
    }

    /// Euler angles of grid point `index`.
    pub fn euler(&self, index: usize) -> (f64, f64, f64) {
        let n = self.n;
        let (bi, jg, ja) = (index / (n * n), (index / n) % n, index % n);
        let tau = std::f64::consts::TAU;
        (tau * ja as f64 / n as f64, self.betas[bi], tau * jg as f64 / n as f64)
    }

    /// Rotation matrix of grid point `index`.
    pub fn rotation(&self, index: usize) -> Mat3 {
        let (a, b, g) = self.euler(index);
        euler_zyz(a, b, g)
    }

    /// Writes `S_{m'm}(beta_bi)` of the pair `(a, b)` into the `N x N`
    /// spectrum `out`, stored at `(m' mod N, m mod N)`. For real functions
    /// `c_{l,-m} = (-1)^m conj(c_{lm})` and `d^l_{-m',-m} = (-1)^{m'-m} d^l_{m'm}`,
    /// so `S_{-m',-m} = conj(S_{m'm})`: only half the sums are computed.
    fn spectrum(&self, bi: usize, a: &ByM, b: &ByM, out: &mut [Complex64]) {
        let n = self.n;
        let li = self.l_max as i64;
        let tab = &self.dtab[bi * self.per_beta..(bi + 1) * self.per_beta];
        let mut r = 0;
        for mp in -li..=li {
            let row = mp.rem_euclid(n as i64) as usize;
            let nrow = (-mp).rem_euclid(n as i64) as usize;
            let bs = b.start[(mp + li) as usize];
            let amp = mp.unsigned_abs() as usize;
            for m in -li..=li {
                let (off, l0) = self.runs[r];
                r += 1;
                if mp < 0 || (mp == 0 && m < 0) {
                    continue;
                }
                let am = m.unsigned_abs() as usize;
                let as_ = a.start[(m + li) as usize];
                let cnt = self.l_max + 1 - l0;
                let dv = &tab[off..off + cnt];
                let av = &a.data[as_ + (l0 - am)..as_ + (l0 - am) + cnt];
                let bv = &b.data[bs + (l0 - amp)..bs + (l0 - amp) + cnt];
                let (mut re, mut im) = (0.0, 0.0);
                for ((d, x), y) in dv.iter().zip(bv).zip(av) {
                    // conj(b) * a * d
                    re += d * (x.re * y.re + x.im * y.im);
                    im += d * (x.re * y.im - x.im * y.re);
                }
                out[row * n + m.rem_euclid(n as i64) as usize] = Complex64::new(re, im);
                out[nrow * n + (-m).rem_euclid(n as i64) as usize] = Complex64::new(re, -im);
            }
        }
    }

    /// In-place 2D FFT of `count` consecutive `N x N` blocks; block `p`
    /// afterwards holds `[gamma][alpha]`.
    fn fft2(&self, buf: &mut [Complex64], tmp: &mut [Complex64]) {
        let n = self.n;
        self.fft.process(buf);
        for (blk, t) in buf.chunks_exact(n * n).zip(tmp.chunks_exact_mut(n * n)) {
            for i in 0..n {
                for j in 0..n {
                    t[j * n + i] = blk[i * n + j];
                }
            }
        }
        self.fft.process(tmp);
        buf.copy_from_slice(tmp);
    }

    /// The 2D correlation `C(R) = b^T D(R) a` (eq. 5.10) at every grid point,
    /// by one FFT per `beta` (eq. 5.11). `out` has [`So3Grid::len`] entries.
    pub fn correlate2(&self, a: &[f64], b: &[f64], out: &mut [f64]) {
        let (ca, cb) = (ByM::new(self.l_max, a), ByM::new(self.l_max, b));
        let n = self.n;
        let mut buf = vec![Complex64::new(0.0, 0.0); n * n];
        let mut tmp = buf.clone();
        for bi in 0..n {
            self.spectrum(bi, &ca, &cb, &mut buf);
            self.fft2(&mut buf, &mut tmp);
            for (o, v) in out[bi * n * n..(bi + 1) * n * n].iter_mut().zip(&buf) {
                *o = v.re;
            }
        }
    }

    /// The factorized 4D correlation (eq. 5.13) at every grid point.
    pub fn correlate4(&self, a: &PreparedFactors, b: &PreparedFactors, ws: &mut GridWorkspace, out: &mut [f64]) {
        let n = self.n;
        let nn = n * n;
        let pairs = a.view.len() * b.view.len();
        let zero = Complex64::new(0.0, 0.0);
        ws.buf.resize(pairs * nn, zero);
        ws.tmp.resize(pairs * nn, zero);
        ws.sv.resize(nn, zero);
        ws.sl.resize(nn, zero);
        for bi in 0..n {
            let mut p = 0;
            for i in 0..a.view.len() {
                for j in 0..b.view.len() {
                    self.spectrum(bi, &a.view[i], &b.view[j], &mut ws.sv);
                    self.spectrum(bi, &a.light[i], &b.light[j], &mut ws.sl);
                    // View spectrum in the real part of the output, light in the imaginary.
                    for ((o, v), l) in ws.buf[p * nn..(p + 1) * nn].iter_mut().zip(&ws.sv).zip(&ws.sl) {
                        *o = Complex64::new(v.re - l.im, v.im + l.re);
                    }
                    p += 1;
                }
            }
            self.fft2(&mut ws.buf, &mut ws.tmp);
            let o = &mut out[bi * nn..(bi + 1) * nn];
            o.iter_mut().for_each(|x| *x = 0.0);
            for blk in ws.buf.chunks_exact(nn) {
                for (x, v) in o.iter_mut().zip(blk) {
                    *x += v.re * v.im;
                }
            }
        }
    }

    /// Direct evaluation of eq. 5.10 at every grid point (`O(L^3)` each), for
    /// checking the FFT path and for the timings of Table 5.1.
    pub fn correlate2_direct(&self, a: &[f64], b: &[f64], out: &mut [f64]) {
        for (i, o) in out.iter_mut().enumerate().take(self.len()) {
            let (al, be, ga) = self.euler(i);
            let d = crate::sh::wigner::real_wigner_euler(self.l_max, al, be, ga);
            *o = correlate2_direct(a, b, &d);
        }
    }

    /// Direct evaluation of eq. 5.13 at every grid point.
    pub fn correlate4_direct(&self, a: &ShFactors, b: &ShFactors, out: &mut [f64]) {
        for (i, o) in out.iter_mut().enumerate().take(self.len()) {
            let (al, be, ga) = self.euler(i);
            let d = crate::sh::wigner::real_wigner_euler(self.l_max, al, be, ga);
            *o = correlate4_direct(a, b, &d);
        }
    }
}

/// A factorized function with its components in the complex, by-`m` layout.
#[derive(Clone, Debug)]
pub struct PreparedFactors {
    pub view: Vec<ByM>,
    pub light: Vec<ByM>,
}

impl PreparedFactors {
    pub fn new(f: &ShFactors) -> Self {
        Self {
            view: (0..f.k).map(|i| ByM::new(f.l_max, f.view_comp(i))).collect(),
            light: (0..f.k).map(|i| ByM::new(f.l_max, f.light_comp(i))).collect(),
        }
    }
}

/// Scratch buffers of [`So3Grid::correlate4`], reused across texels.
#[derive(Default, Debug)]
pub struct GridWorkspace {
    buf: Vec<Complex64>,
    tmp: Vec<Complex64>,
    sv: Vec<Complex64>,
    sl: Vec<Complex64>,
}

/// Index of the grid maximum. Ties (values within `1e-9` of the range of
/// the grid, e.g. for rotation-invariant functions) go to the point with the
/// smallest rotation angle, then to the lowest index, so the choice is
/// deterministic and prefers "no rotation" when the data cannot tell.
pub fn argmax_grid(grid: &So3Grid, values: &[f64]) -> usize {
    let mut best = f64::NEG_INFINITY;
    let mut lo = f64::INFINITY;
    for &v in values {
        if v.is_finite() {
            best = best.max(v);
            lo = lo.min(v);
        }
    }
    if !best.is_finite() {
        return 0;
    }
    let tol = 1e-9 * (best - lo).abs().max(best.abs()).max(f64::MIN_POSITIVE);
    let mut pick = (usize::MAX, f64::INFINITY);
    for (i, &v) in values.iter().enumerate() {
        if v.is_finite() && v >= best - tol {
            let ang = crate::sh::wigner::rotation_angle(&grid.rotation(i));
            if ang < pick.1 - 1e-12 {
                pick = (i, ang);
            }
        }
    }
    pick.0
}

/// Up to `count` grid maxima that are not neighbours of one another (in the
/// grid's `beta` / `gamma` / `alpha` steps, azimuths periodic), best first,
/// ties broken as in [`argmax_grid`] for the first and by index after. A
/// grid this coarse (21 degrees in the azimuths at `L = 8`) can rank a
/// secondary peak above the cell of the true one; refining a few
/// candidates and keeping the best refined one avoids that.
pub fn grid_candidates(grid: &So3Grid, values: &[f64], count: usize) -> Vec<usize> {
    let first = argmax_grid(grid, values);
    let mut out = vec![first];
    if count <= 1 {
        return out;
    }
    let pool = (32 * count).min(values.len());
    let mut idx: Vec<usize> = (0..values.len()).filter(|&i| values[i].is_finite()).collect();
    let key = |i: &usize| (std::cmp::Reverse(OrdF64(values[*i])), *i);
    if idx.len() > pool {
        idx.select_nth_unstable_by_key(pool - 1, key);
        idx.truncate(pool);
    }
    idx.sort_unstable_by_key(key);
    let n = grid.n as i64;
    let near = |a: usize, b: usize| {
        let (ab, ag, aa) = ((a / (grid.n * grid.n)) as i64, ((a / grid.n) % grid.n) as i64, (a % grid.n) as i64);
        let (bb, bg, ba) = ((b / (grid.n * grid.n)) as i64, ((b / grid.n) % grid.n) as i64, (b % grid.n) as i64);
        let per = |d: i64| d.rem_euclid(n).min((-d).rem_euclid(n));
        (ab - bb).abs() <= 1 && per(ag - bg) <= 1 && per(aa - ba) <= 1
    };
    for i in idx {
        if out.len() >= count {
            break;
        }
        if out.iter().all(|&o| !near(o, i)) {
            out.push(i);
        }
    }
    out
}

struct OrdF64(f64);
impl PartialEq for OrdF64 {
    fn eq(&self, other: &Self) -> bool {
        self.0.total_cmp(&other.0).is_eq()
    }
}
impl Eq for OrdF64 {}
impl PartialOrd for OrdF64 {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for OrdF64 {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::sh::wigner::{exp_so3, real_wigner};

    fn random_factors(rng: &mut Rng, l: usize, k: usize) -> ShFactors {
        let n = sh_len(l);
        ShFactors {
            l_max: l,
            k,
            view: (0..k * n).map(|_| rng.normal()).collect(),
            light: (0..k * n).map(|_| rng.normal()).collect(),
        }
    }

    #[test]
    fn fft_correlation_equals_direct_evaluation_on_the_grid() {
        let l = 4;
        let grid = So3Grid::new(l, std::f64::consts::PI);
        let mut rng = Rng::new(21);
        let a: Vec<f64> = (0..sh_len(l)).map(|_| rng.normal()).collect();
        let b: Vec<f64> = (0..sh_len(l)).map(|_| rng.normal()).collect();
        let (mut fast, mut slow) = (vec![0.0; grid.len()], vec![0.0; grid.len()]);
        grid.correlate2(&a, &b, &mut fast);
        grid.correlate2_direct(&a, &b, &mut slow);
        let scale = slow.iter().map(|x| x.abs()).fold(0.0, f64::max);
        let e = fast.iter().zip(&slow).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        assert!(e < 1e-11 * scale, "{e} (scale {scale})");

        let (fa, fb) = (random_factors(&mut rng, l, 3), random_factors(&mut rng, l, 2));
        let mut ws = GridWorkspace::default();
        grid.correlate4(&PreparedFactors::new(&fa), &PreparedFactors::new(&fb), &mut ws, &mut fast);
        grid.correlate4_direct(&fa, &fb, &mut slow);
        let scale = slow.iter().map(|x| x.abs()).fold(0.0, f64::max);
        let e = fast.iter().zip(&slow).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        assert!(e < 1e-10 * scale, "{e} (scale {scale})");
    }

    #[test]
    fn factorized_correlation_equals_the_tensor_product_sum() {
        // eq. 5.13 against eq. 5.12 built from the full coefficient matrix.
        let l = 3;
        let n = sh_len(l);
        let mut rng = Rng::new(22);
        let (fa, fb) = (random_factors(&mut rng, l, 2), random_factors(&mut rng, l, 3));
        let tensor = |f: &ShFactors| {
            let mut t = vec![0.0; n * n];
            for i in 0..f.k {
                for p in 0..n {
                    for q in 0..n {
                        t[p * n + q] += f.view_comp(i)[p] * f.light_comp(i)[q];
                    }
                }
            }
            t
        };
        let d = real_wigner(l, &exp_so3([0.3, -1.2, 0.5]));
        let x = correlate4_direct(&fa, &fb, &d);
        let y = correlate4_tensor_direct(l, &tensor(&fa), &tensor(&fb), &d);
        assert!((x - y).abs() < 1e-10 * x.abs().max(1.0), "{x} vs {y}");
    }

    #[test]
    fn correlation_peaks_at_the_rotation_that_produced_the_function() {
        let l = 6;
        let grid = So3Grid::new(l, std::f64::consts::PI);
        let mut rng = Rng::new(23);
        let a = random_factors(&mut rng, l, 2);
        let idx = 7 * grid.n * grid.n + 3 * grid.n + 11;
        let r = grid.rotation(idx);
        let b = a.rotated(&real_wigner(l, &r), false);
        let mut vals = vec![0.0; grid.len()];
        grid.correlate4(&PreparedFactors::new(&a), &PreparedFactors::new(&b), &mut GridWorkspace::default(), &mut vals);
        assert_eq!(argmax_grid(&grid, &vals), idx);
    }

    #[test]
    fn grid_candidates_are_separate_maxima_best_first() {
        let grid = So3Grid::new(3, std::f64::consts::PI);
        let n = grid.n;
        let at = |b: usize, g: usize, a: usize| (b * n + g) * n + a;
        let mut vals = vec![0.0; grid.len()];
        vals[at(2, 3, 0)] = 5.0;
        // A neighbour across the periodic alpha seam: not a separate maximum.
        vals[at(2, 3, n - 1)] = 4.5;
        vals[at(5, 0, 4)] = 3.0;
        vals[at(0, 6, 6)] = 2.0;
        assert_eq!(grid_candidates(&grid, &vals, 3), vec![at(2, 3, 0), at(5, 0, 4), at(0, 6, 6)]);
        assert_eq!(grid_candidates(&grid, &vals, 1), vec![at(2, 3, 0)]);
    }

    #[test]
    fn ties_go_to_the_smallest_rotation() {
        let grid = So3Grid::new(2, std::f64::consts::FRAC_PI_2);
        let vals = vec![1.0; grid.len()];
        let i = argmax_grid(&grid, &vals);
        let smallest =
            (0..grid.len()).map(|k| crate::sh::wigner::rotation_angle(&grid.rotation(k))).fold(f64::INFINITY, f64::min);
        assert!((crate::sh::wigner::rotation_angle(&grid.rotation(i)) - smallest).abs() < 1e-12);
        assert_eq!(argmax_grid(&grid, &vec![f64::NAN; grid.len()]), 0);
    }
}
