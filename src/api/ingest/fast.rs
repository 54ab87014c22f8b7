//! The fast way through a JSON or NDJSON ingest body: cut it into rows as it arrives (the
//! array's elements, or the lines), and read and validate each stretch of rows on the rayon pool
//! without tracking the JSON path, while the rest of the body is still on its way.
//!
//! It answers only for a body it takes whole. For any other body the reader falls back to the
//! tracked reading of the whole body, which decides what is wrong exactly as it always has: the
//! same precedence (a structural error anywhere before a semantic one), the same code and field.
//! A bad batch is read twice; a good one once, without the tracking.

use std::ops::Range;
use std::sync::atomic::{AtomicBool, Ordering};

use safeauto_storage::experience::{draft_fast, ExperienceDraft};
use safeauto_storage::{Schema, ValidBatch};

/// Where a cut stretch of the body has its rows.
pub(super) enum Rows {
    /// The array elements at these byte ranges of the stretch (JSON).
    Spans(Vec<Range<usize>>),
    /// Its lines that are not blank (NDJSON).
    Lines,
}

/// What [`Cutter::scan`] found.
pub(super) enum Scan {
    /// Scanned as far as the bytes go; [`Cutter::cut_len`] says how much can be cut.
    More,
    /// Not a body this path takes: read it the tracked way.
    Refuse,
}

/// Where the JSON cutter is in `{"experiences": [ row, row, ... ] }`.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Json {
    /// Matching the first of the opening tokens.
    Head(usize),
    /// At a row (or, right after `[`, at the `]` of an empty array).
    Row { first: bool },
    /// After a row: `,` or `]`.
    AfterRow,
    /// After the `]`: only `}` and whitespace may follow, checked at the end.
    Tail,
}

const HEAD: [&[u8]; 4] = [b"{", b"\"experiences\"", b":", b"["];

/// Cuts an arriving body at row boundaries, so each stretch before a cut holds whole rows.
///
/// Arrays are cut by counting braces outside strings (memchr finds the next quote or brace),
/// which is right for valid JSON; nothing here decides validity: every row is then parsed whole
/// by serde_json, and the bytes between rows must be exactly JSON's punctuation and whitespace,
/// so a body whose rows all parse is valid JSON. NDJSON is cut after a newline.
pub(super) struct Cutter {
    json: Option<Json>,
    /// Where scanning resumes, from the start of the uncut bytes.
    at: usize,
    /// How many bytes hold only whole rows (and the punctuation between them).
    cut: usize,
    spans: Vec<Range<usize>>,
    /// The row being scanned when the bytes ran out, so a long row is scanned once, not again
    /// from its start with every piece.
    open: Option<Open>,
    /// Rows found so far in the whole body (JSON).
    pub rows: usize,
}

/// A row scanned up to [`Cutter::at`].
#[derive(Clone, Copy)]
struct Open {
    start: usize,
    depth: usize,
    in_string: bool,
}

impl Cutter {
    pub fn new(ndjson: bool) -> Self {
        Cutter {
            json: (!ndjson).then_some(Json::Head(0)),
            at: 0,
            cut: 0,
            spans: Vec::new(),
            open: None,
            rows: 0,
        }
    }

    /// Advance over `buf`, the uncut bytes of the body so far; `end` when no more will come.
    pub fn scan(&mut self, buf: &[u8], end: bool) -> Scan {
        let Some(mut state) = self.json else {
            self.cut = if end {
                buf.len()
            } else {
                memchr::memrchr(b'\n', &buf[self.at..]).map_or(self.cut, |i| self.at + i + 1)
            };
            self.at = buf.len();
            return Scan::More;
        };
        let b = buf;
        let mut i = self.at;
        // Each pass takes one token or row; `break` when more bytes are needed.
        loop {
            if let Some(open) = self.open {
                match row_end(b, &mut i, open) {
                    Ok(e) => {
                        self.open = None;
                        self.spans.push(open.start..e);
                        self.rows += 1;
                        self.cut = e;
                        state = Json::AfterRow;
                    }
                    Err(open) => {
                        self.open = Some(open);
                        break;
                    }
                }
            }
            i = ws(b, i);
            if i == b.len() && state != Json::Tail {
                break;
            }
            match state {
                Json::Head(t) => {
                    let tok = HEAD[t];
                    let have = &b[i..b.len().min(i + tok.len())];
                    if !tok.starts_with(have) {
                        return Scan::Refuse;
                    }
                    if have.len() < tok.len() {
                        break;
                    }
                    i += tok.len();
                    state = if t + 1 < HEAD.len() {
                        Json::Head(t + 1)
                    } else {
                        Json::Row { first: true }
                    };
                }
                Json::Row { first } => match b[i] {
                    b']' if first => {
                        i += 1;
                        state = Json::Tail;
                    }
                    b'{' => {
                        self.open = Some(Open {
                            start: i,
                            depth: 0,
                            in_string: false,
                        })
                    }
                    _ => return Scan::Refuse,
                },
                Json::AfterRow => {
                    match b[i] {
                        b',' => state = Json::Row { first: false },
                        b']' => state = Json::Tail,
                        _ => return Scan::Refuse,
                    }
                    i += 1;
                }
                Json::Tail => {
                    if end {
                        if b.get(i) != Some(&b'}') || ws(b, i + 1) != b.len() {
                            return Scan::Refuse;
                        }
                        self.cut = b.len();
                        i = b.len();
                    }
                    break;
                }
            }
        }
        self.at = i;
        self.json = Some(state);
        // Within JSON's grammar only the tail may end the body.
        if end && state != Json::Tail {
            return Scan::Refuse;
        }
        Scan::More
    }

    /// How many of the uncut bytes can be cut off: they hold whole rows only.
    pub fn cut_len(&self) -> usize {
        self.cut
    }

    /// Cut off a stretch of whole rows from the front of `buf` (the bytes scanned), about `max`
    /// bytes long but at least one row: its length and its rows. Offsets restart after it.
    pub fn cut(&mut self, buf: &[u8], max: usize) -> (usize, Rows) {
        let (len, rows) = if self.json.is_none() {
            let len = if self.cut <= max {
                self.cut
            } else if let Some(i) = memchr::memrchr(b'\n', &buf[..max]) {
                i + 1
            } else {
                memchr::memchr(b'\n', &buf[max..self.cut]).map_or(self.cut, |i| max + i + 1)
            };
            (len, Rows::Lines)
        } else {
            let take = self
                .spans
                .iter()
                .position(|r| r.end > max)
                .unwrap_or(self.spans.len())
                .max(1)
                .min(self.spans.len());
            let rest: Vec<_> = self.spans.drain(take..).collect();
            let len = if rest.is_empty() {
                self.cut
            } else {
                self.spans[take - 1].end
            };
            let taken = std::mem::replace(
                &mut self.spans,
                rest.into_iter()
                    .map(|r| r.start - len..r.end - len)
                    .collect(),
            );
            (len, Rows::Spans(taken))
        };
        self.at -= len;
        self.cut -= len;
        if let Some(open) = &mut self.open {
            open.start -= len;
        }
        (len, rows)
    }
}

/// Read and validate the rows of one cut stretch; `None` unless every row is a valid
/// experience (and no id is in two of them). Gives up early once `failed` is set by another
/// stretch, and sets it when it fails.
pub(super) fn parse(
    stretch: &[u8],
    rows: &Rows,
    schema: &Schema,
    failed: &AtomicBool,
) -> Option<ValidBatch> {
    let one = |bytes: &[u8]| -> Option<ExperienceDraft> {
        if failed.load(Ordering::Relaxed) {
            return None;
        }
        draft_fast(std::str::from_utf8(bytes).ok()?, schema)
    };
    let drafts: Option<Vec<ExperienceDraft>> = match rows {
        Rows::Spans(spans) => spans.iter().map(|r| one(&stretch[r.clone()])).collect(),
        // Cut after a newline (or at the end), so the stretch's lines are the body's.
        Rows::Lines => match std::str::from_utf8(stretch) {
            Ok(text) => text
                .lines()
                .filter(|l| !l.trim().is_empty())
                .map(|l| one(l.as_bytes()))
                .collect(),
            Err(_) => None,
        },
    };
    // Errors are not kept, so the rows' names in one do not matter.
    let out = drafts.and_then(|d| ValidBatch::from_drafts(d, schema).ok());
    if out.is_none() {
        failed.store(true, Ordering::Relaxed);
    }
    out
}

/// Scan the row `open` from `*i` on (braces outside strings counted): one past the `}` that
/// closes it, or where it stands when the bytes end first (`*i` then where to resume).
fn row_end(b: &[u8], i: &mut usize, mut open: Open) -> Result<usize, Open> {
    loop {
        if open.in_string {
            let Some(k) = memchr::memchr2(b'"', b'\\', &b[*i..]) else {
                *i = b.len();
                return Err(open);
            };
            *i += k;
            if b[*i] == b'"' {
                open.in_string = false;
                *i += 1;
            } else if *i + 1 < b.len() {
                *i += 2;
            } else {
                // The escaped byte has not arrived: resume at the backslash.
                return Err(open);
            }
        } else {
            let Some(k) = memchr::memchr3(b'"', b'{', b'}', &b[*i..]) else {
                *i = b.len();
                return Err(open);
            };
            *i += k;
            match b[*i] {
                b'{' => open.depth += 1,
                b'}' => {
                    open.depth -= 1;
                    if open.depth == 0 {
                        *i += 1;
                        return Ok(*i);
                    }
                }
                _ => open.in_string = true,
            }
            *i += 1;
        }
    }
}

/// The index of the first byte at or after `i` that is not JSON whitespace.
fn ws(b: &[u8], mut i: usize) -> usize {
    while matches!(b.get(i), Some(b' ' | b'\t' | b'\n' | b'\r')) {
        i += 1;
    }
    i
}
