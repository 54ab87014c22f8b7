//! The fuzz entry points, one per target. Each takes the fuzzer's bytes, drives one reader or
//! parser of safeauto-db with them and asserts what must hold for any input (a panic is a
//! finding). Shared with the stable regression test of the main workspace, which includes this
//! file by path, so it uses only crates that test has.
//!
//! File readers get a valid file to start from: the segment and index targets rebuild a small
//! valid file, let the input replace (segment) or patch (index) part of it, and fix the
//! checksums up, so the fuzzer gets past the CRCs to the structural checks and the readers.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::OnceLock;

use safeauto_storage::segment::{self, RowIn, Segment, SegmentMeta};
use safeauto_storage::{wal, Experience, Schema};

/// A scratch directory, in memory where the system has one.
fn scratch() -> tempfile::TempDir {
    let shm = Path::new("/dev/shm");
    let parent = if shm.is_dir() {
        shm.to_path_buf()
    } else {
        std::env::temp_dir()
    };
    // A fuzz target has no error to return: failing to get scratch space ends the run.
    tempfile::Builder::new()
        .prefix("safeauto-fuzz")
        .tempdir_in(parent)
        .unwrap_or_else(|e| panic!("scratch directory: {e}"))
}

/// The log reader: any bytes scan into intact records, damaged ranges and at most one torn
/// tail that together tile the file; LSNs increase; the intact records, framed again as the
/// salvage writes them, scan back whole.
pub fn wal_scan(data: &[u8]) {
    let s = wal::scan(data, 0);
    assert_eq!(s.file_bytes, data.len() as u64);
    let mut spans: Vec<(u64, u64)> = s.records.iter().map(|r| (r.offset, r.end())).collect();
    spans.extend(s.damage.iter().map(|d| (d.offset, d.offset + d.bytes)));
    spans.extend(s.torn.iter().map(|d| (d.offset, d.offset + d.bytes)));
    spans.sort_unstable();
    let mut at = 0;
    for (a, b) in spans {
        assert_eq!(a, at, "spans must tile the file");
        assert!(b > a, "empty span at {a}");
        at = b;
    }
    assert_eq!(at, data.len() as u64, "spans must reach the end");
    if let Some(t) = &s.torn {
        assert_eq!(
            t.offset + t.bytes,
            data.len() as u64,
            "a torn tail is at the end"
        );
    }
    assert!(s.records.windows(2).all(|w| w[0].lsn < w[1].lsn));
    for r in &s.records {
        let _ = wal::decode(r.body(data));
    }
    let _ = wal::decode(data);
    let again: Vec<u8> = s
        .records
        .iter()
        .flat_map(|r| wal::frame(r.lsn, r.body(data)))
        .collect();
    let t = wal::scan(&again, 0);
    assert!(t.damage.is_empty() && t.torn.is_none());
    assert_eq!(
        t.records.iter().map(|r| r.lsn).collect::<Vec<_>>(),
        s.records.iter().map(|r| r.lsn).collect::<Vec<_>>()
    );
}

fn row(i: usize) -> Experience {
    let mut vectors = BTreeMap::new();
    vectors.insert("control".to_string(), vec![i as f32 * 0.5; 3]);
    if i.is_multiple_of(2) {
        vectors.insert("video".to_string(), vec![1.0 - i as f32; 4]);
    }
    Experience {
        id: format!("row-{i}"),
        vectors,
        predicates: vec![i as u64 | 4],
        text: (!i.is_multiple_of(3)).then(|| format!("text {i}")),
        text_embedding: (i % 2 == 1).then(|| vec![0.5, -0.25]),
        payload: format!(r#"{{"i":{i}}}"#),
    }
}

/// The files of a small valid segment, by name.
pub fn base_segment() -> &'static BTreeMap<String, Vec<u8>> {
    static BASE: OnceLock<BTreeMap<String, Vec<u8>>> = OnceLock::new();
    BASE.get_or_init(|| {
        let dir = scratch();
        let seg = dir.path().join("seg");
        let rows: Vec<Experience> = (0..5).map(row).collect();
        let rin: Vec<RowIn<'_>> = rows
            .iter()
            .enumerate()
            .map(|(i, e)| RowIn {
                exp: e,
                lsn: i as u64 + 1,
            })
            .collect();
        let mods: BTreeMap<String, usize> = [("control".into(), 3), ("video".into(), 4)].into();
        segment::write(&seg, &rin, &["gone".into()], &mods, 1)
            .unwrap_or_else(|e| panic!("base segment: {e}"));
        std::fs::read_dir(&seg)
            .unwrap_or_else(|e| panic!("base segment: {e}"))
            .flatten()
            .map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                let bytes = std::fs::read(e.path()).unwrap_or_else(|e| panic!("{name}: {e}"));
                (name, bytes)
            })
            .collect()
    })
}

/// The segment reader. `data[0]` picks a file of the base segment (`0xFF`: `meta.json`) and
/// the rest replaces its content; the other files stay valid and `meta.json` is fixed up with
/// the new file's length and CRC (unless it is the file replaced). An opened segment must answer
/// every accessor for every row without panicking.
pub fn segment_open(data: &[u8]) {
    let Some((&pick, content)) = data.split_first() else {
        return;
    };
    let base = base_segment();
    let names: Vec<&String> = base.keys().filter(|n| *n != "meta.json").collect();
    let mut files = base.clone();
    if pick == 0xFF {
        files.insert("meta.json".into(), content.to_vec());
    } else {
        let name = names[pick as usize % names.len()].clone();
        let Ok(mut meta) = serde_json::from_slice::<SegmentMeta>(&base["meta.json"]) else {
            return;
        };
        if let Some(f) = meta.files.get_mut(&name) {
            f.bytes = content.len() as u64;
            f.crc32 = crc32fast::hash(content);
        }
        files.insert(name, content.to_vec());
        files.insert(
            "meta.json".into(),
            serde_json::to_vec(&meta).unwrap_or_default(),
        );
    }
    let dir = scratch();
    for (n, b) in &files {
        std::fs::write(dir.path().join(n), b).unwrap_or_else(|e| panic!("{n}: {e}"));
    }
    if let Ok(s) = Segment::open(dir.path(), 1) {
        for r in 0..s.rows().min(256) {
            let _ = s.experience(r);
            let _ = s.lsn_of(r);
            let _ = s.vector("control", r);
            let _ = s.predicates(r);
        }
        let _ = s.deleted_ids().take(256).count();
    }
}

/// A small valid index file.
pub fn base_index() -> &'static [u8] {
    static BASE: OnceLock<Vec<u8>> = OnceLock::new();
    BASE.get_or_init(|| {
        let (n, dim) = (40usize, 8usize);
        let mut vectors: Vec<f32> = (0..n * dim)
            .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
            .collect();
        for v in vectors.chunks_mut(dim) {
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
            v.iter_mut().for_each(|x| *x /= norm);
        }
        let ids: Vec<String> = (0..n).map(|i| format!("id-{i}")).collect();
        let params = safeauto_index::IndexParams {
            m: 4,
            ef_construction: 16,
            ..Default::default()
        };
        let dir = scratch();
        let p = dir.path().join("index.sai");
        safeauto_index::build(&p, &vectors, dim, &ids, &params, &mut |_| {})
            .unwrap_or_else(|e| panic!("base index: {e}"));
        std::fs::read(&p).unwrap_or_else(|e| panic!("base index: {e}"))
    })
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    Some(u64::from_le_bytes(b.get(at..at + 8)?.try_into().ok()?))
}

/// Recompute every section CRC and the section table CRC of an index file (layout in
/// `index/src/format.rs`: table at 24, entries of 32 bytes `{kind, crc, offset, len, _}`, the
/// table's CRC at 16).
fn fix_index_crcs(b: &mut [u8]) {
    let Some(count) = u32_at(b, 12).map(|c| (c as usize).min(64)) else {
        return;
    };
    let table_end = 24 + 32 * count;
    if b.len() < table_end {
        return;
    }
    for i in 0..count {
        let e = 24 + 32 * i;
        let (Some(off), Some(len)) = (u64_at(b, e + 8), u64_at(b, e + 16)) else {
            return;
        };
        let (off, len) = (off as usize, len as usize);
        if let Some(end) = off.checked_add(len).filter(|&end| end <= b.len()) {
            let crc = crc32fast::hash(&b[off..end]);
            b[e + 4..e + 8].copy_from_slice(&crc.to_le_bytes());
        }
    }
    let crc = crc32fast::hash(&b[24..table_end]);
    b[16..20].copy_from_slice(&crc.to_le_bytes());
}

/// The index file reader. An even `data[0]`: the rest is the whole file. Odd: the rest is
/// patches `(offset: u16, xor: u8)` applied to a valid file whose checksums are then fixed, so
/// the structural checks and the graph walk see damaged contents. An opened index must answer
/// lookups and searches without panicking.
pub fn index_open(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let bytes = if mode % 2 == 0 {
        rest.to_vec()
    } else {
        let mut b = base_index().to_vec();
        for p in rest.chunks_exact(3) {
            let at = u16::from_le_bytes([p[0], p[1]]) as usize % b.len();
            b[at] ^= p[2];
        }
        fix_index_crcs(&mut b);
        b
    };
    let dir = scratch();
    let p = dir.path().join("index.sai");
    std::fs::write(&p, &bytes).unwrap_or_else(|e| panic!("index file: {e}"));
    let Ok(idx) = safeauto_index::Index::open(&p) else {
        return;
    };
    if idx.verify().is_err() {
        return;
    }
    let n = idx.len();
    for r in 0..n.min(256) as u32 {
        if let Some(id) = idx.id(r).map(str::to_string) {
            let _ = idx.row_of(&id);
        }
        let _ = idx.vector(r);
    }
    let q = vec![0.25f32; idx.dim()];
    let _ = idx.search(&q, 5, 16, None);
    let _ = idx.exact(&q, 5, None);
    let mut f = safeauto_index::RowFilter::all(n);
    if n > 1 {
        f.deny(0);
    }
    let _ = idx.search(&q, 3, 8, Some(&f));
}

/// The MLN rule parser: `rules \0 weights`, both as text; parse leniently and strictly, and
/// the weights against a program that parsed.
pub fn mln_parse(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let (rules, weights) = text.split_once('\0').unwrap_or((text, ""));
    let _ = safeauto_mln::program::Program::parse(rules, "fuzz.mln", true);
    if let Ok((program, _)) = safeauto_mln::program::Program::parse(rules, "fuzz.mln", false) {
        let _ = safeauto_mln::weights::parse_weights(weights, "fuzz.weights", &program);
    }
}

fn schemas() -> &'static [Schema] {
    static S: OnceLock<Vec<Schema>> = OnceLock::new();
    S.get_or_init(|| {
        ["bddx", "drivelm"]
            .iter()
            .filter_map(|n| Schema::builtin(n).ok())
            .collect()
    })
}

/// The ingest body parsers (JSON and NDJSON), against every built-in schema: any bytes give
/// experiences or a field error, and every accepted experience names an id.
pub fn ingest_parse(data: &[u8]) {
    for s in schemas() {
        let parsed = [
            safeauto_db::api::ingest::from_json(data, s),
            safeauto_db::api::ingest::from_ndjson(data, s),
        ];
        for exps in parsed.into_iter().flatten() {
            assert!(exps.iter().all(|e| !e.id.is_empty()));
        }
    }
}

/// The query body parsers (single and batch, filters included), against every built-in schema.
pub fn query_parse(data: &[u8]) {
    for s in schemas() {
        let _ = safeauto_db::api::query::parse(data, s);
        let _ = safeauto_db::api::query::parse_batch(data, s);
    }
}

/// Starting inputs for every target: `(target, name, bytes)`. Files are read from the repository
/// at `repo` (schemas, rule files, example bodies); the binary ones are built here.
pub fn seeds(repo: &Path) -> Vec<(&'static str, String, Vec<u8>)> {
    let mut out = Vec::new();
    let read = |p: &str| std::fs::read(repo.join(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
    // Logs: intact (both formats), torn, damaged in the middle.
    let bodies: Vec<Vec<u8>> = [
        wal::Op::Upsert((0..2).map(row).collect()),
        wal::Op::Delete(vec!["row-0".into()]),
        wal::Op::Upsert(vec![row(3)]),
    ]
    .iter()
    .map(|op| wal::encode(op).unwrap_or_else(|e| panic!("encode: {e}")))
    .collect();
    let v2: Vec<u8> = bodies
        .iter()
        .enumerate()
        .flat_map(|(i, b)| wal::frame(i as u64 + 1, b))
        .collect();
    let v1: Vec<u8> = bodies
        .iter()
        .enumerate()
        .flat_map(|(i, b)| wal::frame_v1(i as u64 + 1, b))
        .collect();
    let mut damaged = v2.clone();
    damaged[v2.len() / 2] ^= 0x40;
    out.push(("wal_scan", "v2".into(), v2.clone()));
    out.push(("wal_scan", "v1".into(), v1));
    out.push(("wal_scan", "torn".into(), v2[..v2.len() - 5].to_vec()));
    out.push(("wal_scan", "damaged".into(), damaged));
    let base = base_segment();
    for (i, (name, bytes)) in base.iter().filter(|(n, _)| *n != "meta.json").enumerate() {
        let mut input = vec![i as u8];
        input.extend_from_slice(bytes);
        out.push(("segment_open", name.clone(), input));
    }
    let mut meta = vec![0xFF];
    meta.extend_from_slice(&base["meta.json"]);
    out.push(("segment_open", "meta.json".into(), meta));
    let mut whole = vec![0u8];
    whole.extend_from_slice(base_index());
    out.push(("index_open", "whole".into(), whole));
    out.push((
        "index_open",
        "patched".into(),
        vec![1, 40, 0, 0x10, 0x00, 0x02, 0x01],
    ));
    for (rules, weights) in [
        ("schemas/bddx.mln", Some("schemas/bddx.weights")),
        (
            "schemas/bddx-improved.mln",
            Some("schemas/bddx-improved.weights"),
        ),
        ("schemas/drivelm.mln", None),
    ] {
        let mut b = read(rules);
        if let Some(w) = weights {
            b.push(0);
            b.extend(read(w));
        }
        out.push(("mln_parse", rules.replace('/', "_"), b));
    }
    let body = read("schemas/examples/experiences.json");
    out.push(("ingest_parse", "json".into(), body.clone()));
    if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&body) {
        let nd: String = v["experiences"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|e| format!("{e}\n"))
            .collect();
        out.push(("ingest_parse", "ndjson".into(), nd.into_bytes()));
    }
    let q = read("schemas/examples/query.json");
    out.push(("query_parse", "query".into(), q.clone()));
    if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&q) {
        let batch = serde_json::json!({"queries": [v.clone(), v]});
        out.push((
            "query_parse",
            "batch".into(),
            batch.to_string().into_bytes(),
        ));
    }
    out
}
