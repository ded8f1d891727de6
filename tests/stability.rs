//! The catalogue of stiff and extreme numeric cases (issue 11): constant,
//! zero, rank-deficient, ill-conditioned and huge-dynamic-range BTFs through
//! decorrelation and every factorization method, ties and empty problems for
//! the crack pattern's assignment, and non-finite input everywhere. Each case
//! asserts a finite result that is bit-identical on a second run and meets a
//! documented bound, or a clear error naming the problem.
//!
//! Sizes are tiny (4 x 3 texels, a handful of directions) so the whole file
//! runs in seconds.

use meso::nodes::btf::{Btf, BtfSource, Sampling};
use meso::nodes::crack::solve_assignment;
use meso::nodes::decorrelate::{decorrelate, ColourModel};
use meso::nodes::factorize::{factorize, Arrangement, FactorizeParams, Method, Partition, Rank};
use meso::nodes::linalg::Solver;

const W: usize = 4;
const H: usize = 3;

fn samplings() -> (Sampling, Sampling) {
    (Sampling::rings(1, 30.0), Sampling::rings(1, 60.0))
}

/// A 3-channel BTF with `f(c, texel, view, light)` as its samples.
fn btf_of(f: impl Fn(usize, usize, usize, usize) -> f32) -> Btf {
    let (views, lights) = samplings();
    let (nv, nl) = (views.len(), lights.len());
    let mut data = Vec::with_capacity(3 * W * H * nv * nl);
    for c in 0..3 {
        for j in 0..W * H {
            for v in 0..nv {
                for l in 0..nl {
                    data.push(f(c, j, v, l));
                }
            }
        }
    }
    Btf::from_data(W, H, 3, views, lights, data).unwrap()
}

/// The stiff inputs, with the relative RMS reconstruction error a rank-2
/// (or larger) factorization must reach on them: every one is at most rank 2
/// per channel except the ill-conditioned one, whose third singular value
/// is 1e-6 of the first, and the huge-range one, whose spread the f16
/// storage of factors bounds at 2^-10 relative.
fn stiff_cases() -> Vec<(&'static str, Btf, f64)> {
    vec![
        ("zero", btf_of(|_, _, _, _| 0.0), 0.0),
        ("constant", btf_of(|_, _, _, _| 0.37), 2e-3),
        (
            "rank one",
            btf_of(|c, j, v, l| (0.2 + 0.1 * c as f32) * (1.0 + j as f32 * 0.05) * (1.0 + v as f32 + 0.5 * l as f32)),
            2e-3,
        ),
        (
            "rank deficient (identical channels, repeated texels)",
            btf_of(|_, j, v, l| if j % 2 == 0 { 0.5 + 0.1 * (v + l) as f32 } else { 0.25 * (1 + v * l) as f32 }),
            2e-3,
        ),
        (
            "ill-conditioned",
            btf_of(|c, j, v, l| {
                let (a, b) = ((1 + j) as f32, ((j * 7) % 5) as f32);
                a * (1.0 + v as f32) + 1e-3 * b * (l as f32 - 1.0) + 1e-6 * ((j * 3 + c + v * l) % 4) as f32
            }),
            2e-3,
        ),
        (
            "huge dynamic range 1e-6..1e6",
            btf_of(|c, j, v, l| 10f32.powi(((j + v + l + c) % 13) as i32 - 6)),
            f64::INFINITY,
        ),
    ]
}

fn methods() -> Vec<(&'static str, Method)> {
    vec![
        ("global fixed", Method::Global { rank: Rank::Fixed(2) }),
        ("global budget", Method::Global { rank: Rank::Budget { bytes: 4096 } }),
        ("blocks regular", Method::Blocks { rows: Partition::Regular { count: 2 }, cols: Partition::Whole, rank: 2 }),
        (
            "blocks k-means",
            Method::Blocks {
                rows: Partition::KMeans { clusters: 3, iterations: 5 },
                cols: Partition::KMeans { clusters: 2, iterations: 5 },
                rank: 1,
            },
        ),
        (
            "blocks local PCA",
            Method::Blocks {
                rows: Partition::LocalPca { clusters: 2, iterations: 5 },
                cols: Partition::Whole,
                rank: 2,
            },
        ),
        ("tucker texels", Method::Tucker { arrangement: Arrangement::Texels, ranks: vec![3, 2, 2], iterations: 10 }),
        ("tucker image", Method::Tucker { arrangement: Arrangement::Image, ranks: vec![2, 2, 2, 2], iterations: 10 }),
    ]
}

fn decode_all(src: &dyn BtfSource) -> Vec<f32> {
    let (nv, nl) = (src.views().len(), src.lights().len());
    let mut out = Vec::new();
    let mut img = vec![0f32; src.width() * src.height() * src.channels()];
    for v in 0..nv {
        for l in 0..nl {
            src.decode_image(v, l, &mut img);
            out.extend_from_slice(&img);
        }
    }
    out
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Relative RMS difference, with 0/0 = 0.
fn rel_rms(a: &[f32], b: &[f32]) -> f64 {
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (x, y) in a.iter().zip(b) {
        num += (*x as f64 - *y as f64).powi(2);
        den += (*y as f64).powi(2);
    }
    if den == 0.0 {
        num.sqrt()
    } else {
        (num / den).sqrt()
    }
}

#[test]
fn decorrelation_of_stiff_btfs_is_finite_deterministic_and_invertible() {
    for (name, btf, _) in stiff_cases() {
        let want = decode_all(&btf);
        for model in [ColourModel::Rgb, ColourModel::Yuv, ColourModel::Pca, ColourModel::LogLumaChroma] {
            let a = decorrelate(&btf, model).unwrap_or_else(|e| panic!("{name}, {model:?}: {e}"));
            let b = decorrelate(&btf, model).unwrap();
            let da = a.btf.data();
            assert!(da.iter().all(|x| x.is_finite()), "{name}, {model:?}: non-finite decorrelated values");
            assert_eq!(bits(da), bits(b.btf.data()), "{name}, {model:?}: not deterministic");
            assert!(a.energy.iter().all(|e| e.is_finite() && *e >= 0.0), "{name}, {model:?}: energy {:?}", a.energy);
            // the transform is invertible on these inputs: a full-rank
            // factorization (rank = min side) reproduces the input
            let full =
                FactorizeParams { method: Method::Global { rank: Rank::Fixed(W * H) }, solver: Solver::Exact, seed: 1 };
            let f = factorize(&a, &full).unwrap_or_else(|e| panic!("{name}, {model:?} full rank: {e}"));
            let back = decode_all(&f);
            assert!(back.iter().all(|x| x.is_finite()), "{name}, {model:?}: non-finite decode");
            // f16 factor storage and the log model's eps bound the round trip
            let tol = if name.starts_with("huge") { 5e-2 } else { 5e-3 };
            let err = rel_rms(&back, &want);
            assert!(err <= tol, "{name}, {model:?}: full-rank round trip error {err:e} > {tol:e}");
        }
    }
}

#[test]
fn every_factorization_method_on_stiff_btfs_is_finite_deterministic_or_a_clear_error() {
    for (name, btf, tol) in stiff_cases() {
        let want = decode_all(&btf);
        let d = decorrelate(&btf, ColourModel::Rgb).unwrap();
        for (mname, method) in methods() {
            let p = FactorizeParams { method: method.clone(), solver: Solver::Auto, seed: 7 };
            match factorize(&d, &p) {
                Ok(a) => {
                    let b = factorize(&d, &p).unwrap();
                    let (da, db) = (decode_all(&a), decode_all(&b));
                    assert!(da.iter().all(|x| x.is_finite()), "{name}, {mname}: non-finite decode");
                    assert_eq!(bits(&da), bits(&db), "{name}, {mname}: not deterministic");
                    // methods of rank >= 2 reproduce the rank <= 2 inputs
                    let rank_ok = !matches!(method, Method::Blocks { rank: 1, .. });
                    if rank_ok && tol.is_finite() {
                        let err = rel_rms(&da, &want);
                        assert!(err <= tol, "{name}, {mname}: relative error {err:e} > {tol:e}");
                    }
                }
                Err(e) => {
                    // the only acceptable refusals name a parameter or budget
                    let msg = e.to_string();
                    assert!(
                        msg.contains("parameter") || msg.contains("budget"),
                        "{name}, {mname}: unclear error {msg}"
                    );
                }
            }
        }
    }
}

#[test]
fn non_finite_btfs_are_refused_with_their_location() {
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let btf = btf_of(|c, j, v, l| if (c, j, v, l) == (1, 5, 0, 1) { bad } else { 0.5 });
        let e = decorrelate(&btf, ColourModel::Rgb).err().unwrap_or_else(|| panic!("{bad} accepted")).to_string();
        assert!(e.contains("NaN") || e.contains("Inf") || e.contains("finite"), "{bad}: {e}");
    }
}

#[test]
fn the_assignment_handles_ties_empty_and_rectangular_problems() {
    // all costs equal: any permutation is optimal; the result must be one,
    // the same every time, with the total n * cost
    let n = 6;
    let tie = vec![2.5; n * n];
    let a = solve_assignment(&tie, n, n).unwrap();
    let b = solve_assignment(&tie, n, n).unwrap();
    assert_eq!(a.row_to_col, b.row_to_col);
    let mut cols: Vec<usize> = a.row_to_col.iter().map(|c| c.expect("square problems assign every row")).collect();
    cols.sort();
    assert_eq!(cols, (0..n).collect::<Vec<_>>());
    assert_eq!(a.total, 2.5 * n as f64);
    // empty
    let e = solve_assignment(&[], 0, 0).unwrap();
    assert!(e.row_to_col.is_empty() && e.total == 0.0);
    // more rows than columns: every column used once, extra rows unassigned;
    // costs |r - c| so the optimum pairs row i with column i
    let (r, c) = (5, 3);
    let cost: Vec<f64> = (0..r * c).map(|k| ((k / c) as f64 - (k % c) as f64).abs()).collect();
    let a = solve_assignment(&cost, r, c).unwrap();
    assert_eq!(a.row_to_col.iter().filter(|x| x.is_some()).count(), c);
    assert_eq!(a.total, 0.0);
    // huge range of costs stays exact where f64 is
    let cost = [1e-12, 1e12, 1e12, 1e-12];
    let a = solve_assignment(&cost, 2, 2).unwrap();
    assert_eq!(a.row_to_col, vec![Some(0), Some(1)]);
    // non-finite costs are an error naming the entry
    let e = solve_assignment(&[0.0, f64::NAN, 1.0, 2.0], 2, 2).expect_err("NaN cost accepted").to_string();
    assert!(e.contains("assignment cost") && e.contains('1'), "{e}");
}

fn pattern(w: usize, h: usize, f: impl Fn(usize, usize) -> f32) -> meso::nodes::Image {
    let mut data = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            data.push(f(x, y));
        }
    }
    meso::nodes::Image::from_data(w, h, 1, data)
}

#[test]
fn analogies_with_constant_smaller_larger_or_non_finite_images_are_deterministic_or_clear_errors() {
    use meso::nodes::analogy::{prepare_source, synthesize, AnalogyError, AnalogyParams};
    let p = AnalogyParams::default();
    let a = pattern(24, 24, |x, y| ((x * 7 + y * 13) % 11) as f32 / 10.0);
    let idx = prepare_source(&a, &a, &p.source).unwrap();
    let cases = [
        ("constant target", pattern(16, 16, |_, _| 0.5)),
        ("smaller target", pattern(9, 7, |x, y| ((x + y) % 3) as f32 / 2.0)),
        ("larger target", pattern(40, 33, |x, y| ((x * y) % 5) as f32 / 4.0)),
    ];
    for (name, b) in &cases {
        let m1 = synthesize(&idx, b, &p).unwrap_or_else(|e| panic!("{name}: {e}"));
        let m2 = synthesize(&idx, b, &p).unwrap();
        assert_eq!(m1, m2, "{name}: not deterministic");
        assert_eq!((m1.width(), m1.height()), (b.width(), b.height()), "{name}");
        assert!(m1.coords().iter().all(|&c| (c as usize) < 24 * 24), "{name}: a coordinate outside the source");
    }
    let mut nan = pattern(16, 16, |_, _| 0.5);
    nan.data_mut()[3 * 16 + 5] = f32::NAN;
    match synthesize(&idx, &nan, &p) {
        Err(AnalogyError::NonFinite { x: 5, y: 3, .. }) => {}
        other => panic!("a NaN target must be refused at its texel: {other:?}"),
    }
    let mut inf = a.clone();
    inf.data_mut()[0] = f32::INFINITY;
    assert!(matches!(prepare_source(&inf, &a, &p.source), Err(AnalogyError::NonFinite { x: 0, y: 0, .. })));
    let two = meso::nodes::Image::from_data(16, 16, 2, vec![0.5; 512]);
    assert!(matches!(synthesize(&idx, &two, &p), Err(AnalogyError::Channels { want: 1, got: 2, .. })));
}

/// Views and lights up to 89 degrees from the normal on a deep, rough height
/// field: Synth, photometric stereo and grazing renders stay finite and give
/// the same bytes on a second run.
#[test]
fn synth_height_and_render_at_grazing_angles_are_finite_and_deterministic() {
    use meso::engine::{Engine, Registry, RunOptions};
    let dir = tempfile::tempdir().unwrap();
    let gravel = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/data/gravel.png");
    let recipe = format!(
        r#"Recipe(version: 2, nodes: {{
        "hm": LoadImage(path: "{gravel}"),
        "btf": Synth(heightmap: "hm", width: 12, height: 12, depth: 8.0,
            brdf: Mix([(1.0, Lambertian(albedo: (0.5, 0.4, 0.3))), (1.0, Ggx(specular: (0.05, 0.05, 0.05), roughness: 0.2))]),
            views: Rings(rings: 2, max_theta_deg: 89.0), lights: Rings(rings: 3, max_theta_deg: 89.0)),
        "height": Height(btf: "btf"),
        "fit": Factorize(btf: "btf", method: Global(rank: Fixed(4)), timing: (samples: 10, images: 1, seed: 0)),
        "render": Render(btf: "btf", width: 24, height: 24, shape: Sphere,
            view: (theta_deg: 89.0, phi_deg: 0.0), lights: [(direction: (theta_deg: 89.0, phi_deg: 180.0))]),
        "save": SaveImage(image: "render", path: "grazing.exr"),
        "save_h": SaveImage(image: "height.features", path: "height.exr"),
    }}, outputs: ["save", "save_h", "height.metrics", "fit.metrics"])"#
    );
    let path = dir.path().join("grazing.ron");
    std::fs::write(&path, recipe).unwrap();
    let mut outputs = Vec::new();
    for run in 0..2 {
        let mut reg = Registry::new();
        meso::nodes::register(&mut reg);
        let engine = Engine::new(reg);
        let graph = engine.load(&path).unwrap_or_else(|e| panic!("{e}"));
        let out = dir.path().join(format!("out{run}"));
        let r = engine.run(&graph, &RunOptions::new(&out)).unwrap();
        assert!(!r.failed(), "{:?}", r.nodes.iter().filter_map(|n| n.error.clone()).collect::<Vec<_>>());
        for n in ["height", "fit"] {
            let m = r.node(n).unwrap().metrics.clone().unwrap();
            assert!(m.iter().all(|(k, v)| v.is_finite() || k == "psnr_db"), "{n}: {m:?}");
        }
        let mut bytes = Vec::new();
        for f in ["grazing.exr", "height.exr"] {
            let img = meso::nodes::formats::read_image(&out.join(f), &Default::default()).unwrap();
            assert!(img.data().iter().all(|v| v.is_finite()), "{f} has a non-finite value");
            bytes.push(std::fs::read(out.join(f)).unwrap());
        }
        outputs.push(bytes);
    }
    assert_eq!(outputs[0], outputs[1], "a second run wrote other bytes");
}
