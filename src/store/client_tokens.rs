//! Client tokens: bearer tokens scoped to one experiment, for a client program that brings its own environment.

use super::{now_ms, Store, StoreError};
use crate::domain::ExperimentId;

/// A client token as stored (its hash only; the token itself is shown once).
#[derive(Debug, Clone)]
pub struct ClientTokenRow {
    pub id: i64,
    pub experiment_id: ExperimentId,
    pub note: String,
    pub created_at: i64,
    /// When it was revoked; a revoked token is refused.
    pub revoked_at: Option<i64>,
}

type Row = (i64, i64, String, i64, Option<i64>);

const COLUMNS: &str = "id, experiment_id, note, created_at, revoked_at";

fn from_row(r: Row) -> ClientTokenRow {
    ClientTokenRow {
        id: r.0,
        experiment_id: ExperimentId(r.1),
        note: r.2,
        created_at: r.3,
        revoked_at: r.4,
    }
}

impl Store {
    pub async fn create_client_token(
        &self,
        experiment: ExperimentId,
        token_hash: &str,
        note: &str,
    ) -> Result<ClientTokenRow, StoreError> {
        let _write = self.write_gate().await;
        // Its own transaction: see `Store::pool`.
        let mut tx = self.pool().begin().await?;
        let sql = format!(
            "INSERT INTO client_tokens (experiment_id, token_hash, note, created_at)
             VALUES (?, ?, ?, ?) RETURNING {COLUMNS}"
        );
        let row: Row = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(experiment.0)
            .bind(token_hash)
            .bind(note)
            .bind(now_ms())
            .fetch_one(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(from_row(row))
    }

    /// The client token with this hash, revoked or not.
    pub async fn client_token_by_hash(
        &self,
        token_hash: &str,
    ) -> Result<Option<ClientTokenRow>, StoreError> {
        let sql = format!("SELECT {COLUMNS} FROM client_tokens WHERE token_hash = ?");
        let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(token_hash)
            .fetch_optional(self.pool())
            .await?;
        Ok(row.map(from_row))
    }

    pub async fn list_client_tokens(
        &self,
        experiment: ExperimentId,
    ) -> Result<Vec<ClientTokenRow>, StoreError> {
        let sql =
            format!("SELECT {COLUMNS} FROM client_tokens WHERE experiment_id = ? ORDER BY id");
        let rows: Vec<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(experiment.0)
            .fetch_all(self.pool())
            .await?;
        Ok(rows.into_iter().map(from_row).collect())
    }

    /// Revokes a client token (once: a second revoke keeps the first time). The row, or
    /// None if there is no such token.
    pub async fn revoke_client_token(&self, id: i64) -> Result<Option<ClientTokenRow>, StoreError> {
        let _write = self.write_gate().await;
        // Its own transaction: see `Store::pool`.
        let mut tx = self.pool().begin().await?;
        let sql = format!(
            "UPDATE client_tokens SET revoked_at = COALESCE(revoked_at, ?) WHERE id = ?
             RETURNING {COLUMNS}"
        );
        let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(now_ms())
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(row.map(from_row))
    }
}
