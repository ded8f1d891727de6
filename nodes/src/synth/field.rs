//! A periodic height field and the exact ray queries synthesis needs:
//! the first intersection of a ray with the bilinearly interpolated surface
//! (visible point, parallax and masking) and the "shadow height" along a
//! light direction (self-shadowing).
//!
//! Coordinates here are *grid* coordinates `(u, v)`: `u` the column, `v` the
//! row, heights at integer nodes (texel centres), interpolated bilinearly and
//! wrapped periodically in both axes. The surface frame of the synthesis
//! (`x` = +u, `y` = -v, `z` = height) is mapped to these by [`to_grid`].
//! Along a ray through one bilinear cell the surface height is a quadratic in
//! the ray parameter, so intersections are solved in closed form cell by cell
//! (a 2D DDA), not by stepping: the answers are exact up to rounding.

/// Heights in texel widths, row-major, periodic.
#[derive(Clone, Debug, PartialEq)]
pub struct HeightField {
    width: usize,
    height: usize,
    data: Vec<f64>,
    min: f64,
    max: f64,
}

/// A world (surface frame) vector in grid coordinates: `(x, y, z) -> (x, -y, z)`.
pub fn to_grid(w: [f64; 3]) -> [f64; 3] {
    [w[0], -w[1], w[2]]
}

impl HeightField {
    /// Panics if `data.len() != width * height` or the field is empty (caller bug).
    pub fn new(width: usize, height: usize, data: Vec<f64>) -> Self {
        assert!(width > 0 && height > 0 && data.len() == width * height, "height field shape");
        let min = data.iter().copied().fold(f64::INFINITY, f64::min);
        let max = data.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Self { width, height, data, min, max }
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn data(&self) -> &[f64] {
        &self.data
    }
    pub fn min(&self) -> f64 {
        self.min
    }
    pub fn max(&self) -> f64 {
        self.max
    }

    /// Height at node (i, j), indices wrapped.
    pub fn at(&self, i: i64, j: i64) -> f64 {
        let x = i.rem_euclid(self.width as i64) as usize;
        let y = j.rem_euclid(self.height as i64) as usize;
        self.data[y * self.width + x]
    }

    /// Bilinear height at grid point (u, v).
    pub fn bilinear(&self, u: f64, v: f64) -> f64 {
        let (cx, cy) = (u.floor(), v.floor());
        let (a, b) = (u - cx, v - cy);
        let (i, j) = (cx as i64, cy as i64);
        let (h00, h10, h01, h11) = (self.at(i, j), self.at(i + 1, j), self.at(i, j + 1), self.at(i + 1, j + 1));
        h00 * (1.0 - a) * (1.0 - b) + h10 * a * (1.0 - b) + h01 * (1.0 - a) * b + h11 * a * b
    }

    /// Height along a segment inside cell (cx, cy) as `c0 + c1 s + c2 s^2`, where the
    /// segment starts at cell-local (a, b) and moves by (du, dv) per unit s.
    fn cell_quadratic(&self, cx: i64, cy: i64, a: f64, b: f64, du: f64, dv: f64) -> (f64, f64, f64) {
        let (h00, h10, h01, h11) = (self.at(cx, cy), self.at(cx + 1, cy), self.at(cx, cy + 1), self.at(cx + 1, cy + 1));
        let (e1, e2, e3) = (h10 - h00, h01 - h00, h00 - h10 - h01 + h11);
        let c0 = h00 + e1 * a + e2 * b + e3 * a * b;
        let c1 = e1 * du + e2 * dv + e3 * (a * dv + b * du);
        let c2 = e3 * du * dv;
        (c0, c1, c2)
    }

    /// Smallest `t` in `[0, t_len]` where the ray `o + t d` (grid coordinates)
    /// is at or below the surface, or `None` if it stays above.
    pub fn first_hit(&self, o: [f64; 3], d: [f64; 3], t_len: f64) -> Option<f64> {
        let mut hit = None;
        for_each_cell(o[0], o[1], d[0], d[1], t_len, |cx, cy, ta, tb| {
            let (a, b) = (o[0] + ta * d[0] - cx as f64, o[1] + ta * d[1] - cy as f64);
            let (c0, c1, c2) = self.cell_quadratic(cx, cy, a, b, d[0], d[1]);
            let z = o[2] + ta * d[2];
            // g(s) = ray height - surface height.
            if let Some(s) = first_root(z - c0, d[2] - c1, -c2, tb - ta) {
                hit = Some(ta + s);
                return true;
            }
            false
        });
        hit
    }

    /// The shadow height of grid point `q` for a light whose horizontal
    /// direction is the unit grid vector `dir` and whose elevation has
    /// cotangent `cot`: `S(q) = sup_{r >= 0} h(q + r dir) - r cot`. A point
    /// `(q, z)` sees the light iff `z > S(q)`; `S(q) >= h(q)`. The search stops
    /// early once the supremum reaches `stop` (the answer is then `>= stop`).
    pub fn shadow_height(&self, q: [f64; 2], dir: [f64; 2], cot: f64, stop: f64) -> f64 {
        let mut best = self.bilinear(q[0], q[1]);
        if best >= stop {
            return best;
        }
        // Beyond r_max no height can exceed the best found: h <= max.
        let r_max = (self.max - best) / cot;
        if r_max <= 0.0 {
            return best;
        }
        for_each_cell(q[0], q[1], dir[0], dir[1], r_max, |cx, cy, ta, tb| {
            let (a, b) = (q[0] + ta * dir[0] - cx as f64, q[1] + ta * dir[1] - cy as f64);
            let (c0, c1, c2) = self.cell_quadratic(cx, cy, a, b, dir[0], dir[1]);
            // m(s) = c0 + (c1 - cot) s + c2 s^2 - cot ta, maximised on [0, tb - ta].
            let (k0, k1, len) = (c0 - cot * ta, c1 - cot, tb - ta);
            let mut m = k0.max(k0 + k1 * len + c2 * len * len);
            if c2 < 0.0 {
                let s = -k1 / (2.0 * c2);
                if s > 0.0 && s < len {
                    m = m.max(k0 + k1 * s + c2 * s * s);
                }
            }
            best = best.max(m);
            best >= stop || self.max - cot * tb <= best
        });
        best
    }
}

/// Walks the cells `(cx, cy)` (lower-left node indices, unwrapped) that the 2D
/// ray `(u0, v0) + t (du, dv)`, `t in [0, t_len]`, crosses, calling
/// `f(cx, cy, t_enter, t_exit)` until it returns true or the ray ends.
fn for_each_cell(u0: f64, v0: f64, du: f64, dv: f64, t_len: f64, mut f: impl FnMut(i64, i64, f64, f64) -> bool) {
    let start_cell = |p: f64, d: f64| {
        let c = p.floor();
        if d < 0.0 && p == c {
            c - 1.0
        } else {
            c
        }
    };
    let (mut cx, mut cy) = (start_cell(u0, du), start_cell(v0, dv));
    // Crossing parameter of the next boundary, computed from the cell index
    // (no accumulated drift).
    let next = |c: f64, p: f64, d: f64| {
        if d > 0.0 {
            (c + 1.0 - p) / d
        } else if d < 0.0 {
            (c - p) / d
        } else {
            f64::INFINITY
        }
    };
    let mut ta = 0.0;
    loop {
        let (nx, ny) = (next(cx, u0, du), next(cy, v0, dv));
        let tb = nx.min(ny).min(t_len).max(ta);
        if f(cx as i64, cy as i64, ta, tb) || tb >= t_len {
            return;
        }
        if nx <= ny {
            cx += du.signum();
        } else {
            cy += dv.signum();
        }
        ta = tb;
    }
}

/// Smallest `s` in `[0, len]` with `g0 + g1 s + g2 s^2 <= 0`, for `g0` the
/// value at the segment start.
fn first_root(g0: f64, g1: f64, g2: f64, len: f64) -> Option<f64> {
    if g0 <= 0.0 {
        return Some(0.0);
    }
    let mut best: Option<f64> = None;
    let mut take = |s: f64| {
        if s.is_finite() && (0.0..=len).contains(&s) && best.is_none_or(|b| s < b) {
            best = Some(s);
        }
    };
    if g2 == 0.0 {
        if g1 < 0.0 {
            take(-g0 / g1);
        }
    } else {
        let disc = g1 * g1 - 4.0 * g2 * g0;
        if disc >= 0.0 {
            let q = -0.5 * (g1 + disc.sqrt().copysign(g1));
            take(q / g2);
            if q != 0.0 {
                take(g0 / q);
            }
        }
    }
    if best.is_none() && g0 + g1 * len + g2 * len * len <= 0.0 {
        best = Some(len);
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn random_field(w: usize, h: usize, amp: f64, seed: u64) -> HeightField {
        let mut r = Rng::new(seed);
        HeightField::new(w, h, (0..w * h).map(|_| amp * r.f64()).collect())
    }

    #[test]
    fn bilinear_is_exact_at_nodes_and_periodic() {
        let f = random_field(5, 4, 3.0, 1);
        for j in 0..4 {
            for i in 0..5 {
                assert_eq!(f.bilinear(i as f64, j as f64), f.at(i, j));
                assert!((f.bilinear(i as f64 + 5.0 * 3.0, j as f64 - 8.0) - f.at(i, j)).abs() < 1e-12);
            }
        }
    }

    /// Brute force: the first sample along the ray that is under the surface,
    /// on a step of 1e-4 of the ray length.
    fn brute_first_hit(f: &HeightField, o: [f64; 3], d: [f64; 3], t_len: f64) -> Option<f64> {
        let n = 200_000;
        (0..=n)
            .map(|k| t_len * k as f64 / n as f64)
            .find(|&t| o[2] + t * d[2] <= f.bilinear(o[0] + t * d[0], o[1] + t * d[1]))
    }

    #[test]
    fn first_hit_matches_brute_force_marching() {
        let f = random_field(7, 6, 4.0, 2);
        let mut r = Rng::new(3);
        for _ in 0..40 {
            let (theta, phi) = (r.f64() * 1.3, r.f64() * std::f64::consts::TAU);
            let d = [theta.sin() * phi.cos(), theta.sin() * phi.sin(), -theta.cos()];
            let o = [r.f64() * 7.0, r.f64() * 6.0, f.max() + 0.01];
            let t_len = (f.max() - f.min() + 0.02) / theta.cos();
            let exact = f.first_hit(o, d, t_len).expect("a downward ray through the slab must hit");
            let brute = brute_first_hit(&f, o, d, t_len).unwrap();
            // The brute hit is the first sample past the exact one, unless a
            // tangential graze lies between samples.
            assert!(brute >= exact - 1e-9 && brute - exact <= t_len * 1e-4 + 1e-9, "{exact} {brute}");
            let p = [o[0] + exact * d[0], o[1] + exact * d[1], o[2] + exact * d[2]];
            assert!((p[2] - f.bilinear(p[0], p[1])).abs() < 1e-9);
        }
    }

    #[test]
    fn shadow_height_matches_a_dense_supremum() {
        let f = random_field(6, 6, 3.0, 4);
        let mut r = Rng::new(5);
        for _ in 0..40 {
            let phi = r.f64() * std::f64::consts::TAU;
            let dir = [phi.cos(), phi.sin()];
            let cot = 0.2 + r.f64() * 2.0;
            let q = [r.f64() * 6.0, r.f64() * 6.0];
            let s = f.shadow_height(q, dir, cot, f64::INFINITY);
            let r_max = 3.0 / cot + 1.0;
            let n = 100_000;
            let dense = (0..=n)
                .map(|k| {
                    let t = r_max * k as f64 / n as f64;
                    f.bilinear(q[0] + t * dir[0], q[1] + t * dir[1]) - t * cot
                })
                .fold(f64::NEG_INFINITY, f64::max);
            // The dense max is below the supremum by at most slope * step.
            let slack = (3.0 * 2.0 + cot) * r_max / n as f64;
            assert!(s >= dense - 1e-9 && s - dense <= slack, "{s} {dense}");
        }
    }

    #[test]
    fn roots_are_the_smallest_in_the_segment() {
        // (s - 1)(s - 3) = s^2 - 4 s + 3.
        assert_eq!(first_root(3.0, -4.0, 1.0, 5.0), Some(1.0));
        assert_eq!(first_root(3.0, -4.0, 1.0, 0.5), None);
        assert_eq!(first_root(-1.0, 0.0, 0.0, 1.0), Some(0.0));
        assert_eq!(first_root(1.0, -2.0, 0.0, 1.0), Some(0.5));
        assert_eq!(first_root(1.0, 1.0, 1.0, 10.0), None);
    }
}
