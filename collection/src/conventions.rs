//! What a dataset's payload fields mean.
//!
//! The store keeps payloads as opaque JSON. Training targets, evaluation labels and same-video
//! exclusion need to know which keys carry what; a dataset's conventions say so. The binary
//! supplies those of BDD-X (`action`, `justification`, `action_predicates`, `video_id`); a
//! collection without them trains on the experiences' own texts only.

use std::collections::BTreeSet;

use serde_json::{Map, Value};

/// A payload as parsed JSON.
pub type Payload = Map<String, Value>;

pub trait PayloadConventions: Send + Sync {
    /// The scenario text of an experience stored without `text` (the ranking target).
    fn scenario_text(&self, _payload: &Payload) -> Option<String> {
        None
    }

    /// Ground-truth action labels of a stored experience: training targets and evaluation only,
    /// never an input at query time.
    fn action_labels(&self, _payload: &Payload) -> BTreeSet<String> {
        BTreeSet::new()
    }

    /// The payload field and value that name the experience's source video, so that a query
    /// never retrieves a clip of its own video.
    fn source_video<'a>(&self, _payload: &'a Payload) -> Option<(&'static str, &'a Value)> {
        None
    }

    /// Payload fields that filters compare often (the source video): backends that can index a
    /// copy of them as a column of its own do.
    fn filter_fields(&self) -> &'static [&'static str] {
        &[]
    }
}

/// No conventions: payloads mean nothing to the service.
pub struct Opaque;

impl PayloadConventions for Opaque {}

/// Parse a stored payload (always a JSON object; an unreadable one reads as empty).
pub fn parse_payload(text: &str) -> Payload {
    match serde_json::from_str(text) {
        Ok(Value::Object(m)) => m,
        _ => Map::new(),
    }
}
