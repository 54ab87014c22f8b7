//! The demo's index and projector steps: build an HNSW generation over the synthetic
//! collection and check it against exact answers; train the ranking projector on the real
//! excerpt and compare it with the baseline on held-out queries.

use std::collections::BTreeSet;
use std::sync::atomic::AtomicBool;

use serde_json::{json, Value};

use safeauto_collection::{CollectionError, Payload, Query, QueryResult, Service, TrainRequest};

use super::{CliError, Progress};

/// A held-out query and the ground truth it is judged against.
pub struct DemoQuery {
    pub query: Query,
    pub truth: Payload,
}

fn ids(r: &QueryResult) -> Vec<String> {
    r.hits.iter().map(|h| h.id.clone()).collect()
}

/// Build an index over `coll` and measure recall@k of the ANN answers against exact ones.
pub fn index_section(
    svc: &Service,
    coll: &str,
    queries: &[Query],
    k: usize,
) -> Result<(Value, String), CliError> {
    let c = svc.collection(coll)?;
    let n = c.store().stats().experiences;
    let bar = Progress::new(n as u64, "build-index");
    let params = safeauto_index::IndexParams {
        m: 16,
        ef_construction: 100,
        ..Default::default()
    };
    let summary = c.build_index(&params, &mut |p| bar.set(p.done as u64))?;
    bar.finish();
    let (mut found, mut total, mut ann_ms, mut exact_ms) = (0usize, 0usize, 0f64, 0f64);
    for q in queries {
        let mut q = Query { k, ..q.clone() };
        let ann = c.query(&q).map_err(CollectionError::from)?;
        q.exact = true;
        let exact = c.query(&q).map_err(CollectionError::from)?;
        let truth: BTreeSet<String> = ids(&exact).into_iter().collect();
        found += ids(&ann).iter().filter(|i| truth.contains(*i)).count();
        total += truth.len();
        ann_ms += ann.took_ms;
        exact_ms += exact.took_ms;
    }
    let recall = found as f64 / total.max(1) as f64;
    let nq = queries.len().max(1) as f64;
    let report = json!({
        "generation": summary.generation,
        "rows": summary.rows,
        "dim": summary.dim,
        "build_seconds": summary.report.build_seconds,
        "unreachable_repaired": summary.report.unreachable_repaired,
        "recall_at_k": recall,
        "k": k,
        "mean_ann_ms": ann_ms / nq,
        "mean_exact_ms": exact_ms / nq,
    });
    let human = format!(
        "== HNSW index over {coll:?}\nbuilt generation {} ({} rows x {} dims) in {:.1} s, {} orphaned points repaired\n\
         recall@{k} of the graph search against exact answers: {recall:.3} over {} queries; mean {:.2} ms vs {:.2} ms exact\n",
        summary.generation,
        summary.rows,
        summary.dim,
        summary.report.build_seconds,
        summary.report.unreachable_repaired,
        queries.len(),
        ann_ms / nq,
        exact_ms / nq
    );
    Ok((report, human))
}

/// Train the projector on `coll` and report act@1 of baseline and projector on the same queries.
pub fn projector_section(
    svc: &Service,
    coll: &str,
    queries: &[DemoQuery],
    act_at_1: impl Fn(&Service, &[DemoQuery]) -> Result<f64, CliError>,
) -> Result<(Value, String), CliError> {
    let baseline = act_at_1(svc, queries)?;
    let req = TrainRequest {
        epochs: 100,
        ..TrainRequest::default()
    };
    let bar = Progress::new(req.epochs as u64, "train");
    let out = svc.collection(coll)?.train(
        &req,
        &mut |p| bar.set(p.epoch as u64),
        &AtomicBool::new(false),
    )?;
    bar.finish();
    let projector = act_at_1(svc, queries)?;
    let report = json!({
        "model": out.model,
        "rows": out.rows,
        "epochs": out.summary.epochs,
        "seconds": out.summary.seconds,
        "final_loss": out.summary.final_loss,
        "act_at_1_baseline": baseline,
        "act_at_1_projector": projector,
    });
    let human = format!(
        "== SafeAuto ranking projector on {coll:?}\ntrained model {} on {} experiences (TF-IDF text targets, {} epochs, {:.1} s, loss {:.4})\n\
         act@1 on the held-out queries: baseline {baseline:.3}, projector {projector:.3}\n",
        out.model, out.rows, out.summary.epochs, out.summary.seconds, out.summary.final_loss
    );
    Ok((report, human))
}
