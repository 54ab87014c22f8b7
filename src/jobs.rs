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
use serde_json::Value;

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
    pub kind: String,
    pub collection: String,
    pub state: JobState,
    /// 0..=1 where the job can tell.
    pub progress: f64,
    pub message: String,
    pub result: Option<Value>,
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
    pub fn spawn<F>(&self, kind: &str, collection: &str, work: F) -> JobStatus
    where
        F: FnOnce(&JobHandle) -> Result<Value, String> + Send + 'static,
    {
        let id = self.next.fetch_add(1, Ordering::Relaxed) + 1;
        let status = Arc::new(Mutex::new(JobStatus {
            id,
            kind: kind.to_string(),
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
                    tracing::error!(job = s.id, kind = %s.kind, error = %e, "job failed");
                    s.state = JobState::Failed;
                    s.error = Some(e);
                }
            }
        });
        first
    }

    pub fn get(&self, id: u64) -> Option<JobStatus> {
        self.jobs.lock().get(&id).map(|e| e.status.lock().clone())
    }

    /// Ask a job to stop; returns false for an unknown id.
    pub fn cancel(&self, id: u64) -> bool {
        match self.jobs.lock().get(&id) {
            Some(e) => {
                e.cancel.store(true, Ordering::Relaxed);
                true
            }
            None => false,
        }
    }

    pub fn list(&self) -> Vec<JobStatus> {
        self.jobs
            .lock()
            .values()
            .map(|e| e.status.lock().clone())
            .collect()
    }
}
