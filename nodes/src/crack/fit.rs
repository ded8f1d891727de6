//! Fitting a crack pattern to a height map (§9.2.4): detect the cracks by a
//! marker-based watershed (priority flood from the height maxima of enough
//! dynamics), take the medial axis of each cell (ridge of the distance to
//! its border) and reduce its core to a polyline site, estimate the crack
//! width and depth factor by least squares against the input, then merge
//! cells and refine the sites by synthesis and take the shape statistics
//! (length, orientation, regularity) from the recovered sites.
//!
//! Why the width is searched again during refinement: the first estimate
//! comes from raw medial-axis sites, whose errors a wide crack profile
//! forgives (at length 2 of the spacing it picks 3.0 for a true 1.5, and
//! even the true sites under that width correlate only 0.85 with the
//! input); as the sites sharpen, a narrower profile fits and in turn lets
//! finer moves pay off.
//!
//! Why merging: long polylines cross their neighbours, and the Voronoi cell
//! of a polyline crossed by another is two opposite wedges that meet only at
//! the crossing, parted by real cracks of the crossing site. The watershed
//! sees every wedge as a cell (at length 2 of the spacing, 23 of 60 cells
//! split in 2 or 3, all at crossings or near-touching polylines), so no
//! height-based segmentation alone recovers the sites. First the opposite
//! wedges around each point where four cells meet are joined (both pairs
//! at once or one alone), then pairs of nearby cells are merged into one
//! polyline, each where re-rendering lowers the local error.

use super::edt::{edt, NONE};
use super::render::{gaussian_blur, render_spaced, Domain};
use super::{render, CrackError, CrackParams, CrackPattern, ScaleParams, Site};
use crate::Image;
use serde::{Deserialize, Serialize};
use std::cmp::Reverse;
use std::collections::BinaryHeap;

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
    /// Watershed markers are the maxima of the smoothed height whose dynamics
    /// (the drop on the way to a higher maximum) is at least this fraction of
    /// the height range. Default 0.12; `(0, 1)`.
    pub dynamics: f64,
    /// Rounds of merging cells by synthesis; 0 keeps one site per cell. Default 8; `0..=64`.
    pub merge_rounds: usize,
    /// Passes of per-site refinement by synthesis (scaling, end segments,
    /// rotation, shift, bends); each pass renders the field about 30 times
    /// per move at 128 x 128. The first two take coarse steps, each later
    /// one halves them, and the crack width is searched again before each
    /// pass after the first. Default 4; `0..=8`.
    pub refine_passes: usize,
    /// Medial-axis texels kept for the site are those whose distance to the
    /// cell border is at least `core` times the cell's largest. Default 0.6; `(0, 1]`.
    pub core: f64,
    /// Seed recorded in the fitted params. Default 1.
    pub seed: u64,
}

impl Default for FitParams {
    fn default() -> Self {
        Self {
            tileable: true,
            segments: 3,
            smooth: 0.7,
            dynamics: 0.12,
            merge_rounds: 8,
            refine_passes: 4,
            core: 0.6,
            seed: 1,
        }
    }
}

/// The fitted pattern, its Pearson correlation with the input height and the
/// number of watershed cells found (before merging).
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

/// Watershed markers: the maxima of `height` whose dynamics is at least
/// `min_dynamics`, as single labelled texels in scan order (`NONE`
/// elsewhere), and their count. The dynamics of a maximum is the drop from
/// it to the highest pass towards a higher maximum; the highest maximum
/// always counts. Union-find over the texels in decreasing height (ties:
/// lower index first), so the result is deterministic; a flat plateau is one
/// maximum.
pub fn dynamics_markers(height: &[f32], w: usize, h: usize, periodic: bool, min_dynamics: f32) -> (Vec<u32>, usize) {
    let n = w * h;
    assert_eq!(height.len(), n, "dynamics_markers height");
    let mut order: Vec<u32> = (0..n as u32).collect();
    order.sort_by(|&a, &b| height[b as usize].total_cmp(&height[a as usize]).then(a.cmp(&b)));
    let mut rank = vec![0u32; n];
    for (r, &j) in order.iter().enumerate() {
        rank[j as usize] = r as u32;
    }
    fn find(parent: &mut [u32], mut a: u32) -> u32 {
        while parent[a as usize] != a {
            let g = parent[parent[a as usize] as usize];
            parent[a as usize] = g;
            a = g;
        }
        a
    }
    // `parent` NONE: not reached yet; a root's maximum is the root itself
    // (the first texel of a component in the order).
    let mut parent = vec![NONE; n];
    let mut keep = vec![false; n];
    let mut roots: Vec<u32> = Vec::with_capacity(4);
    for &j in &order {
        let ju = j as usize;
        roots.clear();
        for nb in neighbours(ju % w, ju / w, w, h, periodic) {
            if parent[nb] != NONE {
                let r = find(&mut parent, nb as u32);
                if !roots.contains(&r) {
                    roots.push(r);
                }
            }
        }
        let Some(&top) = roots.iter().min_by_key(|&&r| rank[r as usize]) else {
            parent[ju] = j;
            continue;
        };
        parent[ju] = top;
        for &r in roots.iter().filter(|&&r| r != top) {
            if height[r as usize] - height[ju] >= min_dynamics {
                keep[r as usize] = true;
            }
            parent[r as usize] = top;
        }
    }
    if let Some(&first) = order.first() {
        keep[first as usize] = true;
    }
    let mut markers = vec![NONE; n];
    let mut count = 0u32;
    for (m, _) in markers.iter_mut().zip(&keep).filter(|(_, &k)| k) {
        *m = count;
        count += 1;
    }
    (markers, count as usize)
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

/// Medial-axis core of every cell: the texel centres on a ridge of the
/// distance to the cell border (a local maximum along some axis) at least
/// `core` times the cell's largest distance, unwrapped around the cell's
/// deepest texel when periodic. A cell without a core (no texels) gets an empty one.
fn medial_cores(label: &[u32], cells: usize, dom: &Domain, core: f64) -> Vec<Vec<[f64; 2]>> {
    let (w, h, periodic) = (dom.w, dom.h, dom.periodic);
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
    let at = |x: i64, y: i64| -> Option<f64> {
        if periodic {
            Some(d[y.rem_euclid(h as i64) as usize * w + x.rem_euclid(w as i64) as usize])
        } else if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
            None
        } else {
            Some(d[y as usize * w + x as usize])
        }
    };
    let mut cores: Vec<Vec<[f64; 2]>> = vec![Vec::new(); cells];
    for j in 0..w * h {
        let l = label[j];
        if l == NONE {
            continue;
        }
        let (x, y) = ((j % w) as i64, (j / w) as i64);
        let (dmax, ref_j) = best[l as usize];
        if d[j] < core * dmax {
            continue;
        }
        let ridge = [(1, 0), (0, 1), (1, 1), (1, -1)].iter().any(|&(dx, dy)| {
            let a = at(x + dx, y + dy).unwrap_or(0.0);
            let b = at(x - dx, y - dy).unwrap_or(0.0);
            d[j] >= a && d[j] >= b
        });
        if ridge {
            let (rx, ry) = ((ref_j % w) as f64, (ref_j / w) as f64);
            let (mut px, mut py) = (x as f64, y as f64);
            if periodic {
                px -= ((px - rx) / w as f64).round() * w as f64;
                py -= ((py - ry) / h as f64).round() * h as f64;
            }
            cores[l as usize].push([px + 0.5, py + 0.5]);
        }
    }
    cores
}

/// Half the window of [`crossings`], texels. The watershed rarely meets four
/// cells in one texel; a crossing is two triple junctions close together
/// (at length 2 of the spacing, 7 x 7 fits 0.74 against 0.72 for 5 x 5 and
/// 9 x 9).
const CROSSING_RADIUS: i64 = 3;

/// Points where four watershed cells meet within a 7 x 7 window: the cells
/// in angular order about the window centre. A polyline crossed by another
/// leaves two opposite wedges each, so the wedges 0 and 2 (and 1 and 3) may
/// be one site. Each set of four is listed once, at its first window in
/// scan order.
fn crossings(label: &[u32], dom: &Domain) -> Vec<[u32; 4]> {
    let (w, h, periodic) = (dom.w as i64, dom.h as i64, dom.periodic);
    let mut seen = std::collections::HashSet::new();
    let mut out = Vec::new();
    for y in 0..h {
        for x in 0..w {
            // (label, sum dx, sum dy, count) of the window's texels.
            let mut acc: Vec<(u32, f64, f64, f64)> = Vec::with_capacity(5);
            let mut clipped = false;
            'win: for dy in -CROSSING_RADIUS..=CROSSING_RADIUS {
                for dx in -CROSSING_RADIUS..=CROSSING_RADIUS {
                    let (nx, ny) = (x + dx, y + dy);
                    if !periodic && (nx < 0 || ny < 0 || nx >= w || ny >= h) {
                        clipped = true;
                        break 'win;
                    }
                    let l = label[(ny.rem_euclid(h) * w + nx.rem_euclid(w)) as usize];
                    if l == NONE {
                        continue;
                    }
                    if let Some(a) = acc.iter_mut().find(|a| a.0 == l) {
                        a.1 += dx as f64;
                        a.2 += dy as f64;
                        a.3 += 1.0;
                    } else if acc.len() < 5 {
                        acc.push((l, dx as f64, dy as f64, 1.0));
                    } else {
                        break 'win;
                    }
                }
            }
            if clipped || acc.len() != 4 {
                continue;
            }
            let mut key: Vec<u32> = acc.iter().map(|a| a.0).collect();
            key.sort_unstable();
            if !seen.insert(key) {
                continue;
            }
            acc.sort_by(|a, b| (a.2 / a.3).atan2(a.1 / a.3).total_cmp(&(b.2 / b.3).atan2(b.1 / b.3)));
            out.push([acc[0].0, acc[1].0, acc[2].0, acc[3].0]);
        }
    }
    out
}

/// The site of a medial-axis core: its polyline scaled by `k` about its
/// centre, shifted by whole periods so the centre lies in the tile.
fn site_from(core: &[[f64; 2]], segments: usize, k: f64, dom: &Domain) -> Site {
    let poly = polyline_from(core, segments);
    let c = Site::new(0, poly.clone()).cog();
    let (sx, sy) = if dom.periodic {
        ((c[0] / dom.w as f64).floor() * dom.w as f64, (c[1] / dom.h as f64).floor() * dom.h as f64)
    } else {
        (0.0, 0.0)
    };
    Site::new(0, poly.iter().map(|q| [c[0] - sx + k * (q[0] - c[0]), c[1] - sy + k * (q[1] - c[1])]).collect())
}

/// A box of texels `x.0..=x.1` by `y.0..=y.1` (unwrapped when periodic,
/// at most one period across; clipped to the grid otherwise).
#[derive(Clone, Copy)]
struct Region {
    x: (i64, i64),
    y: (i64, i64),
}

fn span(lo: f64, hi: f64, n: usize, periodic: bool) -> (i64, i64) {
    let (a, b, n) = (lo.floor() as i64, hi.ceil() as i64, n as i64);
    if !periodic {
        (a.max(0), b.min(n - 1))
    } else if b - a + 1 >= n {
        (0, n - 1)
    } else {
        (a, b)
    }
}

fn spans_overlap(a: (i64, i64), b: (i64, i64), n: usize, periodic: bool) -> bool {
    if !periodic {
        return a.0 <= b.1 && b.0 <= a.1;
    }
    let n = n as i64;
    if a.1 - a.0 + 1 >= n || b.1 - b.0 + 1 >= n {
        return true;
    }
    let (a0, b0) = (a.0.rem_euclid(n), b.0.rem_euclid(n));
    let (a1, b1) = (a0 + a.1 - a.0, b0 + b.1 - b.0);
    [-n, 0, n].iter().any(|&s| a0 <= b1 + s && b0 + s <= a1)
}

impl Region {
    /// The bounding box of `site` grown by `margin` on every side.
    fn around(site: &Site, margin: f64, dom: &Domain) -> Self {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for q in &site.points {
            lo = [lo[0].min(q[0]), lo[1].min(q[1])];
            hi = [hi[0].max(q[0]), hi[1].max(q[1])];
        }
        Region {
            x: span(lo[0] - margin, hi[0] + margin, dom.w, dom.periodic),
            y: span(lo[1] - margin, hi[1] + margin, dom.h, dom.periodic),
        }
    }

    fn overlaps(&self, o: &Region, dom: &Domain) -> bool {
        spans_overlap(self.x, o.x, dom.w, dom.periodic) && spans_overlap(self.y, o.y, dom.h, dom.periodic)
    }

    /// Copies the box of `from` into `to`.
    fn copy(&self, from: &[f32], to: &mut [f32], dom: &Domain) {
        for y in self.y.0..=self.y.1 {
            let row = y.rem_euclid(dom.h as i64) as usize * dom.w;
            for x in self.x.0..=self.x.1 {
                let j = row + x.rem_euclid(dom.w as i64) as usize;
                to[j] = from[j];
            }
        }
    }

    /// Sum of squared residuals `observed - amount * field` over the box.
    fn sse(&self, observed: &[f32], field: &[f32], amount: f64, dom: &Domain) -> f64 {
        let mut e = 0.0;
        for y in self.y.0..=self.y.1 {
            let row = y.rem_euclid(dom.h as i64) as usize * dom.w;
            for x in self.x.0..=self.x.1 {
                let j = row + x.rem_euclid(dom.w as i64) as usize;
                e += (observed[j] as f64 - amount * field[j] as f64).powi(2);
            }
        }
        e
    }
}

/// A change of one site tried by [`Synth::refine`], about its centre.
#[derive(Clone, Copy)]
enum Move {
    Scale(f64),
    /// Radians counter-clockwise (in texel coordinates).
    Rotate(f64),
    Shift(f64, f64),
    /// The first (`false`) or last (`true`) end segment scaled by the factor.
    End(bool, f64),
    /// Vertex `i` moved across the chord (first to last vertex) by the
    /// offset, texels: bends the polyline (a medial axis cut by crossing
    /// sites gives its bends poorly).
    Bend(usize, f64),
}

impl Move {
    /// The move with its step scaled by `f` (factors raised to the power `f`).
    fn scaled(self, f: f64) -> Move {
        match self {
            Move::Scale(s) => Move::Scale(s.powf(f)),
            Move::Rotate(a) => Move::Rotate(a * f),
            Move::Shift(x, y) => Move::Shift(x * f, y * f),
            Move::End(last, s) => Move::End(last, s.powf(f)),
            Move::Bend(i, o) => Move::Bend(i, o * f),
        }
    }

    fn apply(self, s: &Site) -> Site {
        let c = s.cog();
        let map = |q: &[f64; 2]| {
            let r = [q[0] - c[0], q[1] - c[1]];
            match self {
                Move::Scale(f) => [c[0] + f * r[0], c[1] + f * r[1]],
                Move::Rotate(a) => {
                    let (sn, cs) = a.sin_cos();
                    [c[0] + cs * r[0] - sn * r[1], c[1] + sn * r[0] + cs * r[1]]
                }
                Move::Shift(dx, dy) => [q[0] + dx, q[1] + dy],
                Move::End(..) | Move::Bend(..) => *q,
            }
        };
        if let Move::Bend(i, off) = self {
            let mut pts = s.points.clone();
            let (a, b) = (pts[0], *pts.last().expect("non-empty"));
            let len = super::dist(a, b);
            if i < pts.len() && len > 1e-9 {
                let nrm = [-(b[1] - a[1]) / len, (b[0] - a[0]) / len];
                pts[i] = [pts[i][0] + off * nrm[0], pts[i][1] + off * nrm[1]];
            }
            return Site::new(s.scale, pts);
        }
        if let Move::End(last, f) = self {
            let mut pts = s.points.clone();
            let m = pts.len();
            if m >= 2 {
                let (e, q) = if last { (m - 1, m - 2) } else { (0, 1) };
                pts[e] = [pts[q][0] + f * (pts[e][0] - pts[q][0]), pts[q][1] + f * (pts[e][1] - pts[q][1])];
            }
            return Site::new(s.scale, pts);
        }
        Site::new(s.scale, s.points.iter().map(map).collect())
    }
}

/// The moves of the refinement, in pairs of opposite moves (the second is
/// tried only on the sites the first left unchanged): coarse, then fine
/// (the last [`FINE`] pairs, left out of the passes that halve the steps);
/// then the bends ([`bends`]).
const MOVES: [[Move; 2]; 8] = [
    [Move::Scale(0.7), Move::Scale(1.4)],
    [Move::End(false, 1.5), Move::End(false, 0.6)],
    [Move::End(true, 1.5), Move::End(true, 0.6)],
    [Move::Rotate(0.2), Move::Rotate(-0.2)],
    [Move::Shift(1.5, 0.0), Move::Shift(-1.5, 0.0)],
    [Move::Shift(0.0, 1.5), Move::Shift(0.0, -1.5)],
    [Move::Scale(0.85), Move::Scale(1.18)],
    [Move::Rotate(0.1), Move::Rotate(-0.1)],
];

/// The number of fine pairs at the end of [`MOVES`].
const FINE: usize = 2;

/// Bends of every vertex of a polyline of `segments` segments, both ways.
fn bends(segments: usize) -> impl Iterator<Item = [Move; 2]> {
    (0..=segments).map(|i| [Move::Bend(i, 1.5), Move::Bend(i, -1.5)])
}

/// Step factor of refinement pass `pass`: two coarse passes, then halving.
fn pass_step(pass: usize) -> f64 {
    0.5f64.powi(pass.saturating_sub(1) as i32)
}

/// The neighbourhood of a refined site: its bounding box grown by this
/// many mean spacings (a moved site changes its cell and the cracks around it).
const REFINE_MARGIN: f64 = 0.6;

/// The medial-axis core of a cell: texel centres (unwrapped).
type Core = Vec<[f64; 2]>;

/// A fitted cell during merging: its medial-axis core and its site.
struct Piece {
    id: usize,
    core: Vec<[f64; 2]>,
    site: Site,
}

/// Comparing candidate patterns with the input by rendering them.
struct Synth<'a> {
    dom: Domain,
    segments: usize,
    /// The input height relative to its plateau level.
    observed: &'a [f32],
    /// One scale; its `crack_width` is set per render.
    params: CrackParams,
}

impl Synth<'_> {
    fn render(&self, sites: &[Site], width: f64, spacing: Option<f64>) -> Result<Image, CrackError> {
        let mut params = self.params.clone();
        params.scales[0].crack_width = width;
        Ok(render_spaced(sites, &params, spacing)?.0)
    }

    /// The least-squares depth factor of a rendered field against the
    /// input and the squared error left: `(error, amount)`.
    fn depth_fit(&self, r: &Image) -> (f64, f64) {
        let (mut num, mut den) = (0.0, 0.0);
        for (&o, &v) in self.observed.iter().zip(r.data()) {
            num += o as f64 * v as f64;
            den += v as f64 * v as f64;
        }
        let amount = if den > 0.0 { num / den } else { 0.0 };
        let err: f64 = self.observed.iter().zip(r.data()).map(|(&o, &v)| (o as f64 - amount * v as f64).powi(2)).sum();
        (err, amount)
    }

    /// The medial-axis core is shorter or longer than the site it came from:
    /// searches a global length factor `k` about each site's centre and the
    /// crack width; for each, the depth factor is a least-squares fit.
    /// Returns `(k, width, amount)`.
    fn search(&self, cores: &[Vec<[f64; 2]>]) -> Result<(f64, f64, f64), CrackError> {
        let mut best: Option<(f64, f64, f64, f64)> = None;
        for &k in &[0.5, 0.75, 1.0, 1.25, 1.5] {
            let trial: Vec<Site> = cores.iter().map(|c| site_from(c, self.segments, k, &self.dom)).collect();
            for &width in &[0.75, 1.0, 1.5, 2.0, 3.0, 4.5] {
                let (err, amount) = self.depth_fit(&self.render(&trial, width, None)?);
                if best.is_none_or(|b| err < b.0) {
                    best = Some((err, k, width, amount));
                }
            }
        }
        let (_, k, width, amount) = best.expect("at least one trial");
        Ok((k, width, amount))
    }

    /// The crack width among `current` times a few factors that fits
    /// `sites` best, with its least-squares depth factor: the first search
    /// runs on raw medial-axis cores, whose errors a wide profile forgives;
    /// refined sites call for narrower cracks. Returns `(width, amount)`.
    fn search_width(&self, sites: &[Site], current: f64) -> Result<(f64, f64), CrackError> {
        let mut best: Option<(f64, f64, f64)> = None;
        for f in [0.8, 0.9, 1.0, 1.1, 1.25] {
            let width = (current * f).clamp(0.05, 64.0);
            let (err, amount) = self.depth_fit(&self.render(sites, width, None)?);
            if best.is_none_or(|b| err < b.0) {
                best = Some((err, width, amount));
            }
        }
        let (_, width, amount) = best.expect("at least one trial");
        Ok((width, amount))
    }

    /// Two pieces as one: the union of their cores (the second shifted to
    /// the first's periodic image) and its site.
    fn merged(&self, a: &Piece, b: &Piece, k: f64, id: usize) -> Piece {
        let core = self.union(&a.core, &b.core);
        let site = site_from(&core, self.segments, k, &self.dom);
        Piece { id, core, site }
    }

    /// The union of two cores, the second shifted to the first's periodic image.
    fn union(&self, a: &[[f64; 2]], b: &[[f64; 2]]) -> Vec<[f64; 2]> {
        let mean = |c: &[[f64; 2]]| {
            let n = c.len() as f64;
            c.iter().fold([0.0, 0.0], |s, p| [s[0] + p[0] / n, s[1] + p[1] / n])
        };
        let (ca, cb) = (mean(a), mean(b));
        let d = self.dom.delta(cb, ca);
        let shift = [ca[0] + d[0] - cb[0], ca[1] + d[1] - cb[1]];
        let mut core = a.to_vec();
        core.extend(b.iter().map(|p| [p[0] + shift[0], p[1] + shift[1]]));
        core
    }

    /// Joint merging at crossings: for each point where four cells meet
    /// (`quads`, indices into `cores`), the opposite wedges are joined into
    /// one polyline each, both pairs at once or either alone, and the
    /// choice that lowers the squared error over the crossing's
    /// neighbourhood most is kept. A pair merge alone often fails here: its
    /// nearest partner is an adjacent wedge of the other site, and one
    /// opposite pair joined while the other stays split renders poorly.
    /// Batched as in [`Synth::merge`]; each cell takes part in one crossing.
    fn join_crossings(
        &self,
        cores: Vec<Vec<[f64; 2]>>,
        quads: &[[usize; 4]],
        (k, width, amount): (f64, f64, f64),
    ) -> Result<Vec<Vec<[f64; 2]>>, CrackError> {
        let dom = self.dom;
        let n = cores.len();
        let spacing = ((dom.w * dom.h) as f64 / n.max(1) as f64).sqrt();
        let sites: Vec<Site> = cores.iter().map(|c| site_from(c, self.segments, k, &dom)).collect();
        let mut gone = vec![false; n];
        let mut added: Vec<Vec<[f64; 2]>> = Vec::new();
        let render_with = |gone: &[bool], added: &[Vec<[f64; 2]>], skip: &[usize], extra: &[&Vec<[f64; 2]>]| {
            let all: Vec<Site> = (0..n)
                .filter(|&i| !gone[i] && !skip.contains(&i))
                .map(|i| sites[i].clone())
                .chain(added.iter().chain(extra.iter().copied()).map(|c| site_from(c, self.segments, k, &dom)))
                .collect();
            self.render(&all, width, Some(spacing))
        };
        let mut base = render_with(&gone, &added, &[], &[])?;
        let mut pending: Vec<[usize; 4]> = quads.to_vec();
        while !pending.is_empty() {
            let mut batch: Vec<([usize; 4], [Core; 2], Region)> = Vec::new();
            let mut rest = Vec::new();
            for q in pending.drain(..) {
                if q.iter().any(|&i| gone[i]) {
                    continue;
                }
                if batch.iter().any(|b| b.0.iter().any(|i| q.contains(i))) {
                    rest.push(q);
                    continue;
                }
                let m = [self.union(&cores[q[0]], &cores[q[2]]), self.union(&cores[q[1]], &cores[q[3]])];
                let both: Vec<[f64; 2]> = self.union(&m[0], &m[1]);
                let region = Region::around(&Site::new(0, both), spacing, &dom);
                if batch.iter().any(|b| b.2.overlaps(&region, &dom)) {
                    rest.push(q);
                    continue;
                }
                batch.push((q, m, region));
            }
            pending = rest;
            if batch.is_empty() {
                break;
            }
            // Options: both pairs joined, only 0-2, only 1-3.
            let mut trials = Vec::with_capacity(3);
            for opt in 0..3 {
                let mut skip = Vec::new();
                let mut extra = Vec::new();
                for (q, m, _) in &batch {
                    if opt != 2 {
                        skip.extend([q[0], q[2]]);
                        extra.push(&m[0]);
                    }
                    if opt != 1 {
                        skip.extend([q[1], q[3]]);
                        extra.push(&m[1]);
                    }
                }
                trials.push(render_with(&gone, &added, &skip, &extra)?);
            }
            for (q, m, region) in batch {
                let before = region.sse(self.observed, base.data(), amount, &dom);
                let errs: Vec<f64> = trials.iter().map(|t| region.sse(self.observed, t.data(), amount, &dom)).collect();
                let (opt, &err) = errs.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1)).expect("three options");
                if err >= before {
                    continue;
                }
                let [m02, m13] = m;
                if opt != 2 {
                    gone[q[0]] = true;
                    gone[q[2]] = true;
                    added.push(m02);
                }
                if opt != 1 {
                    gone[q[1]] = true;
                    gone[q[3]] = true;
                    added.push(m13);
                }
                region.copy(trials[opt].data(), base.data_mut(), &dom);
            }
        }
        Ok(cores.into_iter().zip(gone).filter(|(_, g)| !g).map(|(c, _)| c).chain(added).collect())
    }

    /// Merging by synthesis. Each round lists the pairs of pieces whose
    /// centres are within reach (the mean spacing plus half their lengths
    /// along the line joining them), nearest first, and tries them in
    /// batches of pairs far enough apart not to see each other's change: a
    /// batch is rendered at once (the mean spacing held fixed, so the crack
    /// depths elsewhere stay), and a pair is merged where the squared error
    /// over its neighbourhood drops. A rejected pair is not tried again.
    fn merge(
        &self,
        cores: Vec<Vec<[f64; 2]>>,
        (k, width, amount): (f64, f64, f64),
        rounds: usize,
    ) -> Result<Vec<Vec<[f64; 2]>>, CrackError> {
        let dom = self.dom;
        let mut pieces: Vec<Piece> = cores
            .into_iter()
            .enumerate()
            .map(|(id, core)| {
                let site = site_from(&core, self.segments, k, &dom);
                Piece { id, core, site }
            })
            .collect();
        let mut next_id = pieces.len();
        let mut rejected = std::collections::HashSet::new();
        for _ in 0..rounds {
            let n = pieces.len();
            let spacing = ((dom.w * dom.h) as f64 / n.max(1) as f64).sqrt();
            let geo: Vec<([f64; 2], [f64; 2], f64)> = pieces
                .iter()
                .map(|pc| {
                    let (a, b) = (pc.site.points[0], *pc.site.points.last().expect("non-empty"));
                    let len = super::dist(a, b);
                    let axis = if len > 1e-9 { [(b[0] - a[0]) / len, (b[1] - a[1]) / len] } else { [0.0, 0.0] };
                    (pc.site.cog(), axis, pc.site.length())
                })
                .collect();
            let mut pending: Vec<(f64, usize, usize)> = Vec::new();
            for i in 0..n {
                for j in i + 1..n {
                    let (a, b) = (pieces[i].id, pieces[j].id);
                    if rejected.contains(&(a.min(b), a.max(b))) {
                        continue;
                    }
                    let d = dom.delta(geo[j].0, geo[i].0);
                    let dist = (d[0] * d[0] + d[1] * d[1]).sqrt();
                    let u = if dist > 1e-9 { [d[0] / dist, d[1] / dist] } else { [0.0, 0.0] };
                    let along = |g: &([f64; 2], [f64; 2], f64)| g.2 * (g.1[0] * u[0] + g.1[1] * u[1]).abs();
                    let reach = spacing + 0.5 * (along(&geo[i]) + along(&geo[j]));
                    if dist <= reach {
                        pending.push((dist / reach, i, j));
                    }
                }
            }
            if pending.is_empty() {
                break;
            }
            pending.sort_by(|a, b| a.0.total_cmp(&b.0).then((a.1, a.2).cmp(&(b.1, b.2))));
            let mut current: Vec<Option<Piece>> = pieces.into_iter().map(Some).collect();
            let mut added: Vec<Piece> = Vec::new();
            let sites_of = |current: &[Option<Piece>], added: &[Piece], skip: &[bool], extra: &[&Piece]| -> Vec<Site> {
                current
                    .iter()
                    .enumerate()
                    .filter_map(|(i, p)| p.as_ref().filter(|_| !skip[i]))
                    .chain(added)
                    .chain(extra.iter().copied())
                    .map(|p| p.site.clone())
                    .collect()
            };
            let none = vec![false; n];
            let mut base = self.render(&sites_of(&current, &added, &none, &[]), width, Some(spacing))?;
            while !pending.is_empty() {
                let mut batch: Vec<(usize, usize, Piece, Region)> = Vec::new();
                let mut in_batch = vec![false; n];
                let mut rest = Vec::new();
                for (score, i, j) in pending.drain(..) {
                    let (Some(a), Some(b)) = (&current[i], &current[j]) else { continue };
                    if in_batch[i] || in_batch[j] {
                        rest.push((score, i, j));
                        continue;
                    }
                    let m = self.merged(a, b, k, next_id);
                    let region = Region::around(&m.site, spacing, &dom);
                    if batch.iter().any(|b| b.3.overlaps(&region, &dom)) {
                        rest.push((score, i, j));
                        continue;
                    }
                    next_id += 1;
                    in_batch[i] = true;
                    in_batch[j] = true;
                    batch.push((i, j, m, region));
                }
                pending = rest;
                if batch.is_empty() {
                    break;
                }
                let extra: Vec<&Piece> = batch.iter().map(|b| &b.2).collect();
                let trial = self.render(&sites_of(&current, &added, &in_batch, &extra), width, Some(spacing))?;
                for (i, j, m, region) in batch {
                    let before = region.sse(self.observed, base.data(), amount, &dom);
                    let after = region.sse(self.observed, trial.data(), amount, &dom);
                    if after < before {
                        current[i] = None;
                        current[j] = None;
                        added.push(m);
                        // The change stays inside the region (the batch rule).
                        region.copy(trial.data(), base.data_mut(), &dom);
                    } else {
                        let (a, b) =
                            (current[i].as_ref().expect("in batch").id, current[j].as_ref().expect("in batch").id);
                        rejected.insert((a.min(b), a.max(b)));
                    }
                }
            }
            let merged_any = current.iter().any(Option::is_none);
            pieces = current.into_iter().flatten().chain(added).collect();
            if !merged_any {
                break;
            }
        }
        Ok(pieces.into_iter().map(|p| p.core).collect())
    }

    /// Per-site refinement by synthesis: every site in turn is moved by each
    /// of `moves` (in batches of sites far enough apart, as in
    /// [`Synth::merge`]) and keeps the change where the squared error over
    /// its neighbourhood drops. A single global length factor cannot serve
    /// both a merged site, whose core spans most of its polyline, and a cell
    /// whose core is a short piece of its medial axis; nor does a medial
    /// axis cut by a crossing site give its direction exactly.
    fn refine(
        &self,
        mut sites: Vec<Site>,
        width: f64,
        amount: f64,
        moves: &[[Move; 2]],
    ) -> Result<Vec<Site>, CrackError> {
        let dom = self.dom;
        let n = sites.len();
        let spacing = ((dom.w * dom.h) as f64 / n.max(1) as f64).sqrt();
        // Kept current by copying each accepted change's region (the batch rule).
        let mut base = self.render(&sites, width, Some(spacing))?;
        for pair in moves {
            let mut moved = vec![false; n];
            for (k, mv) in pair.iter().enumerate() {
                let mut todo: Vec<usize> = (0..n).filter(|&i| k == 0 || !moved[i]).collect();
                while !todo.is_empty() {
                    let mut batch: Vec<(usize, Site, Region)> = Vec::new();
                    let mut rest = Vec::new();
                    for i in todo.drain(..) {
                        let v = mv.apply(&sites[i]);
                        if v == sites[i] {
                            // A bend of a vertex the site lacks, a point site scaled.
                            continue;
                        }
                        let both = Site::new(0, sites[i].points.iter().chain(&v.points).copied().collect());
                        let region = Region::around(&both, REFINE_MARGIN * spacing, &dom);
                        if batch.iter().any(|b| b.2.overlaps(&region, &dom)) {
                            rest.push(i);
                        } else {
                            batch.push((i, v, region));
                        }
                    }
                    todo = rest;
                    if batch.is_empty() {
                        break;
                    }
                    let mut trial_sites = sites.clone();
                    for (i, v, _) in &batch {
                        trial_sites[*i] = v.clone();
                    }
                    let trial = self.render(&trial_sites, width, Some(spacing))?;
                    for (i, v, region) in batch {
                        let before = region.sse(self.observed, base.data(), amount, &dom);
                        if region.sse(self.observed, trial.data(), amount, &dom) < before {
                            sites[i] = v;
                            moved[i] = true;
                            region.copy(trial.data(), base.data_mut(), &dom);
                        }
                    }
                }
            }
        }
        Ok(sites)
    }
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
        ("dynamics", p.dynamics, p.dynamics > 0.0 && p.dynamics < 1.0, "(0, 1)"),
        ("merge_rounds", p.merge_rounds as f64, p.merge_rounds <= 64, "0..=64"),
        ("refine_passes", p.refine_passes as f64, p.refine_passes <= 8, "0..=8"),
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
    let dom = Domain { w, h, periodic };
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
        scales: vec![ScaleParams { sites: 0, segments: p.segments, amount: 1.0, blur: 0.0, ..ScaleParams::default() }],
        ..CrackParams::default()
    };
    params.max_texels = params.max_texels.max(w * h);
    if hi - lo <= f32::EPSILON * hi.abs().max(lo.abs()).max(1.0) * 16.0 {
        // A flat map has no cracks: the empty pattern.
        let height = render(&[], &params)?;
        return Ok(CrackFit { pattern: CrackPattern { params, sites: vec![], height }, correlation: 0.0, cells: 0 });
    }
    let (markers, cells) = dynamics_markers(&smooth, w, h, periodic, p.dynamics as f32 * (hi - lo));
    let elevation: Vec<f32> = smooth.iter().map(|&v| -v).collect();
    let label = watershed(&elevation, w, h, &markers, periodic);
    let by_label = medial_cores(&label, cells, &dom, p.core);
    // Core index of every label (cells without a core are left out).
    let mut index = vec![usize::MAX; by_label.len()];
    let mut cores = Vec::with_capacity(by_label.len());
    for (l, c) in by_label.into_iter().enumerate() {
        if !c.is_empty() {
            index[l] = cores.len();
            cores.push(c);
        }
    }
    params.max_sites = params.max_sites.max(cores.len());

    let synth = Synth { dom, segments: p.segments, observed: &observed, params: params.clone() };
    let first = synth.search(&cores)?;
    if p.merge_rounds > 0 {
        let quads: Vec<[usize; 4]> = crossings(&label, &dom)
            .into_iter()
            .map(|q| q.map(|l| index[l as usize]))
            .filter(|q| q.iter().all(|&i| i != usize::MAX))
            .collect();
        cores = synth.join_crossings(cores, &quads, first)?;
        cores = synth.merge(cores, first, p.merge_rounds)?;
    }
    let (k, mut width, mut amount) = synth.search(&cores)?;
    let mut sites: Vec<Site> = cores.iter().map(|c| site_from(c, p.segments, k, &dom)).collect();
    for pass in 0..p.refine_passes {
        if pass > 0 {
            (width, amount) = synth.search_width(&sites, width)?;
        }
        let step = pass_step(pass);
        let kept = if step < 1.0 { MOVES.len() - FINE } else { MOVES.len() };
        let scaled: Vec<[Move; 2]> =
            MOVES[..kept].iter().copied().chain(bends(p.segments)).map(|m| m.map(|mv| mv.scaled(step))).collect();
        sites = synth.refine(sites, width, amount, &scaled)?;
    }
    if p.refine_passes > 0 {
        (width, amount) = synth.search_width(&sites, width)?;
    }

    // Shape statistics of the sites.
    let n = sites.len();
    let spacing = ((w * h) as f64 / n.max(1) as f64).sqrt();
    let (mut c2, mut s2) = (0.0, 0.0);
    for s in &sites {
        let (a, b) = (s.points[0], *s.points.last().expect("non-empty"));
        let ang = (b[1] - a[1]).atan2(b[0] - a[0]);
        let l = s.length();
        c2 += l * (2.0 * ang).cos();
        s2 += l * (2.0 * ang).sin();
    }
    let total_len: f64 = sites.iter().map(|s| s.length()).sum();
    let resultant = if total_len > 0.0 { (c2 * c2 + s2 * s2).sqrt() / total_len } else { 1.0 };
    params.scales[0] = ScaleParams {
        sites: n,
        orientation_deg: (0.5 * s2.atan2(c2)).to_degrees(),
        regularity: resultant.clamp(0.0, 1.0),
        length: (total_len / n.max(1) as f64 / spacing).min(4.0),
        crack_width: width,
        amount,
        ..params.scales[0].clone()
    };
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

    fn round_trip(seed: u64, tileable: bool, length: f64) -> (f64, usize) {
        let gp = CrackParams {
            width: 128,
            height: 128,
            seed,
            tileable,
            scales: vec![ScaleParams {
                sites: 60,
                length,
                regularity: 0.5,
                crack_width: 1.5,
                ..ScaleParams::default()
            }],
            ..CrackParams::default()
        };
        let g = generate(&gp, None).unwrap();
        let f = fit(&g.height, &FitParams { tileable, ..FitParams::default() }).unwrap();
        let again = render(&f.pattern.sites, &f.pattern.params).unwrap();
        let c = corr(g.height.data(), again.data());
        assert!((f.correlation - c).abs() < 1e-9);
        (c, f.pattern.sites.len())
    }

    fn assert_round_trip(seed: u64, tileable: bool, length: f64) {
        let (c, n) = round_trip(seed, tileable, length);
        assert!(c >= 0.8, "seed {seed} length {length}: correlation {c}");
        assert!((n as f64 - 60.0).abs() <= 6.0, "seed {seed} length {length}: {n} sites for 60 (10%)");
    }

    #[test]
    fn fitting_point_and_short_sites_reproduces_heights_and_site_count() {
        assert_round_trip(4, false, 0.0);
        assert_round_trip(5, true, 0.6);
    }

    #[test]
    fn fitting_long_sites_reproduces_heights_and_site_count() {
        // Length 1.5 crosses neighbours: the watershed finds about 83 cells
        // for the 60 sites, merging brings them back.
        assert_round_trip(3, true, 1.0);
        assert_round_trip(9, true, 1.5);
    }

    #[test]
    fn fitting_polylines_twice_the_spacing_reproduces_heights_and_site_count() {
        // Length 2: most polylines cross one or more neighbours and the
        // watershed finds 96 cells for 60 sites; joining at crossings and
        // merging recover the count (63, 57, 63 for seeds 3, 7, 9), and
        // refinement with bends, halving steps and the crack width searched
        // again between passes lifts the correlation from 0.64 to about 0.83.
        assert_round_trip(3, true, 2.0);
    }

    #[test]
    fn the_fit_does_not_depend_on_the_thread_count() {
        let gp = CrackParams {
            width: 64,
            height: 48,
            seed: 11,
            scales: vec![ScaleParams { sites: 14, length: 1.5, ..ScaleParams::default() }],
            ..CrackParams::default()
        };
        let g = generate(&gp, None).unwrap();
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| fit(&g.height, &FitParams::default()).unwrap())
        };
        let (a, b) = (run(1), run(2));
        assert_eq!(a, b);
        assert!(a.pattern.sites.len() >= 2, "{} sites", a.pattern.sites.len());
    }

    #[test]
    fn four_quadrant_cells_meet_at_one_crossing_in_angular_order() {
        // Quadrants labelled 0 (x < 8, y < 8), 1 (right top), 2 (left
        // bottom), 3 (right bottom) of a 16 x 16 grid, one texel unlabelled.
        let (w, h) = (16, 16);
        let mut label: Vec<u32> = (0..w * h).map(|j| (j % w >= 8) as u32 + 2 * (j / w >= 8) as u32).collect();
        label[0] = NONE;
        let dom = Domain { w, h, periodic: false };
        let q = crossings(&label, &dom);
        assert_eq!(q.len(), 1, "{q:?}");
        // Opposite quadrants sit two apart in the order.
        let q = q[0];
        let pos = |l: u32| q.iter().position(|&v| v == l).unwrap();
        assert_eq!((pos(0) as i64 - pos(3) as i64).abs(), 2, "{q:?}");
        assert_eq!((pos(1) as i64 - pos(2) as i64).abs(), 2, "{q:?}");
        // Periodic: the grid edges are crossings too (x 0 | 15, y 0 | 15).
        let q = crossings(&label, &Domain { periodic: true, ..dom });
        assert_eq!(q.len(), 1, "the same four cells are listed once");
        // Three cells only: no crossing.
        let three: Vec<u32> = label.iter().map(|&l| if l == 3 { 2 } else { l }).collect();
        assert!(crossings(&three, &dom).is_empty());
    }

    #[test]
    fn dynamics_markers_keep_the_maxima_that_stand_out() {
        // A row of bumps: 1.0 at x 3, 0.8 at x 10 behind a pass at 0.5, and
        // 0.55 at x 14 behind a pass at 0.5 (dynamics 0.05).
        let hgt: [f32; 18] =
            [0.0, 0.4, 0.8, 1.0, 0.8, 0.6, 0.5, 0.6, 0.7, 0.75, 0.8, 0.7, 0.6, 0.5, 0.55, 0.5, 0.3, 0.0];
        let (m, n) = dynamics_markers(&hgt, 18, 1, false, 0.1);
        assert_eq!(n, 2);
        assert_eq!((m[3], m[10]), (0, 1));
        assert_eq!(m.iter().filter(|&&v| v != NONE).count(), 2);
        let (m, n) = dynamics_markers(&hgt, 18, 1, false, 0.04);
        assert_eq!((n, m[14]), (3, 2));
        let (m, n) = dynamics_markers(&hgt, 18, 1, false, 0.5);
        assert_eq!((n, m[3]), (1, 0), "only the highest maximum");
        // Periodic: the ends meet, so x 0 and x 17 are one basin's floor, not maxima.
        let (_, n) = dynamics_markers(&hgt, 18, 1, true, 0.1);
        assert_eq!(n, 2);
        // A flat plateau is one maximum.
        assert_eq!(dynamics_markers(&[2.0; 12], 4, 3, true, 0.1).1, 1);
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
        assert!(matches!(
            fit(&Image::zeros(8, 8, 1), &FitParams { dynamics: 1.0, ..Default::default() }),
            Err(CrackError::Param { .. })
        ));
    }
}
