//! The retrieval evaluation: precomputed and trained variants, seeds, same-video exclusion,
//! yardsticks, and the named presets.

use std::sync::atomic::AtomicBool;

use safeauto_embed::ceiling::ClassifierConfig;
use safeauto_embed::retrieval::{
    self, preset, Embeddings, Method, RetrievalReport, RetrievalRequest, Side, Variant, Yardsticks,
    PRESETS,
};
use safeauto_embed::synth::{generate, SynthConfig, SynthData};
use safeauto_embed::{ControlFeatures, EmbedError, ProjectorConfig, TextEncoder, TfIdf};

fn shape() -> ProjectorConfig {
    ProjectorConfig {
        use_video: false,
        ..ProjectorConfig::bddx()
    }
}

fn synth(n: usize, seed: u64) -> SynthData {
    generate(
        &SynthConfig {
            n,
            seed,
            ..SynthConfig::default()
        },
        &shape(),
    )
}

fn encode(t: &TfIdf, d: &SynthData) -> Vec<f32> {
    let texts: Vec<&str> = d.texts.iter().map(String::as_str).collect();
    t.encode(&texts).unwrap()
}

fn side<'a>(d: &'a SynthData, text: &'a [f32], videos: Option<&'a [Option<String>]>) -> Side<'a> {
    Side {
        inputs: &d.inputs,
        text,
        labels: &d.labels,
        videos,
    }
}

fn run(req: &RetrievalRequest) -> Result<RetrievalReport, EmbedError> {
    retrieval::run(req, &mut |_| {}, &AtomicBool::new(false))
}

#[test]
fn text_embeddings_score_as_the_oracle_and_trained_variants_run_once_per_seed() {
    let (db, q) = (synth(256, 1), synth(64, 2));
    let texts: Vec<&str> = db.texts.iter().map(String::as_str).collect();
    let tfidf = TfIdf::fit(&texts).unwrap();
    let (dbt, qt) = (encode(&tfidf, &db), encode(&tfidf, &q));
    let mut paper = preset("paper").unwrap().variant(&shape());
    if let Method::Train { train, .. } = &mut paper.method {
        train.epochs = 3;
        train.batch_size = 128;
    }
    let req = RetrievalRequest {
        database: side(&db, &dbt, None),
        queries: side(&q, &qt, None),
        text_encoder: "tfidf",
        k: 2,
        exclude_same_video: false,
        variants: vec![
            Variant {
                name: "text".into(),
                note: "the hidden texts themselves".into(),
                method: Method::Embeddings(Embeddings {
                    database: &dbt,
                    queries: &qt,
                    dim: tfidf.dim(),
                }),
            },
            paper,
        ],
        seeds: vec![4, 5],
        predicate_rows: None,
        yardsticks: Some(Yardsticks {
            shape: shape(),
            classifier: ClassifierConfig {
                epochs: 3,
                ..ClassifierConfig::default()
            },
            nearest_by: "text".into(),
        }),
    };
    let mut runs = Vec::new();
    let r = retrieval::run(
        &req,
        &mut |p| {
            if p.epoch.is_none() {
                runs.push((p.runs_done, p.runs, p.variant, p.seed));
            }
        },
        &AtomicBool::new(false),
    )
    .unwrap();
    assert_eq!(
        runs,
        vec![
            (1, 4, "text".to_string(), None),
            (2, 4, "paper".to_string(), Some(4)),
            (3, 4, "paper".to_string(), Some(5)),
            (4, 4, "yardsticks".to_string(), None),
        ]
    );
    assert_eq!((r.database, r.queries, r.k), (256, 64, 2));
    let (text, trained) = (&r.variants[0], &r.variants[1]);
    assert_eq!(text.reports.len(), 1);
    assert!(text.trained.is_none());
    for g in &text.gain_at {
        assert!((g.mean - 1.0).abs() < 1e-6, "{g:?}");
    }
    assert_eq!(trained.reports.len(), 2);
    assert_ne!(
        trained.reports[0], trained.reports[1],
        "seeds gave one model"
    );
    let with = trained.trained.as_ref().unwrap();
    assert_eq!((with.train.seed, with.train.epochs), (4, 3));
    let acts: Vec<f64> = trained.reports.iter().map(|x| x.act_at_1).collect();
    assert!((trained.act_at_1.mean - (acts[0] + acts[1]) / 2.0).abs() < 1e-12);
    assert!((trained.act_at_1.sd - (acts[0] - acts[1]).abs() / 2f64.sqrt()).abs() < 1e-12);
    assert!(trained.gain_at[0].mean < 1.0);
    let y = r.yardsticks.as_ref().unwrap();
    assert_eq!(y.classifier.len(), 2);
    // Nearest same-set row by the texts themselves cannot beat the text oracle.
    assert!(y.label_oracle.gain_same_set_nearest <= 1.0 + 1e-9);
    assert!(r.table().contains("paper") && r.table().contains("yardsticks"));
}

/// Queries that are the database rows: without exclusion each finds itself; with every row its
/// own video, itself is excluded and the top-1 is someone else.
#[test]
fn exclude_same_video_removes_the_querys_own_video() {
    let db = synth(64, 3);
    let texts: Vec<&str> = db.texts.iter().map(String::as_str).collect();
    let tfidf = TfIdf::fit(&texts).unwrap();
    let t = encode(&tfidf, &db);
    let videos: Vec<Option<String>> = (0..64).map(|i| Some(format!("v{i}"))).collect();
    let req = |exclude| RetrievalRequest {
        database: side(&db, &t, Some(&videos)),
        queries: side(&db, &t, Some(&videos)),
        text_encoder: "tfidf",
        k: 1,
        exclude_same_video: exclude,
        variants: vec![Variant {
            name: "text".into(),
            note: String::new(),
            method: Method::Embeddings(Embeddings {
                database: &t,
                queries: &t,
                dim: tfidf.dim(),
            }),
        }],
        seeds: vec![0],
        predicate_rows: None,
        yardsticks: None,
    };
    let open = run(&req(false)).unwrap();
    let shut = run(&req(true)).unwrap();
    assert!((open.variants[0].sim_at[0].mean - 1.0).abs() < 1e-5);
    assert!(shut.variants[0].sim_at[0].mean < 0.99, "{shut:?}");
}

#[test]
fn bad_requests_are_refused_before_training() {
    let db = synth(32, 4);
    let texts: Vec<&str> = db.texts.iter().map(String::as_str).collect();
    let tfidf = TfIdf::fit(&texts).unwrap();
    let t = encode(&tfidf, &db);
    let base = || RetrievalRequest {
        database: side(&db, &t, None),
        queries: side(&db, &t, None),
        text_encoder: "tfidf",
        k: 1,
        exclude_same_video: false,
        variants: vec![preset("paper").unwrap().variant(&shape())],
        seeds: vec![0],
        predicate_rows: None,
        yardsticks: None,
    };
    // The paper variant would train for 100 epochs; every refusal must come first.
    let mut r = base();
    r.yardsticks = Some(Yardsticks {
        shape: shape(),
        classifier: ClassifierConfig::default(),
        nearest_by: "paper".into(),
    });
    assert!(
        matches!(run(&r), Err(EmbedError::Config(_))),
        "trained nearest_by"
    );
    let mut r = base();
    r.variants.push(preset("paper").unwrap().variant(&shape()));
    assert!(
        matches!(run(&r), Err(EmbedError::Config(_))),
        "duplicate name"
    );
    let mut r = base();
    r.seeds.clear();
    assert!(matches!(run(&r), Err(EmbedError::Config(_))), "no seeds");
    let mut r = base();
    r.queries.labels = &db.labels[..5];
    assert!(matches!(run(&r), Err(EmbedError::Shape { .. })), "labels");
    let few: Vec<Option<String>> = vec![None; 3];
    let mut r = base();
    r.database.videos = Some(&few);
    assert!(matches!(run(&r), Err(EmbedError::Shape { .. })), "videos");
}

#[test]
fn presets_are_unique_and_edit_the_callers_shape() {
    let mut names: Vec<&str> = PRESETS.iter().map(|p| p.name).collect();
    names.sort_unstable();
    names.dedup();
    assert_eq!(names.len(), PRESETS.len());
    let with_video = ProjectorConfig::bddx();
    let (p, t) = preset("paper").unwrap().configs(&with_video);
    assert_eq!((p, t), (with_video.clone(), Default::default()));
    let (p, _) = preset("control-only").unwrap().configs(&with_video);
    assert!(p.use_control && !p.use_video && !p.use_predicates);
    let (p, t) = preset("contrastive").unwrap().configs(&with_video);
    assert_eq!(p.control_features, ControlFeatures::Kinematic);
    assert_eq!(
        (t.batch_size, t.epochs, t.label_weight, t.tau, t.fused_tau),
        (512, 300, 0.8, 0.1, 0.1)
    );
    assert!(preset("minilm-target").unwrap().other_text_targets);
    assert!(preset("nonesuch").is_none());
}
