//! The OpenAPI 3.1 document, assembled from the JSON Schemas in `schemas/` so that the served
//! document, the schema files and the tests that validate examples against them are one source.

use serde_json::{json, Map, Value};

/// One documented operation: method, path, summary, request and response schema components.
pub type Operation = (
    &'static str,
    &'static str,
    &'static str,
    Option<&'static str>,
    Option<&'static str>,
);

/// Every documented operation.
pub const OPERATIONS: &[Operation] = &[
    ("get", "/healthz", "Liveness probe", None, None),
    (
        "get",
        "/readyz",
        "Readiness: 503 naming the collections that failed to open",
        None,
        None,
    ),
    (
        "get",
        "/metrics",
        "Prometheus metrics (text exposition)",
        None,
        None,
    ),
    ("get", "/openapi.json", "This document", None, None),
    (
        "post",
        "/v1/collections",
        "Create a collection from a built-in or inline schema",
        Some("CreateCollection"),
        None,
    ),
    ("get", "/v1/collections", "List collections", None, None),
    (
        "get",
        "/v1/collections/{c}",
        "Schema, counts, embedder and storage state of a collection",
        None,
        None,
    ),
    (
        "post",
        "/v1/collections/{c}/experiences",
        "Ingest a batch (JSON or NDJSON); all-or-nothing; answered once durable",
        Some("IngestExperiences"),
        None,
    ),
    (
        "get",
        "/v1/collections/{c}/experiences/{id}",
        "Fetch one experience",
        None,
        None,
    ),
    (
        "delete",
        "/v1/collections/{c}/experiences/{id}",
        "Delete one experience (durable before the answer)",
        None,
        None,
    ),
    (
        "post",
        "/v1/collections/{c}/query",
        "Top-K similar experiences",
        Some("Query"),
        Some("QueryResponse"),
    ),
    (
        "post",
        "/v1/collections/{c}/query/batch",
        "Several queries in one snapshot (exact batches scored as one GEMM)",
        None,
        None,
    ),
    (
        "post",
        "/v1/collections/{c}/index",
        "Start an index build job (HNSW generation); poll /v1/jobs/{id}",
        None,
        None,
    ),
    (
        "post",
        "/v1/collections/{c}/train",
        "Start a projector training job; every parameter is range-checked and the job's memory estimated before it starts",
        Some("TrainRequest"),
        None,
    ),
    (
        "post",
        "/v1/collections/{c}/compact",
        "Compact the write-ahead log into a segment",
        None,
        None,
    ),
    (
        "get",
        "/v1/jobs",
        "Background jobs (index builds, training)",
        None,
        None,
    ),
    (
        "get",
        "/v1/jobs/{id}",
        "One job's state, progress and result",
        None,
        None,
    ),
    ("delete", "/v1/jobs/{id}", "Cancel a job", None, None),
    (
        "post",
        "/v1/collections/{c}/verify",
        "MLN verdict on an MLLM's action predicates given the observed predicates",
        Some("Verify"),
        None,
    ),
    (
        "post",
        "/v1/collections/{c}/prompt",
        "The retrieval-augmented conversation for a query situation and K",
        Some("Drive"),
        None,
    ),
    (
        "post",
        "/v1/collections/{c}/drive",
        "Retrieve, ask the MLLM, verify with the MLN (re-prompt), answer with the trace; 502/504 name the failed stage",
        Some("Drive"),
        None,
    ),
];

/// The JSON Schemas, by component name.
pub fn components() -> Vec<(&'static str, &'static str)> {
    vec![
        (
            "CreateCollection",
            include_str!("../../schemas/create_collection.schema.json"),
        ),
        (
            "IngestExperiences",
            include_str!("../../schemas/experiences.schema.json"),
        ),
        ("Query", include_str!("../../schemas/query.schema.json")),
        (
            "QueryResponse",
            include_str!("../../schemas/query_response.schema.json"),
        ),
        ("Error", include_str!("../../schemas/error.schema.json")),
        (
            "TrainRequest",
            include_str!("../../schemas/train.schema.json"),
        ),
        ("Verify", include_str!("../../schemas/verify.schema.json")),
        ("Drive", include_str!("../../schemas/drive.schema.json")),
    ]
}

fn path_params(path: &str) -> Vec<Value> {
    path.split('/')
        .filter_map(|seg| seg.strip_prefix('{').and_then(|s| s.strip_suffix('}')))
        .map(|name| {
            let description = match name {
                "c" => "collection name",
                "id" => "experience or job id",
                _ => name,
            };
            json!({"name": name, "in": "path", "required": true, "schema": {"type": "string"}, "description": description})
        })
        .collect()
}

pub fn document() -> Value {
    let mut schemas = Map::new();
    for (name, text) in components() {
        let mut v: Value = serde_json::from_str(text)
            .unwrap_or_else(|e| json!({"description": format!("unparsable: {e}")}));
        if let Some(o) = v.as_object_mut() {
            o.remove("$schema");
        }
        schemas.insert(name.to_string(), v);
    }
    let mut paths: Map<String, Value> = Map::new();
    for (method, path, summary, req, resp) in OPERATIONS {
        let mut op = json!({
            "summary": summary,
            "parameters": path_params(path),
            "responses": {
                "200": {"description": "success", "content": {"application/json": {"schema": resp.map_or(json!({"type": "object"}), |r| json!({"$ref": format!("#/components/schemas/{r}")}))}}},
                "4XX": {"description": "bad input; the body names the field", "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}},
                "5XX": {"description": "server or upstream failure", "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}}
            }
        });
        if let Some(r) = req {
            let mut content = json!({"application/json": {"schema": {"$ref": format!("#/components/schemas/{r}")}}});
            if *r == "IngestExperiences" {
                content["application/x-ndjson"] = json!({"schema": {"type": "string", "description": "one experience object per line"}});
            }
            op["requestBody"] = json!({"required": true, "content": content});
        }
        paths
            .entry(path.to_string())
            .or_insert_with(|| json!({}))
            .as_object_mut()
            .map(|o| o.insert(method.to_string(), op));
    }
    json!({
        "openapi": "3.1.0",
        "info": {
            "title": "safeauto-db",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Multimodal retrieval database for driving experiences, with MLN safety verification (SafeAuto, ICML 2025)."
        },
        "paths": paths,
        "components": {"schemas": schemas}
    })
}
