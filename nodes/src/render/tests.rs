//! Render tests against analytic shading of synthetic Lambertian BTFs.

use super::*;
use crate::synth::{synthesize, Brdf, SynthInputs, SynthParams};
use crate::Btf;

const F32_EPS: f64 = f32::EPSILON as f64;

/// A flat Lambertian BTF of albedo `rho` on the Bonn sampling, with a
/// per-texel grey albedo map `1 + x + 10 y` scaled to stay below 1.
fn lambertian(w: usize, h: usize, rho: f64) -> (Btf, Image) {
    let height = Image::zeros(w, h, 1);
    let mut albedo = Image::zeros(w, h, 1);
    for y in 0..h {
        for x in 0..w {
            albedo.set(x, y, 0, ((1 + x + 10 * y) as f64 / (1 + w + 10 * h) as f64) as f32);
        }
    }
    let mut p = SynthParams::new(w, h, Brdf::Lambertian { albedo: [rho; 3] });
    p.flat = false;
    let input = SynthInputs { height: &height, tangents: None, albedo: Some(&albedo) };
    let out = synthesize(&input, &Sampling::bonn81(), &Sampling::bonn81(), &p).unwrap();
    (out.btf, albedo)
}

fn angle(a: [f64; 3], b: [f64; 3]) -> f64 {
    dot(a, b).clamp(-1.0, 1.0).acos()
}

/// Largest angle from `d` to its three nearest samples: a bound on how far an
/// interpolated value of a 1-Lipschitz function of the angle (like cos) can be
/// off, since the interpolation weights are convex.
fn interpolation_bound(s: &Sampling, d: [f64; 3]) -> f64 {
    let mut a: Vec<f64> = s.vectors().iter().map(|&v| angle(v, d)).collect();
    a.sort_by(f64::total_cmp);
    a[2]
}

#[test]
fn plane_under_a_sampled_light_equals_albedo_times_cos() {
    let (btf, albedo) = lambertian(5, 4, 0.8);
    let light = Direction::new(45.0, 60.0);
    let p = RenderParams::new(
        12,
        9,
        Shape::Plane,
        Direction::new(0.0, 0.0),
        vec![Light { direction: light, intensity: 2.0 }],
    );
    let img = render(&btf, &p).unwrap();
    let cos = light.vector()[2];
    for py in 0..9 {
        for px in 0..12 {
            // From the zenith pixel (px, py) shows texel (px, py), tiled.
            let (col, row) = (px % 5, py % 4);
            let want = 2.0 * 0.8 * albedo.get(col, row, 0) as f64 * cos;
            for c in 0..3 {
                let got = img.get(px, py, c) as f64;
                assert!((got - want).abs() <= 4.0 * F32_EPS * want, "({px},{py}) {got} {want}");
            }
        }
    }
}

#[test]
fn plane_from_the_zenith_tiles_the_view_light_image() {
    let (btf, _) = lambertian(4, 3, 0.5);
    let (v, l) = (0, 17);
    let direction = btf.lights().direction(l);
    let mut p =
        RenderParams::new(8, 6, Shape::Plane, Direction::new(0.0, 0.0), vec![Light { direction, intensity: 1.0 }]);
    p.texels_per_pixel = 1.0;
    let img = render(&btf, &p).unwrap();
    let slice = view_light_image(&btf, v, l).unwrap();
    for py in 0..6 {
        for px in 0..8 {
            let (col, row) = (px % 4, py % 3);
            assert_eq!(img.pixel(px, py), slice.pixel(col, row));
        }
    }
}

#[test]
fn plane_under_an_unsampled_light_stays_within_the_interpolation_bound() {
    let (btf, albedo) = lambertian(3, 3, 1.0);
    for light in [Direction::new(37.0, 101.0), Direction::new(8.0, 20.0), Direction::new(66.0, 333.0)] {
        let p = RenderParams::new(
            3,
            3,
            Shape::Plane,
            Direction::new(0.0, 0.0),
            vec![Light { direction: light, intensity: 1.0 }],
        );
        let img = render(&btf, &p).unwrap();
        let bound = interpolation_bound(btf.lights(), light.vector());
        assert!(bound > 0.01, "the light must fall between samples");
        for py in 0..3 {
            for px in 0..3 {
                let (col, row) = (px, py);
                let a = albedo.get(col, row, 0) as f64;
                let got = img.get(px, py, 0) as f64;
                assert!((got - a * light.vector()[2]).abs() <= a * bound + 1e-6, "{got} {a}");
            }
        }
    }
}

#[test]
fn sphere_shading_follows_the_cosine_to_the_light() {
    // Uniform albedo: the sphere must show rho * max(0, n . l), to
    // interpolation accuracy, whatever the texture coordinates.
    let (w, h) = (4, 4);
    let height = Image::zeros(w, h, 1);
    let mut p = SynthParams::new(w, h, Brdf::Lambertian { albedo: [0.7; 3] });
    p.flat = false;
    let input = SynthInputs { height: &height, tangents: None, albedo: None };
    let btf = synthesize(&input, &Sampling::bonn81(), &Sampling::bonn81(), &p).unwrap().btf;
    let light = Direction::new(50.0, 200.0).vector();
    let view = Direction::new(70.0, 250.0);
    let rp = RenderParams::new(
        40,
        40,
        Shape::Sphere,
        view,
        vec![Light { direction: Direction::from_vector(light), intensity: 1.0 }],
    );
    let img = render(&btf, &rp).unwrap();
    let (right, up) = camera(view.vector());
    let (mut inside, mut exact_sum, mut err_sum) = (0, 0.0, 0.0);
    for py in 0..40 {
        for px in 0..40 {
            let (x, y) = ((px as f64 + 0.5 - 20.0) / 20.0, (20.0 - py as f64 - 0.5) / 20.0);
            let got = img.get(px, py, 0) as f64;
            if x * x + y * y >= 1.0 {
                assert_eq!(got, 0.0);
                continue;
            }
            inside += 1;
            let z = (1.0 - x * x - y * y).sqrt();
            let v = view.vector();
            let n = [0, 1, 2].map(|k| x * right[k] + y * up[k] + z * v[k]);
            let cos = dot(n, light);
            if cos <= 0.0 {
                assert_eq!(got, 0.0, "({px},{py}) unlit side");
                continue;
            }
            // Local light direction: its angle to the normal is acos(cos); any
            // tangent frame gives the same bound.
            let t = normalized(cross([0.3, 0.5, 0.8], n));
            let local = [dot(light, t), dot(light, cross(n, t)), cos];
            let bound = interpolation_bound(btf.lights(), local);
            assert!((got - 0.7 * cos).abs() <= 0.7 * bound + 1e-6, "({px},{py}) {got} {}", 0.7 * cos);
            exact_sum += 0.7 * cos;
            err_sum += (got - 0.7 * cos).abs();
        }
    }
    assert!(inside > 1000, "{inside}");
    // The average error is much smaller than the worst-case bound.
    assert!(err_sum < 0.1 * exact_sum, "{err_sum} {exact_sum}");
}

#[test]
fn comparing_identical_inputs_gives_exactly_zero_difference() {
    let (btf, _) = lambertian(4, 4, 0.6);
    let rp = RenderParams::new(
        16,
        16,
        Shape::Sphere,
        Direction::new(90.0, 270.0),
        vec![Light { direction: Direction::new(30.0, 300.0), intensity: 1.0 }],
    );
    let cmp = compare_renders(&btf, &btf, &rp, 10.0).unwrap();
    assert_eq!((cmp.width(), cmp.height()), (48, 16));
    let single = render(&btf, &rp).unwrap();
    for y in 0..16 {
        for x in 0..16 {
            assert_eq!(cmp.pixel(x, y), single.pixel(x, y));
            assert_eq!(cmp.pixel(16 + x, y), single.pixel(x, y));
            assert!(cmp.pixel(32 + x, y).iter().all(|&d| d == 0.0));
        }
    }
    // A known difference shows up magnified, and only where it is.
    let mut other = single.clone();
    other.set(3, 5, 1, single.get(3, 5, 1) + 0.25);
    let cmp = compare_images(&single, &other, 4.0).unwrap();
    for y in 0..16 {
        for x in 0..16 {
            for c in 0..3 {
                let want = if (x, y, c) == (3, 5, 1) { 1.0 } else { 0.0 };
                assert!((cmp.get(32 + x, y, c) - want).abs() < 1e-6);
            }
        }
    }
    let small = Image::zeros(3, 3, 3);
    assert!(matches!(compare_images(&single, &small, 1.0), Err(RenderError::ShapeMismatch { .. })));
}

#[test]
fn renders_are_identical_at_any_thread_count() {
    let (btf, _) = lambertian(4, 4, 0.6);
    let rp = RenderParams::new(
        24,
        20,
        Shape::Sphere,
        Direction::new(60.0, 10.0),
        vec![
            Light { direction: Direction::new(30.0, 300.0), intensity: 1.0 },
            Light { direction: Direction::new(70.0, 90.0), intensity: 0.5 },
        ],
    );
    let run = |n: usize| {
        rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap().install(|| render(&btf, &rp).unwrap())
    };
    let (a, b) = (run(1), run(2));
    assert!(a.data().iter().zip(b.data()).all(|(x, y)| x.to_bits() == y.to_bits()));
    assert!(a.data().iter().any(|&x| x > 0.0));
}

#[test]
fn bad_parameters_are_refused() {
    let (btf, _) = lambertian(2, 2, 0.5);
    let lights = vec![Light { direction: Direction::new(30.0, 0.0), intensity: 1.0 }];
    let p = RenderParams::new(4, 4, Shape::Plane, Direction::new(90.0, 0.0), lights.clone());
    assert_eq!(render(&btf, &p).unwrap_err(), RenderError::ViewBelowPlane { theta_deg: 90.0 });
    let p = RenderParams::new(0, 4, Shape::Sphere, Direction::new(0.0, 0.0), lights.clone());
    assert!(matches!(render(&btf, &p), Err(RenderError::EmptySize { .. })));
    let mut p = RenderParams::new(4, 4, Shape::Sphere, Direction::new(0.0, 0.0), lights);
    p.tiles = 0.0;
    assert!(matches!(render(&btf, &p), Err(RenderError::Parameter { name: "tiles", .. })));
    assert!(matches!(view_light_image(&btf, 81, 0), Err(RenderError::Index { view: 81, .. })));
    let parsed: RenderParams = ron::from_str(
        "(width: 8, height: 8, shape: Sphere, view: (theta_deg: 90, phi_deg: 270), \
         lights: [(direction: (theta_deg: 60, phi_deg: 200))])",
    )
    .unwrap();
    assert_eq!(parsed.tiles, 4.0);
    assert_eq!(parsed.lights[0].intensity, 1.0);
}
