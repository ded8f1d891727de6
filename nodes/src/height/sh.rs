//! The real spherical-harmonic basis up to band 4 (25 functions), as
//! polynomials in the unit vector (x, y, z), orthonormal over the sphere.
//! Index `l^2 + l + m`; `m < 0` are the sine (y-carrying) terms. Private to
//! the height features; the project's full SH module lives elsewhere.

use std::f64::consts::PI;

/// Highest supported order (bands 0..order-1).
pub const MAX_ORDER: usize = 5;

/// Writes the first `order^2` basis values at unit direction `d` into `out`.
pub fn eval(order: usize, d: [f64; 3], out: &mut [f64]) {
    assert!(order <= MAX_ORDER && out.len() >= order * order, "SH order {order}");
    let [x, y, z] = d;
    if order == 0 {
        return;
    }
    out[0] = 0.5 * (1.0 / PI).sqrt();
    if order == 1 {
        return;
    }
    let c1 = (3.0 / (4.0 * PI)).sqrt();
    out[1] = c1 * y;
    out[2] = c1 * z;
    out[3] = c1 * x;
    if order == 2 {
        return;
    }
    let c2 = 0.5 * (15.0 / PI).sqrt();
    out[4] = c2 * x * y;
    out[5] = c2 * y * z;
    out[6] = 0.25 * (5.0 / PI).sqrt() * (3.0 * z * z - 1.0);
    out[7] = c2 * x * z;
    out[8] = 0.5 * c2 * (x * x - y * y);
    if order == 3 {
        return;
    }
    let c33 = 0.25 * (35.0 / (2.0 * PI)).sqrt();
    let c32 = 0.5 * (105.0 / PI).sqrt();
    let c31 = 0.25 * (21.0 / (2.0 * PI)).sqrt();
    out[9] = c33 * y * (3.0 * x * x - y * y);
    out[10] = c32 * x * y * z;
    out[11] = c31 * y * (5.0 * z * z - 1.0);
    out[12] = 0.25 * (7.0 / PI).sqrt() * z * (5.0 * z * z - 3.0);
    out[13] = c31 * x * (5.0 * z * z - 1.0);
    out[14] = 0.5 * c32 * z * (x * x - y * y);
    out[15] = c33 * x * (x * x - 3.0 * y * y);
    if order == 4 {
        return;
    }
    let c44 = 0.75 * (35.0 / PI).sqrt();
    let c43 = 0.75 * (35.0 / (2.0 * PI)).sqrt();
    let c42 = 0.75 * (5.0 / PI).sqrt();
    let c41 = 0.75 * (5.0 / (2.0 * PI)).sqrt();
    out[16] = c44 * x * y * (x * x - y * y);
    out[17] = c43 * y * z * (3.0 * x * x - y * y);
    out[18] = c42 * x * y * (7.0 * z * z - 1.0);
    out[19] = c41 * y * z * (7.0 * z * z - 3.0);
    out[20] = (3.0 / 16.0) * (1.0 / PI).sqrt() * (35.0 * z.powi(4) - 30.0 * z * z + 3.0);
    out[21] = c41 * x * z * (7.0 * z * z - 3.0);
    out[22] = 0.5 * c42 * (x * x - y * y) * (7.0 * z * z - 1.0);
    out[23] = c43 * x * z * (x * x - 3.0 * y * y);
    out[24] = 0.25 * c44 * (x.powi(4) - 6.0 * x * x * y * y + y.powi(4));
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A midpoint grid in (cos theta, phi): 20 azimuths integrate the
    /// azimuthal degree <= 8 of a product exactly; 4000 bands in z bound the
    /// midpoint error by (h^2 / 24) |f'(1) - f'(-1)| 2 pi < 1e-5 for band 4.
    #[test]
    fn basis_is_orthonormal_over_the_sphere() {
        let n = MAX_ORDER * MAX_ORDER;
        let (nz, np) = (4000, 20);
        let mut gram = vec![0.0; n * n];
        let mut y = vec![0.0; n];
        let dw = 4.0 * PI / (nz * np) as f64;
        for i in 0..nz {
            let z = -1.0 + 2.0 * (i as f64 + 0.5) / nz as f64;
            let s = (1.0 - z * z).sqrt();
            for j in 0..np {
                let p = 2.0 * PI * (j as f64 + 0.5) / np as f64;
                eval(MAX_ORDER, [s * p.cos(), s * p.sin(), z], &mut y);
                for a in 0..n {
                    for b in 0..n {
                        gram[a * n + b] += y[a] * y[b] * dw;
                    }
                }
            }
        }
        for a in 0..n {
            for b in 0..n {
                let want = if a == b { 1.0 } else { 0.0 };
                assert!((gram[a * n + b] - want).abs() < 1e-4, "<Y{a}, Y{b}> = {}", gram[a * n + b]);
            }
        }
    }

    #[test]
    fn bands_are_rotation_invariant_in_norm() {
        // Sum over m of Y_lm^2 is (2l+1)/(4 pi) at every direction (addition theorem).
        let mut y = vec![0.0; 25];
        for d in [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.36, 0.48, 0.8], [-0.5, 0.5, -(0.5f64).sqrt()]] {
            eval(5, d, &mut y);
            for l in 0..5 {
                let s: f64 = (l * l..(l + 1) * (l + 1)).map(|i| y[i] * y[i]).sum();
                let want = (2 * l + 1) as f64 / (4.0 * PI);
                assert!((s - want).abs() < 1e-12, "band {l} at {d:?}: {s} vs {want}");
            }
        }
    }
}
