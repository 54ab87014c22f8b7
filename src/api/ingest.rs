//! Ingest bodies: `{"experiences": [...]}` (JSON), one experience per line (NDJSON) or an Arrow
//! IPC stream (columns as in `data::columnar`). A batch is validated whole before anything is
//! written: every item or nothing.
//!
//! JSON and NDJSON bodies are read the fast way first, while they arrive ([`Reader`], [`fast`]:
//! rows in parallel, no path tracking); a body that fails it is read again the tracked way, whose
//! error names the field.

use std::fmt;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};

use bytes::{Bytes, BytesMut};

use serde::de::{DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::Deserializer;

use safeauto_storage::experience::{draft_tracked, DecodeError, DraftSeed, ExperienceDraft};
use safeauto_storage::{FieldError, Schema, ValidBatch};

use super::decode;
use crate::data::columnar;

mod fast;

/// Most experiences accepted in one batch.
pub const MAX_BATCH: usize = 200_000;

/// The JSON ingest body as sent.
struct IngestDraft {
    experiences: Option<Vec<ExperienceDraft>>,
    unknown: Vec<String>,
}

struct IngestSeed<'a>(&'a Schema);

impl<'de> DeserializeSeed<'de> for IngestSeed<'_> {
    type Value = IngestDraft;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<IngestDraft, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for IngestSeed<'_> {
    type Value = IngestDraft;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("{\"experiences\": [...]}")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<IngestDraft, A::Error> {
        let mut out = IngestDraft {
            experiences: None,
            unknown: vec![],
        };
        while let Some(key) = map.next_key::<String>()? {
            if key == "experiences" {
                out.experiences = Some(map.next_value_seed(ItemsSeed(self.0))?);
            } else {
                map.next_value::<IgnoredAny>()?;
                out.unknown.push(key);
            }
        }
        Ok(out)
    }
}

struct ItemsSeed<'a>(&'a Schema);

impl<'de> DeserializeSeed<'de> for ItemsSeed<'_> {
    type Value = Vec<ExperienceDraft>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Vec<ExperienceDraft>, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for ItemsSeed<'_> {
    type Value = Vec<ExperienceDraft>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of experiences")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<ExperienceDraft>, A::Error> {
        let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(MAX_BATCH));
        while let Some(d) = seq.next_element_seed(DraftSeed { schema: self.0 })? {
            out.push(d);
        }
        Ok(out)
    }
}

/// Validate drafts as one batch; errors name `experiences[i].field`.
pub fn validate_batch(
    drafts: Vec<ExperienceDraft>,
    schema: &Schema,
) -> Result<ValidBatch, FieldError> {
    validate_batch_at(drafts, schema, 0)
}

/// Validate drafts that are rows `first..` of a longer input (a file read batch by batch), so
/// errors name the row of the input.
pub fn validate_batch_at(
    drafts: Vec<ExperienceDraft>,
    schema: &Schema,
    first: usize,
) -> Result<ValidBatch, FieldError> {
    if drafts.len() > MAX_BATCH {
        return Err(too_large(drafts.len()));
    }
    ValidBatch::from_drafts_at(drafts, schema, first)
}

/// How an ingest body is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodyFormat {
    Json,
    Ndjson,
    Arrow,
}

/// Bytes of whole rows handed to the pool at a time: big enough that the hand-off is noise
/// beside the parsing, small enough that the parsing keeps up with the body as it arrives.
const STRETCH_BYTES: usize = 256 << 10;

/// Reads an ingest body as it arrives: [`Reader::push`] each piece, then [`Reader::finish`].
///
/// Rows are cut out as soon as they are whole and read on the rayon pool, so receiving the body
/// and reading it overlap. Nothing is decided before the end: the batch is every row, or (when
/// any part of the body fails the fast reading) the tracked reading of the whole body, which
/// names what is wrong.
pub struct Reader {
    schema: Arc<Schema>,
    format: BodyFormat,
    /// The bytes not cut yet.
    buf: BytesMut,
    /// Gone once the body is not one the fast path takes (and for Arrow).
    cutter: Option<fast::Cutter>,
    /// Every stretch cut so far, in order, for a tracked reading.
    cut: Vec<Bytes>,
    parsed: Vec<mpsc::Receiver<Option<ValidBatch>>>,
    failed: Arc<AtomicBool>,
    stretch_bytes: usize,
}

impl Reader {
    /// A reader for a body of `format` announced as `size_hint` bytes.
    pub fn new(schema: Arc<Schema>, format: BodyFormat, size_hint: usize) -> Self {
        // Stretches cut off keep their share of the buffer, so it never has to hold the whole
        // body: when it fills, only the uncut bytes move to a new one. Arrow is read at the end.
        let reserve = match format {
            BodyFormat::Arrow => size_hint,
            _ => size_hint.min(8 * STRETCH_BYTES),
        };
        Reader {
            schema,
            format,
            buf: BytesMut::with_capacity(reserve),
            cutter: (format != BodyFormat::Arrow)
                .then(|| fast::Cutter::new(format == BodyFormat::Ndjson)),
            cut: Vec::new(),
            parsed: Vec::new(),
            failed: Arc::new(AtomicBool::new(false)),
            stretch_bytes: STRETCH_BYTES,
        }
    }

    /// The next piece of the body.
    pub fn push(&mut self, piece: &[u8]) {
        self.buf.extend_from_slice(piece);
        self.advance(false);
    }

    /// The body has ended: the validated batch, all or nothing.
    pub fn finish(mut self) -> Result<ValidBatch, FieldError> {
        if self.format == BodyFormat::Arrow {
            return from_arrow(&self.buf, &self.schema);
        }
        self.advance(true);
        if self.cutter.is_some() {
            if let Some(batch) = self.gather() {
                return batch;
            }
        }
        let mut body =
            Vec::with_capacity(self.cut.iter().map(Bytes::len).sum::<usize>() + self.buf.len());
        for s in &self.cut {
            body.extend_from_slice(s);
        }
        body.extend_from_slice(&self.buf);
        match self.format {
            BodyFormat::Ndjson => from_ndjson_tracked(&body, &self.schema),
            _ => from_json_tracked(&body, &self.schema),
        }
    }

    /// Scan the new bytes; hand a stretch of whole rows to the pool once there is enough (or
    /// at the end).
    fn advance(&mut self, end: bool) {
        let Some(cutter) = &mut self.cutter else {
            return;
        };
        let refused = matches!(cutter.scan(&self.buf, end), fast::Scan::Refuse)
            || cutter.rows > MAX_BATCH
            || self.failed.load(Ordering::Relaxed);
        if refused {
            // The tracked reading decides; the stretches still queued need not be read.
            self.failed.store(true, Ordering::Relaxed);
            self.cutter = None;
            return;
        }
        loop {
            let len = cutter.cut_len();
            if len == 0 || (len < self.stretch_bytes && !end) {
                return;
            }
            let (len, rows) = cutter.cut(&self.buf, self.stretch_bytes);
            let stretch = self.buf.split_to(len).freeze();
            self.cut.push(stretch.clone());
            let (tx, rx) = mpsc::sync_channel(1);
            let (schema, failed) = (self.schema.clone(), self.failed.clone());
            rayon::spawn(move || {
                // The receiver is gone only if the request was dropped.
                let _ = tx.send(fast::parse(&stretch, &rows, &schema, &failed));
            });
            self.parsed.push(rx);
        }
    }

    /// The rows of every stretch, once all are read; `None` unless every row is valid. A
    /// duplicate id across stretches is refused here as in the tracked path (it needs every row
    /// valid); one within a stretch leaves it to the tracked reading, which refuses it the same.
    fn gather(&mut self) -> Option<Result<ValidBatch, FieldError>> {
        let mut parts = Vec::with_capacity(self.parsed.len());
        let mut whole = true;
        // Every stretch is waited for, so no read is still running when the tracked one starts.
        for rx in self.parsed.drain(..) {
            match rx.recv().ok().flatten() {
                Some(rows) if whole => parts.push(rows),
                _ => whole = false,
            }
        }
        if !whole || parts.iter().map(ValidBatch::len).sum::<usize>() > MAX_BATCH {
            return None;
        }
        Some(ValidBatch::concat(parts))
    }
}

/// A whole JSON ingest body, read as the server reads one that arrives in a single piece.
pub fn from_json(bytes: &[u8], schema: &Schema) -> Result<ValidBatch, FieldError> {
    read_whole(bytes, BodyFormat::Json, schema)
}

/// A whole NDJSON ingest body, read as the server reads one that arrives in a single piece.
pub fn from_ndjson(bytes: &[u8], schema: &Schema) -> Result<ValidBatch, FieldError> {
    read_whole(bytes, BodyFormat::Ndjson, schema)
}

fn read_whole(bytes: &[u8], format: BodyFormat, schema: &Schema) -> Result<ValidBatch, FieldError> {
    let mut r = Reader::new(Arc::new(schema.clone()), format, bytes.len());
    r.push(bytes);
    r.finish()
}

impl Drop for Reader {
    /// A request that ends early (the client went away, the body was too large) stops the
    /// reads still queued for it.
    fn drop(&mut self) {
        self.failed.store(true, Ordering::Relaxed);
    }
}

/// A JSON ingest body read with the path tracked: the reference for what is accepted, and what
/// names the field of an error.
fn from_json_tracked(bytes: &[u8], schema: &Schema) -> Result<ValidBatch, FieldError> {
    let body = decode::object_seed(IngestSeed(schema), bytes)?;
    if let Some(k) = body.unknown.first() {
        return Err(FieldError::new("unknown_field", k.clone(), "unknown field"));
    }
    let items = body
        .experiences
        .ok_or_else(|| FieldError::new("missing_field", "experiences", "required"))?;
    validate_batch(items, schema)
}

/// An NDJSON body read line by line with the path tracked.
fn from_ndjson_tracked(bytes: &[u8], schema: &Schema) -> Result<ValidBatch, FieldError> {
    let text = std::str::from_utf8(bytes)
        .map_err(|e| FieldError::new("malformed_json", "$", format!("body is not UTF-8: {e}")))?;
    let mut drafts = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let at = format!("experiences[{}]", drafts.len());
        match draft_tracked(line, &at, schema) {
            Ok(d) => drafts.push(d),
            Err(DecodeError::Syntax(e)) => {
                return Err(FieldError::new(
                    "malformed_json",
                    at,
                    format!("line {}: not valid JSON: {e}", ln + 1),
                ))
            }
            Err(DecodeError::Shape(f)) => return Err(f),
        }
    }
    validate_batch(drafts, schema)
}

fn too_large(n: usize) -> FieldError {
    FieldError::new(
        "batch_too_large",
        "experiences",
        format!("{n} experiences in one batch; the limit is {MAX_BATCH}"),
    )
}

/// An Arrow IPC stream ingest body: every record batch of the stream, decoded into drafts
/// (rows numbered across batches), then validated as one batch.
pub fn from_arrow(bytes: &[u8], schema: &Schema) -> Result<ValidBatch, FieldError> {
    let malformed = |e: arrow_schema::ArrowError| {
        FieldError::new(
            "malformed_arrow",
            "$",
            format!("body is not a complete Arrow IPC stream: {e}"),
        )
    };
    let reader = arrow_ipc::reader::StreamReader::try_new(std::io::Cursor::new(bytes), None)
        .map_err(malformed)?;
    let mut drafts = Vec::new();
    for batch in reader {
        let batch = batch.map_err(malformed)?;
        if drafts.len() + batch.num_rows() > MAX_BATCH {
            return Err(too_large(drafts.len() + batch.num_rows()));
        }
        let first = drafts.len();
        drafts.extend(columnar::drafts(&batch, schema, first)?);
    }
    validate_batch(drafts, schema)
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;
    use serde_json::{json, Value};

    use super::*;
    use safeauto_datagen::experiences::{Synth, SynthConfig};

    fn schema() -> Schema {
        Schema::builtin("bddx").unwrap()
    }

    fn rows(n: usize, video: bool) -> Vec<Value> {
        Synth::new(SynthConfig {
            n,
            seed: 7,
            video,
            id_prefix: "t".into(),
        })
        .map(|r| r.to_json())
        .collect()
    }

    fn json_body(rows: &[Value]) -> Vec<u8> {
        json!({ "experiences": rows }).to_string().into_bytes()
    }

    fn ndjson_body(rows: &[Value]) -> Vec<u8> {
        rows.iter()
            .map(|r| format!("{r}\n"))
            .collect::<String>()
            .into_bytes()
    }

    /// Read `body` through a [`Reader`] handed pieces of random sizes (1 byte to `max_piece`),
    /// cutting stretches at `stretch` bytes.
    fn read(
        body: &[u8],
        format: BodyFormat,
        rng: &mut Xoshiro256PlusPlus,
        max_piece: usize,
        stretch: usize,
    ) -> Result<ValidBatch, FieldError> {
        let mut r = Reader::new(Arc::new(schema()), format, 0);
        r.stretch_bytes = stretch;
        let mut rest = body;
        while !rest.is_empty() {
            let n = rng.random_range(1..=max_piece).min(rest.len());
            r.push(&rest[..n]);
            rest = &rest[n..];
        }
        r.finish()
    }

    fn json_in_pieces(body: &[u8], rng: &mut Xoshiro256PlusPlus) -> Result<ValidBatch, FieldError> {
        read(body, BodyFormat::Json, rng, 4096, 2048)
    }

    fn ndjson_in_pieces(
        body: &[u8],
        rng: &mut Xoshiro256PlusPlus,
    ) -> Result<ValidBatch, FieldError> {
        read(body, BodyFormat::Ndjson, rng, 4096, 2048)
    }

    /// Both bodies of `rows` give what the tracked path gives, bit for bit.
    fn same_as_tracked(rows: &[Value]) -> Result<ValidBatch, FieldError> {
        let s = schema();
        let rng = &mut Xoshiro256PlusPlus::seed_from_u64(rows.len() as u64);
        let (j, nd) = (json_body(rows), ndjson_body(rows));
        let got = json_in_pieces(&j, rng);
        assert_eq!(got, from_json_tracked(&j, &s));
        assert_eq!(from_json(&j, &s), got, "in one piece as in many");
        assert_eq!(ndjson_in_pieces(&nd, rng), from_ndjson_tracked(&nd, &s));
        // The two formats agree but for where a message says the error is (line and column).
        let named = |r: Result<ValidBatch, FieldError>| r.map_err(|e| (e.code, e.field));
        assert_eq!(named(ndjson_in_pieces(&nd, rng)), named(got.clone()));
        got
    }

    #[test]
    fn a_valid_batch_reads_the_same_as_the_tracked_path() {
        let batch = same_as_tracked(&rows(300, true)).unwrap();
        assert_eq!(batch.len(), 300);
        assert!(batch.iter().all(|e| e.vectors["video"].len() == 1024));
        // The bits of every number, not only their values (f32 `==` takes -0 for 0).
        let tracked = from_json_tracked(&json_body(&rows(300, true)), &schema()).unwrap();
        for (a, b) in batch.iter().zip(&tracked) {
            for (x, y) in a
                .vectors
                .values()
                .flatten()
                .zip(b.vectors.values().flatten())
            {
                assert_eq!(x.to_bits(), y.to_bits());
            }
        }
    }

    /// The fast path does the work: stretches go to the pool while pieces still arrive, and
    /// their rows are the batch, with no tracked reading.
    #[test]
    fn a_valid_body_is_read_in_stretches_as_it_arrives() {
        let rows = rows(40, true);
        for (body, format) in [
            (json_body(&rows), BodyFormat::Json),
            (ndjson_body(&rows), BodyFormat::Ndjson),
        ] {
            let mut r = Reader::new(Arc::new(schema()), format, body.len());
            r.stretch_bytes = 64 << 10;
            let half = body.len() / 2;
            r.push(&body[..half]);
            // Half of 40 rows of about 23 KB each: several stretches cut before the rest comes.
            assert!(r.parsed.len() >= 4, "{} stretches", r.parsed.len());
            r.push(&body[half..]);
            r.advance(true);
            assert!(r.cutter.is_some(), "the fast path took the body");
            let fast = r.gather().expect("every row read the fast way").unwrap();
            assert_eq!(fast.len(), 40);
            assert_eq!(
                fast,
                from_json_tracked(&json_body(&rows), &schema()).unwrap()
            );
        }
    }

    #[test]
    fn an_error_in_row_700_names_row_700() {
        let base = rows(1000, false);
        // (damage done to row 700, the field the error names, its code)
        type Edit = (fn(&mut Value), &'static str, &'static str);
        let edits: [Edit; 5] = [
            (
                |r| r["control"][17] = json!("NaN"),
                "experiences[700].control[17]",
                "invalid_type",
            ),
            (
                |r| r["control"][17] = json!(1e39),
                "experiences[700].control[17]",
                "non_finite",
            ),
            (
                |r| r["control"] = json!(vec![1.0; 27]),
                "experiences[700].control",
                "dimension_mismatch",
            ),
            (
                |r| r["predicates"] = json!(["Nope"]),
                "experiences[700].predicates[0]",
                "unknown_predicate",
            ),
            (
                |r| r["contrl"] = json!([]),
                "experiences[700].contrl",
                "unknown_field",
            ),
        ];
        for (edit, field, code) in edits {
            let mut rows = base.clone();
            edit(&mut rows[700]);
            let err = same_as_tracked(&rows).unwrap_err();
            assert_eq!((err.field.as_str(), err.code), (field, code));
        }
    }

    /// Random damage to a small body: the answer (experiences, or the error with its code, field
    /// and message) is the tracked path's, whichever way the body went.
    #[test]
    fn damaged_bodies_answer_as_the_tracked_path() {
        let s = schema();
        let mut rows = rows(4, false);
        rows[1]["video"] = json!(vec![0.5f32; 1024]);
        let bodies = [json_body(&rows), ndjson_body(&rows)];
        let alphabet = b"0123456789-+.eE,[]{}\": \nnulltrueNaN\\x";
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(11);
        let (mut accepted, mut refused) = (0, 0);
        for round in 0..3000 {
            let mut b = bodies[round % 2].clone();
            for _ in 0..rng.random_range(1..4) {
                let at = rng.random_range(0..b.len());
                let c = alphabet[rng.random_range(0..alphabet.len())];
                match rng.random_range(0..3) {
                    0 => b[at] = c,
                    1 => b.insert(at, c),
                    _ => {
                        b.remove(at);
                    }
                }
            }
            // Pieces and stretches small enough that a cut falls anywhere in the body.
            let (max_piece, stretch) = (rng.random_range(1..64), rng.random_range(1..256));
            let (fast, tracked) = if round % 2 == 0 {
                let r = read(&b, BodyFormat::Json, &mut rng, max_piece, stretch);
                (r, from_json_tracked(&b, &s))
            } else {
                let r = read(&b, BodyFormat::Ndjson, &mut rng, max_piece, stretch);
                (r, from_ndjson_tracked(&b, &s))
            };
            assert_eq!(fast, tracked, "{}", String::from_utf8_lossy(&b));
            if fast.is_ok() {
                accepted += 1;
            } else {
                refused += 1;
            }
        }
        // Both outcomes were exercised.
        assert!(
            accepted > 100 && refused > 100,
            "{accepted} accepted, {refused} refused"
        );
    }
}
