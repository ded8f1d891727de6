//! Interpolation weights: given per BTF, or derived from trait scores and
//! trait sliders (dissertation §9.1: each material is scored along a few
//! perceptual traits, "specular", "reddish", ...; the user's slider values
//! determine the weights), then checked, thresholded and normalised.

use super::InterpolateError;
use serde::{Deserialize, Serialize};

/// Where the weights come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum WeightSpec {
    /// One weight per BTF, e.g. `Weights([0.5, 0.3, 0.2])`.
    Weights(Vec<f64>),
    /// Per BTF its scores along T traits (`scores[i].len() == T`) and one
    /// slider value per trait. Weight `i` is the Gaussian kernel
    /// `exp(-|scores[i] - sliders|^2 / (2 width^2))`: the materials whose
    /// scores are nearest to the sliders dominate; `width > 0` sets how
    /// far the mix reaches. Kernel weights are positive, so after
    /// normalisation they form a convex combination.
    Traits { scores: Vec<Vec<f64>>, sliders: Vec<f64>, width: f64 },
}

/// How weights are checked and applied.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WeightOptions {
    /// A BTF whose |weight| is below `threshold` times the sum of all
    /// |weights| is skipped: never loaded, never aligned. Default 0.01; `[0, 1)`.
    pub threshold: f64,
    /// Divide the kept weights by their sum, so the blend keeps the overall
    /// level of the inputs. A kept sum of (almost) zero is then an error.
    /// Default true.
    pub normalize: bool,
    /// Accept negative weights (extrapolation, differences of materials);
    /// the result may then hold negative reflectance. Default false: a
    /// negative weight is an error.
    pub allow_negative: bool,
}

impl Default for WeightOptions {
    fn default() -> Self {
        Self { threshold: 0.01, normalize: true, allow_negative: false }
    }
}

/// A BTF that takes part, with its final weight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Contribution {
    /// Index of the BTF in the input list.
    pub index: usize,
    pub weight: f64,
}

/// Kept sums below this fraction of the sum of |weights| count as zero.
const ZERO_SUM: f64 = 1e-9;

impl WeightSpec {
    /// The raw weights for `n` BTFs, checked for count and finiteness.
    fn raw(&self, n: usize) -> Result<Vec<f64>, InterpolateError> {
        let w = match self {
            WeightSpec::Weights(w) => {
                if w.len() != n {
                    return Err(InterpolateError::Count { what: "weights", want: n, got: w.len() });
                }
                w.clone()
            }
            WeightSpec::Traits { scores, sliders, width } => {
                if scores.len() != n {
                    return Err(InterpolateError::Count { what: "trait score lists", want: n, got: scores.len() });
                }
                if !(width.is_finite() && *width > 0.0) {
                    return Err(InterpolateError::Param { name: "width", value: *width, range: "finite, > 0" });
                }
                if let Some(s) = sliders.iter().find(|s| !s.is_finite()) {
                    return Err(InterpolateError::Param { name: "sliders", value: *s, range: "finite" });
                }
                let mut w = Vec::with_capacity(n);
                for (index, s) in scores.iter().enumerate() {
                    if s.len() != sliders.len() {
                        return Err(InterpolateError::Traits { index, want: sliders.len(), got: s.len() });
                    }
                    if let Some(v) = s.iter().find(|v| !v.is_finite()) {
                        return Err(InterpolateError::Param { name: "scores", value: *v, range: "finite" });
                    }
                    let d2: f64 = s.iter().zip(sliders).map(|(a, b)| (a - b).powi(2)).sum();
                    w.push((-d2 / (2.0 * width * width)).exp());
                }
                w
            }
        };
        if let Some((index, &value)) = w.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(InterpolateError::NonFinite { index, value });
        }
        Ok(w)
    }
}

impl WeightOptions {
    pub fn validate(&self) -> Result<(), InterpolateError> {
        if !(self.threshold.is_finite() && (0.0..1.0).contains(&self.threshold)) {
            return Err(InterpolateError::Param { name: "threshold", value: self.threshold, range: "[0, 1)" });
        }
        Ok(())
    }
}

/// The contributing BTFs of `n` and their weights, in input order.
///
/// Rules, in this order: the count must be `n`; every weight finite
/// (NaN is an error naming its index); negative weights only with
/// `allow_negative`; not all zero; BTFs below the relative `threshold` are
/// dropped; with `normalize` the kept weights are divided by their sum
/// (an error if that sum is zero, e.g. `[1, -1]`). Invariant: the result is
/// non-empty and, with `normalize`, its weights sum to 1 (up to rounding).
/// A single BTF therefore gets weight 1 under `normalize`.
pub fn resolve_weights(
    spec: &WeightSpec,
    opts: &WeightOptions,
    n: usize,
) -> Result<Vec<Contribution>, InterpolateError> {
    opts.validate()?;
    if n == 0 {
        return Err(InterpolateError::NoInputs);
    }
    let w = spec.raw(n)?;
    if !opts.allow_negative {
        if let Some((index, &value)) = w.iter().enumerate().find(|(_, v)| **v < 0.0) {
            return Err(InterpolateError::Negative { index, value });
        }
    }
    let total: f64 = w.iter().map(|v| v.abs()).sum();
    if total == 0.0 {
        return Err(InterpolateError::AllZero);
    }
    let mut kept: Vec<Contribution> = w
        .iter()
        .enumerate()
        .filter(|(_, v)| v.abs() >= opts.threshold * total && **v != 0.0)
        .map(|(index, &weight)| Contribution { index, weight })
        .collect();
    if kept.is_empty() {
        return Err(InterpolateError::AllSkipped { threshold: opts.threshold, total });
    }
    if opts.normalize {
        let sum: f64 = kept.iter().map(|c| c.weight).sum();
        let abs: f64 = kept.iter().map(|c| c.weight.abs()).sum();
        if sum.abs() <= ZERO_SUM * abs {
            return Err(InterpolateError::ZeroSum { sum, abs });
        }
        kept.iter_mut().for_each(|c| c.weight /= sum);
    }
    Ok(kept)
}
