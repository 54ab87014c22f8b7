//! HNSW graph: construction ([`build`]), the flat on-disk adjacency layout ([`layout`]) and the one
//! search routine both use ([`search`]), generic over where the neighbour lists live.

pub(crate) mod build;
pub(crate) mod layout;
pub(crate) mod search;

/// Read access to neighbour lists, so construction (mutex-guarded lists) and serving (mmap'ed
/// CSR arrays) share one search loop. Generic (not `dyn`) so the hot loop inlines.
pub(crate) trait Neighbors {
    /// Calls `f` with the neighbours of `node` on `level`. Ids are not trusted: the search checks them.
    fn with<R>(&self, node: u32, level: usize, f: impl FnOnce(&[u32]) -> R) -> R;
}
