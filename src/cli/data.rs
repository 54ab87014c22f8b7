//! Data commands: create, ingest, import, query, synth.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use clap::Args;
use serde_json::{json, Value};

use safeauto_collection::conventions::parse_payload;
use safeauto_collection::milvus::ReadConsistency;
use safeauto_collection::{
    BackendSpec, CollectionError, Filter, MilvusSpec, PayloadConventions, Query, Service,
};
use safeauto_storage::{Schema, StoreError, ValidBatch};

use super::{emit, CliError, DataDir, JsonFlag, Progress};
use crate::api;
use crate::data::bddx::{bddx_real_experience, bddx_real_row, Bddx};
use safeauto_datagen::experiences::{DriveLmSynth, Synth, SynthConfig, SynthRow};

/// A built-in schema name or a schema file.
pub fn load_schema(spec: &str) -> Result<Schema, CliError> {
    if matches!(spec, "bddx" | "drivelm") {
        return Ok(Schema::builtin(spec)?);
    }
    let path = Path::new(spec);
    let text = std::fs::read_to_string(path).map_err(|e| CliError::io(path, e))?;
    let v: Value =
        serde_json::from_str(&text).map_err(|e| CliError::Input(format!("{spec}: {e}")))?;
    Ok(Schema::from_value(v)?)
}

/// Where `create` puts a collection's experiences.
#[derive(Args, Debug, Clone)]
pub struct BackendArgs {
    /// `embedded` (this process's store) or `milvus` (a Milvus cluster at --milvus-url).
    #[arg(long, default_value = "embedded", value_parser = ["embedded", "milvus"])]
    pub backend: String,
    /// The Milvus proxy, e.g. http://127.0.0.1:19530.
    #[arg(long, env = "SAFEAUTO_MILVUS_URL")]
    pub milvus_url: Option<String>,
    /// Shards of each Milvus collection.
    #[arg(long, default_value_t = 1)]
    pub milvus_shards: u32,
    /// The Milvus alias to serve the collection under (default safeauto_<name>).
    #[arg(long)]
    pub milvus_collection: Option<String>,
    /// `session` (this process's writes visible to its next read) or `strong` (every
    /// process's; for several service replicas).
    #[arg(long, default_value = "session", value_parser = ["session", "strong"])]
    pub milvus_consistency: String,
    /// Deadline of one Milvus call, in milliseconds.
    #[arg(long, default_value_t = 10_000)]
    pub milvus_timeout_ms: u64,
}

impl BackendArgs {
    pub fn spec(&self) -> Result<BackendSpec, CliError> {
        if self.backend == "embedded" {
            return Ok(BackendSpec::Embedded);
        }
        let url = self.milvus_url.clone().ok_or_else(|| {
            CliError::Input("--backend milvus needs --milvus-url (or $SAFEAUTO_MILVUS_URL)".into())
        })?;
        let spec = MilvusSpec {
            shards: self.milvus_shards,
            collection: self.milvus_collection.clone(),
            consistency: if self.milvus_consistency == "strong" {
                ReadConsistency::Strong
            } else {
                ReadConsistency::Session
            },
            timeout_ms: self.milvus_timeout_ms,
            ..MilvusSpec::new(url)
        };
        spec.check()?;
        Ok(BackendSpec::Milvus(spec))
    }
}

/// The named collection, created with `schema` if it does not exist yet.
pub(super) fn ensure(svc: &Service, name: &str, schema: &str) -> Result<(), CliError> {
    match svc.backend(name) {
        Err(CollectionError::Store(StoreError::NotFound(_))) => {
            svc.create(name, load_schema(schema)?)?;
            Ok(())
        }
        r => r.map(|_| ()).map_err(CliError::from),
    }
}

pub fn create(
    data: &Path,
    name: &str,
    schema: &str,
    backend: &BackendArgs,
    json: bool,
) -> Result<(), CliError> {
    let spec = backend.spec()?;
    let svc = crate::data::open(data)?;
    let info = svc.create_with(name, load_schema(schema)?, &spec)?.info()?;
    emit(json, &json!(info), || {
        format!(
            "created collection {name:?} (schema {}, backend {})",
            info.schema.name, backend.backend
        )
    });
    Ok(())
}

/// Read JSONL values, mapping each with `f` (line number is 1-based).
fn read_jsonl(
    path: &Path,
    mut f: impl FnMut(Value, usize) -> Result<Value, CliError>,
) -> Result<Vec<Value>, CliError> {
    let file = File::open(path).map_err(|e| CliError::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|e| CliError::io(path, e))?;
        if line.trim().is_empty() {
            continue;
        }
        let v: Value = serde_json::from_str(&line).map_err(|e| {
            CliError::Input(format!("{}:{}: not valid JSON: {e}", path.display(), i + 1))
        })?;
        out.push(f(v, i + 1)?);
    }
    Ok(out)
}

/// Validate everything, then write in durable batches: an invalid line writes nothing.
fn ingest_values(
    svc: &Service,
    collection: &str,
    items: &[Value],
    batch: usize,
    label: &str,
) -> Result<usize, CliError> {
    let coll = svc.backend(collection)?;
    let schema = coll.schema();
    let drafts = items.iter().enumerate().map(|(i, v)| {
        safeauto_storage::experience::draft_value(v, &format!("experiences[{i}]"), schema)
    });
    let exps = ValidBatch::from_read_drafts(drafts, schema, 0)
        .map_err(|e| CliError::Input(format!("nothing written: {e}")))?;
    let bar = Progress::new(exps.len() as u64, label);
    let mut n = 0;
    for chunk in exps.into_chunks(batch) {
        let len = chunk.len() as u64;
        n += coll.upsert(chunk)?;
        bar.inc(len);
    }
    bar.finish();
    Ok(n)
}

pub fn ingest(
    data: &Path,
    collection: &str,
    file: &Path,
    batch: usize,
    json: bool,
) -> Result<(), CliError> {
    let svc = crate::data::open(data)?;
    let t0 = std::time::Instant::now();
    let items = read_jsonl(file, |v, _| Ok(v))?;
    let n = ingest_values(&svc, collection, &items, batch, "ingest")?;
    let secs = t0.elapsed().as_secs_f64();
    let report = json!({"accepted": n, "seconds": secs, "per_second": n as f64 / secs.max(1e-9)});
    emit(json, &report, || {
        format!("ingested {n} experiences into {collection:?} in {secs:.1}s")
    });
    Ok(())
}

pub fn import_bddx_real(
    data: &Path,
    collection: &str,
    file: &Path,
    create: bool,
    json: bool,
) -> Result<(), CliError> {
    let svc = crate::data::open(data)?;
    if create {
        ensure(&svc, collection, "bddx")?;
    }
    let items = read_jsonl(file, |v, line| Ok(bddx_real_row(&v, line)?))?;
    let n = ingest_values(&svc, collection, &items, 2000, "import")?;
    let info = svc.backend(collection)?.info()?;
    let report =
        json!({"imported": n, "collection": collection, "experiences": info.stats.experiences});
    emit(json, &report, || {
        format!(
            "imported {n} experiences from {} into {collection:?} ({} in total)",
            file.display(),
            info.stats.experiences
        )
    });
    Ok(())
}

#[derive(Args, Debug)]
pub struct QueryArgs {
    #[command(flatten)]
    data: DataDir,
    /// Collection name.
    #[arg(long)]
    collection: String,
    /// A query body (JSON file in the REST query format).
    #[arg(long, conflicts_with = "bddx_real")]
    body: Option<PathBuf>,
    /// Query with the rows of a bddx-real JSONL file (their control and predicates; the
    /// ground-truth action is shown next to the hits, never used).
    #[arg(long)]
    bddx_real: Option<PathBuf>,
    /// With --bddx-real: how many rows.
    #[arg(long, default_value_t = 5)]
    limit: usize,
    /// With --bddx-real: never return clips of the query's own video.
    #[arg(long)]
    exclude_same_video: bool,
    /// Hits per query.
    #[arg(long, default_value_t = 2)]
    k: usize,
    /// Force an exact scan.
    #[arg(long)]
    exact: bool,
    #[command(flatten)]
    json: JsonFlag,
}

fn payload_str<'a>(v: &'a Value, key: &str) -> &'a str {
    v.get(key).and_then(Value::as_str).unwrap_or("")
}

pub fn query(a: QueryArgs) -> Result<(), CliError> {
    let svc = crate::data::open(&a.data.data)?;
    let coll = svc.backend(&a.collection)?;
    let schema = coll.schema().clone();
    let mut queries: Vec<(Query, Option<Value>)> = Vec::new();
    if let Some(p) = &a.body {
        let bytes = std::fs::read(p).map_err(|e| CliError::io(p, e))?;
        let mut q = api::query::parse(&bytes, &schema)
            .map_err(|e| CliError::Input(format!("{}: {e}", p.display())))?;
        q.k = a.k;
        queries.push((q, None));
    } else if let Some(p) = &a.bddx_real {
        let rows = read_jsonl(p, |v, _| Ok(v))?;
        for (i, row) in rows.into_iter().take(a.limit).enumerate() {
            let e = bddx_real_experience(&row, &format!("line {}", i + 1), &schema)?;
            let mut filter = Filter {
                exclude_ids: vec![e.id.clone()],
                ..Filter::default()
            };
            if a.exclude_same_video {
                let payload = parse_payload(&e.payload);
                if let Some((field, value)) = Bddx.source_video(&payload) {
                    filter.exclude_payload = vec![(field.to_string(), value.clone())];
                }
            }
            let q = Query {
                exact: a.exact,
                filter,
                ..Query::like(&e, &schema, a.k)
            };
            queries.push((q, Some(row)));
        }
    } else {
        return Err(CliError::Input(
            "give --body FILE or --bddx-real FILE".into(),
        ));
    }
    let mut reports = Vec::new();
    let mut human = String::new();
    for (q, row) in &queries {
        let r = api::query::QueryResponse::from(coll.query(q)?);
        if let Some(row) = row {
            let truth = bddx_real_experience(row, "query", &schema)
                .map(|e| {
                    Bddx.scenario_text(&parse_payload(&e.payload))
                        .unwrap_or_default()
                })
                .unwrap_or_default();
            human.push_str(&format!(
                "query {} | truth: {truth}\n",
                payload_str(row, "id"),
            ));
        } else {
            human.push_str("query\n");
        }
        for h in &r.hits {
            human.push_str(&format!(
                "  {:>7.4}  {:<24} {}\n",
                h.score,
                h.id,
                Bddx.scenario_text(&h.payload).unwrap_or_default()
            ));
        }
        human.push_str(&format!(
            "  ({} rows scanned in {:.2} ms, embedder {})\n",
            r.scanned, r.took_ms, r.embedder
        ));
        reports.push(json!({"query": row.as_ref().map(|r| r["id"].clone()), "result": r}));
    }
    emit(a.json.json, &json!(reports), || {
        human.trim_end().to_string()
    });
    Ok(())
}

#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Number of experiences.
    #[arg(long, default_value_t = 10_000)]
    n: usize,
    /// Seed of the generator (the same seed writes the same experiences).
    #[arg(long, default_value_t = 42)]
    seed: u64,
    /// Leave out the 1024-d video embedding.
    #[arg(long)]
    no_video: bool,
    /// Write JSONL here...
    #[arg(long, conflicts_with = "collection")]
    out: Option<PathBuf>,
    /// ... or ingest straight into this collection (created with the `--schema` if missing).
    #[arg(long)]
    collection: Option<String>,
    /// Which dataset's experiences: `bddx` or `drivelm` (6-view images, 42-float trajectory,
    /// multiple-choice behaviour question).
    #[arg(long, default_value = "bddx", value_parser = ["bddx", "drivelm"])]
    schema: String,
    #[command(flatten)]
    data: DataDir,
    /// Ids are `PREFIX-N` (and video ids `PREFIX-video-N`).
    #[arg(long, default_value = "synth")]
    id_prefix: String,
    #[command(flatten)]
    json: JsonFlag,
}

pub fn synth(a: SynthArgs) -> Result<(), CliError> {
    let cfg = SynthConfig {
        n: a.n,
        seed: a.seed,
        video: !a.no_video,
        id_prefix: a.id_prefix.clone(),
    };
    let rows = || -> Box<dyn Iterator<Item = SynthRow>> {
        if a.schema == "drivelm" {
            Box::new(DriveLmSynth::new(cfg.clone()))
        } else {
            Box::new(Synth::new(cfg.clone()))
        }
    };
    let bar = Progress::new(a.n as u64, "synth");
    if let Some(out) = &a.out {
        let f = File::create(out).map_err(|e| CliError::io(out, e))?;
        let mut w = BufWriter::new(f);
        for row in rows() {
            serde_json::to_writer(&mut w, &row.to_json())
                .map_err(|e| CliError::Other(e.to_string()))?;
            w.write_all(b"\n").map_err(|e| CliError::io(out, e))?;
            bar.inc(1);
        }
        w.flush().map_err(|e| CliError::io(out, e))?;
        bar.finish();
        let report = serde_json::json!({"wrote": a.n, "out": out.display().to_string()});
        emit(a.json.json, &report, || {
            format!("wrote {} experiences to {}", a.n, out.display())
        });
        return Ok(());
    }
    let Some(coll) = &a.collection else {
        return Err(CliError::Input(
            "give --out FILE or --collection NAME".into(),
        ));
    };
    let svc = crate::data::open(&a.data.data)?;
    ensure(&svc, coll, &a.schema)?;
    let c = svc.backend(coll)?;
    let mut batch = Vec::with_capacity(2000);
    let mut n = 0;
    for row in rows() {
        batch.push(row.to_draft());
        if batch.len() == 2000 {
            bar.inc(batch.len() as u64);
            n += c.upsert(ValidBatch::from_drafts(
                std::mem::take(&mut batch),
                c.schema(),
            )?)?;
        }
    }
    n += c.upsert(ValidBatch::from_drafts(batch, c.schema())?)?;
    bar.finish();
    let report = serde_json::json!({"ingested": n, "collection": coll});
    emit(a.json.json, &report, || {
        format!("ingested {n} synthetic experiences into {coll:?}")
    });
    Ok(())
}
