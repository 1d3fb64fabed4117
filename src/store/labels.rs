//! Labels: one row per answer, written by the group-committing writer with its task's counter (a trigger) in the same transaction.

use super::tasks::{task_on, TaskRow};
use super::{now_ms, Store, StoreError};
use crate::domain::{Choice, ExperimentId, TaskId, TrainerId};

#[derive(Debug, Clone)]
pub struct NewLabel {
    pub task: TaskId,
    pub trainer: TrainerId,
    pub choice: Choice,
    pub response_ms: Option<i64>,
    pub idempotency_key: Option<String>,
    pub playback: Playback,
}

/// How the trainer played a pair before answering, as their page reports it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Playback {
    /// Time the pair stood paused or stepped frame by frame while on screen.
    pub paused_ms: Option<i64>,
    /// The slowest speed it played at (1, 0.5, 0.25 on the label page).
    pub slowest_speed: Option<f64>,
}

/// What happened to a submitted label.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LabelInsert {
    /// Stored now, with this id.
    Inserted(i64),
    /// The same idempotency key was used before: this is the first result.
    Replayed(i64),
    /// This trainer already labelled this task (with another or no key).
    AlreadyLabelled,
    /// The task has all the labels it wants and this trainer holds no lease on it (a
    /// trainer who was handed the task may still answer after their lease ran out).
    Full,
    /// No such task.
    NoTask,
    /// The trainer holds no lease on the task and its experiment is paused: only a trainer
    /// it was handed to may answer it now.
    Paused,
    /// The trainer holds no lease on the task and its experiment is finished or failed
    /// (its status): no new answers but those of trainers it was handed to.
    Closed(&'static str),
    /// The trainer holds no lease on the task and has given the experiment's `quota`.
    QuotaMet(i64),
    /// The trainer holds no lease on the task and its experiment has all the
    /// `total_labels` it asks for.
    BudgetMet(i64),
    /// The idempotency key was used before for another task (which got that label).
    KeyUsedFor(TaskId),
    /// The idempotency key was used before for this task with another answer, the one
    /// stored (a retry must send the same body).
    KeyUsedWith(StoredAnswer),
}

/// A stored label's answer as its body gave it: what a retry under its key must repeat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StoredAnswer {
    pub choice: Choice,
    pub response_ms: Option<i64>,
    pub playback: Playback,
}

/// The labels a restarted worker need not read ([`Store::label_backlog`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LabelBacklog {
    /// Label id up to which they lie (0: none).
    pub before: i64,
    /// Labels up to it.
    pub labels: usize,
    /// Of them, the ones a reward model trains on (not "can't tell").
    pub trainable: usize,
}

/// A label's outcome, with what the answer to its trainer needs, read in its transaction.
#[derive(Debug, Clone)]
pub struct LabelStored {
    pub outcome: LabelInsert,
    /// The task labelled, when the label is stored (now, or before for a replay).
    pub task: Option<TaskRow>,
    /// Labels the trainer has given in the task's experiment, and in all (0 without a task).
    pub labels_in_experiment: i64,
    pub labels_overall: i64,
}

#[derive(Debug, Clone)]
pub struct LabelRow {
    pub id: i64,
    pub task_id: TaskId,
    pub trainer_id: TrainerId,
    pub choice: Choice,
    pub left_segment_id: i64,
    pub right_segment_id: i64,
    pub response_ms: Option<i64>,
    pub created_at: i64,
}

/// id, task, trainer, choice, left segment, right segment, response ms, created at.
type LabelTuple = (i64, i64, i64, String, i64, i64, Option<i64>, i64);

/// A label with what an admin export adds: the environment and the pair's hidden true returns.
#[derive(Debug, Clone)]
pub struct LabelDetail {
    pub label: LabelRow,
    pub env_id: String,
    /// None where a client's segment came without its true rewards.
    pub left_true_return: Option<f64>,
    pub right_true_return: Option<f64>,
    /// The client's names for the two segments, where it gave them.
    pub left_client_ref: Option<String>,
    pub right_client_ref: Option<String>,
    /// The pair's gold answer when the label was given; `None`: not a gold pair then.
    pub gold_choice: Option<Choice>,
    /// Versions of the policies that acted in the two segments.
    pub left_policy_version: i64,
    pub right_policy_version: i64,
    /// When the label's pair was withdrawn (stale: no more labels wanted); `None` if it is
    /// open or was queued again.
    pub pair_withdrawn_at: Option<i64>,
    pub playback: Playback,
    /// Time from the pair's hand-out (or the trainer's previous answer or skip, if later:
    /// the page fetches the next pair while one is shown) to the label's arrival, by the
    /// server's clock (the trainer's `response_ms` is their page's own figure); `None`
    /// without a lease.
    pub held_ms: Option<i64>,
}

/// A row of [`Store::labels_with_truth_after`], by column name.
#[derive(sqlx::FromRow)]
struct LabelDetailColumns {
    id: i64,
    task_id: i64,
    trainer_id: i64,
    choice: String,
    left_segment_id: i64,
    right_segment_id: i64,
    response_ms: Option<i64>,
    created_at: i64,
    env_id: String,
    left_true_return: Option<f64>,
    right_true_return: Option<f64>,
    left_client_ref: Option<String>,
    right_client_ref: Option<String>,
    gold_choice: Option<String>,
    left_policy_version: i64,
    right_policy_version: i64,
    withdrawn_at: Option<i64>,
    paused_ms: Option<i64>,
    slowest_speed: Option<f64>,
    held_ms: Option<i64>,
}

fn label_from(r: LabelTuple) -> Result<LabelRow, StoreError> {
    Ok(LabelRow {
        id: r.0,
        task_id: TaskId(r.1),
        trainer_id: TrainerId(r.2),
        // The column's CHECK allows only valid choices; anything else is a corrupt row, and
        // an error rather than a silently shorter page (which would end a cursor early).
        choice: Choice::parse(&r.3).map_err(|e| StoreError::Decode(e.into()))?,
        left_segment_id: r.4,
        right_segment_id: r.5,
        response_ms: r.6,
        created_at: r.7,
    })
}

impl Store {
    /// Stores a label durably and counts it on its task: through the group-committing
    /// writer, so the answer comes only after the commit holding it is fsynced.
    pub async fn insert_label(&self, label: &NewLabel) -> Result<LabelInsert, StoreError> {
        Ok(self.store_label(label).await?.outcome)
    }

    /// The task `trainer` labelled with this Idempotency-Key, if any.
    pub async fn task_labelled_with_key(
        &self,
        trainer: TrainerId,
        key: &str,
    ) -> Result<Option<TaskId>, StoreError> {
        let task: Option<i64> = sqlx::query_scalar(
            "SELECT task_id FROM labels WHERE trainer_id = ? AND idempotency_key = ?",
        )
        .bind(trainer.0)
        .bind(key)
        .fetch_optional(self.pool())
        .await?;
        Ok(task.map(TaskId))
    }

    /// Like [`Store::insert_label`], with the task and the trainer's label counts as of
    /// the same commit (what the answer to the trainer shows).
    pub async fn store_label(&self, label: &NewLabel) -> Result<LabelStored, StoreError> {
        self.writer().insert_label(label.clone()).await
    }

    /// Where a restarted worker's reading of the labels may begin when it keeps only the
    /// newest `keep` it can train on ("can't tell" teaches nothing): the id before them
    /// (0: read all), and how many labels, and how many of them trainable, lie up to it.
    pub async fn label_backlog(
        &self,
        experiment: ExperimentId,
        keep: usize,
    ) -> Result<LabelBacklog, StoreError> {
        let (before, labels, trainable): (i64, i64, i64) = sqlx::query_as(
            "WITH cut(id) AS (SELECT COALESCE((SELECT id FROM labels
                 WHERE experiment_id = ?1 AND choice != 'cant_tell'
                 ORDER BY id DESC LIMIT 1 OFFSET ?2), 0))
             SELECT (SELECT id FROM cut), COUNT(*), COALESCE(SUM(choice != 'cant_tell'), 0)
             FROM labels WHERE experiment_id = ?1 AND id <= (SELECT id FROM cut)",
        )
        .bind(experiment.0)
        .bind(keep as i64)
        .fetch_one(self.pool())
        .await?;
        Ok(LabelBacklog {
            before,
            labels: labels.max(0) as usize,
            trainable: trainable.max(0) as usize,
        })
    }

    /// Labels of an experiment with id > `after`, oldest first, with their pairs' segment ids.
    pub async fn labels_after(
        &self,
        experiment: ExperimentId,
        after: i64,
        limit: i64,
    ) -> Result<Vec<LabelRow>, StoreError> {
        let rows: Vec<LabelTuple> = sqlx::query_as(
            "SELECT l.id, l.task_id, l.trainer_id, l.choice, t.left_segment_id, t.right_segment_id,
             l.response_ms, l.created_at
             FROM labels l JOIN tasks t ON t.id = l.task_id
             WHERE l.experiment_id = ? AND l.id > ? ORDER BY l.id LIMIT ?",
        )
        .bind(experiment.0)
        .bind(after)
        .bind(limit)
        .fetch_all(self.pool())
        .await?;
        rows.into_iter().map(label_from).collect()
    }

    /// Like [`Store::labels_after`], with the environment and both segments' true returns
    /// (for admins: the labels API and `clicker export`).
    pub async fn labels_with_truth_after(
        &self,
        experiment: ExperimentId,
        after: i64,
        limit: i64,
    ) -> Result<Vec<LabelDetail>, StoreError> {
        let rows: Vec<LabelDetailColumns> = sqlx::query_as(
            "SELECT l.id, l.task_id, l.trainer_id, l.choice, t.left_segment_id, t.right_segment_id,
             l.response_ms, l.created_at, e.env_id,
             CASE WHEN ls.true_return_known THEN ls.true_return END AS left_true_return,
             CASE WHEN rs.true_return_known THEN rs.true_return END AS right_true_return,
             ls.client_ref AS left_client_ref, rs.client_ref AS right_client_ref, l.gold_choice,
             ls.policy_version AS left_policy_version, rs.policy_version AS right_policy_version,
             t.withdrawn_at, l.paused_ms, l.slowest_speed, l.held_ms
             FROM labels l JOIN tasks t ON t.id = l.task_id
             JOIN experiments e ON e.id = l.experiment_id
             JOIN segments ls ON ls.id = t.left_segment_id
             JOIN segments rs ON rs.id = t.right_segment_id
             WHERE l.experiment_id = ? AND l.id > ? ORDER BY l.id LIMIT ?",
        )
        .bind(experiment.0)
        .bind(after)
        .bind(limit)
        .fetch_all(self.pool())
        .await?;
        let decode = |e: String| StoreError::Decode(e.into());
        rows.into_iter()
            .map(|r| {
                Ok(LabelDetail {
                    label: label_from((
                        r.id,
                        r.task_id,
                        r.trainer_id,
                        r.choice,
                        r.left_segment_id,
                        r.right_segment_id,
                        r.response_ms,
                        r.created_at,
                    ))?,
                    env_id: r.env_id,
                    left_true_return: r.left_true_return,
                    right_true_return: r.right_true_return,
                    left_client_ref: r.left_client_ref,
                    right_client_ref: r.right_client_ref,
                    gold_choice: r
                        .gold_choice
                        .as_deref()
                        .map(Choice::parse)
                        .transpose()
                        .map_err(decode)?,
                    left_policy_version: r.left_policy_version,
                    right_policy_version: r.right_policy_version,
                    pair_withdrawn_at: r.withdrawn_at,
                    playback: Playback {
                        paused_ms: r.paused_ms,
                        slowest_speed: r.slowest_speed,
                    },
                    held_ms: r.held_ms,
                })
            })
            .collect()
    }

    /// The experiment's labels, from the count each stored label adds (migration 0014),
    /// not a scan of them; 0 for no such experiment.
    pub async fn count_labels(&self, experiment: ExperimentId) -> Result<i64, StoreError> {
        let count: Option<i64> =
            sqlx::query_scalar("SELECT labels_count FROM experiments WHERE id = ?")
                .bind(experiment.0)
                .fetch_optional(self.pool())
                .await?;
        Ok(count.unwrap_or(0))
    }

    pub async fn count_labels_by_trainer(&self, trainer: TrainerId) -> Result<i64, StoreError> {
        sqlx::query_scalar("SELECT COUNT(*) FROM labels WHERE trainer_id = ?")
            .bind(trainer.0)
            .fetch_one(self.pool())
            .await
    }

    pub async fn count_labels_in_experiment_by(
        &self,
        trainer: TrainerId,
        experiment: ExperimentId,
    ) -> Result<i64, StoreError> {
        sqlx::query_scalar("SELECT COUNT(*) FROM labels WHERE trainer_id = ? AND experiment_id = ?")
            .bind(trainer.0)
            .bind(experiment.0)
            .fetch_one(self.pool())
            .await
    }
}

impl Store {
    /// Every label id of an experiment, ascending (to check that acknowledged labels are stored).
    pub async fn label_ids(&self, experiment: ExperimentId) -> Result<Vec<i64>, StoreError> {
        sqlx::query_scalar("SELECT id FROM labels WHERE experiment_id = ? ORDER BY id")
            .bind(experiment.0)
            .fetch_all(self.pool())
            .await
    }
}

/// Inserts one label inside the writer's open transaction, with the task's row when the
/// label is stored now or was before (a replay). The `labels_counted` trigger counts it on
/// its task and ends the trainer's lease in the same statement.
pub(super) fn insert_label_on(
    conn: &rusqlite::Connection,
    label: &NewLabel,
) -> rusqlite::Result<(LabelInsert, Option<TaskRow>)> {
    use rusqlite::{params, OptionalExtension};
    // A trainer holding the task's lease may always answer it. Without one (it ran out, or
    // a script names task ids) the task must be one `tasks/next` could hand them now: open,
    // in an experiment handing out tasks and short of its label budget, and the trainer
    // short of its quota.
    let inserted: Option<i64> = conn
        .prepare_cached(
            "INSERT INTO labels (task_id, experiment_id, trainer_id, choice, response_ms,
             idempotency_key, created_at, gold_choice, paused_ms, slowest_speed, held_ms)
             SELECT t.id, t.experiment_id, ?1, ?2, ?3, ?4, ?5, t.gold_choice, ?7, ?8,
                    -- From when the pair could first be on their screen: its hand-out, or
                    -- their last answer or skip if later (the page fetches the next pair
                    -- while one is shown). Never below 0 (a clock stepped back). The last
                    -- rows by rowid are one seek down each trainer index (a MAX over the
                    -- column read every row of the trainer's: a fifth of the labels/s).
                    MAX(0, ?5 - MAX(
                        (SELECT l.handed_at FROM leases l
                         WHERE l.task_id = t.id AND l.trainer_id = ?1),
                        COALESCE((SELECT m.created_at FROM labels m
                                  WHERE m.trainer_id = ?1 AND m.experiment_id = t.experiment_id
                                  ORDER BY m.id DESC LIMIT 1), 0),
                        COALESCE((SELECT s.created_at FROM skips s INDEXED BY skips_by_trainer
                                  WHERE s.trainer_id = ?1 ORDER BY s.rowid DESC LIMIT 1), 0)))
             FROM tasks t JOIN experiments e ON e.id = t.experiment_id WHERE t.id = ?6
               AND (EXISTS (SELECT 1 FROM leases l WHERE l.task_id = t.id AND l.trainer_id = ?1)
                    OR (t.labels_count < t.redundancy
                        AND e.status = 'running'
                        AND (json_extract(e.config, '$.total_labels') IS NULL
                             OR e.labels_count < json_extract(e.config, '$.total_labels'))
                        AND (json_extract(e.config, '$.quota') IS NULL
                             OR (SELECT COUNT(*) FROM labels m
                                 WHERE m.trainer_id = ?1 AND m.experiment_id = t.experiment_id)
                                < json_extract(e.config, '$.quota'))))
             ON CONFLICT DO NOTHING RETURNING id",
        )?
        .query_row(
            params![
                label.trainer.0,
                label.choice.as_str(),
                label.response_ms,
                label.idempotency_key,
                now_ms(),
                label.task.0,
                label.playback.paused_ms,
                label.playback.slowest_speed
            ],
            |r| r.get(0),
        )
        .optional()?;
    if let Some(id) = inserted {
        return Ok((LabelInsert::Inserted(id), task_on(conn, label.task)?));
    }
    // Not stored: say why (rare, so a few cheap lookups are fine).
    if let Some(key) = &label.idempotency_key {
        type FirstRow = (i64, i64, String, Option<i64>, Option<i64>, Option<f64>);
        let first: Option<FirstRow> = conn
            .prepare_cached(
                "SELECT id, task_id, choice, response_ms, paused_ms, slowest_speed FROM labels
                 WHERE trainer_id = ? AND idempotency_key = ?",
            )?
            .query_row(params![label.trainer.0, key], |r| {
                Ok((
                    r.get(0)?,
                    r.get(1)?,
                    r.get(2)?,
                    r.get(3)?,
                    r.get(4)?,
                    r.get(5)?,
                ))
            })
            .optional()?;
        match first {
            Some((first, task, choice, response_ms, paused_ms, slowest_speed))
                if task == label.task.0 =>
            {
                let stored = StoredAnswer {
                    choice: Choice::parse(&choice)
                        .map_err(|e| rusqlite::Error::ToSqlConversionFailure(e.into()))?,
                    response_ms,
                    playback: Playback {
                        paused_ms,
                        slowest_speed,
                    },
                };
                let sent = StoredAnswer {
                    choice: label.choice,
                    response_ms: label.response_ms,
                    playback: label.playback,
                };
                if stored != sent {
                    return Ok((LabelInsert::KeyUsedWith(stored), None));
                }
                return Ok((LabelInsert::Replayed(first), task_on(conn, label.task)?));
            }
            Some((_, task, ..)) => return Ok((LabelInsert::KeyUsedFor(TaskId(task)), None)),
            None => {}
        }
    }
    let Some(task) = task_on(conn, label.task)? else {
        return Ok((LabelInsert::NoTask, None));
    };
    let labelled: Option<i64> = conn
        .prepare_cached("SELECT id FROM labels WHERE task_id = ? AND trainer_id = ?")?
        .query_row(params![label.task.0, label.trainer.0], |r| r.get(0))
        .optional()?;
    if labelled.is_some() {
        return Ok((LabelInsert::AlreadyLabelled, None));
    }
    if task.labels_count >= task.redundancy {
        return Ok((LabelInsert::Full, None));
    }
    let (status, quota, given, budget, labels): (String, Option<i64>, i64, Option<i64>, i64) = conn
        .prepare_cached(
            "SELECT e.status, json_extract(e.config, '$.quota'),
                    (SELECT COUNT(*) FROM labels m WHERE m.trainer_id = ?1 AND m.experiment_id = e.id),
                    json_extract(e.config, '$.total_labels'), e.labels_count
             FROM experiments e WHERE e.id = ?2",
        )?
        .query_row(params![label.trainer.0, task.experiment_id.0], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?))
        })?;
    Ok((
        match (quota, budget) {
            (Some(quota), _) if given >= quota => LabelInsert::QuotaMet(quota),
            (_, Some(budget)) if labels >= budget => LabelInsert::BudgetMet(budget),
            _ if status == "paused" => LabelInsert::Paused,
            _ if status == "failed" => LabelInsert::Closed("failed"),
            _ if status != "running" => LabelInsert::Closed("finished"),
            _ => LabelInsert::Full,
        },
        None,
    ))
}

/// Labels a trainer gave, per experiment (read by the writer, which then keeps them).
pub(super) fn label_counts_on(
    conn: &rusqlite::Connection,
    trainer: TrainerId,
) -> rusqlite::Result<Vec<(ExperimentId, i64)>> {
    let mut statement = conn.prepare_cached(
        "SELECT experiment_id, COUNT(*) FROM labels WHERE trainer_id = ? GROUP BY experiment_id",
    )?;
    let rows = statement.query_map([trainer.0], |r| Ok((ExperimentId(r.get(0)?), r.get(1)?)))?;
    rows.collect()
}
