//! Experiments whose environment lives in the client: segment uploads (a clip plus optional observations and actions), the pairs queued from them, and clips uploaded for trainers to judge on /watch.

use super::openapi::ErrorBody;
use super::{ApiJson, AppError, AppState, ExperimentClient, EXTERNAL_ENV};
use crate::config::Pairing;
use crate::domain::{ExperimentId, SegmentId, TaskId, WatchClipId};
use crate::render::{self, AcceptedClip, ClipHint};
use crate::store::{ExperimentRow, ExperimentStatus, NewClientSegment, SegmentRow, UploadPartner};
use axum::extract::{Multipart, Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// Upload routes: served under their own (larger) body limit.
/// The uploads, under the upload body limit.
pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(upload_segment))
        .routes(routes!(upload_watch_clip))
}

/// The client's JSON routes, under the ordinary body limit like every other JSON route
/// (a pair's body is a few ids: under the upload limit it took 8 MiB of JSON).
pub fn json_router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(queue_pair))
}

/// Most numbers accepted in a segment's observations and actions together.
const MAX_SEGMENT_NUMBERS: usize = 200_000;

/// The `meta` part of an upload: everything optional.
#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SegmentMeta {
    /// The client's own name for the segment (1-128 visible characters), unique per experiment.
    #[schema(min_length = 1, max_length = 128)]
    client_ref: Option<String>,
    /// Playback rate; for a GIF defaults to its own frame delay.
    fps: Option<f32>,
    /// PNG filmstrips and videos: how many frames; for filmstrips in how many columns
    /// (row-major tiles).
    frames: Option<u32>,
    columns: Option<u32>,
    /// Videos: the frame size in pixels.
    width: Option<u32>,
    height: Option<u32>,
    /// One vector per step, if the client wants them kept with the labels.
    #[serde(default)]
    observations: Vec<Vec<f32>>,
    #[serde(default)]
    actions: Vec<Vec<f32>>,
    /// The reward of each step in the client's own terms, one per frame, if it knows them:
    /// labels then carry the segments' true returns (their sums), and `clicker oracle` can
    /// label its pairs. Left out, true returns read null.
    #[serde(default)]
    true_rewards: Vec<f32>,
    /// Pair with this earlier segment (its id) right away, instead of the experiment's
    /// pairing rule.
    pair_with: Option<i64>,
    /// Priority of a pair queued by this upload (higher is handed out first).
    priority: Option<f64>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct UploadedSegment {
    segment_id: i64,
    client_ref: Option<String>,
    /// The filmstrip trainers see, and its layout.
    clip_url: String,
    frames: u32,
    fps: f32,
    width: u32,
    height: u32,
    /// Pairs queued because of this upload.
    task_ids: Vec<i64>,
}

/// The multipart form of an upload (for the OpenAPI document).
#[derive(ToSchema)]
#[allow(dead_code)]
struct SegmentUpload {
    /// The clip: an animated GIF, a PNG filmstrip, or an MP4 / WebM video.
    #[schema(value_type = String, format = Binary)]
    clip: Vec<u8>,
    /// JSON: `SegmentMeta`.
    #[schema(nullable = false)]
    meta: Option<SegmentMeta>,
}

async fn external_experiment(
    state: &AppState,
    id: ExperimentId,
) -> Result<ExperimentRow, AppError> {
    let row = state.experiment_or_404(id).await?;
    if row.env_id != EXTERNAL_ENV {
        return Err(AppError::Conflict(format!(
            "experiment {id} runs the built-in environment {:?}; clips can only be uploaded \
             to an experiment created with env \"{EXTERNAL_ENV}\"",
            row.env_id
        )));
    }
    if row.status == ExperimentStatus::Finished {
        return Err(AppError::Conflict(format!(
            "experiment {id} is finished: it has all the labels (or presses) it asks for \
             (total_labels); the admin may raise total_labels (PATCH) to ask for more"
        )));
    }
    if row.status != ExperimentStatus::Running {
        return Err(AppError::Conflict(format!(
            "experiment {id} is {}; resume it to upload clips",
            row.status.as_str()
        )));
    }
    Ok(row)
}

fn parse_experiment(raw: &str) -> Result<ExperimentId, AppError> {
    super::api::parse_id(raw, "experiment").map(ExperimentId)
}

/// Reads the two parts of an upload, `clip` (the file) and `meta` (JSON), refusing others.
async fn read_upload(mut multipart: Multipart) -> Result<(Vec<u8>, SegmentMeta), AppError> {
    let bad = |e: axum::extract::multipart::MultipartError| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            AppError::PayloadTooLarge("the upload is larger than the server accepts".into())
        } else {
            AppError::BadRequest(format!(
                "the multipart body cannot be read: {}",
                e.body_text()
            ))
        }
    };
    let (mut clip, mut meta) = (None, None);
    while let Some(field) = multipart.next_field().await.map_err(bad)? {
        let name = field.name().unwrap_or("").to_string();
        match name.as_str() {
            "clip" if clip.is_none() => clip = Some(field.bytes().await.map_err(bad)?.to_vec()),
            "meta" if meta.is_none() => {
                let text = field.bytes().await.map_err(bad)?;
                // As a JSON body's: bad syntax is malformed (400), a bad field 422.
                let parsed: SegmentMeta = serde_json::from_slice(&text).map_err(|e| {
                    if e.is_data() {
                        AppError::Unprocessable(format!("meta: {e}"))
                    } else {
                        AppError::BadRequest(format!("meta is not valid JSON: {e}"))
                    }
                })?;
                meta = Some(parsed);
            }
            "clip" | "meta" => {
                return Err(AppError::BadRequest(format!("the part {name:?} is sent twice")))
            }
            other => {
                return Err(AppError::BadRequest(format!(
                    "unknown part {other:?}: an upload has a \"clip\" file and an optional \"meta\" JSON part"
                )))
            }
        }
    }
    let clip = clip.ok_or_else(|| {
        AppError::BadRequest("the upload has no \"clip\" part (the GIF or PNG file)".into())
    })?;
    Ok((clip, meta.unwrap_or_default()))
}

fn check_meta(meta: &SegmentMeta, frames: u32) -> Result<(), AppError> {
    if let Some(r) = &meta.client_ref {
        // Characters, as the OpenAPI schema's maxLength counts them.
        if r.is_empty() || r.chars().count() > 128 {
            return Err(AppError::Unprocessable(
                "client_ref must be 1-128 visible characters".into(),
            ));
        }
        if let Some(c) = crate::domain::unseen_character(r) {
            return Err(AppError::Unprocessable(
                crate::domain::unseen_character_message("client_ref", c),
            ));
        }
    }
    for (what, rows) in [
        ("observations", &meta.observations),
        ("actions", &meta.actions),
    ] {
        if !rows.is_empty() && rows.len() != frames as usize {
            return Err(AppError::Unprocessable(format!(
                "{what} must have one row per frame ({frames}); got {}",
                rows.len()
            )));
        }
        if rows.iter().any(|r| r.iter().any(|x| !x.is_finite())) {
            return Err(AppError::Unprocessable(format!(
                "{what} must be finite numbers"
            )));
        }
        if let Some(first) = rows.first() {
            if first.is_empty() {
                return Err(AppError::Unprocessable(format!(
                    "{what} rows must not be empty"
                )));
            }
            if let Some(step) = rows.iter().position(|r| r.len() != first.len()) {
                return Err(AppError::Unprocessable(format!(
                    "{what} rows must all be as long as the first ({}); row {step} has {}",
                    first.len(),
                    rows[step].len()
                )));
            }
        }
    }
    let rewards = &meta.true_rewards;
    if !rewards.is_empty() && rewards.len() != frames as usize {
        return Err(AppError::Unprocessable(format!(
            "true_rewards must have one number per frame ({frames}); got {}",
            rewards.len()
        )));
    }
    if rewards.iter().any(|x| !x.is_finite()) {
        return Err(AppError::Unprocessable(
            "true_rewards must be finite numbers".into(),
        ));
    }
    let numbers: usize = meta
        .observations
        .iter()
        .chain(&meta.actions)
        .map(Vec::len)
        .sum::<usize>()
        + meta.true_rewards.len();
    if numbers > MAX_SEGMENT_NUMBERS {
        return Err(AppError::PayloadTooLarge(format!(
            "observations and actions hold {numbers} numbers; at most {MAX_SEGMENT_NUMBERS}"
        )));
    }
    if let Some(p) = meta.priority {
        if !p.is_finite() {
            return Err(AppError::Unprocessable(
                "priority must be a finite number".into(),
            ));
        }
    }
    Ok(())
}

/// An upload read and checked against the experiment; its files are not stored yet.
struct CheckedUpload {
    meta: SegmentMeta,
    clip: AcceptedClip,
    /// Content address of the clip: the same file is stored once.
    key: String,
}

impl CheckedUpload {
    fn clip_url(&self) -> String {
        format!("/clips/{}.{}", self.key, self.clip.ext)
    }
}

/// Reads the multipart body, decodes and checks the clip (off the async executor: decoding
/// a GIF is CPU work) and the metadata, and looks up a `client_ref` the experiment has.
async fn check_upload(
    state: &AppState,
    experiment: ExperimentId,
    multipart: Multipart,
) -> Result<Checked, AppError> {
    let (bytes, meta) = read_upload(multipart).await?;
    let hint = ClipHint {
        frames: meta.frames,
        columns: meta.columns,
        fps: meta.fps,
        width: meta.width,
        height: meta.height,
    };
    let clip = tokio::task::spawn_blocking(move || render::accept_clip(&bytes, hint))
        .await
        .map_err(|e| AppError::Internal(anyhow::anyhow!("clip check panicked: {e}")))?
        .map_err(|e| AppError::Unprocessable(format!("clip: {e}")))?;
    check_meta(&meta, clip.meta.frames)?;
    let key = hex::encode(Sha256::digest(&clip.file))[..render::CLIP_KEY_LEN].to_string();
    let upload = CheckedUpload { meta, clip, key };
    let Some(r) = &upload.meta.client_ref else {
        return Ok(Checked::New(upload));
    };
    let Some(stored) = state.store.segment_by_client_ref(experiment, r).await? else {
        return Ok(Checked::New(upload));
    };
    let stored = state
        .store
        .segment(stored)
        .await?
        .ok_or_else(|| client_ref_taken(experiment, r, None))?;
    // The same clip and steps under the same name: a retry of an upload whose response was
    // lost, answered with what was stored instead of a conflict the client cannot resolve.
    if stored.clip_key == upload.key
        && stored.data_json == segment_data(&upload.meta).0
        && stored.clip_meta_json == clip_meta_json(&upload.clip)?
    {
        Ok(Checked::Retry(upload, stored))
    } else {
        Err(client_ref_taken(experiment, r, Some(stored.id)))
    }
}

/// What [`check_upload`] found: a new segment, or one stored before under its `client_ref`.
enum Checked {
    New(CheckedUpload),
    Retry(CheckedUpload, SegmentRow),
}

fn client_ref_taken(
    experiment: ExperimentId,
    client_ref: &str,
    segment: Option<SegmentId>,
) -> AppError {
    let which = segment.map_or("a segment".to_string(), |s| format!("segment {s}"));
    AppError::Conflict(format!(
        "experiment {experiment} already has {which} with client_ref {client_ref:?}, \
         and another clip or other steps; a retry of the same upload (the same clip file and \
         meta) is answered with the stored segment"
    ))
}

/// The JSON stored as a client segment's steps, and its true return if the rewards came.
fn segment_data(meta: &SegmentMeta) -> (String, Option<f64>) {
    let mut data = serde_json::json!({"observations": meta.observations, "actions": meta.actions});
    let true_return = (!meta.true_rewards.is_empty()).then(|| {
        data["true_rewards"] = meta.true_rewards.clone().into();
        meta.true_rewards.iter().map(|&r| f64::from(r)).sum()
    });
    (data.to_string(), true_return)
}

/// An insert's error: a `client_ref` taken meanwhile by another upload is a 409.
fn insert_error(experiment: ExperimentId, upload: &CheckedUpload, e: sqlx::Error) -> AppError {
    match e {
        e if crate::store::is_unique_violation(&e) => client_ref_taken(
            experiment,
            upload.meta.client_ref.as_deref().unwrap_or(""),
            None,
        ),
        e => e.into(),
    }
}

/// [`store_clip_files`] on a blocking thread: it writes and fsyncs up to megabytes, which
/// on the async threads would hold up every other request.
async fn store_clip_files_off_runtime(
    state: &AppState,
    upload: CheckedUpload,
) -> Result<(CheckedUpload, NewClientSegment), AppError> {
    let state = state.clone();
    tokio::task::spawn_blocking(move || {
        let new_segment = store_clip_files(&state, &upload)?;
        Ok((upload, new_segment))
    })
    .await
    .map_err(|e| AppError::Internal(anyhow::anyhow!("storing the clip files stopped: {e}")))?
}

/// MiB of upload bodies the server holds at once, all clients together: each is held
/// whole while it is decoded and stored, so without a bound a client sending many in
/// parallel (150 at 8 MB took 1.2 GB) could have the server killed for memory.
const UPLOAD_BUDGET_MIB: u32 = 64;

/// How long an upload waits for room before a 503.
const UPLOAD_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// Room for one upload in [`UPLOAD_BUDGET_MIB`], by the size it declares (the most an
/// upload may be, when it declares none), held until it is stored; taken once its caller
/// is known, so clients without a token cannot take it. A 503 with `Retry-After` after
/// [`UPLOAD_WAIT`]. Small clips (tens of KB) take 1 MiB each: 64 go at once.
async fn upload_room(
    headers: &axum::http::HeaderMap,
    max_upload_bytes: usize,
) -> Result<tokio::sync::SemaphorePermit<'static>, AppError> {
    static BUDGET: tokio::sync::Semaphore =
        tokio::sync::Semaphore::const_new(UPLOAD_BUDGET_MIB as usize);
    let most = max_upload_bytes as u64;
    let declared = headers
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    let mib = declared
        .unwrap_or(most)
        .min(most)
        .div_ceil(1 << 20)
        .clamp(1, u64::from(UPLOAD_BUDGET_MIB)) as u32;
    tokio::time::timeout(UPLOAD_WAIT, BUDGET.acquire_many(mib))
        .await
        .map_err(|_| {
            AppError::Busy(format!(
                "the server holds {UPLOAD_BUDGET_MIB} MiB of uploads at once and this one \
                 waited {} s for room; send it again shortly",
                UPLOAD_WAIT.as_secs()
            ))
        })?
        .map_err(|e| AppError::Internal(e.into()))
}

/// Writes the upload's files (the player's, and the original GIF for download) and gives
/// the segment row that refers to them.
fn store_clip_files(
    state: &AppState,
    upload: &CheckedUpload,
) -> Result<NewClientSegment, AppError> {
    let key = &upload.key;
    let clip = &upload.clip;
    let cannot = |e: render::ClipStoreError| {
        if e.is_storage_full() {
            super::error::log_full(&format!("{e:#}"));
            AppError::StorageFull
        } else {
            AppError::Internal(anyhow::anyhow!("cannot store clip {key}: {e:#}"))
        }
    };
    state
        .clips
        .write(key, clip.ext, &clip.file)
        .map_err(cannot)?;
    if let Some(gif) = &clip.gif {
        state.clips.write(key, "gif", gif).map_err(cannot)?;
    }
    let meta = &upload.meta;
    let (data_json, true_return) = segment_data(meta);
    Ok(NewClientSegment {
        client_ref: meta.client_ref.clone(),
        length: clip.meta.frames as i64,
        data_json,
        true_return,
        clip_key: key.clone(),
        clip_meta_json: clip_meta_json(clip)?,
    })
}

/// The layout stored with a client's clip; the player's `format` rides along in it ("png"
/// draws tiles, a video seeks).
fn clip_meta_json(clip: &AcceptedClip) -> Result<String, AppError> {
    let mut clip_meta = serde_json::to_value(clip.meta)
        .map_err(|e| AppError::Internal(anyhow::anyhow!("clip meta: {e}")))?;
    clip_meta["format"] = clip.ext.into();
    Ok(clip_meta.to_string())
}

fn multipart_or_415(
    multipart: Result<Multipart, axum::extract::multipart::MultipartRejection>,
) -> Result<Multipart, AppError> {
    multipart.map_err(|e| {
        AppError::UnsupportedMediaType(format!(
            "send the upload as multipart/form-data with a \"clip\" part: {}",
            e.body_text()
        ))
    })
}

/// Segments and pairs are for an experiment that asks trainers to compare pairs and still
/// wants labels (its `total_labels` not reached).
async fn refuse_pairs_unwanted(
    state: &AppState,
    id: ExperimentId,
    config: &crate::config::ExperimentConfig,
) -> Result<(), AppError> {
    if !config.feedback.wants_pairs() {
        return Err(AppError::Conflict(format!(
            "experiment {id} takes good / bad presses only: upload clips to \
             /api/v1/experiments/{id}/watch-clips, or create it with \"feedback\": \"pairs\" \
             (or \"both\") to have trainers compare segments"
        )));
    }
    if let Some(total) = config.total_labels {
        if state.store.count_labels(id).await? >= total as i64 {
            return Err(AppError::Conflict(format!(
                "experiment {id} has all the {total} labels it asks for (total_labels): no \
                 trainer is handed a new pair; PATCH a larger total_labels to ask for more"
            )));
        }
    }
    Ok(())
}

#[utoipa::path(post, path = "/api/v1/experiments/{id}/segments", tag = "client",
    params(("id" = i64, Path, description = "An experiment created with env \"external\"")),
    request_body(content = SegmentUpload, content_type = "multipart/form-data"),
    responses(
        (status = 201, description = "Stored; pairs queued by the experiment's pairing rule or `pair_with`", body = UploadedSegment),
        (status = 200, description = "A retry of an upload stored before (the same `client_ref`, clip and steps): what was stored", body = UploadedSegment),
        (status = 400, description = "A malformed multipart body", body = ErrorBody),
        (status = 403, description = "Neither the admin token nor a client token of this experiment", body = ErrorBody),
        (status = 404, description = "No such experiment, or no such `pair_with` segment in it", body = ErrorBody),
        (status = 409, description = "Not an external experiment, not running, taking presses only or all its total_labels, `client_ref` taken by another clip, or `pair_with` a segment a watch clip plays", body = ErrorBody),
        (status = 413, description = "Larger than the server accepts", body = ErrorBody),
        (status = 422, description = "The clip or the metadata is not acceptable; the message says why", body = ErrorBody),
    ))]
async fn upload_segment(
    State(state): State<AppState>,
    client: ExperimentClient,
    Path(raw_id): Path<String>,
    headers: axum::http::HeaderMap,
    multipart: Result<Multipart, axum::extract::multipart::MultipartRejection>,
) -> Result<Response, AppError> {
    let id = parse_experiment(&raw_id)?;
    client.may_act_on(id)?;
    let multipart = multipart_or_415(multipart)?;
    let _room = upload_room(&headers, state.config.max_upload_bytes).await?;
    let row = external_experiment(&state, id).await?;
    let config = super::crowd::experiment_config(&row);
    refuse_pairs_unwanted(&state, id, &config).await?;
    let upload = match check_upload(&state, id, multipart).await? {
        Checked::New(upload) => upload,
        Checked::Retry(upload, stored) => {
            if state
                .store
                .watch_clip_playing(id, stored.id)
                .await?
                .is_some()
            {
                return Err(client_ref_taken(id, &stored_ref(&upload), Some(stored.id)));
            }
            let task_ids = state.store.tasks_made_with_segment(id, stored.id).await?;
            let task_ids = task_ids.into_iter().map(|t| t.0).collect();
            let body = uploaded_segment(&upload, stored.id, task_ids);
            return Ok((StatusCode::OK, Json(body)).into_response());
        }
    };
    let partner = match (upload.meta.pair_with, config.pairing) {
        (Some(other), _) => UploadPartner::Named(pair_segment_of(&state, id, other).await?),
        (None, Pairing::Uniform) => UploadPartner::Random,
        (None, Pairing::Client) => UploadPartner::Unpaired,
    };
    let (upload, new_segment) = store_clip_files_off_runtime(&state, upload).await?;
    let (segment, task) = state
        .store
        .insert_client_segment_paired(
            id,
            &new_segment,
            partner,
            upload.meta.priority.unwrap_or(0.0),
            config.redundancy,
        )
        .await
        .map_err(|e| insert_error(id, &upload, e))?;
    let task_ids: Vec<i64> = task.map(|t| t.0).into_iter().collect();
    tracing::info!(experiment = %id, %segment, tasks = task_ids.len(), "client segment uploaded");
    let body = uploaded_segment(&upload, segment, task_ids);
    Ok((StatusCode::CREATED, Json(body)).into_response())
}

fn stored_ref(upload: &CheckedUpload) -> String {
    upload.meta.client_ref.clone().unwrap_or_default()
}

/// The answer to a segment upload (its retry is answered the same, stored ids and all).
fn uploaded_segment(
    upload: &CheckedUpload,
    segment: SegmentId,
    task_ids: Vec<i64>,
) -> UploadedSegment {
    let clip = &upload.clip.meta;
    UploadedSegment {
        segment_id: segment.0,
        clip_url: upload.clip_url(),
        frames: clip.frames,
        fps: clip.fps,
        width: clip.width,
        height: clip.height,
        task_ids,
        client_ref: upload.meta.client_ref.clone(),
    }
}

/// The answer to a watch clip upload (and to its retry).
fn uploaded_watch_clip(
    upload: &CheckedUpload,
    segment: SegmentId,
    clip_id: WatchClipId,
) -> UploadedWatchClip {
    let clip = &upload.clip.meta;
    UploadedWatchClip {
        clip_id: clip_id.0,
        segment_id: segment.0,
        clip_url: upload.clip_url(),
        frames: clip.frames,
        fps: clip.fps,
        width: clip.width,
        height: clip.height,
        client_ref: upload.meta.client_ref.clone(),
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct UploadedWatchClip {
    /// The clip trainers are handed by `GET /api/v1/watch/next`; presses name it.
    clip_id: i64,
    /// The segment row holding the clip's file and the observations and actions sent.
    segment_id: i64,
    client_ref: Option<String>,
    /// The filmstrip the /watch player draws, and its layout.
    clip_url: String,
    /// A press names one of frames 0 to `frames` − 1.
    frames: u32,
    fps: f32,
    width: u32,
    height: u32,
}

/// A clip of the client's agent acting, for trainers to judge on /watch with the
/// experiment's words (good / bad, or its graded vocabulary). Each press comes back through
/// `GET /api/v1/experiments/{id}/presses` with this clip's id and the frame it was given on.
#[utoipa::path(post, path = "/api/v1/experiments/{id}/watch-clips", tag = "client",
    params(("id" = i64, Path, description = "An experiment created with env \"external\" and feedback \"evaluative\" or \"both\"")),
    request_body(content = SegmentUpload, content_type = "multipart/form-data"),
    responses(
        (status = 201, description = "Stored; handed to trainers on /watch, newest first", body = UploadedWatchClip),
        (status = 200, description = "A retry of an upload stored before (the same `client_ref`, clip and steps): what was stored", body = UploadedWatchClip),
        (status = 400, description = "A malformed multipart body", body = ErrorBody),
        (status = 403, description = "Neither the admin token nor a client token of this experiment", body = ErrorBody),
        (status = 404, description = "No such experiment", body = ErrorBody),
        (status = 409, description = "Not an external experiment, not running, taking pairs only, or `client_ref` taken by another clip", body = ErrorBody),
        (status = 413, description = "Larger than the server accepts", body = ErrorBody),
        (status = 422, description = "The clip or the metadata is not acceptable (a video, or `pair_with` / `priority` given); the message says why", body = ErrorBody),
    ))]
async fn upload_watch_clip(
    State(state): State<AppState>,
    client: ExperimentClient,
    Path(raw_id): Path<String>,
    headers: axum::http::HeaderMap,
    multipart: Result<Multipart, axum::extract::multipart::MultipartRejection>,
) -> Result<Response, AppError> {
    let id = parse_experiment(&raw_id)?;
    client.may_act_on(id)?;
    let multipart = multipart_or_415(multipart)?;
    let _room = upload_room(&headers, state.config.max_upload_bytes).await?;
    let row = external_experiment(&state, id).await?;
    let config = super::crowd::experiment_config(&row);
    if !config.feedback.wants_presses() {
        return Err(AppError::Conflict(format!(
            "experiment {id} takes pairs only; create it with \"feedback\": \"evaluative\" \
             (or \"both\") in its config to have trainers judge clips on /watch"
        )));
    }
    let upload = match check_upload(&state, id, multipart).await? {
        Checked::New(upload) => upload,
        Checked::Retry(upload, stored) => {
            let Some(clip_id) = state.store.watch_clip_playing(id, stored.id).await? else {
                return Err(client_ref_taken(id, &stored_ref(&upload), Some(stored.id)));
            };
            let body = uploaded_watch_clip(&upload, stored.id, clip_id);
            return Ok((StatusCode::OK, Json(body)).into_response());
        }
    };
    if upload.clip.ext != "png" {
        return Err(AppError::Unprocessable(format!(
            "clip: a watch clip is an animated GIF or a PNG filmstrip; the /watch player \
             shows frames itself and does not play {} videos (send those as pair segments)",
            upload.clip.ext
        )));
    }
    if upload.meta.pair_with.is_some() || upload.meta.priority.is_some() {
        return Err(AppError::Unprocessable(
            "meta: pair_with and priority are for pair segments (…/segments); a watch clip \
             is not paired"
                .into(),
        ));
    }
    let (upload, new_segment) = store_clip_files_off_runtime(&state, upload).await?;
    let (segment, clip_id) = state
        .store
        .insert_client_watch_clip(id, &new_segment, f64::from(upload.clip.meta.fps))
        .await
        .map_err(|e| insert_error(id, &upload, e))?;
    tracing::info!(experiment = %id, %segment, clip = %clip_id, "client watch clip uploaded");
    let body = uploaded_watch_clip(&upload, segment, clip_id);
    Ok((StatusCode::CREATED, Json(body)).into_response())
}

/// A segment id of `experiment` that may be paired: a 404 if it has no such segment, a 409
/// if a watch clip plays it.
async fn pair_segment_of(
    state: &AppState,
    experiment: ExperimentId,
    id: i64,
) -> Result<SegmentId, AppError> {
    let found = state.store.segment(SegmentId(id)).await?;
    let segment = match found {
        Some(s) if s.experiment_id == experiment => s.id,
        _ => {
            return Err(AppError::NotFound(format!(
                "experiment {experiment} has no segment with id {id}"
            )))
        }
    };
    if let Some(clip) = state.store.watch_clip_playing(experiment, segment).await? {
        return Err(AppError::Conflict(format!(
            "segment {id} is watch clip {clip}'s, shown on /watch; pairs are made of \
             segments uploaded to …/segments"
        )));
    }
    Ok(segment)
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PairRequest {
    /// Segment ids of this experiment (from the upload answers).
    left_segment_id: i64,
    right_segment_id: i64,
    /// Higher is handed out first; default 0.
    priority: Option<f64>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct QueuedPair {
    task_id: i64,
    /// False when the experiment already had this pair (in either order): `task_id` is
    /// that task, and a retried request queues nothing twice (a withdrawn one is reopened).
    created: bool,
}

#[utoipa::path(post, path = "/api/v1/experiments/{id}/pairs", tag = "client",
    params(("id" = i64, Path, description = "An experiment created with env \"external\"")),
    request_body = PairRequest,
    responses(
        (status = 201, description = "The pair is queued for trainers", body = QueuedPair),
        (status = 200, description = "The pair was queued before (in either order): its task, with the priority given, reopened if it was withdrawn", body = QueuedPair),
        (status = 403, description = "Neither the admin token nor a client token of this experiment", body = ErrorBody),
        (status = 404, description = "No such experiment or segment in it", body = ErrorBody),
        (status = 409, description = "Not an external experiment, not running, taking presses only or all its total_labels, or a segment a watch clip plays", body = ErrorBody),
        (status = 422, description = "The same segment twice, or a bad priority", body = ErrorBody),
    ))]
async fn queue_pair(
    State(state): State<AppState>,
    client: ExperimentClient,
    Path(raw_id): Path<String>,
    ApiJson(body): ApiJson<PairRequest>,
) -> Result<Response, AppError> {
    let id = parse_experiment(&raw_id)?;
    client.may_act_on(id)?;
    let row = external_experiment(&state, id).await?;
    refuse_pairs_unwanted(&state, id, &super::crowd::experiment_config(&row)).await?;
    if body.left_segment_id == body.right_segment_id {
        return Err(AppError::Unprocessable(
            "a pair needs two different segments".into(),
        ));
    }
    if body.priority.is_some_and(|p| !p.is_finite()) {
        return Err(AppError::Unprocessable(
            "priority must be a finite number".into(),
        ));
    }
    let left = pair_segment_of(&state, id, body.left_segment_id).await?;
    let right = pair_segment_of(&state, id, body.right_segment_id).await?;
    let config = super::crowd::experiment_config(&row);
    let (task, created): (TaskId, bool) = state
        .store
        .queue_client_pair(id, left, right, body.priority, config.redundancy)
        .await?;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    let body = QueuedPair {
        task_id: task.0,
        created,
    };
    Ok((status, Json(body)).into_response())
}
