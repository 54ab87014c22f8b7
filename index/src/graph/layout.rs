//! The flat, mmap-friendly adjacency layout stored in the index file:
//! level 0 as CSR (`l0_off[n+1]` u64, `l0_adj` u32), upper levels as one CSR of lists
//! (`up_off` u64, `up_adj` u32) with `up_ptr[node]` (u32, `u32::MAX` = level-0 only) giving the
//! index of the node's level-1 list; its level-l list is list `up_ptr + l - 1`.
//! Variable-length lists (not fixed degree) let orphan repair add a link without evicting one.

use super::build::Links;
use super::Neighbors;

/// No upper levels for this node.
pub(crate) const NO_UPPER: u32 = u32::MAX;

/// Owned arrays, ready to be written as sections.
pub(crate) struct FlatArrays {
    pub l0_off: Vec<u64>,
    pub l0_adj: Vec<u32>,
    pub up_ptr: Vec<u32>,
    pub up_off: Vec<u64>,
    pub up_adj: Vec<u32>,
}

pub(crate) fn flatten(links: &Links) -> FlatArrays {
    let n = links.len();
    let mut a = FlatArrays {
        l0_off: Vec::with_capacity(n + 1),
        l0_adj: Vec::new(),
        up_ptr: Vec::with_capacity(n),
        up_off: vec![0],
        up_adj: Vec::new(),
    };
    a.l0_off.push(0);
    for node in links {
        a.l0_adj.extend_from_slice(&node[0]);
        a.l0_off.push(a.l0_adj.len() as u64);
        if node.len() > 1 {
            a.up_ptr.push((a.up_off.len() - 1) as u32);
            for list in &node[1..] {
                a.up_adj.extend_from_slice(list);
                a.up_off.push(a.up_adj.len() as u64);
            }
        } else {
            a.up_ptr.push(NO_UPPER);
        }
    }
    a
}

/// Borrowed view over the (mmap'ed) arrays. Every index read is bounds-checked with `get`, so a
/// corrupt graph that was not verified yields poor results, never a panic.
pub(crate) struct FlatGraph<'a> {
    pub l0_off: &'a [u64],
    pub l0_adj: &'a [u32],
    pub up_ptr: &'a [u32],
    pub up_off: &'a [u64],
    pub up_adj: &'a [u32],
}

#[inline(always)]
fn list<'a>(off: &[u64], adj: &'a [u32], i: usize) -> &'a [u32] {
    match (off.get(i), off.get(i + 1)) {
        (Some(&a), Some(&b)) if a <= b => adj.get(a as usize..b as usize).unwrap_or(&[]),
        _ => &[],
    }
}

impl FlatGraph<'_> {
    #[inline(always)]
    pub(crate) fn neighbors(&self, node: u32, level: usize) -> &[u32] {
        if level == 0 {
            return list(self.l0_off, self.l0_adj, node as usize);
        }
        match self.up_ptr.get(node as usize) {
            Some(&p) if p != NO_UPPER => list(self.up_off, self.up_adj, p as usize + level - 1),
            _ => &[],
        }
    }
}

impl Neighbors for FlatGraph<'_> {
    #[inline(always)]
    fn with<R>(&self, node: u32, level: usize, f: impl FnOnce(&[u32]) -> R) -> R {
        f(self.neighbors(node, level))
    }
}
