//! Bonn `.btf` readers: the same bytes go to the DFMF, BDIF and FMF readers
//! (each checks its own signature first, so the fuzzer learns all three).
//! BDIF decoding is capped at 64 MiB so that a valid but large file is an
//! error, not an allocation the fuzzer counts as a blow-up.
#![no_main]

use libfuzzer_sys::fuzz_target;
use meso_nodes::formats::{read_bdif_bytes, read_dfmf_bytes, read_fmf_bytes};
use meso_nodes::BtfSource;

fuzz_target!(|data: &[u8]| {
    if let Ok(d) = read_dfmf_bytes(data) {
        // a file that loads must decode: its last texel of the last (view, light)
        let (v, l) = (d.views().len() - 1, d.lights().len() - 1);
        let mut out = vec![0f32; d.channels()];
        d.decode(v, l, d.width() - 1, d.height() - 1, &mut out);
        let _ = d.ranks();
    }
    let _ = read_bdif_bytes(data, 64 << 20);
    let _ = read_fmf_bytes(data);
});
