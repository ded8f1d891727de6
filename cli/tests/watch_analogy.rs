//! Watch mode end to end on a BTF-analogy recipe (issue 7): saving an edited
//! target feature image re-runs only the analogy and what depends on it; the
//! source precomputation (`AnalogySource`) stays cached in memory.

mod common;

use common::Watch;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

const RECIPE: &str = r#"Recipe(
    version: 2,
    nodes: {
        "a": LoadImage(path: "a.png"),
        "b": LoadImage(path: "b.png"),
        "source": AnalogySource(feature: "a", space: (radius: 1, components: 4), max_levels: 2, min_level_size: 4),
        "map": Analogy(source: "source", target: "b"),
        "edited": ApplyMapImage(map: "map", image: "a"),
        "save": SaveImage(image: "edited", path: "edited.png"),
    },
    outputs: ["save"],
)"#;

/// A 16x16 grey PNG with a pattern that depends on `seed`.
fn png(path: &Path, seed: u32) {
    let img = image::GrayImage::from_fn(16, 16, |x, y| image::Luma([((x * 37 + y * 11 + seed * 53) % 251) as u8]));
    img.save(path).unwrap();
}

/// Node name -> status of one `--json` build line.
fn statuses(line: &str) -> BTreeMap<String, String> {
    let v: serde_json::Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"));
    assert_eq!(v["ok"], true, "{line}");
    common::statuses(&v).into_iter().collect()
}

#[test]
fn editing_the_target_feature_reruns_only_the_analogy_and_its_downstream_nodes() {
    let dir = tempfile::tempdir().unwrap();
    png(&dir.path().join("a.png"), 0);
    png(&dir.path().join("b.png"), 1);
    std::fs::write(dir.path().join("r.ron"), RECIPE).unwrap();
    let mut w = Watch::spawn(
        dir.path(),
        &["watch", "r.ron", "--no-cache", "--json", "--max-rebuilds", "1", "--debounce-ms", "150"],
        Duration::from_secs(120),
    );
    let mut next = || w.next_line();
    let first = statuses(&next());
    assert!(first.values().all(|s| s == "ran"), "{first:?}");
    assert_eq!(first.len(), 6, "{first:?}");
    let before = std::fs::read(dir.path().join("out/r/edited.png")).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    // An editor's save of the target feature: temporary file, then rename.
    png(&dir.path().join("b.tmp.png"), 2);
    std::fs::rename(dir.path().join("b.tmp.png"), dir.path().join("b.png")).unwrap();
    let second = statuses(&next());
    let want: BTreeMap<String, String> =
        [("a", "cached"), ("source", "cached"), ("b", "ran"), ("map", "ran"), ("edited", "ran"), ("save", "ran")]
            .iter()
            .map(|(n, s)| (n.to_string(), s.to_string()))
            .collect();
    assert_eq!(second, want);
    let after = std::fs::read(dir.path().join("out/r/edited.png")).unwrap();
    assert_ne!(before, after, "the edited output follows the new target");
    w.wait_exit();
}
