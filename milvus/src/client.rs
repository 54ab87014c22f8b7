//! The connection, its deadlines and retries, and the collection-level (admin) operations.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use milvus::proto::common::{IndexState, LoadState, MsgType};
use milvus::proto::milvus::milvus_service_client::MilvusServiceClient;
use milvus::proto::milvus::{self as pb};
use prost::Message as _;
use tonic::transport::Endpoint;
use tracing::debug;

use crate::collection::RemoteCollection;
use crate::error::{Call, MilvusError};
use crate::schema::{index_params, parse_index_params, CollectionSpec, HnswParams, EMBEDDING};
use crate::transport::{
    base, rpc, ClientConfig, CollectionInfo, HasStatus, IndexProgress, Inner, MilvusClient,
    MAX_DECODE_BYTES,
};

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
    pub fn collection(&self, name: &str, spec: CollectionSpec) -> RemoteCollection {
        RemoteCollection::new(self.clone(), name, spec)
    }

    /// A handle on an existing collection (or alias), with the spec read from the server.
    pub async fn open(&self, name: &str) -> Result<RemoteCollection, MilvusError> {
        let info = self.describe(name).await?;
        Ok(RemoteCollection::new(self.clone(), name, info.spec))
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
    ) -> Result<RemoteCollection, MilvusError> {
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
    ) -> Result<RemoteCollection, MilvusError> {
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
        Ok(RemoteCollection::new(self.clone(), name, spec.clone()))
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
