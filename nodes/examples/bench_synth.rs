//! Benchmark of the synthetic BTF renderer and the preview renderer: a
//! 128x128 texel, 81x81 direction (Bonn) RGB BTF from the shipped gravel
//! photograph used as a height map, then a 256x256 sphere preview.
//!
//! Run: `cargo run --release -p meso-nodes --example bench_synth [-- <width> <depth>]`
//! (default width 128, depth 4 texel widths). Writes `synth_sphere.png` and
//! `synth_plane.png` (tone-mapped previews) to the system temp directory.

use meso_nodes::render::{render, Light, RenderParams, Shape};
use meso_nodes::synth::{synthesize, Brdf, SynthInputs, SynthParams};
use meso_nodes::{Direction, Image, Sampling};
use std::path::Path;
use std::time::Instant;

fn load_gray(path: &Path) -> Image {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_luma16();
    let (w, h) = img.dimensions();
    // The 8-bit grey code value, scaled to [0, 1], is the height proxy.
    let data = img.pixels().map(|p| p.0[0] as f32 / 65535.0).collect();
    Image::from_data(w as usize, h as usize, 1, data).with_names(["h"])
}

fn save_png(img: &Image, path: &Path) {
    let (w, h) = (img.width() as u32, img.height() as u32);
    let max = img.data().iter().copied().fold(0.0f32, f32::max).max(1e-6);
    let buf = image::RgbImage::from_fn(w, h, |x, y| {
        let p = img.pixel(x as usize, y as usize);
        image::Rgb([0, 1, 2].map(|c| ((p[c] / max).clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8))
    });
    buf.save(path).unwrap();
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let size: usize = args.get(1).map_or(128, |s| s.parse().expect("width"));
    let depth: f64 = args.get(2).map_or(4.0, |s| s.parse().expect("depth"));
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/data/gravel.png");
    let height = load_gray(&data);
    let brdf = Brdf::Mix(vec![
        (1.0, Brdf::Lambertian { albedo: [0.55, 0.5, 0.45] }),
        (1.0, Brdf::Ward { specular: [0.08, 0.08, 0.08], alpha_x: 0.15, alpha_y: 0.3 }),
    ]);
    let mut p = SynthParams::new(size, size, brdf);
    p.depth = depth;
    p.flat = false;
    let (views, lights) = (Sampling::bonn81(), Sampling::bonn81());
    let inputs = SynthInputs { height: &height, tangents: None, albedo: None };
    println!("threads: {}", rayon::current_num_threads());
    let t = Instant::now();
    let out = synthesize(&inputs, &views, &lights, &p).expect("synthesis");
    let secs = t.elapsed().as_secs_f64();
    println!(
        "synth: {size}x{size} texels x {}x{} directions x 3 channels, depth {depth}: {secs:.2} s ({:.1} Msamples/s)",
        views.len(),
        lights.len(),
        out.btf.data().len() as f64 / secs / 1e6
    );
    let shadowed = out.btf.data().iter().filter(|&&x| x == 0.0).count() as f64 / out.btf.data().len() as f64;
    println!("zero samples (shadow, masking, below horizon): {:.1}%", 100.0 * shadowed);

    let lights = vec![Light { direction: Direction::new(50.0, 200.0), intensity: 1.0 }];
    let sphere = RenderParams::new(256, 256, Shape::Sphere, Direction::new(90.0, 270.0), lights.clone());
    let t = Instant::now();
    let img = render(&out.btf, &sphere).expect("render");
    println!("render: 256x256 sphere: {:.3} s", t.elapsed().as_secs_f64());
    let cost = meso_nodes::render::reconstruction_cost(&out.btf, &sphere, 3).expect("cost");
    println!("reconstruction cost (dense, sphere 256x256): {cost:.4} s");
    let dir = std::env::temp_dir();
    save_png(&img, &dir.join("synth_sphere.png"));
    let mut plane = RenderParams::new(256, 256, Shape::Plane, Direction::new(45.0, 270.0), lights);
    plane.texels_per_pixel = 1.0;
    save_png(&render(&out.btf, &plane).expect("render"), &dir.join("synth_plane.png"));
    save_png(&out.btf.image(0, 0), &dir.join("synth_v0_l0.png"));
    save_png(&out.btf.image(0, 66), &dir.join("synth_v0_l66.png"));
    println!("previews in {}", dir.display());
}
