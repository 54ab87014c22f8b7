//! The documented schemas the typed API's bodies and answers refer to: those served from the
//! JSON Schema files of `schemas/` (so the files that `tests/schemas.rs` validates examples
//! against are the documented ones) and the documentation of answer types that live in lower
//! crates. Here rather than in `http::openapi` so the API layer's types can name them without
//! depending on the HTTP layer.

use std::borrow::Cow;

use serde_json::{Map, Value};
use utoipa::openapi::extensions::Extensions;
use utoipa::openapi::schema::{ObjectBuilder, Schema, SchemaType};
use utoipa::openapi::RefOr;
use utoipa::{PartialSchema, ToSchema};

/// A JSON Schema object as text of a schema file holds it.
pub type SchemaMap = Map<String, Value>;

/// A JSON Schema document, served verbatim as an OpenAPI schema (OpenAPI 3.1 schemas are JSON
/// Schema 2020-12): utoipa's typed schema would drop the keywords it does not model.
fn verbatim(v: Map<String, Value>) -> RefOr<Schema> {
    let mut ext = Extensions::default();
    ext.extend(v);
    RefOr::T(Schema::Object(
        ObjectBuilder::new()
            .schema_type(SchemaType::AnyValue)
            .extensions(Some(ext))
            .build(),
    ))
}

/// The component name a `$defs` entry of a schema file is served under.
fn def_name(def: &str) -> &'static str {
    match def {
        "schema" => "CollectionSchema",
        "experience" => "Experience",
        "filter" => "Filter",
        "condition" => "FilterCondition",
        "match_value" => "MatchValue",
        _ => "UnnamedDefinition",
    }
}

fn rewrite_refs(v: &mut Value) {
    match v {
        Value::Object(o) => {
            if let Some(Value::String(r)) = o.get_mut("$ref") {
                if let Some(def) = r.strip_prefix("#/$defs/") {
                    *r = format!("#/components/schemas/{}", def_name(def));
                }
            }
            o.values_mut().for_each(rewrite_refs);
        }
        Value::Array(a) => a.iter_mut().for_each(rewrite_refs),
        _ => {}
    }
}

/// A schema file as a component and its `$defs` as components of their own: `$ref`s point into
/// the document, and `$id`/`$schema` go (an `$id` would make `#` mean the file, not the document).
pub fn from_file(text: &str) -> (SchemaMap, Vec<(String, SchemaMap)>) {
    let mut v: Value = serde_json::from_str(text)
        .unwrap_or_else(|e| serde_json::json!({"description": format!("unparsable: {e}")}));
    rewrite_refs(&mut v);
    let mut o = match v {
        Value::Object(o) => o,
        _ => Map::new(),
    };
    o.remove("$schema");
    o.remove("$id");
    let defs = match o.remove("$defs") {
        Some(Value::Object(d)) => d
            .into_iter()
            .filter_map(|(k, v)| match v {
                Value::Object(s) => Some((def_name(&k).to_string(), s)),
                _ => None,
            })
            .collect(),
        _ => Vec::new(),
    };
    (o, defs)
}

/// A component whose JSON Schema is a file of `schemas/`.
macro_rules! file_schema {
    ($(#[$doc:meta])* $ty:ident, $file:literal) => {
        $(#[$doc])*
        pub struct $ty;

        impl $ty {
            pub const FILE: &'static str = $file;
            pub const TEXT: &'static str = include_str!(concat!("../../schemas/", $file));
        }

        impl PartialSchema for $ty {
            fn schema() -> RefOr<Schema> {
                verbatim(from_file(Self::TEXT).0)
            }
        }

        impl ToSchema for $ty {
            fn name() -> Cow<'static, str> {
                Cow::Borrowed(stringify!($ty))
            }

            fn schemas(out: &mut Vec<(String, RefOr<Schema>)>) {
                out.extend(
                    from_file(Self::TEXT)
                        .1
                        .into_iter()
                        .map(|(name, s)| (name, verbatim(s))),
                );
            }
        }
    };
}

file_schema!(
    /// `POST /v1/collections`.
    CreateCollection,
    "create_collection.schema.json"
);
file_schema!(
    /// `POST .../experiences` as JSON; its field names come from the collection's schema.
    IngestExperiences,
    "experiences.schema.json"
);
file_schema!(
    /// `POST .../query`; its modality fields come from the collection's schema.
    Query,
    "query.schema.json"
);
file_schema!(
    /// `POST .../train`.
    TrainRequest,
    "train.schema.json"
);
file_schema!(
    /// `POST .../verify`.
    Verify,
    "verify.schema.json"
);
file_schema!(
    /// `POST .../prompt` and `.../drive`.
    Drive,
    "drive.schema.json"
);
file_schema!(
    /// Every 4xx and 5xx answer: `{"error": {"code", "message", "field", "index"}}`.
    Error,
    "error.schema.json"
);

/// A filter, as the `filter` of a query, scroll, count or delete: the `filter` definition of
/// `query.schema.json` (registered with the [`Query`] component's definitions).
pub struct Filter;

impl PartialSchema for Filter {
    fn schema() -> RefOr<Schema> {
        let defs = from_file(Query::TEXT).1;
        let filter = defs.into_iter().find(|(name, _)| name == "Filter");
        verbatim(filter.map(|(_, s)| s).unwrap_or_default())
    }
}

impl ToSchema for Filter {
    fn name() -> Cow<'static, str> {
        Cow::Borrowed("Filter")
    }

    fn schemas(out: &mut Vec<(String, RefOr<Schema>)>) {
        Query::schemas(out);
    }
}

/// Every component served from a schema file, with its file name (for the test that they agree).
pub fn file_components() -> Vec<(&'static str, &'static str, &'static str)> {
    macro_rules! entry {
        ($t:ident) => {
            (stringify!($t), $t::FILE, $t::TEXT)
        };
    }
    vec![
        entry!(CreateCollection),
        entry!(IngestExperiences),
        entry!(Query),
        entry!(TrainRequest),
        entry!(Verify),
        entry!(Drive),
        entry!(Error),
    ]
}

/// A snapshot (the storage layer's `SnapshotInfo`).
#[derive(ToSchema)]
#[schema(as = SnapshotInfo)]
#[allow(dead_code)]
pub struct SnapshotInfoDoc {
    /// The name to download or delete it by.
    pub name: String,
    /// Bytes of the tar.
    pub size: u64,
    /// The log sequence number it was cut at: it holds every write acknowledged before.
    pub lsn: u64,
    pub created_unix: u64,
    /// The collection it was taken of.
    pub collection: String,
}

/// How a query's general filter was evaluated (the search layer's `FilterReport`).
#[derive(ToSchema)]
#[schema(as = FilterReport)]
#[allow(dead_code)]
pub struct FilterReportDoc {
    /// Fields the filter compares that no payload index answered: their conditions read each
    /// candidate row's payload.
    pub unindexed_fields: Vec<String>,
}

/// A payload index (the collection layer's `PayloadIndexInfo`).
#[derive(ToSchema)]
#[schema(as = PayloadIndexInfo)]
#[allow(dead_code)]
pub struct PayloadIndexInfoDoc {
    pub field: String,
    /// `keyword`, `integer` or `float`.
    #[schema(pattern = "^(keyword|integer|float)$")]
    pub r#type: String,
    /// (value, row) entries built over the current index generation; null without one.
    pub generation_entries: Option<u64>,
}
