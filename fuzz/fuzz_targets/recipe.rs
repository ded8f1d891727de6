//! Recipe loader: RON parsing, then validation of every node against the
//! real registry (all of Meso's node kinds). Any input must give a graph or
//! a list of errors, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use meso_engine::{recipe, Registry};
use std::path::Path;
use std::sync::OnceLock;

static REGISTRY: OnceLock<Registry> = OnceLock::new();

fuzz_target!(|data: &[u8]| {
    let reg = REGISTRY.get_or_init(|| {
        let mut r = Registry::new();
        meso_nodes::register(&mut r);
        r
    });
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Err(errs) = recipe::load_str(reg, Path::new("/nonexistent/fuzz/recipe.ron"), text) {
        // rendering the errors (line/column, source excerpts) must not panic either
        let _ = errs.to_string();
    }
});
