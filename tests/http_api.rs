//! End-to-end tests of the REST API against a server on a loopback port.

mod common;

use common::*;
use serde_json::{json, Value};

async fn with_collection() -> (tempfile::TempDir, TestServer) {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    (dir, s)
}

async fn count(s: &TestServer) -> u64 {
    get(&s.url("/v1/collections/bx")).await.1["experiences"]
        .as_u64()
        .unwrap()
}

#[tokio::test]
async fn ingest_get_delete_and_query() {
    let (_d, s) = with_collection().await;
    let batch = json!({"experiences": [
        exp("a", 1.0, &["SolidRedLight", "HCSStop"], "v1"),
        exp("b", 1.1, &["HCSStop"], "v1"),
        exp("c", 9.0, &["HCSKeep"], "v2"),
        exp("d", 1.05, &["SolidRedLight", "HCSStop"], "v3"),
    ]});
    let r = post(&s.url("/v1/collections/bx/experiences"), &batch).await;
    assert_eq!(r, (200, json!({"accepted": 4})));
    let (st, e) = get(&s.url("/v1/collections/bx/experiences/a")).await;
    assert_eq!(st, 200);
    assert_eq!(e["predicates"], json!(["SolidRedLight", "HCSStop"]));
    assert_eq!(e["payload"]["video_id"], "v1");
    assert_eq!(e["control"].as_array().unwrap().len(), 28);

    let q = |extra: Value| {
        let mut body = json!({"control": exp("q", 1.0, &[], "")["control"], "predicates": ["SolidRedLight", "HCSStop"], "k": 2});
        body.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        body
    };
    let (st, r) = post(&s.url("/v1/collections/bx/query"), &q(json!({}))).await;
    assert_eq!(st, 200, "{r}");
    let mut ids: Vec<&str> = r["hits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| h["id"].as_str().unwrap())
        .collect();
    ids.sort();
    assert_eq!(
        ids,
        ["a", "d"],
        "the two experiences with the query's predicates and slow control"
    );
    assert!(r["hits"][0]["score"].as_f64().unwrap() >= r["hits"][1]["score"].as_f64().unwrap());
    assert!(r["took_ms"].as_f64().is_some());
    assert!(r["hits"][0]["payload"]["action"]
        .as_str()
        .unwrap()
        .starts_with("action "));

    // Filters: excluded ids, a payload field (the source video), required predicates.
    let (_, r) = post(
        &s.url("/v1/collections/bx/query"),
        &q(json!({"filter": {"exclude_ids": ["a"]}})),
    )
    .await;
    assert_eq!(r["hits"][0]["id"], "d");
    assert!(r["hits"].as_array().unwrap().iter().all(|h| h["id"] != "a"));
    let (_, r) = post(
        &s.url("/v1/collections/bx/query"),
        &q(json!({"k": 4, "filter": {"exclude_payload": {"video_id": "v1"}}})),
    )
    .await;
    let ids: Vec<&str> = r["hits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| h["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids.len(), 2);
    assert!(!ids.contains(&"a") && !ids.contains(&"b"));
    let (_, r) = post(
        &s.url("/v1/collections/bx/query"),
        &q(json!({"k": 4, "filter": {"must_have": ["HCSKeep"]}})),
    )
    .await;
    assert_eq!(r["hits"].as_array().unwrap().len(), 1);
    assert_eq!(r["hits"][0]["id"], "c");

    // Upsert is idempotent by id: same id, new content, same count.
    let r = post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": [exp("c", 1.0, &["SolidRedLight", "HCSStop"], "v2")]}),
    )
    .await;
    assert_eq!(r.0, 200);
    assert_eq!(count(&s).await, 4);
    let (_, r) = post(
        &s.url("/v1/collections/bx/query"),
        &q(json!({"k": 4, "filter": {"must_have": ["HCSKeep"]}})),
    )
    .await;
    assert_eq!(r["hits"].as_array().unwrap().len(), 0);

    let r = delete(&s.url("/v1/collections/bx/experiences/a")).await;
    assert_eq!(r, (200, json!({"deleted": "a"})));
    assert_error(
        &get(&s.url("/v1/collections/bx/experiences/a")).await,
        404,
        "experience_not_found",
        Some("id"),
    );
    assert_error(
        &delete(&s.url("/v1/collections/bx/experiences/a")).await,
        404,
        "experience_not_found",
        Some("id"),
    );
    let (_, r) = post(&s.url("/v1/collections/bx/query"), &q(json!({"k": 10}))).await;
    assert!(r["hits"].as_array().unwrap().iter().all(|h| h["id"] != "a"));
    assert_eq!(count(&s).await, 3);
    s.stop().await;
}

#[tokio::test]
async fn ndjson_ingest() {
    let (_d, s) = with_collection().await;
    let body = [exp("n1", 1.0, &[], "v"), exp("n2", 2.0, &[], "v")]
        .iter()
        .map(|e| e.to_string())
        .collect::<Vec<_>>()
        .join("\n");
    let r = post_raw(
        &s.url("/v1/collections/bx/experiences"),
        body.into_bytes(),
        "application/x-ndjson",
    )
    .await;
    assert_eq!(r, (200, json!({"accepted": 2})));
    assert_eq!(count(&s).await, 2);
    let r = post_raw(
        &s.url("/v1/collections/bx/experiences"),
        b"{\"id\": \"x\"\nnot json".to_vec(),
        "application/x-ndjson",
    )
    .await;
    assert_error(&r, 400, "malformed_json", Some("experiences[0]"));
    assert_eq!(count(&s).await, 2);
    s.stop().await;
}

#[tokio::test]
async fn a_rejected_batch_changes_nothing() {
    let (_d, s) = with_collection().await;
    post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": [exp("keep", 1.0, &[], "v")]}),
    )
    .await;
    let mut bad = exp("bad", 1.0, &[], "v");
    bad["control"] = json!([1.0, 2.0]);
    let batch =
        json!({"experiences": [exp("new1", 1.0, &[], "v"), exp("keep", 50.0, &[], "v"), bad]});
    let r = post(&s.url("/v1/collections/bx/experiences"), &batch).await;
    assert_error(
        &r,
        400,
        "dimension_mismatch",
        Some("experiences[2].control"),
    );
    assert_eq!(r.1["error"]["index"], 2);
    assert_eq!(count(&s).await, 1);
    assert_eq!(
        get(&s.url("/v1/collections/bx/experiences/new1")).await.0,
        404
    );
    let (_, keep) = get(&s.url("/v1/collections/bx/experiences/keep")).await;
    assert_eq!(
        keep["control"][0], 1.0,
        "the valid overwrite in the rejected batch must not apply"
    );
    s.stop().await;
}

#[tokio::test]
async fn every_bad_input_is_a_specific_4xx() {
    let (_d, s) = with_collection().await;
    let ing = s.url("/v1/collections/bx/experiences");
    let one = |e: Value| json!({"experiences": [e]});
    let mut e = exp("x", 1.0, &[], "v");
    e["video"] = json!(vec![0.5; 1000]);
    assert_error(
        &post(&ing, &one(e)).await,
        400,
        "dimension_mismatch",
        Some("experiences[0].video"),
    );
    let mut e = exp("x", 1.0, &[], "v");
    e["control"][3] = json!(1e39);
    assert_error(
        &post(&ing, &one(e)).await,
        400,
        "non_finite",
        Some("experiences[0].control[3]"),
    );
    let mut e = exp("x", 1.0, &[], "v");
    e["control"][3] = json!("NaN");
    assert_error(
        &post(&ing, &one(e)).await,
        400,
        "invalid_type",
        Some("experiences[0].control[3]"),
    );
    assert_error(
        &post_raw(
            &ing,
            br#"{"experiences": [{"id": "x", "control": [NaN]}]}"#.to_vec(),
            "application/json",
        )
        .await,
        400,
        "malformed_json",
        Some("$"),
    );
    assert_error(
        &post(&ing, &one(exp("x", 1.0, &["GreenArrow"], "v"))).await,
        400,
        "unknown_predicate",
        Some("experiences[0].predicates[0]"),
    );
    let mut e = exp("x", 1.0, &[], "v");
    e.as_object_mut().unwrap().remove("control");
    assert_error(
        &post(&ing, &one(e)).await,
        400,
        "missing_field",
        Some("experiences[0].control"),
    );
    let mut e = exp("x", 1.0, &[], "v");
    e.as_object_mut().unwrap().remove("id");
    assert_error(
        &post(&ing, &one(e)).await,
        400,
        "missing_field",
        Some("experiences[0].id"),
    );
    assert_error(
        &post(&ing, &json!({"items": []})).await,
        400,
        "unknown_field",
        Some("items"),
    );
    assert_error(
        &post(&ing, &json!({})).await,
        400,
        "missing_field",
        Some("experiences"),
    );
    assert_error(
        &post_raw(&ing, b"id=1".to_vec(), "text/plain").await,
        415,
        "unsupported_media_type",
        None,
    );
    assert_error(
        &post(
            &s.url("/v1/collections/nope/experiences"),
            &one(exp("x", 1.0, &[], "v")),
        )
        .await,
        404,
        "collection_not_found",
        Some("collection"),
    );
    assert_error(
        &get(&s.url("/v1/collections/nope")).await,
        404,
        "collection_not_found",
        Some("collection"),
    );
    // Collections.
    let cc = s.url("/v1/collections");
    assert_error(
        &post(&cc, &json!({"name": "bx", "schema": "bddx"})).await,
        409,
        "collection_exists",
        Some("name"),
    );
    assert_error(
        &post(&cc, &json!({"name": "b x", "schema": "bddx"})).await,
        400,
        "invalid_name",
        Some("name"),
    );
    assert_error(
        &post(&cc, &json!({"name": "y", "schema": "kitti"})).await,
        400,
        "unknown_schema",
        Some("schema"),
    );
    assert_error(
        &post(
            &cc,
            &json!({"name": "y", "schema": {"name": "y", "modalities": {"control": {"dim": 0}}}}),
        )
        .await,
        400,
        "invalid_schema",
        Some("schema.modalities.control.dim"),
    );
    assert_error(
        &post(&cc, &json!({"name": "y"})).await,
        400,
        "missing_field",
        Some("schema"),
    );
    // Queries.
    let qu = s.url("/v1/collections/bx/query");
    assert_error(&post(&qu, &json!({"k": 3})).await, 400, "empty_query", None);
    assert_error(
        &post(&qu, &json!({"control": [1.0], "k": 3})).await,
        400,
        "dimension_mismatch",
        Some("control"),
    );
    assert_error(
        &post(&qu, &json!({"predicates": ["HCSStop"], "k": 0})).await,
        400,
        "invalid_value",
        Some("k"),
    );
    assert_error(
        &post(&qu, &json!({"predicates": ["Nope"]})).await,
        400,
        "unknown_predicate",
        Some("predicates[0]"),
    );
    assert_error(
        &post(
            &qu,
            &json!({"predicates": ["HCSStop"], "filter": {"must_have": ["Nope"]}}),
        )
        .await,
        400,
        "unknown_predicate",
        Some("filter.must_have[0]"),
    );
    assert_error(
        &post(
            &qu,
            &json!({"predicates": ["HCSStop"], "filter": {"only": 1}}),
        )
        .await,
        400,
        "unknown_field",
        Some("filter.only"),
    );
    assert_error(
        &get(&s.url("/v2/whatever")).await,
        404,
        "route_not_found",
        None,
    );
    assert_eq!(count(&s).await, 0, "no bad input may write anything");
    s.stop().await;
}

#[tokio::test]
async fn oversized_bodies_are_413() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start_with_limit(dir.path(), 4096).await;
    post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    let batch = json!({"experiences": (0..20).map(|i| exp(&format!("e{i}"), 1.0, &[], "v")).collect::<Vec<_>>()});
    let r = post(&s.url("/v1/collections/bx/experiences"), &batch).await;
    assert_error(&r, 413, "body_too_large", None);
    assert_eq!(get(&s.url("/v1/collections/bx")).await.1["experiences"], 0);
    // Routes that ignore their body still bound it, and do nothing past the bound.
    let small = json!({"experiences": [exp("a", 1.0, &[], "v")]});
    assert_eq!(
        post(&s.url("/v1/collections/bx/experiences"), &small)
            .await
            .0,
        200
    );
    let (_, before) = get(&s.url("/v1/collections/bx")).await;
    let r = post(&s.url("/v1/collections/bx/compact"), &batch).await;
    assert_error(&r, 413, "body_too_large", None);
    let r = post(&s.url("/v1/collections/bx/snapshots"), &batch).await;
    assert_error(&r, 413, "body_too_large", None);
    let (_, after) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(after["segments"], before["segments"], "no compaction ran");
    assert_eq!(
        get(&s.url("/v1/collections/bx/snapshots")).await.1["snapshots"],
        json!([])
    );
    assert_eq!(
        post(&s.url("/v1/collections/bx/compact"), &json!({}))
            .await
            .0,
        200
    );
    s.stop().await;
}

#[tokio::test]
async fn restart_replays_the_log_and_serves_the_same_results() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    let ing = s.url("/v1/collections/bx/experiences");
    post(&ing, &json!({"experiences": (0..30).map(|i| exp(&format!("e{i}"), i as f64 * 0.3, &["HCSKeep"], "v")).collect::<Vec<_>>()})).await;
    post(&s.url("/v1/collections/bx/compact"), &json!({})).await;
    post(&ing, &json!({"experiences": (30..40).map(|i| exp(&format!("e{i}"), i as f64 * 0.3, &["HCSStop"], "w")).collect::<Vec<_>>()})).await;
    delete(&s.url("/v1/collections/bx/experiences/e3")).await;
    delete(&s.url("/v1/collections/bx/experiences/e35")).await;
    let q =
        json!({"control": exp("q", 2.0, &[], "")["control"], "predicates": ["HCSKeep"], "k": 5});
    let before = post(&s.url("/v1/collections/bx/query"), &q).await.1["hits"].clone();
    s.stop().await;

    let s = TestServer::start(dir.path()).await;
    assert_eq!(get(&s.url("/v1/collections/bx")).await.1["experiences"], 38);
    assert_eq!(
        get(&s.url("/v1/collections/bx/experiences/e3")).await.0,
        404
    );
    assert_eq!(
        get(&s.url("/v1/collections/bx/experiences/e36")).await.0,
        200
    );
    let after = post(&s.url("/v1/collections/bx/query"), &q).await.1["hits"].clone();
    assert_eq!(before, after);
    s.stop().await;
}

#[tokio::test]
async fn metrics_health_and_openapi() {
    let (_d, s) = with_collection().await;
    post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": [exp("a", 1.0, &[], "v")]}),
    )
    .await;
    assert_eq!(
        get(&s.url("/healthz")).await,
        (200, json!({"status": "ok"}))
    );
    let text = reqwest::get(s.url("/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        text.contains("safeauto_collection_experiences{collection=\"bx\"} 1"),
        "{text}"
    );
    assert!(text.contains("safeauto_http_requests_total{method=\"POST\",route=\"/v1/collections/{c}/experiences\",status=\"200\"} 1"), "{text}");
    assert!(text.contains("safeauto_ingested_experiences_total{collection=\"bx\"} 1"));
    let (st, doc) = get(&s.url("/openapi.json")).await;
    assert_eq!(st, 200);
    assert_eq!(doc["openapi"], "3.1.0");
    // The ingest body references the JSON Schema shipped in schemas/ (tests/openapi.rs checks
    // the router and the document agree).
    assert_eq!(
        doc["paths"]["/v1/collections/{c}/experiences"]["post"]["requestBody"]["content"]
            ["application/json"]["schema"]["$ref"],
        "#/components/schemas/IngestExperiences"
    );
    assert!(doc["components"]["schemas"]["Experience"].is_object());
    s.stop().await;
}
