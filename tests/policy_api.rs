//! The learned policy through the service: `POST .../train-policy` as a job (polled, checked
//! before it starts, under the memory budget), `serve --mllm learned`, the policy chosen per
//! `/drive` request, and the CLI driving with the policy the REST job trained.

mod common;

use std::process::Child;

use common::*;
use serde_json::{json, Value};

/// Stops a spawned server when the test ends, however it ends.
struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn excerpt() -> (std::path::PathBuf, Vec<Value>) {
    let ex = repo().join("examples/data");
    let dev: Vec<Value> = std::fs::read_to_string(ex.join("bddx-real-excerpt-dev.jsonl"))
        .unwrap()
        .lines()
        .take(3)
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    (ex.join("bddx-real-excerpt-train.jsonl"), dev)
}

#[tokio::test]
async fn train_policy_job_then_drive_with_it_over_rest_and_cli() {
    let (train, dev) = excerpt();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().to_str().unwrap();
    import_bddx(data, &train);

    // A budget smaller than the networks: refused before any job starts, naming the parameter.
    {
        let (child, base) = spawn_serve(dir.path(), &["--job-memory-mb", "1"]);
        let _server = Server(child);
        let r = post(
            &format!("{base}/v1/collections/bx/train-policy"),
            &json!({"epochs": 2, "ensemble": 1}),
        )
        .await;
        assert_error(&r, 400, "job_too_large", Some("k"));
        let (_, jobs) = get(&format!("{base}/v1/jobs")).await;
        assert_eq!(jobs["jobs"].as_array().map(Vec::len), Some(0), "{jobs}");
    }

    let (child, base) = spawn_serve(dir.path(), &["--mllm", "learned"]);
    let server = Server(child);
    let url = |p: &str| format!("{base}{p}");
    let drive_body = |extra: Value| {
        let mut b = json!({"bddx_real": dev[0], "k": 2});
        for (k, v) in extra.as_object().unwrap() {
            b[k] = v.clone();
        }
        b
    };

    // No policy yet: the learned default, and a request asking for it, are 409s.
    for extra in [json!({}), json!({"mllm": "learned"})] {
        let r = post(&url("/v1/collections/bx/drive"), &drive_body(extra)).await;
        assert_error(&r, 409, "no_policy", Some("mllm"));
    }
    // The retrieval policy needs none.
    let (st, r) = post(
        &url("/v1/collections/bx/drive"),
        &drive_body(json!({"mllm": "retrieval"})),
    )
    .await;
    assert_eq!(
        (st, r["trace"]["mllm"].as_str()),
        (200, Some("retrieval")),
        "{r}"
    );
    assert_eq!(
        r["trace"]["retrieved_ids"].as_array().map(Vec::len),
        Some(2)
    );

    // Bad settings name their field before any work.
    let tp = url("/v1/collections/bx/train-policy");
    for (body, field) in [
        (json!({"epochs": 0}), "epochs"),
        (json!({"k": 99}), "k"),
        (json!({"ensemble": 100}), "ensemble"),
        (json!({"epoch": 2}), "epoch"),
    ] {
        assert_error(&post(&tp, &body).await, 400, "invalid_value", Some(field));
    }
    assert_error(
        &post(&url("/v1/collections/nope/train-policy"), &json!({})).await,
        404,
        "collection_not_found",
        Some("collection"),
    );

    let (st, job) = post(&tp, &json!({"epochs": 4, "ensemble": 1, "seed": 1})).await;
    assert_eq!(
        (st, job["kind"].as_str()),
        (202, Some("train_policy")),
        "{job}"
    );
    let job_url = url(&format!("/v1/collections/bx/train-policy/{}", job["id"]));
    let done = wait_job_at(&job_url).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let id = done["result"]["policy"].as_str().unwrap().to_string();
    let path = std::path::PathBuf::from(done["result"]["path"].as_str().unwrap());
    assert!(path.starts_with(dir.path()) && path.exists(), "{done}");
    assert!(path.parent().unwrap().ends_with("models"), "{done}");
    assert_eq!(done["result"]["config"]["epochs"], 4);
    for rules in ["paper", "improved"] {
        assert!(done["result"]["mln_weights"][rules]["weight"].is_number());
    }
    // The job is a policy job of this collection, not a projector's.
    assert_error(
        &get(&url(&format!("/v1/collections/bx/train/{}", job["id"]))).await,
        404,
        "job_not_found",
        Some("job"),
    );

    // The server's default now drives with the newest policy, reading its own k neighbours.
    let learned = format!("learned:{id}");
    for extra in [json!({}), json!({"policy": id}), json!({"mllm": "learned"})] {
        let (st, r) = post(&url("/v1/collections/bx/drive"), &drive_body(extra.clone())).await;
        assert_eq!(st, 200, "{extra}: {r}");
        assert_eq!(r["trace"]["mllm"].as_str(), Some(learned.as_str()), "{r}");
        assert_eq!(
            r["trace"]["retrieved_ids"].as_array().map(Vec::len),
            Some(8),
            "the policy's own k: {r}"
        );
        assert!(r["trace"]["combined"]["world"].is_array(), "{r}");
        assert!(!r["action"].as_str().unwrap_or("").is_empty(), "{r}");
    }
    for (extra, status, code) in [
        (json!({"policy": "nope"}), 400, "unknown_policy"),
        (json!({"policy": "../x"}), 400, "invalid_value"),
        (
            json!({"mllm": "retrieval", "policy": id}),
            400,
            "invalid_value",
        ),
    ] {
        let r = post(&url("/v1/collections/bx/drive"), &drive_body(extra)).await;
        assert_error(&r, status, code, Some("policy"));
    }
    // A request cannot pick the OpenAI endpoint (or anything else).
    let r = post(
        &url("/v1/collections/bx/drive"),
        &drive_body(json!({"mllm": "openai"})),
    )
    .await;
    assert_error(&r, 400, "invalid_value", Some("mllm"));
    drop(server);

    // The CLI drives with the policy the REST job saved.
    let r = run_json(&[
        "drive",
        "--data",
        data,
        "--collection",
        "bx",
        "--bddx-real",
        repo()
            .join("examples/data/bddx-real-excerpt-dev.jsonl")
            .to_str()
            .unwrap(),
        "--limit",
        "1",
        "--mllm",
        "learned",
        "--policy",
        &id,
        "--json",
    ]);
    assert_eq!(r["mllm"].as_str(), Some(learned.as_str()), "{r}");
    assert_eq!(r["results"].as_array().map(Vec::len), Some(1), "{r}");
}
