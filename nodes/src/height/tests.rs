//! Ground-truth tests of the height pipeline: BTFs rendered from known height
//! fields by a small test renderer (Lambertian or Blinn-Phong shading of the
//! true normals, cast shadows by ray marching), then recovered.

use super::*;
use crate::btf::{Direction, Sampling, DEFAULT_MEMORY_BUDGET};
use crate::rng::Rng;
use crate::synth::{synthesize, Brdf, SynthInputs, SynthParams};

/// Shading model of the test renderer, in the BTF convention (BRDF x cos):
/// `I = (albedo + ks (n.h)^shininess) max(0, n.l)` for a texel lit by `l`;
/// a shadowed sample (cast or attached) reads `ambient x albedo`, a stand-in
/// for interreflected light.
#[derive(Clone, Copy, Debug)]
enum Shading {
    Lambert,
    BlinnPhong { ks: f64, shininess: f64 },
}

struct Truth {
    btf: Btf,
    normals: Vec<[f64; 3]>,
    /// Lights (of the top view) under which each texel is lit (n.l > 0 and no cast shadow).
    lit: Vec<usize>,
}

/// Central-difference normals (one-sided at the borders): the "true" normals
/// the renderer shades with, in the surface frame (+y up the image, so
/// `n ~ (-dz/du, +dz/dv, 1)` with v the row).
fn true_normals(z: &[f64], w: usize, h: usize) -> Vec<[f64; 3]> {
    let at = |x: usize, y: usize| z[y * w + x];
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let (xa, xb) = (x.saturating_sub(1), (x + 1).min(w - 1));
            let (ya, yb) = (y.saturating_sub(1), (y + 1).min(h - 1));
            let p = if xb > xa { (at(xb, y) - at(xa, y)) / (xb - xa) as f64 } else { 0.0 };
            let q = if yb > ya { (at(x, yb) - at(x, ya)) / (yb - ya) as f64 } else { 0.0 };
            let m = (1.0 + p * p + q * q).sqrt();
            [-p / m, q / m, 1.0 / m]
        })
        .collect()
}

fn bilinear(z: &[f64], w: usize, h: usize, x: f64, y: f64) -> Option<f64> {
    if x < 0.0 || y < 0.0 || x > (w - 1) as f64 || y > (h - 1) as f64 {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let a = z[y0 * w + x0] * (1.0 - fx) + z[y0 * w + x1] * fx;
    let b = z[y1 * w + x0] * (1.0 - fx) + z[y1 * w + x1] * fx;
    Some(a * (1.0 - fy) + b * fy)
}

/// Cast shadow by marching from the texel towards the light in quarter-texel steps.
fn in_cast_shadow(z: &[f64], w: usize, h: usize, zmax: f64, x: usize, y: usize, l: [f64; 3]) -> bool {
    let horiz = (l[0] * l[0] + l[1] * l[1]).sqrt();
    if horiz < 1e-12 {
        return false;
    }
    // Surface +y is up the image: a grid step of -1 row.
    let (dx, dy, rise) = (l[0] / horiz, -l[1] / horiz, l[2] / horiz);
    let z0 = z[y * w + x];
    let mut t = 0.25;
    loop {
        let ray = z0 + rise * t;
        if ray > zmax {
            return false;
        }
        match bilinear(z, w, h, x as f64 + t * dx, y as f64 + t * dy) {
            None => return false,
            Some(s) if s > ray + 1e-9 => return true,
            _ => {}
        }
        t += 0.25;
    }
}

/// Renders the top view (theta 0) of a height field under `lights`; albedo per texel and channel.
fn render(z: &[f64], w: usize, h: usize, albedo: &[[f64; 3]], shading: Shading, lights: &Sampling) -> Truth {
    render_ambient(z, w, h, albedo, shading, lights, 0.0)
}

fn render_ambient(
    z: &[f64],
    w: usize,
    h: usize,
    albedo: &[[f64; 3]],
    shading: Shading,
    lights: &Sampling,
    ambient: f64,
) -> Truth {
    let normals = true_normals(z, w, h);
    let zmax = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let views = Sampling::custom("top", vec![Direction::new(0.0, 0.0)]);
    let nl = lights.len();
    let mut btf = Btf::zeros(w, h, 3, views, lights.clone(), DEFAULT_MEMORY_BUDGET).unwrap();
    let mut lit = vec![0usize; w * h];
    for y in 0..h {
        for x in 0..w {
            let j = y * w + x;
            let n = normals[j];
            for l in 0..nl {
                let d = lights.vector(l);
                let cos = n[0] * d[0] + n[1] * d[1] + n[2] * d[2];
                if cos <= 0.0 || in_cast_shadow(z, w, h, zmax, x, y, d) {
                    for c in 0..3 {
                        btf.set(c, x, y, 0, l, (ambient * albedo[j][c]) as f32);
                    }
                    continue;
                }
                lit[j] += 1;
                let spec = match shading {
                    Shading::Lambert => 0.0,
                    Shading::BlinnPhong { ks, shininess } => {
                        let hv = [d[0], d[1], d[2] + 1.0];
                        let hn = (hv[0] * hv[0] + hv[1] * hv[1] + hv[2] * hv[2]).sqrt();
                        let nh = (n[0] * hv[0] + n[1] * hv[1] + n[2] * hv[2]) / hn;
                        ks * nh.max(0.0).powf(shininess)
                    }
                };
                for c in 0..3 {
                    btf.set(c, x, y, 0, l, ((albedo[j][c] + spec) * cos) as f32);
                }
            }
        }
    }
    Truth { btf, normals, lit }
}

fn random_albedo(n: usize, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = Rng::new(seed);
    (0..n)
        .map(|_| {
            let a = 0.35 + 0.3 * rng.f64();
            [a * 0.9, a, a * 0.8]
        })
        .collect()
}

/// Angle between two directions, via atan2 (accurate near zero, unlike acos).
fn angle_deg(a: [f64; 3], b: [f32; 3]) -> f64 {
    let b = [b[0] as f64, b[1] as f64, b[2] as f64];
    let d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let c = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt().atan2(d).to_degrees()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// RMS of (a - b) after removing the least-squares plane of the difference.
fn rms_after_plane(a: &[f64], b: &[f64], w: usize, h: usize) -> f64 {
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    let mut r = nalgebra::Vector3::<f64>::zeros();
    for i in 0..w * h {
        let v = nalgebra::Vector3::new(1.0, (i % w) as f64, (i / w) as f64);
        m += v * v.transpose();
        r += v * (a[i] - b[i]);
    }
    let c = m.cholesky().unwrap().solve(&r);
    let s: f64 = (0..w * h)
        .map(|i| {
            let plane = c[0] + c[1] * (i % w) as f64 + c[2] * (i / w) as f64;
            (a[i] - b[i] - plane).powi(2)
        })
        .sum();
    (s / (w * h) as f64).sqrt()
}

fn range(z: &[f64]) -> f64 {
    z.iter().cloned().fold(f64::NEG_INFINITY, f64::max) - z.iter().cloned().fold(f64::INFINITY, f64::min)
}

/// The shipped gravel photograph, box-downsampled by `factor`, as heights in
/// [0, depth] texel widths.
fn gravel(factor: usize, depth: f64) -> (Vec<f64>, usize, usize) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/data/gravel.png");
    let img = image::open(path).expect("examples/data/gravel.png").to_luma8();
    let (w0, h0) = (img.width() as usize, img.height() as usize);
    let (w, h) = (w0 / factor, h0 / factor);
    let mut z = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for dy in 0..factor {
                for dx in 0..factor {
                    s += img.get_pixel((x * factor + dx) as u32, (y * factor + dy) as u32)[0] as f64;
                }
            }
            z[y * w + x] = s / (factor * factor) as f64 / 255.0 * depth;
        }
    }
    (z, w, h)
}

fn heights_of(f: &HeightFeatures) -> Vec<f64> {
    f.features.channel(0).data().iter().map(|&v| v as f64).collect()
}

fn assert_all_finite(f: &HeightFeatures) {
    assert_eq!(f.features.find_non_finite(), None);
    assert_eq!(f.photometric.find_non_finite(), None);
    assert!(f.metrics.0.values().all(|v| v.is_finite()), "{:?}", f.metrics);
}

/// The shipped gravel photograph as a one-channel image in [0, 1].
fn gravel_image() -> Image {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/data/gravel.png");
    let img = image::open(path).expect("examples/data/gravel.png").to_luma8();
    let data = img.pixels().map(|p| p[0] as f32 / 255.0).collect();
    Image::from_data(img.width() as usize, img.height() as usize, 1, data)
}

/// Ground truth from `synth`: gravel resampled to 128 x 128 texels, 6 texel
/// widths deep (about 5 mm of relief at 0.8 mm per texel over a 10 cm
/// sample), an albedo map varying in [0.5, 0.9], Bonn 81 lights, top view,
/// exact shadows. Returns (median normal error in degrees over texels lit in
/// most images, RMS height error after removing the best-fit plane / range)
/// for each integrator asked for.
fn synth_gravel_case(brdf: Brdf, label: &str, methods: &[Integration]) -> Vec<(f64, f64)> {
    let hmap = gravel_image();
    let mut rng = Rng::new(29);
    let alb: Vec<f32> = (0..hmap.width() * hmap.height())
        .flat_map(|_| {
            let a = 0.5 + 0.4 * rng.f64();
            [a * 0.9, a, a * 0.8].map(|v| v as f32)
        })
        .collect();
    let alb = Image::from_data(hmap.width(), hmap.height(), 3, alb);
    let mut sp = SynthParams::new(128, 128, brdf);
    sp.depth = 6.0;
    sp.flat = false;
    let views = Sampling::custom("top", vec![Direction::new(0.0, 0.0)]);
    let inputs = SynthInputs { height: &hmap, tangents: None, albedo: Some(&alb) };
    let out = synthesize(&inputs, &views, &Sampling::bonn81(), &sp).unwrap();
    let (w, h) = (out.btf.width(), out.btf.height());
    let z: Vec<f64> = out.truth.height.data().iter().map(|&v| v as f64).collect();
    let normals: Vec<[f64; 3]> =
        out.truth.normals.data().chunks(3).map(|n| [n[0] as f64, n[1] as f64, n[2] as f64]).collect();
    // Lit: the top-view sample is positive (synth has no inter-reflections).
    let nl = out.btf.lights().len();
    let lit: Vec<usize> = (0..w * h).map(|j| out.btf.reflectance(1, j).iter().filter(|&&v| v > 0.0).count()).collect();
    methods
        .iter()
        .map(|&method| {
            let p = HeightParams { sh_order: 0, integration: method, ..HeightParams::default() };
            let f = height_features(&out.btf, &p).unwrap();
            assert_all_finite(&f);
            let errors: Vec<f64> = (0..w * h)
                .filter(|&j| 2 * lit[j] > nl)
                .map(|j| {
                    let px = f.photometric.pixel(j % w, j / w);
                    angle_deg(normals[j], [px[0], px[1], px[2]])
                })
                .collect();
            let med = median(errors.clone());
            let herr = rms_after_plane(&heights_of(&f), &z, w, h) / range(&z);
            eprintln!(
                "synth gravel {label}, {method:?}: {} of {} texels lit in most images, median normal error {med:.3} deg, \
                 height RMS error after plane {:.3}% of range {:.2}, curl_rms {:.4}, used_mean {:.1}",
                errors.len(),
                w * h,
                100.0 * herr,
                range(&z),
                f.metrics.get("curl_rms").unwrap(),
                f.metrics.get("used_mean").unwrap(),
            );
            (med, herr)
        })
        .collect()
}

#[test]
fn synth_gravel_lambertian_is_recovered_within_3_degrees_and_5_percent() {
    let brdf = Brdf::Lambertian { albedo: [1.0; 3] };
    let r = synth_gravel_case(brdf, "lambertian", &[Integration::CentralPeriodic, Integration::Central]);
    for (med, herr) in r {
        assert!(med <= 3.0, "median normal error {med} deg");
        assert!(herr <= 0.05, "height error {herr}");
    }
}

#[test]
fn synth_gravel_mildly_glossy_is_recovered_within_3_degrees_and_5_percent() {
    // Diffuse albedo map plus a Blinn-Phong lobe: specular 0.05, exponent 30
    // (peak about 0.24 in BTF units against a diffuse 0.5-0.9).
    let brdf = Brdf::Mix(vec![
        (1.0, Brdf::Lambertian { albedo: [1.0; 3] }),
        (1.0, Brdf::BlinnPhong { specular: [0.05; 3], exponent: 30.0 }),
    ]);
    let r = synth_gravel_case(brdf, "blinn-phong", &[Integration::CentralPeriodic, Integration::Central]);
    for (med, herr) in r {
        assert!(med <= 3.0, "median normal error {med} deg");
        assert!(herr <= 0.05, "height error {herr}");
    }
}

/// The same gravel through the test renderer of this file (free borders,
/// one-sided border normals, 2% ambient light in shadows).
fn gravel_case(shading: Shading, label: &str) -> (f64, f64) {
    let (z, w, h) = gravel(4, 6.0);
    let albedo = random_albedo(w * h, 11);
    let truth = render_ambient(&z, w, h, &albedo, shading, &Sampling::bonn81(), 0.02);
    let p = HeightParams { sh_order: 0, ..HeightParams::default() };
    let f = height_features(&truth.btf, &p).unwrap();
    assert_all_finite(&f);
    let nl = truth.btf.lights().len();
    let errors: Vec<f64> = (0..w * h)
        .filter(|&j| 2 * truth.lit[j] > nl)
        .map(|j| {
            let px = f.photometric.pixel(j % w, j / w);
            angle_deg(truth.normals[j], [px[0], px[1], px[2]])
        })
        .collect();
    let med = median(errors.clone());
    let herr = rms_after_plane(&heights_of(&f), &z, w, h) / range(&z);
    eprintln!(
        "test-renderer gravel {label}: {} of {} texels lit in most images, median normal error {med:.3} deg, \
         height RMS error after plane {:.3}% of range {:.2}",
        errors.len(),
        w * h,
        100.0 * herr,
        range(&z),
    );
    (med, herr)
}

#[test]
fn test_renderer_gravel_with_ambient_is_recovered_for_both_brdfs() {
    for (shading, label) in
        [(Shading::Lambert, "lambertian"), (Shading::BlinnPhong { ks: 0.25, shininess: 30.0 }, "blinn-phong")]
    {
        let (med, herr) = gravel_case(shading, label);
        assert!(med <= 3.0, "{label}: median normal error {med} deg");
        assert!(herr <= 0.05, "{label}: height error {herr}");
    }
}

/// A smooth bumpy surface with a known answer, small and fast.
fn bumps(w: usize, h: usize, amp: f64) -> Vec<f64> {
    (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f64, (i / w) as f64);
            amp * ((x * 0.31).sin() * (y * 0.23 + 0.5).cos() + 0.5 * (x * 0.11 - y * 0.17).sin())
        })
        .collect()
}

#[test]
fn lambertian_normals_without_shadows_are_exact() {
    // Gentle slopes and lights up to 45 degrees: no texel is shadowed, so
    // every sample is an exact Lambertian equation and the fit recovers the
    // true normal to float precision.
    let (w, h) = (24, 20);
    let z = bumps(w, h, 0.6);
    let albedo = random_albedo(w * h, 3);
    let lights = Sampling::rings(3, 45.0);
    let truth = render(&z, w, h, &albedo, Shading::Lambert, &lights);
    assert!(truth.lit.iter().all(|&c| c == lights.len()), "test surface is shadow-free");
    let p = HeightParams { drop_dark: 0.0, drop_bright: 0.0, ..HeightParams::default() };
    let ps = photometric_stereo(&truth.btf, &p).unwrap();
    for j in 0..w * h {
        let e = angle_deg(truth.normals[j], ps.normals[j]);
        assert!(e < 0.01, "texel {j}: {e} deg");
        for c in 0..3 {
            assert!((ps.albedo[j * 3 + c] as f64 - albedo[j][c]).abs() < 1e-4, "albedo {j} {c}");
        }
        assert_eq!(ps.used[j] as usize, lights.len());
    }
}

#[test]
fn shadows_are_left_out_of_the_fit() {
    // Steep bumps under Bonn 81 lights: many samples are in cast or attached
    // shadow, where 5% ambient light remains. With the robust fit, texels lit in most images keep a small error;
    // a plain least-squares fit over all samples (no trimming, no refits) is far worse.
    let (w, h) = (32, 32);
    let z = bumps(w, h, 4.0);
    let albedo = random_albedo(w * h, 5);
    let truth = render_ambient(&z, w, h, &albedo, Shading::Lambert, &Sampling::bonn81(), 0.05);
    let lit_most: Vec<usize> = (0..w * h).filter(|&j| 2 * truth.lit[j] > 81).collect();
    assert!(lit_most.len() > w * h / 2);
    let robust = photometric_stereo(&truth.btf, &HeightParams::default()).unwrap();
    // No trimming and no refits: a least-squares fit over every positive sample, ambient ones included.
    let plain = HeightParams {
        drop_dark: 0.0,
        drop_bright: 0.0,
        shadow_ratio: 0.0,
        refine_iterations: 0,
        ..HeightParams::default()
    };
    let naive = photometric_stereo(&truth.btf, &plain).unwrap();
    let med = |m: &NormalMap| median(lit_most.iter().map(|&j| angle_deg(truth.normals[j], m.normals[j])).collect());
    let (mr, mn) = (med(&robust), med(&naive));
    eprintln!("shadows with ambient: robust median {mr:.3} deg, plain least squares {mn:.3} deg");
    assert!(mr < 0.5, "robust median {mr}");
    assert!(3.0 * mr < mn, "robust {mr} vs naive {mn}");
    assert!(robust.used.iter().zip(&truth.lit).all(|(&u, &l)| u as usize <= 81 && (l < 3 || u > 0)));
}

#[test]
fn integration_of_recovered_normals_tracks_the_true_height() {
    let (w, h) = (32, 28);
    let z = bumps(w, h, 1.5);
    let albedo = random_albedo(w * h, 7);
    let truth = render(&z, w, h, &albedo, Shading::Lambert, &Sampling::bonn81());
    for method in [Integration::Central, Integration::Poisson, Integration::FrankotChellappa] {
        let p = HeightParams { integration: method, sh_order: 2, ..HeightParams::default() };
        let f = height_features(&truth.btf, &p).unwrap();
        assert_all_finite(&f);
        let herr = rms_after_plane(&heights_of(&f), &z, w, h) / range(&z);
        // Central and Poisson: only discretisation error of the normals.
        // Frankot-Chellappa assumes a periodic tile, which this one is not.
        let bound = if method == Integration::FrankotChellappa { 0.15 } else { 0.02 };
        eprintln!("bumps {method:?}: height error {:.3}%", 100.0 * herr);
        assert!(herr < bound, "{method:?}: {herr}");
        assert_eq!(f.features.names()[..4], ["height", "nx", "ny", "nz"]);
        assert_eq!(f.features.channels(), 4 + 4);
    }
}

#[test]
fn grazing_lights_only_still_give_usable_normals() {
    let lights: Vec<Direction> =
        (0..24).map(|k| Direction::new(if k % 2 == 0 { 80.0 } else { 85.0 }, k as f64 * 15.0)).collect();
    let lights = Sampling::custom("grazing", lights);
    let (w, h) = (20, 20);
    // A flat surface: every grazing sample is lit and exact.
    let flat = vec![0.0; w * h];
    let albedo = random_albedo(w * h, 9);
    let truth = render(&flat, w, h, &albedo, Shading::Lambert, &lights);
    let f = height_features(&truth.btf, &HeightParams::default()).unwrap();
    assert_all_finite(&f);
    for j in 0..w * h {
        let px = f.photometric.pixel(j % w, j / w);
        assert!(angle_deg([0.0, 0.0, 1.0], [px[0], px[1], px[2]]) < 0.01);
    }
    // Gentle bumps: shadows are everywhere at 5-10 degrees elevation, but
    // normals stay finite, unit length, and mostly right.
    let z = bumps(w, h, 0.3);
    let truth = render(&z, w, h, &albedo, Shading::Lambert, &lights);
    let f = height_features(&truth.btf, &HeightParams::default()).unwrap();
    assert_all_finite(&f);
    let ps = photometric_stereo(&truth.btf, &HeightParams::default()).unwrap();
    let errs: Vec<f64> = (0..w * h).map(|j| angle_deg(truth.normals[j], ps.normals[j])).collect();
    for n in &ps.normals {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((len - 1.0).abs() < 1e-5);
    }
    let med = median(errs);
    eprintln!("grazing lights: median normal error {med:.3} deg");
    assert!(med < 3.0, "grazing median {med}");
}

#[test]
fn texels_shadowed_in_every_image_are_flagged_and_finite() {
    // A deep, narrow well: its bottom never sees a Bonn light (theta <= 75).
    let (w, h) = (21, 21);
    let mut z = vec![0.0; w * h];
    for y in 8..13 {
        for x in 8..13 {
            z[y * w + x] = -200.0;
        }
    }
    let albedo = random_albedo(w * h, 13);
    // Bonn lights without the zenith one (which reaches any well's bottom).
    let lights = Sampling::custom("bonn80", Sampling::bonn81().directions()[1..].to_vec());
    let truth = render(&z, w, h, &albedo, Shading::Lambert, &lights);
    let dark: Vec<usize> = (0..w * h).filter(|&j| truth.lit[j] == 0).collect();
    assert!(dark.len() >= 9, "{}", dark.len());
    let f = height_features(&truth.btf, &HeightParams::default()).unwrap();
    assert_all_finite(&f);
    let used = f.photometric.channel_index("used").unwrap();
    for &j in &dark {
        let px = f.photometric.pixel(j % w, j / w);
        assert_eq!(px[used], 0.0);
        assert_eq!(&px[..3], &[0.0, 0.0, 1.0]);
    }
    assert!(f.metrics.get("texels_unreliable").unwrap() >= dark.len() as f64);
}

#[test]
fn a_flat_surface_gives_a_flat_height_and_an_open_sky() {
    let (w, h) = (16, 12);
    let z = vec![2.0; w * h];
    let albedo = vec![[0.5, 0.4, 0.3]; w * h];
    let truth = render(&z, w, h, &albedo, Shading::Lambert, &Sampling::bonn81());
    let f = height_features(&truth.btf, &HeightParams::default()).unwrap();
    assert_all_finite(&f);
    let (lo, hi) = f.features.channel(0).range();
    assert!(hi - lo < 1e-5, "{lo} {hi}");
    let occ0 = f.features.channel_index("occ_sh0").unwrap();
    for y in 0..h {
        for x in 0..w {
            let px = f.features.pixel(x, y);
            assert!((px[3] - 1.0).abs() < 1e-6);
            assert!((px[occ0] as f64 - std::f64::consts::PI.sqrt()).abs() < 1e-4);
            let ps = f.photometric.pixel(x, y);
            assert!((ps[3] - 0.5).abs() < 1e-5 && (ps[4] - 0.4).abs() < 1e-5 && (ps[5] - 0.3).abs() < 1e-5);
        }
    }
    assert_eq!(f.metrics.get("occlusion_mean_visibility"), Some(1.0));
}

#[test]
fn a_huge_step_stays_finite_and_keeps_its_sign() {
    let (w, h) = (24, 16);
    let z: Vec<f64> = (0..w * h).map(|i| if i % w >= w / 2 { 500.0 } else { 0.0 }).collect();
    let albedo = random_albedo(w * h, 17);
    let truth = render(&z, w, h, &albedo, Shading::Lambert, &Sampling::bonn81());
    for method in [Integration::Central, Integration::Poisson, Integration::FrankotChellappa] {
        let p = HeightParams { integration: method, ..HeightParams::default() };
        let f = height_features(&truth.btf, &p).unwrap();
        assert_all_finite(&f);
        let zr = heights_of(&f);
        let side = |lo: usize, hi: usize| {
            (0..w * h).filter(|i| (lo..hi).contains(&(i % w))).map(|i| zr[i]).sum::<f64>() / ((hi - lo) * h) as f64
        };
        // The wall's normals are clamped to max_slope, so the step comes back
        // lower than 500 but upwards, on the right side.
        assert!(side(w / 2 + 2, w) > side(0, w / 2 - 2) + 5.0, "{method:?}");
        assert!(f.metrics.get("gradient_residual_rms").unwrap().is_finite());
    }
}

#[test]
fn constant_images_give_the_symmetric_answer() {
    // No Lambertian surface explains a texel that is equally bright under
    // every light; on the symmetric Bonn rings the least-squares answer is +z.
    let views = Sampling::custom("top", vec![Direction::new(0.0, 0.0)]);
    let mut btf = Btf::zeros(6, 5, 3, views, Sampling::bonn81(), DEFAULT_MEMORY_BUDGET).unwrap();
    btf.data_mut().iter_mut().for_each(|v| *v = 0.5);
    let f = height_features(&btf, &HeightParams::default()).unwrap();
    assert_all_finite(&f);
    for y in 0..5 {
        for x in 0..6 {
            let ps = f.photometric.pixel(x, y);
            assert!(ps[2] > 1.0 - 1e-6 && ps[0].abs() < 1e-6 && ps[1].abs() < 1e-6, "{ps:?}");
        }
    }
    let (lo, hi) = f.features.channel(0).range();
    assert!(hi - lo < 1e-5);
    // All-zero images: nothing usable anywhere.
    btf.data_mut().iter_mut().for_each(|v| *v = 0.0);
    let f = height_features(&btf, &HeightParams::default()).unwrap();
    assert_all_finite(&f);
    assert_eq!(f.metrics.get("texels_unreliable"), Some(30.0));
}

#[test]
fn non_finite_samples_are_a_clear_error() {
    let views = Sampling::custom("two", vec![Direction::new(0.0, 0.0), Direction::new(30.0, 0.0)]);
    let mut btf = Btf::zeros(5, 4, 3, views, Sampling::rings(2, 60.0), DEFAULT_MEMORY_BUDGET).unwrap();
    btf.data_mut().iter_mut().for_each(|v| *v = 0.3);
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut b = btf.clone();
        b.set(1, 3, 2, 0, 4, bad);
        let e = height_features(&b, &HeightParams::default()).unwrap_err();
        assert_eq!(e, HeightError::NonFinite { channel: 1, x: 3, y: 2, view: 0, light: 4 });
        assert!(e.to_string().contains("texel (3, 2)"), "{e}");
    }
    // A bad sample in a view that is not used does not matter...
    let mut b = btf.clone();
    b.set(0, 0, 0, 1, 0, f32::NAN);
    assert!(height_features(&b, &HeightParams::default()).unwrap().features.find_non_finite().is_none());
    // ...until that view is asked for.
    let p = HeightParams { views: vec![0, 1], ..HeightParams::default() };
    assert_eq!(
        height_features(&b, &p).unwrap_err(),
        HeightError::NonFinite { channel: 0, x: 0, y: 0, view: 1, light: 0 }
    );
    let z = vec![0.0, f64::NAN, 0.0, 0.0];
    assert_eq!(
        derived_features(&z, 2, 2, &HeightParams::default()).unwrap_err(),
        HeightError::NonFiniteInput { what: "height", x: 1, y: 0 }
    );
}

#[test]
fn stacked_views_with_the_same_images_give_the_same_normals() {
    let (w, h) = (10, 9);
    let z = bumps(w, h, 1.0);
    let albedo = random_albedo(w * h, 19);
    let one = render(&z, w, h, &albedo, Shading::Lambert, &Sampling::bonn81()).btf;
    let views = Sampling::custom("two", vec![Direction::new(0.0, 0.0), Direction::new(15.0, 0.0)]);
    let mut two = Btf::zeros(w, h, 3, views, Sampling::bonn81(), DEFAULT_MEMORY_BUDGET).unwrap();
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                for v in 0..2 {
                    for l in 0..81 {
                        two.set(c, x, y, v, l, one.get(c, x, y, 0, l));
                    }
                }
            }
        }
    }
    let a = photometric_stereo(&one, &HeightParams::default()).unwrap();
    let p = HeightParams { views: vec![0, 1], ..HeightParams::default() };
    let b = photometric_stereo(&two, &p).unwrap();
    assert_eq!(b.available, 2 * a.available);
    for j in 0..w * h {
        assert_eq!(b.used[j], 2 * a.used[j]);
        for k in 0..3 {
            assert!((a.normals[j][k] - b.normals[j][k]).abs() < 1e-5);
        }
    }
    let bad = HeightParams { views: vec![2], ..HeightParams::default() };
    assert_eq!(photometric_stereo(&two, &bad).unwrap_err(), HeightError::ViewOutOfRange { view: 2, views: 2 });
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let (w, h) = (20, 17);
    let z = bumps(w, h, 2.0);
    let albedo = random_albedo(w * h, 23);
    let btf = render(&z, w, h, &albedo, Shading::BlinnPhong { ks: 0.2, shininess: 20.0 }, &Sampling::bonn81()).btf;
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| height_features(&btf, &HeightParams::default()).unwrap())
    };
    let (a, b) = (run(1), run(3));
    assert_eq!(a.features.data(), b.features.data());
    assert_eq!(a.photometric.data(), b.photometric.data());
    assert_eq!(a.metrics, b.metrics);
}

#[test]
fn params_round_trip_through_ron_and_reject_bad_ranges() {
    let p: HeightParams = ron::from_str("(integration: FrankotChellappa, sh_order: 5, views: [0])").unwrap();
    assert_eq!(p.integration, Integration::FrankotChellappa);
    assert_eq!(p.sh_order, 5);
    assert_eq!(p.drop_dark, HeightParams::default().drop_dark);
    let back: HeightParams = ron::from_str(&ron::to_string(&p).unwrap()).unwrap();
    assert_eq!(back, p);
    assert!(ron::from_str::<HeightParams>("(sh_ordr: 5)").is_err());
    let bad = HeightParams { sh_order: 6, ..HeightParams::default() };
    assert!(matches!(bad.validate(), Err(HeightError::Param { name: "sh_order", .. })));
    let bad = HeightParams { drop_dark: 0.6, drop_bright: 0.5, ..HeightParams::default() };
    assert!(matches!(bad.validate(), Err(HeightError::Param { name: "drop_dark + drop_bright", .. })));
    let bad = HeightParams { height_scale: f64::NAN, ..HeightParams::default() };
    assert!(matches!(bad.validate(), Err(HeightError::Param { name: "height_scale", .. })));
}

/// On the rough gravel field with central-difference normals, the central
/// integrator keeps detail that the trapezoid and spectral ones low-pass.
#[test]
fn central_integration_beats_trapezoid_on_rough_central_difference_normals() {
    let (z, w, h) = gravel(4, 6.0);
    let n = true_normals(&z, w, h);
    let p: Vec<f64> = n.iter().map(|v| -v[0] / v[2]).collect();
    // Surface +y is up the image: dz/dv = +ny / nz.
    let q: Vec<f64> = n.iter().map(|v| v[1] / v[2]).collect();
    let e = |r: &[f64]| rms_after_plane(r, &z, w, h) / range(&z);
    let (trap, central, fc) = (
        e(&integrate_poisson(&p, &q, w, h)),
        e(&integrate_central(&p, &q, w, h, false)),
        e(&integrate_frankot_chellappa(&p, &q, w, h)),
    );
    eprintln!(
        "gravel truth normals: height error trapezoid {trap:.4}, central {central:.4}, frankot-chellappa {fc:.4}"
    );
    assert!(central < 0.05 && 2.0 * central < trap && 2.0 * central < fc);
}
