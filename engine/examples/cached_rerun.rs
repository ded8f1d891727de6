//! Benchmark: a fully cached re-run of a 20-node recipe against the cold run.
//! Not a test; run with
//! `cargo run --release -p meso-engine --example cached_rerun`.
//! The nodes are real but generic: a seeded signal generator, a smoothing
//! filter run many passes (the work), and a summary. The cold run starts
//! from an empty disk cache; the warm run uses a fresh engine (nothing in
//! memory) on the same cache, as a second `meso run` would. Both times
//! include loading and validating the recipe.

use meso_engine::codec::{Reader, Writer};
use meso_engine::*;
use serde::{Deserialize, Serialize};
use std::any::Any;
use std::sync::Arc;
use std::time::Instant;

#[derive(Debug)]
struct Signal(Vec<f32>);

impl Data for Signal {
    fn type_name(&self) -> &'static str {
        "Signal"
    }
    fn encode(&self, out: &mut Vec<u8>) {
        Writer::new(out).f32s(&self.0);
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

fn decode_signal(b: &[u8]) -> Result<Value, CodecError> {
    let mut r = Reader::new(b, "Signal");
    let v = r.f32s()?;
    r.finish()?;
    Ok(Arc::new(Signal(v)))
}

struct Generate;
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GenerateParams {
    len: usize,
    seed: u64,
}
impl Node for Generate {
    const KIND: &'static str = "Generate";
    const VERSION: u32 = 1;
    const DOC: &'static str = "seeded white noise";
    const INPUTS: &'static [Port] = &[];
    const OUTPUTS: &'static [Port] = &[Port::new("signal", &["Signal"], "")];
    type Params = GenerateParams;
    fn run(p: &GenerateParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let mut s = p.seed | 1;
        let v = (0..p.len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 24) as f32
            })
            .collect();
        ctx.output("signal", Signal(v));
        Ok(())
    }
}

struct Smooth;
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SmoothParams {
    passes: usize,
}
impl Node for Smooth {
    const KIND: &'static str = "Smooth";
    const VERSION: u32 = 1;
    const DOC: &'static str = "[1 2 1]/4 filter, repeated";
    const INPUTS: &'static [Port] = &[Port::new("input", &["Signal"], "")];
    const OUTPUTS: &'static [Port] = &[Port::new("signal", &["Signal"], "")];
    type Params = SmoothParams;
    fn run(p: &SmoothParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let mut v = ctx.input::<Signal>("input")?.0.clone();
        let mut tmp = v.clone();
        let n = v.len();
        for _ in 0..p.passes {
            for i in 0..n {
                let l = v[i.saturating_sub(1)];
                let r = v[(i + 1).min(n - 1)];
                tmp[i] = 0.25 * l + 0.5 * v[i] + 0.25 * r;
            }
            std::mem::swap(&mut v, &mut tmp);
        }
        ctx.output("signal", Signal(v));
        Ok(())
    }
}

struct Summary;
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct NoParams {}
impl Node for Summary {
    const KIND: &'static str = "Summary";
    const VERSION: u32 = 1;
    const DOC: &'static str = "mean of every input";
    const INPUTS: &'static [Port] = &[Port::new("inputs", &["Signal"], "").many()];
    const OUTPUTS: &'static [Port] = &[Port::new("metrics", &["Metrics"], "")];
    type Params = NoParams;
    fn run(_: &NoParams, ctx: &mut Ctx) -> Result<(), NodeError> {
        let mut m = Metrics::new();
        for (i, v) in ctx.values("inputs").iter().enumerate() {
            let s = &v.as_any().downcast_ref::<Signal>().ok_or_else(|| NodeError::new("not a signal"))?.0;
            m.set(&format!("mean{i}"), s.iter().map(|&x| x as f64).sum::<f64>() / s.len() as f64);
        }
        ctx.output("metrics", m);
        Ok(())
    }
}

fn main() {
    let dir = tempfile::tempdir().expect("temporary directory");
    let mut nodes = String::from("\"gen\": Generate(len: 200000, seed: 7),\n");
    for chain in 0..2 {
        let mut prev = "gen".to_string();
        for i in 0..9 {
            let name = format!("c{chain}s{i}");
            nodes += &format!("\"{name}\": Smooth(input: \"{prev}\", passes: {}),\n", 20 + chain);
            prev = name;
        }
    }
    nodes += "\"summary\": Summary(inputs: [\"c0s8\", \"c1s8\"]),\n";
    let recipe = dir.path().join("bench.ron");
    std::fs::write(&recipe, format!("Recipe(version: 2, nodes: {{\n{nodes}}}, outputs: [\"summary\"])")).unwrap();
    let registry = || {
        let mut r = Registry::new();
        r.register::<Generate>().register::<Smooth>().register::<Summary>().register_decoder("Signal", decode_signal);
        r
    };
    let cache = dir.path().join("cache");
    let run = || {
        let t = Instant::now();
        let engine = Engine::new(registry()).with_disk_cache(&cache, 1 << 30).unwrap();
        let graph = engine.load(&recipe).unwrap();
        assert_eq!(graph.nodes.len(), 20);
        let report = engine.run(&graph, &RunOptions::new(&dir.path().join("out"))).unwrap();
        (t.elapsed().as_secs_f64(), report)
    };
    let (cold, r) = run();
    assert_eq!(r.with_status(Status::Ran).len(), 20);
    let mut warm = Vec::new();
    for _ in 0..5 {
        let (t, r) = run();
        assert_eq!(r.with_status(Status::Cached).len(), 20);
        warm.push(t);
    }
    warm.sort_by(f64::total_cmp);
    let median = warm[warm.len() / 2];
    println!("20-node recipe: cold run {:.1} ms, fully cached re-run {:.2} ms (median of 5)", cold * 1e3, median * 1e3);
    println!("cached / cold = {:.4} ({:.0}x faster)", median / cold, cold / median);
}
