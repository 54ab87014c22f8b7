//! Data commands: create, ingest, import, query, synth.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use clap::Args;
use serde_json::{json, Value};

use super::{emit, CliError, DataDir, JsonFlag, Progress};
use crate::import::bddx_real_row;
use crate::schema::Schema;
use crate::service::{parse_batch, Service, ServiceError};
use crate::store::StoreError;
use crate::synth::{Synth, SynthConfig};

/// A built-in schema name or a schema file.
pub fn load_schema(spec: &str) -> Result<Schema, CliError> {
    if matches!(spec, "bddx" | "drivelm") {
        return Ok(Schema::builtin(spec).map_err(ServiceError::from)?);
    }
    let path = Path::new(spec);
    let text = std::fs::read_to_string(path).map_err(|e| CliError::io(path, e))?;
    let v: Value =
        serde_json::from_str(&text).map_err(|e| CliError::Input(format!("{spec}: {e}")))?;
    Ok(Schema::from_value(v).map_err(ServiceError::from)?)
}

pub fn create(data: &Path, name: &str, schema: &str, json: bool) -> Result<(), CliError> {
    let svc = Service::open(data)?;
    svc.create(name, load_schema(schema)?)?;
    let info = svc.info(name)?;
    emit(json, &json!(info), || {
        format!("created collection {name:?} (schema {})", info.schema.name)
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
    let engine = svc.engine(collection)?;
    parse_batch(items, &engine.coll.schema)
        .map_err(|e| CliError::Input(format!("nothing written: {e}")))?;
    let bar = Progress::new(items.len() as u64, label);
    let mut n = 0;
    for chunk in items.chunks(batch.max(1)) {
        n += svc.ingest(collection, chunk)?;
        bar.inc(chunk.len() as u64);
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
    let svc = Service::open(data)?;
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
    let svc = Service::open(data)?;
    if create
        && matches!(
            svc.engine(collection),
            Err(ServiceError::Store(StoreError::NotFound(_)))
        )
    {
        svc.create(
            collection,
            Schema::builtin("bddx").map_err(ServiceError::from)?,
        )?;
    }
    let items = read_jsonl(file, |v, line| Ok(bddx_real_row(&v, line)?))?;
    let n = ingest_values(&svc, collection, &items, 2000, "import")?;
    let info = svc.info(collection)?;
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
    let svc = Service::open(&a.data.data)?;
    let mut bodies: Vec<(Value, Option<Value>)> = Vec::new();
    if let Some(p) = &a.body {
        let text = std::fs::read_to_string(p).map_err(|e| CliError::io(p, e))?;
        let mut v: Value = serde_json::from_str(&text)
            .map_err(|e| CliError::Input(format!("{}: {e}", p.display())))?;
        v["k"] = json!(a.k);
        bodies.push((v, None));
    } else if let Some(p) = &a.bddx_real {
        let rows = read_jsonl(p, |v, line| {
            let e = bddx_real_row(&v, line)?;
            Ok(json!({"query": e, "row": v}))
        })?;
        for r in rows.into_iter().take(a.limit) {
            let e = &r["query"];
            let mut body = json!({"control": e["control"], "predicates": e["predicates"], "k": a.k, "exact": a.exact});
            let mut filter = json!({"exclude_ids": [e["id"]]});
            if a.exclude_same_video {
                filter["exclude_payload"] = json!({"video_id": r["row"]["video_id"]});
            }
            body["filter"] = filter;
            bodies.push((body, Some(r["row"].clone())));
        }
    } else {
        return Err(CliError::Input(
            "give --body FILE or --bddx-real FILE".into(),
        ));
    }
    let mut reports = Vec::new();
    let mut human = String::new();
    for (body, row) in &bodies {
        let r = svc.query(&a.collection, body)?;
        if let Some(row) = row {
            human.push_str(&format!(
                "query {} | truth: {} {}\n",
                payload_str(row, "id"),
                payload_str(row, "action"),
                payload_str(row, "justification")
            ));
        } else {
            human.push_str("query\n");
        }
        for h in &r.hits {
            human.push_str(&format!(
                "  {:>7.4}  {:<24} {} {}\n",
                h.score,
                h.id,
                payload_str(&h.payload, "action"),
                payload_str(&h.payload, "justification")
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
    #[arg(long, default_value_t = 42)]
    seed: u64,
    /// Leave out the 1024-d video embedding.
    #[arg(long)]
    no_video: bool,
    /// Write JSONL here...
    #[arg(long, conflicts_with = "collection")]
    out: Option<PathBuf>,
    /// ... or ingest straight into this collection (created with schema bddx if missing).
    #[arg(long)]
    collection: Option<String>,
    #[command(flatten)]
    data: DataDir,
    #[arg(long, default_value = "synth")]
    id_prefix: String,
}

pub fn synth(a: SynthArgs) -> Result<(), CliError> {
    let cfg = SynthConfig {
        n: a.n,
        seed: a.seed,
        video: !a.no_video,
        id_prefix: a.id_prefix.clone(),
    };
    let bar = Progress::new(a.n as u64, "synth");
    if let Some(out) = &a.out {
        let f = File::create(out).map_err(|e| CliError::io(out, e))?;
        let mut w = BufWriter::new(f);
        for row in Synth::new(cfg) {
            serde_json::to_writer(&mut w, &row.to_json())
                .map_err(|e| CliError::Other(e.to_string()))?;
            w.write_all(b"\n").map_err(|e| CliError::io(out, e))?;
            bar.inc(1);
        }
        w.flush().map_err(|e| CliError::io(out, e))?;
        bar.finish();
        println!("wrote {} experiences to {}", a.n, out.display());
        return Ok(());
    }
    let Some(coll) = &a.collection else {
        return Err(CliError::Input(
            "give --out FILE or --collection NAME".into(),
        ));
    };
    let svc = Service::open(&a.data.data)?;
    if matches!(
        svc.engine(coll),
        Err(ServiceError::Store(StoreError::NotFound(_)))
    ) {
        svc.create(coll, Schema::builtin("bddx").map_err(ServiceError::from)?)?;
    }
    let mut batch = Vec::with_capacity(2000);
    let mut n = 0;
    for row in Synth::new(cfg) {
        batch.push(row.to_json());
        if batch.len() == 2000 {
            n += svc.ingest(coll, &batch)?;
            bar.inc(batch.len() as u64);
            batch.clear();
        }
    }
    n += svc.ingest(coll, &batch)?;
    bar.finish();
    println!("ingested {n} synthetic experiences into {coll:?}");
    Ok(())
}
