//! What several benches share: percentiles, posting a body and timing concurrent query
//! clients, the seeded `/query` bodies, and the flags that pick a Milvus comparison.

use std::sync::Arc;
use std::time::Instant;

use clap::Args;
use serde_json::{json, Value};

use safeauto_collection::{BackendSpec, MilvusSpec};
use safeauto_datagen::experiences::{Synth, SynthConfig};

use crate::error::BenchError;

/// Percentile of sorted samples (nearest rank).
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[i.clamp(1, sorted.len()) - 1]
}

/// Where the Milvus half of a comparison runs.
#[derive(Args, Debug, Clone)]
pub struct MilvusArgs {
    /// `embedded` (the default benches) or `milvus`: the same data in an embedded and a
    /// Milvus-backed collection, measured in one run.
    #[arg(long, default_value = "embedded", value_parser = ["embedded", "milvus"])]
    pub backend: String,
    /// The Milvus proxy for --backend milvus.
    #[arg(long, env = "SAFEAUTO_MILVUS_URL")]
    pub milvus_url: Option<String>,
    /// Shards of the Milvus collection.
    #[arg(long, default_value_t = 1)]
    pub milvus_shards: u32,
}

impl MilvusArgs {
    pub fn wanted(&self) -> bool {
        self.backend == "milvus"
    }

    pub fn spec(&self, tag: &str) -> Result<BackendSpec, BenchError> {
        let url = self.milvus_url.clone().ok_or_else(|| {
            BenchError::Input(
                "--backend milvus needs --milvus-url (or $SAFEAUTO_MILVUS_URL)".into(),
            )
        })?;
        Ok(BackendSpec::Milvus(MilvusSpec {
            shards: self.milvus_shards,
            collection: Some(format!("bench_{tag}_{}", std::process::id())),
            ..MilvusSpec::new(url)
        }))
    }
}

/// POST `body` to `url`: the JSON answer, or an error for a failed request or an error status.
pub async fn post(
    client: &reqwest::Client,
    url: &str,
    body: Vec<u8>,
    content_type: &str,
) -> Result<Value, BenchError> {
    let r = client
        .post(url)
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .map_err(|e| BenchError::Other(format!("POST {url}: {e}")))?;
    let status = r.status();
    let v: Value = r
        .json()
        .await
        .map_err(|e| BenchError::Other(format!("POST {url}: bad JSON answer: {e}")))?;
    if !status.is_success() {
        return Err(BenchError::Other(format!("POST {url}: {status}: {v}")));
    }
    Ok(v)
}

/// `requests` query bodies (cycled) sent by `c` concurrent clients: throughput and latency.
pub async fn level(
    client: &reqwest::Client,
    url: &str,
    bodies: &Arc<Vec<String>>,
    requests: usize,
    c: usize,
) -> Result<Value, BenchError> {
    let next = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..c.max(1) {
        let (client, url, bodies, next) = (
            client.clone(),
            url.to_string(),
            bodies.clone(),
            next.clone(),
        );
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= requests {
                    break;
                }
                let t = Instant::now();
                post(
                    &client,
                    &url,
                    bodies[i % bodies.len()].clone().into_bytes(),
                    "application/json",
                )
                .await?;
                lat.push(t.elapsed().as_secs_f64() * 1e3);
            }
            Ok::<Vec<f64>, BenchError>(lat)
        }));
    }
    let mut lat = Vec::new();
    for t in tasks {
        lat.extend(t.await.map_err(|e| BenchError::Other(e.to_string()))??);
    }
    let secs = t0.elapsed().as_secs_f64();
    lat.sort_by(f64::total_cmp);
    Ok(json!({
        "concurrency": c,
        "requests": lat.len(),
        "requests_per_second": lat.len() as f64 / secs,
        "p50_ms": percentile(&lat, 50.0),
        "p99_ms": percentile(&lat, 99.0),
    }))
}

/// 256 seeded query bodies (`/query` JSON) for the HTTP benches.
pub fn query_bodies(seed: u64, video: bool, k: usize, exact: bool) -> Arc<Vec<String>> {
    Arc::new(
        Synth::new(SynthConfig { n: 256, seed: seed + 1, video, id_prefix: "q".into() })
            .map(|r| {
                let j = r.to_json();
                let mut b = json!({"control": j["control"], "predicates": j["predicates"], "k": k, "exact": exact});
                if video {
                    b["video"] = j["video"].clone();
                }
                b.to_string()
            })
            .collect(),
    )
}
