//! Rendering sites into a crack height field (§9.2.2): per scale, rasterize
//! the polylines once as labelled seeds, compute the generalized Voronoi
//! diagram by an exact, linear-time distance transform with labels, collect
//! the cell adjacency, give each pair of neighbouring cells a crack depth from
//! the distance between the two sites' centres and draw a depth-dependent
//! Gaussian profile around their border; then blur each scale (separable
//! Gaussian) and sum the scales with their factors. Every stage runs over
//! rows in parallel, each output texel computed by one thread from inputs
//! fixed before the stage, so results do not depend on the thread count.
//!
//! The profile is drawn with sub-texel accuracy: the distance of a texel to
//! the border between sites `a` and `c` is estimated to first order as
//! `|F_a - F_c| / |grad F_a - grad F_c|`, where `F` is the exact distance to
//! the polyline; for two point sites this is exact on the line through
//! them, with a second-order error elsewhere. Since the profile is a
//! continuous function of the site geometry (only the choice of candidate
//! neighbours is discrete), moving sites change the field continuously.
//!
//! A site's `presence` only weighs it in the mean site spacing (so in every
//! crack's depth): a morph lets sites split off or merge into a partner, and
//! counts them fractionally meanwhile (see `morph`).

use super::edt::{edt, NONE};
use super::{check_sites, CrackError, CrackParams, ScaleParams, Site};
use crate::Image;
use rayon::prelude::*;
use std::time::Instant;

/// A polyline segment `a + t u`, `t` in `[0, 1]`, with `inv = 1 / |u|^2`
/// (0 for a degenerate segment, whose nearest point is then `a`).
struct Seg {
    a: [f64; 2],
    u: [f64; 2],
    inv: f64,
}

impl Seg {
    fn new(a: [f64; 2], b: [f64; 2]) -> Self {
        let u = [b[0] - a[0], b[1] - a[1]];
        let l2 = u[0] * u[0] + u[1] * u[1];
        Seg { a, u, inv: if l2 <= 1e-24 { 0.0 } else { 1.0 / l2 } }
    }
}

/// Geometry of one site prepared for rendering.
struct Prep {
    points: Vec<[f64; 2]>,
    /// At least one (a point site is one degenerate segment), with `a`
    /// relative to `cog`.
    rel: Vec<Seg>,
    cog: [f64; 2],
    /// Bounding box of the polyline relative to `cog`.
    lo: [f64; 2],
    hi: [f64; 2],
    presence: f64,
}

#[derive(Clone, Copy)]
pub(crate) struct Domain {
    pub w: usize,
    pub h: usize,
    pub periodic: bool,
}

/// `d` wrapped to `[-n/2, n/2]` (the nearest periodic image); the common
/// case of a coordinate within one period avoids a division.
fn wrap(d: f64, n: f64) -> f64 {
    let a = d.abs();
    if a <= 0.5 * n {
        d
    } else if a <= 1.5 * n {
        if d > 0.0 {
            d - n
        } else {
            d + n
        }
    } else {
        d - (d / n).round() * n
    }
}

impl Domain {
    /// `p - q`, wrapped to the nearest periodic image when periodic.
    pub fn delta(&self, p: [f64; 2], q: [f64; 2]) -> [f64; 2] {
        let d = [p[0] - q[0], p[1] - q[1]];
        if self.periodic {
            [wrap(d[0], self.w as f64), wrap(d[1], self.h as f64)]
        } else {
            d
        }
    }
    pub fn dist(&self, p: [f64; 2], q: [f64; 2]) -> f64 {
        let d = self.delta(p, q);
        (d[0] * d[0] + d[1] * d[1]).sqrt()
    }
}

/// Nearest point of segment `a b` to `p`.
fn nearest_on_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    let (ux, uy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = ux * ux + uy * uy;
    if l2 <= 1e-24 {
        return a;
    }
    let t = (((p[0] - a[0]) * ux + (p[1] - a[1]) * uy) / l2).clamp(0.0, 1.0);
    [a[0] + t * ux, a[1] + t * uy]
}

/// Marks the texels whose centres lie within half a texel of the polyline
/// as seeds of site `id`. Where polylines overlap, the texel goes to the
/// lowest `d^2` (`d` from its centre to the polyline), then the lower id; a
/// polyline that covers no texel centre still claims the texel holding its
/// first vertex.
fn rasterize(dom: &Domain, s: &Prep, id: u32, f: &mut [f64], lab: &mut [u32], key: &mut [f64]) {
    let (w, h) = (dom.w as i64, dom.h as i64);
    let claim = |x: i64, y: i64, d2: f64, f: &mut [f64], lab: &mut [u32], key: &mut [f64]| -> bool {
        let (x, y) = if dom.periodic {
            (x.rem_euclid(w), y.rem_euclid(h))
        } else if x < 0 || y < 0 || x >= w || y >= h {
            return false;
        } else {
            (x, y)
        };
        let j = (y * w + x) as usize;
        if d2 < key[j] || (d2 == key[j] && id < lab[j]) {
            key[j] = d2;
            f[j] = 0.0;
            lab[j] = id;
        }
        true
    };
    let mut any = false;
    let segs = s.points.len().max(2) - 1;
    for i in 0..segs {
        let a = s.points[i];
        let b = s.points[(i + 1).min(s.points.len() - 1)];
        let x0 = (a[0].min(b[0]) - 1.0).floor() as i64;
        let x1 = (a[0].max(b[0]) + 1.0).ceil() as i64;
        let y0 = (a[1].min(b[1]) - 1.0).floor() as i64;
        let y1 = (a[1].max(b[1]) + 1.0).ceil() as i64;
        for y in y0..=y1 {
            for x in x0..=x1 {
                let c = [x as f64 + 0.5, y as f64 + 0.5];
                let q = nearest_on_segment(c, a, b);
                let d2 = (c[0] - q[0]).powi(2) + (c[1] - q[1]).powi(2);
                if d2 <= 0.25 {
                    any |= claim(x, y, d2, f, lab, key);
                }
            }
        }
    }
    if !any {
        let p = s.points[0];
        let (x, y) = (p[0].floor() as i64, p[1].floor() as i64);
        let d2 = (x as f64 + 0.5 - p[0]).powi(2) + (y as f64 + 0.5 - p[1]).powi(2);
        claim(x.clamp(0, w - 1), y.clamp(0, h - 1), d2, f, lab, key);
    }
}

/// Seeds of the sites `ids` (indices into `prep`, used as labels) as the
/// weights and labels of the distance transform.
fn seeds(dom: &Domain, prep: &[Prep], ids: impl Iterator<Item = usize>) -> (Vec<f64>, Vec<u32>) {
    let n = dom.w * dom.h;
    let mut f = vec![f64::INFINITY; n];
    let mut lab = vec![NONE; n];
    let mut key = vec![f64::INFINITY; n];
    for i in ids {
        rasterize(dom, &prep[i], i as u32, &mut f, &mut lab, &mut key);
    }
    (f, lab)
}

/// Separable Gaussian filter (radius 3 sigma), periodic or edge-clamped: a
/// row pass over a padded copy of each row, then a column pass that adds
/// whole weighted rows (contiguous, so it vectorizes). Both passes sum in a
/// fixed order, so the result does not depend on the thread count.
pub(crate) fn gaussian_blur(data: &mut [f32], w: usize, h: usize, sigma: f64, periodic: bool) {
    if sigma <= 0.0 || data.is_empty() {
        return;
    }
    let r = (3.0 * sigma).ceil() as i64;
    let k: Vec<f64> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp()).collect();
    let norm: f64 = k.iter().sum();
    let k: Vec<f32> = k.iter().map(|v| (v / norm) as f32).collect();
    let idx = |i: i64, n: usize| -> usize {
        if periodic {
            i.rem_euclid(n as i64) as usize
        } else {
            i.clamp(0, n as i64 - 1) as usize
        }
    };
    let mut tmp = vec![0.0f32; data.len()];
    tmp.par_chunks_mut(w).zip(data.par_chunks(w)).for_each_init(Vec::new, |pad: &mut Vec<f32>, (out, row)| {
        pad.clear();
        pad.extend((-r..w as i64 + r).map(|i| row[idx(i, w)]));
        for (x, o) in out.iter_mut().enumerate() {
            *o = k.iter().zip(&pad[x..]).map(|(kv, v)| kv * v).sum();
        }
    });
    data.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        out.fill(0.0);
        for (t, &kv) in k.iter().enumerate() {
            let src = &tmp[idx(y as i64 + t as i64 - r, h) * w..][..w];
            for (o, &v) in out.iter_mut().zip(src) {
                *o += kv * v;
            }
        }
    });
}

/// Crack depth and profile sigma for two sites whose centres are `cog_dist`
/// apart, `spacing` being the mean site spacing: `rel = min(cog_dist /
/// spacing, 3)`, depth `rel ^ depth_exponent`, `sigma = crack_width * (0.5 + 0.5 rel)`.
pub fn crack_depth(cog_dist: f64, spacing: f64, sp: &ScaleParams) -> (f64, f64) {
    let rel = (cog_dist / spacing).min(3.0);
    (rel.powf(sp.depth_exponent), sp.crack_width * (0.5 + 0.5 * rel))
}

/// The cell adjacency of a label image (4-neighbours), as sorted neighbour
/// lists: the neighbours of cell `a` are `list[start[a]..start[a + 1]]`.
fn adjacency(dom: &Domain, cells: &[u32], count: usize) -> (Vec<usize>, Vec<u32>) {
    let (w, h) = (dom.w, dom.h);
    let rows: Vec<Vec<(u32, u32)>> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut pairs = Vec::new();
            let row = &cells[y * w..(y + 1) * w];
            let below = if y + 1 < h {
                Some(&cells[(y + 1) * w..(y + 2) * w])
            } else if dom.periodic {
                Some(&cells[..w])
            } else {
                None
            };
            let mut add = |a: u32, b: u32| {
                if a != b && a != NONE && b != NONE {
                    pairs.push((a.min(b), a.max(b)));
                }
            };
            for x in 0..w {
                if x + 1 < w {
                    add(row[x], row[x + 1]);
                } else if dom.periodic {
                    add(row[x], row[0]);
                }
                if let Some(b) = below {
                    add(row[x], b[x]);
                }
            }
            pairs.sort_unstable();
            pairs.dedup();
            pairs
        })
        .collect();
    let mut pairs: Vec<(u32, u32)> = rows.into_iter().flatten().flat_map(|(a, b)| [(a, b), (b, a)]).collect();
    pairs.sort_unstable();
    pairs.dedup();
    let mut start = vec![0usize; count + 1];
    for &(a, _) in &pairs {
        start[a as usize + 1] += 1;
    }
    for i in 0..count {
        start[i + 1] += start[i];
    }
    (start, pairs.into_iter().map(|p| p.1).collect())
}

/// Neighbours and neighbours' neighbours of every cell (without the cell),
/// in the layout of [`adjacency`]. The profile takes its candidate cracks
/// from this two-ring: a cell entering it is so far away that its term is
/// zero, whereas entering the one-ring (a Voronoi edge flip) happens right
/// at a crack junction, where a one-ring profile would jump.
fn ring2((start, list): (Vec<usize>, Vec<u32>)) -> (Vec<usize>, Vec<u32>) {
    let n = start.len() - 1;
    let lists: Vec<Vec<u32>> = (0..n)
        .into_par_iter()
        .map(|a| {
            let mut r: Vec<u32> = list[start[a]..start[a + 1]].to_vec();
            for &b in &list[start[a]..start[a + 1]] {
                r.extend(list[start[b as usize]..start[b as usize + 1]].iter().filter(|&&c| c as usize != a));
            }
            r.sort_unstable();
            r.dedup();
            r
        })
        .collect();
    let mut s2 = vec![0usize; n + 1];
    for (a, r) in lists.iter().enumerate() {
        s2[a + 1] = s2[a] + r.len();
    }
    (s2, lists.into_iter().flatten().collect())
}

/// Wall-clock milliseconds spent in the stages of [`render_timed`], summed over scales.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RenderTimings {
    /// Polylines to labelled seed texels.
    pub rasterize: f64,
    /// Labelled distance transform (the generalized Voronoi cells).
    pub voronoi: f64,
    /// Cell adjacency and per-pair crack depth and width.
    pub adjacency: f64,
    /// Gaussian crack profiles.
    pub profile: f64,
    /// Per-scale Gaussian filter.
    pub blur: f64,
    /// Weighted sum of the scales.
    pub sum: f64,
}

fn lap(t: &mut Instant) -> f64 {
    let ms = t.elapsed().as_secs_f64() * 1e3;
    *t = Instant::now();
    ms
}

/// One crack between a cell and its neighbour `c`.
struct Edge {
    c: u32,
    /// Log of the depth (`-inf` for no crack).
    ln_depth: f64,
    sigma: f64,
}

/// Side of the square texel tiles of the profile stage.
const TILE: usize = 8;

/// What the profile stage reads: the cells, the prepared sites and each
/// cell's candidate cracks `edges[start[a]..start[a + 1]]`.
struct ProfileCtx<'a> {
    dom: Domain,
    cells: &'a [u32],
    prep: &'a [Prep],
    start: &'a [usize],
    edges: &'a [Edge],
}

/// Per-tile scratch, structure of arrays over the texels of one cell in
/// the tile (`x`, `y`: texel centres), so the inner loops vectorize.
#[derive(Default)]
struct TileScratch {
    /// Texel indices in the tile, grouped by cell (`groups`: cell, range).
    order: Vec<usize>,
    groups: Vec<(u32, usize, usize)>,
    x: Vec<f64>,
    y: Vec<f64>,
    /// Offsets to the current site's centre, then its nearest vector.
    rx: Vec<f64>,
    ry: Vec<f64>,
    l2: Vec<f64>,
    vx: Vec<f64>,
    vy: Vec<f64>,
    /// Own site: `F_a` and `k_a * grad d_a`.
    fa: Vec<f64>,
    gx: Vec<f64>,
    gy: Vec<f64>,
    /// Largest `ln(depth) - s^2 / (2 sigma^2)` so far.
    key: Vec<f64>,
}

/// `p - cog` for every texel of the group along one axis, wrapped to the
/// nearest periodic image as [`Domain::delta`] does: when the whole group
/// maps to one image (all but tiny domains) that is one shift for all.
fn offsets(p: &[f64], cog: f64, n: Option<f64>, out: &mut Vec<f64>) {
    out.clear();
    let Some(n) = n else {
        out.extend(p.iter().map(|&v| v - cog));
        return;
    };
    let (lo, hi) = p.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let d0 = wrap(lo - cog, n);
    if d0 > -0.5 * n && d0 + (hi - lo) < 0.5 * n {
        let shift = d0 - (lo - cog);
        out.extend(p.iter().map(|&v| (v - cog) + shift));
    } else {
        out.extend(p.iter().map(|&v| wrap(v - cog, n)));
    }
}

/// Squared distance from the offsets `rx, ry` (relative to the site's
/// centre) to the polyline, and the vector from its nearest point: the
/// first segment attaining the minimum wins, as in [`polyline_distance`].
fn nearest_batch(segs: &[Seg], s: &mut TileScratch) {
    let k = s.rx.len();
    s.l2.clear();
    s.l2.resize(k, f64::INFINITY);
    s.vx.clear();
    s.vx.resize(k, 0.0);
    s.vy.clear();
    s.vy.resize(k, 0.0);
    for g in segs {
        for i in 0..k {
            let r = [s.rx[i] - g.a[0], s.ry[i] - g.a[1]];
            let t = ((r[0] * g.u[0] + r[1] * g.u[1]) * g.inv).clamp(0.0, 1.0);
            let v = [r[0] - t * g.u[0], r[1] - t * g.u[1]];
            let l2 = v[0] * v[0] + v[1] * v[1];
            let better = l2 < s.l2[i];
            s.l2[i] = if better { l2 } else { s.l2[i] };
            s.vx[i] = if better { v[0] } else { s.vx[i] };
            s.vy[i] = if better { v[1] } else { s.vy[i] };
        }
    }
}

/// Distance between the intervals `[p0, p1]` (texel centres) and
/// `cog + [lo, hi]` along one axis, over all periodic images when `n` is
/// `Some(period)`: a lower bound of the distance from any of the texels to
/// the polyline's bounding box.
fn interval_gap(p0: f64, p1: f64, cog: f64, lo: f64, hi: f64, n: Option<f64>) -> f64 {
    let d = 0.5 * (p0 + p1) - cog - 0.5 * (lo + hi);
    let d = n.map_or(d, |n| wrap(d, n));
    (d.abs() - 0.5 * (p1 - p0) - 0.5 * (hi - lo)).max(0.0)
}

/// The crack profile of one tile (`rows` holds the tile's band of rows).
///
/// Each texel takes the deepest profile over the candidate cracks of its own
/// cell (a maximum of continuous functions, so no seams where the nearest
/// crack changes inside a cell). The candidates are tried for all of a
/// cell's texels in the tile at once; one is skipped without its polyline
/// distances when a lower bound from its bounding box puts all of them
/// beyond 3 sigma (`|grad F_a - grad F_c| <= 2`), which only saves work.
/// The deepest profile is picked in the log domain, `ln(depth) - s^2 / (2
/// sigma^2)`, so only one `exp` per texel is needed.
fn profile_tile(ctx: &ProfileCtx, x0: usize, y0: usize, rows: &mut [f32], s: &mut TileScratch) {
    let (dom, prep) = (&ctx.dom, ctx.prep);
    let w = dom.w;
    let (bw, bh) = (TILE.min(w - x0), rows.len() / w);
    let period = |n: usize| if dom.periodic { Some(n as f64) } else { None };
    // Group the tile's texels by cell, cells in order of first appearance.
    s.order.clear();
    s.groups.clear();
    for ty in 0..bh {
        for tx in 0..bw {
            let a = ctx.cells[(y0 + ty) * w + x0 + tx];
            if a != NONE && !s.groups.iter().any(|g| g.0 == a) {
                s.groups.push((a, 0, 0));
            }
        }
    }
    for gi in 0..s.groups.len() {
        let a = s.groups[gi].0;
        let first = s.order.len();
        for ty in 0..bh {
            for tx in 0..bw {
                if ctx.cells[(y0 + ty) * w + x0 + tx] == a {
                    s.order.push(ty * bw + tx);
                }
            }
        }
        s.groups[gi] = (a, first, s.order.len());
    }
    for gi in 0..s.groups.len() {
        let (a, first, last) = s.groups[gi];
        let sa = &prep[a as usize];
        s.x.clear();
        s.y.clear();
        for &i in &s.order[first..last] {
            s.x.push((x0 + i % bw) as f64 + 0.5);
            s.y.push((y0 + i / bw) as f64 + 0.5);
        }
        let k = s.x.len();
        offsets(&s.x, sa.cog[0], period(dom.w), &mut s.rx);
        offsets(&s.y, sa.cog[1], period(dom.h), &mut s.ry);
        nearest_batch(&sa.rel, s);
        s.fa.clear();
        s.gx.clear();
        s.gy.clear();
        for i in 0..k {
            let da = s.l2[i].sqrt();
            // The unit gradient of d_a (zero on the polyline).
            let inv = if da > 1e-12 { 1.0 / da } else { 0.0 };
            s.fa.push(da);
            s.gx.push(s.vx[i] * inv);
            s.gy.push(s.vy[i] * inv);
        }
        let max_fa = s.fa.iter().copied().fold(0.0, f64::max);
        let (xl, xh) = s.x.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
        let (yl, yh) = s.y.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
        s.key.clear();
        s.key.resize(k, f64::NEG_INFINITY);
        for e in &ctx.edges[ctx.start[a as usize]..ctx.start[a as usize + 1]] {
            let sc = &prep[e.c as usize];
            let ex = interval_gap(xl, xh, sc.cog[0], sc.lo[0], sc.hi[0], period(dom.w));
            let ey = interval_gap(yl, yh, sc.cog[1], sc.lo[1], sc.hi[1], period(dom.h));
            let lim = max_fa + 6.0 * e.sigma;
            if ex * ex + ey * ey > lim * lim || e.ln_depth == f64::NEG_INFINITY {
                continue;
            }
            offsets(&s.x, sc.cog[0], period(dom.w), &mut s.rx);
            offsets(&s.y, sc.cog[1], period(dom.h), &mut s.ry);
            nearest_batch(&sc.rel, s);
            let (cut, half_inv) = (3.0 * e.sigma, 0.5 / (e.sigma * e.sigma));
            for i in 0..k {
                let fc = s.l2[i].sqrt();
                let inv = if fc > 1e-12 { 1.0 / fc } else { 0.0 };
                let g = [s.gx[i] - s.vx[i] * inv, s.gy[i] - s.vy[i] * inv];
                let gn = (g[0] * g[0] + g[1] * g[1]).sqrt().max(0.5);
                let d = (s.fa[i] - fc).abs() / gn;
                let key = if d > cut { f64::NEG_INFINITY } else { e.ln_depth - d * d * half_inv };
                s.key[i] = s.key[i].max(key);
            }
        }
        for (&i, &key) in s.order[first..last].iter().zip(&s.key) {
            let v = if key == f64::NEG_INFINITY { 0.0 } else { -key.exp() };
            rows[(i / bw) * w + x0 + i % bw] = v as f32;
        }
    }
}

/// The height field of one scale's sites (before blur and amount); `spacing`
/// replaces the mean site spacing `sqrt(area / total presence)` if given.
fn render_scale(
    dom: Domain,
    sites: &[&Site],
    sp: &ScaleParams,
    spacing: Option<f64>,
    times: &mut RenderTimings,
) -> Vec<f32> {
    let (w, h) = (dom.w, dom.h);
    let n = w * h;
    let mut clock = Instant::now();
    let prep: Vec<Prep> = sites
        .iter()
        .map(|s| {
            let cog = s.cog();
            let (mut lo, mut hi) = ([0.0f64; 2], [0.0f64; 2]);
            for q in &s.points {
                let r = [q[0] - cog[0], q[1] - cog[1]];
                lo = [lo[0].min(r[0]), lo[1].min(r[1])];
                hi = [hi[0].max(r[0]), hi[1].max(r[1])];
            }
            let at = |q: [f64; 2]| [q[0] - cog[0], q[1] - cog[1]];
            let rel = if s.points.len() == 1 {
                vec![Seg::new(at(s.points[0]), at(s.points[0]))]
            } else {
                s.points.windows(2).map(|q| Seg::new(at(q[0]), at(q[1]))).collect()
            };
            Prep { points: s.points.clone(), rel, cog, lo, hi, presence: s.presence }
        })
        .collect();
    let total_presence: f64 = prep.iter().map(|p| p.presence).sum();
    if prep.is_empty() || total_presence <= 0.0 {
        return vec![0.0; n];
    }
    let spacing = spacing.unwrap_or_else(|| ((w * h) as f64 / total_presence).sqrt());

    let (f, lab) = seeds(&dom, &prep, 0..prep.len());
    times.rasterize += lap(&mut clock);
    let cells = edt(w, h, &f, &lab, dom.periodic).label;
    times.voronoi += lap(&mut clock);

    let (start, list) = ring2(adjacency(&dom, &cells, prep.len()));
    let edges: Vec<Edge> = (0..prep.len())
        .flat_map(|a| list[start[a]..start[a + 1]].iter().map(move |&c| (a, c)))
        .map(|(a, c)| {
            let (sa, sc) = (&prep[a], &prep[c as usize]);
            let (depth, sigma) = crack_depth(dom.dist(sa.cog, sc.cog), spacing, sp);
            Edge { c, ln_depth: depth.ln(), sigma }
        })
        .collect();
    times.adjacency += lap(&mut clock);

    let mut out = vec![0.0f32; n];
    let ctx = ProfileCtx { dom, cells: &cells, prep: &prep, start: &start, edges: &edges };
    out.par_chunks_mut(w * TILE).enumerate().for_each_init(TileScratch::default, |scratch, (band, rows)| {
        for x0 in (0..w).step_by(TILE) {
            profile_tile(&ctx, x0, band * TILE, rows, scratch);
        }
    });
    times.profile += lap(&mut clock);
    gaussian_blur(&mut out, w, h, sp.blur, dom.periodic);
    times.blur += lap(&mut clock);
    out
}

/// The height field of `sites` under `params` (one channel "height"): the sum
/// over scales of `amount * blur(scale)`. Sites are checked (finite, non-empty,
/// scale in range). Scales are rendered one after the other, each in parallel.
pub fn render(sites: &[Site], params: &CrackParams) -> Result<Image, CrackError> {
    render_timed(sites, params).map(|r| r.0)
}

/// [`render`] with the time spent in each stage (for the benchmark).
pub fn render_timed(sites: &[Site], params: &CrackParams) -> Result<(Image, RenderTimings), CrackError> {
    render_spaced(sites, params, None)
}

/// [`render_timed`] with every scale's mean site spacing fixed to `spacing`
/// if given: the fit compares patterns of different site counts under the
/// same crack depths.
pub(crate) fn render_spaced(
    sites: &[Site],
    params: &CrackParams,
    spacing: Option<f64>,
) -> Result<(Image, RenderTimings), CrackError> {
    params.validate()?;
    check_sites(sites, params.scales.len())?;
    let dom = Domain { w: params.width, h: params.height, periodic: params.tileable };
    let mut times = RenderTimings::default();
    let mut acc = vec![0.0f32; params.width * params.height];
    for (k, sp) in params.scales.iter().enumerate() {
        let mine: Vec<&Site> = sites.iter().filter(|s| s.scale == k).collect();
        let hs = render_scale(dom, &mine, sp, spacing, &mut times);
        let clock = Instant::now();
        acc.par_iter_mut().zip(&hs).for_each(|(a, v)| *a += (sp.amount * *v as f64) as f32);
        times.sum += clock.elapsed().as_secs_f64() * 1e3;
    }
    Ok((Image::from_data(params.width, params.height, 1, acc).with_names(["height"]), times))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one_scale(w: usize, h: usize, tileable: bool) -> CrackParams {
        CrackParams {
            width: w,
            height: h,
            tileable,
            scales: vec![ScaleParams { sites: 0, crack_width: 1.0, ..ScaleParams::default() }],
            ..CrackParams::default()
        }
    }

    #[test]
    fn two_point_sites_crack_along_their_bisector_with_the_gaussian_profile() {
        let p = one_scale(40, 20, false);
        let sites = vec![Site::new(0, vec![[10.0, 10.0]]), Site::new(0, vec![[30.0, 10.0]])];
        let img = render(&sites, &p).unwrap();
        // Bisector x = 20; the cog distance 20 over spacing sqrt(800 / 2) = 20 gives rel 1.
        let (depth, sigma) = crack_depth(20.0, 20.0, &p.scales[0]);
        assert!((depth - 1.0).abs() < 1e-12 && (sigma - 1.0).abs() < 1e-12);
        for x in 14..26 {
            let s = (x as f64 + 0.5 - 20.0).abs();
            let want = if s > 3.0 * sigma { 0.0 } else { -depth * (-s * s / (2.0 * sigma * sigma)).exp() };
            // Exact on the line through the sites (texel row 9.5 is 0.5 off it),
            // a second-order error of the first-order distance elsewhere.
            for y in 0..20 {
                let tol = if y == 9 || y == 10 { 1e-4 } else { 5e-3 };
                assert!((img.get(x, y, 0) as f64 - want).abs() < tol, "x {x} y {y}: {} vs {want}", img.get(x, y, 0));
            }
        }
        assert_eq!(img.get(5, 5, 0), 0.0);
    }

    #[test]
    fn polyline_site_cells_follow_the_polyline() {
        // A long horizontal segment and a point below it: the crack runs
        // parallel to the segment (the parabola's vertex half way).
        let p = one_scale(64, 64, false);
        let sites = vec![Site::new(0, vec![[8.0, 20.0], [56.0, 20.0]]), Site::new(0, vec![[32.0, 40.0]])];
        let img = render(&sites, &p).unwrap();
        let col: Vec<f32> = (0..64).map(|y| img.get(32, y, 0)).collect();
        let ymin = (0..64).min_by(|&a, &b| col[a].total_cmp(&col[b])).unwrap();
        assert!(ymin == 29 || ymin == 30, "deepest at y {ymin}");
    }

    #[test]
    fn stiff_cases_zero_one_coincident_and_degenerate_sites() {
        for tileable in [false, true] {
            let p = one_scale(24, 16, tileable);
            let flat = |img: &Image| img.data().iter().all(|&v| v == 0.0);
            assert!(flat(&render(&[], &p).unwrap()));
            assert!(flat(&render(&[Site::new(0, vec![[5.0, 5.0]])], &p).unwrap()));
            // Two coincident sites and a zero-length polyline: a single cell, no crack.
            let same = vec![
                Site::new(0, vec![[5.0, 5.0]]),
                Site::new(0, vec![[5.0, 5.0]]),
                Site::new(0, vec![[5.0, 5.0], [5.0, 5.0], [5.0, 5.0]]),
            ];
            let img = render(&same, &p).unwrap();
            assert!(flat(&img));
            // Coincident plus a distinct site: exactly the two-site pattern.
            let two = vec![Site::new(0, vec![[5.0, 5.0]]), Site::new(0, vec![[17.0, 9.0]])];
            let mut three = two.clone();
            three.push(Site::new(0, vec![[17.0, 9.0], [17.0, 9.0]]));
            let a = render(&two, &p).unwrap();
            assert!(!flat(&a));
            // The spacing (so depth and width) changes with the count, the
            // crack's place does not: the deepest texel of every row agrees.
            let b = render(&three, &p).unwrap();
            for y in 0..16 {
                let deepest =
                    |img: &Image| (0..24).min_by(|&i, &j| img.get(i, y, 0).total_cmp(&img.get(j, y, 0))).unwrap();
                assert_eq!(deepest(&a), deepest(&b), "row {y}");
            }
            // Sites outside the grid are still placed.
            let far = vec![Site::new(0, vec![[-50.0, 3.0]]), Site::new(0, vec![[12.0, 8.0]])];
            assert!(render(&far, &p).unwrap().find_non_finite().is_none());
        }
        let bad = vec![Site { scale: 0, points: vec![[f64::NAN, 1.0]], presence: 1.0 }];
        assert!(matches!(render(&bad, &one_scale(8, 8, true)), Err(CrackError::NonFinite { .. })));
        let bad = vec![Site { scale: 3, points: vec![[1.0, 1.0]], presence: 1.0 }];
        assert!(matches!(render(&bad, &one_scale(8, 8, true)), Err(CrackError::Param { .. })));
    }

    #[test]
    fn tileable_patterns_wrap_seamlessly() {
        let p = one_scale(48, 40, true);
        let sites = vec![Site::new(0, vec![[2.0, 20.0]]), Site::new(0, vec![[26.0, 20.0]])];
        let img = render(&sites, &p).unwrap();
        // Cracks at x = 14 and at x = 38 (the periodic bisector), same depth.
        let a = img.get(14, 10, 0);
        let b = img.get(38, 10, 0);
        assert!(a < -0.5 && (a - b).abs() < 1e-6, "{a} {b}");
        // Shifting all sites by a period-wrapped offset shifts the field.
        let shifted: Vec<Site> = sites.iter().map(|s| Site::new(0, vec![[s.points[0][0] + 10.0, 20.0]])).collect();
        let img2 = render(&shifted, &p).unwrap();
        for y in 0..40 {
            for x in 0..48 {
                assert!((img.get(x, y, 0) - img2.get((x + 10) % 48, y, 0)).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn presence_weighs_sites_in_the_spacing_only() {
        let p = one_scale(40, 40, true);
        let base =
            vec![Site::new(0, vec![[10.0, 10.0]]), Site::new(0, vec![[30.0, 30.0]]), Site::new(0, vec![[10.0, 30.0]])];
        let a = render(&base, &p).unwrap();
        let max_diff = |b: &Image| a.data().iter().zip(b.data()).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        // A site splitting off another (as in a morph): nearly coincident and
        // of tiny presence, it changes the field by a small amount only.
        let mut with = base.clone();
        with.push(Site { scale: 0, points: vec![[10.0 + 1e-3, 30.0]], presence: 1e-3 });
        let d = max_diff(&render(&with, &p).unwrap());
        assert!(d < 0.01, "max change {d}");
        // At full presence the same copy deepens every crack (a smaller spacing).
        with[3].presence = 1.0;
        let deeper = render(&with, &p).unwrap();
        assert!(deeper.range().0 < a.range().0 - 0.05, "{:?} vs {:?}", deeper.range(), a.range());
        // No weight at all: no crack.
        let none: Vec<Site> = base.iter().map(|s| Site { presence: 0.0, ..s.clone() }).collect();
        assert!(render(&none, &p).unwrap().data().iter().all(|&v| v == 0.0));
    }

    #[test]
    fn blur_preserves_the_mean_on_periodic_domains() {
        let mut d: Vec<f32> = (0..30 * 20).map(|i| ((i * 37) % 11) as f32).collect();
        let mean0: f64 = d.iter().map(|&v| v as f64).sum::<f64>();
        gaussian_blur(&mut d, 30, 20, 1.7, true);
        let mean1: f64 = d.iter().map(|&v| v as f64).sum::<f64>();
        assert!((mean0 - mean1).abs() < 1e-3 * mean0);
    }
}
