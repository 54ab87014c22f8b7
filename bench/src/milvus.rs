//! `bench recall --backend milvus` and `bench http --backend milvus`: the same BDD-X-shaped
//! experiences in an embedded collection and a Milvus-backed one of one service, measured in
//! the same run. Recall@k is against the embedded backend's exact answers; agreement compares
//! both backends' answers to exact queries.

use std::collections::HashSet;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use safeauto_collection::{Backend, BackendSpec, Query, Service};
use safeauto_index::IndexParams;
use safeauto_storage::{Schema, ValidBatch};

use safeauto_datagen::experiences::{Synth, SynthConfig};

use crate::common::{level, percentile, post, query_bodies, MilvusArgs};
use crate::error::BenchError;
use crate::harness::Harness;
use crate::output::{emit, Progress};

fn load_average() -> Value {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| {
            let v: Vec<f64> = s
                .split_whitespace()
                .take(3)
                .filter_map(|x| x.parse().ok())
                .collect();
            (v.len() == 3).then(|| json!(v))
        })
        .unwrap_or(Value::Null)
}

/// A temporary service with the same synthetic experiences in `emb` (embedded) and `mil`
/// (Milvus), both indexed.
struct Pair {
    svc: Arc<Service>,
    _dir: tempfile::TempDir,
    load: Value,
}

fn timed<T>(f: impl FnOnce() -> Result<T, BenchError>) -> Result<(T, f64), BenchError> {
    let t = Instant::now();
    let v = f()?;
    Ok((v, t.elapsed().as_secs_f64()))
}

impl Pair {
    fn build(
        h: &dyn Harness,
        args: &MilvusArgs,
        n: usize,
        video: bool,
        seed: u64,
        index: &IndexParams,
        tag: &str,
    ) -> Result<Pair, BenchError> {
        let dir = tempfile::tempdir()
            .map_err(|e| BenchError::Other(format!("temporary directory: {e}")))?;
        let svc = Arc::new(h.open(dir.path())?);
        let schema = Schema::builtin("bddx")?;
        let emb = svc.create_with("emb", schema.clone(), &BackendSpec::Embedded)?;
        let mil = svc.create_with("mil", schema.clone(), &args.spec(tag)?)?;
        let mut report = serde_json::Map::new();
        for (name, c) in [("embedded", &emb), ("milvus", &mil)] {
            let bar = Progress::new(n as u64, &format!("load {name}"));
            let (_, ingest_s) = timed(|| {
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
                        c.upsert(ValidBatch::from_drafts(
                            std::mem::take(&mut batch),
                            &schema,
                        )?)?;
                    }
                }
                c.upsert(ValidBatch::from_drafts(batch, &schema)?)?;
                Ok(())
            })?;
            bar.finish();
            let bar = Progress::new(n as u64, &format!("build-index {name}"));
            let (outcome, build_s) =
                timed(|| Ok(c.build_index(index, &mut |p| bar.set(p.done as u64))?))?;
            bar.finish();
            report.insert(
                name.into(),
                json!({"ingest_seconds": ingest_s, "ingest_per_second": n as f64 / ingest_s,
                       "build_index_seconds": build_s, "index": outcome}),
            );
        }
        Ok(Pair {
            svc,
            _dir: dir,
            load: Value::Object(report),
        })
    }

    fn get(&self, name: &str) -> Result<Arc<dyn Backend>, BenchError> {
        Ok(self.svc.backend(name)?)
    }
}

fn queries(n: usize, seed: u64, video: bool, k: usize) -> Result<Vec<Query>, BenchError> {
    let schema = Schema::builtin("bddx")?;
    Synth::new(SynthConfig {
        n,
        seed,
        video,
        id_prefix: "q".into(),
    })
    .map(|r| Ok(Query::like(&r.to_experience(&schema)?, &schema, k)))
    .collect()
}

fn top_ids(c: &dyn Backend, qs: &[Query]) -> Result<(Vec<Vec<String>>, Vec<f64>), BenchError> {
    let mut ids = Vec::with_capacity(qs.len());
    let mut ms = Vec::with_capacity(qs.len());
    for q in qs {
        let t = Instant::now();
        let r = c.query(q)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        ids.push(r.hits.into_iter().map(|h| h.id).collect());
    }
    Ok((ids, ms))
}

/// Mean fraction of `truth`'s ids found, and the fraction of queries with the same id set.
fn compare(got: &[Vec<String>], truth: &[Vec<String>]) -> (f64, f64) {
    let mut recall = 0.0;
    let mut same = 0usize;
    for (g, t) in got.iter().zip(truth) {
        let ts: HashSet<&String> = t.iter().collect();
        let gs: HashSet<&String> = g.iter().collect();
        recall += gs.intersection(&ts).count() as f64 / ts.len().max(1) as f64;
        same += usize::from(gs == ts);
    }
    let n = truth.len().max(1) as f64;
    (recall / n, same as f64 / n)
}

fn latency(ms: &mut [f64]) -> Value {
    ms.sort_by(f64::total_cmp);
    let total: f64 = ms.iter().sum();
    json!({"qps": ms.len() as f64 / (total / 1e3).max(1e-9), "p50_ms": percentile(ms, 50.0), "p99_ms": percentile(ms, 99.0)})
}

/// The parameters of `bench recall --backend milvus` that its vector-level sibling shares.
pub struct RecallPlan<'a> {
    pub n: usize,
    pub queries: usize,
    pub k: usize,
    pub ef: &'a [usize],
    pub index: IndexParams,
    pub seed: u64,
    pub video: bool,
    pub json: bool,
    pub report: Option<&'a std::path::Path>,
}

pub fn recall(h: &dyn Harness, args: &MilvusArgs, p: RecallPlan<'_>) -> Result<(), BenchError> {
    let load_before = load_average();
    let pair = Pair::build(h, args, p.n, p.video, p.seed, &p.index, "recall")?;
    let (emb, mil) = (pair.get("emb")?, pair.get("mil")?);
    let qs = queries(p.queries, p.seed + 1, p.video, p.k)?;
    let exact: Vec<Query> = qs
        .iter()
        .map(|q| Query {
            exact: true,
            ..q.clone()
        })
        .collect();
    let bar = Progress::new(3, "exact queries");
    let (truth, mut emb_exact_ms) = top_ids(emb.as_ref(), &exact)?;
    bar.inc(1);
    let (mil_exact, mut mil_exact_ms) = top_ids(mil.as_ref(), &exact)?;
    bar.finish();
    let (agree_recall, agree_same) = compare(&mil_exact, &truth);
    let mut sweep = Vec::new();
    let bar = Progress::new(p.ef.len() as u64, "ef sweep");
    for &ef in p.ef {
        let at: Vec<Query> = qs
            .iter()
            .map(|q| Query {
                ef: Some(ef),
                ..q.clone()
            })
            .collect();
        let mut row = serde_json::Map::new();
        row.insert("ef".into(), json!(ef));
        for (name, c) in [("embedded", &emb), ("milvus", &mil)] {
            let (got, mut ms) = top_ids(c.as_ref(), &at)?;
            let (r, _) = compare(&got, &truth);
            let mut l = latency(&mut ms);
            l["recall"] = json!(r);
            row.insert(name.into(), l);
        }
        sweep.push(Value::Object(row));
        bar.inc(1);
    }
    bar.finish();
    let report = json!({
        "bench": "recall", "backends": ["embedded", "milvus"], "n": p.n, "video": p.video,
        "queries": p.queries, "k": p.k, "index": {"m": p.index.m, "ef_construction": p.index.ef_construction},
        "build": pair.load,
        "exact": {
            "embedded": latency(&mut emb_exact_ms),
            "milvus_wide_beam": latency(&mut mil_exact_ms),
            "milvus_ef": safeauto_collection::milvus::EXACT_EF,
        },
        "agreement_exact": {"recall_of_milvus_vs_embedded_exact": agree_recall, "same_top_k_fraction": agree_same},
        "sweep": sweep,
        "load_average_before": load_before, "load_average_after": load_average(),
    });
    finish(p.json, p.report, &report, || {
        let mut s = format!(
            "recall@{} over {} BDD-X-shaped experiences{}, {} queries; ground truth: embedded exact\n\
             exact queries: Milvus (ef {}) finds {:.4} of the embedded exact top-{} ({:.1}% of queries identical)\n  ef   embedded recall / QPS   milvus recall / QPS\n",
            p.k, p.n, if p.video { " with video" } else { "" }, p.queries,
            safeauto_collection::milvus::EXACT_EF, agree_recall, p.k, agree_same * 100.0
        );
        for r in &sweep {
            s.push_str(&format!(
                "{:>4}   {:>8.4} / {:>7.0}      {:>8.4} / {:>7.0}\n",
                r["ef"],
                f(&r["embedded"]["recall"]),
                f(&r["embedded"]["qps"]),
                f(&r["milvus"]["recall"]),
                f(&r["milvus"]["qps"])
            ));
        }
        s.trim_end().to_string()
    })?;
    drop_milvus(&pair)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

fn finish(
    json: bool,
    path: Option<&std::path::Path>,
    report: &Value,
    human: impl FnOnce() -> String,
) -> Result<(), BenchError> {
    if let Some(p) = path {
        let bytes =
            serde_json::to_vec_pretty(report).map_err(|e| BenchError::Other(e.to_string()))?;
        std::fs::write(p, bytes).map_err(|e| BenchError::io(p, e))?;
    }
    emit(json, report, human);
    Ok(())
}

/// Remove the bench's Milvus collections (the alias and its generations).
fn drop_milvus(pair: &Pair) -> Result<(), BenchError> {
    let info = pair.get("mil")?.info()?;
    let (url, alias) = match &info.backend {
        safeauto_collection::BackendInfo::Milvus(m) => (m.url.clone(), m.collection.clone()),
        safeauto_collection::BackendInfo::Embedded => return Ok(()),
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| BenchError::Other(e.to_string()))?;
    rt.block_on(async move {
        let c = safeauto_milvus::MilvusClient::connect(&url, Default::default()).await?;
        c.drop_alias(&alias).await?;
        for name in c.list_collections().await? {
            if name.starts_with(&format!("{alias}_g")) {
                c.drop_collection(&name).await?;
            }
        }
        Ok::<(), safeauto_milvus::MilvusError>(())
    })
    .map_err(|e| BenchError::Other(format!("dropping the bench collections: {e}")))
}

/// `bench http --backend milvus`: REST top-k QPS and latency on both collections at each
/// concurrency.
#[allow(clippy::too_many_arguments)]
pub async fn http(
    h: Arc<dyn Harness>,
    args: &MilvusArgs,
    n: usize,
    levels: &[usize],
    requests: usize,
    k: usize,
    video: bool,
    exact: bool,
    seed: u64,
    json: bool,
) -> Result<(), BenchError> {
    let load_before = load_average();
    let a = args.clone();
    let h2 = h.clone();
    let pair = tokio::task::spawn_blocking(move || {
        Pair::build(&*h2, &a, n, video, seed, &IndexParams::default(), "http")
    })
    .await
    .map_err(|e| BenchError::Other(e.to_string()))??;
    let running = h
        .serve(pair.svc.clone(), 256 << 20)
        .await
        .map_err(|e| BenchError::Other(format!("bind: {e}")))?;
    let bodies = query_bodies(seed, video, k, exact);
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(64)
        .timeout(Duration::from_secs(60))
        .build()
        .map_err(|e| BenchError::Other(e.to_string()))?;
    let mut out = serde_json::Map::new();
    for (name, coll) in [("embedded", "emb"), ("milvus", "mil")] {
        let url = format!("{}/v1/collections/{coll}/query", running.base_url());
        // Warm-up: the first query of a collection loads what it needs.
        post(
            &client,
            &url,
            bodies[0].clone().into_bytes(),
            "application/json",
        )
        .await?;
        let mut results = Vec::new();
        for &c in levels {
            results.push(level(&client, &url, &bodies, requests, c).await?);
        }
        out.insert(name.into(), json!(results));
    }
    let _ = running.stop().await;
    let report = json!({
        "bench": "http", "backends": ["embedded", "milvus"], "experiences": n, "video": video, "k": k,
        "exact": exact, "requests_per_level": requests, "build": pair.load, "levels": out,
        "load_average_before": load_before, "load_average_after": load_average(),
    });
    let human =
        || {
            let mut s =
                format!("REST top-{k} queries over {n} experiences, both backends in one run:\n");
            for name in ["embedded", "milvus"] {
                for r in report["levels"][name].as_array().into_iter().flatten() {
                    s.push_str(&format!(
                    "  {name:<8} concurrency {:>3}: {:>7.0} req/s, p50 {:.2} ms, p99 {:.2} ms\n",
                    r["concurrency"], f(&r["requests_per_second"]), f(&r["p50_ms"]), f(&r["p99_ms"])
                ));
                }
            }
            s.trim_end().to_string()
        };
    emit(json, &report, human);
    tokio::task::spawn_blocking(move || drop_milvus(&pair))
        .await
        .map_err(|e| BenchError::Other(e.to_string()))?
}
