//! The connection, its deadlines and retries, and the collection-level (admin) operations.

use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use milvus::proto::common::{ConsistencyLevel, IndexState, LoadState, MsgBase, MsgType, Status};
use milvus::proto::milvus::milvus_service_client::MilvusServiceClient;
use milvus::proto::milvus::{self as pb};
use prost::Message as _;
use serde::{Deserialize, Serialize};
use tonic::transport::{Channel, Endpoint};
use tracing::{debug, warn};

use crate::collection::Collection;
use crate::error::{Call, MilvusError};
use crate::schema::{index_params, parse_index_params, CollectionSpec, HnswParams, EMBEDDING};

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
const POLL: Duration = Duration::from_millis(200);
/// Results with raw modalities exceed tonic's 4 MiB default quickly.
const MAX_DECODE_BYTES: usize = 256 << 20;

pub(crate) struct Inner {
    pub url: String,
    pub cfg: ClientConfig,
    stub: MilvusServiceClient<Channel>,
    /// Largest timestamp of a write this client made; `Session` reads wait for it.
    last_write_ts: AtomicU64,
    /// A write answered without its timestamp (Milvus 2.3 deletes): `Session` reads are
    /// `Strong` until a later write reports one, which is then larger than the unknown one.
    unknown_write_ts: AtomicBool,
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

impl MilvusClient {
    /// Connect and check the server answers (a down server fails fast with `Unavailable`).
    pub async fn connect(url: &str, cfg: ClientConfig) -> Result<MilvusClient, MilvusError> {
        let client = MilvusClient::connect_lazy(url, cfg)?;
        let version = client.server_version().await?;
        debug!(url, version, "connected to milvus");
        Ok(client)
    }

    /// A client that connects on its first call (and reconnects after failures); for services
    /// that may start before Milvus does. Must be called inside a tokio runtime.
    pub fn connect_lazy(url: &str, cfg: ClientConfig) -> Result<MilvusClient, MilvusError> {
        let endpoint = Endpoint::from_shared(url.to_string())
            .map_err(|source| MilvusError::InvalidUrl {
                url: url.to_string(),
                source,
            })?
            .connect_timeout(cfg.connect_timeout)
            .tcp_nodelay(true)
            .http2_keep_alive_interval(Duration::from_secs(10))
            .keep_alive_timeout(Duration::from_secs(5))
            .keep_alive_while_idle(true);
        let stub = MilvusServiceClient::new(endpoint.connect_lazy())
            .max_decoding_message_size(MAX_DECODE_BYTES)
            .max_encoding_message_size(MAX_DECODE_BYTES);
        Ok(MilvusClient {
            inner: Arc::new(Inner {
                url: url.to_string(),
                cfg,
                stub,
                last_write_ts: AtomicU64::new(0),
                unknown_write_ts: AtomicBool::new(false),
            }),
        })
    }

    pub fn url(&self) -> &str {
        &self.inner.url
    }

    pub fn config(&self) -> &ClientConfig {
        &self.inner.cfg
    }

    /// Treat writes this client never saw (other processes', earlier runs') as pending: `Session`
    /// reads are `Strong` until this client's next write reports a timestamp, which the server
    /// orders after every write acknowledged before it. A process that opens a collection
    /// somebody else wrote to then sees those writes, and pays the `Strong` wait only until its
    /// own first write.
    pub fn sync_with_earlier_writes(&self) {
        self.inner.unknown_write_ts.store(true, Ordering::Release);
    }

    pub async fn server_version(&self) -> Result<String, MilvusError> {
        let inner = &*self.inner;
        let resp = rpc!(
            inner,
            "get_version",
            "",
            inner.deadline(),
            get_version,
            pb::GetVersionRequest {}
        )?;
        Ok(resp.version)
    }

    /// A handle on a collection (or alias) whose spec the caller knows; no call is made.
    pub fn collection(&self, name: &str, spec: CollectionSpec) -> Collection {
        Collection::new(self.clone(), name, spec)
    }

    /// A handle on an existing collection (or alias), with the spec read from the server.
    pub async fn open(&self, name: &str) -> Result<Collection, MilvusError> {
        let info = self.describe(name).await?;
        Ok(Collection::new(self.clone(), name, info.spec))
    }

    /// Whether a collection or alias of that name exists.
    pub async fn exists(&self, name: &str) -> Result<bool, MilvusError> {
        match self.describe_raw(name).await {
            Ok(_) => Ok(true),
            Err(MilvusError::NotFound { .. }) => Ok(false),
            Err(e) => Err(e),
        }
    }

    async fn describe_raw(
        &self,
        name: &str,
    ) -> Result<pb::DescribeCollectionResponse, MilvusError> {
        let inner = &*self.inner;
        rpc!(
            inner,
            "describe_collection",
            name,
            inner.deadline(),
            describe_collection,
            pb::DescribeCollectionRequest {
                base: base(MsgType::DescribeCollection),
                collection_name: name.to_string(),
                ..Default::default()
            }
        )
    }

    pub async fn describe(&self, name: &str) -> Result<CollectionInfo, MilvusError> {
        let resp = self.describe_raw(name).await?;
        let call = Call {
            url: &self.inner.url,
            op: "describe_collection",
        };
        let schema = resp
            .schema
            .as_ref()
            .ok_or_else(|| call.decode("no schema"))?;
        let mut spec =
            CollectionSpec::from_proto(schema).map_err(|m| MilvusError::SchemaMismatch {
                name: name.to_string(),
                difference: m,
            })?;
        spec.shards = u32::try_from(resp.shards_num).unwrap_or(1);
        if let Some(p) = self.index_params(name).await? {
            spec.index = p;
        }
        // Asked through an alias, Milvus 2.3 answers with the alias as the name: find the
        // collection by id.
        let real = if resp.aliases.iter().any(|a| a == name) {
            self.collection_name_of(resp.collection_id).await?
        } else {
            None
        };
        Ok(CollectionInfo {
            name: real.unwrap_or(resp.collection_name),
            spec,
            aliases: resp.aliases,
        })
    }

    async fn collection_name_of(&self, id: i64) -> Result<Option<String>, MilvusError> {
        let r = self.show_collections().await?;
        Ok(r.collection_ids
            .iter()
            .position(|&i| i == id)
            .and_then(|p| r.collection_names.get(p).cloned()))
    }

    /// The HNSW parameters of the embedding index, if one exists.
    async fn index_params(&self, name: &str) -> Result<Option<HnswParams>, MilvusError> {
        Ok(self
            .describe_index(name)
            .await?
            .and_then(|d| parse_index_params(&d.params)))
    }

    pub(crate) async fn describe_index(
        &self,
        name: &str,
    ) -> Result<Option<pb::IndexDescription>, MilvusError> {
        let inner = &*self.inner;
        let r = rpc!(
            inner,
            "describe_index",
            name,
            inner.deadline(),
            describe_index,
            pb::DescribeIndexRequest {
                base: base(MsgType::DescribeIndex),
                collection_name: name.to_string(),
                field_name: EMBEDDING.to_string(),
                ..Default::default()
            }
        );
        match r {
            Ok(resp) => Ok(resp.index_descriptions.into_iter().next()),
            // "index not found" is how a collection without an index answers.
            Err(MilvusError::Server { message, .. })
                if message.to_lowercase().contains("index not") =>
            {
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

    /// Create a collection with its HNSW index and load it, failing if the name is taken.
    pub async fn create_collection(
        &self,
        name: &str,
        spec: &CollectionSpec,
    ) -> Result<Collection, MilvusError> {
        spec.validate()?;
        if self.exists(name).await? {
            return Err(MilvusError::Spec(format!(
                "collection {name:?} already exists"
            )));
        }
        self.ensure_collection(name, spec).await
    }

    /// Create the collection if it is missing, else check its schema matches; then make sure
    /// it has its index and is loaded. Safe to repeat after any failure.
    pub async fn ensure_collection(
        &self,
        name: &str,
        spec: &CollectionSpec,
    ) -> Result<Collection, MilvusError> {
        spec.validate()?;
        let inner = &*self.inner;
        match self.describe(name).await {
            Ok(info) => {
                if let Some(d) = spec.schema_difference(&info.spec) {
                    return Err(MilvusError::SchemaMismatch {
                        name: name.to_string(),
                        difference: d,
                    });
                }
            }
            Err(MilvusError::NotFound { .. }) => {
                let schema = spec.to_proto(name).encode_to_vec();
                let created = rpc!(
                    inner,
                    "create_collection",
                    name,
                    inner.admin_deadline(),
                    create_collection,
                    pb::CreateCollectionRequest {
                        base: base(MsgType::CreateCollection),
                        collection_name: name.to_string(),
                        schema,
                        shards_num: spec.shards as i32,
                        consistency_level: inner.cfg.consistency.level() as i32,
                        ..Default::default()
                    }
                );
                match created {
                    Ok(_) => {}
                    // A retry after a lost answer, or a concurrent creator: fine if it matches.
                    Err(MilvusError::Server { message, .. })
                        if message.contains("already exist") =>
                    {
                        let info = self.describe(name).await?;
                        if let Some(d) = spec.schema_difference(&info.spec) {
                            return Err(MilvusError::SchemaMismatch {
                                name: name.to_string(),
                                difference: d,
                            });
                        }
                    }
                    Err(e) => return Err(e),
                }
            }
            Err(e) => return Err(e),
        }
        if self.describe_index(name).await?.is_none() {
            self.create_index(name, &spec.index).await?;
        }
        self.load(name).await?;
        Ok(Collection::new(self.clone(), name, spec.clone()))
    }

    pub(crate) async fn create_index(&self, name: &str, p: &HnswParams) -> Result<(), MilvusError> {
        let inner = &*self.inner;
        rpc!(
            inner,
            "create_index",
            name,
            inner.admin_deadline(),
            create_index,
            pb::CreateIndexRequest {
                base: base(MsgType::CreateIndex),
                collection_name: name.to_string(),
                field_name: EMBEDDING.to_string(),
                extra_params: index_params(p),
                index_name: EMBEDDING.to_string(),
                ..Default::default()
            }
        )?;
        Ok(())
    }

    pub(crate) async fn drop_index(&self, name: &str) -> Result<(), MilvusError> {
        let inner = &*self.inner;
        rpc!(
            inner,
            "drop_index",
            name,
            inner.admin_deadline(),
            drop_index,
            pb::DropIndexRequest {
                base: base(MsgType::DropIndex),
                collection_name: name.to_string(),
                field_name: EMBEDDING.to_string(),
                index_name: EMBEDDING.to_string(),
                ..Default::default()
            }
        )?;
        Ok(())
    }

    pub(crate) async fn index_progress(&self, name: &str) -> Result<IndexProgress, MilvusError> {
        let d = self.describe_index(name).await?.ok_or_else(|| {
            Call {
                url: &self.inner.url,
                op: "describe_index",
            }
            .decode(format!("{name} has no index"))
        })?;
        Ok(IndexProgress {
            indexed_rows: d.indexed_rows,
            total_rows: d.total_rows,
            pending_rows: d.pending_index_rows,
            finished: d.state == IndexState::Finished as i32 && d.indexed_rows >= d.total_rows,
        })
    }

    /// Load the collection into the query nodes and wait until it is fully loaded.
    pub(crate) async fn load(&self, name: &str) -> Result<(), MilvusError> {
        let inner = &*self.inner;
        let deadline = inner.admin_deadline();
        rpc!(
            inner,
            "load_collection",
            name,
            deadline,
            load_collection,
            pb::LoadCollectionRequest {
                base: base(MsgType::LoadCollection),
                collection_name: name.to_string(),
                replica_number: 1,
                ..Default::default()
            }
        )?;
        inner
            .wait_until("load_collection", deadline, || async {
                let r = rpc!(
                    inner,
                    "get_load_state",
                    name,
                    deadline,
                    get_load_state,
                    pb::GetLoadStateRequest {
                        base: base(MsgType::Undefined),
                        collection_name: name.to_string(),
                        ..Default::default()
                    }
                )?;
                Ok(r.state == LoadState::Loaded as i32)
            })
            .await
    }

    pub(crate) async fn release(&self, name: &str) -> Result<(), MilvusError> {
        let inner = &*self.inner;
        rpc!(
            inner,
            "release_collection",
            name,
            inner.admin_deadline(),
            release_collection,
            pb::ReleaseCollectionRequest {
                base: base(MsgType::ReleaseCollection),
                collection_name: name.to_string(),
                ..Default::default()
            }
        )?;
        Ok(())
    }

    /// Drop a collection; `Ok(false)` if it did not exist.
    pub async fn drop_collection(&self, name: &str) -> Result<bool, MilvusError> {
        let inner = &*self.inner;
        if !self.exists(name).await? {
            return Ok(false);
        }
        let r = rpc!(
            inner,
            "drop_collection",
            name,
            inner.admin_deadline(),
            drop_collection,
            pb::DropCollectionRequest {
                base: base(MsgType::DropCollection),
                collection_name: name.to_string(),
                ..Default::default()
            }
        );
        match r {
            Ok(_) => Ok(true),
            Err(MilvusError::NotFound { .. }) => Ok(false),
            Err(e) => Err(e),
        }
    }

    /// Names of the collections on the server.
    pub async fn list_collections(&self) -> Result<Vec<String>, MilvusError> {
        Ok(self.show_collections().await?.collection_names)
    }

    async fn show_collections(&self) -> Result<pb::ShowCollectionsResponse, MilvusError> {
        let inner = &*self.inner;
        rpc!(
            inner,
            "show_collections",
            "",
            inner.deadline(),
            show_collections,
            pb::ShowCollectionsRequest {
                base: base(MsgType::ShowCollections),
                ..Default::default()
            }
        )
    }

    /// Point `alias` at `collection`, creating the alias if needed. The switch is atomic: a read
    /// through the alias sees either the old or the new collection, never a mix.
    pub async fn point_alias(&self, alias: &str, collection: &str) -> Result<(), MilvusError> {
        let inner = &*self.inner;
        let req = pb::AlterAliasRequest {
            base: base(MsgType::AlterAlias),
            collection_name: collection.to_string(),
            alias: alias.to_string(),
            ..Default::default()
        };
        let altered = rpc!(
            inner,
            "alter_alias",
            alias,
            inner.admin_deadline(),
            alter_alias,
            req
        );
        match altered {
            Ok(_) => Ok(()),
            // No such alias yet (servers word this differently): create it.
            Err(MilvusError::Server { .. } | MilvusError::NotFound { .. }) => {
                rpc!(
                    inner,
                    "create_alias",
                    alias,
                    inner.admin_deadline(),
                    create_alias,
                    pb::CreateAliasRequest {
                        base: base(MsgType::CreateAlias),
                        collection_name: collection.to_string(),
                        alias: alias.to_string(),
                        ..Default::default()
                    }
                )?;
                Ok(())
            }
            Err(e) => Err(e),
        }
    }

    pub async fn drop_alias(&self, alias: &str) -> Result<(), MilvusError> {
        let inner = &*self.inner;
        rpc!(
            inner,
            "drop_alias",
            alias,
            inner.admin_deadline(),
            drop_alias,
            pb::DropAliasRequest {
                base: base(MsgType::DropAlias),
                alias: alias.to_string(),
                ..Default::default()
            }
        )?;
        Ok(())
    }
}
