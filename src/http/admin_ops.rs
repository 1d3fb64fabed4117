//! What admins do, shared by the dashboard's forms and the REST API: create, pause and resume experiments, invite trainers.

use super::{hash_token, new_token, AppError, AppState};
use crate::config::ExperimentConfig;
use crate::domain::ExperimentId;
use crate::store::{
    ClientTokenRow, ExperimentRow, ExperimentStatus, InviteRow, NewExperiment, NewInvite,
};
use crate::worker::WorkerContext;
use serde::{Deserialize, Deserializer};

pub use crate::sim::EXTERNAL_ENV;

/// What an admin asks for when creating an experiment.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateExperiment {
    pub name: String,
    /// A built-in environment id, or "external".
    pub env: String,
    #[serde(default, deserialize_with = "null_is_default")]
    pub config: ExperimentConfig,
}

/// `null` read as the field left out (the document calls these fields nullable, and
/// generated clients send `null` for a field they were not given).
fn null_is_default<'de, D, T>(deserializer: D) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de> + Default,
{
    Ok(Option::<T>::deserialize(deserializer)?.unwrap_or_default())
}

/// The settings of an experiment an admin may change while it runs. The crowd's — those
/// the pages and the hand-out read at every request — take effect at once; the budgets
/// (`total_labels`, `total_timesteps`) restart the worker from its checkpoint, and reopen a
/// finished experiment so it trains on. A field left out stays as it is; `null` clears it.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SettingsChange {
    /// Labels (presses, for an evaluative experiment) wanted in all: no fewer than are in;
    /// `null`, no budget (labels are taken until the experiment is stopped).
    #[serde(default, deserialize_with = "present")]
    pub total_labels: Option<Option<usize>>,
    /// PPO's budget of environment steps: no fewer than it has taken; cannot be cleared.
    #[serde(default, deserialize_with = "present")]
    pub total_timesteps: Option<Option<u64>>,
    #[serde(default, deserialize_with = "present")]
    pub instructions: Option<Option<String>>,
    #[serde(default, deserialize_with = "present")]
    pub quota: Option<Option<usize>>,
    #[serde(default, deserialize_with = "present")]
    pub watch_quota_seconds: Option<Option<f64>>,
    #[serde(default, deserialize_with = "present")]
    pub completion_code: Option<Option<String>>,
    #[serde(default, deserialize_with = "present")]
    pub pause_below_gold_accuracy: Option<Option<f64>>,
    /// Cannot be cleared.
    #[serde(default, deserialize_with = "present")]
    pub min_gold_labels: Option<Option<usize>>,
}

/// A field that is in the body, `null` or not: `Some(None)` for `null`, so it differs from
/// a field left out (`None`, through `#[serde(default)]`).
fn present<'de, D: Deserializer<'de>, T: Deserialize<'de>>(
    d: D,
) -> Result<Option<Option<T>>, D::Error> {
    Option::<T>::deserialize(d).map(Some)
}

impl SettingsChange {
    /// Whether the change touches what the worker reads once, at its start.
    pub fn changes_budget(&self) -> bool {
        self.total_labels.is_some() || self.total_timesteps.is_some()
    }

    /// `config` with these settings changed; a 422 for a `null` that has nothing to clear
    /// to (PPO's budget, the gold minimum).
    pub fn apply_to(&self, config: &mut ExperimentConfig) -> Result<(), AppError> {
        let not_clearable = |field: &str| {
            AppError::Unprocessable(format!(
                "{field} cannot be cleared (null); give a number, or leave it out to keep it"
            ))
        };
        if let Some(total) = self.total_labels {
            config.total_labels = total;
        }
        match self.total_timesteps {
            Some(Some(steps)) => config.total_timesteps = Some(steps),
            Some(None) => return Err(not_clearable("total_timesteps")),
            None => {}
        }
        if let Some(text) = &self.instructions {
            config.instructions = text
                .as_deref()
                .unwrap_or_default()
                .trim()
                .replace("\r\n", "\n");
        }
        if let Some(quota) = self.quota {
            config.quota = quota;
        }
        if let Some(seconds) = self.watch_quota_seconds {
            config.watch_quota_seconds = seconds;
        }
        if let Some(code) = &self.completion_code {
            config.completion_code = code
                .as_deref()
                .map(str::trim)
                .filter(|c| !c.is_empty())
                .map(String::from);
        }
        if let Some(accuracy) = self.pause_below_gold_accuracy {
            config.pause_below_gold_accuracy = accuracy;
        }
        match self.min_gold_labels {
            Some(Some(n)) => config.min_gold_labels = n,
            Some(None) => return Err(not_clearable("min_gold_labels")),
            None => {}
        }
        Ok(())
    }
}

/// What an admin asks for when inviting trainers.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateInvite {
    /// `None`: a multi-use link (e.g. a Prolific study URL); `Some(1)`: single-use.
    pub max_uses: Option<i64>,
    /// Lifetime in hours; `None`: until revoked.
    pub expires_in_hours: Option<f64>,
    #[serde(default, deserialize_with = "null_is_default")]
    pub note: String,
}

/// A new invite and its code, which is shown this once and stored only hashed.
#[derive(Debug, Clone)]
pub struct CreatedInvite {
    pub invite: InviteRow,
    pub code: String,
}

impl CreatedInvite {
    /// The path trainers open; Prolific and MTurk append their ids as query parameters.
    pub fn join_path(&self) -> String {
        format!("/join/{}", self.code)
    }
}

/// Why an external experiment takes no PPO budget, at creation and when changed.
const EXTERNAL_TIMESTEPS: &str =
    "total_timesteps: an external environment's policy trains in the client; leave it out";

impl AppState {
    pub fn worker_context(&self) -> WorkerContext {
        WorkerContext {
            store: self.store.clone(),
            clips: self.clips.clone(),
            runtime: tokio::runtime::Handle::current(),
        }
    }

    /// Starts the worker of a running built-in experiment (none for external ones).
    pub fn start_worker(&self, experiment: &ExperimentRow) {
        if self.config.start_workers && experiment.env_id != EXTERNAL_ENV {
            self.workers.start(self.worker_context(), experiment.id);
        }
    }

    pub async fn experiment_or_404(&self, id: ExperimentId) -> Result<ExperimentRow, AppError> {
        self.store
            .experiment(id)
            .await?
            .ok_or_else(|| AppError::NotFound(format!("no experiment with id {id}")))
    }

    /// Changes an experiment's settings: the crowd's for the next request; the budgets by
    /// restarting its worker from the checkpoint (a finished experiment runs again).
    /// Refused (422) as creation would refuse the result, or a budget below what is done;
    /// 409 if another change landed meanwhile.
    pub async fn change_settings(
        &self,
        id: ExperimentId,
        settings: &SettingsChange,
    ) -> Result<ExperimentRow, AppError> {
        let row = self.experiment_or_404(id).await?;
        let mut config: ExperimentConfig =
            serde_json::from_str::<ExperimentConfig>(&row.config_json)
                .map_err(|e| AppError::Internal(anyhow::anyhow!("unreadable config: {e}")))?
                .upgraded();
        settings.apply_to(&mut config)?;
        config.validate().map_err(AppError::Unprocessable)?;
        let budget = settings.changes_budget();
        if budget {
            self.check_budget(&row, &config, settings).await?;
        }
        let config_json = serde_json::to_string(&config)
            .map_err(|e| AppError::Internal(anyhow::anyhow!("cannot serialise config: {e}")))?;
        if config_json == row.config_json {
            // Nothing changes: no worker restart, no row in the history.
            return Ok(row);
        }
        // The worker reads its budgets once: it stops (checkpointing) before they change.
        let restart = budget
            && matches!(
                row.status,
                ExperimentStatus::Running | ExperimentStatus::Finished
            );
        // Stop, replace and start run in a task of their own: a request given up while the
        // worker finished its step (a client's or a proxy's timeout) left the worker stopped
        // and the change unmade, under "running", for good.
        let state = self.clone();
        let before = row.config_json.clone();
        let replaced = tokio::spawn(async move {
            state
                .replace_settings(id, &before, &config_json, restart)
                .await
        })
        .await
        .map_err(|e| AppError::Internal(anyhow::anyhow!("changing the settings: {e}")))??;
        if !replaced {
            return Err(AppError::Conflict(
                "the experiment's settings changed while these were applied: read them again and retry"
                    .into(),
            ));
        }
        tracing::info!(experiment = %id, budget, "settings changed");
        let row = self.experiment_or_404(id).await?;
        // A client's budget lowered to what is in finishes it.
        if budget && super::crowd::finish_external_at_budget(self, &row).await? {
            return self.experiment_or_404(id).await;
        }
        Ok(row)
    }

    /// Stores the new config if the stored one is still `before`, stopping the worker first
    /// and starting it again after when `restart`. A study that finished meanwhile (the
    /// worker's last step ended as it was asked to stop) is reopened as one finished before.
    async fn replace_settings(
        &self,
        id: ExperimentId,
        before: &str,
        config_json: &str,
        restart: bool,
    ) -> Result<bool, AppError> {
        let _lifecycle = self.workers.lifecycle(id).await;
        if restart {
            let workers = self.workers.clone();
            tokio::task::spawn_blocking(move || workers.stop(id))
                .await
                .map_err(|e| AppError::Internal(anyhow::anyhow!("stopping the worker: {e}")))?;
        }
        let replaced = self
            .store
            .replace_experiment_config(id, before, config_json)
            .await?;
        if restart {
            let stopped = self.experiment_or_404(id).await?;
            if stopped.status == ExperimentStatus::Finished && replaced {
                self.store
                    .set_experiment_status(id, ExperimentStatus::Running, None)
                    .await?;
            }
            let now = self.experiment_or_404(id).await?;
            if now.status == ExperimentStatus::Running {
                self.start_worker(&now);
            }
        }
        Ok(replaced)
    }

    /// A new budget must leave what is done within it, and suit the experiment.
    async fn check_budget(
        &self,
        row: &ExperimentRow,
        config: &ExperimentConfig,
        settings: &SettingsChange,
    ) -> Result<(), AppError> {
        if let Some(Some(total)) = settings.total_labels {
            let (done, unit) = if config.feedback == crate::config::FeedbackMode::Evaluative {
                (self.store.count_presses(row.id).await?, "presses")
            } else {
                (self.store.count_labels(row.id).await?, "labels")
            };
            if (total as i64) < done {
                return Err(AppError::Unprocessable(format!(
                    "total_labels {total} is fewer than the {done} {unit} already in"
                )));
            }
        }
        if let Some(Some(steps)) = settings.total_timesteps {
            if row.env_id == EXTERNAL_ENV {
                return Err(AppError::Unprocessable(EXTERNAL_TIMESTEPS.into()));
            }
            if (steps as i64) < row.env_steps {
                return Err(AppError::Unprocessable(format!(
                    "total_timesteps {steps} is fewer than the {} env steps PPO has taken",
                    row.env_steps
                )));
            }
        }
        if row.env_id != EXTERNAL_ENV {
            crate::worker::learner_config(&row.env_id, config).map_err(AppError::Unprocessable)?;
        }
        Ok(())
    }

    /// Validates and creates an experiment, and starts its worker.
    pub async fn create_experiment(
        &self,
        req: &CreateExperiment,
    ) -> Result<ExperimentRow, AppError> {
        let name = experiment_name(&req.name).map_err(AppError::Unprocessable)?;
        let name = name.as_str();
        if req.env != EXTERNAL_ENV {
            let env = crate::sim::try_make(&req.env)
                .map_err(|e| AppError::Unprocessable(format!("env: {e}")))?;
            if req.config.feedback.wants_presses() {
                let discrete = matches!(env.action_space(), crate::sim::ActionSpace::Discrete(_));
                req.config
                    .evaluative
                    .combination
                    .check_fits(&req.env, discrete)
                    .map_err(AppError::Unprocessable)?;
            }
        }
        req.config.validate().map_err(AppError::Unprocessable)?;
        if req.env == EXTERNAL_ENV && req.config.total_timesteps.is_some() {
            return Err(AppError::Unprocessable(EXTERNAL_TIMESTEPS.into()));
        }
        if req.env == EXTERNAL_ENV && req.config.evaluative.presses_first.is_some() {
            return Err(AppError::Unprocessable(
                "evaluative.presses_first: an external environment's policy trains in the \
                 client, which decides how to use the presses; leave it out"
                    .into(),
            ));
        }
        if req.env == EXTERNAL_ENV && !req.config.ppo.is_empty() {
            return Err(AppError::Unprocessable(
                "ppo: an external environment's policy trains in the client; leave ppo empty"
                    .into(),
            ));
        }
        let learner = crate::worker::learner_config(&req.env, &req.config)
            .map_err(AppError::Unprocessable)?;
        // Checked at creation only (a stored study cannot change these; see each).
        crate::worker::check_update_size(&learner, &req.config).map_err(AppError::Unprocessable)?;
        req.config
            .evaluative
            .check_vocabulary_text()
            .map_err(AppError::Unprocessable)?;
        let config_json =
            serde_json::to_string(&crate::worker::config_as_run(&req.env, &req.config))
                .map_err(|e| AppError::Internal(anyhow::anyhow!("cannot serialise config: {e}")))?;
        let taken = || AppError::Conflict(format!("an experiment named {name:?} already exists"));
        // Names that differ only by case or spacing look alike on every page and export.
        let folded = name_folded(name);
        if let Some(alike) = self
            .store
            .list_experiments()
            .await?
            .into_iter()
            .find(|e| name_folded(&e.name) == folded)
        {
            if alike.name == name {
                return Err(taken());
            }
            return Err(AppError::Conflict(format!(
                "an experiment named {:?} (id {}) already exists, and {name:?} would look \
                 the same on the pages and in exports; choose a name that differs by more \
                 than case or spacing",
                alike.name, alike.id
            )));
        }
        let id = self
            .store
            .create_experiment(&NewExperiment {
                name: name.to_string(),
                env_id: req.env.clone(),
                config_json,
            })
            .await
            // Two creates of one name at once both pass the check above; the index decides.
            .map_err(|e| match e {
                e if crate::store::is_unique_violation(&e) => taken(),
                e => AppError::from(e),
            })?;
        let row = self.experiment_or_404(id).await?;
        tracing::info!(experiment = %id, env = %row.env_id, "experiment created");
        self.start_worker(&row);
        Ok(row)
    }

    /// Pauses a running experiment: no more tasks are handed out, and its worker
    /// checkpoints and stops. Pausing a paused experiment is a no-op.
    pub async fn pause_experiment(&self, id: ExperimentId) -> Result<ExperimentRow, AppError> {
        let _lifecycle = self.workers.lifecycle(id).await;
        let row = self.experiment_or_404(id).await?;
        match row.status {
            ExperimentStatus::Paused => return Ok(row),
            ExperimentStatus::Running => {}
            other => {
                return Err(AppError::Conflict(format!(
                    "experiment {id} is {}; only a running experiment can be paused",
                    other.as_str()
                )))
            }
        }
        self.store
            .set_experiment_status(id, ExperimentStatus::Paused, None)
            .await?;
        let workers = self.workers.clone();
        tokio::task::spawn_blocking(move || workers.stop(id))
            .await
            .map_err(|e| AppError::Internal(anyhow::anyhow!("stopping the worker: {e}")))?;
        tracing::info!(experiment = %id, "experiment paused");
        self.experiment_or_404(id).await
    }

    /// Resumes a paused (or failed) experiment from its last checkpoint.
    pub async fn resume_experiment(&self, id: ExperimentId) -> Result<ExperimentRow, AppError> {
        let row = self.resume_under_lock(id).await?;
        // A client's experiment whose labels came in while it was paused (from trainers
        // holding a pair) has no worker to finish it. After the lock: it takes it too.
        if super::crowd::finish_external_at_budget(self, &row).await? {
            return self.experiment_or_404(id).await;
        }
        Ok(row)
    }

    async fn resume_under_lock(&self, id: ExperimentId) -> Result<ExperimentRow, AppError> {
        let _lifecycle = self.workers.lifecycle(id).await;
        let row = self.experiment_or_404(id).await?;
        match row.status {
            // Running without a worker (one that stopped for a change it never saw through)
            // gets one; a live worker is left alone.
            ExperimentStatus::Running => {
                self.start_worker(&row);
                return Ok(row);
            }
            ExperimentStatus::Paused | ExperimentStatus::Failed => {}
            ExperimentStatus::Finished if row.env_id == EXTERNAL_ENV => {
                return Err(AppError::Conflict(format!(
                    "experiment {id} is finished: it has all its total_labels; raise them \
                     (PATCH, as the admin) to ask for more"
                )))
            }
            ExperimentStatus::Finished => {
                return Err(AppError::Conflict(format!(
                    "experiment {id} is finished; raise its total_labels or total_timesteps \
                     (PATCH) to train it further"
                )))
            }
        }
        self.store
            .set_experiment_status(id, ExperimentStatus::Running, None)
            .await?;
        let row = self.experiment_or_404(id).await?;
        self.start_worker(&row);
        tracing::info!(experiment = %id, "experiment resumed");
        Ok(row)
    }

    /// Makes a client token for `experiment` (see `http::client_tokens`): the row and the
    /// token itself, which is not kept.
    pub async fn create_client_token(
        &self,
        experiment: ExperimentId,
        note: &str,
    ) -> Result<(ClientTokenRow, String), AppError> {
        let note = note.trim();
        check_note(note)?;
        self.experiment_or_404(experiment).await?;
        let token = new_token();
        let row = self
            .store
            .create_client_token(experiment, &hash_token(&token), note)
            .await?;
        tracing::info!(%experiment, client_token = row.id, "client token made");
        Ok((row, token))
    }

    /// Makes an invite link to `experiment`.
    pub async fn create_invite(
        &self,
        experiment: ExperimentId,
        req: &CreateInvite,
    ) -> Result<CreatedInvite, AppError> {
        self.experiment_or_404(experiment).await?;
        if let Some(m) = req.max_uses {
            if !(1..=1_000_000).contains(&m) {
                return Err(AppError::Unprocessable(format!(
                    "max_uses must be 1-1000000, or left out for a multi-use link; got {m}"
                )));
            }
        }
        let expires_at = match req.expires_in_hours {
            // At least a second: a link that has expired when it is made is no link.
            Some(h) if (1.0 / 3600.0..=24.0 * 366.0).contains(&h) => {
                Some(crate::store::now_ms() + (h * 3_600_000.0) as i64)
            }
            Some(h) => {
                return Err(AppError::Unprocessable(format!(
                    "expires_in_hours must be at least 1/3600 (a second) and at most 8784 \
                     (a year); got {h}"
                )))
            }
            None => None,
        };
        let note = req.note.trim();
        check_note(note)?;
        // 128 bits is plenty for a link and keeps it short enough to paste.
        let code = new_token()[..32].to_string();
        let id = self
            .store
            .create_invite(&NewInvite {
                experiment,
                code_hash: hash_token(&code),
                code_prefix: code[..6].to_string(),
                note: note.to_string(),
                max_uses: req.max_uses,
                expires_at,
            })
            .await?;
        let invite = self
            .store
            .list_invites(experiment)
            .await?
            .into_iter()
            .find(|i| i.id == id)
            .ok_or_else(|| AppError::Internal(anyhow::anyhow!("invite {id} vanished")))?;
        Ok(CreatedInvite { invite, code })
    }
}

/// An experiment's name as given, checked and in Unicode's composed form (NFC), so one
/// name typed on two keyboards is one name: 1–80 letters (with their combining marks, as
/// Devanagari or Tamil need), digits, spaces, '-', '_' or '.', not digits alone (those read
/// as an id where a command takes an id or a name).
pub fn experiment_name(raw: &str) -> Result<String, String> {
    use unicode_normalization::{char::is_combining_mark, UnicodeNormalization};
    let name: String = raw.trim().nfc().collect();
    let mut after_letter = false;
    let chars_ok = name.chars().all(|c| {
        let ok = c.is_alphanumeric()
            || matches!(c, '-' | '_' | ' ' | '.')
            || (after_letter && is_combining_mark(c));
        after_letter = c.is_alphanumeric() || (after_letter && is_combining_mark(c));
        ok
    });
    if !(1..=80).contains(&name.chars().count()) || !chars_ok {
        return Err(format!(
            "name must be 1-80 letters, digits, spaces, '-', '_' or '.'; got {name:?}"
        ));
    }
    if name.chars().all(|c| c.is_ascii_digit()) {
        return Err(format!(
            "name {name:?} is digits alone, which `clicker export --experiment` and `clicker \
             render` would read as an experiment's id; add a letter (e.g. \"study {name}\")"
        ));
    }
    Ok(name)
}

/// A name as the eye reads it: composed (a name stored before names were), lower case,
/// runs of spaces as one.
fn name_folded(name: &str) -> String {
    use unicode_normalization::UnicodeNormalization;
    let name: String = name.nfc().collect();
    name.split(' ')
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
        .collect::<Vec<_>>()
        .join(" ")
}

/// An invite's or a client token's note: at most 200 characters, none unseen.
fn check_note(note: &str) -> Result<(), AppError> {
    if note.chars().count() > 200 {
        return Err(AppError::Unprocessable(
            "note must be at most 200 characters".into(),
        ));
    }
    if let Some(c) = crate::domain::unseen_character(note) {
        return Err(AppError::Unprocessable(
            crate::domain::unseen_character_message("note", c),
        ));
    }
    Ok(())
}
