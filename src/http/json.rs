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
        match axum::Json::<T>::from_request(req, state).await {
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
