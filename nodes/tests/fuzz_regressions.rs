//! Inputs the fuzzers (fuzz/, docs/fuzzing.md) found crashing, the seed
//! corpora and the fuzzers' minimized corpora, replayed through the same
//! calls as the fuzz targets. A crasher must now be a clear error (or, where
//! the input was valid, the right result); a seed must still be read; a
//! corpus input may give any result but must not panic.
//!
//! Files live in `tests/fuzz_regressions/<target>/` (crashers),
//! `../fuzz/seeds/<target>/` (valid seeds) and `tests/fuzz_corpus/<target>/`
//! (the output of `cargo fuzz cmin`, see docs/fuzzing.md). To add a
//! crasher, copy it from `fuzz/artifacts/<target>/` into the first directory.

use meso_engine::{recipe, Registry};
use meso_nodes::formats::{
    decode_image_bytes, read_angle_archive, read_bdif_bytes, read_dfmf_bytes, read_fmf_bytes, read_image_stack,
    ArchiveOptions, FormatError, HdrOrientation, NegativePolicy, ReadOptions,
};
use meso_nodes::BtfSource;
use std::path::{Path, PathBuf};

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = match std::fs::read_dir(dir) {
        Ok(rd) => rd.map(|e| e.unwrap().path()).filter(|p| p.is_file()).collect(),
        Err(_) => Vec::new(),
    };
    v.sort();
    v
}

fn crashers(target: &str) -> Vec<PathBuf> {
    files(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz_regressions").join(target))
}

fn corpus(target: &str) -> Vec<PathBuf> {
    let found = files(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz_corpus").join(target));
    assert!(found.len() >= 10, "the minimized {target} corpus is missing");
    found
}

fn seeds(target: &str) -> Vec<PathBuf> {
    files(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/seeds").join(target))
}

/// The recipe target: load and validate with every node kind registered.
fn load_recipe(bytes: &[u8]) -> Result<(), String> {
    let mut reg = Registry::new();
    meso_nodes::register(&mut reg);
    let text = std::str::from_utf8(bytes).map_err(|e| e.to_string())?;
    recipe::load_str(&reg, Path::new("/nonexistent/fuzz/recipe.ron"), text).map(|_| ()).map_err(|e| e.to_string())
}

#[test]
fn recipe_crashers_are_errors_and_seeds_load() {
    let found = crashers("recipe");
    assert!(!found.is_empty(), "the recipe crashers are missing");
    for p in found {
        let msg = load_recipe(&std::fs::read(&p).unwrap()).expect_err(&p.display().to_string());
        assert!(!msg.is_empty());
        if p.file_name().unwrap().to_string_lossy().starts_with("crack-width") {
            // width 377547814851267063 x 256 overflowed the texel count
            assert!(msg.contains("texels") && msg.contains("max_texels"), "{}: {msg}", p.display());
        }
    }
    // the seeds are valid recipes whose input files do not exist beside the
    // fuzz target's made-up path: that must be the only complaint
    for p in seeds("recipe") {
        if let Err(e) = load_recipe(&std::fs::read(&p).unwrap()) {
            assert!(e.lines().all(|l| !l.contains("node `") || l.contains("does not exist")), "{}: {e}", p.display());
        }
    }
}

/// The btf target: every reader on the same bytes (a DFMF that loads is
/// decoded at its last texel); `Ok` if any accepted them.
fn read_btf(bytes: &[u8]) -> Result<(), Vec<FormatError>> {
    if let Ok(d) = read_dfmf_bytes(bytes) {
        let (v, l) = (d.views().len() - 1, d.lights().len() - 1);
        let mut out = vec![0f32; d.channels()];
        d.decode(v, l, d.width() - 1, d.height() - 1, &mut out);
        let _ = d.ranks();
    }
    let errs: Vec<FormatError> = [
        read_dfmf_bytes(bytes).map(|_| ()),
        read_bdif_bytes(bytes, 64 << 20).map(|_| ()),
        read_fmf_bytes(bytes).map(|_| ()),
    ]
    .into_iter()
    .filter_map(Result::err)
    .collect();
    if errs.len() == 3 {
        Err(errs)
    } else {
        Ok(())
    }
}

#[test]
fn btf_crashers_are_errors_and_seeds_read() {
    for p in crashers("btf") {
        assert!(read_btf(&std::fs::read(&p).unwrap()).is_err(), "{}", p.display());
    }
    let s = seeds("btf");
    assert!(s.len() >= 5, "seeds missing");
    for p in s {
        read_btf(&std::fs::read(&p).unwrap()).unwrap_or_else(|e| panic!("{}: {e:?}", p.display()));
    }
}

/// The image target: the first byte selects the options (as in fuzz/fuzz_targets/image.rs).
fn read_image(data: &[u8]) -> Result<(), FormatError> {
    let (&sel, bytes) = data.split_first().ok_or(FormatError::Unsupported("empty".into()))?;
    let opts = ReadOptions {
        srgb_8bit: sel & 1 != 0,
        srgb_16bit: sel & 2 != 0,
        keep_alpha: sel & 4 != 0,
        negative: match (sel >> 3) % 3 {
            0 => NegativePolicy::Keep,
            1 => NegativePolicy::Clamp,
            _ => NegativePolicy::Error,
        },
        hdr_orientation: if sel & 32 != 0 { HdrOrientation::BtfExtractor } else { HdrOrientation::Header },
    };
    decode_image_bytes(bytes, "fuzz", &opts).map(|_| ())
}

#[test]
fn image_crashers_are_errors_and_seeds_decode() {
    for p in crashers("image") {
        assert!(read_image(&std::fs::read(&p).unwrap()).is_err(), "{}", p.display());
    }
    for p in seeds("image") {
        read_image(&std::fs::read(&p).unwrap()).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    }
}

/// The archive target: selector byte, then a zip (even) or a manifest (odd)
/// beside the same small images the fuzz target writes.
fn read_archive(data: &[u8], dir: &Path) -> Result<meso_nodes::Btf, FormatError> {
    let (&sel, bytes) = data.split_first().ok_or(FormatError::Unsupported("empty".into()))?;
    let opts = ArchiveOptions { budget_bytes: 64 << 20, ..ArchiveOptions::default() };
    if sel & 1 == 0 {
        let path = dir.join("input.zip");
        std::fs::write(&path, bytes).unwrap();
        read_angle_archive(&path, &opts)
    } else {
        let path = dir.join("manifest.ron");
        std::fs::write(&path, bytes).unwrap();
        read_image_stack(&path, &opts)
    }
}

#[test]
fn archive_crashers_are_errors_and_seeds_read() {
    let d = archive_dir();
    let found = crashers("archive");
    assert!(!found.is_empty(), "the archive crashers are missing");
    for p in found {
        let r = read_archive(&std::fs::read(&p).unwrap(), d.path());
        if p.file_name().unwrap().to_string_lossy().starts_with("negative-zero-phi") {
            // views (0, -0) and (0, 0) are one direction: a 1 view x 2 light BTF
            let b = r.unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert_eq!((b.views().len(), b.lights().len()), (1, 2));
        } else {
            assert!(r.is_err(), "{}", p.display());
        }
    }
    for p in seeds("archive") {
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        let r = read_archive(&std::fs::read(&p).unwrap(), d.path());
        if name.contains("mixed_sizes") {
            let e = r.unwrap_err().to_string();
            assert!(e.contains("differs from the first image"), "{name}: {e}");
        } else {
            r.unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }
}

/// The stack images the archive target writes beside its manifests.
fn archive_dir() -> tempfile::TempDir {
    use meso_nodes::formats::{encode_exr, encode_png, PngOptions};
    use meso_nodes::Image;
    let d = tempfile::tempdir().unwrap();
    let one = Image::from_data(1, 1, 3, vec![0.25, 0.5, 0.75]);
    let two = Image::from_data(2, 1, 3, vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
    std::fs::write(d.path().join("a.png"), encode_png(&one, &PngOptions::default()).unwrap()).unwrap();
    std::fs::write(d.path().join("b.png"), encode_png(&one, &PngOptions::linear16()).unwrap()).unwrap();
    std::fs::write(d.path().join("c.exr"), encode_exr(&one).unwrap()).unwrap();
    std::fs::write(d.path().join("d.exr"), encode_exr(&two).unwrap()).unwrap();
    d
}

/// Every input of a minimized corpus through `read`: any result, no panic
/// (a panic names the input).
fn replay(target: &str, read: impl Fn(&[u8])) {
    for p in corpus(target) {
        let bytes = std::fs::read(&p).unwrap();
        if std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read(&bytes))).is_err() {
            panic!("{target} corpus input {} panicked", p.display());
        }
    }
}

#[test]
fn the_recipe_corpus_loads_or_fails_without_panicking() {
    replay("recipe", |b| {
        let _ = load_recipe(b);
    });
}

#[test]
fn the_btf_corpus_reads_or_fails_without_panicking() {
    replay("btf", |b| {
        let _ = read_btf(b);
    });
}

#[test]
fn the_image_corpus_decodes_or_fails_without_panicking() {
    replay("image", |b| {
        let _ = read_image(b);
    });
}

#[test]
fn the_archive_corpus_reads_or_fails_without_panicking() {
    let d = archive_dir();
    replay("archive", |b| {
        let _ = read_archive(b, d.path());
    });
}
