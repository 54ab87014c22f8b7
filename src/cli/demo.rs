//! `safeauto-db demo`: the main job on an embedded default. It builds a database (temporary
//! unless `--dir`), ingests seeded synthetic experiences with video and the committed bddx-real
//! excerpt, runs held-out queries and prints what was retrieved for a few scenarios.

use std::collections::BTreeSet;
use std::path::PathBuf;

use clap::Args;
use serde_json::{json, Value};

use safeauto_collection::{CollectionError, Payload, PayloadConventions, Query, Service};
use safeauto_drive::{CollectionRetriever, LabelledSituation, Situation};
use safeauto_storage::{Schema, ValidBatch};

use super::demo_ml::DemoQuery;
use super::{emit, CliError, JsonFlag, Progress};
use crate::data::bddx::{self, bddx_real_experience, Bddx};
use safeauto_datagen::experiences::{Synth, SynthConfig};

const EXCERPT_TRAIN: &str = include_str!("../../examples/data/bddx-real-excerpt-train.jsonl");
const EXCERPT_DEV: &str = include_str!("../../examples/data/bddx-real-excerpt-dev.jsonl");

#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Keep the database here instead of a temporary directory.
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Synthetic experiences to ingest.
    #[arg(long, default_value_t = 4000)]
    n: usize,
    /// Held-out synthetic queries.
    #[arg(long, default_value_t = 200)]
    queries: usize,
    /// Seed of the synthetic data.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    #[command(flatten)]
    json: JsonFlag,
}

fn labels(payload: &Payload) -> BTreeSet<String> {
    Bddx.action_labels(payload)
}

fn text(payload: &Payload) -> String {
    Bddx.scenario_text(payload).unwrap_or_default()
}

struct Section {
    report: Value,
    human: String,
}

/// Query with each (body, truth payload); measure act@1 and keep a few examples to show.
fn evaluate(
    svc: &Service,
    coll: &str,
    queries: &[DemoQuery],
    show: usize,
    title: &str,
) -> Result<Section, CliError> {
    let coll = svc.collection(coll)?;
    let mut hits1 = 0usize;
    let mut examples = Vec::new();
    let mut human = format!("== {title}\n");
    let mut lat = Vec::new();
    let bar = Progress::new(queries.len() as u64, "queries");
    for (i, DemoQuery { query, truth }) in queries.iter().enumerate() {
        let r = coll.query(query).map_err(CollectionError::from)?;
        lat.push(r.took_ms);
        let top_ok = r
            .hits
            .first()
            .is_some_and(|h| labels(&h.payload) == labels(truth));
        hits1 += top_ok as usize;
        if i < show {
            human.push_str(&format!("query: {}\n", text(truth)));
            for h in r.hits.iter().take(3) {
                let mark = if labels(&h.payload) == labels(truth) {
                    "same action"
                } else {
                    "other action"
                };
                human.push_str(&format!(
                    "   {:.3}  [{mark}]  {}\n",
                    h.score,
                    text(&h.payload)
                ));
            }
            examples.push(json!({"query": text(truth), "hits": r.hits.iter().take(3).map(|h| json!({"id": h.id, "score": h.score, "text": text(&h.payload)})).collect::<Vec<_>>()}));
        }
        bar.inc(1);
    }
    bar.finish();
    lat.sort_by(f64::total_cmp);
    let act1 = hits1 as f64 / queries.len().max(1) as f64;
    let p50 = lat.get(lat.len() / 2).copied().unwrap_or(0.0);
    human.push_str(&format!(
        "act@1 (top hit has the query's ground-truth action set): {act1:.3} over {} queries; median query {p50:.2} ms\n",
        queries.len()
    ));
    Ok(Section {
        report: json!({"queries": queries.len(), "act_at_1": act1, "median_ms": p50, "examples": examples}),
        human,
    })
}

pub fn run(a: DemoArgs) -> Result<(), CliError> {
    let tmp;
    let dir = match &a.dir {
        Some(d) => d.clone(),
        None => {
            tmp = tempfile::tempdir()
                .map_err(|e| CliError::Other(format!("temporary directory: {e}")))?;
            tmp.path().to_path_buf()
        }
    };
    let svc = crate::data::open(&dir)?;
    let schema = Schema::builtin("bddx")?;

    // 1. Synthetic experiences with video.
    let synth_coll = svc.create("synth", schema.clone())?;
    let bar = Progress::new(a.n as u64, "ingest synth");
    let drafts = Synth::new(SynthConfig {
        n: a.n,
        seed: a.seed,
        video: true,
        id_prefix: "synth".into(),
    })
    .map(|r| r.to_draft())
    .collect();
    for chunk in ValidBatch::from_drafts(drafts, &schema)?.into_chunks(1000) {
        let len = chunk.len() as u64;
        synth_coll.upsert(chunk)?;
        bar.inc(len);
    }
    bar.finish();
    let synth_queries: Vec<DemoQuery> = Synth::new(SynthConfig {
        n: a.queries,
        seed: a.seed + 1000,
        video: true,
        id_prefix: "query".into(),
    })
    .map(|r| {
        Ok(DemoQuery {
            query: Query::like(&r.to_experience(&schema)?, &schema, 3),
            truth: r.payload.as_object().cloned().unwrap_or_default(),
        })
    })
    .collect::<Result<_, CliError>>()?;
    let synth = evaluate(
        &svc,
        "synth",
        &synth_queries,
        3,
        "synthetic BDD-X-shaped experiences (video + control + predicates)",
    )?;

    // 2. The committed real excerpt: database = train rows, queries = dev rows (other videos).
    let real_coll = svc.create("bddx-real", schema.clone())?;
    let train = excerpt_rows(EXCERPT_TRAIN)?
        .iter()
        .enumerate()
        .map(|(i, v)| bddx_real_experience(v, &format!("excerpt line {}", i + 1), &schema))
        .collect::<Result<Vec<_>, _>>()?;
    real_coll.upsert(ValidBatch::check(&schema, train)?)?;
    let real_queries: Vec<DemoQuery> = excerpt_rows(EXCERPT_DEV)?
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let e = bddx_real_experience(v, &format!("excerpt line {}", i + 1), &schema)?;
            Ok(DemoQuery {
                truth: safeauto_collection::conventions::parse_payload(&e.payload),
                query: Query::like(&e, &schema, 3),
            })
        })
        .collect::<Result<_, CliError>>()?;
    let real = evaluate(
        &svc,
        "bddx-real",
        &real_queries,
        3,
        "real BDD-X excerpt (no video: control + predicates)",
    )?;

    let pipeline = pipeline_section(&svc, "bddx-real")?;

    // 4. An HNSW index over the synthetic collection, checked against exact answers.
    let queries: Vec<Query> = synth_queries.iter().map(|q| q.query.clone()).collect();
    let (index_report, index_human) = super::demo_ml::index_section(&svc, "synth", &queries, 10)?;

    // 5. The SafeAuto ranking projector trained on the excerpt, against the baseline.
    let act1 = |svc: &Service, qs: &[DemoQuery]| -> Result<f64, CliError> {
        Ok(evaluate(svc, "bddx-real", qs, 0, "")?.report["act_at_1"]
            .as_f64()
            .unwrap_or(f64::NAN))
    };
    let (proj_report, proj_human) =
        super::demo_ml::projector_section(&svc, "bddx-real", &real_queries, act1)?;

    let report = json!({
        "database": dir.display().to_string(),
        "embedder": "baseline",
        "synthetic": synth.report,
        "bddx_real_excerpt": real.report,
        "pipeline": pipeline.report,
        "index": index_report,
        "projector": proj_report,
    });
    emit(a.json.json, &report, || {
        format!(
            "safeauto-db demo: database at {} ({})\n\n{}\n{}\n{}\n{}\n{}",
            dir.display(),
            if a.dir.is_some() { "kept" } else { "temporary" },
            synth.human,
            real.human,
            pipeline.human,
            index_human,
            proj_human
        )
    });
    Ok(())
}

/// The rows of a committed excerpt file.
fn excerpt_rows(text: &str) -> Result<Vec<Value>, CliError> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| CliError::Input(format!("excerpt line {}: {e}", i + 1)))
        })
        .collect()
}

/// 3. The driving pipeline on the excerpt: each dev row retrieves its top-2 train experiences;
///    the built-in retrieval policy answers, and the MLN verifies (and re-prompts) with each rule set.
fn pipeline_section(svc: &Service, coll: &str) -> Result<Section, CliError> {
    let retriever = CollectionRetriever {
        collection: svc.collection(coll)?,
        reader: std::sync::Arc::new(Bddx),
    };
    let schema = retriever.collection.schema().clone();
    let rows = excerpt_rows(EXCERPT_DEV)?
        .iter()
        .enumerate()
        .map(|(i, row)| {
            Ok(LabelledSituation {
                situation: Situation {
                    id: row.get("id").and_then(Value::as_str).map(str::to_string),
                    experience: bddx_real_experience(row, &format!("queries[{i}]"), &schema)?,
                },
                labels: bddx::labels(row),
            })
        })
        .collect::<Result<Vec<_>, CliError>>()?;
    let mllm = safeauto_drive::build_mllm(&safeauto_drive::MllmChoice::default())
        .map_err(|e| CliError::Other(e.to_string()))?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Other(format!("tokio runtime: {e}")))?;
    let mut human = format!(
        "== driving pipeline on the excerpt ({} dev queries, k=2, retrieval policy + MLN)\n",
        rows.len()
    );
    let mut runs = Vec::new();
    for rules in [
        safeauto_drive::RuleSet::Paper,
        safeauto_drive::RuleSet::Improved,
    ] {
        let options = safeauto_drive::DriveOptions {
            rules,
            ..Default::default()
        };
        let bar = Progress::new(rows.len() as u64, "drive");
        let r = rt.block_on(safeauto_drive::eval_drive(
            &retriever,
            coll,
            &rows,
            mllm.as_ref(),
            &options,
            &mut |i| bar.set(i as u64),
        ))?;
        bar.finish();
        let d = &r.report;
        let rmse = |m: &safeauto_pipeline::eval::SignalMetrics| {
            m.rmse.map_or("n/a".to_string(), |x| format!("{x:.3}"))
        };
        human += &format!(
            "  rules {:<8}  action accuracy {:.3} -> {:.3} after MLN   violations {:.3} -> {:.3}   re-prompted {:.3}   RMSE speed {} course {} (kinematic baseline: {} / {})\n",
            rules.name(),
            d.action_accuracy_before,
            d.action_accuracy_after,
            d.violation_rate_before,
            d.violation_rate_after,
            d.reprompt_rate,
            rmse(&d.speed),
            rmse(&d.course),
            rmse(&r.kinematic.speed),
            rmse(&r.kinematic.course),
        );
        runs.push(json!({"rules": rules.name(), "report": r}));
    }
    Ok(Section {
        report: json!(runs),
        human,
    })
}
