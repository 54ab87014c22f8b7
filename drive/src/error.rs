//! The drive layer's error.

use safeauto_collection::CollectionError;
use safeauto_storage::FieldError;

use crate::rules::RulesError;

#[derive(Debug, thiserror::Error)]
pub enum DriveServiceError {
    #[error(transparent)]
    Collection(#[from] CollectionError),
    /// A retrieved experience lacks what the prompt needs (its payload is not shaped like the
    /// dataset's).
    #[error("retrieved experience {id:?}: payload field `{field}` is missing or not {want}")]
    Unusable {
        id: String,
        field: &'static str,
        want: &'static str,
    },
    #[error("collection schema {0:?}: this stage drives bddx collections (and /prompt, /drive and train-policy also drivelm ones)")]
    Unsupported(String),
    #[error(transparent)]
    Rules(#[from] RulesError),
}

impl From<FieldError> for DriveServiceError {
    fn from(e: FieldError) -> Self {
        DriveServiceError::Collection(e.into())
    }
}
