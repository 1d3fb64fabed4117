//! One experiment's loop step: pull labels, refit r̂, train PPO, keep the queue of rendered pairs a little ahead.

use super::status::{thousands, WorkerState, WorkerStatus};
use super::WorkerContext;
use crate::config::{
    Combination, EvaluativeConfig, ExperimentConfig, FeedbackMode, QueryMode, SilenceModel,
};
use crate::domain::Choice;
use crate::domain::{ExperimentId, SegmentId, TrainerId, WatchClipId};
use crate::learn::evaluative::{
    covered_steps, credited_samples_after, silence_samples, value_scale, CreditWindow,
    FeedbackTally, PressEvent,
};
use crate::learn::{
    noise_rate_from_gold, Checkpoint, EvaluativeLearning, HConfig, HSample, LabelSchedule, Learner,
    LearnerConfig, Preference, QuerySelection, Segment, DISTIL_STEPS,
};
use crate::render;
use crate::store::{ModelKind, ModelRow, NewSegment, NewWatchClip, PressRow};
use anyhow::Context;
use rand::seq::SliceRandom;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::{HashMap, VecDeque};
use std::future::Future;
use std::sync::Arc;
use std::time::Instant;

/// What one call of [`ExperimentWorker::run_once`] achieved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Something was done; call again.
    Progressed,
    /// Nothing to do until trainers answer.
    WaitingForLabels,
    /// Training budget spent and every label wanted is in.
    Finished,
    /// PPO waits for its turn among the server's studies (see [`super::ComputeGate`]).
    WaitingForTurn,
    /// Done as [`Outcome::Finished`], but a pause stored while the last step ran stands:
    /// the loop ends and the experiment finishes when resumed.
    DoneWhilePaused,
}

/// Reward-model weights kept per experiment (older versions keep only their metrics).
const KEEP_REWARD_MODELS: i64 = 5;
const KEEP_CHECKPOINTS: i64 = 2;
/// Credited (s, a) samples Ĥ trains on (newest kept): ~100 bytes each on CartPole.
const H_SAMPLES: usize = 100_000;

/// Most samples of silence (SABL) one Ĥ refit adds, whatever the size of the crowd.
const SILENCE_SAMPLES: usize = 20_000;
/// Presses read from the database per query.
const PRESS_PAGE: usize = 500;
/// Presses credited per step of the loop at most, so a flood of them still leaves the
/// loop time to refit Ĥ and make clips (the rest are read on the next steps).
const PRESSES_PER_STEP: usize = 5_000;
/// Watch clips whose steps stay in memory for crediting presses and SABL's silence.
const CLIPS_CACHED: usize = 16;
/// The series `train` adds a point to at each PPO iteration (the evaluation's every
/// `eval_every_iterations`): a resume from an older checkpoint trains those iterations again.
const ITERATION_SERIES: &[&str] = &[
    "rollout_true_return",
    "rollout_predicted_return",
    "reward_part_preferences",
    "reward_part_evaluative",
    "beta",
    "mean_true_return",
];
/// Most credited states PPO is cloned on when presses come first.
const DISTIL_STATES: usize = 20_000;

/// The steps of a watch clip, in playing order, and (with SABL) the presses given on it per
/// trainer.
struct WatchedClip {
    observations: Vec<Vec<f32>>,
    actions: Vec<Vec<f32>>,
    steps_per_frame: usize,
    presses: HashMap<TrainerId, Vec<PressEvent>>,
}

impl WatchedClip {
    /// Presses kept per trainer on one clip: SABL only asks which steps a trainer's presses
    /// covered, so a trainer pressing without pause on one clip must not grow the list
    /// without bound (four a frame is more than anyone presses).
    fn presses_kept(&self) -> usize {
        4 * self
            .observations
            .len()
            .div_ceil(self.steps_per_frame.max(1))
            .max(16)
    }

    /// Keeps `event` for SABL's coverage of `trainer`'s silence, unless the trainer already
    /// has a press that covers the same steps (same frame, sign and playback rate) or has
    /// reached [`WatchedClip::presses_kept`].
    fn keep_for_silence(&mut self, trainer: TrainerId, event: PressEvent) {
        let cap = self.presses_kept();
        let kept = self.presses.entry(trainer).or_default();
        let same = |p: &PressEvent| {
            p.frame == event.frame
                && p.value.signum() == event.value.signum()
                && p.display_fps.to_bits() == event.display_fps.to_bits()
        };
        if kept.len() < cap && !kept.iter().any(same) {
            kept.push(event);
        }
    }
}

/// Longest download time of watchers' pages the worker makes clips ahead for, seconds.
const MAX_VIEWER_DOWNLOAD_S: f64 = 30.0;

/// The state of one experiment's worker, driven one step at a time.
pub struct ExperimentWorker {
    id: ExperimentId,
    env_id: String,
    config: ExperimentConfig,
    ctx: WorkerContext,
    learner: Learner,
    schedule: LabelSchedule,
    /// Trainable labels, newest last.
    preferences: VecDeque<Preference>,
    /// Who gave each of `preferences`, in the same order.
    preference_trainers: VecDeque<TrainerId>,
    /// Segments of stored tasks, by id, while a preference or a pending pair holds them.
    segments: HashMap<SegmentId, Arc<Segment>>,
    /// The stored id of each pool segment already queued in a pair, by what names it (see
    /// [`pool_key`]): query selection pairs a pool segment many times, and storing it again
    /// each time made dozens of copies of it (its clip drawn again, the database and the
    /// reward model's reads grown by as much). Past a few pools' worth the oldest is
    /// forgotten (forgetting them all at once stored a segment still in the pool again).
    stored_segments: HashMap<PoolKey, SegmentId>,
    /// `stored_segments`' keys, oldest first.
    stored_order: VecDeque<PoolKey>,
    last_label_id: i64,
    labels_received: usize,
    trainable_at_last_fit: usize,
    trainable_received: usize,
    tasks_created: usize,
    iterations: u64,
    /// False while the presses that come first (`evaluative.presses_first`) are awaited.
    distilled: bool,
    rng: ChaCha8Rng,
    feedback: FeedbackMode,
    /// Ĥ's unit: the smallest |value| of the vocabulary.
    value_scale: f32,
    last_press_id: i64,
    presses_received: usize,
    presses_at_last_fit: usize,
    h_samples: VecDeque<HSample>,
    clips: HashMap<WatchClipId, WatchedClip>,
    clip_order: VecDeque<WatchClipId>,
    /// Lately the longest a refit of Ĥ and the making of a watch clip took, seconds (each a
    /// peak that decays by a fifth per sample): how long before the end of the clip on
    /// screen the next must be begun.
    h_refit_seconds: f64,
    clip_making_seconds: f64,
    /// Watchers' recent clip download time, ms, as their pages report it
    /// ([`crate::worker::Workers::note_viewer_download`]); none when driven without pages.
    viewer_download_ms: Option<Arc<std::sync::atomic::AtomicU64>>,
    /// The server's gate PPO iterations take turns through (`None`: no gate), and this
    /// worker's place in its line while it waits for a turn.
    compute: Option<Arc<super::ComputeGate>>,
    place: Option<super::gate::Place>,
}

/// Keeps the larger of `sample` and a peak that decays by a fifth at every sample.
fn decaying_peak(peak: f64, sample: f64) -> f64 {
    sample.max(peak * 0.8)
}

/// How many labels (or presses) a stored model was fitted on, from its metrics.
fn fitted_count(model: &ModelRow, key: &str) -> Option<usize> {
    let metrics: serde_json::Value = serde_json::from_str(&model.metrics_json).ok()?;
    metrics.get(key)?.as_u64().map(|n| n as usize)
}

impl ExperimentWorker {
    /// Loads an experiment, resuming from its last checkpoint if it has one.
    pub fn load(ctx: WorkerContext, id: ExperimentId) -> anyhow::Result<ExperimentWorker> {
        Self::load_reporting(ctx, id, &|_| {})
    }

    /// As [`ExperimentWorker::load`], saying through `report` how far it is: an experiment
    /// with many presses spends a while crediting them again (Ĥ's samples are not stored).
    pub fn load_reporting(
        ctx: WorkerContext,
        id: ExperimentId,
        report: &dyn Fn(WorkerStatus),
    ) -> anyhow::Result<ExperimentWorker> {
        let row = block_on(&ctx, ctx.store.experiment(id))?
            .with_context(|| format!("experiment {id} does not exist"))?;
        let config: ExperimentConfig = serde_json::from_str(&row.config_json)
            .with_context(|| format!("experiment {id} has an invalid config"))?;
        let learner_config = learner_config(&row.env_id, &config)
            .map_err(|e| anyhow::anyhow!("experiment {id}: {e}"))?;
        let checkpoint = block_on(&ctx, ctx.store.latest_model(id, ModelKind::Checkpoint))?;
        let reward = block_on(&ctx, ctx.store.latest_model(id, ModelKind::Reward))?;
        let h_model = block_on(&ctx, ctx.store.latest_model(id, ModelKind::Feedback))?;
        // The newest reward model and Ĥ were fitted on durable labels: a worker resumes with
        // them whatever checkpoint it resumes from (refits come more often than checkpoints,
        // so after a crash they are usually newer), and numbers its next fits after them.
        let fitted_labels = reward.as_ref().and_then(|r| fitted_count(r, "labels"));
        let fitted_presses = h_model.as_ref().and_then(|h| fitted_count(h, "presses"));
        let reward = reward.map(|r| (r.weights, r.version));
        let h_model = h_model.map(|h| (h.weights, h.version));
        // Versions past the checkpoint's named policies a crash lost: the next ones are new.
        let recorded_policy_version = row.policy_version;
        let (mut learner, iterations) = match checkpoint {
            Some(row) => {
                let meta: CheckpointMeta =
                    serde_json::from_str(&row.metrics_json).with_context(|| {
                        format!(
                            "experiment {id}: checkpoint version {} has unreadable metadata",
                            row.version
                        )
                    })?;
                let checkpoint_version = row.version;
                let checkpoint = Checkpoint {
                    policy: row.weights,
                    reward: None,
                    env_steps: meta.env_steps,
                    policy_version: meta.policy_version.max(recorded_policy_version),
                    reward_version: 0,
                    h: None,
                    h_version: 0,
                };
                tracing::info!(%id, env_steps = meta.env_steps, "resuming from checkpoint");
                let learner = Learner::restore(learner_config, &checkpoint).with_context(|| {
                    format!(
                        "experiment {id}: cannot restore checkpoint version {checkpoint_version} \
                         (policy, reward model or Ĥ weights are unreadable)"
                    )
                })?;
                (learner, meta.iterations)
            }
            None => (Learner::new(learner_config)?, 0),
        };
        learner.adopt_models(reward, h_model).with_context(|| {
            format!("experiment {id}: the stored reward model or Ĥ weights are unreadable")
        })?;
        let schedule =
            LabelSchedule::new(config.total_labels, learner.config().ppo.total_timesteps);
        // As the worker counts them while it runs: its pairs, not the gold tasks.
        let tasks_created = block_on(&ctx, ctx.store.count_pairs_queued(id))? as usize;
        let mut worker = ExperimentWorker {
            id,
            env_id: row.env_id,
            rng: ChaCha8Rng::seed_from_u64(config.seed ^ 0x5eed_0f9a_1e00),
            feedback: config.feedback,
            value_scale: value_scale(config.evaluative.vocabulary.iter().map(|w| w.value)),
            last_press_id: 0,
            presses_received: 0,
            presses_at_last_fit: 0,
            h_samples: VecDeque::new(),
            clips: HashMap::new(),
            clip_order: VecDeque::new(),
            h_refit_seconds: 0.0,
            clip_making_seconds: 0.0,
            viewer_download_ms: None,
            compute: None,
            place: None,
            config,
            ctx,
            learner,
            schedule,
            preferences: VecDeque::new(),
            preference_trainers: VecDeque::new(),
            segments: HashMap::new(),
            stored_segments: HashMap::new(),
            stored_order: VecDeque::new(),
            last_label_id: 0,
            labels_received: 0,
            trainable_at_last_fit: 0,
            trainable_received: 0,
            tasks_created,
            iterations,
            distilled: false,
        };
        if worker.learner.uses_ppo() {
            let env_steps = worker.learner.env_steps() as i64;
            let dropped = block_on(
                &worker.ctx,
                worker
                    .ctx
                    .store
                    .drop_metrics_after(id, env_steps, ITERATION_SERIES),
            )?;
            if dropped > 0 {
                tracing::info!(
                    %id,
                    env_steps,
                    dropped,
                    "dropped the plot points of training iterations after the checkpoint: \
                     they are trained again"
                );
            }
        }
        // Only the newest `label_buffer` labels are trained on: the older ones are counted,
        // not read with both their segments (a restart at 100,000 labels read 200,000).
        let backlog = block_on(
            &worker.ctx,
            worker.ctx.store.label_backlog(id, worker.label_buffer()),
        )?;
        worker.last_label_id = backlog.before;
        worker.labels_received = backlog.labels;
        worker.trainable_received = backlog.trainable;
        worker.pull_labels()?;
        // Labels that came after the stored fit are still to be fitted: the next refit comes
        // when they are as many as `refit_every_labels` (or are the last ones wanted).
        worker.trainable_at_last_fit = match fitted_labels {
            Some(fitted) if worker.learner.reward_version() > 0 => worker
                .trainable_received
                .saturating_sub(worker.labels_received.saturating_sub(fitted)),
            _ => 0,
        };
        if worker.feedback.wants_presses() {
            let stored = block_on(&worker.ctx, worker.ctx.store.count_presses(id))?.max(0) as usize;
            while worker.pull_presses(Some(PRESSES_PER_STEP))? {
                report(WorkerStatus::new(
                    WorkerState::Starting,
                    format!(
                        "starting: crediting the presses stored so far ({} of {})",
                        thousands(worker.presses_received),
                        thousands(stored.max(worker.presses_received))
                    ),
                ));
            }
            if worker.learner.h_version() > 0 {
                worker.presses_at_last_fit =
                    fitted_presses.map_or(0, |fitted| fitted.min(worker.presses_received));
            }
            let samples = worker.h_samples.make_contiguous();
            worker.learner.count_feedback(samples);
        }
        // PPO trains only once its policy was cloned from Ĥ's, so a checkpoint with steps
        // is past the presses that come first. (One saved between the cloning and the first
        // PPO iteration clones again, from the same presses: no harm.)
        worker.distilled =
            worker.config.evaluative.presses_first.is_none() || worker.learner.env_steps() > 0;
        Ok(worker)
    }

    pub fn learner(&self) -> &Learner {
        &self.learner
    }

    /// One step of the loop.
    pub fn run_once(&mut self) -> anyhow::Result<Outcome> {
        if !self.distilled {
            return self.run_presses_first();
        }
        let mut progressed = false;
        let (pairs, presses) = (self.feedback.wants_pairs(), self.feedback.wants_presses());
        if pairs {
            self.pull_labels()?;
        }
        if presses {
            progressed |= self.pull_presses(Some(PRESSES_PER_STEP))?;
            if self.should_refit_h() {
                self.refit_h()?;
                progressed = true;
            }
            if self.fill_watch()? > 0 {
                progressed = true;
            }
        }
        if pairs && self.config.lockstep_labels && !self.queue_answered() {
            // Act only once every queued task is answered, so each refit, PPO iteration and
            // query sees the same labels in every run.
            return Ok(Outcome::WaitingForLabels);
        }
        if pairs && self.should_refit() {
            self.refit()?;
            progressed = true;
        }
        let has_reward = self.learner.reward_version() > 0;
        let has_signal = self.has_signal();
        let budget_left = self.learner.env_steps() < self.learner.config().ppo.total_timesteps;
        let uses_ppo = self.learner.uses_ppo();
        let mut waiting_for_turn = false;
        if uses_ppo && has_signal && budget_left && self.labels_keep_up() {
            if self.train()? {
                progressed = true;
            } else {
                waiting_for_turn = true;
            }
        } else if pairs && !has_reward && self.learner.pool_len() < self.pool_needed() {
            // Before the first reward model: roll out the initial policy for candidate segments.
            if self.train()? {
                progressed = true;
            } else {
                waiting_for_turn = true;
            }
        } else if pairs && self.learner.pool_len() < 2 && self.tasks_wanted() > self.tasks_created {
            // Restarted from a checkpoint while PPO waits for labels: nothing would roll out
            // the candidates for the pairs it waits for, and the experiment would stand still.
            let added = self.learner.refill_pool()?;
            tracing::debug!(experiment = %self.id, added, "pool of candidate segments refilled");
            progressed = true;
        }
        if !waiting_for_turn {
            // No longer waiting to train (labels fell behind, the budget is spent): a place
            // kept in line would hold up the studies behind it.
            self.place = None;
        }
        if pairs && self.fill_queue()? > 0 {
            progressed = true;
        }
        let done = if uses_ppo {
            !budget_left && self.all_labels_in()
        } else {
            // TAMER alone trains no policy: it is done when the presses wanted are in.
            self.config.total_labels.is_some() && self.all_labels_in()
        };
        if done {
            return self.finish();
        }
        Ok(if progressed {
            Outcome::Progressed
        } else if waiting_for_turn {
            Outcome::WaitingForTurn
        } else {
            Outcome::WaitingForLabels
        })
    }

    /// Whether PPO has a reward to train on: r̂, or (with presses) Ĥ or the env's reward.
    fn has_signal(&self) -> bool {
        self.learner.reward_version() > 0
            || (self.feedback.wants_presses()
                && (self.learner.h_version() > 0 || self.config.evaluative.use_env_reward))
    }

    /// What the worker is doing after its last step, or waiting for: the conditions
    /// [`ExperimentWorker::run_once`] decides by, in words.
    /// Env steps taken so far, rollouts for the candidate pool included.
    pub fn env_steps(&self) -> usize {
        self.learner.env_steps()
    }

    pub fn status(&self, outcome: Outcome) -> WorkerStatus {
        use WorkerState::*;
        let unit = match self.feedback {
            FeedbackMode::Evaluative => "presses",
            _ => "labels",
        };
        match outcome {
            Outcome::Finished => {
                return WorkerStatus::new(
                    Finished,
                    format!("finished: all the {unit} wanted are in"),
                )
            }
            Outcome::DoneWhilePaused => {
                return WorkerStatus::new(
                    Finished,
                    format!(
                    "all the {unit} wanted are in, but paused meanwhile: it finishes when resumed"
                ),
                )
            }
            Outcome::WaitingForTurn => {
                let (training, waiting) = self.compute.as_ref().map_or((0, 0), |g| g.load());
                return WorkerStatus::new(
                    Training,
                    format!(
                        "PPO waits for its turn: {training} studies train at once, {waiting} \
                         wait (one turn per core); refits and pairs go on meanwhile"
                    ),
                );
            }
            Outcome::Progressed | Outcome::WaitingForLabels => {}
        }
        let presses_in = thousands(self.presses_received);
        if !self.distilled {
            let first = self.config.evaluative.presses_first.unwrap_or(0);
            return WorkerStatus::new(
                ActingOnH,
                format!(
                    "presses come first: {presses_in} of {} are in; the agent acts on Ĥ, pairs and PPO wait",
                    thousands(first)
                ),
            );
        }
        let pairs = self.feedback.wants_pairs();
        let waiting = match self.feedback {
            FeedbackMode::Evaluative => WaitingForPresses,
            _ => WaitingForLabels,
        };
        let have = thousands(self.feedback_received());
        let of_total = match self.config.total_labels {
            Some(total) => format!(" ({} in all)", thousands(total)),
            None => String::new(),
        };
        if !self.learner.uses_ppo() {
            let h = match self.learner.h_version() {
                0 => "(no Ĥ yet: it is fit once presses credit steps)".to_string(),
                v => format!("v{v}"),
            };
            let message = match self.config.total_labels {
                Some(total) => format!(
                    "the agent acts on Ĥ {h}: {presses_in} of {} presses are in",
                    thousands(total)
                ),
                None => format!("the agent acts on Ĥ {h}: {presses_in} presses are in"),
            };
            return WorkerStatus::new(ActingOnH, message);
        }
        if pairs && self.config.lockstep_labels && !self.queue_answered() {
            let wanted = self.tasks_created * self.config.redundancy.max(1) as usize;
            return WorkerStatus::new(
                WaitingForLabels,
                format!(
                    "waiting until every queued pair is answered (lockstep_labels): {} of {} labels are in",
                    thousands(self.labels_received),
                    thousands(wanted)
                ),
            );
        }
        if !self.has_signal() {
            if pairs && self.learner.pool_len() < self.pool_needed() {
                return WorkerStatus::new(
                    RollingOut,
                    format!(
                        "rolling out the initial policy for the first pairs' clips: {} of {} segments",
                        self.learner.pool_len(),
                        self.pool_needed()
                    ),
                );
            }
            if pairs {
                return WorkerStatus::new(
                    WaitingForLabels,
                    format!(
                        "waiting for the first labels: the reward model is first fit once {} are in (\"can't tell\" aside), and {} are",
                        thousands(self.first_fit_labels()),
                        thousands(self.trainable_received)
                    ),
                );
            }
            return WorkerStatus::new(
                WaitingForPresses,
                format!(
                    "waiting for the first presses: Ĥ is first fit once {} are in, and {presses_in} are",
                    thousands(self.config.evaluative.refit_every_presses.max(1))
                ),
            );
        }
        let steps = self.learner.env_steps();
        let budget = self.learner.config().ppo.total_timesteps;
        if steps < budget {
            if self.labels_keep_up() {
                return WorkerStatus::new(
                    Training,
                    format!(
                        "training PPO: {} of {} env steps",
                        thousands(steps),
                        thousands(budget)
                    ),
                );
            }
            return WorkerStatus::new(
                waiting,
                format!(
                    "PPO waits for {unit}: the label schedule wants {} by {} env steps and {have} are in{of_total}",
                    thousands(self.schedule.labels_wanted(steps)),
                    thousands(steps)
                ),
            );
        }
        let left = self
            .config
            .total_labels
            .map_or(0, |total| total.saturating_sub(self.feedback_received()));
        WorkerStatus::new(
            waiting,
            format!(
                "PPO's budget of {} env steps is spent; waiting for the last {} {unit}{of_total}",
                thousands(budget),
                thousands(left)
            ),
        )
    }

    /// A step while the presses that come first arrive (`evaluative.presses_first`): the
    /// agent acts by TAMER on Ĥ, Ĥ is refit as presses come, no pairs are asked and PPO does
    /// not train. Once they are in, PPO's policy is cloned from Ĥ's on the credited states
    /// and the usual loop takes over.
    fn run_presses_first(&mut self) -> anyhow::Result<Outcome> {
        let first = self.config.evaluative.presses_first.unwrap_or(0);
        let mut progressed = self.pull_presses(Some(PRESSES_PER_STEP))?;
        let all_in = self.presses_received >= first;
        if !self.h_samples.is_empty()
            && (self.should_refit_h()
                || (all_in && self.presses_received > self.presses_at_last_fit))
        {
            self.refit_h()?;
            progressed = true;
        }
        // Presses that credited nothing (all too early in their clips) leave no Ĥ to clone:
        // the loop then goes on without it rather than waiting for ever.
        if all_in && (self.learner.h_version() > 0 || self.h_samples.is_empty()) {
            // The newest credited states, bounded: cloning scores them in one forward pass.
            let states: Vec<f32> = self
                .h_samples
                .iter()
                .rev()
                .take(DISTIL_STATES)
                .flat_map(|s| s.obs.iter().copied())
                .collect();
            if let Some(agreement) = self.learner.distil_h(&states, DISTIL_STEPS)? {
                self.record_metric("distilled_agreement", agreement as f64)?;
            }
            self.distilled = true;
            self.checkpoint()?;
            tracing::info!(experiment = %self.id, presses = self.presses_received, "PPO starts from Ĥ's policy");
            return Ok(Outcome::Progressed);
        }
        if self.fill_watch()? > 0 {
            progressed = true;
        }
        Ok(if progressed {
            Outcome::Progressed
        } else {
            Outcome::WaitingForLabels
        })
    }

    /// Reads labels that arrived since the last call into the preference buffer.
    fn pull_labels(&mut self) -> anyhow::Result<()> {
        loop {
            let rows = block_on(
                &self.ctx,
                self.ctx
                    .store
                    .labels_after(self.id, self.last_label_id, 500),
            )?;
            if rows.is_empty() {
                return Ok(());
            }
            for row in rows {
                self.last_label_id = row.id;
                self.labels_received += 1;
                let Some(mu_left) = row.choice.mu_left() else {
                    continue;
                };
                let left = self.segment(SegmentId(row.left_segment_id))?;
                let right = self.segment(SegmentId(row.right_segment_id))?;
                self.preferences.push_back(Preference {
                    left,
                    right,
                    mu_left,
                    noise: None,
                });
                self.preference_trainers.push_back(row.trainer_id);
                self.trainable_received += 1;
                if self.preferences.len() > self.label_buffer() {
                    self.preferences.pop_front();
                    self.preference_trainers.pop_front();
                }
            }
            self.forget_unused_segments();
        }
    }

    /// Newest labels the reward model trains on (the Atari buffer of REFERENCE §1; 3,000
    /// unless the experiment's `reward.label_buffer` says otherwise).
    fn label_buffer(&self) -> usize {
        self.learner.config().reward.label_buffer.max(1)
    }

    fn segment(&mut self, id: SegmentId) -> anyhow::Result<Arc<Segment>> {
        if let Some(s) = self.segments.get(&id) {
            return Ok(s.clone());
        }
        let row = block_on(&self.ctx, self.ctx.store.segment(id))?
            .with_context(|| format!("label refers to missing segment {id}"))?;
        let segment: Segment = serde_json::from_str(&row.data_json)
            .with_context(|| format!("segment {id} has unreadable data"))?;
        let segment = Arc::new(segment.for_training());
        self.segments.insert(id, segment.clone());
        Ok(segment)
    }

    /// Keeps memory bounded: a cached segment no preference refers to is dropped.
    fn forget_unused_segments(&mut self) {
        self.segments.retain(|_, s| Arc::strong_count(s) > 1);
    }

    fn first_fit_labels(&self) -> usize {
        let default = match self.config.total_labels {
            Some(_) => self.schedule.labels_wanted(0),
            None => 10,
        };
        self.config.first_fit_labels.unwrap_or(default).max(1)
    }

    fn should_refit(&self) -> bool {
        let new = self.trainable_received - self.trainable_at_last_fit;
        if self.learner.reward_version() == 0 {
            return self.trainable_received >= self.first_fit_labels();
        }
        new >= self.config.refit_every_labels.max(1) || (new > 0 && self.all_labels_in())
    }

    fn refit(&mut self) -> anyhow::Result<()> {
        let mut prefs: Vec<Preference> = self.preferences.iter().cloned().collect();
        if self.config.weight_by_reliability {
            // Each trainer's noise rate from their gold record, refreshed at every refit.
            let records = block_on(&self.ctx, self.ctx.store.gold_records(self.id))?;
            let prior = self.learner.config().reward.label_noise;
            for (pref, trainer) in prefs.iter_mut().zip(&self.preference_trainers) {
                let (answered, correct) = records.get(trainer).copied().unwrap_or((0, 0));
                pref.noise = Some(noise_rate_from_gold(answered, correct, prior));
            }
        }
        let report = self.learner.fit_reward(&prefs)?;
        self.trainable_at_last_fit = self.trainable_received;
        let version = self.learner.reward_version();
        let bytes = self
            .learner
            .ensemble()
            .context("a fitted learner has a reward model")?
            .to_bytes()?;
        let metrics = serde_json::json!({
            "train_loss": report.train_loss,
            "val_loss": report.val_loss,
            "val_accuracy": report.val_accuracy,
            "l2": report.l2,
            "pairs": report.pairs,
            "labels": self.labels_received,
        });
        let store = &self.ctx.store;
        block_on(
            &self.ctx,
            store.save_model(
                self.id,
                ModelKind::Reward,
                version,
                &bytes,
                &metrics.to_string(),
                KEEP_REWARD_MODELS,
            ),
        )?;
        if report.val_accuracy.is_finite() {
            self.record_metric("reward_val_accuracy", report.val_accuracy as f64)?;
        }
        // Built-in environments know the truth: how often this r̂ orders stored segments
        // as their true returns do (the dashboard plots it per version).
        if let Some(agreement) = self.reward_accuracy()? {
            self.record_metric("reward_true_agreement", agreement as f64)?;
        }
        self.record_progress()?;
        tracing::info!(experiment = %self.id, version, pairs = report.pairs, val_accuracy = report.val_accuracy, "reward model refit");
        Ok(())
    }

    /// Trainers keep up with the label schedule: every label it wants by now is in.
    /// Without this, PPO would spend its budget on a stale reward while people label.
    fn labels_keep_up(&self) -> bool {
        if self.config.total_labels.is_none() {
            return true;
        }
        self.feedback_received() >= self.schedule.labels_wanted(self.learner.env_steps())
    }

    /// What `total_labels` counts: pair labels, or presses in an evaluative-only experiment.
    fn feedback_received(&self) -> usize {
        match self.feedback {
            FeedbackMode::Evaluative => self.presses_received,
            _ => self.labels_received,
        }
    }

    /// Every task queued so far has all the labels it wants.
    fn queue_answered(&self) -> bool {
        self.labels_received >= self.tasks_created * self.config.redundancy.max(1) as usize
    }

    fn all_labels_in(&self) -> bool {
        match self.config.total_labels {
            Some(total) => self.feedback_received() >= total,
            None => true,
        }
    }

    /// Segments of the initial policy to gather before the first pairs are chosen: twice
    /// the first batch of labels, so that batch has distinct segments to compare — but no
    /// more than the pool keeps. A study of 802 labels or more asked for more than that
    /// (a quarter of the labels come first), so the pool never filled: the worker rolled
    /// out for ever and spent PPO's budget without training.
    fn pool_needed(&self) -> usize {
        let first_batch = match self.config.total_labels {
            Some(_) => self.schedule.labels_wanted(0),
            None => self.first_fit_labels(),
        };
        first_batch
            .saturating_mul(2)
            .max(2 * self.config.queue_ahead)
            .max(16)
            .min(self.learner.config().pool_size.max(2))
    }

    /// One PPO iteration, when this worker's turn has come; `false` while it waits for one
    /// (its place in line kept: it goes on refitting, queueing pairs and making clips).
    fn train(&mut self) -> anyhow::Result<bool> {
        let turn = match &self.compute {
            Some(gate) => {
                let place = self
                    .place
                    .take()
                    .unwrap_or_else(|| super::ComputeGate::join_line(gate));
                match place.try_turn() {
                    Ok(turn) => Some(turn),
                    Err(place) => {
                        self.place = Some(place);
                        return Ok(false);
                    }
                }
            }
            None => None,
        };
        let report = self.learner.train_iteration()?;
        // The turn is the rollout and update; evaluating and writing need none.
        drop(turn);
        if report.updated {
            self.iterations += 1;
            if let Some(r) = report.mean_true_episode_return {
                self.record_metric("rollout_true_return", r as f64)?;
            }
            if let Some(r) = report.mean_predicted_episode_return {
                self.record_metric("rollout_predicted_return", r as f64)?;
            }
            if let Some(part) = report.reward_part_evaluative {
                // Each feedback kind's share of the reward PPO trained on.
                self.record_metric(
                    "reward_part_preferences",
                    report.reward_part_preferences as f64,
                )?;
                self.record_metric("reward_part_evaluative", part as f64)?;
            }
            if let Some(beta) = report.beta {
                self.record_metric("beta", beta as f64)?;
            }
            if self
                .iterations
                .is_multiple_of(self.config.eval_every_iterations.max(1))
            {
                let eval = self.learner.evaluate(
                    self.config.eval_episodes,
                    self.config.seed + self.iterations,
                )?;
                self.record_metric("mean_true_return", eval.mean_return as f64)?;
                tracing::info!(
                    experiment = %self.id,
                    env_steps = self.learner.env_steps(),
                    policy_version = self.learner.policy_version(),
                    mean_true_return = eval.mean_return,
                    "policy evaluated"
                );
            }
            if self
                .iterations
                .is_multiple_of(self.config.checkpoint_every_iterations.max(1))
            {
                self.checkpoint()?;
            }
        }
        self.record_progress()?;
        Ok(true)
    }

    /// Appends a point to one of the experiment's series, at the current env step.
    fn record_metric(&self, name: &str, value: f64) -> anyhow::Result<()> {
        let env_steps = self.learner.env_steps() as i64;
        block_on(
            &self.ctx,
            self.ctx
                .store
                .record_metric(self.id, env_steps, name, value),
        )?;
        Ok(())
    }

    fn record_progress(&self) -> anyhow::Result<()> {
        block_on(
            &self.ctx,
            self.ctx.store.record_progress(
                self.id,
                self.learner.env_steps() as i64,
                self.learner.policy_version(),
                self.learner.reward_version(),
            ),
        )?;
        Ok(())
    }

    /// How many tasks should exist by now: the schedule's wish for the next iteration,
    /// but never more than `queue_ahead` beyond what trainers have answered.
    fn tasks_wanted(&self) -> usize {
        let next_steps = self.learner.env_steps() + self.learner.config().ppo.batch_size();
        let scheduled = match self.config.total_labels {
            Some(_) => self.schedule.labels_wanted(next_steps),
            None => usize::MAX,
        };
        let redundancy = self.config.redundancy.max(1) as usize;
        let answered_tasks = self.labels_received / redundancy;
        scheduled
            .min(answered_tasks + self.config.queue_ahead)
            .min(self.config.total_labels.unwrap_or(usize::MAX))
    }

    /// Renders and queues new pairs; returns how many.
    fn fill_queue(&mut self) -> anyhow::Result<usize> {
        let wanted = self.tasks_wanted();
        if wanted <= self.tasks_created || self.learner.pool_len() < 2 {
            return Ok(0);
        }
        let n = wanted - self.tasks_created;
        let pairs = self.learner.propose_pairs(n)?;
        for (left, right) in &pairs {
            let left_id = self.store_pool_segment(left)?;
            let right_id = self.store_pool_segment(right)?;
            // Show each pair in a random order so position carries no information.
            let (a, b) = if [true, false].choose(&mut self.rng) == Some(&true) {
                (left_id, right_id)
            } else {
                (right_id, left_id)
            };
            block_on(
                &self.ctx,
                self.ctx
                    .store
                    .insert_pair_task(self.id, a, b, 0.0, self.config.redundancy),
            )?;
            self.tasks_created += 1;
        }
        if !pairs.is_empty() {
            self.fill_gold()?;
        }
        Ok(pairs.len())
    }

    /// Gold tasks wanted: enough that a trainer meeting the quota sees the gold rate's
    /// share of gold without repeats (each gold task is shown to a trainer once).
    fn gold_wanted(&self) -> usize {
        if self.config.gold_rate <= 0.0 {
            return 0;
        }
        let per_trainer = self
            .config
            .quota
            .or(self.config.total_labels)
            .unwrap_or(100);
        ((self.config.gold_rate * per_trainer as f64).ceil() as usize + 2).clamp(3, 200)
    }

    /// Makes gold tasks from stored segments whose true returns differ by at least
    /// `gold_min_return_gap` of their range, answered by the true return: the lowest
    /// against the highest, the second lowest against the second highest, and so on.
    fn fill_gold(&mut self) -> anyhow::Result<()> {
        let wanted = self.gold_wanted();
        let store = &self.ctx.store;
        let have = block_on(&self.ctx, store.count_gold_tasks(self.id))? as usize;
        if have >= wanted {
            return Ok(());
        }
        let used: std::collections::HashSet<SegmentId> =
            block_on(&self.ctx, store.gold_segment_ids(self.id))?
                .into_iter()
                .collect();
        let mut candidates: Vec<(SegmentId, f64)> =
            block_on(&self.ctx, store.sample_segments(self.id, 400))?
                .into_iter()
                .filter(|s| !used.contains(&s.id))
                .filter_map(|s| Some((s.id, s.true_return?)))
                .collect();
        candidates.sort_by(|a, b| a.1.total_cmp(&b.1));
        let (Some(lowest), Some(highest)) = (candidates.first(), candidates.last()) else {
            return Ok(());
        };
        let gap = self.config.gold_min_return_gap * (highest.1 - lowest.1);
        if gap <= 0.0 {
            return Ok(());
        }
        let mut made = 0;
        for i in 0..candidates.len() / 2 {
            if have + made >= wanted {
                break;
            }
            let (low, high) = (candidates[i], candidates[candidates.len() - 1 - i]);
            if high.1 - low.1 < gap {
                break;
            }
            let (left, right, answer) = if self.rng.gen_bool(0.5) {
                (high.0, low.0, Choice::Left)
            } else {
                (low.0, high.0, Choice::Right)
            };
            block_on(
                &self.ctx,
                store.insert_gold_task(self.id, left, right, answer),
            )?;
            made += 1;
        }
        if made > 0 {
            tracing::info!(experiment = %self.id, made, "gold tasks made from widely different returns");
        }
        Ok(())
    }

    /// A pool segment's stored id: the one it got when first queued, else a new row.
    fn store_pool_segment(&mut self, segment: &Arc<Segment>) -> anyhow::Result<SegmentId> {
        let key = pool_key(segment);
        if let Some(&id) = self.stored_segments.get(&key) {
            return Ok(id);
        }
        let id = self.store_segment(segment)?;
        let cap = 4 * self.learner.config().pool_size.max(1);
        while self.stored_order.len() >= cap {
            if let Some(oldest) = self.stored_order.pop_front() {
                self.stored_segments.remove(&oldest);
            }
        }
        self.stored_segments.insert(key, id);
        self.stored_order.push_back(key);
        Ok(id)
    }

    fn store_segment(&mut self, segment: &Arc<Segment>) -> anyhow::Result<SegmentId> {
        let env = crate::sim::try_make(&self.env_id)?;
        let view = env.clip_view(&segment.render_states);
        let (width, height) = render::frame_size(&view, render::DEFAULT_WIDTH);
        let key = render::clip_key(&self.env_id, &segment.render_states, width, height);
        let (png, meta) =
            render::render_filmstrip(env.as_ref(), &segment.render_states, width, height)?;
        // A cache: a full disk must not stop the experiment while the database has room
        // (the clip is drawn again from the segment row when asked for).
        if let Err(e) = self.ctx.clips.write_redrawable(&key, "png", &png) {
            render::log_uncached_clip(&e);
        }
        let new = NewSegment {
            policy_version: segment.policy_version,
            env_seed: segment.env_seed as i64,
            start_step: segment.start_step as i64,
            length: segment.len() as i64,
            data_json: serde_json::to_string(segment.as_ref())?,
            true_return: segment.true_return() as f64,
            clip_key: key,
            clip_meta_json: serde_json::to_string(&meta)?,
        };
        let id = block_on(&self.ctx, self.ctx.store.insert_segment(self.id, &new))?;
        Ok(id)
    }

    /// Reads presses that arrived since the last call, at most `limit` of them (`None`:
    /// every one), and credits them to the steps shown before them (Ĥ's samples). The loop
    /// passes a limit: presses arriving faster than they are credited would otherwise keep
    /// it here, and Ĥ would never be refit. True when it stopped at the limit: more may be
    /// waiting, so the step made progress and the loop should not wait for a wake-up.
    fn pull_presses(&mut self, limit: Option<usize>) -> anyhow::Result<bool> {
        let window = self
            .learner
            .config()
            .evaluative
            .as_ref()
            .context("an evaluative experiment has an evaluative learner")?
            .window();
        let sabl = self.config.evaluative.silence == SilenceModel::Sabl;
        let mut left = limit.unwrap_or(usize::MAX);
        while left > 0 {
            let page = left.min(PRESS_PAGE);
            let rows: Vec<PressRow> = block_on(
                &self.ctx,
                self.ctx
                    .store
                    .presses_after(self.id, self.last_press_id, page as i64),
            )?;
            if rows.is_empty() {
                return Ok(false);
            }
            left -= rows.len();
            for row in rows {
                self.last_press_id = row.id;
                self.presses_received += 1;
                let event = PressEvent {
                    id: row.id as u64,
                    frame: row.frame.max(0) as usize,
                    value: row.value as f32 / self.value_scale,
                    display_fps: row.display_fps as f32,
                };
                // Early in a clip the window reaches back into the clip on screen before it.
                let reaches_back = (event.frame as f32) < window.from_s * event.display_fps + 1.0;
                let before = match row.after_clip {
                    Some(id) if reaches_back => self.clip_shown_before(id, row.clip_id),
                    _ => None,
                };
                self.watched_clip(row.clip_id)?;
                let (samples, _) = {
                    let clip = self
                        .clips
                        .get(&row.clip_id)
                        .context("watch clip cache lost a clip it just loaded")?;
                    let lead = before.and_then(|id| self.clips.get(&id)).and_then(|b| {
                        (b.steps_per_frame == clip.steps_per_frame)
                            .then_some((b.observations.as_slice(), b.actions.as_slice()))
                    });
                    credited_samples_after(
                        lead,
                        &clip.observations,
                        &clip.actions,
                        clip.steps_per_frame,
                        std::slice::from_ref(&event),
                        window,
                    )
                };
                if sabl {
                    self.watched_clip(row.clip_id)?
                        .keep_for_silence(row.trainer_id, event);
                }
                self.h_samples.extend(samples);
            }
            while self.h_samples.len() > H_SAMPLES {
                self.h_samples.pop_front();
            }
        }
        Ok(true)
    }

    /// Loads the clip a press says played right before its own, for its credit to reach
    /// into; `None` (and a warning) if it cannot be read: the press then credits its own
    /// clip only, as it would without the hint.
    fn clip_shown_before(&mut self, id: WatchClipId, pressed: WatchClipId) -> Option<WatchClipId> {
        match self.watched_clip(id) {
            Ok(_) => Some(id),
            Err(e) => {
                tracing::warn!(experiment = %self.id, clip = %pressed, before = %id, error = %e, "the clip shown before a press is unreadable");
                None
            }
        }
    }

    /// A watch clip's steps, loaded from its segments once and kept for the newest clips.
    fn watched_clip(&mut self, id: WatchClipId) -> anyhow::Result<&mut WatchedClip> {
        if !self.clips.contains_key(&id) {
            let row = block_on(&self.ctx, self.ctx.store.watch_clip(id))?
                .with_context(|| format!("a press refers to missing watch clip {id}"))?;
            let (mut observations, mut actions) = (Vec::new(), Vec::new());
            for seg_id in &row.segment_ids {
                let seg =
                    block_on(&self.ctx, self.ctx.store.segment(*seg_id))?.with_context(|| {
                        format!("watch clip {id} refers to missing segment {seg_id}")
                    })?;
                let seg: Segment = serde_json::from_str(&seg.data_json)
                    .with_context(|| format!("segment {seg_id} has unreadable data"))?;
                observations.extend(seg.observations);
                actions.extend(seg.actions);
            }
            self.clips.insert(
                id,
                WatchedClip {
                    observations,
                    actions,
                    steps_per_frame: row.steps_per_frame.max(1) as usize,
                    presses: HashMap::new(),
                },
            );
            self.clip_order.push_back(id);
            while self.clip_order.len() > CLIPS_CACHED {
                if let Some(old) = self.clip_order.pop_front() {
                    self.clips.remove(&old);
                }
            }
        }
        self.clips
            .get_mut(&id)
            .context("watch clip cache lost a clip it just loaded")
    }

    fn should_refit_h(&self) -> bool {
        let new = self.presses_received - self.presses_at_last_fit;
        !self.h_samples.is_empty()
            && (new >= self.config.evaluative.refit_every_presses.max(1)
                || (new > 0 && self.all_labels_in()))
    }

    /// Refits Ĥ on the credited presses (plus, with SABL, each trainer's silence on the
    /// cached clips), saves it as the next version, and records its loss.
    fn refit_h(&mut self) -> anyhow::Result<()> {
        let started = Instant::now();
        // Up to H_SAMPLES credited steps: fit on them in place rather than on a copy, which
        // cost a second allocation per sample at every refit.
        let report = if self.config.evaluative.silence == SilenceModel::Sabl {
            // Ĥ keeps its newest H_SAMPLES samples: the silence, last, must not push the
            // credited presses out, so they leave it room.
            let silence = self.silence_samples()?;
            let room = H_SAMPLES.saturating_sub(silence.len());
            let older = self.h_samples.len().saturating_sub(room);
            let mut samples: Vec<HSample> = self.h_samples.iter().skip(older).cloned().collect();
            samples.extend(silence);
            self.learner.fit_h(&samples)?
        } else {
            self.learner.fit_h(self.h_samples.make_contiguous())?
        };
        let presses_at_previous_fit = self.presses_at_last_fit;
        self.presses_at_last_fit = self.presses_received;
        let version = self.learner.h_version();
        let bytes = self
            .learner
            .h_model()
            .context("a fitted learner has Ĥ")?
            .to_bytes()?;
        let metrics = serde_json::json!({
            "loss": report.loss,
            "samples": report.samples,
            "presses": self.presses_received,
        });
        block_on(
            &self.ctx,
            self.ctx.store.save_model(
                self.id,
                ModelKind::Feedback,
                version,
                &bytes,
                &metrics.to_string(),
                KEEP_REWARD_MODELS,
            ),
        )?;
        self.record_metric("h_train_loss", report.loss as f64)?;
        // TAMER alone has no PPO iterations to count: the presses pace its evaluations, so
        // the dashboard's true return follows the agent as they teach it.
        let every = self.config.evaluative.eval_every_presses.max(1);
        if !self.learner.uses_ppo()
            && (version == 1 || self.presses_received / every > presses_at_previous_fit / every)
        {
            let eval = self
                .learner
                .evaluate(self.config.eval_episodes, self.config.seed + version as u64)?;
            self.record_metric("mean_true_return", eval.mean_return as f64)?;
            tracing::info!(
                experiment = %self.id,
                h_version = version,
                presses = self.presses_received,
                mean_true_return = eval.mean_return,
                "TAMER's policy evaluated"
            );
        }
        self.record_progress()?;
        let took = started.elapsed().as_secs_f64();
        self.h_refit_seconds = decaying_peak(self.h_refit_seconds, took);
        tracing::debug!(experiment = %self.id, version, samples = report.samples, loss = report.loss, took, "Ĥ refit");
        Ok(())
    }

    /// SABL: for each trainer and cached clip they watched, the steps none of their presses
    /// credited, labelled by what silence means for them (their μ⁺, μ⁻ against the current Ĥ).
    fn silence_samples(&mut self) -> anyhow::Result<Vec<HSample>> {
        let Some(h) = self.learner.h_model() else {
            return Ok(Vec::new());
        };
        let ev = self
            .learner
            .config()
            .evaluative
            .clone()
            .context("an evaluative experiment has an evaluative learner")?;
        let window = ev.window();
        let cached: Vec<WatchClipId> = self.clip_order.iter().copied().collect();
        let views = block_on(&self.ctx, self.ctx.store.views_of_clips(&cached))?;
        let mut tallies: HashMap<TrainerId, FeedbackTally> = HashMap::new();
        let mut per_view = Vec::new();
        for (clip_id, trainer, frames_watched) in views {
            let Some(clip) = self.clips.get(&clip_id) else {
                continue;
            };
            let steps = ((frames_watched.max(0) as usize) * clip.steps_per_frame)
                .min(clip.observations.len());
            let presses = clip.presses.get(&trainer).cloned().unwrap_or_default();
            let (pos, neg) = covered_steps(steps, clip.steps_per_frame, &presses, window);
            let flat: Vec<f32> = clip.observations[..steps]
                .iter()
                .flatten()
                .copied()
                .collect();
            let right: Vec<bool> = h
                .predict(&flat, &clip.actions[..steps])?
                .into_iter()
                .map(|x| x > 0.0)
                .collect();
            tallies.entry(trainer).or_default().add(&right, &pos, &neg);
            per_view.push((clip_id, trainer, steps, pos, neg));
        }
        // Every silent step of every view would grow with the crowd (trainers × cached clips
        // × steps): past SILENCE_SAMPLES, every `stride`-th is kept, weighing `stride` times
        // as much, so the silence weighs what it did in all.
        let steps: usize = per_view.iter().map(|v| v.2).sum();
        let stride = steps.div_ceil(SILENCE_SAMPLES).max(1);
        let fps = self.watch_fps() as f32;
        let weight = stride as f32 / ((window.from_s - window.to_s) * fps).max(1.0);
        let mut out = Vec::new();
        let mut seen = 0usize;
        for (clip_id, trainer, steps, pos, neg) in per_view {
            let (Some(clip), Some(tally)) = (self.clips.get(&clip_id), tallies.get(&trainer))
            else {
                continue;
            };
            for sample in silence_samples(
                &clip.observations[..steps],
                &clip.actions[..steps],
                &pos,
                &neg,
                tally.rates(),
                weight,
            ) {
                if seen.is_multiple_of(stride) {
                    out.push(sample);
                }
                seen += 1;
            }
        }
        Ok(out)
    }

    /// Playback rate of watch clips: the experiment's, else the env's default for watching.
    fn watch_fps(&self) -> f64 {
        match (
            self.config.evaluative.watch_fps,
            crate::sim::make(&self.env_id),
        ) {
            (Some(fps), _) => fps as f64,
            (None, Some(env)) => {
                crate::learn::defaults::watch_fps(&self.env_id, env.as_ref()) as f64
            }
            (None, None) => 30.0,
        }
    }

    /// Keeps the stock of unwatched clips of the current acting policy
    /// ([`crate::config::EvaluativeConfig::watch_stock`]) ready; returns how many were made.
    /// While the agent acts on Ĥ the clip on screen counts as unwatched until it nears its
    /// end, so the next one acts on Ĥ refit with the presses on it.
    fn fill_watch(&mut self) -> anyhow::Result<usize> {
        // Presses alone past `total_labels`: nobody is handed a clip (GET /watch/next
        // answers 409), so none is made.
        if self.feedback == FeedbackMode::Evaluative
            && self.config.total_labels.is_some()
            && self.all_labels_in()
        {
            return Ok(0);
        }
        let state = block_on(&self.ctx, self.ctx.store.watch_stock(self.id))?;
        let mut unwatched = state.unwatched;
        let acting_on_h = !self.distilled || self.config.is_tamer_alone();
        let stock = self.config.evaluative.watch_stock(acting_on_h) as i64;
        // On a slow link the page needs the clip its download time earlier (on 3G a clip's
        // filmstrips take ~6 s; made for the 2 s the page asks ahead, a third of the
        // watching went on replays). Fresher Ĥ is traded for no gap.
        let download = self.viewer_download_ms.as_ref().map_or(0.0, |ms| {
            (ms.load(std::sync::atomic::Ordering::Relaxed) as f64 / 1000.0)
                .min(MAX_VIEWER_DOWNLOAD_S)
                // More than a clip ahead buys nothing (the stock is what lies ahead).
                .min(self.config.evaluative.watch_seconds as f64)
        });
        let lead =
            EvaluativeConfig::watch_lead_seconds(self.h_refit_seconds + self.clip_making_seconds)
                + download;
        if acting_on_h && state.front.is_some_and(|f| f.seconds_left() > lead) {
            unwatched += 1;
        }
        if unwatched >= stock {
            return Ok(0);
        }
        // Acting on Ĥ, the clip acts on every press stored so far, not only on those up to
        // the last `refit_every_presses` refit: at a person's pace a refit per clip is cheap.
        if acting_on_h
            && !self.h_samples.is_empty()
            && self.presses_received > self.presses_at_last_fit
        {
            self.refit_h()?;
        }
        let started = Instant::now();
        self.make_watch_clip()?;
        let took = started.elapsed().as_secs_f64();
        self.clip_making_seconds = decaying_peak(self.clip_making_seconds, took);
        tracing::debug!(experiment = %self.id, took, refit = self.h_refit_seconds, "watch clip made");
        Ok(1)
    }

    /// Follows the download times watchers' pages report (see `viewer_download_ms`).
    pub fn follow_viewer_downloads(&mut self, ms: Arc<std::sync::atomic::AtomicU64>) {
        self.viewer_download_ms = Some(ms);
    }

    /// Takes PPO's turns through `gate`.
    pub fn share_compute(&mut self, gate: Arc<super::ComputeGate>) {
        self.compute = Some(gate);
    }

    /// Plays the acting policy on for one watch clip and stores it, cut into segments.
    fn make_watch_clip(&mut self) -> anyhow::Result<()> {
        let env = crate::sim::try_make(&self.env_id)?;
        let steps_per_frame = env.clip_stride().max(1);
        let fps = self.watch_fps();
        let frames = ((self.config.evaluative.watch_seconds as f64 * fps).round() as usize).max(1);
        let steps = frames * steps_per_frame;
        let played = Arc::new(if self.distilled {
            self.learner.watch_clip(steps)?
        } else {
            // The presses that come first teach the agent TAMER-style, acting on Ĥ.
            self.learner
                .watch_clip_acting(steps, Combination::Tamer { temperature: 0.0 })?
        });
        // Cut into segments of whole frames, each rendered as its own filmstrip.
        let per_segment =
            (self.learner.config().segment_len / steps_per_frame).max(1) * steps_per_frame;
        let mut segment_ids = Vec::new();
        let mut shown = 0i64;
        for start in (0..steps).step_by(per_segment) {
            let end = (start + per_segment).min(steps);
            let piece = Arc::new(Segment {
                env_seed: played.env_seed,
                start_step: played.start_step + start,
                policy_version: played.policy_version,
                observations: played.observations[start..end].to_vec(),
                actions: played.actions[start..end].to_vec(),
                true_rewards: played.true_rewards[start..end].to_vec(),
                render_states: played.render_states[start..end].to_vec(),
            });
            shown += (end - start).div_ceil(steps_per_frame) as i64;
            segment_ids.push(self.store_segment(&piece)?);
        }
        let clip = NewWatchClip {
            policy_version: self.learner.policy_version(),
            h_version: self.learner.h_version(),
            fps,
            frames: shown,
            steps_per_frame: steps_per_frame as i64,
            segment_ids,
        };
        block_on(&self.ctx, self.ctx.store.insert_watch_clip(self.id, &clip))?;
        Ok(())
    }

    /// Saves everything needed to resume: policy weights here, the reward model by version.
    pub fn checkpoint(&self) -> anyhow::Result<()> {
        let checkpoint = self.learner.checkpoint()?;
        let meta = CheckpointMeta {
            env_steps: checkpoint.env_steps,
            policy_version: checkpoint.policy_version,
            reward_version: checkpoint.reward_version,
            h_version: checkpoint.h_version,
            iterations: self.iterations,
        };
        block_on(
            &self.ctx,
            self.ctx.store.save_model(
                self.id,
                ModelKind::Checkpoint,
                checkpoint.policy_version,
                &checkpoint.policy,
                &serde_json::to_string(&meta)?,
                KEEP_CHECKPOINTS,
            ),
        )?;
        Ok(())
    }

    /// Final evaluation, the reward model's agreement with the truth, a checkpoint, and done.
    /// An agent is evaluated once: an experiment reopened by a raised label budget after
    /// PPO's budget was spent finishes again with the same policy (the new labels changed
    /// only r̂), and its final return stands rather than being plotted again beside labels
    /// it never saw. Where the agent also acts on Ĥ (TAMER, action biasing, control
    /// sharing, policy shaping), new presses change it, so it is evaluated again.
    fn finish(&mut self) -> anyhow::Result<Outcome> {
        let store = self.ctx.store.clone();
        let env_steps = self.learner.env_steps();
        let acts_on_h = self
            .config
            .applied_combination()
            .is_some_and(|rule| rule.acts_on_h());
        let evaluated = !acts_on_h
            && block_on(
                &self.ctx,
                store.latest_metric(self.id, "final_mean_true_return"),
            )?
            .is_some_and(|last| last.env_steps == env_steps as i64);
        if evaluated {
            tracing::info!(
                experiment = %self.id,
                env_steps,
                "the final evaluation of this policy stands: PPO's budget was spent before, \
                 so the labels since changed only the reward model (raise total_timesteps \
                 to train the policy on)"
            );
        } else {
            let eval = self.learner.evaluate(
                self.config.final_eval_episodes,
                self.config.seed + 1_000_003,
            )?;
            self.record_metric("final_mean_true_return", eval.mean_return as f64)?;
            // The last iteration's periodic evaluation is at this step too: the final one,
            // of more episodes, takes its place on the curve.
            block_on(
                &self.ctx,
                store.replace_metric(
                    self.id,
                    env_steps as i64,
                    "mean_true_return",
                    eval.mean_return as f64,
                ),
            )?;
            tracing::info!(
                experiment = %self.id,
                env_steps,
                final_mean_true_return = eval.mean_return,
                "final evaluation"
            );
        }
        if let Some(accuracy) = self.reward_accuracy()? {
            self.record_metric("reward_accuracy", accuracy as f64)?;
        }
        self.checkpoint()?;
        self.record_progress()?;
        // A pause stored while this step ran stands (the pause answered "paused"): resumed,
        // the worker finds its budgets spent and finishes then.
        Ok(
            if block_on(&self.ctx, store.finish_running_experiment(self.id))? {
                Outcome::Finished
            } else {
                Outcome::DoneWhilePaused
            },
        )
    }

    /// Agreement of r̂ with the true return on random pairs of this experiment's segments.
    fn reward_accuracy(&mut self) -> anyhow::Result<Option<f32>> {
        let Some(ensemble) = self.learner.ensemble() else {
            return Ok(None);
        };
        let rows = block_on(&self.ctx, self.ctx.store.sample_segments(self.id, 200))?;
        let segments: Vec<Segment> = rows
            .iter()
            .filter_map(|r| serde_json::from_str(&r.data_json).ok())
            .collect();
        // Predicted returns once per segment (a small batch), then every pair compared:
        // batching the pairs themselves would repeat each segment ~20 times in memory.
        let refs: Vec<&Segment> = segments.iter().collect();
        let predicted = ensemble.segment_returns(&refs)?;
        let (mut counted, mut agreed) = (0usize, 0usize);
        for i in 0..segments.len() {
            for j in (i + 1)..segments.len() {
                let truth = segments[i].true_return() - segments[j].true_return();
                if truth == 0.0 {
                    continue;
                }
                counted += 1;
                if (predicted[i] - predicted[j] > 0.0) == (truth > 0.0) {
                    agreed += 1;
                }
            }
        }
        Ok((counted > 0).then(|| agreed as f32 / counted as f32))
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
struct CheckpointMeta {
    env_steps: usize,
    policy_version: i64,
    reward_version: i64,
    /// Checkpoints from before evaluative feedback have none.
    #[serde(default)]
    h_version: i64,
    iterations: u64,
}

/// The learner settings of an experiment: the environment's defaults with the experiment's
/// choices laid on; the message names a PPO setting the environment cannot take.
pub fn learner_config(env_id: &str, config: &ExperimentConfig) -> Result<LearnerConfig, String> {
    let mut learner = LearnerConfig::for_env(env_id, config.seed);
    learner.ppo = learner
        .ppo
        .with_settings(&config.ppo)
        .map_err(|e| format!("ppo: {e}"))?;
    learner.reward = learner
        .reward
        .with_settings(&config.reward)
        .map_err(|e| format!("reward: {e}"))?;
    if let Some(len) = config.segment_len {
        learner.segment_len = len;
    }
    if let Some(total) = config.total_timesteps {
        learner.ppo.total_timesteps = total as usize;
    }
    // One rollout is the smallest step PPO takes: a larger one ran past the budget (64 ×
    // 16,384 steps for a budget of 1,000 ran 1,048,576).
    let batch = learner.ppo.num_envs.saturating_mul(learner.ppo.num_steps);
    if !config.is_tamer_alone() && batch > learner.ppo.total_timesteps {
        return Err(format!(
            "ppo: one rollout of num_envs × num_steps = {batch} env steps is more than \
             total_timesteps {}: lower num_envs or num_steps, or raise total_timesteps",
            learner.ppo.total_timesteps
        ));
    }
    learner.query = match config.query {
        QueryMode::Disagreement => QuerySelection::Disagreement {
            oversample: config.oversample,
        },
        QueryMode::Uniform => QuerySelection::Uniform,
    };
    if config.feedback.wants_presses() {
        let ev = &config.evaluative;
        if ev.presses_first.is_some() {
            let env = crate::sim::try_make(env_id).map_err(|e| e.to_string())?;
            if !matches!(env.action_space(), crate::sim::ActionSpace::Discrete(_)) {
                return Err(format!(
                    "evaluative.presses_first clones argmax Ĥ into PPO's policy, which needs \
                     discrete actions; {env_id} has continuous ones"
                ));
            }
        }
        let defaults = crate::learn::defaults::env_defaults(env_id);
        let window = credit_window(env_id, config);
        learner.evaluative = Some(EvaluativeLearning {
            combination: config.applied_combination().unwrap_or(ev.combination),
            beta: ev.beta,
            credit_from_s: window.from_s,
            credit_to_s: window.to_s,
            credit_shape: window.shape,
            silence: ev.silence,
            use_env_reward: ev.use_env_reward,
            h: HConfig {
                max_samples: H_SAMPLES,
                ..defaults.h
            },
            shaping_cell: 0.5,
        });
    }
    Ok(learner)
}

/// Rows × hidden units one gradient step may hold (PPO's minibatch, r̂'s batch of pairs):
/// its activations and gradients cost ~35 bytes a unit (measured: a CartPole minibatch of
/// 8,192 steps at hidden 1,024 peaked at 384 MB against 90 MB at 512 × 64), so this is ~75 MB,
/// 16× the largest default. Past it one study's settings could take the server, and every
/// study on it, out of memory (a review's 64 × 4,096 steps in one minibatch at hidden 1,024
/// passed 3.5 GB).
pub const MAX_UPDATE_UNITS: usize = 1 << 21;

/// Refuses, at creation, settings whose one gradient step would pass [`MAX_UPDATE_UNITS`].
/// Only at creation: a study stored before the bound (25 Dec) runs as it did, since its
/// `ppo` and `reward` settings cannot be PATCHed and refusing it there would strand it.
pub fn check_update_size(learner: &LearnerConfig, config: &ExperimentConfig) -> Result<(), String> {
    let ppo = &learner.ppo;
    let units = ppo.minibatch_size().saturating_mul(ppo.hidden);
    if !config.is_tamer_alone() && units > MAX_UPDATE_UNITS {
        return Err(format!(
            "ppo: a minibatch of num_envs × num_steps / num_minibatches = {} steps at hidden \
             {} is {units} units, more than the {MAX_UPDATE_UNITS} one update may hold (about \
             75 MB of the server's memory): raise num_minibatches, or lower num_envs, \
             num_steps or hidden",
            ppo.minibatch_size(),
            ppo.hidden
        ));
    }
    let reward = &learner.reward;
    let rows = reward
        .batch_pairs
        .saturating_mul(2)
        .saturating_mul(learner.segment_len);
    let units = rows.saturating_mul(reward.hidden);
    if config.feedback.wants_pairs() && units > MAX_UPDATE_UNITS {
        return Err(format!(
            "reward: a batch of batch_pairs × 2 segments × segment_len = {rows} steps at hidden \
             {} is {units} units, more than the {MAX_UPDATE_UNITS} one fit step may hold \
             (about 75 MB of the server's memory): lower batch_pairs, segment_len or hidden",
            reward.hidden
        ));
    }
    Ok(())
}

/// How an experiment's presses credit the frames shown before them: its config's window,
/// in the environment's shape unless the config names one (a client's clips: uniform).
pub fn credit_window(env_id: &str, config: &ExperimentConfig) -> CreditWindow {
    let ev = &config.evaluative;
    CreditWindow {
        from_s: ev.credit_from_s,
        to_s: ev.credit_to_s,
        shape: ev
            .credit_shape
            .unwrap_or(crate::learn::defaults::env_defaults(env_id).credit_shape),
    }
}

/// The config as it runs, stored when an experiment is made so that it and its history
/// (`config-changes`, for a paper's methods section) say what ran rather than what was left
/// to defaults: the rule the learner applies (TAMER alone would ignore the preferences, so
/// with both kinds Ĥ shapes r̂) and the credit shape of the environment.
/// (A client's experiment runs no rule here: its client decides; its presses are credited.)
pub fn config_as_run(env_id: &str, config: &ExperimentConfig) -> ExperimentConfig {
    let mut run = config.clone();
    if let Some(rule) = run.applied_combination() {
        if env_id != crate::sim::EXTERNAL_ENV {
            run.evaluative.combination = rule;
        }
        run.evaluative.credit_shape = Some(credit_window(env_id, &run).shape);
    }
    run
}

/// What names a rollout's segment: the episode's seed, where in it the segment starts, its
/// length and the policy that acted (seeds are 64 random bits a batch).
type PoolKey = (u64, usize, usize, i64);

fn pool_key(segment: &Segment) -> PoolKey {
    (
        segment.env_seed,
        segment.start_step,
        segment.len(),
        segment.policy_version,
    )
}

/// Runs a database call from the worker's own (non-runtime) thread.
fn block_on<T>(ctx: &WorkerContext, f: impl Future<Output = T>) -> T {
    ctx.runtime.block_on(f)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::evaluative::CreditWindow;

    /// A first rollout larger than PPO's whole budget is refused (it ran past it), unless
    /// no PPO trains (TAMER alone).
    #[test]
    fn a_rollout_larger_than_the_step_budget_is_refused() {
        let mut config = ExperimentConfig {
            total_timesteps: Some(1000),
            ..ExperimentConfig::default()
        };
        config.ppo.insert("num_envs".into(), 64.into());
        config.ppo.insert("num_steps".into(), 16_384.into());
        let error = learner_config("cartpole", &config).expect_err("refused");
        assert!(
            error.contains("1048576") && error.contains("1000"),
            "{error}"
        );
        config.total_timesteps = Some(2_000_000);
        config.ppo.insert("num_minibatches".into(), 64.into());
        assert_eq!(learner_config("cartpole", &config).err(), None);
        config.total_timesteps = Some(1000);
        config.feedback = crate::config::FeedbackMode::Evaluative;
        assert!(
            learner_config("cartpole", &config).is_ok(),
            "TAMER trains no PPO"
        );
    }

    #[test]
    fn an_update_too_large_for_a_shared_server_is_refused_naming_what_to_change() {
        // The review's settings: 64 × 4,096 steps in one minibatch at hidden 1,024.
        let mut config = ExperimentConfig {
            total_timesteps: Some(2_000_000),
            ..ExperimentConfig::default()
        };
        for (name, value) in [
            ("num_envs", 64),
            ("num_steps", 4096),
            ("num_minibatches", 1),
            ("hidden", 1024),
        ] {
            config.ppo.insert(name.into(), value.into());
        }
        let error = check_update_size(
            &learner_config("cartpole", &config).expect("loads"),
            &config,
        )
        .expect_err("refused");
        assert!(
            error.starts_with("ppo:")
                && error.contains("262144 steps")
                && error.contains("num_minibatches"),
            "{error}"
        );
        // At the bound: 2,048 steps a minibatch at hidden 1,024.
        config.ppo.insert("num_minibatches".into(), 128.into());
        assert_eq!(
            check_update_size(
                &learner_config("cartpole", &config).expect("loads"),
                &config
            )
            .err(),
            None
        );
        config.ppo.insert("num_minibatches".into(), 64.into());
        assert!(check_update_size(
            &learner_config("cartpole", &config).expect("loads"),
            &config
        )
        .is_err());
        // TAMER alone trains no PPO.
        config.feedback = crate::config::FeedbackMode::Evaluative;
        assert_eq!(
            check_update_size(
                &learner_config("cartpole", &config).expect("loads"),
                &config
            )
            .err(),
            None
        );

        // r̂: 4,096 pairs of 200-step segments at hidden 1,024.
        let mut config = ExperimentConfig {
            segment_len: Some(200),
            ..ExperimentConfig::default()
        };
        config.reward.insert("batch_pairs".into(), 4096.into());
        config.reward.insert("hidden".into(), 1024.into());
        let error = check_update_size(
            &learner_config("cartpole", &config).expect("loads"),
            &config,
        )
        .expect_err("refused");
        assert!(
            error.starts_with("reward:") && error.contains("1638400 steps"),
            "{error}"
        );
        // Only at creation: a study stored with such settings still loads and runs.
        assert_eq!(learner_config("cartpole", &config).err(), None);
        config.reward.insert("hidden".into(), 64.into());
        config.reward.insert("batch_pairs".into(), 80.into());
        assert_eq!(
            check_update_size(
                &learner_config("cartpole", &config).expect("loads"),
                &config
            )
            .err(),
            None
        );
        // Every environment's defaults fit, for every kind of feedback.
        for env in crate::sim::ENV_IDS {
            assert_eq!(
                check_update_size(
                    &learner_config(env, &ExperimentConfig::default()).expect("loads"),
                    &ExperimentConfig::default()
                )
                .err(),
                None,
                "{env}"
            );
        }
    }

    fn clip(steps: usize) -> WatchedClip {
        WatchedClip {
            observations: vec![vec![0.0; 4]; steps],
            actions: vec![vec![0.0]; steps],
            steps_per_frame: 1,
            presses: HashMap::new(),
        }
    }

    fn press(id: u64, frame: usize, value: f32) -> PressEvent {
        PressEvent {
            id,
            frame,
            value,
            display_fps: 1.0,
        }
    }

    #[test]
    fn a_trainer_pressing_without_pause_on_one_clip_keeps_a_bounded_list_covering_the_same_steps() {
        let (mut kept, mut all) = (clip(40), Vec::new());
        let trainer = TrainerId(7);
        for i in 0..10_000u64 {
            let event = press(
                i,
                (i as usize * 7) % 40,
                if i % 3 == 0 { -1.0 } else { 1.0 },
            );
            kept.keep_for_silence(trainer, event.clone());
            all.push(event);
        }
        let list = &kept.presses[&trainer];
        assert!(list.len() <= kept.presses_kept(), "{} kept", list.len());
        // Each (frame, sign) once: 40 frames × 2 signs at most.
        assert!(list.len() <= 80, "{} kept", list.len());
        let window = CreditWindow {
            from_s: 4.0,
            to_s: 0.2,
            shape: crate::config::CreditShape::Uniform,
        };
        assert_eq!(
            covered_steps(40, 1, list, window),
            covered_steps(40, 1, &all, window)
        );
        // Distinct presses beyond the cap are dropped, not grown into.
        let mut flooded = clip(4);
        for i in 0..1_000u64 {
            let mut event = press(i, 0, 1.0);
            event.display_fps = 1.0 + i as f32 * 0.01;
            flooded.keep_for_silence(trainer, event);
        }
        assert_eq!(flooded.presses[&trainer].len(), flooded.presses_kept());
    }
}
