//! Bounds on metrics, as an `Assert` node writes them: `"rmse < 0.02"`,
//! `"compression_ratio >= 100"`. A check holds for a table when every row
//! that has the metric satisfies it, and at least one row has it (so a typo
//! in a metric name fails instead of passing vacuously).

use super::table::{number, Table};
use std::fmt;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Op {
    Lt,
    Le,
    Gt,
    Ge,
    Eq,
}

impl Op {
    fn holds(self, a: f64, b: f64) -> bool {
        match self {
            Op::Lt => a < b,
            Op::Le => a <= b,
            Op::Gt => a > b,
            Op::Ge => a >= b,
            Op::Eq => a == b,
        }
    }
    fn as_str(self) -> &'static str {
        match self {
            Op::Lt => "<",
            Op::Le => "<=",
            Op::Gt => ">",
            Op::Ge => ">=",
            Op::Eq => "==",
        }
    }
}

/// One parsed bound.
#[derive(Clone, Debug, PartialEq)]
pub struct Check {
    pub metric: String,
    pub op: Op,
    pub bound: f64,
}

impl fmt::Display for Check {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {} {}", self.metric, self.op.as_str(), number(self.bound))
    }
}

impl std::str::FromStr for Check {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let ops = [("<=", Op::Le), (">=", Op::Ge), ("==", Op::Eq), ("<", Op::Lt), (">", Op::Gt)];
        let (at, sym, op) = ops
            .iter()
            .filter_map(|(sym, op)| s.find(sym).map(|i| (i, *sym, *op)))
            .min_by_key(|(i, sym, _)| (*i, std::cmp::Reverse(sym.len())))
            .ok_or_else(|| format!("`{s}`: expected `metric < bound` (one of <, <=, >, >=, ==)"))?;
        let metric = s[..at].trim();
        let bound = s[at + sym.len()..].trim();
        if metric.is_empty() || !metric.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err(format!("`{s}`: `{metric}` is not a metric name"));
        }
        let bound: f64 = bound.parse().map_err(|_| format!("`{s}`: the bound `{bound}` is not a number"))?;
        if bound.is_nan() {
            return Err(format!("`{s}`: the bound is NaN"));
        }
        Ok(Check { metric: metric.to_string(), op, bound })
    }
}

/// The first violation of `check` in `table`: one line naming the node, the
/// metric, its value and the bound.
pub fn violation(check: &Check, table: &Table) -> Option<String> {
    let mut seen = false;
    for r in &table.rows {
        let Some(&v) = r.metrics.get(&check.metric) else { continue };
        seen = true;
        if !check.op.holds(v, check.bound) {
            return Some(format!(
                "`{}`: {} = {} is not {} {}",
                r.node,
                check.metric,
                number(v),
                check.op.as_str(),
                number(check.bound)
            ));
        }
    }
    (!seen).then(|| format!("no input reports `{}` (checked: {check})", check.metric))
}

#[cfg(test)]
mod tests {
    use super::super::table::Row;
    use super::*;
    use meso_engine::Metrics;

    #[test]
    fn parse_every_operator_and_reject_nonsense() {
        let c: Check = "rmse<=0.02".parse().unwrap();
        assert_eq!((c.metric.as_str(), c.op, c.bound), ("rmse", Op::Le, 0.02));
        assert_eq!("ratio > 1e2".parse::<Check>().unwrap().op, Op::Gt);
        assert_eq!("a >= -1".parse::<Check>().unwrap().bound, -1.0);
        assert_eq!("a == 3".parse::<Check>().unwrap().op, Op::Eq);
        assert_eq!("a < inf".parse::<Check>().unwrap().bound, f64::INFINITY);
        for bad in ["rmse", "< 3", "rmse < x", "rm se < 1", "a < NaN"] {
            assert!(bad.parse::<Check>().is_err(), "{bad}");
        }
    }

    #[test]
    fn violations_name_node_metric_value_and_bound() {
        let mut a = Metrics::new();
        a.set("rmse", 0.01);
        let mut b = Metrics::new();
        b.set("rmse", 0.03);
        let t = Table { rows: vec![Row::new("fit_a", &a), Row::new("fit_b", &b)] };
        assert_eq!(violation(&"rmse < 0.02".parse().unwrap(), &t).unwrap(), "`fit_b`: rmse = 0.03 is not < 0.02");
        assert_eq!(violation(&"rmse < 0.05".parse().unwrap(), &t), None);
        assert!(violation(&"rsme < 1".parse().unwrap(), &t).unwrap().contains("no input reports `rsme`"));
        let mut nan = Metrics::new();
        nan.set("rmse", f64::NAN);
        let t = Table { rows: vec![Row::new("n", &nan)] };
        assert!(violation(&"rmse < 1".parse().unwrap(), &t).is_some(), "NaN satisfies no bound");
    }
}
