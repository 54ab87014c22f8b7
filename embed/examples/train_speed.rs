//! Training throughput: one epoch of the BDD-X-shaped projector with video on 16,384 synthetic rows
//! at batch 2048 (8 steps), candle vs the PyTorch peer `benches/torch/train_speed.py` in the same
//! run, as a ratio (> 1 means candle is faster).
//!
//! ```text
//! cargo run --release -p safeauto-embed --example train_speed -- [--json] [--rows 16384]
//! ```
//! The peer runs with `SAFEAUTO_TORCH_PYTHON` (default `/work/venvs/torch/bin/python`) and the same
//! thread count as rayon; without it only the candle number is printed.

use std::error::Error;
use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::AtomicBool;

use rand::prelude::*;
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;
use safeauto_embed::synth::{generate, SynthConfig};
use safeauto_embed::{train, ProjectorConfig, TrainConfig, TrainTargets};

fn main() -> Result<(), Box<dyn Error>> {
    safeauto_embed::keep_freed_memory();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let opt = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let json = args.iter().any(|a| a == "--json");
    let rows: usize = opt("--rows")
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(16384);
    let threads = rayon::current_num_threads();
    let pcfg = ProjectorConfig::bddx();
    let data = generate(
        &SynthConfig {
            n: rows,
            ..SynthConfig::default()
        },
        &pcfg,
    );
    // Random unit 384-d text targets, as in the peer script (cost does not depend on the values).
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(11);
    let mut text: Vec<f32> = (0..rows * 384)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect();
    for r in text.chunks_mut(384) {
        let n = r.iter().map(|x| x * x).sum::<f32>().sqrt();
        r.iter_mut().for_each(|x| *x /= n);
    }
    let tcfg = TrainConfig {
        epochs: 2,
        batch_size: 2048,
        ..TrainConfig::default()
    };
    let targets = TrainTargets {
        predicate_rows: None,
        text: &text,
        text_encoder: "random",
        labels: None,
    };
    let mut per_epoch = Vec::new();
    train(
        &data.inputs,
        &targets,
        &pcfg,
        &tcfg,
        &mut |e| per_epoch.push(e.examples_per_s),
        &AtomicBool::new(false),
    )?;
    // The second epoch: the first pays for allocation warm-up.
    let candle = per_epoch.last().copied().unwrap_or(f64::NAN);
    let python =
        std::env::var("SAFEAUTO_TORCH_PYTHON").unwrap_or("/work/venvs/torch/bin/python".into());
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../benches/torch/train_speed.py");
    let peer: Option<serde_json::Value> = if std::path::Path::new(&python).is_file() {
        let out = Command::new(&python)
            .arg(&script)
            .args([
                "--rows",
                &rows.to_string(),
                "--threads",
                &threads.to_string(),
            ])
            .output()?;
        if !out.status.success() {
            return Err(format!(
                "{python} {}: {}",
                script.display(),
                String::from_utf8_lossy(&out.stderr)
            )
            .into());
        }
        Some(serde_json::from_slice(&out.stdout)?)
    } else {
        None
    };
    let torch = peer.as_ref().and_then(|p| p["examples_per_s"].as_f64());
    let ratio = torch.map(|t| candle / t);
    let report = serde_json::json!({
        "rows": rows, "batch": 2048, "threads": threads,
        "candle_examples_per_s": candle, "candle_epoch_seconds": (rows / 2048 * 2048) as f64 / candle,
        "peer": peer, "ratio_candle_over_torch": ratio,
    });
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("one epoch, {rows} rows, batch 2048, {threads} threads");
        println!(
            "candle: {candle:.0} examples/s ({:.2} s/epoch)",
            (rows / 2048 * 2048) as f64 / candle
        );
        match (torch, ratio) {
            (Some(t), Some(r)) => println!("torch:  {t:.0} examples/s\nratio candle/torch: {r:.2}"),
            _ => println!("torch: not run (no {python})"),
        }
    }
    Ok(())
}
