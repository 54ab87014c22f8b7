//! Reading one BDD-X-shaped experience (1024-d video, 28 control values, a payload) from its JSON
//! text: the fast way (no path tracking) against the tracked parse as the peer in the same run,
//! both followed by validation. Also what serde_json takes only to skip over the row as a
//! `RawValue`: about as long as parsing it, which is why ingest cuts an array body into rows
//! itself.
//!
//! `cargo bench -p safeauto-storage --bench experience_decode`

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use safeauto_storage::experience::{draft_fast, draft_tracked, validate};
use safeauto_storage::Schema;
use serde_json::{json, value::RawValue};

/// A row as a client writes it: f32 values widened to f64 by serde_json, as the bench client does.
fn row(i: usize) -> String {
    let f = |k: usize| ((i * 7919 + k) as f32 * 0.001).sin();
    let video: Vec<f32> = (0..1024).map(f).collect();
    let control: Vec<f32> = (0..28).map(|k| f(k + 5000) * 10.0).collect();
    let hist: Vec<f64> = (0..7).map(|k| f(k + 6000) as f64).collect();
    json!({
        "id": format!("b-{i}"),
        "video": video,
        "control": control,
        "predicates": ["HCSKeep", "HCSStraight"],
        "text": "The car drives forward because the road is clear.",
        "payload": {"clip": format!("v-{i}_01"), "video_id": format!("v-{i}"), "split": "synth",
                    "action": "The car drives forward", "justification": "the road is clear",
                    "next": {"speed": 3.5, "course": 0.0},
                    "control": {"speed": hist, "curvature": hist, "acceleration": hist, "course": hist}},
    })
    .to_string()
}

fn bench(c: &mut Criterion) {
    let schema = Schema::builtin("bddx").expect("the built-in schema loads");
    let rows: Vec<String> = (0..64).map(row).collect();
    let bytes: usize = rows.iter().map(String::len).sum();
    let mut g = c.benchmark_group("experience_decode");
    g.throughput(Throughput::Bytes(bytes as u64));
    g.bench_function("tracked", |b| {
        b.iter(|| {
            for (i, t) in rows.iter().enumerate() {
                let at = format!("experiences[{i}]");
                let d = draft_tracked(t, &at, &schema).expect("valid row");
                black_box(validate(d, &at, &schema).expect("valid row"));
            }
        })
    });
    g.bench_function("fast", |b| {
        b.iter(|| {
            for (i, t) in rows.iter().enumerate() {
                let at = format!("experiences[{i}]");
                let d = draft_fast(t, &schema).expect("valid row");
                black_box(validate(d, &at, &schema).expect("valid row"));
            }
        })
    });
    g.bench_function("raw_value_scan", |b| {
        b.iter(|| {
            for t in &rows {
                black_box(serde_json::from_str::<&RawValue>(t).expect("valid row"));
            }
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
