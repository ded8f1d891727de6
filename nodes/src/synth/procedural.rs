//! Procedural height fields for tests, benchmarks and recipes: simple shapes
//! whose visibility, parallax and normals are known in closed form. All are
//! one-channel images named "h" (values in input units, scaled by the
//! synthesis `depth`), periodic where the synthesis wraps them.

use crate::Image;
use std::f64::consts::TAU;

/// `amplitude * sin(2 pi (periods_x x / W)) * cos(2 pi (periods_y y / H))`, sampled at
/// texel indices (x column, y row); periodic for whole numbers of periods.
pub fn sinusoid(width: usize, height: usize, amplitude: f64, periods_x: f64, periods_y: f64) -> Image {
    let mut img = Image::zeros(width, height, 1).with_names(["h"]);
    for y in 0..height {
        for x in 0..width {
            let sx = (TAU * periods_x * x as f64 / width as f64).sin();
            let cy = (TAU * periods_y * y as f64 / height as f64).cos();
            img.set(x, y, 0, (amplitude * sx * cy) as f32);
        }
    }
    img
}

/// A raised band: `value` for columns `x0 <= x < x1`, zero elsewhere (two steps
/// in a periodic field).
pub fn step(width: usize, height: usize, x0: usize, x1: usize, value: f64) -> Image {
    boxes(width, height, &[(x0, 0, x1, height, value)])
}

/// Axis-aligned boxes `(x0, y0, x1, y1, value)` (half-open texel ranges) on a zero
/// ground; overlapping boxes take the larger value.
pub fn boxes(width: usize, height: usize, list: &[(usize, usize, usize, usize, f64)]) -> Image {
    let mut img = Image::zeros(width, height, 1).with_names(["h"]);
    for &(x0, y0, x1, y1, value) in list {
        for y in y0..y1.min(height) {
            for x in x0..x1.min(width) {
                let v = img.get(x, y, 0).max(value as f32);
                img.set(x, y, 0, v);
            }
        }
    }
    img
}

/// A constant tangent angle map (radians, from +x towards +y of the surface
/// frame) modulated by a cosine along x: `base + swing cos(2 pi periods x / W)`,
/// the kind of tangent field the local-frame issue tests with.
pub fn tangent_wave(width: usize, height: usize, base: f64, swing: f64, periods: f64) -> Image {
    let mut img = Image::zeros(width, height, 1).with_names(["angle"]);
    for y in 0..height {
        for x in 0..width {
            let a = base + swing * (TAU * periods * x as f64 / width as f64).cos();
            img.set(x, y, 0, a as f32);
        }
    }
    img
}
