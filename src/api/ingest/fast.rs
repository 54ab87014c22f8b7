//! The fast way through a JSON or NDJSON ingest body: cut it into rows (the array's elements, or
//! the lines), then read and validate the rows in parallel without tracking the JSON path
//! ([`draft_fast`]). serde_json skipping over a row costs about as much as parsing it, so the
//! array is cut by [`json_rows`] instead.
//!
//! It answers only for a body it takes whole. For any other body it answers `None` and the caller
//! reads the body the tracked way, which decides what is wrong exactly as it always has: the same
//! precedence (a structural error anywhere before a semantic one), the same code and field. A bad
//! batch is read twice; a good one once, without the tracking.

use rayon::prelude::*;

use safeauto_storage::experience::{draft_fast, validate};
use safeauto_storage::{Experience, FieldError, Schema};

use super::{reject_duplicate_ids, MAX_BATCH};

/// The rows of `{"experiences": [...]}`, each as its text; `None` for any other body.
///
/// Cuts the array at its top-level commas by counting braces outside strings (memchr finds the
/// next quote or brace), which is right for valid JSON. Nothing here decides validity: every row
/// is then parsed whole by serde_json, and the bytes between rows must be exactly JSON's
/// punctuation and whitespace, so a body whose rows all parse is valid JSON.
pub(super) fn json_rows(bytes: &[u8]) -> Option<Vec<&str>> {
    let text = std::str::from_utf8(bytes).ok()?;
    let b = text.as_bytes();
    let mut i = ws(b, 0);
    for tok in [&b"{"[..], b"\"experiences\"", b":", b"["] {
        i = ws(b, b.get(i..)?.strip_prefix(tok).map(|_| i + tok.len())?);
    }
    let mut rows = Vec::new();
    if b.get(i) == Some(&b']') {
        i += 1;
    } else {
        loop {
            let end = object_end(b, i)?;
            rows.push(&text[i..end]);
            i = ws(b, end);
            match b.get(i) {
                Some(b',') => i = ws(b, i + 1),
                Some(b']') => {
                    i += 1;
                    break;
                }
                _ => return None,
            }
        }
    }
    i = ws(b, i);
    (b.get(i) == Some(&b'}') && ws(b, i + 1) == b.len()).then_some(rows)
}

/// The rows of an NDJSON body: its lines that are not blank.
pub(super) fn ndjson_rows(bytes: &[u8]) -> Option<Vec<&str>> {
    let text = std::str::from_utf8(bytes).ok()?;
    Some(text.lines().filter(|l| !l.trim().is_empty()).collect())
}

/// Read and validate rows as one batch, in parallel. `None` unless every row is a valid
/// experience; a duplicate id is refused here as in the tracked path (it needs every row valid).
pub(super) fn batch(rows: &[&str], schema: &Schema) -> Option<Result<Vec<Experience>, FieldError>> {
    if rows.len() > MAX_BATCH {
        return None;
    }
    let batch = rows
        .par_iter()
        .enumerate()
        .map(|(i, text)| {
            validate(
                draft_fast(text, schema)?,
                &format!("experiences[{i}]"),
                schema,
            )
            .ok()
        })
        .collect::<Option<Vec<Experience>>>()?;
    Some(reject_duplicate_ids(&batch, 0).map(|()| batch))
}

/// One past the `}` that closes the object starting at `start` (braces outside strings counted).
fn object_end(b: &[u8], start: usize) -> Option<usize> {
    if b.get(start) != Some(&b'{') {
        return None;
    }
    let mut depth = 0usize;
    let mut i = start;
    loop {
        i += memchr::memchr3(b'"', b'{', b'}', b.get(i..)?)?;
        match b[i] {
            b'{' => depth += 1,
            b'}' => {
                depth -= 1;
                if depth == 0 {
                    return Some(i + 1);
                }
            }
            _ => i = string_end(b, i + 1)?,
        }
        i += 1;
    }
}

/// The index of the quote that closes the string whose first byte is at `i`.
fn string_end(b: &[u8], mut i: usize) -> Option<usize> {
    loop {
        i += memchr::memchr2(b'"', b'\\', b.get(i..)?)?;
        if b[i] == b'"' {
            return Some(i);
        }
        i += 2;
    }
}

/// The index of the first byte at or after `i` that is not JSON whitespace.
fn ws(b: &[u8], mut i: usize) -> usize {
    while matches!(b.get(i), Some(b' ' | b'\t' | b'\n' | b'\r')) {
        i += 1;
    }
    i
}
