//! HNSW graph: construction ([`build`]), the flat on-disk adjacency layout ([`layout`]) and the one
//! search routine both use ([`search`]), generic over where the neighbour lists live.

pub(crate) mod build;
pub(crate) mod layout;
pub(crate) mod search;

/// Read access to neighbour lists, so construction (mutex-guarded lists) and serving (mmap'ed
/// arrays) share one search loop. Generic (not `dyn`) so the hot loop inlines. It returns the list
/// instead of taking a closure: a closure is its own function, and one that LLVM does not inline
/// into the `#[target_feature]` caller is compiled without AVX2 (the dot product then runs on SSE).
pub(crate) trait Neighbors {
    /// The neighbours of `node` on `level`: borrowed from `self` (mmap'ed lists) or copied into
    /// `buf` (lists behind a lock; the caller scores vectors for a while after). Ids are not
    /// trusted: the search checks them.
    fn list<'a>(&'a self, node: u32, level: usize, buf: &'a mut Vec<u32>) -> &'a [u32];
    /// Hint that `node`'s level-0 list is read soon (no-op where lists live behind locks).
    #[inline(always)]
    fn prefetch(&self, _node: u32) {}
}
