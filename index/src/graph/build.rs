//! HNSW construction written for this crate (instead of hnsw_rs; see the crate docs for why):
//! parallel insertion with one mutex per node, the "heuristic" neighbour selection of the HNSW
//! paper (Malkov & Yashunin, alg. 4), levels drawn in node order from one seeded generator so a build is
//! reproducible for a given seed when run on one thread.

use super::search::{beam, greedy, F32Query, I8Rows, Rows, Scorer, Space, Visited, VISITED};
use super::Neighbors;
use crate::kernel::{BestKern, Kern, Portable};
use crate::topk::Hit;
use parking_lot::{Mutex, RwLock};
use std::sync::atomic::{AtomicU32, AtomicUsize, Ordering};

/// Highest level a node can get (levels beyond are astronomically unlikely at m >= 4).
const MAX_LEVEL: usize = 15;

/// Neighbour lists per node per level, as built; `links[node][level]`.
pub(crate) type Links = Vec<Vec<Vec<u32>>>;

pub(crate) struct Graph {
    pub links: Links,
    pub entry: u32,
    pub max_level: usize,
}

pub(crate) struct BuildCfg {
    pub m: usize,
    pub ef_construction: usize,
    pub seed: u64,
}

/// Levels of `n` nodes, drawn in node order from one generator seeded by `seed`:
/// floor(-ln(U) / ln(m)), U uniform in (0, 1].
fn levels(n: usize, seed: u64, m: usize) -> Vec<usize> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
    let ln_m = (m as f64).ln();
    (0..n)
        .map(|_| {
            let u = 1.0 - rng.random::<f64>();
            ((-u.ln() / ln_m) as usize).min(MAX_LEVEL)
        })
        .collect()
}

struct Building<'a, R> {
    /// What insertion scores: the f32 rows, or their i8 codes (a quarter of the memory traffic
    /// of a walk that is bound by memory latency).
    rows: R,
    cfg: &'a BuildCfg,
    /// Per node: the lock for all its lists, and its upper-level lists (`[level]`; the level-0
    /// slot stays empty while building, level 0 lives in `l0`).
    links: Vec<Mutex<Vec<Vec<u32>>>>,
    /// Level 0 as `stride0 = 2m + 1` words per node, `[len, ids..]`: one fixed address per node
    /// (prefetchable, no pointer chase through the lock's Vec). Read and written only under the
    /// node's `links` lock; atomics (Relaxed, the lock orders them) keep the shared array safe code.
    l0: Vec<AtomicU32>,
    stride0: usize,
    /// (entry node, its level); written only when a node taller than the graph arrives.
    entry: RwLock<(u32, usize)>,
}

impl<R: Rows> Neighbors for Building<'_, R> {
    #[inline(always)]
    fn list<'a>(&'a self, node: u32, level: usize, buf: &'a mut Vec<u32>) -> &'a [u32] {
        // Copy under the lock, score outside it.
        let guard = self.links[node as usize].lock();
        if level == 0 {
            self.read0(node, buf);
        } else {
            buf.clear();
            if let Some(list) = guard.get(level) {
                buf.extend_from_slice(list);
            }
        }
        buf
    }

    #[inline(always)]
    fn prefetch(&self, node: u32) {
        crate::kernel::prefetch_lines(std::slice::from_ref(&self.links[node as usize]));
        crate::kernel::prefetch_lines(self.block0(node));
    }
}

impl<R: Rows> Building<'_, R> {
    #[inline(always)]
    fn block0(&self, node: u32) -> &[AtomicU32] {
        let at = node as usize * self.stride0;
        &self.l0[at..at + self.stride0]
    }

    /// `node`'s level-0 list into `out`. The caller holds `node`'s lock.
    #[inline(always)]
    fn read0(&self, node: u32, out: &mut Vec<u32>) {
        let b = self.block0(node);
        let len = (b[0].load(Ordering::Relaxed) as usize).min(b.len() - 1);
        out.clear();
        for x in &b[1..=len] {
            out.push(x.load(Ordering::Relaxed));
        }
    }

    /// Sets `node`'s level-0 list. The caller holds `node`'s lock; `ids` fits (at most 2m).
    #[inline(always)]
    fn write0(&self, node: u32, ids: &[u32]) {
        let b = self.block0(node);
        let len = ids.len().min(b.len() - 1);
        for (slot, &x) in b[1..].iter().zip(&ids[..len]) {
            slot.store(x, Ordering::Relaxed);
        }
        b[0].store(len as u32, Ordering::Relaxed);
    }

    /// Heuristic selection: keep a candidate only if it is closer to the base than to every
    /// neighbour already kept (this spreads links across directions and keeps clusters bridged).
    #[inline(always)]
    fn select<K: Kern>(&self, kern: K, cands: &[Hit], m: usize) -> Vec<u32> {
        let mut kept: Vec<u32> = Vec::with_capacity(m);
        for c in cands {
            if kept.len() >= m {
                break;
            }
            // A plain loop, not `iter().all(closure)`: see `Neighbors` on closures and AVX2.
            let mut diverse = true;
            for &k in &kept {
                if self.rows.dot(kern, c.row, k) > c.score {
                    diverse = false;
                    break;
                }
            }
            if diverse {
                kept.push(c.row);
            }
        }
        kept
    }

    #[inline(always)]
    fn insert<K: Kern>(&self, kern: K, q: u32, level: usize, vis: &mut Visited) {
        let sc = self.rows.query(q);
        let (entry, top) = *self.entry.read();
        let mut ep = Hit {
            row: entry,
            score: sc.score(kern, entry),
        };
        for l in (level + 1..=top).rev() {
            ep = greedy(self, &sc, kern, ep, l);
        }
        let mut eps = vec![ep];
        for l in (0..=level.min(top)).rev() {
            vis.reset(self.rows.n());
            let cands: Vec<Hit> = beam(
                self,
                &sc,
                kern,
                &eps,
                self.cfg.ef_construction,
                l,
                None,
                vis,
            )
            .into_iter()
            .filter(|h| h.row != q)
            .collect();
            let chosen = self.select(kern, &cands, self.cfg.m);
            let cap = if l == 0 { 2 * self.cfg.m } else { self.cfg.m };
            self.set_own(kern, q, l, &chosen, cap);
            for &nb in &chosen {
                self.link_back(kern, nb, q, l, cap);
            }
            if !cands.is_empty() {
                eps = cands;
            }
        }
        if level > top {
            let mut e = self.entry.write();
            if level > e.1 {
                *e = (q, level);
            }
        }
    }

    /// Sets `q`'s own list on `level` to `chosen`, keeping links that other threads added while `q`
    /// was searching: `q` is reachable from the level above (a concurrent insert can descend to it
    /// and link back into its still-empty list) before its list here is written. Overwriting those
    /// lost the reverse edge of a fresh neighbour, and a 2-thread build of 4000 points then left a
    /// few points that a self-query at ef 32 could not find.
    #[inline(always)]
    fn set_own<K: Kern>(&self, kern: K, q: u32, level: usize, chosen: &[u32], cap: usize) {
        let mut guard = self.links[q as usize].lock();
        let mut list = Vec::with_capacity(cap + 1);
        if level == 0 {
            self.read0(q, &mut list);
        } else {
            list = std::mem::take(&mut guard[level]);
        }
        if list.is_empty() {
            list.extend_from_slice(chosen);
        } else {
            let mut merged = chosen.to_vec();
            for x in list {
                if !merged.contains(&x) {
                    merged.push(x);
                }
            }
            list = merged;
            if list.len() > cap {
                list = self.reselect(kern, q, &list, cap);
            }
        }
        if level == 0 {
            self.write0(q, &list);
        } else {
            guard[level] = list;
        }
    }

    /// The heuristic's pick of at most `cap` of `ids` as neighbours of `base`.
    #[inline(always)]
    fn reselect<K: Kern>(&self, kern: K, base: u32, ids: &[u32], cap: usize) -> Vec<u32> {
        let mut cands: Vec<Hit> = Vec::with_capacity(ids.len());
        for &r in ids {
            cands.push(Hit {
                row: r,
                score: self.rows.dot(kern, base, r),
            });
        }
        crate::topk::sort_hits(&mut cands);
        self.select(kern, &cands, cap)
    }

    /// Adds `q` to `nb`'s list on `level`, re-selecting with the heuristic when it overflows.
    #[inline(always)]
    fn link_back<K: Kern>(&self, kern: K, nb: u32, q: u32, level: usize, cap: usize) {
        let mut guard = self.links[nb as usize].lock();
        if level == 0 {
            let mut list = Vec::with_capacity(cap + 1);
            self.read0(nb, &mut list);
            if self.add_link(kern, nb, q, &mut list, cap) {
                self.write0(nb, &list);
            }
        } else if let Some(list) = guard.get_mut(level) {
            self.add_link(kern, nb, q, list, cap);
        }
    }

    /// `list` (of `nb`) with `q` added, re-selected down to `cap` if needed; false if unchanged.
    #[inline(always)]
    fn add_link<K: Kern>(&self, kern: K, nb: u32, q: u32, list: &mut Vec<u32>, cap: usize) -> bool {
        if list.contains(&q) {
            return false;
        }
        if list.len() < cap {
            list.push(q);
            return true;
        }
        list.push(q);
        *list = self.reselect(kern, nb, list, cap);
        true
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn insert_avx2<R: Rows>(
    b: &Building<R>,
    kern: crate::kernel::Avx2,
    q: u32,
    level: usize,
    vis: &mut Visited,
) {
    b.insert(kern, q, level, vis)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni,avx2,fma")]
unsafe fn insert_avx512<R: Rows>(
    b: &Building<R>,
    kern: crate::kernel::Avx512,
    q: u32,
    level: usize,
    vis: &mut Visited,
) {
    b.insert(kern, q, level, vis)
}

/// `b.insert` compiled with the best kernel this CPU has.
fn insert_best<R: Rows>(b: &Building<R>, q: u32, level: usize, vis: &mut Visited, kern: BestKern) {
    match kern {
        // SAFETY: a SIMD kernel value is only handed out after its CPU check.
        #[cfg(target_arch = "x86_64")]
        BestKern::Avx512(kn) => unsafe { insert_avx512(b, kn, q, level, vis) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        BestKern::Avx2(kn) => unsafe { insert_avx2(b, kn, q, level, vis) },
        BestKern::Portable => b.insert(Portable, q, level, vis),
    }
}

/// Builds the graph over the `n x dim` unit vectors in `data`, scoring with their i8 `codes`
/// (codes, per-row scales) where given. `done` counts inserted points (for progress reporting from
/// another thread). Runs on the current rayon pool.
pub(crate) fn build(
    data: &[f32],
    dim: usize,
    codes: Option<(&[i8], &[f32])>,
    cfg: &BuildCfg,
    threads: usize,
    done: &AtomicUsize,
) -> Graph {
    let n = data.len() / dim;
    match codes {
        Some((c, s)) => build_with(I8Rows::new(c, s, dim), cfg, threads, done),
        None => build_with(Space { data, dim, n }, cfg, threads, done),
    }
}

fn build_with<R: Rows>(rows: R, cfg: &BuildCfg, threads: usize, done: &AtomicUsize) -> Graph {
    let n = rows.n();
    let levels = levels(n, cfg.seed, cfg.m);
    let b = Building {
        rows,
        cfg,
        links: levels
            .iter()
            .map(|&l| Mutex::new(vec![Vec::new(); l + 1]))
            .collect(),
        l0: (0..n * (2 * cfg.m + 1))
            .map(|_| AtomicU32::new(0))
            .collect(),
        stride0: 2 * cfg.m + 1,
        entry: RwLock::new((0, levels.first().copied().unwrap_or(0))),
    };
    if n > 1 {
        let kern = crate::kernel::best_kern();
        let work = |i: usize| {
            VISITED.with(|v| insert_best(&b, i as u32, levels[i], &mut v.borrow_mut(), kern));
            done.fetch_add(1, Ordering::Relaxed);
        };
        if threads == 1 {
            (1..n).for_each(work);
        } else {
            use rayon::prelude::*;
            // Insert a sequential prefix first so parallel inserts start from a real graph.
            let prefix = n.min(1000);
            (1..prefix).for_each(work);
            (prefix..n).into_par_iter().with_min_len(64).for_each(work);
        }
    }
    done.fetch_add(1, Ordering::Relaxed);
    let (entry, max_level) = *b.entry.read();
    let mut links: Links = Vec::with_capacity(n);
    for (node, lock) in b.links.iter().enumerate() {
        let mut lists = std::mem::take(&mut *lock.lock());
        b.read0(node as u32, &mut lists[0]);
        links.push(lists);
    }
    Graph {
        links,
        entry,
        max_level,
    }
}

/// How many reachable nodes link each orphan. One link from the nearest reachable node is not
/// enough: a search for the orphan's own vector at a small ef often settles next to it without
/// expanding that one host (seen in 2-thread builds, where link-back races orphan a few nodes).
const REPAIR_LINKS: usize = 3;

/// Level-0 reachability from the entry point; links every unreachable node from its nearest
/// reachable neighbours (found by searching the graph for its vector), preferring hosts with fewer
/// than `cap` links so the fixed level-0 block stride stays `cap`. Returns how many it linked.
pub(crate) fn repair(g: &mut Graph, data: &[f32], dim: usize, ef: usize, cap: usize) -> usize {
    let n = g.links.len();
    if n == 0 {
        return 0;
    }
    let mut seen = vec![false; n];
    let mut stack = vec![g.entry];
    seen[g.entry as usize] = true;
    flood(&g.links, &mut seen, &mut stack);
    let sp = Space { data, dim, n };
    let mut repaired = 0;
    let mut vis = Visited::default();
    for u in 0..n as u32 {
        if seen[u as usize] {
            continue;
        }
        let q = &data[u as usize * dim..(u as usize + 1) * dim];
        vis.reset(n);
        // The search only walks reachable nodes, so its hits are reachable hosts, best first.
        // Portable kernel: orphans are few, not worth a `#[target_feature]` copy.
        let sc = F32Query { sp: &sp, q };
        let ep = Hit {
            row: g.entry,
            score: sc.score(Portable, g.entry),
        };
        let hits = beam(
            &LinksView(&g.links),
            &sc,
            Portable,
            &[ep],
            ef,
            0,
            None,
            &mut vis,
        );
        let mut hosts: Vec<u32> = hits
            .iter()
            .filter(|h| {
                h.row != u && seen[h.row as usize] && g.links[h.row as usize][0].len() < cap
            })
            .take(REPAIR_LINKS)
            .map(|h| h.row)
            .collect();
        if hosts.is_empty() {
            // Every candidate is full: overflow the best one (the block stride grows by one).
            hosts.push(hits.iter().find(|h| h.row != u).map_or(g.entry, |h| h.row));
        }
        for h in hosts {
            g.links[h as usize][0].push(u);
        }
        repaired += 1;
        seen[u as usize] = true;
        stack.push(u);
        flood(&g.links, &mut seen, &mut stack);
    }
    repaired
}

fn flood(links: &Links, seen: &mut [bool], stack: &mut Vec<u32>) {
    while let Some(x) = stack.pop() {
        for &nb in &links[x as usize][0] {
            if !seen[nb as usize] {
                seen[nb as usize] = true;
                stack.push(nb);
            }
        }
    }
}

/// Read-only view of built links for the search routine.
pub(crate) struct LinksView<'a>(pub &'a Links);

impl Neighbors for LinksView<'_> {
    fn list<'a>(&'a self, node: u32, level: usize, _buf: &'a mut Vec<u32>) -> &'a [u32] {
        self.0
            .get(node as usize)
            .and_then(|l| l.get(level))
            .map_or(&[], |v| v.as_slice())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::layout::{flatten, FlatGraph, NONE};

    fn unit_rows(n: usize, dim: usize) -> Vec<f32> {
        safeauto_datagen::vectors::LowRank::new(dim, 4, 0.5, 3).sample(n, 5)
    }

    fn built(data: &[f32], dim: usize) -> Graph {
        let cfg = BuildCfg {
            m: 4,
            ef_construction: 32,
            seed: 9,
        };
        build(data, dim, None, &cfg, 1, &AtomicUsize::new(0))
    }

    fn reachable(links: &Links, entry: u32) -> usize {
        let mut seen = vec![false; links.len()];
        seen[entry as usize] = true;
        flood(links, &mut seen, &mut vec![entry]);
        seen.iter().filter(|&&s| s).count()
    }

    /// Cuts every level-0 link into `victims`, making them orphans.
    fn orphan(g: &mut Graph, victims: &[u32]) {
        for l in &mut g.links {
            l[0].retain(|x| !victims.contains(x));
        }
    }

    #[test]
    fn repair_links_orphans_from_hosts_with_room() {
        let (n, dim) = (400, 16);
        let data = unit_rows(n, dim);
        let mut g = built(&data, dim);
        let victims: Vec<u32> = (0..n as u32)
            .filter(|&r| r != g.entry)
            .step_by(37)
            .collect();
        orphan(&mut g, &victims);
        let cap = 8;
        // Leave room everywhere: the stride must stay `cap`.
        for l in &mut g.links {
            l[0].truncate(cap - 1);
        }
        assert!(reachable(&g.links, g.entry) < n);
        let fixed = repair(&mut g, &data, dim, 32, cap);
        assert!(fixed >= victims.len(), "{fixed} < {}", victims.len());
        assert_eq!(reachable(&g.links, g.entry), n);
        for &v in &victims {
            let hosts = g.links.iter().filter(|l| l[0].contains(&v)).count();
            assert!((1..=REPAIR_LINKS).contains(&hosts), "{v}: {hosts} hosts");
        }
        assert!(g.links.iter().all(|l| l[0].len() <= cap));
        let flat = flatten(&g.links);
        assert_eq!(flat.l0.len(), n * cap);
    }

    #[test]
    fn full_hosts_overflow_one_block_and_search_still_reads_it() {
        let (n, dim) = (300, 16);
        let data = unit_rows(n, dim);
        let mut g = built(&data, dim);
        let victim = (0..n as u32).find(|&r| r != g.entry).unwrap_or(1);
        orphan(&mut g, &[victim]);
        // Cap 0: every host counts as full, so repair overflows exactly one.
        assert_eq!(repair(&mut g, &data, dim, 32, 0), 1);
        assert_eq!(reachable(&g.links, g.entry), n);
        let hosts: Vec<usize> = (0..n)
            .filter(|&h| g.links[h][0].contains(&victim))
            .collect();
        assert_eq!(hosts.len(), 1);
        let host = hosts[0] as u32;
        let flat = flatten(&g.links);
        let stride = flat.l0.len() / n;
        assert_eq!(
            stride,
            g.links.iter().map(|l| l[0].len()).max().unwrap_or(0)
        );
        let fg = FlatGraph {
            l0: &flat.l0,
            stride,
            up_ptr: &flat.up_ptr,
            up_off: &flat.up_off,
            up_adj: &flat.up_adj,
        };
        let block = fg.neighbors(host, 0);
        assert_eq!(block.len(), stride);
        assert!(block.contains(&victim));
        // Shorter lists are padded, and padding only follows real ids.
        for node in 0..n as u32 {
            let b = fg.neighbors(node, 0);
            let real = b.iter().take_while(|&&x| x != NONE).count();
            assert_eq!(real, g.links[node as usize][0].len());
            assert!(b[real..].iter().all(|&x| x == NONE));
        }
    }
}
