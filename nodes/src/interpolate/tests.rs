//! Interpolation against ground truth. Rendering is linear in the BRDF, so
//! BTFs synthesized with BRDFs f_i on their own height fields H_i, aligned to
//! a common height field H and blended with weights w_i, should match
//! `Synth(H, sum w_i f_i)`; the naive per-texel blend should not. Plus the
//! weight rules, the stiff cases and the material database.

use super::*;
use crate::analogy::{
    apply_to_btf, btf_features, height_features, prepare_source, synthesize as analogy, AnalogyParams,
    BtfFeatureMethod, CoordMap,
};
use crate::crack::{generate, CrackParams, ScaleParams};
use crate::factorize::{factorize_btf, rmse, FactorizeParams, Method, Rank};
use crate::image::Image;
use crate::render::{render, Light, RenderParams, Shape};
use crate::synth::{synthesize as synth, Brdf, SynthInputs, SynthParams};
use crate::{Btf, Direction, Sampling};

const BUDGET: u64 = 1 << 30;

fn w(v: &[f64]) -> WeightSpec {
    WeightSpec::Weights(v.to_vec())
}

fn weights_of(c: &[Contribution]) -> Vec<(usize, f64)> {
    c.iter().map(|c| (c.index, c.weight)).collect()
}

#[test]
fn weights_are_normalised_thresholded_and_checked() {
    let o = WeightOptions::default();
    assert_eq!(weights_of(&resolve_weights(&w(&[2.0, 1.0, 1.0]), &o, 3).unwrap()), [(0, 0.5), (1, 0.25), (2, 0.25)]);
    // 0.005 of the total is below the 1% threshold: skipped, the rest renormalised.
    let r = resolve_weights(&w(&[0.6, 0.005, 0.395]), &o, 3).unwrap();
    assert_eq!(r.iter().map(|c| c.index).collect::<Vec<_>>(), [0, 2]);
    assert!((r[0].weight - 0.6 / 0.995).abs() < 1e-15 && (r[1].weight - 0.395 / 0.995).abs() < 1e-15);
    // A single input gets weight 1 whatever its raw weight.
    assert_eq!(weights_of(&resolve_weights(&w(&[0.3]), &o, 1).unwrap()), [(0, 1.0)]);
    // Without normalisation the weights are used as given.
    let raw = WeightOptions { normalize: false, ..o.clone() };
    assert_eq!(weights_of(&resolve_weights(&w(&[0.3, 0.2]), &raw, 2).unwrap()), [(0, 0.3), (1, 0.2)]);
}

#[test]
fn nan_negative_zero_sum_and_miscounted_weights_are_clear_errors() {
    let o = WeightOptions::default();
    let neg = WeightOptions { allow_negative: true, ..o.clone() };
    let raw = WeightOptions { allow_negative: true, normalize: false, ..o.clone() };
    let e = |s: &WeightSpec, o: &WeightOptions, n| resolve_weights(s, o, n).unwrap_err();
    let nan = e(&w(&[0.5, f64::NAN]), &o, 2);
    assert!(matches!(nan, InterpolateError::NonFinite { index: 1, value } if value.is_nan()), "{nan}");
    assert!(matches!(e(&w(&[0.5, f64::INFINITY]), &o, 2), InterpolateError::NonFinite { index: 1, .. }));
    assert_eq!(e(&w(&[0.5, -0.5, 1.0]), &o, 3), InterpolateError::Negative { index: 1, value: -0.5 });
    assert_eq!(e(&w(&[1.0, -1.0]), &neg, 2), InterpolateError::ZeroSum { sum: 0.0, abs: 2.0 });
    assert_eq!(e(&w(&[0.0, 0.0]), &o, 2), InterpolateError::AllZero);
    assert_eq!(e(&w(&[1.0]), &o, 2), InterpolateError::Count { what: "weights", want: 2, got: 1 });
    assert_eq!(e(&w(&[]), &o, 0), InterpolateError::NoInputs);
    let t = WeightOptions { threshold: 1.0, ..o.clone() };
    assert!(matches!(e(&w(&[1.0]), &t, 1), InterpolateError::Param { name: "threshold", .. }));
    // Negative weights extrapolate when allowed: 2 A - B keeps sum 1.
    assert_eq!(weights_of(&resolve_weights(&w(&[2.0, -1.0]), &neg, 2).unwrap()), [(0, 2.0), (1, -1.0)]);
    // A difference of materials without normalisation.
    assert_eq!(weights_of(&resolve_weights(&w(&[1.0, -1.0]), &raw, 2).unwrap()), [(0, 1.0), (1, -1.0)]);
}

#[test]
fn trait_sliders_weigh_materials_by_their_distance_in_trait_space() {
    // Traits (gloss, red): material 0 glossy, 1 red, 2 matte and green.
    let scores = vec![vec![1.0, 0.0], vec![0.0, 1.0], vec![-1.0, -1.0]];
    let spec = |sliders: Vec<f64>| WeightSpec::Traits { scores: scores.clone(), sliders, width: 0.5 };
    let o = WeightOptions { threshold: 0.0, ..Default::default() };
    let r = resolve_weights(&spec(vec![1.0, 0.0]), &o, 3).unwrap();
    // Kernel values exp(-d^2 / 0.5): d^2 = 0, 2, 5.
    let k = [1.0, (-4.0f64).exp(), (-10.0f64).exp()];
    let s: f64 = k.iter().sum();
    for (c, kk) in r.iter().zip(k) {
        assert!((c.weight - kk / s).abs() < 1e-14, "{r:?}");
    }
    // Sliders half way between glossy and red weigh the two equally.
    let r = resolve_weights(&spec(vec![0.5, 0.5]), &o, 3).unwrap();
    assert!((r[0].weight - r[1].weight).abs() < 1e-15 && r[2].weight < r[0].weight);
    let bad = WeightSpec::Traits { scores: vec![vec![1.0], vec![0.0, 1.0]], sliders: vec![0.0, 0.0], width: 1.0 };
    assert_eq!(resolve_weights(&bad, &o, 2).unwrap_err(), InterpolateError::Traits { index: 0, want: 2, got: 1 });
    let nan = WeightSpec::Traits { scores: vec![vec![f64::NAN]], sliders: vec![0.0], width: 1.0 };
    assert!(matches!(resolve_weights(&nan, &o, 1).unwrap_err(), InterpolateError::Param { name: "scores", .. }));
}

/// A small BTF whose every sample is a distinct function of its indices.
fn ramp(w: usize, h: usize, views: Sampling, scale: f32) -> Btf {
    let mut b = Btf::zeros(w, h, 2, views, Sampling::rings(1, 40.0), BUDGET).unwrap();
    b.data_mut().iter_mut().enumerate().for_each(|(i, v)| *v = scale * (1.0 + (i as f32 * 0.37).sin()));
    b
}

#[test]
fn aligned_and_naive_blends_match_a_direct_computation() {
    let (a, b) = (ramp(4, 3, Sampling::rings(1, 40.0), 1.0), ramp(5, 2, Sampling::rings(1, 40.0), 2.0));
    // Maps onto a 3 x 3 target: a reversed order of a's texels, b's first row repeated.
    let ca: Vec<u32> = (0..9).flat_map(|j| [(11 - j) as u32 % 4, (11 - j) as u32 / 4]).collect();
    let cb: Vec<u32> = (0..9).flat_map(|j| [(j % 5) as u32, 0]).collect();
    let (ma, mb) = (CoordMap::new(3, 3, 4, 3, ca), CoordMap::new(3, 3, 5, 2, cb));
    let out = blend_aligned(
        &[Aligned { material: &a, map: &ma, weight: 0.25 }, Aligned { material: &b, map: &mb, weight: 0.75 }],
        BUDGET,
    )
    .unwrap();
    let (ga, gb) = (apply_to_btf(&ma, &a).unwrap(), apply_to_btf(&mb, &b).unwrap());
    for ((o, x), y) in out.data().iter().zip(ga.data()).zip(gb.data()) {
        assert_eq!(*o, (0.25 * *x as f64 + 0.75 * *y as f64) as f32);
    }
    // One input with weight 1 is exactly the gathered BTF.
    assert_eq!(blend_aligned(&[Aligned { material: &a, map: &ma, weight: 1.0 }], BUDGET).unwrap(), ga);
    let c = ramp(4, 3, Sampling::rings(1, 40.0), 3.0);
    let naive = blend_naive(&[(&a, 0.5), (&c, 0.5)], BUDGET).unwrap();
    for ((o, x), y) in naive.data().iter().zip(a.data()).zip(c.data()) {
        assert_eq!(*o, (0.5 * *x as f64 + 0.5 * *y as f64) as f32);
    }
}

#[test]
fn different_sizes_samplings_and_maps_are_resampled_or_refused_clearly() {
    let a = ramp(4, 3, Sampling::rings(1, 40.0), 1.0);
    let b = ramp(5, 2, Sampling::rings(1, 40.0), 1.0);
    let other = ramp(4, 3, Sampling::rings(2, 40.0), 1.0);
    assert_eq!(
        blend_naive(&[(&a, 0.5), (&b, 0.5)], BUDGET).unwrap_err(),
        InterpolateError::Size { index: 1, want_w: 4, want_h: 3, got_w: 5, got_h: 2 }
    );
    let e = blend_naive(&[(&a, 0.5), (&other, 0.5)], BUDGET).unwrap_err();
    assert!(matches!(&e, InterpolateError::Mismatch { index: 1, what: "view sampling", .. }), "{e}");
    assert!(e.to_string().contains("`rings1` (7 directions)") && e.to_string().contains("`rings2` (19 directions)"));
    let (ia, ib) = (CoordMap::identity(4, 3), CoordMap::identity(5, 2));
    // A map that reads a source of another size than its BTF.
    let e = blend_aligned(&[Aligned { material: &b, map: &ia, weight: 1.0 }], BUDGET).unwrap_err();
    assert_eq!(e, InterpolateError::MapSource { index: 0, map_w: 4, map_h: 3, btf_w: 5, btf_h: 2 });
    // Maps towards different targets.
    let e = blend_aligned(
        &[Aligned { material: &a, map: &ia, weight: 0.5 }, Aligned { material: &b, map: &ib, weight: 0.5 }],
        BUDGET,
    )
    .unwrap_err();
    assert_eq!(e, InterpolateError::MapTarget { index: 1, want_w: 4, want_h: 3, got_w: 5, got_h: 2 });
    assert_eq!(blend_naive(&[], BUDGET).unwrap_err(), InterpolateError::NoInputs);
    let mut nan = a.clone();
    nan.data_mut()[5] = f32::NAN;
    assert!(matches!(blend_naive(&[(&nan, 1.0)], BUDGET).unwrap_err(), InterpolateError::Btf(_)));
}

// ---- ground truth on synthetic leathers ----

const SIZE: usize = 64;
const DEPTH: f64 = 2.0;

/// One scale of cracks 2 texels wide: finer cracks than the analogy can place
/// to the texel are averaged away by any blend of several maps (the sweep
/// below shows the gradient energy falling with the crack width).
fn crack(seed: u64, sites: usize) -> Image {
    crack_with(seed, sites, 2.0, 0.0, 1.0)
}

fn crack_with(seed: u64, sites: usize, width: f64, fine: f64, fine_width: f64) -> Image {
    let p = CrackParams {
        width: SIZE,
        height: SIZE,
        seed,
        scales: vec![
            ScaleParams { sites, crack_width: width, ..Default::default() },
            ScaleParams { sites: 4 * sites, amount: fine, crack_width: fine_width, ..Default::default() },
        ],
        ..Default::default()
    };
    generate(&p, None).unwrap().height
}

fn sampling() -> Sampling {
    Sampling::rings(1, 50.0)
}

fn leather(h: &Image, brdf: Brdf) -> Btf {
    let mut p = SynthParams::new(SIZE, SIZE, brdf);
    p.depth = DEPTH;
    p.flat = false;
    synth(&SynthInputs { height: h, tangents: None, albedo: None }, &sampling(), &sampling(), &p).unwrap().btf
}

fn brdfs() -> Vec<Brdf> {
    vec![
        Brdf::Mix(vec![
            (1.0, Brdf::Lambertian { albedo: [0.7, 0.25, 0.15] }),
            (1.0, Brdf::Ward { specular: [0.05, 0.05, 0.05], alpha_x: 0.3, alpha_y: 0.3 }),
        ]),
        Brdf::Mix(vec![
            (1.0, Brdf::Lambertian { albedo: [0.35, 0.33, 0.3] }),
            (1.0, Brdf::Ggx { specular: [0.3, 0.3, 0.3], roughness: 0.25 }),
        ]),
        Brdf::Mix(vec![
            (1.0, Brdf::Lambertian { albedo: [0.45, 0.3, 0.12] }),
            (1.0, Brdf::BlinnPhong { specular: [0.1, 0.1, 0.1], exponent: 20.0 }),
        ]),
    ]
}

fn btf_rmse(a: &Btf, b: &Btf) -> f64 {
    let s: f64 = a.data().iter().zip(b.data()).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    (s / a.data().len() as f64).sqrt()
}

/// Preview render: the plane seen from above, lit from 50 degrees.
fn preview(b: &Btf) -> Image {
    let light = Light { direction: Direction::new(50.0, 0.0), intensity: 1.0 };
    render(b, &RenderParams::new(SIZE, SIZE, Shape::Plane, Direction::new(0.0, 0.0), vec![light])).unwrap()
}

/// Mean squared forward difference of the render's luminance (x and y):
/// how much sharp meso-structure it shows.
fn gradient_energy(img: &Image) -> f64 {
    let lum = |x: usize, y: usize| (0..img.channels()).map(|c| img.get(x, y, c) as f64).sum::<f64>();
    let (w, h) = (img.width(), img.height());
    let mut s = 0.0;
    for y in 0..h - 1 {
        for x in 0..w - 1 {
            s += (lum(x + 1, y) - lum(x, y)).powi(2) + (lum(x, y + 1) - lum(x, y)).powi(2);
        }
    }
    s / ((w - 1) * (h - 1)) as f64
}

/// Structure first: a high feature weight and no coherence bonus (kappa 0)
/// follow the common height field more closely (see the sweep below).
fn analogy_params() -> AnalogyParams {
    let mut p = AnalogyParams { feature_weight: 16.0, kappa: 0.0, ..Default::default() };
    p.source.max_levels = 3;
    p.source.min_level_size = 8;
    p
}

fn align_to(common: &Image, h: &Image, btf: &Btf) -> CoordMap {
    align_with(common, h, btf, &analogy_params())
}

fn align_with(common: &Image, h: &Image, btf: &Btf, p: &AnalogyParams) -> CoordMap {
    let feat = |h: &Image| height_features(h, DEPTH as f32).unwrap();
    let ap = btf_features(btf, &BtfFeatureMethod::Pca { components: 16 }, 0).unwrap();
    let idx = prepare_source(&feat(h), &ap, &p.source).unwrap();
    analogy(&idx, &feat(common), p).unwrap()
}

struct Scene {
    common: Image,
    btfs: Vec<Btf>,
    maps: Vec<CoordMap>,
}

fn scene() -> Scene {
    let heights = [crack(11, 14), crack(12, 18), crack(13, 12)];
    let btfs: Vec<Btf> = heights.iter().zip(brdfs()).map(|(h, f)| leather(h, f)).collect();
    let common = crack(20, 15);
    let maps = heights.iter().zip(&btfs).map(|(h, b)| align_to(&common, h, b)).collect();
    Scene { common, btfs, maps }
}

#[test]
fn aligned_blend_of_synthetic_leathers_approaches_the_rendered_mix_and_stays_sharp() {
    let s = scene();
    let weights = [0.5, 0.3, 0.2];
    let truth = leather(&s.common, Brdf::Mix(weights.iter().copied().zip(brdfs()).collect()));
    let aligned: Vec<Aligned> =
        (0..3).map(|i| Aligned { material: &s.btfs[i], map: &s.maps[i], weight: weights[i] }).collect();
    let result = blend_aligned(&aligned, BUDGET).unwrap();
    let naive_in: Vec<(&dyn BtfSource, f64)> = (0..3).map(|i| (&s.btfs[i] as &dyn BtfSource, weights[i])).collect();
    let naive = blend_naive(&naive_in, BUDGET).unwrap();
    let (e_aligned, e_naive) = (btf_rmse(&result, &truth), btf_rmse(&naive, &truth));
    let g = |b: &Btf| gradient_energy(&preview(b));
    let (g_truth, g_aligned, g_naive) = (g(&truth), g(&result), g(&naive));
    println!(
        "RMSE vs Synth(H, sum w f): aligned {e_aligned:.5}, naive {e_naive:.5} (ratio {:.3}); \
         preview gradient energy: truth {g_truth:.5}, aligned {g_aligned:.5} ({:+.1}%), naive {g_naive:.5} ({:+.1}%)",
        e_aligned / e_naive,
        100.0 * (g_aligned / g_truth - 1.0),
        100.0 * (g_naive / g_truth - 1.0)
    );
    assert!(e_aligned <= 0.5 * e_naive, "aligned {e_aligned} vs naive {e_naive}");
    // within a quarter of the truth's sharpness: measured -22% (aligned) and
    // -56% (naive) since the crack render of issue 9 checks second-ring
    // neighbours at junctions, which made the three leathers' cracks finer
    assert!((g_aligned / g_truth - 1.0).abs() <= 0.25, "gradient energy {g_aligned} vs truth {g_truth}");
    assert!(g_naive < 0.8 * g_truth, "the naive blend should be blurred: {g_naive} vs {g_truth}");

    // Factorized inputs: the blend moves by at most sum |w_i| RMSE_i (triangle inequality).
    let fp = FactorizeParams { method: Method::Global { rank: Rank::Fixed(8) }, solver: Default::default(), seed: 1 };
    let ident = crate::decorrelate::ColourTransform::identity(3);
    let facs: Vec<_> = s.btfs.iter().map(|b| factorize_btf(b, &ident, &fp).unwrap()).collect();
    let fa: Vec<Aligned> =
        (0..3).map(|i| Aligned { material: &facs[i], map: &s.maps[i], weight: weights[i] }).collect();
    let from_factors = blend_aligned(&fa, BUDGET).unwrap();
    let bound: f64 = (0..3).map(|i| weights[i] * rmse(&s.btfs[i], &facs[i]).1).sum();
    let moved = btf_rmse(&from_factors, &result);
    println!("factorized inputs: blend moved by {moved:.6}, bound {bound:.6}");
    assert!(moved <= bound * (1.0 + 1e-4) + 1e-7, "{moved} > {bound}");
}

/// Tuning aid, not a check: RMSE ratio and gradient energy for a few settings.
#[test]
#[ignore]
fn interpolation_analogy_sweep() {
    for (width, fine, fw_) in [(1.2, 0.35, 0.7), (2.0, 0.2, 1.2), (2.0, 0.0, 1.0), (1.5, 0.2, 1.0)] {
        let heights = [
            crack_with(11, 14, width, fine, fw_),
            crack_with(12, 18, width, fine, fw_),
            crack_with(13, 12, width, fine, fw_),
        ];
        let btfs: Vec<Btf> = heights.iter().zip(brdfs()).map(|(h, f)| leather(h, f)).collect();
        let common = crack_with(20, 15, width, fine, fw_);
        let weights = [0.5, 0.3, 0.2];
        let truth = leather(&common, Brdf::Mix(weights.iter().copied().zip(brdfs()).collect()));
        let naive_in: Vec<(&dyn BtfSource, f64)> = (0..3).map(|i| (&btfs[i] as &dyn BtfSource, weights[i])).collect();
        let e_naive = btf_rmse(&blend_naive(&naive_in, BUDGET).unwrap(), &truth);
        let g_truth = gradient_energy(&preview(&truth));
        let p = analogy_params();
        let maps: Vec<CoordMap> = heights.iter().zip(&btfs).map(|(h, b)| align_with(&common, h, b, &p)).collect();
        let al: Vec<Aligned> =
            (0..3).map(|i| Aligned { material: &btfs[i], map: &maps[i], weight: weights[i] }).collect();
        let r = blend_aligned(&al, BUDGET).unwrap();
        let single = apply_to_btf(&maps[0], &btfs[0]).unwrap();
        let t0 = leather(&common, brdfs()[0].clone());
        println!(
            "crack {width} {fine} {fw_}: ratio {:.3} gradient {:+.1}% naive {:+.1}%; single: gradient {:+.1}%",
            btf_rmse(&r, &truth) / e_naive,
            100.0 * (gradient_energy(&preview(&r)) / g_truth - 1.0),
            100.0 * (gradient_energy(&preview(&blend_naive(&naive_in, BUDGET).unwrap())) / g_truth - 1.0),
            100.0 * (gradient_energy(&preview(&single)) / gradient_energy(&preview(&t0)) - 1.0),
        );
    }
}

// ---- material database ----

/// Materials of different sizes whose texels each come from one of two
/// reflectance classes `mean_k + a u_k` (rank one plus mean per class).
fn two_class_materials() -> Vec<Btf> {
    let mut rng = crate::rng::Rng::new(7);
    let (views, lights) = (Sampling::rings(1, 40.0), Sampling::rings(1, 40.0));
    let dim = 2 * views.len() * lights.len();
    let class: Vec<(Vec<f32>, Vec<f32>)> = (0..2)
        .map(|k| {
            let mean = (0..dim).map(|_| 2.0 * k as f32 + rng.f64() as f32).collect();
            let dir = (0..dim).map(|_| rng.normal() as f32 * 0.1).collect();
            (mean, dir)
        })
        .collect();
    [(6, 5), (4, 4), (5, 3)]
        .iter()
        .enumerate()
        .map(|(m, &(w, h))| {
            let mut b = Btf::zeros(w, h, 2, views.clone(), lights.clone(), BUDGET).unwrap();
            let am = b.angular();
            for j in 0..w * h {
                let (mean, dir) = &class[(j * 7 + m) % 3 % 2];
                let a = rng.normal() as f32;
                for c in 0..2 {
                    let r = b.reflectance_mut(c, j);
                    for t in 0..am {
                        r[t] = mean[c * am + t] + a * dir[c * am + t];
                    }
                }
            }
            b
        })
        .collect()
}

#[test]
fn a_database_shares_cluster_bases_across_materials_and_reconstructs_exact_classes() {
    let mats = two_class_materials();
    let refs: Vec<&dyn BtfSource> = mats.iter().map(|b| b as &dyn BtfSource).collect();
    let p = DbParams { eigen: 10, clusters: 2, rank: 1, iterations: 10, seed: 3 };
    let (db, rep) = MaterialDb::build_with_report(&refs, &p).unwrap();
    let (dim, texels) = (2 * 49, 30 + 16 + 15);
    assert_eq!((db.materials(), db.clusters(), db.texels()), (3, 2, texels));
    // Two clusters of mean + 1 component, shared; alone every material needs its own two.
    let bases = 2 * 2 * dim * 4;
    assert_eq!(rep.shared_bytes, (bases + texels * 8) as u64);
    assert_eq!(rep.separate_bytes, (3 * bases + texels * 8) as u64);
    assert!(rep.ratio() < 0.5, "{rep:?}");
    let peak = mats.iter().flat_map(|b| b.data()).fold(0f32, |a, b| a.max(b.abs())) as f64;
    let tol = 1e-6 * peak;
    assert!(rep.shared_rmse <= tol && rep.separate_rmse <= tol, "{rep:?}");
    println!("two classes: {rep:?}");
    // Decoded materials through the blend, at their own sizes.
    let m1 = db.material(1).unwrap();
    let one = blend_naive(&[(&m1, 1.0)], BUDGET).unwrap();
    assert!(btf_rmse(&one, &mats[1]) <= tol);
    assert_eq!(db.material(3).err(), Some(InterpolateError::NoMaterial { index: 3, count: 3 }));
    // The cache encoding round-trips.
    let mut bytes = Vec::new();
    meso_engine::Data::encode(&db, &mut bytes);
    let back = MaterialDb::decode_value(&bytes).unwrap();
    assert_eq!(back.as_any().downcast_ref::<MaterialDb>(), Some(&db));
    assert!(MaterialDb::decode_value(&bytes[..bytes.len() - 4]).is_err());
}

#[test]
fn one_cluster_of_rank_r_has_the_eckart_young_error() {
    let mats: Vec<Btf> = [(5, 4), (3, 6)].iter().map(|&(w, h)| ramp(w, h, Sampling::rings(1, 40.0), 1.0)).collect();
    let refs: Vec<&dyn BtfSource> = mats.iter().map(|b| b as &dyn BtfSource).collect();
    let p = DbParams { eigen: 40, clusters: 1, rank: 3, iterations: 5, seed: 0 };
    let (_, rep) = MaterialDb::build_with_report(&refs, &p).unwrap();
    // All rows of both materials, mean-centred: the error is the discarded singular values.
    let dim = 2 * 7 * 7;
    let mut rows = Vec::new();
    for b in &mats {
        let mut r = vec![0f32; dim];
        for j in 0..b.texels() {
            BtfSource::read_texels(b, j, 1, &mut r).unwrap();
            rows.extend_from_slice(&r);
        }
    }
    let n = rows.len() / dim;
    let mut a = crate::linalg::RowMat::from_data(n, dim, rows);
    for c in 0..dim {
        let mean = (0..n).map(|i| a.row(i)[c] as f64).sum::<f64>() / n as f64;
        (0..n).for_each(|i| a.row_mut(i)[c] -= mean as f32);
    }
    let s = crate::linalg::singular_values(&a).unwrap();
    let want = (s[3..].iter().map(|x| x * x).sum::<f64>() / (n * dim) as f64).sqrt();
    println!("rank 3, one cluster: rmse {} vs Eckart-Young {want}", rep.shared_rmse);
    assert!((rep.shared_rmse - want).abs() <= 1e-4 * want + 1e-6, "{} vs {want}", rep.shared_rmse);
}

#[test]
fn a_database_refuses_mixed_samplings_nan_and_bad_parameters() {
    let a = ramp(3, 3, Sampling::rings(1, 40.0), 1.0);
    let b = ramp(3, 3, Sampling::rings(2, 40.0), 1.0);
    let p = DbParams { eigen: 4, clusters: 2, rank: 2, iterations: 3, seed: 0 };
    let e = MaterialDb::build(&[&a, &b], &p).unwrap_err();
    assert!(matches!(e, InterpolateError::Mismatch { index: 1, what: "view sampling", .. }), "{e}");
    let mut nan = a.clone();
    nan.data_mut()[3] = f32::NAN;
    assert!(MaterialDb::build(&[&nan], &p).unwrap_err().to_string().contains("non-finite"));
    let e = MaterialDb::build(&[&a], &DbParams { clusters: 0, ..p.clone() }).unwrap_err();
    assert!(matches!(e, InterpolateError::Param { name: "clusters", .. }));
}

// ---- the node in a recipe ----

const RECIPE: &str = r#"Recipe(version: 2, nodes: {
    "a": Synth(width: 6, height: 5, brdf: Lambertian(albedo: (0.6, 0.4, 0.2)),
               views: Rings(rings: 1, max_theta_deg: 40.0), lights: Rings(rings: 1, max_theta_deg: 40.0)),
    "b": Synth(width: 6, height: 5, brdf: Lambertian(albedo: (0.1, 0.5, 0.3)),
               views: Rings(rings: 1, max_theta_deg: 40.0), lights: Rings(rings: 1, max_theta_deg: 40.0)),
    "mix": Interpolate(btfs: ["a", "b"], weights: WEIGHTS, mode: Naive),
}, outputs: ["mix"])"#;

fn run_recipe(weights: &str) -> Result<meso_engine::RunReport, String> {
    let mut reg = meso_engine::Registry::new();
    crate::register(&mut reg);
    let engine = meso_engine::Engine::new(reg);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("r.ron");
    std::fs::write(&path, RECIPE.replace("WEIGHTS", weights)).unwrap();
    let g = engine.load(&path).map_err(|e| e.to_string())?;
    Ok(engine.run(&g, &meso_engine::RunOptions::new(dir.path())).unwrap())
}

#[test]
fn a_material_below_the_threshold_is_never_computed_and_bad_weights_fail_at_load_time() {
    use meso_engine::Status;
    let r = run_recipe("Weights([1.0, 0.001])").unwrap();
    assert_eq!(r.with_status(Status::Ran), ["a", "mix"]);
    assert_eq!(r.with_status(Status::LeftOut), ["b"]);
    let m = r.node("mix").unwrap().metrics.clone().unwrap();
    assert_eq!((m["skipped"], m["contributing"], m["weight_0"]), (1.0, 1.0, 1.0));
    let r = run_recipe("Weights([0.5, 0.5])").unwrap();
    assert_eq!(r.with_status(Status::Ran), ["a", "b", "mix"]);
    let e = run_recipe("Weights([1.0])").unwrap_err();
    assert!(e.contains("input `btfs`: 2 references for 1 weights"), "{e}");
    let e = run_recipe("Weights([1.0, -1.0])").unwrap_err();
    assert!(e.contains("negative weights extrapolate"), "{e}");
    let e = run_recipe("Weights([0.0, 0.0])").unwrap_err();
    assert!(e.contains("every weight is zero"), "{e}");
}

#[test]
fn the_factorized_fast_path_decodes_like_texel_by_texel() {
    let b = leather(&crack(5, 10), brdfs()[1].clone());
    let src: Vec<usize> = (0..300).map(|t| (t * 37) % b.texels()).collect();
    let row = 3 * sampling().len() * sampling().len();
    for (method, pca) in
        [(Method::Global { rank: Rank::Fixed(6) }, true), (Method::Global { rank: Rank::Fixed(4) }, false)]
    {
        let fp = FactorizeParams { method, solver: Default::default(), seed: 2 };
        let f = if pca {
            let d = crate::decorrelate::decorrelate(&b, crate::decorrelate::ColourModel::Pca).unwrap();
            crate::factorize::factorize(&d, &fp).unwrap()
        } else {
            factorize_btf(&b, &crate::decorrelate::ColourTransform::identity(3), &fp).unwrap()
        };
        let (mut fast, mut slow) = (vec![0.5f64; src.len() * row], vec![0.5f64; src.len() * row]);
        f.accumulate(&src, 0.7, &mut fast).unwrap();
        crate::btf::accumulate_by_texel(&f, &src, 0.7, &mut slow).unwrap();
        let peak = slow.iter().fold(0f64, |a, b| a.max(b.abs()));
        let worst = fast.iter().zip(&slow).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(worst <= 1e-5 * peak, "pca {pca}: {worst} vs peak {peak}");
    }
}
