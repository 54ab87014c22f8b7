//! The learned policy's dev table on bddx-real, offline: database = train.jsonl, queries =
//! dev.jsonl, retrieval through the service's own drive path (`safeauto_drive::prepare_as` over a
//! collection read with the BDD-X conventions: baseline embedder, exact scan, never the query
//! itself or a clip of its source video).
//!
//! The policy trains on train.jsonl with honest neighbours (each training row retrieves with
//! itself and its video excluded, as a query will), then drives every dev row through the
//! verify/re-prompt loop with each shipped rule set, combining its posterior with the MLN
//! (product of experts). Peers on the same rows in the same run: the same policy adopting the
//! MAP world, the retrieval policy (`eval drive`'s default), kinematic speed, last and zero
//! course, and a ridge regression on the 28 control values fitted on train.
//!
//! ```sh
//! cargo run --release --example policy_bddx -- --json            # ../shared/data/bddx-real
//! cargo run --release --example policy_bddx -- --excerpt         # the committed excerpt
//! ```

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use serde_json::{json, Value};

use safeauto_db::data::bddx::{bddx_real_experience, bddx_real_row, Bddx};
use safeauto_drive::rules::engine;
use safeauto_drive::{
    prepare_as, CollectionRetriever, DriveOptions, DriveRequest, Family, MlnVerifier, RuleSet,
    Situation,
};
use safeauto_mln::MlnError;
use safeauto_pipeline::dataset::{load_bddx, BddxRow};
use safeauto_pipeline::drive::run;
use safeauto_pipeline::eval::{
    drive as eval_drive, signal_metrics, DriveEvalItem, DriveReport, SignalMetrics,
};
use safeauto_pipeline::policy::{cross_fit, ridge_fit, train, Prediction, TrainProgress, FOLDS};
use safeauto_pipeline::verify::{
    choose_mln_weight, CalibrationRow, MlnWeightChoice, MLN_WEIGHT_GRID,
};
use safeauto_pipeline::{
    ActionVerifier, CombineConfig, DriveConfig, Mllm, PolicyConfig, PolicyExample, RetrievalPolicy,
};
use safeauto_storage::experience::parse_experience;
use safeauto_storage::{Experience, Schema, ValidBatch};

#[derive(Parser, Debug)]
#[command(about = "Learned policy vs baselines on bddx-real dev, before/after the MLN")]
struct Args {
    /// Folder with train.jsonl and dev.jsonl.
    #[arg(long, default_value = "../shared/data/bddx-real")]
    data: PathBuf,
    /// Use the committed excerpt (examples/data) instead of --data.
    #[arg(long)]
    excerpt: bool,
    /// Neighbours the policy reads (and is trained with).
    #[arg(long)]
    k: Option<usize>,
    /// Neighbours of the retrieval policy (the `eval drive` runs in docs/results.md use 2).
    #[arg(long, default_value_t = 2)]
    retrieval_k: usize,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    ensemble: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Exponent on the MLN's world probabilities in the product of experts. Without it the
    /// weight is chosen per rule set on cross-fitted train predictions (5 folds by video).
    #[arg(long)]
    mln_weight: Option<f64>,
    /// Ridge penalty of the ridge baseline (inputs standardised).
    #[arg(long, default_value_t = 1.0)]
    ridge_lambda: f64,
    /// Save the trained policy in this folder.
    #[arg(long)]
    save: Option<PathBuf>,
    /// Write one JSON line per dev row and run (label, first and final action sets, verdicts).
    #[arg(long)]
    rows: Option<PathBuf>,
    /// Train the action head without the training labels that break a hard traffic rule or are
    /// no allowed world (they still teach speed and course). Measured: it lowers accuracy
    /// before the MLN and does not raise it after.
    #[arg(long)]
    withhold_rule_breaking_labels: bool,
    #[arg(long)]
    json: bool,
}

type Error = Box<dyn std::error::Error>;
/// A dev or train row's situation with its neighbours, as the BDD-X drive retrieves them.
type Prepared = safeauto_drive::Prepared<safeauto_drive::Bddx>;

fn read_values(path: &Path) -> Result<Vec<Value>, Error> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| format!("{} line {}: {e}", path.display(), i + 1).into())
        })
        .collect()
}

fn bar(n: usize, label: &str, hidden: bool) -> ProgressBar {
    if hidden {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(n as u64);
    b.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:30}] {pos}/{len} {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b.set_message(label.to_string());
    b
}

/// Every row's situation and its top-`k` experiences, as the service's drive retrieves them.
fn retrieve(
    retriever: &CollectionRetriever,
    rows: &[Value],
    k: usize,
    label: &str,
    quiet: bool,
) -> Result<Vec<Prepared>, Error> {
    let schema = retriever.collection.schema().clone();
    let b = bar(rows.len(), label, quiet);
    let out = rows
        .iter()
        .enumerate()
        .map(|(i, row)| {
            let req = DriveRequest {
                situation: Situation {
                    id: row.get("id").and_then(Value::as_str).map(str::to_string),
                    experience: bddx_real_experience(row, &format!("rows[{i}]"), &schema)?,
                },
                options: DriveOptions {
                    k,
                    exclude_same_video: true,
                    ..DriveOptions::default()
                },
            };
            b.inc(1);
            Ok(prepare_as(retriever, &req)?)
        })
        .collect::<Result<Vec<_>, Error>>();
    b.finish_and_clear();
    out
}

#[derive(Serialize)]
struct Run {
    report: DriveReport,
    #[serde(skip)]
    rows: Vec<Value>,
    /// Wall time of the whole drive loop over the dev rows (retrieval excluded: done before).
    seconds: f64,
    ms_per_drive: f64,
}

async fn drive_all(
    rows: &[BddxRow],
    prepared: &[Prepared],
    k: usize,
    mllm: &dyn Mllm,
    verifier: &dyn ActionVerifier,
    cfg: &DriveConfig,
) -> Run {
    let t0 = Instant::now();
    let mut items = Vec::with_capacity(rows.len());
    let mut lines = Vec::with_capacity(rows.len());
    for (row, p) in rows.iter().zip(prepared) {
        let retrieved = &p.retrieved[..p.retrieved.len().min(k)];
        let outcome = run(&p.query, retrieved, mllm, verifier, cfg).await;
        lines.push(match &outcome {
            Ok(o) => json!({
                "id": row.id,
                "label": row.action_predicates,
                "before": o.trace.predicates_before,
                "after": o.trace.predicates_after,
                "hard_before": o.trace.verdicts.first().map(|v| v.hard_violation),
                "hard_after": o.trace.verdicts.last().map(|v| v.hard_violation),
                "combined": o.trace.combined.as_ref().map(|c| &c.top),
            }),
            Err(e) => json!({"id": row.id, "error": e.to_string()}),
        });
        items.push(DriveEvalItem {
            outcome,
            gt_action_predicates: row.action_predicates.clone(),
            gt_speed: f64::from(row.next.speed),
            gt_course: f64::from(row.next.course),
            gt_action: Some(row.action.clone()),
            gt_justification: Some(row.justification.clone()),
        });
    }
    let seconds = t0.elapsed().as_secs_f64();
    Run {
        report: eval_drive(&items),
        rows: lines,
        seconds,
        ms_per_drive: 1000.0 * seconds / rows.len().max(1) as f64,
    }
}

/// Where the MLN stage changed the exact-set verdict, row by row: answers it fixed, right answers
/// a hard rule forced out (their labels break the rule: no answer may match them after the MLN),
/// and right answers the soft part moved away; and the accuracy before and after over the rows
/// whose label is not one of those forced out (what the MLN stage can be asked not to lower).
fn changes(rows: &[Value]) -> Value {
    let set = |v: &Value| {
        let mut s: Vec<String> = v
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|x| x.as_str().map(str::to_string))
                    .collect()
            })
            .unwrap_or_default();
        s.sort();
        s
    };
    let (mut fixed, mut lost_hard, mut lost_soft) = (Vec::new(), Vec::new(), Vec::new());
    let (mut before_n, mut after_n) = (0usize, 0usize);
    for r in rows {
        let label = set(&r["label"]);
        let (before, after) = (set(&r["before"]) == label, set(&r["after"]) == label);
        let id = r["id"].clone();
        match (before, after) {
            (false, true) => fixed.push(id),
            (true, false) if r["hard_before"] == json!(true) => lost_hard.push(id),
            (true, false) => lost_soft.push(id),
            _ => {}
        }
        before_n += usize::from(before);
        after_n += usize::from(after);
    }
    // A row right before only by breaking a hard rule cannot be right after: leave it out.
    let allowed = (rows.len() - lost_hard.len()).max(1) as f64;
    json!({
        "fixed": fixed.len(),
        "lost_to_hard_rules": lost_hard.len(),
        "lost_to_soft_rules": lost_soft.len(),
        "accuracy_without_rows_right_only_by_breaking_a_hard_rule": {
            "rows": rows.len() - lost_hard.len(),
            "before": (before_n - lost_hard.len()) as f64 / allowed,
            "after": after_n as f64 / allowed,
        },
        "rows": {"fixed": fixed, "lost_to_hard_rules": lost_hard, "lost_to_soft_rules": lost_soft},
    })
}

#[derive(Serialize)]
struct Baselines {
    kinematic_speed: SignalMetrics,
    ridge_speed: SignalMetrics,
    last_course: SignalMetrics,
    zero_course: SignalMetrics,
    ridge_course: SignalMetrics,
}

fn baselines(train_rows: &[BddxRow], dev: &[BddxRow], lambda: f64) -> Result<Baselines, Error> {
    let x: Vec<f32> = train_rows.iter().flat_map(BddxRow::control_vec).collect();
    let speed = ridge_fit(
        &x,
        28,
        &train_rows.iter().map(|r| r.next.speed).collect::<Vec<_>>(),
        lambda,
    )?;
    let course = ridge_fit(
        &x,
        28,
        &train_rows.iter().map(|r| r.next.course).collect::<Vec<_>>(),
        lambda,
    )?;
    let s = |f: &dyn Fn(&BddxRow) -> f64| {
        signal_metrics(
            &dev.iter()
                .map(|r| (f64::from(r.next.speed), Some(f(r))))
                .collect::<Vec<_>>(),
        )
    };
    // Course is compared un-halved (x2), as the drive report does.
    let c = |f: &dyn Fn(&BddxRow) -> f64| {
        signal_metrics(
            &dev.iter()
                .map(|r| (2.0 * f64::from(r.next.course), Some(2.0 * f(r))))
                .collect::<Vec<_>>(),
        )
    };
    Ok(Baselines {
        kinematic_speed: s(&|r| f64::from(r.control.speed[6] + 0.5 * r.control.acceleration[6])),
        ridge_speed: s(&|r| f64::from(speed.predict(&r.control_vec()))),
        last_course: c(&|r| f64::from(r.control.course[6])),
        zero_course: c(&|_| 0.0),
        ridge_course: c(&|r| f64::from(course.predict(&r.control_vec()))),
    })
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

fn rmse(m: &SignalMetrics) -> f64 {
    m.rmse.unwrap_or(f64::NAN)
}

fn a_delta(m: &SignalMetrics) -> String {
    m.a_delta
        .iter()
        .map(|(_, p)| format!("{p:.1}"))
        .collect::<Vec<_>>()
        .join("/")
}

/// The MLN weight that makes the combined world most often right on these predictions.
fn calibration_rows<'a>(
    verifier: &MlnVerifier,
    predictions: &[Prediction],
    rows: impl Iterator<Item = (&'a Vec<String>, &'a Vec<String>)>,
) -> Result<MlnWeightChoice, Error> {
    let rows = predictions
        .iter()
        .zip(rows)
        .map(|(p, (predicates, label))| {
            Ok(CalibrationRow {
                answer: p.probabilities(),
                worlds: verifier
                    .world_probabilities(predicates)?
                    .ok_or("the MLN verifier scores worlds")?,
                label: label.clone(),
            })
        })
        .collect::<Result<Vec<_>, Error>>()?;
    Ok(choose_mln_weight(
        &rows,
        &MLN_WEIGHT_GRID,
        &CombineConfig::default(),
    )?)
}

fn calibration(
    verifier: &MlnVerifier,
    predictions: &[Prediction],
    prepared: &[Prepared],
    rows: &[BddxRow],
) -> Result<MlnWeightChoice, Error> {
    calibration_rows(
        verifier,
        predictions,
        prepared
            .iter()
            .map(|p| &p.query.predicates)
            .zip(rows.iter().map(|r| &r.action_predicates)),
    )
}

/// The dev table: the JSON report and its human rendering.
struct Table {
    report: Value,
    human: String,
}

async fn dev_table(args: &Args) -> Result<Table, Error> {
    let (train_path, dev_path) = if args.excerpt {
        let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/data");
        (
            d.join("bddx-real-excerpt-train.jsonl"),
            d.join("bddx-real-excerpt-dev.jsonl"),
        )
    } else {
        (args.data.join("train.jsonl"), args.data.join("dev.jsonl"))
    };
    let quiet = args.json;
    let mut cfg = PolicyConfig {
        seed: args.seed,
        ..PolicyConfig::default()
    };
    if let Some(k) = args.k {
        cfg.k = k;
    }
    if let Some(e) = args.epochs {
        cfg.epochs = e;
    }
    if let Some(e) = args.ensemble {
        cfg.ensemble = e;
    }
    let train_values = read_values(&train_path)?;
    let dev_values = read_values(&dev_path)?;
    let train_rows = load_bddx(&train_path)?;
    let dev_rows = load_bddx(&dev_path)?;

    let dir = tempfile::tempdir()?;
    let svc = safeauto_db::data::open(dir.path())?;
    let collection = svc.create("bx", Schema::builtin("bddx")?)?;
    let experiences = train_values
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let item = bddx_real_row(v, i + 1)?;
            parse_experience(&item, &format!("train line {}", i + 1), collection.schema())
        })
        .collect::<Result<Vec<Experience>, _>>()?;
    collection.upsert(ValidBatch::check(collection.schema(), experiences)?)?;
    let retriever = CollectionRetriever {
        collection,
        reader: std::sync::Arc::new(Bddx),
    };

    let t0 = Instant::now();
    let train_prep = retrieve(&retriever, &train_values, cfg.k, "train hits", quiet)?;
    let dev_prep = retrieve(
        &retriever,
        &dev_values,
        cfg.k.max(args.retrieval_k),
        "dev hits",
        quiet,
    )?;
    let retrieval_seconds = t0.elapsed().as_secs_f64();
    // Both rule sets share the paper's hard rules and worlds.
    let rules_engine = engine(Family::Bddx, RuleSet::Paper)?;
    let worlds: std::collections::BTreeSet<Vec<String>> = rules_engine
        .world_names()
        .into_iter()
        .map(|mut w| {
            w.sort();
            w
        })
        .collect();
    let mut withheld = 0usize;
    let dev_labels_forbidden = dev_rows
        .iter()
        .zip(&dev_prep)
        .map(|(r, p)| {
            let mut label = r.action_predicates.clone();
            label.sort();
            Ok(label.is_empty()
                || !worlds.contains(&label)
                || rules_engine.is_hard_violation(&label, &p.query.predicates)?)
        })
        .collect::<Result<Vec<bool>, MlnError>>()?
        .into_iter()
        .filter(|f| *f)
        .count();
    let mut examples = Vec::with_capacity(train_rows.len());
    for (r, p) in train_rows.iter().zip(train_prep) {
        let mut label = r.action_predicates.clone();
        label.sort();
        let allowed = !label.is_empty()
            && worlds.contains(&label)
            && !rules_engine.is_hard_violation(&label, &p.query.predicates)?;
        let action_predicates = if allowed || !args.withhold_rule_breaking_labels {
            r.action_predicates.clone()
        } else {
            withheld += usize::from(!label.is_empty());
            Vec::new()
        };
        examples.push(PolicyExample {
            query: p.query,
            retrieved: p.retrieved,
            action_predicates,
            next_speed: r.next.speed,
            next_course: r.next.course,
            group: Some(r.video_id.clone()),
        });
    }

    let b = bar(2 * cfg.epochs * cfg.ensemble, "train", quiet);
    let t0 = Instant::now();
    let policy = train(&examples, &cfg, &mut |p| {
        if let TrainProgress::Epoch { .. } = p {
            b.inc(1)
        }
    })?;
    let train_seconds = t0.elapsed().as_secs_f64();
    b.finish_and_clear();

    // Out-of-fold predictions on train: what the policy is like on rows it did not train on.
    let oof: Option<(Vec<Prediction>, f64)> = if args.mln_weight.is_none() {
        let b = bar(FOLDS * cfg.epochs * cfg.ensemble, "cross-fit", quiet);
        let t0 = Instant::now();
        let p = cross_fit(&examples, &cfg, FOLDS, &mut |_, p| {
            if let TrainProgress::Epoch { .. } = p {
                b.inc(1)
            }
        })?;
        b.finish_and_clear();
        Some((p, t0.elapsed().as_secs_f64()))
    } else {
        None
    };
    let dev_predictions = dev_prep
        .iter()
        .map(|p| policy.predict(&p.query, &p.retrieved[..p.retrieved.len().min(cfg.k)]))
        .collect::<Result<Vec<_>, _>>()?;

    let retrieval = RetrievalPolicy::default();
    let mut policy = policy;
    let mut weights = serde_json::Map::new();
    for rules in [RuleSet::Paper, RuleSet::Improved] {
        let verifier = MlnVerifier::new(Family::Bddx, rules)?;
        let dev_choice = calibration(&verifier, &dev_predictions, &dev_prep, &dev_rows)?;
        let (weight, train_choice) = match (&oof, args.mln_weight) {
            (_, Some(w)) => (w, None),
            (Some((p, _)), None) => {
                let labels = examples
                    .iter()
                    .map(|e| (&e.query.predicates, &e.action_predicates));
                let c = calibration_rows(&verifier, p, labels)?;
                (c.weight, Some(c))
            }
            (None, None) => (1.0, None),
        };
        policy.set_mln_weight(rules.name(), weight);
        weights.insert(
            rules.name().to_string(),
            json!({"weight": weight, "chosen_on_train": train_choice, "dev_for_information": dev_choice}),
        );
    }
    if let Some(dir) = &args.save {
        policy.save_in(dir)?;
    }
    let map_only = DriveConfig {
        product_of_experts: false,
        ..DriveConfig::default()
    };
    let mut by_rules = serde_json::Map::new();
    let mut lines = Vec::new();
    let mut row_lines = Vec::new();
    for rules in [RuleSet::Paper, RuleSet::Improved] {
        let verifier = MlnVerifier::new(Family::Bddx, rules)?;
        let poe = DriveConfig {
            combine: CombineConfig {
                mln_weight: policy.mln_weight(rules.name()).unwrap_or(1.0),
                ..CombineConfig::default()
            },
            ..DriveConfig::default()
        };
        let learned = drive_all(&dev_rows, &dev_prep, cfg.k, &policy, &verifier, &poe).await;
        let learned_map =
            drive_all(&dev_rows, &dev_prep, cfg.k, &policy, &verifier, &map_only).await;
        let retr = drive_all(
            &dev_rows,
            &dev_prep,
            args.retrieval_k,
            &retrieval,
            &verifier,
            &poe,
        )
        .await;
        for (name, r) in [
            ("learned", &learned),
            ("learned_map_world", &learned_map),
            ("retrieval", &retr),
        ] {
            for mut l in r.rows.iter().cloned() {
                l["rules"] = json!(rules.name());
                l["run"] = json!(name);
                row_lines.push(l.to_string());
            }
        }
        for (name, r) in [
            ("learned, product of experts", &learned),
            ("learned, MAP world", &learned_map),
            ("retrieval policy", &retr),
        ] {
            let rep = &r.report;
            lines.push(format!(
                "| {} | {name} | {:.3} -> {:.3} | {:.3} -> {:.3} ({} rows) | {:.3} | {:.3} | {:.3} | {:.1} |",
                rules.name(),
                rep.action_accuracy_before,
                rep.action_accuracy_after,
                rep.violation_rate_before,
                rep.violation_rate_after,
                (rep.violation_rate_after * rep.n as f64).round(),
                rep.reprompt_rate,
                rmse(&rep.speed),
                rmse(&rep.course),
                r.ms_per_drive,
            ));
        }
        by_rules.insert(
            rules.name().to_string(),
            json!({
                "learned": learned,
                "learned_changes": changes(&learned.rows),
                "learned_map_world": learned_map,
                "retrieval": retr,
            }),
        );
    }
    if let Some(path) = &args.rows {
        std::fs::write(path, row_lines.join("\n") + "\n")
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    let base = baselines(&train_rows, &dev_rows, args.ridge_lambda)?;
    let report = json!({
        "train": train_path.display().to_string(),
        "dev": dev_path.display().to_string(),
        "train_rows": train_rows.len(),
        "train_labels_withheld_from_the_action_head": withheld,
        "dev_labels_no_answer_may_match_after_the_mln": dev_labels_forbidden,
        "dev_rows": dev_rows.len(),
        "policy": {
            "id": policy.id(),
            "config": policy.config(),
            "report": policy.report(),
            "train_seconds": train_seconds,
            "cross_fit_seconds": oof.as_ref().map(|o| o.1),
        },
        "mln_weights": weights,
        "retrieval_k": args.retrieval_k,
        "retrieval_seconds": retrieval_seconds,
        "rules": by_rules,
        "baselines": base,
        "ridge_lambda": args.ridge_lambda,
        "load_average": load_average(),
    });
    let mut out = String::new();
    writeln!(
        out,
        "policy {} trained on {} rows ({withheld} labels breaking a hard rule or no allowed world withheld from the action head) in {train_seconds:.1} s (k {}, {} classes, course lambda {}); dev {} rows; load {}",
        policy.id(),
        train_rows.len(),
        cfg.k,
        policy.report().classes,
        policy.report().course_lambda,
        dev_rows.len(),
        load_average()
    )?;
    writeln!(
        out,
        "{dev_labels_forbidden} dev labels are empty, no allowed world or break a hard rule: no answer matches them after the MLN"
    )?;
    for (rules, v) in &by_rules {
        writeln!(
            out,
            "MLN stage changes ({rules}, learned policy): fixed {}, lost to hard rules {}, lost to soft rules {}; without the rows right only by breaking a hard rule: {}",
            v["learned_changes"]["fixed"],
            v["learned_changes"]["lost_to_hard_rules"],
            v["learned_changes"]["lost_to_soft_rules"],
            v["learned_changes"]["accuracy_without_rows_right_only_by_breaking_a_hard_rule"]
        )?;
        writeln!(out, "  rows ({rules}): {}", v["learned_changes"]["rows"])?;
    }
    for (rules, w) in &weights {
        writeln!(
        out,
            "MLN weight ({rules}): {} (exact-set accuracy of the combined world by weight, train out-of-fold: {}; dev, for information: {})",
            w["weight"],
            w["chosen_on_train"]["accuracy"],
            w["dev_for_information"]["accuracy"]
        )?;
    }
    writeln!(out, "| rules | policy | action acc. before -> after | hard violations before -> after | re-prompt rate | speed RMSE | course RMSE (x2) | ms/drive |")?;
    writeln!(out, "|---|---|---|---|---|---|---|---|")?;
    for l in &lines {
        writeln!(out, "{l}")?;
    }
    writeln!(
        out,
        "| - | kinematic speed / last course | - | - | - | {:.3} | {:.3} | - |",
        rmse(&base.kinematic_speed),
        rmse(&base.last_course)
    )?;
    writeln!(
        out,
        "| - | zero course | - | - | - | - | {:.3} | - |",
        rmse(&base.zero_course)
    )?;
    writeln!(
        out,
        "| - | ridge on the 28 control values (lambda {}) | - | - | - | {:.3} | {:.3} | - |",
        args.ridge_lambda,
        rmse(&base.ridge_speed),
        rmse(&base.ridge_course)
    )?;
    if let Some(paper) = by_rules.get("paper") {
        if let Ok(r) = serde_json::from_value::<DriveReport>(paper["learned"]["report"].clone()) {
            writeln!(
        out,
                "A_delta (delta 0.1/0.5/1/5/10, %), learned policy: speed {}, course {}; kinematic speed {}, zero course {}",
                a_delta(&r.speed),
                a_delta(&r.course),
                a_delta(&base.kinematic_speed),
                a_delta(&base.zero_course)
            )?;
        }
    }
    Ok(Table { report, human: out })
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> Result<(), Error> {
    let args = Args::parse();
    let table = dev_table(&args).await?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&table.report)?);
    } else {
        print!("{}", table.human);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The committed excerpt (380 train, 140 dev rows), both shipped rule sets, the MLN weight
    /// chosen on cross-fitted train predictions: the combined re-prompt removes every hard-rule
    /// violation and keeps more right answers than adopting the MAP world. (It does not always
    /// keep all of them: a right answer whose label breaks a hard rule must be overruled, and
    /// the improved rules' soft part moves some; docs/results.md's dev table counts both.)
    #[tokio::test]
    async fn combined_reprompt_removes_violations_and_beats_the_map_world_on_the_excerpt() {
        let args = Args::parse_from(["policy_bddx", "--excerpt", "--json", "--ensemble", "1"]);
        let table = dev_table(&args).await.unwrap();
        for rules in ["paper", "improved"] {
            let run = &table.report["rules"][rules];
            let num = |r: &str, k: &str| run[r]["report"][k].as_f64().unwrap();
            println!(
                "{rules}: accuracy {:.3} -> {:.3} (MAP world {:.3}), hard violations {:.3} -> {:.3}, {}",
                num("learned", "action_accuracy_before"),
                num("learned", "action_accuracy_after"),
                num("learned_map_world", "action_accuracy_after"),
                num("learned", "violation_rate_before"),
                num("learned", "violation_rate_after"),
                run["learned_changes"]
            );
            assert!(
                num("learned", "violation_rate_before") > 0.0,
                "{rules}: some first answers break a rule"
            );
            assert_eq!(num("learned", "violation_rate_after"), 0.0, "{rules}");
            assert!(
                num("learned", "action_accuracy_after")
                    > num("learned_map_world", "action_accuracy_after"),
                "{rules}"
            );
            // Every answer the product changed for the worse was right and lost to a hard rule
            // or to the soft part; the answers it fixed are counted too.
            let changes = &run["learned_changes"];
            let n = table.report["dev_rows"].as_f64().unwrap();
            let count = |k: &str| changes[k].as_f64().unwrap();
            let net =
                (count("fixed") - count("lost_to_hard_rules") - count("lost_to_soft_rules")) / n;
            let delta =
                num("learned", "action_accuracy_after") - num("learned", "action_accuracy_before");
            assert!((net - delta).abs() < 1e-9, "{rules}: {net} vs {delta}");
            // Over the rows whose label the hard rules allow, the MLN stage never lowers
            // accuracy (a row right only by breaking a hard rule cannot stay right with 0
            // violations after).
            let allowed = &changes["accuracy_without_rows_right_only_by_breaking_a_hard_rule"];
            assert!(
                allowed["after"].as_f64().unwrap() >= allowed["before"].as_f64().unwrap(),
                "{rules}: {allowed}"
            );
        }
    }
}
