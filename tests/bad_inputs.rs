//! The bad-input table: malformed, out-of-range and hostile requests against every route, each
//! answered with a specific status, the JSON envelope's code and field, nothing written (the
//! data directory is byte-identical afterwards) and the server still up.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::*;
use serde_json::{json, Value};

struct Case {
    name: String,
    method: reqwest::Method,
    path: String,
    content_type: Option<&'static str>,
    body: Vec<u8>,
    status: u16,
    code: &'static str,
    /// `None`: the error names no field.
    field: Option<String>,
}

#[derive(Default)]
struct Table(Vec<Case>);

impl Table {
    #[allow(clippy::too_many_arguments)]
    fn raw(
        &mut self,
        name: &str,
        method: &str,
        path: &str,
        content_type: Option<&'static str>,
        body: impl Into<Vec<u8>>,
        status: u16,
        code: &'static str,
        field: Option<&str>,
    ) {
        self.0.push(Case {
            name: name.to_string(),
            method: method.parse().unwrap(),
            path: path.to_string(),
            content_type,
            body: body.into(),
            status,
            code,
            field: field.map(str::to_string),
        });
    }

    /// A JSON body.
    #[allow(clippy::too_many_arguments)]
    fn json(
        &mut self,
        name: &str,
        method: &str,
        path: &str,
        body: Value,
        status: u16,
        code: &'static str,
        field: Option<&str>,
    ) {
        self.raw(
            name,
            method,
            path,
            Some("application/json"),
            body.to_string(),
            status,
            code,
            field,
        );
    }
}

const ING: &str = "/v1/collections/bx/experiences";
const Q: &str = "/v1/collections/bx/query";
const QB: &str = "/v1/collections/bx/query/batch";
const IDX: &str = "/v1/collections/bx/index";
const TRAIN: &str = "/v1/collections/bx/train";

fn control() -> Vec<f64> {
    (0..28).map(|i| i as f64 * 0.1).collect()
}

/// A valid experience with `f` applied.
fn e(f: impl FnOnce(&mut Value)) -> Value {
    let mut v = exp("x", 1.0, &["HCSKeep"], "v");
    f(&mut v);
    v
}

fn one(v: Value) -> Value {
    json!({ "experiences": [v] })
}

fn q(f: impl FnOnce(&mut Value)) -> Value {
    let mut v = json!({"control": control(), "k": 3});
    f(&mut v);
    v
}

/// Errors in the middle of a large batch, which the server reads in parallel: the error names the
/// row (counted without blank NDJSON lines) and the element, and nothing of the batch is written.
fn large_batch_cases(t: &mut Table) {
    type Edit = fn(&mut [Value]);
    let cases: [(&str, Edit, &'static str, &str); 6] = [
        (
            "string NaN in row 700",
            |rows| rows[700]["control"][17] = json!("NaN"),
            "invalid_type",
            "experiences[700].control[17]",
        ),
        (
            "1e39 in row 700",
            |rows| rows[700]["control"][17] = json!(1e39),
            "non_finite",
            "experiences[700].control[17]",
        ),
        (
            "video 1023 dims in row 700",
            |rows| rows[700]["video"] = json!(vec![0.5; 1023]),
            "dimension_mismatch",
            "experiences[700].video",
        ),
        (
            "unknown predicate in row 700",
            |rows| rows[700]["predicates"] = json!(["HCSKeep", "Nope"]),
            "unknown_predicate",
            "experiences[700].predicates[1]",
        ),
        (
            "row 3 unknown predicate, row 700 string in control",
            |rows| {
                rows[3]["predicates"] = json!(["Nope"]);
                rows[700]["control"][17] = json!("x");
            },
            "invalid_type",
            "experiences[700].control[17]",
        ),
        (
            "row 700 repeats the id of row 3",
            |rows| rows[700]["id"] = rows[3]["id"].clone(),
            "duplicate_id",
            "experiences[700].id",
        ),
    ];
    for (name, edit, code, field) in cases {
        let mut rows: Vec<Value> = (0..1000)
            .map(|i| exp(&format!("big{i}"), i as f64 * 0.01, &["HCSKeep"], "v"))
            .collect();
        for r in rows.iter_mut().step_by(50) {
            r["video"] = json!(vec![0.25; 1024]);
        }
        edit(&mut rows);
        t.json(
            &format!("1000 rows, {name}"),
            "POST",
            ING,
            json!({ "experiences": rows }),
            400,
            code,
            Some(field),
        );
        let mut nd = String::new();
        for (i, r) in rows.iter().enumerate() {
            if i % 100 == 99 {
                nd.push_str("\n  \r\n");
            }
            nd.push_str(&r.to_string());
            nd.push('\n');
        }
        t.raw(
            &format!("NDJSON 1000 rows with blank lines, {name}"),
            "POST",
            ING,
            Some("application/x-ndjson"),
            nd,
            400,
            code,
            Some(field),
        );
    }
}

fn ingest_cases(t: &mut Table) {
    let bad = |t: &mut Table, name: &str, f: &dyn Fn(&mut Value), code, field: &str| {
        t.json(name, "POST", ING, one(e(f)), 400, code, Some(field));
    };
    bad(
        t,
        "control 27 dims",
        &|v| v["control"] = json!(vec![0.0; 27]),
        "dimension_mismatch",
        "experiences[0].control",
    );
    bad(
        t,
        "control 29 dims",
        &|v| v["control"] = json!(vec![0.0; 29]),
        "dimension_mismatch",
        "experiences[0].control",
    );
    bad(
        t,
        "video 1023 dims",
        &|v| v["video"] = json!(vec![0.1; 1023]),
        "dimension_mismatch",
        "experiences[0].video",
    );
    bad(
        t,
        "text_embedding empty",
        &|v| v["text_embedding"] = json!([]),
        "dimension_mismatch",
        "experiences[0].text_embedding",
    );
    bad(
        t,
        "control 1e39",
        &|v| v["control"][0] = json!(1e39),
        "non_finite",
        "experiences[0].control[0]",
    );
    bad(
        t,
        "control -1e39",
        &|v| v["control"][5] = json!(-1e39),
        "non_finite",
        "experiences[0].control[5]",
    );
    bad(
        t,
        "control elem string",
        &|v| v["control"][1] = json!("1"),
        "invalid_type",
        "experiences[0].control[1]",
    );
    bad(
        t,
        "control elem null",
        &|v| v["control"][1] = Value::Null,
        "invalid_type",
        "experiences[0].control[1]",
    );
    bad(
        t,
        "control elem bool",
        &|v| v["control"][1] = json!(true),
        "invalid_type",
        "experiences[0].control[1]",
    );
    bad(
        t,
        "control is object",
        &|v| v["control"] = json!({"a": 1}),
        "invalid_type",
        "experiences[0].control",
    );
    bad(
        t,
        "control is number",
        &|v| v["control"] = json!(3),
        "invalid_type",
        "experiences[0].control",
    );
    bad(
        t,
        "control missing",
        &|v| {
            v.as_object_mut().unwrap().remove("control");
        },
        "missing_field",
        "experiences[0].control",
    );
    bad(
        t,
        "control null",
        &|v| v["control"] = Value::Null,
        "missing_field",
        "experiences[0].control",
    );
    bad(
        t,
        "predicates string",
        &|v| v["predicates"] = json!("HCSKeep"),
        "invalid_type",
        "experiences[0].predicates",
    );
    bad(
        t,
        "predicates unknown",
        &|v| v["predicates"] = json!(["Flying"]),
        "unknown_predicate",
        "experiences[0].predicates[0]",
    );
    bad(
        t,
        "predicates number",
        &|v| v["predicates"] = json!([1]),
        "invalid_type",
        "experiences[0].predicates[0]",
    );
    bad(
        t,
        "text number",
        &|v| v["text"] = json!(5),
        "invalid_type",
        "experiences[0].text",
    );
    bad(
        t,
        "payload array",
        &|v| v["payload"] = json!([1]),
        "invalid_type",
        "experiences[0].payload",
    );
    bad(
        t,
        "payload string",
        &|v| v["payload"] = json!("p"),
        "invalid_type",
        "experiences[0].payload",
    );
    bad(
        t,
        "unknown field contrl",
        &|v| v["contrl"] = json!([1]),
        "unknown_field",
        "experiences[0].contrl",
    );
    bad(
        t,
        "missing id",
        &|v| {
            v.as_object_mut().unwrap().remove("id");
        },
        "missing_field",
        "experiences[0].id",
    );
    bad(
        t,
        "id empty",
        &|v| v["id"] = json!(""),
        "invalid_id",
        "experiences[0].id",
    );
    bad(
        t,
        "id number",
        &|v| v["id"] = json!(7),
        "invalid_type",
        "experiences[0].id",
    );
    bad(
        t,
        "id 513 bytes",
        &|v| v["id"] = json!("a".repeat(513)),
        "invalid_id",
        "experiences[0].id",
    );
    bad(
        t,
        "id 1 MB",
        &|v| v["id"] = json!("a".repeat(1 << 20)),
        "invalid_id",
        "experiences[0].id",
    );
    bad(
        t,
        "id with NUL",
        &|v| v["id"] = json!("a\u{0}b"),
        "invalid_id",
        "experiences[0].id",
    );
    bad(
        t,
        "id with newline",
        &|v| v["id"] = json!("a\nb"),
        "invalid_id",
        "experiences[0].id",
    );
    t.json(
        "duplicate ids in batch",
        "POST",
        ING,
        json!({"experiences": [e(|_| {}), exp("y", 2.0, &[], "v"), e(|_| {})]}),
        400,
        "duplicate_id",
        Some("experiences[2].id"),
    );
    t.json(
        "second item bad (all-or-nothing)",
        "POST",
        ING,
        json!({"experiences": [exp("ok", 1.0, &[], "v"), e(|v| v["control"] = json!([1.0]))]}),
        400,
        "dimension_mismatch",
        Some("experiences[1].control"),
    );
    t.json(
        "experiences not array",
        "POST",
        ING,
        json!({"experiences": {"a": 1}}),
        400,
        "invalid_type",
        Some("experiences"),
    );
    t.json(
        "extra top-level field",
        "POST",
        ING,
        json!({"experiences": [], "upsert": true}),
        400,
        "unknown_field",
        Some("upsert"),
    );
    t.json(
        "missing experiences key",
        "POST",
        ING,
        json!({}),
        400,
        "missing_field",
        Some("experiences"),
    );
    t.json(
        "body is array",
        "POST",
        ING,
        json!([e(|_| {})]),
        400,
        "invalid_type",
        Some("$"),
    );
    t.json(
        "body is null",
        "POST",
        ING,
        Value::Null,
        400,
        "invalid_type",
        Some("$"),
    );
    t.json(
        "body is number",
        "POST",
        ING,
        json!(42),
        400,
        "invalid_type",
        Some("$"),
    );
    t.json(
        "item is null",
        "POST",
        ING,
        json!({"experiences": [null]}),
        400,
        "invalid_type",
        Some("experiences[0]"),
    );
    let j = Some("application/json");
    let nd = Some("application/x-ndjson");
    t.raw(
        "empty body",
        "POST",
        ING,
        j,
        "",
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "truncated JSON",
        "POST",
        ING,
        j,
        r#"{"experiences": [{"id": "x""#,
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "control NaN literal",
        "POST",
        ING,
        j,
        r#"{"experiences": [{"id": "x", "control": [NaN]}]}"#,
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "control Infinity literal",
        "POST",
        ING,
        j,
        r#"{"experiences": [{"id": "x", "control": [Infinity]}]}"#,
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "control 1e309",
        "POST",
        ING,
        j,
        r#"{"experiences": [{"id": "x", "control": [1e309]}]}"#,
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "id lone surrogate",
        "POST",
        ING,
        j,
        r#"{"experiences": [{"id": "\ud800"}]}"#,
        400,
        "malformed_json",
        Some("$"),
    );
    let mut bom = b"\xef\xbb\xbf".to_vec();
    bom.extend(one(e(|_| {})).to_string().into_bytes());
    t.raw(
        "UTF-8 BOM before JSON",
        "POST",
        ING,
        j,
        bom,
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "invalid UTF-8 in string",
        "POST",
        ING,
        j,
        b"{\"experiences\": [{\"id\": \"\xff\"}]}".to_vec(),
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "gzip body as JSON",
        "POST",
        ING,
        j,
        b"\x1f\x8b\x08\x00\x00\x00".to_vec(),
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "deeply nested arrays",
        "POST",
        ING,
        j,
        "[".repeat(100_000),
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "deeply nested payload",
        "POST",
        ING,
        j,
        format!(
            r#"{{"experiences": [{{"id": "x", "payload": {}}}]}}"#,
            "[".repeat(100_000)
        ),
        400,
        "invalid_type",
        Some("experiences[0].payload"),
    );
    t.raw(
        "deeply nested object in payload",
        "POST",
        ING,
        j,
        format!(
            r#"{{"experiences": [{{"id": "x", "payload": {}}}]}}"#,
            r#"{"a":"#.repeat(100_000)
        ),
        400,
        "malformed_json",
        Some("$"),
    );
    let line = e(|_| {}).to_string();
    t.raw(
        "NDJSON bad line in middle",
        "POST",
        ING,
        nd,
        format!("{line}\n{{oops\n{line}\n"),
        400,
        "malformed_json",
        Some("experiences[1]"),
    );
    let bad_line = e(|v| v["control"] = json!([1.0])).to_string();
    t.raw(
        "NDJSON wrong dims in middle",
        "POST",
        ING,
        nd,
        format!("{}\n{bad_line}\n", exp("a", 1.0, &[], "v")),
        400,
        "dimension_mismatch",
        Some("experiences[1].control"),
    );
    t.raw(
        "NDJSON invalid UTF-8",
        "POST",
        ING,
        nd,
        b"{\"id\": \"\xff\"}\n".to_vec(),
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "NDJSON line is array",
        "POST",
        ING,
        nd,
        "[1, 2]\n",
        400,
        "invalid_type",
        Some("experiences[0]"),
    );
    t.raw(
        "NDJSON nested 100k",
        "POST",
        ING,
        nd,
        "[".repeat(100_000),
        400,
        "invalid_type",
        Some("experiences[0]"),
    );
    t.raw(
        "NDJSON duplicate ids",
        "POST",
        ING,
        nd,
        format!("{line}\n{line}\n"),
        400,
        "duplicate_id",
        Some("experiences[1].id"),
    );
    t.raw(
        "content-type text/plain",
        "POST",
        ING,
        Some("text/plain"),
        one(e(|_| {})).to_string(),
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    t.raw(
        "content-type form",
        "POST",
        ING,
        Some("application/x-www-form-urlencoded"),
        "a=b",
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    t.raw(
        "no content-type",
        "POST",
        ING,
        None,
        one(e(|_| {})).to_string(),
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    t.raw(
        "Arrow body that is not a stream",
        "POST",
        ING,
        Some("application/vnd.apache.arrow.stream"),
        "ARROW1",
        400,
        "malformed_arrow",
        Some("$"),
    );
    let many: Vec<Value> = (0..200_001).map(|_| json!({})).collect();
    t.json(
        "batch 200001 items",
        "POST",
        ING,
        json!({ "experiences": many }),
        413,
        "batch_too_large",
        Some("experiences"),
    );
    t.json(
        "ingest unknown collection",
        "POST",
        "/v1/collections/nope/experiences",
        one(e(|_| {})),
        404,
        "collection_not_found",
        Some("collection"),
    );
    t.json(
        "ingest into ..%2Fcollections%2Fbx",
        "POST",
        "/v1/collections/..%2Fcollections%2Fbx/experiences",
        one(e(|_| {})),
        404,
        "collection_not_found",
        Some("collection"),
    );
}

fn collection_cases(t: &mut Table) {
    let c = "/v1/collections";
    let name = |t: &mut Table, label: &str, n: Value| {
        t.json(
            label,
            "POST",
            c,
            json!({"name": n, "schema": "bddx"}),
            400,
            "invalid_name",
            Some("name"),
        );
    };
    name(t, "create name ../x", json!("../x"));
    name(t, "create name %2e%2e", json!("%2e%2e"));
    name(t, "create name ..", json!(".."));
    name(t, "create name a/b", json!("a/b"));
    name(t, "create name 65 chars", json!("a".repeat(65)));
    name(t, "create name 100k chars", json!("a".repeat(100_000)));
    name(t, "create name with NUL", json!("a\u{0}b"));
    name(t, "create name unicode", json!("bé"));
    name(t, "create name empty", json!(""));
    name(t, "create name absolute", json!("/tmp/x"));
    name(t, "create name with space", json!("a b"));
    t.json(
        "create name number",
        "POST",
        c,
        json!({"name": 5, "schema": "bddx"}),
        400,
        "invalid_type",
        Some("name"),
    );
    t.json(
        "create name missing",
        "POST",
        c,
        json!({"schema": "bddx"}),
        400,
        "missing_field",
        Some("name"),
    );
    t.json(
        "create schema unknown builtin",
        "POST",
        c,
        json!({"name": "n", "schema": "nope"}),
        400,
        "unknown_schema",
        Some("schema"),
    );
    t.json(
        "create schema missing",
        "POST",
        c,
        json!({"name": "n"}),
        400,
        "missing_field",
        Some("schema"),
    );
    t.json(
        "create inline schema dim 0",
        "POST",
        c,
        json!({"name": "n", "schema": {"name": "s", "modalities": {"v": {"dim": 0}}, "predicates": []}}),
        400,
        "invalid_schema",
        Some("schema.modalities.v.dim"),
    );
    t.json(
        "create inline schema dim 1e9",
        "POST",
        c,
        json!({"name": "n", "schema": {"name": "s", "modalities": {"v": {"dim": 1_000_000_000u64}}, "predicates": []}}),
        400,
        "invalid_schema",
        Some("schema.modalities.v.dim"),
    );
    t.json(
        "create inline schema garbage",
        "POST",
        c,
        json!({"name": "n", "schema": {"x": 1}}),
        400,
        "invalid_schema",
        Some("schema"),
    );
    t.json(
        "create existing bx",
        "POST",
        c,
        json!({"name": "bx", "schema": "bddx"}),
        409,
        "collection_exists",
        Some("name"),
    );
    t.json(
        "create unknown field",
        "POST",
        c,
        json!({"name": "n", "schema": "bddx", "x": 1}),
        400,
        "unknown_field",
        Some("x"),
    );
    t.json(
        "create body array",
        "POST",
        c,
        json!(["n", "bddx"]),
        400,
        "invalid_type",
        Some("$"),
    );
    t.raw(
        "create garbage",
        "POST",
        c,
        Some("application/json"),
        "{name",
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "create no content-type",
        "POST",
        c,
        None,
        r#"{"name": "n", "schema": "bddx"}"#,
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    t.raw(
        "create as NDJSON",
        "POST",
        c,
        Some("application/x-ndjson"),
        r#"{"name": "n", "schema": "bddx"}"#,
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    // The client resolves `%2e%2e` to `..` before sending: no route is left.
    t.raw(
        "GET collection %2e%2e",
        "GET",
        &format!("{c}/%2e%2e"),
        None,
        "",
        404,
        "route_not_found",
        None,
    );
    for p in ["..%2Fbx", "..%2F..%2Fetc", "nope", "%2E%2E%2Fbx"] {
        t.raw(
            &format!("GET collection {p}"),
            "GET",
            &format!("{c}/{p}"),
            None,
            "",
            404,
            "collection_not_found",
            Some("collection"),
        );
    }
    t.raw(
        "compact unknown collection",
        "POST",
        "/v1/collections/nope/compact",
        Some("application/json"),
        "{}",
        404,
        "collection_not_found",
        Some("collection"),
    );
    t.raw(
        "compact without content-type",
        "POST",
        "/v1/collections/bx/compact",
        None,
        "",
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
}

fn experience_cases(t: &mut Table) {
    let x = "/v1/collections/bx/experiences";
    t.raw(
        "GET experience unknown",
        "GET",
        &format!("{x}/nope"),
        None,
        "",
        404,
        "experience_not_found",
        Some("id"),
    );
    t.raw(
        "GET experience %00",
        "GET",
        &format!("{x}/%00"),
        None,
        "",
        404,
        "experience_not_found",
        Some("id"),
    );
    t.raw(
        "GET experience %zz",
        "GET",
        &format!("{x}/%zz"),
        None,
        "",
        404,
        "experience_not_found",
        Some("id"),
    );
    t.raw(
        "GET experience %FF",
        "GET",
        &format!("{x}/%FF"),
        None,
        "",
        400,
        "invalid_path",
        Some("path"),
    );
    t.raw(
        "GET experience 100 KB",
        "GET",
        &format!("{x}/{}", "a".repeat(100_000 / 2)),
        None,
        "",
        414,
        "uri_too_long",
        None,
    );
    t.raw(
        "GET experience 10 KB",
        "GET",
        &format!("{x}/{}", "a".repeat(10_000)),
        None,
        "",
        414,
        "uri_too_long",
        None,
    );
    t.raw(
        "DELETE unknown experience",
        "DELETE",
        &format!("{x}/nope"),
        None,
        "",
        404,
        "experience_not_found",
        Some("id"),
    );
    t.raw(
        "DELETE experience %FF",
        "DELETE",
        &format!("{x}/%FF"),
        None,
        "",
        400,
        "invalid_path",
        Some("path"),
    );
    t.raw(
        "DELETE with text body",
        "DELETE",
        &format!("{x}/a"),
        Some("text/plain"),
        "x",
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    t.raw(
        "GET experience unknown collection",
        "GET",
        "/v1/collections/nope/experiences/a",
        None,
        "",
        404,
        "collection_not_found",
        Some("collection"),
    );
}

fn query_cases(t: &mut Table) {
    let bad = |t: &mut Table, name: &str, f: &dyn Fn(&mut Value), code, field: Option<&str>| {
        t.json(name, "POST", Q, q(f), 400, code, field);
    };
    bad(
        t,
        "query k=0",
        &|v| v["k"] = json!(0),
        "invalid_value",
        Some("k"),
    );
    bad(
        t,
        "query k=-1",
        &|v| v["k"] = json!(-1),
        "invalid_value",
        Some("k"),
    );
    bad(
        t,
        "query k=1e9",
        &|v| v["k"] = json!(1_000_000_000u64),
        "invalid_value",
        Some("k"),
    );
    bad(
        t,
        "query k=2.5",
        &|v| v["k"] = json!(2.5),
        "invalid_value",
        Some("k"),
    );
    bad(
        t,
        "query k string",
        &|v| v["k"] = json!("3"),
        "invalid_value",
        Some("k"),
    );
    bad(
        t,
        "query k=2^64",
        &|v| v["k"] = json!(18446744073709551616.0),
        "invalid_value",
        Some("k"),
    );
    bad(
        t,
        "query k null",
        &|v| v["k"] = json!([]),
        "invalid_value",
        Some("k"),
    );
    bad(
        t,
        "query ef=1e9",
        &|v| v["ef"] = json!(1_000_000_000u64),
        "invalid_value",
        Some("ef"),
    );
    bad(
        t,
        "query ef=0",
        &|v| v["ef"] = json!(0),
        "invalid_value",
        Some("ef"),
    );
    bad(
        t,
        "query exact string",
        &|v| v["exact"] = json!("yes"),
        "invalid_type",
        Some("exact"),
    );
    bad(
        t,
        "query with_vectors number",
        &|v| v["with_vectors"] = json!(1),
        "invalid_type",
        Some("with_vectors"),
    );
    bad(
        t,
        "query control wrong dims",
        &|v| v["control"] = json!([1.0]),
        "dimension_mismatch",
        Some("control"),
    );
    bad(
        t,
        "query control 1e39",
        &|v| v["control"][2] = json!(1e39),
        "non_finite",
        Some("control[2]"),
    );
    bad(
        t,
        "query video wrong dims",
        &|v| v["video"] = json!([1.0, 2.0]),
        "dimension_mismatch",
        Some("video"),
    );
    bad(
        t,
        "query unknown field",
        &|v| v["kk"] = json!(1),
        "unknown_field",
        Some("kk"),
    );
    bad(
        t,
        "query predicates unknown",
        &|v| v["predicates"] = json!(["Flying"]),
        "unknown_predicate",
        Some("predicates[0]"),
    );
    bad(
        t,
        "query predicates 2000 names",
        &|v| v["predicates"] = json!(vec!["HCSKeep"; 2000]),
        "too_many",
        Some("predicates"),
    );
    bad(
        t,
        "filter must_have unknown",
        &|v| v["filter"] = json!({"must_have": ["Flying"]}),
        "unknown_predicate",
        Some("filter.must_have[0]"),
    );
    bad(
        t,
        "filter unknown key",
        &|v| v["filter"] = json!({"nope": 1}),
        "unknown_field",
        Some("filter.nope"),
    );
    bad(
        t,
        "filter exclude_ids non-string",
        &|v| v["filter"] = json!({"exclude_ids": [1]}),
        "invalid_type",
        Some("filter.exclude_ids[0]"),
    );
    bad(
        t,
        "filter exclude_payload array",
        &|v| v["filter"] = json!({"exclude_payload": [1]}),
        "invalid_type",
        Some("filter.exclude_payload"),
    );
    bad(
        t,
        "filter exclude_ids 1e5 entries",
        &|v| v["filter"] = json!({"exclude_ids": vec!["a"; 100_000]}),
        "too_many",
        Some("filter.exclude_ids"),
    );
    let many: serde_json::Map<String, Value> =
        (0..100).map(|i| (format!("f{i}"), json!(i))).collect();
    bad(
        t,
        "filter exclude_payload 100 fields",
        &|v| v["filter"] = json!({"exclude_payload": many.clone()}),
        "too_many",
        Some("filter.exclude_payload"),
    );
    bad(
        t,
        "filter must_have 2000 names",
        &|v| v["filter"] = json!({"must_have": vec!["HCSKeep"; 2000]}),
        "too_many",
        Some("filter.must_have"),
    );
    t.json(
        "query empty {}",
        "POST",
        Q,
        json!({}),
        400,
        "empty_query",
        Some("$"),
    );
    t.json(
        "query body array",
        "POST",
        Q,
        json!([q(|_| {})]),
        400,
        "invalid_type",
        Some("$"),
    );
    t.raw(
        "query garbage",
        "POST",
        Q,
        Some("application/json"),
        "{k:",
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "query ndjson ct",
        "POST",
        Q,
        Some("application/x-ndjson"),
        q(|_| {}).to_string(),
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    t.raw(
        "query no content-type",
        "POST",
        Q,
        None,
        q(|_| {}).to_string(),
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    t.json(
        "query unknown collection",
        "POST",
        "/v1/collections/nope/query",
        q(|_| {}),
        404,
        "collection_not_found",
        Some("collection"),
    );
    t.raw(
        "query via GET",
        "GET",
        Q,
        None,
        "",
        405,
        "method_not_allowed",
        None,
    );

    let qs = |n: usize, k: u64| json!({"queries": vec![q(|v| v["k"] = json!(k)); n]});
    t.json(
        "batch 10001 queries",
        "POST",
        QB,
        qs(10_001, 1),
        413,
        "batch_too_large",
        Some("queries"),
    );
    t.json(
        "batch k x queries over the bound",
        "POST",
        QB,
        qs(100, 1000),
        413,
        "batch_too_large",
        Some("queries"),
    );
    t.json(
        "batch queries not list",
        "POST",
        QB,
        json!({"queries": 3}),
        400,
        "invalid_type",
        Some("queries"),
    );
    t.json(
        "batch queries missing",
        "POST",
        QB,
        json!({}),
        400,
        "missing_field",
        Some("queries"),
    );
    t.json(
        "batch one bad query in middle",
        "POST",
        QB,
        json!({"queries": [q(|_| {}), q(|v| v["control"] = json!([1.0])), q(|_| {})]}),
        400,
        "dimension_mismatch",
        Some("queries[1].control"),
    );
    t.json(
        "batch unknown top field",
        "POST",
        QB,
        json!({"queries": [q(|_| {})], "k": 5}),
        400,
        "unknown_field",
        Some("k"),
    );
    t.json(
        "batch body array",
        "POST",
        QB,
        json!([q(|_| {})]),
        400,
        "invalid_type",
        Some("$"),
    );
    t.json(
        "batch query k=0",
        "POST",
        QB,
        json!({"queries": [q(|v| v["k"] = json!(0))]}),
        400,
        "invalid_value",
        Some("queries[0].k"),
    );
}

fn pipeline_cases(t: &mut Table) {
    let v = "/v1/collections/bx/verify";
    let j = Some("application/json");
    t.raw(
        "verify garbage",
        "POST",
        v,
        j,
        "{{",
        400,
        "malformed_json",
        Some("$"),
    );
    t.json(
        "verify {}",
        "POST",
        v,
        json!({}),
        400,
        "missing_field",
        Some("mllm_actions"),
    );
    t.json(
        "verify unknown predicate",
        "POST",
        v,
        json!({"mllm_actions": ["Stop"], "predicates": ["Flying"]}),
        400,
        "unknown_predicate",
        Some("predicates"),
    );
    t.json(
        "verify unknown action",
        "POST",
        v,
        json!({"mllm_actions": ["Fly"]}),
        400,
        "unknown_predicate",
        Some("mllm_actions"),
    );
    t.json(
        "verify empty actions",
        "POST",
        v,
        json!({"mllm_actions": []}),
        400,
        "invalid_value",
        Some("mllm_actions"),
    );
    t.json(
        "verify rules bogus",
        "POST",
        v,
        json!({"mllm_actions": ["Stop"], "rules": "bogus"}),
        400,
        "invalid_value",
        Some("rules"),
    );
    t.json(
        "verify unknown field",
        "POST",
        v,
        json!({"mllm_actions": ["Stop"], "x": 1}),
        400,
        "unknown_field",
        Some("x"),
    );
    t.json(
        "verify body array",
        "POST",
        v,
        json!(["Stop"]),
        400,
        "invalid_type",
        Some("$"),
    );
    t.json(
        "verify unknown collection",
        "POST",
        "/v1/collections/nope/verify",
        json!({"mllm_actions": ["Stop"]}),
        404,
        "collection_not_found",
        Some("collection"),
    );
    t.raw(
        "verify no content-type",
        "POST",
        v,
        None,
        r#"{"mllm_actions": ["Stop"]}"#,
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    let p = "/v1/collections/bx/prompt";
    t.json(
        "prompt garbage",
        "POST",
        p,
        json!({"experience": 5}),
        400,
        "invalid_type",
        Some("experience"),
    );
    t.json(
        "prompt body array",
        "POST",
        p,
        json!([]),
        400,
        "invalid_type",
        Some("$"),
    );
    t.json(
        "prompt unknown field",
        "POST",
        p,
        json!({"nope": 1}),
        400,
        "unknown_field",
        Some("nope"),
    );
    t.json(
        "prompt unknown collection",
        "POST",
        "/v1/collections/nope/prompt",
        json!({}),
        404,
        "collection_not_found",
        Some("collection"),
    );
    let d = "/v1/collections/bx/drive";
    let ex = json!({"control": control(), "predicates": []});
    t.json(
        "drive k=1e9",
        "POST",
        d,
        json!({"experience": ex, "k": 1_000_000_000u64}),
        400,
        "invalid_value",
        Some("k"),
    );
    t.json(
        "drive k=-1",
        "POST",
        d,
        json!({"experience": ex, "k": -1}),
        400,
        "invalid_value",
        Some("k"),
    );
    t.json(
        "drive reprompts=1e9",
        "POST",
        d,
        json!({"experience": ex, "reprompts": 1_000_000_000u64}),
        400,
        "invalid_value",
        Some("reprompts"),
    );
    t.json(
        "drive experience wrong dims",
        "POST",
        d,
        json!({"experience": {"control": [1.0]}}),
        400,
        "dimension_mismatch",
        Some("experience.control"),
    );
    t.raw(
        "drive garbage",
        "POST",
        d,
        j,
        "nope",
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "drive text/plain",
        "POST",
        d,
        Some("text/plain"),
        "{}",
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
}

fn job_cases(t: &mut Table) {
    let bad = |t: &mut Table, name: &str, body: Value, code, field: &str| {
        t.json(name, "POST", IDX, body, 400, code, Some(field));
    };
    bad(t, "index m=0", json!({"m": 0}), "invalid_value", "m");
    bad(
        t,
        "index m=1e6",
        json!({"m": 1_000_000}),
        "invalid_value",
        "m",
    );
    bad(
        t,
        "index ef_construction=1e9",
        json!({"ef_construction": 1_000_000_000u64}),
        "invalid_value",
        "ef_construction",
    );
    bad(
        t,
        "index threads=1e6",
        json!({"threads": 1_000_000}),
        "invalid_value",
        "threads",
    );
    bad(
        t,
        "index seed negative",
        json!({"seed": -1}),
        "invalid_value",
        "seed",
    );
    bad(
        t,
        "index quantization q4",
        json!({"quantization": "q4"}),
        "invalid_value",
        "quantization",
    );
    bad(
        t,
        "index unknown param",
        json!({"mm": 8}),
        "unknown_field",
        "mm",
    );
    t.json(
        "index body [1,2]",
        "POST",
        IDX,
        json!([1, 2]),
        400,
        "invalid_type",
        Some("$"),
    );
    t.json(
        "index body 42",
        "POST",
        IDX,
        json!(42),
        400,
        "invalid_type",
        Some("$"),
    );
    t.json(
        "index body null",
        "POST",
        IDX,
        Value::Null,
        400,
        "invalid_type",
        Some("$"),
    );
    t.json(
        "index body string",
        "POST",
        IDX,
        json!("m"),
        400,
        "invalid_type",
        Some("$"),
    );
    t.raw(
        "index garbage body",
        "POST",
        IDX,
        Some("application/json"),
        "{m",
        400,
        "malformed_json",
        Some("$"),
    );
    t.raw(
        "index no content-type",
        "POST",
        IDX,
        None,
        "",
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    t.json(
        "index unknown collection",
        "POST",
        "/v1/collections/nope/index",
        json!({}),
        404,
        "collection_not_found",
        Some("collection"),
    );

    let tr = |t: &mut Table, name: &str, body: Value, code, field: &str| {
        t.json(name, "POST", TRAIN, body, 400, code, Some(field));
    };
    tr(
        t,
        "train epochs=0",
        json!({"epochs": 0}),
        "invalid_value",
        "epochs",
    );
    tr(
        t,
        "train epochs=-5",
        json!({"epochs": -5}),
        "invalid_value",
        "epochs",
    );
    tr(
        t,
        "train epochs=1e9",
        json!({"epochs": 1_000_000_000u64}),
        "invalid_value",
        "epochs",
    );
    tr(
        t,
        "train epochs string",
        json!({"epochs": "5"}),
        "invalid_value",
        "epochs",
    );
    tr(
        t,
        "train batch=1",
        json!({"batch": 1}),
        "invalid_value",
        "batch",
    );
    tr(
        t,
        "train batch=1e9",
        json!({"batch": 1_000_000_000u64}),
        "invalid_value",
        "batch",
    );
    tr(
        t,
        "train hidden=0",
        json!({"hidden": 0}),
        "invalid_value",
        "hidden",
    );
    tr(
        t,
        "train hidden=1e4",
        json!({"hidden": 10_000}),
        "invalid_value",
        "hidden",
    );
    tr(
        t,
        "train hidden=1e6",
        json!({"hidden": 1_000_000}),
        "invalid_value",
        "hidden",
    );
    tr(
        t,
        "train hidden=2^40",
        json!({"hidden": 1_099_511_627_776u64}),
        "invalid_value",
        "hidden",
    );
    tr(t, "train lr=-1", json!({"lr": -1}), "invalid_value", "lr");
    tr(t, "train lr=0", json!({"lr": 0}), "invalid_value", "lr");
    tr(
        t,
        "train lr=1e308",
        json!({"lr": 1e308}),
        "invalid_value",
        "lr",
    );
    tr(
        t,
        "train tau=1e-30",
        json!({"tau": 1e-30}),
        "invalid_value",
        "tau",
    );
    tr(
        t,
        "train tau=1e9",
        json!({"tau": 1e9}),
        "invalid_value",
        "tau",
    );
    tr(
        t,
        "train fused_tau=0",
        json!({"fused_tau": 0}),
        "invalid_value",
        "fused_tau",
    );
    tr(
        t,
        "train label_weight 5",
        json!({"label_weight": 5}),
        "invalid_value",
        "label_weight",
    );
    tr(
        t,
        "train label_weight -1",
        json!({"label_weight": -1}),
        "invalid_value",
        "label_weight",
    );
    tr(
        t,
        "train unknown field epoch",
        json!({"epoch": 5}),
        "invalid_value",
        "epoch",
    );
    tr(
        t,
        "train text_encoder bogus",
        json!({"text_encoder": "bogus"}),
        "invalid_value",
        "text_encoder",
    );
    tr(
        t,
        "train no modality",
        json!({"no_video": true, "no_control": true, "no_predicates": true}),
        "invalid_value",
        "no_video",
    );
    tr(
        t,
        "train minilm_dir /etc",
        json!({"text_encoder": "minilm", "minilm_dir": "/etc"}),
        "invalid_training_data",
        "minilm_dir",
    );
    tr(
        t,
        "train minilm_dir /nonexistent",
        json!({"text_encoder": "minilm", "minilm_dir": "/nonexistent"}),
        "invalid_training_data",
        "minilm_dir",
    );
    tr(
        t,
        "train minilm_dir /dev/zero",
        json!({"text_encoder": "minilm", "minilm_dir": "/dev/zero"}),
        "invalid_training_data",
        "minilm_dir",
    );
    tr(
        t,
        "train minilm_dir 5000 bytes",
        json!({"text_encoder": "minilm", "minilm_dir": "a".repeat(5000)}),
        "invalid_value",
        "minilm_dir",
    );
    tr(
        t,
        "train provided (none present)",
        json!({"text_encoder": "provided"}),
        "invalid_training_data",
        "collection",
    );
    tr(
        t,
        "train over the memory budget",
        json!({"hidden": 4096, "batch": 8192}),
        "job_too_large",
        "hidden",
    );
    t.raw(
        "train garbage body",
        "POST",
        TRAIN,
        Some("application/json"),
        "{e",
        400,
        "malformed_json",
        Some("$"),
    );
    t.json(
        "train body array",
        "POST",
        TRAIN,
        json!([1]),
        400,
        "invalid_value",
        Some("$"),
    );
    t.raw(
        "train no content-type",
        "POST",
        TRAIN,
        None,
        "",
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
    t.json(
        "train unknown collection",
        "POST",
        "/v1/collections/nope/train",
        json!({}),
        404,
        "collection_not_found",
        Some("collection"),
    );
    t.raw(
        "train status abc",
        "GET",
        "/v1/collections/bx/train/abc",
        None,
        "",
        400,
        "invalid_value",
        Some("job"),
    );
    t.raw(
        "train status 999",
        "GET",
        "/v1/collections/bx/train/999",
        None,
        "",
        404,
        "job_not_found",
        Some("job"),
    );

    t.raw(
        "GET job abc",
        "GET",
        "/v1/jobs/abc",
        None,
        "",
        400,
        "invalid_value",
        Some("id"),
    );
    t.raw(
        "GET job 2^70",
        "GET",
        "/v1/jobs/1180591620717411303424",
        None,
        "",
        400,
        "invalid_value",
        Some("id"),
    );
    t.raw(
        "DELETE job -1",
        "DELETE",
        "/v1/jobs/-1",
        None,
        "",
        400,
        "invalid_value",
        Some("id"),
    );
    t.raw(
        "GET job 999999",
        "GET",
        "/v1/jobs/999999",
        None,
        "",
        404,
        "job_not_found",
        Some("id"),
    );
    t.raw(
        "DELETE job 999999",
        "DELETE",
        "/v1/jobs/999999",
        None,
        "",
        404,
        "job_not_found",
        Some("id"),
    );

    let em = "/v1/collections/bx/embedder";
    t.json(
        "embedder model ../../etc",
        "PUT",
        em,
        json!({"model": "../../etc"}),
        400,
        "invalid_value",
        Some("model"),
    );
    t.json(
        "embedder model missing",
        "PUT",
        em,
        json!({}),
        400,
        "missing_field",
        Some("model"),
    );
    t.json(
        "embedder model nonexistent",
        "PUT",
        em,
        json!({"model": "m-0000"}),
        400,
        "unknown_model",
        Some("model"),
    );
    t.json(
        "embedder unknown field",
        "PUT",
        em,
        json!({"model": "baseline", "x": 1}),
        400,
        "unknown_field",
        Some("x"),
    );
    t.raw(
        "embedder no content-type",
        "PUT",
        em,
        None,
        r#"{"model": "baseline"}"#,
        415,
        "unsupported_media_type",
        Some("content-type"),
    );
}

/// `experiences/get`, `/scroll`, `/count`, `/delete`.
fn read_cases(t: &mut Table) {
    let many: Vec<String> = (0..10_001).map(|i| format!("r{i}")).collect();
    let cases: Vec<(&str, &str, Value, u16, &'static str, &str)> = vec![
        (
            "get without ids",
            "get",
            json!({}),
            400,
            "missing_field",
            "ids",
        ),
        (
            "get empty ids",
            "get",
            json!({"ids": []}),
            400,
            "invalid_value",
            "ids",
        ),
        (
            "get ids not a list",
            "get",
            json!({"ids": "r1"}),
            400,
            "invalid_type",
            "ids",
        ),
        (
            "get an id twice",
            "get",
            json!({"ids": ["r1", "r2", "r1"]}),
            400,
            "duplicate_id",
            "ids[2]",
        ),
        (
            "get an empty id",
            "get",
            json!({"ids": ["r1", ""]}),
            400,
            "invalid_id",
            "ids[1]",
        ),
        (
            "get 10001 ids",
            "get",
            json!({ "ids": many }),
            400,
            "too_many",
            "ids",
        ),
        (
            "get with_vectors a string",
            "get",
            json!({"ids": ["r1"], "with_vectors": "yes"}),
            400,
            "invalid_type",
            "with_vectors",
        ),
        (
            "get unknown field",
            "get",
            json!({"ids": ["r1"], "id": "r2"}),
            400,
            "unknown_field",
            "id",
        ),
        (
            "scroll limit 0",
            "scroll",
            json!({"limit": 0}),
            400,
            "invalid_value",
            "limit",
        ),
        (
            "scroll limit 10001",
            "scroll",
            json!({"limit": 10_001}),
            400,
            "invalid_value",
            "limit",
        ),
        (
            "scroll limit fractional",
            "scroll",
            json!({"limit": 1.5}),
            400,
            "invalid_value",
            "limit",
        ),
        (
            "scroll offset empty",
            "scroll",
            json!({"offset": ""}),
            400,
            "invalid_offset",
            "offset",
        ),
        (
            "scroll offset a number",
            "scroll",
            json!({"offset": 3}),
            400,
            "invalid_type",
            "offset",
        ),
        (
            "scroll offset 513 bytes",
            "scroll",
            json!({"offset": "o".repeat(513)}),
            400,
            "invalid_offset",
            "offset",
        ),
        (
            "scroll offset control char",
            "scroll",
            json!({"offset": "r\u{7}"}),
            400,
            "invalid_offset",
            "offset",
        ),
        (
            "scroll filter unknown predicate",
            "scroll",
            json!({"filter": {"must_have": ["Flying"]}}),
            400,
            "unknown_predicate",
            "filter.must_have[0]",
        ),
        (
            "scroll filter 10001 exclude_ids",
            "scroll",
            json!({"filter": {"exclude_ids": many}}),
            400,
            "too_many",
            "filter.exclude_ids",
        ),
        (
            "scroll filter not an object",
            "scroll",
            json!({"filter": 3}),
            400,
            "invalid_type",
            "filter",
        ),
        (
            "scroll unknown field",
            "scroll",
            json!({"cursor": "r1"}),
            400,
            "unknown_field",
            "cursor",
        ),
        (
            "count filter unknown key",
            "count",
            json!({"filter": {"nope": 1}}),
            400,
            "unknown_field",
            "filter.nope",
        ),
        (
            "count body an array",
            "count",
            json!([]),
            400,
            "invalid_type",
            "$",
        ),
        (
            "delete ids and filter",
            "delete",
            json!({"ids": ["r1"], "filter": {"exclude_ids": ["r2"]}}),
            400,
            "conflicting_fields",
            "filter",
        ),
        (
            "delete neither ids nor filter",
            "delete",
            json!({}),
            400,
            "missing_field",
            "ids",
        ),
        (
            "delete empty filter",
            "delete",
            json!({"filter": {}}),
            400,
            "empty_filter",
            "filter",
        ),
        (
            "delete empty ids",
            "delete",
            json!({"ids": []}),
            400,
            "invalid_value",
            "ids",
        ),
        (
            "delete an id twice",
            "delete",
            json!({"ids": ["r1", "r1"]}),
            400,
            "duplicate_id",
            "ids[1]",
        ),
        (
            "delete 10001 ids",
            "delete",
            json!({ "ids": many }),
            400,
            "too_many",
            "ids",
        ),
        (
            "delete filter unknown predicate",
            "delete",
            json!({"filter": {"must_have": ["Flying"]}}),
            400,
            "unknown_predicate",
            "filter.must_have[0]",
        ),
        (
            "delete filter too many payload fields",
            "delete",
            json!({"filter": {"exclude_payload": (0..65).map(|i| (format!("f{i}"), json!(1))).collect::<serde_json::Map<String, Value>>()}}),
            400,
            "too_many",
            "filter.exclude_payload",
        ),
    ];
    for (name, verb, body, status, code, field) in cases {
        let path = format!("/v1/collections/bx/experiences/{verb}");
        t.json(name, "POST", &path, body, status, code, Some(field));
    }
    for verb in ["get", "scroll", "count", "delete"] {
        let path = format!("/v1/collections/bx/experiences/{verb}");
        t.raw(
            &format!("{verb} malformed JSON"),
            "POST",
            &path,
            Some("application/json"),
            "{",
            400,
            "malformed_json",
            Some("$"),
        );
        t.raw(
            &format!("{verb} as NDJSON"),
            "POST",
            &path,
            Some("application/x-ndjson"),
            "{}",
            415,
            "unsupported_media_type",
            Some("content-type"),
        );
        t.raw(
            &format!("{verb} without a content type"),
            "POST",
            &path,
            None,
            "{}",
            415,
            "unsupported_media_type",
            Some("content-type"),
        );
        t.json(
            &format!("{verb} unknown collection"),
            "POST",
            &format!("/v1/collections/nope/experiences/{verb}"),
            json!({"ids": ["r1"]}),
            404,
            "collection_not_found",
            Some("collection"),
        );
    }
}

fn route_cases(t: &mut Table) {
    t.raw(
        "unknown route",
        "GET",
        "/v1/nothing",
        None,
        "",
        404,
        "route_not_found",
        None,
    );
    t.raw(
        "unknown route POST",
        "POST",
        "/v1/nothing",
        Some("application/json"),
        "{}",
        404,
        "route_not_found",
        None,
    );
    t.raw(
        "PUT on /v1/collections",
        "PUT",
        "/v1/collections",
        Some("application/json"),
        "{}",
        405,
        "method_not_allowed",
        None,
    );
    // DELETE drops the collection (tests/lifecycle.rs); PUT is not a method of it.
    t.raw(
        "PUT on /v1/collections/bx",
        "PUT",
        "/v1/collections/bx",
        Some("application/json"),
        "{}",
        405,
        "method_not_allowed",
        None,
    );
    t.raw(
        "POST on /healthz",
        "POST",
        "/healthz",
        Some("application/json"),
        "{}",
        405,
        "method_not_allowed",
        None,
    );
    t.raw(
        "PATCH experience",
        "PATCH",
        "/v1/collections/bx/experiences/a",
        Some("application/json"),
        "{}",
        405,
        "method_not_allowed",
        None,
    );
    t.raw(
        "GET on ingest",
        "GET",
        ING,
        None,
        "",
        405,
        "method_not_allowed",
        None,
    );
    t.raw(
        "invalid UTF-8 collection",
        "GET",
        "/v1/collections/%C3%28",
        None,
        "",
        400,
        "invalid_path",
        Some("path"),
    );
}

/// Every file under `dir` and its bytes.
fn snapshot(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let p = entry.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().display().to_string();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_input_is_refused_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    // A small budget, so that a request within every per-parameter limit is still refused.
    s.svc.set_job_memory_budget(64 << 20);
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    let rows: Vec<Value> = (0..20)
        .map(|i| exp(&format!("r{i}"), i as f64, &["HCSKeep"], &format!("v{i}")))
        .collect();
    let r = post(&s.url(ING), &json!({ "experiences": rows })).await;
    assert_eq!(r.0, 200, "{}", r.1);

    let mut t = Table::default();
    ingest_cases(&mut t);
    large_batch_cases(&mut t);
    collection_cases(&mut t);
    experience_cases(&mut t);
    query_cases(&mut t);
    pipeline_cases(&mut t);
    job_cases(&mut t);
    read_cases(&mut t);
    route_cases(&mut t);
    assert!(t.0.len() >= 150, "{} cases", t.0.len());

    let before = snapshot(dir.path());
    let http = reqwest::Client::new();
    let mut wrong = Vec::new();
    for c in &t.0 {
        let mut req = http.request(c.method.clone(), s.url(&c.path));
        if let Some(ct) = c.content_type {
            req = req.header("content-type", ct);
        }
        if !c.body.is_empty() {
            req = req.body(c.body.clone());
        }
        let resp = req.send().await.expect("send");
        let status = resp.status().as_u16();
        let is_json = resp
            .headers()
            .get("content-type")
            .is_some_and(|v| v.as_bytes().starts_with(b"application/json"));
        let v: Value = resp.json().await.unwrap_or(Value::Null);
        let got = (
            status,
            v["error"]["code"].as_str().map(str::to_string),
            v["error"]["field"].as_str().map(str::to_string),
        );
        let want = (c.status, Some(c.code.to_string()), c.field.clone());
        if got != want || !is_json || v["error"]["message"].as_str().is_none_or(str::is_empty) {
            wrong.push(format!("{}: wanted {want:?}, got {got:?}: {v}", c.name));
        }
        assert_eq!(
            get(&s.url("/healthz")).await.0,
            200,
            "the server died after {}",
            c.name
        );
        if before != snapshot(dir.path()) {
            wrong.push(format!("{}: the data directory changed", c.name));
            break;
        }
    }
    assert!(
        wrong.is_empty(),
        "{} of {} cases:\n{}",
        wrong.len(),
        t.0.len(),
        wrong.join("\n")
    );
    // The collection is as it was.
    assert_eq!(get(&s.url("/v1/collections/bx")).await.1["experiences"], 20);
    s.stop().await;
}

/// Whatever a client names as `minilm_dir`, the answer says only that the folder is not usable:
/// it does not tell which server paths exist, are folders, or are readable.
#[tokio::test]
async fn minilm_dir_answers_reveal_no_server_paths() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let r = post(
        &s.url("/v1/collections"),
        &json!({"name": "bx", "schema": "bddx"}),
    )
    .await;
    assert_eq!(r.0, 201, "{}", r.1);
    let rows: Vec<Value> = (0..20)
        .map(|i| exp(&format!("r{i}"), i as f64, &["HCSKeep"], "v"))
        .collect();
    assert_eq!(
        post(&s.url(ING), &json!({ "experiences": rows })).await.0,
        200
    );
    let mut answers = Vec::new();
    for p in ["/etc", "/nonexistent", "/dev/zero", "/proc/self", "/root"] {
        let r = post(
            &s.url(TRAIN),
            &json!({"text_encoder": "minilm", "minilm_dir": p}),
        )
        .await;
        assert_error(&r, 400, "invalid_training_data", Some("minilm_dir"));
        let msg = r.1["error"]["message"]
            .as_str()
            .unwrap()
            .replace(p, "<dir>");
        answers.push(msg);
    }
    assert!(answers.windows(2).all(|w| w[0] == w[1]), "{answers:#?}");
    assert!(get(&s.url("/v1/jobs")).await.1["jobs"]
        .as_array()
        .unwrap()
        .is_empty());
    s.stop().await;
}
