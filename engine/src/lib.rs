//! Meso's dataflow engine. It knows nothing about BTFs: domain crates
//! register node kinds ([`Node`]) and value types ([`Data`]); the engine
//! loads and validates RON recipes, plans only what the requested outputs
//! need, runs independent nodes in parallel, caches every output under a
//! content hash, and rebuilds on file changes in watch mode.

pub mod codec;
pub mod data;
pub mod fsutil;
pub mod node;

pub use data::{CodecError, Data, Decoder, Metrics, Value};
pub use node::{Ctx, FileInput, Node, NodeError, ParamError, Port, Progress};
