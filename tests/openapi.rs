//! The served `/openapi.json` and the router agree: every documented operation is served with
//! its method and no other, no route is registered outside the document, every `$ref` resolves
//! inside it, the components served from `schemas/` are those files, and real answers match the
//! documented schemas.

mod common;

use std::collections::BTreeSet;

use common::*;
use serde_json::{json, Value};

const METHODS: [&str; 5] = ["get", "post", "put", "delete", "patch"];

/// A concrete URL path for a documented one: collection `c`, experience, job, alias, snapshot
/// and payload field `1`.
fn concrete(path: &str, c: &str) -> String {
    let mut out = path.replace("{c}", c);
    for p in ["{id}", "{job}", "{a}", "{name}", "{field}"] {
        out = out.replace(p, "1");
    }
    out
}

async fn send(method: &str, url: &str) -> (u16, Value) {
    let client = reqwest::Client::new();
    let req = match method {
        "get" => client.get(url),
        "post" => client.post(url).json(&json!({})),
        "put" => client.put(url).json(&json!({})),
        "delete" => client.delete(url),
        "patch" => client.patch(url).json(&json!({})),
        other => panic!("no such method {other}"),
    };
    let r = req.send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

fn operations(doc: &Value) -> Vec<(String, String)> {
    let mut out = Vec::new();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        for m in METHODS {
            if item.get(m).is_some() {
                out.push((m.to_string(), path.clone()));
            }
        }
    }
    out
}

#[tokio::test]
async fn every_documented_operation_is_served_with_its_method_and_no_other() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let (st, doc) = get(&s.url("/openapi.json")).await;
    assert_eq!(st, 200);
    assert_eq!(doc["openapi"], "3.1.0");
    let ops = operations(&doc);
    assert!(ops.len() >= 20, "{ops:?}");
    // A collection that does not exist: every route answers without side effects.
    for (path, item) in doc["paths"].as_object().unwrap() {
        let url = s.url(&concrete(path, "nope"));
        for m in METHODS {
            let (status, body) = send(m, &url).await;
            if item.get(m).is_some() {
                assert!(
                    status != 405 && body["error"]["code"] != "route_not_found",
                    "{m} {path} is documented but the router answers {status} {body}"
                );
            } else {
                assert_eq!(
                    (status, body["error"]["code"].as_str()),
                    (405, Some("method_not_allowed")),
                    "{m} {path} is served but not documented"
                );
            }
        }
    }
    s.stop().await;
}

/// Every `.rs` file under `dir`.
fn sources(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// A route registered with axum's `.route(...)` (or a nested router) is served without a
/// document entry; `routes!` registers both at once.
#[test]
fn no_route_is_registered_outside_the_document() {
    let mut files = Vec::new();
    sources(&repo().join("src/http"), &mut files);
    let mut found = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        for (i, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            for call in [".route(", ".route_service(", ".nest(", ".nest_service("] {
                if code.contains(call) {
                    found.push(format!("{}:{}: {}", f.display(), i + 1, line.trim()));
                }
            }
        }
    }
    assert!(
        found.is_empty(),
        "routes outside the OpenAPI document (annotate the handler with #[utoipa::path] and \
         register it with .routes(routes!(handler))):\n{}",
        found.join("\n")
    );
}

fn refs<'a>(v: &'a Value, out: &mut Vec<&'a str>) {
    match v {
        Value::Object(o) => {
            if let Some(Value::String(r)) = o.get("$ref") {
                out.push(r);
            }
            o.values().for_each(|v| refs(v, out));
        }
        Value::Array(a) => a.iter().for_each(|v| refs(v, out)),
        _ => {}
    }
}

#[test]
fn refs_resolve_inside_the_document_and_operation_ids_are_unique() {
    let doc = safeauto_db::http::openapi::document();
    let mut all = Vec::new();
    refs(doc, &mut all);
    assert!(all.len() > 20);
    for r in all {
        let pointer = r
            .strip_prefix('#')
            .unwrap_or_else(|| panic!("{r}: not a reference inside the document"));
        assert!(doc.pointer(pointer).is_some(), "{r} points to nowhere");
    }
    let mut ids = BTreeSet::new();
    for (m, path) in operations(doc) {
        let op = &doc["paths"][&path][&m];
        let id = op["operationId"]
            .as_str()
            .unwrap_or_else(|| panic!("{m} {path}: no operationId"));
        assert!(ids.insert(id.to_string()), "operationId {id} twice");
        assert!(op["responses"].as_object().is_some_and(|r| !r.is_empty()));
        // A body route documents its body; the error envelope is referenced, never inlined.
        if m == "post" || m == "put" {
            for status in ["413", "415"] {
                if let Some(r) = op["responses"].get(status) {
                    assert_eq!(
                        r["content"]["application/json"]["schema"]["$ref"],
                        "#/components/schemas/Error"
                    );
                }
            }
        }
    }
    // Job ids are integers on the wire.
    for p in ["/v1/jobs/{id}", "/v1/collections/{c}/train/{job}"] {
        let params = doc["paths"][p]["get"]["parameters"].as_array().unwrap();
        let id = params.iter().find(|p| p["name"] != "c").unwrap();
        assert_eq!(id["schema"]["type"], "integer", "{p}");
    }
    assert_eq!(
        doc["components"]["schemas"]["JobStatus"]["properties"]["id"]["type"],
        "integer"
    );
    let sec = &doc["components"]["securitySchemes"];
    assert_eq!(sec["api_key"]["name"], "api-key");
    assert_eq!(sec["bearer"]["scheme"], "bearer");
    // Optional: an empty requirement means a server without a key accepts the request.
    assert!(doc["security"].as_array().unwrap().contains(&json!({})));
}

fn schema_file(name: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(repo().join("schemas").join(name)).unwrap())
        .unwrap()
}

#[test]
fn components_from_schemas_are_those_files() {
    use safeauto_db::http::openapi::{file_components, from_file};
    let doc = safeauto_db::http::openapi::document();
    let components = &doc["components"]["schemas"];
    let mut covered = BTreeSet::new();
    for (name, file, text) in file_components() {
        // The compiled-in text is the file on disk.
        assert_eq!(
            serde_json::from_str::<Value>(text).unwrap(),
            schema_file(file),
            "{file}"
        );
        let (schema, defs) = from_file(text);
        assert_eq!(components[name], Value::Object(schema), "{name}");
        for (def, s) in defs {
            assert_eq!(components[&def], Value::Object(s), "{name}: {def}");
        }
        covered.insert(file);
    }
    // The response schema file is derived from the answer struct; it may say less, never
    // something else.
    let file = schema_file("query_response.schema.json");
    let served = &components["QueryResponse"];
    for (field, s) in file["properties"].as_object().unwrap() {
        assert_eq!(
            s.get("type"),
            served["properties"][field].get("type"),
            "QueryResponse.{field}"
        );
    }
    for r in file["required"].as_array().unwrap() {
        assert!(
            served["required"].as_array().unwrap().contains(r),
            "QueryResponse requires {r}"
        );
    }
    covered.insert("query_response.schema.json");
    for e in std::fs::read_dir(repo().join("schemas")).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().to_string();
        if name.ends_with(".schema.json") {
            assert!(covered.contains(name.as_str()), "{name} is not served");
        }
    }
}

/// `body` matches the schema `doc` documents for `method path` answering `status`.
fn check_answer(doc: &Value, method: &str, path: &str, status: u16, body: &Value) {
    let resp = &doc["paths"][path][method]["responses"][status.to_string()];
    let schema = &resp["content"]["application/json"]["schema"];
    assert!(
        schema.is_object(),
        "{method} {path} does not document {status}"
    );
    let mut root = schema.as_object().unwrap().clone();
    root.insert("components".into(), doc["components"].clone());
    let v = jsonschema::validator_for(&Value::Object(root)).expect("schema compiles");
    let errors: Vec<String> = v.iter_errors(body).map(|e| e.to_string()).collect();
    assert!(
        errors.is_empty(),
        "{method} {path} {status}: {errors:?}\n{body}"
    );
}

#[tokio::test]
async fn real_answers_match_the_documented_schemas() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start(dir.path()).await;
    let doc = safeauto_db::http::openapi::document();
    let create = json!({"name": "bx", "schema": "bddx"});
    let (st, body) = post(&s.url("/v1/collections"), &create).await;
    check_answer(doc, "post", "/v1/collections", st, &body);
    assert_eq!(st, 201);
    let (st, body) = post(&s.url("/v1/collections"), &create).await;
    assert_eq!(st, 409);
    check_answer(doc, "post", "/v1/collections", st, &body);
    let batch =
        json!({"experiences": [exp("a", 1.0, &["StopSign"], "v"), exp("b", 2.0, &[], "w")]});
    let (st, body) = post(&s.url("/v1/collections/bx/experiences"), &batch).await;
    assert_eq!(st, 200);
    check_answer(doc, "post", "/v1/collections/{c}/experiences", st, &body);
    for (m, p, st, body) in [
        ("get", "/healthz", get(&s.url("/healthz")).await),
        ("get", "/readyz", get(&s.url("/readyz")).await),
        (
            "get",
            "/v1/collections",
            get(&s.url("/v1/collections")).await,
        ),
        (
            "get",
            "/v1/collections/{c}",
            get(&s.url("/v1/collections/bx")).await,
        ),
        (
            "get",
            "/v1/collections/{c}",
            get(&s.url("/v1/collections/nope")).await,
        ),
    ]
    .map(|(m, p, (st, b))| (m, p, st, b))
    {
        check_answer(doc, m, p, st, &body);
    }
    let q = json!({"predicates": ["StopSign"], "k": 2});
    let (st, body) = post(&s.url("/v1/collections/bx/query"), &q).await;
    assert_eq!(st, 200, "{body}");
    check_answer(doc, "post", "/v1/collections/{c}/query", st, &body);
    let (st, body) = post(&s.url("/v1/collections/bx/query"), &json!({"k": 0})).await;
    assert_eq!(st, 400);
    check_answer(doc, "post", "/v1/collections/{c}/query", st, &body);
    let (st, body) = post(
        &s.url("/v1/collections/bx/query/batch"),
        &json!({"queries": [q, q]}),
    )
    .await;
    assert_eq!(st, 200, "{body}");
    check_answer(doc, "post", "/v1/collections/{c}/query/batch", st, &body);
    let (st, job) = post(&s.url("/v1/collections/bx/index"), &json!({"m": 8})).await;
    assert_eq!(st, 202, "{job}");
    check_answer(doc, "post", "/v1/collections/{c}/index", st, &job);
    let id = job["id"].as_u64().expect("job ids are integers");
    let done = wait_job_at(&s.url(&format!("/v1/jobs/{id}"))).await;
    check_answer(doc, "get", "/v1/jobs/{id}", 200, &done);
    let (st, body) = get(&s.url("/v1/jobs")).await;
    check_answer(doc, "get", "/v1/jobs", st, &body);
    let (st, body) = get(&s.url("/v1/jobs/x")).await;
    assert_eq!(st, 400);
    check_answer(doc, "get", "/v1/jobs/{id}", st, &body);
    let read = |verb: &str| format!("/v1/collections/{{c}}/experiences/{verb}");
    let url = |verb: &str| s.url(&format!("/v1/collections/bx/experiences/{verb}"));
    let filter = json!({"must": [{"predicate": "StopSign"}]});
    for (verb, body) in [
        ("get", json!({"ids": ["a", "zz"]})),
        ("scroll", json!({"limit": 1, "filter": filter})),
        ("count", json!({"filter": filter})),
        ("count", json!({"filter": {"must": [{"nope": 1}]}})),
    ] {
        let (st, answer) = post(&url(verb), &body).await;
        check_answer(doc, "post", &read(verb), st, &answer);
    }
    let (st, body) = put(
        &s.url("/v1/collections/bx/payload-index"),
        &json!({"field": "video_id", "type": "keyword"}),
    )
    .await;
    assert_eq!(st, 200, "{body}");
    check_answer(doc, "put", "/v1/collections/{c}/payload-index", st, &body);
    let (st, body) = put(&s.url("/v1/aliases/live"), &json!({"collection": "bx"})).await;
    assert_eq!(st, 200, "{body}");
    check_answer(doc, "put", "/v1/aliases/{a}", st, &body);
    let (st, body) = get(&s.url("/v1/aliases")).await;
    check_answer(doc, "get", "/v1/aliases", st, &body);
    let (st, body) = post(&s.url("/v1/collections/bx/snapshots"), &json!({})).await;
    assert_eq!(st, 201, "{body}");
    check_answer(doc, "post", "/v1/collections/{c}/snapshots", st, &body);
    let (st, body) = get(&s.url("/v1/collections/bx/snapshots")).await;
    check_answer(doc, "get", "/v1/collections/{c}/snapshots", st, &body);
    let (st, body) = post(&url("delete"), &json!({"filter": filter})).await;
    assert_eq!((st, body["deleted"].as_u64()), (200, Some(1)), "{body}");
    check_answer(doc, "post", &read("delete"), st, &body);
    let (st, body) = delete(&s.url("/v1/collections/bx/experiences/b")).await;
    check_answer(
        doc,
        "delete",
        "/v1/collections/{c}/experiences/{id}",
        st,
        &body,
    );
    s.stop().await;
}
