//! Hostile recipes, files and caches (issue 22), through the `meso` binary:
//! output paths that leave `--out`, recipes that overwrite their own
//! inputs, special files given as inputs, image-stack members missing from
//! the cache key, lying image headers, sizes past the memory budget,
//! pathological graph sizes, and arguments out of range. Every case must be
//! a clear error (exit code 2 for a recipe or argument, 1 for a node) or a
//! correct result: never an abort, a hang, a write outside the output
//! directory, or a stale cached answer.

mod common;

use common::Dir;
use std::path::Path;
use std::process::Output;
use std::time::{Duration, Instant};

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Exit code 2 (refused before running) with every word in the message.
fn refused(o: &Output, words: &[&str]) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(2), "expected a refusal (exit 2): {err}");
    for w in words {
        assert!(err.contains(w), "the message lacks `{w}`: {err}");
    }
}

/// A recipe that saves the 8 x 4 `in.png` as `path` through node `save`.
fn save_as(path: &str) -> String {
    format!(
        r#"Recipe(
    version: 2,
    nodes: {{
        "img": LoadImage(path: "in.png"),
        "save": SaveImage(image: "img", path: "{path}"),
    }},
    outputs: ["save"],
)"#
    )
}

#[test]
fn output_paths_that_leave_the_output_directory_are_refused_at_load_time() {
    let d = Dir::new();
    std::fs::create_dir_all(d.path("deep/er")).unwrap();
    let outside = d.path("escape.png");
    for path in ["../escape.png", "../../escape.png", "a/../../escape.png", "a/../b.png", "/tmp/meso-escape.png"] {
        d.write("deep/er/r.ron", &save_as(path));
        std::fs::copy(d.path("in.png"), d.path("deep/er/in.png")).unwrap();
        for cmd in ["check", "run"] {
            let o = d.run(&[cmd, "deep/er/r.ron", "--out", "deep/er/out"][..if cmd == "check" { 2 } else { 4 }]);
            refused(&o, &["save", ":5:"]);
            assert!(stderr(&o).contains("output path"), "{}", stderr(&o));
        }
        assert!(!outside.exists() && !Path::new("/tmp/meso-escape.png").exists(), "{path} escaped");
    }
    // a Report table and crack sites, the other writers
    let report = r#"Recipe(version: 2, nodes: {
        "c": Crack(width: 64, height: 64, seed: 1, scales: [(sites: 15, crack_width: 2.0)]),
        "sites": SaveSites(pattern: "c", path: "../self.ron"),
    }, outputs: ["sites"])"#;
    d.write("r2.ron", report);
    refused(&d.run(&["check", "r2.ron"]), &["sites", "climbs out"]);
}

#[cfg(unix)]
#[test]
fn a_symlinked_directory_inside_the_output_is_not_followed() {
    let d = Dir::new();
    std::fs::create_dir_all(d.path("out")).unwrap();
    std::fs::create_dir_all(d.path("elsewhere")).unwrap();
    std::os::unix::fs::symlink(d.path("elsewhere"), d.path("out/link")).unwrap();
    d.write("s.ron", &save_as("link/x.png"));
    refused(&d.run(&["run", "s.ron", "--out", "out"]), &["save", "symbolic link"]);
    assert!(!d.path("elsewhere/x.png").exists());
}

#[test]
fn a_recipe_may_not_write_what_it_reads_nor_two_nodes_one_file() {
    let d = Dir::new();
    // with the output directory the recipe's own, `in.png` is an input
    d.write("self.ron", &save_as("in.png"));
    refused(&d.run(&["run", "self.ron", "--out", "."]), &["save", "overwrite", "input of node `img`"]);
    let sites = r#"Recipe(version: 2, nodes: {
        "c": Crack(width: 64, height: 64, seed: 1, scales: [(sites: 15, crack_width: 2.0)]),
        "sites": SaveSites(pattern: "c", path: "sites.ron"),
    }, outputs: ["sites"])"#;
    d.write("sites.ron", sites);
    let before = std::fs::read_to_string(d.path("sites.ron")).unwrap();
    refused(&d.run(&["run", "sites.ron", "--out", "."]), &["sites", "the recipe itself"]);
    assert_eq!(std::fs::read_to_string(d.path("sites.ron")).unwrap(), before, "the recipe was overwritten");

    let two = r#"Recipe(version: 2, nodes: {
        "img": LoadImage(path: "in.png"),
        "a": SaveImage(image: "img", path: "same.png"),
        "b": SaveImage(image: "img", path: "./same.png"),
    }, outputs: ["a", "b"])"#;
    d.write("two.ron", two);
    refused(&d.run(&["check", "two.ron"]), &["node `b`", "node `a` writes same.png too"]);
}

#[cfg(unix)]
#[test]
fn directories_fifos_and_devices_as_inputs_are_refused_by_type() {
    let d = Dir::new();
    std::fs::create_dir_all(d.path("adir.png")).unwrap();
    let fifo = d.path("fifo.png");
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let load = |p: &str| {
        format!(
            r#"Recipe(version: 2, nodes: {{ "img": LoadImage(path: "{p}"), "s": SaveImage(image: "img", path: "o.png") }}, outputs: ["s"])"#
        )
    };
    for (file, kind) in [("adir.png", "is a directory"), ("fifo.png", "is a FIFO"), ("/dev/zero", "is a device")] {
        d.write("r.ron", &load(file));
        let t0 = Instant::now();
        refused(&d.run(&["check", "r.ron"]), &["img", kind]);
        assert!(t0.elapsed() < Duration::from_secs(10));
    }
    // the recipe itself
    refused(&d.run(&["check", "/dev/zero"]), &["is a device"]);
    refused(&d.run(&["check", "adir.png"]), &["is a directory"]);
    let o = d.run(&["inspect", "fifo.png"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("FIFO"), "{}", stderr(&o));
}

/// A two-image stack (1 view, 2 lights) of 2 x 2 grey EXRs with values `a`, `b`.
fn write_stack(d: &Dir, a: f32, b: f32) {
    use meso_nodes::formats::encode_exr;
    use meso_nodes::Image;
    std::fs::create_dir_all(d.path("stack")).unwrap();
    for (f, v) in [("l0.exr", a), ("l1.exr", b)] {
        let img = Image::from_data(2, 2, 3, vec![v; 12]);
        std::fs::write(d.path("stack").join(f), encode_exr(&img).unwrap()).unwrap();
    }
    d.write(
        "stack/manifest.ron",
        r#"(images: [
            (file: "l0.exr", view: (theta_deg: 0.0, phi_deg: 0.0), light: (theta_deg: 0.0, phi_deg: 0.0)),
            (file: "l1.exr", view: (theta_deg: 0.0, phi_deg: 0.0), light: (theta_deg: 30.0, phi_deg: 0.0)),
        ])"#,
    );
}

#[test]
fn image_stack_members_are_in_the_cache_key() {
    let d = Dir::empty();
    write_stack(&d, 0.25, 0.5);
    d.write(
        "r.ron",
        r#"Recipe(version: 2, nodes: {
            "b": LoadBtf(path: "stack/manifest.ron"),
            "save": SaveBtf(btf: "b", path: "b.btf"),
        }, outputs: ["save"])"#,
    );
    let run = || {
        let o = d.run(&["run", "r.ron", "--json", "--out", "out"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        (common::statuses(&v), std::fs::read(d.path("out/b.btf")).unwrap())
    };
    let (s1, b1) = run();
    assert!(s1.iter().all(|(_, s)| s == "ran"), "{s1:?}");
    let (s2, _) = run();
    assert!(s2.iter().all(|(_, s)| s == "cached"), "{s2:?}");
    // edit one member only: the manifest is unchanged
    write_stack(&d, 0.25, 0.75);
    let (s3, b3) = run();
    assert_eq!(s3.iter().find(|(n, _)| n == "b").unwrap().1, "ran", "an edited member left the node cached");
    assert_ne!(b1, b3, "the saved BTF still holds the old member");

    #[cfg(unix)]
    {
        std::fs::remove_file(d.path("stack/l1.exr")).unwrap();
        assert!(std::process::Command::new("mkfifo").arg(d.path("stack/l1.exr")).status().unwrap().success());
        let t0 = Instant::now();
        refused(&d.run(&["run", "r.ron", "--out", "out"]), &["member", "is a FIFO"]);
        assert!(t0.elapsed() < Duration::from_secs(10));
        std::fs::remove_file(d.path("stack/l1.exr")).unwrap();
        std::os::unix::fs::symlink("/dev/zero", d.path("stack/l1.exr")).unwrap();
        refused(&d.run(&["run", "r.ron", "--out", "out"]), &["member", "is a device"]);
    }
}

/// A 2 x 2 EXR whose data window claims `w x h` pixels (a few hundred bytes).
fn lying_exr(w: i32, h: i32) -> Vec<u8> {
    let img = meso_nodes::Image::from_data(2, 2, 1, vec![0.5; 4]);
    let mut b = meso_nodes::formats::encode_exr(&img).unwrap();
    let key = b"dataWindow\0box2i\0";
    let at = b.windows(key.len()).position(|k| k == key).unwrap() + key.len() + 4;
    for (i, v) in [0, 0, w - 1, h - 1].iter().enumerate() {
        b[at + 4 * i..at + 4 * i + 4].copy_from_slice(&v.to_le_bytes());
    }
    b
}

#[test]
fn a_small_exr_claiming_ten_billion_pixels_is_an_error_not_an_abort() {
    let d = Dir::empty();
    std::fs::write(d.path("lie.exr"), lying_exr(100_000, 100_000)).unwrap();
    d.write(
        "r.ron",
        r#"Recipe(version: 2, nodes: { "img": LoadImage(path: "lie.exr"), "s": SaveImage(image: "img", path: "o.png") }, outputs: ["s"])"#,
    );
    let o = d.run(&["run", "r.ron", "--out", "out"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("100000 x 100000"), "{}", stderr(&o));
    let o = d.run(&["inspect", "lie.exr"]);
    assert_ne!(o.status.code(), None, "inspect was killed by a signal: {}", stderr(&o));
}

#[test]
fn sizes_past_the_memory_budget_are_one_line_errors_naming_the_node() {
    let d = Dir::empty();
    let synth = r#"Recipe(version: 2, nodes: {
        "big": Synth(width: 20000, height: 20000, brdf: Lambertian(albedo: (0.5, 0.5, 0.5))),
        "r": Render(btf: "big", width: 8, height: 8, shape: Plane, view: (theta_deg: 0.0, phi_deg: 0.0),
                    lights: [(direction: (theta_deg: 0.0, phi_deg: 0.0), intensity: 1.0)]),
    }, outputs: ["r"])"#;
    d.write("s.ron", synth);
    let o = d.run(&["run", "s.ron", "--quiet", "--memory-budget", "1GiB", "--out", "out"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("node `big` (Synth) failed: Synth:") && err.contains("memory budget of 1.00 GiB"), "{err}");

    for w in ["1000000000", "18446744073709551615"] {
        d.write("w.ron", &synth.replace("width: 20000, height: 20000", &format!("width: {w}, height: {w}")));
        let o = d.run(&["run", "w.ron", "--quiet", "--memory-budget", "1GiB", "--out", "out"]);
        assert!(matches!(o.status.code(), Some(1 | 2)), "{}", stderr(&o));
        assert!(!stderr(&o).contains("capacity overflow"), "{}", stderr(&o));
    }

    let render = r#"Recipe(version: 2, nodes: {
        "b": Synth(width: 4, height: 4, brdf: Lambertian(albedo: (0.5, 0.5, 0.5)), views: Rings(rings: 1, max_theta_deg: 30.0), lights: Rings(rings: 1, max_theta_deg: 30.0)),
        "r": Render(btf: "b", width: 100000, height: 100000, shape: Plane, view: (theta_deg: 0.0, phi_deg: 0.0),
                    lights: [(direction: (theta_deg: 0.0, phi_deg: 0.0), intensity: 1.0)]),
    }, outputs: ["r"])"#;
    d.write("r.ron", render);
    refused(&d.run(&["check", "r.ron"]), &["node `r`", "100000 x 100000"]);

    // each Compare is three times as wide as its inputs: 4 * 3^25 pixels
    let mut nodes = vec![
        r#""img": Synth(width: 4, height: 4, brdf: Lambertian(albedo: (0.5, 0.5, 0.5)), views: Rings(rings: 1, max_theta_deg: 30.0), lights: Rings(rings: 1, max_theta_deg: 30.0))"#.to_string(),
        r#""c0": Render(btf: "img", width: 4, height: 4, shape: Plane, view: (theta_deg: 0.0, phi_deg: 0.0), lights: [(direction: (theta_deg: 0.0, phi_deg: 0.0), intensity: 1.0)])"#.to_string(),
    ];
    for i in 1..=25 {
        nodes.push(format!(r#""c{i}": Compare(reference: "c{}.image", result: "c{}.image")"#, i - 1, i - 1));
    }
    d.write("c.ron", &format!("Recipe(version: 2, nodes: {{ {} }}, outputs: [\"c25\"])", nodes.join(",\n")));
    let o = d.run(&["run", "c.ron", "--quiet", "--memory-budget", "256MiB", "--no-cache", "--out", "out"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("(Compare) failed: Compare:") && err.contains("memory budget of 256.00 MiB"), "{err}");
}

#[test]
fn psnr_is_infinite_for_identical_images_and_absent_for_a_black_reference() {
    let d = Dir::empty();
    d.png("a.png", 4, 4, 3);
    image::RgbImage::new(4, 4).save(d.path("black.png")).unwrap();
    image::RgbImage::from_pixel(4, 4, image::Rgb([255, 255, 255])).save(d.path("white.png")).unwrap();
    let recipe = r#"Recipe(version: 2, nodes: {
        "a": LoadImage(path: "a.png"), "k": LoadImage(path: "black.png"), "w": LoadImage(path: "white.png"),
        "same": Compare(reference: "a", result: "a"),
        "black": Compare(reference: "k", result: "k"),
        "bw": Compare(reference: "k", result: "w"),
    }, outputs: ["same", "black", "bw"])"#;
    d.write("p.ron", recipe);
    // JSON has no infinity: the expectation file writes it as "inf"
    let o = d.run(&["run", "p.ron", "--quiet", "--write-expected", "exp.json", "--out", "out"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.path("exp.json")).unwrap()).unwrap();
    assert_eq!(v["same"]["rmse"], 0.0);
    assert_eq!(v["same"]["psnr_db"], "inf", "{}", v["same"]);
    assert!(v["black"].get("psnr_db").is_none(), "{}", v["black"]);
    assert!(v["bw"].get("psnr_db").is_none(), "{}", v["bw"]);
    assert!(v["bw"]["rmse"].as_f64().unwrap() > 0.99, "{}", v["bw"]);
}

#[test]
fn parameters_and_arguments_out_of_range_are_refused() {
    let d = Dir::new();
    for args in [
        &["run", "r.ron", "--threads", "0"][..],
        &["run", "r.ron", "--threads", "100000"],
        &["run", "r.ron", "--check", "x.json", "--check-tolerance", "NaN"],
        &["run", "r.ron", "--check", "x.json", "--check-tolerance", "-1"],
    ] {
        let o = d.run(args);
        assert_eq!(o.status.code(), Some(2), "{args:?} accepted: {}", stderr(&o));
        assert!(!d.path("out/r/copy.png").exists(), "{args:?} ran");
    }
    let o = d.run(&["run", "r.ron", "--threads", "2", "--quiet", "--out", "t"]);
    assert!(o.status.success(), "{}", stderr(&o));

    let base = |nodes: &str, outputs: &str| format!("Recipe(version: 2, nodes: {{ {nodes} }}, outputs: [{outputs}])");
    let synth = r#""b": Synth(width: 4, height: 4, brdf: Lambertian(albedo: (0.5, 0.5, 0.5)), views: Rings(rings: 1, max_theta_deg: 30.0), lights: Rings(rings: 1, max_theta_deg: 30.0))"#;
    let cases = [
        (base(synth, r#""b.metrcs""#), vec!["no output `metrcs`"]),
        (
            base(&format!(r#"{synth}, "f": Factorize(btf: "b", method: Global(rank: Fixed(0)))"#), r#""f""#),
            vec!["node `f`", "rank must be at least 1"],
        ),
        (
            base(
                &format!(
                    r#"{synth}, "a": Align(btf: "b"), "f": FactorizeAligned(btf: "b", frames: "a.frames", rank: 2, fit: (iterations: 1000000000, cg_iterations: 8))"#
                ),
                r#""f""#,
            ),
            vec!["node `f`", "iterations must be at most"],
        ),
        (
            base(
                &synth.replace("max_theta_deg: 30.0), lights", "max_theta_deg: 30.0), exposure: 1e308, lights"),
                r#""b""#,
            ),
            vec!["exposure"],
        ),
        (base(&synth.replace("albedo: (0.5, 0.5, 0.5)", "albedo: (1e308, 0.5, 0.5)"), r#""b""#), vec!["albedo"]),
        (base(&synth.replace("\"b\"", "\"b\\u{1b}[31mred\""), r#""x""#), vec!["control characters", "\\u{1b}"]),
    ];
    for (recipe, words) in cases {
        d.write("bad.ron", &recipe);
        let o = d.run(&["check", "bad.ron"]);
        refused(&o, &words);
        assert!(!stderr(&o).contains('\u{1b}'), "a raw escape reached the terminal: {}", stderr(&o));
    }
}

/// `n` SaveImage nodes writing `in.png` to distinct files, and one more
/// writing the first one's file again if `clash`.
fn writers(n: usize, clash: bool) -> String {
    let mut s = String::from("Recipe(version: 2, nodes: {\n\"img\": LoadImage(path: \"in.png\"),\n");
    for i in 0..n {
        s += &format!("\"w{i}\": SaveImage(image: \"img\", path: \"o/{i}.png\"),\n");
    }
    if clash {
        s += "\"again\": SaveImage(image: \"img\", path: \"o/0.png\"),\n";
    }
    s += "}, outputs: [\"w0\"])";
    s
}

#[test]
fn huge_graphs_validate_without_overflowing_the_stack() {
    let d = Dir::new();
    let n = 100_000;
    let mut s = String::from("Recipe(version: 2, nodes: {\n\"n0\": LoadImage(path: \"in.png\"),\n");
    for i in 1..n {
        s += &format!("\"n{i}\": Compare(reference: \"n{}\", result: \"n0\"),\n", i - 1);
    }
    s += &format!("}}, outputs: [\"n{}.metrics\"])", n - 1);
    d.write("chain.ron", &s);
    let t0 = Instant::now();
    let o = d.run(&["check", "chain.ron"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("100000 nodes"));
    // linear: the test profile is slower than release, so only a generous bound
    assert!(t0.elapsed() < Duration::from_secs(60), "100k nodes took {:?}", t0.elapsed());
    let o = d.run(&["graph", "chain.ron", "--no-cache"]);
    assert!(o.status.success(), "{}", stderr(&o));

    // a cycle through the whole chain is found and named
    d.write(
        "cycle.ron",
        &s.replace("\"n1\": Compare(reference: \"n0\"", &format!("\"n1\": Compare(reference: \"n{}\"", n - 1)),
    );
    refused(&d.run(&["check", "cycle.ron"]), &["cycle: n1 -> n2 -> n3"]);

    // many writers: the duplicate-path check is linear too
    d.write("writers.ron", &writers(50_000, false));
    let o = d.run(&["check", "writers.ron"]);
    assert!(o.status.success(), "{}", stderr(&o));
    d.write("writers.ron", &writers(50_000, true));
    refused(&d.run(&["check", "writers.ron"]), &["node `again`", "node `w0` writes o/0.png too"]);
}

#[test]
fn sweeps_are_bounded_by_the_nodes_they_create() {
    let d = Dir::new();
    let values: Vec<String> = (0..1000).map(|i| i.to_string()).collect();
    let templates: Vec<String> =
        (0..200).map(|t| format!(r#""t{t}": Compare(reference: "img", result: "img")"#)).collect();
    let recipe = format!(
        r#"Recipe(version: 2, nodes: {{
        "img": LoadImage(path: "in.png"),
        "s": Sweep(grid: {{ "v": [{}] }}, nodes: {{ {} }}),
    }}, outputs: ["img"])"#,
        values.join(", "),
        templates.join(", ")
    );
    d.write("sweep.ron", &recipe);
    let t0 = Instant::now();
    refused(&d.run(&["check", "sweep.ron"]), &["node `s`", "more than 100000 nodes"]);
    assert!(t0.elapsed() < Duration::from_secs(20), "{:?}", t0.elapsed());
}

#[test]
fn a_huge_parameter_makes_a_short_error() {
    let d = Dir::new();
    let long = "x".repeat(20 << 20);
    d.write("long.ron", &save_as(&format!("{long}.png")).replace("in.png", &format!("{long}.png")));
    let o = d.run(&["check", "long.ron"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(o.stderr.len() < 64 << 10, "{} bytes of error", o.stderr.len());
    let err = stderr(&o);
    assert!(err.contains("bytes in all") && err.contains("input file"), "{}", &err[..err.len().min(2000)]);
}
