//! Retrieval for the drive pipeline: the top-K stored experiences for a query situation, as the
//! prompt sees them.
//!
//! Retrieval uses only what a car knows at query time: control history, observed predicates and
//! video when present. The query's own id and (when asked) every experience of the same source
//! video are excluded, so a dev clip never retrieves itself or its neighbouring clips.

use std::sync::Arc;

use safeauto_collection::conventions::parse_payload;
use safeauto_collection::{Backend, Filter, Hit, Payload, Query};
use safeauto_pipeline::{DriveLmExperienceView, ExperienceView};
use safeauto_storage::{Experience, Schema};

use crate::error::DriveServiceError;

/// A query situation: a validated experience (it need not be stored) and the id the caller gave
/// it, if any.
#[derive(Debug, Clone)]
pub struct Situation {
    pub id: Option<String>,
    pub experience: Experience,
}

/// How a dataset's stored experiences read as the prompt's examples: which payload fields hold
/// the recorded action, justification and next control, and the media reference.
pub trait ExperienceReader: Send + Sync {
    /// The prompt's view of a retrieved hit (retrieved `with_vectors`).
    fn view(&self, hit: &Hit) -> Result<ExperienceView, DriveServiceError>;
    /// The media reference (video file name) of an experience, if its payload names one.
    fn media_ref(&self, payload: &Payload) -> Option<String>;
    /// The DriveLM prompt's view of a retrieved hit; a reader of another dataset has none.
    fn drivelm_view(&self, hit: &Hit) -> Result<DriveLmExperienceView, DriveServiceError> {
        Err(DriveServiceError::Unusable {
            id: hit.id.clone(),
            field: "payload",
            want: "a DriveLM experience",
        })
    }
}

/// Where the drive pipeline gets its experiences.
pub trait Retriever: Send + Sync {
    fn schema(&self) -> &Schema;
    /// The top `k` hits (with vectors) for the situation, best first; a dataset family reads
    /// them through [`Retriever::reader`].
    fn hits(
        &self,
        situation: &Situation,
        k: usize,
        exclude_same_video: bool,
    ) -> Result<Vec<Hit>, DriveServiceError>;
    /// How the collection's stored experiences read.
    fn reader(&self) -> &dyn ExperienceReader;
    /// The situation's media reference (its payload's, read like a stored experience's).
    fn media_ref(&self, situation: &Situation) -> Option<String>;
}

/// Retrieval from a collection of the database, whatever stores it.
pub struct CollectionRetriever {
    pub collection: Arc<dyn Backend>,
    pub reader: Arc<dyn ExperienceReader>,
}

impl Retriever for CollectionRetriever {
    fn schema(&self) -> &Schema {
        self.collection.schema()
    }

    fn hits(
        &self,
        situation: &Situation,
        k: usize,
        exclude_same_video: bool,
    ) -> Result<Vec<Hit>, DriveServiceError> {
        let schema = self.collection.schema();
        let e = &situation.experience;
        let payload = parse_payload(&e.payload);
        let mut filter = Filter {
            exclude_ids: situation.id.iter().cloned().collect(),
            ..Filter::default()
        };
        if exclude_same_video {
            if let Some((field, value)) = self.collection.conventions().source_video(&payload) {
                if !value.is_null() {
                    filter.exclude_payload = vec![(field.to_string(), value.clone())];
                }
            }
        }
        let q = Query {
            filter,
            with_vectors: true,
            ..Query::like(e, schema, k)
        };
        Ok(self.collection.query(&q)?.hits)
    }

    fn reader(&self) -> &dyn ExperienceReader {
        self.reader.as_ref()
    }

    fn media_ref(&self, situation: &Situation) -> Option<String> {
        self.reader
            .media_ref(&parse_payload(&situation.experience.payload))
    }
}
