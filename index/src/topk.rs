//! Search results and the bounded best-k collector shared by every search path.

use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// One search result: a row of the index and its cosine score (dot of unit vectors; higher is better).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Hit {
    pub row: u32,
    pub score: f32,
}

/// Heap entry ordered so that the *worse* hit is the greater one (a max-heap of it keeps the worst on
/// top, ready to be evicted). Ties go to the lower row so results are deterministic.
#[derive(Clone, Copy)]
pub(crate) struct Worst(pub Hit);

impl PartialEq for Worst {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Worst {}
impl PartialOrd for Worst {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Worst {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.score
            .total_cmp(&self.0.score)
            .then(self.0.row.cmp(&o.0.row))
    }
}

/// Keeps the `k` best hits seen so far.
pub(crate) struct TopK {
    k: usize,
    heap: BinaryHeap<Worst>,
}

impl TopK {
    pub(crate) fn new(k: usize) -> Self {
        TopK {
            k,
            heap: BinaryHeap::with_capacity(k + 1),
        }
    }

    /// Score a candidate must beat to enter (`-inf` while not full).
    #[inline]
    pub(crate) fn threshold(&self) -> f32 {
        if self.heap.len() < self.k {
            f32::NEG_INFINITY
        } else {
            self.heap.peek().map_or(f32::NEG_INFINITY, |w| w.0.score)
        }
    }

    #[inline]
    pub(crate) fn push(&mut self, row: u32, score: f32) {
        if self.k == 0 {
            return;
        }
        if self.heap.len() < self.k {
            self.heap.push(Worst(Hit { row, score }));
        } else if let Some(mut top) = self.heap.peek_mut() {
            let cand = Worst(Hit { row, score });
            if cand < *top {
                *top = cand;
            }
        }
    }

    /// Best first.
    pub(crate) fn into_sorted(self) -> Vec<Hit> {
        let mut v: Vec<Hit> = self.heap.into_iter().map(|w| w.0).collect();
        sort_hits(&mut v);
        v
    }
}

/// Best `k` of several hit lists (e.g. the index's hits and a flat scan of the unindexed tail,
/// after the caller mapped both into one row space). A row present twice keeps its best score.
pub fn merge_hits(lists: impl IntoIterator<Item = Vec<Hit>>, k: usize) -> Vec<Hit> {
    let mut all: Vec<Hit> = lists.into_iter().flatten().collect();
    sort_hits(&mut all);
    let mut seen = std::collections::HashSet::with_capacity(all.len());
    all.retain(|h| seen.insert(h.row));
    all.truncate(k);
    all
}

/// Sort best first (score descending, then row ascending).
pub(crate) fn sort_hits(v: &mut [Hit]) {
    v.sort_unstable_by(|a, b| b.score.total_cmp(&a.score).then(a.row.cmp(&b.row)));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_best_k_in_order() {
        let mut t = TopK::new(3);
        for (r, s) in [(0, 0.1), (1, 0.9), (2, 0.5), (3, 0.7), (4, 0.2), (5, 0.7)] {
            t.push(r, s);
        }
        let rows: Vec<u32> = t.into_sorted().iter().map(|h| h.row).collect();
        assert_eq!(rows, vec![1, 3, 5]);
    }

    #[test]
    fn merge_keeps_best_k_and_dedups_rows() {
        let h = |row, score| Hit { row, score };
        let a = vec![h(1, 0.9), h(2, 0.5)];
        let b = vec![h(7, 0.8), h(1, 0.4), h(9, 0.6)];
        let m = merge_hits([a, b], 3);
        assert_eq!(m, vec![h(1, 0.9), h(7, 0.8), h(9, 0.6)]);
    }
}
