//! Retrieval evaluation (`eval retrieval`): how well the baseline and projector variants trained
//! on a collection retrieve for held-out queries (act@1, sim@k, gain@k), next to yardsticks that
//! read the hidden labels.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use serde::Serialize;

use safeauto_embed::ceiling::{ClassifierConfig, ClassifierReport};
use safeauto_embed::retrieval::{
    self, Embeddings, Method, RetrievalRequest, Side as EvalSide, Variant, Yardsticks,
};
use safeauto_embed::{LabelOracle, QualityReport};
use safeauto_storage::{Experience, FieldError, Schema};

use crate::conventions::{parse_payload, PayloadConventions};
use crate::embedded::Collection;
use crate::embedder::{to_inputs, Baseline, EmbedError, EmbedInput, Embedder};
use crate::train::{row_labels, row_text, text_encoder, TextSource, TrainRequest};

/// What to compare.
#[derive(Debug, Clone)]
pub struct RetrievalEval {
    pub k: usize,
    /// `baseline`, `paper`, `paper-raw`, `no-predicates`, `control-only`, `contrastive`.
    pub variants: Vec<String>,
    /// Never retrieve a clip of the query's own video.
    pub exclude_same_video: bool,
    /// Text similarity for sim@k and gain@k, and the projector variants' training targets.
    pub text_encoder: TextSource,
    pub minilm_dir: Option<PathBuf>,
    pub seed: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error("embedding failed")]
    Baseline(#[from] EmbedError),
    #[error("embedding or scoring failed")]
    Embed(#[source] safeauto_embed::EmbedError),
    #[error("the evaluation produced no yardsticks")]
    NoYardsticks,
}

#[derive(Debug, Clone, Serialize)]
pub struct VariantReport {
    pub variant: String,
    pub note: String,
    pub seconds: f64,
    pub report: QualityReport,
}

#[derive(Debug, Clone, Serialize)]
pub struct References {
    pub note: String,
    pub classifier: ClassifierReport,
    pub label_oracle: LabelOracle,
}

#[derive(Debug, Clone, Serialize)]
pub struct RetrievalReport {
    pub collection: String,
    pub queries: usize,
    pub database: usize,
    pub k: usize,
    pub text_encoder: &'static str,
    pub exclude_same_video: bool,
    pub variants: Vec<VariantReport>,
    pub references: References,
}

fn source_video(conv: &dyn PayloadConventions, payload: &str) -> Option<String> {
    let p = parse_payload(payload);
    conv.source_video(&p)
        .and_then(|(_, v)| v.as_str().map(str::to_string))
}

struct Side {
    exps: Vec<Experience>,
    texts: Vec<String>,
    labels: Vec<BTreeSet<String>>,
    videos: Vec<Option<String>>,
}

fn side_inputs<'a>(schema: &Schema, exps: &'a [Experience]) -> Vec<Vec<Option<&'a [f32]>>> {
    exps.iter()
        .map(|e| {
            schema
                .modality_names()
                .map(|m| e.vectors.get(m).map(Vec::as_slice))
                .collect()
        })
        .collect()
}

type RowIn<'a> = (Vec<Option<&'a [f32]>>, Vec<u64>);

fn with_predicates<'a>(vecs: &[Vec<Option<&'a [f32]>>], exps: &[Experience]) -> Vec<RowIn<'a>> {
    vecs.iter()
        .cloned()
        .zip(exps.iter().map(|e| e.predicates.clone()))
        .collect()
}

fn as_embed<'a>(v: &'a [RowIn<'a>]) -> Vec<EmbedInput<'a>> {
    v.iter()
        .map(|(x, p)| EmbedInput {
            vectors: x,
            predicates: Some(p),
        })
        .collect()
}

/// Evaluate retrieval on `coll` (the database) for `queries` (not in it); `progress(done,
/// total)` after each variant.
pub fn evaluate(
    coll: &Collection,
    queries: &[Experience],
    a: &RetrievalEval,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<RetrievalReport, EvalError> {
    let schema = coll.schema().clone();
    let conv = coll.conventions();
    let db = {
        let s = coll.store().read();
        let rows: Vec<_> = s.live().map(|(_, r)| r).collect();
        Side {
            texts: rows
                .iter()
                .map(|r| row_text(conv, r).unwrap_or_default())
                .collect(),
            labels: rows.iter().map(|r| row_labels(conv, r.payload())).collect(),
            videos: rows
                .iter()
                .map(|r| source_video(conv, r.payload()))
                .collect(),
            exps: rows.iter().map(|r| r.to_experience()).collect(),
        }
    };
    let q = Side {
        texts: queries
            .iter()
            .map(|e| e.text.clone().unwrap_or_default())
            .collect(),
        labels: queries
            .iter()
            .map(|e| row_labels(conv, &e.payload))
            .collect(),
        videos: queries
            .iter()
            .map(|e| source_video(conv, &e.payload))
            .collect(),
        exps: queries.to_vec(),
    };
    let db_texts: Vec<&str> = db.texts.iter().map(String::as_str).collect();
    let q_texts: Vec<&str> = q.texts.iter().map(String::as_str).collect();
    let encoder_note = match a.text_encoder {
        TextSource::Minilm => "minilm (all-MiniLM-L6-v2)",
        _ => "tfidf (fitted on the database texts)",
    };
    let encoder = text_encoder(a.text_encoder, a.minilm_dir.as_deref(), &db_texts)?;
    let (db_t, q_t) = (
        encoder.encode(&db_texts).map_err(EvalError::Embed)?,
        encoder.encode(&q_texts).map_err(EvalError::Embed)?,
    );
    let db_vecs = side_inputs(&schema, &db.exps);
    let q_vecs = side_inputs(&schema, &q.exps);
    let db_in = with_predicates(&db_vecs, &db.exps);
    let q_in = with_predicates(&q_vecs, &q.exps);
    let video_at = schema.modality_names().position(|n| n == "video");
    let control_at = schema.modality_names().position(|n| n == "control");
    // The baseline is a variant and the yardsticks' nearest-row reference: embed once.
    let base = {
        let b = Baseline::fit(&schema, &as_embed(&db_in));
        let (mut de, mut qe) = (Vec::new(), Vec::new());
        b.embed_into(&as_embed(&db_in), &mut de)?;
        b.embed_into(&as_embed(&q_in), &mut qe)?;
        (de, qe, b.dim())
    };
    let (shape, _) = TrainRequest::default().configs(&schema);
    let inputs = |side: &[RowIn]| {
        to_inputs(
            &as_embed(side),
            video_at,
            control_at,
            shape.video_dim,
            shape.control_dim,
            shape.predicate_dim,
        )
    };
    let (db_x, q_x) = (inputs(&db_in), inputs(&q_in));
    let mut variants = Vec::with_capacity(a.variants.len());
    for name in &a.variants {
        variants.push(if name == "baseline" {
            Variant {
                name: name.clone(),
                note: "z-scored modalities + predicates, weighted concatenation (no training)"
                    .into(),
                method: Method::Embeddings(Embeddings {
                    database: &base.0,
                    queries: &base.1,
                    dim: base.2,
                }),
            }
        } else {
            retrieval::preset(name)
                .filter(|p| !p.other_text_targets)
                .ok_or_else(|| {
                    FieldError::new(
                        "invalid_value",
                        "variants",
                        format!(
                            "unknown variant {name:?} (baseline, {})",
                            retrieval::preset_names().join(", ")
                        ),
                    )
                })?
                .variant(&shape)
        });
    }
    let videos = |v: &[Option<String>]| v.to_vec();
    let (db_videos, q_videos) = (videos(&db.videos), videos(&q.videos));
    let req = RetrievalRequest {
        database: EvalSide {
            inputs: &db_x,
            text: &db_t,
            labels: &db.labels,
            videos: Some(&db_videos),
        },
        queries: EvalSide {
            inputs: &q_x,
            text: &q_t,
            labels: &q.labels,
            videos: Some(&q_videos),
        },
        text_encoder: encoder.name(),
        k: a.k,
        exclude_same_video: a.exclude_same_video,
        variants,
        seeds: vec![a.seed],
        predicate_rows: None,
        yardsticks: Some(Yardsticks {
            shape: shape.clone(),
            classifier: ClassifierConfig::default(),
            nearest_by: "baseline".into(),
        }),
    };
    let r = retrieval::run(
        &req,
        &mut |p| progress(p.runs_done, p.runs),
        &AtomicBool::new(false),
    )
    .map_err(EvalError::Embed)?;
    let y = r.yardsticks.ok_or(EvalError::NoYardsticks)?;
    Ok(RetrievalReport {
        collection: coll.name().to_string(),
        queries: r.queries,
        database: r.database,
        k: r.k,
        text_encoder: encoder_note,
        exclude_same_video: r.exclude_same_video,
        variants: r
            .variants
            .into_iter()
            .filter_map(|v| {
                Some(VariantReport {
                    report: v.reports.into_iter().next()?,
                    variant: v.name,
                    note: v.note,
                    seconds: v.seconds,
                })
            })
            .collect(),
        references: References {
            note: y.note,
            classifier: y
                .classifier
                .into_iter()
                .next()
                .ok_or(EvalError::NoYardsticks)?,
            label_oracle: y.label_oracle,
        },
    })
}
