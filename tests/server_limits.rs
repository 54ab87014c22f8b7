//! The transport's defences, against an in-process server with short limits: slow and idle
//! clients are cut off, connections past the cap are shed with a 503, query routes have a
//! deadline, browsers cannot write cross-site, and axum's own answers carry the JSON envelope.
//! The bounds asserted are generous multiples of the test's own configuration.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;
use safeauto_db::http::{AllowedHosts, Limits, ServerConfig};
use serde_json::{json, Value};

/// Generous: a stalled client must be cut off well within this.
const BOUND: Duration = Duration::from_secs(10);

fn short_limits() -> Limits {
    Limits {
        allowed_hosts: Arc::new(AllowedHosts::loopback()),
        header_timeout: Duration::from_millis(300),
        body_timeout: Duration::from_millis(300),
        query_deadline: Duration::from_secs(30),
        max_connections: 64,
        shutdown_grace: Duration::from_secs(5),
    }
}

async fn server(limits: Limits) -> (tempfile::TempDir, TestServer) {
    let dir = tempfile::tempdir().unwrap();
    let cfg = ServerConfig {
        limits,
        ..ServerConfig::default()
    };
    let s = TestServer::start_with(dir.path(), cfg).await;
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    (dir, s)
}

fn addr(s: &TestServer) -> String {
    s.base.trim_start_matches("http://").to_string()
}

/// Read until the server closes the connection (or `BOUND` passes); what it sent.
fn read_until_closed(mut c: TcpStream) -> (Vec<u8>, bool) {
    c.set_read_timeout(Some(BOUND)).unwrap();
    let t0 = Instant::now();
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match c.read(&mut buf) {
            Ok(0) => return (out, true),
            Ok(n) => out.extend_from_slice(&buf[..n]),
            // A reset is the server closing too.
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => return (out, true),
            Err(_) => return (out, false),
        }
        if t0.elapsed() > BOUND {
            return (out, false);
        }
    }
}

/// A connection the server is serving: a keep-alive `GET /healthz` answered 200 on it.
fn hold_slot(a: &str) -> TcpStream {
    let t0 = Instant::now();
    loop {
        let mut c = TcpStream::connect(a).unwrap();
        c.set_read_timeout(Some(BOUND)).unwrap();
        c.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            .unwrap();
        let mut head = Vec::new();
        let mut buf = [0u8; 4096];
        while !head.windows(4).any(|w| w == b"\r\n\r\n") {
            match c.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => head.extend_from_slice(&buf[..n]),
            }
        }
        if head.starts_with(b"HTTP/1.1 200") {
            return c;
        }
        assert!(t0.elapsed() < BOUND, "no connection slot came free");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn json_body(resp: &[u8]) -> Value {
    let text = String::from_utf8_lossy(resp);
    let body = text.split("\r\n\r\n").nth(1).unwrap_or("");
    serde_json::from_str(body).unwrap_or(Value::Null)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_body_is_408_and_closed() {
    let (_d, s) = server(short_limits()).await;
    let a = addr(&s);
    let (resp, closed) = tokio::task::spawn_blocking(move || {
        let mut c = TcpStream::connect(a).unwrap();
        c.write_all(
            b"POST /v1/collections HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{",
        )
        .unwrap();
        read_until_closed(c)
    })
    .await
    .unwrap();
    let text = String::from_utf8_lossy(&resp);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert_eq!(
        json_body(&resp)["error"]["code"],
        "request_timeout",
        "{text}"
    );
    assert!(closed, "the connection stays open after a 408");
    // Nothing was created, and the server still answers.
    assert_eq!(
        get(&s.url("/v1/collections")).await.1["collections"],
        json!(["bx"])
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_headers_and_idle_connections_are_closed() {
    let (_d, s) = server(short_limits()).await;
    let a = addr(&s);
    let (stalled, idle, kept) = tokio::task::spawn_blocking(move || {
        let mut c = TcpStream::connect(&a).unwrap();
        c.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")
            .unwrap();
        let stalled = read_until_closed(c);
        let idle = read_until_closed(TcpStream::connect(&a).unwrap());
        // A keep-alive connection that answered once and then idles is closed too.
        let mut c = TcpStream::connect(&a).unwrap();
        c.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            .unwrap();
        let kept = read_until_closed(c);
        (stalled, idle, kept)
    })
    .await
    .unwrap();
    assert!(stalled.1, "a connection with stalled headers stays open");
    assert!(
        stalled.0.is_empty() || String::from_utf8_lossy(&stalled.0).starts_with("HTTP/1.1 408"),
        "{}",
        String::from_utf8_lossy(&stalled.0)
    );
    assert!(idle.1, "an idle connection stays open");
    assert!(kept.1, "an idle keep-alive connection stays open");
    assert!(String::from_utf8_lossy(&kept.0).starts_with("HTTP/1.1 200"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_past_the_cap_get_a_503_envelope() {
    let limits = Limits {
        max_connections: 2,
        header_timeout: Duration::from_secs(30),
        ..short_limits()
    };
    let (_d, s) = server(limits).await;
    let a = addr(&s);
    let resp = tokio::task::spawn_blocking(move || {
        // Two keep-alive connections hold both slots. Each is proven to hold one by a served
        // request; a 503 means an earlier connection (the set-up request's) had not yet
        // released its slot, so that one is retried.
        let hold: Vec<TcpStream> = (0..2).map(|_| hold_slot(&a)).collect();
        let mut c = TcpStream::connect(&a).unwrap();
        c.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            .unwrap();
        let r = read_until_closed(c);
        drop(hold);
        r
    })
    .await
    .unwrap();
    let text = String::from_utf8_lossy(&resp.0);
    assert!(text.starts_with("HTTP/1.1 503"), "{text}");
    assert_eq!(json_body(&resp.0)["error"]["code"], "overloaded", "{text}");
    // Once the slots are free again, clients are served.
    let t0 = Instant::now();
    loop {
        if let Ok(r) = reqwest::get(s.url("/healthz")).await {
            if r.status() == 200 {
                break;
            }
        }
        assert!(t0.elapsed() < BOUND, "the server never served again");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_query_past_its_deadline_is_503() {
    let limits = Limits {
        query_deadline: Duration::from_millis(1),
        ..short_limits()
    };
    let (_d, s) = server(limits).await;
    let batch: Vec<Value> = (0..2000)
        .map(|i| exp(&format!("e{i}"), i as f64 * 0.01, &[], "v"))
        .collect();
    let r = post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": batch}),
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    let control: Vec<f64> = (0..28).map(|i| i as f64 * 0.1).collect();
    let queries: Vec<Value> = (0..500)
        .map(|_| json!({"control": control, "k": 10, "exact": true}))
        .collect();
    let r = post(
        &s.url("/v1/collections/bx/query/batch"),
        &json!({ "queries": queries }),
    )
    .await;
    assert_error(&r, 503, "deadline_exceeded", None);
    assert_eq!(get(&s.url("/healthz")).await.0, 200);
}

async fn raw(
    method: reqwest::Method,
    url: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> reqwest::Response {
    let mut r = reqwest::Client::new().request(method, url);
    for (k, v) in headers {
        r = r.header(*k, *v);
    }
    r.body(body.to_string()).send().await.unwrap()
}

#[tokio::test]
async fn browsers_cannot_write_cross_site() {
    let (_d, s) = server(short_limits()).await;
    let create = s.url("/v1/collections");
    let body = r#"{"name": "evil", "schema": "bddx"}"#;
    // What a no-cors fetch or a form sends.
    for headers in [
        vec![("origin", "http://evil.example")],
        vec![
            ("origin", "http://evil.example"),
            ("content-type", "text/plain"),
        ],
        vec![("content-type", "application/x-www-form-urlencoded")],
        vec![("content-type", "multipart/form-data; boundary=x")],
    ] {
        let r = raw(reqwest::Method::POST, &create, &headers, body).await;
        assert_eq!(r.status(), 415, "{headers:?}");
        assert!(r.headers().get("access-control-allow-origin").is_none());
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["error"]["code"], "unsupported_media_type");
    }
    // A bodiless POST (compact, index, train with defaults) needs a content type too.
    let r = raw(
        reqwest::Method::POST,
        &s.url("/v1/collections/bx/compact"),
        &[],
        "",
    )
    .await;
    assert_eq!(r.status(), 415);
    // DNS rebinding: a foreign Host is refused whatever the body.
    let r = raw(
        reqwest::Method::POST,
        &create,
        &[
            ("content-type", "application/json"),
            ("host", "evil.example"),
        ],
        body,
    )
    .await;
    assert_eq!(r.status(), 421);
    assert_eq!(
        r.json::<Value>().await.unwrap()["error"]["code"],
        "host_not_allowed"
    );
    let r = raw(
        reqwest::Method::GET,
        &s.url("/v1/collections"),
        &[("host", "evil.example:7878")],
        "",
    )
    .await;
    assert_eq!(r.status(), 421);
    // No CORS grant, to a preflight or to a simple request.
    let r = raw(
        reqwest::Method::OPTIONS,
        &create,
        &[
            ("origin", "http://evil.example"),
            ("access-control-request-method", "POST"),
        ],
        "",
    )
    .await;
    assert!(r.headers().get("access-control-allow-origin").is_none());
    assert!(r.status().is_client_error());
    let r = raw(
        reqwest::Method::GET,
        &create,
        &[("origin", "http://evil.example")],
        "",
    )
    .await;
    assert!(r.headers().get("access-control-allow-origin").is_none());
    // Nothing was created; the loopback names still work.
    let r = raw(
        reqwest::Method::GET,
        &create,
        &[("host", "localhost:1")],
        "",
    )
    .await;
    assert_eq!(r.status(), 200);
    assert_eq!(
        r.json::<Value>().await.unwrap()["collections"],
        json!(["bx"])
    );
}

#[tokio::test]
async fn transport_errors_carry_the_envelope() {
    let (_d, s) = server(short_limits()).await;
    let r = raw(
        reqwest::Method::PUT,
        &s.url("/v1/collections"),
        &[("content-type", "application/json")],
        "{}",
    )
    .await;
    assert_eq!(r.status(), 405);
    assert!(r.headers().get("allow").is_some());
    assert_eq!(
        r.json::<Value>().await.unwrap()["error"]["code"],
        "method_not_allowed"
    );
    let r = raw(
        reqwest::Method::GET,
        &s.url("/v1/collections/bx/query"),
        &[],
        "",
    )
    .await;
    assert_eq!(r.status(), 405);
    assert_eq!(
        r.json::<Value>().await.unwrap()["error"]["code"],
        "method_not_allowed"
    );
    let long = "a".repeat(20_000);
    assert_error(
        &get(&s.url(&format!("/v1/collections/bx/experiences/{long}"))).await,
        414,
        "uri_too_long",
        None,
    );
    assert_error(
        &get(&s.url("/v1/collections/bx/experiences/%FF")).await,
        400,
        "invalid_path",
        Some("path"),
    );
    assert_error(
        &get(&s.url("/v2/nothing")).await,
        404,
        "route_not_found",
        None,
    );
}
