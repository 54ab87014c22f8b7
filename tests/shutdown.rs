//! Stopping `serve` with SIGTERM (how containers, systemd and Kubernetes stop a service) or
//! SIGINT: it stops accepting, lets the request in flight finish, cancels running jobs, and
//! exits 0 with every acknowledged write on disk.

#![cfg(unix)]

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

const BOUND: Duration = Duration::from_secs(30);

/// The child and its `host:port`.
fn serve(data: &Path) -> (Child, String) {
    let (child, base) = common::spawn_serve(data, &["--shutdown-grace-s", "20"]);
    let addr = base
        .strip_prefix("http://")
        .expect("an http base URL")
        .to_string();
    (child, addr)
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([&format!("-{sig}"), &child.id().to_string()])
        .status()
        .expect("run kill")
        .success();
    assert!(ok, "kill -{sig}");
}

fn wait_exit(child: &mut Child) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if t0.elapsed() > BOUND {
            let _ = child.kill();
            panic!("the server did not exit within {BOUND:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn exp(id: &str) -> Value {
    json!({"id": id, "control": (0..28).map(|i| i as f64 * 0.01).collect::<Vec<_>>(),
           "predicates": ["HCSKeep"], "text": format!("the car keeps going {id}")})
}

fn stop_with(sig: &str) {
    let dir = tempfile::tempdir().unwrap();
    let (mut child, addr) = serve(dir.path());
    let base = format!("http://{addr}");
    let http = reqwest::blocking::Client::new();
    let r = http
        .post(format!("{base}/v1/collections"))
        .json(&json!({"name": "bx", "schema": "bddx"}))
        .send()
        .unwrap();
    assert_eq!(r.status(), 201);
    let seed: Vec<Value> = (0..40).map(|i| exp(&format!("s{i}"))).collect();
    let r = http
        .post(format!("{base}/v1/collections/bx/experiences"))
        .json(&json!({ "experiences": seed }))
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    // A training job that would run for long: the stop must cancel it.
    let r = http
        .post(format!("{base}/v1/collections/bx/train"))
        .json(&json!({"epochs": 10000, "batch": 2, "text_encoder": "tfidf"}))
        .send()
        .unwrap();
    assert_eq!(r.status(), 202, "{}", r.text().unwrap_or_default());

    // The request in flight: its head and half its body are sent before the signal.
    let body = json!({"experiences": [exp("in-flight")]}).to_string();
    let (first, rest) = body.as_bytes().split_at(body.len() / 2);
    let mut c = TcpStream::connect(&addr).unwrap();
    write!(
        c,
        "POST /v1/collections/bx/experiences HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .unwrap();
    c.write_all(first).unwrap();
    c.flush().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    signal(&child, sig);
    std::thread::sleep(Duration::from_millis(300));
    // The server stopped accepting, but the request under way is still served.
    assert!(
        child.try_wait().unwrap().is_none(),
        "{sig} ended the server with a request in flight"
    );
    c.write_all(rest).unwrap();
    c.set_read_timeout(Some(BOUND)).unwrap();
    let mut resp = String::new();
    let _ = c.read_to_string(&mut resp);
    assert!(resp.starts_with("HTTP/1.1 200"), "{sig}: {resp}");
    assert!(resp.contains(r#"{"accepted":1}"#), "{resp}");

    let status = wait_exit(&mut child);
    assert_eq!(status.code(), Some(0), "{sig}: {status:?}");

    // Everything acknowledged is on disk, and no model was activated by the cancelled job.
    let (mut child, addr) = serve(dir.path());
    let base = format!("http://{addr}");
    let info: Value = http
        .get(format!("{base}/v1/collections/bx"))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(info["experiences"], 41, "{info}");
    assert_eq!(info["embedder"], "baseline", "{info}");
    signal(&child, "TERM");
    assert_eq!(wait_exit(&mut child).code(), Some(0));
}

#[test]
fn sigterm_drains_and_exits_0() {
    stop_with("TERM");
}

#[test]
fn sigint_drains_and_exits_0() {
    stop_with("INT");
}
