//! Retrieval quality on real BDD-X (issue 5): database = `train.jsonl`, queries = `dev.jsonl`, no
//! video. Prints act@1 / sim@k / gain@k for the z-scored baseline, the paper's projector, its
//! ablations and our improvements; `--json` prints the same as JSON.
//!
//! ```text
//! cargo run --release -p safeauto-embed --example bddx_retrieval -- [--json] [--seeds 3]
//!     [--data DIR] [--minilm DIR | env SAFEAUTO_MINILM_DIR] [--only NAME,NAME]
//! ```
//! Train and dev share no source video, so nothing is excluded (`--exclude-same-video` turns the
//! same-video filter on anyway).

use std::collections::BTreeSet;
use std::error::Error;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};

use safeauto_embed::ceiling::{
    classifier_features, classifier_stats, label_classifier, ClassifierConfig, ClassifierReport,
};
use safeauto_embed::{
    evaluate, label_oracle, train, ControlFeatures, ControlNorm, EvalSet, Inputs, LabelOracle,
    MiniLm, ModalityInput, PredicateRows, ProjectorConfig, QualityReport, TextEncoder, TfIdf,
    TrainConfig, TrainTargets,
};

#[derive(Deserialize)]
struct Control {
    speed: Vec<f32>,
    curvature: Vec<f32>,
    acceleration: Vec<f32>,
    course: Vec<f32>,
}

#[derive(Deserialize)]
struct Row {
    video_id: String,
    control: Control,
    action: String,
    justification: String,
    action_predicates: BTreeSet<String>,
    env_predicates: Vec<String>,
    cs_predicates: Vec<String>,
}

struct Split {
    inputs: Inputs,
    texts: Vec<String>,
    labels: Vec<BTreeSet<String>>,
    videos: Vec<String>,
}

fn load(path: &Path, predicates: &[String]) -> Result<Split, Box<dyn Error>> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let (mut control, mut preds) = (Vec::new(), Vec::new());
    let mut s = Split {
        inputs: Inputs::default(),
        texts: vec![],
        labels: vec![],
        videos: vec![],
    };
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let r: Row =
            serde_json::from_str(line).map_err(|e| format!("{}:{}: {e}", path.display(), i + 1))?;
        let c = &r.control;
        for ch in [&c.speed, &c.curvature, &c.acceleration, &c.course] {
            if ch.len() != 7 {
                return Err(format!(
                    "{}:{}: control channel of length {}",
                    path.display(),
                    i + 1,
                    ch.len()
                )
                .into());
            }
            control.extend_from_slice(ch);
        }
        let on: BTreeSet<&String> = r.env_predicates.iter().chain(&r.cs_predicates).collect();
        preds.extend(predicates.iter().map(|p| on.contains(p) as u8 as f32));
        s.texts
            .push(format!("{} {}", r.action, r.justification.to_lowercase()));
        s.labels.push(r.action_predicates);
        s.videos.push(r.video_id);
    }
    s.inputs = Inputs {
        n: s.texts.len(),
        video: None,
        control: Some(ModalityInput::dense(control)),
        predicates: Some(ModalityInput::dense(preds)),
    };
    Ok(s)
}

type Labels = Vec<BTreeSet<String>>;

/// The variant that feeds ground-truth labels at query time; never run unless named.
const LEAKAGE: &str = "LABEL-LEAKAGE";

/// `train_predicates.csv`: a header of 16 action names then predicate names, one 0/1 row each.
/// Returns the predicate bits in schema order and each row's action set (empty when absent).
fn predicate_rows(
    path: &Path,
    predicates: &[String],
) -> Result<(Vec<f32>, Labels), Box<dyn Error>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok((vec![], vec![]));
    };
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let cols: Vec<usize> = predicates
        .iter()
        .map(|p| {
            header
                .iter()
                .position(|h| h == p)
                .ok_or_else(|| format!("{}: no column {p}", path.display()))
        })
        .collect::<Result<_, _>>()?;
    let (mut bits, mut labels) = (Vec::new(), Vec::new());
    for (i, line) in lines.enumerate() {
        let v: Vec<f32> = line
            .split(',')
            .map(|x| x.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|e| format!("{}:{}: {e}", path.display(), i + 2))?;
        if v.len() != header.len() {
            return Err(format!("{}:{}: {} fields", path.display(), i + 2, v.len()).into());
        }
        bits.extend(cols.iter().map(|&c| v[c]));
        labels.push(
            header[..16]
                .iter()
                .zip(&v)
                .filter(|(_, &x)| x > 0.0)
                .map(|(h, _)| h.to_string())
                .collect(),
        );
    }
    Ok((bits, labels))
}

/// The reference baseline: z-scored control (train statistics) concatenated with the predicate
/// bits, L2-normalised.
fn baseline(train: &Split, split: &Split) -> Vec<f32> {
    let c = &train
        .inputs
        .control
        .as_ref()
        .map(|c| c.values.clone())
        .unwrap_or_default();
    let n = train.inputs.n as f32;
    let mean: Vec<f32> = (0..28)
        .map(|j| c.chunks(28).map(|r| r[j]).sum::<f32>() / n)
        .collect();
    let std: Vec<f32> = (0..28)
        .map(|j| {
            let v = c.chunks(28).map(|r| (r[j] - mean[j]).powi(2)).sum::<f32>() / n;
            if v > 1e-12 {
                v.sqrt()
            } else {
                1.0
            }
        })
        .collect();
    let sc = split
        .inputs
        .control
        .as_ref()
        .map(|c| c.values.as_slice())
        .unwrap_or(&[]);
    let sp = split
        .inputs
        .predicates
        .as_ref()
        .map(|p| p.values.as_slice())
        .unwrap_or(&[]);
    let mut out = Vec::new();
    for (cr, pr) in sc.chunks(28).zip(sp.chunks(20)) {
        let mut v: Vec<f32> = cr
            .iter()
            .enumerate()
            .map(|(j, x)| (x - mean[j]) / std[j])
            .collect();
        v.extend_from_slice(pr);
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        out.extend(v.iter().map(|x| x / norm));
    }
    out
}

#[derive(Serialize)]
struct Result1 {
    variant: String,
    note: String,
    seeds: usize,
    act_at_1: f64,
    act_at_1_sd: f64,
    gain_at_1: f64,
    gain_at_1_sd: f64,
    reports: Vec<QualityReport>,
    train_seconds: f64,
}

struct Variant {
    name: &'static str,
    note: &'static str,
    pcfg: ProjectorConfig,
    tcfg: TrainConfig,
    minilm_targets: bool,
}

fn variants(epochs: usize) -> Vec<Variant> {
    let paper = ProjectorConfig {
        use_video: false,
        ..ProjectorConfig::bddx()
    };
    let t = TrainConfig {
        epochs,
        ..TrainConfig::default()
    };
    let small = TrainConfig {
        batch_size: 128,
        ..t.clone()
    };
    let kin = ProjectorConfig {
        control_features: ControlFeatures::Kinematic,
        ..paper.clone()
    };
    let v = |name, note, pcfg: &ProjectorConfig, tcfg: &TrainConfig, minilm_targets| Variant {
        name,
        note,
        pcfg: pcfg.clone(),
        tcfg: tcfg.clone(),
        minilm_targets,
    };
    let sharp = TrainConfig {
        fused_tau: 0.1,
        ..t.clone()
    };
    let label = TrainConfig {
        label_weight: 0.5,
        ..sharp.clone()
    };
    let mid = TrainConfig {
        batch_size: 512,
        ..label.clone()
    };
    vec![
        v(
            "paper",
            "control + predicates, standardised, batch 2048 (= 1 step/epoch)",
            &paper,
            &t,
            false,
        ),
        v(
            "paper-raw",
            "as paper, raw control (released code)",
            &ProjectorConfig {
                control_norm: ControlNorm::Raw,
                ..paper.clone()
            },
            &t,
            false,
        ),
        v(
            "no-predicates",
            "control only (RAG w/o EP; no video here)",
            &ProjectorConfig {
                use_predicates: false,
                ..paper.clone()
            },
            &t,
            false,
        ),
        v(
            "predicates-only",
            "predicates only",
            &ProjectorConfig {
                use_control: false,
                ..paper.clone()
            },
            &t,
            false,
        ),
        v(
            "small-batch",
            "paper, batch 128 (15 steps/epoch)",
            &paper,
            &small,
            false,
        ),
        v(
            "kinematic",
            "small-batch + kinematic control features",
            &kin,
            &small,
            false,
        ),
        v(
            "label-target",
            "small-batch + target = 0.5 text cos + 0.5 same action set (train only)",
            &paper,
            &TrainConfig {
                label_weight: 0.5,
                ..small.clone()
            },
            false,
        ),
        v(
            "kinematic+label",
            "kinematic + label-target",
            &kin,
            &TrainConfig {
                label_weight: 0.5,
                ..small.clone()
            },
            false,
        ),
        v(
            "sharp",
            "paper + fused-side temperature 0.1",
            &paper,
            &sharp,
            false,
        ),
        v(
            "sharp+label",
            "sharp + label weight 0.5 (full batch)",
            &paper,
            &label,
            false,
        ),
        v(
            "sharp+label+kin",
            "sharp+label + kinematic features",
            &kin,
            &label,
            false,
        ),
        v(
            "sharp+label+kin-b512",
            "sharp+label+kin, batch 512 (3 steps/epoch)",
            &kin,
            &mid,
            false,
        ),
        v(
            "contrastive",
            "kinematic, batch 512, target 0.2 text + 0.8 label at tau 0.1, fused tau 0.1",
            &kin,
            &TrainConfig {
                label_weight: 0.8,
                tau: 0.1,
                ..mid.clone()
            },
            false,
        ),
        v(
            "contrastive+pretrain",
            "contrastive after 10 epochs of predicate-projector pre-training on train_predicates.csv",
            &kin,
            &TrainConfig {
                label_weight: 0.8,
                tau: 0.1,
                pretrain_predicate_epochs: 10,
                ..mid.clone()
            },
            false,
        ),
        v(
            "contrastive-0.5",
            "as contrastive, label weight 0.5",
            &kin,
            &TrainConfig {
                tau: 0.1,
                ..mid.clone()
            },
            false,
        ),
        v(
            "minilm-target",
            "sharp+label+kin with MiniLM text targets (eval still TF-IDF)",
            &kin,
            &label,
            true,
        ),
    ]
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len().max(2) - 1) as f64;
    (m, var.sqrt())
}

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let opt = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let json = args.iter().any(|a| a == "--json");
    let exclude_video = args.iter().any(|a| a == "--exclude-same-video");
    let seeds: usize = opt("--seeds").map(|s| s.parse()).transpose()?.unwrap_or(1);
    let epochs: usize = opt("--epochs")
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(100);
    let only: Option<Vec<String>> = opt("--only").map(|s| s.split(',').map(String::from).collect());
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let data = opt("--data")
        .map(PathBuf::from)
        .unwrap_or(root.join("../shared/data/bddx-real"));
    let minilm_dir = opt("--minilm").or_else(|| std::env::var("SAFEAUTO_MINILM_DIR").ok());
    if !data.join("train.jsonl").is_file() {
        eprintln!("skipping: {} has no train.jsonl", data.display());
        return Ok(());
    }
    let schema: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("schemas/bddx.json"))?)?;
    let predicates: Vec<String> = serde_json::from_value(schema["predicates"].clone())?;
    let tr = load(&data.join("train.jsonl"), &predicates)?;
    let dev = load(&data.join("dev.jsonl"), &predicates)?;
    let tr_texts: Vec<&str> = tr.texts.iter().map(String::as_str).collect();
    let dev_texts: Vec<&str> = dev.texts.iter().map(String::as_str).collect();
    let tfidf = TfIdf::fit(&tr_texts)?;
    let (tr_t, dev_t) = (tfidf.encode(&tr_texts)?, tfidf.encode(&dev_texts)?);
    let minilm_t = match &minilm_dir {
        Some(d) => Some(MiniLm::load(Path::new(d))?.encode(&tr_texts)?),
        None => None,
    };
    let (pre_preds, pre_labels) = predicate_rows(&data.join("train_predicates.csv"), &predicates)?;
    let exclude = |q: usize, d: usize| exclude_video && dev.videos[q] == tr.videos[d];
    let eval = |qe: &[f32], de: &[f32], dim: usize| {
        evaluate(
            &EvalSet {
                emb: qe,
                text: &dev_t,
                labels: &dev.labels,
            },
            &EvalSet {
                emb: de,
                text: &tr_t,
                labels: &tr.labels,
            },
            dim,
            2,
            &exclude,
        )
    };
    let mut results = Vec::new();
    let summarise = |variant: &str, note: &str, reports: Vec<QualityReport>, secs: f64| {
        let (a, asd) = mean_sd(&reports.iter().map(|r| r.act_at_1).collect::<Vec<_>>());
        let (g, gsd) = mean_sd(&reports.iter().map(|r| r.at[0].gain).collect::<Vec<_>>());
        Result1 {
            variant: variant.into(),
            note: note.into(),
            seeds: reports.len(),
            act_at_1: a,
            act_at_1_sd: asd,
            gain_at_1: g,
            gain_at_1_sd: gsd,
            reports,
            train_seconds: secs,
        }
    };
    // Query and database baselines: a variant here and the yardsticks' nearest-row reference.
    let base = (baseline(&tr, &dev), baseline(&tr, &tr));
    results.push(summarise(
        "baseline",
        "z-scored control + predicate bits, no training",
        vec![eval(&base.0, &base.1, 48)?],
        0.0,
    ));
    for v in variants(epochs) {
        if only
            .as_ref()
            .is_some_and(|o| !o.iter().any(|x| x == v.name))
        {
            continue;
        }
        let text = match (v.minilm_targets, &minilm_t) {
            (false, _) => &tr_t,
            (true, Some(m)) => m,
            (true, None) => {
                eprintln!("{}: skipped (no --minilm / SAFEAUTO_MINILM_DIR)", v.name);
                continue;
            }
        };
        let mut reports = Vec::new();
        let mut secs = 0.0;
        for seed in 0..seeds as u64 {
            let tcfg = TrainConfig {
                seed,
                ..v.tcfg.clone()
            };
            let targets = TrainTargets {
                text,
                text_encoder: if v.minilm_targets { "minilm" } else { "tfidf" },
                labels: Some(&tr.labels),
                predicate_rows: Some(PredicateRows {
                    predicates: &pre_preds,
                    labels: &pre_labels,
                }),
            };
            let (p, s) = train(
                &tr.inputs,
                &targets,
                &v.pcfg,
                &tcfg,
                &mut |_| {},
                &AtomicBool::new(false),
            )?;
            secs += s.seconds;
            reports.push(eval(
                &p.embed(&dev.inputs)?,
                &p.embed(&tr.inputs)?,
                p.dim(),
            )?);
        }
        results.push(summarise(v.name, v.note, reports, secs / seeds as f64));
    }
    // The released SafeAuto retrieval fed the query's ground-truth action bits with its
    // predicates. Run only when asked for by name, and named for what it is.
    if only
        .as_ref()
        .is_some_and(|o| o.iter().any(|x| x == LEAKAGE))
    {
        let actions: Vec<String> = serde_json::from_value(schema["actions"].clone())?;
        let leak = |s: &Split| {
            let p = s
                .inputs
                .predicates
                .as_ref()
                .map(|p| p.values.as_slice())
                .unwrap_or(&[]);
            let mut out = Vec::new();
            for (row, l) in p.chunks(predicates.len()).zip(&s.labels) {
                out.extend_from_slice(row);
                out.extend(actions.iter().map(|a| l.contains(a) as u8 as f32));
            }
            Inputs {
                predicates: Some(ModalityInput::dense(out)),
                ..s.inputs.clone()
            }
        };
        let (ltr, ldev) = (leak(&tr), leak(&dev));
        let pcfg = ProjectorConfig {
            use_video: false,
            predicate_dim: predicates.len() + actions.len(),
            ..ProjectorConfig::bddx()
        };
        let mut reports = Vec::new();
        let mut secs = 0.0;
        for seed in 0..seeds as u64 {
            let tcfg = TrainConfig {
                seed,
                epochs,
                ..TrainConfig::default()
            };
            let targets = TrainTargets {
                text: &tr_t,
                text_encoder: "tfidf",
                labels: None,
                predicate_rows: None,
            };
            let (p, s) = train(
                &ltr,
                &targets,
                &pcfg,
                &tcfg,
                &mut |_| {},
                &AtomicBool::new(false),
            )?;
            secs += s.seconds;
            reports.push(eval(&p.embed(&ldev)?, &p.embed(&ltr)?, p.dim())?);
        }
        results.push(summarise(
            LEAKAGE,
            "LABEL LEAKAGE, not a method: the paper's projector with the query's ground-truth action bits appended to its predicates (as the released code)",
            reports,
            secs / seeds as f64,
        ));
    }
    let refs = references(&tr, &dev, &dev_t, &tr_t, &base, seeds, &exclude)?;
    if json {
        let out = serde_json::json!({ "variants": results, "references": refs });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!("bddx-real: db = train ({}), queries = dev ({}), exclude same video: {exclude_video}, TF-IDF eval texts", tr.inputs.n, dev.inputs.n);
    println!(
        "{:<20} {:>13} {:>7} {:>13} {:>7} {:>7} {:>6}  note",
        "variant", "act@1", "sim@1", "gain@1", "sim@2", "gain@2", "sec"
    );
    for r in &results {
        let m = |f: &dyn Fn(&QualityReport) -> f64| {
            r.reports.iter().map(f).sum::<f64>() / r.reports.len() as f64
        };
        println!(
            "{:<20} {:.3} ±{:.3} {:>7.3} {:.3} ±{:.3} {:>7.3} {:>7.3} {:>6.1}  {}",
            r.variant,
            r.act_at_1,
            r.act_at_1_sd,
            m(&|q| q.at[0].sim),
            r.gain_at_1,
            r.gain_at_1_sd,
            m(&|q| q.at[1].sim),
            m(&|q| q.at[1].gain),
            r.train_seconds,
            r.note
        );
    }
    if let Some(r) = results.first().and_then(|r| r.reports.first()) {
        println!(
            "random {:.3}, oracle@1 {:.3}, oracle@2 {:.3}",
            r.random, r.at[0].oracle, r.at[1].oracle
        );
    }
    println!("references (they read the hidden labels: yardsticks, not methods)");
    println!(
        "  label-set classifier on the same inputs: act@1 {:.3} ±{:.3} (train {:.3}, majority {:.3}, {} classes)",
        refs.classifier_act_at_1,
        refs.classifier_act_at_1_sd,
        refs.classifier.train_accuracy,
        refs.classifier.majority_accuracy,
        refs.classifier.classes
    );
    let o = &refs.label_oracle;
    println!(
        "  top-1 with the query's true label set ({:.3} of queries have one): gain@1 {:.3} for a random such row, {:.3} for the nearest by the baseline",
        o.covered, o.gain_same_set_random, o.gain_same_set_nearest
    );
    Ok(())
}

#[derive(Serialize)]
struct References {
    /// Mean over seeds of the classifier's exact-set accuracy on dev: retrieval's act@1 is the
    /// accuracy of a classifier too, so this estimates act@1's ceiling on these inputs.
    classifier_act_at_1: f64,
    classifier_act_at_1_sd: f64,
    /// The first seed's full report.
    classifier: ClassifierReport,
    label_oracle: LabelOracle,
}

fn references(
    tr: &Split,
    dev: &Split,
    dev_t: &[f32],
    tr_t: &[f32],
    base: &(Vec<f32>, Vec<f32>),
    seeds: usize,
    exclude: &(dyn Fn(usize, usize) -> bool + Sync),
) -> Result<References, Box<dyn Error>> {
    let pcfg = ProjectorConfig {
        use_video: false,
        ..ProjectorConfig::bddx()
    };
    let stats = classifier_stats(&pcfg, &tr.inputs);
    let (xt, xq) = (
        classifier_features(&pcfg, &stats, &tr.inputs),
        classifier_features(&pcfg, &stats, &dev.inputs),
    );
    let dim = xt.len() / tr.inputs.n;
    let mut reports = Vec::new();
    for seed in 0..seeds.max(1) as u64 {
        let cfg = ClassifierConfig {
            seed,
            ..ClassifierConfig::default()
        };
        reports.push(label_classifier(
            &xt,
            &tr.labels,
            &xq,
            &dev.labels,
            dim,
            &cfg,
        )?);
    }
    let (m, sd) = mean_sd(&reports.iter().map(|r| r.query_accuracy).collect::<Vec<_>>());
    let label_oracle = label_oracle(
        &EvalSet {
            emb: &base.0,
            text: dev_t,
            labels: &dev.labels,
        },
        &EvalSet {
            emb: &base.1,
            text: tr_t,
            labels: &tr.labels,
        },
        48,
        exclude,
    )?;
    Ok(References {
        classifier_act_at_1: m,
        classifier_act_at_1_sd: sd,
        classifier: reports.swap_remove(0),
        label_oracle,
    })
}
