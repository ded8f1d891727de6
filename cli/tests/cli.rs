//! The `meso` binary end to end, on small recipes of the real image nodes
//! written into temporary directories: run reports and JSON, exit codes,
//! diagnostics with line:column, graph/check/nodes/inspect, cache commands,
//! concurrent runs, a killed run, and watch mode.

mod common;

use common::{fnv, meso, statuses, Dir, Watch, RECIPE};
use std::path::{Path, PathBuf};
use std::process::{Output, Stdio};
use std::time::{Duration, Instant};

fn json(out: &Output) -> serde_json::Value {
    assert!(out.status.success() || out.status.code() == Some(1), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

fn pairs(list: &[(&str, &str)]) -> Vec<(String, String)> {
    list.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect()
}

#[test]
fn run_writes_files_reports_json_and_a_second_run_is_cached() {
    let d = Dir::new();
    let v = json(&d.run(&["run", "r.ron", "--json"]));
    assert_eq!(statuses(&v), pairs(&[("img", "ran"), ("png", "ran"), ("exr", "ran")]));
    assert_eq!(v["ok"], true);
    let files: Vec<PathBuf> =
        v["files"].as_array().unwrap().iter().map(|f| PathBuf::from(f.as_str().unwrap())).collect();
    assert_eq!(files, [Path::new("out/r/copy.png"), Path::new("out/r/copy.exr")]);
    // The copies hold the input's pixels (PNG exactly; EXR as f32 of the 8-bit values).
    let input = image::open(d.path("in.png")).unwrap().to_rgb8();
    assert_eq!(image::open(d.path("out/r/copy.png")).unwrap().to_rgb8(), input);
    assert_eq!(v["nodes"][1]["metrics"]["width"], 8.0);
    assert!(d.path(".meso-cache/nodes").read_dir().unwrap().count() >= 3);

    let v = json(&d.run(&["run", "r.ron", "--json", "--threads", "1"]));
    assert_eq!(statuses(&v), pairs(&[("img", "cached"), ("png", "cached"), ("exr", "cached")]));

    // Editing the input re-runs everything that depends on it; --target leaves the rest out.
    d.png("in.png", 8, 4, 9);
    let v = json(&d.run(&["run", "r.ron", "--json", "--target", "png"]));
    assert_eq!(statuses(&v), pairs(&[("img", "ran"), ("png", "ran"), ("exr", "left_out")]));
    let human = d.run(&["run", "r.ron", "--no-cache"]);
    let text = String::from_utf8_lossy(&human.stdout);
    assert!(text.contains("3 ran, 0 cached, 0 left out, 0 failed"), "{text}");
    let quiet = d.run(&["run", "r.ron", "--quiet"]);
    assert!(quiet.status.success() && quiet.stdout.is_empty());
}

#[test]
fn an_invalid_recipe_exits_2_with_node_names_and_line_columns() {
    let d = Dir::new();
    let bad = r#"Recipe(
    version: 2,
    nodes: {
        "img": LoadImage(path: "missing.png"),
        "save": SaveImage(image: "imgg", path: "x.png"),
        "odd": Blur(radius: 1),
    },
    outputs: ["save"],
)"#;
    d.write("bad.ron", bad);
    for cmd in ["run", "check"] {
        let out = d.run(&[cmd, "bad.ron"]);
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("bad.ron:4:32: node `img`: input file"), "{err}");
        assert!(err.contains("bad.ron:5:34: node `save`: reference to an undefined node `imgg`"), "{err}");
        assert!(err.contains("bad.ron:6:16: node `odd`: unknown node kind `Blur`"), "{err}");
        assert!(err.contains("3 error(s)"), "{err}");
    }
    let out = d.run(&["run", "r.ron", "--target", "nothing"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown target `nothing`"));
    assert_eq!(d.run(&["run", "r.ron", "--threads", "x"]).status.code(), Some(2));
    let ok = d.run(&["check", "r.ron"]);
    assert!(ok.status.success() && String::from_utf8_lossy(&ok.stdout).contains("ok (3 nodes"));
}

#[test]
fn a_failing_node_exits_1_and_names_the_node() {
    let d = Dir::new();
    d.write("in.png", "not a png");
    let out = d.run(&["run", "r.ron", "--json"]);
    assert_eq!(out.status.code(), Some(1));
    let v = json(&out);
    assert_eq!(statuses(&v), pairs(&[("img", "failed"), ("png", "skipped"), ("exr", "skipped")]));
    assert!(String::from_utf8_lossy(&out.stderr).contains("node `img` (LoadImage) failed"));
}

#[test]
fn graph_nodes_and_inspect_describe_what_is_there() {
    let d = Dir::new();
    let g = String::from_utf8(d.run(&["graph", "r.ron"]).stdout).unwrap();
    assert!(g.starts_with("digraph \"r\""), "{g}");
    assert_eq!(g.matches("(stale)").count(), 3, "{g}");
    assert!(g.contains("\"img\" -> \"png\" [label=\"image → image\"]"), "{g}");
    d.run(&["run", "r.ron", "--quiet", "--target", "png"]);
    let g = String::from_utf8(d.run(&["graph", "r.ron"]).stdout).unwrap();
    assert_eq!((g.matches("(cached)").count(), g.matches("(stale)").count()), (2, 1), "{g}");
    let g = String::from_utf8(d.run(&["graph", "r.ron", "--target", "img"]).stdout).unwrap();
    assert_eq!(g.matches("(left out)").count(), 2, "{g}");

    let n = String::from_utf8(d.run(&["nodes"]).stdout).unwrap();
    assert!(n.contains("LoadImage (v1)") && n.contains("input  image: Image") && n.contains("params path"), "{n}");

    let i = String::from_utf8(d.run(&["inspect", "in.png"]).stdout).unwrap();
    assert!(i.contains("PNG image 8 x 4, 3 channel(s)") && i.contains("8 bits"), "{i}");
    d.run(&["run", "r.ron", "--quiet"]);
    let i = String::from_utf8(d.run(&["inspect", "out/r/copy.exr"]).stdout).unwrap();
    assert!(i.contains("OpenEXR image 8 x 4, 3 channel(s) [r, g, b]"), "{i}");
    let obj = d.path(".meso-cache/objects").read_dir().unwrap().next().unwrap().unwrap().path();
    let i = String::from_utf8(d.run(&["inspect", obj.to_str().unwrap()]).stdout).unwrap();
    assert!(i.contains("meso cache object") && i.contains("checksum ok"), "{i}");
    assert_eq!(d.run(&["inspect", "r.ron"]).status.code(), Some(2));
}

#[test]
fn cache_clear_and_gc_empty_the_cache_and_the_next_run_recomputes() {
    let d = Dir::new();
    d.run(&["run", "r.ron", "--quiet"]);
    let out = d.run(&["cache", "gc", "r.ron", "--cache-limit", "0"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(d.path(".meso-cache/objects").read_dir().unwrap().count(), 0);
    let v = json(&d.run(&["run", "r.ron", "--json"]));
    assert_eq!(statuses(&v).iter().filter(|(_, s)| s == "ran").count(), 3);
    let out = d.run(&["cache", "clear", "--cache", ".meso-cache"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("removed"), "{out:?}");
    assert_eq!(d.path(".meso-cache/nodes").read_dir().unwrap().count(), 0);
    let v = json(&d.run(&["run", "r.ron", "--json"]));
    assert_eq!(statuses(&v).iter().filter(|(_, s)| s == "ran").count(), 3);
}

/// A recipe big enough that a run takes a moment: one large image saved many times.
fn big(d: &Dir) {
    d.png("big.png", 600, 400, 3);
    let mut nodes = String::from("\"img\": LoadImage(path: \"big.png\"),\n");
    let mut outs = Vec::new();
    for i in 0..12 {
        let ext = if i % 2 == 0 { "png" } else { "exr" };
        nodes += &format!("\"s{i}\": SaveImage(image: \"img\", path: \"s{i}.{ext}\"),\n");
        outs.push(format!("\"s{i}\""));
    }
    d.write("big.ron", &format!("Recipe(version: 2, nodes: {{ {nodes} }}, outputs: [{}])", outs.join(", ")));
}

fn hashes_of_outputs(d: &Dir, out: &str) -> Vec<(String, String)> {
    let mut v: Vec<(String, String)> = std::fs::read_dir(d.path(out))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| !p.file_name().unwrap().to_string_lossy().starts_with('.'))
        .map(|p| {
            let bytes = std::fs::read(&p).unwrap();
            (p.file_name().unwrap().to_string_lossy().into_owned(), format!("{:x}", fnv(&bytes)))
        })
        .collect();
    v.sort();
    v
}

#[test]
fn two_concurrent_runs_on_one_cache_both_succeed_with_identical_results() {
    let d = Dir::new();
    big(&d);
    let children: Vec<_> = (0..2)
        .map(|i| {
            meso()
                .current_dir(d.dir.path())
                .args(["run", "big.ron", "--json", "--out", &format!("o{i}")])
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let outs: Vec<Output> = children.into_iter().map(|c| c.wait_with_output().unwrap()).collect();
    for o in &outs {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert_eq!(json(o)["ok"], true);
    }
    assert_eq!(hashes_of_outputs(&d, "o0"), hashes_of_outputs(&d, "o1"));
    assert_eq!(hashes_of_outputs(&d, "o0").len(), 12);
}

/// Several node kinds (image I/O, two crack patterns and their morph, a BTF
/// synthesized on one of them and its factorization) writing seven files of
/// five formats, so that a run has many points to be killed at.
const SEVERAL: &str = r#"Recipe(
    version: 2,
    nodes: {
        "img": LoadImage(path: "big.png"),
        "a": Crack(width: 96, height: 96, seed: 1, scales: [(sites: 40)]),
        "b": Crack(width: 96, height: 96, seed: 2, scales: [(sites: 60, orientation_deg: 30.0)]),
        "m": CrackMorph(from: "a", to: "b", t: 0.5),
        "btf": Synth(heightmap: "a.height", width: 24, height: 24, depth: 2.0,
            brdf: Lambertian(albedo: (0.6, 0.4, 0.2)),
            views: Rings(rings: 1, max_theta_deg: 30.0), lights: Rings(rings: 2, max_theta_deg: 60.0)),
        "fit": Factorize(btf: "btf", method: Global(rank: Fixed(2)), seed: 3),
        "img_png": SaveImage(image: "img", path: "img.png"),
        "img_exr": SaveImage(image: "img", path: "img.exr"),
        "a_png": SaveImage(image: "a.preview", path: "a.png"),
        "m_exr": SaveImage(image: "m.height", path: "m.exr"),
        "m_sites": SaveSites(pattern: "m", path: "m-sites.ron"),
        "btf_save": SaveBtf(btf: "btf", path: "dense.btf"),
        "fit_save": SaveBtf(btf: "fit", path: "fit.btf"),
    },
    outputs: ["img_png", "img_exr", "a_png", "m_exr", "m_sites", "btf_save", "fit_save"],
)"#;

/// A temporary file of [`meso_engine::fsutil::write_atomic`] (`.name.pid.n.tmp`):
/// what a killed run may leave beside its outputs, never under a final name.
fn is_temporary(name: &str) -> bool {
    name.starts_with('.') && name.ends_with(".tmp")
}

/// The outputs under their final names.
fn finals(dir: &Path) -> Vec<(String, Vec<u8>)> {
    common::files(dir).into_iter().filter(|(n, _)| !is_temporary(n)).collect()
}

/// xorshift64: the seeded sequence of kill delays.
struct Delays(u64);

impl Delays {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
}

fn dir_bytes(dir: &Path) -> u64 {
    let Ok(rd) = std::fs::read_dir(dir) else { return 0 };
    rd.map(|e| e.unwrap().path()).map(|p| if p.is_dir() { dir_bytes(&p) } else { p.metadata().unwrap().len() }).sum()
}

/// Issue 11: runs killed by SIGKILL at seeded pseudo-random points spread over
/// a run's measured duration. After every kill each output is either absent
/// or byte for byte the uninterrupted run's; the next run completes from what
/// the kill left with identical outputs; at the end the cache serves the
/// whole recipe.
#[test]
fn runs_killed_at_random_points_leave_no_half_written_output_and_a_usable_cache() {
    const ROUNDS: usize = 30;
    const MIN_MID_RUN: usize = 10;
    let d = Dir::new();
    d.png("big.png", 300, 200, 3);
    d.write("several.ron", SEVERAL);
    let reference = d.run(&["run", "several.ron", "--quiet", "--no-cache", "--out", "ref"]);
    assert!(reference.status.success(), "{}", String::from_utf8_lossy(&reference.stderr));
    let want = common::files(&d.path("ref"));
    assert_eq!(want.len(), 7, "{:?}", want.iter().map(|f| &f.0).collect::<Vec<_>>());
    // A cold run with a cache, as the killed runs start: its duration spans the kill points.
    let t0 = Instant::now();
    let cold = d.run(&["run", "several.ron", "--quiet", "--cache", "timing-cache", "--out", "t"]);
    let cold_time = t0.elapsed();
    assert!(cold.status.success() && common::files(&d.path("t")) == want, "a cached run differs from --no-cache");

    let mut delays = Delays(0x2545f4914f6cdd1d);
    let (mut kills, mut mid_run, mut partial) = (0, 0, 0);
    // Kill points are spread over `scale` times a cold run. A kill that finds
    // the process already gone shrinks the scale, so kills keep hitting running
    // processes even when runs get faster than the measured cold run (a
    // partial cache, a machine that was loaded while it was measured).
    let mut scale = 0.9;
    let mut round = 0;
    while round < ROUNDS || (mid_run < MIN_MID_RUN && round < 3 * ROUNDS) {
        // Rounds start from an empty cache without outputs, an empty cache
        // beside complete outputs (which the run overwrites), or half a cache.
        match round % 3 {
            0 => {
                let _ = std::fs::remove_dir_all(d.path(".meso-cache"));
                let _ = std::fs::remove_dir_all(d.path("k"));
            }
            1 => {
                let _ = std::fs::remove_dir_all(d.path(".meso-cache"));
            }
            _ => {
                let half = (dir_bytes(&d.path(".meso-cache")) / 2).to_string();
                let gc = d.run(&["cache", "gc", "several.ron", "--cache-limit", &half]);
                assert!(gc.status.success(), "{}", String::from_utf8_lossy(&gc.stderr));
            }
        }
        // One or two kills; a second one finds the cache the first left.
        for _ in 0..1 + delays.next() % 2 {
            let at = cold_time.mul_f64(scale * (delays.next() % 1000) as f64 / 1000.0);
            let mut child = meso()
                .current_dir(d.root())
                .args(["run", "several.ron", "--quiet", "--out", "k"])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap();
            std::thread::sleep(at);
            kills += 1;
            if child.try_wait().unwrap().is_none() {
                mid_run += 1;
                scale = (scale * 1.05).min(0.9);
            } else {
                scale = (scale * 0.7).max(0.02);
            }
            let _ = child.kill(); // SIGKILL on Unix
            let _ = child.wait();
            let left = finals(&d.path("k"));
            for (name, bytes) in &left {
                let same = want.iter().any(|(n, b)| n == name && b == bytes);
                assert!(same, "round {round}, killed after {at:?}: `{name}` is not the uninterrupted run's");
            }
            if !left.is_empty() && left.len() < want.len() {
                partial += 1;
            }
        }
        let after = d.run(&["run", "several.ron", "--json", "--out", "k"]);
        assert!(after.status.success(), "round {round}: {}", String::from_utf8_lossy(&after.stderr));
        let v = json(&after);
        assert!(statuses(&v).iter().all(|(_, s)| s == "ran" || s == "cached"), "round {round}: {v}");
        assert!(finals(&d.path("k")) == want, "round {round}: the run after a kill wrote other outputs");
        round += 1;
    }
    // The cache the last round left serves everything, with the same outputs.
    let last = d.run(&["run", "several.ron", "--json", "--out", "k"]);
    let v = json(&last);
    assert!(statuses(&v).iter().all(|(_, s)| s == "cached"), "{v}");
    assert!(finals(&d.path("k")) == want);
    // The kills must have hit running processes.
    eprintln!(
        "{kills} kills in {round} rounds, {mid_run} mid-run, {partial} left some outputs; cold run {cold_time:?}"
    );
    assert!(mid_run >= MIN_MID_RUN, "only {mid_run} of {kills} kills hit a running process");
}

#[test]
fn watch_reruns_on_edits_reports_a_broken_recipe_and_recovers() {
    let d = Dir::new();
    let mut w = Watch::spawn(
        d.root(),
        &["watch", "r.ron", "--no-cache", "--quiet", "--max-rebuilds", "4", "--debounce-ms", "150"],
        Duration::from_secs(60),
    );
    let mut next = || w.next_line();
    assert!(next().starts_with("[build 0] ran: [img, png, exr]"));
    std::thread::sleep(Duration::from_millis(300));
    // An editor's save: write a temporary file, then rename it over the input.
    d.png("in.tmp.png", 8, 4, 42);
    std::fs::rename(d.path("in.tmp.png"), d.path("in.png")).unwrap();
    assert!(next().starts_with("[build 1] ran: [img, png, exr]"));
    // Touching only the saved copies' recipe parameter re-runs one node.
    d.write("r.ron", &RECIPE.replace("copy.exr", "copy2.exr"));
    assert!(next().starts_with("[build 2] ran: [exr] (1 ran, 2 cached"));
    d.write("r.ron", &RECIPE[..RECIPE.len() - 20]);
    assert!(next().starts_with("[build 3] recipe invalid"));
    d.write("r.ron", RECIPE);
    let l = next();
    assert!(l.starts_with("[build 4] ran: [exr] (1 ran, 2 cached"), "{l}");
    assert!(w.wait_exit());
    let mut err = String::new();
    std::io::Read::read_to_string(&mut w.child.stderr.take().unwrap(), &mut err).unwrap();
    assert!(err.contains("r.ron:"), "the broken recipe is reported: {err}");
    assert!(d.path("out/r/copy2.exr").is_file());
}

/// A sweep of image scalings with an `Assert` over its metrics.
const EXPERIMENT: &str = r#"Recipe(
    version: 2,
    nodes: {
        "img": LoadImage(path: "in.png"),
        "s": Sweep(
            grid: { "name": ["a", "b"] },
            nodes: { "save": SaveImage(image: "img", path: "${name}.png") },
        ),
        "bound": Assert(metrics: ["s/save"], checks: ["width == 8", "channels == 3"]),
    },
    outputs: ["bound"],
)"#;

#[test]
fn check_compares_exact_metrics_with_an_expectation_and_names_every_difference() {
    let d = Dir::new();
    d.write("x.ron", EXPERIMENT);
    let out = d.run(&["run", "x.ron", "--quiet", "--write-expected", "expected.json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let expected = std::fs::read_to_string(d.path("expected.json")).unwrap();
    assert!(expected.contains("\"s/save[name=a]\"") && expected.contains("\"width\": 8"), "{expected}");

    let out = d.run(&["run", "x.ron", "--check", "expected.json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("match expected.json"));

    d.write("wrong.json", &expected.replacen("\"width\": 8", "\"width\": 9", 1));
    let out = d.run(&["run", "x.ron", "--quiet", "--check", "wrong.json"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("1 differences from wrong.json") && err.contains("width = 8.0, expected 9.0"), "{err}");
}

#[test]
fn a_failing_assertion_exits_1_with_one_line_naming_node_metric_bound_and_value_then_the_table() {
    let d = Dir::new();
    d.write("x.ron", &EXPERIMENT.replace("width == 8", "width > 8"));
    let out = d.run(&["run", "x.ron", "--quiet"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    let first = err.lines().next().unwrap();
    assert_eq!(
        first,
        "error: node `bound` (Assert) failed: assertion `width > 8` failed: `s/save[name=a]`: width = 8 is not > 8"
    );
    let table: Vec<&str> = err.lines().skip(1).take(3).collect();
    assert!(table[0].starts_with("node") && table[0].contains("width"), "{err}");
    assert!(table[1].starts_with("s/save[name=a]") && table[2].starts_with("s/save[name=b]"), "{err}");
}
