//! Procedural leather crack patterns (dissertation section 9.2): a fast model
//! of leather meso-geometry that can be generated from a few parameters,
//! morphed between two instances and fitted to a measured height map.
//!
//! A pattern is a set of polyline *sites* per scale, distributed after a 2D
//! density (Perlin turbulence by default, §9.2.1). Its cracks are the borders
//! of the generalized Voronoi diagram of the sites, computed on the texel grid
//! by an exact Euclidean distance transform with labels ([`edt`]); each crack
//! gets a depth from the distance between the centres of the two sites it
//! separates and a depth-dependent Gaussian profile (§9.2.2). Scales are
//! blurred independently and summed with user factors. Morphing matches sites
//! with the Hungarian algorithm ([`hungarian`], §9.2.3); fitting segments a
//! height map by watershed and takes each cell's medial axis ([`fit`], §9.2.4).
//!
//! Coordinates are in texels: texel `(i, j)` covers `[i, i+1) x [j, j+1)`,
//! its centre is `(i + 0.5, j + 0.5)`, row 0 at the top. Heights are `<= 0`:
//! plateaus are 0, cracks negative.

pub mod distribute;
pub mod edt;
pub mod fit;
pub mod hungarian;
pub mod morph;
pub mod noise;
pub mod render;

pub use distribute::distribute_sites;
pub use fit::{fit, watershed, CrackFit, FitParams};
pub use hungarian::{solve_assignment, Assignment};
pub use morph::{match_sites, morph, morph_sequence, morph_with, Correspondence, MorphParams, ScaleMatch};
pub use render::{render, render_timed, RenderTimings};

use crate::Image;
use meso_engine::codec::{Reader, Writer};
use meso_engine::{CodecError, Data, Value};
use serde::{Deserialize, Serialize};
use std::any::Any;
use std::sync::Arc;

/// Errors of the crack module; variants carry the offending numbers.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CrackError {
    #[error("parameter `{name}` = {value} is outside {range}")]
    Param { name: String, value: f64, range: &'static str },
    #[error("{what}: {requested} exceeds the budget of {limit} (raise `{knob}` if this is intended)")]
    Budget { what: &'static str, requested: u64, limit: u64, knob: &'static str },
    #[error("density image is zero everywhere: no site can be placed")]
    ZeroDensity,
    #[error("density image has a bad sample {value} at ({x}, {y}): must be finite and >= 0")]
    BadDensity { x: usize, y: usize, value: f32 },
    #[error("density too sparse: only {accepted} of {wanted} candidates accepted after {tries} tries")]
    SparseDensity { accepted: usize, wanted: usize, tries: u64 },
    #[error("non-finite {what} at index {index}")]
    NonFinite { what: &'static str, index: usize },
    #[error("patterns differ in {what}: {a} vs {b}")]
    Mismatch { what: &'static str, a: String, b: String },
    #[error("cannot parse sites: {0}")]
    Parse(String),
    #[error("height map is {got}, expected {expected}")]
    BadImage { expected: &'static str, got: String },
}

/// One scale of a crack pattern. Defaults give a medium leather grain on a
/// 256 x 256 tile.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScaleParams {
    /// Number of sites of this scale. Default 150; `0..=max_sites`.
    pub sites: usize,
    /// Weight of the turbulence in the density, `density = 1 - r + r * turbulence`:
    /// 0 gives an even distribution, 1 the most "spotty" one (§9.2.1). Default 0.5; `[0, 1]`.
    pub randomness: f64,
    /// Lattice cells of the Perlin turbulence across the tile (an integer, so the
    /// density tiles). Default 4; `1..=256`.
    pub noise_frequency: u32,
    /// Octaves of the turbulence. Default 4; `1..=10`.
    pub octaves: u32,
    /// Mean polyline length in units of the mean site spacing `sqrt(area / sites)`;
    /// 0 gives point sites (classic Worley cells). Default 0.6; `[0, 4]`.
    pub length: f64,
    /// Preferred polyline orientation, degrees counter-clockwise from +x. Default 0; any finite value.
    pub orientation_deg: f64,
    /// 1: straight polylines all along `orientation_deg` with equal lengths;
    /// 0: random directions, lengths and bends. Default 0.5; `[0, 1]`.
    pub regularity: f64,
    /// Segments per polyline. Default 3; `1..=32`.
    pub segments: usize,
    /// Factor of this scale in the sum of scales. Default 1; any finite value.
    pub amount: f64,
    /// Gaussian crack profile sigma, texels, for a crack of relative depth 1
    /// (deeper cracks are wider: `sigma = crack_width * (0.5 + 0.5 * rel)`). Default 1.5; `[0.05, 64]`.
    pub crack_width: f64,
    /// Crack depth is `rel ^ depth_exponent` where `rel` is the distance of the two
    /// site centres over the mean spacing, clamped to 3. Default 1; `[0, 8]`.
    pub depth_exponent: f64,
    /// Sigma of the Gaussian filter applied to this scale, texels; 0 = none. Default 0; `[0, 64]`.
    pub blur: f64,
}

impl Default for ScaleParams {
    fn default() -> Self {
        Self {
            sites: 150,
            randomness: 0.5,
            noise_frequency: 4,
            octaves: 4,
            length: 0.6,
            orientation_deg: 0.0,
            regularity: 0.5,
            segments: 3,
            amount: 1.0,
            crack_width: 1.5,
            depth_exponent: 1.0,
            blur: 0.0,
        }
    }
}

/// Parameters of a crack pattern (RON: `CrackParams(width: 256, height: 256, seed: 1, scales: [(sites: 150)])`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CrackParams {
    /// Texels across. Default 256; `1..`.
    pub width: usize,
    /// Texels down. Default 256; `1..`.
    pub height: usize,
    /// Seed of every random choice. Default 1.
    pub seed: u64,
    /// Periodic distances and density, so the height field tiles. Default true.
    pub tileable: bool,
    /// The scales, combined by summing `amount * blur(scale)`. Default: one coarse
    /// scale (150 sites) and one fine scale (600 sites, amount 0.35).
    pub scales: Vec<ScaleParams>,
    /// Budget on the total number of sites. Default 200 000.
    pub max_sites: usize,
    /// Budget on `width * height`. Default 2^24.
    pub max_texels: usize,
}

impl Default for CrackParams {
    fn default() -> Self {
        Self {
            width: 256,
            height: 256,
            seed: 1,
            tileable: true,
            scales: vec![
                ScaleParams::default(),
                ScaleParams { sites: 600, amount: 0.35, crack_width: 0.8, ..ScaleParams::default() },
            ],
            max_sites: 200_000,
            max_texels: 1 << 24,
        }
    }
}

fn check(name: impl Into<String>, value: f64, ok: bool, range: &'static str) -> Result<(), CrackError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(CrackError::Param { name: name.into(), value, range })
    }
}

impl CrackParams {
    /// Checks every range and the budgets; `generate`, `render`, `morph` and `fit` call it.
    pub fn validate(&self) -> Result<(), CrackError> {
        check("width", self.width as f64, self.width >= 1, "1..")?;
        check("height", self.height as f64, self.height >= 1, "1..")?;
        // saturating: a recipe may give any usize, and the product must not wrap past the budget
        let texels = (self.width as u64).saturating_mul(self.height as u64);
        if texels > self.max_texels as u64 {
            return Err(CrackError::Budget {
                what: "texels (width * height)",
                requested: texels,
                limit: self.max_texels as u64,
                knob: "max_texels",
            });
        }
        let total: u64 = self.scales.iter().fold(0u64, |a, s| a.saturating_add(s.sites as u64));
        if total > self.max_sites as u64 {
            return Err(CrackError::Budget {
                what: "sites",
                requested: total,
                limit: self.max_sites as u64,
                knob: "max_sites",
            });
        }
        for (i, s) in self.scales.iter().enumerate() {
            let n = |f: &str| format!("scales[{i}].{f}");
            if s.sites as u64 > texels {
                return Err(CrackError::Budget {
                    what: "sites of one scale (at most one per texel)",
                    requested: s.sites as u64,
                    limit: texels,
                    knob: "width/height",
                });
            }
            check(n("randomness"), s.randomness, (0.0..=1.0).contains(&s.randomness), "[0, 1]")?;
            let nf = s.noise_frequency as f64;
            check(n("noise_frequency"), nf, (1..=256).contains(&s.noise_frequency), "1..=256")?;
            check(n("octaves"), s.octaves as f64, (1..=10).contains(&s.octaves), "1..=10")?;
            check(n("length"), s.length, (0.0..=4.0).contains(&s.length), "[0, 4]")?;
            check(n("orientation_deg"), s.orientation_deg, true, "finite")?;
            check(n("regularity"), s.regularity, (0.0..=1.0).contains(&s.regularity), "[0, 1]")?;
            check(n("segments"), s.segments as f64, (1..=32).contains(&s.segments), "1..=32")?;
            check(n("amount"), s.amount, true, "finite")?;
            check(n("crack_width"), s.crack_width, (0.05..=64.0).contains(&s.crack_width), "[0.05, 64]")?;
            check(n("depth_exponent"), s.depth_exponent, (0.0..=8.0).contains(&s.depth_exponent), "[0, 8]")?;
            check(n("blur"), s.blur, (0.0..=64.0).contains(&s.blur), "[0, 64]")?;
        }
        Ok(())
    }
}

/// A Voronoi site: a polyline (one point = a point site; coincident points =
/// a zero-length polyline) of one scale. `presence` is its weight in the
/// mean site spacing, so in the depth of every crack: `< 1` for a site that
/// splits off or merges into another during a morph (see [`morph`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Site {
    /// Index into `CrackParams::scales`.
    pub scale: usize,
    /// Vertices in texel coordinates; never empty.
    pub points: Vec<[f64; 2]>,
    /// Weight in the mean spacing, in `[0, 1]`; 1 for every generated or fitted site.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub presence: f64,
}

fn one() -> f64 {
    1.0
}
fn is_one(x: &f64) -> bool {
    *x == 1.0
}

impl Site {
    pub fn new(scale: usize, points: Vec<[f64; 2]>) -> Self {
        assert!(!points.is_empty(), "a site has at least one point");
        Self { scale, points, presence: 1.0 }
    }

    /// Total polyline length.
    pub fn length(&self) -> f64 {
        self.points.windows(2).map(|w| dist(w[0], w[1])).sum()
    }

    /// Centre of gravity: the arc-length weighted centroid of the polyline, or
    /// the mean of the vertices if its length is zero.
    pub fn cog(&self) -> [f64; 2] {
        let mut acc = [0.0, 0.0];
        let mut len = 0.0;
        for w in self.points.windows(2) {
            let l = dist(w[0], w[1]);
            acc[0] += l * 0.5 * (w[0][0] + w[1][0]);
            acc[1] += l * 0.5 * (w[0][1] + w[1][1]);
            len += l;
        }
        if len > 1e-12 {
            [acc[0] / len, acc[1] / len]
        } else {
            let n = self.points.len() as f64;
            let s = self.points.iter().fold([0.0, 0.0], |a, p| [a[0] + p[0], a[1] + p[1]]);
            [s[0] / n, s[1] / n]
        }
    }
}

pub(crate) fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// A crack pattern: its parameters, its sites and the height field they give.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CrackPattern {
    pub params: CrackParams,
    pub sites: Vec<Site>,
    /// One channel named "height", `params.width x params.height`, values `<= 0`
    /// unless a scale has a negative `amount`.
    pub height: Image,
}

/// Distributes sites after the parameters (Perlin turbulence density, or
/// `density` if given: any size, sampled bilinearly) and renders them.
pub fn generate(params: &CrackParams, density: Option<&Image>) -> Result<CrackPattern, CrackError> {
    let sites = distribute_sites(params, density)?;
    let height = render(&sites, params)?;
    Ok(CrackPattern { params: params.clone(), sites, height })
}

/// The sites as RON (the spelling of `Vec<Site>`: `[(scale: 0, points: [(1.0, 2.0), ...])]`);
/// coordinates survive to within an ulp or two (the cache encoding is bit-exact).
pub fn sites_to_ron(sites: &[Site]) -> String {
    ron::ser::to_string_pretty(sites, ron::ser::PrettyConfig::default()).expect("sites serialize")
}

/// The sites as JSON (`[{"scale":0,"points":[[1.0,2.0],...]}]`); as for RON,
/// coordinates survive parsing to within an ulp or two.
pub fn sites_to_json(sites: &[Site]) -> String {
    serde_json::to_string(sites).expect("sites serialize")
}

/// Parses sites written by [`sites_to_ron`], checking every coordinate is finite.
pub fn sites_from_ron(text: &str) -> Result<Vec<Site>, CrackError> {
    let sites: Vec<Site> = ron::from_str(text).map_err(|e| CrackError::Parse(e.to_string()))?;
    check_sites(&sites, usize::MAX)?;
    Ok(sites)
}

/// Checks sites: non-empty polylines, finite coordinates, presence in [0, 1], scale in range.
pub(crate) fn check_sites(sites: &[Site], scales: usize) -> Result<(), CrackError> {
    for (i, s) in sites.iter().enumerate() {
        if s.points.is_empty() {
            return Err(CrackError::Param {
                name: format!("sites[{i}].points"),
                value: 0.0,
                range: "at least one point",
            });
        }
        if s.points.iter().any(|p| !p[0].is_finite() || !p[1].is_finite()) {
            return Err(CrackError::NonFinite { what: "site coordinate", index: i });
        }
        check(format!("sites[{i}].presence"), s.presence, (0.0..=1.0).contains(&s.presence), "[0, 1]")?;
        if s.scale >= scales {
            return Err(CrackError::Param {
                name: format!("sites[{i}].scale"),
                value: s.scale as f64,
                range: "< scales.len()",
            });
        }
    }
    Ok(())
}

/// An RGB preview: the height mapped to gray (0 = white plateau, the deepest
/// crack black) with the sites drawn over it, red for scale 0, blue otherwise.
pub fn preview(p: &CrackPattern) -> Image {
    let (w, h) = (p.height.width(), p.height.height());
    let (lo, hi) = p.height.range();
    let span = if hi > lo { hi - lo } else { 1.0 };
    let mut data = Vec::with_capacity(w * h * 3);
    for &v in p.height.data() {
        let g = (v - lo) / span;
        data.extend_from_slice(&[g, g, g]);
    }
    let mut img = Image::from_data(w, h, 3, data);
    for s in &p.sites {
        let col = if s.scale == 0 { [1.0, 0.1, 0.1] } else { [0.1, 0.3, 1.0] };
        let mut plot = |x: f64, y: f64| {
            let (xi, yi) = (x.floor() as i64, y.floor() as i64);
            let (xi, yi) = (xi.rem_euclid(w as i64) as usize, yi.rem_euclid(h as i64) as usize);
            for (c, v) in col.iter().enumerate() {
                img.set(xi, yi, c, *v);
            }
        };
        plot(s.points[0][0], s.points[0][1]);
        for seg in s.points.windows(2) {
            let n = (dist(seg[0], seg[1]) * 2.0).ceil().max(1.0) as usize;
            for k in 0..=n {
                let t = k as f64 / n as f64;
                plot(seg[0][0] + t * (seg[1][0] - seg[0][0]), seg[0][1] + t * (seg[1][1] - seg[0][1]));
            }
        }
    }
    img
}

fn put_params(w: &mut Writer, p: &CrackParams) {
    for v in [p.width as u64, p.height as u64, p.seed, p.tileable as u64, p.max_sites as u64, p.max_texels as u64] {
        w.u64(v);
    }
    w.u64(p.scales.len() as u64);
    for s in &p.scales {
        for v in [s.sites as u64, s.noise_frequency as u64, s.octaves as u64, s.segments as u64] {
            w.u64(v);
        }
        for v in
            [s.randomness, s.length, s.orientation_deg, s.regularity, s.amount, s.crack_width, s.depth_exponent, s.blur]
        {
            w.f64(v);
        }
    }
}

fn get_params(r: &mut Reader) -> Result<CrackParams, CodecError> {
    let mut p = CrackParams {
        width: r.u64()? as usize,
        height: r.u64()? as usize,
        seed: r.u64()?,
        tileable: r.u64()? != 0,
        max_sites: r.u64()? as usize,
        max_texels: r.u64()? as usize,
        scales: Vec::new(),
    };
    let n = r.len(96)?;
    for _ in 0..n {
        let (sites, noise_frequency, octaves, segments) =
            (r.u64()? as usize, r.u64()? as u32, r.u64()? as u32, r.u64()? as usize);
        p.scales.push(ScaleParams {
            sites,
            noise_frequency,
            octaves,
            segments,
            randomness: r.f64()?,
            length: r.f64()?,
            orientation_deg: r.f64()?,
            regularity: r.f64()?,
            amount: r.f64()?,
            crack_width: r.f64()?,
            depth_exponent: r.f64()?,
            blur: r.f64()?,
        });
    }
    Ok(p)
}

impl Data for CrackPattern {
    fn type_name(&self) -> &'static str {
        "CrackPattern"
    }
    /// Params and sites as raw integers and f64 bits, the height field as
    /// the `Image` encoding.
    fn encode(&self, out: &mut Vec<u8>) {
        let mut img = Vec::new();
        self.height.encode(&mut img);
        let mut w = Writer::new(out);
        put_params(&mut w, &self.params);
        w.u64(self.sites.len() as u64);
        for s in &self.sites {
            w.u64(s.scale as u64);
            w.f64(s.presence);
            w.u64(s.points.len() as u64);
            for p in &s.points {
                w.f64(p[0]);
                w.f64(p[1]);
            }
        }
        w.bytes(&img);
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

impl CrackPattern {
    /// Decoder registered with the engine for the disk cache.
    pub fn decode_value(bytes: &[u8]) -> Result<Value, CodecError> {
        const T: &str = "CrackPattern";
        let mut r = Reader::new(bytes, T);
        let params = get_params(&mut r)?;
        let n = r.len(24)?;
        let mut sites = Vec::with_capacity(n);
        for _ in 0..n {
            let scale = r.u64()? as usize;
            let presence = r.f64()?;
            let k = r.len(16)?;
            let mut points = Vec::with_capacity(k);
            for _ in 0..k {
                points.push([r.f64()?, r.f64()?]);
            }
            sites.push(Site { scale, points, presence });
        }
        let img = Image::decode_value(r.bytes()?)?;
        r.finish()?;
        check_sites(&sites, params.scales.len()).map_err(|e| CodecError::new(T, e.to_string()))?;
        let height = img.as_any().downcast_ref::<Image>().expect("Image decoder gives an Image").clone();
        if (height.width(), height.height(), height.channels()) != (params.width, params.height, 1) {
            return Err(CodecError::new(T, "height field size does not match the params"));
        }
        Ok(Arc::new(CrackPattern { params, sites, height }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> CrackParams {
        CrackParams {
            width: 96,
            height: 80,
            seed: 7,
            scales: vec![
                ScaleParams { sites: 40, ..ScaleParams::default() },
                ScaleParams { sites: 120, amount: 0.4, crack_width: 0.7, blur: 0.8, ..ScaleParams::default() },
            ],
            ..CrackParams::default()
        }
    }

    fn bytes(p: &CrackPattern) -> Vec<u8> {
        let mut b = Vec::new();
        p.encode(&mut b);
        b
    }

    #[test]
    fn same_seed_gives_the_same_bytes_on_one_and_two_threads() {
        let params = small();
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| generate(&params, None).unwrap())
        };
        let a = bytes(&run(1));
        let b = bytes(&run(2));
        assert_eq!(blake3::hash(&a), blake3::hash(&b));
        let other = generate(&CrackParams { seed: 8, ..params.clone() }, None).unwrap();
        assert_ne!(bytes(&other), a, "the seed must matter");
    }

    #[test]
    fn pattern_survives_the_cache_encoding_and_sites_survive_ron_and_json() {
        let mut p = generate(&small(), None).unwrap();
        p.sites[0].presence = 0.25;
        let b = bytes(&p);
        let back = CrackPattern::decode_value(&b).unwrap();
        assert_eq!(back.as_any().downcast_ref::<CrackPattern>().unwrap(), &p);
        assert!(CrackPattern::decode_value(&b[..b.len() - 3]).is_err());

        // Text keeps every coordinate to within an ulp or two (the float
        // parsers of ron and serde_json are not correctly rounded).
        let ron_back = sites_from_ron(&sites_to_ron(&p.sites)).unwrap();
        let json_back: Vec<Site> = serde_json::from_str(&sites_to_json(&p.sites)).unwrap();
        assert_eq!(ron_back.len(), p.sites.len());
        assert_eq!(json_back.len(), p.sites.len());
        for (a, b) in ron_back.iter().chain(&json_back).zip(p.sites.iter().chain(&p.sites)) {
            assert_eq!((a.scale, a.presence, a.points.len()), (b.scale, b.presence, b.points.len()));
            for (x, y) in a.points.iter().zip(&b.points) {
                assert!((x[0] - y[0]).abs() <= 4.0 * f64::EPSILON * y[0].abs().max(1.0));
                assert!((x[1] - y[1]).abs() <= 4.0 * f64::EPSILON * y[1].abs().max(1.0));
            }
        }
        let params_back: CrackParams = ron::from_str(&ron::to_string(&p.params).unwrap()).unwrap();
        assert_eq!(params_back.scales.len(), p.params.scales.len());
        let short: CrackParams = ron::from_str("(width: 32, height: 16, scales: [(sites: 5)])").unwrap();
        assert_eq!(short.scales[0].segments, 3);
        assert!(ron::from_str::<CrackParams>("(widht: 3)").is_err(), "unknown fields are refused");
    }

    #[test]
    fn huge_counts_are_a_budget_error_not_hours_of_work() {
        let p = CrackParams { scales: vec![ScaleParams { sites: 10_000_000, ..Default::default() }], ..small() };
        assert!(matches!(generate(&p, None), Err(CrackError::Budget { knob: "max_sites", .. })));
        let p = CrackParams { width: 100_000, height: 100_000, ..small() };
        assert!(matches!(generate(&p, None), Err(CrackError::Budget { knob: "max_texels", .. })));
        let p = CrackParams { scales: vec![ScaleParams { sites: 8000, ..Default::default() }], ..small() };
        assert!(matches!(generate(&p, None), Err(CrackError::Budget { .. })), "more sites than texels");
        let p = CrackParams { scales: vec![ScaleParams { regularity: 2.0, ..Default::default() }], ..small() };
        assert!(matches!(generate(&p, None), Err(CrackError::Param { .. })));
    }

    #[test]
    fn all_zero_density_is_an_error() {
        let d = Image::zeros(8, 8, 1);
        assert_eq!(generate(&small(), Some(&d)), Err(CrackError::ZeroDensity));
        let mut d = Image::zeros(8, 8, 1);
        d.set(3, 2, 0, f32::NAN);
        assert!(matches!(generate(&small(), Some(&d)), Err(CrackError::BadDensity { x: 3, y: 2, .. })));
    }

    #[test]
    fn preview_marks_sites_and_maps_plateaus_to_white() {
        let p = generate(&small(), None).unwrap();
        let img = preview(&p);
        assert_eq!((img.width(), img.height(), img.channels()), (96, 80, 3));
        for s in &p.sites {
            let c = s.points[0];
            let px = img.pixel(c[0].floor().rem_euclid(96.0) as usize, c[1].floor().rem_euclid(80.0) as usize);
            assert!(!(px[0] == px[1] && px[1] == px[2]), "site pixels are coloured, not gray");
        }
        // Without sites the preview is the height mapped linearly to gray.
        let (lo, hi) = p.height.range();
        assert!(lo < hi && hi <= 0.0);
        let bare = preview(&CrackPattern { sites: vec![], ..p.clone() });
        for (i, &v) in p.height.data().iter().enumerate() {
            let g = (v - lo) / (hi - lo);
            assert_eq!(bare.pixel(i % 96, i / 96), &[g, g, g]);
        }
    }
}
