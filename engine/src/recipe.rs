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

use crate::node::{FileInput, FileOutput};
use crate::registry::{ErasedParams, KindInfo, Registry};
use crate::spanned::{self, line_col, Field, Span, Sv, Val};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;
use std::path::{Path, PathBuf};

/// The recipe format version this engine writes and reads natively.
pub const CURRENT_VERSION: i128 = 2;

/// Recipe files larger than this are refused before reading (a recipe is
/// text a person writes; a generated one of 100,000 nodes is ~10 MB).
pub const MAX_RECIPE_BYTES: u64 = 256 << 20;

/// Longest message kept per error, so a huge value quoted in a message
/// cannot make the error output huge.
const MAX_MESSAGE_CHARS: usize = 1000;

/// `s` cut to at most `max` characters, saying how much was left out.
pub fn truncate(s: &str, max: usize) -> String {
    match s.char_indices().nth(max) {
        None => s.to_string(),
        Some((cut, _)) => format!("{}... ({} bytes in all)", &s[..cut], s.len()),
    }
}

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
    /// Declared output files, normalized, relative to the output directory.
    pub writes: Vec<(FileOutput, PathBuf)>,
    /// The span of the node's kind name in the recipe.
    pub span: Span,
    /// Where each parameter's value is in the recipe, for later errors.
    pub(crate) param_spans: HashMap<String, Span>,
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
    /// The recipe text, for errors found after loading.
    pub(crate) source: std::sync::Arc<str>,
}

impl Graph {
    pub fn index(&self, name: &str) -> Option<usize> {
        self.nodes.iter().position(|n| n.name == name)
    }

    /// The checks of the declared output files that need the output
    /// directory: no symbolic link on the way below it, and no file the
    /// recipe reads (the recipe itself included) among them, since writing
    /// it would destroy an input and, under `meso watch`, rebuild forever.
    pub fn check_outputs(&self, out_dir: &Path) -> Result<(), RecipeErrors> {
        let mut errs = Errs { src: &self.source, list: Vec::new(), more: 0 };
        let canon = |p: &Path| p.canonicalize().unwrap_or_else(|_| crate::outpath::resolved(Path::new("."), p));
        let mut read: HashMap<PathBuf, String> = HashMap::new();
        read.insert(canon(&self.file), "the recipe itself".to_string());
        for n in &self.nodes {
            for (_, p) in &n.files {
                read.entry(canon(p)).or_insert_with(|| format!("an input of node `{}`", n.name));
            }
        }
        // writes share directories: resolve each directory once
        let mut dirs: HashMap<PathBuf, (Option<PathBuf>, PathBuf)> = HashMap::new();
        for n in &self.nodes {
            for (fo, rel) in &n.writes {
                let span = n.param_spans.get(&fo.field).copied().unwrap_or(n.span);
                let parent = rel.parent().unwrap_or(Path::new("")).to_path_buf();
                let (dir_link, dir_resolved) = dirs
                    .entry(parent.clone())
                    .or_insert_with(|| {
                        (
                            crate::outpath::symlink_on_the_way(out_dir, &parent),
                            crate::outpath::resolved(out_dir, &parent),
                        )
                    })
                    .clone();
                let file_link = || {
                    let p = out_dir.join(rel);
                    std::fs::symlink_metadata(&p).is_ok_and(|m| m.file_type().is_symlink()).then_some(p)
                };
                if let Some(link) = dir_link.or_else(file_link) {
                    errs.push(
                        Some(&n.name),
                        span,
                        format!(
                            "`{}`: output {} goes through the symbolic link {}",
                            fo.field,
                            shown(rel),
                            link.display()
                        ),
                    );
                    continue;
                }
                let target = dir_resolved.join(rel.file_name().unwrap_or_default());
                if let Some(what) = read.get(&target) {
                    errs.push(
                        Some(&n.name),
                        span,
                        format!("`{}`: output {} would overwrite {what}", fo.field, out_dir.join(rel).display()),
                    );
                }
            }
        }
        if errs.list.is_empty() {
            Ok(())
        } else {
            errs.list.sort_by_key(|e| e.span.start);
            Err(RecipeErrors { file: self.file.clone(), source: self.source.to_string(), errors: errs.list })
        }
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
    /// Errors past [`MAX_ERRORS`], counted, not kept.
    more: usize,
}

/// At most this many errors are kept per recipe; the rest are counted.
const MAX_ERRORS: usize = 200;

impl Errs<'_> {
    fn push(&mut self, node: Option<&str>, span: Span, message: impl Into<String>) {
        if self.list.len() >= MAX_ERRORS {
            self.more += 1;
            return;
        }
        let (line, column) = self.line_col(span.start);
        let message = truncate(&message.into(), MAX_MESSAGE_CHARS);
        self.list.push(RecipeError { node: node.map(shown_name), span, line, column, message });
    }

    /// Line and column, counted from the previous error's position when
    /// errors come in file order (they mostly do), so many errors in a long
    /// file do not rescan it from the start each time.
    fn line_col(&self, offset: usize) -> (usize, usize) {
        match self.list.last() {
            Some(prev) if prev.span.start <= offset && offset <= self.src.len() => {
                let from = prev.span.start.min(self.src.len());
                if !self.src.is_char_boundary(from) || !self.src.is_char_boundary(offset) {
                    return line_col(self.src, offset);
                }
                let between = &self.src[from..offset];
                match between.rfind('\n') {
                    Some(i) => (prev.line + between.matches('\n').count(), between[i + 1..].chars().count() + 1),
                    None => (prev.line, prev.column + between.chars().count()),
                }
            }
            _ => line_col(self.src, offset),
        }
    }
}

/// A node name for messages: control characters (terminal escapes) shown
/// escaped, long names cut.
fn shown_name(name: &str) -> String {
    let escaped: String = name
        .chars()
        .flat_map(|c| if c.is_control() { c.escape_default().collect::<Vec<_>>() } else { vec![c] })
        .collect();
    truncate(&escaped, 200)
}

fn shown(p: &Path) -> String {
    crate::outpath::shown(p)
}

/// Reads and loads a recipe file.
pub fn load_file(registry: &Registry, path: &Path) -> Result<Graph, RecipeErrors> {
    match crate::fsutil::read_text_bounded(path, MAX_RECIPE_BYTES) {
        Ok(text) => load_str(registry, path, &text),
        Err(e) => Err(RecipeErrors {
            file: path.to_path_buf(),
            source: String::new(),
            errors: vec![RecipeError {
                node: None,
                span: Span::default(),
                line: 1,
                column: 1,
                message: format!("cannot load the recipe: {e}"),
            }],
        }),
    }
}

/// Loads recipe text; `path` names the file for messages and fixes the
/// directory that input paths are relative to.
pub fn load_str(registry: &Registry, path: &Path, text: &str) -> Result<Graph, RecipeErrors> {
    let mut errs = Errs { src: text, list: Vec::new(), more: 0 };
    let graph = load_inner(registry, path, text, &mut errs);
    match graph {
        Some(g) if errs.list.is_empty() => Ok(g),
        _ => {
            errs.list.sort_by_key(|e| e.span.start);
            if errs.more > 0 {
                let last = errs.list.last().cloned().expect("errors were kept before any was counted");
                errs.list.push(RecipeError {
                    message: format!("... and {} more errors", errs.more),
                    node: None,
                    ..last
                });
            }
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
    let mut seen: HashSet<&str> = HashSet::new();
    match root.field("nodes").map(|f| &f.value) {
        Some(Sv { val: Val::Map(entries), .. }) => {
            for (k, v) in entries {
                match k.as_str() {
                    Some(name) if !seen.insert(name) => {
                        errs.push(Some(name), k.span, "a node of this name is already defined")
                    }
                    Some("") => errs.push(None, k.span, "a node name must not be empty"),
                    Some(name) if name.chars().any(char::is_control) => errs.push(
                        Some(name),
                        k.span,
                        "a node name must not contain control characters (they would reach the terminal raw)",
                    ),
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
    let mut written_by: HashMap<PathBuf, String> = HashMap::new();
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
                            errs.push(
                                Some(name),
                                r.span,
                                format!("reference to an undefined node `{}`", shown_name(s)),
                            );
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
                                "node `{}` ({}) has no output `{}` (outputs: {})",
                                raw[target].0,
                                tinfo.kind,
                                shown_name(p),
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
                            "type mismatch: input `{}` takes {}, but `{}` is {ty}",
                            port.name,
                            port.types.join(" or "),
                            shown_name(s)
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
            let span = field_span(&fi.field).unwrap_or(kspan);
            if let Err(why) = crate::fsutil::regular_file(&resolved) {
                errs.push(Some(name), span, format!("input file {} {why}", shown(&resolved)));
                files.push((fi, resolved));
                continue;
            }
            match params.file_members(&fi, &resolved) {
                Ok(members) => {
                    for m in members {
                        if let Err(why) = crate::fsutil::regular_file(&m) {
                            errs.push(Some(name), span, format!("{}: member {} {why}", shown(&fi.path), shown(&m)));
                        }
                        files.push((FileInput { field: fi.field.clone(), path: m.clone() }, m));
                    }
                }
                Err(e) => errs.push(Some(name), span, format!("{}: {e}", shown(&fi.path))),
            }
            files.push((fi, resolved));
        }
        let mut writes = Vec::new();
        for fo in params.output_files() {
            let span = field_span(&fo.field).unwrap_or(kspan);
            match crate::outpath::relative(&fo.path) {
                Ok(rel) => match written_by.get(&rel) {
                    Some(other) => errs.push(
                        Some(name),
                        span,
                        format!("`{}`: node `{other}` writes {} too", fo.field, shown(&rel)),
                    ),
                    None => {
                        written_by.insert(rel.clone(), name.clone());
                        writes.push((fo, rel));
                    }
                },
                Err(e) => errs.push(Some(name), span, format!("`{}`: output path {e}", fo.field)),
            }
        }
        let param_spans: HashMap<String, Span> = param_fields.iter().map(|f| (f.name.clone(), f.value.span)).collect();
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
                writes,
                param_spans,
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
                    Some(s) => match requested_output(s, &names, &kinds) {
                        Ok(i) => outputs.push(i),
                        Err(msg) => errs.push(None, it.span, msg),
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
    let graph = Graph {
        file: path.to_path_buf(),
        base_dir,
        nodes,
        outputs,
        source_version: version,
        source: std::sync::Arc::from(text),
    };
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

/// The node `s` (`"node"` or `"node.port"`) names in `outputs`.
fn requested_output(s: &str, names: &BTreeMap<&str, usize>, kinds: &[Option<&KindInfo>]) -> Result<usize, String> {
    if let Some(&i) = names.get(s) {
        return Ok(i);
    }
    let not_a_node = || format!("requested output `{}` is not a node", shown_name(s));
    let (n, port) = s.rsplit_once('.').ok_or_else(not_a_node)?;
    let &i = names.get(n).ok_or_else(not_a_node)?;
    match kinds[i] {
        Some(info) if !info.outputs.iter().any(|o| o.name == port) => {
            let have: Vec<&str> = info.outputs.iter().map(|o| o.name).collect();
            Err(format!(
                "requested output `{}`: node `{n}` ({}) has no output `{}` (outputs: {})",
                shown_name(s),
                info.kind,
                shown_name(port),
                have.join(", ")
            ))
        }
        _ => Ok(i),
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
/// each as one cycle through it: node indices along the edges, starting at
/// its first node in the file. Iterative (a recipe may be a chain of a
/// million nodes) and linear in nodes plus references.
fn cycles(g: &Graph) -> Vec<Vec<usize>> {
    let n = g.nodes.len();
    // users[d]: nodes that read from d (edges d -> user).
    let mut users: Vec<Vec<usize>> = vec![Vec::new(); n];
    for i in 0..n {
        for d in g.deps(i) {
            users[d].push(i);
        }
    }
    let mut out = Vec::new();
    for scc in strongly_connected(&users) {
        let first = *scc.iter().min().expect("components are not empty");
        if scc.len() == 1 && !users[first].contains(&first) {
            continue;
        }
        out.push(cycle_through(first, &scc, &users));
    }
    out.sort();
    out
}

/// Tarjan's strongly connected components with an explicit stack.
fn strongly_connected(succ: &[Vec<usize>]) -> Vec<Vec<usize>> {
    const UNSEEN: usize = usize::MAX;
    let n = succ.len();
    let mut index = vec![UNSEEN; n];
    let mut low = vec![0; n];
    let mut on_stack = vec![false; n];
    let mut stack = Vec::new();
    let mut comps = Vec::new();
    let mut next = 0;
    // (node, position in its successor list)
    let mut call: Vec<(usize, usize)> = Vec::new();
    for root in 0..n {
        if index[root] != UNSEEN {
            continue;
        }
        call.push((root, 0));
        index[root] = next;
        low[root] = next;
        next += 1;
        stack.push(root);
        on_stack[root] = true;
        while let Some(&mut (v, ref mut pos)) = call.last_mut() {
            if let Some(&w) = succ[v].get(*pos) {
                *pos += 1;
                if index[w] == UNSEEN {
                    index[w] = next;
                    low[w] = next;
                    next += 1;
                    stack.push(w);
                    on_stack[w] = true;
                    call.push((w, 0));
                } else if on_stack[w] {
                    low[v] = low[v].min(index[w]);
                }
                continue;
            }
            call.pop();
            if let Some(&(parent, _)) = call.last() {
                low[parent] = low[parent].min(low[v]);
            }
            if low[v] == index[v] {
                let mut comp = Vec::new();
                loop {
                    let w = stack.pop().expect("v is on the stack");
                    on_stack[w] = false;
                    comp.push(w);
                    if w == v {
                        break;
                    }
                }
                comps.push(comp);
            }
        }
    }
    comps
}

/// A shortest cycle from `first` back to itself inside the component (breadth first).
fn cycle_through(first: usize, comp: &[usize], succ: &[Vec<usize>]) -> Vec<usize> {
    let inside: HashSet<usize> = comp.iter().copied().collect();
    let mut parent: HashMap<usize, usize> = HashMap::new();
    let mut queue = std::collections::VecDeque::from([first]);
    while let Some(v) = queue.pop_front() {
        for &w in &succ[v] {
            if w == first {
                let mut path = vec![v];
                let mut cur = v;
                while cur != first {
                    cur = parent[&cur];
                    path.push(cur);
                }
                path.reverse();
                return path;
            }
            if inside.contains(&w) && !parent.contains_key(&w) {
                parent.insert(w, v);
                queue.push_back(w);
            }
        }
    }
    vec![first]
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_of_a_million_node_ring_are_found_without_recursion() {
        let n = 1_000_000;
        // a chain 0 -> 1 -> .. -> n-1, closed into a ring by n-1 -> 0
        let mut succ: Vec<Vec<usize>> = (0..n).map(|i| vec![i + 1]).collect();
        succ[n - 1] = vec![];
        assert_eq!(strongly_connected(&succ).len(), n, "an open chain has only singleton components");
        succ[n - 1] = vec![0];
        let comps = strongly_connected(&succ);
        assert_eq!(comps.len(), 1);
        assert_eq!(comps[0].len(), n);
        let cycle = cycle_through(0, &comps[0], &succ);
        assert_eq!(cycle.len(), n);
        assert!(cycle.windows(2).all(|w| w[1] == w[0] + 1));
    }

    #[test]
    fn the_shortest_cycle_through_the_first_node_is_reported() {
        // 0 -> 1 -> 2 -> 0 and 0 -> 3 -> 0, plus 4 alone and 5 -> 5
        let succ = vec![vec![1, 3], vec![2], vec![0], vec![0], vec![], vec![5]];
        let mut comps = strongly_connected(&succ);
        comps.iter_mut().for_each(|c| c.sort_unstable());
        comps.sort();
        assert_eq!(comps, vec![vec![0, 1, 2, 3], vec![4], vec![5]]);
        assert_eq!(cycle_through(0, &comps[0], &succ), vec![0, 3]);
        assert_eq!(cycle_through(5, &comps[2], &succ), vec![5]);
    }

    #[test]
    fn messages_are_cut_and_names_escaped() {
        let long = "x".repeat(5000);
        let t = truncate(&long, 100);
        assert!(t.len() < 200 && t.ends_with("(5000 bytes in all)"), "{t}");
        assert_eq!(truncate("short", 100), "short");
        assert_eq!(shown_name("a\u{1b}[31mb"), "a\\u{1b}[31mb");
    }
}
