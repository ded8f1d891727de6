//! Tests that run one recipe on one BTF held every way a user can hold it
//! (dense from an image stack, factorized from a DFMF file, file-backed from
//! a BDIF file, and file-backed under a budget that forces streaming), on 1
//! and 2 threads, with a cold and then a warm cache, and name the strategy
//! whose metrics or output files differ from the dense, 1-thread, cold run.
//!
//! The material is a DFMF whose factors are small dyadic fractions, so its
//! decode is exact in f32 and in f16: the three files hold exactly the same
//! samples and any difference comes from the path a node took.

use crate::formats::{
    encode_bdif, encode_dfmf, read_dfmf, read_image, write_exr, write_image_stack, BdifFile, BtfMeta, DfmfChannel,
    DfmfParts, Factors, ReadOptions, Scalar, StackFormat,
};
use crate::{Btf, BtfSource, Image, Sampling};
use meso_engine::{Engine, Metrics, Registry, RunOptions, Status};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Components per channel of the test material.
const K: usize = 3;

/// An exactly representable low-rank material, `w x h` texels, rings samplings.
pub(crate) fn material(w: usize, h: usize) -> (DfmfParts, Btf) {
    let (views, lights) = (Sampling::rings(1, 40.0), Sampling::rings(2, 60.0));
    let m = views.len() * lights.len();
    let channels = (0..3)
        .map(|c| {
            let u = (0..m * K).map(|i| ((i * 7 + c * 3) % 16) as f32 / 16.0).collect();
            let sv = (0..w * h * K)
                .map(|i| {
                    let (j, t) = (i / K, i % K);
                    let (x, y) = (j % w, j / w);
                    // a smooth bump plus texture, so frames and heights vary
                    let bump = ((x as i64 - w as i64 / 2).abs() + (y as i64 - h as i64 / 2).abs()) as usize;
                    ((bump * (t + 1) + j * (t + 2) * 5 + c) % 15 + 1) as f32 / 16.0
                })
                .collect();
            DfmfChannel { scalar: Scalar::F32, k: K, singular: vec![0.0; K], u: Factors::F32(u), sv: Factors::F32(sv) }
        })
        .collect();
    let parts = DfmfParts::new(w, h, views, lights, channels);
    let d = crate::formats::Dfmf::from_parts(parts.clone()).unwrap();
    let dense = crate::btf::densify(&d, 1 << 30).unwrap();
    (parts, dense)
}

/// How the recipe's `src` node holds the material.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Held {
    Dense,
    Factorized,
    File,
    /// File-backed under a budget of a third of the dense size.
    FileSmallBudget,
}

impl Held {
    fn loader(self) -> &'static str {
        match self {
            Held::Dense => r#"LoadBtf(path: "stack/manifest.ron")"#,
            Held::Factorized => r#"LoadDfmf(path: "f.btf")"#,
            Held::File | Held::FileSmallBudget => r#"LoadBtf(path: "d.btf")"#,
        }
    }
}

/// The material files in `dir`: `d.btf` (BDIF), `f.btf` (DFMF), `stack/`
/// (EXR images), `frontal.exr` (the image of view 0, light 0) and
/// `target.exr` (it mirrored, an edit for analogies).
pub(crate) fn write_material(dir: &Path, w: usize, h: usize) -> Btf {
    let (parts, dense) = material(w, h);
    std::fs::write(dir.join("d.btf"), encode_bdif(&dense, &BtfMeta::rgb()).unwrap()).unwrap();
    std::fs::write(dir.join("f.btf"), encode_dfmf(&parts).unwrap()).unwrap();
    write_image_stack(&dir.join("stack"), &dense, StackFormat::Exr).unwrap();
    let front = dense.image(0, 0);
    write_exr(&dir.join("frontal.exr"), &front).unwrap();
    let mut target = Image::zeros(w, h, 3);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                target.set(x, y, c, front.get(w - 1 - x, y, c));
            }
        }
    }
    write_exr(&dir.join("target.exr"), &target).unwrap();
    dense
}

/// What one run produced: per node its status, exact metrics (timings and
/// `path` left out) or error, and the decoded output files.
#[derive(Debug)]
pub(crate) struct Outcome {
    pub status: BTreeMap<String, Status>,
    pub metrics: BTreeMap<String, BTreeMap<String, f64>>,
    pub errors: BTreeMap<String, String>,
    pub files: BTreeMap<String, Vec<f32>>,
    /// Every metric as reported.
    pub raw: BTreeMap<String, BTreeMap<String, f64>>,
}

fn registry() -> Registry {
    let mut reg = Registry::new();
    crate::register(&mut reg);
    reg
}

/// Output files as values: BTFs densified through their reader, images.
fn decode_file(path: &Path) -> Vec<f32> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("btf") => {
            let b: Box<dyn BtfSource> = match read_dfmf(path) {
                Ok(d) => Box::new(d),
                Err(_) => Box::new(BdifFile::open(path).unwrap()),
            };
            crate::btf::densify(b.as_ref(), 1 << 30).unwrap().into_data()
        }
        _ => read_image(path, &ReadOptions::default()).unwrap().data().to_vec(),
    }
}

/// Runs `body` (recipe nodes reading the material as `"src"`) once.
pub(crate) fn run_once(dir: &Path, body: &str, held: Held, threads: usize, cache: &Path, tag: &str) -> Outcome {
    let text = format!("Recipe(version: 2, nodes: {{ \"src\": {}, {body} }}, outputs: [\"src\"])", held.loader());
    let engine = Engine::new(registry()).with_disk_cache(cache, 1 << 32).unwrap();
    let path = dir.join(format!("{tag}.ron"));
    std::fs::write(&path, &text).unwrap();
    let g = engine.load(&path).unwrap_or_else(|e| panic!("{e}\n{text}"));
    // cold and warm runs share the output directory (a warm run finds the files in place)
    let out = dir.join(format!("out-{}", tag.rsplit_once('-').map_or(tag, |t| t.0)));
    let mut opts = RunOptions::new(&out);
    opts.threads = Some(threads);
    opts.targets = g.nodes.iter().map(|n| n.name.clone()).collect();
    if held == Held::FileSmallBudget {
        // the f32 dense copy is about twice the f16 file: the budget holds half of it
        opts.memory_budget = std::fs::metadata(dir.join("d.btf")).unwrap().len();
    }
    let r = engine.run(&g, &opts).unwrap();
    let mut o = Outcome {
        status: BTreeMap::new(),
        metrics: BTreeMap::new(),
        errors: BTreeMap::new(),
        files: BTreeMap::new(),
        raw: BTreeMap::new(),
    };
    for n in &r.nodes {
        o.status.insert(n.name.clone(), n.status);
        if let Some(e) = &n.error {
            o.errors.insert(n.name.clone(), e.clone());
        }
        if let Some(m) = &n.metrics {
            o.raw.insert(n.name.clone(), m.clone());
            // what a representation is free to differ in: the path taken, the container written
            let exact =
                m.iter().filter(|(k, _)| !Metrics::is_timing(k) && !["path", "bytes", "dfmf"].contains(&k.as_str()));
            o.metrics.insert(n.name.clone(), exact.map(|(k, v)| (k.clone(), *v)).collect());
        }
    }
    if let Ok(entries) = std::fs::read_dir(&out) {
        let mut files: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
        files.sort();
        for f in files {
            o.files.insert(f.file_name().unwrap().to_string_lossy().into_owned(), decode_file(&f));
        }
    }
    o
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * (a.abs().max(b.abs()) + 1e-6) || (a.is_nan() && b.is_nan()) || a == b
}

/// The first difference of `o` from `reference`, as a sentence.
fn difference(reference: &Outcome, o: &Outcome, rel: f64) -> Option<String> {
    if o.errors != reference.errors {
        return Some(format!("errors {:?}, reference {:?}", o.errors, reference.errors));
    }
    for (node, m) in &reference.metrics {
        for (k, v) in m {
            match o.metrics.get(node).and_then(|x| x.get(k)) {
                Some(w) if close(*v, *w, rel) => {}
                got => return Some(format!("node `{node}` metric `{k}` = {got:?}, reference {v}")),
            }
        }
    }
    for (f, v) in &reference.files {
        let Some(w) = o.files.get(f) else { return Some(format!("file `{f}` missing")) };
        if v.len() != w.len() {
            return Some(format!("file `{f}` has {} values, reference {}", w.len(), v.len()));
        }
        let peak = v.iter().fold(0f32, |a, x| a.max(x.abs())) as f64;
        if let Some((i, (a, b))) =
            v.iter().zip(w).enumerate().find(|(_, (a, b))| (**a as f64 - **b as f64).abs() > rel * (peak + 1e-6))
        {
            return Some(format!("file `{f}` value {i} = {b}, reference {a}"));
        }
    }
    None
}

/// Runs `body` on every strategy in `helds` x {1, 2 threads} x {cold, warm
/// cache} and returns the name of each strategy that differs from the first
/// (dense, 1 thread, cold) by more than `rel` (relative to the metric, or
/// to a file's peak), with what differed. A warm run that ran a node instead
/// of serving it from the cache is a difference too.
pub(crate) fn differing_strategies(w: usize, h: usize, body: &str, helds: &[Held], rel: f64) -> Vec<String> {
    let dir = tempfile::tempdir().unwrap();
    write_material(dir.path(), w, h);
    let mut reference: Option<Outcome> = None;
    let mut out = Vec::new();
    for &held in helds {
        for threads in [1, 2] {
            let cache = dir.path().join(format!("cache-{held:?}-{threads}"));
            for warm in [false, true] {
                let tag = format!("{held:?}-{threads}-{}", if warm { "warm" } else { "cold" });
                let o = run_once(dir.path(), body, held, threads, &cache, &tag);
                if warm {
                    if let Some((n, s)) = o.status.iter().find(|(_, s)| **s == Status::Ran) {
                        out.push(format!("{tag}: node `{n}` {s:?} instead of coming from the cache"));
                    }
                }
                match &reference {
                    None => reference = Some(o),
                    Some(r) => {
                        if let Some(d) = difference(r, &o, rel) {
                            out.push(format!("{tag}: {d}"));
                        }
                    }
                }
            }
        }
    }
    out
}

#[test]
fn the_material_files_hold_the_same_samples() {
    let dir = tempfile::tempdir().unwrap();
    let dense = write_material(dir.path(), 9, 7);
    let file = BdifFile::open(&dir.path().join("d.btf")).unwrap();
    assert_eq!(crate::btf::densify(&file, 1 << 30).unwrap().data(), dense.data());
    let d = read_dfmf(&dir.path().join("f.btf")).unwrap();
    let mut a = vec![0f32; 63 * 3];
    d.decode_image(2, 3, &mut a);
    let mut b = vec![0f32; 63 * 3];
    dense.decode_image(2, 3, &mut b);
    assert_eq!(a, b);
}

const ALL: &[Held] = &[Held::Dense, Held::Factorized, Held::File];

#[test]
fn factorize_agrees_on_every_strategy_including_streamed() {
    let body = r#""fit": Factorize(btf: "src", method: Global(rank: Fixed(2)), colour: Rgb,
                      timing: (samples: 0, images: 0, seed: 0)),
        "pca": Factorize(btf: "src", method: Global(rank: Fixed(2)), colour: Pca,
                      timing: (samples: 0, images: 0, seed: 0)),
        "save": SaveBtf(btf: "fit.factorized", path: "fit.btf")"#;
    let d = differing_strategies(12, 10, body, &[ALL, &[Held::FileSmallBudget]].concat(), 2e-3);
    assert!(d.is_empty(), "{d:#?}");
    // and each took the path its input calls for
    let dir = tempfile::tempdir().unwrap();
    write_material(dir.path(), 12, 10);
    for (held, path) in [(Held::Dense, 0.0), (Held::Factorized, 1.0), (Held::File, 0.0), (Held::FileSmallBudget, 2.0)] {
        let o = run_once(dir.path(), body, held, 2, &dir.path().join(format!("c{held:?}")), &format!("{held:?}"));
        assert_eq!((o.raw["fit"]["path"], o.raw["pca"]["path"]), (path, path), "{held:?}");
    }
}

#[test]
fn apply_map_and_render_agree_on_every_strategy() {
    let body = r#""front": LoadImage(path: "frontal.exr"), "target": LoadImage(path: "target.exr"),
        "idx": AnalogySource(feature: "front"),
        "map": Analogy(source: "idx", target: "target"),
        "edit": ApplyMap(map: "map", btf: "src"),
        "save": SaveBtf(btf: "edit", path: "edit.btf"),
        "sphere": Render(btf: "edit", shape: Sphere, width: 24, height: 24, view: (theta_deg: 0.0, phi_deg: 0.0),
                         lights: [(direction: (theta_deg: 45.0, phi_deg: 135.0))]),
        "png": SaveImage(image: "sphere", path: "sphere.exr")"#;
    let d = differing_strategies(12, 10, body, ALL, 1e-4);
    assert!(d.is_empty(), "{d:#?}");
}

#[test]
fn height_and_align_agree_on_every_strategy() {
    let body = r#""h": Height(btf: "src"), "a": Align(btf: "src")"#;
    let d = differing_strategies(10, 8, body, ALL, 1e-4);
    assert!(d.is_empty(), "{d:#?}");
}

/// Every BTF-reading node under a budget far below the material's dense
/// size: it streams, or fails with one line naming itself, what it needed
/// and the budget; the run itself always returns.
#[test]
fn every_node_under_a_small_budget_streams_or_refuses_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    write_material(dir.path(), 16, 12);
    let body = r#""fit": Factorize(btf: "src", method: Global(rank: Fixed(2)), timing: (samples: 0, images: 0, seed: 0)),
        "blocks": Factorize(btf: "src", method: Blocks(rows: Regular(count: 2), cols: Whole, rank: 2)),
        "dec": Decorrelate(btf: "src"),
        "h": Height(btf: "src"), "a": Align(btf: "src"),
        "fa": FactorizeAligned(btf: "src", frames: "a.frames", rank: 2),
        "ua": Unalign(btf: "a.aligned", frames: "a.frames"),
        "feat": BtfFeatures(btf: "src"),
        "front": LoadImage(path: "frontal.exr"), "target": LoadImage(path: "target.exr"),
        "idx": AnalogySource(feature: "front"), "map": Analogy(source: "idx", target: "target"),
        "edit": ApplyMap(map: "map", btf: "src"),
        "mix": Interpolate(btfs: ["src", "src"], weights: Weights([0.5, 0.5]), mode: Naive),
        "db": MaterialDb(btfs: ["src"]),
        "r": Render(btf: "src", shape: Plane, width: 8, height: 8, view: (theta_deg: 0.0, phi_deg: 0.0),
                    lights: [(direction: (theta_deg: 30.0, phi_deg: 0.0))]),
        "save": SaveBtf(btf: "src", path: "copy.btf")"#;
    let cache = dir.path().join("cache");
    let o = run_once(dir.path(), body, Held::FileSmallBudget, 2, &cache, "budget");
    let budget = crate::btf::human_bytes(std::fs::metadata(dir.path().join("d.btf")).unwrap().len());
    for (node, e) in &o.errors {
        let upstream = e.contains("input") && e.contains("failed");
        assert!(
            upstream
                || (e.contains(node.as_str())
                    && e.contains("memory budget")
                    && e.contains(&budget)
                    && !e.contains('\n')),
            "{node}: {e}"
        );
    }
    // the streaming paths ran
    assert!(
        !o.errors.contains_key("fit") && !o.errors.contains_key("r") && !o.errors.contains_key("save"),
        "{:?}",
        o.errors
    );
    assert!(o.errors.contains_key("blocks") && o.errors.contains_key("h"), "{:?}", o.errors);
    assert_eq!(o.files["copy.btf"], material(16, 12).1.into_data());
}

/// `BtfFeatures` on the factors gives the dense path's PCA scores up to
/// the sign of each component.
#[test]
fn features_on_the_factors_equal_the_dense_scores_up_to_sign() {
    use crate::analogy::{btf_features, btf_features_factors, BtfFeatureMethod};
    let b = crate::factorize::tests::synthetic(10, 9, 3, 4);
    let d = crate::decorrelate::decorrelate(&b, crate::decorrelate::ColourModel::Pca).unwrap();
    let params = crate::factorize::FactorizeParams {
        method: crate::factorize::Method::Global { rank: crate::factorize::Rank::Fixed(5) },
        solver: crate::linalg::Solver::Exact,
        seed: 0,
    };
    let f = crate::factorize::factorize(&d, &params).unwrap();
    let dense = crate::btf::densify(&f, 1 << 28).unwrap();
    for method in [BtfFeatureMethod::Pca { components: 4 }, BtfFeatureMethod::Frontal { components: 3 }] {
        let fast = btf_features_factors(&f, &method, 1 << 30).unwrap().unwrap();
        let slow = btf_features(&dense, &method, 0).unwrap();
        assert_eq!((fast.width(), fast.height(), fast.channels()), (slow.width(), slow.height(), slow.channels()));
        let (n, k) = (90, fast.channels());
        for t in 0..k {
            let col = |img: &Image| (0..n).map(|j| img.data()[j * k + t]).collect::<Vec<f32>>();
            let (a, b) = (col(&fast), col(&slow));
            let peak = b.iter().fold(0f32, |p, x| p.max(x.abs()));
            let same = a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 2e-3 * peak);
            let flipped = a.iter().zip(&b).all(|(x, y)| (x + y).abs() <= 2e-3 * peak);
            assert!(same || flipped, "{method:?} component {t}: {:?} vs {:?}", &a[..4], &b[..4]);
        }
    }
}
