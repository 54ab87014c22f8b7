//! Verify / infer latency of the BDD-X MLN (76 worlds), compiled bitset evaluation against a
//! naive peer in the same run: the same posterior computed by walking each formula's syntax tree
//! once per world (what a straightforward implementation does).
//!
//! `cargo bench -p safeauto-mln --bench mln_verify`

use std::hint::black_box;
use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use safeauto_mln::syntax::Formula;
use safeauto_mln::{Engine, Evidence};

fn load(rules: &str, weights: &str) -> Engine {
    let s = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../schemas");
    Engine::from_files(
        &s.join(rules),
        Some(&s.join("bddx.worlds")),
        Some(&s.join(weights)),
        true,
    )
    .expect("shipped BDD-X files load")
    .0
}

fn eval(f: &Formula, truth: &dyn Fn(&str) -> bool) -> bool {
    match f {
        Formula::Atom { name, .. } => truth(name),
        Formula::Not(a) => !eval(a, truth),
        Formula::And(v) => v.iter().all(|g| eval(g, truth)),
        Formula::Or(v) => v.iter().any(|g| eval(g, truth)),
        Formula::Imp(a, b) => !eval(a, truth) || eval(b, truth),
        Formula::Iff(a, b) => eval(a, truth) == eval(b, truth),
    }
}

/// The peer: per world, per formula, a tree walk with name lookups; returns the MAP world index.
fn naive_map(e: &Engine, worlds: &[Vec<String>], weights: &[f64], observed: &[String]) -> usize {
    let mut best = (f64::NEG_INFINITY, 0);
    let mut scores = Vec::with_capacity(worlds.len());
    for (k, w) in worlds.iter().enumerate() {
        let truth = |n: &str| w.iter().any(|a| a == n) || observed.iter().any(|o| o == n);
        let mut score = 0.0;
        let mut ok = true;
        let mut soft = weights.iter();
        for f in &e.program().formulas {
            let sat = eval(&f.formula, &truth);
            match f.weight {
                None => ok &= sat,
                Some(_) => {
                    let w = soft.next().copied().unwrap_or(0.0);
                    if sat {
                        score += w;
                    }
                }
            }
        }
        scores.push(if ok { score } else { f64::NEG_INFINITY });
        if ok && score > best.0 {
            best = (score, k);
        }
    }
    let z: f64 = scores.iter().map(|s| (s - best.0).exp()).sum();
    black_box(z);
    best.1
}

fn bench(c: &mut Criterion) {
    let paper = load("bddx.mln", "bddx.weights");
    let improved = load("bddx-improved.mln", "bddx-improved.weights");
    let preds: Vec<String> = ["SolidRedLight", "HCSDecelerate", "HCSStraight"]
        .map(String::from)
        .to_vec();
    let mllm = vec!["Accelerate".to_string()];
    let mut observed = preds.clone();
    observed.push("MLLMAccelerate".into());
    let ev = Evidence::from_true_names(&observed);

    // Same answer from both before timing them.
    let worlds = paper.world_names();
    let weights = paper.soft_weights();
    let k = naive_map(&paper, &worlds, &weights, &observed);
    assert_eq!(worlds[k], paper.infer(&ev).expect("infer").map_world);

    let mut g = c.benchmark_group("bddx");
    g.bench_function("verify_paper_rules", |b| {
        b.iter(|| {
            paper
                .verify(black_box(&mllm), black_box(&preds))
                .expect("verify")
        })
    });
    g.bench_function("verify_improved_rules", |b| {
        b.iter(|| {
            improved
                .verify(black_box(&mllm), black_box(&preds))
                .expect("verify")
        })
    });
    g.bench_function("infer_paper_rules", |b| {
        b.iter(|| paper.infer(black_box(&ev)).expect("infer"))
    });
    g.bench_function("naive_tree_walk_map_paper_rules", |b| {
        b.iter(|| naive_map(&paper, &worlds, &weights, black_box(&observed)))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
