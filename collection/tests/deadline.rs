//! A batch query stops at its deadline instead of running on for a caller that gave up.

use std::time::{Duration, Instant};

use safeauto_collection::{Query, SearchError, Service};
use safeauto_storage::experience::parse_experience;
use safeauto_storage::{Experience, Schema, ValidBatch};
use serde_json::json;

fn valid(rows: Vec<Experience>) -> ValidBatch {
    ValidBatch::check(&Schema::builtin("bddx").unwrap(), rows).unwrap()
}

fn exp(id: &str, speed: f64, schema: &Schema) -> Experience {
    let control: Vec<f64> = (0..28).map(|i| speed + (i as f64 * 0.3).sin()).collect();
    parse_experience(
        &json!({"id": id, "control": control, "predicates": ["HCSStop"]}),
        "",
        schema,
    )
    .unwrap()
}

#[test]
fn a_batch_past_its_deadline_stops_between_queries() {
    let dir = tempfile::tempdir().unwrap();
    let schema = Schema::builtin("bddx").unwrap();
    let svc = Service::open(dir.path()).unwrap();
    let c = svc.create("bx", schema.clone()).unwrap();
    c.upsert(valid(
        (0..50)
            .map(|i| exp(&format!("r{i}"), i as f64, &schema))
            .collect(),
    ))
    .unwrap();
    let q = Query::like(&exp("q", 3.0, &schema), &schema, 3);
    let qs = vec![q; 20];
    match c.query_batch_until(&qs, Some(Instant::now())) {
        Err(SearchError::DeadlineExceeded { done, total }) => {
            assert_eq!((done, total), (0, 20));
        }
        other => panic!("expected the deadline, got {:?}", other.map(|r| r.len())),
    }
    // A deadline far off answers every query, like no deadline.
    let far = Instant::now() + Duration::from_secs(3600);
    let r = c.query_batch_until(&qs, Some(far)).unwrap();
    assert_eq!(r.len(), 20);
    assert_eq!(r[0].hits.len(), 3);
}
