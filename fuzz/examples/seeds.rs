//! Writes the seed corpora of the fuzz targets into `fuzz/seeds/<target>/`
//! from Meso's own writers: small valid DFMF, BDIF and FMF files, angle-named
//! zip archives and image-stack manifests, PNG/JPEG/EXR/HDR images, and the
//! shipped recipes. Run from `fuzz/`: `cargo run --example seeds`.

use meso_nodes::btf::{Btf, Sampling};
use meso_nodes::formats::{
    encode_bdif, encode_dfmf, encode_exr, encode_png, BtfMeta, ColorModel, DfmfChannel, DfmfParts, Factors,
    PngOptions, Scalar,
};
use meso_nodes::rng::Rng;
use meso_nodes::Image;
use std::io::Write;
use std::path::{Path, PathBuf};

fn put(dir: &Path, name: &str, bytes: &[u8]) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join(name), bytes).unwrap();
}

fn values(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.f64() as f32).collect()
}

fn parts(w: usize, h: usize, ks: &[(usize, Scalar)], model: ColorModel, seed: u64) -> DfmfParts {
    let mut rng = Rng::new(seed);
    let (views, lights) = (Sampling::rings(1, 30.0), Sampling::rings(1, 45.0));
    let rows = views.len() * lights.len();
    let channels = ks
        .iter()
        .map(|&(k, scalar)| DfmfChannel {
            scalar,
            k,
            singular: (0..k).map(|i| 2.0 / (i + 1) as f64).collect(),
            u: Factors::F32(values(&mut rng, rows * k)),
            sv: Factors::F32(values(&mut rng, w * h * k)),
        })
        .collect();
    let mut p = DfmfParts::new(w, h, views, lights, channels);
    p.color_model = model;
    p
}

fn small_btf(w: usize, h: usize, c: usize, seed: u64) -> Btf {
    let (views, lights) = (Sampling::rings(1, 30.0), Sampling::rings(1, 45.0));
    let n = c * w * h * views.len() * lights.len();
    // quarter steps are exact in f16, as BDIF stores them
    let mut rng = Rng::new(seed);
    let data = (0..n).map(|_| rng.below(16) as f32 / 4.0).collect();
    Btf::from_data(w, h, c, views, lights, data).unwrap()
}

/// An FMF file (§5) built from a BDIF file's meta and direction table:
/// same common header under the FMF signature, no rotations, f32 factors.
fn fmf_from_bdif(bdif: &[u8], extended: bool, c: usize, rows: usize, cols: usize, k: usize) -> Vec<u8> {
    let sig = 10; // "!BDIF06R2!"
    let meta = u32::from_le_bytes(bdif[sig..sig + 4].try_into().unwrap()) as usize;
    let mut at = sig + meta;
    let v = u32::from_le_bytes(bdif[at..at + 4].try_into().unwrap()) as usize;
    at += 4 + 8 * v;
    let l = u32::from_le_bytes(bdif[at..at + 4].try_into().unwrap()) as usize;
    at += v * (4 + 8 * l) + 8; // light lists, width, height
    let mut out = Vec::new();
    out.extend_from_slice(if extended { b"!FMF12FCER" } else { b"!FMF06FCR" });
    out.extend_from_slice(&bdif[sig..at]);
    out.extend_from_slice(&0u32.to_le_bytes()); // rotations
    if extended {
        out.push(2);
        out.extend_from_slice(&1u32.to_le_bytes()); // dynamic range reduction
        out.extend_from_slice(&2u32.to_le_bytes());
        out.extend_from_slice(&1u32.to_le_bytes());
        out.extend_from_slice(&[0, 60, 0, 64]); // f16 1.0, 2.0
    }
    out.extend_from_slice(&(k as u32).to_le_bytes());
    out.push(4);
    out.extend_from_slice(&(k as u32).to_le_bytes());
    out.extend_from_slice(&((c * rows) as u32).to_le_bytes());
    out.extend_from_slice(&(cols as u32).to_le_bytes());
    let n = k + c * rows * k + cols * k;
    for i in 0..n {
        out.extend_from_slice(&(0.5 + (i % 7) as f32 / 8.0).to_le_bytes());
    }
    out
}

fn image(w: usize, h: usize, c: usize, seed: u64) -> Image {
    let mut rng = Rng::new(seed);
    Image::from_data(w, h, c, values(&mut rng, w * h * c))
}

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let raw: Vec<u8> = (0..w * h).flat_map(|i| [(i * 37 % 256) as u8, 100, 30]).collect();
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
        .encode(&raw, w, h, image::ExtendedColorType::Rgb8)
        .unwrap();
    bytes
}

fn hdr(w: usize, h: usize) -> Vec<u8> {
    let px: Vec<image::Rgb<f32>> = (0..w * h).map(|i| image::Rgb([i as f32 * 0.25, 1.5, 0.01])).collect();
    let mut bytes = Vec::new();
    image::codecs::hdr::HdrEncoder::new(&mut bytes).encode(&px, w, h).unwrap();
    bytes
}

fn zip_of(entries: &[(String, Vec<u8>)], deflate: bool) -> Vec<u8> {
    let mut cur = std::io::Cursor::new(Vec::new());
    let mut z = zip::ZipWriter::new(&mut cur);
    let method = if deflate { zip::CompressionMethod::Deflated } else { zip::CompressionMethod::Stored };
    for (name, bytes) in entries {
        z.start_file(name.as_str(), zip::write::SimpleFileOptions::default().compression_method(method)).unwrap();
        z.write_all(bytes).unwrap();
    }
    z.finish().unwrap();
    cur.into_inner()
}

fn angle_entries(ext: &str, sep: char, encode: impl Fn(usize) -> Vec<u8>) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut i = 0;
    for (tv, pv) in [(0, 0), (30, 90)] {
        for (tl, pl) in [(0, 0), (45, 0), (45, 180)] {
            out.push((format!("tl{tl:03}{sep}pl{pl:03}{sep}tv{tv:03}{sep}pv{pv:03}.{ext}"), encode(i)));
            i += 1;
        }
    }
    out
}

fn main() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let seeds = root.join("seeds");

    // Bonn .btf
    let d = seeds.join("btf");
    for (name, ks, model) in [
        ("dfmf_f16_rgb", vec![(2, Scalar::F16); 3], ColorModel::Rgb),
        ("dfmf_mixed_yuv", vec![(1, Scalar::F16), (2, Scalar::F32), (1, Scalar::F64)], ColorModel::Yuv),
        ("dfmf_pca", vec![(2, Scalar::F32); 3], ColorModel::Pca),
        ("dfmf_model11", vec![(1, Scalar::F16); 3], ColorModel::YlogUdivYVdivY),
        ("dfmf_logrgb_gray", vec![(2, Scalar::F16)], ColorModel::LogRgb),
    ] {
        put(&d, &format!("{name}.btf"), &encode_dfmf(&parts(3, 2, &ks, model, 5)).unwrap());
    }
    let mut rotated = parts(2, 2, &[(1, Scalar::F16); 3], ColorModel::Rgb, 6);
    rotated.rotations = vec![[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]; 2];
    put(&d, "dfmf_rotations.btf", &encode_dfmf(&rotated).unwrap());
    let b3 = small_btf(3, 2, 3, 1);
    let bdif = encode_bdif(&b3, &BtfMeta::rgb()).unwrap();
    put(&d, "bdif_rgb.btf", &bdif);
    let b1 = small_btf(2, 2, 1, 2);
    put(&d, "bdif_gray.btf", &encode_bdif(&b1, &BtfMeta::with_channels(&["550nm"])).unwrap());
    let rows = b3.views().len() * b3.lights().len();
    put(&d, "fmf.btf", &fmf_from_bdif(&bdif, false, 3, rows, 6, 2));
    put(&d, "fmf_extended.btf", &fmf_from_bdif(&bdif, true, 3, rows, 6, 1));

    // feature images
    let d = seeds.join("image");
    let pre = |sel: u8, b: Vec<u8>| [vec![sel], b].concat();
    put(&d, "rgb8.png", &pre(1, encode_png(&image(3, 2, 3, 1), &PngOptions::default()).unwrap()));
    put(&d, "rgba8.png", &pre(5, encode_png(&image(2, 2, 4, 2), &PngOptions::default()).unwrap()));
    put(&d, "gray16.png", &pre(0, encode_png(&image(2, 3, 1, 3), &PngOptions::linear16()).unwrap()));
    put(&d, "graya16.png", &pre(6, encode_png(&image(2, 1, 2, 4), &PngOptions::linear16()).unwrap()));
    put(&d, "rgb.exr", &pre(8, encode_exr(&image(3, 2, 3, 5)).unwrap()));
    put(&d, "gray.exr", &pre(16, encode_exr(&image(2, 2, 1, 6)).unwrap()));
    let named = image(2, 2, 2, 7).with_names(["height", "mask"]);
    put(&d, "named.exr", &pre(4, encode_exr(&named).unwrap()));
    put(&d, "rgb.jpg", &pre(1, jpeg(8, 8)));
    put(&d, "rgb.hdr", &pre(0, hdr(3, 2)));
    put(&d, "rgb_atrium.hdr", &pre(32, hdr(2, 2)));

    // archives (selector byte 0) and stack manifests (selector byte 1)
    let d = seeds.join("archive");
    let png = |i: usize| encode_png(&image(2, 2, 3, i as u64), &PngOptions::default()).unwrap();
    let exr = |i: usize| encode_exr(&image(2, 1, 3, i as u64)).unwrap();
    put(&d, "ubo_png.zip", &pre(0, zip_of(&angle_entries("png", ' ', png), true)));
    put(&d, "utia_exr.zip", &pre(0, zip_of(&angle_entries("exr", '_', exr), false)));
    put(&d, "ubo_jpg.zip", &pre(0, zip_of(&angle_entries("jpg", ' ', |_| jpeg(2, 2)), true)));
    put(&d, "atrium_hdr.zip", &pre(0, zip_of(&angle_entries("hdr", ' ', |_| hdr(2, 2)), true)));
    let manifest = |files: &[&str]| {
        let mut s = String::from("(\n    srgb_8bit: Some(false),\n    images: [\n");
        for (i, f) in files.iter().enumerate() {
            let (vt, lt) = (if i < 2 { 0.0 } else { 30.0 }, if i % 2 == 0 { 0.0 } else { 45.0 });
            s.push_str(&format!(
                "        (file: \"{f}\", view: (theta_deg: {vt:.1}, phi_deg: 0.0), light: (theta_deg: {lt:.1}, phi_deg: 90.0)),\n"
            ));
        }
        s.push_str("    ],\n)\n");
        pre(1, s.into_bytes())
    };
    put(&d, "stack_png.ron", &manifest(&["a.png", "b.png", "a.png", "b.png"]));
    put(&d, "stack_exr.ron", &manifest(&["c.exr", "c.exr"]));
    put(&d, "stack_mixed_sizes.ron", &manifest(&["c.exr", "d.exr", "a.png", "c.exr"]));

    // EXR headers (the target fixes the magic number): plain, tiled-looking
    // multi-channel, and one whose data window claims 100000 x 100000
    let d = seeds.join("exr_header");
    put(&d, "rgb.exr", &encode_exr(&image(3, 2, 3, 5)).unwrap());
    put(&d, "gray.exr", &encode_exr(&image(2, 2, 1, 6)).unwrap());
    put(&d, "named.exr", &encode_exr(&named).unwrap());
    let mut lie = encode_exr(&image(2, 2, 1, 8)).unwrap();
    let key = b"dataWindow\0box2i\0";
    let at = lie.windows(key.len()).position(|k| k == key).unwrap() + key.len() + 4;
    for (i, v) in [0i32, 0, 99_999, 99_999].iter().enumerate() {
        lie[at + 4 * i..at + 4 * i + 4].copy_from_slice(&v.to_le_bytes());
    }
    put(&d, "window_100000.exr", &lie);

    // cache edits (op, file index, length, payload): swap, truncate, flip, delete
    let d = seeds.join("cache_dir");
    put(&d, "swap01", &[3, 0, 1, 1]);
    put(&d, "swap_nodes", &[3, 0, 1, 2, 3, 1, 1, 3]);
    put(&d, "truncate", &[1, 2, 1, 128]);
    put(&d, "flip", &[2, 1, 4, 200, 1, 10, 255]);
    put(&d, "delete", &[4, 0, 0]);
    put(&d, "overwrite", &[0, 3, 4, b'M', b'E', b'S', b'O']);
    put(&d, "none", &[]);

    // recipes: the shipped ones and the integration tests' small one
    let d = seeds.join("recipe");
    for entry in std::fs::read_dir(root.join("../graphs")).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "ron") {
            put(&d, p.file_name().unwrap().to_str().unwrap(), &std::fs::read(&p).unwrap());
        }
    }
    let tests = std::fs::read_to_string(root.join("../tests/tests.rs")).unwrap();
    for (i, chunk) in tests.split("r#\"").skip(1).enumerate() {
        if let Some((text, _)) = chunk.split_once("\"#") {
            if text.contains("Recipe(") {
                put(&d, &format!("tests_{i}.ron"), text.as_bytes());
            }
        }
    }
    println!("seeds written to {}", seeds.display());
}
