//! Payload indexes: which payload fields a collection indexes (kept in the collection directory)
//! and, per index generation, the value -> rows maps that answer filter conditions on them
//! without reading payloads.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use serde::{Deserialize, Serialize};

use safeauto_index::RowFilter;
use safeauto_storage::{write_atomic, StoreError};

use super::filter::{Cond, Group, PayloadKey, Scalar};
use crate::conventions::Payload;

/// The file in the collection directory that lists its payload indexes.
pub const FILE: &str = "payload_indexes.json";
/// Most payload indexes one collection may declare.
pub const MAX_PAYLOAD_INDEXES: usize = 64;
const FORMAT: u32 = 1;

/// What values a payload index holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PayloadIndexKind {
    /// Strings: answers `match.value` / `match.any` with strings.
    Keyword,
    /// Numbers: answers `range` and `match` with integers.
    Integer,
    /// Numbers: answers `range`.
    Float,
}

/// One declared payload index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PayloadIndexSpec {
    /// The payload field, dotted for nested objects (`next.speed`).
    pub field: String,
    #[serde(rename = "type")]
    pub kind: PayloadIndexKind,
}

impl PayloadIndexSpec {
    pub fn key(&self) -> PayloadKey {
        PayloadKey {
            path: self.field.split('.').map(str::to_string).collect(),
        }
    }
}

#[derive(Serialize, Deserialize)]
struct IndexFile {
    format: u32,
    indexes: Vec<PayloadIndexSpec>,
}

/// The payload indexes declared in a collection directory (none when the file is absent).
pub fn load(dir: &Path) -> Result<Vec<PayloadIndexSpec>, StoreError> {
    let path = dir.join(FILE);
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(StoreError::io(&path, e)),
    };
    let f: IndexFile = serde_json::from_slice(&bytes).map_err(|e| StoreError::Corrupt {
        path: path.clone(),
        reason: format!("not a payload index list: {e}"),
    })?;
    if f.format != FORMAT {
        return Err(StoreError::Corrupt {
            path,
            reason: format!("payload index list format {} (expected {FORMAT})", f.format),
        });
    }
    Ok(f.indexes)
}

/// Replace the list (temporary file, rename, directory fsync: a crash leaves old or new).
pub fn save(dir: &Path, specs: &[PayloadIndexSpec]) -> Result<(), StoreError> {
    let json = serde_json::to_vec_pretty(&IndexFile {
        format: FORMAT,
        indexes: specs.to_vec(),
    })
    .map_err(|e| StoreError::encode("payload index list", e))?;
    write_atomic(&dir.join(FILE), &json)
}

/// One payload index built over an index generation's rows.
#[derive(Debug)]
pub struct IndexedField {
    pub kind: PayloadIndexKind,
    keywords: HashMap<String, Vec<u32>>,
    /// (value, row), sorted by value: ranges are two binary searches.
    numbers: Vec<(f64, u32)>,
}

impl IndexedField {
    /// Index `field` of the given (row, payload) pairs.
    pub fn build<'a>(
        kind: PayloadIndexKind,
        key: &PayloadKey,
        rows: impl Iterator<Item = (u32, &'a Payload)>,
    ) -> IndexedField {
        let mut f = IndexedField::new(kind);
        for (r, p) in rows {
            f.insert(key, r, p);
        }
        f.seal();
        f
    }

    /// An empty index, for [`IndexedField::insert`] and [`IndexedField::seal`].
    pub fn new(kind: PayloadIndexKind) -> IndexedField {
        IndexedField {
            kind,
            keywords: HashMap::new(),
            numbers: Vec::new(),
        }
    }

    /// Add the `key` field of row `r`'s payload; not searchable for ranges until
    /// [`IndexedField::seal`].
    pub fn insert(&mut self, key: &PayloadKey, r: u32, p: &Payload) {
        if let Some(v) = key.lookup(p) {
            self.add(r, v);
        }
    }

    /// Sort what was inserted. Stable, so a sorted prefix and a new run are merged, which keeps
    /// extending a growing memory tail cheap.
    pub fn seal(&mut self) {
        self.numbers
            .sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    }

    fn add(&mut self, r: u32, v: &serde_json::Value) {
        use serde_json::Value;
        match (self.kind, v) {
            // Every element, nested arrays included, as a payload scan matches them.
            (_, Value::Array(items)) => {
                for x in items {
                    self.add(r, x);
                }
            }
            (PayloadIndexKind::Keyword, Value::String(s)) => {
                self.keywords.entry(s.clone()).or_default().push(r);
            }
            (PayloadIndexKind::Integer | PayloadIndexKind::Float, Value::Number(n)) => {
                if let Some(x) = n.as_f64() {
                    self.numbers.push((x, r));
                }
            }
            _ => {}
        }
    }

    /// (value, row) entries the index holds.
    pub fn entries(&self) -> usize {
        self.keywords.values().map(Vec::len).sum::<usize>() + self.numbers.len()
    }

    fn number_rows(&self, lo: f64, lo_incl: bool, hi: f64, hi_incl: bool, out: &mut RowFilter) {
        let start = self
            .numbers
            .partition_point(|(x, _)| if lo_incl { *x < lo } else { *x <= lo });
        for &(x, r) in &self.numbers[start..] {
            if x > hi || (!hi_incl && x == hi) {
                break;
            }
            out.allow(r);
        }
    }

    fn scalar_rows(&self, s: &Scalar, out: &mut RowFilter) {
        match s {
            Scalar::Keyword(k) => {
                for &r in self.keywords.get(k).into_iter().flatten() {
                    out.allow(r);
                }
            }
            Scalar::Integer(i) => {
                let x = *i as f64;
                self.number_rows(x, true, x, true, out);
            }
            _ => {}
        }
    }

    /// Whether an index of this kind answers `c` (a range on a keyword index, or a string on a
    /// numeric one, it does not: payloads are read then).
    pub fn answers(kind: PayloadIndexKind, c: &Cond) -> bool {
        let fits = |s: &Scalar| {
            matches!(
                (kind, s),
                (PayloadIndexKind::Keyword, Scalar::Keyword(_))
                    | (PayloadIndexKind::Integer, Scalar::Integer(_))
            )
        };
        match c {
            Cond::Match { value, .. } => fits(value),
            Cond::MatchAny { any, .. } => any.iter().all(fits),
            Cond::Range { .. } => kind != PayloadIndexKind::Keyword,
            Cond::Group(_) | Cond::Predicate { .. } | Cond::HasId(_) => false,
        }
    }

    /// The rows (of `0..n`) that satisfy `c`, or `None` when this index cannot answer it
    /// ([`IndexedField::answers`]): the caller reads payloads then.
    pub fn rows(&self, c: &Cond, n: usize) -> Option<RowFilter> {
        if !Self::answers(self.kind, c) {
            return None;
        }
        let mut out = RowFilter::none(n);
        match c {
            Cond::Match { value, .. } => self.scalar_rows(value, &mut out),
            Cond::MatchAny { any, .. } => any.iter().for_each(|s| self.scalar_rows(s, &mut out)),
            Cond::Range { bounds, .. } => {
                let (lo, lo_incl) = match (bounds.gt, bounds.gte) {
                    (Some(a), Some(b)) if a >= b => (a, false),
                    (_, Some(b)) => (b, true),
                    (Some(a), None) => (a, false),
                    (None, None) => (f64::NEG_INFINITY, true),
                };
                let (hi, hi_incl) = match (bounds.lt, bounds.lte) {
                    (Some(a), Some(b)) if a <= b => (a, false),
                    (_, Some(b)) => (b, true),
                    (Some(a), None) => (a, false),
                    (None, None) => (f64::INFINITY, true),
                };
                self.number_rows(lo, lo_incl, hi, hi_incl, &mut out);
            }
            Cond::Group(_) | Cond::Predicate { .. } | Cond::HasId(_) => return None,
        }
        Some(out)
    }
}

/// What the payload indexes alone say about which rows pass a filter group.
enum Narrowed {
    /// Exactly these rows pass.
    Exact(RowFilter),
    /// Every row that passes is among these (some condition had no index to answer it).
    Superset(RowFilter),
    /// No index narrowed anything.
    Any,
}

/// Rows of `0..n` that may pass `g`, read from the payload indexes alone (`index_of` gives the
/// index of a dotted field, if there is one): a superset of the rows that pass, since conditions
/// no index answers keep every row; `None` when no index narrows anything. The caller still checks
/// each candidate against the whole filter, so only the rows left out are decided here.
pub fn candidate_rows<'a>(
    g: &Group,
    n: usize,
    index_of: &dyn Fn(&str) -> Option<&'a IndexedField>,
) -> Option<RowFilter> {
    match narrow_group(g, n, index_of) {
        Narrowed::Exact(f) | Narrowed::Superset(f) => Some(f),
        Narrowed::Any => None,
    }
}

fn narrow_group<'a>(
    g: &Group,
    n: usize,
    index_of: &dyn Fn(&str) -> Option<&'a IndexedField>,
) -> Narrowed {
    let mut acc: Option<RowFilter> = None;
    let mut exact = true;
    let mut meet = |f: RowFilter| match &mut acc {
        Some(a) => a.intersect_with(&f),
        None => acc = Some(f),
    };
    for c in &g.must {
        match narrow_cond(c, n, index_of) {
            Narrowed::Exact(f) => meet(f),
            Narrowed::Superset(f) => {
                meet(f);
                exact = false;
            }
            Narrowed::Any => exact = false,
        }
    }
    if !g.should.is_empty() {
        let mut any = RowFilter::none(n);
        let mut known = true;
        for c in &g.should {
            match narrow_cond(c, n, index_of) {
                Narrowed::Exact(f) => any.union_with(&f),
                Narrowed::Superset(f) => {
                    any.union_with(&f);
                    exact = false;
                }
                Narrowed::Any => {
                    known = false;
                    break;
                }
            }
        }
        if known {
            meet(any);
        } else {
            exact = false;
        }
    }
    for c in &g.must_not {
        // Only an exact answer can be turned into the rows to keep.
        match narrow_cond(c, n, index_of) {
            Narrowed::Exact(f) => meet(f.complement()),
            Narrowed::Superset(_) | Narrowed::Any => exact = false,
        }
    }
    match (acc, exact) {
        (Some(f), true) => Narrowed::Exact(f),
        (Some(f), false) => Narrowed::Superset(f),
        (None, true) => Narrowed::Exact(RowFilter::all(n)),
        (None, false) => Narrowed::Any,
    }
}

fn narrow_cond<'a>(
    c: &Cond,
    n: usize,
    index_of: &dyn Fn(&str) -> Option<&'a IndexedField>,
) -> Narrowed {
    let key = match c {
        Cond::Group(g) => return narrow_group(g, n, index_of),
        Cond::Predicate { .. } | Cond::HasId(_) => return Narrowed::Any,
        Cond::Match { key, .. } | Cond::MatchAny { key, .. } | Cond::Range { key, .. } => key,
    };
    match index_of(&key.field()).and_then(|ix| ix.rows(c, n)) {
        Some(f) => Narrowed::Exact(f),
        None => Narrowed::Any,
    }
}

/// Payload keys of `g` (as filters name them) whose conditions no index of `specs` answers: the
/// fields a filter reads from payloads.
pub fn unanswered_keys(g: &Group, specs: &[PayloadIndexSpec]) -> BTreeSet<String> {
    fn walk(g: &Group, specs: &[PayloadIndexSpec], out: &mut BTreeSet<String>) {
        for c in g.must.iter().chain(&g.should).chain(&g.must_not) {
            match c {
                Cond::Group(g) => walk(g, specs, out),
                Cond::Predicate { .. } | Cond::HasId(_) => {}
                Cond::Match { key, .. } | Cond::MatchAny { key, .. } | Cond::Range { key, .. } => {
                    let field = key.field();
                    if !specs
                        .iter()
                        .any(|sp| sp.field == field && IndexedField::answers(sp.kind, c))
                    {
                        out.insert(key.key());
                    }
                }
            }
        }
    }
    let mut out = BTreeSet::new();
    walk(g, specs, &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::super::filter::Bounds;
    use super::*;
    use crate::conventions::parse_payload;

    #[test]
    fn answers_what_a_payload_scan_answers() {
        let payloads: Vec<Payload> = (0..50)
            .map(|i| {
                parse_payload(&format!(
                    r#"{{"n": {i}, "w": "{}", "tags": ["t{}", ["all"]]}}"#,
                    if i % 3 == 0 { "rain" } else { "sun" },
                    i % 5
                ))
            })
            .collect();
        let rows = || payloads.iter().enumerate().map(|(i, p)| (i as u32, p));
        let key = |k: &str| PayloadKey {
            path: vec![k.to_string()],
        };
        let ints = IndexedField::build(PayloadIndexKind::Integer, &key("n"), rows());
        let words = IndexedField::build(PayloadIndexKind::Keyword, &key("w"), rows());
        let tags = IndexedField::build(PayloadIndexKind::Keyword, &key("tags"), rows());
        let conds = [
            (
                &ints,
                Cond::Range {
                    key: key("n"),
                    bounds: Bounds {
                        gt: Some(10.0),
                        lte: Some(20.0),
                        ..Bounds::default()
                    },
                },
            ),
            (
                &ints,
                Cond::Match {
                    key: key("n"),
                    value: Scalar::Integer(7),
                },
            ),
            (
                &words,
                Cond::Match {
                    key: key("w"),
                    value: Scalar::Keyword("rain".into()),
                },
            ),
            (
                &tags,
                Cond::MatchAny {
                    key: key("tags"),
                    any: vec![Scalar::Keyword("t1".into()), Scalar::Keyword("t4".into())],
                },
            ),
            // An element of a nested array, as the scan finds it.
            (
                &tags,
                Cond::Match {
                    key: key("tags"),
                    value: Scalar::Keyword("all".into()),
                },
            ),
        ];
        for (ix, c) in &conds {
            let got: Vec<u32> = ix
                .rows(c, 50)
                .map(|f| f.iter().collect())
                .unwrap_or_default();
            let want: Vec<u32> = (0..50u32)
                .filter(|&i| {
                    let g = super::super::filter::Group {
                        must: vec![c.clone()],
                        ..Default::default()
                    };
                    let exp = safeauto_storage::Experience {
                        id: i.to_string(),
                        vectors: Default::default(),
                        predicates: vec![],
                        text: None,
                        text_embedding: None,
                        payload: serde_json::to_string(&payloads[i as usize]).unwrap_or_default(),
                    };
                    let row = safeauto_storage::RowRef::Mem(&exp, 1);
                    g.matches_view(&mut super::super::filter::RowView::new(&row), None)
                })
                .collect();
            assert!(!want.is_empty(), "{c:?}");
            assert_eq!(got, want, "{c:?}");
        }
        let range = Cond::Range {
            key: key("w"),
            bounds: Bounds {
                gt: Some(1.0),
                ..Bounds::default()
            },
        };
        assert!(words.rows(&range, 50).is_none());
    }

    /// What the indexes alone can say: exact where every condition is indexed, a superset where
    /// one is not, and nothing from a `must_not` whose answer is only a superset.
    #[test]
    fn candidate_rows_keep_every_row_that_may_pass() {
        let payloads: Vec<Payload> = (0..40)
            .map(|i| {
                parse_payload(&format!(
                    r#"{{"n": {i}, "w": "{}"}}"#,
                    if i % 4 == 0 { "rain" } else { "sun" }
                ))
            })
            .collect();
        let key = |k: &str| PayloadKey {
            path: vec![k.to_string()],
        };
        let rows = || payloads.iter().enumerate().map(|(i, p)| (i as u32, p));
        let n = IndexedField::build(PayloadIndexKind::Integer, &key("n"), rows());
        let w = IndexedField::build(PayloadIndexKind::Keyword, &key("w"), rows());
        let index_of = |f: &str| match f {
            "n" => Some(&n),
            "w" => Some(&w),
            _ => None,
        };
        let rain = Cond::Match {
            key: key("w"),
            value: Scalar::Keyword("rain".into()),
        };
        let above_10 = Cond::Range {
            key: key("n"),
            bounds: Bounds {
                gt: Some(10.0),
                ..Bounds::default()
            },
        };
        let pred = Cond::Predicate {
            name: "StopSign".into(),
            bits: vec![1],
        };
        let got =
            |g: Group| candidate_rows(&g, 40, &index_of).map(|f| f.iter().collect::<Vec<_>>());
        // rain and not above 10: exactly 0, 4, 8.
        assert_eq!(
            got(Group {
                must: vec![rain.clone()],
                must_not: vec![above_10.clone()],
                ..Group::default()
            }),
            Some(vec![0, 4, 8])
        );
        // An unindexed condition beside an indexed one: the indexed one still narrows.
        let g = Group {
            must: vec![rain.clone(), pred.clone()],
            ..Group::default()
        };
        assert_eq!(got(g).map(|v| v.len()), Some(10));
        // `must_not` of that group is not the complement of a superset: nothing is ruled out.
        let g = Group {
            must_not: vec![Cond::Group(Group {
                must: vec![rain.clone(), pred.clone()],
                ..Group::default()
            })],
            ..Group::default()
        };
        assert_eq!(got(g), None);
        // `should` with one unindexed branch rules nothing out; with all indexed, the union.
        let g = Group {
            should: vec![rain.clone(), pred],
            ..Group::default()
        };
        assert_eq!(got(g), None);
        let g = Group {
            should: vec![rain, above_10],
            ..Group::default()
        };
        assert_eq!(got(g).map(|v| v.len()), Some(10 + 29 - 7));
        // A field without an index narrows nothing.
        let g = Group {
            must: vec![Cond::Match {
                key: key("other"),
                value: Scalar::Keyword("x".into()),
            }],
            ..Group::default()
        };
        assert_eq!(got(g), None);
    }

    #[test]
    fn list_round_trips_through_the_file() {
        let dir = tempfile::tempdir().unwrap();
        assert!(load(dir.path()).unwrap().is_empty());
        let specs = vec![PayloadIndexSpec {
            field: "video_id".into(),
            kind: PayloadIndexKind::Keyword,
        }];
        save(dir.path(), &specs).unwrap();
        assert_eq!(load(dir.path()).unwrap(), specs);
        std::fs::write(dir.path().join(FILE), b"{").unwrap();
        assert!(load(dir.path()).is_err());
    }
}
