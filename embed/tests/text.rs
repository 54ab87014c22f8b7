//! Text encoders: TF-IDF against hand-computed values, save/load; provided embeddings; MiniLM
//! against sentence-transformers' vectors (skipped without the model folder).

use std::path::{Path, PathBuf};

use safeauto_embed::{EmbedError, MiniLm, Provided, TextEncoder, TfIdf};

#[test]
fn tfidf_matches_hand_computed_weights() {
    // N = 2. "stop" is in both texts: idf = ln(3/3) + 1 = 1; "car" and "go" in one: ln(3/2) + 1.
    // "a" has one character and is dropped, as by scikit-learn's default token pattern.
    let t = TfIdf::fit(&["Stop car a", "stop GO"]).unwrap();
    assert_eq!(t.dim(), 3); // car, go, stop (sorted)
    let e = t.encode(&["car stop stop", "unknown words"]).unwrap();
    let idf_car = 1.5f32.ln() + 1.0;
    let norm = (idf_car * idf_car + 4.0).sqrt();
    let want = [idf_car / norm, 0.0, 2.0 / norm];
    for (g, w) in e[..3].iter().zip(want) {
        assert!((g - w).abs() < 1e-6, "{:?} vs {want:?}", &e[..3]);
    }
    assert_eq!(&e[3..], &[0.0; 3], "a text of unknown words is a zero row");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tfidf.json");
    t.save(&path).unwrap();
    assert_eq!(TfIdf::load(&path).unwrap(), t);
    assert!(matches!(TfIdf::fit(&["a", ""]), Err(EmbedError::NoText(_))));
}

#[test]
fn provided_embeddings_are_checked_and_normalised() {
    let (p, v) = Provided::accept(&[vec![3.0, 4.0], vec![0.0, 2.0]]).unwrap();
    assert_eq!((p.name(), p.dim()), ("provided", 2));
    assert_eq!(v, vec![0.6, 0.8, 0.0, 1.0]);
    assert!(matches!(
        Provided::accept(&[vec![1.0, 0.0], vec![0.0]]),
        Err(EmbedError::RowDim {
            row: 1,
            expected: 2,
            got: 1,
            ..
        })
    ));
    assert!(matches!(
        Provided::accept(&[vec![1.0, f32::NAN]]),
        Err(EmbedError::NonFinite { row: 0, col: 1, .. })
    ));
    assert!(Provided::accept(&[vec![0.0, 0.0]]).is_err());
}

fn minilm_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(std::env::var_os("SAFEAUTO_MINILM_DIR")?);
    dir.join("model.safetensors").is_file().then_some(dir)
}

#[test]
fn minilm_matches_sentence_transformers() {
    let Some(dir) = minilm_dir() else {
        eprintln!("skipping: set SAFEAUTO_MINILM_DIR to an all-MiniLM-L6-v2 folder (see src/text/minilm.rs)");
        return;
    };
    let fixture =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/minilm_reference.json");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture).unwrap()).unwrap();
    let sentences: Vec<String> = serde_json::from_value(r["sentences"].clone()).unwrap();
    let want: Vec<Vec<f32>> = serde_json::from_value(r["embeddings"].clone()).unwrap();
    let m = MiniLm::load(&dir).unwrap();
    assert_eq!(m.dim(), 384);
    let s: Vec<&str> = sentences.iter().map(String::as_str).collect();
    let got = m.encode(&s).unwrap();
    for (i, w) in want.iter().enumerate() {
        let g = &got[i * 384..(i + 1) * 384];
        let cos: f32 = g.iter().zip(w).map(|(a, b)| a * b).sum();
        assert!(cos > 0.999, "sentence {i}: cosine {cos}");
    }
}

#[test]
fn minilm_missing_folder_is_a_typed_error() {
    let err = MiniLm::load(Path::new("/nonexistent/minilm"))
        .err()
        .unwrap();
    assert!(matches!(err, EmbedError::Io { .. }), "{err}");
    assert!(err.to_string().contains("config.json"));
}
