//! Recipes: RON files naming nodes, their kinds, parameters and input
//! references, plus the requested outputs. Loading goes raw text → spanned
//! tree → upgraded to the current version → validated [`Graph`]; only the
//! validated graph reaches the planner. Every problem found is collected (not
//! just the first) and names the node and the recipe's line:column.
//!
//! Version 2 (current):
//! ```ron
//! Recipe(
//!     version: 2,
//!     nodes: {
//!         "gravel": LoadImage(path: "gravel.png"),
//!         "save": SaveImage(image: "gravel", path: "copy.png"),
//!     },
//!     outputs: ["save"],
//! )
//! ```
//! A field whose name is an input port of the kind is a reference
//! (`"node"` for its first output, `"node.port"`, or a list of those for a
//! `many` port); every other field is a parameter.
//!
//! Version 1 kept references apart, in an `inputs: { "port": "node.port" }`
//! map inside each node, and named the outputs `requested`.

use crate::node::FileInput;
use crate::registry::{ErasedParams, KindInfo, Registry};
use crate::spanned::{self, line_col, Field, Span, Sv, Val};
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::path::{Path, PathBuf};

/// The recipe format version this engine writes and reads natively.
pub const CURRENT_VERSION: i128 = 2;

/// One problem in a recipe.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RecipeError {
    /// The node concerned, if the problem is inside one.
    pub node: Option<String>,
    pub span: Span,
    /// 1-based.
    pub line: usize,
    /// 1-based, in characters.
    pub column: usize,
    pub message: String,
}

/// Everything wrong with one recipe file, in file order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RecipeErrors {
    pub file: PathBuf,
    /// The recipe text, for diagnostics that quote it.
    pub source: String,
    pub errors: Vec<RecipeError>,
}

impl fmt::Display for RecipeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.node {
            Some(n) => write!(f, "{}:{}: node `{n}`: {}", self.line, self.column, self.message),
            None => write!(f, "{}:{}: {}", self.line, self.column, self.message),
        }
    }
}

impl fmt::Display for RecipeErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.errors.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "{}:{e}", self.file.display())?;
        }
        Ok(())
    }
}

impl std::error::Error for RecipeErrors {}

/// A reference to an output: node index and port name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Source {
    pub node: usize,
    pub port: &'static str,
}

/// The sources bound to one input port, in recipe order.
#[derive(Clone, Debug)]
pub struct Binding {
    pub port: &'static str,
    /// The port is declared `named`: source names are part of the key.
    pub named: bool,
    pub sources: Vec<Source>,
}

/// A validated node.
#[derive(Debug)]
pub struct GraphNode {
    pub name: String,
    pub kind: &'static str,
    pub version: u32,
    pub outputs: &'static [crate::Port],
    /// Connected inputs, in the kind's port order.
    pub inputs: Vec<Binding>,
    /// Declared input files, resolved against the recipe's directory.
    pub files: Vec<(FileInput, PathBuf)>,
    /// The span of the node's kind name in the recipe.
    pub span: Span,
    pub(crate) params: Box<dyn ErasedParams>,
    pub(crate) canonical: Vec<u8>,
}

/// A validated recipe: nodes in file order, acyclic, every reference resolved.
#[derive(Debug)]
pub struct Graph {
    pub file: PathBuf,
    pub base_dir: PathBuf,
    pub nodes: Vec<GraphNode>,
    /// The requested outputs (node indices).
    pub outputs: Vec<usize>,
    /// The version the file was written in (before upgrading).
    pub source_version: i128,
}

impl Graph {
    pub fn index(&self, name: &str) -> Option<usize> {
        self.nodes.iter().position(|n| n.name == name)
    }

    /// Every file the recipe reads, including the recipe itself.
    pub fn watched_files(&self) -> Vec<PathBuf> {
        let mut v = vec![self.file.clone()];
        for n in &self.nodes {
            v.extend(n.files.iter().map(|(_, p)| p.clone()));
        }
        v
    }

    /// Node indices that `n` reads from directly.
    pub fn deps(&self, n: usize) -> impl Iterator<Item = usize> + '_ {
        self.nodes[n].inputs.iter().flat_map(|b| b.sources.iter().map(|s| s.node))
    }
}

struct Errs<'a> {
    src: &'a str,
    list: Vec<RecipeError>,
}

impl Errs<'_> {
    fn push(&mut self, node: Option<&str>, span: Span, message: impl Into<String>) {
        let (line, column) = line_col(self.src, span.start);
        self.list.push(RecipeError { node: node.map(String::from), span, line, column, message: message.into() });
    }
}

/// Reads and loads a recipe file.
pub fn load_file(registry: &Registry, path: &Path) -> Result<Graph, RecipeErrors> {
    match std::fs::read_to_string(path) {
        Ok(text) => load_str(registry, path, &text),
        Err(e) => Err(RecipeErrors {
            file: path.to_path_buf(),
            source: String::new(),
            errors: vec![RecipeError {
                node: None,
                span: Span::default(),
                line: 1,
                column: 1,
                message: format!("cannot read the recipe: {e}"),
            }],
        }),
    }
}

/// Loads recipe text; `path` names the file for messages and fixes the
/// directory that input paths are relative to.
pub fn load_str(registry: &Registry, path: &Path, text: &str) -> Result<Graph, RecipeErrors> {
    let mut errs = Errs { src: text, list: Vec::new() };
    let graph = load_inner(registry, path, text, &mut errs);
    match graph {
        Some(g) if errs.list.is_empty() => Ok(g),
        _ => {
            errs.list.sort_by_key(|e| e.span.start);
            Err(RecipeErrors { file: path.to_path_buf(), source: text.to_string(), errors: errs.list })
        }
    }
}

fn load_inner(registry: &Registry, path: &Path, text: &str, errs: &mut Errs) -> Option<Graph> {
    let mut root = match spanned::parse(text) {
        Ok(v) => v,
        Err(e) => {
            errs.push(None, e.span.unwrap_or_default(), format!("syntax error: {}", e.message));
            return None;
        }
    };
    if !matches!(root.val, Val::Struct { .. }) || root.struct_name().is_some_and(|(n, _)| n != "Recipe") {
        errs.push(None, root.span, "a recipe is `Recipe(version: .., nodes: {..}, outputs: [..])`");
        return None;
    }
    let version = match root.field("version").map(|f| &f.value) {
        Some(Sv { val: Val::Int(v), .. }) => *v,
        Some(other) => {
            errs.push(None, other.span, "`version` must be an integer");
            return None;
        }
        None => {
            errs.push(None, Span::new(root.span.start, root.span.start + 1), "the recipe has no `version` field");
            return None;
        }
    };
    if let Err((span, msg)) = upgrade(&mut root, version) {
        errs.push(None, span, msg);
        return None;
    }
    for (node, span, msg) in crate::sweep::expand(registry, &mut root) {
        errs.push(node.as_deref(), span, msg);
    }
    let base_dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
    let fields = root.fields().expect("checked struct");
    for f in fields {
        if !matches!(f.name.as_str(), "version" | "nodes" | "outputs") {
            errs.push(
                None,
                f.name_span,
                format!("unknown recipe field `{}` (expected version, nodes, outputs)", f.name),
            );
        }
    }

    // Nodes, in file order.
    let mut raw: Vec<(String, Span, &Sv)> = Vec::new();
    match root.field("nodes").map(|f| &f.value) {
        Some(Sv { val: Val::Map(entries), .. }) => {
            for (k, v) in entries {
                match k.as_str() {
                    Some(name) if raw.iter().any(|(n, ..)| n == name) => {
                        errs.push(Some(name), k.span, "a node of this name is already defined")
                    }
                    Some("") => errs.push(None, k.span, "a node name must not be empty"),
                    Some(name) => raw.push((name.to_string(), k.span, v)),
                    None => errs.push(None, k.span, "a node name must be a string"),
                }
            }
        }
        Some(other) => errs.push(None, other.span, "`nodes` must be a map `{ \"name\": Kind(..), .. }`"),
        None => errs.push(None, Span::new(root.span.start, root.span.start + 1), "the recipe has no `nodes` field"),
    }
    let names: BTreeMap<&str, usize> = raw.iter().enumerate().map(|(i, (n, ..))| (n.as_str(), i)).collect();

    // First pass: kinds, so references can check output ports and types.
    let kinds: Vec<Option<&KindInfo>> = raw
        .iter()
        .map(|(name, nspan, v)| match v.struct_name() {
            Some((kind, kspan)) => match registry.kind(kind) {
                Some(info) => Some(info),
                None => {
                    let known: Vec<&str> = registry.kinds().map(|k| k.kind).collect();
                    errs.push(Some(name), kspan, format!("unknown node kind `{kind}` (known: {})", known.join(", ")));
                    None
                }
            },
            None => {
                errs.push(Some(name), v.span.min_start(*nspan), "a node must be written `Kind(field: value, ..)`");
                None
            }
        })
        .collect();

    let mut nodes = Vec::new();
    for (i, (name, _, v)) in raw.iter().enumerate() {
        let Some(info) = kinds[i] else { continue };
        let kspan = v.struct_name().map(|(_, s)| s).unwrap_or(v.span);
        let Some(fields) = v.fields() else {
            errs.push(Some(name), v.span, "node fields must be named: `Kind(field: value, ..)`");
            continue;
        };
        let mut inputs = Vec::new();
        let mut param_fields: Vec<Field> = Vec::new();
        let mut input_fields: BTreeMap<&str, &Field> = BTreeMap::new();
        for f in fields {
            match info.inputs.iter().find(|p| p.name == f.name) {
                Some(p) => {
                    input_fields.insert(p.name, f);
                }
                None => param_fields.push(f.clone()),
            }
        }
        for port in info.inputs {
            let Some(f) = input_fields.get(port.name) else {
                if !port.optional {
                    errs.push(
                        Some(name),
                        kspan,
                        format!("missing required input `{}` ({})", port.name, port.types.join(" or ")),
                    );
                }
                continue;
            };
            let refs: Vec<&Sv> = match (&f.value.val, port.many) {
                (Val::Str(_), _) => vec![&f.value],
                (Val::List(items), true) => items.iter().collect(),
                (_, true) => {
                    errs.push(Some(name), f.value.span, format!("input `{}` takes a list of references", port.name));
                    continue;
                }
                _ => {
                    errs.push(
                        Some(name),
                        f.value.span,
                        format!("input `{}` takes a reference \"node\" or \"node.port\"", port.name),
                    );
                    continue;
                }
            };
            let mut sources = Vec::new();
            for r in refs {
                let Some(s) = r.as_str() else {
                    errs.push(Some(name), r.span, "a reference must be a string \"node\" or \"node.port\"");
                    continue;
                };
                let (target, out_port) = match names.get(s) {
                    Some(&t) => (t, None),
                    None => match s.rsplit_once('.') {
                        Some((n, p)) if names.contains_key(n) => (names[n], Some(p)),
                        _ => {
                            errs.push(Some(name), r.span, format!("reference to an undefined node `{s}`"));
                            continue;
                        }
                    },
                };
                let Some(tinfo) = kinds[target] else { continue };
                let out = match out_port {
                    None => tinfo.outputs.first(),
                    Some(p) => tinfo.outputs.iter().find(|o| o.name == p),
                };
                let Some(out) = out else {
                    let have: Vec<&str> = tinfo.outputs.iter().map(|o| o.name).collect();
                    errs.push(
                        Some(name),
                        r.span,
                        match out_port {
                            Some(p) => format!(
                                "node `{}` ({}) has no output `{p}` (outputs: {})",
                                raw[target].0,
                                tinfo.kind,
                                have.join(", ")
                            ),
                            None => format!("node `{}` ({}) has no outputs", raw[target].0, tinfo.kind),
                        },
                    );
                    continue;
                };
                let ty = out.types.first().copied().unwrap_or("?");
                if !port.types.iter().any(|t| *t == ty || *t == "*") {
                    errs.push(
                        Some(name),
                        r.span,
                        format!(
                            "type mismatch: input `{}` takes {}, but `{s}` is {ty}",
                            port.name,
                            port.types.join(" or ")
                        ),
                    );
                    continue;
                }
                sources.push(Source { node: target, port: out.name });
            }
            inputs.push(Binding { port: port.name, named: port.named, sources });
        }

        // Parameters: a struct value holding only the parameter fields.
        let psv = Sv::new(Val::Struct { name: None, fields: param_fields.clone() }, v.span);
        let params = match registry.erased(info.kind).expect("kind exists").parse(&psv) {
            Ok(p) => p,
            Err(e) => {
                let mut msg = e.message;
                if !info.params.is_empty() && msg.starts_with("unknown field") {
                    let ports: Vec<&str> = info.inputs.iter().map(|p| p.name).collect();
                    if !ports.is_empty() {
                        msg = format!("{msg}; inputs: {}", ports.join(", "));
                    }
                }
                errs.push(Some(name), e.span.unwrap_or(kspan), format!("{}: {msg}", info.kind));
                continue;
            }
        };
        let field_span = |field: &str| param_fields.iter().find(|f| f.name == field).map(|f| f.value.span);
        if let Err(e) = params.check() {
            let span = e.field.as_deref().and_then(field_span).unwrap_or(kspan);
            let msg = match &e.field {
                Some(f) => format!("`{f}`: {}", e.message),
                None => e.message.clone(),
            };
            errs.push(Some(name), span, msg);
        }
        for (port, msg) in crate::prune::drop_unused_inputs(params.as_ref(), &mut inputs) {
            let span = input_fields.get(port).map(|f| f.value.span).unwrap_or(kspan);
            errs.push(Some(name), span, format!("input `{port}`: {msg}"));
        }
        let mut files = Vec::new();
        for fi in params.files() {
            let resolved = base_dir.join(&fi.path);
            if !resolved.is_file() {
                let span = field_span(&fi.field).unwrap_or(kspan);
                errs.push(Some(name), span, format!("input file {} does not exist", resolved.display()));
            }
            files.push((fi, resolved));
        }
        let canonical = match params.canonical() {
            Ok(c) => c,
            Err(e) => {
                errs.push(Some(name), kspan, e.to_string());
                continue;
            }
        };
        nodes.push((
            i,
            GraphNode {
                name: name.clone(),
                kind: info.kind,
                version: info.version,
                outputs: info.outputs,
                inputs,
                files,
                span: kspan,
                params,
                canonical,
            },
        ));
    }

    // Requested outputs.
    let mut outputs = Vec::new();
    match root.field("outputs").map(|f| &f.value) {
        Some(Sv { val: Val::List(items), span }) => {
            if items.is_empty() {
                errs.push(None, *span, "`outputs` lists no node");
            }
            for it in items {
                match it.as_str() {
                    Some(s) => match names.get(s).or_else(|| s.rsplit_once('.').and_then(|(n, _)| names.get(n))) {
                        Some(&i) => outputs.push(i),
                        None => errs.push(None, it.span, format!("requested output `{s}` is not a node")),
                    },
                    None => errs.push(None, it.span, "an output must be a node name string"),
                }
            }
        }
        Some(other) => errs.push(None, other.span, "`outputs` must be a list of node names"),
        None => errs.push(None, Span::new(root.span.start, root.span.start + 1), "the recipe has no `outputs` field"),
    }

    if !errs.list.is_empty() || nodes.len() != raw.len() {
        return None;
    }
    let nodes: Vec<GraphNode> = nodes.into_iter().map(|(_, n)| n).collect();
    let graph = Graph { file: path.to_path_buf(), base_dir, nodes, outputs, source_version: version };
    for cycle in cycles(&graph) {
        let first = cycle[0];
        let names: Vec<&str> = cycle.iter().chain([&first]).map(|&i| graph.nodes[i].name.as_str()).collect();
        errs.push(Some(&graph.nodes[first].name), graph.nodes[first].span, format!("cycle: {}", names.join(" -> ")));
    }
    if errs.list.is_empty() {
        Some(graph)
    } else {
        None
    }
}

trait MinStart {
    fn min_start(self, other: Span) -> Span;
}
impl MinStart for Span {
    fn min_start(self, other: Span) -> Span {
        if other.start < self.start {
            other
        } else {
            self
        }
    }
}

/// Strongly connected components with more than one node, or a self loop,
/// each as node indices in file order starting at its first node.
fn cycles(g: &Graph) -> Vec<Vec<usize>> {
    let mut pg = petgraph::graph::DiGraph::<usize, ()>::new();
    let idx: Vec<_> = (0..g.nodes.len()).map(|i| pg.add_node(i)).collect();
    for i in 0..g.nodes.len() {
        for d in g.deps(i) {
            pg.add_edge(idx[d], idx[i], ());
        }
    }
    let mut out = Vec::new();
    for scc in petgraph::algo::tarjan_scc(&pg) {
        let mut nodes: Vec<usize> = scc.iter().map(|n| pg[*n]).collect();
        nodes.sort_unstable();
        let self_loop = nodes.len() == 1 && g.deps(nodes[0]).any(|d| d == nodes[0]);
        if nodes.len() > 1 || self_loop {
            // Order the cycle along its edges, starting at its first node in the file.
            let set: BTreeSet<usize> = nodes.iter().copied().collect();
            let mut path = vec![nodes[0]];
            let mut seen = BTreeSet::from([nodes[0]]);
            let mut cur = nodes[0];
            while let Some(next) =
                (0..g.nodes.len()).find(|&m| set.contains(&m) && !seen.contains(&m) && g.deps(m).any(|d| d == cur))
            {
                path.push(next);
                seen.insert(next);
                cur = next;
            }
            out.push(path);
        }
    }
    out.sort();
    out
}

/// Upgrades a recipe tree from `version` to [`CURRENT_VERSION`], one step at
/// a time. Spans are kept, so errors still point into the original file.
fn upgrade(root: &mut Sv, version: i128) -> Result<(), (Span, String)> {
    let vspan = root.field("version").map(|f| f.value.span).unwrap_or_default();
    if version > CURRENT_VERSION {
        return Err((
            vspan,
            format!("recipe version {version} is newer than this meso understands ({CURRENT_VERSION})"),
        ));
    }
    if version < 1 {
        return Err((vspan, format!("unknown recipe version {version} (versions 1 to {CURRENT_VERSION} exist)")));
    }
    let mut v = version;
    while v < CURRENT_VERSION {
        match v {
            1 => upgrade_1_to_2(root)?,
            _ => unreachable!("every version below the current one has a step"),
        }
        v += 1;
    }
    Ok(())
}

/// Version 1 → 2: a node's `inputs: {"port": ref}` map becomes fields of the
/// node itself, and `requested` is renamed `outputs`.
fn upgrade_1_to_2(root: &mut Sv) -> Result<(), (Span, String)> {
    let Val::Struct { fields, .. } = &mut root.val else { unreachable!("checked struct") };
    for f in fields.iter_mut() {
        if f.name == "requested" {
            f.name = "outputs".into();
        }
        if f.name == "nodes" {
            let Val::Map(entries) = &mut f.value.val else { continue };
            for (_, node) in entries.iter_mut() {
                let Val::Struct { fields: nf, .. } = &mut node.val else { continue };
                let Some(pos) = nf.iter().position(|x| x.name == "inputs") else { continue };
                let inputs = nf.remove(pos);
                let Val::Map(refs) = inputs.value.val else {
                    return Err((inputs.value.span, "version 1 `inputs` must be a map { \"port\": \"node\" }".into()));
                };
                for (k, v) in refs {
                    let Some(port) = k.as_str() else {
                        return Err((k.span, "an input port name must be a string".into()));
                    };
                    nf.push(Field { name: port.to_string(), name_span: k.span, value: v });
                }
            }
        }
    }
    Ok(())
}
