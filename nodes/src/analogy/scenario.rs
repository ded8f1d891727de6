//! Ground truth of the BTF edit (issue 7): a source BTF is synthesized from
//! the height field H_A; the target feature H_B is a known edit of H_A; the
//! true edited BTF is the synthesis of H_B with the same BRDF. The analogy's
//! edited BTF (its coordinate map applied to the source BTF, no refit) must
//! be at least twice as close to the truth as the unedited BTF, and closer
//! than single-level plain nearest-neighbour transfer. Run with
//! `--nocapture` to see RMSE and PSNR per scenario.

use super::tests::gravel;
use super::*;
use crate::btf::{Btf, Sampling};
use crate::image::Image;
use crate::synth::{synthesize as render_btf, Brdf, SynthInputs, SynthParams};

/// A known edit: target texel -> source texel.
type Edit = fn(usize, usize) -> (usize, usize);

const SIZE: usize = 48;
const DEPTH: f64 = 3.0;

fn render(h: &Image) -> Btf {
    let brdf = Brdf::Mix(vec![
        (1.0, Brdf::Lambertian { albedo: [0.55, 0.5, 0.45] }),
        (1.0, Brdf::Ward { specular: [0.08, 0.08, 0.08], alpha_x: 0.2, alpha_y: 0.2 }),
    ]);
    let mut p = SynthParams::new(SIZE, SIZE, brdf);
    p.depth = DEPTH;
    p.flat = false;
    let inputs = SynthInputs { height: h, tangents: None, albedo: None };
    render_btf(&inputs, &Sampling::rings(1, 50.0), &Sampling::rings(1, 50.0), &p).unwrap().btf
}

fn rmse(a: &Btf, b: &Btf) -> f64 {
    let s: f64 = a.data().iter().zip(b.data()).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    (s / a.data().len() as f64).sqrt()
}

fn psnr(err: f64, truth: &Btf) -> f64 {
    let peak = truth.data().iter().copied().fold(0.0f32, f32::max) as f64;
    20.0 * (peak / err).log10()
}

/// The edit as a per-texel source lookup.
fn edit(h: &Image, src: impl Fn(usize, usize) -> (usize, usize)) -> Image {
    let mut out = Image::zeros(SIZE, SIZE, 1);
    for y in 0..SIZE {
        for x in 0..SIZE {
            let (sx, sy) = src(x, y);
            out.set(x, y, 0, h.get(sx, sy, 0));
        }
    }
    out
}

fn swirl(x: usize, y: usize) -> (usize, usize) {
    let c = SIZE as f32 / 2.0;
    let (dx, dy) = (x as f32 - c, y as f32 - c);
    let t = (1.0 - (dx * dx + dy * dy).sqrt() / (0.45 * SIZE as f32)).max(0.0).powi(2) * 2.0;
    let (s, co) = t.sin_cos();
    let m = SIZE as f32 - 1.0;
    ((c + co * dx - s * dy).round().clamp(0.0, m) as usize, (c + s * dx + co * dy).round().clamp(0.0, m) as usize)
}

/// A warp by translation: a horizontal band shifted cyclically by 13 texels.
fn band_shift(x: usize, y: usize) -> (usize, usize) {
    if (14..34).contains(&y) {
        ((x + 13) % SIZE, y)
    } else {
        (x, y)
    }
}

fn copy_paste(x: usize, y: usize) -> (usize, usize) {
    if (4..20).contains(&x) && (26..44).contains(&y) {
        (x + 24, y - 22)
    } else if (30..44).contains(&x) && (30..42).contains(&y) {
        (x - 26, y - 28)
    } else {
        (x, y)
    }
}

#[test]
fn analogy_edits_of_a_synthetic_btf_approach_the_rendered_truth() {
    // Feature images live in 8-bit image files: quantise, so that texel values
    // are not unique and a plain value lookup cannot identify texels.
    let mut ha = gravel(SIZE as u32).with_names(["h"]);
    ha.data_mut().iter_mut().for_each(|v| *v = (*v * 255.0).round() / 255.0);
    let btf_a = render(&ha);
    let feat = |h: &Image| height_features(h, DEPTH as f32).unwrap();
    let fa = feat(&ha);
    let ap = btf_features(&btf_a, &BtfFeatureMethod::Pca { components: 16 }, 0).unwrap();
    let mut p = AnalogyParams::default();
    p.source.max_levels = 3;
    p.source.min_level_size = 8;
    let idx = prepare_source(&fa, &ap, &p.source).unwrap();
    // The swirl rotates the surface, so even the exact warp map applied to the
    // source BTF (the "oracle") is far from the truth: a coordinate map
    // cannot rotate reflectance functions. It is reported, not asserted.
    let scenarios: [(&str, Edit, bool); 3] =
        [("band shift", band_shift, true), ("copy-paste", copy_paste, true), ("swirl warp", swirl, false)];
    for (name, f, assert) in scenarios {
        let hb = edit(&ha, f);
        let truth = render(&hb);
        let map = synthesize(&idx, &feat(&hb), &p).unwrap();
        let result = apply_to_btf(&map, &btf_a).unwrap();
        let nn = apply_to_btf(&nearest_neighbour_transfer(&ha, &hb, 0).unwrap(), &btf_a).unwrap();
        let coords = (0..SIZE * SIZE).flat_map(|j| {
            let (x, y) = f(j % SIZE, j / SIZE);
            [x as u32, y as u32]
        });
        let oracle = apply_to_btf(&CoordMap::new(SIZE, SIZE, SIZE, SIZE, coords.collect()), &btf_a).unwrap();
        let (e_unedited, e_result, e_nn) = (rmse(&btf_a, &truth), rmse(&result, &truth), rmse(&nn, &truth));
        let e_oracle = rmse(&oracle, &truth);
        println!(
            "{name}: RMSE unedited {e_unedited:.5} ({:.2} dB), analogy {e_result:.5} ({:.2} dB), \
             plain nearest-neighbour {e_nn:.5} ({:.2} dB), exact edit map {e_oracle:.5} ({:.2} dB)",
            psnr(e_unedited, &truth),
            psnr(e_result, &truth),
            psnr(e_nn, &truth),
            psnr(e_oracle, &truth)
        );
        if !assert {
            continue;
        }
        assert!(e_result <= 0.5 * e_unedited, "{name}: {e_result} vs unedited {e_unedited}");
        assert!(e_result < e_nn, "{name}: {e_result} vs nearest neighbour {e_nn}");
    }
}

/// Prints the copy-paste and band-shift RMSE for a few parameter choices
/// (a tuning aid, not a check): `cargo test -p meso-nodes --lib sweep -- --ignored --nocapture`.
#[test]
#[ignore]
fn analogy_parameter_sweep_on_the_synthetic_btf() {
    let mut ha = gravel(SIZE as u32).with_names(["h"]);
    ha.data_mut().iter_mut().for_each(|v| *v = (*v * 255.0).round() / 255.0);
    let btf_a = render(&ha);
    let fa = height_features(&ha, DEPTH as f32).unwrap();
    let ap = btf_features(&btf_a, &BtfFeatureMethod::Pca { components: 16 }, 0).unwrap();
    let edits: [(&str, Edit); 2] = [("band", band_shift), ("paste", copy_paste)];
    let cases: Vec<(String, Image, Btf)> = edits
        .iter()
        .map(|(n, f)| {
            let hb = edit(&ha, f);
            let truth = render(&hb);
            (n.to_string(), height_features(&hb, DEPTH as f32).unwrap(), truth)
        })
        .collect();
    let mut variants: Vec<(String, AnalogyParams)> = Vec::new();
    for kappa in [1.0, 5.0, 20.0] {
        for strip in [16, 48] {
            for fw in [1.0, 4.0] {
                let mut p = AnalogyParams { kappa, strip_rows: strip, feature_weight: fw, ..Default::default() };
                p.source.max_levels = 3;
                p.source.min_level_size = 8;
                variants.push((format!("kappa {kappa} strip {strip} fw {fw}"), p));
            }
        }
    }
    let mut pm = AnalogyParams { method: SearchMethod::PatchMatch, iterations: 8, ..Default::default() };
    pm.source.max_levels = 3;
    pm.source.min_level_size = 8;
    variants.push(("patchmatch 8".into(), pm));
    for (label, p) in variants {
        let idx = prepare_source(&fa, &ap, &p.source).unwrap();
        let mut line = label.clone();
        for (n, fb, truth) in &cases {
            let map = synthesize(&idx, fb, &p).unwrap();
            let e = rmse(&apply_to_btf(&map, &btf_a).unwrap(), truth) / rmse(&btf_a, truth);
            line += &format!("  {n} {e:.3}");
        }
        println!("{line}");
    }
}
