//! `bench ingest` and `bench http`: ingest throughput per body format and REST query
//! throughput and latency, against a server run in-process on a loopback port over a temporary
//! database; request loops are bounded in count.

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use safeauto_collection::Service;
use safeauto_datagen::experiences::{Synth, SynthConfig};
use safeauto_storage::{Schema, ValidBatch};

use crate::common::{level, percentile, post, query_bodies};
use crate::error::BenchError;
use crate::harness::{Harness, Server as Running};
use crate::output::{emit, Progress};

/// A server on a loopback port over a temporary database with one bddx collection, `bench`.
struct Server {
    base: String,
    svc: Arc<Service>,
    running: Option<Box<dyn Running>>,
    dir: tempfile::TempDir,
}

async fn start_server(h: &dyn Harness) -> Result<Server, BenchError> {
    let dir =
        tempfile::tempdir().map_err(|e| BenchError::Other(format!("temporary directory: {e}")))?;
    let svc = Arc::new(h.open(dir.path())?);
    svc.create("bench", Schema::builtin("bddx")?)?;
    let running = h
        .serve(svc.clone(), 256 << 20)
        .await
        .map_err(|e| BenchError::Other(format!("bind: {e}")))?;
    Ok(Server {
        base: format!("{}/v1/collections/bench", running.base_url()),
        svc,
        running: Some(running),
        dir,
    })
}

impl Server {
    async fn stop(mut self) {
        if let Some(r) = self.running.take() {
            let _ = r.stop().await;
        }
    }

    /// Ingest synthetic rows in-process (the data a bench queries, not what it measures).
    fn load(&self, n: usize, seed: u64, video: bool) -> Result<(), BenchError> {
        let coll = self.svc.collection("bench")?;
        let bar = Progress::new(n as u64, "load data");
        let mut batch = Vec::with_capacity(2000);
        for row in Synth::new(SynthConfig {
            n,
            seed,
            video,
            id_prefix: "b".into(),
        }) {
            batch.push(row.to_draft());
            if batch.len() == 2000 {
                bar.inc(batch.len() as u64);
                coll.upsert(ValidBatch::from_drafts(
                    std::mem::take(&mut batch),
                    coll.schema(),
                )?)?;
            }
        }
        coll.upsert(ValidBatch::from_drafts(batch, coll.schema())?)?;
        bar.finish();
        Ok(())
    }
}

/// How an ingest body is encoded.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum IngestFormat {
    Json,
    Ndjson,
    Arrow,
}

impl IngestFormat {
    fn name(self) -> &'static str {
        match self {
            IngestFormat::Json => "json",
            IngestFormat::Ndjson => "ndjson",
            IngestFormat::Arrow => "arrow",
        }
    }

    fn content_type(self) -> &'static str {
        match self {
            IngestFormat::Json => "application/json",
            IngestFormat::Ndjson => "application/x-ndjson",
            IngestFormat::Arrow => "application/vnd.apache.arrow.stream",
        }
    }
}

/// The request bodies of an ingest run, encoded as a client would.
fn ingest_bodies(
    h: &dyn Harness,
    format: IngestFormat,
    n: usize,
    batch: usize,
    video: bool,
    seed: u64,
    schema: &Schema,
) -> Result<Vec<Vec<u8>>, BenchError> {
    let bar = Progress::new(n as u64, "generate");
    let rows: Vec<_> = Synth::new(SynthConfig {
        n,
        seed,
        video,
        id_prefix: "b".into(),
    })
    .collect();
    let mut out = Vec::new();
    for chunk in rows.chunks(batch.max(1)) {
        let body = match format {
            IngestFormat::Json => {
                let items: Vec<Value> = chunk.iter().map(|r| r.to_json()).collect();
                json!({ "experiences": items }).to_string().into_bytes()
            }
            IngestFormat::Ndjson => {
                let mut s = String::new();
                for r in chunk {
                    s.push_str(&r.to_json().to_string());
                    s.push('\n');
                }
                s.into_bytes()
            }
            IngestFormat::Arrow => {
                let exps = chunk
                    .iter()
                    .map(|r| r.to_experience(schema))
                    .collect::<Result<Vec<_>, _>>()?;
                let refs: Vec<_> = exps
                    .iter()
                    .map(|e| safeauto_storage::RowRef::Mem(e, 0))
                    .collect();
                let b = h
                    .arrow_batch(&refs, schema)
                    .map_err(|e| BenchError::Other(format!("arrow batch: {e}")))?;
                let mut w = arrow_ipc::writer::StreamWriter::try_new(Vec::new(), &b.schema())
                    .and_then(|mut w| {
                        w.write(&b)?;
                        w.finish()?;
                        Ok(w)
                    })
                    .map_err(|e| BenchError::Other(format!("arrow stream: {e}")))?;
                std::mem::take(w.get_mut())
            }
        };
        bar.inc(chunk.len() as u64);
        out.push(body);
    }
    bar.finish();
    Ok(out)
}

/// One timed ingest of `n` experiences into a fresh server; returns the server (for the query
/// part) and the figures.
async fn ingest_run(
    h: &dyn Harness,
    format: IngestFormat,
    n: usize,
    batch: usize,
    concurrency: usize,
    video: bool,
    seed: u64,
) -> Result<(Server, Value), BenchError> {
    let server = start_server(h).await?;
    let schema = server.svc.collection("bench")?.schema().as_ref().clone();
    let batches = ingest_bodies(h, format, n, batch, video, seed, &schema)?;
    let bytes: usize = batches.iter().map(Vec::len).sum();
    let client = reqwest::Client::new();
    let url = format!("{}/experiences", server.base);
    let nbatches = batches.len() as u64;
    let bar = Progress::new(n as u64, format.name());
    let written0 = crate::disk_ceiling::written_bytes();
    let t0 = Instant::now();
    let queue = Arc::new(parking_lot::Mutex::new(batches.into_iter()));
    let mut tasks = Vec::new();
    for _ in 0..concurrency.max(1) {
        let (queue, client, url) = (queue.clone(), client.clone(), url.clone());
        let bar_inc = bar.clone_handle();
        tasks.push(tokio::spawn(async move {
            let mut accepted = 0u64;
            loop {
                let Some(body) = queue.lock().next() else {
                    break;
                };
                let v = post(&client, &url, body, format.content_type()).await?;
                let a = v["accepted"].as_u64().unwrap_or(0);
                accepted += a;
                bar_inc.inc(a);
            }
            Ok::<u64, BenchError>(accepted)
        }));
    }
    let mut accepted = 0;
    for t in tasks {
        accepted += t.await.map_err(|e| BenchError::Other(e.to_string()))??;
    }
    let secs = t0.elapsed().as_secs_f64();
    bar.finish();
    // Peer: the same bytes made durable in as many fsync'ed appends, on the same filesystem.
    let written = crate::disk_ceiling::written_bytes()
        .zip(written0)
        .map(|(a, b)| a.saturating_sub(b));
    let ceiling = match written {
        Some(w) if w > 0 => {
            let s = crate::disk_ceiling::durable_write_seconds(server.dir.path(), w, nbatches)
                .map_err(|e| BenchError::Other(format!("disk ceiling: {e}")))?;
            json!({
                "bytes_written": w,
                "seconds": s,
                "per_second": accepted as f64 / s,
                "format_over_ceiling": s / secs,
            })
        }
        _ => Value::Null,
    };
    let figures = json!({
        "format": format.name(),
        "experiences": accepted,
        "seconds": secs,
        "per_second": accepted as f64 / secs,
        "body_mb": bytes as f64 / 1e6,
        "mb_per_second": bytes as f64 / secs / 1e6,
        "disk_ceiling": ceiling,
    });
    Ok((server, figures))
}

#[allow(clippy::too_many_arguments)]
pub(crate) async fn bench_ingest(
    h: &dyn Harness,
    formats: &[IngestFormat],
    n: usize,
    batch: usize,
    concurrency: usize,
    queries: usize,
    video: bool,
    seed: u64,
    json: bool,
) -> Result<(), BenchError> {
    let mut runs = Vec::new();
    let mut last = None;
    for &f in formats {
        let (server, figures) = ingest_run(h, f, n, batch, concurrency, video, seed).await?;
        if let Some(prev) = last.replace(server) {
            Server::stop(prev).await;
        }
        runs.push(figures);
    }
    let Some(server) = last else {
        return Err(BenchError::Input(
            "--format: give at least one format".into(),
        ));
    };
    let client = reqwest::Client::new();
    // Exact-query latency over the data of the last run, through HTTP and in-process.
    let qrows: Vec<Value> = Synth::new(SynthConfig {
        n: queries,
        seed: seed + 1,
        video,
        id_prefix: "q".into(),
    })
    .map(|r| {
        let j = r.to_json();
        let mut b =
            json!({"control": j["control"], "predicates": j["predicates"], "k": 10, "exact": true});
        if video {
            b["video"] = j["video"].clone();
        }
        b
    })
    .collect();
    // The first query fits the embedder and fills the embedding cache: time it on its own.
    let qurl = format!("{}/query", server.base);
    let ct = IngestFormat::Json.content_type();
    let tw = Instant::now();
    if let Some(q) = qrows.first() {
        post(&client, &qurl, q.to_string().into_bytes(), ct).await?;
    }
    let warmup_ms = tw.elapsed().as_secs_f64() * 1e3;
    let mut http_ms = Vec::new();
    let mut engine_ms = Vec::new();
    for q in &qrows {
        let t = Instant::now();
        let v = post(&client, &qurl, q.to_string().into_bytes(), ct).await?;
        http_ms.push(t.elapsed().as_secs_f64() * 1e3);
        engine_ms.push(v["took_ms"].as_f64().unwrap_or(f64::NAN));
    }
    http_ms.sort_by(f64::total_cmp);
    engine_ms.sort_by(f64::total_cmp);
    let rate = |name: &str| {
        runs.iter()
            .find(|r| r["format"] == name)
            .and_then(|r| r["per_second"].as_f64())
    };
    let mut ratios = serde_json::Map::new();
    for (a, b) in [("arrow", "json"), ("arrow", "ndjson"), ("ndjson", "json")] {
        if let (Some(x), Some(y)) = (rate(a), rate(b)) {
            ratios.insert(format!("{a}_over_{b}"), json!(x / y));
        }
    }
    let report = json!({
        "experiences": n,
        "video": video,
        "batch": batch,
        "concurrency": concurrency,
        "ingest": runs,
        "ratios": ratios,
        "exact_query": {
            "queries": qrows.len(),
            "first_query_ms_fit_and_cache": warmup_ms,
            "http_p50_ms": percentile(&http_ms, 50.0),
            "http_p99_ms": percentile(&http_ms, 99.0),
            "engine_p50_ms": percentile(&engine_ms, 50.0),
            "engine_p99_ms": percentile(&engine_ms, 99.0),
        },
        "collection": server.svc.collection("bench")?.store().stats(),
    });
    server.stop().await;
    emit(json, &report, || {
        let mut s = String::new();
        for r in &runs {
            s.push_str(&format!(
                "ingest {:>6}: {} experiences ({}) in {:.1} s = {:.0} experiences/s ({:.1} MB/s over HTTP, batch {batch}, {concurrency} connection(s))\n",
                r["format"].as_str().unwrap_or(""),
                r["experiences"],
                if video { "with 1024-d video" } else { "no video" },
                r["seconds"].as_f64().unwrap_or(0.0),
                r["per_second"].as_f64().unwrap_or(0.0),
                r["mb_per_second"].as_f64().unwrap_or(0.0),
            ));
            if let Some(c) = r["disk_ceiling"].as_object() {
                s.push_str(&format!(
                    "        the disk alone writes those {:.0} MB durably in {:.1} s = {:.0} experiences/s: this format ran at {:.2}x of it\n",
                    c["bytes_written"].as_f64().unwrap_or(0.0) / 1e6,
                    c["seconds"].as_f64().unwrap_or(0.0),
                    c["per_second"].as_f64().unwrap_or(0.0),
                    c["format_over_ceiling"].as_f64().unwrap_or(0.0),
                ));
            }
        }
        for (k, v) in &ratios {
            s.push_str(&format!("{k}: {:.2}x\n", v.as_f64().unwrap_or(0.0)));
        }
        s.push_str(&format!(
            "exact top-10 query at {n}: p50 {:.2} ms / p99 {:.2} ms over HTTP; engine p50 {:.2} ms (first query, which fits the embedder: {warmup_ms:.0} ms)",
            percentile(&http_ms, 50.0),
            percentile(&http_ms, 99.0),
            percentile(&engine_ms, 50.0),
        ));
        s
    });
    Ok(())
}

#[allow(clippy::too_many_arguments)]
pub(crate) async fn bench_http(
    h: &dyn Harness,
    n: usize,
    levels: &[usize],
    requests: usize,
    k: usize,
    video: bool,
    exact: bool,
    index: bool,
    seed: u64,
    json: bool,
) -> Result<(), BenchError> {
    let server = start_server(h).await?;
    server.load(n, seed, video)?;
    let build = if index {
        let coll = server.svc.collection("bench")?;
        let bar = Progress::new(n as u64, "build-index");
        let b2 = bar.clone_handle();
        let summary = tokio::task::spawn_blocking(move || {
            coll.build_index(&safeauto_index::IndexParams::default(), &mut |p| {
                b2.set(p.done as u64)
            })
        })
        .await
        .map_err(|e| BenchError::Other(e.to_string()))??;
        bar.finish();
        Some(summary)
    } else {
        None
    };
    let bodies = query_bodies(seed, video, k, exact);
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(64)
        .timeout(Duration::from_secs(30))
        .build()
        .map_err(|e| BenchError::Other(e.to_string()))?;
    let url = format!("{}/query", server.base);
    post(
        &client,
        &url,
        bodies[0].clone().into_bytes(),
        "application/json",
    )
    .await?; // warm-up: fit + cache
    let mut results = Vec::new();
    for &c in levels {
        results.push(level(&client, &url, &bodies, requests, c).await?);
    }
    server.stop().await;
    let report = json!({"experiences": n, "video": video, "k": k, "exact": exact, "index": build, "levels": results});
    emit(json, &report, || {
        let plan = match (&build, exact) {
            (_, true) => "exact".to_string(),
            (Some(b), false) => format!("HNSW over {} x {} ({})", b.rows, b.dim, b.embedder),
            (None, false) => "scan".to_string(),
        };
        let mut s = format!("REST top-{k} queries over {n} experiences ({plan}):\n");
        for r in &results {
            s.push_str(&format!(
                "  concurrency {:>3}: {:>7.0} req/s, p50 {:.2} ms, p99 {:.2} ms\n",
                r["concurrency"],
                r["requests_per_second"].as_f64().unwrap_or(0.0),
                r["p50_ms"].as_f64().unwrap_or(0.0),
                r["p99_ms"].as_f64().unwrap_or(0.0)
            ));
        }
        s.trim_end().to_string()
    });
    Ok(())
}
