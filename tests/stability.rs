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

/// A BTF of any size, channel count and one sampling for views and lights.
fn btf_sized(w: usize, h: usize, ch: usize, s: &Sampling, f: impl Fn(usize, usize, usize, usize) -> f32) -> Btf {
    let n = s.len();
    let mut data = Vec::with_capacity(ch * w * h * n * n);
    for c in 0..ch {
        for j in 0..w * h {
            for v in 0..n {
                for l in 0..n {
                    data.push(f(c, j, v, l));
                }
            }
        }
    }
    Btf::from_data(w, h, ch, s.clone(), s.clone(), data).unwrap()
}

/// `f` on a rayon pool of `threads` threads.
fn with_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(f)
}

type Mat3 = [[f64; 3]; 3];

/// Finite, orthonormal to 1e-9 and proper (det +1).
fn is_rotation(r: &Mat3) -> bool {
    let dot = |i: usize, j: usize| (0..3).map(|k| r[k][i] * r[k][j]).sum::<f64>();
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    r.iter().flatten().all(|x| x.is_finite())
        && (0..3).all(|i| (0..3).all(|j| (dot(i, j) - if i == j { 1.0 } else { 0.0 }).abs() < 1e-9))
        && (det - 1.0).abs() < 1e-9
}

/// Reflectance without features (constant; isotropic Lambertian, which no
/// twist changes), texels in total shadow and an all-zero BTF (so a zero
/// reference): `Align` gives finite rotations, the same at 1 and 2 threads;
/// shadowed texels have correlation 0 and one common frame, identical
/// texels identical frames.
#[test]
fn align_on_featureless_shadowed_and_zero_btfs_gives_finite_deterministic_frames() {
    use meso::nodes::align::{align_btf, AlignParams};
    let s = Sampling::rings(2, 70.0);
    let p = AlignParams { band: 4, rank: 2, iterations: 2, ..AlignParams::default() };
    let cos = |i: usize| s.vector(i)[2].max(0.0) as f32;
    let lit = |c: usize, v: usize, l: usize| (0.3 + 0.1 * c as f32) * cos(l) * (1.0 + 0.3 * s.vector(v)[0] as f32);
    let cases: Vec<(&str, Btf, Vec<usize>, bool)> = vec![
        ("constant", btf_sized(3, 2, 1, &s, |_, _, _, _| 0.5), vec![], true),
        ("isotropic Lambertian", btf_sized(3, 2, 3, &s, |c, _, _, l| (0.2 + 0.2 * c as f32) * cos(l)), vec![], true),
        (
            "texels in total shadow",
            btf_sized(3, 2, 3, &s, |c, j, v, l| if j == 1 || j == 4 { 0.0 } else { lit(c, v, l) }),
            vec![1, 4],
            false,
        ),
        ("all zero (zero reference)", btf_sized(3, 2, 3, &s, |_, _, _, _| 0.0), (0..6).collect(), true),
    ];
    for (name, btf, shadowed, uniform) in &cases {
        let (frames, a) = with_threads(1, || align_btf(btf, &p)).unwrap_or_else(|e| panic!("{name}: {e}"));
        let (_, b) = with_threads(2, || align_btf(btf, &p)).unwrap();
        assert_eq!(a.rotations, b.rotations, "{name}: other frames at 2 threads");
        assert_eq!(a.correlations, b.correlations, "{name}: other correlations at 2 threads");
        assert!(a.rotations.iter().all(is_rotation), "{name}: not a rotation: {:?}", a.rotations);
        assert!(a.correlations.iter().all(|c| c.is_finite()), "{name}: {:?}", a.correlations);
        for m in [frames.normal_map(), frames.tangent_map()] {
            assert!(m.data().iter().all(|x| x.is_finite()), "{name}: non-finite frame map");
        }
        for &j in shadowed {
            assert_eq!(a.correlations[j], 0.0, "{name}: texel {j}");
            assert_eq!(a.rotations[j], a.rotations[shadowed[0]], "{name}: shadowed texels differ");
        }
        if *uniform {
            assert!(a.rotations.iter().all(|r| *r == a.rotations[0]), "{name}: identical texels, other frames");
        }
    }
}

/// Rotated copies of one reflectance function with tilts at the poles of
/// the Euler parameterization (beta = 0, 1e-9, pi - 1e-9, pi, where alpha
/// and gamma are degenerate) and exact duplicates (ties between grid
/// maxima): the alignment recovers every rotation up to the common gauge,
/// the same at 1 and 2 threads.
#[test]
fn align_recovers_rotations_at_the_poles_and_with_tied_maxima() {
    use meso::nodes::align::{align_functions, AlignParams, ShFactors};
    use meso::nodes::rng::Rng;
    use meso::nodes::sh::wigner::{euler_zyz, mat_mul, nearest_rotation, real_wigner, rotation_angle, transpose};
    let p = AlignParams { band: 5, rank: 2, iterations: 3, max_tilt_deg: 180.0, ..AlignParams::default() };
    let mut rng = Rng::new(61);
    let n = (p.band + 1) * (p.band + 1);
    let decay = |i: usize| 1.0 / (1.0 + (i as f64).sqrt());
    let a = ShFactors {
        l_max: p.band,
        k: p.rank,
        view: (0..p.rank * n).map(|i| rng.normal() * decay(i % n)).collect(),
        light: (0..p.rank * n).map(|i| rng.normal() * decay(i % n)).collect(),
    };
    let pi = std::f64::consts::PI;
    let truth: Vec<Mat3> = [(0.0, 0.0, 0.0), (1.0, 1e-9, 2.0), (0.3, 0.4, 0.5), (2.0, pi - 1e-9, 1.0), (0.7, pi, 0.2)]
        .iter()
        .map(|&(al, be, ga)| euler_zyz(al, be, ga))
        .collect();
    let mut frames = truth.clone();
    frames.extend_from_slice(&truth[..2]); // duplicates: tied maxima must resolve identically
    let funcs: Vec<ShFactors> = frames.iter().map(|r| a.rotated(&real_wigner(p.band, r), false)).collect();
    let x = with_threads(1, || align_functions(&funcs, &p)).unwrap();
    let y = with_threads(2, || align_functions(&funcs, &p)).unwrap();
    assert_eq!(x.rotations, y.rotations, "other frames at 2 threads");
    assert!(x.rotations.iter().all(is_rotation));
    assert_eq!(x.rotations[5], x.rotations[0]);
    assert_eq!(x.rotations[6], x.rotations[1]);
    // frames are defined up to one rotation G: compare R_found = R_true G
    let mut m = [[0.0; 3]; 3];
    for (f, t) in x.rotations.iter().zip(&frames) {
        let d = mat_mul(&transpose(t), f);
        (0..9).for_each(|k| m[k / 3][k % 3] += d[k / 3][k % 3]);
    }
    let g = nearest_rotation(&m);
    for (i, (f, t)) in x.rotations.iter().zip(&frames).enumerate() {
        let e = rotation_angle(&mat_mul(&transpose(&mat_mul(t, &g)), f));
        assert!(e < 1e-4, "copy {i}: frame error {e} rad");
    }
}

/// `Align` as a node on a flat Lambertian `Synth` (isotropic, featureless):
/// the node runs, its metrics are finite and a second run gives the same
/// frames and aligned BTF.
#[test]
fn the_align_node_on_a_featureless_btf_runs_and_is_deterministic() {
    let recipe = r#"Recipe(version: 2, nodes: {
        "btf": Synth(width: 4, height: 4, brdf: Lambertian(albedo: (0.5, 0.4, 0.3)),
            views: Rings(rings: 2, max_theta_deg: 60.0), lights: Rings(rings: 2, max_theta_deg: 70.0)),
        "align": Align(btf: "btf", band: 4, rank: 2, iterations: 2),
        "save": SaveBtf(btf: "align.aligned", path: "aligned.btf"),
    }, outputs: ["save", "align.metrics"])"#;
    let (_dir, reports, outs) = run_twice(recipe);
    for r in &reports {
        let m = r.node("align").unwrap().metrics.clone().unwrap();
        assert!(m.iter().all(|(_, v)| v.is_finite()), "{m:?}");
    }
    let saved: Vec<Vec<u8>> = outs.iter().map(|o| std::fs::read(o.join("aligned.btf")).unwrap()).collect();
    assert_eq!(saved[0], saved[1], "a second run wrote another aligned BTF");
}

/// Runs a recipe twice in fresh output directories (no cache); panics on a
/// failed node. Returns the directory (removed on drop), the reports and
/// the output directories.
fn run_twice(recipe: &str) -> (tempfile::TempDir, Vec<meso::engine::RunReport>, Vec<std::path::PathBuf>) {
    use meso::engine::{Engine, Registry, RunOptions};
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    let path = dir.join("r.ron");
    std::fs::write(&path, recipe).unwrap();
    let (mut reports, mut outs) = (Vec::new(), Vec::new());
    for run in 0..2 {
        let mut reg = Registry::new();
        meso::nodes::register(&mut reg);
        let engine = Engine::new(reg);
        let graph = engine.load(&path).unwrap_or_else(|e| panic!("{e}"));
        let out = dir.join(format!("out{run}"));
        let r = engine.run(&graph, &RunOptions::new(&out)).unwrap();
        assert!(!r.failed(), "{:?}", r.nodes.iter().filter_map(|n| n.error.clone()).collect::<Vec<_>>());
        reports.push(r);
        outs.push(out);
    }
    (tmp, reports, outs)
}

/// Interpolation between two BTFs along `t` (weights `[1 - t, t]`): the
/// endpoints are the inputs bit for bit, `t` outside [0, 1] is a negative
/// weight (an error unless extrapolation is allowed, then the exact affine
/// combination), identical and constant materials blend to themselves,
/// aligned (identity maps) equals naive, and 1 and 2 threads agree.
#[test]
fn interpolation_endpoints_extrapolation_identical_and_constant_materials() {
    use meso::nodes::analogy::CoordMap;
    use meso::nodes::interpolate::{
        blend_aligned, blend_naive, resolve_weights, Aligned, InterpolateError, WeightOptions, WeightSpec,
    };
    use meso::nodes::BtfSource as Reflectance;
    let budget = 1 << 26;
    let a = btf_of(|c, j, v, l| 0.1 + 0.05 * (c + j % 5 + v * l) as f32);
    let b = btf_of(|c, j, v, l| 0.9 - 0.07 * ((c * 3 + j + v + 2 * l) % 7) as f32);
    let blend = |x: &Btf, y: &Btf, t: f64, opts: &WeightOptions| -> Result<Btf, InterpolateError> {
        let w = resolve_weights(&WeightSpec::Weights(vec![1.0 - t, t]), opts, 2)?;
        let mats: [&dyn Reflectance; 2] = [x, y];
        let inputs: Vec<(&dyn Reflectance, f64)> = w.iter().map(|c| (mats[c.index], c.weight)).collect();
        blend_naive(&inputs, budget)
    };
    let opts = WeightOptions::default();
    assert_eq!(bits(blend(&a, &b, 0.0, &opts).unwrap().data()), bits(a.data()), "t = 0 is not the first BTF");
    assert_eq!(bits(blend(&a, &b, 1.0, &opts).unwrap().data()), bits(b.data()), "t = 1 is not the second BTF");
    for t in [-0.5, 1.5] {
        match blend(&a, &b, t, &opts) {
            Err(InterpolateError::Negative { value, .. }) => assert!(value < 0.0),
            other => panic!("t = {t} must be refused as a negative weight: {:?}", other.map(|_| ())),
        }
        let ext = WeightOptions { allow_negative: true, ..WeightOptions::default() };
        let r = blend(&a, &b, t, &ext).unwrap();
        for ((x, y), z) in a.data().iter().zip(b.data()).zip(r.data()) {
            let want = (1.0 - t) * *x as f64 + t * *y as f64;
            assert!((*z as f64 - want).abs() <= 1e-6 * want.abs().max(1.0), "t = {t}: {z} vs {want}");
        }
    }
    for t in [f64::NAN, f64::INFINITY] {
        assert!(matches!(blend(&a, &b, t, &opts), Err(InterpolateError::NonFinite { .. })), "t = {t}");
    }
    // identical materials: the blend is the material (f64 sums, one rounding)
    let same = blend(&a, &a, 0.3, &opts).unwrap();
    for (x, y) in same.data().iter().zip(a.data()) {
        assert!((x - y).abs() <= f32::EPSILON * y.abs(), "{x} vs {y}");
    }
    // constant materials: 0.75 * 0.2 + 0.25 * 0.8 = 0.35 everywhere
    let (c1, c2) = (btf_of(|_, _, _, _| 0.2), btf_of(|_, _, _, _| 0.8));
    let c = blend(&c1, &c2, 0.25, &opts).unwrap();
    assert!(c.data().iter().all(|x| (x - 0.35).abs() < 1e-6), "{:?}", &c.data()[..4]);
    // aligned through identity maps is the naive blend; threads do not matter
    let id = CoordMap::identity(W, H);
    let aligned = |threads| {
        with_threads(threads, || {
            let inputs =
                [Aligned { material: &a, map: &id, weight: 0.6 }, Aligned { material: &b, map: &id, weight: 0.4 }];
            blend_aligned(&inputs, budget).unwrap()
        })
    };
    let (x1, x2) = (aligned(1), aligned(2));
    assert_eq!(bits(x1.data()), bits(x2.data()));
    let pair: [(&dyn Reflectance, f64); 2] = [(&a, 0.6), (&b, 0.4)];
    let naive = blend_naive(&pair, budget).unwrap();
    assert_eq!(bits(x1.data()), bits(naive.data()));
}

/// Inputs that cannot be blended are refused by name: other sizes (naive),
/// channels or samplings, maps of another size, no input, weights of the
/// wrong count.
#[test]
fn interpolation_of_mismatched_inputs_is_a_clear_error() {
    use meso::nodes::analogy::CoordMap;
    use meso::nodes::interpolate::{
        blend_aligned, blend_naive, resolve_weights, Aligned, InterpolateError, WeightOptions, WeightSpec,
    };
    use meso::nodes::BtfSource as Reflectance;
    let budget = 1 << 26;
    let a = btf_of(|_, j, _, _| j as f32 * 0.01);
    let (views, lights) = samplings();
    let n = views.len() * lights.len();
    let small = Btf::from_data(2, 2, 3, views.clone(), lights.clone(), vec![0.5; 2 * 2 * 3 * n]).unwrap();
    let grey = Btf::from_data(W, H, 1, views.clone(), lights.clone(), vec![0.5; W * H * n]).unwrap();
    let other = Sampling::rings(2, 60.0);
    let m = views.len() * other.len();
    let resampled = Btf::from_data(W, H, 3, views, other, vec![0.5; W * H * 3 * m]).unwrap();
    let naive = |y: &dyn Reflectance| {
        let pair: [(&dyn Reflectance, f64); 2] = [(&a, 0.5), (y, 0.5)];
        blend_naive(&pair, budget)
    };
    assert!(matches!(naive(&small), Err(InterpolateError::Size { index: 1, got_w: 2, got_h: 2, .. })));
    assert!(matches!(naive(&grey), Err(InterpolateError::Mismatch { index: 1, what: "channels", .. })));
    let e = naive(&resampled).expect_err("another light sampling accepted");
    assert!(matches!(e, InterpolateError::Mismatch { what: "light sampling", .. }), "{e}");
    assert!(e.to_string().contains("resample"), "{e}");
    assert!(matches!(blend_naive(&[], budget), Err(InterpolateError::NoInputs)));
    let (m0, m1) = (CoordMap::identity(W, H), CoordMap::identity(2, 2));
    let inputs = [Aligned { material: &a, map: &m0, weight: 0.5 }, Aligned { material: &a, map: &m1, weight: 0.5 }];
    assert!(matches!(blend_aligned(&inputs, budget), Err(InterpolateError::MapSource { index: 1, .. })));
    let e = resolve_weights(&WeightSpec::Weights(vec![1.0]), &WeightOptions::default(), 2).unwrap_err();
    assert_eq!(e, InterpolateError::Count { what: "weights", want: 2, got: 1 });
    let e = resolve_weights(
        &WeightSpec::Weights(vec![1.0, -1.0]),
        &WeightOptions { allow_negative: true, ..Default::default() },
        2,
    )
    .unwrap_err();
    assert!(matches!(e, InterpolateError::ZeroSum { .. }), "{e}");
}

/// The shared material database on identical, constant and zero materials:
/// finite, deterministic (1 and 2 threads), reconstructing constant
/// materials exactly; mismatched materials and absent indices are errors.
#[test]
fn material_db_of_identical_constant_and_mismatched_materials() {
    use meso::nodes::interpolate::{DbParams, InterpolateError, MaterialDb};
    use meso::nodes::BtfSource as Reflectance;
    let p = DbParams { eigen: 4, clusters: 3, rank: 1, iterations: 4, seed: 2 };
    let a = btf_of(|c, j, v, l| 0.2 + 0.03 * ((c + 2 * j + v * 3 + l) % 9) as f32);
    let k = btf_of(|_, _, _, _| 0.4);
    let z = btf_of(|_, _, _, _| 0.0);
    let texel = |m: &dyn Reflectance, j: usize| {
        let mut out = vec![0f32; m.channels() * m.views().len() * m.lights().len()];
        m.read_texels(j, 1, &mut out).unwrap();
        out
    };
    for (name, mats) in [("identical", vec![&a, &a]), ("constant", vec![&k, &k]), ("zero and constant", vec![&z, &k])] {
        let refs: Vec<&dyn Reflectance> = mats.iter().map(|m| *m as &dyn Reflectance).collect();
        let d1 = with_threads(1, || MaterialDb::build(&refs, &p)).unwrap_or_else(|e| panic!("{name}: {e}"));
        let d2 = with_threads(2, || MaterialDb::build(&refs, &p)).unwrap();
        assert!(d1 == d2, "{name}: another database at 2 threads");
        for (i, m) in mats.iter().enumerate() {
            let dm = d1.material(i).unwrap();
            for j in 0..W * H {
                let (got, want) = (texel(&dm, j), texel(*m, j));
                assert!(got.iter().all(|x| x.is_finite()), "{name}: non-finite");
                if name != "identical" {
                    let err = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0f32, f32::max);
                    assert!(err < 1e-5, "{name}: material {i} texel {j} off by {err}");
                }
            }
        }
        // identical inputs give identical stored materials
        if name == "identical" {
            let (m0, m1) = (d1.material(0).unwrap(), d1.material(1).unwrap());
            assert!((0..W * H).all(|j| texel(&m0, j) == texel(&m1, j)), "{name}: the two copies differ");
        }
        assert!(matches!(d1.material(2), Err(InterpolateError::NoMaterial { index: 2, count: 2 })));
    }
    let grey = Btf::from_data(W, H, 1, a.views().clone(), a.lights().clone(), vec![0.5; W * H * a.angular()]).unwrap();
    let mixed: [&dyn Reflectance; 2] = [&a, &grey];
    assert!(matches!(MaterialDb::build(&mixed, &p), Err(InterpolateError::Mismatch { what: "channels", .. })));
    assert!(matches!(MaterialDb::build(&[], &p), Err(InterpolateError::NoInputs)));
    assert!(matches!(
        MaterialDb::build(&mixed[..1], &DbParams { clusters: 0, ..p.clone() }),
        Err(InterpolateError::Param { name: "clusters", .. })
    ));
}

/// Crack patterns with no site, one site, coincident sites and a zero or
/// broken density: finite heights (<= 0, flat without sites), the same at
/// 1 and 2 threads, or the documented error.
#[test]
fn crack_patterns_with_zero_one_and_coincident_sites_and_zero_density() {
    use meso::nodes::crack::{generate, render, CrackError, CrackParams, ScaleParams, Site};
    let params = |sites: usize| CrackParams {
        width: 24,
        height: 16,
        seed: 5,
        scales: vec![ScaleParams { sites, ..ScaleParams::default() }],
        ..CrackParams::default()
    };
    let check = |name: &str, img: &meso::nodes::Image| {
        assert!(img.data().iter().all(|h| h.is_finite() && *h <= 0.0), "{name}: heights outside (-inf, 0]");
    };
    for sites in [0, 1, 2] {
        let p = params(sites);
        let x = with_threads(1, || generate(&p, None)).unwrap_or_else(|e| panic!("{sites} sites: {e}"));
        let y = with_threads(2, || generate(&p, None)).unwrap();
        assert_eq!(x, y, "{sites} sites: another pattern at 2 threads");
        assert_eq!(x.sites.len(), sites);
        check(&format!("{sites} sites"), &x.height);
        if sites == 0 {
            assert!(x.height.data().iter().all(|h| *h == 0.0), "no site, yet cracks");
        }
    }
    // coincident sites (two identical point sites, a polyline folded onto
    // itself): cells of zero area between them, still a finite height field
    let p = params(3);
    let at = [7.25, 5.5];
    for sites in [
        vec![Site::new(0, vec![at]), Site::new(0, vec![at]), Site::new(0, vec![[18.0, 10.0]])],
        vec![Site::new(0, vec![at, at, at]), Site::new(0, vec![[3.0, 3.0], at, [3.0, 3.0]])],
        vec![Site::new(0, vec![at]); 3],
    ] {
        let x = with_threads(1, || render(&sites, &p)).unwrap();
        let y = with_threads(2, || render(&sites, &p)).unwrap();
        assert_eq!(bits(x.data()), bits(y.data()), "coincident sites: another height at 2 threads");
        check("coincident sites", &x);
    }
    // a density that is zero everywhere cannot place a site; a broken one is named
    let zero = meso::nodes::Image::from_data(8, 8, 1, vec![0.0; 64]);
    assert_eq!(generate(&params(4), Some(&zero)).unwrap_err(), CrackError::ZeroDensity);
    // without sites the density is never sampled: a flat field, or the same refusal
    match generate(&params(0), Some(&zero)) {
        Ok(x) => assert!(x.height.data().iter().all(|h| *h == 0.0), "no site, yet cracks"),
        Err(e) => assert_eq!(e, CrackError::ZeroDensity),
    }
    let mut nan = zero.clone();
    nan.data_mut()[9] = f32::NAN;
    assert!(matches!(generate(&params(4), Some(&nan)), Err(CrackError::BadDensity { x: 1, y: 1, .. })));
}

/// `Height` on a BTF that is zero everywhere (nothing lit) and on a
/// constant one (no shading): finite features; the zero BTF gives a flat
/// height field of +z normals with every texel marked unreliable, a
/// constant BTF one normal for all texels; 1 and 2 threads agree.
#[test]
fn height_of_zero_and_constant_btfs_is_flat_and_finite() {
    use meso::nodes::height::{derived_features, height_features, photometric_stereo, HeightParams};
    let s = Sampling::rings(2, 60.0);
    let p = HeightParams { sh_order: 2, occlusion_azimuths: 6, occlusion_elevations: 3, ..HeightParams::default() };
    for (name, value) in [("zero", 0.0f32), ("constant", 0.5)] {
        let btf = btf_sized(5, 4, 3, &s, |_, _, _, _| value);
        let x = with_threads(1, || height_features(&btf, &p)).unwrap_or_else(|e| panic!("{name}: {e}"));
        let y = with_threads(2, || height_features(&btf, &p)).unwrap();
        assert!(x == y, "{name}: other features at 2 threads");
        assert!(x.features.data().iter().all(|v| v.is_finite()), "{name}: non-finite features");
        assert!(x.photometric.data().iter().all(|v| v.is_finite()), "{name}: non-finite normals");
        assert!(x.metrics.0.values().all(|v| v.is_finite()), "{name}: {:?}", x.metrics);
        let ps = photometric_stereo(&btf, &p).unwrap();
        assert!(ps.normals.iter().all(|n| *n == ps.normals[0]), "{name}: texels alike, normals not");
        if value == 0.0 {
            assert_eq!(x.metrics.get("texels_unreliable"), Some(20.0));
            assert!(ps.normals.iter().all(|n| *n == [0.0, 0.0, 1.0]));
            let hmin = x.metrics.get("height_min").unwrap();
            assert_eq!((hmin, x.metrics.get("height_max").unwrap()), (0.0, 0.0), "{name}: not flat");
        }
    }
    // a constant height field: +z normals, nothing occluded
    let (f, m) = derived_features(&[0.0; 20], 5, 4, &p).unwrap();
    let c = f.channels();
    for j in 0..20 {
        assert_eq!(&f.data()[j * c + 1..j * c + 4], &[0.0, 0.0, 1.0], "texel {j}");
    }
    let vis = m.get("occlusion_mean_visibility").unwrap();
    assert!((vis - 1.0).abs() < 1e-9, "a flat field occludes: {vis}");
}

/// Colour transforms sample by sample over 1e-6..1e6 (and zero): finite,
/// inverted to the documented precision; decorrelation of huge-range data
/// is the same at 1 and 2 threads; models that need RGB refuse one channel.
#[test]
fn decorrelation_round_trips_hdr_colours_and_refuses_grey_for_rgb_models() {
    use meso::nodes::decorrelate::{DecorrelateError, LOG_EPSILON};
    let hdr = btf_of(|c, j, v, l| 10f32.powi(((j * 5 + v * 3 + l + c * 7) % 13) as i32 - 6));
    for model in [ColourModel::Rgb, ColourModel::Yuv, ColourModel::Pca, ColourModel::LogLumaChroma] {
        let a = with_threads(1, || decorrelate(&hdr, model)).unwrap();
        let b = with_threads(2, || decorrelate(&hdr, model)).unwrap();
        assert_eq!(bits(a.btf.data()), bits(b.btf.data()), "{model:?}: other values at 2 threads");
        assert_eq!(a.transform, b.transform);
        let plane = hdr.texels() * hdr.angular();
        let (src, out) = (hdr.data(), a.btf.data());
        for i in 0..plane {
            let rgb = [src[i], src[plane + i], src[2 * plane + i]];
            let mut c = [out[i], out[plane + i], out[2 * plane + i]];
            assert!(c.iter().all(|x| x.is_finite()), "{model:?}: {c:?} from {rgb:?}");
            a.transform.inverse(&mut c);
            // f32 rounding of values up to 1e6 spread into every channel by
            // the linear models; the log model's epsilon adds LOG_EPSILON
            // (PCA subtracts the mean, so its error scales with the largest value)
            let scale = if model == ColourModel::Pca { 1e6 } else { rgb.iter().fold(0f32, |m, x| m.max(*x)) };
            let tol = 1e-5 * scale + if model == ColourModel::LogLumaChroma { 4.0 * LOG_EPSILON } else { 0.0 };
            for (x, y) in c.iter().zip(&rgb) {
                assert!((x - y).abs() <= tol, "{model:?}: {rgb:?} came back as {c:?}");
            }
        }
    }
    let (views, lights) = samplings();
    let n = views.len() * lights.len();
    let grey = Btf::from_data(W, H, 1, views, lights, vec![0.5; W * H * n]).unwrap();
    assert!(decorrelate(&grey, ColourModel::Rgb).is_ok());
    for model in [ColourModel::Yuv, ColourModel::Pca, ColourModel::LogLumaChroma] {
        assert_eq!(decorrelate(&grey, model).unwrap_err(), DecorrelateError::NeedsRgb { model, channels: 1 });
    }
}

/// `CrackMorph` and `CrackFit` on degenerate patterns: a morph between no
/// sites and some (every site fades in), a pattern morphed with itself
/// (the same field at every t), t outside [0, 1]; fitting a flat, a
/// constant-slope and a non-finite height map. Finite, deterministic
/// results or a clear error.
#[test]
fn crack_morph_and_fit_of_empty_identical_and_flat_patterns() {
    use meso::nodes::crack::{fit, generate, morph, CrackError, CrackParams, FitParams, MorphParams, ScaleParams};
    let params = |sites: usize, seed: u64| CrackParams {
        width: 32,
        height: 24,
        seed,
        scales: vec![ScaleParams { sites, ..ScaleParams::default() }],
        ..CrackParams::default()
    };
    let none = generate(&params(0, 1), None).unwrap();
    let some = generate(&params(12, 2), None).unwrap();
    let mp = MorphParams::default();
    for t in [0.0, 0.25, 0.5, 1.0] {
        let a = with_threads(1, || morph(&none, &some, t, &mp)).unwrap_or_else(|e| panic!("t = {t}: {e}"));
        let b = with_threads(2, || morph(&none, &some, t, &mp)).unwrap();
        assert_eq!(bits(a.height.data()), bits(b.height.data()), "t = {t}: another field at 2 threads");
        assert!(a.height.data().iter().all(|h| h.is_finite()), "t = {t}: non-finite height");
        let same = morph(&some, &some, t, &mp).unwrap();
        let diff = rel_rms(same.height.data(), some.height.data());
        assert!(diff < 1e-6, "t = {t}: a pattern morphed with itself moved by {diff}");
    }
    assert_eq!(bits(morph(&none, &some, 0.0, &mp).unwrap().height.data()), bits(none.height.data()));
    assert_eq!(bits(morph(&none, &some, 1.0, &mp).unwrap().height.data()), bits(some.height.data()));
    for t in [-0.5, 1.5, f64::NAN] {
        assert!(morph(&none, &some, t, &mp).is_err(), "t = {t} accepted");
    }

    let fp = FitParams::default();
    let flat = meso::nodes::Image::from_data(32, 24, 1, vec![0.0; 32 * 24]);
    let slope = meso::nodes::Image::from_data(32, 24, 1, (0..32 * 24).map(|j| (j % 32) as f32 * 0.01).collect());
    for (name, img) in [("flat", &flat), ("slope", &slope)] {
        match fit(img, &fp) {
            Ok(f) => {
                assert!(f.correlation.is_finite(), "{name}: correlation {}", f.correlation);
                assert!(f.pattern.height.data().iter().all(|h| h.is_finite()), "{name}: non-finite fitted field");
                let again = fit(img, &fp).unwrap();
                assert_eq!(
                    bits(f.pattern.height.data()),
                    bits(again.pattern.height.data()),
                    "{name}: not deterministic"
                );
            }
            Err(e) => assert!(!e.to_string().is_empty(), "{name}"),
        }
    }
    let mut nan = flat.clone();
    nan.data_mut()[40] = f32::NAN;
    assert!(matches!(fit(&nan, &fp), Err(CrackError::NonFinite { index: 40, .. })));
}

/// `ApplyMap` edges: the identity map returns the source bit for bit, a map
/// to a smaller target gathers, and a source of the wrong size is refused
/// with a clear error rather than read out of bounds.
#[test]
fn coordinate_maps_identity_smaller_targets_and_wrong_sources() {
    use meso::nodes::analogy::{apply_to_btf, apply_to_image, CoordMap};
    let img = pattern(6, 4, |x, y| (x * 10 + y) as f32);
    let id = CoordMap::identity(6, 4);
    assert_eq!(apply_to_image(&id, &img).unwrap(), img);
    // a 2x1 target reading texels (5, 3) and (0, 0)
    let small = CoordMap::new(2, 1, 6, 4, vec![5, 3, 0, 0]);
    let out = apply_to_image(&small, &img).unwrap();
    assert_eq!(out.data(), &[53.0, 0.0]);
    let wrong = pattern(5, 4, |_, _| 1.0);
    let err = apply_to_image(&id, &wrong).unwrap_err();
    assert!(!err.to_string().is_empty());
    let (v, _) = samplings();
    let btf = btf_sized(3, 3, 1, &v, |_, _, _, _| 0.5);
    assert!(apply_to_btf(&id, &btf).is_err(), "a 3x3 BTF through a 6x4 map");
    let same = apply_to_btf(&CoordMap::identity(3, 3), &btf).unwrap();
    assert_eq!(bits(same.channel(0)), bits(btf.channel(0)));
}
