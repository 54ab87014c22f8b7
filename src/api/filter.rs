//! The general filter of a query as sent (`must`, `should`, `must_not` lists of conditions, in
//! Qdrant's shape) and its conversion into the collection layer's typed filter tree.

use std::collections::HashSet;
use std::fmt;

use serde::de::{self, Visitor};
use serde::{Deserialize, Deserializer};

use safeauto_collection::search::filter::{Bounds, Cond, Group, PayloadKey, Scalar};
use safeauto_storage::experience::predicate_bits;
use safeauto_storage::{FieldError, Schema};

/// Deepest nesting of boolean groups (the filter itself is depth 1).
pub const MAX_FILTER_DEPTH: usize = 8;
/// Most conditions in one filter, nested ones included.
pub const MAX_FILTER_CONDITIONS: usize = 256;
/// Most values in one `match.any`.
pub const MAX_MATCH_ANY: usize = 1_024;
/// Most ids in one `has_id`.
pub const MAX_HAS_ID: usize = 10_000;
/// Longest payload path in a `key` (segments after `payload.`).
const MAX_KEY_SEGMENTS: usize = 16;

/// One condition: exactly one of `key` + `match`, `key` + `range`, `predicate`, `has_id`, or a
/// nested group (`must` / `should` / `must_not`).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConditionBody {
    /// `payload.<field>`, dotted for nested objects.
    pub key: Option<String>,
    #[serde(rename = "match")]
    pub matches: Option<MatchBody>,
    pub range: Option<RangeBody>,
    pub predicate: Option<String>,
    pub has_id: Option<Vec<String>>,
    pub must: Option<Vec<ConditionBody>>,
    pub should: Option<Vec<ConditionBody>>,
    pub must_not: Option<Vec<ConditionBody>>,
}

/// `{"value": v}` or `{"any": [v, ...]}`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MatchBody {
    pub value: Option<MatchValue>,
    pub any: Option<Vec<MatchValue>>,
}

/// Bounds on a numeric payload field.
#[derive(Debug, Clone, Copy, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RangeBody {
    pub gt: Option<f64>,
    pub gte: Option<f64>,
    pub lt: Option<f64>,
    pub lte: Option<f64>,
}

/// A match value: a string, an integer or a boolean.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchValue(pub Scalar);

impl<'de> Deserialize<'de> for MatchValue {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl Visitor<'_> for V {
            type Value = MatchValue;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a string, an integer or a boolean (compare other numbers with range)")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<MatchValue, E> {
                Ok(MatchValue(Scalar::Keyword(v.to_string())))
            }
            fn visit_string<E: de::Error>(self, v: String) -> Result<MatchValue, E> {
                Ok(MatchValue(Scalar::Keyword(v)))
            }
            fn visit_bool<E: de::Error>(self, v: bool) -> Result<MatchValue, E> {
                Ok(MatchValue(Scalar::Bool(v)))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<MatchValue, E> {
                Ok(MatchValue(Scalar::Integer(v)))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<MatchValue, E> {
                i64::try_from(v)
                    .map(|i| MatchValue(Scalar::Integer(i)))
                    .map_err(|_| E::invalid_value(de::Unexpected::Unsigned(v), &self))
            }
        }
        d.deserialize_any(V)
    }
}

/// The `must`, `should`, `must_not` lists of a filter or a nested group.
#[derive(Debug, Clone, Copy, Default)]
pub struct GroupBody<'a> {
    pub must: Option<&'a [ConditionBody]>,
    pub should: Option<&'a [ConditionBody]>,
    pub must_not: Option<&'a [ConditionBody]>,
}

impl<'a> GroupBody<'a> {
    pub fn is_given(&self) -> bool {
        self.must.is_some() || self.should.is_some() || self.must_not.is_some()
    }

    fn of(c: &'a ConditionBody) -> GroupBody<'a> {
        GroupBody {
            must: c.must.as_deref(),
            should: c.should.as_deref(),
            must_not: c.must_not.as_deref(),
        }
    }
}

struct Ctx<'a> {
    schema: &'a Schema,
    conditions: usize,
}

/// Check a filter's `must`/`should`/`must_not` against the schema and the limits; `at` is the
/// filter's JSON path (`filter`, `queries[3].filter`). `None` when none of the lists is given.
pub fn convert(g: GroupBody<'_>, at: &str, schema: &Schema) -> Result<Option<Group>, FieldError> {
    if !g.is_given() {
        return Ok(None);
    }
    let mut ctx = Ctx {
        schema,
        conditions: 0,
    };
    group(g, at, 1, &mut ctx).map(Some)
}

fn group(g: GroupBody<'_>, at: &str, depth: usize, ctx: &mut Ctx<'_>) -> Result<Group, FieldError> {
    if depth > MAX_FILTER_DEPTH {
        return Err(FieldError::new(
            "too_deep",
            at,
            format!("filter groups nest at most {MAX_FILTER_DEPTH} deep"),
        ));
    }
    let mut list = |name: &str, items: Option<&[ConditionBody]>| {
        let mut out = Vec::new();
        for (i, c) in items.unwrap_or_default().iter().enumerate() {
            let path = format!("{at}.{name}[{i}]");
            ctx.conditions += 1;
            if ctx.conditions > MAX_FILTER_CONDITIONS {
                return Err(FieldError::new(
                    "too_many",
                    path,
                    format!("a filter holds at most {MAX_FILTER_CONDITIONS} conditions"),
                ));
            }
            out.push(cond(c, &path, depth, ctx)?);
        }
        Ok(out)
    };
    Ok(Group {
        must: list("must", g.must)?,
        should: list("should", g.should)?,
        must_not: list("must_not", g.must_not)?,
    })
}

fn cond(c: &ConditionBody, at: &str, depth: usize, ctx: &mut Ctx<'_>) -> Result<Cond, FieldError> {
    let nested = GroupBody::of(c);
    let kinds = [
        c.matches.is_some(),
        c.range.is_some(),
        c.predicate.is_some(),
        c.has_id.is_some(),
        nested.is_given(),
    ];
    match kinds.iter().filter(|k| **k).count() {
        0 => {
            return Err(FieldError::new(
                "invalid_value",
                at,
                "a condition needs one of key + match, key + range, predicate, has_id, or must / should / must_not",
            ))
        }
        1 => {}
        _ => {
            return Err(FieldError::new(
                "invalid_value",
                at,
                "a condition is one of key + match, key + range, predicate, has_id, or a group: several given",
            ))
        }
    }
    let field = |f: &str| format!("{at}.{f}");
    let needs_key = c.matches.is_some() || c.range.is_some();
    if !needs_key && c.key.is_some() {
        return Err(FieldError::new(
            "invalid_value",
            field("key"),
            "key goes with match or range only",
        ));
    }
    if nested.is_given() {
        return group(nested, at, depth + 1, ctx).map(Cond::Group);
    }
    if let Some(name) = &c.predicate {
        let bits = predicate_bits(std::slice::from_ref(name), &field("predicate"), ctx.schema)
            .map_err(|mut e| {
                e.field = field("predicate");
                e
            })?;
        return Ok(Cond::Predicate {
            name: name.clone(),
            bits,
        });
    }
    if let Some(ids) = &c.has_id {
        if ids.len() > MAX_HAS_ID {
            return Err(FieldError::new(
                "too_many",
                field("has_id"),
                format!("{} ids; at most {MAX_HAS_ID}", ids.len()),
            ));
        }
        return Ok(Cond::HasId(ids.iter().cloned().collect::<HashSet<_>>()));
    }
    let key = payload_key(c.key.as_deref(), &field("key"))?;
    if let Some(m) = &c.matches {
        return match (&m.value, &m.any) {
            (Some(v), None) => Ok(Cond::Match {
                key,
                value: v.0.clone(),
            }),
            (None, Some(any)) => {
                if any.len() > MAX_MATCH_ANY {
                    return Err(FieldError::new(
                        "too_many",
                        format!("{at}.match.any"),
                        format!("{} values; at most {MAX_MATCH_ANY}", any.len()),
                    ));
                }
                Ok(Cond::MatchAny {
                    key,
                    any: any.iter().map(|v| v.0.clone()).collect(),
                })
            }
            _ => Err(FieldError::new(
                "invalid_value",
                field("match"),
                "match takes exactly one of value or any",
            )),
        };
    }
    // Exactly one kind was given and it is neither of the others: a range.
    let r = c.range.unwrap_or_default();
    let bounds = Bounds {
        gt: r.gt,
        gte: r.gte,
        lt: r.lt,
        lte: r.lte,
    };
    if bounds == Bounds::default() {
        return Err(FieldError::new(
            "invalid_value",
            field("range"),
            "a range needs at least one of gt, gte, lt, lte",
        ));
    }
    if bounds.is_empty() {
        return Err(FieldError::new(
            "invalid_value",
            field("range"),
            "the range is empty: no number satisfies it",
        ));
    }
    Ok(Cond::Range { key, bounds })
}

/// `payload.a.b` -> the path `["a", "b"]`.
fn payload_key(key: Option<&str>, at: &str) -> Result<PayloadKey, FieldError> {
    let Some(key) = key else {
        return Err(FieldError::new(
            "missing_field",
            at,
            "match and range need a key (payload.<field>)",
        ));
    };
    let path: Vec<String> = key
        .strip_prefix("payload.")
        .map(|rest| rest.split('.').map(str::to_string).collect())
        .unwrap_or_default();
    if path.is_empty() || path.len() > MAX_KEY_SEGMENTS || path.iter().any(String::is_empty) {
        return Err(FieldError::new(
            "invalid_value",
            at,
            format!(
                "expected payload.<field> (dotted for nested fields, at most {MAX_KEY_SEGMENTS} deep), got {key:?}"
            ),
        ));
    }
    Ok(PayloadKey { path })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn parse(v: serde_json::Value) -> Result<Option<Group>, FieldError> {
        let schema = Schema::builtin("bddx").expect("builtin schema");
        let must: Vec<ConditionBody> = serde_json::from_value(v).expect("conditions");
        convert(
            GroupBody {
                must: Some(&must),
                ..GroupBody::default()
            },
            "filter",
            &schema,
        )
    }

    #[test]
    fn each_condition_kind_converts() {
        let g = parse(json!([
            {"key": "payload.weather", "match": {"value": "rain"}},
            {"key": "payload.n", "match": {"any": [1, 2]}},
            {"key": "payload.next.speed", "range": {"gte": 1.5}},
            {"predicate": "SolidRedLight"},
            {"has_id": ["a"]},
            {"should": [{"key": "payload.b", "match": {"value": true}}]}
        ]))
        .unwrap()
        .unwrap();
        assert_eq!(g.must.len(), 6);
        assert!(matches!(&g.must[2], Cond::Range { key, .. } if key.path == ["next", "speed"]));
        assert!(matches!(&g.must[5], Cond::Group(n) if n.should.len() == 1));
    }

    #[test]
    fn bad_conditions_name_their_field() {
        let field = |v| parse(v).unwrap_err().field;
        assert_eq!(field(json!([{}])), "filter.must[0]");
        assert_eq!(
            field(json!([{"predicate": "Nope"}])),
            "filter.must[0].predicate"
        );
        assert_eq!(
            field(json!([{"has_id": ["a"]}, {"key": "weather", "match": {"value": 1}}])),
            "filter.must[1].key"
        );
        assert_eq!(
            field(json!([{"key": "payload.x", "range": {}}])),
            "filter.must[0].range"
        );
        assert_eq!(
            field(json!([{"key": "payload.x", "range": {"gt": 3, "lt": 2}}])),
            "filter.must[0].range"
        );
        assert_eq!(
            field(json!([{"match": {"value": 1}}])),
            "filter.must[0].key"
        );
        assert_eq!(
            field(json!([{"key": "payload.x", "match": {}}])),
            "filter.must[0].match"
        );
        assert_eq!(
            field(json!([{"predicate": "Stop", "has_id": []}])),
            "filter.must[0]"
        );
        let mut deep = json!({"key": "payload.x", "match": {"value": 1}});
        for _ in 0..MAX_FILTER_DEPTH {
            deep = json!({ "must": [deep] });
        }
        assert!(field(json!([deep])).starts_with("filter.must[0]"));
        let many: Vec<_> = (0..=MAX_FILTER_CONDITIONS)
            .map(|_| json!({"has_id": ["a"]}))
            .collect();
        assert_eq!(
            field(json!(many)),
            format!("filter.must[{MAX_FILTER_CONDITIONS}]")
        );
    }
}
