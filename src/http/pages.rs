//! Pages for people: where to go next, joining by invite or recruiting platform, instructions, /label, /watch, and the completion page, with the trainer session cookie.

use super::auth::{secure_attribute, session_cookie};
use super::crowd::{self, experiment_config};
use super::watch::watch_experiment;
use super::{
    check_csrf, hash_token, new_token, AppError, AppState, Caller, MaybeCaller, SESSION_COOKIE,
};
use crate::config::{ExperimentConfig, FeedbackMode};
use crate::domain::{ExperimentId, TrainerId};
use crate::store::{
    CompletedBy, ExperimentRow, InviteRefusal, NewEnrolment, NewTrainer, TrainerRow, TrainerStatus,
};
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::rejection::QueryRejection;
use axum::extract::{FromRequestParts, Path, Query, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::get;
use axum::{Form, Router};
use serde::Deserialize;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", get(home))
        .route("/label", get(label_page))
        .route("/watch", get(watch_page))
        .route("/join/{code}", get(join))
        .route(
            "/instructions",
            get(instructions_page).post(instructions_read),
        )
        .route("/done", get(done_page))
        .route("/static/player.js", get(player_js))
        .route("/static/label.js", get(label_js))
        .route("/static/watch.js", get(watch_js))
        .route("/static/style.css", get(style_css))
}

#[derive(Template, WebTemplate)]
#[template(path = "label_pair.html")]
struct LabelPairPage {
    title: String,
    /// The experiment this page labels for; empty: any running experiment.
    experiment: String,
    labels: i64,
    quota: Option<usize>,
    /// The experiment also takes good / bad presses: a link to /watch.
    watch_link: Option<String>,
}

/// One button of the watch page.
struct WordButton {
    word: String,
    label: String,
    key: String,
    /// The value as shown, e.g. "+1" or "−5".
    value_text: String,
    /// "positive", "negative" or "neutral", for the button's colour.
    tone: &'static str,
}

#[derive(Template, WebTemplate)]
#[template(path = "label_watch.html")]
struct LabelWatchPage {
    title: String,
    experiment: i64,
    words: Vec<WordButton>,
    /// Presses this trainer has given in this experiment so far.
    presses: i64,
    /// The experiment also takes comparisons of pairs: a link to /label.
    label_link: Option<String>,
    /// How often the page reports progress ([`crate::config::WATCH_REPORT_SECONDS`]), ms.
    report_ms: u64,
    /// How long before a clip's end it fetches the next
    /// ([`crate::config::WATCH_PREFETCH_SECONDS`]), ms.
    prefetch_ms: u64,
    /// Seconds this trainer has watched, and the experiment's watch quota (0: none).
    watched_seconds: u64,
    watch_quota_seconds: u64,
}

/// A page that only says something: a refused invite, an MTurk preview, an error.
#[derive(Template, WebTemplate)]
#[template(path = "message.html")]
struct MessagePage {
    title: String,
    heading: String,
    message: String,
    /// Where to go from here: (href, text).
    links: Vec<(String, String)>,
}

#[derive(Template, WebTemplate)]
#[template(path = "instructions.html")]
struct InstructionsPage {
    title: String,
    experiment: i64,
    /// Rendered from the experiment's Markdown with raw HTML and script links removed.
    body_html: String,
    csrf: String,
    /// The experiment takes both kinds of feedback: a second button starts on /watch.
    both: bool,
    /// It takes only presses: the button says so.
    watch_only: bool,
}

#[derive(Template, WebTemplate)]
#[template(path = "done.html")]
struct DonePage {
    title: String,
    completed: bool,
    labels: i64,
    quota: Option<usize>,
    /// Whole seconds watched, and the watch quota in whole seconds, if there is one.
    watched_seconds: u64,
    watch_quota_seconds: Option<u64>,
    /// Not completed: the pages whose part is not done yet, with what is left there.
    left: Vec<(String, String)>,
    code: Option<String>,
    /// Where the platform wants the participant sent back, if it has such a link.
    return_url: Option<String>,
    platform: Option<String>,
    /// Not completed: the heading ("Not finished yet", or why nothing is left to do).
    heading: String,
    /// Why the page says what it does when that is not the plain quota (the study ended on
    /// them, the quota was raised after they completed, they are paused).
    note: Option<String>,
}

fn message(status: StatusCode, heading: &str, text: &str) -> Response {
    let page = MessagePage {
        title: format!("{heading} — Clicker"),
        heading: heading.into(),
        message: text.into(),
        links: Vec::new(),
    };
    (status, page).into_response()
}

/// The page a trainer starts on in an experiment: /watch when it takes only presses,
/// else /label (which links to /watch when it takes both).
fn start_path(id: ExperimentId, config: &ExperimentConfig) -> String {
    match config.feedback {
        FeedbackMode::Evaluative => format!("/watch?experiment={id}"),
        FeedbackMode::Pairs | FeedbackMode::Both => format!("/label?experiment={id}"),
    }
}

/// One year: the session outlives a study; it is only an identity, not a privilege.
const SESSION_MAX_AGE_S: u64 = 365 * 24 * 3600;

/// The visitor's trainer identity from their session cookie, if it is still valid.
async fn session_trainer(
    state: &AppState,
    headers: &HeaderMap,
) -> Result<Option<TrainerRow>, AppError> {
    match session_cookie(headers) {
        Some(token) => Ok(state
            .store
            .trainer_by_token_hash(&hash_token(&token))
            .await?),
        None => Ok(None),
    }
}

fn session_cookie_header(
    token: &str,
    config: &crate::config::Config,
    headers: &HeaderMap,
) -> Result<HeaderValue, AppError> {
    let secure = secure_attribute(config, headers);
    let cookie = format!(
        "{SESSION_COOKIE}={token}; Path=/; Max-Age={SESSION_MAX_AGE_S}; HttpOnly; SameSite=Lax{secure}"
    );
    HeaderValue::from_str(&cookie)
        .map_err(|e| AppError::Internal(anyhow::anyhow!("bad cookie header: {e}")))
}

/// The page of a visitor whose browser did not send back the cookie `/join` just set
/// (cookies blocked, some private modes): without it every page would make them a new
/// anonymous trainer and their work would match nobody.
async fn cookie_missing(
    state: &AppState,
    headers: &HeaderMap,
    query: &ExperimentQuery,
) -> Result<Option<Response>, AppError> {
    if query.joined.is_none() || session_trainer(state, headers).await?.is_some() {
        return Ok(None);
    }
    Ok(Some(message(
        StatusCode::BAD_REQUEST,
        "Cookies needed",
        "This study keeps your place with a cookie, and your browser did not send it back. \
         Allow cookies for this site (or leave private browsing), then open the study link \
         you were given again.",
    )))
}

/// Makes sure the visitor has a trainer identity; returns it and the Set-Cookie for a new one.
async fn ensure_session(
    state: &AppState,
    headers: &HeaderMap,
) -> Result<(TrainerId, Option<HeaderValue>), AppError> {
    if let Some(trainer) = session_trainer(state, headers).await? {
        return Ok((trainer.id, None));
    }
    let token = new_token();
    let id = state.store.create_visitor(&hash_token(&token)).await?;
    Ok((
        id,
        Some(session_cookie_header(&token, &state.config, headers)?),
    ))
}

fn with_cookie(mut response: Response, cookie: Option<HeaderValue>) -> Response {
    if let Some(cookie) = cookie {
        response.headers_mut().insert(header::SET_COOKIE, cookie);
    }
    response
        .headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    response
}

#[derive(Debug, Deserialize)]
struct ExperimentQuery {
    experiment: Option<String>,
    /// Set by `/join`'s redirect: the visitor was just given a session cookie.
    joined: Option<String>,
}

/// A page's `?experiment=` query; one that cannot be read (e.g. `experiment` given twice)
/// is a "Bad link" page, not axum's plain-text 400.
struct PageQuery(ExperimentQuery);

impl FromRequestParts<AppState> for PageQuery {
    type Rejection = Response;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Response> {
        match Query::<ExperimentQuery>::from_request_parts(parts, state).await {
            Ok(Query(query)) => Ok(PageQuery(query)),
            Err(rejection) => Err(message(
                StatusCode::BAD_REQUEST,
                "Bad link",
                &format!(
                    "This link's address cannot be read ({}). Open the link you were given again.",
                    rejection.body_text()
                ),
            )),
        }
    }
}

/// `?experiment=N`, or `None`; garbage is a 400 page, not a 500.
fn experiment_param(query: &ExperimentQuery) -> Result<Option<ExperimentId>, Response> {
    match query.experiment.as_deref() {
        None | Some("") => Ok(None),
        Some(raw) => raw
            .parse::<i64>()
            .ok()
            .filter(|id| *id > 0)
            .map(|id| Some(ExperimentId(id)))
            .ok_or_else(|| {
                message(
                    StatusCode::BAD_REQUEST,
                    "Bad link",
                    "The experiment number in this link is not valid.",
                )
            }),
    }
}

async fn label_page(
    State(state): State<AppState>,
    headers: HeaderMap,
    PageQuery(query): PageQuery,
) -> Result<Response, AppError> {
    let asked = match experiment_param(&query) {
        Ok(asked) => asked,
        Err(page) => return Ok(page),
    };
    if let Some(page) = cookie_missing(&state, &headers, &query).await? {
        return Ok(page);
    }
    let (trainer, set_cookie) = ensure_session(&state, &headers).await?;
    let scope = crowd::scope(&state, trainer, asked).await?;
    let mut page = LabelPairPage {
        title: "Which clip is better? — Clicker".into(),
        experiment: String::new(),
        labels: 0,
        quota: None,
        watch_link: None,
    };
    if let Some(id) = scope {
        let Some(row) = state.store.experiment(id).await? else {
            let page = message(
                StatusCode::NOT_FOUND,
                "No such study",
                "This link points to a study that does not exist (any more).",
            );
            return Ok(with_cookie(page, set_cookie));
        };
        let config = experiment_config(&row);
        if !config.feedback.wants_pairs()
            || crowd::awaiting_first_presses(&state, id, &config).await?
        {
            let to = format!("/watch?experiment={id}");
            return Ok(with_cookie(Redirect::to(&to).into_response(), set_cookie));
        }
        // Opening an experiment's page makes the visitor one of its trainers, so its
        // instructions, quota and completion code apply to them.
        if let Some(to) = enrol_until_instructions(&state, trainer, id, &config).await? {
            return Ok(with_cookie(Redirect::to(&to).into_response(), set_cookie));
        }
        let progress = crowd::progress(&state, trainer, &row).await?;
        if progress.completed {
            let to = format!("/done?experiment={id}");
            return Ok(with_cookie(Redirect::to(&to).into_response(), set_cookie));
        }
        page.experiment = id.to_string();
        page.labels = progress.labels;
        page.quota = progress.quota;
        page.watch_link = config
            .feedback
            .wants_presses()
            .then(|| format!("/watch?experiment={id}"));
    }
    Ok(with_cookie(page.into_response(), set_cookie))
}

/// `/`: where to go next. A trainer in an experiment that takes only presses goes to
/// /watch, one that takes both chooses, everyone else labels pairs.
async fn home(
    State(state): State<AppState>,
    headers: HeaderMap,
    PageQuery(query): PageQuery,
) -> Result<Response, AppError> {
    let asked = match experiment_param(&query) {
        Ok(asked) => asked,
        Err(page) => return Ok(page),
    };
    let scope = match session_trainer(&state, &headers).await? {
        Some(trainer) => crowd::scope(&state, trainer.id, asked).await?,
        None => asked,
    };
    let Some(row) = (match scope {
        Some(id) => state.store.experiment(id).await?,
        None => None,
    }) else {
        return Ok(Redirect::to("/label").into_response());
    };
    let config = experiment_config(&row);
    if config.feedback != FeedbackMode::Both {
        return Ok(Redirect::to(&start_path(row.id, &config)).into_response());
    }
    if crowd::awaiting_first_presses(&state, row.id, &config).await? {
        let to = format!("/watch?experiment={}", row.id);
        return Ok(Redirect::to(&to).into_response());
    }
    let page = MessagePage {
        title: "Where to start — Clicker".into(),
        heading: "Two ways to help".into(),
        message: "Compare pairs of short clips and say which is better, or watch the agent \
                  act and press good or bad while it does."
            .into(),
        links: vec![
            (
                format!("/label?experiment={}", row.id),
                "Compare pairs of clips".into(),
            ),
            (
                format!("/watch?experiment={}", row.id),
                "Watch and press good / bad".into(),
            ),
        ],
    };
    Ok(with_cookie(page.into_response(), None))
}

fn word_button(w: &crate::config::FeedbackWord) -> WordButton {
    let value_text = if w.value > 0.0 {
        format!("+{}", w.value)
    } else if w.value < 0.0 {
        format!("\u{2212}{}", -w.value)
    } else {
        "0".into()
    };
    WordButton {
        word: w.word.clone(),
        label: w.label.clone(),
        key: w.key.clone(),
        value_text,
        tone: if w.value > 0.0 {
            "positive"
        } else if w.value < 0.0 {
            "negative"
        } else {
            "neutral"
        },
    }
}

/// `/watch`: the agent plays continuously and the trainer presses good / bad (or the
/// experiment's other words) while it does.
async fn watch_page(
    State(state): State<AppState>,
    headers: HeaderMap,
    PageQuery(query): PageQuery,
) -> Result<Response, AppError> {
    let asked = match experiment_param(&query) {
        Ok(asked) => asked,
        Err(page) => return Ok(page),
    };
    if let Some(page) = cookie_missing(&state, &headers, &query).await? {
        return Ok(page);
    }
    let (trainer, set_cookie) = ensure_session(&state, &headers).await?;
    let row = match watch_experiment(&state, trainer, asked).await {
        Ok(row) => row,
        Err(AppError::NotFound(_)) => {
            let page = if asked.is_some() {
                message(
                    StatusCode::NOT_FOUND,
                    "No such study",
                    "This link points to a study that does not exist (any more).",
                )
            } else {
                message(
                    StatusCode::NOT_FOUND,
                    "Nothing to watch",
                    "No study is asking for good / bad feedback right now.",
                )
            };
            return Ok(with_cookie(page, set_cookie));
        }
        Err(e) => return Err(e),
    };
    let id = row.id;
    let config = experiment_config(&row);
    if !config.feedback.wants_presses() {
        let page = MessagePage {
            title: "Compare clips instead — Clicker".into(),
            heading: "This study compares clips".into(),
            message: "This study asks you to pick the better of two clips, not to press good \
                      or bad while the agent plays."
                .into(),
            links: vec![(
                format!("/label?experiment={id}"),
                "Compare pairs of clips".into(),
            )],
        };
        return Ok(with_cookie(
            (StatusCode::CONFLICT, page).into_response(),
            set_cookie,
        ));
    }
    if let Some(to) = enrol_until_instructions(&state, trainer, id, &config).await? {
        return Ok(with_cookie(Redirect::to(&to).into_response(), set_cookie));
    }
    let progress = crowd::progress(&state, trainer, &row).await?;
    if progress.watching_met() {
        let to = format!("/done?experiment={id}");
        return Ok(with_cookie(Redirect::to(&to).into_response(), set_cookie));
    }
    // While the presses that come first are awaited there are no pairs to compare yet.
    let compare_pairs = config.feedback.wants_pairs()
        && !crowd::awaiting_first_presses(&state, id, &config).await?;
    let page = LabelWatchPage {
        title: "Watch and judge — Clicker".into(),
        experiment: id.0,
        words: config
            .evaluative
            .vocabulary
            .iter()
            .map(word_button)
            .collect(),
        presses: state.store.count_presses_by(trainer, id).await?,
        label_link: compare_pairs.then(|| format!("/label?experiment={id}")),
        report_ms: (crate::config::WATCH_REPORT_SECONDS * 1000.0) as u64,
        prefetch_ms: (crate::config::WATCH_PREFETCH_SECONDS * 1000.0) as u64,
        watched_seconds: progress.watched_seconds as u64,
        watch_quota_seconds: progress.watch_quota_seconds.map_or(0, |q| q.ceil() as u64),
    };
    Ok(with_cookie(page.into_response(), set_cookie))
}

/// Longest platform id accepted (Prolific ids are 24 hex characters, MTurk's about 30).
const MAX_PLATFORM_ID: usize = 128;

/// The recruiting platform's ids in a join link: (platform, person, study, session).
type PlatformIds = (&'static str, String, Option<String>, Option<String>);

/// The recruiting platform's ids in a join link's query, with its keys matched as the
/// platforms write them or in lower case (`prolific_pid`). A link that carries Prolific's
/// study or session id but not the person's (an unfilled `PROLIFIC_PID=`), MTurk's `hitId`
/// but no `workerId`, or one key twice with two values, is refused: enrolled anonymously,
/// the participant could label to the quota and the researcher could not match their work
/// to a submission. (Other recruiters' keys, e.g. CloudResearch's `assignmentId` with its
/// `participantId`, are left alone.)
fn platform_ids(params: &[(String, String)]) -> Result<Option<PlatformIds>, String> {
    let get = |key: &str| -> Result<Option<String>, String> {
        let mut found: Option<&String> = None;
        for (k, v) in params {
            if k != key && *k != key.to_ascii_lowercase() {
                continue;
            }
            match found {
                Some(earlier) if earlier != v => {
                    return Err(format!(
                        "{key} is in the link twice, with two values; open the study again \
                         from the page that sent you"
                    ))
                }
                _ => found = Some(v),
            }
        }
        match found {
            None => Ok(None),
            Some(v) if v.is_empty() => Ok(None),
            Some(v)
                if v.len() <= MAX_PLATFORM_ID
                    && v.bytes()
                        .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_') =>
            {
                Ok(Some(v.clone()))
            }
            Some(_) => Err(format!(
                "{key} must be 1-{MAX_PLATFORM_ID} letters, digits, '-' or '_'"
            )),
        }
    };
    let has = |key: &str| {
        params
            .iter()
            .any(|(k, _)| k == key || *k == key.to_ascii_lowercase())
    };
    let (study, session) = (get("STUDY_ID")?, get("SESSION_ID")?);
    if let Some(pid) = get("PROLIFIC_PID")? {
        return Ok(Some(("prolific", pid, study, session)));
    }
    if has("PROLIFIC_PID") || study.is_some() || session.is_some() {
        return Err(
            "this Prolific link has no PROLIFIC_PID, so your answers could not be matched to \
             your submission; open the study again from Prolific"
                .into(),
        );
    }
    let (hit, assignment) = (get("hitId")?, get("assignmentId")?);
    if let Some(worker) = get("workerId")? {
        return Ok(Some(("mturk", worker, hit, assignment)));
    }
    if has("workerId") || hit.is_some() {
        return Err(
            "this MTurk link has no workerId, so your answers could not be matched to your \
             assignment; open the study again from the HIT"
                .into(),
        );
    }
    Ok(None)
}

/// MTurk shows a HIT's page before it is accepted with this in place of the assignment id.
const MTURK_PREVIEW: &str = "ASSIGNMENT_ID_NOT_AVAILABLE";

/// `/join/{code}`: the link researchers hand out, or paste into Prolific / MTurk (which
/// append their ids). One click: it finds or makes the trainer, enrols them (counting one
/// use of the invite), sets the session cookie and sends them on to the instructions or
/// the first task. A GET, because that is what platforms open.
async fn join(
    State(state): State<AppState>,
    Path(code): Path<String>,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
    headers: HeaderMap,
) -> Result<Response, AppError> {
    if code.is_empty() || code.len() > 128 {
        return Ok(message(
            StatusCode::NOT_FOUND,
            "Invite not found",
            "This invite link is not valid. Check that you copied all of it.",
        ));
    }
    let code_hash = hash_token(&code);
    let (invite, used_up) = match state.store.usable_invite(&code_hash).await? {
        Ok(invite) => (invite, false),
        // Used up, a link still lets in whoever joined the study before (a participant
        // coming back, perhaps on another device); nobody new.
        Err(InviteRefusal::UsedUp) => match state.store.invite_by_code(&code_hash).await? {
            Some(invite) => (invite, true),
            None => return Ok(used_up_page()),
        },
        Err(refusal) => {
            let (status, text) = match refusal {
                InviteRefusal::Unknown => (
                    StatusCode::NOT_FOUND,
                    "This invite link is not valid. Check that you copied all of it.",
                ),
                InviteRefusal::Expired => (StatusCode::GONE, "This invite link has expired."),
                InviteRefusal::UsedUp => return Ok(used_up_page()),
                InviteRefusal::Revoked => {
                    (StatusCode::GONE, "This invite link has been withdrawn.")
                }
            };
            return Ok(message(status, "Invite not usable", text));
        }
    };
    let params = query.map(|Query(q)| q).unwrap_or_default();
    // MTurk previews a HIT with this assignment id and no workerId (it does not know the
    // worker yet): nobody is enrolled and no use of the link is counted.
    if params
        .iter()
        .any(|(k, v)| (k == "assignmentId" || k == "assignmentid") && v == MTURK_PREVIEW)
    {
        return Ok(message(
            StatusCode::OK,
            "Preview",
            "This is a preview of the HIT. Accept the HIT on MTurk first, then open this \
             link to start.",
        ));
    }
    let ids = match platform_ids(&params) {
        Ok(ids) => ids,
        Err(e) => return Ok(message(StatusCode::BAD_REQUEST, "Bad link", &e)),
    };
    let cookie_trainer = session_trainer(&state, &headers).await?;
    // Who this is: the platform's id wins (the same person on a new device), then the
    // browser's session, then a new trainer.
    let (trainer, new_token_value) = match &ids {
        Some((platform, person, _, _)) => {
            match state.store.trainer_by_external_id(platform, person).await? {
                Some(known) if cookie_trainer.as_ref().is_some_and(|c| c.id == known.id) => {
                    (known.id, None)
                }
                Some(known) => {
                    // No new sign-in for someone a used-up link will not let in.
                    if used_up && !is_enrolled(&state, known.id, invite.experiment_id).await? {
                        return Ok(used_up_page());
                    }
                    let token = new_token();
                    state
                        .store
                        .create_session(known.id, &hash_token(&token), None)
                        .await?;
                    (known.id, Some(token))
                }
                None if used_up => return Ok(used_up_page()),
                None => {
                    let token = new_token();
                    // The platform's id is kept in `external_id` alone, so a trainers
                    // file shared without that column names nobody.
                    let new = NewTrainer {
                        display_name: format!("{platform} participant"),
                        platform: Some(platform.to_string()),
                        external_id: Some(person.clone()),
                    };
                    match state
                        .store
                        .create_trainer_with(&new, &hash_token(&token))
                        .await
                    {
                        Ok(id) => (id, Some(token)),
                        // Two tabs of the same person raced: the other one made the trainer.
                        Err(e) if crate::store::is_unique_violation(&e) => {
                            let known = state
                                .store
                                .trainer_by_external_id(platform, person)
                                .await?
                                .ok_or_else(|| AppError::Internal(anyhow::anyhow!(e)))?;
                            let token = new_token();
                            state
                                .store
                                .create_session(known.id, &hash_token(&token), None)
                                .await?;
                            (known.id, Some(token))
                        }
                        Err(e) => return Err(e.into()),
                    }
                }
            }
        }
        None => match &cookie_trainer {
            Some(known) => (known.id, None),
            None if used_up => return Ok(used_up_page()),
            None => {
                let token = new_token();
                let new = NewTrainer {
                    display_name: "invited trainer".into(),
                    platform: Some("invite".into()),
                    external_id: None,
                };
                let id = state
                    .store
                    .create_trainer_with(&new, &hash_token(&token))
                    .await?;
                (id, Some(token))
            }
        },
    };
    let experiment = invite.experiment_id;
    let enrolment = state.store.enrolment(trainer, experiment).await?;
    if let (Some(enrolment), Some((platform, _, study, session))) = (&enrolment, &ids) {
        let another_assignment = session.is_some() && *session != enrolment.session_id;
        if *platform == "mturk" && enrolment.completed_at.is_some() && another_assignment {
            // One piece of work must not submit a second HIT of the batch.
            return Ok(message(
                StatusCode::CONFLICT,
                "Already completed",
                &format!(
                    "You have already completed this study, in assignment {}. Each worker \
                     takes part once: please return this HIT.",
                    enrolment.session_id.as_deref().unwrap_or("another")
                ),
            ));
        }
        // Coming back: a new session or assignment is kept beside the first, so every
        // submission can be matched to the work (not a refused one above: nothing to pay).
        if let Some(session) = session {
            state
                .store
                .record_visit(trainer, experiment, study.as_deref(), session)
                .await?;
        }
    }
    if enrolment.is_none() {
        let (study_id, session_id) = match &ids {
            Some((_, _, study, session)) => (study.clone(), session.clone()),
            None => (None, None),
        };
        let enrolment = NewEnrolment {
            invite_id: Some(invite.id),
            study_id,
            session_id,
        };
        // The use is counted and the visitor enrolled atomically: two people racing for the
        // last use cannot both get in.
        if used_up
            || !state
                .store
                .join_with_invite(invite.id, trainer, experiment, &enrolment)
                .await?
        {
            return Ok(used_up_page());
        }
        tracing::info!(%trainer, %experiment, invite = invite.id, "trainer joined");
    }
    let cookie = match &new_token_value {
        Some(token) => Some(session_cookie_header(token, &state.config, &headers)?),
        None => None,
    };
    let mut to = match state.store.experiment(experiment).await? {
        Some(row) => start_path(experiment, &experiment_config(&row)),
        None => format!("/label?experiment={experiment}"),
    };
    if cookie.is_some() {
        // The next page checks that the browser sent the cookie back.
        to.push_str("&joined=1");
    }
    Ok(with_cookie(Redirect::to(&to).into_response(), cookie))
}

async fn is_enrolled(
    state: &AppState,
    trainer: TrainerId,
    experiment: ExperimentId,
) -> Result<bool, AppError> {
    Ok(state.store.enrolment(trainer, experiment).await?.is_some())
}

fn used_up_page() -> Response {
    message(
        StatusCode::GONE,
        "Invite not usable",
        "This invite link has been used as many times as it allows.",
    )
}

/// Markdown to HTML for instructions written by an admin: raw HTML is shown as text and
/// links may only be http(s), mailto or relative, so nothing in it can run.
fn render_markdown(markdown: &str) -> String {
    use pulldown_cmark::{Event, Options, Parser, Tag};
    let safe_url = |url: &str| {
        let lower = url.trim().to_ascii_lowercase();
        !lower.contains(':')
            || lower.starts_with("http://")
            || lower.starts_with("https://")
            || lower.starts_with("mailto:")
    };
    let events = Parser::new_ext(
        markdown,
        Options::ENABLE_TABLES | Options::ENABLE_STRIKETHROUGH,
    )
    .map(|event| match event {
        Event::Html(html) | Event::InlineHtml(html) => Event::Text(html),
        Event::Start(Tag::Link {
            link_type,
            dest_url,
            title,
            id,
        }) if !safe_url(&dest_url) => Event::Start(Tag::Link {
            link_type,
            dest_url: "#".into(),
            title,
            id,
        }),
        Event::Start(Tag::Image {
            link_type,
            dest_url,
            title,
            id,
        }) if !safe_url(&dest_url) => Event::Start(Tag::Image {
            link_type,
            dest_url: "#".into(),
            title,
            id,
        }),
        other => other,
    });
    let mut html = String::new();
    pulldown_cmark::html::push_html(&mut html, events);
    html
}

/// The experiment a page is about: `?experiment=`, else the trainer's latest enrolment.
async fn page_experiment(
    state: &AppState,
    trainer: TrainerId,
    query: &ExperimentQuery,
) -> Result<Result<ExperimentId, Response>, AppError> {
    let asked = match experiment_param(query) {
        Ok(asked) => asked,
        Err(page) => return Ok(Err(page)),
    };
    let scope = crowd::scope(state, trainer, asked).await?;
    Ok(scope.ok_or_else(|| Redirect::to("/label").into_response()))
}

/// The signed-in trainer and the experiment a page is about, or the page to answer instead
/// (to /label without a session, a 400 for a bad link, a 404 for a missing study).
async fn trainer_and_experiment(
    state: &AppState,
    caller: Option<Caller>,
    query: &ExperimentQuery,
) -> Result<Result<(Caller, ExperimentRow), Response>, AppError> {
    let Some(caller) = caller else {
        return Ok(Err(Redirect::to("/label").into_response()));
    };
    let id = match page_experiment(state, caller.id, query).await? {
        Ok(id) => id,
        Err(page) => return Ok(Err(page)),
    };
    Ok(match state.store.experiment(id).await? {
        Some(row) => Ok((caller, row)),
        None => Err(message(
            StatusCode::NOT_FOUND,
            "No such study",
            "This study does not exist.",
        )),
    })
}

async fn instructions_page(
    State(state): State<AppState>,
    MaybeCaller(caller): MaybeCaller,
    PageQuery(query): PageQuery,
) -> Result<Response, AppError> {
    let (caller, row) = match trainer_and_experiment(&state, caller, &query).await? {
        Ok(found) => found,
        Err(page) => return Ok(page),
    };
    let config = experiment_config(&row);
    let page = InstructionsPage {
        title: "Instructions — Clicker".into(),
        experiment: row.id.0,
        body_html: render_markdown(&config.instructions),
        csrf: caller.csrf.unwrap_or_default(),
        both: config.feedback == FeedbackMode::Both,
        watch_only: config.feedback == FeedbackMode::Evaluative,
    };
    Ok(with_cookie(page.into_response(), None))
}

#[derive(Debug, Deserialize)]
struct InstructionsForm {
    experiment: i64,
    csrf: String,
    /// "watch" from the second button of an experiment that takes both kinds of feedback.
    #[serde(default)]
    to: String,
}

async fn instructions_read(
    State(state): State<AppState>,
    caller: Caller,
    form: Result<Form<InstructionsForm>, axum::extract::rejection::FormRejection>,
) -> Result<Response, AppError> {
    // A form that cannot be read (a field missing or mangled) is a page saying so, as a
    // link that cannot be is, not axum's plain-text 422.
    let Form(form) = match form {
        Ok(form) => form,
        Err(rejection) => {
            return Ok(message(
                StatusCode::BAD_REQUEST,
                "Bad form",
                &format!(
                    "This form could not be read ({}). Open the study link you were given again.",
                    rejection.body_text()
                ),
            ))
        }
    };
    check_csrf(&caller, &form.csrf)?;
    let id = ExperimentId(form.experiment);
    let row = state.experiment_or_404(id).await?;
    state
        .store
        .enrol(caller.id, id, &NewEnrolment::default())
        .await?;
    state.store.mark_instructions_seen(caller.id, id).await?;
    let config = experiment_config(&row);
    let to = if form.to == "watch" && config.feedback.wants_presses() {
        format!("/watch?experiment={id}")
    } else {
        start_path(id, &config)
    };
    Ok(Redirect::to(&to).into_response())
}

async fn done_page(
    State(state): State<AppState>,
    MaybeCaller(caller): MaybeCaller,
    PageQuery(query): PageQuery,
) -> Result<Response, AppError> {
    let (caller, row) = match trainer_and_experiment(&state, caller, &query).await? {
        Ok(found) => found,
        Err(page) => return Ok(page),
    };
    let id = row.id;
    let config = experiment_config(&row);
    let progress = crowd::progress(&state, caller.id, &row).await?;
    let enrolment = state.store.enrolment(caller.id, id).await?;
    let completed_by = enrolment.as_ref().and_then(|e| e.completed_by);
    let mut completed = progress.completed || completed_by.is_some();
    let mut heading = "Not finished yet".to_string();
    let mut note = None;
    let mut more_to_do = !completed;
    if progress.completed {
        // Normally recorded by the label or watch report that met the quota; this records
        // it when the quota was lowered under a trainer who had already passed it.
        crowd::record_completion(&state, &caller, &row, CompletedBy::Quota).await?;
    } else if let Some(by) = completed_by {
        // A completion stands: raising the quota afterwards does not take the code back.
        let open = crowd::study_closed(&state, &row).await?.is_none();
        note = Some(match by {
            CompletedBy::StudyClosed => {
                "The study ended before you reached the number asked for; the answers you \
                 gave count."
                    .to_string()
            }
            CompletedBy::Quota if !open => {
                "You completed this study, and it has since ended; your code stands.".to_string()
            }
            CompletedBy::Quota => {
                "You completed this study. The researcher has since asked for more: the \
                 answers below are welcome, but your code stands."
                    .to_string()
            }
        });
        more_to_do = by == CompletedBy::Quota && open && caller.status != TrainerStatus::Paused;
    } else if caller.status == TrainerStatus::Paused {
        heading = "No more tasks for you".into();
        note = Some(
            "The researcher has paused your answers in this study, so no more tasks will be \
             handed to you. If you came from Prolific or MTurk, message the researcher there \
             about your submission."
                .into(),
        );
        more_to_do = false;
    } else if let Some(why) = crowd::study_closed(&state, &row).await? {
        more_to_do = false;
        let pressed = progress.labels == 0
            && progress.watched_seconds == 0.0
            && state.store.count_presses_by(caller.id, id).await? > 0;
        let did_work = progress.labels > 0 || progress.watched_seconds > 0.0 || pressed;
        // Only a participant the study recruited (through its invite) is paid for the
        // stop: anyone may open a study's page and label, and a script of throwaway
        // visitors filled one to collect the code.
        let recruited = enrolment.as_ref().is_some_and(|e| e.invite_id.is_some());
        if did_work && !recruited {
            heading = "Thank you".into();
            note = Some(format!("{why}. Thank you for your answers."));
        } else if did_work {
            // The study stopped them, not they it: their work counts, and the researcher
            // sees the completion as the study's end, not a met quota.
            crowd::record_completion(&state, &caller, &row, CompletedBy::StudyClosed).await?;
            completed = true;
            note = Some(format!(
                "{why} before you reached the number asked for; the answers you gave count."
            ));
        } else {
            heading = "Nothing left to do".into();
            note = Some(format!(
                "{why} before you began, so there is nothing for you to do. If you came from \
                 Prolific, please return the study; on MTurk, return the HIT."
            ));
        }
    }
    let trainer = state.store.trainer(caller.id).await?;
    let platform = trainer.and_then(|t| t.platform);
    let code = completed.then(|| config.completion_code.clone()).flatten();
    let return_url = match (&code, platform.as_deref()) {
        (Some(code), Some("prolific")) => Some(format!(
            "https://app.prolific.com/submissions/complete?cc={code}"
        )),
        _ => None,
    };
    let mut left = Vec::new();
    if more_to_do {
        if let Some(q) = progress.quota.filter(|_| !progress.labels_met()) {
            let more = q as i64 - progress.labels;
            left.push((
                format!("/label?experiment={id}"),
                format!(
                    "Compare {more} more pair{}",
                    if more == 1 { "" } else { "s" }
                ),
            ));
        }
        if let Some(q) = progress
            .watch_quota_seconds
            .filter(|_| !progress.watching_met())
        {
            left.push((
                format!("/watch?experiment={id}"),
                format!("Watch {} more", duration_text(q - progress.watched_seconds)),
            ));
        }
        if left.is_empty() && !completed {
            left.push(if config.feedback.wants_pairs() {
                (format!("/label?experiment={id}"), "Go on labelling".into())
            } else {
                (format!("/watch?experiment={id}"), "Go on watching".into())
            });
        }
    }
    let page = DonePage {
        // The title is what a screen reader says first: "Thank you" only when it is so.
        title: if completed {
            "Thank you — Clicker".into()
        } else {
            format!("{heading} — Clicker")
        },
        completed,
        labels: progress.labels,
        quota: progress.quota,
        watched_seconds: progress.watched_seconds as u64,
        watch_quota_seconds: progress.watch_quota_seconds.map(|q| q.ceil() as u64),
        left,
        code,
        return_url,
        platform,
        heading,
        note,
    };
    Ok(with_cookie(page.into_response(), None))
}

/// A length of time as a person reads it: "45 s", "2 min 5 s", "3 min".
pub(crate) fn duration_text(seconds: f64) -> String {
    let whole = seconds.max(0.0).ceil() as u64;
    match (whole / 60, whole % 60) {
        (0, s) => format!("{s} s"),
        (m, 0) => format!("{m} min"),
        (m, s) => format!("{m} min {s} s"),
    }
}

// Static files are compiled in, so the binary runs from any directory (and in the container).
async fn player_js(headers: HeaderMap) -> Response {
    super::assets::PLAYER_JS.respond(&headers)
}

async fn label_js(headers: HeaderMap) -> Response {
    super::assets::LABEL_JS.respond(&headers)
}

async fn watch_js(headers: HeaderMap) -> Response {
    super::assets::WATCH_JS.respond(&headers)
}

async fn style_css(headers: HeaderMap) -> Response {
    super::assets::STYLE_CSS.respond(&headers)
}

/// Enrols `trainer` in experiment `id` (its instructions, quota and completion code then
/// apply to them); the instructions page to send them to first if they have not seen it.
async fn enrol_until_instructions(
    state: &AppState,
    trainer: TrainerId,
    id: ExperimentId,
    config: &ExperimentConfig,
) -> Result<Option<String>, AppError> {
    state
        .store
        .enrol(trainer, id, &NewEnrolment::default())
        .await?;
    let seen = state
        .store
        .enrolments_of(trainer)
        .await?
        .into_iter()
        .find(|e| e.experiment_id == id)
        .and_then(|e| e.instructions_seen_at)
        .is_some();
    Ok((!config.instructions.trim().is_empty() && !seen)
        .then(|| format!("/instructions?experiment={id}")))
}
