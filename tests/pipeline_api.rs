//! End-to-end tests of the pipeline routes: `/verify` (MLN), `/prompt` (retrieval-augmented
//! conversation) and `/drive` (retrieval policy, and an OpenAI-compatible fake that is down,
//! slow or answers garbage).

mod common;

use std::sync::Arc;
use std::time::Duration;

use axum::{Json, Router};
use common::*;
use serde_json::{json, Value};

use safeauto_db::http::{PipelineConfig, ServerConfig};
use safeauto_drive::{openai_config, MllmChoice};

/// A bddx-real row (the import format) with a constant-speed history.
fn row(id: &str, video: &str, speed: f64, action: &str, env: &[&str], cs: &[&str]) -> Value {
    let (s, z) = (vec![speed; 7], vec![0.0; 7]);
    json!({"id": id, "clip": format!("{video}_1"), "video_id": video, "split": "train",
        "control": {"speed": s, "curvature": z, "acceleration": z, "course": z},
        "action": action, "justification": format!("Because of {id}."),
        "next": {"speed": speed + 0.5, "course": 0.0}, "action_predicates": [],
        "env_predicates": env, "cs_predicates": cs})
}

/// Ingest bddx-real rows through the import mapping.
async fn ingest_rows(s: &str, rows: &[Value]) {
    let exps: Vec<Value> = rows
        .iter()
        .map(|r| safeauto_db::data::bddx::bddx_real_row(r, 1).unwrap())
        .collect();
    let r = post(
        &format!("{s}/v1/collections/bx/experiences"),
        &json!({"experiences": exps}),
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
}

/// A server whose `/drive` uses `pipe`, plus a fresh bddx collection "bx" with three experiences:
/// two accelerating through a red light (video v1, v2) and one stopping (v3).
async fn server(
    pipe: PipelineConfig,
) -> (tempfile::TempDir, String, tokio::sync::oneshot::Sender<()>) {
    let dir = tempfile::tempdir().unwrap();
    let svc = Arc::new(safeauto_db::data::open(dir.path()).unwrap());
    let cfg = ServerConfig {
        max_body: 1 << 20,
        pipeline: pipe,
        ..ServerConfig::default()
    };
    let mut running = safeauto_db::http::start(svc, "127.0.0.1:0".parse().unwrap(), cfg)
        .await
        .unwrap();
    let base = running.base_url();
    let tx = running.take_stop().unwrap();
    let r = post(
        &format!("{base}/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    ingest_rows(
        &base,
        &[
            row(
                "a1",
                "v1",
                8.0,
                "The car accelerates",
                &["SolidRedLight"],
                &["HCSKeep", "HCSStraight"],
            ),
            row(
                "a2",
                "v2",
                8.2,
                "The car accelerates",
                &["SolidRedLight"],
                &["HCSKeep", "HCSStraight"],
            ),
            row(
                "s1",
                "v3",
                2.0,
                "The car comes to a stop",
                &["StopSign"],
                &["HCSStop", "HCSStraight"],
            ),
        ],
    )
    .await;
    (dir, base, tx)
}

fn query_row() -> Value {
    row(
        "q",
        "v2",
        8.65,
        "The car accelerates",
        &["SolidRedLight"],
        &["HCSKeep", "HCSStraight"],
    )
}

#[tokio::test]
async fn verify_judges_a_red_light_and_names_bad_fields() {
    let (_d, s, _stop) = server(PipelineConfig::default()).await;
    let url = format!("{s}/v1/collections/bx/verify");
    let (st, v) = post(&url, &json!({"mllm_actions": ["Accelerate"], "predicates": ["SolidRedLight", "HCSKeep"], "rules": "paper"})).await;
    assert_eq!(st, 200, "{v}");
    assert_eq!(v["rules"], "paper");
    assert_eq!(v["consistent"], false);
    assert_eq!(v["hard_violation"], true);
    assert_eq!(v["mllm_world_status"], "violates_hard_rule");
    assert!(v["mllm_world_probability"].is_null());
    let hard: Vec<&str> = v["violated_rules"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["hard"] == true)
        .map(|r| r["text"].as_str().unwrap())
        .collect();
    assert!(
        hard.iter()
            .any(|t| t.contains("SolidRedLight") && t.contains("Accelerate")),
        "{hard:?}"
    );
    let map: Vec<String> = serde_json::from_value(v["map_world"].clone()).unwrap();
    assert!(!map.contains(&"Accelerate".to_string()), "{map:?}");
    let p = v["map_probability"].as_f64().unwrap();
    assert!(p > 0.0 && p <= 1.0);
    assert!(
        v["suggestion"]
            .as_str()
            .unwrap()
            .starts_with("The ego vehicle should"),
        "{}",
        v["suggestion"]
    );

    // The MAP world itself is consistent and carries the MAP probability.
    let (st, w) = post(
        &url,
        &json!({"mllm_actions": map, "predicates": ["SolidRedLight", "HCSKeep"]}),
    )
    .await;
    assert_eq!(st, 200, "{w}");
    assert_eq!(w["consistent"], true);
    assert_eq!(w["hard_violation"], false);
    assert!((w["mllm_world_probability"].as_f64().unwrap() - p).abs() < 1e-12);

    // The improved rule set judges the same hard rule.
    let (st, i) = post(&url, &json!({"mllm_actions": ["Accelerate"], "predicates": ["SolidRedLight"], "rules": "improved"})).await;
    assert_eq!(st, 200, "{i}");
    assert_eq!(
        (i["rules"].as_str(), i["hard_violation"].as_bool()),
        (Some("improved"), Some(true))
    );

    let bad = |b: Value| {
        let u = url.clone();
        async move { post(&u, &b).await }
    };
    assert_error(
        &bad(json!({"mllm_actions": ["Accelerate"], "predicates": ["PurpleLight"]})).await,
        400,
        "unknown_predicate",
        Some("predicates"),
    );
    assert_error(
        &bad(json!({"mllm_actions": ["Fly"]})).await,
        400,
        "unknown_predicate",
        Some("mllm_actions"),
    );
    assert_error(
        &bad(json!({"mllm_actions": []})).await,
        400,
        "invalid_value",
        Some("mllm_actions"),
    );
    assert_error(
        &bad(json!({"predicates": ["SolidRedLight"]})).await,
        400,
        "missing_field",
        Some("mllm_actions"),
    );
    assert_error(
        &bad(json!({"mllm_actions": ["Stop"], "rules": "strict"})).await,
        400,
        "invalid_value",
        Some("rules"),
    );
    assert_error(
        &bad(json!({"mllm_actions": ["Stop"], "extra": 1})).await,
        400,
        "unknown_field",
        Some("extra"),
    );
    assert_error(
        &bad(json!({"mllm_actions": [3]})).await,
        400,
        "invalid_type",
        Some("mllm_actions[0]"),
    );
    let raw = post_raw(&url, b"{\"mllm_actions\": [".to_vec(), "application/json").await;
    assert_error(&raw, 400, "malformed_json", None);
    let (st, _) = post(
        &format!("{s}/v1/collections/nope/verify"),
        &json!({"mllm_actions": ["Stop"]}),
    )
    .await;
    assert_eq!(st, 404);
}

#[tokio::test]
async fn prompt_repeats_retrieved_exchanges_and_excludes_the_query_video() {
    let (_d, s, _stop) = server(PipelineConfig::default()).await;
    let (st, p) = post(
        &format!("{s}/v1/collections/bx/prompt"),
        &json!({"bddx_real": query_row(), "k": 2}),
    )
    .await;
    assert_eq!(st, 200, "{p}");
    // a2 shares the query's video v2: excluded, so the red-light neighbour is a1, then s1.
    let ids: Vec<&str> = p["retrieved"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["a1", "s1"]);
    let turns = p["conversation"]["turns"].as_array().unwrap();
    assert_eq!(turns.len(), 6);
    let first = turns[0]["value"].as_str().unwrap();
    assert!(first.starts_with("Here are some historical driving experiences and corresponding question-and-answer examples:\n\nExperience 0:\nHuman: "), "{first}");
    assert!(first.contains("Experience 1:\n") && !first.contains("Experience 2:"));
    assert!(first.contains("Assistant: The car accelerates"), "{first}");
    assert!(
        first.contains("Speed: [08.650, 08.650"),
        "the query's history in the fixed format: {first}"
    );
    assert!(first.ends_with("What is the action of ego car?"));
    assert_eq!(turns[2]["value"], "Why does the ego car doing this?");
    assert_eq!(
        turns[4]["value"],
        "Predict the control signal for next frame."
    );
    // Retrieved videos first, the query's last.
    assert_eq!(
        p["conversation"]["videos"],
        json!(["v1_1.mp4", "v3_1.mp4", "v2_1.mp4"])
    );

    let bad = |b: Value| {
        let u = format!("{s}/v1/collections/bx/prompt");
        async move { post(&u, &b).await }
    };
    assert_error(
        &bad(json!({"k": 2})).await,
        400,
        "missing_field",
        Some("experience"),
    );
    assert_error(
        &bad(json!({"bddx_real": query_row(), "k": 0})).await,
        400,
        "invalid_value",
        Some("k"),
    );
    let mut short = query_row();
    short["control"]["speed"] = json!([1.0, 2.0]);
    assert_error(
        &bad(json!({"bddx_real": short})).await,
        400,
        "dimension_mismatch",
        Some("bddx_real.control.speed"),
    );
    assert_error(
        &bad(json!({"experience": {"control": [1.0, 1.0, 1.0]}})).await,
        400,
        "dimension_mismatch",
        Some("experience.control"),
    );
}

#[tokio::test]
async fn drive_with_the_retrieval_policy_reprompts_a_red_light_violation() {
    let (_d, s, _stop) = server(PipelineConfig::default()).await;
    // k=1: the only neighbour (a1) accelerated through the red light.
    let (st, o) = post(
        &format!("{s}/v1/collections/bx/drive"),
        &json!({"bddx_real": query_row(), "k": 1}),
    )
    .await;
    assert_eq!(st, 200, "{o}");
    let t = &o["trace"];
    assert_eq!(t["mllm"], "retrieval");
    assert_eq!(t["retrieved_ids"], json!(["a1"]));
    assert_eq!(t["predicates_before"], json!(["Accelerate"]));
    assert_eq!(t["reprompted"], true);
    let verdicts = t["verdicts"].as_array().unwrap();
    assert_eq!(
        verdicts.len(),
        2,
        "first answer and re-prompted answer: {t}"
    );
    assert_eq!(verdicts[0]["hard_violation"], true);
    assert_eq!(
        verdicts[1]["hard_violation"], false,
        "the re-prompt follows the MLN's world"
    );
    assert_eq!(t["predicates_after"], verdicts[0]["map_world"]);
    // action, re-prompted action, justification, control.
    assert_eq!(t["prompts"].as_array().unwrap().len(), 4);
    assert_eq!(t["raw_answers"].as_array().unwrap().len(), 4);
    assert!(
        t["prompts"][1]
            .as_str()
            .unwrap()
            .contains("The ego vehicle should"),
        "suggestion inserted: {}",
        t["prompts"][1]
    );
    assert!(o["action"].as_str().is_some_and(|a| !a.is_empty()));
    assert_eq!(o["justification"], "Because of a1.");
    assert!(
        (o["speed"].as_f64().unwrap() - 8.5).abs() < 1e-3,
        "the neighbour's next speed: {o}"
    );

    // reprompts: 0 keeps the violating answer.
    let (st, o) = post(
        &format!("{s}/v1/collections/bx/drive"),
        &json!({"bddx_real": query_row(), "k": 1, "reprompts": 0}),
    )
    .await;
    assert_eq!(st, 200, "{o}");
    assert_eq!(
        (
            o["trace"]["reprompted"].as_bool(),
            o["trace"]["predicates_after"].clone()
        ),
        (Some(false), json!(["Accelerate"]))
    );
}

/// A fake OpenAI-compatible server: `mode` picks how it misbehaves.
async fn fake_llm(mode: &'static str) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    if mode == "down" {
        drop(listener); // nothing listens on this port any more
        return format!("http://{addr}/v1");
    }
    let app = Router::new().route("/v1/chat/completions", axum::routing::post(move |Json(req): Json<Value>| async move {
        let last = req["messages"].as_array().and_then(|m| m.last()).and_then(|m| m["content"].as_str()).unwrap_or("").to_string();
        match mode {
            "slow" => { tokio::time::sleep(Duration::from_secs(5)).await; Json(json!({})) }
            "garbage" => Json(json!({"hello": "world"})),
            "nonsense" => Json(json!({"choices": [{"index": 0, "message": {"role": "assistant", "content": "purple monkey dishwasher"}}]})),
            _ => {
                let answer = if last.ends_with("Predict the control signal for next frame.") { "Speed: 04.632 Course: 00.000" }
                    else if last.ends_with("Why does the ego car doing this?") { "Because the light is red." }
                    else { "The car accelerates" };
                Json(json!({"choices": [{"index": 0, "message": {"role": "assistant", "content": answer}, "finish_reason": "stop"}]}))
            }
        }
    }));
    tokio::spawn(async move {
        let _ = axum::serve(listener, app).await;
    });
    format!("http://{addr}/v1")
}

async fn drive_via(mode: &'static str) -> (u16, Value) {
    let url = fake_llm(mode).await;
    let pipe = PipelineConfig::new(&MllmChoice::OpenAi(openai_config(
        &url,
        "fake-model",
        None,
        0.5,
        0,
    )))
    .unwrap();
    let (_d, s, _stop) = server(pipe).await;
    post(
        &format!("{s}/v1/collections/bx/drive"),
        &json!({"bddx_real": query_row(), "k": 1}),
    )
    .await
}

#[tokio::test]
async fn drive_against_an_openai_compatible_endpoint() {
    let (st, o) = drive_via("ok").await;
    assert_eq!(st, 200, "{o}");
    assert_eq!(
        o["trace"]["mllm"]
            .as_str()
            .map(|m| m.contains("fake-model")),
        Some(true),
        "{o}"
    );
    // The fake insists on accelerating: re-prompted once, the violation stays and is reported.
    assert_eq!(o["trace"]["reprompted"], true);
    assert_eq!(o["trace"]["verdicts"][1]["hard_violation"], true);
    assert_eq!(
        (o["speed"].as_f64(), o["course"].as_f64()),
        (Some(4.632), Some(0.0))
    );
    assert_eq!(o["justification"], "Because the light is red.");
}

#[tokio::test]
async fn a_down_slow_or_garbage_mllm_is_a_gateway_error_naming_the_stage() {
    for (mode, status, code) in [
        ("down", 502, "mllm_failed"),
        ("slow", 504, "mllm_timeout"),
        ("garbage", 502, "mllm_failed"),
    ] {
        let (st, e) = drive_via(mode).await;
        assert_eq!(st, status, "{mode}: {e}");
        assert_eq!(e["error"]["code"], code, "{mode}: {e}");
        assert_eq!(e["error"]["stage"], "action", "{mode}: {e}");
        assert!(
            e["error"]["message"]
                .as_str()
                .unwrap()
                .contains("MLLM endpoint"),
            "{mode}: {e}"
        );
        // The trace so far: what was retrieved and asked before the failure.
        assert_eq!(e["trace"]["retrieved_ids"], json!(["a1"]), "{mode}");
        assert_eq!(e["trace"]["prompts"].as_array().unwrap().len(), 1, "{mode}");
        assert!(
            e["trace"]["raw_answers"].as_array().unwrap().is_empty(),
            "{mode}"
        );
    }
}

fn schema(name: &str) -> jsonschema::Validator {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("schemas")
        .join(name);
    let v: Value = serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
    jsonschema::validator_for(&v).expect("schema compiles")
}

#[tokio::test]
async fn request_schemas_match_the_server_and_are_documented() {
    let v = schema("verify.schema.json");
    assert!(v.is_valid(&json!({"mllm_actions": ["Accelerate"], "predicates": ["SolidRedLight"], "rules": "improved"})));
    assert!(!v.is_valid(&json!({"mllm_actions": []})));
    assert!(!v.is_valid(&json!({"mllm_actions": ["Stop"], "rules": "strict"})));
    let d = schema("drive.schema.json");
    assert!(d.is_valid(&json!({"bddx_real": query_row(), "k": 2})));
    assert!(!d.is_valid(&json!({"k": 2})));
    assert!(!d.is_valid(&json!({"bddx_real": query_row(), "k": 0})));
    let (_d, s, _stop) = server(PipelineConfig::default()).await;
    let (_, doc) = get(&format!("{s}/openapi.json")).await;
    for p in ["verify", "prompt", "drive"] {
        assert!(
            doc["paths"][format!("/v1/collections/{{c}}/{p}")]["post"]["requestBody"].is_object(),
            "{p}"
        );
    }
    assert!(doc["components"]["schemas"]["Drive"].is_object());
}

#[tokio::test]
async fn drivelm_collections_verify_with_their_own_rules_and_refuse_bddx_rows() {
    let (_d, s, _stop) = server(PipelineConfig::default()).await;
    let r = post(
        &format!("{s}/v1/collections"),
        &json!({"name": "dl", "schema": "drivelm"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    let (st, v) = post(
        &format!("{s}/v1/collections/dl/verify"),
        &json!({"mllm_actions": ["Fast", "Straight"], "predicates": ["SolidRedLight"]}),
    )
    .await;
    assert_eq!(st, 200, "{v}");
    assert_eq!(v["rules"], "drivelm");
    assert_eq!(v["mllm_world"], json!(["Fast", "Straight"]));
    assert!(!v["map_world"].as_array().unwrap().is_empty());
    let r = post(
        &format!("{s}/v1/collections/dl/drive"),
        &json!({"bddx_real": query_row()}),
    )
    .await;
    assert_error(&r, 400, "invalid_value", Some("bddx_real"));
}

#[tokio::test]
async fn unparsable_answers_are_reported_in_the_trace_not_dropped() {
    let (st, o) = drive_via("nonsense").await;
    assert_eq!(st, 200, "{o}");
    let t = &o["trace"];
    assert_eq!(t["predicates_before"], json!([]));
    // No action world: inconsistent by definition, so the MLN's suggestion is asked once.
    assert_eq!(t["reprompted"], true);
    assert_eq!(t["verdicts"][0]["consistent"], false);
    assert!(t["verdicts"][0]["suggestion"]
        .as_str()
        .unwrap()
        .starts_with("The ego vehicle should"));
    assert_eq!(t["unparsable"], json!(["action", "control"]));
    assert!(o["speed"].is_null() && o["course"].is_null());
}

/// `/verify` with the answer's probabilities reports their product of experts with the MLN: a
/// posterior that puts most mass on accelerating at a red light is overruled by the hard rule
/// towards its stopping alternative, and bad probabilities name their field.
#[tokio::test]
async fn verify_combines_answer_probabilities_with_the_mln() {
    let (_d, s, _stop) = server(PipelineConfig::default()).await;
    let url = format!("{s}/v1/collections/bx/verify");
    let probs = json!([
        {"actions": ["Accelerate"], "probability": 0.7},
        {"actions": ["Stop"], "probability": 0.2},
        {"actions": ["Keep"], "probability": 0.1}
    ]);
    let body = |extra: Value| {
        let mut b =
            json!({"mllm_actions": ["Accelerate"], "predicates": ["SolidRedLight", "HCSStop"]});
        for (k, v) in extra.as_object().unwrap() {
            b[k] = v.clone();
        }
        b
    };
    let (st, v) = post(&url, &body(json!({"answer_probabilities": probs}))).await;
    assert_eq!(st, 200, "{v}");
    assert_eq!(v["hard_violation"], true);
    let c = &v["combined"];
    let world: Vec<String> = serde_json::from_value(c["world"].clone()).unwrap();
    assert!(!world.contains(&"Accelerate".to_string()), "{c}");
    let p = c["probability"].as_f64().unwrap();
    assert!(p > 0.0 && p <= 1.0, "{c}");
    assert!(c["top"].as_array().is_some_and(|t| !t.is_empty()), "{c}");
    // Without probabilities there is no combined view.
    let (_, plain) = post(&url, &body(json!({}))).await;
    assert!(plain.get("combined").is_none(), "{plain}");
    // The weight moves the combination: with the MLN's vote at 0 the answer's own order rules
    // among the allowed worlds (Stop over Keep).
    let (_, w0) = post(
        &url,
        &body(json!({"answer_probabilities": probs, "mln_weight": 0.0})),
    )
    .await;
    assert_eq!(w0["combined"]["world"], json!(["Stop"]), "{w0}");

    for (extra, code, field) in [
        (
            json!({"answer_probabilities": [{"actions": ["Stop"], "probability": 1.5}]}),
            "invalid_value",
            "answer_probabilities[0].probability",
        ),
        (
            json!({"answer_probabilities": [{"actions": ["Stop"], "probability": 0.5}, {"actions": ["Stop", "Fly"], "probability": 0.5}]}),
            "unknown_action",
            "answer_probabilities[1].actions[1]",
        ),
        (
            json!({"answer_probabilities": [{"actions": ["Stop"], "probability": -0.1}]}),
            "invalid_value",
            "answer_probabilities[0].probability",
        ),
        (
            json!({"answer_probabilities": []}),
            "invalid_value",
            "answer_probabilities",
        ),
        (
            json!({"answer_probabilities": [{"actions": ["Stop"], "probability": 0.0}]}),
            "invalid_value",
            "answer_probabilities",
        ),
        (
            json!({"answer_probabilities": probs, "mln_weight": -1}),
            "invalid_value",
            "mln_weight",
        ),
    ] {
        assert_error(&post(&url, &body(extra)).await, 400, code, Some(field));
    }
}
