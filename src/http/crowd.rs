//! The crowd rules around a label: which experiment a trainer works in, gold mixing, skips, quotas and completion, and pausing unreliable trainers.

use super::openapi::ErrorBody;
use super::{ApiJson, AppError, AppState, Caller, ExperimentClient, EXTERNAL_ENV};
use crate::config::{ExperimentConfig, FeedbackMode};
use crate::domain::{Choice, ExperimentId, TaskId, TrainerId};
use crate::store::{
    ChangedBy, CompletedBy, ExperimentRow, ExperimentStatus, Lease, LeaseRequest, Standing,
    StatusChange, TaskRow, TrainerStatus,
};
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use rand::Rng;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(skip_task))
        .routes(routes!(mark_gold))
        .routes(routes!(withdraw_task))
}

/// The experiment's settings, or the defaults if its JSON is unreadable (never a 500 for a
/// trainer because of an admin's old config).
///
/// Parsed once per distinct config text: every task handed out and every label reads it.
pub fn experiment_config(row: &ExperimentRow) -> ExperimentConfig {
    use std::collections::HashMap;
    use std::hash::{Hash, Hasher};
    use std::sync::{Mutex, OnceLock};
    /// Distinct configs kept parsed before the memo is emptied (bounds memory).
    const KEPT: usize = 256;
    static PARSED: OnceLock<Mutex<HashMap<(i64, u64), ExperimentConfig>>> = OnceLock::new();
    let mut hasher = std::collections::hash_map::DefaultHasher::new();
    row.config_json.hash(&mut hasher);
    let key = (row.id.0, hasher.finish());
    let memo = PARSED.get_or_init(|| Mutex::new(HashMap::new()));
    if let Some(config) = memo.lock().ok().and_then(|m| m.get(&key).cloned()) {
        return config;
    }
    let config: ExperimentConfig = serde_json::from_str(&row.config_json).unwrap_or_else(|e| {
        tracing::warn!(experiment = %row.id, error = %e, "unreadable experiment config; using defaults");
        ExperimentConfig::default()
    });
    if let Ok(mut m) = memo.lock() {
        if m.len() >= KEPT {
            m.clear();
        }
        m.insert(key, config.clone());
    }
    config
}

/// Where a trainer stands in one experiment.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Progress {
    #[schema(value_type = i64)]
    pub experiment_id: ExperimentId,
    /// Labels this trainer gave in this experiment.
    pub labels: i64,
    #[schema(value_type = Option<i64>)]
    pub quota: Option<usize>,
    /// Seconds of the experiment's clips this trainer watched on /watch (counted only when
    /// the experiment has a `watch_quota_seconds`; else 0).
    pub watched_seconds: f64,
    pub watch_quota_seconds: Option<f64>,
    /// Every quota the experiment sets is met: the completion code is on /done.
    pub completed: bool,
}

impl Progress {
    /// The pair labels asked of this trainer are in: no more pairs are handed to them.
    pub fn labels_met(&self) -> bool {
        self.quota.is_some_and(|q| self.labels >= q as i64)
    }

    /// The watching asked of this trainer is done: no more clips are handed to them.
    pub fn watching_met(&self) -> bool {
        self.watch_quota_seconds
            .is_some_and(|q| self.watched_seconds >= q)
    }
}

/// What `GET next` found for a trainer.
pub enum HandOut {
    Task(TaskRow),
    /// Nothing to do right now (all tasks labelled, leased by others, or none queued);
    /// with why, when it is known to last a while (the experiment is paused).
    Nothing(Option<String>),
    /// This trainer met the experiment's quota: send them to /done.
    QuotaMet(Progress),
}

/// The experiment a trainer works in when the request names none: the one they joined
/// last. `None` for trainers who never joined one (e.g. anonymous visitors of `/label` and
/// API clients): they work across the running experiments that are not studies (no
/// instructions, quota or completion code: those are for the people who join them).
pub async fn scope(
    state: &AppState,
    trainer: TrainerId,
    asked: Option<ExperimentId>,
) -> Result<Option<ExperimentId>, AppError> {
    if asked.is_some() {
        return Ok(asked);
    }
    Ok(state
        .store
        .enrolments_of(trainer)
        .await?
        .first()
        .map(|e| e.experiment_id))
}

fn refuse_paused(caller: &Caller) -> Result<(), AppError> {
    if caller.status == TrainerStatus::Paused {
        return Err(AppError::Forbidden(
            "your trainer account is paused, so no more tasks are handed to you; \
             thank you for your work so far"
                .into(),
        ));
    }
    Ok(())
}

pub async fn progress(
    state: &AppState,
    trainer: TrainerId,
    experiment: &ExperimentRow,
) -> Result<Progress, AppError> {
    let config = experiment_config(experiment);
    let (labels, watched) = if config.watch_quota_seconds.is_some() {
        let standing = state.store.standing(trainer, experiment.id).await?;
        (standing.labels, standing.watched_seconds)
    } else {
        let labels = state
            .store
            .count_labels_in_experiment_by(trainer, experiment.id)
            .await?;
        (labels, 0.0)
    };
    Ok(progress_at(experiment.id, &config, labels, watched))
}

/// Seconds `trainer` watched of the experiment's clips, read only if a watch quota needs it.
async fn watched_seconds(
    state: &AppState,
    trainer: TrainerId,
    experiment: ExperimentId,
    config: &ExperimentConfig,
) -> Result<f64, AppError> {
    if config.watch_quota_seconds.is_none() {
        return Ok(0.0);
    }
    Ok(state
        .store
        .standing(trainer, experiment)
        .await?
        .watched_seconds)
}

/// Where a trainer with `labels` labels and `watched` seconds watched in an experiment with
/// `config` stands: completed once every quota it sets is met (none set: never).
fn progress_at(
    experiment: ExperimentId,
    config: &ExperimentConfig,
    labels: i64,
    watched: f64,
) -> Progress {
    let mut progress = Progress {
        experiment_id: experiment,
        labels,
        quota: config.quota,
        watched_seconds: watched,
        watch_quota_seconds: config.watch_quota_seconds,
        completed: false,
    };
    progress.completed = (progress.quota.is_some() || progress.watch_quota_seconds.is_some())
        && (progress.quota.is_none() || progress.labels_met())
        && (progress.watch_quota_seconds.is_none() || progress.watching_met());
    progress
}

/// Records that `caller` completed experiment `row` (enrolling them first: an API trainer
/// who never joined still gets a record of completion).
pub async fn record_completion(
    state: &AppState,
    caller: &Caller,
    row: &ExperimentRow,
    by: CompletedBy,
) -> Result<(), AppError> {
    state
        .store
        .enrol(caller.id, row.id, &Default::default())
        .await?;
    state.store.mark_completed(caller.id, row.id, by).await?;
    Ok(())
}

/// Why experiment `row` will never again take the work its participants are asked for,
/// as a participant reads it; `None` while it may. Finished, or its `total_labels` in:
/// pair labels (presses, for an experiment of presses alone) — with both kinds, a pair
/// quota can no longer be met once the pairs are in. A failed experiment is not closed:
/// its researcher may resume it. `tasks/next` and `watch/next` answer 409 `closed` for the
/// same reasons.
pub async fn study_closed(
    state: &AppState,
    row: &ExperimentRow,
) -> Result<Option<&'static str>, AppError> {
    if row.status == ExperimentStatus::Finished {
        return Ok(Some("The study has ended"));
    }
    if label_budget_met(state, row, &experiment_config(row)).await? {
        return Ok(Some("The study has all the answers it needs"));
    }
    Ok(None)
}

/// True once an experiment has its `total_labels`: pair labels, or presses for one of
/// presses alone.
async fn label_budget_met(
    state: &AppState,
    row: &ExperimentRow,
    config: &ExperimentConfig,
) -> Result<bool, AppError> {
    let Some(total) = config.total_labels else {
        return Ok(false);
    };
    let done = if config.feedback == FeedbackMode::Evaluative {
        state.store.count_presses(row.id).await?
    } else {
        state.store.count_labels(row.id).await?
    };
    Ok(done >= total as i64)
}

/// A client's experiment has no worker to finish it: once its `total_labels` are in it
/// reads `finished`, as a built-in one does when its worker is done (a raised budget
/// reopens it, PATCH). Called after its labels or presses are stored and its settings
/// change, on resume and at start-up, with the caller's read of it (`row`); true if it
/// finished it.
pub async fn finish_external_at_budget(
    state: &AppState,
    row: &ExperimentRow,
) -> Result<bool, AppError> {
    if row.env_id != EXTERNAL_ENV || row.status != ExperimentStatus::Running {
        return Ok(false);
    }
    if !label_budget_met(state, row, &experiment_config(row)).await? {
        return Ok(false);
    }
    // Again under the lock a settings change holds: a budget raised meanwhile stands.
    let id = row.id;
    let _lifecycle = state.workers.lifecycle(id).await;
    let row = state.experiment_or_404(id).await?;
    if row.status != ExperimentStatus::Running
        || !label_budget_met(state, &row, &experiment_config(&row)).await?
    {
        return Ok(false);
    }
    state
        .store
        .set_experiment_status(id, ExperimentStatus::Finished, None)
        .await?;
    tracing::info!(experiment = %id, "the client's experiment has all its labels: finished");
    Ok(true)
}

/// After a watch report of `caller` on experiment `row`, with where they stand once it is
/// stored (`None`: read it now): with a watch quota, their progress (marking completion
/// once every quota is met); without one, `None`.
pub async fn after_watching(
    state: &AppState,
    caller: &Caller,
    row: &ExperimentRow,
    standing: Option<Standing>,
) -> Result<Option<Progress>, AppError> {
    let config = experiment_config(row);
    if config.watch_quota_seconds.is_none() {
        return Ok(None);
    }
    let standing = match standing {
        Some(standing) => standing,
        None => state.store.standing(caller.id, row.id).await?,
    };
    let progress = progress_at(row.id, &config, standing.labels, standing.watched_seconds);
    if progress.completed {
        record_completion(state, caller, row, CompletedBy::Quota).await?;
    }
    Ok(Some(progress))
}

/// Leases the next task: gold mixed in at the experiment's rate, none once the quota is met.
pub async fn hand_out(
    state: &AppState,
    caller: &Caller,
    asked: Option<ExperimentId>,
    exclude: &[TaskId],
    tab: Option<&str>,
) -> Result<HandOut, AppError> {
    refuse_paused(caller)?;
    let experiment = scope(state, caller.id, asked).await?;
    let mut gold_rate = 0.0;
    let mut quota = None;
    let mut config = None;
    if let Some(id) = experiment {
        let row = state.experiment_or_404(id).await?;
        let parsed = experiment_config(&row);
        gold_rate = parsed.gold_rate;
        quota = parsed.quota.map(|q| q as i64);
        config = Some(parsed);
    }
    let prefer_gold = gold_rate > 0.0 && rand::thread_rng().gen_bool(gold_rate.clamp(0.0, 1.0));
    let ttl_ms = (state.config.lease_ttl_secs * 1000) as i64;
    // The quota check and the lease are one job of the writer: no count query on the pool.
    let lease = state
        .store
        .lease_task(LeaseRequest {
            trainer: caller.id,
            experiment,
            exclude: exclude.to_vec(),
            prefer_gold,
            ttl_ms,
            quota,
            tab: tab.map(str::to_string),
        })
        .await?;
    match (lease, experiment, config) {
        (Lease::Task(task), _, _) => Ok(HandOut::Task(task)),
        (Lease::QuotaMet { labels }, Some(id), Some(config)) => {
            let watched = watched_seconds(state, caller.id, id, &config).await?;
            Ok(HandOut::QuotaMet(progress_at(id, &config, labels, watched)))
        }
        (Lease::Nothing | Lease::QuotaMet { .. }, experiment, _) => {
            Ok(HandOut::Nothing(why_no_pair(state, experiment).await?))
        }
    }
}

/// Whether an experiment may still hand out pairs.
enum PairOutlook {
    /// Pairs come as its worker queues them.
    Open,
    /// None until its researcher resumes it.
    Paused(String),
    /// None until the presses that come first are in (`evaluative.presses_first`).
    AwaitingPresses(String),
    /// None ever again, and why.
    Closed(String),
}

/// Why an external experiment has no pair for a trainer right now.
const CLIENT_PAIRS_AWAITED: &str =
    "No pair right now: this study's clips come from the researcher's own program as it runs";

/// With nothing to hand out: a 409 saying why if no pair will ever come (the experiment
/// finished, failed, has all its labels, or takes presses only; with no experiment named:
/// every experiment is so), instead of a 204 that keeps a trainer waiting for ever; while
/// pairs may come, `None`, or why they wait if the experiment (every one open) is paused.
async fn why_no_pair(
    state: &AppState,
    experiment: Option<ExperimentId>,
) -> Result<Option<String>, AppError> {
    let rows = match experiment {
        Some(id) => vec![state.experiment_or_404(id).await?],
        None => state.store.list_experiments().await?,
    };
    let (mut paused, mut closed) = (Vec::new(), Vec::with_capacity(rows.len()));
    // Why pairs wait, for a while: paused, or presses first.
    let mut waits = Vec::new();
    for row in &rows {
        match pair_outlook(state, row).await? {
            // A client's pairs come when its program uploads or queues them.
            PairOutlook::Open if experiment.is_some() && row.env_id == EXTERNAL_ENV => {
                return Ok(Some(CLIENT_PAIRS_AWAITED.into()))
            }
            PairOutlook::Open => return Ok(None),
            PairOutlook::Paused(why) => paused.push(why),
            PairOutlook::AwaitingPresses(why) => waits.push(why),
            PairOutlook::Closed(why) => closed.push(why),
        }
    }
    if !paused.is_empty() {
        waits.push(format!(
            "{}; pairs come again when it resumes",
            paused.join("; ")
        ));
    }
    if !waits.is_empty() {
        return Ok(Some(waits.join("; ")));
    }
    match (experiment, closed.as_slice()) {
        (_, []) => Ok(None),
        (Some(_), [reason]) => Err(AppError::Closed(format!("{reason}. Thank you!"))),
        _ => Err(AppError::Closed(format!(
            "no experiment asks for comparisons of pairs any more ({}). Thank you!",
            closed.join("; ")
        ))),
    }
}

async fn pair_outlook(state: &AppState, row: &ExperimentRow) -> Result<PairOutlook, AppError> {
    let id = row.id.0;
    match row.status {
        ExperimentStatus::Finished => {
            let config = experiment_config(row);
            return Ok(PairOutlook::Closed(match config.total_labels {
                Some(total) if label_budget_met(state, row, &config).await? => format!(
                    "experiment {id} is finished: it has all the {total} {} it asks for",
                    if config.feedback == FeedbackMode::Evaluative {
                        "presses"
                    } else {
                        "labels"
                    }
                ),
                _ => format!("experiment {id} is finished: it takes no more labels"),
            }));
        }
        // Its researcher may resume it from its checkpoint: a wait, as a pause is, not
        // "never" (trainers sent to /done would be completed by a passing failure).
        ExperimentStatus::Failed => {
            return Ok(PairOutlook::Paused(format!(
                "experiment {id} has stopped on an error, which its researcher may fix"
            )))
        }
        ExperimentStatus::Running | ExperimentStatus::Paused => {}
    }
    let config = experiment_config(row);
    if !config.feedback.wants_pairs() {
        return Ok(PairOutlook::Closed(format!(
            "experiment {id} asks for good / bad presses on /watch, not comparisons of pairs"
        )));
    }
    if let Some(total) = config.total_labels {
        let labels = state.store.count_labels(row.id).await?;
        if labels >= total as i64 {
            return Ok(PairOutlook::Closed(format!(
                "experiment {id} has all the {total} labels it asks for"
            )));
        }
    }
    if row.status == ExperimentStatus::Paused {
        return Ok(PairOutlook::Paused(format!(
            "experiment {id} is paused by its researcher"
        )));
    }
    // Without a running count: a client logs the reason each time it changes.
    if awaiting_first_presses(state, row.id, &config).await? {
        let first = config.evaluative.presses_first.unwrap_or(0);
        return Ok(PairOutlook::AwaitingPresses(format!(
            "experiment {id} takes {first} good / bad presses on /watch before its first pairs"
        )));
    }
    Ok(PairOutlook::Open)
}

/// True while an experiment of both kinds still waits for the presses that come first
/// (`evaluative.presses_first`): until then it queues no pairs, so trainers go to /watch.
pub async fn awaiting_first_presses(
    state: &AppState,
    id: ExperimentId,
    config: &ExperimentConfig,
) -> Result<bool, AppError> {
    Ok(match config.evaluative.presses_first {
        Some(first) if config.feedback == FeedbackMode::Both => {
            (state.store.count_presses(id).await? as usize) < first
        }
        _ => false,
    })
}

/// Refuses labels from paused trainers (before anything is written).
pub fn check_may_label(caller: &Caller) -> Result<(), AppError> {
    refuse_paused(caller)
}

/// After a label is stored: the trainer's progress from their `in_experiment` labels
/// (marking completion at the quota) and, for a gold answer, the pause rule.
pub async fn after_label(
    state: &AppState,
    caller: &Caller,
    task: &TaskRow,
    in_experiment: i64,
) -> Result<Progress, AppError> {
    let row = state.experiment_or_404(task.experiment_id).await?;
    let config = experiment_config(&row);
    if row.env_id == EXTERNAL_ENV && config.total_labels.is_some() {
        finish_external_at_budget(state, &row).await?;
    }
    let watched = watched_seconds(state, caller.id, row.id, &config).await?;
    let progress = progress_at(row.id, &config, in_experiment, watched);
    if progress.completed {
        record_completion(state, caller, &row, CompletedBy::Quota).await?;
    }
    if let Some(threshold) = config.pause_below_gold_accuracy {
        if state.store.gold_answer(task.id).await?.is_some() {
            let (answered, correct) = state.store.gold_record(caller.id, row.id).await?;
            if answered >= config.min_gold_labels as i64
                && (correct as f64) < threshold * answered as f64
            {
                let reason = format!(
                    "gold accuracy {correct}/{answered} below {:.0} % in experiment {}",
                    threshold * 100.0,
                    row.id
                );
                tracing::info!(trainer = %caller.id, %reason, "trainer paused by the quality rule");
                state
                    .store
                    .set_trainer_status(&StatusChange {
                        trainer: caller.id,
                        status: TrainerStatus::Paused,
                        reason: Some(&reason),
                        by: ChangedBy::QualityRule,
                        experiment: Some(row.id),
                    })
                    .await?;
            }
        }
    }
    Ok(progress)
}

fn task_id(raw: &str) -> Result<TaskId, AppError> {
    super::api::parse_id(raw, "task").map(TaskId)
}

#[derive(Debug, Serialize, ToSchema)]
struct Skipped {
    task_id: i64,
    skipped: bool,
}

#[utoipa::path(post, path = "/api/v1/tasks/{id}/skip", tag = "trainer",
    params(("id" = i64, Path, description = "Task id")),
    responses(
        (status = 200, description = "The lease is given back; the task comes back to the caller only after every other one", body = Skipped),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 404, description = "No such task", body = ErrorBody),
    ))]
async fn skip_task(
    State(state): State<AppState>,
    caller: Caller,
    Path(raw_id): Path<String>,
) -> Result<Response, AppError> {
    let task = task_id(&raw_id)?;
    if !state.store.skip_task(caller.id, task).await? {
        return Err(AppError::NotFound(format!("no task with id {task}")));
    }
    Ok((
        StatusCode::OK,
        Json(Skipped {
            task_id: task.0,
            skipped: true,
        }),
    )
        .into_response())
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct GoldBody {
    /// The known answer; null makes the task plain again.
    #[schema(value_type = Option<GoldAnswer>)]
    answer: Option<String>,
}

/// A gold pair's known answer: a clear one, so never `cant_tell`.
#[derive(Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
#[allow(dead_code)]
enum GoldAnswer {
    Left,
    Right,
    Equal,
}

#[derive(Debug, Serialize, ToSchema)]
struct GoldMarked {
    task_id: i64,
    /// The known answer, or null for a plain task.
    #[schema(value_type = Option<GoldAnswer>)]
    gold_answer: Option<String>,
}

#[utoipa::path(post, path = "/api/v1/tasks/{id}/gold", tag = "client",
    params(("id" = i64, Path, description = "Task id")),
    request_body = GoldBody,
    responses(
        (status = 200, description = "The task is gold (shown to every trainer once) or plain again", body = GoldMarked),
        (status = 403, description = "Neither the admin token nor a client token of this experiment", body = ErrorBody),
        (status = 404, description = "No such task", body = ErrorBody),
        (status = 422, description = "An answer other than left, right or equal", body = ErrorBody),
    ))]
async fn mark_gold(
    State(state): State<AppState>,
    client: ExperimentClient,
    Path(raw_id): Path<String>,
    ApiJson(body): ApiJson<GoldBody>,
) -> Result<Json<GoldMarked>, AppError> {
    let task = task_id(&raw_id)?;
    client_may_act_on_task(&state, client, task).await?;
    let answer = match body.answer.as_deref() {
        None => None,
        Some(raw) => match Choice::parse(raw) {
            Ok(Choice::CantTell) | Err(_) => {
                return Err(AppError::Unprocessable(format!(
                    "a gold answer must be \"left\", \"right\" or \"equal\" (or null to \
                     make the pair ordinary again); got {raw:?}"
                )))
            }
            Ok(choice) => Some(choice),
        },
    };
    if !state.store.set_task_gold(task, answer).await? {
        return Err(AppError::NotFound(format!("no task with id {task}")));
    }
    Ok(Json(GoldMarked {
        task_id: task.0,
        gold_answer: answer.map(|a| a.as_str().to_string()),
    }))
}

/// A 404 if there is no such task, a 403 if it is not of the client token's experiment.
async fn client_may_act_on_task(
    state: &AppState,
    client: ExperimentClient,
    task: TaskId,
) -> Result<(), AppError> {
    let experiment = state
        .store
        .task_experiment(task)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no task with id {task}")))?;
    client.may_act_on(experiment)
}

#[derive(Debug, Serialize, ToSchema)]
struct Withdrawn {
    task_id: i64,
    /// The labels it has: it gets no more, except from a trainer who held it already.
    labels: i64,
}

/// Withdraws a queued pair: trainers are no longer handed it (e.g. a client's pair made
/// stale by a newer policy). Labels it has are kept, and a trainer who holds it may still
/// answer. Withdrawing it again changes nothing.
#[utoipa::path(post, path = "/api/v1/tasks/{id}/withdraw", tag = "client",
    params(("id" = i64, Path, description = "Task id")),
    responses(
        (status = 200, description = "No trainer is handed it any more", body = Withdrawn),
        (status = 403, description = "Neither the admin token nor a client token of this experiment", body = ErrorBody),
        (status = 404, description = "No such task", body = ErrorBody),
    ))]
async fn withdraw_task(
    State(state): State<AppState>,
    client: ExperimentClient,
    Path(raw_id): Path<String>,
) -> Result<Json<Withdrawn>, AppError> {
    let task = task_id(&raw_id)?;
    client_may_act_on_task(&state, client, task).await?;
    let labels = state
        .store
        .withdraw_task(task)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no task with id {task}")))?;
    tracing::info!(%task, labels, "task withdrawn");
    Ok(Json(Withdrawn {
        task_id: task.0,
        labels,
    }))
}
