//! The ANN index wired into the service: async builds, the unindexed tail, tombstones, filters,
//! batch queries, restart, and generation swaps under concurrent queries.

mod common;

use std::sync::Arc;

use common::*;
use safeauto_datagen::experiences::{Synth, SynthConfig};
use safeauto_storage::experience::parse_experience;
use safeauto_storage::ValidBatch;
use serde_json::{json, Value};

fn synth(n: usize, seed: u64, prefix: &str) -> Vec<Value> {
    Synth::new(SynthConfig {
        n,
        seed,
        video: false,
        id_prefix: prefix.into(),
    })
    .map(|r| r.to_json())
    .collect()
}

fn query_of(e: &Value, k: usize) -> Value {
    json!({"control": e["control"], "predicates": e["predicates"], "k": k})
}

fn ids(r: &Value) -> Vec<String> {
    r["hits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| h["id"].as_str().unwrap().to_string())
        .collect()
}

async fn wait_job(s: &TestServer, job: &Value) -> Value {
    wait_job_at(&s.url(&format!("/v1/jobs/{}", job["id"]))).await
}

#[tokio::test]
async fn build_through_rest_then_tail_tombstones_filters_and_restart() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let data = synth(1500, 3, "e");
    bx_with(&s, &data).await;
    assert_error(
        &post(&s.url("/v1/collections/bx/index"), &json!({"m": 1000})).await,
        400,
        "invalid_value",
        Some("m"),
    );
    assert_error(
        &post(&s.url("/v1/collections/nope/index"), &json!({})).await,
        404,
        "collection_not_found",
        None,
    );
    let (st, job) = post(
        &s.url("/v1/collections/bx/index"),
        &json!({"m": 12, "ef_construction": 100}),
    )
    .await;
    assert_eq!(st, 202, "{job}");
    let done = wait_job(&s, &job).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(done["result"]["rows"], 1500);
    let (_, info) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(info["index"]["generation"], done["result"]["generation"]);
    assert_eq!(info["index"]["meta"]["params"]["m"], 12);
    assert_eq!(info["unindexed"], 0);

    // ANN answers agree with exact ones on this small, structured set.
    let qurl = s.url("/v1/collections/bx/query");
    let queries = synth(40, 99, "q");
    let mut overlap = 0;
    for q in &queries {
        let (_, ann) = post(&qurl, &query_of(q, 10)).await;
        assert_eq!(ann["answered"], "index");
        let mut exact_q = query_of(q, 10);
        exact_q["exact"] = json!(true);
        let (_, ex) = post(&qurl, &exact_q).await;
        assert_eq!(ex["answered"], "index_exact");
        let e = ids(&ex);
        overlap += ids(&ann).iter().filter(|i| e.contains(i)).count();
    }
    assert!(
        overlap as f64 / 400.0 >= 0.95,
        "recall@10 {}",
        overlap as f64 / 400.0
    );

    // A write after the build is visible at once (the tail), a delete and an overwrite hide the
    // indexed version.
    let probe = query_of(&data[7], 3);
    let (_, before) = post(&qurl, &probe).await;
    assert_eq!(ids(&before)[0], "e-7");
    let mut twin = data[7].clone();
    twin["id"] = json!("fresh-twin");
    post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": [twin]}),
    )
    .await;
    let (_, after) = post(&qurl, &probe).await;
    assert!(ids(&after).contains(&"fresh-twin".to_string()), "{after}");
    assert!(after["scanned"].as_u64().unwrap() >= 1);
    assert_eq!(get(&s.url("/v1/collections/bx")).await.1["unindexed"], 1);
    delete(&s.url("/v1/collections/bx/experiences/e-7")).await;
    let (_, after) = post(&qurl, &probe).await;
    assert!(!ids(&after).contains(&"e-7".to_string()));
    let mut moved = data[8].clone();
    moved["control"] = json!(vec![25.0; 28]);
    post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": [moved]}),
    )
    .await;
    let (_, r) = post(&qurl, &query_of(&data[8], 5)).await;
    let (_, e8) = get(&s.url("/v1/collections/bx/experiences/e-8")).await;
    assert_eq!(e8["control"][0], 25.0);
    for h in r["hits"].as_array().unwrap() {
        if h["id"] == "e-8" {
            // Only the new version may answer, with its own (now distant) score.
            assert!(h["score"].as_f64().unwrap() < 0.9, "{h}");
        }
    }

    // Filters are applied inside the index search.
    let mut f = query_of(&data[0], 10);
    f["filter"] = json!({"must_have": ["HCSRight"], "exclude_payload": {"video_id": data[0]["payload"]["video_id"]}});
    let (_, r) = post(&qurl, &f).await;
    assert_eq!(r["hits"].as_array().unwrap().len(), 10);
    for h in r["hits"].as_array().unwrap() {
        assert!(h["predicates"]
            .as_array()
            .unwrap()
            .contains(&json!("HCSRight")));
        assert_ne!(h["payload"]["video_id"], data[0]["payload"]["video_id"]);
    }
    let mut f = query_of(&data[0], 5);
    f["filter"] = json!({"exclude_ids": ["e-0", "e-1"]});
    let (_, r) = post(&qurl, &f).await;
    assert!(!ids(&r).contains(&"e-0".to_string()));

    // Batch queries: exact batches agree with single exact queries.
    let batch: Vec<Value> = queries[..5]
        .iter()
        .map(|q| {
            let mut b = query_of(q, 5);
            b["exact"] = json!(true);
            b
        })
        .collect();
    let (st, br) = post(
        &s.url("/v1/collections/bx/query/batch"),
        &json!({"queries": batch}),
    )
    .await;
    assert_eq!(st, 200, "{br}");
    for (i, q) in batch.iter().enumerate() {
        let (_, single) = post(&qurl, q).await;
        assert_eq!(ids(&br["results"][i]), ids(&single));
    }
    assert_error(
        &post(
            &s.url("/v1/collections/bx/query/batch"),
            &json!({"queries": [{"k": 1}]}),
        )
        .await,
        400,
        "empty_query",
        Some("queries[0]"),
    );

    let (_, before_restart) = post(&qurl, &probe).await;
    s.stop().await;
    let s = TestServer::start(dir.path()).await;
    let (_, after_restart) = post(&s.url("/v1/collections/bx/query"), &probe).await;
    assert_eq!(after_restart["generation"], before_restart["generation"]);
    assert_eq!(ids(&after_restart), ids(&before_restart));
    s.stop().await;
}

#[test]
fn rebuilding_under_concurrent_queries_never_fails_a_query() {
    let dir = tempfile::tempdir().unwrap();
    let svc = safeauto_db::data::open(dir.path()).unwrap();
    let coll = svc
        .create("bx", safeauto_storage::Schema::builtin("bddx").unwrap())
        .unwrap();
    let schema = coll.schema().clone();
    let parse = |v: &Value| parse_experience(v, "", &schema).unwrap();
    let rows = synth(800, 5, "e").iter().map(parse).collect();
    coll.upsert(ValidBatch::check(&schema, rows).unwrap())
        .unwrap();
    let params = safeauto_index::IndexParams {
        m: 8,
        ef_construction: 40,
        ..Default::default()
    };
    coll.build_index(&params, &mut |_| {}).unwrap();
    let queries: Vec<safeauto_collection::Query> = synth(20, 6, "q")
        .iter()
        .map(|e| {
            safeauto_db::api::query::parse(query_of(e, 5).to_string().as_bytes(), &schema).unwrap()
        })
        .collect();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut readers = Vec::new();
    for t in 0..2 {
        let (coll, stop, queries) = (coll.clone(), stop.clone(), queries.clone());
        readers.push(std::thread::spawn(move || {
            let mut n = 0;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let r = coll
                    .query(&queries[(n + t) % queries.len()])
                    .expect("query during rebuild");
                assert_eq!(r.hits.len(), 5);
                n += 1;
            }
            n
        }));
    }
    let mut gens = Vec::new();
    for _ in 0..3 {
        gens.push(coll.build_index(&params, &mut |_| {}).unwrap().generation);
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let served: usize = readers.into_iter().map(|h| h.join().unwrap()).sum();
    assert!(served > 0);
    assert!(gens.windows(2).all(|w| w[1] > w[0]));
    // Retired generations are removed once no query holds them.
    svc.gc_indexes();
    let live_gens = std::fs::read_dir(dir.path().join("collections/bx/index"))
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("gen-"))
        .count();
    assert_eq!(live_gens, 1);
}

/// A corrupt index file must not take the collection down: after a restart the generation is set
/// aside (reported, naming the file), queries are answered by exact scan, and a rebuild clears it.
#[tokio::test]
async fn corrupt_index_is_set_aside_and_rebuilt() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let data = synth(600, 5, "e");
    bx_with(&s, &data).await;
    let (_, job) = post(&s.url("/v1/collections/bx/index"), &json!({})).await;
    assert_eq!(wait_job(&s, &job).await["state"], "succeeded");
    let qurl = s.url("/v1/collections/bx/query");
    let probe = query_of(&data[7], 5);
    let (_, before) = post(&qurl, &probe).await;
    assert_eq!(before["answered"], "index");
    s.stop().await;

    let file = dir.path().join("collections/bx/index/gen-1/index.sai");
    let mut bytes = std::fs::read(&file).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&file, &bytes).unwrap();

    let s = TestServer::start(dir.path()).await;
    let (st, info) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(st, 200, "{info}");
    assert!(info["index"].is_null(), "{info}");
    let why = info["index_set_aside"].as_str().unwrap_or_default();
    assert!(why.contains(&file.display().to_string()), "{info}");
    let (st, exact) = post(&s.url("/v1/collections/bx/query"), &probe).await;
    assert_eq!(st, 200, "{exact}");
    assert_ne!(exact["answered"], "index");
    assert_eq!(ids(&exact)[0], ids(&before)[0]);

    let (_, job) = post(&s.url("/v1/collections/bx/index"), &json!({})).await;
    assert_eq!(wait_job(&s, &job).await["state"], "succeeded");
    let (_, info) = get(&s.url("/v1/collections/bx")).await;
    assert!(info["index"]["generation"].as_u64().unwrap() >= 2, "{info}");
    assert!(info.get("index_set_aside").is_none(), "{info}");
    s.stop().await;
}
