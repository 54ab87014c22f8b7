//! API keys over HTTP: every route class (open probes, reads, writes) with no key, a wrong key,
//! the read-only key and the full-access key, in both header forms; a read-only key changes
//! nothing; and the refusal to serve a non-loopback address open.

mod common;

use common::{exp, TestServer};
use safeauto_db::http::{ApiKey, ApiKeys, ServerConfig};
use serde_json::{json, Value};

const FULL: &str = "full-access-key-0123";
const RO: &str = "read-only-key-4567";

#[derive(Clone, Copy, Debug)]
enum Key {
    None,
    Header(&'static str),
    Bearer(&'static str),
}

fn keys() -> ApiKeys {
    let full: ApiKey = FULL.parse().unwrap();
    let ro: ApiKey = RO.parse().unwrap();
    ApiKeys::new(Some(&full), Some(&ro)).unwrap()
}

async fn send(method: &str, url: &str, key: Key, body: Option<&Value>) -> (u16, Value) {
    let m = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
    let mut r = reqwest::Client::new().request(m, url);
    r = match key {
        Key::None => r,
        Key::Header(k) => r.header("api-key", k),
        Key::Bearer(k) => r.header("authorization", format!("Bearer {k}")),
    };
    if let Some(b) = body {
        r = r.json(b);
    }
    let resp = r.send().await.expect("send");
    let status = resp.status().as_u16();
    (status, resp.json().await.unwrap_or(Value::Null))
}

/// A keyed server with collection `bx` holding three experiences.
async fn server() -> (tempfile::TempDir, TestServer) {
    let dir = tempfile::tempdir().unwrap();
    let cfg = ServerConfig {
        keys: keys(),
        ..ServerConfig::default()
    };
    let s = TestServer::start_with(dir.path(), cfg).await;
    let create = json!({"name": "bx", "schema": "bddx"});
    let r = send(
        "POST",
        &s.url("/v1/collections"),
        Key::Header(FULL),
        Some(&create),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    let batch = json!({"experiences": [
        exp("a", 1.0, &["HCSKeep"], "v1"),
        exp("b", 2.0, &["SolidRedLight"], "v2"),
        exp("c", 3.0, &["HCSStop"], "v3"),
    ]});
    let r = send(
        "POST",
        &s.url("/v1/collections/bx/experiences"),
        Key::Bearer(FULL),
        Some(&batch),
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    (dir, s)
}

fn control() -> Vec<f64> {
    (0..28).map(|i| 1.0 + 0.1 * i as f64).collect()
}

/// Routes that only read: (method, path, body).
fn reads() -> Vec<(&'static str, &'static str, Option<Value>)> {
    let q = json!({"control": control(), "k": 2, "exact": true});
    vec![
        ("GET", "/v1/collections", None),
        ("GET", "/v1/collections/bx", None),
        ("GET", "/v1/collections/bx/experiences/a", None),
        ("GET", "/v1/collections/bx/export", None),
        ("GET", "/v1/jobs", None),
        ("GET", "/v1/aliases", None),
        ("GET", "/v1/collections/bx/snapshots", None),
        (
            "POST",
            "/v1/collections/bx/experiences/get",
            Some(json!({"ids": ["a"]})),
        ),
        (
            "POST",
            "/v1/collections/bx/experiences/scroll",
            Some(json!({"limit": 2})),
        ),
        (
            "POST",
            "/v1/collections/bx/experiences/count",
            Some(json!({})),
        ),
        ("GET", "/metrics", None),
        ("GET", "/openapi.json", None),
        ("POST", "/v1/collections/bx/query", Some(q.clone())),
        (
            "POST",
            "/v1/collections/bx/query/batch",
            Some(json!({"queries": [q.clone(), q]})),
        ),
        (
            "POST",
            "/v1/collections/bx/verify",
            Some(
                json!({"mllm_actions": ["Accelerate"], "predicates": ["SolidRedLight"], "rules": "paper"}),
            ),
        ),
        (
            "POST",
            "/v1/collections/bx/prompt",
            Some(json!({"id": "q", "control": control(), "k": 1})),
        ),
    ]
}

/// Routes that change data or start work.
fn writes() -> Vec<(&'static str, &'static str, Option<Value>)> {
    vec![
        (
            "POST",
            "/v1/collections",
            Some(json!({"name": "bx2", "schema": "bddx"})),
        ),
        (
            "POST",
            "/v1/collections/bx/experiences",
            Some(json!({"experiences": [exp("d", 4.0, &[], "v4")]})),
        ),
        ("DELETE", "/v1/collections/bx/experiences/a", None),
        ("POST", "/v1/collections/bx/compact", Some(json!({}))),
        ("POST", "/v1/collections/bx/index", Some(json!({}))),
        ("POST", "/v1/collections/bx/train", Some(json!({}))),
        ("POST", "/v1/collections/bx/train-policy", Some(json!({}))),
        (
            "PUT",
            "/v1/collections/bx/embedder",
            Some(json!({"model": "baseline"})),
        ),
        (
            "POST",
            "/v1/collections/bx/drive",
            Some(json!({"id": "q", "control": control()})),
        ),
        ("DELETE", "/v1/jobs/1", None),
        (
            "POST",
            "/v1/collections/bx/experiences/delete",
            Some(json!({"ids": ["a"]})),
        ),
        ("POST", "/v1/collections/bx/snapshots", Some(json!({}))),
        // A download is a whole copy of the collection (a backup), not a read.
        ("GET", "/v1/collections/bx/snapshots/s1", None),
        ("PUT", "/v1/aliases/live", Some(json!({"collection": "bx"}))),
        (
            "PUT",
            "/v1/collections/bx/payload-index",
            Some(json!({"field": "video_id", "type": "keyword"})),
        ),
        ("DELETE", "/v1/collections/bx", None),
        // Not a route (yet): an unknown write is guarded as a write.
        ("POST", "/v1/collections/bx/something-new", Some(json!({}))),
    ]
}

#[tokio::test]
async fn probes_are_open_and_everything_else_needs_a_key() {
    let (_d, s) = server().await;
    for p in ["/healthz", "/livez", "/readyz"] {
        let (st, v) = send("GET", &s.url(p), Key::None, None).await;
        assert_eq!(st, 200, "{p}: {v}");
    }
    let all = reads().into_iter().chain(writes());
    for (m, p, body) in all {
        for key in [Key::None, Key::Header("wrong"), Key::Bearer("wrong")] {
            let r = send(m, &s.url(p), key, body.as_ref()).await;
            common::assert_error(&r, 401, "unauthorized", Some("api-key"));
            assert!(
                !r.1.to_string().contains(FULL) && !r.1.to_string().contains(RO),
                "{m} {p}: the answer names a key: {}",
                r.1
            );
        }
    }
    // An unknown path needs a key too; with one it is the 404 envelope.
    let r = send("GET", &s.url("/nope"), Key::None, None).await;
    common::assert_error(&r, 401, "unauthorized", None);
    let r = send("GET", &s.url("/nope"), Key::Header(RO), None).await;
    common::assert_error(&r, 404, "route_not_found", None);
    // `Basic` is not a scheme this server takes.
    let r = reqwest::Client::new()
        .get(s.url("/v1/collections"))
        .header("authorization", format!("Basic {FULL}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    assert!(r.headers().contains_key("www-authenticate"));
    s.stop().await;
}

#[tokio::test]
async fn the_read_only_key_reads_like_the_full_key_and_writes_nothing() {
    let (_d, s) = server().await;
    for (m, p, body) in reads() {
        let ro = send(m, &s.url(p), Key::Header(RO), body.as_ref()).await;
        let full = send(m, &s.url(p), Key::Bearer(FULL), body.as_ref()).await;
        assert!(ro.0 != 401 && ro.0 != 403, "{m} {p}: {} {}", ro.0, ro.1);
        assert_eq!(ro.0, full.0, "{m} {p}: {} vs {}", ro.1, full.1);
        if !p.ends_with("/prompt") && p != "/metrics" && p != "/openapi.json" {
            assert_eq!(ro.0, 200, "{m} {p}: {}", ro.1);
        }
        if p.ends_with("/query") {
            // Same hits (took_ms differs between the two calls).
            assert_eq!(ro.1["hits"], full.1["hits"]);
            assert_eq!(ro.1["hits"].as_array().map(Vec::len), Some(2));
        }
    }
    for (m, p, body) in writes() {
        for key in [Key::Header(RO), Key::Bearer(RO)] {
            let r = send(m, &s.url(p), key, body.as_ref()).await;
            common::assert_error(&r, 403, "forbidden", Some("api-key"));
        }
    }
    // Nothing the read-only key sent was written.
    let (st, info) = send("GET", &s.url("/v1/collections/bx"), Key::Header(RO), None).await;
    assert_eq!(st, 200);
    assert_eq!(info["experiences"], 3, "{info}");
    let (_, list) = send("GET", &s.url("/v1/collections"), Key::Header(RO), None).await;
    assert!(!list.to_string().contains("bx2"), "{list}");
    let (_, jobs) = send("GET", &s.url("/v1/jobs"), Key::Header(RO), None).await;
    assert_eq!(jobs["jobs"].as_array().map(Vec::len), Some(0), "{jobs}");
    // The full key writes, in either header form.
    let r = send(
        "DELETE",
        &s.url("/v1/collections/bx/experiences/a"),
        Key::Header(FULL),
        None,
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    let r = send(
        "POST",
        &s.url("/v1/collections/bx/compact"),
        Key::Bearer(FULL),
        Some(&json!({})),
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    let (_, info) = send("GET", &s.url("/v1/collections/bx"), Key::Bearer(FULL), None).await;
    assert_eq!(info["experiences"], 2, "{info}");
    s.stop().await;
}

#[tokio::test]
async fn a_non_loopback_address_is_refused_without_keys() {
    let dir = tempfile::tempdir().unwrap();
    let svc = std::sync::Arc::new(safeauto_db::data::open(dir.path()).unwrap());
    let public: std::net::SocketAddr = "0.0.0.0:0".parse().unwrap();
    let e = safeauto_db::http::start(svc.clone(), public, ServerConfig::default())
        .await
        .err()
        .expect("an open public bind was accepted");
    assert_eq!(e.kind(), std::io::ErrorKind::PermissionDenied);
    assert!(e.to_string().contains("--allow-unauthenticated"), "{e}");
    for cfg in [
        ServerConfig {
            keys: keys(),
            ..ServerConfig::default()
        },
        ServerConfig {
            allow_unauthenticated: true,
            ..ServerConfig::default()
        },
    ] {
        let running = safeauto_db::http::start(svc.clone(), public, cfg)
            .await
            .expect("bind with keys or consent");
        running.stop().await.unwrap();
    }
}

#[test]
fn serve_refuses_a_public_address_without_keys_and_says_how_to_fix_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(common::BIN)
        .args(["serve", "--addr", "0.0.0.0:0", "--data"])
        .arg(dir.path())
        .env_remove("SAFEAUTO_API_KEY")
        .env_remove("SAFEAUTO_ALLOW_UNAUTHENTICATED")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--api-key") && err.contains("--allow-unauthenticated"),
        "{err}"
    );
    // A read-only key alone is a configuration error, not a server nobody can write to.
    let out = std::process::Command::new(common::BIN)
        .args(["serve", "--read-only-api-key", "ro-only", "--data"])
        .arg(dir.path())
        .env_remove("SAFEAUTO_API_KEY")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("needs a full-access key"), "{err}");
    assert!(!err.contains("ro-only"), "the key was printed: {err}");
}
