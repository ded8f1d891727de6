//! Ground truth for the whole pipeline on a BTF: every texel shows one
//! anisotropic Ashikhmin-Shirley-like BRDF in a known, spatially varying
//! frame (tilted normal, tangent twisted by a cosine), sampled on a ring
//! sampling; no shadows or parallax, so all variance comes from the frames.

use super::*;
use crate::sh::wigner::{euler_zyz, mat_vec, rotation_angle};
use crate::Sampling;

/// Anisotropic lobe in local coordinates (exponents `nu` along x, `nv` along
/// y) plus a diffuse term, times the light cosine; zero below the horizon.
fn brdf_cos(wi: [f64; 3], wo: [f64; 3]) -> f64 {
    if wi[2] <= 0.0 || wo[2] <= 0.0 {
        return 0.0;
    }
    let h = [wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]];
    let hn = (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt();
    let h = [h[0] / hn, h[1] / hn, h[2] / hn];
    let (nu, nv) = (6.0, 48.0);
    let s2 = (1.0 - h[2] * h[2]).max(1e-12);
    let e = (nu * h[0] * h[0] + nv * h[1] * h[1]) / s2;
    let spec = ((nu + 1.0f64) * (nv + 1.0)).sqrt() / (8.0 * std::f64::consts::PI) * h[2].powf(e)
        / (wi[2].max(wo[2]) * (wi[0] * h[0] + wi[1] * h[1] + wi[2] * h[2]).max(1e-3));
    (0.15 / std::f64::consts::PI + 0.5 * spec) * wi[2]
}

fn true_frames(w: usize, h: usize) -> Vec<Mat3> {
    let mut out = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let (u, v) = (x as f64 / w as f64, y as f64 / h as f64);
            let tilt = 25f64.to_radians() * (std::f64::consts::TAU * (u + 0.5 * v)).sin().abs();
            let azim = std::f64::consts::TAU * (0.3 * u + 0.7 * v);
            let twist = 35f64.to_radians() * (std::f64::consts::TAU * u).cos();
            out.push(euler_zyz(azim, tilt, twist - azim));
        }
    }
    out
}

fn render(w: usize, h: usize, s: &Sampling, frames: &[Mat3]) -> Btf {
    let mut b = Btf::zeros(w, h, 1, s.clone(), s.clone(), 1 << 28).unwrap();
    for (j, r) in frames.iter().enumerate() {
        let rt = transpose(r);
        let nl = s.len();
        let f = b.reflectance_mut(0, j);
        for v in 0..nl {
            let wo = mat_vec(&rt, s.vector(v));
            for l in 0..nl {
                f[v * nl + l] = brdf_cos(mat_vec(&rt, s.vector(l)), wo) as f32;
            }
        }
    }
    b
}

fn angle(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).clamp(-1.0, 1.0);
    d.acos().to_degrees()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// RMSE of a rank-`r` truncated SVD of the texel x angular matrix.
fn rank_r(btf: &Btf, r: usize) -> Btf {
    let (t, a) = (btf.texels(), btf.angular());
    let m = nalgebra::DMatrix::from_fn(t, a, |i, j| btf.channel(0)[i * a + j] as f64);
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut order: Vec<usize> = (0..svd.singular_values.len()).collect();
    order.sort_by(|&i, &j| svd.singular_values[j].total_cmp(&svd.singular_values[i]));
    let mut out = btf.clone();
    let d = out.channel_mut(0);
    d.iter_mut().for_each(|x| *x = 0.0);
    for &k in order.iter().take(r) {
        for i in 0..t {
            let c = u[(i, k)] * svd.singular_values[k];
            for j in 0..a {
                d[i * a + j] += (c * vt[(k, j)]) as f32;
            }
        }
    }
    out
}

fn rmse(a: &Btf, b: &Btf) -> f64 {
    let s: f64 = a.data().iter().zip(b.data()).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    (s / a.data().len() as f64).sqrt()
}

#[test]
fn frames_of_a_rotated_anisotropic_brdf_are_recovered() {
    let (w, h) = (6, 6);
    let s = Sampling::rings(5, 75.0);
    let truth = true_frames(w, h);
    let btf = render(w, h, &s, &truth);
    let (frames, _) = align_btf(&btf, &AlignParams::default()).unwrap();
    // Frames are defined up to one global rotation: remove the best one.
    let found: Vec<Mat3> = (0..frames.texels()).map(|j| frames.rotation(j)).collect();
    let mut m = [[0.0; 3]; 3];
    for (f, t) in found.iter().zip(&truth) {
        let d = mat_mul(&transpose(t), f);
        for i in 0..3 {
            for k in 0..3 {
                m[i][k] += d[i][k];
            }
        }
    }
    let g = nearest_rotation(&m);
    let mut normal_err = Vec::new();
    let mut tangent_err = Vec::new();
    for (f, t) in found.iter().zip(&truth) {
        let tg = mat_mul(t, &g);
        normal_err.push(angle([f[0][2], f[1][2], f[2][2]], [tg[0][2], tg[1][2], tg[2][2]]));
        // The lobe is symmetric under a half turn about the normal: the tangent is
        // defined up to its sign.
        let e = angle([f[0][0], f[1][0], f[2][0]], [tg[0][0], tg[1][0], tg[2][0]]);
        tangent_err.push(e.min(180.0 - e));
    }
    for (j, (a, b)) in normal_err.iter().zip(&tangent_err).enumerate() {
        eprintln!("texel {j}: tilt {:.1} normal {a:.2} tangent {b:.2}", truth[j][2][2].acos().to_degrees());
    }
    let (mn, mt) = (median(normal_err.clone()), median(tangent_err.clone()));
    let max_n = normal_err.iter().cloned().fold(0.0, f64::max);
    let max_t = tangent_err.iter().cloned().fold(0.0, f64::max);
    eprintln!(
        "normal error median {mn:.3} max {max_n:.3} deg; tangent error median {mt:.3} max {max_t:.3} deg; global offset {:.3} deg",
        rotation_angle(&g).to_degrees()
    );
    assert!(mn < 2.0 && mt < 5.0, "normal median {mn}, tangent median {mt}");

    // Compression gain at equal rank, measured in the original parameterization.
    let aligned = reparameterize(&btf, &frames).unwrap();
    for r in [1, 2, 4] {
        let before = rmse(&rank_r(&btf, r), &btf);
        let after = rmse(&restore(&rank_r(&aligned, r), &frames).unwrap(), &btf);
        eprintln!("rank {r}: RMSE before {before:.5}, after alignment {after:.5} ({:.1}% lower)", 100.0 * (1.0 - after / before));
        if r <= 2 {
            assert!(after < 0.8 * before, "rank {r}: {after} vs {before}");
        }
    }
}

#[test]
#[ignore]
fn diagnose_alignment_to_the_true_reference() {
    let (w, h) = (6, 6);
    let s = Sampling::rings(5, 75.0);
    let truth = true_frames(w, h);
    let btf = render(w, h, &s, &truth);
    let hemisphere = if std::env::var("MIRROR").is_ok() { Hemisphere::Mirror } else { Hemisphere::Zero };
    let p = AlignParams { hemisphere, ..AlignParams::default() };
    let funcs = texel_factors(&btf, &p).unwrap();
    let refb = render(1, 1, &s, &[IDENTITY]);
    let a = texel_factors(&refb, &p).unwrap().remove(0);
    let grid = grid_for(&p);
    let prep = PreparedReference::new(&a);
    let mut ws = AlignWorkspace::default();
    for (j, b) in funcs.iter().enumerate() {
        let (r, c) = align_one(&grid, &prep, b, p.refine_iterations, &mut ws);
        let (rg, cg) = align_one(&grid, &prep, b, 0, &mut ws);
        let ct = refine::RefineReference::new(&a).evaluate(b, &truth[j]).0;
        let e = rotation_angle(&mat_mul(&transpose(&truth[j]), &r)).to_degrees();
        let eg = rotation_angle(&mat_mul(&transpose(&truth[j]), &rg)).to_degrees();
        eprintln!("texel {j}: refined err {e:.2} (C {c:.5}), grid err {eg:.2} (C {cg:.5}), C(truth) {ct:.5}");
    }
}
