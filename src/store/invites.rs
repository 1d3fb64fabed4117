//! Invites: /join links to one experiment, single- or multi-use, expiring, kept by the hash of their code.

use super::trainers::insert_enrolment_on;
use super::{cache, now_ms, NewEnrolment, Store, StoreError};
use crate::domain::{ExperimentId, TrainerId};
use serde::Serialize;

#[derive(Debug, Clone)]
pub struct NewInvite {
    pub experiment: ExperimentId,
    pub code_hash: String,
    /// The first characters of the code, to tell invites apart without the secret.
    pub code_prefix: String,
    pub note: String,
    /// `None`: any number of uses.
    pub max_uses: Option<i64>,
    pub expires_at: Option<i64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct InviteRow {
    pub id: i64,
    pub experiment_id: ExperimentId,
    pub code_prefix: String,
    pub note: String,
    pub max_uses: Option<i64>,
    pub uses: i64,
    pub expires_at: Option<i64>,
    pub revoked: bool,
    pub created_at: i64,
}

/// Why an invite code does not let someone in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InviteRefusal {
    Unknown,
    Expired,
    UsedUp,
    Revoked,
}

type InviteTuple = (
    i64,
    i64,
    String,
    String,
    Option<i64>,
    i64,
    Option<i64>,
    i64,
    i64,
);

const COLUMNS: &str =
    "id, experiment_id, code_prefix, note, max_uses, uses, expires_at, revoked, created_at";

fn from_row(r: InviteTuple) -> InviteRow {
    InviteRow {
        id: r.0,
        experiment_id: ExperimentId(r.1),
        code_prefix: r.2,
        note: r.3,
        max_uses: r.4,
        uses: r.5,
        expires_at: r.6,
        revoked: r.7 != 0,
        created_at: r.8,
    }
}

impl Store {
    pub async fn create_invite(&self, new: &NewInvite) -> Result<i64, StoreError> {
        let _write = self.write_gate().await;
        // Its own transaction: see `Store::pool`.
        let mut tx = self.pool().begin().await?;
        let answer = sqlx::query_scalar(
            "INSERT INTO invites (experiment_id, code_hash, code_prefix, note, max_uses,
             expires_at, created_at) VALUES (?, ?, ?, ?, ?, ?, ?) RETURNING id",
        )
        .bind(new.experiment.0)
        .bind(&new.code_hash)
        .bind(&new.code_prefix)
        .bind(&new.note)
        .bind(new.max_uses)
        .bind(new.expires_at)
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(answer)
    }

    /// The invite behind a code, usable or not.
    pub async fn invite_by_code(&self, code_hash: &str) -> Result<Option<InviteRow>, StoreError> {
        let sql = format!("SELECT {COLUMNS} FROM invites WHERE code_hash = ?");
        let row: Option<InviteTuple> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(code_hash)
            .fetch_optional(self.pool())
            .await?;
        Ok(row.map(from_row))
    }

    /// The invite behind a code, if it still admits someone (it is not used up here).
    pub async fn usable_invite(
        &self,
        code_hash: &str,
    ) -> Result<Result<InviteRow, InviteRefusal>, StoreError> {
        let Some(invite) = self.invite_by_code(code_hash).await? else {
            return Ok(Err(InviteRefusal::Unknown));
        };
        Ok(if invite.revoked {
            Err(InviteRefusal::Revoked)
        } else if invite.expires_at.is_some_and(|t| t <= now_ms()) {
            Err(InviteRefusal::Expired)
        } else if invite.max_uses.is_some_and(|m| invite.uses >= m) {
            Err(InviteRefusal::UsedUp)
        } else {
            Ok(invite)
        })
    }

    /// Counts one use of an invite, atomically refusing it once used up: two people racing
    /// for the last use of a single-use link cannot both get in.
    /// Counts one use of invite `id` and enrols `trainer` in `experiment` through it, in one
    /// transaction: false (and nothing written) if the invite has no use left. Two people
    /// racing for the last use cannot both get in, and a request cut off half-way cannot
    /// spend a single-use invite without enrolling anyone.
    pub async fn join_with_invite(
        &self,
        id: i64,
        trainer: TrainerId,
        experiment: ExperimentId,
        enrolment: &NewEnrolment,
    ) -> Result<bool, StoreError> {
        let _write = self.write_gate().await;
        let _changes = cache::Changes {
            caches: &self.caches,
            table: cache::Table::Callers,
        };
        let now = now_ms();
        let mut tx = self.pool().begin().await?;
        let done = sqlx::query(
            "UPDATE invites SET uses = uses + 1 WHERE id = ? AND revoked = 0
             AND (max_uses IS NULL OR uses < max_uses)
             AND (expires_at IS NULL OR expires_at > ?)",
        )
        .bind(id)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() != 1 {
            return Ok(false);
        }
        insert_enrolment_on(&mut *tx, trainer, experiment, enrolment, now).await?;
        tx.commit().await?;
        Ok(true)
    }

    pub async fn list_invites(
        &self,
        experiment: ExperimentId,
    ) -> Result<Vec<InviteRow>, StoreError> {
        let sql = format!("SELECT {COLUMNS} FROM invites WHERE experiment_id = ? ORDER BY id");
        let rows: Vec<InviteTuple> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(experiment.0)
            .fetch_all(self.pool())
            .await?;
        Ok(rows.into_iter().map(from_row).collect())
    }

    pub async fn revoke_invite(&self, id: i64) -> Result<bool, StoreError> {
        let _write = self.write_gate().await;
        let done = sqlx::query("UPDATE invites SET revoked = 1 WHERE id = ?")
            .bind(id)
            .execute(self.pool())
            .await?;
        Ok(done.rows_affected() == 1)
    }
}
