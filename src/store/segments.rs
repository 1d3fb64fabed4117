//! Segments: the stored steps of a rollout window, its hidden true return and its clip.

use super::tasks::{insert_pair_task_in, NewPairTask};
use super::{now_ms, Store, StoreError};
use crate::domain::{ExperimentId, SegmentId, TaskId};

#[derive(Debug, Clone)]
pub struct NewSegment {
    pub policy_version: i64,
    pub env_seed: i64,
    pub start_step: i64,
    pub length: i64,
    /// JSON of the steps (observations, actions, true rewards, render states).
    pub data_json: String,
    pub true_return: f64,
    pub clip_key: String,
    pub clip_meta_json: String,
}

#[derive(Debug, Clone)]
pub struct SegmentRow {
    pub id: SegmentId,
    pub experiment_id: ExperimentId,
    pub env_id: String,
    pub policy_version: i64,
    /// The episode's reset seed and the segment's first step in it (0 / 0 for a client's).
    pub env_seed: i64,
    pub start_step: i64,
    pub length: i64,
    pub data_json: String,
    /// None for a client's segment uploaded without its per-step rewards.
    pub true_return: Option<f64>,
    pub clip_key: String,
    pub clip_meta_json: String,
}

type Row = (
    i64,
    i64,
    String,
    i64,
    i64,
    i64,
    i64,
    String,
    Option<f64>,
    String,
    String,
);

const SELECT: &str = "SELECT s.id, s.experiment_id, e.env_id, s.policy_version, s.env_seed, \
                      s.start_step, s.length, s.data, \
                      CASE WHEN s.true_return_known THEN s.true_return END, s.clip_key, s.clip_meta \
                      FROM segments s JOIN experiments e ON e.id = s.experiment_id";

/// [`Store::sample_segments`]' statement: the ids by a fixed hash from the index, then
/// those rows.
static SAMPLE_SQL: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| {
    format!(
        "{SELECT} WHERE s.id IN (SELECT id FROM segments WHERE experiment_id = ? \
         ORDER BY (id * 2654435761) % 4294967291 LIMIT ?) \
         ORDER BY (s.id * 2654435761) % 4294967291"
    )
});

fn from_row(r: Row) -> SegmentRow {
    SegmentRow {
        id: SegmentId(r.0),
        experiment_id: ExperimentId(r.1),
        env_id: r.2,
        policy_version: r.3,
        env_seed: r.4,
        start_step: r.5,
        length: r.6,
        data_json: r.7,
        true_return: r.8,
        clip_key: r.9,
        clip_meta_json: r.10,
    }
}

/// A segment uploaded by a client that runs its own environment.
#[derive(Debug, Clone)]
pub struct NewClientSegment {
    /// The client's own name for it, if it gave one (unique per experiment).
    pub client_ref: Option<String>,
    pub length: i64,
    /// JSON: the observations, actions and true rewards the client sent (possibly none).
    pub data_json: String,
    /// The sum of the true rewards the client sent, if it sent them.
    pub true_return: Option<f64>,
    pub clip_key: String,
    pub clip_meta_json: String,
}

/// Inserts a client's segment on `conn` (the pool, or an open transaction).
pub(super) async fn insert_client_segment_on<'e>(
    conn: impl sqlx::SqliteExecutor<'e>,
    experiment: ExperimentId,
    s: &NewClientSegment,
    now: i64,
) -> Result<SegmentId, StoreError> {
    let id: i64 = sqlx::query_scalar(
        "INSERT INTO segments (experiment_id, policy_version, env_seed, start_step, length,
         data, true_return, true_return_known, clip_key, clip_meta, created_at, source,
         client_ref)
         VALUES (?, 0, 0, 0, ?, ?, ?, ?, ?, ?, ?, 'client', ?) RETURNING id",
    )
    .bind(experiment.0)
    .bind(s.length)
    .bind(&s.data_json)
    .bind(s.true_return.unwrap_or(0.0))
    .bind(s.true_return.is_some())
    .bind(&s.clip_key)
    .bind(&s.clip_meta_json)
    .bind(now)
    .bind(&s.client_ref)
    .fetch_one(conn)
    .await?;
    Ok(SegmentId(id))
}

/// A condition on `segments` (experiment bound as `?1`): the segment is not played by a
/// watch clip.
const NOT_WATCHED: &str = "AND id NOT IN (SELECT j.value FROM watch_clips w, \
                           json_each(w.segment_ids) j WHERE w.experiment_id = ?1)";

/// Whom a client's uploaded segment is paired with as it is stored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UploadPartner {
    /// The segment the upload names (`pair_with`).
    Named(SegmentId),
    /// A uniformly random earlier one of the experiment, if there is one.
    Random,
    /// None: the client queues its pairs itself.
    Unpaired,
}

impl Store {
    /// Stores a client's segment and queues its pair with `partner`, in random order, in
    /// one transaction: an upload either stands with its pair or is not stored, so a
    /// retry with the same `client_ref` can always succeed. The segment and the task made.
    pub async fn insert_client_segment_paired(
        &self,
        experiment: ExperimentId,
        s: &NewClientSegment,
        partner: UploadPartner,
        priority: f64,
        redundancy: i64,
    ) -> Result<(SegmentId, Option<TaskId>), StoreError> {
        let _write = self.write_gate().await;
        let now = now_ms();
        let mut tx = self.pool().begin().await?;
        let segment = insert_client_segment_on(&mut *tx, experiment, s, now).await?;
        let other = match partner {
            UploadPartner::Named(other) => Some(other),
            UploadPartner::Unpaired => None,
            // Uniform by id rank: a random offset, so no ORDER BY random() over the table.
            // Segments that watch clips play (uploaded for /watch) are never paired.
            UploadPartner::Random => {
                let count: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
                    "SELECT COUNT(*) FROM segments WHERE experiment_id = ?1 AND id != ?2 {NOT_WATCHED}"
                )))
                .bind(experiment.0)
                .bind(segment.0)
                .fetch_one(&mut *tx)
                .await?;
                if count == 0 {
                    None
                } else {
                    let offset = rand::random::<u64>() % count as u64;
                    let id: Option<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
                        "SELECT id FROM segments WHERE experiment_id = ?1 AND id != ?2 {NOT_WATCHED}
                         ORDER BY id LIMIT 1 OFFSET ?3"
                    )))
                    .bind(experiment.0)
                    .bind(segment.0)
                    .bind(offset as i64)
                    .fetch_optional(&mut *tx)
                    .await?;
                    id.map(SegmentId)
                }
            }
        };
        let task = match other {
            Some(other) => {
                // Each pair in a random order, so position carries no information.
                let (left, right) = if rand::random::<bool>() {
                    (segment, other)
                } else {
                    (other, segment)
                };
                let task = NewPairTask {
                    experiment,
                    left,
                    right,
                    priority,
                    redundancy,
                };
                Some(insert_pair_task_in(&mut *tx, &task, now).await?)
            }
            None => None,
        };
        tx.commit().await?;
        Ok((segment, task))
    }

    /// The segment a client named `client_ref` in `experiment`, if any.
    pub async fn segment_by_client_ref(
        &self,
        experiment: ExperimentId,
        client_ref: &str,
    ) -> Result<Option<SegmentId>, StoreError> {
        let id: Option<i64> = sqlx::query_scalar(
            "SELECT id FROM segments WHERE experiment_id = ? AND client_ref = ? LIMIT 1",
        )
        .bind(experiment.0)
        .bind(client_ref)
        .fetch_optional(self.pool())
        .await?;
        Ok(id.map(SegmentId))
    }

    /// The pairs queued when `segment` was stored: those it is the newer segment of (a later
    /// upload paired with it is the newer one of its own pair).
    pub async fn tasks_made_with_segment(
        &self,
        experiment: ExperimentId,
        segment: SegmentId,
    ) -> Result<Vec<TaskId>, StoreError> {
        let ids: Vec<i64> = sqlx::query_scalar(
            "SELECT id FROM tasks WHERE experiment_id = ?1
             AND ((left_segment_id = ?2 AND right_segment_id < ?2)
               OR (right_segment_id = ?2 AND left_segment_id < ?2))
             ORDER BY id",
        )
        .bind(experiment.0)
        .bind(segment.0)
        .fetch_all(self.pool())
        .await?;
        Ok(ids.into_iter().map(TaskId).collect())
    }

    pub async fn insert_segment(
        &self,
        experiment: ExperimentId,
        s: &NewSegment,
    ) -> Result<SegmentId, StoreError> {
        // Group-committed with the labels: the worker stores segments as fast as it rolls
        // them out, and one transaction (and fsync) each held every label behind them.
        self.writer()
            .insert_segment(experiment, s.clone())
            .await
            .map(SegmentId)
    }

    pub async fn segment(&self, id: SegmentId) -> Result<Option<SegmentRow>, StoreError> {
        let sql = format!("{SELECT} WHERE s.id = ?");
        let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(id.0)
            .fetch_optional(self.pool())
            .await?;
        Ok(row.map(from_row))
    }

    /// Any segment drawn by a clip (the same clip may serve several identical segments).
    pub async fn segment_by_clip_key(&self, key: &str) -> Result<Option<SegmentRow>, StoreError> {
        let sql = format!("{SELECT} WHERE s.clip_key = ? LIMIT 1");
        let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(key)
            .fetch_optional(self.pool())
            .await?;
        Ok(row.map(from_row))
    }

    /// Every clip a client uploaded, as (experiment, clip key, file extension): the files
    /// that exist nowhere but in `clips/` (`external_env` names the environment of the
    /// experiments whose clips are uploaded).
    pub async fn uploaded_clips(
        &self,
        external_env: &str,
    ) -> Result<Vec<(ExperimentId, String, String)>, StoreError> {
        let rows: Vec<(i64, String, String)> = sqlx::query_as(
            "SELECT DISTINCT s.experiment_id, s.clip_key,
                    COALESCE(json_extract(s.clip_meta, '$.format'), 'png')
             FROM segments s JOIN experiments e ON e.id = s.experiment_id
             WHERE e.env_id = ? ORDER BY s.experiment_id",
        )
        .bind(external_env)
        .fetch_all(self.pool())
        .await?;
        Ok(rows
            .into_iter()
            .map(|(experiment, key, ext)| (ExperimentId(experiment), key, ext))
            .collect())
    }

    /// Whether the clip file `key` can be drawn again from the database: some segment has it
    /// and every segment that has it belongs to an experiment of a built-in environment
    /// (`external_env` names the one whose clips exist only as a client uploaded them).
    pub async fn clip_is_redrawable(
        &self,
        key: &str,
        external_env: &str,
    ) -> Result<bool, StoreError> {
        let (segments, external): (i64, Option<i64>) = sqlx::query_as(
            "SELECT COUNT(*), SUM(e.env_id = ?) FROM segments s
             JOIN experiments e ON e.id = s.experiment_id WHERE s.clip_key = ?",
        )
        .bind(external_env)
        .bind(key)
        .fetch_one(self.pool())
        .await?;
        Ok(segments > 0 && external == Some(0))
    }

    /// Up to `limit` segments of an experiment spread over its history (for evaluating the
    /// reward model). The order is a fixed hash of the id, not `random()`, so a benchmark
    /// run reports the same figure when it is repeated. The ids are chosen from the
    /// `segments_by_experiment` index alone and only the chosen rows are read: ordering the
    /// rows themselves read every segment's data at each refit (23 ms at 21,000 segments).
    pub async fn sample_segments(
        &self,
        experiment: ExperimentId,
        limit: i64,
    ) -> Result<Vec<SegmentRow>, StoreError> {
        let rows: Vec<Row> = sqlx::query_as(sqlx::AssertSqlSafe(SAMPLE_SQL.as_str()))
            .bind(experiment.0)
            .bind(limit)
            .fetch_all(self.pool())
            .await?;
        Ok(rows.into_iter().map(from_row).collect())
    }
}

impl Store {
    /// Ids of an experiment's segments, newest first, at most `limit`.
    pub async fn segment_ids(
        &self,
        experiment: ExperimentId,
        limit: i64,
    ) -> Result<Vec<SegmentId>, StoreError> {
        let ids: Vec<i64> = sqlx::query_scalar(
            "SELECT id FROM segments WHERE experiment_id = ? ORDER BY id DESC LIMIT ?",
        )
        .bind(experiment.0)
        .bind(limit)
        .fetch_all(self.pool())
        .await?;
        Ok(ids.into_iter().map(SegmentId).collect())
    }
}

impl Store {
    /// A segment's clip key and clip meta JSON, which never change once stored (cached).
    pub async fn segment_clip(
        &self,
        id: SegmentId,
    ) -> Result<Option<(String, String)>, StoreError> {
        if let Some(clip) = self.caches.clip(id.0) {
            return Ok(Some(clip));
        }
        let clip: Option<(String, String)> =
            sqlx::query_as("SELECT clip_key, clip_meta FROM segments WHERE id = ?")
                .bind(id.0)
                .fetch_optional(self.pool())
                .await?;
        if let Some(clip) = &clip {
            self.caches.put_clip(id.0, clip.clone());
        }
        Ok(clip)
    }
}

/// Inserts one segment inside the writer's open transaction; its id.
pub(super) fn insert_segment_on(
    conn: &rusqlite::Connection,
    experiment: ExperimentId,
    s: &NewSegment,
) -> rusqlite::Result<i64> {
    conn.prepare_cached(
        "INSERT INTO segments (experiment_id, policy_version, env_seed, start_step, length,
         data, true_return, clip_key, clip_meta, created_at)
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
    )?
    .query_row(
        rusqlite::params![
            experiment.0,
            s.policy_version,
            s.env_seed,
            s.start_step,
            s.length,
            s.data_json,
            s.true_return,
            s.clip_key,
            s.clip_meta_json,
            now_ms()
        ],
        |r| r.get(0),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::NewExperiment;

    /// The reward model's evaluation sample reads only the rows it chose, in the same fixed
    /// order every time, and picks them from the index without reading each segment.
    #[tokio::test]
    async fn a_sample_of_segments_reads_only_the_chosen_rows_in_a_fixed_order() {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("store");
        let experiment = store
            .create_experiment(&NewExperiment {
                name: "sampled".into(),
                env_id: "cartpole".into(),
                config_json: "{}".into(),
            })
            .await
            .expect("experiment");
        for i in 0..30 {
            store
                .insert_segment(
                    experiment,
                    &NewSegment {
                        policy_version: 1,
                        env_seed: i,
                        start_step: 0,
                        length: 20,
                        data_json: "{}".into(),
                        true_return: i as f64,
                        clip_key: format!("{i:032}"),
                        clip_meta_json: "{}".into(),
                    },
                )
                .await
                .expect("segment");
        }
        let hash = |id: i64| (id * 2654435761) % 4294967291;
        let mut all: Vec<i64> = (1..=30).collect();
        all.sort_by_key(|&id| hash(id));
        let sample = store.sample_segments(experiment, 10).await.expect("sample");
        let ids: Vec<i64> = sample.iter().map(|row| row.id.0).collect();
        assert_eq!(ids, all[..10]);
        assert!(sample.iter().all(|row| row.env_id == "cartpole"));

        let plan: Vec<(i64, i64, i64, String)> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "EXPLAIN QUERY PLAN {}",
            SAMPLE_SQL.as_str()
        )))
        .bind(experiment.0)
        .bind(10)
        .fetch_all(store.pool())
        .await
        .expect("plan");
        let plan: Vec<&str> = plan.iter().map(|row| row.3.as_str()).collect();
        assert!(
            plan.iter()
                .any(|step| step.contains("COVERING INDEX segments_by_experiment"))
                && plan.iter().any(|step| step.contains("INTEGER PRIMARY KEY")),
            "{plan:?}"
        );
    }
}
