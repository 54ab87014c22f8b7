//! HNSW construction written for this crate (instead of hnsw_rs; see the crate docs for why):
//! parallel insertion with one mutex per node, the "heuristic" neighbour selection of the HNSW
//! paper (Malkov & Yashunin, alg. 4), levels drawn from a per-node seeded hash so a build is
//! reproducible for a given seed when run on one thread.

use super::search::{beam, greedy, Space, Visited, VISITED};
use super::Neighbors;
use crate::kernel::dot_body;
use crate::topk::Hit;
use parking_lot::{Mutex, RwLock};
use std::sync::atomic::{AtomicUsize, Ordering};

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

fn splitmix(x: u64) -> u64 {
    crate::bench::synth::mix64(x.wrapping_add(0x9E37_79B9_7F4A_7C15))
}

/// Level of `node`: floor(-ln(U) / ln(m)), U uniform in (0, 1].
fn level_of(node: usize, seed: u64, m: usize) -> usize {
    let u = ((splitmix(seed ^ splitmix(node as u64)) >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
    ((-u.ln() / (m as f64).ln()) as usize).min(MAX_LEVEL)
}

struct Building<'a> {
    sp: Space<'a>,
    cfg: &'a BuildCfg,
    links: Vec<Mutex<Vec<Vec<u32>>>>,
    /// (entry node, its level); written only when a node taller than the graph arrives.
    entry: RwLock<(u32, usize)>,
}

impl Neighbors for Building<'_> {
    #[inline(always)]
    fn with<R>(&self, node: u32, level: usize, f: impl FnOnce(&[u32]) -> R) -> R {
        // Copy under the lock, call outside it: `f` may score vectors for a while.
        let mut buf = [0u32; 128];
        let mut len = 0;
        {
            let l = self.links[node as usize].lock();
            if let Some(list) = l.get(level) {
                len = list.len().min(buf.len());
                buf[..len].copy_from_slice(&list[..len]);
            }
        }
        f(&buf[..len])
    }
}

impl Building<'_> {
    #[inline(always)]
    fn vec(&self, r: u32) -> &[f32] {
        let d = self.sp.dim;
        &self.sp.data[r as usize * d..(r as usize + 1) * d]
    }

    /// Heuristic selection: keep a candidate only if it is closer to the base than to every
    /// neighbour already kept (this spreads links across directions and keeps clusters bridged).
    #[inline(always)]
    fn select(&self, cands: &[Hit], m: usize) -> Vec<u32> {
        let mut kept: Vec<u32> = Vec::with_capacity(m);
        for c in cands {
            if kept.len() >= m {
                break;
            }
            let cv = self.vec(c.row);
            if kept.iter().all(|&k| dot_body(cv, self.vec(k)) <= c.score) {
                kept.push(c.row);
            }
        }
        kept
    }

    #[inline(always)]
    fn insert(&self, q: u32, level: usize, vis: &mut Visited) {
        let qv = self.vec(q);
        let (entry, top) = *self.entry.read();
        let mut ep = Hit {
            row: entry,
            score: self.sp.score(entry, qv),
        };
        for l in (level + 1..=top).rev() {
            ep = greedy(self, &self.sp, qv, ep, l);
        }
        let mut eps = vec![ep];
        for l in (0..=level.min(top)).rev() {
            vis.reset(self.sp.n);
            let cands: Vec<Hit> = beam(
                self,
                &self.sp,
                qv,
                &eps,
                self.cfg.ef_construction,
                l,
                None,
                vis,
            )
            .into_iter()
            .filter(|h| h.row != q)
            .collect();
            let chosen = self.select(&cands, self.cfg.m);
            self.links[q as usize].lock()[l] = chosen.clone();
            let cap = if l == 0 { 2 * self.cfg.m } else { self.cfg.m };
            for &nb in &chosen {
                self.link_back(nb, q, l, cap);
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

    /// Adds `q` to `nb`'s list on `level`, re-selecting with the heuristic when it overflows.
    #[inline(always)]
    fn link_back(&self, nb: u32, q: u32, level: usize, cap: usize) {
        let mut guard = self.links[nb as usize].lock();
        let Some(list) = guard.get_mut(level) else {
            return;
        };
        if list.contains(&q) {
            return;
        }
        if list.len() < cap {
            list.push(q);
            return;
        }
        let nv = self.vec(nb);
        let mut cands: Vec<Hit> = list
            .iter()
            .chain(std::iter::once(&q))
            .map(|&r| Hit {
                row: r,
                score: dot_body(nv, self.vec(r)),
            })
            .collect();
        crate::topk::sort_hits(&mut cands);
        *list = self.select(&cands, cap);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn insert_avx2(b: &Building, q: u32, level: usize, vis: &mut Visited) {
    b.insert(q, level, vis)
}

/// `b.insert` compiled with the best kernel this CPU has (`avx2` from `kernel::has_avx2`).
fn insert_best(b: &Building, q: u32, level: usize, vis: &mut Visited, avx2: bool) {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: the caller checked AVX2+FMA support.
        return unsafe { insert_avx2(b, q, level, vis) };
    }
    let _ = avx2;
    b.insert(q, level, vis)
}

/// Builds the graph over the `n x dim` unit vectors in `data`. `done` counts inserted points (for
/// progress reporting from another thread). Runs on the current rayon pool.
pub(crate) fn build(
    data: &[f32],
    dim: usize,
    cfg: &BuildCfg,
    threads: usize,
    done: &AtomicUsize,
) -> Graph {
    let n = data.len() / dim;
    let levels: Vec<usize> = (0..n).map(|i| level_of(i, cfg.seed, cfg.m)).collect();
    let b = Building {
        sp: Space { data, dim, n },
        cfg,
        links: levels
            .iter()
            .map(|&l| Mutex::new(vec![Vec::new(); l + 1]))
            .collect(),
        entry: RwLock::new((0, levels.first().copied().unwrap_or(0))),
    };
    if n > 1 {
        #[cfg(target_arch = "x86_64")]
        let avx2 = crate::kernel::has_avx2();
        #[cfg(not(target_arch = "x86_64"))]
        let avx2 = false;
        let work = |i: usize| {
            VISITED.with(|v| insert_best(&b, i as u32, levels[i], &mut v.borrow_mut(), avx2));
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
    Graph {
        links: b.links.into_iter().map(Mutex::into_inner).collect(),
        entry,
        max_level,
    }
}

/// Level-0 reachability from the entry point; links every unreachable node from its nearest
/// reachable neighbour (found by searching the graph for its vector). Returns how many it linked.
pub(crate) fn repair(g: &mut Graph, data: &[f32], dim: usize, ef: usize) -> usize {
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
        let view = LinksView(&g.links);
        let ep = Hit {
            row: g.entry,
            score: sp.score(g.entry, q),
        };
        vis.reset(n);
        // The search only walks reachable nodes, so its best hit is a reachable host.
        let host = beam(&view, &sp, q, &[ep], ef, 0, None, &mut vis)
            .into_iter()
            .find(|h| h.row != u && seen[h.row as usize])
            .map_or(g.entry, |h| h.row);
        g.links[host as usize][0].push(u);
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
    fn with<R>(&self, node: u32, level: usize, f: impl FnOnce(&[u32]) -> R) -> R {
        f(self
            .0
            .get(node as usize)
            .and_then(|l| l.get(level))
            .map_or(&[], |v| v.as_slice()))
    }
}
