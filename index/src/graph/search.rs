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

/// The f32 vectors of a graph.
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
}

/// How a walk scores rows against its (prepared) query. Generic, like [`Kern`], so the scoring
/// inlines into the walk.
pub(crate) trait Scorer {
    /// Rows `0..n` exist; larger ids end a list.
    fn n(&self) -> usize;
    fn score<K: Kern>(&self, kern: K, row: u32) -> f32;
    /// Hint that `row` is scored soon.
    fn prefetch(&self, row: u32);
}

/// Exact scores: f32 rows against an f32 query.
pub(crate) struct F32Query<'a> {
    pub sp: &'a Space<'a>,
    pub q: &'a [f32],
}

impl Scorer for F32Query<'_> {
    #[inline(always)]
    fn n(&self) -> usize {
        self.sp.n
    }
    #[inline(always)]
    fn score<K: Kern>(&self, kern: K, row: u32) -> f32 {
        kern.dot(self.sp.vec(row), self.q)
    }
    #[inline(always)]
    fn prefetch(&self, row: u32) {
        crate::kernel::prefetch_lines(self.sp.vec(row));
    }
}

/// Approximate scores from the i8 codes (`v ≈ code * scale` per row) against the query's own i8
/// code: a quarter of the bytes per distance of the f32 rows, so a walk that is bound by memory
/// latency touches a quarter of the cache lines. Walks that use it re-score their final beam
/// with the f32 rows.
pub(crate) struct I8Query<'a> {
    pub codes: &'a [i8],
    pub scales: &'a [f32],
    pub dim: usize,
    pub n: usize,
    pub q: &'a [i8],
    pub q_scale: f32,
    /// `128 * sum(q)`, for kernels that compute `(a ^ 0x80)·q` (see [`Kern::dot_i8`]).
    pub q_bias: i32,
}

impl I8Query<'_> {
    #[inline(always)]
    fn code(&self, row: u32) -> &[i8] {
        let r = row as usize;
        &self.codes[r * self.dim..(r + 1) * self.dim]
    }
}

impl Scorer for I8Query<'_> {
    #[inline(always)]
    fn n(&self) -> usize {
        self.n
    }
    #[inline(always)]
    fn score<K: Kern>(&self, kern: K, row: u32) -> f32 {
        let d = kern.dot_i8(self.code(row), self.q, self.q_bias);
        d as f32 * self.scales[row as usize] * self.q_scale
    }
    #[inline(always)]
    fn prefetch(&self, row: u32) {
        crate::kernel::prefetch_lines(self.code(row));
        // The scale lives in its own array: one more line per row, as random as the code's.
        if let Some(scale) = self.scales.get(row as usize..row as usize + 1) {
            crate::kernel::prefetch_lines(scale);
        }
    }
}

/// The rows of a graph under construction, scored against each other: the insertion walk needs a
/// [`Scorer`] with a row as its query, the neighbour heuristic row-to-row scores.
pub(crate) trait Rows: Sync {
    type Query<'q>: Scorer
    where
        Self: 'q;
    fn n(&self) -> usize;
    /// A scorer with `row`'s own vector as the query.
    fn query(&self, row: u32) -> Self::Query<'_>;
    fn dot<K: Kern>(&self, kern: K, a: u32, b: u32) -> f32;
}

impl Rows for Space<'_> {
    type Query<'q>
        = F32Query<'q>
    where
        Self: 'q;
    #[inline(always)]
    fn n(&self) -> usize {
        self.n
    }
    #[inline(always)]
    fn query(&self, row: u32) -> F32Query<'_> {
        F32Query {
            sp: self,
            q: self.vec(row),
        }
    }
    #[inline(always)]
    fn dot<K: Kern>(&self, kern: K, a: u32, b: u32) -> f32 {
        kern.dot(self.vec(a), self.vec(b))
    }
}

/// Every row's i8 code with its scale and VNNI bias (see [`I8Query`]).
pub(crate) struct I8Rows<'a> {
    pub codes: &'a [i8],
    pub scales: &'a [f32],
    /// `128 * sum(code)` per row.
    pub bias: Vec<i32>,
    pub dim: usize,
    pub n: usize,
}

impl<'a> I8Rows<'a> {
    pub(crate) fn new(codes: &'a [i8], scales: &'a [f32], dim: usize) -> Self {
        let bias = codes
            .chunks_exact(dim.max(1))
            .map(crate::quant::i8_bias)
            .collect();
        I8Rows {
            codes,
            scales,
            bias,
            dim,
            n: scales.len(),
        }
    }

    #[inline(always)]
    fn code(&self, row: u32) -> &[i8] {
        let r = row as usize;
        &self.codes[r * self.dim..(r + 1) * self.dim]
    }
}

impl Rows for I8Rows<'_> {
    type Query<'q>
        = I8Query<'q>
    where
        Self: 'q;
    #[inline(always)]
    fn n(&self) -> usize {
        self.n
    }
    #[inline(always)]
    fn query(&self, row: u32) -> I8Query<'_> {
        I8Query {
            codes: self.codes,
            scales: self.scales,
            dim: self.dim,
            n: self.n,
            q: self.code(row),
            q_scale: self.scales[row as usize],
            q_bias: self.bias[row as usize],
        }
    }
    #[inline(always)]
    fn dot<K: Kern>(&self, kern: K, a: u32, b: u32) -> f32 {
        let d = kern.dot_i8(self.code(a), self.code(b), self.bias[b as usize]);
        d as f32 * self.scales[a as usize] * self.scales[b as usize]
    }
}

/// Greedy walk on `level` from `start` towards `q`; returns the local best.
#[inline(always)]
pub(crate) fn greedy<G: Neighbors, S: Scorer, K: Kern>(
    g: &G,
    sc: &S,
    kern: K,
    start: Hit,
    level: usize,
) -> Hit {
    let mut cur = start;
    let mut buf = Vec::new();
    loop {
        let mut next = cur;
        for &nb in g.list(cur.row, level, &mut buf) {
            // Level-0 blocks are padded with ids >= n; a corrupt id ends the list too.
            if nb as usize >= sc.n() {
                break;
            }
            let s = sc.score(kern, nb);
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
pub(crate) fn beam<G: Neighbors, S: Scorer, K: Kern>(
    g: &G,
    sc: &S,
    kern: K,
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
            if nb as usize >= sc.n() {
                break;
            }
            if vis.insert(nb) {
                sc.prefetch(nb);
                fresh.push(nb);
            }
        }
        for &nb in &fresh {
            let s = sc.score(kern, nb);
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
/// With `exact`, the beam (scored by `sc`, e.g. from i8 codes) is re-scored with it before the
/// best `k` are kept, so returned scores are exact.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn knn_body<G: Neighbors, S: Scorer, K: Kern>(
    g: &G,
    sc: &S,
    exact: Option<&F32Query>,
    kern: K,
    entry: u32,
    max_level: usize,
    k: usize,
    ef: usize,
    filter: Option<&RowFilter>,
    vis: &mut Visited,
) -> Vec<Hit> {
    let n = sc.n();
    if n == 0 || entry as usize >= n {
        return Vec::new();
    }
    let mut ep = Hit {
        row: entry,
        score: sc.score(kern, entry),
    };
    for level in (1..=max_level).rev() {
        ep = greedy(g, sc, kern, ep, level);
    }
    vis.reset(n);
    let mut hits = beam(g, sc, kern, &[ep], ef.max(k), 0, filter, vis);
    if let Some(x) = exact {
        // The beam's f32 rows are scattered: request them all before scoring the first.
        for h in &hits {
            x.prefetch(h.row);
        }
        for h in &mut hits {
            h.score = x.score(kern, h.row);
        }
        crate::topk::sort_hits(&mut hits);
    }
    hits.truncate(k);
    hits
}

/// Monomorphises `knn_body::<.., $kern>` inside a `#[target_feature]` function, so the body and
/// its inlined kernel are compiled with those features.
macro_rules! with_features {
    ($name:ident, $features:literal, $kern:ty) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $name<G: Neighbors, S: Scorer>(
            g: &G,
            sc: &S,
            exact: Option<&F32Query>,
            kern: $kern,
            entry: u32,
            max_level: usize,
            k: usize,
            ef: usize,
            filter: Option<&RowFilter>,
            vis: &mut Visited,
        ) -> Vec<Hit> {
            knn_body(g, sc, exact, kern, entry, max_level, k, ef, filter, vis)
        }
    };
}
with_features!(knn_avx2, "avx2,fma", crate::kernel::Avx2);
with_features!(
    knn_avx512,
    "avx512f,avx512bw,avx512vnni,avx2,fma",
    crate::kernel::Avx512
);

/// [`knn_body`] with the best kernel this CPU has, on this thread's visited set. The thread-local
/// borrow happens out here: the body must not sit in a closure (see [`Neighbors`]).
#[allow(clippy::too_many_arguments)]
pub(crate) fn knn<G: Neighbors, S: Scorer>(
    g: &G,
    sc: &S,
    exact: Option<&F32Query>,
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
                knn_avx512(g, sc, exact, kn, entry, max_level, k, ef, filter, vis)
            },
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            BestKern::Avx2(kn) => unsafe {
                knn_avx2(g, sc, exact, kn, entry, max_level, k, ef, filter, vis)
            },
            BestKern::Portable => {
                knn_body(g, sc, exact, Portable, entry, max_level, k, ef, filter, vis)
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

    /// The SIMD instantiations of the search (only one of which `knn` picks on a given CPU), over
    /// f32 rows and over i8 codes with the f32 re-score, find what the portable f32 search finds.
    #[test]
    fn every_kernel_instantiation_searches_alike() {
        use crate::graph::build::{build, BuildCfg};
        use crate::graph::layout::{flatten, FlatGraph};
        let (n, dim) = (2000, 24);
        let data = safeauto_datagen::vectors::LowRank::new(dim, 6, 0.5, 4).sample(n, 8);
        let cfg = BuildCfg {
            m: 8,
            ef_construction: 64,
            seed: 2,
        };
        let g = build(
            &data,
            dim,
            None,
            &cfg,
            1,
            &std::sync::atomic::AtomicUsize::new(0),
        );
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
        let queries = safeauto_datagen::vectors::LowRank::new(dim, 6, 0.5, 4).sample(20, 9);
        let (codes, scales) = crate::quant::encode_i8(&data, dim);
        let mut vis = Visited::default();
        for q in queries.chunks_exact(dim) {
            let rows = |hits: Vec<Hit>| hits.iter().map(|h| h.row).collect::<Vec<_>>();
            let f = F32Query { sp: &sp, q };
            let (qc, q_scale) = crate::quant::encode_i8_row(q);
            let iq = I8Query {
                codes: &codes,
                scales: &scales,
                dim,
                n,
                q: &qc,
                q_scale,
                q_bias: crate::quant::i8_bias(&qc),
            };
            let (e, l) = (g.entry, g.max_level);
            let base = rows(knn_body(
                &fg, &f, None, Portable, e, l, 10, 32, None, &mut vis,
            ));
            assert_eq!(base.len(), 10);
            let mut others = vec![rows(knn_body(
                &fg,
                &iq,
                Some(&f),
                Portable,
                e,
                l,
                10,
                32,
                None,
                &mut vis,
            ))];
            #[cfg(target_arch = "x86_64")]
            {
                use crate::kernel::{best_kern, BestKern};
                match best_kern() {
                    // SAFETY: the kernel values come from `best_kern`'s CPU check.
                    BestKern::Avx512(k) => unsafe {
                        let k2 = crate::kernel::Avx2::detected().expect("avx512 implies avx2");
                        others.push(rows(knn_avx512(
                            &fg, &f, None, k, e, l, 10, 32, None, &mut vis,
                        )));
                        others.push(rows(knn_avx512(
                            &fg,
                            &iq,
                            Some(&f),
                            k,
                            e,
                            l,
                            10,
                            32,
                            None,
                            &mut vis,
                        )));
                        others.push(rows(knn_avx2(
                            &fg, &f, None, k2, e, l, 10, 32, None, &mut vis,
                        )));
                        others.push(rows(knn_avx2(
                            &fg,
                            &iq,
                            Some(&f),
                            k2,
                            e,
                            l,
                            10,
                            32,
                            None,
                            &mut vis,
                        )));
                    },
                    // SAFETY: as above.
                    BestKern::Avx2(k) => unsafe {
                        others.push(rows(knn_avx2(
                            &fg, &f, None, k, e, l, 10, 32, None, &mut vis,
                        )));
                        others.push(rows(knn_avx2(
                            &fg,
                            &iq,
                            Some(&f),
                            k,
                            e,
                            l,
                            10,
                            32,
                            None,
                            &mut vis,
                        )));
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
