//! Feature-image reader: PNG, JPEG, EXR and Radiance HDR bytes through
//! `decode_image_bytes`. The first byte picks the read options so that the
//! sRGB, alpha and negative-value paths are all exercised.
#![no_main]

use libfuzzer_sys::fuzz_target;
use meso_nodes::formats::{decode_image_bytes, HdrOrientation, NegativePolicy, ReadOptions};

fuzz_target!(|data: &[u8]| {
    let Some((&sel, bytes)) = data.split_first() else { return };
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
    let _ = decode_image_bytes(bytes, "fuzz", &opts);
});
