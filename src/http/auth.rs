//! Who is calling: bearer tokens and session cookies resolved to trainers and admins, as extractors.

use super::rate_limit::AdminMark;
use super::{AppError, AppState};
use crate::config::Config;
use crate::domain::{ExperimentId, TrainerId};
use crate::store::{Role, TrainerStatus};
use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, Method};
use rand::RngCore;
use sha2::{Digest, Sha256};

/// Name of the trainer session cookie.
pub const SESSION_COOKIE: &str = "clicker_session";

/// Name of the admin's dashboard session cookie, sent only to `/admin` pages.
pub const ADMIN_COOKIE: &str = "clicker_admin";

/// An authenticated caller: a trainer, or the admin.
#[derive(Debug, Clone)]
pub struct Caller {
    pub id: TrainerId,
    pub role: Role,
    pub status: TrainerStatus,
    /// The anti-CSRF token of this caller's cookie session, for forms; `None` for bearer tokens.
    pub csrf: Option<String>,
}

impl Caller {
    pub fn is_admin(&self) -> bool {
        self.role == Role::Admin
    }
}

/// The admin, or a 401/403.
#[derive(Debug, Clone)]
pub struct Admin(pub Caller);

/// Who may act on a client's experiment: the admin, or a client token of one experiment
/// (`POST /api/v1/experiments/{id}/client-tokens`). Handlers check the experiment they
/// act on with [`ExperimentClient::may_act_on`].
#[derive(Debug, Clone, Copy)]
pub enum ExperimentClient {
    Admin,
    Of(ExperimentId),
}

impl ExperimentClient {
    /// A 403 unless this caller may act on `experiment`.
    pub fn may_act_on(self, experiment: ExperimentId) -> Result<(), AppError> {
        match self {
            ExperimentClient::Of(own) if own != experiment => Err(AppError::Forbidden(format!(
                "this client token is experiment {own}'s; it cannot act on experiment {experiment}"
            ))),
            _ => Ok(()),
        }
    }
}

/// What a client token reaches, for the 403 a client token gets elsewhere.
const CLIENT_TOKEN_REACH: &str = "a client token reaches only its own experiment's uploads, \
    pairs, tasks, labels and presses; this route needs a trainer's token (labelling: \
    POST /api/v1/trainers makes one) or the admin token";

/// A caller if credentials were sent; a bad credential is still an error, never `None`.
#[derive(Debug, Clone)]
pub struct MaybeCaller(pub Option<Caller>);

/// A fresh random secret token: 32 bytes as hex.
pub fn new_token() -> String {
    let mut bytes = [0u8; 32];
    rand::thread_rng().fill_bytes(&mut bytes);
    hex::encode(bytes)
}

/// How tokens are stored: SHA-256, hex. Tokens are random 256-bit values, so a fast hash
/// is enough; looking rows up by hash also keeps the comparison off the secret itself.
pub fn hash_token(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

enum Credential {
    Bearer(String),
    Cookie(String),
}

fn credential(parts: &Parts) -> Result<Option<Credential>, AppError> {
    let headers = &parts.headers;
    if let Some(value) = headers.get(header::AUTHORIZATION) {
        let value = value
            .to_str()
            .map_err(|_| AppError::Unauthorized("Authorization header is not valid text".into()))?;
        let token = bearer_token(value).ok_or_else(|| {
            AppError::Unauthorized("Authorization header must be \"Bearer <token>\"".into())
        })?;
        if token.is_empty() {
            return Err(AppError::Unauthorized(
                "the Authorization header carries no token after \"Bearer \"".into(),
            ));
        }
        return Ok(Some(Credential::Bearer(token.to_string())));
    }
    // Dashboard pages answer to the admin's cookie; everything else to the trainer session,
    // so a researcher who also labels in the same browser labels as a trainer.
    let cookie = if parts.uri.path().starts_with("/admin") {
        cookie_value(headers, ADMIN_COOKIE)
    } else {
        session_cookie(headers)
    };
    Ok(cookie.map(Credential::Cookie))
}

/// The token of an `Authorization` value `Bearer <token>`, as auth reads it; the rate
/// limiter keys on the same, so padding the header does not make a new credential. The
/// scheme is matched in any case, as HTTP's authentication schemes are (RFC 9110 §11.1).
pub fn bearer_token(value: &str) -> Option<&str> {
    let scheme = value.get(..7)?;
    scheme
        .eq_ignore_ascii_case("bearer ")
        .then(|| value[7..].trim())
}

/// `; Secure` when the client reached us over HTTPS (`public_url`, or a TLS-terminating
/// proxy's `X-Forwarded-Proto`), so the browser never sends the cookie over plain HTTP;
/// nothing on plain HTTP, where a Secure cookie would not be kept at all.
pub fn secure_attribute(config: &Config, headers: &HeaderMap) -> &'static str {
    if super::public::is_https(config, headers) {
        "; Secure"
    } else {
        ""
    }
}

/// The session token from the Cookie header, if any.
pub fn session_cookie(headers: &HeaderMap) -> Option<String> {
    cookie_value(headers, SESSION_COOKIE)
}

/// The value of cookie `name` from the Cookie header, if any; an empty value is none (no
/// secret is empty, and a blank must never match one).
pub fn cookie_value(headers: &HeaderMap, name: &str) -> Option<String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(n, _)| *n == name)
        .map(|(_, value)| value.trim())
        .filter(|value| !value.is_empty())
        .map(str::to_string)
}

/// The anti-CSRF token for forms of a cookie session: derived from the session's secret, so
/// a page of another site can neither read nor guess it. Forms send it back as `csrf`.
pub fn csrf_token(session_token: &str) -> String {
    hash_token(&format!("csrf:{session_token}"))[..32].to_string()
}

/// Checks a form's `csrf` field against the caller's session.
pub fn check_csrf(caller: &Caller, sent: &str) -> Result<(), AppError> {
    match &caller.csrf {
        // Bearer-token callers are not browsers riding on a cookie: nothing to forge.
        None => Ok(()),
        Some(expected) if constant_time_eq(expected.as_bytes(), sent.as_bytes()) => Ok(()),
        Some(_) => Err(AppError::Forbidden(
            "the form's security token is missing or stale; reload the page and try again".into(),
        )),
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Cookie-authenticated writes must come from our own pages: a browser always sends
/// `Origin` on cross-site POSTs, so one that names another host is refused (CSRF).
fn check_same_origin(parts: &Parts, config: &Config) -> Result<(), AppError> {
    if matches!(parts.method, Method::GET | Method::HEAD | Method::OPTIONS)
        || super::public::same_origin(config, &parts.headers)
    {
        return Ok(());
    }
    Err(AppError::CrossOrigin(
        "cross-origin request refused: this endpoint only accepts writes from Clicker's own \
         pages (if this is Clicker's own page behind a proxy, the proxy rewrites the Host: \
         its operator must set public_url or pass Host through; your answer is kept on \
         this device)"
            .into(),
    ))
}

/// Whom a credential names: a trainer or the admin, or a client token's experiment.
enum Identity {
    Caller(Caller),
    Client(ExperimentId),
}

/// A caller, or a 403 for a client token: every extractor but [`ExperimentClient`] and
/// [`Viewer`] wants a trainer or the admin.
async fn resolve(parts: &Parts, state: &AppState) -> Result<Option<Caller>, AppError> {
    match identify(parts, state).await? {
        Some(Identity::Caller(caller)) => Ok(Some(caller)),
        Some(Identity::Client(_)) => Err(AppError::Forbidden(CLIENT_TOKEN_REACH.into())),
        None => Ok(None),
    }
}

async fn identify(parts: &Parts, state: &AppState) -> Result<Option<Identity>, AppError> {
    let Some(credential) = credential(parts)? else {
        return Ok(None);
    };
    let (token, from_cookie) = match credential {
        Credential::Bearer(t) => (t, false),
        Credential::Cookie(t) => (t, true),
    };
    let found = state
        .store
        .trainer_by_token_hash(&hash_token(&token))
        .await?;
    match found {
        Some(row) => {
            if from_cookie {
                check_same_origin(parts, &state.config)?;
            }
            if row.role == Role::Admin {
                if let Some(mark) = parts.extensions.get::<AdminMark>() {
                    mark.mark();
                }
            }
            Ok(Some(Identity::Caller(Caller {
                id: row.id,
                role: row.role,
                status: row.status,
                csrf: from_cookie.then(|| csrf_token(&token)),
            })))
        }
        // A stale cookie (e.g. a deleted database) is no identity, not an error: pages make a new one.
        // It costs the IP's budget of refused credentials, so random cookies are no way
        // around the per-IP limit.
        None if from_cookie => {
            if let Some(mark) = parts.extensions.get::<AdminMark>() {
                mark.mark_unknown_cookie();
            }
            Ok(None)
        }
        None => match state
            .store
            .client_token_by_hash(&hash_token(&token))
            .await?
        {
            Some(client) if client.revoked_at.is_none() => {
                // The researcher's own program: a budget of its own, larger than a trainer's.
                if let Some(mark) = parts.extensions.get::<AdminMark>() {
                    mark.mark_client();
                }
                Ok(Some(Identity::Client(client.experiment_id)))
            }
            _ => Err(AppError::Unauthorized("unknown or revoked token".into())),
        },
    }
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = AppError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, AppError> {
        resolve(parts, state).await?.ok_or_else(|| {
            AppError::Unauthorized(
                "sign in first: send \"Authorization: Bearer <token>\" or open /label for a session"
                    .into(),
            )
        })
    }
}

impl FromRequestParts<AppState> for Admin {
    type Rejection = AppError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, AppError> {
        let caller = Caller::from_request_parts(parts, state).await?;
        if caller.is_admin() {
            Ok(Admin(caller))
        } else {
            Err(AppError::Forbidden(
                "this route needs the admin token".into(),
            ))
        }
    }
}

impl FromRequestParts<AppState> for ExperimentClient {
    type Rejection = AppError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, AppError> {
        match identify(parts, state).await? {
            Some(Identity::Client(experiment)) => Ok(ExperimentClient::Of(experiment)),
            Some(Identity::Caller(caller)) if caller.is_admin() => Ok(ExperimentClient::Admin),
            Some(Identity::Caller(_)) => Err(AppError::Forbidden(
                "this route needs the admin token or a client token of this experiment".into(),
            )),
            None => Err(AppError::Unauthorized(
                "send \"Authorization: Bearer <token>\": the admin token or a client token".into(),
            )),
        }
    }
}

/// Who reads a page of public data that admins see more of: nobody signed in, a trainer or
/// the admin, or a client token (which sees its own experiment as the admin does).
pub enum Viewer {
    Caller(Option<Caller>),
    Client(ExperimentId),
}

impl Viewer {
    /// Whether this viewer gets the admin's view of `experiment`.
    pub fn sees_all_of(&self, experiment: ExperimentId) -> bool {
        match self {
            Viewer::Caller(caller) => caller.as_ref().is_some_and(Caller::is_admin),
            Viewer::Client(own) => *own == experiment,
        }
    }
}

impl FromRequestParts<AppState> for Viewer {
    type Rejection = AppError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, AppError> {
        Ok(match identify(parts, state).await? {
            Some(Identity::Client(experiment)) => Viewer::Client(experiment),
            Some(Identity::Caller(caller)) => Viewer::Caller(Some(caller)),
            None => Viewer::Caller(None),
        })
    }
}

impl FromRequestParts<AppState> for MaybeCaller {
    type Rejection = AppError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, AppError> {
        Ok(MaybeCaller(resolve(parts, state).await?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bearer_scheme_is_read_in_any_case() {
        for value in ["Bearer abc", "bearer abc", "BEARER  abc ", "bEaReR abc"] {
            assert_eq!(bearer_token(value), Some("abc"), "{value:?}");
        }
        for value in ["Basic abc", "Bearerabc", "Bear", "", "Béarer abc"] {
            assert_eq!(bearer_token(value), None, "{value:?}");
        }
    }

    #[test]
    fn the_session_cookie_is_found_among_others() {
        let mut headers = HeaderMap::new();
        headers.insert(
            header::COOKIE,
            "a=1; clicker_session=abc123; b=2".parse().unwrap(),
        );
        assert_eq!(session_cookie(&headers).as_deref(), Some("abc123"));
    }

    #[test]
    fn tokens_are_random_and_hashes_stable() {
        let (a, b) = (new_token(), new_token());
        assert_ne!(a, b);
        assert_eq!(a.len(), 64);
        assert_eq!(hash_token(&a), hash_token(&a));
        assert_ne!(hash_token(&a), a);
    }
}
