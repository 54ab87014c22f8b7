//! The bench harness on a tiny set: sweep shape, ratios against a stand-in peer script, plot.

use safeauto_bench::ann::{self as bench, RecallOptions};
use safeauto_datagen::vectors::LowRank;
use safeauto_index::IndexParams;
use std::path::PathBuf;

/// A stand-in for ann_peers.py: checks its inputs exist with the right sizes, then reports a
/// fixed curve, so the test exercises our file/arg/JSON plumbing without hnswlib.
const FAKE_PEER: &str = r#"
import argparse, json, os
ap = argparse.ArgumentParser()
for f in ("--dir", "--out", "--ef", "--skip"): ap.add_argument(f)
for f in ("--dim", "--k", "--m", "--ef-construction", "--load-threads", "--load-ef"):
    ap.add_argument(f, type=int)
a = ap.parse_args()
n_q = os.path.getsize(os.path.join(a.dir, "queries.f32")) // (4 * a.dim)
assert os.path.getsize(os.path.join(a.dir, "gt.u32")) == 4 * a.k * n_q
pts = [{"library": "fakelib", "ef": int(e), "recall": r, "qps": q}
       for e, r, q in zip(a.ef.split(","), (0.9, 0.96, 0.995), (1000.0, 500.0, 100.0))]
json.dump({"build_seconds": {"fakelib": 1.0}, "points": pts, "missing": []}, open(a.out, "w"))
"#;

#[test]
fn recall_harness_reports_a_monotone_sweep_and_peer_ratios() {
    let python = PathBuf::from("python3");
    if std::process::Command::new(&python)
        .arg("-c")
        .arg("pass")
        .status()
        .is_err()
    {
        eprintln!("skipping: no python3 on PATH");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let script = dir.path().join("fake_peer.py");
    std::fs::write(&script, FAKE_PEER).unwrap();
    let dist = LowRank::new(16, 4, 0.5, 3);
    let v = dist.sample(3000, 1);
    let q = dist.sample(50, 2);
    let opts = RecallOptions {
        k: 10,
        ef_sweep: vec![10, 40, 160],
        work_dir: dir.path().join("work"),
        python: Some(python),
        peer_script: script,
        ..Default::default()
    };
    let params = IndexParams {
        threads: 1,
        ..Default::default()
    };
    let r = bench::recall(&v, &q, 16, &params, &opts, &mut |_| {}).unwrap();
    assert_eq!(r.sweep.len(), 3);
    assert!(r.sweep[0].recall <= r.sweep[2].recall);
    assert!(r.sweep[2].recall >= 0.95, "{:?}", r.sweep);
    assert!(r.exact.bandwidth_gb_s > 0.0 && r.exact.bytes_per_query == 3000 * 16 * 4);
    let peers = r.peers.as_ref().unwrap();
    assert_eq!(peers.points.len(), 3);
    // Peer reaches 0.95 at best 500 QPS and 0.99 at 100 QPS: ratios are ours / that.
    let at95 = r.ratios.iter().find(|x| x.target_recall == 0.95).unwrap();
    assert_eq!(at95.peer_qps, Some(500.0));
    if let (Some(o), Some(ratio)) = (at95.ours_qps, at95.ratio) {
        assert!((ratio - o / 500.0).abs() < 1e-9);
    }
    let svg = dir.path().join("r.svg");
    bench::plot::plot_recall_qps(&r, &svg).unwrap();
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains("safeauto-index") && text.contains("fakelib"));
}
