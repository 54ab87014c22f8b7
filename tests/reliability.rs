//! Reliability end to end, through the binary: `check` and `repair --salvage` on a damaged log,
//! one `serve` per data directory, a full disk answered 507 without server paths, and a bounded
//! crash campaign (10 kill -9 trials).

mod common;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

use safeauto_testing::Tmpfs;
use serde_json::{json, Value};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_safeauto-db"))
}

/// Run the binary; (exit success, stdout as JSON, stderr).
fn run(args: &[&str], data: &Path) -> (bool, Value, String) {
    let out = bin().args(args).arg("--data").arg(data).output().unwrap();
    let v = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    (
        out.status.success(),
        v,
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn experiences(batch: usize, n: usize) -> Vec<Value> {
    (0..n)
        .map(|i| {
            let control: Vec<f64> = (0..28).map(|j| (batch * 10 + i + j) as f64 * 0.1).collect();
            json!({"id": format!("b{batch}-{i}"), "control": control, "payload": {"batch": batch}})
        })
        .collect()
}

#[test]
fn check_finds_a_damaged_log_and_repair_salvages_it() {
    let dir = tempfile::tempdir().unwrap();
    {
        let svc = safeauto_db::data::open(dir.path()).unwrap();
        let c = svc
            .create("bx", safeauto_storage::Schema::builtin("bddx").unwrap())
            .unwrap();
        for b in 0..5 {
            let body = json!({"experiences": experiences(b, 4)}).to_string();
            let batch = safeauto_db::api::ingest::from_json(body.as_bytes(), c.schema()).unwrap();
            c.upsert(batch).unwrap();
        }
    }
    let (ok, rep, _) = run(&["check", "--json"], dir.path());
    assert!(ok, "{rep}");
    assert_eq!(rep["status"], "ok");
    let log = dir.path().join("collections/bx/wal-000000.log");
    let mut bytes = std::fs::read(&log).unwrap();
    let recs = safeauto_storage::wal::scan(&bytes, 0).records;
    bytes[recs[2].offset as usize + 40] ^= 0x01;
    std::fs::write(&log, &bytes).unwrap();

    let (ok, rep, stderr) = run(&["check", "--json"], dir.path());
    assert!(!ok, "check must fail on a damaged log");
    assert!(stderr.contains("damaged"), "{stderr}");
    assert_eq!(rep["status"], "error");
    let files = rep["collections"][0]["files"].as_array().unwrap();
    let logf = files.iter().find(|f| f["kind"] == "log").unwrap();
    assert_eq!(logf["file"], "collections/bx/wal-000000.log");
    assert_eq!(logf["log"]["damage"][0]["offset"], recs[2].offset);
    assert!(!rep.to_string().contains(&*dir.path().to_string_lossy()));
    // The human report names the file too.
    let out = bin()
        .args(["check", "--data"])
        .arg(dir.path())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("ERROR") && text.contains("wal-000000.log"),
        "{text}"
    );

    let (ok, _, stderr) = run(&["repair", "--collection", "bx"], dir.path());
    assert!(!ok && stderr.contains("--salvage"), "{stderr}");
    let (ok, rep, stderr) = run(
        &["repair", "--collection", "bx", "--salvage", "--json"],
        dir.path(),
    );
    assert!(ok, "{stderr}");
    assert_eq!(rep["salvage"]["records_kept"], 4);
    assert_eq!(rep["salvage"]["lost"][0]["count"], 1);
    assert_eq!(rep["salvage"]["lost"][0]["after_lsn"], 2);
    assert_eq!(rep["check"]["status"], "ok");
    let (ok, _, _) = run(&["check", "--collection", "bx"], dir.path());
    assert!(ok);
    let svc = safeauto_db::data::open(dir.path()).unwrap();
    let c = svc.collection("bx").unwrap();
    assert_eq!(c.store().read().len(), 16);
    assert!(c.get("b2-0").is_err() && c.get("b3-0").is_ok());
}

#[test]
fn a_second_serve_on_the_same_data_directory_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut first = bin()
        .args(["serve", "--addr", "127.0.0.1:0", "--data"])
        .arg(dir.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(first.stdout.take().unwrap()).lines();
    let listening = lines.next().unwrap().unwrap();
    assert!(listening.starts_with("listening on "), "{listening}");
    let out = bin()
        .args(["serve", "--addr", "127.0.0.1:0", "--data"])
        .arg(dir.path())
        .output()
        .unwrap();
    let _ = first.kill();
    let _ = first.wait();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("in use by another process"), "{stderr}");
}

#[tokio::test]
async fn a_full_disk_answers_507_without_server_paths_and_recovers() {
    let fs_ = match Tmpfs::mount(3 << 20) {
        Ok(t) => t,
        Err(why) => {
            println!("skipped: cannot mount a tmpfs to fill ({why})");
            return;
        }
    };
    let root = fs_.path().to_path_buf();
    let s = common::TestServer::start(&root).await;
    let (st, _) = common::post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    assert_eq!(st, 201);
    let filler = root.join("filler");
    std::fs::write(&filler, vec![0u8; 1 << 20]).unwrap();
    let url = s.url("/v1/collections/bx/experiences");
    let mut b = 0;
    let (st, body) = loop {
        let (st, body) = common::post(&url, &json!({"experiences": experiences(b, 50)})).await;
        if st != 200 {
            break (st, body);
        }
        b += 1;
        assert!(b < 10_000, "the disk never filled");
    };
    assert_eq!(st, 507, "{body}");
    assert_eq!(body["error"]["code"], "insufficient_storage");
    let msg = body["error"]["message"].as_str().unwrap();
    assert!(!msg.contains(&*root.to_string_lossy()), "{msg}");
    std::fs::remove_file(&filler).unwrap();
    let (st, body) = common::post(&url, &json!({"experiences": experiences(b, 50)})).await;
    assert_eq!(st, 200, "writes resume once space returns: {body}");
    let (st, got) = common::get(&s.url(&format!("/v1/collections/bx/experiences/b{b}-49"))).await;
    assert_eq!(st, 200, "{got}");
    s.stop().await;
}

#[test]
fn ten_crash_trials_lose_nothing() {
    let out = bin()
        .args([
            "bench",
            "crash",
            "--trials",
            "10",
            "--max-kill-ms",
            "150",
            "--seed",
            "7",
            "--json",
        ])
        .output()
        .unwrap();
    let rep: Value = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    assert!(
        out.status.success(),
        "{rep}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(rep["trials"], 10);
    assert!(rep["acked_batches"].as_u64().unwrap() > 0, "{rep}");
    for k in [
        "lost",
        "corrupted",
        "half_visible",
        "unopenable",
        "index_errors",
    ] {
        assert_eq!(rep[k], 0, "{k}: {rep}");
    }
    assert_eq!(rep["kills_by_phase"]["compaction"], 2);
}
