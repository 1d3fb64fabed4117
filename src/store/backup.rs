//! Online backups (`VACUUM INTO` a new file) and, for tests, a cap on the database's size.

use super::{Store, StoreError};
use serde::Serialize;
use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{ConnectOptions, Connection};
use std::path::{Path, PathBuf};

/// Why a backup was not written.
#[derive(Debug, thiserror::Error)]
pub enum BackupError {
    #[error("{} already exists; a backup never overwrites a file, choose a new name", .0.display())]
    Exists(PathBuf),
    #[error("the backup path {} is not valid UTF-8", .0.display())]
    BadPath(PathBuf),
    #[error("the backup failed: {0}")]
    Store(#[from] StoreError),
    #[error("cannot write the backup {}: {error}", .path.display())]
    Write { path: PathBuf, error: StoreError },
}

/// What a finished backup holds, counted in the copy itself.
#[derive(Debug, Clone, Serialize)]
pub struct BackupReport {
    pub path: PathBuf,
    pub bytes: u64,
    pub experiments: i64,
    pub labels: i64,
    pub presses: i64,
    pub tasks: i64,
    /// The newest migration the copy's schema has (0 without any): the clicker that opens
    /// it must be of that schema or newer.
    pub schema: i64,
    /// `PRAGMA quick_check` of the copy: "ok" when it is sound.
    pub check: String,
}

impl Store {
    /// Writes a consistent copy of the database to `out`, a file that must not exist yet.
    /// `VACUUM INTO` reads one snapshot (WAL mode lets the server keep writing meanwhile)
    /// and writes a compact database without a WAL, ready to be opened as `clicker.db`.
    pub async fn backup_to(&self, out: &Path) -> Result<BackupReport, BackupError> {
        if out.exists() {
            return Err(BackupError::Exists(out.to_path_buf()));
        }
        // Written and checked under a temporary name beside `out`, fsynced, then linked to
        // `out` (which fails rather than replace a file made meanwhile): an interrupted or
        // failed copy never lies under the name of a backup.
        let name = out
            .file_name()
            .and_then(|n| n.to_str())
            .ok_or_else(|| BackupError::BadPath(out.to_path_buf()))?;
        remove_abandoned_partials(out, name);
        let partial = out.with_file_name(format!(".{name}.partial-{}", std::process::id()));
        let result = self.backup_via(&partial, out).await;
        let _ = std::fs::remove_file(&partial);
        result
    }

    async fn backup_via(&self, partial: &Path, out: &Path) -> Result<BackupReport, BackupError> {
        let target = partial
            .to_str()
            .ok_or_else(|| BackupError::BadPath(out.to_path_buf()))?;
        sqlx::query("VACUUM INTO ?")
            .bind(target)
            .execute(self.pool())
            .await
            .map_err(|error| BackupError::Write {
                path: out.to_path_buf(),
                error,
            })?;
        let report = Self::count_and_check(partial, out).await?;
        if report.check != "ok" {
            return Ok(report); // the caller refuses it; nothing is left under `out`
        }
        let io = |e: std::io::Error| BackupError::Write {
            path: out.to_path_buf(),
            error: StoreError::Io(e),
        };
        // The copy holds what the database does: its owner's alone, wherever it is put.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(partial, std::fs::Permissions::from_mode(0o600))
                .map_err(io)?;
        }
        std::fs::File::open(partial)
            .and_then(|f| f.sync_all())
            .map_err(io)?;
        std::fs::hard_link(partial, out).map_err(|e| {
            if e.kind() == std::io::ErrorKind::AlreadyExists {
                BackupError::Exists(out.to_path_buf())
            } else {
                io(e)
            }
        })?;
        let dir = match out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        std::fs::File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(io)?;
        Ok(report)
    }

    /// What the copy at `copy_path` holds, and its `quick_check`, reported as `out`.
    async fn count_and_check(copy_path: &Path, out: &Path) -> Result<BackupReport, BackupError> {
        let bytes = std::fs::metadata(copy_path).map_err(StoreError::Io)?.len();
        let mut copy = SqliteConnectOptions::new()
            .filename(copy_path)
            .read_only(true)
            .connect()
            .await?;
        let mut counts = [0i64; 4];
        for (n, table) in counts
            .iter_mut()
            .zip(["experiments", "labels", "presses", "tasks"])
        {
            // An older schema may lack a table (presses came later): none of it.
            let exists: bool = sqlx::query_scalar(
                "SELECT EXISTS (SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?)",
            )
            .bind(table)
            .fetch_one(&mut copy)
            .await?;
            if !exists {
                continue;
            }
            let sql = format!("SELECT COUNT(*) FROM {table}");
            *n = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
                .fetch_one(&mut copy)
                .await?;
        }
        let [experiments, labels, presses, tasks] = counts;
        let schema = super::applied_schema(&mut copy).await?;
        let check: String = sqlx::query_scalar("PRAGMA quick_check")
            .fetch_one(&mut copy)
            .await?;
        copy.close().await?;
        Ok(BackupReport {
            path: out.to_path_buf(),
            bytes,
            experiments,
            labels,
            presses,
            tasks,
            schema,
            check,
        })
    }

    /// Caps the database at its current size (`Some(0)`), `Some(extra)` pages beyond it, or
    /// lifts the cap (`None`), on every connection of the pool and the writer's: writes that need a new page
    /// then fail with SQLITE_FULL, as on a full disk. For tests of that path.
    #[doc(hidden)]
    pub async fn cap_database_pages(&self, extra: Option<u64>) -> Result<u64, StoreError> {
        let pool = self.pool();
        // Holding every connection at once reaches each one the pool has or will make.
        let mut held = Vec::new();
        for _ in 0..pool.options().get_max_connections() {
            held.push(pool.acquire().await?);
        }
        let mut cap = 0;
        for conn in &mut held {
            cap = cap_pages_in(conn, extra).await?;
        }
        // The writer's own connection (labels and leases) too.
        cap = cap.max(self.writer().cap_pages(extra).await?);
        Ok(cap)
    }

    /// `PRAGMA integrity_check`: "ok", or the problems found.
    pub async fn integrity_check(&self) -> Result<String, StoreError> {
        let rows: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_all(self.pool())
            .await?;
        Ok(rows.join("; "))
    }
}

/// Sets `PRAGMA max_page_count` on one pool connection: `extra` pages above its current
/// size, or SQLite's own ceiling for `None`; returns the cap in force.
async fn cap_pages_in(
    conn: &mut sqlx::SqliteConnection,
    extra: Option<u64>,
) -> Result<u64, StoreError> {
    let pages: i64 = sqlx::query_scalar("PRAGMA page_count")
        .fetch_one(&mut *conn)
        .await?;
    let sql = format!("PRAGMA max_page_count = {}", page_cap(pages, extra));
    Ok(sqlx::query_scalar::<_, i64>(sqlx::AssertSqlSafe(sql))
        .fetch_one(&mut *conn)
        .await? as u64)
}

/// The page cap for a database of `pages` pages: `extra` above it, or SQLite's own ceiling
/// for `None` (it refuses a cap below the current size anyway).
pub(super) fn page_cap(pages: i64, extra: Option<u64>) -> u64 {
    match extra {
        Some(extra) => pages.max(0) as u64 + extra,
        None => 4_294_967_294,
    }
}

/// Deletes the temporary copies (and SQLite journals) that earlier backups to `out` left
/// when killed: hidden beside it, nothing else would ever remove them, and a cron job cut
/// short each night piles them up. Only those of processes no longer running (on Linux,
/// where /proc says; elsewhere none is deleted).
fn remove_abandoned_partials(out: &Path, name: &str) {
    let Some(dir) = out.parent().map(|d| {
        if d.as_os_str().is_empty() {
            Path::new(".")
        } else {
            d
        }
    }) else {
        return;
    };
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let prefix = format!(".{name}.partial-");
    for entry in entries.flatten() {
        let file = entry.file_name();
        let Some(rest) = file.to_str().and_then(|f| f.strip_prefix(&prefix)) else {
            continue;
        };
        let pid = rest.strip_suffix("-journal").unwrap_or(rest);
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        let gone = cfg!(target_os = "linux")
            && Path::new("/proc/self").exists()
            && !Path::new(&format!("/proc/{pid}")).exists();
        if gone && std::fs::remove_file(entry.path()).is_ok() {
            tracing::info!(file = %entry.path().display(), "removed an abandoned backup copy");
        }
    }
}
