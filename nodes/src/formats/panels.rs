//! Whole-image DFMF decode as a matrix-vector product: the texel-major
//! `S V` factor (K values per texel, as the file stores it) is re-laid out
//! once into panels of 16 texels, component-major inside a panel, so one
//! image is `K` broadcast multiply-adds over 16 lanes per panel with no
//! horizontal sums. Half-float files keep half-float panels (half the bytes
//! to stream; converted by F16C where the CPU has it). Every lane sums its
//! components in order `k = 0, 1, ...` in f32, exactly as [`texel`] does
//! for one texel, so random access and whole images agree bit for bit, on
//! every instruction set and thread count.

use half::f16;
use half::slice::HalfFloatSliceExt;

/// Texels per panel.
pub(crate) const LANES: usize = 16;

/// One channel's spatial factor in panels.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Panels {
    k: usize,
    halves: Vec<f16>,
    floats: Vec<f32>,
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

    /// Channel values of the 16 texels of panel `p` under the U row `u`.
    #[inline]
    pub(crate) fn panel(&self, p: usize, u: &[f32], scratch: &mut Vec<f32>, acc: &mut [f32; LANES]) {
        let n = self.k * LANES;
        let vals: &[f32] = if self.halves.is_empty() {
            &self.floats[p * n..(p + 1) * n]
        } else {
            scratch.resize(n, 0.0);
            // f16 -> f32 is exact; F16C when available (runtime detection in `half`)
            self.halves[p * n..(p + 1) * n].convert_to_f32_slice(scratch);
            scratch
        };
        accumulate(vals, u, acc);
    }
}

/// `acc[i] = sum_k u[k] vals[k][i]`, in order of k, multiply then add.
#[inline]
fn accumulate(vals: &[f32], u: &[f32], acc: &mut [f32; LANES]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { accumulate_avx2(vals, u, acc) };
            return;
        }
    }
    accumulate_portable(vals, u, acc);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn accumulate_avx2(vals: &[f32], u: &[f32], acc: &mut [f32; LANES]) {
    // the same code compiled for wider registers; no FMA, so the same bits
    accumulate_portable(vals, u, acc);
}

#[inline(always)]
fn accumulate_portable(vals: &[f32], u: &[f32], acc: &mut [f32; LANES]) {
    *acc = [0.0; LANES];
    for (row, &uk) in vals.chunks_exact(LANES).zip(u) {
        for (a, &x) in acc.iter_mut().zip(row) {
            *a += uk * x;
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

    #[test]
    fn panels_equal_per_texel_sums_bit_for_bit_with_ragged_texel_counts() {
        for (texels, k, half) in [(37, 5, true), (16, 1, false), (3, 33, true), (50, 9, false)] {
            let sv: Vec<f32> =
                (0..texels * k).map(|i| f16::from_f32(((i * 37 % 101) as f32 - 50.0) / 17.0).to_f32()).collect();
            let u: Vec<f32> = (0..k).map(|t| ((t * 13 % 7) as f32 - 3.0) / 5.0).collect();
            let p = Panels::new(&sv, k, half);
            let mut scratch = Vec::new();
            let mut acc = [0f32; LANES];
            for j in 0..texels {
                if j % LANES == 0 {
                    p.panel(j / LANES, &u, &mut scratch, &mut acc);
                }
                let one = texel(&sv[j * k..(j + 1) * k], &u);
                assert_eq!(acc[j % LANES].to_bits(), one.to_bits(), "texel {j} of {texels}, k = {k}");
            }
        }
    }
}
