//! Trainers and admins: identities found by the hash of their secret token.

use super::{now_ms, Store, StoreError};
use crate::domain::TrainerId;
use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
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

#[derive(Debug, Clone)]
pub struct TrainerRow {
    pub id: TrainerId,
    pub display_name: String,
    pub role: Role,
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
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO trainers (display_name, role, token_hash, created_at)
             VALUES (?, ?, ?, ?) RETURNING id",
        )
        .bind(display_name)
        .bind(role.as_str())
        .bind(token_hash)
        .bind(now_ms())
        .fetch_one(self.pool())
        .await?;
        Ok(TrainerId(id))
    }

    /// Makes the admin identity answer to `token_hash` (the token may change between runs).
    pub async fn set_admin_token_hash(&self, token_hash: &str) -> Result<TrainerId, StoreError> {
        let existing: Option<i64> = sqlx::query_scalar(
            "SELECT id FROM trainers WHERE role = 'admin' AND display_name = ? ORDER BY id LIMIT 1",
        )
        .bind(ADMIN_NAME)
        .fetch_optional(self.pool())
        .await?;
        match existing {
            Some(id) => {
                sqlx::query("UPDATE trainers SET token_hash = ? WHERE id = ?")
                    .bind(token_hash)
                    .bind(id)
                    .execute(self.pool())
                    .await?;
                Ok(TrainerId(id))
            }
            None => {
                self.create_trainer(ADMIN_NAME, Role::Admin, token_hash)
                    .await
            }
        }
    }

    pub async fn trainer_by_token_hash(
        &self,
        token_hash: &str,
    ) -> Result<Option<TrainerRow>, StoreError> {
        let row: Option<(i64, String, String)> =
            sqlx::query_as("SELECT id, display_name, role FROM trainers WHERE token_hash = ?")
                .bind(token_hash)
                .fetch_optional(self.pool())
                .await?;
        Ok(row.map(|(id, display_name, role)| TrainerRow {
            id: TrainerId(id),
            display_name,
            role: if role == "admin" {
                Role::Admin
            } else {
                Role::Trainer
            },
        }))
    }
}
