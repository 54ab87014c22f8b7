//! A filter's rows over an index generation: where the search module's filter tree meets the
//! generation's payload indexes (kept out of `search` so that `search` does not depend on
//! `generation`, which already depends on it).

use std::collections::BTreeSet;

use safeauto_index::RowFilter;
use safeauto_storage::State;

use crate::conventions::parse_payload;
use crate::generation::Generation;
use crate::search::filter::{Cond, Group, RowView};
use crate::search::payload_index::IndexedField;

/// The rows of an index generation that pass `g`, as a bitset over the generation's rows
/// (restricted to `live`). Conditions on fields with a payload index of a fitting type are
/// answered by the index; the others read the rows' payloads. The keys read from payloads are
/// added to `scanned`.
pub(crate) fn generation_rows(
    gen: &Generation,
    s: &State,
    live: &RowFilter,
    g: &Group,
    scanned: &mut BTreeSet<String>,
) -> RowFilter {
    let mut acc = live.clone();
    for c in &g.must {
        acc.intersect_with(&cond_rows(gen, s, live, c, scanned));
    }
    if !g.should.is_empty() {
        let mut any = RowFilter::none(live.len());
        for c in &g.should {
            any.union_with(&cond_rows(gen, s, live, c, scanned));
        }
        acc.intersect_with(&any);
    }
    for c in &g.must_not {
        acc.intersect_with(&cond_rows(gen, s, live, c, scanned).complement());
    }
    acc
}

fn cond_rows(
    gen: &Generation,
    s: &State,
    live: &RowFilter,
    c: &Cond,
    scanned: &mut BTreeSet<String>,
) -> RowFilter {
    let key = match c {
        Cond::Group(g) => return generation_rows(gen, s, live, g, scanned),
        Cond::HasId(ids) => {
            let mut f = RowFilter::none(live.len());
            for id in ids {
                if let Some(r) = gen.index.row_of(id) {
                    f.allow(r);
                }
            }
            return f;
        }
        Cond::Predicate { bits, .. } => {
            let mut f = RowFilter::none(live.len());
            for r in live.iter() {
                if gen.has_predicates(r, bits) {
                    f.allow(r);
                }
            }
            return f;
        }
        Cond::Match { key, .. } | Cond::MatchAny { key, .. } | Cond::Range { key, .. } => key,
    };
    if let Some(f) = gen
        .payload_index(&key.field())
        .and_then(|ix: std::sync::Arc<IndexedField>| ix.rows(c, live.len()))
    {
        return f;
    }
    scanned.insert(key.key());
    let mut f = RowFilter::none(live.len());
    for r in live.iter() {
        let Some(row) = gen.index.id(r).and_then(|id| s.get(id)) else {
            continue;
        };
        let payload = parse_payload(row.payload());
        if c.matches(&mut RowView::new(&row), Some(&payload)) {
            f.allow(r);
        }
    }
    f
}
