//! Filtered search across selectivities: for each fraction of rows a filter keeps, a seeded random
//! subset of the index's rows is allowed and every query is answered three ways: by
//! [`Index::search`] (the plan it picks), by the filtered graph walk forced, and by the exact scan
//! of the allowed rows (the ground truth and the fallback the plan must not be slower than).

use super::AnnError;
use safeauto_index::Hit;
use safeauto_index::IndexError;
use safeauto_index::RowFilter;
use safeauto_index::{Index, Plan};
use serde::Serialize;
use std::time::Instant;

/// Options of [`filter()`].
#[derive(Debug, Clone)]
pub struct FilterOptions {
    pub k: usize,
    /// The `ef` a caller asks for; the planner widens it for selective filters.
    pub ef: usize,
    /// Fractions of rows each filter keeps, e.g. 0.5, 0.1, 0.01, 0.001.
    pub selectivities: Vec<f64>,
    /// Seeds the allowed-row subsets.
    pub seed: u64,
}

impl Default for FilterOptions {
    fn default() -> Self {
        FilterOptions {
            k: 10,
            ef: 64,
            selectivities: vec![0.5, 0.1, 0.01, 0.001],
            seed: 7,
        }
    }
}

/// Latency percentiles of one way of answering, in microseconds, and its recall@k against the
/// exact filtered top-k.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct PathStats {
    pub recall: f64,
    pub p50_us: f64,
    pub p99_us: f64,
}

/// One selectivity.
#[derive(Debug, Clone, Serialize)]
pub struct FilterPoint {
    pub selectivity: f64,
    /// Rows the filter allows.
    pub allowed: usize,
    /// What [`Index::search`] does for this filter (for the first query; it depends only on the
    /// filter's row count, k and ef).
    pub plan: Plan,
    /// [`Index::search`], whatever it plans.
    pub planned: PathStats,
    /// The planner's widened beam width for this filter.
    pub graph_ef: usize,
    /// The filtered graph walk at `graph_ef`, forced even where the plan is exact.
    pub graph: PathStats,
    /// The filtered graph walk at the caller's `ef`, not widened.
    pub graph_unwidened: PathStats,
    /// The exact scan of the allowed rows (recall 1 by definition).
    pub exact: PathStats,
    /// Every hit of every path was an allowed row.
    pub only_allowed: bool,
}

/// What `bench filter` reports.
#[derive(Debug, Clone, Serialize)]
pub struct FilterReport {
    pub n: usize,
    pub dim: usize,
    pub queries: usize,
    pub k: usize,
    pub ef: usize,
    pub points: Vec<FilterPoint>,
}

/// A filter allowing `round(selectivity * n)` rows (at least one) drawn without replacement.
pub fn random_filter(n: usize, selectivity: f64, seed: u64) -> RowFilter {
    let keep = ((selectivity * n as f64).round() as usize).clamp(1.min(n), n);
    let mut f = RowFilter::none(n);
    let mut rng = safeauto_datagen::vectors::rng(seed);
    for r in rand::seq::index::sample(&mut rng, n, keep) {
        f.allow(r as u32);
    }
    f
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Times `answer` on every query; returns its stats against `truth` and whether every hit was
/// allowed by `f`.
fn run_path(
    queries: &[f32],
    dim: usize,
    k: usize,
    truth: &[Vec<Hit>],
    f: &RowFilter,
    mut answer: impl FnMut(&[f32]) -> Result<Vec<Hit>, IndexError>,
) -> Result<(PathStats, bool), AnnError> {
    let mut lat = Vec::with_capacity(truth.len());
    let mut got = Vec::with_capacity(truth.len());
    for q in queries.chunks_exact(dim) {
        let t = Instant::now();
        let hits = answer(q)?;
        lat.push(t.elapsed().as_secs_f64() * 1e6);
        got.push(hits);
    }
    lat.sort_by(f64::total_cmp);
    let only_allowed = got.iter().flatten().all(|h| f.contains(h.row));
    // Recall against a truth shorter than k (fewer allowed rows) counts what can be found.
    let (mut hit, mut want) = (0usize, 0usize);
    for (g, t) in got.iter().zip(truth) {
        let t = &t[..t.len().min(k)];
        want += t.len();
        hit += g
            .iter()
            .filter(|h| t.iter().any(|x| x.row == h.row))
            .count();
    }
    Ok((
        PathStats {
            recall: hit as f64 / want.max(1) as f64,
            p50_us: percentile(&lat, 0.5),
            p99_us: percentile(&lat, 0.99),
        },
        only_allowed,
    ))
}

/// Measures filtered search on `idx` for every selectivity of `opts` (see the module docs).
pub fn filter(
    idx: &Index,
    queries: &[f32],
    opts: &FilterOptions,
) -> Result<FilterReport, AnnError> {
    let (n, dim, k) = (idx.len(), idx.dim(), opts.k);
    if queries.is_empty() || !queries.len().is_multiple_of(dim) {
        return Err(AnnError::invalid(
            "queries",
            "empty or not a multiple of dim",
        ));
    }
    let nq = queries.len() / dim;
    let mut points = Vec::new();
    for (i, &s) in opts.selectivities.iter().enumerate() {
        if !(s > 0.0 && s <= 1.0) {
            return Err(AnnError::invalid(
                "selectivities",
                format!("{s} is not in (0, 1]"),
            ));
        }
        let f = random_filter(n, s, opts.seed.wrapping_add(i as u64));
        let truth: Vec<Vec<Hit>> = queries
            .chunks_exact(dim)
            .map(|q| idx.exact(q, k, Some(&f)))
            .collect::<Result<_, _>>()?;
        let plan = idx.plan(k, opts.ef, Some(&f));
        let graph_ef = idx.filtered_ef(k, opts.ef, Some(&f));
        let (exact, ok_e) = run_path(queries, dim, k, &truth, &f, |q| idx.exact(q, k, Some(&f)))?;
        let (graph, ok_g) = run_path(queries, dim, k, &truth, &f, |q| {
            idx.search_planned(q, k, Plan::Graph { ef: graph_ef }, Some(&f))
        })?;
        let (graph_unwidened, ok_u) = run_path(queries, dim, k, &truth, &f, |q| {
            idx.search_planned(q, k, Plan::Graph { ef: opts.ef.max(k) }, Some(&f))
        })?;
        let (planned, ok_p) = run_path(queries, dim, k, &truth, &f, |q| {
            idx.search(q, k, opts.ef, Some(&f))
        })?;
        points.push(FilterPoint {
            selectivity: s,
            allowed: f.count(),
            plan,
            planned,
            graph_ef,
            graph,
            graph_unwidened,
            exact,
            only_allowed: ok_e && ok_g && ok_u && ok_p,
        });
    }
    Ok(FilterReport {
        n,
        dim,
        queries: nq,
        k,
        ef: opts.ef,
        points,
    })
}
