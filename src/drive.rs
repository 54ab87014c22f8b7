//! The driving pipeline over a collection (paper Figure 1): retrieve the top-K experiences for a
//! query situation through the collection's [`QueryEngine`](crate::query::QueryEngine), build
//! the retrieval-augmented conversation, drive it with an MLLM and verify the action with the MLN.
//!
//! Retrieval uses only what a car knows at query time: control history, observed predicates and
//! video when present. The query's own id and every experience of the same source video are
//! excluded, so a dev clip never retrieves itself or its neighbouring clips.

use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;
use serde_json::{json, Map, Value};

use safeauto_pipeline::eval::{
    drive as score_drive, signal_metrics, DriveEvalItem, DriveReport, SignalMetrics,
};
use safeauto_pipeline::mllm::VoteMode;
use safeauto_pipeline::prompt::{bddx_conversation, Conversation};
use safeauto_pipeline::{
    DriveConfig, DriveError, DriveOutcome, ExperienceView, Mllm, MllmError, OpenAiClient,
    OpenAiConfig, QueryView, RetrievalPolicy,
};

use crate::experience::{parse_experience, predicate_names, FieldError};
use crate::import::bddx_real_row;
use crate::query::Query;
use crate::service::{Service, ServiceError};
use crate::verify::{Family, MlnVerifier, RuleSet};

/// Most retrieved experiences per prompt (each adds a full exchange to the context).
pub const MAX_K: usize = 16;
/// Most re-prompts per drive.
pub const MAX_REPROMPTS: u32 = 5;

/// Which MLLM answers.
#[derive(Debug, Clone)]
pub enum MllmChoice {
    /// The built-in policy: answers from the retrieved experiences, needs no model.
    Retrieval(VoteMode),
    /// An OpenAI-compatible chat-completions endpoint (vLLM, SGLang, llama.cpp...).
    OpenAi(OpenAiConfig),
}

impl Default for MllmChoice {
    fn default() -> Self {
        MllmChoice::Retrieval(VoteMode::default())
    }
}

/// Builds the back-end (reads the API key now, so a missing variable fails at start-up).
pub fn build_mllm(choice: &MllmChoice) -> Result<Arc<dyn Mllm>, MllmError> {
    Ok(match choice {
        MllmChoice::Retrieval(mode) => Arc::new(RetrievalPolicy::new(*mode)),
        MllmChoice::OpenAi(cfg) => Arc::new(OpenAiClient::new(cfg.clone())?),
    })
}

/// Convenience for flags: an OpenAI config from URL, model, key variable and timeout.
pub fn openai_config(
    url: &str,
    model: &str,
    api_key_env: Option<String>,
    timeout_s: f64,
    retries: u32,
) -> OpenAiConfig {
    OpenAiConfig {
        base_url: url.to_string(),
        model: model.to_string(),
        api_key_env,
        timeout: Duration::from_secs_f64(timeout_s.max(0.001)),
        max_retries: retries,
        ..OpenAiConfig::default()
    }
}

/// Options of one drive (request body fields besides the experience).
#[derive(Debug, Clone, Serialize)]
pub struct DriveOptions {
    pub k: usize,
    pub rules: RuleSet,
    pub reprompts: u32,
    /// Exclude experiences of the query's source video (payload `video_id`).
    pub exclude_same_video: bool,
}

impl Default for DriveOptions {
    fn default() -> Self {
        DriveOptions {
            k: 2,
            rules: RuleSet::Paper,
            reprompts: 1,
            exclude_same_video: true,
        }
    }
}

/// A parsed `/prompt` or `/drive` body: `{"experience": {...}}` (the ingest format) or
/// `{"bddx_real": {...}}` (a bddx-real row), plus options.
#[derive(Debug, Clone)]
pub struct DriveRequest {
    /// In the ingest format.
    pub experience: Value,
    pub options: DriveOptions,
}

#[derive(Debug, thiserror::Error)]
pub enum DriveServiceError {
    #[error(transparent)]
    Service(#[from] ServiceError),
    /// A retrieved experience lacks what the prompt needs (its payload is not bddx-real shaped).
    #[error("retrieved experience {id:?}: payload field `{field}` is missing or not {want}")]
    Unusable {
        id: String,
        field: &'static str,
        want: &'static str,
    },
    #[error("collection schema {0:?}: the drive pipeline supports bddx collections")]
    Unsupported(String),
    #[error("MLN rules: {0}")]
    Rules(String),
}

impl From<FieldError> for DriveServiceError {
    fn from(e: FieldError) -> Self {
        DriveServiceError::Service(e.into())
    }
}

/// A bddx-real row as an ingest-format experience, its errors named under `field`.
pub fn bddx_real_experience(row: &Value, field: &str) -> Result<Value, FieldError> {
    bddx_real_row(row, 1).map_err(|mut e| {
        let inner = e.field.trim_start_matches("line 1: ");
        e.field = if inner == "$" {
            field.to_string()
        } else {
            format!("{field}.{inner}")
        };
        e
    })
}

impl DriveRequest {
    pub fn parse(v: &Value) -> Result<DriveRequest, FieldError> {
        let obj = v
            .as_object()
            .ok_or_else(|| FieldError::new("invalid_type", "$", "expected an object"))?;
        let allowed = [
            "experience",
            "bddx_real",
            "k",
            "rules",
            "reprompts",
            "exclude_same_video",
        ];
        if let Some(k) = obj.keys().find(|k| !allowed.contains(&k.as_str())) {
            return Err(FieldError::new("unknown_field", k.clone(), "unknown field"));
        }
        let experience = match (obj.get("experience"), obj.get("bddx_real")) {
            (Some(e), None) => e.clone(),
            (None, Some(r)) => bddx_real_experience(r, "bddx_real")?,
            (Some(_), Some(_)) => {
                return Err(FieldError::new(
                    "invalid_value",
                    "bddx_real",
                    "give either experience or bddx_real, not both",
                ))
            }
            (None, None) => return Err(FieldError::new(
                "missing_field",
                "experience",
                "the query situation is required (experience, or bddx_real for a bddx-real row)",
            )),
        };
        let mut options = DriveOptions::default();
        if let Some(k) = obj.get("k") {
            options.k = match k.as_u64() {
                Some(n) if (1..=MAX_K as u64).contains(&n) => n as usize,
                _ => {
                    return Err(FieldError::new(
                        "invalid_value",
                        "k",
                        format!("expected an integer in 1..={MAX_K}, got {k}"),
                    ))
                }
            };
        }
        if let Some(r) = obj.get("rules") {
            options.rules = RuleSet::parse(r, "rules")?;
        }
        if let Some(r) = obj.get("reprompts") {
            options.reprompts = match r.as_u64() {
                Some(n) if n <= u64::from(MAX_REPROMPTS) => n as u32,
                _ => {
                    return Err(FieldError::new(
                        "invalid_value",
                        "reprompts",
                        format!("expected an integer in 0..={MAX_REPROMPTS}, got {r}"),
                    ))
                }
            };
        }
        if let Some(x) = obj.get("exclude_same_video") {
            options.exclude_same_video = x.as_bool().ok_or_else(|| {
                FieldError::new(
                    "invalid_type",
                    "exclude_same_video",
                    "expected true or false",
                )
            })?;
        }
        Ok(DriveRequest {
            experience,
            options,
        })
    }
}

/// A query situation with its retrieved experiences, ready to prompt.
#[derive(Debug, Clone, Serialize)]
pub struct Prepared {
    pub query: QueryView,
    /// Best first, with similarity.
    pub retrieved: Vec<(ExperienceView, f32)>,
    #[serde(skip)]
    pub family: Family,
}

fn str_field<'a>(p: &'a Value, key: &str) -> Option<&'a str> {
    p.get(key).and_then(Value::as_str)
}

fn video_ref(payload: &Value) -> Option<String> {
    str_field(payload, "clip")
        .map(|c| format!("{c}.mp4"))
        .or_else(|| str_field(payload, "video_ref").map(str::to_string))
}

/// The prompt's view of a retrieved hit (its payload holds the bddx-real fields and, because the
/// query asked `with_vectors`, the stored control vector as `_control`).
fn experience_view(id: &str, payload: &Value) -> Result<ExperienceView, DriveServiceError> {
    let bad = |field: &'static str, want: &'static str| DriveServiceError::Unusable {
        id: id.to_string(),
        field,
        want,
    };
    let control: Vec<f32> = payload
        .get("_control")
        .and_then(Value::as_array)
        .ok_or_else(|| bad("control", "a stored control vector"))?
        .iter()
        .map(|x| x.as_f64().map(|f| f as f32))
        .collect::<Option<_>>()
        .ok_or_else(|| bad("control", "numbers"))?;
    let num = |key: &str| {
        payload
            .get("next")
            .and_then(|n| n.get(key))
            .and_then(Value::as_f64)
    };
    Ok(ExperienceView {
        id: id.to_string(),
        video_ref: video_ref(payload),
        control,
        action: str_field(payload, "action")
            .ok_or_else(|| bad("action", "a string"))?
            .to_string(),
        justification: str_field(payload, "justification")
            .ok_or_else(|| bad("justification", "a string"))?
            .to_string(),
        next_speed: num("speed").ok_or_else(|| bad("next.speed", "a number"))? as f32,
        next_course: num("course").ok_or_else(|| bad("next.course", "a number"))? as f32,
        action_predicates: payload
            .get("action_predicates")
            .and_then(Value::as_array)
            .map(|a| a.iter().filter_map(|x| x.as_str().map(str::to_string)).collect())
            .unwrap_or_default(),
    })
}

/// Retrieves the top-K experiences for the request's situation (blocking: it scans).
pub fn prepare(
    svc: &Service,
    collection: &str,
    req: &DriveRequest,
) -> Result<Prepared, DriveServiceError> {
    let engine = svc.engine(collection)?;
    let schema = &engine.coll.schema;
    let family = match Family::of(schema) {
        Some(Family::Bddx) if schema.modalities.contains_key("control") => Family::Bddx,
        _ => return Err(DriveServiceError::Unsupported(schema.name.clone())),
    };
    let mut exp = req.experience.clone();
    if let Some(o) = exp.as_object_mut() {
        // The query situation need not be stored, so an id is optional.
        o.entry("id").or_insert_with(|| json!("query"));
    }
    let parsed = parse_experience(&exp, "experience", schema)?;
    let given_id = req.experience.get("id").and_then(Value::as_str);
    let payload: Value = serde_json::from_str(&parsed.payload).unwrap_or(Value::Null);
    let predicates = predicate_names(&parsed.predicates, schema);

    let mut body = Map::new();
    for (m, v) in &parsed.vectors {
        body.insert(m.clone(), json!(v));
    }
    body.insert("predicates".into(), json!(predicates));
    body.insert("k".into(), json!(req.options.k));
    body.insert("with_vectors".into(), json!(true));
    let mut filter = Map::new();
    if let Some(id) = given_id {
        filter.insert("exclude_ids".into(), json!([id]));
    }
    if req.options.exclude_same_video {
        if let Some(v) = payload.get("video_id").filter(|v| !v.is_null()) {
            filter.insert("exclude_payload".into(), json!({"video_id": v}));
        }
    }
    body.insert("filter".into(), Value::Object(filter));
    let q = Query::parse(&Value::Object(body), schema)?;
    let result = engine.query(&q).map_err(ServiceError::from)?;
    let retrieved = result
        .hits
        .iter()
        .map(|h| Ok((experience_view(&h.id, &h.payload)?, h.score)))
        .collect::<Result<Vec<_>, DriveServiceError>>()?;
    Ok(Prepared {
        query: QueryView {
            id: given_id.map(str::to_string),
            video_ref: video_ref(&payload),
            control: parsed.vectors.get("control").cloned().unwrap_or_default(),
            predicates,
            video: parsed.vectors.get("video").cloned(),
        },
        retrieved,
        family,
    })
}

/// The conversation the MLLM would be asked (the `/prompt` answer).
#[derive(Debug, Clone, Serialize)]
pub struct PromptResponse {
    pub conversation: Conversation,
    pub retrieved: Vec<Retrieved>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Retrieved {
    pub id: String,
    pub score: f32,
}

/// Builds the BDD-X conversation (bad control in a view is the caller's input: a field error).
pub fn prompt(p: &Prepared) -> Result<PromptResponse, DriveServiceError> {
    let views: Vec<ExperienceView> = p.retrieved.iter().map(|(e, _)| e.clone()).collect();
    let conversation = bddx_conversation(&p.query, &views)
        .map_err(|e| FieldError::new("invalid_value", "experience.control", e.to_string()))?;
    Ok(PromptResponse {
        conversation,
        retrieved: p
            .retrieved
            .iter()
            .map(|(e, s)| Retrieved {
                id: e.id.clone(),
                score: *s,
            })
            .collect(),
    })
}

/// Drives a prepared situation: action, MLN verification (and re-prompt), justification, control.
pub async fn drive(
    p: &Prepared,
    mllm: &dyn Mllm,
    options: &DriveOptions,
) -> Result<Result<DriveOutcome, Box<DriveError>>, DriveServiceError> {
    let verifier = MlnVerifier::new(p.family, options.rules).map_err(DriveServiceError::Rules)?;
    let cfg = DriveConfig {
        reprompts: options.reprompts,
        ..DriveConfig::default()
    };
    Ok(
        safeauto_pipeline::drive::run(&p.query, &p.retrieved, mllm, &verifier, &cfg)
            .await
            .map_err(Box::new),
    )
}

/// Labels of a bddx-real row for scoring a drive.
#[derive(Debug, Clone)]
pub struct Labels {
    pub action_predicates: Vec<String>,
    pub speed: f64,
    /// Halved, as stored.
    pub course: f64,
    pub action: Option<String>,
    pub justification: Option<String>,
}

impl Labels {
    /// From a bddx-real row; `None` when the row carries no `action_predicates`/`next` labels.
    pub fn of_row(row: &Value) -> Option<Labels> {
        let next = row.get("next")?;
        Some(Labels {
            action_predicates: row
                .get("action_predicates")?
                .as_array()?
                .iter()
                .filter_map(|x| x.as_str().map(str::to_string))
                .collect(),
            speed: next.get("speed")?.as_f64()?,
            course: next.get("course")?.as_f64()?,
            action: str_field(row, "action").map(str::to_string),
            justification: str_field(row, "justification").map(str::to_string),
        })
    }
}

/// The `eval drive` report: the pipeline's metrics plus how it was run.
#[derive(Debug, Clone, Serialize)]
pub struct EvalDriveReport {
    pub collection: String,
    pub mllm: String,
    pub options: DriveOptions,
    /// Rows skipped because they carry no labels (never silently: counted here).
    pub unlabelled: usize,
    #[serde(flatten)]
    pub report: DriveReport,
    /// The peer on the same rows: a kinematic extrapolation that needs no learning.
    pub kinematic: KinematicBaseline,
}

/// Next speed = last speed + 0.5 s x last acceleration; next course = last course (compared x2,
/// like the pipeline's). Ratios below 1 mean the pipeline beats it.
#[derive(Debug, Clone, Serialize)]
pub struct KinematicBaseline {
    pub speed: SignalMetrics,
    pub course: SignalMetrics,
    pub speed_rmse_ratio: Option<f64>,
    pub course_rmse_ratio: Option<f64>,
}

impl KinematicBaseline {
    /// `rows`: (28-value control, ground-truth next speed, halved next course).
    fn new(rows: &[(Vec<f32>, f64, f64)], pipeline: &DriveReport) -> KinematicBaseline {
        let at = |c: &[f32], i: usize| c.get(i).map(|v| f64::from(*v));
        let speed: Vec<(f64, Option<f64>)> = rows
            .iter()
            .map(|(c, s, _)| (*s, at(c, 6).zip(at(c, 20)).map(|(v, a)| v + 0.5 * a)))
            .collect();
        let course: Vec<(f64, Option<f64>)> = rows
            .iter()
            .map(|(c, _, k)| (2.0 * k, at(c, 27).map(|v| 2.0 * v)))
            .collect();
        let (speed, course) = (signal_metrics(&speed), signal_metrics(&course));
        let ratio = |a: Option<f64>, b: Option<f64>| Some(a? / b?);
        KinematicBaseline {
            speed_rmse_ratio: ratio(pipeline.speed.rmse, speed.rmse),
            course_rmse_ratio: ratio(pipeline.course.rmse, course.rmse),
            speed,
            course,
        }
    }
}

/// Drives every bddx-real row and scores the outcomes. Retrieval runs inline (blocking), so call
/// this from a CLI runtime, not from a server worker. `progress(done)` after each row.
pub async fn eval_drive(
    svc: &Service,
    collection: &str,
    rows: &[Value],
    mllm: &dyn Mllm,
    options: &DriveOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<EvalDriveReport, DriveServiceError> {
    let mut items = Vec::with_capacity(rows.len());
    let mut kin = Vec::with_capacity(rows.len());
    let mut unlabelled = 0;
    for (i, row) in rows.iter().enumerate() {
        let Some(labels) = Labels::of_row(row) else {
            unlabelled += 1;
            continue;
        };
        let field = format!("queries[{i}]");
        let req = DriveRequest {
            experience: bddx_real_experience(row, &field)?,
            options: options.clone(),
        };
        let prepared = prepare(svc, collection, &req)?;
        kin.push((prepared.query.control.clone(), labels.speed, labels.course));
        let outcome = drive(&prepared, mllm, options).await?.map_err(|e| *e);
        items.push(DriveEvalItem {
            outcome,
            gt_action_predicates: labels.action_predicates,
            gt_speed: labels.speed,
            gt_course: labels.course,
            gt_action: labels.action,
            gt_justification: labels.justification,
        });
        progress(i + 1);
    }
    let report = score_drive(&items);
    Ok(EvalDriveReport {
        collection: collection.to_string(),
        mllm: mllm.name(),
        options: options.clone(),
        unlabelled,
        kinematic: KinematicBaseline::new(&kin, &report),
        report,
    })
}
