//! Real-size BTFs out of core (issue 19): the generators of the test data and
//! the benchmarks of its must-hold figures. Peak memory is each child
//! process's VmHWM (peak resident set), so every measured run is a child.
//!
//! ```sh
//! # a UBO2014-sized DFMF (400 x 400 texels, Dome151 x Dome151, 64 half
//! # components per channel, YUV; about 70 MB) plus a feature image and its edit
//! cargo run --release -p meso-nodes --example bench_source -- gen-dfmf DIR
//! # the recipe LoadDfmf -> Factorize -> BtfFeatures -> AnalogySource/Analogy ->
//! # ApplyMap -> Render x2 -> SaveBtf under --memory-budget 4GiB: time and peak per node
//! cargo run --release -p meso-nodes --example bench_source -- ubo DIR
//! # a raw BDIF (256 x 256, Bonn 81 x 81, half floats, 2.6 GB) and Factorize
//! # Global rank 32 streamed against in-core in the same run
//! cargo run --release -p meso-nodes --example bench_source -- gen-bdif DIR [SIZE]
//! cargo run --release -p meso-nodes --example bench_source -- bdif DIR
//! ```

use meso_engine::{Engine, Registry, RunOptions};
use meso_nodes::btf::{BtfError, Sampling};
use meso_nodes::formats::{
    write_bdif_source, write_dfmf, write_exr, BtfMeta, ColorModel, DfmfChannel, DfmfParts, Factors, Scalar,
};
use meso_nodes::rng::Rng;
use meso_nodes::{BtfSource, Image};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// Peak resident set of this process, bytes.
fn peak_rss() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

fn gib(b: u64) -> String {
    format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)
}

/// Smooth-ish spatial coefficients: a few sines per component, decaying.
fn spatial(w: usize, h: usize, k: usize, seed: u64) -> Vec<f32> {
    let mut r = Rng::new(seed);
    let waves: Vec<[f64; 4]> = (0..k).map(|_| [r.f64() * 0.3, r.f64() * 0.3, r.f64() * 6.3, r.normal()]).collect();
    let mut out = vec![0f32; w * h * k];
    for y in 0..h {
        for x in 0..w {
            for (t, wv) in waves.iter().enumerate() {
                let v = (wv[0] * x as f64 + wv[1] * y as f64 + wv[2]).sin() + 0.3 * wv[3];
                out[(y * w + x) * k + t] = (v * 0.85f64.powi(t as i32)) as f32;
            }
        }
    }
    out
}

fn angular(m: usize, k: usize, seed: u64) -> Vec<f32> {
    let mut r = Rng::new(seed);
    (0..m * k).map(|i| if i % k == 0 { 0.5 } else { (r.normal() * 0.05) as f32 }).collect()
}

fn gen_dfmf(dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    let (w, h, k) = (400, 400, 64);
    let (views, lights) = (Sampling::dome151(), Sampling::dome151());
    let m = views.len() * lights.len();
    let channels = (0..3)
        .map(|c| DfmfChannel {
            scalar: Scalar::F16,
            k,
            singular: vec![0.0; k],
            u: Factors::F32(angular(m, k, 10 + c as u64)),
            sv: Factors::F32(spatial(w, h, k, 20 + c as u64)),
        })
        .collect();
    let mut parts = DfmfParts::new(w, h, views, lights, channels);
    parts.color_model = ColorModel::Yuv;
    let path = dir.join("ubo2014.btf");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    write_dfmf(&mut f, &parts).unwrap();
    drop(f);
    // the feature image A (first spatial component of Y) and its edit B (mirrored, a stripe painted)
    let sv = match &parts.channels[0].sv {
        Factors::F32(v) => v,
        _ => unreachable!(),
    };
    let mut a = Image::zeros(w, h, 1);
    let mut b = Image::zeros(w, h, 1);
    for y in 0..h {
        for x in 0..w {
            a.set(x, y, 0, sv[(y * w + x) * k + 1]);
            let v = if (150..250).contains(&x) { 1.0 } else { sv[(y * w + (w - 1 - x)) * k + 1] };
            b.set(x, y, 0, v);
        }
    }
    write_exr(&dir.join("feature.exr"), &a).unwrap();
    write_exr(&dir.join("edited.exr"), &b).unwrap();
    println!("wrote {} ({} bytes)", path.display(), std::fs::metadata(&path).unwrap().len());
}

/// A procedural BTF of `size^2` texels, Bonn 81 x 81: rank-24 plus noise,
/// produced texel chunk by texel chunk (for writing BDIF without memory).
struct Procedural {
    w: usize,
    views: Sampling,
    lights: Sampling,
    sp: Vec<f32>,
    an: Vec<f32>,
}

const PK: usize = 24;

impl BtfSource for Procedural {
    fn width(&self) -> usize {
        self.w
    }
    fn height(&self) -> usize {
        self.w
    }
    fn channels(&self) -> usize {
        3
    }
    fn views(&self) -> &Sampling {
        &self.views
    }
    fn lights(&self) -> &Sampling {
        &self.lights
    }
    fn decode(&self, v: usize, l: usize, x: usize, y: usize, out: &mut [f32]) {
        let mut row = vec![0f32; 3 * self.angular_count()];
        self.read_texels(y * self.w + x, 1, &mut row).unwrap();
        let (m, r) = (self.angular_count(), v * self.lights.len() + l);
        for (c, o) in out.iter_mut().enumerate().take(3) {
            *o = row[c * m + r];
        }
    }
    fn decode_image(&self, v: usize, l: usize, out: &mut [f32]) {
        for (t, px) in out.chunks_exact_mut(3).enumerate() {
            self.decode(v, l, t % self.w, t / self.w, px);
        }
    }
    fn read_texels(&self, start: usize, count: usize, out: &mut [f32]) -> Result<(), BtfError> {
        let m = self.angular_count();
        for t in 0..count {
            let j = start + t;
            let mut noise = Rng::stream(7, j as u64);
            for c in 0..3 {
                let gain = [1.0, 0.7, 0.4][c];
                for r in 0..m {
                    let mut v = 0f32;
                    for q in 0..PK {
                        v += self.sp[j * PK + q] * self.an[r * PK + q];
                    }
                    out[(t * 3 + c) * m + r] = (gain * (v + 0.6) + 0.005 * noise.normal() as f32).max(0.0);
                }
            }
        }
        Ok(())
    }
}

fn gen_bdif(dir: &Path, size: usize) {
    std::fs::create_dir_all(dir).unwrap();
    let (views, lights) = (Sampling::bonn81(), Sampling::bonn81());
    let m = views.len() * lights.len();
    let src = Procedural { w: size, sp: spatial(size, size, PK, 3), an: angular(m, PK, 4), views, lights };
    let path = dir.join(format!("raw{size}.btf"));
    let t = Instant::now();
    let mut f = std::io::BufWriter::with_capacity(1 << 22, std::fs::File::create(&path).unwrap());
    write_bdif_source(&mut f, &src, &BtfMeta::rgb()).unwrap();
    drop(f);
    println!(
        "wrote {} ({} bytes) in {:.1} s",
        path.display(),
        std::fs::metadata(&path).unwrap().len(),
        t.elapsed().as_secs_f64()
    );
}

fn registry() -> Registry {
    let mut reg = Registry::new();
    meso_nodes::register(&mut reg);
    reg
}

/// Runs `text` (a recipe) in `dir` with `budget`; prints one line per node.
fn run_recipe(dir: &Path, name: &str, text: &str, budget: u64, cache: Option<&Path>, targets: &[&str]) {
    let path = dir.join(format!("{name}.ron"));
    std::fs::write(&path, text).unwrap();
    let mut engine = Engine::new(registry());
    if let Some(c) = cache {
        engine = engine.with_disk_cache(c, 1 << 40).unwrap();
    }
    let g = engine.load(&path).unwrap_or_else(|e| panic!("{e}"));
    let mut opts = RunOptions::new(&dir.join(format!("out-{name}")));
    opts.memory_budget = budget;
    opts.targets = targets.iter().map(|s| s.to_string()).collect();
    let t = Instant::now();
    let r = engine.run(&g, &opts).unwrap();
    for n in &r.nodes {
        let m = n.metrics.clone().unwrap_or_default();
        let keys = ["path", "rmse", "psnr_db", "bytes", "fit_seconds"];
        let figures: Vec<String> = keys.iter().filter_map(|k| m.get(*k).map(|v| format!("{k}={v:.6}"))).collect();
        println!(
            "  {:<10} {:<14} {:>8.2} s  {:?} {} {}",
            n.name,
            n.kind,
            n.seconds,
            n.status,
            figures.join(" "),
            n.error.clone().unwrap_or_default()
        );
    }
    println!("  total {:.2} s, peak RSS {}", t.elapsed().as_secs_f64(), gib(peak_rss()));
}

const UBO: &str = r#"Recipe(version: 2, nodes: {
    "load": LoadDfmf(path: "ubo2014.btf"),
    "fit": Factorize(btf: "load", method: Global(rank: Fixed(32)), colour: Yuv,
                     timing: (samples: 10000, images: 2, seed: 0)),
    "feat": BtfFeatures(btf: "fit.factorized"),
    "a": LoadImage(path: "feature.exr"),
    "b": LoadImage(path: "edited.exr"),
    "src": AnalogySource(feature: "a", appearance: "feat"),
    "map": Analogy(source: "src", target: "b"),
    "edit": ApplyMap(map: "map", btf: "fit.factorized"),
    "sphere": Render(btf: "edit", width: 256, height: 256, shape: Sphere, view: (theta_deg: 0.0, phi_deg: 0.0),
                     lights: [(direction: (theta_deg: 45.0, phi_deg: 135.0))]),
    "plane": Render(btf: "edit", width: 256, height: 256, shape: Plane, view: (theta_deg: 30.0, phi_deg: 0.0),
                    lights: [(direction: (theta_deg: 60.0, phi_deg: 200.0))]),
    "save": SaveBtf(btf: "edit", path: "edited.btf"),
}, outputs: ["sphere", "plane", "save"])"#;

/// In dependency order: each per-node child finds everything upstream in the cache.
const NODES: [&str; 11] = ["load", "fit", "feat", "a", "b", "src", "map", "edit", "sphere", "plane", "save"];

fn ubo(dir: &Path) {
    let exe = std::env::current_exe().unwrap();
    let d = dir.display().to_string();
    println!("whole recipe, no cache, --memory-budget 4GiB:");
    child(&exe, &["ubo-run", &d, ""]);
    let _ = std::fs::remove_dir_all(dir.join("cache"));
    println!("one process per node, its inputs decoded from the disk cache the previous ones filled:");
    for n in NODES {
        child(&exe, &["ubo-run", &d, n]);
    }
}

fn child(exe: &Path, args: &[&str]) {
    let st = Command::new(exe).args(args).status().unwrap();
    assert!(st.success(), "{args:?} failed");
}

fn ubo_run(dir: &Path, node: &str) {
    if node.is_empty() {
        run_recipe(dir, "ubo", UBO, 4 << 30, None, &[]);
    } else {
        run_recipe(dir, "ubo", UBO, 4 << 30, Some(&dir.join("cache")), &[node]);
    }
}

fn factorize_child(dir: &Path, file: &str, budget: u64) {
    let text = format!(
        r#"Recipe(version: 2, nodes: {{
    "load": LoadBtf(path: "{file}"),
    "fit": Factorize(btf: "load", method: Global(rank: Fixed(32)), timing: (samples: 0, images: 0, seed: 0)),
}}, outputs: ["fit"])"#
    );
    run_recipe(dir, &format!("fit-{budget}"), &text, budget, None, &[]);
}

fn bdif(dir: &Path, size: usize) {
    let exe = std::env::current_exe().unwrap();
    let file = format!("raw{size}.btf");
    let len = std::fs::metadata(dir.join(&file)).unwrap().len();
    let d = dir.display().to_string();
    println!("in-core (budget 16 GiB), file {}:", gib(len));
    let t = Instant::now();
    child(&exe, &["fit-child", &d, &file, &(16u64 << 30).to_string()]);
    let core = t.elapsed().as_secs_f64();
    // a quarter of the file: the in-core path does not fit, the streamed one must
    println!("streamed (budget {}):", gib(len / 4));
    let t = Instant::now();
    child(&exe, &["fit-child", &d, &file, &(len / 4).to_string()]);
    let streamed = t.elapsed().as_secs_f64();
    println!("streamed / in-core wall time: {:.2} ({streamed:.1} s / {core:.1} s)", streamed / core);
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = |i: usize| PathBuf::from(args.get(i).cloned().unwrap_or_else(|| "/tmp/meso-bench-source".into()));
    match args.get(1).map(String::as_str) {
        Some("gen-dfmf") => gen_dfmf(&dir(2)),
        Some("gen-bdif") => gen_bdif(&dir(2), args.get(3).and_then(|s| s.parse().ok()).unwrap_or(256)),
        Some("ubo") => ubo(&dir(2)),
        Some("ubo-run") => ubo_run(&dir(2), args.get(3).map(String::as_str).unwrap_or("")),
        Some("bdif") => bdif(&dir(2), args.get(3).and_then(|s| s.parse().ok()).unwrap_or(256)),
        Some("fit-child") => factorize_child(&dir(2), &args[3], args[4].parse().unwrap()),
        _ => eprintln!("usage: bench_source gen-dfmf|ubo|gen-bdif|bdif DIR [SIZE]"),
    }
}
