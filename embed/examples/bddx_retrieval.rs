//! Retrieval quality on real BDD-X: database = `train.jsonl`, queries = `dev.jsonl`, no video.
//! Prints act@1 / sim@k / gain@k for the z-scored baseline and the projector variants of
//! `safeauto_embed::retrieval::PRESETS` (the paper, its ablations and our improvements), then the
//! yardsticks; `--json` prints the same as JSON.
//!
//! ```text
//! cargo run --release -p safeauto-embed --example bddx_retrieval -- [--json] [--seeds 3]
//!     [--epochs N (overrides every variant's)] [--data DIR]
//!     [--minilm DIR | env SAFEAUTO_MINILM_DIR] [--only NAME,NAME]
//! ```
//! Train and dev share no source video, so nothing is excluded (`--exclude-same-video` turns the
//! same-video filter on anyway).

use std::collections::BTreeSet;
use std::error::Error;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use serde::Deserialize;

use safeauto_embed::ceiling::ClassifierConfig;
use safeauto_embed::retrieval::{
    self, Embeddings, Method, RetrievalRequest, Side, Variant, Yardsticks, PRESETS,
};
use safeauto_embed::{
    Inputs, MiniLm, ModalityInput, PredicateRows, ProjectorConfig, TextEncoder, TfIdf, TrainConfig,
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
    videos: Vec<Option<String>>,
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
        s.videos.push(Some(r.video_id));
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

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let opt = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let json = args.iter().any(|a| a == "--json");
    let exclude_same_video = args.iter().any(|a| a == "--exclude-same-video");
    let seeds: u64 = opt("--seeds").map(|s| s.parse()).transpose()?.unwrap_or(1);
    let epochs: Option<usize> = opt("--epochs").map(|s| s.parse()).transpose()?;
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
    let wanted = |name: &str| only.as_ref().is_none_or(|o| o.iter().any(|x| x == name));
    // bddx-real ships no video.
    let shape = ProjectorConfig {
        use_video: false,
        ..ProjectorConfig::bddx()
    };
    // Query and database baselines: a variant and the yardsticks' nearest-row reference.
    let (base_q, base_db) = (baseline(&tr, &dev), baseline(&tr, &tr));
    let mut variants = vec![Variant {
        name: "baseline".into(),
        note: "z-scored control + predicate bits, no training".into(),
        method: Method::Embeddings(Embeddings {
            database: &base_db,
            queries: &base_q,
            dim: 48,
        }),
    }];
    for p in PRESETS.iter().filter(|p| wanted(p.name)) {
        let mut v = p.variant(&shape);
        if let Method::Train { train, targets, .. } = &mut v.method {
            if let Some(e) = epochs {
                train.epochs = e;
                v.note = format!("{} [--epochs {e}]", v.note);
            }
            if p.other_text_targets {
                let Some(m) = &minilm_t else {
                    eprintln!("{}: skipped (no --minilm / SAFEAUTO_MINILM_DIR)", p.name);
                    continue;
                };
                *targets = Some((m, "minilm"));
            }
        }
        variants.push(v);
    }
    // The released SafeAuto retrieval fed the query's ground-truth action bits with its
    // predicates. Run only when asked for by name, and named for what it is.
    let leak_inputs = if only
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
        Some((leak(&tr), leak(&dev), predicates.len() + actions.len()))
    } else {
        None
    };
    if let Some((ltr, ldev, dim)) = &leak_inputs {
        variants.push(Variant {
            name: LEAKAGE.into(),
            note: "LABEL LEAKAGE, not a method: the paper's projector with the query's ground-truth action bits appended to its predicates (as the released code)".into(),
            method: Method::Train {
                projector: ProjectorConfig {
                    predicate_dim: *dim,
                    ..shape.clone()
                },
                train: TrainConfig {
                    epochs: epochs.unwrap_or(TrainConfig::default().epochs),
                    ..TrainConfig::default()
                },
                targets: None,
                inputs: Some((ltr, ldev)),
            },
        });
    }
    let req = RetrievalRequest {
        database: Side {
            inputs: &tr.inputs,
            text: &tr_t,
            labels: &tr.labels,
            videos: Some(&tr.videos),
        },
        queries: Side {
            inputs: &dev.inputs,
            text: &dev_t,
            labels: &dev.labels,
            videos: Some(&dev.videos),
        },
        text_encoder: "tfidf",
        k: 2,
        exclude_same_video,
        variants,
        seeds: (0..seeds.max(1)).collect(),
        predicate_rows: Some(PredicateRows {
            predicates: &pre_preds,
            labels: &pre_labels,
        }),
        yardsticks: Some(Yardsticks {
            shape: shape.clone(),
            classifier: ClassifierConfig::default(),
            nearest_by: "baseline".into(),
        }),
    };
    let report = retrieval::run(
        &req,
        &mut |p| {
            if p.epoch.is_none() {
                eprintln!("[{}/{}] {} done", p.runs_done, p.runs, p.variant);
            }
        },
        &AtomicBool::new(false),
    )?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(())
}
