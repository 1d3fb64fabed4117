//! The admin dashboard: sign-in, the experiments overview with its create form, and the router of every `/admin` page.

mod experiment;
mod format;
mod plot;

use super::{
    check_csrf, cookie_value, hash_token, new_token, Admin, AppError, AppState, Caller,
    CreateExperiment, ADMIN_COOKIE, EXTERNAL_ENV,
};
use crate::config::{Combination, ExperimentConfig, FeedbackMode, FeedbackWord, QueryMode};
use crate::store::{now_ms, ExperimentRow, Role};
use crate::worker::WorkerStatus;
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{FromRequestParts, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Form, Router};
use plot::Svg;
use serde::Deserialize;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/admin", get(index))
        .route("/admin/live", get(index_live))
        .route("/admin/login", get(login_page).post(login))
        .route("/admin/logout", post(logout))
        .route("/admin/experiments", post(create_experiment))
        .route("/static/admin.css", get(admin_css))
        .route("/static/admin.js", get(admin_js))
        .merge(experiment::router())
}

/// How long a dashboard sign-in lasts.
const ADMIN_SESSION_S: i64 = 12 * 3600;

// ---- errors and the admin extractor, as HTML ----

/// An error shown as an HTML page (the API's errors are JSON; a browser gets a page).
pub struct PageError(pub AppError);

impl<E: Into<AppError>> From<E> for PageError {
    fn from(e: E) -> PageError {
        PageError(e.into())
    }
}

/// Like `axum::Form`, but a form that cannot be read is the dashboard's error page naming
/// the field (422), not axum's plain text; too large a body stays a 413.
pub struct AdminForm<T>(pub T);

impl<S, T> axum::extract::FromRequest<S> for AdminForm<T>
where
    T: serde::de::DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = PageError;

    async fn from_request(req: axum::extract::Request, state: &S) -> Result<Self, PageError> {
        use axum::extract::rejection::FormRejection;
        match Form::<T>::from_request(req, state).await {
            Ok(Form(value)) => Ok(AdminForm(value)),
            Err(FormRejection::BytesRejection(e)) if e.status().as_u16() == 413 => Err(PageError(
                AppError::PayloadTooLarge("request body too large".into()),
            )),
            Err(e) => Err(PageError(AppError::Unprocessable(format!(
                "this form could not be read: {}",
                e.body_text()
            )))),
        }
    }
}

#[derive(Template, WebTemplate)]
#[template(path = "admin_error.html")]
struct ErrorPage {
    title: String,
    csrf: String,
    status: String,
    message: String,
}

impl IntoResponse for PageError {
    fn into_response(self) -> Response {
        let status = self.0.status_code();
        let message = match &self.0 {
            AppError::Store(e) if super::error::is_storage_full(e) => {
                super::error::log_storage_full(e);
                self.0.message()
            }
            AppError::Store(e) => {
                tracing::error!(error = %e, "database error");
                "Something went wrong on the server; the log has the details.".to_string()
            }
            AppError::Internal(e) => {
                tracing::error!(error = %e, "internal error");
                "Something went wrong on the server; the log has the details.".to_string()
            }
            other => other.to_string(),
        };
        let page = ErrorPage {
            title: format!("{} — Clicker admin", status.as_str()),
            csrf: String::new(),
            status: format!(
                "{} {}",
                status.as_str(),
                status.canonical_reason().unwrap_or("")
            ),
            message,
        };
        no_store((status, page).into_response())
    }
}

/// The admin, for pages: no or an unknown cookie redirects to the sign-in page, a
/// trainer's credentials get an HTML 403.
pub struct AdminPage(pub Caller);

impl AdminPage {
    /// The anti-CSRF token every form of the page carries.
    pub fn csrf(&self) -> String {
        self.0.csrf.clone().unwrap_or_default()
    }

    /// Refuses a form whose `csrf` field does not match the session.
    pub fn check(&self, sent: &str) -> Result<(), PageError> {
        check_csrf(&self.0, sent).map_err(PageError)
    }
}

impl FromRequestParts<AppState> for AdminPage {
    type Rejection = Response;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Response> {
        match Admin::from_request_parts(parts, state).await {
            Ok(Admin(caller)) => Ok(AdminPage(caller)),
            Err(AppError::Unauthorized(_)) => Err(Redirect::to("/admin/login").into_response()),
            Err(e) => Err(PageError(e).into_response()),
        }
    }
}

/// Dashboard pages hold secrets (join links) and live figures: never cached.
fn no_store(mut response: Response) -> Response {
    response
        .headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    response
}

fn page(status: StatusCode, template: impl IntoResponse) -> Response {
    no_store((status, template).into_response())
}

// ---- sign-in ----

#[derive(Template, WebTemplate)]
#[template(path = "admin_login.html")]
struct LoginPage {
    title: String,
    csrf: String,
    message: Option<String>,
}

fn login_form(status: StatusCode, message: Option<String>) -> Response {
    page(
        status,
        LoginPage {
            title: "Sign in — Clicker admin".into(),
            csrf: String::new(),
            message,
        },
    )
}

async fn login_page() -> Response {
    login_form(StatusCode::OK, None)
}

#[derive(Debug, Deserialize)]
struct LoginForm {
    #[serde(default)]
    token: String,
}

async fn login(
    State(state): State<AppState>,
    headers: HeaderMap,
    AdminForm(form): AdminForm<LoginForm>,
) -> Result<Response, PageError> {
    // Browsers send `Origin` on every cross-site POST: a sign-in posted from another
    // site's page is refused (login CSRF).
    if !super::public::same_origin(&state.config, &headers) {
        return Err(PageError(AppError::Forbidden(
            "cross-origin sign-in refused: sign in from Clicker's own page".into(),
        )));
    }
    let token = form.token.trim();
    let admin = if token.is_empty() {
        None
    } else {
        state
            .store
            .trainer_by_token_hash(&hash_token(token))
            .await?
            .filter(|t| t.role == Role::Admin)
    };
    let Some(admin) = admin else {
        return Ok(login_form(
            StatusCode::UNAUTHORIZED,
            Some("That is not the admin token. It is printed when the server starts (or set with CLICKER_ADMIN_TOKEN).".into()),
        ));
    };
    let session = new_token();
    state
        .store
        .create_session(
            admin.id,
            &hash_token(&session),
            Some(now_ms() + ADMIN_SESSION_S * 1000),
        )
        .await?;
    tracing::info!("admin signed in to the dashboard");
    let secure = super::auth::secure_attribute(&state.config, &headers);
    let cookie = format!(
        "{ADMIN_COOKIE}={session}; Path=/admin; HttpOnly; SameSite=Strict; Max-Age={ADMIN_SESSION_S}{secure}"
    );
    let cookie = HeaderValue::from_str(&cookie)
        .map_err(|e| AppError::Internal(anyhow::anyhow!("bad cookie header: {e}")))?;
    let mut response = Redirect::to("/admin").into_response();
    response.headers_mut().insert(header::SET_COOKIE, cookie);
    Ok(response)
}

/// A form that carries nothing but the anti-CSRF token.
#[derive(Debug, Deserialize)]
pub struct CsrfForm {
    #[serde(default)]
    pub csrf: String,
}

async fn logout(
    State(state): State<AppState>,
    admin: AdminPage,
    headers: HeaderMap,
    AdminForm(form): AdminForm<CsrfForm>,
) -> Result<Response, PageError> {
    admin.check(&form.csrf)?;
    if let Some(session) = cookie_value(&headers, ADMIN_COOKIE) {
        state.store.delete_session(&hash_token(&session)).await?;
    }
    let mut response = Redirect::to("/admin/login").into_response();
    response.headers_mut().insert(
        header::SET_COOKIE,
        HeaderValue::from_static(
            "clicker_admin=; Path=/admin; HttpOnly; SameSite=Strict; Max-Age=0",
        ),
    );
    Ok(response)
}

// ---- the overview ----

/// One experiment's line on the overview.
struct ExperimentCard {
    id: i64,
    name: String,
    env: String,
    status: &'static str,
    /// What its worker does, in a word or two, and in a sentence (the cell's tooltip).
    worker: Option<WorkerStatus>,
    labels: i64,
    /// Good / bad presses on `/watch`.
    presses: i64,
    labels_last_hour: i64,
    open_tasks: i64,
    leases: i64,
    /// "v3", or "—" for an external experiment (its client trains).
    policy_version: String,
    reward_version: String,
    mean_true_return: String,
    spark: Svg,
}

struct Choice {
    value: String,
    selected: bool,
}

/// An option whose text says more than its value.
struct Described {
    value: &'static str,
    text: &'static str,
    selected: bool,
}

/// The watch page's words the form offers: [`crate::config::VOCABULARY_PRESETS`], described.
const WORDS: [(&str, &str); 2] = [
    ("good_bad", "good / bad (±1)"),
    (
        "graded",
        "graded: Excellent +10, Good +5, Bad −5, Terrible −10, Goal +100",
    ),
];

/// How presses may teach the agent, as the form offers them ([`Combination::NAMES`]).
const RULES: [(&str, &str); 6] = [
    ("tamer", "TAMER: the agent acts greedily on Ĥ"),
    ("reward_shaping", "reward shaping: PPO on r̂ + β·Ĥ"),
    (
        "action_biasing",
        "action biasing: β·Ĥ added to PPO's logits when acting",
    ),
    (
        "control_sharing",
        "control sharing: argmax Ĥ with probability β",
    ),
    ("q_augmentation", "Q augmentation: β·Ĥ in PPO's advantages"),
    (
        "policy_shaping",
        "policy shaping (C = 0.8), discrete actions",
    ),
];

fn described(options: &[(&'static str, &'static str)], picked: &str) -> Vec<Described> {
    options
        .iter()
        .map(|&(value, text)| Described {
            value,
            text,
            selected: value == picked.trim(),
        })
        .collect()
}

#[derive(Template, WebTemplate)]
#[template(path = "admin_index.html")]
struct IndexPage {
    title: String,
    csrf: String,
    /// [`IndexLive`], rendered.
    live: String,
    form: ExperimentForm,
    envs: Vec<Choice>,
    queries: Vec<Choice>,
    feedbacks: Vec<Choice>,
    words: Vec<Described>,
    rules: Vec<Described>,
    error: Option<String>,
}

/// The overview's table of experiments, which changes as they run: the page's script
/// fetches it again every few seconds (`/admin/live`), leaving the create form alone.
#[derive(Template)]
#[template(path = "admin_index_live.html")]
struct IndexLive {
    experiments: Vec<ExperimentCard>,
}

impl IndexLive {
    async fn now(state: &AppState) -> Result<String, AppError> {
        let mut experiments = Vec::new();
        for row in state.store.list_experiments().await? {
            experiments.push(experiment_card(state, &row).await?);
        }
        rendered(&IndexLive { experiments })
    }
}

/// A page's changing part as HTML, for its page to embed and its script to fetch again.
fn rendered(part: &impl Template) -> Result<String, AppError> {
    part.render()
        .map_err(|e| AppError::Internal(anyhow::anyhow!("cannot render the page: {e}")))
}

/// A page's changing part alone, as its script fetches it.
fn live_part(html: String) -> Response {
    page(
        StatusCode::OK,
        ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], html),
    )
}

/// The create-experiment form as typed: every field text, so a refused form comes back as it was.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default)]
pub struct ExperimentForm {
    pub csrf: String,
    pub name: String,
    pub env: String,
    pub redundancy: String,
    pub gold_rate: String,
    pub quota: String,
    pub watch_quota_seconds: String,
    pub completion_code: String,
    pub instructions: String,
    pub total_labels: String,
    pub total_timesteps: String,
    pub seed: String,
    pub query: String,
    pub feedback: String,
    /// A vocabulary preset's name; blank: good / bad.
    pub words: String,
    /// A combination rule's name; blank: TAMER alone, reward shaping with both kinds.
    pub rule: String,
}

impl ExperimentForm {
    /// The blank form, showing the defaults a new experiment gets.
    fn with_defaults() -> ExperimentForm {
        let d = ExperimentConfig::default();
        let opt = |v: Option<usize>| v.map(|v| v.to_string()).unwrap_or_default();
        ExperimentForm {
            env: "cartpole".into(),
            redundancy: d.redundancy.to_string(),
            gold_rate: d.gold_rate.to_string(),
            quota: opt(d.quota),
            completion_code: d.completion_code.unwrap_or_default(),
            total_labels: opt(d.total_labels),
            total_timesteps: d.total_timesteps.map(|v| v.to_string()).unwrap_or_default(),
            seed: d.seed.to_string(),
            query: query_name(d.query).into(),
            feedback: d.feedback.as_str().into(),
            ..ExperimentForm::default()
        }
    }

    /// The request the form describes; a blank field keeps its default.
    fn parse(&self) -> Result<CreateExperiment, AppError> {
        let mut config = ExperimentConfig::default();
        if let Some(v) = number(&self.redundancy, "redundancy")? {
            config.redundancy = v;
        }
        if let Some(v) = number(&self.gold_rate, "gold rate")? {
            config.gold_rate = v;
        }
        if let Some(v) = number(&self.quota, "quota")? {
            config.quota = Some(v);
        }
        if let Some(v) = number(&self.watch_quota_seconds, "watch quota")? {
            config.watch_quota_seconds = Some(v);
        }
        let code = self.completion_code.trim();
        if !code.is_empty() {
            config.completion_code = Some(code.to_string());
        }
        config.instructions = self.instructions.trim().replace("\r\n", "\n");
        if let Some(v) = number(&self.total_labels, "total labels")? {
            config.total_labels = Some(v);
        }
        if let Some(v) = number(&self.total_timesteps, "total timesteps")? {
            config.total_timesteps = Some(v);
        }
        if let Some(v) = number(&self.seed, "seed")? {
            config.seed = v;
        }
        config.query = match self.query.trim() {
            "" | "disagreement" => QueryMode::Disagreement,
            "uniform" => QueryMode::Uniform,
            other => {
                return Err(AppError::Unprocessable(format!(
                    "query mode must be disagreement or uniform; got {other:?}"
                )))
            }
        };
        let feedback = self.feedback.trim();
        if !feedback.is_empty() {
            config.feedback = FEEDBACK_MODES
                .into_iter()
                .find(|mode| mode.as_str() == feedback)
                .ok_or_else(|| {
                    AppError::Unprocessable(format!(
                        "feedback must be pairs, evaluative or both; got {feedback:?}"
                    ))
                })?;
        }
        let words = self.words.trim();
        if !words.is_empty() {
            config.evaluative.vocabulary = FeedbackWord::preset(words).ok_or_else(|| {
                AppError::Unprocessable(format!(
                    "words must be one of {}; got {words:?}",
                    crate::config::VOCABULARY_PRESETS.join(", ")
                ))
            })?;
        }
        let rule = self.rule.trim();
        if !rule.is_empty() {
            config.evaluative.combination = Combination::named(rule).ok_or_else(|| {
                AppError::Unprocessable(format!(
                    "the rule must be one of {}; got {rule:?}",
                    Combination::NAMES.join(", ")
                ))
            })?;
        }
        Ok(CreateExperiment {
            name: self.name.clone(),
            env: self.env.trim().to_string(),
            config,
        })
    }
}

/// The feedback kinds the create form offers, in its order.
const FEEDBACK_MODES: [FeedbackMode; 3] = [
    FeedbackMode::Pairs,
    FeedbackMode::Evaluative,
    FeedbackMode::Both,
];

fn query_name(q: QueryMode) -> &'static str {
    match q {
        QueryMode::Disagreement => "disagreement",
        QueryMode::Uniform => "uniform",
    }
}

/// A form field as a number; blank is `None`.
fn number<T: std::str::FromStr>(raw: &str, field: &str) -> Result<Option<T>, AppError> {
    let raw = raw.trim();
    if raw.is_empty() {
        return Ok(None);
    }
    raw.parse().map(Some).map_err(|_| {
        AppError::Unprocessable(format!("{field} must be a number in range; got {raw:?}"))
    })
}

/// A model's version for the overview: "—" where the client trains its own (external).
fn version_text(row: &ExperimentRow, version: i64) -> String {
    if row.env_id == EXTERNAL_ENV {
        "—".to_string()
    } else {
        format!("v{version}")
    }
}

async fn experiment_card(
    state: &AppState,
    row: &ExperimentRow,
) -> Result<ExperimentCard, AppError> {
    let store = &state.store;
    let now = now_ms();
    let hour = 3_600_000;
    let buckets = store.label_buckets(row.id, now - 24 * hour, hour).await?;
    let mut per_hour = vec![0.0; 24];
    for b in &buckets {
        let i = ((b.start_ms - (now - 24 * hour)) / hour) as usize;
        if let Some(slot) = per_hour.get_mut(i) {
            *slot = b.labels as f64;
        }
    }
    let mean_true_return = store
        .latest_metric(row.id, "mean_true_return")
        .await?
        .map_or_else(|| "—".to_string(), |m| format!("{:.1}", m.value));
    Ok(ExperimentCard {
        id: row.id.0,
        name: row.name.clone(),
        env: row.env_id.clone(),
        status: row.status.as_str(),
        worker: state.workers.status(row.id),
        labels: store.count_labels(row.id).await?,
        presses: store.count_presses(row.id).await?,
        labels_last_hour: store.count_labels_since(row.id, now - hour).await?,
        open_tasks: store.count_open_tasks(row.id).await?,
        leases: store.count_live_leases(row.id, now).await?,
        policy_version: version_text(row, row.policy_version),
        reward_version: version_text(row, row.reward_model_version),
        mean_true_return,
        spark: plot::sparkline(
            &format!(
                "labels per hour over the last 24 hours: {}",
                buckets.iter().map(|b| b.labels).sum::<i64>()
            ),
            &per_hour,
        ),
    })
}

async fn index_page(
    state: &AppState,
    admin: &AdminPage,
    form: ExperimentForm,
    error: Option<String>,
) -> Result<IndexPage, AppError> {
    let live = IndexLive::now(state).await?;
    let envs = crate::sim::ENV_IDS
        .iter()
        .copied()
        .chain([EXTERNAL_ENV])
        .map(|id| Choice {
            value: id.to_string(),
            selected: id == form.env.trim(),
        })
        .collect();
    let queries = [QueryMode::Disagreement, QueryMode::Uniform]
        .into_iter()
        .map(|q| Choice {
            value: query_name(q).to_string(),
            selected: query_name(q) == form.query.trim(),
        })
        .collect();
    let feedbacks = FEEDBACK_MODES
        .into_iter()
        .map(|mode| Choice {
            value: mode.as_str().to_string(),
            selected: mode.as_str() == form.feedback.trim(),
        })
        .collect();
    let (words, rules) = (
        described(&WORDS, &form.words),
        described(&RULES, &form.rule),
    );
    Ok(IndexPage {
        title: "Experiments — Clicker admin".into(),
        csrf: admin.csrf(),
        live,
        form,
        envs,
        queries,
        feedbacks,
        words,
        rules,
        error,
    })
}

async fn index(State(state): State<AppState>, admin: AdminPage) -> Result<Response, PageError> {
    let page_ = index_page(&state, &admin, ExperimentForm::with_defaults(), None).await?;
    Ok(page(StatusCode::OK, page_))
}

/// The overview's table alone, for its script to put in place.
async fn index_live(
    State(state): State<AppState>,
    _admin: AdminPage,
) -> Result<Response, PageError> {
    Ok(live_part(IndexLive::now(&state).await?))
}

async fn create_experiment(
    State(state): State<AppState>,
    admin: AdminPage,
    AdminForm(form): AdminForm<ExperimentForm>,
) -> Result<Response, PageError> {
    admin.check(&form.csrf)?;
    let created = match form.parse() {
        Ok(req) => state.create_experiment(&req).await,
        Err(e) => Err(e),
    };
    match created {
        Ok(row) => Ok(Redirect::to(&format!("/admin/experiments/{}", row.id)).into_response()),
        Err(e @ (AppError::Unprocessable(_) | AppError::Conflict(_) | AppError::BadRequest(_))) => {
            let status = e.status_code();
            let page_ = index_page(&state, &admin, form, Some(e.to_string())).await?;
            Ok(page(status, page_))
        }
        Err(e) => Err(PageError(e)),
    }
}

async fn admin_js(headers: HeaderMap) -> Response {
    super::assets::ADMIN_JS.respond(&headers)
}

async fn admin_css(headers: HeaderMap) -> Response {
    super::assets::ADMIN_CSS.respond(&headers)
}
