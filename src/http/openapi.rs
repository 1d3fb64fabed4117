//! The OpenAPI document of REST v1, generated from the handlers' annotations, and the JSON answers for unknown routes and methods.

use super::{
    api, api_admin, client_tokens, crowd, external, metrics, model_files, watch, AppState,
};
use axum::http::{Method, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use serde_json::json;
use std::sync::OnceLock;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// The body of every error answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Machine-readable: bad_request, invalid_field, unauthorized, forbidden, not_found,
    /// no_route, method_not_allowed, conflict, payload_too_large, unsupported_media_type,
    /// rate_limited (with a Retry-After header), internal.
    #[schema(example = "not_found")]
    pub code: String,
    /// For people: names what was wrong.
    #[schema(example = "no experiment with id 7")]
    pub message: String,
}

/// Adds the bearer-token scheme that the operations' `security(("bearer" = []))` name.
struct BearerScheme;

impl Modify for BearerScheme {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "A trainer's token (POST /api/v1/trainers) or the admin token",
                    ))
                    .build(),
            ),
        );
    }
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "Clicker REST API",
        version = "1",
        description = "Train reinforcement-learning agents from crowdsourced human feedback. \
                       Errors are {\"error\": {\"code\", \"message\"}} with the right status."
    ),
    modifiers(&BearerScheme),
    components(schemas(ErrorBody, ErrorDetail)),
    tags(
        (name = "trainer", description = "Labelling: any trainer's token"),
        (name = "public", description = "No token needed; the admin token shows more"),
        (name = "admin", description = "The admin token only; trainers get 403"),
        (name = "operations", description = "Health, metrics and this document"),
    )
)]
struct ApiDoc;

/// Every documented route, with the document built from them.
pub fn api_router() -> OpenApiRouter<AppState> {
    general_router().merge(external::router())
}

/// The documented routes under the ordinary body limit (all but segment uploads).
pub fn general_router() -> OpenApiRouter<AppState> {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .merge(api::router())
        .merge(api_admin::router())
        .merge(crowd::router())
        .merge(client_tokens::router())
        .merge(watch::router())
        .merge(model_files::router())
        .merge(metrics::router())
        .routes(routes!(openapi_json))
}

/// The document, built once.
pub fn document() -> &'static utoipa::openapi::OpenApi {
    static DOC: OnceLock<utoipa::openapi::OpenApi> = OnceLock::new();
    DOC.get_or_init(|| api_router().into_openapi())
}

/// This document: every REST v1 route, its parameters, bodies, answers and security.
#[utoipa::path(get, path = "/api/v1/openapi.json", tag = "operations",
    responses((status = 200, description = "The OpenAPI document", content_type = "application/json")))]
async fn openapi_json() -> Json<&'static utoipa::openapi::OpenApi> {
    Json(document())
}

/// The answer when no route matches: JSON, with a code (`no_route`) that tells it apart from
/// a route's own 404 (`not_found`, e.g. an unknown id).
pub async fn no_route(uri: Uri) -> Response {
    (
        StatusCode::NOT_FOUND,
        Json(json!({"error": {
            "code": "no_route",
            "message": format!("no route for {}; see /api/v1/openapi.json", uri.path()),
        }})),
    )
        .into_response()
}

/// The answer when the path exists but not with this method.
pub async fn method_not_allowed(method: Method, uri: Uri) -> Response {
    (
        StatusCode::METHOD_NOT_ALLOWED,
        Json(json!({"error": {
            "code": "method_not_allowed",
            "message": format!("{} does not answer {method}", uri.path()),
        }})),
    )
        .into_response()
}
