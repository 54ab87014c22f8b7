//! API keys: a full-access key and a read-only key, sent as `api-key: KEY` or `Authorization:
//! Bearer KEY`. Every route has a class ([`classify`], one table): the probes are open, reads
//! take either key, writes only the full-access one. Keys are compared as SHA-256 digests in
//! constant time, so neither their bytes nor their length leak through timing.
//!
//! Without a key configured every route is open; [`check_bind`] then refuses any address but
//! loopback unless the operator explicitly allows it.

use std::fmt;
use std::net::SocketAddr;
use std::str::FromStr;

use axum::extract::{MatchedPath, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use super::error::ApiError;
use super::AppState;

/// Longest accepted key, in bytes (a header line is bounded anyway; this keeps config sane).
pub const MAX_KEY_LEN: usize = 4096;

/// A key as configured. Its `Debug` and `Display` never show it, so it cannot reach a log.
#[derive(Clone, PartialEq, Eq)]
pub struct ApiKey(String);

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum KeyError {
    #[error("an API key may not be empty")]
    Empty,
    #[error("an API key is at most {MAX_KEY_LEN} bytes")]
    TooLong,
    /// Only what a header value can carry verbatim: visible ASCII.
    #[error("an API key may only hold visible ASCII characters (no spaces or control characters)")]
    Charset,
    #[error("the read-only API key needs a full-access key too (--api-key)")]
    ReadOnlyAlone,
    #[error("the read-only API key must differ from the full-access one")]
    Same,
}

impl FromStr for ApiKey {
    type Err = KeyError;

    fn from_str(s: &str) -> Result<Self, KeyError> {
        if s.is_empty() {
            Err(KeyError::Empty)
        } else if s.len() > MAX_KEY_LEN {
            Err(KeyError::TooLong)
        } else if !s.bytes().all(|b| b.is_ascii_graphic()) {
            Err(KeyError::Charset)
        } else {
            Ok(ApiKey(s.to_string()))
        }
    }
}

impl fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("ApiKey(<redacted>)")
    }
}

impl fmt::Display for ApiKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("<redacted>")
    }
}

fn digest(b: &[u8]) -> [u8; 32] {
    Sha256::digest(b).into()
}

/// The keys a server accepts (none: every route is open).
#[derive(Clone, Default)]
pub struct ApiKeys {
    full: Option<[u8; 32]>,
    read_only: Option<[u8; 32]>,
}

impl fmt::Debug for ApiKeys {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ApiKeys")
            .field("full", &self.full.is_some())
            .field("read_only", &self.read_only.is_some())
            .finish()
    }
}

/// What a request's key allows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Access {
    Full,
    ReadOnly,
}

impl ApiKeys {
    /// No keys: every route is open.
    pub fn none() -> ApiKeys {
        ApiKeys::default()
    }

    /// A full-access key and optionally a read-only one. A read-only key alone is refused: a
    /// server nobody can write to is a configuration mistake, not a mode.
    pub fn new(full: Option<&ApiKey>, read_only: Option<&ApiKey>) -> Result<ApiKeys, KeyError> {
        match (full, read_only) {
            (None, Some(_)) => Err(KeyError::ReadOnlyAlone),
            (Some(f), Some(r)) if f == r => Err(KeyError::Same),
            _ => Ok(ApiKeys {
                full: full.map(|k| digest(k.0.as_bytes())),
                read_only: read_only.map(|k| digest(k.0.as_bytes())),
            }),
        }
    }

    /// Whether any key is configured (else every route is open).
    pub fn enabled(&self) -> bool {
        self.full.is_some()
    }

    /// Both digests are compared whatever the first answer, so the time taken does not say
    /// which key a request came close to.
    fn access(&self, presented: &[u8]) -> Option<Access> {
        let d = digest(presented);
        let full = self.full.map_or(0u8, |k| k.ct_eq(&d).unwrap_u8());
        let ro = self.read_only.map_or(0u8, |k| k.ct_eq(&d).unwrap_u8());
        if full == 1 {
            Some(Access::Full)
        } else if ro == 1 {
            Some(Access::ReadOnly)
        } else {
            None
        }
    }
}

/// What a route needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RouteClass {
    /// Probes: answered without a key.
    Open,
    /// Reads and queries: either key.
    Read,
    /// Everything that changes data, starts work or calls out: the full-access key.
    Write,
}

/// The routes whose class differs from their method's default ([`classify`]): the probes, the
/// POST routes that only read, and the snapshot download. A route missing here is a read if it is GET or HEAD and a
/// write otherwise, so a new POST, PUT or DELETE route is guarded as a write until listed.
pub const ROUTE_CLASSES: &[(Method, &str, RouteClass)] = &[
    (Method::GET, "/healthz", RouteClass::Open),
    (Method::GET, "/livez", RouteClass::Open),
    (Method::GET, "/readyz", RouteClass::Open),
    (Method::POST, "/v1/collections/{c}/query", RouteClass::Read),
    (
        Method::POST,
        "/v1/collections/{c}/query/batch",
        RouteClass::Read,
    ),
    (Method::POST, "/v1/collections/{c}/prompt", RouteClass::Read),
    (Method::POST, "/v1/collections/{c}/verify", RouteClass::Read),
    (
        Method::POST,
        "/v1/collections/{c}/experiences/get",
        RouteClass::Read,
    ),
    (
        Method::POST,
        "/v1/collections/{c}/experiences/scroll",
        RouteClass::Read,
    ),
    (
        Method::POST,
        "/v1/collections/{c}/experiences/count",
        RouteClass::Read,
    ),
    // A snapshot download is the whole collection, payloads and all: a backup, which the
    // read-only key (meant for query clients) does not take away.
    (
        Method::GET,
        "/v1/collections/{c}/snapshots/{name}",
        RouteClass::Write,
    ),
];

/// The class of a request: its entry in [`ROUTE_CLASSES`], else its method's default. `route`
/// is the matched route template (`/v1/collections/{c}/query`), `None` for an unknown path.
pub fn classify(method: &Method, route: Option<&str>) -> RouteClass {
    // HEAD is answered by the GET route.
    let m = if *method == Method::HEAD {
        &Method::GET
    } else {
        method
    };
    if let Some(route) = route {
        if let Some((_, _, class)) = ROUTE_CLASSES
            .iter()
            .find(|(rm, rr, _)| rm == m && *rr == route)
        {
            return *class;
        }
    }
    if *m == Method::GET || *m == Method::OPTIONS {
        RouteClass::Read
    } else {
        RouteClass::Write
    }
}

/// The key a request presents: the `api-key` header, else a bearer token.
fn presented(headers: &HeaderMap) -> Option<&[u8]> {
    if let Some(v) = headers.get("api-key") {
        return Some(v.as_bytes());
    }
    let auth = headers.get(header::AUTHORIZATION)?.as_bytes();
    let (scheme, token) = auth.split_at(auth.iter().position(|b| *b == b' ')?);
    scheme
        .eq_ignore_ascii_case(b"bearer")
        .then(|| token.trim_ascii())
}

fn unauthorized(message: &str) -> Response {
    let mut r = ApiError::new(
        StatusCode::UNAUTHORIZED,
        "unauthorized",
        message,
        Some("api-key"),
    )
    .into_response();
    r.headers_mut().insert(
        header::WWW_AUTHENTICATE,
        HeaderValue::from_static("Bearer realm=\"safeauto-db\""),
    );
    r
}

/// The middleware: 401 without a key or with an unknown one, 403 for a read-only key on a
/// write route. The key itself is never logged or echoed.
pub async fn require_key(
    State(st): State<AppState>,
    matched: Option<MatchedPath>,
    req: Request,
    next: Next,
) -> Response {
    if !st.keys.enabled() {
        return next.run(req).await;
    }
    let class = classify(req.method(), matched.as_ref().map(MatchedPath::as_str));
    if class == RouteClass::Open {
        return next.run(req).await;
    }
    let Some(key) = presented(req.headers()) else {
        return unauthorized(
            "this server needs an API key: send `api-key: KEY` or `Authorization: Bearer KEY`",
        );
    };
    match (st.keys.access(key), class) {
        (None, _) => unauthorized("the API key is not valid"),
        (Some(Access::ReadOnly), RouteClass::Write) => ApiError::new(
            StatusCode::FORBIDDEN,
            "forbidden",
            "this API key is read-only; this route changes data and needs the full-access key",
            Some("api-key"),
        )
        .into_response(),
        _ => next.run(req).await,
    }
}

/// Refuse to serve a non-loopback address without keys unless the operator said so.
pub fn check_bind(
    addr: &SocketAddr,
    keys: &ApiKeys,
    allow_unauthenticated: bool,
) -> std::io::Result<()> {
    if keys.enabled() || allow_unauthenticated || addr.ip().is_loopback() {
        return Ok(());
    }
    Err(std::io::Error::new(
        std::io::ErrorKind::PermissionDenied,
        format!(
            "refusing to serve {addr} without an API key: anyone who can reach it could read, \
             write and delete data. Set --api-key (or SAFEAUTO_API_KEY), bind a loopback \
             address, or pass --allow-unauthenticated to serve it open on purpose"
        ),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(s: &str) -> ApiKey {
        s.parse().unwrap()
    }

    #[test]
    fn routes_default_by_method_and_the_table_overrides() {
        let c = |m: Method, r: &str| classify(&m, Some(r));
        assert_eq!(c(Method::GET, "/readyz"), RouteClass::Open);
        assert_eq!(c(Method::HEAD, "/livez"), RouteClass::Open);
        assert_eq!(c(Method::GET, "/v1/collections"), RouteClass::Read);
        assert_eq!(
            c(Method::POST, "/v1/collections/{c}/query"),
            RouteClass::Read
        );
        assert_eq!(
            c(Method::POST, "/v1/collections/{c}/experiences"),
            RouteClass::Write
        );
        // A route nobody listed yet is a write.
        assert_eq!(
            c(Method::PUT, "/v1/collections/{c}/something-new"),
            RouteClass::Write
        );
        assert_eq!(c(Method::DELETE, "/v1/collections/{c}"), RouteClass::Write);
        // A probe path under another method is not open.
        assert_eq!(c(Method::POST, "/healthz"), RouteClass::Write);
        assert_eq!(classify(&Method::GET, None), RouteClass::Read);
        assert_eq!(classify(&Method::POST, None), RouteClass::Write);
    }

    #[test]
    fn keys_grant_their_access_and_nothing_else() {
        let k = ApiKeys::new(Some(&key("full-key")), Some(&key("ro-key"))).unwrap();
        assert_eq!(k.access(b"full-key"), Some(Access::Full));
        assert_eq!(k.access(b"ro-key"), Some(Access::ReadOnly));
        assert_eq!(k.access(b"full-ke"), None);
        assert_eq!(k.access(b""), None);
        assert_eq!(
            ApiKeys::new(None, Some(&key("ro"))).unwrap_err(),
            KeyError::ReadOnlyAlone
        );
        assert_eq!(
            ApiKeys::new(Some(&key("a")), Some(&key("a"))).unwrap_err(),
            KeyError::Same
        );
        assert_eq!("".parse::<ApiKey>().unwrap_err(), KeyError::Empty);
        assert_eq!("a b".parse::<ApiKey>().unwrap_err(), KeyError::Charset);
        assert!(!format!("{:?} {}", key("secret1"), key("secret1")).contains("secret1"));
        assert!(!format!("{k:?}").contains("full-key"));
    }

    #[test]
    fn both_header_forms_are_read() {
        let mut h = HeaderMap::new();
        h.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("bearer  tok"),
        );
        assert_eq!(presented(&h), Some(&b"tok"[..]));
        h.insert(header::AUTHORIZATION, HeaderValue::from_static("Basic tok"));
        assert_eq!(presented(&h), None);
        h.insert("api-key", HeaderValue::from_static("k2"));
        assert_eq!(presented(&h), Some(&b"k2"[..]));
    }

    #[test]
    fn open_non_loopback_binds_need_consent() {
        let public: SocketAddr = "0.0.0.0:7878".parse().unwrap();
        let local: SocketAddr = "127.0.0.1:7878".parse().unwrap();
        let none = ApiKeys::none();
        let e = check_bind(&public, &none, false).unwrap_err();
        assert!(e.to_string().contains("--allow-unauthenticated"), "{e}");
        assert!(check_bind(&public, &none, true).is_ok());
        assert!(check_bind(&local, &none, false).is_ok());
        let keys = ApiKeys::new(Some(&key("k")), None).unwrap();
        assert!(check_bind(&public, &keys, false).is_ok());
    }
}
