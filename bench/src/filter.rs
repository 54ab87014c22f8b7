//! `safeauto-db bench filter`: recall@k of filtered ANN queries against exact search, and both
//! latencies, for range filters that keep 50%, 10%, 1% and 0.1% of the rows (plus the unfiltered
//! query as the peer); and, before the index is built, the exact scan of every row with and
//! without a payload index on the filtered field. Runs in-process on a temporary database of
//! synthetic BDD-X-shaped rows whose payload carries `bucket`, a seeded uniform integer in
//! 0..1000.

use std::collections::HashSet;
use std::time::Instant;

use clap::Args;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde_json::{json, Value};

use safeauto_collection::search::filter::{Bounds, Cond, Group, PayloadKey};
use safeauto_collection::search::payload_index::{PayloadIndexKind, PayloadIndexSpec};
use safeauto_collection::{CollectionError, Filter, Query};
use safeauto_index::{Plan, RowFilter};
use safeauto_storage::{Schema, ValidBatch};

use safeauto_datagen::experiences::{Synth, SynthConfig};

use crate::common::percentile;
use crate::error::BenchError;
use crate::harness::Harness;
use crate::output::{emit, Progress};

/// Buckets of the `bucket` payload field; a filter `bucket < t` keeps about t/BUCKETS.
const BUCKETS: u32 = 1000;

#[derive(Args, Debug)]
#[command(after_help = "Example: safeauto-db bench filter --n 100000 --no-video --json")]
pub struct BenchFilterArgs {
    /// Experiences in the collection.
    #[arg(long, default_value_t = 100_000)]
    pub n: usize,
    /// Queries per filter (drawn from the same generator with another seed).
    #[arg(long, default_value_t = 200)]
    pub queries: usize,
    /// Hits per query (recall@k is measured against the exact top-k).
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// HNSW beam width of the ANN queries.
    #[arg(long, default_value_t = safeauto_collection::search::DEFAULT_EF)]
    pub ef: usize,
    /// Rows without the 1024-d video modality (control, predicates and text only).
    #[arg(long)]
    pub no_video: bool,
    /// Leave `bucket` without a payload index (filters then read every indexed row's payload).
    #[arg(long)]
    pub no_payload_index: bool,
    /// Queries per filter for the scan without an index generation (with and without the
    /// payload index), which reads every row per query.
    #[arg(long, default_value_t = 40)]
    pub scan_queries: usize,
    /// Seed of the synthetic data and the queries.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Print the machine-readable report (JSON) instead of the human one.
    #[arg(long)]
    pub json: bool,
}

/// (label, threshold of `bucket < t`); None is the unfiltered peer.
const CASES: [(&str, Option<u32>); 5] = [
    ("none", None),
    ("50%", Some(500)),
    ("10%", Some(100)),
    ("1%", Some(10)),
    ("0.1%", Some(1)),
];

/// The exact scan of a collection without an index generation (every row is tail), per filter:
/// latency without a payload index on `bucket` and, when `indexed`, with one declared (then
/// dropped again), and whether both gave the same hits.
fn scan_rows(
    coll: &safeauto_collection::Collection,
    queries: &[Query],
    indexed: bool,
) -> Result<Vec<Value>, BenchError> {
    let spec = PayloadIndexSpec {
        field: "bucket".into(),
        kind: PayloadIndexKind::Integer,
    };
    let bar = Progress::new((CASES.len() * queries.len() * 2) as u64, "scan");
    let run = |filter: &Filter| -> Result<(Vec<f64>, Vec<Vec<String>>), BenchError> {
        let (mut ms, mut hits) = (Vec::new(), Vec::new());
        for q in queries {
            let mut q = q.clone();
            q.filter = filter.clone();
            let t = Instant::now();
            let r = coll.query(&q).map_err(CollectionError::from)?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            hits.push(r.hits.into_iter().map(|h| h.id).collect());
            bar.inc(1);
        }
        ms.sort_by(f64::total_cmp);
        Ok((ms, hits))
    };
    let mut rows = Vec::new();
    for (label, threshold) in CASES {
        let filter = threshold.map_or_else(Filter::default, bucket_filter);
        // Warm the embedding cache (and, declared, the payload indexes) outside the timing.
        if let Some(q) = queries.first() {
            coll.query(q).map_err(CollectionError::from)?;
        }
        let (plain_ms, plain_hits) = run(&filter)?;
        let mut row = json!({
            "filter": label,
            "scan_ms_p50": percentile(&plain_ms, 50.0),
        });
        if indexed {
            coll.create_payload_index(spec.clone())?;
            if let Some(q) = queries.first() {
                coll.query(q).map_err(CollectionError::from)?;
            }
            let (ix_ms, ix_hits) = run(&filter)?;
            coll.drop_payload_index(&spec.field)?;
            row["indexed_scan_ms_p50"] = json!(percentile(&ix_ms, 50.0));
            row["indexed_over_plain_latency"] =
                json!(percentile(&ix_ms, 50.0) / percentile(&plain_ms, 50.0).max(1e-9));
            row["same_hits"] = json!(ix_hits == plain_hits);
        }
        rows.push(row);
    }
    bar.finish();
    Ok(rows)
}

fn bucket_filter(threshold: u32) -> Filter {
    Filter {
        cond: Some(Group {
            must: vec![Cond::Range {
                key: PayloadKey {
                    path: vec!["bucket".into()],
                },
                bounds: Bounds {
                    lt: Some(f64::from(threshold)),
                    ..Bounds::default()
                },
            }],
            ..Group::default()
        }),
        ..Filter::default()
    }
}

pub fn run(h: &dyn Harness, a: BenchFilterArgs) -> Result<(), BenchError> {
    let dir =
        tempfile::tempdir().map_err(|e| BenchError::Other(format!("temporary directory: {e}")))?;
    let svc = h.open(dir.path())?;
    let coll = svc.create("bench", Schema::builtin("bddx")?)?;
    let schema = coll.schema().clone();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(a.seed);
    let mut buckets = std::collections::HashMap::with_capacity(a.n);
    let bar = Progress::new(a.n as u64, "load data");
    let mut batch = Vec::with_capacity(2000);
    let t_load = Instant::now();
    for mut row in Synth::new(SynthConfig {
        n: a.n,
        seed: a.seed,
        video: !a.no_video,
        id_prefix: "b".into(),
    }) {
        let b: u32 = rng.random_range(0..BUCKETS);
        if let Some(p) = row.payload.as_object_mut() {
            p.insert("bucket".into(), json!(b));
        }
        buckets.insert(row.id.clone(), b);
        batch.push(row.to_draft());
        if batch.len() == 2000 {
            bar.inc(batch.len() as u64);
            coll.upsert(ValidBatch::from_drafts(
                std::mem::take(&mut batch),
                &schema,
            )?)?;
        }
    }
    coll.upsert(ValidBatch::from_drafts(batch, &schema)?)?;
    bar.finish();
    let load_s = t_load.elapsed().as_secs_f64();
    // The scan below times queries, not a compaction finishing beside them.
    coll.store().wait_for_compaction();
    let queries: Vec<Query> = Synth::new(SynthConfig {
        n: a.queries,
        seed: a.seed ^ 0x9E37_79B9,
        video: !a.no_video,
        id_prefix: "q".into(),
    })
    .map(|r| Ok(Query::like(&r.to_experience(&schema)?, &schema, a.k)))
    .collect::<Result<_, BenchError>>()?;

    let scan = scan_rows(
        &coll,
        &queries[..a.scan_queries.min(queries.len())],
        !a.no_payload_index,
    )?;
    if !a.no_payload_index {
        coll.create_payload_index(PayloadIndexSpec {
            field: "bucket".into(),
            kind: PayloadIndexKind::Integer,
        })?;
    }
    let bar = Progress::new(a.n as u64, "build index");
    let t_build = Instant::now();
    let b2 = bar.clone_handle();
    coll.build_index(&safeauto_index::IndexParams::default(), &mut |p| {
        b2.set(p.done as u64)
    })?;
    bar.finish();
    let build_s = t_build.elapsed().as_secs_f64();
    let g = coll
        .generation()
        .ok_or_else(|| BenchError::Other("the index build installed no generation".into()))?;

    let cases = CASES;
    let bar = Progress::new((cases.len() * queries.len()) as u64, "query");
    let mut rows = Vec::new();
    for (label, threshold) in cases {
        let filter = threshold.map_or_else(Filter::default, bucket_filter);
        let allowed = threshold.map(|t| {
            let mut f = RowFilter::none(g.index.len());
            for (id, b) in &buckets {
                if *b < t {
                    if let Some(r) = g.index.row_of(id) {
                        f.allow(r);
                    }
                }
            }
            f
        });
        let plan = g.index.plan(a.k, a.ef, allowed.as_ref());
        let (mut ann_ms, mut exact_ms, mut recall) = (Vec::new(), Vec::new(), Vec::new());
        let mut recall_by_score = Vec::new();
        let mut wrong = 0usize;
        let mut unindexed = Vec::new();
        for q in &queries {
            let mut q = q.clone();
            q.filter = filter.clone();
            q.ef = Some(a.ef);
            q.exact = true;
            let t = Instant::now();
            let truth = coll.query(&q).map_err(CollectionError::from)?;
            exact_ms.push(t.elapsed().as_secs_f64() * 1e3);
            q.exact = false;
            let t = Instant::now();
            let got = coll.query(&q).map_err(CollectionError::from)?;
            ann_ms.push(t.elapsed().as_secs_f64() * 1e3);
            if let Some(r) = &got.filter {
                unindexed.clone_from(&r.unindexed_fields);
            }
            let want: HashSet<&str> = truth.hits.iter().map(|h| h.id.as_str()).collect();
            let hit = got
                .hits
                .iter()
                .filter(|h| want.contains(h.id.as_str()))
                .count();
            recall.push(if want.is_empty() {
                1.0
            } else {
                hit as f64 / want.len() as f64
            });
            // Ties at the k-th score make id recall understate: a hit scoring as well as the
            // exact k-th is as good as it (ann-benchmarks counts distance, not ids).
            recall_by_score.push(match truth.hits.last() {
                None => 1.0,
                Some(kth) => {
                    let bar = kth.score - 1e-5 * kth.score.abs().max(1.0);
                    let good = got.hits.iter().filter(|h| h.score >= bar).count();
                    good.min(want.len()) as f64 / want.len() as f64
                }
            });
            // Every returned hit must satisfy the filter.
            wrong += got
                .hits
                .iter()
                .filter(|h| threshold.is_some_and(|t| buckets.get(&h.id).is_none_or(|b| *b >= t)))
                .count();
            bar.inc(1);
        }
        ann_ms.sort_by(f64::total_cmp);
        exact_ms.sort_by(f64::total_cmp);
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        rows.push(json!({
            "filter": label,
            "allowed_rows": allowed.as_ref().map_or(g.index.len(), RowFilter::count),
            "plan": match plan {
                Plan::Graph { .. } => "graph",
                Plan::ExactFiltered => "exact_filtered",
                Plan::Empty => "empty",
            },
            "recall_at_k": mean(&recall),
            "min_recall": recall.iter().copied().fold(f64::INFINITY, f64::min),
            "recall_by_score": mean(&recall_by_score),
            "min_recall_by_score": recall_by_score.iter().copied().fold(f64::INFINITY, f64::min),
            "queries_below_half_recall": recall.iter().filter(|r| **r < 0.5).count(),
            "hits_violating_filter": wrong,
            "ann_ms_mean": mean(&ann_ms),
            "ann_ms_p50": percentile(&ann_ms, 50.0),
            "ann_ms_p99": percentile(&ann_ms, 99.0),
            "exact_ms_mean": mean(&exact_ms),
            "exact_ms_p50": percentile(&exact_ms, 50.0),
            "ann_over_exact_latency": mean(&ann_ms) / mean(&exact_ms).max(1e-9),
            "unindexed_fields": unindexed,
        }));
    }
    bar.finish();
    let report = json!({
        "n": a.n,
        "queries": a.queries,
        "k": a.k,
        "ef": a.ef,
        "video": !a.no_video,
        "payload_index": !a.no_payload_index,
        "load_seconds": load_s,
        "build_seconds": build_s,
        "scan_queries": a.scan_queries.min(a.queries),
        "scan_without_generation": scan,
        "results": rows,
    });
    emit(a.json, &report, || human(&report));
    Ok(())
}

fn human(r: &Value) -> String {
    let mut s = format!(
        "bench filter: n={} queries={} k={} ef={} video={} payload_index={}\n",
        r["n"], r["queries"], r["k"], r["ef"], r["video"], r["payload_index"]
    );
    s.push_str("filter  allowed  plan            recall@k  min    ann p50 ms  exact p50 ms\n");
    for row in r["results"].as_array().into_iter().flatten() {
        s.push_str(&format!(
            "{:<7} {:>8} {:<15} {:>8.4} {:>6.2} {:>10.3} {:>12.3}\n",
            row["filter"].as_str().unwrap_or(""),
            row["allowed_rows"],
            row["plan"].as_str().unwrap_or(""),
            row["recall_at_k"].as_f64().unwrap_or(f64::NAN),
            row["min_recall"].as_f64().unwrap_or(f64::NAN),
            row["ann_ms_p50"].as_f64().unwrap_or(f64::NAN),
            row["exact_ms_p50"].as_f64().unwrap_or(f64::NAN),
        ));
    }
    s.push_str("without an index generation (exact scan), p50 ms:\nfilter  plain      payload index  ratio  same hits\n");
    for row in r["scan_without_generation"]
        .as_array()
        .into_iter()
        .flatten()
    {
        s.push_str(&format!(
            "{:<7} {:>9.3} {:>14.3} {:>6.3}  {}\n",
            row["filter"].as_str().unwrap_or(""),
            row["scan_ms_p50"].as_f64().unwrap_or(f64::NAN),
            row["indexed_scan_ms_p50"].as_f64().unwrap_or(f64::NAN),
            row["indexed_over_plain_latency"]
                .as_f64()
                .unwrap_or(f64::NAN),
            row["same_hits"],
        ));
    }
    s
}
