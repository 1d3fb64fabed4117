//! HTTP: the axum router, shared state, auth extractors, pages, the REST API v1 and clip files.

mod admin_ops;
mod api;
mod auth;
mod clips;
mod crowd;
mod dashboard;
mod error;
mod json;
mod pages;

pub use admin_ops::{CreateExperiment, CreateInvite, CreatedInvite, EXTERNAL_ENV};
pub use auth::{
    check_csrf, cookie_value, csrf_token, hash_token, new_token, Admin, Caller, MaybeCaller,
    ADMIN_COOKIE, SESSION_COOKIE,
};
pub use error::AppError;
pub use json::ApiJson;

use crate::config::Config;
use crate::render::ClipStore;
use crate::store::Store;
use crate::worker::Workers;
use axum::http::{header, HeaderValue};
use axum::Router;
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
    Router::new()
        .merge(pages::router())
        .merge(api::router())
        .merge(clips::router())
        .merge(crowd::router())
        .merge(dashboard::router())
        .layer(RequestBodyLimitLayer::new(max_body))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(
                "default-src 'self'; img-src 'self' data: blob:; frame-ancestors 'none'",
            ),
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::REFERRER_POLICY,
            HeaderValue::from_static("same-origin"),
        ))
        .with_state(state)
}
