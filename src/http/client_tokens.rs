//! Client tokens over the API: the admin makes, lists and revokes tokens that reach one experiment's client routes only.

use super::openapi::ErrorBody;
use super::{Admin, ApiJson, AppError, AppState};
use crate::domain::ExperimentId;
use crate::store::ClientTokenRow;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_client_token, list_client_tokens))
        .routes(routes!(revoke_client_token))
}

#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateClientToken {
    /// What the token is for (e.g. "lab robot 2"), at most 200 characters.
    #[serde(default)]
    #[schema(max_length = 200)]
    note: String,
}

/// A client token without its secret.
#[derive(Debug, Serialize, ToSchema)]
pub struct ClientTokenJson {
    id: i64,
    experiment_id: i64,
    note: String,
    created_at_ms: i64,
    /// Null while it works.
    revoked_at_ms: Option<i64>,
}

impl From<ClientTokenRow> for ClientTokenJson {
    fn from(row: ClientTokenRow) -> ClientTokenJson {
        ClientTokenJson {
            id: row.id,
            experiment_id: row.experiment_id.0,
            note: row.note,
            created_at_ms: row.created_at,
            revoked_at_ms: row.revoked_at,
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct CreatedClientToken {
    client_token: ClientTokenJson,
    /// The bearer token, shown this once (only its hash is kept).
    token: String,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ClientTokenList {
    client_tokens: Vec<ClientTokenJson>,
}

fn experiment_id(raw: &str) -> Result<ExperimentId, AppError> {
    super::api::parse_id(raw, "experiment").map(ExperimentId)
}

/// Makes a token for a client program of this experiment: it may upload segments and
/// watch clips, queue, withdraw and mark pairs gold, and read labels and presses — of this
/// experiment only. Every other route refuses it with 403.
#[utoipa::path(post, path = "/api/v1/experiments/{id}/client-tokens", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    request_body = CreateClientToken,
    responses(
        (status = 201, description = "Made; the token is in this answer only", body = CreatedClientToken),
        (status = 403, description = "Not the admin token", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
        (status = 422, description = "A note over 200 characters", body = ErrorBody),
    ))]
async fn create_client_token(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
    ApiJson(body): ApiJson<CreateClientToken>,
) -> Result<Response, AppError> {
    let id = experiment_id(&raw_id)?;
    let (row, token) = state.create_client_token(id, &body.note).await?;
    let body = CreatedClientToken {
        client_token: row.into(),
        token,
    };
    Ok((StatusCode::CREATED, Json(body)).into_response())
}

/// The experiment's client tokens, oldest first, without their secrets.
#[utoipa::path(get, path = "/api/v1/experiments/{id}/client-tokens", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "The tokens", body = ClientTokenList),
        (status = 403, description = "Not the admin token", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
    ))]
async fn list_client_tokens(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<ClientTokenList>, AppError> {
    let id = experiment_id(&raw_id)?;
    state.experiment_or_404(id).await?;
    let rows = state.store.list_client_tokens(id).await?;
    Ok(Json(ClientTokenList {
        client_tokens: rows.into_iter().map(ClientTokenJson::from).collect(),
    }))
}

/// Revokes a client token: it is refused (401) from its next request on.
#[utoipa::path(post, path = "/api/v1/client-tokens/{id}/revoke", tag = "admin",
    params(("id" = i64, Path, description = "Client token id")),
    responses(
        (status = 200, description = "Revoked (again: unchanged)", body = ClientTokenJson),
        (status = 403, description = "Not the admin token", body = ErrorBody),
        (status = 404, description = "No such client token", body = ErrorBody),
    ))]
async fn revoke_client_token(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<ClientTokenJson>, AppError> {
    let id = super::api::parse_id(&raw_id, "client token")?;
    let row = state
        .store
        .revoke_client_token(id)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no client token with id {id}")))?;
    tracing::info!(client_token = id, "client token revoked");
    Ok(Json(row.into()))
}
