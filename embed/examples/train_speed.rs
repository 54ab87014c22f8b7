//! Training throughput: one epoch of the BDD-X-shaped projector with video on 16,384 synthetic rows
//! at batch 2048 (8 steps), for the fused path (the default), candle's autograd (the reference)
//! and the PyTorch peer `benches/torch/train_speed.py`, all in the same run, as ratios (> 1 means
//! ours is faster). Each repeat runs the three one after the other, so a busy machine slows all
//! three alike; the report gives every repeat, the median and the spread, and the load average
//! before and after.
//!
//! ```text
//! cargo run --release -p safeauto-embed --example train_speed -- [--json] [--rows 16384]
//!     [--repeats 3] [--python /work/venvs/torch/bin/python] [--only fused|candle]
//! ```
//! The peer runs with `--python` (else `SAFEAUTO_TORCH_PYTHON`, else
//! `/work/venvs/torch/bin/python`) and the same thread count as rayon; without it only our two
//! paths are timed. Each figure is the second epoch's: the first pays for allocation warm-up.

use std::error::Error;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::AtomicBool;

use rand::prelude::*;
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;
use safeauto_embed::synth::{generate, SynthConfig};
use safeauto_embed::{train_with, Backend, ProjectorConfig, TrainConfig, TrainTargets};

const BATCH: usize = 2048;

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

/// Median, minimum and maximum.
fn spread(v: &[f64]) -> serde_json::Value {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return serde_json::Value::Null;
    }
    let mid = s.len() / 2;
    let median = if s.len() % 2 == 1 {
        s[mid]
    } else {
        (s[mid - 1] + s[mid]) / 2.0
    };
    serde_json::json!({"median": median, "min": s[0], "max": s[s.len() - 1], "all": v})
}

fn torch(python: &str, rows: usize, threads: usize) -> Result<serde_json::Value, Box<dyn Error>> {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../benches/torch/train_speed.py");
    let out = Command::new(python)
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
    Ok(serde_json::from_slice(&out.stdout)?)
}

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
    let repeats: usize = opt("--repeats")
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(1);
    let only = opt("--only");
    let backends: Vec<Backend> = match only.as_deref() {
        None => vec![Backend::Fused, Backend::Candle],
        Some("fused") => vec![Backend::Fused],
        Some("candle") => vec![Backend::Candle],
        Some(o) => return Err(format!("--only {o}: expected fused or candle").into()),
    };
    let python = opt("--python")
        .or_else(|| std::env::var("SAFEAUTO_TORCH_PYTHON").ok())
        .unwrap_or("/work/venvs/torch/bin/python".into());
    let with_torch = only.is_none() && Path::new(&python).is_file();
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
        batch_size: BATCH,
        ..TrainConfig::default()
    };
    let targets = TrainTargets {
        predicate_rows: None,
        text: &text,
        text_encoder: "random",
        labels: None,
    };
    let load_before = load();
    let (mut fused, mut candle, mut peer) = (Vec::new(), Vec::new(), Vec::new());
    let mut peer_name = serde_json::Value::Null;
    for _ in 0..repeats {
        for &b in &backends {
            let mut per_epoch = Vec::new();
            train_with(
                b,
                &data.inputs,
                &targets,
                &pcfg,
                &tcfg,
                &mut |e| per_epoch.push(e.examples_per_s),
                &AtomicBool::new(false),
            )?;
            let last = per_epoch.last().copied().unwrap_or(f64::NAN);
            match b {
                Backend::Fused => fused.push(last),
                Backend::Candle => candle.push(last),
            }
        }
        if with_torch {
            let p = torch(&python, rows, threads)?;
            peer.push(p["examples_per_s"].as_f64().unwrap_or(f64::NAN));
            peer_name = p["peer"].clone();
        }
    }
    let ratio =
        |a: &[f64], b: &[f64]| -> Vec<f64> { a.iter().zip(b).map(|(a, b)| a / b).collect() };
    let report = serde_json::json!({
        "rows": rows, "batch": BATCH, "threads": threads, "repeats": repeats,
        "load_before": load_before, "load_after": load(),
        "fused_examples_per_s": spread(&fused),
        "candle_examples_per_s": spread(&candle),
        "torch_examples_per_s": spread(&peer),
        "peer": peer_name,
        "ratio_fused_over_torch": spread(&ratio(&fused, &peer)),
        "ratio_candle_over_torch": spread(&ratio(&candle, &peer)),
        "ratio_fused_over_candle": spread(&ratio(&fused, &candle)),
    });
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    let med = |k: &str| report[k]["median"].as_f64().unwrap_or(f64::NAN);
    println!(
        "second epoch of {rows} rows, batch {BATCH}, {threads} threads, {repeats} repeat(s); load {} -> {}",
        report["load_before"].as_str().unwrap_or(""),
        report["load_after"].as_str().unwrap_or("")
    );
    println!("fused:  {:.0} examples/s", med("fused_examples_per_s"));
    println!("candle: {:.0} examples/s", med("candle_examples_per_s"));
    if with_torch {
        println!("torch:  {:.0} examples/s", med("torch_examples_per_s"));
        println!(
            "ratios (median): fused/torch {:.2}, candle/torch {:.2}, fused/candle {:.2}",
            med("ratio_fused_over_torch"),
            med("ratio_candle_over_torch"),
            med("ratio_fused_over_candle")
        );
    } else {
        println!(
            "torch: not run (no {python}); fused/candle {:.2}",
            med("ratio_fused_over_candle")
        );
    }
    Ok(())
}
