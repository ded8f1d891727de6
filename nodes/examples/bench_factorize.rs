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

    // ---- profiling loop: DFMF whole-image decode only
    // (`decode-loop [IMAGES] [batch]`, threads from RAYON_NUM_THREADS) ----
    if only == "decode-loop" {
        let images: usize = std::env::args().nth(2).and_then(|s| s.parse().ok()).unwrap_or(5000);
        decode_loop(&a, k, images);
        return;
    }

    // ---- 3. whole-image decode ----
    if only.is_empty() || only == "decode" {
        let (w, h, ch) = (128, 128, 3);
        let f = bench_factorized(&a, k);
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
        let bandwidth = read_bandwidth(64 << 20, 5);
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

/// The benchmark matrix's rank-`k` factors in three channels of 128 x 128
/// texels, 81 x 81 directions (mean 1 as in `test_matrix`).
fn bench_factorized(a: &RowMat, k: usize) -> Factorized {
    let (w, h, ch, m) = (128, 128, 3, a.cols);
    let t = truncated_svd(a, k, Solver::Randomized { oversample: 10, power_iters: 2 }, 7).unwrap();
    let chans: Vec<_> = (0..ch).map(|_| (t.clone(), vec![1.0; m])).collect();
    global_from_svd(
        w,
        h,
        meso_nodes::Sampling::bonn81(),
        meso_nodes::Sampling::bonn81(),
        ColourTransform::identity(ch),
        &chans,
    )
}

/// The benchmark's DFMF file (128x128x3 texels, 81x81 directions, K = 33, f16).
fn bench_dfmf(a: &RowMat, k: usize) -> (meso_nodes::formats::Dfmf, Vec<u8>) {
    let f = bench_factorized(a, k);
    let parts = meso_nodes::adapters::io::dfmf_parts(&f).expect("a global factorization");
    let bytes = meso_nodes::formats::encode_dfmf(&parts).unwrap();
    (meso_nodes::formats::read_dfmf_bytes(&bytes).unwrap(), bytes)
}

/// `images` whole-image DFMF decodes in a loop, for `perf record` (threads
/// from RAYON_NUM_THREADS).
fn decode_loop(a: &RowMat, k: usize, images: usize) {
    let (dfmf, _) = bench_dfmf(a, k);
    let (w, h, c) = (dfmf.width(), dfmf.height(), dfmf.channels());
    let batched = std::env::args().nth(3).as_deref() == Some("batch");
    let (t0, cpu0) = (Instant::now(), cpu_seconds());
    if batched {
        let mut out = vec![0f32; 81 * w * h * c];
        for v in 0..images.div_ceil(81) {
            let pairs: Vec<(usize, usize)> = (0..81).map(|l| (v % 81, l)).collect();
            dfmf.decode_images(&pairs, &mut out);
        }
    } else {
        let mut img = vec![0f32; w * h * c];
        for i in 0..images {
            dfmf.decode_image(i % 81, (i * 13) % 81, &mut img);
        }
    }
    let count = (if batched { images.div_ceil(81) * 81 } else { images }) as f64;
    let (per, cpu) = (t0.elapsed().as_secs_f64() / count, (cpu_seconds() - cpu0) / count);
    println!(
        "decode-loop{}: {count} images, {:.1} us per image, {:.1} us of CPU per image, {} threads",
        if batched { " (batches of 81 lights)" } else { "" },
        per * 1e6,
        cpu * 1e6,
        rayon::current_num_threads()
    );
}

/// CPU time of all threads of this process so far (Linux schedstat; 0
/// elsewhere): on a shared machine it is steadier than the wall clock.
fn cpu_seconds() -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else { return 0.0 };
    tasks
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .sum::<f64>()
        / 1e9
}

/// Whole-image decode of the same DFMF file by Meso's reader and by the C++
/// btf.hh decoder behind btf-extractor (interpreter in MESO_BTFX_PYTHON,
/// see scripts/compress/bench_peers.py), with a check that both decode the
/// same image. Fair terms: the same f16 file, the same (view, light)
/// sequence, both produce a W x H x 3 f32 pixel-interleaved image from the
/// factors and include the conversion to that layout; the peer allocates
/// its numpy output per call and is timed around the Python call, Meso
/// decodes into a reused buffer and, in the "fresh" figure, into a newly
/// allocated zeroed Vec per image. Rounds alternate Meso and the peer, the
/// best round of each counts (the machine is shared).
fn dfmf_against_btf_extractor(f: &Factorized, dir: &std::path::Path) {
    let parts = meso_nodes::adapters::io::dfmf_parts(f).expect("a global factorization");
    let bytes = meso_nodes::formats::encode_dfmf(&parts).unwrap();
    let path = dir.join("meso_bench_decode.btf");
    std::fs::write(&path, &bytes).unwrap();
    let dfmf = meso_nodes::formats::read_dfmf(&path).unwrap();
    let (w, h, c) = (dfmf.width(), dfmf.height(), dfmf.channels());
    let (nv, nl) = (dfmf.views().len(), dfmf.lights().len());
    let images = 200;
    let n = w * h * c;
    let mut img = vec![0f32; n];
    let single = |img: &mut [f32]| {
        let t0 = Instant::now();
        for i in 0..images {
            dfmf.decode_image(i % nv, (i * 13) % nl, img);
        }
        t0.elapsed().as_secs_f64() / images as f64
    };
    let fresh = || {
        let t0 = Instant::now();
        let mut sink = 0.0;
        for i in 0..images {
            let mut img = vec![0f32; n];
            dfmf.decode_image(i % nv, (i * 13) % nl, &mut img);
            sink += img[i] as f64;
        }
        assert!(sink.is_finite());
        t0.elapsed().as_secs_f64() / images as f64
    };
    let mut batch = vec![0f32; nl * n];
    let batched = |batch: &mut [f32]| {
        let t0 = Instant::now();
        let views = 4;
        for v in 0..views {
            let pairs: Vec<(usize, usize)> = (0..nl).map(|l| (v * 17 % nv, l)).collect();
            dfmf.decode_images(&pairs, batch);
        }
        t0.elapsed().as_secs_f64() / (views * nl) as f64
    };
    // the batch equals single images bit for bit
    let pairs: Vec<(usize, usize)> = (0..nl).map(|l| (3, l)).collect();
    dfmf.decode_images(&pairs, &mut batch);
    for l in [0, 7, nl - 1] {
        dfmf.decode_image(3, l, &mut img);
        assert!(img.iter().zip(&batch[l * n..]).all(|(a, b)| a.to_bits() == b.to_bits()), "batch == single");
    }
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let threads = rayon::current_num_threads();
    let py = std::env::var_os("MESO_BTFX_PYTHON");
    let first = dir.join("meso_bench_decode.f32");
    // wall seconds and CPU seconds (all threads) per image
    let peer = |omp: usize| -> Option<(f64, f64)> {
        let py = py.as_ref()?;
        let out = Command::new(py)
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/compress/bench_peers.py"))
            .args(["decode", &path.to_string_lossy(), &images.to_string(), &first.to_string_lossy()])
            .env("OMP_NUM_THREADS", omp.to_string())
            .output()
            .expect("btf-extractor python");
        assert!(out.status.success(), "python failed: {}", String::from_utf8_lossy(&out.stderr));
        let out = String::from_utf8_lossy(&out.stdout);
        Some((field(&out, "seconds"), field(&out, "cpu")))
    };
    // the CPU time of one thread's decodes does not count time spent waiting
    // for a core, so its ratio holds up on a loaded machine
    let single_cpu = |img: &mut [f32]| {
        let c0 = cpu_seconds();
        single(img);
        (cpu_seconds() - c0) / images as f64
    };
    single(&mut img); // warm
    let inf = f64::INFINITY;
    let (mut ours, mut ours1, mut ours_fresh, mut ours_batch, mut ours_batch1, mut theirs, mut theirs1) =
        (inf, inf, inf, inf, inf, inf, inf);
    let (mut cpu1, mut theirs_cpu1) = (inf, inf);
    for _ in 0..3 {
        ours = ours.min(single(&mut img));
        ours_fresh = ours_fresh.min(fresh());
        ours_batch = ours_batch.min(batched(&mut batch));
        theirs = theirs.min(peer(threads).map_or(inf, |p| p.0));
        ours1 = ours1.min(one.install(|| single(&mut img)));
        cpu1 = cpu1.min(one.install(|| single_cpu(&mut img)));
        ours_batch1 = ours_batch1.min(one.install(|| batched(&mut batch)));
        let (t1, c1) = peer(1).unwrap_or((inf, inf));
        (theirs1, theirs_cpu1) = (theirs1.min(t1), theirs_cpu1.min(c1));
    }
    let factor_bytes: usize = dfmf.parts().channels.iter().map(|ch| w * h * ch.k * 2).sum();
    let touched = (factor_bytes + n * 4) as f64;
    let (dram, cached) = (read_bandwidth(64 << 20, 5), read_bandwidth(factor_bytes / 4, 200));
    println!(
        "DFMF {w}x{h}x{c}, K={:?}, f16 ({} MB file, {:.1} MB of spatial factors per image); {threads} threads unless noted",
        dfmf.ranks(),
        bytes.len() / 1_000_000,
        factor_bytes as f64 / 1e6
    );
    println!("  terms: same file and (view, light) sequence, W x H x 3 f32 interleaved output incl. layout conversion; best of 3 alternating rounds");
    println!(
        "  meso single image {:.1} us (fresh output Vec per image {:.1} us), 1 thread {:.1} us",
        ours * 1e6,
        ours_fresh * 1e6,
        ours1 * 1e6
    );
    println!(
        "  meso batched (all {nl} lights of a view) {:.1} us per image ({:.2}x single), 1 thread {:.1} us ({:.2}x)",
        ours_batch * 1e6,
        ours / ours_batch,
        ours_batch1 * 1e6,
        ours1 / ours_batch1
    );
    if theirs.is_finite() {
        // btf.hh returns rows mirrored and BGR; model 0 (RGB), no clamping
        let raw = std::fs::read(&first).unwrap();
        let peer_img: Vec<f32> = raw.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
        dfmf.decode_image(0, 0, &mut img);
        let mut worst = 0f32;
        for y in 0..h {
            for x in 0..w {
                for ch in 0..c {
                    let a = img[(y * w + x) * c + ch];
                    let b = peer_img[((h - 1 - y) * w + x) * c + (c - 1 - ch)];
                    worst = worst.max((a - b).abs() / (1.0 + b.abs()));
                }
            }
        }
        println!(
            "  btf-extractor {:.1} us per image, 1 thread {:.1} us; max rel diff {worst:.2e}",
            theirs * 1e6,
            theirs1 * 1e6
        );
        println!(
            "  CPU time per image on 1 thread (robust to load): meso {:.1} us, btf-extractor {:.1} us ({:.2}x)",
            cpu1 * 1e6,
            theirs_cpu1 * 1e6,
            theirs_cpu1 / cpu1
        );
        println!(
            "  speed-up over btf-extractor: single {:.2}x (fresh output {:.2}x), 1 thread {:.2}x; batched {:.2}x, 1 thread {:.2}x",
            theirs / ours,
            theirs / ours_fresh,
            theirs1 / ours1,
            theirs / ours_batch,
            theirs1 / ours_batch1
        );
    } else {
        println!("  btf-extractor: skipped (set MESO_BTFX_PYTHON)");
    }
    println!(
        "  memory-bandwidth bound of a single image ({:.2} MB read + written): {:.1} us from DRAM ({:.1} GB/s, 256 MB read), {:.1} us from cache ({:.1} GB/s, {:.1} MB re-read); single image at {:.2}x the DRAM bound, {:.2}x the cache bound",
        touched / 1e6,
        touched / dram * 1e6,
        dram / 1e9,
        touched / cached * 1e6,
        cached / 1e9,
        factor_bytes as f64 / 1e6,
        ours / (touched / dram),
        ours / (touched / cached)
    );
    let _ = std::fs::remove_file(&path);
    let _ = std::fs::remove_file(&first);
}

/// Read bandwidth of this machine now: a parallel sum over `floats` f32,
/// best of `reps`, so the decode's bounds are measured in the same run
/// (256 MB: from DRAM; the size of the spatial factors: from cache).
fn read_bandwidth(floats: usize, reps: usize) -> f64 {
    use rayon::prelude::*;
    let data = vec![1.0f32; floats];
    let mut best = f64::INFINITY;
    let mut sink = 0.0;
    for _ in 0..reps {
        let t0 = Instant::now();
        sink += data
            .par_chunks(1 << 14)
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
