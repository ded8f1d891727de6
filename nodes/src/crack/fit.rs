//! Fitting a crack pattern to a height map (§9.2.4): detect the cracks by a
//! marker-based watershed (priority flood from the plateaus), take the
//! medial axis of each cell (ridge of the distance to its border) and reduce
//! its core to a polyline site, then estimate the crack width and depth
//! factor by least squares against the input, and the shape statistics
//! (length, orientation, regularity) from the recovered sites.

use super::edt::{edt, NONE};
use super::render::gaussian_blur;
use super::{render, CrackError, CrackParams, CrackPattern, ScaleParams, Site};
use crate::Image;
use serde::{Deserialize, Serialize};
use std::cmp::Reverse;
use std::collections::{BinaryHeap, VecDeque};

/// Parameters of the fit (RON: `FitParams(tileable: true, segments: 3)`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FitParams {
    /// Treat the height map as a tile (periodic neighbours). Default true.
    pub tileable: bool,
    /// Segments of each fitted polyline. Default 3; `1..=32`.
    pub segments: usize,
    /// Gaussian pre-smoothing sigma before segmentation, texels. Default 0.7; `[0, 16]`.
    pub smooth: f64,
    /// Watershed markers are the connected texels within this fraction of the
    /// height range below the plateau level. Default 0.25; `(0, 1)`.
    pub marker_level: f64,
    /// Marker components smaller than this many texels are dropped (their
    /// texels are flooded by neighbours). Default 6; `1..`.
    pub min_cell_area: usize,
    /// Medial-axis texels kept for the site are those whose distance to the
    /// cell border is at least `core` times the cell's largest. Default 0.6; `(0, 1]`.
    pub core: f64,
    /// Seed recorded in the fitted params. Default 1.
    pub seed: u64,
}

impl Default for FitParams {
    fn default() -> Self {
        Self { tileable: true, segments: 3, smooth: 0.7, marker_level: 0.25, min_cell_area: 6, core: 0.6, seed: 1 }
    }
}

/// The fitted pattern, its Pearson correlation with the input height and the
/// number of watershed cells found.
#[derive(Clone, Debug, PartialEq)]
pub struct CrackFit {
    pub pattern: CrackPattern,
    pub correlation: f64,
    pub cells: usize,
}

fn neighbours(x: usize, y: usize, w: usize, h: usize, periodic: bool) -> impl Iterator<Item = usize> {
    let d = [(1i64, 0i64), (0, 1), (-1, 0), (0, -1)];
    d.into_iter().filter_map(move |(dx, dy)| {
        let (nx, ny) = (x as i64 + dx, y as i64 + dy);
        if periodic {
            Some(ny.rem_euclid(h as i64) as usize * w + nx.rem_euclid(w as i64) as usize)
        } else if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
            None
        } else {
            Some(ny as usize * w + nx as usize)
        }
    })
}

/// Marker-based watershed by priority flood: starting from the labelled
/// `markers` (`NONE` = unlabelled), texels are taken lowest `elevation`
/// first (ties: first queued) and hand their label to unlabelled
/// 4-neighbours. Every texel connected to a marker ends labelled; the
/// borders between labels follow the ridges of `elevation`.
pub fn watershed(elevation: &[f32], w: usize, h: usize, markers: &[u32], periodic: bool) -> Vec<u32> {
    assert_eq!(elevation.len(), w * h, "watershed elevation");
    assert_eq!(markers.len(), w * h, "watershed markers");
    let mut label = markers.to_vec();
    let key = |e: f32| {
        // Order-preserving map of f32 to u32.
        let b = e.to_bits();
        if b >> 31 == 1 {
            !b
        } else {
            b | 0x8000_0000
        }
    };
    let mut heap = BinaryHeap::new();
    let mut seq = 0u64;
    for (j, &l) in label.iter().enumerate() {
        if l != NONE {
            heap.push(Reverse((key(elevation[j]), seq, j)));
            seq += 1;
        }
    }
    while let Some(Reverse((k, _, j))) = heap.pop() {
        let (x, y) = (j % w, j / w);
        for nb in neighbours(x, y, w, h, periodic) {
            if label[nb] == NONE {
                label[nb] = label[j];
                heap.push(Reverse((key(elevation[nb]).max(k), seq, nb)));
                seq += 1;
            }
        }
    }
    label
}

/// Connected components (4-neighbours) of `mask`, labelled in scan order;
/// components smaller than `min_area` stay `NONE`.
fn components(mask: &[bool], w: usize, h: usize, periodic: bool, min_area: usize) -> (Vec<u32>, usize) {
    let mut label = vec![NONE; w * h];
    let mut seen = vec![false; w * h];
    let mut count = 0u32;
    let mut queue = VecDeque::new();
    for start in 0..w * h {
        if !mask[start] || seen[start] {
            continue;
        }
        let mut members = vec![start];
        seen[start] = true;
        queue.push_back(start);
        while let Some(j) = queue.pop_front() {
            for nb in neighbours(j % w, j / w, w, h, periodic) {
                if mask[nb] && !seen[nb] {
                    seen[nb] = true;
                    members.push(nb);
                    queue.push_back(nb);
                }
            }
        }
        if members.len() >= min_area {
            for m in members {
                label[m] = count;
            }
            count += 1;
        }
    }
    (label, count as usize)
}

/// A polyline through the core of a cell's medial axis: the points are
/// projected on their principal axis, which is cut into `segments` pieces;
/// each vertex sits at the mean perpendicular offset of the points near it.
fn polyline_from(points: &[[f64; 2]], segments: usize) -> Vec<[f64; 2]> {
    let n = points.len() as f64;
    let m = points.iter().fold([0.0, 0.0], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n]);
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in points {
        let (dx, dy) = (p[0] - m[0], p[1] - m[1]);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let e = [angle.cos(), angle.sin()];
    let nrm = [-e[1], e[0]];
    let proj: Vec<(f64, f64)> = points
        .iter()
        .map(|p| {
            let d = [p[0] - m[0], p[1] - m[1]];
            (d[0] * e[0] + d[1] * e[1], d[0] * nrm[0] + d[1] * nrm[1])
        })
        .collect();
    let tmin = proj.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
    let tmax = proj.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
    if tmax - tmin < 1.0 {
        return vec![m];
    }
    let step = (tmax - tmin) / segments as f64;
    (0..=segments)
        .map(|k| {
            let t = tmin + k as f64 * step;
            let near: Vec<f64> = proj.iter().filter(|p| (p.0 - t).abs() <= 0.5 * step.max(1.0)).map(|p| p.1).collect();
            let off = if near.is_empty() { 0.0 } else { near.iter().sum::<f64>() / near.len() as f64 };
            [m[0] + t * e[0] + off * nrm[0], m[1] + t * e[1] + off * nrm[1]]
        })
        .collect()
}

fn pearson(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len() as f64;
    let ma = a.iter().map(|&v| v as f64).sum::<f64>() / n;
    let mb = b.iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (x as f64 - ma, y as f64 - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    if saa <= 0.0 || sbb <= 0.0 {
        return 0.0;
    }
    sab / (saa * sbb).sqrt()
}

/// Fits a one-scale crack pattern to channel 0 of `height` (cracks are low).
pub fn fit(height: &Image, p: &FitParams) -> Result<CrackFit, CrackError> {
    let (w, h) = (height.width(), height.height());
    if w == 0 || h == 0 || height.channels() == 0 {
        return Err(CrackError::BadImage { expected: "a non-empty height map", got: format!("{w}x{h}") });
    }
    let checks = [
        ("segments", p.segments as f64, (1..=32).contains(&p.segments), "1..=32"),
        ("smooth", p.smooth, (0.0..=16.0).contains(&p.smooth), "[0, 16]"),
        ("marker_level", p.marker_level, p.marker_level > 0.0 && p.marker_level < 1.0, "(0, 1)"),
        ("min_cell_area", p.min_cell_area as f64, p.min_cell_area >= 1, "1.."),
        ("core", p.core, p.core > 0.0 && p.core <= 1.0, "(0, 1]"),
    ];
    for (name, value, ok, range) in checks {
        super::check(name, value, ok, range)?;
    }
    let raw: Vec<f32> = (0..w * h).map(|j| height.data()[j * height.channels()]).collect();
    if let Some(j) = raw.iter().position(|v| !v.is_finite()) {
        return Err(CrackError::NonFinite { what: "height sample", index: j });
    }
    let periodic = p.tileable;
    let mut sorted = raw.clone();
    sorted.sort_by(f32::total_cmp);
    let plateau = sorted[((sorted.len() - 1) as f64 * 0.99) as usize];
    let observed: Vec<f32> = raw.iter().map(|&v| v - plateau).collect();

    let mut smooth = raw.clone();
    gaussian_blur(&mut smooth, w, h, p.smooth, periodic);
    let (lo, hi) = smooth.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let mut params = CrackParams {
        width: w,
        height: h,
        seed: p.seed,
        tileable: periodic,
        scales: vec![ScaleParams { sites: 0, segments: p.segments, ..ScaleParams::default() }],
        ..CrackParams::default()
    };
    params.max_texels = params.max_texels.max(w * h);
    if hi - lo <= f32::EPSILON * hi.abs().max(lo.abs()).max(1.0) * 16.0 {
        // A flat map has no cracks: the empty pattern.
        let height = render(&[], &params)?;
        return Ok(CrackFit { pattern: CrackPattern { params, sites: vec![], height }, correlation: 0.0, cells: 0 });
    }
    let level = hi - p.marker_level as f32 * (hi - lo);
    let mask: Vec<bool> = smooth.iter().map(|&v| v >= level).collect();
    let (markers, cells) = components(&mask, w, h, periodic, p.min_cell_area);
    let elevation: Vec<f32> = smooth.iter().map(|&v| -v).collect();
    let label = watershed(&elevation, w, h, &markers, periodic);

    // Distance of every texel to its cell border.
    let border: Vec<f64> = (0..w * h)
        .map(|j| {
            let diff = neighbours(j % w, j / w, w, h, periodic).any(|nb| label[nb] != label[j]);
            if diff {
                0.0
            } else {
                f64::INFINITY
            }
        })
        .collect();
    let ids: Vec<u32> = (0..(w * h) as u32).collect();
    let dt = edt(w, h, &border, &ids, periodic);
    let d: Vec<f64> = dt.d2.iter().map(|v| if v.is_finite() { v.sqrt() } else { (w + h) as f64 }).collect();
    let mut best = vec![(f64::NEG_INFINITY, 0usize); cells];
    for j in 0..w * h {
        let l = label[j];
        if l != NONE && d[j] > best[l as usize].0 {
            best[l as usize] = (d[j], j);
        }
    }
    // Medial axis: texels whose distance is a local maximum along some axis.
    let at = |x: i64, y: i64| -> Option<f64> {
        if periodic {
            Some(d[y.rem_euclid(h as i64) as usize * w + x.rem_euclid(w as i64) as usize])
        } else if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
            None
        } else {
            Some(d[y as usize * w + x as usize])
        }
    };
    let mut core: Vec<Vec<[f64; 2]>> = vec![Vec::new(); cells];
    for j in 0..w * h {
        let l = label[j];
        if l == NONE {
            continue;
        }
        let (x, y) = ((j % w) as i64, (j / w) as i64);
        let (dmax, ref_j) = best[l as usize];
        if d[j] < p.core * dmax {
            continue;
        }
        let ridge = [(1, 0), (0, 1), (1, 1), (1, -1)].iter().any(|&(dx, dy)| {
            let a = at(x + dx, y + dy).unwrap_or(0.0);
            let b = at(x - dx, y - dy).unwrap_or(0.0);
            d[j] >= a && d[j] >= b
        });
        if ridge {
            // Unwrap relative to the cell's deepest texel.
            let (rx, ry) = ((ref_j % w) as f64, (ref_j / w) as f64);
            let mut px = x as f64;
            let mut py = y as f64;
            if periodic {
                px -= ((px - rx) / w as f64).round() * w as f64;
                py -= ((py - ry) / h as f64).round() * h as f64;
            }
            core[l as usize].push([px + 0.5, py + 0.5]);
        }
    }
    let mut sites = Vec::with_capacity(cells);
    for pts in core.iter().filter(|c| !c.is_empty()) {
        let mut poly = polyline_from(pts, p.segments);
        let c = Site::new(0, poly.clone()).cog();
        if periodic {
            let sx = (c[0] / w as f64).floor() * w as f64;
            let sy = (c[1] / h as f64).floor() * h as f64;
            for q in &mut poly {
                q[0] -= sx;
                q[1] -= sy;
            }
        }
        sites.push(Site::new(0, poly));
    }

    // Shape statistics of the sites.
    let n = sites.len();
    let spacing = ((w * h) as f64 / n.max(1) as f64).sqrt();
    let (mut c2, mut s2) = (0.0, 0.0);
    for s in &sites {
        let (a, b) = (s.points[0], *s.points.last().unwrap());
        let ang = (b[1] - a[1]).atan2(b[0] - a[0]);
        let l = s.length();
        c2 += l * (2.0 * ang).cos();
        s2 += l * (2.0 * ang).sin();
    }
    let total_len: f64 = sites.iter().map(|s| s.length()).sum();
    let resultant = if total_len > 0.0 { (c2 * c2 + s2 * s2).sqrt() / total_len } else { 1.0 };
    params.max_sites = params.max_sites.max(n);
    params.scales[0] = ScaleParams {
        sites: n,
        orientation_deg: (0.5 * s2.atan2(c2)).to_degrees(),
        regularity: resultant.clamp(0.0, 1.0),
        segments: p.segments,
        amount: 1.0,
        blur: 0.0,
        ..ScaleParams::default()
    };

    // The medial-axis core is shorter or longer than the site it came from:
    // search a global length factor about each site's centre and the crack
    // width; for each, the depth factor is a least-squares fit.
    let scaled = |k: f64| -> Vec<Site> {
        sites
            .iter()
            .map(|s| {
                let c = s.cog();
                Site::new(0, s.points.iter().map(|q| [c[0] + k * (q[0] - c[0]), c[1] + k * (q[1] - c[1])]).collect())
            })
            .collect()
    };
    let mut best_fit: Option<(f64, f64, f64, f64)> = None;
    for &k in &[0.5, 0.75, 1.0, 1.25, 1.5] {
        let trial = scaled(k);
        for &width in &[0.75, 1.0, 1.5, 2.0, 3.0, 4.5] {
            params.scales[0].crack_width = width;
            let r = render(&trial, &params)?;
            let (mut num, mut den) = (0.0, 0.0);
            for (&o, &v) in observed.iter().zip(r.data()) {
                num += o as f64 * v as f64;
                den += v as f64 * v as f64;
            }
            let amount = if den > 0.0 { num / den } else { 0.0 };
            let err: f64 = observed.iter().zip(r.data()).map(|(&o, &v)| (o as f64 - amount * v as f64).powi(2)).sum();
            if best_fit.is_none_or(|b| err < b.0) {
                best_fit = Some((err, k, width, amount));
            }
        }
    }
    let (_, k, width, amount) = best_fit.expect("at least one trial");
    let sites = scaled(k);
    params.scales[0].length = (sites.iter().map(|s| s.length()).sum::<f64>() / n.max(1) as f64 / spacing).min(4.0);
    params.scales[0].crack_width = width;
    params.scales[0].amount = amount;
    let fitted = render(&sites, &params)?;
    let correlation = pearson(&raw, fitted.data());
    Ok(CrackFit { pattern: CrackPattern { params, sites, height: fitted }, correlation, cells })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::crack::generate;

    #[test]
    fn watershed_splits_two_basins_at_the_ridge() {
        // Elevation |x - 10| peaks ... a ridge at x = 7 between basins at 2 and 12.
        let (w, h) = (16, 3);
        let e: Vec<f32> = (0..w * h).map(|j| -(((j % w) as f32 - 7.0).abs())).map(|v| v + 10.0).collect();
        let mut m = vec![NONE; w * h];
        m[2] = 0;
        m[12] = 1;
        let l = watershed(&e, w, h, &m, false);
        for (j, &lj) in l.iter().enumerate() {
            let x = j % w;
            if x < 7 {
                assert_eq!(lj, 0, "x {x}");
            } else if x > 7 {
                assert_eq!(lj, 1, "x {x}");
            }
        }
    }

    fn corr(a: &[f32], b: &[f32]) -> f64 {
        // Independent of `pearson`: mean-free dot products in f64.
        let n = a.len() as f64;
        let (ma, mb) = (a.iter().map(|&v| v as f64).sum::<f64>() / n, b.iter().map(|&v| v as f64).sum::<f64>() / n);
        let cov: f64 = a.iter().zip(b).map(|(&x, &y)| (x as f64 - ma) * (y as f64 - mb)).sum();
        let va: f64 = a.iter().map(|&x| (x as f64 - ma).powi(2)).sum();
        let vb: f64 = b.iter().map(|&y| (y as f64 - mb).powi(2)).sum();
        cov / (va * vb).sqrt()
    }

    #[test]
    fn fitting_a_generated_pattern_reproduces_its_heights_and_site_count() {
        // Point sites up to polylines as long as the site spacing. Longer
        // or straighter ones are not reproduced well enough: length 1 at
        // regularity 0.9 correlates 0.79, and at length 1.5 watershed splits
        // the long thin cells (about 78 cells for 60 sites) and the
        // correlation falls to about 0.6.
        let cases = [
            (3u64, true, 0.6, 0.5),
            (4, false, 0.0, 0.5),
            (5, true, 0.6, 0.5),
            (6, true, 0.3, 0.5),
            (3, true, 1.0, 0.5),
        ];
        for (seed, tileable, length, regularity) in cases {
            let gp = CrackParams {
                width: 128,
                height: 128,
                seed,
                tileable,
                scales: vec![ScaleParams { sites: 60, length, regularity, crack_width: 1.5, ..ScaleParams::default() }],
                ..CrackParams::default()
            };
            let g = generate(&gp, None).unwrap();
            let f = fit(&g.height, &FitParams { tileable, ..FitParams::default() }).unwrap();
            let again = render(&f.pattern.sites, &f.pattern.params).unwrap();
            let c = corr(g.height.data(), again.data());
            let n = f.pattern.sites.len() as f64;
            assert!(c >= 0.8, "seed {seed} length {length}: correlation {c}");
            assert!((n - 60.0).abs() <= 6.0, "seed {seed} length {length}: {n} sites for 60");
            assert!((f.correlation - c).abs() < 1e-9);
        }
    }

    #[test]
    fn flat_and_bad_height_maps() {
        let f = fit(&Image::zeros(16, 16, 1), &FitParams::default()).unwrap();
        assert!(f.pattern.sites.is_empty() && f.cells == 0);
        let mut img = Image::zeros(8, 8, 1);
        img.set(1, 1, 0, f32::INFINITY);
        assert!(matches!(fit(&img, &FitParams::default()), Err(CrackError::NonFinite { .. })));
        assert!(matches!(
            fit(&Image::zeros(8, 8, 1), &FitParams { core: 0.0, ..Default::default() }),
            Err(CrackError::Param { .. })
        ));
    }
}
