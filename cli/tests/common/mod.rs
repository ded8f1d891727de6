//! Fixtures shared by the `meso` binary's integration tests (`cli.rs`,
//! `faults.rs`, `watch_analogy.rs`): a temporary working directory with a small recipe, image
//! writers, and ways to run the binary in it.
// Each test crate compiles this module on its own and uses part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn meso() -> Command {
    Command::new(env!("CARGO_BIN_EXE_meso"))
}

/// Loads `in.png` and saves it as PNG and EXR.
pub const RECIPE: &str = r#"Recipe(
    version: 2,
    nodes: {
        "img": LoadImage(path: "in.png"),
        "png": SaveImage(image: "img", path: "copy.png"),
        "exr": SaveImage(image: "img.image", path: "copy.exr"),
    },
    outputs: ["png", "exr"],
)"#;

/// A temporary working directory for `meso`, removed on drop.
pub struct Dir {
    pub dir: tempfile::TempDir,
}

impl Dir {
    /// With an 8 x 4 `in.png` and [`RECIPE`] as `r.ron`.
    pub fn new() -> Self {
        let d = Self::empty();
        d.png("in.png", 8, 4, 0);
        d.write("r.ron", RECIPE);
        d
    }
    pub fn empty() -> Self {
        Self { dir: tempfile::tempdir().unwrap() }
    }
    pub fn root(&self) -> &Path {
        self.dir.path()
    }
    pub fn path(&self, p: &str) -> PathBuf {
        self.dir.path().join(p)
    }
    pub fn write(&self, p: &str, text: &str) {
        std::fs::write(self.path(p), text).unwrap();
    }
    /// An RGB PNG whose pixel values depend on `seed` (smooth, compresses well).
    pub fn png(&self, p: &str, w: u32, h: u32, seed: u8) {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x * 30) as u8 ^ seed, (y * 60) as u8, seed.wrapping_mul(7).wrapping_add(x as u8)])
        });
        img.save(self.path(p)).unwrap();
    }
    /// An RGB PNG of xorshift noise: incompressible, so its copies (PNG and
    /// f32 EXR) are about as large as the raw pixels.
    pub fn noise_png(&self, p: &str, w: u32, h: u32, seed: u32) {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        let img = image::RgbImage::from_fn(w, h, |_, _| {
            let mut next = || {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s >> 24) as u8
            };
            image::Rgb([next(), next(), next()])
        });
        img.save(self.path(p)).unwrap();
    }
    /// `meso args` in this directory.
    pub fn run(&self, args: &[&str]) -> Output {
        meso().current_dir(self.dir.path()).args(args).output().unwrap()
    }
    /// `meso args` under a file size limit of `kib` KiB with SIGXFSZ
    /// ignored, so writes past the limit fail with EFBIG as a full disk
    /// fails with ENOSPC.
    pub fn run_limited(&self, kib: u64, args: &[&str]) -> Output {
        Command::new("bash")
            .current_dir(self.dir.path())
            .arg("-c")
            .arg(format!("trap '' XFSZ; ulimit -f {kib}; exec \"$0\" \"$@\""))
            .arg(env!("CARGO_BIN_EXE_meso"))
            .args(args)
            .output()
            .unwrap()
    }
}

/// Every file in `dir` by name, hidden temporaries included (so a leftover
/// half-written file would show), with its bytes; empty if `dir` is missing.
pub fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let Ok(rd) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut v: Vec<(String, Vec<u8>)> = rd
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()))
        .collect();
    v.sort();
    v
}

/// Node name and status of every node in a `--json` report, in report order.
pub fn statuses(v: &serde_json::Value) -> Vec<(String, String)> {
    v["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| (n["name"].as_str().unwrap().to_string(), n["status"].as_str().unwrap().to_string()))
        .collect()
}

/// FNV-1a, an independent content fingerprint for comparing outputs.
pub fn fnv(b: &[u8]) -> u64 {
    b.iter().fold(0xcbf29ce484222325u64, |h, &x| (h ^ x as u64).wrapping_mul(0x100000001b3))
}

/// A running `meso watch` whose stdout lines arrive through a channel, so a
/// test waits for each build with a deadline instead of blocking forever.
pub struct Watch {
    pub child: std::process::Child,
    lines: std::sync::mpsc::Receiver<String>,
    deadline: std::time::Instant,
}

impl Watch {
    /// Starts `meso` with `args` in `dir`; every line must come within `timeout` of now.
    pub fn spawn(dir: &Path, args: &[&str], timeout: std::time::Duration) -> Self {
        use std::io::{BufRead, BufReader};
        use std::process::Stdio;
        let mut child =
            meso().current_dir(dir).args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        let (tx, lines) = std::sync::mpsc::channel();
        let stdout = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                if tx.send(line.unwrap()).is_err() {
                    break;
                }
            }
        });
        Self { child, lines, deadline: std::time::Instant::now() + timeout }
    }

    /// The next stdout line; kills the process and fails when the deadline passes.
    pub fn next_line(&mut self) -> String {
        match self.lines.recv_timeout(self.deadline.saturating_duration_since(std::time::Instant::now())) {
            Ok(l) => l,
            Err(e) => {
                let _ = self.child.kill();
                panic!("watch gave no line in time: {e}");
            }
        }
    }

    /// Waits up to ten seconds for the process to exit on its own (after
    /// `--max-rebuilds`) and returns whether it succeeded.
    pub fn wait_exit(&mut self) -> bool {
        let t0 = std::time::Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status.success();
            }
            if t0.elapsed() > std::time::Duration::from_secs(10) {
                let _ = self.child.kill();
                panic!("watch did not stop after --max-rebuilds");
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }
}
