//! Background jobs (index builds, training): a registry the REST API polls.
//!
//! A job runs on its own thread; it reports progress through its [`JobHandle`] and may be
//! cancelled. Jobs live in memory: a restart forgets them (their results, an index generation or a
//! model, are on disk).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use parking_lot::Mutex;
use serde::Serialize;

use crate::backend_types::IndexOutcome;
use crate::train::TrainOutcome;

/// What kind of work a job does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    /// An index build.
    Index,
    /// Projector training.
    Train,
    /// Training the learned driving policy (defined by the drive layer).
    TrainPolicy,
}

/// What a finished job produced.
#[derive(Debug, Clone, Serialize)]
#[serde(untagged)]
pub enum JobOutput {
    Index(IndexOutcome),
    Train(TrainOutcome),
    /// The report of work a layer above defines (the learned policy's training), rendered as
    /// it would be answered: this crate does not know its type.
    Report(serde_json::Value),
}

#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error("no job {0}")]
    NotFound(u64),
    #[error("no {kind:?} job {id} for collection {collection:?}")]
    NotFoundFor {
        id: u64,
        kind: JobKind,
        collection: String,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

#[derive(Debug, Clone, Serialize)]
pub struct JobStatus {
    pub id: u64,
    pub kind: JobKind,
    pub collection: String,
    pub state: JobState,
    /// 0..=1 where the job can tell.
    pub progress: f64,
    pub message: String,
    pub result: Option<JobOutput>,
    pub error: Option<String>,
    pub started_unix: u64,
    pub finished_unix: Option<u64>,
}

fn now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// What a running job sees of itself.
#[derive(Clone)]
pub struct JobHandle {
    status: Arc<Mutex<JobStatus>>,
    cancel: Arc<AtomicBool>,
}

impl JobHandle {
    pub fn progress(&self, fraction: f64, message: impl Into<String>) {
        let mut s = self.status.lock();
        s.progress = fraction.clamp(0.0, 1.0);
        s.message = message.into();
    }
    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
    pub fn cancel_flag(&self) -> Arc<AtomicBool> {
        self.cancel.clone()
    }
}

struct Entry {
    status: Arc<Mutex<JobStatus>>,
    cancel: Arc<AtomicBool>,
}

#[derive(Default)]
pub struct Jobs {
    next: AtomicU64,
    jobs: Mutex<BTreeMap<u64, Entry>>,
}

impl Jobs {
    /// Start `work` on a new thread; its `Ok` value becomes the job's result.
    pub fn spawn<F>(&self, kind: JobKind, collection: &str, work: F) -> JobStatus
    where
        F: FnOnce(&JobHandle) -> Result<JobOutput, String> + Send + 'static,
    {
        let id = self.next.fetch_add(1, Ordering::Relaxed) + 1;
        let status = Arc::new(Mutex::new(JobStatus {
            id,
            kind,
            collection: collection.to_string(),
            state: JobState::Running,
            progress: 0.0,
            message: "started".into(),
            result: None,
            error: None,
            started_unix: now(),
            finished_unix: None,
        }));
        let cancel = Arc::new(AtomicBool::new(false));
        let handle = JobHandle {
            status: status.clone(),
            cancel: cancel.clone(),
        };
        self.jobs.lock().insert(
            id,
            Entry {
                status: status.clone(),
                cancel,
            },
        );
        let first = status.lock().clone();
        std::thread::spawn(move || {
            let r = work(&handle);
            let mut s = handle.status.lock();
            s.finished_unix = Some(now());
            match r {
                Ok(v) => {
                    s.state = JobState::Succeeded;
                    s.progress = 1.0;
                    s.message = "done".into();
                    s.result = Some(v);
                }
                Err(e) if handle.cancelled() => {
                    s.state = JobState::Cancelled;
                    s.error = Some(e);
                }
                Err(e) => {
                    tracing::error!(job = s.id, kind = ?s.kind, error = %e, "job failed");
                    s.state = JobState::Failed;
                    s.error = Some(e);
                }
            }
        });
        first
    }

    pub fn get(&self, id: u64) -> Result<JobStatus, JobError> {
        self.jobs
            .lock()
            .get(&id)
            .map(|e| e.status.lock().clone())
            .ok_or(JobError::NotFound(id))
    }

    /// A job of a given kind on a given collection (`GET .../train/{job}`).
    pub fn get_for(&self, id: u64, kind: JobKind, collection: &str) -> Result<JobStatus, JobError> {
        match self.get(id) {
            Ok(j) if j.kind == kind && j.collection == collection => Ok(j),
            _ => Err(JobError::NotFoundFor {
                id,
                kind,
                collection: collection.to_string(),
            }),
        }
    }

    /// Ask a job to stop.
    pub fn cancel(&self, id: u64) -> Result<(), JobError> {
        let jobs = self.jobs.lock();
        let e = jobs.get(&id).ok_or(JobError::NotFound(id))?;
        e.cancel.store(true, Ordering::Relaxed);
        Ok(())
    }

    /// Ask every running job to stop (a server shutting down); returns how many were running.
    pub fn cancel_all(&self) -> usize {
        let jobs = self.jobs.lock();
        let mut n = 0;
        for e in jobs.values() {
            if e.status.lock().state == JobState::Running {
                e.cancel.store(true, Ordering::Relaxed);
                n += 1;
            }
        }
        n
    }

    /// Ask every running job on a collection to stop; returns how many were asked.
    pub fn cancel_for(&self, collection: &str) -> usize {
        let jobs = self.jobs.lock();
        let mut n = 0;
        for e in jobs.values() {
            let s = e.status.lock();
            if s.state == JobState::Running && s.collection == collection {
                e.cancel.store(true, Ordering::Relaxed);
                n += 1;
            }
        }
        n
    }

    /// The ids of the jobs still running on a collection.
    pub fn running_for(&self, collection: &str) -> Vec<u64> {
        self.jobs
            .lock()
            .values()
            .filter_map(|e| {
                let s = e.status.lock();
                (s.state == JobState::Running && s.collection == collection).then_some(s.id)
            })
            .collect()
    }

    /// How many jobs are still running.
    pub fn running(&self) -> usize {
        self.jobs
            .lock()
            .values()
            .filter(|e| e.status.lock().state == JobState::Running)
            .count()
    }

    pub fn list(&self) -> Vec<JobStatus> {
        self.jobs
            .lock()
            .values()
            .map(|e| e.status.lock().clone())
            .collect()
    }
}
