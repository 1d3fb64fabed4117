//! The OpenAPI document of REST v1, generated from the handlers' annotations, and the JSON answers for unknown routes and methods.

use super::{
    api, api_admin, client_tokens, crowd, external, metrics, model_files, watch, AppState,
};
use axum::http::{Method, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use serde_json::{json, Value};
use std::sync::OnceLock;
use utoipa::openapi::security::{ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme};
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
    /// Machine-readable: `closed` (nothing more of this kind will come: stop asking),
    /// `already_labelled` (stored before: a retry can stop), `cross_origin` (a browser write
    /// from another site, or a proxy set up without `public_url`), `rate_limited` (429,
    /// Retry-After), `too_many_connections` (503, Retry-After), `database_busy` (503,
    /// Retry-After), `storage_full` (507); the rest name their status. The enum lists every
    /// code this version sends.
    #[schema(example = "not_found")]
    pub code: String,
    /// For people: names what was wrong.
    #[schema(example = "no experiment with id 7")]
    pub message: String,
}

/// Every `error.code` the server answers with: `AppError`'s, the router's (`no_route`,
/// `method_not_allowed`) and the accept loop's (`request_timeout`, `too_many_connections`).
pub const ERROR_CODES: &[&str] = &[
    "bad_request",
    "invalid_field",
    "unauthorized",
    "forbidden",
    "cross_origin",
    "not_found",
    "no_route",
    "method_not_allowed",
    "conflict",
    "closed",
    "already_labelled",
    "payload_too_large",
    "unsupported_media_type",
    "rate_limited",
    "request_timeout",
    "too_many_connections",
    "busy",
    "database_gone",
    "database_busy",
    "storage_full",
    "internal",
];

/// The ways to call: three kinds of bearer token and the pages' session cookie. Each
/// operation's `security` is set from its tag (see [`complete`]).
struct SecuritySchemes;

impl Modify for SecuritySchemes {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        let bearer = |description: &str| {
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(description))
                    .build(),
            )
        };
        components.add_security_scheme(
            "admin",
            bearer("The admin token (`clicker serve --admin-token`, or the one it printed)"),
        );
        components.add_security_scheme(
            "client",
            bearer(
                "A client token of one experiment (POST /api/v1/experiments/{id}/client-tokens): \
                 that experiment's client routes only",
            ),
        );
        components.add_security_scheme(
            "trainer",
            bearer("A trainer's token (POST /api/v1/trainers)"),
        );
        components.add_security_scheme(
            "session",
            SecurityScheme::ApiKey(ApiKey::Cookie(ApiKeyValue::with_description(
                super::auth::SESSION_COOKIE,
                "The labelling pages' trainer session (set by /join, Prolific and MTurk links)",
            ))),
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
    modifiers(&SecuritySchemes),
    // Served apart from the API's router (no body limit, its own caching), documented here.
    paths(super::clips::clip_file),
    components(schemas(ErrorBody, ErrorDetail)),
    tags(
        (name = "trainer", description = "Labelling: a trainer's token or session; a client token gets 403"),
        (name = "public", description = "No token needed; the admin token, or a client token on its own experiment, shows more"),
        (name = "admin", description = "The admin token only; a trainer's or a client token gets 403"),
        (name = "client", description = "The admin token, or a client token of the experiment the route acts on (403 on any other)"),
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
        .merge(external::json_router())
        .merge(model_files::router())
        .merge(metrics::router())
        .routes(routes!(openapi_json))
}

/// The document, built once.
pub fn document() -> &'static Value {
    static DOC: OnceLock<Value> = OnceLock::new();
    DOC.get_or_init(|| {
        let mut doc = serde_json::to_value(api_router().into_openapi())
            .unwrap_or_else(|e| json!({"error": format!("the document did not build: {e}")}));
        complete(&mut doc);
        plain_descriptions(&mut doc);
        doc
    })
}

/// Descriptions come from doc comments: their intra-doc links ("[`Foo`]") read as code.
fn plain_descriptions(value: &mut Value) {
    match value {
        Value::Object(map) => {
            for (key, v) in map.iter_mut() {
                match v {
                    Value::String(text) if key == "description" => {
                        *text = text.replace("[`", "`").replace("`]", "`");
                    }
                    other => plain_descriptions(other),
                }
            }
        }
        Value::Array(items) => items.iter_mut().for_each(plain_descriptions),
        _ => {}
    }
}

/// What every operation shares, added where its annotation does not say it: who may call
/// it (by its tag), and the answers of the layers around every handler — rate limits,
/// tokens, body limits and content types, and a database that is locked or full.
fn complete(doc: &mut Value) {
    let error_body =
        json!({"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}});
    let retry_after = json!({"Retry-After": {
        "description": "Seconds to wait before asking again",
        "schema": {"type": "integer"},
    }});
    if let Some(code) = doc.pointer_mut("/components/schemas/ErrorDetail/properties/code") {
        code["enum"] = json!(ERROR_CODES);
    }
    let unauthorized_headers = json!({"WWW-Authenticate": {
        "description": "Bearer realm=\"clicker\"",
        "schema": {"type": "string"},
    }});
    let Some(paths) = doc.get_mut("paths").and_then(Value::as_object_mut) else {
        return;
    };
    for item in paths.values_mut() {
        let Some(item) = item.as_object_mut() else {
            continue;
        };
        for (method, op) in item.iter_mut() {
            if !matches!(method.as_str(), "get" | "post" | "put" | "patch" | "delete") {
                continue;
            }
            let tag = op["tags"][0].as_str().unwrap_or_default().to_string();
            let (security, takes_token) = match tag.as_str() {
                "admin" => (json!([{"admin": []}]), true),
                "client" => (json!([{"admin": []}, {"client": []}]), true),
                // The admin may label too (to try a study out).
                "trainer" => (
                    json!([{"trainer": []}, {"session": []}, {"admin": []}]),
                    true,
                ),
                // Any caller: a token shows more where the route says so, and an unknown
                // one is a 401 (see the route's answers).
                "public" => (
                    json!([{}, {"admin": []}, {"client": []}, {"trainer": []}, {"session": []}]),
                    false,
                ),
                _ => (json!([]), false),
            };
            op["security"] = security;
            // An upload's `meta` part is JSON, not text.
            if let Some(form) = op.pointer_mut("/requestBody/content/multipart~1form-data") {
                form["encoding"] = json!({"meta": {"contentType": "application/json"}});
            }
            let writes = method != "get";
            let has_body = op.get("requestBody").is_some();
            // An optional body (pause / resume) is read as JSON whatever its type says.
            let typed_body = op["requestBody"]["required"] == json!(true);
            let Some(responses) = op.get_mut("responses").and_then(Value::as_object_mut) else {
                continue;
            };
            let mut add = |status: &str, description: &str, headers: Option<&Value>| {
                let response = responses.entry(status).or_insert_with(
                    || json!({"description": description, "content": error_body.clone()}),
                );
                if let (Some(headers), Some(r)) = (headers, response.as_object_mut()) {
                    r.entry("headers").or_insert_with(|| headers.clone());
                }
            };
            add(
                "429",
                "Too many requests: a rate limit (per token, or per client IP without a valid \
                 one) is spent",
                Some(&retry_after),
            );
            if takes_token {
                add(
                    "401",
                    "No token or session, or an unknown one",
                    Some(&unauthorized_headers),
                );
                add("403", "This caller may not use this route", None);
            }
            if has_body {
                add("400", "A malformed body", None);
                add("413", "The body is over this route's limit", None);
                if typed_body {
                    add(
                        "415",
                        "The body is not of the content type this route takes",
                        None,
                    );
                }
            }
            if writes {
                add(
                    "503",
                    "The database is locked by another program; nothing was saved",
                    Some(&retry_after),
                );
                add(
                    "507",
                    "The server's storage is full; nothing was saved",
                    None,
                );
            }
        }
    }
}

/// This document: every REST v1 route, its parameters, bodies, answers and security.
#[utoipa::path(get, path = "/api/v1/openapi.json", tag = "operations",
    responses((status = 200, description = "The OpenAPI document (3.1)", content_type = "application/json", body = Object)))]
async fn openapi_json() -> Json<&'static Value> {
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
