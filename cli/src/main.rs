//! The `meso` command line: parses arguments, builds the registry from
//! `meso_nodes::register`, calls the engine, renders recipe errors as miette
//! reports pointing at the RON line and column, draws progress bars, and
//! picks the exit code (0 success, 1 node failure, 2 invalid recipe or
//! arguments). It holds no algorithm.

use clap::{Args, Parser, Subcommand};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use meso_engine::{
    Engine, Graph, PlanState, Progress, RecipeErrors, Registry, RunError, RunOptions, RunReport, Status, WatchEvent,
};
use std::collections::HashMap;
use std::io::{IsTerminal, Write};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Parser)]
#[command(name = "meso", version, about = "Authoring measured material appearance (BTF node graphs)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a recipe: build its outputs (or --target nodes), from cache where possible.
    Run(RunArgs),
    /// Run, then rebuild whenever the recipe or a file it reads changes.
    Watch {
        #[command(flatten)]
        run: RunArgs,
        /// Stop after this many rebuilds (for tests).
        #[arg(long, hide = true)]
        max_rebuilds: Option<u64>,
        /// Quiet period after the last change before rebuilding, in milliseconds.
        #[arg(long, default_value_t = 200)]
        debounce_ms: u64,
    },
    /// Validate a recipe without running anything.
    Check { recipe: PathBuf },
    /// Print the recipe's graph as Graphviz DOT, marking cached, stale and left-out nodes.
    Graph {
        recipe: PathBuf,
        #[command(flatten)]
        cache: CacheArgs,
        #[arg(long = "target")]
        targets: Vec<String>,
    },
    /// Describe a data file: image size and channels, cache entries.
    Inspect { file: PathBuf },
    /// List the node kinds with their ports and parameters.
    Nodes,
    /// Manage the disk cache.
    Cache {
        #[command(subcommand)]
        action: CacheAction,
    },
}

#[derive(Subcommand)]
enum CacheAction {
    /// Evict least recently used entries until the cache is within its limit.
    Gc {
        /// Cache directory (default: .meso-cache beside RECIPE, or in the current directory).
        #[arg(long)]
        cache: Option<PathBuf>,
        #[arg(long, default_value = "10GiB", value_parser = parse_size)]
        cache_limit: u64,
        recipe: Option<PathBuf>,
    },
    /// Remove every entry.
    Clear {
        #[arg(long)]
        cache: Option<PathBuf>,
        recipe: Option<PathBuf>,
    },
}

#[derive(Args, Clone)]
struct CacheArgs {
    /// Cache directory (default: .meso-cache beside the recipe).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Do not read or write the disk cache.
    #[arg(long, conflicts_with = "cache")]
    no_cache: bool,
    /// Disk cache size limit, e.g. 10GiB; least recently used entries are evicted after a run.
    #[arg(long, default_value = "10GiB", value_parser = parse_size)]
    cache_limit: u64,
}

#[derive(Args, Clone)]
struct RunArgs {
    recipe: PathBuf,
    /// Build only this node and what it needs (repeatable).
    #[arg(long = "target")]
    targets: Vec<String>,
    #[command(flatten)]
    cache: CacheArgs,
    /// Threads for the worker pool, 1 to 1024 (default: all cores).
    #[arg(long, value_parser = parse_threads)]
    threads: Option<usize>,
    /// Output directory (default: out/<recipe file stem>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print a machine-readable summary on stdout.
    #[arg(long)]
    json: bool,
    /// No progress bars and no report (errors are still printed).
    #[arg(long, short)]
    quiet: bool,
    /// Memory budget for large allocations, e.g. 8GiB.
    #[arg(long, default_value = "8GiB", value_parser = parse_size)]
    memory_budget: u64,
    /// Compare the run's exact (non-timing) metrics with this expectation
    /// file; any difference fails the run (exit code 1).
    #[arg(long, value_name = "FILE")]
    check: Option<PathBuf>,
    /// Relative tolerance for --check, from 0 to 1 (default: exact).
    #[arg(long, default_value = "0", requires = "check", value_parser = meso_engine::expect::parse_tolerance)]
    check_tolerance: f64,
    /// Write the run's exact metrics to this expectation file (for --check).
    #[arg(long, value_name = "FILE")]
    write_expected: Option<PathBuf>,
}

/// More worker threads than this is a typo, not a machine.
const MAX_THREADS: usize = 1024;

fn parse_threads(s: &str) -> Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(n) if (1..=MAX_THREADS).contains(&n) => Ok(n),
        _ => Err(format!("`{s}` threads: give a whole number from 1 to {MAX_THREADS}")),
    }
}

fn parse_size(s: &str) -> Result<u64, String> {
    let s = s.trim();
    let split = s.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(s.len());
    let (num, unit) = s.split_at(split);
    let num: f64 = num.parse().map_err(|_| format!("`{s}` is not a size like 512MiB or 8GiB"))?;
    let mul: u64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1,
        "k" | "kib" => 1 << 10,
        "kb" => 1000,
        "m" | "mib" => 1 << 20,
        "mb" => 1_000_000,
        "g" | "gib" => 1 << 30,
        "gb" => 1_000_000_000,
        "t" | "tib" => 1 << 40,
        "tb" => 1_000_000_000_000,
        other => return Err(format!("unknown size unit `{other}` (use B, KiB, MiB, GiB, TiB)")),
    };
    Ok((num * mul as f64) as u64)
}

fn registry() -> Registry {
    let mut r = Registry::new();
    meso_nodes::register(&mut r);
    r
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Run(args) => cmd_run(&args),
        Command::Watch { run, max_rebuilds, debounce_ms } => cmd_watch(&run, max_rebuilds, debounce_ms),
        Command::Check { recipe } => {
            let engine = Engine::new(registry());
            match engine.load(&recipe).and_then(|g| g.check_outputs(&default_out(&recipe)).map(|()| g)) {
                Ok(g) => {
                    println!("{}: ok ({} nodes, recipe version {})", recipe.display(), g.nodes.len(), g.source_version);
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    print_recipe_errors(&e);
                    ExitCode::from(2)
                }
            }
        }
        Command::Graph { recipe, cache, targets } => cmd_graph(&recipe, &cache, &targets),
        Command::Inspect { file } => match meso_engine::fsutil::regular_file_len(&file)
            .map_err(|e| e.to_string())
            .and_then(|_| meso_nodes::adapters::describe_file(&file).map_err(|e| e.to_string()))
        {
            Ok(d) => {
                println!("{}: {d}", file.display());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(2)
            }
        },
        Command::Nodes => {
            cmd_nodes();
            ExitCode::SUCCESS
        }
        Command::Cache { action } => cmd_cache(action),
    }
}

fn default_cache(recipe: Option<&Path>) -> PathBuf {
    match recipe.and_then(Path::parent) {
        Some(dir) => dir.join(".meso-cache"),
        None => PathBuf::from(".meso-cache"),
    }
}

fn engine_for(recipe: &Path, cache: &CacheArgs) -> Result<Engine, ExitCode> {
    let engine = Engine::new(registry());
    if cache.no_cache {
        return Ok(engine);
    }
    let dir = cache.cache.clone().unwrap_or_else(|| default_cache(Some(recipe)));
    engine.with_disk_cache(&dir, cache.cache_limit).map_err(|e| {
        eprintln!("error: {e}");
        ExitCode::from(1)
    })
}

/// `out/<recipe file stem>`, where outputs go without `--out`.
fn default_out(recipe: &Path) -> PathBuf {
    let stem = recipe.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "recipe".into());
    Path::new("out").join(stem)
}

fn run_options(args: &RunArgs, progress: Arc<dyn Progress>) -> RunOptions {
    RunOptions {
        targets: args.targets.clone(),
        out_dir: args.out.clone().unwrap_or_else(|| default_out(&args.recipe)),
        threads: args.threads,
        memory_budget: args.memory_budget,
        progress,
    }
}

fn progress_for(args: &RunArgs) -> Arc<dyn Progress> {
    let visible = !args.quiet && std::io::stderr().is_terminal();
    Arc::new(Bars::new(visible))
}

fn cmd_run(args: &RunArgs) -> ExitCode {
    let engine = match engine_for(&args.recipe, &args.cache) {
        Ok(e) => e,
        Err(code) => return code,
    };
    let opts = run_options(args, progress_for(args));
    let graph = match engine.load(&args.recipe).and_then(|g| g.check_outputs(&opts.out_dir).map(|()| g)) {
        Ok(g) => g,
        Err(e) => {
            print_recipe_errors(&e);
            return ExitCode::from(2);
        }
    };
    match engine.run(&graph, &opts) {
        Ok(report) => {
            if args.json {
                println!("{}", report_json(&args.recipe, &report));
            } else if !args.quiet {
                print_report(&report);
            }
            print_failures(&report);
            let expectation_ok = expectations(args, &report);
            if report.failed() || !expectation_ok {
                ExitCode::from(1)
            } else {
                ExitCode::SUCCESS
            }
        }
        Err(e) => run_error(&e),
    }
}

/// `--write-expected` and `--check`; false if the check found differences
/// or a file could not be read or written.
fn expectations(args: &RunArgs, report: &RunReport) -> bool {
    use meso_engine::expect;
    let actual = expect::exact_metrics(report);
    let mut ok = true;
    if let Some(path) = &args.write_expected {
        match meso_engine::fsutil::write_atomic(path, expect::to_json(&actual).as_bytes()) {
            Ok(()) if !args.quiet => {
                eprintln!("wrote the exact metrics of {} nodes to {}", actual.len(), path.display())
            }
            Ok(()) => {}
            Err(e) => {
                eprintln!("error: cannot write {}: {e}", path.display());
                ok = false;
            }
        }
    }
    if let Some(path) = &args.check {
        let expected = match meso_engine::fsutil::read_text_bounded(path, 256 << 20) {
            Ok(text) => expect::from_json(&text).map_err(|e| format!("{}: {e}", path.display())),
            Err(e) => Err(e),
        };
        match expected {
            Ok(expected) => {
                let diffs = expect::compare(&expected, &actual, args.check_tolerance);
                if diffs.is_empty() {
                    if !args.quiet {
                        let n: usize = expected.values().map(|m| m.len()).sum();
                        eprintln!("check: {n} metrics of {} nodes match {}", expected.len(), path.display());
                    }
                } else {
                    eprintln!("error: {} differences from {}:", diffs.len(), path.display());
                    for d in &diffs {
                        eprintln!("  {d}");
                    }
                    ok = false;
                }
            }
            Err(e) => {
                eprintln!("error: {e}");
                ok = false;
            }
        }
    }
    ok
}

fn run_error(e: &RunError) -> ExitCode {
    eprintln!("error: {e}");
    match e {
        RunError::UnknownTarget(_) => ExitCode::from(2),
        _ => ExitCode::from(1),
    }
}

fn cmd_watch(args: &RunArgs, max_rebuilds: Option<u64>, debounce_ms: u64) -> ExitCode {
    let engine = match engine_for(&args.recipe, &args.cache) {
        Ok(e) => e,
        Err(code) => return code,
    };
    let opts = run_options(args, progress_for(args));
    let mut build = 0u64;
    let result = meso_engine::watch(&engine, &args.recipe, &opts, Duration::from_millis(debounce_ms), |ev| {
        let mut out = std::io::stdout().lock();
        match ev {
            WatchEvent::Built(report) => {
                if args.json {
                    let _ = writeln!(out, "{}", report_json(&args.recipe, report));
                } else {
                    let ran = report.with_status(Status::Ran);
                    let _ = writeln!(
                        out,
                        "[build {build}] ran: [{}] ({} ran, {} cached, {} failed) in {:.3}s",
                        ran.join(", "),
                        ran.len(),
                        report.with_status(Status::Cached).len(),
                        report.with_status(Status::Failed).len(),
                        report.seconds
                    );
                }
                print_failures(report);
            }
            WatchEvent::Invalid(errs) => {
                print_recipe_errors(errs);
                let _ =
                    writeln!(out, "[build {build}] recipe invalid ({} errors); watching for a fix", errs.errors.len());
            }
            WatchEvent::Failed(e) => {
                eprintln!("error: {e}");
                let _ = writeln!(out, "[build {build}] could not run: {e}");
            }
        }
        let _ = out.flush();
        build += 1;
        match max_rebuilds {
            Some(m) if build > m => ControlFlow::Break(()),
            _ => ControlFlow::Continue(()),
        }
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

fn cmd_graph(recipe: &Path, cache: &CacheArgs, targets: &[String]) -> ExitCode {
    let engine = match engine_for(recipe, cache) {
        Ok(e) => e,
        Err(code) => return code,
    };
    let graph = match engine.load(recipe).and_then(|g| g.check_outputs(&default_out(recipe)).map(|()| g)) {
        Ok(g) => g,
        Err(e) => {
            print_recipe_errors(&e);
            return ExitCode::from(2);
        }
    };
    match engine.plan(&graph, targets) {
        Ok(plan) => {
            print!("{}", dot(&graph, &plan));
            ExitCode::SUCCESS
        }
        Err(e) => run_error(&e),
    }
}

fn dot_str(s: &str) -> String {
    format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""))
}

fn dot(graph: &Graph, plan: &[PlanState]) -> String {
    let mut s = String::new();
    let title = graph.file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    s += &format!("digraph {} {{\n  rankdir=LR;\n  node [shape=box, style=\"rounded,filled\"];\n", dot_str(&title));
    for (n, state) in graph.nodes.iter().zip(plan) {
        let (word, color, extra) = match state {
            PlanState::Cached => ("cached", "#c7e9c0", ""),
            PlanState::Stale => ("stale", "#fdd0a2", ""),
            PlanState::LeftOut => ("left out", "#f0f0f0", ", style=\"rounded,filled,dashed\""),
        };
        s += &format!(
            "  {} [label={}, fillcolor=\"{color}\"{extra}];\n",
            dot_str(&n.name),
            dot_str(&format!("{}\\n{} ({word})", n.name, n.kind)).replace("\\\\n", "\\n")
        );
    }
    for n in &graph.nodes {
        for b in &n.inputs {
            for src in &b.sources {
                s += &format!(
                    "  {} -> {} [label={}];\n",
                    dot_str(&graph.nodes[src.node].name),
                    dot_str(&n.name),
                    dot_str(&format!("{} → {}", src.port, b.port))
                );
            }
        }
    }
    s += "}\n";
    s
}

fn cmd_nodes() {
    let reg = registry();
    for k in reg.kinds() {
        println!("{} (v{}): {}", k.kind, k.version, k.doc);
        for p in k.inputs {
            let mut flags = Vec::new();
            if p.optional {
                flags.push("optional");
            }
            if p.many {
                flags.push("list");
            }
            let flags = if flags.is_empty() { String::new() } else { format!(" [{}]", flags.join(", ")) };
            println!("  input  {}: {}{flags}  {}", p.name, p.types.join(" | "), p.doc);
        }
        for p in k.outputs {
            println!("  output {}: {}  {}", p.name, p.types.join(" | "), p.doc);
        }
        if !k.params.is_empty() {
            println!("  params {}", k.params.join(", "));
        }
    }
}

fn cmd_cache(action: CacheAction) -> ExitCode {
    let (dir, limit, clear) = match action {
        CacheAction::Gc { cache, cache_limit, recipe } => {
            (cache.unwrap_or_else(|| default_cache(recipe.as_deref())), cache_limit, false)
        }
        CacheAction::Clear { cache, recipe } => (cache.unwrap_or_else(|| default_cache(recipe.as_deref())), 0, true),
    };
    if !dir.is_dir() {
        println!("{}: no cache", dir.display());
        return ExitCode::SUCCESS;
    }
    let result = meso_engine::DiskCache::open(&dir, limit).and_then(|c| if clear { c.clear() } else { c.gc() });
    match result {
        Ok(r) => {
            println!(
                "{}: removed {} entries ({} bytes), kept {} ({} bytes)",
                dir.display(),
                r.removed_entries,
                r.removed_bytes,
                r.kept_entries,
                r.kept_bytes
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

fn print_report(report: &RunReport) {
    let mut out = std::io::stdout().lock();
    for n in &report.nodes {
        let _ = writeln!(out, "{:>9} {:>9.3}s  {} ({})", n.status.as_str(), n.seconds, n.name, n.kind);
        if let Some(m) = &n.metrics {
            let figures: Vec<String> =
                m.iter().map(|(k, v)| format!("{k}={}", meso_nodes::report::table::readable(*v))).collect();
            let _ = writeln!(out, "{:>21}{}", "", figures.join(" "));
        }
        for f in &n.files {
            let _ = writeln!(out, "{:>21}wrote {}", "", f.display());
        }
    }
    let count = |s| report.with_status(s).len();
    let _ = writeln!(
        out,
        "{} ran, {} cached, {} left out, {} failed, {} skipped in {:.3}s",
        count(Status::Ran),
        count(Status::Cached),
        count(Status::LeftOut),
        count(Status::Failed),
        count(Status::Skipped),
        report.seconds
    );
}

fn print_failures(report: &RunReport) {
    for note in &report.notes {
        eprintln!("note: {note}");
    }
    for n in &report.nodes {
        if n.status == Status::Failed {
            eprintln!("error: node `{}` ({}) failed: {}", n.name, n.kind, n.error.as_deref().unwrap_or("?"));
        }
    }
}

fn report_json(recipe: &Path, report: &RunReport) -> String {
    let files: Vec<&Path> = report.files();
    serde_json::json!({
        "recipe": recipe,
        "ok": !report.failed(),
        "seconds": report.seconds,
        "nodes": report.nodes,
        "files": files,
        "notes": report.notes,
    })
    .to_string()
}

#[derive(Debug, thiserror::Error, miette::Diagnostic)]
#[error("{message}")]
struct RecipeDiagnostic {
    message: String,
    #[source_code]
    src: miette::NamedSource<String>,
    #[label("{label}")]
    span: miette::SourceSpan,
    label: String,
}

fn print_recipe_errors(errs: &RecipeErrors) {
    let color = std::io::stderr().is_terminal();
    let theme = if color { miette::GraphicalTheme::unicode() } else { miette::GraphicalTheme::unicode_nocolor() };
    let handler = miette::GraphicalReportHandler::new_themed(theme);
    let name = errs.file.display().to_string();
    for e in &errs.errors {
        if !quotable(&errs.source, e.span.start) {
            eprintln!("error: {name}:{e}");
            continue;
        }
        let label = match &e.node {
            Some(n) => format!("in node `{n}`"),
            None => "here".to_string(),
        };
        let len = e.span.end.saturating_sub(e.span.start).max(usize::from(!errs.source.is_empty()));
        let diag = RecipeDiagnostic {
            message: format!("{name}:{e}"),
            src: miette::NamedSource::new(name.clone(), errs.source.clone()),
            span: (
                e.span.start.min(errs.source.len()),
                len.min(errs.source.len() - e.span.start.min(errs.source.len())),
            )
                .into(),
            label,
        };
        let mut out = String::new();
        if handler.render_report(&mut out, &diag).is_err() {
            out = diag.message.clone();
        }
        eprintln!("{out}");
    }
    eprintln!("{} error(s) in {name}", errs.errors.len());
}

/// Whether the recipe line at `offset` is short enough to quote under the
/// message (a generated recipe may hold a 50 MB line); a long source is not
/// copied into every report either.
fn quotable(src: &str, offset: usize) -> bool {
    const MAX_LINE: usize = 400;
    const MAX_SOURCE: usize = 4 << 20;
    let offset = offset.min(src.len());
    let b = src.as_bytes();
    let start = b[..offset].iter().rposition(|&c| c == b'\n').map_or(0, |i| i + 1);
    let end = b[offset..].iter().position(|&c| c == b'\n').map_or(b.len(), |i| offset + i);
    src.len() <= MAX_SOURCE && end - start <= MAX_LINE
}

/// Progress bars per node, drawn on stderr; hidden when not visible.
struct Bars {
    multi: MultiProgress,
    bars: Mutex<HashMap<String, ProgressBar>>,
}

impl Bars {
    fn new(visible: bool) -> Self {
        let target = if visible { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() };
        Self { multi: MultiProgress::with_draw_target(target), bars: Mutex::new(HashMap::new()) }
    }
}

impl Progress for Bars {
    fn update(&self, node: &str, done: u64, total: u64, label: &str) {
        let mut bars = self.bars.lock().unwrap();
        let bar = bars.entry(node.to_string()).or_insert_with(|| {
            let style = ProgressStyle::with_template("{prefix:>16} [{bar:30}] {pos}/{len} {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> ");
            self.multi.add(ProgressBar::new(total).with_style(style).with_prefix(node.to_string()))
        });
        bar.set_length(total);
        bar.set_position(done);
        bar.set_message(label.to_string());
        if done >= total {
            bar.finish_and_clear();
            bars.remove(node);
        }
    }
}
