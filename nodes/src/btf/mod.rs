//! The BTF data model: dense samples, direction samplings, and the
//! [`BtfSource`] view that dense and factorized BTFs share, so renders,
//! analogies and metrics work on either without densifying.

pub(crate) mod cached;
mod dense;
mod half;
mod sampling;
mod triangulation;

pub use cached::CachedBtf;
pub use dense::{Btf, DEFAULT_MEMORY_BUDGET};

pub use half::{HalfBtf, HalfError};
pub use sampling::{Direction, Sampling};
pub use triangulation::{Triangulation, Weights};

/// The one view of a BTF every node reads: a dense [`Btf`], a compressed
/// one (`Factorized`, `Dfmf`) or a file read on demand (`BdifFile`). Decoded values are in the output colour space (colour
/// models undone).
///
/// Two access patterns: images (one view x light pair, all texels) and
/// texel chunks (all reflectance functions of a run of texels, the pattern
/// of factorization, features, frames and gathers). The `read_*` methods
/// are the fallible forms a file-backed source implements; in-memory
/// sources keep the defaults. Each implementation says what a call costs.
pub trait BtfSource: Send + Sync {
    fn width(&self) -> usize;
    fn height(&self) -> usize;
    fn channels(&self) -> usize;
    fn views(&self) -> &Sampling;
    fn lights(&self) -> &Sampling;
    /// The `channels()` values of texel (x, y) under view `v` and light `l`.
    /// File-backed sources write NaN on a read error (use the `read_*` forms
    /// to see the error).
    fn decode(&self, v: usize, l: usize, x: usize, y: usize, out: &mut [f32]);
    /// The whole image of view `v`, light `l`, pixel-interleaved
    /// (`out[(y W + x) C + c]`), `out.len() == W H C`.
    fn decode_image(&self, v: usize, l: usize, out: &mut [f32]);

    /// Texels W H.
    fn texel_count(&self) -> usize {
        self.width() * self.height()
    }
    /// Samples of one reflectance function, V L.
    fn angular_count(&self) -> usize {
        self.views().len() * self.lights().len()
    }
    /// How the samples are held, for nodes that pick a path by it.
    fn storage(&self) -> Storage {
        Storage::Dense
    }
    /// Bytes this source holds in memory (a file-backed one: its buffers).
    fn resident_bytes(&self) -> u64 {
        0
    }

    /// [`BtfSource::decode_image`], reporting read errors.
    fn read_image(&self, v: usize, l: usize, out: &mut [f32]) -> Result<(), BtfError> {
        self.decode_image(v, l, out);
        Ok(())
    }

    /// Texels `start..start + count` (texel j = y W + x), every channel:
    /// `out[(t C + c) V L + v L + l]`, `out.len() == count C V L`. The
    /// default decodes sample by sample.
    fn read_texels(&self, start: usize, count: usize, out: &mut [f32]) -> Result<(), BtfError> {
        let (w, c, nv, nl) = (self.width(), self.channels(), self.views().len(), self.lights().len());
        let m = nv * nl;
        let mut px = vec![0f32; c];
        for t in 0..count {
            let j = start + t;
            for v in 0..nv {
                for l in 0..nl {
                    self.decode(v, l, j % w, j / w, &mut px);
                    for (ch, &x) in px.iter().enumerate() {
                        out[(t * c + ch) * m + v * nl + l] = x;
                    }
                }
            }
        }
        Ok(())
    }

    /// Rows `start..start + count` of channel `channel`'s texels x (V L)
    /// matrix (`out.len() == count V L`): the streaming factorization's
    /// access. The default reads the texel chunk and keeps one channel.
    fn read_rows(&self, channel: usize, start: usize, count: usize, out: &mut [f32]) -> Result<(), BtfError> {
        let (c, m) = (self.channels(), self.angular_count());
        let mut buf = vec![0f32; count * c * m];
        self.read_texels(start, count, &mut buf)?;
        for t in 0..count {
            out[t * m..(t + 1) * m].copy_from_slice(&buf[(t * c + channel) * m..][..m]);
        }
        Ok(())
    }

    /// Adds `weight` times the reflectance functions of texel `src[t]` to
    /// row `t` of `acc` (rows of `C V L` values, the layout of
    /// [`BtfSource::read_texels`]): the gather of blends and analogies.
    /// Factorized sources override it with one product per channel.
    fn accumulate(&self, src: &[usize], weight: f64, acc: &mut [f64]) -> Result<(), BtfError> {
        accumulate_by_texel(self, src, weight, acc)
    }

    /// The source as a low-rank product, if it is one: what representation-
    /// aware algorithms (re-factorization, gathers) work on instead of samples.
    fn low_rank(&self) -> Option<LowRank<'_>> {
        None
    }
}

/// [`BtfSource::accumulate`] through [`BtfSource::read_texels`], texel by texel.
pub fn accumulate_by_texel<S: BtfSource + ?Sized>(
    m: &S,
    src: &[usize],
    weight: f64,
    acc: &mut [f64],
) -> Result<(), BtfError> {
    let row = m.channels() * m.angular_count();
    let mut buf = vec![0f32; row];
    for (t, &s) in src.iter().enumerate() {
        m.read_texels(s, 1, &mut buf)?;
        acc[t * row..][..row].iter_mut().zip(&buf).for_each(|(a, b)| *a += weight * *b as f64);
    }
    Ok(())
}

/// How a [`BtfSource`] holds its samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Storage {
    /// Every sample in memory.
    Dense,
    /// Factors in memory; samples are decoded on demand.
    Factorized,
    /// On disk; samples are read on demand.
    File,
}

/// A BTF held as, per stored channel `s`, `D_s = S_s G_s^T` (S: texels x k_s,
/// G: V L x k_s, both row-major f32) plus `mean_s` per column (empty: zero),
/// mapped to the output channels by `colour` (linear models only: the
/// output is an affine function of the stored channels, so any linear
/// re-factorization of it stays exact).
pub struct LowRank<'a> {
    pub channels: Vec<LowRankChannel<'a>>,
    /// `out_c = sum_s matrix[c][s] d_s + offset[c]`, then divided by
    /// `light_cos[l]` when present (the DFMF cosine flag).
    pub matrix: Vec<Vec<f64>>,
    pub offset: Vec<f64>,
    pub light_cos: Option<Vec<f32>>,
}

/// One stored channel of a [`LowRank`].
pub struct LowRankChannel<'a> {
    pub k: usize,
    pub spatial: std::borrow::Cow<'a, [f32]>,
    pub angular: std::borrow::Cow<'a, [f32]>,
    pub mean: std::borrow::Cow<'a, [f32]>,
}

/// The affine map `out = matrix x + offset` of a colour decode known to be
/// affine in its `channels` inputs, read off at zero and the unit vectors.
pub fn affine_map(channels: usize, decode: impl Fn(&mut [f64])) -> (Vec<Vec<f64>>, Vec<f64>) {
    let mut offset = vec![0f64; channels];
    decode(&mut offset);
    let mut matrix = vec![vec![0f64; channels]; channels];
    for s in 0..channels {
        let mut e = vec![0f64; channels];
        e[s] = 1.0;
        decode(&mut e);
        for c in 0..channels {
            matrix[c][s] = e[c] - offset[c];
        }
    }
    (matrix, offset)
}

/// Every sample of `src` as a dense BTF, refusing it before allocating if it
/// exceeds `budget_bytes`. Reads texel chunks of at most 64 MiB (the access
/// file-backed sources serve best).
pub fn densify(src: &dyn BtfSource, budget_bytes: u64) -> Result<Btf, BtfError> {
    let (n, c, m) = (src.texel_count(), src.channels(), src.angular_count());
    let mut out = Btf::zeros(src.width(), src.height(), c, src.views().clone(), src.lights().clone(), budget_bytes)?;
    let chunk = ((64usize << 20) / (4 * c * m).max(1)).clamp(1, n.max(1));
    let mut buf = vec![0f32; chunk * c * m];
    for start in (0..n).step_by(chunk) {
        let count = chunk.min(n - start);
        let buf = &mut buf[..count * c * m];
        src.read_texels(start, count, buf)?;
        for t in 0..count {
            for ch in 0..c {
                out.reflectance_mut(ch, start + t).copy_from_slice(&buf[(t * c + ch) * m..][..m]);
            }
        }
    }
    Ok(out)
}

/// Problems with BTF shapes and contents.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum BtfError {
    #[error("a BTF of {} would exceed the memory budget of {}", human_bytes(*needed), human_bytes(*budget))]
    OverBudget { needed: u64, budget: u64 },
    #[error("empty BTF shape: {width}x{height} texels, {views} views, {lights} lights, {channels} channels")]
    EmptyShape { width: usize, height: usize, views: usize, lights: usize, channels: usize },
    #[error("BTF data has {got} samples, its shape needs {expected}")]
    DataLength { expected: usize, got: usize },
    #[error("non-finite sample (NaN or Inf) at channel {channel}, texel ({x}, {y}), view {view}, light {light}")]
    NonFinite { channel: usize, x: usize, y: usize, view: usize, light: usize },
    /// A file-backed source could not read what was asked.
    #[error("{path}: {reason}")]
    Read { path: String, reason: String },
}

/// Bytes as a short human figure ("2.50 GiB").
pub fn human_bytes(b: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = b as f64;
    let mut u = 0;
    while v >= 1024.0 && u < UNITS.len() - 1 {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{b} B")
    } else {
        format!("{v:.2} {}", UNITS[u])
    }
}
