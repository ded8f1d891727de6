//! The table an experiment graph collects: one row per node that reported
//! metrics, labelled by the sweep point its name encodes
//! (`sweep/node[k=v,..]`, see `meso_engine::sweep`), written as CSV, JSON
//! and aligned text. Exact figures and timings go to separate tables, so that
//! the exact one is byte-identical from run to run.

use meso_engine::expect::json_number;
use meso_engine::Metrics;
use std::collections::BTreeMap;
use std::fmt::Write;

/// One node's figures.
#[derive(Clone, Debug, PartialEq)]
pub struct Row {
    /// The full node name.
    pub node: String,
    /// `sweep`, `template` and the point's variables, in name order; empty for plain nodes.
    pub labels: Vec<(String, String)>,
    pub metrics: BTreeMap<String, f64>,
}

impl Row {
    pub fn new(node: &str, metrics: &Metrics) -> Self {
        Self { node: node.to_string(), labels: labels_of(node), metrics: metrics.0.clone() }
    }

    /// A label value, or for `node` the node name.
    pub fn label(&self, key: &str) -> Option<&str> {
        match self.labels.iter().find(|(k, _)| k == key) {
            Some((_, v)) => Some(v),
            None if key == "node" => Some(&self.node),
            None => None,
        }
    }

    /// Whether every `(key, value)` of `select` matches this row's labels.
    pub fn matches(&self, select: &BTreeMap<String, String>) -> bool {
        select.iter().all(|(k, v)| self.label(k) == Some(v.as_str()))
    }
}

/// Splits `sweep/template[k=v,k2=v2]` into labels; plain names give none.
pub fn labels_of(node: &str) -> Vec<(String, String)> {
    let Some((sweep, rest)) = node.split_once('/') else { return Vec::new() };
    let Some((template, point)) = rest.split_once('[') else { return Vec::new() };
    let Some(point) = point.strip_suffix(']') else { return Vec::new() };
    let mut out = vec![("sweep".to_string(), sweep.to_string()), ("template".to_string(), template.to_string())];
    // Top-level commas only: a value may itself be a list or a struct.
    let mut depth = 0i32;
    let mut start = 0;
    let bytes = point.as_bytes();
    for i in 0..=bytes.len() {
        let c = bytes.get(i).copied().unwrap_or(b',');
        match c {
            b'[' | b'(' | b'{' => depth += 1,
            b']' | b')' | b'}' => depth -= 1,
            b',' if depth == 0 => {
                if let Some((k, v)) = point[start..i].split_once('=') {
                    out.push((k.to_string(), v.to_string()));
                }
                start = i + 1;
            }
            _ => {}
        }
    }
    out
}

/// A set of rows and the columns they span.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Table {
    pub rows: Vec<Row>,
}

impl Table {
    /// Label columns in first-seen order (excluding `sweep`/`template` when constant).
    pub fn label_columns(&self) -> Vec<String> {
        let mut cols: Vec<String> = Vec::new();
        for r in &self.rows {
            for (k, _) in &r.labels {
                if !cols.contains(k) {
                    cols.push(k.clone());
                }
            }
        }
        cols
    }

    /// Metric columns, sorted; `timing` picks the timing ones or the exact ones.
    pub fn metric_columns(&self, timing: bool) -> Vec<String> {
        let mut cols: Vec<String> = self
            .rows
            .iter()
            .flat_map(|r| r.metrics.keys())
            .filter(|k| Metrics::is_timing(k) == timing)
            .cloned()
            .collect();
        cols.sort();
        cols.dedup();
        cols
    }

    fn cells(&self, timing: bool, fmt: fn(f64) -> String) -> (Vec<String>, Vec<Vec<String>>) {
        let labels = self.label_columns();
        let metrics = self.metric_columns(timing);
        let header: Vec<String> =
            ["node".to_string()].into_iter().chain(labels.clone()).chain(metrics.clone()).collect();
        let rows = self
            .rows
            .iter()
            .map(|r| {
                let mut row = vec![r.node.clone()];
                row.extend(labels.iter().map(|k| r.label(k).unwrap_or("").to_string()));
                row.extend(metrics.iter().map(|m| r.metrics.get(m).map(|v| fmt(*v)).unwrap_or_default()));
                row
            })
            .collect();
        (header, rows)
    }

    /// CSV (RFC 4180 quoting) of the exact or the timing columns.
    pub fn csv(&self, timing: bool) -> String {
        let (header, rows) = self.cells(timing, number);
        let mut out = String::new();
        for line in std::iter::once(&header).chain(&rows) {
            let cells: Vec<String> = line.iter().map(|c| csv_cell(c)).collect();
            out.push_str(&cells.join(","));
            out.push('\n');
        }
        out
    }

    /// JSON: `[{ "node", "labels": {..}, "metrics": {..} }, ..]` with the exact or the timing metrics.
    /// Non-finite numbers, which JSON lacks, are the strings "inf", "-inf", "nan".
    pub fn json(&self, timing: bool) -> String {
        let rows: Vec<serde_json::Value> = self
            .rows
            .iter()
            .map(|r| {
                let labels: serde_json::Map<String, serde_json::Value> =
                    r.labels.iter().map(|(k, v)| (k.clone(), serde_json::Value::String(v.clone()))).collect();
                let metrics: serde_json::Map<String, serde_json::Value> = r
                    .metrics
                    .iter()
                    .filter(|(k, _)| Metrics::is_timing(k) == timing)
                    .map(|(k, v)| (k.clone(), json_number(*v)))
                    .collect();
                serde_json::json!({ "node": r.node, "labels": labels, "metrics": metrics })
            })
            .collect();
        let mut s = serde_json::to_string_pretty(&rows).expect("plain JSON values");
        s.push('\n');
        s
    }

    /// Aligned text of every column, exact then timing, for terminals and
    /// error messages, with figures at [`readable`] precision (CSV and JSON
    /// keep every digit).
    pub fn text(&self) -> String {
        let (mut header, mut rows) = self.cells(false, readable);
        let (th, trows) = self.cells(true, readable);
        let skip = 1 + self.label_columns().len();
        header.extend(th.into_iter().skip(skip));
        for (r, t) in rows.iter_mut().zip(trows) {
            r.extend(t.into_iter().skip(skip));
        }
        let widths: Vec<usize> = (0..header.len())
            .map(|c| std::iter::once(&header).chain(&rows).map(|r| r[c].chars().count()).max().unwrap_or(0))
            .collect();
        let mut out = String::new();
        for line in std::iter::once(&header).chain(&rows) {
            let cells: Vec<String> = line.iter().zip(&widths).map(|(c, w)| format!("{c:<w$}")).collect();
            let _ = writeln!(out, "{}", cells.join("  ").trim_end());
        }
        out
    }
}

/// The shortest text that reads back as the same f64.
pub fn number(v: f64) -> String {
    if v.is_nan() {
        "nan".into()
    } else if v.is_infinite() {
        if v > 0.0 { "inf" } else { "-inf" }.into()
    } else {
        // Debug is the shortest round-trip form and switches to exponents for tiny and huge values.
        let s = format!("{v:?}");
        s.strip_suffix(".0").map(str::to_string).unwrap_or(s)
    }
}

/// A figure for people to read: five significant digits, trailing zeros
/// dropped, an exponent outside [1e-3, 1e6). `0.00000000000000004512747425075468`
/// reads `4.5127e-17`, `123.07283474182991` reads `123.07`.
pub fn readable(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    if !v.is_finite() {
        return number(v);
    }
    let a = v.abs();
    if (1e-3..1e6).contains(&a) {
        let decimals = (4 - a.log10().floor() as i32).max(0) as usize;
        let s = format!("{v:.decimals$}");
        let s = if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s };
        if s == "-0" {
            "0".into()
        } else {
            s
        }
    } else {
        let s = format!("{v:.4e}");
        match s.split_once('e') {
            Some((m, e)) => {
                let m = if m.contains('.') { m.trim_end_matches('0').trim_end_matches('.') } else { m };
                format!("{m}e{e}")
            }
            None => s,
        }
    }
}

fn csv_cell(c: &str) -> String {
    if c.contains([',', '"', '\n']) {
        format!("\"{}\"", c.replace('"', "\"\""))
    } else {
        c.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(name: &str, m: &[(&str, f64)]) -> Row {
        let mut x = Metrics::new();
        for (k, v) in m {
            x.set(k, *v);
        }
        Row::new(name, &x)
    }

    #[test]
    fn labels_come_from_sweep_instance_names() {
        assert_eq!(
            labels_of("fits/fit[rank=8,method=Blocks(rank:4,blocks:[2,2]),t=0.5]"),
            [
                ("sweep".to_string(), "fits".to_string()),
                ("template".into(), "fit".into()),
                ("rank".into(), "8".into()),
                ("method".into(), "Blocks(rank:4,blocks:[2,2])".into()),
                ("t".into(), "0.5".into()),
            ]
        );
        assert!(labels_of("plain").is_empty());
        assert!(labels_of("a/b").is_empty());
    }

    #[test]
    fn exact_and_timing_columns_are_apart_and_numbers_read_back() {
        let t = Table {
            rows: vec![
                row("s/f[rank=4]", &[("rmse", 0.1 + 0.2), ("fit_seconds", 1.5), ("psnr_db", f64::INFINITY)]),
                row("s/f[rank=8]", &[("rmse", 1e-300), ("decode_ns_per_image", 7.0)]),
            ],
        };
        let csv = t.csv(false);
        assert_eq!(
            csv,
            "node,sweep,template,rank,psnr_db,rmse\ns/f[rank=4],s,f,4,inf,0.30000000000000004\n\
             s/f[rank=8],s,f,8,,1e-300\n"
        );
        let back: f64 = "0.30000000000000004".parse().unwrap();
        assert_eq!(back, 0.1 + 0.2);
        assert_eq!(
            t.csv(true),
            "node,sweep,template,rank,decode_ns_per_image,fit_seconds\ns/f[rank=4],s,f,4,,1.5\ns/f[rank=8],s,f,8,7,\n"
        );
        let json: serde_json::Value = serde_json::from_str(&t.json(false)).unwrap();
        assert_eq!(json[0]["metrics"]["psnr_db"], "inf");
        assert_eq!(json[0]["metrics"]["rmse"].as_f64(), Some(0.1 + 0.2));
        assert!(json[0]["metrics"].get("fit_seconds").is_none());
        assert!(t.text().lines().next().unwrap().contains("fit_seconds"));
    }

    #[test]
    fn readable_figures_have_five_significant_digits() {
        assert_eq!(readable(0.00000000000000004512747425075468), "4.5127e-17");
        assert_eq!(readable(123.07283474182991), "123.07");
        assert_eq!(readable(0.0125), "0.0125");
        assert_eq!(readable(6561.0), "6561");
        assert_eq!(readable(-0.000123456), "-1.2346e-4");
        assert_eq!(readable(2.5e7), "2.5e7");
        assert_eq!(readable(9.999996), "10");
        assert_eq!(readable(-0.0), "0");
        assert_eq!(readable(f64::INFINITY), "inf");
        let t = Table { rows: vec![row("s/f[rank=4]", &[("rmse", 0.1 + 0.2)])] };
        assert!(t.text().contains("0.3 ") || t.text().trim_end().ends_with("0.3"), "{}", t.text());
        assert!(!t.text().contains("0.30000000000000004"));
        assert!(t.csv(false).contains("0.30000000000000004"));
    }

    #[test]
    fn csv_quotes_cells_with_commas() {
        let t = Table { rows: vec![row("s/f[m=A(x:1,y:2)]", &[("rmse", 1.0)])] };
        assert!(t.csv(false).contains("\"s/f[m=A(x:1,y:2)]\",s,f,\"A(x:1,y:2)\",1"), "{}", t.csv(false));
    }
}
