//! Benchmark of the crack pattern model (dissertation §9.2): a 512 x 512
//! two-scale crack height field (the target is at most 100 ms on 2 cores),
//! plus the site distribution, a morph frame, a fit and a 300 x 400
//! assignment. Prints the render's stage breakdown and the ratio against the
//! previous implementation (module `old` below), timed in the same run. Run with `cargo run -p meso-nodes --release --example bench_crack`;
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
    let mut st = [f64::INFINITY; 7];
    for _ in 0..runs {
        let (_, t): (_, RenderTimings) = render_timed(&sites, &params).unwrap();
        for (b, v) in st.iter_mut().zip([t.fade, t.rasterize, t.voronoi, t.adjacency, t.profile, t.blur, t.sum]) {
            *b = b.min(v);
        }
    }
    println!(
        "render stages (best of {runs}, both scales): rasterize {:.1} ms, voronoi (labelled EDT) {:.1} ms, adjacency {:.1} ms, profile {:.1} ms, blur {:.1} ms, sum {:.1} ms",
        st[1], st[2], st[3], st[4], st[5], st[6]
    );
    let cpu_new = cpu_per_run(20, || render(&sites, &params).unwrap());
    let cpu_gen = cpu_per_run(20, || generate(&params, None).unwrap());
    let (t_old, old_height) = best_of(3, || old::render(&sites, &params));
    let cpu_old = cpu_per_run(5, || old::render(&sites, &params));
    println!(
        "CPU time per run (all threads, /proc/self/stat): render {cpu_new:.1} ms, generate {cpu_gen:.1} ms, previous render {cpu_old:.1} ms ({:.1}x)",
        cpu_old / cpu_new
    );
    let diff = height.data().iter().zip(old_height.data()).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    let (lo, hi) = old_height.range();
    println!(
        "previous render, same run: {t_old:.1} ms (best of 3); new render is {:.1}x faster; largest height difference {diff:.2e} (range {:.3})",
        t_old / t_render,
        hi - lo
    );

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

/// The implementation before this benchmark's optimization (session 3), kept
/// here only to measure the speed-up in the same run: an extra border
/// distance transform, per-tap modulo in the blur, `round` in every periodic
/// distance, per-texel `powf`.
#[allow(dead_code, clippy::all)]
mod old {
    use meso_nodes::crack::{CrackParams, ScaleParams, Site};
    use meso_nodes::Image;
    use rayon::prelude::*;

    mod edt {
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
            let shifts: &[i64] = if periodic { &[-1, 0, 1] } else { &[0] };
            for &k in shifts {
                for q in 0..n {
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

        fn transpose<T: Copy + Send + Sync>(src: &[T], w: usize, h: usize) -> Vec<T> {
            let mut dst = Vec::with_capacity(src.len());
            for x in 0..w {
                dst.extend((0..h).map(|y| src[y * w + x]));
            }
            dst
        }

        fn pass(f: &[f64], lab: &[u32], len: usize, periodic: bool) -> (Vec<f64>, Vec<u32>) {
            let mut d = vec![0.0; f.len()];
            let mut l = vec![NONE; f.len()];
            d.par_chunks_mut(len).zip(l.par_chunks_mut(len)).enumerate().for_each_init(
                Scratch::default,
                |s, (i, (d, l))| {
                    let r = i * len..(i + 1) * len;
                    envelope(&f[r.clone()], &lab[r], periodic, d, l, s)
                },
            );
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
    }
    use edt::{edt, NONE};

    /// Geometry of one site prepared for rendering.
    struct Prep {
        points: Vec<[f64; 2]>,
        cog: [f64; 2],
        presence: f64,
        /// Power weight of the site's seeds: 0 for fully present sites.
        weight: f64,
    }

    #[derive(Clone, Copy)]
    pub struct Domain {
        pub w: usize,
        pub h: usize,
        pub periodic: bool,
    }

    impl Domain {
        /// `p - q`, wrapped to the nearest periodic image when periodic.
        pub fn delta(&self, p: [f64; 2], q: [f64; 2]) -> [f64; 2] {
            let mut d = [p[0] - q[0], p[1] - q[1]];
            if self.periodic {
                let (w, h) = (self.w as f64, self.h as f64);
                d[0] -= (d[0] / w).round() * w;
                d[1] -= (d[1] / h).round() * h;
            }
            d
        }
        pub fn dist(&self, p: [f64; 2], q: [f64; 2]) -> f64 {
            let d = self.delta(p, q);
            (d[0] * d[0] + d[1] * d[1]).sqrt()
        }
    }

    /// Nearest point of segment `a b` to `p`.
    fn nearest_on_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
        let (ux, uy) = (b[0] - a[0], b[1] - a[1]);
        let l2 = ux * ux + uy * uy;
        if l2 <= 1e-24 {
            return a;
        }
        let t = (((p[0] - a[0]) * ux + (p[1] - a[1]) * uy) / l2).clamp(0.0, 1.0);
        [a[0] + t * ux, a[1] + t * uy]
    }

    /// Distance from `p` to the polyline and the unit vector from its nearest
    /// point towards `p` (zero when `p` lies on it). Periodic domains take the
    /// image of `p` nearest to `cog`.
    fn polyline_distance(dom: &Domain, p: [f64; 2], s: &Prep) -> (f64, [f64; 2]) {
        let d = dom.delta(p, s.cog);
        let p = [s.cog[0] + d[0], s.cog[1] + d[1]];
        let mut best = (f64::INFINITY, [0.0, 0.0]);
        let segs = s.points.len().max(2) - 1;
        for i in 0..segs {
            let a = s.points[i];
            let b = s.points[(i + 1).min(s.points.len() - 1)];
            let q = nearest_on_segment(p, a, b);
            let v = [p[0] - q[0], p[1] - q[1]];
            let l = (v[0] * v[0] + v[1] * v[1]).sqrt();
            if l < best.0 {
                best = (l, v);
            }
        }
        let (l, v) = best;
        if l > 1e-12 {
            (l, [v[0] / l, v[1] / l])
        } else {
            (0.0, [0.0, 0.0])
        }
    }

    /// Marks the texels whose centres lie within half a texel of the polyline
    /// as seeds of site `id`. Where polylines overlap, the texel goes to the
    /// lowest `d^2 + weight` (`d` from its centre to the polyline), then the
    /// lower id, so claims change continuously with the weights; a polyline that
    /// covers no texel centre still claims the texel holding its first vertex.
    fn rasterize(dom: &Domain, s: &Prep, id: u32, f: &mut [f64], lab: &mut [u32], key: &mut [f64]) {
        let (w, h) = (dom.w as i64, dom.h as i64);
        let claim = |x: i64, y: i64, d2: f64, f: &mut [f64], lab: &mut [u32], key: &mut [f64]| -> bool {
            let (x, y) = if dom.periodic {
                (x.rem_euclid(w), y.rem_euclid(h))
            } else if x < 0 || y < 0 || x >= w || y >= h {
                return false;
            } else {
                (x, y)
            };
            let j = (y * w + x) as usize;
            let k = d2 + s.weight;
            if k < key[j] || (k == key[j] && id < lab[j]) {
                key[j] = k;
                f[j] = s.weight;
                lab[j] = id;
            }
            true
        };
        let mut any = false;
        let segs = s.points.len().max(2) - 1;
        for i in 0..segs {
            let a = s.points[i];
            let b = s.points[(i + 1).min(s.points.len() - 1)];
            let x0 = (a[0].min(b[0]) - 1.0).floor() as i64;
            let x1 = (a[0].max(b[0]) + 1.0).ceil() as i64;
            let y0 = (a[1].min(b[1]) - 1.0).floor() as i64;
            let y1 = (a[1].max(b[1]) + 1.0).ceil() as i64;
            for y in y0..=y1 {
                for x in x0..=x1 {
                    let c = [x as f64 + 0.5, y as f64 + 0.5];
                    let q = nearest_on_segment(c, a, b);
                    let d2 = (c[0] - q[0]).powi(2) + (c[1] - q[1]).powi(2);
                    if d2 <= 0.25 {
                        any |= claim(x, y, d2, f, lab, key);
                    }
                }
            }
        }
        if !any {
            let p = s.points[0];
            let (x, y) = (p[0].floor() as i64, p[1].floor() as i64);
            let d2 = (x as f64 + 0.5 - p[0]).powi(2) + (y as f64 + 0.5 - p[1]).powi(2);
            claim(x.clamp(0, w - 1), y.clamp(0, h - 1), d2, f, lab, key);
        }
    }

    /// Separable Gaussian filter (radius 3 sigma), periodic or edge-clamped.
    pub fn gaussian_blur(data: &mut [f32], w: usize, h: usize, sigma: f64, periodic: bool) {
        if sigma <= 0.0 {
            return;
        }
        let r = (3.0 * sigma).ceil() as i64;
        let k: Vec<f64> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp()).collect();
        let norm: f64 = k.iter().sum();
        let k: Vec<f64> = k.iter().map(|v| v / norm).collect();
        let idx = |i: i64, n: usize| -> usize {
            if periodic {
                i.rem_euclid(n as i64) as usize
            } else {
                i.clamp(0, n as i64 - 1) as usize
            }
        };
        let mut tmp = vec![0.0f32; data.len()];
        tmp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for (x, o) in row.iter_mut().enumerate() {
                let mut acc = 0.0f64;
                for (t, kv) in k.iter().enumerate() {
                    acc += kv * data[y * w + idx(x as i64 + t as i64 - r, w)] as f64;
                }
                *o = acc as f32;
            }
        });
        data.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for (x, o) in row.iter_mut().enumerate() {
                let mut acc = 0.0f64;
                for (t, kv) in k.iter().enumerate() {
                    acc += kv * tmp[idx(y as i64 + t as i64 - r, h) * w + x] as f64;
                }
                *o = acc as f32;
            }
        });
    }

    /// Crack depth and profile sigma for two sites whose centres are `cog_dist`
    /// apart, `spacing` being the mean site spacing: `rel = min(cog_dist /
    /// spacing, 3)`, depth `rel ^ depth_exponent`, `sigma = crack_width * (0.5 + 0.5 rel)`.
    pub fn crack_depth(cog_dist: f64, spacing: f64, sp: &ScaleParams) -> (f64, f64) {
        let rel = (cog_dist / spacing).min(3.0);
        (rel.powf(sp.depth_exponent), sp.crack_width * (0.5 + 0.5 * rel))
    }

    /// The height field of one scale's sites (before blur and amount).
    pub fn render_scale(dom: Domain, sites: &[&Site], sp: &ScaleParams) -> Vec<f32> {
        let (w, h) = (dom.w, dom.h);
        let n = w * h;
        let mut prep: Vec<Prep> = sites
            .iter()
            .filter(|s| s.presence > 0.0)
            .map(|s| Prep { points: s.points.clone(), cog: s.cog(), presence: s.presence, weight: 0.0 })
            .collect();
        let total_presence: f64 = prep.iter().map(|p| p.presence).sum();
        if prep.is_empty() || total_presence <= 0.0 {
            return vec![0.0; n];
        }
        let spacing = ((w * h) as f64 / total_presence).sqrt();

        // Fading sites get a power weight ((1 - presence) R)^2 with R beyond the
        // largest distance to a fully present site: at presence 0 their cells are
        // empty, and they grow continuously with presence.
        if prep.iter().any(|p| p.presence < 1.0) {
            let mut f = vec![f64::INFINITY; n];
            let mut lab = vec![NONE; n];
            let mut key = vec![f64::INFINITY; n];
            let mut full = 0;
            for (i, p) in prep.iter().enumerate().filter(|(_, p)| p.presence >= 1.0) {
                rasterize(&dom, p, i as u32, &mut f, &mut lab, &mut key);
                full += 1;
            }
            let r = if full > 0 {
                let e = edt(w, h, &f, &lab, dom.periodic);
                e.d2.iter().fold(0.0f64, |a, &b| a.max(b)).sqrt() + 1.0
            } else {
                ((w * w + h * h) as f64).sqrt() + 1.0
            };
            for p in &mut prep {
                p.weight = ((1.0 - p.presence.min(1.0)) * r).powi(2);
            }
        }

        let mut f = vec![f64::INFINITY; n];
        let mut lab = vec![NONE; n];
        let mut key = vec![f64::INFINITY; n];
        for (i, p) in prep.iter().enumerate() {
            rasterize(&dom, p, i as u32, &mut f, &mut lab, &mut key);
        }
        let cells = edt(w, h, &f, &lab, dom.periodic).label;

        // Border texels (a 4-neighbour belongs to another cell) and the cell
        // adjacency, collected row by row in order, then sorted.
        type RowScan = (Vec<bool>, Vec<(u32, u32)>);
        let rows: Vec<RowScan> = (0..h)
            .into_par_iter()
            .map(|y| {
                let mut is_border = vec![false; w];
                let mut pairs = Vec::new();
                for (x, b) in is_border.iter_mut().enumerate() {
                    let me = cells[y * w + x];
                    let nbs = [
                        (x as i64 + 1, y as i64),
                        (x as i64, y as i64 + 1),
                        (x as i64 - 1, y as i64),
                        (x as i64, y as i64 - 1),
                    ];
                    for (nx, ny) in nbs {
                        let (nx, ny) = if dom.periodic {
                            (nx.rem_euclid(w as i64), ny.rem_euclid(h as i64))
                        } else if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                            continue;
                        } else {
                            (nx, ny)
                        };
                        let l = cells[ny as usize * w + nx as usize];
                        if l != me {
                            *b = true;
                            pairs.push((me, l));
                        }
                    }
                }
                pairs.sort_unstable();
                pairs.dedup();
                (is_border, pairs)
            })
            .collect();
        let mut pairs: Vec<(u32, u32)> = rows.iter().flat_map(|r| r.1.iter().copied()).collect();
        pairs.sort_unstable();
        pairs.dedup();
        let mut adj_start = vec![0usize; prep.len() + 1];
        for &(a, _) in &pairs {
            adj_start[a as usize + 1] += 1;
        }
        for i in 0..prep.len() {
            adj_start[i + 1] += adj_start[i];
        }
        let bf: Vec<f64> = rows.iter().flat_map(|r| r.0.iter().map(|&b| if b { 0.0 } else { f64::INFINITY })).collect();
        let bl = vec![0u32; n];
        let border = edt(w, h, &bf, &bl, dom.periodic);

        // Each texel takes the deepest profile over the cracks of its own cell
        // (a minimum of continuous functions, so no seams where the nearest crack
        // changes inside a cell).
        let cutoff = 3.0 * crack_depth(3.0 * spacing, spacing, sp).1 + 2.0;
        let mut out = vec![0.0f32; n];
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for (x, o) in row.iter_mut().enumerate() {
                let j = y * w + x;
                let a = cells[j];
                if a == NONE || border.d2[j].sqrt() > cutoff {
                    continue;
                }
                let sa = &prep[a as usize];
                let p = [x as f64 + 0.5, y as f64 + 0.5];
                let (da, ga) = polyline_distance(&dom, p, sa);
                let fa = (da * da + sa.weight).sqrt();
                let ka = if fa > 0.0 { da / fa } else { 1.0 };
                let mut best = 0.0f64;
                for &(_, c) in &pairs[adj_start[a as usize]..adj_start[a as usize + 1]] {
                    let sc = &prep[c as usize];
                    let (dc, gc) = polyline_distance(&dom, p, sc);
                    let fc = (dc * dc + sc.weight).sqrt();
                    let kc = if fc > 0.0 { dc / fc } else { 1.0 };
                    let g = [ga[0] * ka - gc[0] * kc, ga[1] * ka - gc[1] * kc];
                    let gn = (g[0] * g[0] + g[1] * g[1]).sqrt().max(0.5);
                    let s = (fa - fc).abs() / gn;
                    let (depth, sigma) = crack_depth(dom.dist(sa.cog, sc.cog), spacing, sp);
                    if s > 3.0 * sigma {
                        continue;
                    }
                    let depth = depth * sa.presence.min(sc.presence);
                    best = best.min(-depth * (-s * s / (2.0 * sigma * sigma)).exp());
                }
                *o = best as f32;
            }
        });
        gaussian_blur(&mut out, w, h, sp.blur, dom.periodic);
        out
    }

    /// The height field of `sites` under `params` (one channel "height"): the sum
    /// over scales of `amount * blur(scale)`. Sites are checked (finite, non-empty,
    /// scale in range). Scales are rendered one after the other, each in parallel.
    pub fn render(sites: &[Site], params: &CrackParams) -> Image {
        let dom = Domain { w: params.width, h: params.height, periodic: params.tileable };
        let mut acc = vec![0.0f32; params.width * params.height];
        for (k, sp) in params.scales.iter().enumerate() {
            let mine: Vec<&Site> = sites.iter().filter(|s| s.scale == k).collect();
            let hs = render_scale(dom, &mine, sp);
            for (a, v) in acc.iter_mut().zip(&hs) {
                *a += (sp.amount * *v as f64) as f32;
            }
        }
        Image::from_data(params.width, params.height, 1, acc).with_names(["height"])
    }
}
