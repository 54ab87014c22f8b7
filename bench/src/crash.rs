//! `safeauto-db bench crash`: the crash campaign. Each trial starts this binary's `serve` as a
//! child process on one data directory, drives one kind of work at it over HTTP (ingest,
//! overwrite, delete, compaction or index build, in turn), kills it with SIGKILL at a random
//! moment, then opens the directory in-process and compares every row with a model of what was
//! acknowledged:
//! - an acknowledged write must be there and identical (else `lost` or `corrupted`);
//! - the one request in flight at the kill may have been applied or not, but a batch is never
//!   partly visible (`half_visible`);
//! - the collection must open (`unopenable`) and its index generation, if any, must answer.
//!
//! Seeded (`--seed`): the workload and the kill delays repeat; where the kill lands in the work
//! depends on the machine's speed.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use clap::Args;
use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde_json::{json, Value};

use safeauto_collection::{Query, Service};
use safeauto_storage::experience::parse_experience;
use safeauto_storage::{Experience, Schema};

use crate::common::percentile;
use crate::error::BenchError;
use crate::harness::Harness;
use crate::output::{emit, Progress};

const COLLECTION: &str = "crash";

#[derive(Args, Debug)]
pub struct CrashArgs {
    /// Kill-and-restart trials, spread over the kinds of work.
    #[arg(long, default_value_t = 100)]
    pub trials: usize,
    /// Seed of the trial schedule and the data.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Longest a trial's work runs before the kill, in milliseconds (each delay is uniform in
    /// 1..=this).
    #[arg(long, default_value_t = 400)]
    pub max_kill_ms: u64,
    /// The served collection compacts in the background at this many rows in its memory tail
    /// (`serve --compact-rows`), so kills also land while a compaction runs beside writes.
    #[arg(long, default_value_t = 60)]
    pub compact_rows: usize,
    /// Keep the data directory here (it must not exist yet) instead of a temporary one.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Print the machine-readable report (JSON) instead of the human one.
    #[arg(long)]
    pub json: bool,
}

/// The kind of work a trial drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Phase {
    Ingest,
    Overwrite,
    Delete,
    Compaction,
    IndexBuild,
}

const PHASES: [Phase; 5] = [
    Phase::Ingest,
    Phase::Overwrite,
    Phase::Delete,
    Phase::Compaction,
    Phase::IndexBuild,
];

impl Phase {
    fn name(self) -> &'static str {
        match self {
            Phase::Ingest => "ingest",
            Phase::Overwrite => "overwrite",
            Phase::Delete => "delete",
            Phase::Compaction => "compaction",
            Phase::IndexBuild => "index_build",
        }
    }
}

/// A request whose answer the kill may have swallowed.
enum Pending {
    Upsert(Vec<Experience>),
    Delete(String),
    /// Compaction and index builds change no row.
    NoRowChange,
}

#[derive(Default)]
struct Totals {
    acked_batches: u64,
    acked_rows: u64,
    acked_deletes: u64,
    acked_compactions: u64,
    acked_index_builds: u64,
    pending_applied: u64,
    pending_dropped: u64,
    lost: u64,
    corrupted: u64,
    half_visible: u64,
    unopenable: u64,
    index_errors: u64,
    http_errors: u64,
    transport_errors_alive: u64,
    /// Kills that left two logs on disk: a compaction was running beside the writes (or had just
    /// committed and not yet removed the sealed log).
    kills_mid_compaction: u64,
    kills: BTreeMap<&'static str, u64>,
    reopen_ms: Vec<f64>,
    ready_ms: Vec<f64>,
}

struct Workload {
    rng: Xoshiro256PlusPlus,
    schema: Schema,
    /// What every acknowledged write says each id holds.
    model: BTreeMap<String, Experience>,
    next_id: u64,
    version: u64,
}

impl Workload {
    /// One experience as sent (JSON) and as the store must keep it.
    fn experience(&mut self, id: String) -> Result<(Value, Experience), BenchError> {
        self.version += 1;
        let speed: f32 = self.rng.random_range(0.0..30.0);
        let control: Vec<f32> = (0..28)
            .map(|i| speed + (i as f32 * 0.37 + self.version as f32).sin())
            .collect();
        let words = &self.schema.predicates;
        let preds: Vec<&String> = words.choose_multiple(&mut self.rng, 2).collect();
        let mut v = json!({
            "id": id,
            "control": control,
            "predicates": preds,
            "text": format!("row {id} version {}", self.version),
            "payload": {"version": self.version, "video_id": format!("v{}", self.version % 7)},
        });
        if self.rng.random_bool(0.1) {
            let video: Vec<f32> = (0..1024)
                .map(|i| ((i as f32) * 0.01 + speed).cos())
                .collect();
            v["video"] = json!(video);
        }
        let e = parse_experience(&v, "", &self.schema)?;
        Ok((v, e))
    }

    fn new_batch(&mut self, max: usize) -> Result<Vec<(Value, Experience)>, BenchError> {
        let n = self.rng.random_range(1..=max);
        (0..n)
            .map(|_| {
                self.next_id += 1;
                let id = format!("e{}", self.next_id);
                self.experience(id)
            })
            .collect()
    }

    fn overwrite_batch(&mut self, max: usize) -> Result<Vec<(Value, Experience)>, BenchError> {
        let ids: Vec<String> = self.model.keys().cloned().collect();
        let n = self.rng.random_range(1..=max).min(ids.len());
        let pick: Vec<String> = ids.choose_multiple(&mut self.rng, n).cloned().collect();
        pick.into_iter().map(|id| self.experience(id)).collect()
    }
}

/// What the HTTP side of a request came to.
enum Sent {
    Acked,
    /// The server answered with an error status: nothing was applied.
    Refused,
    /// No answer: the server died (or the connection failed) with the request in flight.
    NoAnswer,
}

fn send(req: reqwest::blocking::RequestBuilder) -> Sent {
    match req.send() {
        Ok(r) if r.status().is_success() => Sent::Acked,
        Ok(_) => Sent::Refused,
        Err(_) => Sent::NoAnswer,
    }
}

/// Start `serve` on `data`; returns the child, its base URL and how long it took to listen.
fn spawn(
    exe: &Path,
    data: &Path,
    compact_rows: usize,
) -> Result<(Child, String, Duration), BenchError> {
    let t0 = Instant::now();
    let mut child = Command::new(exe)
        .arg("serve")
        .arg("--data")
        .arg(data)
        .args(["--addr", "127.0.0.1:0", "--log", "error"])
        .args(["--compact-rows", &compact_rows.to_string()])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| BenchError::io(exe, e))?;
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| BenchError::Other("child has no stdout".into()))?;
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Some(url) = line.strip_prefix("listening on ") {
                let _ = tx.send(url.trim().to_string());
            }
        }
    });
    match rx.recv_timeout(Duration::from_secs(60)) {
        Ok(base) => Ok((child, base, t0.elapsed())),
        Err(_) => {
            let _ = child.kill();
            let status = child.wait().ok();
            Err(BenchError::Other(format!(
                "serve did not start listening (exit status {status:?})"
            )))
        }
    }
}

/// Drive `phase` at the server until the kill; returns the request in flight at the kill.
fn drive(
    w: &mut Workload,
    t: &mut Totals,
    base: &str,
    phase: Phase,
    killed: &AtomicBool,
) -> Result<Option<Pending>, BenchError> {
    let http = reqwest::blocking::Client::builder()
        .timeout(Duration::from_secs(120))
        .build()
        .map_err(|e| BenchError::Other(format!("http client: {e}")))?;
    let coll = format!("{base}/v1/collections/{COLLECTION}");
    let mut step = 0u64;
    loop {
        step += 1;
        // What to send, and what it does to the model once acknowledged.
        let (req, pending) = match phase {
            Phase::Overwrite if !w.model.is_empty() => {
                let b = w.overwrite_batch(20)?;
                upsert_request(&http, &coll, w.rng.random_bool(0.5), b)
            }
            Phase::Delete if !w.model.is_empty() && !step.is_multiple_of(4) => {
                let ids: Vec<&String> = w.model.keys().collect();
                let id = ids
                    .choose(&mut w.rng)
                    .map(|s| s.to_string())
                    .unwrap_or_default();
                (
                    http.delete(format!("{coll}/experiences/{id}")),
                    Pending::Delete(id),
                )
            }
            Phase::Compaction if step.is_multiple_of(2) => (
                http.post(format!("{coll}/compact")).json(&json!({})),
                Pending::NoRowChange,
            ),
            Phase::IndexBuild if step % 12 == 1 && !w.model.is_empty() => (
                http.post(format!("{coll}/index"))
                    .json(&json!({"m": 8, "ef_construction": 32})),
                Pending::NoRowChange,
            ),
            _ => {
                let max = if phase == Phase::Compaction { 5 } else { 30 };
                let b = w.new_batch(max)?;
                upsert_request(&http, &coll, w.rng.random_bool(0.5), b)
            }
        };
        match send(req) {
            Sent::Acked => match pending {
                Pending::Upsert(b) => {
                    t.acked_batches += 1;
                    t.acked_rows += b.len() as u64;
                    for e in b {
                        w.model.insert(e.id.clone(), e);
                    }
                }
                Pending::Delete(id) => {
                    t.acked_deletes += 1;
                    w.model.remove(&id);
                }
                Pending::NoRowChange if phase == Phase::Compaction => t.acked_compactions += 1,
                Pending::NoRowChange => t.acked_index_builds += 1,
            },
            Sent::Refused => t.http_errors += 1,
            Sent::NoAnswer if killed.load(Ordering::SeqCst) => return Ok(Some(pending)),
            Sent::NoAnswer => {
                // The server is alive but did not answer: wait for the kill, then treat the
                // request like one cut by it.
                t.transport_errors_alive += 1;
                while !killed.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(5));
                }
                return Ok(Some(pending));
            }
        }
        if killed.load(Ordering::SeqCst) {
            return Ok(None);
        }
    }
}

fn upsert_request(
    http: &reqwest::blocking::Client,
    coll: &str,
    ndjson: bool,
    batch: Vec<(Value, Experience)>,
) -> (reqwest::blocking::RequestBuilder, Pending) {
    let (values, exps): (Vec<Value>, Vec<Experience>) = batch.into_iter().unzip();
    let url = format!("{coll}/experiences");
    let req = if ndjson {
        let body: String = values.iter().map(|v| format!("{v}\n")).collect();
        http.post(url)
            .header("content-type", "application/x-ndjson")
            .body(body)
    } else {
        http.post(url).json(&json!({ "experiences": values }))
    };
    (req, Pending::Upsert(exps))
}

/// The write-ahead logs in a collection directory (`wal-NNNNNN.log`).
fn logs_on_disk(dir: &Path) -> usize {
    std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .filter(|e| {
                    let n = e.file_name();
                    let n = n.to_string_lossy();
                    n.starts_with("wal-") && n.ends_with(".log")
                })
                .count()
        })
        .unwrap_or(0)
}

/// Open the directory as a restarted server would and compare it with the model; the model then
/// takes what is on disk (so a fault is counted once). False when the collection did not open
/// (the campaign cannot go on).
fn verify(
    h: &dyn Harness,
    data: &Path,
    w: &mut Workload,
    t: &mut Totals,
    pending: Option<Pending>,
) -> Result<bool, BenchError> {
    let t0 = Instant::now();
    let svc = h.open(data)?;
    t.reopen_ms.push(t0.elapsed().as_secs_f64() * 1e3);
    let c = match svc.collection(COLLECTION) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!(error = %e, "collection did not open after a kill");
            t.unopenable += 1;
            return Ok(false);
        }
    };
    let observed: BTreeMap<String, Experience> = {
        let s = c.store().read();
        s.live()
            .map(|(_, r)| (r.id().to_string(), r.to_experience()))
            .collect()
    };
    match pending {
        Some(Pending::Upsert(b)) => {
            let applied = b.iter().all(|e| observed.get(&e.id) == Some(e));
            let dropped = b.iter().all(|e| observed.get(&e.id) == w.model.get(&e.id));
            if applied {
                t.pending_applied += 1;
                for e in b {
                    w.model.insert(e.id.clone(), e);
                }
            } else if dropped {
                t.pending_dropped += 1;
            } else {
                t.half_visible += 1;
            }
        }
        Some(Pending::Delete(id)) => {
            if observed.contains_key(&id) {
                t.pending_dropped += 1;
            } else {
                t.pending_applied += 1;
                w.model.remove(&id);
            }
        }
        Some(Pending::NoRowChange) | None => {}
    }
    for (id, want) in &w.model {
        match observed.get(id) {
            None => t.lost += 1,
            Some(got) if got != want => t.corrupted += 1,
            Some(_) => {}
        }
    }
    t.corrupted += observed
        .keys()
        .filter(|id| !w.model.contains_key(*id))
        .count() as u64;
    if c.generation().is_some() {
        if let Some(probe) = w.model.values().next() {
            match c.query(&Query::like(probe, &w.schema, 10)) {
                Ok(r) if r.hits.iter().all(|h| observed.contains_key(&h.id)) => {}
                _ => t.index_errors += 1,
            }
        }
    }
    w.model = observed;
    Ok(true)
}

fn stats(v: &[f64]) -> Value {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let mean = if s.is_empty() {
        f64::NAN
    } else {
        s.iter().sum::<f64>() / s.len() as f64
    };
    json!({"mean": mean, "p50": percentile(&s, 50.0), "max": s.last().copied().unwrap_or(f64::NAN)})
}

pub fn run(h: &dyn Harness, a: CrashArgs) -> Result<(), BenchError> {
    let exe = std::env::current_exe().map_err(|e| BenchError::Other(format!("own binary: {e}")))?;
    let tmp = tempfile::tempdir().map_err(|e| BenchError::Other(format!("temp dir: {e}")))?;
    let data = a.data.clone().unwrap_or_else(|| tmp.path().join("data"));
    {
        let svc: Service = h.open(&data)?;
        svc.create(COLLECTION, Schema::builtin("bddx")?)?;
    }
    let mut w = Workload {
        rng: Xoshiro256PlusPlus::seed_from_u64(a.seed),
        schema: Schema::builtin("bddx")?,
        model: BTreeMap::new(),
        next_id: 0,
        version: 0,
    };
    let mut t = Totals::default();
    let bar = Progress::new(a.trials as u64, "crash trials");
    let t0 = Instant::now();
    for trial in 0..a.trials {
        let phase = PHASES[trial % PHASES.len()];
        let delay = Duration::from_millis(w.rng.random_range(1..=a.max_kill_ms.max(1)));
        let (mut child, base, ready) = spawn(&exe, &data, a.compact_rows)?;
        t.ready_ms.push(ready.as_secs_f64() * 1e3);
        let killed = Arc::new(AtomicBool::new(false));
        let k = killed.clone();
        let killer = std::thread::spawn(move || {
            std::thread::sleep(delay);
            // Raised first: a request that fails from here on was cut by the kill.
            k.store(true, Ordering::SeqCst);
            // SIGKILL: no shutdown code runs.
            let _ = child.kill();
            let _ = child.wait();
        });
        let pending = drive(&mut w, &mut t, &base, phase, &killed);
        let _ = killer.join();
        *t.kills.entry(phase.name()).or_default() += 1;
        if logs_on_disk(&data.join("collections").join(COLLECTION)) >= 2 {
            t.kills_mid_compaction += 1;
        }
        let opened = verify(h, &data, &mut w, &mut t, pending?)?;
        bar.inc(1);
        if !opened {
            break;
        }
    }
    bar.finish();
    let wall = t0.elapsed().as_secs_f64();
    let report = json!({
        "trials": a.trials,
        "seed": a.seed,
        "max_kill_ms": a.max_kill_ms,
        "kills_by_phase": t.kills,
        "compact_rows": a.compact_rows,
        "kills_mid_compaction": t.kills_mid_compaction,
        "acked_batches": t.acked_batches,
        "acked_rows": t.acked_rows,
        "acked_deletes": t.acked_deletes,
        "acked_compactions": t.acked_compactions,
        "acked_index_builds": t.acked_index_builds,
        "in_flight_at_kill_applied": t.pending_applied,
        "in_flight_at_kill_dropped": t.pending_dropped,
        "lost": t.lost,
        "corrupted": t.corrupted,
        "half_visible": t.half_visible,
        "unopenable": t.unopenable,
        "index_errors": t.index_errors,
        "http_errors": t.http_errors,
        "transport_errors_alive": t.transport_errors_alive,
        "final_rows": w.model.len(),
        "reopen_ms": stats(&t.reopen_ms),
        "serve_ready_ms": stats(&t.ready_ms),
        "wall_s": wall,
    });
    emit(a.json, &report, || {
        format!(
            "{} trials ({} kills during {}), {} acknowledged batches ({} rows), {} deletes, {} compactions, {} index builds\n\
             lost {}, corrupted {}, half-visible batches {}, unopenable {}, index errors {}\n\
             in flight at the kill: {} applied, {} not; {} kills while a background compaction ran (--compact-rows {}); reopen {:.1} ms mean, {:.1} ms max; {:.1} s",
            a.trials,
            t.kills.values().sum::<u64>(),
            t.kills.keys().copied().collect::<Vec<_>>().join("/"),
            t.acked_batches,
            t.acked_rows,
            t.acked_deletes,
            t.acked_compactions,
            t.acked_index_builds,
            t.lost,
            t.corrupted,
            t.half_visible,
            t.unopenable,
            t.index_errors,
            t.pending_applied,
            t.pending_dropped,
            t.kills_mid_compaction,
            a.compact_rows,
            report["reopen_ms"]["mean"].as_f64().unwrap_or(f64::NAN),
            report["reopen_ms"]["max"].as_f64().unwrap_or(f64::NAN),
            wall
        )
    });
    if t.lost + t.corrupted + t.half_visible + t.unopenable + t.index_errors > 0 {
        return Err(BenchError::Damaged(
            "the crash campaign found lost, corrupted or half-visible writes".into(),
        ));
    }
    Ok(())
}
