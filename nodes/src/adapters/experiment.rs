//! `Report` and `Assert`: the nodes of experiment graphs. Both read metrics
//! from any nodes through a `named` port, so rows are labelled by node name
//! and sweep point (and a rename re-runs them).

use crate::report::{self, Check, EqualErrorSpec, PlotSpec, Row, Table};
use meso_engine::{Ctx, FileOutput, Metrics, Node, NodeError, ParamError, Port};
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

const METRICS_IN: &[Port] =
    &[Port::new("metrics", &["Metrics"], "metrics of any nodes (e.g. every instance of a sweep)").many().named()];

/// The inputs as a table, in recipe order.
fn table(ctx: &Ctx) -> Result<Table, NodeError> {
    let rows = ctx
        .input_names("metrics")
        .iter()
        .zip(ctx.values("metrics"))
        .map(|(name, v)| {
            let m = v.as_any().downcast_ref::<Metrics>().ok_or_else(|| NodeError::new("`metrics` takes Metrics"))?;
            Ok(Row::new(name, m))
        })
        .collect::<Result<_, NodeError>>()?;
    Ok(Table { rows })
}

pub struct Report;

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportParams {
    /// Path stem of the tables: `<table>.csv` and `.json` hold the exact
    /// figures (identical from run to run), `<table>.timings.csv` and
    /// `.json` the measured times, `<table>.txt` both, aligned.
    pub table: PathBuf,
    #[serde(default)]
    pub plots: Vec<PlotSpec>,
    /// Tables of figures at equal error (the dissertation's Table 4.2).
    #[serde(default)]
    pub equal_error: Vec<EqualErrorSpec>,
}

fn with_ext(p: &Path, ext: &str) -> PathBuf {
    let mut s = p.as_os_str().to_owned();
    s.push(ext);
    PathBuf::from(s)
}

impl Node for Report {
    const KIND: &'static str = "Report";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Collect metrics into CSV/JSON tables, SVG/PNG plots and equal-error tables";
    const INPUTS: &'static [Port] = METRICS_IN;
    const OUTPUTS: &'static [Port] = &[Port::new("metrics", &["Metrics"], "rows, plots and files written")];
    type Params = ReportParams;

    fn check(p: &ReportParams) -> Result<(), ParamError> {
        let mut files = BTreeSet::new();
        files.insert(p.table.clone());
        for pl in &p.plots {
            if !files.insert(pl.file.clone()) {
                return Err(ParamError::field("plots", format!("two outputs named {}", pl.file.display())));
            }
        }
        for e in &p.equal_error {
            if e.at.is_empty() || e.at.iter().any(|v| !v.is_finite()) {
                return Err(ParamError::field("equal_error", "`at` lists finite error levels"));
            }
            if !files.insert(e.file.clone()) {
                return Err(ParamError::field("equal_error", format!("two outputs named {}", e.file.display())));
            }
        }
        Ok(())
    }

    fn output_files(p: &ReportParams) -> Vec<FileOutput> {
        let mut v: Vec<FileOutput> = [".csv", ".json", ".timings.csv", ".timings.json", ".txt"]
            .iter()
            .map(|ext| FileOutput::new("table", with_ext(&p.table, ext)))
            .collect();
        for pl in &p.plots {
            v.push(FileOutput::new("plots", with_ext(&pl.file, ".svg")));
            v.push(FileOutput::new("plots", with_ext(&pl.file, ".png")));
        }
        v.extend(p.equal_error.iter().map(|e| FileOutput::new("equal_error", &e.file)));
        v
    }

    fn run(p: &ReportParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let t = table(ctx)?;
        ctx.write_file(&with_ext(&p.table, ".csv"), t.csv(false).as_bytes())?;
        ctx.write_file(&with_ext(&p.table, ".json"), t.json(false).as_bytes())?;
        ctx.write_file(&with_ext(&p.table, ".timings.csv"), t.csv(true).as_bytes())?;
        ctx.write_file(&with_ext(&p.table, ".timings.json"), t.json(true).as_bytes())?;
        ctx.write_file(&with_ext(&p.table, ".txt"), t.text().as_bytes())?;
        for pl in &p.plots {
            let svg = report::plot::svg(pl, &t)?;
            ctx.write_file(&with_ext(&pl.file, ".svg"), svg.as_bytes())?;
            let png = report::plot::png(pl, &t)?;
            ctx.write_file(&with_ext(&pl.file, ".png"), &png)?;
        }
        for e in &p.equal_error {
            ctx.write_file(&e.file, report::equal::markdown(e, &t).as_bytes())?;
        }
        let mut m = Metrics::new();
        m.set("rows", t.rows.len() as f64).set("plots", p.plots.len() as f64);
        ctx.output("metrics", m);
        Ok(())
    }
}

pub struct Assert;

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AssertParams {
    /// Bounds such as `"rmse < 0.02"`, each checked on every input that reports the metric.
    pub checks: Vec<String>,
    /// Times are noisy; a bound on one (`*_seconds`, `*_ns_per_*`) must be asked for.
    #[serde(default)]
    pub allow_timing: bool,
}

fn parse_checks(p: &AssertParams) -> Result<Vec<Check>, ParamError> {
    if p.checks.is_empty() {
        return Err(ParamError::field("checks", "lists no bound"));
    }
    p.checks
        .iter()
        .map(|s| {
            let c: Check = s.parse().map_err(|e: String| ParamError::field("checks", e))?;
            if Metrics::is_timing(&c.metric) && !p.allow_timing {
                return Err(ParamError::field(
                    "checks",
                    format!("`{}` is a timing; times are noisy, so set `allow_timing: true` to bound it", c.metric),
                ));
            }
            Ok(c)
        })
        .collect()
}

impl Node for Assert {
    const KIND: &'static str = "Assert";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Fail the run when a metric breaks a bound, e.g. checks: [\"rmse < 0.02\"]";
    const INPUTS: &'static [Port] = METRICS_IN;
    const OUTPUTS: &'static [Port] = &[Port::new("metrics", &["Metrics"], "checks and rows checked")];
    type Params = AssertParams;

    fn check(p: &AssertParams) -> Result<(), ParamError> {
        parse_checks(p).map(drop)
    }

    fn run(p: &AssertParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let checks = parse_checks(p).map_err(|e| NodeError::new(e.message))?;
        let t = table(ctx)?;
        for c in &checks {
            if let Some(v) = report::violation(c, &t) {
                return Err(NodeError::new(format!("assertion `{c}` failed: {v}\n{}", t.text())));
            }
        }
        let mut m = Metrics::new();
        m.set("checks", checks.len() as f64).set("rows", t.rows.len() as f64);
        ctx.output("metrics", m);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    fn ctx(dir: &Path) -> Ctx {
        let mut a = Metrics::new();
        a.set("rmse", 0.01).set("fit_seconds", 3.0);
        let mut b = Metrics::new();
        b.set("rmse", 0.04).set("fit_seconds", 1.0);
        Ctx::standalone(dir, dir).with_named_input("metrics", "s/fit[rank=8]", Arc::new(a)).with_named_input(
            "metrics",
            "s/fit[rank=4]",
            Arc::new(b),
        )
    }

    #[test]
    fn a_failing_assertion_is_one_line_naming_node_metric_bound_and_value_then_the_table() {
        let dir = tempfile::tempdir().unwrap();
        let p = AssertParams { checks: vec!["rmse < 0.02".into()], allow_timing: false };
        let e = Assert::run(&p, &mut ctx(dir.path())).unwrap_err().message;
        let mut lines = e.lines();
        assert_eq!(lines.next().unwrap(), "assertion `rmse < 0.02` failed: `s/fit[rank=4]`: rmse = 0.04 is not < 0.02");
        let table: Vec<&str> = lines.collect();
        assert_eq!(table.len(), 3, "header and two rows: {table:?}");
        assert!(table[0].contains("rmse") && table[0].contains("fit_seconds"));
        let ok = AssertParams { checks: vec!["rmse <= 0.04".into()], allow_timing: false };
        Assert::run(&ok, &mut ctx(dir.path())).unwrap();
    }

    #[test]
    fn timing_bounds_must_be_asked_for() {
        let p = AssertParams { checks: vec!["fit_seconds < 60".into()], allow_timing: false };
        assert!(Assert::check(&p).unwrap_err().message.contains("allow_timing"));
        assert!(Assert::check(&AssertParams { allow_timing: true, ..p }).is_ok());
    }

    #[test]
    fn report_writes_exact_tables_apart_from_timings_and_plots() {
        let dir = tempfile::tempdir().unwrap();
        let p: ReportParams = ron::from_str(
            r#"(table: "t", plots: [(file: "p", x: "rmse", y: "fit_seconds", series: "sweep")],
                equal_error: [(file: "eq.md", at: [0.02], series: "sweep", columns: ["fit_seconds"])])"#,
        )
        .unwrap();
        let mut c = ctx(dir.path());
        Report::run(&p, &mut c).unwrap();
        let csv = std::fs::read_to_string(dir.path().join("t.csv")).unwrap();
        assert_eq!(csv, "node,sweep,template,rank,rmse\ns/fit[rank=8],s,fit,8,0.01\ns/fit[rank=4],s,fit,4,0.04\n");
        let timings = std::fs::read_to_string(dir.path().join("t.timings.csv")).unwrap();
        assert!(timings.contains("fit_seconds") && !timings.contains("rmse"));
        for f in ["t.json", "t.timings.json", "t.txt", "p.svg", "p.png", "eq.md"] {
            assert!(dir.path().join(f).is_file(), "{f}");
        }
        // fit_seconds at rmse 0.02, log-log between (0.01, 3) and (0.04, 1): 3^(1/2) = 1.732.
        let eq = std::fs::read_to_string(dir.path().join("eq.md")).unwrap();
        assert!(eq.contains("| s | 0.02 | 1.732 |"), "{eq}");
    }
}
