//! Operational figures: per-experiment counts for `/metrics`, gathered in one query.

use super::{now_ms, Store, StoreError};
use crate::domain::ExperimentId;

/// What `/metrics` reports of one experiment.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentGauges {
    pub id: ExperimentId,
    pub name: String,
    pub labels: i64,
    /// Good / bad presses on `/watch`.
    pub presses: i64,
    pub tasks_open: i64,
    /// Leases not yet expired.
    pub leases_active: i64,
    pub env_steps: i64,
    pub policy_version: i64,
    pub reward_model_version: i64,
    /// running, paused, finished or failed.
    pub status: String,
}

type Row = (i64, String, i64, i64, i64, i64, i64, i64, i64, String);

impl Store {
    /// Every experiment's gauges, by id.
    pub async fn experiment_gauges(&self) -> Result<Vec<ExperimentGauges>, StoreError> {
        let rows: Vec<Row> = sqlx::query_as(
            "SELECT e.id, e.name,
                 e.labels_count,
                 (SELECT COUNT(*) FROM presses p WHERE p.experiment_id = e.id),
                 CASE WHEN e.status = 'finished' THEN 0 ELSE
                     (SELECT COUNT(*) FROM tasks t WHERE t.experiment_id = e.id
                      AND t.labels_count < t.redundancy AND t.gold_choice IS NULL) END,
                 (SELECT COUNT(*) FROM leases s JOIN tasks t ON t.id = s.task_id
                      WHERE t.experiment_id = e.id AND s.expires_at > ?),
                 e.env_steps, e.policy_version, e.reward_model_version, e.status
             FROM experiments e ORDER BY e.id",
        )
        .bind(now_ms())
        .fetch_all(self.pool())
        .await?;
        Ok(rows
            .into_iter()
            .map(|r| ExperimentGauges {
                id: ExperimentId(r.0),
                name: r.1,
                labels: r.2,
                presses: r.3,
                tasks_open: r.4,
                leases_active: r.5,
                env_steps: r.6,
                policy_version: r.7,
                reward_model_version: r.8,
                status: r.9,
            })
            .collect())
    }
}
