//! The exact scan of cached embeddings and the final top-K selection.

use std::collections::HashSet;

use safeauto_storage::experience::predicate_names;
use safeauto_storage::{Loc, Schema, State};

use super::cache::Cache;
use super::filter::RowView;
use super::tail_index::TailCandidates;
use super::{Filter, Hit, Query};
use crate::conventions::parse_payload;
use crate::embedder::row_vectors;
use safeauto_index::kernel::{dot, scores_into};
use safeauto_index::RowFilter;

/// Calls `each(row, score)` for the rows of `m` (row-major, `dim` wide) that `allow` keeps (every
/// row without it). A sparse `allow` scores only its rows; otherwise one tight pass over the whole
/// matrix is cheaper than picking rows out of it.
fn for_each_score(
    m: &[f32],
    dim: usize,
    qe: &[f32],
    allow: Option<&RowFilter>,
    mut each: impl FnMut(usize, f32),
) {
    let rows = m.len() / dim;
    match allow {
        Some(a) if a.count() * 4 < rows => {
            for r in a.iter().map(|r| r as usize).filter(|&r| r < rows) {
                each(r, dot(&m[r * dim..(r + 1) * dim], qe));
            }
        }
        _ => {
            let mut scores = vec![0f32; rows];
            scores_into(m, dim, qe, &mut scores);
            for (r, score) in scores.into_iter().enumerate() {
                if allow.is_none_or(|a| a.contains(r as u32)) {
                    each(r, score);
                }
            }
        }
    }
}

/// Exact scores of cached rows written after `min_lsn` that pass the cheap filters and that the
/// payload indexes (`tail`) do not rule out.
pub(crate) fn scan_cache(
    cache: &Cache,
    s: &State,
    qe: &[f32],
    dim: usize,
    min_lsn: u64,
    f: &Filter,
    tail: Option<&TailCandidates>,
) -> Vec<(f32, Loc)> {
    let dim = dim.max(1);
    let excluded: HashSet<Loc> = f.exclude_ids.iter().filter_map(|id| s.loc(id)).collect();
    let must = f.must_have.as_deref();
    let passes_bits = |bits: &[u64]| {
        must.is_none_or(|m| {
            m.iter()
                .enumerate()
                .all(|(i, w)| bits.get(i).copied().unwrap_or(0) & w == *w)
        })
    };
    let mut cands: Vec<(f32, Loc)> = Vec::new();
    for (si, seg) in s.segments.iter().enumerate() {
        let Some(m) = cache.segs.get(&seg.id) else {
            continue;
        };
        cands.reserve(seg.rows());
        let allow = tail.and_then(|t| t.segs.get(&seg.id));
        for_each_score(m, dim, qe, allow, |r, score| {
            if !s.seg_row_live(si, r) || (min_lsn > 0 && seg.lsn_of(r) <= min_lsn) {
                return;
            }
            if must.is_some() && !passes_bits(seg.predicates(r)) {
                return;
            }
            let loc = Loc::Seg {
                seg: si as u32,
                row: r as u32,
            };
            if !excluded.is_empty() && excluded.contains(&loc) {
                return;
            }
            cands.push((score, loc));
        });
    }
    let mem_rows = s.mem_rows().min(cache.mem.len() / dim);
    let allow = tail.and_then(|t| t.mem.as_ref());
    for_each_score(&cache.mem[..mem_rows * dim], dim, qe, allow, |i, score| {
        if !s.mem_live(i) {
            return;
        }
        let loc = Loc::Mem(i as u32);
        let Some(row) = s.row(loc) else { return };
        if (min_lsn > 0 && row.lsn() <= min_lsn)
            || !passes_bits(row.predicates())
            || excluded.contains(&loc)
        {
            return;
        }
        cands.push((score, loc));
    });
    cands
}

/// Highest-scoring candidates that pass the payload filter, best first. Payload checks are
/// lazy: only candidates that could make the top K are parsed.
pub(crate) fn select_top(
    s: &State,
    schema: &Schema,
    mut cands: Vec<(f32, Loc)>,
    q: &Query,
) -> Vec<Hit> {
    let mut hits = Vec::with_capacity(q.k);
    let mut start = 0;
    let mut window = (q.k + 16).min(cands.len());
    while hits.len() < q.k && start < cands.len() {
        let rest = &mut cands[start..];
        let w = window.min(rest.len());
        if w < rest.len() {
            rest.select_nth_unstable_by(w, |a, b| b.0.total_cmp(&a.0));
        }
        rest[..w].sort_by(|a, b| b.0.total_cmp(&a.0));
        for &(score, loc) in &rest[..w] {
            let Some(row) = s.row(loc) else { continue };
            let payload = parse_payload(row.payload());
            if q.filter
                .exclude_payload
                .iter()
                .any(|(f, v)| payload.get(f) == Some(v))
            {
                continue;
            }
            if let Some(c) = &q.filter.cond {
                if !c.matches_view(&mut RowView::new(&row), Some(&payload)) {
                    continue;
                }
            }
            let vectors = q.with_vectors.then(|| {
                schema
                    .modality_names()
                    .zip(row_vectors(schema, &row))
                    .filter_map(|(m, v)| Some((m.to_string(), v?.to_vec())))
                    .collect()
            });
            hits.push(Hit {
                id: row.id().to_string(),
                score,
                predicates: predicate_names(row.predicates(), schema),
                payload,
                vectors,
            });
            if hits.len() == q.k {
                break;
            }
        }
        start += w;
        window *= 4;
    }
    hits
}
