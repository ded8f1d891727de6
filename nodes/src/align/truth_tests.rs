//! Ground truth for the whole pipeline on a BTF: every texel shows one
//! anisotropic Ashikhmin-Shirley-like BRDF in a known, spatially varying
//! frame (tilted normal, tangent twisted by a cosine), sampled on a ring
//! sampling; no shadows or parallax, so all variance comes from the frames.

use super::decode_fit::tests::svd_factors;
use super::*;
use crate::sh::wigner::nearest_rotation;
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

/// Rank-`r` truncated SVD of every channel's texel x angular matrix.
fn rank_r(btf: &Btf, r: usize) -> Btf {
    let mut out = btf.clone();
    for (c, f) in svd_factors(btf, r).iter().enumerate() {
        out.channel_mut(c).copy_from_slice(&f.product(btf.texels(), btf.angular()));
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
    let (frames, _) = align_btf(&btf, &diag_params()).unwrap();
    // Frames are defined up to one global rotation (and the lobe's half turn).
    let found: Vec<Mat3> = (0..frames.texels()).map(|j| frames.rotation(j)).collect();
    let (normal_err, tangent_err, offset) = frame_errors(&found, &truth);
    for (j, (a, b)) in normal_err.iter().zip(&tangent_err).enumerate() {
        eprintln!("texel {j}: tilt {:.1} normal {a:.2} tangent {b:.2}", truth[j][2][2].acos().to_degrees());
    }
    let (mn, mt) = (median(normal_err.clone()), median(tangent_err.clone()));
    let max_n = normal_err.iter().cloned().fold(0.0, f64::max);
    let max_t = tangent_err.iter().cloned().fold(0.0, f64::max);
    eprintln!(
        "normal error median {mn:.3} max {max_n:.3} deg; tangent error median {mt:.3} max {max_t:.3} deg; global offset {offset:.3} deg"
    );
    assert!(mn < 2.0 && mt < 5.0, "normal median {mn}, tangent median {mt}");

    // Compression gain at equal rank, measured in the original parameterization.
    let aligned = reparameterize(&btf, &frames).unwrap();
    for r in [1, 2, 4] {
        let before = rmse(&rank_r(&btf, r), &btf);
        let after = rmse(&restore(&rank_r(&aligned, r), &frames).unwrap(), &btf);
        eprintln!(
            "rank {r}: RMSE before {before:.5}, after alignment {after:.5} ({:.1}% lower)",
            100.0 * (1.0 - after / before)
        );
        if r <= 2 {
            assert!(after < 0.8 * before, "rank {r}: {after} vs {before}");
        }
    }
}

/// The dissertation's synthetic test (sec. 5.3.1) rendered by `synth`: a
/// height field, a tangent map modulated by a cosine and one anisotropic
/// Ashikhmin-Shirley BRDF, with parallax and self-shadowing, no
/// inter-reflections. Prints the error distribution of the recovered frames.
fn synth_case() -> (Btf, Vec<Mat3>, Vec<f64>) {
    use crate::synth::{procedural, synthesize, Brdf, SynthInputs, SynthParams};
    let (w, h) = (8, 8);
    let height = procedural::sinusoid(w, h, 0.35, 1.0, 1.0);
    let tangents = procedural::tangent_wave(w, h, 0.0, 0.5, 1.0);
    let env = |k: &str, d: f64| std::env::var(k).ok().and_then(|x| x.parse::<f64>().ok()).unwrap_or(d);
    let brdf = Brdf::AshikhminShirley {
        diffuse: [0.3; 3],
        specular: [0.4; 3],
        nu: env("DIAG_NU", 6.0),
        nv: env("DIAG_NV", 48.0),
    };
    let mut params = SynthParams::new(w, h, brdf);
    params.flat = false;
    let s = Sampling::rings(env("DIAG_RINGS", 5.0) as usize, 75.0);
    let out =
        synthesize(&SynthInputs { height: &height, tangents: Some(&tangents), albedo: None }, &s, &s, &params).unwrap();
    let frames = truth_rotations(&out.truth.normals, &out.truth.tangents);
    // Fraction of zero samples per texel (shadowed or below the local horizon).
    let dark: Vec<f64> = (0..out.btf.texels())
        .map(|j| {
            let f = out.btf.reflectance(0, j);
            f.iter().filter(|&&x| x <= 0.0).count() as f64 / f.len() as f64
        })
        .collect();
    (out.btf, frames, dark)
}

/// Normal and tangent errors of `found` against `truth` after removing the
/// best global rotation `G` (frames are defined up to `R_x -> R_x G`). The
/// lobe is symmetric under a half turn `S` about its normal, so a texel's
/// truth is `t_x` or `t_x S` (then `found = t_x S G`), whichever is nearer;
/// `G` is re-estimated on those choices (a plain mean over frames of both
/// kinds would be degenerate).
fn frame_errors(found: &[Mat3], truth: &[Mat3]) -> (Vec<f64>, Vec<f64>, f64) {
    let half = euler_zyz(std::f64::consts::PI, 0.0, 0.0);
    let turned: Vec<Mat3> = truth.iter().map(|t| mat_mul(t, &half)).collect();
    let mut chosen: Vec<Mat3> = truth.to_vec();
    let mut g = IDENTITY;
    for pass in 0..4 {
        let mut m = [[0.0; 3]; 3];
        for (f, t) in found.iter().zip(&chosen) {
            let d = mat_mul(&transpose(t), f);
            for i in 0..3 {
                for k in 0..3 {
                    m[i][k] += d[i][k];
                }
            }
        }
        g = nearest_rotation(&m);
        if pass == 3 {
            break;
        }
        for (((c, f), t), tt) in chosen.iter_mut().zip(found).zip(truth).zip(&turned) {
            let e = |r: &Mat3| rotation_angle(&mat_mul(&transpose(&mat_mul(r, &g)), f));
            *c = if e(tt) < e(t) { *tt } else { *t };
        }
    }
    let (mut ne, mut te) = (Vec::new(), Vec::new());
    for (f, t) in found.iter().zip(&chosen) {
        let tg = mat_mul(t, &g);
        ne.push(angle([f[0][2], f[1][2], f[2][2]], [tg[0][2], tg[1][2], tg[2][2]]));
        let e = angle([f[0][0], f[1][0], f[2][0]], [tg[0][0], tg[1][0], tg[2][0]]);
        te.push(e.min(180.0 - e));
    }
    (ne, te, rotation_angle(&g).to_degrees())
}

fn quantiles(v: &[f64]) -> String {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let q = |p: f64| s[((s.len() - 1) as f64 * p).round() as usize];
    format!("p10 {:.2} median {:.2} p90 {:.2} max {:.2}", q(0.1), q(0.5), q(0.9), q(1.0))
}

#[test]
fn frames_of_the_synthetic_height_field_btf() {
    let (btf, truth, dark) = synth_case();
    let (frames, _) = align_btf(&btf, &diag_params()).unwrap();
    let found: Vec<Mat3> = (0..frames.texels()).map(|j| frames.rotation(j)).collect();
    let keep: Vec<usize> = (0..found.len()).filter(|&j| dark[j] < 0.5).collect();
    let f: Vec<Mat3> = keep.iter().map(|&j| found[j]).collect();
    let t: Vec<Mat3> = keep.iter().map(|&j| truth[j]).collect();
    let (ne, te, g) = frame_errors(&f, &t);
    let tilts: Vec<f64> = t.iter().map(|r| r[2][2].clamp(-1.0, 1.0).acos().to_degrees()).collect();
    eprintln!("{} of {} texels lit at most directions; true tilts {}", keep.len(), found.len(), quantiles(&tilts));
    eprintln!("normal error (deg): {}", quantiles(&ne));
    eprintln!("tangent error (deg, modulo the lobe's half-turn symmetry): {}", quantiles(&te));
    eprintln!("global rotation removed: {g:.2} deg");
    for r in [1, 2, 4] {
        let before = rmse(&rank_r(&btf, r), &btf);
        let aligned = reparameterize(&btf, &frames).unwrap();
        let after = rmse(&restore(&rank_r(&aligned, r), &frames).unwrap(), &btf);
        eprintln!("rank {r}: RMSE before {before:.5}, after {after:.5} ({:.1}% lower)", 100.0 * (1.0 - after / before));
    }
    let (mn, mt) = (median(ne), median(te));
    assert!(mn < 2.0 && mt < 5.0, "normal median {mn}, tangent median {mt}");
}

#[test]
#[ignore = "diagnostic: plain and window-normalised correlation at the true and the found rotations"]
fn diag_objective_at_truth() {
    let (w, h) = (6, 6);
    let s = match std::env::var("DIAG_RINGS").ok().and_then(|x| x.parse().ok()) {
        Some(r) => Sampling::rings(r, 80.0),
        None => Sampling::rings(5, 75.0),
    };
    let truth = true_frames(w, h);
    let btf = render(w, h, &s, &truth);
    let band = std::env::var("DIAG_BAND").ok().and_then(|x| x.parse().ok()).unwrap_or(8);
    let mirror = std::env::var("DIAG_MIRROR").is_ok();
    let p = AlignParams {
        band,
        hemisphere: if mirror { crate::sh::Hemisphere::Mirror } else { crate::sh::Hemisphere::Zero },
        ..AlignParams::default()
    };
    let m = measure(&btf, &p).unwrap();
    let grid = grid_for(&p);
    let x0 = 0;
    let err = |rt: &Mat3, r: &Mat3| {
        let a = rotation_angle(&mat_mul(&transpose(rt), r));
        let b = rotation_angle(&mat_mul(&transpose(&mat_mul(rt, &euler_zyz(std::f64::consts::PI, 0.0, 0.0))), r));
        a.min(b).to_degrees()
    };
    let prep = PreparedReference::with_samples(&m.funcs[x0], m.samples[x0].clone());
    let plain = PreparedReference::new(&m.funcs[x0]);
    let mut ws = AlignWorkspace::default();
    for x in [3, 7, 10, 14, 20, 27] {
        let rt = mat_mul(&truth[x], &transpose(&truth[x0]));
        let rt = mat_mul(&rt, &euler_zyz(0.0, 0.0, 0.0));
        let (rw, _) = align_one(&grid, &prep, &m.funcs[x], Some((&m.samples[x], &m.window)), 20, 3, &mut ws);
        let (rp, _) = align_one(&grid, &plain, &m.funcs[x], None, 20, 3, &mut ws);
        let ncc = |r: &Mat3| {
            refine::log_ncc(&prep.refine_side, &m.samples[x0], &m.funcs[x], &m.samples[x], &m.window, r)
                .map(|((f, _, _), c)| (f.exp(), c))
        };
        eprintln!(
            "x {x}: tilt {:.1}; windowed err {:.2} deg, plain err {:.2} deg; ncc truth {:?} windowed {:?} plain {:?}",
            truth[x][2][2].acos().to_degrees(),
            err(&rt, &rw),
            err(&rt, &rp),
            ncc(&rt),
            ncc(&rw),
            ncc(&rp)
        );
    }
}

fn diag_params() -> AlignParams {
    let env = |k: &str| std::env::var(k).ok().and_then(|x| x.parse::<f64>().ok());
    let mut p = AlignParams::default();
    if let Some(b) = env("DIAG_BAND") {
        p.band = b as usize;
    }
    if let Some(b) = env("DIAG_ITER") {
        p.iterations = b as usize;
    }
    if std::env::var("DIAG_MIRROR").is_ok() {
        p.hemisphere = crate::sh::Hemisphere::Mirror;
    }
    if let Some(b) = env("DIAG_CAND") {
        p.candidates = b as usize;
    }
    if std::env::var("DIAG_WIN").is_ok() {
        p.window_normalized = true;
    }
    if let Some(b) = env("DIAG_POLISH") {
        p.polish_iterations = b as usize;
    }
    if let Some(b) = env("DIAG_REFINE") {
        p.refine_iterations = b as usize;
    }
    if let Some(b) = env("DIAG_CAP") {
        p.polish_cap_deg = b;
    }
    p
}

/// A rough BTF from the shipped gravel photograph used as a height map
/// (box-resampled to `w x w` texels), with the anisotropic lobe of the
/// synthetic test, shadows and parallax.
fn gravel_case_with_truth(w: usize) -> (Btf, Vec<Mat3>) {
    use crate::synth::{resample, synthesize, Brdf, SynthInputs, SynthParams};
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/data/gravel.png");
    let img = image::open(path).expect("examples/data/gravel.png").to_luma8();
    let data = img.pixels().map(|p| p[0] as f32 / 255.0).collect();
    let full = crate::Image::from_data(img.width() as usize, img.height() as usize, 1, data);
    let height = resample(&full, w, w);
    let brdf = Brdf::AshikhminShirley { diffuse: [0.3; 3], specular: [0.4; 3], nu: 6.0, nv: 48.0 };
    let mut params = SynthParams::new(w, w, brdf);
    params.flat = false;
    params.depth = std::env::var("DIAG_DEPTH").ok().and_then(|x| x.parse().ok()).unwrap_or(1.5);
    let s = Sampling::rings(5, 75.0);
    let out = synthesize(&SynthInputs { height: &height, tangents: None, albedo: None }, &s, &s, &params).unwrap();
    let frames = truth_rotations(&out.truth.normals, &out.truth.tangents);
    (out.btf, frames)
}

/// Rotations `(t, n x t, n)` of the synthesized truth maps.
fn truth_rotations(n: &crate::Image, t: &crate::Image) -> Vec<Mat3> {
    let mut frames = Vec::new();
    for y in 0..n.height() {
        for x in 0..n.width() {
            let nv = [n.get(x, y, 0) as f64, n.get(x, y, 1) as f64, n.get(x, y, 2) as f64];
            let tv = [t.get(x, y, 0) as f64, t.get(x, y, 1) as f64, t.get(x, y, 2) as f64];
            let b = [nv[1] * tv[2] - nv[2] * tv[1], nv[2] * tv[0] - nv[0] * tv[2], nv[0] * tv[1] - nv[1] * tv[0]];
            frames.push(nearest_rotation(&[[tv[0], b[0], nv[0]], [tv[1], b[1], nv[1]], [tv[2], b[2], nv[2]]]));
        }
    }
    frames
}

/// RMSE of `kb` components in the measured frame and `r - kb` aligned,
/// initialised from the SVD of the BTF and of its aligned residual, fitted jointly.
fn hybrid_through_decode(btf: &Btf, frames: &Frames, r: usize, kb: usize) -> f64 {
    use super::decode_fit::{fit_hybrid_through_decode, DecodeFitParams};
    let env = |k: &str| std::env::var(k).ok().and_then(|x| x.parse::<f64>().ok());
    let p = DecodeFitParams {
        iterations: env("DIAG_ALS").map_or(12, |x| x as usize),
        cg_iterations: env("DIAG_CG").map_or(8, |x| x as usize),
    };
    let base = svd_factors(btf, kb);
    let (n, a) = (btf.texels(), btf.angular());
    let mut resid = btf.clone();
    for (c, f) in base.iter().enumerate() {
        resid.channel_mut(c).iter_mut().zip(f.product(n, a)).for_each(|(x, b)| *x -= b);
    }
    let aligned = reparameterize(&resid, frames).unwrap();
    let local = (aligned.views(), aligned.lights());
    let fits = fit_hybrid_through_decode(btf, frames, local, svd_factors(&aligned, r - kb), base, &p).unwrap();
    let mut dec = aligned.clone();
    for (c, f) in fits.iter().enumerate() {
        dec.channel_mut(c).copy_from_slice(&f.factors.product(n, aligned.angular()));
    }
    let mut sum = restore(&dec, frames).unwrap();
    for (c, f) in fits.iter().enumerate() {
        sum.channel_mut(c).iter_mut().zip(f.base.product(n, a)).for_each(|(x, b)| *x += b);
    }
    rmse(&sum, btf)
}

/// Compression at equal rank before and after alignment, measured in the
/// original parameterization: the SVD of the reparameterized BTF (with the
/// estimated frames and with the true ones), and the factorization fitted
/// through the decode with all components aligned and with half of them in
/// the measured frame (`DIAG_BASE=1,2,..` adds other splits). Returns per
/// rank the error before and the better of the two fitted ones.
fn compression_table(label: &str, btf: &Btf, frames: &Frames, truth: Option<&Frames>) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let aligned = reparameterize(btf, frames).unwrap();
    let trip = rmse(&restore(&aligned, frames).unwrap(), btf);
    eprintln!("{label}: round trip reparameterize -> restore alone: RMSE {trip:.5}");
    let oracle = truth.map(|t| (t, reparameterize(btf, t).unwrap()));
    let pct = |e: f64, before: f64| 100.0 * (1.0 - e / before);
    for r in [1, 2, 4, 8] {
        let before = rmse(&rank_r(btf, r), btf);
        let after = rmse(&restore(&rank_r(&aligned, r), frames).unwrap(), btf);
        let o = oracle
            .as_ref()
            .map(|(t, a)| format!(", true frames {:.5}", rmse(&restore(&rank_r(a, r), t).unwrap(), btf)))
            .unwrap_or_default();
        eprintln!(
            "{label}: rank {r}: RMSE before {before:.5}; SVD after alignment {after:.5} ({:.1}% lower){o}",
            pct(after, before)
        );
        let mut splits = vec![0, r / 2];
        if let Ok(list) = std::env::var("DIAG_BASE") {
            splits.extend(list.split(',').filter_map(|x| x.parse::<usize>().ok()).filter(|&kb| kb <= r));
        }
        splits.sort_unstable();
        splits.dedup();
        let mut best = f64::INFINITY;
        for kb in splits {
            let e = hybrid_through_decode(btf, frames, r, kb);
            eprintln!(
                "{label}: rank {r} = {kb} measured + {} aligned, fitted through the decode: {e:.5} ({:.1}% lower)",
                r - kb,
                pct(e, before)
            );
            best = best.min(e);
        }
        out.push((before, best));
    }
    out
}

#[test]
#[ignore = "prints the compression figures of issue 5 (synthetic and gravel BTFs)"]
fn compression_gain_at_equal_rank() {
    let (btf, truth, _) = synth_case();
    let (frames, _) = align_btf(&btf, &diag_params()).unwrap();
    let t = Frames::from_rotations(btf.width(), btf.height(), &truth);
    // Issue 5: at least 20 % lower at equal rank, fitted through the decode
    // (measured 57/59/60/58 % at ranks 1/2/4/8 with all components aligned).
    for (r, (before, after)) in compression_table("synthetic", &btf, &frames, Some(&t)).into_iter().enumerate() {
        assert!(after < 0.8 * before, "synthetic, rank {}: {after} against {before}", 1 << r);
    }
    let (g, gtruth) = gravel_case_with_truth(12);
    let (frames, _) = align_btf(&g, &diag_params()).unwrap();
    let t = Frames::from_rotations(g.width(), g.height(), &gtruth);
    // Measured 65/45 % (all aligned) at ranks 1/2, 31/20.1 % (half in the measured frame) at 4/8.
    for (r, (before, after)) in compression_table("gravel", &g, &frames, Some(&t)).into_iter().enumerate() {
        assert!(after < 0.8 * before, "gravel, rank {}: {after} against {before}", 1 << r);
    }
}

#[test]
#[ignore = "diagnostic: sample-domain NCC at the found and at the true frames, per texel"]
fn diag_polish_at_truth() {
    let (w, h) = (6, 6);
    let s = Sampling::rings(5, 75.0);
    let truth = true_frames(w, h);
    let btf = render(w, h, &s, &truth);
    let p = diag_params();
    let m = measure(&btf, &p).unwrap();
    let a = align_measured(&m, &p).unwrap();
    let found = &a.rotations;
    // Gauge from the texels that agree best: iterate the nearest rotation on the inliers.
    let mut g = IDENTITY;
    for _ in 0..3 {
        let mut acc = [[0.0; 3]; 3];
        for (f, t) in found.iter().zip(&truth) {
            let d = mat_mul(&transpose(t), f);
            if rotation_angle(&mat_mul(&transpose(&g), &d)).to_degrees() < 8.0 || g == IDENTITY {
                for i in 0..3 {
                    for k in 0..3 {
                        acc[i][k] += d[i][k];
                    }
                }
            }
        }
        g = nearest_rotation(&acc);
    }
    let (ne, _, off) = frame_errors(found, &truth);
    eprintln!("frame_errors on these: normal median {:.2}, offset {off:.2}", median(ne));
    let via_frames = Frames::from_rotations(w, h, found);
    let back: Vec<Mat3> = (0..via_frames.texels()).map(|j| via_frames.rotation(j)).collect();
    eprintln!(
        "frames round trip: max {:.4} deg",
        (0..back.len())
            .map(|j| rotation_angle(&mat_mul(&transpose(&back[j]), &found[j])).to_degrees())
            .fold(0.0, f64::max)
    );
    let prep = polish::PolishReference::new(&RefineReference::new(&a.references[0]));
    let cap = p.polish_cap_deg.to_radians().cos();
    let mut ws = polish::PolishWorkspace::default();
    for x in 0..found.len() {
        let tg = mat_mul(&truth[x], &g);
        let at_found = polish::polish_rotation(&prep, &m.samples[x], &m.window, &found[x], cap, 0, &mut ws).ncc;
        let at_truth = polish::polish_rotation(&prep, &m.samples[x], &m.window, &tg, cap, 0, &mut ws).ncc;
        let from_truth = polish::polish_rotation(&prep, &m.samples[x], &m.window, &tg, cap, 30, &mut ws);
        eprintln!(
            "x {x}: err {:.2} deg; ncc found {at_found:.5} truth {at_truth:.5} polished-from-truth {:.5} (moved {:.2} deg)",
            rotation_angle(&mat_mul(&transpose(&tg), &found[x])).to_degrees(),
            from_truth.ncc,
            rotation_angle(&mat_mul(&transpose(&tg), &from_truth.rotation)).to_degrees()
        );
    }
}
