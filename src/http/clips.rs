//! Clip files: content-addressed filmstrip PNGs, GIFs and uploaded videos, immutable, with long cache lifetimes and ETags.

use super::{AppError, AppState};
use crate::render;
use crate::store::ClipSummary;
use axum::body::Body;
use axum::extract::{Path, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use tower::ServiceExt;
use tower_http::services::ServeFile;

pub fn router() -> Router<AppState> {
    Router::new().route("/clips/{file}", get(clip_file))
}

/// Where a stored segment's clip can be fetched.
pub(super) struct ClipUrls {
    /// The player's file: a filmstrip PNG, or a client's video.
    pub player: String,
    /// A GIF of it: always for built-in environments (drawn again if evicted); for a
    /// client's upload only if it sent a GIF.
    pub gif: Option<String>,
    /// The player's file is a video (for a `<video>` element rather than an `<img>`).
    pub video: bool,
}

pub(super) fn clip_urls(state: &AppState, clip: &ClipSummary) -> ClipUrls {
    let key = &clip.clip_key;
    ClipUrls {
        player: format!("/clips/{key}.{}", clip.player_format),
        gif: gif_url(state, key, clip.uploaded),
        video: matches!(clip.player_format.as_str(), "webm" | "mp4"),
    }
}

/// A clip's GIF: the worker's can always be drawn, a client's upload has one only if it
/// was sent as a GIF (a look at the file, never a redraw).
pub(super) fn gif_url(state: &AppState, key: &str, uploaded: bool) -> Option<String> {
    (!uploaded || state.clips.exists(key, "gif")).then(|| format!("/clips/{key}.gif"))
}

/// A clip file's bytes (for the OpenAPI document).
#[derive(utoipa::ToSchema)]
#[schema(value_type = String, format = Binary)]
#[allow(dead_code)]
struct ClipBytes(Vec<u8>);

fn valid_key(key: &str) -> bool {
    key.len() == 32
        && key
            .bytes()
            .all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase())
}

/// A clip file, as the `url` / `gif_url` fields of tasks, segments and watch clips link
/// it: immutable (its name is a hash of its content), cached for a year, with an ETag and
/// byte ranges (a `<video>` seeks with them).
#[utoipa::path(get, path = "/clips/{file}", tag = "public",
    params(("file" = String, Path, description = "32 lower-case hex characters and .png, .gif, .mp4 or .webm", pattern = r"^[0-9a-f]{32}\.(png|gif|mp4|webm)$")),
    responses(
        (status = 200, description = "The clip", content(
            (ClipBytes = "image/png"), (ClipBytes = "image/gif"), (ClipBytes = "video/mp4"), (ClipBytes = "video/webm")),
            headers(("ETag" = String), ("Cache-Control" = String))),
        (status = 206, description = "The byte range asked for with Range", content(
            (ClipBytes = "video/mp4"), (ClipBytes = "video/webm"), (ClipBytes = "image/png"), (ClipBytes = "image/gif"))),
        (status = 304, description = "Unchanged (If-None-Match named its ETag)"),
        (status = 404, description = "No such clip", body = super::openapi::ErrorBody),
        (status = 416, description = "A range past the file's end"),
        (status = 429, description = "Too many clips being drawn again at once (a pruned cache)", body = super::openapi::ErrorBody),
    ))]
pub(super) async fn clip_file(
    State(state): State<AppState>,
    Path(file): Path<String>,
    request: Request,
) -> Result<Response, AppError> {
    let (key, ext) = file
        .rsplit_once('.')
        .filter(|(key, ext)| valid_key(key) && matches!(*ext, "png" | "gif" | "webm" | "mp4"))
        .ok_or_else(|| AppError::NotFound(format!("no clip named {file:?}")))?;
    let etag = format!("\"{key}.{ext}\"");
    if request
        .headers()
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v == etag)
    {
        return Ok((StatusCode::NOT_MODIFIED, [(header::ETAG, etag)]).into_response());
    }
    let content_type = match ext {
        "png" => "image/png",
        "webm" => "video/webm",
        "mp4" => "video/mp4",
        _ => "image/gif",
    };
    let mut response = if state.clips.exists(key, ext) {
        // Streamed from disk a chunk at a time, with byte ranges: Safari plays a `<video>`
        // only from a server that answers `Range` with 206, and a client's video may be
        // megabytes that a whole-file read would hold per request.
        let path = state
            .clips
            .path(key, ext)
            .map_err(|e| AppError::NotFound(format!("no clip named {file:?}: {e}")))?;
        let served = match ServeFile::new(path).oneshot(request).await {
            Ok(served) => served,
            Err(never) => match never {},
        };
        if served.status() == StatusCode::NOT_FOUND {
            // Pruned between the look and the open: drawn again below if it can be.
            redrawn_or_missing(&state, key, ext, &file).await?
        } else {
            served.map(Body::new)
        }
    } else {
        redrawn_or_missing(&state, key, ext, &file).await?
    };
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    headers.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("public, max-age=31536000, immutable"),
    );
    if let Ok(etag) = HeaderValue::from_str(&etag) {
        headers.insert(header::ETAG, etag);
    }
    Ok(response)
}

/// Clips drawn on request at once (the worker draws the rest).
static REDRAWS: tokio::sync::Semaphore = tokio::sync::Semaphore::const_new(2);

/// How long a request waits for its turn to draw a clip before a 429.
const REDRAW_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// A clip not on disk: a built-in environment's filmstrip or GIF is drawn again, whole
/// (they are small); anything else is gone.
async fn redrawn_or_missing(
    state: &AppState,
    key: &str,
    ext: &str,
    file: &str,
) -> Result<Response, AppError> {
    if matches!(ext, "gif" | "png") {
        Ok(redraw(state, key, ext).await?.into_response())
    } else {
        Err(AppError::NotFound(format!("no clip named {file:?}")))
    }
}

/// Draws a clip of a built-in environment from its stored segment, then caches it. GIFs
/// (for downloads) are drawn on first request; a filmstrip is drawn by the worker and again
/// here only if its file is gone (a power cut after a write without an fsync, or a restore
/// of the database alone): rendering is deterministic, so it comes back byte for byte.
async fn redraw(state: &AppState, key: &str, ext: &str) -> Result<Vec<u8>, AppError> {
    let segment = state
        .store
        .segment_by_clip_key(key)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no clip with key {key}")))?;
    if segment.env_id == super::EXTERNAL_ENV {
        // A client's clip exists only as uploaded; there is no simulator to draw it.
        return Err(AppError::NotFound(format!(
            "clip {key}.{ext} was not uploaded, and a client's clips cannot be drawn here"
        )));
    }
    // A burst of GIF downloads (any trainer has their URLs) waits here for a turn rather
    // than taking a blocking thread and a core each. The drawing holds the turn, so a
    // client that goes away meanwhile does not free it early.
    let turn = tokio::time::timeout(REDRAW_WAIT, REDRAWS.acquire())
        .await
        .map_err(|_| AppError::TooManyRequests {
            limit: "2 clips drawn on request at a time".into(),
            retry_after_s: REDRAW_WAIT.as_secs(),
        })?
        .map_err(|e| AppError::Internal(anyhow::anyhow!("clip drawing closed: {e}")))?;
    let clips = state.clips.clone();
    let key = key.to_string();
    let (gif, ext) = if ext == "gif" {
        (true, "gif")
    } else {
        (false, "png")
    };
    tokio::task::spawn_blocking(move || -> anyhow::Result<Vec<u8>> {
        let _turn = turn;
        // Another request for the same clip may have drawn it while this one waited; a
        // cache that cannot be read is drawn past.
        match clips.read(&key, ext) {
            Ok(Some(bytes)) => return Ok(bytes),
            Ok(None) => {}
            Err(e) => render::log_uncached_clip(&e),
        }
        let data: crate::learn::Segment = serde_json::from_str(&segment.data_json)?;
        let env = crate::sim::try_make(&segment.env_id)?;
        let meta: render::ClipMeta = serde_json::from_str(&segment.clip_meta_json)?;
        let bytes = if gif {
            render::render_gif(env.as_ref(), &data.render_states, meta.width, meta.height)?
        } else {
            render::render_filmstrip(env.as_ref(), &data.render_states, meta.width, meta.height)?.0
        };
        // Drawn, so served even if it cannot be cached (a full disk).
        if let Err(e) = clips.write_redrawable(&key, ext, &bytes) {
            render::log_uncached_clip(&e);
        }
        Ok(bytes)
    })
    .await
    .map_err(|e| AppError::Internal(anyhow::anyhow!("clip drawing panicked: {e}")))?
    .map_err(AppError::Internal)
}

/// What one pass of [`prune`] did.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Pruned {
    pub removed: usize,
    pub removed_bytes: u64,
    /// Bytes of clip files left.
    pub kept_bytes: u64,
}

/// Keeps the clip directory within `budget_bytes` (0: no budget): once over it, deletes the
/// least recently written clips that [`redraw`] can bring back — filmstrips and GIFs of
/// built-in environments — until the files fit in nine tenths of it. A client's uploads
/// exist nowhere else and are never deleted, so they alone may keep it over budget.
/// An experiment's uploaded clips, and how many of them are not on disk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MissingUploads {
    pub experiment: crate::domain::ExperimentId,
    pub uploaded: usize,
    pub missing: usize,
}

/// Per experiment with uploads, how many of its clips `clips` lacks (a client's clip exists
/// nowhere else; a built-in environment's is drawn again when asked for).
pub async fn missing_uploads(
    store: &crate::store::Store,
    clips: &render::ClipStore,
) -> anyhow::Result<Vec<MissingUploads>> {
    let uploaded = store.uploaded_clips(super::EXTERNAL_ENV).await?;
    let clips = clips.clone();
    let counted = tokio::task::spawn_blocking(move || {
        let mut per_experiment: Vec<MissingUploads> = Vec::new();
        for (experiment, key, ext) in uploaded {
            if per_experiment
                .last()
                .is_none_or(|m| m.experiment != experiment)
            {
                per_experiment.push(MissingUploads {
                    experiment,
                    uploaded: 0,
                    missing: 0,
                });
            }
            if let Some(m) = per_experiment.last_mut() {
                m.uploaded += 1;
                m.missing += usize::from(!clips.exists(&key, &ext));
            }
        }
        per_experiment
    })
    .await?;
    Ok(counted)
}

pub async fn prune(
    store: &crate::store::Store,
    clips: &render::ClipStore,
    budget_bytes: u64,
) -> anyhow::Result<Pruned> {
    if budget_bytes == 0 {
        return Ok(Pruned::default());
    }
    let listing = clips.clone();
    let mut files = tokio::task::spawn_blocking(move || listing.stored_clips()).await??;
    let mut total: u64 = files.iter().map(|f| f.bytes).sum();
    let mut pruned = Pruned::default();
    let mut doomed = Vec::new();
    if total > budget_bytes {
        let target = budget_bytes / 10 * 9;
        files.sort_by_key(|f| f.modified);
        for file in files {
            if total <= target {
                break;
            }
            if !matches!(file.ext.as_str(), "png" | "gif")
                || !store
                    .clip_is_redrawable(&file.key, super::EXTERNAL_ENV)
                    .await?
            {
                continue;
            }
            total -= file.bytes;
            pruned.removed += 1;
            pruned.removed_bytes += file.bytes;
            doomed.push(file);
        }
    }
    let removing = clips.clone();
    tokio::task::spawn_blocking(move || {
        doomed
            .iter()
            .try_for_each(|f| removing.remove(&f.key, &f.ext))
    })
    .await??;
    pruned.kept_bytes = total;
    Ok(pruned)
}
