//! Load-time pruning of inputs a node declares unread for its parameters
//! ([`crate::Node::unused_inputs`]). Dropping the references from the
//! validated graph is all it takes: planning, keys and scheduling only ever
//! see the kept ones, so the nodes that only fed a dropped input are "left
//! out" like any node no output needs.

use crate::recipe::Binding;
use crate::registry::ErasedParams;

/// Removes, per binding, the sources `params` declares unused (indices out
/// of range are ignored). Returns the per-port refusals, in port order.
pub(crate) fn drop_unused_inputs(params: &dyn ErasedParams, inputs: &mut [Binding]) -> Vec<(&'static str, String)> {
    let mut errors = Vec::new();
    for b in inputs {
        match params.unused_inputs(b.port, b.sources.len()) {
            Ok(unused) => {
                let mut i = 0;
                b.sources.retain(|_| {
                    let keep = !unused.contains(&i);
                    i += 1;
                    keep
                });
            }
            Err(msg) => errors.push((b.port, msg)),
        }
    }
    errors
}
