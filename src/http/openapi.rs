//! The OpenAPI 3.1 document, generated from the handlers so it cannot drift from the router.
//!
//! Every route is registered with `utoipa_axum`'s `routes!`, which adds the handler to the router
//! and its `#[utoipa::path]` (method, path, `operationId`, parameters, request body, every status
//! it answers) to the document in one step. To add a route:
//!
//! 1. annotate the handler, e.g.
//!    ```text
//!    #[utoipa::path(post, path = "/v1/collections/{c}/count", operation_id = "count",
//!        tag = "experiences", params(CollectionPath),
//!        request_body(content = CountBody, content_type = "application/json"),
//!        responses((status = 200, body = Counted), (status = 400, body = Error), ...))]
//!    ```
//!    listing each status it can answer (the error envelope is [`Error`]);
//! 2. derive `utoipa::ToSchema` on its request and answer structs, next to their serde derives;
//! 3. register it in its module's `routes()` with `.routes(routes!(handler))` (the handlers of
//!    one path in one `routes!`), never with axum's `.route(...)`.
//!
//! `tests/openapi.rs` fails on a `.route(` under `src/http`, and on a documented operation the
//! router answers with 405 or `route_not_found`.
//!
//! Request bodies whose field names come from the collection's schema (ingest, query) and those
//! that have a JSON Schema in `schemas/` are served from those files (`api::doc_schemas`), so the
//! files that `tests/schemas.rs` validates examples against are the documented ones.

use std::sync::OnceLock;

use serde_json::Value;
use utoipa::openapi::security::{ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::openapi::RefOr;
use utoipa::{IntoParams, Modify, OpenApi, ToSchema};

pub use crate::api::doc_schemas::{
    file_components, from_file, CreateCollection, Drive, Error, Filter, FilterReportDoc,
    IngestExperiences, PayloadIndexInfoDoc, Query, SnapshotInfoDoc, TrainRequest, Verify,
};

/// The document's frame: info, security schemes, tags. The paths come from the routes.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "safeauto-db",
        description = "Multimodal retrieval database for driving experiences, with MLN safety verification (SafeAuto, ICML 2025). Every error is the JSON envelope `Error`. Each operation also lists the statuses any route may answer: 401/403 (API keys), 414 and 431 (a request line or headers too large, answered before routing), 421 (Host not allowed, see --allowed-hosts) and 503 `overloaded` (past --max-connections)."
    ),
    modifiers(&Security),
    security((), ("api_key" = []), ("bearer" = [])),
    components(schemas(Error)),
    tags(
        (name = "operations", description = "Probes, metrics and this document"),
        (name = "collections", description = "Create, list, describe, compact and drop collections; aliases; payload indexes"),
        (name = "experiences", description = "Ingest, read, delete and export experiences"),
        (name = "search", description = "Similarity queries"),
        (name = "jobs", description = "Index builds, training and the job registry"),
        (name = "pipeline", description = "MLN verification, prompts and drives"),
        (name = "snapshots", description = "Backups of a collection as one tar, and their restore"),
    )
)]
pub struct ApiDoc;

/// API keys are optional: a server started without one accepts every request.
struct Security;

impl Modify for Security {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        let components = doc.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "api_key",
            SecurityScheme::ApiKey(ApiKey::Header(ApiKeyValue::with_description(
                "api-key",
                "The server's API key, when it is started with one",
            ))),
        );
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some("The same key as `Authorization: Bearer <key>`"))
                    .build(),
            ),
        );
    }
}

/// The served document (built once).
pub fn document() -> &'static Value {
    static DOC: OnceLock<Value> = OnceLock::new();
    DOC.get_or_init(|| {
        let mut doc = super::api(None).into_openapi();
        add_common_responses(&mut doc);
        serde_json::to_value(doc).unwrap_or_else(|e| serde_json::json!({"error": e.to_string()}))
    })
}

/// Statuses every operation may answer besides its own, listed on each so that a generated
/// client knows them: the key check (not on the probes), the Host check, the connection cap,
/// and the HTTP layer's refusals that come before routing (without a body).
fn add_common_responses(doc: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::{ContentBuilder, Ref, Response, ResponseBuilder};
    let error = |d: &str| -> Response {
        ResponseBuilder::new()
            .description(d)
            .content(
                "application/json",
                ContentBuilder::new()
                    .schema(Some(Ref::from_schema_name("Error")))
                    .build(),
            )
            .build()
    };
    let bare = |d: &str| -> Response { ResponseBuilder::new().description(d).build() };
    for (path, item) in doc.paths.paths.iter_mut() {
        let probe = matches!(path.as_str(), "/healthz" | "/livez" | "/readyz");
        // The upload's `{c}` names the collection a restore creates, not one that must exist.
        let collection =
            path.starts_with("/v1/collections/{c}") && !path.ends_with("/snapshots/upload");
        let ops = [
            &mut item.get,
            &mut item.put,
            &mut item.post,
            &mut item.delete,
            &mut item.patch,
        ];
        for op in ops.into_iter().flatten() {
            let r = &mut op.responses.responses;
            let mut add = |code: &str, resp: Response| {
                r.entry(code.to_string()).or_insert(RefOr::T(resp));
            };
            // What every collection route and every route with a body may answer; a route
            // that says more about one of these documents it itself.
            if collection {
                add("404", error("No such collection"));
                add(
                    "503",
                    error("The collection did not open (`collection_unavailable`), or past --max-connections (`overloaded`)"),
                );
            }
            if op.request_body.is_some() {
                add(
                    "413",
                    error("The body is larger than the route takes (--max-body-mb)"),
                );
                add(
                    "415",
                    error(
                        "Not a content type the route takes (application/json unless it says more)",
                    ),
                );
            }
            if !probe {
                add(
                    "401",
                    error("No key, or not this server's key (a server started with --api-key)"),
                );
                add("403", error("The read-only key, on a route that writes"));
            }
            add("414", bare("The request target is longer than the server reads (answered before routing, without a body)"));
            add(
                "421",
                error("The Host header is not one that --allowed-hosts names"),
            );
            add("431", bare("The request headers are larger than the server reads (answered before routing, without a body)"));
            add("503", error("Past --max-connections (`overloaded`)"));
        }
    }
}

/// `{c}`: a collection.
#[derive(IntoParams)]
#[into_params(parameter_in = Path)]
#[allow(dead_code)] // only its documentation is used; the handlers read the path themselves
pub struct CollectionPath {
    /// The collection's name.
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    pub c: String,
}

/// `{c}/experiences/{id}`: one experience.
#[derive(IntoParams)]
#[into_params(parameter_in = Path)]
#[allow(dead_code)]
pub struct ExperiencePath {
    /// The collection's name.
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    pub c: String,
    /// The experience id.
    #[param(min_length = 1, max_length = 512)]
    pub id: String,
}

/// `/v1/aliases/{a}`: an alias.
#[derive(IntoParams)]
#[into_params(parameter_in = Path)]
#[allow(dead_code)]
pub struct AliasPath {
    /// The alias (the collection name rules).
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    pub a: String,
}

/// `{c}/snapshots/{name}`: one snapshot of a collection.
#[derive(IntoParams)]
#[into_params(parameter_in = Path)]
#[allow(dead_code)]
pub struct SnapshotPath {
    /// The collection's name.
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    pub c: String,
    /// The snapshot's name, as creating or listing it answered (`<collection>-<unix ms>`).
    #[param(pattern = r"^[A-Za-z0-9_-]+-[0-9]+$", max_length = 64)]
    pub name: String,
}

/// `{c}/payload-index/{field}`: one payload index.
#[derive(IntoParams)]
#[into_params(parameter_in = Path)]
#[allow(dead_code)]
pub struct PayloadIndexPath {
    /// The collection's name.
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    pub c: String,
    /// The payload field, dotted for nested fields.
    #[param(min_length = 1, max_length = 264)]
    pub field: String,
}

/// `/v1/jobs/{id}`: a job.
#[derive(IntoParams)]
#[into_params(parameter_in = Path)]
#[allow(dead_code)]
pub struct JobPath {
    /// The job id, as `POST .../index` or `.../train` answered it.
    pub id: u64,
}

/// `{c}/train/{job}`: a job of a collection.
#[derive(IntoParams)]
#[into_params(parameter_in = Path)]
#[allow(dead_code)]
pub struct CollectionJobPath {
    /// The collection's name.
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    pub c: String,
    /// The job id.
    pub job: u64,
}

/// A job as `/v1/jobs/{id}` and the job-starting routes answer it (the collection layer's
/// `JobStatus`; `tests/openapi.rs` checks real answers against this).
#[derive(ToSchema)]
#[schema(as = JobStatus)]
#[allow(dead_code)]
pub struct JobStatusDoc {
    pub id: u64,
    /// `index`, `train` or `train_policy`.
    #[schema(pattern = "^(index|train|train_policy)$")]
    pub kind: String,
    pub collection: String,
    /// `running`, `succeeded`, `failed` or `cancelled`.
    #[schema(pattern = "^(running|succeeded|failed|cancelled)$")]
    pub state: String,
    /// 0..=1 where the job can tell.
    pub progress: f64,
    pub message: String,
    /// What a finished job produced (the build summary, the training report).
    #[schema(value_type = Option<Object>)]
    pub result: Option<Value>,
    pub error: Option<String>,
    pub started_unix: u64,
    pub finished_unix: Option<u64>,
}

/// A collection's state (the collection layer's `CollectionStatus`).
#[derive(ToSchema)]
#[schema(as = CollectionStatus)]
#[allow(dead_code)]
pub struct CollectionStatusDoc {
    pub name: String,
    /// `open`, `corrupt` or `unavailable`.
    #[schema(pattern = "^(open|corrupt|unavailable)$")]
    pub state: String,
    /// Why it is not open (the error and its causes).
    #[schema(required = false)]
    pub error: Option<String>,
    /// The file at fault, relative to the data directory.
    #[schema(required = false)]
    pub file: Option<String>,
}

/// `GET /v1/collections/{c}` (the collection layer's `CollectionInfo`): its schema, counts,
/// embedder, index generation, models and backend. Only the fields every backend reports are
/// listed; the counts ride alongside.
#[derive(ToSchema)]
#[schema(as = CollectionInfo)]
#[allow(dead_code)]
pub struct CollectionInfoDoc {
    pub name: String,
    #[schema(value_type = Object)]
    pub schema: Value,
    pub embedder: String,
    /// The current index generation, if one was built.
    #[schema(value_type = Option<Object>)]
    pub index: Option<Value>,
    /// Live rows not in the index generation.
    pub unindexed: u64,
    /// Trained projector models.
    pub models: Vec<String>,
    /// `{"kind": "embedded"}` or `{"kind": "milvus", ...}`.
    #[schema(value_type = Object)]
    pub backend: Value,
}

/// `POST .../query/batch`: several queries answered in one snapshot.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct QueryBatch {
    /// At most 10,000 queries, asking for at most 50,000 hits in all (the sum of their `k`).
    #[schema(max_items = 10000)]
    pub queries: Vec<Query>,
}

/// `POST .../train-policy` (the drive layer's `PolicyTrainRequest`; its ranges are checked
/// against the enforced ones in the tests below).
#[derive(ToSchema, serde::Deserialize)]
#[serde(deny_unknown_fields)]
#[schema(as = TrainPolicyRequest)]
#[allow(dead_code)]
pub struct TrainPolicyRequest {
    /// Retrieved experiences the policy reads.
    #[schema(minimum = 1, maximum = 16)]
    pub k: Option<u64>,
    #[schema(minimum = 1, maximum = 10000)]
    pub epochs: Option<u64>,
    /// Networks per head, averaged.
    #[schema(minimum = 1, maximum = 16)]
    pub ensemble: Option<u64>,
    #[schema(minimum = 1, maximum = 4096)]
    pub hidden: Option<u64>,
    pub seed: Option<u64>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use safeauto_drive::drive::MAX_K;
    use safeauto_drive::policy_job::limits;
    use utoipa::PartialSchema;

    /// The documented ranges of `train-policy` are the enforced ones.
    #[test]
    fn train_policy_ranges_are_the_enforced_ones() {
        let s = serde_json::to_value(TrainPolicyRequest::schema()).unwrap();
        let range = |f: &str| {
            let p = &s["properties"][f];
            (
                p["minimum"].as_u64().unwrap() as usize,
                p["maximum"].as_u64().unwrap() as usize,
            )
        };
        assert_eq!(range("k"), (1, MAX_K));
        assert_eq!(range("epochs"), limits::EPOCHS);
        assert_eq!(range("ensemble"), limits::ENSEMBLE);
        assert_eq!(range("hidden"), limits::HIDDEN);
        assert_eq!(s["additionalProperties"], false);
    }

    #[test]
    fn schema_files_lose_their_defs_and_ids() {
        let (s, defs) = from_file(CreateCollection::TEXT);
        assert!(s.get("$id").is_none() && s.get("$defs").is_none());
        assert_eq!(
            s["properties"]["schema"]["oneOf"][1]["$ref"],
            "#/components/schemas/CollectionSchema"
        );
        assert_eq!(defs.len(), 1);
        assert_eq!(defs[0].0, "CollectionSchema");
    }
}
