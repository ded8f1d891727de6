//! Benchmark of analogy-driven interpolation (issue 8): three factorized
//! 128x128 leathers whose analogies onto a common crack pattern are already
//! cached; the figure is the time of one weight edit in watch mode. Run in release:
//! `cargo run --release -p meso-nodes --example bench_interpolate`.
//!
//! The recipe runs once cold (crack patterns, synthesis, factorization,
//! analogies), then the weights are edited and the recipe re-run on the same
//! engine, as watch mode does: only `Interpolate` re-runs. Printed: the
//! whole re-run (planning, hashing, cache lookups, the blend, hashing the
//! output) and the `Interpolate` node alone, plus the material database's
//! storage against compressing each leather alone.

use meso_engine::{Engine, Registry, RunOptions, Status};
use std::time::Instant;

const LEATHERS: [(&str, u64, usize, &str); 3] = [
    ("red", 11, 40, "Mix([(1.0, Lambertian(albedo: (0.70, 0.25, 0.15))), (1.0, Ward(specular: (0.05, 0.05, 0.05), alpha_x: 0.3, alpha_y: 0.3))])"),
    ("grey", 12, 50, "Mix([(1.0, Lambertian(albedo: (0.35, 0.33, 0.30))), (1.0, Ggx(specular: (0.3, 0.3, 0.3), roughness: 0.25))])"),
    ("brown", 13, 35, "Mix([(1.0, Lambertian(albedo: (0.45, 0.30, 0.12))), (1.0, BlinnPhong(specular: (0.1, 0.1, 0.1), exponent: 20.0))])"),
];

fn recipe(weights: &str) -> String {
    let crack = |seed: u64, sites: usize| {
        format!("Crack(width: 128, height: 128, seed: {seed}, scales: [(sites: {sites}, crack_width: 2.0)])")
    };
    let samp = "views: Rings(rings: 2, max_theta_deg: 60.0), lights: Rings(rings: 2, max_theta_deg: 60.0)";
    let mut nodes = format!("\"common\": {},\n", crack(20, 42));
    for (name, seed, sites, brdf) in LEATHERS {
        nodes += &format!(
            "\"{name}_cracks\": {c},
             \"{name}_dense\": Synth(heightmap: \"{name}_cracks.height\", width: 128, height: 128, depth: 2.0, brdf: {brdf}, {samp}, fast_shadows: true),
             \"{name}\": Factorize(btf: \"{name}_dense\", method: Global(rank: Fixed(8)), seed: 1),
             \"{name}_features\": BtfFeatures(btf: \"{name}_dense\", method: Pca(components: 16)),
             \"{name}_source\": AnalogySource(feature: \"{name}_cracks.height\", appearance: \"{name}_features\"),
             \"{name}_map\": Analogy(source: \"{name}_source\", target: \"common.height\", feature_weight: 16.0, kappa: 0.0),\n",
            c = crack(seed, sites)
        );
    }
    nodes += &format!(
        "\"mix\": Interpolate(btfs: [\"red\", \"grey\", \"brown\"], maps: [\"red_map\", \"grey_map\", \"brown_map\"], weights: Weights({weights})),
         \"db\": MaterialDb(btfs: [\"red_dense\", \"grey_dense\", \"brown_dense\"], eigen: 150, clusters: 250, rank: 8),"
    );
    format!("Recipe(version: 2, nodes: {{ {nodes} }}, outputs: [\"mix\", \"db.metrics\"])")
}

fn main() {
    let mut reg = Registry::new();
    meso_nodes::register(&mut reg);
    let engine = Engine::new(reg);
    let dir = tempfile::tempdir().expect("temporary directory");
    let path = dir.path().join("bench.ron");
    let opts = RunOptions::new(&dir.path().join("out"));
    let run = |weights: &str| {
        std::fs::write(&path, recipe(weights)).unwrap();
        let g = engine.load(&path).unwrap_or_else(|e| panic!("{e}"));
        let t = Instant::now();
        let r = engine.run(&g, &opts).unwrap();
        assert!(!r.failed(), "{:?}", r.nodes.iter().filter_map(|n| n.error.clone()).collect::<Vec<_>>());
        (t.elapsed().as_secs_f64(), r)
    };
    let (cold, r) = run("[0.5, 0.3, 0.2]");
    println!("cold run (synthesis, factorization, analogies, database): {cold:.2} s");
    for n in &r.nodes {
        println!("  {:<16} {:>8.3} s", n.name, n.seconds);
    }
    if let Some(m) = r.node("db").and_then(|n| n.metrics.clone()) {
        println!(
            "material database (3 x 128x128, eigen 150, 250 clusters, rank 8): shared {:.2} MiB vs {:.2} MiB \
             per material (ratio {:.3}), raw {:.2} MiB; RMSE shared {:.5}, per material {:.5}",
            m["shared_bytes"] / 1048576.0,
            m["separate_bytes"] / 1048576.0,
            m["ratio"],
            m["raw_bytes"] / 1048576.0,
            m["shared_rmse"],
            m["separate_rmse"]
        );
    }
    let mut edits = Vec::new();
    for weights in ["[0.2, 0.3, 0.5]", "[0.4, 0.4, 0.2]", "[0.1, 0.6, 0.3]"] {
        let (t, r) = run(weights);
        assert_eq!(r.with_status(Status::Ran), ["mix"], "an edit of the weights re-runs Interpolate only");
        edits.push((t, r.node("mix").unwrap().seconds));
    }
    edits.sort_by(|a, b| a.0.total_cmp(&b.0));
    println!(
        "watch-mode edit of the weights (3 factorized 128x128 BTFs, 19x19 directions, analogies cached): \
         median {:.1} ms (min {:.1}, max {:.1}); the Interpolate node alone {:.1} ms",
        edits[1].0 * 1e3,
        edits[0].0 * 1e3,
        edits[2].0 * 1e3,
        edits[1].1 * 1e3
    );
    let (_, r) = run("[0.0, 0.7, 0.3]");
    println!("edit with one weight at 0: ran {:?}", r.with_status(Status::Ran));
}
