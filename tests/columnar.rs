//! Arrow in and out: Arrow IPC ingest over HTTP (and its bad inputs), the export stream, the
//! export -> import round trip, and the Parquet and npy importers of the CLI.

mod common;

use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::cast::AsArray;
use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch,
    StringArray,
};
use arrow_schema::{DataType, Field, Schema};
use common::*;
use serde_json::{json, Value};

const ARROW: &str = "application/vnd.apache.arrow.stream";

fn item() -> Arc<Field> {
    Arc::new(Field::new("item", DataType::Float32, true))
}

fn vectors(rows: usize, dim: usize, f: impl Fn(usize, usize) -> f32) -> ArrayRef {
    let values: Vec<f32> = (0..rows * dim).map(|k| f(k / dim, k % dim)).collect();
    Arc::new(
        FixedSizeListArray::try_new(
            item(),
            dim as i32,
            Arc::new(Float32Array::from(values)),
            None,
        )
        .unwrap(),
    )
}

fn batch(cols: Vec<(&str, ArrayRef)>) -> RecordBatch {
    let fields: Vec<Field> = cols
        .iter()
        .map(|(n, c)| Field::new(*n, c.data_type().clone(), true))
        .collect();
    RecordBatch::try_new(
        Arc::new(Schema::new(fields)),
        cols.into_iter().map(|c| c.1).collect(),
    )
    .unwrap()
}

fn ipc(batches: &[RecordBatch]) -> Vec<u8> {
    let mut w = arrow_ipc::writer::StreamWriter::try_new(Vec::new(), &batches[0].schema()).unwrap();
    for b in batches {
        w.write(b).unwrap();
    }
    w.finish().unwrap();
    w.into_inner().unwrap()
}

fn read_ipc(bytes: &[u8]) -> Vec<RecordBatch> {
    arrow_ipc::reader::StreamReader::try_new(std::io::Cursor::new(bytes), None)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap()
}

fn ids(n: usize, from: usize) -> ArrayRef {
    Arc::new(StringArray::from_iter_values(
        (from..from + n).map(|i| format!("e{i}")),
    ))
}

fn preds(rows: &[&[&str]]) -> ArrayRef {
    let mut b = ListBuilder::new(StringBuilder::new());
    for r in rows {
        for p in *r {
            b.values().append_value(p);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

/// A valid BDD-X batch of `n` rows starting at row `from`: video, control, predicates (a list
/// column and a boolean predicate column), text, and two plain columns that become payload.
fn good(n: usize, from: usize) -> RecordBatch {
    let p: Vec<&[&str]> = (0..n)
        .map(|i| {
            if i % 2 == 0 {
                &["HCSStop"][..]
            } else {
                &["HCSKeep", "SolidGreenLight"][..]
            }
        })
        .collect();
    batch(vec![
        ("id", ids(n, from)),
        (
            "video",
            vectors(n, 1024, |r, j| ((r + from) * 7 + j) as f32 * 1e-3),
        ),
        (
            "control",
            vectors(n, 28, |r, j| (r + from) as f32 + j as f32 * 0.1),
        ),
        ("predicates", preds(&p)),
        (
            "SolidRedLight",
            Arc::new(BooleanArray::from(
                (0..n).map(|i| i % 3 == 0).collect::<Vec<_>>(),
            )),
        ),
        (
            "text",
            Arc::new(StringArray::from_iter_values(
                (0..n).map(|i| format!("text {}", i + from)),
            )),
        ),
        (
            "video_id",
            Arc::new(StringArray::from_iter_values(
                (0..n).map(|i| format!("v{}", (i + from) / 4)),
            )),
        ),
        (
            "frame",
            Arc::new(Int64Array::from_iter_values(
                (0..n).map(|i| (i + from) as i64),
            )),
        ),
    ])
}

async fn collection(s: &TestServer, name: &str) {
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": name, "schema": "bddx"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
}

/// A server over a temporary directory with these bddx collections.
async fn server(collections: &[&str]) -> (tempfile::TempDir, TestServer) {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    for c in collections {
        collection(&s, c).await;
    }
    (dir, s)
}

async fn count(s: &TestServer, name: &str) -> u64 {
    get(&s.url(&format!("/v1/collections/{name}"))).await.1["experiences"]
        .as_u64()
        .unwrap()
}

async fn export(s: &TestServer, name: &str, query: &str) -> (u16, Vec<u8>) {
    let r = reqwest::get(s.url(&format!("/v1/collections/{name}/export{query}")))
        .await
        .unwrap();
    let st = r.status().as_u16();
    (st, r.bytes().await.unwrap().to_vec())
}

#[tokio::test]
async fn arrow_ingest_matches_the_json_path() {
    let (_dir, s) = server(&["bx"]).await;
    // Two record batches in one stream: rows are numbered across them.
    let body = ipc(&[good(3, 0), good(2, 3)]);
    let r = post_raw(&s.url("/v1/collections/bx/experiences"), body, ARROW).await;
    assert_eq!(r, (200, json!({"accepted": 5})));
    let (st, e) = get(&s.url("/v1/collections/bx/experiences/e3")).await;
    assert_eq!(st, 200, "{e}");
    assert_eq!(e["predicates"], json!(["SolidRedLight", "HCSStop"]));
    assert_eq!(e["payload"], json!({"video_id": "v0", "frame": 3}));
    assert_eq!(e["text"], "text 3");
    assert_eq!(e["control"][1].as_f64().unwrap() as f32, 3.1f32);
    assert_eq!(e["video"].as_array().unwrap().len(), 1024);

    // The same experience through JSON is stored identically.
    let mut j = e.clone();
    j["id"] = json!("j3");
    let r = post(
        &s.url("/v1/collections/bx/experiences"),
        &json!({"experiences": [j]}),
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    let (_, ej) = get(&s.url("/v1/collections/bx/experiences/j3")).await;
    for k in ["video", "control", "predicates", "text", "payload"] {
        assert_eq!(ej[k], e[k], "{k}");
    }
    s.stop().await;
}

#[tokio::test]
async fn bad_arrow_bodies_name_row_and_column_and_write_nothing() {
    let (_dir, s) = server(&["bx"]).await;
    let url = s.url("/v1/collections/bx/experiences");
    let n = 4;
    let with = |name: &str, col: ArrayRef| {
        let g = good(n, 0);
        let cols: Vec<(String, ArrayRef)> = g
            .schema()
            .fields()
            .iter()
            .zip(g.columns())
            .map(|(f, c)| {
                (
                    f.name().clone(),
                    if f.name() == name {
                        col.clone()
                    } else {
                        c.clone()
                    },
                )
            })
            .collect();
        batch(cols.iter().map(|(f, c)| (f.as_str(), c.clone())).collect())
    };
    let without = |name: &str| {
        let g = good(n, 0);
        let keep: Vec<usize> = (0..g.num_columns())
            .filter(|&i| g.schema().field(i).name() != name)
            .collect();
        g.project(&keep).unwrap()
    };
    let mut nan = vec![0.5f32; n * 28];
    nan[2 * 28 + 5] = f32::NAN;
    let nan_control: ArrayRef = Arc::new(
        FixedSizeListArray::try_new(item(), 28, Arc::new(Float32Array::from(nan)), None).unwrap(),
    );
    // `g` with a `payload` column added.
    let with_payload = |g: RecordBatch, cells: [&str; 4]| {
        let mut cols: Vec<(String, ArrayRef)> = g
            .schema()
            .fields()
            .iter()
            .zip(g.columns())
            .map(|(f, c)| (f.name().clone(), c.clone()))
            .collect();
        cols.push((
            "payload".into(),
            Arc::new(StringArray::from(cells.to_vec())),
        ));
        batch(cols.iter().map(|(f, c)| (f.as_str(), c.clone())).collect())
    };
    // A `payload` column and no plain columns: the text is checked as sent, not merged.
    let payload_col = |cells: [&str; 4]| {
        let g = without("video_id");
        let keep: Vec<usize> = (0..g.num_columns())
            .filter(|&i| g.schema().field(i).name() != "frame")
            .collect();
        with_payload(g.project(&keep).unwrap(), cells)
    };
    // A `payload` column beside plain columns: parsed and merged with them.
    let payload_and_plain = |cells: [&str; 4]| with_payload(good(n, 0), cells);
    let full = ipc(&[good(n, 0)]);
    let cases: Vec<(&str, Vec<u8>, u16, &str, &str)> = vec![
        (
            "video as strings",
            ipc(&[with("video", ids(n, 0))]),
            400,
            "invalid_type",
            "experiences[0].video",
        ),
        (
            "video of 512 numbers",
            ipc(&[with("video", vectors(n, 512, |_, _| 0.1))]),
            400,
            "dimension_mismatch",
            "experiences[0].video",
        ),
        (
            "NaN in control",
            ipc(&[with("control", nan_control)]),
            400,
            "non_finite",
            "experiences[2].control[5]",
        ),
        (
            "no control column",
            ipc(&[without("control")]),
            400,
            "missing_field",
            "experiences[0].control",
        ),
        (
            "no id column",
            ipc(&[without("id")]),
            400,
            "missing_field",
            "experiences[0].id",
        ),
        (
            "unknown predicate in the second batch",
            ipc(&[
                good(n, 0),
                with("predicates", preds(&[&["HCSStop"], &[], &["Nope"], &[]])),
            ]),
            400,
            "unknown_predicate",
            "experiences[6].predicates[0]",
        ),
        (
            "a payload cell that is a JSON list",
            ipc(&[payload_col(["{}", "{\"a\": 1}", "[1, 2]", "{}"])]),
            400,
            "invalid_type",
            "experiences[2].payload",
        ),
        (
            "a payload cell that is not JSON",
            ipc(&[payload_col(["{}", "{}", "{}", "{\"a\": "])]),
            400,
            "malformed_json",
            "experiences[3].payload",
        ),
        (
            "a payload cell that is a number, beside plain columns",
            ipc(&[payload_and_plain(["{}", "7", "{}", "{}"])]),
            400,
            "invalid_type",
            "experiences[1].payload",
        ),
        (
            "a payload cell that is not JSON, beside plain columns",
            ipc(&[payload_and_plain(["{}", "{}", "{", "{}"])]),
            400,
            "malformed_json",
            "experiences[2].payload",
        ),
        (
            "truncated stream",
            full[..full.len() / 2].to_vec(),
            400,
            "malformed_arrow",
            "$",
        ),
        (
            "too many rows",
            ipc(&[batch(vec![("id", ids(200_001, 0))])]),
            413,
            "batch_too_large",
            "experiences",
        ),
    ];
    for (what, body, status, code, field) in cases {
        let r = post_raw(&url, body, ARROW).await;
        assert_eq!(r.0, status, "{what}: {}", r.1);
        assert_eq!(r.1["error"]["code"], code, "{what}: {}", r.1);
        assert_eq!(r.1["error"]["field"], field, "{what}: {}", r.1);
        assert_eq!(count(&s, "bx").await, 0, "{what} wrote something");
    }
    let ok = ipc(&[payload_col([
        "{}",
        "{\"a\": [1, {\"b\": null}]}",
        "{}",
        "{}",
    ])]);
    let r = post_raw(&url, ok, ARROW).await;
    assert_eq!(r.0, 200, "{}", r.1);
    let e = get(&s.url("/v1/collections/bx/experiences/e1")).await;
    assert_eq!(e.1["payload"], json!({"a": [1, {"b": null}]}), "{}", e.1);
    s.stop().await;
}

#[tokio::test]
async fn export_then_import_gives_identical_experiences() {
    let (_dir, s) = server(&["a", "b"]).await;
    let first = good(10, 0);
    // Rows without video (a null row of the optional modality) and without text.
    let no_video = batch(vec![
        ("id", ids(3, 100)),
        ("control", vectors(3, 28, |r, j| (r * j) as f32)),
        ("text", Arc::new(StringArray::from(vec![None::<&str>; 3]))),
    ]);
    let r = post_raw(
        &s.url("/v1/collections/a/experiences"),
        ipc(std::slice::from_ref(&first)),
        ARROW,
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    let r = post_raw(
        &s.url("/v1/collections/a/experiences"),
        ipc(&[no_video]),
        ARROW,
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    // Small batches: the stream carries several.
    let (st, bytes) = export(&s, "a", "?batch_size=4").await;
    assert_eq!(st, 200);
    let batches = read_ipc(&bytes);
    assert_eq!(batches.len(), 4);
    assert_eq!(batches.iter().map(RecordBatch::num_rows).sum::<usize>(), 13);
    let r = post_raw(&s.url("/v1/collections/b/experiences"), bytes, ARROW).await;
    assert_eq!(r, (200, json!({"accepted": 13})));
    let mut all: Vec<String> = (0..10).map(|i| format!("e{i}")).collect();
    all.extend((100..103).map(|i| format!("e{i}")));
    for id in &all {
        let (_, x) = get(&s.url(&format!("/v1/collections/a/experiences/{id}"))).await;
        let (_, y) = get(&s.url(&format!("/v1/collections/b/experiences/{id}"))).await;
        assert_eq!(x["id"], json!(id));
        assert_eq!(x, y, "{id}");
    }
    // A predicate filter and the unified embedding.
    let (st, bytes) = export(&s, "a", "?predicates=HCSStop&with_embedding=true").await;
    assert_eq!(st, 200);
    let b = read_ipc(&bytes);
    let rows: usize = b.iter().map(RecordBatch::num_rows).sum();
    assert_eq!(rows, 5, "rows 0, 2, 4, 6, 8 have HCSStop");
    let emb = b[0].column_by_name("embedding").expect("embedding column");
    match emb.data_type() {
        DataType::FixedSizeList(_, d) => assert!(*d > 0),
        t => panic!("embedding is {t}"),
    }
    let (st, body) = export(&s, "a", "?predicates=Nope").await;
    assert_eq!(st, 400, "{}", String::from_utf8_lossy(&body));
    let (st, _) = export(&s, "nope", "").await;
    assert_eq!(st, 404);
    s.stop().await;
}

/// `GET .../export?filter=` takes a query's filter as JSON text; a bad one is a 400 naming it.
#[tokio::test]
async fn export_takes_a_query_filter() {
    let (_dir, s) = server(&["a"]).await;
    let r = post_raw(
        &s.url("/v1/collections/a/experiences"),
        ipc(&[good(12, 0)]),
        ARROW,
    )
    .await;
    assert_eq!(r.0, 200, "{}", r.1);
    let with = |f: &str| {
        reqwest::Url::parse_with_params(&s.url("/v1/collections/a/export"), &[("filter", f)])
            .unwrap()
    };
    let f = json!({
        "must": [{"key": "payload.frame", "range": {"gte": 3, "lt": 9}}],
        "must_not": [{"predicate": "HCSStop"}],
    });
    let r = reqwest::get(with(&f.to_string())).await.unwrap();
    assert_eq!(r.status(), 200);
    let got: Vec<String> = read_ipc(&r.bytes().await.unwrap())
        .iter()
        .flat_map(|b| {
            let col = b.column_by_name("id").unwrap().as_string::<i32>().clone();
            col.iter()
                .map(|v| v.unwrap().to_string())
                .collect::<Vec<_>>()
        })
        .collect();
    // Frames 3..9 without HCSStop (the even rows have it).
    assert_eq!(got, ["e3", "e5", "e7"]);
    for bad in [
        r#"{"must": [{"range": {"gt": 1}}]}"#,
        "{",
        r#"{"must": [{"predicate": "Nope"}]}"#,
    ] {
        let r = reqwest::get(with(bad)).await.unwrap();
        assert_eq!(r.status(), 400, "{bad}");
        let v: Value = r.json().await.unwrap();
        let field = v["error"]["field"].as_str().unwrap_or("");
        assert!(field.starts_with("filter"), "{bad}: {v}");
    }
    s.stop().await;
}

/// Experiences with no vector and no predicate have a zero-wide embedding: the export still
/// carries one (empty) embedding per row, and a failure before the first batch would be an
/// error status, never a 200 cut short.
#[tokio::test]
async fn an_export_of_rows_with_nothing_to_embed_keeps_its_rows() {
    let (_dir, s) = server(&[]).await;
    let schema = json!({"name": "bare", "modalities": {"a": {"dim": 2}}});
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "z", "schema": schema}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    let batch = json!({"experiences": [{"id": "x"}, {"id": "y"}]});
    let r = post(&s.url("/v1/collections/z/experiences"), &batch).await;
    assert_eq!(r.0, 200, "{}", r.1);
    let (st, bytes) = export(&s, "z", "?with_embedding=true").await;
    assert_eq!(st, 200);
    let b = read_ipc(&bytes);
    assert_eq!(b.iter().map(RecordBatch::num_rows).sum::<usize>(), 2);
    assert_eq!(b[0].column_by_name("embedding").unwrap().len(), 2);
    s.stop().await;
}

fn bin(args: &[&str]) -> std::process::Output {
    std::process::Command::new(BIN).args(args).output().unwrap()
}

fn write_parquet(path: &std::path::Path, batches: &[RecordBatch]) {
    let f = std::fs::File::create(path).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(f, batches[0].schema(), None).unwrap();
    for b in batches {
        w.write(b).unwrap();
    }
    w.close().unwrap();
}

fn count_cli(data: &str, coll: &str) -> u64 {
    let out = run_json(&[
        "export",
        "--data",
        data,
        "--collection",
        coll,
        "--format",
        "arrow",
        "--json",
        "/dev/null",
    ]);
    out["exported"].as_u64().unwrap()
}

#[test]
fn parquet_import_export_round_trip_and_bad_files() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("db");
    let data = data.to_str().unwrap();
    let p = |n: &str| dir.path().join(n);
    // The file names its video column `emb`: mapped with --video.
    let g = good(50, 0);
    let mut fields: Vec<Field> = g
        .schema()
        .fields()
        .iter()
        .map(|f| f.as_ref().clone())
        .collect();
    fields[1] = fields[1].clone().with_name("emb");
    let renamed =
        RecordBatch::try_new(Arc::new(Schema::new(fields)), g.columns().to_vec()).unwrap();
    write_parquet(
        &p("in.parquet"),
        &[renamed.slice(0, 20), renamed.slice(20, 30)],
    );
    let r = run_json(&[
        "import",
        "parquet",
        "--data",
        data,
        "--collection",
        "a",
        "--video",
        "emb",
        "--batch",
        "16",
        p("in.parquet").to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(r["imported"], 50, "{r}");
    for fmt in ["parquet", "arrow"] {
        let out = p(&format!("out.{fmt}"));
        let r = run_json(&[
            "export",
            "--data",
            data,
            "--collection",
            "a",
            "--format",
            fmt,
            "--json",
            out.to_str().unwrap(),
        ]);
        assert_eq!(r["exported"], 50, "{r}");
    }
    // The Parquet export imports back into a new collection unchanged.
    let r = run_json(&[
        "import",
        "parquet",
        "--data",
        data,
        "--collection",
        "b",
        p("out.parquet").to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(r["imported"], 50, "{r}");
    let a = read_ipc(&std::fs::read(p("out.arrow")).unwrap());
    run_json(&[
        "export",
        "--data",
        data,
        "--collection",
        "b",
        "--format",
        "arrow",
        "--json",
        p("b.arrow").to_str().unwrap(),
    ]);
    let b = read_ipc(&std::fs::read(p("b.arrow")).unwrap());
    assert_eq!(a, b);
    // With no memory to keep the validated rows, the file is read a second time: the same rows.
    let r = run_json(&[
        "import",
        "parquet",
        "--data",
        data,
        "--collection",
        "reread",
        "--keep-mb",
        "0",
        "--batch",
        "16",
        p("out.parquet").to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(r["imported"], 50, "{r}");
    run_json(&[
        "export",
        "--data",
        data,
        "--collection",
        "reread",
        "--format",
        "arrow",
        "--json",
        p("reread.arrow").to_str().unwrap(),
    ]);
    assert_eq!(read_ipc(&std::fs::read(p("reread.arrow")).unwrap()), a);

    // Bad files: a specific error naming row and column, nothing written.
    std::fs::write(p("not.parquet"), b"PAR1 this is not parquet").unwrap();
    run_json(&["create", "--data", data, "--collection", "c", "--json"]);
    let mut nan = vec![0.5f32; 30 * 28];
    nan[25 * 28 + 2] = f32::NAN;
    let nan_control: ArrayRef = Arc::new(
        FixedSizeListArray::try_new(item(), 28, Arc::new(Float32Array::from(nan)), None).unwrap(),
    );
    let g = good(30, 0);
    let replace = |name: &str, col: ArrayRef| {
        let i = g.schema().index_of(name).unwrap();
        let mut cols = g.columns().to_vec();
        cols[i] = col;
        let mut fields: Vec<Field> = g
            .schema()
            .fields()
            .iter()
            .map(|f| f.as_ref().clone())
            .collect();
        fields[i] = Field::new(name, cols[i].data_type().clone(), true);
        RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap()
    };
    write_parquet(&p("nan.parquet"), &[replace("control", nan_control)]);
    write_parquet(&p("type.parquet"), &[replace("video", ids(30, 0))]);
    write_parquet(
        &p("len.parquet"),
        &[replace("video", vectors(30, 100, |_, _| 0.0))],
    );
    let keep: Vec<usize> = (0..g.num_columns())
        .filter(|&i| g.schema().field(i).name() != "control")
        .collect();
    write_parquet(&p("missing.parquet"), &[g.project(&keep).unwrap()]);
    for (file, expect) in [
        ("not.parquet", "not a readable Parquet file"),
        ("nan.parquet", "experiences[25].control[2] (non_finite)"),
        ("type.parquet", "experiences[0].video (invalid_type)"),
        ("len.parquet", "experiences[0].video (dimension_mismatch)"),
        ("missing.parquet", "experiences[0].control (missing_field)"),
    ] {
        let out = bin(&[
            "import",
            "parquet",
            "--data",
            data,
            "--collection",
            "c",
            "--batch",
            "8",
            p(file).to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{file}");
        assert!(err.contains(expect), "{file}: {err}");
        assert_eq!(count_cli(data, "c"), 0, "{file} wrote something");
    }
}

/// A `.npy` v1.0 file of little-endian float32, shape (rows, dim).
fn write_npy(path: &std::path::Path, rows: usize, dim: usize, f: impl Fn(usize, usize) -> f32) {
    use npyz::WriterBuilder;
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = npyz::WriteOptions::<f32>::new()
        .default_dtype()
        .shape(&[rows as u64, dim as u64])
        .writer(file)
        .begin_nd()
        .unwrap();
    for r in 0..rows {
        for j in 0..dim {
            w.push(&f(r, j)).unwrap();
        }
    }
    w.finish().unwrap();
}

#[test]
fn npy_import_with_meta() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("db");
    let data = data.to_str().unwrap();
    let p = |n: &str| dir.path().join(n);
    let n = 40;
    write_npy(&p("video.npy"), n, 1024, |r, j| (r * 3 + j) as f32 * 1e-3);
    write_npy(&p("control.npy"), n, 28, |r, j| r as f32 + j as f32);
    let ids: String = (0..n).map(|i| format!("clip-{i}\n")).collect();
    std::fs::write(p("ids.txt"), ids).unwrap();
    let meta = batch(vec![
        ("predicates", preds(&vec![&["HCSStop"][..]; n])),
        (
            "clip",
            Arc::new(StringArray::from_iter_values(
                (0..n).map(|i| format!("c{i}")),
            )),
        ),
    ]);
    write_parquet(&p("meta.parquet"), &[meta]);
    let r = run_json(&[
        "import",
        "npy",
        "--data",
        data,
        "--collection",
        "a",
        "--ids",
        p("ids.txt").to_str().unwrap(),
        "--video",
        p("video.npy").to_str().unwrap(),
        "--control",
        p("control.npy").to_str().unwrap(),
        "--meta",
        p("meta.parquet").to_str().unwrap(),
        "--batch",
        "16",
        "--json",
    ]);
    assert_eq!(r["imported"], n, "{r}");
    run_json(&[
        "export",
        "--data",
        data,
        "--collection",
        "a",
        "--format",
        "arrow",
        "--json",
        p("a.arrow").to_str().unwrap(),
    ]);
    let batches = read_ipc(&std::fs::read(p("a.arrow")).unwrap());
    let b = batches
        .iter()
        .find(|b| {
            let ids = b
                .column_by_name("id")
                .unwrap()
                .as_any()
                .downcast_ref::<StringArray>()
                .unwrap();
            ids.iter().any(|i| i == Some("clip-7"))
        })
        .unwrap();
    let idc = b
        .column_by_name("id")
        .unwrap()
        .as_any()
        .downcast_ref::<StringArray>()
        .unwrap();
    let row = (0..b.num_rows())
        .find(|&i| idc.value(i) == "clip-7")
        .unwrap();
    let control = b
        .column_by_name("control")
        .unwrap()
        .as_any()
        .downcast_ref::<FixedSizeListArray>()
        .unwrap()
        .value(row);
    let control = control.as_any().downcast_ref::<Float32Array>().unwrap();
    assert_eq!(control.value(3), 10.0);
    let payload = b
        .column_by_name("payload")
        .unwrap()
        .as_any()
        .downcast_ref::<StringArray>()
        .unwrap();
    assert_eq!(payload.value(row), r#"{"clip":"c7"}"#);

    // Fewer ids than rows: nothing written.
    run_json(&["create", "--data", data, "--collection", "b", "--json"]);
    std::fs::write(p("short.txt"), "x\ny\n").unwrap();
    let out = bin(&[
        "import",
        "npy",
        "--data",
        data,
        "--collection",
        "b",
        "--ids",
        p("short.txt").to_str().unwrap(),
        "--control",
        p("control.npy").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("2 ids for 40 rows"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(count_cli(data, "b"), 0);
}
