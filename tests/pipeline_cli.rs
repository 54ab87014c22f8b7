//! The pipeline commands of the binary: `mln check/infer`, `eval parser/control/drive`, `drive`.

mod common;

use common::{bddx_files, repo, BIN};
use std::path::Path;
use std::process::{Command, Output};

use serde_json::{json, Value};

fn schemas(f: &str) -> String {
    repo().join("schemas").join(f).display().to_string()
}

fn output(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().expect("run binary")
}

fn run(args: &[&str]) -> Value {
    common::run_json(args)
}

fn lines(n: usize, path: &Path) -> usize {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .take(n)
        .count()
}

#[test]
fn mln_check_and_infer() {
    let r = run(&[
        "mln",
        "check",
        &schemas("bddx.mln"),
        "--worlds",
        &schemas("bddx.worlds"),
        "--json",
    ]);
    assert_eq!(
        (r["actions"].as_u64(), r["worlds"].as_u64()),
        (Some(16), Some(76)),
        "{r}"
    );
    assert_eq!(
        r["hard_formulas"].as_u64().unwrap() + r["soft_formulas"].as_u64().unwrap(),
        35
    );

    let dir = tempfile::tempdir().unwrap();
    // Mixing ^ and v without parentheses: a warning, an error naming the line under --strict.
    let rules = dir.path().join("mixed.mln");
    std::fs::write(
        &rules,
        "Stop(s)\nKeep(s)\n*A(s)\n*B(s)\n1.0 A(x) ^ B(x) v Stop(x)\n",
    )
    .unwrap();
    let r = run(&["mln", "check", rules.to_str().unwrap(), "--json"]);
    assert_eq!(r["warnings"].as_array().unwrap().len(), 1, "{r}");
    let out = output(&["mln", "check", rules.to_str().unwrap(), "--strict"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("mixed.mln") && err.contains(":5:"), "{err}");

    let ev = dir.path().join("e.json");
    std::fs::write(
        &ev,
        json!({"SolidRedLight": true, "HCSKeep": true, "MLLMAccelerate": true}).to_string(),
    )
    .unwrap();
    let r = run(&[
        "mln",
        "infer",
        "--rules",
        &schemas("bddx.mln"),
        "--worlds",
        &schemas("bddx.worlds"),
        "--weights",
        &schemas("bddx.weights"),
        "--evidence",
        ev.to_str().unwrap(),
        "--json",
    ]);
    let map: Vec<String> = serde_json::from_value(r["map_world"].clone()).unwrap();
    assert!(
        !map.is_empty() && !map.contains(&"Accelerate".to_string()),
        "{r}"
    );
    assert_eq!(
        r["marginals"]["Accelerate"].as_f64(),
        Some(0.0),
        "a hard rule rules it out: {r}"
    );
    let total: f64 = r["world_probabilities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["probability"].as_f64().unwrap())
        .sum();
    assert!((total - 1.0).abs() < 1e-9);

    std::fs::write(&ev, json!({"PurpleLight": true}).to_string()).unwrap();
    let out = output(&[
        "mln",
        "infer",
        "--rules",
        &schemas("bddx.mln"),
        "--worlds",
        &schemas("bddx.worlds"),
        "--evidence",
        ev.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("PurpleLight"));
}

#[test]
fn eval_parser_on_bddx_real() {
    let (train, dev, full) = bddx_files();
    let r = run(&[
        "eval",
        "parser",
        "--queries",
        train.to_str().unwrap(),
        "--queries",
        dev.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(
        r["n"].as_u64().unwrap() as usize,
        lines(usize::MAX, &train) + lines(usize::MAX, &dev)
    );
    let acc = r["accuracy"].as_f64().unwrap();
    assert!(
        acc >= if full { 0.9 } else { 0.85 },
        "parser accuracy {acc}"
    );
    let c = r["confusions"].as_array().unwrap();
    assert!(!c.is_empty() && c[0]["count"].as_u64() >= c[c.len() - 1]["count"].as_u64());
}

#[test]
fn eval_control_on_a_tiny_pair() {
    let dir = tempfile::tempdir().unwrap();
    let pred = dir.path().join("pred.json");
    let gt = dir.path().join("gt.json");
    std::fs::write(&pred, json!([{"image_id": "1", "caption": "Speed: 2.0 Course: 1.0"}, {"image_id": 2, "caption": "no numbers here"}, {"image_id": "9", "caption": "Speed: 1.0 Course: 0.0"}]).to_string()).unwrap();
    std::fs::write(
        &gt,
        json!({"1": {"speed": 2.5, "course": 1.25}, "2": {"speed": 1.0, "course": 0.0}})
            .to_string(),
    )
    .unwrap();
    let args = [
        "eval",
        "control",
        "--pred",
        pred.to_str().unwrap(),
        "--gt",
        gt.to_str().unwrap(),
        "--json",
    ];
    let r = run(&args);
    assert_eq!(
        (
            r["n"].as_u64(),
            r["unparsable"].as_u64(),
            r["extra"].as_u64()
        ),
        (Some(2), Some(1), Some(1)),
        "{r}"
    );
    assert!((r["speed"]["rmse"].as_f64().unwrap() - 0.5).abs() < 1e-9);
    assert!((r["course"]["rmse"].as_f64().unwrap() - 0.25).abs() < 1e-9);
    let mut halved = args.to_vec();
    halved.push("--halved-course");
    let r = run(&halved);
    assert!(
        (r["course"]["rmse"].as_f64().unwrap() - 0.5).abs() < 1e-9,
        "course x2: {r}"
    );
    std::fs::write(&pred, "{not json").unwrap();
    let out = output(&args);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("predictions"));
}

#[test]
fn eval_drive_and_drive_on_bddx_real() {
    let (train, dev, _) = bddx_files();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().to_str().unwrap();
    common::import_bddx(data, &train);
    let r = run(&[
        "eval",
        "drive",
        "--data",
        data,
        "--collection",
        "bx",
        "--queries",
        dev.to_str().unwrap(),
        "--limit",
        "60",
        "--rules",
        "improved",
        "--json",
    ]);
    assert_eq!(
        (r["n"].as_u64(), r["failed"].as_u64()),
        (Some(60), Some(0)),
        "{r}"
    );
    assert_eq!(
        r["violation_rate_after"].as_f64(),
        Some(0.0),
        "the MLN re-prompt removes hard violations: {r}"
    );
    for k in [
        "action_accuracy_before",
        "action_accuracy_after",
        "reprompt_rate",
    ] {
        let v = r[k].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&v), "{k} = {v}");
    }
    assert!(
        r["action_accuracy_before"].as_f64().unwrap() > 0.1,
        "the retrieval policy is better than nothing: {r}"
    );
    assert!(
        r["speed"]["rmse"].as_f64().unwrap() > 0.0
            && r["kinematic"]["speed"]["rmse"].as_f64().is_some()
    );

    let r = run(&[
        "drive",
        "--data",
        data,
        "--collection",
        "bx",
        "--bddx-real",
        dev.to_str().unwrap(),
        "--limit",
        "2",
        "--k",
        "3",
        "--json",
    ]);
    let results = r["results"].as_array().unwrap();
    assert_eq!(results.len(), 2);
    let dev_text = std::fs::read_to_string(&dev).unwrap();
    let first: Value = serde_json::from_str(dev_text.lines().next().unwrap()).unwrap();
    for o in results {
        assert_eq!(
            o["trace"]["retrieved_ids"].as_array().unwrap().len(),
            3,
            "{o}"
        );
        assert!(
            o["speed"].as_f64().is_some() && !o["trace"]["verdicts"].as_array().unwrap().is_empty()
        );
    }
    assert!(!results[0]["trace"]["retrieved_ids"]
        .as_array()
        .unwrap()
        .contains(&first["id"]));

    // An OpenAI endpoint nobody listens on: the drive fails at the action stage, with a message.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let url = format!("http://127.0.0.1:{port}/v1");
    let out = output(&[
        "drive",
        "--data",
        data,
        "--collection",
        "bx",
        "--bddx-real",
        dev.to_str().unwrap(),
        "--mllm",
        "openai",
        "--mllm-url",
        &url,
        "--mllm-retries",
        "0",
    ]);
    assert!(!out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("FAILED at \"action\"") && text.contains("unreachable"),
        "{text}"
    );
}

/// `train-policy` saves a policy under the collection's models directory; `eval drive` and
/// `drive --mllm learned` load it (the newest, or by id) and answer through the MLN loop.
#[test]
fn train_policy_then_drive_with_it() {
    let ex = repo().join("examples/data");
    let (train, dev) = (
        ex.join("bddx-real-excerpt-train.jsonl"),
        ex.join("bddx-real-excerpt-dev.jsonl"),
    );
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().to_str().unwrap();
    common::import_bddx(data, &train);
    let missing = output(&[
        "eval",
        "drive",
        "--data",
        data,
        "--collection",
        "bx",
        "--queries",
        dev.to_str().unwrap(),
        "--mllm",
        "learned",
    ]);
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("train-policy"));

    let t = run(&[
        "train-policy",
        "--data",
        data,
        "--collection",
        "bx",
        "--epochs",
        "10",
        "--ensemble",
        "1",
        "--json",
    ]);
    let id = t["policy"].as_str().unwrap().to_string();
    assert_eq!(
        t["rows"].as_u64(),
        Some(lines(10_000, &train) as u64 - t["skipped"].as_u64().unwrap())
    );
    let path = std::path::PathBuf::from(t["path"].as_str().unwrap());
    assert!(
        path.starts_with(dir.path()) && path.parent().unwrap().ends_with("models"),
        "{t}"
    );
    assert!(path.exists());
    for rules in ["paper", "improved"] {
        assert!(t["mln_weights"][rules]["weight"].as_f64().is_some(), "{t}");
    }

    let drive = |rules: &str, mllm: &[&str]| {
        let mut args = vec![
            "eval",
            "drive",
            "--data",
            data,
            "--collection",
            "bx",
            "--queries",
            dev.to_str().unwrap(),
            "--rules",
            rules,
            "--json",
        ];
        args.extend_from_slice(mllm);
        run(&args)
    };
    for rules in ["paper", "improved"] {
        let learned = drive(rules, &["--mllm", "learned", "--policy", &id]);
        let retrieval = drive(rules, &["--mllm", "retrieval"]);
        assert_eq!(
            learned["mllm"].as_str(),
            Some(format!("learned:{id}").as_str())
        );
        assert_eq!(
            learned["options"]["k"].as_u64(),
            Some(8),
            "the policy's own k: {learned}"
        );
        assert_eq!(
            (learned["n"].as_u64(), learned["failed"].as_u64()),
            (Some(140), Some(0))
        );
        assert_eq!(
            learned["violation_rate_after"].as_f64(),
            Some(0.0),
            "{learned}"
        );
        let f = |r: &Value, k: &str| r[k].as_f64().unwrap();
        // Combined with the MLN, not overruled by its MAP world as the retrieval policy is.
        assert!(
            f(&learned, "reprompt_rate") < f(&retrieval, "reprompt_rate"),
            "{rules}"
        );
        assert!(
            learned["speed"]["rmse"].as_f64().unwrap()
                < retrieval["speed"]["rmse"].as_f64().unwrap(),
            "{rules}: {learned}"
        );
    }

    let r = run(&[
        "drive",
        "--data",
        data,
        "--collection",
        "bx",
        "--bddx-real",
        dev.to_str().unwrap(),
        "--limit",
        "2",
        "--mllm",
        "learned",
        "--json",
    ]);
    assert_eq!(
        r["mllm"].as_str(),
        Some(format!("learned:{id}").as_str()),
        "the newest policy"
    );
    for o in r["results"].as_array().unwrap() {
        assert!(o["trace"]["combined"]["world"].is_array(), "{o}");
        assert!(!o["justification"].as_str().unwrap().is_empty());
        assert_eq!(o["trace"]["retrieved_ids"].as_array().unwrap().len(), 8);
    }
}
