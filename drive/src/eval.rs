//! Scoring drives on labelled situations (`eval drive`), next to a kinematic peer on the same rows.

use serde::Serialize;

use safeauto_pipeline::eval::{
    drive as score_drive, signal_metrics, DriveEvalItem, DriveReport, SignalMetrics,
};
use safeauto_pipeline::Mllm;

use crate::drive::{drive, prepare, DriveOptions, DriveRequest};
use crate::error::DriveServiceError;
use crate::retrieve::{Retriever, Situation};

/// The recorded outcome of a labelled situation, for scoring a drive.
#[derive(Debug, Clone)]
pub struct Labels {
    pub action_predicates: Vec<String>,
    pub speed: f64,
    /// Halved, as stored.
    pub course: f64,
    pub action: Option<String>,
    pub justification: Option<String>,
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

/// A labelled situation to drive and score.
#[derive(Debug, Clone)]
pub struct LabelledSituation {
    pub situation: Situation,
    /// `None`: the row carries no labels (counted, never silently skipped).
    pub labels: Option<Labels>,
}

/// Drives every situation and scores the outcomes. Retrieval runs inline (blocking), so call this
/// from a CLI runtime, not from a server worker. `progress(done)` after each row.
pub async fn eval_drive(
    retriever: &dyn Retriever,
    collection: &str,
    rows: &[LabelledSituation],
    mllm: &dyn Mllm,
    options: &DriveOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<EvalDriveReport, DriveServiceError> {
    let mut items = Vec::with_capacity(rows.len());
    let mut kin = Vec::with_capacity(rows.len());
    let mut unlabelled = 0;
    for (i, row) in rows.iter().enumerate() {
        let Some(labels) = &row.labels else {
            unlabelled += 1;
            continue;
        };
        let req = DriveRequest {
            situation: row.situation.clone(),
            options: options.clone(),
        };
        let prepared = prepare(retriever, &req)?;
        kin.push((prepared.query.control.clone(), labels.speed, labels.course));
        let outcome = drive(&prepared, mllm, options).await?.map_err(|e| *e);
        items.push(DriveEvalItem {
            outcome,
            gt_action_predicates: labels.action_predicates.clone(),
            gt_speed: labels.speed,
            gt_course: labels.course,
            gt_action: labels.action.clone(),
            gt_justification: labels.justification.clone(),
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
