//! Behaviour of the whole analogy on images with known answers: identity,
//! shifts and copy-pastes recover their source coordinates; stiff cases give
//! valid maps or clear errors; results do not depend on the thread count.

use super::*;
use crate::btf::{Btf, Sampling};
use crate::image::Image;
use meso_engine::Data;

/// The gravel texture, grey, resized to `size` x `size` (values 0..1).
pub(crate) fn gravel(size: u32) -> Image {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/data/gravel.png");
    let img = image::open(path).expect("examples/data/gravel.png").to_luma32f();
    let small = image::imageops::resize(&img, size, size, image::imageops::FilterType::Triangle);
    Image::from_data(size as usize, size as usize, 1, small.into_raw())
}

/// B(x, y) = A(src(x, y)) and the known source map.
fn remap(a: &Image, w: usize, h: usize, src: impl Fn(usize, usize) -> (usize, usize)) -> (Image, Vec<(usize, usize)>) {
    let mut b = Image::zeros(w, h, a.channels());
    let mut truth = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let (sx, sy) = src(x, y);
            for c in 0..a.channels() {
                b.set(x, y, c, a.get(sx, sy, c));
            }
            truth.push((sx, sy));
        }
    }
    (b, truth)
}

/// Fraction of texels (those where `consider` holds) mapped exactly to the truth.
fn recovered(map: &CoordMap, truth: &[(usize, usize)], consider: impl Fn(usize, usize) -> bool) -> f64 {
    let (mut hit, mut all) = (0, 0);
    for y in 0..map.height() {
        for x in 0..map.width() {
            if consider(x, y) {
                all += 1;
                hit += (map.get(x, y) == truth[y * map.width() + x]) as usize;
            }
        }
    }
    hit as f64 / all as f64
}

fn small_params() -> AnalogyParams {
    let mut p = AnalogyParams::default();
    p.source.space.components = 8;
    p.source.space.radius = 2;
    p.source.max_levels = 3;
    p.source.min_level_size = 8;
    p
}

fn run(a: &Image, b: &Image, p: &AnalogyParams) -> CoordMap {
    let idx = prepare_source(a, a, &p.source).unwrap();
    synthesize(&idx, b, p).unwrap()
}

#[test]
fn target_equal_to_source_maps_almost_every_texel_to_itself() {
    let a = gravel(48);
    for method in [SearchMethod::Coherence, SearchMethod::PatchMatch] {
        let p = AnalogyParams { method, ..small_params() };
        let map = run(&a, &a, &p);
        let id = CoordMap::identity(48, 48);
        let same = map.coords().chunks(2).zip(id.coords().chunks(2)).filter(|(x, y)| x == y).count();
        assert!(same as f64 >= 0.97 * 48.0 * 48.0, "{method:?}: {same} of {} map to themselves", 48 * 48);
    }
}

#[test]
fn shifted_and_copy_pasted_targets_recover_the_known_source_coordinates() {
    let a = gravel(48);
    // Cyclic shift: every texel away from the wrap seams has a unique true source.
    let (b, truth) = remap(&a, 48, 48, |x, y| ((x + 17) % 48, (y + 9) % 48));
    let away = |x: usize, y: usize| {
        let (sx, sy) = ((x + 17) % 48, (y + 9) % 48);
        (3..45).contains(&sx) && (3..45).contains(&sy) && x.abs_diff(30) > 3 && y.abs_diff(38) > 3
    };
    for method in [SearchMethod::Coherence, SearchMethod::PatchMatch] {
        let p = AnalogyParams { method, ..small_params() };
        let map = run(&a, &b, &p);
        let r = recovered(&map, &truth, away);
        // PatchMatch converges less far in its few passes than the scanline search.
        let need = if method == SearchMethod::Coherence { 0.85 } else { 0.75 };
        assert!(r > need, "{method:?} shift: {r}");
    }
    // Copy-paste: a 16x12 block of A pasted at another place.
    let inside = |x: usize, y: usize| (8..24).contains(&x) && (26..38).contains(&y);
    let (b, truth) = remap(&a, 48, 48, |x, y| if inside(x, y) { (x + 20, y - 20) } else { (x, y) });
    let map = run(&a, &b, &small_params());
    let interior = |x: usize, y: usize| {
        let near_edge =
            (5..27).contains(&x) && (23..41).contains(&y) && !((11..21).contains(&x) && (29..35).contains(&y));
        !near_edge && (2..46).contains(&x) && (2..46).contains(&y)
    };
    let r = recovered(&map, &truth, interior);
    assert!(r > 0.85, "copy-paste: {r}");
    let pasted = recovered(&map, &truth, |x, y| (11..21).contains(&x) && (29..35).contains(&y));
    assert!(pasted > 0.8, "inside the pasted block: {pasted}");
}

#[test]
fn larger_and_smaller_targets_give_valid_maps_that_reproduce_the_feature() {
    let a = gravel(32);
    let p = small_params();
    let idx = prepare_source(&a, &a, &p.source).unwrap();
    // Larger: A tiled 2x2 (every target neighbourhood exists in A except at the seams).
    let (b, _) = remap(&a, 64, 64, |x, y| (x % 32, y % 32));
    let map = synthesize(&idx, &b, &p).unwrap();
    assert_eq!((map.width(), map.height(), map.source_width()), (64, 64, 32));
    let got = apply_to_image(&map, &a).unwrap();
    let err = rmse(got.data(), b.data());
    let spread = rmse(b.data(), &vec![mean(b.data()); b.data().len()]);
    assert!(err < 0.25 * spread, "tiled target: rmse {err} vs spread {spread}");
    // Smaller: a crop is found where it was cut.
    let (b, truth) = remap(&a, 12, 10, |x, y| (x + 11, y + 15));
    let map = synthesize(&idx, &b, &p).unwrap();
    assert!(recovered(&map, &truth, |x, y| (2..10).contains(&x) && (2..8).contains(&y)) > 0.8);
}

fn mean(v: &[f32]) -> f32 {
    v.iter().sum::<f32>() / v.len() as f32
}

fn rmse(a: &[f32], b: &[f32]) -> f32 {
    (a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>() / a.len() as f32).sqrt()
}

#[test]
fn constant_targets_and_tiny_sources_give_valid_maps() {
    let a = gravel(32);
    let p = small_params();
    // Constant target: the chosen texels have features near the constant.
    let c = 0.6f32;
    let b = Image::from_data(20, 20, 1, vec![c; 400]);
    let map = run(&a, &b, &p);
    let got = apply_to_image(&map, &a).unwrap();
    let picked = got.data().iter().map(|v| (v - c).abs()).sum::<f32>() / 400.0;
    let typical = a.data().iter().map(|v| (v - c).abs()).sum::<f32>() / a.data().len() as f32;
    // Random texels would give `typical`; coherent patches trade some accuracy for coherence.
    assert!(picked < 0.7 * typical, "{picked} vs {typical}");
    // A 1x1 source: everything maps to it.
    let one = Image::from_data(1, 1, 1, vec![0.3]);
    let map = run(&one, &a, &p);
    assert!(map.coords().iter().all(|&v| v == 0));
    assert_eq!((map.width(), map.height()), (32, 32));
    // A 3x2 source (smaller than every neighbourhood): valid coordinates, best texel for a copy.
    let tiny = Image::from_data(3, 2, 1, vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0]);
    let (b, truth) = remap(&tiny, 3, 2, |x, y| (x, y));
    for method in [SearchMethod::Coherence, SearchMethod::PatchMatch] {
        let map = run(&tiny, &b, &AnalogyParams { method, ..p.clone() });
        assert!(recovered(&map, &truth, |_, _| true) > 0.99, "{method:?} {:?}", map.coords());
    }
}

#[test]
fn wrong_sizes_channels_and_nan_are_clear_errors() {
    let a = gravel(16);
    let p = small_params();
    let two = a.stack(&a);
    let wrong = Image::zeros(8, 16, 1);
    assert!(matches!(
        prepare_source(&a, &wrong, &p.source),
        Err(AnalogyError::Size { what: "source appearance", want_w: 16, got_w: 8, .. })
    ));
    let idx = prepare_source(&a, &two, &p.source).unwrap();
    assert!(matches!(synthesize(&idx, &two, &p), Err(AnalogyError::Channels { want: 1, got: 2, .. })));
    let mut nan = a.clone();
    nan.set(3, 5, 0, f32::NAN);
    assert_eq!(
        prepare_source(&nan, &a, &p.source).unwrap_err(),
        AnalogyError::NonFinite { what: "source feature", x: 3, y: 5, channel: 0 }
    );
    assert!(matches!(synthesize(&idx, &nan, &p), Err(AnalogyError::NonFinite { x: 3, y: 5, .. })));
    let empty = Image::zeros(0, 4, 1);
    assert!(matches!(synthesize(&idx, &empty, &p), Err(AnalogyError::Empty { .. })));
    let map = CoordMap::identity(16, 16);
    assert!(matches!(apply_to_image(&map, &wrong), Err(AnalogyError::Size { .. })));
    assert!(matches!(apply_to_rows(&map, &[0.0; 10], 3), Err(AnalogyError::Length { want: 768, got: 10, .. })));
    let bad = AnalogyParams { kappa: -1.0, ..p.clone() };
    assert!(matches!(synthesize(&idx, &a, &bad), Err(AnalogyError::Param { name: "kappa", .. })));
}

#[test]
fn results_are_identical_at_one_and_two_threads() {
    let a = gravel(40);
    let (b, _) = remap(&a, 40, 40, |x, y| ((x * 3 / 2) % 40, (y + x / 4) % 40));
    for method in [SearchMethod::Coherence, SearchMethod::PatchMatch] {
        let p = AnalogyParams { method, strip_rows: 8, ..small_params() };
        let go =
            |threads| rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(|| run(&a, &b, &p));
        assert_eq!(go(1), go(2), "{method:?}");
    }
}

#[test]
fn coord_maps_gather_images_rows_and_btfs_and_survive_the_cache_encoding() {
    let map = CoordMap::new(3, 2, 2, 2, vec![1, 0, 0, 1, 1, 1, 0, 0, 0, 0, 1, 0]);
    let mut bytes = Vec::new();
    map.encode(&mut bytes);
    let back = CoordMap::decode_value(&bytes).unwrap();
    assert_eq!(back.as_any().downcast_ref::<CoordMap>().unwrap(), &map);
    let mut bad = bytes.clone();
    let n = bad.len();
    bad[n - 4] = 7; // last x = 7 is outside a 2-wide source
    assert!(CoordMap::decode_value(&bad).is_err());
    assert!(CoordMap::decode_value(&bytes[..n - 1]).is_err());

    let mut btf = Btf::zeros(2, 2, 3, Sampling::rings(1, 40.0), Sampling::rings(1, 40.0), 1 << 20).unwrap();
    for (i, v) in btf.data_mut().iter_mut().enumerate() {
        *v = i as f32;
    }
    let out = apply_to_btf(&map, &btf).unwrap();
    assert_eq!((out.width(), out.height()), (3, 2));
    let (nv, nl) = (btf.views().len(), btf.lights().len());
    for y in 0..2 {
        for x in 0..3 {
            let (sx, sy) = map.get(x, y);
            for c in 0..3 {
                for v in 0..nv {
                    for l in 0..nl {
                        assert_eq!(out.get(c, x, y, v, l), btf.get(c, sx, sy, v, l));
                    }
                }
            }
        }
    }
    let img = btf.image(2, 3);
    let gathered = apply_to_image(&map, &img).unwrap();
    assert_eq!(gathered, out.image(2, 3));
    let rows: Vec<f32> = (0..8).map(|i| i as f32).collect();
    assert_eq!(
        apply_to_rows(&map, &rows, 2).unwrap(),
        vec![2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 0.0, 1.0, 0.0, 1.0, 2.0, 3.0]
    );
}

#[test]
fn appearance_space_of_single_texels_is_the_pca_of_the_pixels() {
    // Radius 0, no weights: the appearance space is the PCA of the colours,
    // checked against nalgebra's eigen-decomposition of the covariance.
    let g = gravel(24);
    let mut img = Image::zeros(24, 24, 3);
    for y in 0..24 {
        for x in 0..24 {
            let v = g.get(x, y, 0);
            img.set(x, y, 0, v);
            img.set(x, y, 1, 0.5 * v + 0.1 * g.get((x + 3) % 24, y, 0));
            img.set(x, y, 2, g.get(x, (y + 5) % 24, 0));
        }
    }
    let p = AppearanceParams { radius: 0, components: 2, gaussian: false, max_samples: 1 << 20, seed: 0 };
    let (out, proj) = appearance_space(&img, &p).unwrap();
    let n = 576.0;
    let mut mean = [0.0f64; 3];
    for px in img.data().chunks(3) {
        for c in 0..3 {
            mean[c] += px[c] as f64 / n;
        }
    }
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for px in img.data().chunks(3) {
        for i in 0..3 {
            for j in 0..3 {
                cov[(i, j)] += (px[i] as f64 - mean[i]) * (px[j] as f64 - mean[j]) / n;
            }
        }
    }
    let eig = nalgebra::SymmetricEigen::new(cov);
    let mut order: Vec<usize> = (0..3).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].partial_cmp(&eig.eigenvalues[a]).unwrap());
    for (k, &e) in order[..2].iter().enumerate() {
        assert!((proj.pca.variances[k] - eig.eigenvalues[e]).abs() < 1e-9, "{k}");
        let v = eig.eigenvectors.column(e);
        let dot: f64 = (0..3).map(|i| v[i] * proj.pca.basis[k * 3 + i]).sum();
        assert!((dot.abs() - 1.0).abs() < 1e-6, "component {k}: {dot}");
    }
    // Scores are the scaled projections; a copy projects identically.
    let scale = 1.0 / (proj.pca.variances.iter().sum::<f64>()).sqrt();
    let px = img.pixel(5, 7);
    let s0: f64 = (0..3).map(|i| (px[i] as f64 - mean[i]) * proj.pca.basis[i]).sum::<f64>() * scale;
    assert!((out.get(5, 7, 0) as f64 - s0).abs() < 1e-5);
    assert_eq!(proj.project(&img).unwrap(), out);
}

#[test]
fn btf_features_recover_the_rank_and_the_frontal_images() {
    // A rank-2 BTF: x[c][j][r] = u_j f_r + w_j g_r (+ channel offset).
    let (w, h) = (6, 5);
    let (views, lights) = (Sampling::rings(1, 45.0), Sampling::rings(1, 45.0));
    let mut btf = Btf::zeros(w, h, 2, views, lights, 1 << 20).unwrap();
    let a = btf.angular();
    for c in 0..2 {
        for j in 0..w * h {
            let (u, v) = ((j as f32 * 0.7).sin(), (j as f32 * 0.31).cos());
            for r in 0..a {
                let val = 1.0 + c as f32 + u * (r as f32 * 0.2).cos() + v * (r as f32 * 0.05 + c as f32);
                btf.reflectance_mut(c, j)[r] = val;
            }
        }
    }
    let f = btf_features(&btf, &BtfFeatureMethod::Pca { components: 4 }, 1).unwrap();
    assert_eq!(f.channels(), 4);
    let var = |c: usize| {
        let ch = f.channel(c);
        let m = mean(ch.data());
        ch.data().iter().map(|x| (x - m) * (x - m)).sum::<f32>()
    };
    assert!(var(1) > 1e-3 && var(2) < 1e-8 * var(0) && var(3) < 1e-8 * var(0), "{} {} {}", var(1), var(2), var(3));

    let fr = btf_features(&btf, &BtfFeatureMethod::Frontal { components: 64 }, 1).unwrap();
    let nl = btf.lights().len();
    assert_eq!(fr.channels(), 2 * nl);
    for l in 0..nl {
        let img = btf.image(0, l);
        for c in 0..2 {
            assert_eq!(fr.channel(c * nl + l).data(), img.channel(c).data());
        }
    }
    // Greedy: a BTF with only two distinct images plus noise-free duplicates picks
    // two different ones first, then nothing new (residual zero) stops it.
    let g = btf_features(&btf, &BtfFeatureMethod::Greedy { images: 5 }, 1).unwrap();
    assert_eq!(g.channels() % 2, 0);
    assert!(g.channels() / 2 <= 3, "rank-2 data (plus per-channel means) needs at most 3 images: {}", g.channels());
}

#[test]
fn height_features_give_the_plane_normal_and_no_occlusion_on_a_plane() {
    let (w, h) = (10, 8);
    let data: Vec<f32> = (0..w * h).map(|j| 0.25 * (j % w) as f32).collect();
    let f = height_features(&Image::from_data(w, h, 1, data), 2.0).unwrap();
    // h = 0.5 x in texel units: n = (-0.5, 0, 1) / |.|
    let inv = 1.0 / (1.25f32).sqrt();
    let px = f.pixel(4, 4);
    assert!((px[1] + 0.5 * inv).abs() < 1e-5 && px[2].abs() < 1e-6 && (px[3] - inv).abs() < 1e-6);
    // Uphill horizon: slope 0.5 in +x, 0.5/sqrt2 per unit length along the diagonals.
    let expect = ((0.5f32).atan().sin() + 2.0 * (0.5f32 / 2f32.sqrt()).atan().sin()) / 8.0;
    assert!((px[4] - expect).abs() < 1e-5, "{} vs {expect}", px[4]);
    let flat = height_features(&Image::from_data(4, 4, 1, vec![1.0; 16]), 1.0).unwrap();
    assert!(flat.data().chunks(5).all(|p| p[4] == 0.0 && p[3] == 1.0));
    assert!(matches!(height_features(&Image::zeros(4, 4, 2), 1.0), Err(AnalogyError::Channels { .. })));
}

#[test]
fn a_source_index_survives_the_cache_encoding_and_corrupt_entries_are_errors() {
    let a = gravel(24);
    let ap = height_features(&a, 2.0).unwrap();
    let p = small_params();
    let idx = prepare_source(&a, &ap, &p.source).unwrap();
    let mut bytes = Vec::new();
    idx.encode(&mut bytes);
    let back = SourceIndex::decode_value(&bytes).unwrap();
    let back = back.as_any().downcast_ref::<SourceIndex>().unwrap();
    assert_eq!((back.width(), back.height(), back.levels()), (24, 24, idx.levels()));
    assert_eq!(back.params(), idx.params());
    assert_eq!(back.appearance(), idx.appearance());
    let mut again = Vec::new();
    back.encode(&mut again);
    assert_eq!(again, bytes, "encoding is deterministic and complete");
    let (b, _) = remap(&a, 20, 18, |x, y| ((x + 3) % 24, (y * 2) % 24));
    assert_eq!(synthesize(back, &b, &p).unwrap(), synthesize(&idx, &b, &p).unwrap());
    assert!(SourceIndex::decode_value(&bytes[..bytes.len() - 3]).is_err());
    let mut bad = bytes.clone();
    let n = bad.len();
    bad[n - 1] = 0x7f; // the last k-coherence index far outside the level
    assert!(SourceIndex::decode_value(&bad).is_err());
}
