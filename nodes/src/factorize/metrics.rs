//! How good and how costly a factorization is, measured as in dissertation
//! §4.4: the RMSE averaged over reflectance functions
//! `e = 1/m sum_i sqrt(sum_j |a_ij - ã_ij|^2 / n)` (per texel i and
//! channel, over its n view-light samples, in the original colour space),
//! PSNR, the compression ratio against the raw half-float BTF, and decode
//! cost per element and per whole image.

use super::Factorized;
use crate::rng::Rng;
use crate::{Btf, BtfSource};
use meso_engine::Metrics;
use rayon::prelude::*;
use std::time::Instant;

/// What [`evaluate`] times (the RMSE is always computed over every sample).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalOptions {
    /// Random single-sample decodes to time.
    pub samples: usize,
    /// Whole images to time.
    pub images: usize,
    pub seed: u64,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self { samples: 100_000, images: 8, seed: 0 }
    }
}

/// RMSE (dissertation definition, see the module docs) and the plain
/// root-mean-square error over all samples, decoding view by view (all
/// lights of a view in one batch). Deterministic for any thread count.
pub fn rmse(original: &Btf, f: &Factorized) -> (f64, f64) {
    let (n, ch, nl, m) = (original.texels(), original.channels(), original.lights().len(), original.angular());
    assert_eq!((f.texels(), f.transform.channels, f.angular()), (n, ch, m), "rmse: shapes differ");
    let mut sq = vec![0f64; n * ch];
    let pairs_of = |v: usize| (0..nl).map(|l| (v, l)).collect::<Vec<_>>();
    let mut buf = vec![0f32; nl * n * ch];
    for v in 0..original.views().len() {
        f.decode_images(&pairs_of(v), &mut buf);
        sq.par_chunks_mut(ch).enumerate().for_each(|(j, acc)| {
            for (c, a) in acc.iter_mut().enumerate() {
                let refl = &original.reflectance(c, j)[v * nl..(v + 1) * nl];
                for (l, &x) in refl.iter().enumerate() {
                    let d = x as f64 - buf[(l * n + j) * ch + c] as f64;
                    *a += d * d;
                }
            }
        });
    }
    from_squares(&sq, m)
}

/// RMSE (mean over reflectance functions of their RMS) and plain RMS from
/// the squared error of every reflectance function of `m` samples.
fn from_squares(sq: &[f64], m: usize) -> (f64, f64) {
    let rmse = sq.iter().map(|s| (s / m as f64).sqrt()).sum::<f64>() / sq.len().max(1) as f64;
    let rms = (sq.iter().sum::<f64>() / (sq.len() * m).max(1) as f64).sqrt();
    (rmse, rms)
}

/// RMSE (dissertation definition), plain RMS error and PSNR (peak = largest
/// |sample| of `original`) of a dense BTF against another of the same shape.
pub fn dense_errors(original: &Btf, other: &Btf) -> Result<(f64, f64, f64), crate::BtfError> {
    let m = original.angular();
    if (other.width(), other.height(), other.channels(), other.angular())
        != (original.width(), original.height(), original.channels(), m)
    {
        return Err(crate::BtfError::DataLength { expected: original.data().len(), got: other.data().len() });
    }
    let sq: Vec<f64> = original
        .data()
        .par_chunks(m)
        .zip(other.data().par_chunks(m))
        .map(|(a, b)| a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum())
        .collect();
    let (rmse, rms) = from_squares(&sq, m);
    let peak = original.data().iter().fold(0f32, |a, x| a.max(x.abs())) as f64;
    Ok((rmse, rms, psnr(peak, rms)))
}

fn psnr(peak: f64, rms: f64) -> f64 {
    if rms > 0.0 && peak > 0.0 {
        20.0 * (peak / rms).log10()
    } else {
        f64::INFINITY
    }
}

/// All figures of a factorization: `rmse`, `rms_error`, `psnr_db`
/// (peak = largest |sample|), `stored_bytes`, `raw_half_bytes`,
/// `compression_ratio`, `fit_seconds`, `decode_ns_per_element`,
/// `decode_ns_per_image`, `decode_ns_per_image_batched` (all lights of view 0
/// in one call, per image). The timings are wall-clock and vary run to run.
pub fn evaluate(original: &Btf, f: &Factorized, fit_seconds: f64, opts: &EvalOptions) -> Metrics {
    let (e, rms) = rmse(original, f);
    let peak = original.data().iter().fold(0f32, |a, x| a.max(x.abs())) as f64;
    figures(e, rms, peak, f, fit_seconds, opts)
}

/// [`evaluate`] against any source, read in texel chunks with the
/// factorization decoded chunk by chunk (no dense copy of either).
pub fn evaluate_source(
    original: &dyn BtfSource,
    f: &Factorized,
    fit_seconds: f64,
    opts: &EvalOptions,
) -> Result<Metrics, crate::BtfError> {
    let (sq, peak) = super::source_squares(original, f)?;
    let (e, rms) = from_squares(&sq, original.angular_count());
    Ok(figures(e, rms, peak, f, fit_seconds, opts))
}

fn figures(e: f64, rms: f64, peak: f64, f: &Factorized, fit_seconds: f64, opts: &EvalOptions) -> Metrics {
    let mut out = Metrics::new();
    out.set("rmse", e);
    out.set("rms_error", rms);
    out.set("psnr_db", psnr(peak, rms));
    out.set("stored_bytes", f.stored_bytes() as f64);
    out.set("raw_half_bytes", f.raw_half_bytes() as f64);
    out.set("compression_ratio", f.raw_half_bytes() as f64 / f.stored_bytes() as f64);
    out.set("fit_seconds", fit_seconds);
    let (w, h, nv, nl, ch) = (f.width, f.height, f.views.len(), f.lights.len(), f.transform.channels);
    let mut rng = Rng::new(opts.seed);
    let picks: Vec<[usize; 4]> =
        (0..opts.samples).map(|_| [rng.below(nv), rng.below(nl), rng.below(w), rng.below(h)]).collect();
    let mut px = vec![0f32; ch];
    let mut sink = 0f32;
    let t = Instant::now();
    for p in &picks {
        f.decode(p[0], p[1], p[2], p[3], &mut px);
        sink += px[0];
    }
    if !picks.is_empty() {
        out.set("decode_ns_per_element", t.elapsed().as_nanos() as f64 / picks.len() as f64);
    }
    let mut img = vec![0f32; w * h * ch];
    let t = Instant::now();
    for i in 0..opts.images {
        f.decode_image(i % nv, (i * 7) % nl, &mut img);
        sink += img[0];
    }
    if opts.images > 0 {
        out.set("decode_ns_per_image", t.elapsed().as_nanos() as f64 / opts.images as f64);
        let pairs: Vec<(usize, usize)> = (0..nl).map(|l| (0, l)).collect();
        let mut batch = vec![0f32; nl * w * h * ch];
        let t = Instant::now();
        f.decode_images(&pairs, &mut batch);
        sink += batch[0];
        out.set("decode_ns_per_image_batched", t.elapsed().as_nanos() as f64 / nl as f64);
    }
    std::hint::black_box(sink);
    out
}
