//! The flat, mmap-friendly adjacency layout stored in the index file.
//!
//! Level 0 (where a search spends nearly all its time) is one fixed-stride block of `stride` u32
//! per node: the neighbour ids, then [`NONE`] padding. Expanding a node is one address computation
//! and one contiguous read (two cache lines at the usual stride 32), no offset-table load first;
//! the search prefetches the next candidate's block. `stride` is the largest level-0 degree
//! (`2 * m` unless orphan repair had to add links beyond that) and is derived from the section
//! length (`n * stride * 4`).
//!
//! Upper levels (about 1/m of the nodes, a few links each) stay one CSR of lists (`up_off` u64,
//! `up_adj` u32) with `up_ptr[node]` (u32, [`NO_UPPER`] = level-0 only) giving the index of the
//! node's level-1 list; its level-l list is list `up_ptr + l - 1`.

use super::build::Links;
use super::Neighbors;

/// No upper levels for this node.
pub(crate) const NO_UPPER: u32 = u32::MAX;

/// Padding after the last neighbour of a level-0 block. Any id >= n ends a list when searched.
pub(crate) const NONE: u32 = u32::MAX;

/// Owned arrays, ready to be written as sections.
pub(crate) struct FlatArrays {
    /// `n * stride` ids, [`NONE`]-padded.
    pub l0: Vec<u32>,
    pub l0_edges: u64,
    pub up_ptr: Vec<u32>,
    pub up_off: Vec<u64>,
    pub up_adj: Vec<u32>,
}

pub(crate) fn flatten(links: &Links) -> FlatArrays {
    let n = links.len();
    let stride = links.iter().map(|l| l[0].len()).max().unwrap_or(0).max(1);
    let mut a = FlatArrays {
        l0: vec![NONE; n * stride],
        l0_edges: 0,
        up_ptr: Vec::with_capacity(n),
        up_off: vec![0],
        up_adj: Vec::new(),
    };
    for (node, block) in links.iter().zip(a.l0.chunks_exact_mut(stride)) {
        block[..node[0].len()].copy_from_slice(&node[0]);
        a.l0_edges += node[0].len() as u64;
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
    pub l0: &'a [u32],
    pub stride: usize,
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
    /// Level 0: the whole block, padding included (the search stops at the first id >= n).
    #[inline(always)]
    pub(crate) fn neighbors(&self, node: u32, level: usize) -> &[u32] {
        if level == 0 {
            let at = node as usize * self.stride;
            return self.l0.get(at..at + self.stride).unwrap_or(&[]);
        }
        match self.up_ptr.get(node as usize) {
            Some(&p) if p != NO_UPPER => list(self.up_off, self.up_adj, p as usize + level - 1),
            _ => &[],
        }
    }
}

impl Neighbors for FlatGraph<'_> {
    #[inline(always)]
    fn list<'a>(&'a self, node: u32, level: usize, _buf: &'a mut Vec<u32>) -> &'a [u32] {
        self.neighbors(node, level)
    }

    #[inline(always)]
    fn prefetch(&self, node: u32) {
        let at = node as usize * self.stride;
        if let Some(b) = self.l0.get(at..at + self.stride) {
            crate::kernel::prefetch_lines(b);
        }
    }
}
