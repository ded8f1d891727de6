//! Zip archives (UBO2003/ATRIUM/UTIA angle-named images) and image stacks
//! (RON manifest). The first byte picks which: even, the rest is a zip file;
//! odd, the rest is a manifest beside a directory of small valid images
//! (`a.png`, `b.png`, `c.exr`, a 1x1 and a 2x1 image), so the fuzzer works
//! on the manifest and the assembly of the BTF rather than on decoding.
//! Readers take paths, so the bytes go through a per-process file in the
//! temp directory. The memory budget is 64 MiB.
#![no_main]

use libfuzzer_sys::fuzz_target;
use meso_nodes::formats::{encode_exr, encode_png, read_angle_archive, read_image_stack, ArchiveOptions, PngOptions};
use meso_nodes::Image;
use std::path::PathBuf;
use std::sync::OnceLock;

static DIR: OnceLock<PathBuf> = OnceLock::new();

fn dir() -> &'static PathBuf {
    DIR.get_or_init(|| {
        let base = if std::path::Path::new("/dev/shm").is_dir() { PathBuf::from("/dev/shm") } else { std::env::temp_dir() };
        let d = base.join(format!("meso-fuzz-archive-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let one = Image::from_data(1, 1, 3, vec![0.25, 0.5, 0.75]);
        let two = Image::from_data(2, 1, 3, vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
        std::fs::write(d.join("a.png"), encode_png(&one, &PngOptions::default()).unwrap()).unwrap();
        std::fs::write(d.join("b.png"), encode_png(&one, &PngOptions::linear16()).unwrap()).unwrap();
        std::fs::write(d.join("c.exr"), encode_exr(&one).unwrap()).unwrap();
        std::fs::write(d.join("d.exr"), encode_exr(&two).unwrap()).unwrap();
        d
    })
}

fuzz_target!(|data: &[u8]| {
    let Some((&sel, bytes)) = data.split_first() else { return };
    let opts = ArchiveOptions { budget_bytes: 64 << 20, ..ArchiveOptions::default() };
    let d = dir();
    if sel & 1 == 0 {
        let path = d.join("input.zip");
        std::fs::write(&path, bytes).unwrap();
        let _ = read_angle_archive(&path, &opts);
    } else {
        let path = d.join("manifest.ron");
        std::fs::write(&path, bytes).unwrap();
        let _ = read_image_stack(&path, &opts);
    }
});
