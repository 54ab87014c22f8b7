//! Training requests and the embedder choice.

use serde::Deserialize;

use safeauto_collection::TrainRequest;
use safeauto_drive::PolicyTrainRequest;
use safeauto_pipeline::PolicyConfig;
use safeauto_storage::FieldError;

use super::decode;

/// `POST .../train`: a [`TrainRequest`]; an empty body means the defaults. Every shape error is
/// `invalid_value` naming the field, and every parameter is checked against its range
/// ([`safeauto_collection::train::limits`]) before the collection is read.
pub fn parse(bytes: &[u8]) -> Result<TrainRequest, FieldError> {
    if bytes.iter().all(u8::is_ascii_whitespace) {
        return Ok(TrainRequest::default());
    }
    let req = decode::object::<TrainRequest>(bytes).map_err(|mut e| {
        if e.code != "malformed_json" {
            e.code = "invalid_value";
            e.message = format!("train request: {}", e.message);
        }
        e
    })?;
    req.validate()?;
    Ok(req)
}

/// `POST .../train-policy`: a [`PolicyTrainRequest`]; an empty body means the defaults. Shape
/// and range errors are `invalid_value` naming the field, checked before the collection is read.
pub fn parse_policy(bytes: &[u8]) -> Result<PolicyConfig, FieldError> {
    if bytes.iter().all(u8::is_ascii_whitespace) {
        return PolicyTrainRequest::default().config();
    }
    let req = decode::object::<PolicyTrainRequest>(bytes).map_err(|mut e| {
        if e.code != "malformed_json" {
            e.code = "invalid_value";
            e.message = format!("train-policy request: {}", e.message);
        }
        e
    })?;
    req.config()
}

/// `PUT .../embedder`.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct UseEmbedder {
    /// `baseline` or a model id of the collection.
    pub model: String,
}

pub fn parse_use_embedder(bytes: &[u8]) -> Result<UseEmbedder, FieldError> {
    decode::object(bytes)
}

#[cfg(test)]
mod tests {
    use safeauto_collection::train::limits;
    use serde_json::Value;

    /// The documented ranges are the enforced ones.
    #[test]
    fn schema_states_the_limits() {
        let s: Value =
            serde_json::from_str(include_str!("../../schemas/train.schema.json")).unwrap();
        let p = &s["properties"];
        let range = |f: &str| {
            (
                p[f]["minimum"].as_f64().unwrap(),
                p[f]["maximum"].as_f64().unwrap(),
            )
        };
        assert_eq!(
            range("epochs"),
            (limits::EPOCHS.0 as f64, limits::EPOCHS.1 as f64)
        );
        assert_eq!(
            range("batch"),
            (limits::BATCH.0 as f64, limits::BATCH.1 as f64)
        );
        assert_eq!(
            range("hidden"),
            (limits::HIDDEN.0 as f64, limits::HIDDEN.1 as f64)
        );
        assert_eq!(range("lr"), limits::LR);
        let range32 = |f: &str| (range(f).0 as f32, range(f).1 as f32);
        assert_eq!(range32("tau"), limits::TAU);
        assert_eq!(range32("fused_tau"), limits::FUSED_TAU);
        assert_eq!(range32("label_weight"), limits::LABEL_WEIGHT);
        assert_eq!(
            p["minilm_dir"]["maxLength"].as_u64().unwrap() as usize,
            limits::MINILM_DIR_LEN
        );
    }

    #[test]
    fn out_of_range_names_the_field() {
        for (body, field) in [
            (r#"{"hidden": 1099511627776}"#, "hidden"),
            (r#"{"epochs": 1000000000}"#, "epochs"),
            (r#"{"batch": 1000000000}"#, "batch"),
            (r#"{"lr": 1e308}"#, "lr"),
            (r#"{"tau": 0}"#, "tau"),
            (r#"{"fused_tau": 1e9}"#, "fused_tau"),
            (r#"{"label_weight": 5}"#, "label_weight"),
        ] {
            let e = super::parse(body.as_bytes()).unwrap_err();
            assert_eq!(
                (e.code, e.field.as_str()),
                ("invalid_value", field),
                "{body}"
            );
            assert!(
                e.message.contains('['),
                "the range is in the message: {}",
                e.message
            );
        }
    }
}
