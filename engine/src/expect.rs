//! Expected figures for CI: the exact (non-timing) metrics of a run, saved as
//! JSON and compared on later runs (`meso run --check FILE`). Timings are
//! left out because they differ from run to run; everything else a node
//! reports is deterministic, so the default comparison is exact.

use crate::data::Metrics;
use crate::run::{RunReport, Status};
use std::collections::BTreeMap;

/// Node name → metric name → value.
pub type Expected = BTreeMap<String, BTreeMap<String, f64>>;

/// The exact metrics of every node that ran or came from cache.
pub fn exact_metrics(report: &RunReport) -> Expected {
    report
        .nodes
        .iter()
        .filter(|n| matches!(n.status, Status::Ran | Status::Cached))
        .filter_map(|n| {
            let m = n.metrics.as_ref()?;
            let exact: BTreeMap<String, f64> =
                m.iter().filter(|(k, _)| !Metrics::is_timing(k)).map(|(k, v)| (k.clone(), *v)).collect();
            (!exact.is_empty()).then(|| (n.name.clone(), exact))
        })
        .collect()
}

/// JSON with every value in round-trip precision; JSON has no infinities
/// or NaN, so those are the strings "inf", "-inf" and "nan".
pub fn to_json(e: &Expected) -> String {
    let v: serde_json::Map<String, serde_json::Value> = e
        .iter()
        .map(|(node, m)| {
            let m: serde_json::Map<String, serde_json::Value> =
                m.iter().map(|(k, x)| (k.clone(), json_number(*x))).collect();
            (node.clone(), serde_json::Value::Object(m))
        })
        .collect();
    let mut s = serde_json::to_string_pretty(&serde_json::Value::Object(v)).expect("plain JSON");
    s.push('\n');
    s
}

/// A JSON number, or for the values JSON lacks the strings "inf", "-inf", "nan".
pub fn json_number(x: f64) -> serde_json::Value {
    serde_json::Number::from_f64(x).map(serde_json::Value::Number).unwrap_or_else(|| {
        let s = if x.is_nan() {
            "nan"
        } else if x > 0.0 {
            "inf"
        } else {
            "-inf"
        };
        serde_json::Value::String(s.into())
    })
}

/// A relative tolerance for [`compare`] as given on the command line: a
/// finite number in [0, 1]. NaN would make every comparison pass.
pub fn parse_tolerance(s: &str) -> Result<f64, String> {
    let t: f64 = s.trim().parse().map_err(|_| format!("`{s}` is not a number"))?;
    if t.is_finite() && (0.0..=1.0).contains(&t) {
        Ok(t)
    } else {
        Err(format!("a relative tolerance is a finite number from 0 to 1, not {s}"))
    }
}

/// Reads what [`to_json`] writes. Numbers parse back to the very f64 that
/// was written: serde_json's `float_roundtrip` feature (enabled in the
/// workspace) makes its parser exact, where the default fast path can land
/// one unit in the last place off.
pub fn from_json(text: &str) -> Result<Expected, String> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
    let obj = v.as_object().ok_or("expected an object { \"node\": { \"metric\": value } }")?;
    let mut out = Expected::new();
    for (node, m) in obj {
        let m = m.as_object().ok_or_else(|| format!("node `{node}`: expected an object of metrics"))?;
        let mut metrics = BTreeMap::new();
        for (k, x) in m {
            let x = match x {
                serde_json::Value::Number(n) => n.as_f64().ok_or_else(|| format!("`{node}`.{k}: not a number"))?,
                serde_json::Value::String(s) if s == "inf" => f64::INFINITY,
                serde_json::Value::String(s) if s == "-inf" => f64::NEG_INFINITY,
                serde_json::Value::String(s) if s == "nan" => f64::NAN,
                _ => return Err(format!("`{node}`.{k}: not a number")),
            };
            metrics.insert(k.clone(), x);
        }
        out.insert(node.clone(), metrics);
    }
    Ok(out)
}

/// Every difference between an expectation and a run, one line each. Values
/// match when equal (NaN matches NaN) or within `rel_tol` relative difference.
pub fn compare(expected: &Expected, actual: &Expected, rel_tol: f64) -> Vec<String> {
    let mut out = Vec::new();
    for (node, em) in expected {
        let Some(am) = actual.get(node) else {
            out.push(format!("node `{node}`: expected, but it did not run (or reports no metrics)"));
            continue;
        };
        for (k, &e) in em {
            match am.get(k) {
                None => out.push(format!("node `{node}`: metric `{k}` expected {e}, but not reported")),
                Some(&a) if !same(e, a, rel_tol) => {
                    let rel = if e != 0.0 {
                        format!(" (relative difference {:.3e})", (a - e).abs() / e.abs())
                    } else {
                        String::new()
                    };
                    out.push(format!("node `{node}`: {k} = {a:?}, expected {e:?}{rel}"))
                }
                _ => {}
            }
        }
        for k in am.keys().filter(|k| !em.contains_key(*k)) {
            out.push(format!("node `{node}`: metric `{k}` = {:?} is new (not in the expectation)", am[k]));
        }
    }
    for node in actual.keys().filter(|n| !expected.contains_key(*n)) {
        out.push(format!("node `{node}`: new (not in the expectation)"));
    }
    out
}

fn same(e: f64, a: f64, rel_tol: f64) -> bool {
    e == a
        || (e.is_nan() && a.is_nan())
        || (e.is_finite() && a.is_finite() && (a - e).abs() <= rel_tol * e.abs().max(a.abs()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exp(items: &[(&str, &str, f64)]) -> Expected {
        let mut e = Expected::new();
        for (n, k, v) in items {
            e.entry(n.to_string()).or_default().insert(k.to_string(), *v);
        }
        e
    }

    #[test]
    fn json_round_trips_exactly_including_non_finite_values() {
        let e =
            exp(&[("a", "rmse", 0.1 + 0.2), ("a", "psnr_db", f64::INFINITY), ("b", "x", f64::NAN), ("b", "y", 1e-300)]);
        let back = from_json(&to_json(&e)).unwrap();
        assert!(compare(&e, &back, 0.0).is_empty(), "{:?}", compare(&e, &back, 0.0));
        assert_eq!(back["a"]["rmse"], 0.1 + 0.2);
    }

    /// Values whose shortest form the default (inexact) serde_json parser
    /// read back one ulp off, and a sweep of awkward magnitudes.
    #[test]
    fn every_f64_parses_back_to_the_same_bits() {
        let mut values = vec![123.07283474182991, 123.07283474182992, 0.1 + 0.2, 5e-324, f64::MAX, f64::MIN_POSITIVE];
        let mut x = 0.9876543210123457f64;
        for i in 0..20_000 {
            x = (x * 6364136223846793005.0 + 1442695040888963407.0) % 1.0e3;
            let scale = 10f64.powi((i % 40) - 20);
            values.push(x * scale);
            values.push(-f64::from_bits(x.to_bits() ^ (i as u64)) * scale);
        }
        let e: Expected =
            [("n".to_string(), values.iter().enumerate().map(|(i, &v)| (format!("m{i:05}"), v)).collect())].into();
        let back = from_json(&to_json(&e)).unwrap();
        for (k, v) in &e["n"] {
            assert_eq!(back["n"][k].to_bits(), v.to_bits(), "{k}: {v:?} read back as {:?}", back["n"][k]);
        }
    }

    #[test]
    fn every_kind_of_difference_is_reported() {
        let e = exp(&[("a", "rmse", 0.5), ("a", "gone", 1.0), ("lost", "x", 1.0)]);
        let a = exp(&[("a", "rmse", 0.5000001), ("a", "extra", 2.0), ("new", "x", 1.0)]);
        let d = compare(&e, &a, 0.0);
        assert_eq!(d.len(), 5, "{d:?}");
        assert!(
            d.iter().any(|l| l == "node `a`: rmse = 0.5000001, expected 0.5 (relative difference 2.000e-7)"),
            "{d:?}"
        );
        assert!(d.iter().any(|l| l.contains("`gone` expected 1, but not reported")));
        assert!(d.iter().any(|l| l.contains("`extra` = 2.0 is new")));
        assert!(d.iter().any(|l| l.contains("node `lost`: expected, but it did not run")));
        assert!(d.iter().any(|l| l.contains("node `new`: new")));
        let close = exp(&[("a", "rmse", 0.5000001)]);
        assert!(compare(&exp(&[("a", "rmse", 0.5)]), &close, 1e-6).is_empty());
    }
}
