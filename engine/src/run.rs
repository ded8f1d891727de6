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

use crate::cache::{content_hash, CacheError, DiskCache, Hash, LoadError, Lookup, Output, Produced, RunLock};
use crate::data::{Metrics, Value};
use crate::fsutil::{hash_file, FileMemo, FileStamp};
use crate::node::{Ctx, InputSizes, NoProgress, Progress};
use crate::recipe::{self, Graph, RecipeErrors};
use crate::registry::Registry;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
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
    memory: Mutex<MemCache>,
    disk: Option<DiskCache>,
    files: FileMemo,
}

/// The in-memory cache: what each key produced, with a use counter for
/// least-recently-used unloading.
#[derive(Default)]
struct MemCache {
    map: HashMap<Hash, (Arc<Produced>, u64)>,
    tick: u64,
}

impl MemCache {
    fn get(&mut self, key: &Hash) -> Option<Arc<Produced>> {
        self.tick += 1;
        let t = self.tick;
        self.map.get_mut(key).map(|(p, used)| {
            *used = t;
            p.clone()
        })
    }
    fn insert(&mut self, key: Hash, p: Arc<Produced>) {
        self.tick += 1;
        self.map.insert(key, (p, self.tick));
    }
    /// Unloads the least recently used values that can be read back from
    /// the disk cache until the loaded ones fit in `limit` bytes.
    fn trim(&mut self, limit: u64) {
        let mut total: u64 = self.map.values().map(|(p, _)| p.resident_bytes()).sum();
        if total <= limit {
            return;
        }
        let mut order: Vec<(u64, Hash)> = self.map.iter().map(|(k, (_, t))| (*t, *k)).collect();
        order.sort_by_key(|(t, _)| *t);
        for (_, k) in order {
            if total <= limit {
                break;
            }
            let (p, _) = &self.map[&k];
            for o in p.outputs.iter().filter(|o| o.stored) {
                total = total.saturating_sub(o.unload());
            }
        }
    }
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
        Self {
            registry: Arc::new(registry),
            memory: Mutex::new(MemCache::default()),
            disk: None,
            files: FileMemo::default(),
        }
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
        self.memory.lock().unwrap().map.retain(|k, _| keep.contains(k.to_hex().as_str()));
    }

    /// Bytes the in-memory cache holds in loaded values.
    pub fn resident_bytes(&self) -> u64 {
        self.memory.lock().unwrap().map.values().map(|(p, _)| p.resident_bytes()).sum()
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

    /// The blake3 hash of an input file, from the (size, mtime, inode) memo
    /// when the file is unchanged since it was last hashed, else streamed.
    fn file_hash(&self, path: &Path) -> std::io::Result<Hash> {
        let stamp = FileStamp::of(path)?;
        if let Some(h) = self.files.get(path, &stamp) {
            return Ok(h);
        }
        if let Some(h) = self.disk.as_ref().and_then(|d| d.file_memo(path, &stamp)) {
            self.files.put(path, stamp, h);
            return Ok(h);
        }
        let h = hash_file(path)?;
        // Only trust the stamp if the file did not change while we read it.
        if FileStamp::of(path).is_ok_and(|s| s == stamp) {
            self.files.put(path, stamp, h);
            if let Some(d) = &self.disk {
                d.put_file_memo(path, &stamp, &h);
            }
        }
        Ok(h)
    }

    /// Whether every file a cached run wrote is still there with the same content.
    fn files_intact(&self, out_dir: &Path, files: &[(PathBuf, Hash)]) -> bool {
        files.iter().all(|(f, h)| self.file_hash(&out_dir.join(f)).is_ok_and(|got| got == *h))
    }

    /// Node `n`'s key from its inputs' content hashes (per binding, in port
    /// order); hashes its declared input files.
    fn key_of(&self, graph: &Graph, n: usize, inputs: &[Vec<Hash>]) -> Result<Hash, String> {
        let files = graph.nodes[n]
            .files
            .iter()
            .map(|(fi, path)| {
                self.file_hash(path)
                    .map_err(|e| format!("cannot read input file {} ({}): {e}", path.display(), fi.field))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(node_key(graph, n, inputs, &files))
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
            let Ok(key) = self.key_of(graph, n, &inputs) else { continue };
            let in_memory = self.memory.lock().unwrap().get(&key);
            if let Some(p) = in_memory {
                hashes[n] = Some(p.outputs.iter().map(|o| (o.port.clone(), o.hash)).collect());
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
        let reruns: Vec<Mutex<()>> = (0..graph.nodes.len()).map(|_| Mutex::new(())).collect();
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
            reruns: &reruns,
            dependents: &dependents,
            pending: &pending,
            notes: &notes,
            budget: Budget::new(opts.memory_budget),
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
        // Metrics are small: load them for the report while the lock is held.
        // A corrupt one found now re-runs its node, as for any reader.
        let metrics: Vec<Option<BTreeMap<String, f64>>> = (0..graph.nodes.len())
            .map(|n| {
                let p = shared.produced(n)?;
                let port = p.outputs.iter().find(|o| o.ty == "Metrics")?.port.clone();
                let v = shared.input_value(n, &port, false).ok()?.0;
                v.as_any().downcast_ref::<Metrics>().map(|m| m.0.clone())
            })
            .collect();
        self.memory.lock().unwrap().trim(opts.memory_budget / 2);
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
            .zip(metrics)
            .map(|((gn, slot), metrics)| {
                let slot = slot.into_inner().unwrap();
                let (status, seconds, key, produced, error) = match slot {
                    Some(s) => (s.status, s.seconds, s.key, s.produced, s.error),
                    None => (Status::LeftOut, 0.0, None, None, None),
                };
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

/// Bytes of the memory budget reserved by running nodes. A node waits
/// until its estimate fits beside the others; one larger than the whole
/// budget runs alone.
struct Budget {
    total: u64,
    used: Mutex<u64>,
    freed: Condvar,
}

impl Budget {
    fn new(total: u64) -> Self {
        Self { total, used: Mutex::new(0), freed: Condvar::new() }
    }
    fn acquire(&self, bytes: u64) -> u64 {
        let bytes = bytes.min(self.total);
        if bytes == 0 {
            return 0;
        }
        let mut used = self.used.lock().unwrap();
        while *used > 0 && *used + bytes > self.total {
            used = self.freed.wait(used).unwrap();
        }
        *used += bytes;
        bytes
    }
    fn release(&self, bytes: u64) {
        if bytes > 0 {
            *self.used.lock().unwrap() -= bytes;
            self.freed.notify_all();
        }
    }
}

/// Why an input value could not be had.
enum InputError {
    /// The producer failed (or was skipped): the node is skipped.
    Skipped(String),
    /// The value exists but cannot be loaded here: the node fails.
    Failed(String),
}

struct Shared<'a> {
    engine: &'a Engine,
    graph: &'a Graph,
    opts: &'a RunOptions,
    slots: &'a [Mutex<Option<Slot>>],
    /// Held while a node is re-run to replace a cached value found corrupt.
    reruns: &'a [Mutex<()>],
    dependents: &'a [Vec<usize>],
    pending: &'a [AtomicUsize],
    notes: &'a Mutex<Vec<String>>,
    budget: Budget,
}

/// How a node's execution failed: status, key if known, message.
type Failure = (Status, Option<Hash>, String);

impl<'a> Shared<'a> {
    fn process<'s>(&'s self, scope: &rayon::Scope<'s>, n: usize) {
        let t0 = Instant::now();
        let slot = self.resolve(n);
        let slot = Slot { seconds: t0.elapsed().as_secs_f64(), ..slot };
        *self.slots[n].lock().unwrap() = Some(slot);
        self.engine.memory.lock().unwrap().trim(self.opts.memory_budget / 2);
        for &d in &self.dependents[n] {
            if self.pending[d].fetch_sub(1, Ordering::SeqCst) == 1 {
                scope.spawn(move |s| self.process(s, d));
            }
        }
    }

    fn note(&self, s: String) {
        self.notes.lock().unwrap().push(s);
    }

    fn produced(&self, n: usize) -> Option<Arc<Produced>> {
        self.slots[n].lock().unwrap().as_ref().and_then(|s| s.produced.clone())
    }

    fn resolve(&self, n: usize) -> Slot {
        let gn = &self.graph.nodes[n];
        let fail = |status, key, error: String| Slot { status, seconds: 0.0, key, produced: None, error: Some(error) };
        // Content hashes of the inputs, in port order, without loading them.
        let mut hashes = Vec::new();
        for b in &gn.inputs {
            let mut hs = Vec::new();
            for s in &b.sources {
                let Some(p) = self.produced(s.node) else {
                    return fail(Status::Skipped, None, format!("input `{}` failed", self.graph.nodes[s.node].name));
                };
                hs.push(p.output(s.port).expect("validated output port").hash);
            }
            hashes.push(hs);
        }
        let key = match self.engine.key_of(self.graph, n, &hashes) {
            Ok(k) => k,
            Err(e) => return fail(Status::Failed, None, e),
        };
        let out_dir = &self.opts.out_dir;
        let cached = self.engine.memory.lock().unwrap().get(&key);
        if let Some(p) = cached.filter(|p| self.engine.files_intact(out_dir, &p.files)) {
            return Slot { status: Status::Cached, seconds: 0.0, key: Some(key), produced: Some(p), error: None };
        }
        if let Some(disk) = &self.engine.disk {
            match disk.lookup(&key) {
                Lookup::Hit(p) if self.engine.files_intact(out_dir, &p.files) => {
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
                Lookup::Corrupt(reason) => {
                    self.note(format!("node `{}`: discarded a corrupt cache entry ({reason})", gn.name))
                }
                _ => {}
            }
        }
        // It runs: reserve its memory estimate and the inputs it will load.
        let mut sizes = InputSizes::default();
        let mut to_load = 0u64;
        for b in &gn.inputs {
            for s in &b.sources {
                let Some(p) = self.produced(s.node) else { continue };
                let Some(o) = p.output(s.port) else { continue };
                let (size, load) = o.size();
                sizes.0.entry(b.port.to_string()).or_default().push(size);
                // A file-backed input holds next to nothing when loaded.
                if !(gn.params.file_backed(b.port) && self.engine.registry.file_decoder(&o.ty).is_some()) {
                    to_load = to_load.saturating_add(load);
                }
            }
        }
        let reserved = self.budget.acquire(gn.params.memory_estimate(&sizes).saturating_add(to_load));
        let result = self.execute(n, key);
        self.budget.release(reserved);
        match result {
            Ok((p, key)) => Slot { status: Status::Ran, seconds: 0.0, key: Some(key), produced: Some(p), error: None },
            Err((status, key, e)) => fail(status, key, e),
        }
    }

    /// Loads node `n`'s inputs, runs it and stores what it produced. The
    /// key may differ from `key` if an input had to be recomputed and came
    /// out different (a non-deterministic node).
    fn execute(&self, n: usize, key: Hash) -> Result<(Arc<Produced>, Hash), Failure> {
        let gn = &self.graph.nodes[n];
        let mut values: BTreeMap<String, Vec<Value>> = BTreeMap::new();
        let mut names: BTreeMap<String, Vec<String>> = BTreeMap::new();
        let mut hashes = Vec::new();
        for b in &gn.inputs {
            let mut hs = Vec::new();
            for s in &b.sources {
                let (v, h) = match self.input_value(s.node, s.port, gn.params.file_backed(b.port)) {
                    Ok(x) => x,
                    Err(InputError::Skipped(e)) => return Err((Status::Skipped, None, e)),
                    Err(InputError::Failed(e)) => return Err((Status::Failed, Some(key), e)),
                };
                values.entry(b.port.to_string()).or_default().push(v);
                if b.named {
                    names.entry(b.port.to_string()).or_default().push(self.graph.nodes[s.node].name.clone());
                }
                hs.push(h);
            }
            hashes.push(hs);
        }
        let key = self.engine.key_of(self.graph, n, &hashes).map_err(|e| (Status::Failed, None, e))?;
        let fail = |e: String| Err((Status::Failed, Some(key), e));
        let out_dir = &self.opts.out_dir;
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
            Ok(Err(e)) => return fail(e.message),
            Err(panic) => {
                let msg = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "panicked".into());
                return fail(format!("panicked: {msg}"));
            }
        }
        drop(std::mem::take(&mut ctx.inputs));
        let mut values = Vec::new();
        for port in gn.outputs {
            let Some(v) = ctx.outputs.remove(port.name) else {
                return fail(format!("did not set its output `{}`", port.name));
            };
            let ty = port.types.first().copied().unwrap_or("?");
            if v.type_name() != ty {
                return fail(format!("set output `{}` to a {}, but it is declared {ty}", port.name, v.type_name()));
            }
            values.push((port.name, v));
        }
        let mut files = Vec::new();
        for path in &ctx.written {
            match hash_file(path) {
                Ok(h) => {
                    let rel = path.strip_prefix(out_dir).map(Path::to_path_buf).unwrap_or_else(|_| path.clone());
                    files.push((rel, h));
                }
                Err(e) => return fail(format!("cannot read back {}: {e}", path.display())),
            }
        }
        let p = match self.store(gn, &key, values, files) {
            Ok(p) => Arc::new(p),
            Err(e) => return fail(e),
        };
        self.engine.memory.lock().unwrap().insert(key, p.clone());
        Ok((p, key))
    }

    /// Hashes the outputs and, when every output type can be decoded again,
    /// stores them and the node entry in the disk cache, in one streaming
    /// pass per value.
    fn store(
        &self,
        gn: &crate::recipe::GraphNode,
        key: &Hash,
        values: Vec<(&str, Value)>,
        files: Vec<(PathBuf, Hash)>,
    ) -> Result<Produced, String> {
        let disk = self
            .engine
            .disk
            .as_ref()
            .filter(|_| values.iter().all(|(_, v)| self.engine.registry.decoder(v.type_name()).is_some()));
        let mut outputs = Vec::new();
        let mut stored_all = disk.is_some();
        for (port, v) in values {
            let stored = match disk.filter(|_| stored_all).map(|d| d.store_value(v.as_ref())) {
                Some(Ok(x)) => Some(x),
                Some(Err(e)) => {
                    self.note(format!("node `{}`: result not cached: {e}", gn.name));
                    stored_all = false;
                    None
                }
                None => None,
            };
            let o = match stored {
                Some((h, len)) => {
                    let ty = v.type_name();
                    Output::new(port, ty, h, Some(v)).stored(len)
                }
                None => {
                    let h = content_hash(v.as_ref()).map_err(|e| format!("cannot hash output `{port}`: {e}"))?;
                    Output::new(port, v.type_name(), h, Some(v))
                }
            };
            outputs.push(o);
        }
        if let (Some(d), true) = (disk, stored_all) {
            let entry: Vec<(&str, &str, Hash, u64)> =
                outputs.iter().map(|o| (o.port.as_str(), o.ty.as_str(), o.hash, o.stored_bytes)).collect();
            if let Err(e) = d.store_node(key, &entry, &files) {
                self.note(format!("node `{}`: result not cached: {e}", gn.name));
            }
        }
        Ok(Produced { outputs, files })
    }

    /// The value of output `port` of node `m`, loading it from the disk
    /// cache if needed. A cached object found corrupt when loaded is removed
    /// and `m` re-runs to produce it again.
    fn input_value(&self, m: usize, port: &str, file_backed: bool) -> Result<(Value, Hash), InputError> {
        loop {
            let name = &self.graph.nodes[m].name;
            let p = self.produced(m).ok_or_else(|| InputError::Skipped(format!("input `{name}` failed")))?;
            let o = p.output(port).expect("validated output port");
            match self.load_output(o, file_backed) {
                Ok(v) => return Ok((v, o.hash)),
                Err(LoadError::Corrupt(reason)) => {
                    self.note(format!("node `{name}`: discarded a corrupt cache entry ({reason}); re-running it"));
                    self.rerun(m, &p)?;
                }
                Err(LoadError::Refused(reason)) => {
                    return Err(InputError::Failed(format!("cannot load input `{name}`: {reason}")))
                }
            }
        }
    }

    fn load_output(&self, o: &Output, file_backed: bool) -> Result<Value, LoadError> {
        let fb = file_backed && self.engine.registry.file_decoder(&o.ty).is_some();
        o.get_or_load(fb, |fb| match &self.engine.disk {
            Some(d) => d.load(o, &self.engine.registry, self.opts.memory_budget, fb),
            None => Err(LoadError::Refused("the value is not in memory and there is no disk cache".into())),
        })
    }

    /// Runs node `m` again because its cached value `failed` was corrupt.
    fn rerun(&self, m: usize, failed: &Arc<Produced>) -> Result<(), InputError> {
        let _one = self.reruns[m].lock().unwrap();
        let (key, same) = {
            let slot = self.slots[m].lock().unwrap();
            let s = slot.as_ref().expect("a producer resolves before its dependents");
            (s.key, s.produced.as_ref().is_some_and(|p| Arc::ptr_eq(p, failed)))
        };
        if !same {
            return Ok(()); // another dependent re-ran it meanwhile
        }
        let key = key.expect("a cached node has a key");
        let t0 = Instant::now();
        let result = self.execute(m, key);
        let mut slot = self.slots[m].lock().unwrap();
        let s = slot.as_mut().unwrap();
        s.seconds += t0.elapsed().as_secs_f64();
        match result {
            Ok((p, key)) => {
                s.status = Status::Ran;
                s.key = Some(key);
                s.produced = Some(p);
                Ok(())
            }
            Err((status, _, e)) => {
                s.status = status;
                s.produced = None;
                s.error = Some(e.clone());
                Err(InputError::Skipped(format!("input `{}` failed: {e}", self.graph.nodes[m].name)))
            }
        }
    }
}

/// The key of node `n` given the content hashes of its inputs (per binding,
/// in port order) and of its declared files (in declaration order).
fn node_key(graph: &Graph, n: usize, inputs: &[Vec<Hash>], files: &[Hash]) -> Hash {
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
    for ((fi, _), fh) in gn.files.iter().zip(files) {
        put(&mut h, fi.field.as_bytes());
        h.update(fh.as_bytes());
    }
    h.finalize()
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
