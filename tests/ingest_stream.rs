//! Ingest bodies that arrive in pieces, over a raw connection: the server reads rows while the
//! rest is on its way, and the answer is still the whole batch or nothing, with the error naming
//! the row wherever in the body it is and however the body was cut.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

use common::*;
use serde_json::{json, Value};

/// Rows with 1024-d video, about 23 KB each, so a body spans many of the server's stretches.
fn rows(n: usize) -> Vec<Value> {
    (0..n)
        .map(|i| {
            let mut e = exp(&format!("s{i}"), 1.0 + i as f64, &[], "v");
            e["video"] = json!((0..1024)
                .map(|j| ((i * 1024 + j) as f32 * 0.37).sin())
                .collect::<Vec<_>>());
            e
        })
        .collect()
}

/// POST `body` in pieces of `piece` bytes with a pause after each; chunked when `chunked`,
/// else with a Content-Length. `stop_after` sends only that many bytes, then closes. The answer
/// as (status, JSON body); `None` when the server answered nothing.
fn send(
    addr: &str,
    content_type: &str,
    body: &[u8],
    piece: usize,
    chunked: bool,
    stop_after: Option<usize>,
) -> Option<(u16, Value)> {
    let mut c = TcpStream::connect(addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let framing = if chunked {
        "Transfer-Encoding: chunked".to_string()
    } else {
        format!("Content-Length: {}", body.len())
    };
    write!(
        c,
        "POST /v1/collections/bx/experiences HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {content_type}\r\n{framing}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let end = stop_after.unwrap_or(body.len());
    for p in body[..end].chunks(piece) {
        if chunked {
            write!(c, "{:x}\r\n", p.len()).unwrap();
            c.write_all(p).unwrap();
            c.write_all(b"\r\n").unwrap();
        } else {
            c.write_all(p).unwrap();
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    if stop_after.is_some() {
        let _ = c.shutdown(std::net::Shutdown::Both);
        return None;
    }
    if chunked {
        c.write_all(b"0\r\n\r\n").unwrap();
    }
    let mut out = Vec::new();
    let _ = c.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out);
    let status = text.get(9..12)?.parse().ok()?;
    let body = text.split("\r\n\r\n").nth(1)?;
    // A chunked answer: the JSON is the line between the chunk sizes.
    let json = body
        .lines()
        .find(|l| l.starts_with('{'))
        .and_then(|l| serde_json::from_str(l).ok())
        .unwrap_or(Value::Null);
    Some((status, json))
}

fn json_body(rows: &[Value]) -> Vec<u8> {
    json!({ "experiences": rows }).to_string().into_bytes()
}

fn ndjson_body(rows: &[Value]) -> Vec<u8> {
    rows.iter()
        .map(|r| format!("{r}\n"))
        .collect::<String>()
        .into_bytes()
}

async fn count(s: &TestServer) -> u64 {
    get(&s.url("/v1/collections/bx")).await.1["experiences"]
        .as_u64()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_sent_in_pieces_is_the_whole_batch_or_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    bx_with(&s, &[]).await;
    let addr = s.base.trim_start_matches("http://").to_string();
    let good = rows(60);
    let mut bad = good.clone();
    bad[41]["control"][3] = json!("fast");

    // (body, content type, piece size, chunked, the answer's status, error field)
    type Case = (
        Vec<u8>,
        &'static str,
        usize,
        bool,
        u16,
        Option<&'static str>,
    );
    let cases: Vec<Case> = vec![
        (
            json_body(&bad),
            "application/json",
            7_001,
            false,
            400,
            Some("experiences[41].control[3]"),
        ),
        (
            ndjson_body(&bad),
            "application/x-ndjson",
            50_003,
            true,
            400,
            Some("experiences[41].control[3]"),
        ),
        (
            json_body(&good[..30]),
            "application/json",
            65_536,
            true,
            200,
            None,
        ),
        (
            ndjson_body(&good[30..]),
            "application/x-ndjson",
            3_333,
            false,
            200,
            None,
        ),
    ];
    let mut expected = 0;
    for (body, ct, piece, chunked, status, field) in cases {
        let a = addr.clone();
        let (got, answer) =
            tokio::task::spawn_blocking(move || send(&a, ct, &body, piece, chunked, None))
                .await
                .unwrap()
                .expect("an answer");
        assert_eq!(got, status, "{ct} in pieces of {piece}: {answer}");
        match field {
            Some(f) => {
                assert_eq!(answer["error"]["code"], "invalid_type", "{answer}");
                assert_eq!(answer["error"]["field"], f, "{answer}");
            }
            None => {
                assert_eq!(answer["accepted"], 30);
                expected += 30;
            }
        }
        assert_eq!(count(&s).await, expected, "nothing written for a bad batch");
    }
    // What was read in pieces is what was sent, bit for bit.
    let (_, back) = get(&s.url("/v1/collections/bx/experiences/s45")).await;
    let f32s = |v: &Value| serde_json::from_value::<Vec<f32>>(v.clone()).unwrap();
    assert_eq!(f32s(&back["video"]), f32s(&good[45]["video"]));
    assert_eq!(f32s(&back["control"]), f32s(&good[45]["control"]));

    // A client that goes away halfway: nothing written, and the server serves on.
    let body = json_body(&rows(40));
    let a = addr.clone();
    let half = body.len() / 2;
    tokio::task::spawn_blocking(move || {
        send(&a, "application/json", &body, 16_384, false, Some(half))
    })
    .await
    .unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(count(&s).await, expected);
    let small = json!({"experiences": [exp("after", 1.0, &[], "v")]});
    assert_eq!(
        post(&s.url("/v1/collections/bx/experiences"), &small)
            .await
            .0,
        200
    );
    assert_eq!(count(&s).await, expected + 1);
    s.stop().await;
}
