//! Benchmark of BTF analogies: one 256x256 analogy with a 12-D appearance
//! space (gravel as source feature and appearance, a swirl-warped gravel as
//! target), timing the precomputation (cached by the engine: node
//! `AnalogySource`) and the synthesis (what a watch-mode edit pays)
//! separately for both search methods, and the feature error of the result
//! against the target. The same guide pair and output size go through the
//! guided synthesis of the `texture-synthesis` crate (Embark) for the time
//! ratio; its error is printed too.
//!
//! Run: `cargo run --release -p meso-nodes --example bench_analogy [size] [threads] [coherence]`
//! (`coherence`: only the default search, for profiling).
//!
//! `bench_analogy scenarios [dir]` instead runs the editing scenarios on a
//! synthetic BTF with ground truth (painting: regions cloned; warping: a
//! swirl; transfer: the brick photograph as the new height field), prints
//! RMSE and PSNR of the analogy, the unedited BTF and plain nearest-neighbour
//! transfer against the truth (`Synth` of the edited height with the same
//! BRDF), and writes `dir/<scenario>.png` (default `target/analogy-scenarios`):
//! truth | analogy | 4x absolute difference, one view and light.

use meso_nodes::analogy::{
    apply_to_btf, apply_to_image, btf_features, height_features, nearest_neighbour_transfer, prepare_source,
    synthesize, AnalogyParams, BtfFeatureMethod, SearchMethod,
};
use meso_nodes::synth::{synthesize as render_btf, Brdf, SynthInputs, SynthParams};
use meso_nodes::{Btf, Image, Sampling};
use std::time::Instant;
use texture_synthesis as ts;

fn gravel(size: u32) -> Image {
    grey("gravel.png", size)
}

/// `examples/data/<name>` in grey, resized to `size` x `size` (values 0..1).
fn grey(name: &str, size: u32) -> Image {
    let path = format!("{}/../examples/data/{name}", env!("CARGO_MANIFEST_DIR"));
    let img = image::open(&path).unwrap_or_else(|e| panic!("{path}: {e}")).to_luma32f();
    let small = image::imageops::resize(&img, size, size, image::imageops::FilterType::Triangle);
    Image::from_data(size as usize, size as usize, 1, small.into_raw())
}

/// A swirl: rotation by an angle falling off with the distance from the centre.
fn swirl(a: &Image) -> Image {
    let (w, h) = (a.width(), a.height());
    let mut b = Image::zeros(w, h, 1);
    let (cx, cy, r) = (w as f32 / 2.0, h as f32 / 2.0, w as f32 * 0.4);
    for y in 0..h {
        for x in 0..w {
            let (dx, dy) = (x as f32 - cx, y as f32 - cy);
            let d = (dx * dx + dy * dy).sqrt();
            let t = (1.0 - d / r).max(0.0).powi(2) * 2.5;
            let (s, c) = t.sin_cos();
            let sx = (cx + c * dx - s * dy).round().clamp(0.0, w as f32 - 1.0) as usize;
            let sy = (cy + s * dx + c * dy).round().clamp(0.0, h as f32 - 1.0) as usize;
            b.set(x, y, 0, a.get(sx, sy, 0));
        }
    }
    b
}

fn rmse(a: &[f32], b: &[f32]) -> f64 {
    (a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
}

/// A grey image as an 8-bit RGB image of the crate's `image` version.
fn to_ts(img: &Image) -> ts::image::DynamicImage {
    let px: Vec<u8> = img.data().iter().flat_map(|v| [(v.clamp(0.0, 1.0) * 255.0).round() as u8; 3]).collect();
    let buf = ts::image::RgbImage::from_raw(img.width() as u32, img.height() as u32, px).unwrap();
    ts::image::DynamicImage::ImageRgb8(buf)
}

/// Guided synthesis by `texture-synthesis`: example A with guide A, target guide B.
/// Returns (seconds, grey output).
fn texture_synthesis_guided(a: &Image, b: &Image, threads: usize) -> (f64, Vec<f32>) {
    let t = Instant::now();
    let session = ts::Session::builder()
        .add_example(ts::Example::builder(to_ts(a)).with_guide(to_ts(a)))
        .load_target_guide(to_ts(b))
        .output_size(ts::Dims::new(b.width() as u32, b.height() as u32))
        .max_thread_count(threads)
        .seed(0)
        .build()
        .expect("texture-synthesis session");
    let out = session.run(None).into_image().to_luma8();
    let secs = t.elapsed().as_secs_f64();
    (secs, out.into_raw().iter().map(|&v| v as f32 / 255.0).collect())
}

const SCENE: usize = 64;
const DEPTH: f64 = 3.0;

/// The synthetic BTF of a height field (same BRDF as the scenario test).
fn render(h: &Image) -> Btf {
    let brdf = Brdf::Mix(vec![
        (1.0, Brdf::Lambertian { albedo: [0.55, 0.5, 0.45] }),
        (1.0, Brdf::Ward { specular: [0.08, 0.08, 0.08], alpha_x: 0.2, alpha_y: 0.2 }),
    ]);
    let mut p = SynthParams::new(h.width(), h.height(), brdf);
    p.depth = DEPTH;
    p.flat = false;
    let inputs = SynthInputs { height: h, tangents: None, albedo: None };
    render_btf(&inputs, &Sampling::rings(1, 50.0), &Sampling::rings(1, 50.0), &p).unwrap().btf
}

fn btf_rmse(a: &Btf, b: &Btf) -> f64 {
    rmse(a.data(), b.data())
}

fn psnr(err: f64, truth: &Btf) -> f64 {
    20.0 * (truth.data().iter().copied().fold(0.0f32, f32::max) as f64 / err).log10()
}

/// 8-bit quantisation, as a feature image saved by a paint program.
fn quantise(mut h: Image) -> Image {
    h.data_mut().iter_mut().for_each(|v| *v = (*v * 255.0).round() / 255.0);
    h
}

fn remap(h: &Image, f: impl Fn(usize, usize) -> (usize, usize)) -> Image {
    let mut out = Image::zeros(h.width(), h.height(), 1);
    for y in 0..h.height() {
        for x in 0..h.width() {
            let (sx, sy) = f(x, y);
            out.set(x, y, 0, h.get(sx, sy, 0));
        }
    }
    out
}

/// Painting: two regions cloned over others.
fn painted(h: &Image) -> Image {
    remap(h, |x, y| {
        if (6..26).contains(&x) && (34..58).contains(&y) {
            (x + 32, y - 30)
        } else if (40..58).contains(&x) && (40..56).contains(&y) {
            (x - 34, y - 36)
        } else {
            (x, y)
        }
    })
}

/// Side-by-side preview of one view and light: truth | result | 4 |truth - result|.
fn preview(truth: &Btf, result: &Btf, path: &std::path::Path) {
    let v = truth.views().nearest([0.0, 0.0, 1.0]);
    let l = truth.lights().nearest([0.766, 0.0, 0.643]);
    let (t, r) = (truth.image(v, l), result.image(v, l));
    let (w, h) = (t.width(), t.height());
    let peak = t.data().iter().copied().fold(1e-6f32, f32::max);
    let byte = |x: f32| (x / peak).clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0;
    let img = image::RgbImage::from_fn(3 * w as u32 + 8, h as u32, |x, y| {
        let (panel, x) = ((x as usize) / (w + 4), (x as usize) % (w + 4));
        if x >= w {
            return image::Rgb([255, 255, 255]);
        }
        let (tv, rv) = (t.pixel(x, y as usize), r.pixel(x, y as usize));
        let c = |ch: usize| {
            let v = match panel {
                0 => tv[ch],
                1 => rv[ch],
                _ => 4.0 * (tv[ch] - rv[ch]).abs(),
            };
            byte(v) as u8
        };
        image::Rgb([c(0), c(1), c(2)])
    });
    img.save(path).unwrap();
}

fn scenarios(dir: &std::path::Path) {
    std::fs::create_dir_all(dir).unwrap();
    let ha = quantise(gravel(SCENE as u32));
    let btf_a = render(&ha);
    let fa = height_features(&ha, DEPTH as f32).unwrap();
    let ap = btf_features(&btf_a, &BtfFeatureMethod::Pca { components: 16 }, 0).unwrap();
    let mut p = AnalogyParams::default();
    p.source.max_levels = 3;
    p.source.min_level_size = 8;
    let idx = prepare_source(&fa, &ap, &p.source).unwrap();
    let c = SCENE as f32 / 2.0;
    let swirl = remap(&ha, |x, y| {
        let (dx, dy) = (x as f32 - c, y as f32 - c);
        let t = (1.0 - (dx * dx + dy * dy).sqrt() / (0.45 * SCENE as f32)).max(0.0).powi(2) * 2.0;
        let (s, co) = t.sin_cos();
        let m = SCENE as f32 - 1.0;
        ((c + co * dx - s * dy).round().clamp(0.0, m) as usize, (c + s * dx + co * dy).round().clamp(0.0, m) as usize)
    });
    let cases =
        [("painting", painted(&ha)), ("warping", swirl), ("transfer", quantise(grey("brick.png", SCENE as u32)))];
    println!("editing scenarios, {SCENE}x{SCENE} synthetic BTF, truth = Synth of the edited height:");
    for (name, hb) in cases {
        let truth = render(&hb);
        let t = Instant::now();
        let map = synthesize(&idx, &height_features(&hb, DEPTH as f32).unwrap(), &p).unwrap();
        let secs = t.elapsed().as_secs_f64();
        let result = apply_to_btf(&map, &btf_a).unwrap();
        let nn = apply_to_btf(&nearest_neighbour_transfer(&ha, &hb, 0).unwrap(), &btf_a).unwrap();
        let (eu, er, en) = (btf_rmse(&btf_a, &truth), btf_rmse(&result, &truth), btf_rmse(&nn, &truth));
        println!(
            "  {name}: RMSE (PSNR) analogy {er:.4} ({:.2} dB), unedited {eu:.4} ({:.2} dB), \
             plain nearest-neighbour {en:.4} ({:.2} dB); synthesis {secs:.3} s",
            psnr(er, &truth),
            psnr(eu, &truth),
            psnr(en, &truth)
        );
        preview(&truth, &result, &dir.join(format!("{name}.png")));
    }
    println!("previews (truth | analogy | 4x difference) in {}", dir.display());
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("scenarios") {
        let default = concat!(env!("CARGO_MANIFEST_DIR"), "/../target/analogy-scenarios");
        scenarios(std::path::Path::new(args.get(2).map(String::as_str).unwrap_or(default)));
        return;
    }
    let size: u32 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(256);
    let threads: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2);
    rayon::ThreadPoolBuilder::new().num_threads(threads).build_global().unwrap();
    let a = gravel(size);
    let b = swirl(&a);
    println!("analogy benchmark: {size}x{size} source and target, {threads} threads");
    let only = args.get(3).map(String::as_str) == Some("coherence");
    let methods: &[SearchMethod] =
        if only { &[SearchMethod::Coherence] } else { &[SearchMethod::Coherence, SearchMethod::PatchMatch] };
    let mut coherence_secs = f64::NAN;
    for &method in methods {
        let p = AnalogyParams { method, ..AnalogyParams::default() };
        let t = Instant::now();
        let idx = prepare_source(&a, &a, &p.source).unwrap();
        let prep = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let map = synthesize(&idx, &b, &p).unwrap();
        let syn = t.elapsed().as_secs_f64();
        if method == SearchMethod::Coherence {
            coherence_secs = syn;
        }
        let got = apply_to_image(&map, &a).unwrap();
        println!(
            "{method:?}: appearance space {} channels, {} levels; prepare (cached) {prep:.3} s, \
             synthesize (per edit) {syn:.3} s, feature rmse {:.4}",
            idx.appearance().channels(),
            idx.levels(),
            rmse(got.data(), b.data())
        );
    }
    if only {
        return;
    }
    let t = Instant::now();
    let nn = nearest_neighbour_transfer(&a, &b, 1).unwrap();
    let got = apply_to_image(&nn, &a).unwrap();
    println!(
        "plain nearest-neighbour transfer (3x3, single level): {:.3} s, feature rmse {:.4}",
        t.elapsed().as_secs_f64(),
        rmse(got.data(), b.data())
    );
    let (ts_secs, ts_out) = texture_synthesis_guided(&a, &b, threads);
    println!(
        "texture-synthesis 0.8 guided synthesis (same guides and size, {threads} threads): {ts_secs:.3} s, \
         feature rmse {:.4}",
        rmse(&ts_out, b.data())
    );
    println!("ratio Coherence synthesis / texture-synthesis: {:.3}", coherence_secs / ts_secs);
}
