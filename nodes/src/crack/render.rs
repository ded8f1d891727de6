//! Rendering sites into a crack height field (§9.2.2): per scale, rasterize
//! the polylines as labelled seeds, compute the generalized Voronoi diagram
//! by an exact distance transform, find the cell borders, give each border a
//! depth from the distance between the two sites' centres and draw a
//! depth-dependent Gaussian profile around it; then blur each scale and sum
//! the scales with their factors.
//!
//! The profile is drawn with sub-texel accuracy: the distance of a texel to
//! the border between sites `a` and `c` is estimated to first order as
//! `|F_a - F_c| / |grad F_a - grad F_c|`, where `F` is the exact distance to
//! the polyline (for a site with power weight `w`, `sqrt(d^2 + w)`); for two
//! point sites this is exact on the line through them, with a second-order
//! error elsewhere.

use super::edt::{edt, NONE};
use super::{check_sites, CrackError, CrackParams, ScaleParams, Site};
use crate::Image;
use rayon::prelude::*;

/// Geometry of one site prepared for rendering.
struct Prep {
    points: Vec<[f64; 2]>,
    cog: [f64; 2],
    presence: f64,
    /// Power weight of the site's seeds: 0 for fully present sites.
    weight: f64,
}

#[derive(Clone, Copy)]
pub(crate) struct Domain {
    pub w: usize,
    pub h: usize,
    pub periodic: bool,
}

impl Domain {
    /// `p - q`, wrapped to the nearest periodic image when periodic.
    pub fn delta(&self, p: [f64; 2], q: [f64; 2]) -> [f64; 2] {
        let mut d = [p[0] - q[0], p[1] - q[1]];
        if self.periodic {
            let (w, h) = (self.w as f64, self.h as f64);
            d[0] -= (d[0] / w).round() * w;
            d[1] -= (d[1] / h).round() * h;
        }
        d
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

/// Distance from `p` to the polyline and the unit vector from its nearest
/// point towards `p` (zero when `p` lies on it). Periodic domains take the
/// image of `p` nearest to `cog`.
fn polyline_distance(dom: &Domain, p: [f64; 2], s: &Prep) -> (f64, [f64; 2]) {
    let d = dom.delta(p, s.cog);
    let p = [s.cog[0] + d[0], s.cog[1] + d[1]];
    let mut best = (f64::INFINITY, [0.0, 0.0]);
    let segs = s.points.len().max(2) - 1;
    for i in 0..segs {
        let a = s.points[i];
        let b = s.points[(i + 1).min(s.points.len() - 1)];
        let q = nearest_on_segment(p, a, b);
        let v = [p[0] - q[0], p[1] - q[1]];
        let l = (v[0] * v[0] + v[1] * v[1]).sqrt();
        if l < best.0 {
            best = (l, v);
        }
    }
    let (l, v) = best;
    if l > 1e-12 {
        (l, [v[0] / l, v[1] / l])
    } else {
        (0.0, [0.0, 0.0])
    }
}

/// Marks the texels whose centres lie within half a texel of the polyline
/// as seeds of site `id`. Where polylines overlap, the texel goes to the
/// lowest `d^2 + weight` (`d` from its centre to the polyline), then the
/// lower id, so claims change continuously with the weights; a polyline that
/// covers no texel centre still claims the texel holding its first vertex.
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
        let k = d2 + s.weight;
        if k < key[j] || (k == key[j] && id < lab[j]) {
            key[j] = k;
            f[j] = s.weight;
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

/// Separable Gaussian filter (radius 3 sigma), periodic or edge-clamped.
pub(crate) fn gaussian_blur(data: &mut [f32], w: usize, h: usize, sigma: f64, periodic: bool) {
    if sigma <= 0.0 {
        return;
    }
    let r = (3.0 * sigma).ceil() as i64;
    let k: Vec<f64> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp()).collect();
    let norm: f64 = k.iter().sum();
    let k: Vec<f64> = k.iter().map(|v| v / norm).collect();
    let idx = |i: i64, n: usize| -> usize {
        if periodic {
            i.rem_euclid(n as i64) as usize
        } else {
            i.clamp(0, n as i64 - 1) as usize
        }
    };
    let mut tmp = vec![0.0f32; data.len()];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let mut acc = 0.0f64;
            for (t, kv) in k.iter().enumerate() {
                acc += kv * data[y * w + idx(x as i64 + t as i64 - r, w)] as f64;
            }
            *o = acc as f32;
        }
    });
    data.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let mut acc = 0.0f64;
            for (t, kv) in k.iter().enumerate() {
                acc += kv * tmp[idx(y as i64 + t as i64 - r, h) * w + x] as f64;
            }
            *o = acc as f32;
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

/// The height field of one scale's sites (before blur and amount).
pub(crate) fn render_scale(dom: Domain, sites: &[&Site], sp: &ScaleParams) -> Vec<f32> {
    let (w, h) = (dom.w, dom.h);
    let n = w * h;
    let mut prep: Vec<Prep> = sites
        .iter()
        .filter(|s| s.presence > 0.0)
        .map(|s| Prep { points: s.points.clone(), cog: s.cog(), presence: s.presence, weight: 0.0 })
        .collect();
    let total_presence: f64 = prep.iter().map(|p| p.presence).sum();
    if prep.is_empty() || total_presence <= 0.0 {
        return vec![0.0; n];
    }
    let spacing = ((w * h) as f64 / total_presence).sqrt();

    // Fading sites get a power weight ((1 - presence) R)^2 with R beyond the
    // largest distance to a fully present site: at presence 0 their cells are
    // empty, and they grow continuously with presence.
    if prep.iter().any(|p| p.presence < 1.0) {
        let mut f = vec![f64::INFINITY; n];
        let mut lab = vec![NONE; n];
        let mut key = vec![f64::INFINITY; n];
        let mut full = 0;
        for (i, p) in prep.iter().enumerate().filter(|(_, p)| p.presence >= 1.0) {
            rasterize(&dom, p, i as u32, &mut f, &mut lab, &mut key);
            full += 1;
        }
        let r = if full > 0 {
            let e = edt(w, h, &f, &lab, dom.periodic);
            e.d2.iter().fold(0.0f64, |a, &b| a.max(b)).sqrt() + 1.0
        } else {
            ((w * w + h * h) as f64).sqrt() + 1.0
        };
        for p in &mut prep {
            p.weight = ((1.0 - p.presence.min(1.0)) * r).powi(2);
        }
    }

    let mut f = vec![f64::INFINITY; n];
    let mut lab = vec![NONE; n];
    let mut key = vec![f64::INFINITY; n];
    for (i, p) in prep.iter().enumerate() {
        rasterize(&dom, p, i as u32, &mut f, &mut lab, &mut key);
    }
    let cells = edt(w, h, &f, &lab, dom.periodic).label;

    // Border texels (a 4-neighbour belongs to another cell) and the cell
    // adjacency, collected row by row in order, then sorted.
    type RowScan = (Vec<bool>, Vec<(u32, u32)>);
    let rows: Vec<RowScan> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut is_border = vec![false; w];
            let mut pairs = Vec::new();
            for (x, b) in is_border.iter_mut().enumerate() {
                let me = cells[y * w + x];
                let nbs = [
                    (x as i64 + 1, y as i64),
                    (x as i64, y as i64 + 1),
                    (x as i64 - 1, y as i64),
                    (x as i64, y as i64 - 1),
                ];
                for (nx, ny) in nbs {
                    let (nx, ny) = if dom.periodic {
                        (nx.rem_euclid(w as i64), ny.rem_euclid(h as i64))
                    } else if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    } else {
                        (nx, ny)
                    };
                    let l = cells[ny as usize * w + nx as usize];
                    if l != me {
                        *b = true;
                        pairs.push((me, l));
                    }
                }
            }
            pairs.sort_unstable();
            pairs.dedup();
            (is_border, pairs)
        })
        .collect();
    let mut pairs: Vec<(u32, u32)> = rows.iter().flat_map(|r| r.1.iter().copied()).collect();
    pairs.sort_unstable();
    pairs.dedup();
    let mut adj_start = vec![0usize; prep.len() + 1];
    for &(a, _) in &pairs {
        adj_start[a as usize + 1] += 1;
    }
    for i in 0..prep.len() {
        adj_start[i + 1] += adj_start[i];
    }
    let bf: Vec<f64> = rows.iter().flat_map(|r| r.0.iter().map(|&b| if b { 0.0 } else { f64::INFINITY })).collect();
    let bl = vec![0u32; n];
    let border = edt(w, h, &bf, &bl, dom.periodic);

    // Each texel takes the deepest profile over the cracks of its own cell
    // (a minimum of continuous functions, so no seams where the nearest crack
    // changes inside a cell).
    let cutoff = 3.0 * crack_depth(3.0 * spacing, spacing, sp).1 + 2.0;
    let mut out = vec![0.0f32; n];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let j = y * w + x;
            let a = cells[j];
            if a == NONE || border.d2[j].sqrt() > cutoff {
                continue;
            }
            let sa = &prep[a as usize];
            let p = [x as f64 + 0.5, y as f64 + 0.5];
            let (da, ga) = polyline_distance(&dom, p, sa);
            let fa = (da * da + sa.weight).sqrt();
            let ka = if fa > 0.0 { da / fa } else { 1.0 };
            let mut best = 0.0f64;
            for &(_, c) in &pairs[adj_start[a as usize]..adj_start[a as usize + 1]] {
                let sc = &prep[c as usize];
                let (dc, gc) = polyline_distance(&dom, p, sc);
                let fc = (dc * dc + sc.weight).sqrt();
                let kc = if fc > 0.0 { dc / fc } else { 1.0 };
                let g = [ga[0] * ka - gc[0] * kc, ga[1] * ka - gc[1] * kc];
                let gn = (g[0] * g[0] + g[1] * g[1]).sqrt().max(0.5);
                let s = (fa - fc).abs() / gn;
                let (depth, sigma) = crack_depth(dom.dist(sa.cog, sc.cog), spacing, sp);
                if s > 3.0 * sigma {
                    continue;
                }
                let depth = depth * sa.presence.min(sc.presence);
                best = best.min(-depth * (-s * s / (2.0 * sigma * sigma)).exp());
            }
            *o = best as f32;
        }
    });
    gaussian_blur(&mut out, w, h, sp.blur, dom.periodic);
    out
}

/// The height field of `sites` under `params` (one channel "height"): the sum
/// over scales of `amount * blur(scale)`. Sites are checked (finite, non-empty,
/// scale in range). Scales are rendered one after the other, each in parallel.
pub fn render(sites: &[Site], params: &CrackParams) -> Result<Image, CrackError> {
    params.validate()?;
    check_sites(sites, params.scales.len())?;
    let dom = Domain { w: params.width, h: params.height, periodic: params.tileable };
    let mut acc = vec![0.0f32; params.width * params.height];
    for (k, sp) in params.scales.iter().enumerate() {
        let mine: Vec<&Site> = sites.iter().filter(|s| s.scale == k).collect();
        let hs = render_scale(dom, &mine, sp);
        for (a, v) in acc.iter_mut().zip(&hs) {
            *a += (sp.amount * *v as f64) as f32;
        }
    }
    Ok(Image::from_data(params.width, params.height, 1, acc).with_names(["height"]))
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
    fn presence_zero_sites_leave_no_trace_and_presence_scales_cracks() {
        let p = one_scale(40, 40, true);
        let base =
            vec![Site::new(0, vec![[10.0, 10.0]]), Site::new(0, vec![[30.0, 30.0]]), Site::new(0, vec![[10.0, 30.0]])];
        let a = render(&base, &p).unwrap();
        let mut with = base.clone();
        with.push(Site { scale: 0, points: vec![[30.0, 10.0]], presence: 0.0 });
        assert_eq!(render(&with, &p).unwrap(), a);
        // A tiny presence changes the field by a small amount only.
        with[3].presence = 1e-3;
        let b = render(&with, &p).unwrap();
        let diff = a.data().iter().zip(b.data()).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(diff < 0.05, "max change {diff}");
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
