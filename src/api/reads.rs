//! Reads by id and by filter (`POST .../experiences/get`, `/scroll`, `/count`, `/delete`): their
//! bodies and answers.

use serde::{Deserialize, Serialize};

use safeauto_collection::embedded::{
    DeleteSelector, GetMany, Projection, ScrollPage, ScrollRequest,
};
use safeauto_collection::Filter;
use safeauto_storage::experience::check_id;
use safeauto_storage::{FieldError, Schema};

use super::collections::ExperienceOut;
use super::decode::{self, int_or, IntParam};
use super::query::FilterBody;

/// Most ids one `get` or `delete` names.
pub const MAX_READ_IDS: usize = 10_000;
/// Most experiences on one scroll page.
pub const MAX_SCROLL_LIMIT: u64 = 10_000;
/// A scroll page's size when the body names none.
pub const DEFAULT_SCROLL_LIMIT: u64 = 100;

/// `POST .../experiences/get`.
#[derive(Debug, Clone, Default, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GetBody {
    /// 1..=10,000 distinct ids.
    #[schema(min_items = 1, max_items = 10000)]
    pub ids: Option<Vec<String>>,
    /// Return the payload and text (default true).
    pub with_payload: Option<bool>,
    /// Return the modality vectors and the text embedding (default false).
    pub with_vectors: Option<bool>,
}

/// `POST .../experiences/scroll`.
#[derive(Debug, Clone, Default, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ScrollBody {
    #[schema(value_type = Option<crate::api::doc_schemas::Filter>)]
    pub filter: Option<FilterBody>,
    /// Experiences per page, 1..=10,000 (default 100).
    #[schema(value_type = Option<u64>, minimum = 1, maximum = 10000)]
    pub limit: Option<IntParam>,
    /// The `next_offset` of the previous page; absent or null for the first.
    pub offset: Option<String>,
    pub with_payload: Option<bool>,
    pub with_vectors: Option<bool>,
}

/// `POST .../experiences/count`.
#[derive(Debug, Clone, Default, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CountBody {
    /// Absent: count every live experience.
    #[schema(value_type = Option<crate::api::doc_schemas::Filter>)]
    pub filter: Option<FilterBody>,
}

/// `POST .../experiences/delete`: `ids` or `filter`, not both.
#[derive(Debug, Clone, Default, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DeleteBody {
    #[schema(min_items = 1, max_items = 10000)]
    pub ids: Option<Vec<String>>,
    /// Not empty: an empty filter would select everything.
    #[schema(value_type = Option<crate::api::doc_schemas::Filter>)]
    pub filter: Option<FilterBody>,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct GetResponse {
    /// In the ingest format (id, one field per modality, predicates, text, payload).
    #[schema(value_type = Vec<Object>)]
    pub experiences: Vec<ExperienceOut>,
    /// The ids asked for that are not in the collection.
    pub missing: Vec<String>,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ScrollResponse {
    #[schema(value_type = Vec<Object>)]
    pub experiences: Vec<ExperienceOut>,
    /// Send it back as `offset` for the next page; null once the scroll is done.
    pub next_offset: Option<String>,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct CountResponse {
    pub count: usize,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct DeleteResponse {
    pub deleted: usize,
}

fn projection(with_payload: Option<bool>, with_vectors: Option<bool>) -> Projection {
    Projection {
        payload: with_payload.unwrap_or(true),
        vectors: with_vectors.unwrap_or(false),
    }
}

/// 1..=[`MAX_READ_IDS`] valid ids, each once.
fn check_ids(ids: Option<Vec<String>>) -> Result<Vec<String>, FieldError> {
    let ids = ids.ok_or_else(|| FieldError::new("missing_field", "ids", "a list of ids"))?;
    if ids.is_empty() {
        return Err(FieldError::new(
            "invalid_value",
            "ids",
            "name at least one id",
        ));
    }
    if ids.len() > MAX_READ_IDS {
        return Err(FieldError::new(
            "too_many",
            "ids",
            format!("{} entries; at most {MAX_READ_IDS}", ids.len()),
        ));
    }
    let mut seen = std::collections::HashMap::with_capacity(ids.len());
    for (i, id) in ids.iter().enumerate() {
        check_id(id, &format!("ids[{i}]"))?;
        if let Some(first) = seen.insert(id.as_str(), i) {
            return Err(FieldError::new(
                "duplicate_id",
                format!("ids[{i}]"),
                format!("id {id:?} is at ids[{first}] and ids[{i}]; name each id once"),
            ));
        }
    }
    Ok(ids)
}

fn filter_of(f: Option<FilterBody>, schema: &Schema) -> Result<Filter, FieldError> {
    Ok(f.map(|f| f.into_filter(schema, "filter"))
        .transpose()?
        .unwrap_or_default())
}

/// The ids and projection of a `get` body.
pub fn parse_get(bytes: &[u8]) -> Result<(Vec<String>, Projection), FieldError> {
    let b: GetBody = decode::object(bytes)?;
    let p = projection(b.with_payload, b.with_vectors);
    Ok((check_ids(b.ids)?, p))
}

/// A scroll page request; a malformed `offset` is refused naming it.
pub fn parse_scroll(bytes: &[u8], schema: &Schema) -> Result<ScrollRequest, FieldError> {
    let b: ScrollBody = decode::object(bytes)?;
    let limit = int_or(&b.limit, "limit", DEFAULT_SCROLL_LIMIT, 1, MAX_SCROLL_LIMIT)? as usize;
    if let Some(o) = &b.offset {
        check_id(o, "offset").map_err(|e| {
            FieldError::new(
                "invalid_offset",
                "offset",
                format!(
                    "{}: an offset is the next_offset of the previous page (an experience id)",
                    e.message
                ),
            )
        })?;
    }
    Ok(ScrollRequest {
        filter: filter_of(b.filter, schema)?,
        limit,
        offset: b.offset,
        projection: projection(b.with_payload, b.with_vectors),
    })
}

/// The filter of a `count` body (none: every experience).
pub fn parse_count(bytes: &[u8], schema: &Schema) -> Result<Filter, FieldError> {
    let b: CountBody = decode::object(bytes)?;
    filter_of(b.filter, schema)
}

/// What a `delete` body selects: `ids`, or a filter with at least one condition (an empty
/// filter would delete everything, more likely a mistake than a wish).
pub fn parse_delete(bytes: &[u8], schema: &Schema) -> Result<DeleteSelector, FieldError> {
    let b: DeleteBody = decode::object(bytes)?;
    match (b.ids, b.filter) {
        (Some(_), Some(_)) => Err(FieldError::new(
            "conflicting_fields",
            "filter",
            "give either ids or filter, not both",
        )),
        (None, None) => Err(FieldError::new(
            "missing_field",
            "ids",
            "give ids (a list) or filter (an object)",
        )),
        (ids @ Some(_), None) => Ok(DeleteSelector::Ids(check_ids(ids)?)),
        (None, Some(f)) => {
            let f = f.into_filter(schema, "filter")?;
            if f.is_empty() {
                return Err(FieldError::new(
                    "empty_filter",
                    "filter",
                    "a delete filter needs at least one condition",
                ));
            }
            Ok(DeleteSelector::Filter(f))
        }
    }
}

fn render(
    experiences: Vec<safeauto_storage::Experience>,
    schema: &Schema,
    p: Projection,
) -> Vec<ExperienceOut> {
    experiences
        .into_iter()
        .map(|e| ExperienceOut::projected(e, schema, p.payload))
        .collect()
}

impl GetResponse {
    pub fn new(r: GetMany, schema: &Schema, p: Projection) -> GetResponse {
        GetResponse {
            experiences: render(r.experiences, schema, p),
            missing: r.missing,
        }
    }
}

impl ScrollResponse {
    pub fn new(page: ScrollPage, schema: &Schema, p: Projection) -> ScrollResponse {
        ScrollResponse {
            experiences: render(page.experiences, schema, p),
            next_offset: page.next_offset,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schema() -> Schema {
        Schema::builtin("bddx").unwrap()
    }

    fn err<T: std::fmt::Debug>(r: Result<T, FieldError>) -> (&'static str, String) {
        let e = r.unwrap_err();
        (e.code, e.field)
    }

    #[test]
    fn bad_bodies_name_the_field() {
        let s = schema();
        let cases: Vec<(&str, (&str, &str))> = vec![
            (r#"{"limit": 0}"#, ("invalid_value", "limit")),
            (r#"{"limit": 10001}"#, ("invalid_value", "limit")),
            (r#"{"limit": "5"}"#, ("invalid_value", "limit")),
            (r#"{"offset": ""}"#, ("invalid_offset", "offset")),
            (r#"{"offset": 7}"#, ("invalid_type", "offset")),
            (r#"{"offset": "a\u0001"}"#, ("invalid_offset", "offset")),
            (
                r#"{"filter": {"must_have": ["Nope"]}}"#,
                ("unknown_predicate", "filter.must_have[0]"),
            ),
            (
                r#"{"filter": {"exclude": []}}"#,
                ("unknown_field", "filter.exclude"),
            ),
            (r#"{"with_payload": 1}"#, ("invalid_type", "with_payload")),
            (r#"{"limt": 5}"#, ("unknown_field", "limt")),
        ];
        for (body, (code, field)) in cases {
            let (c, f) = err(parse_scroll(body.as_bytes(), &s));
            assert_eq!((c, f.as_str()), (code, field), "{body}");
        }
        let r = parse_scroll(br#"{"offset": null}"#, &s).unwrap();
        assert_eq!((r.limit, r.offset), (100, None));
        assert!(r.projection.payload && !r.projection.vectors);
    }

    #[test]
    fn ids_are_checked_once_each_and_bounded() {
        assert_eq!(err(parse_get(b"{}")), ("missing_field", "ids".into()));
        assert_eq!(
            err(parse_get(br#"{"ids": []}"#)),
            ("invalid_value", "ids".into())
        );
        assert_eq!(
            err(parse_get(br#"{"ids": ["a", "b", "a"]}"#)),
            ("duplicate_id", "ids[2]".into())
        );
        assert_eq!(
            err(parse_get(br#"{"ids": ["a", ""]}"#)),
            ("invalid_id", "ids[1]".into())
        );
        let many: Vec<String> = (0..=MAX_READ_IDS).map(|i| i.to_string()).collect();
        let body = serde_json::json!({ "ids": many }).to_string();
        assert_eq!(err(parse_get(body.as_bytes())), ("too_many", "ids".into()));
        let (ids, p) = parse_get(br#"{"ids": ["b", "a"], "with_vectors": true}"#).unwrap();
        assert_eq!(ids, ["b", "a"]);
        assert!(p.payload && p.vectors);
    }

    #[test]
    fn a_delete_selects_ids_or_a_non_empty_filter() {
        let s = schema();
        let both = br#"{"ids": ["a"], "filter": {"exclude_ids": ["b"]}}"#;
        assert_eq!(
            err(parse_delete(both, &s)),
            ("conflicting_fields", "filter".into())
        );
        assert_eq!(
            err(parse_delete(b"{}", &s)),
            ("missing_field", "ids".into())
        );
        assert_eq!(
            err(parse_delete(br#"{"filter": {}}"#, &s)),
            ("empty_filter", "filter".into())
        );
        assert!(matches!(
            parse_delete(br#"{"filter": {"must_have": ["SolidRedLight"]}}"#, &s),
            Ok(DeleteSelector::Filter(_))
        ));
        assert!(matches!(
            parse_delete(br#"{"ids": ["a"]}"#, &s),
            Ok(DeleteSelector::Ids(v)) if v == ["a"]
        ));
    }
}
