//! Insert throughput, search QPS / p50 / p99 at several concurrencies and consistency levels,
//! and read-after-write latency, against a Milvus server (not a test: numbers, no assertions).
//!
//! ```text
//! milvus/scripts/milvus-server.sh run -- \
//!     cargo run --release -p safeauto-milvus --example milvus_bench -- --rows 20000 --json
//! ```

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use safeauto_milvus::{
    ClientConfig, CollectionSpec, Consistency, Expr, Field, Fields, MilvusClient, MilvusError,
    RemoteCollection, Row, Scalar, ScalarKind, SearchParams,
};
use serde::Serialize;
use serde_json::json;

#[derive(Parser, Debug)]
#[command(about = "Benchmark a Milvus server through safeauto-milvus")]
struct Args {
    #[arg(
        long,
        env = "SAFEAUTO_MILVUS_URL",
        default_value = "http://127.0.0.1:19530"
    )]
    url: String,
    /// Rows to insert.
    #[arg(long, default_value_t = 20_000)]
    rows: usize,
    /// Unified embedding dimension.
    #[arg(long, default_value_t = 128)]
    dim: usize,
    /// Store BDD-X-shaped raw modalities too (video 1024 floats, control 28).
    #[arg(long)]
    raw: bool,
    /// Rows per upsert call.
    #[arg(long, default_value_t = 1_000)]
    batch: usize,
    /// Searches per (consistency, concurrency) cell.
    #[arg(long, default_value_t = 400)]
    queries: usize,
    #[arg(long, default_value_t = 10)]
    k: usize,
    #[arg(long, default_value_t = 64)]
    ef: usize,
    #[arg(long, value_delimiter = ',', default_value = "1,8,32")]
    concurrency: Vec<usize>,
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "strong,session,eventually"
    )]
    consistency: Vec<String>,
    /// Write-then-read rounds per consistency level.
    #[arg(long, default_value_t = 30)]
    raw_rounds: usize,
    #[arg(long, default_value_t = 1)]
    shards: u32,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Keep the collection afterwards.
    #[arg(long)]
    keep: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct SearchCell {
    consistency: String,
    concurrency: usize,
    queries: usize,
    qps: f64,
    p50_ms: f64,
    p99_ms: f64,
}

#[derive(Serialize)]
struct ReadAfterWrite {
    consistency: String,
    rounds: usize,
    /// Rounds whose search, right after the acknowledged write, found the row.
    visible: usize,
    write_p50_ms: f64,
    read_p50_ms: f64,
    read_p99_ms: f64,
}

fn unit(rng: &mut Xoshiro256PlusPlus, dim: usize) -> Vec<f32> {
    let v: Vec<f32> = (0..dim).map(|_| StandardNormal.sample(rng)).collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
    v.into_iter().map(|x| x / n).collect()
}

fn make_row(rng: &mut Xoshiro256PlusPlus, i: usize, args: &Args) -> Row {
    let mut r = Row::new(format!("train-{i}"), unit(rng, args.dim));
    r.predicates = (0..20u16).filter(|_| rng.random_bool(0.2)).collect();
    let video = format!("{:08x}", i / 8);
    r.scalars = BTreeMap::from([("video_id".into(), Scalar::Str(video.clone()))]);
    r.payload = json!({"video_id": video, "split": "train", "clip": format!("{video}_{i}")});
    r.text = Some("The car slows down because the light turned red".into());
    if args.raw {
        r.raw.insert("video".into(), unit(rng, 1024));
        r.raw.insert("control".into(), unit(rng, 28));
    }
    r.lsn = i as u64 + 1;
    r
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let idx = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[idx.min(sorted.len() - 1)]
}

type BoxError = Box<dyn std::error::Error + Send + Sync>;

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

async fn search_cell(
    col: &RemoteCollection,
    queries: Arc<Vec<Vec<f32>>>,
    concurrency: usize,
    params: &SearchParams,
) -> Result<(f64, Vec<f64>), BoxError> {
    let per = queries.len().div_ceil(concurrency);
    let started = Instant::now();
    let mut tasks = Vec::new();
    for t in 0..concurrency {
        let col = col.clone();
        let queries = queries.clone();
        let params = params.clone();
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            for q in queries.iter().skip(t * per).take(per) {
                let s = Instant::now();
                col.search(std::slice::from_ref(q), &params).await?;
                lat.push(ms(s.elapsed()));
            }
            Ok::<_, MilvusError>(lat)
        }));
    }
    let mut lat = Vec::new();
    for t in tasks {
        lat.extend(t.await??);
    }
    let wall = started.elapsed().as_secs_f64();
    lat.sort_by(f64::total_cmp);
    Ok((lat.len() as f64 / wall, lat))
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

#[tokio::main]
async fn main() -> Result<(), BoxError> {
    let args = Args::parse();
    let levels: Vec<Consistency> = args
        .consistency
        .iter()
        .map(|s| Consistency::parse(s).ok_or_else(|| format!("unknown consistency {s:?}")))
        .collect::<Result<_, _>>()?;
    let mut spec = CollectionSpec::new(args.dim, 20)
        .scalar("video_id", ScalarKind::VarChar { max_len: 64 })
        .shards(args.shards);
    if args.raw {
        spec = spec.raw("video", 1024).raw("control", 28);
    }
    let admin = MilvusClient::connect(&args.url, ClientConfig::default()).await?;
    let version = admin.server_version().await?;
    let name = format!("bench_{}", std::process::id());
    admin.drop_collection(&name).await?;
    let load_before = load_average();
    let col = admin.create_collection(&name, &spec).await?;

    let mut rng = Xoshiro256PlusPlus::seed_from_u64(args.seed);
    let rows: Vec<Row> = (0..args.rows)
        .map(|i| make_row(&mut rng, i, &args))
        .collect();
    let bar = ProgressBar::new(args.rows as u64).with_style(
        ProgressStyle::with_template("insert {bar:40} {pos}/{len} rows {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    for chunk in rows.chunks(args.batch.max(1)) {
        col.upsert(chunk, |_, _| {}).await?;
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    let insert_s = started.elapsed().as_secs_f64();
    // The same rows without the before-image read of atomic batches, into a scratch collection.
    let plain_name = format!("{name}_plain");
    admin.drop_collection(&plain_name).await?;
    admin.create_collection(&plain_name, &spec).await?;
    let plain_cfg = ClientConfig {
        atomic_batches: false,
        ..ClientConfig::default()
    };
    let plain = MilvusClient::connect(&args.url, plain_cfg)
        .await?
        .collection(&plain_name, spec.clone());
    let started = Instant::now();
    for chunk in rows.chunks(args.batch.max(1)) {
        plain.upsert(chunk, |_, _| {}).await?;
    }
    let plain_s = started.elapsed().as_secs_f64();
    admin.drop_collection(&plain_name).await?;
    let started = Instant::now();
    let index = col.build_index(None).await?;
    let index_s = started.elapsed().as_secs_f64();

    let queries: Arc<Vec<Vec<f32>>> = Arc::new(
        (0..args.queries)
            .map(|_| unit(&mut rng, args.dim))
            .collect(),
    );
    let params = SearchParams {
        k: args.k,
        ef: Some(args.ef),
        filter: Expr::All,
        fields: Fields::HIT,
    };
    let mut cells = Vec::new();
    let mut raw_rows = Vec::new();
    for &level in &levels {
        let cfg = ClientConfig {
            consistency: level,
            ..ClientConfig::default()
        };
        let client = MilvusClient::connect(&args.url, cfg).await?;
        let c = client.collection(&name, spec.clone());
        // Warm-up: connection, query node caches.
        search_cell(
            &c,
            Arc::new(queries[..queries.len().min(20)].to_vec()),
            1,
            &params,
        )
        .await?;
        for &conc in &args.concurrency {
            let (qps, lat) = search_cell(&c, queries.clone(), conc.max(1), &params).await?;
            cells.push(SearchCell {
                consistency: format!("{level:?}").to_lowercase(),
                concurrency: conc,
                queries: lat.len(),
                qps,
                p50_ms: percentile(&lat, 0.5),
                p99_ms: percentile(&lat, 0.99),
            });
        }
        // Read-after-write: a write, then at once a search for exactly that row.
        let mut writes = Vec::new();
        let mut reads = Vec::new();
        let mut visible = 0;
        for round in 0..args.raw_rounds {
            let row = make_row(
                &mut rng,
                args.rows + 1_000_000 * (cells.len() + 1) + round,
                &args,
            );
            let s = Instant::now();
            c.upsert(std::slice::from_ref(&row), |_, _| {}).await?;
            writes.push(ms(s.elapsed()));
            let p = SearchParams {
                k: 1,
                ef: Some(args.ef),
                filter: Expr::eq(Field::Id, row.id.as_str()),
                fields: Fields::ID_ONLY,
            };
            let s = Instant::now();
            let hits = c.search(std::slice::from_ref(&row.embedding), &p).await?;
            reads.push(ms(s.elapsed()));
            if hits.first().is_some_and(|h| !h.is_empty()) {
                visible += 1;
            }
        }
        writes.sort_by(f64::total_cmp);
        reads.sort_by(f64::total_cmp);
        raw_rows.push(ReadAfterWrite {
            consistency: format!("{level:?}").to_lowercase(),
            rounds: args.raw_rounds,
            visible,
            write_p50_ms: percentile(&writes, 0.5),
            read_p50_ms: percentile(&reads, 0.5),
            read_p99_ms: percentile(&reads, 0.99),
        });
    }
    if !args.keep {
        admin.drop_collection(&name).await?;
    }
    let report = json!({
        "server_version": version,
        "url": args.url,
        "rows": args.rows,
        "dim": args.dim,
        "raw_modalities": args.raw,
        "shards": args.shards,
        "batch": args.batch,
        "k": args.k,
        "ef": args.ef,
        "load_average_before": load_before,
        "load_average_after": load_average(),
        "insert": {
            "atomic_seconds": insert_s,
            "atomic_rows_per_s": args.rows as f64 / insert_s,
            "plain_seconds": plain_s,
            "plain_rows_per_s": args.rows as f64 / plain_s,
            "atomic_over_plain_time": insert_s / plain_s,
        },
        "index": {"seconds": index_s, "indexed_rows": index.indexed_rows},
        "search": cells,
        "read_after_write": raw_rows,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "milvus {version} at {}: {} rows, dim {}, raw {}",
            args.url, args.rows, args.dim, args.raw
        );
        println!(
            "load average before {load_before}, after {}",
            load_average()
        );
        println!(
            "insert (batches of {}): atomic {:.0} rows/s ({insert_s:.1} s), plain {:.0} rows/s ({plain_s:.1} s); index build {index_s:.1} s",
            args.batch,
            args.rows as f64 / insert_s,
            args.rows as f64 / plain_s,
        );
        println!(
            "{:<11} {:>5} {:>9} {:>9} {:>9}",
            "consistency", "conc", "qps", "p50 ms", "p99 ms"
        );
        for c in &cells {
            println!(
                "{:<11} {:>5} {:>9.1} {:>9.2} {:>9.2}",
                c.consistency, c.concurrency, c.qps, c.p50_ms, c.p99_ms
            );
        }
        println!(
            "read after write: consistency, visible/rounds, write p50, read p50, read p99 (ms)"
        );
        for r in &raw_rows {
            println!(
                "{:<11} {:>3}/{:<3} {:>8.2} {:>8.2} {:>8.2}",
                r.consistency, r.visible, r.rounds, r.write_p50_ms, r.read_p50_ms, r.read_p99_ms
            );
        }
    }
    Ok(())
}
