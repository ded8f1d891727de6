//! Memory a node is about to allocate, checked against `--memory-budget`
//! before it allocates: sizes multiply in checked arithmetic (a width of
//! `u64::MAX` is an error, not a "capacity overflow" abort), and the error
//! is one line with the node kind, what it needs and the budget.

use meso_engine::NodeError;

/// The product of `factors` in bytes, `None` on overflow.
pub fn product(factors: &[u64]) -> Option<u64> {
    factors.iter().try_fold(1u64, |acc, &f| acc.checked_mul(f))
}

/// `Ok` if `need` bytes (from [`product`] and sums of them) fit in `budget`.
pub fn check(kind: &str, what: &str, need: Option<u64>, budget: u64) -> Result<(), NodeError> {
    match need {
        Some(n) if n <= budget => Ok(()),
        Some(n) => Err(NodeError::new(format!(
            "{kind}: {what} needs {}, more than the memory budget of {}",
            bytes(n),
            bytes(budget)
        ))),
        None => Err(NodeError::new(format!(
            "{kind}: {what} needs more bytes than a 64-bit size can count (memory budget {})",
            bytes(budget)
        ))),
    }
}

/// Sum of sizes, `None` if any is `None` or the sum overflows.
pub fn sum(parts: &[Option<u64>]) -> Option<u64> {
    parts.iter().try_fold(0u64, |acc, p| acc.checked_add((*p)?))
}

/// Bytes for people, as the BTF budget errors write them.
pub fn bytes(n: u64) -> String {
    crate::btf::human_bytes(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overflow_and_excess_are_errors_naming_the_node() {
        assert_eq!(product(&[4, 4, 3]), Some(48));
        assert_eq!(product(&[u64::MAX, 2]), None);
        assert!(check("Render", "a 4x4 image", product(&[4, 4, 12]), 1 << 20).is_ok());
        let e = check("Synth", "a 20000x20000 BTF", product(&[20000, 20000, 8]), 1 << 30).unwrap_err();
        assert!(e.message.starts_with("Synth: a 20000x20000 BTF needs 2.98 GiB"), "{}", e.message);
        assert!(e.message.contains("memory budget of 1.00 GiB"), "{}", e.message);
        let e = check("Render", "an image", product(&[u64::MAX, u64::MAX]), 1 << 30).unwrap_err();
        assert!(e.message.contains("64-bit"), "{}", e.message);
        assert_eq!(sum(&[Some(1), None]), None);
        assert_eq!(sum(&[Some(1), Some(2)]), Some(3));
    }
}
