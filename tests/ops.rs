//! Operating the server: the JSON envelope on 404 and 405, readiness while the collections
//! open, settings from flags, environment and a config file (with their precedence), and the
//! request log line of `--log-format json`.

mod common;

use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Child, Command, Stdio};

use common::{assert_error, get, TestServer, BIN};
use safeauto_db::http::{start_opening, ServerConfig, StartError};
use serde_json::{json, Value};

#[tokio::test]
async fn unknown_routes_and_wrong_methods_answer_the_envelope() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let r = get(&s.url("/v2/nothing")).await;
    assert_error(&r, 404, "route_not_found", None);
    let client = reqwest::Client::new();
    for (m, p, allow) in [
        (reqwest::Method::DELETE, "/v1/collections/bx/query", "POST"),
        (reqwest::Method::PATCH, "/v1/collections", "GET,HEAD,POST"),
        (reqwest::Method::PUT, "/healthz", "GET,HEAD"),
    ] {
        let resp = client
            .request(m.clone(), s.url(p))
            .header("content-type", "application/json")
            .body("{}")
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status(), 405, "{m} {p}");
        let got_allow = resp
            .headers()
            .get("allow")
            .and_then(|v| v.to_str().ok())
            .map(|v| v.replace(' ', ""))
            .unwrap_or_default();
        let mut got: Vec<&str> = got_allow.split(',').collect();
        got.sort_unstable();
        assert_eq!(got.join(","), allow, "{m} {p}");
        assert!(resp
            .headers()
            .get("content-type")
            .is_some_and(|v| v.as_bytes().starts_with(b"application/json")));
        let body: Value = resp.json().await.unwrap();
        assert_error(&(405, body), 405, "method_not_allowed", None);
    }
    s.stop().await;
}

#[tokio::test]
async fn probes_answer_while_collections_open_and_readyz_waits_for_them() {
    let dir = tempfile::tempdir().unwrap();
    // A collection on disk, so the open has a log to replay.
    {
        let s = TestServer::start(dir.path()).await;
        let r = common::post(
            &s.url("/v1/collections"),
            &json!({"name": "bx", "schema": "bddx"}),
        )
        .await;
        assert_eq!(r.0, 201);
        s.stop().await;
    }
    let (release, wait) = std::sync::mpsc::channel::<()>();
    let path = dir.path().to_path_buf();
    let opening = start_opening(
        "127.0.0.1:0".parse().unwrap(),
        ServerConfig::default(),
        move || {
            // The test decides when the open is done.
            let _ = wait.recv();
            safeauto_db::data::open(&path)
        },
    )
    .await
    .unwrap();
    let base = format!("http://{}", opening.addr);
    for p in ["/livez", "/healthz"] {
        let (st, v) = get(&format!("{base}{p}")).await;
        assert_eq!((st, &v["status"]), (200, &json!("ok")), "{p}");
    }
    let (st, v) = get(&format!("{base}/readyz")).await;
    assert_eq!((st, &v["status"]), (503, &json!("starting")), "{v}");
    let resp = reqwest::get(format!("{base}/v1/collections/bx"))
        .await
        .unwrap();
    assert_eq!(resp.status(), 503);
    assert_eq!(resp.headers()["retry-after"], "1");
    let body: Value = resp.json().await.unwrap();
    assert_error(&(503, body), 503, "starting", None);

    release.send(()).unwrap();
    let running = opening.ready().await.unwrap();
    let (st, v) = get(&format!("{base}/readyz")).await;
    assert_eq!((st, &v["status"]), (200, &json!("ready")), "{v}");
    let (st, v) = get(&format!("{base}/v1/collections/bx")).await;
    assert_eq!(st, 200, "{v}");
    running.stop().await.unwrap();

    // An open that fails stops the server and says why.
    let file = dir.path().join("not-a-dir");
    std::fs::write(&file, b"x").unwrap();
    let opening = start_opening(
        "127.0.0.1:0".parse().unwrap(),
        ServerConfig::default(),
        move || safeauto_db::data::open(&file),
    )
    .await
    .unwrap();
    let addr = opening.addr;
    match opening.ready().await {
        Err(StartError::Open(_)) => {}
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("a data directory that is a file opened"),
    }
    assert!(
        std::net::TcpStream::connect(addr).is_err(),
        "still accepting"
    );
}

/// `serve --print-config` with `args` and environment `env` (and no other SAFEAUTO_ variable).
fn print_config(args: &[&str], env: &[(&str, &str)]) -> std::process::Output {
    let mut c = Command::new(BIN);
    c.arg("serve").arg("--print-config").args(args);
    for (k, _) in std::env::vars() {
        if k.starts_with("SAFEAUTO_") {
            c.env_remove(k);
        }
    }
    c.envs(env.iter().copied());
    c.output().unwrap()
}

fn setting(out: &std::process::Output, key: &str) -> (String, String) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    (
        v[key]["value"].as_str().unwrap_or("").to_string(),
        v[key]["source"].as_str().unwrap_or("").to_string(),
    )
}

#[test]
fn settings_come_from_flag_then_env_then_file_then_default() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("serve.toml");
    std::fs::write(
        &file,
        "addr = \"127.0.0.1:1111\"\nquery_timeout_s = 5.5\napi-key = \"file-secret-key\"\n",
    )
    .unwrap();
    let f = file.to_str().unwrap();
    let env = [("SAFEAUTO_ADDR", "127.0.0.1:2222")];
    let s = |args: &[&str], env: &[(&str, &str)]| setting(&print_config(args, env), "addr");
    let both = ["--config", f, "--addr", "127.0.0.1:3333"];
    assert_eq!(s(&both, &env), ("127.0.0.1:3333".into(), "flag".into()));
    assert_eq!(
        s(&["--config", f], &env),
        ("127.0.0.1:2222".into(), "env".into())
    );
    assert_eq!(
        s(&["--config", f], &[]),
        ("127.0.0.1:1111".into(), "file".into())
    );
    assert_eq!(s(&[], &[]), ("127.0.0.1:7878".into(), "default".into()));
    // The config file itself can come from the environment.
    assert_eq!(
        s(&[], &[("SAFEAUTO_CONFIG", f)]),
        ("127.0.0.1:1111".into(), "file".into())
    );
    let out = print_config(&["--config", f], &[]);
    assert_eq!(
        setting(&out, "query-timeout-s"),
        ("5.5".into(), "file".into())
    );
    assert_eq!(setting(&out, "api-key"), ("<set>".into(), "file".into()));
    assert!(!String::from_utf8_lossy(&out.stdout).contains("file-secret-key"));
    // Every flag of serve has its environment variable.
    let out = print_config(
        &[],
        &[
            ("SAFEAUTO_MAX_BODY_MB", "3"),
            ("SAFEAUTO_MAX_CONNECTIONS", "9"),
            ("SAFEAUTO_MLLM", "openai"),
            ("SAFEAUTO_ALLOWED_HOSTS", "db.internal"),
        ],
    );
    assert_eq!(setting(&out, "max-body-mb"), ("3".into(), "env".into()));
    assert_eq!(setting(&out, "max-connections"), ("9".into(), "env".into()));
    assert_eq!(setting(&out, "mllm"), ("openai".into(), "env".into()));
    assert_eq!(
        setting(&out, "allowed-hosts"),
        ("db.internal".into(), "env".into())
    );
}

#[test]
fn an_unknown_config_key_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("serve.toml");
    std::fs::write(&file, "addr = \"127.0.0.1:0\"\nmax-bodysize = 3\n").unwrap();
    let out = print_config(&["--config", file.to_str().unwrap()], &[]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("unknown key `max-bodysize`") && err.contains("max-body-mb"),
        "{err}"
    );
    std::fs::write(&file, "addr = [1, 2]\n").unwrap();
    let out = print_config(&["--config", file.to_str().unwrap()], &[]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("`addr`"));
    let out = print_config(&["--config", "/nonexistent/serve.toml"], &[]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/serve.toml"));
}

/// Spawn `serve` with `extra` flags and environment, stderr piped; the child and its base URL.
fn spawn(data: &Path, extra: &[&str], env: &[(&str, &str)]) -> (Child, String) {
    let mut c = Command::new(BIN);
    c.args(["serve", "--addr", "127.0.0.1:0", "--data"])
        .arg(data)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    for (k, _) in std::env::vars() {
        if k.starts_with("SAFEAUTO_") || k == "RUST_LOG" {
            c.env_remove(k);
        }
    }
    let mut child = c.envs(env.iter().copied()).spawn().unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let base = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("no listening line: {line:?}"))
        .to_string();
    (child, base)
}

/// Stop the child with SIGTERM and return all it wrote on stderr.
fn stop(mut child: Child) -> String {
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let _ = child.wait();
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    err
}

#[test]
fn json_logs_have_one_line_per_request_and_never_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let key = "log-test-key-98765";
    let (child, base) = spawn(
        dir.path(),
        &["--log-format", "json"],
        &[("SAFEAUTO_API_KEY", key)],
    );
    let client = reqwest::blocking::Client::new();
    let r = client
        .get(format!("{base}/v1/collections"))
        .header("api-key", key)
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    let r = client
        .get(format!("{base}/v1/collections/nope"))
        .bearer_auth(key)
        .send()
        .unwrap();
    assert_eq!(r.status(), 404);
    let r = client.get(format!("{base}/v1/collections")).send().unwrap();
    assert_eq!(r.status(), 401);
    let err = stop(child);
    assert!(!err.contains(key), "the key reached the log:\n{err}");
    assert!(
        !err.contains('\u{1b}'),
        "colour codes off a terminal:\n{err}"
    );
    let lines: Vec<Value> = err
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    let requests: Vec<&Value> = lines.iter().filter(|l| l["message"] == "request").collect();
    assert_eq!(requests.len(), 3, "{err}");
    let want = [
        ("/v1/collections", 200),
        ("/v1/collections/{c}", 404),
        ("/v1/collections", 401),
    ];
    for (l, (route, status)) in requests.iter().zip(want) {
        assert_eq!(l["level"], "INFO", "{l}");
        assert_eq!(l["method"], "GET", "{l}");
        assert_eq!(l["route"], route, "{l}");
        assert_eq!(l["status"], status, "{l}");
        assert!(l["latency_ms"].as_f64().is_some_and(|ms| ms >= 0.0), "{l}");
    }
}

#[test]
fn serve_logs_at_info_by_default_and_the_level_flag_wins() {
    let dir = tempfile::tempdir().unwrap();
    let (child, base) = spawn(dir.path(), &[], &[]);
    reqwest::blocking::get(format!("{base}/healthz")).unwrap();
    let err = stop(child);
    assert!(
        err.lines()
            .any(|l| l.contains("INFO") && l.contains("request") && l.contains("/healthz")),
        "{err}"
    );
    let (child, base) = spawn(dir.path(), &["--log", "warn"], &[("RUST_LOG", "debug")]);
    reqwest::blocking::get(format!("{base}/healthz")).unwrap();
    let err = stop(child);
    assert!(!err.contains("INFO"), "{err}");
    // RUST_LOG applies when neither --log nor SAFEAUTO_LOG is set.
    let (child, base) = spawn(dir.path(), &[], &[("RUST_LOG", "warn")]);
    reqwest::blocking::get(format!("{base}/healthz")).unwrap();
    let err = stop(child);
    assert!(!err.contains("INFO"), "{err}");
}

#[test]
fn the_compaction_threshold_is_a_serve_setting() {
    let dir = tempfile::tempdir().unwrap();
    let (child, base) = spawn(dir.path(), &[], &[("SAFEAUTO_COMPACT_ROWS", "5")]);
    let client = reqwest::blocking::Client::new();
    common::create_bx_blocking(&client, &base);
    for i in 0..4 {
        let batch: Vec<Value> = (0..3)
            .map(|j| common::exp(&format!("e{i}-{j}"), 1.0, &[], "v"))
            .collect();
        let r = client
            .post(format!("{base}/v1/collections/bx/experiences"))
            .json(&json!({ "experiences": batch }))
            .send()
            .unwrap();
        assert_eq!(r.status(), 200);
    }
    // The writes crossed 5 rows in the tail twice: compactions ran in the background, and none
    // took a row with it.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    let info = loop {
        let info: Value = client
            .get(format!("{base}/v1/collections/bx"))
            .send()
            .unwrap()
            .json()
            .unwrap();
        if info["segment_rows"].as_u64().unwrap_or(0) >= 5 || std::time::Instant::now() > deadline {
            break info;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    assert!(info["segments"].as_u64().unwrap() >= 1, "{info}");
    assert_eq!(info["experiences"], 12, "{info}");
    stop(child);
    // Zero is refused before anything is served.
    let out = Command::new(BIN)
        .args(["serve", "--compact-rows", "0", "--data"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--compact-rows"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
