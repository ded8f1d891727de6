//! Figures at equal error, like the dissertation's Table 4.2: for each
//! method, the fit time, size and decode cost it needs to reach a given RMSE,
//! interpolated log-linearly between the two sweep points that bracket it.

use super::table::{number, Table};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::PathBuf;

/// As written in a `Report`'s `equal_error` list.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EqualErrorSpec {
    /// Output path of the Markdown table.
    pub file: PathBuf,
    /// The error metric, e.g. `rmse`.
    #[serde(default = "default_error")]
    pub error: String,
    /// The error level(s) to compare at.
    pub at: Vec<f64>,
    /// The label that names a method.
    pub series: String,
    /// The figures to interpolate, e.g. `["stored_bytes", "fit_seconds", "decode_ns_per_image"]`.
    pub columns: Vec<String>,
    #[serde(default)]
    pub select: BTreeMap<String, String>,
}

fn default_error() -> String {
    "rmse".into()
}

/// `value` of `column` at `error == target` along one series; `None` when the
/// series does not reach the target.
pub fn at_error(points: &[(f64, f64)], target: f64) -> Option<f64> {
    let mut p: Vec<(f64, f64)> = points.iter().copied().filter(|(e, v)| e.is_finite() && v.is_finite()).collect();
    p.sort_by(|a, b| a.0.total_cmp(&b.0));
    if let Some(&(_, v)) = p.iter().find(|(e, _)| *e == target) {
        return Some(v);
    }
    let log_ok = |x: f64| x > 0.0;
    p.windows(2).find(|w| w[0].0 < target && target < w[1].0).map(|w| {
        let ((e0, v0), (e1, v1)) = (w[0], w[1]);
        if log_ok(e0) && log_ok(v0) && log_ok(v1) {
            let t = (target.ln() - e0.ln()) / (e1.ln() - e0.ln());
            (v0.ln() + t * (v1.ln() - v0.ln())).exp()
        } else {
            let t = (target - e0) / (e1 - e0);
            v0 + t * (v1 - v0)
        }
    })
}

/// The Markdown table: one row per method and error level.
pub fn markdown(spec: &EqualErrorSpec, table: &Table) -> String {
    let mut methods: Vec<String> = Vec::new();
    for r in table.rows.iter().filter(|r| r.matches(&spec.select)) {
        if let Some(m) = r.label(&spec.series) {
            if !methods.iter().any(|x| x == m) {
                methods.push(m.to_string());
            }
        }
    }
    let mut out = String::new();
    let _ = writeln!(out, "| {} | {} | {} |", spec.series, spec.error, spec.columns.join(" | "));
    let _ = writeln!(out, "|{}", "---|".repeat(spec.columns.len() + 2));
    for &target in &spec.at {
        for m in &methods {
            let rows: Vec<_> =
                table.rows.iter().filter(|r| r.matches(&spec.select) && r.label(&spec.series) == Some(m)).collect();
            let cells: Vec<String> = spec
                .columns
                .iter()
                .map(|c| {
                    let pts: Vec<(f64, f64)> =
                        rows.iter().filter_map(|r| Some((*r.metrics.get(&spec.error)?, *r.metrics.get(c)?))).collect();
                    at_error(&pts, target).map(|v| number(round_sig(v, 4))).unwrap_or_else(|| "not reached".into())
                })
                .collect();
            let _ = writeln!(out, "| {m} | {} | {} |", number(target), cells.join(" | "));
        }
    }
    out
}

fn round_sig(v: f64, digits: i32) -> f64 {
    if v == 0.0 || !v.is_finite() {
        return v;
    }
    let scale = 10f64.powi(digits - 1 - v.abs().log10().floor() as i32);
    (v * scale).round() / scale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_log_linearly_between_bracketing_points() {
        // v = 1 / e^2 is a line in log-log space, so interpolation is exact.
        let pts: Vec<(f64, f64)> = [0.1, 0.01, 0.001].iter().map(|&e| (e, 1.0 / (e * e))).collect();
        let v = at_error(&pts, 0.003).unwrap();
        assert!((v - 1.0 / (0.003f64 * 0.003)).abs() / v < 1e-12, "{v}");
        assert_eq!(at_error(&pts, 0.01), Some(1e4));
        assert_eq!(at_error(&pts, 1.0), None);
        assert_eq!(at_error(&pts, 1e-4), None);
    }

    #[test]
    fn round_to_significant_digits() {
        assert_eq!(round_sig(123456.0, 4), 123500.0);
        assert_eq!(round_sig(0.00123456, 4), 0.001235);
    }
}
