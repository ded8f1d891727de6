//! Seeded, periodic Perlin gradient noise and its turbulence, the default
//! site density of a crack pattern (§9.2.1). The lattice has an integer
//! number of cells across the unit square and wraps, so the density (and
//! with it the pattern) tiles.

fn hash(mut x: u64) -> u64 {
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

fn gradient(ix: i64, iy: i64, period: i64, seed: u64) -> [f64; 2] {
    let (ix, iy) = (ix.rem_euclid(period) as u64, iy.rem_euclid(period) as u64);
    let h = hash(seed ^ hash(ix.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ hash(iy.wrapping_add(0x632B_E59B_D9B4_E019))));
    let a = (h >> 11) as f64 * (std::f64::consts::TAU / (1u64 << 53) as f64);
    [a.cos(), a.sin()]
}

fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Perlin noise at `(u, v)` in lattice units with `period` cells per wrap;
/// unit gradients, so the value lies in `[-sqrt(0.5), sqrt(0.5)]`.
pub fn perlin(u: f64, v: f64, period: u32, seed: u64) -> f64 {
    let p = period.max(1) as i64;
    let (x0, y0) = (u.floor(), v.floor());
    let (fx, fy) = (u - x0, v - y0);
    let (ix, iy) = (x0 as i64, y0 as i64);
    let dot = |cx: i64, cy: i64, dx: f64, dy: f64| {
        let g = gradient(ix + cx, iy + cy, p, seed);
        g[0] * dx + g[1] * dy
    };
    let n00 = dot(0, 0, fx, fy);
    let n10 = dot(1, 0, fx - 1.0, fy);
    let n01 = dot(0, 1, fx, fy - 1.0);
    let n11 = dot(1, 1, fx - 1.0, fy - 1.0);
    let (sx, sy) = (fade(fx), fade(fy));
    let a = n00 + sx * (n10 - n00);
    let b = n01 + sx * (n11 - n01);
    a + sy * (b - a)
}

/// Turbulence (sum of `|perlin|` over octaves, halving amplitude and doubling
/// frequency) at `(x, y)` in `[0, 1)^2`, normalized to `[0, 1]`; periodic with
/// period 1 in both coordinates.
pub fn turbulence(x: f64, y: f64, frequency: u32, octaves: u32, seed: u64) -> f64 {
    let mut sum = 0.0;
    let mut norm = 0.0;
    let mut amp = 1.0;
    for o in 0..octaves.max(1) {
        let f = frequency.max(1) << o.min(20);
        sum += amp * perlin(x * f as f64, y * f as f64, f, hash(seed.wrapping_add(o as u64)));
        norm += amp;
        amp *= 0.5;
    }
    (sum.abs() / norm * std::f64::consts::SQRT_2).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_zero_on_the_lattice_bounded_and_periodic() {
        for i in 0..50 {
            let (u, v) = (i as f64 * 0.731, i as f64 * 0.377);
            let n = perlin(u, v, 5, 3);
            assert!(n.abs() <= 0.5f64.sqrt() + 1e-12);
            assert!((n - perlin(u + 5.0, v - 10.0, 5, 3)).abs() < 1e-9, "period 5");
            assert_eq!(perlin(i as f64, (i % 7) as f64, 5, 3), 0.0);
            let t = turbulence(u.fract(), v.fract(), 3, 4, 9);
            assert!((0.0..=1.0).contains(&t));
            assert!((t - turbulence(u.fract() + 1.0, v.fract() - 1.0, 3, 4, 9)).abs() < 1e-9);
        }
        assert_ne!(perlin(0.5, 0.5, 4, 1), perlin(0.5, 0.5, 4, 2));
    }
}
