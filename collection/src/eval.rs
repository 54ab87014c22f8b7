//! Retrieval evaluation (`eval retrieval`): how well the baseline and projector variants trained
//! on a collection retrieve for held-out queries (act@1, sim@k, gain@k), next to yardsticks that
//! read the hidden labels.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use serde::Serialize;

use safeauto_embed::ceiling::{self, ClassifierReport};
use safeauto_embed::{EvalSet, LabelOracle, QualityReport, TrainTargets};
use safeauto_storage::{Experience, FieldError, Schema};

use crate::collection::Collection;
use crate::conventions::{parse_payload, PayloadConventions};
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
    #[error("training variant {variant}")]
    Train {
        variant: String,
        #[source]
        source: safeauto_embed::EmbedError,
    },
    #[error("the label-set classifier failed")]
    Classifier(#[source] safeauto_embed::EmbedError),
}

#[derive(Debug, Clone, Serialize)]
pub struct VariantReport {
    pub variant: String,
    pub note: &'static str,
    pub seconds: f64,
    pub report: QualityReport,
}

#[derive(Debug, Clone, Serialize)]
pub struct References {
    pub note: &'static str,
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

/// The compared embedders; the projector ones train on the collection itself.
fn variant_request(name: &str, seed: u64) -> Option<(TrainRequest, &'static str)> {
    let base = TrainRequest {
        seed,
        activate: false,
        ..TrainRequest::default()
    };
    Some(match name {
        "paper" => (base, "the paper's projector (RAG w/ EP): standardised control, 100 epochs, batch 2048"),
        "paper-raw" => (TrainRequest { raw_control: true, ..base }, "as released: raw control values"),
        "no-predicates" => (TrainRequest { no_predicates: true, ..base }, "RAG w/o EP: no predicate projector"),
        "control-only" => (TrainRequest { no_predicates: true, no_video: true, ..base }, "control signals only"),
        "contrastive" => (
            TrainRequest { kinematic: true, batch: 512, label_weight: 0.8, tau: 0.1, fused_tau: 0.1, epochs: 300, ..base },
            "beyond the paper: kinematic features, batch 512, label-shaped targets (0.8, training only), tau 0.1, fused tau 0.1, 300 epochs",
        ),
        _ => return None,
    })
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
    let exclude = |qi: usize, di: usize| {
        a.exclude_same_video && q.videos[qi].is_some() && q.videos[qi] == db.videos[di]
    };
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
    let mut rows = Vec::new();
    for (vi, name) in a.variants.iter().enumerate() {
        let t0 = std::time::Instant::now();
        let (db_e, q_e, dim, note) = if name == "baseline" {
            (
                base.0.clone(),
                base.1.clone(),
                base.2,
                "z-scored modalities + predicates, weighted concatenation (no training)",
            )
        } else {
            let (req, note) = variant_request(name, a.seed).ok_or_else(|| {
                FieldError::new(
                    "invalid_value",
                    "variants",
                    format!("unknown variant {name:?} (baseline, paper, paper-raw, no-predicates, control-only, contrastive)"),
                )
            })?;
            let (pcfg, tcfg) = req.configs(&schema);
            let train_in = to_inputs(
                &as_embed(&db_in),
                video_at,
                control_at,
                pcfg.video_dim,
                pcfg.control_dim,
                pcfg.predicate_dim,
            );
            let targets = TrainTargets {
                predicate_rows: None,
                text: &db_t,
                text_encoder: encoder.name(),
                labels: (req.label_weight > 0.0).then_some(db.labels.as_slice()),
            };
            let (model, _) = safeauto_embed::train(
                &train_in,
                &targets,
                &pcfg,
                &tcfg,
                &mut |_| {},
                &AtomicBool::new(false),
            )
            .map_err(|source| EvalError::Train {
                variant: name.clone(),
                source,
            })?;
            let q_inputs = to_inputs(
                &as_embed(&q_in),
                video_at,
                control_at,
                pcfg.video_dim,
                pcfg.control_dim,
                pcfg.predicate_dim,
            );
            let de = model.embed(&train_in).map_err(EvalError::Embed)?;
            let qe = model.embed(&q_inputs).map_err(EvalError::Embed)?;
            (de, qe, model.dim(), note)
        };
        let report: QualityReport = safeauto_embed::evaluate(
            &EvalSet {
                emb: &q_e,
                text: &q_t,
                labels: &q.labels,
            },
            &EvalSet {
                emb: &db_e,
                text: &db_t,
                labels: &db.labels,
            },
            dim,
            a.k,
            &exclude,
        )
        .map_err(EvalError::Embed)?;
        rows.push(VariantReport {
            variant: name.clone(),
            note,
            seconds: t0.elapsed().as_secs_f64(),
            report,
        });
        progress(vi + 1, a.variants.len());
    }
    let refs = {
        let oracle = safeauto_embed::label_oracle(
            &EvalSet {
                emb: &base.1,
                text: &q_t,
                labels: &q.labels,
            },
            &EvalSet {
                emb: &base.0,
                text: &db_t,
                labels: &db.labels,
            },
            base.2,
            &exclude,
        )
        .map_err(EvalError::Embed)?;
        let (pcfg, _) = TrainRequest::default().configs(&schema);
        let inputs = |side: &[RowIn]| {
            to_inputs(
                &as_embed(side),
                video_at,
                control_at,
                pcfg.video_dim,
                pcfg.control_dim,
                pcfg.predicate_dim,
            )
        };
        let (db_x, q_x) = (inputs(&db_in), inputs(&q_in));
        let stats = ceiling::classifier_stats(&pcfg, &db_x);
        let xt = ceiling::classifier_features(&pcfg, &stats, &db_x);
        let clf = ceiling::label_classifier(
            &xt,
            &db.labels,
            &ceiling::classifier_features(&pcfg, &stats, &q_x),
            &q.labels,
            xt.len() / db_x.n.max(1),
            &ceiling::ClassifierConfig {
                seed: a.seed,
                ..Default::default()
            },
        )
        .map_err(EvalError::Classifier)?;
        References {
            note: "these read the hidden labels: yardsticks for what retrieval on these inputs could reach, not methods",
            classifier: clf,
            label_oracle: oracle,
        }
    };
    Ok(RetrievalReport {
        collection: coll.name().to_string(),
        queries: q.exps.len(),
        database: db.exps.len(),
        k: a.k,
        text_encoder: encoder_note,
        exclude_same_video: a.exclude_same_video,
        variants: rows,
        references: refs,
    })
}
