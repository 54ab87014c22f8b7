//! Dropping collections and aliases end to end.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use common::*;
use serde_json::{json, Value};

async fn create(s: &TestServer, name: &str, rows: usize) {
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": name, "schema": "bddx"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    if rows > 0 {
        let exps: Vec<Value> = (0..rows)
            .map(|i| exp(&format!("{name}-{i}"), i as f64 * 0.5, &["HCSStop"], "v"))
            .collect();
        let r = post(
            &s.url(&format!("/v1/collections/{name}/experiences")),
            &json!({ "experiences": exps }),
        )
        .await;
        assert_eq!(r.0, 200, "{}", r.1);
    }
}

async fn put_alias(s: &TestServer, alias: &str, body: &Value) -> (u16, Value) {
    put(&s.url(&format!("/v1/aliases/{alias}")), body).await
}

fn query() -> Value {
    json!({"control": exp("q", 1.0, &[], "")["control"], "predicates": ["HCSStop"], "k": 5})
}

#[tokio::test]
async fn drop_removes_the_collection_and_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    create(&s, "bx", 20).await;
    assert!(dir.path().join("collections/bx").exists());
    let (st, r) = delete(&s.url("/v1/collections/bx")).await;
    assert_eq!((st, &r), (200, &json!({"dropped": "bx"})));
    assert_error(
        &get(&s.url("/v1/collections/bx")).await,
        404,
        "collection_not_found",
        None,
    );
    assert_error(
        &post(&s.url("/v1/collections/bx/query"), &query()).await,
        404,
        "collection_not_found",
        None,
    );
    assert!(!dir.path().join("collections/bx").exists());
    assert!(!dir.path().join("collections/bx.dropping").exists());
    assert_eq!(
        get(&s.url("/v1/collections")).await.1["collections"],
        json!([])
    );
    // Unknown names, twice-dropped ones and bad names are 404.
    assert_error(
        &delete(&s.url("/v1/collections/bx")).await,
        404,
        "collection_not_found",
        None,
    );
    assert_error(
        &delete(&s.url("/v1/collections/no%20such")).await,
        404,
        "collection_not_found",
        None,
    );
    // The name is free again, and the new collection starts empty.
    create(&s, "bx", 0).await;
    assert_eq!(get(&s.url("/v1/collections/bx")).await.1["experiences"], 0);
    s.stop().await;
    // After a restart the dropped data stays gone.
    let s = TestServer::start(dir.path()).await;
    assert_eq!(get(&s.url("/v1/collections/bx")).await.1["experiences"], 0);
}

#[tokio::test]
async fn aliases_name_collections_and_guard_their_drop() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    create(&s, "bx1", 10).await;
    create(&s, "bx2", 12).await;
    let (st, r) = put_alias(&s, "live", &json!({"collection": "bx1"})).await;
    assert_eq!(st, 200, "{r}");
    assert_eq!(
        r,
        json!({"alias": "live", "collection": "bx1", "previous": null})
    );
    // Every collection route takes the alias.
    assert_eq!(get(&s.url("/v1/collections/live")).await.1["name"], "bx1");
    let (st, e) = get(&s.url("/v1/collections/live/experiences/bx1-3")).await;
    assert_eq!(st, 200, "{e}");
    let (st, q) = post(&s.url("/v1/collections/live/query"), &query()).await;
    assert_eq!(st, 200, "{q}");
    assert!(q["hits"][0]["id"].as_str().unwrap().starts_with("bx1-"));
    let r = post(
        &s.url("/v1/collections/live/experiences"),
        &json!({"experiences": [exp("via-alias", 2.0, &[], "v")]}),
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    assert_eq!(
        get(&s.url("/v1/collections/bx1")).await.1["experiences"],
        11
    );

    // Dropping a collection an alias names is refused and says which alias.
    let r = delete(&s.url("/v1/collections/bx1")).await;
    assert_error(&r, 409, "collection_aliased", Some("collection"));
    assert!(
        r.1["error"]["message"].as_str().unwrap().contains("live"),
        "{}",
        r.1
    );
    assert_eq!(
        get(&s.url("/v1/collections/bx1")).await.1["experiences"],
        11
    );

    // An alias is not dropped as if it were its collection.
    assert_error(
        &delete(&s.url("/v1/collections/live")).await,
        409,
        "collection_is_alias",
        Some("collection"),
    );
    // Moving the alias answers what it named before; the old collection can then go.
    let (st, r) = put_alias(&s, "live", &json!({"collection": "bx2"})).await;
    assert_eq!(st, 200);
    assert_eq!(r["previous"], "bx1");
    assert_eq!(get(&s.url("/v1/collections/live")).await.1["name"], "bx2");
    assert_eq!(delete(&s.url("/v1/collections/bx1")).await.0, 200);
    let (_, list) = get(&s.url("/v1/aliases")).await;
    assert_eq!(
        list,
        json!({"aliases": [{"alias": "live", "collection": "bx2"}]})
    );

    // Bad alias requests: each a specific 4xx, nothing changed.
    assert_error(
        &put_alias(&s, "live", &json!({"collection": "nope"})).await,
        404,
        "collection_not_found",
        Some("collection"),
    );
    assert_error(
        &put_alias(&s, "bx2", &json!({"collection": "bx2"})).await,
        409,
        "alias_shadows_collection",
        Some("alias"),
    );
    assert_error(
        &put_alias(&s, "a.b", &json!({"collection": "bx2"})).await,
        400,
        "invalid_name",
        Some("alias"),
    );
    assert_error(
        &put_alias(&s, "x", &json!({"collection": "bx2", "extra": 1})).await,
        400,
        "unknown_field",
        None,
    );
    assert_error(
        &put_alias(&s, "x", &json!({})).await,
        400,
        "missing_field",
        Some("collection"),
    );
    assert_error(
        &delete(&s.url("/v1/aliases/nope")).await,
        404,
        "alias_not_found",
        Some("alias"),
    );
    // A collection may not take an alias's name.
    assert_error(
        &post(
            &s.url("/v1/collections"),
            &json!({"name": "live", "schema": "bddx"}),
        )
        .await,
        409,
        "collection_exists",
        None,
    );
    assert_eq!(get(&s.url("/v1/aliases")).await.1, list);

    // Aliases survive a restart.
    s.stop().await;
    let s = TestServer::start(dir.path()).await;
    assert_eq!(get(&s.url("/v1/collections/live")).await.1["name"], "bx2");
    let (st, r) = delete(&s.url("/v1/aliases/live")).await;
    assert_eq!(
        (st, r),
        (200, json!({"alias": "live", "collection": "bx2"}))
    );
    assert_error(
        &get(&s.url("/v1/collections/live")).await,
        404,
        "collection_not_found",
        None,
    );
    assert_eq!(delete(&s.url("/v1/collections/bx2")).await.0, 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn queries_through_an_alias_switch_at_once_while_they_run() {
    let dir = tempfile::tempdir().unwrap();
    let s = Arc::new(TestServer::start(dir.path()).await);
    create(&s, "old", 50).await;
    create(&s, "new", 50).await;
    assert_eq!(
        put_alias(&s, "live", &json!({"collection": "old"})).await.0,
        200
    );
    let switched = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let mut readers = Vec::new();
    for _ in 0..4 {
        let (s, switched, stop) = (s.clone(), switched.clone(), stop.clone());
        readers.push(tokio::spawn(async move {
            let (mut old, mut new) = (0, 0);
            while !stop.load(Ordering::SeqCst) {
                // Read before sending: a query sent after the switch answered must see `new`.
                let after_switch = switched.load(Ordering::SeqCst);
                let (st, r) = post(&s.url("/v1/collections/live/query"), &query()).await;
                assert_eq!(st, 200, "{r}");
                let prefixes: Vec<&str> = r["hits"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|h| h["id"].as_str().unwrap().split('-').next().unwrap())
                    .collect();
                assert_eq!(prefixes.len(), 5);
                // One answer never mixes the two collections.
                assert!(prefixes.iter().all(|p| *p == prefixes[0]), "{prefixes:?}");
                if prefixes[0] == "old" {
                    assert!(
                        !after_switch,
                        "a query sent after the switch saw the old collection"
                    );
                    old += 1;
                } else {
                    new += 1;
                }
            }
            (old, new)
        }));
    }
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    assert_eq!(
        put_alias(&s, "live", &json!({"collection": "new"})).await.0,
        200
    );
    switched.store(true, Ordering::SeqCst);
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    stop.store(true, Ordering::SeqCst);
    let (mut old, mut new) = (0, 0);
    for r in readers {
        let (o, n) = r.await.unwrap();
        old += o;
        new += n;
    }
    assert!(old > 0 && new > 0, "old {old}, new {new}");
}

#[test]
fn cli_drop() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().to_str().unwrap();
    run_json(&["create", "--data", data, "--collection", "bx", "--json"]);
    let r = run_json(&["drop", "--data", data, "bx", "--json"]);
    assert_eq!(r, json!({"dropped": "bx"}));
    assert!(!dir.path().join("collections/bx").exists());
    let out = std::process::Command::new(BIN)
        .args(["drop", "--data", data, "bx"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("does not exist"));
}
