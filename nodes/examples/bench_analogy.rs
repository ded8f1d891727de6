//! Benchmark of BTF analogies: one 256x256 analogy with a 12-D appearance
//! space (gravel as source feature and appearance, a swirl-warped gravel as
//! target), timing the precomputation (cached by the engine: node
//! `AnalogySource`) and the synthesis (what a watch-mode edit pays)
//! separately for both search methods, and the feature error of the result
//! against the target. The same guide pair and output size go through the
//! guided synthesis of the `texture-synthesis` crate (Embark) for the time
//! ratio; its error is printed too.
//!
//! Run: `cargo run --release -p meso-nodes --example bench_analogy [size] [threads]`

use meso_nodes::analogy::{
    apply_to_image, nearest_neighbour_transfer, prepare_source, synthesize, AnalogyParams, SearchMethod,
};
use meso_nodes::Image;
use std::time::Instant;
use texture_synthesis as ts;

fn gravel(size: u32) -> Image {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/data/gravel.png");
    let img = image::open(path).expect("examples/data/gravel.png").to_luma32f();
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

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let size: u32 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(256);
    let threads: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2);
    rayon::ThreadPoolBuilder::new().num_threads(threads).build_global().unwrap();
    let a = gravel(size);
    let b = swirl(&a);
    println!("analogy benchmark: {size}x{size} source and target, {threads} threads");
    let mut coherence_secs = f64::NAN;
    for method in [SearchMethod::Coherence, SearchMethod::PatchMatch] {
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
