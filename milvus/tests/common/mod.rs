//! Shared setup of the integration tests: the server under test, a small spec, seeded rows.
#![allow(dead_code)]

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use safeauto_milvus::{
    ClientConfig, CollectionSpec, Consistency, MilvusClient, RemoteCollection, Row, Scalar,
    ScalarKind,
};
use serde_json::json;

pub const DIM: usize = 8;
pub const PREDICATES: usize = 20;

/// The server given by `SAFEAUTO_MILVUS_URL`, or `None` (after saying why) when unset.
pub fn server_url(test: &str) -> Option<String> {
    safeauto_testing::env_or_skip(
        "SAFEAUTO_MILVUS_URL",
        test,
        "start a server with milvus/scripts/milvus-server.sh run -- cargo test ...",
    )
}

/// A client reading at `Session` consistency: it sees its own writes without waiting a server
/// time tick per read (as `Strong` does), which keeps the suite fast. The tests of visibility,
/// rollback and administration use the default (`Strong`) themselves.
pub async fn client(url: &str) -> MilvusClient {
    let cfg = ClientConfig {
        consistency: Consistency::Session,
        ..ClientConfig::default()
    };
    MilvusClient::connect(url, cfg)
        .await
        .expect("connect to the test server")
}

pub fn spec() -> CollectionSpec {
    CollectionSpec::new(DIM, PREDICATES)
        .scalar("video_id", ScalarKind::VarChar { max_len: 256 })
        .scalar("speed", ScalarKind::Double)
        .raw("control", 4)
        .raw("video", 16)
}

/// A collection name unique to this test run, dropped first if a previous run left it.
pub async fn fresh(client: &MilvusClient, tag: &str, spec: &CollectionSpec) -> RemoteCollection {
    let name = format!("t_{tag}_{}", std::process::id());
    client.drop_collection(&name).await.expect("drop leftover");
    client
        .create_collection(&name, spec)
        .await
        .expect("create test collection")
}

pub fn unit(rng: &mut Xoshiro256PlusPlus, dim: usize) -> Vec<f32> {
    let v: Vec<f32> = (0..dim).map(|_| StandardNormal.sample(rng)).collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
    v.into_iter().map(|x| x / n).collect()
}

/// `n` rows with ids `{prefix}{i}`, 4 video ids, speeds 0..n, random predicates; every third
/// row has no text, every fifth no `video` modality, every seventh no `note` in its payload.
pub fn rows(prefix: &str, n: usize, seed: u64) -> Vec<Row> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    (0..n)
        .map(|i| {
            let mut r = Row::new(format!("{prefix}{i:04}"), unit(&mut rng, DIM));
            let video = format!("vid-{}", i % 4);
            r.predicates = (0..PREDICATES as u16).filter(|_| rng.random_bool(0.3)).collect();
            r.scalars = BTreeMap::from([
                ("video_id".to_string(), Scalar::Str(video.clone())),
                ("speed".to_string(), Scalar::Float(i as f64)),
            ]);
            let mut payload = json!({"video_id": video, "split": if i % 2 == 0 {"train"} else {"dev"}, "step": i, "tags": [format!("t{}", i % 4), "all", i % 9]});
            if i % 7 != 0 {
                payload["note"] = json!(format!("n{}", i % 3));
            }
            r.payload = payload;
            r.text = (i % 3 != 0).then(|| format!("the car {i} stops"));
            r.raw.insert("control".into(), (0..4).map(|j| (i * 4 + j) as f32 * 0.5).collect());
            if i % 5 != 0 {
                r.raw.insert("video".into(), unit(&mut rng, 16));
            }
            r.lsn = i as u64 + 1;
            r
        })
        .collect()
}
