//! Projector training wired into the service: REST jobs, the model as the collection's
//! embedder across restarts, embedder choice, bad input before work, cancellation.

mod common;

use common::*;
use safeauto_datagen::experiences::{Synth, SynthConfig};
use serde_json::{json, Value};

fn synth(n: usize, seed: u64) -> Vec<Value> {
    Synth::new(SynthConfig {
        n,
        seed,
        video: false,
        id_prefix: "e".into(),
    })
    .map(|r| r.to_json())
    .collect()
}

async fn wait(s: &TestServer, job: &Value) -> Value {
    wait_job_at(&s.url(&format!("/v1/collections/bx/train/{}", job["id"]))).await
}

#[tokio::test]
async fn train_serve_restart_choose_and_reject() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    let tr = s.url("/v1/collections/bx/train");
    // Too few experiences: a 4xx before any job starts.
    post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": synth(3, 1)}),
    )
    .await;
    assert_error(
        &post(&tr, &json!({"epochs": 2})).await,
        400,
        "invalid_training_data",
        Some("collection"),
    );
    assert_error(
        &post(&tr, &json!({"epoch": 2})).await,
        400,
        "invalid_value",
        Some("epoch"),
    );
    post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": synth(300, 2)}),
    )
    .await;
    assert_error(
        &post(&tr, &json!({"text_encoder": "provided"})).await,
        400,
        "invalid_training_data",
        Some("collection"),
    );
    assert_error(
        &post(&tr, &json!({"epochs": 0})).await,
        400,
        "invalid_value",
        Some("epochs"),
    );

    let q = json!({"control": synth(1, 9)[0]["control"], "predicates": ["HCSStop"], "k": 3});
    let (_, before) = post(&s.url("/v1/collections/bx/query"), &q).await;
    assert_eq!(before["embedder"], "baseline");

    let (st, job) = post(&tr, &json!({"epochs": 8, "batch": 128, "seed": 3})).await;
    assert_eq!(st, 202, "{job}");
    let done = wait(&s, &job).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let model = done["result"]["model"].as_str().unwrap().to_string();
    let losses = done["result"]["summary"]["loss_per_epoch"]
        .as_array()
        .unwrap();
    assert_eq!(losses.len(), 8);
    let (_, info) = get(&s.url("/v1/collections/bx")).await;
    assert_eq!(info["embedder"], format!("projector:{model}"));
    assert_eq!(info["models"], json!([model.clone()]));
    let (_, after) = post(&s.url("/v1/collections/bx/query"), &q).await;
    assert_eq!(after["embedder"], format!("projector:{model}"));
    assert_eq!(after["hits"].as_array().unwrap().len(), 3);

    // The model survives a restart and answers identically.
    s.stop().await;
    let s = TestServer::start(dir.path()).await;
    let (_, again) = post(&s.url("/v1/collections/bx/query"), &q).await;
    assert_eq!(again["hits"], after["hits"]);

    // Building an index uses the model; the generation records it.
    let (_, job) = post(
        &s.url("/v1/collections/bx/index"),
        &json!({"m": 8, "ef_construction": 40}),
    )
    .await;
    let j = wait_job_at(&s.url(&format!("/v1/jobs/{}", job["id"]))).await;
    assert_eq!(j["result"]["embedder"], format!("projector:{model}"), "{j}");
    assert_eq!(j["result"]["dim"], 128);

    // Back to the baseline, and an unknown model is refused.
    let r = reqwest::Client::new()
        .put(s.url("/v1/collections/bx/embedder"))
        .json(&json!({"model": "nope"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let r = reqwest::Client::new()
        .put(s.url("/v1/collections/bx/embedder"))
        .json(&json!({"model": "baseline"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let (_, b) = post(&s.url("/v1/collections/bx/query"), &q).await;
    assert_eq!(b["embedder"], "baseline");
    assert!(
        b["generation"].is_null(),
        "the projector's index generation is set aside for the baseline"
    );

    // A cancelled job leaves the current embedder in service.
    let (_, long) = post(
        &s.url("/v1/collections/bx/train"),
        &json!({"epochs": 10000, "batch": 64}),
    )
    .await;
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let r = delete(&s.url(&format!("/v1/jobs/{}", long["id"]))).await;
    assert_eq!(r.0, 200);
    let done = wait(&s, &long).await;
    assert_eq!(done["state"], "cancelled", "{done}");
    assert_eq!(
        get(&s.url("/v1/collections/bx")).await.1["embedder"],
        "baseline"
    );
    s.stop().await;
}

/// A learning rate at the top of its range makes this seeded run collapse (every experience
/// embeds alike): the job fails and the collection keeps its embedder, with no model saved.
#[tokio::test]
async fn a_collapsed_model_is_never_activated() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    let r = post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": synth(300, 1)}),
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    let (st, job) = post(
        &s.url("/v1/collections/bx/train"),
        &json!({"lr": 1.0, "epochs": 30}),
    )
    .await;
    assert_eq!(st, 202, "{job}");
    let done = wait(&s, &job).await;
    assert_eq!(done["state"], "failed", "{done}");
    assert!(
        done["error"].as_str().unwrap().contains("diverged"),
        "{done}"
    );
    let info = get(&s.url("/v1/collections/bx")).await.1;
    assert_eq!(info["embedder"], "baseline", "{info}");
    assert_eq!(info["models"], json!([]), "{info}");
    s.stop().await;
}
