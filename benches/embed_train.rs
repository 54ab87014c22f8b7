//! Criterion: one training epoch of the BDD-X-shaped projector (with video) on 16,384 synthetic
//! rows at batch 2048, with the fused path (the default) and candle's autograd (the reference).
//! The PyTorch comparison is `--example train_speed` (it needs a venv).

use std::sync::atomic::AtomicBool;

use criterion::{criterion_group, criterion_main, Criterion};
use safeauto_embed::synth::{generate, SynthConfig};
use safeauto_embed::{
    train_with, Backend, ProjectorConfig, TextEncoder, TfIdf, TrainConfig, TrainTargets,
};

fn epoch(c: &mut Criterion) {
    let pcfg = ProjectorConfig::bddx();
    let data = generate(
        &SynthConfig {
            n: 16384,
            ..SynthConfig::default()
        },
        &pcfg,
    );
    let texts: Vec<&str> = data.texts.iter().map(String::as_str).collect();
    let text = TfIdf::fit(&texts)
        .and_then(|t| t.encode(&texts))
        .expect("synthetic texts encode");
    let tcfg = TrainConfig {
        epochs: 1,
        batch_size: 2048,
        ..TrainConfig::default()
    };
    let targets = TrainTargets {
        predicate_rows: None,
        text: &text,
        text_encoder: "tfidf",
        labels: None,
    };
    let mut g = c.benchmark_group("embed_train");
    g.sample_size(10);
    for (name, backend) in [
        ("epoch_16384x2048_video_fused", Backend::Fused),
        ("epoch_16384x2048_video_candle", Backend::Candle),
    ] {
        g.bench_function(name, |b| {
            b.iter(|| {
                train_with(
                    backend,
                    &data.inputs,
                    &targets,
                    &pcfg,
                    &tcfg,
                    &mut |_| {},
                    &AtomicBool::new(false),
                )
                .expect("training runs")
            })
        });
    }
    g.finish();
}

criterion_group!(benches, epoch);
criterion_main!(benches);
