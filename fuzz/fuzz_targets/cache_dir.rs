//! The disk cache as an attacker leaves it: a small recipe (two synthetic
//! BTFs, their renders, both saved) is run once into a pristine cache; each
//! input is a list of edits to a copy of that cache directory (overwrite,
//! truncate or flip bytes of an entry or object, swap two files, delete one,
//! add a new file), then the recipe runs again on the edited cache. The run
//! must not panic, and its saved images must be byte-identical to those of
//! a run without cache: a damaged or swapped entry is recomputed, never
//! served. (Symbolic links and FIFOs in the cache are left out: the target
//! edits bytes; `cli/tests/hostile.rs` covers special files.)
#![no_main]

use libfuzzer_sys::fuzz_target;
use meso_engine::{Engine, Registry, RunOptions};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const RECIPE: &str = r#"Recipe(version: 2, nodes: {
    "a": Synth(width: 4, height: 4, brdf: Lambertian(albedo: (0.8, 0.2, 0.1)), views: Rings(rings: 1, max_theta_deg: 30.0), lights: Rings(rings: 1, max_theta_deg: 30.0)),
    "b": Synth(width: 4, height: 4, brdf: Lambertian(albedo: (0.1, 0.3, 0.9)), views: Rings(rings: 1, max_theta_deg: 30.0), lights: Rings(rings: 1, max_theta_deg: 30.0)),
    "ra": Render(btf: "a", width: 4, height: 4, shape: Plane, view: (theta_deg: 0.0, phi_deg: 0.0), lights: [(direction: (theta_deg: 20.0, phi_deg: 0.0))]),
    "rb": Render(btf: "b", width: 4, height: 4, shape: Plane, view: (theta_deg: 0.0, phi_deg: 0.0), lights: [(direction: (theta_deg: 20.0, phi_deg: 0.0))]),
    "sa": SaveImage(image: "ra", path: "a.exr"),
    "sb": SaveImage(image: "rb", path: "b.exr"),
}, outputs: ["sa", "sb"])"#;

struct Fixture {
    root: PathBuf,
    pristine: PathBuf,
    /// The saved images of a run without cache.
    truth: Vec<Vec<u8>>,
}

fn registry() -> Registry {
    let mut r = Registry::new();
    meso_nodes::register(&mut r);
    r
}

fn run(cache: Option<&Path>, out: &Path) -> Vec<Vec<u8>> {
    let mut engine = Engine::new(registry());
    if let Some(c) = cache {
        engine = engine.with_disk_cache(c, 1 << 30).unwrap();
    }
    let graph = engine.load_str(Path::new("fuzz/recipe.ron"), RECIPE).unwrap();
    let _ = std::fs::remove_dir_all(out);
    let report = engine.run(&graph, &RunOptions::new(out)).unwrap();
    assert!(!report.failed(), "{:?}", report.nodes);
    ["a.exr", "b.exr"].iter().map(|f| std::fs::read(out.join(f)).unwrap()).collect()
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let root = std::env::temp_dir().join(format!("meso-fuzz-cache-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let truth = run(None, &root.join("truth"));
        let pristine = root.join("pristine");
        assert_eq!(run(Some(&pristine), &root.join("out")), truth);
        Fixture { root, pristine, truth }
    })
}

/// Regular files of the cache's `nodes/` and `objects/`, sorted.
fn cache_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = ["nodes", "objects"]
        .iter()
        .flat_map(|d| std::fs::read_dir(dir.join(d)).into_iter().flatten().flatten().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    v.sort();
    v
}

fn copy_dir(from: &Path, to: &Path) {
    let _ = std::fs::remove_dir_all(to);
    for sub in ["nodes", "objects"] {
        std::fs::create_dir_all(to.join(sub)).unwrap();
    }
    for f in cache_files(from) {
        let rel = f.strip_prefix(from).unwrap();
        std::fs::copy(&f, to.join(rel)).unwrap();
    }
}

fuzz_target!(|data: &[u8]| {
    let fx = fixture();
    let work = fx.root.join("work");
    copy_dir(&fx.pristine, &work);
    let mut rest = data;
    // each edit: op, file index, length, then `length` payload bytes
    while let [op, idx, len, tail @ ..] = rest {
        let n = (*len as usize).min(tail.len());
        let (payload, next) = tail.split_at(n);
        rest = next;
        let files = cache_files(&work);
        if files.is_empty() {
            break;
        }
        let f = &files[*idx as usize % files.len()];
        match op % 6 {
            0 => {
                let _ = std::fs::write(f, payload);
            }
            1 => {
                if let Ok(mut b) = std::fs::read(f) {
                    b.truncate(payload.first().map_or(0, |&x| x as usize * b.len() / 256));
                    let _ = std::fs::write(f, b);
                }
            }
            2 => {
                if let Ok(mut b) = std::fs::read(f) {
                    for (i, x) in payload.chunks(2).filter_map(|c| Some((c[0] as usize, *c.get(1)?))) {
                        if !b.is_empty() {
                            let at = i * b.len() / 256;
                            b[at] ^= x;
                        }
                    }
                    let _ = std::fs::write(f, b);
                }
            }
            3 => {
                let g = &files[payload.first().map_or(0, |&x| x as usize) % files.len()];
                if let (Ok(x), Ok(y)) = (std::fs::read(f), std::fs::read(g)) {
                    let _ = std::fs::write(f, y);
                    let _ = std::fs::write(g, x);
                }
            }
            4 => {
                let _ = std::fs::remove_file(f);
            }
            _ => {
                let dir = f.parent().unwrap();
                let name: String = payload.iter().take(64).map(|b| format!("{b:02x}")).collect();
                let _ = std::fs::write(dir.join(if name.is_empty() { "x".into() } else { name }), payload);
            }
        }
    }
    let got = run(Some(&work), &fx.root.join("out"));
    assert!(got == fx.truth, "the edited cache served a wrong result");
});
