//! Scoring drives on labelled situations (`eval drive`), next to a kinematic peer on the same rows.

use serde::Serialize;

use safeauto_pipeline::eval::{
    drive as score_drive, drivelm as score_drivelm, signal_metrics, DriveEvalItem, DriveLmEvalItem,
    DriveLmReport, DriveReport, SignalMetrics,
};
use safeauto_pipeline::Mllm;

use crate::drive::{DriveOptions, DriveRequest};
use crate::error::DriveServiceError;
use crate::family::{prepare_as, Bddx, DriveLm};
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
        let prepared = prepare_as::<Bddx>(retriever, &req)?;
        kin.push((prepared.query.control.clone(), labels.speed, labels.course));
        let outcome = prepared.drive(mllm, options).await?.map_err(|e| *e);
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

/// A DriveLM situation to drive, with the letter of its question's right answer (`None`: the row
/// carries no answer; counted, never silently skipped).
#[derive(Debug, Clone)]
pub struct LabelledDriveLm {
    pub situation: Situation,
    pub answer: Option<char>,
}

/// The `eval drive` report of a DriveLM collection: the paper's behaviour accuracies (overall,
/// speed, steering) after the MLN stage, the overall one before it, and the same for a peer
/// answerer on the same rows.
#[derive(Debug, Clone, Serialize)]
pub struct EvalDriveLmReport {
    pub collection: String,
    pub mllm: String,
    pub options: DriveOptions,
    pub unlabelled: usize,
    #[serde(flatten)]
    pub report: DriveLmReport,
    pub peer: Option<DriveLmPeer>,
}

/// The peer's numbers; the ratio above 1 means the evaluated answerer is more accurate.
#[derive(Debug, Clone, Serialize)]
pub struct DriveLmPeer {
    pub mllm: String,
    #[serde(flatten)]
    pub report: DriveLmReport,
    pub accuracy_ratio: Option<f64>,
}

/// Drives every DriveLM situation with `mllm` (and `peer`, when given) and scores the chosen
/// options. Retrieval runs inline (blocking), as in [`eval_drive`].
pub async fn eval_drivelm(
    retriever: &dyn Retriever,
    collection: &str,
    rows: &[LabelledDriveLm],
    mllm: &dyn Mllm,
    peer: Option<&dyn Mllm>,
    options: &DriveOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<EvalDriveLmReport, DriveServiceError> {
    let answerers: Vec<&dyn Mllm> = std::iter::once(mllm).chain(peer).collect();
    let mut items: Vec<Vec<DriveLmEvalItem>> =
        vec![Vec::with_capacity(rows.len()); answerers.len()];
    let mut unlabelled = 0;
    for (i, row) in rows.iter().enumerate() {
        let Some(answer) = row.answer else {
            unlabelled += 1;
            continue;
        };
        let req = DriveRequest {
            situation: row.situation.clone(),
            options: options.clone(),
        };
        let p = prepare_as::<DriveLm>(retriever, &req)?;
        for (m, out) in answerers.iter().zip(items.iter_mut()) {
            let outcome = p.drive(*m, options).await?.map_err(|e| *e);
            out.push(DriveLmEvalItem {
                outcome,
                question: p.query.behavior_question.clone(),
                answer,
            });
        }
        progress(i + 1);
    }
    let report = score_drivelm(&items[0]);
    let peer = peer.zip(items.get(1)).map(|(m, items)| {
        let r = score_drivelm(items);
        DriveLmPeer {
            mllm: m.name(),
            accuracy_ratio: (r.accuracy > 0.0).then(|| report.accuracy / r.accuracy),
            report: r,
        }
    });
    Ok(EvalDriveLmReport {
        collection: collection.to_string(),
        mllm: mllm.name(),
        options: options.clone(),
        unlabelled,
        report,
        peer,
    })
}
