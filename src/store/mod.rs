//! SQLite storage: the pool, its pragmas, migrations, and one file of named queries per aggregate.

/// The trainers who take part in experiment `?1` — enrolled in it, or labelling, skipping
/// or watching in it — as SQL for a `WITH members AS (…)`: one definition for every list of an
/// experiment's trainers (a new way of taking part is added here once). Before the `mod`
/// lines, so that every query file sees it.
macro_rules! experiment_members_sql {
    () => {
        "SELECT trainer_id FROM enrolments WHERE experiment_id = ?1
         UNION SELECT DISTINCT trainer_id FROM labels WHERE experiment_id = ?1
         UNION SELECT DISTINCT s.trainer_id FROM skips s
               JOIN tasks t ON t.id = s.task_id WHERE t.experiment_id = ?1
         UNION SELECT DISTINCT v.trainer_id FROM watch_views v
               JOIN watch_clips c ON c.id = v.clip_id WHERE c.experiment_id = ?1"
    };
}

mod backup;
mod cache;
mod client_tokens;
mod dashboard;
mod experiments;
mod invites;
mod labels;
mod models;
mod quality;
mod segments;
mod stats;
mod tasks;
mod trainers;
mod watch;
mod writer;

pub use backup::{BackupError, BackupReport};
pub use client_tokens::ClientTokenRow;
pub use dashboard::{ChoiceCounts, ClipSummary, LabelBucket};
pub use experiments::{ConfigChangeRow, ExperimentRow, ExperimentStatus, NewExperiment};
pub use invites::{InviteRefusal, InviteRow, NewInvite};
pub use labels::{
    LabelBacklog, LabelDetail, LabelInsert, LabelRow, LabelStored, NewLabel, Playback,
};
pub use models::{MetricPoint, MetricSample, ModelKind, ModelRow};
pub use quality::TrainerStats;
pub use segments::{NewClientSegment, NewSegment, SegmentRow, UploadPartner};
pub use stats::ExperimentGauges;
pub use tasks::{Lease, LeaseRequest, TaskRow, TaskTruth};
pub use trainers::{
    ChangedBy, CompletedBy, EnrolmentRow, NewEnrolment, NewTrainer, Role, StatusChange,
    StatusChangeRow, TrainerRow, TrainerStatus, MAX_LATER_VISITS,
};
pub use watch::{
    NewPress, NewWatchClip, PressBatchOutcome, PressRow, Standing, WatchClipRow, WatchFront,
    WatchStock, MAX_PRESSES_PER_CLIP_FRAME,
};
pub use writer::WriterStats;

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::SqlitePool;
use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// Errors from the database layer.
pub type StoreError = sqlx::Error;

/// A UNIQUE constraint refused the write: another request took the name (or key) first.
pub fn is_unique_violation(e: &StoreError) -> bool {
    matches!(e, sqlx::Error::Database(d) if d.is_unique_violation())
}

/// SQLite's SQLITE_BUSY (5) or SQLITE_LOCKED (6), extended codes included: another process
/// (an operator's `sqlite3`, `clicker backup`) held the database past the busy timeout.
/// Nothing was written; the same write may well succeed a moment later.
pub fn is_busy(e: &StoreError) -> bool {
    match e {
        sqlx::Error::Database(db) => db
            .code()
            .and_then(|code| code.parse::<i32>().ok())
            .is_some_and(|code| matches!(code & 0xff, 5 | 6)),
        _ => false,
    }
}

/// The database: a pool of connections to one SQLite file.
#[derive(Clone, Debug)]
pub struct Store {
    pool: SqlitePool,
    /// Labels and leases: group-committed by one connection (see `writer`).
    writer: writer::Writer,
    /// Taken by every write, the writer's batches included: SQLite admits one writer at a
    /// time, and a fair queue here replaces its busy handler's sleep-and-retry, which
    /// starves the worker's writes behind a stream of label commits.
    gate: std::sync::Arc<tokio::sync::Mutex<()>>,
    caches: std::sync::Arc<cache::Caches>,
    /// The database file and which file it was when opened (device and inode on Unix).
    file: std::sync::Arc<(std::path::PathBuf, Option<FileIdentity>)>,
    /// When the file was last found the one opened (ms), for [`Store::database_file_lost`].
    file_seen_ms: std::sync::Arc<std::sync::atomic::AtomicI64>,
}

/// Which file a path named: a database removed or replaced while served keeps taking
/// writes into the unlinked file, all lost at exit, so `/healthz` compares.
type FileIdentity = (u64, u64);

fn file_identity(path: &Path) -> Option<FileIdentity> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
    }
    #[cfg(not(unix))]
    {
        std::fs::metadata(path).ok().map(|_| (0, 0))
    }
}

/// How [`Store::open_as`] treats a database's schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Schema {
    /// Create or migrate to this binary's (`serve`).
    Migrate,
    /// This binary's exactly (the commands that read tables).
    Exact,
    /// Whatever it is (`backup`).
    AsItIs,
}

/// The database file inside a data directory.
pub const DB_FILE: &str = "clicker.db";

/// The newest migration applied to a database (0 for a new one), and this binary's.
async fn schema_versions(
    pool: &SqlitePool,
    migrator: &sqlx::migrate::Migrator,
) -> Result<(i64, i64), StoreError> {
    let ours = migrator.iter().map(|m| m.version).max().unwrap_or(0);
    let theirs = applied_schema(&mut *pool.acquire().await?).await?;
    Ok((theirs, ours))
}

/// The newest migration applied to a database: 0 without the migrations table (a new
/// database); an error reading it is an error, not "none".
pub(crate) async fn applied_schema(db: &mut sqlx::SqliteConnection) -> Result<i64, StoreError> {
    let table: bool = sqlx::query_scalar(
        "SELECT EXISTS (SELECT 1 FROM sqlite_master
                        WHERE type = 'table' AND name = '_sqlx_migrations')",
    )
    .fetch_one(&mut *db)
    .await?;
    if !table {
        return Ok(0);
    }
    sqlx::query_scalar("SELECT COALESCE(MAX(version), 0) FROM _sqlx_migrations WHERE success")
        .fetch_one(&mut *db)
        .await
}

/// Refuses a database whose applied migrations are not exactly this binary's (with
/// `upgrade`, only a newer one: an older one is migrated).
async fn check_schema(
    pool: &SqlitePool,
    migrator: &sqlx::migrate::Migrator,
    upgrade: bool,
) -> Result<(), StoreError> {
    let (theirs, ours) = schema_versions(pool, migrator).await?;
    if theirs == ours || (upgrade && theirs < ours) {
        return Ok(());
    }
    let what = if theirs < ours {
        "back it up first (`clicker backup` of this version copies it as it is), then start \
         `clicker serve` of this version on it once to upgrade it; or use the version that made it"
    } else {
        "use the newer version of clicker that made it, or restore the backup taken before \
         the upgrade"
    };
    Err(StoreError::Configuration(
        format!(
            "the database's schema is at migration {theirs} and this clicker's at {ours}: {what}"
        )
        .into(),
    ))
}

impl Store {
    /// Opens (creating if missing) `data_dir/clicker.db` in WAL mode and runs migrations;
    /// a database of a newer clicker is refused, saying so.
    pub async fn open(data_dir: &Path) -> Result<Store, StoreError> {
        Self::open_as(data_dir, Schema::Migrate).await
    }

    /// Opens an existing database as it is, for the commands that read its tables
    /// (`export`, `render --policy latest`): no migration runs. A database whose schema is
    /// not this binary's is refused, saying which to run.
    pub async fn open_existing(data_dir: &Path) -> Result<Store, StoreError> {
        Self::open_as(data_dir, Schema::Exact).await
    }

    /// Opens an existing database whatever its schema, migrating nothing: for `backup`,
    /// which copies any version's database as it is (the backup an operator takes with the
    /// new binary before upgrading).
    pub async fn open_any_schema(data_dir: &Path) -> Result<Store, StoreError> {
        Self::open_as(data_dir, Schema::AsItIs).await
    }

    async fn open_as(data_dir: &Path, schema: Schema) -> Result<Store, StoreError> {
        let migrate = schema == Schema::Migrate;
        if migrate {
            create_private_dir(data_dir)?;
            refuse_emptied_database(data_dir)?;
            keep_database_private(&data_dir.join(DB_FILE))?;
        }
        let options = SqliteConnectOptions::new()
            .filename(data_dir.join(DB_FILE))
            .create_if_missing(migrate)
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: a commit is fsynced before it returns, so an acknowledged label survives
            // a power cut as well as a killed process.
            .synchronous(SqliteSynchronous::Full)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true)
            // The writer's checkpointer thread checkpoints, outside every commit.
            .pragma("wal_autocheckpoint", "0");
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .connect_with(options.clone())
            .await?;
        let migrator = sqlx::migrate!("./migrations");
        match schema {
            Schema::Migrate => {
                check_schema(&pool, &migrator, true).await?;
                let (before, ours) = schema_versions(&pool, &migrator).await?;
                migrator.run(&pool).await?;
                if before > 0 && before < ours {
                    tracing::warn!(
                        from = before,
                        to = ours,
                        "upgraded the database's schema: a clicker older than this one cannot \
                         open it now (a backup taken before the upgrade can)"
                    );
                }
            }
            Schema::Exact => check_schema(&pool, &migrator, false).await?,
            Schema::AsItIs => {}
        }
        let gate = std::sync::Arc::new(tokio::sync::Mutex::new(()));
        let writer = writer::Writer::start(&data_dir.join(DB_FILE), gate.clone())?;
        let path = data_dir.join(DB_FILE);
        let identity = file_identity(&path);
        Ok(Store {
            pool,
            writer,
            gate,
            caches: std::sync::Arc::new(cache::Caches::new()),
            file: std::sync::Arc::new((path, identity)),
            file_seen_ms: std::sync::Arc::new(std::sync::atomic::AtomicI64::new(now_ms())),
        })
    }

    /// The connection pool. A write whose answer comes from `RETURNING` runs in a
    /// transaction of its own and commits it: run bare, sqlx hands back the first row
    /// before the statement's implicit commit, and a commit that fails (a full disk, an
    /// I/O error) is dropped with the rest of the stream, so the caller was told of a row
    /// that was rolled back (a 201 with a token that does not exist).
    pub(crate) fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    fn writer(&self) -> &writer::Writer {
        &self.writer
    }

    /// Transactions the writer committed and the jobs they held.
    pub fn writer_stats(&self) -> WriterStats {
        self.writer.stats()
    }

    /// Waits for this process's turn to write (see `gate`).
    async fn write_gate(&self) -> tokio::sync::MutexGuard<'_, ()> {
        self.gate.lock().await
    }

    /// Checks the database answers (for `/healthz`): a read of a table's pages, not only
    /// of SQLite itself.
    pub async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT id FROM experiments ORDER BY id LIMIT 1")
            .fetch_optional(&self.pool)
            .await
            .map(|_| ())
    }

    /// Whether the database file is no longer the one opened, looked at no more than once
    /// a second (for every write request: a `stat` each would be cheap, but is not needed).
    pub fn database_file_lost(&self) -> bool {
        use std::sync::atomic::Ordering;
        let now = now_ms();
        if now - self.file_seen_ms.load(Ordering::Relaxed) < 1_000 {
            return false;
        }
        let lost = self.database_file_gone().is_some();
        if !lost {
            self.file_seen_ms.store(now, Ordering::Relaxed);
        }
        lost
    }

    /// Why the database file this store writes is no longer the one its path names (it
    /// was removed or replaced while served: what is written now is lost at exit), or
    /// `None` while it is.
    pub fn database_file_gone(&self) -> Option<String> {
        let (path, opened) = self.file.as_ref();
        let now = file_identity(path);
        (opened.is_some() && now != *opened).then(|| {
            let what = if now.is_none() {
                "was removed"
            } else {
                "was replaced by another file"
            };
            format!(
                "the database {} {what} while the server ran: what it writes now is lost when \
                 it stops; stop it, restore the data directory, and start it again",
                path.display()
            )
        })
    }

    /// Lets queued writes commit, then closes the writer and the pool.
    pub async fn close(&self) {
        self.writer.close().await;
        self.pool.close().await;
    }
}

/// Milliseconds since the Unix epoch, the timestamp format of every table.
/// Creates `dir` (and its parents) readable by its owner only, when it does not exist: the
/// database holds participants' platform ids, and the files in it take the process's
/// umask (world-readable by default). A directory that exists keeps its mode.
pub fn create_private_dir(dir: &Path) -> std::io::Result<()> {
    if dir.exists() {
        return Ok(());
    }
    std::fs::create_dir_all(dir)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))?;
    }
    Ok(())
}

/// An empty `clicker.db` beside an earlier study's clips is a database lost (a truncated
/// copy or restore, a `>` typo), not a new study: opened, it would be one, and the
/// researcher told nothing.
fn refuse_emptied_database(data_dir: &Path) -> Result<(), StoreError> {
    let db = data_dir.join(DB_FILE);
    let empty = std::fs::metadata(&db).is_ok_and(|m| m.len() == 0);
    let wal_empty =
        std::fs::metadata(data_dir.join(format!("{DB_FILE}-wal"))).map_or(true, |m| m.len() == 0);
    let clips = std::fs::read_dir(data_dir.join("clips"))
        .map(|entries| entries.filter_map(Result::ok).take(1).count())
        .unwrap_or(0);
    if empty && wal_empty && clips > 0 {
        return Err(StoreError::Configuration(
            format!(
                "{} is empty, but {} holds an earlier study's clips: the database was lost \
                 (a truncated copy or restore?). Restore it from a backup (`clicker backup` \
                 makes them), or move the data directory aside to start a new study",
                db.display(),
                data_dir.join("clips").display()
            )
            .into(),
        ));
    }
    Ok(())
}

/// Makes the database file its owner's alone (0600), creating it empty so, if missing:
/// SQLite gives its `-wal` and `-shm` files the database's mode, and the process's umask
/// (0022 under systemd and most shells) would make all three readable by every account —
/// in a data directory that already existed (systemd's `StateDirectory=` makes it 0755),
/// nothing else stood in the way. An existing database readable by others is made private,
/// saying so.
fn keep_database_private(db: &Path) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
        match std::fs::metadata(db) {
            Ok(meta) => {
                let mode = meta.permissions().mode() & 0o777;
                if mode & 0o077 != 0 {
                    std::fs::set_permissions(db, std::fs::Permissions::from_mode(0o600))?;
                    for suffix in ["-wal", "-shm"] {
                        let side = db.with_file_name(format!("{DB_FILE}{suffix}"));
                        if side.exists() {
                            std::fs::set_permissions(
                                &side,
                                std::fs::Permissions::from_mode(0o600),
                            )?;
                        }
                    }
                    tracing::warn!(
                        database = %db.display(),
                        "the database was readable by other accounts (mode {mode:o}): made it 0600, its owner's alone"
                    );
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                std::fs::OpenOptions::new()
                    .write(true)
                    .create_new(true)
                    .mode(0o600)
                    .open(db)?;
            }
            Err(e) => return Err(e),
        }
    }
    #[cfg(not(unix))]
    let _ = db;
    Ok(())
}

pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

#[cfg(test)]
mod commit_tests {
    use super::*;
    use crate::domain::Choice;

    /// Makes every commit that wrote a row of `table` fail, as a full disk or an I/O error
    /// fails it: a deferred foreign key to an empty table, which SQLite checks at COMMIT,
    /// after the statement (and its `RETURNING` row) is done.
    async fn fail_commits_of(store: &Store, table: &str, event: &str) {
        let guard = format!("{table}_{}_guard", event.to_ascii_lowercase());
        for sql in [
            "CREATE TABLE IF NOT EXISTS commit_guard_parent (id INTEGER PRIMARY KEY)".to_string(),
            format!(
                "CREATE TABLE {guard} (parent INTEGER REFERENCES commit_guard_parent(id) \
                 DEFERRABLE INITIALLY DEFERRED)"
            ),
            format!(
                "CREATE TRIGGER {guard}_t AFTER {event} ON {table} BEGIN \
                 INSERT INTO {guard} VALUES (1); END"
            ),
        ] {
            sqlx::query(sqlx::AssertSqlSafe(sql))
                .execute(store.pool())
                .await
                .expect("guard");
        }
    }

    #[test]
    fn no_returning_write_runs_bare_on_the_pool() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/store");
        let mut sources = Vec::new();
        for entry in std::fs::read_dir(&dir).expect("src/store") {
            let path = entry.expect("entry").path();
            if path.extension().is_some_and(|e| e == "rs") {
                let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
                let text = std::fs::read_to_string(&path).expect("source");
                sources.push((name.unwrap_or_default(), text));
            }
        }
        assert!(sources.len() > 10, "found {} store files", sources.len());
        for (file, text) in &sources {
            let lines: Vec<&str> = text.lines().collect();
            for (i, line) in lines.iter().enumerate() {
                if !line.contains("RETURNING") {
                    continue;
                }
                let statement = lines[i..(i + 12).min(lines.len())].join("\n");
                let until_await = statement.split(".await").next().unwrap_or_default();
                assert!(
                    !until_await.contains("(self.pool())"),
                    "{file}:{}: a RETURNING write bare on the pool loses a failed commit",
                    i + 1
                );
            }
        }
    }

    async fn count(store: &Store, sql: &str) -> i64 {
        sqlx::query_scalar(sqlx::AssertSqlSafe(sql.to_string()))
            .fetch_one(store.pool())
            .await
            .expect("count")
    }

    #[tokio::test]
    async fn a_write_whose_commit_fails_is_an_error_not_a_row_that_is_not_there() {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("store");
        let experiment = store
            .create_experiment(&NewExperiment {
                name: "commits".into(),
                env_id: "cartpole".into(),
                config_json: "{}".into(),
            })
            .await
            .expect("experiment");
        let mut segments = Vec::new();
        for i in 0..2 {
            segments.push(
                store
                    .insert_segment(
                        experiment,
                        &NewSegment {
                            policy_version: 1,
                            env_seed: 7,
                            start_step: i * 20,
                            length: 20,
                            data_json: "{}".into(),
                            true_return: 20.0 * i as f64,
                            clip_key: format!("{i:032}"),
                            clip_meta_json: "{}".into(),
                        },
                    )
                    .await
                    .expect("segment"),
            );
        }
        let task = store
            .insert_pair_task(experiment, segments[0], segments[1], 0.0, 1)
            .await
            .expect("task");
        let token = store
            .create_client_token(experiment, "client-hash", "")
            .await
            .expect("token");

        fail_commits_of(&store, "trainers", "INSERT").await;
        assert!(store
            .create_trainer("t", Role::Trainer, "t-hash")
            .await
            .is_err());
        assert!(store.create_visitor("v-hash").await.is_err());
        let new = NewTrainer {
            display_name: "p".into(),
            platform: Some("prolific".into()),
            external_id: Some("pid".into()),
        };
        assert!(store.create_trainer_with(&new, "p-hash").await.is_err());
        assert_eq!(count(&store, "SELECT COUNT(*) FROM trainers").await, 0);

        fail_commits_of(&store, "client_tokens", "INSERT").await;
        assert!(store
            .create_client_token(experiment, "other-hash", "")
            .await
            .is_err());
        fail_commits_of(&store, "client_tokens", "UPDATE").await;
        assert!(store.revoke_client_token(token.id).await.is_err());
        assert_eq!(
            count(
                &store,
                "SELECT COUNT(*) FROM client_tokens WHERE revoked_at IS NULL"
            )
            .await,
            1,
            "the revoke was rolled back, and must not have been reported done"
        );

        fail_commits_of(&store, "invites", "INSERT").await;
        let invite = NewInvite {
            experiment,
            code_hash: "code-hash".into(),
            code_prefix: "abc".into(),
            note: String::new(),
            max_uses: None,
            expires_at: None,
        };
        assert!(store.create_invite(&invite).await.is_err());

        fail_commits_of(&store, "tasks", "UPDATE").await;
        assert!(store.withdraw_task(task).await.is_err());
        fail_commits_of(&store, "tasks", "INSERT").await;
        assert!(store
            .insert_gold_task(experiment, segments[1], segments[0], Choice::Left)
            .await
            .is_err());

        fail_commits_of(&store, "watch_clips", "INSERT").await;
        let clip = NewWatchClip {
            policy_version: 1,
            h_version: 0,
            fps: 10.0,
            frames: 40,
            steps_per_frame: 1,
            segment_ids: segments.clone(),
        };
        assert!(store.insert_watch_clip(experiment, &clip).await.is_err());
    }
}

#[cfg(all(test, unix))]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn mode(path: &Path) -> u32 {
        std::fs::metadata(path)
            .expect("exists")
            .permissions()
            .mode()
            & 0o777
    }

    /// A worker's last step marks a running experiment finished, and leaves a pause
    /// stored meanwhile as it is (the pause had answered "paused").
    #[tokio::test]
    async fn a_worker_finishing_does_not_overwrite_a_pause() {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("opens");
        let id = store
            .create_experiment(&NewExperiment {
                name: "finishing".into(),
                env_id: "cartpole".into(),
                config_json: "{}".into(),
            })
            .await
            .expect("experiment");
        store
            .set_experiment_status(id, ExperimentStatus::Paused, None)
            .await
            .expect("paused");
        assert!(!store.finish_running_experiment(id).await.expect("write"));
        async fn status(store: &Store, id: crate::domain::ExperimentId) -> ExperimentStatus {
            store
                .experiment(id)
                .await
                .expect("read")
                .expect("exists")
                .status
        }
        assert_eq!(status(&store, id).await, ExperimentStatus::Paused);
        store
            .set_experiment_status(id, ExperimentStatus::Running, None)
            .await
            .expect("resumed");
        assert!(store.finish_running_experiment(id).await.expect("write"));
        assert_eq!(status(&store, id).await, ExperimentStatus::Finished);
    }

    #[tokio::test]
    async fn an_emptied_database_beside_an_earlier_studys_clips_is_refused_not_made_new() {
        let dir = tempfile::tempdir().expect("temp dir");
        drop(Store::open(dir.path()).await.expect("opens"));
        std::fs::create_dir_all(dir.path().join("clips/ab")).expect("clips");
        std::fs::write(dir.path().join(DB_FILE), b"").expect("truncated");
        let _ = std::fs::remove_file(dir.path().join(format!("{DB_FILE}-wal")));
        let Err(refused) = Store::open(dir.path()).await else {
            panic!("an emptied database was opened as a new study");
        };
        assert!(refused.to_string().contains("is empty"), "{refused}");
        // A new directory's first start (the empty file made before SQLite) is no such case.
        let fresh = tempfile::tempdir().expect("temp dir");
        Store::open(fresh.path()).await.expect("a new study opens");
    }

    /// `backup` copies a database of any schema as it is — the backup an operator takes
    /// with the new binary before upgrading — and says which schema the copy has; `serve`
    /// refuses a newer clicker's database in words, not sqlx's "previously applied but
    /// missing", and the commands that read tables refuse another schema saying to back up.
    #[tokio::test]
    async fn an_older_schema_is_backed_up_as_it_is_and_a_newer_one_refused_in_words() {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("opens");
        let ours: i64 = sqlx::query_scalar("SELECT MAX(version) FROM _sqlx_migrations")
            .fetch_one(store.pool())
            .await
            .expect("version");
        // As an older clicker left it: its last migrations not applied.
        sqlx::query("DELETE FROM _sqlx_migrations WHERE version > 11")
            .execute(store.pool())
            .await
            .expect("older");
        // An older schema may lack a table a newer one has.
        sqlx::query("DROP TABLE presses")
            .execute(store.pool())
            .await
            .expect("no presses");
        store.close().await;
        let Err(refused) = Store::open_existing(dir.path()).await else {
            panic!("an older schema was read as this one");
        };
        assert!(
            refused.to_string().contains("back it up first"),
            "{refused}"
        );
        let old = Store::open_any_schema(dir.path())
            .await
            .expect("opens as it is");
        let out = dir.path().join("before-the-upgrade.db");
        let report = old.backup_to(&out).await.expect("backed up");
        old.close().await;
        assert_eq!((report.schema, report.check.as_str()), (11, "ok"));
        assert_eq!((report.experiments, report.presses), (0, 0));

        let newer = tempfile::tempdir().expect("temp dir");
        let store = Store::open(newer.path()).await.expect("opens");
        sqlx::query(
            "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time)
             VALUES (?, 'a newer clicker', 1, x'00', 1)",
        )
        .bind(ours + 1)
        .execute(store.pool())
        .await
        .expect("newer");
        store.close().await;
        let Err(refused) = Store::open(newer.path()).await else {
            panic!("a newer clicker's database was served");
        };
        let text = refused.to_string();
        assert!(
            text.contains(&format!(
                "at migration {} and this clicker's at {ours}",
                ours + 1
            )) && text.contains("use the newer version"),
            "{text}"
        );
    }

    /// Participants named after their platform id by an older clicker are renamed on the
    /// upgrade (migration 0023); an admin's own names stay.
    #[tokio::test]
    async fn participants_named_after_their_platform_id_are_renamed_on_the_upgrade() {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("opens");
        for (name, platform, id) in [
            ("prolific 5f3a9c", Some("prolific"), Some("5f3a9c")),
            ("mturk A1B2", Some("mturk"), Some("A1B2")),
            ("Ada", Some("prolific"), Some("77")),
            ("api robot", None, None),
        ] {
            sqlx::query(
                "INSERT INTO trainers (display_name, role, token_hash, platform, external_id, created_at)
                 VALUES (?, 'trainer', ?, ?, ?, 0)",
            )
            .bind(name)
            .bind(format!("hash-{name}"))
            .bind(platform)
            .bind(id)
            .execute(store.pool())
            .await
            .expect("trainer");
        }
        // As the older clicker left it: migration 0023 not applied yet.
        sqlx::query("DELETE FROM _sqlx_migrations WHERE version = 23")
            .execute(store.pool())
            .await
            .expect("older");
        store.close().await;
        let store = Store::open(dir.path()).await.expect("upgrades");
        let names: Vec<String> = sqlx::query_scalar(
            "SELECT display_name FROM trainers WHERE role = 'trainer' ORDER BY id",
        )
        .fetch_all(store.pool())
        .await
        .expect("names");
        assert_eq!(
            names,
            [
                "prolific participant",
                "mturk participant",
                "Ada",
                "api robot"
            ]
        );
    }

    /// The dashboard's newest clips read the index in order, not every segment of the
    /// experiment sorted (which grew with the study: migration 0024).
    #[tokio::test]
    async fn the_newest_clips_are_read_by_index_not_sorted_from_every_segment() {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("opens");
        let plan: Vec<(i64, i64, i64, String)> = sqlx::query_as(
            "EXPLAIN QUERY PLAN SELECT id, policy_version FROM segments
             WHERE experiment_id = 1 ORDER BY policy_version DESC, id DESC LIMIT 12",
        )
        .fetch_all(store.pool())
        .await
        .expect("plan");
        let plan: Vec<&str> = plan.iter().map(|row| row.3.as_str()).collect();
        assert!(
            plan.iter().any(|step| step.contains("segments_by_policy"))
                && !plan.iter().any(|step| step.contains("TEMP B-TREE")),
            "{plan:?}"
        );
    }

    #[tokio::test]
    async fn a_database_removed_or_replaced_while_served_is_noticed() {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("opens");
        store.ping().await.expect("answers");
        assert_eq!(store.database_file_gone(), None);
        let db = dir.path().join(DB_FILE);
        let aside = dir.path().join("aside.db");
        std::fs::rename(&db, &aside).expect("moved");
        let gone = store.database_file_gone().expect("noticed");
        assert!(gone.contains("was removed"), "{gone}");
        // A copy put back is another file: writes would still go to the moved one.
        std::fs::copy(&aside, &db).expect("copied back");
        let gone = store.database_file_gone().expect("noticed");
        assert!(gone.contains("replaced"), "{gone}");
        std::fs::remove_file(&db).expect("removed");
        std::fs::rename(&aside, &db).expect("the same file back");
        assert_eq!(store.database_file_gone(), None);
    }

    #[tokio::test]
    async fn the_database_and_its_wal_are_the_owners_alone_in_a_directory_open_to_others() {
        // As systemd's StateDirectory= or a Docker volume leaves it: made before, 0755.
        let root = tempfile::tempdir().expect("temp dir");
        let dir = root.path().join("state");
        std::fs::create_dir(&dir).expect("dir");
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).expect("0755");
        let store = Store::open(&dir).await.expect("opens");
        store
            .create_visitor("probe")
            .await
            .expect("a write makes the WAL");
        for file in [DB_FILE, "clicker.db-wal", "clicker.db-shm"] {
            assert_eq!(mode(&dir.join(file)), 0o600, "{file}");
        }
        assert_eq!(mode(&dir), 0o755, "the operator's directory keeps its mode");
        store.close().await;
        // A database left readable by others (copied in, an older version) is made private.
        std::fs::set_permissions(dir.join(DB_FILE), std::fs::Permissions::from_mode(0o644))
            .expect("0644");
        let store = Store::open(&dir).await.expect("opens again");
        assert_eq!(mode(&dir.join(DB_FILE)), 0o600);
        store.close().await;
    }
}
