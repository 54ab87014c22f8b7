//! DriveLM end to end: `synth --schema drivelm` experiences ingested into a drivelm collection,
//! then `/drive` through REST and the CLI `drive`: the answer is one of the question's option
//! letters, the MLN removes an option that breaks a hard rule, and a query without its
//! behaviour question is refused naming the field.

mod common;

use std::process::Command;

use common::*;
use serde_json::{json, Value};

/// Runs the binary's seeded DriveLM generator: `n` experiences of `seed`, ids `prefix-N`, then
/// `to` (`--out FILE` or `--collection C --data DIR`).
fn synth(n: usize, seed: u64, prefix: &str, to: &[&str]) {
    let st = Command::new(BIN)
        .args(["synth", "--schema", "drivelm", "--n", &n.to_string()])
        .args(["--seed", &seed.to_string(), "--id-prefix", prefix])
        .args(to)
        .output()
        .expect("run binary");
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
}

fn read_jsonl(path: &std::path::Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// `n` DriveLM experiences of seed 5 (the stored ones).
fn synth_rows(dir: &std::path::Path, n: usize) -> Vec<Value> {
    let out = dir.join("dl.jsonl");
    synth(n, 5, "dl", &["--out", out.to_str().unwrap()]);
    read_jsonl(&out)
}

/// The rows `synth_rows` gives, ingested by `synth --collection dl` into the data directory
/// `data`.
fn synth_collection(data: &str, n: usize) {
    synth(n, 5, "dl", &["--collection", "dl", "--data", data]);
}

/// `n` DriveLM experiences of another seed and id prefix than the stored ones: held-out queries.
fn held_out(dir: &std::path::Path, n: usize) -> Vec<Value> {
    let out = dir.join("held-out.jsonl");
    synth(n, 6, "q", &["--out", out.to_str().unwrap()]);
    read_jsonl(&out)
}

/// The CLI `drive` of collection `dl` in `data` with a `/drive` request body (written under
/// `dir`) and `extra` flags; its JSON report.
fn cli_drive(dir: &std::path::Path, data: &str, body: &Value, extra: &[&str]) -> Value {
    let body_file = dir.join("q.json");
    std::fs::write(&body_file, serde_json::to_vec(body).unwrap()).unwrap();
    let path = body_file.to_str().unwrap();
    let mut args = vec![
        "drive",
        "--data",
        data,
        "--collection",
        "dl",
        "--body",
        path,
    ];
    args.extend_from_slice(extra);
    args.push("--json");
    run_json(&args)
}

/// A server over `data` with collection `dl` (schema drivelm) holding `rows`.
async fn drivelm_server(data: &std::path::Path, rows: &[Value]) -> TestServer {
    let s = TestServer::start(data).await;
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "dl", "schema": "drivelm"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    let r = post(
        &s.url("/v1/collections/dl/experiences"),
        &json!({"experiences": rows}),
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    s
}

/// A query made from a stored experience that drove fast: the same scene (so it retrieves that
/// experience first, whose answer is the fast option) but with a red light in view, which the
/// MLN's hard rule `SolidRedLight => !Fast` forbids.
fn red_light_query(rows: &[Value]) -> (Value, Vec<char>) {
    let fast = rows
        .iter()
        .find(|r| {
            r["payload"]["action_predicates"]
                .as_array()
                .unwrap()
                .contains(&json!("Fast"))
        })
        .expect("a fast experience among the synthetic ones");
    let mut q = fast.clone();
    q.as_object_mut().unwrap().remove("id");
    let preds: Vec<Value> = std::iter::once(json!("SolidRedLight"))
        .chain(
            q["predicates"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|p| p.as_str().unwrap().starts_with("HCS"))
                .cloned(),
        )
        .collect();
    q["predicates"] = json!(preds);
    let options = safeauto_pipeline::parser::drivelm_options(
        q["payload"]["behavior_question"].as_str().unwrap(),
    );
    let fast_letters = options
        .iter()
        .filter(|o| o.predicates.iter().any(|p| p == "Fast"))
        .map(|o| o.letter)
        .collect();
    (q, fast_letters)
}

/// What any DriveLM outcome must satisfy for this query.
fn assert_red_light_outcome(o: &Value, q: &Value, fast_letters: &[char]) {
    let question = q["payload"]["behavior_question"].as_str().unwrap();
    let letters: Vec<char> = safeauto_pipeline::parser::drivelm_options(question)
        .iter()
        .map(|o| o.letter)
        .collect();
    let behavior = o["behavior"]
        .as_str()
        .expect("an option letter")
        .chars()
        .next()
        .unwrap();
    assert!(
        letters.contains(&behavior),
        "{behavior} among {letters:?}: {o}"
    );
    // The neighbour it copies drove fast: the MLN rules that out and the re-ask avoids it.
    assert!(
        o["trace"]["predicates_before"]
            .as_array()
            .unwrap()
            .contains(&json!("Fast")),
        "{o}"
    );
    assert_eq!(o["trace"]["reprompted"], true, "{o}");
    let removed: Vec<char> = o["removed_options"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap().chars().next().unwrap())
        .collect();
    for f in fast_letters {
        assert!(removed.contains(f), "fast option {f} removed: {o}");
    }
    assert!(!removed.contains(&behavior), "{o}");
    assert!(
        !o["behavior_predicates"]
            .as_array()
            .unwrap()
            .contains(&json!("Fast")),
        "{o}"
    );
    assert!(
        o["motion"].as_str().unwrap().starts_with("Position: [("),
        "{o}"
    );
    assert!(!o["safe_actions"].as_str().unwrap().is_empty(), "{o}");
}

#[tokio::test]
async fn drivelm_drive_through_rest_and_cli() {
    let dir = tempfile::tempdir().unwrap();
    let rows = synth_rows(dir.path(), 120);
    let (q, fast_letters) = red_light_query(&rows);
    assert!(!fast_letters.is_empty());

    let data = dir.path().join("rest");
    let s = drivelm_server(&data, &rows).await;

    let body = json!({"experience": q, "k": 1});
    let (st, o) = post(&s.url("/v1/collections/dl/drive"), &body).await;
    assert_eq!(st, 200, "{o}");
    assert_red_light_outcome(&o, &q, &fast_letters);

    // /prompt shows the DriveLM conversation with the query's own question.
    let (st, p) = post(&s.url("/v1/collections/dl/prompt"), &body).await;
    assert_eq!(st, 200, "{p}");
    assert_eq!(
        p["conversation"]["turns"][2]["value"],
        q["payload"]["behavior_question"]
    );
    assert_eq!(p["retrieved"].as_array().unwrap().len(), 1);

    let mut no_question = q.clone();
    no_question["payload"]
        .as_object_mut()
        .unwrap()
        .remove("behavior_question");
    let r = post(
        &s.url("/v1/collections/dl/drive"),
        &json!({"experience": no_question}),
    )
    .await;
    assert_error(
        &r,
        400,
        "missing_field",
        Some("experience.payload.behavior_question"),
    );
    let mut bad_images = q.clone();
    bad_images["payload"]["images"] = json!([1, 2]);
    let r = post(
        &s.url("/v1/collections/dl/drive"),
        &json!({"experience": bad_images}),
    )
    .await;
    assert_error(&r, 400, "invalid_type", Some("experience.payload.images"));
    s.stop().await;

    // The CLI on the same data, ingested by `synth --collection`.
    let cli = dir.path().join("cli");
    let cli = cli.to_str().unwrap();
    synth_collection(cli, 120);
    let r = cli_drive(dir.path(), cli, &body, &["--k", "1"]);
    let results = r["results"].as_array().unwrap();
    assert_eq!(results.len(), 1, "{r}");
    assert_red_light_outcome(&results[0], &q, &fast_letters);
}

fn sorted_names(v: &Value) -> Vec<String> {
    let mut names: Vec<String> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_str().unwrap().to_string())
        .collect();
    names.sort();
    names
}

#[tokio::test]
async fn drivelm_learned_policy_trains_as_a_job_and_chooses_the_options_through_rest_and_cli() {
    let dir = tempfile::tempdir().unwrap();
    let rows = synth_rows(dir.path(), 300);
    let queries = held_out(dir.path(), 40);
    let data = dir.path().join("rest");
    let s = drivelm_server(&data, &rows).await;

    // No policy yet: asking for the learned back-end is a 409.
    let drive = s.url("/v1/collections/dl/drive");
    let q0 = json!({"experience": queries[0], "k": 2, "mllm": "learned"});
    assert_error(&post(&drive, &q0).await, 409, "no_policy", Some("mllm"));

    let (st, job) = post(
        &s.url("/v1/collections/dl/train-policy"),
        &json!({"epochs": 30, "ensemble": 1, "k": 4, "seed": 1}),
    )
    .await;
    assert_eq!(st, 202, "{job}");
    let done = wait_job_at(&s.url(&format!("/v1/collections/dl/train-policy/{}", job["id"]))).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let id = done["result"]["policy"].as_str().unwrap().to_string();
    assert!(id.starts_with("drivelm-policy-"), "{done}");
    assert_eq!(done["result"]["rows"], 300, "{done}");
    assert!(done["result"]["train"]["cv_accuracy"].is_number(), "{done}");
    assert_eq!(done["result"]["mln_weights"], json!({}), "{done}");

    // Held-out queries: the policy's chosen option against the generator's true behaviour, and
    // the retrieval answerer's on the same queries as the peer.
    // The file is a DriveLM policy's: a bddx collection asked to drive with it refuses, naming
    // the field, before any retrieval.
    let path = std::path::PathBuf::from(done["result"]["path"].as_str().unwrap());
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    let bx_models = path.ancestors().nth(3).unwrap().join("bx").join("models");
    std::fs::create_dir_all(&bx_models).unwrap();
    std::fs::copy(&path, bx_models.join(path.file_name().unwrap())).unwrap();
    let row: Value = serde_json::from_str(
        std::fs::read_to_string(repo().join("examples/data/bddx-real-excerpt-dev.jsonl"))
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    let r = post(
        &s.url("/v1/collections/bx/drive"),
        &json!({"bddx_real": row, "policy": id}),
    )
    .await;
    assert_error(&r, 400, "invalid_value", Some("policy"));
    assert!(
        r.1["error"]["message"]
            .as_str()
            .unwrap()
            .contains("drivelm"),
        "{}",
        r.1
    );

    let learned = format!("learned:{id}");
    let (mut right, mut retrieval_right) = (0, 0);
    for q in &queries {
        let truth = sorted_names(&q["payload"]["action_predicates"]);
        let body = json!({"experience": q, "k": 2, "mllm": "learned"});
        let (st, o) = post(&drive, &body).await;
        assert_eq!(st, 200, "{o}");
        assert_eq!(o["trace"]["mllm"].as_str(), Some(learned.as_str()), "{o}");
        assert_eq!(
            o["trace"]["retrieved_ids"].as_array().map(Vec::len),
            Some(4),
            "the policy's own k: {o}"
        );
        right += usize::from(sorted_names(&o["behavior_predicates"]) == truth);
        let body = json!({"experience": q, "k": 4, "mllm": "retrieval"});
        let (st, o) = post(&drive, &body).await;
        assert_eq!(st, 200, "{o}");
        retrieval_right += usize::from(sorted_names(&o["behavior_predicates"]) == truth);
    }
    assert!(
        right >= 36,
        "learned {right}/40 right (retrieval {retrieval_right}/40)"
    );

    // A hard rule still binds it: with a red light in view no chosen option drives fast, and an
    // answer that did was asked again without the fast options.
    let (q, fast_letters) = red_light_query(&rows);
    let body = json!({"experience": q, "k": 4, "mllm": "learned"});
    let (st, o) = post(&drive, &body).await;
    assert_eq!(st, 200, "{o}");
    assert!(
        !sorted_names(&o["behavior_predicates"]).contains(&"Fast".to_string()),
        "{o}"
    );
    let behavior = o["behavior"].as_str().unwrap().chars().next().unwrap();
    assert!(!fast_letters.contains(&behavior), "{o}");
    if sorted_names(&o["trace"]["predicates_before"]).contains(&"Fast".to_string()) {
        assert_eq!(o["trace"]["reprompted"], true, "{o}");
    }
    s.stop().await;

    // The CLI trains its own on the same rows and drives with it.
    let cli = dir.path().join("cli");
    let cli = cli.to_str().unwrap();
    synth_collection(cli, 300);
    let t = run_json(&[
        "train-policy",
        "--data",
        cli,
        "--collection",
        "dl",
        "--epochs",
        "30",
        "--ensemble",
        "1",
        "--k",
        "4",
        "--seed",
        "1",
        "--json",
    ]);
    assert!(
        t["policy"].as_str().unwrap().starts_with("drivelm-policy-"),
        "{t}"
    );
    let body = json!({"experience": queries[1], "k": 1});
    let r = cli_drive(dir.path(), cli, &body, &["--mllm", "learned"]);
    let cli_learned = format!("learned:{}", t["policy"].as_str().unwrap());
    assert_eq!(r["mllm"].as_str(), Some(cli_learned.as_str()), "{r}");
    let results = r["results"].as_array().unwrap();
    assert_eq!(
        results[0]["trace"]["retrieved_ids"]
            .as_array()
            .map(Vec::len),
        Some(4),
        "{r}"
    );
    assert!(results[0]["behavior"].is_string(), "{r}");

    // `eval drive` scores the held-out rows, with the retrieval answerer on the same rows.
    let q_file = dir.path().join("held-out.jsonl");
    let e = run_json(&[
        "eval",
        "drive",
        "--data",
        cli,
        "--collection",
        "dl",
        "--queries",
        q_file.to_str().unwrap(),
        "--mllm",
        "learned",
        "--json",
    ]);
    assert_eq!(e["n"], 40, "{e}");
    assert_eq!(e["mllm"].as_str(), Some(cli_learned.as_str()), "{e}");
    assert_eq!(e["peer"]["mllm"], "retrieval", "{e}");
    assert!(e["accuracy"].as_f64().unwrap() >= 0.9, "{e}");
    assert_eq!(e["hard_violations_after"], 0, "{e}");
    let ratio = e["accuracy"].as_f64().unwrap() / e["peer"]["accuracy"].as_f64().unwrap();
    assert!(
        (e["peer"]["accuracy_ratio"].as_f64().unwrap() - ratio).abs() < 1e-12,
        "{e}"
    );
}
