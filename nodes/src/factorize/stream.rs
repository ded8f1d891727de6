//! Out-of-core global factorization: the channel matrix is read in row
//! chunks from a [`RowSource`] (a BTF on disk, e.g. BDIF or an image stack)
//! once per pass of a randomized SVD, so peak memory is one chunk plus the
//! factors (n x l and m x l) instead of the dense BTF. The dissertation's
//! out-of-core EM-PCA streams one column per step and was about 40 times
//! slower than in-core (§4.4.1); streaming row chunks through matrix
//! products keeps the in-core speed up to the source's read rate.

use super::{global_from_svd, FactorizeError, Factorized};
use crate::decorrelate::ColourTransform;
use crate::linalg::{mul, randomized_svd, LinOp, LinalgError, RowMat};
use crate::rng::Rng;
use crate::{Btf, Sampling};
use faer::MatRef;

/// Anything that yields rows of a BTF's channel matrices (texel-major,
/// `angular()` values per row, light fastest), e.g. a file reader.
pub trait RowSource: Sync {
    fn width(&self) -> usize;
    fn height(&self) -> usize;
    fn channels(&self) -> usize;
    fn views(&self) -> &Sampling;
    fn lights(&self) -> &Sampling;
    /// Writes rows `start..start + count` of channel `channel` into `out`
    /// (`count * V * L` values). An error is reported with the row range.
    fn rows(&self, channel: usize, start: usize, count: usize, out: &mut [f32]) -> Result<(), String>;
}

impl RowSource for Btf {
    fn width(&self) -> usize {
        Btf::width(self)
    }
    fn height(&self) -> usize {
        Btf::height(self)
    }
    fn channels(&self) -> usize {
        Btf::channels(self)
    }
    fn views(&self) -> &Sampling {
        Btf::views(self)
    }
    fn lights(&self) -> &Sampling {
        Btf::lights(self)
    }
    fn rows(&self, channel: usize, start: usize, count: usize, out: &mut [f32]) -> Result<(), String> {
        let m = self.angular();
        out.copy_from_slice(&self.channel(channel)[start * m..(start + count) * m]);
        Ok(())
    }
}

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

/// The centred channel matrix seen through chunked reads.
struct StreamOp<'a> {
    src: &'a dyn RowSource,
    channel: usize,
    mean: Vec<f64>,
    chunk: usize,
}

impl StreamOp<'_> {
    fn n(&self) -> usize {
        self.src.width() * self.src.height()
    }
    fn m(&self) -> usize {
        self.src.views().len() * self.src.lights().len()
    }
    fn read(&self, start: usize, count: usize, buf: &mut RowMat) -> Result<(), LinalgError> {
        let m = self.m();
        buf.rows = count;
        buf.data.resize(count * m, 0.0);
        self.src.rows(self.channel, start, count, &mut buf.data).map_err(|reason| LinalgError::Source {
            channel: self.channel,
            start,
            end: start + count,
            reason,
        })?;
        if let Some(i) = buf.data.iter().position(|x| !x.is_finite()) {
            let (j, r) = (start + i / m, i % m);
            let w = self.src.width();
            let nl = self.src.lights().len();
            return Err(LinalgError::Source {
                channel: self.channel,
                start,
                end: start + count,
                reason: format!("non-finite sample at texel ({}, {}), view {}, light {}", j % w, j / w, r / nl, r % nl),
            });
        }
        if !self.mean.is_empty() {
            for row in buf.data.chunks_mut(m) {
                for (x, mu) in row.iter_mut().zip(&self.mean) {
                    *x = (*x as f64 - mu) as f32;
                }
            }
        }
        Ok(())
    }
    fn chunks(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        let n = self.n();
        (0..n.div_ceil(self.chunk)).map(move |i| (i * self.chunk, self.chunk.min(n - i * self.chunk)))
    }
}

impl LinOp for StreamOp<'_> {
    fn nrows(&self) -> usize {
        self.n()
    }
    fn ncols(&self) -> usize {
        self.m()
    }
    fn apply(&self, x: MatRef<'_, f32>) -> Result<RowMat, LinalgError> {
        let k = x.ncols();
        let mut out = RowMat::zeros(self.n(), k);
        let mut buf = RowMat::zeros(0, self.m());
        for (start, count) in self.chunks() {
            self.read(start, count, &mut buf)?;
            let p = mul(&buf, x);
            out.data[start * k..(start + count) * k].copy_from_slice(&p.data);
        }
        Ok(out)
    }
    fn apply_t(&self, y: MatRef<'_, f32>) -> Result<RowMat, LinalgError> {
        let (m, k) = (self.m(), y.ncols());
        let mut acc = vec![0f64; m * k];
        let mut buf = RowMat::zeros(0, m);
        for (start, count) in self.chunks() {
            self.read(start, count, &mut buf)?;
            let p = crate::linalg::mul_t(&buf, y.subrows(start, count));
            for (a, v) in acc.iter_mut().zip(&p.data) {
                *a += *v as f64;
            }
        }
        Ok(RowMat::from_data(m, k, acc.iter().map(|v| *v as f32).collect()))
    }
}

/// Global factorization of a streamed BTF (channels already in the space of
/// `transform`): per channel one pass for the mean and 2 power_iters + 3
/// passes of the randomized SVD. Peak memory: one chunk of
/// `chunk_rows` x (V L) f32 plus the factors.
pub fn factorize_stream(
    src: &dyn RowSource,
    transform: &ColourTransform,
    params: &StreamParams,
) -> Result<Factorized, FactorizeError> {
    let (n, m, ch) = (src.width() * src.height(), src.views().len() * src.lights().len(), src.channels());
    assert_eq!(transform.channels, ch, "transform and source channel counts");
    let dense = (n * m * ch * 4) as u64;
    let limit = (dense as f64 * params.memory_fraction) as u64;
    let chunk = if params.chunk_rows > 0 { params.chunk_rows } else { (limit / (m as u64 * 4)).max(1) as usize };
    let chunk = chunk.min(n.max(1));
    let needed = (chunk * m * 4) as u64;
    if needed > limit.max(m as u64 * 4) {
        return Err(FactorizeError::Memory { what: "row chunk", needed, limit });
    }
    let to_err = |e: LinalgError| match e {
        LinalgError::Source { channel, start, end, reason } => FactorizeError::Source { channel, start, end, reason },
        e => FactorizeError::Linalg(e),
    };
    let mut chans = Vec::with_capacity(ch);
    for c in 0..ch {
        let mut op = StreamOp { src, channel: c, mean: vec![], chunk };
        let mut mean = vec![0f64; m];
        let mut buf = RowMat::zeros(0, m);
        for (start, count) in op.chunks().collect::<Vec<_>>() {
            op.read(start, count, &mut buf).map_err(to_err)?;
            for row in buf.data.chunks(m) {
                for (s, x) in mean.iter_mut().zip(row) {
                    *s += *x as f64;
                }
            }
        }
        mean.iter_mut().for_each(|s| *s /= n as f64);
        op.mean = mean.clone();
        let seed = Rng::stream(params.seed, c as u64).next_u64();
        let t = randomized_svd(&op, params.rank, params.oversample, params.power_iters, seed).map_err(to_err)?;
        chans.push((t, mean));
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
        assert!(s.method.contains("chunk_rows=96"), "{}", s.method); // a quarter of 2 channels: 96 of 192 rows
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
        let over = StreamParams { chunk_rows: 150, ..p.clone() };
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
