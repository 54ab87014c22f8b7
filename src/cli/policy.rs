//! `safeauto-db train-policy`: train a collection's learned policy.

use clap::Args;
use serde_json::json;

use safeauto_pipeline::policy::TrainProgress;

use super::drive::{chain, retriever};
use super::{emit, to_json, CliError, DataDir, JsonFlag, Progress};

/// `safeauto-db train-policy` flags (the defaults are the policy's, chosen on folds of
/// bddx-real train).
#[derive(Args, Debug)]
pub struct TrainPolicyArgs {
    #[command(flatten)]
    data: DataDir,
    /// Collection name.
    #[arg(long)]
    collection: String,
    /// Retrieved experiences the policy reads.
    #[arg(long)]
    k: Option<usize>,
    /// Training epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Networks per head, averaged.
    #[arg(long)]
    ensemble: Option<usize>,
    /// Seed of initialisation and batching.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    json: JsonFlag,
}

/// `safeauto-db train-policy`: train the learned policy on a collection and save it in the
/// collection's models directory.
pub fn train_policy(a: TrainPolicyArgs) -> Result<(), CliError> {
    let svc = crate::data::open(&a.data.data)?;
    let retriever = retriever(&svc, &a.collection)?;
    // The REST request's ranges, so both front ends accept the same settings.
    let config = safeauto_drive::PolicyTrainRequest {
        k: a.k,
        epochs: a.epochs,
        ensemble: a.ensemble,
        hidden: None,
        seed: Some(a.seed),
    }
    .config()
    .map_err(|e| CliError::Input(format!("--{}: {}", e.field, e.message)))?;
    let t0 = std::time::Instant::now();
    let bar = Progress::new(0, "neighbours");
    let family = safeauto_drive::drive::supported(retriever.collection.schema())?;
    let networks = safeauto_drive::policy_networks(family, &config);
    let mut stage = 0;
    // Nothing cancels a command-line run but the process ending.
    let never = std::sync::atomic::AtomicBool::new(false);
    let r = safeauto_drive::train_policy(
        &retriever,
        &config,
        &mut |p| match p {
            safeauto_drive::PolicyTrainProgress::Retrieve { done, total } => {
                bar.length(total as u64);
                bar.set(done as u64);
            }
            safeauto_drive::PolicyTrainProgress::Train(TrainProgress::Epoch { .. })
            | safeauto_drive::PolicyTrainProgress::CrossFit {
                progress: TrainProgress::Epoch { .. },
                ..
            } => {
                if stage == 0 {
                    stage = 1;
                    bar.message("train".into());
                    bar.length(networks as u64);
                    bar.set(0);
                }
                bar.inc(1);
            }
            _ => {}
        },
        &never,
    )
    .map_err(|e| CliError::Input(chain(&e)))?;
    bar.finish();
    let seconds = t0.elapsed().as_secs_f64();
    let mut report = to_json(&r);
    report["seconds"] = json!(seconds);
    emit(a.json.json, &report, || {
        let learned = match &r.train {
            safeauto_drive::PolicyTrainSummary::Bddx(t) => {
                let weights: Vec<String> = r
                    .mln_weights
                    .iter()
                    .map(|(rules, c)| format!("{rules} {}", c.weight))
                    .collect();
                format!(
                    "{} action sets, MLN weight {}",
                    t.classes,
                    weights.join(", ")
                )
            }
            safeauto_drive::PolicyTrainSummary::DriveLm(t) => format!(
                "{} behaviours, held-out accuracy {}",
                t.classes,
                t.cv_accuracy.map_or("-".into(), |a| format!("{a:.3}"))
            ),
        };
        format!(
            "trained {} on {} experiences of {:?} ({} skipped) in {seconds:.1}s: {learned}; saved {}",
            r.policy,
            r.rows,
            r.collection,
            r.skipped,
            r.path.display()
        )
    });
    Ok(())
}
