//! The learned policy: training, save/load, its answers in SafeAuto's format, and the product of
//! experts with a verifier double on the committed bddx-real excerpt.

mod common;

use std::collections::BTreeSet;
use std::path::PathBuf;

use common::{RuleVerifier, WorldsVerifier};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use safeauto_pipeline::dataset::{load_bddx, BddxRow};
use safeauto_pipeline::drive::run;
use safeauto_pipeline::eval::{drive as eval_drive, DriveEvalItem};
use safeauto_pipeline::mllm::{BoxFuture, Question};
use safeauto_pipeline::parser::bddx_phrase;
use safeauto_pipeline::policy::{train, PolicyFileError, FORMAT_VERSION};
use safeauto_pipeline::verify::ActionSetProbability;
use safeauto_pipeline::{
    ActionProbabilities, DriveConfig, ExperienceView, LearnedPolicy, Mllm, MllmError, MllmRequest,
    PolicyConfig, PolicyExample, QueryView,
};

fn small_config() -> PolicyConfig {
    PolicyConfig {
        k: 4,
        hidden: 32,
        epochs: 30,
        batch_size: 32,
        ensemble: 2,
        ..PolicyConfig::default()
    }
}

/// A synthetic situation: speeding up or slowing down over the history, with a red light now and
/// then; the label follows the trend (Accelerate / Decelerate, Stop at a red light).
fn synthetic(rng: &mut Xoshiro256PlusPlus, i: usize) -> (QueryView, Vec<String>, f32) {
    let v0: f32 = rng.random_range(2.0..15.0);
    let slope: f32 = if rng.random::<bool>() { 0.8 } else { -0.8 };
    let red = rng.random::<f32>() < 0.2;
    let mut control = Vec::with_capacity(28);
    control.extend((0..7).map(|t| (v0 + slope * t as f32).max(0.0)));
    control.extend([0.0; 7]);
    control.extend([slope; 7]);
    control.extend([0.0; 7]);
    let label = if red {
        vec!["Decelerate".to_string(), "Stop".to_string()]
    } else if slope > 0.0 {
        vec!["Accelerate".to_string()]
    } else {
        vec!["Decelerate".to_string()]
    };
    let next = (control[6] + 0.5 * slope).max(0.0);
    let q = QueryView {
        id: Some(format!("s{i}")),
        video_ref: None,
        control,
        predicates: if red {
            vec!["SolidRedLight".into()]
        } else {
            vec!["HCSKeep".into()]
        },
        video: None,
    };
    (q, label, next)
}

fn synthetic_examples(n: usize, seed: u64) -> Vec<PolicyExample> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let rows: Vec<_> = (0..n).map(|i| synthetic(&mut rng, i)).collect();
    let view = |(q, label, next): &(QueryView, Vec<String>, f32)| ExperienceView {
        id: q.id.clone().unwrap_or_default(),
        video_ref: None,
        control: q.control.clone(),
        action: format!("The car {}", label.join(" and ").to_lowercase()),
        justification: format!("because of {}.", q.id.clone().unwrap_or_default()),
        next_speed: *next,
        next_course: 0.0,
        action_predicates: label.clone(),
    };
    (0..n)
        .map(|i| {
            // Neighbours: the two rows before, a stand-in for an honest retrieval.
            let retrieved = (1..=2)
                .map(|d| (view(&rows[(i + n - d) % n]), 0.5 / d as f32))
                .collect();
            PolicyExample {
                query: rows[i].0.clone(),
                retrieved,
                action_predicates: rows[i].1.clone(),
                next_speed: rows[i].2,
                next_course: 0.0,
                group: Some(format!("v{}", i / 3)),
            }
        })
        .collect()
}

#[test]
fn trains_deterministically_learns_the_signal_and_reloads_identically() {
    let examples = synthetic_examples(240, 1);
    let cfg = small_config();
    let mut epochs = 0;
    let policy = train(&examples[..200], &cfg, &mut |_| epochs += 1).unwrap();
    assert_eq!(
        epochs,
        2 * cfg.epochs * cfg.ensemble + 1,
        "every epoch and the course fit"
    );
    let again = train(&examples[..200], &cfg, &mut |_| {}).unwrap();
    assert_eq!(policy.id(), again.id(), "same data and seed, same model");
    assert!(policy.id().starts_with("policy-"));
    assert_eq!(policy.report().classes, 3);

    // Held-out rows: the label is a function of trend and light, the speed of the last values.
    let held = &examples[200..];
    let mut hits = 0;
    let mut err = 0.0;
    for e in held {
        let p = policy.predict(&e.query, &e.retrieved).unwrap();
        hits += usize::from(p.actions() == e.action_predicates.as_slice());
        err += (p.speed - f64::from(e.next_speed)).powi(2);
        let total: f64 = p.posterior.iter().map(|(_, q)| q).sum();
        assert!((total - 1.0).abs() < 1e-5, "{total}");
    }
    let persistence: f64 = held
        .iter()
        .map(|e| (f64::from(e.query.control[6]) - f64::from(e.next_speed)).powi(2))
        .sum();
    assert!(
        hits as f64 >= 0.9 * held.len() as f64,
        "{hits}/{}",
        held.len()
    );
    assert!(
        err < persistence,
        "speed SSE {err} vs last-speed {persistence}"
    );

    let dir = tempfile::tempdir().unwrap();
    let path = policy.save_in(dir.path()).unwrap();
    assert!(path.to_string_lossy().ends_with(".policy.safetensors"));
    let loaded = LearnedPolicy::load_by_id(dir.path(), policy.id()).unwrap();
    assert_eq!(loaded, policy);
    for e in held {
        assert_eq!(
            loaded.predict(&e.query, &e.retrieved).unwrap(),
            policy.predict(&e.query, &e.retrieved).unwrap()
        );
    }
}

#[test]
fn file_errors_are_typed() {
    let policy = train(&synthetic_examples(60, 2), &small_config(), &mut |_| {}).unwrap();
    let bytes = policy.to_bytes().unwrap();
    assert!(matches!(
        LearnedPolicy::from_bytes(b"not a model"),
        Err(PolicyFileError::NotSafetensors { .. })
    ));
    let dir = tempfile::tempdir().unwrap();
    assert!(matches!(
        LearnedPolicy::load_by_id(dir.path(), "../../etc/passwd"),
        Err(PolicyFileError::BadId(_))
    ));
    assert!(matches!(
        LearnedPolicy::load_by_id(dir.path(), "policy-00000000"),
        Err(PolicyFileError::Io { .. })
    ));
    // Rewrite the metadata of a valid file: another format, another version, no tensors.
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    let with = |key: &str, value: &str, keep_tensors: bool| {
        let mut m = meta.clone();
        m.insert(key.to_string(), value.to_string());
        let tensors: Vec<(String, safetensors::tensor::TensorView<'_>)> = if keep_tensors {
            st.tensors()
        } else {
            Vec::new()
        };
        safetensors::serialize(tensors, Some(m)).unwrap()
    };
    match LearnedPolicy::from_bytes(&with("format", "safeauto-projector", true)) {
        Err(PolicyFileError::NotAPolicy { found, .. }) => {
            assert_eq!(found.as_deref(), Some("safeauto-projector"))
        }
        other => panic!("{other:?}"),
    }
    let newer = (FORMAT_VERSION + 1).to_string();
    assert!(matches!(
        LearnedPolicy::from_bytes(&with("version", &newer, true)),
        Err(PolicyFileError::UnsupportedVersion { found }) if found == newer
    ));
    assert!(matches!(
        LearnedPolicy::from_bytes(&with("format", "safeauto-policy", false)),
        Err(PolicyFileError::MissingTensor(name)) if name == "features.mean"
    ));
    assert!(matches!(
        LearnedPolicy::from_bytes(&with("header", "{", true)),
        Err(PolicyFileError::Header { .. })
    ));
}

/// An MLLM that prefers accelerating and says so in its probabilities.
struct Eager;

impl Mllm for Eager {
    fn name(&self) -> String {
        "eager".into()
    }
    fn answer<'a>(&'a self, r: MllmRequest<'a>) -> BoxFuture<'a, Result<String, MllmError>> {
        Box::pin(async move {
            Ok(match (r.question, r.suggested_actions) {
                (Question::Action, None) => "The car accelerates".into(),
                (Question::Action, Some(world)) => bddx_phrase(world),
                (Question::Justification, _) => "because it can.".into(),
                _ => "Speed: 01.000 Course: 00.000".into(),
            })
        })
    }
    fn action_probabilities<'a>(
        &'a self,
        _: MllmRequest<'a>,
    ) -> BoxFuture<'a, Result<Option<ActionProbabilities>, MllmError>> {
        let set = |a: &[&str], p: f64| ActionSetProbability {
            actions: a.iter().map(|s| s.to_string()).collect(),
            probability: p,
        };
        Box::pin(async move {
            Ok(Some(ActionProbabilities(vec![
                set(&["Accelerate"], 0.6),
                set(&["Stop"], 0.3),
                set(&["Decelerate"], 0.1),
            ])))
        })
    }
}

fn query(preds: &[&str]) -> QueryView {
    QueryView {
        id: Some("q".into()),
        video_ref: None,
        control: vec![1.0; 28],
        predicates: preds.iter().map(|s| s.to_string()).collect(),
        video: None,
    }
}

#[tokio::test]
async fn product_of_experts_picks_a_world_without_hard_violation() {
    let out = run(
        &query(&["SolidRedLight"]),
        &[],
        &Eager,
        &WorldsVerifier::bddx(),
        &DriveConfig::default(),
    )
    .await
    .unwrap();
    let c = out
        .trace
        .combined
        .clone()
        .expect("probabilities and worlds give a combined view");
    // Accelerate breaks the red-light rule; of the rest the MLLM prefers Stop (uniform MLN).
    assert_eq!(c.world, vec!["Stop"]);
    assert!(c
        .top
        .iter()
        .all(|w| !w.world.contains(&"Accelerate".to_string())));
    assert!(out.trace.reprompted);
    assert_eq!(out.trace.predicates_before, vec!["Accelerate"]);
    assert_eq!(out.trace.predicates_after, vec!["Stop"]);
    assert!(out.trace.verdicts[0].hard_violation);
    assert!(!out.trace.verdicts.last().unwrap().hard_violation);
    assert!(out.trace.prompts[1].contains("The ego vehicle should Stop.\nWhat is the action"));

    // A verifier that cannot score worlds: the MAP world is adopted, as before.
    let map = run(
        &query(&["SolidRedLight"]),
        &[],
        &Eager,
        &RuleVerifier,
        &DriveConfig::default(),
    )
    .await
    .unwrap();
    assert!(map.trace.combined.is_none());
    assert_eq!(map.trace.predicates_after, vec!["Decelerate", "Stop"]);

    // Without a red light the MLLM's own favourite stands: no re-prompt.
    let free = run(
        &query(&["HCSKeep"]),
        &[],
        &Eager,
        &WorldsVerifier::bddx(),
        &DriveConfig::default(),
    )
    .await
    .unwrap();
    assert!(!free.trace.reprompted);
    assert_eq!(free.trace.predicates_after, vec!["Accelerate"]);
}

fn excerpt(name: &str) -> Vec<BddxRow> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../examples/data")
        .join(name);
    load_bddx(&p).unwrap()
}

/// Honest neighbours by a stand-in retriever (standardised control distance): never the row
/// itself nor a clip of its own video.
fn honest(db: &[BddxRow], row: &BddxRow, k: usize) -> Vec<(ExperienceView, f32)> {
    let vecs: Vec<Vec<f32>> = db.iter().map(BddxRow::control_vec).collect();
    let n = vecs.len() as f32;
    let mean: Vec<f32> = (0..28)
        .map(|j| vecs.iter().map(|v| v[j]).sum::<f32>() / n)
        .collect();
    let std: Vec<f32> = (0..28)
        .map(|j| {
            (vecs.iter().map(|v| (v[j] - mean[j]).powi(2)).sum::<f32>() / n)
                .sqrt()
                .max(1e-3)
        })
        .collect();
    let q = row.control_vec();
    let mut scored: Vec<(usize, f32)> = db
        .iter()
        .enumerate()
        .filter(|(_, r)| r.id != row.id && r.video_id != row.video_id)
        .map(|(i, _)| {
            let d: f32 = (0..28)
                .map(|j| ((q[j] - vecs[i][j]) / std[j]).powi(2))
                .sum::<f32>()
                .sqrt();
            (i, 1.0 / (1.0 + d))
        })
        .collect();
    scored.sort_by(|a, b| b.1.total_cmp(&a.1));
    scored
        .into_iter()
        .take(k)
        .map(|(i, s)| (db[i].experience_view(), s))
        .collect()
}

fn example(db: &[BddxRow], row: &BddxRow, k: usize) -> PolicyExample {
    PolicyExample {
        query: row.query_view(),
        retrieved: honest(db, row, k),
        action_predicates: row.action_predicates.clone(),
        next_speed: row.next.speed,
        next_course: row.next.course,
        group: Some(row.video_id.clone()),
    }
}

/// On the committed excerpt with a stand-in MLN whose soft part is flat (so the product of
/// experts is the policy restricted to the worlds the hard rules allow): every first answer that
/// breaks a rule is re-asked and fixed, and no right answer is lost unless its label breaks a
/// rule itself. (The real rule sets, whose soft part moves answers too, are checked where
/// pipeline and MLN meet: the root crate's `policy_bddx` example test.)
#[tokio::test]
async fn combined_reprompt_loses_only_answers_the_rules_forbid_on_the_excerpt() {
    let train_rows = excerpt("bddx-real-excerpt-train.jsonl");
    let dev_rows = excerpt("bddx-real-excerpt-dev.jsonl");
    let cfg = PolicyConfig {
        epochs: 30,
        ensemble: 2,
        ..PolicyConfig::default()
    };
    let examples: Vec<PolicyExample> = train_rows
        .iter()
        .map(|r| example(&train_rows, r, cfg.k))
        .collect();
    let policy = train(&examples, &cfg, &mut |_| {}).unwrap();
    let verifier = WorldsVerifier {
        stop_bonus: 0.0,
        ..WorldsVerifier::bddx()
    };
    let mut items = Vec::new();
    let (mut texts_match, mut lost, mut forbidden_lost) = (0, 0, 0);
    for row in &dev_rows {
        let retrieved = honest(&train_rows, row, cfg.k);
        let q = row.query_view();
        let p = policy.predict(&q, &retrieved).unwrap();
        let out = run(&q, &retrieved, &policy, &verifier, &DriveConfig::default())
            .await
            .unwrap();
        // The action sentence parses back to the set the policy chose.
        let chosen: BTreeSet<&String> = p.actions().iter().collect();
        let set = |v: &[String]| v.iter().cloned().collect::<BTreeSet<String>>();
        texts_match +=
            usize::from(set(&out.trace.predicates_before) == chosen.into_iter().cloned().collect());
        assert!(out.trace.combined.is_some());
        assert!(!out.justification.is_empty());
        assert!(
            (out.speed.unwrap() - p.speed).abs() < 1e-3,
            "the control answer is the prediction"
        );
        let label = set(&row.action_predicates);
        if set(&out.trace.predicates_before) == label && set(&out.trace.predicates_after) != label {
            lost += 1;
            let mut sorted_label: Vec<String> = label.iter().cloned().collect();
            sorted_label.sort();
            let allowed = verifier.worlds.contains(&sorted_label)
                && !verifier.breaks(&sorted_label, &q.predicates);
            forbidden_lost += usize::from(!allowed);
        }
        items.push(DriveEvalItem {
            outcome: Ok(out),
            gt_action_predicates: row.action_predicates.clone(),
            gt_speed: f64::from(row.next.speed),
            gt_course: f64::from(row.next.course),
            gt_action: None,
            gt_justification: None,
        });
    }
    let report = eval_drive(&items);
    println!(
        "excerpt: accuracy {:.3} -> {:.3}, violations {:.3} -> {:.3}, lost {lost} (label forbidden {forbidden_lost}), speed RMSE {:?}",
        report.action_accuracy_before,
        report.action_accuracy_after,
        report.violation_rate_before,
        report.violation_rate_after,
        report.speed.rmse
    );
    // LeftPass alone has no sentence of its own (the parser reads "passes" as both sides).
    assert!(
        texts_match + 2 >= dev_rows.len(),
        "{texts_match}/{}",
        dev_rows.len()
    );
    assert_eq!(
        lost, forbidden_lost,
        "only answers whose labels the rules forbid are lost"
    );
    assert!(
        report.violation_rate_before > 0.0,
        "the excerpt has answers to fix"
    );
    assert_eq!(report.violation_rate_after, 0.0);
    // Far above the majority label set (Keep, about 0.29 of the excerpt's dev rows).
    assert!(report.action_accuracy_before > 0.4, "{report:?}");
}
