//! REST routes of projector training and embedder choice.

use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::routing::{get, post, put};
use axum::{Json, Router};
use serde_json::{json, Value};

use super::error::ApiError;
use super::{blocking, AppState, RawBody};
use crate::projector::TrainRequest;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/collections/{c}/train", post(start_train))
        .route("/v1/collections/{c}/train/{job}", get(train_status))
        .route("/v1/collections/{c}/embedder", put(use_embedder))
}

async fn start_train(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: RawBody,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let v = if body.bytes.is_empty() {
        json!({})
    } else {
        body.json()?
    };
    let req: TrainRequest = serde_json::from_value(v).map_err(|e| {
        // serde names the offending field in its message ("unknown field `epoch`, expected ...").
        let field = e.to_string().split('`').nth(1).map(str::to_string);
        ApiError::new(
            StatusCode::BAD_REQUEST,
            "invalid_value",
            format!("train request: {e}"),
            field.as_deref(),
        )
    })?;
    // Bad input is a 4xx now, not a failed job later.
    let (svc, name, r2) = (st.svc.clone(), c.clone(), req.clone());
    blocking(move || svc.precheck_train(&name, &r2)).await?;
    let svc = st.svc.clone();
    let name = c.clone();
    let job = st.svc.jobs.spawn("train", &c, move |h| {
        let cancel = h.cancel_flag();
        let mut progress = |p: safeauto_embed::EpochProgress| {
            h.progress(
                p.epoch as f64 / p.epochs.max(1) as f64,
                format!(
                    "epoch {}/{} loss {:.5} ({:.0} examples/s)",
                    p.epoch, p.epochs, p.loss, p.examples_per_s
                ),
            );
        };
        svc.train(&name, &req, &mut progress, &cancel)
            .map(|o| json!(o))
            .map_err(|e| e.to_string())
    });
    Ok((StatusCode::ACCEPTED, Json(json!(job))))
}

async fn train_status(
    State(st): State<AppState>,
    Path((c, job)): Path<(String, String)>,
) -> Result<Json<Value>, ApiError> {
    let id: u64 = job.parse().map_err(|_| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            "invalid_value",
            format!("job id {job:?} is not a number"),
            Some("job"),
        )
    })?;
    match st.svc.jobs.get(id) {
        Some(j) if j.collection == c && j.kind == "train" => Ok(Json(json!(j))),
        _ => Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "job_not_found",
            format!("no training job {id} for {c:?}"),
            Some("job"),
        )),
    }
}

async fn use_embedder(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: RawBody,
) -> Result<Json<Value>, ApiError> {
    let v = body.json()?;
    let model = v
        .get("model")
        .and_then(Value::as_str)
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "missing_field",
                "\"model\": \"baseline\" or a model id",
                Some("model"),
            )
        })?
        .to_string();
    let svc = st.svc.clone();
    let name = blocking(move || svc.use_embedder(&c, &model)).await?;
    Ok(Json(json!({"embedder": name})))
}
