//! HTTP calls of the tests: each answers the status and the body as JSON (`Null` if it is not).

use serde_json::Value;

pub async fn post(url: &str, body: &Value) -> (u16, Value) {
    send(reqwest::Client::new().post(url).json(body)).await
}

pub async fn put(url: &str, body: &Value) -> (u16, Value) {
    send(reqwest::Client::new().put(url).json(body)).await
}

pub async fn post_raw(url: &str, body: Vec<u8>, content_type: &str) -> (u16, Value) {
    send(
        reqwest::Client::new()
            .post(url)
            .header("content-type", content_type)
            .body(body),
    )
    .await
}

pub async fn get(url: &str) -> (u16, Value) {
    send(reqwest::Client::new().get(url)).await
}

pub async fn delete(url: &str) -> (u16, Value) {
    send(reqwest::Client::new().delete(url)).await
}

/// Send `req`; its status and its body as JSON (`Null` if it is not).
pub async fn send(req: reqwest::RequestBuilder) -> (u16, Value) {
    let r = req.send().await.expect("send");
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// Assert an error envelope with this status, code and field.
pub fn assert_error(resp: &(u16, Value), status: u16, code: &str, field: Option<&str>) {
    assert_eq!(resp.0, status, "status of {}", resp.1);
    assert_eq!(resp.1["error"]["code"], code, "code of {}", resp.1);
    if let Some(f) = field {
        assert_eq!(resp.1["error"]["field"], f, "field of {}", resp.1);
    }
    assert!(resp.1["error"]["message"]
        .as_str()
        .is_some_and(|m| !m.is_empty()));
}

/// Poll a job URL until the job leaves `running`.
pub async fn wait_job_at(url: &str) -> Value {
    for _ in 0..1200 {
        let (st, j) = get(url).await;
        assert_eq!(st, 200, "{j}");
        if j["state"] != "running" {
            return j;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    panic!("job at {url} did not finish");
}
