//! Row-level operations on one collection (or alias).

use std::collections::{HashMap, HashSet};
use std::time::Instant;

use milvus::proto::common::{
    KeyValuePair, MsgType, PlaceholderGroup, PlaceholderType, PlaceholderValue,
};
use milvus::proto::milvus::{self as pb, search_request::SearchInput};
use milvus::proto::schema::{field_data, i_ds, scalar_field, ScalarField};
use prost::Message as _;

use crate::error::{Call, ErrorKind, MilvusError};
use crate::filter::Expr;
use crate::row::{column_rows, decode, encode, Fields, Row};
use crate::schema::{CollectionSpec, HnswParams, EMBEDDING};
use crate::transport::{base, rpc, Consistency, HasStatus, IndexProgress, Inner, MilvusClient};

/// Ids per `id in [...]` expression.
const IDS_PER_EXPR: usize = 1_000;
/// Milvus 2.3's cap on `offset + limit` of one query and on top-k.
pub const MAX_WINDOW: usize = 16_384;

/// One search hit; `row` holds the fields asked for.
#[derive(Debug, Clone, PartialEq)]
pub struct Hit {
    pub id: String,
    /// Inner product with the query.
    pub score: f32,
    pub row: Row,
}

#[derive(Debug, Clone)]
pub struct SearchParams {
    pub k: usize,
    /// HNSW search breadth (raised to `k` when smaller, as Milvus requires).
    pub ef: Option<usize>,
    pub filter: Expr,
    pub fields: Fields,
}

impl SearchParams {
    pub fn top(k: usize) -> SearchParams {
        SearchParams {
            k,
            ef: None,
            filter: Expr::All,
            fields: Fields::HIT,
        }
    }
}

/// The result of a batch write.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriteOutcome {
    pub rows: usize,
    /// Ids that did not exist before the batch (known when batches are atomic).
    pub created: Option<Vec<String>>,
    /// Milvus timestamp of the last request; reads at `Session` consistency wait for it.
    pub timestamp: u64,
}

/// One page of a scroll.
#[derive(Debug, Clone)]
pub struct Page {
    pub rows: Vec<Row>,
    /// Pass as `after` for the next page; `None` when this was the last one.
    pub next: Option<String>,
}

#[derive(Clone)]
pub struct RemoteCollection {
    client: MilvusClient,
    name: String,
    spec: CollectionSpec,
}

impl RemoteCollection {
    pub(crate) fn new(client: MilvusClient, name: &str, spec: CollectionSpec) -> RemoteCollection {
        RemoteCollection {
            client,
            name: name.to_string(),
            spec,
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn spec(&self) -> &CollectionSpec {
        &self.spec
    }

    fn inner(&self) -> &Inner {
        &self.client.inner
    }

    fn call(&self, op: &'static str) -> Call<'_> {
        Call {
            url: &self.inner().url,
            op,
        }
    }

    /// Write rows (insert or replace by id). All or nothing: a batch that fails part-way is
    /// rolled back (with `atomic_batches`) and reported as [`MilvusError::BatchRolledBack`], or
    /// reported as [`MilvusError::BatchInDoubt`] when that is impossible; never as success.
    /// `progress(rows_written, rows_total)` is called after each request.
    pub async fn upsert(
        &self,
        rows: &[Row],
        mut progress: impl FnMut(usize, usize),
    ) -> Result<WriteOutcome, MilvusError> {
        let mut seen = HashSet::with_capacity(rows.len());
        for r in rows {
            r.validate(&self.spec)?;
            if !seen.insert(r.id.as_str()) {
                return Err(MilvusError::InvalidRow {
                    id: r.id.clone(),
                    message: "id appears twice in the batch".into(),
                });
            }
        }
        let ids: Vec<&str> = rows.iter().map(|r| r.id.as_str()).collect();
        let before = self.before_image(&ids).await?;
        let mut done = 0;
        let mut ts = 0;
        for chunk in self.chunks(rows) {
            match self.upsert_request(chunk).await {
                Ok(t) => {
                    ts = ts.max(t);
                    done += chunk.len();
                    progress(done, rows.len());
                }
                Err(e) => {
                    let attempted: Vec<&str> = ids[..done + chunk.len()].to_vec();
                    return Err(self.abort(rows.len(), &attempted, before, e).await);
                }
            }
        }
        Ok(WriteOutcome {
            rows: rows.len(),
            created: before.map(|b| {
                ids.iter()
                    .filter(|id| !b.contains_key(**id))
                    .map(|s| s.to_string())
                    .collect()
            }),
            timestamp: ts,
        })
    }

    /// Delete rows by id; returns the ids that existed, in the order given. All or nothing, as
    /// [`RemoteCollection::upsert`].
    pub async fn delete(&self, ids: &[String]) -> Result<Vec<String>, MilvusError> {
        let refs: Vec<&str> = ids.iter().map(String::as_str).collect();
        let before = self.before_image(&refs).await?;
        let existing: Vec<String> = match &before {
            Some(b) => ids
                .iter()
                .filter(|id| b.contains_key(id.as_str()))
                .cloned()
                .collect(),
            None => {
                let found: HashSet<String> = self
                    .get_at(&refs, Fields::ID_ONLY, self.own_reads())
                    .await?
                    .into_iter()
                    .map(|r| r.id)
                    .collect();
                ids.iter()
                    .filter(|id| found.contains(*id))
                    .cloned()
                    .collect()
            }
        };
        let mut done = 0;
        for chunk in existing.chunks(IDS_PER_EXPR) {
            match self.delete_request(chunk).await {
                Ok(()) => done += chunk.len(),
                Err(e) => {
                    let attempted: Vec<&str> = existing[..done + chunk.len()]
                        .iter()
                        .map(String::as_str)
                        .collect();
                    return Err(self.abort(existing.len(), &attempted, before, e).await);
                }
            }
        }
        Ok(existing)
    }

    /// Delete the rows matching a filter; returns their ids. The matching ids are read first, so
    /// rows written after that read are not deleted.
    pub async fn delete_where(&self, filter: &Expr) -> Result<Vec<String>, MilvusError> {
        let mut ids = Vec::new();
        let mut after: Option<String> = None;
        loop {
            let page = self
                .scroll_at(
                    filter,
                    Fields::ID_ONLY,
                    MAX_WINDOW,
                    after.as_deref(),
                    Consistency::Strong,
                )
                .await?;
            ids.extend(page.rows.into_iter().map(|r| r.id));
            match page.next {
                Some(n) => after = Some(n),
                None => break,
            }
        }
        self.delete(&ids).await
    }

    /// Rows by id, in the order given; missing ids are skipped.
    pub async fn get(&self, ids: &[String], fields: Fields) -> Result<Vec<Row>, MilvusError> {
        let refs: Vec<&str> = ids.iter().map(String::as_str).collect();
        self.get_at(&refs, fields, self.inner().cfg.consistency)
            .await
    }

    async fn get_at(
        &self,
        ids: &[&str],
        fields: Fields,
        consistency: Consistency,
    ) -> Result<Vec<Row>, MilvusError> {
        let mut by_id: HashMap<String, Row> = HashMap::with_capacity(ids.len());
        for chunk in ids.chunks(IDS_PER_EXPR) {
            let expr = Expr::has_id(chunk).render(&self.spec)?;
            for row in self.query_raw(&expr, fields, None, consistency).await? {
                by_id.insert(row.id.clone(), row);
            }
        }
        Ok(ids.iter().filter_map(|id| by_id.remove(*id)).collect())
    }

    /// Rows matching a filter, `offset + limit <= MAX_WINDOW` (Milvus's query window).
    pub async fn query(
        &self,
        filter: &Expr,
        fields: Fields,
        limit: usize,
        offset: usize,
    ) -> Result<Vec<Row>, MilvusError> {
        let expr = filter.render(&self.spec)?;
        self.query_raw(
            &expr,
            fields,
            Some((limit, offset)),
            self.inner().cfg.consistency,
        )
        .await
    }

    /// A page of rows in id order, starting after `after`: every row that exists for the whole
    /// scroll is returned exactly once, however many pages it takes.
    pub async fn scroll(
        &self,
        filter: &Expr,
        fields: Fields,
        page_size: usize,
        after: Option<&str>,
    ) -> Result<Page, MilvusError> {
        self.scroll_at(
            filter,
            fields,
            page_size,
            after,
            self.inner().cfg.consistency,
        )
        .await
    }

    async fn scroll_at(
        &self,
        filter: &Expr,
        fields: Fields,
        page_size: usize,
        after: Option<&str>,
        consistency: Consistency,
    ) -> Result<Page, MilvusError> {
        use crate::filter::{CmpOp, Field, Literal};
        let page_size = page_size.clamp(1, MAX_WINDOW);
        // Ids are non-empty, so `id > ""` starts at the first row.
        let cursor = Expr::Cmp(
            Field::Id,
            CmpOp::Gt,
            Literal::Str(after.unwrap_or("").into()),
        );
        let expr = cursor.and(filter.clone()).render(&self.spec)?;
        // Milvus returns a limited query's rows in primary-key order (it merges segments by
        // key), so the first `page_size` rows past the cursor are the next page.
        let mut rows = self
            .query_raw(&expr, fields, Some((page_size, 0)), consistency)
            .await?;
        rows.sort_by(|a, b| a.id.cmp(&b.id));
        let next = (rows.len() == page_size)
            .then(|| rows.last().map(|r| r.id.clone()))
            .flatten();
        Ok(Page { rows, next })
    }

    /// Number of rows matching a filter.
    pub async fn count(&self, filter: &Expr) -> Result<u64, MilvusError> {
        let expr = if filter.is_all() {
            String::new()
        } else {
            filter.render(&self.spec)?
        };
        let r = self
            .query_request(
                "count",
                expr,
                vec!["count(*)".into()],
                vec![],
                self.inner().cfg.consistency,
            )
            .await?;
        let n = r.fields_data.iter().find_map(|f| match &f.field {
            Some(field_data::Field::Scalars(ScalarField {
                data: Some(scalar_field::Data::LongData(l)),
                ..
            })) => l.data.first().copied(),
            _ => None,
        });
        n.and_then(|n| u64::try_from(n).ok())
            .ok_or_else(|| self.call("count").decode("no count(*) in the answer"))
    }

    async fn query_request(
        &self,
        op: &'static str,
        expr: String,
        output_fields: Vec<String>,
        query_params: Vec<KeyValuePair>,
        consistency: Consistency,
    ) -> Result<pb::QueryResults, MilvusError> {
        let inner = self.inner();
        let (guarantee_timestamp, consistency_level) = inner.read_guarantee(consistency);
        rpc!(
            inner,
            op,
            &self.name,
            inner.deadline(),
            query,
            pb::QueryRequest {
                base: base(MsgType::Retrieve),
                collection_name: self.name.clone(),
                expr,
                output_fields,
                query_params,
                guarantee_timestamp,
                consistency_level,
                use_default_consistency: false,
                ..Default::default()
            }
        )
    }

    async fn query_raw(
        &self,
        expr: &str,
        fields: Fields,
        window: Option<(usize, usize)>,
        consistency: Consistency,
    ) -> Result<Vec<Row>, MilvusError> {
        let mut query_params = vec![];
        if let Some((limit, offset)) = window {
            if limit == 0 {
                return Ok(vec![]);
            }
            if limit + offset > MAX_WINDOW {
                return Err(crate::filter::FilterError::UnsupportedValue(format!(
                    "offset + limit = {} exceeds Milvus's window of {MAX_WINDOW}",
                    limit + offset
                ))
                .into());
            }
            query_params.push(KeyValuePair {
                key: "limit".into(),
                value: limit.to_string(),
            });
            query_params.push(KeyValuePair {
                key: "offset".into(),
                value: offset.to_string(),
            });
        }
        let r = self
            .query_request(
                "query",
                expr.to_string(),
                fields.names(&self.spec),
                query_params,
                consistency,
            )
            .await?;
        let n = column_rows(&r.fields_data);
        decode(&r.fields_data, n, &self.spec).map_err(|m| self.call("query").decode(m))
    }

    /// Top-k by inner product for each query vector.
    pub async fn search(
        &self,
        queries: &[Vec<f32>],
        params: &SearchParams,
    ) -> Result<Vec<Vec<Hit>>, MilvusError> {
        for q in queries {
            if q.len() != self.spec.dim {
                return Err(MilvusError::InvalidRow {
                    id: "<query>".into(),
                    message: format!(
                        "query has {} values, the collection {}",
                        q.len(),
                        self.spec.dim
                    ),
                });
            }
        }
        if queries.is_empty() {
            return Ok(vec![]);
        }
        let k = params.k.clamp(1, MAX_WINDOW);
        let ef = params.ef.unwrap_or(64).max(k);
        let filter = if params.filter.is_all() {
            String::new()
        } else {
            params.filter.render(&self.spec)?
        };
        let group = PlaceholderGroup {
            placeholders: vec![PlaceholderValue {
                tag: "$0".into(),
                r#type: PlaceholderType::FloatVector as i32,
                values: queries
                    .iter()
                    .map(|q| q.iter().flat_map(|x| x.to_le_bytes()).collect())
                    .collect(),
                ..Default::default()
            }],
        };
        let kv = |k: &str, v: String| KeyValuePair {
            key: k.into(),
            value: v,
        };
        let inner = self.inner();
        let (guarantee_timestamp, consistency_level) = inner.read_guarantee(inner.cfg.consistency);
        let mut output = params.fields.names(&self.spec);
        // Hits carry their ids already.
        output.retain(|f| f != crate::schema::ID);
        let r = rpc!(
            inner,
            "search",
            &self.name,
            inner.deadline(),
            search,
            pb::SearchRequest {
                base: base(MsgType::Search),
                collection_name: self.name.clone(),
                dsl: filter,
                dsl_type: milvus::proto::common::DslType::BoolExprV1 as i32,
                output_fields: output,
                search_params: vec![
                    kv("anns_field", EMBEDDING.into()),
                    kv("topk", k.to_string()),
                    kv("metric_type", "IP".into()),
                    kv("params", serde_json::json!({ "ef": ef }).to_string()),
                    kv("round_decimal", "-1".into()),
                ],
                nq: queries.len() as i64,
                guarantee_timestamp,
                consistency_level,
                use_default_consistency: false,
                search_input: Some(SearchInput::PlaceholderGroup(group.encode_to_vec())),
                ..Default::default()
            }
        )?;
        self.decode_hits(r, queries.len())
    }

    fn decode_hits(&self, r: pb::SearchResults, nq: usize) -> Result<Vec<Vec<Hit>>, MilvusError> {
        let call = self.call("search");
        let Some(data) = r.results else {
            return Ok(vec![vec![]; nq]);
        };
        let ids: Vec<String> = match data.ids.and_then(|i| i.id_field) {
            Some(i_ds::IdField::StrId(s)) => s.data,
            None => vec![],
            Some(_) => return Err(call.decode("non-string primary keys")),
        };
        let total = ids.len();
        if data.scores.len() != total {
            return Err(call.decode(format!("{} scores for {total} ids", data.scores.len())));
        }
        let mut rows = decode(&data.fields_data, total, &self.spec).map_err(|m| call.decode(m))?;
        let topks: Vec<usize> = if data.topks.is_empty() && total == 0 {
            vec![0; nq]
        } else {
            data.topks.iter().map(|&k| k.max(0) as usize).collect()
        };
        if topks.len() != nq || topks.iter().sum::<usize>() != total {
            return Err(call.decode(format!("topks {topks:?} do not add up to {total} hits")));
        }
        let mut out = Vec::with_capacity(nq);
        let mut it = ids.into_iter().zip(data.scores).zip(rows.drain(..));
        for k in topks {
            let hits = it
                .by_ref()
                .take(k)
                .map(|((id, score), mut row)| {
                    row.id = id.clone();
                    Hit { id, score, row }
                })
                .collect();
            out.push(hits);
        }
        Ok(out)
    }

    /// Seal the collection's growing segments (so they get indexed) and wait until they are
    /// persisted.
    pub async fn flush(&self) -> Result<(), MilvusError> {
        let inner = self.inner();
        let deadline = inner.admin_deadline();
        let r = rpc!(
            inner,
            "flush",
            &self.name,
            deadline,
            flush,
            pb::FlushRequest {
                base: base(MsgType::Flush),
                collection_names: vec![self.name.clone()],
                ..Default::default()
            }
        )?;
        let segments: Vec<i64> = r
            .coll_seg_i_ds
            .values()
            .flat_map(|l| l.data.iter().copied())
            .collect();
        let flush_ts = r.coll_flush_ts.values().copied().max().unwrap_or(0);
        inner
            .wait_until("flush", deadline, || {
                let segments = segments.clone();
                async move {
                    let s = rpc!(
                        inner,
                        "get_flush_state",
                        &self.name,
                        deadline,
                        get_flush_state,
                        pb::GetFlushStateRequest {
                            segment_i_ds: segments,
                            flush_ts,
                            collection_name: self.name.clone(),
                            ..Default::default()
                        }
                    )?;
                    Ok(s.flushed)
                }
            })
            .await
    }

    /// Build (or rebuild with new parameters) the HNSW index over every row and wait for it.
    /// Rebuilding with other parameters releases the collection while the index is replaced.
    pub async fn build_index(
        &self,
        params: Option<HnswParams>,
    ) -> Result<IndexProgress, MilvusError> {
        let client = &self.client;
        let want = params.unwrap_or(self.spec.index);
        let current = client.describe_index(&self.name).await?;
        let same = current
            .as_ref()
            .and_then(|d| crate::schema::parse_index_params(&d.params))
            == Some(want);
        if !same {
            if current.is_some() {
                client.release(&self.name).await?;
                client.drop_index(&self.name).await?;
            }
            client.create_index(&self.name, &want).await?;
            client.load(&self.name).await?;
        }
        self.flush().await?;
        let deadline = self.inner().admin_deadline();
        self.inner()
            .wait_until("build_index", deadline, || async {
                Ok(client.index_progress(&self.name).await?.finished)
            })
            .await?;
        client.index_progress(&self.name).await
    }

    pub async fn index_progress(&self) -> Result<IndexProgress, MilvusError> {
        self.client.index_progress(&self.name).await
    }

    async fn upsert_request(&self, rows: &[Row]) -> Result<u64, MilvusError> {
        let inner = self.inner();
        let m = rpc!(
            inner,
            "upsert",
            &self.name,
            inner.deadline(),
            upsert,
            pb::UpsertRequest {
                base: base(MsgType::Upsert),
                collection_name: self.name.clone(),
                fields_data: encode(rows, &self.spec),
                num_rows: rows.len() as u32,
                ..Default::default()
            }
        )?;
        if !m.err_index.is_empty() {
            return Err(self.call("upsert").decode(format!(
                "the server refused {} of {} rows",
                m.err_index.len(),
                rows.len()
            )));
        }
        inner.note_write(m.timestamp);
        Ok(m.timestamp)
    }

    async fn delete_request(&self, ids: &[String]) -> Result<(), MilvusError> {
        let expr = Expr::has_id(ids).render(&self.spec)?;
        let inner = self.inner();
        let m = rpc!(
            inner,
            "delete",
            &self.name,
            inner.deadline(),
            delete,
            pb::DeleteRequest {
                base: base(MsgType::Delete),
                collection_name: self.name.clone(),
                expr,
                ..Default::default()
            }
        )?;
        inner.note_write(m.timestamp);
        Ok(())
    }

    /// Split rows into requests under the size limit.
    fn chunks<'a>(&self, rows: &'a [Row]) -> Vec<&'a [Row]> {
        let limit = self.inner().cfg.max_request_bytes.max(1);
        let mut out = Vec::new();
        let mut start = 0;
        let mut bytes = 0;
        for (i, r) in rows.iter().enumerate() {
            let size = r.encoded_size();
            if i > start && bytes + size > limit {
                out.push(&rows[start..i]);
                start = i;
                bytes = 0;
            }
            bytes += size;
        }
        if start < rows.len() {
            out.push(&rows[start..]);
        }
        out
    }

    /// Consistency of the reads a write makes for itself (before images, which ids exist):
    /// `Strong` when configured, else `Session`, which sees every write of this client. Writers
    /// in other processes are only seen at `Strong`; batches are not isolated from them anyway.
    fn own_reads(&self) -> Consistency {
        match self.inner().cfg.consistency {
            Consistency::Strong => Consistency::Strong,
            _ => Consistency::Session,
        }
    }

    /// With atomic batches, the current rows of `ids` (every field).
    async fn before_image(
        &self,
        ids: &[&str],
    ) -> Result<Option<HashMap<String, Row>>, MilvusError> {
        if !self.inner().cfg.atomic_batches {
            return Ok(None);
        }
        let rows = self.get_at(ids, Fields::ALL, self.own_reads()).await?;
        Ok(Some(rows.into_iter().map(|r| (r.id.clone(), r)).collect()))
    }

    /// Undo a failed batch: delete the attempted ids that did not exist, write back the rows
    /// that did. Returns the error to report.
    async fn abort(
        &self,
        rows: usize,
        attempted: &[&str],
        before: Option<HashMap<String, Row>>,
        error: MilvusError,
    ) -> MilvusError {
        let in_doubt = |reason: String, source: MilvusError| MilvusError::BatchInDoubt {
            rows,
            reason,
            ids: attempted.iter().map(|s| s.to_string()).collect(),
            source: Box::new(source),
        };
        // A timed-out request may still be applied after anything we send now.
        if error.kind() == ErrorKind::Timeout {
            return in_doubt("a request timed out".into(), error);
        }
        let Some(before) = before else {
            return in_doubt("batches are not atomic".into(), error);
        };
        tracing::warn!(collection = %self.name, rows, error = %error, "rolling back a failed batch");
        let started = Instant::now();
        let created: Vec<String> = attempted
            .iter()
            .filter(|id| !before.contains_key(**id))
            .map(|s| s.to_string())
            .collect();
        let restore: Vec<Row> = attempted
            .iter()
            .filter_map(|id| before.get(*id).cloned())
            .collect();
        let undo = async {
            for chunk in created.chunks(IDS_PER_EXPR) {
                self.delete_request(chunk).await?;
            }
            for chunk in self.chunks(&restore) {
                self.upsert_request(chunk).await?;
            }
            Ok::<(), MilvusError>(())
        };
        match undo.await {
            Ok(()) => {
                tracing::info!(collection = %self.name, took_ms = started.elapsed().as_millis() as u64, "rolled back");
                MilvusError::BatchRolledBack {
                    rows,
                    source: Box::new(error),
                }
            }
            Err(e) => in_doubt(format!("rollback failed: {e}"), error),
        }
    }
}
