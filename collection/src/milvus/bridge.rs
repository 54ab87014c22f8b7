//! The collection layer is synchronous (the HTTP server runs it on its blocking pool); the Milvus
//! client is async. Its calls run on one small runtime per process that lives as long as the
//! process (a runtime dropped inside another runtime's worker would panic), and callers wait for
//! them on a channel, which works from any thread.

use std::future::Future;
use std::sync::OnceLock;

use super::MilvusBackendError;

static RUNTIME: OnceLock<Result<tokio::runtime::Runtime, String>> = OnceLock::new();

fn runtime() -> Result<&'static tokio::runtime::Runtime, MilvusBackendError> {
    RUNTIME
        .get_or_init(|| {
            tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .thread_name("milvus-client")
                .enable_all()
                .build()
                .map_err(|e| e.to_string())
        })
        .as_ref()
        .map_err(|e| MilvusBackendError::Runtime(e.clone()))
}

/// Run `fut` on the client runtime and wait for its result. Every Milvus call carries its own
/// deadline, so this never waits longer than the call's timeout.
pub(crate) fn run<T, E>(
    fut: impl Future<Output = Result<T, E>> + Send + 'static,
) -> Result<T, MilvusBackendError>
where
    T: Send + 'static,
    E: Into<MilvusBackendError> + Send + 'static,
{
    let rt = runtime()?;
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    rt.spawn(async move {
        let _ = tx.send(fut.await);
    });
    match rx.recv() {
        Ok(r) => r.map_err(Into::into),
        // The task ended without an answer: it panicked.
        Err(_) => Err(MilvusBackendError::Runtime(
            "a Milvus client task ended without an answer".into(),
        )),
    }
}
