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
    batch: BatchTables,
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
        let batch = BatchTables::new(l_max, &runs);
        Self { l_max, n, betas, dtab, runs, per_beta, fft, batch }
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
    ///
    /// All `K_a x K_b` pairs go through the batched kernels at once: the
    /// products `conj(b_{j,lm'}) a_{i,lm}` (independent of `beta`) are formed
    /// once, each `beta` slice of the spectra is one pass of `d^l_{m'm}(beta)`
    /// over them, and the 2D DFTs run over all pairs together with the pair
    /// index innermost. On x86-64 CPUs with AVX2 and FMA the same code is run
    /// compiled for them (detected at run time); the two builds differ only
    /// in rounding (fused multiply-adds), about `1e-15` relative. Results do
    /// not depend on the thread count.
    pub fn correlate4(&self, a: &PreparedFactors, b: &PreparedFactors, ws: &mut GridWorkspace, out: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above).
            unsafe { self.correlate4_avx2(a, b, ws, out) };
            return;
        }
        self.correlate4_batched::<false>(a, b, ws, out)
    }

    /// [`So3Grid::correlate4`] compiled for AVX2 + FMA.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn correlate4_avx2(
        &self,
        a: &PreparedFactors,
        b: &PreparedFactors,
        ws: &mut GridWorkspace,
        out: &mut [f64],
    ) {
        self.correlate4_batched::<true>(a, b, ws, out)
    }

    #[inline(always)]
    fn correlate4_batched<const FMA: bool>(
        &self,
        a: &PreparedFactors,
        b: &PreparedFactors,
        ws: &mut GridWorkspace,
        out: &mut [f64],
    ) {
        let (n, l_max) = (self.n, self.l_max);
        let nn = n * n;
        let li = l_max as i64;
        let t = &self.batch;
        let (ka, kb) = (a.view.len(), b.view.len());
        // Pairs padded to whole lanes; the padding stays zero throughout.
        let pp = (ka * kb).div_ceil(LANES) * LANES;
        let w4 = 4 * pp;
        let out = &mut out[..n * nn];
        if pp == 0 {
            out.iter_mut().for_each(|x| *x = 0.0);
            return;
        }
        // Product table: per (l, m', m) of the half spectrum, the view products
        // (re, im) then the light products (re, im), pair `i * kb + j` innermost.
        // Every call writes the same entries, so the padding stays zero while
        // the layout is unchanged.
        if ws.prod_layout != (l_max, ka, kb) {
            ws.prod.clear();
            ws.prod.resize(t.half_terms * w4, 0.0);
            ws.prod_layout = (l_max, ka, kb);
        }
        for e in &t.half {
            let (amp, am) = (e.mp.unsigned_abs() as usize, e.m.unsigned_abs() as usize);
            let (bs, as_) = ((e.mp + li) as usize, (e.m + li) as usize);
            for l in e.l0..=l_max {
                let row = &mut ws.prod[(e.row + l - e.l0) * w4..(e.row + l - e.l0 + 1) * w4];
                for i in 0..ka {
                    let av = a.view[i].data[a.view[i].start[as_] + l - am];
                    let al = a.light[i].data[a.light[i].start[as_] + l - am];
                    for j in 0..kb {
                        let bv = b.view[j].data[b.view[j].start[bs] + l - amp];
                        let bl = b.light[j].data[b.light[j].start[bs] + l - amp];
                        let p = i * kb + j;
                        // conj(b) * a
                        row[p] = bv.re * av.re + bv.im * av.im;
                        row[pp + p] = bv.re * av.im - bv.im * av.re;
                        row[2 * pp + p] = bl.re * al.re + bl.im * al.im;
                        row[3 * pp + p] = bl.re * al.im - bl.im * al.re;
                    }
                }
            }
        }
        ws.spec.resize(w4, 0.0);
        for v in [&mut ws.zr, &mut ws.zi, &mut ws.wr, &mut ws.wi] {
            v.resize(nn * pp, 0.0);
        }
        for bi in 0..n {
            let tab = &self.dtab[bi * self.per_beta..(bi + 1) * self.per_beta];
            for e in &t.half {
                let cnt = l_max + 1 - e.l0;
                let d = &tab[e.dt_off..e.dt_off + cnt];
                let rows = &ws.prod[e.row * w4..(e.row + cnt) * w4];
                ws.spec.fill(0.0);
                for (&dl, row) in d.iter().zip(rows.chunks_exact(w4)) {
                    axpy::<FMA>(&mut ws.spec, dl, row);
                }
                // View spectrum in the real part, light in the imaginary part;
                // the mirrored entry holds conj(S_view) + i conj(S_light).
                let (sv, sl) = ws.spec.split_at(2 * pp);
                let (svr, svi) = sv.split_at(pp);
                let (slr, sli) = sl.split_at(pp);
                let (at, mi) = (e.at * pp..(e.at + 1) * pp, e.mirror * pp..(e.mirror + 1) * pp);
                for ((z, x), y) in ws.zr[at.clone()].iter_mut().zip(svr).zip(sli) {
                    *z = x - y;
                }
                for ((z, x), y) in ws.zi[at].iter_mut().zip(svi).zip(slr) {
                    *z = x + y;
                }
                for ((z, x), y) in ws.zr[mi.clone()].iter_mut().zip(svr).zip(sli) {
                    *z = x + y;
                }
                for ((z, x), y) in ws.zi[mi].iter_mut().zip(slr).zip(svi) {
                    *z = x - y;
                }
            }
            // Along m (to gamma) per m', then along m' (to alpha): [alpha][gamma][pair].
            for r in 0..n {
                let s = r * n * pp..(r + 1) * n * pp;
                dft_odd::<FMA>(
                    l_max,
                    &t.cos,
                    &t.sin,
                    pp,
                    &ws.zr[s.clone()],
                    &ws.zi[s.clone()],
                    &mut ws.wr[s.clone()],
                    &mut ws.wi[s],
                    &mut ws.dft,
                );
            }
            dft_odd::<FMA>(l_max, &t.cos, &t.sin, n * pp, &ws.wr, &ws.wi, &mut ws.zr, &mut ws.zi, &mut ws.dft);
            let o = &mut out[bi * nn..(bi + 1) * nn];
            for ja in 0..n {
                for jg in 0..n {
                    let at = (ja * n + jg) * pp;
                    let mut acc = [0.0; LANES];
                    for c in (0..pp).step_by(LANES) {
                        let (x, y) = (lanes(&ws.zr, at + c), lanes(&ws.zi, at + c));
                        for w in 0..LANES {
                            acc[w] = madd::<FMA>(acc[w], x[w], y[w]);
                        }
                    }
                    o[jg * n + ja] = acc.iter().sum();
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
    prod: Vec<f64>,
    /// `(L, K_a, K_b)` of the layout in `prod`.
    prod_layout: (usize, usize, usize),
    dft: Box<DftScratch>,
    spec: Vec<f64>,
    zr: Vec<f64>,
    zi: Vec<f64>,
    wr: Vec<f64>,
    wi: Vec<f64>,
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

/// Lanes of the batched kernels: every inner loop runs over a fixed-size
/// chunk of this many independent values (pairs, or pairs x `gamma`), so it
/// vectorizes without a remainder; the pair count is padded to a multiple.
const LANES: usize = 8;

/// Tables of the batched 4D path ([`So3Grid::correlate4`]).
struct BatchTables {
    /// The `(m', m)` with `m' > 0` or `m' = 0, m >= 0`: the other half of
    /// each spectrum follows by `S_{-m',-m} = conj(S_{m'm})`.
    half: Vec<HalfEntry>,
    /// Number of `(l, m', m)` terms over `half` (rows of the product table).
    half_terms: usize,
    /// `cos(2 pi k n / N)` and `sin(2 pi k n / N)` for `k, n = 1..=L`, row-major over `k`.
    cos: Vec<f64>,
    sin: Vec<f64>,
}

#[derive(Clone, Copy)]
struct HalfEntry {
    mp: i64,
    m: i64,
    /// Spectrum positions `(m' mod N) * N + (m mod N)` and of `(-m', -m)`.
    at: usize,
    mirror: usize,
    /// Start of this entry's `d^l_{m'm}` run inside one beta's table, its
    /// first `l`, and its first row in the product table.
    dt_off: usize,
    l0: usize,
    row: usize,
}

impl BatchTables {
    fn new(l_max: usize, runs: &[(usize, usize)]) -> Self {
        let n = 2 * l_max + 1;
        let li = l_max as i64;
        let mut half = Vec::new();
        let mut row = 0;
        let mut r = 0;
        for mp in -li..=li {
            for m in -li..=li {
                let (dt_off, l0) = runs[r];
                r += 1;
                if mp < 0 || (mp == 0 && m < 0) {
                    continue;
                }
                let pos = |a: i64, b: i64| a.rem_euclid(n as i64) as usize * n + b.rem_euclid(n as i64) as usize;
                half.push(HalfEntry { mp, m, at: pos(mp, m), mirror: pos(-mp, -m), dt_off, l0, row });
                row += l_max + 1 - l0;
            }
        }
        let (mut cos, mut sin) = (Vec::with_capacity(l_max * l_max), Vec::with_capacity(l_max * l_max));
        for k in 1..=l_max {
            for j in 1..=l_max {
                let t = std::f64::consts::TAU * ((k * j) % n) as f64 / n as f64;
                cos.push(t.cos());
                sin.push(t.sin());
            }
        }
        Self { half, half_terms: row, cos, sin }
    }
}

/// `acc + x * y`, fused in the kernels built for AVX2 + FMA (`FMA = true`,
/// which on x86-64 also use AVX2 intrinsics, so they may only run where
/// [`has_avx2_fma`]); the two builds differ only in rounding.
#[inline(always)]
fn madd<const FMA: bool>(acc: f64, x: f64, y: f64) -> f64 {
    if FMA {
        x.mul_add(y, acc)
    } else {
        acc + x * y
    }
}

/// Forward DFT of odd length `n = 2L+1` (`X_k = sum_j x_j e^{-2 pi i k j / n}`)
/// of `batch` interleaved transforms: element `j` of transform `b` is at
/// `j * batch + b` (real parts in `xr`, imaginary in `xi`), the output
/// likewise. Uses `x_j +- x_{n-j}` (the cosine and sine halves), i.e. `L^2`
/// complex-by-real products per cosine and sine instead of `n^2` complex ones.
/// `batch` is a multiple of [`LANES`]; the batch index is innermost.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn dft_odd<const FMA: bool>(
    l: usize,
    cos: &[f64],
    sin: &[f64],
    batch: usize,
    xr: &[f64],
    xi: &[f64],
    yr: &mut [f64],
    yi: &mut [f64],
    scratch: &mut DftScratch,
) {
    const MAXL: usize = MAX_HALF;
    assert!(l <= MAXL && batch.is_multiple_of(LANES));
    let n = 2 * l + 1;
    let (xr, xi) = (&xr[..n * batch], &xi[..n * batch]);
    let (yr, yi) = (&mut yr[..n * batch], &mut yi[..n * batch]);
    let DftScratch { uv: [ur, ui, vr, vi], sums } = scratch;
    for c in (0..batch).step_by(CHUNK) {
        let w = CHUNK.min(batch - c);
        let (x0r, x0i) = (&xr[c..c + w], &xi[c..c + w]);
        let (y0r, y0i) = (&mut yr[c..c + w], &mut yi[c..c + w]);
        y0r.copy_from_slice(x0r);
        y0i.copy_from_slice(x0i);
        for j in 1..=l {
            let (p, q) = (j * batch + c, (n - j) * batch + c);
            let (pr, pi, qr, qi) = (&xr[p..p + w], &xi[p..p + w], &xr[q..q + w], &xi[q..q + w]);
            let (ujr, uji, vjr, vji) =
                (&mut ur[j - 1][..w], &mut ui[j - 1][..w], &mut vr[j - 1][..w], &mut vi[j - 1][..w]);
            for t in 0..w {
                ujr[t] = pr[t] + qr[t];
                uji[t] = pi[t] + qi[t];
                vjr[t] = pr[t] - qr[t];
                vji[t] = pi[t] - qi[t];
                y0r[t] += ujr[t];
                y0i[t] += uji[t];
            }
        }
        let (x0r, x0i) = (&xr[c..c + w], &xi[c..c + w]);
        for k in 1..=l {
            let (ck, sk) = (&cos[(k - 1) * l..k * l], &sin[(k - 1) * l..k * l]);
            let (p, q) = (k * batch + c, (n - k) * batch + c);
            // p < q: bins k and n - k are disjoint runs.
            let (lo, hi) = yr.split_at_mut(q);
            let (ypr, yqr) = (&mut lo[p..p + w], &mut hi[..w]);
            let (lo, hi) = yi.split_at_mut(q);
            let (ypi, yqi) = (&mut lo[p..p + w], &mut hi[..w]);
            #[cfg(target_arch = "x86_64")]
            if FMA {
                // SAFETY: the FMA kernels only run where AVX2 and FMA are present.
                unsafe { bins_avx2(l, ck, sk, [&*ur, &*ui, &*vr, &*vi], [x0r, x0i], [ypr, ypi, yqr, yqi]) };
                continue;
            }
            let [ar, ai, br, bi] = sums.each_mut().map(|a| &mut a[..w]);
            for a in [&mut *ar, &mut *ai, &mut *br, &mut *bi] {
                a.fill(0.0);
            }
            for j in 0..l {
                axpy::<FMA>(ar, ck[j], &ur[j][..w]);
                axpy::<FMA>(ai, ck[j], &ui[j][..w]);
                axpy::<FMA>(br, sk[j], &vr[j][..w]);
                axpy::<FMA>(bi, sk[j], &vi[j][..w]);
            }
            // X_k = A - iB, X_{n-k} = A + iB.
            for ((((yp, yq), x0), a), b) in ypr.iter_mut().zip(yqr.iter_mut()).zip(x0r).zip(&*ar).zip(&*bi) {
                *yp = x0 + a + b;
                *yq = x0 + a - b;
            }
            for ((((yp, yq), x0), a), b) in ypi.iter_mut().zip(yqi.iter_mut()).zip(x0i).zip(&*ai).zip(&*br) {
                *yp = x0 + a - b;
                *yq = x0 + a + b;
            }
        }
    }
}
/// Bins `k` and `n - k` of [`dft_odd`] for one chunk: the cosine and sine
/// sums `A = x_0 + sum_j cos_j u_j`, `B = sum_j sin_j v_j` (`u` = `[ur, ui, vr, vi]`)
/// 8 lanes at a time with the accumulators in registers (the loop
/// vectorizer keeps them in memory), then `X_k = A - iB`, `X_{n-k} = A + iB`
/// into `y = [re_k, im_k, re_{n-k}, im_{n-k}]`. Each lane sums in the order
/// of the portable loop, with fused multiply-adds.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn bins_avx2(
    l: usize,
    cos: &[f64],
    sin: &[f64],
    u: [&[[f64; CHUNK]; MAX_HALF]; 4],
    x0: [&[f64]; 2],
    y: [&mut [f64]; 4],
) {
    use std::arch::x86_64::*;
    let w = x0[0].len();
    assert!(w.is_multiple_of(LANES) && w <= CHUNK && l <= MAX_HALF && cos.len() >= l && sin.len() >= l);
    assert!(x0[1].len() == w && y.iter().all(|o| o.len() == w));
    for t in (0..w).step_by(LANES) {
        let mut acc = [_mm256_setzero_pd(); 8];
        for j in 0..l {
            let (c, s) = (_mm256_set1_pd(cos[j]), _mm256_set1_pd(sin[j]));
            for (q, coef) in [c, c, s, s].into_iter().enumerate() {
                // SAFETY: t + 8 <= w <= CHUNK, inside row j of u[q].
                let p = u[q][j].as_ptr().add(t);
                acc[2 * q] = _mm256_fmadd_pd(coef, _mm256_loadu_pd(p), acc[2 * q]);
                acc[2 * q + 1] = _mm256_fmadd_pd(coef, _mm256_loadu_pd(p.add(4)), acc[2 * q + 1]);
            }
        }
        for h in 0..2 {
            // SAFETY: t + 4 h + 4 <= w, the length of x0[.] and y[.].
            let o = t + 4 * h;
            let (ar, ai, br, bi) = (acc[h], acc[2 + h], acc[4 + h], acc[6 + h]);
            let xr = _mm256_add_pd(_mm256_loadu_pd(x0[0].as_ptr().add(o)), ar);
            let xi = _mm256_add_pd(_mm256_loadu_pd(x0[1].as_ptr().add(o)), ai);
            _mm256_storeu_pd(y[0].as_mut_ptr().add(o), _mm256_add_pd(xr, bi));
            _mm256_storeu_pd(y[1].as_mut_ptr().add(o), _mm256_sub_pd(xi, br));
            _mm256_storeu_pd(y[2].as_mut_ptr().add(o), _mm256_sub_pd(xr, bi));
            _mm256_storeu_pd(y[3].as_mut_ptr().add(o), _mm256_add_pd(xi, br));
        }
    }
}

/// Scratch of [`dft_odd`] (kept in [`GridWorkspace`]: zeroing it per call
/// would cost more than the transform): per chunk of the batch, `x_j +- x_{n-j}`
/// (re and im) and the four cosine / sine sums of one `k`.
#[derive(Debug)]
struct DftScratch {
    uv: [[[f64; CHUNK]; MAX_HALF]; 4],
    sums: [[f64; CHUNK]; 4],
}

impl Default for DftScratch {
    fn default() -> Self {
        Self { uv: [[[0.0; CHUNK]; MAX_HALF]; 4], sums: [[0.0; CHUNK]; 4] }
    }
}

/// Batch values per pass of [`dft_odd`]: long enough for the loop
/// vectorizer, short enough that the pass stays in L1.
const CHUNK: usize = 32;

/// Largest `L` of [`dft_odd`] (the band limit of [`super::AlignParams`]).
const MAX_HALF: usize = 16;

/// `acc += c * x`, elementwise.
#[inline(always)]
fn axpy<const FMA: bool>(acc: &mut [f64], c: f64, x: &[f64]) {
    for (a, &u) in acc.iter_mut().zip(x) {
        *a = madd::<FMA>(*a, c, u);
    }
}

/// The `LANES` values of `x` from `at`.
#[inline(always)]
fn lanes(x: &[f64], at: usize) -> &[f64; LANES] {
    x[at..at + LANES].try_into().expect("LANES values")
}

/// Whether the AVX2/FMA build of the batched kernels can run here.
#[cfg(target_arch = "x86_64")]
fn has_avx2_fma() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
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
    fn batched_dft_equals_rustfft() {
        for l in [1usize, 4, 8] {
            let n = 2 * l + 1;
            let grid = So3Grid::new(l, 1.0);
            let batch = 2 * LANES;
            let mut rng = Rng::new(30 + l as u64);
            let x: Vec<Complex64> = (0..n * batch).map(|_| Complex64::new(rng.normal(), rng.normal())).collect();
            let xr: Vec<f64> = x.iter().map(|c| c.re).collect();
            let xi: Vec<f64> = x.iter().map(|c| c.im).collect();
            let (mut yr, mut yi) = (vec![0.0; n * batch], vec![0.0; n * batch]);
            let t = &grid.batch;
            let check = |yr: &[f64], yi: &[f64]| {
                for b in 0..batch {
                    let mut col: Vec<Complex64> = (0..n).map(|j| x[j * batch + b]).collect();
                    grid.fft.process(&mut col);
                    for (j, c) in col.iter().enumerate() {
                        let e = (Complex64::new(yr[j * batch + b], yi[j * batch + b]) - c).norm();
                        assert!(e < 1e-13 * n as f64, "L {l} transform {b} bin {j}: {e}");
                    }
                }
            };
            let mut sc = DftScratch::default();
            dft_odd::<false>(l, &t.cos, &t.sin, batch, &xr, &xi, &mut yr, &mut yi, &mut sc);
            check(&yr, &yi);
            #[cfg(target_arch = "x86_64")]
            if has_avx2_fma() {
                dft_odd::<true>(l, &t.cos, &t.sin, batch, &xr, &xi, &mut yr, &mut yi, &mut sc);
                check(&yr, &yi);
            }
        }
    }

    #[test]
    fn avx2_and_portable_kernels_agree() {
        let l = 5;
        let grid = So3Grid::new(l, std::f64::consts::FRAC_PI_2);
        let mut rng = Rng::new(31);
        let (fa, fb) = (random_factors(&mut rng, l, 4), random_factors(&mut rng, l, 3));
        let (pa, pb) = (PreparedFactors::new(&fa), PreparedFactors::new(&fb));
        let mut plain = vec![0.0; grid.len()];
        let mut ws = GridWorkspace::default();
        grid.correlate4_batched::<false>(&pa, &pb, &mut ws, &mut plain);
        let mut auto = vec![0.0; grid.len()];
        grid.correlate4(&pa, &pb, &mut ws, &mut auto);
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            let mut simd = vec![0.0; grid.len()];
            // SAFETY: checked just above.
            unsafe { grid.correlate4_avx2(&pa, &pb, &mut ws, &mut simd) };
            let scale = plain.iter().map(|x| x.abs()).fold(0.0, f64::max);
            let e = plain.iter().zip(&simd).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
            assert!(e < 1e-12 * scale, "{e} (scale {scale})");
            // The dispatched entry point takes the AVX2 build here.
            assert_eq!(auto, simd);
            return;
        }
        assert_eq!(auto, plain);
    }

    #[test]
    fn batched_correlation_of_single_and_empty_factors() {
        // One pair (padded to a whole lane) against direct evaluation; no pairs give zeros.
        let l = 2;
        let grid = So3Grid::new(l, 2.0);
        let mut rng = Rng::new(32);
        let (fa, fb) = (random_factors(&mut rng, l, 1), random_factors(&mut rng, l, 1));
        let (mut fast, mut slow) = (vec![0.0; grid.len()], vec![0.0; grid.len()]);
        let mut ws = GridWorkspace::default();
        grid.correlate4(&PreparedFactors::new(&fa), &PreparedFactors::new(&fb), &mut ws, &mut fast);
        grid.correlate4_direct(&fa, &fb, &mut slow);
        let scale = slow.iter().map(|x| x.abs()).fold(0.0, f64::max);
        let e = fast.iter().zip(&slow).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        assert!(e < 1e-11 * scale, "{e} (scale {scale})");
        let empty = PreparedFactors::new(&ShFactors::zeros(l, 0));
        fast.iter_mut().for_each(|x| *x = 1.0);
        grid.correlate4(&empty, &PreparedFactors::new(&fb), &mut ws, &mut fast);
        assert!(fast.iter().all(|&x| x == 0.0));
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
