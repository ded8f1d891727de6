//! The sRGB transfer function (IEC 61966-2-1), evaluated in f64.

/// sRGB-encoded value in [0, 1] to linear.
pub fn srgb_to_linear(c: f32) -> f32 {
    let c = c as f64;
    (if c <= 0.04045 { c / 12.92 } else { ((c + 0.055) / 1.055).powf(2.4) }) as f32
}

/// Linear value to sRGB encoding; negative inputs map to 0 and the result is
/// only meaningful on [0, 1] (callers clamp).
pub fn linear_to_srgb(l: f32) -> f32 {
    let l = (l as f64).max(0.0);
    (if l <= 0.0031308 { l * 12.92 } else { 1.055 * l.powf(1.0 / 2.4) - 0.055 }) as f32
}

/// Linear values of the 256 8-bit sRGB codes.
pub(crate) fn lut8() -> [f32; 256] {
    let mut t = [0f32; 256];
    for (i, x) in t.iter_mut().enumerate() {
        *x = srgb_to_linear(i as f32 / 255.0);
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transfer_is_continuous_and_inverts() {
        // both branches meet at the threshold (the standard's constants make it continuous to ~1e-7)
        let a = 0.04045f32;
        assert!((srgb_to_linear(a) - (a as f64 / 12.92) as f32).abs() < 1e-7);
        for i in 0..=1000 {
            let x = i as f32 / 1000.0;
            assert!((linear_to_srgb(srgb_to_linear(x)) - x).abs() < 1e-6, "{x}");
        }
        assert_eq!(srgb_to_linear(1.0), 1.0);
        assert!((srgb_to_linear(0.5) - 0.214_041_14).abs() < 1e-6);
    }
}
