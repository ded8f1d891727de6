//! Data-driven local coordinate systems (dissertation ch. 5): per texel, the
//! rotation (normal and tangent) that best aligns its 4D reflectance
//! function with a common reference, found without any reflectance model.
//!
//! Pipeline ([`align_btf`]): every texel's `V x L` matrix (mean over
//! channels) is factorized into `K` view x light products and projected onto
//! SH ([`factor`], eq. 5.13); each texel is correlated with the reference on
//! a `(2L+1)^3` rotation grid by the SO(3) FFT ([`correlate`], eqs.
//! 5.10-5.11); the grid maximum is refined by a damped Newton /
//! Levenberg-Marquardt ascent ([`refine`]); the reference is re-estimated as
//! the mean of the aligned functions until the total correlation stops
//! growing (Algorithm 1). Non-uniform materials are first clustered by
//! k-means under the orientation-invariant distance of eq. 5.14. The frames
//! ([`Frames`]) then reparameterize the BTF ([`reparam`]).
//!
//! Frames are rotations `R_x` with `b_x(w_v, w_l) ~ a(R_x^T w_v, R_x^T w_l)`:
//! the columns of `R_x` are the texel's tangent, bitangent and normal in the
//! BTF's frame. Frames are defined up to one global rotation per cluster;
//! with `center` the weighted mean frame of each cluster is the identity.

pub mod correlate;
pub mod decode_fit;
pub mod factor;
pub mod frames;
pub mod polish;
pub mod refine;
pub mod reparam;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod truth_tests;
pub mod window;

pub use correlate::{ShFactors, So3Grid};
pub use frames::Frames;
pub use reparam::{
    add_base, local_sampling, original_sampling, reparameterize, reparameterize_within, restore, REPARAM_LAMBDA,
};
pub use window::{SampleWindow, SampledFactors};

use crate::rng::Rng;
use crate::sh::wigner::{exp_so3, mat_mul, mat_vec, real_wigner, rot_z, transpose, Mat3, IDENTITY};
use crate::sh::{sh_len, Hemisphere, Projector};
use crate::Btf;
use correlate::{argmax_grid, grid_candidates, GridWorkspace, PreparedFactors};
use factor::TexelProjector;
use rayon::prelude::*;
use refine::{refine_rotation, refine_rotation_windowed, RefineReference};
use serde::{Deserialize, Serialize};

/// Parameters of the `Align` node (RON field names as below).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AlignParams {
    /// SH band limit `L` (1..=16). The grid has `(2L+1)^3` rotations. Default: 8.
    pub band: usize,
    /// Number `K` of view x light products per reflectance function (eq.
    /// 5.13), 1..=8. Default: 4.
    pub rank: usize,
    /// Maximum iterations of Algorithm 1 (>= 1). Default: 4.
    pub iterations: usize,
    /// Stop when the total correlation grows by less than this fraction
    /// (0..1). Default: 1e-3.
    pub tolerance: f64,
    /// Levenberg-Marquardt iterations after the grid search (0 = grid only;
    /// the final polishing pass still runs). Default: 3 (it converges in 3 on the
    /// truth tests; the polishing then works on the samples).
    pub refine_iterations: usize,
    /// Number of separate grid maxima refined; the best refined one wins
    /// (1..=8). Default: 1 (more did not help on the synthetic tests: there the wrong
    /// frames have a higher correlation than the true ones).
    pub candidates: usize,
    /// Largest tilt of the normal searched on the grid, degrees (1..=180). Default: 90.
    pub max_tilt_deg: f64,
    /// Number of k-means clusters of the material (eq. 5.14; 1 = uniform). Default: 1.
    pub clusters: usize,
    /// k-means iterations when `clusters > 1`. Default: 4.
    pub cluster_iterations: usize,
    /// Seed of the random reference / cluster choices. Default: 0.
    pub seed: u64,
    /// How reflectance continues below the horizon in the SH projection. Default: zero.
    pub hemisphere: Hemisphere,
    /// Remove each cluster's mean rotation so frames are relative to the
    /// mean surface frame. Default: true.
    pub center: bool,
    /// Refine on the window-normalised correlation and re-estimate the
    /// reference with window-normalised means ([`window`]) instead of the
    /// plain correlation. Default: false (see the module docs of [`window`]
    /// for the measured effect).
    pub window_normalized: bool,
    /// Iterations of the sample-domain polishing ([`polish`]), one final pass
    /// after Algorithm 1 (0 = off). Default: 12.
    pub polish_iterations: usize,
    /// Polar angle of the reference's trusted cap in the polishing, degrees
    /// (1..=90): only samples whose direction in the reference frame is
    /// within it are compared. Default: 60.
    pub polish_cap_deg: f64,
}

impl Default for AlignParams {
    fn default() -> Self {
        Self {
            band: 8,
            rank: 4,
            iterations: 4,
            tolerance: 1e-3,
            refine_iterations: 3,
            candidates: 1,
            max_tilt_deg: 90.0,
            clusters: 1,
            cluster_iterations: 4,
            seed: 0,
            hemisphere: Hemisphere::Zero,
            center: true,
            window_normalized: false,
            polish_iterations: 12,
            polish_cap_deg: 60.0,
        }
    }
}

/// Errors of the alignment.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AlignError {
    #[error("parameter `{name}` = {value} is outside {range}")]
    Param { name: &'static str, value: f64, range: &'static str },
    #[error("BTF sample is not finite ({value}) at channel {channel}, texel {texel}, view {view}, light {light}")]
    NonFinite { channel: usize, texel: usize, view: usize, light: usize, value: f32 },
    #[error("frames are {frames_w}x{frames_h}, the BTF is {btf_w}x{btf_h}")]
    FrameShape { frames_w: usize, frames_h: usize, btf_w: usize, btf_h: usize },
    #[error("frame of texel {texel} is not a finite rotation")]
    BadFrame { texel: usize },
    #[error("{clusters} clusters requested for {texels} texels")]
    TooManyClusters { clusters: usize, texels: usize },
    #[error("the aligned BTF: {0}")]
    Btf(#[from] crate::BtfError),
    #[error(
        "a sampling of {got} directions is not the local sampling of an aligned BTF (its directions and one more ring)"
    )]
    LocalSampling { got: usize },
    #[error("the base is {base}, not in the measured directions of the restored BTF ({restored})")]
    BaseShape { base: String, restored: String },
}

impl AlignParams {
    /// Checks every field against its documented range.
    pub fn validate(&self) -> Result<(), AlignError> {
        let bad = |name, value: f64, range| Err(AlignError::Param { name, value, range });
        if !(1..=16).contains(&self.band) {
            return bad("band", self.band as f64, "1..=16");
        }
        if !(1..=8).contains(&self.rank) {
            return bad("rank", self.rank as f64, "1..=8");
        }
        if self.iterations < 1 {
            return bad("iterations", self.iterations as f64, ">= 1");
        }
        if !(self.tolerance >= 0.0 && self.tolerance < 1.0) {
            return bad("tolerance", self.tolerance, "[0, 1)");
        }
        if !(self.max_tilt_deg >= 1.0 && self.max_tilt_deg <= 180.0) {
            return bad("max_tilt_deg", self.max_tilt_deg, "[1, 180]");
        }
        if !(1..=8).contains(&self.candidates) {
            return bad("candidates", self.candidates as f64, "1..=8");
        }
        if self.clusters < 1 {
            return bad("clusters", self.clusters as f64, ">= 1");
        }
        if !(self.polish_cap_deg >= 1.0 && self.polish_cap_deg <= 90.0) {
            return bad("polish_cap_deg", self.polish_cap_deg, "[1, 90]");
        }
        Ok(())
    }
}

/// Result of [`align_btf`] / [`align_functions`].
#[derive(Clone, Debug)]
pub struct Alignment {
    /// Per-texel rotation (texel-major).
    pub rotations: Vec<Mat3>,
    /// Per-texel final correlation with its cluster's reference.
    pub correlations: Vec<f64>,
    /// Per-texel cluster label (all 0 for one cluster).
    pub labels: Vec<u32>,
    /// Total correlation after each Algorithm-1 iteration, per cluster.
    pub history: Vec<Vec<f64>>,
    /// Final reference of each cluster, in the centred frame.
    pub references: Vec<ShFactors>,
}

/// Per-texel SH factors of a BTF (channels averaged), after checking every
/// sample is finite. Parallel over texels, deterministic.
pub fn texel_factors(btf: &Btf, p: &AlignParams) -> Result<Vec<ShFactors>, AlignError> {
    Ok(measure(btf, p)?.funcs)
}

/// The texels of a BTF prepared for alignment: SH factors, the same factors
/// at the sample directions, the sampling's window and the projector (to
/// turn a sampled reference into factors the same way).
pub struct Measured {
    pub funcs: Vec<ShFactors>,
    pub samples: Vec<SampledFactors>,
    pub window: SampleWindow,
    pub projector: TexelProjector,
}

/// [`Measured`] texels of a BTF (channels averaged), after checking every
/// sample is finite. Parallel over texels, deterministic.
pub fn measure(btf: &Btf, p: &AlignParams) -> Result<Measured, AlignError> {
    p.validate()?;
    if let Some((c, x, y, v, l)) = btf.find_non_finite() {
        let texel = y * btf.width() + x;
        let value = btf.get(c, x, y, v, l);
        return Err(AlignError::NonFinite { channel: c, texel, view: v, light: l, value });
    }
    let tp = TexelProjector::new(
        p.band,
        p.rank,
        Projector::for_sampling_interpolated(p.band, btf.views(), p.hemisphere),
        Projector::for_sampling_interpolated(p.band, btf.lights(), p.hemisphere),
    );
    let channels = btf.channels();
    let inv = 1.0 / channels as f64;
    let (funcs, samples): (Vec<ShFactors>, Vec<SampledFactors>) = (0..btf.texels())
        .into_par_iter()
        .map_init(Vec::new, |m: &mut Vec<f64>, j| {
            m.clear();
            m.resize(btf.angular(), 0.0);
            for c in 0..channels {
                for (o, &x) in m.iter_mut().zip(btf.reflectance(c, j)) {
                    *o += x as f64 * inv;
                }
            }
            tp.factorize_sampled(m)
        })
        .unzip();
    let window = SampleWindow::new(p.band, btf.views(), btf.lights());
    Ok(Measured { funcs, samples, window, projector: tp })
}

/// The sample-space side of the window-normalised alignment.
#[derive(Clone, Copy)]
pub struct Windowed<'a> {
    pub samples: &'a [SampledFactors],
    pub window: &'a SampleWindow,
    pub projector: &'a TexelProjector,
}

/// A reference prepared for aligning many texels to it.
pub struct PreparedReference {
    pub grid_side: PreparedFactors,
    pub refine_side: RefineReference,
    /// The reference at the sample directions, for the window-normalised refinement.
    pub samples: Option<SampledFactors>,
    pub zero: bool,
}

impl PreparedReference {
    pub fn new(a: &ShFactors) -> Self {
        Self {
            grid_side: PreparedFactors::new(a),
            refine_side: RefineReference::new(a),
            samples: None,
            zero: a.norm2() <= 0.0,
        }
    }

    /// A reference known at the sample directions too.
    pub fn with_samples(a: &ShFactors, samples: SampledFactors) -> Self {
        Self { samples: Some(samples), ..Self::new(a) }
    }
}

/// Scratch for [`align_one`].
#[derive(Default)]
pub struct AlignWorkspace {
    grid: GridWorkspace,
    values: Vec<f64>,
}

/// Aligns one reflectance function `b` to a prepared reference: grid
/// maximum of eq. 5.13, then refinement, of the window-normalised
/// correlation ([`window`]) when both the reference and `b` are known at
/// the sample directions (`b_samples`), else of the plain one. Returns the
/// rotation `R` (with `b ~ R a`) and its (unnormalised) correlation. A zero
/// `b` or zero reference gives the identity with correlation 0.
pub fn align_one(
    grid: &So3Grid,
    reference: &PreparedReference,
    b: &ShFactors,
    b_samples: Option<(&SampledFactors, &SampleWindow)>,
    refine_iterations: usize,
    candidates: usize,
    ws: &mut AlignWorkspace,
) -> (Mat3, f64) {
    if reference.zero || b.norm2() <= 0.0 {
        return (IDENTITY, 0.0);
    }
    ws.values.resize(grid.len(), 0.0);
    grid.correlate4(&reference.grid_side, &PreparedFactors::new(b), &mut ws.grid, &mut ws.values);
    if refine_iterations == 0 {
        let idx = argmax_grid(grid, &ws.values);
        return (grid.rotation(idx), ws.values[idx]);
    }
    let mut best: Option<(Mat3, f64)> = None;
    for idx in grid_candidates(grid, &ws.values, candidates) {
        let r0 = grid.rotation(idx);
        let out = match (&reference.samples, b_samples) {
            (Some(a_s), Some((b_s, win))) => {
                refine_rotation_windowed(&reference.refine_side, a_s, b, b_s, win, &r0, refine_iterations)
            }
            _ => refine_rotation(&reference.refine_side, b, &r0, refine_iterations),
        };
        // Strictly better only: the first candidate (the grid maximum) wins ties.
        if best.is_none_or(|(_, c)| out.correlation > c * (1.0 + 1e-12) + 1e-300) {
            best = Some((out.rotation, out.correlation));
        }
    }
    best.expect("at least one candidate")
}

const CHUNK: usize = 256;

/// Sum of the aligned functions `D(R_x)^T b_x` over `members` as an
/// `n x n` SH tensor (view rows), and the number of non-zero members.
/// Summed in fixed chunks combined in order, so the thread count does not
/// change the result.
fn aligned_tensor_sum(funcs: &[ShFactors], members: &[usize], rotations: &[Mat3]) -> (Vec<f64>, usize) {
    let l_max = funcs[0].l_max;
    let n = sh_len(l_max);
    let partial: Vec<(Vec<f64>, usize)> = members
        .par_chunks(CHUNK)
        .map(|chunk| {
            let mut t = vec![0.0; n * n];
            let mut count = 0;
            for &x in chunk {
                let b = &funcs[x];
                if b.norm2() <= 0.0 {
                    continue;
                }
                count += 1;
                let a = b.rotated(&real_wigner(l_max, &rotations[x]), true);
                for c in 0..a.k {
                    let (v, l) = (a.view_comp(c), a.light_comp(c));
                    for p in 0..n {
                        let vp = v[p];
                        if vp != 0.0 {
                            for (o, lq) in t[p * n..(p + 1) * n].iter_mut().zip(l) {
                                *o += vp * lq;
                            }
                        }
                    }
                }
            }
            (t, count)
        })
        .collect();
    let mut t = vec![0.0; n * n];
    let mut count = 0;
    for (part, c) in &partial {
        count += c;
        for (o, x) in t.iter_mut().zip(part) {
            *o += x;
        }
    }
    (t, count)
}

/// Mean of the aligned functions `D(R_x)^T b_x` over `members` (Algorithm 1,
/// line 8), truncated to rank `k` by SVD of its SH tensor.
pub fn mean_aligned(funcs: &[ShFactors], members: &[usize], rotations: &[Mat3], k: usize) -> ShFactors {
    let (mut t, _) = aligned_tensor_sum(funcs, members, rotations);
    let inv = 1.0 / members.len().max(1) as f64;
    t.iter_mut().for_each(|x| *x *= inv);
    truncate_tensor(funcs[0].l_max, &t, k)
}

/// Window-normalised mean of the aligned functions (Algorithm 1, line 8,
/// with the windows of [`window`]): at every reference-frame sample pair,
/// the sum of the aligned functions divided by the number of texels that
/// measured it (`sum_x s(R_x w_v) s(R_x w_l)`, floored at a tenth of the
/// members), so the reference is not darkened towards its horizon by
/// texels tilted away from it. Then factorized like a texel, so the
/// reference is known at the samples and in SH.
pub fn mean_aligned_windowed(
    funcs: &[ShFactors],
    w: Windowed<'_>,
    members: &[usize],
    rotations: &[Mat3],
) -> (ShFactors, SampledFactors) {
    let (t, count) = aligned_tensor_sum(funcs, members, rotations);
    let (nv, nl) = (w.window.views.dirs.len(), w.window.lights.dirs.len());
    let partial: Vec<Vec<f64>> = members
        .par_chunks(CHUNK)
        .map(|chunk| {
            let mut d = vec![0.0; nv * nl];
            let (mut cv, mut cl) = (vec![0.0; nv], vec![0.0; nl]);
            for &x in chunk {
                if funcs[x].norm2() <= 0.0 {
                    continue;
                }
                w.window.coverage(&rotations[x], &mut cv, &mut cl);
                for (row, &a) in d.chunks_exact_mut(nl).zip(&cv) {
                    if a != 0.0 {
                        for (o, b) in row.iter_mut().zip(&cl) {
                            *o += a * b;
                        }
                    }
                }
            }
            d
        })
        .collect();
    let mut cover = vec![0.0; nv * nl];
    for part in &partial {
        for (o, x) in cover.iter_mut().zip(part) {
            *o += x;
        }
    }
    let floor = (0.1 * count as f64).max(f64::MIN_POSITIVE);
    let mut values = w.window.evaluate_tensor(&t);
    for (v, c) in values.iter_mut().zip(&cover) {
        *v /= c.max(floor);
    }
    w.projector.factorize_sampled(&values)
}

/// A reference given in SH (a cluster centre) made known at the samples:
/// evaluated there and factorized like a texel.
fn sampled_reference(a: &ShFactors, w: Windowed<'_>) -> (ShFactors, SampledFactors) {
    let n = sh_len(a.l_max);
    let mut t = vec![0.0; n * n];
    for c in 0..a.k {
        for (p, &vp) in a.view_comp(c).iter().enumerate() {
            for (o, lq) in t[p * n..(p + 1) * n].iter_mut().zip(a.light_comp(c)) {
                *o += vp * lq;
            }
        }
    }
    w.projector.factorize_sampled(&w.window.evaluate_tensor(&t))
}

/// Rank-`k` factors of an `n x n` SH tensor (view rows, light columns).
pub fn truncate_tensor(l_max: usize, t: &[f64], k: usize) -> ShFactors {
    let n = sh_len(l_max);
    let m = nalgebra::DMatrix::from_fn(n, n, |i, j| t[i * n + j]);
    let mut out = ShFactors::zeros(l_max, k);
    if !m.iter().all(|x| x.is_finite()) || m.norm() <= 0.0 {
        return out;
    }
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut order: Vec<usize> = (0..svd.singular_values.len()).collect();
    order.sort_by(|&i, &j| svd.singular_values[j].total_cmp(&svd.singular_values[i]).then(i.cmp(&j)));
    for (c, &s) in order.iter().take(k).enumerate() {
        let sigma = svd.singular_values[s];
        for p in 0..n {
            out.view[c * n + p] = u[(p, s)] * sigma;
            out.light[c * n + p] = vt[(s, p)];
        }
    }
    out
}

/// The rotation grid the parameters ask for.
pub fn grid_for(p: &AlignParams) -> So3Grid {
    So3Grid::new(p.band, p.max_tilt_deg.to_radians())
}

/// Aligns every member to `reference` (one pass of Algorithm 1, lines 5-7;
/// parallel over members in fixed chunks, results in member order). With
/// `windowed` (and a reference with samples) the refinement maximises the
/// window-normalised correlation.
pub fn align_to_reference(
    grid: &So3Grid,
    funcs: &[ShFactors],
    windowed: Option<Windowed<'_>>,
    members: &[usize],
    reference: &PreparedReference,
    p: &AlignParams,
) -> Vec<(Mat3, f64)> {
    members
        .par_chunks(16)
        .map_init(AlignWorkspace::default, |ws, chunk| {
            chunk
                .iter()
                .map(|&x| {
                    let bs = windowed.map(|w| (&w.samples[x], w.window));
                    align_one(grid, reference, &funcs[x], bs, p.refine_iterations, p.candidates, ws)
                })
                .collect::<Vec<_>>()
        })
        .flatten()
        .collect()
}

/// Algorithm 1 on one cluster: returns per-member rotations and
/// correlations (written into the full-size slices), the reference and the
/// history of total correlations.
#[allow(clippy::too_many_arguments)]
fn align_cluster(
    grid: &So3Grid,
    funcs: &[ShFactors],
    windowed: Option<Windowed<'_>>,
    members: &[usize],
    init: (ShFactors, Option<SampledFactors>),
    p: &AlignParams,
    rotations: &mut [Mat3],
    correlations: &mut [f64],
) -> (ShFactors, Vec<f64>) {
    let (mut reference, mut ref_samples) = init;
    let mut history = Vec::new();
    for _ in 0..p.iterations {
        let prep = match &ref_samples {
            Some(s) => PreparedReference::with_samples(&reference, s.clone()),
            None => PreparedReference::new(&reference),
        };
        let res = align_to_reference(grid, funcs, windowed, members, &prep, p);
        for (&x, &(r, c)) in members.iter().zip(&res) {
            rotations[x] = r;
            correlations[x] = c;
        }
        let total: f64 = res.iter().map(|r| r.1).sum();
        let prev = history.last().copied();
        history.push(total);
        if reference.norm2() <= 0.0 {
            break;
        }
        if let Some(prev) = prev {
            if total - prev <= p.tolerance * total.abs() {
                break;
            }
        }
        match windowed.filter(|_| p.window_normalized) {
            Some(w) => {
                let (next, s) = mean_aligned_windowed(funcs, w, members, rotations);
                reference = next;
                ref_samples = Some(s);
            }
            None => reference = mean_aligned(funcs, members, rotations, p.rank),
        }
    }
    if let Some(w) = windowed.filter(|_| p.polish_iterations > 0) {
        polish_pass(&reference, funcs, w, members, p, rotations, correlations);
    }
    (reference, history)
}

/// The final pass of [`polish`]: every member's frame refined on its
/// samples against the final reference (once, after Algorithm 1 has
/// converged on the SH correlation, which is what the grid needs).
fn polish_pass(
    reference: &ShFactors,
    funcs: &[ShFactors],
    w: Windowed<'_>,
    members: &[usize],
    p: &AlignParams,
    rotations: &mut [Mat3],
    correlations: &mut [f64],
) {
    let rr = RefineReference::new(reference);
    let pr = polish::PolishReference::new(&rr);
    let cap = p.polish_cap_deg.to_radians().cos();
    let current: &[Mat3] = rotations;
    let res: Vec<Option<(Mat3, f64)>> = members
        .par_chunks(16)
        .map_init(polish::PolishWorkspace::default, |ws, chunk| {
            chunk
                .iter()
                .map(|&x| {
                    let out = polish::polish_rotation(
                        &pr,
                        &w.samples[x],
                        w.window,
                        &current[x],
                        cap,
                        p.polish_iterations,
                        ws,
                    );
                    (out.ncc > 0.0).then(|| (out.rotation, rr.evaluate(&funcs[x], &out.rotation).0))
                })
                .collect::<Vec<_>>()
        })
        .flatten()
        .collect();
    for (&x, r) in members.iter().zip(res) {
        if let Some((rot, c)) = r {
            rotations[x] = rot;
            correlations[x] = c;
        }
    }
}

/// Removes a cluster's global rotation (the gauge freedom `R_x -> R_x G^T`,
/// `a -> G a`): afterwards the correlation-weighted mean normal is as close
/// to `+z` as the frames allow, and the weighted mean of the doubled tangent
/// azimuths is zero. Doubled angles make the centring immune to half-turn
/// twists between texels, which a BRDF symmetric under a half turn about its
/// normal (Ashikhmin-Shirley, Ward) leaves undetermined per texel; a plain
/// rotation average would then be degenerate. Returns `G`.
fn center_frames(members: &[usize], rotations: &mut [Mat3], correlations: &[f64]) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for &x in members {
        let w = correlations[x].max(0.0);
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += w * rotations[x][i][j];
            }
        }
    }
    // d = M^T e_z: the reference-frame direction that maps closest to +z.
    let d = [m[2][0], m[2][1], m[2][2]];
    let dn = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    if dn.is_nan() || dn <= 1e-12 {
        return IDENTITY;
    }
    let d = [d[0] / dn, d[1] / dn, d[2] / dn];
    // Minimal rotation taking e_z to d.
    let axis = [-d[1], d[0], 0.0];
    let s = (axis[0] * axis[0] + axis[1] * axis[1]).sqrt();
    let angle = s.atan2(d[2]);
    let rmin = if s > 1e-15 {
        exp_so3([axis[0] / s * angle, axis[1] / s * angle, 0.0])
    } else if d[2] > 0.0 {
        IDENTITY
    } else {
        exp_so3([std::f64::consts::PI, 0.0, 0.0])
    };
    let (mut zr, mut zi) = (0.0, 0.0);
    for &x in members {
        let w = correlations[x].max(0.0);
        let t = mat_vec(&rotations[x], mat_vec(&rmin, [1.0, 0.0, 0.0]));
        let phi = t[1].atan2(t[0]);
        zr += w * (2.0 * phi).cos();
        zi += w * (2.0 * phi).sin();
    }
    let tau = if zr.hypot(zi) > 1e-12 { -0.5 * zi.atan2(zr) } else { 0.0 };
    let gt = mat_mul(&rmin, &rot_z(tau));
    for &x in members {
        rotations[x] = mat_mul(&rotations[x], &gt);
    }
    transpose(&gt)
}

/// Seeded choice of a texel among those with above-median norm (so the
/// first reference is not a shadowed texel).
fn pick_reference(funcs: &[ShFactors], members: &[usize], rng: &mut Rng) -> usize {
    let mut norms: Vec<(f64, usize)> = members.iter().map(|&x| (funcs[x].norm2(), x)).collect();
    norms.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let upper = &norms[norms.len() / 2..];
    upper[rng.below(upper.len())].1
}

/// Normalized best correlation of `b` with a prepared reference (eq. 5.14:
/// `d = 1 - max C / (|a| |b|)`); 1 for a zero function.
fn distance(
    grid: &So3Grid,
    prep: &PreparedReference,
    a_norm: f64,
    b: &ShFactors,
    p: &AlignParams,
    ws: &mut AlignWorkspace,
) -> (f64, Mat3) {
    let bn = b.norm2().sqrt();
    if a_norm <= 0.0 || bn <= 0.0 {
        return (1.0, IDENTITY);
    }
    let (r, c) = align_one(grid, prep, b, None, p.refine_iterations, p.candidates, ws);
    (1.0 - c / (a_norm * bn), r)
}

/// k-means with the orientation-invariant distance (eq. 5.14). Returns the
/// labels and the cluster centres (each the mean of its aligned members).
pub fn cluster_functions(funcs: &[ShFactors], p: &AlignParams) -> Result<(Vec<u32>, Vec<ShFactors>), AlignError> {
    p.validate()?;
    let n = funcs.len();
    if p.clusters > n {
        return Err(AlignError::TooManyClusters { clusters: p.clusters, texels: n });
    }
    let grid = grid_for(p);
    let all: Vec<usize> = (0..n).collect();
    let mut rng = Rng::new(p.seed);
    // k-means++ seeding with d^2 weights, deterministic.
    let mut centers = vec![funcs[pick_reference(funcs, &all, &mut rng)].clone()];
    let mut best_d = vec![f64::INFINITY; n];
    while centers.len() < p.clusters {
        let c = centers.last().unwrap();
        let prep = PreparedReference::new(c);
        let cn = c.norm2().sqrt();
        let d: Vec<f64> = all
            .par_iter()
            .map_init(AlignWorkspace::default, |ws, &x| distance(&grid, &prep, cn, &funcs[x], p, ws).0)
            .collect();
        for (b, x) in best_d.iter_mut().zip(d) {
            *b = b.min(x.max(0.0));
        }
        let total: f64 = best_d.iter().map(|d| d * d).sum();
        let pick = if total > 0.0 {
            let mut u = rng.f64() * total;
            let mut k = n - 1;
            for (i, d) in best_d.iter().enumerate() {
                u -= d * d;
                if u <= 0.0 {
                    k = i;
                    break;
                }
            }
            k
        } else {
            rng.below(n)
        };
        centers.push(funcs[pick].clone());
    }
    let mut labels = vec![0u32; n];
    let mut rotations = vec![IDENTITY; n];
    for _ in 0..p.cluster_iterations.max(1) {
        let preps: Vec<(PreparedReference, f64)> =
            centers.iter().map(|c| (PreparedReference::new(c), c.norm2().sqrt())).collect();
        let assign: Vec<(u32, Mat3)> = all
            .par_iter()
            .map_init(AlignWorkspace::default, |ws, &x| {
                let mut best = (f64::INFINITY, 0u32, IDENTITY);
                for (ci, (prep, cn)) in preps.iter().enumerate() {
                    let (d, r) = distance(&grid, prep, *cn, &funcs[x], p, ws);
                    if d < best.0 {
                        best = (d, ci as u32, r);
                    }
                }
                (best.1, best.2)
            })
            .collect();
        let changed = assign.iter().zip(&labels).any(|(a, l)| a.0 != *l);
        for (x, (l, r)) in assign.into_iter().enumerate() {
            labels[x] = l;
            rotations[x] = r;
        }
        for (ci, c) in centers.iter_mut().enumerate() {
            let members: Vec<usize> = (0..n).filter(|&x| labels[x] == ci as u32).collect();
            if !members.is_empty() {
                *c = mean_aligned(funcs, &members, &rotations, p.rank);
            }
        }
        if !changed {
            break;
        }
    }
    Ok((labels, centers))
}

/// Algorithm 1 (with k-means for `clusters > 1`) on precomputed factors,
/// with the plain (unnormalised) correlation: for functions known only in
/// SH. [`align_measured`] is the window-normalised version for BTF texels.
pub fn align_functions(funcs: &[ShFactors], p: &AlignParams) -> Result<Alignment, AlignError> {
    align_impl(funcs, None, p)
}

/// Algorithm 1 (with k-means for `clusters > 1`) on measured texels, with
/// the window-normalised refinement and reference ([`window`]).
pub fn align_measured(m: &Measured, p: &AlignParams) -> Result<Alignment, AlignError> {
    let w = Windowed { samples: &m.samples, window: &m.window, projector: &m.projector };
    align_impl(&m.funcs, Some(w), p)
}

fn align_impl(funcs: &[ShFactors], windowed: Option<Windowed<'_>>, p: &AlignParams) -> Result<Alignment, AlignError> {
    p.validate()?;
    let n = funcs.len();
    let grid = grid_for(p);
    let mut rotations = vec![IDENTITY; n];
    let mut correlations = vec![0.0; n];
    let (labels, inits) = if p.clusters > 1 {
        let (labels, centres) = cluster_functions(funcs, p)?;
        let inits = centres
            .into_iter()
            .map(|c| match windowed.filter(|_| p.window_normalized) {
                Some(w) => {
                    let (f, s) = sampled_reference(&c, w);
                    (f, Some(s))
                }
                None => (c, None),
            })
            .collect();
        (labels, inits)
    } else {
        let all: Vec<usize> = (0..n).collect();
        let mut rng = Rng::new(p.seed);
        let init = if n == 0 {
            (ShFactors::zeros(p.band, p.rank), None)
        } else {
            let x = pick_reference(funcs, &all, &mut rng);
            (funcs[x].clone(), windowed.filter(|_| p.window_normalized).map(|w| w.samples[x].clone()))
        };
        (vec![0; n], vec![init])
    };
    let mut history = Vec::new();
    let mut references = Vec::new();
    for (ci, init) in inits.into_iter().enumerate() {
        let members: Vec<usize> = (0..n).filter(|&x| labels[x] == ci as u32).collect();
        if members.is_empty() {
            references.push(init.0);
            history.push(Vec::new());
            continue;
        }
        let (mut reference, h) =
            align_cluster(&grid, funcs, windowed, &members, init, p, &mut rotations, &mut correlations);
        if p.center {
            let g = center_frames(&members, &mut rotations, &correlations);
            reference = reference.rotated(&real_wigner(p.band, &g), false);
        }
        references.push(reference);
        history.push(h);
    }
    Ok(Alignment { rotations, correlations, labels, history, references })
}

/// Aligns a BTF: [`measure`] then [`align_measured`]; returns the frames
/// and the full result.
pub fn align_btf(btf: &Btf, p: &AlignParams) -> Result<(Frames, Alignment), AlignError> {
    let m = measure(btf, p)?;
    let a = align_measured(&m, p)?;
    Ok((Frames::from_rotations(btf.width(), btf.height(), &a.rotations), a))
}
