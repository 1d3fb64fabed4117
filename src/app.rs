//! App: wires store, clip cache, workers and router into a running server (used by `serve`, benches and tests).

use crate::config::{Config, Secret, DEFAULT_ENV};
use crate::domain::ExperimentId;
use crate::http::{self, hash_token, new_token, AppState};
use crate::render::ClipStore;
use crate::store::{ExperimentStatus, NewExperiment, Store};
use crate::worker::Workers;
use anyhow::Context;
use std::net::SocketAddr;
use std::sync::Arc;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// How long a shutdown waits for requests still open (a stalled upload, say) before it
/// drops them; under Docker's default 10 s grace before SIGKILL.
pub const DRAIN_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(8);

/// Says at start-up which build runs with which settings, so a log shows what a study ran
/// under (the admin token only as given or generated).
fn log_settings(config: &Config) {
    tracing::info!(
        version = crate::VERSION,
        bind = %config.bind,
        data_dir = %config.data_dir.display(),
        default_env = config.default_env.as_deref().unwrap_or(DEFAULT_ENV),
        start_workers = config.start_workers,
        admin_token = if config.admin_token.is_some() { "given" } else { "generated" },
        lease_ttl_secs = config.lease_ttl_secs,
        max_body_bytes = config.max_body_bytes,
        max_upload_bytes = config.max_upload_bytes,
        trainer_requests_per_s = config.trainer_requests_per_s,
        trainer_burst = config.trainer_burst,
        client_requests_per_s = config.client_requests_per_s,
        client_burst = config.client_burst,
        ip_requests_per_s = config.ip_requests_per_s,
        ip_burst = config.ip_burst,
        clip_cache_mb = config.clip_cache_mb,
        read_timeout_secs = config.read_timeout_secs,
        max_connections = config.max_connections,
        max_connections_per_ip = config.max_connections_per_ip,
        public_url = config
            .public_url
            .as_ref()
            .map_or_else(|| "(from each request's Host)".to_string(), |u| u.origin()),
        trusted_proxies = %config
            .trusted_proxies
            .iter()
            .map(|net| net.to_string())
            .collect::<Vec<_>>()
            .join(","),
        "clicker {} starting",
        crate::VERSION
    );
}

/// Name of the experiment created on first run.
pub const DEFAULT_EXPERIMENT: &str = "default";

/// A server listening on a socket, with its workers.
pub struct App {
    pub addr: SocketAddr,
    pub state: AppState,
    pub admin_token: Secret,
    shutdown: Option<oneshot::Sender<()>>,
    server: Option<JoinHandle<std::io::Result<()>>>,
    housekeeping: JoinHandle<()>,
    /// Held while the app lives: a second server on the same data directory is refused.
    _data_dir_lock: std::fs::File,
}

/// The lock file that keeps two servers off one data directory.
pub const LOCK_FILE: &str = "clicker.lock";

/// Creates `data_dir` if needed and takes its lock, or says which directory is in use.
/// Two servers on one database would each run every experiment's worker, interleaving
/// contradictory curves and policies. The commands that only read (`backup`, `export`,
/// `render`) take no lock and run beside a server.
fn lock_data_dir(data_dir: &std::path::Path) -> anyhow::Result<std::fs::File> {
    crate::store::create_private_dir(data_dir)
        .with_context(|| format!("cannot create the data directory {}", data_dir.display()))?;
    let path = data_dir.join(LOCK_FILE);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(anyhow::anyhow!(
            "another clicker server is using the data directory {}; stop it first, or give \
             this one another --data-dir",
            data_dir.display()
        )),
        Err(std::fs::TryLockError::Error(e)) => {
            Err(anyhow::Error::new(e).context(format!("cannot lock {}", path.display())))
        }
    }
}

impl App {
    /// Opens the database (creating it), makes the default experiment if there is none,
    /// binds the socket, starts workers of running experiments, and serves.
    pub async fn start(config: Config) -> anyhow::Result<App> {
        config
            .validate()
            .map_err(|e| anyhow::anyhow!("invalid configuration: {e}"))?;
        log_settings(&config);
        // An unknown environment is refused before anything is made on disk.
        if let Some(env) = &config.default_env {
            crate::sim::try_make(env)?;
        }
        // The data directory first (one server to it), then the address: a start that fails
        // on either has changed nothing, the admin token of a server running there included.
        let data_dir_lock = lock_data_dir(&config.data_dir)?;
        let listener = tokio::net::TcpListener::bind(config.bind)
            .await
            .with_context(|| format!("cannot listen on {}", config.bind))?;
        let store = Store::open(&config.data_dir).await.with_context(|| {
            let room = match free_bytes(&config.data_dir) {
                // SQLite says "disk I/O error" when its -shm file cannot grow.
                Some(free) if free < 16 * 1024 * 1024 => {
                    format!(" (the disk is full: {} KB free there)", free / 1024)
                }
                _ => String::new(),
            };
            format!(
                "cannot open the database in {}{room}",
                config.data_dir.display()
            )
        })?;
        let clips = Arc::new(ClipStore::new(config.data_dir.join("clips"))?);
        warn_of_missing_uploads(&store, &clips).await;
        let admin_token = match &config.admin_token {
            Some(token) => token.clone(),
            None => {
                let token = Secret::new(new_token());
                // Printed once so the researcher can use it; it is never logged again.
                crate::logging::announce(
                    &format!(
                        "admin token (set CLICKER_ADMIN_TOKEN to choose one): {}",
                        token.expose()
                    ),
                    serde_json::json!({"admin_token": token.expose()}),
                );
                token
            }
        };
        store
            .set_admin_token_hash(&hash_token(admin_token.expose()))
            .await
            .with_context(|| {
                format!(
                    "cannot write to the database in {} (may this user write to it and its \
                     directory?)",
                    config.data_dir.display()
                )
            })?;
        ensure_default_experiment(&store, &config).await?;

        let addr = listener.local_addr()?;
        let state = AppState {
            store: store.clone(),
            clips,
            config: Arc::new(config),
            workers: Workers::new(),
        };
        if state.config.start_workers {
            start_workers(&state).await?;
        }
        let housekeeping = tokio::spawn(housekeeping(
            store.clone(),
            state.clips.clone(),
            state.config.clip_cache_mb.saturating_mul(1024 * 1024),
        ));
        let (tx, rx) = oneshot::channel::<()>();
        let router = http::router(state.clone());
        let limits = http::server::ConnectionLimits {
            read_timeout: std::time::Duration::from_secs(state.config.read_timeout_secs),
            max_connections: state.config.max_connections,
            max_connections_per_ip: state.config.max_connections_per_ip,
            trusted_proxies: state.config.trusted_proxies.clone(),
        };
        let server = tokio::spawn(http::server::serve(listener, router, limits, async {
            let _ = rx.await;
        }));
        tracing::info!("listening on http://{addr}");
        Ok(App {
            addr,
            state,
            admin_token,
            shutdown: Some(tx),
            server: Some(server),
            housekeeping,
            _data_dir_lock: data_dir_lock,
        })
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Starts the worker of one experiment (e.g. one created after start-up).
    pub fn start_worker(&self, experiment: ExperimentId) {
        self.state
            .workers
            .start(self.state.worker_context(), experiment);
    }

    /// Waits until the server stops by itself (it only does on error) or `signal` fires.
    pub async fn serve_until(
        mut self,
        signal: impl std::future::Future<Output = ()>,
    ) -> anyhow::Result<()> {
        let server = self.server.take();
        if let Some(mut server) = server {
            tokio::select! {
                result = &mut server => { result??; }
                _ = signal => {
                    tracing::info!("shutting down: draining requests and checkpointing workers");
                    if let Some(tx) = self.shutdown.take() { let _ = tx.send(()); }
                    // Workers checkpoint while requests drain, so a stalled client can delay
                    // neither the checkpoint nor, past DRAIN_TIMEOUT, the exit.
                    let drain = async {
                        match tokio::time::timeout(DRAIN_TIMEOUT, &mut server).await {
                            Ok(result) => result?.map_err(anyhow::Error::from),
                            Err(_) => {
                                tracing::warn!(
                                    "requests still open {} s after the signal are dropped",
                                    DRAIN_TIMEOUT.as_secs()
                                );
                                server.abort();
                                Ok(())
                            }
                        }
                    };
                    let (drained, ()) = tokio::join!(drain, self.stop_workers());
                    drained?;
                }
            }
        }
        self.stop_workers().await;
        self.state.store.close().await;
        Ok(())
    }

    /// Stops accepting requests, drains them, checkpoints workers and closes the database.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(server) = self.server.take() {
            server.await??;
        }
        self.stop_workers().await;
        self.state.store.close().await;
        Ok(())
    }

    async fn stop_workers(&self) {
        self.housekeeping.abort();
        let workers = self.state.workers.clone();
        let _ = tokio::task::spawn_blocking(move || workers.shutdown()).await;
    }
}

/// How long an anonymous visitor who does no work keeps their identity.
const VISITOR_GRACE_MS: i64 = 24 * 3600 * 1000;

/// Every minute: drops expired leases and sessions, and anonymous visitors who did nothing
/// for a day, so none of those tables grows without bound (expired rows already hold
/// nothing back; the lease query ignores them).
/// Bytes free for this user on the filesystem holding `dir` (or its nearest existing
/// ancestor); `None` where that cannot be told.
fn free_bytes(dir: &std::path::Path) -> Option<u64> {
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        let existing = dir.ancestors().find(|d| d.exists())?;
        let path = std::ffi::CString::new(existing.as_os_str().as_bytes()).ok()?;
        // SAFETY: statvfs writes the struct passed to it and reads a NUL-terminated path.
        let mut stats: libc::statvfs = unsafe { std::mem::zeroed() };
        if unsafe { libc::statvfs(path.as_ptr(), &mut stats) } != 0 {
            return None;
        }
        // The field types differ between platforms (u64 on 64-bit Linux).
        #[allow(clippy::unnecessary_cast)]
        Some((stats.f_bavail as u64).saturating_mul(stats.f_frsize as u64))
    }
    #[cfg(not(unix))]
    {
        let _ = dir;
        None
    }
}

/// Says which experiments' uploaded clips are not in `clips/`: they exist nowhere else, so
/// a database restored without its clips directory serves pairs no one can play.
async fn warn_of_missing_uploads(store: &Store, clips: &Arc<ClipStore>) {
    match http::clips::missing_uploads(store, clips).await {
        Ok(missing) => {
            for m in missing.iter().filter(|m| m.missing > 0) {
                tracing::warn!(
                    experiment = %m.experiment,
                    uploaded = m.uploaded,
                    missing = m.missing,
                    "uploaded clips are missing from {} (a database restored without its \
                     clips directory?): their pairs and watch clips cannot be played; copy \
                     clips/ back from where the database came from",
                    clips.dir().display()
                );
            }
        }
        Err(e) => tracing::warn!(error = %e, "cannot check the uploaded clips"),
    }
}

async fn housekeeping(store: Store, clips: Arc<crate::render::ClipStore>, clip_budget_bytes: u64) {
    let mut every = tokio::time::interval(std::time::Duration::from_secs(60));
    loop {
        every.tick().await;
        if let Some(gone) = store.database_file_gone() {
            tracing::error!("{gone}");
        }
        match http::clips::prune(&store, &clips, clip_budget_bytes).await {
            Ok(p) if p.removed > 0 => {
                tracing::info!(
                    removed = p.removed,
                    freed_bytes = p.removed_bytes,
                    kept_bytes = p.kept_bytes,
                    "clip cache pruned"
                )
            }
            Ok(_) => {}
            Err(e) => tracing::warn!(error = %e, "cannot prune the clip cache"),
        }
        if let Err(e) = store.delete_expired_leases().await {
            tracing::warn!(error = %e, "cannot delete expired leases");
        }
        if let Err(e) = store.delete_expired_sessions().await {
            tracing::warn!(error = %e, "cannot delete expired sessions");
        }
        let a_day_ago = crate::store::now_ms() - VISITOR_GRACE_MS;
        match store.forget_idle_visitors(a_day_ago, 1000).await {
            Ok(n) if n > 0 => tracing::info!(forgotten = n, "idle anonymous visitors forgotten"),
            Ok(_) => {}
            Err(e) => tracing::warn!(error = %e, "cannot forget idle visitors"),
        }
    }
}

async fn start_workers(state: &AppState) -> anyhow::Result<()> {
    for experiment in state.store.list_experiments().await? {
        match experiment.status {
            // A client's experiment whose labels were all in before a restart of the
            // release that left it running.
            ExperimentStatus::Running if experiment.env_id == http::EXTERNAL_ENV => {
                http::crowd::finish_external_at_budget(state, &experiment).await?;
            }
            ExperimentStatus::Running => state.start_worker(&experiment),
            // Stopped by an error before this start: nothing else would say so here.
            ExperimentStatus::Failed => tracing::warn!(
                experiment = %experiment.id,
                error = experiment.error.as_deref().unwrap_or("unknown"),
                "experiment failed before this start and stays stopped: once the cause is \
                 fixed, resume it on its dashboard page or with POST \
                 /api/v1/experiments/{}/resume",
                experiment.id
            ),
            _ => {}
        }
    }
    Ok(())
}

async fn ensure_default_experiment(store: &Store, config: &Config) -> anyhow::Result<()> {
    let experiments = store.list_experiments().await?;
    if !experiments.is_empty() {
        // The environment setting makes the first experiment only: say so rather than
        // serve the old one as if the new setting had been taken.
        if let Some(env) = &config.default_env {
            if !experiments.iter().any(|e| &e.env_id == env) {
                tracing::warn!(
                    "the environment setting ({env}) only chooses the default experiment of a \
                     new data directory, and {} already has experiments (none on {env}): \
                     create one on the dashboard, or start with a new --data-dir",
                    config.data_dir.display()
                );
            }
        }
        return Ok(());
    }
    let env = config.default_env.as_deref().unwrap_or(DEFAULT_ENV);
    crate::sim::try_make(env)?;
    config
        .default_experiment
        .validate()
        .map_err(|e| anyhow::anyhow!("default experiment: {e}"))?;
    crate::worker::learner_config(env, &config.default_experiment)
        .map_err(|e| anyhow::anyhow!("default experiment: {e}"))?;
    let id = store
        .create_experiment(&NewExperiment {
            name: DEFAULT_EXPERIMENT.into(),
            env_id: env.to_string(),
            config_json: serde_json::to_string(&crate::worker::config_as_run(
                env,
                &config.default_experiment,
            ))?,
        })
        .await?;
    tracing::info!(experiment = %id, env, "created the default experiment");
    Ok(())
}
