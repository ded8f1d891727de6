//! Integration tests of whole recipes through the library, with the domain's
//! node kinds: the shipped recipes validate, a small end-to-end recipe gives
//! the right answers, is served from cache the second time, and writes the
//! same bytes whatever the thread count.

use meso::engine::{Engine, Registry, RunOptions, Status};
use std::path::{Path, PathBuf};

fn engine() -> Engine {
    let mut reg = Registry::new();
    meso::nodes::register(&mut reg);
    Engine::new(reg)
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn every_shipped_recipe_validates() {
    let e = engine();
    let mut seen = 0;
    for entry in std::fs::read_dir(repo().join("graphs")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|x| x.to_str()) == Some("ron") {
            if let Err(errs) = e.load(&path) {
                panic!("{} does not validate:\n{errs}", path.display());
            }
            seen += 1;
        }
    }
    assert!(seen >= 1, "no recipes found in graphs/");
}

/// A tiny synthetic pipeline: flat Lambertian BTF, global factorization,
/// render, save. The flat Lambertian surface is rank one per channel, so
/// the factorization must be exact up to half-float storage.
const SMALL: &str = r#"
Recipe(
    version: 2,
    nodes: {
        "btf": Synth(
            width: 8, height: 8,
            brdf: Lambertian(albedo: (0.6, 0.4, 0.2)),
            views: Rings(rings: 1, max_theta_deg: 30.0),
            lights: Rings(rings: 2, max_theta_deg: 60.0),
        ),
        "compressed": Factorize(btf: "btf", method: Global(rank: Fixed(2)), seed: 3),
        "render": Render(
            btf: "compressed", width: 16, height: 16, shape: Plane,
            view: (theta_deg: 0.0, phi_deg: 0.0),
            lights: [(direction: (theta_deg: 30.0, phi_deg: 0.0))],
        ),
        "save": SaveImage(image: "render", path: "render.exr"),
        "unused": Render(
            btf: "btf", width: 4, height: 4, shape: Sphere,
            view: (theta_deg: 0.0, phi_deg: 0.0),
            lights: [(direction: (theta_deg: 10.0, phi_deg: 0.0))],
        ),
    },
    outputs: ["save", "compressed.metrics"],
)
"#;

fn run_small(dir: &Path, threads: usize) -> (meso::engine::RunReport, Vec<u8>) {
    let recipe = dir.join("small.ron");
    std::fs::write(&recipe, SMALL).unwrap();
    let e = engine().with_disk_cache(&dir.join("cache"), 1 << 30).unwrap();
    let graph = e.load(&recipe).unwrap();
    let mut opts = RunOptions::new(&dir.join("out"));
    opts.threads = Some(threads);
    let report = e.run(&graph, &opts).unwrap();
    let bytes = std::fs::read(dir.join("out/render.exr")).unwrap();
    (report, bytes)
}

#[test]
fn a_small_pipeline_is_exact_cached_and_thread_count_independent() {
    let a = tempfile::tempdir().unwrap();
    let (first, bytes1) = run_small(a.path(), 1);
    assert!(!first.failed(), "{first:?}");
    assert_eq!(first.status("unused"), Some(Status::LeftOut));
    assert_eq!(first.status("compressed"), Some(Status::Ran));
    let m = first.node("compressed").unwrap().metrics.clone().unwrap();
    // Rank one per channel plus the mean: only half-float rounding remains
    // (relative 2^-11 of values below 0.6).
    assert!(m["rmse"] < 1e-3, "rmse {}", m["rmse"]);
    assert!(m["compression_ratio"] > 1.0);

    // The rendered plane under a 30 degree light reads albedo * cos 30 deg
    // (Synth stores pi f cos(theta_l), so a flat Lambertian reads albedo cos).
    let img = meso::nodes::formats::read_image(&a.path().join("out/render.exr"), &Default::default()).unwrap();
    let expected = [0.6f32, 0.4, 0.2].map(|a| a * 30f32.to_radians().cos());
    for px in img.data().chunks(3) {
        for c in 0..3 {
            assert!((px[c] - expected[c]).abs() < 2e-3, "{px:?} vs {expected:?}");
        }
    }

    let (second, bytes2) = run_small(a.path(), 1);
    assert_eq!(second.with_status(Status::Ran), Vec::<&str>::new(), "{second:?}");
    assert_eq!(bytes1, bytes2);

    let b = tempfile::tempdir().unwrap();
    let (_, bytes_two_threads) = run_small(b.path(), 2);
    assert_eq!(bytes1, bytes_two_threads, "output depends on the thread count");
}

/// `graphs/compare-compression.ron` at a CI-friendly size: 16x16 texels,
/// 19 x 19 directions and fewer decode timings instead of 64x64 and 81 x 81, everything else as shipped.
fn small_compare_compression(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("graphs/compare-compression.ron")).unwrap();
    let small = text
        .replace("width: 64", "width: 16")
        .replace("height: 64", "height: 16")
        .replace("Bonn81", "Rings(rings: 2, max_theta_deg: 75.0)")
        .replace("samples: 20000, images: 4", "samples: 500, images: 1")
        .replace("../examples/data/", &format!("{}/examples/data/", repo().display()));
    assert_ne!(small, text);
    let path = dir.join("compare-compression.ron");
    std::fs::write(&path, small).unwrap();
    path
}

/// The artefacts of compare-compression that hold no timing.
const EXACT_ARTEFACTS: &[&str] = &[
    "compression.csv",
    "compression.json",
    "plastic-rmse-vs-ratio.svg",
    "plastic-rmse-vs-ratio.png",
    "rough-rmse-vs-ratio.svg",
    "rough-rmse-vs-ratio.png",
];

#[test]
fn compare_compression_writes_identical_exact_artefacts_with_one_and_two_threads() {
    let dir = tempfile::tempdir().unwrap();
    let recipe = small_compare_compression(dir.path());
    let e = engine();
    let graph = e.load(&recipe).unwrap_or_else(|errs| panic!("{errs}"));
    let mut outs = Vec::new();
    for threads in [1, 2] {
        let out = dir.path().join(format!("out{threads}"));
        let opts = RunOptions { threads: Some(threads), ..RunOptions::new(&out) };
        // A fresh engine each time: no in-memory cache, every node runs.
        let r = engine().run(&graph, &opts).unwrap();
        assert!(!r.failed(), "{:?}", r.nodes.iter().filter_map(|n| n.error.as_ref()).collect::<Vec<_>>());
        assert_eq!(r.with_status(Status::Cached), Vec::<&str>::new());
        outs.push(out);
    }
    for f in EXACT_ARTEFACTS {
        let a = std::fs::read(outs[0].join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        let b = std::fs::read(outs[1].join(f)).unwrap();
        assert!(a == b, "{f} differs between 1 and 2 threads");
    }
    // The table has every sweep point: 2 materials x (6 global + 4 spatial + 4 angular + 3 both + 4 tensor).
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(outs[0].join("compression.json")).unwrap()).unwrap();
    let rows = json.as_array().unwrap();
    assert_eq!(rows.len(), 2 * 21);
    assert!(rows.iter().all(|r| r["metrics"].get("fit_seconds").is_none()), "timings stay out of the exact table");
    // Global SVD error falls with rank on both materials (Eckart-Young).
    for material in ["plastic", "rough"] {
        let rmse: Vec<f64> = rows
            .iter()
            .filter(|r| r["labels"]["sweep"] == "global" && r["labels"]["material"] == material)
            .map(|r| r["metrics"]["rmse"].as_f64().unwrap())
            .collect();
        assert_eq!(rmse.len(), 6);
        assert!(rmse.windows(2).all(|w| w[1] < w[0]), "{material}: {rmse:?}");
    }
}

/// `graphs/align-compression.ron` at 8 x 8 texels and 37 x 37 directions,
/// plus the reparameterization round trip without compression.
#[test]
fn align_compression_maps_back_to_the_measured_directions_identically_on_one_and_two_threads() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(repo().join("graphs/align-compression.ron")).unwrap();
    let small = text
        .replace("width: 16", "width: 8")
        .replace("height: 16", "height: 8")
        .replace("Bonn81", "Rings(rings: 3, max_theta_deg: 75.0)")
        .replace("samples: 20000, images: 4", "samples: 500, images: 1")
        .replace("../examples/data/", &format!("{}/examples/data/", repo().display()))
        .replace(
            r#""report": Report("#,
            r#""trip": Unalign(btf: "align.aligned", frames: "align.frames", reference: "plastic.btf"),
        "report": Report("#,
        )
        .replace(r#"outputs: ["report"]"#, r#"outputs: ["report", "trip.metrics"]"#);
    let recipe = dir.path().join("align-compression.ron");
    std::fs::write(&recipe, small).unwrap();
    let graph = engine().load(&recipe).unwrap_or_else(|errs| panic!("{errs}"));
    let mut tables = Vec::new();
    for threads in [1, 2] {
        let out = dir.path().join(format!("out{threads}"));
        let r = engine().run(&graph, &RunOptions { threads: Some(threads), ..RunOptions::new(&out) }).unwrap();
        assert!(!r.failed(), "{:?}", r.nodes.iter().filter_map(|n| n.error.as_ref()).collect::<Vec<_>>());
        let m = |node: &str, k: &str| r.node(node).unwrap().metrics.as_ref().unwrap()[k];
        let trip = m("trip", "rms_error");
        let rank1 = m("measured/fit[rank=1]", "rms_error");
        for rank in [1, 2, 4, 8] {
            let (fit, back) = (format!("fitted/fit[rank={rank}]"), format!("fitted/back[rank={rank}]"));
            let (refined, svd) = (m(&fit, "rms_error"), m(&fit, "rms_error_svd"));
            assert_eq!(refined, m(&back, "rms_error"), "Unalign decodes what FactorizeAligned measured");
            assert!(refined <= svd * 1.001, "rank {rank}: refined {refined} against the SVD's {svd}");
            eprintln!(
                "rank {rank}: measured {}, aligned SVD {svd}, fitted {refined}",
                m(&format!("measured/fit[rank={rank}]"), "rms_error")
            );
        }
        for (rank, measured) in [(2, 1), (4, 2), (8, 4)] {
            let point = format!("[rank={rank},measured={measured}]");
            let (fit, back) = (format!("hybrid/fit{point}"), format!("hybrid/back{point}"));
            let (refined, svd) = (m(&fit, "rms_error"), m(&fit, "rms_error_svd"));
            assert_eq!(refined, m(&back, "rms_error"), "Unalign with the base decodes what FactorizeAligned measured");
            assert!(refined <= svd * 1.001, "hybrid rank {rank}: refined {refined} against the SVD's {svd}");
            // Issue 5's gain at equal rank (measured 62/45/26% lower at ranks 2/4/8 here).
            let before = m(&format!("measured/fit[rank={rank}]"), "rms_error");
            assert!(refined < 0.8 * before, "hybrid rank {rank}: {refined} against {before} before alignment");
            eprintln!("rank {rank}: {measured} components in the measured frame: {refined}");
        }
        eprintln!("round trip {trip}, rank 1 before alignment {rank1}");
        assert!(trip < 0.2 * rank1, "round trip {trip} against rank-1 error {rank1}");
        tables.push(std::fs::read(out.join("align-compression.csv")).unwrap());
    }
    assert!(tables[0] == tables[1], "the exact table differs between 1 and 2 threads");
    let csv = String::from_utf8(tables.pop().unwrap()).unwrap();
    assert_eq!(csv.lines().filter(|l| l.starts_with("aligned/back")).count(), 4, "{csv}");
    assert_eq!(csv.lines().filter(|l| l.starts_with("fitted/back")).count(), 4, "{csv}");
}
