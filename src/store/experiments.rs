//! Experiments: creation, lookup, status and the worker's progress counters.

use super::{cache, now_ms, Store, StoreError};
use crate::domain::ExperimentId;
use serde::Serialize;

/// Where an experiment's worker stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ExperimentStatus {
    Running,
    Paused,
    Finished,
    Failed,
}

impl ExperimentStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            ExperimentStatus::Running => "running",
            ExperimentStatus::Paused => "paused",
            ExperimentStatus::Finished => "finished",
            ExperimentStatus::Failed => "failed",
        }
    }

    fn from_db(s: &str) -> ExperimentStatus {
        match s {
            "paused" => ExperimentStatus::Paused,
            "finished" => ExperimentStatus::Finished,
            "failed" => ExperimentStatus::Failed,
            _ => ExperimentStatus::Running,
        }
    }
}

#[derive(Debug, Clone)]
pub struct NewExperiment {
    pub name: String,
    pub env_id: String,
    /// Serialized `ExperimentConfig`.
    pub config_json: String,
}

#[derive(Debug, Clone)]
pub struct ExperimentRow {
    pub id: ExperimentId,
    pub name: String,
    pub env_id: String,
    pub config_json: String,
    pub status: ExperimentStatus,
    pub error: Option<String>,
    pub env_steps: i64,
    pub policy_version: i64,
    pub reward_model_version: i64,
    pub created_at: i64,
}

type Row = (
    i64,
    String,
    String,
    String,
    String,
    Option<String>,
    i64,
    i64,
    i64,
    i64,
);

const COLUMNS: &str = "id, name, env_id, config, status, error, env_steps, policy_version, \
                       reward_model_version, created_at";

fn from_row(r: Row) -> ExperimentRow {
    ExperimentRow {
        id: ExperimentId(r.0),
        name: r.1,
        env_id: r.2,
        config_json: r.3,
        status: ExperimentStatus::from_db(&r.4),
        error: r.5,
        env_steps: r.6,
        policy_version: r.7,
        reward_model_version: r.8,
        created_at: r.9,
    }
}

impl Store {
    pub async fn create_experiment(&self, new: &NewExperiment) -> Result<ExperimentId, StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Experiments,
        };
        let now = now_ms();
        let mut tx = self.pool().begin().await?;
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO experiments (name, env_id, config, created_at, updated_at)
             VALUES (?, ?, ?, ?, ?) RETURNING id",
        )
        .bind(&new.name)
        .bind(&new.env_id)
        .bind(&new.config_json)
        .bind(now)
        .bind(now)
        .fetch_one(&mut *tx)
        .await?;
        insert_config_change(&mut *tx, ExperimentId(id), &new.config_json, now).await?;
        tx.commit().await?;
        Ok(ExperimentId(id))
    }

    /// The configurations `experiment` ran under, oldest first: its creation's, then one
    /// per settings change, each with the Clicker version that set it.
    pub async fn config_changes_of(
        &self,
        experiment: ExperimentId,
    ) -> Result<Vec<ConfigChangeRow>, StoreError> {
        let rows: Vec<(i64, String, String, i64)> = sqlx::query_as(
            "SELECT id, config, software_version, created_at FROM experiment_config_changes
             WHERE experiment_id = ? ORDER BY id",
        )
        .bind(experiment.0)
        .fetch_all(self.pool())
        .await?;
        Ok(rows
            .into_iter()
            .map(
                |(id, config_json, software_version, created_at)| ConfigChangeRow {
                    id,
                    config_json,
                    software_version,
                    created_at,
                },
            )
            .collect())
    }

    /// One experiment; answered from the cache until any experiment is written.
    pub async fn experiment(&self, id: ExperimentId) -> Result<Option<ExperimentRow>, StoreError> {
        if let Some(cached) = self.caches.experiment(id.0) {
            return Ok(cached);
        }
        let read_under = self.caches.experiments_generation();
        let sql = format!("SELECT {COLUMNS} FROM experiments WHERE id = ?");
        let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(id.0)
            .fetch_optional(self.pool())
            .await?;
        let row = row.map(from_row);
        self.caches.put_experiment(id.0, row.clone(), read_under);
        Ok(row)
    }

    pub async fn experiment_by_name(
        &self,
        name: &str,
    ) -> Result<Option<ExperimentRow>, StoreError> {
        let sql = format!("SELECT {COLUMNS} FROM experiments WHERE name = ?");
        let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(name)
            .fetch_optional(self.pool())
            .await?;
        Ok(row.map(from_row))
    }

    pub async fn list_experiments(&self) -> Result<Vec<ExperimentRow>, StoreError> {
        let sql = format!("SELECT {COLUMNS} FROM experiments ORDER BY id");
        let rows: Vec<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .fetch_all(self.pool())
            .await?;
        Ok(rows.into_iter().map(from_row).collect())
    }

    pub async fn set_experiment_status(
        &self,
        id: ExperimentId,
        status: ExperimentStatus,
        error: Option<&str>,
    ) -> Result<(), StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Experiments,
        };
        sqlx::query("UPDATE experiments SET status = ?, error = ?, updated_at = ? WHERE id = ?")
            .bind(status.as_str())
            .bind(error)
            .bind(now_ms())
            .bind(id.0)
            .execute(self.pool())
            .await?;
        Ok(())
    }

    /// Marks a running experiment finished (its worker's last step); false, changing
    /// nothing, if it is no longer running: a pause stored while that step ran stands.
    pub async fn finish_running_experiment(&self, id: ExperimentId) -> Result<bool, StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Experiments,
        };
        let done = sqlx::query(
            "UPDATE experiments SET status = 'finished', error = NULL, updated_at = ?
             WHERE id = ? AND status = 'running'",
        )
        .bind(now_ms())
        .bind(id.0)
        .execute(self.pool())
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Replaces an experiment's config if it is still `expected` (so two admins' changes
    /// cannot silently overwrite each other); false if it was not.
    pub async fn replace_experiment_config(
        &self,
        id: ExperimentId,
        expected: &str,
        config_json: &str,
    ) -> Result<bool, StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Experiments,
        };
        let now = now_ms();
        let mut tx = self.pool().begin().await?;
        let done = sqlx::query(
            "UPDATE experiments SET config = ?, updated_at = ? WHERE id = ? AND config = ?",
        )
        .bind(config_json)
        .bind(now)
        .bind(id.0)
        .bind(expected)
        .execute(&mut *tx)
        .await?;
        let replaced = done.rows_affected() == 1;
        // The history has a row per change: the same settings again add none.
        if replaced && config_json != expected {
            insert_config_change(&mut *tx, id, config_json, now).await?;
        }
        tx.commit().await?;
        Ok(replaced)
    }

    /// The worker's counters, written after each training iteration.
    pub async fn record_progress(
        &self,
        id: ExperimentId,
        env_steps: i64,
        policy_version: i64,
        reward_model_version: i64,
    ) -> Result<(), StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Experiments,
        };
        sqlx::query(
            "UPDATE experiments SET env_steps = ?, policy_version = ?, reward_model_version = ?,
             updated_at = ? WHERE id = ?",
        )
        .bind(env_steps)
        .bind(policy_version)
        .bind(reward_model_version)
        .bind(now_ms())
        .bind(id.0)
        .execute(self.pool())
        .await?;
        Ok(())
    }
}

/// One configuration an experiment ran under (`experiment_config_changes`).
#[derive(Debug, Clone)]
pub struct ConfigChangeRow {
    pub id: i64,
    pub config_json: String,
    /// The Clicker build that set it ([`crate::VERSION`]: version and git commit).
    pub software_version: String,
    pub created_at: i64,
}

/// Keeps `config_json` as the configuration `experiment` runs under from `now`.
async fn insert_config_change<'e>(
    conn: impl sqlx::SqliteExecutor<'e>,
    experiment: ExperimentId,
    config_json: &str,
    now: i64,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO experiment_config_changes (experiment_id, config, software_version,
             created_at) VALUES (?, ?, ?, ?)",
    )
    .bind(experiment.0)
    .bind(config_json)
    .bind(crate::VERSION)
    .bind(now)
    .execute(conn)
    .await?;
    Ok(())
}
