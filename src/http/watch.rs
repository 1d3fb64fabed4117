//! REST API v1 for evaluative feedback: the next clip to watch, the good / bad presses given while it plays, and their admin export.

use super::api::parse_id;
use super::crowd::{self, experiment_config};
use super::openapi::ErrorBody;
use super::{ApiJson, AppError, AppState, Caller, ExperimentClient};
use crate::config::{ExperimentConfig, FeedbackMode, FeedbackWord};
use crate::domain::{ExperimentId, SegmentId, TrainerId, WatchClipId};
use crate::store::{ExperimentRow, ExperimentStatus, NewPress, PressRow, WatchClipRow};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::{HashMap, HashSet};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(next_clip))
        .routes(routes!(submit_presses))
        .routes(routes!(list_presses))
}

/// Most presses one batch may carry (a page flushes every second, so far fewer in practice).
pub const MAX_PRESSES_PER_BATCH: usize = 500;
/// Range of the frames per second a trainer can be shown (slowed down or sped up).
const DISPLAY_FPS_RANGE: std::ops::RangeInclusive<f64> = 0.1..=240.0;
/// Longest client event id.
const MAX_EVENT_ID: usize = 64;

/// The experiment a trainer watches: the one asked for, else the one they joined last,
/// else the newest running experiment that takes presses.
pub async fn watch_experiment(
    state: &AppState,
    trainer: TrainerId,
    asked: Option<ExperimentId>,
) -> Result<ExperimentRow, AppError> {
    if let Some(id) = crowd::scope(state, trainer, asked).await? {
        return state.experiment_or_404(id).await;
    }
    state
        .store
        .list_experiments()
        .await?
        .into_iter()
        .rev()
        .find(|row| {
            row.status == ExperimentStatus::Running
                && experiment_config(row).feedback.wants_presses()
        })
        .ok_or_else(|| {
            AppError::NotFound(
                "no running experiment takes good / bad presses; name one with ?experiment=ID"
                    .into(),
            )
        })
}

/// Refuses an experiment that does not ask for presses, naming what it asks for instead.
pub fn check_takes_presses(row: &ExperimentRow, config: &ExperimentConfig) -> Result<(), AppError> {
    if config.feedback.wants_presses() {
        return Ok(());
    }
    // For good (feedback is fixed at creation): `closed`, so a client stops asking.
    Err(AppError::Closed(format!(
        "experiment {} asks for comparisons of pairs (feedback \"{}\"), not good / bad presses; \
         ask /api/v1/tasks/next for its tasks",
        row.id,
        config.feedback.as_str()
    )))
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct NextClipQuery {
    /// The experiment to watch; left out: the one the caller joined last.
    #[param(value_type = Option<i64>, minimum = 1)]
    experiment: Option<String>,
    /// Comma-separated clip ids not to be handed (e.g. the one the page is playing); at most 20.
    #[param(value_type = Option<Vec<i64>>, style = Form, explode = false, max_items = 20)]
    exclude: Option<String>,
}

/// One segment of a watch clip: its filmstrip and where its frames sit in the clip.
#[derive(Debug, Serialize, ToSchema)]
pub struct WatchSegmentJson {
    #[schema(value_type = i64)]
    pub segment_id: SegmentId,
    /// The filmstrip PNG (all its frames tiled in a grid).
    pub clip_url: String,
    pub frames: u64,
    /// Global index (within the clip) of this segment's first frame.
    pub first_frame: u64,
    pub width: u64,
    pub height: u64,
    pub columns: u64,
    pub rows: u64,
}

/// A word the trainer can press, its key and the value it stands for.
#[derive(Debug, Serialize, ToSchema)]
pub struct WordJson {
    #[schema(example = "good")]
    pub word: String,
    #[schema(example = "Good")]
    pub label: String,
    /// `KeyboardEvent.key` that presses it.
    #[schema(example = "g")]
    pub key: String,
    pub value: f32,
}

impl From<&FeedbackWord> for WordJson {
    fn from(w: &FeedbackWord) -> WordJson {
        WordJson {
            word: w.word.clone(),
            label: w.label.clone(),
            key: w.key.clone(),
            value: w.value,
        }
    }
}

/// A clip of the current policy to watch and judge, its segments played back to back.
#[derive(Debug, Serialize, ToSchema)]
pub struct WatchClipJson {
    #[schema(value_type = i64)]
    pub clip_id: WatchClipId,
    #[schema(value_type = i64)]
    pub experiment_id: ExperimentId,
    pub policy_version: i64,
    pub h_version: i64,
    /// Playback frames per second at 1× speed.
    pub fps: f64,
    /// Total frames over all segments; a press names one of 0..frames.
    pub frames: i64,
    pub steps_per_frame: i64,
    pub segments: Vec<WatchSegmentJson>,
    pub vocabulary: Vec<WordJson>,
}

fn meta_number(meta: &Value, key: &str, segment: SegmentId) -> Result<u64, AppError> {
    meta.get(key)
        .and_then(Value::as_u64)
        .filter(|n| *n > 0)
        .ok_or_else(|| {
            AppError::Internal(anyhow::anyhow!(
                "clip meta of segment {segment} has no positive {key}"
            ))
        })
}

async fn clip_json(
    state: &AppState,
    clip: &WatchClipRow,
    config: &ExperimentConfig,
) -> Result<WatchClipJson, AppError> {
    let mut segments = Vec::with_capacity(clip.segment_ids.len());
    let mut first_frame = 0;
    for &id in &clip.segment_ids {
        let segment = state.store.segment(id).await?.ok_or_else(|| {
            AppError::Internal(anyhow::anyhow!(
                "watch clip {} refers to missing segment {id}",
                clip.id
            ))
        })?;
        let meta: Value = serde_json::from_str(&segment.clip_meta_json).map_err(|e| {
            AppError::Internal(anyhow::anyhow!("bad clip meta of segment {id}: {e}"))
        })?;
        let frames = meta_number(&meta, "frames", id)?;
        segments.push(WatchSegmentJson {
            segment_id: id,
            clip_url: format!("/clips/{}.png", segment.clip_key),
            frames,
            first_frame,
            width: meta_number(&meta, "width", id)?,
            height: meta_number(&meta, "height", id)?,
            columns: meta_number(&meta, "columns", id)?,
            rows: meta_number(&meta, "rows", id)?,
        });
        first_frame += frames;
    }
    Ok(WatchClipJson {
        clip_id: clip.id,
        experiment_id: clip.experiment_id,
        policy_version: clip.policy_version,
        h_version: clip.h_version,
        fps: clip.fps,
        frames: clip.frames,
        steps_per_frame: clip.steps_per_frame,
        segments,
        vocabulary: config
            .evaluative
            .vocabulary
            .iter()
            .map(WordJson::from)
            .collect(),
    })
}

fn parse_exclude(raw: Option<&str>) -> Result<Vec<WatchClipId>, AppError> {
    let Some(raw) = raw.filter(|r| !r.is_empty()) else {
        return Ok(Vec::new());
    };
    let ids: Vec<WatchClipId> = raw
        .split(',')
        .map(|s| {
            s.trim().parse::<i64>().map(WatchClipId).map_err(|_| {
                AppError::BadRequest(format!(
                    "exclude must be comma-separated clip ids; got {s:?}"
                ))
            })
        })
        .collect::<Result<_, _>>()?;
    if ids.len() > 20 {
        return Err(AppError::BadRequest(
            "exclude takes at most 20 clip ids".into(),
        ));
    }
    Ok(ids)
}

/// What `/watch` says while an external experiment has no clip its trainer has not seen.
const CLIENT_CLIPS_AWAITED: &str = "No new clip yet: this study's clips come from the \
    researcher's own program as it runs. The last one replays meanwhile.";

/// The clip the caller watches next: the one made right after the newest they watched or
/// exclude, so the episode goes on without a gap, or the newest when they are new or far
/// behind ([`crate::store::Store::next_watch_clip_except`]). 204 with `Retry-After` when
/// none is ready (the worker makes the next clip as soon as one is being watched).
#[utoipa::path(get, path = "/api/v1/watch/next", tag = "trainer",
    params(NextClipQuery),
    responses(
        (status = 200, description = "A clip to watch, with the words the caller may press", body = WatchClipJson),
        (status = 204, description = "No clip ready yet; ask again after Retry-After seconds. With the header x-clicker-done (a path): the caller has watched the experiment's watch_quota_seconds, and no more clips come; that page has their completion code. With x-clicker-waiting: why none is ready (the experiment is paused by its researcher, or an external experiment's clips come as its client uploads them)",
            headers(
                ("Retry-After" = u32, description = "Seconds before asking again (1, 3 or 5); absent with x-clicker-done"),
                ("x-clicker-waiting" = String, description = "Why no clip is ready, for people"),
                ("x-clicker-done" = String, description = "The watch quota is met: the path of the page with the completion code"),
            )),
        (status = 400, description = "A malformed query", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "The caller's trainer account is paused", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
        (status = 409, description = "Code closed, for good: the experiment does not take presses, is finished, or has all the presses it asks for", body = ErrorBody),
    ))]
async fn next_clip(
    State(state): State<AppState>,
    method: axum::http::Method,
    caller: Caller,
    query: Result<Query<NextClipQuery>, QueryRejection>,
) -> Result<Response, AppError> {
    if let Some(refused) = super::api::refuse_head(&method) {
        return Ok(refused);
    }
    let Query(query) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let asked = match query.experiment.as_deref() {
        Some(raw) => Some(ExperimentId(super::api::parse_query_id(raw, "experiment")?)),
        None => None,
    };
    let exclude = parse_exclude(query.exclude.as_deref())?;
    crowd::check_may_label(&caller)?;
    let row = watch_experiment(&state, caller.id, asked).await?;
    let config = experiment_config(&row);
    check_takes_presses(&row, &config)?;
    // The watching asked of this trainer is done: /done has their code (or says what is
    // left), even once the experiment has closed.
    if config.watch_quota_seconds.is_some() {
        let progress = crowd::progress(&state, caller.id, &row).await?;
        if progress.watching_met() {
            return Ok((
                StatusCode::NO_CONTENT,
                [("x-clicker-done", format!("/done?experiment={}", row.id))],
            )
                .into_response());
        }
    }
    match row.status {
        ExperimentStatus::Running => {}
        // As `tasks/next` answers a pause: nothing now, and why.
        ExperimentStatus::Paused => {
            return Ok((
                StatusCode::NO_CONTENT,
                [
                    (header::RETRY_AFTER, "5".to_string()),
                    (
                        header::HeaderName::from_static("x-clicker-waiting"),
                        format!(
                            "experiment {} is paused by its researcher; clips come again when \
                             it resumes",
                            row.id
                        ),
                    ),
                ],
            )
                .into_response())
        }
        // Its researcher may resume it: a wait, as a pause is (see `crowd::study_closed`).
        ExperimentStatus::Failed => {
            return Ok((
                StatusCode::NO_CONTENT,
                [
                    (header::RETRY_AFTER, "5".to_string()),
                    (
                        header::HeaderName::from_static("x-clicker-waiting"),
                        format!(
                            "experiment {} has stopped on an error; clips come again if its \
                             researcher resumes it",
                            row.id
                        ),
                    ),
                ],
            )
                .into_response())
        }
        ExperimentStatus::Finished => {
            return Err(AppError::Closed(format!(
                "experiment {} is finished: it takes no more presses. Thank you!",
                row.id
            )))
        }
    }
    // Presses alone count towards `total_labels`: past it none is asked for (TAMER alone
    // finishes there; with PPO learning on, the experiment runs on without more presses).
    if let (FeedbackMode::Evaluative, Some(total)) = (config.feedback, config.total_labels) {
        if state.store.count_presses(row.id).await? >= total as i64 {
            return Err(AppError::Closed(format!(
                "experiment {} has all the {total} presses it asks for. Thank you!",
                row.id
            )));
        }
    }
    match state
        .store
        .next_watch_clip_except(
            row.id,
            caller.id,
            &exclude,
            config.evaluative.watch_lag(config.is_tamer_alone()),
        )
        .await?
    {
        Some(clip) => Ok(Json(clip_json(&state, &clip, &config).await?).into_response()),
        // A client's clips come when its program uploads them, maybe not for a while: say
        // so, and ask less often than for a worker's next clip (made within a second).
        None if row.env_id == crate::http::EXTERNAL_ENV => Ok((
            StatusCode::NO_CONTENT,
            [
                (header::RETRY_AFTER, "3"),
                (
                    header::HeaderName::from_static("x-clicker-waiting"),
                    CLIENT_CLIPS_AWAITED,
                ),
            ],
        )
            .into_response()),
        None => Ok((StatusCode::NO_CONTENT, [(header::RETRY_AFTER, "1")]).into_response()),
    }
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct PressBody {
    /// The client's id for this press, 1-64 letters, digits, '-' or '_': a retried batch
    /// never stores it twice.
    #[schema(
        example = "3f2b9c1e-7d4a-4b8e-9f00-1a2b3c4d5e6f",
        min_length = 1,
        max_length = 64,
        pattern = r"^[A-Za-z0-9_-]+$"
    )]
    id: String,
    /// Global frame index within the clip on screen at the key event, 0 to frames − 1.
    #[schema(minimum = 0)]
    frame: i64,
    /// A word of the experiment's vocabulary; its value is the server's.
    #[schema(example = "good")]
    word: String,
    /// The browser's wall clock at the key event, Unix ms.
    at_ms: Option<i64>,
    /// Frames per second shown at the press (clip fps × the trainer's speed), 0.1-240.
    #[schema(minimum = 0.1, maximum = 240)]
    display_fps: f64,
    /// The clip that played to its end right before this pass of the clip, on screen with
    /// no gap (this clip's own id when it replayed); a watch clip of the same experiment.
    /// A press early in the clip then credits that clip's last frames too. Left out: none.
    after_clip: Option<i64>,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct PressBatchBody {
    /// At most 500 presses, each id once; may be empty to report only `frames_watched`.
    #[schema(max_items = 500)]
    presses: Vec<PressBody>,
    /// Highest frame reached + 1, 0 to frames.
    #[schema(minimum = 0)]
    frames_watched: Option<i64>,
    /// How long the page lately took to download a clip, 0–60,000 ms: on a slow link the
    /// worker makes the next clip that much earlier, so it is there when this one ends.
    #[schema(minimum = 0, maximum = 60_000)]
    load_ms: Option<i64>,
}

#[derive(Debug, Serialize, ToSchema)]
struct PressReceipt {
    /// Presses stored by this request.
    accepted: usize,
    /// Presses stored before (a retry): no second row was made.
    duplicates: usize,
    /// Where the caller stands in the clip's experiment; only when it has a
    /// `watch_quota_seconds`.
    #[serde(skip_serializing_if = "Option::is_none")]
    progress: Option<crowd::Progress>,
    /// Set once every quota of the experiment is met: the page with the completion code.
    #[serde(skip_serializing_if = "Option::is_none")]
    done_url: Option<String>,
}

/// Longest clip download a page may report, ms.
const MAX_LOAD_MS: i64 = 60_000;

fn valid_event_id(id: &str) -> bool {
    (1..=MAX_EVENT_ID).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

/// Checks a batch against its clip and the experiment's vocabulary, and gives each press
/// the server's value of its word. Nothing is stored unless every press passes.
fn presses_from(
    body: &PressBatchBody,
    clip: &WatchClipRow,
    config: &ExperimentConfig,
) -> Result<Vec<NewPress>, AppError> {
    if body.presses.len() > MAX_PRESSES_PER_BATCH {
        return Err(AppError::BadRequest(format!(
            "a batch carries at most {MAX_PRESSES_PER_BATCH} presses; got {}",
            body.presses.len()
        )));
    }
    if let Some(ms) = body.load_ms {
        if !(0..=MAX_LOAD_MS).contains(&ms) {
            return Err(AppError::Unprocessable(format!(
                "load_ms must be 0-{MAX_LOAD_MS}; got {ms}"
            )));
        }
    }
    if let Some(watched) = body.frames_watched {
        if !(0..=clip.frames).contains(&watched) {
            return Err(AppError::Unprocessable(format!(
                "frames_watched must be 0-{} (clip {} has {} frames); got {watched}",
                clip.frames, clip.id, clip.frames
            )));
        }
    }
    let mut seen = HashSet::new();
    let mut presses = Vec::with_capacity(body.presses.len());
    for (i, p) in body.presses.iter().enumerate() {
        if !valid_event_id(&p.id) {
            return Err(AppError::Unprocessable(format!(
                "presses[{i}].id must be 1-{MAX_EVENT_ID} letters, digits, '-' or '_'; got {:?}",
                p.id
            )));
        }
        if !seen.insert(p.id.as_str()) {
            return Err(AppError::BadRequest(format!(
                "presses[{i}].id {:?} appears twice in this batch; give each press its own id",
                p.id
            )));
        }
        if !(0..clip.frames).contains(&p.frame) {
            return Err(AppError::Unprocessable(format!(
                "presses[{i}].frame must be 0-{} (clip {} has {} frames); got {}",
                clip.frames - 1,
                clip.id,
                clip.frames,
                p.frame
            )));
        }
        let Some(value) = config.evaluative.value_of(&p.word) else {
            let allowed: Vec<String> = config
                .evaluative
                .vocabulary
                .iter()
                .map(|w| format!("{:?}", w.word))
                .collect();
            return Err(AppError::Unprocessable(format!(
                "presses[{i}].word {:?} is not in this experiment's vocabulary; use one of {}",
                p.word,
                allowed.join(", ")
            )));
        };
        if !p.display_fps.is_finite() || !DISPLAY_FPS_RANGE.contains(&p.display_fps) {
            return Err(AppError::Unprocessable(format!(
                "presses[{i}].display_fps must be {}-{}; got {}",
                DISPLAY_FPS_RANGE.start(),
                DISPLAY_FPS_RANGE.end(),
                p.display_fps
            )));
        }
        if let Some(at) = p.at_ms {
            if at < 0 {
                return Err(AppError::Unprocessable(format!(
                    "presses[{i}].at_ms must be a Unix time in milliseconds; got {at}"
                )));
            }
        }
        presses.push(NewPress {
            frame: p.frame,
            word: p.word.clone(),
            value: f64::from(value),
            display_fps: p.display_fps,
            client_at_ms: p.at_ms,
            client_event_id: p.id.clone(),
            after_clip: p.after_clip.map(WatchClipId),
        });
    }
    Ok(presses)
}

/// Checks that every clip a press names as played before its own is a watch clip of the
/// same experiment (each distinct one looked up once).
async fn check_after_clips(
    state: &AppState,
    body: &PressBatchBody,
    clip: &WatchClipRow,
) -> Result<(), AppError> {
    let mut checked = HashSet::new();
    for (i, p) in body.presses.iter().enumerate() {
        let Some(before) = p.after_clip else {
            continue;
        };
        if before == clip.id.0 || !checked.insert(before) {
            continue;
        }
        let theirs = state.store.watch_clip(WatchClipId(before)).await?;
        if theirs.is_none_or(|c| c.experiment_id != clip.experiment_id) {
            return Err(AppError::Unprocessable(format!(
                "presses[{i}].after_clip {before} is not a watch clip of experiment {} \
                 (the clip shown right before clip {})",
                clip.experiment_id, clip.id
            )));
        }
    }
    Ok(())
}

/// Stores a batch of presses on one clip, and how far the caller watched it, in one
/// transaction before answering. A retried batch stores nothing twice: presses whose id the
/// caller sent before are counted as duplicates.
#[utoipa::path(post, path = "/api/v1/watch/{clip_id}/presses", tag = "trainer",
    params(("clip_id" = i64, Path, description = "Watch clip id")),
    request_body = PressBatchBody,
    responses(
        (status = 200, description = "Stored (or stored before)", body = PressReceipt),
        (status = 400, description = "Malformed JSON, an id twice in the batch, or more than 500 presses", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "The caller's trainer account is paused", body = ErrorBody),
        (status = 404, description = "No such clip", body = ErrorBody),
        (status = 409, description = "The clip's experiment does not take presses", body = ErrorBody),
        (status = 415, description = "Not application/json", body = ErrorBody),
        (status = 422, description = "A field out of range (frame, display_fps, id, frames_watched), a word not in the experiment's vocabulary, an after_clip of another experiment, or more presses on the clip than 4 per frame", body = ErrorBody),
    ))]
async fn submit_presses(
    State(state): State<AppState>,
    caller: Caller,
    Path(raw_id): Path<String>,
    ApiJson(body): ApiJson<PressBatchBody>,
) -> Result<Json<PressReceipt>, AppError> {
    let clip_id = WatchClipId(parse_id(&raw_id, "clip")?);
    crowd::check_may_label(&caller)?;
    let clip = state
        .store
        .watch_clip(clip_id)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no watch clip with id {clip_id}")))?;
    let row = state.experiment_or_404(clip.experiment_id).await?;
    let config = experiment_config(&row);
    check_takes_presses(&row, &config)?;
    let presses = presses_from(&body, &clip, &config)?;
    check_after_clips(&state, &body, &clip).await?;
    let batch_ids: Vec<&str> = presses.iter().map(|p| p.client_event_id.as_str()).collect();
    // Presses in flight when the experiment pauses or ends are stored (the page may not
    // have reported on its clip yet): `/done` pays the study's end only to those it
    // recruited, and a clip takes a bounded number from each trainer.
    let stored = state
        .store
        .presses_on_clip_besides(caller.id, clip.id, &batch_ids)
        .await?;
    // A bounded number of presses on a clip (see `MAX_PRESSES_PER_CLIP_FRAME`).
    let most = clip.frames.max(1) * crate::store::MAX_PRESSES_PER_CLIP_FRAME;
    if stored + presses.len() as i64 > most {
        return Err(AppError::Unprocessable(format!(
            "at most {most} presses on clip {} ({} per frame): {stored} are stored and this \
             batch has {}",
            clip.id,
            crate::store::MAX_PRESSES_PER_CLIP_FRAME,
            presses.len()
        )));
    }
    // With a watch quota the writer also reads where the trainer stands, in the same
    // transaction: a report needs no query of its own to count their time watched.
    let outcome = if config.watch_quota_seconds.is_some() {
        state
            .store
            .insert_presses_reading_standing(
                row.id,
                clip.id,
                caller.id,
                &presses,
                body.frames_watched,
            )
            .await?
    } else {
        state
            .store
            .insert_presses(row.id, clip.id, caller.id, &presses, body.frames_watched)
            .await?
    };
    if outcome.accepted > 0 {
        state.workers.wake(row.id);
        if row.env_id == crate::http::EXTERNAL_ENV && config.total_labels.is_some() {
            crowd::finish_external_at_budget(&state, &row).await?;
        }
    }
    if let Some(ms) = body.load_ms {
        state
            .workers
            .note_viewer_download(row.id, ms.unsigned_abs());
    }
    let progress = crowd::after_watching(&state, &caller, &row, outcome.standing).await?;
    Ok(Json(PressReceipt {
        accepted: outcome.accepted,
        duplicates: outcome.duplicates,
        done_url: progress
            .as_ref()
            .filter(|p| p.completed)
            .map(|_| format!("/done?experiment={}", row.id)),
        progress,
    }))
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct PressesQuery {
    /// Only presses with an id greater than this (the `next_cursor` of the previous page); 0 or left out: from the start.
    #[param(minimum = 0)]
    after: Option<i64>,
    /// Presses per page, 1-1000 [default: 500].
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<i64>,
    /// true: each press also carries `credit`, the frames it credits under the experiment's
    /// credit window, with their weights (as the worker credits them, before it re-weighs
    /// them by Ĥ; a client's experiment has no Ĥ).
    credit: Option<bool>,
}

const MAX_PRESSES_PAGE: i64 = 1000;
const DEFAULT_PRESSES_PAGE: i64 = 500;

/// One stored press.
#[derive(Debug, Serialize, ToSchema)]
pub struct PressJson {
    pub id: i64,
    #[schema(value_type = i64)]
    pub clip_id: WatchClipId,
    #[schema(value_type = i64)]
    pub trainer_id: TrainerId,
    /// Global frame index within the clip.
    pub frame: i64,
    pub word: String,
    /// The word's value when the press was stored.
    pub value: f64,
    pub display_fps: f64,
    pub client_at_ms: Option<i64>,
    pub created_at_ms: i64,
    /// The clip that played to its end right before this pass of `clip_id`; null: none.
    #[schema(value_type = Option<i64>)]
    pub after_clip: Option<WatchClipId>,
    /// With `credit=true`: the frames this press credits, weights summing to 1 (empty when
    /// it came too early in its clip for any frame to qualify).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub credit: Option<Vec<CreditJson>>,
}

/// One frame a press credits.
#[derive(Debug, Serialize, ToSchema)]
pub struct CreditJson {
    /// The pressed clip, or early in it the `after_clip` shown before it.
    #[schema(value_type = i64)]
    pub clip_id: WatchClipId,
    /// The frame's index in that clip (a client's clip: its row of observations and actions).
    pub frame: usize,
    pub weight: f32,
}

/// The window presses credit by, as the experiment's config sets it.
#[derive(Debug, Serialize, ToSchema)]
struct CreditWindowJson {
    /// Frames shown from `from_s` to `to_s` seconds before the press (at its display rate).
    from_s: f32,
    to_s: f32,
    /// `{"kind": "uniform"}`, or `{"kind": "gamma", "shape", "scale"}` (seconds of reaction delay).
    shape: crate::config::CreditShape,
}

impl From<&PressRow> for PressJson {
    fn from(p: &PressRow) -> PressJson {
        PressJson {
            id: p.id,
            clip_id: p.clip_id,
            trainer_id: p.trainer_id,
            frame: p.frame,
            word: p.word.clone(),
            value: p.value,
            display_fps: p.display_fps,
            client_at_ms: p.client_at_ms,
            created_at_ms: p.created_at,
            after_clip: p.after_clip,
            credit: None,
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
struct PressPage {
    presses: Vec<PressJson>,
    /// Pass as `after` for the next page; null when this page reached the newest press.
    next_cursor: Option<i64>,
    /// With `credit=true`: the window each press's `credit` follows.
    #[serde(skip_serializing_if = "Option::is_none")]
    credit_window: Option<CreditWindowJson>,
}

/// An experiment's presses, oldest first, paged by press id like its labels.
#[utoipa::path(get, path = "/api/v1/experiments/{id}/presses", tag = "client",
    params(("id" = i64, Path, description = "Experiment id"), PressesQuery),
    responses(
        (status = 200, description = "One page of presses", body = PressPage),
        (status = 400, description = "A malformed query or a limit out of range", body = ErrorBody),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Neither the admin token nor a client token of this experiment", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
    ))]
async fn list_presses(
    State(state): State<AppState>,
    client: ExperimentClient,
    Path(raw_id): Path<String>,
    q: Result<Query<PressesQuery>, QueryRejection>,
) -> Result<Json<PressPage>, AppError> {
    let id = ExperimentId(parse_id(&raw_id, "experiment")?);
    client.may_act_on(id)?;
    let Query(q) = q.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let limit = q.limit.unwrap_or(DEFAULT_PRESSES_PAGE);
    if !(1..=MAX_PRESSES_PAGE).contains(&limit) {
        return Err(AppError::BadRequest(format!(
            "limit must be 1-{MAX_PRESSES_PAGE}; got {limit}"
        )));
    }
    let after = q.after.unwrap_or(0);
    if after < 0 {
        return Err(AppError::BadRequest(format!(
            "after must be a press id (0 or more); got {after}"
        )));
    }
    let row = state.experiment_or_404(id).await?;
    // One more than the page, to know whether another follows (as for labels).
    let mut rows = state.store.presses_after(id, after, limit + 1).await?;
    let more = rows.len() as i64 > limit;
    rows.truncate(limit as usize);
    let next_cursor = rows.last().filter(|_| more).map(|last| last.id);
    let mut presses: Vec<PressJson> = rows.iter().map(PressJson::from).collect();
    let credit_window = if q.credit == Some(true) {
        let window = crate::worker::credit_window(&row.env_id, &experiment_config(&row));
        credit_presses(&state, &mut presses, window).await?;
        Some(CreditWindowJson {
            from_s: window.from_s,
            to_s: window.to_s,
            shape: window.shape,
        })
    } else {
        None
    };
    Ok(Json(PressPage {
        presses,
        next_cursor,
        credit_window,
    }))
}

/// Fills in each press's `credit` as the worker credits it: the window runs back from the
/// frame pressed into the clip shown before, when the press names one with as many steps
/// per frame. Each clip is read once.
async fn credit_presses(
    state: &AppState,
    presses: &mut [PressJson],
    window: crate::worker::CreditWindow,
) -> Result<(), AppError> {
    let mut clips: HashMap<WatchClipId, Option<WatchClipRow>> = HashMap::new();
    for press in presses.iter_mut() {
        for id in [Some(press.clip_id), press.after_clip]
            .into_iter()
            .flatten()
        {
            if let std::collections::hash_map::Entry::Vacant(slot) = clips.entry(id) {
                slot.insert(state.store.watch_clip(id).await?);
            }
        }
        let spf = |id: WatchClipId| {
            clips
                .get(&id)
                .and_then(|c| c.as_ref())
                .map(|c| c.steps_per_frame)
        };
        let before = press
            .after_clip
            .filter(|b| spf(*b).is_some() && spf(*b) == spf(press.clip_id));
        let lead = before
            .and_then(|b| clips.get(&b).and_then(|c| c.as_ref()))
            .map_or(0, |c| c.frames.max(0) as usize);
        let credit =
            window.credit_after(lead, press.frame.max(0) as usize, press.display_fps as f32);
        press.credit = Some(
            credit
                .into_iter()
                .map(|c| CreditJson {
                    clip_id: match before {
                        Some(b) if c.before => b,
                        _ => press.clip_id,
                    },
                    frame: c.frame,
                    weight: c.weight,
                })
                .collect(),
        );
    }
    Ok(())
}
