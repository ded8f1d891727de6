//! View-dependent occlusion of a height field (dissertation 8.2.2): for each
//! texel, the visibility `V(w)` of the sky over a set of directions on the
//! upper hemisphere, projected onto real spherical harmonics of order 4 or 5
//! (16 or 25 coefficients), `c_lm = integral over the hemisphere of V Y_lm`
//! (V = 0 below the horizon).
//!
//! Instead of shadow maps on the GPU, each texel marches the height field
//! once per azimuth and keeps the horizon slope `max (h(p) - h0) / t`; a
//! direction of that azimuth is visible exactly when its elevation's tangent
//! exceeds the horizon slope, the same answer a ray march of every direction
//! on the same sample points gives. Directions form an equal-area grid:
//! `azimuths` azimuths `phi_i = 2 pi (i + 1/2) / n` times `elevations` bands
//! of `cos theta_j = (j + 1/2) / m`, each of solid angle `2 pi / (n m)`, so the
//! projection is a midpoint quadrature. Directions and SH are in the surface
//! frame (+y up the image), so azimuth phi marches along grid step
//! `(cos phi, -sin phi)` (column, row). Cost per texel: one march per azimuth
//! plus one table addition per azimuth (visible bands are a suffix).

use rayon::prelude::*;

use super::sh;

/// Sampling and range of the occlusion estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OcclusionSpec {
    pub azimuths: usize,
    pub elevations: usize,
    /// March length in texel widths.
    pub radius: f64,
    /// March step in texel widths.
    pub step: f64,
    /// SH order (coefficients: order^2), 1..=5.
    pub order: usize,
    /// Wrap the height field around its borders; otherwise rays that leave
    /// the grid see the sky.
    pub periodic: bool,
}

/// SH coefficients of the visibility, `(y W + x) order^2 + (l^2 + l + m)`.
/// Also returns the mean visible fraction of the hemisphere over all texels.
pub fn occlusion_sh(z: &[f64], width: usize, height: usize, spec: &OcclusionSpec) -> (Vec<f32>, f64) {
    assert_eq!(z.len(), width * height, "height field size");
    assert!(spec.azimuths > 0 && spec.elevations > 0 && spec.order >= 1 && spec.order <= sh::MAX_ORDER);
    let nc = spec.order * spec.order;
    let (na, ne) = (spec.azimuths, spec.elevations);
    let dw = std::f64::consts::TAU / (na * ne) as f64;
    // Elevation cosines ascending; suffix[i][j] = dw * sum over bands >= j of Y(w_ij).
    let cos_t: Vec<f64> = (0..ne).map(|j| (j as f64 + 0.5) / ne as f64).collect();
    let mut suffix = vec![0.0f64; na * (ne + 1) * nc];
    let mut y = vec![0.0; nc];
    let mut dirs = Vec::with_capacity(na);
    for i in 0..na {
        let phi = std::f64::consts::TAU * (i as f64 + 0.5) / na as f64;
        dirs.push((phi.cos(), -phi.sin()));
        for j in (0..ne).rev() {
            let s = (1.0 - cos_t[j] * cos_t[j]).sqrt();
            sh::eval(spec.order, [s * phi.cos(), s * phi.sin(), cos_t[j]], &mut y);
            let (cur, next) = ((i * (ne + 1) + j) * nc, (i * (ne + 1) + j + 1) * nc);
            for c in 0..nc {
                suffix[cur + c] = suffix[next + c] + dw * y[c];
            }
        }
    }
    let steps = (spec.radius / spec.step).ceil().max(0.0) as usize;
    let rows: Vec<(Vec<f32>, u64)> = (0..height)
        .into_par_iter()
        .map(|ty| {
            let mut out = vec![0.0f32; width * nc];
            let mut acc = vec![0.0f64; nc];
            let mut visible = 0u64;
            for tx in 0..width {
                acc.iter_mut().for_each(|a| *a = 0.0);
                let h0 = z[ty * width + tx];
                for (i, &(dx, dy)) in dirs.iter().enumerate() {
                    let mut slope = f64::NEG_INFINITY;
                    for k in 1..=steps {
                        let t = (k as f64 * spec.step).min(spec.radius);
                        let (px, py) = (tx as f64 + t * dx, ty as f64 + t * dy);
                        let Some(hp) = sample(z, width, height, px, py, spec.periodic) else {
                            break;
                        };
                        slope = slope.max((hp - h0) / t);
                    }
                    // Band j is visible iff tan(elevation_j) > slope, i.e.
                    // cos_t[j] > slope / sqrt(1 + slope^2) for slope >= 0.
                    let first = if slope < 0.0 {
                        0
                    } else {
                        let c = slope / (1.0 + slope * slope).sqrt();
                        cos_t.partition_point(|&ct| ct <= c)
                    };
                    visible += (ne - first) as u64;
                    let base = (i * (ne + 1) + first) * nc;
                    for c in 0..nc {
                        acc[c] += suffix[base + c];
                    }
                }
                for c in 0..nc {
                    out[tx * nc + c] = acc[c] as f32;
                }
            }
            (out, visible)
        })
        .collect();
    let mut coeffs = Vec::with_capacity(width * height * nc);
    let mut visible = 0u64;
    for (r, v) in rows {
        coeffs.extend_from_slice(&r);
        visible += v;
    }
    let mean = visible as f64 / (width * height * na * ne) as f64;
    (coeffs, mean)
}

/// Bilinear height at (x, y); `None` outside the grid unless periodic.
fn sample(z: &[f64], w: usize, h: usize, x: f64, y: f64, periodic: bool) -> Option<f64> {
    let (x, y) = if periodic {
        (x.rem_euclid(w as f64), y.rem_euclid(h as f64))
    } else {
        if x < 0.0 || y < 0.0 || x > (w - 1) as f64 || y > (h - 1) as f64 {
            return None;
        }
        (x, y)
    };
    let (x0, y0) = (x.floor() as usize % w, y.floor() as usize % h);
    let (fx, fy) = (x - x.floor(), y - y.floor());
    let (x1, y1) = if periodic { ((x0 + 1) % w, (y0 + 1) % h) } else { ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1)) };
    let a = z[y0 * w + x0] * (1.0 - fx) + z[y0 * w + x1] * fx;
    let b = z[y1 * w + x0] * (1.0 - fx) + z[y1 * w + x1] * fx;
    Some(a * (1.0 - fy) + b * fy)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn spec(order: usize, periodic: bool) -> OcclusionSpec {
        OcclusionSpec { azimuths: 32, elevations: 16, radius: 24.0, step: 0.5, order, periodic }
    }

    #[test]
    fn an_open_plane_sees_the_whole_hemisphere() {
        // V = 1 on the upper hemisphere: c_00 = 2 pi Y_00 = sqrt(pi),
        // c_10 = sqrt(3 / 4 pi) * pi, c_1,+-1 = 0 (up to the midpoint rule,
        // exact for z and for the azimuthal means).
        let (w, h) = (9, 7);
        let z = vec![1.5; w * h];
        let (c, mean) = occlusion_sh(&z, w, h, &spec(4, false));
        assert_eq!(mean, 1.0);
        for t in 0..w * h {
            let k = &c[t * 16..(t + 1) * 16];
            assert!((k[0] as f64 - PI.sqrt()).abs() < 1e-5, "{}", k[0]);
            assert!((k[2] as f64 - (3.0 / (4.0 * PI)).sqrt() * PI).abs() < 1e-5, "{}", k[2]);
            assert!(k[1].abs() < 1e-5 && k[3].abs() < 1e-5);
        }
    }

    #[test]
    fn a_texel_at_the_foot_of_a_tall_wall_sees_half_the_sky() {
        // Wall of height 1000 for x >= 10: a texel at x = 9 has every direction
        // with a +x component blocked within the march radius, and the
        // blocked half has a negative x-moment: c_11 = -integral_{x>0} Y_11 = -sqrt(3 / 4 pi) pi / 2.
        let (w, h) = (20, 41);
        let z: Vec<f64> = (0..w * h).map(|i| if i % w >= 10 { 1000.0 } else { 0.0 }).collect();
        let mut s = spec(2, false);
        s.azimuths = 64;
        s.radius = 400.0;
        let (c, _) = occlusion_sh(&z, w, h, &s);
        let t = 20 * w + 9;
        let k = &c[t * 4..(t + 1) * 4];
        // Visible fraction 1/2 of the hemisphere: c_00 = sqrt(pi) / 2.
        assert!((k[0] as f64 - PI.sqrt() / 2.0).abs() < 0.02, "{}", k[0]);
        let want = -(3.0 / (4.0 * PI)).sqrt() * PI / 2.0;
        assert!((k[3] as f64 - want).abs() < 0.03, "{} vs {want}", k[3]);
        // The same wall across the rows, on the side of row 0 (+y): the blocked
        // half has a positive y moment, so c_1,-1 (index 1) takes the value.
        let zt: Vec<f64> = (0..w * h).map(|i| if i / w < 10 { 1000.0 } else { 0.0 }).collect();
        let (ct, _) = occlusion_sh(&zt, w, h, &s);
        let t2 = 10 * w + 9;
        assert!((ct[t2 * 4 + 1] as f64 - want).abs() < 0.03, "{} vs {want}", ct[t2 * 4 + 1]);
        assert!(ct[t2 * 4 + 3].abs() < 0.03);
        // Far from the wall on the open side almost all the sky is visible,
        // except low elevations towards the wall.
        let far = 20 * w;
        assert!(c[far * 4] > k[0]);
        assert!(c.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn a_pit_is_darker_than_a_peak() {
        let (w, h) = (31, 31);
        let z: Vec<f64> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 - 15.0, (i / w) as f64 - 15.0);
                -5.0 * (-(x * x + y * y) / 20.0).exp()
            })
            .collect();
        let (c, mean) = occlusion_sh(&z, w, h, &spec(5, true));
        let centre = 15 * w + 15;
        assert!(c[centre * 25] < c[0] - 0.1, "pit {} vs corner {}", c[centre * 25], c[0]);
        assert!(mean < 1.0 && mean > 0.5);
    }
}
