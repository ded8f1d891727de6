//! Meso's dataflow engine. It knows nothing about BTFs: domain crates
//! register node kinds ([`Node`]) and value types ([`Data`]) in a
//! [`Registry`]; the engine loads and validates RON recipes ([`recipe`]),
//! plans only what the requested outputs need, runs independent nodes in
//! parallel, caches every output under a content hash ([`cache`]), and
//! rebuilds on file changes in watch mode ([`watch`]). The rules of
//! invalidation are in docs/engine.md.

pub mod cache;
pub mod canon;
pub mod codec;
pub mod data;
pub mod expect;
pub mod fsutil;
pub mod node;
pub mod outpath;
mod prune;
pub mod recipe;
pub mod registry;
pub mod run;
pub mod spanned;
pub mod sweep;
pub mod watch;

pub use cache::{CacheError, DiskCache, GcReport};
pub use data::{CodecError, Data, Decoder, FileDecoder, Metrics, ObjectFile, Value};
pub use node::{Ctx, FileInput, FileOutput, InputSizes, NoProgress, Node, NodeError, ParamError, Port, Progress};
pub use recipe::{Graph, RecipeError, RecipeErrors};
pub use registry::{KindInfo, Registry};
pub use run::{Engine, NodeReport, PlanState, RunError, RunOptions, RunReport, Status};
pub use spanned::Span;
pub use watch::{watch, WatchError, WatchEvent};
