//! PDCE vs CE on bddx-real, next to the kinematic baseline.
//!
//! `cargo run --release -p safeauto-bench --example pdce -- [--json] [--plot out.svg]
//!  [--epochs N] [--seed S] [--paper-weights] [--data DIR]`

use std::path::PathBuf;

use safeauto_bench::pdce::{load_rows, plot_distribution, run, ExperimentConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let mut json = false;
    let mut plot: Option<PathBuf> = None;
    let mut cfg = ExperimentConfig::default();
    let mut data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/bddx-real");
    while let Some(a) = args.next() {
        let mut value = |name: &str| args.next().ok_or(format!("{name} needs a value"));
        match a.as_str() {
            "--json" => json = true,
            "--plot" => plot = Some(PathBuf::from(value("--plot")?)),
            "--epochs" => cfg.epochs = value("--epochs")?.parse()?,
            "--seed" => cfg.seed = value("--seed")?.parse()?,
            "--data" => data = PathBuf::from(value("--data")?),
            "--paper-weights" => cfg.compat = false,
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    let train = load_rows(&data.join("train.jsonl"))?;
    let dev = load_rows(&data.join("dev.jsonl"))?;
    let report = run(&train, &dev, &cfg, &mut |p| {
        if p.epoch % 10 == 0 || p.epoch == p.epochs {
            eprintln!(
                "{} epoch {}/{} loss {:.4}",
                p.model, p.epoch, p.epochs, p.loss
            );
        }
    })?;
    if let Some(path) = &plot {
        plot_distribution(&report.distribution, path)?;
    }
    if json {
        let mut v = serde_json::to_value(&report)?;
        // The raw samples are for the plot; keep the JSON readable.
        v["distribution"]["ce"] = serde_json::json!(report.distribution.ce.len());
        v["distribution"]["pdce"] = serde_json::json!(report.distribution.pdce.len());
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let fmt = |m: &safeauto_pipeline::eval::SignalMetrics| {
            let a: Vec<String> = m
                .a_delta
                .iter()
                .map(|(d, p)| format!("A{d}={p:.1}"))
                .collect();
            format!("RMSE {:.3}  {}", m.rmse.unwrap_or(f64::NAN), a.join(" "))
        };
        println!("dev rows {} (train {})", report.dev_rows, report.train_rows);
        println!("kinematic speed  {}", fmt(&report.kinematic_speed));
        println!("CE speed         {}", fmt(&report.ce.speed));
        println!("PDCE speed       {}", fmt(&report.pdce.speed));
        println!("kinematic course {}", fmt(&report.kinematic_course));
        println!(
            "PDCE/CE RMSE ratio {:.3}",
            report.pdce_over_ce_rmse.unwrap_or(f64::NAN)
        );
    }
    Ok(())
}
