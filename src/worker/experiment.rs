//! One experiment's loop step: pull labels, refit r̂, train PPO, keep the queue of rendered pairs a little ahead.

use super::WorkerContext;
use crate::config::{ExperimentConfig, QueryMode};
use crate::domain::Choice;
use crate::domain::{ExperimentId, SegmentId, TrainerId};
use crate::learn::{
    noise_rate_from_gold, Checkpoint, LabelSchedule, Learner, LearnerConfig, Preference,
    QuerySelection, Segment,
};
use crate::render;
use crate::store::{ExperimentStatus, ModelKind, NewSegment};
use anyhow::Context;
use rand::seq::SliceRandom;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::{HashMap, VecDeque};
use std::future::Future;
use std::sync::Arc;

/// What one call of [`ExperimentWorker::run_once`] achieved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Something was done; call again.
    Progressed,
    /// Nothing to do until trainers answer.
    WaitingForLabels,
    /// Training budget spent and every label wanted is in.
    Finished,
}

/// Newest labels the reward model trains on (the Atari buffer of REFERENCE §1).
const LABEL_BUFFER: usize = 3000;
/// Reward-model weights kept per experiment (older versions keep only their metrics).
const KEEP_REWARD_MODELS: i64 = 5;
const KEEP_CHECKPOINTS: i64 = 2;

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
    last_label_id: i64,
    labels_received: usize,
    trainable_at_last_fit: usize,
    trainable_received: usize,
    tasks_created: usize,
    iterations: u64,
    rng: ChaCha8Rng,
}

impl ExperimentWorker {
    /// Loads an experiment, resuming from its last checkpoint if it has one.
    pub fn load(ctx: WorkerContext, id: ExperimentId) -> anyhow::Result<ExperimentWorker> {
        let row = block_on(&ctx, ctx.store.experiment(id))?
            .with_context(|| format!("experiment {id} does not exist"))?;
        let config: ExperimentConfig = serde_json::from_str(&row.config_json)
            .with_context(|| format!("experiment {id} has an invalid config"))?;
        let learner_config = learner_config(&row.env_id, &config);
        let checkpoint = block_on(&ctx, ctx.store.latest_model(id, ModelKind::Checkpoint))?;
        let reward = block_on(&ctx, ctx.store.latest_model(id, ModelKind::Reward))?;
        let (learner, iterations) = match checkpoint {
            Some(row) => {
                let meta: CheckpointMeta = serde_json::from_str(&row.metrics_json)?;
                let reward_bytes = reward
                    .filter(|r| r.version == meta.reward_version)
                    .map(|r| r.weights);
                let checkpoint = Checkpoint {
                    policy: row.weights,
                    reward: reward_bytes,
                    env_steps: meta.env_steps,
                    policy_version: meta.policy_version,
                    reward_version: meta.reward_version,
                    h: None,
                    h_version: 0,
                };
                tracing::info!(%id, env_steps = meta.env_steps, "resuming from checkpoint");
                (
                    Learner::restore(learner_config, &checkpoint)?,
                    meta.iterations,
                )
            }
            None => (Learner::new(learner_config)?, 0),
        };
        let schedule =
            LabelSchedule::new(config.total_labels, learner.config().ppo.total_timesteps);
        let tasks_created = block_on(&ctx, ctx.store.count_tasks(id))? as usize;
        let mut worker = ExperimentWorker {
            id,
            env_id: row.env_id,
            rng: ChaCha8Rng::seed_from_u64(config.seed ^ 0x5eed_0f9a_1e00),
            config,
            ctx,
            learner,
            schedule,
            preferences: VecDeque::new(),
            preference_trainers: VecDeque::new(),
            segments: HashMap::new(),
            last_label_id: 0,
            labels_received: 0,
            trainable_at_last_fit: 0,
            trainable_received: 0,
            tasks_created,
            iterations,
        };
        worker.pull_labels()?;
        worker.trainable_at_last_fit = if worker.learner.reward_version() > 0 {
            worker.trainable_received
        } else {
            0
        };
        Ok(worker)
    }

    pub fn learner(&self) -> &Learner {
        &self.learner
    }

    /// One step of the loop.
    pub fn run_once(&mut self) -> anyhow::Result<Outcome> {
        let mut progressed = false;
        self.pull_labels()?;
        if self.config.lockstep_labels && !self.queue_answered() {
            // Act only once every queued task is answered, so each refit, PPO iteration and
            // query sees the same labels in every run.
            return Ok(Outcome::WaitingForLabels);
        }
        if self.should_refit() {
            self.refit()?;
            progressed = true;
        }
        let has_reward = self.learner.reward_version() > 0;
        let budget_left = self.learner.env_steps() < self.learner.config().ppo.total_timesteps;
        if has_reward && budget_left && self.labels_keep_up() {
            self.train()?;
            progressed = true;
        } else if !has_reward && self.learner.pool_len() < self.pool_needed() {
            // Before the first reward model: roll out the initial policy for candidate segments.
            self.train()?;
            progressed = true;
        }
        if self.fill_queue()? > 0 {
            progressed = true;
        }
        if !budget_left && self.all_labels_in() {
            self.finish()?;
            return Ok(Outcome::Finished);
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
                if self.preferences.len() > LABEL_BUFFER {
                    self.preferences.pop_front();
                    self.preference_trainers.pop_front();
                }
            }
            self.forget_unused_segments();
        }
    }

    fn segment(&mut self, id: SegmentId) -> anyhow::Result<Arc<Segment>> {
        if let Some(s) = self.segments.get(&id) {
            return Ok(s.clone());
        }
        let row = block_on(&self.ctx, self.ctx.store.segment(id))?
            .with_context(|| format!("label refers to missing segment {id}"))?;
        let segment: Arc<Segment> = Arc::new(
            serde_json::from_str(&row.data_json)
                .with_context(|| format!("segment {id} has unreadable data"))?,
        );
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
        tracing::debug!(experiment = %self.id, version, pairs = report.pairs, val_accuracy = report.val_accuracy, "reward model refit");
        Ok(())
    }

    /// Trainers keep up with the label schedule: every label it wants by now is in.
    /// Without this, PPO would spend its budget on a stale reward while people label.
    fn labels_keep_up(&self) -> bool {
        if self.config.total_labels.is_none() {
            return true;
        }
        self.labels_received >= self.schedule.labels_wanted(self.learner.env_steps())
    }

    /// Every task queued so far has all the labels it wants.
    fn queue_answered(&self) -> bool {
        self.labels_received >= self.tasks_created * self.config.redundancy.max(1) as usize
    }

    fn all_labels_in(&self) -> bool {
        match self.config.total_labels {
            Some(total) => self.labels_received >= total,
            None => true,
        }
    }

    /// Segments of the initial policy to gather before the first pairs are chosen: twice
    /// the first batch of labels, so that batch has distinct segments to compare.
    fn pool_needed(&self) -> usize {
        let first_batch = match self.config.total_labels {
            Some(_) => self.schedule.labels_wanted(0),
            None => self.first_fit_labels(),
        };
        (2 * first_batch).max(2 * self.config.queue_ahead).max(16)
    }

    fn train(&mut self) -> anyhow::Result<()> {
        let report = self.learner.train_iteration()?;
        if report.updated {
            self.iterations += 1;
            if let Some(r) = report.mean_true_episode_return {
                self.record_metric("rollout_true_return", r as f64)?;
            }
            if let Some(r) = report.mean_predicted_episode_return {
                self.record_metric("rollout_predicted_return", r as f64)?;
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
            }
            if self
                .iterations
                .is_multiple_of(self.config.checkpoint_every_iterations.max(1))
            {
                self.checkpoint()?;
            }
        }
        self.record_progress()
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
            let left_id = self.store_segment(left)?;
            let right_id = self.store_segment(right)?;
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
                .map(|s| (s.id, s.true_return))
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

    fn store_segment(&mut self, segment: &Arc<Segment>) -> anyhow::Result<SegmentId> {
        let env = crate::sim::try_make(&self.env_id)?;
        let view = env.clip_view(&segment.render_states);
        let (width, height) = render::frame_size(&view, render::DEFAULT_WIDTH);
        let key = render::clip_key(&self.env_id, &segment.render_states, width, height);
        let (png, meta) =
            render::render_filmstrip(env.as_ref(), &segment.render_states, width, height)?;
        self.ctx.clips.write(&key, "png", &png)?;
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

    /// Saves everything needed to resume: policy weights here, the reward model by version.
    pub fn checkpoint(&self) -> anyhow::Result<()> {
        let checkpoint = self.learner.checkpoint()?;
        let meta = CheckpointMeta {
            env_steps: checkpoint.env_steps,
            policy_version: checkpoint.policy_version,
            reward_version: checkpoint.reward_version,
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
    fn finish(&mut self) -> anyhow::Result<()> {
        let eval = self.learner.evaluate(
            self.config.final_eval_episodes,
            self.config.seed + 1_000_003,
        )?;
        let store = self.ctx.store.clone();
        self.record_metric("final_mean_true_return", eval.mean_return as f64)?;
        self.record_metric("mean_true_return", eval.mean_return as f64)?;
        if let Some(accuracy) = self.reward_accuracy()? {
            self.record_metric("reward_accuracy", accuracy as f64)?;
        }
        self.checkpoint()?;
        self.record_progress()?;
        block_on(
            &self.ctx,
            store.set_experiment_status(self.id, ExperimentStatus::Finished, None),
        )?;
        Ok(())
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
    iterations: u64,
}

/// The learner settings of an experiment: the environment's defaults with the experiment's choices laid on.
pub fn learner_config(env_id: &str, config: &ExperimentConfig) -> LearnerConfig {
    let mut learner = LearnerConfig::for_env(env_id, config.seed);
    if let Some(len) = config.segment_len {
        learner.segment_len = len;
    }
    if let Some(total) = config.total_timesteps {
        learner.ppo.total_timesteps = total as usize;
    }
    learner.query = match config.query {
        QueryMode::Disagreement => QuerySelection::Disagreement {
            oversample: config.oversample,
        },
        QueryMode::Uniform => QuerySelection::Uniform,
    };
    learner
}

/// Runs a database call from the worker's own (non-runtime) thread.
fn block_on<T>(ctx: &WorkerContext, f: impl Future<Output = T>) -> T {
    ctx.runtime.block_on(f)
}
