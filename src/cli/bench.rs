//! `safeauto-db bench ...`: measurements anyone can rerun. Servers run in-process on a loopback
//! port over a temporary database; request loops are bounded in count.

use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Subcommand;
use serde_json::{json, Value};

use safeauto_collection::Service;
use safeauto_storage::Schema;

use super::{emit, CliError, Progress};
use crate::data::synth::{Synth, SynthConfig};
use crate::http::{RunningServer, ServerConfig};

#[derive(Subcommand, Debug)]
pub enum BenchCmd {
    /// Crash campaign: kill -9 a child `serve` at random moments of ingest, overwrite, delete,
    /// compaction and index build; after each restart every acknowledged write must be there and
    /// identical and no unacknowledged batch partly visible.
    #[command(after_help = "Example: safeauto-db bench crash --trials 100 --json")]
    Crash(super::crash::CrashArgs),
    /// ANN recall@k vs exact, QPS, p50/p99, build time, index size, open time, cold/warm first
    /// query, exact scan vs memory bandwidth; peers (hnswlib, FAISS) in the same run with --python.
    #[command(after_help = "Example: safeauto-db bench recall --source lowrank --n 100000 --json")]
    Recall(Box<super::index::RecallArgs>),
    /// Snapshot create and restore time of a collection of synthetic experiences, against
    /// `cp -r`, `tar` and reading the files once, in the same run.
    Snapshot(super::bench_snapshot::BenchSnapshotArgs),
    /// Filtered ANN recall@k vs exact and latency for filters keeping 50%, 10%, 1%, 0.1% of rows.
    Filter(super::bench_filter::BenchFilterArgs),
    /// Ingest throughput over HTTP (BDD-X-shaped with video) for each body format, each into a
    /// fresh server in the same run, and exact-query latency.
    #[command(
        after_help = "Example: safeauto-db bench ingest --n 100000 --format json,arrow --json"
    )]
    Ingest {
        /// Experiences to ingest.
        #[arg(long, default_value_t = 100_000)]
        n: usize,
        /// Body formats to time, one after the other.
        #[arg(
            long,
            value_enum,
            value_delimiter = ',',
            default_value = "json,ndjson,arrow"
        )]
        format: Vec<IngestFormat>,
        /// Experiences per request.
        #[arg(long, default_value_t = 1000)]
        batch: usize,
        /// Concurrent ingest connections.
        #[arg(long, default_value_t = 1)]
        concurrency: usize,
        /// Exact queries to time after ingest.
        #[arg(long, default_value_t = 200)]
        queries: usize,
        /// Leave out the video modality.
        #[arg(long)]
        no_video: bool,
        /// Seed of the synthetic data.
        #[arg(long, default_value_t = 42)]
        seed: u64,
        /// Print the machine-readable report (JSON) instead of the human one.
        #[arg(long)]
        json: bool,
    },
    /// REST top-K query throughput and latency at several concurrency levels.
    #[command(
        after_help = "Example: safeauto-db bench http --n 100000 --no-video --concurrency 1,8,32 --json"
    )]
    Http {
        /// Experiences to ingest.
        #[arg(long, default_value_t = 100_000)]
        n: usize,
        /// Concurrent clients to measure at, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,8,32")]
        concurrency: Vec<usize>,
        /// Requests per concurrency level.
        #[arg(long, default_value_t = 2000)]
        requests: usize,
        /// Hits per query.
        #[arg(long, default_value_t = 10)]
        k: usize,
        /// Leave out the video modality.
        #[arg(long)]
        no_video: bool,
        /// Send `exact: true`.
        #[arg(long)]
        exact: bool,
        /// Skip building the HNSW index generation (queries then scan).
        #[arg(long)]
        no_index: bool,
        /// Seed of the synthetic data.
        #[arg(long, default_value_t = 42)]
        seed: u64,
        #[command(flatten)]
        milvus: super::bench_milvus::MilvusArgs,
        /// Print the machine-readable report (JSON) instead of the human one.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: BenchCmd) -> Result<(), CliError> {
    if let BenchCmd::Recall(a) = cmd {
        return super::index::bench_recall(*a);
    }
    // A blocking HTTP client driving a child process: no async runtime.
    if let BenchCmd::Snapshot(a) = cmd {
        return super::bench_snapshot::run(a);
    }
    if let BenchCmd::Crash(a) = cmd {
        return super::crash::run(a);
    }
    if let BenchCmd::Filter(a) = cmd {
        return super::bench_filter::run(a);
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Other(format!("tokio runtime: {e}")))?;
    rt.block_on(async move {
        match cmd {
            BenchCmd::Ingest {
                n,
                format,
                batch,
                concurrency,
                queries,
                no_video,
                seed,
                json,
            } => {
                bench_ingest(
                    &format,
                    n,
                    batch,
                    concurrency,
                    queries,
                    !no_video,
                    seed,
                    json,
                )
                .await
            }
            BenchCmd::Http {
                n,
                concurrency,
                requests,
                k,
                no_video,
                exact,
                // The Milvus run always indexes: Milvus serves searches from its index.
                no_index: _,
                seed,
                milvus,
                json,
            } if milvus.wanted() => {
                super::bench_milvus::http(
                    &milvus,
                    n,
                    &concurrency,
                    requests,
                    k,
                    !no_video,
                    exact,
                    seed,
                    json,
                )
                .await
            }
            BenchCmd::Http {
                n,
                concurrency,
                requests,
                k,
                no_video,
                exact,
                no_index,
                seed,
                json,
                ..
            } => {
                bench_http(
                    n,
                    &concurrency,
                    requests,
                    k,
                    !no_video,
                    exact,
                    !no_index,
                    seed,
                    json,
                )
                .await
            }
            BenchCmd::Recall(_)
            | BenchCmd::Crash(_)
            | BenchCmd::Snapshot(_)
            | BenchCmd::Filter(_) => Ok(()),
        }
    })
}

/// Percentile of sorted samples (nearest rank).
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[i.clamp(1, sorted.len()) - 1]
}

/// A server on a loopback port over a temporary database with one bddx collection, `bench`.
struct Server {
    base: String,
    svc: Arc<Service>,
    running: Option<RunningServer>,
    dir: tempfile::TempDir,
}

async fn start_server() -> Result<Server, CliError> {
    let dir =
        tempfile::tempdir().map_err(|e| CliError::Other(format!("temporary directory: {e}")))?;
    let svc = Arc::new(crate::data::open(dir.path())?);
    svc.create("bench", Schema::builtin("bddx")?)?;
    let cfg = ServerConfig {
        max_body: 256 << 20,
        ..ServerConfig::default()
    };
    let running = crate::http::start(
        svc.clone(),
        "127.0.0.1:0"
            .parse()
            .map_err(|e| CliError::Other(format!("{e}")))?,
        cfg,
    )
    .await
    .map_err(|e| CliError::Other(format!("bind: {e}")))?;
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
    fn load(&self, n: usize, seed: u64, video: bool) -> Result<(), CliError> {
        let coll = self.svc.collection("bench")?;
        let bar = Progress::new(n as u64, "load data");
        let mut batch = Vec::with_capacity(2000);
        for row in Synth::new(SynthConfig {
            n,
            seed,
            video,
            id_prefix: "b".into(),
        }) {
            batch.push(row.to_experience(coll.schema())?);
            if batch.len() == 2000 {
                bar.inc(batch.len() as u64);
                coll.upsert(std::mem::take(&mut batch))?;
            }
        }
        coll.upsert(batch)?;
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
    format: IngestFormat,
    n: usize,
    batch: usize,
    video: bool,
    seed: u64,
    schema: &Schema,
) -> Result<Vec<Vec<u8>>, CliError> {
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
                let b = crate::data::columnar::batch(&refs, schema, None)
                    .map_err(|e| CliError::Other(format!("arrow batch: {e}")))?;
                let mut w = arrow_ipc::writer::StreamWriter::try_new(Vec::new(), &b.schema())
                    .and_then(|mut w| {
                        w.write(&b)?;
                        w.finish()?;
                        Ok(w)
                    })
                    .map_err(|e| CliError::Other(format!("arrow stream: {e}")))?;
                std::mem::take(w.get_mut())
            }
        };
        bar.inc(chunk.len() as u64);
        out.push(body);
    }
    bar.finish();
    Ok(out)
}

pub(super) async fn post(
    client: &reqwest::Client,
    url: &str,
    body: Vec<u8>,
    content_type: &str,
) -> Result<Value, CliError> {
    let r = client
        .post(url)
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .map_err(|e| CliError::Other(format!("POST {url}: {e}")))?;
    let status = r.status();
    let v: Value = r
        .json()
        .await
        .map_err(|e| CliError::Other(format!("POST {url}: bad JSON answer: {e}")))?;
    if !status.is_success() {
        return Err(CliError::Other(format!("POST {url}: {status}: {v}")));
    }
    Ok(v)
}

/// One timed ingest of `n` experiences into a fresh server; returns the server (for the query
/// part) and the figures.
async fn ingest_run(
    format: IngestFormat,
    n: usize,
    batch: usize,
    concurrency: usize,
    video: bool,
    seed: u64,
) -> Result<(Server, Value), CliError> {
    let server = start_server().await?;
    let schema = server.svc.collection("bench")?.schema().as_ref().clone();
    let batches = ingest_bodies(format, n, batch, video, seed, &schema)?;
    let bytes: usize = batches.iter().map(Vec::len).sum();
    let client = reqwest::Client::new();
    let url = format!("{}/experiences", server.base);
    let nbatches = batches.len() as u64;
    let bar = Progress::new(n as u64, format.name());
    let written0 = super::disk_ceiling::written_bytes();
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
            Ok::<u64, CliError>(accepted)
        }));
    }
    let mut accepted = 0;
    for t in tasks {
        accepted += t.await.map_err(|e| CliError::Other(e.to_string()))??;
    }
    let secs = t0.elapsed().as_secs_f64();
    bar.finish();
    // Peer: the same bytes made durable in as many fsync'ed appends, on the same filesystem.
    let written = super::disk_ceiling::written_bytes()
        .zip(written0)
        .map(|(a, b)| a.saturating_sub(b));
    let ceiling = match written {
        Some(w) if w > 0 => {
            let s = super::disk_ceiling::durable_write_seconds(server.dir.path(), w, nbatches)
                .map_err(|e| CliError::Other(format!("disk ceiling: {e}")))?;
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
async fn bench_ingest(
    formats: &[IngestFormat],
    n: usize,
    batch: usize,
    concurrency: usize,
    queries: usize,
    video: bool,
    seed: u64,
    json: bool,
) -> Result<(), CliError> {
    let mut runs = Vec::new();
    let mut last = None;
    for &f in formats {
        let (server, figures) = ingest_run(f, n, batch, concurrency, video, seed).await?;
        if let Some(prev) = last.replace(server) {
            Server::stop(prev).await;
        }
        runs.push(figures);
    }
    let Some(server) = last else {
        return Err(CliError::Input("--format: give at least one format".into()));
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
async fn bench_http(
    n: usize,
    levels: &[usize],
    requests: usize,
    k: usize,
    video: bool,
    exact: bool,
    index: bool,
    seed: u64,
    json: bool,
) -> Result<(), CliError> {
    let server = start_server().await?;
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
        .map_err(|e| CliError::Other(e.to_string()))??;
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
        .map_err(|e| CliError::Other(e.to_string()))?;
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

/// `requests` query bodies (cycled) sent by `c` concurrent clients: throughput and latency.
pub(super) async fn level(
    client: &reqwest::Client,
    url: &str,
    bodies: &Arc<Vec<String>>,
    requests: usize,
    c: usize,
) -> Result<Value, CliError> {
    let next = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..c.max(1) {
        let (client, url, bodies, next) = (
            client.clone(),
            url.to_string(),
            bodies.clone(),
            next.clone(),
        );
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= requests {
                    break;
                }
                let t = Instant::now();
                post(
                    &client,
                    &url,
                    bodies[i % bodies.len()].clone().into_bytes(),
                    "application/json",
                )
                .await?;
                lat.push(t.elapsed().as_secs_f64() * 1e3);
            }
            Ok::<Vec<f64>, CliError>(lat)
        }));
    }
    let mut lat = Vec::new();
    for t in tasks {
        lat.extend(t.await.map_err(|e| CliError::Other(e.to_string()))??);
    }
    let secs = t0.elapsed().as_secs_f64();
    lat.sort_by(f64::total_cmp);
    Ok(json!({
        "concurrency": c,
        "requests": lat.len(),
        "requests_per_second": lat.len() as f64 / secs,
        "p50_ms": percentile(&lat, 50.0),
        "p99_ms": percentile(&lat, 99.0),
    }))
}

/// 256 seeded query bodies (`/query` JSON) for the HTTP benches.
pub(super) fn query_bodies(seed: u64, video: bool, k: usize, exact: bool) -> Arc<Vec<String>> {
    Arc::new(
        Synth::new(SynthConfig { n: 256, seed: seed + 1, video, id_prefix: "q".into() })
            .map(|r| {
                let j = r.to_json();
                let mut b = json!({"control": j["control"], "predicates": j["predicates"], "k": k, "exact": exact});
                if video {
                    b["video"] = j["video"].clone();
                }
                b.to_string()
            })
            .collect(),
    )
}
