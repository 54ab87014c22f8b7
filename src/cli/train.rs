//! `train`, `use-embedder` and `eval retrieval`.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use clap::Args;
use serde_json::{json, Value};

use safeauto_collection::eval::{self, RetrievalEval};
use safeauto_collection::{TextSource, TrainRequest};

use super::{emit, CliError, DataDir, JsonFlag, Progress};
use crate::data::bddx::bddx_real_experience;

#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// Starting settings: `contrastive` (default), the best measured variant on bddx-real dev
    /// (kinematic control features, batch 512, target 0.2 text + 0.8 same action set at tau
    /// 0.1, fused tau 0.1, 300 epochs); `paper`, SafeAuto's setup (batch 2048, tau 0.5, fused tau
    /// 1, 100 epochs, text target only). Every flag below overrides its preset's value.
    #[arg(long, default_value = "contrastive", value_parser = safeauto_collection::train::PRESETS)]
    pub preset: String,
    /// Training epochs (overrides the preset).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Batch size (overrides the preset).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Learning rate (overrides the preset).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Text-side temperature of the ranking loss.
    #[arg(long)]
    pub tau: Option<f32>,
    /// Hidden width of the projector (overrides the preset).
    #[arg(long)]
    pub hidden: Option<usize>,
    /// Seed of initialisation and batching.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Text encoder of the training targets: `tfidf`, `minilm` or `provided` (the stored text embeddings).
    #[arg(long, default_value = "tfidf", value_parser = ["tfidf", "minilm", "provided"])]
    pub text_encoder: String,
    /// sentence-transformers folder of all-MiniLM-L6-v2 (else $SAFEAUTO_MINILM_DIR).
    #[arg(long)]
    pub minilm_dir: Option<PathBuf>,
    /// Train without the video modality.
    #[arg(long)]
    pub no_video: bool,
    /// Train without the control modality.
    #[arg(long)]
    pub no_control: bool,
    /// Train without the predicate bits.
    #[arg(long)]
    pub no_predicates: bool,
    /// Feed raw control values as the released SafeAuto code does (default: standardised).
    #[arg(long)]
    pub raw_control: bool,
    /// Add kinematic features derived from the control history (on in `contrastive`).
    #[arg(long)]
    pub kinematic: bool,
    /// Weight of same-action-label similarity in the training target (paper 0, contrastive
    /// 0.8; labels never reach queries).
    #[arg(long)]
    pub label_weight: Option<f32>,
    /// Fused-side temperature (paper 1, contrastive 0.1).
    #[arg(long)]
    pub fused_tau: Option<f32>,
    /// Train and save without making the model current.
    #[arg(long)]
    pub no_activate: bool,
}

impl TrainArgs {
    /// The preset's request with the given flags over it.
    pub fn request(&self) -> Result<TrainRequest, CliError> {
        let p = TrainRequest::preset(&self.preset)
            .ok_or_else(|| CliError::Input(format!("--preset {:?}: unknown", self.preset)))?;
        Ok(TrainRequest {
            epochs: self.epochs.unwrap_or(p.epochs),
            batch: self.batch.unwrap_or(p.batch),
            lr: self.lr.unwrap_or(p.lr),
            tau: self.tau.unwrap_or(p.tau),
            hidden: self.hidden.unwrap_or(p.hidden),
            seed: self.seed.unwrap_or(p.seed),
            text_encoder: match self.text_encoder.as_str() {
                "minilm" => TextSource::Minilm,
                "provided" => TextSource::Provided,
                _ => TextSource::Tfidf,
            },
            minilm_dir: self.minilm_dir.clone(),
            no_video: self.no_video || p.no_video,
            no_control: self.no_control || p.no_control,
            no_predicates: self.no_predicates || p.no_predicates,
            raw_control: self.raw_control || p.raw_control,
            kinematic: self.kinematic || p.kinematic,
            label_weight: self.label_weight.unwrap_or(p.label_weight),
            fused_tau: self.fused_tau.unwrap_or(p.fused_tau),
            activate: !self.no_activate,
        })
    }
}

pub fn train(
    data: &DataDir,
    collection: &str,
    args: &TrainArgs,
    json: &JsonFlag,
) -> Result<(), CliError> {
    let svc = crate::data::open(&data.data)?;
    let req = args.request()?;
    let bar = Progress::new(req.epochs as u64, "train");
    let cancel = AtomicBool::new(false);
    let out = svc.backend(collection)?.train(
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

pub fn use_embedder(
    data: &DataDir,
    collection: &str,
    model: &str,
    json: bool,
) -> Result<(), CliError> {
    let svc = crate::data::open(&data.data)?;
    let name = svc.backend(collection)?.use_embedder(model)?;
    let report = serde_json::json!({"collection": collection, "embedder": name});
    super::emit(json, &report, || {
        format!("queries of {collection:?} now use {name}")
    });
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
    /// Neighbours retrieved per query.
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
    /// Seed of initialisation and batching.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub json: JsonFlag,
}

pub fn eval_retrieval(a: RetrievalArgs) -> Result<(), CliError> {
    let svc = crate::data::open(&a.data.data)?;
    let coll = svc.collection(&a.collection)?;
    let text = std::fs::read_to_string(&a.queries).map_err(|e| CliError::io(&a.queries, e))?;
    let mut queries = Vec::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v: Value = serde_json::from_str(line)
            .map_err(|e| CliError::Input(format!("{}:{}: {e}", a.queries.display(), i + 1)))?;
        queries.push(bddx_real_experience(
            &v,
            &format!("line {}", i + 1),
            coll.schema(),
        )?);
    }
    let cfg = RetrievalEval {
        k: a.k,
        variants: a.variants.clone(),
        exclude_same_video: a.exclude_same_video,
        text_encoder: match a.text_encoder.as_str() {
            "minilm" => TextSource::Minilm,
            _ => TextSource::Tfidf,
        },
        minilm_dir: a.minilm_dir.clone(),
        seed: a.seed,
    };
    let bar = Progress::new(a.variants.len() as u64, "variants");
    let r = eval::evaluate(&coll, &queries, &cfg, &mut |done, _| bar.set(done as u64))
        .map_err(|e| CliError::Other(safeauto_collection::generation::chain(&e)))?;
    bar.finish();
    emit(a.json.json, &json!(r), || {
        let mut s = format!(
            "retrieval quality: {} queries against {} experiences, k = {} (text similarity: {})\n{:<14} {:>6} {:>7} {:>7} {:>7} {:>7}\n",
            r.queries,
            r.database,
            r.k,
            r.text_encoder,
            "variant",
            "act@1",
            "sim@1",
            "gain@1",
            format!("sim@{}", r.k),
            format!("gain@{}", r.k)
        );
        for v in &r.variants {
            let at = |k: usize| v.report.at.get(k.saturating_sub(1));
            s.push_str(&format!(
                "{:<14} {:>6.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3}\n",
                v.variant,
                v.report.act_at_1,
                at(1).map_or(f64::NAN, |x| x.sim),
                at(1).map_or(f64::NAN, |x| x.gain),
                at(r.k).map_or(f64::NAN, |x| x.sim),
                at(r.k).map_or(f64::NAN, |x| x.gain),
            ));
        }
        let (c, o) = (&r.references.classifier, &r.references.label_oracle);
        s.push_str(&format!(
            "references (they read the hidden labels: yardsticks, not methods)\n  label-set classifier on the same inputs: act@1 {:.3} (majority {:.3})\n  top-1 with the query's true label set: gain@1 {:.3} (random such row), {:.3} (nearest by the baseline)",
            c.query_accuracy,
            c.majority_accuracy,
            o.gain_same_set_random,
            o.gain_same_set_nearest,
        ));
        s
    });
    Ok(())
}
