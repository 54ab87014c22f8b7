//! The Milvus collection schema for experiences (documented in `milvus/README.md`).

use milvus::proto::common::KeyValuePair;
use milvus::proto::schema::{CollectionSchema, DataType, FieldSchema};
use serde::{Deserialize, Serialize};

use crate::error::MilvusError;

pub const ID: &str = "id";
pub const EMBEDDING: &str = "embedding";
pub const PREDICATES: &str = "predicates";
pub const PAYLOAD: &str = "payload";
pub const TEXT: &str = "text";
pub const HAS_TEXT: &str = "has_text";
pub const LSN: &str = "lsn";
const SCALAR_PREFIX: &str = "s_";
const RAW_PREFIX: &str = "raw_";

/// Longest id, in bytes (the service's limit).
pub const MAX_ID_BYTES: usize = 512;
/// Milvus 2.3 limits: VarChar length, array capacity, vector dim, JSON size, shards, fields.
pub const MAX_VARCHAR: usize = 65_535;
pub const MAX_ARRAY: usize = 4_096;
pub const MAX_DIM: usize = 32_768;
pub const MAX_JSON_BYTES: usize = 65_536;
pub const MAX_SHARDS: u32 = 16;
const MAX_FIELDS: usize = 64;

/// The HNSW index on the embedding (metric: inner product).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct HnswParams {
    pub m: u32,
    pub ef_construction: u32,
}

impl Default for HnswParams {
    fn default() -> Self {
        HnswParams {
            m: 16,
            ef_construction: 200,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum ScalarKind {
    VarChar { max_len: usize },
    Int64,
    Double,
    Bool,
}

/// A filterable scalar column (a copy of a payload field the filters use, e.g. `video_id`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScalarSpec {
    pub name: String,
    pub kind: ScalarKind,
}

/// A raw modality kept next to the embedding so everything can be re-embedded.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RawSpec {
    pub name: String,
    pub dim: usize,
}

/// What one collection stores per experience.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CollectionSpec {
    /// Dimension of the unified embedding.
    pub dim: usize,
    /// Number of predicate bits.
    pub predicates: usize,
    pub scalars: Vec<ScalarSpec>,
    pub raw: Vec<RawSpec>,
    /// Longest text, in bytes.
    pub text_max_len: usize,
    pub shards: u32,
    pub index: HnswParams,
}

impl CollectionSpec {
    pub fn new(dim: usize, predicates: usize) -> CollectionSpec {
        CollectionSpec {
            dim,
            predicates,
            scalars: vec![],
            raw: vec![],
            text_max_len: MAX_VARCHAR,
            shards: 1,
            index: HnswParams::default(),
        }
    }

    pub fn scalar(mut self, name: impl Into<String>, kind: ScalarKind) -> Self {
        self.scalars.push(ScalarSpec {
            name: name.into(),
            kind,
        });
        self
    }

    pub fn raw(mut self, name: impl Into<String>, dim: usize) -> Self {
        self.raw.push(RawSpec {
            name: name.into(),
            dim,
        });
        self
    }

    pub fn shards(mut self, shards: u32) -> Self {
        self.shards = shards;
        self
    }

    pub fn validate(&self) -> Result<(), MilvusError> {
        let err = |m: String| Err(MilvusError::Spec(m));
        if self.dim == 0 || self.dim > MAX_DIM {
            return err(format!("dim must be 1..={MAX_DIM}, got {}", self.dim));
        }
        if self.predicates > MAX_ARRAY {
            return err(format!(
                "at most {MAX_ARRAY} predicates fit a Milvus array, got {}",
                self.predicates
            ));
        }
        if self.shards == 0 || self.shards > MAX_SHARDS {
            return err(format!(
                "shards must be 1..={MAX_SHARDS}, got {}",
                self.shards
            ));
        }
        if self.text_max_len == 0 || self.text_max_len > MAX_VARCHAR {
            return err(format!("text_max_len must be 1..={MAX_VARCHAR}"));
        }
        if self.index.m < 2 || self.index.m > 2048 || self.index.ef_construction == 0 {
            return err(format!("invalid HNSW parameters {:?}", self.index));
        }
        let mut names = std::collections::HashSet::new();
        for s in &self.scalars {
            check_name(&s.name)?;
            if let ScalarKind::VarChar { max_len } = s.kind {
                if max_len == 0 || max_len > MAX_VARCHAR {
                    return err(format!(
                        "scalar {}: max_len must be 1..={MAX_VARCHAR}",
                        s.name
                    ));
                }
            }
            if !names.insert(scalar_column(&s.name)) {
                return err(format!("scalar {:?} declared twice", s.name));
            }
        }
        for r in &self.raw {
            check_name(&r.name)?;
            // Milvus 2.3 allows one vector field per collection: raw modalities are float arrays.
            if r.dim == 0 || r.dim > MAX_ARRAY {
                return err(format!(
                    "raw modality {}: dim must be 1..={MAX_ARRAY} (Milvus array capacity), got {}",
                    r.name, r.dim
                ));
            }
            if !names.insert(raw_column(&r.name)) {
                return err(format!("raw modality {:?} declared twice", r.name));
            }
        }
        let fields = 7 + self.scalars.len() + self.raw.len();
        if fields > MAX_FIELDS {
            return err(format!("{fields} fields exceed Milvus's {MAX_FIELDS}"));
        }
        Ok(())
    }

    /// The Milvus schema. Field order is the order rows are encoded in.
    pub(crate) fn to_proto(&self, name: &str) -> CollectionSchema {
        let mut fields = vec![
            field(
                ID,
                DataType::VarChar,
                &[("max_length", MAX_ID_BYTES.to_string())],
                |f| {
                    f.is_primary_key = true;
                },
            ),
            field(
                EMBEDDING,
                DataType::FloatVector,
                &[("dim", self.dim.to_string())],
                |_| {},
            ),
            array_field(PREDICATES, DataType::Int16, self.predicates.max(1)),
            field(PAYLOAD, DataType::Json, &[], |_| {}),
            field(
                TEXT,
                DataType::VarChar,
                &[("max_length", self.text_max_len.to_string())],
                |_| {},
            ),
            field(HAS_TEXT, DataType::Bool, &[], |_| {}),
            field(LSN, DataType::Int64, &[], |_| {}),
        ];
        for s in &self.scalars {
            let col = scalar_column(&s.name);
            fields.push(match s.kind {
                ScalarKind::VarChar { max_len } => field(
                    &col,
                    DataType::VarChar,
                    &[("max_length", max_len.to_string())],
                    |_| {},
                ),
                ScalarKind::Int64 => field(&col, DataType::Int64, &[], |_| {}),
                ScalarKind::Double => field(&col, DataType::Double, &[], |_| {}),
                ScalarKind::Bool => field(&col, DataType::Bool, &[], |_| {}),
            });
        }
        for r in &self.raw {
            fields.push(array_field(&raw_column(&r.name), DataType::Float, r.dim));
        }
        #[allow(deprecated)]
        CollectionSchema {
            name: name.to_string(),
            description: "safeauto experiences".into(),
            auto_id: false,
            fields,
            enable_dynamic_field: false,
            ..Default::default()
        }
    }

    /// Recover the spec from a server schema (index parameters and shards are filled in by the
    /// caller from the index and collection descriptions).
    pub(crate) fn from_proto(schema: &CollectionSchema) -> Result<CollectionSpec, String> {
        let mut spec = CollectionSpec::new(1, 0);
        let mut seen = Vec::new();
        for f in &schema.fields {
            let dt = DataType::try_from(f.data_type).unwrap_or(DataType::None);
            let param = |key: &str| -> Option<usize> {
                f.type_params
                    .iter()
                    .find(|kv| kv.key == key)
                    .and_then(|kv| kv.value.parse().ok())
            };
            seen.push(f.name.clone());
            match f.name.as_str() {
                ID => {
                    if dt != DataType::VarChar || !f.is_primary_key {
                        return Err("`id` is not a VarChar primary key".into());
                    }
                }
                EMBEDDING => {
                    spec.dim = param("dim").ok_or("embedding without dim")?;
                }
                PREDICATES => {
                    spec.predicates = param("max_capacity").ok_or("predicates without capacity")?;
                }
                TEXT => spec.text_max_len = param("max_length").ok_or("text without max_length")?,
                PAYLOAD | HAS_TEXT | LSN => {}
                n if n.starts_with(SCALAR_PREFIX) => {
                    let kind = match dt {
                        DataType::VarChar => ScalarKind::VarChar {
                            max_len: param("max_length").ok_or("scalar without max_length")?,
                        },
                        DataType::Int64 => ScalarKind::Int64,
                        DataType::Double => ScalarKind::Double,
                        DataType::Bool => ScalarKind::Bool,
                        other => return Err(format!("scalar {n} has type {other:?}")),
                    };
                    spec.scalars.push(ScalarSpec {
                        name: n[SCALAR_PREFIX.len()..].to_string(),
                        kind,
                    });
                }
                n if n.starts_with(RAW_PREFIX) => spec.raw.push(RawSpec {
                    name: n[RAW_PREFIX.len()..].to_string(),
                    dim: param("max_capacity").ok_or("raw field without capacity")?,
                }),
                other => return Err(format!("unexpected field {other:?}")),
            }
        }
        for required in [ID, EMBEDDING, PREDICATES, PAYLOAD, TEXT, HAS_TEXT, LSN] {
            if !seen.iter().any(|s| s == required) {
                return Err(format!("field {required:?} missing"));
            }
        }
        Ok(spec)
    }

    /// How `self` differs from `other` in what rows look like (index parameters aside), or None.
    pub fn schema_difference(&self, other: &CollectionSpec) -> Option<String> {
        let (a, b) = (self.row_shape(), other.row_shape());
        (a != b).then(|| format!("expected {a:?}, found {b:?}"))
    }

    /// What decides the stored row layout. A collection without predicates still has a
    /// one-element array, so 0 and 1 predicates store alike.
    #[allow(clippy::type_complexity)]
    fn row_shape(&self) -> (usize, usize, &[ScalarSpec], &[RawSpec], usize) {
        (
            self.dim,
            self.predicates.max(1),
            &self.scalars,
            &self.raw,
            self.text_max_len,
        )
    }
}

pub(crate) fn scalar_column(name: &str) -> String {
    format!("{SCALAR_PREFIX}{name}")
}

pub(crate) fn raw_column(name: &str) -> String {
    format!("{RAW_PREFIX}{name}")
}

fn check_name(name: &str) -> Result<(), MilvusError> {
    let mut chars = name.chars();
    let ok = matches!(chars.next(), Some(c) if c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
        && name.len() <= 200;
    if ok {
        Ok(())
    } else {
        Err(MilvusError::Spec(format!(
            "field name {name:?} must match [A-Za-z_][A-Za-z0-9_]* (at most 200 bytes)"
        )))
    }
}

fn kv(key: &str, value: impl Into<String>) -> KeyValuePair {
    KeyValuePair {
        key: key.to_string(),
        value: value.into(),
    }
}

fn field(
    name: &str,
    dt: DataType,
    params: &[(&str, String)],
    tweak: impl FnOnce(&mut FieldSchema),
) -> FieldSchema {
    let mut f = FieldSchema {
        name: name.to_string(),
        data_type: dt as i32,
        type_params: params.iter().map(|(k, v)| kv(k, v.clone())).collect(),
        ..Default::default()
    };
    tweak(&mut f);
    f
}

fn array_field(name: &str, element: DataType, capacity: usize) -> FieldSchema {
    field(
        name,
        DataType::Array,
        &[("max_capacity", capacity.to_string())],
        |f| f.element_type = element as i32,
    )
}

pub(crate) fn index_params(p: &HnswParams) -> Vec<KeyValuePair> {
    vec![
        kv("index_type", "HNSW"),
        kv("metric_type", "IP"),
        kv(
            "params",
            serde_json::json!({"M": p.m, "efConstruction": p.ef_construction}).to_string(),
        ),
    ]
}

/// Read HNSW parameters back from an index description.
pub(crate) fn parse_index_params(params: &[KeyValuePair]) -> Option<HnswParams> {
    let get = |k: &str| {
        params
            .iter()
            .find(|kv| kv.key == k)
            .map(|kv| kv.value.as_str())
    };
    // Servers report the parameters either flat or inside a `params` JSON object.
    let nested: Option<serde_json::Value> =
        get("params").and_then(|p| serde_json::from_str(p).ok());
    let num = |k: &str| -> Option<u32> {
        get(k).and_then(|v| v.parse().ok()).or_else(|| {
            let v = nested.as_ref()?.get(k)?;
            v.as_u64()
                .or_else(|| v.as_str().and_then(|s| s.parse().ok()))
                .and_then(|n| u32::try_from(n).ok())
        })
    };
    Some(HnswParams {
        m: num("M")?,
        ef_construction: num("efConstruction")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proto_round_trip_recovers_the_spec() {
        let spec = CollectionSpec::new(256, 20)
            .scalar("video_id", ScalarKind::VarChar { max_len: 128 })
            .scalar("speed", ScalarKind::Double)
            .scalar("frame", ScalarKind::Int64)
            .scalar("night", ScalarKind::Bool)
            .raw("video", 1024)
            .raw("control", 28);
        spec.validate().unwrap();
        let proto = spec.to_proto("fleet");
        assert_eq!(proto.fields.iter().filter(|f| f.is_primary_key).count(), 1);
        let vectors = proto
            .fields
            .iter()
            .filter(|f| f.data_type == DataType::FloatVector as i32)
            .count();
        assert_eq!(vectors, 1, "Milvus 2.3 allows one vector field");
        let mut back = CollectionSpec::from_proto(&proto).unwrap();
        back.shards = spec.shards;
        back.index = spec.index;
        assert_eq!(back, spec);
        assert_eq!(spec.schema_difference(&back), None);
        assert!(spec
            .schema_difference(&CollectionSpec::new(255, 20))
            .is_some());
    }

    #[test]
    fn limits_are_checked_before_the_server_sees_them() {
        let ok = CollectionSpec::new(8, 4);
        ok.validate().unwrap();
        let bad = [
            CollectionSpec::new(0, 4),
            CollectionSpec::new(MAX_DIM + 1, 4),
            CollectionSpec::new(8, MAX_ARRAY + 1),
            ok.clone().shards(0),
            ok.clone().shards(MAX_SHARDS + 1),
            ok.clone().raw("video", MAX_ARRAY + 1),
            ok.clone().raw("bad-name", 4),
            ok.clone().raw("x", 4).raw("x", 4),
            ok.clone().scalar("1st", ScalarKind::Int64),
            ok.clone().scalar("s", ScalarKind::VarChar { max_len: 0 }),
        ];
        for s in bad {
            assert!(matches!(s.validate(), Err(MilvusError::Spec(_))), "{s:?}");
        }
        let mut too_many = ok.clone();
        for i in 0..60 {
            too_many = too_many.scalar(format!("f{i}"), ScalarKind::Int64);
        }
        assert!(too_many.validate().is_err());
    }

    #[test]
    fn index_parameters_parse_flat_or_nested() {
        let p = HnswParams {
            m: 8,
            ef_construction: 64,
        };
        assert_eq!(parse_index_params(&index_params(&p)), Some(p));
        let flat = vec![
            kv("M", "12"),
            kv("efConstruction", "90"),
            kv("index_type", "HNSW"),
        ];
        assert_eq!(
            parse_index_params(&flat),
            Some(HnswParams {
                m: 12,
                ef_construction: 90
            })
        );
        assert_eq!(parse_index_params(&[kv("index_type", "FLAT")]), None);
    }
}
