//! Meso: authoring measured material appearance.
//!
//! This root crate re-exports the engine ([`engine`]) and the domain
//! ([`nodes`]) so that examples and integration tests use one name.

pub use meso_engine as engine;
pub use meso_nodes as nodes;
