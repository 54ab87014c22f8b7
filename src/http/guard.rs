//! Transport guards that run before any handler: the Host allow-list (DNS rebinding), the
//! content types a write may carry (a browser's no-cors request cannot send them), the JSON
//! envelope for the answers axum and tower produce on their own (405, 413, ...), and the
//! deadline of the query routes.

use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::ApiError;
use super::AppState;

/// The content types a POST, PUT or DELETE body may have.
pub const WRITE_TYPES: [&str; 4] = [
    "application/json",
    "application/x-ndjson",
    "application/vnd.apache.arrow.stream",
    // A snapshot upload.
    "application/x-tar",
];

/// Longest accepted request target (path and query), in bytes. Longer ones up to hyper's own
/// cap (64 KiB) are 414 with the envelope; hyper answers a bare 414 beyond it.
pub const MAX_URI: usize = 8 << 10;

/// Which `Host` headers the server answers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AllowedHosts {
    Any,
    /// Host names or IP literals, lower case, without port.
    Only(Vec<String>),
}

impl AllowedHosts {
    /// The loopback names a local client uses.
    pub fn loopback() -> AllowedHosts {
        AllowedHosts::Only(vec!["localhost".into(), "127.0.0.1".into(), "::1".into()])
    }

    /// The default for a bind address: the loopback names on loopback, any host otherwise
    /// (a server on a public address is reached by names the operator lists with
    /// `--allowed-hosts`).
    pub fn default_for(addr: &SocketAddr) -> AllowedHosts {
        if addr.ip().is_loopback() {
            AllowedHosts::loopback()
        } else {
            AllowedHosts::Any
        }
    }

    /// `--allowed-hosts a,b,c`; `*` allows any.
    pub fn parse(list: &str) -> AllowedHosts {
        let names: Vec<String> = list
            .split(',')
            .map(|s| s.trim().trim_matches(['[', ']']).to_ascii_lowercase())
            .filter(|s| !s.is_empty())
            .collect();
        if names.iter().any(|n| n == "*") {
            AllowedHosts::Any
        } else {
            AllowedHosts::Only(names)
        }
    }

    fn allows(&self, host: &str) -> bool {
        match self {
            AllowedHosts::Any => true,
            AllowedHosts::Only(names) => names.iter().any(|n| n == host),
        }
    }
}

/// The host part of a `Host` header value (`[::1]:7878` -> `::1`), lower case.
fn host_name(value: &str) -> String {
    let v = value.trim();
    let host = if let Some(rest) = v.strip_prefix('[') {
        rest.split(']').next().unwrap_or("")
    } else if v.parse::<IpAddr>().is_ok() {
        v
    } else {
        v.rsplit_once(':').map_or(v, |(h, _)| h)
    };
    host.trim_end_matches('.').to_ascii_lowercase()
}

pub async fn hosts(State(st): State<AppState>, req: Request, next: Next) -> Response {
    if let AllowedHosts::Only(_) = &*st.limits.allowed_hosts {
        let host = req
            .headers()
            .get(header::HOST)
            .and_then(|v| v.to_str().ok())
            .map(host_name)
            .or_else(|| req.uri().host().map(host_name));
        if !host
            .as_deref()
            .is_some_and(|h| st.limits.allowed_hosts.allows(h))
        {
            return ApiError::new(
                StatusCode::MISDIRECTED_REQUEST,
                "host_not_allowed",
                "this server does not answer for that Host (see --allowed-hosts)",
                Some("host"),
            )
            .into_response();
        }
    }
    next.run(req).await
}

/// Whether a request carries a body (a length above zero, or a chunked one).
fn has_body(req: &Request) -> bool {
    let h = req.headers();
    h.contains_key(header::TRANSFER_ENCODING)
        || h.get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.trim() != "0")
}

/// A write needs one of [`WRITE_TYPES`]: a browser sends a cross-origin request without a
/// preflight only with a form or text type, so this closes cross-site writes. A DELETE without
/// a body is exempt: no browser sends one cross-origin without a preflight, which this server
/// never grants.
pub async fn content_type(req: Request, next: Next) -> Response {
    let m = req.method();
    let needs = *m == Method::POST
        || *m == Method::PUT
        || *m == Method::PATCH
        || (*m == Method::DELETE && has_body(&req));
    if needs {
        let ct = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .map(|v| {
                v.split(';')
                    .next()
                    .unwrap_or("")
                    .trim()
                    .to_ascii_lowercase()
            });
        if !ct.as_deref().is_some_and(|t| WRITE_TYPES.contains(&t)) {
            return ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                format!(
                    "content type {}: send one of {}",
                    ct.map_or("(none)".to_string(), |c| format!("{c:?}")),
                    WRITE_TYPES.join(", ")
                ),
                Some("content-type"),
            )
            .into_response();
        }
    }
    next.run(req).await
}

/// A request target longer than [`MAX_URI`] is 414; axum's own bare answers (405, 413, a path
/// it cannot decode) get the JSON envelope, the rest pass unchanged.
pub async fn envelope(req: Request, next: Next) -> Response {
    if req.uri().to_string().len() > MAX_URI {
        return ApiError::new(
            StatusCode::URI_TOO_LONG,
            "uri_too_long",
            format!("the request target is longer than {MAX_URI} bytes"),
            None,
        )
        .into_response();
    }
    let resp = next.run(req).await;
    let status = resp.status();
    let is_json = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return resp;
    }
    let allow = resp.headers().get(header::ALLOW).cloned();
    let code = match status {
        StatusCode::METHOD_NOT_ALLOWED => "method_not_allowed",
        StatusCode::PAYLOAD_TOO_LARGE => "body_too_large",
        StatusCode::URI_TOO_LONG => "uri_too_long",
        StatusCode::REQUEST_TIMEOUT => "request_timeout",
        StatusCode::NOT_FOUND => "route_not_found",
        s if s.is_server_error() => "internal",
        _ => "bad_request",
    };
    let (parts, body) = resp.into_parts();
    let text = axum::body::to_bytes(body, 4096)
        .await
        .ok()
        .and_then(|b| String::from_utf8(b.to_vec()).ok())
        .filter(|t| !t.trim().is_empty())
        .unwrap_or_else(|| {
            parts
                .status
                .canonical_reason()
                .unwrap_or("error")
                .to_string()
        });
    let mut out = ApiError::new(status, code, text, None).into_response();
    if let Some(a) = allow {
        out.headers_mut().insert(header::ALLOW, a);
    }
    out
}

/// A server-side error names files relative to the data directory: its absolute location is
/// the server's business (and tells a client where to aim).
pub async fn relative_paths(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let resp = next.run(req).await;
    if !resp.status().is_server_error() {
        return resp;
    }
    let (mut parts, body) = resp.into_parts();
    let Ok(bytes) = axum::body::to_bytes(body, 1 << 20).await else {
        return ApiError::new(parts.status, "internal", "error body unreadable", None)
            .into_response();
    };
    let root = st.svc.root().display().to_string();
    let text = String::from_utf8_lossy(&bytes);
    let scrubbed = if root.is_empty() || !text.contains(&root) {
        bytes
    } else {
        // Inside JSON strings a path's `/` stays as it is, so a plain replacement finds it.
        let t = text
            .replace(&format!("{root}/"), "")
            .replace(&root, "<data>");
        parts.headers.remove(header::CONTENT_LENGTH);
        t.into_bytes().into()
    };
    Response::from_parts(parts, axum::body::Body::from(scrubbed))
}

/// The per-request deadline of the query routes: 503 `deadline_exceeded` past it.
pub async fn deadline(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let limit = st.limits.query_deadline;
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(r) => r,
        Err(_) => ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "deadline_exceeded",
            format!(
                "the query did not finish within {:.3} s (--query-timeout-s)",
                limit.as_secs_f64()
            ),
            None,
        )
        .into_response(),
    }
}

/// The answer to a connection past `--max-connections`, written before it is closed.
pub fn overloaded_response() -> Vec<u8> {
    let body = serde_json::json!({"error": {
        "code": "overloaded",
        "message": "too many open connections; retry shortly",
        "field": null, "index": null}})
    .to_string();
    format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: {}\r\nretry-after: 1\r\nconnection: close\r\n\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// Timeouts and caps of the transport, shared by the accept loop and the guards.
#[derive(Debug, Clone)]
pub struct Limits {
    pub allowed_hosts: Arc<AllowedHosts>,
    /// A request head must arrive within this, counted from when the connection is ready for
    /// it (accepted, or idle after the previous answer): it bounds keep-alive idling too.
    pub header_timeout: Duration,
    /// A request body must arrive in full within this, counted from its head.
    pub body_timeout: Duration,
    /// Query routes answer within this or 503.
    pub query_deadline: Duration,
    /// Open connections served at once; the next are answered 503 and closed.
    pub max_connections: usize,
    /// How long a stop waits for in-flight requests.
    pub shutdown_grace: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            allowed_hosts: Arc::new(AllowedHosts::loopback()),
            header_timeout: Duration::from_secs(10),
            body_timeout: Duration::from_secs(60),
            query_deadline: Duration::from_secs(30),
            max_connections: 512,
            shutdown_grace: Duration::from_secs(30),
        }
    }
}

/// `Connection: close` on a response, for answers after which the connection is not reused.
pub fn close(mut r: Response) -> Response {
    r.headers_mut()
        .insert(header::CONNECTION, HeaderValue::from_static("close"));
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_names() {
        assert_eq!(host_name("localhost:7878"), "localhost");
        assert_eq!(host_name("[::1]:7878"), "::1");
        assert_eq!(host_name("::1"), "::1");
        assert_eq!(host_name("Evil.Example."), "evil.example");
        let a = AllowedHosts::parse("db.internal, 10.0.0.5");
        assert!(a.allows("db.internal") && a.allows("10.0.0.5") && !a.allows("localhost"));
        assert_eq!(AllowedHosts::parse("*"), AllowedHosts::Any);
    }
}
