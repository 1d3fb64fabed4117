//! Tasks and their leases: pairs queued for trainers, handed out one lease at a time.

use super::{now_ms, Store, StoreError};
use crate::domain::{Choice, ExperimentId, SegmentId, TaskId, TrainerId};

/// Gold tasks are shown to every trainer once: their redundancy is unbounded in practice.
pub const GOLD_REDUNDANCY: i64 = 1_000_000_000;
/// A gold task made by the worker and made plain gets its experiment's redundancy, or this
/// if the experiment's settings name none.
const PLAIN_REDUNDANCY_DEFAULT: i64 = 1;

#[derive(Debug, Clone)]
pub struct TaskRow {
    pub id: TaskId,
    pub experiment_id: ExperimentId,
    pub kind: String,
    pub left_segment_id: SegmentId,
    pub right_segment_id: SegmentId,
    pub labels_count: i64,
    pub redundancy: i64,
}

/// The hidden true returns of a pair's two segments (admin only).
#[derive(Debug, Clone)]
pub struct TaskTruth {
    /// None for a client's segment uploaded without its true rewards.
    pub left_return: Option<f64>,
    pub right_return: Option<f64>,
}

type Row = (i64, i64, String, i64, i64, i64, i64);

fn from_row(r: Row) -> TaskRow {
    TaskRow {
        id: TaskId(r.0),
        experiment_id: ExperimentId(r.1),
        kind: r.2,
        left_segment_id: SegmentId(r.3),
        right_segment_id: SegmentId(r.4),
        labels_count: r.5,
        redundancy: r.6,
    }
}

impl Store {
    pub async fn insert_pair_task(
        &self,
        experiment: ExperimentId,
        left: SegmentId,
        right: SegmentId,
        priority: f64,
        redundancy: i64,
    ) -> Result<TaskId, StoreError> {
        // Group-committed with the labels, like segments (the worker queues pairs one by one).
        self.writer()
            .insert_pair_task(NewPairTask {
                experiment,
                left,
                right,
                priority,
                redundancy,
            })
            .await
            .map(TaskId)
    }

    /// Queues a pair a client asked for, unless the experiment has a task for the same two
    /// segments already (in either order): then that one, its priority set to `priority`
    /// if one is given, reopened if it was withdrawn. Whether a task was made. One
    /// transaction, so a client's retried request never queues the pair twice.
    pub async fn queue_client_pair(
        &self,
        experiment: ExperimentId,
        left: SegmentId,
        right: SegmentId,
        priority: Option<f64>,
        redundancy: i64,
    ) -> Result<(TaskId, bool), StoreError> {
        let _write = self.write_gate().await;
        let mut tx = self.pool().begin().await?;
        let existing: Option<i64> = sqlx::query_scalar(
            "SELECT id FROM tasks WHERE experiment_id = ?1 AND kind = 'pair'
             AND ((left_segment_id = ?2 AND right_segment_id = ?3)
               OR (left_segment_id = ?3 AND right_segment_id = ?2))
             ORDER BY id LIMIT 1",
        )
        .bind(experiment.0)
        .bind(left.0)
        .bind(right.0)
        .fetch_optional(&mut *tx)
        .await?;
        let queued = match existing {
            Some(id) => {
                if let Some(p) = priority {
                    sqlx::query("UPDATE tasks SET priority = ? WHERE id = ?")
                        .bind(p)
                        .bind(id)
                        .execute(&mut *tx)
                        .await?;
                }
                // Asked for again, a withdrawn pair is reopened to the experiment's
                // redundancy (a gold one is shown to every trainer again).
                sqlx::query(
                    "UPDATE tasks SET withdrawn_at = NULL,
                     redundancy = CASE WHEN gold_choice IS NULL THEN MAX(redundancy, ?2)
                                       ELSE ?3 END,
                     plain_redundancy = CASE WHEN gold_choice IS NULL THEN NULL
                                             ELSE MAX(plain_redundancy, ?2) END
                     WHERE id = ?1 AND withdrawn_at IS NOT NULL",
                )
                .bind(id)
                .bind(redundancy)
                .bind(GOLD_REDUNDANCY)
                .execute(&mut *tx)
                .await?;
                (TaskId(id), false)
            }
            None => {
                let task = NewPairTask {
                    experiment,
                    left,
                    right,
                    priority: priority.unwrap_or(0.0),
                    redundancy,
                };
                (insert_pair_task_in(&mut *tx, &task, now_ms()).await?, true)
            }
        };
        tx.commit().await?;
        Ok(queued)
    }

    /// Leases the next task to `trainer` for `ttl_ms`, in one atomic statement.
    ///
    /// Order: a task this trainer already holds; then tasks this trainer has not skipped;
    /// then gold tasks first if `prefer_gold`, else last; then tasks already in progress;
    /// then the highest priority; then tasks nobody holds before those held (by the
    /// latest lease expiry); then the oldest. Skipped: tasks this trainer labelled,
    /// tasks whose labels plus other trainers' live leases already meet the redundancy
    /// wanted, tasks of experiments that are not running, and the ids in `exclude`.
    /// Because gold and skipped tasks are only ordered, never filtered, nobody is told
    /// "no tasks" while one they could take exists.
    pub async fn lease_next_task(
        &self,
        trainer: TrainerId,
        experiment: Option<ExperimentId>,
        exclude: &[TaskId],
        prefer_gold: bool,
        ttl_ms: i64,
    ) -> Result<Option<TaskRow>, StoreError> {
        let lease = self
            .lease_task(LeaseRequest {
                trainer,
                experiment,
                exclude: exclude.to_vec(),
                prefer_gold,
                ttl_ms,
                quota: None,
                tab: None,
            })
            .await?;
        Ok(match lease {
            Lease::Task(task) => Some(task),
            Lease::Nothing | Lease::QuotaMet { .. } => None,
        })
    }

    /// Like [`Store::lease_next_task`], refusing a trainer who met `request.quota`, in the
    /// same transaction as the lease.
    pub async fn lease_task(&self, request: LeaseRequest) -> Result<Lease, StoreError> {
        self.writer().lease(request).await
    }

    /// A trainer passes on a task: their lease is given back and the task comes back to
    /// them only after every other task. False if there is no such task.
    pub async fn skip_task(&self, trainer: TrainerId, task: TaskId) -> Result<bool, StoreError> {
        let _write = self.write_gate().await;
        let mut tx = self.pool().begin().await?;
        let done = sqlx::query(
            "INSERT INTO skips (task_id, trainer_id, created_at)
             SELECT id, ?, ? FROM tasks WHERE id = ?
             ON CONFLICT (task_id, trainer_id) DO UPDATE SET created_at = excluded.created_at",
        )
        .bind(trainer.0)
        .bind(now_ms())
        .bind(task.0)
        .execute(&mut *tx)
        .await?;
        sqlx::query("DELETE FROM leases WHERE task_id = ? AND trainer_id = ?")
            .bind(task.0)
            .bind(trainer.0)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(done.rows_affected() == 1)
    }

    /// Gives back every lease a trainer holds (e.g. when they are paused).
    pub async fn release_leases_of(&self, trainer: TrainerId) -> Result<u64, StoreError> {
        let _write = self.write_gate().await;
        let done = sqlx::query("DELETE FROM leases WHERE trainer_id = ?")
            .bind(trainer.0)
            .execute(self.pool())
            .await?;
        Ok(done.rows_affected())
    }

    /// Makes a task gold with a known answer, shown to every trainer once (so it never
    /// closes), or plain again with `None`.
    pub async fn set_task_gold(
        &self,
        task: TaskId,
        answer: Option<Choice>,
    ) -> Result<bool, StoreError> {
        let _write = self.write_gate().await;
        // Gold keeps the task's own redundancy aside (a withdrawn task's is its labels) and
        // plain gives it back; a task born gold (the worker's) gets its experiment's. A
        // withdrawn task made gold or plain stays closed (its redundancy the labels it has):
        // a gold answer grades those labels. A worker's gold pair withdrawn has no plain
        // redundancy to keep, and made plain took its experiment's and was handed out again.
        let done = sqlx::query(
            "UPDATE tasks SET gold_choice = ?1,
             plain_redundancy = CASE WHEN ?1 IS NULL THEN NULL
                                     WHEN gold_choice IS NULL THEN redundancy
                                     ELSE plain_redundancy END,
             redundancy = CASE
                 WHEN withdrawn_at IS NOT NULL THEN MIN(redundancy, labels_count)
                 WHEN ?1 IS NOT NULL THEN ?3
                 WHEN gold_choice IS NULL THEN redundancy
                 ELSE COALESCE(plain_redundancy,
                               (SELECT json_extract(e.config, '$.redundancy') FROM experiments e
                                 WHERE e.id = tasks.experiment_id),
                               ?2) END
             WHERE id = ?4",
        )
        .bind(answer.map(Choice::as_str))
        .bind(PLAIN_REDUNDANCY_DEFAULT)
        .bind(GOLD_REDUNDANCY)
        .bind(task.0)
        .execute(self.pool())
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// The experiment `task` belongs to, if there is such a task.
    pub async fn task_experiment(&self, task: TaskId) -> Result<Option<ExperimentId>, StoreError> {
        let id: Option<i64> = sqlx::query_scalar("SELECT experiment_id FROM tasks WHERE id = ?")
            .bind(task.0)
            .fetch_optional(self.pool())
            .await?;
        Ok(id.map(ExperimentId))
    }

    /// Stops handing `task` out: its redundancy becomes the labels it has, so it counts as
    /// complete. A trainer who holds a lease on it may still answer. The labels it has, or
    /// None if there is no such task.
    pub async fn withdraw_task(&self, task: TaskId) -> Result<Option<i64>, StoreError> {
        let _write = self.write_gate().await;
        // Its own transaction: see `Store::pool`.
        let mut tx = self.pool().begin().await?;
        // A gold task withdrawn stays withdrawn when it is made plain again.
        let answer = sqlx::query_scalar(
            "UPDATE tasks SET redundancy = labels_count,
                    plain_redundancy = CASE WHEN plain_redundancy IS NULL THEN NULL
                                            ELSE labels_count END,
                    withdrawn_at = COALESCE(withdrawn_at, ?2)
             WHERE id = ?1 RETURNING labels_count",
        )
        .bind(task.0)
        .bind(now_ms())
        .fetch_optional(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(answer)
    }

    /// Queues a gold pair made by the worker from two segments with widely different returns.
    pub async fn insert_gold_task(
        &self,
        experiment: ExperimentId,
        left: SegmentId,
        right: SegmentId,
        answer: Choice,
    ) -> Result<TaskId, StoreError> {
        let _write = self.write_gate().await;
        // Its own transaction: see `Store::pool`.
        let mut tx = self.pool().begin().await?;
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO tasks (experiment_id, kind, left_segment_id, right_segment_id, priority,
             redundancy, gold_choice, created_at) VALUES (?, 'pair', ?, ?, 0, ?, ?, ?) RETURNING id",
        )
        .bind(experiment.0)
        .bind(left.0)
        .bind(right.0)
        .bind(GOLD_REDUNDANCY)
        .bind(answer.as_str())
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(TaskId(id))
    }

    /// Segments already shown in a gold task of `experiment`.
    pub async fn gold_segment_ids(
        &self,
        experiment: ExperimentId,
    ) -> Result<Vec<SegmentId>, StoreError> {
        let ids: Vec<i64> = sqlx::query_scalar(
            "SELECT left_segment_id FROM tasks WHERE experiment_id = ?1 AND gold_choice IS NOT NULL
             UNION SELECT right_segment_id FROM tasks
             WHERE experiment_id = ?1 AND gold_choice IS NOT NULL",
        )
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await?;
        Ok(ids.into_iter().map(SegmentId).collect())
    }

    pub async fn count_gold_tasks(&self, experiment: ExperimentId) -> Result<i64, StoreError> {
        sqlx::query_scalar(
            "SELECT COUNT(*) FROM tasks WHERE experiment_id = ? AND gold_choice IS NOT NULL",
        )
        .bind(experiment.0)
        .fetch_one(self.pool())
        .await
    }

    /// The known answer of a gold task, if it is one.
    pub async fn gold_answer(&self, task: TaskId) -> Result<Option<Choice>, StoreError> {
        let answer: Option<Option<String>> =
            sqlx::query_scalar("SELECT gold_choice FROM tasks WHERE id = ?")
                .bind(task.0)
                .fetch_optional(self.pool())
                .await?;
        Ok(answer.flatten().and_then(|a| Choice::parse(&a).ok()))
    }

    /// Tasks still wanting labels (the queue depth the worker keeps ahead of trainers);
    /// gold tasks never close, so they are not counted, and a finished experiment's are
    /// handed to nobody (until a raised budget reopens it), so it has none.
    pub async fn count_open_tasks(&self, experiment: ExperimentId) -> Result<i64, StoreError> {
        sqlx::query_scalar(
            "SELECT COUNT(*) FROM tasks WHERE experiment_id = ?1 AND labels_count < redundancy
             AND gold_choice IS NULL
             AND NOT EXISTS (SELECT 1 FROM experiments e WHERE e.id = ?1 AND e.status = 'finished')",
        )
        .bind(experiment.0)
        .fetch_one(self.pool())
        .await
    }

    pub async fn count_tasks(&self, experiment: ExperimentId) -> Result<i64, StoreError> {
        sqlx::query_scalar("SELECT COUNT(*) FROM tasks WHERE experiment_id = ?")
            .bind(experiment.0)
            .fetch_one(self.pool())
            .await
    }

    /// Tasks of `experiment` that are not gold: the pairs its worker queued.
    pub async fn count_pairs_queued(&self, experiment: ExperimentId) -> Result<i64, StoreError> {
        sqlx::query_scalar(
            "SELECT COUNT(*) FROM tasks WHERE experiment_id = ? AND gold_choice IS NULL",
        )
        .bind(experiment.0)
        .fetch_one(self.pool())
        .await
    }

    pub async fn task_truth(&self, id: TaskId) -> Result<Option<TaskTruth>, StoreError> {
        let row: Option<(Option<f64>, Option<f64>)> = sqlx::query_as(
            "SELECT CASE WHEN l.true_return_known THEN l.true_return END,
             CASE WHEN r.true_return_known THEN r.true_return END FROM tasks t
             JOIN segments l ON l.id = t.left_segment_id
             JOIN segments r ON r.id = t.right_segment_id WHERE t.id = ?",
        )
        .bind(id.0)
        .fetch_optional(self.pool())
        .await?;
        Ok(row.map(|(left_return, right_return)| TaskTruth {
            left_return,
            right_return,
        }))
    }

    /// Deletes leases that ran out; they no longer hold anything back, this only keeps the table small.
    pub async fn delete_expired_leases(&self) -> Result<u64, StoreError> {
        let _write = self.write_gate().await;
        let done = sqlx::query("DELETE FROM leases WHERE expires_at <= ?")
            .bind(now_ms())
            .execute(self.pool())
            .await?;
        Ok(done.rows_affected())
    }
}

impl Store {
    /// Queues many pairs at once, in one statement group-committed with the labels (for
    /// load benchmarks and bulk imports).
    pub async fn insert_pair_tasks(
        &self,
        experiment: ExperimentId,
        pairs: &[(SegmentId, SegmentId)],
        redundancy: i64,
    ) -> Result<u64, StoreError> {
        self.writer()
            .insert_pair_tasks(experiment, pairs.to_vec(), redundancy)
            .await
    }
}

/// Queues one pair on `conn` (a transaction of the pool's): for writes that go with others
/// in one transaction, which the writer's group commit ([`insert_pair_task_on`]) cannot.
pub(super) async fn insert_pair_task_in<'e>(
    conn: impl sqlx::SqliteExecutor<'e>,
    t: &NewPairTask,
    now: i64,
) -> Result<TaskId, StoreError> {
    let id: i64 = sqlx::query_scalar(
        "INSERT INTO tasks (experiment_id, kind, left_segment_id, right_segment_id,
         priority, redundancy, created_at)
         VALUES (?, 'pair', ?, ?, ?, ?, ?) RETURNING id",
    )
    .bind(t.experiment.0)
    .bind(t.left.0)
    .bind(t.right.0)
    .bind(t.priority)
    .bind(t.redundancy)
    .bind(now)
    .fetch_one(conn)
    .await?;
    Ok(TaskId(id))
}

/// Queues many pairs inside the writer's open transaction, in one statement: a row per
/// element of a JSON array of id pairs. How many were queued.
pub(super) fn insert_pair_tasks_on(
    conn: &rusqlite::Connection,
    experiment: ExperimentId,
    pairs: &[(SegmentId, SegmentId)],
    redundancy: i64,
) -> rusqlite::Result<u64> {
    let pairs_json =
        serde_json::to_string(&pairs.iter().map(|(l, r)| [l.0, r.0]).collect::<Vec<_>>())
            .map_err(|e| rusqlite::Error::ToSqlConversionFailure(e.into()))?;
    let inserted = conn
        .prepare_cached(
            "INSERT INTO tasks (experiment_id, kind, left_segment_id, right_segment_id,
             priority, redundancy, created_at)
             SELECT ?1, 'pair', value ->> 0, value ->> 1, 0, ?2, ?3 FROM json_each(?4)",
        )?
        .execute(rusqlite::params![
            experiment.0,
            redundancy,
            now_ms(),
            pairs_json
        ])?;
    Ok(inserted as u64)
}

/// A pair queued for trainers.
#[derive(Debug, Clone)]
pub(super) struct NewPairTask {
    pub experiment: ExperimentId,
    pub left: SegmentId,
    pub right: SegmentId,
    pub priority: f64,
    pub redundancy: i64,
}

/// Queues one pair inside the writer's open transaction; its id.
pub(super) fn insert_pair_task_on(
    conn: &rusqlite::Connection,
    t: &NewPairTask,
) -> rusqlite::Result<i64> {
    conn.prepare_cached(
        "INSERT INTO tasks (experiment_id, kind, left_segment_id, right_segment_id, priority,
         redundancy, created_at) VALUES (?, 'pair', ?, ?, ?, ?, ?) RETURNING id",
    )?
    .query_row(
        rusqlite::params![
            t.experiment.0,
            t.left.0,
            t.right.0,
            t.priority,
            t.redundancy,
            now_ms()
        ],
        |r| r.get(0),
    )
}

/// What a trainer asks for when they want their next task.
#[derive(Debug, Clone)]
pub struct LeaseRequest {
    pub trainer: TrainerId,
    pub experiment: Option<ExperimentId>,
    pub exclude: Vec<TaskId>,
    pub prefer_gold: bool,
    pub ttl_ms: i64,
    /// The experiment's quota: a trainer who has given this many labels in `experiment`
    /// gets [`Lease::QuotaMet`] instead of a task.
    pub quota: Option<i64>,
    /// The browser tab asking (the label page's id for itself): a task the trainer holds
    /// in another tab is not handed to this one. `None`: any of theirs comes back first.
    pub tab: Option<String>,
}

/// What asking for the next task got.
#[derive(Debug, Clone)]
pub enum Lease {
    /// This task, leased to the trainer.
    Task(TaskRow),
    /// Nothing to do now.
    Nothing,
    /// The trainer met the quota, with this many labels in the experiment.
    QuotaMet { labels: i64 },
}

const TASK_BY_ID: &str = "SELECT id, experiment_id, kind, left_segment_id, right_segment_id,
     labels_count, redundancy FROM tasks WHERE id = ?";

/// One task's row on the writer's connection.
pub(super) fn task_on(
    conn: &rusqlite::Connection,
    id: TaskId,
) -> rusqlite::Result<Option<TaskRow>> {
    use rusqlite::OptionalExtension;
    conn.prepare_cached(TASK_BY_ID)?
        .query_row([id.0], |r| {
            Ok(from_row((
                r.get(0)?,
                r.get(1)?,
                r.get(2)?,
                r.get(3)?,
                r.get(4)?,
                r.get(5)?,
                r.get(6)?,
            )))
        })
        .optional()
}

/// Live leases one trainer may hold: a page's pair and the one it fetched ahead, in two
/// tabs. Past it the oldest are given back as a new one is taken, so one identity cannot
/// hold a study's every pair away from the others by asking again and again.
pub const MAX_LEASES_PER_TRAINER: i64 = 4;

/// Gives back `trainer`'s leases beyond the [`MAX_LEASES_PER_TRAINER`] latest to expire,
/// never `kept` (the one just taken); of leases taken in the same millisecond, the later
/// taken (the higher rowid) stays (the order was SQLite's choice, and a fast client saw its
/// newer pair given back).
pub(super) fn release_leases_beyond_on(
    conn: &rusqlite::Connection,
    trainer: TrainerId,
    kept: TaskId,
) -> rusqlite::Result<usize> {
    conn.prepare_cached(
        "DELETE FROM leases WHERE trainer_id = ?1 AND task_id != ?2 AND task_id NOT IN (
             SELECT task_id FROM leases WHERE trainer_id = ?1
             ORDER BY task_id = ?2 DESC, expires_at DESC, rowid DESC LIMIT ?3)",
    )?
    .execute(rusqlite::params![trainer.0, kept.0, MAX_LEASES_PER_TRAINER])
}

/// Leases the next task inside the writer's open transaction (see [`Store::lease_next_task`]
/// for the order). The common case — one experiment, no gold wanted, the trainer holding no
/// live lease — walks the `tasks_queue` index in order and stops at the first task that
/// fits; anything else, or nothing found that way, takes the full ordering over every open
/// task (which also hands a trainer back the task they hold). A trainer in no experiment
/// (an API trainer, a visitor of the bare `/label`) is handed only tasks of experiments that
/// are not studies: none with instructions, a quota or a completion code, which apply to
/// those who join through the study's link.
pub(super) fn lease_next_on(
    conn: &rusqlite::Connection,
    req: &LeaseRequest,
) -> rusqlite::Result<Option<TaskId>> {
    use rusqlite::{params, OptionalExtension};
    let now = now_ms();
    let exclude_json = serde_json::to_string(&req.exclude.iter().map(|t| t.0).collect::<Vec<_>>())
        .unwrap_or_else(|_| "[]".into());
    if let (Some(experiment), false) = (req.experiment, req.prefer_gold) {
        let leased: Option<i64> = conn
            .prepare_cached(
                "INSERT INTO leases (task_id, trainer_id, expires_at, tab, handed_at)
             SELECT t.id, ?1, ?2, ?6, ?5 FROM tasks t INDEXED BY tasks_queue
             WHERE t.experiment_id = ?3 AND t.gold_choice IS NULL
               AND t.labels_count < t.redundancy
               AND NOT EXISTS (SELECT 1 FROM leases h WHERE h.trainer_id = ?1
                               AND h.expires_at > ?5)
               AND EXISTS (SELECT 1 FROM experiments e WHERE e.id = ?3
                           AND e.status = 'running'
                           AND (json_extract(e.config, '$.total_labels') IS NULL
                                OR e.labels_count < json_extract(e.config, '$.total_labels')))
               AND t.id NOT IN (SELECT value FROM json_each(?4))
               AND NOT EXISTS (SELECT 1 FROM labels l WHERE l.task_id = t.id
                               AND l.trainer_id = ?1)
               AND NOT EXISTS (SELECT 1 FROM skips s WHERE s.task_id = t.id
                               AND s.trainer_id = ?1)
               AND t.labels_count + (SELECT COUNT(*) FROM leases o WHERE o.task_id = t.id
                    AND o.expires_at > ?5) < t.redundancy
             ORDER BY t.labels_count DESC, t.priority DESC, t.leased_at ASC, t.id ASC
             LIMIT 1
             ON CONFLICT (task_id, trainer_id) DO UPDATE SET expires_at = excluded.expires_at,
                 tab = excluded.tab,
                 -- A live lease handed again (a reload) keeps its start; an expired one starts anew.
                 handed_at = CASE WHEN leases.expires_at > ?5 THEN leases.handed_at
                                  ELSE excluded.handed_at END
             RETURNING task_id",
            )?
            .query_row(
                params![
                    req.trainer.0,
                    now + req.ttl_ms,
                    experiment.0,
                    exclude_json,
                    now,
                    req.tab
                ],
                |r| r.get(0),
            )
            .optional()?;
        if let Some(id) = leased {
            return Ok(Some(TaskId(id)));
        }
    }
    let leased: Option<i64> = conn
        .prepare_cached(
            "INSERT INTO leases (task_id, trainer_id, expires_at, tab, handed_at)
         SELECT t.id, ?1, ?2, ?7, ?5 FROM tasks t
         WHERE t.experiment_id IN (
                 SELECT e.id FROM experiments e
                 WHERE e.status = 'running'
                   AND (json_extract(e.config, '$.total_labels') IS NULL
                        OR e.labels_count < json_extract(e.config, '$.total_labels'))
                   AND (e.id = ?3
                        OR (?3 IS NULL
                            AND COALESCE(json_extract(e.config, '$.instructions'), '') = ''
                            AND json_extract(e.config, '$.quota') IS NULL
                            AND json_extract(e.config, '$.completion_code') IS NULL)))
           AND t.labels_count < t.redundancy
           AND t.id NOT IN (SELECT value FROM json_each(?4))
           AND NOT EXISTS (SELECT 1 FROM labels l WHERE l.task_id = t.id AND l.trainer_id = ?1)
           AND t.labels_count + (SELECT COUNT(*) FROM leases o WHERE o.task_id = t.id
                AND o.trainer_id != ?1 AND o.expires_at > ?5) < t.redundancy
           -- Not a task the trainer holds in another of their tabs.
           AND NOT EXISTS (SELECT 1 FROM leases x WHERE x.task_id = t.id AND x.trainer_id = ?1
                           AND x.expires_at > ?5 AND ?7 IS NOT NULL AND x.tab IS NOT NULL
                           AND x.tab != ?7)
         ORDER BY EXISTS (SELECT 1 FROM leases m WHERE m.task_id = t.id AND m.trainer_id = ?1
                          AND m.expires_at > ?5) DESC,
                  EXISTS (SELECT 1 FROM skips s WHERE s.task_id = t.id AND s.trainer_id = ?1) ASC,
                  (t.gold_choice IS NOT NULL) = ?6 DESC,
                  CASE WHEN t.gold_choice IS NULL THEN t.labels_count ELSE 0 END DESC,
                  t.priority DESC, t.leased_at ASC, t.id ASC
         LIMIT 1
         ON CONFLICT (task_id, trainer_id) DO UPDATE SET expires_at = excluded.expires_at,
             tab = excluded.tab,
             handed_at = CASE WHEN leases.expires_at > ?5 THEN leases.handed_at
                              ELSE excluded.handed_at END
         RETURNING task_id",
        )?
        .query_row(
            params![
                req.trainer.0,
                now + req.ttl_ms,
                req.experiment.map(|e| e.0),
                exclude_json,
                now,
                req.prefer_gold,
                req.tab
            ],
            |r| r.get(0),
        )
        .optional()?;
    Ok(leased.map(TaskId))
}
