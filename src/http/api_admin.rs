//! REST API v1 for admins: create, pause and resume experiments, page their labels and metrics, invite and steer trainers.

use super::api::{experiment_json, parse_id, ExperimentJson};
use super::openapi::ErrorBody;
use super::{
    Admin, ApiJson, AppError, AppState, CreateExperiment, CreateInvite, ExperimentClient,
    SettingsChange,
};
use crate::domain::{Choice, ExperimentId, TaskId, TrainerId};
use crate::store::{ChangedBy, InviteRow, LabelDetail, Role, StatusChange, TrainerStatus};
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_experiment))
        .routes(routes!(change_settings))
        .routes(routes!(pause_experiment))
        .routes(routes!(resume_experiment))
        .routes(routes!(list_labels))
        .routes(routes!(metric_series))
        .routes(routes!(create_invite, list_invites))
        .routes(routes!(revoke_invite))
        .routes(routes!(list_trainers))
        .routes(routes!(experiment_trainers))
        .routes(routes!(experiment_clips))
        .routes(routes!(pause_trainer))
        .routes(routes!(resume_trainer))
        .routes(routes!(trainer_status_changes))
        .routes(routes!(experiment_config_changes))
}

/// The body of `POST /api/v1/experiments`, for the document only: the handler reads
/// [`CreateExperiment`] itself, so keep the two alike.
#[derive(ToSchema)]
#[allow(dead_code)]
struct CreateExperimentBody {
    /// 1-80 letters (with their combining marks), digits, spaces, '-', '_' or '.', not
    /// digits alone; stored in Unicode's composed form (NFC); unique, also against names
    /// differing only by case or spacing.
    #[schema(example = "cartpole-crowd", min_length = 1, max_length = 80)]
    name: String,
    /// A built-in environment id (e.g. "cartpole"), or "external" for one run by the client.
    #[schema(example = "cartpole")]
    env: String,
    /// Every field optional (left out: its default); null: all defaults.
    #[schema(value_type = Option<crate::config::ExperimentConfig>)]
    config: Option<Value>,
}

/// Creates an experiment and starts its worker.
#[utoipa::path(post, path = "/api/v1/experiments", tag = "admin",
    request_body = CreateExperimentBody,
    responses(
        (status = 201, description = "Created (admin view); `Location` is its URL", body = ExperimentJson,
            headers(("Location" = String, description = "/api/v1/experiments/{id}"))),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 409, description = "The name is taken", body = ErrorBody),
        (status = 415, description = "Not application/json", body = ErrorBody),
        (status = 422, description = "A bad name, environment or config field", body = ErrorBody),
    ))]
async fn create_experiment(
    State(state): State<AppState>,
    _admin: Admin,
    ApiJson(body): ApiJson<CreateExperiment>,
) -> Result<Response, AppError> {
    let row = state.create_experiment(&body).await?;
    let json = experiment_json(&state, &row, true).await?;
    let location = format!("/api/v1/experiments/{}", row.id);
    Ok((
        StatusCode::CREATED,
        [(axum::http::header::LOCATION, location)],
        Json(json),
    )
        .into_response())
}

/// The body of `PATCH /api/v1/experiments/{id}`, for the document only: the handler reads
/// [`SettingsChange`] itself, so keep the two alike.
#[derive(ToSchema)]
#[allow(dead_code)]
struct SettingsChangeBody {
    /// Labels (presses, for an evaluative experiment) wanted in all; no fewer than are in.
    /// Restarts the worker from its checkpoint; a finished experiment runs again.
    total_labels: Option<i64>,
    /// PPO's budget of environment steps; no fewer than it has taken. Restarts the worker
    /// as `total_labels` does. Cannot be cleared (not null).
    #[schema(nullable = false)]
    total_timesteps: Option<i64>,
    /// Markdown shown before the first task ("" for none).
    instructions: Option<String>,
    /// Labels a trainer gives before `/done` shows the code; `null`: no quota.
    #[schema(nullable)]
    quota: Option<i64>,
    /// Seconds watched on `/watch` before `/done` shows the code; `null`: none.
    #[schema(nullable)]
    watch_quota_seconds: Option<f64>,
    /// The code `/done` shows at the quota; `null`: none.
    #[schema(nullable)]
    completion_code: Option<String>,
    /// Pause a trainer whose gold accuracy falls below this; `null`: never.
    #[schema(nullable)]
    pause_below_gold_accuracy: Option<f64>,
    /// Gold answers before that rule applies. Cannot be cleared (not null).
    #[schema(nullable = false)]
    min_gold_labels: Option<i64>,
}

/// Changes an experiment's settings while it runs. What trainers meet — instructions,
/// quotas, completion code, the gold pause rule — applies from their next request; the
/// budgets (`total_labels`, `total_timesteps`) restart the worker from its checkpoint, and
/// a finished experiment runs again to the new ones. A field left out stays as it is,
/// `null` clears it; any other field is refused.
#[utoipa::path(patch, path = "/api/v1/experiments/{id}", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    request_body = SettingsChangeBody,
    responses(
        (status = 200, description = "Changed (admin view); the next request sees it", body = ExperimentJson),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
        (status = 409, description = "Another change landed meanwhile: read and retry", body = ErrorBody),
        (status = 415, description = "Not application/json", body = ErrorBody),
        (status = 422, description = "A field that cannot be changed, a value out of range, a budget below what is done, or a setting the experiment's feedback cannot use", body = ErrorBody),
    ))]
async fn change_settings(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
    ApiJson(body): ApiJson<SettingsChange>,
) -> Result<Json<ExperimentJson>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    let row = state.change_settings(id, &body).await?;
    Ok(Json(experiment_json(&state, &row, true).await?))
}

/// Pauses a running experiment: no more tasks are handed out, its worker checkpoints and stops.
#[utoipa::path(post, path = "/api/v1/experiments/{id}/pause", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "Paused (or already paused)", body = ExperimentJson),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
        (status = 409, description = "Finished or failed: nothing to pause", body = ErrorBody),
    ))]
async fn pause_experiment(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<ExperimentJson>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    let row = state.pause_experiment(id).await?;
    Ok(Json(experiment_json(&state, &row, true).await?))
}

/// Resumes a paused (or failed) experiment from its last checkpoint.
#[utoipa::path(post, path = "/api/v1/experiments/{id}/resume", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "Running", body = ExperimentJson),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
        (status = 409, description = "Finished: create a new experiment instead", body = ErrorBody),
    ))]
async fn resume_experiment(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<ExperimentJson>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    let row = state.resume_experiment(id).await?;
    Ok(Json(experiment_json(&state, &row, true).await?))
}

/// Reads a query string into `T`, or a 400 naming what was wrong.
fn query<T>(query: Result<Query<T>, QueryRejection>) -> Result<T, AppError> {
    query
        .map(|Query(q)| q)
        .map_err(|e| AppError::BadRequest(e.body_text()))
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct LabelsQuery {
    /// Only labels with an id greater than this (the `next_cursor` of the previous page); 0 or left out: from the start.
    #[param(minimum = 0)]
    after: Option<i64>,
    /// Labels per page, 1-1000 [default: 500].
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<i64>,
}

/// Most labels one page carries.
pub const MAX_LABELS_PAGE: i64 = 1000;
const DEFAULT_LABELS_PAGE: i64 = 500;

/// One label with its pair and the pair's hidden true returns.
#[derive(Debug, Serialize, ToSchema)]
pub struct LabelJson {
    pub id: i64,
    #[schema(value_type = i64)]
    pub task_id: TaskId,
    #[schema(value_type = i64)]
    pub trainer_id: TrainerId,
    pub choice: Choice,
    pub left_segment_id: i64,
    pub right_segment_id: i64,
    pub response_ms: Option<i64>,
    pub created_at_ms: i64,
    /// Hidden true return of the left segment (admins only, as is this route).
    /// Null where a client's segment came without its true rewards.
    pub left_true_return: Option<f64>,
    pub right_true_return: Option<f64>,
    /// The `client_ref`s a client uploaded the two segments with; null where it gave none
    /// (and for built-in environments).
    pub left_client_ref: Option<String>,
    pub right_client_ref: Option<String>,
    /// The pair's gold answer when the label was given (an attention check); null: an
    /// ordinary pair.
    pub gold_choice: Option<Choice>,
    /// Versions of the policies that acted in the two segments.
    pub left_policy_version: i64,
    pub right_policy_version: i64,
    /// When the pair was withdrawn as stale; null if it is open.
    pub pair_withdrawn_at_ms: Option<i64>,
    /// How the trainer played the pair before answering, as their page reported it: time
    /// paused or stepped frame by frame, and the slowest speed; null where not reported.
    pub paused_ms: Option<i64>,
    pub slowest_speed: Option<f64>,
    /// Time from the server handing the pair to the trainer (or their previous answer or
    /// skip, if later: the label page fetches the next pair while one is shown) to their
    /// label arriving, by the server's clock (a reload does not restart it), where
    /// `response_ms` is their page's own figure; null for a label given without a lease.
    pub held_ms: Option<i64>,
}

impl From<&LabelDetail> for LabelJson {
    fn from(d: &LabelDetail) -> LabelJson {
        let l = &d.label;
        LabelJson {
            id: l.id,
            task_id: l.task_id,
            trainer_id: l.trainer_id,
            choice: l.choice,
            left_segment_id: l.left_segment_id,
            right_segment_id: l.right_segment_id,
            response_ms: l.response_ms,
            created_at_ms: l.created_at,
            left_true_return: d.left_true_return,
            right_true_return: d.right_true_return,
            left_client_ref: d.left_client_ref.clone(),
            right_client_ref: d.right_client_ref.clone(),
            gold_choice: d.gold_choice,
            left_policy_version: d.left_policy_version,
            right_policy_version: d.right_policy_version,
            pair_withdrawn_at_ms: d.pair_withdrawn_at,
            paused_ms: d.playback.paused_ms,
            slowest_speed: d.playback.slowest_speed,
            held_ms: d.held_ms,
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
struct LabelPage {
    labels: Vec<LabelJson>,
    /// Pass as `after` for the next page; null when this page reached the newest label
    /// (to follow new labels, poll again with the id of the last label you have).
    next_cursor: Option<i64>,
}

/// An experiment's labels, oldest first, paged by label id. Ids only grow (SQLite has one
/// writer, so a label is committed before any label with a higher id), so paging by
/// `after` never skips or repeats a label while others are being written.
#[utoipa::path(get, path = "/api/v1/experiments/{id}/labels", tag = "client",
    params(("id" = i64, Path, description = "Experiment id"), LabelsQuery),
    responses(
        (status = 200, description = "One page of labels", body = LabelPage),
        (status = 400, description = "A malformed query or a limit out of range", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Neither the admin token nor a client token of this experiment", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
    ))]
async fn list_labels(
    State(state): State<AppState>,
    client: ExperimentClient,
    Path(raw_id): Path<String>,
    q: Result<Query<LabelsQuery>, QueryRejection>,
) -> Result<Json<LabelPage>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    client.may_act_on(id)?;
    let q = query(q)?;
    let limit = q.limit.unwrap_or(DEFAULT_LABELS_PAGE);
    if !(1..=MAX_LABELS_PAGE).contains(&limit) {
        return Err(AppError::BadRequest(format!(
            "limit must be 1-{MAX_LABELS_PAGE}; got {limit}"
        )));
    }
    let after = q.after.unwrap_or(0);
    if after < 0 {
        return Err(AppError::BadRequest(format!(
            "after must be a label id (0 or more); got {after}"
        )));
    }
    state.experiment_or_404(id).await?;
    // One more than the page, to know whether another follows: a full last page then
    // ends the walk without an extra, empty one.
    let mut rows = state
        .store
        .labels_with_truth_after(id, after, limit + 1)
        .await?;
    let more = rows.len() as i64 > limit;
    rows.truncate(limit as usize);
    let next_cursor = rows.last().filter(|_| more).map(|last| last.label.id);
    Ok(Json(LabelPage {
        labels: rows.iter().map(LabelJson::from).collect(),
        next_cursor,
    }))
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct MetricQuery {
    /// The series, e.g. mean_true_return, reward_val_accuracy; left out, the answer (400) lists the experiment's series.
    name: Option<String>,
    /// The newest this many points, 1-10000 [default: 1000].
    #[param(minimum = 1, maximum = 10000)]
    limit: Option<i64>,
}

#[derive(Debug, Serialize, ToSchema)]
struct MetricPointJson {
    env_steps: i64,
    value: f64,
    /// When the point was recorded, Unix milliseconds.
    t: i64,
}

#[derive(Debug, Serialize, ToSchema)]
struct MetricSeriesJson {
    #[schema(value_type = i64)]
    experiment_id: ExperimentId,
    name: String,
    /// Oldest first; empty while the series has no points.
    points: Vec<MetricPointJson>,
}

const MAX_METRIC_POINTS: i64 = 10_000;

/// One time series of an experiment (training curves, reward-model accuracy, …).
#[utoipa::path(get, path = "/api/v1/experiments/{id}/metrics", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id"), MetricQuery),
    responses(
        (status = 200, description = "The series' points", body = MetricSeriesJson),
        (status = 400, description = "No name (the message lists the experiment's series), a malformed name, or a limit out of range", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
    ))]
async fn metric_series(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
    q: Result<Query<MetricQuery>, QueryRejection>,
) -> Result<Json<MetricSeriesJson>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    let q = query(q)?;
    state.experiment_or_404(id).await?;
    let limit = q.limit.unwrap_or(1000);
    if !(1..=MAX_METRIC_POINTS).contains(&limit) {
        return Err(AppError::BadRequest(format!(
            "limit must be 1-{MAX_METRIC_POINTS}; got {limit}"
        )));
    }
    let Some(name) = q.name.filter(|n| !n.is_empty()) else {
        let known = state.store.metric_names(id).await?;
        return Err(AppError::BadRequest(format!(
            "name is required: one of [{}]",
            known.join(", ")
        )));
    };
    let valid_name = name.len() <= 64
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'.' | b'-'));
    if !valid_name {
        return Err(AppError::BadRequest(format!(
            "name must be up to 64 letters, digits, '_', '.' or '-'; got {name:?}"
        )));
    }
    // A series with no points yet (e.g. accuracy before the first fit) is empty, not an
    // error, so a client can poll from the start; leaving out `name` lists the known ones.
    let points = state.store.metric_samples(id, &name, limit).await?;
    Ok(Json(MetricSeriesJson {
        experiment_id: id,
        name,
        points: points
            .into_iter()
            .map(|p| MetricPointJson {
                env_steps: p.env_steps,
                value: p.value,
                t: p.created_at,
            })
            .collect(),
    }))
}

/// An invite link as the API shows it (the code itself only once, on creation).
#[derive(Debug, Serialize, ToSchema)]
struct InviteJson {
    id: i64,
    #[schema(value_type = i64)]
    experiment_id: ExperimentId,
    /// The code's first characters, to tell invites apart.
    code_prefix: String,
    note: String,
    /// null: any number of uses.
    max_uses: Option<i64>,
    uses: i64,
    expires_at_ms: Option<i64>,
    revoked: bool,
    created_at_ms: i64,
}

impl From<InviteRow> for InviteJson {
    fn from(i: InviteRow) -> InviteJson {
        InviteJson {
            id: i.id,
            experiment_id: i.experiment_id,
            code_prefix: i.code_prefix,
            note: i.note,
            max_uses: i.max_uses,
            uses: i.uses,
            expires_at_ms: i.expires_at,
            revoked: i.revoked,
            created_at_ms: i.created_at,
        }
    }
}

/// The body of `POST …/invites`, for the document only: the handler reads [`CreateInvite`].
#[derive(ToSchema)]
#[allow(dead_code)]
struct CreateInviteBody {
    /// null or left out: a multi-use link (e.g. a Prolific study URL); 1: single-use.
    #[schema(minimum = 1, maximum = 1_000_000)]
    max_uses: Option<i64>,
    /// Lifetime in hours, at most 8784; left out: until revoked.
    #[schema(exclusive_minimum = 0, maximum = 8784)]
    expires_in_hours: Option<f64>,
    /// At most 200 characters, shown to admins.
    #[schema(max_length = 200)]
    note: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
struct CreatedInviteJson {
    invite: InviteJson,
    /// The secret code, shown this once (stored hashed).
    code: String,
    /// The absolute join URL to hand out; Prolific and MTurk append their ids to it.
    url: String,
}

/// Makes an invite link to an experiment.
#[utoipa::path(post, path = "/api/v1/experiments/{id}/invites", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    request_body = CreateInviteBody,
    responses(
        (status = 201, description = "Created", body = CreatedInviteJson),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
        (status = 415, description = "Not application/json", body = ErrorBody),
        (status = 422, description = "max_uses, expires_in_hours or note out of range", body = ErrorBody),
    ))]
async fn create_invite(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
    headers: HeaderMap,
    ApiJson(body): ApiJson<CreateInvite>,
) -> Result<Response, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    // Public URL, else the proxy's or the request's host (checked before the invite is made).
    let origin = super::public::public_origin(&state.config, &headers).ok_or_else(|| {
        AppError::BadRequest(
            "a Host header (or the public_url setting) is needed to make the join URL".into(),
        )
    })?;
    let created = state.create_invite(id, &body).await?;
    let url = format!("{origin}{}", created.join_path());
    Ok((
        StatusCode::CREATED,
        Json(CreatedInviteJson {
            invite: created.invite.into(),
            code: created.code,
            url,
        }),
    )
        .into_response())
}

#[derive(Debug, Serialize, ToSchema)]
struct InviteList {
    invites: Vec<InviteJson>,
}

/// An experiment's invite links, oldest first.
#[utoipa::path(get, path = "/api/v1/experiments/{id}/invites", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "The invites", body = InviteList),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
    ))]
async fn list_invites(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<InviteList>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    state.experiment_or_404(id).await?;
    let invites = state.store.list_invites(id).await?;
    Ok(Json(InviteList {
        invites: invites.into_iter().map(InviteJson::from).collect(),
    }))
}

#[derive(Debug, Serialize, ToSchema)]
struct RevokedJson {
    id: i64,
    revoked: bool,
}

/// Revokes an invite: its link admits nobody new (enrolled trainers stay).
#[utoipa::path(post, path = "/api/v1/invites/{id}/revoke", tag = "admin",
    params(("id" = i64, Path, description = "Invite id")),
    responses(
        (status = 200, description = "Revoked (or already revoked)", body = RevokedJson),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such invite", body = ErrorBody),
    ))]
async fn revoke_invite(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<RevokedJson>, AppError> {
    let id = parse_id(&raw_id, "invite")?;
    if !state.store.revoke_invite(id).await? {
        return Err(AppError::NotFound(format!("no invite with id {id}")));
    }
    Ok(Json(RevokedJson { id, revoked: true }))
}

#[derive(Debug, Serialize, ToSchema)]
struct TrainerJson {
    #[schema(value_type = i64)]
    id: TrainerId,
    display_name: String,
    status: TrainerStatus,
    status_reason: Option<String>,
    /// prolific, mturk, invite, api, or null for an anonymous visit.
    platform: Option<String>,
    /// PROLIFIC_PID or MTurk workerId.
    external_id: Option<String>,
    /// Labels given, over all experiments.
    labels: i64,
    created_at_ms: i64,
}

#[derive(Debug, Serialize, ToSchema)]
struct TrainerList {
    trainers: Vec<TrainerJson>,
    /// Trainers in all.
    total: usize,
    /// Pass as `offset` for the next page; null on the last one.
    next_offset: Option<usize>,
}

/// A page of `TrainersQuery` over `total` items: (offset, limit, next offset), or a 400
/// naming a limit out of range.
fn trainers_page(
    q: &TrainersQuery,
    total: usize,
) -> Result<(usize, usize, Option<usize>), AppError> {
    let limit = q.limit.unwrap_or(DEFAULT_TRAINERS_PAGE);
    if !(1..=MAX_TRAINERS_PAGE).contains(&limit) {
        return Err(AppError::BadRequest(format!(
            "limit must be 1-{MAX_TRAINERS_PAGE}; got {limit}"
        )));
    }
    let offset = q.offset.unwrap_or(0);
    let end = offset.saturating_add(limit).min(total);
    Ok((offset, limit, (end < total).then_some(end)))
}

/// All trainers (not the admin), oldest first, with their standing and label counts, a
/// page at a time (every anonymous visitor is one: a study may have thousands).
#[utoipa::path(get, path = "/api/v1/trainers", tag = "admin",
    params(TrainersQuery),
    responses(
        (status = 200, description = "A page of the trainers", body = TrainerList),
        (status = 400, description = "A malformed query or a limit out of range", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
    ))]
async fn list_trainers(
    State(state): State<AppState>,
    _admin: Admin,
    q: Result<Query<TrainersQuery>, QueryRejection>,
) -> Result<Json<TrainerList>, AppError> {
    let q = query(q)?;
    // The limit checked before the page is read (the total is not known yet).
    let (offset, limit, _) = trainers_page(&q, 0)?;
    let (page, total) = state.store.trainers_page(offset, limit).await?;
    let next_offset = trainers_page(&q, total)?.2;
    let trainers = page
        .into_iter()
        .map(|(t, labels)| TrainerJson {
            labels,
            id: t.id,
            display_name: t.display_name,
            status: t.status,
            status_reason: t.status_reason,
            platform: t.platform,
            external_id: t.external_id,
            created_at_ms: t.created_at,
        })
        .collect();
    Ok(Json(TrainerList {
        trainers,
        total,
        next_offset,
    }))
}

/// One trainer's record in one experiment: the dashboard's trainers table.
#[derive(Debug, Serialize, ToSchema)]
struct TrainerStatsJson {
    #[schema(value_type = i64)]
    trainer_id: TrainerId,
    /// `admin` for the admin token's own labels (it may label, to try a study out): listed
    /// so that the table adds up to the experiment's labels; not the crowd.
    role: Role,
    display_name: String,
    platform: Option<String>,
    external_id: Option<String>,
    status: TrainerStatus,
    status_reason: Option<String>,
    labels: i64,
    gold_answered: i64,
    gold_correct: i64,
    /// Share of gold answered as the gold answer; null before any gold.
    gold_accuracy: Option<f64>,
    /// Share of (this label, another trainer's label on the same pair) that agree, over
    /// ordinary pairs (gold ones are left out: everyone labels them).
    agreement: Option<f64>,
    /// How many such (label, label) comparisons `agreement` rests on.
    agreement_pairs: i64,
    /// Median of the times their page reported from a pair's showing to their answer.
    median_response_ms: Option<i64>,
    /// Median of the times the server measured from a pair's hand-out to their answer
    /// (`held_ms` of the labels; a script cannot set it); null without leased labels.
    median_held_ms: Option<i64>,
    last_label_at_ms: Option<i64>,
    completed_at_ms: Option<i64>,
    /// How they completed: `quota` (every quota met) or `study_closed` (the study filled up
    /// or finished while they were in it, after some work; shown the code all the same);
    /// null until they complete.
    completed_by: Option<crate::store::CompletedBy>,
    /// Prolific STUDY_ID / MTurk hitId of their visit; null without one.
    study_id: Option<String>,
    /// Prolific SESSION_ID / MTurk assignmentId (to approve the assignment).
    session_id: Option<String>,
    /// Session ids of their later visits that differ from `session_id` (a new Prolific
    /// SESSION_ID on another device, a second MTurk assignment), oldest first.
    later_session_ids: Vec<String>,
    /// When they enrolled; null for a trainer who labelled without enrolling.
    enrolled_at_ms: Option<i64>,
    /// Pairs passed on (Skip, or clips that did not load on their page), each once.
    skips: i64,
    /// Good / bad presses on the experiment's watch clips.
    presses: i64,
    /// Seconds of its watch clips watched (each once, to the furthest frame seen).
    watched_seconds: f64,
}

#[derive(Debug, Serialize, ToSchema)]
struct ExperimentTrainers {
    trainers: Vec<TrainerStatsJson>,
    /// Rows in all: the experiment's trainers, and the admin's if it labelled there.
    total: usize,
    /// Pass as `offset` for the next page; null on the last one.
    next_offset: Option<usize>,
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct TrainersQuery {
    /// Trainers to skip, in the table's order [default: 0].
    offset: Option<usize>,
    /// Trainers per page, 1-5000 [default: 1000].
    #[param(minimum = 1, maximum = 5000)]
    limit: Option<usize>,
}

const MAX_TRAINERS_PAGE: usize = 5000;
const DEFAULT_TRAINERS_PAGE: usize = 1000;

/// An experiment's trainers with their quality figures, most labels first (ties by id),
/// a page at a time: each page is counted afresh, so a trainer whose labels move them
/// across a page boundary between two requests may be seen twice or not at all (the
/// dashboard's `trainers.csv` has them all at one moment).
#[utoipa::path(get, path = "/api/v1/experiments/{id}/trainers", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id"), TrainersQuery),
    responses(
        (status = 200, description = "A page of the trainers", body = ExperimentTrainers),
        (status = 400, description = "A malformed query or a limit out of range", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
    ))]
async fn experiment_trainers(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
    q: Result<Query<TrainersQuery>, QueryRejection>,
) -> Result<Json<ExperimentTrainers>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    let q = query(q)?;
    trainers_page(&q, 0)?;
    state.experiment_or_404(id).await?;
    let all = state.store.trainer_stats(id).await?;
    let total = all.len();
    let (offset, limit, next_offset) = trainers_page(&q, total)?;
    let trainers = all
        .into_iter()
        .skip(offset)
        .take(limit)
        .map(|t| TrainerStatsJson {
            role: if t.admin { Role::Admin } else { Role::Trainer },
            gold_accuracy: t.gold_accuracy(),
            agreement: t.agreement(),
            agreement_pairs: t.agreement_pairs,
            trainer_id: t.trainer_id,
            display_name: t.display_name,
            platform: t.platform,
            external_id: t.external_id,
            status: t.status,
            status_reason: t.status_reason,
            labels: t.labels,
            gold_answered: t.gold_answered,
            gold_correct: t.gold_correct,
            median_response_ms: t.median_response_ms,
            median_held_ms: t.median_held_ms,
            last_label_at_ms: t.last_label_at,
            completed_at_ms: t.completed_at,
            completed_by: t.completed_by,
            study_id: t.study_id,
            session_id: t.session_id,
            later_session_ids: t.later_session_ids,
            enrolled_at_ms: t.enrolled_at,
            skips: t.skips,
            presses: t.presses,
            watched_seconds: t.watched_seconds,
        })
        .collect();
    Ok(Json(ExperimentTrainers {
        trainers,
        total,
        next_offset,
    }))
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ClipsQuery {
    /// 1-50, default 6.
    #[param(minimum = 1, maximum = 50)]
    limit: Option<i64>,
}

#[derive(Debug, Serialize, ToSchema)]
struct ClipSummaryJson {
    segment_id: i64,
    policy_version: i64,
    /// Null for a client's segment uploaded without its true rewards.
    true_return: Option<f64>,
    /// The player's file: a filmstrip PNG, or a client's uploaded video.
    url: String,
    /// A GIF to download; null for a client's PNG filmstrip or video upload.
    gif_url: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
struct LatestClips {
    clips: Vec<ClipSummaryJson>,
}

/// The newest clips of the experiment's latest policies, with their true returns.
#[utoipa::path(get, path = "/api/v1/experiments/{id}/clips", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id"), ClipsQuery),
    responses(
        (status = 200, description = "Newest first", body = LatestClips),
        (status = 400, description = "A bad limit", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
    ))]
async fn experiment_clips(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
    query: Result<Query<ClipsQuery>, QueryRejection>,
) -> Result<Json<LatestClips>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    let Query(query) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let limit = query.limit.unwrap_or(6);
    if !(1..=50).contains(&limit) {
        return Err(AppError::BadRequest(format!(
            "limit must be 1-50; got {limit}"
        )));
    }
    state.experiment_or_404(id).await?;
    let clips = state
        .store
        .newest_policy_clips(id, limit)
        .await?
        .into_iter()
        .map(|c| {
            let urls = super::clips::clip_urls(&state, &c);
            ClipSummaryJson {
                segment_id: c.segment_id.0,
                policy_version: c.policy_version,
                true_return: c.true_return,
                url: urls.player,
                gif_url: urls.gif,
            }
        })
        .collect();
    Ok(Json(LatestClips { clips }))
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct StatusBody {
    /// Why, shown to admins; at most 200 characters.
    #[schema(max_length = 200)]
    reason: Option<String>,
}

/// The optional `{"reason": …}` body of pause and resume: no body at all is fine.
fn optional_reason(body: Result<Bytes, BytesRejection>) -> Result<Option<String>, AppError> {
    let body = body.map_err(|e| {
        if e.status().as_u16() == 413 {
            AppError::PayloadTooLarge("request body too large".into())
        } else {
            AppError::BadRequest(e.body_text())
        }
    })?;
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(None);
    }
    // Read as JSON whatever its content type says (`curl -d` sends a form's).
    if body.trim_ascii() == b"null" {
        return Ok(None);
    }
    let parsed: StatusBody = serde_json::from_slice(&body).map_err(|e| {
        if e.is_data() {
            AppError::Unprocessable(format!("the body must be {{\"reason\": \"…\"}}: {e}"))
        } else {
            AppError::BadRequest(format!("the body is not valid JSON: {e}"))
        }
    })?;
    let reason = parsed
        .reason
        .map(|r| r.trim().to_string())
        .filter(|r| !r.is_empty());
    if reason.as_ref().is_some_and(|r| r.chars().count() > 200) {
        return Err(AppError::Unprocessable(
            "reason must be at most 200 characters".into(),
        ));
    }
    if let Some(c) = reason.as_deref().and_then(crate::domain::unseen_character) {
        return Err(AppError::Unprocessable(
            crate::domain::unseen_character_message("reason", c),
        ));
    }
    Ok(reason)
}

#[derive(Debug, Serialize, ToSchema)]
struct TrainerStatusJson {
    #[schema(value_type = i64)]
    id: TrainerId,
    status: TrainerStatus,
    reason: Option<String>,
}

async fn set_status(
    state: &AppState,
    raw_id: &str,
    status: TrainerStatus,
    reason: Option<String>,
) -> Result<Json<TrainerStatusJson>, AppError> {
    let id = TrainerId(parse_id(raw_id, "trainer")?);
    if !state
        .store
        .set_trainer_status(&StatusChange {
            trainer: id,
            status,
            reason: reason.as_deref(),
            by: ChangedBy::Admin,
            experiment: None,
        })
        .await?
    {
        return Err(AppError::NotFound(format!("no trainer with id {id}")));
    }
    tracing::info!(trainer = %id, status = status.as_str(), "trainer status set");
    Ok(Json(TrainerStatusJson { id, status, reason }))
}

/// Pauses a trainer: no more tasks, their leases are released and their labels refused.
#[utoipa::path(post, path = "/api/v1/trainers/{id}/pause", tag = "admin",
    params(("id" = i64, Path, description = "Trainer id")),
    request_body(content = Option<StatusBody>, description = "Optional: no body, or JSON"),
    responses(
        (status = 200, description = "Paused", body = TrainerStatusJson),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such trainer", body = ErrorBody),
        (status = 422, description = "A reason too long", body = ErrorBody),
    ))]
async fn pause_trainer(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> Result<Json<TrainerStatusJson>, AppError> {
    let reason = optional_reason(body)?;
    set_status(&state, &raw_id, TrainerStatus::Paused, reason).await
}

/// Lets a paused trainer label again.
#[utoipa::path(post, path = "/api/v1/trainers/{id}/resume", tag = "admin",
    params(("id" = i64, Path, description = "Trainer id")),
    request_body(content = Option<StatusBody>, description = "Optional: no body, or JSON"),
    responses(
        (status = 200, description = "Active", body = TrainerStatusJson),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such trainer", body = ErrorBody),
    ))]
async fn resume_trainer(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> Result<Json<TrainerStatusJson>, AppError> {
    let reason = optional_reason(body)?;
    set_status(&state, &raw_id, TrainerStatus::Active, reason).await
}

#[derive(Debug, Serialize, ToSchema)]
struct StatusChangeJson {
    id: i64,
    status: TrainerStatus,
    reason: Option<String>,
    /// `admin` (the dashboard or this API) or `quality_rule` (the gold-accuracy pause).
    changed_by: ChangedBy,
    /// The experiment the change was made in (the quality rule's, or the dashboard page's);
    /// null for this API's pause and resume. A pause holds in every experiment.
    #[schema(value_type = Option<i64>)]
    experiment_id: Option<ExperimentId>,
    created_at_ms: i64,
}

#[derive(Debug, Serialize, ToSchema)]
struct StatusChanges {
    #[schema(value_type = i64)]
    trainer_id: TrainerId,
    /// Oldest first.
    changes: Vec<StatusChangeJson>,
}

/// Every pause and resume of a trainer, who made it, why and where: the audit of a
/// study's exclusions (the trainer's `status_reason` is only the latest).
#[utoipa::path(get, path = "/api/v1/trainers/{id}/status-changes", tag = "admin",
    params(("id" = i64, Path, description = "Trainer id")),
    responses(
        (status = 200, description = "The trainer's status changes, oldest first", body = StatusChanges),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such trainer", body = ErrorBody),
    ))]
async fn trainer_status_changes(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<StatusChanges>, AppError> {
    let id = TrainerId(parse_id(&raw_id, "trainer")?);
    if !state
        .store
        .trainer(id)
        .await?
        .is_some_and(|t| t.role == Role::Trainer)
    {
        return Err(AppError::NotFound(format!("no trainer with id {id}")));
    }
    let changes = state
        .store
        .status_changes_of(id)
        .await?
        .into_iter()
        .map(|c| StatusChangeJson {
            id: c.id,
            status: c.status,
            reason: c.reason,
            changed_by: c.changed_by,
            experiment_id: c.experiment_id,
            created_at_ms: c.created_at,
        })
        .collect();
    Ok(Json(StatusChanges {
        trainer_id: id,
        changes,
    }))
}

#[derive(Debug, Serialize, ToSchema)]
struct ConfigChangeJson {
    id: i64,
    /// The whole configuration from then on, as `GET /api/v1/experiments/{id}` gives it.
    #[schema(value_type = crate::config::ExperimentConfig)]
    config: Value,
    /// The Clicker build that set it: its version and git commit, e.g. `0.1.0 (3f2a9c1d0b7e)`.
    software_version: String,
    created_at_ms: i64,
}

#[derive(Debug, Serialize, ToSchema)]
struct ConfigChanges {
    #[schema(value_type = i64)]
    experiment_id: ExperimentId,
    /// Oldest first: the creation's, then one per settings change.
    changes: Vec<ConfigChangeJson>,
}

/// Every configuration an experiment ran under, with the Clicker version that set it and
/// when: what a paper reports a study was run with (the experiment gives only the current).
#[utoipa::path(get, path = "/api/v1/experiments/{id}/config-changes", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "The experiment's configurations, oldest first", body = ConfigChanges),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
    ))]
async fn experiment_config_changes(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<ConfigChanges>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    state.experiment_or_404(id).await?;
    let changes = state
        .store
        .config_changes_of(id)
        .await?
        .into_iter()
        .map(|c| ConfigChangeJson {
            id: c.id,
            config: serde_json::from_str(&c.config_json).unwrap_or(Value::Null),
            software_version: c.software_version,
            created_at_ms: c.created_at,
        })
        .collect();
    Ok(Json(ConfigChanges {
        experiment_id: id,
        changes,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;
    use utoipa::PartialSchema;

    fn property_names<T: PartialSchema>() -> Vec<String> {
        let schema = serde_json::to_value(T::schema()).expect("schema as JSON");
        schema["properties"]
            .as_object()
            .expect("properties")
            .keys()
            .cloned()
            .collect()
    }

    /// A body with every documented field of `T` set, read by the handler's own type `R`
    /// (which refuses unknown fields): the document names no field the handler ignores.
    fn read_as<T: PartialSchema, R: serde::de::DeserializeOwned>() -> R {
        let sample = |name: &str| match name {
            "name" => json!("x"),
            "env" => json!("cartpole"),
            "config" => json!({}),
            "max_uses" => json!(1),
            "expires_in_hours" => json!(1.5),
            "note" => json!("n"),
            other => panic!("no sample value for documented field {other}"),
        };
        let body: serde_json::Map<String, Value> = property_names::<T>()
            .into_iter()
            .map(|n| {
                let v = sample(&n);
                (n, v)
            })
            .collect();
        serde_json::from_value(Value::Object(body)).expect("the handler reads the documented body")
    }

    #[test]
    fn the_documented_request_bodies_match_what_the_handlers_read() {
        let experiment: CreateExperiment = read_as::<CreateExperimentBody, _>();
        assert_eq!(experiment.env, "cartpole");
        let invite: CreateInvite = read_as::<CreateInviteBody, _>();
        assert_eq!(invite.max_uses, Some(1));
        assert_eq!(property_names::<CreateInviteBody>().len(), 3);
    }
}
