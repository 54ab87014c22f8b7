//! Reads by id and by filter over HTTP: `experiences/get`, `/scroll`, `/count`, `/delete`, and a
//! scroll that walks every live experience exactly once while writers and compactions run.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use common::*;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde_json::{json, Value};

const X: &str = "/v1/collections/bx/experiences";

async fn with_collection(dir: &std::path::Path) -> TestServer {
    let s = TestServer::start(dir).await;
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    s
}

fn ids_of(v: &Value) -> Vec<String> {
    v["experiences"]
        .as_array()
        .unwrap_or_else(|| panic!("no experiences in {v}"))
        .iter()
        .map(|e| e["id"].as_str().unwrap().to_string())
        .collect()
}

/// Every page of a scroll with `body` (plus `limit` and the cursor); the ids in order.
async fn scroll_all(s: &TestServer, body: Value, limit: usize) -> Vec<String> {
    let mut out = Vec::new();
    let mut offset = Value::Null;
    loop {
        let mut b = body.clone();
        b["limit"] = json!(limit);
        b["offset"] = offset;
        let (st, v) = post(&s.url(&format!("{X}/scroll")), &b).await;
        assert_eq!(st, 200, "{v}");
        assert!(v["experiences"].as_array().unwrap().len() <= limit);
        out.extend(ids_of(&v));
        offset = v["next_offset"].clone();
        if offset.is_null() {
            return out;
        }
    }
}

#[tokio::test]
async fn get_scroll_count_and_delete() {
    let dir = tempfile::tempdir().unwrap();
    let s = with_collection(dir.path()).await;
    let rows: Vec<Value> = (0..30)
        .map(|i| {
            let preds: &[&str] = if i % 3 == 0 {
                &["SolidRedLight", "HCSStop"]
            } else {
                &["HCSKeep"]
            };
            exp(&format!("e{i:02}"), i as f64, preds, &format!("v{}", i % 5))
        })
        .collect();
    let r = post(&s.url(X), &json!({ "experiences": rows[..20] })).await;
    assert_eq!(r.0, 200, "{}", r.1);
    let r = post(&s.url("/v1/collections/bx/compact"), &json!({})).await;
    assert_eq!(r.0, 200, "{}", r.1);
    // Half in a segment, half in the memory tail.
    let r = post(&s.url(X), &json!({ "experiences": rows[20..] })).await;
    assert_eq!(r.0, 200, "{}", r.1);

    // get: the order asked, missing ids listed, the shape of GET .../experiences/{id}.
    let (st, v) = post(
        &s.url(&format!("{X}/get")),
        &json!({"ids": ["e25", "nope", "e03"], "with_vectors": true}),
    )
    .await;
    assert_eq!(st, 200, "{v}");
    assert_eq!(ids_of(&v), ["e25", "e03"]);
    assert_eq!(v["missing"], json!(["nope"]));
    let (_, one) = get(&s.url(&format!("{X}/e03"))).await;
    assert_eq!(v["experiences"][1], one, "the same shape as the GET of one");
    let (_, bare) = post(
        &s.url(&format!("{X}/get")),
        &json!({"ids": ["e03"], "with_payload": false}),
    )
    .await;
    let e = bare["experiences"][0].as_object().unwrap();
    let keys: BTreeSet<&str> = e.keys().map(String::as_str).collect();
    assert_eq!(keys, BTreeSet::from(["id", "predicates"]), "{bare}");
    let (_, v) = post(&s.url(&format!("{X}/get")), &json!({"ids": ["e07"]})).await;
    assert!(
        v["experiences"][0].get("control").is_none(),
        "no vectors by default"
    );
    assert_eq!(v["experiences"][0]["payload"]["video_id"], "v2");

    // scroll: id order, every experience once, pages of the limit.
    let all: Vec<String> = (0..30).map(|i| format!("e{i:02}")).collect();
    assert_eq!(scroll_all(&s, json!({}), 7).await, all);
    let red =
        json!({"filter": {"must_have": ["SolidRedLight"], "exclude_payload": {"video_id": "v0"}}});
    let want: Vec<String> = (0..30)
        .filter(|i| i % 3 == 0 && i % 5 != 0)
        .map(|i| format!("e{i:02}"))
        .collect();
    assert_eq!(scroll_all(&s, red.clone(), 2).await, want);
    let (_, v) = post(&s.url(&format!("{X}/scroll")), &json!({"limit": 3})).await;
    assert_eq!(
        (ids_of(&v), &v["next_offset"]),
        (
            vec!["e00".into(), "e01".into(), "e02".into()],
            &json!("e03")
        )
    );
    assert!(v["experiences"][0].get("control").is_none());
    assert_eq!(v["experiences"][0]["text"], "text of e00");

    // count: exact, with and without a filter.
    let (_, v) = post(&s.url(&format!("{X}/count")), &red).await;
    assert_eq!(v, json!({"count": want.len()}));
    let (_, v) = post(&s.url(&format!("{X}/count")), &json!({})).await;
    assert_eq!(v, json!({"count": 30}));

    // delete: by ids (a missing one counts for nothing), then by filter; durable.
    let (st, v) = post(
        &s.url(&format!("{X}/delete")),
        &json!({"ids": ["e01", "e02", "nope"]}),
    )
    .await;
    assert_eq!((st, v), (200, json!({"deleted": 2})));
    let (st, v) = post(&s.url(&format!("{X}/delete")), &red).await;
    assert_eq!((st, v), (200, json!({"deleted": want.len()})));
    let (_, v) = post(&s.url(&format!("{X}/delete")), &red).await;
    assert_eq!(v, json!({"deleted": 0}));
    let left = 30 - 2 - want.len();
    s.stop().await;
    let s = TestServer::start(dir.path()).await;
    let (_, v) = post(&s.url(&format!("{X}/count")), &json!({})).await;
    assert_eq!(v, json!({"count": left}), "the deletes survive a restart");
    let got = scroll_all(&s, json!({}), 1000).await;
    assert!(got
        .iter()
        .all(|id| !want.contains(id) && id != "e01" && id != "e02"));
    assert_eq!(got.len(), left);
    s.stop().await;
}

/// The reads' paths shadow `.../experiences/{id}` for four ids; those still read and delete.
#[tokio::test]
async fn experiences_named_like_the_verbs_are_still_reachable_by_id() {
    let dir = tempfile::tempdir().unwrap();
    let s = with_collection(dir.path()).await;
    let verbs = ["get", "scroll", "count", "delete"];
    let rows: Vec<Value> = verbs.iter().map(|v| exp(v, 1.0, &[], "v")).collect();
    let r = post(&s.url(X), &json!({ "experiences": rows })).await;
    assert_eq!(r.0, 200, "{}", r.1);
    for v in verbs {
        let (st, e) = get(&s.url(&format!("{X}/{v}"))).await;
        assert_eq!((st, e["id"].as_str()), (200, Some(v)), "{e}");
        let (st, e) = delete(&s.url(&format!("{X}/{v}"))).await;
        assert_eq!((st, e), (200, json!({"deleted": v})));
    }
    let (_, v) = post(&s.url(&format!("{X}/count")), &json!({})).await;
    assert_eq!(v, json!({"count": 0}));
    s.stop().await;
}

/// Wait until the counter passes `from`.
async fn passes(n: &AtomicUsize, from: usize) {
    for _ in 0..10_000 {
        if n.load(Ordering::Relaxed) > from {
            return;
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    panic!("the writers stalled");
}

/// A client scrolls (with small pages, and a second one with a filter) while writers upsert
/// experiences the scroll has and has not reached yet, insert new ones, delete others, and the
/// collection is compacted again and again. Every experience live for the whole scroll comes
/// exactly once; no id comes twice; nothing comes that was never written.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn scroll_walks_every_live_experience_once_under_writes_and_compaction() {
    let dir = tempfile::tempdir().unwrap();
    let s = with_collection(dir.path()).await;
    const N: usize = 2000;
    let id = move |i: usize| format!("s{i:05}");
    // Every fourth is deleted during the scroll; a third carry HCSStop, which upserts keep.
    let stop = move |i: usize| i.is_multiple_of(3);
    let row = move |i: usize, speed: f64| {
        let preds: &[&str] = if stop(i) { &["HCSStop"] } else { &["HCSKeep"] };
        exp(&id(i), speed, preds, "v")
    };
    for chunk in (0..N).collect::<Vec<_>>().chunks(500) {
        let rows: Vec<Value> = chunk.iter().map(|&i| row(i, 1.0)).collect();
        let r = post(&s.url(X), &json!({ "experiences": rows })).await;
        assert_eq!(r.0, 200, "{}", r.1);
    }
    let r = post(&s.url("/v1/collections/bx/compact"), &json!({})).await;
    assert_eq!(r.0, 200, "{}", r.1);
    let stable: BTreeSet<String> = (0..N).filter(|i| i % 4 != 0).map(id).collect();
    let stable_stop: BTreeSet<String> = (0..N).filter(|&i| i % 4 != 0 && stop(i)).map(id).collect();

    let done = Arc::new(AtomicBool::new(false));
    let writes = Arc::new(AtomicUsize::new(0));
    let compactions = Arc::new(AtomicUsize::new(0));
    let inserted = Arc::new(parking_lot::Mutex::new(BTreeSet::new()));
    let base = s.base.clone();
    let upserter = {
        let (done, writes, inserted, base) =
            (done.clone(), writes.clone(), inserted.clone(), base.clone());
        tokio::spawn(async move {
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
            let mut k = 0usize;
            while !done.load(Ordering::Relaxed) {
                // Existing experiences anywhere in the id order, and new ids between them.
                let mut rows: Vec<Value> = (0..10)
                    .map(|_| rng.random_range(0..N))
                    .filter(|i| i % 4 != 0)
                    .collect::<BTreeSet<_>>()
                    .into_iter()
                    .map(|i| row(i, rng.random_range(0.0..20.0)))
                    .collect();
                for _ in 0..3 {
                    let new = format!("{}n{k}", id(rng.random_range(0..N)));
                    k += 1;
                    inserted.lock().insert(new.clone());
                    rows.push(exp(&new, 2.0, &["HCSStop"], "n"));
                }
                let r = post(&format!("{base}{X}"), &json!({ "experiences": rows })).await;
                assert_eq!(r.0, 200, "{}", r.1);
                writes.fetch_add(1, Ordering::Relaxed);
            }
        })
    };
    let deleter = {
        let (done, writes, base) = (done.clone(), writes.clone(), base.clone());
        tokio::spawn(async move {
            let mut doomed: Vec<usize> = (0..N).filter(|i| i % 4 == 0).collect();
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(8);
            while !done.load(Ordering::Relaxed) && !doomed.is_empty() {
                let batch: Vec<String> = (0..3.min(doomed.len()))
                    .map(|_| id(doomed.swap_remove(rng.random_range(0..doomed.len()))))
                    .collect();
                let r = post(&format!("{base}{X}/delete"), &json!({ "ids": batch })).await;
                assert_eq!(r.0, 200, "{}", r.1);
                writes.fetch_add(1, Ordering::Relaxed);
            }
        })
    };
    let compactor = {
        let (done, compactions, base) = (done.clone(), compactions.clone(), base.clone());
        tokio::spawn(async move {
            while !done.load(Ordering::Relaxed) {
                let r = post(&format!("{base}/v1/collections/bx/compact"), &json!({})).await;
                assert_eq!(r.0, 200, "{}", r.1);
                compactions.fetch_add(1, Ordering::Relaxed);
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
    };

    // Between two pages at least one write lands, and every eighth page a compaction, however
    // fast or slow the machine.
    let scroll = |body: Value, limit: usize| {
        let (base, writes, compactions) = (base.clone(), writes.clone(), compactions.clone());
        async move {
            let mut pages = 0usize;
            let mut out = Vec::new();
            let mut offset = Value::Null;
            loop {
                let mut b = body.clone();
                b["limit"] = json!(limit);
                b["offset"] = offset;
                let (st, v) = post(&format!("{base}{X}/scroll"), &b).await;
                assert_eq!(st, 200, "{v}");
                out.extend(ids_of(&v));
                offset = v["next_offset"].clone();
                if offset.is_null() {
                    return (out, pages);
                }
                pages += 1;
                passes(&writes, writes.load(Ordering::Relaxed)).await;
                if pages.is_multiple_of(8) {
                    passes(&compactions, compactions.load(Ordering::Relaxed)).await;
                }
            }
        }
    };
    let w0 = writes.load(Ordering::Relaxed);
    let c0 = compactions.load(Ordering::Relaxed);
    let ((plain, pages), (filtered, fpages)) = tokio::join!(
        scroll(json!({}), 25),
        scroll(json!({"filter": {"must_have": ["HCSStop"]}}), 10)
    );
    assert!(pages >= 50 && fpages >= 40, "{pages} and {fpages} pages");
    let (w1, c1) = (
        writes.load(Ordering::Relaxed) - w0,
        compactions.load(Ordering::Relaxed) - c0,
    );
    done.store(true, Ordering::Relaxed);
    for t in [upserter, deleter, compactor] {
        t.await.unwrap();
    }
    assert!(
        w1 >= pages && c1 >= pages / 8,
        "{w1} writes, {c1} compactions during the scroll"
    );

    let universe: BTreeSet<String> = (0..N)
        .map(id)
        .chain(inserted.lock().iter().cloned())
        .collect();
    for (name, got, must) in [
        ("plain", &plain, &stable),
        ("filtered", &filtered, &stable_stop),
    ] {
        let mut times: BTreeMap<&str, usize> = BTreeMap::new();
        for i in got {
            *times.entry(i.as_str()).or_default() += 1;
        }
        let twice: Vec<_> = times.iter().filter(|(_, n)| **n > 1).collect();
        assert!(twice.is_empty(), "{name}: came twice: {twice:?}");
        let missed: Vec<_> = must
            .iter()
            .filter(|i| !times.contains_key(i.as_str()))
            .collect();
        assert!(
            missed.is_empty(),
            "{name}: {} skipped: {missed:?}",
            missed.len()
        );
        let foreign: Vec<_> = got.iter().filter(|i| !universe.contains(*i)).collect();
        assert!(foreign.is_empty(), "{name}: never written: {foreign:?}");
        assert!(got.windows(2).all(|w| w[0] < w[1]), "{name}: in id order");
    }
    s.stop().await;
}

/// `scroll` and `count` from the command line read what the REST routes read.
#[test]
fn cli_scroll_and_count() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("db");
    let data = data.to_str().unwrap();
    let jsonl = dir.path().join("rows.jsonl");
    let lines: Vec<String> = (0..30)
        .map(|i| {
            let preds: &[&str] = if i % 3 == 0 { &["SolidRedLight"] } else { &[] };
            exp(&format!("e{i:02}"), i as f64, preds, "v").to_string()
        })
        .collect();
    std::fs::write(&jsonl, lines.join("\n")).unwrap();
    run_json(&["create", "--data", data, "--collection", "bx", "--json"]);
    let path = jsonl.to_str().unwrap();
    run_json(&[
        "ingest",
        "--data",
        data,
        "--collection",
        "bx",
        path,
        "--json",
    ]);
    let red = r#"{"must": [{"predicate": "SolidRedLight"}]}"#;
    let c = run_json(&["count", "--data", data, "--collection", "bx", "--json"]);
    assert_eq!(c["count"], 30);
    let c = run_json(&[
        "count",
        "--data",
        data,
        "--collection",
        "bx",
        "--filter",
        red,
        "--json",
    ]);
    assert_eq!(c["count"], 10);
    let mut seen = Vec::new();
    let mut offset: Option<String> = None;
    for _ in 0..10 {
        let mut args = vec![
            "scroll",
            "--data",
            data,
            "--collection",
            "bx",
            "--limit",
            "3",
            "--filter",
            red,
            "--json",
        ];
        if let Some(o) = &offset {
            args.extend(["--offset", o.as_str()]);
        }
        let page = run_json(&args);
        for e in page["experiences"].as_array().unwrap() {
            assert_eq!(e["predicates"], json!(["SolidRedLight"]), "{e}");
            seen.push(e["id"].as_str().unwrap().to_string());
        }
        match page["next_offset"].as_str() {
            Some(o) => offset = Some(o.to_string()),
            None => break,
        }
    }
    let want: Vec<String> = (0..30).step_by(3).map(|i| format!("e{i:02}")).collect();
    assert_eq!(seen, want);
    for bad in ["{", r#"{"must": [{"predicate": "Nope"}]}"#] {
        let out = std::process::Command::new(BIN)
            .args([
                "count",
                "--data",
                data,
                "--collection",
                "bx",
                "--filter",
                bad,
            ])
            .output()
            .unwrap();
        assert!(!out.status.success(), "{bad}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("filter"), "{bad}: {err}");
    }
}
