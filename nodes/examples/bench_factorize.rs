//! Benchmarks of the compress module against Python peers, measured in the
//! same run on the same data (figures as ratios):
//!
//! 1. rank-32 truncated SVD of a 16384 x 6561 f32 matrix against
//!    scikit-learn's `randomized_svd`, at the error each reaches;
//! 2. Tucker-ALS of a (4096, 81, 81) tensor against tensorly's `tucker`
//!    with the same ranks and number of sweeps;
//! 3. whole-image decode of the global factorization, single image and
//!    batched (all lights of one view), against the memory-bandwidth bound.
//!
//! Run: `cargo run -p meso-nodes --release --example bench_factorize`
//! (needs python3 with numpy, scikit-learn, tensorly; the Python side is
//! scripts/compress/bench_peers.py, run with OPENBLAS_CORETYPE unset).

use meso_nodes::decorrelate::ColourTransform;
use meso_nodes::factorize::{global_from_svd, Factorized};
use meso_nodes::linalg::tucker::{reconstruct, tucker_als};
use meso_nodes::linalg::{mul, truncated_svd, RowMat, Solver};
use meso_nodes::rng::Rng;
use meso_nodes::BtfSource;
use std::io::Write;
use std::process::Command;
use std::time::Instant;

/// A matrix with a BTF-like spectrum: 96 decaying components plus noise.
fn test_matrix(n: usize, m: usize, comps: usize, seed: u64) -> RowMat {
    let mut r = Rng::new(seed);
    let mut u = RowMat::zeros(n, comps);
    for (i, x) in u.data.iter_mut().enumerate() {
        *x = r.normal() as f32 * 0.93f32.powi((i % comps) as i32);
    }
    let mut wt = RowMat::zeros(comps, m);
    for x in wt.data.iter_mut() {
        *x = r.normal() as f32 / (m as f32).sqrt();
    }
    let mut a = mul(&u, wt.view());
    let mut rows: Vec<Rng> = (0..n).map(|i| Rng::stream(seed, i as u64)).collect();
    for (i, row) in a.data.chunks_mut(m).enumerate() {
        for x in row.iter_mut() {
            *x = 1.0 + *x + 0.01 * rows[i].normal() as f32;
        }
    }
    a
}

/// Frobenius norm of `a - u diag(s) w^T`, in f64, row by row.
fn residual(a: &RowMat, u: &RowMat, s: &[f64], w: &RowMat) -> f64 {
    let mut us = u.clone();
    for row in us.data.chunks_mut(s.len().max(1)) {
        for (x, sv) in row.iter_mut().zip(s) {
            *x *= *sv as f32;
        }
    }
    let mut e = 0.0;
    let step = 1024;
    for r0 in (0..a.rows).step_by(step) {
        let rn = step.min(a.rows - r0);
        let sub = RowMat::from_data(rn, s.len(), us.data[r0 * s.len()..(r0 + rn) * s.len()].to_vec());
        let wt = faer::Mat::from_fn(s.len(), w.rows, |i, j| w.data[j * w.cols + i]);
        let rec = mul(&sub, wt.as_ref());
        for (x, y) in a.data[r0 * a.cols..(r0 + rn) * a.cols].iter().zip(&rec.data) {
            e += (*x as f64 - *y as f64).powi(2);
        }
    }
    e.sqrt()
}

fn python(args: &[&str]) -> String {
    python_with("python3", args)
}

fn python_with(interpreter: &str, args: &[&str]) -> String {
    let out = Command::new(interpreter)
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/compress/bench_peers.py"))
        .args(args)
        .env_remove("OPENBLAS_CORETYPE")
        .output()
        .expect("python3");
    if !out.status.success() {
        panic!("python failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    String::from_utf8_lossy(&out.stdout).to_string()
}

fn field(s: &str, key: &str) -> f64 {
    s.split_whitespace()
        .find_map(|t| t.strip_prefix(&format!("{key}=")))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no {key} in {s}"))
}

fn write_f32(path: &str, data: &[f32]) {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    for x in data {
        f.write_all(&x.to_le_bytes()).unwrap();
    }
}

fn main() {
    let threads = rayon::current_num_threads();
    println!("threads: {threads}");
    let only = std::env::args().nth(1).unwrap_or_default();

    // ---- 1. global rank-32 SVD vs scikit-learn randomized_svd ----
    let (n, m, k) = (16384, 6561, 32);
    let a = test_matrix(n, m, 96, 1);
    let dir = std::env::temp_dir();
    let mpath = dir.join("meso_bench_matrix.f32").to_string_lossy().to_string();
    if only.is_empty() || only == "svd" {
        write_f32(&mpath, &a.data);
        let py = python(&["svd", &mpath, &n.to_string(), &m.to_string(), &k.to_string()]);
        let (py_t, py_e) = (field(&py, "seconds"), field(&py, "residual"));
        println!("sklearn randomized_svd (n_iter=auto, float32): {py_t:.2} s, residual {py_e:.4}");
        for iters in [1, 2, 3] {
            let t0 = Instant::now();
            let t = truncated_svd(&a, k, Solver::Randomized { oversample: 10, power_iters: iters }, 7).unwrap();
            let secs = t0.elapsed().as_secs_f64();
            let e = residual(&a, &t.u, &t.s, &t.w);
            println!(
                "meso randomized q={iters}: {secs:.2} s ({:.2}x sklearn), residual {e:.4} ({})",
                secs / py_t,
                if e <= py_e * (1.0 + 1e-6) { "<= sklearn" } else { "> sklearn" }
            );
        }
        let t0 = Instant::now();
        let t = truncated_svd(&a, k, Solver::EmPca { iterations: 6 }, 7).unwrap();
        let secs = t0.elapsed().as_secs_f64();
        println!(
            "meso EM-PCA 6 its: {secs:.2} s ({:.2}x), residual {:.4}",
            secs / py_t,
            residual(&a, &t.u, &t.s, &t.w)
        );
        let _ = std::fs::remove_file(&mpath);
    }

    // ---- 2. Tucker-ALS vs tensorly ----
    if only.is_empty() || only == "tucker" {
        let dims = [4096usize, 81, 81];
        let ranks = [32usize, 12, 12];
        let sweeps = 5;
        let x = test_matrix(dims[0], dims[1] * dims[2], 48, 2);
        let tpath = dir.join("meso_bench_tensor.f32").to_string_lossy().to_string();
        write_f32(&tpath, &x.data);
        let py = python(&["tucker", &tpath, "4096,81,81", "32,12,12", &sweeps.to_string()]);
        let (py_t, py_e) = (field(&py, "seconds"), field(&py, "residual"));
        println!("tensorly tucker ({sweeps} sweeps): {py_t:.2} s, residual {py_e:.4}");
        let t0 = Instant::now();
        let t = tucker_als(&x.data, &dims, &ranks, sweeps, 0.0, 3).unwrap();
        let secs = t0.elapsed().as_secs_f64();
        let rec = reconstruct(&t);
        let e = x.data.iter().zip(&rec).map(|(a, b)| (*a as f64 - *b as f64).powi(2)).sum::<f64>().sqrt();
        println!(
            "meso tucker_als ({} sweeps): {secs:.2} s ({:.2}x tensorly), residual {e:.4}",
            t.iterations,
            secs / py_t
        );
        let _ = std::fs::remove_file(&tpath);
    }

    // ---- 3. whole-image decode ----
    if only.is_empty() || only == "decode" {
        let (w, h, ch) = (128, 128, 3);
        let t = truncated_svd(&a, k, Solver::Randomized { oversample: 10, power_iters: 2 }, 7).unwrap();
        // the benchmark matrix's factors in three channels (mean 1 as in test_matrix)
        let chans: Vec<_> = (0..ch).map(|_| (t.clone(), vec![1.0; m])).collect();
        let f: Factorized = global_from_svd(
            w,
            h,
            meso_nodes::Sampling::bonn81(),
            meso_nodes::Sampling::bonn81(),
            ColourTransform::identity(ch),
            &chans,
        );
        let mut img = vec![0f32; w * h * ch];
        let reps = 200;
        let t0 = Instant::now();
        for i in 0..reps {
            f.decode_image(i % 81, (i * 13) % 81, &mut img);
        }
        let single = t0.elapsed().as_secs_f64() / reps as f64;
        let pairs: Vec<(usize, usize)> = (0..81).map(|l| (5, l)).collect();
        let mut batch = vec![0f32; 81 * w * h * ch];
        let breps = 10;
        let t0 = Instant::now();
        for _ in 0..breps {
            f.decode_images(&pairs, &mut batch);
        }
        let batched = t0.elapsed().as_secs_f64() / (breps * 81) as f64;
        // bytes one image must touch: the spatial factors (f32, K+1 per texel and channel) and the output
        let bytes = (w * h * ch * (k + 1) * 4 + w * h * ch * 4) as f64;
        let bandwidth = read_bandwidth();
        println!(
            "decode {w}x{h}x{ch}, K={}: single image {:.1} us ({:.2} GB/s of factors), batched {:.1} us per image ({:.1}x)",
            k + 1,
            single * 1e6,
            bytes / single / 1e9,
            batched * 1e6,
            single / batched
        );
        println!(
            "memory-bandwidth bound of a single image: {:.1} us ({:.1} MB at {:.1} GB/s read by {threads} threads, measured now); single image at {:.2}x the bound",
            bytes / bandwidth * 1e6,
            bytes / 1e6,
            bandwidth / 1e9,
            single / (bytes / bandwidth)
        );
        dfmf_against_btf_extractor(&f, &dir);
        let mut px = [0f32; 3];
        let mut r = Rng::new(5);
        let picks: Vec<[usize; 4]> = (0..200_000).map(|_| [r.below(81), r.below(81), r.below(w), r.below(h)]).collect();
        let t0 = Instant::now();
        let mut sink = 0.0;
        for p in &picks {
            f.decode(p[0], p[1], p[2], p[3], &mut px);
            sink += px[0];
        }
        println!(
            "random-access decode: {:.1} ns per texel (3 channels) [{sink:.1}]",
            t0.elapsed().as_nanos() as f64 / picks.len() as f64
        );
    }
}

/// Whole-image decode of the same DFMF file by Meso's reader and by the C++
/// btf.hh decoder behind btf-extractor (interpreter in MESO_BTFX_PYTHON,
/// see scripts/compress/bench_peers.py), with a check that both decode the
/// same image.
fn dfmf_against_btf_extractor(f: &Factorized, dir: &std::path::Path) {
    let Some(py) = std::env::var_os("MESO_BTFX_PYTHON") else {
        println!("DFMF decode vs btf-extractor: skipped (set MESO_BTFX_PYTHON)");
        return;
    };
    let parts = meso_nodes::adapters::io::dfmf_parts(f).expect("a global factorization");
    let bytes = meso_nodes::formats::encode_dfmf(&parts).unwrap();
    let path = dir.join("meso_bench_decode.btf");
    std::fs::write(&path, &bytes).unwrap();
    let dfmf = meso_nodes::formats::read_dfmf(&path).unwrap();
    let (w, h, c) = (dfmf.width(), dfmf.height(), dfmf.channels());
    let images = 200;
    let mut img = vec![0f32; w * h * c];
    dfmf.decode_image(0, 0, &mut img);
    let t0 = Instant::now();
    for i in 0..images {
        dfmf.decode_image(i % 81, (i * 13) % 81, &mut img);
    }
    let ours = t0.elapsed().as_secs_f64() / images as f64;
    let first = dir.join("meso_bench_decode.f32");
    let out = python_with(
        &py.to_string_lossy(),
        &["decode", &path.to_string_lossy(), &images.to_string(), &first.to_string_lossy()],
    );
    let theirs = field(&out, "seconds");
    // btf.hh returns rows mirrored and BGR; model 0 (RGB), no clamping
    let raw = std::fs::read(&first).unwrap();
    let peer: Vec<f32> = raw.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
    dfmf.decode_image(0, 0, &mut img);
    let mut worst = 0f32;
    for y in 0..h {
        for x in 0..w {
            for ch in 0..c {
                let a = img[(y * w + x) * c + ch];
                let b = peer[((h - 1 - y) * w + x) * c + (c - 1 - ch)];
                worst = worst.max((a - b).abs() / (1.0 + b.abs()));
            }
        }
    }
    println!(
        "DFMF {w}x{h}x{c}, K={:?}, f16 ({} MB): meso {:.2} ms per image, btf-extractor {:.2} ms ({:.1}x faster); max rel diff {worst:.2e}",
        dfmf.ranks(),
        bytes.len() / 1_000_000,
        ours * 1e3,
        theirs * 1e3,
        theirs / ours
    );
    let _ = std::fs::remove_file(&path);
    let _ = std::fs::remove_file(&first);
}

/// Read bandwidth of this machine now: a parallel sum over 256 MB of f32,
/// best of five, so the decode's bound is measured in the same run.
fn read_bandwidth() -> f64 {
    use rayon::prelude::*;
    let data = vec![1.0f32; 64 << 20];
    let mut best = f64::INFINITY;
    let mut sink = 0.0;
    for _ in 0..5 {
        let t0 = Instant::now();
        sink += data
            .par_chunks(1 << 16)
            .map(|c| {
                // eight lanes, so the sum is limited by memory, not by one add chain
                let mut acc = [0f32; 8];
                for x in c.chunks_exact(8) {
                    for (a, v) in acc.iter_mut().zip(x) {
                        *a += v;
                    }
                }
                acc.iter().sum::<f32>() as f64
            })
            .sum::<f64>();
        best = best.min(t0.elapsed().as_secs_f64());
    }
    assert!(sink > 0.0);
    (data.len() * 4) as f64 / best
}
