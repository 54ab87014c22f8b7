//! `serve`: its flags (each also an environment variable and a key of `--config FILE.toml`, see
//! `config.rs`), and the server's life: bind, open the collections, serve, stop on a signal.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Args;

use super::{drive, CliError, DataDir};
use crate::http::{ApiKey, ApiKeys};

/// Timeouts, caps and the Host allow-list of `serve`.
#[derive(Args, Debug, Clone)]
pub struct ServeLimits {
    /// Host names (or IP literals) the server answers for, comma-separated; `*` for any.
    /// Default: the loopback names when bound to a loopback address, any host otherwise.
    #[arg(long, env = "SAFEAUTO_ALLOWED_HOSTS")]
    pub allowed_hosts: Option<String>,
    /// Seconds a connection may take to send a request head, counted from when it is accepted
    /// or from the end of its previous answer (so it also closes idle keep-alive connections).
    #[arg(long, env = "SAFEAUTO_HEADER_TIMEOUT_S", default_value_t = 10.0)]
    pub header_timeout_s: f64,
    /// Seconds a request body may take to arrive in full (408 past it).
    #[arg(long, env = "SAFEAUTO_BODY_TIMEOUT_S", default_value_t = 60.0)]
    pub body_timeout_s: f64,
    /// Seconds a query or batch query may run (503 `deadline_exceeded` past it).
    #[arg(long, env = "SAFEAUTO_QUERY_TIMEOUT_S", default_value_t = 30.0)]
    pub query_timeout_s: f64,
    /// Connections served at once; the next are answered 503 `overloaded` and closed.
    #[arg(long, env = "SAFEAUTO_MAX_CONNECTIONS", default_value_t = 512)]
    pub max_connections: usize,
    /// On SIGTERM or SIGINT, seconds to let in-flight requests and jobs finish.
    #[arg(long, env = "SAFEAUTO_SHUTDOWN_GRACE_S", default_value_t = 30.0)]
    pub shutdown_grace_s: f64,
    /// Memory budget of one training job, in MiB: a job whose estimate is larger is refused
    /// before it starts.
    #[arg(long, env = "SAFEAUTO_JOB_MEMORY_MB", default_value_t = 4096)]
    pub job_memory_mb: u64,
    /// Live rows in a collection's memory tail that start a compaction into a segment (it runs in
    /// the background; writers wait only when the tail reaches twice this).
    #[arg(long, env = "SAFEAUTO_COMPACT_ROWS", default_value_t = safeauto_storage::collection::DEFAULT_COMPACT_ROWS)]
    pub compact_rows: usize,
    /// MiB of write-ahead log that start a compaction, whatever the row count.
    #[arg(long, env = "SAFEAUTO_COMPACT_WAL_MB", default_value_t = safeauto_storage::collection::DEFAULT_COMPACT_WAL_BYTES >> 20)]
    pub compact_wal_mb: u64,
}

fn seconds(flag: &str, s: f64) -> Result<std::time::Duration, CliError> {
    std::time::Duration::try_from_secs_f64(s)
        .ok()
        .filter(|d| !d.is_zero())
        .ok_or_else(|| CliError::Input(format!("--{flag}: expected a positive number of seconds")))
}

impl ServeLimits {
    fn limits(&self, addr: &SocketAddr) -> Result<crate::http::Limits, CliError> {
        use crate::http::AllowedHosts;
        if self.max_connections == 0 {
            return Err(CliError::Input("--max-connections: at least 1".into()));
        }
        Ok(crate::http::Limits {
            allowed_hosts: std::sync::Arc::new(
                self.allowed_hosts
                    .as_deref()
                    .map_or_else(|| AllowedHosts::default_for(addr), AllowedHosts::parse),
            ),
            header_timeout: seconds("header-timeout-s", self.header_timeout_s)?,
            body_timeout: seconds("body-timeout-s", self.body_timeout_s)?,
            query_deadline: seconds("query-timeout-s", self.query_timeout_s)?,
            max_connections: self.max_connections,
            shutdown_grace: seconds("shutdown-grace-s", self.shutdown_grace_s)?,
        })
    }
}

/// The flags of `serve`. Every one can also come from its environment variable or from the
/// `--config` file; a flag beats the environment, which beats the file, which beats the default.
#[derive(Args, Debug, Clone)]
pub struct ServeArgs {
    /// A TOML file of serve settings: the keys are the flag names (`addr = "0.0.0.0:7878"`,
    /// `api-key = "..."`, `max-body-mb = 16`); an unknown key is an error.
    #[arg(long, env = "SAFEAUTO_CONFIG")]
    pub config: Option<PathBuf>,
    /// Print the settings serve would run with (each with where it came from: flag, env, file or
    /// default; keys only as set or unset) as JSON, and exit.
    #[arg(long)]
    pub print_config: bool,
    #[command(flatten)]
    pub data: DataDir,
    /// Address and port to listen on. A non-loopback address needs an API key or
    /// `--allow-unauthenticated`.
    #[arg(long, env = "SAFEAUTO_ADDR", default_value = "127.0.0.1:7878")]
    pub addr: SocketAddr,
    /// Largest accepted request body, in MiB.
    #[arg(long, env = "SAFEAUTO_MAX_BODY_MB", default_value_t = 64)]
    pub max_body_mb: usize,
    /// The full-access API key: every route but the probes then needs it (or the read-only key
    /// for reads), as `api-key: KEY` or `Authorization: Bearer KEY`. Prefer the environment
    /// variable or the config file: a flag shows in the process list.
    #[arg(long, env = "SAFEAUTO_API_KEY", hide_env_values = true)]
    pub api_key: Option<ApiKey>,
    /// A key for queries and reads only (GET routes, query, query/batch, prompt, verify, get,
    /// scroll, count, export); writes with it are 403. Needs `--api-key` too.
    #[arg(long, env = "SAFEAUTO_READ_ONLY_API_KEY", hide_env_values = true)]
    pub read_only_api_key: Option<ApiKey>,
    /// Serve a non-loopback address without any API key (refused otherwise): everyone who can
    /// reach it may read, write and delete.
    #[arg(long, env = "SAFEAUTO_ALLOW_UNAUTHENTICATED")]
    pub allow_unauthenticated: bool,
    #[command(flatten)]
    pub limits: ServeLimits,
    /// The MLLM `/drive` uses.
    #[command(flatten)]
    pub mllm: drive::MllmArgs,
    /// The merged settings, filled in by [`super::parse`] for `--print-config`.
    #[arg(skip)]
    pub resolved: Option<serde_json::Value>,
}

/// Resolves on SIGTERM (how containers, systemd and Kubernetes stop a service) or SIGINT.
async fn stop_signal() -> &'static str {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => tokio::select! {
                _ = term.recv() => "SIGTERM",
                _ = tokio::signal::ctrl_c() => "SIGINT",
            },
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for SIGTERM; only SIGINT stops the server");
                let _ = tokio::signal::ctrl_c().await;
                "SIGINT"
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
        "SIGINT"
    }
}

pub fn serve(a: ServeArgs) -> Result<(), CliError> {
    if a.print_config {
        super::emit(true, &a.resolved.unwrap_or_default(), String::new);
        return Ok(());
    }
    let addr = a.addr;
    let keys = ApiKeys::new(a.api_key.as_ref(), a.read_only_api_key.as_ref())
        .map_err(|e| CliError::Input(format!("--read-only-api-key: {e}")))?;
    let pipeline = a.mllm.pipeline()?;
    let server_limits = a.limits.limits(&addr)?;
    let grace = server_limits.shutdown_grace;
    let cfg = crate::http::ServerConfig {
        max_body: a.max_body_mb << 20,
        pipeline,
        limits: server_limits,
        keys,
        allow_unauthenticated: a.allow_unauthenticated,
    };
    let rt = tokio::runtime::Runtime::new()
        .map_err(|e| CliError::Other(format!("tokio runtime: {e}")))?;
    let dir = a.data.data;
    let job_memory = a.limits.job_memory_mb.saturating_mul(1 << 20);
    if a.limits.compact_rows == 0 || a.limits.compact_wal_mb == 0 {
        return Err(CliError::Input(
            "--compact-rows and --compact-wal-mb: at least 1".into(),
        ));
    }
    let compaction = safeauto_storage::CompactionPolicy {
        rows: a.limits.compact_rows,
        wal_bytes: a.limits.compact_wal_mb.saturating_mul(1 << 20),
    };
    let open =
        move || -> Result<safeauto_collection::Service, safeauto_collection::CollectionError> {
            let svc = crate::data::open_with(&dir, compaction)?;
            svc.set_job_memory_budget(job_memory);
            Ok(svc)
        };
    let run = rt.block_on(async move {
        // Bound before the collections open, so probes answer during a long log replay.
        let opening = crate::http::start_opening(addr, cfg, open).await?;
        let server = tokio::select! {
            r = opening.ready() => r?,
            signal = stop_signal() => {
                tracing::info!(signal, "stopped while opening the collections");
                return Ok(());
            }
        };
        // Tests and scripts read this line to learn the port when binding to :0; it comes once
        // every collection is open and the full API serves.
        println!("listening on {}", server.base_url());
        let jobs_svc = server.svc.clone();
        let signal = stop_signal().await;
        let cancelled = jobs_svc.jobs.cancel_all();
        tracing::info!(signal, cancelled_jobs = cancelled, "shutting down");
        let t0 = std::time::Instant::now();
        server.stop().await?;
        // Cancelled jobs stop at their next batch; a job past the grace is cut off by the exit,
        // which leaves its collection as it was (nothing is activated).
        while jobs_svc.jobs.running() > 0 && t0.elapsed() < grace {
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
        tracing::info!("stopped");
        Ok::<(), crate::http::StartError>(())
    });
    // Dropping the last handle closes every collection (its log is fsync'ed per write). A stop
    // during the open leaves the opening thread behind; the exit ends it (opening writes nothing
    // a restart does not redo).
    rt.shutdown_timeout(std::time::Duration::from_millis(100));
    match run {
        Ok(()) => Ok(()),
        Err(crate::http::StartError::Open(e)) => Err(e.into()),
        Err(e) => Err(CliError::Other(format!(
            "server on {addr}: {}",
            crate::http::error::chain(&e)
        ))),
    }
}
