//! EXR headers: the bytes after the magic number go to both EXR paths of
//! Meso, the format reader (`decode_image_bytes`) and the file check that
//! `LoadImage` and `meso inspect` run before decoding
//! (`check_image_file`, header only). A header may claim any size; the
//! readers must refuse what exceeds the image limit without allocating it
//! (libFuzzer's `-rss_limit_mb` turns an allocation into a crash).
#![no_main]

use libfuzzer_sys::fuzz_target;
use meso_nodes::formats::{check_image_file, decode_image_bytes, ReadOptions, MAX_IMAGE_BYTES};

const MAGIC: [u8; 4] = [0x76, 0x2f, 0x31, 0x01];

fuzz_target!(|data: &[u8]| {
    // the magic number is fixed, so every input is parsed as EXR
    let mut bytes = MAGIC.to_vec();
    bytes.extend_from_slice(data.strip_prefix(&MAGIC[..]).unwrap_or(data));
    let _ = decode_image_bytes(&bytes, "fuzz.exr", &ReadOptions::default());
    let path = std::env::temp_dir().join(format!("meso-fuzz-exr-{}.exr", std::process::id()));
    std::fs::write(&path, &bytes).unwrap();
    let _ = check_image_file(&path, MAX_IMAGE_BYTES);
});
