//! PDCE vs plain CE (the same function at sigma 0) on a decoder-sized batch, forward + backward,
//! and the BDD-X action parsers' throughput (rules alone and combined with the classifier). `cargo bench -p safeauto-pipeline --bench pipeline_pdce`

use std::hint::black_box;

use candle_core::{Device, Tensor, Var};
use criterion::{criterion_group, criterion_main, Criterion};
use safeauto_pipeline::parser::{bddx_actions, bddx_rule_actions};
use safeauto_pipeline::pdce::{loss_batch, DigitVocab};

const VOCAB: DigitVocab = DigitVocab {
    digits: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9],
    dot: 10,
};

fn pdce_vs_ce(c: &mut Criterion) {
    // 64 sequences of "dd.ddd" (6 tokens) over an 11-token vocabulary, as in the experiment.
    let targets: Vec<u32> = (0..64u32)
        .flat_map(|i| [i % 3, i % 10, 10, (i * 7) % 10, (i * 3) % 10, i % 7])
        .collect();
    let logits =
        Var::from_tensor(&Tensor::randn(0f32, 1.0, (targets.len(), 11), &Device::Cpu).unwrap())
            .unwrap();
    let mut g = c.benchmark_group("pdce_loss_fwd_bwd_384x11");
    for (name, sigma) in [("ce", 0.0), ("pdce_sigma_0.35", 0.35)] {
        g.bench_function(name, |b| {
            b.iter(|| {
                let l = loss_batch(logits.as_tensor(), &targets, 6, &VOCAB, sigma, true).unwrap();
                black_box(l.backward().unwrap());
            })
        });
    }
    g.finish();
}

fn parser(c: &mut Criterion) {
    let texts = [
        "The car slows down to a stop",
        "The car merges left and comes to a stop",
        "The car is driving forward slowly",
        "The car accelerates and turns right",
        "The car is stopped at an intersection",
        "The car pulls into the right lane",
    ];
    // The combined parser (rules + compiled-in classifier) next to the rules alone.
    let mut g = c.benchmark_group("bddx_actions_6_texts");
    for (name, parse) in [
        ("combined", bddx_actions as fn(&str) -> _),
        ("rules", bddx_rule_actions),
    ] {
        g.bench_function(name, |b| {
            b.iter(|| {
                texts
                    .iter()
                    .map(|t| parse(black_box(t)).len())
                    .sum::<usize>()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, pdce_vs_ce, parser);
criterion_main!(benches);
