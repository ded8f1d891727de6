//! Exact Euclidean distance transform with nearest-seed labels
//! (Felzenszwalb-Huttenlocher lower envelope of parabolas), optionally
//! periodic. It computes, for every texel `p`, `min_q |p - q|^2 + f(q)` over
//! the seed texels `q` and the label of the minimizing seed, so `f = 0` gives
//! the Voronoi diagram of the seeds and `f = w_i` the power diagram. Rows
//! and columns are independent
//! 1D problems, run in parallel; every output is independent of the thread count.

use rayon::prelude::*;

/// Label of texels that no seed reaches.
pub const NONE: u32 = u32::MAX;

/// Squared distances (plus seed weight) and labels, row-major `width x height`.
#[derive(Clone, Debug)]
pub struct Edt {
    pub d2: Vec<f64>,
    pub label: Vec<u32>,
}

#[derive(Default)]
struct Scratch {
    pos: Vec<f64>,
    val: Vec<f64>,
    lab: Vec<u32>,
    z: Vec<f64>,
}

/// `out[x] = min_q (x - q)^2 + f[q]` over finite `f[q]`, with the label of the
/// minimizer; with `periodic` the seeds repeat with period `n`.
fn envelope(f: &[f64], lab: &[u32], periodic: bool, out: &mut [f64], out_lab: &mut [u32], s: &mut Scratch) {
    let n = f.len();
    s.pos.clear();
    s.val.clear();
    s.lab.clear();
    s.z.clear();
    // Periodic: for outputs in [0, n) the nearest image of a seed lies in
    // [-n/2, 3n/2), so the seeds of the upper half enter once shifted down,
    // all once unshifted and those of the lower half once shifted up.
    let half = n.div_ceil(2);
    let images: &[(i64, usize, usize)] =
        if periodic { &[(-1, half, n), (0, 0, n), (1, 0, half)] } else { &[(0, 0, n)] };
    for &(k, lo, hi) in images {
        for q in lo..hi {
            let fq = f[q];
            if !fq.is_finite() {
                continue;
            }
            let qp = q as f64 + (k * n as i64) as f64;
            // Pop parabolas hidden by the new one.
            while let Some(&r) = s.pos.last() {
                let fr = *s.val.last().unwrap();
                let x = ((fq + qp * qp) - (fr + r * r)) / (2.0 * (qp - r));
                if x <= *s.z.last().unwrap() {
                    s.pos.pop();
                    s.val.pop();
                    s.lab.pop();
                    s.z.pop();
                } else {
                    s.z.push(x);
                    break;
                }
            }
            if s.pos.is_empty() {
                s.z.push(f64::NEG_INFINITY);
            }
            s.pos.push(qp);
            s.val.push(fq);
            s.lab.push(lab[q]);
        }
    }
    // z[k] is where parabola k starts to be lowest; z has one entry per parabola.
    if s.pos.is_empty() {
        out.fill(f64::INFINITY);
        out_lab.fill(NONE);
        return;
    }
    let mut k = 0;
    for x in 0..n {
        let xf = x as f64;
        while k + 1 < s.pos.len() && s.z[k + 1] < xf {
            k += 1;
        }
        let d = xf - s.pos[k];
        out[x] = d * d + s.val[k];
        out_lab[x] = s.lab[k];
    }
}

/// `src` (`h` rows of `w`) transposed, in parallel blocks of output rows;
/// each block reads short contiguous runs of every input row.
fn transpose<T: Copy + Send + Sync + Default>(src: &[T], w: usize, h: usize) -> Vec<T> {
    const B: usize = 16;
    let mut dst = vec![T::default(); src.len()];
    if src.is_empty() {
        return dst;
    }
    dst.par_chunks_mut(B * h).enumerate().for_each(|(b, block)| {
        let x0 = b * B;
        let cols = block.len() / h;
        for y in 0..h {
            let row = &src[y * w + x0..y * w + x0 + cols];
            for (i, &v) in row.iter().enumerate() {
                block[i * h + y] = v;
            }
        }
    });
    dst
}

fn pass(f: &[f64], lab: &[u32], len: usize, periodic: bool) -> (Vec<f64>, Vec<u32>) {
    let mut d = vec![0.0; f.len()];
    let mut l = vec![NONE; f.len()];
    d.par_chunks_mut(len).zip(l.par_chunks_mut(len)).enumerate().for_each_init(Scratch::default, |s, (i, (d, l))| {
        let r = i * len..(i + 1) * len;
        envelope(&f[r.clone()], &lab[r], periodic, d, l, s)
    });
    (d, l)
}

/// Distance transform of a `width x height` grid whose seed texels have a
/// finite weight `f` (0 for plain distances; `INFINITY` = not a seed) and a
/// label. Texel distances are between texel centres.
pub fn edt(width: usize, height: usize, f: &[f64], label: &[u32], periodic: bool) -> Edt {
    assert_eq!(f.len(), width * height, "edt weights");
    assert_eq!(label.len(), width * height, "edt labels");
    let (d, l) = pass(f, label, width, periodic);
    let (dt, lt) = (transpose(&d, width, height), transpose(&l, width, height));
    let (d, l) = pass(&dt, &lt, height, periodic);
    Edt { d2: transpose(&d, height, width), label: transpose(&l, height, width) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn brute(w: usize, h: usize, f: &[f64], periodic: bool) -> Vec<f64> {
        let mut out = vec![f64::INFINITY; w * h];
        for y in 0..h {
            for x in 0..w {
                for (q, &fq) in f.iter().enumerate() {
                    if !fq.is_finite() {
                        continue;
                    }
                    let (qx, qy) = ((q % w) as f64, (q / w) as f64);
                    let mut dx = (x as f64 - qx).abs();
                    let mut dy = (y as f64 - qy).abs();
                    if periodic {
                        dx = dx.min(w as f64 - dx);
                        dy = dy.min(h as f64 - dy);
                    }
                    out[y * w + x] = out[y * w + x].min(dx * dx + dy * dy + fq);
                }
            }
        }
        out
    }

    #[test]
    fn matches_brute_force_plain_weighted_and_periodic() {
        let mut rng = Rng::new(5);
        for case in 0..24 {
            let (w, h) = (1 + rng.below(17), 1 + rng.below(13));
            let weighted = case % 3 == 2;
            let periodic = case % 2 == 1;
            let mut f = vec![f64::INFINITY; w * h];
            let seeds = rng.below(6);
            for _ in 0..seeds {
                f[rng.below(w * h)] = if weighted { rng.f64() * 40.0 } else { 0.0 };
            }
            let lab: Vec<u32> = (0..(w * h) as u32).collect();
            let e = edt(w, h, &f, &lab, periodic);
            let want = brute(w, h, &f, periodic);
            for (j, (&got, &exp)) in e.d2.iter().zip(&want).enumerate() {
                if exp.is_infinite() {
                    assert!(got.is_infinite() && e.label[j] == NONE);
                    continue;
                }
                assert!((got - exp).abs() <= 1e-9 * (1.0 + exp), "case {case} texel {j}: {got} vs {exp}");
                // The label names a seed that attains the minimum.
                let q = e.label[j] as usize;
                let (qx, qy) = ((q % w) as f64, (q / w) as f64);
                let (x, y) = ((j % w) as f64, (j / w) as f64);
                let mut dx = (x - qx).abs();
                let mut dy = (y - qy).abs();
                if periodic {
                    dx = dx.min(w as f64 - dx);
                    dy = dy.min(h as f64 - dy);
                }
                assert!((dx * dx + dy * dy + f[q] - exp).abs() <= 1e-9 * (1.0 + exp));
            }
        }
    }
}
