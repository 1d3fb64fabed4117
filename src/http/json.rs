//! ApiJson: the JSON body extractor whose rejections are AppErrors with a clear message.

use super::AppError;
use axum::extract::rejection::JsonRejection;
use axum::extract::{FromRequest, Request};
use serde::de::DeserializeOwned;

/// Like `axum::Json`, but a bad body becomes a JSON error naming what was wrong.
pub struct ApiJson<T>(pub T);

impl<S, T> FromRequest<S> for ApiJson<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = AppError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        if !is_json(req.headers()) {
            return Err(AppError::UnsupportedMediaType(
                "expected a body with Content-Type: application/json".into(),
            ));
        }
        let bytes = match axum::body::Bytes::from_request(req, state).await {
            Ok(bytes) => bytes,
            Err(e) if e.status().as_u16() == 413 => {
                return Err(AppError::PayloadTooLarge("request body too large".into()))
            }
            Err(e) => return Err(AppError::BadRequest(e.body_text())),
        };
        // serde reads a struct from a JSON array too (its fields in order), so `[1, "left"]`
        // passed for `{"task_id": 1, "choice": "left"}`: every body here is an object.
        if bytes.iter().find(|b| !b.is_ascii_whitespace()) == Some(&b'[') {
            return Err(AppError::Unprocessable(
                "the body must be a JSON object ({...}), not an array".into(),
            ));
        }
        match axum::Json::<T>::from_bytes(&bytes) {
            Ok(axum::Json(value)) => Ok(ApiJson(value)),
            Err(rejection) => Err(match rejection {
                JsonRejection::JsonDataError(e) => AppError::Unprocessable(e.body_text()),
                JsonRejection::JsonSyntaxError(e) => AppError::BadRequest(e.body_text()),
                JsonRejection::MissingJsonContentType(_) => AppError::UnsupportedMediaType(
                    "expected a body with Content-Type: application/json".into(),
                ),
                JsonRejection::BytesRejection(e) if e.status().as_u16() == 413 => {
                    AppError::PayloadTooLarge("request body too large".into())
                }
                other => AppError::BadRequest(other.body_text()),
            }),
        }
    }
}

/// `Content-Type: application/json`, or a `+json` type, as `axum::Json` accepts.
fn is_json(headers: &axum::http::HeaderMap) -> bool {
    let Some(value) = headers
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
    else {
        return false;
    };
    let essence = value
        .split(';')
        .next()
        .unwrap_or_default()
        .trim()
        .to_ascii_lowercase();
    essence == "application/json"
        || (essence.starts_with("application/") && essence.ends_with("+json"))
}
