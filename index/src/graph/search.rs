//! Best-first HNSW search (greedy descent through the upper levels, beam search of width `ef` on
//! the level that is asked for), with an optional row filter applied during traversal: denied rows
//! are still walked through (they keep the graph connected) but never enter the results.
//!
//! Everything here is `#[inline(always)]` and generic over the dot kernel ([`Kern`]), so that the
//! entry points, compiled once more inside AVX2 and AVX-512 `#[target_feature]` wrappers, get the
//! matching inlined dot product (no call per distance). Fresh neighbours' vectors are all
//! prefetched before the first is scored, and the next candidate's level-0 block while the current
//! one's neighbours are scored: that hides most of the latency of the random accesses (measured
//! better than hnswlib's one-ahead prefetch here).

use super::Neighbors;
use crate::filter::RowFilter;
use crate::kernel::{Kern, Portable};
use crate::topk::Hit;
use std::cell::RefCell;
use std::collections::BinaryHeap;

/// Visited marks with an epoch counter, so clearing between searches is O(1) (a real clear every
/// 65535 searches). u16 tags halve the footprint that competes with vectors for cache (hnswlib's
/// choice too).
#[derive(Default)]
pub(crate) struct Visited {
    tags: Vec<u16>,
    epoch: u16,
}

impl Visited {
    pub(crate) fn reset(&mut self, n: usize) {
        self.epoch = self.epoch.wrapping_add(1);
        if self.epoch == 0 || self.tags.len() < n {
            self.tags.clear();
            self.tags.resize(n, 0);
            self.epoch = 1;
        }
    }
    /// Marks `i`; returns true if it was not marked yet in this epoch.
    #[inline(always)]
    pub(crate) fn insert(&mut self, i: u32) -> bool {
        let t = &mut self.tags[i as usize];
        if *t == self.epoch {
            false
        } else {
            *t = self.epoch;
            true
        }
    }
}

thread_local! {
    /// One visited set per thread, reused across searches of any index on that thread.
    pub(crate) static VISITED: RefCell<Visited> = RefCell::new(Visited::default());
}

/// `x` as a u32 whose unsigned order is `f32::total_cmp`'s order.
#[inline(always)]
fn ord_bits(x: f32) -> u32 {
    let b = x.to_bits();
    if b >> 31 == 1 {
        !b
    } else {
        b | 0x8000_0000
    }
}

#[inline(always)]
fn from_ord_bits(o: u32) -> f32 {
    f32::from_bits(if o >> 31 == 1 { o & 0x7fff_ffff } else { !o })
}

// The beam's heaps hold packed u64 keys: one integer compare per sift step instead of a float
// total_cmp plus a row tie-break. The orders are those of `Best`/`topk::Worst` before: higher score
// first, ties to the lower row.

/// Candidate key, greatest = best: score, then lower row.
#[inline(always)]
fn best_key(h: Hit) -> u64 {
    (ord_bits(h.score) as u64) << 32 | !h.row as u64
}

#[inline(always)]
fn from_best_key(k: u64) -> Hit {
    Hit {
        row: !(k as u32),
        score: from_ord_bits((k >> 32) as u32),
    }
}

/// Result key, greatest = worst: lower score, then higher row (the one to evict).
#[inline(always)]
fn worst_key(h: Hit) -> u64 {
    (!ord_bits(h.score) as u64) << 32 | h.row as u64
}

#[inline(always)]
fn from_worst_key(k: u64) -> Hit {
    Hit {
        row: k as u32,
        score: from_ord_bits(!((k >> 32) as u32)),
    }
}

/// The vectors a search scores against.
pub(crate) struct Space<'a> {
    pub data: &'a [f32],
    pub dim: usize,
    pub n: usize,
}

impl Space<'_> {
    #[inline(always)]
    pub(crate) fn vec(&self, row: u32) -> &[f32] {
        let r = row as usize;
        &self.data[r * self.dim..(r + 1) * self.dim]
    }

    #[inline(always)]
    pub(crate) fn score<K: Kern>(&self, kern: K, row: u32, q: &[f32]) -> f32 {
        kern.dot(self.vec(row), q)
    }

    #[inline(always)]
    fn prefetch(&self, row: u32) {
        crate::kernel::prefetch_lines(self.vec(row));
    }
}

/// Greedy walk on `level` from `start` towards `q`; returns the local best.
#[inline(always)]
pub(crate) fn greedy<G: Neighbors, K: Kern>(
    g: &G,
    sp: &Space,
    kern: K,
    q: &[f32],
    start: Hit,
    level: usize,
) -> Hit {
    let mut cur = start;
    let mut buf = Vec::new();
    loop {
        let mut next = cur;
        for &nb in g.list(cur.row, level, &mut buf) {
            // Level-0 blocks are padded with ids >= n; a corrupt id ends the list too.
            if nb as usize >= sp.n {
                break;
            }
            let s = sp.score(kern, nb, q);
            if s > next.score {
                next = Hit { row: nb, score: s };
            }
        }
        if next.row == cur.row {
            return cur;
        }
        cur = next;
    }
}

/// Beam search of width `ef` on `level` from the entry points `eps`. Returns up to `ef` allowed
/// hits, best first. `vis` must have been reset for this graph size.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn beam<G: Neighbors, K: Kern>(
    g: &G,
    sp: &Space,
    kern: K,
    q: &[f32],
    eps: &[Hit],
    ef: usize,
    level: usize,
    filter: Option<&RowFilter>,
    vis: &mut Visited,
) -> Vec<Hit> {
    let ef = ef.max(1);
    let allowed = |r: u32| filter.is_none_or(|f| f.contains(r));
    let mut cand: BinaryHeap<u64> = BinaryHeap::with_capacity(ef * 4);
    let mut res: BinaryHeap<u64> = BinaryHeap::with_capacity(ef + 1);
    for &e in eps {
        if vis.insert(e.row) {
            cand.push(best_key(e));
            if allowed(e.row) {
                res.push(worst_key(e));
            }
        }
    }
    while res.len() > ef {
        res.pop();
    }
    let threshold = |res: &BinaryHeap<u64>| match res.peek() {
        Some(&w) if res.len() >= ef => from_worst_key(w).score,
        _ => f32::NEG_INFINITY,
    };
    let mut fresh: Vec<u32> = Vec::with_capacity(256);
    let mut buf = Vec::new();
    let mut worst = threshold(&res);
    while let Some(ck) = cand.pop() {
        let c = from_best_key(ck);
        if c.score < worst {
            break;
        }
        // Most often the next node expanded: its list arrives while this one's are scored.
        if let Some(&next) = cand.peek() {
            g.prefetch(from_best_key(next).row);
        }
        fresh.clear();
        for &nb in g.list(c.row, level, &mut buf) {
            if nb as usize >= sp.n {
                break;
            }
            if vis.insert(nb) {
                sp.prefetch(nb);
                fresh.push(nb);
            }
        }
        for &nb in &fresh {
            let s = sp.score(kern, nb, q);
            if s > worst {
                let h = Hit { row: nb, score: s };
                cand.push(best_key(h));
                if allowed(nb) {
                    if res.len() < ef {
                        res.push(worst_key(h));
                    } else if let Some(mut top) = res.peek_mut() {
                        // Full: `h` beats the top strictly, so replacing it (one sift) keeps the
                        // same set as push + pop.
                        *top = worst_key(h);
                    }
                    worst = threshold(&res);
                }
            }
        }
    }
    let mut out: Vec<Hit> = res.into_iter().map(from_worst_key).collect();
    crate::topk::sort_hits(&mut out);
    out
}

/// Full HNSW query: descend from `entry` (at `max_level`) to level 0, then beam search there.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn knn_body<G: Neighbors, K: Kern>(
    g: &G,
    sp: &Space,
    kern: K,
    q: &[f32],
    entry: u32,
    max_level: usize,
    k: usize,
    ef: usize,
    filter: Option<&RowFilter>,
    vis: &mut Visited,
) -> Vec<Hit> {
    if sp.n == 0 || entry as usize >= sp.n {
        return Vec::new();
    }
    let mut ep = Hit {
        row: entry,
        score: sp.score(kern, entry, q),
    };
    for level in (1..=max_level).rev() {
        ep = greedy(g, sp, kern, q, ep, level);
    }
    vis.reset(sp.n);
    let mut hits = beam(g, sp, kern, q, &[ep], ef.max(k), 0, filter, vis);
    hits.truncate(k);
    hits
}

/// Monomorphises `$body::<.., $kern>` inside a `#[target_feature]` function, so the body and its
/// inlined kernel are compiled with those features.
macro_rules! with_features {
    ($name:ident, $features:literal, $kern:ty) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $name<G: Neighbors>(
            g: &G,
            sp: &Space,
            kern: $kern,
            q: &[f32],
            entry: u32,
            max_level: usize,
            k: usize,
            ef: usize,
            filter: Option<&RowFilter>,
            vis: &mut Visited,
        ) -> Vec<Hit> {
            knn_body(g, sp, kern, q, entry, max_level, k, ef, filter, vis)
        }
    };
}
with_features!(knn_avx2, "avx2,fma", crate::kernel::Avx2);
with_features!(knn_avx512, "avx512f,avx2,fma", crate::kernel::Avx512);

/// [`knn_body`] with the best kernel this CPU has, on this thread's visited set. The thread-local
/// borrow happens out here: the body must not sit in a closure (see [`Neighbors`]).
#[allow(clippy::too_many_arguments)]
pub(crate) fn knn<G: Neighbors>(
    g: &G,
    sp: &Space,
    q: &[f32],
    entry: u32,
    max_level: usize,
    k: usize,
    ef: usize,
    filter: Option<&RowFilter>,
) -> Vec<Hit> {
    use crate::kernel::BestKern;
    VISITED.with(|v| {
        let vis = &mut *v.borrow_mut();
        match crate::kernel::best_kern() {
            // SAFETY: a SIMD kernel value is only handed out after its CPU check.
            #[cfg(target_arch = "x86_64")]
            BestKern::Avx512(kn) => unsafe {
                knn_avx512(g, sp, kn, q, entry, max_level, k, ef, filter, vis)
            },
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            BestKern::Avx2(kn) => unsafe {
                knn_avx2(g, sp, kn, q, entry, max_level, k, ef, filter, vis)
            },
            BestKern::Portable => {
                knn_body(g, sp, Portable, q, entry, max_level, k, ef, filter, vis)
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heap_keys_round_trip_and_order_like_total_cmp_then_row() {
        let xs = [
            -1.0f32,
            -0.5,
            -0.0,
            0.0,
            1e-30,
            0.25,
            0.999,
            1.0,
            f32::NEG_INFINITY,
        ];
        for &a in &xs {
            assert_eq!(from_ord_bits(ord_bits(a)).to_bits(), a.to_bits());
            for &b in &xs {
                assert_eq!(ord_bits(a).cmp(&ord_bits(b)), a.total_cmp(&b), "{a} {b}");
            }
        }
        let h = |row, score| Hit { row, score };
        for x in [h(3, 0.5), h(0, -1.0), h(u32::MAX - 1, 1.0)] {
            assert_eq!(from_best_key(best_key(x)), x);
            assert_eq!(from_worst_key(worst_key(x)), x);
        }
        // Best: higher score first, ties to the lower row. Worst: the reverse.
        assert!(best_key(h(9, 0.6)) > best_key(h(1, 0.5)));
        assert!(best_key(h(1, 0.5)) > best_key(h(2, 0.5)));
        assert!(worst_key(h(1, 0.5)) > worst_key(h(9, 0.6)));
        assert!(worst_key(h(2, 0.5)) > worst_key(h(1, 0.5)));
    }

    /// The SIMD instantiations of the search (only one of which `knn` picks on a given CPU) find
    /// what the portable one finds.
    #[test]
    fn every_kernel_instantiation_searches_alike() {
        use crate::graph::build::{build, BuildCfg};
        use crate::graph::layout::{flatten, FlatGraph};
        let (n, dim) = (2000, 24);
        let data = crate::synth::LowRank::new(dim, 6, 0.5, 4).sample(n, 8);
        let cfg = BuildCfg {
            m: 8,
            ef_construction: 64,
            seed: 2,
        };
        let g = build(&data, dim, &cfg, 1, &std::sync::atomic::AtomicUsize::new(0));
        let flat = flatten(&g.links);
        let fg = FlatGraph {
            l0: &flat.l0,
            stride: flat.l0.len() / n,
            up_ptr: &flat.up_ptr,
            up_off: &flat.up_off,
            up_adj: &flat.up_adj,
        };
        let sp = Space {
            data: &data,
            dim,
            n,
        };
        let queries = crate::synth::LowRank::new(dim, 6, 0.5, 4).sample(20, 9);
        let mut vis = Visited::default();
        for q in queries.chunks_exact(dim) {
            let rows = |hits: Vec<Hit>| hits.iter().map(|h| h.row).collect::<Vec<_>>();
            let base = rows(knn_body(
                &fg,
                &sp,
                Portable,
                q,
                g.entry,
                g.max_level,
                10,
                32,
                None,
                &mut vis,
            ));
            assert_eq!(base.len(), 10);
            let mut others = Vec::new();
            #[cfg(target_arch = "x86_64")]
            {
                use crate::kernel::{best_kern, BestKern};
                let (e, l) = (g.entry, g.max_level);
                match best_kern() {
                    // SAFETY: the kernel values come from `best_kern`'s CPU check.
                    BestKern::Avx512(k) => unsafe {
                        others.push(rows(knn_avx512(
                            &fg, &sp, k, q, e, l, 10, 32, None, &mut vis,
                        )));
                        let k2 = crate::kernel::Avx2::detected().expect("avx512 implies avx2");
                        others.push(rows(knn_avx2(
                            &fg, &sp, k2, q, e, l, 10, 32, None, &mut vis,
                        )));
                    },
                    // SAFETY: as above.
                    BestKern::Avx2(k) => unsafe {
                        others.push(rows(knn_avx2(&fg, &sp, k, q, e, l, 10, 32, None, &mut vis)));
                    },
                    BestKern::Portable => {}
                }
            }
            for o in others {
                // Rounding (FMA) may swap near-ties at the edge, not more.
                let common = o.iter().filter(|r| base.contains(r)).count();
                assert!(common >= 9, "{o:?} vs {base:?}");
            }
        }
    }
}
