//! Out-of-core global factorization: the channel matrices are read in texel
//! chunks from a [`BtfSource`] (a BTF on disk, e.g. BDIF) once per pass of
//! a randomized SVD run on every channel in lockstep, so peak memory is one chunk plus the
//! factors (n x l and m x l) instead of the dense BTF. The dissertation's
//! out-of-core EM-PCA streams one column per step and was about 40 times
//! slower than in-core (§4.4.1); streaming row chunks through matrix
//! products keeps the in-core speed up to the source's read rate.

use super::{global_from_svd, FactorizeError, Factorized};
use crate::decorrelate::ColourTransform;
use crate::linalg::{mul, orthonormalize, thin_svd, LinalgError, RowMat, Truncated, RANK_CUTOFF};
use crate::rng::Rng;
use crate::BtfSource;

/// Settings of the streaming global method.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StreamParams {
    /// Components per channel (the mean is one more).
    pub rank: usize,
    pub oversample: usize,
    pub power_iters: usize,
    /// Rows per read; `0` picks the largest chunk within `memory_fraction`.
    pub chunk_rows: usize,
    /// Largest chunk as a fraction of the dense f32 BTF size (0.25 = a quarter).
    pub memory_fraction: f64,
    pub seed: u64,
}

impl Default for StreamParams {
    fn default() -> Self {
        Self { rank: 32, oversample: 10, power_iters: 3, chunk_rows: 0, memory_fraction: 0.25, seed: 0 }
    }
}

/// All channel matrices of a source read in chunks of texels: one read per
/// chunk serves every channel (a texel-major file is read once per pass,
/// not once per channel and pass).
struct Stream<'a> {
    src: &'a dyn BtfSource,
    /// Per channel the column means (empty until the first pass).
    means: Vec<Vec<f64>>,
    chunk: usize,
}

impl Stream<'_> {
    fn n(&self) -> usize {
        self.src.texel_count()
    }
    fn m(&self) -> usize {
        self.src.angular_count()
    }
    fn chunks(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        let n = self.n();
        (0..n.div_ceil(self.chunk)).map(move |i| (i * self.chunk, self.chunk.min(n - i * self.chunk)))
    }
    /// Texels `start..start + count`, then `f(channel, rows)` per channel
    /// with the (centred, once the means are known) count x m rows.
    fn each(
        &self,
        buf: &mut Vec<f32>,
        rows: &mut RowMat,
        start: usize,
        count: usize,
        mut f: impl FnMut(usize, &RowMat),
    ) -> Result<(), LinalgError> {
        let (c, m) = (self.src.channels(), self.m());
        buf.resize(count * c * m, 0.0);
        let source = |reason: String| LinalgError::Source { channel: 0, start, end: start + count, reason };
        self.src.read_texels(start, count, buf).map_err(|e| source(e.to_string()))?;
        if let Some(i) = buf.iter().position(|x| !x.is_finite()) {
            let (t, ch, r) = (i / (c * m), (i / m) % c, i % m);
            let (j, w, nl) = (start + t, self.src.width(), self.src.lights().len());
            return Err(LinalgError::Source {
                channel: ch,
                start,
                end: start + count,
                reason: format!("non-finite sample at texel ({}, {}), view {}, light {}", j % w, j / w, r / nl, r % nl),
            });
        }
        rows.rows = count;
        rows.data.resize(count * m, 0.0);
        for ch in 0..c {
            for t in 0..count {
                let src = &buf[(t * c + ch) * m..][..m];
                let dst = &mut rows.data[t * m..(t + 1) * m];
                match self.means.get(ch) {
                    Some(mean) => {
                        dst.iter_mut().zip(src.iter().zip(mean)).for_each(|(d, (x, mu))| *d = (*x as f64 - mu) as f32)
                    }
                    None => dst.copy_from_slice(src),
                }
            }
            f(ch, rows);
        }
        Ok(())
    }
    /// `A_c X_c` for every channel (one pass).
    fn apply(&self, xs: &[RowMat]) -> Result<Vec<RowMat>, LinalgError> {
        let n = self.n();
        let mut outs: Vec<RowMat> = xs.iter().map(|x| RowMat::zeros(n, x.cols)).collect();
        let (mut buf, mut rows) = (Vec::new(), RowMat::zeros(0, self.m()));
        for (start, count) in self.chunks() {
            self.each(&mut buf, &mut rows, start, count, |ch, a| {
                let k = xs[ch].cols;
                let p = mul(a, xs[ch].view());
                outs[ch].data[start * k..(start + count) * k].copy_from_slice(&p.data);
            })?;
        }
        Ok(outs)
    }
    /// `A_c^T Y_c` for every channel (one pass), summed in f64 over chunks in order.
    fn apply_t(&self, ys: &[RowMat]) -> Result<Vec<RowMat>, LinalgError> {
        let m = self.m();
        let mut accs: Vec<Vec<f64>> = ys.iter().map(|y| vec![0f64; m * y.cols]).collect();
        let (mut buf, mut rows) = (Vec::new(), RowMat::zeros(0, m));
        for (start, count) in self.chunks() {
            self.each(&mut buf, &mut rows, start, count, |ch, a| {
                let p = crate::linalg::mul_t(a, ys[ch].view().subrows(start, count));
                accs[ch].iter_mut().zip(&p.data).for_each(|(s, v)| *s += *v as f64);
            })?;
        }
        Ok(accs
            .into_iter()
            .zip(ys)
            .map(|(acc, y)| RowMat::from_data(m, y.cols, acc.iter().map(|v| *v as f32).collect()))
            .collect())
    }
}

/// Global factorization of a streamed BTF (channels already in the space of
/// `transform`): one pass for the means and 2 power_iters + 2 passes of the
/// randomized SVD (Halko-Martinsson-Tropp, as [`crate::linalg::randomized_svd`]),
/// every pass serving all channels. Peak memory: one chunk of `chunk_rows`
/// texels x C V L f32 plus the factors.
pub fn factorize_stream(
    src: &dyn BtfSource,
    transform: &ColourTransform,
    params: &StreamParams,
) -> Result<Factorized, FactorizeError> {
    let (n, m, ch) = (src.texel_count(), src.angular_count(), src.channels());
    assert_eq!(transform.channels, ch, "transform and source channel counts");
    let row_bytes = (m * ch * 4) as u64;
    let dense = n as u64 * row_bytes;
    let limit = (dense as f64 * params.memory_fraction) as u64;
    let chunk = if params.chunk_rows > 0 { params.chunk_rows } else { (limit / row_bytes).max(1) as usize };
    let chunk = chunk.min(n.max(1));
    let needed = chunk as u64 * row_bytes;
    if needed > limit.max(row_bytes) {
        return Err(FactorizeError::Memory { what: "texel chunk", needed, limit });
    }
    let to_err = |e: LinalgError| match e {
        LinalgError::Source { channel, start, end, reason } => FactorizeError::Source { channel, start, end, reason },
        e => FactorizeError::Linalg(e),
    };
    let mut s = Stream { src, means: Vec::new(), chunk };
    let mut sums = vec![vec![0f64; m]; ch];
    let (mut buf, mut rows) = (Vec::new(), RowMat::zeros(0, m));
    for (start, count) in s.chunks().collect::<Vec<_>>() {
        s.each(&mut buf, &mut rows, start, count, |c, a| {
            for row in a.data.chunks(m) {
                sums[c].iter_mut().zip(row).for_each(|(t, x)| *t += *x as f64);
            }
        })
        .map_err(to_err)?;
    }
    s.means = sums.into_iter().map(|v| v.into_iter().map(|x| x / n as f64).collect()).collect();
    // the randomized SVD of every channel in lockstep
    let k = params.rank.min(n.min(m));
    let l = (k + params.oversample).min(n.min(m));
    let omegas: Vec<RowMat> = (0..ch)
        .map(|c| {
            let mut rng = Rng::new(Rng::stream(params.seed, c as u64).next_u64());
            let mut o = RowMat::zeros(m, l);
            o.data.iter_mut().for_each(|x| *x = rng.normal() as f32);
            o
        })
        .collect();
    let orth = |v: Vec<RowMat>| v.iter().map(orthonormalize).collect::<Result<Vec<_>, _>>();
    let mut q = orth(s.apply(&omegas).map_err(to_err)?).map_err(to_err)?;
    for _ in 0..params.power_iters {
        let z = orth(s.apply_t(&q).map_err(to_err)?).map_err(to_err)?;
        q = orth(s.apply(&z).map_err(to_err)?).map_err(to_err)?;
    }
    let bts = s.apply_t(&q).map_err(to_err)?;
    let mut chans = Vec::with_capacity(ch);
    for ((bt, q), mean) in bts.iter().zip(&q).zip(&s.means) {
        // B^T = A^T Q (m x l'); B^T = W S Vb^T, so A ~ (Q Vb) S W^T.
        let (w, sv, vb) = thin_svd(bt.to_f64().as_ref()).map_err(to_err)?;
        let smax = sv.first().copied().unwrap_or(0.0);
        let r = sv.iter().take(k).take_while(|&&x| x > smax * RANK_CUTOFF && x > 0.0).count();
        let vb32 = RowMat::from_f64(vb.as_ref().subcols(0, r));
        let t =
            Truncated { u: mul(q, vb32.view()), s: sv[..r].to_vec(), w: RowMat::from_f64(w.as_ref().subcols(0, r)) };
        chans.push((t, mean.clone()));
    }
    let mut f = global_from_svd(
        src.width(),
        src.height(),
        src.views().clone(),
        src.lights().clone(),
        transform.clone(),
        &chans,
    );
    f.method = format!("global streamed rank={} chunk_rows={chunk}", params.rank);
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::factorize::{factorize_btf, rmse, FactorizeParams, Method, Rank};
    use crate::linalg::Solver;

    #[test]
    fn streamed_equals_in_core_and_respects_the_memory_limit() {
        let b = crate::factorize::tests::synthetic(16, 12, 2, 11);
        let t = ColourTransform::identity(2);
        let p = StreamParams { rank: 5, oversample: 6, power_iters: 2, chunk_rows: 0, memory_fraction: 0.25, seed: 4 };
        let s = factorize_stream(&b, &t, &p).unwrap();
        // a quarter of the BTF, every channel of a texel in one read: 48 of 192 texels
        assert!(s.method.contains("chunk_rows=48"), "{}", s.method);
        let core = factorize_btf(
            &b,
            &t,
            &FactorizeParams {
                method: Method::Global { rank: Rank::Fixed(5) },
                solver: Solver::Randomized { oversample: 6, power_iters: 2 },
                seed: 4,
            },
        )
        .unwrap();
        let (es, rs) = rmse(&b, &s);
        let (ec, rc) = rmse(&b, &core);
        assert!((es - ec).abs() < 1e-3 * ec && (rs - rc).abs() < 1e-3 * rc, "stream {es} {rs} vs core {ec} {rc}");
        let mut a = vec![0f32; 192 * 2];
        let mut c = vec![0f32; 192 * 2];
        crate::BtfSource::decode_image(&s, 2, 7, &mut a);
        crate::BtfSource::decode_image(&core, 2, 7, &mut c);
        for (x, y) in a.iter().zip(&c) {
            assert!((x - y).abs() < 2e-3 * (1.0 + y.abs()), "{x} vs {y}");
        }
        let over = StreamParams { chunk_rows: 60, ..p.clone() };
        assert!(matches!(factorize_stream(&b, &t, &over), Err(FactorizeError::Memory { .. })));
    }

    #[test]
    fn bad_rows_name_channel_and_texel() {
        let mut b = crate::factorize::tests::synthetic(8, 4, 1, 12);
        b.set(0, 3, 2, 1, 5, f32::INFINITY);
        let e = factorize_stream(&b, &ColourTransform::identity(1), &StreamParams { rank: 2, ..Default::default() })
            .unwrap_err();
        assert!(e.to_string().contains("texel (3, 2), view 1, light 5"), "{e}");
    }
}
