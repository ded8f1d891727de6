//! Tests of Algorithm 1, clustering and the stiff cases on functions with a
//! known answer (rotated copies of one reference), independent of `synth`.

use super::*;
use crate::sh::wigner::nearest_rotation;
use crate::sh::wigner::{euler_zyz, rotation_angle};
use crate::Sampling;

fn random_reference(rng: &mut Rng, l: usize, k: usize) -> ShFactors {
    let n = sh_len(l);
    // Decaying spectrum, as smooth reflectance has.
    let decay: Vec<f64> = (0..n).map(|i| 1.0 / (1.0 + (i as f64).sqrt())).collect();
    ShFactors {
        l_max: l,
        k,
        view: (0..k * n).map(|i| rng.normal() * decay[i % n]).collect(),
        light: (0..k * n).map(|i| rng.normal() * decay[i % n]).collect(),
    }
}

/// Rotations with a tilt up to `max_tilt` and any twist.
fn random_frames(rng: &mut Rng, count: usize, max_tilt: f64) -> Vec<Mat3> {
    (0..count)
        .map(|_| {
            let a = rng.f64() * std::f64::consts::TAU;
            let b = rng.f64() * max_tilt;
            let g = rng.f64() * std::f64::consts::TAU;
            euler_zyz(a, b, g)
        })
        .collect()
}

fn small_params() -> AlignParams {
    AlignParams { band: 5, rank: 2, iterations: 3, ..AlignParams::default() }
}

/// Largest angle between recovered and true frames after removing the best
/// common rotation (frames are defined up to one).
fn frame_error(found: &[Mat3], truth: &[Mat3]) -> f64 {
    let mut m = [[0.0; 3]; 3];
    for (f, t) in found.iter().zip(truth) {
        let d = mat_mul(&transpose(t), f);
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += d[i][j];
            }
        }
    }
    let g = nearest_rotation(&m);
    found.iter().zip(truth).map(|(f, t)| rotation_angle(&mat_mul(&transpose(&mat_mul(t, &g)), f))).fold(0.0, f64::max)
}

#[test]
fn algorithm_1_recovers_the_rotations_of_rotated_copies() {
    let p = small_params();
    let mut rng = Rng::new(51);
    let a = random_reference(&mut rng, p.band, p.rank);
    let truth = random_frames(&mut rng, 24, 0.5);
    let funcs: Vec<ShFactors> = truth.iter().map(|r| a.rotated(&real_wigner(p.band, r), false)).collect();
    let out = align_functions(&funcs, &p).unwrap();
    let e = frame_error(&out.rotations, &truth);
    assert!(e < 1e-5, "worst frame error {e} rad");
    // Correlations reach the reference's energy: every copy aligned exactly.
    let norm = out.references[0].norm2();
    for c in &out.correlations {
        assert!((c - norm).abs() < 1e-6 * norm, "{c} vs {norm}");
    }
    // Centering: the reference direction mapped closest to +z on average is the
    // reference's own normal, i.e. the third row of sum_x R_x is along +z
    // (all correlations are equal here, so weights do not matter).
    let mut m = [[0.0; 3]; 3];
    for r in &out.rotations {
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += r[i][j];
            }
        }
    }
    assert!(m[2][0].abs() < 1e-9 * m[2][2] && m[2][1].abs() < 1e-9 * m[2][2] && m[2][2] > 0.0, "{m:?}");
}

#[test]
fn alignment_is_identical_at_one_and_two_threads() {
    let p = small_params();
    let mut rng = Rng::new(52);
    let a = random_reference(&mut rng, p.band, p.rank);
    let funcs: Vec<ShFactors> =
        random_frames(&mut rng, 40, 0.6).iter().map(|r| a.rotated(&real_wigner(p.band, r), false)).collect();
    let run = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| align_functions(&funcs, &p).unwrap())
    };
    let (x, y) = (run(1), run(2));
    assert_eq!(x.rotations, y.rotations);
    assert_eq!(x.correlations, y.correlations);
}

#[test]
fn refinement_beats_the_grid_alone() {
    let p = small_params();
    let mut rng = Rng::new(53);
    let a = random_reference(&mut rng, p.band, p.rank);
    let truth = random_frames(&mut rng, 12, 0.5);
    let funcs: Vec<ShFactors> = truth.iter().map(|r| a.rotated(&real_wigner(p.band, r), false)).collect();
    let grid_only = align_functions(&funcs, &AlignParams { refine_iterations: 0, iterations: 1, ..p.clone() }).unwrap();
    let refined = align_functions(&funcs, &AlignParams { iterations: 1, ..p }).unwrap();
    let (eg, er) = (frame_error(&grid_only.rotations, &truth), frame_error(&refined.rotations, &truth));
    assert!(er < 1e-5 && eg > 10.0 * er, "grid {eg}, refined {er}");
}

#[test]
fn stiff_cases_give_finite_deterministic_frames() {
    let p = small_params();
    let mut rng = Rng::new(54);
    let a = random_reference(&mut rng, p.band, p.rank);
    // An isotropic function: only m = 0 coefficients (rotation-invariant about z).
    let mut iso = ShFactors::zeros(p.band, p.rank);
    for l in 0..=p.band {
        iso.view[l * l + l] = 1.0 / (1.0 + l as f64);
        iso.light[l * l + l] = 1.0 / (1.0 + l as f64);
    }
    let zero = ShFactors::zeros(p.band, p.rank);
    let near_pole = a.rotated(&real_wigner(p.band, &euler_zyz(1.0, 1e-9, 2.0)), false);
    let funcs = vec![a.clone(), zero.clone(), iso.clone(), near_pole, zero.clone(), iso.clone()];
    let x = align_functions(&funcs, &p).unwrap();
    let y = align_functions(&funcs, &p).unwrap();
    assert_eq!(x.rotations, y.rotations);
    for r in &x.rotations {
        assert!(r.iter().flatten().all(|v| v.is_finite()));
        let rt = mat_mul(&transpose(r), r);
        assert!(rotation_angle(&rt) < 1e-9 && (rt[0][0] - 1.0).abs() < 1e-9);
    }
    // The two shadowed texels get the same frame, and so do the two isotropic ones.
    assert_eq!(x.rotations[1], x.rotations[4]);
    assert_eq!(x.rotations[2], x.rotations[5]);
    assert_eq!(x.correlations[1], 0.0);

    // A zero reference: every texel zero; nothing fails, frames are the identity.
    let zeros = vec![zero.clone(); 3];
    let z = align_functions(&zeros, &p).unwrap();
    assert!(z.rotations.iter().all(|r| *r == IDENTITY));

    // Ties on the grid (isotropic reference and texel) pick the smallest rotation:
    // the isotropic function aligned to itself keeps its normal.
    let grid = So3Grid::new(p.band, std::f64::consts::FRAC_PI_2);
    let prep = PreparedReference::new(&iso);
    let (r, _) = align_one(&grid, &prep, &iso, None, p.refine_iterations, p.candidates, &mut AlignWorkspace::default());
    assert!(r[2][2] > 1.0 - 1e-9, "normal tilted: {r:?}");
}

#[test]
fn constant_reflectance_on_a_btf_aligns_without_failing() {
    let s = Sampling::rings(3, 70.0);
    let mut b = Btf::zeros(3, 2, 1, s.clone(), s.clone(), 1 << 24).unwrap();
    b.data_mut().iter_mut().for_each(|x| *x = 0.5);
    // One texel in total shadow.
    b.reflectance_mut(0, 4).iter_mut().for_each(|x| *x = 0.0);
    let p = AlignParams { band: 4, rank: 2, ..AlignParams::default() };
    let (frames, a) = align_btf(&b, &p).unwrap();
    for j in 0..frames.texels() {
        assert!(frames.normal(j)[2] > 0.999, "texel {j}: {:?}", frames.normal(j));
    }
    assert_eq!(a.correlations[4], 0.0);
    let mut bad = b.clone();
    bad.set(0, 1, 1, 2, 3, f32::INFINITY);
    assert!(matches!(align_btf(&bad, &p), Err(AlignError::NonFinite { texel: 4, view: 2, light: 3, .. })));
    assert!(matches!(
        align_btf(&b, &AlignParams { band: 0, ..p.clone() }),
        Err(AlignError::Param { name: "band", .. })
    ));
}

#[test]
fn kmeans_separates_two_materials_whatever_their_orientation() {
    let p = AlignParams { clusters: 2, ..small_params() };
    let mut rng = Rng::new(55);
    let a = random_reference(&mut rng, p.band, p.rank);
    let b = random_reference(&mut rng, p.band, p.rank);
    let frames = random_frames(&mut rng, 16, 0.4);
    let truth: Vec<u32> = (0..16).map(|i| (i % 3 == 0) as u32).collect();
    let funcs: Vec<ShFactors> = frames
        .iter()
        .zip(&truth)
        .map(|(r, &t)| if t == 1 { &b } else { &a }.rotated(&real_wigner(p.band, r), false))
        .collect();
    let out = align_functions(&funcs, &p).unwrap();
    // Labels agree with the truth up to renaming.
    let same = out.labels.iter().zip(&truth).filter(|(x, y)| x == y).count();
    assert!(same == 16 || same == 0, "labels {:?} vs {:?}", out.labels, truth);
    // Within each cluster the frames are recovered.
    for c in 0..2u32 {
        let idx: Vec<usize> = (0..16).filter(|&i| out.labels[i] == c).collect();
        let f: Vec<Mat3> = idx.iter().map(|&i| out.rotations[i]).collect();
        let t: Vec<Mat3> = idx.iter().map(|&i| frames[i]).collect();
        assert!(frame_error(&f, &t) < 1e-5);
    }
    assert!(matches!(align_functions(&funcs[..1], &p), Err(AlignError::TooManyClusters { clusters: 2, texels: 1 })));
}
