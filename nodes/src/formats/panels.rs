//! Whole-image DFMF decode as a matrix-vector product: the texel-major
//! `S V` factor (K values per texel, as the file stores it) is re-laid out
//! once into panels of 16 texels, component-major inside a panel, so one
//! image is `K` broadcast multiply-adds over 16 lanes per panel with no
//! horizontal sums, and a batch of images is a matrix-matrix product that
//! widens each panel once and reuses it for every image.
//!
//! Half-float files keep half-float panels (half the bytes to stream),
//! widened in registers (AVX-512 or F16C, chosen once per call). Every lane
//! sums its components in order `k = 0, 1, ...` in f32, multiply then add
//! (no FMA), exactly as [`texel`] does for one texel, so random access,
//! whole images and batches agree bit for bit, on every instruction set and
//! thread count.

use half::f16;

/// Texels per panel.
pub(crate) const LANES: usize = 16;

/// Sixteen channel values, one per panel lane.
pub(crate) type Lanes = [f32; LANES];

/// Images decoded together by the batch kernel (one or two registers each).
pub(crate) const BATCH: usize = 8;

/// One channel's spatial factor in panels.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Panels {
    k: usize,
    halves: Vec<f16>,
    floats: Vec<f32>,
}

/// The instruction set of the kernels, detected once per decode call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Isa {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Isa {
    pub(crate) fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("f16c") {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }

    /// Every instruction set this CPU can run (for tests).
    #[cfg(test)]
    pub(crate) fn available() -> Vec<Self> {
        let mut v = vec![Isa::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("f16c") {
                v.push(Isa::Avx2);
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                v.push(Isa::Avx512);
            }
        }
        v
    }
}

impl Panels {
    /// From `sv` (texels x k, row-major); `half` when the values are f16.
    pub(crate) fn new(sv: &[f32], k: usize, half: bool) -> Self {
        let texels = sv.len().checked_div(k).unwrap_or(0);
        let n = texels.div_ceil(LANES) * LANES * k;
        let mut floats = vec![0f32; n];
        for j in 0..texels {
            let (p, lane) = (j / LANES, j % LANES);
            for t in 0..k {
                floats[(p * k + t) * LANES + lane] = sv[j * k + t];
            }
        }
        if half {
            let halves = floats.iter().map(|&x| f16::from_f32(x)).collect();
            Self { k, halves, floats: Vec::new() }
        } else {
            Self { k, halves: Vec::new(), floats }
        }
    }

    /// Channel values of the 16 texels of panel `p` under the U row `u`
    /// (`u.len() == k`).
    #[inline]
    pub(crate) fn panel(&self, isa: Isa, p: usize, u: &[f32], acc: &mut Lanes) {
        let n = self.k * LANES;
        if self.halves.is_empty() {
            let rows = &self.floats[p * n..(p + 1) * n];
            match isa {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `detect` found AVX-512F
                Isa::Avx512 => unsafe { x86::f32_avx512(rows, u, acc) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `detect` found AVX2
                Isa::Avx2 => unsafe { x86::f32_avx2(rows, u, acc) },
                Isa::Portable => f32_portable(rows, u, acc),
            }
        } else {
            let rows = &self.halves[p * n..(p + 1) * n];
            match isa {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `detect` found AVX-512F
                Isa::Avx512 => unsafe { x86::f16_avx512(rows, u, acc) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `detect` found AVX2 and F16C
                Isa::Avx2 => unsafe { x86::f16_avx2(rows, u, acc) },
                Isa::Portable => f16_portable(rows, u, acc),
            }
        }
    }

    /// Panels `p .. p + 4` at once ([`Panels::panel`] for each): four
    /// independent accumulator chains hide the latency of the adds.
    #[inline]
    pub(crate) fn panels4(&self, isa: Isa, p: usize, u: &[f32], acc: &mut [Lanes; 4]) {
        let n = self.k * LANES;
        match (isa, self.halves.is_empty()) {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `detect` found AVX-512F
            (Isa::Avx512, false) => unsafe { x86::f16x4_avx512(&self.halves[p * n..(p + 4) * n], u, acc) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `detect` found AVX-512F
            (Isa::Avx512, true) => unsafe { x86::f32x4_avx512(&self.floats[p * n..(p + 4) * n], u, acc) },
            _ => {
                for (q, a) in acc.iter_mut().enumerate() {
                    self.panel(isa, p + q, u, a);
                }
            }
        }
    }

    /// Panel `p` widened to f32 into `rows` (`k * 16` values), for reuse by
    /// several images ([`batch`]).
    pub(crate) fn widen(&self, isa: Isa, p: usize, rows: &mut [f32]) {
        let n = self.k * LANES;
        if self.halves.is_empty() {
            rows.copy_from_slice(&self.floats[p * n..(p + 1) * n]);
            return;
        }
        let halves = &self.halves[p * n..(p + 1) * n];
        match isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `detect` found AVX-512F
            Isa::Avx512 => unsafe { x86::widen_avx512(halves, rows) },
            // f16 -> f32 is exact; F16C when available (runtime detection in `half`)
            _ => half::slice::HalfFloatSliceExt::convert_to_f32_slice(halves, rows),
        }
    }
}

/// `out[t * C + c] = accs[first + c * step][t]` for the first `m` texels of
/// a panel and `C = channels`: the pixel-interleaved layout of decoded
/// images (three full channels by permutes).
#[inline]
pub(crate) fn interleave(
    isa: Isa,
    accs: &[Lanes],
    first: usize,
    step: usize,
    channels: usize,
    m: usize,
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx512 && channels == 3 && m == LANES {
        let out: &mut [f32; 3 * LANES] = (&mut out[..3 * LANES]).try_into().unwrap();
        let a = [&accs[first], &accs[first + step], &accs[first + 2 * step]];
        // SAFETY: `detect` found AVX-512F
        unsafe { x86::interleave3_avx512(a, out) };
        return;
    }
    let _ = isa;
    for ci in 0..channels {
        for (o, &x) in out[ci..].iter_mut().step_by(channels).zip(&accs[first + ci * step][..m]) {
            *o = x;
        }
    }
}

/// The U rows of up to [`BATCH`] images transposed for [`batch`]:
/// `ut[t][i]` is component `t` of image `i`, zero for missing images.
pub(crate) fn transpose_block(us: &[&[f32]], k: usize) -> Vec<[f32; BATCH]> {
    (0..k).map(|t| std::array::from_fn(|i| us.get(i).map_or(0.0, |u| u[t]))).collect()
}

/// `accs[i][lane] = sum_t ut[t][i] rows[t][lane]` for the [`BATCH`] images
/// of a block, from widened panel rows: the same operations and order as
/// [`Panels::panel`].
pub(crate) fn batch(isa: Isa, rows: &[f32], ut: &[[f32; BATCH]], accs: &mut [Lanes; BATCH]) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `detect` found AVX-512F
        Isa::Avx512 => unsafe { x86::block_avx512(rows, ut, accs) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => {
            let (lo, hi) = accs.split_at_mut(BATCH / 2);
            // SAFETY: `detect` found AVX2
            unsafe {
                x86::block_avx2(rows, ut, 0, lo.try_into().unwrap());
                x86::block_avx2(rows, ut, BATCH / 2, hi.try_into().unwrap());
            }
        }
        Isa::Portable => {
            for (i, acc) in accs.iter_mut().enumerate() {
                *acc = [0.0; LANES];
                for (row, u) in rows.chunks_exact(LANES).zip(ut) {
                    for (a, &x) in acc.iter_mut().zip(row) {
                        *a += u[i] * x;
                    }
                }
            }
        }
    }
}

fn f32_portable(rows: &[f32], u: &[f32], acc: &mut Lanes) {
    *acc = [0.0; LANES];
    for (row, &uk) in rows.chunks_exact(LANES).zip(u) {
        for (a, &x) in acc.iter_mut().zip(row) {
            *a += uk * x;
        }
    }
}

fn f16_portable(rows: &[f16], u: &[f32], acc: &mut Lanes) {
    *acc = [0.0; LANES];
    for (row, &uk) in rows.chunks_exact(LANES).zip(u) {
        for (a, &x) in acc.iter_mut().zip(row) {
            *a += uk * x.to_f32();
        }
    }
}

/// The kernels with intrinsics: one or two registers per 16 lanes, products
/// rounded before the add as in the portable code.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Lanes, BATCH, LANES};
    use half::f16;
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn f16_avx512(rows: &[f16], u: &[f32], acc: &mut Lanes) {
        let mut a = _mm512_setzero_ps();
        for (row, &uk) in rows.chunks_exact(LANES).zip(u) {
            // SAFETY: a row is 16 halves = 32 bytes
            let h = unsafe { _mm256_loadu_si256(row.as_ptr() as *const __m256i) };
            a = _mm512_add_ps(a, _mm512_mul_ps(_mm512_set1_ps(uk), _mm512_cvtph_ps(h)));
        }
        // SAFETY: acc holds 16 f32
        unsafe { _mm512_storeu_ps(acc.as_mut_ptr(), a) };
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn f32_avx512(rows: &[f32], u: &[f32], acc: &mut Lanes) {
        let mut a = _mm512_setzero_ps();
        for (row, &uk) in rows.chunks_exact(LANES).zip(u) {
            // SAFETY: a row is 16 f32
            let x = unsafe { _mm512_loadu_ps(row.as_ptr()) };
            a = _mm512_add_ps(a, _mm512_mul_ps(_mm512_set1_ps(uk), x));
        }
        // SAFETY: acc holds 16 f32
        unsafe { _mm512_storeu_ps(acc.as_mut_ptr(), a) };
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn block_avx512(rows: &[f32], ut: &[[f32; BATCH]], acc: &mut [Lanes; BATCH]) {
        let mut a = [_mm512_setzero_ps(); BATCH];
        for (row, u) in rows.chunks_exact(LANES).zip(ut) {
            // SAFETY: a row is 16 f32
            let x = unsafe { _mm512_loadu_ps(row.as_ptr()) };
            for i in 0..BATCH {
                a[i] = _mm512_add_ps(a[i], _mm512_mul_ps(_mm512_set1_ps(u[i]), x));
            }
        }
        for i in 0..BATCH {
            // SAFETY: acc[i] holds 16 f32
            unsafe { _mm512_storeu_ps(acc[i].as_mut_ptr(), a[i]) };
        }
    }

    /// Four consecutive panels (`rows` = 4 k rows) under one U row.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn f16x4_avx512(rows: &[f16], u: &[f32], acc: &mut [Lanes; 4]) {
        let n = rows.len() / 4;
        let k = n / LANES;
        let u = &u[..k];
        let p = rows.as_ptr() as *const __m256i;
        let mut a = [_mm512_setzero_ps(); 4];
        for (t, &uk) in u.iter().enumerate() {
            let b = _mm512_set1_ps(uk);
            for (q, aq) in a.iter_mut().enumerate() {
                // SAFETY: row t of panel q, 32 bytes inside `rows` (4 k rows of 16 halves)
                let h = unsafe { _mm256_loadu_si256(p.add(q * k + t)) };
                *aq = _mm512_add_ps(*aq, _mm512_mul_ps(b, _mm512_cvtph_ps(h)));
            }
        }
        for (aq, out) in a.iter().zip(acc.iter_mut()) {
            // SAFETY: out holds 16 f32
            unsafe { _mm512_storeu_ps(out.as_mut_ptr(), *aq) };
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn f32x4_avx512(rows: &[f32], u: &[f32], acc: &mut [Lanes; 4]) {
        let n = rows.len() / 4;
        let k = n / LANES;
        let u = &u[..k];
        let mut a = [_mm512_setzero_ps(); 4];
        for (t, &uk) in u.iter().enumerate() {
            let b = _mm512_set1_ps(uk);
            for (q, aq) in a.iter_mut().enumerate() {
                // SAFETY: row t of panel q, 16 f32 inside `rows` (4 k rows of 16)
                let x = unsafe { _mm512_loadu_ps(rows.as_ptr().add((q * k + t) * LANES)) };
                *aq = _mm512_add_ps(*aq, _mm512_mul_ps(b, x));
            }
        }
        for (aq, out) in a.iter().zip(acc.iter_mut()) {
            // SAFETY: out holds 16 f32
            unsafe { _mm512_storeu_ps(out.as_mut_ptr(), *aq) };
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn widen_avx512(halves: &[f16], out: &mut [f32]) {
        for (h, o) in halves.chunks_exact(LANES).zip(out.chunks_exact_mut(LANES)) {
            // SAFETY: 16 halves in, 16 f32 out
            unsafe {
                let x = _mm512_cvtph_ps(_mm256_loadu_si256(h.as_ptr() as *const __m256i));
                _mm512_storeu_ps(o.as_mut_ptr(), x);
            }
        }
    }

    /// For output register `o` of [`interleave3_avx512`]: indices into
    /// (channel 0, channel 1), indices into channel 2, and the lanes taken
    /// from channel 2 (element `16 o + t` is channel `i % 3` of texel `i / 3`).
    const fn interleave3_indices(o: usize) -> ([i32; 16], [i32; 16], u16) {
        let (mut ab, mut cz, mut from_z) = ([0i32; 16], [0i32; 16], 0u16);
        let mut t = 0;
        while t < 16 {
            let i = 16 * o + t;
            let (ch, tex) = ((i % 3) as i32, (i / 3) as i32);
            ab[t] = ch * 16 + tex;
            cz[t] = tex;
            if ch == 2 {
                from_z |= 1 << t;
            }
            t += 1;
        }
        (ab, cz, from_z)
    }
    const INTERLEAVE3: [([i32; 16], [i32; 16], u16); 3] =
        [interleave3_indices(0), interleave3_indices(1), interleave3_indices(2)];

    /// `out[3 t + c] = a[c][t]`: two permutes per output register.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn interleave3_avx512(a: [&Lanes; 3], out: &mut [f32; 48]) {
        // SAFETY: each input holds 16 f32
        let (x, y, z) =
            unsafe { (_mm512_loadu_ps(a[0].as_ptr()), _mm512_loadu_ps(a[1].as_ptr()), _mm512_loadu_ps(a[2].as_ptr())) };
        for (o, (ab, cz, from_z)) in INTERLEAVE3.iter().enumerate() {
            // SAFETY: the index arrays hold 16 i32; out holds 48 f32
            unsafe {
                let ab = _mm512_loadu_si512(ab.as_ptr() as *const __m512i);
                let cz = _mm512_loadu_si512(cz.as_ptr() as *const __m512i);
                let v = _mm512_mask_permutexvar_ps(_mm512_permutex2var_ps(x, ab, y), *from_z, cz, z);
                _mm512_storeu_ps(out.as_mut_ptr().add(16 * o), v);
            }
        }
    }

    #[target_feature(enable = "avx2,f16c")]
    pub(super) unsafe fn f16_avx2(rows: &[f16], u: &[f32], acc: &mut Lanes) {
        let (mut lo, mut hi) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        for (row, &uk) in rows.chunks_exact(LANES).zip(u) {
            let p = row.as_ptr() as *const __m128i;
            // SAFETY: a row is 16 halves = 2 x 16 bytes
            let (h0, h1) = unsafe { (_mm_loadu_si128(p), _mm_loadu_si128(p.add(1))) };
            let b = _mm256_set1_ps(uk);
            lo = _mm256_add_ps(lo, _mm256_mul_ps(b, _mm256_cvtph_ps(h0)));
            hi = _mm256_add_ps(hi, _mm256_mul_ps(b, _mm256_cvtph_ps(h1)));
        }
        // SAFETY: acc holds 16 f32
        unsafe {
            _mm256_storeu_ps(acc.as_mut_ptr(), lo);
            _mm256_storeu_ps(acc.as_mut_ptr().add(8), hi);
        }
    }

    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn f32_avx2(rows: &[f32], u: &[f32], acc: &mut Lanes) {
        let (mut lo, mut hi) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        for (row, &uk) in rows.chunks_exact(LANES).zip(u) {
            // SAFETY: a row is 16 f32
            let (x0, x1) = unsafe { (_mm256_loadu_ps(row.as_ptr()), _mm256_loadu_ps(row.as_ptr().add(8))) };
            let b = _mm256_set1_ps(uk);
            lo = _mm256_add_ps(lo, _mm256_mul_ps(b, x0));
            hi = _mm256_add_ps(hi, _mm256_mul_ps(b, x1));
        }
        // SAFETY: acc holds 16 f32
        unsafe {
            _mm256_storeu_ps(acc.as_mut_ptr(), lo);
            _mm256_storeu_ps(acc.as_mut_ptr().add(8), hi);
        }
    }

    /// Images `first .. first + 4` of a block.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn block_avx2(rows: &[f32], ut: &[[f32; BATCH]], first: usize, acc: &mut [Lanes; 4]) {
        let mut lo = [_mm256_setzero_ps(); 4];
        let mut hi = [_mm256_setzero_ps(); 4];
        for (row, u) in rows.chunks_exact(LANES).zip(ut) {
            // SAFETY: a row is 16 f32
            let (x0, x1) = unsafe { (_mm256_loadu_ps(row.as_ptr()), _mm256_loadu_ps(row.as_ptr().add(8))) };
            for i in 0..4 {
                let b = _mm256_set1_ps(u[first + i]);
                lo[i] = _mm256_add_ps(lo[i], _mm256_mul_ps(b, x0));
                hi[i] = _mm256_add_ps(hi[i], _mm256_mul_ps(b, x1));
            }
        }
        for i in 0..4 {
            // SAFETY: acc[i] holds 16 f32
            unsafe {
                _mm256_storeu_ps(acc[i].as_mut_ptr(), lo[i]);
                _mm256_storeu_ps(acc[i].as_mut_ptr().add(8), hi[i]);
            }
        }
    }
}

/// One texel's value with the same operations and order as a panel lane.
#[inline]
pub(crate) fn texel(sv: &[f32], u: &[f32]) -> f32 {
    let mut acc = 0.0f32;
    for (&x, &uk) in sv.iter().zip(u) {
        acc += uk * x;
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every kernel (single image and batch, every instruction set the CPU
    /// has) equals the per-texel sum bit for bit, including ragged panels.
    #[test]
    fn panels_equal_per_texel_sums_bit_for_bit_with_ragged_texel_counts() {
        for (texels, k, half) in
            [(37, 5, true), (16, 1, false), (3, 33, true), (50, 9, false), (20, 0, true), (70, 7, true), (64, 3, false)]
        {
            let sv: Vec<f32> =
                (0..texels * k).map(|i| f16::from_f32(((i * 37 % 101) as f32 - 50.0) / 17.0).to_f32()).collect();
            let us: Vec<Vec<f32>> = (0..6)
                .map(|s| (0..k).map(|t| ((t * 13 + s * 5) % 7) as f32 / 5.0 - 0.6 - s as f32).collect())
                .collect();
            let p = Panels::new(&sv, k, half);
            for isa in Isa::available() {
                let mut acc = [0f32; LANES];
                let mut rows = vec![0f32; k * LANES];
                let mut accs = [[f32::NAN; LANES]; BATCH];
                let mut four = [[f32::NAN; LANES]; 4];
                let urefs: Vec<&[f32]> = us.iter().map(|u| u.as_slice()).collect();
                let ut = transpose_block(&urefs, k);
                for j in 0..texels {
                    if j % (4 * LANES) == 0 && (j / LANES + 4) * LANES <= texels.div_ceil(LANES) * LANES {
                        p.panels4(isa, j / LANES, &us[0], &mut four);
                    }
                    if j % LANES == 0 {
                        p.panel(isa, j / LANES, &us[0], &mut acc);
                        p.widen(isa, j / LANES, &mut rows);
                        batch(isa, &rows, &ut, &mut accs);
                    }
                    let one = texel(&sv[j * k..(j + 1) * k], &us[0]);
                    assert_eq!(acc[j % LANES].to_bits(), one.to_bits(), "{isa:?} texel {j} of {texels}, k = {k}");
                    if texels >= 4 * LANES && j < texels / (4 * LANES) * 4 * LANES {
                        let four = four[(j / LANES) % 4][j % LANES];
                        assert_eq!(four.to_bits(), one.to_bits(), "{isa:?} four panels, texel {j}");
                    }
                    for (i, u) in us.iter().enumerate() {
                        let one = texel(&sv[j * k..(j + 1) * k], u);
                        assert_eq!(accs[i][j % LANES].to_bits(), one.to_bits(), "{isa:?} batch image {i}, texel {j}");
                    }
                }
            }
        }
    }
}
