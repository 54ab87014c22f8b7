//! Typed rows and their column encoding.

use std::collections::BTreeMap;

use milvus::proto::schema::{
    field_data, scalar_field, vector_field, ArrayArray, BoolArray, DataType, DoubleArray,
    FieldData, FloatArray, IntArray, JsonArray, LongArray, ScalarField, StringArray, VectorField,
};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::MilvusError;
use crate::schema::{
    raw_column, scalar_column, CollectionSpec, ScalarKind, EMBEDDING, HAS_TEXT, ID, LSN,
    MAX_ID_BYTES, MAX_JSON_BYTES, PAYLOAD, PREDICATES, TEXT,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Scalar {
    Str(String),
    Int(i64),
    Float(f64),
    Bool(bool),
}

/// One experience as Milvus stores it. On reads, fields that were not asked for (see [`Fields`])
/// are left empty.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub id: String,
    pub embedding: Vec<f32>,
    /// Indices of the set predicate bits, ascending.
    pub predicates: Vec<u16>,
    /// Values of the spec's scalar columns; a missing one is stored as the type's zero value.
    pub scalars: BTreeMap<String, Scalar>,
    pub payload: Value,
    pub text: Option<String>,
    /// Raw modalities by name; a missing one is stored as an empty array.
    pub raw: BTreeMap<String, Vec<f32>>,
    pub lsn: u64,
}

impl Row {
    pub fn new(id: impl Into<String>, embedding: Vec<f32>) -> Row {
        Row {
            id: id.into(),
            embedding,
            predicates: vec![],
            scalars: BTreeMap::new(),
            payload: Value::Object(Default::default()),
            text: None,
            raw: BTreeMap::new(),
            lsn: 0,
        }
    }

    /// Check a row against the spec, with the limits Milvus would otherwise reject it for.
    pub fn validate(&self, spec: &CollectionSpec) -> Result<(), MilvusError> {
        let bad = |message: String| {
            Err(MilvusError::InvalidRow {
                id: self.id.clone(),
                message,
            })
        };
        if self.id.is_empty() || self.id.len() > MAX_ID_BYTES {
            return bad(format!("id must be 1..={MAX_ID_BYTES} bytes"));
        }
        if self.embedding.len() != spec.dim {
            return bad(format!(
                "embedding has {} values, the collection {}",
                self.embedding.len(),
                spec.dim
            ));
        }
        if self.embedding.iter().any(|x| !x.is_finite()) {
            return bad("embedding has a non-finite value".into());
        }
        if self.predicates.windows(2).any(|w| w[0] >= w[1]) {
            return bad("predicates must be ascending and distinct".into());
        }
        if let Some(&last) = self.predicates.last() {
            if last as usize >= spec.predicates {
                return bad(format!(
                    "predicate bit {last} out of range (the collection has {})",
                    spec.predicates
                ));
            }
        }
        for (name, v) in &self.scalars {
            let Some(s) = spec.scalars.iter().find(|s| s.name == *name) else {
                return bad(format!("unknown scalar field {name:?}"));
            };
            let ok = match (&s.kind, v) {
                (ScalarKind::VarChar { max_len }, Scalar::Str(x)) => {
                    if x.len() > *max_len {
                        return bad(format!("scalar {name} is longer than {max_len} bytes"));
                    }
                    true
                }
                (ScalarKind::Int64, Scalar::Int(_)) | (ScalarKind::Bool, Scalar::Bool(_)) => true,
                (ScalarKind::Double, Scalar::Float(f)) => f.is_finite(),
                _ => false,
            };
            if !ok {
                return bad(format!("scalar {name}: {v:?} does not fit {:?}", s.kind));
            }
        }
        if let Some(t) = &self.text {
            if t.len() > spec.text_max_len {
                return bad(format!("text is longer than {} bytes", spec.text_max_len));
            }
        }
        let payload_len = serde_json::to_vec(&self.payload)
            .map(|v| v.len())
            .unwrap_or(0);
        if payload_len > MAX_JSON_BYTES {
            return bad(format!(
                "payload is {payload_len} bytes, Milvus stores at most {MAX_JSON_BYTES}"
            ));
        }
        for (name, v) in &self.raw {
            let Some(r) = spec.raw.iter().find(|r| r.name == *name) else {
                return bad(format!("unknown raw modality {name:?}"));
            };
            if v.len() != r.dim {
                return bad(format!(
                    "raw {name} has {} values, expected {}",
                    v.len(),
                    r.dim
                ));
            }
            if v.iter().any(|x| !x.is_finite()) {
                return bad(format!("raw {name} has a non-finite value"));
            }
        }
        if self.lsn > i64::MAX as u64 {
            return bad("lsn exceeds i64::MAX".into());
        }
        Ok(())
    }

    /// Approximate encoded size, for splitting batches under the server's message limit.
    pub(crate) fn encoded_size(&self) -> usize {
        let raw: usize = self.raw.values().map(|v| v.len() * 4 + 8).sum();
        let scalars: usize = self
            .scalars
            .values()
            .map(|s| match s {
                Scalar::Str(x) => x.len() + 8,
                _ => 8,
            })
            .sum();
        self.id.len()
            + self.embedding.len() * 4
            + self.predicates.len() * 4
            + self.text.as_ref().map_or(0, String::len)
            + self.payload.to_string().len()
            + raw
            + scalars
            + 64
    }
}

/// Which stored fields a read returns (the id always comes back).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fields {
    pub embedding: bool,
    pub predicates: bool,
    pub scalars: bool,
    pub payload: bool,
    pub text: bool,
    pub raw: bool,
    pub lsn: bool,
}

impl Fields {
    pub const ID_ONLY: Fields = Fields {
        embedding: false,
        predicates: false,
        scalars: false,
        payload: false,
        text: false,
        raw: false,
        lsn: false,
    };
    pub const ALL: Fields = Fields {
        embedding: true,
        predicates: true,
        scalars: true,
        payload: true,
        text: true,
        raw: true,
        lsn: true,
    };
    /// What a query hit shows: predicates and payload.
    pub const HIT: Fields = Fields {
        predicates: true,
        payload: true,
        ..Fields::ID_ONLY
    };

    pub(crate) fn names(&self, spec: &CollectionSpec) -> Vec<String> {
        let mut out = vec![ID.to_string()];
        let mut add = |on: bool, name: &str| {
            if on {
                out.push(name.to_string());
            }
        };
        add(self.embedding, EMBEDDING);
        add(self.predicates, PREDICATES);
        add(self.payload, PAYLOAD);
        add(self.text, TEXT);
        add(self.text, HAS_TEXT);
        add(self.lsn, LSN);
        if self.scalars {
            out.extend(spec.scalars.iter().map(|s| scalar_column(&s.name)));
        }
        if self.raw {
            out.extend(spec.raw.iter().map(|r| raw_column(&r.name)));
        }
        out
    }
}

fn scalar_column_data(name: &str, dt: DataType, data: scalar_field::Data) -> FieldData {
    FieldData {
        r#type: dt as i32,
        field_name: name.to_string(),
        field: Some(field_data::Field::Scalars(ScalarField {
            data: Some(data),
            ..Default::default()
        })),
        ..Default::default()
    }
}

fn array_column(name: &str, element: DataType, cells: Vec<scalar_field::Data>) -> FieldData {
    let data = cells
        .into_iter()
        .map(|d| ScalarField {
            data: Some(d),
            ..Default::default()
        })
        .collect();
    scalar_column_data(
        name,
        DataType::Array,
        scalar_field::Data::ArrayData(ArrayArray {
            data,
            element_type: element as i32,
        }),
    )
}

/// Column-major encoding of validated rows, in the spec's field order.
pub(crate) fn encode<'a>(rows: &'a [Row], spec: &CollectionSpec) -> Vec<FieldData> {
    let mut cols = vec![
        scalar_column_data(
            ID,
            DataType::VarChar,
            scalar_field::Data::StringData(StringArray {
                data: rows.iter().map(|r| r.id.clone()).collect(),
            }),
        ),
        FieldData {
            r#type: DataType::FloatVector as i32,
            field_name: EMBEDDING.to_string(),
            field: Some(field_data::Field::Vectors(VectorField {
                dim: spec.dim as i64,
                data: Some(vector_field::Data::FloatVector(FloatArray {
                    data: rows
                        .iter()
                        .flat_map(|r| r.embedding.iter().copied())
                        .collect(),
                })),
                ..Default::default()
            })),
            ..Default::default()
        },
        array_column(
            PREDICATES,
            DataType::Int16,
            rows.iter()
                .map(|r| {
                    scalar_field::Data::IntData(IntArray {
                        data: r.predicates.iter().map(|&b| i32::from(b)).collect(),
                    })
                })
                .collect(),
        ),
        scalar_column_data(
            PAYLOAD,
            DataType::Json,
            scalar_field::Data::JsonData(JsonArray {
                data: rows
                    .iter()
                    .map(|r| r.payload.to_string().into_bytes())
                    .collect(),
            }),
        ),
        scalar_column_data(
            TEXT,
            DataType::VarChar,
            scalar_field::Data::StringData(StringArray {
                data: rows
                    .iter()
                    .map(|r| r.text.clone().unwrap_or_default())
                    .collect(),
            }),
        ),
        scalar_column_data(
            HAS_TEXT,
            DataType::Bool,
            scalar_field::Data::BoolData(BoolArray {
                data: rows.iter().map(|r| r.text.is_some()).collect(),
            }),
        ),
        scalar_column_data(
            LSN,
            DataType::Int64,
            scalar_field::Data::LongData(LongArray {
                // validate() bounds lsn by i64::MAX.
                data: rows.iter().map(|r| r.lsn as i64).collect(),
            }),
        ),
    ];
    for s in &spec.scalars {
        let col = scalar_column(&s.name);
        let name = s.name.as_str();
        let get = move |r: &'a Row| r.scalars.get(name);
        cols.push(match s.kind {
            ScalarKind::VarChar { .. } => scalar_column_data(
                &col,
                DataType::VarChar,
                scalar_field::Data::StringData(StringArray {
                    data: rows
                        .iter()
                        .map(|r| match get(r) {
                            Some(Scalar::Str(x)) => x.clone(),
                            _ => String::new(),
                        })
                        .collect(),
                }),
            ),
            ScalarKind::Int64 => scalar_column_data(
                &col,
                DataType::Int64,
                scalar_field::Data::LongData(LongArray {
                    data: rows
                        .iter()
                        .map(|r| match get(r) {
                            Some(Scalar::Int(x)) => *x,
                            _ => 0,
                        })
                        .collect(),
                }),
            ),
            ScalarKind::Double => scalar_column_data(
                &col,
                DataType::Double,
                scalar_field::Data::DoubleData(DoubleArray {
                    data: rows
                        .iter()
                        .map(|r| match get(r) {
                            Some(Scalar::Float(x)) => *x,
                            _ => 0.0,
                        })
                        .collect(),
                }),
            ),
            ScalarKind::Bool => scalar_column_data(
                &col,
                DataType::Bool,
                scalar_field::Data::BoolData(BoolArray {
                    data: rows
                        .iter()
                        .map(|r| matches!(get(r), Some(Scalar::Bool(true))))
                        .collect(),
                }),
            ),
        });
    }
    for r in &spec.raw {
        cols.push(array_column(
            &raw_column(&r.name),
            DataType::Float,
            rows.iter()
                .map(|row| {
                    scalar_field::Data::FloatData(FloatArray {
                        data: row.raw.get(&r.name).cloned().unwrap_or_default(),
                    })
                })
                .collect(),
        ));
    }
    cols
}

/// Rebuild rows from result columns. `n` is the number of rows the columns hold.
pub(crate) fn decode(
    cols: &[FieldData],
    n: usize,
    spec: &CollectionSpec,
) -> Result<Vec<Row>, String> {
    // An empty result's columns may come back untyped: there is nothing in them to read.
    if n == 0 {
        return Ok(vec![]);
    }
    let mut rows: Vec<Row> = (0..n).map(|_| Row::new(String::new(), vec![])).collect();
    let mut have_text = vec![true; n];
    for col in cols {
        let name = col.field_name.as_str();
        match (name, col.field.as_ref()) {
            (_, Some(field_data::Field::Vectors(v))) if name == EMBEDDING => {
                let Some(vector_field::Data::FloatVector(fa)) = &v.data else {
                    return Err("embedding is not a float vector".into());
                };
                let dim = usize::try_from(v.dim).map_err(|_| "negative dim")?;
                if dim == 0 || fa.data.len() != dim * n {
                    return Err(format!(
                        "embedding column has {} floats for {n} rows of dim {dim}",
                        fa.data.len()
                    ));
                }
                for (row, chunk) in rows.iter_mut().zip(fa.data.chunks_exact(dim)) {
                    row.embedding = chunk.to_vec();
                }
            }
            (_, Some(field_data::Field::Scalars(s))) => {
                let data = s.data.as_ref().ok_or_else(|| format!("{name}: no data"))?;
                decode_scalar(name, data, n, spec, &mut rows, &mut have_text)?;
            }
            _ => return Err(format!("unexpected column {name:?}")),
        }
    }
    for (row, has) in rows.iter_mut().zip(have_text) {
        if !has {
            row.text = None;
        }
    }
    Ok(rows)
}

fn decode_scalar(
    name: &str,
    data: &scalar_field::Data,
    n: usize,
    spec: &CollectionSpec,
    rows: &mut [Row],
    have_text: &mut [bool],
) -> Result<(), String> {
    use scalar_field::Data as D;
    let len_err = |len: usize| format!("column {name} has {len} values for {n} rows");
    macro_rules! column {
        ($v:expr) => {{
            if $v.len() != n {
                return Err(len_err($v.len()));
            }
            $v
        }};
    }
    match (name, data) {
        (ID, D::StringData(s)) => {
            for (row, v) in rows.iter_mut().zip(column!(&s.data)) {
                row.id = v.clone();
            }
        }
        (PREDICATES, D::ArrayData(a)) => {
            for (row, cell) in rows.iter_mut().zip(column!(&a.data)) {
                row.predicates = match &cell.data {
                    Some(D::IntData(ints)) => ints
                        .data
                        .iter()
                        .map(|&b| u16::try_from(b).map_err(|_| format!("predicate bit {b}")))
                        .collect::<Result<_, _>>()?,
                    None => vec![],
                    Some(_) => return Err("predicates are not integers".into()),
                };
            }
        }
        (PAYLOAD, D::JsonData(j)) => {
            for (row, bytes) in rows.iter_mut().zip(column!(&j.data)) {
                row.payload = serde_json::from_slice(bytes).map_err(|e| format!("payload: {e}"))?;
            }
        }
        (TEXT, D::StringData(s)) => {
            for (row, v) in rows.iter_mut().zip(column!(&s.data)) {
                row.text = Some(v.clone());
            }
        }
        (HAS_TEXT, D::BoolData(b)) => {
            for (has, v) in have_text.iter_mut().zip(column!(&b.data)) {
                *has = *v;
            }
        }
        (LSN, D::LongData(l)) => {
            for (row, v) in rows.iter_mut().zip(column!(&l.data)) {
                row.lsn = u64::try_from(*v).map_err(|_| format!("negative lsn {v}"))?;
            }
        }
        _ => {
            if let Some(s) = spec.scalars.iter().find(|s| scalar_column(&s.name) == name) {
                let values: Vec<Scalar> = match data {
                    D::StringData(v) => column!(&v.data).iter().cloned().map(Scalar::Str).collect(),
                    D::LongData(v) => column!(&v.data).iter().map(|&x| Scalar::Int(x)).collect(),
                    D::DoubleData(v) => {
                        column!(&v.data).iter().map(|&x| Scalar::Float(x)).collect()
                    }
                    D::BoolData(v) => column!(&v.data).iter().map(|&x| Scalar::Bool(x)).collect(),
                    _ => return Err(format!("column {name} has an unexpected type")),
                };
                for (row, v) in rows.iter_mut().zip(values) {
                    row.scalars.insert(s.name.clone(), v);
                }
            } else if let Some(r) = spec.raw.iter().find(|r| raw_column(&r.name) == name) {
                let D::ArrayData(a) = data else {
                    return Err(format!("column {name} is not an array"));
                };
                for (row, cell) in rows.iter_mut().zip(column!(&a.data)) {
                    match &cell.data {
                        Some(D::FloatData(f)) if !f.data.is_empty() => {
                            row.raw.insert(r.name.clone(), f.data.clone());
                        }
                        Some(D::FloatData(_)) | None => {}
                        Some(_) => return Err(format!("column {name} is not a float array")),
                    }
                }
            } else {
                return Err(format!("unexpected column {name:?}"));
            }
        }
    }
    Ok(())
}

/// The number of rows a set of result columns holds (the id column's length).
pub(crate) fn column_rows(cols: &[FieldData]) -> usize {
    cols.iter()
        .find(|c| c.field_name == ID)
        .and_then(|c| match &c.field {
            Some(field_data::Field::Scalars(ScalarField {
                data: Some(scalar_field::Data::StringData(s)),
                ..
            })) => Some(s.data.len()),
            _ => None,
        })
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn spec() -> CollectionSpec {
        CollectionSpec::new(3, 10)
            .scalar("video_id", ScalarKind::VarChar { max_len: 16 })
            .scalar("frame", ScalarKind::Int64)
            .scalar("speed", ScalarKind::Double)
            .scalar("night", ScalarKind::Bool)
            .raw("control", 2)
            .raw("video", 4)
    }

    fn sample() -> Vec<Row> {
        let mut a = Row::new("a", vec![1.0, 0.0, -0.5]);
        a.predicates = vec![0, 9];
        a.scalars = BTreeMap::from([
            ("video_id".into(), Scalar::Str("v".into())),
            ("frame".into(), Scalar::Int(-3)),
            ("speed".into(), Scalar::Float(2.5)),
            ("night".into(), Scalar::Bool(true)),
        ]);
        a.payload = json!({"x": [1, {"y": null}], "s": "é\"\\"});
        a.text = Some(String::new());
        a.raw = BTreeMap::from([
            ("control".into(), vec![0.25, 8.0]),
            ("video".into(), vec![1.0; 4]),
        ]);
        a.lsn = 7;
        let mut b = Row::new("b", vec![0.0, 1.0, 0.0]);
        b.scalars = BTreeMap::from([
            ("video_id".into(), Scalar::Str(String::new())),
            ("frame".into(), Scalar::Int(0)),
            ("speed".into(), Scalar::Float(0.0)),
            ("night".into(), Scalar::Bool(false)),
        ]);
        b.raw = BTreeMap::from([("control".into(), vec![1.0, 2.0])]);
        vec![a, b]
    }

    #[test]
    fn encode_then_decode_is_identity() {
        let spec = spec();
        let rows = sample();
        for r in &rows {
            r.validate(&spec).unwrap();
        }
        let cols = encode(&rows, &spec);
        assert_eq!(column_rows(&cols), 2);
        // Some("") and None stay distinct; a missing raw modality stays missing.
        assert_eq!(decode(&cols, 2, &spec).unwrap(), rows);
    }

    #[test]
    fn decode_rejects_short_columns() {
        let spec = spec();
        let cols = encode(&sample(), &spec);
        assert!(decode(&cols, 3, &spec).is_err());
    }

    #[test]
    fn validation_names_the_row_and_the_problem() {
        let spec = spec();
        let bad = |f: &dyn Fn(&mut Row)| {
            let mut r = sample().remove(0);
            f(&mut r);
            match r.validate(&spec) {
                Err(MilvusError::InvalidRow { id, message }) => {
                    assert_eq!(id, r.id);
                    message
                }
                other => panic!("expected an invalid row, got {other:?}"),
            }
        };
        assert!(bad(&|r| r.embedding.push(0.0)).contains("embedding"));
        assert!(bad(&|r| r.embedding[0] = f32::NAN).contains("non-finite"));
        assert!(bad(&|r| r.predicates = vec![3, 3]).contains("ascending"));
        assert!(bad(&|r| r.predicates = vec![10]).contains("out of range"));
        assert!(bad(&|r| r.id = "x".repeat(513)).contains("id"));
        assert!(bad(&|r| r.id.clear()).contains("id"));
        assert!(bad(&|r| {
            r.scalars
                .insert("video_id".into(), Scalar::Str("x".repeat(17)));
        })
        .contains("longer"));
        assert!(bad(&|r| {
            r.scalars.insert("frame".into(), Scalar::Str("1".into()));
        })
        .contains("does not fit"));
        assert!(bad(&|r| {
            r.scalars.insert("nope".into(), Scalar::Int(1));
        })
        .contains("unknown scalar"));
        assert!(bad(&|r| {
            r.raw.insert("video".into(), vec![0.0; 3]);
        })
        .contains("raw video"));
        assert!(bad(&|r| {
            r.raw.insert("audio".into(), vec![0.0; 3]);
        })
        .contains("unknown raw"));
        assert!(bad(&|r| r.payload = json!("x".repeat(70_000))).contains("payload"));
        assert!(bad(&|r| r.lsn = u64::MAX).contains("lsn"));
    }
}
