//! Benchmark of the alignment (dissertation Tables 5.1 and 5.2, and the
//! throughput target of issue 5). Run in release:
//! `cargo run --release -p meso-nodes --example bench_align [threads] [all|tables|throughput|grid|measured|through]`.
//! Prints the correlation time per pair on the `(2L+1)^3` grid for direct
//! evaluation and the FFT path, and reflectance functions aligned per second.

use meso_nodes::align::correlate::{GridWorkspace, PreparedFactors, ShFactors, So3Grid};
use meso_nodes::align::factor::TexelProjector;
use meso_nodes::align::{align_measured, align_to_reference, measure, AlignParams, PreparedReference, Windowed};
use meso_nodes::rng::Rng;
use meso_nodes::sh::wigner::{euler_zyz, mat_vec, real_wigner, transpose};
use meso_nodes::sh::{eval_basis, sh_len, Projector, Quadrature};
use meso_nodes::Sampling;
use std::time::Instant;

fn random_sh(rng: &mut Rng, l: usize) -> Vec<f64> {
    (0..sh_len(l)).map(|i| rng.normal() / (1.0 + (i as f64).sqrt())).collect()
}

fn random_factors(rng: &mut Rng, l: usize, k: usize) -> ShFactors {
    ShFactors {
        l_max: l,
        k,
        view: (0..k).flat_map(|_| random_sh(rng, l)).collect(),
        light: (0..k).flat_map(|_| random_sh(rng, l)).collect(),
    }
}

/// Mean milliseconds of `f` over enough repetitions to take ~`budget_s`.
fn time_ms(budget_s: f64, mut f: impl FnMut()) -> f64 {
    let t = Instant::now();
    f();
    let once = t.elapsed().as_secs_f64();
    let reps = ((budget_s / once.max(1e-9)) as usize).clamp(1, 1000);
    let t = Instant::now();
    for _ in 0..reps {
        f();
    }
    t.elapsed().as_secs_f64() * 1e3 / reps as f64
}

fn main() {
    let threads: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(2);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let mut rng = Rng::new(1);
    let dome = Sampling::dome151();
    let part = std::env::args().nth(2).unwrap_or_else(|| "all".into());
    if part == "all" || part == "tables" {
        tables(&mut rng, &dome);
    }
    if part == "all" || part == "throughput" {
        throughput(&mut rng, &pool, threads);
    }
    if part == "grid" {
        grid_only(&mut rng);
    }
    if part == "all" || part == "measured" {
        measured(&mut rng, &pool, threads);
    }
    if part == "all" || part == "through" {
        through(&mut rng, &pool, threads);
    }
}

/// The factorization fitted through the decode (`FactorizeAligned`) against
/// the SVD of the measured BTF, on 16 x 16 texels of one lobe in frames
/// tilted by up to 10 degrees (bonn81, RGB with PCA).
fn through(rng: &mut Rng, pool: &rayon::ThreadPool, threads: usize) {
    use meso_nodes::align::decode_fit::{factorize_through_frames, DecodeFitParams};
    use meso_nodes::align::Frames;
    use meso_nodes::decorrelate::{decorrelate, ColourModel};
    use meso_nodes::factorize::{dense_errors, factorize, FactorizeParams, Method, Rank};
    use meso_nodes::linalg::Solver;
    let side = 16;
    let s = Sampling::bonn81();
    let mut btf = meso_nodes::Btf::zeros(side, side, 3, s.clone(), s.clone(), 1 << 30).unwrap();
    let mut rots = Vec::new();
    for j in 0..side * side {
        let r = euler_zyz(rng.f64() * std::f64::consts::TAU, rng.f64() * 10f64.to_radians(), rng.f64() * 6.0);
        let rt = transpose(&r);
        let albedo = 0.5 + 0.5 * rng.f64();
        for c in 0..3 {
            let f = btf.reflectance_mut(c, j);
            for v in 0..s.len() {
                let wo = mat_vec(&rt, s.vector(v));
                for l in 0..s.len() {
                    f[v * s.len() + l] = (albedo * (1.0 - 0.2 * c as f64) * lobe(mat_vec(&rt, s.vector(l)), wo)) as f32;
                }
            }
        }
        rots.push(r);
    }
    let frames = Frames::from_rotations(side, side, &rots);
    println!("\nFit through the decode ({} texels, bonn81, RGB), {threads} threads", side * side);
    let back = |f: &meso_nodes::factorize::Factorized| meso_nodes::Btf::from_source(f, 1 << 30).unwrap();
    pool.install(|| {
        for rank in [2, 8] {
            let t = Instant::now();
            let d = decorrelate(&btf, ColourModel::Pca).unwrap();
            let params = FactorizeParams { method: Method::Global { rank: Rank::Fixed(rank) }, solver: Solver::Auto, seed: 0 };
            let f = factorize(&d, &params).unwrap();
            let svd_s = t.elapsed().as_secs_f64();
            let (_, svd_rms, _) = dense_errors(&btf, &back(&f)).unwrap();
            let fit = DecodeFitParams::default();
            let t = Instant::now();
            let r = factorize_through_frames(&btf, &frames, ColourModel::Pca, rank, 0, Solver::Auto, 0, &fit).unwrap();
            let fit_s = t.elapsed().as_secs_f64();
            let dec = meso_nodes::align::restore(&back(&r.refined), &frames).unwrap();
            let (_, fit_rms, _) = dense_errors(&btf, &dec).unwrap();
            println!(
                "  rank {rank}: measured-frame SVD {svd_s:.3} s, RMS {svd_rms:.5}; fitted through the decode {fit_s:.3} s ({:.1}x), RMS {fit_rms:.5} ({:.1}% lower)",
                fit_s / svd_s,
                100.0 * (1.0 - fit_rms / svd_rms)
            );
        }
    });
}

/// Anisotropic lobe (exponents 6 along x, 48 along y) plus diffuse, times
/// the light cosine, in local coordinates; zero below the horizon.
fn lobe(wi: [f64; 3], wo: [f64; 3]) -> f64 {
    if wi[2] <= 0.0 || wo[2] <= 0.0 {
        return 0.0;
    }
    let h = [wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]];
    let hn = (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt();
    let h = [h[0] / hn, h[1] / hn, h[2] / hn];
    let e = (6.0 * h[0] * h[0] + 48.0 * h[1] * h[1]) / (1.0 - h[2] * h[2]).max(1e-12);
    (0.05 + 0.6 * h[2].powf(e) / wi[2].max(wo[2])) * wi[2]
}

/// The whole node on measured texels: a BTF of one lobe in random frames
/// (tilt <= 25 deg) on a 91-direction ring sampling; preprocessing, one pass
/// of Algorithm 1 (grid + refinement) and the full default alignment (up to
/// 4 passes, reference updates, centring, the final polishing pass).
fn measured(rng: &mut Rng, pool: &rayon::ThreadPool, threads: usize) {
    let side = 48;
    let s = Sampling::rings(5, 75.0);
    let mut btf = meso_nodes::Btf::zeros(side, side, 1, s.clone(), s.clone(), 1 << 30).unwrap();
    for j in 0..side * side {
        let r = euler_zyz(rng.f64() * std::f64::consts::TAU, rng.f64() * 25f64.to_radians(), rng.f64() * 6.0);
        let rt = transpose(&r);
        let f = btf.reflectance_mut(0, j);
        for v in 0..s.len() {
            let wo = mat_vec(&rt, s.vector(v));
            for l in 0..s.len() {
                f[v * s.len() + l] = lobe(mat_vec(&rt, s.vector(l)), wo) as f32;
            }
        }
    }
    let n = side * side;
    let p = AlignParams::default();
    println!("\nMeasured texels ({n}, {} x {} directions), L = 8, K = 4, {threads} threads", s.len(), s.len());
    pool.install(|| {
        let t = Instant::now();
        let m = measure(&btf, &p).unwrap();
        let prep_s = t.elapsed().as_secs_f64();
        println!(
            "  preprocessing (factorization + SH projection): {prep_s:.3} s = {:.0} per second",
            n as f64 / prep_s
        );
        let grid = meso_nodes::align::grid_for(&p);
        let members: Vec<usize> = (0..n).collect();
        let w = Windowed { samples: &m.samples, window: &m.window, projector: &m.projector };
        let reference = PreparedReference::new(&m.funcs[0]);
        let t = Instant::now();
        std::hint::black_box(align_to_reference(&grid, &m.funcs, Some(w), &members, &reference, &p));
        let s1 = t.elapsed().as_secs_f64();
        println!("  one pass of Algorithm 1 (grid + refinement): {s1:.3} s = {:.0} per second", n as f64 / s1);
        let t = Instant::now();
        let a = align_measured(&m, &p).unwrap();
        let s2 = t.elapsed().as_secs_f64();
        println!(
            "  full alignment ({} passes): {s2:.3} s = {:.0} texels per second ({:.0} alignments per second)",
            a.history[0].len(),
            n as f64 / s2,
            (n * a.history[0].len()) as f64 / s2
        );
    });
}

/// The grid correlation alone at the throughput setting (L = 8, K = 4,
/// max tilt 90 deg), 1 thread: for profiling and A/B timing of the kernels.
fn grid_only(rng: &mut Rng) {
    let p = AlignParams::default();
    let grid = meso_nodes::align::grid_for(&p);
    let (a, b) = (random_factors(rng, p.band, p.rank), random_factors(rng, p.band, p.rank));
    let (pa, mut ws, mut out) = (PreparedFactors::new(&a), GridWorkspace::default(), vec![0.0; grid.len()]);
    // A fixed count, so `perf stat` cycle counts compare across builds.
    let reps = 1000;
    let t = Instant::now();
    for _ in 0..reps {
        grid.correlate4(&pa, &PreparedFactors::new(&b), &mut ws, &mut out);
    }
    let ms = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
    println!("grid correlation L = {} K = {}: {ms:.3} ms per function (1 thread, {reps} calls)", p.band, p.rank);
}

/// Tables 5.1 and 5.2 (single thread).
fn tables(rng: &mut Rng, dome: &Sampling) {
    println!("Table 5.1: 2D spherical correlation on the (2L+1)^3 grid, ms per pair (1 thread)");
    println!("{:>3} {:>10} {:>14} {:>12} {:>12}", "L", "grid", "eq5.7 |O|=151", "eq5.10 dir", "eq5.10 FFT");
    for l in [4usize, 8, 16] {
        let grid = So3Grid::new(l, std::f64::consts::PI);
        let (a, b) = (random_sh(rng, l), random_sh(rng, l));
        let mut out = vec![0.0; grid.len()];
        let fft = time_ms(0.5, || grid.correlate2(&a, &b, &mut out));
        let direct = if l <= 8 { time_ms(1.0, || grid.correlate2_direct(&a, &b, &mut out)) } else { f64::NAN };
        // eq. 5.7 by quadrature on the dome: b sampled once, a evaluated at R^T w.
        let q = Quadrature::for_sampling(dome);
        let mut y = vec![0.0; sh_len(l)];
        let bs: Vec<f64> = q
            .dirs
            .iter()
            .map(|d| {
                eval_basis(l, *d, &mut y);
                y.iter().zip(&b).map(|(u, v)| u * v).sum()
            })
            .collect();
        let integ = time_ms(1.0, || {
            for (i, o) in out.iter_mut().enumerate() {
                let rt = transpose(&grid.rotation(i));
                let mut s = 0.0;
                for ((d, w), bv) in q.dirs.iter().zip(&q.weights).zip(&bs) {
                    eval_basis(l, mat_vec(&rt, *d), &mut y);
                    s += w * bv * y.iter().zip(&a).map(|(u, v)| u * v).sum::<f64>();
                }
                *o = s;
            }
        });
        println!("{l:>3} {:>10} {integ:>14.3} {direct:>12.3} {fft:>12.3}", grid.len());
    }

    println!("\nTable 5.2: 4D correlation on the (2L+1)^3 grid, ms per pair (1 thread)");
    println!("{:>3} {:>14} {:>14} {:>12} {:>12}", "L", "eq5.12 dir", "eq5.13 dir K4", "FFT K=4", "FFT K=6");
    for l in [4usize, 8, 16] {
        let grid = So3Grid::new(l, std::f64::consts::PI);
        let mut out = vec![0.0; grid.len()];
        let mut ws = GridWorkspace::default();
        let mut row = Vec::new();
        let n = sh_len(l);
        let tensor_direct = if l <= 4 {
            let ta: Vec<f64> = (0..n * n).map(|_| rng.normal()).collect();
            let tb: Vec<f64> = (0..n * n).map(|_| rng.normal()).collect();
            time_ms(1.0, || {
                for (i, o) in out.iter_mut().enumerate() {
                    let d = real_wigner(l, &grid.rotation(i));
                    *o = meso_nodes::align::correlate::correlate4_tensor_direct(l, &ta, &tb, &d);
                }
            })
        } else {
            f64::NAN
        };
        let (a4, b4) = (random_factors(rng, l, 4), random_factors(rng, l, 4));
        let direct4 = if l <= 8 { time_ms(1.0, || grid.correlate4_direct(&a4, &b4, &mut out)) } else { f64::NAN };
        for k in [4usize, 6] {
            let (a, b) = (random_factors(rng, l, k), random_factors(rng, l, k));
            let (pa, pb) = (PreparedFactors::new(&a), PreparedFactors::new(&b));
            row.push(time_ms(0.5, || grid.correlate4(&pa, &pb, &mut ws, &mut out)));
        }
        println!("{l:>3} {tensor_direct:>14.3} {direct4:>14.3} {:>12.3} {:>12.3}", row[0], row[1]);
    }
}

/// Functions aligned per second (grid search + refinement) and the preprocessing cost.
fn throughput(rng: &mut Rng, pool: &rayon::ThreadPool, threads: usize) {
    println!("\nThroughput at L = 8, K = 4 on {threads} threads (max tilt 90 deg, default LM iterations)");
    let p = AlignParams::default();
    let grid = meso_nodes::align::grid_for(&p);
    let reference = random_factors(rng, p.band, p.rank);
    let count = 4000;
    let funcs: Vec<ShFactors> = (0..count)
        .map(|_| {
            let r = euler_zyz(rng.f64() * std::f64::consts::TAU, rng.f64() * 0.8, rng.f64() * std::f64::consts::TAU);
            reference.rotated(&real_wigner(p.band, &r), false)
        })
        .collect();
    let members: Vec<usize> = (0..count).collect();
    let prep = PreparedReference::new(&reference);
    pool.install(|| {
        let t = Instant::now();
        let res = align_to_reference(&grid, &funcs, None, &members, &prep, &p);
        let s = t.elapsed().as_secs_f64();
        println!("  grid + refinement: {count} functions in {s:.3} s = {:.0} per second", count as f64 / s);
        let t = Instant::now();
        let _ = align_to_reference(
            &grid,
            &funcs,
            None,
            &members,
            &prep,
            &AlignParams { refine_iterations: 0, ..p.clone() },
        );
        let s2 = t.elapsed().as_secs_f64();
        println!("  grid only:         {count} functions in {s2:.3} s = {:.0} per second", count as f64 / s2);
        let worst = res.iter().map(|r| r.1).fold(f64::INFINITY, f64::min);
        println!("  (lowest correlation / reference energy: {:.6})", worst / reference.norm2());
    });
    // Preprocessing: factorization + SH projection of bonn81 x bonn81 texels.
    let s = Sampling::bonn81();
    let tp =
        TexelProjector::new(p.band, p.rank, Projector::for_sampling(p.band, &s), Projector::for_sampling(p.band, &s));
    let mats: Vec<Vec<f64>> = (0..256).map(|_| (0..s.len() * s.len()).map(|_| rng.f64()).collect()).collect();
    let t = Instant::now();
    for m in &mats {
        std::hint::black_box(tp.factorize(m));
    }
    let per = t.elapsed().as_secs_f64() / mats.len() as f64;
    println!(
        "  preprocessing (rank-4 factorization + SH projection, 81 x 81): {:.3} ms per texel, 1 thread",
        per * 1e3
    );
}
