//! Faults of the `meso` binary (issue 11): a disk that fills up in the middle
//! of a run, and recipes whose data exceed `--memory-budget`.
//!
//! The full disk is simulated without root or a special file system: the run
//! is started from bash with `ulimit -f` (a per-process file size limit) and
//! SIGXFSZ ignored, so every write past the limit fails with EFBIG exactly
//! where a full disk fails with ENOSPC, in the cache as in the outputs.

mod common;

use common::{files, Dir, RECIPE};

#[test]
fn a_full_disk_is_a_clear_error_and_leaves_earlier_outputs_intact() {
    let d = Dir::empty();
    let dir = d.root();
    d.write("r.ron", RECIPE);
    d.noise_png("in.png", 8, 4, 1);
    let first = d.run(&["run", "r.ron", "--quiet", "--out", "out"]);
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    let earlier = files(&dir.join("out"));
    assert_eq!(earlier.iter().map(|f| f.0.as_str()).collect::<Vec<_>>(), ["copy.exr", "copy.png"]);

    // a new input whose outputs (about 0.75 MB PNG, 2.9 MB EXR) do not fit
    d.noise_png("in.png", 600, 400, 2);
    let full = d.run_limited(256, &["run", "r.ron", "--quiet", "--out", "out"]);
    let err = String::from_utf8_lossy(&full.stderr);
    assert!(!full.status.success(), "a run that cannot write its outputs succeeded");
    assert_ne!(full.status.code(), None, "killed by a signal instead of failing: {err}");
    assert!(err.contains("File too large") || err.contains("cannot write"), "unclear error: {err}");
    // the earlier outputs are untouched and no temporary is left beside them
    assert_eq!(files(&dir.join("out")), earlier, "outputs changed or half-written files left: {err}");

    // with room again, the run completes from whatever the cache holds and
    // matches a run that never saw a full disk
    let again = d.run(&["run", "r.ron", "--quiet", "--out", "out"]);
    assert!(again.status.success(), "{}", String::from_utf8_lossy(&again.stderr));
    let fresh = d.run(&["run", "r.ron", "--quiet", "--no-cache", "--out", "fresh"]);
    assert!(fresh.status.success(), "{}", String::from_utf8_lossy(&fresh.stderr));
    let (a, b) = (files(&dir.join("out")), files(&dir.join("fresh")));
    assert_eq!(a.len(), 2);
    assert!(a == b, "outputs after the full disk differ from a clean run");
    assert_ne!(a, earlier);
}

/// Bytes and the human-readable size the budget error names.
fn btf_bytes(w: u64, h: u64, views: u64, lights: u64) -> (u64, String) {
    let b = w * h * 3 * views * lights * 4;
    (b, meso_nodes::btf::human_bytes(b))
}

#[test]
fn data_over_the_memory_budget_fails_early_saying_how_much_it_needs() {
    use meso_nodes::btf::Sampling;
    let d = Dir::empty();
    let dir = d.root();
    let (nv, nl) = (Sampling::rings(1, 30.0).len() as u64, Sampling::rings(2, 60.0).len() as u64);
    let recipe = r#"Recipe(
    version: 2,
    nodes: {
        "btf": Synth(
            width: 32, height: 32,
            brdf: Lambertian(albedo: (0.6, 0.4, 0.2)),
            views: Rings(rings: 1, max_theta_deg: 30.0),
            lights: Rings(rings: 2, max_theta_deg: 60.0),
        ),
        "compressed": Factorize(btf: "btf", method: Global(rank: Fixed(2)), seed: 3),
        "save": SaveBtf(btf: "compressed", path: "c.btf"),
    },
    outputs: ["save"],
)"#;
    std::fs::write(dir.join("r.ron"), recipe).unwrap();
    let (need, human) = btf_bytes(32, 32, nv, nl);
    assert!(need > 1 << 20);
    let out = d.run(&["run", "r.ron", "--quiet", "--memory-budget", "1MiB", "--out", "out"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("btf"), "the failing node is not named: {err}");
    assert!(err.contains(&human) && err.contains("1.00 MiB"), "the message does not say {human} of 1 MiB: {err}");
    assert!(!dir.join("out/c.btf").exists());
    // the same recipe within the budget runs (the error was the budget's)
    let ok = d.run(&["run", "r.ron", "--quiet", "--memory-budget", "64MiB", "--out", "out"]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));

    // a loaded image stack: refused from its first image, before the BTF exists
    let btf = meso_nodes::btf::Btf::zeros(
        64,
        64,
        3,
        Sampling::rings(1, 30.0),
        Sampling::rings(1, 45.0),
        meso_nodes::btf::DEFAULT_MEMORY_BUDGET,
    )
    .unwrap();
    meso_nodes::formats::write_image_stack(&dir.join("stack"), &btf, meso_nodes::formats::StackFormat::Exr).unwrap();
    std::fs::write(
        dir.join("load.ron"),
        r#"Recipe(version: 2, nodes: {
            "b": LoadBtf(path: "stack/manifest.ron"),
            "c": Factorize(btf: "b", method: Global(rank: Fixed(1)), seed: 1),
            "s": SaveBtf(btf: "c", path: "s.btf"),
        }, outputs: ["s"])"#,
    )
    .unwrap();
    let views = Sampling::rings(1, 30.0).len() as u64;
    let lights = Sampling::rings(1, 45.0).len() as u64;
    let (need, human) = btf_bytes(64, 64, views, lights);
    assert!(need > 64 << 10);
    let out = d.run(&["run", "load.ron", "--quiet", "--memory-budget", "64KiB", "--out", "out"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains(&human) && err.contains("64.00 KiB"), "the message does not say {human} of 64 KiB: {err}");
}
