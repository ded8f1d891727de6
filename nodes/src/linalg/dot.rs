//! The inner product of decoding, in a fixed order that the compiler can
//! vectorize: eight independent f32 lanes (one AVX register) summed
//! pairwise at the end. A plain `acc += a * b` loop is one dependent chain
//! that neither vectorizes nor overlaps, about 4x slower; the lane order is
//! fixed, so the result does not depend on the caller or the thread count.

const LANES: usize = 8;

/// `sum_t a[t] * b[t]` over the shorter of the two slices.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for ((s, xi), yi) in acc.iter_mut().zip(x).zip(y) {
            *s += xi * yi;
        }
    }
    for ((s, xi), yi) in acc.iter_mut().zip(ra).zip(rb) {
        *s += xi * yi;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_f64_sum_for_every_length_and_remainder() {
        for n in 0..40 {
            let a: Vec<f32> = (0..n).map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.37).collect();
            let b: Vec<f32> = (0..n).map(|i| ((i * 5 % 13) as f32 - 6.0) * 0.21).collect();
            let exact: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
            let d = dot(&a, &b) as f64;
            assert!((d - exact).abs() <= 1e-5 * (1.0 + exact.abs()), "n = {n}: {d} vs {exact}");
        }
    }

    #[test]
    fn uses_only_the_common_length() {
        assert_eq!(dot(&[1.0, 2.0, 3.0], &[4.0, 5.0]), 14.0);
        assert_eq!(dot(&[], &[1.0]), 0.0);
    }
}
