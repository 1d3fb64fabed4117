//! Tasks and their leases: pairs queued for trainers, handed out one lease at a time.

use super::{now_ms, Store, StoreError};
use crate::domain::{ExperimentId, SegmentId, TaskId, TrainerId};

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
    pub left_return: f64,
    pub right_return: f64,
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
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO tasks (experiment_id, kind, left_segment_id, right_segment_id, priority,
             redundancy, created_at) VALUES (?, 'pair', ?, ?, ?, ?, ?) RETURNING id",
        )
        .bind(experiment.0)
        .bind(left.0)
        .bind(right.0)
        .bind(priority)
        .bind(redundancy)
        .bind(now_ms())
        .fetch_one(self.pool())
        .await?;
        Ok(TaskId(id))
    }

    pub async fn task(&self, id: TaskId) -> Result<Option<TaskRow>, StoreError> {
        let row: Option<Row> = sqlx::query_as(
            "SELECT id, experiment_id, kind, left_segment_id, right_segment_id, labels_count,
             redundancy FROM tasks WHERE id = ?",
        )
        .bind(id.0)
        .fetch_optional(self.pool())
        .await?;
        Ok(row.map(from_row))
    }

    /// Leases the next task to `trainer` for `ttl_ms`, in one atomic statement.
    ///
    /// Order: a task this trainer already holds, then tasks already in progress, then the
    /// highest priority, then the oldest. Skipped: tasks this trainer labelled, tasks whose
    /// labels plus other trainers' live leases already meet the redundancy wanted, tasks of
    /// experiments that are not running, and the ids in `exclude`.
    pub async fn lease_next_task(
        &self,
        trainer: TrainerId,
        experiment: Option<ExperimentId>,
        exclude: &[TaskId],
        ttl_ms: i64,
    ) -> Result<Option<TaskRow>, StoreError> {
        let now = now_ms();
        let exclude_json = serde_json::to_string(&exclude.iter().map(|t| t.0).collect::<Vec<_>>())
            .unwrap_or_else(|_| "[]".into());
        let leased: Option<i64> = sqlx::query_scalar(
            "INSERT INTO leases (task_id, trainer_id, expires_at)
             SELECT t.id, ?1, ?2 FROM tasks t JOIN experiments e ON e.id = t.experiment_id
             WHERE e.status IN ('running', 'finished')
               AND (?3 IS NULL OR t.experiment_id = ?3)
               AND t.labels_count < t.redundancy
               AND t.id NOT IN (SELECT value FROM json_each(?4))
               AND NOT EXISTS (SELECT 1 FROM labels l WHERE l.task_id = t.id AND l.trainer_id = ?1)
               AND t.labels_count + (SELECT COUNT(*) FROM leases o WHERE o.task_id = t.id
                    AND o.trainer_id != ?1 AND o.expires_at > ?5) < t.redundancy
             ORDER BY EXISTS (SELECT 1 FROM leases m WHERE m.task_id = t.id AND m.trainer_id = ?1
                              AND m.expires_at > ?5) DESC,
                      t.labels_count DESC, t.priority DESC, t.id ASC
             LIMIT 1
             ON CONFLICT (task_id, trainer_id) DO UPDATE SET expires_at = excluded.expires_at
             RETURNING task_id",
        )
        .bind(trainer.0)
        .bind(now + ttl_ms)
        .bind(experiment.map(|e| e.0))
        .bind(exclude_json)
        .bind(now)
        .fetch_optional(self.pool())
        .await?;
        match leased {
            Some(id) => self.task(TaskId(id)).await,
            None => Ok(None),
        }
    }

    /// Tasks still wanting labels (the queue depth the worker keeps ahead of trainers).
    pub async fn count_open_tasks(&self, experiment: ExperimentId) -> Result<i64, StoreError> {
        sqlx::query_scalar(
            "SELECT COUNT(*) FROM tasks WHERE experiment_id = ? AND labels_count < redundancy",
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

    pub async fn task_truth(&self, id: TaskId) -> Result<Option<TaskTruth>, StoreError> {
        let row: Option<(f64, f64)> = sqlx::query_as(
            "SELECT l.true_return, r.true_return FROM tasks t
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
        let done = sqlx::query("DELETE FROM leases WHERE expires_at <= ?")
            .bind(now_ms())
            .execute(self.pool())
            .await?;
        Ok(done.rows_affected())
    }
}
