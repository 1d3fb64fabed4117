//! One experiment on the dashboard: its plots, clips, trainers and invites, good / bad presses, the actions on it, and label export.

use super::format::{duration_ms, percent, utc};
use super::plot::{self, LineChart, Series, Svg, XTicks};
use super::{live_part, page, rendered, AdminForm, AdminPage, CsrfForm, PageError};
use crate::config::{Combination, ExperimentConfig};
use crate::domain::{ExperimentId, TrainerId};
use crate::export::{ExportFormat, ExportRecords};
use crate::http::{AppError, AppState, CreateInvite, CreatedInvite, SettingsChange};
use crate::store::{
    now_ms, ChangedBy, ExperimentRow, ExperimentStatus, InviteRow, StatusChange, TrainerStats,
    TrainerStatus,
};
use crate::worker::{thousands, WorkerState, WorkerStatus};
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{get, post, MethodRouter};
use axum::Router;
use serde::Deserialize;
use std::fmt::Write;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/admin/experiments/{id}", get(show))
        .route("/admin/experiments/{id}/live", get(live))
        .route("/admin/experiments/{id}/pause", post(pause))
        .route("/admin/experiments/{id}/resume", post(resume))
        .route("/admin/experiments/{id}/invites", post(create_invite))
        .route("/admin/experiments/{id}/settings", post(change_settings))
        .route(
            "/admin/experiments/{id}/client-tokens",
            post(create_client_token),
        )
        .route(
            "/admin/experiments/{id}/client-tokens/{token}/revoke",
            post(revoke_client_token),
        )
        .route(
            "/admin/experiments/{id}/invites/{invite}/revoke",
            post(revoke_invite),
        )
        .route(
            "/admin/experiments/{id}/trainers/{trainer}/{action}",
            post(set_trainer_status),
        )
        .route("/admin/experiments/{id}/trainers.csv", get(trainers_csv))
        .route(
            "/admin/experiments/{id}/status-changes.csv",
            get(status_changes_csv),
        )
        .route(
            "/admin/experiments/{id}/export.jsonl",
            download_of(ExportRecords::Labels, ExportFormat::Jsonl),
        )
        .route(
            "/admin/experiments/{id}/export.csv",
            download_of(ExportRecords::Labels, ExportFormat::Csv),
        )
        .route(
            "/admin/experiments/{id}/presses.jsonl",
            download_of(ExportRecords::Presses, ExportFormat::Jsonl),
        )
        .route(
            "/admin/experiments/{id}/presses.csv",
            download_of(ExportRecords::Presses, ExportFormat::Csv),
        )
        .route(
            "/admin/experiments/{id}/watch-clips.jsonl",
            download_of(ExportRecords::WatchClips, ExportFormat::Jsonl),
        )
        .route(
            "/admin/experiments/{id}/watch-clips.csv",
            download_of(ExportRecords::WatchClips, ExportFormat::Csv),
        )
}

/// The admin's download of every record of a kind, as `clicker export` writes them.
fn download_of(records: ExportRecords, format: ExportFormat) -> MethodRouter<AppState> {
    get(
        move |State(state): State<AppState>, _admin: AdminPage, Path(raw): Path<String>| async move {
            streamed_export(&state, &raw, records, format).await
        },
    )
}

const HOUR_MS: i64 = 3_600_000;
/// Points per metric series drawn; the newest are kept.
const SERIES_POINTS: i64 = 2000;
/// Trainers listed on the page, those with the most labels first (a study of thousands
/// would make a page of megabytes): the rest are in the trainers' CSV.
const TRAINERS_SHOWN: usize = 200;
/// Clips of the current policy shown.
const CLIPS_SHOWN: i64 = 6;
/// Labels read per query while exporting.
const EXPORT_PAGE: i64 = 1000;

const BLUE: &str = "#2b56b8";
const ORANGE: &str = "#c2571a";
const GREEN: &str = "#2e7d32";

struct ClipView {
    /// A GIF where there is one, else the player's file (a filmstrip or a video).
    url: String,
    video: bool,
    caption: String,
}

struct TrainerView {
    id: i64,
    name: String,
    /// The admin token's own labels: marked, and no pause button.
    admin: bool,
    platform: String,
    labels: i64,
    gold: String,
    agreement: String,
    /// Median time per answer: by the server's clock from each pair's hand-out where it
    /// has one, else the page's reports.
    median_response: String,
    /// The page's own reports' median, shown on hover.
    median_reported: String,
    status: &'static str,
    reason: String,
    completed: String,
    paused: bool,
    presses: i64,
    /// Time watched on /watch, e.g. "3 min 5 s"; "—" for none.
    watched: String,
}

struct InviteView {
    id: i64,
    prefix: String,
    note: String,
    uses: String,
    expires: String,
    state: &'static str,
    /// `state` as a CSS class name.
    state_class: &'static str,
    revocable: bool,
}

/// A client token as the page lists it (never the token itself).
struct ClientTokenView {
    id: i64,
    note: String,
    created: String,
    revoked: bool,
}

/// What evaluative feedback an experiment has had, shown when it takes presses.
struct EvaluativeView {
    presses: i64,
    /// (word, presses), the most pressed first.
    by_word: Vec<(String, i64)>,
    clips: i64,
    /// "v3", or "—" before the first watch clip.
    h_version: String,
    /// The reward each kind of feedback contributes per step, if the worker recorded it.
    contributions_plot: Option<Svg>,
    /// Ĥ's training loss and β, if recorded.
    h_plot: Option<Svg>,
    /// With presses first: how far they are, or how well PPO was cloned from Ĥ.
    presses_first: Option<String>,
    /// How presses teach the agent (`Combination::name`); none for a client's experiment.
    rule: Option<&'static str>,
    /// The agent acts on Ĥ and nothing weighs it by β.
    tamer_alone: bool,
    /// What β weighs under the rule, for the Ĥ plot's caption.
    beta_role: &'static str,
    /// Presses enter PPO's advantages (Q augmentation), not its reward.
    augments: bool,
}

/// What β weighs under each rule that has one, in the words of the Ĥ plot's caption.
fn beta_role(rule: Option<Combination>) -> &'static str {
    match rule {
        Some(Combination::QAugmentation) => "the weight of Ĥ in PPO's advantages",
        Some(Combination::ActionBiasing) => {
            "the weight of Ĥ added to the policy's logits when acting"
        }
        Some(Combination::ControlSharing) => "the chance min(β, 1) of acting on argmax Ĥ",
        Some(Combination::PolicyShaping { .. }) => {
            "the weight of Ĥ in the agent's choice of action"
        }
        _ => "the weight Ĥ gets in the reward",
    }
}

/// What a form just posted adds to the experiment page.
#[derive(Default)]
struct PageExtras {
    new_invite: Option<NewInviteView>,
    invite_error: Option<String>,
    /// The invite form as posted (when refused), to fill it in again.
    invite_form: Option<InviteForm>,
    /// A client token just made: the only time it is shown.
    new_client_token: Option<String>,
    client_token_error: Option<String>,
    /// The client token's note as posted (when refused).
    client_token_note: Option<String>,
    /// The settings form as posted (when refused), instead of the experiment's settings.
    settings: Option<SettingsForm>,
    settings_note: Option<SettingsNote>,
}

/// How a change of settings went.
struct SettingsNote {
    saved: bool,
    message: String,
}

/// The crowd-settings form as typed: every field text, so a refused form comes back as it
/// was. Every field is posted: a blank one clears its setting.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default)]
struct SettingsForm {
    csrf: String,
    total_labels: String,
    total_timesteps: String,
    instructions: String,
    quota: String,
    watch_quota_seconds: String,
    completion_code: String,
    pause_below_gold_accuracy: String,
    min_gold_labels: String,
}

impl SettingsForm {
    /// The form showing `config`'s settings.
    fn of(config: &ExperimentConfig) -> SettingsForm {
        let text = |v: Option<String>| v.unwrap_or_default();
        SettingsForm {
            csrf: String::new(),
            total_labels: text(config.total_labels.map(|n| n.to_string())),
            total_timesteps: text(config.total_timesteps.map(|n| n.to_string())),
            instructions: config.instructions.clone(),
            quota: text(config.quota.map(|q| q.to_string())),
            watch_quota_seconds: text(config.watch_quota_seconds.map(|s| s.to_string())),
            completion_code: text(config.completion_code.clone()),
            pause_below_gold_accuracy: text(
                config.pause_below_gold_accuracy.map(|a| a.to_string()),
            ),
            min_gold_labels: config.min_gold_labels.to_string(),
        }
    }

    /// The change the form asks for: every setting as posted, a blank one cleared (the
    /// watch quota only where the experiment takes presses: elsewhere the form has none);
    /// a budget only if it differs from `config`'s (a blank one stays), since changing one
    /// restarts the worker.
    fn parse(&self, config: &ExperimentConfig) -> Result<SettingsChange, AppError> {
        let watches = config.feedback.wants_presses();
        let total_labels = super::number(&self.total_labels, "total labels")?
            .filter(|&n| Some(n) != config.total_labels);
        let total_timesteps = super::number(&self.total_timesteps, "total timesteps")?
            .filter(|&n| Some(n) != config.total_timesteps);
        Ok(SettingsChange {
            total_labels: total_labels.map(Some),
            total_timesteps: total_timesteps.map(Some),
            instructions: Some(Some(self.instructions.clone())),
            quota: Some(super::number(&self.quota, "quota")?),
            watch_quota_seconds: if watches {
                Some(super::number(&self.watch_quota_seconds, "watch quota")?)
            } else {
                None
            },
            completion_code: Some(Some(self.completion_code.clone())),
            pause_below_gold_accuracy: Some(super::number(
                &self.pause_below_gold_accuracy,
                "pause below gold accuracy",
            )?),
            min_gold_labels: Some(Some(
                super::number(&self.min_gold_labels, "minimum gold labels")?
                    .unwrap_or(ExperimentConfig::default().min_gold_labels),
            )),
        })
    }
}

/// A just-made invite: the only time its code is shown.
struct NewInviteView {
    url: String,
    prolific_url: String,
    mturk_note: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "admin_experiment.html")]
struct ExperimentPage {
    title: String,
    csrf: String,
    id: i64,
    name: String,
    status: &'static str,
    running: bool,
    resumable: bool,
    error: Option<String>,
    /// [`ExperimentLive`], rendered.
    live: String,
    config_json: String,
    invites: Vec<InviteView>,
    new_invite: Option<NewInviteView>,
    invite_error: Option<String>,
    /// What the invite form shows: empty, or as posted when it was refused.
    invite_form: InviteForm,
    /// An external experiment's client tokens (built-in ones have no client).
    client_tokens: Vec<ClientTokenView>,
    new_client_token: Option<String>,
    client_token_error: Option<String>,
    client_token_note: String,
    settings: SettingsForm,
    settings_note: Option<SettingsNote>,
    /// Whether the experiment takes presses (so the watch quota applies).
    watches: bool,
    /// What `total_labels` counts: "labels", or "presses" in an evaluative experiment.
    budget_unit: &'static str,
    /// The client trains its own policy: no PPO budget to set.
    external: bool,
}

/// The part of the experiment page that changes while it runs: the figures, plots, clips
/// and trainers. The page's script fetches it again every few seconds
/// (`/admin/experiments/{id}/live`), leaving the forms below it as they are being typed.
#[derive(Template)]
#[template(path = "admin_experiment_live.html")]
struct ExperimentLive {
    csrf: String,
    id: i64,
    env: String,
    /// The worker's state in a word or two ("training", "stopped").
    worker_state: &'static str,
    /// What it is doing or waiting for, while it runs.
    worker_message: Option<String>,
    /// When it waits for trainers none of whom can give more: what to do about it.
    worker_hint: Option<String>,
    created: String,
    /// With thousands separated, as every count on the page.
    env_steps: String,
    policy_version: i64,
    reward_version: i64,
    labels: i64,
    labels_last_hour: i64,
    /// The labels by answer, e.g. "left 51 · right 50 · equal 6 · can't tell 3".
    answers: String,
    open_tasks: i64,
    leases: i64,
    labels_cumulative: Svg,
    labels_hourly: Svg,
    reward_plot: Svg,
    returns_plot: Svg,
    evaluative: Option<EvaluativeView>,
    clips: Vec<ClipView>,
    trainers: Vec<TrainerView>,
    /// Trainers of the experiment in all, and how many the page leaves out.
    trainers_total: String,
    trainers_hidden: usize,
    /// The study at a glance: how many completed (by the quota, by the study's end), are
    /// paused, and are still in it with work to do.
    crowd: CrowdSummary,
    takes_presses: bool,
    /// The client runs the environment and trains: no worker, policy or models here.
    external: bool,
}

/// Where an experiment's trainers stand, counted from its trainers table.
#[derive(Debug, Default, PartialEq)]
struct CrowdSummary {
    completed: usize,
    completed_by_study_end: usize,
    paused: usize,
    /// Neither completed nor paused.
    in_progress: usize,
    /// Rows of the admin token's own labels (not the crowd: in none of the counts above).
    admin: usize,
    /// The study takes no more work: those in progress are completed for the work they did
    /// when they next open it (`/done`).
    closed: bool,
}

impl CrowdSummary {
    fn of(stats: &[crate::store::TrainerStats], closed: bool) -> CrowdSummary {
        let mut summary = CrowdSummary {
            closed,
            ..CrowdSummary::default()
        };
        // The admin's own labels (trying the study out) are not the crowd's.
        for t in stats {
            if t.admin {
                summary.admin += 1;
                continue;
            }
            match (t.completed_by, t.status) {
                (Some(crate::store::CompletedBy::StudyClosed), _) => {
                    summary.completed_by_study_end += 1
                }
                (Some(_), _) => summary.completed += 1,
                (None, TrainerStatus::Paused) => summary.paused += 1,
                (None, _) => summary.in_progress += 1,
            }
        }
        summary
    }
}

fn experiment_id(raw: &str) -> Result<ExperimentId, AppError> {
    raw.parse::<i64>()
        .ok()
        .filter(|id| *id > 0)
        .map(ExperimentId)
        .ok_or_else(|| AppError::NotFound(format!("no experiment with id {raw:?}")))
}

async fn series(
    state: &AppState,
    id: ExperimentId,
    name: &str,
) -> Result<Vec<(f64, f64)>, AppError> {
    Ok(state
        .store
        .metric_series(id, name, SERIES_POINTS)
        .await?
        .into_iter()
        .map(|p| (p.env_steps as f64, p.value))
        .collect())
}

/// Cumulative labels since the first one, in minutes for a short history and hours after.
async fn labels_cumulative(state: &AppState, id: ExperimentId) -> Result<Svg, AppError> {
    let title = "Labels over time (cumulative)";
    let Some((first, last)) = state.store.label_time_span(id).await? else {
        return Ok(plot::line_chart(&LineChart {
            title: title.into(),
            x_label: String::new(),
            y_label: String::new(),
            y2_label: String::new(),
            x_ticks: XTicks::Number,
            y_range: None,
            series: vec![Series::new("labels", BLUE, vec![])],
        }));
    };
    let span = (last - first).max(1);
    let (unit_ms, unit) = if span < 10 * 60_000 {
        (1000.0, "seconds")
    } else if span < 3 * HOUR_MS {
        (60_000.0, "minutes")
    } else {
        (HOUR_MS as f64, "hours")
    };
    let bucket = (span / 150).max(1000);
    let mut total = 0i64;
    let mut points = vec![(0.0, 0.0)];
    for b in state.store.label_buckets(id, first, bucket).await? {
        total += b.labels;
        let end = (b.start_ms + bucket - first) as f64 / unit_ms;
        points.push((end, total as f64));
    }
    Ok(plot::line_chart(&LineChart {
        title: title.into(),
        x_label: format!("{unit} since the first label"),
        y_label: "labels".into(),
        y2_label: String::new(),
        x_ticks: XTicks::Number,
        y_range: None,
        series: vec![Series::new("labels", BLUE, points)],
    }))
}

/// Labels per hour over the last two days.
async fn labels_hourly(state: &AppState, id: ExperimentId) -> Result<Svg, AppError> {
    let now = now_ms();
    let since = now - 48 * HOUR_MS;
    let bars: Vec<(f64, f64)> = state
        .store
        .label_buckets(id, since, HOUR_MS)
        .await?
        .into_iter()
        .map(|b| ((b.start_ms - now) as f64 / HOUR_MS as f64, b.labels as f64))
        .collect();
    Ok(plot::bar_chart(
        "Labels per hour, last 48 hours",
        "hours ago",
        "labels / hour",
        XTicks::HoursAgo,
        (-48.0, 0.0),
        1.0,
        &bars,
    ))
}

async fn reward_plot(state: &AppState, id: ExperimentId) -> Result<Svg, AppError> {
    Ok(plot::line_chart(&LineChart {
        title: "Reward model versions".into(),
        x_label: "environment steps".into(),
        y_label: "share of pairs".into(),
        y2_label: String::new(),
        x_ticks: XTicks::Number,
        y_range: Some((0.0, 1.0)),
        series: vec![
            Series::new(
                "validation accuracy on held-out labels",
                BLUE,
                series(state, id, "reward_val_accuracy").await?,
            ),
            Series::new(
                "agreement with the true reward",
                GREEN,
                series(state, id, "reward_true_agreement").await?,
            ),
        ],
    }))
}

async fn returns_plot(state: &AppState, id: ExperimentId) -> Result<Svg, AppError> {
    Ok(plot::line_chart(&LineChart {
        title: "The policy's true and predicted return".into(),
        x_label: "environment steps".into(),
        y_label: "true return".into(),
        y2_label: "predicted return (r̂)".into(),
        x_ticks: XTicks::Number,
        y_range: None,
        series: vec![
            Series::new(
                "true return (evaluation)",
                BLUE,
                series(state, id, "mean_true_return").await?,
            ),
            Series::new(
                "hidden feedback reward of the training rollouts (its own scale)",
                BLUE,
                series(state, id, "rollout_true_return").await?,
            )
            .dashed(),
            Series::new(
                "predicted return r̂ (training rollouts)",
                ORANGE,
                series(state, id, "rollout_predicted_return").await?,
            )
            .on_right(),
        ],
    }))
}

/// Presses, watch clips and the Ĥ model's series of an experiment that takes presses.
async fn evaluative_view(
    state: &AppState,
    id: ExperimentId,
    presses_first: Option<usize>,
    rule: Option<Combination>,
) -> Result<EvaluativeView, AppError> {
    let augments = rule == Some(Combination::QAugmentation);
    let tamer_alone = matches!(rule, Some(Combination::Tamer { .. }));
    let store = &state.store;
    let count = store.count_presses(id).await?;
    let presses_first = match presses_first {
        None => None,
        Some(first) => Some(
            match store.latest_metric(id, "distilled_agreement").await? {
                Some(m) => format!(
                    "{first} presses came first; PPO then started from Ĥ's policy ({} of the credited states agree)",
                    percent(Some(m.value))
                ),
                None if (count as usize) < first => format!(
                    "{count} of the {first} presses that come first: the agent acts on Ĥ; pairs and PPO wait"
                ),
                None => format!("the {first} presses that come first are in"),
            },
        ),
    };
    let preferences = series(state, id, "reward_part_preferences").await?;
    let presses = series(state, id, "reward_part_evaluative").await?;
    let contributions_plot = (!preferences.is_empty() || !presses.is_empty()).then(|| {
        plot::line_chart(&LineChart {
            title: "Reward per step from each kind of feedback".into(),
            x_label: "environment steps".into(),
            y_label: "mean |reward| per step".into(),
            y2_label: String::new(),
            x_ticks: XTicks::Number,
            y_range: None,
            series: vec![
                Series::new("contribution of preferences (|r̂|)", BLUE, preferences),
                Series::new(
                    if augments {
                        "contribution of presses (|β·(Ĥ − mean Ĥ)| added to PPO's advantages)"
                    } else {
                        "contribution of presses (|β·Ĥ|)"
                    },
                    ORANGE,
                    presses,
                ),
            ],
        })
    });
    let loss = series(state, id, "h_train_loss").await?;
    let beta = series(state, id, "beta").await?;
    let h_plot = (!loss.is_empty() || !beta.is_empty()).then(|| {
        let mut series = vec![Series::new("Ĥ training loss", BLUE, loss)];
        if !tamer_alone {
            series.push(Series::new("β, the weight of Ĥ", GREEN, beta).on_right());
        }
        plot::line_chart(&LineChart {
            title: if tamer_alone {
                "The Ĥ model: training loss"
            } else {
                "The Ĥ model: training loss and β"
            }
            .into(),
            x_label: "environment steps".into(),
            y_label: "Ĥ training loss".into(),
            y2_label: if tamer_alone { "" } else { "β" }.into(),
            x_ticks: XTicks::Number,
            y_range: None,
            series,
        })
    });
    Ok(EvaluativeView {
        presses: count,
        beta_role: beta_role(rule),
        augments,
        by_word: store.press_counts_by_word(id).await?,
        clips: store.count_watch_clips(id).await?,
        h_version: store
            .latest_h_version(id)
            .await?
            .map_or_else(|| "—".into(), |v| format!("v{v}")),
        contributions_plot,
        h_plot,
        presses_first,
        rule: rule.map(|r| r.name()),
        tamer_alone,
    })
}

/// When the worker waits for feedback that no trainer can give, what the researcher can
/// do: nobody has joined, or everyone who did has met their quota (or is paused), so the
/// experiment stands still until more trainers are invited.
fn crowd_hint(
    worker: &WorkerStatus,
    config: &ExperimentConfig,
    trainers: &[TrainerStats],
) -> Option<String> {
    if !worker.is_waiting_for_trainers() {
        return None;
    }
    // The admin trying the study out is not the crowd that will come or not.
    let trainers: Vec<&TrainerStats> = trainers.iter().filter(|t| !t.admin).collect();
    if trainers.is_empty() {
        return Some(
            "Nobody has joined yet: create an invite below and share its link.".to_string(),
        );
    }
    let presses = worker.state == WorkerState::WaitingForPresses;
    let active = || {
        trainers
            .iter()
            .filter(|t| t.status == TrainerStatus::Active)
    };
    let all_done = if presses {
        let quota = config.watch_quota_seconds?;
        active().all(|t| t.watched_seconds >= quota)
    } else {
        let quota = config.quota?;
        active().all(|t| t.labels >= quota as i64)
    };
    all_done.then(|| {
        let (what, quota) = if presses {
            let quota = config.watch_quota_seconds.unwrap_or_default();
            ("watched the watch quota", format!("{quota} s"))
        } else {
            let quota = config.quota.unwrap_or_default();
            let labels = if quota == 1 { "label" } else { "labels" };
            ("given the quota", format!("{quota} {labels}"))
        };
        format!(
            "Every trainer has {what} ({quota}) or is paused, so no more will come: invite more trainers, or raise the quota."
        )
    })
}

fn trainer_view(s: &crate::store::TrainerStats) -> TrainerView {
    let platform = match (&s.platform, &s.external_id) {
        (Some(p), Some(x)) => format!("{p}: {x}"),
        (Some(p), None) => p.clone(),
        (None, Some(x)) => x.clone(),
        (None, None) => "—".into(),
    };
    let gold = if s.gold_answered > 0 {
        format!(
            "{}/{} ({})",
            s.gold_correct,
            s.gold_answered,
            percent(s.gold_accuracy())
        )
    } else {
        "—".into()
    };
    TrainerView {
        id: s.trainer_id.0,
        name: s.display_name.clone(),
        admin: s.admin,
        platform,
        labels: s.labels,
        gold,
        // With the comparisons it rests on: 100 % of one is not 100 % of fifty.
        agreement: match s.agreement() {
            Some(share) => format!("{} of {}", percent(Some(share)), s.agreement_pairs),
            None => "—".into(),
        },
        median_response: duration_ms(s.median_held_ms.or(s.median_response_ms)),
        median_reported: duration_ms(s.median_response_ms),
        status: s.status.as_str(),
        reason: s.status_reason.clone().unwrap_or_default(),
        // A completion the study's end gave (it filled up under them) says so: the
        // researcher pays it, but it is not a met quota.
        completed: match (s.completed_at, s.completed_by) {
            (None, _) => "—".into(),
            (Some(at), Some(crate::store::CompletedBy::StudyClosed)) => {
                format!("{} (study closed)", utc(at))
            }
            (Some(at), _) => utc(at),
        },
        paused: s.status == TrainerStatus::Paused,
        presses: s.presses,
        watched: if s.watched_seconds > 0.0 {
            crate::http::pages::duration_text(s.watched_seconds.round())
        } else {
            "—".into()
        },
    }
}

fn invite_view(i: &InviteRow, now: i64) -> InviteView {
    let state = if i.revoked {
        "revoked"
    } else if i.expires_at.is_some_and(|t| t <= now) {
        "expired"
    } else if i.max_uses.is_some_and(|m| i.uses >= m) {
        "used up"
    } else {
        "active"
    };
    InviteView {
        id: i.id,
        prefix: i.code_prefix.clone(),
        note: i.note.clone(),
        uses: match i.max_uses {
            Some(m) => format!("{} / {m}", i.uses),
            None => format!("{} / any", i.uses),
        },
        expires: i.expires_at.map_or_else(|| "never".into(), utc),
        state,
        state_class: if state == "used up" { "used-up" } else { state },
        revocable: !i.revoked,
    }
}

/// The invite's links to paste elsewhere, on the public URL (else the host the admin's
/// browser reached, through a proxy or not).
fn new_invite_view(
    created: &CreatedInvite,
    config: &crate::config::Config,
    headers: &HeaderMap,
) -> NewInviteView {
    let base = crate::http::public::public_origin(config, headers)
        .unwrap_or_else(|| format!("http://{}", config.bind));
    let url = format!("{base}{}", created.join_path());
    NewInviteView {
        prolific_url: format!(
            "{url}?PROLIFIC_PID={{{{%PROLIFIC_PID%}}}}&STUDY_ID={{{{%STUDY_ID%}}}}&SESSION_ID={{{{%SESSION_ID%}}}}"
        ),
        // Not an ExternalQuestion: Clicker's pages refuse to be framed, and its cookie is not
        // sent inside a cross-site frame. A survey-link HIT opens the link in a tab of its own.
        mturk_note: format!(
            "For MTurk, make a survey-link HIT with {url}: the worker opens it in a new tab and, \
             at the end, pastes the completion code into the HIT's own text box. (Clicker does \
             not run inside MTurk's frame, so not as an ExternalQuestion.)"
        ),
        url,
    }
}

async fn experiment_page(
    state: &AppState,
    admin: &AdminPage,
    row: &ExperimentRow,
    extras: PageExtras,
) -> Result<ExperimentPage, AppError> {
    let PageExtras {
        new_invite,
        invite_error,
        invite_form,
        new_client_token,
        client_token_error,
        client_token_note,
        settings,
        settings_note,
    } = extras;
    let config = crate::http::crowd::experiment_config(row);
    let live = rendered(&live_view(state, admin, row, &config).await?)?;
    let config_json = serde_json::from_str::<serde_json::Value>(&row.config_json)
        .and_then(|v| serde_json::to_string_pretty(&v))
        .unwrap_or_else(|_| row.config_json.clone());
    let now = now_ms();
    let invites = state
        .store
        .list_invites(row.id)
        .await?
        .iter()
        .rev()
        .map(|i| invite_view(i, now))
        .collect();
    let external = row.env_id == crate::http::EXTERNAL_ENV;
    let client_tokens = if external {
        state
            .store
            .list_client_tokens(row.id)
            .await?
            .into_iter()
            .rev()
            .map(|t| ClientTokenView {
                id: t.id,
                note: t.note,
                created: utc(t.created_at),
                revoked: t.revoked_at.is_some(),
            })
            .collect()
    } else {
        Vec::new()
    };
    Ok(ExperimentPage {
        title: format!("{} — Clicker admin", row.name),
        csrf: admin.csrf(),
        id: row.id.0,
        name: row.name.clone(),
        status: row.status.as_str(),
        running: row.status == ExperimentStatus::Running,
        resumable: matches!(
            row.status,
            ExperimentStatus::Paused | ExperimentStatus::Failed
        ),
        error: row.error.clone(),
        live,
        config_json,
        invites,
        new_invite,
        invite_error,
        invite_form: invite_form.unwrap_or_default(),
        client_tokens,
        new_client_token,
        client_token_error,
        client_token_note: client_token_note.unwrap_or_default(),
        settings: settings.unwrap_or_else(|| SettingsForm::of(&config)),
        settings_note,
        watches: config.feedback.wants_presses(),
        external,
        budget_unit: if config.feedback == crate::config::FeedbackMode::Evaluative {
            "presses"
        } else {
            "labels"
        },
    })
}

/// The figures, plots, clips and trainers of an experiment as they are now.
async fn live_view(
    state: &AppState,
    admin: &AdminPage,
    row: &ExperimentRow,
    config: &ExperimentConfig,
) -> Result<ExperimentLive, AppError> {
    let store = &state.store;
    let id = row.id;
    let now = now_ms();
    // TAMER alone never trains PPO: its clips are played on Ĥ, not by "policy v0"; a
    // client's clips are its uploads.
    let tamer_alone = config.is_tamer_alone();
    let external = row.env_id == crate::http::EXTERNAL_ENV;
    let evaluative = if config.feedback.wants_presses() {
        let rule = config.applied_combination().filter(|_| !external);
        Some(evaluative_view(state, id, config.evaluative.presses_first, rule).await?)
    } else {
        None
    };
    let clips = store
        .newest_policy_clips(id, CLIPS_SHOWN)
        .await?
        .into_iter()
        .map(|c| {
            let urls = crate::http::clips::clip_urls(state, &c);
            ClipView {
                video: urls.gif.is_none() && urls.video,
                url: urls.gif.unwrap_or(urls.player),
                caption: format!(
                    "{} {}: true return {}",
                    clip_source(&c, external, tamer_alone),
                    c.segment_id,
                    true_return_text(c.true_return)
                ),
            }
        })
        .collect();
    let trainer_stats = store.trainer_stats(id).await?;
    let worker = state.workers.status(id);
    let worker_hint = worker
        .as_ref()
        .and_then(|w| crowd_hint(w, config, &trainer_stats));
    let trainers_total = trainer_stats.len();
    let trainers = trainer_stats
        .iter()
        .take(TRAINERS_SHOWN)
        .map(trainer_view)
        .collect();
    Ok(ExperimentLive {
        csrf: admin.csrf(),
        id: id.0,
        env: row.env_id.clone(),
        worker_state: worker.as_ref().map_or("stopped", |w| w.state.as_words()),
        worker_message: worker.map(|w| w.message),
        worker_hint,
        created: utc(row.created_at),
        env_steps: thousands(row.env_steps.max(0) as usize),
        policy_version: row.policy_version,
        reward_version: row.reward_model_version,
        labels: store.count_labels(id).await?,
        labels_last_hour: store.count_labels_since(id, now - HOUR_MS).await?,
        answers: {
            let c = store.count_labels_by_choice(id).await?;
            format!(
                "left {} · right {} · equal {} · can't tell {}",
                c.left, c.right, c.equal, c.cant_tell
            )
        },
        open_tasks: store.count_open_tasks(id).await?,
        leases: store.count_live_leases(id, now).await?,
        labels_cumulative: labels_cumulative(state, id).await?,
        labels_hourly: labels_hourly(state, id).await?,
        reward_plot: reward_plot(state, id).await?,
        returns_plot: returns_plot(state, id).await?,
        evaluative,
        clips,
        trainers,
        trainers_total: thousands(trainers_total),
        trainers_hidden: trainers_total.saturating_sub(TRAINERS_SHOWN),
        crowd: CrowdSummary::of(
            &trainer_stats,
            crate::http::crowd::study_closed(state, row)
                .await?
                .is_some(),
        ),
        takes_presses: config.feedback.wants_presses(),
        external,
    })
}

/// Where a clip caption's segment came from.
fn clip_source(clip: &crate::store::ClipSummary, external: bool, tamer_alone: bool) -> String {
    if external {
        "uploaded segment".to_string()
    } else if tamer_alone {
        "acting on Ĥ (TAMER), segment".to_string()
    } else {
        format!("policy v{}, segment", clip.policy_version)
    }
}

/// A clip caption's true return: unknown for a client's segment sent without true rewards.
fn true_return_text(true_return: Option<f64>) -> String {
    true_return.map_or_else(|| "not sent".to_string(), |r| format!("{r:.1}"))
}

/// The live part of the experiment page alone, for its script to put in place.
async fn live(
    State(state): State<AppState>,
    admin: AdminPage,
    Path(raw): Path<String>,
) -> Result<Response, PageError> {
    let id = experiment_id(&raw)?;
    let row = state.experiment_or_404(id).await?;
    let config = crate::http::crowd::experiment_config(&row);
    let html = rendered(&live_view(&state, &admin, &row, &config).await?)?;
    Ok(live_part(html))
}

async fn show(
    State(state): State<AppState>,
    admin: AdminPage,
    Path(raw): Path<String>,
) -> Result<Response, PageError> {
    let row = state.experiment_or_404(experiment_id(&raw)?).await?;
    let view = experiment_page(&state, &admin, &row, PageExtras::default()).await?;
    Ok(page(StatusCode::OK, view))
}

fn back_to(id: ExperimentId) -> Response {
    Redirect::to(&format!("/admin/experiments/{id}")).into_response()
}

async fn pause(
    State(state): State<AppState>,
    admin: AdminPage,
    Path(raw): Path<String>,
    AdminForm(form): AdminForm<CsrfForm>,
) -> Result<Response, PageError> {
    admin.check(&form.csrf)?;
    let id = experiment_id(&raw)?;
    state.pause_experiment(id).await?;
    Ok(back_to(id))
}

async fn resume(
    State(state): State<AppState>,
    admin: AdminPage,
    Path(raw): Path<String>,
    AdminForm(form): AdminForm<CsrfForm>,
) -> Result<Response, PageError> {
    admin.check(&form.csrf)?;
    let id = experiment_id(&raw)?;
    state.resume_experiment(id).await?;
    Ok(back_to(id))
}

#[derive(Debug, Default, Deserialize)]
#[serde(default)]
struct InviteForm {
    csrf: String,
    max_uses: String,
    expires_in_hours: String,
    note: String,
}

async fn create_invite(
    State(state): State<AppState>,
    admin: AdminPage,
    Path(raw): Path<String>,
    headers: HeaderMap,
    AdminForm(form): AdminForm<InviteForm>,
) -> Result<Response, PageError> {
    admin.check(&form.csrf)?;
    let id = experiment_id(&raw)?;
    let row = state.experiment_or_404(id).await?;
    let made = async {
        let req = CreateInvite {
            max_uses: super::number(&form.max_uses, "max uses")?,
            expires_in_hours: super::number(&form.expires_in_hours, "expires in hours")?,
            note: form.note.clone(),
        };
        state.create_invite(id, &req).await
    }
    .await;
    match made {
        Ok(created) => {
            tracing::info!(experiment = %id, invite = created.invite.id, "invite created from the dashboard");
            let view = new_invite_view(&created, &state.config, &headers);
            let page_ = experiment_page(
                &state,
                &admin,
                &row,
                PageExtras {
                    new_invite: Some(view),
                    ..PageExtras::default()
                },
            )
            .await?;
            Ok(page(StatusCode::CREATED, page_))
        }
        Err(e @ AppError::Unprocessable(_)) => {
            let page_ = experiment_page(
                &state,
                &admin,
                &row,
                PageExtras {
                    invite_error: Some(e.to_string()),
                    invite_form: Some(form),
                    ..PageExtras::default()
                },
            )
            .await?;
            Ok(page(StatusCode::UNPROCESSABLE_ENTITY, page_))
        }
        Err(e) => Err(PageError(e)),
    }
}

async fn change_settings(
    State(state): State<AppState>,
    admin: AdminPage,
    Path(raw): Path<String>,
    AdminForm(form): AdminForm<SettingsForm>,
) -> Result<Response, PageError> {
    admin.check(&form.csrf)?;
    let id = experiment_id(&raw)?;
    let row = state.experiment_or_404(id).await?;
    let config = crate::http::crowd::experiment_config(&row);
    let mut budget = false;
    let changed = match form.parse(&config) {
        Ok(settings) => {
            budget = settings.changes_budget();
            state.change_settings(id, &settings).await
        }
        Err(e) => Err(e),
    };
    match changed {
        Ok(row) => {
            tracing::info!(experiment = %id, "crowd settings changed from the dashboard");
            let extras = PageExtras {
                settings_note: Some(SettingsNote {
                    saved: true,
                    message: if budget {
                        "Saved: trainers see the new settings from their next page or task, \
                         and the worker goes on from its checkpoint to the new budget."
                            .into()
                    } else {
                        "Saved: trainers see the new settings from their next page or task.".into()
                    },
                }),
                ..PageExtras::default()
            };
            let page_ = experiment_page(&state, &admin, &row, extras).await?;
            Ok(page(StatusCode::OK, page_))
        }
        Err(e @ (AppError::Unprocessable(_) | AppError::Conflict(_))) => {
            let status = e.status_code();
            let extras = PageExtras {
                settings: Some(form),
                settings_note: Some(SettingsNote {
                    saved: false,
                    message: e.to_string(),
                }),
                ..PageExtras::default()
            };
            let page_ = experiment_page(&state, &admin, &row, extras).await?;
            Ok(page(status, page_))
        }
        Err(e) => Err(PageError(e)),
    }
}

#[derive(Debug, Default, Deserialize)]
#[serde(default)]
struct ClientTokenForm {
    csrf: String,
    note: String,
}

async fn create_client_token(
    State(state): State<AppState>,
    admin: AdminPage,
    Path(raw): Path<String>,
    AdminForm(form): AdminForm<ClientTokenForm>,
) -> Result<Response, PageError> {
    admin.check(&form.csrf)?;
    let id = experiment_id(&raw)?;
    let row = state.experiment_or_404(id).await?;
    if row.env_id != crate::http::EXTERNAL_ENV {
        return Err(AppError::Conflict(format!(
            "experiment {id} runs a built-in environment: it has no client program to give a token"
        ))
        .into());
    }
    let (status, extras) = match state.create_client_token(id, &form.note).await {
        Ok((_, token)) => (
            StatusCode::CREATED,
            PageExtras {
                new_client_token: Some(token),
                ..PageExtras::default()
            },
        ),
        Err(e @ AppError::Unprocessable(_)) => (
            StatusCode::UNPROCESSABLE_ENTITY,
            PageExtras {
                client_token_error: Some(e.to_string()),
                client_token_note: Some(form.note),
                ..PageExtras::default()
            },
        ),
        Err(e) => return Err(PageError(e)),
    };
    let page_ = experiment_page(&state, &admin, &row, extras).await?;
    Ok(page(status, page_))
}

async fn revoke_client_token(
    State(state): State<AppState>,
    admin: AdminPage,
    Path((raw, raw_token)): Path<(String, String)>,
    AdminForm(form): AdminForm<CsrfForm>,
) -> Result<Response, PageError> {
    admin.check(&form.csrf)?;
    let id = experiment_id(&raw)?;
    let not_found =
        || AppError::NotFound(format!("experiment {id} has no client token {raw_token:?}"));
    let token: i64 = raw_token.parse().map_err(|_| not_found())?;
    // The token must belong to the experiment the page is about.
    let belongs = state
        .store
        .list_client_tokens(id)
        .await?
        .iter()
        .any(|t| t.id == token);
    if !belongs {
        return Err(not_found().into());
    }
    state.store.revoke_client_token(token).await?;
    tracing::info!(experiment = %id, client_token = token, "client token revoked from the dashboard");
    Ok(Redirect::to(&format!("/admin/experiments/{id}#client-tokens")).into_response())
}

async fn revoke_invite(
    State(state): State<AppState>,
    admin: AdminPage,
    Path((raw, raw_invite)): Path<(String, String)>,
    AdminForm(form): AdminForm<CsrfForm>,
) -> Result<Response, PageError> {
    admin.check(&form.csrf)?;
    let id = experiment_id(&raw)?;
    let not_found = || AppError::NotFound(format!("experiment {id} has no invite {raw_invite:?}"));
    let invite: i64 = raw_invite.parse().map_err(|_| not_found())?;
    // The invite must belong to the experiment the page is about.
    let belongs = state
        .store
        .list_invites(id)
        .await?
        .iter()
        .any(|i| i.id == invite);
    if !belongs {
        return Err(not_found().into());
    }
    state.store.revoke_invite(invite).await?;
    tracing::info!(experiment = %id, invite, "invite revoked from the dashboard");
    Ok(back_to(id))
}

async fn set_trainer_status(
    State(state): State<AppState>,
    admin: AdminPage,
    Path((raw, raw_trainer, action)): Path<(String, String, String)>,
    AdminForm(form): AdminForm<CsrfForm>,
) -> Result<Response, PageError> {
    admin.check(&form.csrf)?;
    let id = experiment_id(&raw)?;
    state.experiment_or_404(id).await?;
    let (status, reason) = match action.as_str() {
        "pause" => (TrainerStatus::Paused, Some("paused by an admin")),
        "resume" => (TrainerStatus::Active, None),
        other => {
            return Err(AppError::NotFound(format!(
                "no trainer action {other:?}; use pause or resume"
            ))
            .into())
        }
    };
    let not_found = || AppError::NotFound(format!("no trainer with id {raw_trainer:?}"));
    let trainer = TrainerId(raw_trainer.parse().map_err(|_| not_found())?);
    if !state
        .store
        .set_trainer_status(&StatusChange {
            trainer,
            status,
            reason,
            by: ChangedBy::Admin,
            experiment: Some(id),
        })
        .await?
    {
        return Err(not_found().into());
    }
    tracing::info!(experiment = %id, trainer = %trainer, status = status.as_str(), "trainer status set from the dashboard");
    Ok(back_to(id))
}

/// Every pause and resume of the experiment's trainers, oldest first: who, when, by whom,
/// why and in which experiment (empty: the admin API's, for every experiment).
async fn status_changes_csv(
    State(state): State<AppState>,
    _admin: AdminPage,
    Path(raw): Path<String>,
) -> Result<Response, PageError> {
    use crate::export::csv_field;
    let id = experiment_id(&raw)?;
    state.experiment_or_404(id).await?;
    let changes = state.store.status_changes_in(id).await?;
    let mut body =
        String::from("id,trainer_id,status,reason,changed_by,experiment_id,created_at_ms\n");
    for c in &changes {
        let _ = writeln!(
            body,
            "{},{},{},{},{},{},{}",
            c.id,
            c.trainer_id,
            c.status.as_str(),
            csv_field(c.reason.as_deref().unwrap_or_default()),
            c.changed_by.as_str(),
            c.experiment_id.map(|e| e.to_string()).unwrap_or_default(),
            c.created_at,
        );
    }
    Ok(download(
        body,
        "text/csv; charset=utf-8",
        format!("experiment-{id}-status-changes.csv"),
    ))
}

/// An export as a download streamed a page at a time, the records of `clicker export`
/// (true returns, env and client refs included): memory holds one page, not the file (a
/// study of 400,000 labels made a 63 MB body). A failure half-way is logged and cuts the
/// download short, which the browser shows as failed.
async fn streamed_export(
    state: &AppState,
    raw: &str,
    records: ExportRecords,
    format: ExportFormat,
) -> Result<Response, PageError> {
    use crate::export::{export_page, header};
    let id = experiment_id(raw)?;
    let row = state.experiment_or_404(id).await?;
    let store = state.store.clone();
    let first = header(records, format).into_bytes();
    // (the header, then pages; the id to continue after, or None when done)
    let pages = futures_util::stream::unfold((Some(first), Some(0i64)), move |(first, after)| {
        let (store, row) = (store.clone(), row.clone());
        async move {
            if let Some(first) = first {
                return Some((Ok(axum::body::Bytes::from(first)), (None, after)));
            }
            let after = after?;
            match export_page(&store, &row, records, format, after, EXPORT_PAGE).await {
                Ok((bytes, _, next)) => Some((Ok(axum::body::Bytes::from(bytes)), (None, next))),
                Err(e) => {
                    tracing::warn!(experiment = %row.id, error = %e, "export cut short");
                    Some((Err(std::io::Error::other(e.to_string())), (None, None)))
                }
            }
        }
    });
    let what = match records {
        ExportRecords::Labels => "labels",
        ExportRecords::Presses => "presses",
        ExportRecords::WatchClips => "watch-clips",
    };
    let (content_type, ext) = match format {
        ExportFormat::Jsonl => ("application/x-ndjson", "jsonl"),
        ExportFormat::Csv => ("text/csv; charset=utf-8", "csv"),
    };
    Ok(attachment(
        axum::body::Body::from_stream(pages),
        content_type,
        format!("experiment-{id}-{what}.{ext}"),
    ))
}

fn download(body: String, content_type: &'static str, filename: String) -> Response {
    attachment(axum::body::Body::from(body), content_type, filename)
}

fn attachment(body: axum::body::Body, content_type: &'static str, filename: String) -> Response {
    (
        StatusCode::OK,
        [
            (header::CONTENT_TYPE, content_type.to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{filename}\""),
            ),
            (header::CACHE_CONTROL, "no-store".to_string()),
        ],
        body,
    )
        .into_response()
}

async fn trainers_csv(
    State(state): State<AppState>,
    _admin: AdminPage,
    Path(raw): Path<String>,
) -> Result<Response, PageError> {
    use crate::export::csv_field;
    let id = experiment_id(&raw)?;
    state.experiment_or_404(id).await?;
    let stats = state.store.trainer_stats(id).await?;
    let mut body = String::from(
        "trainer_id,display_name,platform,external_id,status,status_reason,labels,\
         gold_answered,gold_correct,gold_accuracy,agreement,median_response_ms,median_held_ms,\
         skips,presses,\
         watched_seconds,last_label_at_ms,completed_at_ms,completed_by,study_id,session_id,\
         later_session_ids,enrolled_at_ms,role,agreement_pairs\n",
    );
    let number = |v: Option<f64>| v.map(|v| format!("{v:.4}")).unwrap_or_default();
    let int = |v: Option<i64>| v.map(|v| v.to_string()).unwrap_or_default();
    for t in &stats {
        let _ = writeln!(
            body,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:.1},{},{},{},{},{},{},{},{},{}",
            t.trainer_id,
            csv_field(&t.display_name),
            csv_field(t.platform.as_deref().unwrap_or_default()),
            csv_field(t.external_id.as_deref().unwrap_or_default()),
            t.status.as_str(),
            csv_field(t.status_reason.as_deref().unwrap_or_default()),
            t.labels,
            t.gold_answered,
            t.gold_correct,
            number(t.gold_accuracy()),
            number(t.agreement()),
            int(t.median_response_ms),
            int(t.median_held_ms),
            t.skips,
            t.presses,
            t.watched_seconds,
            int(t.last_label_at),
            int(t.completed_at),
            t.completed_by.map(|by| by.as_str()).unwrap_or_default(),
            csv_field(t.study_id.as_deref().unwrap_or_default()),
            csv_field(t.session_id.as_deref().unwrap_or_default()),
            csv_field(&t.later_session_ids.join(" ")),
            int(t.enrolled_at),
            if t.admin { "admin" } else { "trainer" },
            t.agreement_pairs,
        );
    }
    Ok(download(
        body,
        "text/csv; charset=utf-8",
        format!("experiment-{id}-trainers.csv"),
    ))
}
