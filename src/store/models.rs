//! Models and metrics: versioned weights (reward models, worker checkpoints) and the time series behind plots.

use super::{now_ms, Store, StoreError};
use crate::domain::ExperimentId;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelKind {
    /// A reward-model ensemble (safetensors).
    Reward,
    /// The worker's whole resumable state (policy, reward model, counters).
    Checkpoint,
    /// Ĥ, the model of trainers' evaluative feedback (safetensors).
    Feedback,
}

impl ModelKind {
    fn as_str(self) -> &'static str {
        match self {
            ModelKind::Reward => "reward",
            ModelKind::Checkpoint => "checkpoint",
            ModelKind::Feedback => "h",
        }
    }
}

#[derive(Debug, Clone)]
pub struct ModelRow {
    pub version: i64,
    pub weights: Vec<u8>,
    pub metrics_json: String,
    pub created_at: i64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MetricPoint {
    pub env_steps: i64,
    pub value: f64,
}

/// A point of a series with the time it was recorded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MetricSample {
    pub env_steps: i64,
    pub value: f64,
    /// Unix milliseconds.
    pub created_at: i64,
}

impl Store {
    /// Stores a model version and keeps only the newest `keep` weights of that kind.
    pub async fn save_model(
        &self,
        experiment: ExperimentId,
        kind: ModelKind,
        version: i64,
        weights: &[u8],
        metrics_json: &str,
        keep: i64,
    ) -> Result<(), StoreError> {
        let _write = self.write_gate().await;
        let mut tx = self.pool().begin().await?;
        sqlx::query(
            "INSERT INTO models (experiment_id, kind, version, weights, metrics, created_at)
             VALUES (?, ?, ?, ?, ?, ?)
             ON CONFLICT (experiment_id, kind, version)
             DO UPDATE SET weights = excluded.weights, metrics = excluded.metrics",
        )
        .bind(experiment.0)
        .bind(kind.as_str())
        .bind(version)
        .bind(weights)
        .bind(metrics_json)
        .bind(now_ms())
        .execute(&mut *tx)
        .await?;
        sqlx::query(
            "DELETE FROM models WHERE experiment_id = ? AND kind = ? AND id NOT IN
             (SELECT id FROM models WHERE experiment_id = ? AND kind = ? ORDER BY version DESC LIMIT ?)",
        )
        .bind(experiment.0)
        .bind(kind.as_str())
        .bind(experiment.0)
        .bind(kind.as_str())
        .bind(keep)
        .execute(&mut *tx)
        .await?;
        tx.commit().await
    }

    pub async fn latest_model(
        &self,
        experiment: ExperimentId,
        kind: ModelKind,
    ) -> Result<Option<ModelRow>, StoreError> {
        let row: Option<(i64, Vec<u8>, String, i64)> = sqlx::query_as(
            "SELECT version, weights, metrics, created_at FROM models
             WHERE experiment_id = ? AND kind = ? ORDER BY version DESC LIMIT 1",
        )
        .bind(experiment.0)
        .bind(kind.as_str())
        .fetch_optional(self.pool())
        .await?;
        Ok(
            row.map(|(version, weights, metrics_json, created_at)| ModelRow {
                version,
                weights,
                metrics_json,
                created_at,
            }),
        )
    }

    pub async fn record_metric(
        &self,
        experiment: ExperimentId,
        env_steps: i64,
        name: &str,
        value: f64,
    ) -> Result<(), StoreError> {
        let _write = self.write_gate().await;
        // SQLite stores NaN as NULL, which the NOT NULL column refuses: an undefined figure
        // (e.g. accuracy on an empty split) is simply not a point of the series.
        if !value.is_finite() {
            return Ok(());
        }
        insert_metric(self.pool(), experiment, env_steps, name, value).await
    }

    /// Records a point of `name` at `env_steps` in place of the series' newest point if that
    /// one is at the same step: the final evaluation, which replaces the periodic one the
    /// last training iteration made, so a curve has one point per step.
    pub async fn replace_metric(
        &self,
        experiment: ExperimentId,
        env_steps: i64,
        name: &str,
        value: f64,
    ) -> Result<(), StoreError> {
        let _write = self.write_gate().await;
        if !value.is_finite() {
            return Ok(());
        }
        let mut tx = self.pool().begin().await?;
        sqlx::query(
            "DELETE FROM metrics WHERE id = (
                 SELECT id FROM metrics WHERE experiment_id = ?1 AND name = ?2
                 ORDER BY id DESC LIMIT 1
             ) AND env_steps = ?3",
        )
        .bind(experiment.0)
        .bind(name)
        .bind(env_steps)
        .execute(&mut *tx)
        .await?;
        insert_metric(&mut *tx, experiment, env_steps, name, value).await?;
        tx.commit().await
    }

    /// Deletes the points of `names` recorded past `env_steps`: the training iterations a
    /// worker resumed from an older checkpoint does again (after a kill or a restore), whose
    /// first points described a policy that is gone. The points deleted.
    pub async fn drop_metrics_after(
        &self,
        experiment: ExperimentId,
        env_steps: i64,
        names: &[&str],
    ) -> Result<u64, StoreError> {
        let _write = self.write_gate().await;
        let mut dropped = 0;
        for name in names {
            dropped += sqlx::query(
                "DELETE FROM metrics WHERE experiment_id = ? AND name = ? AND env_steps > ?",
            )
            .bind(experiment.0)
            .bind(name)
            .bind(env_steps)
            .execute(self.pool())
            .await?
            .rows_affected();
        }
        Ok(dropped)
    }

    pub async fn latest_metric(
        &self,
        experiment: ExperimentId,
        name: &str,
    ) -> Result<Option<MetricPoint>, StoreError> {
        let row: Option<(i64, f64)> = sqlx::query_as(
            "SELECT env_steps, value FROM metrics WHERE experiment_id = ? AND name = ?
             ORDER BY id DESC LIMIT 1",
        )
        .bind(experiment.0)
        .bind(name)
        .fetch_optional(self.pool())
        .await?;
        Ok(row.map(|(env_steps, value)| MetricPoint { env_steps, value }))
    }

    /// The newest `limit` points of a series, oldest first.
    pub async fn metric_series(
        &self,
        experiment: ExperimentId,
        name: &str,
        limit: i64,
    ) -> Result<Vec<MetricPoint>, StoreError> {
        let mut rows: Vec<(i64, f64)> = sqlx::query_as(
            "SELECT env_steps, value FROM metrics WHERE experiment_id = ? AND name = ?
             ORDER BY id DESC LIMIT ?",
        )
        .bind(experiment.0)
        .bind(name)
        .bind(limit)
        .fetch_all(self.pool())
        .await?;
        rows.reverse();
        Ok(rows
            .into_iter()
            .map(|(env_steps, value)| MetricPoint { env_steps, value })
            .collect())
    }

    /// The newest `limit` points of a series with their times, oldest first.
    pub async fn metric_samples(
        &self,
        experiment: ExperimentId,
        name: &str,
        limit: i64,
    ) -> Result<Vec<MetricSample>, StoreError> {
        let mut rows: Vec<(i64, f64, i64)> = sqlx::query_as(
            "SELECT env_steps, value, created_at FROM metrics WHERE experiment_id = ? AND name = ?
             ORDER BY id DESC LIMIT ?",
        )
        .bind(experiment.0)
        .bind(name)
        .bind(limit)
        .fetch_all(self.pool())
        .await?;
        rows.reverse();
        Ok(rows
            .into_iter()
            .map(|(env_steps, value, created_at)| MetricSample {
                env_steps,
                value,
                created_at,
            })
            .collect())
    }

    /// Names of an experiment's series, sorted.
    pub async fn metric_names(&self, experiment: ExperimentId) -> Result<Vec<String>, StoreError> {
        sqlx::query_scalar(
            "SELECT DISTINCT name FROM metrics WHERE experiment_id = ? ORDER BY name",
        )
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await
    }
}

/// One point of a series, on the pool or in a transaction.
async fn insert_metric<'e>(
    db: impl sqlx::Executor<'e, Database = sqlx::Sqlite>,
    experiment: ExperimentId,
    env_steps: i64,
    name: &str,
    value: f64,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO metrics (experiment_id, env_steps, name, value, created_at)
         VALUES (?, ?, ?, ?, ?)",
    )
    .bind(experiment.0)
    .bind(env_steps)
    .bind(name)
    .bind(value)
    .bind(now_ms())
    .execute(db)
    .await?;
    Ok(())
}
