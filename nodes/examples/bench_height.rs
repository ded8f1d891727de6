//! Benchmark of the height pipeline: photometric stereo plus integration on a
//! 256 x 256 texel, 81-light top view, and occlusion SH with 500 directions.
//! Run: `cargo run --release -p meso-nodes --example bench_height`.
//! The BTF is a smooth synthetic surface shaded as Lambertian (no shadows),
//! which is enough to time the kernels; accuracy is the tests' business.

use std::time::Instant;

use meso_nodes::btf::{Direction, Sampling, DEFAULT_MEMORY_BUDGET};
use meso_nodes::height::{
    derived_features, integrate, occlusion_sh, photometric_stereo, HeightParams, Integration, OcclusionSpec,
};
use meso_nodes::Btf;

fn main() {
    let (w, h) = (256, 256);
    let z: Vec<f64> = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f64, (i / w) as f64);
            3.0 * ((x * 0.11).sin() * (y * 0.07 + 0.5).cos() + 0.5 * (x * 0.05 - y * 0.09).sin())
        })
        .collect();
    let lights = Sampling::bonn81();
    let views = Sampling::custom("top", vec![Direction::new(0.0, 0.0)]);
    let mut btf = Btf::zeros(w, h, 3, views, lights.clone(), DEFAULT_MEMORY_BUDGET).expect("allocate");
    for y in 0..h {
        for x in 0..w {
            let g = |a: usize, b: usize| z[b.min(h - 1) * w + a.min(w - 1)];
            let p = (g(x + 1, y) - g(x.saturating_sub(1), y)) / 2.0;
            let q = (g(x, y + 1) - g(x, y.saturating_sub(1))) / 2.0;
            let m = (1.0 + p * p + q * q).sqrt();
            let n = [-p / m, -q / m, 1.0 / m];
            for l in 0..lights.len() {
                let d = lights.vector(l);
                let cos = (n[0] * d[0] + n[1] * d[1] + n[2] * d[2]).max(0.0);
                for (c, a) in [0.5, 0.6, 0.4].iter().enumerate() {
                    btf.set(c, x, y, 0, l, (a * cos) as f32);
                }
            }
        }
    }
    let threads = rayon::current_num_threads();
    println!("bench_height: {w}x{h} texels, {} lights, 3 channels, {threads} rayon threads", lights.len());
    let params = HeightParams::default();
    for method in [Integration::Poisson, Integration::FrankotChellappa] {
        let mut best = (f64::INFINITY, f64::INFINITY);
        for _ in 0..3 {
            let t0 = Instant::now();
            let ps = photometric_stereo(&btf, &params).expect("photometric stereo");
            let t1 = Instant::now();
            let (gx, gy) = ps.gradients(params.max_slope);
            let r = integrate(&gx, &gy, w, h, method);
            let t2 = Instant::now();
            assert!(r.height.iter().all(|v| v.is_finite()));
            best.0 = best.0.min((t1 - t0).as_secs_f64());
            best.1 = best.1.min((t2 - t1).as_secs_f64());
        }
        println!(
            "photometric stereo {:.1} ms + {method:?} integration {:.1} ms = {:.1} ms (best of 3)",
            1e3 * best.0,
            1e3 * best.1,
            1e3 * (best.0 + best.1)
        );
    }
    for (az, el, order) in [(25, 20, 4), (25, 20, 5), (50, 10, 5)] {
        let spec = OcclusionSpec { azimuths: az, elevations: el, radius: 32.0, step: 0.5, order, periodic: false };
        let t0 = Instant::now();
        let (c, mean) = occlusion_sh(&z, w, h, &spec);
        let dt = t0.elapsed().as_secs_f64();
        assert!(c.iter().all(|v| v.is_finite()));
        println!(
            "occlusion SH order {order}: {az} azimuths x {el} elevations = {} directions, radius 32: {:.1} ms, mean visibility {mean:.3}",
            az * el,
            1e3 * dt
        );
    }
    let t0 = Instant::now();
    let (img, _) = derived_features(&z, w, h, &params).expect("features");
    println!(
        "derived features (mesh normals + occlusion, {} channels): {:.1} ms",
        img.channels(),
        1e3 * t0.elapsed().as_secs_f64()
    );
}
