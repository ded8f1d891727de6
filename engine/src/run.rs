//! Planning and running a validated [`Graph`]: pick the nodes the requested
//! outputs need, key each one, serve it from the memory or disk cache when
//! the key is known, otherwise run it, in parallel on rayon as soon as its
//! inputs are ready.
//!
//! A node's key hashes its kind, implementation version, canonical
//! parameters, the content hash of every input value (in port order) and
//! the content hash of every declared input file. Keying on input *content*
//! rather than on the inputs' own keys gives early cut-off ("backdating"):
//! a node that re-runs and produces the same bytes leaves its dependents'
//! keys unchanged, so they are served from cache. See docs/engine.md.

use crate::cache::{value_hash, CacheError, DiskCache, Hash, Lookup, Produced, RunLock};
use crate::data::{Metrics, Value};
use crate::node::{Ctx, NoProgress, Progress};
use crate::recipe::{self, Graph, RecipeErrors};
use crate::registry::Registry;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// How to run.
#[derive(Clone)]
pub struct RunOptions {
    /// Nodes to build instead of the recipe's `outputs` (and what they need).
    pub targets: Vec<String>,
    /// Where `Ctx::write_file` puts files.
    pub out_dir: PathBuf,
    /// Threads of a dedicated rayon pool; `None` uses the current pool.
    pub threads: Option<usize>,
    /// Passed to nodes as `Ctx::memory_budget`.
    pub memory_budget: u64,
    pub progress: Arc<dyn Progress>,
}

impl RunOptions {
    pub fn new(out_dir: &Path) -> Self {
        Self {
            targets: Vec::new(),
            out_dir: out_dir.to_path_buf(),
            threads: None,
            memory_budget: 8 << 30,
            progress: Arc::new(NoProgress),
        }
    }
}

/// What happened to one node.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    Ran,
    Cached,
    /// Not needed by the requested outputs or targets.
    LeftOut,
    Failed,
    /// Needed, but an input failed.
    Skipped,
}

impl Status {
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Ran => "ran",
            Status::Cached => "cached",
            Status::LeftOut => "left out",
            Status::Failed => "FAILED",
            Status::Skipped => "skipped",
        }
    }
}

/// One node of a run report.
#[derive(Clone, Debug, serde::Serialize)]
pub struct NodeReport {
    pub name: String,
    pub kind: &'static str,
    pub status: Status,
    /// Wall time of running (or loading from cache), seconds.
    pub seconds: f64,
    /// Hex node key, when known.
    pub key: Option<String>,
    /// The first `Metrics` output, if any.
    pub metrics: Option<BTreeMap<String, f64>>,
    /// Files the node wrote (or, when cached, that its cached run wrote and
    /// that were checked unchanged).
    pub files: Vec<PathBuf>,
    pub error: Option<String>,
}

/// The result of a run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RunReport {
    /// Every node of the recipe, in file order.
    pub nodes: Vec<NodeReport>,
    pub seconds: f64,
    /// Things worth telling the user that are not failures: discarded
    /// corrupt entries, cache write errors, skipped eviction.
    pub notes: Vec<String>,
}

impl RunReport {
    pub fn node(&self, name: &str) -> Option<&NodeReport> {
        self.nodes.iter().find(|n| n.name == name)
    }
    pub fn status(&self, name: &str) -> Option<Status> {
        self.node(name).map(|n| n.status)
    }
    /// Names of nodes with status `s`, in file order.
    pub fn with_status(&self, s: Status) -> Vec<&str> {
        self.nodes.iter().filter(|n| n.status == s).map(|n| n.name.as_str()).collect()
    }
    pub fn failed(&self) -> bool {
        self.nodes.iter().any(|n| n.status == Status::Failed)
    }
    /// Every file written or verified, in file order of nodes.
    pub fn files(&self) -> Vec<&Path> {
        self.nodes.iter().flat_map(|n| n.files.iter().map(PathBuf::as_path)).collect()
    }
}

/// A run that could not start.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("unknown target `{0}` (not a node of the recipe)")]
    UnknownTarget(String),
    #[error("cannot build a thread pool: {0}")]
    Pool(String),
    #[error(transparent)]
    Cache(#[from] CacheError),
}

/// Planned state of a node, for `meso graph`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlanState {
    Cached,
    Stale,
    LeftOut,
}

/// The engine: a registry, the in-memory cache and an optional disk cache.
/// One engine serves many runs (watch mode keeps it across rebuilds).
pub struct Engine {
    registry: Arc<Registry>,
    memory: Mutex<HashMap<Hash, Arc<Produced>>>,
    disk: Option<DiskCache>,
}

struct Slot {
    status: Status,
    seconds: f64,
    key: Option<Hash>,
    produced: Option<Arc<Produced>>,
    error: Option<String>,
}

impl Engine {
    pub fn new(registry: Registry) -> Self {
        Self { registry: Arc::new(registry), memory: Mutex::new(HashMap::new()), disk: None }
    }

    /// Adds a disk cache in `dir` with a size limit in bytes.
    pub fn with_disk_cache(mut self, dir: &Path, limit: u64) -> Result<Self, CacheError> {
        self.disk = Some(DiskCache::open(dir, limit)?);
        Ok(self)
    }

    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    pub fn disk(&self) -> Option<&DiskCache> {
        self.disk.as_ref()
    }

    pub fn load(&self, path: &Path) -> Result<Graph, RecipeErrors> {
        recipe::load_file(&self.registry, path)
    }

    pub fn load_str(&self, path: &Path, text: &str) -> Result<Graph, RecipeErrors> {
        recipe::load_str(&self.registry, path, text)
    }

    /// Drops in-memory entries whose keys are not in `keep` (watch mode keeps
    /// only what the last run used).
    pub fn retain_memory(&self, keep: &BTreeSet<String>) {
        self.memory.lock().unwrap().retain(|k, _| keep.contains(k.to_hex().as_str()));
    }

    /// The nodes needed for `targets` (or the recipe's outputs), flagged.
    pub fn needed(&self, graph: &Graph, targets: &[String]) -> Result<Vec<bool>, RunError> {
        let roots: Vec<usize> = if targets.is_empty() {
            graph.outputs.clone()
        } else {
            targets
                .iter()
                .map(|t| graph.index(t).ok_or_else(|| RunError::UnknownTarget(t.clone())))
                .collect::<Result<_, _>>()?
        };
        let mut need = vec![false; graph.nodes.len()];
        let mut stack = roots;
        while let Some(n) = stack.pop() {
            if !std::mem::replace(&mut need[n], true) {
                stack.extend(graph.deps(n));
            }
        }
        Ok(need)
    }

    /// Which nodes a run would serve from cache, without running anything
    /// or decoding entries. A node whose inputs are stale is stale.
    pub fn plan(&self, graph: &Graph, targets: &[String]) -> Result<Vec<PlanState>, RunError> {
        let need = self.needed(graph, targets)?;
        let order = topo_order(graph);
        let mut hashes: Vec<Option<BTreeMap<String, Hash>>> = vec![None; graph.nodes.len()];
        let mut state = vec![PlanState::LeftOut; graph.nodes.len()];
        for &n in &order {
            if !need[n] {
                continue;
            }
            state[n] = PlanState::Stale;
            let inputs: Option<Vec<Vec<Hash>>> = graph.nodes[n]
                .inputs
                .iter()
                .map(|b| {
                    b.sources.iter().map(|s| hashes[s.node].as_ref().and_then(|h| h.get(s.port).copied())).collect()
                })
                .collect();
            let Some(inputs) = inputs else { continue };
            let Ok(key) = node_key(graph, n, &inputs) else { continue };
            if let Some(p) = self.memory.lock().unwrap().get(&key) {
                hashes[n] = Some(p.outputs.iter().map(|(port, _, h)| (port.clone(), *h)).collect());
                state[n] = PlanState::Cached;
            } else if let Some(outs) = self.disk.as_ref().and_then(|d| d.peek(&key)) {
                hashes[n] = Some(outs.into_iter().collect());
                state[n] = PlanState::Cached;
            }
        }
        Ok(state)
    }

    /// Runs what the targets (or the recipe's outputs) need. Node failures
    /// are in the report, not an `Err`.
    pub fn run(&self, graph: &Graph, opts: &RunOptions) -> Result<RunReport, RunError> {
        let need = self.needed(graph, &opts.targets)?;
        let lock: Option<RunLock> = self.disk.as_ref().map(DiskCache::lock_run).transpose()?;
        let start = Instant::now();
        let notes = Mutex::new(Vec::new());
        let slots: Vec<Mutex<Option<Slot>>> = (0..graph.nodes.len()).map(|_| Mutex::new(None)).collect();
        let mut dependents = vec![Vec::new(); graph.nodes.len()];
        let pending: Vec<AtomicUsize> = (0..graph.nodes.len())
            .map(|n| {
                let deps: BTreeSet<usize> = graph.deps(n).collect();
                for &d in &deps {
                    if need[n] {
                        dependents[d].push(n);
                    }
                }
                AtomicUsize::new(deps.len())
            })
            .collect();
        let shared = Shared {
            engine: self,
            graph,
            opts,
            slots: &slots,
            dependents: &dependents,
            pending: &pending,
            notes: &notes,
        };
        let go = || {
            rayon::scope(|s| {
                for n in 0..graph.nodes.len() {
                    if need[n] && pending[n].load(Ordering::SeqCst) == 0 {
                        let sh = &shared;
                        s.spawn(move |s| sh.process(s, n));
                    }
                }
            })
        };
        match opts.threads {
            Some(t) => rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .map_err(|e| RunError::Pool(e.to_string()))?
                .install(go),
            None => go(),
        }
        drop(lock);
        let mut notes = notes.into_inner().unwrap();
        if let Some(d) = &self.disk {
            if d.size() > d.limit() {
                match d.gc() {
                    Ok(r) => notes.push(format!(
                        "cache over its limit: evicted {} entries ({} bytes)",
                        r.removed_entries, r.removed_bytes
                    )),
                    Err(CacheError::Busy { .. }) => {
                        notes.push("cache over its limit; eviction skipped while another meso uses it".into())
                    }
                    Err(e) => notes.push(format!("cache eviction failed: {e}")),
                }
            }
        }
        let nodes = graph
            .nodes
            .iter()
            .zip(slots)
            .map(|(gn, slot)| {
                let slot = slot.into_inner().unwrap();
                let (status, seconds, key, produced, error) = match slot {
                    Some(s) => (s.status, s.seconds, s.key, s.produced, s.error),
                    None => (Status::LeftOut, 0.0, None, None, None),
                };
                let metrics = produced.as_ref().and_then(|p| {
                    p.outputs.iter().find_map(|(_, v, _)| v.as_any().downcast_ref::<Metrics>().map(|m| m.0.clone()))
                });
                let files = produced
                    .as_ref()
                    .map(|p| p.files.iter().map(|(f, _)| opts.out_dir.join(f)).collect())
                    .unwrap_or_default();
                NodeReport {
                    name: gn.name.clone(),
                    kind: gn.kind,
                    status,
                    seconds,
                    key: key.map(|k| k.to_hex().to_string()),
                    metrics,
                    files,
                    error,
                }
            })
            .collect();
        Ok(RunReport { nodes, seconds: start.elapsed().as_secs_f64(), notes })
    }
}

struct Shared<'a> {
    engine: &'a Engine,
    graph: &'a Graph,
    opts: &'a RunOptions,
    slots: &'a [Mutex<Option<Slot>>],
    dependents: &'a [Vec<usize>],
    pending: &'a [AtomicUsize],
    notes: &'a Mutex<Vec<String>>,
}

impl<'a> Shared<'a> {
    fn process<'s>(&'s self, scope: &rayon::Scope<'s>, n: usize) {
        let t0 = Instant::now();
        let slot = self.resolve(n);
        let slot = Slot { seconds: t0.elapsed().as_secs_f64(), ..slot };
        *self.slots[n].lock().unwrap() = Some(slot);
        for &d in &self.dependents[n] {
            if self.pending[d].fetch_sub(1, Ordering::SeqCst) == 1 {
                scope.spawn(move |s| self.process(s, d));
            }
        }
    }

    fn resolve(&self, n: usize) -> Slot {
        let gn = &self.graph.nodes[n];
        let fail = |status, key, error: String| Slot { status, seconds: 0.0, key, produced: None, error: Some(error) };
        // Input values and their content hashes, in port order.
        let mut values: BTreeMap<String, Vec<Value>> = BTreeMap::new();
        let mut names: BTreeMap<String, Vec<String>> = BTreeMap::new();
        let mut hashes = Vec::new();
        for b in &gn.inputs {
            let mut hs = Vec::new();
            for s in &b.sources {
                let slot = self.slots[s.node].lock().unwrap();
                let Some(p) = slot.as_ref().and_then(|sl| sl.produced.clone()) else {
                    return fail(Status::Skipped, None, format!("input `{}` failed", self.graph.nodes[s.node].name));
                };
                let (_, v, h) = p.outputs.iter().find(|(port, ..)| port == s.port).expect("validated output port");
                values.entry(b.port.to_string()).or_default().push(v.clone());
                if b.named {
                    names.entry(b.port.to_string()).or_default().push(self.graph.nodes[s.node].name.clone());
                }
                hs.push(*h);
            }
            hashes.push(hs);
        }
        let key = match node_key(self.graph, n, &hashes) {
            Ok(k) => k,
            Err(e) => return fail(Status::Failed, None, e),
        };
        let out_dir = &self.opts.out_dir;
        let cached = self.engine.memory.lock().unwrap().get(&key).cloned();
        if let Some(p) = cached.filter(|p| files_intact(out_dir, &p.files)) {
            return Slot { status: Status::Cached, seconds: 0.0, key: Some(key), produced: Some(p), error: None };
        }
        if let Some(disk) = &self.engine.disk {
            match disk.lookup(&key, &self.engine.registry) {
                Lookup::Hit(p) if files_intact(out_dir, &p.files) => {
                    let p = Arc::new(p);
                    self.engine.memory.lock().unwrap().insert(key, p.clone());
                    return Slot {
                        status: Status::Cached,
                        seconds: 0.0,
                        key: Some(key),
                        produced: Some(p),
                        error: None,
                    };
                }
                Lookup::Corrupt(reason) => self
                    .notes
                    .lock()
                    .unwrap()
                    .push(format!("node `{}`: discarded a corrupt cache entry ({reason})", gn.name)),
                _ => {}
            }
        }
        let mut ctx = Ctx {
            node: gn.name.clone(),
            inputs: values,
            names,
            outputs: BTreeMap::new(),
            written: Vec::new(),
            base_dir: self.graph.base_dir.clone(),
            out_dir: out_dir.clone(),
            memory_budget: self.opts.memory_budget,
            progress: self.opts.progress.clone(),
        };
        let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| gn.params.run(&mut ctx)));
        match ran {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return fail(Status::Failed, Some(key), e.message),
            Err(panic) => {
                let msg = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "panicked".into());
                return fail(Status::Failed, Some(key), format!("panicked: {msg}"));
            }
        }
        let mut outputs = Vec::new();
        for port in gn.outputs {
            let Some(v) = ctx.outputs.remove(port.name) else {
                return fail(Status::Failed, Some(key), format!("did not set its output `{}`", port.name));
            };
            let ty = port.types.first().copied().unwrap_or("?");
            if v.type_name() != ty {
                return fail(
                    Status::Failed,
                    Some(key),
                    format!("set output `{}` to a {}, but it is declared {ty}", port.name, v.type_name()),
                );
            }
            let mut payload = Vec::new();
            v.encode(&mut payload);
            let h = value_hash(v.type_name(), &payload);
            outputs.push((port.name.to_string(), v, h));
        }
        let mut files = Vec::new();
        for path in &ctx.written {
            match std::fs::read(path) {
                Ok(bytes) => {
                    let rel = path.strip_prefix(out_dir).map(Path::to_path_buf).unwrap_or_else(|_| path.clone());
                    files.push((rel, blake3::hash(&bytes)));
                }
                Err(e) => return fail(Status::Failed, Some(key), format!("cannot read back {}: {e}", path.display())),
            }
        }
        let p = Arc::new(Produced { outputs, files });
        if let Some(disk) = &self.engine.disk {
            if let Err(e) = disk.store(&key, &p, &self.engine.registry) {
                self.notes.lock().unwrap().push(format!("node `{}`: result not cached: {e}", gn.name));
            }
        }
        self.engine.memory.lock().unwrap().insert(key, p.clone());
        Slot { status: Status::Ran, seconds: 0.0, key: Some(key), produced: Some(p), error: None }
    }
}

/// Whether every file a cached run wrote is still there with the same content.
fn files_intact(out_dir: &Path, files: &[(PathBuf, Hash)]) -> bool {
    files.iter().all(|(f, h)| std::fs::read(out_dir.join(f)).is_ok_and(|b| blake3::hash(&b) == *h))
}

/// The key of node `n` given the content hashes of its inputs (per binding,
/// in port order). Reads the declared input files.
fn node_key(graph: &Graph, n: usize, inputs: &[Vec<Hash>]) -> Result<Hash, String> {
    let gn = &graph.nodes[n];
    let mut h = blake3::Hasher::new();
    let put = |h: &mut blake3::Hasher, b: &[u8]| {
        h.update(&(b.len() as u64).to_le_bytes());
        h.update(b);
    };
    put(&mut h, b"meso node key 1");
    put(&mut h, gn.kind.as_bytes());
    h.update(&gn.version.to_le_bytes());
    put(&mut h, &gn.canonical);
    for (b, hs) in gn.inputs.iter().zip(inputs) {
        put(&mut h, b.port.as_bytes());
        h.update(&(hs.len() as u64).to_le_bytes());
        for x in hs {
            h.update(x.as_bytes());
        }
        if b.named {
            for s in &b.sources {
                put(&mut h, graph.nodes[s.node].name.as_bytes());
            }
        }
    }
    for (fi, path) in &gn.files {
        let bytes = std::fs::read(path).map_err(|e| format!("cannot read input file {}: {e}", path.display()))?;
        put(&mut h, fi.field.as_bytes());
        h.update(blake3::hash(&bytes).as_bytes());
    }
    Ok(h.finalize())
}

/// Node indices in dependency order (the graph is validated acyclic); ties in file order.
pub fn topo_order(graph: &Graph) -> Vec<usize> {
    let n = graph.nodes.len();
    let mut indeg: Vec<usize> = (0..n).map(|i| graph.deps(i).collect::<BTreeSet<_>>().len()).collect();
    let mut users = vec![BTreeSet::new(); n];
    for i in 0..n {
        for d in graph.deps(i) {
            users[d].insert(i);
        }
    }
    let mut ready: BTreeSet<usize> = (0..n).filter(|&i| indeg[i] == 0).collect();
    let mut order = Vec::with_capacity(n);
    while let Some(i) = ready.pop_first() {
        order.push(i);
        for &u in &users[i] {
            indeg[u] -= 1;
            if indeg[u] == 0 {
                ready.insert(u);
            }
        }
    }
    order
}
