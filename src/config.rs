//! Configuration: server settings (defaults → TOML file → CLICKER_* environment → flags) and per-experiment settings.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

/// A secret that never prints itself.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    pub fn new(s: impl Into<String>) -> Secret {
        Secret(s.into())
    }

    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl fmt::Debug for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Secret(***)")
    }
}

/// Settings of one server process.
#[derive(Debug, Clone)]
pub struct Config {
    /// Address to listen on.
    pub bind: SocketAddr,
    /// Holds the SQLite file and the clip cache.
    pub data_dir: PathBuf,
    /// The admin token; generated and printed at start-up when unset.
    pub admin_token: Option<Secret>,
    /// Environment of the default experiment created on first run.
    pub default_env: String,
    /// How long a leased task stays reserved for the trainer it was handed to.
    pub lease_ttl_secs: u64,
    /// Largest request body accepted, in bytes.
    pub max_body_bytes: usize,
    /// Largest segment upload (clip plus metadata) accepted from a client, in bytes.
    pub max_upload_bytes: usize,
    /// Start workers for running experiments (off in tests that drive workers themselves).
    pub start_workers: bool,
    /// Settings of the default experiment when it is first created.
    pub default_experiment: ExperimentConfig,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            bind: SocketAddr::from(([127, 0, 0, 1], 3000)),
            data_dir: PathBuf::from("data"),
            admin_token: None,
            default_env: "cartpole".into(),
            lease_ttl_secs: 120,
            max_body_bytes: 64 * 1024,
            max_upload_bytes: 8 * 1024 * 1024,
            start_workers: true,
            default_experiment: ExperimentConfig::default(),
        }
    }
}

/// The keys a TOML configuration file may set; every one optional.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    pub bind: Option<SocketAddr>,
    pub data_dir: Option<PathBuf>,
    pub admin_token: Option<String>,
    pub default_env: Option<String>,
    pub lease_ttl_secs: Option<u64>,
    pub max_body_bytes: Option<usize>,
    pub max_upload_bytes: Option<usize>,
}

impl FileConfig {
    pub fn read(path: &Path) -> anyhow::Result<FileConfig> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("cannot read config file {}: {e}", path.display()))?;
        toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("config file {} is invalid: {e}", path.display()))
    }

    /// Lays the file's values over `config`.
    pub fn apply(self, config: &mut Config) {
        if let Some(v) = self.bind {
            config.bind = v;
        }
        if let Some(v) = self.data_dir {
            config.data_dir = v;
        }
        if let Some(v) = self.admin_token {
            config.admin_token = Some(Secret::new(v));
        }
        if let Some(v) = self.default_env {
            config.default_env = v;
        }
        if let Some(v) = self.lease_ttl_secs {
            config.lease_ttl_secs = v;
        }
        if let Some(v) = self.max_body_bytes {
            config.max_body_bytes = v;
        }
        if let Some(v) = self.max_upload_bytes {
            config.max_upload_bytes = v;
        }
    }
}

/// How candidate pairs are chosen for labelling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueryMode {
    /// Keep the pairs the reward ensemble disagrees on most (Christiano et al.).
    Disagreement,
    /// Uniformly random pairs (the ablation).
    Uniform,
}

/// How an experiment whose environment lives in the client turns uploads into pairs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pairing {
    /// Each uploaded segment is paired with a uniformly random earlier one.
    Uniform,
    /// Only the pairs the client queues itself, with its own priorities.
    Client,
}

/// Settings of one experiment, stored as JSON with it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Seeds environments, networks and query sampling.
    pub seed: u64,
    /// Total labels wanted; `None` keeps asking as long as trainers answer, and then PPO
    /// does not wait for them.
    pub total_labels: Option<usize>,
    /// PPO's training budget in environment steps; `None` takes the environment's default.
    pub total_timesteps: Option<u64>,
    /// Steps per segment (one clip); `None` takes the environment's default.
    pub segment_len: Option<usize>,
    pub query: QueryMode,
    /// Oversampling factor of candidate pairs for disagreement selection.
    pub oversample: usize,
    /// Labels wanted per task from different trainers.
    pub redundancy: i64,
    /// Unlabelled tasks kept queued ahead of trainers.
    pub queue_ahead: usize,
    /// Labels needed before the first reward-model fit (and so before PPO starts); `None`
    /// waits for the schedule's whole first batch from the initial policy (25 % of the
    /// budget), or 10 labels when the budget is open. A first model fitted on fewer of those
    /// labels than PPO then trains on was seen to collapse the policy for good.
    pub first_fit_labels: Option<usize>,
    /// New labels that trigger a refit of the reward model.
    pub refit_every_labels: usize,
    /// PPO also waits until every queued task is answered: labels then reach the learner at
    /// the same points of training in every run, so a run with a simulated teacher is
    /// reproducible from its seed (benchmarks). People should not wait on this: off by default.
    pub lockstep_labels: bool,
    /// PPO iterations between evaluations on the true reward.
    pub eval_every_iterations: u64,
    /// Episodes per periodic evaluation.
    pub eval_episodes: usize,
    /// Episodes of the final evaluation once training is done.
    pub final_eval_episodes: usize,
    /// PPO iterations between checkpoints.
    pub checkpoint_every_iterations: u64,
    /// Markdown shown to trainers before their first task (empty: none).
    pub instructions: String,
    /// Labels a trainer gives in this experiment before the completion code is shown;
    /// `None`: no quota, trainers label as long as they like.
    pub quota: Option<usize>,
    /// The code shown at the quota, e.g. the Prolific or MTurk completion code.
    pub completion_code: Option<String>,
    /// Share of handed-out tasks that are gold (known answer), 0-0.5.
    pub gold_rate: f64,
    /// Built-in environments: pairs whose true returns differ by at least this share of the
    /// range seen so far become gold tasks, answered by the true return.
    pub gold_min_return_gap: f64,
    /// Weight each trainer's labels in the reward model by their estimated reliability (a
    /// per-trainer noise rate in the Bradley–Terry likelihood).
    pub weight_by_reliability: bool,
    /// Pause a trainer whose accuracy on gold falls below this, once they answered
    /// `min_gold_labels` gold tasks; `None`: never.
    pub pause_below_gold_accuracy: Option<f64>,
    pub min_gold_labels: usize,
    /// External environments only: how uploaded segments become pairs.
    pub pairing: Pairing,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        ExperimentConfig {
            seed: 0,
            // The benchmark's budget: enough for CartPole, ~5-7 minutes of one person's time.
            total_labels: Some(100),
            total_timesteps: None,
            segment_len: None,
            query: QueryMode::Disagreement,
            oversample: 10,
            redundancy: 1,
            queue_ahead: 6,
            first_fit_labels: None,
            refit_every_labels: 10,
            lockstep_labels: false,
            eval_every_iterations: 10,
            eval_episodes: 5,
            final_eval_episodes: 20,
            checkpoint_every_iterations: 20,
            instructions: String::new(),
            quota: None,
            completion_code: None,
            gold_rate: 0.0,
            gold_min_return_gap: 0.5,
            weight_by_reliability: false,
            pause_below_gold_accuracy: None,
            min_gold_labels: 5,
            pairing: Pairing::Uniform,
        }
    }
}

impl ExperimentConfig {
    /// Checks ranges; the message names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(len) = self.segment_len {
            if !(10..=200).contains(&len) {
                return Err(format!("segment_len must be 10-200 steps; got {len}"));
            }
        }
        if !(1..=10).contains(&self.redundancy) {
            return Err(format!("redundancy must be 1-10; got {}", self.redundancy));
        }
        if !(1..=100).contains(&self.oversample) {
            return Err(format!("oversample must be 1-100; got {}", self.oversample));
        }
        if self.queue_ahead == 0 || self.queue_ahead > 1000 {
            return Err(format!(
                "queue_ahead must be 1-1000; got {}",
                self.queue_ahead
            ));
        }
        if self.total_labels == Some(0) {
            return Err("total_labels must be at least 1 when set".into());
        }
        if self.instructions.chars().count() > 20_000 {
            return Err("instructions must be at most 20000 characters".into());
        }
        if let Some(q) = self.quota {
            if !(1..=100_000).contains(&q) {
                return Err(format!("quota must be 1-100000 labels; got {q}"));
            }
        }
        if let Some(code) = &self.completion_code {
            let ok = (1..=64).contains(&code.len())
                && code
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
            if !ok {
                return Err(format!(
                    "completion_code must be 1-64 letters, digits, '-' or '_'; got {code:?}"
                ));
            }
        }
        if !(0.0..=0.5).contains(&self.gold_rate) {
            return Err(format!("gold_rate must be 0-0.5; got {}", self.gold_rate));
        }
        if !(0.0..=1.0).contains(&self.gold_min_return_gap) {
            return Err(format!(
                "gold_min_return_gap must be 0-1; got {}",
                self.gold_min_return_gap
            ));
        }
        if let Some(a) = self.pause_below_gold_accuracy {
            if !(0.0..=1.0).contains(&a) {
                return Err(format!("pause_below_gold_accuracy must be 0-1; got {a}"));
            }
        }
        if !(1..=1000).contains(&self.min_gold_labels) {
            return Err(format!(
                "min_gold_labels must be 1-1000; got {}",
                self.min_gold_labels
            ));
        }
        Ok(())
    }
}
