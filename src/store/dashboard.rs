//! What the admin dashboard reads: label counts over time, live leases and the newest clips of a policy.

use super::{Store, StoreError};
use crate::domain::{ExperimentId, SegmentId};

/// One bucket of a labels-over-time histogram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LabelBucket {
    /// Start of the bucket, Unix ms.
    pub start_ms: i64,
    pub labels: i64,
}

/// An experiment's labels by answer.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
pub struct ChoiceCounts {
    pub left: i64,
    pub right: i64,
    pub equal: i64,
    pub cant_tell: i64,
}

/// A segment to show on the dashboard, with its (admin-only) true return.
#[derive(Debug, Clone)]
pub struct ClipSummary {
    pub segment_id: SegmentId,
    pub policy_version: i64,
    pub clip_key: String,
    /// The player's file: `png` (a filmstrip), or `webm` / `mp4` for a client's video.
    pub player_format: String,
    /// Uploaded by a client: its files exist only as sent (a GIF only if it sent one).
    pub uploaded: bool,
    /// None for a client's segment uploaded without its true rewards.
    pub true_return: Option<f64>,
}

impl Store {
    /// The experiment's labels by answer (gold pairs' included, as in its label count).
    pub async fn count_labels_by_choice(
        &self,
        experiment: ExperimentId,
    ) -> Result<ChoiceCounts, StoreError> {
        let rows: Vec<(String, i64)> = sqlx::query_as(
            "SELECT choice, COUNT(*) FROM labels WHERE experiment_id = ? GROUP BY choice",
        )
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await?;
        let mut counts = ChoiceCounts::default();
        for (choice, n) in rows {
            match choice.as_str() {
                "left" => counts.left = n,
                "right" => counts.right = n,
                "equal" => counts.equal = n,
                _ => counts.cant_tell += n,
            }
        }
        Ok(counts)
    }

    /// Labels of `experiment` created at or after `since_ms`.
    pub async fn count_labels_since(
        &self,
        experiment: ExperimentId,
        since_ms: i64,
    ) -> Result<i64, StoreError> {
        sqlx::query_scalar(
            "SELECT COUNT(*) FROM labels WHERE experiment_id = ? AND created_at >= ?",
        )
        .bind(experiment.0)
        .bind(since_ms)
        .fetch_one(self.pool())
        .await
    }

    /// Labels per `bucket_ms` window from `since_ms` on, only non-empty buckets, oldest first.
    pub async fn label_buckets(
        &self,
        experiment: ExperimentId,
        since_ms: i64,
        bucket_ms: i64,
    ) -> Result<Vec<LabelBucket>, StoreError> {
        let bucket_ms = bucket_ms.max(1);
        let rows: Vec<(i64, i64)> = sqlx::query_as(
            "SELECT (created_at - ?2) / ?3, COUNT(*) FROM labels
             WHERE experiment_id = ?1 AND created_at >= ?2 GROUP BY 1 ORDER BY 1",
        )
        .bind(experiment.0)
        .bind(since_ms)
        .bind(bucket_ms)
        .fetch_all(self.pool())
        .await?;
        Ok(rows
            .into_iter()
            .map(|(i, labels)| LabelBucket {
                start_ms: since_ms + i * bucket_ms,
                labels,
            })
            .collect())
    }

    /// When the first and the last label of `experiment` were given, if any.
    pub async fn label_time_span(
        &self,
        experiment: ExperimentId,
    ) -> Result<Option<(i64, i64)>, StoreError> {
        let row: (Option<i64>, Option<i64>) = sqlx::query_as(
            "SELECT MIN(created_at), MAX(created_at) FROM labels WHERE experiment_id = ?",
        )
        .bind(experiment.0)
        .fetch_one(self.pool())
        .await?;
        Ok(row.0.zip(row.1))
    }

    /// Leases of `experiment` that have not run out yet (tasks someone is looking at).
    pub async fn count_live_leases(
        &self,
        experiment: ExperimentId,
        now_ms: i64,
    ) -> Result<i64, StoreError> {
        sqlx::query_scalar(
            "SELECT COUNT(*) FROM leases l JOIN tasks t ON t.id = l.task_id
             WHERE t.experiment_id = ? AND l.expires_at > ?",
        )
        .bind(experiment.0)
        .bind(now_ms)
        .fetch_one(self.pool())
        .await
    }

    /// The newest `limit` segments of the experiment's highest policy versions, newest first.
    /// The current policy often has only one or two segments yet (a segment is stored
    /// when its pair is queued), so the versions just before it fill the rest.
    pub async fn newest_policy_clips(
        &self,
        experiment: ExperimentId,
        limit: i64,
    ) -> Result<Vec<ClipSummary>, StoreError> {
        let rows: Vec<(i64, i64, String, String, bool, Option<f64>)> = sqlx::query_as(
            "SELECT id, policy_version, clip_key, COALESCE(clip_meta ->> 'format', 'png'),
             source = 'client', CASE WHEN true_return_known THEN true_return END FROM segments
             WHERE experiment_id = ? ORDER BY policy_version DESC, id DESC LIMIT ?",
        )
        .bind(experiment.0)
        .bind(limit)
        .fetch_all(self.pool())
        .await?;
        Ok(rows
            .into_iter()
            .map(
                |(id, policy_version, clip_key, player_format, uploaded, true_return)| {
                    ClipSummary {
                        segment_id: SegmentId(id),
                        policy_version,
                        clip_key,
                        player_format,
                        uploaded,
                        true_return,
                    }
                },
            )
            .collect())
    }
}
