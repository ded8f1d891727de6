//! How a domain crate plugs node kinds into the engine: the typed [`Node`]
//! trait (a kind is a parameter struct plus a `run` function), the ports it
//! declares, and the [`Ctx`] a run gets its inputs, outputs, progress and
//! limits through.

use crate::data::{Data, Value};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Debug;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A declared input or output of a node kind.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Port {
    /// Field name in the recipe (inputs) or the `.port` suffix of a reference (outputs).
    pub name: &'static str,
    /// Accepted type names (inputs: any of them; outputs: exactly one).
    pub types: &'static [&'static str],
    /// Inputs only: the recipe may leave it out.
    pub optional: bool,
    /// Inputs only: takes a list of references (e.g. several BTFs to blend).
    pub many: bool,
    /// Inputs only: the node sees the names of the nodes bound to it
    /// ([`Ctx::input_names`]), so the names are part of its cache key (a
    /// report that labels rows by node must re-run when a node is renamed).
    pub named: bool,
    pub doc: &'static str,
}

impl Port {
    pub const fn new(name: &'static str, types: &'static [&'static str], doc: &'static str) -> Self {
        Self { name, types, optional: false, many: false, named: false, doc }
    }
    pub const fn optional(self) -> Self {
        Self { optional: true, ..self }
    }
    pub const fn many(self) -> Self {
        Self { many: true, ..self }
    }
    pub const fn named(self) -> Self {
        Self { named: true, ..self }
    }
}

/// An error a node reports while running. The engine adds the node name.
/// Like `anyhow::Error` it does not implement `std::error::Error` itself, so
/// that every library error converts into it with `?`.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeError {
    pub message: String,
}

impl std::fmt::Display for NodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl NodeError {
    pub fn new(message: impl Into<String>) -> Self {
        Self { message: message.into() }
    }
}

/// Any displayable error converts, so adapters can use `?` on library errors.
impl<E: std::error::Error> From<E> for NodeError {
    fn from(e: E) -> Self {
        NodeError::new(e.to_string())
    }
}

/// A parameter problem found at load time, before anything runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParamError {
    /// The field as spelled in the recipe, if the problem is with one field.
    pub field: Option<String>,
    pub message: String,
}

impl ParamError {
    pub fn field(field: &str, message: impl Into<String>) -> Self {
        Self { field: Some(field.to_string()), message: message.into() }
    }
    pub fn whole(message: impl Into<String>) -> Self {
        Self { field: None, message: message.into() }
    }
}

/// A file a node reads, declared at load time so the engine can check it
/// exists, hash its content into the cache key and watch it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FileInput {
    /// The parameter field that names the file (for error messages).
    pub field: String,
    /// As written in the recipe; resolved against the recipe's directory.
    pub path: PathBuf,
}

/// A file a node writes, declared at load time so the engine can refuse a
/// path that leaves the output directory, is written by two nodes, or is a
/// file the recipe reads.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FileOutput {
    /// The parameter field that names the file (for error messages).
    pub field: String,
    /// Relative to the output directory, as the node will pass it to [`Ctx::write_file`].
    pub path: PathBuf,
}

impl FileOutput {
    pub fn new(field: &str, path: impl Into<PathBuf>) -> Self {
        Self { field: field.to_string(), path: path.into() }
    }
}

/// A node kind. Implement it on a unit struct and register it with
/// [`crate::Registry::register`].
pub trait Node: Send + Sync + 'static {
    /// The kind as written in recipes, e.g. `"Synth"`.
    const KIND: &'static str;
    /// Bump when the output for the same parameters and inputs changes; it is
    /// part of every cache key.
    const VERSION: u32;
    /// One line for `meso nodes`.
    const DOC: &'static str;
    const INPUTS: &'static [Port];
    const OUTPUTS: &'static [Port];
    /// Parameters as written in the recipe; use `#[serde(deny_unknown_fields)]`
    /// and `#[serde(default)]` for optional ones. Serialized canonically into
    /// the cache key, so avoid `HashMap`.
    type Params: DeserializeOwned + Serialize + Debug + Send + Sync + 'static;

    /// Range and consistency checks at load time.
    fn check(_params: &Self::Params) -> Result<(), ParamError> {
        Ok(())
    }

    /// Files read by the node.
    fn files(_params: &Self::Params) -> Vec<FileInput> {
        Vec::new()
    }

    /// Files that the declared input `file` (found at `resolved`) names in
    /// turn and the node reads too, e.g. the images of an image-stack
    /// manifest, resolved like `resolved`. They join the cache key and the
    /// watch set like declared files; an `Err` is a recipe error at the field.
    fn file_members(_params: &Self::Params, _file: &FileInput, _resolved: &Path) -> Result<Vec<PathBuf>, String> {
        Ok(Vec::new())
    }

    /// Files the node writes under the output directory (every path it will
    /// give [`Ctx::write_file`]). Checked at load time: relative, without
    /// `..`, not written by another node, not read by the recipe.
    fn output_files(_params: &Self::Params) -> Vec<FileOutput> {
        Vec::new()
    }

    /// Values of input `port` these parameters never read, as indices into
    /// the `bound` references the recipe gives (a single reference is index
    /// 0). The engine drops them from the graph at load time, so whatever
    /// only they need is left out: never computed, never loaded (e.g. a blend
    /// input whose weight is below a threshold). The node then sees the kept
    /// values only, in recipe order, and must derive the same indices from
    /// its parameters to tell them apart. An `Err` is a recipe error at that
    /// input (e.g. `bound` differs from the length of a parameter list).
    fn unused_inputs(_params: &Self::Params, _port: &str, _bound: usize) -> Result<Vec<usize>, String> {
        Ok(Vec::new())
    }

    /// Does the work: read inputs from `ctx`, set every output.
    fn run(params: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError>;

    /// Input ports that accept a file-backed value (one whose type has a
    /// [`crate::Registry::register_file_decoder`] decoder, reading its cache
    /// object on demand), because the node reads them through a trait
    /// rather than downcasting to the in-memory type. Others always get the
    /// value decoded into memory.
    const FILE_BACKED_INPUTS: &'static [&'static str] = &[];

    /// Peak bytes the node allocates while running (outputs and scratch,
    /// beyond its inputs), stated from its parameters and the sizes of its
    /// inputs before it runs. The scheduler runs nodes in parallel only
    /// while their estimates fit the memory budget. The default, 0, says
    /// "small"; large nodes should override it.
    fn memory_estimate(_params: &Self::Params, _inputs: &InputSizes) -> u64 {
        0
    }
}

/// Sizes of a node's input values in bytes, per input port in binding
/// order, for [`Node::memory_estimate`]: what a value holds in memory when
/// loaded, else the length of its cached encoding.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct InputSizes(pub BTreeMap<String, Vec<u64>>);

impl InputSizes {
    /// The sizes bound to `port` (empty if unconnected).
    pub fn port(&self, port: &str) -> &[u64] {
        self.0.get(port).map(Vec::as_slice).unwrap_or(&[])
    }
    /// Sum over every input.
    pub fn total(&self) -> u64 {
        self.0.values().flatten().fold(0u64, |a, &b| a.saturating_add(b))
    }
}

/// Receives progress from long nodes; the CLI draws bars from it.
pub trait Progress: Send + Sync {
    /// `done` of `total` units of work of node `node` (a label may say what).
    fn update(&self, node: &str, done: u64, total: u64, label: &str);
}

/// Progress that goes nowhere.
pub struct NoProgress;

impl Progress for NoProgress {
    fn update(&self, _: &str, _: u64, _: u64, _: &str) {}
}

/// What a running node sees.
pub struct Ctx {
    pub(crate) node: String,
    pub(crate) inputs: BTreeMap<String, Vec<Value>>,
    /// Source node names per input port, for ports declared `named`.
    pub(crate) names: BTreeMap<String, Vec<String>>,
    pub(crate) outputs: BTreeMap<String, Value>,
    pub(crate) written: Vec<PathBuf>,
    pub(crate) base_dir: PathBuf,
    pub(crate) out_dir: PathBuf,
    pub(crate) memory_budget: u64,
    pub(crate) progress: Arc<dyn Progress>,
}

impl Ctx {
    /// A context outside any graph, for running nodes directly in tests and examples.
    pub fn standalone(base_dir: &Path, out_dir: &Path) -> Self {
        Self {
            node: "standalone".into(),
            inputs: BTreeMap::new(),
            names: BTreeMap::new(),
            outputs: BTreeMap::new(),
            written: Vec::new(),
            base_dir: base_dir.to_path_buf(),
            out_dir: out_dir.to_path_buf(),
            memory_budget: 8 << 30,
            progress: Arc::new(NoProgress),
        }
    }

    /// Sets input `port` (tests and examples; the engine fills inputs itself).
    pub fn with_input(mut self, port: &str, value: Value) -> Self {
        self.inputs.entry(port.to_string()).or_default().push(value);
        self
    }

    /// Sets input `port` with the name of the node it comes from (tests and examples).
    pub fn with_named_input(mut self, port: &str, name: &str, value: Value) -> Self {
        self.names.entry(port.to_string()).or_default().push(name.to_string());
        self.with_input(port, value)
    }

    /// The names of the nodes bound to a `named` input, in the order of [`Ctx::values`];
    /// empty for other ports.
    pub fn input_names(&self, port: &str) -> &[String] {
        self.names.get(port).map(Vec::as_slice).unwrap_or(&[])
    }

    /// The name of the running node, for messages.
    pub fn node_name(&self) -> &str {
        &self.node
    }

    /// The first value bound to input `port`, if any.
    pub fn value(&self, port: &str) -> Option<&Value> {
        self.inputs.get(port).and_then(|v| v.first())
    }

    /// All values bound to a `many` input, in recipe order.
    pub fn values(&self, port: &str) -> &[Value] {
        self.inputs.get(port).map(Vec::as_slice).unwrap_or(&[])
    }

    /// Input `port` as a `T`; an error if it is missing or of another type.
    pub fn input<T: Data>(&self, port: &str) -> Result<&T, NodeError> {
        let v = self.value(port).ok_or_else(|| NodeError::new(format!("input `{port}` is not connected")))?;
        downcast(v, port)
    }

    /// Optional input `port` as a `T`.
    pub fn input_opt<T: Data>(&self, port: &str) -> Result<Option<&T>, NodeError> {
        self.value(port).map(|v| downcast(v, port)).transpose()
    }

    /// Sets output `port`.
    pub fn output(&mut self, port: &str, value: impl Data) {
        self.outputs.insert(port.to_string(), Arc::new(value));
    }

    /// Sets output `port` from an already shared value (no copy).
    pub fn output_value(&mut self, port: &str, value: Value) {
        self.outputs.insert(port.to_string(), value);
    }

    /// A recipe path resolved against the recipe's directory.
    pub fn input_path(&self, p: &Path) -> PathBuf {
        self.base_dir.join(p)
    }

    /// Where an output file named in the recipe goes (under the output
    /// directory); an error for an absolute path or one that climbs out with `..`.
    pub fn output_path(&self, p: &Path) -> Result<PathBuf, NodeError> {
        let rel = crate::outpath::relative(p).map_err(|e| NodeError::new(format!("output path {e}")))?;
        Ok(self.out_dir.join(rel))
    }

    /// Writes an output file atomically (temporary file in the same directory,
    /// then rename), so a reader never sees it half-written, and records it in
    /// the run report. `p` is relative to the output directory; it may not
    /// leave it, and no directory on the way may be a symbolic link.
    pub fn write_file(&mut self, p: &Path, bytes: &[u8]) -> Result<PathBuf, NodeError> {
        let path = self.output_path(p)?;
        crate::outpath::write_under(&self.out_dir, p, bytes)
            .map_err(|e| NodeError::new(format!("cannot write {}: {e}", path.display())))?;
        self.written.push(path.clone());
        Ok(path)
    }

    /// Files written so far.
    pub fn written(&self) -> &[PathBuf] {
        &self.written
    }

    /// The configured memory budget in bytes for large allocations.
    pub fn memory_budget(&self) -> u64 {
        self.memory_budget
    }

    /// Reports progress of this node.
    pub fn progress(&self, done: u64, total: u64, label: &str) {
        self.progress.update(&self.node, done, total, label);
    }

    /// Takes the outputs (tests and examples).
    pub fn take_output(&mut self, port: &str) -> Option<Value> {
        self.outputs.remove(port)
    }
}

fn downcast<'a, T: Data>(v: &'a Value, port: &str) -> Result<&'a T, NodeError> {
    v.as_any()
        .downcast_ref::<T>()
        .ok_or_else(|| NodeError::new(format!("input `{port}` holds a {}, not the expected type", v.type_name())))
}
