//! The connection: deadlines, bounded retries, consistency, and the call plumbing every
//! operation goes through.

use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use milvus::proto::common::{ConsistencyLevel, MsgBase, MsgType, Status};
use milvus::proto::milvus::milvus_service_client::MilvusServiceClient;
use milvus::proto::milvus::{self as pb};
use serde::{Deserialize, Serialize};
use tonic::transport::Channel;
use tracing::warn;

use crate::error::{Call, MilvusError};
use crate::schema::CollectionSpec;

/// Read consistency. A write acknowledged by this client is visible to the next read at `Strong`
/// (any client) and `Session` (this client only); `Bounded` and `Eventually` may miss it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Consistency {
    Strong,
    Session,
    Bounded,
    Eventually,
}

impl Consistency {
    pub fn parse(s: &str) -> Option<Consistency> {
        match s.to_ascii_lowercase().as_str() {
            "strong" => Some(Consistency::Strong),
            "session" => Some(Consistency::Session),
            "bounded" => Some(Consistency::Bounded),
            "eventually" => Some(Consistency::Eventually),
            _ => None,
        }
    }

    pub(crate) fn level(self) -> ConsistencyLevel {
        match self {
            Consistency::Strong => ConsistencyLevel::Strong,
            Consistency::Session => ConsistencyLevel::Session,
            Consistency::Bounded => ConsistencyLevel::Bounded,
            Consistency::Eventually => ConsistencyLevel::Eventually,
        }
    }
}

#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// Deadline of one data call, all retries included.
    pub timeout: Duration,
    /// Deadline of creating, indexing, loading and flushing a collection (server-side work).
    pub admin_timeout: Duration,
    /// Bound on opening a TCP connection (a blackholed address would otherwise take minutes).
    pub connect_timeout: Duration,
    /// Retries of a transient failure (unavailable, throttled), within the deadline.
    pub retries: u32,
    /// First retry delay; doubles per retry up to one second.
    pub backoff: Duration,
    pub consistency: Consistency,
    /// Read the rows a batch replaces first, so a batch that fails part-way can be undone.
    pub atomic_batches: bool,
    /// Upper bound on one insert request (the server refuses messages over 64 MiB).
    pub max_request_bytes: usize,
}

impl Default for ClientConfig {
    fn default() -> Self {
        ClientConfig {
            timeout: Duration::from_secs(10),
            admin_timeout: Duration::from_secs(180),
            connect_timeout: Duration::from_secs(3),
            retries: 3,
            backoff: Duration::from_millis(100),
            consistency: Consistency::Strong,
            atomic_batches: true,
            max_request_bytes: 16 << 20,
        }
    }
}

const MAX_BACKOFF: Duration = Duration::from_secs(1);
/// Poll interval while waiting for server-side work (load, index, flush).
pub(crate) const POLL: Duration = Duration::from_millis(200);
/// Results with raw modalities exceed tonic's 4 MiB default quickly.
pub(crate) const MAX_DECODE_BYTES: usize = 256 << 20;

pub(crate) struct Inner {
    pub url: String,
    pub cfg: ClientConfig,
    pub(crate) stub: MilvusServiceClient<Channel>,
    /// Largest timestamp of a write this client made; `Session` reads wait for it.
    pub(crate) last_write_ts: AtomicU64,
    /// A write answered without its timestamp (Milvus 2.3 deletes): `Session` reads are
    /// `Strong` until a later write reports one, which is then larger than the unknown one.
    pub(crate) unknown_write_ts: AtomicBool,
}

/// A Milvus connection (cheap to clone; all clones share one HTTP/2 channel).
#[derive(Clone)]
pub struct MilvusClient {
    pub(crate) inner: Arc<Inner>,
}

/// What a server holds under a name.
#[derive(Debug, Clone)]
pub struct CollectionInfo {
    /// The collection's own name (differs from the name asked for when that was an alias).
    pub name: String,
    pub spec: CollectionSpec,
    pub aliases: Vec<String>,
}

/// Index build progress.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IndexProgress {
    pub indexed_rows: i64,
    pub total_rows: i64,
    pub pending_rows: i64,
    pub finished: bool,
}

pub(crate) trait HasStatus {
    fn status(&self) -> Option<&Status>;
}

impl HasStatus for Status {
    fn status(&self) -> Option<&Status> {
        Some(self)
    }
}

macro_rules! has_status {
    ($($t:ty),*) => {$(
        impl HasStatus for $t {
            fn status(&self) -> Option<&Status> {
                self.status.as_ref()
            }
        }
    )*};
}

has_status!(
    pb::BoolResponse,
    pb::DescribeCollectionResponse,
    pb::DescribeIndexResponse,
    pb::GetLoadStateResponse,
    pb::GetLoadingProgressResponse,
    pb::GetVersionResponse,
    pb::FlushResponse,
    pb::GetFlushStateResponse,
    pb::MutationResult,
    pb::QueryResults,
    pb::SearchResults,
    pb::ShowCollectionsResponse
);

/// One RPC with the client's deadline and retries: `rpc!(inner, "op", name, deadline, method, req)`.
macro_rules! rpc {
    ($inner:expr, $op:expr, $name:expr, $deadline:expr, $method:ident, $req:expr) => {{
        let inner: &Inner = $inner;
        let call = Call {
            url: &inner.url,
            op: $op,
        };
        let name: &str = $name;
        let req = $req;
        inner
            .with_retry(call, $deadline, |mut stub, t| {
                let req = req.clone();
                async move {
                    let mut r = tonic::Request::new(req);
                    r.set_timeout(t);
                    let resp = stub
                        .$method(r)
                        .await
                        .map_err(|s| call.grpc(s, t))?
                        .into_inner();
                    call.check(HasStatus::status(&resp), name, t)?;
                    Ok(resp)
                }
            })
            .await
    }};
}
pub(crate) use rpc;

pub(crate) fn base(t: MsgType) -> Option<MsgBase> {
    Some(MsgBase::new(t))
}

impl Inner {
    pub(crate) fn deadline(&self) -> Instant {
        Instant::now() + self.cfg.timeout
    }

    pub(crate) fn admin_deadline(&self) -> Instant {
        Instant::now() + self.cfg.admin_timeout
    }

    /// Run `attempt` until it succeeds, fails for good, runs out of retries or passes `deadline`.
    /// Each attempt gets the time left as its gRPC deadline (the server stops work past it too).
    pub(crate) async fn with_retry<T, F, Fut>(
        &self,
        call: Call<'_>,
        deadline: Instant,
        mut attempt: F,
    ) -> Result<T, MilvusError>
    where
        F: FnMut(MilvusServiceClient<Channel>, Duration) -> Fut,
        Fut: Future<Output = Result<T, MilvusError>>,
    {
        let started = Instant::now();
        let mut delay = self.cfg.backoff;
        let mut tries = 0;
        loop {
            let remaining = deadline.saturating_duration_since(Instant::now());
            if remaining.is_zero() {
                return Err(call.timeout(started.elapsed()));
            }
            let result = match tokio::time::timeout(
                remaining,
                attempt(self.stub.clone(), remaining),
            )
            .await
            {
                Ok(r) => r,
                Err(_) => Err(call.timeout(started.elapsed())),
            };
            match result {
                Err(e) if e.is_retryable() && tries < self.cfg.retries => {
                    tries += 1;
                    let left = deadline.saturating_duration_since(Instant::now());
                    warn!(url = %self.url, op = call.op, try_ = tries, error = %e, "retrying");
                    if left <= delay {
                        // Sleeping would pass the deadline: report the failure itself.
                        return Err(e);
                    }
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(MAX_BACKOFF);
                }
                r => return r,
            }
        }
    }

    pub(crate) fn note_write(&self, ts: u64) {
        if ts == 0 {
            self.unknown_write_ts.store(true, Ordering::Release);
        } else {
            self.last_write_ts.fetch_max(ts, Ordering::AcqRel);
            self.unknown_write_ts.store(false, Ordering::Release);
        }
    }

    /// (guarantee timestamp, consistency level) for a read at `c`. The server reads the
    /// timestamp as: 0 = now (strong), 1 = any (eventually), 2 = now minus its grace time
    /// (bounded), else a write timestamp to wait for (session).
    pub(crate) fn read_guarantee(&self, c: Consistency) -> (u64, i32) {
        let c = if c == Consistency::Session && self.unknown_write_ts.load(Ordering::Acquire) {
            Consistency::Strong
        } else {
            c
        };
        let ts = match c {
            Consistency::Strong => 0,
            Consistency::Eventually => 1,
            Consistency::Bounded => 2,
            Consistency::Session => self.last_write_ts.load(Ordering::Acquire).max(1),
        };
        (ts, c.level() as i32)
    }

    /// Poll `check` every [`POLL`] until it returns true or `deadline` passes.
    pub(crate) async fn wait_until<F, Fut>(
        &self,
        op: &'static str,
        deadline: Instant,
        mut check: F,
    ) -> Result<(), MilvusError>
    where
        F: FnMut() -> Fut,
        Fut: Future<Output = Result<bool, MilvusError>>,
    {
        let started = Instant::now();
        loop {
            if check().await? {
                return Ok(());
            }
            if Instant::now() + POLL >= deadline {
                return Err(Call { url: &self.url, op }.timeout(started.elapsed()));
            }
            tokio::time::sleep(POLL).await;
        }
    }
}
