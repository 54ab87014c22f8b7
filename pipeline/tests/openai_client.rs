//! The OpenAI-compatible client against a small server on a loopback port inside the test.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::routing::post;
use axum::{Json, Router};
use safeauto_pipeline::mllm::MediaMode;
use safeauto_pipeline::prompt::Turn;
use safeauto_pipeline::{MllmError, OpenAiClient, OpenAiConfig};
use serde_json::{json, Value};

#[derive(Clone, Copy)]
enum Mode {
    Ok,
    /// 503 for the first n requests, then OK.
    FailFirst(usize),
    BadRequest,
    Slow(u64),
    Garbage,
}

/// A request body and its Authorization header.
type Seen = (Value, Option<String>);

#[derive(Clone)]
struct Server {
    mode: Mode,
    hits: Arc<AtomicUsize>,
    bodies: Arc<Mutex<Vec<Seen>>>,
}

async fn chat(
    State(s): State<Server>,
    headers: HeaderMap,
    Json(body): Json<Value>,
) -> (StatusCode, String) {
    let n = s.hits.fetch_add(1, Ordering::SeqCst);
    let auth = headers
        .get("authorization")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    s.bodies.lock().unwrap().push((body, auth));
    let ok =
        json!({"choices": [{"message": {"role": "assistant", "content": " The car slows down "}}]})
            .to_string();
    match s.mode {
        Mode::Ok => (StatusCode::OK, ok),
        Mode::FailFirst(k) if n < k => (StatusCode::SERVICE_UNAVAILABLE, "busy".into()),
        Mode::FailFirst(_) => (StatusCode::OK, ok),
        Mode::BadRequest => (StatusCode::BAD_REQUEST, "model not found".into()),
        Mode::Slow(ms) => {
            tokio::time::sleep(Duration::from_millis(ms)).await;
            (StatusCode::OK, ok)
        }
        Mode::Garbage => (StatusCode::OK, "<html>hello</html>".into()),
    }
}

async fn start(mode: Mode) -> (String, Server) {
    let s = Server {
        mode,
        hits: Arc::new(AtomicUsize::new(0)),
        bodies: Arc::new(Mutex::new(Vec::new())),
    };
    let app = Router::new()
        .route("/v1/chat/completions", post(chat))
        .with_state(s.clone());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    (format!("http://{addr}/v1"), s)
}

fn config(base_url: String) -> OpenAiConfig {
    OpenAiConfig {
        base_url,
        model: "test-model".into(),
        timeout: Duration::from_millis(400),
        max_retries: 2,
        backoff: Duration::from_millis(10),
        ..OpenAiConfig::default()
    }
}

fn turns() -> Vec<Turn> {
    vec![
        Turn::human("<video>\nWhat is the action of ego car?"),
        Turn::gpt("The car stops"),
        Turn::human("Why does the ego car doing this?"),
    ]
}

#[tokio::test]
async fn request_shape_and_answer() {
    let (url, s) = start(Mode::Ok).await;
    std::env::set_var("SAFEAUTO_TEST_KEY", "sk-test");
    let client = OpenAiClient::new(OpenAiConfig {
        api_key_env: Some("SAFEAUTO_TEST_KEY".into()),
        ..config(url)
    })
    .unwrap();
    let answer = client
        .complete(&turns(), &["a.mp4".into(), "b.mp4".into()])
        .await
        .unwrap();
    assert_eq!(answer, "The car slows down");
    let bodies = s.bodies.lock().unwrap();
    let (body, auth) = &bodies[0];
    assert_eq!(auth.as_deref(), Some("Bearer sk-test"));
    assert_eq!(body["model"], "test-model");
    assert_eq!(body["temperature"], 0.0);
    let m = body["messages"].as_array().unwrap();
    assert_eq!(m.len(), 3);
    assert_eq!(m[0]["role"], "user");
    assert_eq!(m[1]["role"], "assistant");
    assert_eq!(m[1]["content"], "The car stops");
    assert!(m[0]["content"]
        .as_str()
        .unwrap()
        .ends_with("\nMedia: a.mp4, b.mp4"));
}

#[tokio::test]
async fn content_parts_carry_media() {
    let (url, s) = start(Mode::Ok).await;
    let client = OpenAiClient::new(OpenAiConfig {
        media: MediaMode::ContentParts,
        ..config(url)
    })
    .unwrap();
    client
        .complete(&turns(), &["a.mp4".into(), "cam.jpg".into()])
        .await
        .unwrap();
    let bodies = s.bodies.lock().unwrap();
    let parts = bodies[0].0["messages"][0]["content"]
        .as_array()
        .unwrap()
        .clone();
    assert_eq!(parts[0]["type"], "video_url");
    assert_eq!(parts[0]["video_url"]["url"], "a.mp4");
    assert_eq!(parts[1]["type"], "image_url");
    assert_eq!(parts[2]["type"], "text");
}

#[tokio::test]
async fn retries_transient_errors_then_succeeds() {
    let (url, s) = start(Mode::FailFirst(2)).await;
    let client = OpenAiClient::new(config(url)).unwrap();
    assert_eq!(
        client.complete(&turns(), &[]).await.unwrap(),
        "The car slows down"
    );
    assert_eq!(s.hits.load(Ordering::SeqCst), 3);
}

#[tokio::test]
async fn retries_are_bounded() {
    let (url, s) = start(Mode::FailFirst(100)).await;
    let client = OpenAiClient::new(config(url)).unwrap();
    let e = client.complete(&turns(), &[]).await.unwrap_err();
    assert!(
        matches!(
            e,
            MllmError::BadStatus {
                status: 503,
                attempts: 3,
                ..
            }
        ),
        "{e}"
    );
    assert_eq!(s.hits.load(Ordering::SeqCst), 3);
}

#[tokio::test]
async fn client_errors_are_not_retried() {
    let (url, s) = start(Mode::BadRequest).await;
    let client = OpenAiClient::new(config(url)).unwrap();
    let e = client.complete(&turns(), &[]).await.unwrap_err();
    assert!(
        matches!(e, MllmError::BadStatus { status: 400, attempts: 1, ref body, .. } if body == "model not found"),
        "{e}"
    );
    assert_eq!(s.hits.load(Ordering::SeqCst), 1);
}

#[tokio::test]
async fn slow_endpoint_times_out_without_hanging() {
    let (url, s) = start(Mode::Slow(5_000)).await;
    let client = OpenAiClient::new(OpenAiConfig {
        max_retries: 1,
        ..config(url)
    })
    .unwrap();
    let t0 = Instant::now();
    let e = client.complete(&turns(), &[]).await.unwrap_err();
    assert!(e.is_timeout(), "{e}");
    assert!(matches!(
        e,
        MllmError::Timeout {
            attempts: 2,
            timeout_ms: 400,
            ..
        }
    ));
    assert!(t0.elapsed() < Duration::from_secs(3));
    assert_eq!(s.hits.load(Ordering::SeqCst), 2);
}

#[tokio::test]
async fn garbage_answer_is_typed() {
    let (url, _) = start(Mode::Garbage).await;
    let client = OpenAiClient::new(config(url)).unwrap();
    let e = client.complete(&turns(), &[]).await.unwrap_err();
    assert!(matches!(e, MllmError::Garbage { .. }), "{e}");
}

#[tokio::test]
async fn down_endpoint_is_unreachable() {
    // Bind and drop a listener so the port is (almost certainly) closed.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let client = OpenAiClient::new(config(format!("http://127.0.0.1:{port}/v1"))).unwrap();
    let e = client.complete(&turns(), &[]).await.unwrap_err();
    assert!(
        matches!(e, MllmError::Unreachable { attempts: 3, .. }),
        "{e}"
    );
}

#[test]
fn missing_api_key_fails_at_construction() {
    let e = OpenAiClient::new(OpenAiConfig {
        api_key_env: Some("SAFEAUTO_SURELY_UNSET_KEY".into()),
        ..OpenAiConfig::default()
    });
    assert!(
        matches!(e, Err(MllmError::MissingApiKey { ref var }) if var == "SAFEAUTO_SURELY_UNSET_KEY")
    );
}
