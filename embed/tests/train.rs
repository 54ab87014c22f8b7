//! Training behaviour on seeded synthetic data: loss falls, retrieval improves, models round-trip,
//! missing modalities work, bad input is refused before any work.

use std::collections::BTreeSet;
use std::sync::atomic::AtomicBool;

use safeauto_embed::synth::{generate, SynthConfig, SynthData};
use safeauto_embed::{
    evaluate, stack_rows, train, EmbedError, EvalSet, Inputs, ModalityInput, Projector,
    ProjectorConfig, TextEncoder, TfIdf, TrainConfig, TrainTargets,
};

fn data(n: usize, seed: u64) -> (SynthData, Vec<f32>, TfIdf) {
    let d = generate(
        &SynthConfig {
            n,
            seed,
            ..SynthConfig::default()
        },
        &ProjectorConfig::bddx(),
    );
    let texts: Vec<&str> = d.texts.iter().map(String::as_str).collect();
    let tfidf = TfIdf::fit(&texts).unwrap();
    let t = tfidf.encode(&texts).unwrap();
    (d, t, tfidf)
}

fn small_cfg() -> ProjectorConfig {
    ProjectorConfig {
        use_video: false,
        ..ProjectorConfig::bddx()
    }
}

fn fit(
    d: &SynthData,
    text: &[f32],
    pcfg: &ProjectorConfig,
    epochs: usize,
) -> (Projector, safeauto_embed::TrainSummary) {
    let tcfg = TrainConfig {
        epochs,
        batch_size: 256,
        seed: 3,
        ..TrainConfig::default()
    };
    let targets = TrainTargets {
        predicate_rows: None,
        text,
        text_encoder: "tfidf",
        labels: None,
    };
    train(
        &d.inputs,
        &targets,
        pcfg,
        &tcfg,
        &mut |_| {},
        &AtomicBool::new(false),
    )
    .unwrap()
}

fn gain1(p: &Projector, db: &SynthData, dbt: &[f32], q: &SynthData, qt: &[f32]) -> f64 {
    let de = p.embed(&db.inputs).unwrap();
    let qe = p.embed(&q.inputs).unwrap();
    let r = evaluate(
        &EvalSet {
            emb: &qe,
            text: qt,
            labels: &q.labels,
        },
        &EvalSet {
            emb: &de,
            text: dbt,
            labels: &db.labels,
        },
        p.dim(),
        1,
        &|_, _| false,
    )
    .unwrap();
    r.at[0].gain
}

#[test]
fn training_lowers_loss_and_raises_retrieval_quality() {
    let (db, dbt, tfidf) = data(768, 1);
    let q = generate(
        &SynthConfig {
            n: 200,
            seed: 2,
            ..SynthConfig::default()
        },
        &ProjectorConfig::bddx(),
    );
    let qtexts: Vec<&str> = q.texts.iter().map(String::as_str).collect();
    let qt = tfidf.encode(&qtexts).unwrap();
    let cfg = small_cfg();
    let (short, _) = fit(&db, &dbt, &cfg, 1);
    let (long, summary) = fit(&db, &dbt, &cfg, 40);
    let l = &summary.loss_per_epoch;
    assert!(l[l.len() - 1] < 0.8 * l[0], "loss did not fall: {l:?}");
    let (g_short, g_long) = (
        gain1(&short, &db, &dbt, &q, &qt),
        gain1(&long, &db, &dbt, &q, &qt),
    );
    assert!(
        g_long > g_short + 0.03 && g_long > 0.35,
        "gain@1 {g_short} -> {g_long}"
    );
}

#[test]
fn training_is_reproducible_and_save_load_gives_identical_embeddings() {
    let (d, t, _) = data(64, 5);
    let cfg = ProjectorConfig::bddx();
    let (p, s) = fit(&d, &t, &cfg, 2);
    let (p2, s2) = fit(&d, &t, &cfg, 2);
    assert_eq!(s.loss_per_epoch, s2.loss_per_epoch);
    let e = p.embed(&d.inputs).unwrap();
    assert_eq!(e, p2.embed(&d.inputs).unwrap());
    for row in e.chunks(p.dim()) {
        let n: f32 = row.iter().map(|x| x * x).sum();
        assert!((n - 1.0).abs() < 1e-4, "row norm^2 {n}");
    }
    let dir = tempfile::tempdir().unwrap();
    p.save(dir.path()).unwrap();
    let back = Projector::load(dir.path()).unwrap();
    assert_eq!(back.embed(&d.inputs).unwrap(), e);
    // Timings are f64 and serde_json's default parser may be 1 ulp off; compare the rest exactly.
    let (a, b) = (back.summary().unwrap(), p.summary().unwrap());
    assert_eq!(
        (&a.loss_per_epoch, a.steps, &a.train_config),
        (&b.loss_per_epoch, b.steps, &b.train_config)
    );
    assert_eq!(back.meta().text_encoder, "tfidf");
    // The released BDD-X model has 2,088,832 parameters with its 36-d predicate input; ours is 20-d.
    assert_eq!(back.parameter_count(), 2_088_832 - 16 * 64);
}

#[test]
fn missing_modality_is_ignored_and_weights_renormalise() {
    let (mut d, t, _) = data(64, 9);
    let cfg = ProjectorConfig::bddx();
    let (p, _) = fit(&d, &t, &cfg, 1);
    // Row 0 loses its video: its embedding must not depend on the (ignored) video values.
    let mut present = vec![true; 64];
    present[0] = false;
    d.inputs.video.as_mut().unwrap().present = present;
    let a = p.embed(&d.inputs).unwrap();
    d.inputs.video.as_mut().unwrap().values[..2048].fill(0.03);
    let b = p.embed(&d.inputs).unwrap();
    assert_eq!(a[..128], b[..128], "absent video leaked into row 0");
    assert_ne!(
        a[128..256],
        b[128..256],
        "present video of row 1 was ignored"
    );
    // A row with only video equals a row whose other modalities are absent, whatever they hold.
    let only_video = Inputs {
        n: 1,
        video: Some(ModalityInput::dense(
            d.inputs.video.as_ref().unwrap().values[1024..2048].to_vec(),
        )),
        control: None,
        predicates: None,
    };
    let e = p.embed(&only_video).unwrap();
    assert_eq!(e.len(), 128);
    assert!((e.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4);
    // No video column at all (bddx-real) trains and embeds.
    d.inputs.video = None;
    let (p2, s2) = fit(&d, &t, &cfg, 2);
    assert!(s2.final_loss.is_finite());
    assert_eq!(p2.embed(&d.inputs).unwrap().len(), 64 * 128);
}

#[test]
fn bad_input_is_refused_before_training() {
    let (d, t, _) = data(32, 4);
    let cfg = ProjectorConfig::bddx();
    let tcfg = TrainConfig {
        epochs: 1,
        ..TrainConfig::default()
    };
    let run = |inputs: &Inputs, text: &[f32], labels: Option<&[BTreeSet<String>]>| {
        train(
            inputs,
            &TrainTargets {
                predicate_rows: None,
                text,
                text_encoder: "x",
                labels,
            },
            &cfg,
            &tcfg,
            &mut |_| panic!("no epoch may run on bad input"),
            &AtomicBool::new(false),
        )
        .err()
        .unwrap()
    };
    let few = d.inputs.select(&[0, 1, 2]);
    assert!(matches!(
        run(&few, &t[..3 * t.len() / 32], None),
        EmbedError::TooFewRows { n: 3, .. }
    ));
    assert!(matches!(run(&d.inputs, &[], None), EmbedError::NoText(_)));
    assert!(matches!(
        run(&d.inputs, &vec![0.0; t.len()], None),
        EmbedError::NoText(_)
    ));
    assert!(matches!(
        run(&d.inputs, &t[..t.len() - 1], None),
        EmbedError::Shape { .. }
    ));
    let mut nan = d.inputs.clone();
    nan.control.as_mut().unwrap().values[5 * 28 + 3] = f32::NAN;
    match run(&nan, &t, None) {
        EmbedError::NonFinite { field, row, col } => {
            assert_eq!((field, row, col), ("control", 5, 3))
        }
        e => panic!("unexpected {e}"),
    }
    let mut short = d.inputs.clone();
    short.predicates.as_mut().unwrap().values.pop();
    assert!(matches!(
        run(&short, &t, None),
        EmbedError::Shape {
            field: "predicates",
            ..
        }
    ));
    let mut none = d.inputs.clone();
    none.video = None;
    none.control.as_mut().unwrap().present = vec![true; 32];
    none.control.as_mut().unwrap().present[7] = false;
    none.predicates.as_mut().unwrap().present = vec![true; 32];
    none.predicates.as_mut().unwrap().present[7] = false;
    assert!(matches!(
        run(&none, &t, None),
        EmbedError::NoModality { row: 7 }
    ));
    assert!(matches!(
        run(&d.inputs, &t, Some(&d.labels[..3])),
        EmbedError::Shape {
            field: "labels",
            ..
        }
    ));
    // Client embeddings whose dimension changes name the offending row.
    let rows = vec![vec![1.0, 0.0], vec![0.0, 1.0], vec![1.0, 0.0, 0.0]];
    assert!(matches!(
        stack_rows("text_embedding", &rows),
        Err(EmbedError::RowDim { row: 2, .. })
    ));
}

#[test]
fn batch_larger_than_data_trains_on_all_rows_and_cancel_stops() {
    let (d, t, _) = data(40, 6);
    let cfg = small_cfg();
    let targets = TrainTargets {
        predicate_rows: None,
        text: &t,
        text_encoder: "tfidf",
        labels: Some(&d.labels),
    };
    let tcfg = TrainConfig {
        epochs: 3,
        batch_size: 4096,
        label_weight: 0.5,
        ..TrainConfig::default()
    };
    let mut epochs = Vec::new();
    let (_, s) = train(
        &d.inputs,
        &targets,
        &cfg,
        &tcfg,
        &mut |e| epochs.push(e.epoch),
        &AtomicBool::new(false),
    )
    .unwrap();
    assert_eq!((s.batch_size, s.steps), (40, 3));
    assert_eq!(epochs, vec![1, 2, 3]);
    let err = train(
        &d.inputs,
        &targets,
        &cfg,
        &tcfg,
        &mut |_| {},
        &AtomicBool::new(true),
    )
    .err()
    .unwrap();
    assert!(matches!(err, EmbedError::Cancelled { epochs_done: 0 }));
}

/// Pre-training the predicate projector changes the model it starts from, and is refused without
/// rows, with too few rows, or without a predicate projector.
#[test]
fn predicate_pretraining_runs_and_is_checked() {
    let (d, t, _) = data(64, 5);
    let pcfg = small_cfg();
    let p = pcfg.predicate_dim;
    // Rows whose action set is named by their first set bit: a learnable mapping.
    let mut bits = Vec::new();
    let mut labels = Vec::new();
    for i in 0..600 {
        let on = i % p;
        bits.extend((0..p).map(|j| (j == on || j == (i * 7) % p) as u8 as f32));
        labels.push(BTreeSet::from([format!("A{}", on % 5)]));
    }
    let rows = safeauto_embed::PredicateRows {
        predicates: &bits,
        labels: &labels,
    };
    let run =
        |epochs: usize, rows: Option<safeauto_embed::PredicateRows>, pcfg: &ProjectorConfig| {
            let tcfg = TrainConfig {
                epochs: 1,
                batch_size: 64,
                seed: 1,
                pretrain_predicate_epochs: epochs,
                ..TrainConfig::default()
            };
            let targets = TrainTargets {
                predicate_rows: rows,
                text: &t,
                text_encoder: "tfidf",
                labels: None,
            };
            train(
                &d.inputs,
                &targets,
                pcfg,
                &tcfg,
                &mut |_| {},
                &AtomicBool::new(false),
            )
        };
    let plain = run(0, Some(rows), &pcfg)
        .unwrap()
        .0
        .embed(&d.inputs)
        .unwrap();
    let pre = run(3, Some(rows), &pcfg)
        .unwrap()
        .0
        .embed(&d.inputs)
        .unwrap();
    let diff: f32 = plain.iter().zip(&pre).map(|(a, b)| (a - b).abs()).sum();
    assert!(
        diff > 1e-3,
        "pre-training left the model unchanged ({diff})"
    );
    assert!(matches!(run(3, None, &pcfg), Err(EmbedError::Config(_))));
    let few = safeauto_embed::PredicateRows {
        predicates: &bits[..10 * p],
        labels: &labels[..10],
    };
    assert!(matches!(
        run(3, Some(few), &pcfg),
        Err(EmbedError::Config(_))
    ));
    let no_pred = ProjectorConfig {
        use_predicates: false,
        ..pcfg.clone()
    };
    assert!(matches!(
        run(3, Some(rows), &no_pred),
        Err(EmbedError::Config(_))
    ));
}

/// The fused training path and candle's autograd train the same model: from the same seed
/// (same initial weights, shuffles and dropout masks) their loss curves agree to 1e-4 over 10
/// epochs of two batches each, with video. The paths round differently (faer's GEMMs against
/// candle's, other summation orders) and Adam amplifies that: with 4 batches per epoch the
/// difference grows about 3x per epoch from 1e-9 after the second and passes 1e-4 in the eighth,
/// and the trained weights drift apart the same way, so only the curves are compared.
#[test]
fn fused_and_candle_backends_give_the_same_loss_curve() {
    let (d, t, _) = data(256, 6);
    let tcfg = TrainConfig {
        epochs: 10,
        batch_size: 128,
        seed: 8,
        ..TrainConfig::default()
    };
    let targets = TrainTargets {
        predicate_rows: None,
        text: &t,
        text_encoder: "tfidf",
        labels: None,
    };
    let run = |backend| {
        safeauto_embed::train_with(
            backend,
            &d.inputs,
            &targets,
            &ProjectorConfig::bddx(),
            &tcfg,
            &mut |_| {},
            &AtomicBool::new(false),
        )
        .unwrap()
    };
    let (_, fused) = run(safeauto_embed::Backend::Fused);
    let (_, candle) = run(safeauto_embed::Backend::Candle);
    assert_eq!(fused.backend, Some(safeauto_embed::Backend::Fused));
    let (f, c) = (&fused.loss_per_epoch, &candle.loss_per_epoch);
    assert_eq!(f.len(), 10);
    for (e, (x, y)) in f.iter().zip(c).enumerate() {
        assert!(
            (x - y).abs() < 1e-4,
            "epoch {}: fused {x}, candle {y}\nfused  {f:?}\ncandle {c:?}",
            e + 1
        );
    }
    assert!(f[9] < f[0], "loss did not fall: {f:?}");
}
