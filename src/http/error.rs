//! AppError: every failure a handler can return, mapped to a status and a JSON body.

use crate::store::StoreError;
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;

#[derive(Debug, thiserror::Error)]
pub enum AppError {
    /// The request is malformed or a field is out of range.
    #[error("{0}")]
    BadRequest(String),
    /// A field is well-formed but not acceptable (e.g. an unknown choice).
    #[error("{0}")]
    Unprocessable(String),
    #[error("{0}")]
    Unauthorized(String),
    #[error("{0}")]
    Forbidden(String),
    /// 403 for a browser's write whose `Origin` is not this server (CSRF, or a proxy set up
    /// without `public_url`); code `cross_origin`, so a page keeps the answer it could not
    /// send instead of dropping it as refused for good.
    #[error("{0}")]
    CrossOrigin(String),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Conflict(String),
    /// 409 for good: the experiment will hand out nothing more of this kind (finished, or
    /// all its labels in); code `closed`, so clients can stop instead of retrying.
    #[error("{0}")]
    Closed(String),
    /// 409: the caller already gave this answer (e.g. labelled the task); code
    /// `already_labelled`, so a page retrying a lost response knows it is stored.
    #[error("{0}")]
    AlreadyLabelled(String),
    #[error("{0}")]
    PayloadTooLarge(String),
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// A rate limit is spent; `limit` says which one, for people.
    #[error("too many requests: the limit is {limit}; retry in {retry_after_s} s")]
    TooManyRequests { limit: String, retry_after_s: u64 },
    /// 503 with `Retry-After`: a shared resource is taken for now (e.g. every upload slot);
    /// code `busy`.
    #[error("{0}")]
    Busy(String),
    /// 503 from `/healthz`: the database file was removed or replaced while served; code
    /// `database_gone`, the message says what to do.
    #[error("{0}")]
    DatabaseGone(String),
    /// 507: a file (an upload) could not be written for want of room; the database's own
    /// SQLITE_FULL comes as `Store`.
    #[error("the server's storage is full, so nothing was saved; try again later")]
    StorageFull,
    #[error("database error")]
    Store(#[from] StoreError),
    #[error("internal error")]
    Internal(#[from] anyhow::Error),
}

impl AppError {
    pub fn status_code(&self) -> StatusCode {
        match self {
            AppError::BadRequest(_) => StatusCode::BAD_REQUEST,
            AppError::Unprocessable(_) => StatusCode::UNPROCESSABLE_ENTITY,
            AppError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            AppError::Forbidden(_) | AppError::CrossOrigin(_) => StatusCode::FORBIDDEN,
            AppError::NotFound(_) => StatusCode::NOT_FOUND,
            AppError::Conflict(_) | AppError::Closed(_) | AppError::AlreadyLabelled(_) => {
                StatusCode::CONFLICT
            }
            AppError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            AppError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            AppError::Store(e) if is_storage_full(e) => StatusCode::INSUFFICIENT_STORAGE,
            AppError::StorageFull => StatusCode::INSUFFICIENT_STORAGE,
            AppError::Busy(_) | AppError::DatabaseGone(_) => StatusCode::SERVICE_UNAVAILABLE,
            AppError::Store(e) if crate::store::is_busy(e) => StatusCode::SERVICE_UNAVAILABLE,
            AppError::TooManyRequests { .. } => StatusCode::TOO_MANY_REQUESTS,
            AppError::Store(_) | AppError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    fn code(&self) -> &'static str {
        match self {
            AppError::BadRequest(_) => "bad_request",
            AppError::Unprocessable(_) => "invalid_field",
            AppError::Unauthorized(_) => "unauthorized",
            AppError::Forbidden(_) => "forbidden",
            AppError::CrossOrigin(_) => "cross_origin",
            AppError::NotFound(_) => "not_found",
            AppError::Conflict(_) => "conflict",
            AppError::Closed(_) => "closed",
            AppError::AlreadyLabelled(_) => "already_labelled",
            AppError::PayloadTooLarge(_) => "payload_too_large",
            AppError::UnsupportedMediaType(_) => "unsupported_media_type",
            AppError::Store(e) if is_storage_full(e) => "storage_full",
            AppError::StorageFull => "storage_full",
            AppError::Busy(_) => "busy",
            AppError::DatabaseGone(_) => "database_gone",
            AppError::Store(e) if crate::store::is_busy(e) => "database_busy",
            AppError::TooManyRequests { .. } => "rate_limited",
            AppError::Store(_) | AppError::Internal(_) => "internal",
        }
    }

    /// What the client is told: internal detail stays in the log.
    pub(crate) fn message(&self) -> String {
        match self {
            AppError::Store(e) if is_storage_full(e) => STORAGE_FULL_MESSAGE.into(),
            AppError::Store(e) if crate::store::is_busy(e) => DATABASE_BUSY_MESSAGE.into(),
            other => other.to_string(),
        }
    }
}

const DATABASE_BUSY_MESSAGE: &str =
    "the database is locked by another program for now, so nothing was saved; try again shortly";

const STORAGE_FULL_MESSAGE: &str =
    "the server's storage is full, so nothing was saved; try again later";

/// SQLite's SQLITE_FULL (13): the disk, or the database's page limit, has no room. SQLite
/// rolls the write back, so the database stays sound; only new writes fail.
pub(crate) fn is_storage_full(e: &StoreError) -> bool {
    match e {
        sqlx::Error::Database(db) => db.code().is_some_and(|code| code == "13"),
        _ => false,
    }
}

/// Logs a full disk as one clear error a minute, not one per failed request.
pub(crate) fn log_storage_full(e: &StoreError) {
    log_full(e);
}

/// [`log_storage_full`] for any error (a clip file that could not be written).
pub(crate) fn log_full(e: &dyn std::fmt::Display) {
    static FULL: crate::logging::OncePerMinute = crate::logging::OncePerMinute::new();
    if let Some(suppressed) = FULL.due(crate::store::now_ms()) {
        tracing::error!(
            error = %e,
            failed_writes_since_last_report = suppressed,
            "storage full: the database or the clip directory cannot grow, writes are \
             refused with 507 until space is freed (the data already stored is intact)"
        );
    }
}

impl IntoResponse for AppError {
    fn into_response(self) -> Response {
        let status = self.status_code();
        match &self {
            // Internal detail goes to the log, never to the client.
            AppError::Store(e) if is_storage_full(e) => log_storage_full(e),
            AppError::Store(e) => tracing::error!(error = %e, "database error"),
            AppError::Internal(e) => tracing::error!(error = %e, "internal error"),
            _ => {}
        }
        let body = json!({"error": {"code": self.code(), "message": self.message()}});
        let mut response = (status, Json(body)).into_response();
        match self {
            AppError::TooManyRequests { retry_after_s, .. } => {
                response
                    .headers_mut()
                    .insert(header::RETRY_AFTER, HeaderValue::from(retry_after_s));
            }
            AppError::Store(e) if crate::store::is_busy(&e) => {
                response
                    .headers_mut()
                    .insert(header::RETRY_AFTER, HeaderValue::from_static("2"));
            }
            AppError::Busy(_) => {
                response
                    .headers_mut()
                    .insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
            }
            // RFC 9110 §11.6.1: a 401 names the scheme to authenticate with.
            AppError::Unauthorized(_) => {
                response.headers_mut().insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"clicker\""),
                );
            }
            _ => {}
        }
        response
    }
}

/// The body limits of the routes other than uploads.
#[derive(Debug, Clone, Copy)]
pub struct BodyLimits {
    /// `max_body_bytes`: labels, presses, forms.
    pub body: usize,
    /// An experiment's settings (create, PATCH, the dashboard's two forms): instructions of
    /// 20,000 characters take up to 12 bytes each, form-encoded (`%F0%9F%98%80`) or as a
    /// JSON escape pair (`\ud83d\ude00`).
    pub settings: usize,
}

impl BodyLimits {
    pub fn new(max_body_bytes: usize) -> BodyLimits {
        BodyLimits {
            body: max_body_bytes,
            settings: max_body_bytes.max(20_000 * 12 + 64 * 1024),
        }
    }

    /// The limit of one request's body, by its route.
    fn of(&self, method: &axum::http::Method, path: &str) -> usize {
        use axum::http::Method;
        // Without allocating: every request passes here (a label's POST too).
        if method != Method::POST && method != Method::PATCH {
            return self.body;
        }
        let mut parts = path.trim_matches('/').split('/');
        let p: [Option<&str>; 5] = std::array::from_fn(|_| parts.next());
        let settings = matches!(
            (method, p),
            (
                &Method::POST,
                [Some("api"), Some("v1"), Some("experiments"), None, None]
                    | [Some("admin"), Some("experiments"), None, None, None]
            ) | (
                &Method::PATCH,
                [Some("api"), Some("v1"), Some("experiments"), Some(_), None]
            ) | (
                &Method::POST,
                [
                    Some("admin"),
                    Some("experiments"),
                    Some(_),
                    Some("settings"),
                    None
                ]
            )
        );
        if settings {
            self.settings
        } else {
            self.body
        }
    }
}

/// Middleware: bounds each request's body by its route ([`BodyLimits`]); a 413 becomes the
/// JSON error body every other answer has, naming the limit.
pub async fn limit_body(
    State(limits): State<BodyLimits>,
    request: Request,
    next: Next,
) -> Response {
    use tower::{Layer, ServiceExt};
    let limit = limits.of(request.method(), request.uri().path());
    let limited = tower_http::limit::RequestBodyLimitLayer::new(limit).layer(
        tower::util::MapRequestLayer::new(|r: axum::http::Request<_>| r.map(axum::body::Body::new))
            .layer(next),
    );
    let response = match limited.oneshot(request).await {
        Ok(response) => response.map(axum::body::Body::new),
        Err(never) => match never {},
    };
    too_large_as_json(response, limit)
}

/// A 413 without a JSON body (the limit layer's own, sent before any extractor ran when the
/// Content-Length is over the limit) as the JSON error body every other answer has.
fn too_large_as_json(response: Response, limit: usize) -> Response {
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/json"));
    if response.status() == StatusCode::PAYLOAD_TOO_LARGE && !is_json {
        return AppError::PayloadTooLarge(format!(
            "request body too large: this route takes at most {limit} bytes"
        ))
        .into_response();
    }
    response
}

/// Middleware around a body limit: its own 413 (sent before any extractor ran, when the
/// Content-Length is over the limit) becomes the JSON error body every other answer has.
pub async fn json_payload_too_large(
    State(limit): State<usize>,
    request: Request,
    next: Next,
) -> Response {
    too_large_as_json(next.run(request).await, limit)
}

/// Middleware of the API's routes: a refusal made by an extractor before any handler ran
/// (axum's plain-text 400 for a path that is not UTF-8, say) becomes the JSON error body
/// every other answer has, so a client can parse every error the same way.
pub async fn json_rejections(request: Request, next: Next) -> Response {
    let response = next.run(request).await;
    let status = response.status();
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/json"));
    if !status.is_client_error() || is_json {
        return response;
    }
    // Rejection texts are a line or two; anything longer is not a rejection.
    let text = match axum::body::to_bytes(response.into_body(), 4096).await {
        Ok(bytes) => String::from_utf8_lossy(&bytes).trim().to_string(),
        Err(_) => String::new(),
    };
    let text = if text.is_empty() {
        status
            .canonical_reason()
            .unwrap_or("refused")
            .to_lowercase()
    } else {
        text
    };
    let error = match status {
        StatusCode::UNPROCESSABLE_ENTITY => AppError::Unprocessable(text),
        StatusCode::NOT_FOUND => AppError::NotFound(text),
        StatusCode::UNSUPPORTED_MEDIA_TYPE => AppError::UnsupportedMediaType(text),
        StatusCode::PAYLOAD_TOO_LARGE => AppError::PayloadTooLarge(text),
        StatusCode::UNAUTHORIZED => AppError::Unauthorized(text),
        StatusCode::FORBIDDEN => AppError::Forbidden(text),
        _ => AppError::BadRequest(text),
    };
    let mut refused = error.into_response();
    *refused.status_mut() = status;
    refused
}

/// A refusal (4xx, 5xx) of a request that came with a body says `Connection: close`. The
/// handler may answer before reading the body (a wrong token, a paused experiment, a body
/// over the limit); hyper then cannot reuse the connection and drops it, and without the
/// header a pooled client sends its next request down the dead socket and sees it fail.
pub async fn close_after_refused_body(request: Request, next: Next) -> Response {
    let headers = request.headers();
    let has_body = headers.contains_key(header::TRANSFER_ENCODING)
        || headers
            .get(header::CONTENT_LENGTH)
            .is_some_and(|v| v.as_bytes() != b"0");
    let mut response = next.run(request).await;
    let refused = response.status().is_client_error() || response.status().is_server_error();
    if has_body && refused {
        response
            .headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_routes_that_take_an_experiments_settings_take_the_larger_body() {
        use axum::http::Method;
        let limits = BodyLimits::new(64 * 1024);
        for (method, path) in [
            (Method::POST, "/api/v1/experiments"),
            (Method::PATCH, "/api/v1/experiments/3"),
            (Method::POST, "/admin/experiments"),
            (Method::POST, "/admin/experiments/3/settings"),
        ] {
            assert_eq!(limits.of(&method, path), 305_536, "{method} {path}");
        }
        for (method, path) in [
            (Method::POST, "/api/v1/tasks/3/label"),
            (Method::POST, "/api/v1/experiments/3/pause"),
            (Method::PATCH, "/api/v1/experiments/3/x"),
            (Method::POST, "/admin/experiments/3/settings/x"),
            (Method::PUT, "/api/v1/experiments"),
            (Method::POST, "/admin/login"),
            (Method::GET, "/api/v1/experiments"),
        ] {
            assert_eq!(limits.of(&method, path), 64 * 1024, "{method} {path}");
        }
        // A server set to take more everywhere takes no less on these.
        assert_eq!(BodyLimits::new(1 << 20).settings, 1 << 20);
    }

    #[test]
    fn every_error_code_is_one_the_document_lists() {
        let database = sqlx::Error::Protocol("x".into());
        let errors = [
            AppError::BadRequest(String::new()),
            AppError::Unprocessable(String::new()),
            AppError::Unauthorized(String::new()),
            AppError::Forbidden(String::new()),
            AppError::CrossOrigin(String::new()),
            AppError::NotFound(String::new()),
            AppError::Conflict(String::new()),
            AppError::Closed(String::new()),
            AppError::AlreadyLabelled(String::new()),
            AppError::PayloadTooLarge(String::new()),
            AppError::UnsupportedMediaType(String::new()),
            AppError::TooManyRequests {
                limit: String::new(),
                retry_after_s: 1,
            },
            AppError::Store(database),
            AppError::StorageFull,
            AppError::Busy(String::new()),
            AppError::DatabaseGone(String::new()),
            AppError::Internal(anyhow::anyhow!("x")),
        ];
        for error in &errors {
            assert!(
                super::super::openapi::ERROR_CODES.contains(&error.code()),
                "{} is not in the document's list",
                error.code()
            );
        }
    }
}
