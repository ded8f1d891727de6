//! Direction sets on the upper hemisphere: the measurement layouts a BTF is
//! sampled on (Bonn 81, UBO dome 151, or any custom list), with the look-ups
//! that resampling and rendering need.

use crate::vec3::{dot, unit_or_z};
use serde::{Deserialize, Serialize};

/// One sampled direction: angles in degrees as the formats store them, and
/// the unit vector `(sin t cos p, sin t sin p, cos t)` derived from them.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Direction {
    pub theta_deg: f64,
    pub phi_deg: f64,
}

impl Direction {
    pub fn new(theta_deg: f64, phi_deg: f64) -> Self {
        Self { theta_deg, phi_deg }
    }

    /// Unit vector; +z is the surface normal, phi runs from +x towards +y.
    pub fn vector(&self) -> [f64; 3] {
        let (t, p) = (self.theta_deg.to_radians(), self.phi_deg.to_radians());
        [t.sin() * p.cos(), t.sin() * p.sin(), t.cos()]
    }

    /// Direction of a (not necessarily normalised) vector.
    pub fn from_vector(v: [f64; 3]) -> Self {
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(f64::MIN_POSITIVE);
        let theta = (v[2] / n).clamp(-1.0, 1.0).acos().to_degrees();
        let mut phi = v[1].atan2(v[0]).to_degrees();
        if phi < 0.0 {
            phi += 360.0;
        }
        Self::new(theta, phi)
    }
}

/// An ordered set of directions. The order is the index order of the BTF's
/// view or light axis, so it is part of the data, not a detail.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sampling {
    /// A label for reports ("bonn81", "dome151", "custom").
    pub name: String,
    dirs: Vec<Direction>,
    #[serde(skip)]
    vectors: Vec<[f64; 3]>,
}

/// Rings of a ring-structured sampling: (theta in degrees, count, phi offset in degrees).
fn from_rings(name: &str, rings: &[(f64, usize, f64)]) -> Sampling {
    let mut dirs = Vec::new();
    for &(theta, count, offset) in rings {
        for k in 0..count {
            let phi = offset + k as f64 * 360.0 / count as f64;
            dirs.push(Direction::new(theta, phi));
        }
    }
    Sampling::custom(name, dirs)
}

impl Sampling {
    /// The Bonn/UBO2003 hemisphere: theta 0..75 in 15 degree rings of
    /// 1/6/12/18/20/24 azimuths, 81 directions, ring by ring, ascending phi.
    pub fn bonn81() -> Self {
        from_rings(
            "bonn81",
            &[(0.0, 1, 0.0), (15.0, 6, 0.0), (30.0, 12, 0.0), (45.0, 18, 0.0), (60.0, 20, 0.0), (75.0, 24, 0.0)],
        )
    }

    /// The UBO2014 dome sampling of 151 directions (bonn-btf.md section 10.2).
    pub fn dome151() -> Self {
        from_rings(
            "dome151",
            &[
                (0.0, 1, 0.0),
                (11.0, 6, 15.0),
                (23.5, 12, 0.0),
                (30.0, 12, 15.0),
                (37.5, 12, 0.0),
                (45.0, 18, 0.0),
                (52.5, 18, 7.5),
                (60.0, 24, 0.0),
                (67.5, 24, 7.5),
                (75.0, 24, 0.0),
            ],
        )
    }

    /// A coarse ring sampling for fast tests and previews: `rings` rings up
    /// to `max_theta_deg`, with about 6 more azimuths per ring.
    pub fn rings(rings: usize, max_theta_deg: f64) -> Self {
        let mut spec = vec![(0.0, 1, 0.0)];
        for r in 1..=rings {
            spec.push((max_theta_deg * r as f64 / rings as f64, 6 * r, 0.0));
        }
        from_rings(&format!("rings{rings}"), &spec)
    }

    pub fn custom(name: &str, dirs: Vec<Direction>) -> Self {
        let vectors = dirs.iter().map(Direction::vector).collect();
        Self { name: name.to_string(), dirs, vectors }
    }

    /// Restores the derived unit vectors after deserialisation.
    pub fn rebuild(mut self) -> Self {
        self.vectors = self.dirs.iter().map(Direction::vector).collect();
        self
    }

    pub fn len(&self) -> usize {
        self.dirs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.dirs.is_empty()
    }

    pub fn directions(&self) -> &[Direction] {
        &self.dirs
    }

    pub fn direction(&self, i: usize) -> Direction {
        self.dirs[i]
    }

    /// Unit vector of direction `i`.
    pub fn vector(&self, i: usize) -> [f64; 3] {
        self.vectors[i]
    }

    pub fn vectors(&self) -> &[[f64; 3]] {
        &self.vectors
    }

    /// Index of the sampled direction closest in angle to `v` (ties: lowest index).
    pub fn nearest(&self, v: [f64; 3]) -> usize {
        let v = unit_or_z(v);
        let mut best = (0, f64::NEG_INFINITY);
        for (i, d) in self.vectors.iter().enumerate() {
            let c = dot(*d, v);
            if c > best.1 {
                best = (i, c);
            }
        }
        best.0
    }

    /// Interpolation weights of arbitrary direction `v`: the three nearest
    /// sampled directions, weighted by inverse angular distance (an exact hit
    /// returns that direction with weight 1). Weights are non-negative and sum
    /// to one, so interpolated data stays inside the range of its samples.
    pub fn interpolate(&self, v: [f64; 3]) -> Vec<(usize, f64)> {
        let v = unit_or_z(v);
        let mut near: Vec<(usize, f64)> =
            self.vectors.iter().enumerate().map(|(i, d)| (i, dot(*d, v).clamp(-1.0, 1.0).acos())).collect();
        near.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        near.truncate(3);
        if near[0].1 < 1e-9 {
            return vec![(near[0].0, 1.0)];
        }
        let w: Vec<f64> = near.iter().map(|&(_, a)| 1.0 / a).collect();
        let total: f64 = w.iter().sum();
        near.iter().zip(w).map(|(&(i, _), w)| (i, w / total)).collect()
    }

    /// Quadrature weights (solid angle per direction) from the Voronoi-like
    /// share of the hemisphere each sample is nearest to, estimated on a fixed
    /// deterministic grid; they sum to 2 pi.
    pub fn solid_angles(&self) -> Vec<f64> {
        let n_t = 90;
        let n_p = 180;
        let mut w = vec![0.0; self.len()];
        for it in 0..n_t {
            let t0 = (it as f64) / n_t as f64 * std::f64::consts::FRAC_PI_2;
            let t1 = (it as f64 + 1.0) / n_t as f64 * std::f64::consts::FRAC_PI_2;
            let area = (t0.cos() - t1.cos()) * std::f64::consts::TAU / n_p as f64;
            let t = 0.5 * (t0 + t1);
            for ip in 0..n_p {
                let p = (ip as f64 + 0.5) / n_p as f64 * std::f64::consts::TAU;
                let v = [t.sin() * p.cos(), t.sin() * p.sin(), t.cos()];
                w[self.nearest(v)] += area;
            }
        }
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standard_samplings_have_their_published_counts() {
        assert_eq!(Sampling::bonn81().len(), 81);
        assert_eq!(Sampling::dome151().len(), 151);
        let s = Sampling::bonn81();
        assert_eq!(s.direction(1), Direction::new(15.0, 0.0));
        assert_eq!(s.direction(2), Direction::new(15.0, 60.0));
        assert_eq!(s.direction(80), Direction::new(75.0, 345.0));
    }

    #[test]
    fn nearest_finds_every_sample_itself() {
        let s = Sampling::dome151();
        for i in 0..s.len() {
            assert_eq!(s.nearest(s.vector(i)), i);
            assert_eq!(s.interpolate(s.vector(i)), vec![(i, 1.0)]);
        }
    }

    #[test]
    fn interpolation_weights_are_a_partition_of_unity() {
        let s = Sampling::bonn81();
        let w = s.interpolate(Direction::new(37.0, 101.0).vector());
        assert_eq!(w.len(), 3);
        let sum: f64 = w.iter().map(|x| x.1).sum();
        assert!((sum - 1.0).abs() < 1e-12);
        assert!(w.iter().all(|x| x.1 > 0.0));
    }

    #[test]
    fn solid_angles_cover_the_hemisphere() {
        let w = Sampling::bonn81().solid_angles();
        let total: f64 = w.iter().sum();
        assert!((total - std::f64::consts::TAU).abs() < 1e-9, "{total}");
        assert!(w.iter().all(|&x| x > 0.0));
    }

    #[test]
    fn vector_and_angles_round_trip() {
        let d = Direction::new(33.0, 250.0);
        let e = Direction::from_vector(d.vector());
        assert!((d.theta_deg - e.theta_deg).abs() < 1e-9);
        assert!((d.phi_deg - e.phi_deg).abs() < 1e-9);
    }
}
