//! Header lies (issue 11): files whose headers claim sizes far beyond the
//! file, zero or negative dimensions, or mismatched component counts must be
//! a clear error, found without allocating what the header claims.
//!
//! This binary holds a single test so that the process's peak resident size
//! (`VmHWM` in /proc/self/status) measures only these readers: every case
//! claims gigabytes to terabytes, and the peak may grow by no more than
//! [`RSS_SLACK`] over the whole run. Budgets are set to `u64::MAX` where a
//! reader takes one, so that only the checks against the file's real length
//! (or the image size limit) stand between the claim and an allocation.

use meso_nodes::btf::{Btf, Sampling};
use meso_nodes::formats::{
    decode_image_bytes, encode_bdif, encode_dfmf, encode_exr, encode_png, read_angle_archive, read_bdif_bytes,
    read_dfmf_bytes, read_fmf_bytes, read_image_stack, ArchiveOptions, BtfMeta, DfmfChannel, DfmfParts, Factors,
    FormatError, PngOptions, ReadOptions, Scalar, MAX_IMAGE_BYTES,
};
use meso_nodes::Image;
use std::io::Write;

/// Peak resident growth allowed over all cases: the small files themselves,
/// error strings and allocator noise; every claim below is at least 4 GiB.
const RSS_SLACK: u64 = 64 << 20;

fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn le32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

fn put32(b: &mut [u8], at: usize, v: u32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

/// Offsets of the common Bonn header fields (bonn-btf.md §3) in `b`, whose
/// signature is `sig` bytes long.
struct Offsets {
    xml_len: usize,
    channel_count: usize,
    view_count: usize,
    first_light_count: usize,
    width: usize,
    height: usize,
    /// First byte after the texture size: rotations (DFMF/FMF) or the body.
    after: usize,
}

fn offsets(b: &[u8], sig: usize) -> Offsets {
    let meta = le32(b, sig) as usize;
    // size, version, 3 x 80 text, ppmm, rgb scale, cosine, then the xml length
    let xml_len = sig + 4 + 4 + 240 + 4 + 12 + 4;
    let channel_count = xml_len + 4 + le32(b, xml_len) as usize;
    let view_count = sig + meta;
    let v = le32(b, view_count) as usize;
    // per view: (theta, phi), its light count, its light list
    let first_light_count = view_count + 4 + 8;
    let l = le32(b, first_light_count) as usize;
    let width = view_count + 4 + v * (12 + 8 * l);
    Offsets { xml_len, channel_count, view_count, first_light_count, width, height: width + 4, after: width + 8 }
}

fn small_sampling() -> (Sampling, Sampling) {
    (Sampling::rings(1, 30.0), Sampling::rings(1, 45.0))
}

fn dfmf_bytes() -> Vec<u8> {
    let (views, lights) = small_sampling();
    let rows = views.len() * lights.len();
    let (w, h, k) = (3, 2, 2);
    let channels = (0..3)
        .map(|c| DfmfChannel {
            scalar: Scalar::F16,
            k,
            singular: vec![2.0, 1.0],
            u: Factors::F32((0..rows * k).map(|i| ((i + c) % 5) as f32 * 0.25).collect()),
            sv: Factors::F32((0..w * h * k).map(|i| ((i + c) % 3) as f32 * 0.5).collect()),
        })
        .collect();
    encode_dfmf(&DfmfParts::new(w, h, views, lights, channels)).unwrap()
}

fn bdif_bytes() -> Vec<u8> {
    let (views, lights) = small_sampling();
    let n = 3 * 3 * 2 * views.len() * lights.len();
    let btf = Btf::from_data(3, 2, 3, views, lights, (0..n).map(|i| (i % 8) as f32 * 0.25).collect()).unwrap();
    encode_bdif(&btf, &BtfMeta::rgb()).unwrap()
}

/// An FMF file (§5) with the BDIF file's meta and directions, f32 factors
/// and component counts `k1`, `k2`.
fn fmf_bytes(k1: u32, k2: u32) -> Vec<u8> {
    let bdif = bdif_bytes();
    let o = offsets(&bdif, 10);
    let mut out = b"!FMF06FCR".to_vec();
    out.extend_from_slice(&bdif[10..o.after]);
    out.extend_from_slice(&0u32.to_le_bytes()); // rotations
    let rows = 3 * le32(&bdif, o.first_light_count) * le32(&bdif, o.view_count);
    let cols = le32(&bdif, o.width) * le32(&bdif, o.height);
    for v in [k1.to_le_bytes().as_slice(), &[4], &k2.to_le_bytes(), &rows.to_le_bytes(), &cols.to_le_bytes()] {
        out.extend_from_slice(v);
    }
    for i in 0..(k1 + k1 * (rows + cols)) {
        out.extend_from_slice(&(i as f32 * 0.01).to_le_bytes());
    }
    out
}

/// Asserts an error whose message contains every one of `words`.
fn assert_err<T: std::fmt::Debug>(case: &str, r: Result<T, FormatError>, words: &[&str]) {
    match r {
        Ok(v) => panic!("{case}: accepted ({v:?})"),
        Err(e) => {
            let msg = e.to_string();
            for w in words {
                assert!(msg.contains(w), "{case}: message {msg:?} does not mention {w:?}");
            }
        }
    }
}

fn bonn_cases() {
    let dfmf = dfmf_bytes();
    let o = offsets(&dfmf, 10);
    assert!(read_dfmf_bytes(&dfmf).is_ok(), "the unpatched DFMF file must read");
    let patched = |at: usize, v: u32| {
        let mut b = dfmf.clone();
        put32(&mut b, at, v);
        b
    };
    // 2^32 - 1 squared texels: 2^64 texels of 3 x 2 components
    let mut huge = patched(o.width, u32::MAX);
    put32(&mut huge, o.height, u32::MAX);
    assert_err("DFMF 4G x 4G texels", read_dfmf_bytes(&huge).map(|_| ()), &["S V columns"]);
    assert_err("DFMF zero width", read_dfmf_bytes(&patched(o.width, 0)).map(|_| ()), &["texture size", "0 x 2"]);
    assert_err("DFMF zero height", read_dfmf_bytes(&patched(o.height, 0)).map(|_| ()), &["texture size", "3 x 0"]);
    // a negative i32 dimension is a u32 near 2^32
    assert_err(
        "DFMF width -1",
        read_dfmf_bytes(&patched(o.width, -1i32 as u32)).map(|_| ()),
        &["S V columns", "8589934590"],
    );
    assert_err("DFMF 2^31 views", read_dfmf_bytes(&patched(o.view_count, 1 << 31)).map(|_| ()), &["view count"]);
    assert_err("DFMF zero views", read_dfmf_bytes(&patched(o.view_count, 0)).map(|_| ()), &["zero views"]);
    assert_err(
        "DFMF 2^31 lights",
        read_dfmf_bytes(&patched(o.first_light_count, 1 << 31)).map(|_| ()),
        &["light count"],
    );
    assert_err("DFMF 4 GiB of xml", read_dfmf_bytes(&patched(o.xml_len, u32::MAX)).map(|_| ()), &["xml"]);
    assert_err("DFMF 2^32 channels", read_dfmf_bytes(&patched(o.channel_count, u32::MAX)).map(|_| ()), &["channel"]);
    assert_err("DFMF 2^32 rotations", read_dfmf_bytes(&patched(o.after, u32::MAX)).map(|_| ()), &["rotation count"]);
    // body (§4.1): K max, colour model, mean, matrix, then per channel
    // scalar size, K, U rows, S V columns
    let k_at = o.after + 4 + 4 + 4 + 12 + 36 + 1;
    assert_eq!(le32(&dfmf, k_at), 2, "test layout: K of channel 0");
    assert_err("DFMF K = 2^32 - 1", read_dfmf_bytes(&patched(k_at, u32::MAX)).map(|_| ()), &["channel 0 factors"]);
    assert_err("DFMF U rows lie", read_dfmf_bytes(&patched(k_at + 4, 1 << 30)).map(|_| ()), &["U rows", "1073741824"]);

    let bdif = bdif_bytes();
    let o = offsets(&bdif, 10);
    assert!(read_bdif_bytes(&bdif, u64::MAX).is_ok(), "the unpatched BDIF file must read");
    let mut huge = bdif.clone();
    put32(&mut huge, o.width, 1 << 20);
    put32(&mut huge, o.height, 1 << 20);
    // 2^40 texels x 3 channels x 6 directions: far beyond the file, budget unlimited
    let r = read_bdif_bytes(&huge, u64::MAX);
    assert!(r.is_err(), "BDIF 2^40 texels accepted");
    let mut zero = bdif.clone();
    put32(&mut zero, o.height, 0);
    assert_err("BDIF zero height", read_bdif_bytes(&zero, u64::MAX).map(|_| ()), &["texture size"]);
    // within the file's length but over the budget: refused by the budget
    assert_err("BDIF over budget", read_bdif_bytes(&bdif, 100).map(|_| ()), &["memory budget"]);

    assert!(read_fmf_bytes(&fmf_bytes(2, 2)).is_ok(), "the unpatched FMF file must read");
    assert_err("FMF component counts 2 and 3", read_fmf_bytes(&fmf_bytes(2, 3)).map(|_| ()), &["2 and 3"]);
    assert_err("FMF zero components", read_fmf_bytes(&fmf_bytes(0, 0)).map(|_| ()), &["0 and 0"]);
    let mut fmf = fmf_bytes(2, 2);
    let o = offsets(&fmf, 9);
    let k_at = o.after + 4;
    put32(&mut fmf, k_at, u32::MAX);
    put32(&mut fmf, k_at + 5, u32::MAX);
    assert!(read_fmf_bytes(&fmf).is_err(), "FMF with K = 2^32 - 1 accepted");
}

/// CRC-32 (ISO 3309) for re-sealing patched PNG chunks.
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

/// A PNG with its IHDR width and height replaced (and the CRC fixed).
fn png_with_size(w: u32, h: u32) -> Vec<u8> {
    let img = Image::from_data(2, 2, 4, vec![0.5; 16]);
    let mut b = encode_png(&img, &PngOptions::default()).unwrap();
    // signature (8), length (4), "IHDR" (4), width, height, ..., CRC over type + data
    assert_eq!(&b[12..16], b"IHDR");
    b[16..20].copy_from_slice(&w.to_be_bytes());
    b[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32(&b[12..29]);
    b[29..33].copy_from_slice(&crc.to_be_bytes());
    b
}

/// An EXR with its data window replaced by (x0, y0) - (x1, y1).
fn exr_with_window(x0: i32, y0: i32, x1: i32, y1: i32) -> Vec<u8> {
    let mut b = encode_exr(&Image::from_data(2, 2, 3, vec![0.25; 12])).unwrap();
    let key = b"dataWindow\0box2i\0";
    let at = b.windows(key.len()).position(|w| w == key).expect("EXR has a data window") + key.len() + 4;
    for (i, v) in [x0, y0, x1, y1].iter().enumerate() {
        b[at + 4 * i..at + 4 * i + 4].copy_from_slice(&v.to_le_bytes());
    }
    b
}

fn image_cases() {
    let opts = ReadOptions::default();
    assert!(decode_image_bytes(&png_with_size(2, 2), "png", &opts).is_ok(), "the resealed PNG must read");
    // 2^31 x 2^31 RGBA claimed by a 100-byte file
    let r = decode_image_bytes(&png_with_size(1 << 31, 1 << 31), "png", &opts);
    assert!(r.is_err(), "PNG 2^31 x 2^31 accepted");
    let limit = MAX_IMAGE_BYTES.to_string();
    assert_err("PNG 65535^2 RGBA", decode_image_bytes(&png_with_size(65535, 65535), "png", &opts), &["limit", &limit]);
    assert!(decode_image_bytes(&png_with_size(0, 2), "png", &opts).is_err(), "PNG zero width accepted");

    assert!(decode_image_bytes(&exr_with_window(0, 0, 1, 1), "exr", &opts).is_ok(), "the patched EXR must read");
    let huge = exr_with_window(0, 0, (1 << 30) - 1, (1 << 30) - 1);
    assert!(decode_image_bytes(&huge, "exr", &opts).is_err(), "EXR 2^30 x 2^30 accepted");
    let wide = exr_with_window(0, 0, (1 << 20) - 1, (1 << 14) - 1);
    assert_err("EXR 2^20 x 2^14", decode_image_bytes(&wide, "exr", &opts), &["1048576 x 16384 x 3", "limit"]);
    // negative dimensions: the maximum corner before the minimum one
    assert!(decode_image_bytes(&exr_with_window(5, 5, 1, 1), "exr", &opts).is_err(), "EXR negative size accepted");

    let hdr = b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 100000 +X 100000\n\x01\x01\x01\x80".to_vec();
    assert_err("HDR 10^10 pixels", decode_image_bytes(&hdr, "hdr", &opts), &["100000 x 100000 x 3", "limit"]);
    let zero = b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 0 +X 4\n".to_vec();
    assert!(decode_image_bytes(&zero, "hdr", &opts).is_err(), "HDR zero height accepted");
}

fn zip_file(entries: &[(&str, &[u8])]) -> tempfile::NamedTempFile {
    let f = tempfile::NamedTempFile::new().unwrap();
    let mut z = zip::ZipWriter::new(f.reopen().unwrap());
    for (name, bytes) in entries {
        z.start_file(*name, zip::write::SimpleFileOptions::default()).unwrap();
        z.write_all(bytes).unwrap();
    }
    z.finish().unwrap();
    f
}

const ANGLE_NAMES: [&str; 2] = ["tl000 pl000 tv000 pv000.png", "tl045 pl000 tv000 pv000.png"];

fn archive_cases() {
    let png = encode_png(&Image::from_data(2, 2, 3, vec![0.5; 12]), &PngOptions::default()).unwrap();
    let opts = ArchiveOptions { budget_bytes: 1 << 20, ..ArchiveOptions::default() };
    let ok = zip_file(&[(ANGLE_NAMES[0], &png), (ANGLE_NAMES[1], &png)]);
    assert_eq!(read_angle_archive(ok.path(), &opts).unwrap().lights().len(), 2);

    // an entry that inflates to 256 MiB from a few hundred KiB: the reader
    // stops after what one image of a 1 MiB BTF could take
    let bomb = tempfile::NamedTempFile::new().unwrap();
    {
        let mut z = zip::ZipWriter::new(bomb.reopen().unwrap());
        z.start_file(ANGLE_NAMES[0], zip::write::SimpleFileOptions::default()).unwrap();
        z.write_all(&png).unwrap();
        let deflate = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
        z.start_file(ANGLE_NAMES[1], deflate.large_file(false)).unwrap();
        let block = vec![0u8; 1 << 20];
        for _ in 0..256 {
            z.write_all(&block).unwrap();
        }
        z.finish().unwrap();
    }
    assert!(std::fs::metadata(bomb.path()).unwrap().len() < 4 << 20, "the bomb is small on disk");
    assert_err("zip bomb entry", read_angle_archive(bomb.path(), &opts), &["tl045", "longer than"]);

    // a central directory claiming 4 GiB for a stored entry
    let mut lie = std::fs::read(ok.path()).unwrap();
    let cd = lie.windows(4).rposition(|w| w == [0x50, 0x4b, 0x01, 0x02]).expect("central directory entry");
    put32(&mut lie, cd + 24, u32::MAX);
    let f = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(f.path(), &lie).unwrap();
    assert!(read_angle_archive(f.path(), &opts).is_err(), "zip entry claiming 4 GiB accepted");

    // 4000 names with distinct view and light angles claim a 4000 x 4000
    // BTF: 16 million combinations, all but 4000 missing
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("a.png"), &png).unwrap();
    let mut m = String::from("(images: [\n");
    for i in 0..4000 {
        let (t, p) = (i / 400, i % 400);
        m.push_str(&format!(
            "(file: \"a.png\", view: (theta_deg: {t}.0, phi_deg: {:?}), light: (theta_deg: {t}.25, phi_deg: {:?})),\n",
            p as f64 * 0.75,
            p as f64 * 0.5
        ));
    }
    m.push_str("])\n");
    std::fs::write(dir.path().join("manifest.ron"), m).unwrap();
    assert_err(
        "stack of 4000 x 4000 claimed combinations",
        read_image_stack(&dir.path().join("manifest.ron"), &ArchiveOptions { budget_bytes: u64::MAX, ..opts.clone() }),
        &["no image for view"],
    );

    // mismatched component counts: an RGB and a gray image in one BTF
    let gray = encode_png(&Image::from_data(2, 2, 1, vec![0.5; 4]), &PngOptions::default()).unwrap();
    let mixed = zip_file(&[(ANGLE_NAMES[0], &png), (ANGLE_NAMES[1], &gray)]);
    assert_err("RGB and gray images", read_angle_archive(mixed.path(), &opts), &["2 x 2 x 1", "2 x 2 x 3"]);
}

fn putf(b: &mut [u8], at: usize, v: f32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

/// Issue 22: direction tables and names out of range, zip entries that share
/// a name, a single entry that inflates past the budget.
fn hostile_cases() {
    let bdif = bdif_bytes();
    let o = offsets(&bdif, 10);
    assert!(read_bdif_bytes(&bdif, u64::MAX).is_ok());
    // the first view's theta, then the first light's theta
    let (view_theta, light_theta) = (o.view_count + 4, o.first_light_count + 4);
    for (at, v, case) in [
        (view_theta, f32::NAN, "NaN view theta"),
        (view_theta, f32::INFINITY, "Inf view theta"),
        (view_theta, 100f32.to_radians(), "view theta 100 degrees"),
        (light_theta, -0.5, "negative light theta"),
        (light_theta + 4, 1e9, "light phi 1e9"),
    ] {
        let mut b = bdif.clone();
        putf(&mut b, at, v);
        assert_err(case, read_bdif_bytes(&b, u64::MAX), &["direction table"]);
        let dfmf = dfmf_bytes();
        let od = offsets(&dfmf, 10);
        let mut d = dfmf.clone();
        putf(
            &mut d,
            if at == view_theta { od.view_count + 4 } else { od.first_light_count + 4 + (at - light_theta) },
            v,
        );
        assert_err(case, read_dfmf_bytes(&d), &["direction table"]);
    }
    // a light at theta 90 with the cosine flag: cos is about -4e-8 in f32
    let mut b = bdif.clone();
    putf(&mut b, light_theta, std::f32::consts::FRAC_PI_2);
    assert!(read_bdif_bytes(&b, u64::MAX).is_ok(), "theta 90 without the flag is a valid direction");
    put32(&mut b, o.xml_len - 4, 1);
    assert_err("theta 90 with the cosine flag", read_bdif_bytes(&b, u64::MAX), &["cosine flag"]);

    // zip entry names whose angles are out of range
    let png = encode_png(&Image::from_data(2, 2, 3, vec![0.5; 12]), &PngOptions::default()).unwrap();
    let opts = ArchiveOptions { budget_bytes: 1 << 20, ..ArchiveOptions::default() };
    let bad = zip_file(&[(ANGLE_NAMES[0], &png), ("tl999 pl999 tv000 pv000.png", &png)]);
    assert_err("angles 999 in a name", read_angle_archive(bad.path(), &opts), &["out of range"]);

    // two entries with one name and different pixels: the zip reader keys by
    // name, so one would silently win
    let other = encode_png(&Image::from_data(2, 2, 3, vec![0.25; 12]), &PngOptions::default()).unwrap();
    let twin = zip_file(&[(ANGLE_NAMES[0], &png), (ANGLE_NAMES[1], &png), ("tl045 pl000 tv000 pv001.png", &other)]);
    let mut b = std::fs::read(twin.path()).unwrap();
    let (from, to) = (b"tl045 pl000 tv000 pv001.png", ANGLE_NAMES[1].as_bytes());
    while let Some(at) = b.windows(from.len()).position(|w| w == from) {
        b[at..at + from.len()].copy_from_slice(to);
    }
    std::fs::write(twin.path(), &b).unwrap();
    assert_err("duplicate entry names", read_angle_archive(twin.path(), &opts), &["appears more than once"]);

    // one entry inflating to 256 MiB: the budget's share is the whole budget
    // (4 MiB), and the reader stops a little after it
    let bomb = tempfile::NamedTempFile::new().unwrap();
    {
        let mut z = zip::ZipWriter::new(bomb.reopen().unwrap());
        let deflate = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
        z.start_file(ANGLE_NAMES[0], deflate.large_file(false)).unwrap();
        let block = vec![0u8; 1 << 20];
        for _ in 0..256 {
            z.write_all(&block).unwrap();
        }
        z.finish().unwrap();
    }
    let opts4 = ArchiveOptions { budget_bytes: 4 << 20, ..ArchiveOptions::default() };
    assert_err("one-entry zip bomb", read_angle_archive(bomb.path(), &opts4), &["longer than"]);
}

#[test]
fn header_lies_are_clear_errors_without_allocating_the_claim() {
    let before = peak_rss();
    bonn_cases();
    image_cases();
    archive_cases();
    hostile_cases();
    if let (Some(b), Some(a)) = (before, peak_rss()) {
        assert!(a - b < RSS_SLACK, "peak resident size grew by {} MiB (from {} MiB)", (a - b) >> 20, b >> 20);
        eprintln!("peak resident size {} MiB -> {} MiB", b >> 20, a >> 20);
    }
}
