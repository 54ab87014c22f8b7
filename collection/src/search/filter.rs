//! The general filter of a query: boolean groups (`must`, `should`, `must_not`) of conditions on
//! payload fields, predicates and ids, evaluated either row by row (the unindexed tail, scans,
//! single stored rows) or as a row bitset over an index generation (graph traversal and the
//! exact fallback; `collection::filter_rows`), where conditions on fields with a payload index
//! are answered by the index.

use std::collections::{BTreeSet, HashSet};

use serde_json::Value;

use safeauto_storage::RowRef;

use super::Filter;
use crate::conventions::{parse_payload, Payload};

/// A value a payload field is compared with (`match.value`, `match.any`).
#[derive(Debug, Clone, PartialEq)]
pub enum Scalar {
    Keyword(String),
    Integer(i64),
    Bool(bool),
}

impl Scalar {
    /// Whether a payload value (or, for an array, any of its elements) equals this one.
    /// Integers compare by value, so `3` matches a stored `3.0`.
    fn matches(&self, v: &Value) -> bool {
        if let Value::Array(items) = v {
            return items.iter().any(|x| self.matches(x));
        }
        match (self, v) {
            (Scalar::Keyword(s), Value::String(x)) => s == x,
            (Scalar::Integer(i), Value::Number(n)) => {
                n.as_i64() == Some(*i) || n.as_f64() == Some(*i as f64)
            }
            (Scalar::Bool(b), Value::Bool(x)) => b == x,
            _ => false,
        }
    }
}

/// Numeric bounds; at least one is set and the interval is not empty (checked at the edge).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Bounds {
    pub gt: Option<f64>,
    pub gte: Option<f64>,
    pub lt: Option<f64>,
    pub lte: Option<f64>,
}

impl Bounds {
    pub fn contains(&self, x: f64) -> bool {
        self.gt.is_none_or(|b| x > b)
            && self.gte.is_none_or(|b| x >= b)
            && self.lt.is_none_or(|b| x < b)
            && self.lte.is_none_or(|b| x <= b)
    }

    /// True when no number can satisfy the bounds (`gt: 5, lt: 3`, `gt: 1, lte: 1`).
    pub fn is_empty(&self) -> bool {
        let lo = match (self.gt, self.gte) {
            (Some(a), Some(b)) if a >= b => Some((a, true)),
            (_, Some(b)) => Some((b, false)),
            (Some(a), None) => Some((a, true)),
            (None, None) => None,
        };
        let hi = match (self.lt, self.lte) {
            (Some(a), Some(b)) if a <= b => Some((a, true)),
            (_, Some(b)) => Some((b, false)),
            (Some(a), None) => Some((a, true)),
            (None, None) => None,
        };
        match (lo, hi) {
            (Some((l, lo_open)), Some((h, hi_open))) => l > h || (l == h && (lo_open || hi_open)),
            _ => false,
        }
    }

    fn matches(&self, v: &Value) -> bool {
        match v {
            Value::Array(items) => items.iter().any(|x| self.matches(x)),
            Value::Number(n) => n.as_f64().is_some_and(|x| self.contains(x)),
            _ => false,
        }
    }
}

/// A payload field addressed by its path (`payload.next.speed` is `["next", "speed"]`).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct PayloadKey {
    pub path: Vec<String>,
}

impl PayloadKey {
    /// The field as payload indexes name it (`next.speed`).
    pub fn field(&self) -> String {
        self.path.join(".")
    }

    /// The key as filters name it (`payload.next.speed`).
    pub fn key(&self) -> String {
        format!("payload.{}", self.field())
    }

    pub fn lookup<'a>(&self, payload: &'a Payload) -> Option<&'a Value> {
        let (first, rest) = self.path.split_first()?;
        let mut v = payload.get(first)?;
        for p in rest {
            v = v.as_object()?.get(p)?;
        }
        Some(v)
    }
}

/// One condition of a filter.
#[derive(Debug, Clone, PartialEq)]
pub enum Cond {
    /// The field equals the value (an array field: one of its elements does).
    Match { key: PayloadKey, value: Scalar },
    /// The field equals one of the values.
    MatchAny { key: PayloadKey, any: Vec<Scalar> },
    /// The field is a number within the bounds.
    Range { key: PayloadKey, bounds: Bounds },
    /// The experience has the predicate (its bit mask, as the schema lays predicates out).
    Predicate { name: String, bits: Vec<u64> },
    /// The experience's id is one of these.
    HasId(HashSet<String>),
    /// A nested boolean group.
    Group(Group),
}

/// `must` (all), `should` (at least one, when any is given), `must_not` (none).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Group {
    pub must: Vec<Cond>,
    pub should: Vec<Cond>,
    pub must_not: Vec<Cond>,
}

/// One row as a condition sees it; its payload is parsed on first use only.
pub(crate) struct RowView<'a> {
    pub id: &'a str,
    pub predicates: &'a [u64],
    payload_text: &'a str,
    parsed: Option<Payload>,
}

impl<'a> RowView<'a> {
    pub(crate) fn new(row: &'a RowRef<'_>) -> RowView<'a> {
        RowView {
            id: row.id(),
            predicates: row.predicates(),
            payload_text: row.payload(),
            parsed: None,
        }
    }

    fn payload(&mut self) -> &Payload {
        let text = self.payload_text;
        self.parsed.get_or_insert_with(|| parse_payload(text))
    }
}

fn has_bits(row: &[u64], need: &[u64]) -> bool {
    need.iter()
        .enumerate()
        .all(|(i, w)| row.get(i).copied().unwrap_or(0) & w == *w)
}

impl Cond {
    pub(crate) fn matches(&self, row: &mut RowView<'_>, parsed: Option<&Payload>) -> bool {
        let field = |row: &mut RowView<'_>, key: &PayloadKey, f: &dyn Fn(&Value) -> bool| {
            let p = match parsed {
                Some(p) => p,
                None => row.payload(),
            };
            key.lookup(p).is_some_and(f)
        };
        match self {
            Cond::Match { key, value } => field(row, key, &|v| value.matches(v)),
            Cond::MatchAny { key, any } => field(row, key, &|v| any.iter().any(|s| s.matches(v))),
            Cond::Range { key, bounds } => field(row, key, &|v| bounds.matches(v)),
            Cond::Predicate { bits, .. } => has_bits(row.predicates, bits),
            Cond::HasId(ids) => ids.contains(row.id),
            Cond::Group(g) => g.matches_view(row, parsed),
        }
    }

    fn visit_keys<'a>(&'a self, out: &mut BTreeSet<&'a PayloadKey>) {
        match self {
            Cond::Match { key, .. } | Cond::MatchAny { key, .. } | Cond::Range { key, .. } => {
                out.insert(key);
            }
            Cond::Group(g) => g.visit_keys(out),
            Cond::Predicate { .. } | Cond::HasId(_) => {}
        }
    }
}

impl Group {
    pub fn is_empty(&self) -> bool {
        self.must.is_empty() && self.should.is_empty() && self.must_not.is_empty()
    }

    /// Whether the row passes; `parsed` is its payload when the caller has parsed it already.
    pub(crate) fn matches_view(&self, row: &mut RowView<'_>, parsed: Option<&Payload>) -> bool {
        self.must.iter().all(|c| c.matches(row, parsed))
            && (self.should.is_empty() || self.should.iter().any(|c| c.matches(row, parsed)))
            && !self.must_not.iter().any(|c| c.matches(row, parsed))
    }

    /// Payload fields the group compares, as filters name them (`payload.weather`).
    pub fn keys(&self) -> BTreeSet<String> {
        let mut out = BTreeSet::new();
        self.visit_keys(&mut out);
        out.into_iter().map(PayloadKey::key).collect()
    }

    fn visit_keys<'a>(&'a self, out: &mut BTreeSet<&'a PayloadKey>) {
        for c in self.must.iter().chain(&self.should).chain(&self.must_not) {
            c.visit_keys(out);
        }
    }
}

impl Filter {
    /// Whether one stored row passes every part of the filter: `exclude_ids`, `must_have`,
    /// `exclude_payload` and the general `must`/`should`/`must_not` group. The one entry point
    /// for code that walks rows itself (scroll, count, delete by filter).
    pub fn matches(&self, row: &RowRef<'_>) -> bool {
        let mut view = RowView::new(row);
        if self.exclude_ids.iter().any(|id| id == view.id) {
            return false;
        }
        if let Some(m) = &self.must_have {
            if !has_bits(view.predicates, m) {
                return false;
            }
        }
        if !self.exclude_payload.is_empty() {
            let p = view.payload();
            if self
                .exclude_payload
                .iter()
                .any(|(f, v)| p.get(f) == Some(v))
            {
                return false;
            }
        }
        self.cond
            .as_ref()
            .is_none_or(|g| g.matches_view(&mut view, None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn key(k: &str) -> PayloadKey {
        PayloadKey {
            path: k.split('.').map(str::to_string).collect(),
        }
    }

    #[test]
    fn scalars_match_values_and_array_elements() {
        let kw = Scalar::Keyword("rain".into());
        assert!(kw.matches(&json!("rain")));
        assert!(kw.matches(&json!(["sun", "rain"])));
        assert!(!kw.matches(&json!("Rain")));
        assert!(Scalar::Integer(3).matches(&json!(3.0)));
        assert!(!Scalar::Integer(3).matches(&json!("3")));
        assert!(Scalar::Bool(true).matches(&json!(true)));
    }

    #[test]
    fn bounds_contain_and_emptiness() {
        let b = Bounds {
            gte: Some(1.0),
            lt: Some(2.0),
            ..Bounds::default()
        };
        assert!(b.contains(1.0) && b.contains(1.5) && !b.contains(2.0));
        assert!(!b.is_empty());
        let e = |gt, gte, lt, lte| Bounds { gt, gte, lt, lte }.is_empty();
        assert!(e(Some(5.0), None, Some(3.0), None));
        assert!(e(Some(1.0), None, None, Some(1.0)));
        assert!(!e(None, Some(1.0), None, Some(1.0)));
        assert!(e(None, Some(1.0), Some(1.0), None));
        assert!(!e(None, None, None, None));
    }

    #[test]
    fn groups_combine_like_qdrant() {
        let payload = parse_payload(r#"{"weather": "rain", "next": {"speed": 4.5}, "n": 7}"#);
        let rain = Cond::Match {
            key: key("weather"),
            value: Scalar::Keyword("rain".into()),
        };
        let fast = Cond::Range {
            key: key("next.speed"),
            bounds: Bounds {
                gt: Some(5.0),
                ..Bounds::default()
            },
        };
        let seven = Cond::MatchAny {
            key: key("n"),
            any: vec![Scalar::Integer(1), Scalar::Integer(7)],
        };
        let eval = |g: &Group| {
            let exp = safeauto_storage::Experience {
                id: "a".into(),
                vectors: Default::default(),
                predicates: vec![],
                text: None,
                text_embedding: None,
                payload: serde_json::to_string(&payload).unwrap_or_default(),
            };
            let row = RowRef::Mem(&exp, 1);
            g.matches_view(&mut RowView::new(&row), None)
        };
        let g = |must: Vec<Cond>, should: Vec<Cond>, must_not: Vec<Cond>| Group {
            must,
            should,
            must_not,
        };
        assert!(eval(&g(vec![rain.clone(), seven.clone()], vec![], vec![])));
        assert!(!eval(&g(vec![rain.clone(), fast.clone()], vec![], vec![])));
        assert!(eval(&g(vec![], vec![fast.clone(), seven.clone()], vec![])));
        assert!(!eval(&g(vec![], vec![], vec![rain.clone()])));
        assert!(eval(&g(vec![], vec![], vec![fast.clone()])));
        let nested = Cond::Group(g(vec![], vec![fast.clone()], vec![]));
        assert!(!eval(&g(
            vec![rain.clone(), nested.clone()],
            vec![],
            vec![]
        )));
        assert!(eval(&g(vec![rain], vec![], vec![nested])));
        let ids = Cond::HasId(["a".to_string()].into_iter().collect());
        assert!(eval(&g(vec![ids], vec![], vec![])));
    }

    #[test]
    fn filter_matches_checks_every_part() {
        let exp = safeauto_storage::Experience {
            id: "a".into(),
            vectors: Default::default(),
            predicates: vec![0b101],
            text: None,
            text_embedding: None,
            payload: r#"{"video_id": "v1", "n": 4}"#.into(),
        };
        let row = RowRef::Mem(&exp, 1);
        let f = |edit: &dyn Fn(&mut Filter)| {
            let mut f = Filter::default();
            edit(&mut f);
            f.matches(&row)
        };
        assert!(f(&|_| {}));
        assert!(!f(&|f| f.exclude_ids = vec!["a".into()]));
        assert!(f(&|f| f.must_have = Some(vec![0b100])));
        assert!(!f(&|f| f.must_have = Some(vec![0b010])));
        assert!(!f(
            &|f| f.exclude_payload = vec![("video_id".into(), json!("v1"))]
        ));
        let n_is = |i| {
            Some(Group {
                must: vec![Cond::Match {
                    key: key("n"),
                    value: Scalar::Integer(i),
                }],
                ..Group::default()
            })
        };
        assert!(f(&|f| f.cond = n_is(4)));
        assert!(!f(&|f| f.cond = n_is(5)));
        let bit0 = Cond::Predicate {
            name: "p0".into(),
            bits: vec![0b1],
        };
        assert!(!f(&|f| f.cond = Some(Group {
            must_not: vec![bit0.clone()],
            ..Group::default()
        })));
    }
}
