//! Dropping collections and their aliases: `DELETE /v1/collections/{c}`, `/v1/aliases`.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use safeauto_storage::FieldError;

use super::decode;

/// `PUT /v1/aliases/{a}`.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PutAlias {
    /// The collection the alias names from now on.
    pub collection: String,
}

/// The collection of a `PUT /v1/aliases/{a}` body.
pub fn parse_put_alias(bytes: &[u8]) -> Result<String, FieldError> {
    let body: PutAlias = decode::object(bytes)?;
    Ok(body.collection)
}

/// The answer of `DELETE /v1/collections/{c}`.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Dropped {
    pub dropped: String,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Alias {
    pub alias: String,
    pub collection: String,
}

/// `GET /v1/aliases`.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct AliasList {
    pub aliases: Vec<Alias>,
}

impl AliasList {
    pub fn new(map: BTreeMap<String, String>) -> AliasList {
        AliasList {
            aliases: map
                .into_iter()
                .map(|(alias, collection)| Alias { alias, collection })
                .collect(),
        }
    }
}

/// The answer of `PUT /v1/aliases/{a}`: the collection it names now, and before.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct AliasSet {
    pub alias: String,
    pub collection: String,
    pub previous: Option<String>,
}
