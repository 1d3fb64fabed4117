//! Trainers and admins: identities found by the hash of a secret token, their sessions, platform ids, enrolments and standing.

use super::{cache, now_ms, Store, StoreError};
use crate::domain::{ExperimentId, TrainerId};
use serde::Serialize;

/// Later visits' session ids kept per enrolment: the first 50. More is a link opened again
/// and again (the list is one cell of `trainers.csv`, and a spreadsheet cell holds 32,767
/// characters, ~250 ids of 128).
pub const MAX_LATER_VISITS: i64 = 50;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Trainer,
    Admin,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Trainer => "trainer",
            Role::Admin => "admin",
        }
    }
}

/// Whether a trainer is handed tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum TrainerStatus {
    Active,
    /// Paused by an admin or by the quality rule; gets no tasks and its labels are refused.
    Paused,
}

impl TrainerStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            TrainerStatus::Active => "active",
            TrainerStatus::Paused => "paused",
        }
    }

    pub(crate) fn from_db(s: &str) -> TrainerStatus {
        if s == "paused" {
            TrainerStatus::Paused
        } else {
            TrainerStatus::Active
        }
    }
}

/// Who changed a trainer's status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ChangedBy {
    /// The admin, on the dashboard or through the API.
    Admin,
    /// The gold-accuracy rule (`pause_below_gold_accuracy`).
    QualityRule,
}

impl ChangedBy {
    pub fn as_str(self) -> &'static str {
        match self {
            ChangedBy::Admin => "admin",
            ChangedBy::QualityRule => "quality_rule",
        }
    }

    fn from_db(s: &str) -> ChangedBy {
        if s == "quality_rule" {
            ChangedBy::QualityRule
        } else {
            ChangedBy::Admin
        }
    }
}

/// A pause or resume to make: of whom, to what, why, by whom and in which experiment
/// (none: through the admin API, for every experiment).
#[derive(Debug, Clone, Copy)]
pub struct StatusChange<'a> {
    pub trainer: TrainerId,
    pub status: TrainerStatus,
    pub reason: Option<&'a str>,
    pub by: ChangedBy,
    pub experiment: Option<ExperimentId>,
}

/// A status change as kept in a trainer's history.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StatusChangeRow {
    pub id: i64,
    pub trainer_id: TrainerId,
    pub status: TrainerStatus,
    pub reason: Option<String>,
    pub changed_by: ChangedBy,
    pub experiment_id: Option<ExperimentId>,
    /// When, in ms since the Unix epoch.
    pub created_at: i64,
}

type StatusChangeTuple = (i64, i64, String, Option<String>, String, Option<i64>, i64);

impl From<StatusChangeTuple> for StatusChangeRow {
    fn from(r: StatusChangeTuple) -> Self {
        StatusChangeRow {
            id: r.0,
            trainer_id: TrainerId(r.1),
            status: TrainerStatus::from_db(&r.2),
            reason: r.3,
            changed_by: ChangedBy::from_db(&r.4),
            experiment_id: r.5.map(ExperimentId),
            created_at: r.6,
        }
    }
}

#[derive(Debug, Clone)]
pub struct TrainerRow {
    pub id: TrainerId,
    pub display_name: String,
    pub role: Role,
    pub status: TrainerStatus,
    pub status_reason: Option<String>,
    /// 'prolific', 'mturk', 'invite', 'api', or none for an anonymous visit.
    pub platform: Option<String>,
    /// PROLIFIC_PID or MTurk workerId.
    pub external_id: Option<String>,
    pub created_at: i64,
}

/// Who a new trainer is.
#[derive(Debug, Clone, Default)]
pub struct NewTrainer {
    pub display_name: String,
    pub platform: Option<String>,
    pub external_id: Option<String>,
}

/// A trainer's membership of an experiment.
#[derive(Debug, Clone)]
pub struct EnrolmentRow {
    pub trainer_id: TrainerId,
    pub experiment_id: ExperimentId,
    pub study_id: Option<String>,
    pub session_id: Option<String>,
    pub instructions_seen_at: Option<i64>,
    pub completed_at: Option<i64>,
    pub completed_by: Option<CompletedBy>,
    pub created_at: i64,
    /// The invite they joined through; `None` for a visitor who opened the study's page.
    pub invite_id: Option<i64>,
}

/// What a new enrolment records.
#[derive(Debug, Clone, Default)]
pub struct NewEnrolment {
    pub invite_id: Option<i64>,
    pub study_id: Option<String>,
    pub session_id: Option<String>,
}

/// trainer, experiment, study, session, instructions seen, completed, created, completed by,
/// invite.
type EnrolmentTuple = (
    i64,
    i64,
    Option<String>,
    Option<String>,
    Option<i64>,
    Option<i64>,
    i64,
    Option<String>,
    Option<i64>,
);

fn role_from_db(role: &str) -> Role {
    if role == "admin" {
        Role::Admin
    } else {
        Role::Trainer
    }
}

type TrainerTuple = (
    i64,
    String,
    String,
    String,
    Option<String>,
    Option<String>,
    Option<String>,
    i64,
);

const TRAINER_COLUMNS: &str =
    "t.id, t.display_name, t.role, t.status, t.status_reason, t.platform, t.external_id, t.created_at";

fn trainer_from(r: TrainerTuple) -> TrainerRow {
    TrainerRow {
        id: TrainerId(r.0),
        display_name: r.1,
        role: role_from_db(&r.2),
        status: TrainerStatus::from_db(&r.3),
        status_reason: r.4,
        platform: r.5,
        external_id: r.6,
        created_at: r.7,
    }
}

/// Display name of the one admin identity behind the admin token.
const ADMIN_NAME: &str = "admin";

impl Store {
    pub async fn create_trainer(
        &self,
        display_name: &str,
        role: Role,
        token_hash: &str,
    ) -> Result<TrainerId, StoreError> {
        let _write = self.write_gate().await;
        // Its own transaction: see `Store::pool`.
        let mut tx = self.pool().begin().await?;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO trainers (display_name, role, token_hash, created_at)
             VALUES (?, ?, ?, ?) RETURNING id",
        )
        .bind(display_name)
        .bind(role.as_str())
        .bind(token_hash)
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(TrainerId(id))
    }

    /// Makes the admin identity answer to `token_hash` (the token may change between runs).
    pub async fn set_admin_token_hash(&self, token_hash: &str) -> Result<TrainerId, StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        let existing: Option<i64> = sqlx::query_scalar(
            "SELECT id FROM trainers WHERE role = 'admin' AND display_name = ? ORDER BY id LIMIT 1",
        )
        .bind(ADMIN_NAME)
        .fetch_optional(self.pool())
        .await?;
        match existing {
            Some(id) => {
                // A new token ends the dashboard sessions signed in with the old one: a
                // researcher rotates it because it leaked.
                let mut tx = self.pool().begin().await?;
                let changed = sqlx::query(
                    "UPDATE trainers SET token_hash = ? WHERE id = ? AND token_hash <> ?",
                )
                .bind(token_hash)
                .bind(id)
                .bind(token_hash)
                .execute(&mut *tx)
                .await?
                .rows_affected();
                if changed > 0 {
                    sqlx::query("DELETE FROM sessions WHERE trainer_id = ?")
                        .bind(id)
                        .execute(&mut *tx)
                        .await?;
                }
                tx.commit().await?;
                Ok(TrainerId(id))
            }
            None => {
                drop(_changes);
                drop(_write);
                self.create_trainer(ADMIN_NAME, Role::Admin, token_hash)
                    .await
            }
        }
    }

    /// The trainer behind a secret: its own token, or a live session.
    pub async fn trainer_by_token_hash(
        &self,
        token_hash: &str,
    ) -> Result<Option<TrainerRow>, StoreError> {
        if let Some(cached) = self.caches.caller(token_hash) {
            return Ok(cached);
        }
        let read_under = self.caches.callers_generation();
        let sql = format!(
            "SELECT {TRAINER_COLUMNS} FROM trainers t WHERE t.token_hash = ?1
             UNION ALL
             SELECT {TRAINER_COLUMNS} FROM sessions s JOIN trainers t ON t.id = s.trainer_id
             WHERE s.token_hash = ?1 AND (s.expires_at IS NULL OR s.expires_at > ?2)
             LIMIT 1"
        );
        let row: Option<TrainerTuple> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(token_hash)
            .bind(now_ms())
            .fetch_optional(self.pool())
            .await?;
        let row = row.map(trainer_from);
        self.caches.put_caller(token_hash, row.clone(), read_under);
        Ok(row)
    }

    pub async fn trainer(&self, id: TrainerId) -> Result<Option<TrainerRow>, StoreError> {
        let sql = format!("SELECT {TRAINER_COLUMNS} FROM trainers t WHERE t.id = ?");
        let row: Option<TrainerTuple> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(id.0)
            .fetch_optional(self.pool())
            .await?;
        Ok(row.map(trainer_from))
    }

    /// A page of the trainers (not admins), oldest first: up to `limit` from `offset`, each
    /// with the labels they gave over all experiments, and how many trainers there are in
    /// all. Reads the page's rows only (a study may have thousands of anonymous visitors),
    /// and counts each one's labels by the `labels_by_trainer` index.
    pub async fn trainers_page(
        &self,
        offset: usize,
        limit: usize,
    ) -> Result<(Vec<(TrainerRow, i64)>, usize), StoreError> {
        let sql = format!(
            "SELECT {TRAINER_COLUMNS} FROM trainers t WHERE t.role = 'trainer'
             ORDER BY t.id LIMIT ? OFFSET ?"
        );
        // One read transaction, so the page, its counts and the total agree.
        let mut tx = self.pool().begin().await?;
        let rows: Vec<TrainerTuple> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(i64::try_from(limit).unwrap_or(i64::MAX))
            .bind(i64::try_from(offset).unwrap_or(i64::MAX))
            .fetch_all(&mut *tx)
            .await?;
        // The page's label counts by the `labels_by_trainer` index, in one statement.
        let counts: std::collections::HashMap<i64, i64> = sqlx::query_as::<_, (i64, i64)>(
            "SELECT trainer_id, COUNT(*) FROM labels WHERE trainer_id IN
                 (SELECT id FROM trainers WHERE role = 'trainer' ORDER BY id LIMIT ? OFFSET ?)
             GROUP BY trainer_id",
        )
        .bind(i64::try_from(limit).unwrap_or(i64::MAX))
        .bind(i64::try_from(offset).unwrap_or(i64::MAX))
        .fetch_all(&mut *tx)
        .await?
        .into_iter()
        .collect();
        let page = rows
            .into_iter()
            .map(|row| {
                let labels = counts.get(&row.0).copied().unwrap_or(0);
                (trainer_from(row), labels)
            })
            .collect();
        let total: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM trainers WHERE role = 'trainer'")
            .fetch_one(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok((page, usize::try_from(total).unwrap_or(0)))
    }

    /// All trainers (not admins), oldest first.
    pub async fn list_trainers(&self) -> Result<Vec<TrainerRow>, StoreError> {
        let sql = format!(
            "SELECT {TRAINER_COLUMNS} FROM trainers t WHERE t.role = 'trainer' ORDER BY t.id"
        );
        let rows: Vec<TrainerTuple> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .fetch_all(self.pool())
            .await?;
        Ok(rows.into_iter().map(trainer_from).collect())
    }

    /// A new anonymous trainer: a visitor of a trainer page without a session. Forgotten
    /// by [`Store::forget_idle_visitors`] if they do no work within a day.
    pub async fn create_visitor(&self, token_hash: &str) -> Result<TrainerId, StoreError> {
        let _write = self.write_gate().await;
        // Its own transaction: see `Store::pool`.
        let mut tx = self.pool().begin().await?;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO trainers (display_name, role, token_hash, anonymous, created_at)
             VALUES ('anonymous trainer', 'trainer', ?, 1, ?) RETURNING id",
        )
        .bind(token_hash)
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(TrainerId(id))
    }

    /// Deletes up to `limit` anonymous visitors made before `made_before` (ms) who left no
    /// trace worth keeping: no label, press, watched clip, skip or lease, no invite used, and
    /// not paused by an admin. Their enrolments and sessions go with them. Returns how many.
    /// Without this every cookieless visit (a crawler, a link preview) would add a trainer
    /// and an enrolment for good.
    pub async fn forget_idle_visitors(
        &self,
        made_before: i64,
        limit: i64,
    ) -> Result<u64, StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        let mut tx = self.pool().begin().await?;
        let idle: Vec<i64> = sqlx::query_scalar(
            "SELECT t.id FROM trainers t
              WHERE t.anonymous = 1 AND t.role = 'trainer' AND t.status = 'active'
                AND t.created_at < ?1
                AND NOT EXISTS (SELECT 1 FROM labels x WHERE x.trainer_id = t.id)
                AND NOT EXISTS (SELECT 1 FROM presses x WHERE x.trainer_id = t.id)
                AND NOT EXISTS (SELECT 1 FROM watch_views x WHERE x.trainer_id = t.id)
                AND NOT EXISTS (SELECT 1 FROM skips x WHERE x.trainer_id = t.id)
                AND NOT EXISTS (SELECT 1 FROM leases x WHERE x.trainer_id = t.id)
                AND NOT EXISTS (SELECT 1 FROM trainer_status_changes x
                                 WHERE x.trainer_id = t.id)
                AND NOT EXISTS (SELECT 1 FROM enrolments x
                                 WHERE x.trainer_id = t.id AND x.invite_id IS NOT NULL)
              ORDER BY t.id LIMIT ?2",
        )
        .bind(made_before)
        .bind(limit)
        .fetch_all(&mut *tx)
        .await?;
        if idle.is_empty() {
            return Ok(0);
        }
        let ids = serde_json::to_string(&idle)
            .map_err(|e| StoreError::Configuration(e.to_string().into()))?;
        for table in ["sessions", "enrolments"] {
            let sql =
                format!("DELETE FROM {table} WHERE trainer_id IN (SELECT value FROM json_each(?))");
            sqlx::query(sqlx::AssertSqlSafe(sql))
                .bind(&ids)
                .execute(&mut *tx)
                .await?;
        }
        let done = sqlx::query("DELETE FROM trainers WHERE id IN (SELECT value FROM json_each(?))")
            .bind(&ids)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(done.rows_affected())
    }

    /// Creates a trainer with its own first secret (`token_hash`).
    pub async fn create_trainer_with(
        &self,
        new: &NewTrainer,
        token_hash: &str,
    ) -> Result<TrainerId, StoreError> {
        let _write = self.write_gate().await;
        // Its own transaction: see `Store::pool`.
        let mut tx = self.pool().begin().await?;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO trainers (display_name, role, token_hash, platform, external_id, created_at)
             VALUES (?, 'trainer', ?, ?, ?, ?) RETURNING id",
        )
        .bind(&new.display_name)
        .bind(token_hash)
        .bind(&new.platform)
        .bind(&new.external_id)
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(TrainerId(id))
    }

    /// The trainer a platform knows by `external_id`, if they arrived before.
    pub async fn trainer_by_external_id(
        &self,
        platform: &str,
        external_id: &str,
    ) -> Result<Option<TrainerRow>, StoreError> {
        let sql = format!(
            "SELECT {TRAINER_COLUMNS} FROM trainers t WHERE t.platform = ? AND t.external_id = ?"
        );
        let row: Option<TrainerTuple> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(platform)
            .bind(external_id)
            .fetch_optional(self.pool())
            .await?;
        Ok(row.map(trainer_from))
    }

    /// A new sign-in for `trainer` (another device, or the admin's dashboard).
    pub async fn create_session(
        &self,
        trainer: TrainerId,
        token_hash: &str,
        expires_at: Option<i64>,
    ) -> Result<(), StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        sqlx::query(
            "INSERT INTO sessions (token_hash, trainer_id, expires_at, created_at) VALUES (?, ?, ?, ?)",
        )
        .bind(token_hash)
        .bind(trainer.0)
        .bind(expires_at)
        .bind(now_ms())
        .execute(self.pool())
        .await?;
        Ok(())
    }

    /// Deletes sessions that ran out (they no longer sign anyone in; this keeps the table small).
    pub async fn delete_expired_sessions(&self) -> Result<u64, StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        let done =
            sqlx::query("DELETE FROM sessions WHERE expires_at IS NOT NULL AND expires_at <= ?")
                .bind(now_ms())
                .execute(self.pool())
                .await?;
        Ok(done.rows_affected())
    }

    /// Ends a session (sign-out); the trainer's other sessions stay.
    pub async fn delete_session(&self, token_hash: &str) -> Result<(), StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        sqlx::query("DELETE FROM sessions WHERE token_hash = ?")
            .bind(token_hash)
            .execute(self.pool())
            .await?;
        Ok(())
    }

    /// Pauses or reactivates a trainer, and keeps the change with who made it and why in
    /// the trainer's history (the trainer row holds only the latest). False: no such
    /// trainer (or an admin), and nothing is written.
    pub async fn set_trainer_status(&self, change: &StatusChange<'_>) -> Result<bool, StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        // One transaction: a paused trainer never keeps the tasks leased to them, and a
        // status is never set without its history.
        let mut tx = self.pool().begin().await?;
        let done = sqlx::query(
            "UPDATE trainers SET status = ?, status_reason = ? WHERE id = ? AND role = 'trainer'",
        )
        .bind(change.status.as_str())
        .bind(change.reason)
        .bind(change.trainer.0)
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() != 1 {
            return Ok(false);
        }
        sqlx::query(
            "INSERT INTO trainer_status_changes
                 (trainer_id, status, reason, changed_by, experiment_id, created_at)
             VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(change.trainer.0)
        .bind(change.status.as_str())
        .bind(change.reason)
        .bind(change.by.as_str())
        .bind(change.experiment.map(|e| e.0))
        .bind(now_ms())
        .execute(&mut *tx)
        .await?;
        if change.status == TrainerStatus::Paused {
            sqlx::query("DELETE FROM leases WHERE trainer_id = ?")
                .bind(change.trainer.0)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok(true)
    }

    /// Every status change of one trainer, oldest first.
    pub async fn status_changes_of(
        &self,
        trainer: TrainerId,
    ) -> Result<Vec<StatusChangeRow>, StoreError> {
        let rows: Vec<StatusChangeTuple> = sqlx::query_as(
            "SELECT id, trainer_id, status, reason, changed_by, experiment_id, created_at
             FROM trainer_status_changes WHERE trainer_id = ? ORDER BY id",
        )
        .bind(trainer.0)
        .fetch_all(self.pool())
        .await?;
        Ok(rows.into_iter().map(StatusChangeRow::from).collect())
    }

    /// Every status change of the trainers of `experiment` (enrolled, labelling or
    /// watching in it), oldest first: changes made in other experiments and by the admin
    /// API included, since a pause holds everywhere.
    pub async fn status_changes_in(
        &self,
        experiment: ExperimentId,
    ) -> Result<Vec<StatusChangeRow>, StoreError> {
        let rows: Vec<StatusChangeTuple> = sqlx::query_as(concat!(
            "WITH members AS (",
            experiment_members_sql!(),
            "    UNION SELECT trainer_id FROM trainer_status_changes WHERE experiment_id = ?1
             )
             SELECT s.id, s.trainer_id, s.status, s.reason, s.changed_by, s.experiment_id,
                    s.created_at
             FROM trainer_status_changes s JOIN members m ON m.trainer_id = s.trainer_id
             ORDER BY s.id",
        ))
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await?;
        Ok(rows.into_iter().map(StatusChangeRow::from).collect())
    }

    /// Enrols `trainer` in `experiment` unless already enrolled (the first visit's ids stay).
    pub async fn enrol(
        &self,
        trainer: TrainerId,
        experiment: ExperimentId,
        new: &NewEnrolment,
    ) -> Result<(), StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        insert_enrolment_on(self.pool(), trainer, experiment, new, now_ms()).await
    }

    /// The trainer's enrolments, newest first (the first is where /label sends them).
    pub async fn enrolments_of(&self, trainer: TrainerId) -> Result<Vec<EnrolmentRow>, StoreError> {
        let rows: Vec<EnrolmentTuple> = sqlx::query_as(
            "SELECT trainer_id, experiment_id, study_id, session_id, instructions_seen_at,
                 completed_at, created_at, completed_by, invite_id FROM enrolments
                 WHERE trainer_id = ?
                 ORDER BY created_at DESC, experiment_id DESC",
        )
        .bind(trainer.0)
        .fetch_all(self.pool())
        .await?;
        Ok(rows
            .into_iter()
            .map(|r| EnrolmentRow {
                trainer_id: TrainerId(r.0),
                experiment_id: ExperimentId(r.1),
                study_id: r.2,
                session_id: r.3,
                instructions_seen_at: r.4,
                completed_at: r.5,
                completed_by: r.5.map(|_| CompletedBy::from_db(r.7.as_deref())),
                created_at: r.6,
                invite_id: r.8,
            })
            .collect())
    }

    /// The trainer's enrolment in `experiment`, if they are in it.
    pub async fn enrolment(
        &self,
        trainer: TrainerId,
        experiment: ExperimentId,
    ) -> Result<Option<EnrolmentRow>, StoreError> {
        Ok(self
            .enrolments_of(trainer)
            .await?
            .into_iter()
            .find(|e| e.experiment_id == experiment))
    }

    pub async fn mark_instructions_seen(
        &self,
        trainer: TrainerId,
        experiment: ExperimentId,
    ) -> Result<(), StoreError> {
        self.stamp_enrolment(trainer, experiment, Milestone::InstructionsSeen)
            .await
    }

    /// Records that the trainer completed the experiment, and how (the first time only).
    pub async fn mark_completed(
        &self,
        trainer: TrainerId,
        experiment: ExperimentId,
        by: CompletedBy,
    ) -> Result<(), StoreError> {
        self.stamp_enrolment(trainer, experiment, Milestone::Completed(by))
            .await
    }

    /// Keeps a later visit's session id (with its study id) when it differs from the
    /// enrolment's and from every visit kept before, up to [`MAX_LATER_VISITS`] per
    /// enrolment; `true` if it was kept.
    pub async fn record_visit(
        &self,
        trainer: TrainerId,
        experiment: ExperimentId,
        study_id: Option<&str>,
        session_id: &str,
    ) -> Result<bool, StoreError> {
        let _write = self.write_gate().await;
        let done = sqlx::query(
            "INSERT INTO enrolment_visits (trainer_id, experiment_id, study_id, session_id,
                 created_at)
             SELECT ?1, ?2, ?3, ?4, ?5 FROM enrolments en
              WHERE en.trainer_id = ?1 AND en.experiment_id = ?2
                AND en.session_id IS NOT ?4
                AND NOT EXISTS (SELECT 1 FROM enrolment_visits v
                                 WHERE v.trainer_id = ?1 AND v.experiment_id = ?2
                                   AND v.session_id = ?4)
                AND (SELECT COUNT(*) FROM enrolment_visits v
                      WHERE v.trainer_id = ?1 AND v.experiment_id = ?2) < ?6",
        )
        .bind(trainer.0)
        .bind(experiment.0)
        .bind(study_id)
        .bind(session_id)
        .bind(now_ms())
        .bind(MAX_LATER_VISITS)
        .execute(self.pool())
        .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Sets a milestone's time on an enrolment, keeping the first one.
    async fn stamp_enrolment(
        &self,
        trainer: TrainerId,
        experiment: ExperimentId,
        milestone: Milestone,
    ) -> Result<(), StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        let sql = match milestone {
            Milestone::InstructionsSeen => {
                "UPDATE enrolments SET instructions_seen_at = COALESCE(instructions_seen_at, ?)
                 WHERE trainer_id = ? AND experiment_id = ?"
            }
            Milestone::Completed(_) => {
                "UPDATE enrolments SET completed_by = CASE WHEN completed_at IS NULL THEN ?4
                                                      ELSE completed_by END,
                                       completed_at = COALESCE(completed_at, ?1)
                 WHERE trainer_id = ?2 AND experiment_id = ?3"
            }
        };
        let by = match milestone {
            Milestone::Completed(by) => Some(by.as_str()),
            Milestone::InstructionsSeen => None,
        };
        let query = sqlx::query(sql)
            .bind(now_ms())
            .bind(trainer.0)
            .bind(experiment.0);
        match by {
            Some(by) => query.bind(by),
            None => query,
        }
        .execute(self.pool())
        .await?;
        Ok(())
    }
}

/// How a trainer came to complete an experiment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum CompletedBy {
    /// Every quota the experiment sets was met.
    Quota,
    /// The study filled up or finished while they were in it, after they did some work.
    StudyClosed,
}

impl CompletedBy {
    pub fn as_str(self) -> &'static str {
        match self {
            CompletedBy::Quota => "quota",
            CompletedBy::StudyClosed => "study_closed",
        }
    }

    /// Completions recorded before `completed_by` existed were all by quota.
    pub fn from_db(text: Option<&str>) -> CompletedBy {
        match text {
            Some("study_closed") => CompletedBy::StudyClosed,
            _ => CompletedBy::Quota,
        }
    }
}

/// The moments of an enrolment that are stamped once.
#[derive(Clone, Copy)]
enum Milestone {
    InstructionsSeen,
    Completed(CompletedBy),
}

/// Enrols `trainer` in `experiment` unless already enrolled, on `conn` (a transaction's, or
/// the pool).
pub(super) async fn insert_enrolment_on<'e>(
    conn: impl sqlx::SqliteExecutor<'e>,
    trainer: TrainerId,
    experiment: ExperimentId,
    new: &NewEnrolment,
    now: i64,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO enrolments (trainer_id, experiment_id, invite_id, study_id, session_id,
         created_at) VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
    )
    .bind(trainer.0)
    .bind(experiment.0)
    .bind(new.invite_id)
    .bind(&new.study_id)
    .bind(&new.session_id)
    .bind(now)
    .execute(conn)
    .await?;
    Ok(())
}
