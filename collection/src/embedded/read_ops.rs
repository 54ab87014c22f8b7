//! Reads by id and by filter: many ids at once, a scroll with a stable cursor, an exact count,
//! and deletes by ids or by filter. Each answers within one snapshot of the store's state.
//!
//! A scroll walks live ids in byte order of the id, and its cursor is the first id of the next
//! page. Ids only grow from page to page, so no id comes twice, and an experience live for the
//! whole scroll is never skipped: upserts, deletes and compactions move rows between the tail
//! and segments, but not in the id order. The ordered ids are kept beside the state, built on
//! the first scroll and then caught up from the state's change log.

use std::collections::{BTreeMap, BTreeSet};
use std::ops::Bound;

use parking_lot::{RwLockReadGuard, RwLockWriteGuard};

use safeauto_storage::{Experience, RowRef, Schema, State};

use super::Collection;
use crate::error::CollectionError;
use crate::search::Filter;

/// What a read returns of each experience besides its id and predicates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Projection {
    /// The payload and the text.
    pub payload: bool,
    /// The modality vectors and the text embedding.
    pub vectors: bool,
}

/// The answer to a read of many ids.
#[derive(Debug, Clone)]
pub struct GetMany {
    /// The experiences found, in the order asked; what the projection left out is empty.
    pub experiences: Vec<Experience>,
    /// The ids asked for that are not in the collection, in the order asked.
    pub missing: Vec<String>,
}

/// One page of a scroll.
#[derive(Debug, Clone)]
pub struct ScrollRequest {
    pub filter: Filter,
    /// Most experiences on the page (at least one is returned if any is left).
    pub limit: usize,
    /// Start at the first live id at or after this one (`None`: from the start).
    pub offset: Option<String>,
    pub projection: Projection,
}

#[derive(Debug, Clone)]
pub struct ScrollPage {
    pub experiences: Vec<Experience>,
    /// The id the next page starts at; `None` when no further experience passes the filter.
    pub next_offset: Option<String>,
}

/// Which experiences a delete removes.
#[derive(Debug, Clone)]
pub enum DeleteSelector {
    Ids(Vec<String>),
    Filter(Filter),
}

/// Live ids in order, as of the state change position `pos`.
#[derive(Default)]
pub(super) struct IdOrder {
    /// `None` until the first scroll needs it.
    ids: Option<BTreeSet<String>>,
    pos: u64,
}

impl IdOrder {
    fn fresh(&self, s: &State) -> bool {
        self.ids.is_some() && self.pos == s.change_pos()
    }

    fn refresh(&mut self, s: &State) {
        match (self.ids.as_mut(), s.changes_since(self.pos)) {
            (Some(ids), Some(changed)) => {
                for id in changed {
                    if s.loc(id).is_some() {
                        ids.insert(id.clone());
                    } else {
                        ids.remove(id);
                    }
                }
            }
            // Never built, or so far behind that the change log no longer reaches back.
            _ => self.ids = Some(s.live().map(|(_, r)| r.id().to_string()).collect()),
        }
        self.pos = s.change_pos();
    }
}

/// A row as a read returns it: everything, less what the projection leaves out.
fn project(schema: &Schema, row: &RowRef<'_>, p: Projection) -> Experience {
    let vectors = if p.vectors {
        schema
            .modality_names()
            .filter_map(|m| row.vector(m).map(|v| (m.to_string(), v.to_vec())))
            .collect()
    } else {
        BTreeMap::new()
    };
    Experience {
        id: row.id().to_string(),
        vectors,
        predicates: row.predicates().to_vec(),
        text: if p.payload {
            row.text().map(str::to_string)
        } else {
            None
        },
        text_embedding: if p.vectors {
            row.text_embedding()
        } else {
            None
        },
        payload: if p.payload {
            row.payload().to_string()
        } else {
            String::new()
        },
    }
}

impl Collection {
    /// The ordered live ids, brought up to date with the state `s` the caller holds.
    fn id_order_for(&self, s: &State) -> RwLockReadGuard<'_, IdOrder> {
        {
            let o = self.id_order.read();
            if o.fresh(s) {
                return o;
            }
        }
        let mut o = self.id_order.write();
        if !o.fresh(s) {
            o.refresh(s);
        }
        RwLockWriteGuard::downgrade(o)
    }

    /// The experiences with these ids, in the order asked; ids not there are listed as missing.
    pub fn get_many(&self, ids: &[String], p: Projection) -> GetMany {
        let s = self.store.read();
        let mut out = GetMany {
            experiences: Vec::with_capacity(ids.len()),
            missing: Vec::new(),
        };
        for id in ids {
            match s.get(id) {
                Some(row) => out.experiences.push(project(self.schema(), &row, p)),
                None => out.missing.push(id.clone()),
            }
        }
        out
    }

    /// One page of live experiences that pass the filter, in id order from `req.offset`.
    pub fn scroll(&self, req: &ScrollRequest) -> ScrollPage {
        let s = self.store.read();
        let order = self.id_order_for(&s);
        let mut page = ScrollPage {
            experiences: Vec::with_capacity(req.limit.min(1024)),
            next_offset: None,
        };
        let Some(ids) = order.ids.as_ref() else {
            return page;
        };
        let start = match &req.offset {
            Some(o) => Bound::Included(o.as_str()),
            None => Bound::Unbounded,
        };
        let limit = req.limit.max(1);
        for id in ids.range::<str, _>((start, Bound::Unbounded)) {
            let Some(loc) = s.loc(id) else { continue };
            let Some(row) = s.row(loc) else { continue };
            if !req.filter.matches(&row) {
                continue;
            }
            if page.experiences.len() == limit {
                page.next_offset = Some(id.clone());
                break;
            }
            page.experiences
                .push(project(self.schema(), &row, req.projection));
        }
        page
    }

    /// How many live experiences pass the filter (exact).
    pub fn count_matching(&self, filter: &Filter) -> usize {
        let s = self.store.read();
        if filter.is_empty() {
            return s.len();
        }
        s.live().filter(|(_, row)| filter.matches(row)).count()
    }

    /// Durably delete the selected experiences, chosen and deleted with no write in between;
    /// returns how many were deleted (ids that are not there count for nothing).
    pub fn delete_selected(&self, sel: &DeleteSelector) -> Result<usize, CollectionError> {
        let deleted = self.store.delete_where(|s| match sel {
            DeleteSelector::Ids(ids) => ids.clone(),
            DeleteSelector::Filter(f) => s
                .live()
                .filter(|(_, row)| f.matches(row))
                .map(|(_, row)| row.id().to_string())
                .collect(),
        })?;
        Ok(deleted.len())
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use safeauto_storage::experience::{predicate_bits, validate, ExperienceDraft};
    use safeauto_storage::ValidBatch;
    use serde_json::json;

    use super::*;
    use crate::Service;

    fn schema() -> Schema {
        Schema::builtin("bddx").unwrap()
    }

    fn valid(rows: Vec<Experience>) -> ValidBatch {
        ValidBatch::check(&schema(), rows).unwrap()
    }

    fn exp(id: &str, speed: f32, preds: &[&str], video: &str) -> Experience {
        let draft = ExperienceDraft {
            id: Some(id.into()),
            vectors: vec![(
                "control".into(),
                Some((0..28).map(|j| speed + j as f32 * 0.1).collect()),
            )],
            predicates: Some(preds.iter().map(|p| p.to_string()).collect()),
            text: Some(format!("text of {id}")),
            payload: json!({"video_id": video, "speed": speed})
                .as_object()
                .cloned(),
            ..Default::default()
        };
        validate(draft, "", &schema()).unwrap()
    }

    const ALL: Projection = Projection {
        payload: true,
        vectors: true,
    };

    fn page(c: &Collection, filter: &Filter, limit: usize, offset: Option<String>) -> ScrollPage {
        c.scroll(&ScrollRequest {
            filter: filter.clone(),
            limit,
            offset,
            projection: ALL,
        })
    }

    fn ids(p: &ScrollPage) -> Vec<&str> {
        p.experiences.iter().map(|e| e.id.as_str()).collect()
    }

    fn red() -> Filter {
        Filter {
            must_have: Some(predicate_bits(&["SolidRedLight".to_string()], "", &schema()).unwrap()),
            ..Filter::default()
        }
    }

    #[test]
    fn get_many_keeps_the_order_asked_and_lists_missing_ids() {
        let dir = tempfile::tempdir().unwrap();
        let svc = Service::open(dir.path()).unwrap();
        let c = svc.create("bx", schema()).unwrap();
        c.upsert(valid(vec![
            exp("a", 1.0, &[], "v1"),
            exp("b", 2.0, &["HCSStop"], "v2"),
        ]))
        .unwrap();
        c.compact().unwrap();
        c.upsert(valid(vec![exp("c", 3.0, &[], "v3")])).unwrap();
        let asked: Vec<String> = ["c", "zz", "a", "b"].map(String::from).to_vec();
        let r = c.get_many(&asked, ALL);
        let got: Vec<&str> = r.experiences.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(got, ["c", "a", "b"], "a segment row and a tail row alike");
        assert_eq!(r.missing, ["zz"]);
        assert_eq!(r.experiences[2], exp("b", 2.0, &["HCSStop"], "v2"));
        let bare = c.get_many(
            &asked,
            Projection {
                payload: false,
                vectors: false,
            },
        );
        let b = &bare.experiences[2];
        assert!(b.vectors.is_empty() && b.payload.is_empty() && b.text.is_none());
        assert_eq!(b.predicates, exp("b", 2.0, &["HCSStop"], "v2").predicates);
    }

    #[test]
    fn scroll_pages_in_id_order_with_a_filter_and_counts_match() {
        let dir = tempfile::tempdir().unwrap();
        let svc = Service::open(dir.path()).unwrap();
        let c = svc.create("bx", schema()).unwrap();
        let batch: Vec<Experience> = (0..25)
            .map(|i| {
                let preds: &[&str] = if i % 3 == 0 { &["SolidRedLight"] } else { &[] };
                exp(&format!("e{i:02}"), i as f32, preds, &format!("v{}", i % 5))
            })
            .collect();
        c.upsert(valid(batch)).unwrap();
        let mut seen = Vec::new();
        let mut offset = None;
        loop {
            let p = page(&c, &red(), 4, offset);
            assert!(p.experiences.len() <= 4);
            seen.extend(ids(&p).iter().map(|s| s.to_string()));
            offset = p.next_offset;
            if offset.is_none() {
                break;
            }
        }
        let want: Vec<String> = (0..25)
            .filter(|i| i % 3 == 0)
            .map(|i| format!("e{i:02}"))
            .collect();
        assert_eq!(seen, want);
        assert_eq!(c.count_matching(&red()), want.len());
        assert_eq!(c.count_matching(&Filter::default()), 25);
        let not_v1 = Filter {
            exclude_payload: vec![("video_id".into(), json!("v1"))],
            exclude_ids: vec!["e00".into()],
            ..Filter::default()
        };
        assert_eq!(c.count_matching(&not_v1), 25 - 5 - 1);
        // An offset need not exist: the page starts at the next id after it.
        assert_eq!(
            ids(&page(&c, &Filter::default(), 2, Some("e10x".into()))),
            ["e11", "e12"]
        );
        let last = page(&c, &Filter::default(), 100, Some("e24".into()));
        assert_eq!((ids(&last), last.next_offset.clone()), (vec!["e24"], None));
    }

    /// Between every two pages: upserts of ids already returned and not yet returned, deletes,
    /// new ids on both sides of the cursor, a compaction every other page. Every id live for the
    /// whole scroll comes exactly once, and no id twice.
    #[test]
    fn scroll_is_stable_under_writes_and_compaction() {
        let dir = tempfile::tempdir().unwrap();
        let svc = Service::open(dir.path()).unwrap();
        let c = svc.create("bx", schema()).unwrap();
        let id = |i: usize| format!("s{:04}", i * 10);
        c.upsert(valid(
            (0..200).map(|i| exp(&id(i), 1.0, &[], "v")).collect(),
        ))
        .unwrap();
        c.compact().unwrap();
        // Ids 150.. are deleted along the way; the rest stay live throughout.
        let stable: BTreeSet<String> = (0..150).map(id).collect();
        let mut seen: Vec<String> = Vec::new();
        let mut offset = None;
        let mut round = 0usize;
        loop {
            let p = page(&c, &Filter::default(), 7, offset);
            seen.extend(ids(&p).iter().map(|s| s.to_string()));
            offset = p.next_offset;
            if offset.is_none() {
                break;
            }
            round += 1;
            let back = (round * 7) % 150;
            let ahead = (round * 13 + 60) % 150;
            let mut rows = vec![exp(&id(back), 2.0, &[], "w")];
            // The same row twice in a batch is refused; once writes the same.
            if ahead != back {
                rows.push(exp(&id(ahead), 2.0, &[], "w"));
            }
            rows.push(exp(&format!("s{:04}x", round * 37 % 2000), 3.0, &[], "new"));
            c.upsert(valid(rows)).unwrap();
            c.delete(&id(150 + round % 50)).unwrap();
            if round.is_multiple_of(2) {
                c.compact().unwrap();
            }
        }
        let mut unique = BTreeSet::new();
        for s in &seen {
            assert!(unique.insert(s.clone()), "{s} came twice");
        }
        let missed: Vec<&String> = stable.difference(&unique).collect();
        assert!(missed.is_empty(), "skipped: {missed:?}");
        assert!(round > 20, "the scroll spanned {round} rounds of writes");
    }

    #[test]
    fn delete_by_ids_and_by_filter_counts_what_it_removed() {
        let dir = tempfile::tempdir().unwrap();
        let svc = Service::open(dir.path()).unwrap();
        let c = svc.create("bx", schema()).unwrap();
        c.upsert(valid(vec![
            exp("a", 1.0, &["SolidRedLight"], "v1"),
            exp("b", 1.0, &[], "v1"),
            exp("c", 1.0, &["SolidRedLight"], "v2"),
            exp("d", 1.0, &[], "v2"),
        ]))
        .unwrap();
        c.compact().unwrap();
        let n = c
            .delete_selected(&DeleteSelector::Ids(vec![
                "b".into(),
                "nope".into(),
                "b".into(),
            ]))
            .unwrap();
        assert_eq!(n, 1, "a missing id and a repeated one count once at most");
        assert_eq!(
            c.delete_selected(&DeleteSelector::Filter(red())).unwrap(),
            2
        );
        let left: Vec<String> = c
            .scroll(&ScrollRequest {
                filter: Filter::default(),
                limit: 10,
                offset: None,
                projection: ALL,
            })
            .experiences
            .into_iter()
            .map(|e| e.id)
            .collect();
        assert_eq!(left, ["d"]);
        assert_eq!(
            c.delete_selected(&DeleteSelector::Filter(red())).unwrap(),
            0
        );
        drop(c);
        drop(svc);
        // Durable: the deletes are in the log a reopen replays.
        let svc = Service::open(dir.path()).unwrap();
        assert_eq!(
            svc.collection("bx")
                .unwrap()
                .count_matching(&Filter::default()),
            1
        );
    }
}
