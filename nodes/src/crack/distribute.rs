//! Site distribution after a 2D density (§9.2.1-9.2.2). The dissertation
//! uses Kopf et al.'s recursive Wang tiles; this is an equivalent fast
//! blue-noise method that hits the requested count exactly: weighted sample
//! elimination (Yuksel 2015). Draw `4 n` candidates from the density by
//! rejection, give each a local radius `r0 / sqrt(density / mean)`, and
//! repeatedly drop the candidate most crowded by its neighbours until `n` are
//! left. Everything runs sequentially from the seed, so the sites do not
//! depend on the thread count. Each kept centre then grows a polyline
//! (length, orientation, regularity, §9.2.1) whose centre of gravity it is.

use super::noise::turbulence;
use super::render::Domain;
use super::{CrackError, CrackParams, ScaleParams, Site};
use crate::rng::Rng;
use crate::Image;
use rayon::prelude::*;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// The density function used for one scale.
enum Density<'a> {
    Turbulence { randomness: f64, frequency: u32, octaves: u32, seed: u64 },
    Image(&'a Image, f64),
}

impl Density<'_> {
    /// An upper bound of the density.
    fn max(&self) -> f64 {
        match self {
            Density::Turbulence { .. } => 1.0,
            Density::Image(_, m) => *m,
        }
    }
    /// Density at `(u, v)` in `[0, 1)^2`.
    fn at(&self, u: f64, v: f64) -> f64 {
        match self {
            Density::Turbulence { randomness, frequency, octaves, seed } => {
                1.0 - randomness + randomness * turbulence(u, v, *frequency, *octaves, *seed)
            }
            Density::Image(img, _) => {
                let (w, h) = (img.width(), img.height());
                let x = (u * w as f64 - 0.5).clamp(0.0, (w - 1) as f64);
                let y = (v * h as f64 - 0.5).clamp(0.0, (h - 1) as f64);
                let (x0, y0) = (x.floor() as usize, y.floor() as usize);
                let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                let (fx, fy) = (x - x0 as f64, y - y0 as f64);
                let g = |x, y| img.get(x, y, 0) as f64;
                let a = g(x0, y0) + fx * (g(x1, y0) - g(x0, y0));
                let b = g(x0, y1) + fx * (g(x1, y1) - g(x0, y1));
                a + fy * (b - a)
            }
        }
    }
}

#[derive(PartialEq)]
struct Entry(f64, usize);
impl Eq for Entry {}
impl PartialOrd for Entry {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Entry {
    /// Largest weight first; ties: the larger index first (a fixed rule).
    fn cmp(&self, o: &Self) -> Ordering {
        self.0.total_cmp(&o.0).then(self.1.cmp(&o.1))
    }
}

/// Blue-noise sample centres (texel coordinates) following `density`; exactly
/// `n` of them unless the density is too sparse to draw candidates.
fn centres(dom: Domain, n: usize, density: &Density, rng: &mut Rng) -> Result<Vec<[f64; 2]>, CrackError> {
    if n == 0 {
        return Ok(Vec::new());
    }
    let m = 4 * n;
    let (w, h) = (dom.w as f64, dom.h as f64);
    let dmax = density.max();
    let mut cand = Vec::with_capacity(m);
    let mut dens = Vec::with_capacity(m);
    let max_tries = 256 * m as u64 + 4096;
    let mut tries = 0u64;
    // Rejection sampling: each try takes three numbers from the stream, so
    // tries can be drawn in batches and their densities evaluated in
    // parallel; acceptance then runs in order, as a sequential loop would.
    let mut batch: Vec<[f64; 3]> = Vec::new();
    while cand.len() < m {
        if tries >= max_tries {
            return Err(CrackError::SparseDensity { accepted: cand.len(), wanted: m, tries });
        }
        let want = ((m - cand.len()) as u64 * 2 + 64).min(max_tries - tries) as usize;
        batch.clear();
        batch.extend((0..want).map(|_| [rng.f64(), rng.f64(), rng.f64()]));
        let d: Vec<f64> = batch.par_iter().map(|t| density.at(t[0], t[1])).collect();
        for (t, d) in batch.iter().zip(d) {
            if cand.len() == m {
                break;
            }
            tries += 1;
            if t[2] * dmax < d {
                cand.push([t[0] * w, t[1] * h]);
                dens.push(d);
            }
        }
    }
    let mean = dens.iter().sum::<f64>() / m as f64;
    let r0 = (w * h / (2.0 * 3f64.sqrt() * n as f64)).sqrt();
    let radius: Vec<f64> = dens.iter().map(|&d| r0 * (mean / d).sqrt().clamp(0.5, 2.0)).collect();
    // Neighbours within r_i + r_j: a grid of cells of at least that size.
    let cell = 2.0 * radius.iter().fold(0.0f64, |a, &b| a.max(b));
    let (gw, gh) = ((w / cell).floor().max(1.0) as usize, (h / cell).floor().max(1.0) as usize);
    let (cw, ch) = (w / gw as f64, h / gh as f64);
    let mut grid: Vec<Vec<usize>> = vec![Vec::new(); gw * gh];
    let cell_of = |p: [f64; 2]| (((p[0] / cw) as usize).min(gw - 1), ((p[1] / ch) as usize).min(gh - 1));
    for (i, &p) in cand.iter().enumerate() {
        let (cx, cy) = cell_of(p);
        grid[cy * gw + cx].push(i);
    }
    let nbr: Vec<Vec<(usize, f64)>> = (0..m)
        .into_par_iter()
        .map(|i| {
            let p = cand[i];
            let (cx, cy) = cell_of(p);
            let mut seen = Vec::with_capacity(9);
            let mut list = Vec::new();
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (x, y) = (cx as i64 + dx, cy as i64 + dy);
                    let (x, y) = if dom.periodic {
                        (x.rem_euclid(gw as i64) as usize, y.rem_euclid(gh as i64) as usize)
                    } else if x < 0 || y < 0 || x >= gw as i64 || y >= gh as i64 {
                        continue;
                    } else {
                        (x as usize, y as usize)
                    };
                    let c = y * gw + x;
                    if seen.contains(&c) {
                        continue;
                    }
                    seen.push(c);
                    for &j in &grid[c] {
                        if j == i {
                            continue;
                        }
                        let rr = radius[i] + radius[j];
                        let dd = dom.delta(p, cand[j]);
                        let d2 = dd[0] * dd[0] + dd[1] * dd[1];
                        if d2 < rr * rr {
                            list.push((j, (1.0 - d2.sqrt() / rr).powi(8)));
                        }
                    }
                }
            }
            list.sort_by_key(|e| e.0);
            list
        })
        .collect();
    let mut weight: Vec<f64> = nbr.iter().map(|l| l.iter().map(|e| e.1).sum()).collect();
    let mut alive = vec![true; m];
    let mut heap: BinaryHeap<Entry> = weight.iter().enumerate().map(|(i, &wt)| Entry(wt, i)).collect();
    let mut left = m;
    while left > n {
        let Entry(wt, i) = heap.pop().expect("heap holds every live candidate");
        if !alive[i] || wt != weight[i] {
            continue;
        }
        alive[i] = false;
        left -= 1;
        for &(j, wij) in &nbr[i] {
            if alive[j] {
                weight[j] -= wij;
                heap.push(Entry(weight[j], j));
            }
        }
    }
    Ok(cand.iter().zip(&alive).filter(|(_, a)| **a).map(|(p, _)| *p).collect())
}

/// A polyline of `sp` shape around centre `c` (its centre of gravity).
fn grow(c: [f64; 2], spacing: f64, sp: &ScaleParams, scale: usize, rng: &mut Rng) -> Site {
    let irr = 1.0 - sp.regularity;
    let len = (sp.length * spacing * (1.0 + irr * 0.6 * (2.0 * rng.f64() - 1.0))).max(0.0);
    let theta = sp.orientation_deg.to_radians() + irr * std::f64::consts::PI * (rng.f64() - 0.5);
    let k = sp.segments;
    let bends: Vec<f64> = (0..k).map(|_| irr * 0.7 * rng.normal()).collect();
    if len <= 0.0 {
        return Site::new(scale, vec![c]);
    }
    let step = len / k as f64;
    // Walk from the origin with the bends centred on the mean direction.
    let mean_bend = bends.iter().sum::<f64>() / k as f64;
    let mut dir = theta;
    let mut pts = vec![[0.0, 0.0]];
    for b in &bends {
        dir += b - mean_bend;
        let last = *pts.last().unwrap();
        pts.push([last[0] + step * dir.cos(), last[1] + step * dir.sin()]);
    }
    let mut site = Site::new(scale, pts);
    let g = site.cog();
    for p in &mut site.points {
        p[0] += c[0] - g[0];
        p[1] += c[1] - g[1];
    }
    site
}

/// The sites of every scale, in scale order. `density` (channel 0, any size,
/// finite and `>= 0`, not all zero) replaces the turbulence for every scale.
pub fn distribute_sites(params: &CrackParams, density: Option<&Image>) -> Result<Vec<Site>, CrackError> {
    params.validate()?;
    let image_max = match density {
        Some(img) => {
            let c = img.channels();
            for (i, &v) in img.data().iter().enumerate().step_by(c) {
                if !v.is_finite() || v < 0.0 {
                    let p = i / c;
                    return Err(CrackError::BadDensity { x: p % img.width(), y: p / img.width(), value: v });
                }
            }
            let m = img.data().iter().step_by(c).fold(0.0f32, |a, &b| a.max(b)) as f64;
            if m <= 0.0 {
                return Err(CrackError::ZeroDensity);
            }
            m
        }
        None => 0.0,
    };
    let dom = Domain { w: params.width, h: params.height, periodic: params.tileable };
    let mut sites = Vec::new();
    for (k, sp) in params.scales.iter().enumerate() {
        let mut rng = Rng::stream(params.seed, k as u64);
        let dens = match density {
            Some(img) => Density::Image(img, image_max),
            None => Density::Turbulence {
                randomness: sp.randomness,
                frequency: sp.noise_frequency,
                octaves: sp.octaves,
                seed: rng.next_u64(),
            },
        };
        let cs = centres(dom, sp.sites, &dens, &mut rng)?;
        let spacing = ((params.width * params.height) as f64 / sp.sites.max(1) as f64).sqrt();
        for c in cs {
            sites.push(grow(c, spacing, sp, k, &mut rng));
        }
    }
    Ok(sites)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(n: usize, randomness: f64) -> CrackParams {
        CrackParams {
            width: 128,
            height: 128,
            scales: vec![ScaleParams { sites: n, randomness, ..ScaleParams::default() }],
            ..CrackParams::default()
        }
    }

    fn min_gap(sites: &[Site], dom: Domain) -> f64 {
        let c: Vec<_> = sites.iter().map(|s| s.cog()).collect();
        let mut best = f64::INFINITY;
        for i in 0..c.len() {
            for j in 0..i {
                best = best.min(dom.dist(c[i], c[j]));
            }
        }
        best
    }

    #[test]
    fn exact_count_centres_are_the_cogs_and_spacing_is_blue_noise() {
        let p = params(100, 0.0);
        let sites = distribute_sites(&p, None).unwrap();
        assert_eq!(sites.len(), 100);
        let dom = Domain { w: 128, h: 128, periodic: true };
        // Uniform random points: the expected minimum gap among 100 points on
        // 128^2 is ~ 128 / (100 sqrt(pi/2)) ~ 1; blue noise keeps far more.
        let r0 = (128.0f64 * 128.0 / (2.0 * 3f64.sqrt() * 100.0)).sqrt();
        assert!(min_gap(&sites, dom) > 0.5 * r0, "min gap {} vs r0 {r0}", min_gap(&sites, dom));
        for s in &sites {
            assert_eq!(s.points.len(), 4);
            let c = s.cog();
            assert!((0.0..128.0).contains(&c[0]) && (0.0..128.0).contains(&c[1]));
        }
    }

    #[test]
    fn density_image_concentrates_sites() {
        // Left half 9 times as dense as the right half.
        let mut d = Image::zeros(2, 1, 1);
        d.set(0, 0, 0, 9.0);
        d.set(1, 0, 0, 1.0);
        let mut p = params(200, 0.0);
        p.tileable = false;
        let sites = distribute_sites(&p, Some(&d)).unwrap();
        let left = sites.iter().filter(|s| s.cog()[0] < 64.0).count();
        assert!(left > 120, "{left} of 200 on the denser half");
    }

    #[test]
    fn regular_sites_are_straight_and_aligned() {
        let mut p = params(30, 0.3);
        p.scales[0].regularity = 1.0;
        p.scales[0].orientation_deg = 90.0;
        let spacing = (128.0f64 * 128.0 / 30.0).sqrt();
        for s in distribute_sites(&p, None).unwrap() {
            let (a, b) = (s.points[0], *s.points.last().unwrap());
            assert!((a[0] - b[0]).abs() < 1e-9, "vertical");
            assert!(((b[1] - a[1]).abs() - 0.6 * spacing).abs() < 1e-9, "length");
        }
        p.scales[0].length = 0.0;
        assert!(distribute_sites(&p, None).unwrap().iter().all(|s| s.points.len() == 1));
    }

    #[test]
    fn zero_and_one_site_and_sparse_density() {
        assert!(distribute_sites(&params(0, 0.5), None).unwrap().is_empty());
        assert_eq!(distribute_sites(&params(1, 0.5), None).unwrap().len(), 1);
        let mut d = Image::zeros(512, 512, 1);
        d.set(3, 3, 0, 1.0);
        let p = CrackParams { width: 512, height: 512, ..params(200, 0.0) };
        assert!(matches!(distribute_sites(&p, Some(&d)), Err(CrackError::SparseDensity { .. })));
    }
}
