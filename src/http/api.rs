//! REST API v1: tasks and labels for trainers, experiments, trainers and hidden truths for admins.

use super::crowd::{self, HandOut};
use super::{hash_token, new_token, Admin, ApiJson, AppError, AppState, Caller, MaybeCaller};
use crate::domain::{Choice, ExperimentId, SegmentId, TaskId};
use crate::store::{ExperimentRow, LabelInsert, NewLabel, Role, TaskRow};
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/api/v1/tasks/next", get(next_task))
        .route("/api/v1/tasks/{id}/label", post(submit_label))
        .route("/api/v1/tasks/{id}/truth", get(task_truth))
        .route("/api/v1/segments/{id}", get(segment))
        .route("/api/v1/experiments", get(list_experiments))
        .route("/api/v1/experiments/{id}", get(show_experiment))
        .route("/api/v1/trainers", post(create_trainer))
        .route("/api/v1/me", get(me))
}

/// Parses a numeric path id, answering 404 (not 500) for garbage.
fn parse_id(raw: &str, what: &str) -> Result<i64, AppError> {
    raw.parse::<i64>()
        .ok()
        .filter(|id| *id > 0)
        .ok_or_else(|| AppError::NotFound(format!("no {what} with id {raw:?}")))
}

async fn healthz(State(state): State<AppState>) -> Result<Json<Value>, AppError> {
    state.store.ping().await?;
    Ok(Json(json!({"status": "ok"})))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct NextQuery {
    experiment: Option<String>,
    exclude: Option<String>,
}

#[derive(Debug, Serialize)]
pub struct ClipJson {
    pub url: String,
    pub gif_url: String,
    pub segment_id: SegmentId,
    #[serde(flatten)]
    pub meta: Value,
}

#[derive(Debug, Serialize)]
pub struct TaskJson {
    pub id: TaskId,
    pub kind: String,
    pub experiment_id: ExperimentId,
    pub clips: Vec<ClipJson>,
    pub prompt: &'static str,
    pub lease_expires_in_s: u64,
}

fn parse_exclude(raw: Option<&str>) -> Result<Vec<TaskId>, AppError> {
    let Some(raw) = raw.filter(|r| !r.is_empty()) else {
        return Ok(Vec::new());
    };
    let ids: Vec<TaskId> = raw
        .split(',')
        .map(|s| {
            s.trim().parse::<i64>().map(TaskId).map_err(|_| {
                AppError::BadRequest(format!(
                    "exclude must be comma-separated task ids; got {s:?}"
                ))
            })
        })
        .collect::<Result<_, _>>()?;
    if ids.len() > 20 {
        return Err(AppError::BadRequest(
            "exclude takes at most 20 task ids".into(),
        ));
    }
    Ok(ids)
}

async fn clip_json(state: &AppState, id: SegmentId) -> Result<ClipJson, AppError> {
    let segment = state.store.segment(id).await?.ok_or_else(|| {
        AppError::Internal(anyhow::anyhow!("task refers to missing segment {id}"))
    })?;
    let meta: Value = serde_json::from_str(&segment.clip_meta_json)
        .map_err(|e| AppError::Internal(anyhow::anyhow!("bad clip meta of segment {id}: {e}")))?;
    Ok(ClipJson {
        url: format!("/clips/{}.png", segment.clip_key),
        gif_url: format!("/clips/{}.gif", segment.clip_key),
        segment_id: id,
        meta,
    })
}

pub async fn task_json(state: &AppState, task: &TaskRow) -> Result<TaskJson, AppError> {
    let left = clip_json(state, task.left_segment_id).await?;
    let right = clip_json(state, task.right_segment_id).await?;
    Ok(TaskJson {
        id: task.id,
        kind: task.kind.clone(),
        experiment_id: task.experiment_id,
        clips: vec![left, right],
        prompt: "Which clip is better?",
        lease_expires_in_s: state.config.lease_ttl_secs,
    })
}

async fn next_task(
    State(state): State<AppState>,
    caller: Caller,
    query: Result<Query<NextQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, AppError> {
    let Query(query) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let experiment = match query.experiment.as_deref() {
        Some(raw) => Some(ExperimentId(parse_id(raw, "experiment")?)),
        None => None,
    };
    let exclude = parse_exclude(query.exclude.as_deref())?;
    match crowd::hand_out(&state, &caller, experiment, &exclude).await? {
        HandOut::Task(task) => Ok(Json(task_json(&state, &task).await?).into_response()),
        HandOut::Nothing => Ok(StatusCode::NO_CONTENT.into_response()),
        // 204 like "nothing now", with where to go: the quota is met for good.
        HandOut::QuotaMet(progress) => Ok((
            StatusCode::NO_CONTENT,
            [(
                "x-clicker-done",
                format!("/done?experiment={}", progress.experiment_id),
            )],
        )
            .into_response()),
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LabelBody {
    choice: String,
    response_ms: Option<i64>,
}

/// Longest believable time to answer one pair: an hour.
const MAX_RESPONSE_MS: i64 = 3_600_000;

async fn submit_label(
    State(state): State<AppState>,
    caller: Caller,
    Path(raw_id): Path<String>,
    headers: HeaderMap,
    ApiJson(body): ApiJson<LabelBody>,
) -> Result<Response, AppError> {
    let task = TaskId(parse_id(&raw_id, "task")?);
    crowd::check_may_label(&caller)?;
    let choice = Choice::parse(&body.choice).map_err(AppError::Unprocessable)?;
    if let Some(ms) = body.response_ms {
        if !(0..=MAX_RESPONSE_MS).contains(&ms) {
            return Err(AppError::Unprocessable(format!(
                "response_ms must be between 0 and {MAX_RESPONSE_MS}; got {ms}"
            )));
        }
    }
    let idempotency_key = match headers.get("idempotency-key") {
        Some(v) => {
            let key = v
                .to_str()
                .ok()
                .filter(|k| !k.is_empty() && k.len() <= 128)
                .ok_or_else(|| {
                    AppError::BadRequest("Idempotency-Key must be 1-128 visible characters".into())
                })?;
            Some(key.to_string())
        }
        None => None,
    };
    let outcome = state
        .store
        .insert_label(&NewLabel {
            task,
            trainer: caller.id,
            choice,
            response_ms: body.response_ms,
            idempotency_key,
        })
        .await?;
    let (status, label_id) = match outcome {
        LabelInsert::Inserted(id) => (StatusCode::CREATED, id),
        LabelInsert::Replayed(id) => (StatusCode::OK, id),
        LabelInsert::AlreadyLabelled => {
            return Err(AppError::Conflict(format!(
                "you have already labelled task {task}"
            )))
        }
        LabelInsert::NoTask => return Err(AppError::NotFound(format!("no task with id {task}"))),
    };
    let row = state
        .store
        .task(task)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no task with id {task}")))?;
    if status == StatusCode::CREATED {
        state.workers.wake(row.experiment_id);
    }
    let progress = crowd::after_label(&state, &caller, &row).await?;
    let labels_by_you = state.store.count_labels_by_trainer(caller.id).await?;
    Ok((
        status,
        Json(json!({
            "label_id": label_id, "task_id": task, "choice": choice,
            "labels_by_you": labels_by_you, "progress": progress,
            "done_url": progress.completed.then(|| format!("/done?experiment={}", row.experiment_id)),
        })),
    )
        .into_response())
}

async fn task_truth(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<Value>, AppError> {
    let task = TaskId(parse_id(&raw_id, "task")?);
    let truth = state
        .store
        .task_truth(task)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no task with id {task}")))?;
    Ok(Json(json!({
        "task_id": task,
        "left_return": truth.left_return,
        "right_return": truth.right_return,
    })))
}

async fn segment(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<Value>, AppError> {
    let id = SegmentId(parse_id(&raw_id, "segment")?);
    let row = state
        .store
        .segment(id)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no segment with id {id}")))?;
    let data: Value = serde_json::from_str(&row.data_json).unwrap_or(Value::Null);
    Ok(Json(json!({
        "id": row.id,
        "experiment_id": row.experiment_id,
        "env": row.env_id,
        "policy_version": row.policy_version,
        "length": row.length,
        "true_return": row.true_return,
        "true_rewards": data.get("true_rewards"),
        "clip_url": format!("/clips/{}.png", row.clip_key),
    })))
}

async fn experiment_json(
    state: &AppState,
    row: &ExperimentRow,
    admin: bool,
) -> Result<Value, AppError> {
    let labels = state.store.count_labels(row.id).await?;
    let queued = state.store.count_open_tasks(row.id).await?;
    let config: Value = serde_json::from_str(&row.config_json).unwrap_or(Value::Null);
    let mut value = json!({
        "id": row.id,
        "name": row.name,
        "env": row.env_id,
        "status": row.status,
        "labels": labels,
        "tasks_open": queued,
        "reward_model_version": row.reward_model_version,
        "policy_version": row.policy_version,
        "env_steps": row.env_steps,
        "created_at_ms": row.created_at,
    });
    if admin {
        let metric = |name: &'static str| async move {
            state
                .store
                .latest_metric(row.id, name)
                .await
                .map(|m| m.map(|p| p.value))
        };
        value["mean_true_return"] = json!(metric("mean_true_return").await?);
        value["final_mean_true_return"] = json!(metric("final_mean_true_return").await?);
        value["reward_accuracy"] = json!(metric("reward_accuracy").await?);
        value["reward_val_accuracy"] = json!(metric("reward_val_accuracy").await?);
        value["error"] = json!(row.error);
        value["config"] = config;
    }
    Ok(value)
}

async fn list_experiments(
    State(state): State<AppState>,
    MaybeCaller(caller): MaybeCaller,
) -> Result<Json<Value>, AppError> {
    let admin = caller.as_ref().is_some_and(Caller::is_admin);
    let mut out = Vec::new();
    for row in state.store.list_experiments().await? {
        out.push(experiment_json(&state, &row, admin).await?);
    }
    Ok(Json(json!({ "experiments": out })))
}

async fn show_experiment(
    State(state): State<AppState>,
    MaybeCaller(caller): MaybeCaller,
    Path(raw_id): Path<String>,
) -> Result<Json<Value>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    let row = state
        .store
        .experiment(id)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no experiment with id {id}")))?;
    let admin = caller.as_ref().is_some_and(Caller::is_admin);
    Ok(Json(experiment_json(&state, &row, admin).await?))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct NewTrainerBody {
    display_name: String,
}

async fn create_trainer(
    State(state): State<AppState>,
    _admin: Admin,
    ApiJson(body): ApiJson<NewTrainerBody>,
) -> Result<Response, AppError> {
    let name = body.display_name.trim();
    if name.is_empty() || name.chars().count() > 80 {
        return Err(AppError::Unprocessable(
            "display_name must be 1-80 characters".into(),
        ));
    }
    let token = new_token();
    let id = state
        .store
        .create_trainer(name, Role::Trainer, &hash_token(&token))
        .await?;
    Ok((
        StatusCode::CREATED,
        Json(json!({"id": id, "display_name": name, "token": token})),
    )
        .into_response())
}

async fn me(State(state): State<AppState>, caller: Caller) -> Result<Json<Value>, AppError> {
    let labels = state.store.count_labels_by_trainer(caller.id).await?;
    Ok(Json(
        json!({"id": caller.id, "role": caller.role, "labels": labels}),
    ))
}
