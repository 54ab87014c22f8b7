//! Index build parameters (`POST /v1/collections/{c}/index`, `build-index`).

use serde::Deserialize;

use safeauto_index::{IndexParams, Quantization};
use safeauto_storage::FieldError;

use super::decode::{self, IntParam};

#[derive(Debug, Clone, Default, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct IndexBody {
    /// HNSW links per node (level 0 keeps 2m).
    #[schema(value_type = Option<u64>, minimum = 2, maximum = 64)]
    pub m: Option<IntParam>,
    #[schema(value_type = Option<u64>, minimum = 1, maximum = 4096)]
    pub ef_construction: Option<IntParam>,
    /// Build threads (0: all cores).
    #[schema(value_type = Option<u64>, minimum = 0, maximum = 256)]
    pub threads: Option<IntParam>,
    #[schema(value_type = Option<u64>, minimum = 0)]
    pub seed: Option<IntParam>,
    /// `none`, `f16` or `i8`: also store a quantised copy of the vectors for scanning.
    #[schema(pattern = "^(none|f16|i8)$")]
    pub quantization: Option<String>,
}

impl IndexBody {
    pub fn params(&self) -> Result<IndexParams, FieldError> {
        // Over the API (as in `build-index`) a build is f32 unless a quantization is named: the
        // same default on every backend (Milvus indexes f32 only).
        let mut p = IndexParams {
            quantization: Quantization::None,
            ..IndexParams::default()
        };
        if let Some(m) = &self.m {
            p.m = m.check("m", 2, 64)? as usize;
        }
        if let Some(e) = &self.ef_construction {
            p.ef_construction = e.check("ef_construction", 1, 4096)? as usize;
        }
        if let Some(t) = &self.threads {
            p.threads = t.check("threads", 0, 256)? as usize;
        }
        if let Some(s) = &self.seed {
            p.seed = s.check("seed", 0, u64::MAX)?;
        }
        if let Some(q) = &self.quantization {
            p.quantization = quantization(q).ok_or_else(|| {
                FieldError::new(
                    "invalid_value",
                    "quantization",
                    "one of \"none\", \"f16\", \"i8\"",
                )
            })?;
        }
        Ok(p)
    }
}

/// A quantisation by name.
pub fn quantization(name: &str) -> Option<Quantization> {
    match name {
        "none" => Some(Quantization::None),
        "f16" => Some(Quantization::F16),
        "i8" => Some(Quantization::I8),
        _ => None,
    }
}

/// An index body; an empty body means the defaults.
pub fn parse(bytes: &[u8]) -> Result<IndexParams, FieldError> {
    if bytes.iter().all(u8::is_ascii_whitespace) {
        return IndexBody::default().params();
    }
    decode::object::<IndexBody>(bytes)?.params()
}
