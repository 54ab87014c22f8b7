//! Helpers of the end-to-end tests that need this package: an in-process server on a loopback
//! port, the binary under test, bddx rows. The generic ones come from `safeauto-testing`.

#![allow(dead_code)]

use std::path::Path;
use std::sync::Arc;

use safeauto_collection::Service;
use safeauto_db::http::{RunningServer, ServerConfig};
use serde_json::{json, Value};

// Each test file uses some of these.
#[allow(unused_imports)]
pub use safeauto_testing::workspace_root as repo;
#[allow(unused_imports)]
pub use safeauto_testing::{
    assert_error, bddx_files, delete, get, post, post_raw, put, wait_job_at,
};

pub struct TestServer {
    pub base: String,
    pub svc: Arc<Service>,
    running: Option<RunningServer>,
}

impl TestServer {
    pub async fn start(dir: &Path) -> TestServer {
        Self::start_with_limit(dir, 64 << 20).await
    }

    pub async fn start_with_limit(dir: &Path, max_body: usize) -> TestServer {
        let cfg = ServerConfig {
            max_body,
            ..ServerConfig::default()
        };
        Self::start_with(dir, cfg).await
    }

    pub async fn start_with(dir: &Path, cfg: ServerConfig) -> TestServer {
        let svc = Arc::new(safeauto_db::data::open(dir).expect("open service"));
        let running = safeauto_db::http::start(svc.clone(), "127.0.0.1:0".parse().unwrap(), cfg)
            .await
            .expect("bind");
        TestServer {
            base: running.base_url(),
            svc,
            running: Some(running),
        }
    }

    /// Stop serving and release the collections (so the directory can be reopened).
    pub async fn stop(mut self) {
        if let Some(r) = self.running.take() {
            let _ = r.stop().await;
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }
}

/// Creates collection `bx` (schema bddx) and ingests `data`, which must be accepted.
pub async fn bx_with(s: &TestServer, data: &[Value]) {
    post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    let (st, r) = post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": data}),
    )
    .await;
    assert_eq!(st, 200, "{r}");
}

/// A valid bddx experience: control ramps from `speed`, payload carries a video id.
pub fn exp(id: &str, speed: f64, preds: &[&str], video_id: &str) -> Value {
    let control: Vec<f64> = (0..28).map(|i| speed + 0.1 * i as f64).collect();
    json!({"id": id, "control": control, "predicates": preds, "text": format!("text of {id}"),
           "payload": {"video_id": video_id, "action": format!("action {id}")}})
}

/// The binary under test.
pub const BIN: &str = env!("CARGO_BIN_EXE_safeauto-db");

/// Run the binary with `args`, assert success, and parse its stdout as JSON.
pub fn run_json(args: &[&str]) -> Value {
    safeauto_testing::run_json(BIN, args)
}

/// `safeauto-db import bddx-real FILE --collection bx` into the data directory `data`; the report.
pub fn import_bddx(data: &str, file: &Path) -> Value {
    run_json(&[
        "import",
        "bddx-real",
        "--data",
        data,
        "--collection",
        "bx",
        file.to_str().unwrap(),
        "--json",
    ])
}

/// Spawn the binary's `serve` on a loopback port of its choosing with `extra` flags, and return
/// the child and the base URL (`http://127.0.0.1:PORT`) from the line it prints once listening.
pub fn spawn_serve(data: &Path, extra: &[&str]) -> (std::process::Child, String) {
    safeauto_testing::spawn_serve(BIN, data, extra)
}

/// One filter of each condition kind (match, match.any, range, predicate, has_id, array fields,
/// a nested path, must_not, should, nested groups with `must_have`) over payloads with
/// `weather` (sometimes absent), `n`, `speed`, `tags` (an array) and `next.lane`; `id(i)` names
/// the i-th row, for `has_id`.
pub fn general_filters(id: &dyn Fn(usize) -> String) -> Vec<Value> {
    vec![
        json!({"must": [{"key": "payload.weather", "match": {"value": "rain"}}]}),
        json!({"must": [{"key": "payload.n", "match": {"any": [3, 7, 11, 40]}}]}),
        json!({"must": [{"key": "payload.weather", "match": {"any": ["fog", "sun"]}}]}),
        json!({"must": [{"key": "payload.speed", "range": {"gte": 5.0, "lt": 12.5}}]}),
        json!({"must": [{"key": "payload.n", "range": {"gt": 45}}]}),
        json!({"must": [{"predicate": "SolidRedLight"}]}),
        json!({"must": [{"has_id": [id(3), id(17), id(89), "nope"]}]}),
        json!({"must": [{"key": "payload.tags", "match": {"value": "t2"}}]}),
        json!({"must": [{"key": "payload.tags", "match": {"any": ["t1", "t4"]}}]}),
        json!({"must": [{"key": "payload.next.lane", "match": {"value": 1}}]}),
        json!({"must_not": [{"key": "payload.weather", "match": {"value": "rain"}}]}),
        json!({"should": [
            {"key": "payload.weather", "match": {"value": "fog"}},
            {"predicate": "StopSign"}
        ]}),
        json!({
            "must": [
                {"key": "payload.n", "range": {"lte": 30}},
                {"should": [
                    {"key": "payload.weather", "match": {"value": "sun"}},
                    {"must": [{"predicate": "HCSStop"}], "must_not": [{"key": "payload.speed", "range": {"gt": 20}}]}
                ]}
            ],
            "must_not": [{"predicate": "HCSRight"}],
            "must_have": ["StopSign"]
        }),
    ]
}

/// Create the bddx collection `bx` on a server started as a child process.
pub fn create_bx_blocking(client: &reqwest::blocking::Client, base: &str) {
    let r = client
        .post(format!("{base}/v1/collections"))
        .json(&json!({"name": "bx", "schema": "bddx"}))
        .send()
        .unwrap();
    assert_eq!(r.status(), 201);
}
