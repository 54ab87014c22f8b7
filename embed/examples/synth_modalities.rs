//! Synthetic data with video and a known latent (see `safeauto_embed::synth`): each modality the
//! projector uses should add to gain@k. Database 2,048 rows, 512 queries, TF-IDF targets.
//!
//! ```text
//! cargo run --release -p safeauto-embed --example synth_modalities -- [--json]
//! ```

use std::error::Error;
use std::sync::atomic::AtomicBool;

use safeauto_embed::synth::{generate, SynthConfig};
use safeauto_embed::{
    evaluate, train, EvalSet, ProjectorConfig, TextEncoder, TfIdf, TrainConfig, TrainTargets,
};

fn main() -> Result<(), Box<dyn Error>> {
    let json = std::env::args().any(|a| a == "--json");
    let shape = ProjectorConfig::bddx();
    let db = generate(
        &SynthConfig {
            n: 2048,
            seed: 1,
            ..SynthConfig::default()
        },
        &shape,
    );
    let q = generate(
        &SynthConfig {
            n: 512,
            seed: 2,
            ..SynthConfig::default()
        },
        &shape,
    );
    let dbt: Vec<&str> = db.texts.iter().map(String::as_str).collect();
    let qt: Vec<&str> = q.texts.iter().map(String::as_str).collect();
    let tfidf = TfIdf::fit(&dbt)?;
    let (db_text, q_text) = (tfidf.encode(&dbt)?, tfidf.encode(&qt)?);
    let tcfg = TrainConfig {
        epochs: 30,
        batch_size: 256,
        ..TrainConfig::default()
    };
    let variants = [
        ("control", false, true, false),
        ("predicates", false, false, true),
        ("video", true, false, false),
        ("control+predicates", false, true, true),
        ("control+predicates+video", true, true, true),
    ];
    let mut rows = Vec::new();
    for (name, v, c, p) in variants {
        let pcfg = ProjectorConfig {
            use_video: v,
            use_control: c,
            use_predicates: p,
            ..shape.clone()
        };
        let targets = TrainTargets {
            predicate_rows: None,
            text: &db_text,
            text_encoder: "tfidf",
            labels: None,
        };
        let (proj, s) = train(
            &db.inputs,
            &targets,
            &pcfg,
            &tcfg,
            &mut |_| {},
            &AtomicBool::new(false),
        )?;
        let (de, qe) = (proj.embed(&db.inputs)?, proj.embed(&q.inputs)?);
        let r = evaluate(
            &EvalSet {
                emb: &qe,
                text: &q_text,
                labels: &q.labels,
            },
            &EvalSet {
                emb: &de,
                text: &db_text,
                labels: &db.labels,
            },
            proj.dim(),
            2,
            &|_, _| false,
        )?;
        if !json {
            println!(
                "{name:<26} act@1 {:.3}  gain@1 {:.3}  gain@2 {:.3}  ({:.1} s)",
                r.act_at_1, r.at[0].gain, r.at[1].gain, s.seconds
            );
        }
        rows.push(serde_json::json!({"variant": name, "report": r, "train_seconds": s.seconds}));
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    }
    Ok(())
}
