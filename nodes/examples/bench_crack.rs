//! Benchmark of the crack pattern model (dissertation §9.2): a 512 x 512
//! two-scale crack height field (the target is at most 100 ms on 2 cores),
//! plus the site distribution, a morph frame, a fit and a 300 x 400
//! assignment. Prints the render's stage breakdown and the CPU time of all
//! threads beside the wall time. Run with `cargo run -p meso-nodes --release --example bench_crack`;
//! set `RAYON_NUM_THREADS` to choose the thread count. Writes PNG previews to
//! the directory given as first argument, if any.

use meso_nodes::crack::{
    distribute_sites, fit, generate, morph, preview, render, render_timed, solve_assignment, CrackParams, FitParams,
    MorphParams, RenderTimings, ScaleParams,
};
use meso_nodes::rng::Rng;
use std::time::Instant;

fn best_of<T>(runs: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut out = None;
    for _ in 0..runs {
        let t = Instant::now();
        let r = f();
        best = best.min(t.elapsed().as_secs_f64() * 1e3);
        out = Some(r);
    }
    (best, out.unwrap())
}

/// Process CPU time (user + system) in ms from /proc/self/stat (Linux;
/// 10 ms ticks), NaN elsewhere. On a loaded machine the wall-clock figures
/// are inflated; CPU time per run is much less so.
fn cpu_ms() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else { return f64::NAN };
    // Fields after the parenthesized command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')').map_or(0, |i| i + 2)..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(f64::NAN);
    (ticks(11) + ticks(12)) * 10.0
}

/// CPU ms per call of `f` averaged over `runs` calls.
fn cpu_per_run<T>(runs: usize, mut f: impl FnMut() -> T) -> f64 {
    let c0 = cpu_ms();
    for _ in 0..runs {
        std::hint::black_box(f());
    }
    (cpu_ms() - c0) / runs as f64
}

fn save(dir: &Option<String>, name: &str, img: &meso_nodes::Image) {
    let Some(dir) = dir else { return };
    let (w, h, c) = (img.width() as u32, img.height() as u32, img.channels());
    let (lo, hi) = img.range();
    let span = if hi > lo { hi - lo } else { 1.0 };
    let bytes: Vec<u8> = img.data().iter().map(|v| (((v - lo) / span) * 255.0).round() as u8).collect();
    let path = format!("{dir}/{name}.png");
    if c == 3 {
        image::RgbImage::from_raw(w, h, bytes).unwrap().save(&path).unwrap();
    } else {
        let g: Vec<u8> = bytes.chunks(c).map(|p| p[0]).collect();
        image::GrayImage::from_raw(w, h, g).unwrap().save(&path).unwrap();
    }
    println!("wrote {path}");
}

fn main() {
    let dir = std::env::args().nth(1);
    let threads = rayon::current_num_threads();
    let params = CrackParams {
        width: 512,
        height: 512,
        seed: 42,
        tileable: true,
        scales: vec![
            ScaleParams { sites: 400, crack_width: 2.0, ..ScaleParams::default() },
            ScaleParams { sites: 1600, amount: 0.35, crack_width: 1.0, blur: 1.0, ..ScaleParams::default() },
        ],
        ..CrackParams::default()
    };
    let runs = 9;
    let (t_sites, sites) = best_of(runs, || distribute_sites(&params, None).unwrap());
    let (t_render, height) = best_of(runs, || render(&sites, &params).unwrap());
    let (t_all, pattern) = best_of(runs, || generate(&params, None).unwrap());
    println!("threads {threads}");
    println!("512x512 two-scale (400 + 1600 sites): distribute {t_sites:.1} ms, render {t_render:.1} ms, generate total {t_all:.1} ms (target <= 100 ms)");
    assert_eq!(height, pattern.height);
    // Stage breakdown: the fastest run of each stage over `runs` renders.
    let mut st = [f64::INFINITY; 6];
    for _ in 0..runs {
        let (_, t): (_, RenderTimings) = render_timed(&sites, &params).unwrap();
        for (b, v) in st.iter_mut().zip([t.rasterize, t.voronoi, t.adjacency, t.profile, t.blur, t.sum]) {
            *b = b.min(v);
        }
    }
    println!(
        "render stages (best of {runs}, both scales): rasterize {:.1} ms, voronoi (labelled EDT) {:.1} ms, adjacency {:.1} ms, profile {:.1} ms, blur {:.1} ms, sum {:.1} ms",
        st[0], st[1], st[2], st[3], st[4], st[5]
    );
    let cpu_new = cpu_per_run(20, || render(&sites, &params).unwrap());
    let cpu_gen = cpu_per_run(20, || generate(&params, None).unwrap());
    println!("CPU time per run (all threads, /proc/self/stat): render {cpu_new:.1} ms, generate {cpu_gen:.1} ms");

    let b = generate(&CrackParams { seed: 43, ..params.clone() }, None).unwrap();
    let (t_morph, mid) = best_of(3, || morph(&pattern, &b, 0.5, &MorphParams::default()).unwrap());
    println!("morph frame (match 400x400 + 1600x1600, render): {t_morph:.1} ms");

    let one = CrackParams { scales: vec![params.scales[0].clone()], ..params.clone() };
    let g = generate(&one, None).unwrap();
    let (t_fit, f) = best_of(1, || fit(&g.height, &FitParams::default()).unwrap());
    println!(
        "fit 512x512 one scale: {t_fit:.1} ms, {} sites for {}, correlation {:.3}",
        f.pattern.sites.len(),
        400,
        f.correlation
    );

    let mut rng = Rng::new(9);
    let cost: Vec<f64> = (0..300 * 400).map(|_| rng.f64()).collect();
    let (t_lap, a) = best_of(3, || solve_assignment(&cost, 300, 400).unwrap());
    println!("assignment 300x400: {t_lap:.1} ms (total {:.4})", a.total);

    save(&dir, "crack_height", &pattern.height);
    save(&dir, "crack_preview", &preview(&pattern));
    save(&dir, "crack_morph_mid", &mid.height);
    save(&dir, "crack_fit_input", &g.height);
    save(&dir, "crack_fit_result", &preview(&f.pattern));
}
