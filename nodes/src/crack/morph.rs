//! Morphing between two crack patterns (§9.2.3). Not the parameters are
//! interpolated but the sites: per scale, sites of A and B are matched by an
//! injective map minimizing `sum d(a_i, b_f(i))` with
//! `d(a, b) = lambda |cog(a) - cog(b)| + (1 - lambda) d_s(a, b)` (Hungarian
//! algorithm), then each pair moves its centre of gravity linearly and blends
//! its polyline shape. Sites without a partner split off or merge into the
//! matched site nearest to them: one of B's leftovers starts at t = 0 as a
//! copy of its parent's A site and blends into its own shape and place, one
//! of A's leftovers blends from its own into the B site of its parent, so a
//! new crack opens with a depth growing from zero (the depth follows the
//! distance of the two centres) and the parent's cracks are drawn by both
//! halves. Their `presence`, their weight in the mean spacing (so in every
//! crack's depth), runs from 0 to 1 (B's) or 1 to 0 (A's). Every site thus
//! moves linearly in `t` and the height field changes by `O(dt)` per step,
//! up to texels that change owner at a crack junction.
//!
//! The shape distance `d_s` is a simpler stand-in for Sederberg-Greenwood:
//! the mean distance between the two polylines sampled at `shape_samples`
//! equal arc-length steps relative to their centres, the better of both
//! directions. Shapes are blended on the union of both polylines' vertex
//! parameters, so each endpoint shape is reproduced exactly.

use super::hungarian::solve_assignment;
use super::render::Domain;
use super::{render, CrackError, CrackParams, CrackPattern, ScaleParams, Site};
use serde::{Deserialize, Serialize};

/// Parameters of a morph (RON: `MorphParams(lambda: 0.9, shape_samples: 9)`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MorphParams {
    /// Weight of the centre distance against the shape distance; the
    /// dissertation picks it close to 1 (least motion looks best). Default 0.9; `[0, 1]`.
    pub lambda: f64,
    /// Arc-length samples of the shape distance. Default 9; `2..=64`.
    pub shape_samples: usize,
}

impl Default for MorphParams {
    fn default() -> Self {
        Self { lambda: 0.9, shape_samples: 9 }
    }
}

/// The correspondence of one scale; indices are into the patterns' `sites`.
#[derive(Clone, Debug, PartialEq)]
pub struct ScaleMatch {
    /// `(a index, b index, b reversed)`.
    pub pairs: Vec<(usize, usize, bool)>,
    /// Sites of A that merge into the matched site nearest to them.
    pub a_only: Vec<usize>,
    /// Sites of B that split off the matched site nearest to them.
    pub b_only: Vec<usize>,
    /// The minimized total `sum d(a_i, b_f(i))`.
    pub cost: f64,
}

/// Site correspondences of every scale.
#[derive(Clone, Debug, PartialEq)]
pub struct Correspondence {
    pub scales: Vec<ScaleMatch>,
}

/// Normalized arc-length parameters of the vertices (all 0 for zero length).
fn vertex_params(s: &Site) -> Vec<f64> {
    let total = s.length();
    let mut acc = 0.0;
    let mut out = vec![0.0];
    for w in s.points.windows(2) {
        acc += super::dist(w[0], w[1]);
        out.push(if total > 0.0 { acc / total } else { 0.0 });
    }
    out
}

/// The point at normalized arc length `u` in `[0, 1]`.
fn point_at(s: &Site, u: f64) -> [f64; 2] {
    let total = s.length();
    if total <= 0.0 || s.points.len() == 1 {
        return s.points[0];
    }
    let target = u.clamp(0.0, 1.0) * total;
    let mut acc = 0.0;
    for w in s.points.windows(2) {
        let l = super::dist(w[0], w[1]);
        if acc + l >= target && l > 0.0 {
            let t = ((target - acc) / l).clamp(0.0, 1.0);
            return [w[0][0] + t * (w[1][0] - w[0][0]), w[0][1] + t * (w[1][1] - w[0][1])];
        }
        acc += l;
    }
    *s.points.last().unwrap()
}

/// Shape distance and whether B should be walked backwards.
fn shape_distance(a: &Site, b: &Site, k: usize) -> (f64, bool) {
    let (ca, cb) = (a.cog(), b.cog());
    let rel = |s: &Site, c: [f64; 2], u: f64| {
        let p = point_at(s, u);
        [p[0] - c[0], p[1] - c[1]]
    };
    let (mut fwd, mut bwd) = (0.0, 0.0);
    for i in 0..k {
        let u = i as f64 / (k - 1) as f64;
        let pa = rel(a, ca, u);
        fwd += super::dist(pa, rel(b, cb, u));
        bwd += super::dist(pa, rel(b, cb, 1.0 - u));
    }
    if bwd < fwd {
        (bwd / k as f64, true)
    } else {
        (fwd / k as f64, false)
    }
}

fn check_compatible(a: &CrackParams, b: &CrackParams) -> Result<(), CrackError> {
    let mism = |what, x: String, y: String| Err(CrackError::Mismatch { what, a: x, b: y });
    if (a.width, a.height) != (b.width, b.height) {
        return mism("size", format!("{}x{}", a.width, a.height), format!("{}x{}", b.width, b.height));
    }
    if a.tileable != b.tileable {
        return mism("tileable", a.tileable.to_string(), b.tileable.to_string());
    }
    if a.scales.len() != b.scales.len() {
        return mism("scale count", a.scales.len().to_string(), b.scales.len().to_string());
    }
    Ok(())
}

/// Matches the sites of `a` and `b` scale by scale (Hungarian algorithm on
/// the `d_lambda` costs).
pub fn match_sites(a: &CrackPattern, b: &CrackPattern, p: &MorphParams) -> Result<Correspondence, CrackError> {
    check_compatible(&a.params, &b.params)?;
    if !(0.0..=1.0).contains(&p.lambda) {
        return Err(CrackError::Param { name: "lambda".into(), value: p.lambda, range: "[0, 1]" });
    }
    if !(2..=64).contains(&p.shape_samples) {
        return Err(CrackError::Param { name: "shape_samples".into(), value: p.shape_samples as f64, range: "2..=64" });
    }
    let dom = Domain { w: a.params.width, h: a.params.height, periodic: a.params.tileable };
    let mut scales = Vec::new();
    for k in 0..a.params.scales.len() {
        let ia: Vec<usize> = (0..a.sites.len()).filter(|&i| a.sites[i].scale == k).collect();
        let ib: Vec<usize> = (0..b.sites.len()).filter(|&i| b.sites[i].scale == k).collect();
        let (n, m) = (ia.len(), ib.len());
        if (n as u64) * (m as u64) > super::hungarian::MAX_ENTRIES as u64 {
            return Err(CrackError::Budget {
                what: "site pairs of one scale to match",
                requested: n as u64 * m as u64,
                limit: super::hungarian::MAX_ENTRIES as u64,
                knob: "site counts",
            });
        }
        let mut cost = vec![0.0; n * m];
        let mut rev = vec![false; n * m];
        for (r, &i) in ia.iter().enumerate() {
            let ca = a.sites[i].cog();
            for (c, &j) in ib.iter().enumerate() {
                let (ds, backwards) = shape_distance(&a.sites[i], &b.sites[j], p.shape_samples);
                cost[r * m + c] = p.lambda * dom.dist(ca, b.sites[j].cog()) + (1.0 - p.lambda) * ds;
                rev[r * m + c] = backwards;
            }
        }
        let asg = solve_assignment(&cost, n, m)?;
        let mut pairs = Vec::new();
        let mut a_only = Vec::new();
        let mut taken = vec![false; m];
        for (r, c) in asg.row_to_col.iter().enumerate() {
            match c {
                Some(c) => {
                    pairs.push((ia[r], ib[*c], rev[r * m + c]));
                    taken[*c] = true;
                }
                None => a_only.push(ia[r]),
            }
        }
        let b_only = (0..m).filter(|&c| !taken[c]).map(|c| ib[c]).collect();
        scales.push(ScaleMatch { pairs, a_only, b_only, cost: asg.total });
    }
    Ok(Correspondence { scales })
}

fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + t * (b - a)
}

/// A site between `a` (t = 0) and `b` (t = 1).
fn blend(dom: &Domain, a: &Site, b: &Site, reversed: bool, t: f64) -> Site {
    let mut us: Vec<f64> = vertex_params(a);
    us.extend(vertex_params(b).into_iter().map(|u| if reversed { 1.0 - u } else { u }));
    us.push(0.0);
    us.push(1.0);
    us.sort_by(f64::total_cmp);
    us.dedup_by(|x, y| (*x - *y).abs() < 1e-12);
    let (ca, cb) = (a.cog(), b.cog());
    let d = dom.delta(cb, ca);
    let c = [ca[0] + t * d[0], ca[1] + t * d[1]];
    let points = us
        .iter()
        .map(|&u| {
            let pa = point_at(a, u);
            let pb = point_at(b, if reversed { 1.0 - u } else { u });
            let ra = [pa[0] - ca[0], pa[1] - ca[1]];
            let rb = [pb[0] - cb[0], pb[1] - cb[1]];
            [c[0] + lerp(ra[0], rb[0], t), c[1] + lerp(ra[1], rb[1], t)]
        })
        .collect();
    Site { scale: a.scale, points, presence: 1.0 }
}

/// The partner (second element) of the matched site whose centre is nearest
/// to `s` (ties: the first).
fn parent<'a>(dom: &Domain, s: &Site, matched: impl Iterator<Item = (&'a Site, usize)>) -> Option<usize> {
    let c = s.cog();
    let mut best: Option<(f64, usize)> = None;
    for (m, partner) in matched {
        let d = dom.dist(c, m.cog());
        if best.is_none_or(|b| d < b.0) {
            best = Some((d, partner));
        }
    }
    best.map(|b| b.1)
}

/// `s` at weight `w` on its way into `into`: `s` itself at `w = 1`, a copy
/// of `into`'s shape and place at `w = 0`.
fn merge_into(dom: &Domain, s: &Site, into: &Site, w: f64) -> Site {
    let (_, rev) = shape_distance(s, into, 9);
    blend(dom, s, into, rev, 1.0 - w)
}

fn blend_scale(a: &ScaleParams, b: &ScaleParams, t: f64, sites: usize) -> ScaleParams {
    ScaleParams {
        sites,
        randomness: lerp(a.randomness, b.randomness, t),
        noise_frequency: if t < 0.5 { a.noise_frequency } else { b.noise_frequency },
        octaves: if t < 0.5 { a.octaves } else { b.octaves },
        length: lerp(a.length, b.length, t),
        orientation_deg: lerp(a.orientation_deg, b.orientation_deg, t),
        regularity: lerp(a.regularity, b.regularity, t),
        segments: if t < 0.5 { a.segments } else { b.segments },
        amount: lerp(a.amount, b.amount, t),
        crack_width: lerp(a.crack_width, b.crack_width, t),
        depth_exponent: lerp(a.depth_exponent, b.depth_exponent, t),
        blur: lerp(a.blur, b.blur, t),
    }
}

/// The pattern at `t` in `[0, 1]` of the morph given by `corr`; `t = 0` is `a`
/// and `t = 1` is `b`, exactly. Render parameters (amount, width, blur, ...)
/// are interpolated linearly.
pub fn morph_with(
    a: &CrackPattern,
    b: &CrackPattern,
    corr: &Correspondence,
    t: f64,
) -> Result<CrackPattern, CrackError> {
    check_compatible(&a.params, &b.params)?;
    if !(0.0..=1.0).contains(&t) {
        return Err(CrackError::Param { name: "t".into(), value: t, range: "[0, 1]" });
    }
    if t == 0.0 {
        return Ok(a.clone());
    }
    if t == 1.0 {
        return Ok(b.clone());
    }
    let dom = Domain { w: a.params.width, h: a.params.height, periodic: a.params.tileable };
    let mut sites = Vec::new();
    let mut scales = Vec::new();
    for (k, m) in corr.scales.iter().enumerate() {
        let start = sites.len();
        for &(i, j, rev) in &m.pairs {
            sites.push(blend(&dom, &a.sites[i], &b.sites[j], rev, t));
        }
        // A leftover without any partner in its scale (one pattern has no
        // sites) keeps its shape and only changes its weight.
        for &i in &m.a_only {
            let s = &a.sites[i];
            let site = match parent(&dom, s, m.pairs.iter().map(|&(i, j, _)| (&a.sites[i], j))) {
                Some(j) => merge_into(&dom, s, &b.sites[j], 1.0 - t),
                None => s.clone(),
            };
            sites.push(Site { presence: s.presence * (1.0 - t), ..site });
        }
        for &j in &m.b_only {
            let s = &b.sites[j];
            let site = match parent(&dom, s, m.pairs.iter().map(|&(i, j, _)| (&b.sites[j], i))) {
                Some(i) => merge_into(&dom, s, &a.sites[i], t),
                None => s.clone(),
            };
            sites.push(Site { presence: s.presence * t, ..site });
        }
        scales.push(blend_scale(&a.params.scales[k], &b.params.scales[k], t, sites.len() - start));
    }
    let params = CrackParams {
        seed: if t < 0.5 { a.params.seed } else { b.params.seed },
        scales,
        max_sites: a.params.max_sites.max(b.params.max_sites).max(sites.len()),
        ..a.params.clone()
    };
    let height = render(&sites, &params)?;
    Ok(CrackPattern { params, sites, height })
}

/// Matches the sites and returns the pattern at `t`.
pub fn morph(a: &CrackPattern, b: &CrackPattern, t: f64, p: &MorphParams) -> Result<CrackPattern, CrackError> {
    let corr = match_sites(a, b, p)?;
    morph_with(a, b, &corr, t)
}

/// `frames >= 2` patterns at `t = k / (frames - 1)`, matching once.
pub fn morph_sequence(
    a: &CrackPattern,
    b: &CrackPattern,
    frames: usize,
    p: &MorphParams,
) -> Result<Vec<CrackPattern>, CrackError> {
    if !(2..=10_000).contains(&frames) {
        return Err(CrackError::Param { name: "frames".into(), value: frames as f64, range: "2..=10000" });
    }
    let corr = match_sites(a, b, p)?;
    (0..frames).map(|k| morph_with(a, b, &corr, k as f64 / (frames - 1) as f64)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::crack::generate;

    fn pattern(seed: u64, sites: usize, orientation: f64) -> CrackPattern {
        let p = CrackParams {
            width: 64,
            height: 64,
            seed,
            scales: vec![ScaleParams {
                sites,
                orientation_deg: orientation,
                crack_width: 1.2,
                ..ScaleParams::default()
            }],
            ..CrackParams::default()
        };
        generate(&p, None).unwrap()
    }

    fn rms(a: &crate::Image, b: &crate::Image) -> f64 {
        let s: f64 = a.data().iter().zip(b.data()).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
        (s / a.data().len() as f64).sqrt()
    }

    #[test]
    fn endpoints_are_exact_and_frames_near_them_are_close() {
        let a = pattern(1, 20, 0.0);
        let b = pattern(2, 26, 60.0);
        let mp = MorphParams::default();
        let corr = match_sites(&a, &b, &mp).unwrap();
        assert_eq!(corr.scales[0].pairs.len(), 20);
        assert_eq!(corr.scales[0].b_only.len(), 6);
        assert_eq!(morph_with(&a, &b, &corr, 0.0).unwrap(), a);
        assert_eq!(morph_with(&a, &b, &corr, 1.0).unwrap(), b);
        // Just inside the interval the field is already close to the endpoint.
        let total = rms(&a.height, &b.height);
        let near0 = rms(&morph_with(&a, &b, &corr, 1e-4).unwrap().height, &a.height);
        let near1 = rms(&morph_with(&a, &b, &corr, 1.0 - 1e-4).unwrap().height, &b.height);
        assert!(near0 < 0.02 * total && near1 < 0.02 * total, "{near0} {near1} vs {total}");
    }

    /// The largest RMS height change between consecutive frames.
    fn max_step(frames: &[crate::Image]) -> f64 {
        frames.windows(2).map(|w| rms(&w[0], &w[1])).fold(0.0, f64::max)
    }

    /// Heights of the `n`-step sequence.
    fn sequence(a: &CrackPattern, b: &CrackPattern, corr: &Correspondence, n: usize) -> Vec<crate::Image> {
        (0..=n).map(|k| morph_with(a, b, corr, k as f64 / n as f64).unwrap().height).collect()
    }

    #[test]
    fn per_step_change_shrinks_linearly_with_the_step() {
        // Matched sites only, six sites splitting off (20 -> 26) and six
        // merging (26 -> 20): the largest RMS change between consecutive
        // frames halves with the step (a jump of whole crack depths where
        // cells change owner would make it shrink like 1 / sqrt(N) only).
        let cases = [(pattern(1, 20, 0.0), pattern(2, 20, 60.0)), (pattern(1, 20, 0.0), pattern(2, 26, 60.0))];
        let cases = cases.into_iter().chain([(pattern(2, 26, 60.0), pattern(1, 20, 0.0))]);
        for (a, b) in cases {
            let corr = match_sites(&a, &b, &MorphParams::default()).unwrap();
            let total = rms(&a.height, &b.height);
            let steps: Vec<f64> = [8, 16, 32].iter().map(|&n| max_step(&sequence(&a, &b, &corr, n))).collect();
            let label = format!("{} -> {} sites: steps {steps:?}, endpoints {total}", a.sites.len(), b.sites.len());
            assert!(steps[1] <= 0.6 * steps[0] && steps[2] <= 0.6 * steps[1], "{label}");
            assert!(steps[2] <= 4.0 * total / 32.0, "{label}");
            let seq = sequence(&a, &b, &corr, 8);
            assert!(seq[0] == a.height && seq[8] == b.height);
        }
    }

    #[test]
    fn matching_is_optimal_against_swaps_and_prefers_near_sites() {
        let a = pattern(3, 12, 0.0);
        // B = A shifted by 1.5 texels (and reordered): each site matches its own copy.
        let mut b = a.clone();
        b.sites.reverse();
        for s in &mut b.sites {
            for p in &mut s.points {
                p[0] += 1.5;
            }
        }
        let corr = match_sites(&a, &b, &MorphParams { lambda: 1.0, ..Default::default() }).unwrap();
        let n = a.sites.len();
        for &(i, j, _) in &corr.scales[0].pairs {
            assert_eq!(j, n - 1 - i);
        }
        assert!((corr.scales[0].cost - 1.5 * n as f64).abs() < 1e-9);
    }

    #[test]
    fn empty_and_mismatched_patterns() {
        let a = pattern(4, 0, 0.0);
        let b = pattern(5, 8, 0.0);
        let seq = morph_sequence(&a, &b, 5, &MorphParams::default()).unwrap();
        assert_eq!(seq.len(), 5);
        assert!(seq[0].height.data().iter().all(|&v| v == 0.0));
        assert_eq!(seq[4], b);
        let mut c = pattern(6, 8, 0.0);
        c.params.width = 32;
        assert!(matches!(match_sites(&a, &c, &MorphParams::default()), Err(CrackError::Mismatch { .. })));
        assert!(matches!(morph(&a, &b, 1.5, &MorphParams::default()), Err(CrackError::Param { .. })));
    }

    #[test]
    fn coincident_and_zero_length_sites_huge_counts_and_thread_independence() {
        // Coincident sites and zero-length polylines match, merge and render finitely.
        let mut a = pattern(8, 6, 0.0);
        a.sites.push(a.sites[0].clone());
        a.sites.push(Site::new(0, vec![[20.0, 20.0], [20.0, 20.0]]));
        a.height = render(&a.sites, &a.params).unwrap();
        let b = pattern(9, 4, 0.0);
        let corr = match_sites(&a, &b, &MorphParams::default()).unwrap();
        assert_eq!((corr.scales[0].pairs.len(), corr.scales[0].a_only.len()), (4, 4));
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| morph_with(&a, &b, &corr, 0.4).unwrap())
        };
        let (one, two) = (run(1), run(2));
        assert!(one.height.find_non_finite().is_none());
        assert_eq!(one, two, "merging frames do not depend on the thread count");
        // Too many site pairs to match: a budget error before any cost is computed.
        let many = |n: usize| CrackPattern {
            sites: (0..n).map(|i| Site::new(0, vec![[(i % 64) as f64, (i / 64 % 64) as f64]])).collect(),
            ..pattern(1, 0, 0.0)
        };
        let err = match_sites(&many(6000), &many(6000), &MorphParams::default());
        assert!(matches!(err, Err(CrackError::Budget { .. })), "{err:?}");
    }

    #[test]
    fn blending_keeps_shapes_exact_at_the_ends() {
        let dom = Domain { w: 100, h: 100, periodic: true };
        let a = Site::new(0, vec![[10.0, 10.0], [14.0, 10.0], [14.0, 13.0]]);
        let b = Site::new(0, vec![[95.0, 50.0], [99.0, 52.0]]);
        let (_, rev) = shape_distance(&a, &b, 9);
        let s0 = blend(&dom, &a, &b, rev, 0.0);
        for p in &a.points {
            assert!(s0.points.iter().any(|q| super::super::dist(*p, *q) < 1e-9));
        }
        // Midway the centre moves the short way round the torus.
        let sm = blend(&dom, &a, &b, rev, 0.5);
        let (ca, cb, cm) = (a.cog(), b.cog(), sm.cog());
        let want_x = ca[0] + 0.5 * dom.delta(cb, ca)[0];
        assert!((cm[0] - want_x).abs() < 1.0, "{} vs {want_x}", cm[0]);
        assert!(want_x < 10.0);
    }
}
