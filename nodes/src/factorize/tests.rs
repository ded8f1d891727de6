#![allow(clippy::needless_range_loop)]
use super::*;
use crate::decorrelate::{decorrelate, ColourModel};
use crate::linalg::{singular_values, thin_svd};
use crate::{BtfSource, Sampling};
use meso_engine::Data;

/// A W x H BTF over rings(1) x rings(2) (7 x 19 directions) whose channels are
/// smooth low-rank structure plus a little noise: a decaying spectrum.
pub(crate) fn synthetic(w: usize, h: usize, ch: usize, seed: u64) -> Btf {
    let mut b = Btf::zeros(w, h, ch, Sampling::rings(1, 40.0), Sampling::rings(2, 60.0), 1 << 28).unwrap();
    let mut r = Rng::new(seed);
    let m = b.angular();
    let comps = 12;
    let spatial: Vec<f64> = (0..w * h * comps).map(|_| r.normal()).collect();
    let angular: Vec<f64> = (0..m * comps).map(|_| r.normal()).collect();
    for c in 0..ch {
        let gain = [1.0, 0.6, 0.3, 0.8][c % 4];
        for j in 0..w * h {
            let refl = b.reflectance_mut(c, j);
            for (q, x) in refl.iter_mut().enumerate() {
                let mut v = 2.0;
                for t in 0..comps {
                    v += 0.6f64.powi(t as i32) * spatial[j * comps + t] * angular[q * comps + t];
                }
                *x = (gain * v + 0.01 * r.normal()) as f32;
            }
        }
    }
    b
}

fn global(rank: usize) -> FactorizeParams {
    FactorizeParams { method: Method::Global { rank: Rank::Fixed(rank) }, solver: Solver::Auto, seed: 3 }
}

fn centred_f64(b: &Btf, c: usize) -> (faer::Mat<f64>, Vec<f64>) {
    let (n, m) = (b.texels(), b.angular());
    let a = b.channel(c);
    let mean: Vec<f64> = (0..m).map(|r| (0..n).map(|j| a[j * m + r] as f64).sum::<f64>() / n as f64).collect();
    (faer::Mat::from_fn(n, m, |j, r| a[j * m + r] as f64 - mean[r]), mean)
}

/// Dissertation RMSE and plain RMS error of the exact rank-k truncation (f64).
fn optimal_errors(b: &Btf, k: usize) -> (f64, f64) {
    let (n, m, ch) = (b.texels(), b.angular(), b.channels());
    let (mut per, mut total) = (0.0, 0.0);
    for c in 0..ch {
        let (a, _) = centred_f64(b, c);
        let (u, s, v) = thin_svd(a.as_ref()).unwrap();
        for j in 0..n {
            let mut row = 0.0;
            for r in 0..m {
                let rec: f64 = (0..k.min(s.len())).map(|t| u[(j, t)] * s[t] * v[(r, t)]).sum();
                row += (a[(j, r)] - rec).powi(2);
            }
            per += (row / m as f64).sqrt();
            total += row;
        }
    }
    (per / (n * ch) as f64, (total / (n * m * ch) as f64).sqrt())
}

#[test]
fn global_error_is_within_one_percent_of_eckart_young() {
    let b = synthetic(16, 12, 1, 1);
    let t = ColourTransform::identity(1);
    for k in [2, 5, 9] {
        for solver in
            [Solver::Exact, Solver::Randomized { oversample: 10, power_iters: 3 }, Solver::EmPca { iterations: 25 }]
        {
            let p = FactorizeParams { solver, ..global(k) };
            let f = factorize_btf(&b, &t, &p).unwrap();
            let (e, rms) = rmse(&b, &f);
            // Eckart-Young: root-sum-square of the discarded singular values.
            let s = singular_values(&centred(&RowMat::from_data(192, 133, b.channel(0).to_vec())).0).unwrap();
            let ey = (s[k..].iter().map(|x| x * x).sum::<f64>() / (192.0 * 133.0)).sqrt();
            let (opt_e, opt_rms) = optimal_errors(&b, k);
            assert!((opt_rms - ey).abs() < 1e-4 * ey, "reference disagrees: {opt_rms} vs {ey}");
            assert!(rms <= ey * 1.01, "k={k} {solver:?}: rms {rms} vs optimal {ey}");
            assert!(e <= opt_e * 1.01, "k={k} {solver:?}: rmse {e} vs optimal {opt_e}");
            assert_eq!(f.ranks(), vec![k + 1]);
        }
    }
}

#[test]
fn budget_ranks_follow_the_largest_singular_values() {
    let b = synthetic(16, 12, 3, 2);
    let d = decorrelate(&b, ColourModel::Pca).unwrap();
    let (n, m) = (b.texels(), b.angular());
    let cost = component_bytes(n, m);
    let fixed = 3 * cost + 56;
    let budget = fixed + 10 * cost + cost / 2;
    let ranks = budget_ranks(&d.btf, budget, Solver::Exact, 0).unwrap();
    assert_eq!(ranks.iter().sum::<usize>(), 10);
    // independent check: the 10 largest of all channels' singular values
    let mut all: Vec<(f64, usize)> = vec![];
    for c in 0..3 {
        let (a, _) = centred_f64(&d.btf, c);
        all.extend(thin_svd(a.as_ref()).unwrap().1.into_iter().map(|s| (s, c)));
    }
    all.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut expect = vec![0; 3];
    all.iter().take(10).for_each(|&(_, c)| expect[c] += 1);
    assert_eq!(ranks, expect);
    assert!(ranks[0] > ranks[2], "PCA puts most energy in channel 0: {ranks:?}");
    let p = FactorizeParams { method: Method::Global { rank: Rank::Budget { bytes: budget } }, ..global(0) };
    let f = factorize(&d, &p).unwrap();
    assert!(f.stored_bytes() <= budget, "{} > {budget}", f.stored_bytes());
    assert!(matches!(budget_ranks(&d.btf, 10, Solver::Exact, 0), Err(FactorizeError::BudgetTooSmall { .. })));
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let b = synthetic(16, 12, 3, 4);
    let d = decorrelate(&b, ColourModel::Pca).unwrap();
    let methods = [
        FactorizeParams { solver: Solver::Randomized { oversample: 4, power_iters: 2 }, ..global(6) },
        FactorizeParams {
            method: Method::Blocks {
                rows: Partition::KMeans { clusters: 3, iterations: 5 },
                cols: Partition::Regular { count: 2 },
                rank: 3,
            },
            solver: Solver::Auto,
            seed: 9,
        },
        FactorizeParams {
            method: Method::Blocks {
                rows: Partition::LocalPca { clusters: 3, iterations: 3 },
                cols: Partition::KMeans { clusters: 2, iterations: 5 },
                rank: 2,
            },
            solver: Solver::Auto,
            seed: 9,
        },
    ];
    for p in &methods {
        let run = |t: usize| {
            rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap().install(|| {
                let f = factorize(&d, p).unwrap();
                let mut img = vec![0f32; b.texels() * 3];
                f.decode_image(3, 11, &mut img);
                (f, img, rmse(&b, &factorize(&d, p).unwrap()))
            })
        };
        let (f1, i1, e1) = run(1);
        let (f2, i2, e2) = run(2);
        assert!(f1 == f2, "{p:?}");
        assert_eq!(i1, i2);
        assert_eq!(e1.0.to_bits(), e2.0.to_bits());
    }
}

#[test]
fn decode_paths_agree_and_encoding_round_trips() {
    let b = synthetic(8, 6, 3, 5);
    let d = decorrelate(&b, ColourModel::LogLumaChroma).unwrap();
    let p = FactorizeParams {
        method: Method::Blocks {
            rows: Partition::Regular { count: 3 },
            cols: Partition::KMeans { clusters: 2, iterations: 4 },
            rank: 4,
        },
        solver: Solver::Exact,
        seed: 1,
    };
    let f = factorize(&d, &p).unwrap();
    let mut img = vec![0f32; 48 * 3];
    f.decode_image(2, 5, &mut img);
    let mut px = [0f32; 3];
    let mut refl = vec![0f32; 3 * b.angular()];
    for y in 0..6 {
        for x in 0..8 {
            f.decode(2, 5, x, y, &mut px);
            f.decode_reflectance(y * 8 + x, &mut refl);
            for c in 0..3 {
                let i = img[(y * 8 + x) * 3 + c];
                assert!((px[c] - i).abs() <= 1e-5 * (1.0 + i.abs()), "{x},{y},{c}: {} vs {i}", px[c]);
                assert!((refl[c * b.angular() + 2 * 19 + 5] - i).abs() <= 1e-5 * (1.0 + i.abs()));
            }
        }
    }
    let mut bytes = vec![];
    f.encode(&mut bytes);
    let back = Factorized::decode_value(&bytes).unwrap();
    let back = back.as_any().downcast_ref::<Factorized>().unwrap();
    assert!(back == &f);
    for cut in [0, 10, bytes.len() / 2, bytes.len() - 1] {
        assert!(Factorized::decode_value(&bytes[..cut]).is_err());
    }
    let mut bad = bytes.clone();
    bad.push(0);
    assert!(Factorized::decode_value(&bad).is_err());
}

#[test]
fn dfmf_factors_reproduce_the_decorrelated_samples() {
    let b = synthetic(8, 6, 3, 6);
    let d = decorrelate(&b, ColourModel::Pca).unwrap();
    let f = factorize(&d, &global(4)).unwrap();
    let chans = f.dfmf_factors().unwrap();
    let m = b.angular();
    for (c, (u, sv, k)) in chans.iter().enumerate() {
        assert_eq!(u.len(), m * k);
        assert_eq!(sv.len(), 48 * k);
        for j in [0, 17, 47] {
            for r in [0, 40, m - 1] {
                let dfmf: f32 = (0..*k).map(|t| u[r * k + t] * sv[j * k + t]).sum();
                let Repr::Blocks(cb) = &f.repr else { unreachable!() };
                let own = cb[c].blocks[0]
                    .scale
                    .iter()
                    .enumerate()
                    .map(|(t, s)| s * cb[c].blocks[0].spatial[j * k + t] * cb[c].blocks[0].angular[r * k + t])
                    .sum::<f32>();
                assert!((dfmf - own).abs() < 1e-5 * (1.0 + own.abs()));
            }
        }
    }
    let blocks = FactorizeParams {
        method: Method::Blocks { rows: Partition::Regular { count: 2 }, cols: Partition::Whole, rank: 2 },
        ..global(0)
    };
    assert!(factorize(&d, &blocks).unwrap().dfmf_factors().is_none());
}

#[test]
fn regular_blocks_reach_the_per_block_optimum() {
    // independent reference: exact per-block truncated SVD of the centred block, in f64
    let b = synthetic(16, 12, 1, 7);
    let t = ColourTransform::identity(1);
    let (n, m, rb) = (192, 133, 3);
    let p = FactorizeParams {
        method: Method::Blocks {
            rows: Partition::Regular { count: 4 },
            cols: Partition::Regular { count: 3 },
            rank: rb,
        },
        solver: Solver::Exact,
        seed: 0,
    };
    let f = factorize_btf(&b, &t, &p).unwrap();
    let (_, rms) = rmse(&b, &f);
    let a = b.channel(0);
    let mut total = 0.0;
    for bi in 0..4 {
        let rows: Vec<usize> = (0..n).filter(|j| j * 4 / n == bi).collect();
        for bj in 0..3 {
            let cols: Vec<usize> = (0..m).filter(|r| r * 3 / m == bj).collect();
            let mean: Vec<f64> = cols
                .iter()
                .map(|&r| rows.iter().map(|&j| a[j * m + r] as f64).sum::<f64>() / rows.len() as f64)
                .collect();
            let sub = faer::Mat::from_fn(rows.len(), cols.len(), |i, q| a[rows[i] * m + cols[q]] as f64 - mean[q]);
            let s = thin_svd(sub.as_ref()).unwrap().1;
            total += s[rb..].iter().map(|x| x * x).sum::<f64>();
        }
    }
    let opt = (total / (n * m) as f64).sqrt();
    assert!(rms <= opt * 1.02 && rms >= opt * 0.98, "blocks rms {rms} vs per-block optimum {opt}");
}

#[test]
fn adaptive_partitions_beat_regular_ones_on_mixed_materials() {
    // two materials interleaved texel by texel: k-means and local PCA find them, regular bands cannot
    let mut b = Btf::zeros(16, 8, 1, Sampling::rings(1, 40.0), Sampling::rings(2, 60.0), 1 << 24).unwrap();
    let mut r = Rng::new(3);
    let m = b.angular();
    let basis: Vec<Vec<f64>> = (0..4).map(|_| (0..m).map(|_| r.normal()).collect()).collect();
    for j in 0..128 {
        let mat = (j * 7 % 5) % 2;
        let (a0, a1) = (r.normal(), r.normal());
        for q in 0..m {
            let v = 5.0 * mat as f64 + a0 * basis[2 * mat][q] + a1 * basis[2 * mat + 1][q];
            b.reflectance_mut(0, j)[q] = v as f32;
        }
    }
    let t = ColourTransform::identity(1);
    let err = |rows: Partition| {
        let p = FactorizeParams {
            method: Method::Blocks { rows, cols: Partition::Whole, rank: 2 },
            solver: Solver::Exact,
            seed: 4,
        };
        rmse(&b, &factorize_btf(&b, &t, &p).unwrap()).1
    };
    let regular = err(Partition::Regular { count: 2 });
    let km = err(Partition::KMeans { clusters: 2, iterations: 10 });
    let lp = err(Partition::LocalPca { clusters: 2, iterations: 5 });
    let scale = 5.0 * 1e-3;
    assert!(km < scale && lp < scale, "kmeans {km}, local PCA {lp} should be at half-float level");
    assert!(regular > 0.1, "regular {regular}");
}

#[test]
fn stiff_inputs_never_panic_or_give_nan() {
    let t1 = ColourTransform::identity(1);
    let small = |w, h| Btf::zeros(w, h, 1, Sampling::rings(1, 40.0), Sampling::rings(1, 60.0), 1 << 24).unwrap();
    let cases: Vec<(&str, Btf)> = vec![
        ("zero", small(4, 4)),
        ("constant", {
            let mut b = small(4, 4);
            b.data_mut().iter_mut().for_each(|x| *x = 0.37);
            b
        }),
        ("single texel", {
            let mut b = small(1, 1);
            b.data_mut().iter_mut().enumerate().for_each(|(i, x)| *x = i as f32 * 0.1);
            b
        }),
        ("hdr", {
            let mut b = small(5, 3);
            let mut r = Rng::new(1);
            b.data_mut().iter_mut().for_each(|x| *x = 10f64.powf(-6.0 + 12.0 * r.f64()) as f32);
            b
        }),
        ("exact rank 2", {
            let mut b = small(6, 5);
            for j in 0..30 {
                for q in 0..49 {
                    b.reflectance_mut(0, j)[q] =
                        (j as f32 + 1.0) * (q as f32 * 0.1).sin() + (q as f32) * 0.01 * (j % 3) as f32;
                }
            }
            b
        }),
    ];
    let all_methods = [
        global(3),
        global(1000),
        FactorizeParams { solver: Solver::Randomized { oversample: 3, power_iters: 1 }, ..global(4) },
        FactorizeParams { solver: Solver::EmPca { iterations: 5 }, ..global(4) },
        FactorizeParams {
            method: Method::Blocks {
                rows: Partition::KMeans { clusters: 40, iterations: 5 },
                cols: Partition::LocalPca { clusters: 3, iterations: 3 },
                rank: 2,
            },
            ..global(0)
        },
        FactorizeParams {
            method: Method::Blocks {
                rows: Partition::Regular { count: 100 },
                cols: Partition::Regular { count: 7 },
                rank: 50,
            },
            ..global(0)
        },
    ];
    for (name, b) in &cases {
        let scale = b.data().iter().fold(0f32, |a, x| a.max(x.abs())) as f64;
        for p in &all_methods {
            let f = factorize_btf(b, &t1, p).unwrap_or_else(|e| panic!("{name} {p:?}: {e}"));
            let (e, rms) = rmse(b, &f);
            assert!(e.is_finite() && rms.is_finite(), "{name} {p:?}");
            let mut img = vec![0f32; b.texels()];
            f.decode_image(1, 2, &mut img);
            assert!(img.iter().all(|x| x.is_finite()), "{name} {p:?}");
            // every case but the random HDR one is at most rank 2 after centring:
            // all methods reconstruct it to half-float precision
            let exact = *name != "hdr" || matches!(p.method, Method::Global { rank: Rank::Fixed(1000) });
            if exact {
                assert!(rms <= 2e-3 * scale.max(1e-30), "{name} {p:?}: rms {rms} vs scale {scale}");
            }
        }
    }
}

#[test]
fn near_duplicate_singular_values_still_reach_the_optimum() {
    let mut b = Btf::zeros(12, 10, 1, Sampling::rings(1, 40.0), Sampling::rings(2, 60.0), 1 << 24).unwrap();
    let sv = [10.0, 10.0 * (1.0 - 1e-7), 10.0 * (1.0 - 2e-7), 3.0, 1.0];
    let a = crate::linalg::tests::with_spectrum(120, 133, &sv, 8);
    b.channel_mut(0).copy_from_slice(&a.data);
    let f = factorize_btf(
        &b,
        &ColourTransform::identity(1),
        &FactorizeParams { solver: Solver::Randomized { oversample: 5, power_iters: 2 }, ..global(2) },
    )
    .unwrap();
    let (_, rms) = rmse(&b, &f);
    let s = singular_values(&centred(&RowMat::from_data(120, 133, a.data.clone())).0).unwrap();
    let ey = (s[2..].iter().map(|x| x * x).sum::<f64>() / (120.0 * 133.0)).sqrt();
    assert!(rms <= ey * 1.01, "{rms} vs {ey}");
}

#[test]
fn non_finite_input_is_refused_with_its_location() {
    let mut b = synthetic(4, 3, 1, 9);
    b.set(0, 2, 1, 3, 4, f32::NAN);
    let e = factorize_btf(&b, &ColourTransform::identity(1), &global(2)).unwrap_err();
    assert_eq!(e, FactorizeError::Btf(BtfError::NonFinite { channel: 0, x: 2, y: 1, view: 3, light: 4 }));
    assert!(e.to_string().contains("texel (2, 1)"), "{e}");
}

/// The fixed matrix of scripts/compress/make_reference.py as a 12 x 8 texel,
/// 6 x 10 direction, one-channel BTF, and its "name value" reference errors.
fn reference_case() -> (Btf, std::collections::BTreeMap<String, f64>) {
    let bytes = include_bytes!("../../tests/data/compress/matrix.f32");
    let data: Vec<f32> = bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let dirs =
        |k: usize| Sampling::custom("ref", (0..k).map(|i| crate::Direction::new(10.0 * i as f64, 0.0)).collect());
    let b = Btf::from_data(12, 8, 1, dirs(6), dirs(10), data).unwrap();
    let text = include_str!("../../tests/data/compress/reference.txt");
    let refs = text
        .lines()
        .filter_map(|l| l.split_once(' '))
        .map(|(k, v)| (k.to_string(), v.trim().parse::<f64>().unwrap()))
        .collect();
    (b, refs)
}

#[test]
fn block_and_tensor_methods_match_numpy_sklearn_and_tensorly_within_two_percent() {
    let (b, refs) = reference_case();
    let t = ColourTransform::identity(1);
    let cases: Vec<(&str, Method)> = vec![
        ("global_r3", Method::Global { rank: Rank::Fixed(3) }),
        ("global_r6", Method::Global { rank: Rank::Fixed(6) }),
        (
            "regular_4x2_rb3",
            Method::Blocks { rows: Partition::Regular { count: 4 }, cols: Partition::Regular { count: 2 }, rank: 3 },
        ),
        (
            "kmeans3_rb2",
            Method::Blocks { rows: Partition::KMeans { clusters: 3, iterations: 20 }, cols: Partition::Whole, rank: 2 },
        ),
        (
            "localpca3_rb1",
            Method::Blocks {
                rows: Partition::LocalPca { clusters: 3, iterations: 10 },
                cols: Partition::Whole,
                rank: 1,
            },
        ),
        ("tucker3_8_3_4", Method::Tucker { arrangement: Arrangement::Texels, ranks: vec![8, 3, 4], iterations: 100 }),
        ("tucker3_12_4_4", Method::Tucker { arrangement: Arrangement::Texels, ranks: vec![12, 4, 4], iterations: 100 }),
        (
            "tucker4_6_6_3_4",
            Method::Tucker { arrangement: Arrangement::Image, ranks: vec![6, 6, 3, 4], iterations: 100 },
        ),
    ];
    for (name, method) in cases {
        let f = factorize_btf(&b, &t, &FactorizeParams { method, solver: Solver::Auto, seed: 1 }).unwrap();
        let (_, rms) = rmse(&b, &f);
        let r = refs[name];
        assert!((rms - r).abs() <= 0.02 * r, "{name}: ours {rms}, reference {r}");
    }
}

#[test]
fn evaluate_reports_consistent_figures() {
    let b = synthetic(8, 6, 3, 13);
    let d = decorrelate(&b, ColourModel::Pca).unwrap();
    let f = factorize(&d, &global(3)).unwrap();
    let m = evaluate(&b, &f, 0.5, &EvalOptions { samples: 100, images: 2, seed: 1 });
    let (e, rms) = rmse(&b, &f);
    assert_eq!(m.get("rmse"), Some(e));
    assert_eq!(m.get("rms_error"), Some(rms));
    let raw = (b.texels() * b.angular() * 3 * 2) as f64;
    assert_eq!(m.get("raw_half_bytes"), Some(raw));
    // 3 channels x (3 + mean) components x ((48 + 133) halves + f32 scale) + colour transform
    let stored = (3 * 4 * ((48 + 133) * 2 + 4) + 56) as f64;
    assert_eq!(m.get("stored_bytes"), Some(stored));
    assert!((m.get("compression_ratio").unwrap() - raw / stored).abs() < 1e-12);
    let peak = b.data().iter().fold(0f32, |a, x| a.max(x.abs())) as f64;
    assert!((m.get("psnr_db").unwrap() - 20.0 * (peak / rms).log10()).abs() < 1e-9);
    for k in ["decode_ns_per_element", "decode_ns_per_image", "decode_ns_per_image_batched", "fit_seconds"] {
        assert!(m.get(k).unwrap() > 0.0, "{k}");
    }
    // the dissertation RMSE averages per-texel RMS values, so it is at most the plain RMS (Jensen)
    assert!(e <= rms * (1.0 + 1e-12));
}
