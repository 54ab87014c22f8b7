//! A collection whose files are damaged is closed and reported while the others serve: the
//! list shows its state, error and file (relative to the data directory), its routes answer
//! 503 with that error, and `/readyz` names it.

mod common;

use common::*;
use serde_json::{json, Value};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_corrupt_collection_is_listed_and_503_while_the_others_serve() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    for name in ["bad", "good"] {
        let r = post(
            &s.url("/v1/collections"),
            &json!({"name": name, "schema": "bddx"}),
        )
        .await;
        assert_eq!(r.0, 201, "{}", r.1);
        for b in 0..3 {
            let rows: Vec<Value> = (0..10)
                .map(|i| exp(&format!("{b}-{i}"), i as f64, &["HCSKeep"], "v"))
                .collect();
            let r = post(
                &s.url(&format!("/v1/collections/{name}/experiences")),
                &json!({ "experiences": rows }),
            )
            .await;
            assert_eq!(r.0, 200, "{}", r.1);
        }
    }
    assert_eq!(get(&s.url("/readyz")).await.0, 200);
    s.stop().await;

    // One flipped byte in the first record of the log, with intact records after it.
    let log = std::fs::read_dir(dir.path().join("collections/bad"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with("wal-"))
        .expect("a log file");
    let log_rel = format!(
        "collections/bad/{}",
        log.file_name().unwrap().to_string_lossy()
    );
    let mut b = std::fs::read(&log).unwrap();
    b[30] ^= 0x08;
    std::fs::write(&log, &b).unwrap();

    let s = TestServer::start(dir.path()).await;
    let root = dir.path().to_string_lossy().to_string();
    let (st, list) = get(&s.url("/v1/collections")).await;
    assert_eq!(st, 200);
    assert_eq!(list["collections"], json!(["bad", "good"]), "{list}");
    let bad = &list["status"][0];
    assert_eq!(bad["state"], "corrupt", "{list}");
    assert_eq!(bad["file"], log_rel.as_str(), "{list}");
    assert!(
        bad["error"].as_str().is_some_and(|e| !e.is_empty()),
        "{list}"
    );
    assert_eq!(list["status"][1]["state"], "open", "{list}");

    for r in [
        get(&s.url("/v1/collections/bad")).await,
        post(
            &s.url("/v1/collections/bad/query"),
            &json!({"predicates": ["HCSKeep"]}),
        )
        .await,
        post(
            &s.url("/v1/collections/bad/experiences"),
            &json!({"experiences": [exp("n", 1.0, &[], "v")]}),
        )
        .await,
    ] {
        assert_error(&r, 503, "collection_unavailable", Some("collection"));
        let msg = r.1["error"]["message"].as_str().unwrap();
        assert!(msg.contains(&log_rel), "{msg}");
        assert!(!msg.contains(&root), "a server path in {msg}");
    }
    // The healthy one reads and writes.
    let (st, info) = get(&s.url("/v1/collections/good")).await;
    assert_eq!(
        (st, info["experiences"].as_u64()),
        (200, Some(30)),
        "{info}"
    );
    let r = post(
        &s.url("/v1/collections/good/query"),
        &json!({"control": (0..28).map(|i| i as f64 * 0.1).collect::<Vec<_>>(), "k": 3}),
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    assert_eq!(r.1["hits"].as_array().unwrap().len(), 3);
    let r = post(
        &s.url("/v1/collections/good/experiences"),
        &json!({"experiences": [exp("n", 1.0, &[], "v")]}),
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);

    let (st, ready) = get(&s.url("/readyz")).await;
    assert_eq!(st, 503, "{ready}");
    assert_eq!(ready["status"], "degraded");
    assert_eq!(ready["failed"][0]["name"], "bad", "{ready}");
    assert_eq!(ready["failed"][0]["state"], "corrupt", "{ready}");
    assert!(!ready.to_string().contains(&root), "{ready}");
    // Liveness is not readiness: the process is fine.
    assert_eq!(get(&s.url("/healthz")).await.0, 200);
    s.stop().await;
}
