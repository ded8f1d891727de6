//! Engine behaviour, proved with small real nodes defined here: number lists
//! read from text files, scaled, summed, rounded, summarised and written.
//! Each test asserts the run report (what ran, what came from cache, what
//! was left out), under a name that states the rule.

use meso_engine::codec::{Reader, Writer};
use meso_engine::spanned::line_col;
use meso_engine::*;
use serde::{Deserialize, Serialize};
use std::any::Any;
use std::ops::ControlFlow;
use std::os::unix::fs::FileExt;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

#[derive(Debug, Clone, PartialEq)]
struct Numbers(Vec<f64>);

impl Data for Numbers {
    fn type_name(&self) -> &'static str {
        "Numbers"
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let mut w = Writer::new(out);
        w.u64(self.0.len() as u64);
        for x in &self.0 {
            w.f64(*x);
        }
    }
    fn resident_bytes(&self) -> u64 {
        self.0.len() as u64 * 8
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

fn decode_numbers(b: &[u8]) -> Result<Value, CodecError> {
    let mut r = Reader::new(b, "Numbers");
    let n = r.len(8)?;
    let v = (0..n).map(|_| r.f64()).collect::<Result<Vec<_>, _>>()?;
    r.finish()?;
    Ok(Arc::new(Numbers(v)))
}

const NUMBERS: &[&str] = &["Numbers"];

struct Read;
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ReadParams {
    path: PathBuf,
}
impl Node for Read {
    const KIND: &'static str = "Read";
    const VERSION: u32 = 1;
    const DOC: &'static str = "numbers from a text file, one per line";
    const INPUTS: &'static [Port] = &[];
    const OUTPUTS: &'static [Port] = &[Port::new("numbers", NUMBERS, "")];
    type Params = ReadParams;
    fn files(p: &ReadParams) -> Vec<FileInput> {
        vec![FileInput { field: "path".into(), path: p.path.clone() }]
    }
    fn run(p: &ReadParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let text = std::fs::read_to_string(ctx.input_path(&p.path))?;
        let v = text
            .split_whitespace()
            .map(|t| t.parse::<f64>().map_err(|e| NodeError::new(format!("`{t}`: {e}"))))
            .collect::<Result<Vec<_>, _>>()?;
        ctx.output("numbers", Numbers(v));
        Ok(())
    }
}

struct Scale;
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScaleParams {
    factor: f64,
    #[serde(default)]
    offset: f64,
}
impl Node for Scale {
    const KIND: &'static str = "Scale";
    const VERSION: u32 = 1;
    const DOC: &'static str = "x * factor + offset";
    const INPUTS: &'static [Port] = &[Port::new("input", NUMBERS, "")];
    const OUTPUTS: &'static [Port] = &[Port::new("out", NUMBERS, "")];
    type Params = ScaleParams;
    fn check(p: &ScaleParams) -> Result<(), ParamError> {
        if p.factor.is_finite() {
            Ok(())
        } else {
            Err(ParamError::field("factor", format!("must be finite, got {}", p.factor)))
        }
    }
    fn run(p: &ScaleParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let v = ctx.input::<Numbers>("input")?.0.iter().map(|x| x * p.factor + p.offset).collect();
        ctx.output("out", Numbers(v));
        Ok(())
    }
}

struct Round;
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct NoParams {}
impl Node for Round {
    const KIND: &'static str = "Round";
    const VERSION: u32 = 1;
    const DOC: &'static str = "rounds to integers";
    const INPUTS: &'static [Port] = &[Port::new("input", NUMBERS, "")];
    const OUTPUTS: &'static [Port] = &[Port::new("out", NUMBERS, "")];
    type Params = NoParams;
    fn run(_: &NoParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let v = ctx.input::<Numbers>("input")?.0.iter().map(|x| x.round()).collect();
        ctx.output("out", Numbers(v));
        Ok(())
    }
}

struct Sum;
impl Node for Sum {
    const KIND: &'static str = "Sum";
    const VERSION: u32 = 1;
    const DOC: &'static str = "element-wise sum of several lists";
    const INPUTS: &'static [Port] = &[Port::new("inputs", NUMBERS, "").many()];
    const OUTPUTS: &'static [Port] = &[Port::new("sum", NUMBERS, "")];
    type Params = NoParams;
    fn run(_: &NoParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let mut acc: Vec<f64> = Vec::new();
        for v in ctx.values("inputs") {
            let v = &v.as_any().downcast_ref::<Numbers>().ok_or_else(|| NodeError::new("not numbers"))?.0;
            if acc.is_empty() {
                acc = vec![0.0; v.len()];
            }
            if v.len() != acc.len() {
                return Err(NodeError::new(format!("lengths differ: {} and {}", acc.len(), v.len())));
            }
            acc.iter_mut().zip(v).for_each(|(a, b)| *a += b);
        }
        ctx.output("sum", Numbers(acc));
        Ok(())
    }
}

struct Stats;
impl Node for Stats {
    const KIND: &'static str = "Stats";
    const VERSION: u32 = 1;
    const DOC: &'static str = "count and mean";
    const INPUTS: &'static [Port] = &[Port::new("input", NUMBERS, "")];
    const OUTPUTS: &'static [Port] = &[Port::new("metrics", &["Metrics"], "")];
    type Params = NoParams;
    fn run(_: &NoParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let v = &ctx.input::<Numbers>("input")?.0;
        let mut m = Metrics::new();
        m.set("count", v.len() as f64).set("mean", v.iter().sum::<f64>() / v.len().max(1) as f64);
        ctx.output("metrics", m);
        Ok(())
    }
}

struct WriteText;
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct WriteParams {
    path: PathBuf,
}
impl Node for WriteText {
    const KIND: &'static str = "WriteText";
    const VERSION: u32 = 1;
    const DOC: &'static str = "writes numbers to a text file";
    const INPUTS: &'static [Port] = &[Port::new("input", NUMBERS, "")];
    const OUTPUTS: &'static [Port] = &[Port::new("metrics", &["Metrics"], "")];
    type Params = WriteParams;
    fn run(p: &WriteParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let v = &ctx.input::<Numbers>("input")?.0;
        let text: String = v.iter().map(|x| format!("{x}\n")).collect();
        ctx.write_file(&p.path, text.as_bytes())?;
        let mut m = Metrics::new();
        m.set("bytes", text.len() as f64);
        ctx.output("metrics", m);
        Ok(())
    }
}

struct Fail;
impl Node for Fail {
    const KIND: &'static str = "Fail";
    const VERSION: u32 = 1;
    const DOC: &'static str = "always fails";
    const INPUTS: &'static [Port] = &[Port::new("input", NUMBERS, "").optional()];
    const OUTPUTS: &'static [Port] = &[Port::new("out", NUMBERS, "")];
    type Params = NoParams;
    fn run(_: &NoParams, _: &mut Ctx) -> Result<(), NodeError> {
        Err(NodeError::new("this node always fails"))
    }
}

/// Weighted sum of several lists; a zero weight leaves its input out.
struct Blend;
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct BlendParams {
    weights: Vec<f64>,
}
impl Node for Blend {
    const KIND: &'static str = "Blend";
    const VERSION: u32 = 1;
    const DOC: &'static str = "weighted sum; zero weights are never read";
    const INPUTS: &'static [Port] = &[Port::new("inputs", NUMBERS, "").many()];
    const OUTPUTS: &'static [Port] = &[Port::new("out", NUMBERS, "")];
    type Params = BlendParams;
    fn unused_inputs(p: &BlendParams, _port: &str, bound: usize) -> Result<Vec<usize>, String> {
        if bound != p.weights.len() {
            return Err(format!("{bound} references for {} weights", p.weights.len()));
        }
        Ok((0..bound).filter(|&i| p.weights[i] == 0.0).collect())
    }
    fn run(p: &BlendParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let kept: Vec<f64> = p.weights.iter().copied().filter(|w| *w != 0.0).collect();
        let values = ctx.values("inputs");
        if values.len() != kept.len() {
            return Err(NodeError::new(format!("got {} inputs for {} non-zero weights", values.len(), kept.len())));
        }
        let mut acc: Vec<f64> = Vec::new();
        for (v, w) in values.iter().zip(kept) {
            let v = &v.as_any().downcast_ref::<Numbers>().ok_or_else(|| NodeError::new("not numbers"))?.0;
            acc.resize(v.len(), 0.0);
            acc.iter_mut().zip(v).for_each(|(a, b)| *a += w * b);
        }
        ctx.output("out", Numbers(acc));
        Ok(())
    }
}

/// Writes `name: sum` per bound input; sees the names through a `named` port.
struct Names;
impl Node for Names {
    const KIND: &'static str = "Names";
    const VERSION: u32 = 1;
    const DOC: &'static str = "writes the sum of every input under its node name";
    const INPUTS: &'static [Port] = &[Port::new("inputs", NUMBERS, "").many().named()];
    const OUTPUTS: &'static [Port] = &[Port::new("metrics", &["Metrics"], "")];
    type Params = WriteParams;
    fn run(p: &WriteParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let mut text = String::new();
        for (name, v) in ctx.input_names("inputs").iter().zip(ctx.values("inputs")) {
            let v = &v.as_any().downcast_ref::<Numbers>().ok_or_else(|| NodeError::new("not numbers"))?.0;
            text.push_str(&format!("{name}: {}\n", v.iter().sum::<f64>()));
        }
        ctx.write_file(&p.path, text.as_bytes())?;
        ctx.output("metrics", Metrics::new());
        Ok(())
    }
}

/// Metrics with an exact figure (the sum of its input) and a measured
/// time that differs on every run; `salt` changes its key and nothing else.
struct Timed;
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TimedParams {
    salt: u32,
}
impl Node for Timed {
    const KIND: &'static str = "Timed";
    const VERSION: u32 = 1;
    const DOC: &'static str = "sum, and how long it took";
    const INPUTS: &'static [Port] = &[Port::new("input", NUMBERS, "")];
    const OUTPUTS: &'static [Port] = &[Port::new("metrics", &["Metrics"], "")];
    type Params = TimedParams;
    fn run(_: &TimedParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let t0 = std::time::Instant::now();
        let sum: f64 = ctx.input::<Numbers>("input")?.0.iter().sum();
        std::thread::sleep(Duration::from_millis(2));
        let mut m = Metrics::new();
        m.set("sum", sum).set("sum_seconds", t0.elapsed().as_secs_f64());
        ctx.output("metrics", m);
        Ok(())
    }
}

/// Reads metrics: the number of figures and their total.
struct Figures;
impl Node for Figures {
    const KIND: &'static str = "Figures";
    const VERSION: u32 = 1;
    const DOC: &'static str = "every figure of some metrics as numbers";
    const INPUTS: &'static [Port] = &[Port::new("metrics", &["Metrics"], "")];
    const OUTPUTS: &'static [Port] = &[Port::new("out", NUMBERS, "")];
    type Params = NoParams;
    fn run(_: &NoParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let m = ctx.input::<Metrics>("metrics")?;
        ctx.output("out", Numbers(m.0.values().copied().collect()));
        Ok(())
    }
}

/// Declares a memory estimate and records how many run at once.
struct Heavy;
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct HeavyParams {
    bytes: u64,
    id: u32,
}
static HEAVY_NOW: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
static HEAVY_MAX: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
impl Node for Heavy {
    const KIND: &'static str = "Heavy";
    const VERSION: u32 = 1;
    const DOC: &'static str = "sleeps, having declared it needs `bytes` of memory";
    const INPUTS: &'static [Port] = &[];
    const OUTPUTS: &'static [Port] = &[Port::new("out", NUMBERS, "")];
    type Params = HeavyParams;
    fn memory_estimate(p: &HeavyParams, _: &InputSizes) -> u64 {
        p.bytes
    }
    fn run(p: &HeavyParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        use std::sync::atomic::Ordering::SeqCst;
        let now = HEAVY_NOW.fetch_add(1, SeqCst) + 1;
        HEAVY_MAX.fetch_max(now, SeqCst);
        std::thread::sleep(Duration::from_millis(150));
        HEAVY_NOW.fetch_sub(1, SeqCst);
        ctx.output("out", Numbers(vec![p.id as f64]));
        Ok(())
    }
}

fn registry() -> Registry {
    let mut r = Registry::new();
    r.register::<Timed>()
        .register::<Figures>()
        .register::<Heavy>()
        .register::<Blend>()
        .register::<Read>()
        .register::<Names>()
        .register::<Scale>()
        .register::<Round>()
        .register::<Sum>()
        .register::<Stats>()
        .register::<WriteText>()
        .register::<Fail>()
        .register_decoder("Numbers", decode_numbers);
    r
}

struct Fixture {
    dir: tempfile::TempDir,
}

impl Fixture {
    fn new() -> Self {
        let f = Self { dir: tempfile::tempdir().unwrap() };
        f.write("a.txt", "1 2 3");
        f.write("b.txt", "10 20 30");
        f
    }
    fn path(&self, p: &str) -> PathBuf {
        self.dir.path().join(p)
    }
    fn write(&self, p: &str, text: &str) {
        std::fs::write(self.path(p), text).unwrap();
    }
    fn cache(&self) -> PathBuf {
        self.path(".meso-cache")
    }
    fn engine(&self) -> Engine {
        Engine::new(registry()).with_disk_cache(&self.cache(), 1 << 30).unwrap()
    }
    fn opts(&self) -> RunOptions {
        RunOptions::new(&self.path("out"))
    }
    fn load(&self, engine: &Engine, name: &str, text: &str) -> Graph {
        self.write(name, text);
        engine.load(&self.path(name)).unwrap_or_else(|e| panic!("{e}"))
    }
}

const CHAIN: &str = r#"Recipe(
    version: 2,
    nodes: {
        "ra": Read(path: "a.txt"),
        "rb": Read(path: "b.txt"),
        "sa": Scale(input: "ra", factor: 2.0),
        "sb": Scale(input: "rb.numbers", factor: 0.5, offset: 1),
        "sum": Sum(inputs: ["sa", "sb.out"]),
        "stats": Stats(input: "sum"),
        "write": WriteText(input: "sum", path: "sum.txt"),
        "unused": Scale(input: "ra", factor: 3.0),
    },
    outputs: ["stats", "write"],
)"#;

#[test]
fn editing_one_input_file_reruns_only_its_dependents_and_a_second_run_is_fully_cached() {
    let f = Fixture::new();
    let engine = f.engine();
    let g = f.load(&engine, "r.ron", CHAIN);
    let r = engine.run(&g, &f.opts()).unwrap();
    assert_eq!(r.with_status(Status::Ran), ["ra", "rb", "sa", "sb", "sum", "stats", "write"]);
    assert_eq!(r.with_status(Status::LeftOut), ["unused"]);
    // sa = 2,4,6; sb = 6,11,16; sum = 8,15,22.
    assert_eq!(r.node("stats").unwrap().metrics.as_ref().unwrap()["mean"], 15.0);
    assert_eq!(std::fs::read_to_string(f.path("out/sum.txt")).unwrap(), "8\n15\n22\n");
    assert_eq!(r.files(), [f.path("out/sum.txt")]);

    // Same engine (memory cache) and a fresh engine (disk cache only).
    for e in [&engine, &f.engine()] {
        let r = e.run(&g, &f.opts()).unwrap();
        assert_eq!(r.with_status(Status::Cached), ["ra", "rb", "sa", "sb", "sum", "stats", "write"]);
        assert!(r.with_status(Status::Ran).is_empty());
    }

    f.write("a.txt", "1 2 4");
    let r = f.engine().run(&g, &f.opts()).unwrap();
    assert_eq!(r.with_status(Status::Ran), ["ra", "sa", "sum", "stats", "write"]);
    assert_eq!(r.with_status(Status::Cached), ["rb", "sb"]);
    assert_eq!(std::fs::read_to_string(f.path("out/sum.txt")).unwrap(), "8\n15\n24\n");
    assert_eq!(engine.run(&g, &f.opts()).unwrap().with_status(Status::Cached).len(), 7);
}

#[test]
fn target_runs_only_what_it_needs_and_leaves_the_rest_out() {
    let f = Fixture::new();
    let engine = f.engine();
    let g = f.load(&engine, "r.ron", CHAIN);
    let opts = RunOptions { targets: vec!["sb".into()], ..f.opts() };
    let r = engine.run(&g, &opts).unwrap();
    assert_eq!(r.with_status(Status::Ran), ["rb", "sb"]);
    assert_eq!(r.with_status(Status::LeftOut), ["ra", "sa", "sum", "stats", "write", "unused"]);
    assert!(!f.path("out/sum.txt").exists());
    let opts = RunOptions { targets: vec!["nope".into()], ..f.opts() };
    assert!(matches!(engine.run(&g, &opts), Err(RunError::UnknownTarget(t)) if t == "nope"));
}

#[test]
fn a_rerun_that_produces_the_same_bytes_does_not_rerun_its_dependents() {
    let f = Fixture::new();
    let engine = f.engine();
    let text = r#"Recipe(version: 2, nodes: {
        "ra": Read(path: "a.txt"),
        "round": Round(input: "ra"),
        "stats": Stats(input: "round"),
    }, outputs: ["stats"])"#;
    let g = f.load(&engine, "r.ron", text);
    assert_eq!(engine.run(&g, &f.opts()).unwrap().with_status(Status::Ran), ["ra", "round", "stats"]);
    f.write("a.txt", "1.1 2.2 2.9");
    let r = engine.run(&g, &f.opts()).unwrap();
    assert_eq!(r.with_status(Status::Ran), ["ra", "round"]);
    assert_eq!(r.with_status(Status::Cached), ["stats"]);
    assert_eq!(r.node("stats").unwrap().metrics.as_ref().unwrap()["mean"], 2.0);
}

#[test]
fn parameter_spelling_and_node_position_do_not_change_keys() {
    let f = Fixture::new();
    let engine = f.engine();
    let g1 = f.load(
        &engine,
        "r1.ron",
        r#"Recipe(version: 2, nodes: {"x": Read(path: "a.txt"), "y": Scale(input: "x", factor: 2, offset: -0.0)}, outputs: ["y"])"#,
    );
    let g2 = f.load(
        &engine,
        "r2.ron",
        r#"Recipe(version: 2, nodes: {"other": Read(path: "b.txt"), "renamed": Scale(factor: 2.0, input: "r"), "r": Read(path: "a.txt")}, outputs: ["renamed"])"#,
    );
    let r1 = engine.run(&g1, &f.opts()).unwrap();
    let r2 = engine.run(&g2, &f.opts()).unwrap();
    assert_eq!(r2.with_status(Status::Cached), ["renamed", "r"]);
    assert_eq!(r1.node("y").unwrap().key, r2.node("renamed").unwrap().key);
    let g3 = f.load(
        &engine,
        "r3.ron",
        r#"Recipe(version: 2, nodes: {"x": Read(path: "a.txt"), "y": Scale(input: "x", factor: 2, offset: 0.001)}, outputs: ["y"])"#,
    );
    let r3 = engine.run(&g3, &f.opts()).unwrap();
    assert_eq!(r3.with_status(Status::Ran), ["y"]);
}

/// Byte offset of the `n`th occurrence of `needle`, as line:column.
fn pos(text: &str, needle: &str, n: usize) -> (usize, usize) {
    let off = text.match_indices(needle).nth(n).unwrap_or_else(|| panic!("{needle} not in text")).0;
    line_col(text, off)
}

#[track_caller]
fn assert_error(errs: &RecipeErrors, node: Option<&str>, at: (usize, usize), contains: &str) {
    let found = errs
        .errors
        .iter()
        .any(|e| e.node.as_deref() == node && (e.line, e.column) == at && e.message.contains(contains));
    assert!(found, "no error for node {node:?} at {at:?} containing {contains:?} in:\n{errs}");
    let line = format!("{}:{}:", at.0, at.1);
    assert!(errs.to_string().contains(&line));
}

#[test]
fn every_validation_error_is_reported_with_its_node_and_line_and_column() {
    let f = Fixture::new();
    let engine = f.engine();
    let text = r#"Recipe(
    version: 2,
    nodes: {
        "ra": Read(path: "a.txt"),
        "kind": Blur(radius: 2),
        "field": Scale(input: "ra", factor: 2.0, colour: 3),
        "missing": Scale(factor: 2.0),
        "dangling": Scale(input: "nowhere", factor: 2.0),
        "port": Scale(input: "ra.pixels", factor: 2.0),
        "type": Scale(input: "stats", factor: 2.0),
        "stats": Stats(input: "ra"),
        "badtype": Scale(input: "ra", factor: "two"),
        "check": Scale(input: "ra", factor: inf),
        "file": Read(path: "no-such-file.txt"),
        "many": Sum(inputs: 3),
    },
    outputs: ["stats", "ghost"],
)"#;
    f.write("bad.ron", text);
    let errs = engine.load(&f.path("bad.ron")).unwrap_err();
    assert_error(&errs, Some("kind"), pos(text, "Blur", 0), "unknown node kind `Blur`");
    assert_error(&errs, Some("field"), pos(text, "colour", 0), "unknown field `colour`");
    assert_error(&errs, Some("missing"), pos(text, "Scale(factor", 0), "missing required input `input`");
    assert_error(&errs, Some("dangling"), pos(text, "\"nowhere\"", 0), "undefined node `nowhere`");
    assert_error(&errs, Some("port"), pos(text, "\"ra.pixels\"", 0), "no output `pixels`");
    assert_error(&errs, Some("type"), pos(text, "\"stats\", factor", 0), "type mismatch");
    assert_error(&errs, Some("badtype"), pos(text, "\"two\"", 0), "expected f64");
    assert_error(&errs, Some("check"), pos(text, "inf", 0), "`factor`: must be finite");
    assert_error(&errs, Some("file"), pos(text, "\"no-such-file.txt\"", 0), "does not exist");
    assert_error(&errs, Some("many"), pos(text, "3),", 1), "takes a list");
    assert_error(&errs, None, pos(text, "\"ghost\"", 0), "`ghost` is not a node");
    assert_eq!(errs.errors.len(), 11, "{errs}");

    let cyc = r#"Recipe(version: 2, nodes: {
        "ra": Read(path: "a.txt"),
        "x": Scale(input: "z", factor: 1.0),
        "y": Scale(input: "x", factor: 1.0),
        "z": Sum(inputs: ["y", "ra"]),
    }, outputs: ["z"])"#;
    f.write("cycle.ron", cyc);
    let errs = engine.load(&f.path("cycle.ron")).unwrap_err();
    assert_error(&errs, Some("x"), pos(cyc, "Scale", 0), "cycle: x -> y -> z -> x");
    assert_eq!(errs.errors.len(), 1);

    let syntax = "Recipe(version: 2, nodes: {\n  \"a\": Read(path: \"a.txt\")\n  \"b\": Read(path: \"b.txt\"),\n}, outputs: [\"a\"])";
    f.write("syntax.ron", syntax);
    let errs = engine.load(&f.path("syntax.ron")).unwrap_err();
    assert_error(&errs, None, (3, 3), "syntax error");
}

#[test]
fn a_version_1_recipe_is_upgraded_and_gives_the_same_keys() {
    let f = Fixture::new();
    let engine = f.engine();
    let v1 = r#"Recipe(
    version: 1,
    nodes: {
        "ra": Read(path: "a.txt"),
        "rb": Read(path: "b.txt"),
        "sa": Scale(factor: 2.0, inputs: {"input": "ra"}),
        "sb": Scale(factor: 0.5, offset: 1, inputs: {"input": "rb.numbers"}),
        "sum": Sum(inputs: {"inputs": ["sa", "sb.out"]}),
        "stats": Stats(inputs: {"input": "sum"}),
    },
    requested: ["stats"],
)"#;
    let g1 = f.load(&engine, "v1.ron", v1);
    assert_eq!(g1.source_version, 1);
    let r1 = engine.run(&g1, &f.opts()).unwrap();
    let g2 = f.load(&engine, "v2.ron", CHAIN);
    let r2 = engine.run(&g2, &RunOptions { targets: vec!["stats".into()], ..f.opts() }).unwrap();
    assert_eq!(r2.with_status(Status::Cached), ["ra", "rb", "sa", "sb", "sum", "stats"]);
    assert_eq!(r1.node("stats").unwrap().key, r2.node("stats").unwrap().key);
    // An error in a version-1 file points into that file.
    let bad = v1.replace("\"input\": \"ra\"", "\"input\": \"rx\"");
    f.write("v1bad.ron", &bad);
    let errs = engine.load(&f.path("v1bad.ron")).unwrap_err();
    assert_error(&errs, Some("sa"), pos(&bad, "\"rx\"", 0), "undefined node `rx`");
}

fn outputs_of(r: &RunReport) -> Vec<(String, Option<String>, String)> {
    r.nodes
        .iter()
        .map(|n| {
            let files: String = n.files.iter().map(|p| std::fs::read_to_string(p).unwrap()).collect();
            (n.name.clone(), n.key.clone(), files + &format!("{:?}", n.metrics))
        })
        .collect()
}

#[test]
fn corrupt_or_half_written_cache_entries_are_discarded_and_recomputed_identically() {
    let f = Fixture::new();
    let g = f.load(&f.engine(), "r.ron", CHAIN);
    let first = f.engine().run(&g, &f.opts()).unwrap();
    let want = outputs_of(&first);

    let objects: Vec<PathBuf> =
        std::fs::read_dir(f.cache().join("objects")).unwrap().map(|e| e.unwrap().path()).collect();
    assert!(objects.len() >= 6, "{objects:?}");
    // Flip one payload byte in one object, truncate another, replace a third
    // with garbage, and leave a killed writer's temporary file behind.
    let mut b = std::fs::read(&objects[0]).unwrap();
    let last = b.len() - 1;
    b[last] ^= 0x40;
    std::fs::write(&objects[0], &b).unwrap();
    let b = std::fs::read(&objects[1]).unwrap();
    std::fs::write(&objects[1], &b[..b.len() / 2]).unwrap();
    std::fs::write(&objects[2], b"garbage").unwrap();
    std::fs::write(f.cache().join("objects").join(".x.123.0.tmp"), b"MESOOBJ\0half").unwrap();
    let nodes: Vec<PathBuf> = std::fs::read_dir(f.cache().join("nodes")).unwrap().map(|e| e.unwrap().path()).collect();
    let b = std::fs::read(&nodes[0]).unwrap();
    std::fs::write(&nodes[0], &b[..b.len() - 3]).unwrap();

    let second = f.engine().run(&g, &f.opts()).unwrap();
    let reran = second.with_status(Status::Ran);
    assert!(reran.len() >= 3, "corrupt entries must re-run their nodes: {reran:?}");
    assert!(second.notes.iter().filter(|n| n.contains("corrupt")).count() >= 3, "{:?}", second.notes);
    assert_eq!(outputs_of(&second), want);
    // And the repaired cache serves everything.
    let third = f.engine().run(&g, &f.opts()).unwrap();
    assert_eq!(third.with_status(Status::Cached).len(), 7);
    assert_eq!(outputs_of(&third), want);
    // The gc removes the leftover temporary file.
    f.engine().disk().unwrap().gc().unwrap();
    assert!(!f.cache().join("objects").join(".x.123.0.tmp").exists());
}

#[test]
fn a_cached_node_whose_written_file_was_deleted_or_edited_reruns() {
    let f = Fixture::new();
    let engine = f.engine();
    let g = f.load(&engine, "r.ron", CHAIN);
    engine.run(&g, &f.opts()).unwrap();
    std::fs::remove_file(f.path("out/sum.txt")).unwrap();
    let r = engine.run(&g, &f.opts()).unwrap();
    assert_eq!(r.with_status(Status::Ran), ["write"]);
    assert_eq!(std::fs::read_to_string(f.path("out/sum.txt")).unwrap(), "8\n15\n22\n");
    std::fs::write(f.path("out/sum.txt"), "edited").unwrap();
    assert_eq!(f.engine().run(&g, &f.opts()).unwrap().with_status(Status::Ran), ["write"]);
    // Another output directory has no file yet.
    let other = RunOptions::new(&f.path("out2"));
    assert_eq!(engine.run(&g, &other).unwrap().with_status(Status::Ran), ["write"]);
    assert!(f.path("out2/sum.txt").is_file());
}

#[test]
fn results_are_identical_with_one_and_two_threads() {
    let f = Fixture::new();
    let g = f.load(&f.engine(), "r.ron", CHAIN);
    let mut reports = Vec::new();
    for threads in [1, 2] {
        let opts = RunOptions { threads: Some(threads), ..RunOptions::new(&f.path(&format!("out{threads}"))) };
        let r = Engine::new(registry()).run(&g, &opts).unwrap();
        assert_eq!(r.with_status(Status::Ran).len(), 7);
        let files: Vec<String> = r.files().iter().map(|p| std::fs::read_to_string(p).unwrap()).collect();
        let keys: Vec<_> = r.nodes.iter().map(|n| (n.key.clone(), n.metrics.clone())).collect();
        reports.push((keys, files));
    }
    assert_eq!(reports[0], reports[1]);
}

#[test]
fn a_failing_node_is_reported_and_its_dependents_are_skipped() {
    let f = Fixture::new();
    let engine = f.engine();
    let g = f.load(
        &engine,
        "r.ron",
        r#"Recipe(version: 2, nodes: {"ra": Read(path: "a.txt"), "bad": Fail(input: "ra"), "after": Stats(input: "bad"), "ok": Stats(input: "ra")}, outputs: ["after", "ok"])"#,
    );
    let r = engine.run(&g, &f.opts()).unwrap();
    assert!(r.failed());
    assert_eq!(r.with_status(Status::Failed), ["bad"]);
    assert_eq!(r.with_status(Status::Skipped), ["after"]);
    assert_eq!(r.with_status(Status::Ran), ["ra", "ok"]);
    assert!(r.node("bad").unwrap().error.as_deref().unwrap().contains("always fails"));
    // A node that cannot parse its file fails at run time with the reason.
    f.write("a.txt", "1 x");
    let r = engine.run(&g, &f.opts()).unwrap();
    assert!(r.node("ra").unwrap().error.as_deref().unwrap().contains("`x`"));
}

#[test]
fn concurrent_runs_on_one_cache_both_succeed_with_identical_results() {
    let f = Fixture::new();
    let g = f.load(&f.engine(), "r.ron", CHAIN);
    let reports: Vec<RunReport> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..2)
            .map(|i| {
                let f = &f;
                let g = &g;
                s.spawn(move || f.engine().run(g, &RunOptions::new(&f.path(&format!("c{i}")))).unwrap())
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for r in &reports {
        assert!(!r.failed());
        assert_eq!(std::fs::read_to_string(r.files()[0]).unwrap(), "8\n15\n22\n");
    }
    let keys = |r: &RunReport| r.nodes.iter().map(|n| n.key.clone()).collect::<Vec<_>>();
    assert_eq!(keys(&reports[0]), keys(&reports[1]));
    assert_eq!(f.engine().run(&g, &f.opts()).unwrap().with_status(Status::Ran), ["write"]);
}

#[test]
fn eviction_keeps_the_cache_under_its_limit_and_never_runs_while_another_process_uses_it() {
    let f = Fixture::new();
    let g = f.load(&f.engine(), "r.ron", CHAIN);
    f.engine().run(&g, &f.opts()).unwrap();
    let full = DiskCache::open(&f.cache(), 1 << 30).unwrap();
    let size = full.size();
    assert!(size > 0);
    let small = DiskCache::open(&f.cache(), size / 2).unwrap();
    {
        let _other = full.lock_run().unwrap();
        assert!(matches!(small.gc(), Err(CacheError::Busy { .. })));
        assert!(matches!(small.clear(), Err(CacheError::Busy { .. })));
        assert_eq!(full.size(), size);
    }
    let r = small.gc().unwrap();
    assert!(r.removed_entries > 0 && small.size() <= size / 2, "{r:?}");
    // A run with a tiny limit evicts after itself and still reports success.
    let engine = Engine::new(registry()).with_disk_cache(&f.cache(), 1).unwrap();
    let r = engine.run(&g, &f.opts()).unwrap();
    assert!(!r.failed());
    assert!(r.notes.iter().any(|n| n.contains("evicted")), "{:?}", r.notes);
    assert_eq!(full.size(), 0);
    full.clear().unwrap();
}

#[test]
fn plan_marks_cached_and_stale_nodes_without_running() {
    let f = Fixture::new();
    let engine = f.engine();
    let g = f.load(&engine, "r.ron", CHAIN);
    let plan = engine.plan(&g, &[]).unwrap();
    assert!(plan[..7].iter().all(|s| *s == PlanState::Stale));
    assert_eq!(plan[7], PlanState::LeftOut);
    engine.run(&g, &f.opts()).unwrap();
    f.write("b.txt", "1 1 1");
    let plan = f.engine().plan(&g, &[]).unwrap();
    use PlanState::*;
    assert_eq!(plan, [Cached, Stale, Cached, Stale, Stale, Stale, Stale, LeftOut]);
}

#[test]
fn watch_rebuilds_only_stale_nodes_and_survives_a_broken_recipe() {
    let f = Fixture::new();
    f.write("w.ron", CHAIN);
    let engine = Engine::new(registry());
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let recipe = f.path("w.ron");
    std::thread::scope(|s| {
        let h = s.spawn(|| {
            let mut n = 0;
            watch(&engine, &recipe, &f.opts(), Duration::from_millis(150), |ev| {
                let line = match ev {
                    WatchEvent::Built(r) => format!("ran {:?}", r.with_status(Status::Ran)),
                    WatchEvent::Invalid(e) => format!("invalid {e}"),
                    WatchEvent::Failed(e) => format!("failed {e}"),
                };
                tx.send(line).unwrap();
                n += 1;
                if n == 4 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            })
            .unwrap();
        });
        let next = || rx.recv_timeout(Duration::from_secs(20)).expect("watch event");
        assert!(next().starts_with("ran [\"ra\", \"rb\""));
        // A burst of saves, one written through a temporary file and rename: one rebuild.
        std::thread::sleep(Duration::from_millis(100));
        f.write("b.txt", "0 0 0");
        f.write("b.txt.tmp", "5 5 5");
        std::fs::rename(f.path("b.txt.tmp"), f.path("b.txt")).unwrap();
        assert_eq!(next(), r#"ran ["rb", "sb", "sum", "stats", "write"]"#);
        f.write("w.ron", &CHAIN[..CHAIN.len() / 2]);
        let e = next();
        assert!(e.starts_with("invalid") && e.contains("w.ron:"), "{e}");
        f.write("w.ron", &CHAIN.replace("factor: 3.0", "factor: 4.0"));
        assert_eq!(next(), "ran []");
        h.join().unwrap();
    });
    assert!(rx.try_recv().is_err(), "exactly one rebuild per burst");
}

#[test]
fn watch_turns_hundreds_of_saves_in_a_burst_into_one_rebuild_of_the_last_content() {
    let f = Fixture::new();
    f.write("w.ron", CHAIN);
    let engine = Engine::new(registry());
    let (tx, rx) = std::sync::mpsc::channel::<(Vec<String>, Option<f64>)>();
    let recipe = f.path("w.ron");
    std::thread::scope(|s| {
        s.spawn(|| {
            let mut n = 0;
            watch(&engine, &recipe, &f.opts(), Duration::from_millis(250), |ev| {
                let WatchEvent::Built(r) = ev else { panic!("unexpected event") };
                let ran = r.with_status(Status::Ran).into_iter().map(String::from).collect();
                tx.send((ran, r.node("stats").unwrap().metrics.as_ref().map(|m| m["mean"]))).unwrap();
                n += 1;
                if n == 3 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            })
            .unwrap();
        });
        let next = || rx.recv_timeout(Duration::from_secs(20)).expect("watch event");
        assert_eq!(next().0.len(), 7);
        std::thread::sleep(Duration::from_millis(100));
        for i in 0..300 {
            f.write("a.txt", &format!("{i} {i} {i}"));
        }
        f.write("a.txt", "7 7 7");
        // sa = 14, sb = 6 11 16, sum = 20 25 30.
        let (ran, mean) = next();
        assert_eq!(ran, ["ra", "sa", "sum", "stats", "write"]);
        assert_eq!(mean, Some(25.0));
        assert!(rx.recv_timeout(Duration::from_millis(700)).is_err(), "a second rebuild for one burst");
        f.write("a.txt", "1 2 3");
        assert_eq!(next().1, Some(15.0));
    });
}

#[test]
fn a_cache_that_cannot_be_written_is_reported_and_the_run_still_succeeds() {
    let f = Fixture::new();
    let engine = f.engine();
    let g = f.load(&engine, "r.ron", CHAIN);
    engine.run(&g, &f.opts()).unwrap();
    let before = std::fs::read_to_string(f.path("out/sum.txt")).unwrap();
    // The objects directory becomes a file: every store fails.
    std::fs::remove_dir_all(f.cache().join("objects")).unwrap();
    std::fs::write(f.cache().join("objects"), b"").unwrap();
    f.write("a.txt", "1 2 4");
    let r = engine.run(&g, &f.opts()).unwrap();
    assert!(!r.failed());
    assert_eq!(r.with_status(Status::Ran), ["ra", "sa", "sum", "stats", "write"]);
    let notes: Vec<&String> = r.notes.iter().filter(|n| n.contains("result not cached")).collect();
    assert_eq!(notes.len(), 5, "{:?}", r.notes);
    assert!(notes[0].contains(".meso-cache"), "the note names the cache directory: {}", notes[0]);
    assert_ne!(std::fs::read_to_string(f.path("out/sum.txt")).unwrap(), before);
    // A cache directory that cannot be opened is a clear error naming it.
    let err = Engine::new(registry()).with_disk_cache(&f.cache(), 1).err().unwrap();
    assert!(err.to_string().contains(".meso-cache"), "{err}");
    let err = Engine::new(registry()).with_disk_cache(&f.path("a.txt").join("cache"), 1).err().unwrap();
    assert!(err.to_string().contains("a.txt"), "{err}");
}

fn sweep_recipe(factors: &str) -> String {
    format!(
        r#"Recipe(
    version: 2,
    nodes: {{
        "ra": Read(path: "a.txt"),
        "s": Sweep(
            grid: {{ "factor": [{factors}], "offset": [0, 100] }},
            nodes: {{
                "scale": Scale(input: "ra", factor: "$factor", offset: "$offset"),
                "stats": Stats(input: "scale"),
                "write": WriteText(input: "scale.out", path: "scaled-${{factor}}-${{offset}}.txt"),
            }},
        ),
        "sum": Sum(inputs: ["s/scale.out"]),
        "names": Names(inputs: "s/scale", path: "names.txt"),
    }},
    outputs: ["sum", "names", "s/stats", "s/write"],
)"#
    )
}

fn ran_instances(r: &RunReport) -> Vec<&str> {
    r.with_status(Status::Ran).into_iter().filter(|n| n.starts_with("s/")).collect()
}

#[test]
fn a_sweep_instantiates_its_subgraph_per_point_and_extending_it_runs_only_the_new_points() {
    let f = Fixture::new();
    let engine = f.engine();
    let g = f.load(&engine, "sweep.ron", &sweep_recipe("1, 2"));
    let r = engine.run(&g, &f.opts()).unwrap();
    assert!(!r.failed(), "{r:?}");
    // 2 factors x 2 offsets x 3 template nodes, first grid key slowest.
    assert_eq!(ran_instances(&r).len(), 12, "{:?}", ran_instances(&r));
    let names = std::fs::read_to_string(f.path("out/names.txt")).unwrap();
    assert_eq!(
        names,
        "s/scale[factor=1,offset=0]: 6\ns/scale[factor=1,offset=100]: 306\n\
         s/scale[factor=2,offset=0]: 12\ns/scale[factor=2,offset=100]: 312\n"
    );
    assert_eq!(std::fs::read_to_string(f.path("out/scaled-2-100.txt")).unwrap(), "102\n104\n106\n");
    let sum_key = r.node("sum").unwrap().key.clone();

    // One more factor: exactly its 2 points x 3 nodes run; every old instance is cached.
    let engine = f.engine();
    let g = f.load(&engine, "sweep.ron", &sweep_recipe("1, 2, 3"));
    let r = engine.run(&g, &f.opts()).unwrap();
    assert!(!r.failed(), "{r:?}");
    let mut ran = ran_instances(&r);
    ran.sort();
    assert_eq!(
        ran,
        [
            "s/scale[factor=3,offset=0]",
            "s/scale[factor=3,offset=100]",
            "s/stats[factor=3,offset=0]",
            "s/stats[factor=3,offset=100]",
            "s/write[factor=3,offset=0]",
            "s/write[factor=3,offset=100]",
        ]
    );
    let cached: Vec<&str> = r.with_status(Status::Cached).into_iter().filter(|n| n.starts_with("s/")).collect();
    assert_eq!(cached.len(), 12);
    assert_eq!(r.status("sum"), Some(Status::Ran));
    assert_ne!(r.node("sum").unwrap().key, sum_key);
    assert_eq!(std::fs::read_to_string(f.path("out/scaled-3-0.txt")).unwrap(), "3\n6\n9\n");

    // A point list is the same instances as the grid.
    let engine = f.engine();
    let text = sweep_recipe("1").replace(
        r#"grid: { "factor": [1], "offset": [0, 100] }"#,
        r#"points: [{ "factor": 1, "offset": 0 }, { "factor": 1, "offset": 100 }]"#,
    );
    let g = f.load(&engine, "points.ron", &text);
    let r = engine.run(&g, &f.opts()).unwrap();
    assert!(ran_instances(&r).is_empty(), "all points were computed before: {:?}", ran_instances(&r));
}

#[test]
fn renaming_a_node_bound_to_a_named_port_reruns_its_reader() {
    let f = Fixture::new();
    let engine = f.engine();
    let text = r#"Recipe(version: 2, nodes: {
        "ra": Read(path: "a.txt"),
        "first": Scale(input: "ra", factor: 1),
        "names": Names(inputs: ["first"], path: "n.txt"),
        "sum": Sum(inputs: ["first"]),
    }, outputs: ["names", "sum"])"#;
    let g = f.load(&engine, "n.ron", text);
    engine.run(&g, &f.opts()).unwrap();
    let g = f.load(&engine, "n.ron", &text.replace("first", "second"));
    let r = engine.run(&g, &f.opts()).unwrap();
    assert_eq!(r.status("second"), Some(Status::Cached));
    assert_eq!(r.status("sum"), Some(Status::Cached), "an unnamed port does not see the rename");
    assert_eq!(r.status("names"), Some(Status::Ran));
    assert_eq!(std::fs::read_to_string(f.path("out/n.txt")).unwrap(), "second: 6\n");
}

#[test]
fn sweep_mistakes_are_reported_with_node_and_position() {
    let f = Fixture::new();
    let engine = f.engine();
    let cases: &[(&str, &str, &str)] = &[
        (r#""scale": Scale(input: "ra", factor: "$factr")"#, "\"$factr\"", "unknown sweep variable `$factr`"),
        (r#""scale": Scale(input: "ra", factor: "$factor", bogus: 1)"#, "bogus", "unknown field `bogus`"),
    ];
    for (template, at, msg) in cases {
        let text = format!(
            r#"Recipe(version: 2, nodes: {{
        "ra": Read(path: "a.txt"),
        "s": Sweep(grid: {{ "factor": [1, 2] }}, nodes: {{ {template} }}),
    }}, outputs: ["s"])"#
        );
        f.write("bad.ron", &text);
        let errs = engine.load(&f.path("bad.ron")).unwrap_err();
        assert_error(&errs, Some("s/scale[factor=1]"), pos(&text, at, 0), msg);
    }
    let whole = r#"Recipe(version: 2, nodes: {
        "ra": Read(path: "a.txt"),
        "s": Sweep(grid: { "factor": [1, 2] }, nodes: { "scale": Scale(input: "ra", factor: "$factor") }),
        "stats": Stats(input: "s/scale"),
        "e": Sweep(grid: { "factor": [] }, nodes: { "x": Scale(input: "ra", factor: 1) }),
        "n": Sweep(grid: { "factor": [1] }, nodes: { "x": Sweep(grid: {}, nodes: {}) }),
    }, outputs: ["stats"])"#;
    f.write("bad.ron", whole);
    let errs = engine.load(&f.path("bad.ron")).unwrap_err();
    assert_error(&errs, Some("stats"), pos(whole, "\"s/scale\"", 0), "stands for 2 sweep instances");
    assert_error(&errs, Some("e"), pos(whole, "[]", 0), "has no values");
    assert_error(&errs, Some("n"), pos(whole, "Sweep(grid: {}", 0), "do not nest");
}

#[test]
fn inputs_a_node_declares_unused_are_never_computed_and_a_wrong_count_is_a_recipe_error() {
    let f = Fixture::new();
    let engine = f.engine();
    let text = |weights: &str| {
        format!(
            r#"Recipe(version: 2, nodes: {{
                "ra": Read(path: "a.txt"), "rb": Read(path: "b.txt"),
                "sa": Scale(input: "ra", factor: 2.0), "sb": Scale(input: "rb", factor: 3.0),
                "blend": Blend(inputs: ["sa", "sb"], weights: {weights}),
                "stats": Stats(input: "blend"),
            }}, outputs: ["stats"])"#
        )
    };
    let g = f.load(&engine, "r.ron", &text("[0.5, 0.0]"));
    let r = engine.run(&g, &f.opts()).unwrap();
    assert_eq!(r.with_status(Status::Ran), ["ra", "sa", "blend", "stats"]);
    assert_eq!(r.with_status(Status::LeftOut), ["rb", "sb"]);
    // 0.5 * 2 * (1, 2, 3) has mean 2.
    assert_eq!(r.node("stats").unwrap().metrics.as_ref().unwrap()["mean"], 2.0);
    // Both weights non-zero: everything runs; 0.5 * (2, 4, 6) + 1 * (30, 60, 90) has mean 62.
    let g = f.load(&engine, "r.ron", &text("[0.5, 1.0]"));
    let r = engine.run(&g, &f.opts()).unwrap();
    assert_eq!(r.with_status(Status::Ran), ["rb", "sb", "blend", "stats"]);
    assert_eq!(r.node("stats").unwrap().metrics.as_ref().unwrap()["mean"], 62.0);
    f.write("bad.ron", &text("[1.0]"));
    let errs = engine.load(&f.path("bad.ron")).unwrap_err();
    let src = text("[1.0]");
    assert_error(&errs, Some("blend"), pos(&src, "[\"sa\"", 0), "input `inputs`: 2 references for 1 weights");
}

#[test]
fn timing_metrics_are_out_of_the_content_hash_so_a_rerun_reproducing_the_exact_metrics_backdates() {
    let f = Fixture::new();
    let recipe = |salt: u32| {
        format!(
            r#"Recipe(version: 2, nodes: {{"ra": Read(path: "a.txt"), "t": Timed(input: "ra", salt: {salt}), "fig": Figures(metrics: "t")}}, outputs: ["fig", "t"])"#
        )
    };
    let g = f.load(&f.engine(), "r.ron", &recipe(1));
    let first = f.engine().run(&g, &f.opts()).unwrap();
    assert_eq!(first.with_status(Status::Ran), ["ra", "t", "fig"]);
    let g = f.load(&f.engine(), "r.ron", &recipe(2));
    let second = f.engine().run(&g, &f.opts()).unwrap();
    // `t` re-ran and measured another time, but its exact figures are the
    // same: `fig` is keyed on them only and comes from cache.
    assert_eq!(second.with_status(Status::Ran), ["t"]);
    assert_eq!(second.status("fig"), Some(Status::Cached));
    let secs = |r: &RunReport| r.node("t").unwrap().metrics.as_ref().unwrap()["sum_seconds"];
    assert_ne!(secs(&first), secs(&second), "the report keeps the new timing");
    assert_eq!(second.node("t").unwrap().metrics.as_ref().unwrap()["sum"], 6.0);
    // An exact figure that changes still ripples.
    f.write("a.txt", "1 2 4");
    let third = f.engine().run(&g, &f.opts()).unwrap();
    assert_eq!(third.with_status(Status::Ran), ["ra", "t", "fig"]);
}

fn entries(dir: &std::path::Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| !p.file_name().unwrap().to_string_lossy().starts_with('.'))
        .collect();
    v.sort();
    v
}

fn swap(a: &std::path::Path, b: &std::path::Path) {
    let tmp = a.with_extension("swap");
    std::fs::rename(a, &tmp).unwrap();
    std::fs::rename(b, a).unwrap();
    std::fs::rename(&tmp, b).unwrap();
}

#[test]
fn swapped_cache_entries_are_detected_by_the_key_and_hash_they_carry_and_recomputed() {
    let f = Fixture::new();
    let g = f.load(&f.engine(), "r.ron", CHAIN);
    let want = outputs_of(&f.engine().run(&g, &f.opts()).unwrap());
    // Swap every pair of node entries, then every pair of objects.
    for sub in ["nodes", "objects"] {
        let e = entries(&f.cache().join(sub));
        assert!(e.len() >= 6, "{e:?}");
        for pair in e.chunks_exact(2) {
            swap(&pair[0], &pair[1]);
        }
        let r = f.engine().run(&g, &f.opts()).unwrap();
        assert!(!r.with_status(Status::Ran).is_empty(), "{sub}: swapped entries must not be served");
        assert!(r.notes.iter().any(|n| n.contains("swapped entry")), "{sub}: {:?}", r.notes);
        assert_eq!(outputs_of(&r), want, "{sub}: results are the true ones");
        let again = f.engine().run(&g, &f.opts()).unwrap();
        assert_eq!(again.with_status(Status::Cached).len(), 7, "{sub}: repaired");
        assert_eq!(outputs_of(&again), want);
    }
}

#[test]
fn cache_objects_that_are_symlinks_fifos_or_oversized_are_refused_by_type_and_size_without_reading() {
    let f = Fixture::new();
    let g = f.load(&f.engine(), "r.ron", CHAIN);
    let want = outputs_of(&f.engine().run(&g, &f.opts()).unwrap());
    let objects = entries(&f.cache().join("objects"));
    assert!(objects.len() >= 3);
    // A symlink to /dev/zero, a FIFO, and a 3 GB sparse file with a valid header.
    std::fs::remove_file(&objects[0]).unwrap();
    std::os::unix::fs::symlink("/dev/zero", &objects[0]).unwrap();
    std::fs::remove_file(&objects[1]).unwrap();
    let c = std::ffi::CString::new(objects[1].as_os_str().as_encoded_bytes()).unwrap();
    assert_eq!(unsafe { libc_mkfifo(c.as_ptr(), 0o644) }, 0);
    std::fs::File::options().write(true).open(&objects[2]).unwrap().set_len(3 << 30).unwrap();
    let opts = RunOptions { memory_budget: 64 << 20, ..f.opts() };
    let r = f.engine().run(&g, &opts).unwrap();
    assert!(!r.failed(), "{:?}", r.nodes);
    assert_eq!(outputs_of(&r), want);
    let notes = r.notes.join("\n");
    assert!(notes.contains("symbolic link"), "{notes}");
    assert!(notes.contains("not a regular file (a FIFO)"), "{notes}");
    assert!(notes.contains("truncated or padded"), "{notes}");
    let again = f.engine().run(&g, &f.opts()).unwrap();
    assert_eq!(again.with_status(Status::Cached).len(), 7);
}

extern "C" {
    #[link_name = "mkfifo"]
    fn libc_mkfifo(path: *const std::ffi::c_char, mode: u32) -> i32;
}

#[test]
fn a_cached_value_is_read_only_when_a_running_node_needs_it_and_a_corrupt_one_is_recomputed_then() {
    let f = Fixture::new();
    let g = f.load(&f.engine(), "r.ron", CHAIN);
    let want = outputs_of(&f.engine().run(&g, &f.opts()).unwrap());
    // Flip the last payload byte of every object holding Numbers (headers
    // intact): a fully cached run never reads them, so it notices nothing.
    let mut flipped = 0;
    for o in entries(&f.cache().join("objects")) {
        let mut b = std::fs::read(&o).unwrap();
        if b.windows(7).any(|w| w == b"Numbers") {
            let last = b.len() - 1;
            b[last] ^= 0x01;
            std::fs::write(&o, &b).unwrap();
            flipped += 1;
        }
    }
    assert!(flipped >= 4);
    let r = f.engine().run(&g, &f.opts()).unwrap();
    assert_eq!(r.with_status(Status::Cached).len(), 7);
    assert!(r.notes.is_empty(), "nothing was read: {:?}", r.notes);
    // A downstream edit makes `write` run: it reads `sum`, finds it corrupt,
    // and `sum` re-runs from its own (also corrupt) inputs, and so on.
    let edited = CHAIN.replace(r#"path: "sum.txt""#, r#"path: "sum2.txt""#);
    let g = f.load(&f.engine(), "r.ron", &edited);
    let r = f.engine().run(&g, &f.opts()).unwrap();
    assert!(!r.failed(), "{:?}", r.nodes);
    assert_eq!(std::fs::read_to_string(f.path("out/sum2.txt")).unwrap(), "8\n15\n22\n");
    assert!(r.with_status(Status::Ran).contains(&"sum"), "{:?}", r.with_status(Status::Ran));
    assert!(r.notes.iter().any(|n| n.contains("re-running it")), "{:?}", r.notes);
    assert_eq!(r.status("stats"), Some(Status::Cached));
    let _ = want;
}

#[test]
fn nodes_run_in_parallel_only_while_their_memory_estimates_fit_the_budget() {
    use std::sync::atomic::Ordering::SeqCst;
    let f = Fixture::new();
    let recipe = |bytes: u64| {
        format!(
            r#"Recipe(version: 2, nodes: {{"a": Heavy(bytes: {bytes}, id: 1), "b": Heavy(bytes: {bytes}, id: 2), "s": Sum(inputs: ["a", "b"])}}, outputs: ["s"])"#
        )
    };
    let mut max = Vec::new();
    for bytes in [600, 400] {
        HEAVY_MAX.store(0, SeqCst);
        let engine = Engine::new(registry());
        let g = f.load(&engine, "h.ron", &recipe(bytes));
        let opts = RunOptions { threads: Some(2), memory_budget: 1000, ..f.opts() };
        let r = engine.run(&g, &opts).unwrap();
        assert!(!r.failed(), "{:?}", r.nodes);
        max.push(HEAVY_MAX.load(SeqCst));
    }
    assert_eq!(
        max,
        [1, 2],
        "two 600-byte nodes under a 1000-byte budget run one at a time; two 400-byte ones together"
    );
}

#[test]
fn the_in_memory_cache_is_bounded_by_the_memory_budget_and_reloads_what_it_dropped() {
    let f = Fixture::new();
    let engine = Engine::new(registry()).with_disk_cache(&f.cache(), 1 << 30).unwrap();
    let g = f.load(&engine, "r.ron", CHAIN);
    let want = outputs_of(&engine.run(&g, &f.opts()).unwrap());
    let unbounded = engine.resident_bytes();
    assert!(unbounded >= 6 * 24, "{unbounded}");
    let tight = RunOptions { memory_budget: 60, ..f.opts() };
    let small = Engine::new(registry()).with_disk_cache(&f.cache(), 1 << 30).unwrap();
    f.write("b.txt", "10 20 31");
    let r = small.run(&g, &tight).unwrap();
    assert!(!r.failed(), "{:?}", r.nodes);
    assert!(small.resident_bytes() <= 30, "{} bytes kept in memory", small.resident_bytes());
    f.write("b.txt", "10 20 30");
    assert_eq!(outputs_of(&small.run(&g, &tight).unwrap()), want);
}

#[test]
fn an_input_that_is_a_fifo_or_directory_fails_its_node_without_blocking() {
    let f = Fixture::new();
    let c = std::ffi::CString::new(f.path("fifo.txt").as_os_str().as_encoded_bytes()).unwrap();
    assert_eq!(unsafe { libc_mkfifo(c.as_ptr(), 0o644) }, 0);
    std::fs::create_dir(f.path("dir.txt")).unwrap();
    let engine = f.engine();
    for (name, what) in [("fifo.txt", "a FIFO"), ("dir.txt", "a directory")] {
        let text = format!(r#"Recipe(version: 2, nodes: {{"r": Read(path: "{name}")}}, outputs: ["r"])"#);
        f.write("x.ron", &text);
        let g = match engine.load(&f.path("x.ron")) {
            Ok(g) => g,
            Err(e) => {
                // Refused at load time is as good.
                assert!(e.to_string().contains(name), "{e}");
                continue;
            }
        };
        let r = engine.run(&g, &f.opts()).unwrap();
        let err = r.node("r").unwrap().error.clone().unwrap_or_default();
        assert!(err.contains(what), "{err}");
    }
}

#[test]
fn an_input_file_with_unchanged_size_mtime_and_inode_is_not_hashed_again() {
    let f = Fixture::new();
    // Old enough that its stamp is trusted.
    let old = std::time::SystemTime::now() - Duration::from_secs(60);
    let set_old = || std::fs::File::options().write(true).open(f.path("a.txt")).unwrap().set_modified(old).unwrap();
    set_old();
    let g = f.load(&f.engine(), "r.ron", CHAIN);
    f.engine().run(&g, &f.opts()).unwrap();
    // Same size, same inode, mtime put back: the memo (kept in the cache)
    // vouches for it, so nothing re-runs although the bytes differ. This is
    // the documented trade: the stamp stands for the content.
    std::fs::File::options().write(true).open(f.path("a.txt")).unwrap().write_all_at(b"4", 0).unwrap();
    set_old();
    let r = f.engine().run(&g, &f.opts()).unwrap();
    assert_eq!(r.with_status(Status::Cached).len(), 7);
    // Any change of the stamp re-hashes it.
    f.write("a.txt", "4 2 3");
    let r = f.engine().run(&g, &f.opts()).unwrap();
    assert_eq!(r.with_status(Status::Ran), ["ra", "sa", "sum", "stats", "write"]);
}

#[test]
fn a_cached_value_larger_than_the_memory_budget_is_refused_before_it_is_read() {
    let f = Fixture::new();
    let g = f.load(&f.engine(), "r.ron", CHAIN);
    f.engine().run(&g, &f.opts()).unwrap();
    let edited = CHAIN.replace(r#"path: "sum.txt""#, r#"path: "sum2.txt""#);
    let g = f.load(&f.engine(), "r.ron", &edited);
    // `sum` is cached as 32 payload bytes; `write` must load it.
    let r = f.engine().run(&g, &RunOptions { memory_budget: 16, ..f.opts() }).unwrap();
    let err = r.node("write").unwrap().error.clone().unwrap_or_default();
    assert!(err.contains("exceeds the memory budget of 16 bytes"), "{err}");
    assert_eq!(r.status("sum"), Some(Status::Cached), "the value is fine: not recomputed");
    let r = f.engine().run(&g, &f.opts()).unwrap();
    assert!(!r.failed());
    assert_eq!(std::fs::read_to_string(f.path("out/sum2.txt")).unwrap(), "8\n15\n22\n");
}
