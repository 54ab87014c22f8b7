//! The JSON Schemas in `schemas/` accept the examples in `schemas/examples/`, reject broken
//! variants, and the server accepts the same examples.

mod common;

use common::*;
use serde_json::{json, Value};

fn load(name: &str) -> Value {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("schemas")
        .join(name);
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap()
}

fn validator(schema: &str) -> jsonschema::Validator {
    jsonschema::validator_for(&load(schema)).expect("schema compiles")
}

#[test]
fn examples_validate_and_broken_variants_do_not() {
    let cases = [
        (
            "create_collection.schema.json",
            "examples/create_collection.json",
        ),
        ("experiences.schema.json", "examples/experiences.json"),
        ("query.schema.json", "examples/query.json"),
    ];
    for (schema, example) in cases {
        let v = validator(schema);
        let ex = load(example);
        assert!(
            v.is_valid(&ex),
            "{example} against {schema}: {:?}",
            v.iter_errors(&ex)
                .map(|e| e.to_string())
                .collect::<Vec<_>>()
        );
    }
    let v = validator("experiences.schema.json");
    let mut bad = load("examples/experiences.json");
    bad["experiences"][0].as_object_mut().unwrap().remove("id");
    assert!(!v.is_valid(&bad));
    let v = validator("query.schema.json");
    assert!(!v.is_valid(&json!({"control": [1.0], "k": 0})));
    assert!(!v.is_valid(&json!({"predicates": [], "filter": {"bogus": 1}})));
    let v = validator("create_collection.schema.json");
    assert!(!v.is_valid(&json!({"name": "has space", "schema": "bddx"})));
}

#[test]
fn every_schema_file_is_valid_json_schema_with_an_id() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("schemas");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.to_string_lossy().ends_with(".schema.json") {
            let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            assert!(v["$id"].is_string(), "{}", p.display());
            jsonschema::validator_for(&v).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            n += 1;
        }
    }
    assert!(n >= 5);
}

#[tokio::test]
async fn the_server_accepts_the_examples() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let (st, info) = post(
        &s.url("/v1/collections"),
        &load("examples/create_collection.json"),
    )
    .await;
    assert_eq!(st, 201, "{info}");
    let (st, r) = post(
        &s.url("/v1/collections/bx/experiences"),
        &load("examples/experiences.json"),
    )
    .await;
    assert_eq!((st, r), (200, json!({"accepted": 2})));
    let (st, r) = post(
        &s.url("/v1/collections/bx/query"),
        &load("examples/query.json"),
    )
    .await;
    assert_eq!(st, 200, "{r}");
    let resp_schema = validator("query_response.schema.json");
    assert!(resp_schema.is_valid(&r), "{r}");
    assert_eq!(
        r["hits"].as_array().unwrap().len(),
        1,
        "must_have HCSStop leaves one experience"
    );
    let err = post(&s.url("/v1/collections/bx/query"), &json!({"k": 1}))
        .await
        .1;
    assert!(validator("error.schema.json").is_valid(&err), "{err}");
    s.stop().await;
}
