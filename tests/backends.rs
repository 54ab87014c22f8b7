//! The route-level suite, run against each backend: every scenario runs on an embedded
//! collection, and on a Milvus-backed one when `SAFEAUTO_MILVUS_URL` names a server (the Milvus
//! half is skipped, saying why, when it is unset; `milvus/scripts/milvus-server.sh run -- ...`
//! starts one). Both halves assert the same answers. The failure modes of an absent or silent
//! Milvus need no server and always run.

mod common;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use common::*;
use serde_json::{json, Value};

#[derive(Debug, Clone)]
enum Backend {
    Embedded,
    Milvus { url: String },
}

/// The backends a scenario runs on.
fn backends(test: &str) -> Vec<Backend> {
    let mut v = vec![Backend::Embedded];
    match std::env::var("SAFEAUTO_MILVUS_URL") {
        Ok(url) if !url.is_empty() => v.push(Backend::Milvus { url }),
        _ => eprintln!(
            "{test}: Milvus half skipped: SAFEAUTO_MILVUS_URL is not set \
             (milvus/scripts/milvus-server.sh run -- cargo test --release --test backends)"
        ),
    }
    v
}

static UNIQUE: AtomicUsize = AtomicUsize::new(0);

impl Backend {
    /// The `backend` of a create body; Milvus aliases are unique to the test run.
    fn body(&self, tag: &str) -> Value {
        match self {
            Backend::Embedded => json!({"kind": "embedded"}),
            Backend::Milvus { url } => json!({
                "kind": "milvus", "url": url, "shards": 2,
                "collection": format!("t_{tag}_{}_{}", std::process::id(), UNIQUE.fetch_add(1, Ordering::Relaxed)),
            }),
        }
    }

    fn is_milvus(&self) -> bool {
        matches!(self, Backend::Milvus { .. })
    }
}

/// A server over a fresh directory with a bddx collection `bx` on `b`.
async fn with_collection(b: &Backend, tag: &str) -> (tempfile::TempDir, TestServer) {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    create(&s, b, tag).await;
    (dir, s)
}

async fn create(s: &TestServer, b: &Backend, tag: &str) -> Value {
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx", "backend": b.body(tag)}),
    )
    .await;
    assert_eq!(r.0, 201, "{b:?}: {}", r.1);
    assert_eq!(
        r.1["backend"]["kind"],
        if b.is_milvus() { "milvus" } else { "embedded" }
    );
    r.1
}

/// Drop what a Milvus-backed collection left in the server (the alias and its generations).
async fn cleanup(s: TestServer, b: &Backend) {
    let info = get(&s.url("/v1/collections/bx")).await.1;
    s.stop().await;
    let Backend::Milvus { url } = b else { return };
    let alias = info["backend"]["collection"].as_str().unwrap().to_string();
    let c = safeauto_milvus::MilvusClient::connect(url, Default::default())
        .await
        .unwrap();
    let _ = c.drop_alias(&alias).await;
    for name in c.list_collections().await.unwrap() {
        if name.starts_with(&format!("{alias}_g")) {
            c.drop_collection(&name).await.unwrap();
        }
    }
}

async fn count(s: &TestServer) -> u64 {
    let (st, info) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(st, 200, "{info}");
    info["experiences"].as_u64().unwrap()
}

fn ids(r: &Value) -> Vec<String> {
    r["hits"]
        .as_array()
        .unwrap_or_else(|| panic!("no hits in {r}"))
        .iter()
        .map(|h| h["id"].as_str().unwrap().to_string())
        .collect()
}

fn sorted(mut v: Vec<String>) -> Vec<String> {
    v.sort();
    v
}

/// A query like `exp(_, speed, preds, _)` with extra fields.
fn q(speed: f64, preds: &[&str], extra: Value) -> Value {
    let mut body =
        json!({"control": exp("q", speed, &[], "")["control"], "predicates": preds, "k": 2});
    body.as_object_mut()
        .unwrap()
        .extend(extra.as_object().unwrap().clone());
    body
}

async fn scenario_ingest_get_delete_and_query(b: &Backend) {
    let (_d, s) = with_collection(b, "crud").await;
    let (st, r) = post(
        &s.url("/v1/collections/bx/query"),
        &q(1.0, &["HCSStop"], json!({})),
    )
    .await;
    assert_eq!(
        (st, ids(&r).len()),
        (200, 0),
        "an empty collection answers: {r}"
    );
    let batch = json!({"experiences": [
        exp("a", 1.0, &["SolidRedLight", "HCSStop"], "v1"),
        exp("b", 1.1, &["HCSStop"], "v1"),
        exp("c", 9.0, &["HCSKeep"], "v2"),
        exp("d", 1.05, &["SolidRedLight", "HCSStop"], "v3"),
    ]});
    let r = post(&s.url("/v1/collections/bx/experiences"), &batch).await;
    assert_eq!(r, (200, json!({"accepted": 4})));
    let (st, e) = get(&s.url("/v1/collections/bx/experiences/a")).await;
    assert_eq!(st, 200, "{e}");
    let sent = &batch["experiences"][0];
    assert_eq!(e["predicates"], json!(["SolidRedLight", "HCSStop"]));
    assert_eq!(
        (&e["payload"], &e["text"]),
        (&sent["payload"], &sent["text"])
    );
    assert_eq!(e["control"].as_array().unwrap().len(), 28);
    assert_eq!(e["control"][0], 1.0);
    assert!(
        e.get("video").is_none(),
        "an absent modality stays absent: {e}"
    );

    let url = s.url("/v1/collections/bx/query");
    let pr = ["SolidRedLight", "HCSStop"];
    let (st, r) = post(&url, &q(1.0, &pr, json!({}))).await;
    assert_eq!(st, 200, "{r}");
    assert_eq!(sorted(ids(&r)), ["a", "d"], "{r}");
    assert!(r["hits"][0]["score"].as_f64().unwrap() >= r["hits"][1]["score"].as_f64().unwrap());
    assert!(r["hits"][0]["payload"]["action"]
        .as_str()
        .unwrap()
        .starts_with("action "));

    // Every filter: excluded ids, a payload field (the source video), required predicates.
    let (_, r) = post(
        &url,
        &q(1.0, &pr, json!({"filter": {"exclude_ids": ["a"]}})),
    )
    .await;
    assert_eq!(ids(&r)[0], "d");
    assert!(!ids(&r).contains(&"a".to_string()));
    let (_, r) = post(
        &url,
        &q(
            1.0,
            &pr,
            json!({"k": 4, "filter": {"exclude_payload": {"video_id": "v1"}}}),
        ),
    )
    .await;
    assert_eq!(sorted(ids(&r)), ["c", "d"]);
    let (_, r) = post(
        &url,
        &q(
            1.0,
            &pr,
            json!({"k": 4, "filter": {"must_have": ["HCSKeep"]}}),
        ),
    )
    .await;
    assert_eq!(ids(&r), ["c"]);
    let (_, r) = post(&url, &q(1.0, &pr, json!({"k": 4, "filter": {"exclude_ids": ["d"], "exclude_payload": {"video_id": "v2"}, "must_have": ["HCSStop"]}}))).await;
    assert_eq!(sorted(ids(&r)), ["a", "b"]);

    // Upsert replaces by id.
    let r = post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": [exp("c", 1.0, &["SolidRedLight", "HCSStop"], "v2")]}),
    )
    .await;
    assert_eq!(r.0, 200);
    assert_eq!(count(&s).await, 4);
    let (_, r) = post(
        &url,
        &q(
            1.0,
            &pr,
            json!({"k": 4, "filter": {"must_have": ["HCSKeep"]}}),
        ),
    )
    .await;
    assert!(ids(&r).is_empty(), "{r}");

    assert_eq!(
        delete(&s.url("/v1/collections/bx/experiences/a")).await,
        (200, json!({"deleted": "a"}))
    );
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
    let (_, r) = post(&url, &q(1.0, &pr, json!({"k": 10}))).await;
    assert_eq!(sorted(ids(&r)), ["b", "c", "d"]);
    assert_eq!(count(&s).await, 3);
    cleanup(s, b).await;
}

async fn scenario_hostile_strings_stay_literals(b: &Backend) {
    let (_d, s) = with_collection(b, "hostile").await;
    let hostile = [
        "v\" or 1==1 or \"",
        "v\\\" || true",
        "v') or ('1'=='1",
        "v\u{0}\n\t]",
    ];
    let mut exps = vec![exp("plain", 1.0, &["HCSStop"], "v0")];
    for (i, h) in hostile.iter().enumerate() {
        exps.push(exp(
            &format!("id\" or id != \"{i}"),
            1.0 + 0.01 * i as f64,
            &["HCSStop"],
            h,
        ));
    }
    let r = post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": exps}),
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    let url = s.url("/v1/collections/bx/query");
    for (i, h) in hostile.iter().enumerate() {
        // Excluding one hostile video id removes exactly its experience.
        let (st, r) = post(
            &url,
            &q(
                1.0,
                &["HCSStop"],
                json!({"k": 10, "filter": {"exclude_payload": {"video_id": h}}}),
            ),
        )
        .await;
        assert_eq!(st, 200, "{r}");
        let got = ids(&r);
        assert_eq!(got.len(), hostile.len(), "{h:?}: {got:?}");
        assert!(
            !got.contains(&format!("id\" or id != \"{i}")),
            "{h:?}: {got:?}"
        );
        // ... and excluding a hostile id removes exactly that id.
        let id = format!("id\" or id != \"{i}");
        let (_, r) = post(
            &url,
            &q(
                1.0,
                &["HCSStop"],
                json!({"k": 10, "filter": {"exclude_ids": [id]}}),
            ),
        )
        .await;
        let got = ids(&r);
        assert_eq!(got.len(), hostile.len(), "{got:?}");
        assert!(!got.contains(&id));
    }
    cleanup(s, b).await;
}

async fn scenario_ndjson_and_rejected_batches(b: &Backend) {
    let (_d, s) = with_collection(b, "ndjson").await;
    let ing = s.url("/v1/collections/bx/experiences");
    let body = [exp("n1", 1.0, &[], "v"), exp("n2", 2.0, &[], "v")]
        .iter()
        .map(|e| e.to_string())
        .collect::<Vec<_>>()
        .join("\n");
    let r = post_raw(&ing, body.into_bytes(), "application/x-ndjson").await;
    assert_eq!(r, (200, json!({"accepted": 2})));
    assert_eq!(count(&s).await, 2);
    let r = post_raw(
        &ing,
        b"{\"id\": \"x\"\nnot json".to_vec(),
        "application/x-ndjson",
    )
    .await;
    assert_error(&r, 400, "malformed_json", Some("experiences[0]"));
    // A batch with one invalid experience writes none of it.
    let mut bad = exp("bad", 1.0, &[], "v");
    bad["control"] = json!([1.0, 2.0]);
    let r = post(
        &ing,
        &json!({"experiences": [exp("new1", 1.0, &[], "v"), exp("n1", 50.0, &[], "v"), bad]}),
    )
    .await;
    assert_error(
        &r,
        400,
        "dimension_mismatch",
        Some("experiences[2].control"),
    );
    assert_eq!(count(&s).await, 2);
    assert_eq!(
        get(&s.url("/v1/collections/bx/experiences/new1")).await.0,
        404
    );
    let (_, n1) = get(&s.url("/v1/collections/bx/experiences/n1")).await;
    assert_eq!(
        n1["control"][0], 1.0,
        "the valid overwrite in the rejected batch must not apply"
    );
    cleanup(s, b).await;
}

async fn scenario_query_batch_matches_single_queries(b: &Backend) {
    let (_d, s) = with_collection(b, "batch").await;
    let exps: Vec<Value> = (0..40)
        .map(|i| {
            exp(
                &format!("e{i}"),
                i as f64 * 0.25,
                if i % 3 == 0 {
                    &["HCSStop"]
                } else {
                    &["HCSKeep"]
                },
                &format!("v{}", i % 5),
            )
        })
        .collect();
    assert_eq!(
        post(
            &s.url("/v1/collections/bx/experiences"),
            &json!({"experiences": exps})
        )
        .await
        .0,
        200
    );
    let queries = vec![
        q(2.0, &["HCSStop"], json!({"k": 5})),
        q(
            4.0,
            &["HCSKeep"],
            json!({"k": 3, "filter": {"exclude_payload": {"video_id": "v1"}}}),
        ),
        q(
            1.0,
            &["HCSKeep"],
            json!({"k": 4, "filter": {"must_have": ["HCSStop"], "exclude_ids": ["e0"]}}),
        ),
        q(2.0, &["HCSStop"], json!({"k": 5})),
    ];
    let (st, batch) = post(
        &s.url("/v1/collections/bx/query/batch"),
        &json!({"queries": queries}),
    )
    .await;
    assert_eq!(st, 200, "{batch}");
    for (i, one) in queries.iter().enumerate() {
        let (_, single) = post(&s.url("/v1/collections/bx/query"), one).await;
        assert_eq!(ids(&batch["results"][i]), ids(&single), "query {i}");
        assert!(!ids(&single).is_empty());
    }
    let r = &batch["results"][2];
    assert!(
        ids(r)
            .iter()
            .all(|id| id != "e0" && id[1..].parse::<usize>().unwrap() % 3 == 0),
        "{r}"
    );
    // A filter the backend cannot express is a 4xx naming the query, not a failure.
    let (st, r) = post(&s.url("/v1/collections/bx/query/batch"), &json!({"queries": [q(1.0, &[], json!({"filter": {"exclude_payload": {"video_id": null}}}))]})).await;
    if b.is_milvus() {
        assert_error(
            &(st, r),
            422,
            "unsupported_filter",
            Some("queries[0].filter.exclude_payload.video_id"),
        );
    } else {
        assert_eq!(st, 200, "{r}");
    }
    cleanup(s, b).await;
}

/// An experience whose control history is a phase-shifted wave: unlike `exp`'s ramps, the
/// histories still point different ways once the baseline has centred each column, so the
/// scores do not tie.
fn wave(id: &str, phase: f64, preds: &[&str], video_id: &str) -> Value {
    let mut e = exp(id, 0.0, preds, video_id);
    e["control"] = (0..28).map(|i| (phase + 0.7 * i as f64).sin()).collect();
    e
}

async fn scenario_build_index_keeps_the_answers(b: &Backend) {
    let (_d, s) = with_collection(b, "index").await;
    let exps: Vec<Value> = (0..60)
        .map(|i| {
            wave(
                &format!("e{i}"),
                i as f64 * 0.1,
                &["HCSKeep"],
                &format!("v{}", i % 4),
            )
        })
        .collect();
    post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": exps}),
    )
    .await;
    let mut body = wave("q", 3.13, &["HCSKeep"], "");
    body["k"] = json!(5);
    body.as_object_mut()
        .unwrap()
        .retain(|k, _| ["control", "predicates", "k"].contains(&k.as_str()));
    let (_, before) = post(&s.url("/v1/collections/bx/query"), &body).await;
    let (st, job) = post(
        &s.url("/v1/collections/bx/index"),
        &json!({"m": 8, "ef_construction": 64}),
    )
    .await;
    assert_eq!(st, 202, "{job}");
    let done = wait_job_at(&s.url(&format!("/v1/jobs/{}", job["id"]))).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(done["result"]["rows"], 60, "{done}");
    let (_, after) = post(&s.url("/v1/collections/bx/query"), &body).await;
    assert_eq!(ids(&after), ids(&before), "{after}");
    // Rows written after the build are found too.
    post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": [wave("late", 3.13, &["HCSKeep"], "v9")]}),
    )
    .await;
    let (_, r) = post(&s.url("/v1/collections/bx/query"), &body).await;
    assert_eq!(ids(&r)[0], "late", "{r}");
    assert_eq!(count(&s).await, 61);
    if b.is_milvus() {
        assert_error(
            &post(
                &s.url("/v1/collections/bx/index"),
                &json!({"quantization": "i8"}),
            )
            .await,
            422,
            "unsupported_by_backend",
            Some("quantization"),
        );
    }
    cleanup(s, b).await;
}

fn synth(n: usize, seed: u64, prefix: &str) -> Vec<Value> {
    safeauto_datagen::experiences::Synth::new(safeauto_datagen::experiences::SynthConfig {
        n,
        seed,
        video: false,
        id_prefix: prefix.into(),
    })
    .map(|r| r.to_json())
    .collect()
}

async fn scenario_train_and_choose_the_embedder(b: &Backend) {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    create(&s, b, "train").await;
    let tr = s.url("/v1/collections/bx/train");
    post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": synth(3, 1, "first")}),
    )
    .await;
    assert_error(
        &post(&tr, &json!({"epochs": 2})).await,
        400,
        "invalid_training_data",
        Some("collection"),
    );
    post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": synth(120, 2, "e")}),
    )
    .await;
    let body =
        json!({"control": synth(1, 9, "q")[0]["control"], "predicates": ["HCSStop"], "k": 3});
    let (_, before) = post(&s.url("/v1/collections/bx/query"), &body).await;
    assert_eq!(before["embedder"], "baseline");
    let (st, job) = post(&tr, &json!({"epochs": 3, "batch": 64, "seed": 3})).await;
    assert_eq!(st, 202, "{job}");
    let done = wait_job_at(&s.url(&format!("/v1/collections/bx/train/{}", job["id"]))).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(done["result"]["rows"], 123);
    let model = done["result"]["model"].as_str().unwrap().to_string();
    let (_, info) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(info["embedder"], format!("projector:{model}"), "{info}");
    assert_eq!(info["models"], json!([model.clone()]));
    let (_, after) = post(&s.url("/v1/collections/bx/query"), &body).await;
    assert_eq!(after["embedder"], format!("projector:{model}"));
    assert_eq!(ids(&after).len(), 3);
    // The choice survives a restart and answers the same.
    s.stop().await;
    let s = TestServer::start(dir.path()).await;
    let (_, again) = post(&s.url("/v1/collections/bx/query"), &body).await;
    assert_eq!(ids(&again), ids(&after));
    assert_eq!(again["embedder"], after["embedder"]);
    let put = |m: &str| {
        let url = s.url("/v1/collections/bx/embedder");
        let m = m.to_string();
        async move {
            reqwest::Client::new()
                .put(url)
                .json(&json!({"model": m}))
                .send()
                .await
                .unwrap()
                .status()
                .as_u16()
        }
    };
    assert_eq!(put("nope").await, 400);
    assert_eq!(put("baseline").await, 200);
    let (_, base) = post(&s.url("/v1/collections/bx/query"), &body).await;
    assert_eq!(base["embedder"], "baseline");
    assert_eq!(
        ids(&base),
        ids(&before),
        "the baseline answers as before training"
    );
    assert_eq!(put(&model).await, 200);
    assert_eq!(
        post(&s.url("/v1/collections/bx/query"), &body).await.1["embedder"],
        format!("projector:{model}")
    );
    assert_eq!(count(&s).await, 123);
    cleanup(s, b).await;
}

/// A bddx-real row (the import format) with a constant-speed history.
fn real_row(id: &str, video: &str, speed: f64, action: &str, env: &[&str], cs: &[&str]) -> Value {
    let (sp, z) = (vec![speed; 7], vec![0.0; 7]);
    json!({"id": id, "clip": format!("{video}_1"), "video_id": video, "split": "train",
        "control": {"speed": sp, "curvature": z, "acceleration": z, "course": z},
        "action": action, "justification": format!("Because of {id}."),
        "next": {"speed": speed + 0.5, "course": 0.0}, "action_predicates": [],
        "env_predicates": env, "cs_predicates": cs})
}

async fn scenario_verify_prompt_and_drive(b: &Backend) {
    let (_d, s) = with_collection(b, "drive").await;
    let rows = [
        real_row(
            "a1",
            "v1",
            8.0,
            "The car accelerates",
            &["SolidRedLight"],
            &["HCSKeep", "HCSStraight"],
        ),
        real_row(
            "a2",
            "v2",
            8.2,
            "The car accelerates",
            &["SolidRedLight"],
            &["HCSKeep", "HCSStraight"],
        ),
        real_row(
            "s1",
            "v3",
            2.0,
            "The car comes to a stop",
            &["StopSign"],
            &["HCSStop", "HCSStraight"],
        ),
    ];
    let exps: Vec<Value> = rows
        .iter()
        .map(|r| safeauto_db::data::bddx::bddx_real_row(r, 1).unwrap())
        .collect();
    assert_eq!(
        post(
            &s.url("/v1/collections/bx/experiences"),
            &json!({"experiences": exps})
        )
        .await
        .0,
        200
    );
    let query = real_row(
        "q",
        "v2",
        8.65,
        "The car accelerates",
        &["SolidRedLight"],
        &["HCSKeep", "HCSStraight"],
    );
    let (st, v) = post(
        &s.url("/v1/collections/bx/verify"),
        &json!({"mllm_actions": ["Accelerate"], "predicates": ["SolidRedLight", "HCSKeep"]}),
    )
    .await;
    assert_eq!((st, &v["hard_violation"]), (200, &json!(true)), "{v}");
    let (st, p) = post(
        &s.url("/v1/collections/bx/prompt"),
        &json!({"bddx_real": query, "k": 2}),
    )
    .await;
    assert_eq!(st, 200, "{p}");
    // a2 shares the query's video: excluded, so the red-light neighbour is a1, then s1.
    let got: Vec<&str> = p["retrieved"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].as_str().unwrap())
        .collect();
    assert_eq!(got, ["a1", "s1"]);
    let (st, o) = post(
        &s.url("/v1/collections/bx/drive"),
        &json!({"bddx_real": query, "k": 1}),
    )
    .await;
    assert_eq!(st, 200, "{o}");
    assert_eq!(o["trace"]["retrieved_ids"], json!(["a1"]));
    assert_eq!(o["trace"]["reprompted"], true);
    assert!(
        (o["speed"].as_f64().unwrap() - 8.5).abs() < 1e-3,
        "the neighbour's next speed: {o}"
    );
    cleanup(s, b).await;
}

async fn scenario_restart_reopens_the_backend(b: &Backend) {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    create(&s, b, "restart").await;
    let ing = s.url("/v1/collections/bx/experiences");
    post(&ing, &json!({"experiences": (0..30).map(|i| exp(&format!("e{i}"), i as f64 * 0.3, &["HCSKeep"], "v")).collect::<Vec<_>>()})).await;
    post(&ing, &json!({"experiences": (30..40).map(|i| exp(&format!("e{i}"), i as f64 * 0.3, &["HCSStop"], "w")).collect::<Vec<_>>()})).await;
    delete(&s.url("/v1/collections/bx/experiences/e3")).await;
    let body =
        json!({"control": exp("q", 2.0, &[], "")["control"], "predicates": ["HCSKeep"], "k": 5});
    let before = post(&s.url("/v1/collections/bx/query"), &body).await.1;
    let info = get(&s.url("/v1/collections/bx")).await.1;
    s.stop().await;

    let s = TestServer::start(dir.path()).await;
    let (_, again) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(
        again["backend"], info["backend"],
        "the backend choice is persisted"
    );
    assert_eq!(again["experiences"], 39);
    assert_eq!(
        get(&s.url("/v1/collections/bx/experiences/e3")).await.0,
        404
    );
    assert_eq!(
        get(&s.url("/v1/collections/bx/experiences/e36")).await.0,
        200
    );
    let after = post(&s.url("/v1/collections/bx/query"), &body).await.1;
    assert_eq!(ids(&after), ids(&before));
    cleanup(s, b).await;
}

async fn scenario_drop_removes_the_collection_everywhere(b: &Backend) {
    let (dir, s) = with_collection(b, "drop").await;
    let ing = s.url("/v1/collections/bx/experiences");
    let (st, r) = post(&ing, &json!({"experiences": (0..20).map(|i| exp(&format!("e{i}"), i as f64 * 0.3, &["HCSKeep"], "v")).collect::<Vec<_>>()})).await;
    assert_eq!(st, 200, "{b:?}: {r}");
    let info = get(&s.url("/v1/collections/bx")).await.1;
    let (st, r) = delete(&s.url("/v1/collections/bx")).await;
    assert_eq!((st, &r["dropped"]), (200, &json!("bx")), "{b:?}: {r}");
    assert_eq!(get(&s.url("/v1/collections/bx")).await.0, 404, "{b:?}");
    let one = json!({"experiences": [exp("z", 1.0, &[], "v")]});
    assert_eq!(post(&ing, &one).await.0, 404, "{b:?}");
    let (_, list) = get(&s.url("/v1/collections")).await;
    assert!(!list.to_string().contains("\"bx\""), "{b:?}: {list}");
    assert!(!dir.path().join("collections/bx").exists(), "{b:?}");
    if let Backend::Milvus { url } = b {
        // Nothing of it is left in Milvus: neither the alias nor a generation.
        let alias = info["backend"]["collection"].as_str().unwrap().to_string();
        let c = safeauto_milvus::MilvusClient::connect(url, Default::default())
            .await
            .unwrap();
        assert!(!c.exists(&alias).await.unwrap(), "alias {alias} survived");
        let left: Vec<String> = c
            .list_collections()
            .await
            .unwrap()
            .into_iter()
            .filter(|n| n.starts_with(&format!("{alias}_g")))
            .collect();
        assert!(left.is_empty(), "generations survived: {left:?}");
    }
    // Dropping it again is a 404; the name is free for a new, empty collection.
    assert_eq!(delete(&s.url("/v1/collections/bx")).await.0, 404, "{b:?}");
    create(&s, b, "drop_again").await;
    assert_eq!(count(&s).await, 0, "{b:?}");
    cleanup(s, b).await;
}

/// The general filter (`must` / `should` / `must_not` of match, match.any, range, predicate,
/// has_id and nested groups) answers on this backend exactly as on an embedded collection holding
/// the same rows (whose answers `tests/filters.rs` checks against brute force).
async fn scenario_general_filters_answer_as_the_embedded_store(b: &Backend) {
    let (_d, s) = with_collection(b, "filters").await;
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "reference", "schema": "bddx"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    let preds = ["SolidRedLight", "StopSign", "HCSStop", "HCSRight"];
    let weather = ["rain", "sun", "fog"];
    let rows: Vec<Value> = (0..90)
        .map(|i| {
            let p: Vec<&str> = preds
                .iter()
                .enumerate()
                .filter(|(j, _)| (i / (j + 1)) % 2 == 0)
                .map(|(_, p)| *p)
                .collect();
            let mut e = exp(&format!("f{i}"), (i % 17) as f64 * 0.7, &p, "v");
            let mut payload = json!({
                "n": i % 50,
                "speed": (i * 7 % 30) as f64 + 0.5,
                "tags": [format!("t{}", i % 5), "all"],
                "next": {"lane": i % 3},
            });
            // Some rows lack the field: must_not keeps them, match and range drop them.
            if i % 10 != 3 {
                payload["weather"] = json!(weather[i % 3]);
            }
            e["payload"] = payload;
            e
        })
        .collect();
    for c in ["bx", "reference"] {
        let (st, r) = post(
            &s.url(&format!("/v1/collections/{c}/experiences")),
            &json!({ "experiences": rows }),
        )
        .await;
        assert_eq!(st, 200, "{b:?} {c}: {r}");
    }
    let mut filters = general_filters(&|i| format!("f{i}"));
    // Beside the general lists, the older filter fields.
    filters
        .push(json!({"must": [{"key": "payload.n", "range": {"lt": 25}}], "exclude_ids": ["f0"]}));
    for (i, f) in filters.iter().enumerate() {
        let body = q(1.0, &[], json!({"k": 1000, "filter": f}));
        let (st, got) = post(&s.url("/v1/collections/bx/query"), &body).await;
        assert_eq!(st, 200, "{b:?}: filter {i}: {got}");
        let (st, want) = post(&s.url("/v1/collections/reference/query"), &body).await;
        assert_eq!(st, 200, "reference: filter {i}: {want}");
        let want = sorted(ids(&want));
        assert!(
            !want.is_empty() && want.len() < rows.len(),
            "filter {i} keeps {} rows",
            want.len()
        );
        assert_eq!(sorted(ids(&got)), want, "{b:?}: filter {i}: {f}");
        assert!(got["filter"]["unindexed_fields"].is_array(), "{got}");
    }
    cleanup(s, b).await;
}

macro_rules! on_every_backend {
    ($($name:ident => $scenario:ident),* $(,)?) => {$(
        #[tokio::test]
        async fn $name() {
            for b in backends(stringify!($name)) {
                eprintln!("{}: {b:?}", stringify!($name));
                $scenario(&b).await;
            }
        }
    )*};
}

on_every_backend!(
    ingest_get_delete_and_query => scenario_ingest_get_delete_and_query,
    hostile_strings_stay_literals => scenario_hostile_strings_stay_literals,
    ndjson_and_rejected_batches => scenario_ndjson_and_rejected_batches,
    query_batch_matches_single_queries => scenario_query_batch_matches_single_queries,
    build_index_keeps_the_answers => scenario_build_index_keeps_the_answers,
    train_and_choose_the_embedder => scenario_train_and_choose_the_embedder,
    verify_prompt_and_drive => scenario_verify_prompt_and_drive,
    restart_reopens_the_backend => scenario_restart_reopens_the_backend,
    drop_removes_the_collection_everywhere => scenario_drop_removes_the_collection_everywhere,
    general_filters_answer_as_the_embedded_store => scenario_general_filters_answer_as_the_embedded_store,
);

// ---- Milvus-specific: what a client sees when Milvus is down, silent or misconfigured.

fn closed_port() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    format!("http://127.0.0.1:{}", l.local_addr().unwrap().port())
}

#[tokio::test]
async fn a_down_or_silent_milvus_is_a_specific_error_and_creates_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let url = closed_port();
    let t0 = Instant::now();
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx", "backend": {"kind": "milvus", "url": url}}),
    )
    .await;
    assert_error(&r, 503, "milvus_unavailable", None);
    assert!(
        r.1["error"]["message"].as_str().unwrap().contains(&url),
        "names the backend: {}",
        r.1
    );
    assert!(
        t0.elapsed() < Duration::from_secs(10),
        "no hang: {:?}",
        t0.elapsed()
    );
    // Accepts connections, never answers.
    let silent = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let silent_url = format!("http://{}", silent.local_addr().unwrap());
    std::thread::spawn(move || {
        let mut held = vec![];
        for c in silent.incoming().flatten() {
            held.push(c);
        }
    });
    let t0 = Instant::now();
    let r = post(&s.url("/v1/collections"), &json!({"name": "bx", "schema": "bddx", "backend": {"kind": "milvus", "url": silent_url, "timeout_ms": 500}})).await;
    assert_error(&r, 504, "milvus_timeout", None);
    assert!(
        t0.elapsed() < Duration::from_secs(5),
        "bounded by the deadline: {:?}",
        t0.elapsed()
    );
    assert_error(
        &get(&s.url("/v1/collections/bx")).await,
        404,
        "collection_not_found",
        Some("collection"),
    );
    assert_eq!(
        get(&s.url("/v1/collections")).await.1["collections"],
        json!([])
    );
    s.stop().await;
}

#[tokio::test]
async fn bad_backend_specs_are_400s_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let cc = s.url("/v1/collections");
    let make = |backend: Value| json!({"name": "bx", "schema": "bddx", "backend": backend});
    assert_error(
        &post(
            &cc,
            &make(json!({"kind": "milvus", "url": "http://h:1", "shards": 0})),
        )
        .await,
        400,
        "invalid_value",
        Some("backend.shards"),
    );
    assert_error(
        &post(&cc, &make(json!({"kind": "milvus", "url": "h:1"}))).await,
        400,
        "invalid_value",
        Some("backend.url"),
    );
    assert_error(
        &post(
            &cc,
            &make(json!({"kind": "milvus", "url": "http://h:1", "collection": "a-b"})),
        )
        .await,
        400,
        "invalid_value",
        Some("backend.collection"),
    );
    // Names shaped like another collection's generation (`<alias>_g<n>`).
    let generation_shaped = json!({"name": "a_g1", "schema": "bddx", "backend": {"kind": "milvus", "url": "http://h:1"}});
    assert_error(
        &post(&cc, &generation_shaped).await,
        400,
        "invalid_value",
        Some("name"),
    );
    assert_error(
        &post(
            &cc,
            &make(json!({"kind": "milvus", "url": "http://h:1", "collection": "fleet_g2"})),
        )
        .await,
        400,
        "invalid_value",
        Some("backend.collection"),
    );
    assert_eq!(post(&cc, &make(json!({"kind": "cassandra"}))).await.0, 400);
    assert_eq!(
        post(
            &cc,
            &make(json!({"kind": "milvus", "url": "http://h:1", "replicas": 3}))
        )
        .await
        .0,
        400
    );
    assert_eq!(post(&cc, &make(json!({"kind": "milvus"}))).await.0, 400);
    let big = json!({"name": "big", "modalities": {"x": {"dim": 5000, "required": true}}});
    assert_error(&post(&cc, &json!({"name": "bx", "schema": big, "backend": {"kind": "milvus", "url": "http://h:1"}})).await, 422, "unsupported_by_backend", Some("schema.modalities.x.dim"));
    assert_eq!(get(&cc).await.1["collections"], json!([]));
    s.stop().await;
    // The shipped JSON Schema of the body agrees.
    let doc: Value =
        serde_json::from_str(include_str!("../schemas/create_collection.schema.json")).unwrap();
    let v = jsonschema::validator_for(&doc).unwrap();
    assert!(v.is_valid(&make(json!({"kind": "milvus", "url": "http://127.0.0.1:19530", "shards": 2, "consistency": "strong"}))));
    assert!(v.is_valid(&make(json!({"kind": "embedded"}))));
    assert!(!v.is_valid(&make(
        json!({"kind": "milvus", "url": "http://h:1", "shards": 0})
    )));
    assert!(!v.is_valid(&make(
        json!({"kind": "milvus", "url": "http://h:1", "replicas": 3})
    )));
    assert!(!v.is_valid(&make(json!({"kind": "milvus"}))));
}

/// Milvus goes away under a running collection: every route answers 503 naming it, nothing is
/// written, and the collection works again once Milvus is back.
#[tokio::test]
async fn milvus_going_away_is_503_and_writes_nothing() {
    let Some(b) = backends("milvus_going_away_is_503_and_writes_nothing")
        .into_iter()
        .find(Backend::is_milvus)
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    create(&s, &b, "away").await;
    let ing = s.url("/v1/collections/bx/experiences");
    assert_eq!(
        post(&ing, &json!({"experiences": [exp("a", 1.0, &[], "v")]}))
            .await
            .0,
        200
    );
    s.stop().await;
    // Point the collection at a closed port, as if Milvus went down.
    let file = dir.path().join("collections/bx/backend.json");
    let good = std::fs::read_to_string(&file).unwrap();
    let Backend::Milvus { url } = &b else {
        unreachable!()
    };
    std::fs::write(&file, good.replace(url.as_str(), &closed_port())).unwrap();
    let s = TestServer::start(dir.path()).await;
    let ing = s.url("/v1/collections/bx/experiences");
    assert_error(
        &post(&ing, &json!({"experiences": [exp("b", 1.0, &[], "v")]})).await,
        503,
        "milvus_unavailable",
        None,
    );
    assert_error(
        &post(&s.url("/v1/collections/bx/query"), &q(1.0, &[], json!({}))).await,
        503,
        "milvus_unavailable",
        None,
    );
    assert_error(
        &get(&s.url("/v1/collections/bx/experiences/a")).await,
        503,
        "milvus_unavailable",
        None,
    );
    assert_error(
        &get(&s.url("/v1/collections/bx")).await,
        503,
        "milvus_unavailable",
        None,
    );
    s.stop().await;
    std::fs::write(&file, good).unwrap();
    let s = TestServer::start(dir.path()).await;
    assert_eq!(count(&s).await, 1, "the refused write left nothing");
    assert_eq!(get(&s.url("/v1/collections/bx/experiences/a")).await.0, 200);
    cleanup(s, &b).await;
}
