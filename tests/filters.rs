//! The general query filter (`must` / `should` / `must_not` of match, match.any, range,
//! predicate, has_id and nested groups) over HTTP, compared with a brute-force evaluation written
//! here, on the scan path, on an index generation with and without payload indexes, and on the
//! unindexed tail; its bad inputs; payload indexes declared, persisted, reported and dropped.

mod common;

use std::collections::BTreeSet;

use common::*;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use safeauto_datagen::experiences::{Synth, SynthConfig};
use serde_json::{json, Value};

const PREDS: [&str; 4] = ["SolidRedLight", "StopSign", "HCSStop", "HCSRight"];
const WEATHER: [&str; 3] = ["rain", "sun", "fog"];

/// Synthetic bddx rows with a payload this test filters on.
fn rows(n: usize, seed: u64, prefix: &str) -> Vec<Value> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    Synth::new(SynthConfig {
        n,
        seed,
        video: false,
        id_prefix: prefix.into(),
    })
    .map(|r| {
        let mut v = r.to_json();
        let preds: Vec<&str> = PREDS
            .iter()
            .copied()
            .filter(|_| rng.random_bool(0.4))
            .collect();
        v["predicates"] = json!(preds);
        let mut payload = json!({
            "weather": WEATHER[rng.random_range(0..WEATHER.len())],
            "n": rng.random_range(0..50),
            "speed": rng.random_range(0.0..30.0),
            "tags": [format!("t{}", rng.random_range(0..5)), "all"],
            "next": {"lane": rng.random_range(0..3)},
        });
        // Some rows lack a field: must_not keeps them, match and range drop them.
        if rng.random_bool(0.1) {
            payload.as_object_mut().unwrap().remove("weather");
        }
        v["payload"] = payload;
        v
    })
    .collect()
}

/// The reference semantics, written independently of the service.
fn scalar_eq(want: &Value, have: &Value) -> bool {
    match have {
        Value::Array(items) => items.iter().any(|x| scalar_eq(want, x)),
        Value::Number(h) => want.as_f64().is_some() && want.as_f64() == h.as_f64(),
        _ => want == have,
    }
}

fn in_range(r: &Value, have: &Value) -> bool {
    match have {
        Value::Array(items) => items.iter().any(|x| in_range(r, x)),
        Value::Number(n) => {
            let x = n.as_f64().unwrap();
            r.get("gt").is_none_or(|b| x > b.as_f64().unwrap())
                && r.get("gte").is_none_or(|b| x >= b.as_f64().unwrap())
                && r.get("lt").is_none_or(|b| x < b.as_f64().unwrap())
                && r.get("lte").is_none_or(|b| x <= b.as_f64().unwrap())
        }
        _ => false,
    }
}

fn field<'a>(e: &'a Value, key: &str) -> Option<&'a Value> {
    let mut v = &e["payload"];
    for seg in key.strip_prefix("payload.").unwrap().split('.') {
        v = v.get(seg)?;
    }
    Some(v)
}

fn cond_holds(c: &Value, e: &Value) -> bool {
    if let Some(p) = c.get("predicate") {
        return e["predicates"].as_array().unwrap().contains(p);
    }
    if let Some(ids) = c.get("has_id") {
        return ids.as_array().unwrap().contains(&e["id"]);
    }
    if c.get("must").is_some() || c.get("should").is_some() || c.get("must_not").is_some() {
        return group_holds(c, e);
    }
    let Some(v) = field(e, c["key"].as_str().unwrap()) else {
        return false;
    };
    if let Some(m) = c.get("match") {
        if let Some(want) = m.get("value") {
            return scalar_eq(want, v);
        }
        return m["any"].as_array().unwrap().iter().any(|w| scalar_eq(w, v));
    }
    in_range(&c["range"], v)
}

fn group_holds(g: &Value, e: &Value) -> bool {
    let list = |k: &str| {
        g.get(k)
            .and_then(Value::as_array)
            .cloned()
            .unwrap_or_default()
    };
    let (must, should, must_not) = (list("must"), list("should"), list("must_not"));
    must.iter().all(|c| cond_holds(c, e))
        && (should.is_empty() || should.iter().any(|c| cond_holds(c, e)))
        && !must_not.iter().any(|c| cond_holds(c, e))
}

fn filters() -> Vec<Value> {
    general_filters(&|i| format!("f-{i}"))
}

/// Declare a payload index of a fitting type on every field the filters read.
async fn index_every_field(s: &TestServer) {
    for (f, t) in [
        ("weather", "keyword"),
        ("n", "integer"),
        ("speed", "float"),
        ("tags", "keyword"),
        ("next.lane", "integer"),
    ] {
        let (st, r) = put(
            &s.url("/v1/collections/bx/payload-index"),
            &json!({"field": f, "type": t}),
        )
        .await;
        assert_eq!(st, 200, "{r}");
        assert_eq!(r["changed"], true);
    }
}

/// Write a tail after `data`: `tail` as new rows, row `moved` again with its weather flipped (and
/// `n` set, when given), row `gone` deleted; `data` then holds what the collection should.
async fn write_tail(
    s: &TestServer,
    data: &mut Vec<Value>,
    tail: Vec<Value>,
    moved: usize,
    n: Option<i64>,
    gone: usize,
) {
    let mut row = data[moved].clone();
    let w = row["payload"]["weather"].clone();
    row["payload"]["weather"] = json!(if w == "rain" { "sun" } else { "rain" });
    if let Some(n) = n {
        row["payload"]["n"] = json!(n);
    }
    let (st, r) = post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": tail.iter().chain([&row]).collect::<Vec<_>>()}),
    )
    .await;
    assert_eq!(st, 200, "{r}");
    let (st, _) = delete(&s.url(&format!(
        "/v1/collections/bx/experiences/{}",
        data[gone]["id"].as_str().unwrap()
    )))
    .await;
    assert_eq!(st, 200);
    data[moved] = row;
    data.remove(gone);
    data.extend(tail);
}

fn hit_ids(r: &Value) -> BTreeSet<String> {
    r["hits"]
        .as_array()
        .unwrap_or_else(|| panic!("no hits in {r}"))
        .iter()
        .map(|h| h["id"].as_str().unwrap().to_string())
        .collect()
}

/// Every filter, exact and ANN, as a single query and in one batch: the hits (k above the row
/// count, so every passing row) equal the brute-force set. Returns the `unindexed_fields` of
/// the first filter's answer.
async fn check_all(s: &TestServer, data: &[Value], stage: &str) -> Vec<Value> {
    let url = s.url("/v1/collections/bx/query");
    let probe = &data[0];
    let mut batch = Vec::new();
    let mut expected = Vec::new();
    let mut unindexed = Vec::new();
    for (i, f) in filters().into_iter().enumerate() {
        let want: BTreeSet<String> = data
            .iter()
            .filter(|e| {
                group_holds(&f, e)
                    && f.get("must_have").is_none_or(|m| {
                        m.as_array()
                            .unwrap()
                            .iter()
                            .all(|p| e["predicates"].as_array().unwrap().contains(p))
                    })
            })
            .map(|e| e["id"].as_str().unwrap().to_string())
            .collect();
        assert!(!want.is_empty(), "{stage}: filter {i} keeps nothing");
        assert!(want.len() < data.len(), "{stage}: filter {i} keeps all");
        for exact in [true, false] {
            let q = json!({"control": probe["control"], "k": 1000, "exact": exact, "filter": f});
            let (st, r) = post(&url, &q).await;
            assert_eq!(st, 200, "{stage}: {r}");
            assert_eq!(hit_ids(&r), want, "{stage}: filter {i} exact={exact}: {f}");
            if i == 0 && exact {
                unindexed = r["filter"]["unindexed_fields"].as_array().unwrap().clone();
            }
            batch.push(q);
            expected.push(want.clone());
        }
    }
    let (st, r) = post(
        &s.url("/v1/collections/bx/query/batch"),
        &json!({ "queries": batch }),
    )
    .await;
    assert_eq!(st, 200, "{stage}: {r}");
    for (i, (res, want)) in r["results"]
        .as_array()
        .unwrap()
        .iter()
        .zip(&expected)
        .enumerate()
    {
        assert_eq!(&hit_ids(res), want, "{stage}: batch query {i}");
    }
    unindexed
}

#[tokio::test]
async fn every_condition_kind_matches_brute_force_on_every_path() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let mut data = rows(400, 5, "f");
    bx_with(&s, &data).await;

    // No index generation: everything is scanned, so every field is unindexed.
    let u = check_all(&s, &data, "scan").await;
    assert_eq!(u, vec![json!("payload.weather")]);

    let (st, job) = post(&s.url("/v1/collections/bx/index"), &json!({})).await;
    assert_eq!(st, 202, "{job}");
    assert_eq!(
        wait_job_at(&s.url(&format!("/v1/jobs/{}", job["id"]))).await["state"],
        "succeeded"
    );
    let u = check_all(&s, &data, "generation, no payload index").await;
    assert_eq!(u, vec![json!("payload.weather")]);

    index_every_field(&s).await;
    let u = check_all(&s, &data, "generation with payload indexes").await;
    assert!(u.is_empty(), "{u:?}");

    // A tail written after the generation (new rows, an overwrite that changes a filtered
    // field, a delete) is evaluated row by row and merged.
    write_tail(&s, &mut data, rows(60, 6, "g"), 1, None, 2).await;
    check_all(&s, &data, "generation + tail").await;

    // The old filter fields keep working next to the new ones.
    let (st, r) = post(
        &s.url("/v1/collections/bx/query"),
        &json!({"control": data[0]["control"], "k": 1000, "filter": {
            "exclude_ids": [data[0]["id"]],
            "exclude_payload": {"weather": "rain"},
            "must": [{"key": "payload.n", "range": {"lt": 25}}]
        }}),
    )
    .await;
    assert_eq!(st, 200, "{r}");
    let want: BTreeSet<String> = data[1..]
        .iter()
        .filter(|e| e["payload"]["weather"] != "rain" && e["payload"]["n"].as_i64().unwrap() < 25)
        .map(|e| e["id"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(hit_ids(&r), want);
    // A query without the general filter carries no filter report.
    let (_, r) = post(
        &s.url("/v1/collections/bx/query"),
        &json!({"control": data[0]["control"], "k": 3}),
    )
    .await;
    assert!(r.get("filter").is_none(), "{r}");
    s.stop().await;
}

/// Payload indexes over the rows no index generation covers: a segment written by compaction
/// and the memory tail after it (new rows, an overwrite that moves a filtered field, a delete).
/// The scan answers exactly as brute force and reads no payloads for the indexed fields.
#[tokio::test]
async fn payload_indexes_answer_the_scan_over_segments_and_the_memory_tail() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let mut data = rows(300, 8, "f");
    bx_with(&s, &data).await;
    index_every_field(&s).await;
    let u = check_all(&s, &data, "scan of the memory tail, payload indexes").await;
    assert!(u.is_empty(), "{u:?}");

    let (st, r) = post(&s.url("/v1/collections/bx/compact"), &json!({})).await;
    assert_eq!((st, &r["compacted"]), (200, &json!(true)), "{r}");
    let u = check_all(&s, &data, "scan of a segment, payload indexes").await;
    assert!(u.is_empty(), "{u:?}");

    write_tail(&s, &mut data, rows(80, 9, "g"), 4, Some(46), 7).await;
    let u = check_all(&s, &data, "scan of a segment and a memory tail").await;
    assert!(u.is_empty(), "{u:?}");

    // Dropping an index goes back to reading that field from payloads, with the same answers.
    let (st, _) = delete(&s.url("/v1/collections/bx/payload-index/weather")).await;
    assert_eq!(st, 200);
    let u = check_all(&s, &data, "scan after a drop").await;
    assert_eq!(u, vec![json!("payload.weather")]);
    s.stop().await;
}

#[tokio::test]
async fn bad_filters_are_400s_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let data = rows(20, 1, "b");
    bx_with(&s, &data).await;
    let ctrl = data[0]["control"].clone();
    let ok = json!({"key": "payload.n", "match": {"value": 1}});
    let many_any: Vec<i64> = (0..1025).collect();
    let many: Vec<Value> = (0..257).map(|_| ok.clone()).collect();
    let mut deep = ok.clone();
    for _ in 0..8 {
        deep = json!({ "must": [deep] });
    }
    let cases: Vec<(Value, &str, &str)> = vec![
        (
            json!({"must": [ok, ok, {"key": "payload.n", "range": {"gt": "x"}}]}),
            "invalid_type",
            "filter.must[2].range.gt",
        ),
        (
            json!({"must": [{"key": "payload.n", "range": {}}]}),
            "invalid_value",
            "filter.must[0].range",
        ),
        (
            json!({"must": [{"key": "payload.n", "range": {"gte": 3, "lt": 3}}]}),
            "invalid_value",
            "filter.must[0].range",
        ),
        (
            json!({"must": [{"key": "payload.n", "range": {"over": 3}}]}),
            "unknown_field",
            "filter.must[0].range.over",
        ),
        (
            json!({"should": [{"predicate": "NoSuchThing"}]}),
            "unknown_predicate",
            "filter.should[0].predicate",
        ),
        (
            json!({"must_not": [{"frobnicate": 1}]}),
            "unknown_field",
            "filter.must_not[0].frobnicate",
        ),
        (json!({"must": [{}]}), "invalid_value", "filter.must[0]"),
        (
            json!({"must": [{"predicate": "StopSign", "has_id": ["a"]}]}),
            "invalid_value",
            "filter.must[0]",
        ),
        (
            json!({"must": [{"key": "weather", "match": {"value": "rain"}}]}),
            "invalid_value",
            "filter.must[0].key",
        ),
        (
            json!({"must": [{"match": {"value": "rain"}}]}),
            "missing_field",
            "filter.must[0].key",
        ),
        (
            json!({"must": [{"key": "payload.w", "match": {"value": 1.5}}]}),
            "invalid_type",
            "filter.must[0].match.value",
        ),
        (
            json!({"must": [{"key": "payload.w", "match": {"value": "a", "any": ["b"]}}]}),
            "invalid_value",
            "filter.must[0].match",
        ),
        (
            json!({"must": [{"key": "payload.w", "match": {"any": many_any}}]}),
            "too_many",
            "filter.must[0].match.any",
        ),
        (json!({ "must": many }), "too_many", "filter.must[256]"),
        (
            json!({"must": [deep]}),
            "too_deep",
            "filter.must[0].must[0].must[0].must[0].must[0].must[0].must[0].must[0]",
        ),
        (
            json!({"must": {"key": "payload.n"}}),
            "invalid_type",
            "filter.must",
        ),
        (
            json!({"must": [{"predicate": "StopSign", "key": "payload.n"}]}),
            "invalid_value",
            "filter.must[0].key",
        ),
    ];
    for (f, code, field) in cases {
        let r = post(
            &s.url("/v1/collections/bx/query"),
            &json!({"control": ctrl, "filter": f}),
        )
        .await;
        assert_error(&r, 400, code, Some(field));
    }
    let r = post(
        &s.url("/v1/collections/bx/query/batch"),
        &json!({"queries": [
            {"control": ctrl},
            {"control": ctrl, "filter": {"must": [{"key": "payload.n", "range": {"lt": []}}]}}
        ]}),
    )
    .await;
    assert_error(
        &r,
        400,
        "invalid_type",
        Some("queries[1].filter.must[0].range.lt"),
    );
    s.stop().await;
}

#[tokio::test]
async fn payload_indexes_persist_across_reopen_and_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let data = rows(200, 2, "p");
    bx_with(&s, &data).await;
    let url = s.url("/v1/collections/bx/payload-index");
    // Bad bodies change nothing.
    for (body, code, field) in [
        (
            json!({"field": "n", "type": "text"}),
            "invalid_value",
            "type",
        ),
        (
            json!({"field": "", "type": "keyword"}),
            "invalid_value",
            "field",
        ),
        (
            json!({"field": "a..b", "type": "keyword"}),
            "invalid_value",
            "field",
        ),
        (json!({"type": "keyword"}), "missing_field", "field"),
        (
            json!({"field": "n", "type": "integer", "x": 1}),
            "unknown_field",
            "x",
        ),
    ] {
        assert_error(&put(&url, &body).await, 400, code, Some(field));
    }
    assert!(!dir.path().join("bx/payload_indexes.json").exists());
    let (st, r) = put(
        &s.url("/v1/collections/nope/payload-index"),
        &json!({"field": "n", "type": "integer"}),
    )
    .await;
    assert_eq!(st, 404, "{r}");

    let (st, r) = put(
        &url,
        &json!({"field": "payload.weather", "type": "keyword"}),
    )
    .await;
    assert_eq!(
        (st, &r["field"], &r["changed"]),
        (200, &json!("weather"), &json!(true)),
        "{r}"
    );
    let (_, r) = put(&url, &json!({"field": "weather", "type": "keyword"})).await;
    assert_eq!(
        r["changed"], false,
        "the same declaration twice changes nothing"
    );
    put(&url, &json!({"field": "n", "type": "integer"})).await;
    let (st, info) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(st, 200);
    // No generation yet: declared, nothing built.
    assert_eq!(
        info["payload_indexes"],
        json!([
            {"field": "weather", "type": "keyword", "generation_entries": null},
            {"field": "n", "type": "integer", "generation_entries": null}
        ])
    );
    let (_, job) = post(&s.url("/v1/collections/bx/index"), &json!({})).await;
    assert_eq!(
        wait_job_at(&s.url(&format!("/v1/jobs/{}", job["id"]))).await["state"],
        "succeeded"
    );
    let with_weather = data
        .iter()
        .filter(|e| e["payload"].get("weather").is_some())
        .count();
    let (_, info) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(
        info["payload_indexes"][0]["generation_entries"],
        json!(with_weather)
    );
    assert_eq!(
        info["payload_indexes"][1]["generation_entries"],
        json!(data.len())
    );
    s.stop().await;

    // Reopened: the declarations are read back and built over the generation again.
    let s = TestServer::start(dir.path()).await;
    let url = s.url("/v1/collections/bx/payload-index");
    let (_, info) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(info["payload_indexes"][0]["field"], "weather");
    assert_eq!(
        info["payload_indexes"][0]["generation_entries"],
        json!(with_weather)
    );
    assert_eq!(info["payload_indexes"][1]["type"], "integer");
    let (st, r) = post(
        &s.url("/v1/collections/bx/query"),
        &json!({"control": data[0]["control"], "filter": {"must": [{"key": "payload.weather", "match": {"value": "fog"}}]}}),
    )
    .await;
    assert_eq!(st, 200, "{r}");
    assert_eq!(r["filter"]["unindexed_fields"], json!([]));

    // Changing the type rebuilds it; a keyword query on a float index reads payloads again.
    let (_, r) = put(&url, &json!({"field": "weather", "type": "float"})).await;
    assert_eq!(r["changed"], true);
    let (_, r) = post(
        &s.url("/v1/collections/bx/query"),
        &json!({"control": data[0]["control"], "filter": {"must": [{"key": "payload.weather", "match": {"value": "fog"}}]}}),
    )
    .await;
    assert_eq!(r["filter"]["unindexed_fields"], json!(["payload.weather"]));

    let (st, r) = delete(&s.url("/v1/collections/bx/payload-index/weather")).await;
    assert_eq!((st, &r["changed"]), (200, &json!(true)), "{r}");
    let (_, r) = delete(&s.url("/v1/collections/bx/payload-index/weather")).await;
    assert_eq!(r["changed"], false);
    let (_, info) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(info["payload_indexes"].as_array().unwrap().len(), 1);
    s.stop().await;
    let s = TestServer::start(dir.path()).await;
    let (_, info) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(
        info["payload_indexes"],
        json!([{"field": "n", "type": "integer", "generation_entries": data.len()}])
    );
    s.stop().await;
}
