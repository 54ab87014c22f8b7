//! The built-in retrieval policy as a baseline on bddx-real dev, with a stand-in retriever:
//! K nearest training experiences by standardised control signals (the service retrieves with
//! the trained projector instead). No MLN lives in this crate, so the verifier here passes every
//! answer through: the report's action accuracy and control metrics are the policy's own, and
//! its violation rates are 0 by construction (the lead's MLN wiring measures them).
//!
//! `cargo run --release -p safeauto-pipeline --example retrieval_baseline -- [--k 2] [--best] [--data DIR]`

use std::path::PathBuf;

use safeauto_pipeline::dataset::{load_bddx, BddxRow};
use safeauto_pipeline::drive::run;
use safeauto_pipeline::eval::{drive as eval_drive, DriveEvalItem};
use safeauto_pipeline::mllm::VoteMode;
use safeauto_pipeline::{ActionVerifier, DriveConfig, RetrievalPolicy, Verification, VerifyError};

struct PassThrough;

impl ActionVerifier for PassThrough {
    fn verify(&self, actions: &[String], _: &[String]) -> Result<Verification, VerifyError> {
        Ok(Verification {
            consistent: true,
            map_world: actions.to_vec(),
            map_probability: 1.0,
            mllm_world_probability: Some(1.0),
            violated_rules: vec![],
            hard_violation: false,
            suggestion: String::new(),
        })
    }
}

fn standardise(train: &[BddxRow]) -> impl Fn(&BddxRow) -> Vec<f32> {
    let n = train.len() as f32;
    let vecs: Vec<Vec<f32>> = train.iter().map(BddxRow::control_vec).collect();
    let mean: Vec<f32> = (0..28)
        .map(|k| vecs.iter().map(|v| v[k]).sum::<f32>() / n)
        .collect();
    let std: Vec<f32> = (0..28)
        .map(|k| {
            (vecs.iter().map(|v| (v[k] - mean[k]).powi(2)).sum::<f32>() / n)
                .sqrt()
                .max(1e-3)
        })
        .collect();
    move |r: &BddxRow| {
        r.control_vec()
            .iter()
            .enumerate()
            .map(|(k, x)| (x - mean[k]) / std[k])
            .collect()
    }
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let mut k = 2usize;
    let mut mode = VoteMode::WeightedVote;
    let mut data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/bddx-real");
    while let Some(a) = args.next() {
        match a.as_str() {
            "--k" => k = args.next().ok_or("--k needs a value")?.parse()?,
            "--best" => mode = VoteMode::BestNeighbour,
            "--data" => data = PathBuf::from(args.next().ok_or("--data needs a value")?),
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    let train = load_bddx(&data.join("train.jsonl"))?;
    let dev = load_bddx(&data.join("dev.jsonl"))?;
    let z = standardise(&train);
    let train_z: Vec<Vec<f32>> = train.iter().map(&z).collect();
    let policy = RetrievalPolicy::new(mode);
    let cfg = DriveConfig::default();
    let mut items = Vec::with_capacity(dev.len());
    for row in &dev {
        let q = z(row);
        let mut scored: Vec<(usize, f32)> = train_z
            .iter()
            .enumerate()
            .map(|(i, t)| {
                (
                    i,
                    1.0 / (1.0
                        + q.iter()
                            .zip(t)
                            .map(|(a, b)| (a - b).powi(2))
                            .sum::<f32>()
                            .sqrt()),
                )
            })
            .collect();
        scored.sort_by(|a, b| b.1.total_cmp(&a.1));
        let retrieved: Vec<_> = scored[..k.min(scored.len())]
            .iter()
            .map(|&(i, s)| (train[i].experience_view(), s))
            .collect();
        let outcome = run(&row.query_view(), &retrieved, &policy, &PassThrough, &cfg).await;
        items.push(DriveEvalItem {
            outcome,
            gt_action_predicates: row.action_predicates.clone(),
            gt_speed: f64::from(row.next.speed),
            gt_course: f64::from(row.next.course),
            gt_action: Some(row.action.clone()),
            gt_justification: Some(row.justification.clone()),
        });
    }
    let report = eval_drive(&items);
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({"k": k, "mode": mode, "report": report}))?
    );
    Ok(())
}
