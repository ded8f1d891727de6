//! Barycentric interpolation between the directions of a [`Sampling`].
//!
//! The three-nearest inverse-angle weights of [`Sampling::interpolate`] are
//! far from the identity near a sample: a direction 1.8 degrees from a sample
//! of a 15-degree sampling already gives 20 % of its weight to neighbours, so
//! rotating a BTF by the small frames of a rough surface blurred it more than
//! a rank-8 factorization does. Barycentric weights on the sampling's
//! spherical Delaunay triangulation move weight in proportion to the
//! distance (linear on every triangle, exact at samples and continuous).
//!
//! The triangulation is the planar Delaunay triangulation of the
//! stereographic projection from the south pole, which maps circles on the
//! sphere to circles, so it is the spherical Delaunay triangulation of a
//! hemispherical sampling. A direction outside the sampled region (below its
//! outermost ring) takes the nearest point of the region's boundary.

use super::Sampling;
use crate::vec3::{cross, dot, unit_or_z};

/// Cells per axis of the point-location grid.
const GRID: usize = 16;

/// A direction as at most three `(sample, weight)` pairs: weights are
/// non-negative and sum to one.
pub type Weights = Vec<(usize, f64)>;

#[derive(Clone, Debug)]
pub struct Triangulation {
    sampling: Sampling,
    vectors: Vec<[f64; 3]>,
    /// Vertex indices and the inverse of the matrix whose columns are the vertices.
    triangles: Vec<([usize; 3], [[f64; 3]; 3])>,
    /// Consecutive vertices of the boundary of the sampled region.
    boundary: Vec<(usize, usize)>,
    /// Half-width of the grid in stereographic coordinates.
    extent: f64,
    /// Candidate triangles per grid cell.
    cells: Vec<Vec<u32>>,
}

fn stereo(v: [f64; 3]) -> Option<[f64; 2]> {
    let d = 1.0 + v[2];
    (d > 1e-9).then(|| [v[0] / d, v[1] / d])
}

fn inverse(m: [[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    // Columns are the vertices: the inverse's rows are the scaled cross products.
    let (a, b, c) = ([m[0][0], m[1][0], m[2][0]], [m[0][1], m[1][1], m[2][1]], [m[0][2], m[1][2], m[2][2]]);
    let det = dot(a, cross(b, c));
    if det.abs() < 1e-14 {
        return None;
    }
    let rows = [cross(b, c), cross(c, a), cross(a, b)];
    Some(rows.map(|r| r.map(|x| x / det)))
}

fn normalize(v: [f64; 3]) -> [f64; 3] {
    let n = dot(v, v).sqrt();
    v.map(|x| x / n)
}

impl Triangulation {
    pub fn new(s: &Sampling) -> Self {
        let vectors = s.vectors().to_vec();
        let projected: Vec<Option<[f64; 2]>> = vectors.iter().map(|&v| stereo(v)).collect();
        let mut out = Self {
            sampling: s.clone(),
            vectors,
            triangles: Vec::new(),
            boundary: Vec::new(),
            extent: 1.0,
            cells: Vec::new(),
        };
        if projected.iter().any(Option::is_none) || out.vectors.len() < 3 {
            return out;
        }
        let points: Vec<delaunator::Point> =
            projected.iter().map(|p| p.unwrap()).map(|[x, y]| delaunator::Point { x, y }).collect();
        let t = delaunator::triangulate(&points);
        for tri in t.triangles.chunks_exact(3) {
            let [i, j, k] = [tri[0], tri[1], tri[2]];
            let (a, b, c) = (out.vectors[i], out.vectors[j], out.vectors[k]);
            let m = [[a[0], b[0], c[0]], [a[1], b[1], c[1]], [a[2], b[2], c[2]]];
            if let Some(inv) = inverse(m) {
                out.triangles.push(([i, j, k], inv));
            }
        }
        if out.triangles.is_empty() {
            return out;
        }
        let h = &t.hull;
        out.boundary = (0..h.len()).map(|k| (h[k], h[(k + 1) % h.len()])).collect();
        out.extent = points.iter().map(|p| p.x.abs().max(p.y.abs())).fold(0.0, f64::max) * 1.0001 + 1e-9;
        out.cells = vec![Vec::new(); GRID * GRID];
        for (n, (v, _)) in out.triangles.iter().enumerate() {
            // The spherical edges project to arcs: their midpoints widen the box.
            let mut pts: Vec<[f64; 3]> = v.iter().map(|&i| out.vectors[i]).collect();
            for e in 0..3 {
                let (a, b) = (out.vectors[v[e]], out.vectors[v[(e + 1) % 3]]);
                pts.push(normalize([a[0] + b[0], a[1] + b[1], a[2] + b[2]]));
            }
            let p: Vec<[f64; 2]> = pts.iter().filter_map(|&q| stereo(q)).collect();
            let lo = [
                p.iter().map(|q| q[0]).fold(f64::INFINITY, f64::min),
                p.iter().map(|q| q[1]).fold(f64::INFINITY, f64::min),
            ];
            let hi = [
                p.iter().map(|q| q[0]).fold(f64::NEG_INFINITY, f64::max),
                p.iter().map(|q| q[1]).fold(f64::NEG_INFINITY, f64::max),
            ];
            let (x0, y0) = (out.cell_of(lo[0]), out.cell_of(lo[1]));
            let (x1, y1) = (out.cell_of(hi[0]), out.cell_of(hi[1]));
            for y in y0..=y1 {
                for x in x0..=x1 {
                    out.cells[y * GRID + x].push(n as u32);
                }
            }
        }
        out
    }

    fn cell_of(&self, c: f64) -> usize {
        (((c / self.extent + 1.0) * 0.5 * GRID as f64).floor().max(0.0) as usize).min(GRID - 1)
    }

    fn inside(&self, n: usize, v: [f64; 3]) -> Option<Weights> {
        let (idx, inv) = &self.triangles[n];
        let l = inv.map(|r| dot(r, v));
        if l.iter().any(|&x| x < -1e-12) {
            return None;
        }
        // Snap round-off (a sample hit gives 1e-16 on the other vertices).
        let l = l.map(|x| if x > 1e-12 { x } else { 0.0 });
        let total: f64 = l.iter().sum();
        if total <= 0.0 {
            return None;
        }
        Some(idx.iter().zip(l).filter(|(_, w)| *w > 0.0).map(|(&i, w)| (i, w / total)).collect())
    }

    pub fn sampling(&self) -> &Sampling {
        &self.sampling
    }

    /// Interpolation weights of direction `v` (normalised; a zero vector
    /// reads the zenith). Samplings that cannot be triangulated (fewer than
    /// three directions, all on one great circle) use [`Sampling::interpolate`]'s rule.
    pub fn weights(&self, v: [f64; 3]) -> Weights {
        let v = unit_or_z(v);
        if self.triangles.is_empty() {
            return self.sampling.interpolate(v);
        }
        if let Some(p) = stereo(v) {
            if p[0].abs() < self.extent && p[1].abs() < self.extent {
                let cell = self.cell_of(p[1]) * GRID + self.cell_of(p[0]);
                if let Some(w) = self.cells[cell].iter().find_map(|&n| self.inside(n as usize, v)) {
                    return w;
                }
                if let Some(w) = (0..self.triangles.len()).find_map(|n| self.inside(n, v)) {
                    return w;
                }
            }
        }
        self.nearest_on_boundary(v)
    }

    /// The nearest point of the boundary arcs, as weights of their two ends.
    fn nearest_on_boundary(&self, v: [f64; 3]) -> Weights {
        let mut best: (f64, Weights) = (f64::NEG_INFINITY, Vec::new());
        for &(i, j) in &self.boundary {
            let (a, b) = (self.vectors[i], self.vectors[j]);
            let mut consider = |score: f64, w: Weights| {
                if score > best.0 {
                    best = (score, w);
                }
            };
            consider(dot(v, a), vec![(i, 1.0)]);
            consider(dot(v, b), vec![(j, 1.0)]);
            let n = cross(a, b);
            let nn = dot(n, n);
            if nn < 1e-18 {
                continue;
            }
            let s = dot(v, n) / nn;
            let p = [v[0] - s * n[0], v[1] - s * n[1], v[2] - s * n[2]];
            // p = alpha a + beta b by the 2 x 2 Gram system.
            let (aa, ab, bb) = (dot(a, a), dot(a, b), dot(b, b));
            let det = aa * bb - ab * ab;
            let (ap, bp) = (dot(a, p), dot(b, p));
            let (alpha, beta) = ((bb * ap - ab * bp) / det, (aa * bp - ab * ap) / det);
            if alpha >= 0.0 && beta >= 0.0 && alpha + beta > 0.0 {
                let q = normalize([alpha * a[0] + beta * b[0], alpha * a[1] + beta * b[1], alpha * a[2] + beta * b[2]]);
                let t = alpha + beta;
                consider(dot(v, q), vec![(i, alpha / t), (j, beta / t)]);
            }
        }
        best.1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Direction;

    fn point(w: &Weights, s: &Sampling) -> [f64; 3] {
        let mut p = [0.0; 3];
        for &(i, x) in w {
            for (pk, vk) in p.iter_mut().zip(s.vector(i)) {
                *pk += x * vk;
            }
        }
        p
    }

    #[test]
    fn samples_are_exact_and_weights_reproduce_the_direction_inside_the_region() {
        for s in [Sampling::bonn81(), Sampling::rings(5, 75.0), Sampling::dome151()] {
            let t = Triangulation::new(&s);
            for i in 0..s.len() {
                assert_eq!(t.weights(s.vector(i)), vec![(i, 1.0)], "{} sample {i}", s.name);
            }
            // Inside, the weighted sum of the vertices is parallel to the query
            // (gnomonic barycentric coordinates), weights >= 0 summing to 1.
            for k in 0..400 {
                let d = Direction::new(70.0 * ((k * 37 % 100) as f64 / 100.0), (k * 53) as f64 % 360.0).vector();
                let w = t.weights(d);
                assert!(w.len() <= 3 && w.iter().all(|x| x.1 >= 0.0));
                assert!((w.iter().map(|x| x.1).sum::<f64>() - 1.0).abs() < 1e-12);
                let p = normalize(point(&w, &s));
                assert!(dot(p, d) > 1.0 - 1e-12, "{} {d:?}", s.name);
            }
        }
    }

    #[test]
    fn weight_leaves_a_sample_in_proportion_to_the_distance() {
        // 1.8 degrees off the zenith of a 15-degree sampling: barycentric weights
        // keep 87 % on the zenith, inverse-angle weights 79 %.
        let s = Sampling::rings(5, 75.0);
        let t = Triangulation::new(&s);
        let d = Direction::new(1.8, 10.0).vector();
        let on_zenith = |w: &Weights| w.iter().find(|x| x.0 == 0).map_or(0.0, |x| x.1);
        let (b, i) = (on_zenith(&t.weights(d)), on_zenith(&s.interpolate(d)));
        assert!(b > 0.85 && b < 0.9 && i < 0.8, "barycentric {b}, inverse-angle {i}");
    }

    #[test]
    fn directions_beyond_the_outer_ring_read_its_nearest_boundary_point() {
        let s = Sampling::rings(5, 75.0);
        let t = Triangulation::new(&s);
        // Exactly below an outer-ring sample: that sample alone.
        let w = t.weights(Direction::new(85.0, 0.0).vector());
        assert_eq!(w.len(), 1);
        assert!((s.direction(w[0].0).theta_deg - 75.0).abs() < 1e-9 && s.direction(w[0].0).phi_deg.abs() < 1e-9);
        // Between two outer samples (12 degrees apart): both, equally.
        let w = t.weights(Direction::new(88.0, 6.0).vector());
        assert_eq!(w.len(), 2, "{w:?}");
        assert!((w[0].1 - 0.5).abs() < 0.05, "{w:?}");
        // Straight down and a zero vector stay finite.
        for v in [[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [1e-9, 0.0, -1.0]] {
            let w = t.weights(v);
            assert!(!w.is_empty() && w.iter().all(|x| x.1.is_finite()));
        }
    }

    #[test]
    fn degenerate_samplings_fall_back_to_inverse_angle_weights() {
        let s = Sampling::custom("two", vec![Direction::new(0.0, 0.0), Direction::new(30.0, 0.0)]);
        let t = Triangulation::new(&s);
        let d = Direction::new(10.0, 0.0).vector();
        assert_eq!(t.weights(d), s.interpolate(d));
    }
}
