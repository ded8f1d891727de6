//! Property tests of the synthesis against closed-form answers and
//! independent brute-force computations.

use super::procedural::{boxes, sinusoid, step, tangent_wave};
use super::*;
use crate::Direction;
use std::f64::consts::TAU;

const F32_EPS: f64 = f32::EPSILON as f64;

fn inputs(height: &Image) -> SynthInputs<'_> {
    SynthInputs { height, tangents: None, albedo: None }
}

fn random_albedo(w: usize, h: usize, seed: u64) -> Image {
    let mut r = Rng::new(seed);
    let data = (0..w * h * 3).map(|_| (0.1 + 0.9 * r.f64()) as f32).collect();
    Image::from_data(w, h, 3, data)
}

#[test]
fn flat_lambertian_reads_albedo_times_cos_theta_light() {
    let (w, h) = (6, 5);
    let height = Image::zeros(w, h, 1);
    let albedo = random_albedo(w, h, 7);
    let brdf = Brdf::Lambertian { albedo: [0.9, 0.6, 0.3] };
    let (views, lights) = (Sampling::rings(2, 60.0), Sampling::rings(3, 75.0));
    let input = SynthInputs { height: &height, tangents: None, albedo: Some(&albedo) };
    let out = synthesize(&input, &views, &lights, &SynthParams::new(w, h, brdf)).unwrap();
    let flat = out.flat.as_ref().unwrap();
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                for v in 0..views.len() {
                    for l in 0..lights.len() {
                        let want = albedo.get(x, y, c) as f64 * [0.9, 0.6, 0.3][c] * lights.vector(l)[2];
                        for got in [out.btf.get(c, x, y, v, l), flat.get(c, x, y, v, l)] {
                            assert!((got as f64 - want).abs() <= 2.0 * F32_EPS * want, "{got} {want}");
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn truth_normals_are_the_central_differences_of_the_height() {
    // For h = A sin(k x) cos(m y) the central difference is the analytic
    // derivative times sin(k)/k exactly, which pins the sign conventions
    // (y up the image, i.e. towards row 0) without a discretisation tolerance.
    let (w, h, amp, depth) = (16, 12, 0.5, 3.0);
    let img = sinusoid(w, h, amp, 2.0, 1.0);
    let surface = Surface::prepare(&inputs(&img), w, h, depth).unwrap();
    let truth = surface.truth();
    let (k, m) = (TAU * 2.0 / w as f64, TAU / h as f64);
    for y in 0..h {
        for x in 0..w {
            let a = depth * amp;
            let (xf, yf) = (x as f64, y as f64);
            assert!((truth.height.get(x, y, 0) as f64 - a * (k * xf).sin() * (m * yf).cos()).abs() < 1e-5);
            let dh_dcol = a * k * (k * xf).cos() * (m * yf).cos() * k.sin() / k;
            let dh_drow = -a * m * (k * xf).sin() * (m * yf).sin() * m.sin() / m;
            // Surface frame: y runs towards row 0, so dh/dy = -dh/drow.
            let (gx, gy) = (dh_dcol, -dh_drow);
            let norm = (gx * gx + gy * gy + 1.0).sqrt();
            let want = [-gx / norm, -gy / norm, 1.0 / norm];
            for (c, wv) in want.iter().enumerate() {
                assert!((truth.normals.get(x, y, c) as f64 - wv).abs() < 1e-5, "({x},{y}) {c}");
            }
            let t: Vec<f64> = (0..3).map(|c| truth.tangents.get(x, y, c) as f64).collect();
            let n: Vec<f64> = (0..3).map(|c| truth.normals.get(x, y, c) as f64).collect();
            let tn: f64 = t.iter().zip(&n).map(|(a, b)| a * b).sum();
            let tt: f64 = t.iter().map(|a| a * a).sum();
            assert!(tn.abs() < 1e-6 && (tt - 1.0).abs() < 1e-6);
            // With no tangent map the tangent is +x projected onto the tangent
            // plane: it lies in the plane of x and n, i.e. t . (n x x) = 0.
            assert!((t[1] * n[2] - t[2] * n[1]).abs() < 1e-6 && t[0] > 0.0);
        }
    }
    assert_eq!(truth.frames().names(), ["nx", "ny", "nz", "tx", "ty", "tz"]);
}

#[test]
fn nadir_view_under_zenith_light_shades_with_the_local_cosine() {
    let (w, h) = (12, 10);
    let img = sinusoid(w, h, 1.0, 1.0, 2.0);
    let views = Sampling::custom("nadir", vec![Direction::new(0.0, 0.0)]);
    let lights = Sampling::custom("zenith", vec![Direction::new(0.0, 0.0)]);
    let mut p = SynthParams::new(w, h, Brdf::Lambertian { albedo: [0.5, 0.5, 0.5] });
    p.depth = 2.0;
    let out = synthesize(&inputs(&img), &views, &lights, &p).unwrap();
    for y in 0..h {
        for x in 0..w {
            let nz = out.truth.normals.get(x, y, 2) as f64;
            let got = out.btf.get(0, x, y, 0, 0) as f64;
            assert!((got - 0.5 * nz).abs() < 4.0 * F32_EPS, "({x},{y}) {got} {}", 0.5 * nz);
        }
    }
}

#[test]
fn rendering_is_linear_in_the_brdf() {
    let (w, h) = (10, 8);
    let img = sinusoid(w, h, 1.0, 1.0, 1.0);
    let tang = tangent_wave(w, h, 0.3, 0.5, 1.0);
    let albedo = random_albedo(w, h, 3);
    let input = SynthInputs { height: &img, tangents: Some(&tang), albedo: Some(&albedo) };
    let (views, lights) = (Sampling::rings(2, 60.0), Sampling::rings(2, 75.0));
    let f = Brdf::AshikhminShirley { diffuse: [0.5, 0.4, 0.3], specular: [0.05, 0.1, 0.2], nu: 10.0, nv: 100.0 };
    let g = Brdf::Ward { specular: [0.3, 0.2, 0.1], alpha_x: 0.1, alpha_y: 0.3 };
    let (a, b) = (0.7, -0.4);
    let run = |brdf: Brdf| {
        let mut p = SynthParams::new(w, h, brdf);
        p.depth = 2.5;
        p.flat = false;
        synthesize(&input, &views, &lights, &p).unwrap().btf
    };
    let (bf, bg) = (run(f.clone()), run(g.clone()));
    let bm = run(Brdf::Mix(vec![(a, f), (b, g)]));
    let mut nonzero = 0;
    for ((&x, &y), &m) in bf.data().iter().zip(bg.data()).zip(bm.data()) {
        let (x, y, m) = (x as f64, y as f64, m as f64);
        let want = a * x + b * y;
        // Each stored value is rounded to f32 once; the f64 sums agree far closer.
        let tol = F32_EPS * (a.abs() * x.abs() + b.abs() * y.abs() + m.abs()) + 1e-12;
        assert!((m - want).abs() <= tol, "{m} {want}");
        nonzero += usize::from(x > 0.0 && y > 0.0);
    }
    assert!(nonzero > bf.data().len() / 4, "{nonzero}");
}

/// Bilinear periodic height written independently of `HeightField`.
fn bilinear(hs: &[f64], w: usize, h: usize, u: f64, v: f64) -> f64 {
    let at = |i: f64, j: f64| hs[(j.rem_euclid(h as f64) as usize) * w + i.rem_euclid(w as f64) as usize];
    let (i, j) = (u.floor(), v.floor());
    let (a, b) = (u - i, v - j);
    at(i, j) * (1.0 - a) * (1.0 - b)
        + at(i + 1.0, j) * a * (1.0 - b)
        + at(i, j + 1.0) * (1.0 - a) * b
        + at(i + 1.0, j + 1.0) * a * b
}

#[test]
fn shadows_appear_only_where_the_height_field_occludes_the_light() {
    // A box on flat ground. Brute force: march the view ray and the light ray in
    // small steps over an independently interpolated surface; compare only
    // samples whose verdict is clear by more than the marching error, on flat
    // ground or box top (away from the walls, whose normals are tilted).
    let (w, h) = (24, 24);
    let img = boxes(w, h, &[(8, 8, 14, 14, 4.0)]);
    let views = Sampling::rings(1, 45.0);
    let lights = Sampling::rings(2, 60.0);
    let mut p = SynthParams::new(w, h, Brdf::Lambertian { albedo: [1.0; 3] });
    p.flat = false;
    let out = synthesize(&inputs(&img), &views, &lights, &p).unwrap();
    let hs: Vec<f64> = out.truth.height.data().iter().map(|&x| x as f64).collect();
    let (lo, hi) =
        (hs.iter().copied().fold(f64::INFINITY, f64::min), hs.iter().copied().fold(f64::NEG_INFINITY, f64::max));
    // Marching error of the clearance: at most dstep * (max slope 4 + cot 60 deg) < 0.25.
    let dstep = 0.04;
    let near_wall = |u: f64, v: f64| {
        let d = |x: f64, e: f64| (x.rem_euclid(w as f64) - e).abs();
        let inside_span = |x: f64| (5.5..=16.5).contains(&x.rem_euclid(w as f64));
        (inside_span(v) && (d(u, 7.5) < 2.5 || d(u, 13.5) < 2.5))
            || (inside_span(u) && (d(v, 7.5) < 2.5 || d(v, 13.5) < 2.5))
    };
    let (mut lit, mut shadowed, mut skipped) = (0, 0, 0);
    for y in 0..h {
        for x in 0..w {
            for vi in 0..views.len() {
                let wo = views.vector(vi);
                let g = [wo[0], -wo[1], wo[2]];
                // Brute visible point: step down from above the box top.
                let t0 = (hi + 0.01) / g[2];
                let n = ((hi - lo + 0.02) / g[2] / dstep).ceil() as usize;
                let mut hit = None;
                for k in 0..=n {
                    let t = t0 - k as f64 * dstep;
                    let (u, v, z) = (x as f64 + t * g[0], y as f64 + t * g[1], t * g[2]);
                    if z <= bilinear(&hs, w, h, u, v) {
                        hit = Some((u, v, bilinear(&hs, w, h, u, v)));
                        break;
                    }
                }
                let (u, v, z) = hit.unwrap();
                for li in 0..lights.len() {
                    let got = out.btf.get(0, x, y, vi, li);
                    if near_wall(u, v) {
                        skipped += 1;
                        continue;
                    }
                    let wl = lights.vector(li);
                    let gl = [wl[0], -wl[1], wl[2]];
                    // Minimum clearance of the light ray above the surface, from one
                    // texel of horizontal travel on (the ground within that is flat,
                    // so it cannot occlude; nearer, the clearance tends to 0).
                    let mut clearance = f64::INFINITY;
                    let sin = (1.0 - gl[2] * gl[2]).sqrt();
                    let mut t = if sin > 0.0 { 1.0 / sin } else { f64::INFINITY };
                    while z + t * gl[2] <= hi + 0.01 && gl[2] < 0.9999 {
                        let c = z + t * gl[2] - bilinear(&hs, w, h, u + t * gl[0], v + t * gl[1]);
                        clearance = clearance.min(c);
                        t += dstep;
                    }
                    if clearance.abs() < 0.3 {
                        skipped += 1;
                    } else if clearance > 0.0 {
                        lit += 1;
                        assert!((got as f64 - wl[2]).abs() < 1e-5, "lit ({x},{y}) v{vi} l{li}: {got}");
                    } else {
                        shadowed += 1;
                        assert_eq!(got, 0.0, "shadowed ({x},{y}) v{vi} l{li}");
                    }
                }
            }
        }
    }
    let total = w * h * views.len() * lights.len();
    assert!(lit + shadowed > total / 2 && shadowed > 300, "lit {lit} shadowed {shadowed} skipped {skipped}");
}

/// Exact first hit of a ray travelling along a row (view azimuth 0 or 180):
/// the surface along a row is piecewise linear between nodes.
fn row_hit(hs: &[f64], w: usize, row: usize, x: usize, theta: f64, towards_plus: bool) -> (f64, f64) {
    let hmax = hs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let slope = 1.0 / theta.tan(); // height lost per unit of horizontal travel
    let dir = if towards_plus { -1.0 } else { 1.0 }; // travel direction of the ray in u
    let h_at = |u: f64| {
        let i = u.floor();
        let a = u - i;
        let at = |k: f64| hs[row * w + k.rem_euclid(w as f64) as usize];
        at(i) * (1.0 - a) + at(i + 1.0) * a
    };
    let mut u = x as f64 - dir * hmax / slope;
    let mut z = hmax;
    loop {
        let next = if dir > 0.0 { u.floor() + 1.0 } else { u.ceil() - 1.0 };
        let len = (next - u).abs();
        let (h0, h1) = (h_at(u), h_at(next));
        // Solve z - slope s = h0 + (h1 - h0) s / len for s in [0, len].
        let g0 = z - h0;
        let g1 = -slope - (h1 - h0) / len;
        if g0 <= 0.0 {
            return (u, h0);
        }
        if g1 < 0.0 && -g0 / g1 <= len {
            let s = -g0 / g1;
            return (u + dir * s, z - slope * s);
        }
        u = next;
        z -= slope * len;
    }
}

#[test]
fn visible_points_move_as_parallax_predicts_on_a_step() {
    let (w, h) = (32, 4);
    let img = step(w, h, 8, 24, 4.0);
    let surface = Surface::prepare(&inputs(&img), w, h, 1.0).unwrap();
    let hs: Vec<f64> = surface.field().data().to_vec();
    // Mean height is the reference plane: band at +2, ground at -2.
    assert!((hs[10] - 2.0).abs() < 1e-12 && (hs[2] + 2.0).abs() < 1e-12);
    // Angles whose tangents keep rays off exact grazing contacts with the band's corners.
    for theta_deg in [33.0f64, 47.0, 61.0] {
        let theta = theta_deg.to_radians();
        for (phi, plus) in [(0.0, true), (180.0, false)] {
            let view = Direction::new(theta_deg, phi).vector();
            let mut on_wall = 0;
            for x in 0..w {
                let p = surface.visible_point(x, 1, view);
                let (u, z) = row_hit(&hs, w, 1, x, theta, plus);
                let du = p.u.rem_euclid(w as f64) - u.rem_euclid(w as f64);
                assert!(
                    du.abs() < 1e-9 && (p.z - z).abs() < 1e-9 && (p.v - 1.0).abs() < 1e-9,
                    "{theta_deg} {phi} x{x}: {p:?} {u} {z}"
                );
                // Off the walls the shift is the plain parallax z tan(theta) towards the viewer.
                if (z.abs() - 2.0).abs() < 1e-12 {
                    let sign = if plus { 1.0 } else { -1.0 };
                    assert!((p.u - (x as f64 + sign * z * theta.tan())).abs() < 1e-9);
                } else {
                    on_wall += 1;
                }
            }
            assert!(on_wall >= 1, "a tilted view must see a wall");
        }
        // Viewing from phi = 90 (up the image): the shift is along -row.
        let view = Direction::new(theta_deg, 90.0).vector();
        for x in [2, 12] {
            let p = surface.visible_point(x, 2, view);
            let z = hs[x];
            assert!((p.u - x as f64).abs() < 1e-12 && (p.v - (2.0 - z * theta.tan())).abs() < 1e-9, "{p:?}");
        }
    }
}

#[test]
fn a_tangent_angle_rotates_the_brdf_about_the_normal() {
    // On a flat surface, tangent angle a with directions d equals tangent 0 with
    // the directions rotated by -a about the normal.
    let (w, h) = (2, 2);
    let a_deg = 35.0_f64;
    let height = Image::zeros(w, h, 1);
    let mut tang = Image::zeros(w, h, 1);
    tang.data_mut().iter_mut().for_each(|t| *t = a_deg.to_radians() as f32);
    let base = Sampling::rings(2, 60.0);
    let rotated = Sampling::custom(
        "rot",
        base.directions().iter().map(|d| Direction::new(d.theta_deg, d.phi_deg - a_deg)).collect(),
    );
    let brdf = Brdf::AshikhminShirley { diffuse: [0.2; 3], specular: [0.1; 3], nu: 5.0, nv: 300.0 };
    let mut p = SynthParams::new(w, h, brdf);
    p.flat = false;
    let with_map = SynthInputs { height: &height, tangents: Some(&tang), albedo: None };
    let a = synthesize(&with_map, &base, &base, &p).unwrap().btf;
    let b = synthesize(&inputs(&height), &rotated, &rotated, &p).unwrap().btf;
    let mut max_rel = 0.0f64;
    for (&x, &y) in a.data().iter().zip(b.data()) {
        max_rel = max_rel.max((x - y).abs() as f64 / (x.abs() as f64).max(1e-3));
    }
    // The tangent map stores the angle in f32 (1e-8 rad); the sharp lobe
    // (nv = 300) amplifies that to well below 1e-4.
    assert!(max_rel < 1e-4, "{max_rel}");
    // And it is not trivially so: the anisotropic lobe changes with the angle.
    let c = synthesize(&inputs(&height), &base, &base, &p).unwrap().btf;
    assert!(a.data().iter().zip(c.data()).any(|(x, y)| (x - y).abs() > 1e-2));
}

#[test]
fn noise_is_seeded_and_independent_of_the_thread_count() {
    let (w, h) = (8, 6);
    let img = sinusoid(w, h, 1.0, 1.0, 1.0);
    let (views, lights) = (Sampling::rings(1, 45.0), Sampling::rings(2, 60.0));
    let brdf = Brdf::Ggx { specular: [0.5; 3], roughness: 0.3 };
    let mut p = SynthParams::new(w, h, brdf);
    p.noise = 0.01;
    p.seed = 42;
    p.flat = false;
    let run = |threads: usize, p: &SynthParams| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| synthesize(&inputs(&img), &views, &lights, p).unwrap().btf)
    };
    let (one, two) = (run(1, &p), run(2, &p));
    assert!(one.data().iter().zip(two.data()).all(|(a, b)| a.to_bits() == b.to_bits()));
    let mut clean_p = p.clone();
    clean_p.noise = 0.0;
    let clean = run(2, &clean_p);
    let diffs: Vec<f64> = one.data().iter().zip(clean.data()).map(|(a, b)| (a - b) as f64).collect();
    let n = diffs.len() as f64;
    let mean = diffs.iter().sum::<f64>() / n;
    let sd = (diffs.iter().map(|d| (d - mean) * (d - mean)).sum::<f64>() / n).sqrt();
    assert!(mean.abs() < 5.0 * 0.01 / n.sqrt(), "{mean}");
    assert!((sd / 0.01 - 1.0).abs() < 5.0 / (2.0 * n).sqrt(), "{sd}");
    p.seed = 43;
    assert_ne!(run(2, &p).data(), one.data());
}

#[test]
fn resampling_averages_boxes_and_keeps_constants() {
    let img = Image::from_data(4, 2, 1, vec![1.0, 3.0, 5.0, 7.0, 2.0, 4.0, 6.0, 8.0]);
    let r = resample(&img, 2, 1);
    assert_eq!(r.data(), &[2.5, 6.5]);
    let c = Image::from_data(3, 3, 1, vec![0.25; 9]);
    let up = resample(&c, 7, 5);
    assert!(up.data().iter().all(|&x| (x - 0.25).abs() < 1e-7));
    assert_eq!(resample(&img, 4, 2), img);
}

#[test]
fn gravel_like_inputs_of_another_size_are_resampled() {
    let img = sinusoid(20, 20, 1.0, 1.0, 1.0);
    let p = SynthParams::new(10, 10, Brdf::Lambertian { albedo: [1.0; 3] });
    let out = synthesize(&inputs(&img), &Sampling::rings(1, 30.0), &Sampling::rings(1, 30.0), &p).unwrap();
    assert_eq!((out.btf.width(), out.btf.height(), out.btf.channels()), (10, 10, 3));
    assert_eq!((out.truth.height.width(), out.truth.normals.channels()), (10, 3));
    out.btf.check_finite().unwrap();
    let mean: f64 = out.truth.height.data().iter().map(|&x| x as f64).sum::<f64>() / 100.0;
    assert!(mean.abs() < 1e-6);
}

#[test]
fn bad_inputs_are_reported_with_their_numbers() {
    let img = Image::zeros(4, 4, 1);
    let p = SynthParams::new(4, 4, Brdf::Lambertian { albedo: [1.0; 3] });
    let s = Sampling::rings(1, 30.0);
    let small = Image::zeros(3, 4, 3);
    let bad_albedo = SynthInputs { height: &img, tangents: None, albedo: Some(&small) };
    assert!(matches!(synthesize(&bad_albedo, &s, &s, &p), Err(SynthError::MapSize { map: "albedo", width: 3, .. })));
    let mut nan = img.clone();
    nan.set(2, 1, 0, f32::NAN);
    assert_eq!(
        synthesize(&inputs(&nan), &s, &s, &p).unwrap_err(),
        SynthError::NonFinite { map: "height", x: 2, y: 1, channel: 0 }
    );
    let grazing = Sampling::custom("g", vec![Direction::new(90.0, 0.0)]);
    assert!(matches!(synthesize(&inputs(&img), &grazing, &s, &p), Err(SynthError::Direction { axis: "view", .. })));
    let mut q = p.clone();
    q.depth = f64::NAN;
    assert!(matches!(synthesize(&inputs(&img), &s, &s, &q), Err(SynthError::Parameter { name: "depth", .. })));
    q = p.clone();
    q.memory_budget = 100;
    assert!(matches!(synthesize(&inputs(&img), &s, &s, &q), Err(SynthError::Btf(BtfError::OverBudget { .. }))));
    let rgb = Image::zeros(4, 4, 3);
    assert_eq!(synthesize(&inputs(&rgb), &s, &s, &p).unwrap_err(), SynthError::HeightChannels { channels: 3 });
}

#[test]
fn params_parse_from_ron_with_defaults() {
    let p: SynthParams =
        ron::from_str("(width: 64, height: 32, depth: 4.0, brdf: Lambertian(albedo: (0.8, 0.7, 0.6)))").unwrap();
    assert_eq!(p, SynthParams { depth: 4.0, ..SynthParams::new(64, 32, Brdf::Lambertian { albedo: [0.8, 0.7, 0.6] }) });
    assert!(
        ron::from_str::<SynthParams>("(width: 1, height: 1, brdf: Lambertian(albedo: (1, 1, 1)), dept: 2.0)").is_err()
    );
}

#[test]
fn angles_below_the_local_horizon_read_zero_and_values_are_non_negative() {
    let (w, h) = (12, 12);
    let img = sinusoid(w, h, 1.0, 2.0, 2.0);
    let mut p = SynthParams::new(w, h, Brdf::Ggx { specular: [1.0; 3], roughness: 0.2 });
    p.depth = 3.0;
    let out = synthesize(&inputs(&img), &Sampling::rings(2, 75.0), &Sampling::rings(2, 75.0), &p).unwrap();
    assert!(out.btf.data().iter().all(|&x| x >= 0.0 && x.is_finite()));
    assert!(out.btf.data().iter().filter(|&&x| x == 0.0).count() > 0);
}

#[test]
fn fast_shadow_verdicts_rarely_differ_from_exact_ray_marching() {
    // The per-cell shortcut (module docs) against an exact shadow ray for every
    // visible point, on a rough random field with many shadow boundaries.
    let (w, h) = (16, 16);
    let mut r = Rng::new(11);
    let data: Vec<f32> = (0..w * h).map(|_| r.f64() as f32).collect();
    let img = Image::from_data(w, h, 1, data);
    let surface = Surface::prepare(&inputs(&img), w, h, 2.5).unwrap();
    let (views, lights) = (Sampling::rings(2, 60.0), Sampling::rings(3, 75.0));
    let f = surface.field();
    let (mut shadowed, mut disagree, mut total) = (0, 0, 0);
    for l in lights.vectors() {
        let table = ShadowTable::new(f, *l);
        let g = field::to_grid(*l);
        let sin = (g[0] * g[0] + g[1] * g[1]).sqrt();
        for j in 0..h {
            for i in 0..w {
                for v in views.vectors() {
                    let p = surface.visible_point(i, j, *v);
                    let exact = sin < 1e-12 || {
                        let z = p.z + SHADOW_OFFSET;
                        f.shadow_height([p.u, p.v], [g[0] / sin, g[1] / sin], g[2] / sin, z) < z
                    };
                    total += 1;
                    shadowed += usize::from(!exact);
                    disagree += usize::from(exact != table.is_lit(f, &p, true));
                    assert_eq!(exact, table.is_lit(f, &p, false));
                }
            }
        }
    }
    assert!(shadowed > total / 10, "{shadowed} of {total}");
    // The documented bound of the shortcut: at most 1 sample in 10^4.
    assert!(disagree * 10_000 <= total, "{disagree} of {total} ({shadowed} shadowed)");
}

/// Benchmark (not a check): `cargo test -p meso-nodes --lib -- --ignored --nocapture bench_`
/// prints the synthesis time of a 128x128 x 81x81 RGB BTF from the shipped
/// gravel photograph; `nodes/examples/bench_synth.rs` does the same in release.
#[test]
#[ignore]
fn bench_synthesis_of_a_128_texel_bonn_btf() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/data/gravel.png");
    let img = ::image::open(&path).unwrap().to_luma16();
    let (w, h) = img.dimensions();
    let data = img.pixels().map(|p| p.0[0] as f32 / 65535.0).collect();
    let height = Image::from_data(w as usize, h as usize, 1, data);
    let brdf = Brdf::Mix(vec![
        (1.0, Brdf::Lambertian { albedo: [0.55, 0.5, 0.45] }),
        (1.0, Brdf::Ward { specular: [0.08; 3], alpha_x: 0.15, alpha_y: 0.3 }),
    ]);
    for fast in [false, true] {
        let mut p = SynthParams::new(128, 128, brdf.clone());
        p.depth = 4.0;
        p.flat = false;
        p.fast_shadows = fast;
        let t = std::time::Instant::now();
        let out = synthesize(&inputs(&height), &Sampling::bonn81(), &Sampling::bonn81(), &p).unwrap();
        let s = t.elapsed().as_secs_f64();
        println!(
            "synth 128x128 x 81x81 x RGB (fast_shadows {fast}): {s:.2} s on {} threads",
            rayon::current_num_threads()
        );
        assert_eq!(out.btf.data().len(), 128 * 128 * 81 * 81 * 3);
    }
}
