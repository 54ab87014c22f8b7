//! The binary end to end: crash safety under kill -9, importing and querying bddx-real through
//! the CLI and REST, and the demo.

mod common;

use common::{bddx_files, create_bx_blocking, BIN};
use std::path::Path;
use std::process::{Child, Command};

use serde_json::{json, Value};

fn run(args: &[&str]) -> Value {
    common::run_json(args)
}

fn serve(data: &Path) -> (Child, String) {
    common::spawn_serve(data, &[])
}

fn exp(id: &str, speed: f64) -> Value {
    json!({"id": id, "control": (0..28).map(|i| speed + i as f64 * 0.01).collect::<Vec<_>>(), "predicates": ["HCSKeep"]})
}

#[test]
fn acknowledged_writes_survive_kill_9() {
    let dir = tempfile::tempdir().unwrap();
    let (mut child, base) = serve(dir.path());
    let client = reqwest::blocking::Client::new();
    create_bx_blocking(&client, &base);
    let mut acked = Vec::new();
    for b in 0..20 {
        let batch: Vec<Value> = (0..50)
            .map(|i| exp(&format!("e{b}-{i}"), b as f64))
            .collect();
        let r = client
            .post(format!("{base}/v1/collections/bx/experiences"))
            .json(&json!({"experiences": batch}))
            .send()
            .unwrap();
        assert_eq!(r.status(), 200);
        acked.extend((0..50).map(|i| format!("e{b}-{i}")));
    }
    child.kill().unwrap(); // SIGKILL: no shutdown hooks run
    child.wait().unwrap();
    let (mut child, base) = serve(dir.path());
    let info: Value = client
        .get(format!("{base}/v1/collections/bx"))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(info["experiences"], acked.len());
    for id in acked.iter().step_by(97) {
        let r = client
            .get(format!("{base}/v1/collections/bx/experiences/{id}"))
            .send()
            .unwrap();
        assert_eq!(r.status(), 200, "{id} lost");
    }
    child.kill().unwrap();
    child.wait().unwrap();
}

#[test]
fn import_bddx_real_and_query_it_through_cli_and_rest() {
    let (train, dev, full) = bddx_files();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().to_str().unwrap();
    let r = common::import_bddx(data, &train);
    let n_train = std::fs::read_to_string(&train)
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .count();
    assert_eq!(r["imported"], n_train);
    if full {
        assert_eq!(n_train, 1919);
    }
    let r = run(&[
        "query",
        "--data",
        data,
        "--collection",
        "bx",
        "--bddx-real",
        dev.to_str().unwrap(),
        "--limit",
        "4",
        "--k",
        "2",
        "--exclude-same-video",
        "--json",
    ]);
    let results = r.as_array().unwrap();
    assert_eq!(results.len(), 4);
    for q in results {
        let hits = q["result"]["hits"].as_array().unwrap();
        assert_eq!(hits.len(), 2);
        assert!(hits[0]["payload"]["action"].is_string());
        assert!(
            hits[0]["payload"]["action_predicates"].is_array(),
            "labels stay in the payload"
        );
    }
    // The same collection over REST, queried with a dev row's control and predicates.
    let (mut child, base) = serve(dir.path());
    let row: Value = serde_json::from_str(
        std::fs::read_to_string(&dev)
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    let e = safeauto_db::data::bddx::bddx_real_row(&row, 1).unwrap();
    let body = json!({"control": e["control"], "predicates": e["predicates"], "k": 3,
                      "filter": {"exclude_payload": {"video_id": row["video_id"]}}});
    let resp: Value = reqwest::blocking::Client::new()
        .post(format!("{base}/v1/collections/bx/query"))
        .json(&body)
        .send()
        .unwrap()
        .json()
        .unwrap();
    child.kill().unwrap();
    child.wait().unwrap();
    let hits = resp["hits"].as_array().unwrap();
    assert_eq!(hits.len(), 3);
    assert!(hits
        .iter()
        .all(|h| h["payload"]["video_id"] != row["video_id"]));
    assert_eq!(
        resp["hits"][0]["id"], results[0]["result"]["hits"][0]["id"],
        "CLI and REST agree on the first dev row"
    );
}

#[test]
fn a_bad_line_in_a_cli_ingest_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().to_str().unwrap();
    run(&["create", "--data", data, "--collection", "bx", "--json"]);
    let file = dir.path().join("in.jsonl");
    let mut bad = exp("b", 1.0);
    bad["control"] = json!([1]);
    std::fs::write(&file, format!("{}\n{}\n", exp("a", 1.0), bad)).unwrap();
    let out = Command::new(BIN)
        .args([
            "ingest",
            "--data",
            data,
            "--collection",
            "bx",
            file.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("experiences[1].control") && err.contains("nothing written"),
        "{err}"
    );
    let out = Command::new(BIN)
        .args(["synth", "--n", "0", "--out"])
        .arg(dir.path().join("x"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let info = run(&["create", "--data", data, "--collection", "other", "--json"]);
    assert_eq!(info["experiences"], 0);
}

#[test]
fn demo_runs_offline_and_retrieves_same_action_experiences() {
    let r = run(&["demo", "--n", "600", "--queries", "40", "--json"]);
    assert!(r["synthetic"]["act_at_1"].as_f64().unwrap() > 0.5, "{r}");
    assert_eq!(r["bddx_real_excerpt"]["queries"], 140);
    assert!(r["bddx_real_excerpt"]["act_at_1"].as_f64().unwrap() > 0.2);
}

/// `eval retrieval` on the committed excerpt: the baseline and the paper's projector are scored,
/// and the hidden-label yardsticks behave as yardsticks (a classifier beats the majority answer,
/// rows with the query's own label set are closer in text than random rows).
#[test]
fn eval_retrieval_reports_variants_and_label_yardsticks() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().to_str().unwrap();
    let ex = common::repo().join("examples/data");
    let train = ex.join("bddx-real-excerpt-train.jsonl");
    let dev = ex.join("bddx-real-excerpt-dev.jsonl");
    common::import_bddx(data, &train);
    let r = run(&[
        "eval",
        "retrieval",
        "--data",
        data,
        "--collection",
        "bx",
        "--queries",
        dev.to_str().unwrap(),
        "--variants",
        "baseline,paper",
        "--json",
    ]);
    assert_eq!(r["database"], 380);
    assert_eq!(r["queries"], 140);
    let vs = r["variants"].as_array().unwrap();
    assert_eq!(vs.len(), 2);
    for v in vs {
        let rep = &v["report"];
        let act = rep["act_at_1"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&act), "{v}");
        assert_eq!(rep["at"].as_array().unwrap().len(), 2, "{v}");
        assert!(rep["at"][0]["gain"].as_f64().unwrap().is_finite(), "{v}");
    }
    let c = &r["references"]["classifier"];
    assert!(
        c["query_accuracy"].as_f64().unwrap() > c["majority_accuracy"].as_f64().unwrap() + 0.05,
        "{c}"
    );
    let o = &r["references"]["label_oracle"];
    assert!(o["covered"].as_f64().unwrap() > 0.8, "{o}");
    assert!(o["gain_same_set_random"].as_f64().unwrap() > 0.0, "{o}");
}

/// Every flag and positional of every subcommand, and the missing help lines and examples.
fn help_gaps(cmd: &clap::Command, path: &str, gaps: &mut Vec<String>) {
    for a in cmd.get_arguments() {
        if a.is_hide_set() {
            continue;
        }
        let name = a
            .get_long()
            .map(|l| format!("--{l}"))
            .unwrap_or_else(|| a.get_id().to_string());
        let help = a.get_help().or(a.get_long_help()).map(|h| h.to_string());
        if help.is_none_or(|h| h.trim().is_empty()) {
            gaps.push(format!("{path} {name}: no help line"));
        }
    }
    let example = cmd
        .get_after_help()
        .map(|h| h.to_string())
        .unwrap_or_default();
    if !(example.contains("Example") && example.contains(path)) {
        gaps.push(format!("{path}: no `Example: {path} ...` in --help"));
    }
    for sc in cmd.get_subcommands().filter(|s| s.get_name() != "help") {
        help_gaps(sc, &format!("{path} {}", sc.get_name()), gaps);
    }
}

#[test]
fn every_flag_has_help_and_every_subcommand_an_example() {
    use clap::CommandFactory;
    let mut cmd = safeauto_db::cli::Cli::command();
    cmd.build();
    let mut gaps = Vec::new();
    for sc in cmd.get_subcommands().filter(|s| s.get_name() != "help") {
        help_gaps(sc, &format!("safeauto-db {}", sc.get_name()), &mut gaps);
    }
    assert!(gaps.is_empty(), "{} gaps:\n{}", gaps.len(), gaps.join("\n"));
    // What --help prints carries the example; key values from the environment stay hidden.
    let out = Command::new(BIN)
        .args(["serve", "--help"])
        .env("SAFEAUTO_API_KEY", "help-secret-key")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("Example: "), "{text}");
    assert!(text.contains("SAFEAUTO_API_KEY"), "{text}");
    assert!(!text.contains("help-secret-key"), "{text}");
}

#[test]
fn every_reporting_command_takes_json() {
    use clap::CommandFactory;
    fn leaves(cmd: &clap::Command, path: String, out: &mut Vec<(String, bool)>) {
        let subs: Vec<_> = cmd
            .get_subcommands()
            .filter(|s| s.get_name() != "help")
            .collect();
        if subs.is_empty() {
            out.push((
                path.clone(),
                cmd.get_arguments().any(|a| a.get_long() == Some("json")),
            ));
        }
        for s in subs {
            leaves(s, format!("{path} {}", s.get_name()), out);
        }
    }
    let mut cmd = safeauto_db::cli::Cli::command();
    cmd.build();
    let mut all = Vec::new();
    leaves(&cmd, "safeauto-db".into(), &mut all);
    // `serve` runs a server (its `--print-config` prints JSON); it reports nothing else.
    let missing: Vec<&str> = all
        .iter()
        .filter(|(p, json)| !json && p != "safeauto-db serve")
        .map(|(p, _)| p.as_str())
        .collect();
    assert!(missing.is_empty(), "without --json: {missing:?}");
    assert!(all.len() > 20, "{all:?}");
}

#[test]
fn compact_and_use_embedder_report_json() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    run(&["create", "--data", d, "--collection", "bx", "--json"]);
    let r = run(&["compact", "--data", d, "--collection", "bx", "--json"]);
    assert_eq!(r, json!({"collection": "bx", "compacted": false}));
    let r = run(&[
        "use-embedder",
        "--data",
        d,
        "--collection",
        "bx",
        "baseline",
        "--json",
    ]);
    assert_eq!(r["collection"], "bx");
    assert_eq!(r["embedder"], "baseline", "{r}");
}

#[test]
fn every_serve_flag_has_an_environment_variable() {
    use clap::CommandFactory;
    let mut cmd = safeauto_db::cli::Cli::command();
    cmd.build();
    let serve = cmd.find_subcommand("serve").unwrap();
    let without: Vec<&str> = serve
        .get_arguments()
        .filter_map(|a| a.get_long().filter(|_| a.get_env().is_none()))
        .filter(|l| !["help", "print-config"].contains(l))
        .collect();
    assert!(without.is_empty(), "serve flags without env: {without:?}");
}
