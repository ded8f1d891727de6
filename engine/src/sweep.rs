//! Parameter sweeps: one entry of a recipe's `nodes` map that stands for a
//! sub-graph instantiated once per point of a parameter grid or list.
//!
//! ```ron
//! "fits": Sweep(
//!     grid: { "rank": [4, 8, 16], "method": [Global, Tensor] },   // or points: [{ "rank": 4 }, ..]
//!     nodes: {
//!         "fit": Factorize(btf: "btf", rank: "$rank", method: "$method"),
//!         "save": SaveImage(image: "fit", path: "fit-${method}-${rank}.png"),
//!     },
//! ),
//! "report": Report(metrics: ["fits/fit.metrics"]),
//! ```
//!
//! Expansion happens on the spanned tree, before validation, so every
//! instance is an ordinary node: keyed and cached on its own (extending a
//! sweep computes only the new points), with errors pointing at the template
//! text. An instance is named `sweep/node[k=v,..]` with the point's values
//! in grid order; `"$k"` is replaced by the value and `${k}` inside a string
//! by its text. Inside the template, references to template nodes go to the
//! same point's instance; anywhere else `"sweep/node"` (or
//! `"sweep/node.port"`) stands for the list of all its instances, in point
//! order (the first grid key varies slowest), for `many` inputs and
//! `outputs`.

use crate::registry::Registry;
use crate::spanned::{Field, Span, Sv, Val};

/// At most this many points per sweep, so a typo cannot make millions of nodes.
pub const MAX_POINTS: usize = 10_000;

/// At most this many nodes created by all the sweeps of a recipe (points
/// times template nodes): what validation and planning cost grows with.
pub const MAX_INSTANCES: usize = 100_000;

/// At most this many bytes of recipe text (template nodes and values, per
/// instance) the sweeps of a recipe may stand for once expanded.
pub const MAX_EXPANDED_BYTES: usize = 64 << 20;

/// At most this many references outside the sweeps may expand to (each
/// `"sweep/node"` stands for one per point).
pub const MAX_EXPANDED_REFS: usize = 1_000_000;

/// Longest point label (`k=v,..`) in an instance name.
pub const MAX_LABEL_CHARS: usize = 1024;

/// A problem found while expanding: node (if any), where, what.
pub(crate) type SweepError = (Option<String>, Span, String);

struct Sweep {
    name: String,
    /// Per point, the variable values in grid order.
    points: Vec<Vec<(String, Sv)>>,
    /// Template nodes in file order.
    templates: Vec<(String, Span, Sv)>,
}

impl Sweep {
    fn instance(&self, template: &str, point: usize) -> String {
        let label: Vec<String> = self.points[point].iter().map(|(k, v)| format!("{k}={}", render(v))).collect();
        format!("{}/{template}[{}]", self.name, label.join(","))
    }
}

/// Replaces every `Sweep(..)` entry of `root`'s `nodes` map by its instances
/// and expands references to them. A recipe without sweeps is unchanged.
pub(crate) fn expand(registry: &Registry, root: &mut Sv) -> Vec<SweepError> {
    let mut errs = Vec::new();
    let Val::Struct { fields, .. } = &mut root.val else { return errs };
    let Some(nodes_field) = fields.iter_mut().find(|f| f.name == "nodes") else { return errs };
    let Val::Map(entries) = &mut nodes_field.value.val else { return errs };
    if !entries.iter().any(|(_, v)| is_sweep(registry, v)) {
        return errs;
    }

    let mut sweeps = Vec::new();
    let mut expanded: Vec<(Sv, Sv)> = Vec::new();
    let (mut instances, mut bytes) = (0usize, 0usize);
    for (k, v) in std::mem::take(entries) {
        if !is_sweep(registry, &v) {
            expanded.push((k, v));
            continue;
        }
        let Some(name) = k.as_str().map(str::to_string) else {
            errs.push((None, k.span, "a node name must be a string".into()));
            continue;
        };
        match parse_sweep(&name, &v).and_then(|s| {
            let size = expansion_size(&s)?;
            instances = instances.saturating_add(s.points.len().saturating_mul(s.templates.len()));
            bytes = bytes.saturating_add(size);
            if instances > MAX_INSTANCES {
                Err((Some(name.clone()), k.span, format!("the sweeps create more than {MAX_INSTANCES} nodes")))
            } else if bytes > MAX_EXPANDED_BYTES {
                Err((Some(name.clone()), k.span, format!("the sweeps expand to more than {MAX_EXPANDED_BYTES} bytes")))
            } else {
                Ok(s)
            }
        }) {
            Ok(s) => {
                for p in 0..s.points.len() {
                    for (t, tspan, tv) in &s.templates {
                        let mut node = tv.clone();
                        let inst = s.instance(t, p);
                        substitute(&mut node, &s.points[p], &inst, &mut errs);
                        rename_local_refs(registry, &mut node, &s, p);
                        expanded.push((Sv::new(Val::Str(inst), *tspan), node));
                    }
                }
                sweeps.push(s);
            }
            Err(e) => errs.push(e),
        }
    }
    let mut refs = 0usize;
    for (k, v) in expanded.iter_mut() {
        let node = k.as_str().unwrap_or_default().to_string();
        expand_outside_refs(registry, v, &sweeps, &node, &mut refs, &mut errs);
        if refs > MAX_EXPANDED_REFS {
            errs.push((Some(node), k.span, format!("references to sweeps expand to more than {MAX_EXPANDED_REFS}")));
            break;
        }
    }
    *entries = expanded;

    if let Some(out) = fields.iter_mut().find(|f| f.name == "outputs") {
        if let Val::List(items) = &mut out.value.val {
            let mut list = Vec::new();
            for it in std::mem::take(items) {
                match it.as_str().and_then(|s| instances_of(&sweeps, s, true)) {
                    Some(names) => list.extend(names.into_iter().map(|n| Sv::new(Val::Str(n), it.span))),
                    None => list.push(it),
                }
            }
            *items = list;
        }
    }
    errs
}

/// Roughly how many bytes the instances of `s` take: template text plus
/// instance names, per point. An error if one point's label is too long.
fn expansion_size(s: &Sweep) -> Result<usize, SweepError> {
    let template: usize = s.templates.iter().map(|(t, _, v)| t.len() + v.span.end.saturating_sub(v.span.start)).sum();
    let mut total = 0usize;
    for point in &s.points {
        let label: usize = point.iter().map(|(k, v)| k.len() + 1 + v.span.end.saturating_sub(v.span.start)).sum();
        if label > MAX_LABEL_CHARS {
            let span = point.first().map(|(_, v)| v.span).unwrap_or_default();
            return Err((
                Some(s.name.clone()),
                span,
                format!("a point's values take more than {MAX_LABEL_CHARS} characters in instance names"),
            ));
        }
        total = total.saturating_add(template.saturating_add(s.templates.len().saturating_mul(label)));
    }
    Ok(total)
}

fn is_sweep(registry: &Registry, v: &Sv) -> bool {
    v.struct_name().is_some_and(|(n, _)| n == "Sweep") && registry.kind("Sweep").is_none()
}

fn parse_sweep(name: &str, v: &Sv) -> Result<Sweep, SweepError> {
    let err = |span: Span, msg: &str| (Some(name.to_string()), span, msg.to_string());
    let kspan = v.struct_name().map(|(_, s)| s).unwrap_or(v.span);
    let fields = v.fields().ok_or_else(|| err(v.span, "a sweep is written `Sweep(grid: {..}, nodes: {..})`"))?;
    for f in fields {
        if !matches!(f.name.as_str(), "grid" | "points" | "nodes") {
            return Err(err(
                f.name_span,
                &format!("unknown sweep field `{}` (expected grid or points, nodes)", f.name),
            ));
        }
    }
    let points = match (v.field("grid"), v.field("points")) {
        (Some(g), None) => grid_points(name, &g.value)?,
        (None, Some(p)) => list_points(name, &p.value)?,
        (Some(_), Some(p)) => return Err(err(p.name_span, "a sweep takes `grid` or `points`, not both")),
        (None, None) => return Err(err(kspan, "a sweep needs `grid: { \"var\": [values..] }` or `points: [..]`")),
    };
    if points.is_empty() {
        return Err(err(kspan, "the sweep has no points"));
    }
    let Some(Field { value: Sv { val: Val::Map(tm), span: tspan }, .. }) = v.field("nodes") else {
        return Err(err(kspan, "a sweep needs `nodes: { \"name\": Kind(..), .. }`, the sub-graph to instantiate"));
    };
    if tm.is_empty() {
        return Err(err(*tspan, "the sweep's `nodes` is empty"));
    }
    let mut templates = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for (k, t) in tm {
        let Some(tn) = k.as_str() else { return Err(err(k.span, "a node name must be a string")) };
        if tn.is_empty() || tn.contains(['/', '[', ']', '.']) {
            return Err(err(k.span, "a template node name must be non-empty, without `/`, `[`, `]` or `.`"));
        }
        if t.struct_name().is_some_and(|(n, _)| n == "Sweep") {
            return Err(err(t.span, "sweeps do not nest; use one sweep with a larger grid"));
        }
        if !seen.insert(tn) {
            return Err(err(k.span, "a template node of this name is already defined"));
        }
        templates.push((tn.to_string(), k.span, t.clone()));
    }
    Ok(Sweep { name: name.to_string(), points, templates })
}

fn var_name(name: &str, k: &Sv) -> Result<String, SweepError> {
    match k.as_str() {
        Some(s) if !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') => Ok(s.to_string()),
        _ => Err((Some(name.to_string()), k.span, "a sweep variable is a string of letters, digits and `_`".into())),
    }
}

fn grid_points(name: &str, g: &Sv) -> Result<Vec<Vec<(String, Sv)>>, SweepError> {
    let Val::Map(axes) = &g.val else {
        return Err((Some(name.to_string()), g.span, "`grid` is a map { \"var\": [values..], .. }".into()));
    };
    let mut points: Vec<Vec<(String, Sv)>> = vec![Vec::new()];
    for (k, vals) in axes {
        let var = var_name(name, k)?;
        let Val::List(items) = &vals.val else {
            return Err((Some(name.to_string()), vals.span, format!("grid values of `{var}` must be a list")));
        };
        if items.is_empty() {
            return Err((Some(name.to_string()), vals.span, format!("grid variable `{var}` has no values")));
        }
        if points.len().saturating_mul(items.len()) > MAX_POINTS {
            return Err((Some(name.to_string()), g.span, format!("the grid has more than {MAX_POINTS} points")));
        }
        let mut next = Vec::with_capacity(points.len() * items.len());
        for p in &points {
            for it in items {
                let mut q = p.clone();
                q.push((var.clone(), it.clone()));
                next.push(q);
            }
        }
        points = next;
    }
    Ok(points)
}

fn list_points(name: &str, p: &Sv) -> Result<Vec<Vec<(String, Sv)>>, SweepError> {
    let bad = |span| (Some(name.to_string()), span, "`points` is a list of maps [{ \"var\": value, .. }, ..]".into());
    let Val::List(items) = &p.val else { return Err(bad(p.span)) };
    if items.len() > MAX_POINTS {
        return Err((Some(name.to_string()), p.span, format!("more than {MAX_POINTS} points")));
    }
    let mut out = Vec::new();
    for it in items {
        let Val::Map(kv) = &it.val else { return Err(bad(it.span)) };
        let mut point = Vec::new();
        for (k, v) in kv {
            point.push((var_name(name, k)?, v.clone()));
        }
        out.push(point);
    }
    Ok(out)
}

/// A value as it appears in an instance name and in `${var}`: numbers and
/// identifiers as written, strings without quotes.
fn render(v: &Sv) -> String {
    match &v.val {
        Val::Unit => "()".into(),
        Val::Bool(b) => b.to_string(),
        Val::Int(i) => i.to_string(),
        Val::Float(f) => format!("{f:?}"),
        Val::Str(s) => s.clone(),
        Val::Char(c) => c.to_string(),
        Val::Ident(s) => s.clone(),
        Val::None => "None".into(),
        Val::Some(x) => format!("Some({})", render(x)),
        Val::List(items) => format!("[{}]", items.iter().map(render).collect::<Vec<_>>().join(",")),
        Val::Tuple { name, items } => format!(
            "{}({})",
            name.as_ref().map(|n| n.0.as_str()).unwrap_or(""),
            items.iter().map(render).collect::<Vec<_>>().join(",")
        ),
        Val::Struct { name, fields } => format!(
            "{}({})",
            name.as_ref().map(|n| n.0.as_str()).unwrap_or(""),
            fields.iter().map(|f| format!("{}:{}", f.name, render(&f.value))).collect::<Vec<_>>().join(",")
        ),
        Val::Map(kv) => format!(
            "{{{}}}",
            kv.iter().map(|(k, v)| format!("{}:{}", render(k), render(v))).collect::<Vec<_>>().join(",")
        ),
    }
}

/// Replaces `"$var"` by the point's value and `${var}` inside strings by its text.
fn substitute(v: &mut Sv, point: &[(String, Sv)], inst: &str, errs: &mut Vec<SweepError>) {
    let lookup = |var: &str| point.iter().find(|(k, _)| k == var).map(|(_, v)| v);
    match &mut v.val {
        Val::Str(s) => {
            let is_var = |r: &&str| !r.is_empty() && r.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
            if let Some(var) = s.strip_prefix('$').filter(is_var) {
                match lookup(var) {
                    Some(x) => *v = Sv::new(x.val.clone(), v.span),
                    None => errs.push((Some(inst.into()), v.span, format!("unknown sweep variable `${var}`"))),
                }
                return;
            }
            let mut out = String::new();
            let mut rest = s.as_str();
            while let Some(i) = rest.find("${") {
                out.push_str(&rest[..i]);
                let Some(j) = rest[i..].find('}') else {
                    errs.push((Some(inst.into()), v.span, "unclosed `${` in a string".into()));
                    return;
                };
                let var = &rest[i + 2..i + j];
                match lookup(var) {
                    Some(x) => out.push_str(&render(x)),
                    None => {
                        errs.push((Some(inst.into()), v.span, format!("unknown sweep variable `${{{var}}}`")));
                        return;
                    }
                }
                rest = &rest[i + j + 1..];
            }
            out.push_str(rest);
            *s = out;
        }
        Val::List(items) | Val::Tuple { items, .. } => items.iter_mut().for_each(|x| substitute(x, point, inst, errs)),
        Val::Struct { fields, .. } => fields.iter_mut().for_each(|f| substitute(&mut f.value, point, inst, errs)),
        Val::Map(kv) => kv.iter_mut().for_each(|(_, x)| substitute(x, point, inst, errs)),
        Val::Some(x) => substitute(x, point, inst, errs),
        _ => {}
    }
}

/// The reference fields of a node value: those named like an input port of its kind.
fn port_fields<'a>(registry: &Registry, node: &'a mut Sv) -> Vec<(&'static crate::Port, &'a mut Sv)> {
    let Some(info) = node.struct_name().and_then(|(k, _)| registry.kind(k)) else { return Vec::new() };
    let Val::Struct { fields, .. } = &mut node.val else { return Vec::new() };
    fields.iter_mut().filter_map(|f| info.inputs.iter().find(|p| p.name == f.name).map(|p| (p, &mut f.value))).collect()
}

/// Inside a template: `"t"` / `"t.port"` naming a template node goes to the same point's instance.
fn rename_local_refs(registry: &Registry, node: &mut Sv, s: &Sweep, point: usize) {
    let local = |r: &str| -> Option<String> {
        let (base, port) = match r.split_once('.') {
            Some((b, p)) => (b, Some(p)),
            None => (r, None),
        };
        s.templates.iter().any(|(t, ..)| t == base).then(|| {
            let inst = s.instance(base, point);
            port.map_or(inst.clone(), |p| format!("{inst}.{p}"))
        })
    };
    for (_, v) in port_fields(registry, node) {
        let refs: Vec<&mut Sv> = match &mut v.val {
            Val::List(items) => items.iter_mut().collect(),
            _ => vec![v],
        };
        for r in refs {
            if let Some(new) = r.as_str().and_then(local) {
                r.val = Val::Str(new);
            }
        }
    }
}

/// All instance names that `r` (`"sweep/t"`, `"sweep/t.port"`, or with
/// `whole`, `"sweep"`) stands for; `None` if it names no sweep.
fn instances_of(sweeps: &[Sweep], r: &str, whole: bool) -> Option<Vec<String>> {
    if whole {
        if let Some(s) = sweeps.iter().find(|s| s.name == r) {
            return Some(
                (0..s.points.len()).flat_map(|p| s.templates.iter().map(move |(t, ..)| s.instance(t, p))).collect(),
            );
        }
    }
    let (sname, rest) = r.split_once('/')?;
    let s = sweeps.iter().find(|s| s.name == sname)?;
    let (t, port) = match rest.split_once('.') {
        Some((t, p)) => (t, Some(p)),
        None => (rest, None),
    };
    s.templates.iter().any(|(n, ..)| n == t).then(|| {
        (0..s.points.len())
            .map(|p| {
                let inst = s.instance(t, p);
                port.map_or(inst.clone(), |port| format!("{inst}.{port}"))
            })
            .collect()
    })
}

/// Outside a sweep's template, `"sweep/t"` becomes the list of its instances.
fn expand_outside_refs(
    registry: &Registry,
    node: &mut Sv,
    sweeps: &[Sweep],
    name: &str,
    refs: &mut usize,
    errs: &mut Vec<SweepError>,
) {
    for (port, v) in port_fields(registry, node) {
        if *refs > MAX_EXPANDED_REFS {
            return;
        }
        match &mut v.val {
            Val::List(items) => {
                let mut list = Vec::new();
                for it in std::mem::take(items) {
                    match it.as_str().and_then(|r| instances_of(sweeps, r, false)) {
                        Some(names) => {
                            *refs += names.len();
                            list.extend(names.into_iter().map(|n| Sv::new(Val::Str(n), it.span)))
                        }
                        None => list.push(it),
                    }
                }
                *items = list;
            }
            Val::Str(r) => {
                let Some(names) = instances_of(sweeps, r, false) else { continue };
                *refs += names.len();
                if names.len() == 1 {
                    v.val = Val::Str(names.into_iter().next().expect("one"));
                } else if port.many {
                    let span = v.span;
                    v.val = Val::List(names.into_iter().map(|n| Sv::new(Val::Str(n), span)).collect());
                } else {
                    errs.push((
                        Some(name.to_string()),
                        v.span,
                        format!(
                            "`{r}` stands for {} sweep instances, but input `{}` takes one reference",
                            names.len(),
                            port.name
                        ),
                    ));
                }
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_order_is_first_key_slowest() {
        let sv = crate::spanned::parse(r#"Sweep(grid: {"a": [1, 2], "b": [X, Y, Z]}, nodes: {"n": K()})"#).unwrap();
        let s = parse_sweep("s", &sv).unwrap();
        let names: Vec<String> = (0..s.points.len()).map(|p| s.instance("n", p)).collect();
        assert_eq!(
            names,
            ["s/n[a=1,b=X]", "s/n[a=1,b=Y]", "s/n[a=1,b=Z]", "s/n[a=2,b=X]", "s/n[a=2,b=Y]", "s/n[a=2,b=Z]"]
        );
    }

    #[test]
    fn substitution_of_whole_values_and_inside_strings() {
        let point = vec![
            ("rank".to_string(), Sv::new(Val::Int(8), Span::default())),
            ("m".to_string(), Sv::new(Val::Ident("Global".into()), Span::default())),
            ("t".to_string(), Sv::new(Val::Float(0.5), Span::default())),
        ];
        let mut v =
            crate::spanned::parse(r#"K(r: "$rank", m: "$m", p: "out-${m}-${rank}-${t}.png", keep: "$")"#).unwrap();
        let mut errs = Vec::new();
        substitute(&mut v, &point, "i", &mut errs);
        assert!(errs.is_empty(), "{errs:?}");
        assert_eq!(v.field("r").unwrap().value.val, Val::Int(8));
        assert_eq!(v.field("m").unwrap().value.val, Val::Ident("Global".into()));
        assert_eq!(v.field("p").unwrap().value.as_str(), Some("out-Global-8-0.5.png"));
        let mut bad = crate::spanned::parse(r#"K(r: "$rnk")"#).unwrap();
        substitute(&mut bad, &point, "i", &mut errs);
        assert_eq!(errs.len(), 1);
        assert!(errs[0].2.contains("unknown sweep variable `$rnk`"), "{}", errs[0].2);
    }
}
