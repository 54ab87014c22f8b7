//! `train`, `use-embedder` and `eval retrieval`.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use clap::Args;
use safeauto_embed::{ceiling, EvalSet, QualityReport, TrainTargets};
use serde_json::{json, Value};

use super::{emit, CliError, DataDir, JsonFlag, Progress};
use crate::embedder::{Baseline, EmbedInput, Embedder};
use crate::experience::{parse_experience, Experience};
use crate::import::bddx_real_row;
use crate::projector::{row_labels, row_text, text_encoder, to_inputs, TextSource, TrainRequest};
use crate::service::Service;

#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    #[arg(long, default_value_t = 100)]
    pub epochs: usize,
    #[arg(long, default_value_t = 2048)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Text-side temperature of the ranking loss.
    #[arg(long, default_value_t = 0.5)]
    pub tau: f32,
    #[arg(long, default_value_t = 128)]
    pub hidden: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value = "tfidf", value_parser = ["tfidf", "minilm", "provided"])]
    pub text_encoder: String,
    /// sentence-transformers folder of all-MiniLM-L6-v2 (else $SAFEAUTO_MINILM_DIR).
    #[arg(long)]
    pub minilm_dir: Option<PathBuf>,
    #[arg(long)]
    pub no_video: bool,
    #[arg(long)]
    pub no_control: bool,
    #[arg(long)]
    pub no_predicates: bool,
    /// Feed raw control values as the released SafeAuto code does (default: standardised).
    #[arg(long)]
    pub raw_control: bool,
    /// Add kinematic features derived from the control history.
    #[arg(long)]
    pub kinematic: bool,
    /// Weight of same-action-label similarity in the training target (0 = the paper; labels
    /// never reach queries).
    #[arg(long, default_value_t = 0.0)]
    pub label_weight: f32,
    /// Fused-side temperature (1 = the paper).
    #[arg(long, default_value_t = 1.0)]
    pub fused_tau: f32,
    /// Train and save without making the model current.
    #[arg(long)]
    pub no_activate: bool,
}

impl TrainArgs {
    pub fn request(&self) -> TrainRequest {
        TrainRequest {
            epochs: self.epochs,
            batch: self.batch,
            lr: self.lr,
            tau: self.tau,
            hidden: self.hidden,
            seed: self.seed,
            text_encoder: match self.text_encoder.as_str() {
                "minilm" => TextSource::Minilm,
                "provided" => TextSource::Provided,
                _ => TextSource::Tfidf,
            },
            minilm_dir: self.minilm_dir.clone(),
            no_video: self.no_video,
            no_control: self.no_control,
            no_predicates: self.no_predicates,
            raw_control: self.raw_control,
            kinematic: self.kinematic,
            label_weight: self.label_weight,
            fused_tau: self.fused_tau,
            activate: !self.no_activate,
        }
    }
}

pub fn train(
    data: &DataDir,
    collection: &str,
    args: &TrainArgs,
    json: &JsonFlag,
) -> Result<(), CliError> {
    let svc = Service::open(&data.data)?;
    let req = args.request();
    let bar = Progress::new(req.epochs as u64, "train");
    let cancel = AtomicBool::new(false);
    let out = svc.train(
        collection,
        &req,
        &mut |p| {
            bar.set(p.epoch as u64);
            bar.message(format!("loss {:.4} {:.0}/s", p.loss, p.examples_per_s));
        },
        &cancel,
    )?;
    bar.finish();
    emit(json.json, &json!(out), || {
        format!(
            "trained model {} on {} experiences ({} text targets): {} epochs, {} steps, loss {:.5} -> {:.5}, {:.1} s ({:.0} examples/s){}",
            out.model,
            out.rows,
            out.text_encoder,
            out.summary.epochs,
            out.summary.steps,
            out.summary.loss_per_epoch.first().copied().unwrap_or(f32::NAN),
            out.summary.final_loss,
            out.summary.seconds,
            out.summary.examples_per_s,
            if out.activated { "; now the collection's embedder (rebuild the index to use it there)" } else { "" }
        )
    });
    Ok(())
}

pub fn use_embedder(data: &DataDir, collection: &str, model: &str) -> Result<(), CliError> {
    let svc = Service::open(&data.data)?;
    let name = svc.use_embedder(collection, model)?;
    println!("queries of {collection:?} now use {name}");
    Ok(())
}

#[derive(Args, Debug)]
pub struct RetrievalArgs {
    #[command(flatten)]
    pub data: DataDir,
    /// The database (e.g. bddx-real train imported with `import bddx-real`).
    #[arg(long)]
    pub collection: String,
    /// Query experiences in the bddx-real JSONL format (not in the collection).
    #[arg(long)]
    pub queries: PathBuf,
    #[arg(long, default_value_t = 2)]
    pub k: usize,
    /// Variants to compare (see --help text of each in the report).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "baseline,paper,paper-raw,no-predicates,contrastive"
    )]
    pub variants: Vec<String>,
    /// Never retrieve a clip of the query's own video.
    #[arg(long)]
    pub exclude_same_video: bool,
    /// Text encoder for sim@k and gain@k, and for the projector variants' training targets.
    #[arg(long, default_value = "tfidf", value_parser = ["tfidf", "minilm"])]
    pub text_encoder: String,
    /// sentence-transformers folder of all-MiniLM-L6-v2 (else $SAFEAUTO_MINILM_DIR).
    #[arg(long)]
    pub minilm_dir: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub json: JsonFlag,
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

fn side_inputs<'a>(
    schema: &crate::schema::Schema,
    exps: &'a [Experience],
) -> Vec<Vec<Option<&'a [f32]>>> {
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

pub fn eval_retrieval(a: RetrievalArgs) -> Result<(), CliError> {
    let svc = Service::open(&a.data.data)?;
    let engine = svc.engine(&a.collection)?;
    let schema = engine.coll.schema.clone();
    let db = {
        let s = engine.coll.read();
        let rows: Vec<_> = s.live().map(|(_, r)| r).collect();
        Side {
            texts: rows
                .iter()
                .map(|r| row_text(r).unwrap_or_default())
                .collect(),
            labels: rows.iter().map(|r| row_labels(r.payload())).collect(),
            videos: rows
                .iter()
                .map(|r| {
                    serde_json::from_str::<Value>(r.payload())
                        .ok()
                        .and_then(|p| p["video_id"].as_str().map(str::to_string))
                })
                .collect(),
            exps: rows.iter().map(|r| r.to_experience()).collect(),
        }
    };
    let text = std::fs::read_to_string(&a.queries).map_err(|e| CliError::io(&a.queries, e))?;
    let mut q = Side {
        exps: vec![],
        texts: vec![],
        labels: vec![],
        videos: vec![],
    };
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v: Value = serde_json::from_str(line)
            .map_err(|e| CliError::Input(format!("{}:{}: {e}", a.queries.display(), i + 1)))?;
        let e = parse_experience(
            &bddx_real_row(&v, i + 1)?,
            &format!("line {}", i + 1),
            &schema,
        )?;
        q.texts.push(e.text.clone().unwrap_or_default());
        q.labels.push(row_labels(&e.payload));
        q.videos.push(v["video_id"].as_str().map(str::to_string));
        q.exps.push(e);
    }
    let db_texts: Vec<&str> = db.texts.iter().map(String::as_str).collect();
    let q_texts: Vec<&str> = q.texts.iter().map(String::as_str).collect();
    let (src, encoder_note) = match a.text_encoder.as_str() {
        "minilm" => (TextSource::Minilm, "minilm (all-MiniLM-L6-v2)"),
        _ => (TextSource::Tfidf, "tfidf (fitted on the database texts)"),
    };
    let encoder = text_encoder(src, a.minilm_dir.as_deref(), &db_texts)?;
    let (db_t, q_t) = (
        encoder
            .encode(&db_texts)
            .map_err(|e| CliError::Other(e.to_string()))?,
        encoder
            .encode(&q_texts)
            .map_err(|e| CliError::Other(e.to_string()))?,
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
        b.embed_into(&as_embed(&db_in), &mut de)
            .map_err(|e| CliError::Other(e.to_string()))?;
        b.embed_into(&as_embed(&q_in), &mut qe)
            .map_err(|e| CliError::Other(e.to_string()))?;
        (de, qe, b.dim())
    };
    let mut rows = Vec::new();
    let bar = Progress::new(a.variants.len() as u64, "variants");
    for name in &a.variants {
        let t0 = std::time::Instant::now();
        let (db_e, q_e, dim, note) = if name == "baseline" {
            (
                base.0.clone(),
                base.1.clone(),
                base.2,
                "z-scored modalities + predicates, weighted concatenation (no training)",
            )
        } else {
            let (req, note) = variant_request(name, a.seed)
                .ok_or_else(|| CliError::Input(format!("unknown variant {name:?} (baseline, paper, paper-raw, no-predicates, control-only, contrastive)")))?;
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
            .map_err(|e| CliError::Other(format!("variant {name}: {e}")))?;
            let q_inputs = to_inputs(
                &as_embed(&q_in),
                video_at,
                control_at,
                pcfg.video_dim,
                pcfg.control_dim,
                pcfg.predicate_dim,
            );
            let de = model
                .embed(&train_in)
                .map_err(|e| CliError::Other(e.to_string()))?;
            let qe = model
                .embed(&q_inputs)
                .map_err(|e| CliError::Other(e.to_string()))?;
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
        .map_err(|e| CliError::Other(e.to_string()))?;
        rows.push(json!({"variant": name, "note": note, "seconds": t0.elapsed().as_secs_f64(), "report": report}));
        bar.inc(1);
    }
    bar.finish();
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
        .map_err(|e| CliError::Other(e.to_string()))?;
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
        .map_err(|e| CliError::Other(format!("label-set classifier: {e}")))?;
        json!({
            "note": "these read the hidden labels: yardsticks for what retrieval on these inputs could reach, not methods",
            "classifier": clf,
            "label_oracle": oracle,
        })
    };
    let out = json!({
        "collection": a.collection,
        "queries": q.exps.len(),
        "database": db.exps.len(),
        "k": a.k,
        "text_encoder": encoder_note,
        "exclude_same_video": a.exclude_same_video,
        "variants": rows,
        "references": refs,
    });
    emit(a.json.json, &out, || {
        let mut s = format!(
            "retrieval quality: {} queries against {} experiences, k = {} (text similarity: {encoder_note})\n{:<14} {:>6} {:>7} {:>7} {:>7} {:>7}\n",
            q.exps.len(),
            db.exps.len(),
            a.k,
            "variant",
            "act@1",
            "sim@1",
            "gain@1",
            format!("sim@{}", a.k),
            format!("gain@{}", a.k)
        );
        for r in &rows {
            let rep = &r["report"];
            let at = |k: usize, f: &str| {
                rep["at"]
                    .as_array()
                    .and_then(|v| v.get(k - 1))
                    .and_then(|x| x[f].as_f64())
                    .unwrap_or(f64::NAN)
            };
            s.push_str(&format!(
                "{:<14} {:>6.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3}\n",
                r["variant"].as_str().unwrap_or(""),
                rep["act_at_1"].as_f64().unwrap_or(f64::NAN),
                at(1, "sim"),
                at(1, "gain"),
                at(a.k, "sim"),
                at(a.k, "gain"),
            ));
        }
        let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
        let (c, o) = (&refs["classifier"], &refs["label_oracle"]);
        s.push_str(&format!(
            "references (they read the hidden labels: yardsticks, not methods)\n  label-set classifier on the same inputs: act@1 {:.3} (majority {:.3})\n  top-1 with the query's true label set: gain@1 {:.3} (random such row), {:.3} (nearest by the baseline)",
            f(&c["query_accuracy"]),
            f(&c["majority_accuracy"]),
            f(&o["gain_same_set_random"]),
            f(&o["gain_same_set_nearest"]),
        ));
        s
    });
    Ok(())
}
