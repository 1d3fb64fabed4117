//! REST API v1: tasks and labels for trainers, experiments, trainers and hidden truths for admins.

use super::crowd::{self, HandOut, Progress};
use super::openapi::ErrorBody;
use super::{hash_token, new_token, Admin, ApiJson, AppError, AppState, Caller, Viewer};
use crate::domain::{Choice, ExperimentId, SegmentId, TaskId, TrainerId};
use crate::store::{ExperimentRow, LabelInsert, NewLabel, Playback, Role, TaskRow, TrainerStatus};
use crate::worker::WorkerStatus;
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
        .routes(routes!(healthz))
        .routes(routes!(next_task))
        .routes(routes!(submit_label))
        .routes(routes!(task_truth))
        .routes(routes!(segment))
        .routes(routes!(list_experiments))
        .routes(routes!(show_experiment))
        .routes(routes!(create_trainer))
        .routes(routes!(me))
}

/// Parses a numeric path id, answering 404 (not 500) for garbage.
pub(super) fn parse_id(raw: &str, what: &str) -> Result<i64, AppError> {
    positive_id(raw).ok_or_else(|| AppError::NotFound(format!("no {what} with id {raw:?}")))
}

fn positive_id(raw: &str) -> Option<i64> {
    raw.parse::<i64>().ok().filter(|id| *id > 0)
}

/// Parses an id given in a query string: garbage there is a malformed request (400), as
/// any other bad query value is, while a well-formed id of nothing is the handler's 404.
pub(super) fn parse_query_id(raw: &str, what: &str) -> Result<i64, AppError> {
    positive_id(raw)
        .ok_or_else(|| AppError::BadRequest(format!("{what} must be a positive id; got {raw:?}")))
}

#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    /// Always "ok": a failing database answers 500 instead.
    #[schema(example = "ok")]
    pub status: &'static str,
}

/// Whether the server and its database answer.
#[utoipa::path(get, path = "/healthz", tag = "operations",
    responses(
        (status = 200, description = "The database answers", body = Health),
        (status = 500, description = "The database does not answer", body = ErrorBody),
        (status = 503, description = "The database file was removed or replaced while served (code database_gone): what is written now is lost at exit", body = ErrorBody),
    ))]
async fn healthz(State(state): State<AppState>) -> Result<Json<Health>, AppError> {
    state.store.ping().await?;
    if let Some(gone) = state.store.database_file_gone() {
        return Err(AppError::DatabaseGone(gone));
    }
    Ok(Json(Health { status: "ok" }))
}

/// Middleware: a write is refused with 503 `database_gone` once the database file was
/// removed or replaced while served, instead of being acknowledged into a file that is
/// lost at exit. Reads go on.
pub(super) async fn refuse_writes_to_a_lost_database(
    State(state): State<AppState>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let reads = matches!(
        *request.method(),
        axum::http::Method::GET | axum::http::Method::HEAD | axum::http::Method::OPTIONS
    );
    if !reads && state.store.database_file_lost() {
        if let Some(gone) = state.store.database_file_gone() {
            return AppError::DatabaseGone(gone).into_response();
        }
    }
    next.run(request).await
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct NextQuery {
    /// Only tasks of this experiment.
    #[param(value_type = Option<i64>, minimum = 1)]
    experiment: Option<String>,
    /// Comma-separated task ids not to be handed (e.g. the ones the client is showing); at most 20.
    #[param(value_type = Option<Vec<i64>>, style = Form, explode = false, max_items = 20)]
    exclude: Option<String>,
    /// The asking browser tab's id for itself, 1-64 letters, digits, '-' or '_': a task the
    /// trainer holds in another tab is not handed to this one (left out: whatever the
    /// trainer holds comes back first).
    #[param(min_length = 1, max_length = 64, pattern = r"^[A-Za-z0-9_-]+$")]
    tab: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ClipJson {
    /// The filmstrip PNG the player draws from.
    pub url: String,
    /// The same clip as an animated GIF; null for a client's upload sent as a PNG
    /// filmstrip or a video, which has none.
    pub gif_url: Option<String>,
    #[schema(value_type = i64)]
    pub segment_id: SegmentId,
    /// The filmstrip's layout (the clip's meta as stored, of the shape `ClipLayout`).
    #[serde(flatten)]
    #[schema(value_type = ClipLayout)]
    pub meta: Value,
}

/// How a player shows a clip: frame `i` is the tile at column `i % columns`, row
/// `i / columns` of the filmstrip, each `width × height` px (a video plays as it is).
/// Documents the fields `ClipJson` carries; the clip's meta is served as stored.
#[derive(Debug, ToSchema)]
#[allow(dead_code)]
pub struct ClipLayout {
    frames: u32,
    /// Frames per second: real time at the env's rate.
    fps: f32,
    /// Env steps between frames: frame `i` shows step `i · steps_per_frame` of the segment
    /// (1 for a client's upload).
    steps_per_frame: u32,
    width: u32,
    height: u32,
    columns: u32,
    rows: u32,
    /// A client's upload only: the player file's kind (`png`, `mp4` or `webm`).
    #[schema(example = "png")]
    format: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct TaskJson {
    #[schema(value_type = i64)]
    pub id: TaskId,
    /// "pair": pick the better of `clips[0]` (left) and `clips[1]` (right).
    pub kind: String,
    #[schema(value_type = i64)]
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
    let (clip_key, clip_meta_json) = state.store.segment_clip(id).await?.ok_or_else(|| {
        AppError::Internal(anyhow::anyhow!("task refers to missing segment {id}"))
    })?;
    let mut meta: Value = serde_json::from_str(&clip_meta_json)
        .map_err(|e| AppError::Internal(anyhow::anyhow!("bad clip meta of segment {id}: {e}")))?;
    // Clips drawn before `steps_per_frame` was stored showed every step (as `ClipMeta`
    // reads them): the document's `ClipLayout` requires the field.
    if let Some(fields) = meta.as_object_mut() {
        fields
            .entry("steps_per_frame")
            .or_insert_with(|| Value::from(1));
    }
    // A client's upload names its player format; the worker's clips do not.
    let uploaded = meta.get("format").is_some();
    Ok(ClipJson {
        url: format!("/clips/{clip_key}.{}", player_ext(&meta)),
        gif_url: super::clips::gif_url(state, &clip_key, uploaded),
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

/// Leases the next task to the caller: a task they already hold, then tasks in progress,
/// then the highest priority. 204 when nothing is queued for them right now; 409 when
/// nothing ever will be (the experiment finished or has all its labels).
#[utoipa::path(get, path = "/api/v1/tasks/next", tag = "trainer",
    params(NextQuery),
    responses(
        (status = 200, description = "A task, leased to the caller", body = TaskJson),
        (status = 204, description = "Nothing to label right now: ask again after `Retry-After` seconds (2; 5 while the experiment, with none named every open one, is paused, stopped on an error or waits for the good / bad presses that come first (evaluative.presses_first), which the header x-clicker-waiting says). With x-clicker-done instead, the caller has met the experiment's quota: no Retry-After, stop asking",
            headers(
                ("Retry-After" = u32, description = "Seconds before asking again; absent with x-clicker-done"),
                ("x-clicker-waiting" = String, description = "Why nothing is handed out for now, for people (the experiment is paused, stopped on an error, or takes its first presses on /watch before pairs)"),
                ("x-clicker-done" = String, description = "The caller's quota is met: the path of the page with their completion code"),
            )),
        (status = 400, description = "A malformed query", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
        (status = 409, description = "No pair will come: the experiment (with none named: every one) is finished, has all the labels it asks for, or takes presses only (code closed)", body = ErrorBody),
    ))]
async fn next_task(
    State(state): State<AppState>,
    method: axum::http::Method,
    caller: Caller,
    query: Result<Query<NextQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, AppError> {
    if let Some(refused) = refuse_head(&method) {
        return Ok(refused);
    }
    let Query(query) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let experiment = match query.experiment.as_deref() {
        Some(raw) => Some(ExperimentId(parse_query_id(raw, "experiment")?)),
        None => None,
    };
    let exclude = parse_exclude(query.exclude.as_deref())?;
    let tab = query.tab.as_deref().filter(|t| !t.is_empty());
    if let Some(tab) = tab {
        if tab.len() > 64
            || !tab
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        {
            return Err(AppError::BadRequest(
                "tab must be 1-64 letters, digits, '-' or '_'".into(),
            ));
        }
    }
    match crowd::hand_out(&state, &caller, experiment, &exclude, tab).await? {
        HandOut::Task(task) => Ok(Json(task_json(&state, &task).await?).into_response()),
        // When to ask again: a pair may come any moment (others' leases run out, the
        // worker queues more); a pause lasts longer, as `watch/next` says of one.
        HandOut::Nothing(None) => Ok((
            StatusCode::NO_CONTENT,
            [(axum::http::header::RETRY_AFTER, "2")],
        )
            .into_response()),
        // 204 like "nothing now", with why it lasts (ASCII: a header value).
        HandOut::Nothing(Some(why)) => Ok((
            StatusCode::NO_CONTENT,
            [
                (
                    axum::http::header::HeaderName::from_static("x-clicker-waiting"),
                    why.replace(|c: char| !c.is_ascii() || c.is_ascii_control(), " "),
                ),
                (axum::http::header::RETRY_AFTER, "5".to_string()),
            ],
        )
            .into_response()),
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

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct LabelBody {
    #[schema(value_type = Choice)]
    choice: String,
    /// How long the trainer took to answer, 0 to 3600000.
    #[schema(minimum = 0, maximum = 3_600_000)]
    response_ms: Option<i64>,
    /// Of that time, how long the pair stood paused or stepped frame by frame, 0 to 3600000
    /// (the label page reports it).
    #[schema(minimum = 0, maximum = 3_600_000)]
    paused_ms: Option<i64>,
    /// The slowest speed the pair played at while on screen, above 0 and at most 16 (the
    /// label page's are 1, 0.5 and 0.25).
    #[schema(exclusive_minimum = 0, maximum = 16)]
    slowest_speed: Option<f64>,
}

/// A label body's fields as domain values, or a 422 naming the field out of range.
fn parse_label(body: &LabelBody) -> Result<(Choice, Option<i64>, Playback), AppError> {
    let choice = Choice::parse(&body.choice).map_err(AppError::Unprocessable)?;
    for (name, value) in [
        ("response_ms", body.response_ms),
        ("paused_ms", body.paused_ms),
    ] {
        if let Some(ms) = value {
            if !(0..=MAX_RESPONSE_MS).contains(&ms) {
                return Err(AppError::Unprocessable(format!(
                    "{name} must be between 0 and {MAX_RESPONSE_MS}; got {ms}"
                )));
            }
        }
    }
    if let Some(speed) = body.slowest_speed {
        if !(speed > 0.0 && speed <= 16.0) {
            return Err(AppError::Unprocessable(format!(
                "slowest_speed must be above 0 and at most 16; got {speed}"
            )));
        }
    }
    let playback = Playback {
        paused_ms: body.paused_ms,
        slowest_speed: body.slowest_speed,
    };
    Ok((choice, body.response_ms, playback))
}

#[derive(Debug, Serialize, ToSchema)]
struct LabelReceipt {
    label_id: i64,
    #[schema(value_type = i64)]
    task_id: TaskId,
    choice: Choice,
    /// Labels this caller has given in all.
    labels_by_you: i64,
    /// Where the caller stands in this task's experiment (quota, completion).
    progress: Progress,
    /// Set once the quota is met: the page with the completion code.
    done_url: Option<String>,
}

/// Longest believable time to answer one pair: an hour.
const MAX_RESPONSE_MS: i64 = 3_600_000;

/// Stores the caller's answer to a task, durably, before answering. A retry with the same
/// `Idempotency-Key` header returns the first result (200) instead of a conflict.
#[utoipa::path(post, path = "/api/v1/tasks/{id}/label", tag = "trainer",
    params(
        ("id" = i64, Path, description = "Task id"),
        ("Idempotency-Key" = Option<String>, Header, nullable = false, min_length = 1, max_length = 128, pattern = r"^[!-~]+$", description = "1-128 visible ASCII characters; a retry with the same key is answered with the first label"),
    ),
    request_body = LabelBody,
    responses(
        (status = 201, description = "Stored", body = LabelReceipt),
        (status = 200, description = "A replay of an earlier request with the same Idempotency-Key", body = LabelReceipt),
        (status = 400, description = "Malformed JSON or header", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 404, description = "No such task", body = ErrorBody),
        (status = 409, description = "The caller already labelled this task (code already_labelled), or it was not handed to them and cannot be now (a paused experiment, their quota met)", body = ErrorBody),
        (status = 415, description = "Not application/json", body = ErrorBody),
        (status = 403, description = "The caller's trainer account is paused, or a client token", body = ErrorBody),
        (status = 413, description = "Body too large", body = ErrorBody),
        (status = 422, description = "A field out of range, or an Idempotency-Key used before for another task or another answer", body = ErrorBody),
    ))]
async fn submit_label(
    State(state): State<AppState>,
    caller: Caller,
    Path(raw_id): Path<String>,
    headers: HeaderMap,
    ApiJson(body): ApiJson<LabelBody>,
) -> Result<Response, AppError> {
    let task = TaskId(parse_id(&raw_id, "task")?);
    let (choice, response_ms, playback) = parse_label(&body)?;
    let idempotency_key = match headers.get("idempotency-key") {
        Some(v) => {
            let key = v
                .to_str()
                .ok()
                // `to_str` lets spaces and tabs through; a key is visible ASCII only.
                .filter(|k| (1..=128).contains(&k.len()) && k.bytes().all(|b| b.is_ascii_graphic()))
                .ok_or_else(|| {
                    AppError::BadRequest("Idempotency-Key must be 1-128 visible characters".into())
                })?;
            Some(key.to_string())
        }
        None => None,
    };
    if let Err(paused) = crowd::check_may_label(&caller) {
        // A retry of the label that paused its trainer (a gold answer) is the replay it is:
        // the client learns its label was stored. Anything new is refused.
        let replay = match &idempotency_key {
            Some(key) => state.store.task_labelled_with_key(caller.id, key).await?,
            None => None,
        };
        if replay != Some(task) {
            return Err(paused);
        }
    }
    let stored = state
        .store
        .store_label(&NewLabel {
            task,
            trainer: caller.id,
            choice,
            response_ms,
            idempotency_key,
            playback,
        })
        .await?;
    let (status, label_id) = match stored.outcome {
        LabelInsert::Inserted(id) => (StatusCode::CREATED, id),
        LabelInsert::Replayed(id) => (StatusCode::OK, id),
        LabelInsert::AlreadyLabelled => {
            return Err(AppError::AlreadyLabelled(format!(
                "you have already labelled task {task}"
            )))
        }
        LabelInsert::NoTask => return Err(AppError::NotFound(format!("no task with id {task}"))),
        LabelInsert::Full => {
            return Err(AppError::Conflict(format!(
            "task {task} already has all the labels it wants; ask /api/v1/tasks/next for another"
        )))
        }
        LabelInsert::Paused => {
            return Err(AppError::Conflict(format!(
                "task {task} was not handed to you and its experiment is paused; ask \
                 /api/v1/tasks/next when it runs"
            )))
        }
        // Stopped on an error, not closed: its researcher may resume it (`tasks/next` says
        // the same with a 204 and a reason).
        LabelInsert::Closed("failed") => {
            return Err(AppError::Conflict(format!(
                "task {task} was not handed to you and its experiment stopped on an error; ask \
                 /api/v1/tasks/next when its researcher has resumed it"
            )))
        }
        LabelInsert::Closed(status) => {
            return Err(AppError::Closed(format!(
                "task {task} was not handed to you and its experiment is {status}: it takes no \
                 more labels. Thank you!"
            )))
        }
        LabelInsert::QuotaMet(quota) => {
            return Err(AppError::Conflict(format!(
                "you have given the {quota} labels this study asks for, and task {task} was not \
                 handed to you; your completion code is on /done"
            )))
        }
        LabelInsert::BudgetMet(budget) => {
            return Err(AppError::Conflict(format!(
                "this experiment has all the {budget} labels it asks for (total_labels), and \
                 task {task} was not handed to you"
            )))
        }
        LabelInsert::KeyUsedWith(stored) => {
            let or_none = |v: Option<String>| v.unwrap_or_else(|| "none".to_string());
            return Err(AppError::Unprocessable(format!(
                "this Idempotency-Key was used for your label of task {task} with choice \
                 {choice:?}, response_ms {ms}, paused_ms {paused} and slowest_speed {speed}; \
                 a retry must send the same body, a new answer needs a new key (and a task is \
                 labelled once)",
                choice = stored.choice.as_str(),
                ms = or_none(stored.response_ms.map(|v| v.to_string())),
                paused = or_none(stored.playback.paused_ms.map(|v| v.to_string())),
                speed = or_none(stored.playback.slowest_speed.map(|v| v.to_string())),
            )));
        }
        LabelInsert::KeyUsedFor(first) => {
            return Err(AppError::Unprocessable(format!(
                "this Idempotency-Key was used for your label of task {first}; send a new key \
                 for each answer"
            )))
        }
    };
    // The writer read the task and the caller's counts in the label's own transaction.
    let row = stored
        .task
        .ok_or_else(|| AppError::NotFound(format!("no task with id {task}")))?;
    if status == StatusCode::CREATED {
        state.workers.wake(row.experiment_id);
    }
    let labels_by_you = stored.labels_overall;
    let progress = crowd::after_label(&state, &caller, &row, stored.labels_in_experiment).await?;
    Ok((
        status,
        Json(LabelReceipt {
            label_id,
            task_id: task,
            choice,
            labels_by_you,
            done_url: progress
                .completed
                .then(|| format!("/done?experiment={}", row.experiment_id)),
            progress,
        }),
    )
        .into_response())
}

#[derive(Debug, Serialize, ToSchema)]
struct TaskTruthJson {
    #[schema(value_type = i64)]
    task_id: TaskId,
    /// Null for a client's segment uploaded without its true rewards.
    left_return: Option<f64>,
    right_return: Option<f64>,
}

/// The hidden true returns of a task's two segments (admin only).
#[utoipa::path(get, path = "/api/v1/tasks/{id}/truth", tag = "admin",
    params(("id" = i64, Path, description = "Task id")),
    responses(
        (status = 200, description = "The true returns", body = TaskTruthJson),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such task", body = ErrorBody),
    ))]
async fn task_truth(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<TaskTruthJson>, AppError> {
    let task = TaskId(parse_id(&raw_id, "task")?);
    let truth = state
        .store
        .task_truth(task)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no task with id {task}")))?;
    Ok(Json(TaskTruthJson {
        task_id: task,
        left_return: truth.left_return,
        right_return: truth.right_return,
    }))
}

#[derive(Debug, Serialize, ToSchema)]
struct SegmentJson {
    #[schema(value_type = i64)]
    id: SegmentId,
    #[schema(value_type = i64)]
    experiment_id: ExperimentId,
    env: String,
    policy_version: i64,
    /// The episode's reset seed and the segment's first step in it (0 / 0 for a client's).
    env_seed: i64,
    start_step: i64,
    length: i64,
    /// Null for a client's segment uploaded without its true rewards.
    true_return: Option<f64>,
    /// The hidden reward of each step, if the segment kept them (a client's, if it sent them).
    #[schema(value_type = Option<Vec<f64>>)]
    true_rewards: Option<Value>,
    /// The observation each step's action was taken in, if the segment kept them (a simulated
    /// evaluative teacher judges the actions against an expert's).
    #[schema(value_type = Option<Vec<Vec<f64>>>)]
    observations: Option<Value>,
    /// Each step's action as stored: `[index]` for discrete actions, the vector otherwise.
    #[schema(value_type = Option<Vec<Vec<f64>>>)]
    actions: Option<Value>,
    clip_url: String,
}

/// A stored segment with its hidden true return and rewards, observations and actions (admin only).
#[utoipa::path(get, path = "/api/v1/segments/{id}", tag = "admin",
    params(("id" = i64, Path, description = "Segment id")),
    responses(
        (status = 200, description = "The segment", body = SegmentJson),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such segment", body = ErrorBody),
    ))]
async fn segment(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<SegmentJson>, AppError> {
    let id = SegmentId(parse_id(&raw_id, "segment")?);
    let row = state
        .store
        .segment(id)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no segment with id {id}")))?;
    let data: Value = serde_json::from_str(&row.data_json).unwrap_or(Value::Null);
    Ok(Json(SegmentJson {
        id: row.id,
        experiment_id: row.experiment_id,
        env: row.env_id,
        policy_version: row.policy_version,
        env_seed: row.env_seed,
        start_step: row.start_step,
        length: row.length,
        true_return: row.true_return,
        true_rewards: data.get("true_rewards").cloned(),
        observations: data.get("observations").cloned(),
        actions: data.get("actions").cloned(),
        clip_url: format!(
            "/clips/{}.{}",
            row.clip_key,
            player_ext(&serde_json::from_str(&row.clip_meta_json).unwrap_or(Value::Null))
        ),
    }))
}

/// The extension of a segment's player file from its clip layout: rendered clips and
/// uploaded filmstrips are PNGs; uploaded videos say their format.
fn player_ext(clip_meta: &Value) -> &'static str {
    match clip_meta.get("format").and_then(Value::as_str) {
        Some("webm") => "webm",
        Some("mp4") => "mp4",
        _ => "png",
    }
}

/// A HEAD of a route whose GET hands something out (and holds it for the caller): 405,
/// since axum would run the GET, and a link checker or an "exists?" probe must not take a
/// pair from everyone else for the lease's length.
pub(crate) fn refuse_head(method: &axum::http::Method) -> Option<Response> {
    if method != axum::http::Method::HEAD {
        return None;
    }
    let mut refused = (
        StatusCode::METHOD_NOT_ALLOWED,
        Json(serde_json::json!({"error": {
            "code": "method_not_allowed",
            "message": "HEAD would hand out a task as GET does: use GET",
        }})),
    )
        .into_response();
    refused.headers_mut().insert(
        axum::http::header::ALLOW,
        axum::http::HeaderValue::from_static("GET"),
    );
    Some(refused)
}

/// An experiment as the API shows it; the `admin` fields only to the admin.
#[derive(Debug, Serialize, ToSchema)]
pub struct ExperimentJson {
    #[schema(value_type = i64)]
    pub id: ExperimentId,
    pub name: String,
    pub env: String,
    #[schema(value_type = crate::store::ExperimentStatus)]
    pub status: &'static str,
    pub labels: i64,
    /// Good / bad presses given on `/watch` (0 for an experiment of pairs only); an
    /// evaluative experiment's `total_labels` counts these.
    pub presses: i64,
    pub tasks_open: i64,
    pub reward_model_version: i64,
    pub policy_version: i64,
    pub env_steps: i64,
    pub created_at_ms: i64,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false)]
    pub admin: Option<ExperimentAdminJson>,
}

/// What only the admin sees of an experiment: hidden true returns, the error, the config.
/// No field is required in the schema: flattened into `ExperimentJson`, the whole part is
/// absent for everyone else, and the document must still validate their answers.
#[derive(Debug, Serialize, ToSchema)]
pub struct ExperimentAdminJson {
    pub mean_true_return: Option<f64>,
    pub final_mean_true_return: Option<f64>,
    pub reward_accuracy: Option<f64>,
    pub reward_val_accuracy: Option<f64>,
    /// Agreement of the latest reward model with the true reward (built-in environments).
    pub reward_true_agreement: Option<f64>,
    /// r̂'s value of an episode of the latest PPO batch (beside `mean_true_return`, the
    /// reward-hacking alarm).
    pub rollout_predicted_return: Option<f64>,
    /// Labels in the last hour.
    #[schema(required = false)]
    pub labels_last_hour: i64,
    /// Tasks leased to trainers right now.
    #[schema(required = false)]
    pub leases_out: i64,
    /// The labels by answer.
    #[schema(required = false)]
    pub labels_by_choice: crate::store::ChoiceCounts,
    pub error: Option<String>,
    /// What the experiment's worker is doing or waiting for; absent when no worker runs
    /// (paused, finished, failed).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false)]
    pub worker: Option<WorkerStatus>,
    #[schema(value_type = crate::config::ExperimentConfig, required = false)]
    pub config: Value,
}

pub(super) async fn experiment_json(
    state: &AppState,
    row: &ExperimentRow,
    admin: bool,
) -> Result<ExperimentJson, AppError> {
    let labels = state.store.count_labels(row.id).await?;
    let presses = state.store.count_presses(row.id).await?;
    let queued = state.store.count_open_tasks(row.id).await?;
    let admin = if admin {
        let metric = |name: &'static str| async move {
            state
                .store
                .latest_metric(row.id, name)
                .await
                .map(|m| m.map(|p| p.value))
        };
        Some(ExperimentAdminJson {
            mean_true_return: metric("mean_true_return").await?,
            final_mean_true_return: metric("final_mean_true_return").await?,
            reward_accuracy: metric("reward_accuracy").await?,
            reward_val_accuracy: metric("reward_val_accuracy").await?,
            reward_true_agreement: metric("reward_true_agreement").await?,
            rollout_predicted_return: metric("rollout_predicted_return").await?,
            labels_last_hour: state
                .store
                .count_labels_since(row.id, crate::store::now_ms() - 3_600_000)
                .await?,
            leases_out: state
                .store
                .count_live_leases(row.id, crate::store::now_ms())
                .await?,
            labels_by_choice: state.store.count_labels_by_choice(row.id).await?,
            error: row.error.clone(),
            worker: state.workers.status(row.id),
            config: serde_json::from_str(&row.config_json).unwrap_or(Value::Null),
        })
    } else {
        None
    };
    Ok(ExperimentJson {
        id: row.id,
        name: row.name.clone(),
        env: row.env_id.clone(),
        status: row.status.as_str(),
        labels,
        presses,
        tasks_open: queued,
        reward_model_version: row.reward_model_version,
        policy_version: row.policy_version,
        env_steps: row.env_steps,
        created_at_ms: row.created_at,
        admin,
    })
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ExperimentList {
    pub experiments: Vec<ExperimentJson>,
}

/// All experiments; the admin also sees their hidden true returns and configs.
#[utoipa::path(get, path = "/api/v1/experiments", tag = "public",
    responses(
        (status = 200, description = "All experiments, oldest first", body = ExperimentList),
        (status = 401, description = "An unknown token", body = ErrorBody),
    ))]
async fn list_experiments(
    State(state): State<AppState>,
    viewer: Viewer,
) -> Result<Json<ExperimentList>, AppError> {
    // Anyone may list them; a client token sees its own experiment as the admin does.
    let mut experiments = Vec::new();
    for row in state.store.list_experiments().await? {
        let admin = viewer.sees_all_of(row.id);
        experiments.push(experiment_json(&state, &row, admin).await?);
    }
    Ok(Json(ExperimentList { experiments }))
}

/// One experiment; the admin (and a client token, of its own) also sees its hidden true
/// returns, config and worker.
#[utoipa::path(get, path = "/api/v1/experiments/{id}", tag = "public",
    params(("id" = i64, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "The experiment", body = ExperimentJson),
        (status = 401, description = "An unknown token", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
    ))]
async fn show_experiment(
    State(state): State<AppState>,
    viewer: Viewer,
    Path(raw_id): Path<String>,
) -> Result<Json<ExperimentJson>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    let row = state.experiment_or_404(id).await?;
    Ok(Json(
        experiment_json(&state, &row, viewer.sees_all_of(id)).await?,
    ))
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct NewTrainerBody {
    /// 1-80 characters, no control or invisible ones.
    #[schema(min_length = 1, max_length = 80)]
    display_name: String,
}

#[derive(Debug, Serialize, ToSchema)]
struct NewTrainerJson {
    #[schema(value_type = i64)]
    id: TrainerId,
    display_name: String,
    /// The trainer's bearer token, shown this once (stored hashed).
    token: String,
}

/// Makes a trainer identity for a client program (e.g. a simulated teacher); returns its token.
#[utoipa::path(post, path = "/api/v1/trainers", tag = "admin",
    request_body = NewTrainerBody,
    responses(
        (status = 201, description = "Created", body = NewTrainerJson),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 415, description = "Not application/json", body = ErrorBody),
        (status = 422, description = "A bad display name", body = ErrorBody),
    ))]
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
    if let Some(c) = crate::domain::unseen_character(name) {
        return Err(AppError::Unprocessable(
            crate::domain::unseen_character_message("display_name", c),
        ));
    }
    let token = new_token();
    let id = state
        .store
        .create_trainer(name, Role::Trainer, &hash_token(&token))
        .await?;
    Ok((
        StatusCode::CREATED,
        Json(NewTrainerJson {
            id,
            display_name: name.to_string(),
            token,
        }),
    )
        .into_response())
}

#[derive(Debug, Serialize, ToSchema)]
struct MeJson {
    #[schema(value_type = i64)]
    id: TrainerId,
    role: Role,
    /// `active`, or `paused` (by the admin or the gold-accuracy rule): no tasks are handed
    /// out and labels are refused until resumed.
    status: TrainerStatus,
    labels: i64,
}

/// Who the caller is and how many labels they have given.
#[utoipa::path(get, path = "/api/v1/me", tag = "trainer",
    responses(
        (status = 200, description = "The caller", body = MeJson),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
    ))]
async fn me(State(state): State<AppState>, caller: Caller) -> Result<Json<MeJson>, AppError> {
    let labels = state.store.count_labels_by_trainer(caller.id).await?;
    Ok(Json(MeJson {
        id: caller.id,
        role: caller.role,
        status: caller.status,
        labels,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::extract::{FromRequest, Request};
    use proptest::prelude::*;

    /// What POST /api/v1/tasks/{id}/label makes of a body: the extractor, then the fields.
    fn label_from(bytes: Vec<u8>) -> Result<(Choice, Option<i64>, Playback), AppError> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("runtime");
        let request = Request::post("/api/v1/tasks/1/label")
            .header("content-type", "application/json")
            .body(axum::body::Body::from(bytes))
            .expect("request");
        let ApiJson(body) = runtime.block_on(ApiJson::<LabelBody>::from_request(request, &()))?;
        parse_label(&body)
    }

    fn assert_clear_4xx(result: Result<(Choice, Option<i64>, Playback), AppError>) {
        if let Err(e) = result {
            let status = e.status_code();
            assert!(status.is_client_error(), "{status}: {e}");
            assert!(
                !e.to_string().trim().is_empty(),
                "{status} without a message"
            );
        }
    }

    fn json_value() -> impl Strategy<Value = Value> {
        let leaf = prop_oneof![
            Just(Value::Null),
            any::<bool>().prop_map(Value::from),
            any::<i64>().prop_map(Value::from),
            any::<f64>().prop_map(Value::from),
            "[a-z_]{0,12}".prop_map(Value::from),
            any::<String>().prop_map(Value::from),
        ];
        leaf.prop_recursive(3, 16, 4, |inner| {
            prop_oneof![
                prop::collection::vec(inner.clone(), 0..4).prop_map(Value::from),
                prop::collection::btree_map(
                    prop_oneof![
                        Just("choice".to_string()),
                        Just("response_ms".to_string()),
                        "[a-z]{1,8}"
                    ],
                    inner,
                    0..4
                )
                .prop_map(|m| Value::Object(m.into_iter().collect())),
            ]
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

        #[test]
        fn arbitrary_bytes_are_a_label_or_a_clear_4xx(bytes in prop::collection::vec(any::<u8>(), 0..256)) {
            assert_clear_4xx(label_from(bytes));
        }

        #[test]
        fn arbitrary_json_is_a_label_or_a_clear_4xx(value in json_value()) {
            assert_clear_4xx(label_from(value.to_string().into_bytes()));
        }

        #[test]
        fn valid_labels_round_trip(
            choice in prop::sample::select(vec!["left", "right", "equal", "cant_tell"]),
            response_ms in prop::option::of(0..=MAX_RESPONSE_MS),
        ) {
            let mut body = serde_json::json!({"choice": choice});
            if let Some(ms) = response_ms {
                body["response_ms"] = ms.into();
            }
            let (parsed, ms, _) = label_from(body.to_string().into_bytes()).expect("a valid label");
            prop_assert_eq!(parsed.as_str(), choice);
            prop_assert_eq!(ms, response_ms);
        }

        #[test]
        fn playback_is_read_and_out_of_range_is_422(
            paused_ms in prop::option::of(-10i64..=MAX_RESPONSE_MS + 10),
            speed in prop::option::of(-1.0f64..20.0),
        ) {
            let mut body = serde_json::json!({"choice": "left"});
            if let Some(ms) = paused_ms {
                body["paused_ms"] = ms.into();
            }
            if let Some(speed) = speed {
                body["slowest_speed"] = speed.into();
            }
            let valid = paused_ms.is_none_or(|ms| (0..=MAX_RESPONSE_MS).contains(&ms))
                && speed.is_none_or(|s| s > 0.0 && s <= 16.0);
            match label_from(body.to_string().into_bytes()) {
                Ok((_, _, playback)) => {
                    prop_assert!(valid, "{body} was taken");
                    prop_assert_eq!(playback.paused_ms, paused_ms);
                    // serde_json parses a float to within a unit in the last place.
                    let read = playback.slowest_speed.zip(speed).map(|(a, b)| (a - b).abs() <= 1e-12 * b);
                    prop_assert!(read.unwrap_or(playback.slowest_speed.is_none() && speed.is_none()));
                }
                Err(e) => {
                    prop_assert!(!valid, "{body}: {e}");
                    prop_assert_eq!(e.status_code().as_u16(), 422);
                }
            }
        }

        #[test]
        fn response_times_out_of_range_are_422(ms in prop_oneof![i64::MIN..0, (MAX_RESPONSE_MS + 1)..=i64::MAX]) {
            let body = serde_json::json!({"choice": "left", "response_ms": ms});
            let e = label_from(body.to_string().into_bytes()).unwrap_err();
            prop_assert_eq!(e.status_code(), StatusCode::UNPROCESSABLE_ENTITY);
            prop_assert!(e.to_string().contains("response_ms"));
        }
    }
}
