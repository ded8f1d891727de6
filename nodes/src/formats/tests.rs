//! Round trips and property tests for every format, corruption handling,
//! and the colour models against their forward transforms.

use super::bin::Out;
use super::bonn::{self, BtfMeta, Signature};
use super::*;
use crate::btf::{Btf, BtfSource, Direction, Sampling};
use crate::image::Image;
use crate::rng::Rng;
use half::f16;
use std::io::Write;

fn rand_vec(rng: &mut Rng, n: usize, scale: f64) -> Vec<f32> {
    (0..n).map(|_| (rng.normal() * scale) as f32).collect()
}

/// Random factors: per channel K_c and scalar.
fn random_parts(w: usize, h: usize, views: Sampling, lights: Sampling, ks: &[(usize, Scalar)], seed: u64) -> DfmfParts {
    let mut rng = Rng::new(seed);
    let rows = views.len() * lights.len();
    let channels = ks
        .iter()
        .map(|&(k, scalar)| DfmfChannel {
            scalar,
            k,
            singular: (0..k).map(|i| 10.0 / (i + 1) as f64).collect(),
            u: Factors::F32(rand_vec(&mut rng, rows * k, 0.3)),
            sv: Factors::F32(rand_vec(&mut rng, w * h * k, 1.0)),
        })
        .collect();
    DfmfParts::new(w, h, views, lights, channels)
}

fn small_parts() -> DfmfParts {
    random_parts(3, 2, Sampling::rings(1, 30.0), Sampling::rings(1, 45.0), &[(2, Scalar::F16); 3], 7)
}

#[test]
fn worked_example_has_the_documented_size_and_offsets() {
    let parts = random_parts(16, 12, Sampling::bonn81(), Sampling::bonn81(), &[(4, Scalar::F16); 3], 1);
    let bytes = encode_dfmf(&parts).unwrap();
    assert_eq!(bytes.len(), 215_968);
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
    assert_eq!(&bytes[..10], b"!DFMF08FCR");
    assert_eq!(u32_at(10), 291);
    assert_eq!(u32_at(14), 4);
    assert_eq!(u32_at(282), 3);
    assert_eq!(u32_at(301), 81);
    assert_eq!((u32_at(53765), u32_at(53769), u32_at(53773), u32_at(53777)), (16, 12, 0, 4));
    assert_eq!(bytes[53833], 2);
    assert_eq!((u32_at(53834), u32_at(53838), u32_at(53842)), (4, 6561, 192));
    assert_eq!(bytes[107878], 2);
    // angle table in radians, 660 bytes per view: (theta, phi), L = 81, the light list;
    // view 2 is (15 deg, 60 deg), and so is light 2 of every view's list
    let f32_at = |o: usize| f32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
    for v in [0, 2, 80] {
        assert_eq!(u32_at(305 + 660 * v + 8), 81, "light count of view {v}");
    }
    assert_eq!(f32_at(305 + 660 * 2), 15f64.to_radians() as f32);
    assert_eq!(f32_at(305 + 660 * 2 + 4), 60f64.to_radians() as f32);
    assert_eq!(f32_at(305 + 660 * 7 + 12 + 16), 15f64.to_radians() as f32);
    assert_eq!(f32_at(305 + 660 * 7 + 12 + 20), 60f64.to_radians() as f32);
    let back = read_dfmf_bytes(&bytes).unwrap();
    assert_eq!(back.views(), &Sampling::bonn81());
    assert_eq!(back.views().name, "bonn81");
}

#[test]
fn dfmf_round_trips_for_every_scalar_size_and_mixed_ranks() {
    let parts = random_parts(
        5,
        3,
        Sampling::rings(2, 60.0),
        Sampling::rings(1, 40.0),
        &[(1, Scalar::F16), (4, Scalar::F32), (3, Scalar::F64)],
        3,
    );
    let bytes = encode_dfmf(&parts).unwrap();
    let back = read_dfmf_bytes(&bytes).unwrap();
    let expected = Dfmf::from_parts(parts.clone()).unwrap();
    assert_eq!(back.parts().channels, expected.parts().channels);
    assert_eq!(back.ranks(), vec![1, 4, 3]);
    // f16 channel: exactly the f16 rounding of the input; f32 and f64 unchanged
    let Factors::F32(u0) = &back.parts().channels[0].u else { panic!() };
    let Factors::F32(u0_in) = &parts.channels[0].u else { panic!() };
    assert!(u0.iter().zip(u0_in).all(|(a, b)| *a == f16::from_f32(*b).to_f32()));
    assert_eq!(back.parts().channels[1].u, parts.channels[1].u);
    assert_eq!(back.parts().channels[2].sv.to_f64(), parts.channels[2].sv.to_f64());
    assert_eq!(back.parts().views.directions(), parts.views.directions());
    assert_eq!(back.parts().lights.directions(), parts.lights.directions());
    assert_eq!(back.parts().meta, parts.meta);
    // writing what was read gives the same bytes
    assert_eq!(encode_dfmf(back.parts()).unwrap(), bytes);
    // the file size follows the format: common part, colour block, then per
    // channel 13 + (1 + rows + cols) K s bytes
    let (nv, nl, cols) = (19, 7, 15);
    let common = 10 + 291 + 4 + nv * 8 + nv * (4 + nl * 8) + 8 + 4;
    let body: usize = [(1, 2), (4, 4), (3, 8)].iter().map(|(k, s)| 13 + (1 + nv * nl + cols) * k * s).sum();
    assert_eq!(bytes.len(), common + 4 + 4 + 12 + 36 + body);
    assert_eq!(back.file_factor_bytes() as usize + 3 * 13, body);
}

#[test]
fn decoder_matches_the_factor_product_to_half_precision() {
    let parts = random_parts(6, 4, Sampling::rings(1, 30.0), Sampling::rings(2, 60.0), &[(5, Scalar::F16); 3], 11);
    let dfmf = read_dfmf_bytes(&encode_dfmf(&parts).unwrap()).unwrap();
    let (w, h, nl) = (6, 4, dfmf.lights().len());
    let mut img = vec![0f32; w * h * 3];
    let mut px = [0f32; 3];
    for v in [0, 3, 6] {
        for l in [0, 5, nl - 1] {
            dfmf.decode_image(v, l, &mut img);
            for y in 0..h {
                for x in 0..w {
                    dfmf.decode(v, l, x, y, &mut px);
                    for c in 0..3 {
                        let ch = &parts.channels[c];
                        let (Factors::F32(u), Factors::F32(sv)) = (&ch.u, &ch.sv) else { panic!() };
                        let r = v * nl + l;
                        let j = y * w + x;
                        let (mut exact, mut mag) = (0f64, 0f64);
                        for k in 0..5 {
                            let p = u[r * 5 + k] as f64 * sv[j * 5 + k] as f64;
                            exact += p;
                            mag += p.abs();
                        }
                        // each factor is rounded by at most 2^-11 relative (plus the
                        // subnormal floor), so each product by about 2^-10
                        let tol = mag * 2f64.powi(-10) * 1.01 + 1e-6;
                        let got = img[j * 3 + c] as f64;
                        assert!((got - exact).abs() <= tol, "v{v} l{l} ({x},{y}) c{c}: {got} vs {exact} (tol {tol})");
                        assert_eq!(px[c], img[j * 3 + c]);
                    }
                }
            }
        }
    }
}

/// Whole images (single and batched, on one thread and on several) equal
/// random access bit for bit, in every decodable colour model, with and
/// without the cosine flag, for f16, f32 and mixed/f64 factors, on an image
/// large enough to be decoded in parallel and with ragged panels and groups.
#[test]
fn whole_image_and_batched_decode_equal_random_access_bit_for_bit() {
    let (w, h) = (50, 44);
    let (views, lights) = (Sampling::rings(1, 30.0), Sampling::rings(2, 60.0));
    let nl = lights.len();
    let pairs: Vec<(usize, usize)> = (0..nl.min(6)).map(|l| (1, l)).chain([(0, nl - 1), (2, 0)]).collect();
    let models = [
        ColorModel::Rgb,
        ColorModel::Yuv,
        ColorModel::Pca,
        ColorModel::YCoCg,
        ColorModel::YlogUv,
        ColorModel::YlogUlogVlog,
        ColorModel::YlogUdivYVdivY,
        ColorModel::LogRgb,
    ];
    let scalars = [
        [Scalar::F16; 3],
        [Scalar::F32; 3],
        [Scalar::F16, Scalar::F32, Scalar::F16],
        [Scalar::F16, Scalar::F64, Scalar::F32],
    ];
    let pools: Vec<rayon::ThreadPool> =
        [1, 3].iter().map(|&t| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap()).collect();
    for (si, sc) in scalars.iter().enumerate() {
        let ks = [(20, sc[0]), (22, sc[1]), (19, sc[2])];
        let mut parts = random_parts(w, h, views.clone(), lights.clone(), &ks, 40 + si as u64);
        for ch in &mut parts.channels {
            if let Factors::F32(sv) = &mut ch.sv {
                sv.iter_mut().for_each(|x| *x *= 0.3);
            }
        }
        parts.color_mean = [0.1, -0.2, 0.3];
        parts.color_matrix = [0.6, 0.3, 0.1, -0.2, 0.9, 0.4, 0.5, -0.7, 0.2];
        for model in models {
            for cosine in [false, true] {
                let mut p = parts.clone();
                p.color_model = model;
                p.meta.cosine = cosine;
                let d = Dfmf::from_parts(p).unwrap();
                assert!(d.image_macs() >= super::dfmf::PARALLEL_MACS, "the image is decoded in parallel");
                let n = w * h * 3;
                let mut batch = vec![f32::NAN; pairs.len() * n];
                pools[1].install(|| d.decode_images(&pairs, &mut batch));
                let mut img = vec![f32::NAN; n];
                let mut px = [0f32; 3];
                for (i, &(v, l)) in pairs.iter().enumerate() {
                    // inside pools of 1 and 3 threads (work stealing), then from
                    // this thread (the global pool's fixed per-thread shares)
                    for pool in pools.iter().map(Some).chain([None]) {
                        match pool {
                            Some(pool) => pool.install(|| d.decode_image(v, l, &mut img)),
                            None => d.decode_image(v, l, &mut img),
                        }
                        let what = format!("{sc:?} {model:?} cosine {cosine} v{v} l{l}");
                        assert!(img.iter().all(|x| x.is_finite()), "{what}");
                        for j in 0..w * h {
                            d.decode(v, l, j % w, j / w, &mut px);
                            for c in 0..3 {
                                let (a, b, e) = (img[j * 3 + c], batch[i * n + j * 3 + c], px[c]);
                                assert_eq!(a.to_bits(), e.to_bits(), "{what} texel {j} c{c}: image {a} vs texel {e}");
                                assert_eq!(b.to_bits(), e.to_bits(), "{what} texel {j} c{c}: batch {b} vs texel {e}");
                            }
                        }
                    }
                }
            }
        }
    }
}

/// A K=1 DFMF whose stored values at texel j are `d[j]` (u = 1).
fn with_values(model: ColorModel, d: &[[f64; 3]], mean: [f32; 3], m: [f32; 9], cosine: bool) -> Dfmf {
    let lights = Sampling::custom("l", vec![Direction::new(0.0, 0.0), Direction::new(60.0, 90.0)]);
    let views = Sampling::custom("v", vec![Direction::new(0.0, 0.0)]);
    let channels = (0..3)
        .map(|c| DfmfChannel {
            scalar: Scalar::F64,
            k: 1,
            singular: vec![1.0],
            u: Factors::F64(vec![1.0, 1.0]),
            sv: Factors::F64(d.iter().map(|p| p[c]).collect()),
        })
        .collect();
    let mut parts = DfmfParts::new(d.len(), 1, views, lights, channels);
    parts.color_model = model;
    parts.color_mean = mean;
    parts.color_matrix = m;
    parts.meta.cosine = cosine;
    Dfmf::from_parts(parts).unwrap()
}

fn inverse3(m: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let a = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    let inv = a.try_inverse().unwrap();
    std::array::from_fn(|i| std::array::from_fn(|j| inv[(i, j)]))
}

fn mul(m: &[[f64; 3]; 3], x: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| (0..3).map(|j| m[i][j] * x[j]).sum())
}

#[test]
fn colour_models_invert_their_forward_transforms() {
    let rgb: Vec<[f64; 3]> = vec![[0.2, 0.5, 0.1], [1.7, 0.3, 0.9], [0.01, 0.02, 0.03], [3.0, 2.5, 0.0]];
    let yuv2rgb = [[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]];
    let rgb2yuv = inverse3(yuv2rgb);
    let eps = 1e-5;
    let ycocg = |p: [f64; 3]| {
        [p[0] / 4.0 + p[1] / 2.0 + p[2] / 4.0, (p[0] - p[2]) / 2.0, -p[0] / 4.0 + p[1] / 2.0 - p[2] / 4.0]
    };
    type Forward = Box<dyn Fn([f64; 3]) -> [f64; 3]>;
    let forward: Vec<(ColorModel, Forward)> = vec![
        (ColorModel::Rgb, Box::new(|p| p)),
        (ColorModel::Yuv, Box::new(move |p| mul(&rgb2yuv, p))),
        (ColorModel::YCoCg, Box::new(ycocg)),
        (
            ColorModel::YlogUv,
            Box::new(move |p| {
                let q = mul(&rgb2yuv, p);
                [(q[0] + eps).ln(), q[1], q[2]]
            }),
        ),
        (
            ColorModel::YlogUlogVlog,
            Box::new(move |p| {
                let q = mul(&rgb2yuv, p);
                let lg = |u: f64| if u == 0.0 { 0.0 } else { u.signum() * (u.abs() / eps).ln() };
                [(q[0] + eps).ln(), lg(q[1]), lg(q[2])]
            }),
        ),
        (
            ColorModel::YlogUdivYVdivY,
            Box::new(move |p| {
                let q = mul(&rgb2yuv, p);
                [(q[0] + eps).ln(), q[1] / (q[0] + eps), q[2] / (q[0] + eps)]
            }),
        ),
        (ColorModel::LogRgb, Box::new(move |p| p.map(|x| (x + eps).ln()))),
    ];
    for (model, f) in &forward {
        let d: Vec<[f64; 3]> = rgb.iter().map(|&p| f(p)).collect();
        let b = with_values(*model, &d, [0.0; 3], super::dfmf::IDENTITY, false);
        let mut out = vec![0f32; rgb.len() * 3];
        b.decode_image(0, 0, &mut out);
        for (j, p) in rgb.iter().enumerate() {
            for c in 0..3 {
                assert!(
                    (out[j * 3 + c] as f64 - p[c]).abs() < 1e-5 * (1.0 + p[c]),
                    "{model:?} texel {j} c{c}: {}",
                    out[j * 3 + c]
                );
            }
        }
    }
    // PCA: rgb = d M + mean, with a rotation M
    let (s, co) = (0.6f64, 0.8f64);
    let m = [[co, s, 0.0], [-s, co, 0.0], [0.0, 0.0, 1.0]];
    let mean = [0.1f32, 0.2, 0.3];
    let mt: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| m[j][i]));
    let minv_t = inverse3(mt);
    let d: Vec<[f64; 3]> = rgb
        .iter()
        .map(|p| mul(&minv_t, [p[0] - mean[0] as f64, p[1] - mean[1] as f64, p[2] - mean[2] as f64]))
        .collect();
    let flat: [f32; 9] = std::array::from_fn(|k| m[k / 3][k % 3] as f32);
    let b = with_values(ColorModel::Pca, &d, mean, flat, false);
    let mut out = vec![0f32; rgb.len() * 3];
    b.decode_image(0, 0, &mut out);
    for (j, p) in rgb.iter().enumerate() {
        for c in 0..3 {
            assert!((out[j * 3 + c] as f64 - p[c]).abs() < 1e-6, "PCA texel {j} c{c}");
        }
    }
    // the cosine flag divides by cos(theta_light) = 0.5 for the 60 degree light
    let b = with_values(ColorModel::Rgb, &rgb, [0.0; 3], super::dfmf::IDENTITY, true);
    let mut px = [0f32; 3];
    b.decode(0, 1, 1, 0, &mut px);
    assert!((px[0] as f64 - 1.7 / 0.5).abs() < 1e-5, "{px:?}");
    b.decode(0, 0, 1, 0, &mut px);
    assert_eq!(px[0], 1.7f32);
    // unsupported models are refused
    let mut parts = b.into_parts();
    parts.color_model = ColorModel::Lab;
    assert!(matches!(Dfmf::from_parts(parts.clone()), Err(FormatError::ColorModel { code: 2 })));
    parts.color_model = ColorModel::from_code(7);
    assert!(matches!(Dfmf::from_parts(parts), Err(FormatError::ColorModel { code: 7 })));
}

#[test]
fn corrupt_and_truncated_dfmf_files_are_errors_not_panics() {
    let bytes = encode_dfmf(&small_parts()).unwrap();
    read_dfmf_bytes(&bytes).unwrap();
    for cut in 0..bytes.len() {
        assert!(read_dfmf_bytes(&bytes[..cut]).is_err(), "truncated at {cut} accepted");
    }
    let mut extra = bytes.clone();
    extra.push(0);
    assert!(matches!(read_dfmf_bytes(&extra), Err(FormatError::Trailing { count: 1, .. })));
    // flipping any byte gives an error or a valid result, never a panic
    for i in 0..bytes.len() {
        for mask in [0xff, 0x01, 0x80] {
            let mut b = bytes.clone();
            b[i] ^= mask;
            let _ = read_dfmf_bytes(&b);
            let _ = read_bdif_bytes(&b, 1 << 20);
            let _ = read_fmf_bytes(&b);
        }
    }
    let mut b = bytes.clone();
    b[1] = b'X';
    assert!(matches!(read_dfmf_bytes(&b), Err(FormatError::Signature { .. })));
    let mut b = bytes.clone();
    b[10] = 0x24; // meta size 292
    assert!(matches!(read_dfmf_bytes(&b), Err(FormatError::MetaSize { declared: 292, consumed: 291 })));
    let mut b = bytes.clone();
    b[301..305].copy_from_slice(&u32::MAX.to_le_bytes()); // absurd view count
    assert!(matches!(read_dfmf_bytes(&b), Err(FormatError::TooLarge { count: 4294967295, .. })));
    // a second view with a different light count (each view: 8 bytes of angles, L, 7 lights)
    let second = 305 + (12 + 7 * 8) + 8;
    let mut b = bytes.clone();
    assert_eq!(u32::from_le_bytes(b[second..second + 4].try_into().unwrap()), 7);
    b[second] = 6;
    assert!(matches!(read_dfmf_bytes(&b), Err(FormatError::LightCount { view: 1, count: 6, first: 7 })));
    assert!(matches!(read_bdif_bytes(&bytes, 1 << 20), Err(FormatError::WrongKind { .. })));
}

#[test]
fn dfmf_survives_the_engine_cache_encoding() {
    use meso_engine::Data;
    let parts = random_parts(
        4,
        2,
        Sampling::dome151(),
        Sampling::rings(1, 30.0),
        &[(2, Scalar::F16), (1, Scalar::F64), (3, Scalar::F32)],
        5,
    );
    let d = Dfmf::from_parts(parts).unwrap();
    let mut bytes = Vec::new();
    d.encode(&mut bytes);
    let back = Dfmf::decode_value(&bytes).unwrap();
    assert_eq!(back.type_name(), "Dfmf");
    assert_eq!(back.as_any().downcast_ref::<Dfmf>().unwrap(), &d);
    bytes.pop();
    assert!(Dfmf::decode_value(&bytes).is_err());
}

fn f16_btf(w: usize, h: usize, c: usize, views: Sampling, lights: Sampling, seed: u64) -> Btf {
    let mut b = Btf::zeros(w, h, c, views, lights, 1 << 26).unwrap();
    let mut rng = Rng::new(seed);
    for x in b.data_mut() {
        *x = f16::from_f64(rng.f64() * 2.0).to_f32();
    }
    b
}

#[test]
fn bdif_round_trips_f16_data_exactly_and_applies_the_cosine_flag() {
    let b = f16_btf(5, 9, 3, Sampling::rings(1, 30.0), Sampling::rings(1, 60.0), 2);
    let bytes = encode_bdif(&b, &BtfMeta::rgb()).unwrap();
    let (back, meta) = read_bdif_bytes(&bytes, 1 << 26).unwrap();
    assert_eq!(back.data(), b.data());
    assert_eq!((back.width(), back.height(), back.channels()), (5, 9, 3));
    assert_eq!(back.views().directions(), b.views().directions());
    assert_eq!(back.lights().directions(), b.lights().directions());
    assert_eq!(meta.channel_names, vec!["R", "G", "B"]);
    // 9 rows in chunks of 4 scan lines: 3 chunks of 20, 20, 5 texels
    let per = 3 * 7 * 7 * 2;
    let header = bytes.len() - (20 + 20 + 5) * per - 3 * 4;
    assert_eq!(u32::from_le_bytes(bytes[header..header + 4].try_into().unwrap()) as usize, 20 * per);
    // cosine flag at offset 10 + 264: values are divided by the light's cos(theta)
    let mut c = bytes.clone();
    c[274] = 1;
    let (cb, cm) = read_bdif_bytes(&c, 1 << 26).unwrap();
    assert!(!cm.cosine);
    let z = b.lights().vector(3)[2] as f32;
    assert_eq!(cb.get(2, 4, 8, 5, 3), b.get(2, 4, 8, 5, 3) / z);
    for cut in (0..bytes.len()).step_by(7) {
        assert!(read_bdif_bytes(&bytes[..cut], 1 << 26).is_err());
    }
    // the budget is checked before allocating
    assert!(matches!(read_bdif_bytes(&bytes, 1000), Err(FormatError::Btf(crate::BtfError::OverBudget { .. }))));
    // values outside the f16 range are refused when writing
    let mut big = b.clone();
    big.set(0, 0, 0, 0, 0, 1e6);
    assert!(encode_bdif(&big, &BtfMeta::rgb()).is_err());
}

#[test]
fn sparse_bdif_reads_only_masked_texels() {
    // hand-built: 2 x 1 texels, compression 2, mask [0, 1], one ABRDF stored
    let views = Sampling::rings(1, 30.0);
    let lights = Sampling::custom("l", vec![Direction::new(0.0, 0.0), Direction::new(30.0, 0.0)]);
    let mut bytes = Vec::new();
    let mut o = Out { w: &mut bytes };
    bonn::write_common(&mut o, Signature::Bdif, &BtfMeta::with_channels(&["Y"]), &views, &lights, 2, 1).unwrap();
    o.u32(4).unwrap();
    o.u8(2).unwrap();
    o.bytes(&[0, 1]).unwrap();
    o.u32(0).unwrap();
    let n = 7 * 2;
    o.u32((n * 2) as u32).unwrap();
    for i in 0..n {
        o.bytes(&f16::from_f32(i as f32).to_le_bytes()).unwrap();
    }
    let (b, _) = read_bdif_bytes(&bytes, 1 << 20).unwrap();
    // value (c, l, v) of ABRDF a at c + C (l + L (v + V a))
    assert_eq!(b.get(0, 1, 0, 3, 1), (3 * 2 + 1) as f32);
    assert_eq!(b.get(0, 0, 0, 3, 1), 0.0);
}

/// Test-only FMF writer following bonn-btf.md §5.
fn fmf_bytes(ext: Option<(u8, bool)>, c: usize, w: usize, h: usize, k: usize, u: &[f32], sv: &[f32]) -> Vec<u8> {
    let views = Sampling::rings(1, 30.0);
    let lights = Sampling::rings(1, 50.0);
    let names: Vec<String> = (0..c).map(|i| format!("C{i}")).collect();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    let mut bytes = Vec::new();
    let mut o = Out { w: &mut bytes };
    let sig = if ext.is_some() { Signature::FmfExtended } else { Signature::Fmf };
    bonn::write_common(&mut o, sig, &BtfMeta::with_channels(&names), &views, &lights, w, h).unwrap();
    o.u32(0).unwrap();
    if let Some((e, drr)) = ext {
        o.u8(e).unwrap();
        o.u32(drr as u32).unwrap();
        o.u32(2).unwrap();
        o.u32(1).unwrap();
        o.bytes(&[0, 60, 0, 64]).unwrap(); // f16 1.0, 2.0
    }
    o.u32(k as u32).unwrap();
    o.u8(4).unwrap();
    o.u32(k as u32).unwrap();
    o.u32((c * 49) as u32).unwrap();
    o.u32((w * h) as u32).unwrap();
    for x in vec![1f32; k].iter().chain(u).chain(sv) {
        o.f32(*x).unwrap();
    }
    bytes
}

#[test]
fn fmf_decodes_channel_fastest_rows_and_dynamic_range_reduction() {
    let (c, w, h, k) = (3, 4, 2, 3);
    let mut rng = Rng::new(9);
    let u = rand_vec(&mut rng, c * 49 * k, 0.5);
    let sv = rand_vec(&mut rng, w * h * k, 0.5);
    let expect = |v: usize, l: usize, ch: usize, j: usize| -> f64 {
        let r = (v * 7 + l) * c + ch;
        (0..k).map(|i| u[r * k + i] as f64 * sv[j * k + i] as f64).sum()
    };
    for ext in [None, Some((2, false)), Some((2, true))] {
        let f = read_fmf_bytes(&fmf_bytes(ext, c, w, h, k, &u, &sv)).unwrap();
        let mut img = vec![0f32; w * h * c];
        f.decode_image(4, 6, &mut img);
        for j in 0..w * h {
            for ch in 0..c {
                let d = expect(4, 6, ch, j);
                let want = if ext == Some((2, true)) { d.exp() - 1e-5 } else { d };
                assert!((img[j * c + ch] as f64 - want).abs() < 1e-6, "{ext:?}");
            }
        }
        if ext.is_some() {
            assert_eq!(f.height_map, Some((2, 1, vec![1.0, 2.0])));
        }
    }
    let mut bad = fmf_bytes(Some((3, false)), c, w, h, k, &u, &sv);
    assert!(matches!(read_fmf_bytes(&bad), Err(FormatError::ExtensionVersion(3))));
    bad.truncate(bad.len() - 1);
    assert!(read_fmf_bytes(&bad).is_err());
}

fn test_image(w: usize, h: usize, c: usize, seed: u64) -> Image {
    let mut rng = Rng::new(seed);
    Image::from_data(w, h, c, (0..w * h * c).map(|_| rng.f64() as f32).collect())
}

#[test]
fn png_round_trips_at_8_and_16_bits() {
    for c in 1..=4 {
        let img = test_image(5, 3, c, c as u64);
        // 16-bit linear: every sample comes back as its nearest code / 65535
        let back =
            decode_image_bytes(&encode_png(&img, &PngOptions::linear16()).unwrap(), "t", &ReadOptions::default())
                .unwrap();
        assert_eq!((back.width(), back.height(), back.channels()), (5, 3, c));
        for (a, b) in img.data().iter().zip(back.data()) {
            assert_eq!(*b, (a * 65535.0).round() / 65535.0);
        }
        // re-encoding decoded data is exact
        let again =
            decode_image_bytes(&encode_png(&back, &PngOptions::linear16()).unwrap(), "t", &ReadOptions::default())
                .unwrap();
        assert_eq!(again, back);
        // 8-bit sRGB: decode(encode(x)) is within half an sRGB code of x
        let back8 =
            decode_image_bytes(&encode_png(&img, &PngOptions::default()).unwrap(), "t", &ReadOptions::default())
                .unwrap();
        let alpha = c == 2 || c == 4;
        for (i, (a, b)) in img.data().iter().zip(back8.data()).enumerate() {
            let is_alpha = alpha && i % c == c - 1;
            let (ea, eb) = if is_alpha { (*a, *b) } else { (linear_to_srgb(*a), linear_to_srgb(*b)) };
            assert!((ea - eb).abs() <= 0.5 / 255.0 + 1e-6, "c{c} i{i}: {a} {b}");
        }
        let no_alpha = decode_image_bytes(
            &encode_png(&img, &PngOptions::default()).unwrap(),
            "t",
            &ReadOptions { keep_alpha: false, ..Default::default() },
        )
        .unwrap();
        assert_eq!(no_alpha.channels(), if alpha { c - 1 } else { c });
    }
    // linear 8-bit read: code k is exactly k / 255; out-of-range values clamp
    let img = Image::from_data(3, 1, 1, vec![-0.5, 0.5, 7.0]);
    let back = decode_image_bytes(
        &encode_png(&img, &PngOptions { bit_depth: 8, srgb: false }).unwrap(),
        "t",
        &ReadOptions::linear(),
    )
    .unwrap();
    assert_eq!(back.data(), &[0.0, 128.0 / 255.0, 1.0]);
    let nan = Image::from_data(1, 1, 1, vec![f32::NAN]);
    assert!(matches!(encode_png(&nan, &PngOptions::default()), Err(FormatError::NonFinite { .. })));
}

#[test]
fn exr_round_trips_f32_exactly_and_reads_f16() {
    let mut img = test_image(4, 3, 3, 5);
    img.data_mut()[0] = -2.5e-9;
    img.data_mut()[4] = 1e30;
    let enc = encode_exr(&img).unwrap();
    let back = decode_image_bytes(&enc, "t", &ReadOptions::default()).unwrap();
    assert_eq!(back, img);
    let gray = test_image(2, 2, 1, 6);
    assert_eq!(decode_image_bytes(&encode_exr(&gray).unwrap(), "t", &ReadOptions::default()).unwrap(), gray);
    let named = test_image(2, 1, 2, 7).with_names(["height", "mask"]);
    assert_eq!(decode_image_bytes(&encode_exr(&named).unwrap(), "t", &ReadOptions::default()).unwrap(), named);
    // negative policy
    let e = decode_image_bytes(
        &encode_exr(&img).unwrap(),
        "t",
        &ReadOptions { negative: NegativePolicy::Error, ..Default::default() },
    );
    assert!(matches!(e, Err(FormatError::Negative { x: 0, y: 0, c: 0, .. })));
    let cl = decode_image_bytes(
        &encode_exr(&img).unwrap(),
        "t",
        &ReadOptions { negative: NegativePolicy::Clamp, ..Default::default() },
    )
    .unwrap();
    assert_eq!(cl.data()[0], 0.0);
    // half-float RGB: widened exactly, no alpha invented
    img.data_mut()[4] = 3.0;
    let bytes = half_exr(&img);
    let h = decode_image_bytes(&bytes, "t", &ReadOptions::default()).unwrap();
    assert_eq!(h.channels(), 3);
    for (a, b) in img.data().iter().zip(h.data()) {
        assert_eq!(*b, f16::from_f32(*a).to_f32());
    }
}

/// An RGB half-float EXR (as the UTIA database ships) written with the exr crate.
fn half_exr(img: &Image) -> Vec<u8> {
    use exr::prelude::*;
    let c = img.channels();
    let chans: SmallVec<[AnyChannel<FlatSamples>; 4]> = ["R", "G", "B"]
        .iter()
        .enumerate()
        .map(|(k, n)| {
            let v: Vec<f16> = img.data().iter().skip(k).step_by(c).map(|&x| f16::from_f32(x)).collect();
            AnyChannel::new(*n, FlatSamples::F16(v))
        })
        .collect();
    let layer = Layer::new(
        (img.width(), img.height()),
        LayerAttributes::default(),
        Encoding::FAST_LOSSLESS,
        AnyChannels::sort(chans),
    );
    let mut out = std::io::Cursor::new(Vec::new());
    exr::prelude::Image::from_layer(layer).write().to_buffered(&mut out).unwrap();
    out.into_inner()
}

#[test]
fn jpeg_is_decoded_as_srgb_rgb() {
    let raw: Vec<u8> = (0..8 * 8).flat_map(|_| [200u8, 100, 30]).collect();
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 100)
        .encode(&raw, 8, 8, image::ExtendedColorType::Rgb8)
        .unwrap();
    let img = decode_image_bytes(&bytes, "t", &ReadOptions::default()).unwrap();
    assert_eq!(img.names(), &["r", "g", "b"]);
    // red stays first (RGB, not BGR); a JPEG code may move by a few steps
    for (c, code) in [200.0f32, 100.0, 30.0].iter().enumerate() {
        let want = srgb_to_linear(code / 255.0);
        assert!((img.get(3, 3, c) - want).abs() < srgb_to_linear((code + 3.0) / 255.0) - want, "{c}");
    }
}

/// A zip of images named by angles, entries in a scrambled order.
fn angle_zip(
    views: &[(u32, u32)],
    lights: &[(u32, u32)],
    sep: char,
    prefix: &str,
    image: impl Fn(usize, usize) -> (Vec<u8>, &'static str),
) -> tempfile::NamedTempFile {
    let f = tempfile::NamedTempFile::new().unwrap();
    let mut z = zip::ZipWriter::new(f.reopen().unwrap());
    let mut combos: Vec<(usize, usize)> =
        (0..views.len()).flat_map(|v| (0..lights.len()).map(move |l| (v, l))).collect();
    combos.reverse();
    let mid = combos.len() / 2;
    combos.swap(0, mid);
    for (v, l) in combos {
        let (bytes, ext) = image(v, l);
        let (tl, pl) = lights[l];
        let (tv, pv) = views[v];
        let name = format!("{prefix}tl{tl:03}{sep}pl{pl:03}{sep}tv{tv:03}{sep}pv{pv:03}.{ext}");
        z.start_file(name, zip::write::SimpleFileOptions::default()).unwrap();
        z.write_all(&bytes).unwrap();
    }
    z.start_file("readme.txt", zip::write::SimpleFileOptions::default()).unwrap();
    z.write_all(b"ignored").unwrap();
    z.finish().unwrap();
    f
}

/// An 8-bit RGB PNG whose samples encode (v, l, x, y).
fn code_png(v: usize, l: usize) -> (Vec<u8>, &'static str) {
    let (w, h) = (3, 2);
    let data: Vec<f32> =
        (0..w * h).flat_map(|j| (0..3).map(move |c| ((v * 40 + l * 10 + j * 3 + c) % 256) as f32 / 255.0)).collect();
    let img = Image::from_data(w, h, 3, data);
    (encode_png(&img, &PngOptions { bit_depth: 8, srgb: false }).unwrap(), "png")
}

#[test]
fn ubo_zip_archives_become_dense_btfs_in_ring_order() {
    let views = [(15, 60), (0, 0), (15, 0)];
    let lights = [(45, 120), (0, 0)];
    let f = angle_zip(&views, &lights, ' ', "BTF/00001 ", code_png);
    let opts = ArchiveOptions { read: ReadOptions::linear(), ..Default::default() };
    let b = read_angle_archive(f.path(), &opts).unwrap();
    let dirs = |s: &Sampling| s.directions().iter().map(|d| (d.theta_deg, d.phi_deg)).collect::<Vec<_>>();
    assert_eq!(dirs(b.views()), vec![(0.0, 0.0), (15.0, 0.0), (15.0, 60.0)]);
    assert_eq!(dirs(b.lights()), vec![(0.0, 0.0), (45.0, 120.0)]);
    // sorted view 2 is input view 0, sorted light 1 is input light 0
    for (sv, iv) in [(0, 1), (1, 2), (2, 0)] {
        for (sl, il) in [(0, 1), (1, 0)] {
            for j in 0..6 {
                for c in 0..3 {
                    let want = ((iv * 40 + il * 10 + j * 3 + c) % 256) as f32 / 255.0;
                    assert_eq!(b.get(c, j % 3, j / 3, sv, sl), want);
                }
            }
        }
    }
    // sRGB decoding is the default
    let s = read_angle_archive(f.path(), &ArchiveOptions::default()).unwrap();
    assert_eq!(s.get(1, 1, 1, 0, 0), srgb_to_linear(b.get(1, 1, 1, 0, 0)));
    // budget is checked before allocating
    let tight = ArchiveOptions { budget_bytes: 100, ..Default::default() };
    assert!(matches!(read_angle_archive(f.path(), &tight), Err(FormatError::Btf(crate::BtfError::OverBudget { .. }))));
    let d = describe(f.path()).unwrap();
    assert!(d.contains("6 angle-named images (png), 3 views x 2 lights, 1 other"), "{d}");
}

#[test]
fn archive_duplicates_missing_combinations_and_bad_names_are_errors() {
    let f = tempfile::NamedTempFile::new().unwrap();
    // two entries with the same angles (different folders are not distinct)
    let mut z = zip::ZipWriter::new(std::fs::File::create(f.path()).unwrap());
    for name in ["x/tl000 pl000 tv000 pv000.png", "y/tl000 pl000 tv000 pv000.png"] {
        z.start_file(name, zip::write::SimpleFileOptions::default()).unwrap();
        z.write_all(&code_png(0, 0).0).unwrap();
    }
    z.finish().unwrap();
    assert!(matches!(read_angle_archive(f.path(), &ArchiveOptions::default()), Err(FormatError::Duplicate { .. })));
    let dir = tempfile::tempdir().unwrap();
    for (name, v) in
        [("tl000_pl000_tv000_pv000.png", 0), ("tl015_pl000_tv000_pv000.png", 1), ("tl000_pl000_tv015_pv000.png", 2)]
    {
        std::fs::write(dir.path().join(name), code_png(v, 0).0).unwrap();
    }
    match read_angle_dir(dir.path(), &ArchiveOptions::default()) {
        Err(FormatError::Missing { view_theta, light_theta, .. }) => {
            assert_eq!((view_theta, light_theta), (15.0, 15.0))
        }
        other => panic!("{other:?}"),
    }
    std::fs::write(dir.path().join("tl015_pl000_tv015_pv000.png"), code_png(3, 0).0).unwrap();
    std::fs::write(dir.path().join("preview.png"), code_png(3, 0).0).unwrap();
    assert!(read_angle_dir(dir.path(), &ArchiveOptions::default()).is_err());
    std::fs::remove_file(dir.path().join("preview.png")).unwrap();
    let b = read_angle_dir(dir.path(), &ArchiveOptions { read: ReadOptions::linear(), ..Default::default() }).unwrap();
    assert_eq!((b.views().len(), b.lights().len()), (2, 2));
    assert_eq!(b.get(0, 0, 0, 1, 1), code_png_value(3, 0, 0, 0));
    assert!(parse_name_ok("00012 tl045 pl120 tv000 pv345.JPG") == Some([45, 120, 0, 345]));
    assert!(parse_name_ok("tl45 pl120 tv000 pv345.jpg").is_none());
}

fn code_png_value(v: usize, l: usize, j: usize, c: usize) -> f32 {
    ((v * 40 + l * 10 + j * 3 + c) % 256) as f32 / 255.0
}

fn parse_name_ok(n: &str) -> Option<[u32; 4]> {
    super::archive::parse_name(n).and_then(Result::ok)
}

#[test]
fn atrium_hdr_and_utia_exr_archives() {
    // HDR with the ATRIUM resolution line "+X w -Y h": btf-extractor reads
    // top-down rows of w pixels and mirrors them
    let hdr = |v: usize, l: usize| {
        let px: Vec<[u8; 4]> = (0..6).map(|i| [(8 + i + 10 * v + 20 * l) as u8, 16, 32, 128]).collect();
        (super::hdr::flat_rgbe("+X 2 -Y 3", &px), "hdr")
    };
    let f = angle_zip(&[(0, 0)], &[(0, 0), (30, 90)], ' ', "", hdr);
    let b = read_angle_archive(f.path(), &ArchiveOptions::default()).unwrap();
    assert_eq!((b.width(), b.height()), (3, 2));
    let first = super::decode_hdr(&hdr(0, 1).0, HdrOrientation::Header).unwrap();
    assert_eq!((first.width(), first.height()), (2, 3));
    // stream pixel i*3+m lands at (x m, row 1-i) in the btf-extractor reading
    for i in 0..2 {
        for m in 0..3 {
            let lit = first.get(i, m, 0); // literal: column i is scanline i
            assert_eq!(b.get(0, m, 1 - i, 0, 1), lit);
        }
    }
    // UTIA: half-float EXR named tl000_pl000_tv000_pv000.exr
    let img = test_image(2, 2, 3, 8);
    let f = angle_zip(&[(0, 0), (75, 345)], &[(0, 0)], '_', "", |v, _| {
        let mut i = img.clone();
        i.data_mut()[0] = v as f32;
        (half_exr(&i), "exr")
    });
    let b = read_angle_archive(f.path(), &ArchiveOptions::default()).unwrap();
    assert_eq!(b.get(0, 0, 0, 1, 0), 1.0);
    assert_eq!(b.get(2, 1, 1, 0, 0), f16::from_f32(img.get(1, 1, 2)).to_f32());
}

#[test]
fn image_stacks_round_trip_through_their_manifest() {
    let mut b = f16_btf(
        3,
        2,
        3,
        Sampling::rings(1, 30.0),
        Sampling::custom("l", vec![Direction::new(0.0, 0.0), Direction::new(40.0, 10.0)]),
        4,
    );
    b.data_mut()[5] = -0.25;
    let dir = tempfile::tempdir().unwrap();
    let manifest = write_image_stack(dir.path(), &b, StackFormat::Exr).unwrap();
    let back = read_image_stack(&manifest, &ArchiveOptions::default()).unwrap();
    assert_eq!(back.data(), b.data());
    assert_eq!(back.views().directions(), b.views().directions());
    assert_eq!(back.lights().directions(), b.lights().directions());
    let text = std::fs::read_to_string(&manifest).unwrap();
    assert!(text.contains("v006_l001.exr"), "{text}");
    let d = describe(&manifest).unwrap();
    assert!(d.contains("14 images"), "{d}");
    // 16-bit PNG stacks: clamped to [0, 1], quantised to 1/65535
    let dir16 = tempfile::tempdir().unwrap();
    let m16 = write_image_stack(dir16.path(), &b, StackFormat::Png16).unwrap();
    let back16 = read_image_stack(&m16, &ArchiveOptions::default()).unwrap();
    for (a, x) in b.data().iter().zip(back16.data()) {
        assert_eq!(*x, (a.clamp(0.0, 1.0) * 65535.0).round() / 65535.0);
    }
}

#[test]
fn describe_names_the_header_fields() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.btf");
    let mut parts = random_parts(
        16,
        12,
        Sampling::bonn81(),
        Sampling::bonn81(),
        &[(4, Scalar::F16), (2, Scalar::F16), (2, Scalar::F16)],
        1,
    );
    parts.color_model = ColorModel::YlogUdivYVdivY;
    std::fs::write(&p, encode_dfmf(&parts).unwrap()).unwrap();
    let d = describe(&p).unwrap();
    for s in [
        "!DFMF08FC",
        "16 x 12 texels",
        "81 views x 81 lights",
        "3 channels [R G B]",
        "colour model 11",
        "K=4 f16, K=2 f16",
    ] {
        assert!(d.contains(s), "{s} missing in {d}");
    }
    // the file reads back through the path API too
    assert_eq!(read_dfmf(&p).unwrap().ranks(), vec![4, 2, 2]);
    let q = dir.path().join("a.png");
    write_png(&q, &test_image(7, 5, 4, 1), &PngOptions::linear16()).unwrap();
    let d = describe(&q).unwrap();
    assert!(d.contains("7 x 5") && d.contains("4 channel") && d.contains("16-bit"), "{d}");
    let e = dir.path().join("a.exr");
    write_exr(&e, &test_image(3, 2, 3, 1)).unwrap();
    let d = describe(&e).unwrap();
    assert!(d.contains("3 x 2") && d.contains("R F32"), "{d}");
    assert_eq!(read_image(&e, &ReadOptions::default()).unwrap(), test_image(3, 2, 3, 1));
    let r = dir.path().join("a.bdif");
    std::fs::write(
        &r,
        encode_bdif(&f16_btf(2, 2, 3, Sampling::rings(1, 30.0), Sampling::rings(1, 30.0), 1), &BtfMeta::rgb()).unwrap(),
    )
    .unwrap();
    let d = describe(&r).unwrap();
    assert!(d.contains("BDIF") && d.contains("compression 0"), "{d}");
    assert_eq!(read_bdif(&r, 1 << 20).unwrap().0.width(), 2);
}

const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/formats");
/// (view, light) pairs the reference script decodes.
const REF_PAIRS: [(usize, usize); 4] = [(0, 0), (5, 17), (80, 80), (40, 3)];

fn fixture_parts(model: ColorModel) -> DfmfParts {
    let mut p = random_parts(
        16,
        12,
        Sampling::bonn81(),
        Sampling::bonn81(),
        &[(4, Scalar::F16), (3, Scalar::F16), (2, Scalar::F16)],
        21,
    );
    if model == ColorModel::YlogUdivYVdivY {
        // keep Y = exp(d0) near 1 and U/Y, V/Y small, like real data
        for (c, ch) in p.channels.iter_mut().enumerate() {
            if let Factors::F32(sv) = &mut ch.sv {
                sv.iter_mut().for_each(|x| *x *= if c == 0 { 0.5 } else { 0.2 });
            }
        }
    }
    p.color_model = model;
    p
}

/// Writes the DFMF fixtures the reference script reads
/// (`cargo test -p meso-nodes --lib formats::tests::write_fixtures -- --ignored`).
#[test]
#[ignore]
fn write_fixtures() {
    for (name, model) in [("dfmf_rgb", ColorModel::Rgb), ("dfmf_model11", ColorModel::YlogUdivYVdivY)] {
        std::fs::write(format!("{FIXTURES}/{name}.btf"), encode_dfmf(&fixture_parts(model)).unwrap()).unwrap();
    }
}

/// The decoder agrees with an independent numpy implementation of §4.2-4.3
/// (scripts/dfmf_reference.py), whose outputs are stored beside the files.
#[test]
fn dfmf_fixtures_match_the_numpy_reference_decoder() {
    for name in ["dfmf_rgb", "dfmf_model11"] {
        let d = read_dfmf(std::path::Path::new(&format!("{FIXTURES}/{name}.btf"))).unwrap();
        let raw = std::fs::read(format!("{FIXTURES}/{name}.ref.f32")).unwrap();
        let reference: Vec<f32> = raw.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        let n = 16 * 12 * 3;
        assert_eq!(reference.len(), REF_PAIRS.len() * n);
        let mut img = vec![0f32; n];
        let mut worst = 0f32;
        for (i, &(v, l)) in REF_PAIRS.iter().enumerate() {
            d.decode_image(v, l, &mut img);
            for (a, b) in img.iter().zip(&reference[i * n..(i + 1) * n]) {
                worst = worst.max((a - b).abs() / (1.0 + b.abs()));
            }
        }
        // the reference sums in f64, Meso in eight f32 lanes (as btf.hh sums f16 factors in f32)
        assert!(worst < 1e-6, "{name}: relative difference {worst}");
    }
}
