//! Pages for people: the landing page and /label, with the trainer session cookie made on first visit.

use super::auth::session_cookie;
use super::{hash_token, new_token, AppError, AppState, SESSION_COOKIE};
use crate::store::Role;
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::get;
use axum::Router;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", get(|| async { Redirect::to("/label") }))
        .route("/label", get(label_page))
        .route("/static/player.js", get(player_js))
        .route("/static/label.js", get(label_js))
        .route("/static/style.css", get(style_css))
}

#[derive(Template, WebTemplate)]
#[template(path = "label_pair.html")]
struct LabelPairPage {
    title: String,
}

/// One year: the session outlives a study; it is only an identity, not a privilege.
const SESSION_MAX_AGE_S: u64 = 365 * 24 * 3600;

/// Makes sure the visitor has a trainer identity; returns the Set-Cookie for a new one.
async fn ensure_session(
    state: &AppState,
    headers: &HeaderMap,
) -> Result<Option<HeaderValue>, AppError> {
    if let Some(token) = session_cookie(headers) {
        if state
            .store
            .trainer_by_token_hash(&hash_token(&token))
            .await?
            .is_some()
        {
            return Ok(None);
        }
    }
    let token = new_token();
    state
        .store
        .create_trainer("anonymous trainer", Role::Trainer, &hash_token(&token))
        .await?;
    let cookie = format!(
        "{SESSION_COOKIE}={token}; Path=/; Max-Age={SESSION_MAX_AGE_S}; HttpOnly; SameSite=Lax"
    );
    HeaderValue::from_str(&cookie)
        .map(Some)
        .map_err(|e| AppError::Internal(anyhow::anyhow!("bad cookie header: {e}")))
}

async fn label_page(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, AppError> {
    let set_cookie = ensure_session(&state, &headers).await?;
    let page = LabelPairPage {
        title: "Which clip is better? — Clicker".into(),
    };
    let mut response = page.into_response();
    if let Some(cookie) = set_cookie {
        response.headers_mut().insert(header::SET_COOKIE, cookie);
    }
    response
        .headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    Ok(response)
}

fn static_file(content_type: &'static str, body: &'static str) -> Response {
    (
        StatusCode::OK,
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

// Static files are compiled in, so the binary runs from any directory (and in the container).
async fn player_js() -> Response {
    static_file(
        "text/javascript; charset=utf-8",
        include_str!("../../static/player.js"),
    )
}

async fn label_js() -> Response {
    static_file(
        "text/javascript; charset=utf-8",
        include_str!("../../static/label.js"),
    )
}

async fn style_css() -> Response {
    static_file(
        "text/css; charset=utf-8",
        include_str!("../../static/style.css"),
    )
}
