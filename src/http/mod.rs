//! HTTP: the axum router, shared state, auth extractors, pages, the REST API v1 and clip files.

mod admin_ops;
mod api;
mod api_admin;
mod assets;
mod auth;
mod client_tokens;
pub mod clips;
pub(crate) mod crowd;
mod dashboard;
mod error;
mod external;
mod json;
mod metrics;
mod model_files;
mod openapi;
mod pages;
pub(crate) mod public;
mod rate_limit;
pub mod server;
mod watch;

pub use admin_ops::{CreateExperiment, CreateInvite, CreatedInvite, SettingsChange, EXTERNAL_ENV};
pub use auth::{
    check_csrf, cookie_value, csrf_token, hash_token, new_token, Admin, Caller, ExperimentClient,
    MaybeCaller, Viewer, ADMIN_COOKIE, SESSION_COOKIE,
};
pub use error::AppError;
pub use json::ApiJson;
pub use metrics::HttpMetrics;
pub use model_files::{ensemble_size, tensor_infos, TensorInfo};
pub use openapi::document as openapi_document;
pub use rate_limit::RateLimiter;

use crate::config::Config;
use crate::render::ClipStore;
use crate::store::Store;
use crate::worker::Workers;
use axum::http::{header, HeaderValue};
use axum::{Extension, Router};
use std::sync::Arc;
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::set_header::SetResponseHeaderLayer;

/// Everything a handler may reach.
#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub clips: Arc<ClipStore>,
    pub config: Arc<Config>,
    pub workers: Workers,
}

/// The whole application: pages, API, clips and static files.
pub fn router(state: AppState) -> Router {
    let max_body = state.config.max_body_bytes;
    let max_upload = state.config.max_upload_bytes;
    let (api, _) = openapi::general_router().split_for_parts();
    let (uploads, _) = external::router().split_for_parts();
    let api = api.layer(axum::middleware::from_fn(error::json_rejections));
    let uploads = uploads.layer(axum::middleware::from_fn(error::json_rejections));
    let http_metrics = Arc::new(HttpMetrics::default());
    let rate_limiter = Arc::new(RateLimiter::new(&state.config));
    let trusted_proxies = Arc::new(state.config.trusted_proxies.clone());
    Router::new()
        .merge(pages::router())
        .merge(api)
        .merge(clips::router())
        .merge(dashboard::router())
        // Router::layer wraps the routes added so far: uploads, merged after, get their own limit.
        .layer(axum::middleware::from_fn_with_state(
            error::BodyLimits::new(max_body),
            error::limit_body,
        ))
        .merge(
            uploads
                .layer(RequestBodyLimitLayer::new(max_upload))
                .layer(axum::middleware::from_fn_with_state(
                    max_upload,
                    error::json_payload_too_large,
                ))
                // The multipart extractor's own 2 MB default would undercut the upload limit.
                .layer(axum::extract::DefaultBodyLimit::disable()),
        )
        .fallback(openapi::no_route)
        .method_not_allowed_fallback(openapi::method_not_allowed)
        // Inside the header layers, so a 429 carries the security headers too.
        .layer(axum::middleware::from_fn_with_state(
            rate_limiter,
            rate_limit::limit,
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(
                "default-src 'self'; img-src 'self' data: blob:; media-src 'self' blob:; frame-ancestors 'none'",
            ),
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::REFERRER_POLICY,
            HeaderValue::from_static("same-origin"),
        ))
        // Outermost, so that answers of the layers above (e.g. 413 for a body too large) are
        // counted too; Router::layer wraps each route, so the route template is known here.
        .layer(axum::middleware::from_fn_with_state(
            http_metrics.clone(),
            metrics::track,
        ))
        .layer(Extension(http_metrics))
        .layer(axum::middleware::from_fn(error::close_after_refused_body))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            api::refuse_writes_to_a_lost_database,
        ))
        // Outermost: the rate limits and the logs see each request's client address.
        .layer(axum::middleware::from_fn_with_state(
            trusted_proxies,
            public::record_client_ip,
        ))
        .with_state(state)
}
