//! The search engine without HTTP: filters, the unindexed tail merged with an index
//! generation, tombstones, and switching the embedder.

use std::sync::atomic::AtomicBool;

use safeauto_collection::{Answered, Filter, Query, Service, TrainRequest};
use safeauto_storage::experience::{validate, ExperienceDraft};
use safeauto_storage::{Experience, Schema, ValidBatch};
use serde_json::json;

fn schema() -> Schema {
    Schema::builtin("bddx").unwrap()
}

fn valid(rows: Vec<Experience>) -> ValidBatch {
    ValidBatch::check(&schema(), rows).unwrap()
}

/// A bddx experience whose control history wiggles around `speed` (close speeds, close
/// histories), with predicates and a source video.
fn exp(id: &str, speed: f32, preds: &[&str], video: &str) -> Experience {
    let draft = ExperienceDraft {
        id: Some(id.into()),
        vectors: vec![(
            "control".into(),
            Some(
                (0..28)
                    .map(|j| speed + (speed * 0.9 + j as f32 * 0.7).sin())
                    .collect(),
            ),
        )],
        predicates: Some(preds.iter().map(|p| p.to_string()).collect()),
        text: Some(format!("text of {id} at speed {speed}")),
        payload: json!({"video_id": video}).as_object().cloned(),
        ..Default::default()
    };
    validate(draft, "", &schema()).unwrap()
}

fn ids(r: &safeauto_collection::QueryResult) -> Vec<&str> {
    r.hits.iter().map(|h| h.id.as_str()).collect()
}

fn query_like(e: &Experience, k: usize) -> Query {
    Query::like(e, &schema(), k)
}

#[test]
fn filters_apply_to_the_scan() {
    let dir = tempfile::tempdir().unwrap();
    let svc = Service::open(dir.path()).unwrap();
    let c = svc.create("bx", schema()).unwrap();
    c.upsert(valid(vec![
        exp("a", 1.0, &["SolidRedLight", "HCSStop"], "v1"),
        exp("b", 1.1, &["HCSStop"], "v1"),
        exp("c", 9.0, &["HCSKeep"], "v2"),
        exp("d", 1.05, &["SolidRedLight", "HCSStop"], "v3"),
    ]))
    .unwrap();
    let probe = exp("q", 1.0, &["SolidRedLight", "HCSStop"], "none");
    let all = c.query(&query_like(&probe, 4)).unwrap();
    assert_eq!(all.answered, Answered::Scan);
    assert_eq!(all.hits.len(), 4);
    assert!(all.hits.windows(2).all(|w| w[0].score >= w[1].score));

    let q = |filter: Filter| Query {
        filter,
        ..query_like(&probe, 4)
    };
    let r = c
        .query(&q(Filter {
            exclude_ids: vec!["a".into()],
            ..Filter::default()
        }))
        .unwrap();
    assert!(!ids(&r).contains(&"a") && r.hits.len() == 3);
    let r = c
        .query(&q(Filter {
            exclude_payload: vec![("video_id".into(), json!("v1"))],
            ..Filter::default()
        }))
        .unwrap();
    let mut got = ids(&r);
    got.sort();
    assert_eq!(got, ["c", "d"]);
    let keep =
        safeauto_storage::experience::predicate_bits(&["HCSKeep".into()], "", &schema()).unwrap();
    let r = c
        .query(&q(Filter {
            must_have: Some(keep),
            ..Filter::default()
        }))
        .unwrap();
    assert_eq!(ids(&r), ["c"]);
}

#[test]
fn the_unindexed_tail_merges_with_the_generation_and_deletes_are_tombstones() {
    let dir = tempfile::tempdir().unwrap();
    let svc = Service::open(dir.path()).unwrap();
    let c = svc.create("bx", schema()).unwrap();
    let rows: Vec<Experience> = (0..300)
        .map(|i| exp(&format!("e{i}"), i as f32 * 0.05, &["HCSKeep"], "v"))
        .collect();
    c.upsert(valid(rows.clone())).unwrap();
    let summary = c
        .build_index(&safeauto_index::IndexParams::default(), &mut |_| {})
        .unwrap();
    assert_eq!(summary.rows, 300);
    // A row written after the build is found at once, by the scan of the tail.
    let fresh = exp("fresh", 100.0, &["HCSStop"], "w");
    c.upsert(valid(vec![fresh.clone()])).unwrap();
    let r = c.query(&query_like(&fresh, 3)).unwrap();
    assert_eq!(r.answered, Answered::Index);
    assert_eq!(r.generation, Some(summary.generation));
    assert_eq!(r.hits[0].id, "fresh");
    assert_eq!(r.scanned, 1, "only the tail is scanned");
    // An indexed row that is deleted or overwritten never comes back from the graph.
    c.delete("e42").unwrap();
    c.upsert(valid(vec![exp("e43", 500.0, &["HCSStop"], "w")]))
        .unwrap();
    let r = c.query(&query_like(&rows[42], 5)).unwrap();
    assert!(!ids(&r).contains(&"e42"));
    assert!(!ids(&r).contains(&"e43"));
    assert_eq!(c.info().unwrap().index.unwrap().tombstones, 2);
    // Exact answers over the generation agree with the graph on this easy query.
    let exact = c
        .query(&Query {
            exact: true,
            ..query_like(&rows[42], 5)
        })
        .unwrap();
    assert_eq!(exact.answered, Answered::IndexExact);
    assert_eq!(ids(&exact), ids(&r));
}

#[test]
fn switching_the_embedder_sets_the_generation_aside_until_the_next_build() {
    let dir = tempfile::tempdir().unwrap();
    let svc = Service::open(dir.path()).unwrap();
    let c = svc.create("bx", schema()).unwrap();
    let rows: Vec<Experience> = (0..200)
        .map(|i| {
            let preds: &[&str] = if i % 2 == 0 {
                &["HCSKeep"]
            } else {
                &["HCSStop"]
            };
            exp(&format!("e{i}"), (i % 20) as f32, preds, "v")
        })
        .collect();
    c.upsert(valid(rows.clone())).unwrap();
    c.build_index(&safeauto_index::IndexParams::default(), &mut |_| {})
        .unwrap();
    let req = TrainRequest {
        epochs: 2,
        batch: 64,
        activate: false,
        ..TrainRequest::default()
    };
    let out = c.train(&req, &mut |_| {}, &AtomicBool::new(false)).unwrap();
    assert!(!out.activated);
    assert_eq!(c.embedder().unwrap().unwrap().name(), "baseline");

    let name = c.use_embedder(&out.model).unwrap();
    assert_eq!(name, format!("projector:{}", out.model));
    assert!(
        c.generation().is_none(),
        "a baseline generation cannot answer projector queries"
    );
    let r = c.query(&query_like(&rows[3], 5)).unwrap();
    assert_eq!(r.answered, Answered::Scan);
    assert_eq!(r.embedder, name);
    assert_eq!(r.hits.len(), 5);

    c.use_embedder("baseline").unwrap();
    assert_eq!(
        c.query(&query_like(&rows[3], 5)).unwrap().embedder,
        "baseline"
    );
    // The choice is on disk: a reopened database uses the same embedder.
    c.use_embedder(&out.model).unwrap();
    drop(c);
    drop(svc);
    let svc = Service::open(dir.path()).unwrap();
    assert_eq!(
        svc.collection("bx")
            .unwrap()
            .embedder()
            .unwrap()
            .unwrap()
            .name(),
        name
    );
}
