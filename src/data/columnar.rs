//! Experiences as Arrow record batches: the one conversion that Arrow ingest over HTTP, the
//! Parquet and npy importers and the Arrow/Parquet export all use.
//!
//! Columns (by name; order does not matter on the way in):
//! - `id`: utf8;
//! - one column per schema modality: `FixedSizeList<float32>` (also `List`/`LargeList`, and
//!   float64 values, converted); a null row is an absent modality;
//! - `predicates`: `list<utf8>`, and/or one boolean column per schema predicate name;
//! - `text`: utf8; `text_embedding`: a float list;
//! - `payload`: a utf8 column of JSON objects; every other column becomes a payload field;
//! - `embedding`: the unified embedding an export adds on request. It is derived from the rest,
//!   so ingest ignores it (an export imports back unchanged).
//!
//! Decoding yields the same [`ExperienceDraft`]s the JSON path deserialises, so validation and
//! its errors (`experiences[i].column`) are the JSON path's; row numbers count across batches.

use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int16Type, Int32Type, Int64Type, Int8Type, UInt16Type, UInt32Type,
    UInt64Type, UInt8Type,
};
use arrow_array::{
    Array, ArrayRef, FixedSizeListArray, Float32Array, GenericListArray, RecordBatch, StringArray,
};
use arrow_buffer::{NullBuffer, OffsetBuffer};
use arrow_schema::{ArrowError, DataType, Field, Schema as ArrowSchema, SchemaRef};
use serde_json::{Map, Number, Value};

use safeauto_collection::embedder::{row_vectors, EmbedError, EmbedInput, Embedder};
use safeauto_collection::{Backend, CollectionError};
use safeauto_storage::experience::{payload_text_error, predicate_names, ExperienceDraft};
use safeauto_storage::{FieldError, RowRef, Schema};

/// The column an export adds with the unified embedding (ignored on ingest).
pub const EMBEDDING: &str = "embedding";

/// Columns with a meaning of their own; any other column is a payload field.
const KNOWN: &[&str] = &[
    "id",
    "predicates",
    "text",
    "text_embedding",
    "payload",
    EMBEDDING,
];

fn at(row: usize, col: &str) -> String {
    format!("experiences[{row}].{col}")
}

fn wrong_type(row: usize, col: &str, got: &DataType, want: &str) -> FieldError {
    FieldError::new(
        "invalid_type",
        at(row, col),
        format!("column {col:?} has Arrow type {got}; expected {want}"),
    )
}

const FLOAT_LIST: &str = "FixedSizeList<float32> (or a list of float32/float64)";

/// A utf8 column of any of Arrow's three string layouts.
enum Strs<'a> {
    Small(&'a arrow_array::StringArray),
    Large(&'a arrow_array::LargeStringArray),
    View(&'a arrow_array::StringViewArray),
}

impl<'a> Strs<'a> {
    fn new(a: &'a dyn Array) -> Option<Strs<'a>> {
        match a.data_type() {
            DataType::Utf8 => Some(Strs::Small(a.as_string::<i32>())),
            DataType::LargeUtf8 => Some(Strs::Large(a.as_string::<i64>())),
            DataType::Utf8View => Some(Strs::View(a.as_string_view())),
            _ => None,
        }
    }

    fn get(&self, i: usize) -> Option<&'a str> {
        match self {
            Strs::Small(a) => (!a.is_null(i)).then(|| a.value(i)),
            Strs::Large(a) => (!a.is_null(i)).then(|| a.value(i)),
            Strs::View(a) => (!a.is_null(i)).then(|| a.value(i)),
        }
    }
}

enum Floats<'a> {
    F32(&'a [f32]),
    F64(&'a [f64]),
}

/// A column of float vectors: where each row's values start and end in the child array.
struct FloatColumn<'a> {
    name: &'a str,
    col: &'a dyn Array,
    child: &'a dyn Array,
    values: Floats<'a>,
    bounds: Bounds<'a>,
}

enum Bounds<'a> {
    Fixed(&'a FixedSizeListArray, usize),
    Small(&'a [i32]),
    Large(&'a [i64]),
}

impl<'a> FloatColumn<'a> {
    fn new(name: &'a str, col: &'a dyn Array, first_row: usize) -> Result<Self, FieldError> {
        let err = || wrong_type(first_row, name, col.data_type(), FLOAT_LIST);
        let (child, bounds): (&dyn Array, Bounds) = match col.data_type() {
            DataType::FixedSizeList(_, n) => {
                let a = col.as_fixed_size_list();
                (a.values().as_ref(), Bounds::Fixed(a, *n as usize))
            }
            DataType::List(_) => {
                let a = col.as_list::<i32>();
                (a.values().as_ref(), Bounds::Small(a.value_offsets()))
            }
            DataType::LargeList(_) => {
                let a = col.as_list::<i64>();
                (a.values().as_ref(), Bounds::Large(a.value_offsets()))
            }
            _ => return Err(err()),
        };
        let values = match child.data_type() {
            DataType::Float32 => Floats::F32(child.as_primitive::<Float32Type>().values()),
            DataType::Float64 => Floats::F64(child.as_primitive::<Float64Type>().values()),
            _ => return Err(err()),
        };
        Ok(FloatColumn {
            name,
            col,
            child,
            values,
            bounds,
        })
    }

    /// Row `i` (local to the batch; `row` is its number in the stream); `None` where null.
    fn get(&self, i: usize, row: usize) -> Result<Option<Vec<f32>>, FieldError> {
        if self.col.is_null(i) {
            return Ok(None);
        }
        let (s, e) = match &self.bounds {
            Bounds::Fixed(a, n) => {
                let s = a.value_offset_at(i);
                (s, s + n)
            }
            Bounds::Small(o) => (o[i] as usize, o[i + 1] as usize),
            Bounds::Large(o) => (o[i] as usize, o[i + 1] as usize),
        };
        if self.child.null_count() > 0 {
            if let Some(j) = (s..e).find(|&j| self.child.is_null(j)) {
                return Err(FieldError::new(
                    "invalid_type",
                    format!("{}[{}]", at(row, self.name), j - s),
                    "null inside a vector: expected a number",
                ));
            }
        }
        Ok(Some(match self.values {
            Floats::F32(v) => v[s..e].to_vec(),
            // Out of f32's range becomes infinite and is then refused as non-finite, as in JSON.
            Floats::F64(v) => v[s..e].iter().map(|&x| x as f32).collect(),
        }))
    }
}

/// A `list<utf8>` column.
fn string_list_at(col: &dyn Array, i: usize) -> Option<ArrayRef> {
    if col.is_null(i) {
        return None;
    }
    match col.data_type() {
        DataType::List(_) => Some(col.as_list::<i32>().value(i)),
        DataType::LargeList(_) => Some(col.as_list::<i64>().value(i)),
        _ => None,
    }
}

fn finite(x: f64, row: usize, col: &str) -> Result<Value, FieldError> {
    Number::from_f64(x).map(Value::Number).ok_or_else(|| {
        FieldError::new(
            "non_finite",
            at(row, col),
            "payload numbers must be finite (JSON has no NaN or infinity)",
        )
    })
}

/// One cell of a payload column as JSON.
fn json_at(a: &dyn Array, i: usize, row: usize, col: &str) -> Result<Value, FieldError> {
    if a.is_null(i) {
        return Ok(Value::Null);
    }
    let list = |v: ArrayRef| -> Result<Value, FieldError> {
        (0..v.len())
            .map(|j| json_at(v.as_ref(), j, row, col))
            .collect::<Result<Vec<_>, _>>()
            .map(Value::Array)
    };
    Ok(match a.data_type() {
        DataType::Null => Value::Null,
        DataType::Boolean => a.as_boolean().value(i).into(),
        DataType::Int8 => a.as_primitive::<Int8Type>().value(i).into(),
        DataType::Int16 => a.as_primitive::<Int16Type>().value(i).into(),
        DataType::Int32 => a.as_primitive::<Int32Type>().value(i).into(),
        DataType::Int64 => a.as_primitive::<Int64Type>().value(i).into(),
        DataType::UInt8 => a.as_primitive::<UInt8Type>().value(i).into(),
        DataType::UInt16 => a.as_primitive::<UInt16Type>().value(i).into(),
        DataType::UInt32 => a.as_primitive::<UInt32Type>().value(i).into(),
        DataType::UInt64 => a.as_primitive::<UInt64Type>().value(i).into(),
        DataType::Float32 => finite(a.as_primitive::<Float32Type>().value(i) as f64, row, col)?,
        DataType::Float64 => finite(a.as_primitive::<Float64Type>().value(i), row, col)?,
        DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View => Strs::new(a)
            .and_then(|s| s.get(i))
            .map_or(Value::Null, Value::from),
        DataType::List(_) => list(a.as_list::<i32>().value(i))?,
        DataType::LargeList(_) => list(a.as_list::<i64>().value(i))?,
        DataType::FixedSizeList(_, _) => list(a.as_fixed_size_list().value(i))?,
        DataType::Struct(fields) => {
            let s = a.as_struct();
            let mut m = Map::new();
            for (f, c) in fields.iter().zip(s.columns()) {
                m.insert(f.name().clone(), json_at(c.as_ref(), i, row, col)?);
            }
            Value::Object(m)
        }
        other => {
            return Err(wrong_type(
                row,
                col,
                other,
                "a payload column of booleans, integers, floats, strings, lists or structs",
            ))
        }
    })
}

fn string_column<'a>(
    batch: &'a RecordBatch,
    name: &str,
    first_row: usize,
) -> Result<Option<Strs<'a>>, FieldError> {
    batch
        .column_by_name(name)
        .map(|c| {
            Strs::new(c.as_ref()).ok_or_else(|| wrong_type(first_row, name, c.data_type(), "utf8"))
        })
        .transpose()
}

/// Decode one record batch into drafts; `first_row` is the stream row number of its row 0.
pub fn drafts(
    batch: &RecordBatch,
    schema: &Schema,
    first_row: usize,
) -> Result<Vec<ExperienceDraft>, FieldError> {
    let fields = batch.schema();
    let col = |name: &str| batch.column_by_name(name).map(|c| c.as_ref());
    let ids = string_column(batch, "id", first_row)?;
    let texts = string_column(batch, "text", first_row)?;
    let payloads = string_column(batch, "payload", first_row)?;
    let modalities: Vec<(&str, FloatColumn)> = schema
        .modalities
        .keys()
        .filter_map(|m| col(m).map(|c| (m.as_str(), c)))
        .map(|(m, c)| Ok((m, FloatColumn::new(m, c, first_row)?)))
        .collect::<Result<_, FieldError>>()?;
    let text_emb = col("text_embedding")
        .map(|c| FloatColumn::new("text_embedding", c, first_row))
        .transpose()?;
    let pred_list = match col("predicates") {
        Some(c) => match c.data_type() {
            DataType::List(f) | DataType::LargeList(f)
                if matches!(
                    f.data_type(),
                    DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View
                ) =>
            {
                Some(c)
            }
            t => return Err(wrong_type(first_row, "predicates", t, "list<utf8>")),
        },
        None => None,
    };
    // Boolean columns named after predicates; other extra columns are payload fields.
    let mut pred_bools = Vec::new();
    let mut extra = Vec::new();
    for (f, c) in fields.fields().iter().zip(batch.columns()) {
        let name = f.name().as_str();
        if KNOWN.contains(&name) || schema.modalities.contains_key(name) {
            continue;
        }
        if schema.predicate_index(name).is_some() {
            match c.data_type() {
                DataType::Boolean => pred_bools.push((name, c.as_boolean())),
                t => {
                    return Err(wrong_type(
                        first_row,
                        name,
                        t,
                        "boolean (a predicate column)",
                    ))
                }
            }
        } else {
            extra.push((name, c.as_ref()));
        }
    }
    let mut out = Vec::with_capacity(batch.num_rows());
    for i in 0..batch.num_rows() {
        let row = first_row + i;
        let mut d = ExperienceDraft {
            id: ids.as_ref().and_then(|s| s.get(i)).map(str::to_string),
            text: texts.as_ref().and_then(|s| s.get(i)).map(str::to_string),
            ..ExperienceDraft::default()
        };
        for (m, c) in &modalities {
            d.vectors.push((m.to_string(), c.get(i, row)?));
        }
        if let Some(c) = &text_emb {
            d.text_embedding = c.get(i, row)?;
        }
        let mut preds: Option<Vec<String>> = None;
        if let Some(list) = pred_list.and_then(|c| string_list_at(c, i)) {
            let names = Strs::new(list.as_ref()).map_or(vec![], |s| {
                (0..list.len())
                    .filter_map(|j| s.get(j).map(str::to_string))
                    .collect()
            });
            preds = Some(names);
        }
        for (name, b) in &pred_bools {
            if b.is_valid(i) && b.value(i) {
                preds.get_or_insert_with(Vec::new).push(name.to_string());
            }
        }
        d.predicates = preds;
        let text = payloads.as_ref().and_then(|s| s.get(i));
        if extra.is_empty() {
            // Nothing to merge into it: validation checks the text and keeps it as sent.
            d.payload_text = text.map(str::to_string);
            out.push(d);
            continue;
        }
        let mut payload = text
            .map(serde_json::from_str::<Map<String, Value>>)
            .transpose()
            .map_err(|e| payload_text_error(&e, &at(row, "payload")))?;
        for (name, c) in &extra {
            let v = json_at(*c, i, row, name)?;
            let m = payload.get_or_insert_with(Map::new);
            if m.insert(name.to_string(), v).is_some() {
                return Err(FieldError::new(
                    "duplicate_field",
                    at(row, name),
                    format!("{name:?} is both a column and a key of the payload column"),
                ));
            }
        }
        d.payload = payload;
        out.push(d);
    }
    Ok(out)
}

/// The Arrow schema of an export (and of what ingest reads back): `embedding_dim` adds the
/// unified embedding column.
pub fn arrow_schema(schema: &Schema, embedding_dim: Option<usize>) -> SchemaRef {
    let item = || Arc::new(Field::new("item", DataType::Float32, false));
    let mut fields = vec![Field::new("id", DataType::Utf8, false)];
    for (name, spec) in &schema.modalities {
        fields.push(Field::new(
            name,
            DataType::FixedSizeList(item(), spec.dim as i32),
            !spec.required,
        ));
    }
    fields.push(Field::new(
        "predicates",
        DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))),
        false,
    ));
    fields.push(Field::new("text", DataType::Utf8, true));
    fields.push(Field::new("text_embedding", DataType::List(item()), true));
    fields.push(Field::new("payload", DataType::Utf8, false));
    if let Some(d) = embedding_dim {
        fields.push(Field::new(
            EMBEDDING,
            DataType::FixedSizeList(item(), d as i32),
            false,
        ));
    }
    Arc::new(ArrowSchema::new(fields))
}

/// `rows` lists of `dim` floats; the row count is given, not derived from `values.len() / dim`,
/// so a 0-wide list (an embedding of a schema with nothing to embed) keeps its rows.
fn fixed_list(
    values: Vec<f32>,
    dim: usize,
    rows: usize,
    valid: Option<Vec<bool>>,
) -> Result<ArrayRef, ArrowError> {
    Ok(Arc::new(FixedSizeListArray::try_new_with_length(
        Arc::new(Field::new("item", DataType::Float32, false)),
        dim as i32,
        Arc::new(Float32Array::from(values)),
        valid.map(NullBuffer::from),
        rows,
    )?))
}

/// Stored rows as one record batch of [`arrow_schema`]; `embedding` holds the unified
/// embedding of each row (`rows.len() x dim`) when asked.
pub fn batch(
    rows: &[RowRef<'_>],
    schema: &Schema,
    embedding: Option<(&[f32], usize)>,
) -> Result<RecordBatch, ArrowError> {
    let out = arrow_schema(schema, embedding.map(|e| e.1));
    let mut cols: Vec<ArrayRef> = vec![Arc::new(StringArray::from_iter_values(
        rows.iter().map(|r| r.id()),
    ))];
    for (name, spec) in &schema.modalities {
        let mut values = Vec::with_capacity(rows.len() * spec.dim);
        let mut valid = Vec::with_capacity(rows.len());
        for r in rows {
            match r.vector(name) {
                Some(v) => values.extend_from_slice(v),
                None => values.resize(values.len() + spec.dim, 0.0),
            }
            valid.push(r.vector(name).is_some());
        }
        let nulls = valid.iter().any(|v| !v).then_some(valid);
        cols.push(fixed_list(values, spec.dim, rows.len(), nulls)?);
    }
    let mut preds = ListBuilder::new(StringBuilder::new()).with_field(Arc::new(Field::new(
        "item",
        DataType::Utf8,
        true,
    )));
    for r in rows {
        for p in predicate_names(r.predicates(), schema) {
            preds.values().append_value(p);
        }
        preds.append(true);
    }
    cols.push(Arc::new(preds.finish()));
    cols.push(Arc::new(StringArray::from_iter(
        rows.iter().map(|r| r.text()),
    )));
    let mut offsets = vec![0i32];
    let mut te = Vec::new();
    let mut te_valid = Vec::with_capacity(rows.len());
    for r in rows {
        let v = r.text_embedding();
        te_valid.push(v.is_some());
        te.extend(v.unwrap_or_default());
        offsets.push(i32::try_from(te.len()).map_err(|_| {
            ArrowError::InvalidArgumentError("text embeddings exceed 2^31 values".into())
        })?);
    }
    cols.push(Arc::new(GenericListArray::<i32>::try_new(
        Arc::new(Field::new("item", DataType::Float32, false)),
        OffsetBuffer::new(offsets.into()),
        Arc::new(Float32Array::from(te)),
        Some(NullBuffer::from(te_valid)),
    )?));
    cols.push(Arc::new(StringArray::from_iter_values(
        rows.iter().map(|r| r.payload()),
    )));
    if let Some((e, d)) = embedding {
        cols.push(fixed_list(e.to_vec(), d, rows.len(), None)?);
    }
    RecordBatch::try_new(out, cols)
}

/// Rename columns (`--video emb` maps the file's `emb` to `video`): `renames` is
/// (canonical name, name in the file).
pub fn rename(batch: RecordBatch, renames: &[(String, String)]) -> Result<RecordBatch, ArrowError> {
    if renames.iter().all(|(to, from)| to == from) {
        return Ok(batch);
    }
    let fields: Vec<Field> = batch
        .schema()
        .fields()
        .iter()
        .map(
            |f| match renames.iter().find(|(_, from)| from == f.name()) {
                Some((to, _)) => f.as_ref().clone().with_name(to),
                None => f.as_ref().clone(),
            },
        )
        .collect();
    RecordBatch::try_new(Arc::new(ArrowSchema::new(fields)), batch.columns().to_vec())
}

/// What an export holds.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// Add the unified embedding (the vector the index searches) as an `embedding` column.
    pub with_embedding: bool,
    /// Only rows with every one of these predicate bits set.
    pub must_have: Option<Vec<u64>>,
    /// Only rows the filter selects (the filter of a query or a scroll).
    pub filter: Option<safeauto_collection::Filter>,
    /// Rows per record batch.
    pub batch_rows: usize,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            with_embedding: false,
            must_have: None,
            filter: None,
            batch_rows: 4096,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("the unified embedding could not be computed")]
    Embed(#[source] EmbedError),
    #[error("building a record batch")]
    Arrow(#[source] ArrowError),
    #[error("writing the export")]
    Write(#[source] ArrowError),
    /// The collection's backend does not serve the reads an export walks.
    #[error("the collection's backend does not export")]
    Unsupported(#[source] CollectionError),
}

/// An export in progress: the ids are listed once, then each batch reads its rows under a short
/// read lock, so a slow reader never holds up writers. A row deleted meanwhile is left out; a
/// row overwritten meanwhile comes out as it is then.
pub struct Export {
    coll: Arc<dyn Backend>,
    ids: Vec<String>,
    embedder: Option<Arc<dyn Embedder>>,
    batch_rows: usize,
}

impl Export {
    /// List the rows `opts` selects of a collection whose backend serves [`Reads`] (one that
    /// does not is [`ExportError::Unsupported`]).
    pub fn new(coll: Arc<dyn Backend>, opts: &ExportOptions) -> Result<Export, ExportError> {
        let reads = coll.require_reads().map_err(ExportError::Unsupported)?;
        let embedder = if opts.with_embedding {
            reads.embedder().map_err(ExportError::Embed)?
        } else {
            None
        };
        let has = |bits: &[u64]| {
            opts.must_have.as_ref().is_none_or(|m| {
                m.iter()
                    .enumerate()
                    .all(|(i, w)| bits.get(i).copied().unwrap_or(0) & w == *w)
            })
        };
        let ids = reads.select_ids(&mut |r| {
            has(r.predicates()) && opts.filter.as_ref().is_none_or(|f| f.matches(r))
        });
        Ok(Export {
            coll,
            ids,
            embedder,
            batch_rows: opts.batch_rows.max(1),
        })
    }

    /// Rows listed for export.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    pub fn schema(&self) -> SchemaRef {
        arrow_schema(self.coll.schema(), self.embedder.as_ref().map(|e| e.dim()))
    }

    /// The record batches, in the collection's row order.
    pub fn batches(&self) -> impl Iterator<Item = Result<RecordBatch, ExportError>> + '_ {
        self.ids.chunks(self.batch_rows).map(|ids| {
            let reads = self
                .coll
                .require_reads()
                .map_err(ExportError::Unsupported)?;
            let schema = self.coll.schema();
            let dim = self.embedder.as_ref().map(|e| e.dim());
            let mut out = None;
            reads.with_rows(ids, &mut |rows| {
                out = Some(self.batch_of(rows, schema, dim));
            });
            // `with_rows` hands the rows over once; without them the batch is empty.
            out.unwrap_or_else(|| self.batch_of(&[], schema, dim))
        })
    }

    /// One record batch of `rows`, with their embeddings when the export has them.
    fn batch_of(
        &self,
        rows: &[RowRef<'_>],
        schema: &Schema,
        dim: Option<usize>,
    ) -> Result<RecordBatch, ExportError> {
        let mut emb = Vec::new();
        if let Some(e) = &self.embedder {
            let vectors: Vec<Vec<Option<&[f32]>>> =
                rows.iter().map(|r| row_vectors(schema, r)).collect();
            let inputs: Vec<EmbedInput<'_>> = vectors
                .iter()
                .zip(rows)
                .map(|(v, r)| EmbedInput {
                    vectors: v,
                    predicates: Some(r.predicates()),
                })
                .collect();
            e.embed_into(&inputs, &mut emb)
                .map_err(ExportError::Embed)?;
        }
        batch(rows, schema, dim.map(|d| (emb.as_slice(), d))).map_err(ExportError::Arrow)
    }

    /// Write the export as an Arrow IPC stream, flushing `w` after every batch (and telling
    /// `progress` its rows); returns the rows written.
    pub fn write_ipc<W: std::io::Write>(
        &self,
        w: W,
        mut progress: impl FnMut(usize),
    ) -> Result<usize, ExportError> {
        let mut out = arrow_ipc::writer::StreamWriter::try_new(w, &self.schema())
            .map_err(ExportError::Write)?;
        let mut n = 0;
        for b in self.batches() {
            let b = b?;
            n += b.num_rows();
            out.write(&b).map_err(ExportError::Write)?;
            out.flush().map_err(ExportError::Write)?;
            progress(b.num_rows());
        }
        out.finish().map_err(ExportError::Write)?;
        out.flush().map_err(ExportError::Write)?;
        Ok(n)
    }
}
