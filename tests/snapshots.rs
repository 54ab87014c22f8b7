//! Snapshots end to end: taken while writes go on, downloaded, uploaded into a new collection;
//! damaged uploads restore nothing.

mod common;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use common::*;
use serde_json::{json, Value};

fn batch_of(prefix: &str, n: usize, speed: f64) -> Value {
    let exps: Vec<Value> = (0..n)
        .map(|j| {
            let preds: &[&str] = if j % 3 == 0 {
                &["HCSStop"]
            } else {
                &["HCSKeep"]
            };
            exp(
                &format!("{prefix}-{j}"),
                speed + j as f64 * 0.37,
                preds,
                &format!("vid-{prefix}"),
            )
        })
        .collect();
    json!({ "experiences": exps })
}

async fn setup() -> (tempfile::TempDir, TestServer) {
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

async fn download(s: &TestServer, c: &str, name: &str) -> Vec<u8> {
    let r = reqwest::get(s.url(&format!("/v1/collections/{c}/snapshots/{name}")))
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(r.headers()["content-type"], "application/x-tar");
    r.bytes().await.unwrap().to_vec()
}

async fn upload(s: &TestServer, path: &str, tar: Vec<u8>) -> (u16, Value) {
    post_raw(&s.url(path), tar, "application/x-tar").await
}

/// Every live experience of a collection, by id.
fn rows(s: &TestServer, c: &str) -> BTreeMap<String, safeauto_storage::Experience> {
    let coll = s.svc.collection(c).unwrap();
    let st = coll.store().read();
    let out = st
        .live()
        .map(|(_, r)| (r.id().to_string(), r.to_experience()))
        .collect();
    out
}

async fn query_ids(s: &TestServer, c: &str, speed: f64) -> Vec<(String, f64)> {
    let body =
        json!({"control": exp("q", speed, &[], "")["control"], "predicates": ["HCSStop"], "k": 10});
    let (st, r) = post(&s.url(&format!("/v1/collections/{c}/query")), &body).await;
    assert_eq!(st, 200, "{r}");
    r["hits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| {
            (
                h["id"].as_str().unwrap().to_string(),
                h["score"].as_f64().unwrap(),
            )
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_snapshot_under_ingest_restores_every_write_acknowledged_before_its_cut() {
    let (_d, s) = setup().await;
    let url = s.url("/v1/collections/bx/experiences");
    assert_eq!(post(&url, &batch_of("init", 200, 1.0)).await.0, 200);
    // Part of the data in a segment, part in the log.
    assert_eq!(
        post(&s.url("/v1/collections/bx/compact"), &json!({}))
            .await
            .0,
        200
    );
    assert_eq!(post(&url, &batch_of("tail", 50, 3.0)).await.0, 200);

    // One writer, batch after batch: batch i is sent only once batch i-1 was acknowledged.
    let stop = Arc::new(AtomicBool::new(false));
    let acked = Arc::new(AtomicUsize::new(0));
    let writer = {
        let (stop, acked, url) = (stop.clone(), acked.clone(), url.clone());
        tokio::spawn(async move {
            let mut i = 0;
            while !stop.load(Ordering::SeqCst) || i < 5 {
                let (st, r) = post(&url, &batch_of(&format!("w{i}"), 20, 5.0 + i as f64)).await;
                assert_eq!(st, 200, "{r}");
                i += 1;
                acked.store(i, Ordering::SeqCst);
            }
            i
        })
    };
    while acked.load(Ordering::SeqCst) < 5 {
        tokio::time::sleep(std::time::Duration::from_millis(2)).await;
    }
    let before = acked.load(Ordering::SeqCst);
    let (st, info) = post(&s.url("/v1/collections/bx/snapshots"), &json!({})).await;
    assert_eq!(st, 201, "{info}");
    // Batches sent from here on come after the cut.
    let after = acked.load(Ordering::SeqCst) + 1;
    stop.store(true, Ordering::SeqCst);
    let written = writer.await.unwrap();
    assert!(written >= after);

    let name = info["name"].as_str().unwrap();
    let (st, list) = get(&s.url("/v1/collections/bx/snapshots")).await;
    assert_eq!(st, 200);
    assert_eq!(list["snapshots"][0]["name"], name);
    assert_eq!(list["snapshots"][0]["lsn"], info["lsn"]);
    let tar = download(&s, "bx", name).await;
    assert_eq!(tar.len() as u64, info["size"].as_u64().unwrap());

    let (st, restored) = upload(&s, "/v1/collections/bx/snapshots/upload?name=bx2", tar).await;
    assert_eq!(st, 201, "{restored}");
    assert_eq!(restored["lsn"], info["lsn"]);
    assert_eq!(restored["from"], "bx");

    // The restored collection holds the writes of batches 0..p for one p: every batch
    // acknowledged before the snapshot was asked for, none sent after it answered, and no
    // batch in part. Each row is identical to the original's.
    let orig = rows(&s, "bx");
    let got = rows(&s, "bx2");
    let batches = (0..written)
        .filter(|i| got.contains_key(&format!("w{i}-0")))
        .count();
    assert!(
        batches >= before && batches < after,
        "{batches} batches restored; {before} were acknowledged before the snapshot, {after} sent after it"
    );
    let mut expected: Vec<String> = (0..200)
        .map(|j| format!("init-{j}"))
        .chain((0..50).map(|j| format!("tail-{j}")))
        .chain((0..batches).flat_map(|i| (0..20).map(move |j| format!("w{i}-{j}"))))
        .collect();
    expected.sort();
    assert_eq!(got.keys().cloned().collect::<Vec<_>>(), expected);
    for (id, e) in &got {
        assert_eq!(Some(e), orig.get(id), "{id} differs");
    }
    let (_, info2) = get(&s.url("/v1/collections/bx2")).await;
    assert_eq!(
        info2["experiences"].as_u64().unwrap() as usize,
        expected.len()
    );
    assert_eq!(info2["last_lsn"], info["lsn"]);

    // With writes stopped, a snapshot answers queries exactly as its collection does.
    let (st, quiet) = post(&s.url("/v1/collections/bx/snapshots"), &json!({})).await;
    assert_eq!(st, 201, "{quiet}");
    let tar = download(&s, "bx", quiet["name"].as_str().unwrap()).await;
    let (st, r) = upload(&s, "/v1/collections/bx3/snapshots/upload", tar).await;
    assert_eq!(st, 201, "{r}");
    assert_eq!(r["collection"], "bx3");
    for speed in [1.0, 4.0, 9.0] {
        assert_eq!(
            query_ids(&s, "bx", speed).await,
            query_ids(&s, "bx3", speed).await
        );
    }
    assert_eq!(rows(&s, "bx"), rows(&s, "bx3"));

    // Delete: gone from the listing and the download.
    let (st, _) = delete(&s.url(&format!("/v1/collections/bx/snapshots/{name}"))).await;
    assert_eq!(st, 200);
    assert_error(
        &get(&s.url(&format!("/v1/collections/bx/snapshots/{name}"))).await,
        404,
        "snapshot_not_found",
        Some("snapshot"),
    );
    let (_, list) = get(&s.url("/v1/collections/bx/snapshots")).await;
    assert_eq!(list["snapshots"].as_array().unwrap().len(), 1);
}

#[tokio::test]
async fn the_index_generation_travels_with_the_snapshot() {
    let (_d, s) = setup().await;
    let url = s.url("/v1/collections/bx/experiences");
    assert_eq!(post(&url, &batch_of("a", 300, 1.0)).await.0, 200);
    let (st, job) = post(&s.url("/v1/collections/bx/index"), &json!({})).await;
    assert_eq!(st, 202, "{job}");
    let done = wait_job_at(&s.url(&format!("/v1/jobs/{}", job["id"]))).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(post(&url, &batch_of("b", 10, 2.0)).await.0, 200);
    let (_, info) = post(&s.url("/v1/collections/bx/snapshots"), &json!({})).await;
    let tar = download(&s, "bx", info["name"].as_str().unwrap()).await;
    let (st, r) = upload(&s, "/v1/collections/bx/snapshots/upload?name=copy", tar).await;
    assert_eq!(st, 201, "{r}");
    let (_, a) = get(&s.url("/v1/collections/bx")).await;
    let (_, b) = get(&s.url("/v1/collections/copy")).await;
    assert_eq!(a["index"], b["index"]);
    assert_eq!(b["unindexed"], 10);
    for speed in [1.0, 30.0] {
        assert_eq!(
            query_ids(&s, "bx", speed).await,
            query_ids(&s, "copy", speed).await
        );
    }
}

/// Offset and length of the data of the largest member of a tar.
fn largest_member(tar: &[u8]) -> (usize, usize) {
    let mut a = tar::Archive::new(tar);
    let mut best = (0, 0);
    for e in a.entries().unwrap() {
        let e = e.unwrap();
        let len = e.header().size().unwrap() as usize;
        if len > best.1 {
            best = (e.raw_file_position() as usize, len);
        }
    }
    best
}

fn collections_on_disk(dir: &std::path::Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir.join("collections"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[tokio::test]
async fn a_damaged_snapshot_is_refused_and_restores_nothing() {
    let (d, s) = setup().await;
    let url = s.url("/v1/collections/bx/experiences");
    assert_eq!(post(&url, &batch_of("a", 100, 1.0)).await.0, 200);
    let (_, info) = post(&s.url("/v1/collections/bx/snapshots"), &json!({})).await;
    let tar = download(&s, "bx", info["name"].as_str().unwrap()).await;
    let up = "/v1/collections/bx/snapshots/upload?name=bad";

    // One flipped byte inside a member.
    let (off, len) = largest_member(&tar);
    let mut flipped = tar.clone();
    flipped[off + len / 2] ^= 0x40;
    let r = upload(&s, up, flipped).await;
    assert_error(&r, 400, "invalid_snapshot", Some("body"));
    assert!(
        r.1["error"]["message"]
            .as_str()
            .unwrap()
            .contains("checksum"),
        "{}",
        r.1
    );

    // Cut in the middle, and cut just before the manifest.
    let r = upload(&s, up, tar[..tar.len() / 2].to_vec()).await;
    assert_error(&r, 400, "invalid_snapshot", Some("body"));
    let manifest_at = {
        let mut a = tar::Archive::new(tar.as_slice());
        let last = a.entries().unwrap().last().unwrap().unwrap();
        assert_eq!(last.path().unwrap().to_str(), Some("SNAPSHOT.json"));
        last.raw_header_position() as usize
    };
    let r = upload(&s, up, tar[..manifest_at].to_vec()).await;
    assert_error(&r, 400, "invalid_snapshot", Some("body"));
    assert!(
        r.1["error"]["message"]
            .as_str()
            .unwrap()
            .contains("SNAPSHOT.json"),
        "{}",
        r.1
    );

    // Not a tar at all, and an empty body.
    let r = upload(&s, up, b"hello".repeat(300)).await;
    assert_error(&r, 400, "invalid_snapshot", Some("body"));
    let r = upload(&s, up, Vec::new()).await;
    assert_error(&r, 400, "invalid_snapshot", Some("body"));

    // A member that climbs out of the snapshot.
    let mut evil = tar::Builder::new(Vec::new());
    let mut h = tar::Header::new_gnu();
    let data = b"owned";
    h.as_old_mut().name[..9].copy_from_slice(b"../escape");
    h.set_size(data.len() as u64);
    h.set_mode(0o644);
    h.set_cksum();
    evil.append(&h, &data[..]).unwrap();
    let r = upload(&s, up, evil.into_inner().unwrap()).await;
    assert_error(&r, 400, "invalid_snapshot", Some("body"));
    assert!(!d.path().join("escape").exists());
    assert!(!d.path().join("collections/escape").exists());

    // Nothing was created, nothing was left behind.
    assert_error(
        &get(&s.url("/v1/collections/bad")).await,
        404,
        "collection_not_found",
        None,
    );
    assert_eq!(collections_on_disk(d.path()), ["bx"]);
    let (_, list) = get(&s.url("/v1/collections")).await;
    assert_eq!(list["collections"], json!(["bx"]));

    // The intact tar still restores.
    let (st, r) = upload(&s, up, tar).await;
    assert_eq!(st, 201, "{r}");
    assert_eq!(r["experiences"], 100);
}

#[tokio::test]
async fn bad_snapshot_requests_are_specific_4xx() {
    let (_d, s) = setup().await;
    let (_, info) = post(&s.url("/v1/collections/bx/snapshots"), &json!({})).await;
    let tar = download(&s, "bx", info["name"].as_str().unwrap()).await;
    assert_error(
        &get(&s.url("/v1/collections/bx/snapshots/no-such")).await,
        404,
        "snapshot_not_found",
        Some("snapshot"),
    );
    assert_error(
        &get(&s.url("/v1/collections/bx/snapshots/a.tar")).await,
        400,
        "invalid_name",
        Some("snapshot"),
    );
    assert_error(
        &get(&s.url("/v1/collections/bx/snapshots/..%2F..%2FLOCK")).await,
        400,
        "invalid_name",
        Some("snapshot"),
    );
    assert_error(
        &delete(&s.url("/v1/collections/bx/snapshots/no-such")).await,
        404,
        "snapshot_not_found",
        Some("snapshot"),
    );
    assert_error(
        &post(&s.url("/v1/collections/nope/snapshots"), &json!({})).await,
        404,
        "collection_not_found",
        None,
    );
    assert_error(
        &get(&s.url("/v1/collections/nope/snapshots")).await,
        404,
        "collection_not_found",
        None,
    );
    // Restoring over an existing collection, under a bad name, with the wrong type or query.
    assert_error(
        &upload(&s, "/v1/collections/bx/snapshots/upload", tar.clone()).await,
        409,
        "collection_exists",
        None,
    );
    assert_error(
        &upload(
            &s,
            "/v1/collections/bx/snapshots/upload?name=a%20b",
            tar.clone(),
        )
        .await,
        400,
        "invalid_name",
        Some("name"),
    );
    assert_error(
        &upload(&s, "/v1/collections/bx/snapshots/upload?nam=x", tar.clone()).await,
        400,
        "invalid_query",
        Some("query"),
    );
    assert_error(
        &post_raw(
            &s.url("/v1/collections/bx/snapshots/upload?name=x"),
            tar.clone(),
            "application/json",
        )
        .await,
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    let (_, list) = get(&s.url("/v1/collections")).await;
    assert_eq!(list["collections"], json!(["bx"]));
}

#[test]
fn cli_snapshot_and_restore() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().to_str().unwrap();
    let jsonl = dir.path().join("rows.jsonl");
    let lines: Vec<String> = (0..30)
        .map(|i| exp(&format!("e{i}"), i as f64, &["HCSStop"], "v").to_string())
        .collect();
    std::fs::write(&jsonl, lines.join("\n")).unwrap();
    run_json(&["create", "--data", data, "--collection", "bx", "--json"]);
    run_json(&[
        "ingest",
        "--data",
        data,
        "--collection",
        "bx",
        jsonl.to_str().unwrap(),
        "--json",
    ]);
    let snap = run_json(&["snapshot", "--data", data, "--collection", "bx", "--json"]);
    let path = snap["path"].as_str().unwrap();
    let r = run_json(&[
        "restore", "--data", data, "--from", path, "--name", "bx-copy", "--json",
    ]);
    assert_eq!(r["experiences"], 30);
    assert_eq!(r["lsn"], snap["snapshot"]["lsn"]);
    // A truncated file is refused and creates nothing.
    let bytes = std::fs::read(path).unwrap();
    let cut = dir.path().join("cut.tar");
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let out = std::process::Command::new(BIN)
        .args([
            "restore",
            "--data",
            data,
            "--from",
            cut.to_str().unwrap(),
            "--name",
            "bx-cut",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("damaged"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!dir.path().join("collections/bx-cut").exists());
    assert!(!dir.path().join("collections/bx-cut.restoring").exists());
}

/// An upload spooled by a server that stopped mid-upload is removed when the next one starts;
/// other files there are left alone.
#[tokio::test]
async fn a_stale_upload_is_removed_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let spool = dir.path().join("snapshots").join(".uploads");
    std::fs::create_dir_all(&spool).unwrap();
    std::fs::write(spool.join("upload-abc123.tar"), b"half a tar").unwrap();
    std::fs::write(spool.join("notes.txt"), b"not ours").unwrap();
    let s = TestServer::start(dir.path()).await;
    assert!(!spool.join("upload-abc123.tar").exists());
    assert!(spool.join("notes.txt").exists());
    s.stop().await;
}
